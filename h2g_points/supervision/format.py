"""The supervision of one image (:class:`ImageSupervision`) and its file ``WORK/supervision/<stem>.npz``:

leaf_labels int32 [H, W]   view size; -1 unlabeled; leaves 0..L-1
parents     int32 [L + I]  leaves first, then internal nodes; -1 at roots
roots       int32 [L]      root node of every leaf
depths      int32 [L + I]  root = 0
heights     float32 [L + I]
settings    JSON text of the settings that made the file; settings_hash their hash
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from h2g_points.errors import InputError
from h2g_points.trees import ParentTree
from h2g_points.utils.io import atomic_savez, read_npz


@dataclass
class ImageSupervision:
    """The supervision of one image (see the module docstring for the arrays)."""

    leaf_labels: np.ndarray
    parents: np.ndarray
    roots: np.ndarray
    depths: np.ndarray
    heights: np.ndarray | None = None
    settings: dict = field(default_factory=dict)
    settings_hash: str = ""
    stats: dict = field(default_factory=dict)

    @property
    def n_leaves(self) -> int:
        return int(self.roots.shape[0])

    @property
    def n_nodes(self) -> int:
        return int(self.parents.shape[0])

    @property
    def tree(self) -> ParentTree:
        """The forest over the leaves (checked: a parent out of range or a cycle is an InputError)."""
        return ParentTree(self.parents, self.n_leaves)

    def ancestors(self, leaf: int) -> list[int]:
        """The leaf-to-root chain (leaf, parent, ..., root)."""
        out = [int(leaf)]
        while self.parents[out[-1]] >= 0:
            out.append(int(self.parents[out[-1]]))
        return out

    def save(self, path: str | os.PathLike) -> Path:
        return atomic_savez(
            path,
            leaf_labels=self.leaf_labels.astype(np.int32),
            parents=self.parents.astype(np.int32),
            roots=self.roots.astype(np.int32),
            depths=self.depths.astype(np.int32),
            heights=(self.heights if self.heights is not None else np.zeros(self.n_nodes)).astype(np.float32),
            settings=np.array(json.dumps(self.settings, sort_keys=True)),
            settings_hash=np.array(self.settings_hash),
            stats=np.array(json.dumps(self.stats, sort_keys=True)),
        )


def _json_field(arrays: dict, name: str, path: Path) -> dict:
    if name not in arrays:
        return {}
    try:
        return json.loads(str(arrays[name]))
    except ValueError:
        raise InputError(
            f"{path}: damaged supervision file ('{name}' is not JSON); run 'h2g-points supervise' again"
        ) from None


def load_supervision(path: str | os.PathLike) -> ImageSupervision:
    """Read ``WORK/supervision/<stem>.npz``; a malformed file is an InputError naming it."""
    path = Path(path)
    try:
        arrays = read_npz(path)
    except Exception as exc:  # 0 bytes, truncated: EOFError, zipfile.BadZipFile, zlib.error, ...
        msg = f"{type(exc).__name__}: {exc}".splitlines()[0]
        raise InputError(
            f"{path}: not a readable supervision file ({msg}); run 'h2g-points supervise' again to rebuild it"
        ) from None
    need = ("leaf_labels", "parents", "roots", "depths")
    missing = [k for k in need if k not in arrays]
    if missing:
        raise InputError(f"{path}: expected arrays {', '.join(need)}, missing {', '.join(missing)}")
    sup = ImageSupervision(
        leaf_labels=arrays["leaf_labels"].astype(np.int32),
        parents=arrays["parents"].astype(np.int32),
        roots=arrays["roots"].astype(np.int32),
        depths=arrays["depths"].astype(np.int32),
        heights=arrays["heights"].astype(np.float32) if "heights" in arrays else None,
        settings=_json_field(arrays, "settings", path),
        settings_hash=str(arrays["settings_hash"]) if "settings_hash" in arrays else "",
        stats=_json_field(arrays, "stats", path),
    )
    L, N = sup.n_leaves, sup.n_nodes
    if sup.leaf_labels.ndim != 2 or N < L or sup.depths.shape != (N,):
        raise InputError(
            f"{path}: inconsistent supervision (leaf_labels {sup.leaf_labels.shape}, parents [{N}], "
            f"roots [{L}], depths {sup.depths.shape})"
        )
    if sup.leaf_labels.size and (sup.leaf_labels.max() >= L or sup.leaf_labels.min() < -1):
        raise InputError(f"{path}: leaf_labels outside -1..{L - 1}")
    return sup
