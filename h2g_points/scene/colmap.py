"""COLMAP scenes: ``load_scene(scene_dir, cfg) -> Scene``.

A scene folder has the layout 3DGS and nerfstudio users already have::

    SCENE/images/<name>                       the photos (names as in the model, sub-folders allowed)
    SCENE/sparse/0/{cameras,images,points3D}.{bin,txt}   (and rigs, frames written by COLMAP 4)

The model is read with pycolmap (rigs and frames of COLMAP 4 included; older three-file models work
too). Before pycolmap sees a file it is checked here, because pycolmap hangs or crashes on some
truncated binary files: every record of every ``.bin`` is walked and its size checked, the text
files are checked line by line and against the counts in their headers.

Every registered image becomes a :class:`View`: an undistorted pinhole camera (``K``, OpenCV axes,
pixel centres at +0.5), resized by ``cfg.downscale`` and ``cfg.max_side``, with its image loaded
lazily (see :mod:`h2g_points.scene.undistort`). Views are sorted by name; every ``holdout_every``-th
one (index 0, N, 2N, ...) is held out for evaluation.

Refused, naming the entry: an image name that is absolute or leaves ``images/`` (``../x.png``, or a
link that resolves outside it; sub-folders inside ``images/`` are fine), a view smaller than
``MIN_VIEW_SIDE`` (16) pixels on a side, and non-finite numbers in the model (camera parameters,
poses, 3D points), in ``.bin`` as in ``.txt`` files.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from h2g_points.config.scene import SceneConfig
from h2g_points.errors import InputError
from h2g_points.scene.undistort import ViewCamera, model_num_params, supported_models, target_size

MODEL_FILES = ("cameras", "images", "points3D")
RIG_FILES = ("rigs", "frames")
MIN_VIEW_SIDE = 16
"""Views smaller than this many pixels on a side (after ``scene.downscale`` and ``scene.max_side``)
are refused: training renders them at half size, and a few pixels carry no grouping."""


# ----------------------------------------------------------------------------------------------
# the objects


@dataclass
class SparsePoints:
    """The model's 3D points: ``xyz [P, 3]`` float64 world, ``rgb [P, 3]`` uint8, ``errors [P]``
    mean reprojection error in pixels, ``track_lengths [P]`` number of observations, ``ids [P]``."""

    xyz: np.ndarray
    rgb: np.ndarray
    errors: np.ndarray
    track_lengths: np.ndarray
    ids: np.ndarray

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def subset(self, index) -> SparsePoints:
        return SparsePoints(
            self.xyz[index], self.rgb[index], self.errors[index], self.track_lengths[index], self.ids[index]
        )


class View:
    """One registered image as an undistorted, resized pinhole view.

    ``name`` is the image name relative to ``images/`` (``"12.jpg"``); ``stem`` the file stem with
    ``/`` replaced by ``__`` (names every per-image output); ``K`` float64 [3, 3] and
    ``cam_from_world`` float64 [4, 4] (OpenCV axes); ``image`` uint8 [H, W, 3] RGB, loaded and
    undistorted on first use and then kept (``release_image()`` frees it).
    """

    def __init__(
        self,
        *,
        name: str,
        index: int,
        path: Path,
        camera: ViewCamera,
        cam_from_world: np.ndarray,
        is_train: bool,
        image_id: int,
        camera_id: int,
    ):
        self.name = name
        self.stem = image_stem(name)
        self.index = index
        self.path = path
        self.camera = camera
        self.width, self.height = camera.size
        self.K = camera.K.copy()
        self.cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
        self.is_train = is_train
        self.image_id = image_id
        self.camera_id = camera_id
        self._image: np.ndarray | None = None

    def __repr__(self) -> str:
        split = "train" if self.is_train else "test"
        return f"View({self.index}: {self.name!r}, {self.width}x{self.height}, {self.camera.model}, {split})"

    @property
    def world_from_cam(self) -> np.ndarray:
        return np.linalg.inv(self.cam_from_world)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, float64 [3]."""
        R, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        return -R.T @ t

    @property
    def image(self) -> np.ndarray:
        if self._image is None:
            self._image = self.load_image()
        return self._image

    def release_image(self) -> None:
        self._image = None

    def load_image(self) -> np.ndarray:
        """Read, undistort and resize the photo (uint8 [H, W, 3] RGB), without keeping it."""
        img = read_image(self.path)
        h, w = img.shape[:2]
        if (w, h) != self.camera.source_size:
            raise InputError(
                f"{self.path}: expected a {self.camera.source_size[0]}x{self.camera.source_size[1]} image "
                f"(as when the scene was loaded), found {w}x{h}"
            )
        return self.camera(img)


@dataclass
class Scene:
    """A loaded scene: views sorted by name and the sparse points (see :func:`load_scene`)."""

    root: Path
    views: list[View]
    points: SparsePoints
    sparse_dir: Path
    skipped: list[str] = field(default_factory=list)
    """Names of images the model lists but the folder lacks (with ``skip_missing``)."""

    @property
    def train_views(self) -> list[View]:
        return [v for v in self.views if v.is_train]

    @property
    def test_views(self) -> list[View]:
        return [v for v in self.views if not v.is_train]

    def view(self, key: str | int) -> View:
        """The view with this name, stem or index."""
        for v in self.views:
            if key in (v.name, v.stem, v.index):
                return v
        raise InputError(f"{self.root}: no view named {key!r} (views: {len(self.views)})")

    def camera_centers(self) -> np.ndarray:
        """float64 [V, 3]."""
        return np.stack([v.center for v in self.views])

    @property
    def extent(self) -> float:
        """Radius of the camera centres around their mean, times 1.1 (3DGS's scene extent)."""
        c = self.camera_centers()
        return float(1.1 * np.linalg.norm(c - c.mean(axis=0), axis=1).max()) if len(c) > 1 else 1.0

    def release_images(self) -> None:
        for v in self.views:
            v.release_image()


def image_stem(name: str) -> str:
    """``"a/b/12.jpg"`` -> ``"a__b__12"``."""
    p = Path(name)
    return p.with_suffix("").as_posix().replace("/", "__")


def read_image(path: Path) -> np.ndarray:
    """uint8 [H, W, 3] RGB, the stored pixels (EXIF orientation ignored, as COLMAP does)."""
    import cv2

    data = np.fromfile(path, dtype=np.uint8) if path.exists() else None
    img = None
    if data is not None and data.size:
        img = cv2.imdecode(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        what = "no such file" if data is None else "a file OpenCV cannot decode"
        raise InputError(f"{path}: expected a readable image, found {what}")
    return np.ascontiguousarray(img[..., ::-1])


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except (UnidentifiedImageError, OSError) as exc:
        raise InputError(
            f"{path}: expected a readable image, found a damaged or unknown file ({exc})"
        ) from None


# ----------------------------------------------------------------------------------------------
# checking the model files before pycolmap reads them


def find_model(scene_dir: Path) -> tuple[Path, str]:
    """``(sparse_dir, "bin" | "txt")`` of a scene folder, or an :class:`InputError` saying what is wrong."""
    if not scene_dir.is_dir():
        raise InputError(
            f"scene {scene_dir}: expected a scene folder (images/ and sparse/0/), found no such folder"
        )
    sparse = scene_dir / "sparse" / "0"
    if not sparse.is_dir():
        hint = ""
        if any((scene_dir / "sparse" / f"{f}.{e}").exists() for f in MODEL_FILES for e in ("bin", "txt")):
            hint = "; the model files are directly in sparse/: move them to sparse/0/"
        raise InputError(
            f"scene {scene_dir}: expected a COLMAP model in sparse/0/ (cameras, images, points3D .bin or .txt), "
            f"found no sparse/0{hint}"
        )
    for ext in ("bin", "txt"):
        present = [f for f in MODEL_FILES if (sparse / f"{f}.{ext}").is_file()]
        if len(present) == len(MODEL_FILES):
            return sparse, ext
        if present:
            missing = [f"{f}.{ext}" for f in MODEL_FILES if f not in present]
            raise InputError(f"{sparse}: incomplete COLMAP model, {', '.join(missing)} missing")
    raise InputError(f"{sparse}: expected cameras, images and points3D (.bin or .txt), found none of them")


class _Reader:
    """Bounds-checked little-endian reader over one binary model file."""

    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.pos = 0

    def fail(self, what: str):
        raise InputError(
            f"{self.path}: truncated or corrupt COLMAP binary file ({what} at byte {self.pos} of {len(self.data)})"
        )

    def need(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > len(self.data):
            self.fail(f"{what} runs past the end")

    def read(self, fmt: str, what: str):
        size = struct.calcsize(fmt)
        self.need(size, what)
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return out

    def count(self, record_min: int, what: str) -> int:
        (n,) = self.read("<Q", f"number of {what}")
        if n * record_min > len(self.data) - self.pos:
            self.fail(f"{n} {what} cannot fit in the file")
        return int(n)

    def done(self) -> None:
        if self.pos != len(self.data):
            self.fail(f"{len(self.data) - self.pos} unexpected bytes after the last record")


_SENSOR_CAMERA = 0


def check_binary_model(sparse: Path) -> None:
    """Walk every record of the ``.bin`` files of ``sparse`` and check sizes and cross references."""
    known = set(supported_models()) | {"EQUIRECTANGULAR"}
    import pycolmap

    id_to_model = {
        int(m): name for name, m in pycolmap.CameraModelId.__members__.items() if name != "INVALID"
    }

    r = _Reader(sparse / "cameras.bin")
    camera_ids = set()
    for _ in range(r.count(24, "cameras")):
        cam_id, model_id, w, h = r.read("<iiQQ", "camera record")
        name = id_to_model.get(model_id)
        if name is None or name not in known:
            raise InputError(
                f"{r.path}: camera {cam_id} has an unsupported camera model id {model_id} "
                f"(supported: {', '.join(supported_models())})"
            )
        n = model_num_params(name)
        params = r.read(f"<{n}d", f"parameters of camera {cam_id}")
        if not np.isfinite(params).all():
            raise InputError(
                f"{r.path}: camera {cam_id} has non-finite parameters {list(params)}; expected finite numbers"
            )
        if w <= 0 or h <= 0 or w > 1 << 20 or h > 1 << 20:
            r.fail(f"camera {cam_id} has size {w}x{h}")
        camera_ids.add(cam_id)
    r.done()

    has_rigs = [(sparse / f"{f}.bin").is_file() for f in RIG_FILES]
    frame_images: set[int] | None = None
    if any(has_rigs):
        if not all(has_rigs):
            missing = [f"{f}.bin" for f, h in zip(RIG_FILES, has_rigs) if not h]
            raise InputError(f"{sparse}: incomplete COLMAP 4 model, {', '.join(missing)} missing")
        r = _Reader(sparse / "rigs.bin")
        for _ in range(r.count(8, "rigs")):
            _rig_id, n_sensors = r.read("<II", "rig record")
            if n_sensors > 0:
                r.read("<iI", "reference sensor")
            for _ in range(max(0, n_sensors - 1)):
                _t, _i, has_pose = r.read("<iIB", "rig sensor")
                if has_pose:
                    r.read("<7d", "sensor pose")
        r.done()
        r = _Reader(sparse / "frames.bin")
        frame_images = set()
        for _ in range(r.count(68, "frames")):
            r.read("<II7d", "frame record")
            (n_data,) = r.read("<I", "frame data count")
            r.need(16 * n_data, "frame data ids")
            for _ in range(n_data):
                sensor_type, _sensor_id, data_id = r.read("<iIQ", "frame data id")
                if sensor_type == _SENSOR_CAMERA:
                    frame_images.add(int(data_id))
        r.done()

    r = _Reader(sparse / "images.bin")
    image_ids = set()
    for _ in range(r.count(73, "images")):
        image_id, *pose, cam_id = r.read("<I7dI", "image record")
        if not np.isfinite(pose).all():
            raise InputError(f"{r.path}: image {image_id} has a non-finite pose; expected finite numbers")
        end = r.data.find(b"\0", r.pos)
        if end < 0:
            r.fail(f"name of image {image_id} is not terminated")
        r.pos = end + 1
        (n_points,) = r.read("<Q", f"number of 2D points of image {image_id}")
        r.need(24 * n_points, f"2D points of image {image_id}")
        r.pos += 24 * n_points
        if cam_id not in camera_ids:
            raise InputError(f"{r.path}: image {image_id} refers to camera {cam_id}, which cameras.bin lacks")
        if frame_images is not None and image_id not in frame_images:
            raise InputError(f"{r.path}: image {image_id} belongs to no frame of frames.bin")
        image_ids.add(image_id)
    r.done()

    r = _Reader(sparse / "points3D.bin")
    n_points = r.count(51, "points")
    track_starts = np.empty(n_points, dtype=np.int64)
    track_lens = np.empty(n_points, dtype=np.int64)
    data, pos, size = r.data, r.pos, len(r.data)
    unpack = struct.Struct("<Q3d3BdQ").unpack_from
    for i in range(n_points):
        if pos + 51 > size:
            r.pos = pos
            r.fail(f"point record {i}")
        n_track = unpack(data, pos)[-1]
        pos += 51
        if pos + 8 * n_track > size:
            r.pos = pos
            r.fail(f"track of point {i}")
        track_starts[i] = pos
        track_lens[i] = n_track
        pos += 8 * n_track
    r.pos = pos
    r.done()
    if n_points:  # x, y, z and error of every record: one policy with points3D.txt (an error)
        buf = np.frombuffer(data, dtype=np.uint8)
        head = track_starts - 51
        vals = buf[(head + 8)[:, None] + np.arange(24)].copy().view("<f8").reshape(n_points, 3)
        err = buf[(head + 35)[:, None] + np.arange(8)].copy().view("<f8").reshape(n_points)
        bad = ~(np.isfinite(vals).all(axis=1) & np.isfinite(err))
        if bad.any():
            first = int(buf[head[bad][0] + np.arange(8)].copy().view("<u8")[0])
            raise InputError(
                f"{r.path}: {int(bad.sum())} of {n_points} points have non-finite coordinates or errors "
                f"(first: point {first}); expected finite numbers"
            )
    if n_points and track_lens.sum():
        buf = np.frombuffer(data, dtype=np.uint8)
        starts = np.repeat(track_starts, track_lens) + 8 * (
            np.arange(int(track_lens.sum())) - np.repeat(np.cumsum(track_lens) - track_lens, track_lens)
        )
        ids = buf[starts[:, None] + np.arange(4)].copy().view("<u4").ravel()
        unknown = np.setdiff1d(np.unique(ids), np.fromiter(image_ids, dtype=np.int64, count=len(image_ids)))
        if unknown.size:
            raise InputError(
                f"{r.path}: point tracks refer to image {int(unknown[0])}, which images.bin lacks "
                f"({unknown.size} unknown image ids)"
            )


def _data_lines(path: Path):
    """(line number, stripped text) of the non-comment lines, and the header's declared count."""
    declared = None
    out = []
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{path}: expected a COLMAP text file, found binary data") from None
    for i, line in enumerate(text.split("\n"), start=1):
        s = line.strip()
        if s.startswith("#"):
            low = s.lower()
            if low.startswith("# number of") and ":" in s:
                try:
                    declared = int(s.split(":", 1)[1].split(",")[0])
                except ValueError:
                    pass
            continue
        out.append((i, s))
    return out, declared


def _floats(path: Path, lineno: int, tokens: list[str], what: str) -> None:
    try:
        vals = [float(t) for t in tokens]
    except ValueError:
        raise InputError(
            f"{path}:{lineno}: expected numbers for {what}, found {' '.join(tokens)[:80]!r}"
        ) from None
    if not np.isfinite(vals).all():
        raise InputError(
            f"{path}:{lineno}: expected finite numbers for {what}, found {' '.join(tokens)[:80]!r}"
        )


def check_text_model(sparse: Path) -> None:
    """Check the ``.txt`` files of ``sparse`` line by line (and against their headers' counts)."""
    path = sparse / "cameras.txt"
    lines, declared = _data_lines(path)
    lines = [(i, s) for i, s in lines if s]
    for i, s in lines:
        tok = s.split()
        if len(tok) < 4:
            raise InputError(f"{path}:{i}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., found {s[:80]!r}")
        n = model_num_params(tok[1])
        if n is None or tok[1] not in supported_models():
            raise InputError(
                f"{path}:{i}: unsupported camera model {tok[1]!r} (supported: {', '.join(supported_models())})"
            )
        if len(tok) != 4 + n:
            raise InputError(f"{path}:{i}: camera model {tok[1]} needs {n} parameters, found {len(tok) - 4}")
        _floats(path, i, tok[2:], "camera size and parameters")
    if declared is not None and declared != len(lines):
        raise InputError(f"{path}: truncated, the header declares {declared} cameras, found {len(lines)}")

    path = sparse / "images.txt"
    text_lines, declared = _data_lines(path)
    n_images = 0
    k = 0
    while k < len(text_lines):
        i, s = text_lines[k]
        if not s:
            k += 1
            continue
        tok = s.split()
        if len(tok) < 10:
            raise InputError(
                f"{path}:{i}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, found {s[:80]!r}"
            )
        _floats(path, i, tok[:9], "the image pose")
        if k + 1 >= len(text_lines):
            raise InputError(f"{path}:{i}: truncated, the 2D points line of image {tok[0]} is missing")
        j, pts = text_lines[k + 1]
        ptok = pts.split()
        if len(ptok) % 3:
            raise InputError(
                f"{path}:{j}: truncated, expected X Y POINT3D_ID triples, found {len(ptok)} numbers"
            )
        n_images += 1
        k += 2
    if declared is not None and declared != n_images:
        raise InputError(f"{path}: truncated, the header declares {declared} images, found {n_images}")

    path = sparse / "points3D.txt"
    lines, declared = _data_lines(path)
    lines = [(i, s) for i, s in lines if s]
    for i, s in lines:
        tok = s.split()
        if len(tok) < 8 or (len(tok) - 8) % 2:
            raise InputError(
                f"{path}:{i}: expected POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)..., found {len(tok)} fields"
            )
        _floats(path, i, tok[1:8], "the point")
    if declared is not None and declared != len(lines):
        raise InputError(f"{path}: truncated, the header declares {declared} points, found {len(lines)}")


def read_model(scene_dir: str | os.PathLike):
    """Check and read the model of a scene folder: ``(pycolmap.Reconstruction, sparse_dir, ext)``."""
    import pycolmap

    sparse, ext = find_model(Path(scene_dir))
    if ext == "bin":
        check_binary_model(sparse)
    else:
        check_text_model(sparse)
    try:
        rec = pycolmap.Reconstruction()
        if ext == "bin":
            rec.read_binary(sparse)
        else:
            rec.read_text(sparse)
    except (ValueError, RuntimeError, IndexError, KeyError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{sparse}: pycolmap cannot read this COLMAP model ({msg})") from None
    return rec, sparse, ext


# ----------------------------------------------------------------------------------------------
# loading


def _points_of(rec) -> SparsePoints:
    n = rec.num_points3D()
    xyz = np.empty((n, 3), dtype=np.float64)
    rgb = np.empty((n, 3), dtype=np.uint8)
    err = np.empty(n, dtype=np.float64)
    tl = np.empty(n, dtype=np.int64)
    ids = np.empty(n, dtype=np.int64)
    for i, (pid, p) in enumerate(sorted(rec.points3D.items())):
        xyz[i] = p.xyz
        rgb[i] = p.color
        err[i] = p.error
        tl[i] = p.track.length()
        ids[i] = pid
    return SparsePoints(xyz, rgb, err, tl, ids)


def _image_path(images_dir: Path, images_real: Path, img, model_file: Path) -> Path:
    """``images/<name>`` of a model's image; a name that is absolute or leaves ``images/`` (``..``,
    or a link resolving outside it) is an error naming the entry."""
    from pathlib import PurePosixPath, PureWindowsPath

    name = img.name
    pure = PurePosixPath(name)
    if not name or pure.is_absolute() or PureWindowsPath(name).drive or ".." in pure.parts or "\0" in name:
        raise InputError(
            f"{model_file}: image {img.image_id} is named {name!r}; expected a relative path inside images/"
        )
    path = images_dir / name
    try:
        real = path.resolve()
    except (OSError, RuntimeError):  # a link loop
        raise InputError(
            f"{model_file}: image {img.image_id} ({name!r}) is a link that does not resolve"
        ) from None
    if not real.is_relative_to(images_real):
        raise InputError(
            f"{model_file}: image {img.image_id} ({name!r}) leaves images/ (it resolves to {real}); "
            "expected a file inside images/"
        )
    return path


def load_scene(scene_dir: str | os.PathLike, cfg: SceneConfig | None = None) -> Scene:
    """Read a COLMAP scene folder into a :class:`Scene` (see the module docstring).

    Bad input raises :class:`~h2g_points.errors.InputError` with one line naming the file: no
    ``sparse/0``, a truncated or corrupt file, an image listed in the model but missing on disk
    (``cfg.skip_missing`` goes on without it), an unsupported camera model, an empty model.
    """
    cfg = cfg if cfg is not None else SceneConfig()
    root = Path(scene_dir)
    rec, sparse, ext = read_model(root)
    images_dir = root / "images"
    model_file = sparse / f"images.{ext}"
    registered = sorted((img for img in rec.images.values() if img.has_pose), key=lambda im: im.name)
    if not registered:
        raise InputError(f"{model_file}: empty model, no registered images")
    if rec.num_points3D() == 0:
        raise InputError(f"{sparse / f'points3D.{ext}'}: empty model, no 3D points (splats start from them)")
    if not images_dir.is_dir():
        raise InputError(f"scene {root}: expected the photos in images/, found no such folder")
    ok_models = set(supported_models())

    skipped: list[str] = []
    entries = []
    images_real = images_dir.resolve()
    for img in registered:
        path = _image_path(images_dir, images_real, img, model_file)
        if not path.is_file():
            if cfg.skip_missing:
                skipped.append(img.name)
                continue
            raise InputError(
                f"{path}: image listed in {model_file} is missing on disk "
                "(set scene.skip_missing=true to go on without it)"
            )
        entries.append((img, path))
    if not entries:
        raise InputError(
            f"{images_dir}: none of the {len(registered)} images listed in {model_file} is there"
        )

    cameras: dict[tuple[int, tuple[int, int]], ViewCamera] = {}
    views: list[View] = []
    stems: dict[str, str] = {}
    for img, path in entries:
        cam = rec.cameras[img.camera_id]
        if cam.model.name not in ok_models:
            raise InputError(
                f"{sparse / f'cameras.{ext}'}: camera {img.camera_id} (of {img.name}) has the unsupported "
                f"camera model {cam.model.name}; supported: {', '.join(sorted(ok_models))}"
            )
        disk = _image_size(path)
        if disk != (cam.width, cam.height):
            s = disk[0] / cam.width
            if abs(disk[1] - cam.height * s) > 1.0:
                raise InputError(
                    f"{path}: expected a {cam.width}x{cam.height} image (or the same aspect ratio), found "
                    f"{disk[0]}x{disk[1]}"
                )
        key = (img.camera_id, disk)
        if key not in cameras:
            probe = ViewCamera(cam, disk_size=disk)
            size = target_size(*probe.undistorted_size, downscale=cfg.downscale, max_side=cfg.max_side)
            cameras[key] = ViewCamera(cam, disk_size=disk, target_size=size)
        vw, vh = cameras[key].size
        if min(vw, vh) < MIN_VIEW_SIDE:
            raise InputError(
                f"{path}: the view is {vw}x{vh} pixels (a {disk[0]}x{disk[1]} photo after scene.downscale and "
                f"scene.max_side); views must be at least {MIN_VIEW_SIDE}x{MIN_VIEW_SIDE}"
            )
        index = len(views)
        is_train = not (cfg.holdout_every and index % cfg.holdout_every == 0)
        T = np.eye(4)
        T[:3, :] = np.asarray(img.cam_from_world().matrix(), dtype=np.float64)
        view = View(
            name=img.name,
            index=index,
            path=path,
            camera=cameras[key],
            cam_from_world=T,
            is_train=is_train,
            image_id=int(img.image_id),
            camera_id=int(img.camera_id),
        )
        if view.stem in stems:
            raise InputError(
                f"{model_file}: images {stems[view.stem]!r} and {img.name!r} share the stem {view.stem!r}; "
                "per-image outputs need distinct stems"
            )
        stems[view.stem] = img.name
        views.append(view)
    return Scene(root=root, views=views, points=_points_of(rec), sparse_dir=sparse, skipped=skipped)
