"""Synthetic scenes with a ground-truth hierarchy (``h2g-points synth``).

    summary = make_synthetic_scene("scenes/tt", preset="tabletop", seed=0, views=24, size=(320, 240))

writes a complete scene folder that the standard readers load (``pycolmap.Reconstruction`` and
``h2g_points.scene.load_scene``)::

    SCENE/images/frame_0000.png ...           rendered views (8-bit RGB)
    SCENE/sparse/0/{cameras,images,points3D,rigs,frames}.bin
                                              pycolmap 4 model: one PINHOLE camera with a trivial
                                              rig, one frame per image, sparse points sampled on the
                                              surfaces; a point's track lists exactly the views that see
                                              it unoccluded, with its projection as the keypoint
    SCENE/gt/hierarchy.json                   {"levels": ["group", "object", "part"], "nodes": [...]}
    SCENE/gt/masks/<stem>/level_<k>.png       uint16 label maps (node id at level k, 0 = none)
    SCENE/gt/point_labels.npz                 xyz [P,3] float32, labels [P,3] int32, point3D_ids [P]
    SCENE/gt/oracle_proposals/<stem>.npz      masks bool [M,H,W] (damaged ground truth), source_ids [M]
    SCENE/gt/synth.json                       the settings the scene was made with, and counts

The hierarchy has three levels: 0 ``group`` (a table with everything that stands on it; an object
standing on the floor on its own, such as a chair, is a group of one), 1 ``object`` and 2 ``part``
(a mug's body and handle, a lamp's base, pole and shade, a chair's seat, back and legs, ...). An
object of one part has a part node covering the same pixels. The background is two chains of nodes,
``floor`` and ``walls`` (the four walls and the ceiling): each is one node at every level
(group -> object -> part), flagged ``"background": true`` in hierarchy.json. The room is closed, so
every pixel has a label at every level (0 never occurs in the presets) and labels are nested across
levels.

Rendering is ray casting of trimesh meshes (:mod:`.synth_render`: Embree where embreex is installed,
else trimesh's own ray caster, with the same images), independent of the project's rasteriser; materials are procedural solid textures in hue families
(:mod:`.synth_shapes`), shaded by Lambert's law under one point light with cast shadows. The oracle
proposals are made by :mod:`.synth_oracle`. Everything is deterministic for a given seed (the
oracle damage for a given (seed, oracle_seed)); the folder is written under a temporary name and
renamed into place when complete.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path

import numpy as np

from h2g_points.errors import InputError
from h2g_points.scene.synth_oracle import OracleDamage, damage_proposals
from h2g_points.scene.synth_render import Camera, World, intrinsics, look_at, render_view
from h2g_points.scene.synth_shapes import (
    FLOOR_OBJECTS,
    SINK,
    TABLE_OBJECTS,
    Part,
    SceneObject,
    make_chair,
    make_room,
    make_table,
)

__all__ = [
    "LEVELS",
    "PRESETS",
    "OracleDamage",
    "SynthPreset",
    "SynthSummary",
    "build_layout",
    "build_scene",
    "camera_path",
    "make_synthetic_scene",
]

LEVELS = ("group", "object", "part")
SYNTH_JSON = "synth.json"
MIN_SIZE, MAX_SIZE = 32, 4096
MAX_VIEWS = 2000


@dataclass(frozen=True)
class SynthPreset:
    """What a preset scene holds and how it is photographed."""

    name: str
    description: str
    views: int
    size: tuple[int, int]  # (width, height)
    tables: int
    table_objects: tuple[int, int]  # objects on each table, (min, max)
    chairs: tuple[int, int]  # chairs at each table, (min, max)
    floor_objects: tuple[int, int]  # other objects standing on the floor (floor lamp, big plant)
    room: tuple[float, float, float]  # (size x, size y, wall height) in metres
    camera: str  # "orbit" (all around, varying height) or "arc" (forward-facing arc, two heights)
    hfov_deg: float
    points: int  # surface samples before the visibility filter (tracks of length < 2 are dropped)
    antialias: int = 2  # s x s rays per pixel for the colour


PRESETS: dict[str, SynthPreset] = {
    p.name: p
    for p in (
        SynthPreset(
            name="tabletop",
            description="one table with 3-5 objects and 1-2 chairs; an orbit all around at varying height",
            views=40,
            size=(400, 300),
            tables=1,
            table_objects=(3, 5),
            chairs=(1, 2),
            floor_objects=(0, 1),
            room=(6.0, 6.0, 2.8),
            camera="orbit",
            hfov_deg=58.0,
            points=16000,
        ),
        SynthPreset(
            name="cluttered",
            description=(
                "two tables with 4-6 objects each, chairs, a floor lamp or a plant; a forward-facing "
                "arc of about 130 degrees at two heights"
            ),
            views=48,
            size=(400, 300),
            tables=2,
            table_objects=(4, 6),
            chairs=(1, 2),
            floor_objects=(1, 2),
            room=(9.0, 8.0, 3.0),
            camera="arc",
            hfov_deg=62.0,
            points=24000,
        ),
    )
}


@dataclass
class Group:
    """A node of level 0: the objects it holds (the first is its anchor, e.g. the table)."""

    name: str
    objects: list[SceneObject]
    background: bool = False


class _Namer:
    def __init__(self):
        self.counts: dict[str, int] = {}

    def __call__(self, kind: str) -> str:
        k = self.counts.get(kind, 0)
        self.counts[kind] = k + 1
        return f"{kind}_{k}"


@dataclass
class Layout:
    groups: list[Group]
    center: np.ndarray  # [3] the point cameras look around
    light: np.ndarray  # [3] point light position
    keepout: list[tuple[float, float, float]]  # (x, y, radius) footprints on the floor
    name: _Namer  # unique object names ("mug_0", "mug_1", ...)

    def parts(self) -> list[Part]:
        return [p for g in self.groups for o in g.objects for p in o.parts]


@dataclass
class SynthSummary:
    scene_dir: Path
    preset: str
    views: int
    width: int
    height: int
    points: int
    mean_track_length: float
    nodes_per_level: list[int]
    proposals: int  # oracle proposals over all views (0 without oracle)
    seconds: float


# ----------------------------------------------------------------------------------------------
# layout


def _free(x: float, y: float, r: float, keepout, room, margin: float = 0.05) -> bool:
    hx, hy = room[0] / 2 - 0.15, room[1] / 2 - 0.15
    if abs(x) + r > hx or abs(y) + r > hy:
        return False
    return all(np.hypot(x - kx, y - ky) > r + kr + margin for kx, ky, kr in keepout)


def _place_on_table(
    rng, table: SceneObject, yaw: float, pos: np.ndarray, count: int, name
) -> list[SceneObject]:
    """Objects standing on a table top, non-overlapping footprints, in world coordinates."""
    w, d, h = table.support
    kinds = list(TABLE_OBJECTS)
    placed: list[tuple[float, float, float]] = []
    out = []
    c, s = np.cos(yaw), np.sin(yaw)
    for _ in range(count):
        kind = str(rng.choice(kinds))
        obj = TABLE_OBJECTS[kind](rng, name(kind))
        for _attempt in range(60):
            lx = rng.uniform(-w / 2 + obj.radius + 0.03, w / 2 - obj.radius - 0.03)
            ly = rng.uniform(-d / 2 + obj.radius + 0.03, d / 2 - obj.radius - 0.03)
            if all(np.hypot(lx - px, ly - py) > obj.radius + pr + 0.02 for px, py, pr in placed):
                placed.append((lx, ly, obj.radius))
                world = pos + np.array([c * lx - s * ly, s * lx + c * ly, h - SINK])
                out.append(obj.transformed(yaw + rng.uniform(-np.pi, np.pi), world))
                break
    return out


def build_layout(preset: SynthPreset, rng: np.random.Generator) -> Layout:
    """The objects of one scene, in world coordinates (z up, floor at z = 0), grouped for level 0."""
    name = _Namer()
    floor, walls = make_room(rng, *preset.room)
    groups = [
        Group("floor", [SceneObject("floor", "floor", [floor], 0.0, 0.0)], background=True),
        Group("walls", [SceneObject("walls", "walls", [walls], 0.0, preset.room[2])], background=True),
    ]
    keepout: list[tuple[float, float, float]] = []
    if preset.tables == 1:
        centers = [np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), 0.0])]
    else:
        xs = np.linspace(-1.0, 1.0, preset.tables) * (0.55 * preset.tables)
        centers = [np.array([x + rng.uniform(-0.15, 0.15), rng.uniform(-0.45, 0.45), 0.0]) for x in xs]
    chair_groups = []
    for pos in centers:
        table = make_table(rng, name("table"))
        yaw = rng.uniform(-0.5, 0.5)
        n_obj = int(rng.integers(preset.table_objects[0], preset.table_objects[1] + 1))
        on_top = _place_on_table(rng, table, yaw, pos, n_obj, name)
        tw = table.transformed(yaw, pos)
        groups.append(Group(f"{tw.name} group", [tw, *on_top]))
        keepout.append((pos[0], pos[1], table.radius))
        # chairs tucked at some sides of the table, facing it
        w, d, _ = table.support
        sides = [(1, 0, w / 2), (-1, 0, w / 2), (0, 1, d / 2), (0, -1, d / 2)]
        n_ch = int(rng.integers(preset.chairs[0], preset.chairs[1] + 1))
        for si in rng.permutation(4)[:n_ch]:
            sx, sy, half = sides[si]
            chair = make_chair(rng, name("chair"))
            dist = half + rng.uniform(0.0, 0.2)
            lateral = rng.uniform(-0.1, 0.1)
            lx, ly = sx * dist - sy * lateral, sy * dist + sx * lateral
            c, s = np.cos(yaw), np.sin(yaw)
            nx, ny = c * sx - s * sy, s * sx + c * sy
            cpos = pos + np.array([c * lx - s * ly, s * lx + c * ly, -SINK])
            cyaw = np.arctan2(ny, nx) - np.pi / 2 + rng.uniform(-0.25, 0.25)
            chair_groups.append(Group(f"{chair.name} group", [chair.transformed(cyaw, cpos)]))
            keepout.append((cpos[0], cpos[1], chair.radius))
    groups.extend(chair_groups)
    center = np.mean(centers, axis=0) + np.array([0.0, 0.0, 0.78])
    lx, ly = rng.uniform(-1.0, 1.0, 2)
    light = np.array([center[0] + lx, center[1] + ly, preset.room[2] - 0.3])
    return Layout(groups, center, light, keepout, name)


def _place_floor_objects(layout: Layout, preset: SynthPreset, cams: list[Camera], rng) -> None:
    """Free-standing objects on the floor, clear of the tables, chairs and the camera path."""
    name = layout.name
    cam_xy = np.array([c.center[:2] for c in cams])
    n = int(rng.integers(preset.floor_objects[0], preset.floor_objects[1] + 1))
    for _ in range(n):
        kind = str(rng.choice(list(FLOOR_OBJECTS)))
        obj = FLOOR_OBJECTS[kind](rng, name("plant" if kind == "big_plant" else kind))
        reach = 0.5 * min(preset.room[:2])
        for _attempt in range(200):
            x, y = layout.center[:2] + rng.uniform(-reach, reach, 2)
            if not _free(x, y, obj.radius, layout.keepout, preset.room, margin=0.15):
                continue
            if np.hypot(*(cam_xy - [x, y]).T).min() < obj.radius + 0.45:
                continue
            layout.groups.append(
                Group(f"{obj.name} group", [obj.transformed(rng.uniform(-np.pi, np.pi), [x, y, -SINK])])
            )
            layout.keepout.append((x, y, obj.radius))
            break


def camera_path(preset: SynthPreset, layout: Layout, views: int, size: tuple[int, int], rng) -> list[Camera]:
    """Cameras of a preset: ``orbit`` circles the scene at varying height and radius; ``arc`` is a
    forward-facing arc of about 130 degrees at two interleaved heights, its look-at point sweeping."""
    W, H = size
    K = intrinsics(W, H, preset.hfov_deg)
    c = layout.center
    hx, hy = preset.room[0] / 2 - 0.3, preset.room[1] / 2 - 0.3
    cams = []
    if preset.camera == "orbit":
        r0 = 1.7
        th0, ph1, ph2 = rng.uniform(0, 2 * np.pi, 3)
        for i in range(views):
            th = th0 + 2 * np.pi * i / views + rng.uniform(-0.02, 0.02)
            r = r0 * (1.0 + 0.08 * np.sin(3 * th + ph1))
            z = 1.4 + 0.35 * np.sin(2 * th + ph2) + rng.normal(0, 0.03)
            pos = np.array([c[0] + r * np.cos(th), c[1] + r * np.sin(th), z])
            target = c + rng.normal(0, 0.04, 3)
            cams.append(Camera(K, look_at(pos, target), W, H))
    elif preset.camera == "arc":
        yaw0 = rng.uniform(-0.25, 0.25)
        half = np.radians(65.0)
        for i in range(views):
            a = -half + 2 * half * (i / max(views - 1, 1)) + rng.uniform(-0.01, 0.01)
            r = 2.7 + 0.2 * np.cos(3 * a)
            z = (1.25 if i % 2 == 0 else 1.8) + rng.normal(0, 0.04)
            d = np.array([np.sin(a + yaw0), -np.cos(a + yaw0)])
            pos = np.array([np.clip(c[0] + r * d[0], -hx, hx), np.clip(c[1] + r * d[1], -hy, hy), z])
            side = np.array([-d[1], d[0], 0.0])
            target = c + 0.45 * np.sin(a) * side + rng.normal(0, 0.04, 3)
            cams.append(Camera(K, look_at(pos, target), W, H))
    else:  # pragma: no cover - presets are defined above
        raise ValueError(f"unknown camera path {preset.camera!r}")
    return cams


# ----------------------------------------------------------------------------------------------
# hierarchy


def hierarchy_of(layout: Layout) -> tuple[list[dict], np.ndarray]:
    """Nodes of hierarchy.json and, per part (in ``layout.parts()`` order), its node id per level [n, 3]."""
    nodes: list[dict] = []
    part_nodes = []

    def add(name: str, level: int, parent: int | None, background: bool) -> int:
        nodes.append(
            {"id": len(nodes) + 1, "name": name, "level": level, "parent": parent, "background": background}
        )
        return len(nodes)

    for g in layout.groups:
        g_id = add(g.name, 0, None, g.background)
        for o in g.objects:
            o_id = add(o.name, 1, g_id, g.background)
            for p in o.parts:
                part_nodes.append((g_id, o_id, add(f"{o.name}.{p.name}", 2, o_id, g.background)))
    if len(nodes) > np.iinfo(np.uint16).max:  # pragma: no cover - far beyond the presets
        raise InputError(f"synthetic scene: {len(nodes)} nodes do not fit uint16 label maps")
    return nodes, np.array(part_nodes, np.int32)


# ----------------------------------------------------------------------------------------------
# sparse points and the COLMAP model


def sample_surface_points(parts: list[Part], count: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """About ``count`` points on the parts' surfaces: xyz [P,3], normals [P,3], part index [P].

    Parts get samples in proportion to the square root of their area (at least 24 each), so that
    small parts are covered and the floor and walls do not take almost all of them.
    """
    import trimesh

    areas = np.array([p.mesh.area for p in parts])
    w = np.sqrt(areas)
    n_per = np.maximum(24, np.round(count * w / w.sum())).astype(int)
    xyz, nrm, idx = [], [], []
    for k, (part, n) in enumerate(zip(parts, n_per)):
        pts, faces = trimesh.sample.sample_surface(part.mesh, int(n), seed=rng)
        xyz.append(pts)
        nrm.append(part.mesh.face_normals[faces])
        idx.append(np.full(len(pts), k, np.int32))
    return np.concatenate(xyz), np.concatenate(nrm), np.concatenate(idx)


def _reconstruction(cams: list[Camera], names: list[str], xyz, vis, uv):
    """pycolmap model: one PINHOLE camera (trivial rig), one frame per image, tracks from ``vis``."""
    import pycolmap

    W, H, K = cams[0].width, cams[0].height, cams[0].K
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(
        model="PINHOLE", width=W, height=H, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=1
    )
    rec.add_camera_with_trivial_rig(cam)
    point2d_idx = np.full(vis.shape, -1, np.int64)  # [V,P]
    for v, (c, nm) in enumerate(zip(cams, names)):
        pts = np.flatnonzero(vis[v])
        point2d_idx[v, pts] = np.arange(len(pts))
        image = pycolmap.Image(name=nm, keypoints=uv[v, pts].astype(np.float64), camera_id=1, image_id=v + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(c.cam_from_world[:3, :4]))
    ids = np.zeros(xyz.shape[0], np.int64)
    for p in range(xyz.shape[0]):
        views = np.flatnonzero(vis[:, p])
        track = pycolmap.Track()
        track.add_elements([pycolmap.TrackElement(int(v) + 1, int(point2d_idx[v, p])) for v in views])
        ids[p] = rec.add_point3D(xyz[p], track, np.zeros(3, np.uint8))
    rec.update_point_3d_errors()
    return rec, ids


# ----------------------------------------------------------------------------------------------
# the whole scene


def _stream(seed: int, k: int, *more: int) -> np.random.Generator:
    """Independent generator ``k`` of a scene (1 layout, 2 cameras, 3 floor objects, 4 noise, 5 points)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), k, *more]))


def build_scene(
    preset: str | SynthPreset, seed: int = 0, views: int | None = None, size: tuple[int, int] | None = None
) -> tuple[SynthPreset, Layout, list[Camera]]:
    """The geometry of a scene without rendering anything: (preset with views/size resolved, layout,
    cameras). :func:`make_synthetic_scene` renders exactly this for the same arguments."""
    p = PRESETS[preset] if isinstance(preset, str) else preset
    p = replace(
        p, views=p.views if views is None else int(views), size=p.size if size is None else tuple(size)
    )
    layout = build_layout(p, _stream(seed, 1))
    cams = camera_path(p, layout, p.views, p.size, _stream(seed, 2))
    _place_floor_objects(layout, p, cams, _stream(seed, 3))
    return p, layout, cams


def _check_args(scene_dir, preset, seed, views, size, oracle_seed, overwrite) -> tuple[Path, SynthPreset]:
    if preset not in PRESETS:
        raise InputError(f"--preset: expected one of {', '.join(PRESETS)}, got {preset!r}")
    p = PRESETS[preset]
    for arg, v in (("--seed", seed), ("oracle seed (config key 'seed')", oracle_seed)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise InputError(f"{arg}: expected a non-negative integer, got {v!r}")
    if views is not None:
        if isinstance(views, bool) or not isinstance(views, (int, np.integer)) or not 2 <= views <= MAX_VIEWS:
            raise InputError(f"--views: expected an integer in [2, {MAX_VIEWS}], got {views!r}")
    if size is not None:
        ok = (
            isinstance(size, (tuple, list))
            and len(size) == 2
            and all(isinstance(s, (int, np.integer)) and MIN_SIZE <= s <= MAX_SIZE for s in size)
        )
        if not ok:
            raise InputError(
                f"--size: expected WIDTHxHEIGHT with both sides in [{MIN_SIZE}, {MAX_SIZE}] pixels, got "
                + ("x".join(str(v) for v in size) if isinstance(size, (tuple, list)) else repr(size))
            )
    scene_dir = Path(scene_dir)
    if scene_dir.exists():
        if not scene_dir.is_dir():
            raise InputError(
                f"SCENE_DIR {scene_dir}: expected a folder to write the scene into, found a file"
            )
        if any(scene_dir.iterdir()):
            if not overwrite:
                raise InputError(
                    f"SCENE_DIR {scene_dir}: expected an empty or new folder, found files (use --overwrite to "
                    "replace a synthetic scene)"
                )
            if not (scene_dir / "gt" / SYNTH_JSON).exists():
                raise InputError(
                    f"SCENE_DIR {scene_dir}: --overwrite replaces only synthetic scenes (with gt/{SYNTH_JSON}), "
                    "found other files; choose another folder"
                )
    return scene_dir, p


def make_synthetic_scene(
    scene_dir: str | os.PathLike,
    preset: str = "tabletop",
    seed: int = 0,
    views: int | None = None,
    size: tuple[int, int] | None = None,
    oracle: bool = True,
    oracle_seed: int = 0,
    *,
    damage: OracleDamage | None = None,
    antialias: int | None = None,
    points: int | None = None,
    overwrite: bool = False,
) -> SynthSummary:
    """Write a synthetic scene with ground truth to ``scene_dir`` (see the module docstring).

    ``views``, ``size`` (width, height), ``antialias`` and ``points`` default to the preset's;
    ``damage`` (default :class:`OracleDamage`) sets the oracle proposals' damage, made with a generator
    seeded by (``oracle_seed``, ``seed``, view index). ``overwrite`` replaces an earlier synthetic
    scene (a folder with ``gt/synth.json``), never other files.
    """
    from h2g_points import __version__
    from h2g_points.utils.io import atomic_savez, atomic_write_image, atomic_write_json
    from h2g_points.utils.progress import progress

    t0 = time.perf_counter()
    scene_dir, p = _check_args(scene_dir, preset, seed, views, size, oracle_seed, overwrite)
    from h2g_points.utils.io import check_writable

    check_writable(scene_dir.parent, "folder for the scene")  # the scene is made beside it, then moved
    damage = OracleDamage() if damage is None else damage
    damage.validate()
    if antialias is not None and not 1 <= antialias <= 8:
        raise InputError(f"antialias: expected an integer in [1, 8], got {antialias!r}")
    if points is not None and not 100 <= points <= 10_000_000:
        raise InputError(f"points: expected an integer in [100, 10000000], got {points!r}")
    p = replace(
        p,
        antialias=p.antialias if antialias is None else int(antialias),
        points=p.points if points is None else int(points),
    )
    p, layout, cams = build_scene(p, seed, views, size)
    views, (W, H) = p.views, p.size
    stream = partial(_stream, seed)
    parts = layout.parts()
    nodes, part_nodes = hierarchy_of(layout)
    world = World(parts)
    names = [f"frame_{i:04d}.png" for i in range(views)]

    scene_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = scene_dir.parent / f".{scene_dir.name}.synth-{os.getpid()}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    n_proposals = 0
    try:
        for v in progress(range(views), desc=f"synth {p.name}: render", unit="view"):
            img, part = render_view(world, cams[v], layout.light, 2.4, 0.22, p.antialias, stream(4, v))
            stem = Path(names[v]).stem
            atomic_write_image(tmp / "images" / names[v], img)
            labels = [
                np.where(part >= 0, part_nodes[np.maximum(part, 0), k], 0).astype(np.uint16) for k in range(3)
            ]
            for k, lab in enumerate(labels):
                atomic_write_image(tmp / "gt" / "masks" / stem / f"level_{k}.png", lab)
            if oracle:
                rng = np.random.default_rng(np.random.SeedSequence([int(oracle_seed), int(seed), v, 99]))
                masks, src = damage_proposals(labels, damage, rng)
                atomic_savez(tmp / "gt" / "oracle_proposals" / f"{stem}.npz", masks=masks, source_ids=src)
                n_proposals += len(masks)

        xyz, normals, pidx = sample_surface_points(parts, p.points, stream(5))
        vis = np.zeros((views, len(xyz)), bool)
        uv = np.zeros((views, len(xyz), 2))
        for v in progress(range(views), desc=f"synth {p.name}: tracks", unit="view"):
            vis[v], uv[v] = world.visible_points(cams[v], xyz, normals)
        keep = vis.sum(axis=0) >= 2
        xyz, pidx, vis, uv = xyz[keep], pidx[keep], vis[:, keep], uv[:, keep]
        rec, ids = _reconstruction(cams, names, xyz, vis, uv)
        rec.extract_colors_for_all_images(str(tmp / "images"))
        (tmp / "sparse" / "0").mkdir(parents=True, exist_ok=True)
        rec.write(str(tmp / "sparse" / "0"))
        atomic_savez(
            tmp / "gt" / "point_labels.npz",
            xyz=xyz.astype(np.float32),
            labels=part_nodes[pidx].astype(np.int32),
            point3D_ids=ids,
        )
        atomic_write_json(tmp / "gt" / "hierarchy.json", {"levels": list(LEVELS), "nodes": nodes})
        summary = SynthSummary(
            scene_dir=scene_dir,
            preset=p.name,
            views=views,
            width=W,
            height=H,
            points=int(len(xyz)),
            mean_track_length=float(vis.sum() / max(len(xyz), 1)),
            nodes_per_level=[sum(n["level"] == k for n in nodes) for k in range(3)],
            proposals=n_proposals,
            seconds=0.0,
        )
        summary.seconds = time.perf_counter() - t0
        atomic_write_json(
            tmp / "gt" / SYNTH_JSON,
            {
                "version": __version__,
                "preset": p.name,
                "seed": int(seed),
                "views": views,
                "width": W,
                "height": H,
                "hfov_deg": p.hfov_deg,
                "camera_path": p.camera,
                "antialias": p.antialias,
                "points_sampled": p.points,
                "points": summary.points,
                "mean_track_length": summary.mean_track_length,
                "nodes_per_level": summary.nodes_per_level,
                "oracle": bool(oracle),
                "oracle_seed": int(oracle_seed),
                "damage": damage.todict() if oracle else None,
                "light": layout.light,
                "seconds": round(summary.seconds, 2),
            },
        )
        _move_into_place(tmp, scene_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return summary


def _move_into_place(tmp: Path, scene_dir: Path) -> None:
    old = None
    if scene_dir.exists():
        old = scene_dir.parent / f".{scene_dir.name}.old-{os.getpid()}.tmp"
        os.replace(scene_dir, old)
    os.replace(tmp, scene_dir)
    if old is not None:
        shutil.rmtree(old)


def read_hierarchy(scene_dir: str | os.PathLike) -> dict:
    """``gt/hierarchy.json`` of a synthetic scene (a small helper for tests and tools)."""
    path = Path(scene_dir) / "gt" / "hierarchy.json"
    if not path.exists():
        raise InputError(f"{path}: expected a synthetic scene's hierarchy.json, found no such file")
    return json.loads(path.read_text())
