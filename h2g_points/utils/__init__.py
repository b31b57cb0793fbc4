"""Small shared helpers: atomic file writing, progress bars, hashing of settings."""

from h2g_points.utils.io import (
    atomic_path,
    atomic_savez,
    atomic_write_bytes,
    atomic_write_image,
    atomic_write_json,
    atomic_write_text,
    settings_hash,
)
from h2g_points.utils.progress import progress

__all__ = [
    "atomic_path",
    "atomic_savez",
    "atomic_write_bytes",
    "atomic_write_image",
    "atomic_write_json",
    "atomic_write_text",
    "progress",
    "settings_hash",
]
