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
them. ``H2G_HDBSCAN_CORE=0`` in the environment forces the numpy path. Any other algorithm
(``"best"``, ``"prims_kdtree"``, ...) runs ``hdbscan.HDBSCAN`` itself.

    tree = fit_tree(x, min_cluster_size=30, algorithm="generic")   # x: [S, D] float64
    labels = select(tree, eps=0.1)                                  # int [S], -1 = noise
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import numpy as np

_CORE: object | None = None
_TRIED = False


def native_core():
    """The compiled module, or None when it is not built (or disabled by ``H2G_HDBSCAN_CORE=0``)."""
    global _CORE, _TRIED
    if os.environ.get("H2G_HDBSCAN_CORE", "1") == "0":
        return None
    if not _TRIED:
        _TRIED = True
        try:
            from h2g_points.utils import _hdbscan_core
        except ImportError:
            _hdbscan_core = None
        _CORE = _hdbscan_core
    return _CORE


@dataclass
class ClusterTree:
    """HDBSCAN's condensed tree of S points and its cluster stabilities (independent of epsilon)."""

    condensed: np.ndarray
    """hdbscan's condensed tree (structured array: parent, child, lambda_val, child_size)."""
    stability: dict

    @property
    def splits(self) -> bool:
        """False when no cluster of at least min_cluster_size points ever splits off (all noise)."""
        return bool((self.condensed["child_size"] > 1).any())


class Workspace:
    """A reusable n x n float64 buffer, so that repeated fits do not page-fault a fresh matrix each
    time. One per thread."""

    def __init__(self) -> None:
        self._buf = np.empty(0, np.float64)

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


def _block_rows(n: int) -> int:
    return max(8, (1 << 16) // max(1, n))  # ~512 KiB of float64 per block


def generic_single_linkage(
    x: np.ndarray, min_samples: int, workspace: Workspace | None = None, backend: str = "auto"
) -> np.ndarray:
    """hdbscan's single-linkage tree of ``x`` [S, D] for ``algorithm="generic"``, bit for bit.

    Returns float64 [S - 1, 4] (left, right, distance, size), as ``HDBSCAN(...)._single_linkage_tree``.
    backend: ``"native"``, ``"numpy"`` or ``"auto"`` (native when built).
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
    g = (workspace or Workspace()).matrix(n)
    upper = False
    if core is not None:  # the product sklearn's euclidean_distances takes (numpy's syrk), bit for bit
        upper = gram(x, g, upper_only=hasattr(core, "fill_lower"))
    else:
        np.matmul(x, x.T, out=g)  # the product sklearn's euclidean_distances takes (symmetric: syrk)
    sq = np.einsum("ij,ij->i", x, x)  # sklearn's row_norms(squared=True)
    if core is not None:
        mst = core.mst(g, sq, k, upper_only=True) if upper else core.mst(g, sq, k)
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
) -> ClusterTree:
    """HDBSCAN's condensed tree and stabilities of ``x`` [S, D] (independent of epsilon).

    ``algorithm`` as ``hdbscan.HDBSCAN``'s; ``"generic"`` runs :func:`generic_single_linkage` (with
    ``backend``).
    """
    from hdbscan._hdbscan_tree import compute_stability

    min_samples = min_cluster_size if min_samples is None else int(min_samples)
    if algorithm == "generic":
        slt = generic_single_linkage(x, min_samples, workspace, backend)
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
    return ClusterTree(condensed, compute_stability(condensed))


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
