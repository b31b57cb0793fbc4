"""Reliability (issue 16), the fast part: write failures injected into the atomic writers (ENOSPC,
EACCES), an export that fails while it replaces another, write errors and the validation gaps as
CLI cases (exit code 2, one line, no traceback, nothing left behind), damaged state files.

The kill-and-rerun fault suite on a trained scene is tests/test_faults.py (slow)."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest
from _reliability import leftovers, one_error_line

from h2g_points.errors import InputError
from h2g_points.layout import OutDir, WorkDir
from h2g_points.utils import io as h2g_io


def run_cli(capsys, argv: list[str]) -> tuple[int, str]:
    from h2g_points.cli import main

    capsys.readouterr()
    rc = main([str(a) for a in argv])
    return rc, capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# the atomic writers


def _writers(tmp_path):
    import torch

    from h2g_points.export.ply import write_points_ply

    xyz = np.zeros((3, 3), np.float32)
    rgb = np.zeros((3, 3), np.uint8)
    return {
        "bytes": (tmp_path / "a.bin", lambda p: h2g_io.atomic_write_bytes(p, b"new")),
        "json": (tmp_path / "a.json", lambda p: h2g_io.atomic_write_json(p, {"new": 1})),
        "npz": (tmp_path / "a.npz", lambda p: h2g_io.atomic_savez(p, x=np.arange(3))),
        "image": (tmp_path / "a.png", lambda p: h2g_io.atomic_write_image(p, np.zeros((4, 4, 3), np.uint8))),
        "torch": (tmp_path / "a.pt", lambda p: h2g_io.atomic_torch_save(p, {"x": torch.zeros(2)})),
        "ply": (tmp_path / "a.ply", lambda p: write_points_ply(p, xyz, rgb)),
    }


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES])
@pytest.mark.parametrize("kind", ["bytes", "json", "npz", "image", "torch", "ply"])
def test_write_failures_are_one_line_and_leave_the_old_file(tmp_path, monkeypatch, code, kind):
    path, write = _writers(tmp_path)[kind]
    path.write_bytes(b"old")

    def fail(*args, **kwargs):
        raise OSError(code, os.strerror(code))

    # the PLY writer streams into its temporary file; the others write through _write_file
    monkeypatch.setattr(os, "fsync", fail)
    monkeypatch.setattr(h2g_io, "_write_file", fail)
    with pytest.raises(InputError) as info:
        write(path)
    msg = str(info.value)
    assert "\n" not in msg
    if code == errno.ENOSPC:
        assert msg.startswith(f"{tmp_path}: no space left"), msg
    else:
        assert msg.startswith(f"{path}: cannot write here"), msg
    assert path.read_bytes() == b"old"
    assert leftovers(tmp_path) == []


def test_a_failed_rename_leaves_no_temporary_file(tmp_path, monkeypatch):
    def fail(src, dst):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(InputError, match="cannot write here"):
        h2g_io.atomic_write_json(tmp_path / "x.json", {})
    assert list(tmp_path.iterdir()) == []


def test_check_writable_creates_nothing(tmp_path):
    target = tmp_path / "a" / "b"
    assert h2g_io.check_writable(target) == target
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "file").write_text("x")
    with pytest.raises(
        InputError, match=r"sub: expected an output folder, found a file \(.*file is a file\)"
    ):
        h2g_io.check_writable(tmp_path / "file" / "sub")
    with pytest.raises(InputError, match="cannot create or write"):
        h2g_io.check_writable("/proc/h2g_points_test")


def test_swap_in_replaces_a_folder_whole(tmp_path):
    final = tmp_path / "unit"
    final.mkdir()
    (final / "old.txt").write_text("old")
    new = h2g_io.staging_dir(final)
    (new / "new.txt").write_text("new")
    h2g_io.swap_in(new, final)
    assert sorted(p.name for p in final.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["unit"]


def test_stale_temporary_files_of_dead_processes_are_removed(tmp_path):
    import subprocess
    import sys

    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    pid = int(dead.stdout)
    (tmp_path / f".points.{pid}.tmp.ply").write_text("half")
    (tmp_path / f".mine.{os.getpid()}.tmp.ply").write_text("in use")
    (tmp_path / f".export.new-{pid}.tmp").mkdir()
    assert h2g_io.remove_stale_tmp(tmp_path) == 1
    assert h2g_io.remove_stale_staging(tmp_path / "export") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [f".mine.{os.getpid()}.tmp.ply"]


# ----------------------------------------------------------------------------------------------
# the export as a unit (planted work folders: no training)


@pytest.fixture
def planted(tmp_path):
    from h2g_points.config import load_config
    from h2g_points.export.synthetic import planted_work

    planted_work(tmp_path / "work", n=600, dim=8, scene_dir=tmp_path / "scene", seed=0)
    return tmp_path, load_config(None, ["export.level_rule=eps"])


def test_export_killed_by_a_full_disk_leaves_the_old_export_whole(planted, monkeypatch):
    from h2g_points.export.manifest import read_export_manifest
    from h2g_points.export.pipeline import export_work
    from h2g_points.export.query import load_export

    root, cfg = planted
    out = OutDir(root / "out")
    export_work(root / "work", out, cfg)
    before = {p.name: p.read_bytes() for p in out.export_dir.iterdir()}
    old_id = read_export_manifest(out)["content_id"]
    writes = {"n": 0}
    real = h2g_io.atomic_path

    @contextlib.contextmanager
    def full_after_two(path):
        writes["n"] += 1
        with real(path) as tmp:
            if writes["n"] > 2:  # points_levels.ply and level_0.ply are written, then the disk is full
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            yield tmp

    monkeypatch.setattr("h2g_points.export.ply.atomic_path", full_after_two)
    cfg.export.levels = 2
    with pytest.raises(InputError, match=f"^{out.export_dir}: no space left"):
        export_work(root / "work", out, cfg)
    assert {p.name: p.read_bytes() for p in out.export_dir.iterdir()} == before
    assert read_export_manifest(out)["content_id"] == old_id and load_export(out).num_levels == 3
    assert leftovers(root) == []
    monkeypatch.undo()
    export_work(root / "work", out, cfg)  # a successful export with fewer levels: no stale level_2.ply
    names = sorted(p.name for p in out.export_dir.iterdir())
    assert names == sorted(
        ["config.yaml", "features.npz", "hierarchy.json", "level_0.ply", "level_1.ply", "manifest.json"]
        + ["points_levels.ply"]
    )
    assert load_export(out).num_levels == 2 and leftovers(root) == []


def test_readers_name_the_file_that_does_not_belong(planted, capsys):
    import shutil

    from h2g_points.export.pipeline import export_work
    from h2g_points.export.query import load_export
    from h2g_points.export.viewer import load_cloud

    root, cfg = planted
    a, b = OutDir(root / "a"), OutDir(root / "b")
    export_work(root / "work", a, cfg)
    cfg.export.levels = 2
    export_work(root / "work", b, cfg)
    # a mix: b's cloud and hierarchy beside a's level files and features
    shutil.copyfile(b.points_levels, a.points_levels)
    with pytest.raises(InputError, match="points_levels.ply: .* bytes, .*manifest.json says"):
        load_cloud(a)
    with pytest.raises(InputError, match="points_levels.ply"):
        load_export(a)
    rc, err = run_cli(capsys, ["render-levels", a.root])
    assert rc == 2 and "points_levels.ply" in one_error_line(err)
    # the same size but another export's content id: named by it
    export_work(root / "work", a, load_config_eps(levels=3))
    cid = json.loads(a.export_manifest.read_text())["content_id"]
    a.hierarchy_json.write_text(a.hierarchy_json.read_text().replace(cid, "f" * len(cid)))
    with pytest.raises(InputError, match="hierarchy.json: content id f+, but .* belongs to another export"):
        load_export(a)
    # a stale level file and a missing manifest
    export_work(root / "work", a, load_config_eps(levels=3))
    shutil.copyfile(a.level_ply(2), b.level_ply(2))
    with pytest.raises(InputError, match=r"level_2.ply: not part of the export .*\(2 levels\)"):
        load_export(b)
    b.export_manifest.unlink()
    with pytest.raises(InputError, match="manifest.json: missing"):
        load_cloud(b)
    # run.json naming another export (killed between the swap and run.json)
    export_work(root / "work", b, load_config_eps(levels=2))
    run = json.loads(b.run_json.read_text())
    run["export"] = "0" * 16
    b.run_json.write_text(json.dumps(run))
    with pytest.raises(InputError, match="run.json: names export 0+, .* holds"):
        load_export(b)


def load_config_eps(levels: int):
    from h2g_points.config import load_config

    return load_config(None, ["export.level_rule=eps", f"export.levels={levels}"])


def test_export_refuses_features_trained_on_other_splats(planted):
    from h2g_points.export.pipeline import export_work
    from h2g_points.splats import Splats
    from h2g_points.utils.io import atomic_savez

    root, cfg = planted
    w = WorkDir(root / "work")
    with np.load(w.features_file) as data:
        arrays = dict(data)
    splats = Splats.load(w.splats_file)
    atomic_savez(w.features_file, **arrays, splats_id=np.array(splats.digest()))
    export_work(w, root / "out", cfg)  # the splats it was trained on
    moved = Splats(splats.means + 0.01, splats.quats, splats.scales, splats.opacities, splats.colors)
    moved.save(w.splats_file)
    with pytest.raises(InputError, match="features.npz: trained on other splats"):
        export_work(w, root / "out", cfg)


# ----------------------------------------------------------------------------------------------
# small scenes written by hand (COLMAP text files), for the scene checks


def write_text_scene(
    root: Path,
    names=("a.png", "b.png", "c.png"),
    size=(64, 48),
    image_files: dict | None = None,
    points: int = 30,
) -> Path:
    """A PINHOLE scene: cameras on a circle looking at random points; photos of ``size`` (or the
    sizes in ``image_files``: name -> (w, h); None: no file)."""
    import cv2

    rng = np.random.default_rng(0)
    w, h = size
    (root / "sparse" / "0").mkdir(parents=True, exist_ok=True)
    (root / "images").mkdir(exist_ok=True)
    f = 0.9 * max(w, h)
    (root / "sparse" / "0" / "cameras.txt").write_text(f"1 PINHOLE {w} {h} {f} {f} {w / 2} {h / 2}\n")
    lines = []
    for k, name in enumerate(names):
        ang = 2 * np.pi * k / len(names)
        # camera at (3 cos, 3 sin, 0) looking at the origin: R rows x, y, z (OpenCV), t = -R c
        c = np.array([3 * np.cos(ang), 3 * np.sin(ang), 0.0])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        from scipy.spatial.transform import Rotation

        qx, qy, qz, qw = Rotation.from_matrix(R).as_quat()
        t = -R @ c
        lines.append(f"{k + 1} {qw} {qx} {qy} {qz} {t[0]} {t[1]} {t[2]} 1 {name}")
        lines.append(" ".join(f"{w / 2} {h / 2} {i + 1}" for i in range(points)))
        iw, ih = (image_files or {}).get(name, (w, h)) or (None, None)
        if iw is not None and not name.startswith(("/", "..")):
            (root / "images" / name).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / "images" / name), rng.integers(0, 255, (ih, iw, 3), dtype=np.uint8))
    (root / "sparse" / "0" / "images.txt").write_text("\n".join(lines) + "\n")
    pts = rng.uniform(-0.5, 0.5, (points, 3))
    rows = []
    for i, p in enumerate(pts):  # point i is the i-th 2D point of every image
        track = " ".join(f"{k + 1} {i}" for k in range(len(names)))
        rows.append(f"{i + 1} {p[0]} {p[1]} {p[2]} 128 128 128 0.5 {track}")
    (root / "sparse" / "0" / "points3D.txt").write_text("\n".join(rows) + "\n")
    return root


def to_binary(scene: Path) -> Path:
    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.read_text(str(scene / "sparse" / "0"))
    for f in (scene / "sparse" / "0").iterdir():
        f.unlink()
    rec.write_binary(str(scene / "sparse" / "0"))
    return scene


def test_a_text_scene_loads(tmp_path):
    from h2g_points.scene import load_scene

    scene = load_scene(write_text_scene(tmp_path / "s"))
    assert [v.name for v in scene.views] == ["a.png", "b.png", "c.png"] and len(scene.points) == 30
    assert len(load_scene(to_binary(tmp_path / "s")).points) == 30


def test_non_finite_points_are_an_error_in_bin_and_txt(tmp_path):
    from h2g_points.scene import load_scene

    txt = write_text_scene(tmp_path / "t")
    p = txt / "sparse" / "0" / "points3D.txt"
    rows = p.read_text().splitlines()
    rows[3] = rows[3].replace(rows[3].split()[1], "nan", 1)
    p.write_text("\n".join(rows) + "\n")
    with pytest.raises(InputError, match="points3D.txt:4: expected finite numbers"):
        load_scene(txt)
    binary = to_binary(write_text_scene(tmp_path / "b"))
    data = bytearray((binary / "sparse" / "0" / "points3D.bin").read_bytes())
    struct.pack_into("<d", data, 8 + 8, float("nan"))  # x of the first point
    (binary / "sparse" / "0" / "points3D.bin").write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"points3D.bin: 1 of 30 points have non-finite coordinates"):
        load_scene(binary)


@pytest.mark.parametrize("bad", ["../../outside.png", "/etc/outside.png", "sub/../../outside.png"])
def test_image_names_that_leave_images_are_refused(tmp_path, bad):
    from h2g_points.scene import load_scene

    scene = write_text_scene(tmp_path / "s", names=("a.png", bad, "c.png"))
    (tmp_path / "outside.png").write_bytes((scene / "images" / "a.png").read_bytes())
    with pytest.raises(
        InputError, match=r"images.txt: image 2 .*(relative path inside images|leaves images)"
    ):
        load_scene(scene)


def test_links_out_of_images_are_refused_and_subfolders_kept(tmp_path):
    from h2g_points.scene import load_scene

    scene = write_text_scene(tmp_path / "s", names=("a.png", "sub/b.png", "c.png"))
    assert [v.name for v in load_scene(scene).views] == ["a.png", "c.png", "sub/b.png"]
    outside = tmp_path / "photo.png"
    (scene / "images" / "c.png").rename(outside)
    (scene / "images" / "c.png").symlink_to(outside)
    with pytest.raises(InputError, match=r"image 3 \('c.png'\) leaves images/ \(it resolves to"):
        load_scene(scene)


# ----------------------------------------------------------------------------------------------
# the CLI cases: exit code 2, one line, no traceback, nothing left behind


@pytest.fixture(autouse=True)
def _keep_threads():
    import torch

    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def _garfield(root: Path, **damage) -> Path:
    gt = root / "gt"
    gt.mkdir(parents=True)
    cam = {
        "camera_type": "perspective",
        "render_width": 32,
        "render_height": 24,
        "camera_path": [{"camera_to_world": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 3, 0, 0, 0, 1], "fov": 50}],
    }
    info = {"click_position": damage.get("click", [[5, 5]]), "levels": [0]}
    ann = damage.get(
        "annotations", [{"image_id": 0, "category_id": 0, "segmentation": [[0, 0, 9, 0, 9, 9, 0, 9]]}]
    )
    coco = {"images": [{"id": 0, "width": 32, "height": 24}], "categories": [{"id": 0, "name": "c"}]}
    (gt / "camera_path.json").write_text(json.dumps(cam))
    (gt / "experiment_info.json").write_text(json.dumps(info))
    (gt / "colmap_from_garfield.json").write_text(json.dumps({"colmap_from_garfield": np.eye(4).tolist()}))
    text = json.dumps({**coco, "annotations": ann}).encode()
    (gt / "groundtruth.json").write_bytes(damage.get("raw", text))
    (root / "out").mkdir()
    return gt


def _case_config(tmp_path, key_value: str, expect: str):
    scene = write_text_scene(tmp_path / "scene")
    return ["train", scene, "--work", tmp_path / "w", "--set", key_value], expect, [tmp_path / "w"]


CONFIG_CASES = [
    ("colour.densify_every=0", "colour.densify_every': expected >= 1"),
    ("colour.iterations=0", "colour.iterations': expected >= 1"),
    ("colour.iterations=-5", "colour.iterations': expected >= 1"),
    ("colour.image_scale=0", "colour.image_scale': expected in (0, 1]"),
    ("colour.checkpoint_every=-1", "colour.checkpoint_every': expected >= 0"),
    ("num_threads=-3", "'num_threads': expected 0"),
    ("seed=-1", "'seed': expected an integer in 0..2147483647, got -1"),
    ("seed=123456789012345678901234", "'seed': expected an integer in 0..2147483647"),
    ("grouping.checkpoint_every=-2", "grouping.checkpoint_every': expected >= 0"),
    ("grouping.min_alpha=2", "grouping.min_alpha': expected in [0, 1]"),
]


@pytest.mark.parametrize("key_value,expect", CONFIG_CASES, ids=[c[0] for c in CONFIG_CASES])
def test_config_values_are_checked(tmp_path, capsys, key_value, expect):
    argv, expect, absent = _case_config(tmp_path, key_value, expect)
    rc, err = run_cli(capsys, argv)
    assert rc == 2 and expect in one_error_line(err)
    assert not any(p.exists() for p in absent)


def _non_utf8_config(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_bytes(b"colour:\n  iterations: 10 # \xff\xfe\n")
    return (
        ["train", write_text_scene(tmp_path / "scene"), "--work", tmp_path / "w", "--config", cfg],
        ("bad.yaml: expected a UTF-8 text file"),
        [tmp_path / "w"],
    )


def _garfield_case(**damage):
    def make(tmp_path):
        gt = _garfield(tmp_path, **damage)
        return (
            ["eval", tmp_path / "out", "--gt", gt],
            damage.get("expect"),
            [tmp_path / "out" / "metrics.json"],
        )

    return make


def _one_image(tmp_path):
    scene = write_text_scene(tmp_path / "scene", names=("a.png",))
    argv = ["train", scene, "--work", tmp_path / "w", "--set", "scene.init_min_track_length=1"]
    return argv, "no training view: 1 view(s), and scene.holdout_every=8 holds out view 0", [tmp_path / "w"]


def _tiny_images(tmp_path):
    scene = write_text_scene(tmp_path / "scene", size=(1, 1))
    return ["train", scene, "--work", tmp_path / "w"], "a.png: the view is 1x1 pixels", [tmp_path / "w"]


def _tiny_after_resize(tmp_path):
    scene = write_text_scene(tmp_path / "scene")
    argv = ["supervise", scene, "--work", tmp_path / "w", "--max-side", "8"]
    return argv, "views must be at least 16x16", [tmp_path / "w"]


def _traversal(tmp_path):
    scene = write_text_scene(tmp_path / "scene", names=("a.png", "../../outside.png", "c.png"))
    (tmp_path / "outside.png").write_bytes(b"not read")
    argv = ["supervise", scene, "--work", tmp_path / "w"]
    return argv, "images.txt: image 2 is named '../../outside.png'", [tmp_path / "w"]


def _failed_scene_check(tmp_path):
    scene = write_text_scene(tmp_path / "scene", image_files={"b.png": None})  # a photo is missing
    return ["supervise", scene, "--work", tmp_path / "w"], "b.png: image listed in", [tmp_path / "w"]


def _nan_bin(tmp_path):
    scene = to_binary(write_text_scene(tmp_path / "scene"))
    p = scene / "sparse" / "0" / "points3D.bin"
    data = bytearray(p.read_bytes())
    struct.pack_into("<d", data, 16 + 8, float("inf"))  # y of the first point
    p.write_bytes(bytes(data))
    return ["train", scene, "--work", tmp_path / "w"], "points have non-finite coordinates", [tmp_path / "w"]


def _export_out_is_a_file(tmp_path):
    (tmp_path / "out").write_text("a file")
    return (
        ["export", tmp_path / "work", "--out", tmp_path / "out"],
        "out: expected an output folder, found a file",
        [],
    )


def _export_under_proc(tmp_path):
    return (
        ["export", tmp_path / "work", "--out", "/proc/h2g_out"],
        "/proc/h2g_out: cannot create or write",
        [],
    )


def _train_work_is_a_file(tmp_path):
    (tmp_path / "w").write_text("a file")
    scene = write_text_scene(tmp_path / "scene")
    return ["train", scene, "--work", tmp_path / "w"], "w: expected a work folder, found a file", []


def _run_out_under_a_file(tmp_path):
    (tmp_path / "f").write_text("a file")
    scene = write_text_scene(tmp_path / "scene")
    return ["run", scene, "--out", tmp_path / "f" / "out"], "out: expected an output folder, found a file", []


def _screenshot_under_proc(tmp_path):
    return ["view", tmp_path / "out", "--screenshot", "/proc/h2g/a.png"], "cannot create or write", []


def _damaged_meta(tmp_path):
    scene = write_text_scene(tmp_path / "scene")
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "meta.json").write_bytes(b"")
    return ["train", scene, "--work", tmp_path / "w"], "w/meta.json: damaged, empty; delete it", []


def _garbage_scene_json(tmp_path):
    scene = write_text_scene(tmp_path / "scene")
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "scene.json").write_bytes(b"\x00garbage{")
    return ["supervise", scene, "--work", tmp_path / "w"], "w/scene.json: damaged, not JSON", []


def _damaged_run_json(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "run.json").write_text('{"scene": 3}')
    return ["render-levels", tmp_path / "out"], "run.json: damaged, expected", []


def _gt_of_another_scene(tmp_path):
    from h2g_points.scene.synth import make_synthetic_scene

    make_synthetic_scene(tmp_path / "a", views=3, size=(64, 48), seed=0, oracle=False)
    make_synthetic_scene(tmp_path / "b", views=3, size=(64, 48), seed=1, oracle=False)
    OutDir(tmp_path / "out").bind(tmp_path / "a", tmp_path / "work")
    argv = ["eval", tmp_path / "out", "--gt", tmp_path / "b" / "gt"]
    return argv, "the ground truth is of scene", [tmp_path / "out" / "metrics.json"]


def _gt_of_another_size(tmp_path):
    from h2g_points.scene.synth import make_synthetic_scene

    make_synthetic_scene(tmp_path / "a", views=3, size=(64, 48), seed=0, oracle=False)
    make_synthetic_scene(tmp_path / "b", views=3, size=(80, 60), seed=0, oracle=False)
    OutDir(tmp_path / "out").bind(tmp_path / "a", tmp_path / "work")
    argv = ["eval", tmp_path / "out", "--gt", tmp_path / "b"]
    return argv, "view frame_0000.png is 80x60 there, 64x48 here", [tmp_path / "out" / "metrics.json"]


CLI_CASES = {
    "non-utf8-config": _non_utf8_config,
    "garfield-category-x": _garfield_case(
        annotations=[{"image_id": 0, "category_id": "x", "segmentation": []}],
        expect="groundtruth.json: annotations[0]: expected an object with integer image_id and category_id",
    ),
    "garfield-annotations-not-objects": _garfield_case(
        annotations=["a", 1], expect="groundtruth.json: annotations[0]: expected an object"
    ),
    "garfield-non-utf8": _garfield_case(
        raw=b'{"annotations": ["\xff"]}', expect="groundtruth.json: expected UTF-8"
    ),
    "garfield-ragged-click": _garfield_case(
        click=[[5, 5], [3]], expect="experiment_info.json: click_position: expected [x, y]"
    ),
    "one-image-scene": _one_image,
    "1x1-images": _tiny_images,
    "below-minimum-after-resize": _tiny_after_resize,
    "image-name-leaves-images": _traversal,
    "failed-scene-check": _failed_scene_check,
    "nan-in-points3D-bin": _nan_bin,
    "export-out-is-a-file": _export_out_is_a_file,
    "export-out-under-proc": _export_under_proc,
    "train-work-is-a-file": _train_work_is_a_file,
    "run-out-under-a-file": _run_out_under_a_file,
    "screenshot-under-proc": _screenshot_under_proc,
    "damaged-meta-json": _damaged_meta,
    "garbage-scene-json": _garbage_scene_json,
    "damaged-run-json": _damaged_run_json,
    "eval-gt-of-another-scene": _gt_of_another_scene,
    "eval-gt-of-another-size": _gt_of_another_size,
}


@pytest.mark.parametrize("case", list(CLI_CASES))
def test_cli_cases(tmp_path, capsys, monkeypatch, case):
    import h2g_points.export.linkage as linkage
    import h2g_points.train.colour as colour

    def never(*args, **kwargs):  # no case may get to the heavy work
        raise AssertionError("the heavy work started")

    monkeypatch.setattr(colour, "train_colour", never)
    monkeypatch.setattr(linkage, "linkage_tree", never)
    argv, expect, absent = CLI_CASES[case](tmp_path)
    before = sorted(p for p in tmp_path.rglob("*"))
    rc, err = run_cli(capsys, argv)
    line = one_error_line(err)
    assert rc == 2 and expect in line, line
    assert not any(p.exists() for p in absent), absent
    assert sorted(p for p in tmp_path.rglob("*")) == before  # nothing left behind (nor written)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_output_folder(tmp_path, capsys):
    (tmp_path / "ro").mkdir()
    (tmp_path / "ro").chmod(0o555)
    try:
        rc, err = run_cli(capsys, ["export", tmp_path / "work", "--out", tmp_path / "ro" / "out"])
        assert rc == 2 and "cannot create or write" in one_error_line(err)
    finally:
        (tmp_path / "ro").chmod(0o755)


def test_an_os_error_the_stages_did_not_name_is_still_one_line(capsys, monkeypatch):
    import h2g_points.export.pipeline as pipeline

    def boom(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "/somewhere/file.npz")

    monkeypatch.setattr(pipeline, "export_work", boom)
    rc, err = run_cli(capsys, ["export", "w", "--out", "o"])
    assert (
        rc == 2
        and one_error_line(err) == "h2g-points: error: /somewhere/file.npz: no space left on the device"
    )


# ----------------------------------------------------------------------------------------------
# damaged caches are rebuilt


def test_damaged_supervision_files_are_recomputed(tmp_path, capsys):
    from h2g_points.config import load_config
    from h2g_points.scene.synth import make_synthetic_scene
    from h2g_points.supervision import load_supervision
    from h2g_points.supervision.pipeline import supervise_scene

    make_synthetic_scene(tmp_path / "s", views=3, size=(64, 48), seed=0)
    cfg = load_config(None, ["supervision.proposals=oracle", "supervision.workers=1"])
    paths = supervise_scene(tmp_path / "s", tmp_path / "w", cfg)
    good = [p.read_bytes() for p in paths]
    ref = [load_supervision(p) for p in paths]
    paths[0].write_bytes(b"")  # 0 bytes
    paths[1].write_bytes(good[1][: len(good[1]) // 2])  # truncated
    capsys.readouterr()
    supervise_scene(tmp_path / "s", tmp_path / "w", cfg)
    err = capsys.readouterr().err
    notes = [ln for ln in err.splitlines() if "damaged (it does not read back whole)" in ln]
    assert len(notes) == 2 and paths[0].name in notes[0] and paths[1].name in notes[1], err
    for p, r in zip(paths, ref):
        s = load_supervision(p)
        np.testing.assert_array_equal(s.leaf_labels, r.leaf_labels)
        np.testing.assert_array_equal(s.parents, r.parents)
    paths[2].write_bytes(b"PK\x03\x04 broken")
    with pytest.raises(InputError, match=rf"{paths[2].name}: not a readable supervision file .*supervise"):
        load_supervision(paths[2])


def test_scene_fingerprint_does_not_depend_on_how_the_path_is_spelled(synth_scene, monkeypatch):
    """A rerun from another folder (a relative path, '..', a link) reuses the finished stages."""
    from h2g_points.scene import load_scene
    from h2g_points.utils.fingerprint import scene_inputs

    plain = scene_inputs(load_scene(synth_scene))
    monkeypatch.chdir(synth_scene.parent)
    relative = scene_inputs(load_scene(Path("..") / synth_scene.parent.name / synth_scene.name))
    link = synth_scene.parent / "link"
    link.symlink_to(synth_scene, target_is_directory=True)
    linked = scene_inputs(load_scene(link))
    assert plain["images"] == relative["images"] == linked["images"]
    assert plain["model"] == relative["model"] == linked["model"]
