"""Pictures of the labelled splats drawn on the CPU with the project's own rasteriser (no GPU, no open3d).

    scene = load_splat_scene(OUT, cloud)                  # cloud: viewer.load_cloud(OUT)
    cam = best_training_camera(scene, 800, 600) or orbit_cameras(scene, 1, 800, 600)[0]
    image = draw_picture(scene, cam, level=1)             # uint8 [H, W, 3]
    paths = write_turntable(scene, DIR, frames=24, level=1, size=(640, 480))

``h2g-points view --screenshot`` and ``--turntable DIR`` draw with this (``--renderer open3d`` too,
where open3d cannot render offscreen); so does the demo's report.

What is drawn: the exported splats of the work folder (``OUT/run.json``) as Gaussians, so surfaces
look solid. Each pixel's group is voted by its top-K contributors, coarse to fine, exactly as
``render-levels`` labels pixels (:func:`h2g_points.export.renders.vote_labels`); it is painted in
the group's palette colour, shaded by the surface's slope (Lambert, from the contributors' depth),
and darkened where a neighbouring pixel belongs to another group, so that neighbouring groups stay
apart even where their colours come close. A legend names the level and counts its groups.

Floaters (splats that float in the air between the cameras: low opacity, seen by no training view)
are hidden unless ``show_floaters``: a splat is hidden when its opacity is below ``MIN_OPACITY`` or
when no training view (up to ``VIS_MAX_VIEWS`` of them, rendered at ``VIS_MAX_SIDE`` pixels) gives it
a compositing weight of ``MIN_VIEW_WEIGHT`` in any pixel. Without the scene's cameras a statistical
outlier test on the positions (mean distance to the 8 nearest splats above median + 3 robust sigma)
stands in for the second test. Without the work folder's splats, the PLY's points are drawn as round
splats sized by their spacing.

Viewpoints: a screenshot uses the training camera that sees the most splats (its intrinsics fitted
to the picture, aspect kept); a turntable orbits the point the training cameras look at, at their
median distance and height, about their mean up direction, starting at that camera. Without cameras
the orbit circles the cloud's centre about its smallest principal axis at 30 degrees elevation.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from h2g_points.errors import InputError
from h2g_points.layout import OutDir
from h2g_points.utils.palette import group_colors

MIN_OPACITY = 0.05  # splats fainter than this are floaters
MIN_VIEW_WEIGHT = 0.05  # ... and those that no training view gives this much weight in some pixel
VIS_MAX_VIEWS = 16
VIS_MAX_SIDE = 320
VIS_TOP_K = 8
TOP_K = 8  # contributors per pixel that vote for its group
MIN_ALPHA = 0.5  # pixels with less rendered alpha are background
BACKGROUND = (255, 255, 255)
OUTLINE = 0.35  # brightness factor of pixels on a group boundary / silhouette
CREASE = 0.7  # ... on a depth step inside one group
AMBIENT = 0.5  # shade = AMBIENT + (1 - AMBIENT) * ((1 + n . light) / 2)^2 ("wrapped" Lambert: no flat black)
LIGHT = np.array([-0.35, -0.55, -1.0]) / np.linalg.norm(
    [-0.35, -0.55, -1.0]
)  # camera axes, towards the light
LEGEND_SWATCHES = 8


@dataclass
class PictureCamera:
    """A pinhole camera with the attributes of a scene View that :func:`render_topk` reads."""

    K: np.ndarray  # float64 [3, 3]
    cam_from_world: np.ndarray  # float64 [4, 4], OpenCV axes (x right, y down, z forward)
    width: int
    height: int

    @property
    def centre(self) -> np.ndarray:
        r, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        return -r.T @ t


def fit_camera(view, width: int, height: int) -> PictureCamera:
    """``view``'s pose with its intrinsics scaled to fit ``width x height`` (aspect kept, centred)."""
    s = min(width / view.width, height / view.height)
    K = np.array(view.K, np.float64).copy()
    K[0, 0] *= s
    K[1, 1] *= s
    K[0, 1] = K[1, 0] = 0.0
    K[0, 2] = K[0, 2] * s + (width - view.width * s) / 2.0
    K[1, 2] = K[1, 2] * s + (height - view.height * s) / 2.0
    K[2] = (0.0, 0.0, 1.0)
    return PictureCamera(K, np.asarray(view.cam_from_world, np.float64), int(width), int(height))


def look_at(eye, target, up, K: np.ndarray, width: int, height: int) -> PictureCamera:
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking along up: any right will do
        right = np.cross(forward, np.eye(3)[np.argmin(np.abs(forward))])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    m = np.eye(4)
    m[:3, :3] = R
    m[:3, 3] = -R @ eye
    return PictureCamera(np.asarray(K, np.float64), m, int(width), int(height))


@dataclass
class SplatScene:
    """The splats a picture draws, with their labels (rows of ``points_levels.ply`` kept)."""

    splats: object  # h2g_points.splats.Splats [M]
    labels: np.ndarray  # int32 [M, L]
    rgb: np.ndarray  # uint8 [M, 3]
    level_names: list[str]
    keep: np.ndarray  # int64 [M]: the rows of points_levels.ply drawn
    views: list = field(default_factory=list)  # the scene's training views ([] when it cannot load)
    hidden: int = 0  # floaters left out
    total: int = 0  # exported splats
    floater_rule: str = ""  # how floaters were found (for the log)
    source: str = ""  # where the splats came from (for the log)

    @property
    def num_levels(self) -> int:
        return int(self.labels.shape[1])

    @property
    def means(self) -> np.ndarray:
        return self.splats.means.numpy().astype(np.float64)


def _training_views(o: OutDir) -> list:
    try:
        from h2g_points.scene import load_scene

        scene_dir, _ = o.read_binding()
        scene = load_scene(scene_dir, None)
    except (ImportError, InputError, OSError, KeyError, ValueError):  # scene moved or not a COLMAP scene
        return []
    return list(scene.train_views) or list(scene.views)


def _round_splats(xyz: np.ndarray, opacity: float = 0.9):
    """Isotropic splats at ``xyz`` with a radius of half the spacing to the 4th nearest neighbour."""
    import torch
    from scipy.spatial import cKDTree

    from h2g_points.splats import Splats

    n = len(xyz)
    k = min(5, n)
    if k > 1:
        d, _ = cKDTree(xyz).query(xyz, k=k)
        r = 0.5 * d[:, -1]
        r = np.where(r > 0, r, np.median(r[r > 0]) if (r > 0).any() else 1e-3)
    else:
        r = np.full(n, 1e-2)
    quats = np.zeros((n, 4), np.float32)
    quats[:, 0] = 1.0
    return Splats(
        means=torch.as_tensor(xyz, dtype=torch.float32),
        quats=torch.as_tensor(quats),
        scales=torch.as_tensor(np.repeat(r[:, None], 3, axis=1), dtype=torch.float32),
        opacities=torch.full((n,), float(opacity)),
        colors=torch.zeros(n, 3),
    )


def _exported_splats(o: OutDir, cloud):
    """(Splats aligned with the cloud's rows, source description)."""
    from h2g_points.layout import WorkDir
    from h2g_points.splats import Splats

    index = getattr(cloud, "splat_index", None)
    try:
        _, work = o.read_binding()
        splats = Splats.load(WorkDir(work).splats_file)
        if index is not None and len(index) and 0 <= index.min() and index.max() < len(splats):
            import torch

            sub = splats.subset(torch.from_numpy(index.astype(np.int64)))
            if np.allclose(sub.means.numpy(), cloud.xyz, atol=1e-4):
                return sub, f"the splats of {WorkDir(work).splats_file}"
    except (InputError, OSError, KeyError, ValueError):
        pass
    return _round_splats(cloud.xyz.astype(np.float32)), "round splats at the PLY's points (no splat file)"


def view_weights(
    splats, views, *, max_views: int = VIS_MAX_VIEWS, max_side: int = VIS_MAX_SIDE
) -> np.ndarray:
    """float64 [N]: the largest compositing weight each splat gets in any pixel of the training views.

    Up to ``max_views`` views (evenly spaced), each rendered at most ``max_side`` pixels wide or high.
    """
    from h2g_points.export.pixel_labels import render_topk

    best = np.zeros(len(splats), np.float64)
    if not views:
        return best
    step = max(1, math.ceil(len(views) / max_views))
    for v in list(views)[::step]:
        s = min(1.0, max_side / max(v.width, v.height))
        cam = fit_camera(v, max(1, round(v.width * s)), max(1, round(v.height * s)))
        ids, weights, _ = render_topk(splats, cam, VIS_TOP_K)
        ids = np.asarray(ids).reshape(-1)
        weights = np.asarray(weights, np.float64).reshape(-1)
        ok = ids >= 0
        order = np.argsort(weights[ok], kind="stable")  # ascending: the last write per id is its max
        sel_ids, sel_w = ids[ok][order], weights[ok][order]
        per = np.zeros_like(best)
        per[sel_ids] = sel_w
        np.maximum(best, per, out=best)
    return best


def outliers(xyz: np.ndarray, k: int = 8, sigmas: float = 3.0) -> np.ndarray:
    """bool [N]: points whose mean distance to their ``k`` nearest neighbours is unusually large."""
    from scipy.spatial import cKDTree

    n = len(xyz)
    if n <= k + 1:
        return np.zeros(n, bool)
    d, _ = cKDTree(xyz).query(xyz, k=k + 1)
    m = d[:, 1:].mean(axis=1)
    med = np.median(m)
    mad = 1.4826 * np.median(np.abs(m - med))
    return m > med + sigmas * max(mad, 1e-12)


def floaters(splats, views) -> tuple[np.ndarray, str]:
    """(bool [N] splats to hide, one-line description of the rule used)."""
    opacity = splats.opacities.numpy()
    faint = opacity < MIN_OPACITY
    if views:
        unseen = view_weights(splats, views) < MIN_VIEW_WEIGHT
        rule = (
            f"opacity < {MIN_OPACITY} or weight < {MIN_VIEW_WEIGHT} in every training view "
            f"({min(len(views), VIS_MAX_VIEWS)} views)"
        )
    else:
        unseen = outliers(splats.means.numpy().astype(np.float64))
        rule = f"opacity < {MIN_OPACITY} or far from their 8 nearest splats (no training cameras)"
    hide = faint | unseen
    if hide.all():  # nothing would be left: show everything rather than an empty picture
        return np.zeros_like(hide), rule + "; none hidden, the rule would hide them all"
    return hide, rule


def load_splat_scene(out: str | os.PathLike, cloud, *, show_floaters: bool = False) -> SplatScene:
    """The exported splats of ``OUT`` (``cloud``: :func:`h2g_points.export.viewer.load_cloud`)."""
    import torch

    o = OutDir(out)
    splats, source = _exported_splats(o, cloud)
    views = _training_views(o)
    n = len(splats)
    if show_floaters:
        hide, rule = np.zeros(n, bool), "none hidden (--show-floaters)"
    else:
        hide, rule = floaters(splats, views)
    keep = np.flatnonzero(~hide)
    return SplatScene(
        splats=splats.subset(torch.from_numpy(keep)) if len(keep) < n else splats,
        labels=np.ascontiguousarray(cloud.labels[keep]),
        rgb=np.ascontiguousarray(cloud.rgb[keep]),
        level_names=list(cloud.level_names),
        keep=keep,
        views=views,
        hidden=int(hide.sum()),
        total=n,
        floater_rule=rule,
        source=source,
    )


# ----------------------------------------------------------------------------------------------
# viewpoints


def _in_view_counts(xyz: np.ndarray, views) -> np.ndarray:
    counts = np.zeros(len(views), np.int64)
    for i, v in enumerate(views):
        m = np.asarray(v.cam_from_world, np.float64)
        p = xyz @ m[:3, :3].T + m[:3, 3]
        z = p[:, 2]
        front = z > 1e-6
        uv = (p[front] @ np.asarray(v.K, np.float64).T)[:, :2] / z[front, None]
        counts[i] = int(((uv >= 0).all(axis=1) & (uv[:, 0] < v.width) & (uv[:, 1] < v.height)).sum())
    return counts


def best_training_camera(scene: SplatScene, width: int, height: int) -> PictureCamera | None:
    """The training view that sees the most drawn splats, fitted to ``width x height``; None without views."""
    if not scene.views:
        return None
    counts = _in_view_counts(scene.means, scene.views)
    return fit_camera(scene.views[int(np.argmax(counts))], width, height)


def _look_at_point(views) -> np.ndarray | None:
    """The point nearest (least squares) to every camera's optical axis, or None if they are parallel."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for v in views:
        m = np.asarray(v.cam_from_world, np.float64)
        d = m[2, :3]
        c = -m[:3, :3].T @ m[:3, 3]
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ c
    if np.linalg.cond(a) > 1e6:
        return None
    return np.linalg.solve(a, b)


def orbit_cameras(scene: SplatScene, frames: int, width: int, height: int) -> list[PictureCamera]:
    """``frames`` cameras evenly spaced on a circle around the scene (see the module doc)."""
    xyz = scene.means
    centre = _look_at_point(scene.views) if len(scene.views) >= 2 else None
    if centre is not None:
        mats = [np.asarray(v.cam_from_world, np.float64) for v in scene.views]
        up = np.mean([-m[1, :3] for m in mats], axis=0)
        up /= np.linalg.norm(up)
        eyes = np.array([-m[:3, :3].T @ m[:3, 3] for m in mats])
        rel = eyes - centre
        lift = rel @ up
        flat = rel - lift[:, None] * up
        radius = float(np.median(np.linalg.norm(flat, axis=1)))
        height_up = float(np.median(lift))
        best = int(np.argmax(_in_view_counts(xyz, scene.views)))
        first = flat[best] / max(np.linalg.norm(flat[best]), 1e-12)
        f = float(np.median([fit_camera(v, width, height).K[0, 0] for v in scene.views]))
    else:
        centre = np.median(xyz, axis=0)
        x = xyz - centre
        _, _, vt = np.linalg.svd(x[:: max(1, len(x) // 20000)], full_matrices=False)
        up = vt[2] if vt[2, 2] >= 0 else -vt[2]
        half_fov = math.radians(25.0)
        extent = float(np.percentile(np.linalg.norm(x, axis=1), 95)) + 1e-9
        dist = 1.15 * extent / math.sin(half_fov)
        radius, height_up = dist * math.cos(math.radians(30.0)), dist * math.sin(math.radians(30.0))
        first = vt[0]
        f = 0.5 * min(width, height) / math.tan(half_fov)
    if radius < 1e-9:
        radius = 1.0
    second = np.cross(up, first)
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    cams = []
    for i in range(frames):
        a = 2.0 * math.pi * i / frames
        eye = centre + radius * (math.cos(a) * first + math.sin(a) * second) + height_up * up
        cams.append(look_at(eye, centre, up, K, width, height))
    return cams


# ----------------------------------------------------------------------------------------------
# drawing


@dataclass
class Frame:
    """One rendered viewpoint: everything a picture of any level needs."""

    labels: np.ndarray  # int32 [H, W, L] voted group per level (-1 none)
    foreground: np.ndarray  # bool [H, W] rendered alpha >= MIN_ALPHA
    depth: np.ndarray  # float64 [H, W] camera depth of the contributors (weighted), NaN on background
    rgb: np.ndarray  # float64 [H, W, 3] in [0, 1]: the contributors' colours (weighted)
    camera: PictureCamera


def render_frame(scene: SplatScene, cam: PictureCamera, *, top_k: int = TOP_K) -> Frame:
    from h2g_points.export.pixel_labels import render_topk, vote_labels

    ids, weights, alpha = render_topk(scene.splats, cam, top_k)
    ids = np.asarray(ids)
    weights = np.asarray(weights, np.float64)
    alpha = np.asarray(alpha, np.float64)
    labels = vote_labels(ids, weights, scene.labels)
    m = cam.cam_from_world
    z = scene.means @ m[2, :3] + m[2, 3]  # [M] camera depth of every splat centre
    ok = ids >= 0
    safe = np.where(ok, ids, 0)
    w = np.where(ok, weights, 0.0)
    wsum = w.sum(axis=-1)
    fg = (alpha >= MIN_ALPHA) & (wsum > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = (w * z[safe]).sum(axis=-1) / wsum
        colours = scene.rgb.astype(np.float64) / 255.0
        rgb = (w[..., None] * colours[safe]).sum(axis=-2) / wsum[..., None]
    depth = np.where(fg, depth, np.nan)
    rgb = np.where(fg[..., None], np.nan_to_num(rgb), 1.0)
    labels[~fg] = -1
    return Frame(labels=labels, foreground=fg, depth=depth, rgb=rgb, camera=cam)


def shading(frame: Frame) -> np.ndarray:
    """float64 [H, W]: wrapped Lambert shading from the normals of the smoothed depth map (1 where undefined).

    The depth is the contributors' centre depths, smoothed over about 1 % of the picture's shorter
    side within each finest-level group: the splats' own orientations are too noisy to shade with
    (tried: the depth where each ray meets its contributors' planes).
    """
    h, w = frame.depth.shape
    kinv = np.linalg.inv(frame.camera.K)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ kinv.T
    depth = _smooth_depth(frame.depth, max(1, min(h, w) // 100), frame.labels[..., -1])
    pts = rays * depth[..., None]
    dy, dx = np.gradient(pts, axis=(0, 1))
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm[..., None]
        n = np.where((n[..., 2] > 0)[..., None], -n, n)  # face the camera
        lam = ((1.0 + n @ LIGHT) / 2.0) ** 2
    s = AMBIENT + (1.0 - AMBIENT) * lam
    return np.where(np.isfinite(s), s, 1.0)


def _smooth_depth(depth: np.ndarray, radius: int, regions: np.ndarray | None = None) -> np.ndarray:
    """The depth map averaged over a (2r+1)^2 box of its finite pixels, so that normals are less noisy.

    With ``regions`` (int [H, W]) a pixel averages only pixels of its own region (no halos where one
    group stands in front of another).
    """
    from scipy.ndimage import uniform_filter

    finite = np.isfinite(depth)
    size = 2 * radius + 1
    out = np.full(depth.shape, np.nan)
    parts = [finite] if regions is None else [finite & (regions == r) for r in np.unique(regions[finite])]
    for part in parts:
        acc = uniform_filter(np.where(part, depth, 0.0), size, mode="constant")
        cnt = uniform_filter(part.astype(np.float64), size, mode="constant")
        with np.errstate(invalid="ignore", divide="ignore"):
            out[part] = (acc / cnt)[part]
    return out


def boundaries(labels: np.ndarray, foreground: np.ndarray, silhouettes: bool = True) -> np.ndarray:
    """bool [H, W]: pixels whose right or lower neighbour is another group (both foreground), and with
    ``silhouettes`` the foreground pixels next to the background."""
    edge = np.zeros(labels.shape, bool)
    diff_x = labels[:, 1:] != labels[:, :-1]
    diff_y = labels[1:, :] != labels[:-1, :]
    edge[:, :-1] |= diff_x & foreground[:, :-1] & foreground[:, 1:]
    edge[:-1, :] |= diff_y & foreground[:-1, :] & foreground[1:, :]
    if silhouettes:  # 4-neighbourhood
        bg = np.pad(~foreground, 1, constant_values=True)
        edge |= foreground & (bg[:-2, 1:-1] | bg[2:, 1:-1] | bg[1:-1, :-2] | bg[1:-1, 2:])
    return edge


def creases(depth: np.ndarray, foreground: np.ndarray, step: float = 0.08) -> np.ndarray:
    """bool [H, W]: pixels where the depth jumps by more than ``step`` (relative) to the right or below."""
    out = np.zeros(depth.shape, bool)
    with np.errstate(invalid="ignore"):
        jx = np.abs(depth[:, 1:] - depth[:, :-1]) > step * np.fmin(depth[:, 1:], depth[:, :-1])
        jy = np.abs(depth[1:, :] - depth[:-1, :]) > step * np.fmin(depth[1:, :], depth[:-1, :])
    out[:, :-1] |= jx
    out[:-1, :] |= jy
    return out & foreground


def colour_frame(frame: Frame, level: int, picked_labels: np.ndarray | None = None) -> np.ndarray:
    """uint8 [H, W, 3]: the frame coloured by ``level`` (-1: RGB), shaded and outlined (no legend).

    ``picked_labels`` (int [L], a picked splat's groups): pixels are dimmed by how many levels they
    share its group, as :func:`h2g_points.export.viewer.highlight_colors` dims points.
    """
    fg = frame.foreground
    if level < 0:
        base = frame.rgb * 255.0
        lines = np.zeros(fg.shape, bool)
    else:
        lab = frame.labels[..., level]
        base = group_colors(lab).astype(np.float64)
        lines = boundaries(lab, fg)
    shade = shading(frame)
    shade = np.where(creases(frame.depth, fg) & ~lines, shade * CREASE, shade)
    shade = np.where(lines, shade * OUTLINE, shade)
    if picked_labels is not None:
        shared = (frame.labels == np.asarray(picked_labels)[None, None, :]) & (frame.labels >= 0)
        nested = np.cumprod(shared, axis=-1).sum(axis=-1)
        shade = shade * (0.12 + 0.88 * nested / frame.labels.shape[-1])
    img = np.where(fg[..., None], base * shade[..., None], np.array(BACKGROUND, np.float64))
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: one bitmap size
        return ImageFont.load_default()


def draw_legend(
    image: np.ndarray, title: str, lines: list[str], swatches: list[tuple[tuple, str]]
) -> np.ndarray:
    """``image`` with a box at the top left: a title, text lines and colour swatches with labels.

    At most ``LEGEND_SWATCHES`` swatches, fewer where the box would cover more than 60 % of the height.
    """
    from PIL import Image, ImageDraw

    h, w = image.shape[:2]
    size = max(10, min(h, w) // 40)
    font, bold = _font(size), _font(size + 2)
    pil = Image.fromarray(image).convert("RGBA")
    layer = Image.new("RGBA", pil.size, (0, 0, 0, 0))
    d = ImageDraw.Draw(layer)
    pad, gap = size // 2, size // 4
    room = int(0.6 * h / (size + gap)) - 1 - len(lines)  # the box stays within 60 % of the height
    limit = max(0, min(LEGEND_SWATCHES, room))
    rows = [(title, bold, None)] + [(t, font, None) for t in lines]
    if len(swatches) > limit:
        keep = max(limit - 1, 0)
        rows += [(t, font, c) for c, t in swatches[:keep]] + [
            (f"... {len(swatches) - keep} more", font, None)
        ]
    else:
        rows += [(t, font, c) for c, t in swatches]
    box_w = max(d.textlength(t, font=f) + (size + gap if c is not None else 0) for t, f, c in rows) + 2 * pad
    box_h = sum(f.size + gap for _, f, _ in rows) + 2 * pad - gap if rows else 0
    d.rectangle(
        [0, 0, min(w - 1, box_w), min(h - 1, box_h)], fill=(255, 255, 255, 215), outline=(90, 90, 90, 255)
    )
    y = pad
    for text, f, colour in rows:
        x = pad
        if colour is not None:
            d.rectangle(
                [x, y + 1, x + size - 2, y + size - 1],
                fill=tuple(int(c) for c in colour) + (255,),
                outline=(40, 40, 40, 255),
            )
            x += size + gap
        d.text((x, y), text, font=f, fill=(20, 20, 20, 255))
        y += f.size + gap
    return np.asarray(Image.alpha_composite(pil, layer).convert("RGB"))


def legend_for(
    labels_in_view: np.ndarray,
    level: int,
    level_names: list[str],
    all_labels: np.ndarray,
    sizes: dict[int, int] | None = None,
    note: str | None = None,
) -> tuple[str, list[str], list[tuple[tuple, str]]]:
    """(title, lines, swatches) for a picture of ``level``: the level's name, its number of groups, and a
    swatch per group in view (the most pixels first); :func:`draw_legend` shows as many as fit."""
    if level < 0:
        return "RGB colours", [note] if note else [], []
    groups = np.unique(all_labels[:, level])
    groups = groups[groups >= 0]
    ids, counts = np.unique(labels_in_view[labels_in_view >= 0], return_counts=True)
    title = f"level {level} ({level_names[level]})"
    lines = [f"{len(groups)} groups at this level, {len(ids)} in view"]
    if note:
        lines.append(note)
    order = np.argsort(-counts, kind="stable")
    colours = group_colors(ids[order]) if len(order) else np.zeros((0, 3), np.uint8)
    swatches = []
    for g, c in zip(ids[order], colours):
        size = (sizes or {}).get(int(g))
        swatches.append((tuple(int(v) for v in c), f"group {int(g)}" + (f": {size} splats" if size else "")))
    return title, lines, swatches


def draw_picture(
    scene: SplatScene,
    cam: PictureCamera,
    level: int,
    *,
    frame: Frame | None = None,
    sizes: dict[int, int] | None = None,
    legend: bool = True,
    picked_labels: np.ndarray | None = None,
) -> np.ndarray:
    """uint8 [H, W, 3]: ``scene`` seen from ``cam`` coloured by ``level`` (-1: RGB), with a legend."""
    if not -1 <= level < scene.num_levels:
        raise InputError(f"--level: expected -1 (RGB) .. {scene.num_levels - 1}, got {level}")
    frame = frame or render_frame(scene, cam)
    img = colour_frame(frame, level, picked_labels)
    if legend:
        note = f"{scene.hidden} floaters hidden" if scene.hidden else None
        shown = frame.labels[..., level] if level >= 0 else frame.labels[..., 0]
        img = draw_legend(img, *legend_for(shown, level, scene.level_names, scene.labels, sizes, note))
    return img


def write_turntable(
    scene: SplatScene,
    folder: str | os.PathLike,
    *,
    frames: int = 24,
    level: int = 0,
    size: tuple[int, int] = (640, 480),
    sizes: dict[int, int] | None = None,
) -> list[Path]:
    """``folder/frame_000.png`` .. : ``frames`` pictures on an orbit around the scene (each written atomically)."""
    from h2g_points.utils.io import atomic_write_image

    if not 1 <= frames <= 3600:
        raise InputError(f"--frames: expected 1..3600 frames, got {frames}")
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"--turntable {folder}: expected a folder, found a file")
    width, height = size
    written = []
    for i, cam in enumerate(orbit_cameras(scene, frames, width, height)):
        img = draw_picture(scene, cam, level, sizes=sizes)
        written.append(atomic_write_image(folder / f"frame_{i:03d}.png", img))
    return written
