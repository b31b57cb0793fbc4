"""A view's camera for the rasteriser at any image size: intrinsics scaled to ``width x height`` and
the (cam_from_world, K) tensors that :func:`h2g_points.render.rasterize` takes. Every stage that
renders a view (supervision's geometry, training, export) goes through here."""

from __future__ import annotations

import numpy as np
import torch


def scaled_K(view, width: int, height: int) -> np.ndarray:
    """Intrinsics for the view resized to ``width x height`` (continuous pixel coordinates with
    centres at +0.5 scale linearly, so fx, cx scale by width ratio and fy, cy by height ratio)."""
    sx, sy = width / view.width, height / view.height
    K = np.array(view.K, dtype=np.float64).copy()
    K[0, :] *= sx
    K[1, :] *= sy
    K[2, :] = (0.0, 0.0, 1.0)
    return K


def camera_tensors(view, width: int, height: int, dtype=torch.float32):
    """``(cam_from_world [4, 4], K [3, 3])`` of the view at ``width x height``, as ``dtype`` tensors."""
    return (
        torch.as_tensor(np.asarray(view.cam_from_world, dtype=np.float64), dtype=dtype),
        torch.as_tensor(scaled_K(view, width, height), dtype=dtype),
    )
