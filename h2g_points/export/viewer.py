"""``h2g-points view OUT``: look at the labelled point cloud with open3d (the ``viewer`` extra).

Interactive (open3d's legacy visualiser; needs a display, or ``xvfb-run``):

    Up / Page Up      one level up (coarser; above level 0 is the RGB colours)
    Down / Page Down  one level down (finer)
    C                 back to the RGB colours
    K                 pick a point: a picking window opens, Shift + left click a point, close it with Q;
                      the picked splat's nested groups are highlighted (brighter = finer shared group)
                      and printed
    X                 clear the highlight
    Q / Esc           quit (open3d's own keys, listed with H, still work)

``--screenshot FILE.png`` renders one picture offscreen (``open3d.visualization.rendering.
OffscreenRenderer``: filament on Vulkan/EGL, no window, no display needed) and exits. The camera is
the scene's first training view when the scene can be loaded, else a view along the cloud's
smallest principal axis.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from h2g_points.errors import InputError, require
from h2g_points.export.palette import group_colors
from h2g_points.layout import OutDir

# GLFW key codes used by the legacy visualiser's key callbacks
KEY_UP, KEY_DOWN, KEY_PAGE_UP, KEY_PAGE_DOWN = 265, 264, 266, 267
KEY_RGB, KEY_PICK, KEY_CLEAR = ord("C"), ord("K"), ord("X")
BACKGROUND = (1.0, 1.0, 1.0)


@dataclass
class LabelledCloud:
    """``points_levels.ply`` as the viewer uses it."""

    xyz: np.ndarray  # float32 [M, 3]
    rgb: np.ndarray  # uint8 [M, 3]
    labels: np.ndarray  # int32 [M, L]
    level_names: list[str]
    sizes: dict[int, int] = field(default_factory=dict)  # node id -> size

    @property
    def num_levels(self) -> int:
        return int(self.labels.shape[1])


def load_cloud(out: str | os.PathLike) -> LabelledCloud:
    from h2g_points.export.ply import read_points_ply

    o = OutDir(out)
    if not o.points_levels.exists():
        raise InputError(f"{o.points_levels}: missing; run 'h2g-points export WORK --out {o.root}' first")
    v = read_points_ply(o.points_levels)
    levels = sorted(int(k.split("_", 1)[1]) for k in v if k.startswith("level_") and k[6:].isdigit())
    if not levels or levels != list(range(len(levels))):
        raise InputError(f"{o.points_levels}: expected properties level_0 .. level_<L-1>, found {sorted(v)}")
    names = [f"level_{k}" for k in levels]
    sizes: dict[int, int] = {}
    if o.hierarchy_json.exists():
        doc = json.loads(o.hierarchy_json.read_text())
        names = list(doc.get("levels", names))[: len(levels)]
        sizes = {int(n["id"]): int(n["size"]) for n in doc.get("nodes", [])}
    return LabelledCloud(
        xyz=np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32),
        rgb=np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.uint8),
        labels=np.stack([v[f"level_{k}"] for k in levels], axis=1).astype(np.int32),
        level_names=names,
        sizes=sizes,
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
    """What the viewer shows: a level (-1 = RGB) and maybe a picked point. Pure; tested."""

    def __init__(self, cloud: LabelledCloud, level: int = 0):
        if not -1 <= level < cloud.num_levels:
            raise InputError(f"--level: expected -1 (RGB) .. {cloud.num_levels - 1}, got {level}")
        self.cloud = cloud
        self.level = level
        self.picked: int | None = None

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


# ----------------------------------------------------------------------------------------------
# open3d


def _o3d():
    return require("open3d", "viewer", "h2g-points view")


def _point_cloud(o3d, xyz: np.ndarray, colors: np.ndarray):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    pc.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
    return pc


def _scene_camera(out: Path, width: int, height: int):
    """(K, cam_from_world) of the scene's first training view scaled to width x height, or None."""
    try:
        from h2g_points.scene import load_scene

        scene_dir, _ = OutDir(out).read_binding()
        scene = load_scene(scene_dir, None)
        views = list(scene.train_views) or list(scene.views)
    except (ImportError, InputError, OSError):  # no scene module / scene moved: use the cloud's axes
        return None
    if not views:
        return None
    v = views[0]
    K = np.array(v.K, np.float64).copy()
    K[0] *= width / v.width
    K[1] *= height / v.height
    K[2] = (0.0, 0.0, 1.0)
    return K, np.asarray(v.cam_from_world, np.float64)


def _axis_camera(xyz: np.ndarray, width: int, height: int):
    """A pinhole camera looking at the cloud along its smallest principal axis, fitting it in view."""
    centre = np.median(xyz, axis=0).astype(np.float64)
    x = xyz.astype(np.float64) - centre
    _, _, vt = np.linalg.svd(x[:: max(1, len(x) // 20000)], full_matrices=False)
    right, down, forward = vt[0], -vt[1], vt[2]
    if np.linalg.det(np.stack([right, down, forward])) < 0:
        forward = -forward
    R = np.stack([right, down, forward])  # rows: camera axes in world
    half = np.percentile(np.abs(x @ R[:2].T), 99, axis=0).max() + 1e-9
    f = 0.5 * min(width, height) / np.tan(np.radians(25.0))
    dist = half * f / (0.45 * min(width, height)) + np.percentile(x @ forward, 99)
    eye = centre - forward * dist
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3] = R
    cam_from_world[:3, 3] = -R @ eye
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    return K, cam_from_world


def take_screenshot(
    out: str | os.PathLike,
    path: str | os.PathLike,
    *,
    level: int = 0,
    size: tuple[int, int] = (1024, 768),
    point_size: float = 3.0,
    picked: int | None = None,
) -> Path:
    """Render the cloud coloured by ``level`` (-1: RGB) offscreen and write ``path`` (PNG) atomically."""
    from h2g_points.utils.io import atomic_write_image

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise InputError(f"--screenshot {path}: expected a .png file name")
    width, height = size
    if width < 16 or height < 16 or width > 8192 or height > 8192:
        raise InputError(f"--size: expected 16..8192 pixels per side, got {width}x{height}")
    cloud = load_cloud(out)
    state = ViewerState(cloud, level)
    state.pick(picked)
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("EGL_PLATFORM", "surfaceless")  # headless EGL, if filament falls back to it
    o3d = _o3d()
    rendering = o3d.visualization.rendering
    renderer = rendering.OffscreenRenderer(width, height)
    material = rendering.MaterialRecord()
    material.shader = "defaultUnlit"
    material.point_size = float(point_size)
    renderer.scene.view.set_post_processing(False)  # no tone mapping: colours as written
    renderer.scene.set_background([*BACKGROUND, 1.0])
    renderer.scene.add_geometry("cloud", _point_cloud(o3d, cloud.xyz, state.colors()), material)
    cam = _scene_camera(Path(out), width, height) or _axis_camera(cloud.xyz, width, height)
    renderer.setup_camera(cam[0], cam[1], width, height)
    image = np.asarray(renderer.render_to_image())
    del renderer
    if image.ndim != 3 or image.shape[:2] != (height, width):
        raise OSError(f"open3d's offscreen renderer returned an image of shape {image.shape}")
    return atomic_write_image(path, np.ascontiguousarray(image[..., :3]))


def interactive(out: str | os.PathLike, level: int = 0, *, script: list[str] | None = None) -> ViewerState:
    """The legacy open3d window with the keys of the module doc.

    ``script`` (tests): actions ('up', 'down', 'rgb', 'pick:<i>', 'clear') run one per frame, then the
    window closes by itself.
    """
    o3d = _o3d()
    cloud = load_cloud(out)
    state = ViewerState(cloud, level)
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # open3d would fall back to an invisible EGL window and return at once
        raise InputError(
            "h2g-points view: no display (DISPLAY is not set); use --screenshot FILE.png or run under xvfb-run -a"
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
        if script is not None:
            steps = list(script)

            def animate(v, steps=steps):
                if not steps:
                    v.close()
                    return False
                step = steps.pop(0)
                if step.startswith("pick:"):
                    state.pick(int(step[5:]))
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
            print(state.describe_pick())


def view(
    out: str | os.PathLike,
    level: int = 0,
    screenshot: str | os.PathLike | None = None,
    size: tuple[int, int] = (1024, 768),
) -> None:
    """The ``view`` verb: a screenshot file, or the interactive window."""
    _o3d()  # name the extra before anything else
    if screenshot is not None:
        path = take_screenshot(out, screenshot, level=level, size=size)
        print(f"wrote {path}")
        return
    interactive(out, level)
