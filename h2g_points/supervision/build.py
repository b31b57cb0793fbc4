"""The supervision of one image (paper Sec. 3.1): proposals (:mod:`.proposals`) -> leaves and the
proposal containment forest (:mod:`.leaves`) -> leaf descriptors (:mod:`.descriptors`) -> one tree per
root group (:func:`build_forest`, trees of :mod:`.tree`) -> an :class:`~.format.ImageSupervision`.
"""

from __future__ import annotations

import os
import time

import cv2
import numpy as np

from h2g_points.errors import InputError
from h2g_points.supervision.descriptors import affinity, l2_normalize, leaf_descriptors
from h2g_points.supervision.format import ImageSupervision
from h2g_points.supervision.leaves import LeafSet, ProposalSet, build_leaves
from h2g_points.supervision.proposals import image_proposals
from h2g_points.supervision.tree import spectral_tree
from h2g_points.trees import ParentTree


def _group_tree(W: np.ndarray, flatten_gap: float) -> tuple[np.ndarray, np.ndarray]:
    t = spectral_tree(W, flatten_gap=flatten_gap)
    return t.parents, t.heights


def build_forest(
    leaves: LeafSet, z: np.ndarray, mode: str = "spectral", flatten_gap: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(parents [L + I], heights [L + I]) of the image's forest, one tree per root group.

    Leaves whose proposals share a root proposal form a group (the paper's root-induced group).

    - ``spectral`` (the paper's, default): each group's tree is :func:`spectral_tree` of the dense
      affinity ``max(0, z_u . z_v)`` over all its leaves; the containment structure inside a group
      is not used.
    - ``containment``: the proposals' containment forest is kept above the leaves (a proposal's
      children are its child proposals that hold leaves and its own leaf); a proposal with more than
      two children orders them by :func:`spectral_tree` over their area-weighted mean descriptors,
      and a proposal with one child is skipped. With weak descriptors (``builtin``) this keeps the
      nesting the proposals already found and lets the descriptors decide only among siblings.
    - ``nesting``: the containment forest as the proposals give it: a proposal with more than two
      children is one node over all of them (no bisection among siblings), so that a tree's depth
      counts proposals and the export's levels (relative depth on the root-to-leaf paths) follow
      the masks' own levels (a group, its objects, their parts). The same forest as
      ``containment`` with a ``flatten_gap`` above 1 (every sibling tree flattened into its root).

    Internal nodes of a group are numbered after all leaves, group by group (groups ordered by
    their lowest leaf). A group of one leaf is that leaf alone (a root).
    """
    L = leaves.n_leaves
    parents: list[int] = [-1] * L
    heights: list[float] = [0.0] * L
    mroots = leaves.mask_roots()
    leaf_root = mroots[leaves.leaf_mask] if L else np.zeros(0, np.int64)
    areas = np.bincount(leaves.labels[leaves.labels >= 0].ravel(), minlength=L).astype(np.float64)
    groups: dict[int, list[int]] = {}
    for a in range(L):
        groups.setdefault(int(leaf_root[a]), []).append(a)

    def attach(sub_parents: np.ndarray, sub_heights: np.ndarray, members: list[int]) -> int:
        """Append a tree over ``members`` (its leaves) and return the node standing for its root."""
        k = len(members)
        ids = list(members) + [len(parents) + i for i in range(sub_parents.shape[0] - k)]
        parents.extend([-1] * (sub_parents.shape[0] - k))
        heights.extend(sub_heights[k:].tolist())
        top = -1
        for v, p in enumerate(sub_parents.tolist()):
            if p < 0:
                top = ids[v]
            else:
                parents[ids[v]] = ids[p]
        return top

    if mode == "spectral":
        for members in groups.values():
            if len(members) == 1:
                continue
            sub = z[members]
            p, h = _group_tree(affinity(sub), flatten_gap)
            attach(p, h, members)
    elif mode in ("containment", "nesting"):
        M = leaves.mask_parents.shape[0]
        kids: list[list[int]] = [[] for _ in range(M)]
        for m in range(M):
            if leaves.mask_parents[m] >= 0:
                kids[int(leaves.mask_parents[m])].append(m)
        own = {int(m): a for a, m in enumerate(leaves.leaf_mask.tolist())}
        has = np.zeros(M, dtype=bool)
        for m in own:
            r = m
            while r >= 0 and not has[r]:
                has[r] = True
                r = int(leaves.mask_parents[r])

        def build(m: int) -> tuple[int, np.ndarray, float]:
            """(node, summed descriptor, area) of proposal m's subtree."""
            items = [build(c) for c in kids[m] if has[c]]
            if m in own:
                a = own[m]
                items.append((a, z[a] * areas[a], areas[a]))
            if len(items) == 1:
                return items[0]
            nodes = [it[0] for it in items]
            desc = l2_normalize(np.stack([it[1] for it in items]))
            if mode == "nesting":  # one node over all of them: the proposal itself
                k = len(nodes)
                W = affinity(desc)
                cross = W[~np.eye(k, dtype=bool)]
                p = np.asarray([k] * k + [-1], np.int64)
                h = np.asarray([0.0] * k + [1.0 - float(cross.mean())])
            else:
                p, h = _group_tree(affinity(desc), flatten_gap)
            top = attach(p, h, nodes)  # the sub-tree's leaves stand for `nodes`
            return top, sum(it[1] for it in items), sum(it[2] for it in items)

        for root in sorted({int(r) for r in leaf_root}, key=lambda r: min(groups[r])):
            build(root)
    else:
        raise InputError(
            f"config key 'supervision.tree_mode': expected 'spectral', 'containment' or 'nesting', got {mode!r}"
        )
    return np.asarray(parents, dtype=np.int64), np.asarray(heights, dtype=np.float64)


def _resize_cells(props: ProposalSet, shape: tuple[int, int]) -> ProposalSet:
    if props.shape == shape:
        return props
    h, w = shape
    cells = cv2.resize(props.cells, (w, h), interpolation=cv2.INTER_NEAREST)
    return ProposalSet(cells.astype(np.int32), props.members)


def add_geometry_proposals(props: ProposalSet, geometry, cfg) -> tuple[ProposalSet, dict]:
    """The geometric steps on a view's proposals (at the processing size), with
    ``geometry_proposals3d`` on: image proposals that straddle top-level 3D segments are dropped
    ('builtin' source, ``geometry_straddle``) or replaced by their pieces (``geometry_straddled``);
    then the visible 3D segments are added (they take the
    dropped ones' place). Returns the set and counts."""
    from h2g_points.supervision.proposals3d import (
        segment_masks,
        split_by_segments,
        straddling,
        top_level_map,
    )

    info = {"straddling_dropped": 0, "proposals3d": 0}
    if geometry is None or not geometry.segments.shape[0]:
        return props, info
    h, w = props.shape
    if (
        cfg.proposals == "builtin"
        and cfg.geometry_straddle > 0
        and cfg.geometry_proposals3d
        and props.n_masks
    ):
        top = top_level_map(geometry)
        if top is not None:
            if top.shape != (h, w):
                top = cv2.resize(top, (w, h), interpolation=cv2.INTER_NEAREST)
            drop = straddling(props, top, cfg.geometry_straddle)
            if drop.any():
                kept = props.subset(~drop)
                if cfg.geometry_straddled != "drop":
                    pieces = split_by_segments(
                        props.subset(drop),
                        top,
                        cfg.builtin_min_area,
                        uncovered_only=cfg.geometry_straddled == "uncovered",
                    )
                    info["straddling_pieces"] = pieces.n_masks
                    if pieces.n_masks:
                        kept = kept.concat(pieces) if kept.n_masks else pieces
                props = kept
            info["straddling_dropped"] = int(drop.sum())
    if cfg.geometry_proposals3d:
        extra = segment_masks(geometry, (h, w), cfg.builtin_min_area, cfg.builtin_max_area)
        info["proposals3d"] = extra.n_masks
        if extra.n_masks:
            props = props.concat(extra) if props.n_masks else extra
    return props, info


def supervise_image(
    image: np.ndarray,
    cfg,
    *,
    stem: str = "image",
    scene_dir: str | os.PathLike | None = None,
    geometry=None,
) -> ImageSupervision:
    """The supervision of one image (uint8 [H, W, 3] RGB); ``cfg`` is a SupervisionConfig.

    ``geometry``: the view's :class:`~h2g_points.supervision.geometry.ViewGeometry` rendered from the
    fitted splats (None: image-only cues); its cues are used as the ``geometry_*`` keys say."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(f"image {stem}: expected uint8 [H, W, 3] RGB, got {image.dtype} {image.shape}")
    H, W = image.shape[:2]
    t0 = time.perf_counter()
    if cfg.max_side and max(H, W) > cfg.max_side:
        s = cfg.max_side / max(H, W)
        h, w = max(1, round(H * s)), max(1, round(W * s))
        small = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    else:
        h, w, small = H, W, image
    src = small if cfg.proposals in ("builtin", "sam") else image  # precomputed masks: view size
    props = _resize_cells(
        image_proposals(src, cfg, stem=stem, scene_dir=scene_dir, geometry=geometry), (h, w)
    )
    props, geo_info = add_geometry_proposals(props, geometry, cfg)
    t1 = time.perf_counter()
    leaves = build_leaves(props, cfg.containment, cfg.closing_kernel, cfg.min_leaf_area)
    t2 = time.perf_counter()
    geo_desc = geometry if getattr(cfg, "geometry_descriptors", False) else None
    z = leaf_descriptors(small, leaves.labels, leaves.n_leaves, cfg, stem=stem, geometry=geo_desc)
    t3 = time.perf_counter()
    parents, heights = build_forest(leaves, z, cfg.resolved_tree_mode(), cfg.flatten_gap)
    t4 = time.perf_counter()
    labels = leaves.labels
    if (h, w) != (H, W):
        labels = cv2.resize(labels, (W, H), interpolation=cv2.INTER_NEAREST)
    L = leaves.n_leaves
    tree = ParentTree(parents, L)
    roots = tree.roots[:L]
    stats = {
        "proposals": props.n_masks,
        "leaves": L,
        "nodes": int(parents.shape[0]),
        "trees": int(len(set(roots.tolist()))),
        "unlabeled": float((labels < 0).mean()),
        "geometry": geometry is not None,
        **geo_info,
        "seconds": {
            "proposals": t1 - t0,
            "leaves": t2 - t1,
            "descriptors": t3 - t2,
            "trees": t4 - t3,
        },
    }
    return ImageSupervision(
        leaf_labels=labels.astype(np.int32),
        parents=parents.astype(np.int32),
        roots=roots.astype(np.int32),
        depths=tree.depths.astype(np.int32),
        heights=heights.astype(np.float32),
        stats=stats,
    )
