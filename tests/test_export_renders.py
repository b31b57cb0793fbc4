"""render-levels on a tiny synthetic scene: label maps through the rasteriser against the ground truth."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from h2g_points.config import Config
from h2g_points.export.pipeline import export_work
from h2g_points.export.renders import render_levels
from h2g_points.export.synthetic import write_work
from h2g_points.layout import OutDir, WorkDir

pytestmark = pytest.mark.slow  # a synthetic scene, an export and 4 views rendered: about 20 s


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """A 4-view tabletop scene; splats on its sparse points with features planted from its labels."""
    from scipy.spatial import cKDTree

    from h2g_points.scene.synth import make_synthetic_scene

    root = tmp_path_factory.mktemp("renders")
    scene = root / "scene"
    make_synthetic_scene(scene, preset="tabletop", seed=0, views=4, size=(96, 72))
    with np.load(scene / "gt" / "point_labels.npz") as f:
        xyz, gt = f["xyz"].astype(np.float32), f["labels"]
    rng = np.random.default_rng(0)
    dim = 16
    feats = np.zeros((len(xyz), dim))
    for k, norm in enumerate((1.5, 0.5, 0.15)):
        ids = np.unique(gt[:, k])
        off = rng.standard_normal((len(ids), dim))
        off *= norm / np.linalg.norm(off, axis=1, keepdims=True)
        feats += off[np.searchsorted(ids, gt[:, k])]
    feats += rng.standard_normal(feats.shape) * 0.01 / np.sqrt(dim)
    dist, _ = cKDTree(xyz).query(xyz, k=4)
    work = root / "work"
    write_work(work, xyz, feats, colors=rng.uniform(0, 1, (len(xyz), 3)), splat_scale=1.0)
    # splat sizes from the spacing of the sparse points (as scene initialisation does)
    with np.load(WorkDir(work).splats_file) as f:
        arrays = dict(f)
    arrays["scales"] = np.repeat(0.5 * dist[:, 1:].mean(axis=1, keepdims=True), 3, axis=1).astype(np.float32)
    arrays["opacities"] = np.full(len(xyz), 0.9, np.float32)
    np.savez(WorkDir(work).splats_file, **arrays)
    WorkDir(work).bind_scene(scene)
    cfg = Config()
    cfg.export.min_cluster_size = cfg.export.min_samples = 10
    out = root / "out"
    export_work(work, out, cfg)
    written = render_levels(out, cfg, views="all")
    return root, cfg, written


def test_every_view_and_level_written(rendered):
    root, _, written = rendered
    o = OutDir(root / "out")
    stems = [f"frame_{i:04d}" for i in range(4)]
    assert len(written) == 4 * 3 * 2
    for stem in stems:
        for k in range(3):
            lab = cv2.imread(str(o.render_label(stem, k)), cv2.IMREAD_UNCHANGED)
            assert lab.dtype == np.uint16 and lab.shape == (72, 96)
            ov = cv2.imread(str(o.render_overlay(stem, k)), cv2.IMREAD_UNCHANGED)
            assert ov.dtype == np.uint8 and ov.shape == (72, 96, 3)
    assert not list(o.renders_dir.rglob(".*tmp*"))


def test_label_maps_follow_hierarchy_and_ground_truth(rendered):
    root, _, _ = rendered
    o = OutDir(root / "out")
    doc = json.loads(o.hierarchy_json.read_text())
    parent = {n["id"]: n["parent"] for n in doc["nodes"]}

    def is_ancestor(a, b):  # node a is b or above it
        while b is not None:
            if a == b:
                return True
            b = parent[b]
        return False

    scene = root / "scene"
    purities = []
    for stem in [f"frame_{i:04d}" for i in range(4)]:
        maps = [
            cv2.imread(str(o.render_label(stem, k)), cv2.IMREAD_UNCHANGED).astype(np.int64) for k in range(3)
        ]
        assert (maps[0] > 0).mean() > 0.3
        for k in range(2):  # nested per pixel: the level-k label is an ancestor of the level-k+1 label
            pairs = np.unique(np.stack([maps[k][maps[k + 1] > 0], maps[k + 1][maps[k + 1] > 0]], 1), axis=0)
            assert all(is_ancestor(a - 1, b - 1) for a, b in pairs)
            assert ((maps[k + 1] > 0) <= (maps[k] > 0)).all()
        for k in range(3):
            gt = cv2.imread(str(scene / "gt" / "masks" / stem / f"level_{k}.png"), cv2.IMREAD_UNCHANGED)
            sel = (maps[k] > 0) & (gt > 0)
            # purity: each rendered group is mostly one ground-truth group
            pred, true = maps[k][sel], gt[sel]
            agree = 0
            for g in np.unique(pred):
                agree += np.bincount(true[pred == g]).max()
            purities.append(agree / sel.sum())
    # bounded by how well a few hundred sparse points' splats cover the objects (0.82 when written)
    assert np.mean(purities) > 0.7, purities


def test_label_maps_equal_ground_truth_point_labels_rendered_alike(rendered):
    """The exported groups match the planted ones point by point, so their renders must match too."""
    from h2g_points.export.renders import label_maps, render_topk
    from h2g_points.scene import load_scene
    from h2g_points.splats import Splats

    root, cfg, _ = rendered
    o = OutDir(root / "out")
    with np.load(root / "scene" / "gt" / "point_labels.npz") as f:
        gt = f["labels"]
    with np.load(o.features) as f:
        ours = f["labels"]
    splats = Splats.load(WorkDir(root / "work").splats_file)
    for view in load_scene(root / "scene").views:
        ids, weights, alpha = render_topk(splats, view, cfg.export.render_top_k)
        ref = label_maps(ids, weights, alpha, gt, cfg.export.render_min_alpha).astype(np.int64)
        for k in range(3):
            mine = cv2.imread(str(o.render_label(view.stem, k)), cv2.IMREAD_UNCHANGED).astype(np.int64)
            np.testing.assert_array_equal(mine > 0, ref[k] > 0)
            # our node id -> the planted id most of its splats carry
            to_gt = {g: np.bincount(gt[ours[:, k] == g, k]).argmax() for g in np.unique(ours[:, k])}
            sel = mine > 0
            mapped = np.array([to_gt[v - 1] + 1 for v in mine[sel]])
            assert np.mean(mapped == ref[k][sel]) > 0.95


def test_held_out_views_only_from_the_cli(rendered):
    root, _, _ = rendered
    out = root / "out2"
    import shutil

    shutil.copytree(root / "out" / "export", out / "export")
    OutDir(out).bind(root / "scene", root / "work")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "h2g_points",
            "render-levels",
            str(out),
            "--views",
            "held-out",
            "--set",
            "export.render_min_alpha=0.2",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    views = sorted(p.name for p in OutDir(out).renders_dir.iterdir() if p.is_dir())
    assert views == ["frame_0000"]  # the held-out view (beside renders/manifest.json)
    r = subprocess.run(
        [sys.executable, "-m", "h2g_points", "render-levels", str(root / "nope")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "run.json" in r.stderr and "Traceback" not in r.stderr
