"""Groups for the splats that no supervised ray saw: taken from their clustered neighbours, marked.

A splat whose supervised weight is below ``export.min_weight`` (:mod:`h2g_points.train.lift`) has a
feature that no label ever constrained: it is hidden behind other surfaces in every training view,
or it is a floater outside every labelled pixel. Its feature says nothing, so it is not clustered;
instead it takes the deepest group that the weighted majority of its ``k`` nearest clustered
splats in 3D hold (weights ``1 / distance``), and its labels at every level follow from that group's
branch, so levels stay nested. A splat farther than ``radius`` from every clustered splat keeps -1
(a floater in empty space). The export marks these splats (``propagated`` = 1 in the PLY files,
with their ``supervised_weight``), so that a user can drop or keep them.

Why propagate rather than leave them at -1: on the synthetic scenes most of them lie on the hidden
sides of objects (their neighbours are the object's visible splats), and a labelled point cloud
with holes there is worse for every downstream use; the flag keeps the difference visible.
"""

from __future__ import annotations

import numpy as np


def auto_radius(xyz: np.ndarray, factor: float = 5.0) -> float:
    """``factor`` times the median nearest-neighbour distance among ``xyz`` [n, 3]."""
    from scipy.spatial import cKDTree

    if xyz.shape[0] < 2:
        return float("inf")
    d, _ = cKDTree(xyz).query(xyz, k=2)
    return factor * float(np.median(d[:, 1]))


def neighbour_weights(
    xyz: np.ndarray, src: np.ndarray, dst: np.ndarray, *, k: int = 8, radius: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(index into ``src`` [m, k], weight [m, k]) of the ``k`` nearest ``src`` rows of every ``dst``
    row of ``xyz``: ``1 / distance`` within ``radius`` (0: :func:`auto_radius` of ``xyz[src]``), else 0."""
    from scipy.spatial import cKDTree

    r = radius if radius > 0 else auto_radius(xyz[src])
    kk = min(k, src.size)
    d, j = cKDTree(xyz[src]).query(xyz[dst], k=kk)
    if kk == 1:
        d, j = d[:, None], j[:, None]
    return j, np.where(d <= r, 1.0 / np.maximum(d, 1e-9), 0.0)


def propagate_features(
    xyz: np.ndarray, features: np.ndarray, fill: np.ndarray, *, k: int = 8, radius: float = 0.0
) -> np.ndarray:
    """``features`` [N, D] with the rows of ``fill`` replaced by the weighted mean of their clustered
    neighbours' (the rows not in ``fill``); rows with no neighbour within the radius become NaN."""
    xyz = np.asarray(xyz, np.float64)
    fill = np.asarray(fill, bool)
    out = np.array(features, np.float64, copy=True)
    src = np.flatnonzero(~fill & np.isfinite(xyz).all(axis=1) & np.isfinite(out).all(axis=1))
    dst = np.flatnonzero(fill)
    if dst.size == 0:
        return out
    if src.size == 0:
        out[dst] = np.nan
        return out
    j, w = neighbour_weights(xyz, src, dst, k=k, radius=radius)
    tot = w.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore"):
        out[dst] = (out[src][j] * w[..., None]).sum(axis=1) / tot
    return out


def propagate_groups(
    xyz: np.ndarray, leaf: np.ndarray, fill: np.ndarray, *, k: int = 8, radius: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(new leaf int32 [N], propagated bool [N]): ``leaf`` [N] deepest groups (-1 none) with the rows
    of ``fill`` (bool [N]) given their neighbours' group (see the module docstring).

    ``radius`` 0: :func:`auto_radius` of the clustered splats."""
    leaf = np.asarray(leaf, np.int32).copy()
    src = np.flatnonzero((leaf >= 0) & np.isfinite(xyz).all(axis=1))
    dst = np.flatnonzero(np.asarray(fill, bool) & np.isfinite(xyz).all(axis=1) & (leaf < 0))
    propagated = np.zeros(leaf.shape[0], bool)
    if src.size == 0 or dst.size == 0:
        return leaf, propagated
    j, w = neighbour_weights(xyz, src, dst, k=k, radius=radius)
    groups = leaf[src][j]  # [m, k]
    has = w.sum(axis=1) > 0
    # weighted vote per row: sort each row's groups, sum the weights of equal runs
    order = np.argsort(groups, axis=1)
    g = np.take_along_axis(groups, order, axis=1)
    ws = np.take_along_axis(w, order, axis=1)
    new_run = np.ones_like(g, bool)
    new_run[:, 1:] = g[:, 1:] != g[:, :-1]
    run_id = np.cumsum(new_run, axis=1) - 1
    totals = np.zeros_like(ws)
    rows = np.repeat(np.arange(g.shape[0]), g.shape[1])
    np.add.at(totals, (rows, run_id.ravel()), ws.ravel())
    best_run = totals.argmax(axis=1)
    first = np.argmax(run_id == best_run[:, None], axis=1)
    winner = g[np.arange(g.shape[0]), first]
    leaf[dst[has]] = winner[has]
    propagated[dst[has]] = True
    return leaf, propagated
