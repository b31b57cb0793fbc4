"""The viewer: its state machine and keys, the CPU splat pictures (screenshots, turntables), open3d's
import (libusb preload, one-line errors), its offscreen screenshot and the legacy window under xvfb."""

from __future__ import annotations

import io
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from h2g_points.config import Config
from h2g_points.errors import InputError
from h2g_points.export import splat_pictures as sp
from h2g_points.export.palette import group_colors
from h2g_points.export.pipeline import export_work
from h2g_points.export.synthetic import planted_features, planted_work
from h2g_points.export.viewer import (
    ViewerState,
    highlight_colors,
    level_colors,
    load_cloud,
    print_group_path,
    take_screenshot,
)

N, DIM, SEED = 1500, 8, 3


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    root = tmp_path_factory.mktemp("viewer")
    planted_work(root / "work", n=N, dim=DIM, scene_dir=root / "scene", seed=SEED)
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


def test_group_path_key_prints_the_branch_from_the_root(out):
    import json

    from h2g_points.layout import OutDir

    cloud = load_cloud(out)
    nodes = json.loads(OutDir(out).hierarchy_json.read_text())["nodes"]
    state = ViewerState(cloud, 2, out=out)
    assert "no point picked" in print_group_path(state, file=io.StringIO())
    p = 10
    state.pick(p)
    buf = io.StringIO()
    text = print_group_path(state, file=buf)
    assert buf.getvalue().strip() == text
    lines = text.splitlines()
    assert lines[0].startswith(f"point {p} (splat {cloud.splat_index[p]})")
    assert "root" in lines[1] and f"group 0: {N} splats" in lines[1]
    ids = [int(line.split("group ")[1].split(":")[0]) for line in lines[1:]]
    for parent, child in zip(ids, ids[1:]):  # a branch: each node is the next one's parent
        assert nodes[child]["parent"] == parent
    for k, name in enumerate(cloud.level_names):  # every level's group is on it, with its size
        g = int(cloud.labels[p, k])
        assert any(
            f"level {k} ({name})" in line and f"group {g}: {nodes[g]['size']} splats" in line
            for line in lines
        )
    # without the tree (no OUT): the levels' groups alone
    bare = ViewerState(cloud, 0)
    bare.pick(p)
    assert [f"group {cloud.labels[p, k]}" in line for k, line in enumerate(bare.group_path()[1:])] == [
        True
    ] * 3


# ----------------------------------------------------------------------------------------------
# the CPU splat pictures


def _top_camera(xyz: np.ndarray, width: int, height: int) -> sp.PictureCamera:
    """Looking straight down (-z) at the planted cloud, which fills most of the picture."""
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    centre = (lo + hi) / 2
    dist = 20.0
    f = 0.85 * min(width / (hi[0] - lo[0]), height / (hi[1] - lo[1])) * dist
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    return sp.look_at(centre + [0, 0, dist], centre, [0, 1, 0], K, width, height)


def _project(cam: sp.PictureCamera, xyz: np.ndarray) -> np.ndarray:
    p = xyz @ cam.cam_from_world[:3, :3].T + cam.cam_from_world[:3, 3]
    uv = p @ cam.K.T
    return uv[:, :2] / uv[:, 2:]


def test_splat_picture_paints_each_group_in_its_colour(out):
    cloud = load_cloud(out)
    scene = sp.load_splat_scene(out, cloud)
    cam = _top_camera(scene.means, 640, 480)
    frame = sp.render_frame(scene, cam)
    # splats, not single pixels: the spheres look solid (1500 pixels would be 0.5 % of the picture)
    assert 0.02 < frame.foreground.mean() < 0.2
    # the top cap of every planted column (the upper fine sphere) is seen from above: the pixel where
    # its centre lands carries the cap's group colour at every level (shaded, never another hue)
    gt = planted_features(N, DIM, seed=SEED)
    medium = gt.labels[cloud.splat_index[scene.keep], 1]
    xyz = scene.means
    checked = 0
    for level in range(3):
        img = sp.draw_picture(scene, cam, level, frame=frame, legend=False)
        for m in np.unique(medium[medium >= 0]):
            cap = (medium == m) & (xyz[:, 2] > 0.45)
            labels, counts = np.unique(scene.labels[cap, level], return_counts=True)
            group = labels[np.argmax(counts)]
            x, y = _project(cam, xyz[cap].mean(axis=0)[None])[0].astype(int)
            window = (slice(y - 3, y + 4), slice(x - 3, x + 4))  # the caps have holes: 7 x 7 pixels
            seen = frame.labels[window][..., level]
            ids, n = np.unique(seen[seen >= 0], return_counts=True)
            assert ids[np.argmax(n)] == group, (level, m, ids, n, group)
            pixels = img[window][seen == group].astype(float)
            want = group_colors(np.array([group]))[0].astype(float)
            cos = pixels @ want / (np.linalg.norm(pixels, axis=1) * np.linalg.norm(want))
            ratio = np.linalg.norm(pixels, axis=1) / np.linalg.norm(want)
            inside = ratio > sp.OUTLINE + 0.05  # not the outlines of holes
            assert inside.sum() >= 10 and (cos[inside] > 0.995).all(), (level, m, pixels, want)
            assert (sp.AMBIENT - 0.05 < ratio[inside]).mean() > 0.9 and (ratio <= 1.0 + 1e-6).all()
            checked += 1
    assert checked == 27
    # groups next to each other are outlined; the background stays white
    img = sp.draw_picture(scene, cam, 2, frame=frame, legend=False)
    edges = sp.boundaries(frame.labels[..., 2], frame.foreground)
    assert edges.any() and (img[edges].max(axis=1) <= 255 * sp.OUTLINE + 1).all()
    assert (img[~frame.foreground] == 255).all()
    # the legend: drawn at the top left only, and it changes with the level
    with_legend = sp.draw_picture(scene, cam, 2, frame=frame)
    changed = (with_legend != img).any(axis=2)
    ys, xs = np.nonzero(changed)
    assert changed.any() and ys.max() < 480 * 0.6 and xs.max() < 640 * 0.5
    assert not np.array_equal(sp.draw_picture(scene, cam, 0, frame=frame)[changed], with_legend[changed])


def test_legend_names_the_level_and_counts_the_groups(out):
    cloud = load_cloud(out)
    labels = cloud.labels
    in_view = labels[:100, 1]
    title, lines, swatches = sp.legend_for(
        in_view, 1, cloud.level_names, labels, cloud.sizes, "3 floaters hidden"
    )
    n_groups = len(np.unique(labels[:, 1][labels[:, 1] >= 0]))
    n_seen = len(np.unique(in_view[in_view >= 0]))
    assert title == "level 1 (medium)"
    assert lines == [f"{n_groups} groups at this level, {n_seen} in view", "3 floaters hidden"]
    ids, counts = np.unique(in_view[in_view >= 0], return_counts=True)
    top = int(ids[np.argmax(counts)])
    assert swatches[0] == (
        tuple(int(v) for v in group_colors(np.array([top]))[0]),
        f"group {top}: {cloud.sizes[top]} splats",
    )


def test_floaters_are_hidden_unless_asked(out):
    cloud = load_cloud(out)
    gt = planted_features(N, DIM, seed=SEED)
    noise = gt.labels[cloud.splat_index, 0] < 0  # 2 % of the splats, strewn through the bounding box
    scene = sp.load_splat_scene(out, cloud)
    hidden = np.ones(len(cloud.xyz), bool)
    hidden[scene.keep] = False
    assert scene.views == [] and "nearest splats" in scene.floater_rule  # no cameras: the outlier test
    assert hidden[noise].mean() > 0.8 and hidden[~noise].mean() < 0.01  # measured: 28 / 30 and 4 / 1470
    assert scene.hidden == hidden.sum() and scene.total == len(cloud.xyz)
    everything = sp.load_splat_scene(out, cloud, show_floaters=True)
    assert everything.hidden == 0 and len(everything.keep) == len(cloud.xyz)


def test_view_weights_hide_what_no_camera_sees(out):
    cloud = load_cloud(out)
    scene = sp.load_splat_scene(out, cloud, show_floaters=True)
    x = scene.means[:, 0]
    left = x < 0.5  # the first coarse group (x = 0 +- 0.15) is out of the camera's picture
    cam = _top_camera(scene.means[x > 2.5], 160, 120)
    assert (_project(cam, scene.means[left])[:, 0] < -40).all()
    best = sp.view_weights(scene.splats, [cam])
    assert (best[left] == 0).all()
    seen = ~left & (scene.means[:, 2] > 0.45) & (_project(cam, scene.means)[:, 0] > 10)  # caps facing it
    assert np.median(best[seen]) > 0.3 and (best[seen] >= sp.MIN_VIEW_WEIGHT).mean() > 0.9
    hide, rule = sp.floaters(scene.splats, [cam])
    assert hide[left].all() and "training view" in rule


def test_orbit_cameras_circle_the_cloud(out):
    cloud = load_cloud(out)
    scene = sp.load_splat_scene(out, cloud)
    cams = sp.orbit_cameras(scene, 8, 160, 120)
    centres = np.array([c.centre for c in cams])
    mid = np.median(scene.means, axis=0)
    dist = np.linalg.norm(centres - mid, axis=1)
    assert np.ptp(dist) < 1e-6 * dist.max()  # on a circle (with a constant height) about the centre
    for cam in cams:  # every frame sees the whole cloud, in front of the camera
        depth = scene.means @ cam.cam_from_world[2, :3] + cam.cam_from_world[2, 3]
        uv = _project(cam, scene.means)
        assert (depth > 0).all() and (uv >= 0).all() and (uv[:, 0] < 160).all() and (uv[:, 1] < 120).all()


def test_turntable_from_the_cli(out, tmp_path, capsys):
    from h2g_points.cli import main

    folder = tmp_path / "spin"
    assert (
        main(
            [
                "view",
                str(out),
                "--turntable",
                str(folder),
                "--frames",
                "3",
                "--size",
                "160x120",
                "--level",
                "1",
            ]
        )
        == 0
    )
    io_ = capsys.readouterr()
    assert "wrote 3 frames" in io_.out and "renderer: CPU splat rasteriser" in io_.err
    import cv2

    frames = [cv2.imread(str(folder / f"frame_{i:03d}.png")) for i in range(3)]
    assert sorted(p.name for p in folder.iterdir()) == ["frame_000.png", "frame_001.png", "frame_002.png"]
    assert all(f.shape == (120, 160, 3) for f in frames)
    assert all(0.03 < (f != 255).any(axis=2).mean() < 0.9 for f in frames)
    assert not np.array_equal(frames[0], frames[1]) and not np.array_equal(frames[1], frames[2])


def test_screenshot_by_default_draws_splats(out, tmp_path, capsys):
    import cv2

    shot = tmp_path / "level1.png"
    take_screenshot(out, shot, level=1, size=(320, 240))
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "renderer: CPU splat rasteriser" in err and "floaters" in err
    img = cv2.imread(str(shot))[..., ::-1]
    assert img.shape == (240, 320, 3)
    # the legend's box is at the top left; the cloud's pixels carry level 1's hues
    cloud = load_cloud(out)
    palette = np.unique(group_colors(cloud.labels[:, 1]), axis=0).astype(float)
    body = img[150:, :].reshape(-1, 3).astype(float)  # the legend stays within 60 % of the height
    body = body[(body != 255).any(axis=1) & (body.max(axis=1) > 100)]  # not background, not outlines
    cos = (body / np.linalg.norm(body, axis=1, keepdims=True)) @ (
        palette / np.linalg.norm(palette, axis=1, keepdims=True)
    ).T
    assert len(body) > 500 and np.mean(cos.max(axis=1) > 0.995) > 0.9


def test_view_errors(out, tmp_path, capsys):
    from h2g_points.cli import main

    def err(*args):
        assert main(["view", *map(str, args)]) == 2
        msg = capsys.readouterr().err
        assert msg.count("\n") == 1 and "Traceback" not in msg
        return msg

    assert "run 'h2g-points export" in err(tmp_path, "--screenshot", tmp_path / "a.png")
    assert ".png" in err(out, "--screenshot", tmp_path / "a.jpg")
    assert "WIDTHxHEIGHT" in err(out, "--size", "big", "--screenshot", tmp_path / "a.png")
    assert "--level" in err(out, "--level", "7", "--screenshot", tmp_path / "a.png")
    assert "--frames" in err(out, "--turntable", tmp_path / "t", "--frames", "0")
    assert "--level" in err(out, "--turntable", tmp_path / "t", "--level", "5")
    assert "one of them" in err(out, "--turntable", tmp_path / "t", "--screenshot", tmp_path / "a.png")
    (tmp_path / "file").write_text("x")
    assert "expected a folder" in err(out, "--turntable", tmp_path / "file", "--frames", "1")
    assert not (tmp_path / "a.png").exists() and not (tmp_path / "t").exists()


# ----------------------------------------------------------------------------------------------
# open3d: the import, its errors, the offscreen renderer and the window


def test_libusb_preload_loads_the_pip_copy():
    pytest.importorskip("libusb_package")
    code = textwrap.dedent(
        """
        import ctypes, sys
        from h2g_points.export import open3d_import as oi

        real = oi._load
        def load(name, mode=ctypes.DEFAULT_MODE):  # as on a machine without Debian's libusb-1.0-0
            if name == oi.LIBUSB_SONAME:
                raise OSError(name + ": cannot open shared object file: No such file or directory")
            return real(name, mode)
        oi._load = load
        path = oi.preload_libusb()
        maps = open("/proc/self/maps").read()
        print("PATH", path, path in maps, oi.preload_libusb() == path)
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    words = r.stdout.split()
    assert words[0] == "PATH" and words[1].endswith("libusb-1.0.so") and words[2:] == ["True", "True"]


def test_libusb_preload_leaves_a_system_library_alone():
    from h2g_points.export import open3d_import as oi

    try:
        oi._load(oi.LIBUSB_SONAME)
    except OSError:
        pytest.skip("no system libusb-1.0.so.0 here")
    if oi._preloaded:
        pytest.skip("this process preloaded the pip copy already")
    assert oi.preload_libusb() is None


@pytest.mark.parametrize(
    "message, names",
    [
        (
            "libGL.so.1: cannot open shared object file: No such file or directory",
            ["libGL.so.1", "apt-get install libgl1"],
        ),
        (
            "libusb-1.0.so.0: cannot open shared object file: No such file or directory",
            ["libusb-1.0.so.0", "pip install libusb-package", "libusb-1.0-0"],
        ),
        ("libfoo.so.3: cannot open shared object file", ["libfoo.so.3", "apt-file search libfoo.so.3"]),
    ],
)
def test_open3d_that_cannot_load_names_the_library(out, monkeypatch, capsys, message, names):
    from h2g_points.cli import main
    from h2g_points.export import open3d_import

    def broken():
        raise ImportError(message + "\n(more lines that the user need not see)")

    monkeypatch.setattr(open3d_import, "_import", broken)
    assert main(["view", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "open3d is installed but cannot be imported" in err and "h2g-points[viewer]" not in err
    for name in names:
        assert name in err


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


def test_open3d_screenshot_without_vulkan_falls_back_to_splats(out, tmp_path, monkeypatch, capsys):
    o3d = pytest.importorskip("open3d")
    from h2g_points.export import viewer

    def no_vulkan(*args, **kwargs):  # what OffscreenRenderer raises without libvulkan1
        raise RuntimeError("Failed to load vulkan library!")

    monkeypatch.setattr(viewer, "_offscreen_failure", [])
    monkeypatch.setattr(o3d.visualization.rendering, "OffscreenRenderer", no_vulkan)
    shot = tmp_path / "a.png"
    take_screenshot(out, shot, level=0, size=(160, 120), renderer="open3d")
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "renderer: CPU splat rasteriser" in err and "Failed to load vulkan library!" in err
    assert shot.stat().st_size > 0
    # an open3d that does not import at all: the same fallback, naming the cause
    from h2g_points.export import open3d_import

    def broken():
        raise ImportError("libEGL.so.1: cannot open shared object file: No such file or directory")

    monkeypatch.setattr(viewer, "_offscreen_failure", [])
    monkeypatch.setattr(open3d_import, "_import", broken)
    take_screenshot(out, shot, level=0, size=(160, 120), renderer="open3d")
    err = capsys.readouterr().err
    assert "renderer: CPU splat rasteriser" in err and "libEGL.so.1" in err and "libegl1" in err


def run_view(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "h2g_points", "view", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.slow  # two subprocesses that start open3d's renderer: ~15 s
def test_screenshot_offscreen_with_open3d(out, tmp_path):
    pytest.importorskip("open3d")
    import cv2

    shot = tmp_path / "level1.png"
    # a subprocess: the renderer's engine lives once per process, and a crash must not take pytest down
    r = run_view(out, "--level", "1", "--screenshot", shot, "--size", "320x240", "--renderer", "open3d")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "renderer: open3d OffscreenRenderer" in r.stderr
    img = cv2.imread(str(shot))[..., ::-1]
    assert img.shape == (240, 320, 3)
    body = img[120:]  # below the legend
    painted = (body != 255).any(axis=2)
    assert 0.005 < painted.mean() < 0.9  # the cloud is in view, not filling it
    # the pixels carry the level's group colours (unlit shader, no tone mapping)
    cloud = load_cloud(out)
    palette = np.unique(group_colors(cloud.labels[:, 1]), axis=0).astype(int)
    px = body[painted].astype(int)
    diff = np.abs(px[:, None, :] - palette[None]).max(axis=2)
    exact = diff.min(axis=1) <= 3  # the rest are outlines and point edges blended with the background
    assert np.mean(exact) > 0.4  # measured 0.47 (3-pixel points, outlines between groups)
    seen = np.bincount(diff[exact].argmin(axis=1), minlength=len(palette))
    assert (seen >= 5).sum() >= len(palette) - 4  # (nearly) every group of the level is visible
    rgb = tmp_path / "rgb.png"
    r = run_view(out, "--level", "-1", "--screenshot", rgb, "--size", "320x240", "--renderer", "open3d")
    assert r.returncode == 0, r.stderr
    assert not np.array_equal(cv2.imread(str(rgb)), cv2.imread(str(shot)))


def test_window_without_display_says_what_to_do(out, capsys, monkeypatch):
    pytest.importorskip("open3d")
    from h2g_points.cli import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(out)]) == 2
    msg = capsys.readouterr().err
    assert "no display" in msg and "--screenshot" in msg and "--turntable" in msg and "xvfb-run" in msg


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="xvfb-run is not installed")
def test_interactive_window_under_xvfb(out):
    pytest.importorskip("open3d")
    code = textwrap.dedent(
        f"""
        from h2g_points.export.viewer import interactive
        s = interactive({str(out)!r}, 0, script=["down", "down", "down", "up", "pick:5", "path", "rgb"])
        print("STATE", s.level, s.picked)
        """
    )
    r = subprocess.run(
        ["xvfb-run", "-a", sys.executable, "-c", code], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "STATE -1 5" in r.stdout
    assert "level 2 (fine)" in r.stderr
    assert "point 5 (splat 5): its groups from the root" in r.stdout and f"group 0: {N} splats" in r.stdout
