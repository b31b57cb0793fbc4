"""The open3d viewer: its state machine, the offscreen screenshot, the legacy window under xvfb."""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from h2g_points.config import Config
from h2g_points.errors import InputError
from h2g_points.export.palette import group_colors
from h2g_points.export.pipeline import export_work
from h2g_points.export.synthetic import planted_work
from h2g_points.export.viewer import ViewerState, highlight_colors, level_colors, load_cloud


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    root = tmp_path_factory.mktemp("viewer")
    planted_work(root / "work", n=1500, dim=8, scene_dir=root / "scene", seed=3)
    export_work(root / "work", root / "out", Config())
    return root / "out"


def test_cloud_and_state(out):
    cloud = load_cloud(out)
    assert cloud.num_levels == 3 and cloud.level_names == ["coarse", "medium", "fine"]
    state = ViewerState(cloud, level=0)
    state.up()
    assert state.level == -1 and (state.colors() == cloud.rgb).all()
    state.up()
    assert state.level == -1
    for k in range(3):
        state.down()
        assert state.level == k
        np.testing.assert_array_equal(state.colors(), group_colors(cloud.labels[:, k]))
    state.down()
    assert state.level == 2
    state.rgb()
    assert state.level == -1 and "RGB" in state.title()
    with pytest.raises(InputError, match="--level"):
        ViewerState(cloud, level=3)


def test_highlight_is_nested_shells(out):
    cloud = load_cloud(out)
    p = 10
    col = highlight_colors(cloud, 2, p).astype(int).sum(axis=1)
    base = level_colors(cloud, 2).astype(int).sum(axis=1)
    lab = cloud.labels
    same = [lab[:, k] == lab[p, k] for k in range(3)]
    shells = [~same[0], same[0] & ~same[1], same[1] & ~same[2], same[2]]
    ratio = [np.median(col[s] / np.maximum(base[s], 1)) for s in shells]
    assert all(s.any() for s in shells)
    assert ratio[0] < ratio[1] < ratio[2] < ratio[3] and ratio[3] > 0.95
    state = ViewerState(cloud, 1)
    state.pick(p)
    text = state.describe_pick()
    assert f"group {lab[p, 0]}" in text and f"group {lab[p, 2]}" in text


def run_view(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "h2g_points", "view", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.slow  # two subprocesses that start open3d's renderer: ~15 s
def test_screenshot_offscreen(out, tmp_path):
    pytest.importorskip("open3d")
    import cv2

    shot = tmp_path / "level1.png"
    # a subprocess: the renderer's engine lives once per process, and a crash must not take pytest down
    r = run_view(out, "--level", "1", "--screenshot", shot, "--size", "320x240")
    assert r.returncode == 0, r.stdout + r.stderr
    img = cv2.imread(str(shot))[..., ::-1]
    assert img.shape == (240, 320, 3)
    painted = (img != 255).any(axis=2)
    assert 0.005 < painted.mean() < 0.9  # the cloud is in view, not filling it
    # the pixels carry the level's group colours (unlit shader, no tone mapping)
    cloud = load_cloud(out)
    palette = np.unique(group_colors(cloud.labels[:, 1]), axis=0).astype(int)
    px = img[painted].astype(int)
    diff = np.abs(px[:, None, :] - palette[None]).max(axis=2)
    exact = diff.min(axis=1) <= 3  # the rest are point edges blended with the background
    assert np.mean(exact) > 0.5
    seen = np.bincount(diff[exact].argmin(axis=1), minlength=len(palette))
    assert (seen >= 5).sum() >= len(palette) - 2  # (nearly) every group of the level is visible
    rgb = tmp_path / "rgb.png"
    r = run_view(out, "--level", "-1", "--screenshot", rgb, "--size", "320x240")
    assert r.returncode == 0, r.stderr
    assert not np.array_equal(cv2.imread(str(rgb)), cv2.imread(str(shot)))


def test_view_errors(out, tmp_path, capsys):
    from h2g_points.cli import main

    def err(*args):
        assert main(["view", *map(str, args)]) == 2
        return capsys.readouterr().err

    assert "run 'h2g-points export" in err(tmp_path, "--screenshot", tmp_path / "a.png")
    assert ".png" in err(out, "--screenshot", tmp_path / "a.jpg")
    assert "WIDTHxHEIGHT" in err(out, "--size", "big", "--screenshot", tmp_path / "a.png")
    assert "--level" in err(out, "--level", "7", "--screenshot", tmp_path / "a.png")
    assert not (tmp_path / "a.png").exists()


def test_window_without_display_says_what_to_do(out, capsys, monkeypatch):
    pytest.importorskip("open3d")
    from h2g_points.cli import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(out)]) == 2
    msg = capsys.readouterr().err
    assert "no display" in msg and "--screenshot" in msg and "xvfb-run" in msg


def test_without_open3d_names_the_extra(out):
    code = textwrap.dedent(
        f"""
        import sys
        sys.modules["open3d"] = None  # as if not installed
        from h2g_points.cli import main
        sys.exit(main(["view", {str(out)!r}]))
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "h2g-points[viewer]" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="xvfb-run is not installed")
def test_interactive_window_under_xvfb(out):
    pytest.importorskip("open3d")
    code = textwrap.dedent(
        f"""
        from h2g_points.export.viewer import interactive
        s = interactive({str(out)!r}, 0, script=["down", "down", "down", "up", "pick:5", "rgb"])
        print("STATE", s.level, s.picked)
        """
    )
    r = subprocess.run(
        ["xvfb-run", "-a", sys.executable, "-c", code], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "STATE -1 5" in r.stdout
    assert "level 2 (fine)" in r.stderr
