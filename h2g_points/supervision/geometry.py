"""Per-view geometry from the colour stage's fitted splats, at the supervision's working size.

The rasteriser renders every view once (``top_k`` contributors, expected depth, alpha); from that:

- ``depth`` [h, w]: expected depth along the optical axis where the splats are opaque enough
  (``alpha >= MIN_ALPHA``; elsewhere 0 and ``valid`` False);
- ``normals`` [h, w, 3]: unit world-frame normals facing the camera, either from the depth map
  (``supervision.geometry_normals: depth``, cross product of the back-projected neighbours, the
  one-sided difference with the smaller depth change on each axis so that normals do not bend over
  occlusion edges) or from the splats' shortest axes (``splats``: each splat's axis of least scale,
  turned towards the camera, composited like a colour);
- ``points`` [h, w, 3]: the world points of the depth;
- ``segments`` [P, h, w]: for every partition of the 3D segmentation (:mod:`.proposals3d`) the
  segment whose splats carry the majority of the pixel's compositing weight (-1: none or no
  majority) -- the visible, unoccluded part of each 3D segment.

Edge maps for the region merging: :func:`depth_jumps` (morphological gradient of log depth, so a
jump is relative to the depth) and :func:`normal_creases` (1 - the smallest cosine between a
pixel's normal and its 8 neighbours').
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

MIN_ALPHA = 0.5
"""Pixels whose rendered alpha is below this have no surface (no depth, normal or segment)."""
SEGMENT_TOP_K = 4
"""Contributors per pixel that vote for the pixel's 3D segment."""


@dataclass
class ViewGeometry:
    """Rendered geometry of one view at the working size (h, w)."""

    depth: np.ndarray  # float32 [h, w], 0 where not valid
    valid: np.ndarray  # bool [h, w]
    normals: np.ndarray  # float32 [h, w, 3] world frame, facing the camera; 0 where not valid
    points: np.ndarray  # float32 [h, w, 3] world; 0 where not valid
    segments: np.ndarray  # int32 [P, h, w] visible 3D segment per partition (-1: none)
    partitions: tuple[str, ...] = ()  # name of each partition (Segmentation3D.names)

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.depth.shape[0]), int(self.depth.shape[1])

    def resized(self, shape: tuple[int, int]) -> ViewGeometry:
        """The same geometry on another grid (nearest neighbour: no blending across edges)."""
        if shape == self.shape:
            return self
        h, w = shape

        def rs(a):
            return cv2.resize(a, (w, h), interpolation=cv2.INTER_NEAREST)

        segs = self.segments
        segs = np.stack([rs(x) for x in segs]) if segs.shape[0] else np.zeros((0, h, w), np.int32)
        return ViewGeometry(
            depth=rs(self.depth),
            valid=rs(self.valid.astype(np.uint8)) > 0,
            normals=rs(self.normals),
            points=rs(self.points),
            segments=segs,
            partitions=self.partitions,
        )


def working_size(height: int, width: int, cfg) -> tuple[int, int]:
    """(h, w) of the working image of the supervision of a view of size (height, width): the
    processing size (``max_side``) shrunk to ``builtin_work_side`` as the builtin proposals do."""
    H, W = height, width
    if cfg.max_side and max(H, W) > cfg.max_side:
        s = cfg.max_side / max(H, W)
        H, W = max(1, round(H * s)), max(1, round(W * s))
    s = min(1.0, cfg.builtin_work_side / max(H, W))
    if s >= 1.0:
        return H, W
    return max(1, round(H * s)), max(1, round(W * s))


def splat_normals(splats) -> np.ndarray:
    """float64 [N, 3] unit world-frame axis of least scale of every splat (sign arbitrary)."""
    import torch

    from h2g_points.geometry.rotation import quat_to_rotmat

    with torch.no_grad():
        R = quat_to_rotmat(splats.quats.double()).numpy()  # columns: the splat's axes
    k = np.argmin(splats.scales.double().numpy(), axis=1)
    return R[np.arange(R.shape[0]), :, k]


def _backproject(depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """World points [h, w, 3] (float64) of a depth map under pinhole K (pixel centres at +0.5)."""
    h, w = depth.shape
    u = (np.arange(w) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(h) + 0.5 - K[1, 2]) / K[1, 1]
    cam = np.empty((h, w, 3))
    cam[..., 0] = u[None, :] * depth
    cam[..., 1] = v[:, None] * depth
    cam[..., 2] = depth
    return cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]


def normals_from_points(points: np.ndarray, valid: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Unit normals [h, w, 3] of a map of points: cross product of one-sided differences, on each axis
    the side with the smaller depth change (a normal does not bend over an occlusion edge)."""

    def side_diff(axis: int) -> np.ndarray:
        fwd = np.zeros_like(points)
        bwd = np.zeros_like(points)
        dfw = np.full(depth.shape, np.inf)
        dbw = np.full(depth.shape, np.inf)
        sl = [slice(None)] * 2
        a, b = list(sl), list(sl)
        a[axis], b[axis] = slice(0, -1), slice(1, None)
        a, b = tuple(a), tuple(b)
        ok = valid[a] & valid[b]
        d = np.where(ok, np.abs(depth[b] - depth[a]), np.inf)
        fwd[a] = points[b] - points[a]
        dfw[a] = d
        bwd[b] = points[b] - points[a]
        dbw[b] = d
        use_fwd = dfw <= dbw
        out = np.where(use_fwd[..., None], fwd, bwd)
        out[~np.isfinite(np.minimum(dfw, dbw))] = 0.0
        return out

    n = np.cross(side_diff(1), side_diff(0))
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(norm > 0, n / np.maximum(norm, 1e-30), 0.0)


def render_view_geometry(
    splats,
    view,
    height: int,
    width: int,
    *,
    normals: str = "depth",
    segmentation=None,
    snormals: np.ndarray | None = None,
) -> ViewGeometry:
    """Depth, normals, points and visible 3D segments of ``view`` rendered at ``width x height``.

    ``segmentation`` a :class:`~h2g_points.supervision.proposals3d.Segmentation3D` (or None: no
    segments); ``snormals`` [N, 3] the splats' shortest axes (computed when None and needed).
    """
    import torch

    from h2g_points.render import core_available, rasterize
    from h2g_points.render.cameras import camera_tensors, scaled_K

    cam, K = camera_tensors(view, width, height, dtype=torch.float64)
    R = np.asarray(view.cam_from_world, np.float64)[:3, :3]
    centre = np.asarray(view.center, np.float64)
    means = splats.means.float()
    if normals == "splats":
        sn = splat_normals(splats) if snormals is None else snormals
        towards = (centre[None] - splats.means.double().numpy()) * sn
        sn = np.where(towards.sum(axis=1, keepdims=True) < 0, -sn, sn)
        values = torch.from_numpy((sn @ R.T).astype(np.float32))  # camera frame
    else:
        values = torch.ones(len(splats), 1)
    with torch.no_grad():
        out = rasterize(
            means,
            splats.quats.float(),
            splats.scales.float(),
            splats.opacities.float(),
            values,
            cam,
            K,
            int(width),
            int(height),
            top_k=SEGMENT_TOP_K if segmentation is not None else 0,
            backend="cpp" if core_available() else "torch",
        )
    alpha = out.alpha.numpy()
    valid = alpha >= MIN_ALPHA
    depth = np.where(valid, out.depth.numpy(), 0.0).astype(np.float64)
    valid &= depth > 0
    Kp = scaled_K(view, width, height)
    wfc = np.asarray(view.world_from_cam, np.float64)
    points = _backproject(depth, Kp, wfc)
    points[~valid] = 0.0
    if normals == "splats":
        nc = out.values.numpy().astype(np.float64)
        nw = nc @ R  # camera -> world
        norm = np.linalg.norm(nw, axis=-1, keepdims=True)
        nw = np.where(norm > 1e-6, nw / np.maximum(norm, 1e-30), 0.0)
    else:
        nw = normals_from_points(points, valid, depth)
        towards = ((centre[None, None] - points) * nw).sum(axis=-1)
        nw = np.where((towards < 0)[..., None], -nw, nw)
    nw[~valid] = 0.0
    if segmentation is not None and segmentation.n_partitions:
        segs = visible_segments(segmentation.labels, out.ids.numpy(), out.weights.numpy(), valid)
        names = tuple(segmentation.names)
    else:
        segs = np.zeros((0, height, width), np.int32)
        names = ()
    return ViewGeometry(
        depth=depth.astype(np.float32),
        valid=valid,
        normals=nw.astype(np.float32),
        points=points.astype(np.float32),
        segments=segs,
        partitions=names,
    )


def visible_segments(
    labels: np.ndarray, ids: np.ndarray, weights: np.ndarray, valid: np.ndarray
) -> np.ndarray:
    """int32 [P, h, w]: per partition, the segment holding more than half of a pixel's top-K weight.

    ``labels`` int32 [P, N] (segment of every splat per partition, -1: none); ``ids`` [h, w, K]
    (-1 padding) and ``weights`` [h, w, K] of the rendered contributors.
    """
    P = labels.shape[0]
    h, w, K = ids.shape
    ok = ids >= 0
    wts = np.where(ok, weights, 0.0).astype(np.float64)
    total = wts.sum(axis=-1)
    safe = np.where(ok, ids, 0)
    out = np.full((P, h, w), -1, np.int32)
    for p in range(P):
        lab = np.where(ok, labels[p][safe], -1)  # [h, w, K]
        best_w = np.zeros((h, w))
        best = np.full((h, w), -1, np.int64)
        for k in range(K):
            lk = lab[..., k]
            wk = (wts * (lab == lk[..., None])).sum(axis=-1)
            take = (lk >= 0) & (wk > best_w)
            best_w = np.where(take, wk, best_w)
            best = np.where(take, lk, best)
        keep = valid & (best >= 0) & (best_w > 0.5 * total)
        out[p] = np.where(keep, best, -1)
    return out


def fill_segment_holes(
    geom: ViewGeometry, close: float, jump: float, crease_deg: float, top_level=("room", "top", "scene")
) -> ViewGeometry:
    """``geom`` with the holes of its top-level segments filled: in each view, a pixel that no
    top-level segment holds but that lies inside one segment's outline (its mask closed with a disc
    of ``close`` times the view's shorter side, then its holes filled) takes that segment's labels in
    every partition, grown from the segment's own pixels one 4-neighbour step at a time over valid
    pixels without a depth jump (``jump``, as :func:`depth_jumps`) or a normal crease
    (``crease_deg``). The plain, sparsely splatted middle of an object that the 3D segmentation left
    out joins the object around it; a surface beside the object does not."""
    from scipy.ndimage import binary_fill_holes

    from h2g_points.supervision.proposals3d import top_level_map

    P = geom.segments.shape[0]
    names = list(geom.partitions)
    tops = [names.index(n) for n in top_level if n in names]
    comp = top_level_map(geom) if P and close > 0 else None  # 'room', then 'scene' (or 'top')
    if comp is None:
        return geom
    h, w = geom.shape
    segs = geom.segments.reshape(P, -1)
    held = (segs[tops] >= 0).any(axis=0).reshape(h, w)
    if held.all() or not held.any() or h * w > 1 << 24:
        return geom
    crease = 1.0 - np.cos(np.radians(crease_deg))
    passable = geom.valid & (depth_jumps(geom) < jump) & (normal_creases(geom) < crease)
    r = max(1, int(round(close * min(h, w) / 2)))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    # what grows is the index (+1) of a source pixel, whose labels a reached pixel copies; exact in
    # float32 (cv2.dilate's type) up to 2^24 pixels
    key = (np.arange(h * w, dtype=np.float64) + 1).reshape(h, w).astype(np.float32)
    lab = np.zeros((h, w), np.float32)  # the source a free pixel takes (0: none)
    taken = held.copy()
    for t in np.unique(comp[comp >= 0]).tolist():
        mask = comp == t
        padded = np.pad(mask.astype(np.uint8), r + 1)  # no closing against the image border
        closed = cv2.morphologyEx(padded, cv2.MORPH_CLOSE, disc)[r + 1 : r + 1 + h, r + 1 : r + 1 + w]
        outline = binary_fill_holes(closed > 0)
        free = outline & ~taken & passable
        if not free.any():
            continue
        ys, xs = np.nonzero(outline)  # the outline holds the mask: grow inside its box only
        box = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
        free, m = free[box], mask[box]
        cur = np.where(m, key[box], 0).astype(np.float32)
        for _ in range(h + w):
            grown = cv2.dilate(cur, cross)
            take = free & (grown > 0) & (cur == 0)
            if not take.any():
                break
            cur[take] = grown[take]
            free &= ~take
        got = (cur > 0) & ~m & ~taken[box]
        lab[box][got] = cur[got]
        taken[box] |= got
    got = (lab > 0).ravel()
    if not got.any():
        return geom
    out = segs.copy()
    out[:, got] = segs[:, lab.ravel()[got].astype(np.int64) - 1]
    return replace(geom, segments=out.reshape(P, h, w))


def depth_jumps(geom: ViewGeometry) -> np.ndarray:
    """float32 [h, w]: the morphological gradient (3x3 max - min) of log depth; a valid pixel next to
    one without a surface counts as a jump of 1."""
    d = np.where(geom.valid, np.log(np.maximum(geom.depth, 1e-12)), 0.0).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    big = np.float32(1e6)
    hi = cv2.dilate(np.where(geom.valid, d, -big).astype(np.float32), kernel)
    lo = cv2.erode(np.where(geom.valid, d, big).astype(np.float32), kernel)
    g = np.where(geom.valid, hi - lo, 0.0)
    invalid_near = cv2.dilate((~geom.valid).astype(np.uint8), kernel) > 0
    g = np.where(geom.valid & invalid_near, np.maximum(g, 1.0), g)
    return np.clip(g, 0.0, 10.0).astype(np.float32)


def normal_creases(geom: ViewGeometry) -> np.ndarray:
    """float32 [h, w] in [0, 2]: 1 - the smallest cosine between a pixel's normal and any valid one of
    its 8 neighbours (0 on smooth surfaces, 1 at a right-angle crease)."""
    n = geom.normals.astype(np.float32)
    h, w = geom.shape
    pad = np.pad(n, ((1, 1), (1, 1), (0, 0)))
    vpad = np.pad(geom.valid, 1)
    worst = np.ones((h, w), np.float32)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            nb = pad[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
            vb = vpad[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
            cos = (n * nb).sum(axis=-1)
            worst = np.where(vb & geom.valid, np.minimum(worst, cos), worst)
    return np.where(geom.valid, 1.0 - worst, 0.0).astype(np.float32)
