"""3D Completeness: planted answers, a threshold case by hand, and the vectorised sweep against a loop."""

from __future__ import annotations

import numpy as np
import pytest

from h2g_points.errors import InputError
from h2g_points.eval.completeness import (
    affinity_map,
    completeness,
    iou_curve,
    mean_completeness,
    query_pixel,
    threshold_grid,
)


def test_threshold_grid_is_the_papers():
    t = threshold_grid()
    assert t.shape == (1000,) and t[0] == 0.0 and t[-1] == pytest.approx(0.99)
    assert np.all(np.diff(t) > 0)
    with pytest.raises(InputError, match="eval.thresholds"):
        threshold_grid(0)


def test_iou_curve_by_hand():
    scores = np.array([0.9, 0.8, 0.3, 0.1])
    gt = np.array([True, True, False, True])
    iou = iou_curve(scores, gt, np.array([0.0, 0.5, 0.85, 0.95]))
    np.testing.assert_allclose(iou, [3 / 4, 2 / 3, 1 / 3, 0.0])
    # the threshold itself is included (score >= t)
    np.testing.assert_allclose(iou_curve(scores, gt, np.array([0.8])), [2 / 3])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_iou_curve_matches_a_loop(seed):
    rng = np.random.default_rng(seed)
    scores = np.round(rng.random((17, 23)), 2)  # ties on purpose
    gt = rng.random((17, 23)) < 0.3
    t = threshold_grid(200)
    ref = []
    for th in t:
        pred = scores >= th
        union = np.count_nonzero(pred | gt)
        ref.append(np.count_nonzero(pred & gt) / union if union else 0.0)
    np.testing.assert_allclose(iou_curve(scores, gt, t), ref)


def test_affinity_map_is_exp_of_squared_distance_to_the_query_pixel():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(5, 7, 4)).astype(np.float32)
    a = affinity_map(z, [3.7, 2.2])  # pixel (row 2, col 3)
    ref = np.exp(-np.sum((z.astype(np.float64) - z[2, 3].astype(np.float64)) ** 2, axis=-1))
    np.testing.assert_allclose(a, ref, rtol=1e-12)
    assert a[2, 3] == 1.0
    assert query_pixel([0.0, 0.0], 7, 5) == (0, 0)
    with pytest.raises(InputError, match="click_position"):
        affinity_map(z, [7.0, 1.0])
    with pytest.raises(InputError, match=r"\[H, W, D\]"):
        affinity_map(z[0], [1.0, 1.0])


def _nested_views(n_views=3, seed=0):
    """Views with a fine mask inside a coarse mask and features at fixed distances from the query."""
    rng = np.random.default_rng(seed)
    maps, fine, coarse = [], [], []
    for _ in range(n_views):
        h, w = 20 + rng.integers(0, 5), 30 + rng.integers(0, 5)
        yy, xx = np.mgrid[:h, :w]
        c = (rng.integers(8, 12), rng.integers(12, 18))
        r = np.hypot(yy - c[0], xx - c[1])
        f, co = r < 3, r < 7
        z = np.zeros((h, w, 3))
        z[~f & co] = [0.5, 0, 0]  # exp(-0.25) = 0.78
        z[~co] = [0, 2.0, 0]  # exp(-4) = 0.018
        maps.append(affinity_map(z, [c[1] + 0.5, c[0] + 0.5]))
        fine.append(f)
        coarse.append(co)
    return maps, {"fine": fine, "coarse": coarse}


def test_perfect_score_maps_give_one_at_both_settings_and_ctr_one():
    maps, gt = _nested_views()
    res = completeness(maps, gt, threshold_grid())
    for lv in res.levels.values():
        assert lv.view_wise == [1.0, 1.0, 1.0]
        assert lv.level_wise == [1.0, 1.0, 1.0]
        assert lv.ctr == 1.0
    assert res.view_wise_mean == res.level_wise_mean == res.ctr_mean == 1.0
    assert (
        np.exp(-4)
        < res.levels["coarse"].level_threshold
        <= np.exp(-0.25)
        < res.levels["fine"].level_threshold
    )


def test_level_wise_threshold_shared_across_views_by_hand():
    # view A is perfect for t in (0.4, 0.6], view B for t in (0.05, 0.25]: no shared perfect threshold
    a = np.array([[0.6, 0.4, 0.1]])
    b = np.array([[0.3, 0.25, 0.05]])
    gt = {"fine": [np.array([[True, False, False]]), np.array([[True, True, False]])]}
    res = completeness([a, b], gt, threshold_grid())
    lv = res.levels["fine"]
    assert lv.view_wise == [1.0, 1.0]
    assert 0.4 < lv.view_thresholds[0] <= 0.6 and 0.05 < lv.view_thresholds[1] <= 0.25
    # best shared: t in (0.1, 0.25] gives A 1/2 and B 1 (sum 1.5, beating 1.0 and 4/3)
    assert 0.1 < lv.level_threshold <= 0.25
    np.testing.assert_allclose(lv.level_wise, [0.5, 1.0])
    assert lv.ctr == pytest.approx(0.75)


def test_missing_views_and_levels_are_ignored():
    maps, gt = _nested_views()
    gt["coarse"][1] = None
    gt["medium"] = [None, None, None]
    res = completeness(maps, gt, threshold_grid(100))
    assert set(res.levels) == {"fine", "coarse"}
    assert res.levels["coarse"].views == [0, 2]
    other = completeness(
        maps, {"fine": [np.zeros_like(m, bool) | (m > 2) for m in maps]}, threshold_grid(100)
    )
    mean = mean_completeness([res, other])
    assert mean["levels"]["coarse"]["queries"] == 1 and mean["levels"]["fine"]["queries"] == 2
    assert mean["levels"]["coarse"]["view_wise"] == 1.0
    assert mean["levels"]["fine"]["view_wise"] == pytest.approx(0.5)  # other: empty gt -> IoU 0
    with pytest.raises(InputError, match="one mask"):
        completeness(maps, {"fine": gt["fine"][:2]}, threshold_grid(10))


def test_imperfect_maps_score_below_one():
    maps, gt = _nested_views()
    rng = np.random.default_rng(3)
    noisy = [rng.random(m.shape) for m in maps]
    res = completeness(noisy, gt, threshold_grid())
    assert res.view_wise_mean < 0.9
    assert res.level_wise_mean <= res.view_wise_mean + 1e-12
