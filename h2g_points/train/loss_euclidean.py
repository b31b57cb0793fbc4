"""The loss of the Euclidean variant (``grouping.variant = euclidean``): the same supervision on the
unit sphere with cosine logits, no hyperbolic geometry."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from h2g_points.config.train import LossConfig
from h2g_points.geometry import lorentz
from h2g_points.train.forest import Forest
from h2g_points.train.loss_terms import _check_batch, _parts, _zero


def euclidean_loss(
    f: Tensor,
    leaf_labels: Tensor,
    forest: Forest,
    cfg: LossConfig,
    temperature: float = 0.1,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The "Euclidean variant": the same supervision on the unit sphere, no hyperbolic geometry.

    ``f [B, D]`` ray features, l2-normalised here (idempotent for unit vectors). Leaf prototypes are
    the normalised means of their rays; ``L_leaf`` classifies every ray against the observed leaf
    prototypes with cosine logits ``f.p_v / temperature``; ``L_root`` classifies every prototype
    against root prototypes (normalised mean of the root's leaf prototypes, or of its rays with
    ``cfg.root_centroid == "rays"``) with the same temperature; ``L_comp`` (if ``cfg.use_compact``) is
    ``ReLU(|f_r - sg(p_{y_r})| - cfg.euclidean_margin)^2`` with the chord distance on the sphere.
    ``total = hierarchy_weight * (leaf_weight L_leaf + root_weight L_root + compact_weight L_comp)``;
    there is no LCA term (no notion of depth on the sphere) and no norm term (unit norm by
    construction). Returns ``(total, parts)`` like :func:`hierarchy_loss`.
    """
    _check_batch(f, leaf_labels, forest.n_leaves, name="f")
    fn = F.normalize(f, dim=-1, eps=1e-12)
    leaves, inverse = torch.unique(leaf_labels.long(), return_inverse=True)
    M = int(leaves.numel())
    sums = fn.new_zeros(M, fn.shape[1]).index_add_(0, inverse, fn)
    protos = F.normalize(sums, dim=-1, eps=1e-12)
    zero = f.new_zeros(())
    if cfg.use_leaf and M >= 2:
        leaf = F.cross_entropy(fn @ protos.T / temperature, inverse)
    else:
        leaf = zero
    roots = forest.leaf_roots.to(leaves.device)[leaves]
    uroots, rinv = torch.unique(roots, return_inverse=True)
    R = int(uroots.numel())
    if cfg.use_root and R >= 2:
        if cfg.root_centroid == "rays":
            rsum = fn.new_zeros(R, fn.shape[1]).index_add_(0, rinv[inverse], fn)
        else:
            rsum = fn.new_zeros(R, fn.shape[1]).index_add_(0, rinv, protos)
        q = F.normalize(rsum, dim=-1, eps=1e-12)
        root = F.cross_entropy(protos @ q.T / temperature, rinv)
    else:
        root = zero
    if cfg.use_compact:
        chord = (fn - protos.detach()[inverse]).square().sum(-1).clamp_min(lorentz.NORM_SQ_FLOOR).sqrt()
        comp = F.relu(chord - cfg.euclidean_margin).square().mean()
    else:
        comp = zero
    total = cfg.hierarchy_weight * (
        cfg.leaf_weight * leaf + cfg.root_weight * root + cfg.compact_weight * comp
    )
    if f.requires_grad and not total.requires_grad:  # every term 0: keep backward() working
        total = total + _zero(f)
    parts = _parts(f, leaf=leaf, root=root, compact=comp, total=total, n_leaves=M, n_roots=R)
    return total, parts
