"""Point-cloud PLY files written deliberately: binary little-endian, explicit property types, atomic.

    write_points_ply(path, xyz, rgb, {"level_0": labels0, ...})   # xyz float32 [M,3], rgb uint8 [M,3]
    cloud = read_points_ply(path)                                  # {"x": ..., "red": ..., "level_0": ...}

Allowed extra property types are int32, uint8, uint16, float32 and float64, each stored with its
explicit little-endian type (``<i4`` ...). Rows with a non-finite coordinate are not accepted here;
the caller drops them (one bad splat never empties a file).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from h2g_points.errors import InputError
from h2g_points.utils.io import atomic_path

_ALLOWED = {
    np.dtype(np.int32): "<i4",
    np.dtype(np.uint8): "u1",
    np.dtype(np.uint16): "<u2",
    np.dtype(np.float32): "<f4",
    np.dtype(np.float64): "<f8",
}
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_RESERVED = ("x", "y", "z", "red", "green", "blue")


def points_dtype(props: dict[str, np.ndarray]) -> np.dtype:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    for name, arr in props.items():
        fields.append((name, _ALLOWED[np.asarray(arr).dtype]))
    return np.dtype(fields)


def write_points_ply(
    path: str | os.PathLike,
    xyz: np.ndarray,
    rgb: np.ndarray,
    props: dict[str, np.ndarray] | None = None,
    *,
    comments: list[str] | None = None,
) -> Path:
    """Write a vertex-only PLY (binary little-endian) atomically; validates every property first."""
    from plyfile import PlyData, PlyElement

    path = Path(path)
    props = dict(props or {})
    xyz = np.asarray(xyz)
    rgb = np.asarray(rgb)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.dtype != np.float32:
        raise InputError(f"{path.name}: xyz must be float32 [M, 3], got {xyz.dtype} {list(xyz.shape)}")
    m = xyz.shape[0]
    if not np.isfinite(xyz).all():
        bad = int((~np.isfinite(xyz).all(axis=1)).sum())
        raise InputError(f"{path.name}: xyz has {bad} non-finite rows; drop them before writing")
    if rgb.shape != (m, 3) or rgb.dtype != np.uint8:
        raise InputError(f"{path.name}: rgb must be uint8 [{m}, 3], got {rgb.dtype} {list(rgb.shape)}")
    for name, arr in props.items():
        arr = np.asarray(arr)
        if not _NAME.match(name) or name in _RESERVED:
            raise InputError(f"{path.name}: property name {name!r} is not a valid new PLY property name")
        if arr.dtype not in _ALLOWED:
            allowed = ", ".join(str(d) for d in _ALLOWED)
            raise InputError(f"{path.name}: property {name!r} must be one of {allowed}, got {arr.dtype}")
        if arr.shape != (m,):
            raise InputError(f"{path.name}: property {name!r} must have shape [{m}], got {list(arr.shape)}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise InputError(f"{path.name}: property {name!r} has non-finite values")
    data = np.empty(m, dtype=points_dtype(props))
    data["x"], data["y"], data["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    data["red"], data["green"], data["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    for name, arr in props.items():
        data[name] = arr
    element = PlyElement.describe(data, "vertex")
    ply = PlyData([element], text=False, byte_order="<", comments=list(comments or []))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            ply.write(f)
            f.flush()
            os.fsync(f.fileno())
    return path


def read_points_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The vertex properties of a PLY file by name (any PLY with a 'vertex' element)."""
    from plyfile import PlyData

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such PLY file")
    try:
        ply = PlyData.read(str(path))
    except Exception as exc:  # plyfile raises several types on a damaged file
        raise InputError(f"{path}: not a readable PLY file ({type(exc).__name__}: {exc})") from None
    if "vertex" not in [e.name for e in ply.elements]:
        raise InputError(f"{path}: expected a 'vertex' element, found {[e.name for e in ply.elements]}")
    v = ply["vertex"].data
    return {name: np.asarray(v[name]) for name in v.dtype.names}
