"""Planted work folders for tests and benchmarks of the export (no training needed).

Splats are sampled on small spheres (one per fine group), arranged in a 3-level hierarchy
(coarse groups -> medium groups -> fine groups) in space *and* in feature space: a splat's tangent
feature is the sum of its coarse, medium and fine centre offsets plus isotropic noise, so groups are
clusters within clusters. A fraction of splats are noise (random features, ground truth -1).

    gt = planted_work(work, n=3000, dim=16, seed=0)   # writes WORK/colour/splats.npz, WORK/grouping/features.npz
    gt.labels  # int32 [N, 3] planted (coarse, medium, fine) group per splat, -1 for noise splats
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class PlantedGroups:
    labels: np.ndarray  # int32 [N, 3] coarse, medium, fine ids (globally numbered), -1 for noise splats
    tangent: np.ndarray  # float32 [N, D]
    means: np.ndarray  # float32 [N, 3]


def _random_offsets(rng: np.random.Generator, count: int, dim: int, norm: float) -> np.ndarray:
    """``count`` offsets of length ``norm`` in roughly orthogonal random directions."""
    v = rng.standard_normal((count, dim))
    if count <= dim:  # exactly orthogonal directions keep all pairwise distances at norm * sqrt(2)
        q, _ = np.linalg.qr(v.T)
        v = q.T[:count]
    else:
        v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * norm


def planted_features(
    n: int,
    dim: int,
    *,
    branching: tuple[int, int, int] = (3, 3, 2),
    norms: tuple[float, float, float] = (1.2, 0.3, 0.08),
    noise: float = 0.01,
    noise_fraction: float = 0.02,
    seed: int = 0,
) -> PlantedGroups:
    """Tangent features and positions with a planted (coarse, medium, fine) hierarchy.

    ``norms`` are the lengths of the coarse, medium and fine centre offsets (pairwise distances between
    sibling centres are about ``norm * sqrt(2)``); ``noise`` is the RMS length of the per-splat noise.
    """
    rng = np.random.default_rng(seed)
    bc, bm, bf = branching
    n_fine = bc * bm * bf
    c_off = _random_offsets(rng, bc, dim, norms[0])
    m_off = _random_offsets(rng, bc * bm, dim, norms[1])
    f_off = _random_offsets(rng, n_fine, dim, norms[2])
    n_noise = int(round(noise_fraction * n))
    n_clean = n - n_noise
    fine = rng.integers(0, n_fine, n_clean)
    fine = np.sort(fine)
    medium = fine // bf
    coarse = medium // bm
    feats = c_off[coarse] + m_off[medium] + f_off[fine]
    feats += rng.standard_normal(feats.shape) * (noise / np.sqrt(dim))
    # positions: coarse groups along x, medium groups along y, fine groups as small spheres along z
    centre = np.stack([coarse * 3.0, (medium % bm) * 1.0, (fine % bf) * 0.35], axis=1)
    d = rng.standard_normal((n_clean, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    means = centre + 0.15 * d
    lo, hi = feats.min(0), feats.max(0)
    noise_feats = rng.uniform(lo, hi, (n_noise, dim))
    noise_means = rng.uniform(means.min(0), means.max(0), (n_noise, 3))
    labels = np.full((n, 3), -1, np.int32)
    labels[:n_clean] = np.stack([coarse, medium, fine], axis=1)
    return PlantedGroups(
        labels=labels,
        tangent=np.concatenate([feats, noise_feats]).astype(np.float32),
        means=np.concatenate([means, noise_means]).astype(np.float32),
    )


def tangent_to_u(tangent: np.ndarray, curvature: float) -> np.ndarray:
    """Raw parameters ``u`` whose Lorentz point ``(sqrt(1/c + |u|^2), u)`` has ``log0`` = ``tangent``."""
    sc = np.sqrt(curvature)
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite rows stay non-finite
        r = np.linalg.norm(tangent, axis=1, keepdims=True)
        scale = np.where(r > 1e-12, np.sinh(sc * r) / np.maximum(sc * r, 1e-12), 1.0)
        return (tangent * scale).astype(np.float32)


def write_work(
    work: str | os.PathLike,
    means: np.ndarray,
    tangent: np.ndarray,
    *,
    colors: np.ndarray | None = None,
    curvature: float = 1.0,
    variant: str = "hyperbolic",
    splat_scale: float = 0.02,
    seed: int = 0,
) -> None:
    """Save splats at ``means`` and their features in the work-folder format of INTERFACES.md."""
    import torch

    from h2g_points.layout import WorkDir
    from h2g_points.splats import Splats
    from h2g_points.utils.io import atomic_savez

    w = WorkDir(work)
    n = means.shape[0]
    rng = np.random.default_rng(seed)
    if colors is None:
        colors = rng.uniform(0.2, 0.9, (n, 3))
    quats = np.zeros((n, 4), np.float32)
    quats[:, 0] = 1.0
    splats = Splats(
        means=torch.as_tensor(means, dtype=torch.float32),
        quats=torch.as_tensor(quats),
        scales=torch.full((n, 3), float(splat_scale)),
        opacities=torch.full((n,), 0.8),
        colors=torch.as_tensor(colors, dtype=torch.float32),
    )
    splats.save(w.splats_file)
    atomic_savez(
        w.features_file,
        tangent=np.asarray(tangent, np.float32),
        u=tangent_to_u(np.asarray(tangent, np.float64), curvature),
        curvature=np.float64(curvature),
        variant=np.str_(variant),
        head=np.str_("none"),
        feature_dim=np.int64(np.shape(tangent)[1]),
    )


def planted_work(
    work: str | os.PathLike,
    n: int = 3000,
    dim: int = 16,
    *,
    scene_dir: str | os.PathLike | None = None,
    splat_scale: float = 0.02,
    seed: int = 0,
    **kwargs,
) -> PlantedGroups:
    """Write a planted work folder (splats, features and, with ``scene_dir``, scene.json)."""
    from h2g_points.layout import WorkDir

    gt = planted_features(n, dim, seed=seed, **kwargs)
    hue = (gt.labels[:, 0].clip(0) * 0.3 + 0.2) % 1.0
    colors = np.stack([hue, 1.0 - hue, np.full_like(hue, 0.5)], axis=1)
    write_work(work, gt.means, gt.tangent, colors=colors, splat_scale=splat_scale, seed=seed)
    if scene_dir is not None:
        Path(scene_dir).mkdir(parents=True, exist_ok=True)
        WorkDir(work).bind_scene(scene_dir)
    return gt
