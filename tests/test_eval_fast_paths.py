"""The evaluation's fast paths give the same numbers as their references.

- :func:`h2g_points.utils.hdbscan_tree.generic_single_linkage`, compiled and numpy backends, against
  ``hdbscan.HDBSCAN(algorithm="generic")``'s single-linkage tree, bit for bit (ties and duplicate
  points included);
- ``fit_tree`` + ``select`` against fresh ``HDBSCAN(cluster_selection_epsilon=eps)`` fits, and
  ``select``'s own excess-of-mass path and ``stability`` against hdbscan's ``get_clusters`` and
  ``compute_stability``;
- a subset's Gram matrix cut from its superset's (``subset_gram_exact``, ``submatrix``) against the
  subset's own product;
- group-recall candidates (``recursive_hdbscan``) of the fast path, on one thread and on several,
  against the first implementation (``method="reference"``), and so the recall metrics;
- the 3D Completeness sweep (one sort per map) against a loop over the thresholds.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from h2g_points.errors import InputError
from h2g_points.eval.completeness import completeness, iou_curve, threshold_grid
from h2g_points.eval.recall import group_recall, iou_matrix, recursive_hdbscan
from h2g_points.export.config import EPS_SCHEDULE
from h2g_points.utils.hdbscan_tree import (
    ClusterTree,
    Workspace,
    fit_tree,
    generic_single_linkage,
    native_core,
    select,
)


def _hdbscan_fit(x, min_cluster_size, min_samples, **kw):
    import hdbscan

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return hdbscan.HDBSCAN(
            min_cluster_size=min_cluster_size, min_samples=min_samples, core_dist_n_jobs=1, **kw
        ).fit(x)


def _points(kind: str, n: int, d: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if kind == "gauss":
        return rng.normal(size=(n, d))
    if kind == "ties":  # a coarse grid: many exactly equal distances and core distances
        return np.round(rng.normal(size=(n, d)) * 2.0) / 2.0
    if kind == "duplicates":  # repeated points: zero distances, zero core distances
        return rng.normal(size=(n, d))[rng.integers(0, max(1, n // 6), n)]
    # float32 features in float64, as the rendered tangent maps are: tight clusters
    centres = rng.integers(0, 4, size=(n, 1)).astype(np.float64)
    return (centres + 0.01 * rng.normal(size=(n, d))).astype(np.float32).astype(np.float64)


def _backend(name: str) -> str:
    if name == "native" and native_core() is None:
        pytest.skip("h2g_points.utils._hdbscan_core is not built (pip install -e .)")
    return name


@pytest.mark.parametrize("backend", ["numpy", "native"])
@pytest.mark.parametrize("kind", ["gauss", "ties", "duplicates", "clusters"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_generic_single_linkage_equals_hdbscan_bit_for_bit(kind, seed, backend):
    backend = _backend(backend)
    rng = np.random.default_rng(100 + seed)
    workspace = Workspace()
    sizes = [(int(rng.integers(200, 600)), int(rng.integers(2, 40)), 30), (45, 3, 30), (2, 4, 5), (300, 5, 1)]
    for n, d, ms in sizes:
        x = _points(kind, n, d, seed)
        ref = _hdbscan_fit(x, max(2, min(ms, n)), ms, algorithm="generic")._single_linkage_tree
        got = generic_single_linkage(x, ms, workspace, backend)  # one workspace, reused across sizes
        assert got.dtype == ref.dtype and got.shape == ref.shape
        assert np.array_equal(got, ref), (kind, seed, n, d, ms)


@pytest.mark.parametrize("kind", ["gauss", "ties", "duplicates", "clusters"])
def test_native_fast_loops_equal_the_first_implementation_bit_for_bit(kind):
    """The compiled core's windowed core distances and fused (AVX-512) Prim's loop against its first
    implementation (``portable=True``: nth_element over a bounded gather, the scalar loop), on sizes
    around the SIMD width and the window, every k up to n - 1 at the small sizes."""
    _backend("native")
    core = native_core()
    if not hasattr(core, "core_distances2"):
        pytest.skip("the compiled core predates core_distances2 (rebuild it)")
    rng = np.random.default_rng(7)
    for n in (2, 3, 8, 9, 17, 64, 250, 251, 263, 700):
        x = _points(kind, n, int(rng.integers(2, 12)), n)
        g = x @ x.T
        sq = np.einsum("ij,ij->i", x, x)
        ks = range(1, n) if n <= 17 else (1, 2, 30, 121, n - 1)
        for k in (k for k in ks if k <= n - 1):
            a = core.core_distances2(g, sq, k)
            b = core.core_distances2(g, sq, k, portable=True)
            assert np.array_equal(a, b), (kind, n, k)
            assert np.array_equal(core.mst(g, sq, k), core.mst(g, sq, k, portable=True)), (kind, n, k)


def test_gram_equals_numpys_matmul_bit_for_bit(monkeypatch):
    """``hdbscan_tree.gram`` (numpy's own syrk through ctypes, the triangle copied in tiles) is
    ``np.matmul(x, x.T)``, on every size (the ctypes path is forced down to 2 points)."""
    from h2g_points.utils import hdbscan_tree

    monkeypatch.setattr(hdbscan_tree, "_GRAM_MIN_POINTS", 2)
    rng = np.random.default_rng(3)
    for n, d in ((2, 1), (3, 5), (63, 64), (64, 7), (65, 256), (130, 33), (700, 256)):
        x = (rng.normal(size=(n, d)) * 10.0 ** rng.integers(-3, 3)).astype(np.float32).astype(np.float64)
        ref = np.matmul(x, x.T)
        out = np.full((n, n), np.nan)
        hdbscan_tree.gram(x, out)
        assert np.array_equal(out, ref), (n, d)
        core = native_core()
        if core is None or not hdbscan_tree.gram(x, out := np.full((n, n), np.nan), upper_only=True):
            continue
        sq = np.einsum("ij,ij->i", x, x)
        k = min(n - 1, 3)
        mst = core.mst(out, sq, k, upper_only=True)  # fills the lower triangle as it goes
        assert np.array_equal(out, ref), (n, d)
        assert np.array_equal(mst, core.mst(ref, sq, k)), (n, d)
        out = np.triu(ref)
        assert np.array_equal(core.mst(out, sq, k, portable=True, upper_only=True), core.mst(ref, sq, k))


@pytest.mark.parametrize("kind", ["gauss", "ties", "duplicates"])
def test_condense_equals_hdbscans_condense_tree_row_for_row(kind):
    from hdbscan._hdbscan_tree import condense_tree

    from h2g_points.utils.hdbscan_tree import condense

    _backend("native")
    rng = np.random.default_rng(7)
    for n in (2, 31, 250, 700):
        slt = generic_single_linkage(_points(kind, n, 6, n), int(rng.integers(1, 35)), backend="numpy")
        for mcs in (2, 5, 30, 120):
            ref = condense_tree(slt, mcs)
            got = condense(slt, mcs)
            assert got.dtype == ref.dtype and np.array_equal(got, ref), (kind, n, mcs)
    with pytest.raises(ValueError, match="single-linkage tree"):
        condense(np.array([[0.0, 5.0, 1.0, 2.0]]), 2)


def test_generic_single_linkage_backends_name_their_errors(monkeypatch):
    with pytest.raises(ValueError, match="backend"):
        generic_single_linkage(np.zeros((4, 2)), 2, backend="gpu")
    with pytest.raises(ValueError, match="at least 2 points"):
        generic_single_linkage(np.zeros((1, 2)), 2, backend="numpy")
    monkeypatch.setenv("H2G_HDBSCAN_CORE", "0")
    with pytest.raises(RuntimeError, match="not built"):
        generic_single_linkage(np.zeros((4, 2)), 2, backend="native")


@pytest.mark.parametrize("algorithm", ["generic", "best"])
def test_fit_tree_then_select_equals_a_fresh_fit_at_every_epsilon(algorithm):
    x = _points("clusters", 400, 8, 3)
    x[:200] += 0.05 * np.random.default_rng(4).normal(size=(200, 8))  # nested structure in two clusters
    tree = fit_tree(x, 30, 30, algorithm=algorithm)
    assert isinstance(tree, ClusterTree) and tree.splits
    for method in ("eom", "leaf"):
        for eps in (0.0, 0.002, 0.05, 0.5, 2.0):
            fresh = _hdbscan_fit(
                x, 30, 30, algorithm=algorithm, cluster_selection_method=method, cluster_selection_epsilon=eps
            )
            np.testing.assert_array_equal(select(tree, eps, method), fresh.labels_)
    flat = fit_tree(np.random.default_rng(0).normal(size=(40, 3)), 30, 30, algorithm=algorithm)
    assert not flat.splits and np.all(select(flat, 0.1) == -1)


@pytest.mark.parametrize("kind", ["gauss", "ties", "duplicates", "clusters"])
def test_stability_and_eom_select_equal_hdbscans_bit_for_bit(kind):
    """``stability`` (no structured sort) is ``compute_stability``, the same keys in the same order and
    the same bits; ``select``'s excess-of-mass path (cached per tree) gives ``get_clusters``' labels
    at every epsilon, its float subtree sums and its epsilon search included."""
    from hdbscan._hdbscan_tree import compute_stability, get_clusters

    from h2g_points.utils.hdbscan_tree import stability

    rng = np.random.default_rng(11)
    trees = 0
    for n in (40, 90, 250, 600, 1200):
        for mcs in (5, 30):
            x = _points(kind, n, int(rng.integers(2, 10)), n + mcs)
            if kind == "clusters":  # nested structure: more than one level of clusters
                x[: n // 2] += 0.004 * rng.normal(size=(n // 2, x.shape[1]))
            tree = fit_tree(x, mcs, mcs, algorithm="generic")
            ref = compute_stability(tree.condensed)
            got = stability(tree.condensed)
            assert list(got) == list(ref)
            assert all(np.float64(got[k]).tobytes() == np.float64(ref[k]).tobytes() for k in ref)
            if not tree.splits:
                continue
            trees += 1
            for eps in (*EPS_SCHEDULE, 1e-9, 0.7, 3.0, 1e3):
                want = get_clusters(
                    tree.condensed, dict(ref), "eom", False, False, float(eps), 0, float("inf")
                )[0]
                np.testing.assert_array_equal(select(tree, eps), want, err_msg=f"{kind} {n} {mcs} {eps}")
    assert trees >= 2


def test_subset_gram_is_cut_from_the_supersets_bit_for_bit():
    """The check ``subset_gram_exact`` runs, and ``submatrix`` (new array or ``out``) against
    ``np.ix_`` and against the subset's own ``gram``."""
    from h2g_points.utils import hdbscan_tree

    _backend("native")
    assert hdbscan_tree.subset_gram_exact(256) in (True, False)
    rng = np.random.default_rng(5)
    x = (rng.normal(size=(900, 48)) * 10.0 ** rng.integers(-2, 2, size=(1, 48))).astype(np.float32)
    x = x.astype(np.float64)
    g = np.empty((900, 900))
    hdbscan_tree.gram(x, g)
    for m in (1, 2, 61, 300, 511, 512, 700):
        pos = np.sort(rng.choice(900, m, replace=False))
        pos[: m // 2] = np.arange(m // 2) + 5  # a run of consecutive rows, copied whole
        pos = np.unique(pos)
        want = g[np.ix_(pos, pos)]
        assert np.array_equal(hdbscan_tree.submatrix(g, pos), want)
        out = np.full(2 * pos.size**2, np.nan)[: pos.size**2].reshape(pos.size, pos.size)
        assert hdbscan_tree.submatrix(g, pos, out) is not None and np.array_equal(out, want)
        if hdbscan_tree.subset_gram_exact(48) and pos.size >= 2:
            own = np.empty((pos.size, pos.size))
            hdbscan_tree.gram(np.ascontiguousarray(x[pos]), own)
            assert np.array_equal(own, want), m
    with pytest.raises(ValueError, match="out of range"):
        native_core().submatrix(g, np.array([0, 900]))


def test_nearest_centroid_with_kept_buffers_equals_the_plain_loop():
    from h2g_points.eval.recall import _nearest_centroid

    rng = np.random.default_rng(2)
    for dtype in (np.float32, np.float64):
        x = rng.normal(size=(5000, 24)).astype(dtype)
        buffers: dict = {}
        for m, k in ((5000, 3), (37, 9), (4000, 2)):
            idx = np.sort(rng.choice(5000, m, replace=False))
            c = rng.normal(size=(k, 24))
            want = _nearest_centroid(x, idx, c, chunk=1500)
            assert np.array_equal(_nearest_centroid(x, idx, c, chunk=1500, buffers=buffers), want)


def test_recursive_hdbscan_with_cut_gram_matrices_equals_without(monkeypatch):
    """Children's Gram matrices cut from their parents' (one process) give the candidates of a fresh
    product per tree, and some trees did take them."""
    from h2g_points.eval import recall
    from h2g_points.utils import hdbscan_tree

    _backend("native")
    x, _ = _view_features(3)
    kw = dict(min_size=30, max_points=2400, seed=3)  # every leaf sampled whole
    taken = []
    fit = hdbscan_tree.fit_tree

    def counting_fit(*a, gram_matrix=None, **k):
        taken.append(gram_matrix is not None)
        return fit(*a, gram_matrix=gram_matrix, **k)

    monkeypatch.setattr(hdbscan_tree, "fit_tree", counting_fit)
    got = recursive_hdbscan(x, EPS_SCHEDULE, **kw)
    if hdbscan_tree.subset_gram_exact(x.shape[1]):
        assert any(taken)
    monkeypatch.setattr(hdbscan_tree, "subset_gram_exact", lambda d: False)
    taken.clear()
    ref = recursive_hdbscan(x, EPS_SCHEDULE, **kw)
    assert not any(taken)
    assert len(got) == len(ref) and all(np.array_equal(a, b) for a, b in zip(got, ref))
    first = recursive_hdbscan(x, EPS_SCHEDULE, method="reference", **kw)
    assert len(got) == len(first) and all(np.array_equal(a, b) for a, b in zip(got, first))
    monkeypatch.setattr(recall, "_GRAM_KEEP_BYTES", 0)  # over the budget: no matrix kept
    low = recursive_hdbscan(x, EPS_SCHEDULE, **kw)
    assert len(low) == len(ref) and all(np.array_equal(a, b) for a, b in zip(low, ref))


def _view_features(seed: int, n: int = 2400, dim: int = 12) -> np.ndarray:
    """A planted three-level hierarchy (4 / 8 / 16 groups) with noise, float32 like a rendered view."""
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.normal(size=(dim, dim)))[0]
    fine = rng.integers(0, 16, n)
    feat = 1.0 * basis[fine // 4] + 0.3 * basis[4 + (fine // 2) % 4] + 0.08 * basis[8 + fine % 4]
    return (feat + 0.03 * rng.normal(size=feat.shape)).astype(np.float32), fine


@pytest.mark.parametrize("seed", [0, 1])
def test_recursive_hdbscan_fast_equals_the_reference(seed, monkeypatch):
    from h2g_points.eval import recall

    x, fine = _view_features(seed)
    kw = dict(min_size=30, max_points=500, seed=seed)  # subsampled leaves and nearest-centroid joins
    ref = recursive_hdbscan(x, EPS_SCHEDULE, method="reference", **kw)
    assert len(ref) > 10
    # trees of 100+ points go to the worker processes (the default threshold is for real views)
    monkeypatch.setattr(recall, "_PARALLEL_MIN_POINTS", 100)
    started = []
    executor = recall._Fitter._executor
    monkeypatch.setattr(recall._Fitter, "_executor", lambda self: started.append(1) or executor(self))
    for workers in (1, 3):
        got = recursive_hdbscan(x, EPS_SCHEDULE, workers=workers, **kw)
        assert len(got) == len(ref)
        assert all(np.array_equal(a, b) for a, b in zip(got, ref))
        assert bool(started) == (workers > 1)
    capped = recursive_hdbscan(x, EPS_SCHEDULE, max_nodes=7, workers=2, **kw)
    assert len(capped) == 7 and all(np.array_equal(a, b) for a, b in zip(capped, ref))
    groups = [fine == g for g in range(16)] + [fine // 4 == g for g in range(4)]
    a = group_recall(got, groups, [5, 20, 1000], seeds=5).summary(auc_budgets=[])
    b = group_recall(ref, groups, [5, 20, 1000], seeds=5).summary(auc_budgets=[])
    assert a == b
    with pytest.raises(InputError, match="method"):
        recursive_hdbscan(x, EPS_SCHEDULE, method="approximate")


def _iou_loop(scores, gt, thresholds):
    out = []
    for th in thresholds:
        pred = scores >= th
        union = np.count_nonzero(pred | gt)
        out.append(np.count_nonzero(pred & gt) / union if union else 0.0)
    return np.asarray(out)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_completeness_sweep_equals_a_loop_over_thresholds(seed):
    rng = np.random.default_rng(seed)
    t = threshold_grid(1000)
    maps, masks = [], {"a": [], "b": []}
    for v in range(3):
        s = rng.random((13, 19))
        s[rng.random(s.shape) < 0.3] = rng.choice(t, size=1)  # scores exactly on a threshold
        s[rng.random(s.shape) < 0.2] = 1.0
        maps.append(np.round(s, 2) if v == 1 else s)  # ties
        masks["a"].append(rng.random(s.shape) < 0.3)
        masks["b"].append(None if v == 2 else np.zeros(s.shape, bool) if v == 0 else s > 0.5)
    for s, g in zip(maps, masks["a"]):
        np.testing.assert_allclose(iou_curve(s, g, t), _iou_loop(s, g, t), rtol=0, atol=1e-12)
    res = completeness(maps, masks, t)
    for name, lv in res.levels.items():
        curves = np.stack([_iou_loop(maps[v], masks[name][v], t) for v in lv.views])
        np.testing.assert_allclose(lv.view_wise, curves.max(axis=1), rtol=0, atol=1e-12)
        assert lv.view_thresholds == [float(t[i]) for i in curves.argmax(axis=1)]
        shared = int(curves.sum(axis=0).argmax())
        assert lv.level_threshold == float(t[shared])
        np.testing.assert_allclose(lv.level_wise, curves[:, shared], rtol=0, atol=1e-12)


def test_evaluate_on_worker_processes_equals_the_first_implementation(tmp_path, monkeypatch):
    """``evaluate`` end to end: views on worker processes (num_threads=2) and in this process give the
    metrics of the first implementation of the candidates."""
    from _eval_plane import PlaneRenderer, label_maps, make_cameras

    from h2g_points.config import load_config
    from h2g_points.eval import pipeline
    from h2g_points.eval.garfield import write_query_set

    cams = make_cameras(3)
    maps = [label_maps(c) for c in cams]
    clicks = [(c + 0.5, r + 0.5) for r, c in (np.argwhere(m[1] == 5)[0] for m in maps)]
    masks = {0: [m[0] == 2 for m in maps], 1: [m[1] == 5 for m in maps]}
    write_query_set(tmp_path / "gt" / "query_0", cams, clicks, masks, {0: "coarse", 1: "fine"})
    (tmp_path / "out").mkdir()

    def run(threads: int) -> dict:
        cfg = load_config(None, ["eval.budget_seeds=5", f"num_threads={threads}"])
        m = pipeline.evaluate(tmp_path / "out", tmp_path / "gt", cfg, render_fn=PlaneRenderer(noise=0.08))
        return {k: m[k] for k in ("completeness", "group_recall")}

    on_workers, here = run(2), run(1)
    fast = pipeline.view_candidates
    monkeypatch.setattr(
        pipeline, "view_candidates", lambda *a, **k: fast(*a, **{**k, "method": "reference", "workers": 1})
    )
    reference = run(1)
    assert on_workers == here == reference
    rec = reference["group_recall"]
    assert rec["views"] == 3 and rec["candidates_per_view"] >= 5 and 0.99 < rec["native"]["miou"] < 1.0


def _low_rank_view(seed: int, n: int = 1500, dim: int = 64, rank: int = 12):
    """The planted hierarchy of ``_view_features`` with its noise inside a ``rank``-dimensional
    subspace of ``dim`` (as a rendered tangent map of the default field: 33 of 256), float32."""
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.normal(size=(dim, rank)))[0].T  # [rank, dim] orthonormal rows
    fine = rng.integers(0, 16, n)
    z = np.zeros((n, rank))
    z[np.arange(n), fine // 4] = 1.0
    z[np.arange(n), 4 + (fine // 2) % 4] += 0.3
    z[np.arange(n), 8 + fine % 4] += 0.08
    z += 0.03 * rng.normal(size=z.shape)
    h = z @ basis
    norm = np.linalg.norm(h, axis=1, keepdims=True)
    return (np.arcsinh(norm) * h / norm).astype(np.float32), fine  # a radial rescale keeps the span


def test_span_coordinates_keep_every_distance_in_fewer_dimensions():
    from scipy.spatial.distance import pdist

    from h2g_points.eval.recall import span_coordinates

    x, _ = _low_rank_view(0)
    y = span_coordinates(x)
    assert y.shape == (x.shape[0], 12) and y.dtype == np.float64
    d0, d1 = pdist(x.astype(np.float64)), pdist(y)
    assert np.max(np.abs(d0 - d1) / d0) < 1e-5  # float32 rounding of the map's own values
    full, _ = _view_features(0)  # noise in every direction: the features stay as given
    assert span_coordinates(full) is full


@pytest.mark.parametrize("seed", [0, 1])
def test_recursive_hdbscan_in_the_span_equals_the_reference_and_recovers_the_groups(seed, monkeypatch):
    from h2g_points.eval import recall

    x, fine = _low_rank_view(seed)
    kw = dict(min_size=30, max_points=500, seed=seed)
    ref = recursive_hdbscan(x, EPS_SCHEDULE, method="reference", **kw)
    monkeypatch.setattr(recall, "_PARALLEL_MIN_POINTS", 100)
    for workers in (1, 3):
        got = recursive_hdbscan(x, EPS_SCHEDULE, workers=workers, **kw)
        assert len(got) == len(ref) and all(np.array_equal(a, b) for a, b in zip(got, ref))
    given = recursive_hdbscan(x, EPS_SCHEDULE, span=False, **kw)  # in the 64 rendered dimensions
    groups = [fine == g for g in range(16)] + [fine // 4 == g for g in range(4)]
    a = group_recall(got, groups, [1000], seeds=1).summary(auc_budgets=[])["native"]["miou"]
    b = group_recall(given, groups, [1000], seeds=1).summary(auc_budgets=[])["native"]["miou"]
    assert a == pytest.approx(0.6, abs=0.05) and abs(a - b) < 0.01  # both 0.6 on these two seeds
    coarse = iou_matrix(got, groups[16:]).max(axis=0)  # the four coarse groups come out whole
    assert np.all(coarse > 0.95)
