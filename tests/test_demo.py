"""The main job (issue 8): ``h2g-points demo --quick`` end to end, as a user runs it (what CI runs)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "out"
    env = dict(os.environ, H2G_PROGRESS="0")
    r = subprocess.run(
        [sys.executable, "-m", "h2g_points", "demo", "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def test_demo_writes_the_report_and_the_files(demo):
    report = (demo / "report.md").read_text()
    assert "## Timings" in report and "3D Completeness" in report and "Group recall" in report
    for name in ("points_levels.ply", "level_0.ply", "hierarchy.json", "features.npz"):
        assert (demo / "export" / name).stat().st_size > 0, name
    pictures = sorted(p.name for p in (demo / "report").glob("*.png"))
    assert any(p.startswith("viewer_level_") for p in pictures), pictures
    assert sum(p.startswith("frame_") for p in pictures) >= 3, pictures
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert len(links) >= 6 and all((demo / link).exists() for link in links), links
    # the viewer's pictures need no GPU: the CPU rasteriser draws solid surfaces (the room fills them)
    import cv2

    assert "Drawn by the CPU splat rasteriser" in report
    for k in range(3):
        img = cv2.imread(str(demo / "report" / f"viewer_level_{k}.png"))
        assert img.shape == (600, 800, 3) and (img != 255).any(axis=2).mean() > 0.9  # measured 0.999


def test_demo_levels_are_nested_and_learned(demo):
    from plyfile import PlyData

    v = PlyData.read(str(demo / "export" / "points_levels.ply"))["vertex"]
    levels = sorted(n for n in v.data.dtype.names if n.startswith("level_"))
    assert len(levels) >= 3
    labels = np.stack([np.asarray(v[n]) for n in levels], 1)
    for k in range(len(levels) - 1):  # every finer group lies inside one coarser group
        fine, coarse = labels[:, k + 1], labels[:, k]
        ok = fine >= 0
        pairs = np.unique(np.stack([fine[ok], coarse[ok]], 1), axis=0)
        assert len(np.unique(pairs[:, 0])) == len(pairs)
    assert len(np.unique(labels[:, -1][labels[:, -1] >= 0])) >= 3  # more than one group at the finest level
    m = json.loads((demo / "metrics.json").read_text())
    # a floor well below what the quick demo measures: the test fails if the pipeline stops learning
    assert m["completeness"]["view_wise_mean"] > 0.25, m["completeness"]
    meta = json.loads((demo / "work" / "meta.json").read_text())
    assert meta["timings"]["grouping_s"] > 0
