"""The export's linkage tree, its supervision-driven levels and the propagation to unseen splats."""

from __future__ import annotations

import numpy as np
import pytest

from h2g_points.config import ExportConfig
from h2g_points.export.hierarchy import GroupTree
from h2g_points.export.levels import (
    _together,
    labels_from_cuts,
    path_level,
    together_cuts,
    together_scores,
)
from h2g_points.export.linkage import (
    _weighted_average_linkage,
    _weighted_ward_linkage,
    condense,
    kmeans,
    linkage_tree,
)
from h2g_points.export.propagate import propagate_features, propagate_groups


def test_weighted_average_linkage_equals_unweighted_on_repeated_points():
    """UPGMA over points with integer weights = UPGMA over the multiset (each point repeated)."""
    from scipy.cluster.hierarchy import linkage

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(9, 3))
    w = rng.integers(1, 4, 9)
    weighted = _weighted_average_linkage(pts, w.astype(np.float64))
    rep = np.repeat(pts, w, axis=0)
    plain = linkage(rep, method="average")
    heights = np.sort(plain[:, 2][plain[:, 2] > 1e-12])
    np.testing.assert_allclose(np.sort(weighted[:, 2]), heights, rtol=1e-9)
    # equal weights: scipy itself
    np.testing.assert_allclose(
        _weighted_average_linkage(pts, np.ones(9))[:, 2], linkage(pts, "average")[:, 2]
    )


def test_weighted_ward_linkage_equals_scipy_on_repeated_points():
    """Ward over points with integer weights = scipy's Ward over the multiset (each point repeated):
    the same merge heights, zero-height merges of the repeats aside."""
    from scipy.cluster.hierarchy import linkage

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(10, 3))
    w = rng.integers(1, 4, 10)
    rep = linkage(np.repeat(pts, w, axis=0), method="ward")
    heights = np.sort(rep[:, 2][rep[:, 2] > 1e-12])
    np.testing.assert_allclose(
        np.sort(_weighted_ward_linkage(pts, w.astype(np.float64))[:, 2]), heights, rtol=1e-9
    )
    np.testing.assert_allclose(_weighted_ward_linkage(pts, np.ones(10))[:, 2], linkage(pts, "ward")[:, 2])


def test_kmeans_is_deterministic_and_separates_blobs():
    rng = np.random.default_rng(1)
    centres = np.array([[0.0, 0], [5, 0], [0, 5]])
    x = np.concatenate([c + 0.1 * rng.normal(size=(200, 2)) for c in centres])
    a = kmeans(x, 3, seed=0)
    np.testing.assert_array_equal(a, kmeans(x, 3, seed=0))
    truth = np.repeat(np.arange(3), 200)
    assert len({(int(p), int(t)) for p, t in zip(a, truth)}) == 3  # one cluster per blob


def _blobs(sizes, centres, spread=0.05, seed=0):
    rng = np.random.default_rng(seed)
    x = np.concatenate(
        [np.asarray(c) + spread * rng.normal(size=(n, len(c))) for n, c in zip(sizes, centres)]
    )
    return x.astype(np.float32)


def test_linkage_tree_partitions_every_node_and_finds_nested_blobs():
    # two coarse groups, each of two fine blobs
    centres = [(0, 0, 0), (0.6, 0, 0), (5, 0, 0), (5.6, 0, 0)]
    x = _blobs([120, 80, 100, 90], centres)
    tree = linkage_tree(x, ExportConfig(superpoints=60))
    truth_fine = np.repeat(np.arange(4), [120, 80, 100, 90])
    # every node is partitioned by its children, sizes agree with the leaves
    counts = np.bincount(tree.leaf, minlength=tree.num_nodes)
    for n in range(tree.num_nodes):
        if tree.children[n]:
            assert counts[n] == 0
            assert sum(tree.size[c] for c in tree.children[n]) == tree.size[n]
    assert tree.size[0] == x.shape[0]
    # each blob is one node
    table = tree.ancestor_table()
    for b in range(4):
        members = truth_fine == b
        best = 0.0
        for n in range(tree.num_nodes):
            inside = (table[tree.leaf] == n).any(axis=1)
            iou = (inside & members).sum() / (inside | members).sum()
            best = max(best, iou)
        assert best > 0.99, b


def test_condense_drops_small_sides_and_unpersistent_clusters():
    # a dendrogram over 4 superpoints: (0,1) at 1.0, (2,3) at 1.1, both at 10
    Z = np.array([[0, 1, 1.0, 2], [2, 3, 1.1, 2], [4, 5, 10.0, 4]])
    weight = np.array([50.0, 40.0, 60.0, 5.0])
    centres = np.array([[0.0], [1.0], [10.0], [11.0]])
    sp = np.repeat(np.arange(4), weight.astype(int))  # the superpoint of each of the 155 splats
    tree = condense(Z, weight, centres, sp, np.arange(155), 155, 30, 1.0)
    # root splits at 10 into {0,1} (which splits at 1.0 into 0 and 1) and {2,3} (3 too small: no split)
    assert tree.num_nodes == 5
    assert sorted(tree.eps[1:].tolist()) == [1.0, 1.0, 10.0, 10.0]
    np.testing.assert_array_equal(tree.size, [155, 90, 65, 50, 40])
    # persistence 20: the {0,1} cluster lives from 10 down to 1.0 (factor 10 < 20): dropped
    flat = condense(Z, weight, centres, sp, np.arange(155), 155, 30, 20.0)
    assert flat.num_nodes == 4 and all(p == 0 for p in flat.parent[1:])


def _chain_tree(leaf=(3, 3, 4, 4, 2, 2)):
    """root 0 -> {1, 2}; 1 -> {3, 4}; six splats (by default)."""
    parent = np.array([-1, 0, 0, 1, 1], np.int32)
    leaf = np.array(leaf, np.int32)
    children = [[1, 2], [3, 4], [], [], []]
    tree = GroupTree(
        parent=parent,
        depth=np.array([0, 1, 1, 2, 2], np.int32),
        eps=np.array([np.inf, 2.0, 2.0, 1.0, 1.0]),
        step=np.array([-1, 0, 0, 1, 1], np.int32),
        size=np.zeros(5, np.int64),
        leaf=leaf,
        children=children,
    )
    tree.recount()
    return tree


def test_together_relation_by_level():
    # one tree: root 4 -> {0, 5}; 5 -> {1, 2}; and leaf 3 a tree of its own
    parents = np.array([4, 5, 5, -1, -1, 4])
    tog = _together(parents, 4, 3)
    assert tog[0, 0, 1] and tog[0, 1, 2] and not tog[0, 0, 3]  # level 0: same tree
    assert tog[1, 1, 2] and not tog[1, 1, 0]  # leaves 1, 2 meet at depth 1 of 2: the middle level
    assert not tog[2, 1, 2] and tog[2, 2, 2] and tog[:, 3, 3].all()  # the finest level: the same leaf
    # a chair: root 3 -> {0, 1, 2} has one level fewer than asked: the root is coarse and middle
    chair = _together(np.array([3, 3, 3, -1]), 3, 3)
    assert chair[0, 0, 1] and chair[1, 0, 1] and not chair[2, 0, 1]


def test_path_level():
    assert path_level(0, 1, 3) == 1.0 and path_level(1, 1, 3) == 2.0  # a 2-level tree under 3 levels
    assert path_level(1, 2, 3) == 1.0 and path_level(2, 4, 3) == 1.0 and path_level(1, 4, 3) == 0.5


def test_levels_follow_what_the_views_hold_together():
    tree = _chain_tree()
    # one view: splats 0-3 (groups 3, 4) lie in one 2D leaf, splats 4-5 (group 2) in another tree
    forests = {0: (np.array([-1, -1]), 2)}
    pairs = {
        "view": np.zeros(6, np.int32),
        "splat": np.arange(6, dtype=np.int32),
        "leaf": np.array([0, 0, 0, 0, 1, 1], np.int32),
        "weight": np.ones(6, np.float32),
    }
    scores = together_scores(tree, pairs, forests, 2)
    assert scores[0, 0] == 0.0  # the root's children (1 and 2) are in different 2D trees
    assert scores[1, 0] == 1.0 and scores[1, 1] == 1.0  # node 1's children share one leaf
    cuts = together_cuts(tree, scores, 0.5)
    assert np.flatnonzero(cuts[0]).tolist() == [1, 2] and np.flatnonzero(cuts[1]).tolist() == [1, 2]
    labels = labels_from_cuts(tree, cuts)
    np.testing.assert_array_equal(labels[:, 0], [1, 1, 1, 1, 2, 2])


def test_level_scope_looks_past_a_split_that_peels_a_small_piece_off():
    # the table (node 3, six splats) and the bricks (node 4, three) lie in two 2D trees; the tree's
    # first split peels one more table splat (node 2) off both
    tree = _chain_tree([3, 3, 3, 3, 3, 3, 4, 4, 4, 2])
    forests = {0: (np.array([-1, -1]), 2)}
    pairs = {
        "view": np.zeros(10, np.int32),
        "splat": np.arange(10, dtype=np.int32),
        "leaf": np.array([0] * 6 + [1] * 3 + [0], np.int32),
        "weight": np.ones(10, np.float32),
    }
    own = together_scores(tree, pairs, forests, 2, scope="children")
    assert own[0, 0] == pytest.approx(6 / 9) and own[1, 0] == 0.0  # piece x (table + bricks); table x bricks
    # 'children': the root stays whole at level 0 (table and bricks one group)
    assert np.flatnonzero(together_cuts(tree, own, 0.5)[0]).tolist() == [0]
    # 'subtree': the root's pairs are mostly table x bricks (apart): 6 of 9 + 18 -> 0.22
    sub = together_scores(tree, pairs, forests, 2, scope="subtree")
    assert sub[0, 0] == pytest.approx(6 / 27) and sub[1, 0] == 0.0
    assert np.flatnonzero(together_cuts(tree, sub, 0.5)[0]).tolist() == [2, 3, 4]
    both = together_scores(tree, pairs, forests, 2, scope="both")
    np.testing.assert_allclose(both, np.fmin(own, sub))
    with pytest.raises(ValueError, match="scope"):
        together_scores(tree, pairs, forests, 2, scope="all")
    # the default (of the function and of the config) reads both: the bricks come apart at level 0
    assert ExportConfig().level_scope == "both"
    default = together_scores(tree, pairs, forests, 2)
    np.testing.assert_array_equal(default, both)
    assert np.flatnonzero(together_cuts(tree, default, 0.5)[0]).tolist() == [2, 3, 4]


def test_propagation_takes_the_neighbours_group_and_stops_at_the_radius():
    xyz = np.array([[0, 0, 0], [0.1, 0, 0], [5, 0, 0], [5.1, 0, 0], [0.05, 0.02, 0], [50, 0, 0]], float)
    leaf = np.array([1, 1, 2, 2, -1, -1], np.int32)
    fill = np.array([False, False, False, False, True, True])
    new, prop = propagate_groups(xyz, leaf, fill, k=3, radius=1.0)
    assert new[4] == 1 and new[5] == -1
    np.testing.assert_array_equal(prop, [False, False, False, False, True, False])
    feats = np.array([[1.0], [1.0], [3.0], [3.0], [9.0], [9.0]])
    out = propagate_features(xyz, feats, fill, k=2, radius=1.0)
    assert out[4, 0] == pytest.approx(1.0) and np.isnan(out[5, 0])
