"""3D point metrics on synthetic scenes: the exported per-level groups against the ground-truth groups.

Every splat of the export (``OUT/export/points_levels.ply``: ``x, y, z`` and ``level_<k>`` int32,
-1 where unassigned) is matched to its nearest ground-truth point (``SCENE/gt/point_labels.npz``:
``xyz [P, 3]``, ``labels [P, L]`` node ids, 0 = none) and takes that point's ground-truth labels when it
lies within ``max_distance``; splats farther away take part in no IoU. Then, over the matched splats,
for every ground-truth group at every level: the best IoU over the exported groups (all levels,
``best_any``; and the same level index, ``best_same_level``, when the level counts agree), the mean per
level, and the number of exported groups per level. A ground-truth group that no splat matches
scores 0 (and is counted in ``unmatched``).

``max_distance`` 0 means automatic: 3 times the median nearest-neighbour spacing of the ground-truth
points.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from h2g_points.errors import InputError


def read_points_levels(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(xyz float64 [N, 3], labels int64 [N, L]) of an export's ``points_levels.ply``."""
    from plyfile import PlyData

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found (run 'h2g-points export' first)")
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"].data
    except Exception as exc:  # plyfile raises several kinds on a damaged file
        raise InputError(f"{path}: not a readable PLY with a vertex element: {exc}") from None
    names = v.dtype.names or ()
    for n in ("x", "y", "z"):
        if n not in names:
            raise InputError(f"{path}: expected vertex property {n!r}, found {list(names)}")
    levels = sorted(
        (n for n in names if n.startswith("level_") and n[6:].isdigit()), key=lambda n: int(n[6:])
    )
    if not levels or [int(n[6:]) for n in levels] != list(range(len(levels))):
        raise InputError(f"{path}: expected vertex properties level_0 .. level_<L-1>, found {list(names)}")
    xyz = np.stack([np.asarray(v[n], dtype=np.float64) for n in ("x", "y", "z")], axis=1)
    labels = np.stack([np.asarray(v[n], dtype=np.int64) for n in levels], axis=1)
    return xyz, labels


def read_point_labels(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(xyz float64 [P, 3], labels int64 [P, L]) of a synthetic scene's ``gt/point_labels.npz``."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    try:
        with np.load(path) as z:
            xyz = np.asarray(z["xyz"], dtype=np.float64)
            labels = np.asarray(z["labels"], dtype=np.int64)
    except KeyError as exc:
        raise InputError(f"{path}: expected arrays 'xyz' and 'labels', missing {exc.args[0]!r}") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable npz: {exc}") from None
    if xyz.ndim != 2 or xyz.shape[1] != 3 or labels.ndim != 2 or labels.shape[0] != xyz.shape[0]:
        raise InputError(
            f"{path}: expected xyz [P, 3] and labels [P, L], got {list(xyz.shape)} and {list(labels.shape)}"
        )
    return xyz, labels


def auto_match_distance(gt_xyz: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    if gt_xyz.shape[0] < 2:
        return float("inf")
    d, _ = cKDTree(gt_xyz).query(gt_xyz, k=2)
    return 3.0 * float(np.median(d[:, 1]))


def _best_iou(gt: np.ndarray, exp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every ground-truth id > 0 in ``gt`` [M] the best IoU with an exported id >= 0 in ``exp`` [M].

    Returns (ids, best). Sizes are counted over the M (matched) splats.
    """
    ids, g_inv = np.unique(gt[gt > 0], return_inverse=True)
    if ids.size == 0:
        return ids, np.zeros(0)
    size_g = np.bincount(g_inv, minlength=ids.size).astype(np.float64)
    e_ids, e_inv_all = np.unique(exp, return_inverse=True)
    size_e = np.bincount(e_inv_all, minlength=e_ids.size).astype(np.float64)
    valid_e = e_ids >= 0
    sel = (gt > 0) & (exp >= 0)
    gi = np.searchsorted(ids, gt[sel])
    ei = e_inv_all[sel]
    pair = gi * e_ids.size + ei
    pairs, inter = np.unique(pair, return_counts=True)
    pg, pe = pairs // e_ids.size, pairs % e_ids.size
    iou = inter / (size_g[pg] + size_e[pe] - inter)
    best = np.zeros(ids.size)
    np.maximum.at(best, pg, np.where(valid_e[pe], iou, 0.0))
    return ids, best


def point_metrics(
    splat_xyz: np.ndarray,
    splat_labels: np.ndarray,
    gt_xyz: np.ndarray,
    gt_labels: np.ndarray,
    *,
    max_distance: float = 0.0,
    level_names: Sequence[str] | None = None,
) -> dict:
    """3D point metrics (see the module docstring). Labels: exported -1 = none, ground truth 0 = none."""
    from scipy.spatial import cKDTree

    sx = np.asarray(splat_xyz, dtype=np.float64)
    sl = np.asarray(splat_labels, dtype=np.int64)
    gx = np.asarray(gt_xyz, dtype=np.float64)
    gl = np.asarray(gt_labels, dtype=np.int64)
    if sl.ndim == 1:
        sl = sl[:, None]
    if gl.ndim == 1:
        gl = gl[:, None]
    if sx.ndim != 2 or sx.shape[1] != 3 or sl.shape[0] != sx.shape[0]:
        raise InputError(
            f"exported points: expected xyz [N, 3] and labels [N, L], got {list(sx.shape)}, {list(sl.shape)}"
        )
    if gx.ndim != 2 or gx.shape[1] != 3 or gl.shape[0] != gx.shape[0] or gx.shape[0] == 0:
        raise InputError(
            f"ground-truth points: expected xyz [P, 3] and labels [P, L], got {list(gx.shape)}, {list(gl.shape)}"
        )
    cut = float(max_distance) if max_distance > 0 else auto_match_distance(gx)
    finite = np.all(np.isfinite(sx), axis=1)
    d = np.full(sx.shape[0], np.inf)
    j = np.zeros(sx.shape[0], dtype=np.int64)
    if finite.any():
        d[finite], j[finite] = cKDTree(gx).query(sx[finite], k=1)
    matched = d <= cut
    mg = gl[j[matched]]  # [M, Lg]
    me = sl[matched]  # [M, Le]
    n_gt_levels, n_exp_levels = gl.shape[1], sl.shape[1]
    names = list(level_names) if level_names is not None else [f"level_{k}" for k in range(n_gt_levels)]
    if len(names) != n_gt_levels:
        names = [f"level_{k}" for k in range(n_gt_levels)]

    levels = {}
    for k in range(n_gt_levels):
        all_ids = np.unique(gl[:, k][gl[:, k] > 0])  # every ground-truth group of this level
        best_any = np.zeros(all_ids.size)
        best_same = np.zeros(all_ids.size) if n_exp_levels == n_gt_levels else None
        for lvl in range(n_exp_levels):
            ids, best = _best_iou(mg[:, k], me[:, lvl])
            pos = np.searchsorted(all_ids, ids)
            best_any[pos] = np.maximum(best_any[pos], best)
            if best_same is not None and lvl == k:
                best_same[pos] = best
        matched_ids = np.unique(mg[:, k][mg[:, k] > 0])
        entry = {
            "groups": int(all_ids.size),
            "unmatched": int(all_ids.size - matched_ids.size),
            "miou_any": float(best_any.mean()) if all_ids.size else None,
            "best_any": {int(i): float(b) for i, b in zip(all_ids, best_any)},
        }
        if best_same is not None:
            entry["miou_same_level"] = float(best_same.mean()) if all_ids.size else None
        levels[names[k]] = entry
    exported = {
        f"level_{lvl}": int(np.unique(sl[:, lvl][sl[:, lvl] >= 0]).size) for lvl in range(n_exp_levels)
    }
    vals = [v["miou_any"] for v in levels.values() if v["miou_any"] is not None]
    same = [v.get("miou_same_level") for v in levels.values() if v.get("miou_same_level") is not None]
    return {
        "match_distance": cut,
        "splats": int(sx.shape[0]),
        "splats_matched": int(matched.sum()),
        "levels": levels,
        "miou_any": float(np.mean(vals)) if vals else None,
        "miou_same_level": float(np.mean(same)) if same else None,
        "exported_groups": exported,
    }
