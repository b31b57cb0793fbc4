"""Group recall: hand-made candidates, budget curves, the paper's AUCs, and recursive HDBSCAN on a
planted two-level hierarchy."""

from __future__ import annotations

import numpy as np
import pytest

from h2g_points.errors import InputError
from h2g_points.eval.recall import (
    budget_auc,
    group_recall,
    iou_matrix,
    pool_recall,
    recursive_hdbscan,
)
from h2g_points.export.config import EPS_SCHEDULE

BUDGETS = [50, 100, 150, 180, 300, 500, 750, 1000, 1500, 2000]


def test_eps_schedule_is_the_papers():
    assert EPS_SCHEDULE[0] == 0.5 and EPS_SCHEDULE[-1] == 0.002
    assert all(a > b for a, b in zip(EPS_SCHEDULE, EPS_SCHEDULE[1:]))
    assert {0.2, 0.1, 0.04, 0.02} <= set(EPS_SCHEDULE)


@pytest.mark.parametrize(
    "curve, auc500, auc2000",
    [
        # the paper's Table 8, teatime: Ours mIoU, Ours R@0.50, GARField* mIoU
        ([0.315, 0.519, 0.673, 0.733, 0.869, 0.869, 0.869, 0.869, 0.869, 0.869], 0.699, 0.826),
        ([0.328, 0.576, 0.769, 0.836, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0], 0.797, 0.949),
        ([0.203, 0.357, 0.419, 0.489, 0.610, 0.738, 0.794, 0.816, 0.819, 0.819], 0.506, 0.732),
    ],
)
def test_budget_auc_reproduces_the_papers_table(curve, auc500, auc2000):
    assert budget_auc(BUDGETS, curve, 500) == pytest.approx(auc500, abs=6e-4)
    assert budget_auc(BUDGETS, curve, 2000) == pytest.approx(auc2000, abs=6e-4)
    assert budget_auc([10, 20], [1.0, 1.0], 20) == pytest.approx(0.75)  # origin (0, 0) included
    with pytest.raises(InputError, match="AUC budget"):
        budget_auc(BUDGETS, curve, 400)


def _masks():
    a = np.zeros(40, bool)
    a[:10] = True
    b = np.zeros(40, bool)
    b[10:20] = True
    c1, c2, c3 = a.copy(), np.zeros(40, bool), a | b
    c2[10:15] = True
    return [a, b], [c1, c2, c3]


def test_iou_matrix_and_native_recall_by_hand():
    gts, cands = _masks()
    iou = iou_matrix(cands, gts)
    np.testing.assert_allclose(iou, [[1.0, 0.0], [0.0, 0.5], [0.5, 0.5]])
    # index arrays give the same
    np.testing.assert_allclose(iou_matrix([np.flatnonzero(c) for c in cands], gts), iou)
    s = group_recall(cands, gts, [1, 2, 3], seeds=10).summary(auc_budgets=[3])
    assert s["native"] == {"miou": 0.75, "r@0.50": 1.0, "r@0.75": 0.5}
    assert s["budgets"]["3"] == s["native"]  # K >= M uses every candidate
    assert s["candidates_per_view"] == 3 and s["groups"] == 2


def test_budget_curves_are_monotone_and_reach_native():
    rng = np.random.default_rng(0)
    gts = [rng.random(500) < p for p in (0.1, 0.2, 0.3)]
    cands = [rng.random(500) < rng.uniform(0.05, 0.4) for _ in range(60)] + gts[:2]
    res = group_recall(cands, gts, [1, 5, 10, 20, 40, 62, 100], seeds=100)
    per_seed = res.budget_best  # [S, B, G]
    assert np.all(np.diff(per_seed, axis=1) >= 0)  # every seed's curve is monotone
    s = res.summary(auc_budgets=[100])
    curve = [s["budgets"][k]["miou"] for k in s["budgets"]]
    assert all(a <= b + 1e-12 for a, b in zip(curve, curve[1:]))
    for k in ("62", "100"):
        assert s["budgets"][k] == pytest.approx(s["native"], abs=1e-12)
    assert s["native"]["r@0.75"] == pytest.approx(2 / 3)
    assert curve[0] < s["native"]["miou"]
    # seeds are reproducible, and a different base seed draws differently
    again = group_recall(cands, gts, [1, 5, 10, 20, 40, 62, 100], seeds=100)
    np.testing.assert_array_equal(again.budget_best, per_seed)
    other = group_recall(cands, gts, [1, 5, 10, 20, 40, 62, 100], seeds=100, base_seed=7)
    assert not np.array_equal(other.budget_best, per_seed)


def test_pool_recall_concatenates_views():
    gts, cands = _masks()
    r1 = group_recall(cands, gts, [1, 3], seeds=5)
    r2 = group_recall(cands[:1], gts, [1, 3], seeds=5)
    pooled = pool_recall([r1, r2]).summary(auc_budgets=[])
    assert pooled["groups"] == 4 and pooled["views"] == 2
    assert pooled["candidates_per_view"] == 2.0
    assert pooled["native"]["miou"] == pytest.approx((1.0 + 0.5 + 1.0 + 0.0) / 4)


def _planted(n_per=150, dim=8, seed=0):
    """Two coarse groups (1.0 apart), each of two fine groups (0.15 apart); returns features, groups."""
    rng = np.random.default_rng(seed)
    basis = np.eye(dim)
    feats, fine = [], []
    for g in range(4):
        centre = 1.0 * basis[g // 2] + 0.15 * basis[2 + g]
        feats.append(centre + 0.004 * rng.normal(size=(n_per, dim)))
        fine.append(np.full(n_per, g))
    x = np.concatenate(feats)
    fine = np.concatenate(fine)
    groups = [fine == g for g in range(4)] + [fine // 2 == c for c in range(2)]
    return x, groups


@pytest.mark.parametrize("max_points", [10000, 200])
def test_recursive_hdbscan_recovers_a_planted_hierarchy(max_points):
    x, groups = _planted()
    cands = recursive_hdbscan(x, EPS_SCHEDULE, min_size=30, max_points=max_points, seed=0)
    res = group_recall(cands, groups, [1000], seeds=1).summary(auc_budgets=[])
    assert res["native"]["miou"] == pytest.approx(1.0)
    # coarse groups come first (created at a larger epsilon) and candidates never repeat
    first = iou_matrix(cands[:2], groups[4:])
    assert np.allclose(np.sort(first.max(axis=1)), [1.0, 1.0])
    assert len({tuple(c) for c in cands}) == len(cands)
    assert all(c.size >= 30 for c in cands)


def test_cached_tree_selection_equals_a_fresh_fit():
    import hdbscan

    from h2g_points.eval.recall import _hdbscan_labels, _Leaf

    x, _ = _planted(n_per=80)
    leaf = _Leaf(np.arange(x.shape[0]), np.arange(x.shape[0]))
    _hdbscan_labels(x, leaf, 0.5, 30, 30)  # builds the tree
    assert leaf.tree is not None
    for eps in (0.5, 0.1, 0.01):
        cached = _hdbscan_labels(x, leaf, eps, 30, 30)
        fresh = hdbscan.HDBSCAN(
            min_cluster_size=30, min_samples=30, cluster_selection_epsilon=eps, algorithm="generic"
        ).fit(x)
        np.testing.assert_array_equal(cached, fresh.labels_)
    assert len(np.unique(cached)) == 4 and len(np.unique(_hdbscan_labels(x, leaf, 0.5, 30, 30))) == 2


def test_max_nodes_caps_and_bad_input_is_named():
    x, _ = _planted()
    assert len(recursive_hdbscan(x, EPS_SCHEDULE, max_nodes=3)) == 3
    with pytest.raises(InputError, match=r"features: expected \[N, D\]"):
        recursive_hdbscan(x[:, 0], EPS_SCHEDULE)
    bad = x.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InputError, match="finite"):
        recursive_hdbscan(bad, EPS_SCHEDULE)
    gts, cands = _masks()
    with pytest.raises(InputError, match="candidates"):
        iou_matrix([np.ones(39, bool)], gts)
