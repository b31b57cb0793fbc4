"""A tiny planted scene for the evaluation tests: a labelled plane z = 5 seen by a few pinhole cameras.

Ground truth: level 0 (coarse) splits the plane at x = 0 (nodes 1, 2); level 1 (fine) splits each half
again at x = -1 and x = 1 (nodes 3, 4 under 1; 5, 6 under 2). Label maps are exact (every pixel's
ray is intersected with the plane), so masks, points and renders agree by construction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from h2g_points.eval.garfield import EvalCamera

PLANE_Z = 5.0
LEVELS = ["coarse", "fine"]
NODES = [
    {"id": 1, "name": "left", "level": 0, "parent": None},
    {"id": 2, "name": "right", "level": 0, "parent": None},
    {"id": 3, "name": "left-a", "level": 1, "parent": 1},
    {"id": 4, "name": "left-b", "level": 1, "parent": 1},
    {"id": 5, "name": "right-a", "level": 1, "parent": 2},
    {"id": 6, "name": "right-b", "level": 1, "parent": 2},
]


def labels_at(x: np.ndarray) -> np.ndarray:
    """[..., 2] node ids (coarse, fine) of plane points with coordinate x."""
    coarse = np.where(x < 0, 1, 2)
    fine = np.select([x < -1, x < 0, x < 1], [3, 4, 5], 6)
    return np.stack([coarse, fine], axis=-1)


def make_cameras(n: int = 4, width: int = 64, height: int = 48, f: float = 40.0) -> list[EvalCamera]:
    cams = []
    for i in range(n):
        # small translations and a slight yaw, all looking at the plane (+z)
        yaw = np.deg2rad(-6.0 + 4.0 * i)
        r = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        centre = np.array([-0.6 + 0.4 * i, 0.1 * i, 0.0])
        cam_from_world = np.eye(4)
        cam_from_world[:3, :3] = r.T
        cam_from_world[:3, 3] = -r.T @ centre
        K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
        cams.append(EvalCamera(f"img_{i}.png", width, height, K, cam_from_world))
    return cams


def plane_x(cam) -> np.ndarray:
    """x coordinate on the plane of every pixel's ray [H, W]."""
    h, w = cam.height, cam.width
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(cam.K).T
    world_from_cam = np.linalg.inv(cam.cam_from_world)
    d = rays @ world_from_cam[:3, :3].T
    o = world_from_cam[:3, 3]
    t = (PLANE_Z - o[2]) / d[..., 2]
    return o[0] + t * d[..., 0]


def label_maps(cam) -> np.ndarray:
    """int64 [2, H, W]."""
    return np.moveaxis(labels_at(plane_x(cam)), -1, 0).astype(np.int64)


def plane_points(n: int = 400, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    xyz = np.stack([rng.uniform(-2.0, 2.0, n), rng.uniform(-0.6, 0.6, n), np.full(n, PLANE_Z)], axis=1)
    return xyz, labels_at(xyz[:, 0]).astype(np.int64)


@dataclass
class PlaneRenderer:
    """Tangent maps whose geometry encodes the hierarchy: coarse axis 1.0 apart, fine 0.3 apart."""

    dim: int = 8
    noise: float = 1e-3
    scramble: bool = False
    seed: int = 0
    calls: list = field(default_factory=list)

    def __call__(self, cam) -> np.ndarray:
        self.calls.append(cam.name)
        rng = np.random.default_rng(self.seed + len(self.calls))
        lab = label_maps(cam)
        basis = np.eye(self.dim)
        feat = 1.0 * basis[lab[0] - 1] + 0.3 * basis[lab[1] - 1]
        feat = feat + self.noise * rng.normal(size=feat.shape)
        if self.scramble:  # features unrelated to the groups
            feat = rng.normal(size=feat.shape)
        return feat.astype(np.float32)


def write_synthetic_gt(scene_dir, cams, n_points: int = 400) -> None:
    """SCENE/gt/ per docs/INTERFACES.md for the plane scene."""
    from h2g_points.utils.io import atomic_savez, atomic_write_image, atomic_write_json

    gt = scene_dir / "gt"
    atomic_write_json(gt / "hierarchy.json", {"levels": LEVELS, "nodes": NODES})
    for cam in cams:
        lab = label_maps(cam)
        for k in range(lab.shape[0]):
            atomic_write_image(gt / "masks" / cam.stem / f"level_{k}.png", lab[k].astype(np.uint16))
    xyz, labels = plane_points(n_points)
    atomic_savez(
        gt / "point_labels.npz",
        xyz=xyz.astype(np.float32),
        labels=labels.astype(np.int32),
        point3D_ids=np.arange(1, n_points + 1),
    )


def write_points_levels(path, xyz: np.ndarray, labels: np.ndarray) -> None:
    """An export's points_levels.ply (x, y, z float32, level_k int32)."""
    from plyfile import PlyData, PlyElement

    from h2g_points.utils.io import atomic_path

    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")] + [(f"level_{k}", "i4") for k in range(labels.shape[1])]
    arr = np.empty(xyz.shape[0], dtype=fields)
    for i, n in enumerate("xyz"):
        arr[n] = xyz[:, i]
    for k in range(labels.shape[1]):
        arr[f"level_{k}"] = labels[:, k]
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(arr, "vertex")]).write(str(tmp))
