"""``h2g-points view OUT``: look at the labelled point cloud (open3d window, screenshots, turntables).

Interactive (open3d's legacy visualiser, the ``viewer`` extra; needs a display, or ``xvfb-run``):

    Up / Page Up      one level up (coarser; above level 0 is the RGB colours)
    Down / Page Down  one level down (finer)
    C                 back to the RGB colours
    K                 pick a point: a picking window opens, Shift + left click a point, close it with Q;
                      the picked splat's nested groups are highlighted (brighter = finer shared group)
                      and printed
    G                 print the picked splat's group path from the root of the tree (ids, sizes, levels)
    X                 clear the highlight
    Q / Esc           quit (open3d's own keys, listed with H, still work)

``--screenshot FILE.png`` renders one picture and exits; ``--turntable DIR`` writes ``--frames``
pictures on an orbit around the scene. Both draw the splats as Gaussians with the project's own CPU
rasteriser (:mod:`h2g_points.export.splat_pictures`: no GPU, no display, no open3d), hide floaters
(``--show-floaters`` shows them), outline the groups and draw a legend. ``--renderer open3d`` draws
points with open3d's ``OffscreenRenderer`` instead (filament on Vulkan/EGL) and falls back to the
CPU rasteriser where open3d is missing or cannot render offscreen; one line on stderr says which
renderer drew the picture. The camera of a screenshot is the training view that sees the most
splats, fitted to the picture size.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from h2g_points.errors import InputError
from h2g_points.layout import OutDir
from h2g_points.utils.palette import group_colors

# GLFW key codes used by the legacy visualiser's key callbacks
KEY_UP, KEY_DOWN, KEY_PAGE_UP, KEY_PAGE_DOWN = 265, 264, 266, 267
KEY_RGB, KEY_PICK, KEY_CLEAR, KEY_PATH = ord("C"), ord("K"), ord("X"), ord("G")
BACKGROUND = (1.0, 1.0, 1.0)


@dataclass
class LabelledCloud:
    """``points_levels.ply`` as the viewer uses it."""

    xyz: np.ndarray  # float32 [M, 3]
    rgb: np.ndarray  # uint8 [M, 3]
    labels: np.ndarray  # int32 [M, L]
    level_names: list[str]
    sizes: dict[int, int] = field(default_factory=dict)  # node id -> size
    splat_index: np.ndarray | None = None  # int32 [M]: row in the work folder's splats.npz

    @property
    def num_levels(self) -> int:
        return int(self.labels.shape[1])


def load_cloud(out: str | os.PathLike) -> LabelledCloud:
    from h2g_points.export.manifest import check_content_id, ply_content_id, read_export_manifest
    from h2g_points.export.ply import read_points_ply

    o = OutDir(out)
    if not o.points_levels.exists():
        raise InputError(f"{o.points_levels}: missing; run 'h2g-points export WORK --out {o.root}' first")
    manifest = read_export_manifest(o)
    check_content_id(o.points_levels, ply_content_id(o.points_levels), manifest, o)
    v = read_points_ply(o.points_levels)
    levels = sorted(int(k.split("_", 1)[1]) for k in v if k.startswith("level_") and k[6:].isdigit())
    if not levels or levels != list(range(len(levels))):
        raise InputError(f"{o.points_levels}: expected properties level_0 .. level_<L-1>, found {sorted(v)}")
    names = [f"level_{k}" for k in levels]
    sizes: dict[int, int] = {}
    if o.hierarchy_json.exists():
        try:
            doc = json.loads(o.hierarchy_json.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{o.hierarchy_json}: not a hierarchy file ({type(exc).__name__})") from None
        check_content_id(o.hierarchy_json, doc.get("content_id"), manifest, o)
        names = list(doc.get("levels", names))[: len(levels)]
        sizes = {int(n["id"]): int(n["size"]) for n in doc.get("nodes", [])}
    return LabelledCloud(
        xyz=np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32),
        rgb=np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.uint8),
        labels=np.stack([v[f"level_{k}"] for k in levels], axis=1).astype(np.int32),
        level_names=names,
        sizes=sizes,
        splat_index=np.asarray(v["splat_index"], np.int64) if "splat_index" in v else None,
    )


def level_colors(cloud: LabelledCloud, level: int) -> np.ndarray:
    """uint8 [M, 3]: RGB for level -1, else a colour per group of ``level``."""
    if level < 0:
        return cloud.rgb
    return group_colors(cloud.labels[:, level])


def highlight_colors(cloud: LabelledCloud, level: int, picked: int) -> np.ndarray:
    """Colours of ``level`` dimmed by how many levels each point shares the ``picked`` point's group.

    Points outside its coarsest group are dark; each finer shared group is brighter (nested shells).
    """
    base = level_colors(cloud, level).astype(np.float64)
    shared = cloud.labels == cloud.labels[picked][None, :]
    shared &= cloud.labels >= 0
    depth = np.cumprod(shared, axis=1).sum(axis=1)  # nested: count the prefix of shared levels
    factor = 0.12 + 0.88 * depth / cloud.num_levels
    return np.clip(np.round(base * factor[:, None]), 0, 255).astype(np.uint8)


class ViewerState:
    """What the viewer shows: a level (-1 = RGB) and maybe a picked point. Pure; tested.

    ``out`` (the output folder) lets :meth:`group_path` read the tree of ``OUT/export/``.
    """

    def __init__(self, cloud: LabelledCloud, level: int = 0, out: str | os.PathLike | None = None):
        if not -1 <= level < cloud.num_levels:
            raise InputError(f"--level: expected -1 (RGB) .. {cloud.num_levels - 1}, got {level}")
        self.cloud = cloud
        self.level = level
        self.picked: int | None = None
        self.out = out
        self._export = None

    def up(self) -> None:
        self.level = max(-1, self.level - 1)

    def down(self) -> None:
        self.level = min(self.cloud.num_levels - 1, self.level + 1)

    def rgb(self) -> None:
        self.level = -1

    def pick(self, index: int | None) -> None:
        self.picked = index

    def colors(self) -> np.ndarray:
        if self.picked is None:
            return level_colors(self.cloud, self.level)
        return highlight_colors(self.cloud, self.level, self.picked)

    def title(self) -> str:
        what = "RGB" if self.level < 0 else f"level {self.level} ({self.cloud.level_names[self.level]})"
        return f"h2g-points: {what}"

    def describe_pick(self) -> str:
        if self.picked is None:
            return "no point picked"
        parts = []
        for k in range(self.cloud.num_levels):
            g = int(self.cloud.labels[self.picked, k])
            size = self.cloud.sizes.get(g)
            parts.append(f"{self.cloud.level_names[k]}: group {g}" + (f" ({size} splats)" if size else ""))
        return f"point {self.picked}: " + "; ".join(parts)

    def group_path(self) -> list[str]:
        """The picked splat's nodes from the root of the tree down to its deepest one, one per line.

        Each line holds the node id, its size and the levels at which it is the splat's group.
        Without the tree (no ``out``), the levels' groups alone.
        """
        if self.picked is None:
            return ["no point picked (K picks one)"]
        row = int(self.picked)
        labels = self.cloud.labels[row]
        index = self.cloud.splat_index
        splat = int(index[row]) if index is not None else row
        if self._export is None and self.out is not None:
            from h2g_points.export.query import load_export

            self._export = load_export(self.out)
        ex = self._export
        if ex is None:
            chain = [int(g) for g in labels if g >= 0]
            chain = list(dict.fromkeys(chain))
            size = self.cloud.sizes.get
        else:
            node = int(ex.leaf[splat])
            chain = []
            while node is not None and node >= 0:
                chain.append(node)
                node = ex.nodes[node]["parent"]
            chain.reverse()

            def size(n):
                return ex.nodes[n]["size"]

        lines = [f"point {row} (splat {splat}): its groups from the root"]
        if not chain:
            return lines + ["  unassigned at every level (its feature was not clustered)"]
        for depth, node in enumerate(chain):
            at = [k for k in range(self.cloud.num_levels) if labels[k] == node]
            where = ", ".join(f"level {k} ({self.cloud.level_names[k]})" for k in at)
            if not where:
                where = "root" if depth == 0 and ex is not None else "(between levels)"
            n = size(node)
            lines.append(f"  {where:<24} group {node}" + ("" if n is None else f": {n} splats"))
        return lines


def print_group_path(state: ViewerState, file=None) -> str:
    """The ``G`` key: print the picked splat's group path (see :meth:`ViewerState.group_path`)."""
    text = "\n".join(state.group_path())
    print(text, file=file or sys.stdout, flush=True)
    return text


# ----------------------------------------------------------------------------------------------
# pictures: open3d's offscreen renderer, or the CPU rasteriser

RENDERERS = ("splats", "open3d")
CPU_RENDERER = "CPU splat rasteriser (h2g_points.render.rasterize)"
OPEN3D_RENDERER = "open3d OffscreenRenderer (filament)"
_offscreen_failure: list[str] = []  # why open3d cannot render offscreen in this process (tried once)


def _o3d(feature: str = "h2g-points view"):
    from h2g_points.export.open3d_import import import_open3d

    return import_open3d(feature)


def _point_cloud(o3d, xyz: np.ndarray, colors: np.ndarray):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    pc.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
    return pc


def _point_size(scene, cam) -> float:
    """open3d point size (pixels) from the median on-screen diameter of the drawn splats (2 sigma)."""
    m = cam.cam_from_world
    z = scene.means @ m[2, :3] + m[2, 3]
    front = z > 1e-6
    if not front.any():
        return 3.0
    sigma = scene.splats.scales.numpy().max(axis=1)[front]
    px = 4.0 * cam.K[0, 0] * sigma / z[front]
    return float(np.clip(np.median(px), 3.0, 12.0))


def _open3d_images(cloud: LabelledCloud, scene, cam, jobs, point_size: float | None) -> list[np.ndarray]:
    """One open3d offscreen picture per ``(level, picked)`` job; raises when open3d cannot render."""
    if _offscreen_failure:
        raise RuntimeError(_offscreen_failure[0])
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("EGL_PLATFORM", "surfaceless")  # headless EGL, if filament falls back to it
    o3d = _o3d("h2g-points view --screenshot")
    rendering = o3d.visualization.rendering
    try:
        renderer = rendering.OffscreenRenderer(cam.width, cam.height)  # 'Failed to load vulkan library!'
    except (RuntimeError, OSError) as exc:
        _offscreen_failure.append(f"{type(exc).__name__}: {exc}".splitlines()[0])
        raise
    material = rendering.MaterialRecord()
    material.shader = "defaultUnlit"
    material.point_size = float(point_size or _point_size(scene, cam))
    renderer.scene.view.set_post_processing(False)  # no tone mapping: colours as written
    renderer.scene.set_background([*BACKGROUND, 1.0])
    renderer.setup_camera(cam.K, cam.cam_from_world, cam.width, cam.height)
    xyz = cloud.xyz[scene.keep]
    images = []
    for level, picked in jobs:
        state = ViewerState(cloud, level)
        state.pick(picked)
        renderer.scene.clear_geometry()
        renderer.scene.add_geometry("cloud", _point_cloud(o3d, xyz, state.colors()[scene.keep]), material)
        image = np.asarray(renderer.render_to_image())
        if image.ndim != 3 or image.shape[:2] != (cam.height, cam.width):
            raise OSError(f"open3d's offscreen renderer returned an image of shape {image.shape}")
        images.append(np.ascontiguousarray(image[..., :3]))
    del renderer
    return images


def _finish_open3d(image: np.ndarray, scene, level: int, sizes: dict, picked: bool) -> np.ndarray:
    """Outlines and the legend on an open3d picture: pixels are mapped back to groups by their colour."""
    from h2g_points.export import splat_pictures as sp

    labels = np.full(image.shape[:2], -1, np.int64)
    if level >= 0 and not picked:
        groups = np.unique(scene.labels[:, level])
        colours = group_colors(groups).astype(np.int16)
        px = image.reshape(-1, 3).astype(np.int16)
        for g, c in zip(groups, colours):  # exact palette colours (unlit, no tone mapping); edges blend
            hit = (np.abs(px - c).max(axis=1) <= 3).reshape(labels.shape)
            labels[hit] = g
        fg = labels >= 0
        lines = sp.boundaries(labels, fg, silhouettes=False)
        image = np.where(lines[..., None], np.round(image * sp.OUTLINE), image).astype(np.uint8)
    note = f"{scene.hidden} floaters hidden" if scene.hidden else None
    legend = sp.legend_for(labels, level, scene.level_names, scene.labels, sizes, note)
    return sp.draw_legend(image, *legend)


def _check_size(size: tuple[int, int]) -> tuple[int, int]:
    width, height = size
    if width < 16 or height < 16 or width > 8192 or height > 8192:
        raise InputError(f"--size: expected 16..8192 pixels per side, got {width}x{height}")
    return int(width), int(height)


def take_screenshots(
    out: str | os.PathLike,
    paths: dict[int, str | os.PathLike],
    *,
    size: tuple[int, int] = (1024, 768),
    point_size: float | None = None,
    picked: int | None = None,
    renderer: str = "splats",
    show_floaters: bool = False,
) -> str:
    """Write one picture per level (``{level: path.png}``, -1: RGB), each atomically; returns the renderer.

    ``renderer``: ``splats`` (the CPU rasteriser draws the splats as Gaussians) or ``open3d`` (open3d's
    offscreen renderer draws them as points; where open3d is missing or cannot render offscreen, the
    CPU rasteriser draws the picture instead). One line on stderr names the renderer used (and why
    open3d was not).
    """
    from h2g_points.export import splat_pictures as sp
    from h2g_points.utils.io import atomic_write_image, check_writable

    if renderer not in RENDERERS:
        raise InputError(f"--renderer: expected one of {', '.join(RENDERERS)}, got {renderer!r}")
    paths = {int(k): Path(p) for k, p in paths.items()}
    for p in paths.values():
        if p.suffix.lower() != ".png":
            raise InputError(f"--screenshot {p}: expected a .png file name")
        if p.is_dir():
            raise InputError(f"--screenshot {p}: expected a file name, found a folder")
        check_writable(p.parent, "folder for the picture")
    width, height = _check_size(size)
    cloud = load_cloud(out)
    for level in paths:
        ViewerState(cloud, level)  # validates the level
    if picked is not None and not 0 <= picked < len(cloud.xyz):
        raise InputError(f"picked point: expected 0..{len(cloud.xyz) - 1}, got {picked}")
    scene = sp.load_splat_scene(out, cloud, show_floaters=show_floaters)
    cam = sp.best_training_camera(scene, width, height) or sp.orbit_cameras(scene, 1, width, height)[0]
    images, used, why = None, CPU_RENDERER, ""
    if renderer == "open3d":
        from h2g_points.errors import ExtraImportError, MissingExtraError

        try:
            jobs = [(level, picked) for level in paths]
            raw = _open3d_images(cloud, scene, cam, jobs, point_size)
            images = [
                _finish_open3d(img, scene, level, cloud.sizes, picked is not None)
                for img, level in zip(raw, paths)
            ]
            used = OPEN3D_RENDERER
        except (MissingExtraError, ExtraImportError, RuntimeError, OSError) as exc:
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            if isinstance(exc, (MissingExtraError, ExtraImportError)):
                why = f"; open3d not used: {reason}"
            else:
                why = f"; open3d cannot render offscreen: {reason}"
    if images is None:
        frame = sp.render_frame(scene, cam)
        chosen = None if picked is None else cloud.labels[picked]
        images = [
            sp.draw_picture(scene, cam, level, frame=frame, sizes=cloud.sizes, picked_labels=chosen)
            for level in paths
        ]
    shown = f", {scene.hidden} of {scene.total} splats hidden as floaters" if scene.hidden else ""
    print(f"h2g-points view: renderer: {used}{why}{shown}", file=sys.stderr, flush=True)
    for img, p in zip(images, paths.values()):
        atomic_write_image(p, img)
    return used


def take_screenshot(
    out: str | os.PathLike,
    path: str | os.PathLike,
    *,
    level: int = 0,
    size: tuple[int, int] = (1024, 768),
    point_size: float | None = None,
    picked: int | None = None,
    renderer: str = "splats",
    show_floaters: bool = False,
) -> Path:
    """One picture of the cloud coloured by ``level`` (-1: RGB), written to ``path`` (PNG) atomically."""
    take_screenshots(
        out,
        {level: path},
        size=size,
        point_size=point_size,
        picked=picked,
        renderer=renderer,
        show_floaters=show_floaters,
    )
    return Path(path)


def turntable(
    out: str | os.PathLike,
    folder: str | os.PathLike,
    *,
    level: int = 0,
    frames: int = 24,
    size: tuple[int, int] = (640, 480),
    show_floaters: bool = False,
) -> list[Path]:
    """``folder/frame_000.png`` ..: ``frames`` pictures around the scene, drawn by the CPU rasteriser."""
    from h2g_points.export import splat_pictures as sp

    width, height = _check_size(size)
    if not 1 <= frames <= 3600:
        raise InputError(f"--frames: expected 1..3600 frames, got {frames}")
    if Path(folder).exists() and not Path(folder).is_dir():
        raise InputError(f"--turntable {folder}: expected a folder, found a file")
    from h2g_points.utils.io import check_writable

    check_writable(folder, "turntable folder")
    cloud = load_cloud(out)
    ViewerState(cloud, level)  # validates the level
    scene = sp.load_splat_scene(out, cloud, show_floaters=show_floaters)
    shown = f", {scene.hidden} of {scene.total} splats hidden as floaters" if scene.hidden else ""
    print(f"h2g-points view: renderer: {CPU_RENDERER}{shown}", file=sys.stderr, flush=True)
    return sp.write_turntable(
        scene, folder, frames=frames, level=level, size=(width, height), sizes=cloud.sizes
    )


# ----------------------------------------------------------------------------------------------
# the interactive window


def interactive(out: str | os.PathLike, level: int = 0, *, script: list[str] | None = None) -> ViewerState:
    """The legacy open3d window with the keys of the module doc.

    ``script`` (tests): actions ('up', 'down', 'rgb', 'pick:<i>', 'path', 'clear') run one per frame,
    then the window closes by itself.
    """
    o3d = _o3d()
    cloud = load_cloud(out)
    state = ViewerState(cloud, level, out=out)
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # open3d would fall back to an invisible EGL window and return at once
        raise InputError(
            "h2g-points view: no display (DISPLAY is not set); use --screenshot FILE.png, "
            "--turntable DIR or run under xvfb-run -a"
        )
    pc = _point_cloud(o3d, cloud.xyz, state.colors())
    camera = None
    while True:
        vis = o3d.visualization.VisualizerWithKeyCallback()
        if not vis.create_window(state.title(), 1280, 960):
            raise InputError(
                "h2g-points view: cannot open a window; use --screenshot FILE.png or run under xvfb-run -a"
            )
        vis.add_geometry(pc)
        vis.get_render_option().point_size = 2.0
        if camera is not None:
            vis.get_view_control().convert_from_pinhole_camera_parameters(camera, allow_arbitrary=True)
        want_pick = [False]

        def refresh(v):
            pc.colors = o3d.utility.Vector3dVector(state.colors().astype(np.float64) / 255.0)
            v.update_geometry(pc)
            print(state.title(), file=sys.stderr)
            return True

        def act(fn):
            def callback(v):
                fn()
                return refresh(v)

            return callback

        def pick(v, want_pick=want_pick):
            want_pick[0] = True
            v.close()
            return False

        def path(v):
            print_group_path(state)
            return False

        for key, fn in (
            (KEY_UP, state.up),
            (KEY_PAGE_UP, state.up),
            (KEY_DOWN, state.down),
            (KEY_PAGE_DOWN, state.down),
            (KEY_RGB, state.rgb),
            (KEY_CLEAR, lambda: state.pick(None)),
        ):
            vis.register_key_callback(key, act(fn))
        vis.register_key_callback(KEY_PICK, pick)
        vis.register_key_callback(KEY_PATH, path)
        if script is not None:
            steps = list(script)

            def animate(v, steps=steps):
                if not steps:
                    v.close()
                    return False
                step = steps.pop(0)
                if step.startswith("pick:"):
                    state.pick(int(step[5:]))
                elif step == "path":
                    return path(v)
                else:
                    {"up": state.up, "down": state.down, "rgb": state.rgb, "clear": lambda: state.pick(None)}[
                        step
                    ]()
                return refresh(v)

            vis.register_animation_callback(animate)
        vis.run()
        camera = vis.get_view_control().convert_to_pinhole_camera_parameters()
        vis.destroy_window()
        if not want_pick[0]:
            return state
        editor = o3d.visualization.VisualizerWithEditing()
        editor.create_window("h2g-points: Shift + left click a point, then Q", 1280, 960)
        editor.add_geometry(pc)
        editor.get_view_control().convert_from_pinhole_camera_parameters(camera, allow_arbitrary=True)
        editor.run()
        picked = editor.get_picked_points()
        editor.destroy_window()
        if picked:
            state.pick(int(picked[-1]))
            pc.colors = o3d.utility.Vector3dVector(state.colors().astype(np.float64) / 255.0)
            print(state.describe_pick() + "  (G: its group path from the root)")


def view(
    out: str | os.PathLike,
    level: int = 0,
    screenshot: str | os.PathLike | None = None,
    size: tuple[int, int] = (1024, 768),
    *,
    turntable_dir: str | os.PathLike | None = None,
    frames: int = 24,
    renderer: str = "splats",
    show_floaters: bool = False,
) -> None:
    """The ``view`` verb: a screenshot file, a turntable folder, or the interactive window."""
    if screenshot is not None and turntable_dir is not None:
        raise InputError("--screenshot and --turntable: expected one of them, got both")
    if turntable_dir is not None:
        paths = turntable(
            out, turntable_dir, level=level, frames=frames, size=size, show_floaters=show_floaters
        )
        print(f"wrote {len(paths)} frames to {Path(turntable_dir)}")
        return
    if screenshot is not None:
        path = take_screenshot(
            out, screenshot, level=level, size=size, renderer=renderer, show_floaters=show_floaters
        )
        print(f"wrote {path}")
        return
    _o3d()  # the window needs open3d: name the missing extra or library before anything else
    interactive(out, level)
