"""HDBSCAN's cluster hierarchy, built once and re-selected at any cluster-selection epsilon.

HDBSCAN (``hdbscan.HDBSCAN``) builds a single-linkage tree of the mutual-reachability distances,
condenses it (``min_cluster_size``) and computes cluster stabilities; none of this depends on
``cluster_selection_epsilon``, which only changes which clusters of the condensed tree are selected.
The export's hierarchy and the evaluation's group-recall candidates both sweep epsilon over the same
points, so they build the tree once (:func:`fit_tree`) and select from it per epsilon
(:func:`select`); the labels equal those of a fresh ``HDBSCAN(cluster_selection_epsilon=eps).fit``.

``algorithm="generic"`` is hdbscan's dense path (the full distance matrix; what hdbscan runs for
``algorithm="generic"``). :func:`generic_single_linkage` computes the same single-linkage tree,
bit for bit, with less work: the same BLAS product ``X X^T`` and the same arithmetic as sklearn's
``euclidean_distances`` into a reused buffer (no page faults per fit), then

- ``backend="native"`` (``h2g_points.utils._hdbscan_core``, from ``csrc/hdbscan_core.cpp``): core
  distances and hdbscan's Prim's loop straight from the Gram matrix (the mutual-reachability matrix
  is never formed; AVX-512 loops where built with it, the same bits), hdbscan's ``label`` and
  ``condense_tree``, without the GIL; the Gram matrix from numpy's own ``cblas_dsyrk`` through
  ctypes (:func:`gram`), its lower triangle copied by the core as it reads the rows, instead of
  numpy's column-strided copy;
- ``backend="numpy"`` (the fallback and the specification): core distances by a row-wise partition
  of the transposed formula in cache-sized blocks (instead of a column-strided partition), the
  mutual-reachability matrix in one blocked pass, then hdbscan's own ``mst_linkage_core`` and
  ``label``.

Both sort the edges with numpy's ``argsort`` as hdbscan does, so ties are broken as hdbscan breaks
them. The stabilities (:func:`stability`) are hdbscan's ``compute_stability`` without its sort of
the structured rows, and :func:`select` with ``"eom"`` and no single cluster runs hdbscan's
``get_clusters`` logic on small per-tree lookups built once (the excess-of-mass clusters do not
depend on epsilon), the same labels. A caller that has a superset's Gram matrix can pass a subset's
rows and columns of it (``gram_matrix=``, :func:`submatrix`) where :func:`subset_gram_exact`.
``H2G_HDBSCAN_CORE=0`` in the environment forces the numpy path. Any other algorithm (``"best"``,
``"prims_kdtree"``, ...) runs ``hdbscan.HDBSCAN`` itself.

    tree = fit_tree(x, min_cluster_size=30, algorithm="generic")   # x: [S, D] float64
    labels = select(tree, eps=0.1)                                  # int [S], -1 = noise
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field

import numpy as np

from h2g_points.utils.native import optional_core


def native_core():
    """The compiled module, or None when it is not built (or disabled by ``H2G_HDBSCAN_CORE=0``)."""
    return optional_core("h2g_points.utils._hdbscan_core", "H2G_HDBSCAN_CORE")


@dataclass
class ClusterTree:
    """HDBSCAN's condensed tree of S points and its cluster stabilities (independent of epsilon)."""

    condensed: np.ndarray
    """hdbscan's condensed tree (structured array: parent, child, lambda_val, child_size)."""
    stability: dict
    _eom: object = field(default=None, init=False, repr=False, compare=False)
    """:func:`select`'s epsilon-independent part (the excess-of-mass clusters), built at its first call."""

    @property
    def splits(self) -> bool:
        """False when no cluster of at least min_cluster_size points ever splits off (all noise)."""
        return bool((self.condensed["child_size"] > 1).any())


class Workspace:
    """A reusable n x n float64 buffer, so that repeated fits do not page-fault a fresh matrix each
    time. One per thread.

    ``last``: the Gram matrix ``X X^T`` of the latest :func:`generic_single_linkage` that ran here,
    whole (both triangles), while the next fit has not overwritten it; None where it was not kept
    (the numpy backend overwrites it)."""

    def __init__(self) -> None:
        self._buf = np.empty(0, np.float64)
        self.last: np.ndarray | None = None

    def matrix(self, n: int) -> np.ndarray:
        if self._buf.size < n * n:
            self._buf = np.empty(n * n, np.float64)
        return self._buf[: n * n].reshape(n, n)


_SYRK: object | None = None
_SYRK_TRIED = False
_GRAM_MIN_POINTS = 512


def _numpy_syrk():
    """numpy's own ``cblas_dsyrk`` (the function its matmul calls for ``x @ x.T``), from the OpenBLAS
    that numpy's wheel bundles (``numpy.libs/libscipy_openblas64_*.so``, ``scipy_cblas_dsyrk64_``), or
    None when numpy was built against another BLAS or the library is not found."""
    global _SYRK, _SYRK_TRIED
    if _SYRK_TRIED:
        return _SYRK
    _SYRK_TRIED = True
    try:
        import ctypes
        import glob

        blas = np.__config__.CONFIG["Build Dependencies"]["blas"]
        if blas.get("name") != "scipy-openblas" or "USE64BITINT" not in str(
            blas.get("openblas configuration")
        ):
            return None
        libs = glob.glob(
            os.path.join(
                os.path.dirname(os.path.dirname(np.__file__)), "numpy.libs", "libscipy_openblas64_*.so"
            )
        )
        if len(libs) != 1:
            return None
        f = ctypes.CDLL(libs[0]).scipy_cblas_dsyrk64_  # numpy has loaded it: the same handle
        i32, i64, dbl, ptr = ctypes.c_int, ctypes.c_int64, ctypes.c_double, ctypes.c_void_p
        f.argtypes = [i32, i32, i32, i64, i64, dbl, ptr, i64, dbl, ptr, i64]
        f.restype = None
        _SYRK = f
    except (AttributeError, KeyError, OSError, TypeError):
        _SYRK = None
    return _SYRK


def gram(x: np.ndarray, out: np.ndarray, upper_only: bool = False) -> bool:
    """``np.matmul(x, x.T, out=out)`` for C-contiguous float64 ``x`` [n, d], bit for bit: numpy's matmul
    calls ``cblas_dsyrk(RowMajor, Upper, NoTrans, n, d, 1, x, d, 0, out, n)`` and copies the upper
    triangle into the lower one with a column-strided loop; this calls the same function of the same
    library and copies the triangle in tiles (the compiled core's ``fill_lower``), 10-20 ms less at
    n = 3000. ``np.matmul`` below ``_GRAM_MIN_POINTS`` points (the call through ctypes costs more than
    the copy saves) and where either is missing.

    upper_only: leave the lower triangle to the caller (``_hdbscan_core.mst(..., upper_only=True)``
    fills it as it reads). Returns True when only the upper triangle was written."""
    core = native_core()
    syrk = _numpy_syrk() if core is not None and hasattr(core, "fill_lower") else None
    n, d = x.shape
    if (
        syrk is None
        or n < _GRAM_MIN_POINTS
        or not (x.flags.c_contiguous and out.flags.c_contiguous and x.flags.aligned and out.flags.aligned)
        or out.shape != (n, n)
        or x.dtype != np.float64
        or out.dtype != np.float64
    ):
        np.matmul(x, x.T, out=out)
        return False
    syrk(101, 121, 111, n, d, 1.0, x.ctypes.data, max(d, 1), 0.0, out.ctypes.data, n)
    if upper_only:
        return True
    core.fill_lower(out)
    return False


_SUBSET_EXACT: dict = {}


def subset_gram_exact(d: int) -> bool:
    """Whether :func:`gram` of a subset of rows equals the same rows and columns of the Gram matrix of
    the whole set, bit for bit, for points of dimension ``d`` (checked once per process and ``d``).

    Each entry of ``X X^T`` is the dot product of two rows; BLAS kernels accumulate it over the
    shared dimension in an order that does not depend on where the pair sits in the matrix, so the
    subset's Gram matrix is a submatrix of the whole one. That is what this checks, on random points
    with sizes on both sides of ``_GRAM_MIN_POINTS`` and of the kernels' tile widths; where it does
    not hold (another BLAS), callers compute every Gram matrix afresh."""
    d = int(d)
    if d not in _SUBSET_EXACT:
        ok = native_core() is not None
        if ok:
            rng = np.random.default_rng(12345)
            x = rng.normal(size=(1100, d)).astype(np.float32).astype(np.float64)
            x[:, : max(1, d // 3)] *= 1e-3  # mixed magnitudes, so that rounding differs between orders
            g = np.empty((1100, 1100))
            gram(x, g)
            for m in (1000, 700, 513, 512, 511, 300, 97, 61, 60, 33, 2):
                sub = np.sort(rng.choice(1100, m, replace=False))
                gs = np.empty((m, m))
                gram(np.ascontiguousarray(x[sub]), gs)
                if not np.array_equal(gs, g[np.ix_(sub, sub)]):
                    ok = False
                    break
        _SUBSET_EXACT[d] = ok
    return _SUBSET_EXACT[d]


def submatrix(g: np.ndarray, pos: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``g[np.ix_(pos, pos)]``, by the compiled core where it is built; into ``out`` (float64
    [m, m], C-contiguous, not ``g``) where given."""
    core = native_core()
    pos = np.ascontiguousarray(pos, dtype=np.int64)
    if core is not None and hasattr(core, "submatrix") and g.dtype == np.float64 and g.flags.c_contiguous:
        return core.submatrix(g, pos, out)
    if out is None:
        return g[np.ix_(pos, pos)]
    out[...] = g[np.ix_(pos, pos)]
    return out


def _block_rows(n: int) -> int:
    return max(8, (1 << 16) // max(1, n))  # ~512 KiB of float64 per block


def generic_single_linkage(
    x: np.ndarray,
    min_samples: int,
    workspace: Workspace | None = None,
    backend: str = "auto",
    gram_matrix: np.ndarray | None = None,
) -> np.ndarray:
    """hdbscan's single-linkage tree of ``x`` [S, D] for ``algorithm="generic"``, bit for bit.

    Returns float64 [S - 1, 4] (left, right, distance, size), as ``HDBSCAN(...)._single_linkage_tree``.
    backend: ``"native"``, ``"numpy"`` or ``"auto"`` (native when built).
    gram_matrix: ``x x^T`` [S, S] as :func:`gram` computes it, when the caller has it (rows and
    columns of a superset's matrix where :func:`subset_gram_exact`); it is not written here (the
    native backend), or overwritten (the numpy one).
    """
    if backend not in ("auto", "native", "numpy"):
        raise ValueError(
            f"generic_single_linkage: backend expected 'auto', 'native' or 'numpy', got {backend!r}"
        )
    core = native_core() if backend != "numpy" else None
    if backend == "native" and core is None:
        raise RuntimeError("h2g_points.utils._hdbscan_core is not built (or H2G_HDBSCAN_CORE=0)")
    x = np.ascontiguousarray(x, dtype=np.float64)
    n = x.shape[0]
    if n < 2:
        raise ValueError(f"generic_single_linkage: expected at least 2 points, got {n}")
    k = max(1, min(n - 1, int(min_samples)))  # hdbscan.hdbscan() and mutual_reachability() clamp so
    ws = workspace or Workspace()
    ws.last = None
    upper = False
    if gram_matrix is not None:
        if gram_matrix.shape != (n, n) or gram_matrix.dtype != np.float64:
            raise ValueError(f"generic_single_linkage: gram_matrix expected float64 [{n}, {n}]")
        g = np.ascontiguousarray(gram_matrix)
    else:
        g = ws.matrix(n)
        if core is not None:  # the product sklearn's euclidean_distances takes (numpy's syrk), bit for bit
            upper = gram(x, g, upper_only=hasattr(core, "fill_lower"))
        else:
            np.matmul(x, x.T, out=g)  # the product sklearn's euclidean_distances takes (symmetric: syrk)
    sq = np.einsum("ij,ij->i", x, x)  # sklearn's row_norms(squared=True)
    if core is not None:
        mst = core.mst(g, sq, k, upper_only=True) if upper else core.mst(g, sq, k)
        ws.last = g  # whole again (mst(upper_only=True) filled the lower triangle as it read it)
        mst = mst[np.argsort(mst.T[2]), :]  # as hdbscan's _hdbscan_generic sorts (same kind, same ties)
        return core.label(mst)
    return _numpy_single_linkage(g, sq, k)


def _numpy_single_linkage(g: np.ndarray, sq: np.ndarray, k: int) -> np.ndarray:
    """The numpy path of :func:`generic_single_linkage` from the Gram matrix ``g`` (overwritten)."""
    from hdbscan._hdbscan_linkage import label, mst_linkage_core

    n = g.shape[0]
    # sklearn: d2[i, j] = ((-2 g[i, j]) + sq[i]) + sq[j], clipped at 0, diagonal 0, then sqrt.
    # Column j of it is row j of ((-2 g) + sq[None, :]) + sq[:, None] (g is symmetric); its k-th
    # smallest (diagonal as -inf, i.e. 0 after clipping) is the squared core distance: clipping and
    # sqrt are monotone, so they commute with the order statistic.
    step = _block_rows(n)
    core2 = np.empty(n)
    tmp = np.empty((min(step, n), n))
    for r0 in range(0, n, step):
        r1 = min(n, r0 + step)
        t = tmp[: r1 - r0]
        np.multiply(g[r0:r1], -2.0, out=t)
        t += sq[None, :]
        t += sq[r0:r1, None]
        t[np.arange(r1 - r0), np.arange(r0, r1)] = -np.inf
        core2[r0:r1] = np.partition(t, k, axis=1)[:, k]
    np.maximum(core2, 0.0, out=core2)
    core = np.sqrt(core2)
    # mutual reachability max(d[i, j], core[i], core[j]) = sqrt(max(d2[i, j], core2[i], core2[j]))
    # (sqrt is monotone, so it commutes with max), in place of g, row block by row block
    for r0 in range(0, n, step):
        r1 = min(n, r0 + step)
        b = g[r0:r1]
        b *= -2.0
        b += sq[r0:r1, None]
        b += sq[None, :]
        np.maximum(b, core2[None, :], out=b)
        np.maximum(b, core2[r0:r1, None], out=b)
        np.sqrt(b, out=b)
        b[np.arange(r1 - r0), np.arange(r0, r1)] = core[r0:r1]  # hdbscan: max(0, core, core)
    mst = mst_linkage_core(g)
    mst = mst[np.argsort(mst.T[2]), :]  # as hdbscan's _hdbscan_generic sorts (same kind, same ties)
    return label(mst)


def fit_tree(
    x: np.ndarray,
    min_cluster_size: int,
    min_samples: int | None = None,
    *,
    algorithm: str = "best",
    workspace: Workspace | None = None,
    backend: str = "auto",
    gram_matrix: np.ndarray | None = None,
) -> ClusterTree:
    """HDBSCAN's condensed tree and stabilities of ``x`` [S, D] (independent of epsilon).

    ``algorithm`` as ``hdbscan.HDBSCAN``'s; ``"generic"`` runs :func:`generic_single_linkage` (with
    ``backend`` and ``gram_matrix``; other algorithms ignore ``gram_matrix``).
    """

    min_samples = min_cluster_size if min_samples is None else int(min_samples)
    if workspace is not None:
        workspace.last = None
    if algorithm == "generic":
        slt = generic_single_linkage(x, min_samples, workspace, backend, gram_matrix)
    else:
        import hdbscan

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # hdbscan/sklearn version chatter
            model = hdbscan.HDBSCAN(
                min_cluster_size=min_cluster_size,
                min_samples=min_samples,
                algorithm=algorithm,
                core_dist_n_jobs=1,
            ).fit(x)
        slt = model._single_linkage_tree
    condensed = condense(slt, int(min_cluster_size), backend)
    return ClusterTree(condensed, stability(condensed))


def stability(condensed: np.ndarray) -> dict:
    """hdbscan's ``compute_stability`` (the same dict: float64 cluster ids to float64 stabilities, the
    same sums in the same order) without its sort of the structured rows.

    Each cluster but the root is the child of one row; its birth is that row's lambda (the root's is
    0), and the stability of cluster c sums ``(lambda - birth[c]) * child_size`` over the rows with
    parent c in row order (``np.add.at`` adds unbuffered, in index order, as hdbscan's loop does).
    Trees where a child repeats (not one of hdbscan's condensed trees) go to hdbscan's own function."""
    from hdbscan._hdbscan_tree import compute_stability

    parent = np.asarray(condensed["parent"], dtype=np.intp)
    child = np.asarray(condensed["child"], dtype=np.intp)
    lam = np.asarray(condensed["lambda_val"], dtype=np.float64)
    size = np.asarray(condensed["child_size"], dtype=np.intp)
    if parent.size == 0:
        return compute_stability(condensed)
    root, top = int(parent.min()), int(parent.max())
    largest_child = max(int(child.max()), root)
    seen = np.zeros(largest_child + 1, dtype=np.intp)
    np.add.at(seen, child, 1)
    if seen.max() > 1 or child.min() < 0:
        return compute_stability(condensed)
    births = np.full(largest_child + 1, np.nan)
    births[child] = lam
    births[root] = 0.0
    result = np.zeros(top - root + 1)
    np.add.at(result, parent - root, (lam - births[parent]) * size.astype(np.float64))
    return dict(np.vstack((np.arange(root, top + 1), result)).T)


CONDENSED_DTYPE = np.dtype(
    [("parent", np.intp), ("child", np.intp), ("lambda_val", float), ("child_size", np.intp)]
)


def condense(single_linkage_tree: np.ndarray, min_cluster_size: int, backend: str = "auto") -> np.ndarray:
    """hdbscan's ``condense_tree`` (the compiled core's copy of it when built: the same rows in the
    same order, without the GIL)."""
    from hdbscan._hdbscan_tree import condense_tree

    core = native_core() if backend != "numpy" else None
    slt = np.ascontiguousarray(single_linkage_tree, dtype=np.float64)
    if core is None or not hasattr(core, "condense_tree") or slt.shape[0] == 0:
        return condense_tree(slt, int(min_cluster_size))
    parent, child, lam, size = core.condense_tree(slt, int(min_cluster_size))
    out = np.empty(parent.shape[0], dtype=CONDENSED_DTYPE)
    out["parent"], out["child"], out["lambda_val"], out["child_size"] = parent, child, lam, size
    return out


def select(
    tree: ClusterTree, eps: float, method: str = "eom", allow_single_cluster: bool = False
) -> np.ndarray:
    """Flat HDBSCAN labels (int [S], -1 noise) of a fitted tree at cluster-selection epsilon ``eps``.

    Same as ``hdbscan.HDBSCAN(cluster_selection_epsilon=eps, cluster_selection_method=method,
    allow_single_cluster=...).fit(x).labels_``.
    """
    from hdbscan._hdbscan_tree import get_clusters

    if method == "eom" and not allow_single_cluster and float(eps) != 0.0:
        labels = _select_eom(tree, float(eps))
        if labels is not None:
            return labels
    labels, _, _ = get_clusters(
        tree.condensed,
        dict(tree.stability),  # get_clusters overwrites stabilities in place
        method,
        bool(allow_single_cluster),
        False,
        float(eps),
        0,
        float("inf"),
    )
    return np.asarray(labels)


class _EOM:
    """The epsilon-independent part of hdbscan's ``get_clusters`` for ``"eom"`` without a single
    cluster: the excess-of-mass clusters and the lookups of the epsilon search and the labelling."""

    __slots__ = ("root", "eom", "child_lookup", "children", "clusters", "parent_of", "point_parent")

    def __init__(self, tree: ClusterTree):
        c = tree.condensed
        parent = np.asarray(c["parent"], dtype=np.intp)
        child = np.asarray(c["child"], dtype=np.intp)
        lam = np.asarray(c["lambda_val"], dtype=np.float64)
        size = np.asarray(c["child_size"], dtype=np.intp)
        stab = dict(tree.stability)  # overwritten below, as get_clusters does with its copy
        node_list = [int(n) for n in sorted(stab.keys(), reverse=True)[:-1]]  # (exclude root)
        ct = size > 1
        ct_parent, ct_child, ct_lam = parent[ct].tolist(), child[ct].tolist(), lam[ct].tolist()
        children: dict = {}
        for p, ch in zip(ct_parent, ct_child):
            children.setdefault(p, []).append(ch)
        is_cluster = {n: True for n in node_list}
        for node in node_list:  # hdbscan's loop: its float (C float) subtree sum, its comparisons
            sub = np.float32(0.0)
            for ch in children.get(node, []):
                sub = np.float32(float(sub) + stab[ch])
            if float(sub) > stab[node]:
                is_cluster[node] = False
                stab[node] = float(sub)
            else:
                for s in _bfs(children, node):
                    if s != node:
                        is_cluster[s] = False
        self.eom = [n for n in is_cluster if is_cluster[n]]
        self.root = int(parent.min())
        self.child_lookup = dict(zip(ct_child, zip(ct_parent, ct_lam)))
        self.children = children
        self.clusters = list(is_cluster)  # the non-root clusters, as get_clusters keys them
        # labelling: each point's parent cluster, each cluster's parent (clusters are numbered
        # parents before children, so one pass in id order finds every nearest selected ancestor)
        pts = child < self.root
        self.point_parent = np.empty(self.root, dtype=np.intp)
        self.point_parent[child[pts]] = parent[pts]
        self.parent_of = dict(zip(ct_child, ct_parent))


def _bfs(children: dict, root: int) -> list:
    out, level = [], [root]
    while level:
        out.extend(level)
        nxt = []
        for n in level:
            if n in children:
                nxt.extend(children[n])
        level = nxt
    return out


def _traverse_upwards(child_lookup: dict, eps: float, leaf: int, root: int) -> int:
    while True:  # hdbscan's _traverse_upwards_fast without a single cluster
        parent = child_lookup[leaf][0]
        if parent == root:
            return leaf
        lam = child_lookup[parent][1]
        if (1.0 / lam if lam != 0.0 else float("inf")) > eps:
            return parent
        leaf = parent


def _select_eom(tree: ClusterTree, eps: float) -> np.ndarray | None:
    """``get_clusters(tree, stability, "eom", False, False, eps)[0]`` for eps != 0, from the tree's
    cached :class:`_EOM`: the same epsilon search (its set, in its order) and the same labels (each
    point takes its nearest selected ancestor, what hdbscan's union-find finds; noise where that is
    the root). None where the tree is not one this handles (then get_clusters runs)."""
    e = tree._eom
    if e is None:
        c = tree.condensed
        if c.shape[0] == 0 or not (c["child_size"] > 1).any():
            return None
        root = int(c["parent"].min())
        pts = c["child"][c["child"] < root]
        if pts.size != root or np.unique(pts).size != root:  # every point once
            return None
        e = tree._eom = _EOM(tree)
    selected_list, processed = [], set()
    for leaf in set(e.eom):  # hdbscan's _epsilon_search_fast: the same set, iterated the same way
        lam = e.child_lookup[leaf][1]
        if (1.0 / lam if lam != 0.0 else float("inf")) < eps:
            if leaf not in processed:
                top = _traverse_upwards(e.child_lookup, eps, leaf, e.root)
                selected_list.append(top)
                for s in _bfs(e.children, top):
                    if s != top:
                        processed.add(s)
        else:
            selected_list.append(leaf)
    selected = set(selected_list)
    clusters = sorted(c for c in e.clusters if c in selected)
    label_of = {c: i for i, c in enumerate(clusters)}
    lab = {e.root: -1}
    for c in sorted(e.parent_of):  # parents before children
        lab[c] = label_of[c] if c in label_of else lab[e.parent_of[c]]
    table = np.full(max(lab) - e.root + 1, -1, dtype=np.intp)
    for c, v in lab.items():
        table[c - e.root] = v
    return table[e.point_parent - e.root]
