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


@pytest.fixture(scope="session")
def synth_scene(tmp_path_factory):
    """A small synthetic tabletop (3 views at 160x120, seed 0), made once per session."""
    synth = pytest.importorskip("h2g_points.scene.synth")
    d = tmp_path_factory.mktemp("synth") / "scene"
    synth.make_synthetic_scene(d, preset="tabletop", seed=0, views=3, size=(160, 120))
    return d
