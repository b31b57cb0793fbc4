"""Region descriptors of the leaves, l2-normalised (``supervision.descriptors``; paper Sec. 3.1).

- ``dino``: a DINOv2 (``Dinov2Model``) or DINOv3 (``DINOv3ViTModel``) checkpoint from a local folder
  through transformers; the patch feature map is mean-pooled over the patches a leaf covers (each
  patch weighted by the fraction of it the leaf covers) and l2-normalised, as the paper's z_a.
- ``folder``: precomputed feature maps ``<stem>.npy`` [h, w, D] or ``<stem>.npz`` (``features``),
  pooled the same way.
- ``builtin`` (default, no weights): per-leaf statistics of the image itself -- mean and spread of
  CIE Lab colour, gradient energy at two scales, a gradient-orientation histogram, and the leaf's
  centroid and extent -- each dimension standardised over the image's leaves, blocks weighted,
  l2-normalised. Honest about being weaker: it knows what a region looks like, not what it *is*, so
  two parts of one object that differ in colour (a lid and a body) look unrelated to it, and two
  objects of one colour look alike; DINO's features carry the semantics that the paper relies on.

Affinities are ``W = max(0, Z Z^T)`` (:func:`affinity`).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from h2g_points.errors import InputError

_BLOCK_WEIGHTS = {"colour": 1.0, "texture": 0.6, "position": 0.6}
_DESCRIPTOR_SIDE = 400
"""builtin statistics are computed on an image subsampled to about this longer side."""


def l2_normalize(z: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    return z / np.maximum(np.linalg.norm(z, axis=-1, keepdims=True), eps)


def affinity(z: np.ndarray) -> np.ndarray:
    """W [L, L] = max(0, z_u . z_v) of l2-normalised descriptors ``z`` [L, D]."""
    return np.maximum(0.0, z @ z.T)


def pool_feature_map(feat: np.ndarray, labels: np.ndarray, n_leaves: int) -> np.ndarray:
    """Mean of a feature map ``feat`` [h, w, D] over each leaf of ``labels`` [H, W], l2-normalised.

    The grid is laid over the image by relative position (patch (i, j) covers rows i*H/h..(i+1)*H/h);
    every patch counts with the number of the leaf's pixels inside it. Returns float32 [L, D].
    """
    h, w, D = feat.shape
    H, W = labels.shape
    pi = np.minimum((np.arange(H) * h) // H, h - 1)
    pj = np.minimum((np.arange(W) * w) // W, w - 1)
    patch = (pi[:, None] * w + pj[None, :]).ravel()
    lab = labels.ravel()
    ok = lab >= 0
    counts = np.bincount(lab[ok].astype(np.int64) * (h * w) + patch[ok], minlength=n_leaves * h * w)
    C = counts.reshape(n_leaves, h * w).astype(np.float64)
    z = C @ feat.reshape(h * w, D).astype(np.float64)
    z /= np.maximum(C.sum(axis=1, keepdims=True), 1.0)
    return l2_normalize(z).astype(np.float32)


def geometry_statistics(labels: np.ndarray, n_leaves: int, geometry) -> np.ndarray:
    """float64 [L, 10] raw geometric statistics of every leaf from the view's rendered geometry: mean
    world normal (3), spread of log depth (1), 3D centroid (3) and extent (per-axis spread, 3) of the
    leaf's back-projected pixels. Leaves without a rendered surface get the mean over the others."""
    import cv2

    h, w = geometry.shape
    if labels.shape != (h, w):
        labels = cv2.resize(labels.astype(np.int32), (w, h), interpolation=cv2.INTER_NEAREST)
    flat = labels.ravel()
    ok = (flat >= 0) & geometry.valid.ravel()
    idx = flat[ok].astype(np.int64)
    cnt = np.bincount(idx, minlength=n_leaves).astype(np.float64)
    n = np.maximum(cnt, 1.0)

    def mean(x):
        return np.bincount(idx, weights=np.asarray(x, np.float64).ravel()[ok], minlength=n_leaves) / n

    cols = [mean(geometry.normals[..., c]) for c in range(3)]
    logd = np.log(np.maximum(geometry.depth, 1e-12))
    m = mean(logd)
    cols.append(np.sqrt(np.maximum(mean(logd * logd) - m * m, 0.0)))
    centre = [mean(geometry.points[..., c]) for c in range(3)]
    cols += centre
    for c in range(3):
        p = geometry.points[..., c].astype(np.float64)
        cols.append(np.sqrt(np.maximum(mean(p * p) - centre[c] ** 2, 0.0)))
    X = np.stack(cols, axis=1)
    seen = cnt > 0
    if seen.any() and not seen.all():
        X[~seen] = X[seen].mean(axis=0)
    return X


def _standardised(X: np.ndarray) -> np.ndarray:
    """Columns centred and scaled over the image's leaves, the block divided by sqrt(columns)."""
    X = X - X.mean(axis=0)
    X = X / np.maximum(X.std(axis=0), 1e-6)
    return X / np.sqrt(X.shape[1])


def builtin_descriptors(
    image: np.ndarray, labels: np.ndarray, n_leaves: int, geometry=None, geometry_weight: float = 1.0
) -> np.ndarray:
    """float32 [L, D] colour / texture / position statistics per leaf (see the module docstring);
    with ``geometry`` (a ViewGeometry) a block of :func:`geometry_statistics` weighted
    ``geometry_weight``."""
    H, W = labels.shape
    if n_leaves == 0:
        return np.zeros((0, 1), np.float32)
    geo = geometry_statistics(labels, n_leaves, geometry) if geometry is not None else None
    if image.shape[:2] != (H, W):
        image = cv2.resize(image, (W, H), interpolation=cv2.INTER_AREA)
    f = max(H, W) // _DESCRIPTOR_SIDE
    if f >= 2:  # statistics of a subsampled image: the same up to sampling, f^2 times cheaper
        image = cv2.resize(image, (W // f, H // f), interpolation=cv2.INTER_AREA)
        labels = labels[f // 2 :: f, f // 2 :: f][: H // f, : W // f]
        H, W = labels.shape
    lab = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)
    L = lab[..., 0]
    feats = {"colour": [], "texture": [], "position": []}
    flat = labels.ravel()
    ok = flat >= 0
    idx = flat[ok].astype(np.int64)
    n = np.maximum(np.bincount(idx, minlength=n_leaves).astype(np.float64), 1.0)

    def mean(x):
        return np.bincount(idx, weights=np.asarray(x, np.float64).ravel()[ok], minlength=n_leaves) / n

    for c in range(3):
        m = mean(lab[..., c])
        feats["colour"] += [m, np.sqrt(np.maximum(mean(lab[..., c] ** 2) - m * m, 0.0))]
    for sigma in (1.0, 3.0):
        g = cv2.GaussianBlur(L, (0, 0), sigma)
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
        mag = np.sqrt(gx * gx + gy * gy)
        feats["texture"].append(mean(mag))
        if sigma == 1.0:
            ang = np.arctan2(gy, gx) % np.pi
            for k in range(4):  # orientation energy in 4 bins
                sel = ((ang * 4 / np.pi).astype(np.int64) % 4) == k
                feats["texture"].append(mean(mag * sel))
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    ys /= max(H, W)
    xs /= max(H, W)
    for q in (xs, ys):
        m = mean(q)
        feats["position"] += [m, np.sqrt(np.maximum(mean(q * q) - m * m, 0.0))]
    blocks = []
    for name, cols in feats.items():  # standardised over this image's leaves
        blocks.append(_BLOCK_WEIGHTS[name] * _standardised(np.stack(cols, axis=1)))
    if geo is not None:
        blocks.append(geometry_weight * _standardised(geo))
    return l2_normalize(np.concatenate(blocks, axis=1)).astype(np.float32)


def read_feature_map(folder: str | os.PathLike, stem: str) -> np.ndarray:
    """float32 [h, w, D] precomputed feature map of image ``stem``."""
    folder = Path(folder)
    for cand in (folder / f"{stem}.npy", folder / f"{stem}.npz"):
        if cand.is_file():
            try:
                if cand.suffix == ".npy":
                    feat = np.load(cand)
                else:
                    with np.load(cand) as data:
                        if "features" not in data:
                            raise InputError(
                                f"{cand}: expected an array 'features' [h,w,D], found keys {sorted(data.files)}"
                            )
                        feat = data["features"]
            except (OSError, ValueError) as exc:
                if isinstance(exc, InputError):
                    raise
                raise InputError(f"{cand}: not a readable numpy file ({exc})") from None
            if feat.ndim != 3 or not np.issubdtype(feat.dtype, np.number) or not np.all(np.isfinite(feat)):
                raise InputError(f"{cand}: expected finite features [h,w,D], got {feat.dtype} {feat.shape}")
            return feat.astype(np.float32)
    raise InputError(f"{folder}: no feature map for image {stem!r} (expected {stem}.npy or {stem}.npz)")


# ----------------------------------------------------------------------------------------------
# dino

_MODELS: dict = {}


def load_dino(checkpoint: str, device: str = "cpu"):
    """(model, preprocessor settings) of a local Dinov2Model / DINOv3ViTModel folder, cached per process."""
    key = ("dino", checkpoint, device)
    if key in _MODELS:
        return _MODELS[key]
    folder = Path(checkpoint)
    if not checkpoint or not (folder / "config.json").exists():
        raise InputError(
            "supervision.dino_checkpoint: expected a local Dinov2Model or DINOv3ViTModel folder with "
            f"config.json (e.g. a download of facebook/dinov2-base), got {checkpoint!r}"
        )
    from h2g_points.errors import require
    from h2g_points.supervision.proposals import _read_preprocessor, torch_device

    transformers = require("transformers", "models", "DINO descriptors")
    model = transformers.AutoModel.from_pretrained(str(folder)).to(torch_device(device)).eval()
    kind = type(model).__name__
    if kind not in ("Dinov2Model", "Dinov2WithRegistersModel", "DINOv3ViTModel"):
        raise InputError(
            f"supervision.dino_checkpoint {checkpoint}: expected a Dinov2Model or DINOv3ViTModel, found {kind}"
        )
    _MODELS[key] = (model, _read_preprocessor(folder))
    return _MODELS[key]


def dino_feature_map(image: np.ndarray, cfg) -> np.ndarray:
    """float32 [h, w, D] patch features of a DINO model (the image's longer side ~ ``dino_max_side``)."""
    import torch

    model, pre = load_dino(cfg.dino_checkpoint, cfg.model_device)
    dev = next(model.parameters()).device
    conf = model.config
    p = int(conf.patch_size)
    H, W = image.shape[:2]
    s = cfg.dino_max_side / max(H, W)
    gh, gw = max(1, round(H * s / p)), max(1, round(W * s / p))
    x = cv2.resize(image, (gw * p, gh * p), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    mean = np.asarray(pre.get("image_mean", [0.485, 0.456, 0.406]), np.float32)
    std = np.asarray(pre.get("image_std", [0.229, 0.224, 0.225]), np.float32)
    x = (x.astype(np.float32) / 255.0 - mean) / std
    pixel_values = torch.from_numpy(x).permute(2, 0, 1)[None].to(dev)
    with torch.inference_mode():
        hidden = model(pixel_values=pixel_values).last_hidden_state[0]  # [1 + R + gh*gw, D]
    tokens = hidden[-gh * gw :]  # patch tokens come last (after CLS and register tokens)
    return tokens.reshape(gh, gw, -1).float().cpu().numpy()


def leaf_descriptors(
    image: np.ndarray, labels: np.ndarray, n_leaves: int, cfg, *, stem: str, geometry=None
) -> np.ndarray:
    """float32 [L, D] l2-normalised descriptor of every leaf from the configured source.

    ``geometry`` (a ViewGeometry, when ``supervision.geometry_descriptors`` is on): the geometric
    block joins the builtin descriptor's blocks, or is concatenated to the DINO / folder descriptor
    (weight ``geometry_descriptor_weight`` against the unit-norm model features)."""
    gw = float(getattr(cfg, "geometry_descriptor_weight", 1.0))
    if cfg.descriptors == "builtin":
        return builtin_descriptors(image, labels, n_leaves, geometry, gw)
    if cfg.descriptors == "dino":
        z = pool_feature_map(dino_feature_map(image, cfg), labels, n_leaves)
    elif cfg.descriptors == "folder":
        if not cfg.descriptors_path:
            raise InputError(
                "config key 'supervision.descriptors_path': expected a folder of feature maps for descriptors='folder', got ''"
            )
        z = pool_feature_map(read_feature_map(cfg.descriptors_path, stem), labels, n_leaves)
    else:
        raise InputError(f"config key 'supervision.descriptors': unknown source {cfg.descriptors!r}")
    if geometry is None or n_leaves == 0:
        return z
    g = _standardised(geometry_statistics(labels, n_leaves, geometry))
    return l2_normalize(np.concatenate([z.astype(np.float64), gw * g], axis=1)).astype(np.float32)
