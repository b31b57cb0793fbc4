"""Named levels cut where the 2D supervision puts its levels (``export.level_rule: supervision``).

Each training view's supervision is a forest over its leaves (roots: the coarsest regions of the
view, leaves: the finest). Seen through the splats (the (splat, leaf, weight) pairs that
:func:`h2g_points.train.lift.lift_to_splats` records for every view), each group of the 3D tree has
a mask in every view it appears in, and so an IoU with every node of that view's forest.

Level ``k`` of ``L`` stands for the nodes at relative depth ``t_k = k / (L - 1)`` of the forests:
on every root-to-leaf path of ``P`` edges, the node ``round(t_k P)`` edges below the root (level 0:
the roots, level L-1: the leaves). A group's score for level k is its IoU with the best-matching
level-k node of each view, averaged over the views with the group's visible weight. The cut of the
tree for level k (an antichain of groups, nested inside the cut of level k-1) maximises the summed
``size x score`` of its groups, by dynamic programming over the tree; a splat's label at level k is
the group of the cut on its branch (or its deepest group where its branch ends above the cut).

The rule reads the method's own input, never the ground truth: the named levels follow the levels
the 2D trees hold (with SAM-like nested proposals: whole objects or groups at the roots, parts at
the leaves), whatever distances the features put between them.
"""

from __future__ import annotations

import numpy as np

from h2g_points.export.hierarchy import GroupTree


def _leaf_membership(parents: np.ndarray, n_leaves: int) -> np.ndarray:
    """float [nodes, leaves]: 1 where the leaf lies under the node (a leaf under itself)."""
    n = parents.shape[0]
    m = np.zeros((n, n_leaves))
    for leaf in range(n_leaves):
        node = leaf
        while node >= 0:
            m[node, leaf] = 1.0
            node = parents[node]
    return m


def _level_nodes(parents: np.ndarray, n_leaves: int, t: float) -> np.ndarray:
    """Forest nodes at relative depth ``t`` of the root-to-leaf paths (one per leaf, deduplicated)."""
    out = set()
    for leaf in range(n_leaves):
        path = [leaf]
        while parents[path[-1]] >= 0:
            path.append(int(parents[path[-1]]))
        path.reverse()  # root .. leaf
        out.add(path[int(round(t * (len(path) - 1)))])
    return np.asarray(sorted(out), np.int64)


def level_scores(tree: GroupTree, pairs: dict, forests: dict, levels: int) -> np.ndarray:
    """float [M, levels]: every group's agreement (IoU, view-weighted) with each level of the forests.

    ``pairs``: arrays ``view`` (index into ``forests``' keys order as given by ``views``), ``splat``,
    ``leaf``, ``weight``; ``forests``: view index -> (parents, n_leaves)."""
    m = tree.num_nodes
    order = np.argsort(tree.depth)[::-1]  # children before parents
    par = tree.parent
    num = np.zeros((m, levels))
    den = np.zeros(m)
    ts = [0.0] if levels == 1 else [k / (levels - 1) for k in range(levels)]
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
        for n in order:  # up the tree: a group holds its descendants
            if par[n] >= 0:
                c[par[n]] += c[n]
        member = _leaf_membership(np.asarray(parents), n_leaves)
        inter = c @ member.T  # [M, nodes of the forest]
        area3 = c.sum(1)
        area2 = member @ c[0] if c.shape[0] else np.zeros(member.shape[0])
        union = area3[:, None] + area2[None, :] - inter
        iou = np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
        for k, t in enumerate(ts):
            nodes = _level_nodes(np.asarray(parents), n_leaves, t)
            num[:, k] += area3 * iou[:, nodes].max(axis=1)
        den += area3
    return num / np.maximum(den, 1e-12)[:, None]


def supervision_cuts(tree: GroupTree, scores: np.ndarray) -> list[np.ndarray]:
    """For every level, the bool [M] cut (nested, coarse to fine) maximising sum size x score."""
    m, levels = scores.shape
    size = tree.size.astype(np.float64)
    kids = tree.children
    absorbed = size - np.array([sum(size[c] for c in kids[n]) for n in range(m)])
    order = np.argsort(tree.depth)[::-1]
    cuts = []
    allowed = np.zeros(m, bool)
    allowed[0] = True  # level 0 starts from the root
    for k in range(levels):
        own = size * scores[:, k]
        best = np.zeros(m)
        take = np.zeros(m, bool)
        for n in order:
            below = absorbed[n] * scores[n, k] + sum(best[c] for c in kids[n]) if kids[n] else -np.inf
            take[n] = own[n] >= below
            best[n] = max(own[n], below)
        cut = np.zeros(m, bool)
        stack = list(np.flatnonzero(allowed))
        while stack:
            n = stack.pop()
            if take[n] or not kids[n]:
                cut[n] = True
            else:
                stack += kids[n]
        cuts.append(cut)
        allowed = cut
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
