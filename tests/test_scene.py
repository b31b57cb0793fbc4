"""COLMAP scenes: round trips through real files (bin and txt, every camera model), undistortion and
resizing move known points where they should, bad inputs give the named errors, splat init."""

from __future__ import annotations

import shutil
import subprocess
import sys

import cv2
import numpy as np
import pycolmap
import pytest
import torch

from h2g_points.errors import InputError
from h2g_points.scene import init_splats, load_scene
from h2g_points.scene.colmap import SparsePoints, check_binary_model, image_stem
from h2g_points.scene.config import SceneConfig
from h2g_points.scene.init import filter_points, knn_mean_distance
from h2g_points.scene.undistort import ViewCamera, scale_intrinsics, supported_models, target_size

DISTORTED = [m for m in supported_models() if m not in ("SIMPLE_PINHOLE", "PINHOLE")]


# ----------------------------------------------------------------------------------------------
# building small scenes with pycolmap


def make_camera(camera_id: int, model: str, width: int, height: int, rng=None) -> pycolmap.Camera:
    """A camera of ``model`` with unequal focals, an off-centre principal point, mild distortion."""
    rng = rng or np.random.default_rng(camera_id)
    cam = pycolmap.Camera.create_from_model_name(camera_id, model, 0.9 * max(width, height), width, height)
    p = np.array(cam.params, dtype=np.float64)
    if not cam.is_perspective():  # EQUIRECTANGULAR: parameters are the image size
        return cam
    f_idx = list(cam.focal_length_idxs())
    if len(f_idx) == 2:
        p[f_idx[1]] *= 1.03
    pp = list(cam.principal_point_idxs())
    p[pp[0]] += 1.7
    p[pp[1]] -= 1.3
    for j, i in enumerate(cam.extra_params_idxs()):
        p[i] += (-1) ** j * 0.01 * (1 + 2 * rng.random()) / (1 + j)
    cam.params = p
    return cam


def look_at(center, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """cam_from_world [4, 4] of a camera at ``center`` looking at ``target`` (OpenCV axes)."""
    center, target, up = (np.asarray(x, dtype=np.float64) for x in (center, target, up))
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


def make_scene(
    root,
    models,
    *,
    sizes=None,
    n_points=60,
    ext="bin",
    image_sizes=None,
    seed=0,
):
    """Write a scene folder (random photos, a model with one camera per image) and return the truth:
    dict with the pycolmap reconstruction, names, poses and point arrays."""
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    xyz = rng.uniform(-0.5, 0.5, size=(n_points, 3))
    rgb = rng.integers(0, 256, size=(n_points, 3)).astype(np.uint8)
    names, poses = [], {}
    sizes = sizes or [(64, 48), (48, 64)]
    (root / "images").mkdir(parents=True, exist_ok=True)
    for k, model in enumerate(models):
        w, h = sizes[k % len(sizes)]
        cam = make_camera(k + 1, model, w, h, rng)
        rec.add_camera_with_trivial_rig(cam)
        ang = 2 * np.pi * k / max(len(models), 1)
        T = look_at([3 * np.cos(ang), 3 * np.sin(ang), 1.0], [0, 0, 0])
        uv = cam.img_from_cam(xyz @ T[:3, :3].T + T[:3, 3])
        name = f"img_{k:02d}.png" if k % 3 else f"sub/img_{k:02d}.png"
        img = pycolmap.Image(name=name, keypoints=uv, camera_id=cam.camera_id, image_id=k + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(T[:3, :]))
        names.append(name)
        poses[name] = T
        iw, ih = (image_sizes or {}).get(k, (w, h))
        (root / "images" / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / "images" / name), rng.integers(0, 256, size=(ih, iw, 3), dtype=np.uint8))
    ids = []
    for i in range(n_points):
        track = pycolmap.Track()
        for k in range(len(models)):
            track.add_element(k + 1, i)
        ids.append(rec.add_point3D(xyz[i], track, rgb[i]))
    for pid in ids:
        rec.points3D[pid].error = 0.25 + 0.01 * pid
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True, exist_ok=True)
    (rec.write_binary if ext == "bin" else rec.write_text)(str(sparse))
    return {"rec": rec, "names": names, "poses": poses, "xyz": xyz, "rgb": rgb, "ids": np.array(ids)}


@pytest.fixture
def scene_all_models(tmp_path):
    root = tmp_path / "scene"
    truth = make_scene(root, list(supported_models()))
    return root, truth


# ----------------------------------------------------------------------------------------------
# round trips


@pytest.mark.parametrize("ext", ["bin", "txt"])
def test_round_trip_every_camera_model(tmp_path, ext):
    models = list(supported_models())
    root = tmp_path / "scene"
    truth = make_scene(root, models, ext=ext, sizes=[(64, 48), (48, 64)])
    scene = load_scene(root, SceneConfig(holdout_every=4))
    assert [v.name for v in scene.views] == sorted(truth["names"])
    assert [v.index for v in scene.views] == list(range(len(models)))
    assert [v.is_train for v in scene.views] == [i % 4 != 0 for i in range(len(models))]
    assert len(scene.train_views) + len(scene.test_views) == len(models)
    for v in scene.views:
        np.testing.assert_allclose(v.cam_from_world, truth["poses"][v.name], atol=1e-12)
        assert v.K.dtype == np.float64 and v.K.shape == (3, 3)
        assert v.cam_from_world.dtype == np.float64 and v.cam_from_world.shape == (4, 4)
        assert v.stem == v.name.rsplit(".", 1)[0].replace("/", "__")
        img = v.image
        assert img.dtype == np.uint8 and img.shape == (v.height, v.width, 3)
        cam = truth["rec"].cameras[v.camera_id]
        if cam.model.name in ("SIMPLE_PINHOLE", "PINHOLE"):
            np.testing.assert_allclose(v.K, cam.calibration_matrix(), atol=1e-12)
            assert (v.width, v.height) == (cam.width, cam.height)
        else:
            und = pycolmap.undistort_camera(pycolmap.UndistortCameraOptions(), cam)
            np.testing.assert_allclose(v.K, und.calibration_matrix(), atol=1e-9)
            assert (v.width, v.height) == (und.width, und.height)
    # the sparse points came through unchanged
    pts = scene.points
    order = np.argsort(truth["ids"])
    np.testing.assert_array_equal(pts.ids, truth["ids"][order])
    np.testing.assert_allclose(pts.xyz, truth["xyz"][order], atol=1e-9)
    np.testing.assert_array_equal(pts.rgb, truth["rgb"][order])
    np.testing.assert_array_equal(pts.track_lengths, np.full(len(pts), len(models)))
    np.testing.assert_allclose(pts.errors, 0.25 + 0.01 * pts.ids, atol=1e-9)
    assert pts.xyz.dtype == np.float64 and pts.rgb.dtype == np.uint8


def test_points_project_onto_their_undistorted_observations(scene_all_models):
    """K and cam_from_world of every view put each sparse point where the undistorted observation is."""
    root, truth = scene_all_models
    scene = load_scene(root, SceneConfig(max_side=40))
    rec = truth["rec"]
    for v in scene.views:
        cam = rec.cameras[v.camera_id]
        uv_dist = np.asarray(
            cam.img_from_cam(truth["xyz"] @ v.cam_from_world[:3, :3].T + v.cam_from_world[:3, 3])
        )
        uv_view = v.camera.undistort_points(uv_dist)
        X = truth["xyz"] @ v.cam_from_world[:3, :3].T + v.cam_from_world[:3, 3]
        uv_proj = X[:, :2] / X[:, 2:] @ v.K[:2, :2].T + v.K[:2, 2]
        np.testing.assert_allclose(uv_view, uv_proj, atol=1e-5, err_msg=cam.model.name)
        assert max(v.width, v.height) <= 40


def _blob(shape, uv, sigma=1.2):
    """A bright Gaussian dot centred at continuous pixel coordinate ``uv`` (centres at +0.5)."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w] + 0.5
    g = np.exp(-((x - uv[0]) ** 2 + (y - uv[1]) ** 2) / (2 * sigma**2))
    return np.repeat((255 * g).astype(np.uint8)[..., None], 3, axis=2)


def _centroid(img, around, radius=6):
    g = img[..., 0].astype(np.float64)
    h, w = g.shape
    y, x = np.mgrid[0:h, 0:w] + 0.5
    m = (np.abs(x - around[0]) <= radius) & (np.abs(y - around[1]) <= radius)
    wgt = g * m
    return np.array([(wgt * x).sum(), (wgt * y).sum()]) / wgt.sum()


@pytest.mark.parametrize("model", DISTORTED)
def test_undistortion_moves_a_known_point_where_it_should(model):
    w, h = 160, 120
    cam = make_camera(1, model, w, h, np.random.default_rng(3))
    X = np.array([0.21, -0.14, 1.0])  # a point in camera coordinates, off the axis
    uv_dist = np.asarray(cam.img_from_cam(X[None]))[0]
    full = ViewCamera(cam)
    for downscale in (1.0, 2.0):
        vc = ViewCamera(cam, target_size=target_size(*full.undistorted_size, downscale=downscale))
        out = vc(_blob((h, w), uv_dist))
        expect = X[:2] / X[2] @ vc.K[:2, :2].T + vc.K[:2, 2]
        np.testing.assert_allclose(_centroid(out, expect), expect, atol=0.15, err_msg=f"{model} /{downscale}")
    # the point moved: in the undistorted view it is not where it was in the photo
    expect = X[:2] / X[2] @ full.K[:2, :2].T + full.K[:2, 2]
    assert np.linalg.norm(uv_dist - expect) > 0.25


def test_resizing_keeps_pixel_centres_at_half(tmp_path):
    """fx' = fx * s and cx' = cx * s (COLMAP's +0.5 convention), images and points agree."""
    root = tmp_path / "scene"
    truth = make_scene(root, ["PINHOLE"], sizes=[(200, 150)], n_points=5)
    name = truth["names"][0]
    cam = truth["rec"].cameras[1]
    T = truth["poses"][name]
    X = truth["xyz"][0] @ T[:3, :3].T + T[:3, 3]
    uv = np.asarray(cam.img_from_cam(X[None]))[0]
    cv2.imwrite(str(root / "images" / name), _blob((150, 200), uv, sigma=2.0)[..., ::-1])
    for cfg, size in ((SceneConfig(downscale=2.0), (100, 75)), (SceneConfig(max_side=50), (50, 38))):
        v = load_scene(root, cfg).views[0]
        assert (v.width, v.height) == size
        s = np.array([size[0] / 200, size[1] / 150])
        K = cam.calibration_matrix()
        np.testing.assert_allclose(v.K[[0, 1], [0, 1]], K[[0, 1], [0, 1]] * s, rtol=1e-12)
        np.testing.assert_allclose(v.K[[0, 1], [2, 2]], K[[0, 1], [2, 2]] * s, rtol=1e-12)
        expect = X[:2] / X[2] @ v.K[:2, :2].T + v.K[:2, 2]
        np.testing.assert_allclose(_centroid(v.image, expect, radius=5), expect, atol=0.12)


def test_scale_intrinsics_and_target_size():
    K = np.array([[100.0, 0, 50.0], [0, 110.0, 40.0], [0, 0, 1]])
    np.testing.assert_allclose(scale_intrinsics(K, 0.5, 0.25), [[50, 0, 25], [0, 27.5, 10], [0, 0, 1]])
    assert target_size(800, 600) == (800, 600)
    assert target_size(800, 600, downscale=2) == (400, 300)
    assert target_size(800, 600, max_side=200) == (200, 150)
    assert target_size(600, 800, downscale=2, max_side=1000) == (300, 400)
    assert target_size(600, 800, downscale=2, max_side=200) == (150, 200)


def test_per_image_cameras_portrait_and_landscape(tmp_path):
    root = tmp_path / "scene"
    make_scene(root, ["SIMPLE_RADIAL", "OPENCV", "PINHOLE", "SIMPLE_PINHOLE"], sizes=[(64, 48), (48, 64)])
    scene = load_scene(root, SceneConfig(max_side=32))
    shapes = {v.name: (v.width, v.height) for v in scene.views}
    assert any(w > h for w, h in shapes.values()) and any(h > w for w, h in shapes.values())
    for v in scene.views:
        assert max(v.width, v.height) == 32 and v.image.shape == (v.height, v.width, 3)


def test_pre_resized_images_folder(tmp_path):
    """Photos stored at half the model's size (same aspect): intrinsics follow the photos."""
    root = tmp_path / "scene"
    truth = make_scene(
        root, ["PINHOLE", "SIMPLE_RADIAL"], sizes=[(64, 48)], image_sizes={0: (32, 24), 1: (32, 24)}
    )
    scene = load_scene(root)
    p = scene.view("sub__img_00")
    assert p.camera.model == "PINHOLE" and (p.width, p.height) == (32, 24) and p.image.shape == (24, 32, 3)
    np.testing.assert_allclose(p.K, scale_intrinsics(truth["rec"].cameras[1].calibration_matrix(), 0.5, 0.5))
    r = scene.view("img_01")
    half = pycolmap.Camera(truth["rec"].cameras[2].todict())
    half.rescale(32, 24)
    und = pycolmap.undistort_camera(pycolmap.UndistortCameraOptions(), half)
    np.testing.assert_allclose(r.K, und.calibration_matrix(), atol=1e-9)
    assert r.image.shape == (und.height, und.width, 3)


def test_image_stem():
    assert image_stem("12.jpg") == "12"
    assert image_stem("a/b/12.jpg") == "a__b__12"


def test_tumbler_loads(tumbler_dir):
    scene = load_scene(tumbler_dir)
    assert len(scene.views) == 77 and len(scene.points) == 9262
    assert len(scene.test_views) == 10  # indices 0, 8, ..., 72
    v = scene.views[5]
    assert v.image.shape == (600, 800, 3)
    assert scene.extent > 0


# ----------------------------------------------------------------------------------------------
# bad input: one line naming the file


def _one_line(exc) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_no_sparse_0(tmp_path):
    (tmp_path / "images").mkdir()
    with pytest.raises(InputError) as e:
        load_scene(tmp_path)
    assert "sparse/0" in _one_line(e)
    (tmp_path / "sparse").mkdir()
    (tmp_path / "sparse" / "cameras.bin").write_bytes(b"")
    with pytest.raises(InputError, match="move them to sparse/0"):
        load_scene(tmp_path)
    with pytest.raises(InputError, match="no such folder"):
        load_scene(tmp_path / "nope")


def test_incomplete_model(tmp_path):
    root = tmp_path / "scene"
    make_scene(root, ["PINHOLE", "PINHOLE", "PINHOLE"])
    (root / "sparse" / "0" / "points3D.bin").unlink()
    with pytest.raises(InputError, match="points3D.bin missing"):
        load_scene(root)


@pytest.mark.parametrize("fname", ["cameras", "images", "points3D", "rigs", "frames"])
@pytest.mark.parametrize("keep", [0.0, 0.3, 0.97])
def test_truncated_binary_file(tmp_path, fname, keep):
    root = tmp_path / "scene"
    make_scene(root, ["PINHOLE", "SIMPLE_RADIAL", "OPENCV"])
    path = root / "sparse" / "0" / f"{fname}.bin"
    data = path.read_bytes()
    path.write_bytes(data[: min(int(len(data) * keep), len(data) - 1)])
    with pytest.raises(InputError) as e:
        load_scene(root)
    msg = _one_line(e)
    assert str(path) in msg and "truncated or corrupt" in msg


@pytest.mark.parametrize("fname", ["cameras", "images", "points3D"])
def test_corrupt_binary_file(tmp_path, fname):
    root = tmp_path / "scene"
    make_scene(root, ["PINHOLE", "SIMPLE_RADIAL", "OPENCV"])
    path = root / "sparse" / "0" / f"{fname}.bin"
    data = bytearray(path.read_bytes())
    data[:8] = (123456789).to_bytes(8, "little")  # a count that cannot be
    path.write_bytes(bytes(data))
    with pytest.raises(InputError) as e:
        load_scene(root)
    assert str(path) in _one_line(e)

    # extra bytes at the end are corruption too
    make_scene(root, ["PINHOLE", "SIMPLE_RADIAL", "OPENCV"])
    path.write_bytes(path.read_bytes() + b"junk")
    with pytest.raises(InputError, match="unexpected bytes"):
        check_binary_model(path.parent)


def test_legacy_three_file_model(tmp_path):
    """COLMAP 3 models (no rigs.bin / frames.bin) still load; one of the two alone is an error."""
    root = tmp_path / "scene"
    make_scene(root, ["PINHOLE", "SIMPLE_RADIAL", "OPENCV"])
    sparse = root / "sparse" / "0"
    (sparse / "rigs.bin").unlink()
    (sparse / "frames.bin").unlink()
    assert len(load_scene(root).views) == 3
    make_scene(root, ["PINHOLE", "SIMPLE_RADIAL", "OPENCV"])
    (sparse / "frames.bin").unlink()
    with pytest.raises(InputError, match="frames.bin missing"):
        load_scene(root)


@pytest.mark.parametrize("what", ["cut_line", "lost_lines", "bad_number"])
@pytest.mark.parametrize("fname", ["cameras", "images", "points3D"])
def test_truncated_text_file(tmp_path, fname, what):
    root = tmp_path / "scene"
    make_scene(root, ["PINHOLE", "SIMPLE_RADIAL", "OPENCV", "RADIAL"], ext="txt")
    path = root / "sparse" / "0" / f"{fname}.txt"
    lines = path.read_text().split("\n")
    data_idx = [i for i, s in enumerate(lines) if s and not s.startswith("#")]
    if what == "cut_line":  # the file ends in the middle of its last line
        i = data_idx[-1]
        lines = lines[:i] + [" ".join(lines[i].split()[:-1])]
    elif what == "lost_lines":
        lines = lines[: data_idx[-2 if fname == "images" else -1]]
    else:
        tok = lines[data_idx[0]].split()
        tok[2] = "x1.5"
        lines[data_idx[0]] = " ".join(tok)
    path.write_text("\n".join(lines))
    with pytest.raises(InputError) as e:
        load_scene(root)
    assert str(path) in _one_line(e)


def test_missing_image_on_disk(tmp_path):
    root = tmp_path / "scene"
    truth = make_scene(root, ["PINHOLE", "SIMPLE_RADIAL", "OPENCV"])
    gone = truth["names"][1]
    (root / "images" / gone).unlink()
    with pytest.raises(InputError) as e:
        load_scene(root)
    msg = _one_line(e)
    assert gone in msg and "missing" in msg and "skip_missing" in msg
    scene = load_scene(root, SceneConfig(skip_missing=True))
    assert gone not in [v.name for v in scene.views] and scene.skipped == [gone]
    assert len(scene.views) == 2
    shutil.rmtree(root / "images")
    (root / "images").mkdir()
    with pytest.raises(InputError, match="none of the 3 images"):
        load_scene(root, SceneConfig(skip_missing=True))


def test_unreadable_and_wrong_size_images(tmp_path):
    root = tmp_path / "scene"
    truth = make_scene(root, ["PINHOLE", "PINHOLE", "PINHOLE"], sizes=[(64, 48)])
    path = root / "images" / truth["names"][2]
    cv2.imwrite(str(path), np.zeros((40, 40, 3), np.uint8))  # other aspect ratio
    with pytest.raises(InputError) as e:
        load_scene(root)
    assert str(path) in _one_line(e) and "64x48" in str(e.value)
    path.write_bytes(b"not an image at all")
    with pytest.raises(InputError) as e:
        load_scene(root)
    assert str(path) in _one_line(e)


def test_unsupported_camera_model(tmp_path):
    root = tmp_path / "scene"
    make_scene(root, ["PINHOLE", "EQUIRECTANGULAR"])
    with pytest.raises(InputError) as e:
        load_scene(root)
    msg = _one_line(e)
    assert "cameras.bin" in msg and "EQUIRECTANGULAR" in msg and "unsupported" in msg
    root = tmp_path / "scene_txt"
    make_scene(root, ["PINHOLE", "OPENCV"], ext="txt")
    path = root / "sparse" / "0" / "cameras.txt"
    path.write_text(path.read_text().replace("OPENCV", "FANCY_LENS"))
    with pytest.raises(InputError) as e:
        load_scene(root)
    assert str(path) in _one_line(e) and "FANCY_LENS" in str(e.value)
    # an unknown model id in a binary file
    root = tmp_path / "scene_id"
    make_scene(root, ["PINHOLE"])
    path = root / "sparse" / "0" / "cameras.bin"
    data = bytearray(path.read_bytes())
    data[12:16] = (99).to_bytes(4, "little")
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match="unsupported camera model id 99"):
        load_scene(root)


def test_empty_model(tmp_path):
    root = tmp_path / "scene"
    (root / "images").mkdir(parents=True)
    (root / "sparse" / "0").mkdir(parents=True)
    pycolmap.Reconstruction().write_binary(str(root / "sparse" / "0"))
    with pytest.raises(InputError) as e:
        load_scene(root)
    assert "empty model" in _one_line(e) and "images.bin" in str(e.value)
    root = tmp_path / "no_points"
    make_scene(root, ["PINHOLE", "PINHOLE"], n_points=0)
    with pytest.raises(InputError, match="no 3D points"):
        load_scene(root)


def test_cli_reports_bad_scene_in_one_line(tmp_path):
    """The sfm verb's errors reach the user as one line and exit code 2."""
    proc = subprocess.run(
        [sys.executable, "-m", "h2g_points", "sfm", str(tmp_path / "none"), str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    err = proc.stderr.strip().splitlines()
    assert (
        len(err) == 1
        and err[0].startswith("h2g-points: error: PHOTOS_DIR")
        and "Traceback" not in proc.stderr
    )


# ----------------------------------------------------------------------------------------------
# splat initialisation


class _FakeScene:
    def __init__(self, xyz, rgb=None, errors=None, tracks=None):
        n = len(xyz)
        self.points = SparsePoints(
            np.asarray(xyz, dtype=np.float64),
            np.zeros((n, 3), np.uint8) if rgb is None else rgb,
            np.full(n, 0.5) if errors is None else np.asarray(errors, dtype=np.float64),
            np.full(n, 3) if tracks is None else np.asarray(tracks),
            np.arange(n),
        )
        self.sparse_dir = "fake/sparse/0"


def test_init_splats_values():
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(200, 3))
    rgb = rng.integers(0, 256, size=(200, 3)).astype(np.uint8)
    cfg = SceneConfig(init_outlier_neighbors=0, densify_to=0, init_knn=3, init_opacity=0.1)
    sp = init_splats(_FakeScene(xyz, rgb), cfg)
    assert len(sp) == 200
    np.testing.assert_allclose(sp.means.numpy(), xyz, atol=1e-6)
    d = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
    d.sort(axis=1)
    np.testing.assert_allclose(sp.scales.numpy(), np.repeat(d[:, 1:4].mean(1)[:, None], 3, 1), rtol=1e-5)
    np.testing.assert_array_equal(sp.quats.numpy(), np.tile([1.0, 0, 0, 0], (200, 1)))
    np.testing.assert_allclose(sp.opacities.numpy(), 0.1)
    np.testing.assert_allclose(sp.colors.numpy(), rgb / 255.0, atol=1e-6)
    assert sp.means.dtype == torch.float32


def test_init_splats_filters():
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(300, 3))
    xyz[7] = [50.0, 50.0, 50.0]  # a far outlier
    errors = np.full(300, 0.5)
    errors[11] = 9.0
    tracks = np.full(300, 4)
    tracks[13] = 1
    scene = _FakeScene(xyz, errors=errors, tracks=tracks)
    keep, counts = filter_points(scene.points, SceneConfig(init_max_error=2.0))
    assert not keep[7] and not keep[11] and not keep[13]
    assert counts["track_length"] == 1 and counts["reprojection_error"] == 1 and counts["statistical"] >= 1
    assert counts["kept"] == int(keep.sum()) and keep.sum() >= 290
    keep, _ = filter_points(scene.points, SceneConfig(init_outlier_neighbors=0, init_min_track_length=0))
    assert keep.all()
    with pytest.raises(InputError, match="init_min_track_length"):
        init_splats(scene, SceneConfig(init_min_track_length=10))


def test_init_splats_densify_and_subset():
    rng = np.random.default_rng(2)
    # points on the plane z = 0
    xyz = np.concatenate([rng.uniform(-1, 1, size=(500, 2)), np.zeros((500, 1))], axis=1)
    scene = _FakeScene(xyz)
    cfg = SceneConfig(densify_to=2000, init_outlier_neighbors=0)
    a = init_splats(scene, cfg, seed=3)
    b = init_splats(scene, cfg, seed=3)
    c = init_splats(scene, cfg, seed=4)
    assert len(a) == 2000
    assert torch.equal(a.means, b.means) and not torch.equal(a.means, c.means)
    new = a.means[500:].double().numpy()
    spacing = knn_mean_distance(xyz, 1).mean()
    assert np.abs(new[:, 2]).max() < 2 * spacing  # samples stay near the surface
    assert np.abs(new[:, :2]).max() < 1 + 2 * spacing
    assert a.scales[:, 0].median() < init_splats(scene, SceneConfig(densify_to=0)).scales[:, 0].median()
    sub = init_splats(scene, SceneConfig(densify_to=0, max_splats=100))
    assert len(sub) == 100
    # large models are not densified
    assert len(init_splats(scene, SceneConfig(densify_to=100, init_outlier_neighbors=0))) == 500


def test_init_splats_duplicate_points_get_positive_scales():
    xyz = np.repeat(np.random.default_rng(0).normal(size=(20, 3)), 4, axis=0)
    sp = init_splats(_FakeScene(xyz), SceneConfig(densify_to=0, init_outlier_neighbors=0))
    assert (sp.scales > 0).all() and torch.isfinite(sp.scales).all()


def test_init_splats_tumbler(tumbler_dir):
    scene = load_scene(tumbler_dir)
    sp = init_splats(scene, SceneConfig())
    assert len(sp) == SceneConfig().densify_to
    assert sp.finite_mask().all()
    assert float(sp.scales.median()) < 0.05 * scene.extent
