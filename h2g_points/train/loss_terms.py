"""The terms of the hierarchy objective one by one (paper Sec. 3.2), the reference that
:func:`h2g_points.train.losses.hierarchy_loss` is held equal to: leaf prototypes, the leaf angle, the
compactness, the root angle, the LCA ordering and the max-norm terms, and the checks and helpers
they share."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from h2g_points.errors import InputError
from h2g_points.geometry import lorentz
from h2g_points.train.forest import Forest


@dataclass
class BatchPrototypes:
    """The observed leaves of a batch and their Einstein-midpoint prototypes."""

    leaves: Tensor  # [M] observed leaf ids (sorted), into 0..L-1
    inverse: Tensor  # [B] each ray's index into `leaves`
    prototypes: Tensor  # [M, D+1] on the hyperboloid
    counts: Tensor  # [M] rays per observed leaf


@dataclass
class _Rays:
    """A batch split once into time and space parts (every slice of ``s`` used in the graph costs a
    full-size zero-fill and copy in the backward pass, so the losses share one split)."""

    s: Tensor  # [B, D+1] the batch itself
    s0: Tensor  # [B]
    ss: Tensor  # [B, D]
    r: Tensor  # [B] |ss|


def _rays(s: Tensor) -> _Rays:
    s0, ss = torch.split(s, [1, s.shape[1] - 1], dim=1)
    return _Rays(s, s0.squeeze(1), ss, torch.linalg.vector_norm(ss, dim=-1))


def _check_batch(s: Tensor, leaf_labels: Tensor, n_leaves: int | None, name: str = "s") -> None:
    if s.dim() != 2 or s.shape[0] == 0 or s.shape[1] < 2:
        raise InputError(f"{name}: expected ray features [B, D+1] with B >= 1, got {tuple(s.shape)}")
    if not s.dtype.is_floating_point:
        raise InputError(f"{name}: expected a float tensor, got {s.dtype}")
    if leaf_labels.shape != (s.shape[0],) or leaf_labels.dtype.is_floating_point:
        raise InputError(
            f"leaf_labels: expected integer labels [B] with B={s.shape[0]}, got "
            f"{tuple(leaf_labels.shape)} {leaf_labels.dtype}"
        )
    lo, hi = int(leaf_labels.min()), int(leaf_labels.max())
    if lo < 0 or (n_leaves is not None and hi >= n_leaves):
        top = "" if n_leaves is None else f"..{n_leaves - 1}"
        raise InputError(f"leaf_labels: expected values in 0{top} (leaves of the forest), got {lo}..{hi}")


def _prototypes(rays: _Rays, leaf_labels: Tensor, c) -> BatchPrototypes:
    leaves, inverse, counts = torch.unique(leaf_labels.long(), return_inverse=True, return_counts=True)
    protos = lorentz.segment_midpoint_parts(rays.s0, rays.ss, inverse, int(leaves.numel()), c, xs_norm=rays.r)
    return BatchPrototypes(leaves, inverse, protos, counts)


def batch_prototypes(s: Tensor, leaf_labels: Tensor, c=1.0) -> BatchPrototypes:
    """Leaf prototypes ``p_l = E_mid({s_r : y_r = l})`` of the observed leaves (segmented, no loop)."""
    _check_batch(s, leaf_labels, None)
    return _prototypes(_rays(s), leaf_labels, c)


def _zero(s: Tensor) -> Tensor:
    """A 0 connected to the graph of ``s`` (so that ``backward()`` works when a term is 0)."""
    return s.reshape(-1)[:1].sum() * 0.0


def leaf_angle_loss(s: Tensor, protos: BatchPrototypes, c=1.0, tau: float = 0.22) -> Tensor:
    """``L_leaf``: mean over rays of ``-log softmax_v(-theta(p_v, s_r) / tau)[y_r]`` over the observed
    leaves (:func:`~h2g_points.geometry.lorentz.pairwise_exterior_angle`); 0 with one leaf."""
    if protos.leaves.numel() < 2:
        return _zero(s)
    theta = lorentz.pairwise_exterior_angle(protos.prototypes, s, c)  # [B, M]
    return F.cross_entropy(-theta / tau, protos.inverse)


def compactness_loss(s: Tensor, protos: BatchPrototypes, c=1.0, margin: float = 0.25) -> Tensor:
    """``L_comp``: mean over rays of ``ReLU(d(s_r, sg(p_{y_r})) - margin)^2`` (prototype detached)."""
    d = lorentz.distance(s, protos.prototypes.detach()[protos.inverse], c)
    return F.relu(d - margin).square().mean()


def _root_loss(
    rays: _Rays | None, protos: BatchPrototypes, forest: Forest, c, tau: float, centroid: str
) -> Tensor | None:
    roots = forest.leaf_roots.to(protos.leaves.device)[protos.leaves]  # [M] root node per leaf
    uroots, rinv = torch.unique(roots, return_inverse=True)
    R = int(uroots.numel())
    if R < 2:
        return None
    if centroid == "prototypes":
        q = lorentz.segment_einstein_midpoint(protos.prototypes, rinv, R, c)
    elif centroid == "rays":
        q = lorentz.segment_midpoint_parts(rays.s0, rays.ss, rinv[protos.inverse], R, c, xs_norm=rays.r)
    else:
        raise InputError(f"centroid: expected 'prototypes' or 'rays', got {centroid!r}")
    theta = lorentz.pairwise_exterior_angle(q, protos.prototypes, c)  # [M, R]
    return F.cross_entropy(-theta / tau, rinv)


def root_angle_loss(
    s: Tensor,
    protos: BatchPrototypes,
    forest: Forest,
    c=1.0,
    tau: float = 0.20,
    centroid: str = "prototypes",
) -> Tensor:
    """``L_root``: mean over observed leaves of ``-log softmax_rho(-theta(q_rho, p_l) / tau)[root(l)]``.

    The root centroid ``q_rho`` is the Einstein midpoint of the observed prototypes under rho
    (``centroid="prototypes"``, the paper's text: every leaf counts once, so large leaves do not
    dominate the root's direction; the default) or of all rays under rho (``"rays"``, the paper's
    formula). 0 when only one root is observed.
    """
    out = _root_loss(_rays(s) if centroid == "rays" else None, protos, forest, c, tau, centroid)
    return _zero(s) if out is None else out


def lca_order_loss(prototypes: Tensor, triplets: Tensor, c=1.0, tau: float = 0.5) -> Tensor:
    """``L_LCA``: mean over triplets of ``-log softmax(d_o(i,j), d_o(i,k), d_o(j,k)) / tau)[0]``;
    ``triplets [T, 3]`` index ``prototypes [M, D+1]``. 0 when ``T == 0``. The depths come from one
    all-pairs :func:`~h2g_points.geometry.lorentz.pairwise_lca_depth` of the M prototypes."""
    if triplets.numel() == 0:
        return _zero(prototypes)
    depth = lorentz.pairwise_lca_depth(prototypes, c)  # [M, M]
    i, j, k = triplets.unbind(1)
    d = torch.stack([depth[i, j], depth[i, k], depth[j, k]], dim=1)
    return -torch.log_softmax(d / tau, dim=1)[:, 0].mean()


def max_norm_loss(s: Tensor, c=1.0, max_norm: float = 4.0) -> Tensor:
    """``L_norm``: mean of ``ReLU(|log0(s_r)| - max_norm)^2`` (``|log0(s)|`` = distance from the origin)."""
    return F.relu(lorentz.distance0(s, c) - max_norm).square().mean()


def leaf_floor_loss(prototypes: Tensor, c=1.0, min_norm: float = 0.0) -> Tensor:
    """``L_floor``: mean over points ``[M, D+1]`` (the leaf prototypes, or the rays with
    ``loss.floor_on: rays``) of ``ReLU(min_norm - |log0(p)|)^2``: every leaf at least ``min_norm``
    from the origin, whatever the depth of its tree (not in the paper)."""
    return F.relu(min_norm - lorentz.distance0(prototypes, c)).square().mean()


def _parts(ref: Tensor, **values) -> dict[str, Tensor]:
    out = {}
    for k, v in values.items():
        if isinstance(v, Tensor):
            out[k] = v.detach().to(ref.dtype).reshape(())
        else:
            out[k] = torch.tensor(float(v), dtype=ref.dtype, device=ref.device)
    return out
