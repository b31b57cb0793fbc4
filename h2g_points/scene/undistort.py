"""Distorted COLMAP cameras to pinhole views, and resizing with consistent intrinsics.

Conventions (COLMAP's, kept throughout the package): pixel centres at +0.5, so the pixel with index
``(i, j)`` covers ``[i, i+1) x [j, j+1)`` and its centre is ``(i + 0.5, j + 0.5)``. Resizing an image
from ``W x H`` to ``W' x H'`` maps a continuous pixel coordinate ``u`` to ``u * W'/W``; hence
``fx' = fx * W'/W`` and ``cx' = cx * W'/W`` (no half-pixel shift in this convention). OpenCV's
``cv2.resize`` and ``cv2.remap`` put pixel centres at integers, so their maps subtract 0.5.

A :class:`ViewCamera` turns one photo on disk into the view the rest of the package sees:

    cam = ViewCamera(colmap_camera, disk_size=(w, h), target_size=(w2, h2))
    cam.K            # float64 [3, 3] pinhole intrinsics of the output image
    cam(image)       # uint8 [h2, w2, 3] undistorted and resized
    cam.undistort_points(uv)  # [M, 2] distorted pixels of the photo -> pixels of the output image

Distorted models are undistorted with COLMAP's own choice of pinhole camera
(``pycolmap.undistort_camera``, the same camera ``colmap image_undistorter`` produces); the remap
tables are cached per camera so that views sharing a camera compute them once.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
"""Models whose images are used as they are (only resized)."""


def supported_models() -> tuple[str, ...]:
    """Every COLMAP camera model that can be turned into a pinhole view (the perspective ones)."""
    import pycolmap

    out = []
    for name, model in pycolmap.CameraModelId.__members__.items():
        if name == "INVALID":
            continue
        cam = pycolmap.Camera.create_from_model_id(1, model, 1.0, 10, 10)
        if cam.is_perspective():
            out.append(name)
    return tuple(out)


def model_num_params(model_name: str) -> int | None:
    """Number of parameters of a COLMAP camera model, or None for an unknown name."""
    import pycolmap

    model = pycolmap.CameraModelId.__members__.get(model_name)
    if model is None or model_name == "INVALID":
        return None
    return len(pycolmap.Camera.create_from_model_id(1, model, 1.0, 10, 10).params)


def target_size(width: int, height: int, downscale: float = 1.0, max_side: int = 0) -> tuple[int, int]:
    """Output size: divide by ``downscale``, then shrink so that the longer side is <= ``max_side``."""
    s = 1.0 / float(downscale)
    if max_side and max(width, height) * s > max_side:
        s = max_side / max(width, height)
    return max(1, int(round(width * s))), max(1, int(round(height * s)))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """``K`` of an image resized by ``sx`` along x and ``sy`` along y (pixel centres at +0.5)."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, :] *= sx
    out[1, :] *= sy
    return out


def _pinhole_of(camera) -> tuple[int, int, np.ndarray]:
    """(width, height, [fx, fy, cx, cy]) of the undistorted image at the photo's resolution."""
    import pycolmap

    if camera.model.name in PINHOLE_MODELS:
        params = [
            camera.focal_length_x,
            camera.focal_length_y,
            camera.principal_point_x,
            camera.principal_point_y,
        ]
        return int(camera.width), int(camera.height), np.array(params, dtype=np.float64)
    undist = pycolmap.undistort_camera(pycolmap.UndistortCameraOptions(), camera)
    return int(undist.width), int(undist.height), np.asarray(undist.params, dtype=np.float64)


@dataclass(frozen=True)
class _CamKey:
    model: str
    width: int
    height: int
    params: tuple[float, ...]


def _camera_from_key(key: _CamKey):
    import pycolmap

    cam = pycolmap.Camera.create_from_model_name(1, key.model, 1.0, key.width, key.height)
    cam.params = np.asarray(key.params, dtype=np.float64)
    return cam


@functools.lru_cache(maxsize=16)
def _remap_tables(key: _CamKey, pinhole: tuple[float, float, float, float], size: tuple[int, int]):
    """cv2.remap tables from the undistorted pixel grid (``size``, ``pinhole`` fx, fy, cx, cy) into
    the distorted photo of camera ``key`` (fixed-point maps, as cv2.convertMaps makes them)."""
    import cv2

    cam = _camera_from_key(key)
    fx, fy, cx, cy = pinhole
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64) + 0.5, np.arange(h, dtype=np.float64) + 0.5)
    rays = np.stack([(u.ravel() - cx) / fx, (v.ravel() - cy) / fy, np.ones(u.size)], axis=1)
    uv = np.asarray(cam.img_from_cam(rays, check_cheirality=False), dtype=np.float64)
    bad = ~np.isfinite(uv).all(axis=1)
    uv[bad] = -1e4  # outside: filled with black
    map_x = (uv[:, 0] - 0.5).reshape(h, w).astype(np.float32)
    map_y = (uv[:, 1] - 0.5).reshape(h, w).astype(np.float32)
    return cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)


class ViewCamera:
    """The pinhole view of one COLMAP camera at a chosen output size.

    ``camera`` is the model's pycolmap.Camera; ``disk_size`` the size of the photo on disk when it
    differs from the camera's (a pre-resized images/ folder, same aspect ratio); ``target_size``
    the output size (default: the undistorted size at the photo's resolution).
    """

    def __init__(self, camera, disk_size: tuple[int, int] | None = None, target_size=None):
        import pycolmap

        src = pycolmap.Camera(camera.todict())  # a copy: rescaling must not touch the model
        if disk_size is not None and tuple(disk_size) != (src.width, src.height):
            src.rescale(int(disk_size[0]), int(disk_size[1]))
        self.model = src.model.name
        self.source_size = (int(src.width), int(src.height))
        self._key = _CamKey(self.model, int(src.width), int(src.height), tuple(float(p) for p in src.params))
        uw, uh, params = _pinhole_of(src)
        self.undistorted_size = (uw, uh)
        fx, fy, cx, cy = (float(p) for p in params)
        self.undistorted_K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        self.size = tuple(int(s) for s in (target_size or self.undistorted_size))
        sx = self.size[0] / self.undistorted_size[0]
        sy = self.size[1] / self.undistorted_size[1]
        self.K = scale_intrinsics(self.undistorted_K, sx, sy)

    @property
    def is_pinhole(self) -> bool:
        return self.model in PINHOLE_MODELS

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """Undistort and resize a photo (``[h, w, C]`` at ``source_size``) to ``[H, W, C]`` at ``size``."""
        import cv2

        img = np.ascontiguousarray(image)
        if (img.shape[1], img.shape[0]) != self.source_size:
            raise ValueError(
                f"image is {img.shape[1]}x{img.shape[0]}, expected {self.source_size[0]}x{self.source_size[1]}"
            )
        if not self.is_pinhole:
            fx, fy, cx, cy = (float(x) for x in self.undistorted_K[[0, 1, 0, 1], [0, 1, 2, 2]])
            m1, m2 = _remap_tables(self._key, (fx, fy, cx, cy), self.undistorted_size)
            img = cv2.remap(img, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        if (img.shape[1], img.shape[0]) != self.size:
            shrink = self.size[0] < img.shape[1] and self.size[1] < img.shape[0]
            img = cv2.resize(img, self.size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        return img

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """Pixels of the distorted photo (``[M, 2]``, at ``source_size``) to pixels of the output view."""
        cam = _camera_from_key(self._key)
        xy = np.asarray(cam.cam_from_img(np.asarray(uv, dtype=np.float64).reshape(-1, 2)), dtype=np.float64)
        return xy @ self.K[:2, :2].T + self.K[:2, 2]
