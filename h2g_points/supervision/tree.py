"""Trees over the leaves of one image from a symmetric affinity (paper Sec. 3.1, appendix C).

Dasgupta's cost of a tree T over similarities W,

    C(T; W) = sum_{a<b} W_ab |Leaf(LCA_T(a, b))|,

favours trees where similar leaves meet in small subtrees. Its top-down approximation splits each
node by a sparsest cut; the paper uses recursive spectral bisection (the sign of the Fiedler vector
of the normalised Laplacian) as a fast surrogate. :func:`sparsest_cut_tree` is the exact recursive
uniform sparsest cut, exponential in n, kept for the comparison in ``tools/bench_spectral.py``.

A :class:`Tree` numbers the leaves ``0..n-1`` (the rows of ``W``) and then the internal nodes;
``parents[v]`` is -1 at the root. ``heights[v]`` of an internal node is one minus the mean affinity
between leaves in different children of ``v`` (leaves: 0), the quantity that ``flatten_gap`` compares.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import eigh
from scipy.sparse.csgraph import connected_components

from h2g_points.errors import InputError
from h2g_points.trees import ParentTree

SYMMETRY_TOL = 1e-6
"""Relative tolerance of the symmetry check on W."""
FIEDLER_FLAT = 1e-10
"""A Fiedler vector whose spread is below this (relative) is treated as constant."""
MAX_EXACT_LEAVES = 22
"""sparsest_cut_tree enumerates 2^(n-1) bipartitions at the root: refuse larger n."""


@dataclass
class Tree:
    """A rooted tree (or forest) over ``n_leaves`` leaves followed by internal nodes, with the merge
    height of every node: a :class:`~h2g_points.trees.ParentTree` (``.structure``) with heights."""

    parents: np.ndarray  # int64 [n + I], -1 at roots
    n_leaves: int
    heights: np.ndarray  # float64 [n + I], 0 at leaves

    @property
    def n_nodes(self) -> int:
        return int(self.parents.shape[0])

    @property
    def structure(self) -> ParentTree:
        return ParentTree(self.parents, self.n_leaves)

    def children(self) -> list[list[int]]:
        return self.structure.children()

    def depths(self) -> np.ndarray:
        """Depth of every node (roots: 0)."""
        return self.structure.depths

    def roots(self) -> np.ndarray:
        """Root of every node."""
        return self.structure.roots

    def leaf_sets(self) -> np.ndarray:
        """bool [n_nodes, n_leaves]: which leaves lie under each node."""
        return self.structure.leaf_sets()


def node_depths(parents: np.ndarray) -> np.ndarray:
    """Depth of every node of a parent array (roots: 0); :class:`~h2g_points.trees.ParentTree`."""
    return ParentTree(parents).depths


def node_roots(parents: np.ndarray) -> np.ndarray:
    """Root of every node of a parent array; :class:`~h2g_points.trees.ParentTree`."""
    return ParentTree(parents).roots


def leaf_indicator(parents: np.ndarray, n_leaves: int) -> np.ndarray:
    """bool [N, n_leaves]: which leaves lie under each node; :class:`~h2g_points.trees.ParentTree`."""
    return ParentTree(parents, n_leaves).leaf_sets()


def _check_affinity(W, name: str = "W") -> np.ndarray:
    W = np.asarray(W, dtype=np.float64)
    if W.ndim != 2 or W.shape[0] != W.shape[1]:
        raise InputError(f"{name}: expected a square affinity matrix [n, n], got shape {W.shape}")
    if not np.all(np.isfinite(W)):
        raise InputError(f"{name}: expected finite affinities, found NaN or inf")
    if W.size and W.min() < 0:
        raise InputError(f"{name}: expected non-negative affinities, found {W.min():.3g}")
    scale = max(float(np.abs(W).max()) if W.size else 0.0, 1e-300)
    if W.size and np.abs(W - W.T).max() > SYMMETRY_TOL * scale:
        raise InputError(
            f"{name}: expected a symmetric affinity, found |W - W^T| up to {np.abs(W - W.T).max():.3g}"
        )
    W = 0.5 * (W + W.T)
    np.fill_diagonal(W, 0.0)  # self-affinity plays no part in cuts or in Dasgupta's cost
    return W


def _fiedler_split(sub: np.ndarray) -> np.ndarray:
    """Boolean side of each vertex of a connected graph (>= 3 vertices), the first vertex on True."""
    m = sub.shape[0]
    d = sub.sum(axis=1)
    dinv = 1.0 / np.sqrt(d)
    A = dinv[:, None] * sub * dinv[None, :]
    # the two largest eigenpairs of D^-1/2 W D^-1/2 = the two smallest of the normalised Laplacian
    _, vecs = eigh(A, subset_by_index=[m - 2, m - 1])
    f = dinv * vecs[:, 0]  # generalised eigenvector of (D - W) f = lambda D f: same signs
    spread = float(np.ptp(f))
    if spread <= FIEDLER_FLAT * max(float(np.abs(f).max()), 1e-300):
        side = np.arange(m) < (m + 1) // 2  # constant vector: halve by index
    else:
        side = f > 0
        if side.all() or not side.any():  # all one sign: split at the median (stable order)
            order = np.argsort(f, kind="stable")
            side = np.zeros(m, dtype=bool)
            side[order[(m) // 2 :]] = True
    if not side[0]:
        side = ~side
    return side


def _split(W: np.ndarray, S: np.ndarray, method: str) -> list[np.ndarray]:
    sub = W[np.ix_(S, S)]
    if S.shape[0] == 2:
        return [S[:1], S[1:]]
    ncomp, lab = connected_components(sub > 0, directed=False)
    if ncomp > 1:  # components first (labels are numbered by their first vertex)
        return [S[lab == c] for c in range(ncomp)]
    if method == "spectral":
        side = _fiedler_split(sub)
    else:
        side = _sparsest_cut(sub)
    return [S[side], S[~side]]


def _sparsest_cut(sub: np.ndarray) -> np.ndarray:
    """Exact uniform sparsest cut min_A W(A, A^c) / (|A| |A^c|) by enumeration; first vertex in A."""
    m = sub.shape[0]
    best, best_side = np.inf, None
    rest = m - 1
    total = 1 << rest
    chunk = 1 << 15
    bits = 1 << np.arange(rest, dtype=np.int64)
    for start in range(0, total - 1, chunk):  # codes 0..2^rest-2: A = {0} + subset, never all
        codes = np.arange(start, min(start + chunk, total - 1), dtype=np.int64)
        B = np.ones((codes.shape[0], m), dtype=np.float64)
        B[:, 1:] = (codes[:, None] & bits[None, :]) != 0
        cut = ((B @ sub) * (1.0 - B)).sum(axis=1)
        size = B.sum(axis=1)
        sparsity = cut / (size * (m - size))
        k = int(np.argmin(sparsity))
        if best_side is None or sparsity[k] < best:  # strict: the first minimum wins
            best, best_side = float(sparsity[k]), B[k].astype(bool)
    return best_side


def _build(W: np.ndarray, method: str, flatten_gap: float) -> Tree:
    n = W.shape[0]
    if n == 0:
        return Tree(np.zeros(0, np.int64), 0, np.zeros(0))
    if n == 1:
        return Tree(np.full(1, -1, np.int64), 1, np.zeros(1))
    parents = [-1] * n
    heights = [0.0] * n
    stack = [(np.arange(n), -1)]
    while stack:
        S, parent = stack.pop()
        if S.shape[0] == 1:
            parents[int(S[0])] = parent
            continue
        v = len(parents)
        parents.append(parent)
        parts = _split(W, S, method)
        sizes = np.array([p.shape[0] for p in parts], dtype=np.float64)
        within = sum(float(W[np.ix_(p, p)].sum()) for p in parts)
        cross_pairs = 0.5 * (sizes.sum() ** 2 - (sizes**2).sum())
        cross = 0.5 * (float(W[np.ix_(S, S)].sum()) - within)
        heights.append(1.0 - cross / cross_pairs)
        for p in reversed(parts):  # pushed in reverse so that children are numbered in order
            stack.append((p, v))
    tree = Tree(np.asarray(parents, dtype=np.int64), n, np.asarray(heights, dtype=np.float64))
    return flatten(tree, flatten_gap) if flatten_gap > 0 else tree


def spectral_tree(W, flatten_gap: float = 0.0) -> Tree:
    """Recursive spectral bisection of a symmetric non-negative affinity ``W`` [n, n].

    Each node splits its leaves by the sign of the Fiedler vector of the normalised Laplacian of the
    induced subgraph, down to singletons. A disconnected subgraph is first split into its connected
    components (one multi-way node). Degenerate splits are deterministic: a constant vector halves the
    leaves by index, a one-signed one splits at its median; the side holding the lowest index comes
    first. The diagonal of ``W`` is ignored. With ``flatten_gap > 0`` adjacent internal nodes whose
    heights differ by less than the gap are merged (multi-way relations, see :func:`flatten`).
    """
    return _build(_check_affinity(W), "spectral", flatten_gap)


def sparsest_cut_tree(W, flatten_gap: float = 0.0) -> Tree:
    """Exact recursive uniform sparsest cut (Dasgupta's top-down construction), for small n only.

    Each node is split by the bipartition minimising W(A, A^c) / (|A| |A^c|), found by enumerating
    all of them (2^(m-1) - 1 for a node of m leaves); disconnected subgraphs are split by components
    as in :func:`spectral_tree`. Refuses n > MAX_EXACT_LEAVES.
    """
    W = _check_affinity(W)
    if W.shape[0] > MAX_EXACT_LEAVES:
        raise InputError(
            f"W: sparsest_cut_tree enumerates 2^(n-1) cuts, expected n <= {MAX_EXACT_LEAVES}, got n = {W.shape[0]}"
        )
    return _build(W, "exact", flatten_gap)


def flatten(tree: Tree, gap: float) -> Tree:
    """Merge each internal node into its parent when ``height(parent) - height(node) < gap``.

    Nodes are visited from the root down and compared with the node they would join (their nearest
    kept ancestor), so a chain of small steps is merged as long as each step is small relative to
    the kept ancestor. Leaves are never merged. Internal nodes are renumbered in their old order.
    """
    n, parents, heights = tree.n_leaves, tree.parents, tree.heights
    if gap <= 0 or tree.n_nodes <= n + 1:
        return tree
    order = np.argsort(node_depths(parents), kind="stable")
    rep = np.arange(tree.n_nodes)  # the kept node that stands for each node
    keep = np.ones(tree.n_nodes, dtype=bool)
    for v in order:
        p = parents[v]
        if p < 0:
            continue
        target = rep[p]
        if v >= n and heights[target] - heights[v] < gap:
            keep[v] = False
            rep[v] = target
    new_id = np.full(tree.n_nodes, -1, dtype=np.int64)
    kept = np.flatnonzero(keep)
    new_id[kept] = np.arange(kept.shape[0])
    new_parents = np.array([-1 if parents[v] < 0 else new_id[rep[parents[v]]] for v in kept], dtype=np.int64)
    return Tree(new_parents, n, heights[kept].copy())


def dasgupta_cost(tree: Tree, W, normalized: bool = False) -> float:
    """Dasgupta's cost sum_{a<b} W_ab |Leaf(LCA(a, b))| of ``tree`` over affinity ``W`` [n, n].

    Pairs with no common ancestor (a forest) count as meeting at a virtual root over all n leaves.
    ``normalized`` divides by n * sum_{a<b} W_ab, the cost of the flat tree (1.0 for a star).
    """
    W = _check_affinity(W)
    n = tree.n_leaves
    if W.shape[0] != n:
        raise InputError(f"W: expected [{n}, {n}] for a tree over {n} leaves, got {W.shape}")
    X = tree.leaf_sets().astype(np.float64)  # [V, n]
    within = 0.5 * np.einsum("vi,ij,vj->v", X, W, X)  # sum_{a<b in v} W_ab
    sizes = X.sum(axis=1)
    child_sum = np.zeros(tree.n_nodes)
    np.add.at(child_sum, tree.parents[tree.parents >= 0], within[tree.parents >= 0])
    cost = float((sizes * (within - child_sum)).sum())
    total = 0.5 * float(W.sum())
    root_within = float(within[tree.parents < 0].sum())
    cost += n * (total - root_within)
    if normalized:
        return cost / (n * total) if total > 0 else 0.0
    return cost
