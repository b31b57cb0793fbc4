"""Previews of an image's supervision for a person to look at (``WORK/supervision/preview/<stem>.png``):
the photo, the leaves coloured by their place in the tree, and coloured by their root; with the
view's geometry a second row: the rendered depth, the normals and the top-level 3D segments."""

from __future__ import annotations

import numpy as np

from h2g_points.supervision.format import ImageSupervision
from h2g_points.utils.palette import GOLDEN, hsv_to_rgb


def leaf_colours(sup: ImageSupervision) -> tuple[np.ndarray, np.ndarray]:
    """(per-leaf RGB by tree position, per-leaf RGB by root) uint8 [L, 3] each.

    Every tree gets a hue band; its leaves take hues in depth-first order inside the band, so that
    leaves meeting low in the tree get close colours (as in the paper's overview figure).
    """
    L = sup.n_leaves
    if L == 0:
        return np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.uint8)
    kids = sup.tree.children()
    roots = np.flatnonzero(sup.parents < 0).tolist()
    hue = np.zeros(L)
    sat = np.zeros(L)
    root_hue = np.zeros(L)
    for r_i, r in enumerate(roots):
        order = []
        stack = [r]
        while stack:
            v = stack.pop()
            if v < L:
                order.append(v)
            stack.extend(reversed(kids[v]))
        base = (r_i * GOLDEN) % 1.0
        band = 0.12 if len(order) > 1 else 0.0
        for k, a in enumerate(order):
            t = k / max(len(order) - 1, 1)
            hue[a] = (base + band * (t - 0.5)) % 1.0
            sat[a] = 0.45 + 0.5 * ((k * 0.37) % 1.0)
            root_hue[a] = base
    by_tree = hsv_to_rgb(hue, sat, 0.95)
    by_root = hsv_to_rgb(root_hue, 0.75, 0.9)
    return by_tree, by_root


def geometry_panels(geometry, shape: tuple[int, int]) -> list[np.ndarray]:
    """uint8 [H, W, 3] pictures of a ViewGeometry at ``shape``: depth (near bright), world normals
    (as RGB) and the top-level 3D segments (one colour each; black: none)."""
    import cv2

    from h2g_points.supervision.proposals3d import top_level_map
    from h2g_points.utils.palette import group_colors

    H, W = shape
    g = geometry.resized((H, W))
    panels = []
    d = g.depth.astype(np.float64)
    if g.valid.any():
        ld = np.log(np.maximum(d, 1e-12))
        lo, hi = np.percentile(ld[g.valid], [1, 99])
        t = np.clip((hi - ld) / max(hi - lo, 1e-9), 0, 1)
    else:
        t = np.zeros_like(d)
    grey = (40 + 215 * t).astype(np.uint8)
    grey[~g.valid] = 0
    panels.append(np.repeat(grey[..., None], 3, axis=2))
    nrm = ((g.normals * 0.5 + 0.5) * 255).astype(np.uint8)
    nrm[~g.valid] = 0
    panels.append(nrm)
    top = top_level_map(g)
    seg = np.zeros((H, W, 3), np.uint8)
    if top is not None and (top >= 0).any():
        seg[top >= 0] = group_colors(top[top >= 0])
        edge = np.zeros((H, W), bool)
        edge[:, 1:] |= top[:, 1:] != top[:, :-1]
        edge[1:, :] |= top[1:, :] != top[:-1, :]
        seg[edge] = 20
    panels.append(seg)
    return [cv2.resize(p, (W, H), interpolation=cv2.INTER_NEAREST) for p in panels]


def preview_image(image: np.ndarray, sup: ImageSupervision, geometry=None) -> np.ndarray:
    """uint8 [H, 3W, 3]: the photo | leaves coloured by tree | leaves coloured by root, edges dark;
    with ``geometry`` [2H, 3W, 3], a second row of :func:`geometry_panels`."""
    lab = sup.leaf_labels
    by_tree, by_root = leaf_colours(sup)
    panels = [image]
    edge = np.zeros(lab.shape, bool)
    edge[:, 1:] |= lab[:, 1:] != lab[:, :-1]
    edge[1:, :] |= lab[1:, :] != lab[:-1, :]
    for col in (by_tree, by_root):
        p = (0.35 * image).astype(np.uint8)  # unlabeled pixels: the dimmed photo
        inside = lab >= 0
        if col.shape[0]:
            p[inside] = (0.7 * col[lab[inside]] + 0.3 * image[inside]).astype(np.uint8)
        p[edge] = 20
        panels.append(p)
    row = np.concatenate(panels, axis=1)
    if geometry is None:
        return row
    return np.concatenate([row, np.concatenate(geometry_panels(geometry, lab.shape), axis=1)], axis=0)
