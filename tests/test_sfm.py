"""``sfm``: a few ray-cast views of a small textured room are all registered, at the right poses;
the scene it writes loads; bad arguments give the named errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from h2g_points.errors import InputError
from h2g_points.scene import load_scene
from h2g_points.scene.sfm import align_similarity, natural_key, pose_errors, reconstruct


def _look_at(center, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    center, target, up = (np.asarray(x, dtype=np.float64) for x in (center, target, up))
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ center
    return T


def _texture(rng, size=512) -> np.ndarray:
    """Multi-scale colour noise (plenty of SIFT features), float32 [size, size, 3] in [0, 1]."""
    tex = np.zeros((size, size, 3), np.float32)
    for cells, weight in ((6, 0.4), (24, 0.3), (96, 0.3)):
        small = rng.random((cells, cells, 3)).astype(np.float32)
        tex += weight * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    return np.clip(tex, 0, 1)


def _rects():
    """Textured rectangles (origin, edge u, edge v): floor, two walls and two boxes."""
    out = [
        ((-2, -2, 0), (4, 0, 0), (0, 4, 0)),  # floor
        ((-2, 2, 0), (4, 0, 0), (0, 0, 2)),  # back wall
        ((-2, -2, 0), (0, 4, 0), (0, 0, 2)),  # left wall
    ]
    for lo, hi in (((-0.5, -0.2, 0), (0.3, 0.6, 0.7)), ((0.6, 0.3, 0), (1.2, 1.1, 1.1))):
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        out += [
            ((x0, y0, z1), (x1 - x0, 0, 0), (0, y1 - y0, 0)),  # top
            ((x0, y0, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),  # front (y = y0)
            ((x0, y0, z0), (0, y1 - y0, 0), (0, 0, z1 - z0)),  # x = x0
            ((x1, y0, z0), (0, y1 - y0, 0), (0, 0, z1 - z0)),  # x = x1
        ]
    return [tuple(np.asarray(a, dtype=np.float64) for a in r) for r in out]


def render(T: np.ndarray, K: np.ndarray, size, textures) -> np.ndarray:
    """Ray-cast the rectangles (nearest hit), bilinear texture lookup, Lambert shading; uint8 RGB."""
    from scipy.ndimage import map_coordinates

    w, h = size
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    R, t = T[:3, :3], T[:3, 3]
    origin = -R.T @ t
    d = d_cam @ R  # world directions
    best = np.full(len(d), np.inf)
    colour = np.zeros((len(d), 3))
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    for (o, eu, ev), tex in zip(_rects(), textures):
        n = np.cross(eu, ev)
        n /= np.linalg.norm(n)
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = ((o - origin) @ n) / denom
        hit = origin + tt[:, None] * d
        a = (hit - o) @ eu / (eu @ eu)
        b = (hit - o) @ ev / (ev @ ev)
        ok = np.isfinite(tt) & (tt > 1e-6) & (tt < best) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        if not ok.any():
            continue
        # texture density proportional to the physical size of the rectangle
        su, sv = np.linalg.norm(eu) * 120, np.linalg.norm(ev) * 120
        rows, cols = (b[ok] * sv) % (tex.shape[0] - 1), (a[ok] * su) % (tex.shape[1] - 1)
        c = np.stack([map_coordinates(tex[..., k], [rows, cols], order=1) for k in range(3)], -1)
        shade = 0.45 + 0.55 * abs(float(n @ light))
        colour[ok] = c * shade
        best[ok] = tt[ok]
    return (np.clip(colour, 0, 1) * 255).astype(np.uint8).reshape(h, w, 3)


def make_photos(folder, n_views=6, size=(320, 240), seed=0):
    """Photos of the textured room from an arc of cameras; returns name -> cam_from_world."""
    rng = np.random.default_rng(seed)
    textures = [_texture(rng) for _ in _rects()]
    K = np.array([[260.0, 0, size[0] / 2], [0, 260.0, size[1] / 2], [0, 0, 1]])
    folder.mkdir(parents=True, exist_ok=True)
    poses = {}
    for i in range(n_views):
        ang = np.radians(-110 + 60 * i / max(n_views - 1, 1))
        center = np.array([3.2 * np.cos(ang), 3.2 * np.sin(ang) + 0.4, 1.7])
        T = _look_at(center, [0.2, 0.6, 0.4])
        name = f"view_{i}.png"
        cv2.imwrite(str(folder / name), render(T, K, size, textures)[..., ::-1])
        poses[name] = T
    return poses


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sfm") / "photos"
    return folder, make_photos(folder)


@pytest.mark.slow
@pytest.mark.parametrize("matcher", ["exhaustive", "sequential"])
def test_sfm_registers_every_synthetic_view(photos, tmp_path, matcher):
    folder, truth = photos
    out = tmp_path / "scene"
    result = reconstruct(folder, out, matcher=matcher, max_side=320, num_threads=2)
    assert result.registered == sorted(truth, key=natural_key) and not result.unregistered
    assert result.num_points > 200
    # the scene layout every stage reads: undistorted PINHOLE model and images
    scene = load_scene(out)
    assert [v.name for v in scene.views] == sorted(truth)
    assert {v.camera.model for v in scene.views} == {"PINHOLE"}
    assert scene.views[0].image.shape == (scene.views[0].height, scene.views[0].width, 3)
    assert (out / "distorted" / "sparse" / "0" / "cameras.bin").exists()
    info = json.loads((out / "sfm.json").read_text())
    assert info["num_registered"] == len(truth) and info["options"]["matcher"] == matcher
    # poses agree with the truth up to a similarity transform
    err = pose_errors({v.name: v.cam_from_world for v in scene.views}, truth)
    assert err["rotation_deg_max"] < 0.5, err
    assert err["center_rel_max"] < 0.01, err
    # no temporary folder is left behind
    assert [p.name for p in tmp_path.iterdir()] == ["scene"]


def test_stale_temporary_folders_are_removed(tmp_path):
    from h2g_points.scene.sfm import _remove_stale_tmp

    dead = tmp_path / ".scene.sfm-999999999.tmp"  # no such pid
    alive = tmp_path / f".scene.sfm-{os.getpid()}.tmp"
    other = tmp_path / ".other.sfm-999999999.tmp"
    for p in (dead, alive, other):
        p.mkdir()
    _remove_stale_tmp(tmp_path / "scene")
    assert not dead.exists() and alive.exists() and other.exists()


@pytest.mark.slow
def test_sfm_overwrite_replaces_atomically(photos, tmp_path):
    folder, truth = photos
    out = tmp_path / "scene"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(InputError, match="--overwrite"):
        reconstruct(folder, out)
    assert (out / "old.txt").exists()  # untouched
    few = tmp_path / "few"
    few.mkdir()
    for name in list(truth)[:4]:
        (few / name).write_bytes((folder / name).read_bytes())
    reconstruct(few, out, overwrite=True, max_side=320)
    assert not (out / "old.txt").exists() and len(load_scene(out).views) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["few", "scene"]


def test_sfm_bad_arguments(tmp_path):
    with pytest.raises(InputError, match="PHOTOS_DIR .* no such folder"):
        reconstruct(tmp_path / "none", tmp_path / "out")
    photos = tmp_path / "photos"
    photos.mkdir()
    cv2.imwrite(str(photos / "a.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(InputError, match="at least 2 photos"):
        reconstruct(photos, tmp_path / "out")
    (photos / "b.jpg").write_bytes(b"garbage")
    with pytest.raises(InputError, match="b.jpg"):
        reconstruct(photos, tmp_path / "out")
    with pytest.raises(InputError, match="--camera-model"):
        reconstruct(photos, tmp_path / "out", camera_model="NOPE")
    with pytest.raises(InputError, match="--camera-model.*perspective"):
        reconstruct(photos, tmp_path / "out", camera_model="EQUIRECTANGULAR")
    with pytest.raises(InputError, match="--matcher"):
        reconstruct(photos, tmp_path / "out", matcher="vocab")
    with pytest.raises(InputError, match="outside PHOTOS_DIR"):
        reconstruct(photos, photos / "scene")
    with pytest.raises(InputError, match="does not contain PHOTOS_DIR"):
        reconstruct(photos, tmp_path, overwrite=True)
    assert (photos / "a.png").exists()
    assert not (tmp_path / "out").exists()


def test_sfm_cli_exit_code(tmp_path):
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "x").write_text("x")
    (tmp_path / "photos").mkdir()
    for n in ("1.png", "2.png"):
        cv2.imwrite(str(tmp_path / "photos" / n), np.zeros((8, 8, 3), np.uint8))
    proc = subprocess.run(
        [sys.executable, "-m", "h2g_points", "sfm", str(tmp_path / "photos"), str(tmp_path / "scene")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--overwrite" in lines[0]


def test_align_similarity_recovers_a_known_transform():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    tgt = 2.5 * src @ R.T + np.array([1.0, -2.0, 0.5])
    s, R2, t = align_similarity(src, tgt)
    assert abs(s - 2.5) < 1e-9
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-9)


def test_pose_errors_of_a_perturbed_copy():
    rng = np.random.default_rng(1)
    ref = {f"{i}.jpg": _look_at(rng.normal(size=3) * 3, [0, 0, 0]) for i in range(8)}
    # the same cameras in a world scaled by 0.5, rotated about z by 30 degrees and shifted
    c, s_ = np.cos(np.radians(30)), np.sin(np.radians(30))
    G = np.diag([0.5, 0.5, 0.5, 1.0]) @ np.array([[c, -s_, 0, 0], [s_, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    G[:3, 3] = [3.0, 1.0, -1.0]  # world_est_from_world_ref (a similarity)
    est = {}
    for n, T in ref.items():
        Tn = T @ np.linalg.inv(G)
        Tn[:3, :] *= 0.5  # a rigid cam_from_world_est (the estimated world is half the size)
        est[n] = Tn
    err = pose_errors(est, ref)
    assert err["rotation_deg_max"] < 1e-6 and err["center_rel_max"] < 1e-9
    assert abs(err["scale"] - 2.0) < 1e-9
    # one rotated camera shows up in its own error
    R = cv2.Rodrigues(np.array([0.0, np.radians(5.0), 0.0]))[0]
    est["3.jpg"] = est["3.jpg"].copy()
    est["3.jpg"][:3, :3] = R @ est["3.jpg"][:3, :3]
    err = pose_errors(est, ref)
    assert 4.0 < err["per_image"]["3.jpg"]["rotation_deg"] < 6.0
