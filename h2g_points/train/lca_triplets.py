"""Sampling of the triplets of the LCA ordering loss over a :class:`~h2g_points.train.forest.Forest`."""

from __future__ import annotations

import torch
from torch import Tensor

from h2g_points.train.forest import Forest


def _nth_observed(cum: Tensor, start: Tensor, r: Tensor) -> Tensor:
    """Position of the r-th (0-based) observed leaf at or after position ``start``; ``cum[p]`` counts
    the observed leaves at positions ``< p``."""
    return torch.searchsorted(cum, cum[start] + r + 1) - 1


def _pick_two_ranges(cum: Tensor, a0: Tensor, a1: Tensor, b0: Tensor, b1: Tensor, u: Tensor) -> Tensor:
    """A uniform observed position in ``[a0, a1) U [b0, b1)`` (at least one observed), from ``u ~ U[0,1)``."""
    n1 = cum[a1] - cum[a0]
    tot = n1 + cum[b1] - cum[b0]
    r = torch.minimum((u * tot).long(), tot - 1)
    first = r < n1
    start = torch.where(first, a0, b0)
    return _nth_observed(cum, start, torch.where(first, r, r - n1))


def sample_lca_triplets(
    forest: Forest, leaves: Tensor, n: int, generator: torch.Generator | None = None
) -> Tensor:
    """``n`` triplets ``(i, j, k)`` of observed leaves for the LCA ordering loss, as indices into
    ``leaves`` (the observed leaf ids) -> ``[n, 3]`` int64, or ``[0, 3]`` when none is valid.

    The paper's rule "i and j come from the same parent, k from a different sibling branch under the
    same grandparent", read with "parent" = the LCA of i and j (so it also applies to binary trees,
    where two leaves rarely share their direct parent): pick an internal node P (uniformly among those
    with a parent G, observed leaves under >= 2 of its children and an observed leaf under G outside
    P), then i uniformly among the observed leaves under P, j uniformly among those under another
    child of P (so LCA(i, j) = P), and k uniformly among the observed leaves under G but not under P
    (so LCA(i, k) = LCA(j, k) = G, above P). Vectorised over triplets (prefix counts over the forest's
    depth-first leaf order and ``searchsorted``); ``generator`` makes it deterministic.
    """
    dev = leaves.device
    leaves = leaves.detach().to("cpu", torch.int64)
    L = forest.n_leaves
    none = torch.zeros((0, 3), dtype=torch.int64, device=dev)
    if n <= 0 or leaves.numel() < 3 or forest.lca_nodes.numel() == 0:
        return none
    obs = torch.zeros(L, dtype=torch.bool)
    obs[leaves] = True
    cum = torch.zeros(L + 1, dtype=torch.int64)
    cum[1:] = torch.cumsum(obs[forest.order].long(), 0)
    cnt = cum[forest.hi] - cum[forest.lo]  # observed leaves under each node
    par = forest.parents
    child = (par >= 0) & (cnt > 0)
    busy = torch.zeros(forest.n_nodes, dtype=torch.int64).index_add_(
        0, par[child], torch.ones(int(child.sum()), dtype=torch.int64)
    )
    P = forest.lca_nodes
    G = par[P]
    ok = (busy[P] >= 2) & (cnt[G] > cnt[P])
    P = P[ok]
    if P.numel() == 0:
        return none
    P = P[torch.randint(int(P.numel()), (n,), generator=generator)]
    G = par[P]
    u = torch.rand((n, 3), generator=generator, dtype=torch.float64)
    lo, hi = forest.lo, forest.hi
    r = torch.minimum((u[:, 0] * cnt[P]).long(), cnt[P] - 1)
    leaf_i = forest.order[_nth_observed(cum, lo[P], r)]
    C = forest.ancestors[leaf_i, forest.depths[P] + 1]  # the child of P holding i
    leaf_j = forest.order[_pick_two_ranges(cum, lo[P], lo[C], hi[C], hi[P], u[:, 1])]
    leaf_k = forest.order[_pick_two_ranges(cum, lo[G], lo[P], hi[P], hi[G], u[:, 2])]
    local = torch.full((L,), -1, dtype=torch.int64)
    local[leaves] = torch.arange(leaves.numel())
    return torch.stack([local[leaf_i], local[leaf_j], local[leaf_k]], dim=1).to(dev)
