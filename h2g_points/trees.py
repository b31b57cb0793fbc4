"""Rooted forests over parent arrays, the one tree type of the package.

A :class:`ParentTree` numbers its nodes ``0..N-1``; ``parents[v]`` is the parent of node ``v`` and -1
at a root. When ``n_leaves`` > 0 the nodes ``0..n_leaves-1`` are the leaves (they have no children)
and the internal nodes follow, as in the supervision files. It answers what every stage re-derived
before: the root and the depth of every node, the children, the leaves under every node and the
ancestor of every node at every depth. The stages wrap it for their own needs:
:class:`h2g_points.supervision.tree.Tree` (a tree with merge heights), the supervision files'
:class:`~h2g_points.supervision.format.ImageSupervision` (``.tree``), the losses'
:class:`~h2g_points.train.forest.Forest` (torch tensors and the tables of the triplet sampler) and
the export's :class:`~h2g_points.export.hierarchy.GroupTree` (a tree of groups grown by HDBSCAN).

    tree = ParentTree([2, 2, -1], n_leaves=2)
    tree.depths, tree.roots      # [1, 1, 0], [2, 2, 2]
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from h2g_points.errors import InputError


@dataclass(frozen=True, eq=False)
class ParentTree:
    """A validated forest over ``parents`` (see the module doc). Construction checks ``parents`` and
    computes depths and roots; it raises :class:`InputError` (naming ``name``) for a value out of
    range, a leaf with children or a cycle."""

    parents: np.ndarray  # int64 [N], -1 at roots
    n_leaves: int = 0
    name: str = field(default="parents", repr=False)
    depths: np.ndarray = field(init=False, repr=False)  # int64 [N], roots 0
    roots: np.ndarray = field(init=False, repr=False)  # int64 [N], the root of every node (a root: itself)

    def __post_init__(self):
        name = self.name
        par = np.asarray(self.parents)
        if par.ndim != 1 or not np.issubdtype(par.dtype, np.integer):
            raise InputError(f"{name}: expected a 1-D integer array, got {list(par.shape)} {par.dtype}")
        par = par.astype(np.int64)
        N, L = int(par.shape[0]), int(self.n_leaves)
        if not 0 <= L <= N:
            raise InputError(f"n_leaves: expected 0..{N} (the length of {name}), got {self.n_leaves}")
        bad = (par < -1) | (par >= N)
        if bad.any():
            n = int(np.flatnonzero(bad)[0])
            raise InputError(f"{name}: expected values in -1..{N - 1}, got {name}[{n}] = {int(par[n])}")
        leafpar = (par >= 0) & (par < L)
        if leafpar.any():
            n = int(np.flatnonzero(leafpar)[0])
            raise InputError(
                f"{name}: leaves 0..{L - 1} cannot have children, got {name}[{n}] = {int(par[n])}"
            )
        # depths and roots by walking all chains up at once (at most N steps)
        depths = np.zeros(N, np.int64)
        roots = np.arange(N, dtype=np.int64)
        cur = par.copy()
        for _ in range(N + 1):
            up = cur >= 0
            if not up.any():
                break
            depths += up
            roots = np.where(up, cur, roots)
            cur = np.where(up, par[np.maximum(cur, 0)], cur)
        else:
            n = int(np.flatnonzero(cur >= 0)[0])
            raise InputError(f"{name}: expected a forest, got a cycle through node {n}")
        object.__setattr__(self, "parents", par)
        object.__setattr__(self, "n_leaves", L)
        object.__setattr__(self, "depths", depths)
        object.__setattr__(self, "roots", roots)

    @property
    def n_nodes(self) -> int:
        return int(self.parents.shape[0])

    @property
    def max_depth(self) -> int:
        return int(self.depths.max()) if self.n_nodes else 0

    def children(self) -> list[list[int]]:
        """The children of every node, in increasing order."""
        kids: list[list[int]] = [[] for _ in range(self.n_nodes)]
        for v, p in enumerate(self.parents.tolist()):
            if p >= 0:
                kids[p].append(v)
        return kids

    def leaf_sets(self) -> np.ndarray:
        """bool [N, n_leaves]: which leaves lie under each node."""
        x = np.zeros((self.n_nodes, self.n_leaves), dtype=bool)
        x[np.arange(self.n_leaves), np.arange(self.n_leaves)] = True
        for v in np.argsort(-self.depths, kind="stable"):  # children before parents
            p = self.parents[v]
            if p >= 0:
                x[p] |= x[v]
        return x

    def ancestors(self, nodes=None) -> np.ndarray:
        """int64 [len(nodes), max_depth + 1]: the ancestor of each node (default: all) at every depth,
        the node itself at its own depth and -1 below it."""
        nodes = np.arange(self.n_nodes) if nodes is None else np.asarray(nodes, np.int64)
        dmax = int(self.depths[nodes].max()) if nodes.size else 0
        table = np.full((nodes.shape[0], dmax + 1), -1, np.int64)
        rows = np.arange(nodes.shape[0])
        node = nodes.copy()
        for k in range(dmax + 1):
            alive = node >= 0
            table[rows[alive], self.depths[node[alive]]] = node[alive]
            if k < dmax:
                node = np.where(alive, self.parents[np.maximum(node, 0)], node)
        return table
