"""Training (issue 6) on a tiny synthetic scene: the colour stage fits, the grouping stage learns
the ground-truth hierarchy's objects, resume equals an uninterrupted run, bad checkpoints are clear."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from h2g_points.config import load_config
from h2g_points.errors import InputError
from h2g_points.layout import WorkDir

pytestmark = pytest.mark.slow

TINY = [
    "num_threads=1",
    "scene.densify_to=0",
    "supervision.proposals=oracle",
    "supervision.workers=1",
    "colour.iterations=80",
    "colour.densify_from=20",
    "colour.densify_until=60",
    "colour.densify_every=20",
    "colour.checkpoint_every=40",
    "grouping.iterations=160",
    "grouping.rays_per_iter=1024",
    "grouping.warmup=20",
    "grouping.checkpoint_every=40",
    "grouping.pool_per_view=8192",
]


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    from h2g_points.scene.synth import make_synthetic_scene
    from h2g_points.supervision.pipeline import supervise_scene

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("train")
    scene = root / "scene"
    make_synthetic_scene(scene, preset="tabletop", seed=3, views=8, size=(128, 96))
    cfg = load_config(overrides=TINY)
    work = root / "work"
    supervise_scene(scene, work, cfg)
    return scene, work, cfg


@pytest.fixture(scope="module")
def trained(tiny_scene):
    from h2g_points.train.pipeline import train

    scene, work, cfg = tiny_scene
    reports = train(scene, work, cfg, stage="all")
    return scene, work, cfg, reports


def test_colour_stage_fits_the_photos(trained):
    _, work, _, reports = trained
    rep = reports["colour"]
    assert WorkDir(work).splats_file.exists()
    assert rep["iterations"] == 80
    assert rep["test_psnr"] > rep["initial_test_psnr"] + 2.0  # held-out views, after 80 iterations
    meta = json.loads(WorkDir(work).meta_file.read_text())
    assert meta["versions"]["torch"] == torch.__version__
    assert meta["timings"]["colour_s"] > 0 and meta["timings"]["grouping_s"] > 0
    assert (WorkDir(work).config_file).exists()


def test_grouping_loss_goes_down(trained):
    _, work, _, _ = trained
    state = torch.load(WorkDir(work).grouping_checkpoint, weights_only=False)
    hist = state["history"]
    assert len(hist) >= 2
    assert hist[-1]["loss"] < hist[0]["loss"]


def test_features_separate_ground_truth_objects(trained):
    """Splats of different GT objects end up further apart in tangent space than splats of one."""
    from scipy.spatial import cKDTree

    scene, work, _, _ = trained
    feats = np.load(WorkDir(work).features_file)
    z = feats["tangent"]
    means = np.load(WorkDir(work).splats_file)["means"]
    gt = np.load(scene / "gt" / "point_labels.npz")
    d, idx = cKDTree(gt["xyz"]).query(means)
    ok = d < 2 * np.median(d)
    labels = gt["labels"][idx][ok, 1]  # object level
    zz = z[ok]
    rng = np.random.default_rng(0)
    a, b = rng.integers(len(zz), size=(2, 20000))
    dist = np.linalg.norm(zz[a] - zz[b], axis=1)
    same = labels[a] == labels[b]
    assert same.sum() > 100 and (~same).sum() > 100
    ratio = dist[~same].mean() / dist[same].mean()
    assert ratio > 1.1, f"between/within object distance ratio {ratio:.3f}"


def test_lifted_features_are_the_weighted_mean_of_the_supervised_rays(trained):
    """features.npz's lifted features and supervised weights against a numpy reference over every
    supervised pixel of every training view; the (splat, leaf) pairs sum to the same weights."""
    from h2g_points.scene import load_scene
    from h2g_points.splats import Splats
    from h2g_points.supervision import load_supervision
    from h2g_points.train.field import GroupingField
    from h2g_points.train.views import render_topk

    scene_dir, work, cfg, _ = trained
    w_dir = WorkDir(work)
    scene = load_scene(scene_dir, cfg.scene)
    splats = Splats.load(w_dir.splats_file)
    field = GroupingField.load(work, table=True)
    feats = np.load(w_dir.features_file)
    u = field.u.detach().numpy().astype(np.float64)
    n, k = u.shape[0], cfg.grouping.top_k
    weight = np.zeros(n)
    acc = np.zeros_like(u)
    for view in scene.train_views:
        leaf = load_supervision(w_dir.supervision_file(view.stem)).leaf_labels
        ids, w, alpha = (t.numpy() for t in render_topk(splats, view, top_k=k))
        ok = (leaf >= 0) & (alpha >= cfg.grouping.min_alpha) & (ids[..., 0] >= 0)
        ids, w = ids[ok], np.where(ids[ok] >= 0, w[ok], 0.0).astype(np.float64)
        w /= w.sum(axis=1, keepdims=True)
        h = (u[np.maximum(ids, 0)] * w[..., None]).sum(axis=1)  # the rays' pre-head features
        for j in range(k):
            sel = ids[:, j] >= 0
            np.add.at(weight, ids[sel, j], w[sel, j])
            np.add.at(acc, ids[sel, j], w[sel, j, None] * h[sel])
    np.testing.assert_allclose(feats["supervised_weight"], weight, rtol=1e-4, atol=1e-5)
    seen = weight > 0
    assert 0.5 < seen.mean() < 1.0  # some splats are never a contributor of a supervised ray
    h_lift = u.copy()
    h_lift[seen] = acc[seen] / weight[seen, None]
    with torch.no_grad():
        ref = field.to_tangent(field.embed(torch.from_numpy(h_lift).float())).numpy()
    np.testing.assert_allclose(feats["lifted"], ref, atol=2e-4)
    np.testing.assert_allclose(feats["lifted_u"], h_lift, atol=2e-5)
    # the field the later stages load renders with the lifted vectors; the table stays in the file
    assert str(feats["field"]) == "lifted"
    np.testing.assert_allclose(GroupingField.load(work).u.detach().numpy(), feats["lifted_u"])
    np.testing.assert_allclose(GroupingField.load(work).splat_tangent().numpy(), feats["lifted"], atol=1e-5)
    np.testing.assert_array_equal(GroupingField.load(work, table=True).u.detach().numpy(), feats["u"])
    np.testing.assert_allclose(feats["lifted"][~seen], feats["tangent"][~seen], atol=1e-6)
    pair_total = np.bincount(feats["pair_splat"], weights=feats["pair_weight"], minlength=n)
    np.testing.assert_allclose(pair_total, weight, rtol=1e-4, atol=1e-5)
    assert len(feats["pair_views"]) == len(scene.train_views)


def test_lift_with_rendered_weights_is_the_transpose_of_rendering(trained):
    """``grouping.lift_weights: rendered``: a splat's lifted vector weighs each supervised ray by the
    splat's compositing weight in it (not the ray's normalised one); the supervised weight and the
    (splat, leaf) pairs still count normalised rays. Against a numpy reference."""
    import dataclasses

    from h2g_points.scene import load_scene
    from h2g_points.splats import Splats
    from h2g_points.supervision import load_supervision
    from h2g_points.train.field import GroupingField
    from h2g_points.train.lift import lift_to_splats
    from h2g_points.train.views import render_topk

    scene_dir, work, cfg, _ = trained
    w_dir = WorkDir(work)
    scene = load_scene(scene_dir, cfg.scene)
    splats = Splats.load(w_dir.splats_file)
    field = GroupingField.load(work, table=True)
    rcfg = dataclasses.replace(cfg, grouping=dataclasses.replace(cfg.grouping, lift_weights="rendered"))
    lifted = lift_to_splats(field, splats, scene, w_dir, rcfg)
    u = field.u.detach().numpy().astype(np.float64)
    n, k = u.shape[0], cfg.grouping.top_k
    weight, denom, acc = np.zeros(n), np.zeros(n), np.zeros_like(u)
    for view in scene.train_views:
        leaf = load_supervision(w_dir.supervision_file(view.stem)).leaf_labels
        ids, w, alpha = (t.numpy() for t in render_topk(splats, view, top_k=k))
        ok = (leaf >= 0) & (alpha >= cfg.grouping.min_alpha) & (ids[..., 0] >= 0)
        ids, raw = ids[ok], np.where(ids[ok] >= 0, w[ok], 0.0).astype(np.float64)
        w = raw / raw.sum(axis=1, keepdims=True)
        h = (u[np.maximum(ids, 0)] * w[..., None]).sum(axis=1)
        for j in range(k):
            sel = ids[:, j] >= 0
            np.add.at(weight, ids[sel, j], w[sel, j])
            np.add.at(denom, ids[sel, j], raw[sel, j])
            np.add.at(acc, ids[sel, j], raw[sel, j, None] * h[sel])
    np.testing.assert_allclose(lifted.weight, weight, rtol=1e-4, atol=1e-5)
    seen = weight > 0
    h_lift = u.copy()
    h_lift[seen] = acc[seen] / denom[seen, None]
    np.testing.assert_allclose(lifted.vectors, h_lift, atol=2e-5)
    normalised = np.load(w_dir.features_file)["lifted_u"]
    assert np.abs(lifted.vectors[seen] - normalised[seen]).max() > 1e-3  # another weighting
    np.testing.assert_array_equal(lifted.vectors[~seen], u[~seen].astype(np.float32))
    pair_total = np.bincount(lifted.pair_splat, weights=lifted.pair_weight, minlength=n)
    np.testing.assert_allclose(pair_total, weight, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("span", [1 << 22, 64, 7])
def test_leaf_pairs_match_unique(span):
    """The lift's (splat, leaf) pairs by counting (in ranges of keys when ``span`` is small) equal
    np.unique and a bincount in the same summation order, padding ids excluded."""
    from h2g_points.train.lift import _leaf_pairs

    rng = np.random.default_rng(4)
    ids = rng.integers(-1, 40, size=(300, 5))
    w = rng.random((300, 5)).astype(np.float32)
    leaf = rng.integers(0, 6, size=300)
    ok = ids >= 0
    n_leaf = int(leaf.max()) + 1
    key, inv = np.unique(
        ids[ok] * n_leaf + np.broadcast_to(leaf[:, None], ids.shape)[ok], return_inverse=True
    )
    tot = np.bincount(inv, weights=w[ok].astype(np.float64), minlength=key.size)
    s, lf, t = _leaf_pairs(torch.from_numpy(ids), torch.from_numpy(w), torch.from_numpy(leaf), span=span)
    assert np.array_equal(s, key // n_leaf) and np.array_equal(lf, key % n_leaf)
    assert np.array_equal(t, tot)


def test_resume_equals_uninterrupted(tiny_scene, tmp_path):
    from h2g_points.splats import Splats
    from h2g_points.train.grouping import train_grouping
    from h2g_points.train.pipeline import train

    scene, work, cfg = tiny_scene
    train(scene, work, cfg, stage="colour", resume=True)  # reuse the colour stage
    splats = Splats.load(WorkDir(work).splats_file)
    from h2g_points.scene import load_scene

    sc = load_scene(scene, cfg.scene)
    a = WorkDir(tmp_path / "a")
    b = WorkDir(tmp_path / "b")
    for w in (a, b):
        w.root.mkdir()
        (w.root / "supervision").symlink_to(WorkDir(work).supervision_dir)
    assert train_grouping(sc, a, splats, cfg).iteration == cfg.grouping.iterations
    part = train_grouping(sc, b, splats, cfg, stop_at=100)  # stopped at 100 (its last checkpoint)
    assert part.iteration == 100 and not b.features_file.exists()
    resumed = train_grouping(sc, b, splats, cfg, resume=True)
    assert resumed.iteration == cfg.grouping.iterations
    fa = np.load(a.features_file)["tangent"]
    fb = np.load(b.features_file)["tangent"]
    np.testing.assert_array_equal(fa, fb)


def test_damaged_checkpoint_is_a_clear_error(tiny_scene, tmp_path):
    from h2g_points.train.checkpoint import load_checkpoint

    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"PK\x03\x04 not really a checkpoint")
    with pytest.raises(InputError, match="damaged grouping checkpoint"):
        load_checkpoint(bad, "grouping")
    scene, work, _ = tiny_scene
    w = tmp_path / "w"
    (w / "grouping").mkdir(parents=True)
    (w / "colour").mkdir()
    WorkDir(work).splats_file.exists() or pytest.skip("colour stage not run")
    (w / "colour" / "splats.npz").write_bytes(WorkDir(work).splats_file.read_bytes())
    (w / "supervision").symlink_to(WorkDir(work).supervision_dir)
    (w / "grouping" / "checkpoint.pt").write_bytes(b"garbage")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "h2g_points",
            "train",
            str(scene),
            "--work",
            str(w),
            "--stage",
            "grouping",
            "--resume",
        ]
        + [a for o in TINY for a in ("--set", o)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and "checkpoint" in r.stderr and r.stderr.count("\n") == 1


def test_grouping_without_colour_stage_is_a_clear_error(tiny_scene, tmp_path):
    from h2g_points.train.pipeline import train

    scene, _, cfg = tiny_scene
    with pytest.raises(InputError, match="no fitted splats"):
        train(scene, tmp_path / "empty", cfg, stage="grouping")


def test_working_resolution_caps_the_training_stages(tmp_path, capfd):
    """Views larger than scene.work_side are supervised and trained at the working size (one note says
    so), the colour stage at image_scale of it; the scene's own size stays what export renders use."""
    from h2g_points.scene import load_scene
    from h2g_points.scene.resolution import load_working_scene, working_config
    from h2g_points.scene.synth import make_synthetic_scene
    from h2g_points.supervision import load_supervision
    from h2g_points.supervision.pipeline import supervise_scene
    from h2g_points.train.pipeline import train

    scene_dir = tmp_path / "scene"
    make_synthetic_scene(scene_dir, preset="tabletop", seed=5, views=6, size=(256, 192))
    cfg = load_config(
        overrides=[*TINY, "scene.work_side=128", "colour.iterations=20", "grouping.iterations=20"]
    )
    assert working_config(cfg.scene).max_side == 128
    assert load_scene(scene_dir, cfg.scene).views[0].width == 256
    work = tmp_path / "work"
    supervise_scene(scene_dir, work, cfg)
    note = capfd.readouterr().err
    assert "views 256x192: supervision and training work at 128x96 (scene.work_side=128)" in note
    assert "the colour stage at 64x48" in note and "export renders keep 256x192" in note
    stems = [v.stem for v in load_working_scene(scene_dir, cfg.scene).views]
    assert load_supervision(WorkDir(work).supervision_file(stems[0])).leaf_labels.shape == (96, 128)
    reports = train(scene_dir, work, cfg, stage="all")
    assert reports["grouping"]["iterations"] == 20
    assert capfd.readouterr().err.count("supervision and training work at") <= 1  # once per process
    # work_side 0 or larger than the views: nothing is resized, no note
    for side in (0, 512):
        c = load_config(overrides=[f"scene.work_side={side}"])
        assert load_working_scene(scene_dir, c.scene).views[0].width == 256
    assert "work at" not in capfd.readouterr().err
