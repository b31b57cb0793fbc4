"""Object library of the synthetic scenes: meshes made of named parts, and their procedural materials.

Every object is built in its own frame (z up, standing on z = 0, centred on the z axis) from trimesh
primitives and revolved profiles; a :class:`SceneObject` is a list of :class:`Part` (a part is one
node of the finest ground-truth level and may hold several meshes, e.g. the four legs of a table).
Colours follow hue families: the parts of one object take hues near the object's hue, and objects
draw their hue from a small palette with replacement, so that different objects may share colours and
colour alone does not separate them. Textures are solid (functions of the 3D position), so they are
consistent across views.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import numpy as np
import trimesh

# hues of the palette objects draw from (with replacement)
PALETTE_HUES = (0.0, 0.05, 0.09, 0.14, 0.30, 0.45, 0.58, 0.66, 0.78, 0.92)
SMOOTH_ANGLE = np.radians(35.0)  # edges sharper than this keep separate normals when shading
SINK = 1e-3  # objects are sunk this far into what carries them (no coplanar contact faces)


@dataclass
class Material:
    """A procedural material: a pattern mixing two sRGB colours, then Lambert-shaded by the renderer."""

    color: np.ndarray  # [3] sRGB in [0, 1]
    color2: np.ndarray  # [3] second colour of the pattern
    pattern: str = "plain"  # plain | noise | stripes | checker | wood | planks | tiles
    freq: float = 10.0  # pattern cycles per metre
    strength: float = 0.5  # how much the pattern mixes in color2 (0..1)
    axis: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class Part:
    name: str
    mesh: trimesh.Trimesh  # in the object's frame until the object is placed, then world
    material: Material


@dataclass
class SceneObject:
    name: str  # unique in the scene, e.g. "mug_0"
    kind: str  # "mug", "table", ...
    parts: list[Part]
    radius: float  # footprint radius in the xy plane (for placement)
    height: float
    support: tuple[float, float, float] | None = None  # (width x, depth y, height z) of a top to stand on

    def transformed(self, yaw: float, xyz) -> SceneObject:
        """A copy rotated by ``yaw`` about z and moved to ``xyz`` (its base point)."""
        T = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])
        T[:3, 3] = xyz
        parts = []
        for p in self.parts:
            mat = Material(**{**p.material.__dict__})
            mat.axis = T[:3, :3] @ mat.axis
            parts.append(Part(p.name, p.mesh.copy().apply_transform(T), mat))
        return SceneObject(self.name, self.kind, parts, self.radius, self.height, self.support)


# ----------------------------------------------------------------------------------------------
# colours


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.power(np.clip(c, 0.0, 1.0), 2.2)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    return np.power(np.clip(c, 0.0, 1.0), 1.0 / 2.2)


class HueFamily:
    """Colours of one object's parts: hues near ``hue``, saturation and value varied per part."""

    def __init__(self, rng: np.random.Generator, hue: float | None = None, sat=(0.35, 0.8), val=(0.45, 0.9)):
        self.rng = rng
        self.hue = float(rng.choice(PALETTE_HUES) if hue is None else hue)
        self.sat = float(rng.uniform(*sat))
        self.val = float(rng.uniform(*val))

    def color(self, dv: float = 0.0, ds: float = 0.0, spread: float = 0.02) -> np.ndarray:
        rng = self.rng
        h = (self.hue + rng.normal(0.0, spread)) % 1.0
        s = np.clip(self.sat * rng.uniform(0.8, 1.15) + ds, 0.0, 1.0)
        v = np.clip(self.val * rng.uniform(0.8, 1.1) + dv, 0.05, 1.0)
        return np.array(colorsys.hsv_to_rgb(h, s, v))

    def material(
        self, pattern: str | None = None, dv: float = 0.0, ds: float = 0.0, spread: float = 0.02, **kw
    ) -> Material:
        rng = self.rng
        c = self.color(dv, ds, spread)
        c2 = np.clip(c * rng.uniform(0.55, 0.8) + rng.uniform(-0.04, 0.04, 3), 0.0, 1.0)
        if pattern is None:
            pattern = str(rng.choice(["plain", "noise", "stripes", "checker"], p=[0.35, 0.35, 0.15, 0.15]))
        axis = rng.normal(size=3)
        defaults = dict(
            pattern=pattern,
            freq=float(rng.uniform(12.0, 40.0)),
            strength=float(rng.uniform(0.3, 0.7)),
            axis=axis / np.linalg.norm(axis),
            offset=rng.uniform(-50.0, 50.0, 3),
        )
        defaults.update(kw)
        return Material(color=c, color2=c2, **defaults)


# ----------------------------------------------------------------------------------------------
# solid textures


def _hash3(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray) -> np.ndarray:
    """A value in [0, 1] per integer lattice point (uint64 arithmetic wraps silently)."""
    h = ix * np.uint64(73856093) ^ iy * np.uint64(19349663) ^ iz * np.uint64(83492791)
    h = (h ^ (h >> np.uint64(13))) * np.uint64(1274126177)
    h = h ^ (h >> np.uint64(16))
    return (h & np.uint64(0xFFFF)).astype(np.float64) / 65535.0


def value_noise(p: np.ndarray) -> np.ndarray:
    """Smooth value noise of points ``p`` [B,3] in [0, 1]."""
    fl = np.floor(p)
    f = p - fl
    u = f * f * (3.0 - 2.0 * f)
    i = (fl.astype(np.int64) + (1 << 20)).astype(np.uint64)
    out = np.zeros(len(p))
    for cx in (0, 1):
        wx = u[:, 0] if cx else 1.0 - u[:, 0]
        for cy in (0, 1):
            wy = u[:, 1] if cy else 1.0 - u[:, 1]
            for cz in (0, 1):
                wz = u[:, 2] if cz else 1.0 - u[:, 2]
                out += (
                    wx
                    * wy
                    * wz
                    * _hash3(i[:, 0] + np.uint64(cx), i[:, 1] + np.uint64(cy), i[:, 2] + np.uint64(cz))
                )
    return out


def fbm(p: np.ndarray, octaves: int = 3) -> np.ndarray:
    total, amp, norm = np.zeros(len(p)), 1.0, 0.0
    for o in range(octaves):
        total += amp * value_noise(p * (2.0**o) + 17.0 * o)
        norm += amp
        amp *= 0.5
    return total / norm


def albedo(mat: Material, p: np.ndarray) -> np.ndarray:
    """Linear-RGB albedo [B,3] of material ``mat`` at world points ``p`` [B,3]."""
    q = p + mat.offset
    s = mat.strength
    if mat.pattern == "plain":
        t = 0.5 * s * fbm(q * mat.freq * 0.25)
    elif mat.pattern == "noise":
        t = s * fbm(q * mat.freq)
    elif mat.pattern == "stripes":
        w = np.sin(2 * np.pi * mat.freq * (q @ mat.axis) + 2.0 * fbm(q * 3.0))
        t = s * np.clip(0.5 + 2.0 * w, 0.0, 1.0)
    elif mat.pattern == "checker":
        k = np.floor(q * mat.freq).astype(np.int64).sum(axis=1)
        t = s * (k % 2).astype(np.float64)
    elif mat.pattern == "wood":
        v = mat.freq * np.linalg.norm(np.cross(q, mat.axis), axis=1) + 4.0 * fbm(q * 2.0)
        t = s * np.power(v - np.floor(v), 3.0)
    elif mat.pattern == "planks":  # floor boards along x in the xy plane
        row = np.floor(q[:, 1] * mat.freq)
        ri = (row.astype(np.int64) + (1 << 20)).astype(np.uint64)
        shift = _hash3(ri, ri * np.uint64(3), np.zeros_like(ri))
        along = q[:, 0] * 0.6 * mat.freq + 7.0 * shift
        gap = ((q[:, 1] * mat.freq) % 1.0 < 0.04) | (along % 1.0 < 0.01)
        grain = fbm(q * np.array([2.0, 40.0, 40.0]))
        t = s * (0.5 * shift + 0.5 * grain)
        t = np.where(gap, 1.0, t)
    elif mat.pattern == "tiles":  # square tiles in the xy plane with grout lines
        g = q[:, :2] * mat.freq
        cell = np.floor(g).astype(np.int64) + (1 << 20)
        tint = _hash3(cell[:, 0].astype(np.uint64), cell[:, 1].astype(np.uint64), np.zeros(len(q), np.uint64))
        grout = ((g % 1.0) < 0.05).any(axis=1)
        t = np.where(grout, 1.0, s * 0.6 * tint)
    else:  # pragma: no cover - materials are made in this module only
        raise ValueError(f"unknown pattern {mat.pattern!r}")
    grain = 1.0 + 0.12 * (value_noise(q * 120.0) - 0.5)  # fine grain everywhere
    c = (1.0 - t)[:, None] * srgb_to_linear(mat.color) + t[:, None] * srgb_to_linear(mat.color2)
    return np.clip(c * grain[:, None], 0.0, 1.0)


# ----------------------------------------------------------------------------------------------
# mesh helpers


def _box(extents, center) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(center)
    return m


def _cylinder(radius: float, z0: float, z1: float, xy=(0.0, 0.0), sections: int = 32) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=z1 - z0, sections=sections)
    m.apply_translation([xy[0], xy[1], 0.5 * (z0 + z1)])
    return m


def _revolve(profile, sections: int = 40) -> trimesh.Trimesh:
    """Solid of revolution about z of a closed (radius, z) profile that starts and ends on the axis."""
    return trimesh.creation.revolve(np.asarray(profile, dtype=np.float64), sections=sections)


def _merge(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]


def _legs(half_x: float, half_y: float, inset: float, size: float, z0: float, z1: float) -> trimesh.Trimesh:
    return _merge(
        [
            _box([size, size, z1 - z0], [sx * (half_x - inset), sy * (half_y - inset), 0.5 * (z0 + z1)])
            for sx in (-1, 1)
            for sy in (-1, 1)
        ]
    )


# ----------------------------------------------------------------------------------------------
# the library: each builder returns an object in its own frame


def make_table(rng: np.random.Generator, name: str) -> SceneObject:
    w, d = rng.uniform(1.0, 1.35), rng.uniform(0.7, 0.9)
    h, t = rng.uniform(0.72, 0.78), 0.045
    fam = HueFamily(rng, hue=rng.uniform(0.05, 0.11), sat=(0.35, 0.6), val=(0.35, 0.7))
    top = _box([w, d, t], [0, 0, h - t / 2])
    legs = _legs(w / 2, d / 2, 0.07, 0.055, 0.0, h - t + SINK)
    parts = [
        Part(
            "top", top, fam.material("wood", freq=float(rng.uniform(25, 45)), axis=np.array([0.0, 1.0, 0.0]))
        ),
        Part("legs", legs, fam.material("plain", dv=-0.1)),
    ]
    return SceneObject(name, "table", parts, radius=float(np.hypot(w, d) / 2), height=h, support=(w, d, h))


def make_chair(rng: np.random.Generator, name: str) -> SceneObject:
    s, hs = rng.uniform(0.4, 0.48), rng.uniform(0.43, 0.48)
    fam = HueFamily(rng, hue=rng.choice([rng.uniform(0.05, 0.11), rng.choice(PALETTE_HUES)]))
    seat = _box([s, s, 0.04], [0, 0, hs - 0.02])
    legs = _legs(s / 2, s / 2, 0.03, 0.035, 0.0, hs - 0.04 + SINK)
    hb = rng.uniform(0.32, 0.45)
    slab = _box([s, 0.025, hb * 0.55], [0, s / 2 - 0.02, hs + hb * 0.725])
    posts = _merge(
        [
            _box([0.03, 0.025, hb * 0.45 + 2 * SINK], [sx * (s / 2 - 0.04), s / 2 - 0.02, hs + hb * 0.225])
            for sx in (-1, 1)
        ]
    )
    parts = [
        Part("seat", seat, fam.material()),
        Part("back", _merge([slab, posts]), fam.material()),
        Part("legs", legs, fam.material("plain", dv=-0.15)),
    ]
    return SceneObject(name, "chair", parts, radius=float(s * 0.75), height=float(hs + hb))


def make_mug(rng: np.random.Generator, name: str) -> SceneObject:
    r, h = rng.uniform(0.038, 0.05), rng.uniform(0.085, 0.115)
    fam = HueFamily(rng)
    body = _cylinder(r, 0.0, h)
    handle = trimesh.creation.torus(h * 0.3, 0.0075, major_sections=24, minor_sections=12)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([r + 0.004, 0.0, h * 0.5])
    parts = [Part("body", body, fam.material()), Part("handle", handle, fam.material("plain"))]
    return SceneObject(name, "mug", parts, radius=r + h * 0.3 + 0.01, height=h)


def make_desk_lamp(rng: np.random.Generator, name: str, scale: float = 1.0) -> SceneObject:
    fam = HueFamily(rng)
    rb, hb = 0.075 * scale, 0.022 * scale
    hp = rng.uniform(0.3, 0.4) * scale
    r0, r1, hs = (
        rng.uniform(0.1, 0.13) * scale,
        rng.uniform(0.05, 0.08) * scale,
        rng.uniform(0.12, 0.16) * scale,
    )
    base = _cylinder(rb, 0.0, hb)
    pole = _cylinder(0.008 * scale, hb - SINK, hb + hp + 0.02 * scale, sections=16)
    z = hb + hp
    shade = _revolve([[0, z], [r0, z], [r1, z + hs], [0, z + hs]])
    parts = [
        Part("base", base, fam.material("plain", dv=-0.1)),
        Part("pole", pole, fam.material("plain", dv=0.05)),
        Part("shade", shade, fam.material()),
    ]
    return SceneObject(name, "lamp", parts, radius=max(rb, r0) + 0.01, height=z + hs)


def make_floor_lamp(rng: np.random.Generator, name: str) -> SceneObject:
    fam = HueFamily(rng)
    hp = rng.uniform(1.2, 1.4)
    r0, r1, hs = rng.uniform(0.18, 0.23), rng.uniform(0.11, 0.15), rng.uniform(0.22, 0.28)
    base = _cylinder(0.15, 0.0, 0.03)
    pole = _cylinder(0.013, 0.03 - SINK, 0.03 + hp + 0.03, sections=16)
    z = 0.03 + hp
    shade = _revolve([[0, z], [r0, z], [r1, z + hs], [0, z + hs]])
    parts = [
        Part("base", base, fam.material("plain", dv=-0.1)),
        Part("pole", pole, fam.material("plain", dv=0.05)),
        Part("shade", shade, fam.material()),
    ]
    return SceneObject(name, "floor_lamp", parts, radius=r0 + 0.02, height=z + hs)


def make_fruit_bowl(rng: np.random.Generator, name: str) -> SceneObject:
    fam = HueFamily(rng)
    s = rng.uniform(0.8, 1.15)
    dish = _revolve(
        np.array(
            [[0, 0], [0.05, 0], [0.09, 0.03], [0.115, 0.065], [0.12, 0.07]]
            + [[0.112, 0.07], [0.085, 0.037], [0.045, 0.013], [0, 0.013]]
        )
        * s,
        sections=48,
    )
    fruit = []
    for k in range(int(rng.integers(2, 4))):
        a = 2 * np.pi * k / 3 + rng.uniform(-0.3, 0.3)
        rf = 0.032 * s
        f = trimesh.creation.icosphere(subdivisions=2, radius=rf)
        f.apply_translation([0.045 * s * np.cos(a), 0.045 * s * np.sin(a), 0.013 * s + rf * 0.9])
        fruit.append(f)
    parts = [Part("dish", dish, fam.material()), Part("fruit", _merge(fruit), fam.material("noise", dv=0.05))]
    return SceneObject(name, "bowl", parts, radius=0.125 * s, height=0.07 * s)


def make_books(rng: np.random.Generator, name: str) -> SceneObject:
    fam = HueFamily(rng)
    parts, z, rmax = [], 0.0, 0.0
    for k in range(int(rng.integers(2, 5))):
        w, d, t = rng.uniform(0.14, 0.21), rng.uniform(0.1, 0.15), rng.uniform(0.022, 0.04)
        b = _box([w, d, t], [0, 0, z + t / 2])
        yaw = rng.uniform(-0.35, 0.35)
        b.apply_transform(trimesh.transformations.rotation_matrix(yaw, [0, 0, 1]))
        parts.append(Part(f"book_{k}", b, fam.material(str(rng.choice(["plain", "stripes"])), spread=0.03)))
        z += t - SINK
        rmax = max(rmax, np.hypot(w, d) / 2)
    return SceneObject(name, "books", parts, radius=rmax + 0.01, height=z)


def make_bottle(rng: np.random.Generator, name: str) -> SceneObject:
    fam = HueFamily(rng)
    r, hb = rng.uniform(0.03, 0.042), rng.uniform(0.13, 0.2)
    rn, hn = 0.014, rng.uniform(0.05, 0.08)
    body = _revolve([[0, 0], [r, 0], [r, hb], [rn, hb + 0.045], [rn, hb + 0.045 + hn], [0, hb + 0.045 + hn]])
    zt = hb + 0.045 + hn
    cap = _cylinder(rn + 0.003, zt - 0.018, zt + 0.01, sections=24)
    parts = [Part("body", body, fam.material()), Part("cap", cap, fam.material("plain", dv=-0.2))]
    return SceneObject(name, "bottle", parts, radius=r + 0.01, height=zt + 0.01)


def make_plant(rng: np.random.Generator, name: str, scale: float = 1.0) -> SceneObject:
    fam = HueFamily(rng, hue=rng.uniform(0.22, 0.36), sat=(0.4, 0.75), val=(0.3, 0.65))
    rp0, rp1, hp = 0.045 * scale, 0.065 * scale, rng.uniform(0.08, 0.11) * scale
    pot = _revolve([[0, 0], [rp0, 0], [rp1, hp], [0, hp]])
    rl = rng.uniform(0.07, 0.095) * scale
    leaves = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    bump = fbm(leaves.vertices * 2.5 + rng.uniform(-20, 20, 3))
    leaves.vertices = leaves.vertices * (rl * (0.8 + 0.5 * bump))[:, None] * np.array([1.0, 1.0, 1.25])
    leaves.apply_translation([0, 0, hp + rl * 0.9])
    parts = [
        Part("pot", pot, fam.material("stripes")),
        Part("leaves", leaves, fam.material("noise", freq=60.0)),
    ]
    return SceneObject(name, "plant", parts, radius=max(rp1, rl * 1.3) + 0.01, height=hp + 2.2 * rl)


def make_box(rng: np.random.Generator, name: str) -> SceneObject:
    fam = HueFamily(rng)
    w, d, h = rng.uniform(0.1, 0.2), rng.uniform(0.08, 0.15), rng.uniform(0.06, 0.12)
    body = _box([w, d, h], [0, 0, h / 2])
    lid = _box([w + 0.01, d + 0.01, 0.025], [0, 0, h + 0.0125 - 0.01])
    parts = [Part("body", body, fam.material()), Part("lid", lid, fam.material())]
    return SceneObject(name, "box", parts, radius=float(np.hypot(w, d) / 2 + 0.01), height=h + 0.015)


def make_laptop(rng: np.random.Generator, name: str) -> SceneObject:
    fam = HueFamily(rng, sat=(0.05, 0.3), val=(0.3, 0.8))
    w, d = rng.uniform(0.28, 0.34), rng.uniform(0.2, 0.24)
    base = _box([w, d, 0.016], [0, 0, 0.008])
    sh = d * 0.95
    screen = _box([w, 0.008, sh], [0, 0, sh / 2])
    tilt = rng.uniform(0.15, 0.35)
    screen.apply_transform(trimesh.transformations.rotation_matrix(-tilt, [1, 0, 0]))
    screen.apply_translation([0, d / 2 - 0.006, 0.012])
    parts = [
        Part("base", base, fam.material("plain")),
        Part("screen", screen, fam.material("noise", dv=-0.25)),
    ]
    return SceneObject(name, "laptop", parts, radius=float(np.hypot(w, d) / 2 + 0.01), height=sh)


def make_room(rng: np.random.Generator, size_x: float, size_y: float, height: float) -> tuple[Part, Part]:
    """The background: a floor part and a walls part (four walls and the ceiling, so that every ray
    hits something), centred on the origin."""
    floor_pattern = str(rng.choice(["planks", "tiles"]))
    ffam = HueFamily(
        rng,
        hue=rng.uniform(0.04, 0.12) if floor_pattern == "planks" else None,
        sat=(0.1, 0.45),
        val=(0.35, 0.7),
    )
    fmat = ffam.material(
        floor_pattern,
        freq=float(rng.uniform(3.0, 6.0) if floor_pattern == "planks" else rng.uniform(1.5, 3.0)),
        strength=float(rng.uniform(0.4, 0.7)),
        offset=np.zeros(3),
    )
    floor = _box([size_x, size_y, 0.05], [0, 0, -0.025])
    wfam = HueFamily(rng, sat=(0.05, 0.25), val=(0.7, 0.9))
    wmat = wfam.material("plain", strength=0.4, freq=8.0)
    t = 0.1
    walls = _merge(
        [_box([size_x + 2 * t, t, height], [0, sy * (size_y / 2 + t / 2), height / 2]) for sy in (-1, 1)]
        + [_box([t, size_y, height], [sx * (size_x / 2 + t / 2), 0, height / 2]) for sx in (-1, 1)]
        + [_box([size_x + 2 * t, size_y + 2 * t, t], [0, 0, height + t / 2])]  # the ceiling
    )
    return Part("surface", floor, fmat), Part("surface", walls, wmat)


TABLE_OBJECTS = {
    "mug": make_mug,
    "lamp": make_desk_lamp,
    "bowl": make_fruit_bowl,
    "books": make_books,
    "bottle": make_bottle,
    "plant": make_plant,
    "box": make_box,
    "laptop": make_laptop,
}
FLOOR_OBJECTS = {
    "chair": make_chair,
    "floor_lamp": make_floor_lamp,
    "big_plant": lambda rng, name: make_plant(rng, name, scale=3.2),
}
