"""Ray-casting renderer of the synthetic scenes (trimesh; Embree where embreex is installed),
independent of the project's rasteriser: Lambert shading of procedural solid textures under one point light with cast shadows,
an ambient sky term, optional supersampling, and the part index of the pixel-centre ray of every
pixel (from which the ground-truth label maps are made).

Conventions are COLMAP's: OpenCV camera axes (x right, y down, z forward), ``cam_from_world`` 4x4,
pixel centres at +0.5, so the ray of pixel (row i, column j) passes through (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import trimesh

from h2g_points.errors import InputError
from h2g_points.scene.synth_shapes import SMOOTH_ANGLE, Part, albedo, linear_to_srgb

SHADOW_OFFSET = 1e-4  # metres: shadow rays start this far off the surface
NEAR = 0.05  # metres: nearest depth of a visible sparse point
MISS_RGB = np.array([0.02, 0.02, 0.025])  # linear colour of rays that leave the room


@dataclass
class Camera:
    K: np.ndarray  # [3,3] float64 pinhole intrinsics
    cam_from_world: np.ndarray  # [4,4] float64
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        R, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        return -R.T @ t

    def pixel_rays(self, ox: float = 0.5, oy: float = 0.5, pixels: np.ndarray | None = None):
        """World origins and unit directions [B,3] of the rays through (j + ox, i + oy) of every pixel
        (row-major, B = H*W) or of the flat pixel indices ``pixels`` [B]."""
        if pixels is None:
            pixels = np.arange(self.width * self.height)
        i, j = np.divmod(pixels, self.width)
        K = self.K
        d_cam = np.stack(
            [(j + ox - K[0, 2]) / K[0, 0], (i + oy - K[1, 2]) / K[1, 1], np.ones(len(j))], axis=1
        )
        d = d_cam @ self.cam_from_world[:3, :3]  # R^T d_cam, row-wise
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.center, d.shape), d

    def project(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates uv [P,2] (COLMAP convention) and depths z [P] of world points [P,3]."""
        x = xyz @ self.cam_from_world[:3, :3].T + self.cam_from_world[:3, 3]
        z = x[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = x[:, :2] / z[:, None]
        uv = uv * np.array([self.K[0, 0], self.K[1, 1]]) + self.K[:2, 2]
        return uv, z


def look_at(center, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``cam_from_world`` [4,4] of a camera at ``center`` looking at ``target`` (OpenCV axes, world z up)."""
    c, f = np.asarray(center, float), np.asarray(target, float) - np.asarray(center, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    down = np.cross(f, r)
    R = np.stack([r, down, f])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ c
    return T


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


RAY_CASTERS = ("auto", "embree", "trimesh")


def ray_caster(mesh, name: str | None = None):
    """``(name, intersector)`` of ``mesh``: Embree (embreex, x86_64 only) or trimesh's own ray-triangle
    caster (pure numpy and rtree, slower). ``name`` None reads ``H2G_RAY_CASTER`` (default ``auto``:
    Embree when embreex imports, else trimesh's)."""
    name = name or os.environ.get("H2G_RAY_CASTER", "auto") or "auto"
    if name not in RAY_CASTERS:
        raise InputError(f"H2G_RAY_CASTER: expected one of {', '.join(RAY_CASTERS)}, got {name!r}")
    if name in ("auto", "embree"):
        try:
            from trimesh.ray.ray_pyembree import RayMeshIntersector
        except ImportError as exc:
            if name == "embree":
                raise InputError(
                    "H2G_RAY_CASTER=embree: expected the package embreex (x86_64 only), found none installed"
                ) from exc
        else:
            return "embree", RayMeshIntersector(mesh)
    from trimesh.ray.ray_triangle import RayMeshIntersector

    return "trimesh", RayMeshIntersector(mesh)


class World:
    """Every part of the scene as one triangle soup for the ray caster (:func:`ray_caster`), with per-face part indices and
    per-corner smooth normals (vertices are split at edges sharper than ``SMOOTH_ANGLE``)."""

    def __init__(self, parts: list[Part], caster: str | None = None):
        verts, faces, vnormals, face_part = [], [], [], []
        nv = 0
        for k, part in enumerate(parts):
            m = trimesh.graph.smooth_shade(part.mesh, angle=SMOOTH_ANGLE)
            verts.append(m.vertices)
            faces.append(m.faces + nv)
            vnormals.append(m.vertex_normals)
            face_part.append(np.full(len(m.faces), k, np.int32))
            nv += len(m.vertices)
        V, F = np.concatenate(verts), np.concatenate(faces)
        self.parts = parts
        self.mesh = trimesh.Trimesh(V, F, process=False)
        self.triangles = V[F]  # [F,3,3]
        n = np.cross(self.triangles[:, 1] - self.triangles[:, 0], self.triangles[:, 2] - self.triangles[:, 0])
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        self.corner_normals = np.concatenate(vnormals)[F]  # [F,3,3]
        self.face_part = np.concatenate(face_part)
        self.caster, self._caster = ray_caster(self.mesh, caster)

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hit of each ray: triangle index [B] (-1: none) and distance [B] (inf: none).

        The caster finds the triangle (Embree: float32); the distance is recomputed in float64 on its plane.
        """
        origins = np.ascontiguousarray(np.broadcast_to(origins, dirs.shape), dtype=np.float64)
        tri = np.asarray(self._caster.intersects_first(origins, dirs), dtype=np.int64)
        t = np.full(len(dirs), np.inf)
        hit = tri >= 0
        if hit.any():
            n = self.face_normals[tri[hit]]
            v0 = self.triangles[tri[hit], 0]
            t[hit] = np.einsum("ij,ij->i", v0 - origins[hit], n) / np.einsum("ij,ij->i", dirs[hit], n)
        return tri, t

    def visible_points(self, cam: Camera, xyz: np.ndarray, normals: np.ndarray, min_cos: float = 0.15):
        """Which surface points [P,3] a camera sees unoccluded, and their pixel coordinates [P,2].

        A point is visible when it projects inside the image in front of the camera, its surface is not
        seen at a grazing angle, and the first hit of the ray from the camera centre to it is not
        nearer than the point (tolerance 2 mm + 0.1 % of the distance).
        """
        uv, z = cam.project(xyz)
        inside = (
            (z > NEAR) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        )
        c = cam.center
        d = xyz - c
        dist = np.linalg.norm(d, axis=1)
        d /= dist[:, None]
        cosang = np.abs(np.einsum("ij,ij->i", d, normals))
        cand = np.flatnonzero(inside & (cosang > min_cos))
        vis = np.zeros(len(xyz), bool)
        if len(cand):
            _, t = self.cast(c, d[cand])
            vis[cand] = t > dist[cand] - (2e-3 + 1e-3 * dist[cand])
        return vis, uv

    def shade(self, origins, dirs, tri, t, light_pos, light_power, ambient) -> np.ndarray:
        """Linear RGB [B,3] of rays with first hits (tri, t)."""
        out = np.broadcast_to(MISS_RGB, dirs.shape).copy()
        hit = np.flatnonzero(tri >= 0)
        if not len(hit):
            return out
        ti = tri[hit]
        p = origins[hit] + t[hit, None] * dirs[hit]
        bary = trimesh.triangles.points_to_barycentric(self.triangles[ti], p)
        n = np.einsum("ij,ijk->ik", bary, self.corner_normals[ti])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        ng = self.face_normals[ti]
        flip = np.einsum("ij,ij->i", ng, dirs[hit]) > 0  # make both normals face the viewer
        ng[flip] *= -1
        n[np.einsum("ij,ij->i", n, ng) < 0] *= -1
        alb = np.empty_like(p)
        parts = self.face_part[ti]
        for k in np.unique(parts):
            sel = parts == k
            alb[sel] = albedo(self.parts[k].material, p[sel])
        L = light_pos - p
        dist = np.linalg.norm(L, axis=1)
        L /= dist[:, None]
        ndl = np.clip(np.einsum("ij,ij->i", n, L), 0.0, None)
        lit = np.flatnonzero(ndl > 0)
        if len(lit):
            stri, st = self.cast(p[lit] + SHADOW_OFFSET * ng[lit], L[lit])
            blocked = (stri >= 0) & (st < dist[lit] - 1e-3)
            ndl[lit[blocked]] = 0.0
        irradiance = light_power * ndl / (1.0 + (dist / 2.5) ** 2) + ambient * (0.8 + 0.2 * n[:, 2])
        out[hit] = alb * irradiance[:, None]
        return out


def render_view(
    world: World, cam: Camera, light_pos, light_power: float, ambient: float, antialias: int, rng
):
    """Render one view: uint8 RGB [H,W,3] and the part index [H,W] int32 (-1: no surface) of the
    pixel-centre rays. With ``antialias`` = s > 1, pixels on a part border (a 4-neighbour has another
    part) are shaded with s x s rays and averaged; the others with their centre ray."""
    H, W = cam.height, cam.width
    o, d = cam.pixel_rays()
    tri, t = world.cast(o, d)
    part = np.where(tri >= 0, world.face_part[np.maximum(tri, 0)], -1).astype(np.int32).reshape(H, W)
    light_pos = np.asarray(light_pos, float)
    rgb = world.shade(o, d, tri, t, light_pos, light_power, ambient)
    if antialias > 1:
        border = np.zeros((H, W), bool)
        dx, dy = part[:, 1:] != part[:, :-1], part[1:] != part[:-1]
        border[:, 1:] |= dx
        border[:, :-1] |= dx
        border[1:] |= dy
        border[:-1] |= dy
        pix = np.flatnonzero(border)
        acc = np.zeros((len(pix), 3))
        offs = (np.arange(antialias) + 0.5) / antialias
        for oy in offs:
            for ox in offs:
                o2, d2 = cam.pixel_rays(ox, oy, pix)
                tri2, t2 = world.cast(o2, d2)
                acc += world.shade(o2, d2, tri2, t2, light_pos, light_power, ambient)
        rgb[pix] = acc / antialias**2
    srgb = linear_to_srgb(rgb) + rng.normal(0.0, 0.006, rgb.shape)  # a little sensor noise
    img = np.clip(np.round(srgb * 255.0), 0, 255).astype(np.uint8).reshape(H, W, 3)
    return img, part
