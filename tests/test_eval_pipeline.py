"""Synthetic queries, 3D point metrics and ``evaluate`` end to end on a planted plane scene."""

from __future__ import annotations

import json
import types

import numpy as np
import pytest
from _eval_plane import (
    LEVELS,
    PlaneRenderer,
    label_maps,
    make_cameras,
    plane_points,
    write_points_levels,
    write_synthetic_gt,
)

from h2g_points.config import load_config
from h2g_points.errors import InputError
from h2g_points.eval.garfield import project, read_query_set, write_query_set
from h2g_points.eval.pipeline import evaluate
from h2g_points.eval.points import point_metrics, read_points_levels
from h2g_points.eval.synthetic import build_queries, write_garfield_annotations


def _cfg(**over):
    items = [f"eval.{k}={v}" for k, v in {"budget_seeds": 10, **over}.items()]
    return load_config(None, items)


def test_build_queries_pick_visible_points_and_their_groups():
    cams = make_cameras(4)
    xyz, labels = plane_points()
    qs = build_queries(cams, lambda i: label_maps(cams[i]), xyz, labels, n_queries=4, n_views=3, seed=0)
    assert len(qs) == 4
    assert len({int(labels[q.point, 1]) for q in qs}) == 4  # distinct finest nodes
    for q in qs:
        assert len(q.views) == 3 and q.views == sorted(q.views)
        for j, v in enumerate(q.views):
            x, y = q.clicks[j]
            uv, _ = project(xyz[q.point : q.point + 1], cams[v].K, cams[v].cam_from_world)
            np.testing.assert_allclose(uv[0], [x, y])
            lab = label_maps(cams[v])
            for k in (0, 1):
                assert lab[k, int(y), int(x)] == labels[q.point, k]
                np.testing.assert_array_equal(q.masks[k][j], lab[k] == labels[q.point, k])
    # a point hidden behind the camera or occluded is not used: move every point off the plane
    hidden = build_queries(cams, lambda i: label_maps(cams[i]), xyz * [1, 1, -1], labels, n_queries=4)
    assert hidden == []


def test_write_garfield_annotations_round_trips_through_the_reader(tmp_path):
    cams = make_cameras(4)
    write_synthetic_gt(tmp_path / "scene", cams)
    folders = write_garfield_annotations(tmp_path / "scene", tmp_path / "garfield", queries=3, cameras=cams)
    assert [f.name for f in folders] == ["query_0", "query_1", "query_2"]
    for f in folders:
        qs = read_query_set(f)
        assert qs.levels == LEVELS and len(qs.cameras) == 3
        for vi, cam in enumerate(qs.cameras):
            src = next(c for c in cams if np.allclose(c.cam_from_world, cam.cam_from_world, atol=1e-9))
            lab = label_maps(src)
            x, y = qs.clicks[vi]
            for k, name in enumerate(LEVELS):
                np.testing.assert_array_equal(qs.masks[name][vi], lab[k] == lab[k, int(y), int(x)])


def test_point_metrics_planted():
    rng = np.random.default_rng(0)
    gt_xyz, gt_labels = plane_points(300)
    splats = gt_xyz + rng.normal(scale=1e-3, size=gt_xyz.shape)
    # a perfect export: the same groups with other ids; -1 nowhere
    perfect = np.stack([gt_labels[:, 0] + 10, gt_labels[:, 1] * 7], axis=1)
    m = point_metrics(splats, perfect, gt_xyz, gt_labels, level_names=LEVELS)
    assert m["miou_any"] == 1.0 and m["miou_same_level"] == 1.0
    assert m["exported_groups"] == {"level_0": 2, "level_1": 4}
    assert m["levels"]["fine"]["groups"] == 4 and m["splats_matched"] == 300
    # levels swapped: any-level matching still finds every group, same-level does not
    swapped = point_metrics(splats, perfect[:, ::-1], gt_xyz, gt_labels, level_names=LEVELS)
    assert swapped["miou_any"] == 1.0 and swapped["miou_same_level"] < 1.0
    # one coarse group for everything: coarse IoU is the size share, fine groups worse
    coarse_only = point_metrics(splats, np.zeros((300, 1), int), gt_xyz, gt_labels, level_names=LEVELS)
    frac = np.bincount(gt_labels[:, 0])[1:] / 300
    assert coarse_only["levels"]["coarse"]["miou_any"] == pytest.approx(frac.mean())
    assert coarse_only["miou_same_level"] is None
    # unassigned splats (-1) and splats far from every GT point count against the groups
    far = splats.copy()
    far[gt_labels[:, 1] == 3] += 100.0
    lost = point_metrics(far, perfect, gt_xyz, gt_labels, level_names=LEVELS)
    assert lost["levels"]["fine"]["unmatched"] == 1 and lost["levels"]["fine"]["miou_any"] == pytest.approx(
        0.75
    )
    unassigned = perfect.copy()
    unassigned[:, 1] = -1
    assert point_metrics(splats, unassigned, gt_xyz, gt_labels)["levels"]["level_1"]["miou_any"] < 0.6


def _plane_scene(tmp_path, monkeypatch, n_views=5, n_test=None):
    cams = make_cameras(n_views)
    scene_dir = tmp_path / "scene"
    write_synthetic_gt(scene_dir, cams)
    test = cams[1:] if n_test is None else cams[:n_test]
    fake = types.SimpleNamespace(views=cams, test_views=test, root=scene_dir)
    import h2g_points.scene as scene_mod

    monkeypatch.setattr(scene_mod, "load_scene", lambda d, cfg=None: fake, raising=False)
    out = tmp_path / "out"
    xyz, labels = plane_points(400)
    export = np.stack([labels[:, 0], labels[:, 1]], axis=1).astype(np.int32)
    write_points_levels(out / "export" / "points_levels.ply", xyz, export)
    return cams, scene_dir, out


@pytest.mark.slow
def test_evaluate_synthetic_planted_features_score_one(tmp_path, monkeypatch):
    cams, scene_dir, out = _plane_scene(tmp_path, monkeypatch)
    render = PlaneRenderer()
    m = evaluate(out, scene_dir / "gt", _cfg(queries=3), render_fn=render)
    assert sorted(render.calls) == sorted({c.name for c in cams[1:]})  # each held-out view once
    comp = m["completeness"]
    assert comp["queries"] == 3
    assert comp["view_wise_mean"] == comp["level_wise_mean"] == comp["ctr_mean"] == 1.0
    rec = m["group_recall"]
    assert rec["native"] == {"miou": 1.0, "r@0.50": 1.0, "r@0.75": 1.0}
    assert rec["views"] == 4 and 6 <= rec["candidates_per_view"] <= 20
    assert rec["budgets"]["50"]["miou"] == 1.0 and rec["auc"]["500"]["miou"] == pytest.approx(0.95)
    assert m["points"]["miou_any"] == 1.0
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["completeness"]["view_wise_mean"] == 1.0 and saved["layout"] == "synthetic"
    md = (out / "metrics.md").read_text()
    assert "| **mean** | 1.000 | 1.000 | 1.000 |" in md and "AUC_2000" in md and "3D point metrics" in md
    assert read_points_levels(out / "export" / "points_levels.ply")[1].shape == (400, 2)


def test_evaluate_scrambled_features_score_low(tmp_path, monkeypatch):
    _, scene_dir, out = _plane_scene(tmp_path, monkeypatch, n_views=4)
    m = evaluate(out, scene_dir, _cfg(queries=2, max_recall_views=1), render_fn=PlaneRenderer(scramble=True))
    assert m["completeness"]["view_wise_mean"] < 0.8
    assert m["group_recall"]["native"]["miou"] < 0.8 and m["group_recall"]["views"] == 1


def test_too_few_held_out_views_draw_queries_from_all_views(tmp_path, monkeypatch):
    cams, scene_dir, out = _plane_scene(tmp_path, monkeypatch, n_views=4, n_test=2)
    render = PlaneRenderer()
    m = evaluate(out, scene_dir, _cfg(queries=2), render_fn=render)
    assert m["query_views_from"] == "all" and m["views"] == [c.name for c in cams[:2]]
    assert m["completeness"]["queries"] == 2 and m["group_recall"]["views"] == 2
    assert len(render.calls) == len(set(render.calls)) >= 3


@pytest.mark.slow
def test_evaluate_garfield_layout(tmp_path):
    cams = make_cameras(3)
    maps = [label_maps(c) for c in cams]
    clicks = []
    for m in maps:
        r, c = np.argwhere(m[1] == 5)[0]
        clicks.append((c + 0.5, r + 0.5))
    masks = {0: [m[0] == 2 for m in maps], 1: [m[1] == 5 for m in maps]}
    write_query_set(tmp_path / "gt" / "query_0", cams, clicks, masks, {0: "coarse", 1: "fine"})
    (tmp_path / "out").mkdir()
    m = evaluate(tmp_path / "out", tmp_path / "gt", _cfg(), render_fn=PlaneRenderer())
    assert m["layout"] == "garfield" and m["points"] is None
    assert m["completeness"]["levels"]["fine"]["view_wise"] == 1.0
    assert m["completeness"]["ctr_mean"] == 1.0
    assert m["group_recall"]["native"]["miou"] == 1.0 and m["group_recall"]["groups"] == 6
    # a transform given explicitly replaces the folder's own (here a wrong one: the views move)
    t = np.eye(4)
    t[0, 3] = 3.0
    moved = evaluate(
        tmp_path / "out", tmp_path / "gt", _cfg(max_recall_views=1), transform=t, render_fn=PlaneRenderer()
    )
    assert moved["completeness"]["view_wise_mean"] < 1.0


def test_evaluate_bad_inputs_name_the_path(tmp_path, monkeypatch):
    with pytest.raises(InputError, match="no such folder"):
        evaluate(tmp_path / "missing", tmp_path, _cfg(), render_fn=PlaneRenderer())
    (tmp_path / "out").mkdir()
    with pytest.raises(InputError, match="--gt .*: expected a synthetic scene's gt/ folder"):
        evaluate(tmp_path / "out", tmp_path, _cfg(), render_fn=PlaneRenderer())
    cams3 = make_cameras(3)
    write_query_set(
        tmp_path / "q", cams3, [(1.0, 1.0)] * 3, {0: [label_maps(c)[0] == 1 for c in cams3]}, {0: "coarse"}
    )
    with pytest.raises(InputError, match="no run.json"):
        evaluate(tmp_path / "out", tmp_path / "q", _cfg(), render_fn=None)
    cams, scene_dir, out = _plane_scene(tmp_path, monkeypatch, n_views=3)
    (out / "export" / "points_levels.ply").unlink()
    with pytest.raises(InputError, match="points_levels.ply: file not found"):
        evaluate(out, scene_dir, _cfg(queries=0, max_recall_views=1), render_fn=PlaneRenderer())
    (scene_dir / "gt" / "masks" / cams[1].stem / "level_1.png").unlink()
    with pytest.raises(InputError, match="level_1.png: file not found"):
        evaluate(out, scene_dir, _cfg(queries=1), render_fn=PlaneRenderer())
    with pytest.raises(InputError, match="eval.auc_budgets"):
        _cfg(auc_budgets=[400])


def test_cli_eval_reports_bad_gt_in_one_line(tmp_path, capsys):
    from h2g_points.cli import main

    (tmp_path / "out").mkdir()
    rc = main(["eval", str(tmp_path / "out"), "--gt", str(tmp_path / "nothing")])
    err = capsys.readouterr().err
    assert rc == 2 and err.strip().count("\n") == 0 and "--gt" in err


def test_evaluate_renders_through_the_trained_field_by_default(tmp_path):
    """OUT/run.json -> WORK: GroupingField.load(work).render_tangent on the real rasteriser."""
    import torch

    from h2g_points.layout import OutDir, WorkDir
    from h2g_points.splats import Splats
    from h2g_points.train.field import GroupingField

    work = WorkDir(tmp_path / "work")
    xyz, _ = plane_points(1500)
    n = len(xyz)
    Splats(
        means=torch.tensor(xyz, dtype=torch.float32),
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]] * n),
        scales=torch.full((n, 3), 0.05),
        opacities=torch.full((n,), 0.9),
        colors=torch.full((n, 3), 0.5),
    ).save(work.splats_file)
    GroupingField(n, feature_dim=8, generator=torch.Generator().manual_seed(0)).save_features(
        work.features_file
    )
    out = OutDir(tmp_path / "out")
    out.bind(tmp_path, work.root)
    cams = make_cameras(3)
    maps = [label_maps(c) for c in cams]
    clicks = [
        (float(np.argwhere(m[1] == 5)[0][1]) + 0.5, float(np.argwhere(m[1] == 5)[0][0]) + 0.5) for m in maps
    ]
    write_query_set(tmp_path / "gt", cams, clicks, {1: [m[1] == 5 for m in maps]}, {1: "fine"})
    m = evaluate(out.root, tmp_path / "gt", _cfg(max_recall_views=1))
    v = m["completeness"]["levels"]["fine"]["view_wise"]
    assert 0.0 < v <= 1.0 and m["group_recall"]["groups"] == 1 and m["group_recall"]["views"] == 1
    assert out.metrics_json.exists() and out.metrics_md.exists()
