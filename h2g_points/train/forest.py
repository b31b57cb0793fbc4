"""One image's hierarchy forest as the losses and the trainer read it (torch tensors): roots, depths,
the leaves of every node as one run of a depth-first order, every leaf's ancestor at every depth, and
the candidate LCA nodes of the triplet sampler; a torch wrapper of :class:`h2g_points.trees.ParentTree`."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch
from torch import Tensor

from h2g_points.errors import InputError
from h2g_points.trees import ParentTree


@dataclass(frozen=True)
class Forest:
    """One image's hierarchy forest over ``L`` leaves and ``I`` internal nodes (``N = L + I``).

    Nodes ``0..L-1`` are the leaves, ``L..N-1`` internal nodes; ``parents[n]`` is -1 at roots. Besides
    roots and depths it holds what triplet sampling needs: leaves sorted so that the leaves under
    every node are one contiguous run ``order[lo[n]:hi[n]]``, and every leaf's ancestor at every depth.
    All tensors are int64 on the CPU.
    """

    parents: Tensor  # [N]
    n_leaves: int
    roots: Tensor  # [N] root node of every node (a root is its own)
    depths: Tensor  # [N] root = 0
    order: Tensor  # [L] leaf ids in depth-first order
    lo: Tensor  # [N] first position (in `order`) of the node's leaves
    hi: Tensor  # [N] one past the last position (lo == hi: no leaf below)
    ancestors: Tensor  # [L, max_depth + 1] ancestor of each leaf at each depth, -1 below the leaf
    lca_nodes: Tensor  # [P] internal nodes with a parent and >= 2 children: candidate LCAs of (i, j)

    @property
    def n_nodes(self) -> int:
        return int(self.parents.numel())

    @cached_property
    def under_scene_root(self) -> Forest:
        """The same forest with its roots made children of one virtual scene root (node ``N``), for
        triplets across trees (``loss.lca_scope: scene``); the forest itself when it has one root."""
        roots = self.parents < 0
        if int(roots.sum()) < 2:
            return self
        par = torch.cat([torch.where(roots, self.n_nodes, self.parents), torch.tensor([-1])])
        return Forest.from_parents(par, self.n_leaves)

    @property
    def leaf_roots(self) -> Tensor:
        """Root node of every leaf ``[L]``."""
        return self.roots[: self.n_leaves]

    @classmethod
    def from_parents(cls, parents, n_leaves: int) -> Forest:
        """Build from ``parents [L+I]`` (leaves first, then internal nodes, -1 at roots), e.g. an
        ``ImageSupervision.parents``. Raises :class:`InputError` for a parent out of range, a leaf
        with children, or a cycle."""
        par = torch.as_tensor(np.asarray(parents) if not isinstance(parents, Tensor) else parents)
        if par.dim() != 1 or par.dtype.is_floating_point or par.dtype == torch.bool:
            raise InputError(
                f"parents: expected a 1-D integer array [L+I], got {tuple(par.shape)} {par.dtype}"
            )
        par = par.detach().to("cpu", torch.int64)
        N, L = int(par.numel()), int(n_leaves)
        if not 1 <= L <= N:
            raise InputError(f"n_leaves: expected 1..{N} (the length of parents), got {n_leaves}")
        tree = ParentTree(par.numpy(), L)  # checks the values, the leaves and for cycles
        depths, roots = torch.from_numpy(tree.depths), torch.from_numpy(tree.roots)
        anc = torch.from_numpy(tree.ancestors(np.arange(L)))  # every leaf's ancestor at every depth
        # depth-first leaf order: sorting root-to-leaf paths lexicographically makes every subtree's
        # leaves one contiguous run
        keys = anc.numpy()
        order = torch.from_numpy(np.lexsort(keys[:, ::-1].T).astype(np.int64))
        pos = torch.empty(L, dtype=torch.int64)
        pos[order] = torch.arange(L)
        valid = anc >= 0
        nodes_flat = anc[valid]
        pos_flat = pos.unsqueeze(1).expand_as(anc)[valid]
        lo = torch.full((N,), L, dtype=torch.int64).scatter_reduce(0, nodes_flat, pos_flat, "amin")
        hi = torch.zeros(N, dtype=torch.int64).scatter_reduce(0, nodes_flat, pos_flat + 1, "amax")
        lo = torch.minimum(lo, hi)  # nodes without leaves: empty run
        n_children = torch.zeros(N, dtype=torch.int64).index_add_(
            0, par[par >= 0], torch.ones(int((par >= 0).sum()), dtype=torch.int64)
        )
        is_cand = (torch.arange(N) >= L) & (par >= 0) & (n_children >= 2)
        return cls(
            parents=par,
            n_leaves=L,
            roots=roots,
            depths=depths,
            order=order,
            lo=lo,
            hi=hi,
            ancestors=anc,
            lca_nodes=is_cand.nonzero().flatten(),
        )
