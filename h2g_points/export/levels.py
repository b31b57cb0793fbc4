"""Named levels cut where the 2D supervision keeps regions together (``export.level_rule: supervision``).

Each training view's supervision is a forest over its leaves (roots: the coarsest regions of the
view, leaves: the finest). Two leaves of one view are *together at level k of L* when their lowest
common ancestor lies at level at least k of their root-to-leaf paths (:func:`path_level`, mean of
the two paths): relative depth times L - 1 on paths of at least L - 1 edges, and on a shorter path
(a tree with fewer levels than L) the root takes the coarsest levels it lacks. Level 0 asks for the
same tree, level L-1 for the same leaf.

Seen through the splats (the (splat, leaf, weight) pairs that
:func:`h2g_points.train.lift.lift_to_splats` records for every view), every group of the 3D tree
covers pixels of the views' leaves. For a group with children, its *togetherness* at level k is the
weighted fraction of pixel pairs across two different children that the views hold together at
level k (:func:`together_scores`). The cut for level k is found top-down from the cut of level k-1
(level 0 from the root): a group stays whole when its togetherness is at least ``threshold``
(``export.level_together``), when it has no children, or when no view shows two of its children;
otherwise its children are examined (:func:`together_cuts`). Cuts are nested by construction, and a
splat's label at level k is the group of the cut on its branch.

Which pairs make a group's togetherness (``export.level_scope``): those across its children
('children'), those across the children of it and of every group below it ('subtree'), or the
smaller of the two fractions ('both', the default). A linkage tree often peels a small piece off
first (a little of the table, then the rest: the table with the bricks on it); under 'children' the
piece's pairs, mostly together with the rest, keep the group whole although the split below it
separates what the views keep apart.

The rule reads the method's own input, never the ground truth: the named levels follow what the 2D
trees group together, whatever distances the features put between the groups. ``docs/METHOD.md``
has it measured against the rule 'eps' (cuts by the height of the splits).
"""

from __future__ import annotations

import numpy as np

from h2g_points.export.hierarchy import GroupTree

SCOPES = ("children", "subtree", "both")
"""Which pixel pairs of a group :func:`together_scores` reads (``export.level_scope``)."""


def path_level(depth: int, length: int, levels: int) -> float:
    """The level (0 .. levels-1, fractional) of the node at ``depth`` on a root-to-leaf path of
    ``length`` edges: relative depth times ``levels - 1`` on paths at least that long; a shorter path
    (a tree with fewer levels than asked for) gives its root the coarsest levels it lacks, so that a
    chair whose forest is chair -> {seat, back, legs} is one region at the coarse and the middle level
    and its parts are the fine level (and a region that is its own leaf is one region at every level)."""
    if levels <= 1:
        return 0.0
    if length < levels - 1:
        return float(depth + (levels - 1 - length))
    return depth * (levels - 1) / length


def _together(parents: np.ndarray, n_leaves: int, levels: int) -> np.ndarray:
    """bool [levels, L, L]: leaves a and b are together at level k when their lowest common ancestor
    lies at :func:`path_level` >= k on their root-to-leaf paths (mean of the two): level 0 asks for
    the same tree, level L-1 for the same leaf."""
    paths = []
    for leaf in range(n_leaves):
        p = [leaf]
        while parents[p[-1]] >= 0:
            p.append(int(parents[p[-1]]))
        paths.append(p[::-1])  # root .. leaf
    out = np.zeros((levels, n_leaves, n_leaves), bool)
    for a in range(n_leaves):
        pa = paths[a]
        for b in range(a, n_leaves):
            pb = paths[b]
            if pa[0] != pb[0]:
                continue
            if a == b:
                out[:, a, a] = True
                continue
            d = 0
            while d + 1 < min(len(pa), len(pb)) and pa[d + 1] == pb[d + 1]:
                d += 1
            lvl = 0.5 * (path_level(d, len(pa) - 1, levels) + path_level(d, len(pb) - 1, levels))
            k = int(np.floor(lvl + 1e-9))
            out[: k + 1, a, b] = out[: k + 1, b, a] = True
    return out


def together_scores(
    tree: GroupTree, pairs: dict, forests: dict, levels: int, scope: str = "both"
) -> np.ndarray:
    """float [M, levels]: for every group with children, the weighted fraction of pixel pairs that
    the views' forests hold together at each level (NaN without children or without any such pair).

    ``scope`` says which pairs: 'children', those across two of the group's children; 'subtree',
    those across two children of the group or of any group below it (every pair of the group's
    pixels that its tree separates somewhere); 'both' (the default, as ``export.level_scope``), the
    smaller of the two fractions. Under 'children' a group whose split peels a small piece off (a
    little of the table) stays whole even when a split below it separates what the views keep apart
    (the bricks from the table).
    """
    if scope not in SCOPES:
        raise ValueError(f"scope: expected one of {SCOPES}, got {scope!r}")
    num, den = _together_counts(tree, pairs, forests, levels)
    with np.errstate(invalid="ignore", divide="ignore"):
        own = np.where(den[:, None] > 0, num / den[:, None], np.nan)
        if scope == "children":
            return own
        snum, sden = num.copy(), den.copy()
        for n in np.argsort(tree.depth, kind="stable")[::-1]:
            if tree.parent[n] >= 0:
                snum[tree.parent[n]] += snum[n]
                sden[tree.parent[n]] += sden[n]
        sub = np.where(sden[:, None] > 0, snum / sden[:, None], np.nan)
    return sub if scope == "subtree" else np.fmin(own, sub)


def _together_counts(tree: GroupTree, pairs: dict, forests: dict, levels: int):
    """(num [M, levels], den [M]): per group, the weight of the pixel pairs across two of its
    children that the views hold together at each level, and of all such pairs."""
    m = tree.num_nodes
    par = tree.parent
    order = np.argsort(tree.depth)[::-1]
    kids = tree.children
    num = np.zeros((m, levels))
    den = np.zeros(m)
    for v, (parents, n_leaves) in forests.items():
        sel = pairs["view"] == v
        node = tree.leaf[pairs["splat"][sel]]
        leaf = pairs["leaf"][sel]
        w = pairs["weight"][sel].astype(np.float64)
        ok = (node >= 0) & (leaf < n_leaves)
        if not ok.any():
            continue
        c = np.zeros((m, n_leaves))
        np.add.at(c, (node[ok], leaf[ok]), w[ok])
        own = c.copy()
        for n in order:
            if par[n] >= 0:
                c[par[n]] += c[n]
        tog = _together(np.asarray(parents), n_leaves, levels).astype(np.float64)  # [K, L, L]
        for n in range(m):
            if not kids[n]:
                continue
            xs = c[kids[n]]  # [children, L]
            tot = c[n] - own[n]  # the children's sum
            s = xs.sum(1)
            cross = s.sum() ** 2 - (s**2).sum()
            if cross <= 0:
                continue
            for k in range(levels):
                t = tog[k]
                num[n, k] += tot @ t @ tot - np.einsum("cl,lm,cm->", xs, t, xs)
            den[n] += cross
    return num, den


def together_cuts(tree: GroupTree, scores: np.ndarray, threshold: float = 0.5) -> list[np.ndarray]:
    """Nested cuts, coarse to fine: top-down from the previous level's cut, a group is kept whole at
    level k when its children are together at level k with weight >= ``threshold`` (or it has no
    children, or no view shows two of them), else its children are examined."""
    m, levels = scores.shape
    kids = tree.children
    cuts = []
    start = [0]
    for k in range(levels):
        cut = np.zeros(m, bool)
        stack = list(start)
        while stack:
            n = stack.pop()
            s = scores[n, k]
            if not kids[n] or not np.isfinite(s) or s >= threshold:
                cut[n] = True
            else:
                stack += kids[n]
        cuts.append(cut)
        start = list(np.flatnonzero(cut))
    return cuts


def labels_from_cuts(tree: GroupTree, cuts: list[np.ndarray]) -> np.ndarray:
    """int32 [N, L]: per splat, the group of each cut on its branch (its deepest group above a cut)."""
    table = tree.ancestor_table()  # [M, depth+1], root .. node (node repeated below its depth)
    out = np.full((tree.leaf.shape[0], len(cuts)), -1, np.int32)
    ok = tree.leaf >= 0
    chains = table[tree.leaf[ok]]
    rows = np.arange(chains.shape[0])
    for k, cut in enumerate(cuts):
        hit = cut[chains]
        first = np.where(hit.any(axis=1), hit.argmax(axis=1), chains.shape[1] - 1)
        out[ok, k] = chains[rows, first]
    return out
