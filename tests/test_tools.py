"""The scripts under tools/ use the package's public API only and run as ``python -m tools.NAME``."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

TOOLS = Path(__file__).resolve().parent.parent / "tools"


def test_tools_import_no_private_names_and_touch_no_sys_path():
    bad = []
    for path in sorted(TOOLS.glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("h2g_points"):
                names = [node.module, *(a.name for a in node.names)]
                bad += [f"{path.name}: {n}" for n in names if any(p.startswith("_") for p in n.split("."))]
            if isinstance(node, ast.Attribute) and node.attr == "path":
                if isinstance(node.value, ast.Name) and node.value.id == "sys":
                    bad.append(f"{path.name}: sys.path")
    assert not bad, bad
    assert len(list(TOOLS.glob("*.py"))) > 10


TUMBLER = Path(__file__).resolve().parents[2] / "shared" / "data" / "tumbler"


@pytest.mark.skipif(not (TUMBLER / "sparse" / "0").exists(), reason="needs ../shared/data/tumbler")
def test_phone_scene_scales_photos_and_cameras(tmp_path):
    """bench_pipeline's large-photo scene: the chosen photos and their cameras scaled alike, the
    left-out photos skipped by scene.skip_missing, a half-made scene made again."""
    from h2g_points.config import Config
    from h2g_points.scene import load_scene
    from tools.bench_pipeline import make_phone_scene

    (tmp_path / "phone_scene.partial" / "images").mkdir(parents=True)  # a crash mid-way
    scene_dir = make_phone_scene(tmp_path, photos=3, scale=1.5)
    assert not (tmp_path / "phone_scene.partial").exists() and (scene_dir / "done").exists()
    assert sorted(p.name for p in (scene_dir / "images").iterdir()) == ["1.jpg", "40.jpg", "80.jpg"]
    cfg = Config()
    cfg.scene.skip_missing = True
    cfg.scene.work_side = 0
    small = {v.name: v for v in load_scene(TUMBLER, cfg.scene).views}
    big = load_scene(scene_dir, cfg.scene).views
    assert [v.name for v in big] == ["1.jpg", "40.jpg", "80.jpg"]
    for v in big:
        s = small[v.name]
        assert (v.width, v.height) == (1200, 900) and v.image.shape == (900, 1200, 3)
        np.testing.assert_allclose(v.K[:2], s.K[:2] * 1.5, rtol=1e-6)
    assert make_phone_scene(tmp_path, photos=3, scale=1.5) == scene_dir  # made once
