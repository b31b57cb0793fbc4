"""The tree of groups by average linkage over superpoints (``export.tree: linkage``, the default).

    tree = linkage_tree(tangent, cfg.export, valid=supervised, seed=0)   # a GroupTree

1. Features are reduced to their top ``pca_dim`` principal axes (as the HDBSCAN tree does).
2. Superpoints: with more than ``superpoints`` splats, k-means (k-means++ seeding on a seeded subset
   of ``max_cluster_points`` splats, Lloyd iterations there, then every splat to its nearest centre)
   groups the splats into at most ``superpoints`` tight clusters; below that every splat is its own.
3. Average linkage (UPGMA: the distance of two clusters is the mean distance of their members; here
   the members are superpoint centres, each counted with its splat count) merges the superpoints into
   a binary dendrogram whose merge heights grow towards the root (``export.linkage: ward``: Ward's
   method, the merge that adds least to the within-cluster sum of squares).
4. Condensing, as HDBSCAN condenses its single-linkage tree: walking down from the root, a merge
   whose two sides each hold at least ``min_cluster_size`` splats is a split of the node into two
   children made at that height (the node's ``eps``); a side smaller than that stays in the node
   without a child of its own (its splats' deepest node is the node), and the walk goes on down the
   larger side as the same node.

Every region the features separate at some scale is thus a node, and nodes nest. Named levels cut
the tree by the height of the split that made each node (:meth:`GroupTree.level_labels`, rule
``'eps'``, with the heights in place of the HDBSCAN epsilons); ``docs/export.md`` describes the rule
that picks the cut heights. The recursive HDBSCAN sweep of :mod:`h2g_points.export.hierarchy` is
``export.tree: hdbscan``; ``docs/METHOD.md`` has both measured.
"""

from __future__ import annotations

import numpy as np

from h2g_points.errors import InputError
from h2g_points.export.config import ExportConfig
from h2g_points.export.hierarchy import GroupTree, _reduce


def kmeans(x: np.ndarray, k: int, *, seed: int = 0, sample: int = 20000, iterations: int = 20) -> np.ndarray:
    """int64 [n]: the nearest of ``k`` k-means centres for every row of ``x`` [n, d] (float64).

    k-means++ seeding and Lloyd iterations on a seeded subset of ``sample`` rows, then one assignment
    of all rows. Empty clusters are dropped (labels are compacted to 0..k'-1)."""
    from scipy.spatial import cKDTree

    n = x.shape[0]
    rng = np.random.default_rng(seed)
    xs = x[np.sort(rng.choice(n, sample, replace=False))] if n > sample else x
    k = min(k, xs.shape[0])
    # k-means++ seeding
    centres = np.empty((k, x.shape[1]))
    centres[0] = xs[rng.integers(xs.shape[0])]
    d2 = ((xs - centres[0]) ** 2).sum(1)
    for i in range(1, k):
        total = d2.sum()
        j = rng.choice(xs.shape[0], p=d2 / total) if total > 0 else rng.integers(xs.shape[0])
        centres[i] = xs[j]
        d2 = np.minimum(d2, ((xs - centres[i]) ** 2).sum(1))
    sq = (xs * xs).sum(1)
    for _ in range(iterations):
        dist = sq[:, None] - 2.0 * xs @ centres.T + (centres * centres).sum(1)[None, :]
        lab = dist.argmin(1)
        counts = np.bincount(lab, minlength=k)
        sums = np.zeros_like(centres)
        np.add.at(sums, lab, xs)
        moved = counts > 0
        new = centres.copy()
        new[moved] = sums[moved] / counts[moved, None]
        if np.allclose(new, centres):
            break
        centres = new
    _, labels = cKDTree(centres).query(x, k=1)
    used, labels = np.unique(labels, return_inverse=True)
    return labels.astype(np.int64)


def _merge(dist: np.ndarray, size: np.ndarray, row_of, height=None) -> np.ndarray:
    """scipy-style linkage matrix [m-1, 4] by repeatedly merging the closest pair of clusters of the
    full distance matrix ``dist`` [m, m] (overwritten), clusters weighted by ``size`` [m]: after each
    merge of i and j at distance h, ``row_of(dist, size, i, j, h)`` is the merged cluster's distance
    to every cluster (a Lance-Williams update); ``height(h)`` is the recorded merge height."""
    m = dist.shape[0]
    size = size.astype(np.float64).copy()
    ids = np.arange(m)
    count = np.ones(m, np.int64)
    np.fill_diagonal(dist, np.inf)
    out = np.empty((m - 1, 4))
    for step in range(m - 1):
        i, j = divmod(int(np.argmin(dist)), m)
        if i > j:
            i, j = j, i
        h = dist[i, j]
        out[step] = (ids[i], ids[j], h if height is None else height(h), count[i] + count[j])
        row = row_of(dist, size, i, j, h)
        dist[i, :] = row
        dist[:, i] = row
        dist[i, i] = np.inf
        dist[j, :] = np.inf
        dist[:, j] = np.inf
        size[i] += size[j]
        count[i] += count[j]
        ids[i] = m + step
    return out


def _weighted_average_linkage(c: np.ndarray, w: np.ndarray) -> np.ndarray:
    """scipy-style linkage matrix [m-1, 4] of UPGMA over points ``c`` [m, d] with weights ``w`` [m]:
    the distance of two clusters is the weight-averaged distance of their points."""
    from scipy.cluster.hierarchy import linkage
    from scipy.spatial.distance import pdist, squareform

    if np.all(w == w[0]):
        return linkage(c, method="average")

    def row_of(d, size, i, j, h):  # UPGMA with weights
        return (size[i] * d[i] + size[j] * d[j]) / (size[i] + size[j])

    # weighted UPGMA on the full matrix (m is at most a few thousand superpoints)
    return _merge(squareform(pdist(c)), w, row_of)


def _weighted_ward_linkage(c: np.ndarray, w: np.ndarray) -> np.ndarray:
    """scipy-style linkage matrix [m-1, 4] of Ward's method over points ``c`` [m, d] with weights
    ``w`` [m] (a point of weight k counts as k coincident points): each merge is the one that adds
    least to the within-cluster sum of squares; the height is sqrt(2 * that increase), scipy's
    convention, so that equal weights give scipy's ``linkage(c, 'ward')``."""
    from scipy.spatial.distance import pdist, squareform

    size = w.astype(np.float64)
    # the squared Ward distance of two singletons, 2 w_i w_j / (w_i + w_j) |c_i - c_j|^2, then the
    # Lance-Williams update for Ward with weights
    d2 = squareform(pdist(c, "sqeuclidean")) * (2.0 * np.outer(size, size) / (size[:, None] + size[None, :]))

    def row_of(d, s, i, j, h):
        return ((s + s[i]) * d[i] + (s + s[j]) * d[j] - s * h) / (s + s[i] + s[j])

    return _merge(d2, size, row_of, height=lambda h: np.sqrt(max(h, 0.0)))


def linkage_tree(
    tangent: np.ndarray,
    cfg: ExportConfig | None = None,
    *,
    valid: np.ndarray | None = None,
    seed: int = 0,
) -> GroupTree:
    """The condensed average-linkage tree of groups over ``tangent`` [N, D] (see the module docstring).

    Rows with a non-finite value or ``valid`` False are left out (``leaf`` -1). Deterministic for a
    given ``seed``."""
    cfg = cfg or ExportConfig()
    x = np.asarray(tangent)
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0:
        raise InputError(f"tangent features: expected a non-empty [N, D] array, got shape {list(x.shape)}")
    n = x.shape[0]
    ok = np.isfinite(x).all(axis=1)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    members = np.flatnonzero(ok)
    leaf = np.full(n, -1, np.int32)
    leaf[members] = 0
    mcs = cfg.min_cluster_size

    def single(size: int) -> GroupTree:
        return GroupTree(
            parent=np.array([-1], np.int32),
            depth=np.zeros(1, np.int32),
            eps=np.array([np.inf]),
            step=np.array([-1], np.int32),
            size=np.array([size], np.int64),
            leaf=leaf,
            sweep=[],
            children=[[]],
        )

    if members.size < 2 * mcs:
        return single(members.size)
    rng = np.random.default_rng(seed)
    sample = np.sort(rng.choice(members.size, min(members.size, cfg.max_cluster_points), replace=False))
    coords = _reduce(x, members, sample, cfg.pca_dim)
    if members.size > cfg.superpoints:
        sp = kmeans(coords, cfg.superpoints, seed=seed, sample=cfg.max_cluster_points)
    else:
        sp = np.arange(members.size)
    m = int(sp.max()) + 1
    weight = np.bincount(sp, minlength=m).astype(np.float64)
    centres = np.zeros((m, coords.shape[1]))
    np.add.at(centres, sp, coords)
    centres /= weight[:, None]
    if m < 2:
        return single(members.size)
    if cfg.linkage == "ward":
        Z = _weighted_ward_linkage(centres, weight)
    else:
        Z = _weighted_average_linkage(centres, weight)

    return condense(Z, weight, centres, sp, members, n, cfg.min_cluster_size, cfg.min_persistence)


def condense(
    Z: np.ndarray,
    weight: np.ndarray,
    centres: np.ndarray,
    sp: np.ndarray,
    members: np.ndarray,
    n: int,
    mcs: int,
    ratio: float,
) -> GroupTree:
    """The group tree kept from a linkage matrix ``Z`` over ``m`` weighted points (superpoints).

    1. As HDBSCAN condenses its single-linkage tree: walking down from the root, a merge whose two
       sides each hold at least ``mcs`` splats splits the cluster into two children made at that
       height (their ``eps``); a smaller side falls out into the cluster without a child of its own,
       and the walk goes on down the larger side as the same cluster.
    2. Persistence: a cluster made at height ``b`` has a core height ``s``: walking down its larger
       side, the height of the merge below which less than half of its splats remain, or of its
       next split if that comes first. It lives across ``[s, b]``; unless ``b >= ratio * s`` it is a
       chance split of one blob (whose halves are as wide as the blob) or one step of a chain of
       merges at one scale, and it is dropped: its children and splats join its parent, which then
       has more than two children. The root is always kept.
    3. The pieces that fell out of a cluster with children go, top-down, to the child whose centre
       (mean of its superpoint centres, weighted by splats) is nearest, so that every cluster is
       partitioned by its children and every splat's deepest group is a leaf of the tree.
    """
    m = weight.shape[0]
    total = 2 * m - 1
    left = np.full(total, -1, np.int64)
    right = np.full(total, -1, np.int64)
    height = np.zeros(total)
    size = np.zeros(total)
    size[:m] = weight
    for s, (a, b, h, _) in enumerate(Z):
        node = m + s
        left[node], right[node], height[node] = int(a), int(b), h
        size[node] = size[int(a)] + size[int(b)]

    parent, birth, core = [-1], [np.inf], [0.0]
    sp_node = np.zeros(m, np.int64)
    stack = [(total - 1, 0)]
    while stack:
        dnode, g = stack.pop()
        half = 0.5 * size[dnode]
        core_set = False
        while dnode >= m:
            a, b = left[dnode], right[dnode]
            if size[a] >= mcs and size[b] >= mcs:
                if not core_set:
                    core[g] = float(height[dnode])
                for child in (a, b):
                    parent.append(g)
                    birth.append(float(height[dnode]))
                    core.append(0.0)
                    stack.append((child, len(parent) - 1))
                break
            small, big = (a, b) if size[a] < size[b] else (b, a)
            if not core_set and size[big] < half:
                core[g], core_set = float(height[dnode]), True
            _assign(small, g, left, right, m, sp_node)
            dnode = big
        else:
            sp_node[dnode] = g
    par = np.asarray(parent, np.int64)
    bth = np.asarray(birth)
    keep = bth >= ratio * np.asarray(core)
    keep[0] = True
    up = np.zeros(par.size, np.int64)  # the kept node standing for every condensed node
    kept_parent: list[int] = []
    kept_eps: list[float] = []
    for c in range(par.size):  # parents come before their children
        if keep[c]:
            up[c] = len(kept_parent)
            kept_parent.append(-1 if c == 0 else int(up[par[c]]))
            kept_eps.append(float(bth[c]))
        else:
            up[c] = up[par[c]]
    parent_a = np.asarray(kept_parent, np.int32)
    depth = np.zeros(parent_a.size, np.int32)
    for g in range(1, parent_a.size):
        depth[g] = depth[parent_a[g]] + 1
    group = _push_down(up[sp_node], parent_a, weight, centres)
    leaf = np.full(n, -1, np.int32)
    leaf[members] = group[sp].astype(np.int32)
    heights = np.asarray(kept_eps, np.float64)
    sweep = sorted({h for h in heights.tolist() if np.isfinite(h)}, reverse=True)
    pos = {h: i for i, h in enumerate(sweep)}
    step = np.array([pos.get(h, -1) for h in heights.tolist()], np.int32)
    children: list[list[int]] = [[] for _ in range(parent_a.size)]
    for c in range(1, parent_a.size):
        children[parent_a[c]].append(c)
    tree = GroupTree(
        parent=parent_a,
        depth=depth,
        eps=heights,
        step=step,
        size=np.zeros(parent_a.size, np.int64),
        leaf=leaf,
        sweep=sweep,
        n_hdbscan=0,
        capped=False,
        children=children,
    )
    tree.recount()
    return tree


def _push_down(group: np.ndarray, parent: np.ndarray, weight: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Superpoints assigned to a group with children move to the nearest child, top-down."""
    k = parent.size
    kids: list[list[int]] = [[] for _ in range(k)]
    for c in range(1, k):
        kids[parent[c]].append(c)
    depth = np.zeros(k, np.int64)
    for c in range(1, k):
        depth[c] = depth[parent[c]] + 1
    # subtree centres from the first assignment
    sums = np.zeros((k, centres.shape[1]))
    mass = np.zeros(k)
    np.add.at(sums, group, centres * weight[:, None])
    np.add.at(mass, group, weight)
    for g in np.argsort(depth)[::-1]:
        if parent[g] >= 0:
            sums[parent[g]] += sums[g]
            mass[parent[g]] += mass[g]
    mean = sums / np.maximum(mass, 1e-12)[:, None]
    group = group.copy()
    for g in np.argsort(depth, kind="stable"):
        if not kids[g]:
            continue
        own = np.flatnonzero(group == g)
        if own.size == 0:
            continue
        ch = np.asarray(kids[g])
        d = ((centres[own, None, :] - mean[None, ch, :]) ** 2).sum(-1)
        group[own] = ch[d.argmin(1)]
    return group


def _assign(dnode: int, g: int, left, right, m: int, sp_node: np.ndarray) -> None:
    """Every superpoint under dendrogram node ``dnode`` gets group node ``g`` as its deepest node."""
    stack = [dnode]
    while stack:
        d = stack.pop()
        if d < m:
            sp_node[d] = g
        else:
            stack += [left[d], right[d]]
