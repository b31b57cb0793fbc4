"""Shared fixtures. The real tumbler scene is read from ../shared when it is there."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import h2g_points  # noqa: F401  (its OpenMP defaults, before any test module imports torch)

os.environ.setdefault("H2G_PROGRESS", "0")

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
TUMBLER = SHARED / "data" / "tumbler"


@pytest.fixture(scope="session")
def tumbler_dir() -> Path:
    if not (TUMBLER / "sparse" / "0").exists():
        pytest.skip(f"the tumbler scene is not at {TUMBLER}")
    return TUMBLER


@pytest.fixture
def one_thread():
    """Tiny tensors: one torch thread avoids OpenMP contention on a busy machine (restored after)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
