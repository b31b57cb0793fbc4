"""Supervision that sees geometry (issue 13): per-view depth and normals, the 3D segmentation of the
splats, geometric proposals, descriptors and the cues' bookkeeping in supervise_scene."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from h2g_points.config import load_config
from h2g_points.errors import InputError
from h2g_points.splats import Splats
from h2g_points.supervision.geometry import (
    ViewGeometry,
    depth_jumps,
    normal_creases,
    render_view_geometry,
    visible_segments,
    working_size,
)
from h2g_points.supervision.leaves import ProposalSet
from h2g_points.supervision.proposals3d import (
    Segmentation3D,
    linked_components,
    ransac_plane,
    segment_splats,
    split_by_segments,
    straddling,
    support_tree,
    top_level_map,
)


class Cam:
    """A pinhole view as the scene's View offers it (what the geometry code reads)."""

    def __init__(self, eye, target, width=96, height=72, f=80.0, up=(0.0, 0.0, 1.0)):
        eye, target = np.asarray(eye, float), np.asarray(target, float)
        z = target - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, np.asarray(up, float))
        if np.linalg.norm(x) < 1e-9:
            x = np.array([1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)  # image down
        R = np.stack([x, y, z])
        self.cam_from_world = np.eye(4)
        self.cam_from_world[:3, :3] = R
        self.cam_from_world[:3, 3] = -R @ eye
        self.world_from_cam = np.linalg.inv(self.cam_from_world)
        self.center = eye
        self.width, self.height = width, height
        self.K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])


def splats_from_points(xyz: np.ndarray, scale: float, normals: np.ndarray | None = None) -> Splats:
    """Opaque flat splats at ``xyz`` (flat along ``normals`` when given, else round)."""
    n = xyz.shape[0]
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1.0
    scales = torch.full((n, 3), float(scale))
    if normals is not None:  # rotate the z axis onto the normal, z the thin axis
        nz = torch.as_tensor(normals, dtype=torch.float32)
        axis = torch.cross(torch.tensor([0.0, 0.0, 1.0]).expand_as(nz), nz, dim=1)
        s = axis.norm(dim=1, keepdim=True)
        c = nz[:, 2:3]
        half = torch.atan2(s, c) / 2
        axis = torch.where(s > 1e-8, axis / s.clamp_min(1e-8), torch.tensor([1.0, 0.0, 0.0]))
        quats = torch.cat([torch.cos(half), axis * torch.sin(half)], dim=1)
        scales[:, 2] = scale * 0.1
    return Splats(
        means=torch.as_tensor(xyz, dtype=torch.float32),
        quats=quats,
        scales=scales,
        opacities=torch.full((n,), 0.95),
        colors=torch.full((n, 3), 0.5),
    )


def grid(x0, x1, y0, y1, step, z=None, axis="z"):
    a, b = np.meshgrid(np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step))
    a, b = a.ravel(), b.ravel()
    c = np.full_like(a, 0.0 if z is None else z)
    if axis == "z":
        return np.stack([a, b, c], 1)
    if axis == "y":
        return np.stack([a, c, b], 1)
    return np.stack([c, a, b], 1)


def box(cx, cy, z0, sx, sy, sz, step):
    """Points on the five visible faces of an axis-aligned box standing at height z0."""
    faces = [
        grid(cx - sx, cx + sx, cy - sy, cy + sy, step, z0 + sz),
        grid(cx - sx, cx + sx, z0, z0 + sz, step, cy - sy, "y"),
        grid(cx - sx, cx + sx, z0, z0 + sz, step, cy + sy, "y"),
        grid(cy - sy, cy + sy, z0, z0 + sz, step, cx - sx, "x"),
        grid(cy - sy, cy + sy, z0, z0 + sz, step, cx + sx, "x"),
    ]
    return np.concatenate(faces)


def room_scene(rng):
    """A floor with a table (top + four legs) holding a box, and a free box on the floor.

    Returns the points and their labels: 0 floor, 1 table top, 2 legs, 3 box on the table, 4 free box.
    """
    floor = grid(-2.0, 2.0, -2.0, 2.0, 0.05)
    top = grid(-0.5, 0.5, -0.3, 0.3, 0.025, 0.7)
    legs = np.concatenate(
        [box(x, y, 0.0, 0.02, 0.02, 0.68, 0.02) for x in (-0.45, 0.45) for y in (-0.25, 0.25)]
    )
    on_table = box(0.1, 0.0, 0.7, 0.1, 0.1, 0.2, 0.02)
    free = box(1.2, 0.9, 0.0, 0.15, 0.15, 0.4, 0.025)
    parts = [floor, top, legs, on_table, free]
    xyz = np.concatenate(parts)
    xyz = xyz + rng.normal(scale=0.002, size=xyz.shape)
    labels = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
    return xyz, labels


def orbit(n=8, radius=3.0, z=1.8, **kw):
    return [
        Cam((radius * np.cos(a), radius * np.sin(a), z), (0.0, 0.0, 0.5), **kw)
        for a in np.linspace(0, 2 * np.pi, n, endpoint=False)
    ]


def geometry_cfg(*sets):
    return load_config(overrides=list(sets)).supervision


# ----------------------------------------------------------------------------------------------
# per-view geometry


@pytest.mark.parametrize("mode", ["depth", "splats"])
def test_a_plane_renders_its_depth_and_its_normal(mode, one_thread):
    xyz = grid(-2, 2, -2, 2, 0.04, 0.0)
    sp = splats_from_points(xyz, 0.03, normals=np.tile([0.0, 0.0, 1.0], (len(xyz), 1)))
    cam = Cam((0.3, 0.2, 2.0), (0.3, 0.2, 0.0), up=(0.0, 1.0, 0.0))  # looking straight down
    g = render_view_geometry(sp, cam, 72, 96, normals=mode)
    assert g.valid.mean() > 0.95
    inner = g.valid.copy()
    inner[:4], inner[-4:], inner[:, :4], inner[:, -4:] = False, False, False, False
    assert np.allclose(g.depth[inner], 2.0, atol=0.02)
    assert np.allclose(g.points[inner][:, 2], 0.0, atol=0.02)
    cos = g.normals[inner] @ np.array([0.0, 0.0, 1.0])  # facing the camera above
    assert np.median(cos) > 0.98 and (cos > 0.9).mean() > 0.95


def test_depth_jumps_are_relative_and_creases_find_edges():
    h, w = 20, 30
    depth = np.full((h, w), 2.0, np.float32)
    depth[:, 15:] = 3.0  # a 40 % jump in depth
    normals = np.zeros((h, w, 3), np.float32)
    normals[..., 2] = 1.0
    normals[10:, :, :] = (1.0, 0.0, 0.0)  # a right-angle crease between rows 9 and 10
    g = ViewGeometry(
        depth, np.ones((h, w), bool), normals, np.zeros((h, w, 3), np.float32), np.zeros((0, h, w))
    )
    j = depth_jumps(g)
    assert j[:, 14:16].min() > 0.3 and j[:, :12].max() < 1e-6 and j[:, 18:].max() < 1e-6
    far = ViewGeometry(depth * 10, g.valid, normals, g.points, g.segments)  # relative: the same at 10x
    assert np.allclose(depth_jumps(far), j, atol=1e-5)
    c = normal_creases(g)
    assert c[9:11].min() > 0.99 and c[:8].max() < 1e-6 and c[12:].max() < 1e-6


def test_visible_segments_take_the_majority_of_the_weight():
    labels = np.array([[0, 0, 1, -1]])  # one partition over 4 splats
    ids = np.array([[[0, 2, -1], [2, 3, 1], [3, -1, -1]]])  # 1 x 3 pixels, K = 3
    weights = np.array([[[0.5, 0.4, 0.0], [0.3, 0.3, 0.35], [0.9, 0.0, 0.0]]])
    seg = visible_segments(labels, ids, weights, np.ones((1, 3), bool))
    # pixel 0: segment 0 holds 0.5 of 0.9; pixel 1: no segment holds half; pixel 2: splat 3 has none
    assert seg.tolist() == [[[0, -1, -1]]]


def test_working_size_follows_the_builtin_proposals():
    cfg = geometry_cfg("supervision.builtin_work_side=400")
    assert working_size(600, 800, cfg) == (300, 400)
    assert working_size(120, 160, cfg) == (120, 160)
    assert working_size(600, 800, geometry_cfg("supervision.max_side=200")) == (150, 200)


# ----------------------------------------------------------------------------------------------
# the 3D segmentation


def test_ransac_finds_a_sparse_plane_beside_a_dense_object():
    rng = np.random.default_rng(0)
    wall = grid(0, 4, 0, 2.5, 0.15, 0.0, "y") + rng.normal(scale=0.03, size=(1, 3))
    blob = rng.normal(scale=0.2, size=(3000, 3)) + (2.0, 1.0, 1.0)
    xyz = np.concatenate([wall, blob])
    from h2g_points.supervision.proposals3d import local_frames

    centres, normals, d4 = local_frames(xyz)
    normal, off, inl = ransac_plane(xyz, 1.0 * d4, normals, centres, rng)
    assert abs(normal[1]) > 0.99 and abs(off) < 0.05
    assert inl[: len(wall)].mean() > 0.9 and inl[len(wall) :].mean() < 0.05


def test_linked_components_judge_a_link_by_the_denser_side_and_nest():
    line_a = np.stack([np.arange(0, 1, 0.01), np.zeros(100), np.zeros(100)], 1)  # dense, spacing 0.01
    line_b = line_a + (1.05, 0, 0)  # a gap of 0.06 to the first line
    sparse = np.stack([np.arange(0, 2, 0.1), np.full(20, 0.5), np.zeros(20)], 1)
    xyz = np.concatenate([line_a, line_b, sparse])
    local = np.concatenate([np.full(200, 0.01), np.full(20, 0.1)])
    small, big = linked_components(xyz, local, [2.0, 8.0])
    assert len(np.unique(small[:100])) == 1 and small[0] != small[100]  # the gap needs 6 spacings
    assert big[0] == big[100]
    assert len(np.unique(small[200:])) == 1 and small[200] != small[0]  # sparse: 0.1 apart, links
    for a in np.unique(small):  # nested: a small component lies inside one big component
        assert len(np.unique(big[small == a])) == 1


def test_segmentation_keeps_the_table_with_what_stands_on_it_apart_from_a_free_object():
    rng = np.random.default_rng(1)
    xyz, truth = room_scene(rng)
    sp = splats_from_points(xyz, 0.02)
    seg = segment_splats(sp, orbit(), geometry_cfg())
    names = seg.names
    room = seg.labels[names.index("room")]
    top = seg.labels[names.index("top")]
    assert (room[truth == 0] >= 0).mean() > 0.95 and (room[truth > 0] >= 0).mean() < 0.05
    table_group = [np.bincount(top[truth == k][top[truth == k] >= 0]).argmax() for k in (1, 2, 3)]
    assert len(set(table_group)) == 1, table_group  # top, legs and the box on it: one group
    free = top[truth == 4]
    assert (free >= 0).mean() > 0.9 and np.bincount(free[free >= 0]).argmax() != table_group[0]
    sup = seg.labels[names.index("support")]
    assert (sup[truth == 1] >= 0).mean() > 0.9 and (sup[truth == 3] >= 0).mean() < 0.1
    hanging = seg.labels[names.index("hanging")]
    assert (hanging[truth == 2] >= 0).mean() > 0.8 and (hanging[truth == 3] >= 0).mean() < 0.05
    for name in names:  # every other partition nests inside the top level
        if name.startswith("object_f"):
            lab = seg.labels[names.index(name)]
            for s in np.unique(lab[lab >= 0]):
                assert len(np.unique(top[lab == s])) == 1
    assert seg.info["cpu_seconds"] < 30


@pytest.mark.parametrize("rule", ["floor", "footprint", "none"])
def test_a_table_over_a_tucked_chair_stays_a_root(rule):
    """The support tree of a table (top at 0.7 on legs to the floor) over a chair tucked under it
    (seat at 0.44 on legs): a piece hanging below the table top (an apron, right above the seat)
    links to the chair's back, which stands on the seat, so the table's object stands on the seat.
    The table reaches the floor, so with ``floor`` it stays a root; its top lies mostly outside the
    seat's footprint, so with ``child_within`` too."""
    rng = np.random.default_rng(0)
    jitter = lambda p: p + rng.normal(scale=0.002, size=p.shape)  # noqa: E731
    top = jitter(grid(-0.5, 0.5, -0.3, 0.3, 0.025, 0.7))
    seat = jitter(grid(0.2, 0.6, -0.2, 0.2, 0.025, 0.44))
    floor = jitter(grid(-1.0, 1.0, -1.0, 1.0, 0.05))
    table_legs = jitter(
        np.concatenate([box(x, y, 0.0, 0.02, 0.02, 0.68, 0.02) for x in (-0.45, 0.45) for y in (-0.25, 0.25)])
    )
    chair_legs = jitter(
        np.concatenate([box(x, y, 0.0, 0.02, 0.02, 0.42, 0.02) for x in (0.23, 0.57) for y in (-0.17, 0.17)])
    )
    apron = jitter(box(0.4, 0.0, 0.6, 0.1, 0.1, 0.08, 0.02))  # hangs below the top, above the seat
    back = jitter(box(0.4, 0.0, 0.45, 0.1, 0.1, 0.1, 0.02))  # stands on the seat, touches the apron
    parts = [floor, top, seat, table_legs, chair_legs, apron, back]
    xyz = np.concatenate(parts)
    which = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
    fine = np.full(len(xyz), -1, np.int64)
    for c, k in enumerate((3, 4, 5, 6)):  # clusters: table legs, chair legs, apron, back
        fine[which == k] = c
    adjacency = [set(), set(), {3}, {2}]  # the apron and the back link
    up = np.array([0.0, 0.0, 1.0])
    inner = [
        {"members": np.flatnonzero(which == 1), "normal": up},
        {"members": np.flatnonzero(which == 2), "normal": up},
    ]
    local = np.full(len(xyz), 0.025)
    tree = support_tree(
        xyz,
        inner,
        fine,
        adjacency,
        up,
        local,
        3.0,
        floor=np.flatnonzero(which == 0) if rule == "floor" else None,
        child_within=0.5 if rule == "footprint" else 0.0,
    )
    objects = tree["objects"]
    assert (objects[which == 5] == 0).all() and (objects[which == 3] == 0).all()  # apron, legs: the table's
    assert (objects[which == 4] == 1).all()  # the chair's legs hang below its seat
    if rule != "none":
        assert sorted(tree["roots"]) == [0, 1]  # two groups: the table, the chair
        assert not np.isin(tree["group_members"][1], np.flatnonzero(which == 1)).any()
    else:  # the rule before: the table is the seat's child, one group holds both
        assert tree["roots"] == [1] and np.isin(np.flatnonzero(which == 1), tree["group_members"][1]).all()


@pytest.mark.parametrize("through", [True, False])
def test_a_chairs_back_through_its_seat_is_part_of_the_chair(through):
    """A chair whose back posts run on into its rear legs (one cluster, through the seat's rear
    edge) and whose front legs hang below the seat: with ``through`` the back and rear legs belong
    to the seat's object like the front legs; without, that cluster stands on nothing and hangs
    below nothing, so it is no part of the chair's group."""
    rng = np.random.default_rng(0)
    jitter = lambda p: p + rng.normal(scale=0.002, size=p.shape)  # noqa: E731
    seat = jitter(grid(-0.2, 0.2, -0.2, 0.2, 0.025, 0.45))
    front = jitter(np.concatenate([box(0.17, y, 0.0, 0.02, 0.02, 0.43, 0.02) for y in (-0.17, 0.17)]))
    back = jitter(np.concatenate([box(-0.17, y, 0.0, 0.02, 0.02, 0.95, 0.02) for y in (-0.17, 0.17)]))
    back = np.concatenate([back, jitter(grid(-0.17, 0.17, 0.75, 0.95, 0.025, -0.19, "x"))])
    parts = [seat, front, back]
    xyz = np.concatenate(parts)
    which = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
    fine = np.where(which == 0, -1, which - 1).astype(np.int64)  # clusters: front legs, back + rear legs
    up = np.array([0.0, 0.0, 1.0])
    inner = [{"members": np.flatnonzero(which == 0), "normal": up}]
    local = np.full(len(xyz), 0.025)
    tree = support_tree(xyz, inner, fine, [set(), set()], up, local, 3.0, through=through)
    objects = tree["objects"]
    assert (objects[which == 1] == 0).all()  # the front legs hang below the seat either way
    members = tree["group_members"][0]
    back_in = np.isin(np.flatnonzero(which == 2), members)
    assert back_in.all() if through else not back_in.any()


def room_with_walls(rng):
    """A floor (z = 0), two walls meeting in a corner (x = 2, y = 2) and a box on the floor.
    Labels: 0 floor, 1 wall x, 2 wall y, 3 box."""
    parts = [
        grid(-2.0, 2.0, -2.0, 2.0, 0.05),
        grid(-2.0, 2.0, 0.0, 1.5, 0.05, 2.0, "x"),
        grid(-2.0, 2.0, 0.0, 1.5, 0.05, 2.0, "y"),
        box(-0.5, -0.5, 0.0, 0.2, 0.2, 0.4, 0.025),
    ]
    xyz = np.concatenate(parts)
    xyz += rng.normal(scale=0.002, size=xyz.shape)
    return xyz, np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])


@pytest.mark.parametrize("walls", ["joined", "apart"])
def test_a_rooms_walls_are_one_segment_or_one_each(walls):
    """'joined': the room's two walls are one segment of 'room' (the floor another) and each wall
    a segment of 'room_planes'; 'apart': one segment per wall and no 'room_planes'."""
    rng = np.random.default_rng(3)
    xyz, truth = room_with_walls(rng)
    cams = [
        Cam((r * np.cos(a), r * np.sin(a), 1.2), (1.0, 1.0, 0.6))
        for r in (0.8, 1.2)
        for a in np.linspace(0, 6, 6)
    ]
    seg = segment_splats(
        splats_from_points(xyz, 0.03), cams, geometry_cfg(f"supervision.geometry_walls={walls}")
    )
    room = seg.labels[seg.names.index("room")]
    assert sum(p["bounding"] for p in seg.info["planes"]) == 3
    label = [np.bincount(room[truth == k][room[truth == k] >= 0]).argmax() for k in (0, 1, 2)]
    assert all((room[truth == k] == label[k]).mean() > 0.9 for k in (0, 1, 2))
    assert (label[1] == label[2]) == (walls == "joined") and label[0] != label[1]
    assert (room[truth == 3] >= 0).mean() < 0.05  # the box is no part of the room
    if walls == "joined":
        planes = seg.labels[seg.names.index("room_planes")]
        assert np.median(planes[truth == 1]) != np.median(planes[truth == 2])
    else:
        assert "room_planes" not in seg.names


def quarter_turned(cam: Cam) -> Cam:
    """The same camera with its photo stored a quarter turn off: image right is world down."""
    R = cam.cam_from_world[:3, :3]
    R2 = np.stack([R[1], -R[0], R[2]])
    cam.cam_from_world = np.eye(4)
    cam.cam_from_world[:3, :3] = R2
    cam.cam_from_world[:3, 3] = -R2 @ cam.center
    cam.world_from_cam = np.linalg.inv(cam.cam_from_world)
    return cam


@pytest.mark.parametrize("rule", ["floor", "image"])
def test_up_from_a_floor_when_the_photos_are_a_quarter_turn_off(rule):
    """Photos stored a quarter turn off (the tumbler's): their image up is horizontal, no bounding
    surface faces it; with ``geometry_up: floor`` up is the image axis that the floor faces (image
    left here), so the floor is a floor and the two walls are joined."""
    rng = np.random.default_rng(3)
    xyz, truth = room_with_walls(rng)
    cams = [
        quarter_turned(Cam((r * np.cos(a), r * np.sin(a), 1.2), (1.0, 1.0, 0.6)))
        for r in (0.8, 1.2)
        for a in np.linspace(0, 6, 6)
    ]
    cfg = geometry_cfg(f"supervision.geometry_up={rule}", "supervision.geometry_walls=joined")
    seg = segment_splats(splats_from_points(xyz, 0.03), cams, cfg)
    room = seg.labels[seg.names.index("room")]
    joined = room[truth == 1][0] == room[truth == 2][0]
    if rule == "floor":
        assert seg.info["up_from"] == "image left" and np.dot(seg.info["up"], [0, 0, 1]) > 0.9
        assert joined and room[truth == 0][0] != room[truth == 1][0]
    else:  # the image up is horizontal: the surfaces facing it are taken for floors
        assert seg.info["up_from"] == "image up" and abs(np.dot(seg.info["up"], [0, 0, 1])) < 0.5


def test_the_scatter_before_a_bounding_wall_joins_it():
    """_room_shell: a sparse splat inside the wall's footprint joins it when it lies within ``band``
    of its own spacing in front of the wall (the cameras' side) or anywhere behind it; one farther
    in front, or beside the footprint, does not; one near two surfaces joins the nearer."""
    from h2g_points.supervision.proposals3d import _room_shell

    wall = grid(-1.0, 1.0, 0.0, 1.0, 0.05, 2.0, "x")  # the wall x = 2, facing -x
    floor = grid(-1.0, 2.0, -1.0, 1.0, 0.05)  # z = 0
    cand = np.array([[1.9, 0.0, 0.5], [1.5, 0.0, 0.5], [2.3, 0.2, 0.5], [1.9, 3.0, 0.5], [1.95, 0.5, 0.03]])
    xyz = np.concatenate([wall, floor, cand])
    nw, nf = len(wall), len(floor)
    bounding = [
        {"members": np.arange(nw), "normal": np.array([1.0, 0.0, 0.0]), "offset": -2.0},
        {"members": np.arange(nw, nw + nf), "normal": np.array([0.0, 0.0, 1.0]), "offset": 0.0},
    ]
    room = np.concatenate([np.zeros(nw), np.ones(nf), -np.ones(len(cand))]).astype(np.int64)
    local = np.full(len(xyz), 0.05)
    local[nw + nf :] = 0.2  # the candidates' own spacings
    cameras = np.array([[0.0, 0.0, 1.0], [0.5, -0.5, 1.2]])
    _room_shell(xyz, np.arange(nw + nf, len(xyz)), bounding, room, local, cameras, 1.0)
    assert room[nw + nf :].tolist() == [0, -1, 0, -1, 1]


@pytest.mark.parametrize("n", [0, 1, 3, 50])
@pytest.mark.parametrize("n_views", [0, 2])
def test_segmentation_of_tiny_clouds_is_well_formed(n, n_views):
    sp = splats_from_points(np.random.default_rng(0).normal(size=(n, 3)), 0.05)
    seg = segment_splats(sp, orbit(n_views) if n_views else [], geometry_cfg())
    assert seg.labels.shape == (len(seg.names), n) and seg.labels.dtype == np.int32
    assert "room" in seg.names and "top" in seg.names and (seg.labels >= -1).all()


def test_segmentation_round_trips_through_its_file(tmp_path):
    seg = Segmentation3D(np.array([[0, 1, -1]], np.int32), ["room"], {"spacing": 0.1})
    seg.save(tmp_path / "s.npz")
    back = Segmentation3D.load(tmp_path / "s.npz")
    assert back.labels.tolist() == [[0, 1, -1]] and back.names == ["room"] and back.info == {"spacing": 0.1}


def test_rendered_segments_are_the_visible_parts(one_thread):
    rng = np.random.default_rng(1)
    xyz, truth = room_scene(rng)
    sp = splats_from_points(xyz, 0.02)
    seg = segment_splats(sp, orbit(), geometry_cfg())
    cam = orbit(n=1, width=160, height=120)[0]
    g = render_view_geometry(sp, cam, 120, 160, segmentation=seg)
    top = top_level_map(g)
    assert top.shape == (120, 160) and g.valid.mean() > 0.3 and (top[g.valid] >= 0).mean() > 0.9
    # the pixels where the box standing on the table is seen belong to the table's group
    table_id = np.bincount(seg.labels[seg.names.index("top")][truth == 1].clip(0)).argmax()
    box_lab = np.where(truth == 3, 0, -1)[None].astype(np.int32)
    box_px = visible_segments(box_lab, *_topk(sp, cam), g.valid)[0] == 0
    assert box_px.sum() > 20
    assert (g.segments[seg.names.index("top")][box_px] == table_id).mean() > 0.9


def _topk(sp, cam):
    from h2g_points.render import rasterize
    from h2g_points.render.cameras import camera_tensors

    camt, K = camera_tensors(cam, 160, 120, dtype=torch.float64)
    out = rasterize(
        sp.means, sp.quats, sp.scales, sp.opacities, torch.ones(len(sp), 1), camt, K, 160, 120, top_k=4
    )
    return out.ids.numpy(), out.weights.numpy()


# ----------------------------------------------------------------------------------------------
# proposals


def test_proposal_sets_concatenate_and_subset():
    a = np.zeros((3, 4, 5), bool)
    a[0, :2] = True
    a[1, :, :2] = True
    a[2, 3, 4] = True
    b = np.zeros((2, 4, 5), bool)
    b[0, 1:3, 1:4] = True
    b[1] = True
    joined = ProposalSet.from_masks(a).concat(ProposalSet.from_masks(b))
    assert np.array_equal(joined.masks(), np.concatenate([a, b]))
    sub = joined.subset(np.array([True, False, False, True, False]))
    assert np.array_equal(sub.masks(), np.concatenate([a, b])[[0, 3]])
    with pytest.raises(InputError):
        ProposalSet.from_masks(a).concat(ProposalSet.from_masks(np.zeros((1, 2, 2), bool)))


def test_straddling_masks_cover_two_top_segments():
    top = np.full((4, 10), -1)
    top[:, :5] = 0
    top[:, 5:8] = 1
    masks = np.zeros((3, 4, 10), bool)
    masks[0, :, :5] = True  # inside segment 0
    masks[1, :, 3:7] = True  # half and half
    masks[2, :, 8:] = True  # no segment: a textureless table counts as one segment
    assert straddling(ProposalSet.from_masks(masks), top, 0.9).tolist() == [False, True, False]


def test_straddling_masks_split_along_top_segments():
    top = np.full((6, 10), -1)
    top[:, :5] = 0
    top[:, 5:8] = 1
    masks = np.zeros((2, 6, 10), bool)
    masks[0, :, 3:] = True  # segment 0, segment 1 and the pixels of no segment
    masks[1, :, 3:7] = True  # its pieces repeat the first mask's pieces in segment 0 (once)
    masks[1, 0, 8] = True  # a one-pixel piece in no segment, under the smallest area
    pieces = split_by_segments(ProposalSet.from_masks(masks), top, 2 / 60).masks()
    want = np.zeros((4, 6, 10), bool)
    want[0, :, 3:5] = True
    want[1, :, 5:8] = True
    want[2, :, 8:] = True
    want[3, :, 5:7] = True
    assert sorted(map(bytes, np.packbits(pieces.reshape(len(pieces), -1), axis=1))) == sorted(
        map(bytes, np.packbits(want.reshape(4, -1), axis=1))
    )
    uncovered = split_by_segments(ProposalSet.from_masks(masks), top, 2 / 60, uncovered_only=True).masks()
    assert np.array_equal(uncovered, want[2:3])
    two = np.zeros((1, 6, 10), bool)
    two[0, :2, 8:] = two[0, 4:, 8:] = True  # two blobs in no segment: two pieces
    assert split_by_segments(ProposalSet.from_masks(two), top, 0.0).n_masks == 2


def _planted_geometry(segment: np.ndarray, depth: np.ndarray) -> ViewGeometry:
    h, w = segment.shape
    normals = np.zeros((h, w, 3), np.float32)
    normals[..., 2] = 1.0
    segs = np.stack([np.full((h, w), -1, np.int32), segment.astype(np.int32)])
    return ViewGeometry(
        depth.astype(np.float32),
        np.ones((h, w), bool),
        normals,
        np.zeros((h, w, 3), np.float32),
        segs,
        ("room", "scene"),
    )


def test_fill_segment_holes_fills_an_objects_plain_middle_not_the_surface_beside_it():
    from h2g_points.supervision.geometry import fill_segment_holes

    h, w = 60, 80
    depth = np.full((h, w), 3.0)
    depth[10:40, 10:50] = 2.0  # an object before a wall
    seg = np.full((h, w), -1)
    seg[10:40, 10:50] = 0
    seg[20:30, 15:45] = -1  # its plain middle: no segment
    seg[25:40, 25:30] = -1  # ... open to the object's lower edge by a 5-pixel gap
    seg[45:55, 60:75] = 1  # another segment on the wall
    out = fill_segment_holes(_planted_geometry(seg, depth), 0.2, 0.1, 30.0).segments[1]
    assert (out[10:39, 10:50] == 0).all()  # the middle and the gap join the object (not the edge row)
    assert (out[seg == 1] == 1).all()
    assert (out[depth == 3.0][seg[depth == 3.0] < 0] == -1).all()  # the wall stays without a segment
    held = fill_segment_holes(_planted_geometry(seg, depth), 0.0, 0.1, 30.0).segments[1]
    assert np.array_equal(held, seg)  # 0: off
    deep = depth.copy()
    deep[20:30, 15:45] = 2.6  # the middle is a hole through the object (a depth jump): not filled
    out = fill_segment_holes(_planted_geometry(seg, deep), 0.2, 0.1, 30.0).segments[1]
    assert (out[22:28, 17:43] == -1).all()


def test_builtin_proposals_do_not_merge_across_a_depth_jump(one_thread):
    from h2g_points.supervision.proposals import builtin_proposals

    h, w = 60, 80
    img = np.full((h, w, 3), 120, np.uint8)  # one colour everywhere: colour alone sees one region
    img += np.random.default_rng(0).integers(0, 6, (h, w, 3), dtype=np.uint8)
    depth = np.full((h, w), 2.0, np.float32)
    depth[:, 40:] = 3.0
    normals = np.zeros((h, w, 3), np.float32)
    normals[..., 2] = 1.0
    g = ViewGeometry(
        depth, np.ones((h, w), bool), normals, np.zeros((h, w, 3), np.float32), np.zeros((0, h, w))
    )
    cfg = geometry_cfg("supervision.geometry_jump_agree=1.0", "supervision.builtin_max_area=1.0")
    masks = builtin_proposals(img, cfg, g).masks()
    across = masks[:, :, :38].any(axis=(1, 2)) & masks[:, :, 42:].any(axis=(1, 2))
    assert masks.shape[0] >= 2 and not across.any()
    plain = builtin_proposals(img, cfg).masks()  # without the geometry some mask spans both halves
    assert (plain[:, :, :38].any(axis=(1, 2)) & plain[:, :, 42:].any(axis=(1, 2))).any()


def test_geometric_descriptors_separate_objects_of_one_colour():
    from h2g_points.supervision.descriptors import builtin_descriptors, geometry_statistics

    h, w = 20, 96
    img = np.full((h, w, 3), 90, np.uint8)
    labels = np.full((h, w), -1, np.int32)
    for a in range(8):  # eight leaves in a row, one colour; every other one 5 units further back
        labels[4:16, a * 12 + 1 : a * 12 + 11] = a
    pts = np.zeros((h, w, 3), np.float32)
    pts[..., 0] = np.arange(w)[None] / 10.0
    pts[..., 2] = np.where((np.arange(w) // 12) % 2 == 1, 5.0, 0.0)[None]
    normals = np.zeros((h, w, 3), np.float32)
    normals[..., 2] = 1.0
    g = ViewGeometry(
        np.full((h, w), 2.0, np.float32), np.ones((h, w), bool), normals, pts, np.zeros((0, h, w))
    )
    stats = geometry_statistics(labels, 8, g)
    assert stats.shape == (8, 10) and np.allclose(stats[:, :3], [0, 0, 1])
    assert np.allclose(stats[1::2, 6] - stats[::2, 6], 5.0)
    same = (np.arange(8)[:, None] % 2) == (np.arange(8)[None] % 2)
    off = ~np.eye(8, dtype=bool)

    def gap(z):  # mean affinity of leaves at one depth minus that of leaves at two depths
        W = z @ z.T
        return W[same & off].mean() - W[~same].mean()

    z0 = builtin_descriptors(img, labels, 8)
    z1 = builtin_descriptors(img, labels, 8, g, 1.0)
    assert np.allclose(np.linalg.norm(z1, axis=1), 1.0, atol=1e-5)
    assert gap(z0) < 0.0 and gap(z1) > 0.6  # measured: -0.33 without, 0.75 with the geometry


def test_geometry_config_keys_are_checked():
    for key, bad in (
        ("geometry_jump", 0),
        ("geometry_straddle", 1.5),
        ("geometry_radii", "[]"),
        ("geometry_dense", -1),
        ("geometry_normals", "mesh"),
    ):
        with pytest.raises(InputError, match=key):
            load_config(overrides=[f"supervision.{key}={bad}"])


# ----------------------------------------------------------------------------------------------
# supervise_scene: cues, cache and fallback


def test_supervise_scene_falls_back_then_uses_the_fitted_splats(synth_scene, tmp_path, capfd):
    from h2g_points.layout import WorkDir
    from h2g_points.scene import init_splats, load_scene
    from h2g_points.supervision.pipeline import load_supervision, supervise_scene

    cfg = load_config(overrides=["supervision.workers=0", "num_threads=1"])
    work = WorkDir(tmp_path / "work")
    paths = supervise_scene(synth_scene, work.root, cfg)
    err = capfd.readouterr().err
    assert "no fitted splats" in err and "image-only" in err and len(err.strip().splitlines()) == 1
    first = load_supervision(paths[0])
    assert first.settings["cues"]["geometry"] is False and first.stats["geometry"] is False
    meta = json.loads(work.meta_file.read_text())["supervision"]
    assert meta["cues"]["geometry"] is False

    scene = load_scene(synth_scene, cfg.scene)
    init_splats(scene, cfg.scene, seed=0).save(work.splats_file)  # a cloud over the surfaces
    paths = supervise_scene(synth_scene, work.root, cfg)
    assert "no fitted splats" not in capfd.readouterr().err
    sup = load_supervision(paths[0])
    assert sup.settings_hash != first.settings_hash  # the cues changed: recomputed
    cues = sup.settings["cues"]
    assert cues["geometry"] and cues["proposals3d"] and cues["descriptors"] and len(cues["splats"]) == 16
    assert sup.stats["geometry"] and sup.stats["proposals3d"] > 0
    assert (work.supervision_dir / "geometry" / "segments3d.npz").exists()
    meta = json.loads(work.meta_file.read_text())["supervision"]
    assert meta["cues"] == cues and meta["segments3d"]["splats"] == len(init_splats(scene, cfg.scene))
    preview = (work.preview_dir / f"{scene.views[0].stem}.png").stat().st_size
    assert preview > 0
    mtime = paths[0].stat().st_mtime_ns
    supervise_scene(synth_scene, work.root, cfg)  # unchanged: reused
    assert paths[0].stat().st_mtime_ns == mtime
    # switching a cue off is another supervision
    off = load_config(overrides=["supervision.workers=0", "num_threads=1", "supervision.geometry=false"])
    supervise_scene(synth_scene, work.root, off)
    assert load_supervision(paths[0]).settings["cues"] == {"geometry": False}


def test_given_proposals_use_the_geometry_only_when_asked(synth_scene, tmp_path):
    from h2g_points.layout import WorkDir
    from h2g_points.scene import init_splats, load_scene
    from h2g_points.supervision.pipeline import load_supervision, supervise_scene

    base = ["supervision.workers=0", "num_threads=1", "supervision.proposals=oracle"]
    work = WorkDir(tmp_path / "work")
    cfg = load_config(overrides=base)
    init_splats(load_scene(synth_scene, cfg.scene), cfg.scene, seed=0).save(work.splats_file)
    plain = load_supervision(supervise_scene(synth_scene, work.root, cfg)[0])
    assert plain.settings["cues"] == {"geometry": False, "reason": "oracle proposals"}
    cfg = load_config(overrides=[*base, "supervision.geometry_with_given=true"])
    sup = load_supervision(supervise_scene(synth_scene, work.root, cfg)[0])
    cues = sup.settings["cues"]
    assert cues["geometry"] and cues["proposals3d"] and not cues["edges"]  # edges: builtin only
    assert sup.stats["proposals3d"] > 0 and sup.settings_hash != plain.settings_hash


# ----------------------------------------------------------------------------------------------
# the order of `run`


@pytest.mark.slow
def test_run_fits_the_splats_before_the_supervision_that_sees_them(tmp_path):
    from h2g_points.layout import OutDir, WorkDir
    from h2g_points.pipeline import run_all
    from h2g_points.scene.synth import make_synthetic_scene
    from h2g_points.supervision.pipeline import load_supervision

    scene = tmp_path / "scene"
    make_synthetic_scene(scene, preset="tabletop", seed=3, views=6, size=(128, 96))
    tiny = [
        "num_threads=1",
        "scene.densify_to=0",
        "supervision.workers=0",
        "colour.iterations=60",
        "colour.densify_from=20",
        "colour.densify_until=40",
        "colour.densify_every=20",
        "grouping.iterations=40",
        "grouping.rays_per_iter=512",
        "grouping.warmup=10",
        "grouping.pool_per_view=4096",
    ]
    out = OutDir(tmp_path / "out")
    run_all(scene, out.root, load_config(overrides=tiny))
    work = WorkDir(out.root / "work")
    sups = sorted(work.supervision_dir.glob("*.npz"))
    assert sups and all(load_supervision(p).settings["cues"]["geometry"] for p in sups)
    # the splats are fitted before the supervision, which is done before the grouping features
    t_splats = work.splats_file.stat().st_mtime_ns
    t_sup = [p.stat().st_mtime_ns for p in sups]
    assert t_splats < min(t_sup) and max(t_sup) < work.features_file.stat().st_mtime_ns
    assert json.loads(work.meta_file.read_text())["supervision"]["cues"]["splats"]
    assert out.hierarchy_json.exists()


def test_every_setting_the_3d_segmentation_reads_keys_its_cache():
    """The cached segments3d.npz is reused only while its settings are the same: each geometry
    setting segment_splats reads must be part of that key (else a changed setting reuses a stale
    segmentation)."""
    import re

    import h2g_points.supervision.proposals3d as p3
    from h2g_points.supervision.pipeline import _GEOMETRY_3D_KEYS

    read = set(re.findall(r"cfg\.(geometry_\w+)", Path(p3.__file__).read_text()))
    assert read and read <= set(_GEOMETRY_3D_KEYS), sorted(read - set(_GEOMETRY_3D_KEYS))
