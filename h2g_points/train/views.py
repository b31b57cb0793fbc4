"""Per-view helpers shared by training, export and evaluation: scaled intrinsics and images, and
the top-K contributors of every pixel rendered once through the splats."""

from __future__ import annotations

import numpy as np
import torch

from h2g_points.render.cameras import camera_tensors, scaled_K  # noqa: F401  (their documented place was here)


def scaled_size(view, scale: float) -> tuple[int, int]:
    return max(1, int(round(view.width * scale))), max(1, int(round(view.height * scale)))


def view_image(view, width: int, height: int) -> torch.Tensor:
    """The view's photo as float32 ``[H, W, 3]`` in [0, 1] at the requested size."""
    import cv2

    img = view.image
    if img.shape[1] != width or img.shape[0] != height:
        interp = cv2.INTER_AREA if width < img.shape[1] else cv2.INTER_LINEAR
        img = cv2.resize(img, (width, height), interpolation=interp)
    return torch.from_numpy(np.ascontiguousarray(img)).float().div_(255.0)


@torch.no_grad()
def render_topk(
    splats, view, top_k: int = 8, width: int | None = None, height: int | None = None, *, camera_dtype=None
):
    """``ids [H,W,K]`` int64 (-1 padding), ``weights [H,W,K]`` and ``alpha [H,W]`` (torch) of one view.

    The one place where a view's top-K contributors are rendered (training's ray pools, the grouping
    field's ray features, the export's label renders and pixel queries). ``width``/``height`` default
    to the view's size (intrinsics scaled accordingly). The rasteriser reads the camera in float64;
    ``camera_dtype`` is the dtype the camera is handed over in (default: the splats', as training
    does; the export hands it over in float64). Without the compiled core the torch reference renders.
    """
    from h2g_points.render import core_available, rasterize

    width = width or view.width
    height = height or view.height
    cam, K = camera_tensors(view, width, height, dtype=camera_dtype or splats.means.dtype)
    ones = torch.ones(len(splats), 1, dtype=splats.means.dtype)
    out = rasterize(
        splats.means,
        splats.quats,
        splats.scales,
        splats.opacities,
        ones,
        cam,
        K,
        int(width),
        int(height),
        top_k=top_k,
        backend="cpp" if core_available() else "torch",
    )
    return out.ids, out.weights, out.alpha
