"""The hierarchy objective of the paper (Sec. 3.2) over a batch of ray features, and a Euclidean baseline.

A batch is ``s: [B, D+1]`` ray features on the Lorentz hyperboloid (curvature ``c``), their leaf
labels ``[B]`` (int, a subset of ``0..L-1`` of one image's forest) and the image's :class:`Forest`.

    forest = Forest.from_parents(sup.parents, n_leaves)
    total, parts = hierarchy_loss(s, leaf_labels, forest, cfg.loss, c, generator=g)

Terms (each a function here, combined by :func:`hierarchy_loss`):

- prototypes ``p_l``: Einstein midpoints of the rays of each observed leaf (:func:`batch_prototypes`);
- ``L_leaf`` (:func:`leaf_angle_loss`): every ray classified against the observed leaf prototypes,
  logits ``-theta(p_v, s_r) / tau_leaf``;
- ``L_root`` (:func:`root_angle_loss`): every observed prototype classified against root centroids,
  logits ``-theta(q_rho, p_l) / tau_root``;
- ``L_comp`` (:func:`compactness_loss`): ``ReLU(d(s_r, sg(p_{y_r})) - epsilon)^2``;
- ``L_LCA`` (:func:`lca_order_loss`): softmax ranking of ``d_o(i,j)`` above ``d_o(i,k)``, ``d_o(j,k)``
  for triplets from :func:`sample_lca_triplets`;
- ``L_norm`` (:func:`max_norm_loss`): ``ReLU(|log0(s_r)| - max_norm)^2``;
- ``L_floor`` (:func:`leaf_floor_loss`, not in the paper; ``loss.min_norm: 0`` turns it off):
  ``ReLU(min_norm - |log0(p_l)|)^2`` over the observed leaf prototypes (or every ray, ``floor_on``).

Leaf labels are relabelled to the observed set internally, so every loss is invariant to a
permutation of leaf ids (with the forest permuted alike). A term with nothing to compare (one observed
leaf, one observed root, no valid triplet) is exactly 0, with zero and finite gradients.

This module holds the objective; its parts live beside it and are importable from here: the
:class:`Forest` (:mod:`.forest`), the terms one by one (:mod:`.loss_terms`), the fused ray terms and
their hand-written backward (:mod:`.loss_fused`), triplet sampling (:mod:`.lca_triplets`) and the
Euclidean variant (:mod:`.loss_euclidean`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from h2g_points.config.train import LossConfig
from h2g_points.geometry import lorentz
from h2g_points.train.forest import Forest
from h2g_points.train.lca_triplets import sample_lca_triplets
from h2g_points.train.loss_euclidean import euclidean_loss
from h2g_points.train.loss_fused import _fused, _fused_compact, _fused_leaf, _RayTerms
from h2g_points.train.loss_terms import (
    BatchPrototypes,
    _check_batch,
    _parts,
    _rays,
    _root_loss,
    _zero,
    batch_prototypes,
    compactness_loss,
    lca_order_loss,
    leaf_angle_loss,
    leaf_floor_loss,
    max_norm_loss,
    root_angle_loss,
)

__all__ = [
    "Forest",
    "BatchPrototypes",
    "batch_prototypes",
    "leaf_angle_loss",
    "root_angle_loss",
    "compactness_loss",
    "sample_lca_triplets",
    "lca_order_loss",
    "max_norm_loss",
    "leaf_floor_loss",
    "hierarchy_loss",
    "euclidean_loss",
]


def hierarchy_loss(
    s: Tensor,
    leaf_labels: Tensor,
    forest: Forest,
    cfg: LossConfig,
    c=1.0,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The paper's objective for one image's batch of rays -> ``(total, parts)``.

    ``total = hierarchy_weight * (leaf_weight L_leaf + root_weight L_root + compact_weight L_comp
    + lca_weight L_LCA) + norm_weight L_norm + min_norm_weight L_floor``.

    How "the hierarchy loss is weighted by 0.5" reads: the paper's overall objective is
    ``sum_t lambda_t L_t`` with, in its appendix, "hierarchy loss weighted by 0.5" next to
    "compactness weight 1.0, root coarse weight 2.0, LCA order weight 0.05" (and no separate leaf
    weight). We read 0.5 as a factor on the whole hierarchy objective, the four terms with their
    relative weights (leaf 1.0 implicit), i.e. ``lambda_leaf = 0.5, lambda_root = 1.0,
    lambda_comp = 0.5, lambda_LCA = 0.025``, as GARField weights its grouping loss as a whole; the
    max-norm regulariser "does not define hierarchy relations" and stays outside with its own weight.

    A term whose ``use_*`` flag is off is skipped (reported as 0), as is the norm term when
    ``norm_weight`` is 0 and the floor when ``min_norm`` is 0. ``parts`` holds detached scalars:
    ``leaf, root, compact, lca, norm, floor, levels, total``
    and the counts ``n_leaves, n_roots, n_triplets``. ``s [B, D+1]`` on the hyperboloid of curvature
    ``c``; ``leaf_labels [B]`` in ``0..L-1``. The terms share one split of ``s`` and one float64
    matrix of ray-prototype dot products that also yields the prototypes (see :func:`_fused`); the
    standalone term functions compute the same values separately (the tests hold them equal).
    """
    _check_batch(s, leaf_labels, forest.n_leaves)
    zero = s.new_zeros(())
    if isinstance(c, Tensor) and c.requires_grad:  # a learnable curvature: autograd through the reference
        rays = _rays(s)
        fused = _fused(rays, leaf_labels, c)
        protos = fused.protos
        leaf = _fused_leaf(fused, c, cfg.tau_leaf, s.dtype) if cfg.use_leaf else None
        leaf = zero if leaf is None else leaf
        comp = _fused_compact(fused, c, cfg.compact_margin, s.dtype) if cfg.use_compact else zero
        norm = zero
        if cfg.norm_weight > 0:
            sc = lorentz._curv(c, fused.r).sqrt()
            norm = F.relu(torch.asinh(sc * fused.r) / sc - cfg.max_norm).square().mean().to(s.dtype)
    else:  # the same values with a hand-written backward (_RayTerms)
        leaves, inv, counts = torch.unique(leaf_labels.long(), return_inverse=True, return_counts=True)
        leaf, comp, norm, p = _RayTerms.apply(
            s[:, 1:],
            inv,
            int(leaves.numel()),
            float(c),
            cfg.tau_leaf,
            cfg.compact_margin,
            cfg.max_norm,
            cfg.use_leaf,
            cfg.use_compact,
            cfg.norm_weight > 0,
        )
        protos = BatchPrototypes(leaves, inv, p, counts)
        rays = _rays(s) if cfg.use_root and cfg.root_centroid == "rays" else None
    root = _root_loss(rays, protos, forest, c, cfg.tau_root, cfg.root_centroid) if cfg.use_root else None
    root = zero if root is None else root
    n_trip = 0
    lca = zero
    if cfg.use_lca:
        lca_forest = forest.under_scene_root if cfg.lca_scope == "scene" else forest
        trip = sample_lca_triplets(lca_forest, protos.leaves, cfg.lca_triplets, generator)
        n_trip = int(trip.shape[0])
        if n_trip:
            lca = lca_order_loss(protos.prototypes, trip, c, cfg.tau_lca)
    floor = zero
    if cfg.min_norm > 0:
        floor = leaf_floor_loss(s if cfg.floor_on == "rays" else protos.prototypes, c, cfg.min_norm)
    levels = zero
    if cfg.levels_weight > 0:
        from h2g_points.train.loss_levels import level_ball_loss

        levels = level_ball_loss(s, leaf_labels, forest, float(c), cfg.level_radii, cfg.level_separations)
    hier = cfg.leaf_weight * leaf + cfg.root_weight * root + cfg.compact_weight * comp + cfg.lca_weight * lca
    hier = hier + cfg.levels_weight * levels
    total = cfg.hierarchy_weight * hier + cfg.norm_weight * norm + cfg.min_norm_weight * floor
    if s.requires_grad and not total.requires_grad:  # every term 0: keep backward() working
        total = total + _zero(s)
    n_roots = int(torch.unique(forest.leaf_roots[protos.leaves.cpu()]).numel())
    parts = _parts(
        s,
        leaf=leaf,
        root=root,
        compact=comp,
        lca=lca,
        norm=norm,
        floor=floor,
        levels=levels,
        total=total,
        n_leaves=protos.leaves.numel(),
        n_roots=n_roots,
        n_triplets=n_trip,
    )
    return total, parts
