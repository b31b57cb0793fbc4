"""Per-splat tangent features -> a tree of groups -> nested per-level labels.

The tree is grown as the paper's group-recall protocol grows candidate groups (appendix B.2), applied
to splats instead of pixels: start with one leaf holding every splat; for each cluster-selection
epsilon of a coarse-to-fine schedule (``cfg.sweep``: a few coarser steps, then the paper's 0.50 down
to 0.002; see :mod:`h2g_points.config.export`), cluster every current leaf with HDBSCAN in tangent space
(``min_cluster_size`` = ``min_samples`` = 30), join noise splats to the nearest cluster, discard
clusters smaller than ``min_cluster_size``, and make every accepted cluster a child node, which is
a leaf for the next (smaller) epsilons. A leaf that HDBSCAN leaves whole stays a leaf.

Two things keep this fast on 10^5..10^6 splats without changing what is computed:

* HDBSCAN's hierarchy of a leaf does not depend on epsilon (epsilon only changes which clusters of
  it are selected), so it is built once per node and re-selected for every epsilon
  (:func:`_select`; a test checks it against a fresh ``hdbscan.HDBSCAN`` fit).
* A node with more than ``max_cluster_points`` splats is clustered on a seeded random subset of that
  size; the rest join the cluster of their nearest clustered splat (as noise splats do), and an
  optional PCA per node (``pca_dim``) reduces the features before HDBSCAN and the nearest-neighbour
  search.

Named levels are cuts through the tree by the epsilon at which nodes were made (rule ``'eps'``, the
default): the epsilons at which some node split are cut into L runs at their L - 1 largest jumps in
scale (or ``export.level_eps`` gives each level's lowest epsilon), and a splat's label at
level k is the deepest node of its branch made at an epsilon of runs 0..k. Siblings split off one
after another at neighbouring epsilons (A | BC at 1.0, then B | C at 0.75) thus land in one level,
which a cut by depth (rule ``'depth'``: level k = depth k + 1) would spread over two. Under both
rules a splat's labels run down its own branch of the tree, so every group of level k + 1 lies
inside one group of level k: levels are nested by construction.

    tree = build_hierarchy(tangent, cfg.export, seed=0)   # tangent: [N, D]
    labels = tree.level_labels(3)                          # int32 [N, 3], node ids, -1 = unassigned
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from h2g_points.config.export import ExportConfig
from h2g_points.errors import InputError
from h2g_points.trees import ParentTree
from h2g_points.utils.progress import progress


def scale_runs(eps: np.ndarray, k: int) -> list[np.ndarray]:
    """Cut distinct epsilons (sorted coarse to fine) into at most ``k`` runs at the largest jumps.

    A jump is the ratio between consecutive epsilons (the gap in log eps); the ``k - 1`` largest
    become the cuts (ties: the coarser jump first).
    """
    e = np.asarray(eps, np.float64)
    if e.size == 0:
        return []
    k = max(1, min(k, e.size))
    jumps = np.log(e[:-1]) - np.log(e[1:])
    order = np.argsort(-jumps, kind="stable")[: k - 1]
    cuts = np.sort(order) + 1
    return np.split(e, cuts)


@dataclass
class GroupTree:
    """The tree of groups over N splats, grown by HDBSCAN; node 0 is the root (every clustered splat).
    Its structure is a :class:`~h2g_points.trees.ParentTree` over ``parent`` (the ancestor table)."""

    parent: np.ndarray  # int32 [M], -1 at the root
    depth: np.ndarray  # int32 [M], root 0
    eps: np.ndarray  # float64 [M], the epsilon whose split made the node (inf at the root)
    step: np.ndarray  # int32 [M], index of that epsilon in ``sweep`` (-1 at the root)
    size: np.ndarray  # int64 [M], splats in the node
    leaf: np.ndarray  # int32 [N], the deepest node of every splat, -1 for splats left out (non-finite)
    sweep: list[float] = field(default_factory=list)  # the epsilons swept, coarse to fine
    n_hdbscan: int = 0  # HDBSCAN fits that were run
    capped: bool = False  # True when max_nodes stopped the growth
    children: list[list[int]] = field(default_factory=list)

    @property
    def num_nodes(self) -> int:
        return int(self.parent.shape[0])

    @property
    def max_depth(self) -> int:
        return int(self.depth.max()) if self.num_nodes else 0

    def recount(self) -> None:
        """Set ``size`` from ``leaf``: the splats whose branch passes through each node."""
        counts = np.bincount(self.leaf[self.leaf >= 0], minlength=self.num_nodes).astype(np.int64)
        for node in np.argsort(self.depth, kind="stable")[::-1]:
            if self.parent[node] >= 0:
                counts[self.parent[node]] += counts[node]
        self.size = counts

    def ancestor_table(self) -> np.ndarray:
        """int32 [M, max_depth + 1]: the ancestor of every node at every depth (itself below its depth)."""
        table = ParentTree(self.parent).ancestors()
        own = np.broadcast_to(np.arange(self.num_nodes)[:, None], table.shape)
        return np.where(table >= 0, table, own).astype(np.int32)

    def level_bands(self, levels: int, level_eps: list[float] | None = None) -> list[tuple[float, float]]:
        """(eps_max, eps_min) of the splits that make the nodes of each level (rule 'eps').

        ``level_eps`` gives each level's eps_min; by default the epsilons at which the tree split are
        cut into ``levels`` runs at their ``levels - 1`` largest jumps in scale (:func:`scale_runs`;
        fewer runs when fewer epsilons were used, the finest run then repeats), so that splits at
        neighbouring epsilons land in one level.
        """
        if level_eps:
            if len(level_eps) != levels:
                raise InputError(
                    f"config key 'export.level_eps': expected {levels} values (one per level), got {len(level_eps)}"
                )
            hi = [math.inf] + [float(e) for e in level_eps[:-1]]
            return list(zip(hi, [float(e) for e in level_eps]))
        used = np.unique(self.step[self.step >= 0])
        if used.size == 0:
            return [(math.inf, math.inf)] * levels
        runs = scale_runs(np.asarray([self.sweep[i] for i in used]), levels)
        bands = [(float(r[0]), float(r[-1])) for r in runs]
        return bands + [bands[-1]] * (levels - len(bands))

    def level_labels(
        self, levels: int, rule: str = "eps", level_eps: list[float] | None = None
    ) -> np.ndarray:
        """int32 [N, levels]: the node of every splat at every level, -1 where unassigned.

        rule 'eps': the deepest node on the splat's branch made at an epsilon >= the level's eps_min
        (:meth:`level_bands`); rule 'depth': its ancestor at depth k + 1 (or its deepest node).
        Either way a splat's labels run down its own branch, so finer groups nest in coarser ones.
        """
        table = self.ancestor_table()
        out = np.full((self.leaf.shape[0], levels), -1, np.int32)
        ok = self.leaf >= 0
        chains = table[self.leaf[ok]]  # [n, max_depth + 1] root .. leaf (leaf repeated)
        if rule == "depth":
            cols = np.minimum(np.arange(1, levels + 1), self.max_depth)
            out[ok] = chains[:, cols]
            return out
        if rule != "eps":
            raise InputError(f"config key 'export.level_rule': expected 'eps' or 'depth', got {rule!r}")
        chain_eps = self.eps[chains]  # non-increasing along the branch (inf at the root)
        rows = np.arange(chains.shape[0])
        for k, (_, eps_min) in enumerate(self.level_bands(levels, level_eps)):
            deepest = (chain_eps >= eps_min).sum(axis=1) - 1
            out[ok, k] = chains[rows, deepest]
        return out


def first_levels(labels: np.ndarray, num_nodes: int) -> np.ndarray:
    """int32 [M]: the first (coarsest) level at which each node is a label, -1 if it never is one."""
    first = np.full(num_nodes, -1, np.int32)
    for k in range(labels.shape[1] - 1, -1, -1):
        ids = np.unique(labels[:, k])
        first[ids[ids >= 0]] = k
    return first


# ----------------------------------------------------------------------------------------------
# HDBSCAN with a reusable hierarchy


@dataclass
class _NodeClustering:
    sample: np.ndarray  # int64 [S] positions (into the node's member list) of the clustered subset
    coords: np.ndarray  # float64 [n, d] the node's members in the (PCA-)reduced space
    condensed: np.ndarray  # hdbscan condensed tree (structured array)
    stability: dict


def _fit_tree(x: np.ndarray, cfg: ExportConfig):
    """HDBSCAN's condensed tree and cluster stabilities of ``x`` [S, d] (independent of epsilon)."""
    from h2g_points.utils.hdbscan_tree import fit_tree

    tree = fit_tree(x, cfg.min_cluster_size, cfg.min_samples, algorithm="best")
    return tree.condensed, tree.stability


def _select(condensed, stability: dict, eps: float, cfg: ExportConfig) -> np.ndarray:
    """Flat HDBSCAN labels (int [S], -1 noise) of a fitted tree at cluster-selection epsilon ``eps``.

    Same as ``hdbscan.HDBSCAN(cluster_selection_epsilon=eps, ...).fit(x).labels_``.
    """
    from h2g_points.utils.hdbscan_tree import ClusterTree, select

    tree = ClusterTree(condensed, stability)
    return select(tree, eps, cfg.cluster_selection_method, cfg.allow_single_cluster)


def _reduce(x: np.ndarray, idx: np.ndarray, sample: np.ndarray, dim: int, chunk: int = 65536) -> np.ndarray:
    """float64 [n, d]: rows ``x[idx]`` projected on the top ``dim`` principal axes of ``x[idx[sample]]``.

    No projection when ``dim`` is 0 or D <= dim. Projected in chunks, so that a node of 10^6 splats at
    D=256 never holds a float64 copy of its features.
    """
    if dim <= 0 or x.shape[1] <= dim:
        return x[idx].astype(np.float64)
    xs = x[idx[sample]].astype(np.float64)
    mu = xs.mean(axis=0)
    xc = xs - mu
    _, vecs = np.linalg.eigh(xc.T @ xc)
    axes = vecs[:, ::-1][:, :dim]
    out = np.empty((idx.size, dim), np.float64)
    for lo in range(0, idx.size, chunk):
        out[lo : lo + chunk] = (x[idx[lo : lo + chunk]].astype(np.float64) - mu) @ axes
    return out


def _nearest(coords: np.ndarray, ref: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index into ``ref`` of the nearest of ``coords[ref]`` to every ``coords[queries]``."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(coords[ref]).query(coords[queries], k=1)
    return np.asarray(idx, np.int64)


def _split(clu: _NodeClustering, eps: float, cfg: ExportConfig) -> list[np.ndarray] | None:
    """The node's members split at ``eps`` (positions into its member list), or None if it stays whole."""
    lab_s = _select(clu.condensed, clu.stability, eps, cfg)
    n = clu.coords.shape[0]
    labels = np.full(n, -1, np.int64)
    labels[clu.sample] = lab_s
    while True:
        ids, counts = np.unique(labels[labels >= 0], return_counts=True)
        if ids.size < 2:
            return None
        keep = ids[counts >= cfg.min_cluster_size]
        small = np.isin(labels, ids[counts < cfg.min_cluster_size])
        labels[small] = -1  # discarded clusters: their splats join the nearest accepted cluster
        if keep.size < 2:
            return None
        if not small.any():
            break
    free = np.flatnonzero(labels < 0)
    if free.size:
        ref = np.flatnonzero(labels >= 0)
        labels[free] = labels[ref[_nearest(clu.coords, ref, free)]]
    ids, counts = np.unique(labels, return_counts=True)
    if ids.size < 2 or counts.min() < cfg.min_cluster_size:  # cannot happen after the loop above
        return None
    order = np.argsort(labels, kind="stable")
    bounds = np.cumsum(counts)[:-1]
    return np.split(order, bounds)


def build_hierarchy(
    tangent: np.ndarray,
    cfg: ExportConfig | None = None,
    *,
    valid: np.ndarray | None = None,
    seed: int = 0,
    show_progress: bool = True,
) -> GroupTree:
    """Grow the tree of groups over ``tangent`` [N, D] (rows with a non-finite value are left out).

    ``valid`` (bool [N]) leaves out more rows. Deterministic for a given ``seed``.
    """
    cfg = cfg or ExportConfig()
    x = np.asarray(tangent)
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0:
        raise InputError(f"tangent features: expected a non-empty [N, D] array, got shape {list(x.shape)}")
    if not np.issubdtype(x.dtype, np.floating):
        raise InputError(f"tangent features: expected floating point values, got {x.dtype}")
    n = x.shape[0]
    ok = np.isfinite(x).all(axis=1)
    if valid is not None:
        valid = np.asarray(valid, bool)
        if valid.shape != (n,):
            raise InputError(f"valid: expected a bool [N] mask with N={n}, got shape {list(valid.shape)}")
        ok &= valid
    members0 = np.flatnonzero(ok)

    sweep = cfg.sweep
    parent, depth, eps_of, step_of, members = [-1], [0], [math.inf], [-1], [members0]
    leaf = np.full(n, -1, np.int32)
    leaf[members0] = 0
    active = [0] if members0.size >= 2 * cfg.min_cluster_size else []
    cache: dict[int, _NodeClustering] = {}
    n_fits = 0
    capped = False

    def clustering(node: int) -> _NodeClustering | None:
        nonlocal n_fits
        if node in cache:
            return cache[node]
        idx = members[node]
        rng = np.random.default_rng([seed, node])
        m = idx.size
        if m > cfg.max_cluster_points:
            sample = np.sort(rng.choice(m, cfg.max_cluster_points, replace=False))
        else:
            sample = np.arange(m)
        coords = _reduce(x, idx, sample, cfg.pca_dim)
        condensed, stability = _fit_tree(coords[sample], cfg)
        n_fits += 1
        if not (condensed["child_size"] > 1).any():  # no cluster split anywhere: never splits
            return None
        clu = _NodeClustering(sample=sample, coords=coords, condensed=condensed, stability=stability)
        cache[node] = clu
        return clu

    bar = progress(sweep, desc="hierarchy") if show_progress else sweep
    for step, eps in enumerate(bar):
        next_active: list[int] = []
        for node in active:
            if capped:
                next_active.append(node)
                continue
            clu = clustering(node)
            if clu is None:
                continue  # a final leaf
            parts = _split(clu, eps, cfg)
            if parts is None:
                next_active.append(node)
                continue
            if len(parent) + len(parts) > cfg.max_nodes:
                capped = True
                next_active.append(node)
                continue
            del cache[node]
            for part in parts:
                child = len(parent)
                idx = members[node][part]
                parent.append(node)
                depth.append(depth[node] + 1)
                eps_of.append(float(eps))
                step_of.append(step)
                members.append(idx)
                leaf[idx] = child
                if idx.size >= 2 * cfg.min_cluster_size:
                    next_active.append(child)
        active = next_active
        if hasattr(bar, "set_postfix"):
            bar.set_postfix(nodes=len(parent), leaves=len(active))
        if not active:
            break

    m = len(parent)
    children: list[list[int]] = [[] for _ in range(m)]
    for c in range(1, m):
        children[parent[c]].append(c)
    return GroupTree(
        parent=np.asarray(parent, np.int32),
        depth=np.asarray(depth, np.int32),
        eps=np.asarray(eps_of, np.float64),
        step=np.asarray(step_of, np.int32),
        sweep=list(sweep),
        size=np.asarray([len(v) for v in members], np.int64),
        leaf=leaf,
        n_hdbscan=n_fits,
        capped=capped,
        children=children,
    )
