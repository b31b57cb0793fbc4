"""Deliberate file writing: everything goes to a temporary name in the same folder and is renamed
into place, so a crash never leaves half a file under the final name."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


def _tmp_name(path: Path) -> Path:
    # keep the suffix so that writers which infer the format from it (cv2, plyfile) still work
    return path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it to ``path`` if the block succeeds.

    On an exception the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def _json_default(obj: Any):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=indent, default=_json_default) + "\n")


def atomic_savez(path: str | os.PathLike, compressed: bool = True, **arrays: Any) -> Path:
    """``np.savez(_compressed)`` written atomically (the file name keeps its ``.npz``)."""
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def atomic_write_image(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write an image with OpenCV (uint8 RGB/gray, or uint16 gray for label maps) atomically.

    ``image`` is RGB for 3-channel input (converted to OpenCV's BGR here).
    """
    import cv2

    path = Path(path)
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[..., ::-1]
    ok, data = cv2.imencode(path.suffix or ".png", np.ascontiguousarray(img))
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode an image of shape {img.shape} and dtype {img.dtype}")
    return atomic_write_bytes(path, data.tobytes())


def settings_hash(settings: Any) -> str:
    """A short stable hash of JSON-serialisable settings (used to decide whether a cache is valid)."""
    blob = json.dumps(settings, sort_keys=True, default=_json_default).encode("utf-8")
    return hashlib.sha256(blob).hexdigest()[:16]
