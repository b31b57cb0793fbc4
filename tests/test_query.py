"""Queries of an export: splat index, 3D point, feature threshold, pixel of a view."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from h2g_points.config import load_config
from h2g_points.errors import InputError
from h2g_points.export.pipeline import export_work
from h2g_points.export.query import load_export, pixel_query, query_rendered_pixel
from h2g_points.export.renders import label_maps, render_topk, vote_labels
from h2g_points.export.synthetic import planted_work
from h2g_points.splats import Splats


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("query")
    gt = planted_work(root / "work", n=2400, dim=16, scene_dir=root / "scene", splat_scale=0.06, seed=0)
    # planted features carry no supervision pairs (levels by the rule 'eps'); persistence drops the
    # chance splits of the planted blobs, so that levels follow the planted scales
    export_work(root / "work", root / "out", load_config(None, ["export.min_persistence=1.5"]))
    return root, gt, load_export(root / "out")


def camera(width=96, height=72):
    """Looks along +z at the planted cloud (coarse groups along x, medium along y)."""
    cam_from_world = np.eye(4)
    cam_from_world[:3, 3] = [-3.0, -1.0, 6.0]
    K = np.array([[60.0, 0, width / 2], [0, 60.0, height / 2], [0, 0, 1]])
    return SimpleNamespace(K=K, cam_from_world=cam_from_world, width=width, height=height)


def test_groups_of_splat_and_point(exported):
    _, gt, ex = exported
    for i in (0, 777, 1500, ex.num_splats - 1):
        groups = ex.groups_of_splat(i)
        assert [g.id for g in groups] == ex.labels[i].tolist()
        assert [g.name for g in groups] == ["coarse", "medium", "fine"]
        assert groups[0].size >= groups[1].size >= groups[2].size
        assert ex.nearest_splat(ex.xyz[i] + 1e-4) == i
        assert ex.groups_at_point(ex.xyz[i]) == groups
    with pytest.raises(InputError, match="max_distance"):
        ex.groups_at_point([100.0, 0, 0], max_distance=1.0)
    with pytest.raises(InputError, match="splat index"):
        ex.groups_of_splat(ex.num_splats)


def test_members_match_labels_and_tree(exported):
    _, _, ex = exported
    for node in range(len(ex.nodes)):
        m = ex.members(node)
        assert m.size == ex.nodes[node]["size"]
        level = ex.nodes[node]["level"]
        if level is not None:
            np.testing.assert_array_equal(ex.members(node, level), m)
        for c in ex.nodes[node]["children"]:
            assert np.isin(ex.members(c), m).all()
    np.testing.assert_array_equal(ex.members(0), np.arange(ex.num_splats))


def test_members_by_feature_threshold(exported):
    _, gt, ex = exported
    i = 100  # a clean splat (noise splats come last)
    z = ex.tangent[i].astype(np.float64)
    a = ex.affinity(z)
    np.testing.assert_allclose(a, np.exp(-((ex.tangent.astype(np.float64) - z) ** 2).sum(1)), rtol=1e-12)
    assert a[i] == 1.0
    # fine siblings are ~0.11 apart (affinity ~0.987), splats within one fine group ~0.014 (~0.9998)
    members = ex.members_like_splat(i, threshold=0.995)
    fine = ex.labels[:, 2] == ex.labels[i, 2]
    clean = gt.labels[:, 0] >= 0
    np.testing.assert_array_equal(np.sort(members), np.flatnonzero(fine & clean))
    # a looser threshold reaches the medium group
    loose = ex.members_by_feature(z, threshold=0.97)
    medium = ex.labels[:, 1] == ex.labels[i, 1]
    np.testing.assert_array_equal(np.sort(loose), np.flatnonzero(medium & clean))
    with pytest.raises(InputError, match="threshold"):
        ex.members_by_feature(z, 1.5)
    with pytest.raises(InputError, match="16 finite values"):
        ex.members_by_feature(z[:3], 0.5)


def test_vote_labels_by_summed_weight():
    labels = np.array([[0, 1], [0, 2], [0, 2], [-1, -1], [4, 5]], np.int32)
    ids = np.array([[[0, 1, 2, -1]], [[3, 4, -1, -1]], [[3, -1, -1, -1]]])
    weights = np.array([[[0.4, 0.35, 0.25, 0.0]], [[0.6, 0.1, 0, 0]], [[0.9, 0, 0, 0]]])
    out = vote_labels(ids, weights, labels)
    assert out.shape == (3, 1, 2)
    assert out[0, 0].tolist() == [0, 2]  # level 1: 2 has 0.35 + 0.25 > 0.4
    assert out[1, 0].tolist() == [4, 5]  # the unassigned splat does not vote
    assert out[2, 0].tolist() == [-1, -1]  # nobody with a label
    # nested: the fine vote is among the contributors of the coarse winner only
    labels2 = np.array([[0, 10], [0, 11], [1, 12]], np.int32)
    out2 = vote_labels(np.array([[0, 1, 2]]), np.array([[0.3, 0.3, 0.35]]), labels2)
    assert out2[0].tolist() == [0, 10]  # not 12, which has the largest single weight
    maps = label_maps(ids, weights, np.array([[0.9], [0.3], [0.9]]), labels, min_alpha=0.5)
    assert maps.dtype == np.uint16 and maps.shape == (2, 3, 1)
    assert maps[:, 0, 0].tolist() == [1, 3] and maps[:, 1, 0].tolist() == [0, 0]  # id + 1, low alpha 0


def _vote_reference(ids, weights, labels):
    """Brute force: every contributor's label scored by the summed weight of its label, per level."""
    out = np.full((ids.shape[0], labels.shape[1]), -1, np.int32)
    for p in range(ids.shape[0]):
        allowed = ids[p] >= 0
        for lvl in range(labels.shape[1]):
            lab = np.where(allowed, labels[np.maximum(ids[p], 0), lvl], -1)
            scores = [weights[p][lab == v].sum() if v >= 0 else -1.0 for v in lab]
            if max(scores) < 0:
                break
            out[p, lvl] = lab[int(np.argmax(scores))]
            allowed &= lab == out[p, lvl]
    return out


def test_vote_labels_matches_brute_force():
    rng = np.random.default_rng(5)
    coarse = rng.integers(-1, 3, size=40)
    labels = np.stack([coarse, np.where(coarse >= 0, coarse * 10 + rng.integers(0, 3, size=40), -1)], 1)
    ids = rng.integers(-1, 40, size=(500, 6))
    weights = rng.integers(0, 6, size=(500, 6)).astype(float)  # integers sum exactly: real ties
    got = vote_labels(ids, weights, labels.astype(np.int32), chunk=64)
    np.testing.assert_array_equal(got, _vote_reference(ids, weights, labels))


def test_vote_labels_core_matches_numpy():
    """The compiled vote against the numpy specification: integer weights (exact ties, broken by
    the earlier contributor), continuous float32 and float64 weights, int32 and int64 ids, more
    contributors than the numpy fast path's "first label holds half" shortcut covers."""
    from h2g_points.export import pixel_labels

    if pixel_labels._core() is None:
        pytest.skip("h2g_points.export._export_core is not built")
    rng = np.random.default_rng(11)
    coarse = rng.integers(-1, 4, size=300)
    mid = np.where(coarse >= 0, coarse * 10 + rng.integers(0, 3, size=300), -1)
    fine = np.where(mid >= 0, mid * 10 + rng.integers(-1, 4, size=300), -1)
    labels = np.stack([coarse, mid, np.where(fine >= mid * 10, fine, -1)], 1).astype(np.int32)
    for k, weights in (
        (6, rng.integers(0, 6, size=(4000, 6)).astype(float)),
        (8, rng.random((4000, 8)).astype(np.float32)),
        (16, rng.random((4000, 16))),
    ):
        ids = rng.integers(-1, 300, size=(4000, k))
        for dt in (np.int64, np.int32):
            fast = pixel_labels.vote_labels(ids.astype(dt), weights, labels)
            ref = pixel_labels.vote_labels(ids.astype(dt), weights, labels, method="numpy")
            np.testing.assert_array_equal(fast, ref)
    np.testing.assert_array_equal(
        pixel_labels.vote_labels(ids[:500, :6], weights[:500, :6], labels),
        _vote_reference(ids[:500, :6], weights[:500, :6], labels),
    )
    with pytest.raises(ValueError, match="past the last splat"):
        pixel_labels.vote_labels(np.array([[300]]), np.array([[1.0]]), labels)


def test_pixel_query_matches_render_and_field(exported):
    root, _, ex = exported
    view = camera()
    splats = Splats.load(root / "work" / "colour" / "splats.npz")
    ids, weights, alpha = render_topk(splats, view, 8)
    maps = label_maps(ids, weights, alpha, ex.labels, 0.5)
    covered = np.argwhere(alpha >= 0.5)
    assert len(covered) > 200
    from h2g_points.train.field import GroupingField

    field = GroupingField.load(root / "work")
    found = 0
    for y, x in covered[:: max(1, len(covered) // 25)]:
        hit = query_rendered_pixel(ex, ids, weights, alpha, (x, y), work=root / "work")
        assert [g.id + 1 for g in hit.groups] == maps[:, y, x].tolist()
        ref = field.ray_tangent(torch.from_numpy(ids[y, x][None]), torch.from_numpy(weights[y, x][None]))[0]
        np.testing.assert_allclose(hit.feature, ref.numpy(), atol=1e-6)
        # the pixel's feature, thresholded, finds splats of the pixel's own groups
        members = ex.members_by_feature(hit.feature, 0.95)
        if hit.groups[1] is not None and members.size:
            found += 1
            assert (ex.labels[members, 0] == hit.groups[0].id).all()
            assert np.mean(ex.labels[members, 1] == hit.groups[1].id) > 0.9
    assert found >= 15
    empty = np.argwhere(alpha < 1e-3)[0]
    hit = query_rendered_pixel(ex, ids, weights, alpha, (empty[1], empty[0]))
    assert hit.groups == [None, None, None]
    with pytest.raises(InputError, match="pixel"):
        query_rendered_pixel(ex, ids, weights, alpha, (view.width, 0))
    # the one-call form renders the view itself
    y, x = covered[len(covered) // 2]
    full = pixel_query(root / "out", view, (x, y))
    assert [g.id + 1 for g in full.groups] == maps[:, y, x].tolist()


def test_load_export_errors(tmp_path):
    with pytest.raises(InputError, match="run 'h2g-points export"):
        load_export(tmp_path)
