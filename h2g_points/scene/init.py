"""Splat initialisation from a scene's sparse points: ``init_splats(scene, cfg, seed) -> Splats``.

1. Filter the sparse points (``SceneConfig.init_*``): short tracks, large reprojection errors, and
   statistical outliers (mean distance to the ``init_outlier_neighbors`` nearest points beyond
   mean + ``init_outlier_std`` standard deviations of that distance over the cloud).
2. Optionally densify (``densify_to``): sparse COLMAP models of a few thousand points cover the
   surfaces poorly, and the coverage of the splat cloud bounds what can be grouped. New points are
   drawn on the segment between a random kept point and one of its ``_DENSIFY_NEIGHBORS`` nearest
   neighbours (with a little jitter across it), colours interpolated: near-surface samples where
   the surface is sampled, none in empty space far from every point.
3. Optionally keep a random subset (``max_splats``).
4. Splats: means at the points; isotropic scale = mean distance to the ``init_knn`` nearest
   neighbours (scipy cKDTree); identity rotation; opacity ``init_opacity``; colour from the points.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from h2g_points.config.scene import SceneConfig
from h2g_points.errors import InputError
from h2g_points.splats import Splats

_DENSIFY_NEIGHBORS = 8
_DENSIFY_JITTER = 0.1
"""Std of the jitter of a densified sample, as a fraction of the segment it was drawn on."""
_MIN_SCALE_FRACTION = 1e-4
"""Scales are at least this fraction of the median scale (duplicate points give zero distances)."""


def knn_mean_distance(xyz: np.ndarray, k: int) -> np.ndarray:
    """Mean distance of every point to its ``k`` nearest other points, float64 [P]."""
    xyz = np.asarray(xyz, dtype=np.float64)
    k = min(int(k), len(xyz) - 1)
    if k < 1:
        return np.ones(len(xyz))
    dist, _ = cKDTree(xyz).query(xyz, k=k + 1)
    return dist[:, 1:].mean(axis=1)


def filter_points(points, cfg: SceneConfig | None = None) -> tuple[np.ndarray, dict[str, int]]:
    """Boolean mask [P] of the sparse points kept by the filters, and how many each filter dropped."""
    cfg = cfg if cfg is not None else SceneConfig()
    keep = np.isfinite(points.xyz).all(axis=1)
    counts = {"input": len(points), "non_finite": int((~keep).sum())}
    short = points.track_lengths < cfg.init_min_track_length
    counts["track_length"] = int((keep & short).sum())
    keep &= ~short
    if cfg.init_max_error > 0:
        bad = points.errors > cfg.init_max_error
        counts["reprojection_error"] = int((keep & bad).sum())
        keep &= ~bad
    k = cfg.init_outlier_neighbors
    if k > 0 and keep.sum() > k + 1:
        idx = np.flatnonzero(keep)
        d = knn_mean_distance(points.xyz[idx], k)
        far = d > d.mean() + cfg.init_outlier_std * d.std()
        counts["statistical"] = int(far.sum())
        keep[idx[far]] = False
    counts["kept"] = int(keep.sum())
    return keep, counts


def densify_points(
    xyz: np.ndarray, rgb: np.ndarray, total: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Add samples between neighbouring points until there are ``total`` (``xyz`` float64 [P, 3],
    ``rgb`` float64 [P, 3] in [0, 1]); returns the originals followed by the new points."""
    n_new = int(total) - len(xyz)
    if n_new <= 0 or len(xyz) < 2:
        return xyz, rgb
    k = min(_DENSIFY_NEIGHBORS, len(xyz) - 1)
    _, nbr = cKDTree(xyz).query(xyz, k=k + 1)
    nbr = nbr[:, 1:].reshape(len(xyz), k)
    a = rng.integers(0, len(xyz), size=n_new)
    b = nbr[a, rng.integers(0, k, size=n_new)]
    t = rng.random(n_new)[:, None]
    seg = xyz[b] - xyz[a]
    jitter = rng.normal(size=(n_new, 3)) * (_DENSIFY_JITTER * np.linalg.norm(seg, axis=1, keepdims=True))
    new_xyz = xyz[a] + t * seg + jitter
    new_rgb = (1 - t) * rgb[a] + t * rgb[b]
    return np.concatenate([xyz, new_xyz]), np.concatenate([rgb, new_rgb])


def init_splats(scene, cfg: SceneConfig | None = None, seed: int = 0) -> Splats:
    """Initial splats of ``scene`` (a :class:`~h2g_points.scene.Scene`) from its sparse points."""
    cfg = cfg if cfg is not None else SceneConfig()
    rng = np.random.default_rng(seed)
    points = scene.points
    keep, counts = filter_points(points, cfg)
    if counts["kept"] < 1:
        raise InputError(
            f"{scene.sparse_dir}: no sparse point survives the filters ({counts}); relax "
            "scene.init_min_track_length, scene.init_max_error or scene.init_outlier_std"
        )
    xyz = points.xyz[keep].astype(np.float64)
    rgb = points.rgb[keep].astype(np.float64) / 255.0
    if cfg.densify_to > 0:
        xyz, rgb = densify_points(xyz, rgb, cfg.densify_to, rng)
    if cfg.max_splats > 0 and len(xyz) > cfg.max_splats:
        sel = np.sort(rng.choice(len(xyz), size=cfg.max_splats, replace=False))
        xyz, rgb = xyz[sel], rgb[sel]
    scale = knn_mean_distance(xyz, cfg.init_knn)
    positive = scale[scale > 0]
    floor = _MIN_SCALE_FRACTION * (np.median(positive) if positive.size else 1.0)
    scale = np.maximum(scale, floor)
    n = len(xyz)
    quats = torch.zeros(n, 4, dtype=torch.float32)
    quats[:, 0] = 1.0
    return Splats(
        means=torch.from_numpy(xyz.astype(np.float32)),
        quats=quats,
        scales=torch.from_numpy(np.repeat(scale[:, None], 3, axis=1).astype(np.float32)),
        opacities=torch.full((n,), float(cfg.init_opacity), dtype=torch.float32),
        colors=torch.from_numpy(np.clip(rgb, 0.0, 1.0).astype(np.float32)),
    )
