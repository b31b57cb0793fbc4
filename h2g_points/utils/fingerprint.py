"""What a stage's result depends on, kept beside the result: a :class:`Fingerprint` of the settings
(a flat ``{"colour.iterations": 3000, ...}`` map) and of the inputs (ids of the files it read).

A stage stores its fingerprint in its checkpoints and outputs; a rerun compares the fingerprint it
would make now with the stored one: equal, the stage continues or is reused; different,
:meth:`Fingerprint.changes` names what changed (``colour.densify: true -> false``, ``input splats``)
for the one log line, or for the error under ``--resume``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from h2g_points.utils.io import settings_hash


def flatten(data: Any, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists stay values)."""
    if not isinstance(data, dict):
        return {prefix: data} if prefix else {"": data}
    out: dict = {}
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict) and v:
            out.update(flatten(v, key))
        else:
            out[key] = v
    return out


def _show(v: Any) -> str:
    text = json.dumps(v, default=str)
    return text if len(text) <= 40 else text[:37] + "..."


@dataclass
class Fingerprint:
    """Settings (flat dotted keys) and input ids of one stage."""

    stage: str
    settings: dict = field(default_factory=dict)
    inputs: dict = field(default_factory=dict)

    @property
    def hash(self) -> str:
        return settings_hash({"settings": self.settings, "inputs": self.inputs})

    def to_dict(self) -> dict:
        return {"stage": self.stage, "settings": self.settings, "inputs": self.inputs, "hash": self.hash}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, default=str)

    @staticmethod
    def from_dict(data: Any) -> Fingerprint | None:
        """The fingerprint stored as :meth:`to_dict` (or its JSON text); None if there is none."""
        if isinstance(data, np.ndarray):
            data = str(data)
        if isinstance(data, (str, bytes)):
            try:
                data = json.loads(data)
            except ValueError:
                return None
        if not isinstance(data, dict) or not isinstance(data.get("settings"), dict):
            return None
        return Fingerprint(str(data.get("stage", "")), dict(data["settings"]), dict(data.get("inputs") or {}))

    def same(self, other: Fingerprint | None) -> bool:
        # the hash goes through JSON: a stored copy (tuples as lists, ...) equals a fresh one
        return other is not None and self.hash == other.hash

    def changes(self, old: Fingerprint | None, limit: int = 3) -> str:
        """What differs from ``old``, as text for a log line: settings with old and new values first,
        then the inputs that changed."""
        if old is None:
            return "the stored run has no fingerprint (made by an older version)"
        now = json.loads(json.dumps(self.settings, default=str))
        was = json.loads(json.dumps(old.settings, default=str))
        items = []
        for key in sorted(set(now) | set(was)):
            if now.get(key, "<unset>") != was.get(key, "<unset>"):
                items.append(f"{key} {_show(was.get(key, '<unset>'))} -> {_show(now.get(key, '<unset>'))}")
        ins_now = json.loads(json.dumps(self.inputs, default=str))
        ins_was = json.loads(json.dumps(old.inputs, default=str))
        for key in sorted(set(ins_now) | set(ins_was)):
            if ins_now.get(key) != ins_was.get(key):
                items.append(f"input {key} changed")
        if not items:
            return "nothing that can be named changed"
        more = f" and {len(items) - limit} more" if len(items) > limit else ""
        return ", ".join(items[:limit]) + more


def _files_id(paths) -> str:
    """A hash of the files' absolute paths, sizes and times: the same files however the path was
    spelled (relative, with '..', through a link), so that a rerun from another folder reuses them."""
    rows = []
    for p in paths:
        name = str(Path(p).resolve())
        try:
            st = Path(p).stat()
            rows.append([name, st.st_size, st.st_mtime_ns])
        except OSError:
            rows.append([name, None, None])
    return settings_hash(rows)


def scene_inputs(scene) -> dict:
    """Ids of a loaded scene's files: its folder, its model files and its photos."""
    sparse = Path(scene.sparse_dir)
    model = sorted(p for p in sparse.iterdir() if p.is_file()) if sparse.is_dir() else []
    return {
        "scene": str(Path(scene.root).resolve()),
        "model": _files_id(model),
        "images": _files_id([v.path for v in scene.views]),
    }
