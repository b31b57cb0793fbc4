"""Level balls: a term that makes every level of the 2D tree a ball in the tangent space.

The paper's terms organise groups by *direction* (exterior angles); its evaluation and the export
measure *Euclidean distances* of the tangent features ``z = log0(s)`` (the 3D Completeness affinity
``exp(-|z(p) - z(q)|^2)``, the export's clustering). A ball around any member of a group contains
the group and nothing else when members lie within ``r`` of the group's centre and other groups'
centres lie farther than ``4 r``; for a hierarchy this must hold at every level with radii that
shrink with depth. This term asks for exactly that, per batch (the rays of one image), on the
levels of the image's forest:

* a ray's node at level ``l`` of ``L`` is its leaf's ancestor at that level, as the export's level
  rule reads the forests (:func:`level_nodes`; level 0: its root, level L-1: its leaf);
* centres ``c_n``: the mean tangent feature of the batch's rays of node ``n``;
* pull: ``ReLU(|z_r - c_{n_l(r)}| - radius_l)^2`` for every ray and level;
* push: ``ReLU(separation_l - |c_n - c_m|)^2`` for every pair of distinct level-l nodes that share
  their level-(l-1) node (all pairs of roots at level 0);

averaged per level and summed over levels. With the default radii (1.0, 0.35, 0.1) and separations
(4.5, 1.5, 0.5) every level is a ball of radius ``2 r`` that holds its group and excludes its
siblings, and a coarser ball holds its children's separated balls. Not in the paper
(``loss.levels_weight`` 0 switches it off); ``docs/METHOD.md`` has it measured.
"""

from __future__ import annotations

import torch
from torch import Tensor

from h2g_points.geometry import lorentz
from h2g_points.train.forest import Forest

_EPS = 1e-12  # inside square roots: finite gradients where a distance is 0


def level_nodes(forest: Forest, leaves: Tensor, levels: int) -> Tensor:
    """int64 [levels, len(leaves)]: each leaf's node at level l of its path, as the export's level rule
    reads the forests (:func:`h2g_points.export.levels.path_level`): on a path of ``p >= levels - 1``
    edges the node ``ceil(l p / (levels - 1))`` edges below the root, on a shorter one the root for the
    coarsest levels it lacks and then one node down per level."""
    depth = forest.depths[leaves]  # [M] path lengths
    out = []
    for lvl in range(levels):
        if levels == 1:
            d = torch.zeros_like(depth)
        else:
            long_path = torch.ceil(depth.double() * lvl / (levels - 1) - 1e-9).long()
            short_path = (depth - (levels - 1) + lvl).clamp(min=0)
            d = torch.where(depth >= levels - 1, long_path, short_path)
        out.append(forest.ancestors[leaves, torch.minimum(d.clamp(min=0), depth)])
    return torch.stack(out)


def level_ball_loss(
    s: Tensor,
    leaf_labels: Tensor,
    forest: Forest,
    c: float,
    radii: list[float],
    separations: list[float],
) -> Tensor:
    """The level-ball term of one batch (see the module docstring); 0 with nothing to compare."""
    z = lorentz.log0(s, c)
    leaves, inv = torch.unique(leaf_labels.long(), return_inverse=True)
    levels = len(radii)
    nodes = level_nodes(forest, leaves, levels)  # [levels, M]
    total = z.new_zeros(())
    prev = None
    for lvl in range(levels):
        per_ray = nodes[lvl][inv]  # [B]
        uniq, ninv = torch.unique(per_ray, return_inverse=True)
        k = int(uniq.numel())
        counts = torch.zeros(k, dtype=z.dtype).index_add_(0, ninv, torch.ones_like(ninv, dtype=z.dtype))
        centres = torch.zeros(k, z.shape[1], dtype=z.dtype).index_add_(0, ninv, z) / counts.unsqueeze(1)
        dist = ((z - centres[ninv]).square().sum(1) + _EPS).sqrt()
        total = total + torch.relu(dist - radii[lvl]).square().mean()
        if k >= 2:
            if prev is None:
                same_parent = torch.ones(k, k, dtype=torch.bool)
            else:  # the level-(l-1) node of each level-l node (any ray of it tells)
                first = torch.zeros(k, dtype=torch.long).scatter_(0, ninv, torch.arange(ninv.numel()))
                up = prev[first]
                same_parent = up.unsqueeze(0) == up.unsqueeze(1)
            pair = same_parent & ~torch.eye(k, dtype=torch.bool)
            if bool(pair.any()):
                diff = centres.unsqueeze(0) - centres.unsqueeze(1)
                gap = (diff.square().sum(-1) + _EPS).sqrt()[pair]
                total = total + torch.relu(separations[lvl] - gap).square().mean()
        prev = per_ray
    return total
