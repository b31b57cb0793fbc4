"""Checkpoints written atomically and read with a clear error when damaged."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from h2g_points.errors import InputError
from h2g_points.utils.io import atomic_torch_save


def save_checkpoint(path: str | os.PathLike, state: dict) -> Path:
    return atomic_torch_save(path, state)


def load_checkpoint(path: str | os.PathLike, kind: str) -> dict:
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no {kind} checkpoint to resume from")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # truncated zip, pickle errors, ...
        raise InputError(
            f"{path}: damaged {kind} checkpoint ({type(exc).__name__}); delete it or run without --resume"
        ) from None
    if not isinstance(state, dict) or state.get("kind") != kind:
        raise InputError(f"{path}: not a {kind} checkpoint")
    return state
