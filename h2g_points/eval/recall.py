"""Group recall (paper appendix B.2): candidates from recursive HDBSCAN on a rendered view.

Candidates. The view's tangent features are split recursively with HDBSCAN over the paper's
coarse-to-fine schedule of ``cluster_selection_epsilon`` (0.50 down to 0.002, ``EPS_SCHEDULE``).
At each epsilon every current leaf with enough pixels is clustered (``min_samples`` =
``min_cluster_size`` = 30); noise joins the nearest cluster; clusters under 30 pixels are dropped;
every accepted cluster is a candidate and a leaf for the next, smaller epsilons; generation stops at
10,000 candidates. A leaf that HDBSCAN leaves in one piece stays a leaf (it is not added twice).

Three choices of this implementation, for speed on a CPU (the paper does not say how it runs HDBSCAN
on ~10^5 pixels):

- HDBSCAN runs on at most ``max_points`` pixels of a leaf, a random subset drawn once per leaf (seeded);
  every pixel of the leaf that is not a clustered sample point (unsampled pixels and noise) is
  assigned to the nearest cluster centroid in tangent space. ``min_samples`` / ``min_cluster_size``
  apply to the sample, the 30-pixel minimum to the full pixel counts.
- A leaf's HDBSCAN tree (single linkage, condensed tree, stabilities) does not depend on epsilon, so
  it is built once per leaf and each epsilon only re-selects clusters from it (``hdbscan``'s
  ``get_clusters``); the labels equal a fresh ``HDBSCAN(cluster_selection_epsilon=eps).fit`` on the
  same sample (tested).
- The features are first moved to the coordinates of their own affine span
  (:func:`span_coordinates`, ``eval.feature_span``): a rendered tangent map of the default field is
  [H*W, 256] with rank 33 (a linear head over 32-d splat vectors, then a radial rescale), and every
  distance is kept to float32 rounding (8.6e-7 relative on a demo view) while each Gram matrix of
  the recursion costs 33/256 of its product in 256 dimensions. Rounding still breaks some of
  HDBSCAN's ties (mutual reachability distances are often equal) another way, so the candidates are
  not those of the 256 dimensions bit for bit (docs/METHOD.md section 5 has both measured).

How it is computed (the candidates do not depend on it; tested against the first implementation,
``method="reference"``): the trees come from :mod:`h2g_points.utils.hdbscan_tree`, which builds
hdbscan's ``generic`` single-linkage tree bit for bit with fewer passes over the n x n matrix; the
trees that one epsilon needs are built together on ``workers`` processes; a leaf whose tree has no
split at all is not selected from again (every epsilon would leave it whole). On one process, a
leaf whose HDBSCAN sample is all its pixels and whose tree was just built passes each child that is
all sampled too the child's rows and columns of its Gram matrix ``X X^T`` (the same bits as the
child's own product where :func:`h2g_points.utils.hdbscan_tree.subset_gram_exact`, checked at run
time), so the child's tree skips the product, the largest part of a tree's cost.

Scoring. For every ground-truth group the best IoU over the candidates; mIoU, R@0.50, R@0.75
(fraction of groups with best IoU >= 0.50 / 0.75). Native uses all candidates; a budget K samples
min(K, M) candidates at random, repeated for ``seeds`` seeds (seed ``base_seed + s``), and the metrics
are averaged over seeds. One random permutation per seed is cut at every K, so each seed's curve is
monotone in K. The AUC of a budget curve is the trapezoid area from an origin point (0, 0) to the
largest budget B, divided by B (the paper's AUC_500 and AUC_2000; checked against its Table 8).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from h2g_points.errors import InputError

RECALL_THRESHOLDS = (0.5, 0.75)


# ----------------------------------------------------------------------------------------------
# candidates


class _Leaf:
    __slots__ = ("idx", "sample", "tree", "done", "gram")

    def __init__(self, idx: np.ndarray, sample: np.ndarray):
        self.idx = idx  # int64 [n] indices into the points
        self.sample = sample  # int64 [s] positions into idx
        self.tree = None  # cached HDBSCAN tree of the sample (a ClusterTree, or the reference's tuple)
        self.done = False  # too small to split again, or its tree never splits
        self.gram = None  # the sample's Gram matrix, cut from its parent's, until its tree is built


SPAN_REL_TOL = 1e-7
"""A direction of the features' centred covariance is kept when its standard deviation is at least this
share of the largest one's (float32 maps carry rounding noise of ~6e-8 of their values)."""
SPAN_MAX_SHARE = 0.75
"""The features are moved to their span only when it has at most this share of their dimensions."""


def span_coordinates(x: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """The rows of ``x`` [N, D] in an orthonormal basis of their own affine span, float64 [N, r]; ``x``
    itself when the span has more than ``SPAN_MAX_SHARE`` of the D dimensions.

    Every Euclidean distance between rows is kept (the dropped directions hold no variance above
    ``SPAN_REL_TOL`` of the largest, float32 rounding), so HDBSCAN and the nearest centroids see the
    same geometry; a rendered tangent map of the default field is [H*W, 256] in a 33-dimensional
    span (a linear head over 32-d splat vectors, then a radial rescale), and every Gram matrix of
    the recursion costs r/D of its product in D dimensions. The covariance and its eigenvectors are
    computed on one BLAS thread, so the coordinates do not depend on the thread count."""
    n, d = x.shape
    if d < 8 or n < 2:
        return x
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1, user_api="blas"):
        mu = x.mean(axis=0, dtype=np.float64)
        cov = np.zeros((d, d))
        buf = np.empty((min(chunk, n), d))  # one buffer: fresh pages cost more than the products here
        for lo in range(0, n, chunk):
            b = buf[: min(chunk, n - lo)]
            np.subtract(x[lo : lo + chunk], mu, out=b)
            cov += b.T @ b
        w, v = np.linalg.eigh(cov)  # ascending
        if not w[-1] > 0:
            return x
        keep = np.flatnonzero(w > SPAN_REL_TOL**2 * w[-1])[::-1]
        if keep.size == 0 or keep.size > SPAN_MAX_SHARE * d:
            return x
        basis = np.ascontiguousarray(v[:, keep])
        out = np.empty((n, keep.size))
        for lo in range(0, n, chunk):
            b = buf[: min(chunk, n - lo)]
            np.subtract(x[lo : lo + chunk], mu, out=b)
            np.matmul(b, basis, out=out[lo : lo + chunk])
    return out


def _algorithm(n: int) -> str:
    return "generic" if n <= 8000 else "best"


def _fit_leaf(x, leaf: _Leaf, min_cluster_size: int, min_samples: int, workspace=None) -> None:
    """Build the leaf's HDBSCAN tree (``x``: its sample [S, D], or a function returning it)."""
    from h2g_points.utils.hdbscan_tree import fit_tree

    if callable(x):
        x = x()
    x = np.asarray(x, dtype=np.float64)  # as the reference fits (float32 maps: an exact cast)
    g, leaf.gram = leaf.gram, None
    leaf.tree = fit_tree(
        x, min_cluster_size, min_samples, algorithm=_algorithm(x.shape[0]), workspace=workspace, gram_matrix=g
    )


def _hdbscan_labels(x, leaf: _Leaf, eps: float, min_cluster_size: int, min_samples: int, workspace=None):
    """HDBSCAN labels of the leaf's sample ``x`` at ``eps`` (-1 noise), re-using the leaf's tree.
    ``x`` is the sample [S, D] or a function returning it (called only when a tree must be built).

    The condensed tree and its stabilities depend on min_cluster_size only, so they are computed once
    per leaf (:func:`h2g_points.utils.hdbscan_tree.fit_tree`); each epsilon then only runs the
    cluster selection, as ``HDBSCAN.fit`` does after building the same tree.
    """
    from h2g_points.utils.hdbscan_tree import select

    if leaf.tree is None:
        _fit_leaf(x, leaf, min_cluster_size, min_samples, workspace)
    return select(leaf.tree, eps, "eom", False)


def _hdbscan_labels_reference(x, leaf: _Leaf, eps: float, min_cluster_size: int, min_samples: int):
    """The first implementation of :func:`_hdbscan_labels` (an ``hdbscan.HDBSCAN`` fit per leaf, then
    ``get_clusters`` on its cached tree), kept as the reference that the fast path is tested and
    timed against (``recursive_hdbscan(..., method="reference")``)."""
    import hdbscan
    from hdbscan._hdbscan_tree import compute_stability, condense_tree, get_clusters

    if leaf.tree is not None:
        condensed, stability = leaf.tree
        return get_clusters(
            condensed,
            dict(stability),
            cluster_selection_method="eom",
            allow_single_cluster=False,
            cluster_selection_epsilon=float(eps),
        )[0]
    if callable(x):
        x = x()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # hdbscan/sklearn version chatter
        model = hdbscan.HDBSCAN(
            min_cluster_size=min_cluster_size,
            min_samples=min_samples,
            cluster_selection_epsilon=float(eps),
            algorithm=_algorithm(x.shape[0]),
            core_dist_n_jobs=1,
        ).fit(x)
    condensed = condense_tree(model._single_linkage_tree, min_cluster_size)
    leaf.tree = (condensed, compute_stability(condensed))
    return model.labels_


def _nearest_centroid(
    x: np.ndarray, idx: np.ndarray, centroids: np.ndarray, chunk: int = 32768, buffers: dict | None = None
) -> np.ndarray:
    """Index of the nearest centroid of every point x[idx] (gathered in chunks to bound memory).

    buffers: a dict that keeps the chunk's work arrays between calls (fewer fresh pages; the same
    products and the same arithmetic: ``c2 - 2 (xs @ c.T)``, the doubling in x's precision)."""
    out = np.empty(idx.size, dtype=np.int64)
    c = centroids.astype(x.dtype)
    c2 = np.sum(c.astype(np.float64) ** 2, axis=1)
    if buffers is None:
        for s in range(0, idx.size, chunk):
            xs = x[idx[s : s + chunk]]
            d = c2[None, :] - 2.0 * (xs @ c.T)
            out[s : s + chunk] = np.argmin(d, axis=1)
        return out
    rows, k = min(chunk, idx.size), c.shape[0]
    xs_buf = _buffer(buffers, "xs", rows * x.shape[1], x.dtype)
    p_buf = _buffer(buffers, "prod", rows * k, np.result_type(x.dtype, c.dtype))
    d_buf = _buffer(buffers, "d", rows * k, np.result_type(c2.dtype, p_buf.dtype))
    two = p_buf.dtype.type(2.0)  # 2.0 * (xs @ c.T) keeps the product's precision (a weak Python float)
    for s in range(0, idx.size, chunk):
        sub = idx[s : s + chunk]
        m = sub.size
        xs = xs_buf[: m * x.shape[1]].reshape(m, x.shape[1])
        np.take(x, sub, axis=0, out=xs, mode="clip")  # (indices in range; "raise" would buffer)
        prod = p_buf[: m * k].reshape(m, k)
        np.matmul(xs, c.T, out=prod)
        np.multiply(prod, two, out=prod)
        d = d_buf[: m * k].reshape(m, k)
        np.subtract(c2[None, :], prod, out=d)
        out[s : s + chunk] = np.argmin(d, axis=1)
    return out


def _buffer(buffers: dict, name: str, size: int, dtype) -> np.ndarray:
    """A flat work array of at least ``size`` elements of ``dtype``, kept in ``buffers``."""
    b = buffers.get(name)
    if b is None or b.dtype != dtype or b.size < size:
        b = buffers[name] = np.empty(max(size, 1), dtype=dtype)
    return b


class _GramPool:
    """Flat float64 buffers for the children's Gram matrices, handed back after their trees are
    built and reused (each fresh matrix would page-fault its memory in again): at most ``max_bytes``
    and 64 buffers wait, the largest kept."""

    def __init__(self, max_bytes: int):
        self.free: list[np.ndarray] = []
        self.bytes = 0
        self.max_bytes = max_bytes

    def take(self, m: int) -> np.ndarray:
        best = None
        for i, b in enumerate(self.free):
            if b.size >= m * m and (best is None or b.size < self.free[best].size):
                best = i
        if best is None:
            return np.empty((m, m))
        flat = self.free.pop(best)
        self.bytes -= flat.nbytes
        return flat[: m * m].reshape(m, m)

    def give(self, g: np.ndarray) -> None:
        flat = g
        while flat.base is not None:  # the whole buffer that g is a view of
            flat = flat.base
        if not isinstance(flat, np.ndarray) or flat.dtype != np.float64 or not flat.flags.c_contiguous:
            return
        self.free.append(flat.reshape(-1))
        self.bytes += flat.nbytes
        while self.free and (self.bytes > self.max_bytes or len(self.free) > 64):
            small = min(range(len(self.free)), key=lambda i: self.free[i].size)
            self.bytes -= self.free.pop(small).nbytes


_PARALLEL_MIN_POINTS = 1000  # smaller trees are built in this process while the workers run
_GRAM_KEEP_BYTES = 256 << 20  # at most this much of the children's Gram matrices waits for their trees


def worker_pool(workers: int):
    """The evaluation's worker processes: loky's reusable executor (kept between calls, idle workers
    leave after two minutes), one BLAS thread and no progress bars in each."""
    from joblib.externals.loky import get_reusable_executor

    env = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    env["H2G_PROGRESS"] = "0"
    return get_reusable_executor(max_workers=max(1, int(workers)), timeout=120, env=env)


_WORKER_WORKSPACE = None  # in a worker process: its reused n x n buffer


def _fit_remote(x: np.ndarray, min_cluster_size: int, min_samples: int):
    """A leaf's tree in a worker process (one reused n x n workspace per process)."""
    from h2g_points.utils.hdbscan_tree import Workspace, fit_tree

    global _WORKER_WORKSPACE
    if _WORKER_WORKSPACE is None:
        _WORKER_WORKSPACE = Workspace()
    x = np.asarray(x, dtype=np.float64)  # float32 samples travel at half the size; the cast is exact
    return fit_tree(
        x, min_cluster_size, min_samples, algorithm=_algorithm(x.shape[0]), workspace=_WORKER_WORKSPACE
    )


class _Fitter:
    """Builds the trees of the leaves of one epsilon, on ``workers`` processes when there are several.

    Each tree depends on its leaf's sample only, so where it is built does not change it. Processes
    rather than threads: hdbscan's ``condense_tree`` (and, without the compiled core, its Prim's and
    ``label``) hold the GIL. The worker processes (loky's reusable executor, one BLAS thread each)
    start at the first large tree and are kept for later views; trees under ``_PARALLEL_MIN_POINTS``
    points are built in this process meanwhile.
    """

    def __init__(self, workers: int):
        from h2g_points.utils.hdbscan_tree import Workspace

        self.workers = max(1, int(workers))
        self.workspace = Workspace()

    def _executor(self):
        return worker_pool(self.workers)

    def fit_all(self, jobs) -> None:
        """jobs: (sample features function, leaf, min_cluster_size, min_samples) without a tree yet."""
        parallel = self.workers > 1 and len(jobs) > 1
        remote = [j for j in jobs if parallel and j[1].sample.size >= _PARALLEL_MIN_POINTS]
        local = [j for j in jobs if not (parallel and j[1].sample.size >= _PARALLEL_MIN_POINTS)]
        futures = []
        if remote:
            ex = self._executor()
            futures = [(leaf, ex.submit(_fit_remote, fx(), mcs, ms)) for fx, leaf, mcs, ms in remote]
        for fx, leaf, mcs, ms in local:
            _fit_leaf(fx, leaf, mcs, ms, self.workspace)
        for leaf, fut in futures:
            leaf.tree = fut.result()


def recursive_hdbscan(
    features: np.ndarray,
    eps_schedule: Sequence[float],
    *,
    min_size: int = 30,
    min_samples: int | None = None,
    max_nodes: int = 10000,
    max_points: int = 3000,
    seed: int = 0,
    progress_desc: str | None = None,
    workers: int = 1,
    method: str = "fast",
    span: bool = True,
) -> list[np.ndarray]:
    """Candidate groups of points (pixels) from recursive HDBSCAN in feature space.

    features: [N, D] (e.g. a rendered view's tangent map reshaped to [H*W, D]).
    Returns the candidates as sorted int64 index arrays into the N points, in creation order
    (coarse to fine). See the module docstring for the procedure.

    workers: the cores it uses: with several, worker processes build the HDBSCAN trees of the leaves
    of one epsilon at once; with 1, everything runs here on one thread, BLAS included (the result
    does not depend on it). method: ``"fast"``
    (:mod:`h2g_points.utils.hdbscan_tree`) or ``"reference"`` (the first implementation: an
    ``hdbscan.HDBSCAN`` fit per leaf, in this process); both give the same candidates. span: the
    features are first moved to the coordinates of their own span (:func:`span_coordinates`: the same
    distances in fewer dimensions when the features are of low rank); False clusters them as given.
    """
    if method not in ("fast", "reference"):
        raise InputError(f"recursive_hdbscan: method expected 'fast' or 'reference', got {method!r}")
    x_all = np.asarray(features)
    if not np.issubdtype(x_all.dtype, np.floating):
        x_all = x_all.astype(np.float32)
    x_all = np.ascontiguousarray(x_all)  # float32 maps stay float32 (a view is ~H*W*D*4 bytes)
    if x_all.ndim != 2:
        raise InputError(f"features: expected [N, D], got shape {list(x_all.shape)}")
    if not np.all(np.isfinite(x_all)):
        raise InputError("features: expected finite values, found NaN or inf")
    if span:
        x_all = span_coordinates(x_all)
    if min_size < 2:
        raise InputError(f"config key 'eval.min_size': expected >= 2, got {min_size}")
    min_samples = min_size if min_samples is None else int(min_samples)
    rng = np.random.default_rng(seed)
    fast = method == "fast"
    fitter = _Fitter(workers if fast else 1)

    def make_leaf(idx: np.ndarray) -> _Leaf:
        n = idx.size
        sample = np.sort(rng.choice(n, max_points, replace=False)) if n > max_points else np.arange(n)
        return _Leaf(idx, sample)

    def leaf_features(leaf: _Leaf) -> np.ndarray:  # the sample in the map's own precision
        return x_all[leaf.idx[leaf.sample]]

    def sample_features(leaf: _Leaf) -> np.ndarray:
        return leaf_features(leaf).astype(np.float64)

    def splittable(leaf: _Leaf) -> bool:
        return not leaf.done and leaf.idx.size >= 2 * min_size and leaf.sample.size > min_samples

    leaves = [make_leaf(np.arange(x_all.shape[0], dtype=np.int64))]
    candidates: list[np.ndarray] = []
    # one process: each tree is built just before its leaf is selected from, so that the leaf's Gram
    # matrix is still in the workspace when its children are cut out (see the module docstring)
    serial = fast and fitter.workers == 1
    reuse = serial and _algorithm(max_points) == "generic"
    if reuse:
        from h2g_points.utils.hdbscan_tree import submatrix, subset_gram_exact

        reuse = subset_gram_exact(x_all.shape[1])
    kept_bytes = 0
    pool = _GramPool(_GRAM_KEEP_BYTES)
    buffers: dict = {}
    from threadpoolctl import threadpool_limits

    from h2g_points.utils.progress import progress

    bar = progress(list(eps_schedule), desc=progress_desc or "group candidates", leave=False)
    # one BLAS thread here: the parallel work is the worker processes' (with workers=1, one core)
    limits = threadpool_limits(1, user_api="blas") if fast else None
    try:
        for eps in bar:
            # the trees this epsilon needs, built together on the workers (the order of the leaves is kept)
            if fast and not serial:
                fitter.fit_all(
                    [
                        (lambda leaf=leaf: leaf_features(leaf), leaf, min_size, min_samples)
                        for leaf in leaves
                        if leaf.tree is None and splittable(leaf)
                    ]
                    if len(candidates) < max_nodes
                    else []
                )
            next_leaves: list[_Leaf] = []
            for leaf in leaves:
                if len(candidates) >= max_nodes or not splittable(leaf):
                    leaf.done = True
                    next_leaves.append(leaf)
                    continue
                g_own = None  # the leaf's own Gram matrix (cut from its parent's), if it had one
                try:
                    g_leaf = None  # the leaf's Gram matrix, where its tree was built just now
                    xs = None  # the leaf's sample features (float64), where they were gathered just now
                    if fast:
                        if leaf.tree is None:  # fit_all built the others
                            g_own = leaf.gram
                            xs = sample_features(leaf)
                            _fit_leaf(xs, leaf, min_size, min_samples, fitter.workspace)
                            if reuse and leaf.sample.size == leaf.idx.size:  # sampled whole
                                g_leaf = fitter.workspace.last
                            if g_own is not None:  # to the pool (below) once the children are cut
                                kept_bytes -= g_own.nbytes
                        if not leaf.tree.splits:  # all noise at every epsilon: it stays a leaf
                            leaf.done = True
                            next_leaves.append(leaf)
                            continue
                        labels = _hdbscan_labels(None, leaf, eps, min_size, min_samples)
                    else:
                        labels = _hdbscan_labels_reference(
                            lambda leaf=leaf: sample_features(leaf), leaf, eps, min_size, min_samples
                        )
                    ids = np.unique(labels[labels >= 0])
                    if ids.size < 2:
                        next_leaves.append(leaf)
                        continue
                    if xs is None:
                        xs = sample_features(leaf)
                    centroids = np.stack([xs[labels == k].mean(axis=0) for k in ids])
                    # every pixel of the leaf gets the nearest centroid; clustered sample points keep their label
                    full = _nearest_centroid(x_all, leaf.idx, centroids, buffers=buffers if fast else None)
                    lab_pos = np.searchsorted(ids, labels[labels >= 0])
                    full[leaf.sample[labels >= 0]] = lab_pos
                    counts = np.bincount(full, minlength=ids.size)
                    kept = np.flatnonzero(counts >= min_size)
                    if kept.size < 2:
                        next_leaves.append(leaf)
                        continue
                    for k in kept:
                        pos = np.flatnonzero(full == k)
                        idx = leaf.idx[pos]
                        candidates.append(idx)
                        child = make_leaf(idx)
                        if (
                            g_leaf is not None
                            and child.sample.size == idx.size  # sampled whole: its sample is pos of g_leaf
                            and splittable(child)
                            and kept_bytes + 8 * idx.size**2 <= _GRAM_KEEP_BYTES
                        ):
                            child.gram = submatrix(g_leaf, pos, pool.take(idx.size))
                            kept_bytes += child.gram.nbytes
                        next_leaves.append(child)
                        if len(candidates) >= max_nodes:
                            break
                finally:
                    if g_own is not None:
                        pool.give(g_own)
            leaves = next_leaves
            if len(candidates) >= max_nodes:
                break
    finally:
        bar.close()
        if limits is not None:
            limits.restore_original_limits()
    return candidates[:max_nodes]


def view_candidates(tangent: np.ndarray, eps_schedule: Sequence[float], **kwargs) -> list[np.ndarray]:
    """:func:`recursive_hdbscan` on a rendered view: tangent [H, W, D] -> flat pixel index arrays."""
    t = np.asarray(tangent)
    if t.ndim != 3:
        raise InputError(f"tangent map: expected [H, W, D], got shape {list(t.shape)}")
    return recursive_hdbscan(t.reshape(-1, t.shape[-1]), eps_schedule, **kwargs)


# ----------------------------------------------------------------------------------------------
# scoring


def _as_index_sets(groups: Sequence[np.ndarray], n: int | None, what: str) -> tuple[list[np.ndarray], int]:
    """Masks (bool, any shape) or flat index arrays -> flat index arrays, plus the pixel count."""
    out = []
    for i, g in enumerate(groups):
        a = np.asarray(g)
        if a.dtype == bool:
            if n is None:
                n = a.size
            elif a.size != n:
                raise InputError(f"{what}[{i}]: expected a mask of {n} pixels, got shape {list(a.shape)}")
            out.append(np.flatnonzero(a.ravel()))
        elif np.issubdtype(a.dtype, np.integer):
            out.append(np.unique(a.ravel()).astype(np.int64))
        else:
            raise InputError(f"{what}[{i}]: expected a boolean mask or an integer index array, got {a.dtype}")
    if n is None:
        n = int(max((int(g.max()) + 1 for g in out if g.size), default=0))
    for i, g in enumerate(out):
        if g.size and (g[0] < 0 or g[-1] >= n):
            raise InputError(f"{what}[{i}]: expected pixel indices in [0, {n}), got {g[0]}..{g[-1]}")
    return out, n


def iou_matrix(
    candidates: Sequence[np.ndarray], gt_groups: Sequence[np.ndarray], n_pixels: int | None = None
):
    """IoU of every candidate with every ground-truth group: float64 [M, G].

    Both are boolean masks of one view or flat pixel index arrays (``n_pixels`` then gives the size).
    """
    import scipy.sparse as sp

    gts, n = _as_index_sets(gt_groups, n_pixels, "gt_groups")
    cands, n = _as_index_sets(candidates, n, "candidates")
    m, g = len(cands), len(gts)
    if m == 0 or g == 0:
        return np.zeros((m, g))

    def csr(sets):
        indptr = np.concatenate([[0], np.cumsum([s.size for s in sets])])
        indices = np.concatenate(sets) if indptr[-1] else np.zeros(0, dtype=np.int64)
        return sp.csr_matrix((np.ones(indices.size, dtype=np.float64), indices, indptr), shape=(len(sets), n))

    inter = (csr(cands) @ csr(gts).T).toarray()
    size_c = np.array([s.size for s in cands], dtype=np.float64)
    size_g = np.array([s.size for s in gts], dtype=np.float64)
    union = size_c[:, None] + size_g[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1.0), 0.0)


def _metrics(best: np.ndarray) -> dict:
    """mIoU and recalls of best IoUs [..., G] (over the last axis)."""
    out = {"miou": np.mean(best, axis=-1)}
    for t in RECALL_THRESHOLDS:
        out[f"r@{t:.2f}"] = np.mean(best >= t, axis=-1)
    return out


def budget_auc(budgets: Sequence[int], values: Sequence[float], max_budget: int) -> float:
    """Normalised area under a budget curve: trapezoids from (0, 0) over the budgets <= max_budget,
    divided by max_budget. ``max_budget`` must be one of the budgets."""
    b = np.asarray(budgets, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if max_budget not in set(int(x) for x in b):
        raise InputError(f"AUC budget {max_budget}: expected one of the budgets {list(map(int, b))}")
    order = np.argsort(b)
    b, v = b[order], v[order]
    keep = b <= max_budget
    xs = np.concatenate([[0.0], b[keep]])
    ys = np.concatenate([[0.0], v[keep]])
    return float(np.sum((xs[1:] - xs[:-1]) * (ys[1:] + ys[:-1]) / 2.0) / max_budget)


@dataclass
class RecallResult:
    """Best IoUs of the ground-truth groups of one or more views, native and per budget."""

    budgets: list[int]
    native_best: np.ndarray  # [G]
    budget_best: np.ndarray  # [S, B, G] per seed and budget
    candidates: list[int] = field(default_factory=list)  # number of candidates per view

    def summary(self, auc_budgets: Sequence[int] = (500, 2000)) -> dict:
        native = {k: float(v) for k, v in _metrics(self.native_best).items()} if self.native_best.size else {}
        per_budget = {}
        curves: dict[str, list[float]] = {}
        if self.native_best.size:
            m = _metrics(self.budget_best)  # each [S, B]
            for name, arr in m.items():
                curves[name] = [float(x) for x in arr.mean(axis=0)]
            for j, k in enumerate(self.budgets):
                per_budget[str(k)] = {name: curves[name][j] for name in curves}
        auc = {}
        for mb in auc_budgets:
            if mb in self.budgets and curves:
                auc[str(mb)] = {name: budget_auc(self.budgets, c, mb) for name, c in curves.items()}
        return {
            "groups": int(self.native_best.size),
            "views": len(self.candidates),
            "candidates_per_view": float(np.mean(self.candidates)) if self.candidates else 0.0,
            "native": native,
            "budgets": per_budget,
            "auc": auc,
        }


def group_recall(
    candidates: Sequence[np.ndarray],
    gt_groups: Sequence[np.ndarray],
    budgets: Sequence[int],
    seeds: int = 100,
    *,
    base_seed: int = 0,
    n_pixels: int | None = None,
) -> RecallResult:
    """Group recall of one view: best IoU per ground-truth group, native and for every budget.

    candidates, gt_groups: boolean masks of the view, or flat pixel index arrays (with n_pixels).
    budgets: the K values; seeds: random draws per budget (seed base_seed + s).
    """
    if seeds < 1:
        raise InputError(f"config key 'eval.budget_seeds': expected >= 1, got {seeds}")
    budgets = [int(k) for k in budgets]
    if any(k < 1 for k in budgets):
        raise InputError(f"config key 'eval.budgets': expected positive budgets, got {budgets}")
    iou = iou_matrix(candidates, gt_groups, n_pixels)  # [M, G]
    m, g = iou.shape
    if m == 0:
        return RecallResult(budgets, np.zeros(g), np.zeros((seeds, len(budgets), g)), [0])
    native = iou.max(axis=0)
    per = np.empty((seeds, len(budgets), g))
    cut = np.array([min(k, m) - 1 for k in budgets])
    for s in range(seeds):
        perm = np.random.default_rng(base_seed + s).permutation(m)
        running = np.maximum.accumulate(iou[perm], axis=0)  # [M, G]
        per[s] = running[cut]
    return RecallResult(budgets, native, per, [m])


def pool_recall(results: Sequence[RecallResult]) -> RecallResult:
    """Pool the ground-truth groups of several views (budgets apply per view)."""
    if not results:
        raise InputError("group recall: no views to pool")
    budgets = results[0].budgets
    if any(r.budgets != budgets for r in results):
        raise InputError("group recall: every view must use the same budgets")
    return RecallResult(
        budgets,
        np.concatenate([r.native_best for r in results]),
        np.concatenate([r.budget_best for r in results], axis=2),
        [c for r in results for c in r.candidates],
    )
