"""Differentiable alpha compositing of 3D Gaussian splats on the CPU.

    from h2g_points.render import rasterize
    out = rasterize(means, quats, scales, opacities, values, cam_from_world, K, width, height,
                    near=0.01, background=None, top_k=0, backend="cpp")
    out.values [H, W, C], out.alpha [H, W], out.depth [H, W]   (differentiable)
    out.ids [H, W, K] int64 (-1 padding), out.weights [H, W, K]  (top_k = K > 0, not differentiable)

Three layers as in gsplat: this module validates the inputs and makes them contiguous; ``_wrapper``
holds the ``torch.autograd.Function`` around the C++ core ``_core`` (paired forward/backward kernels on
raw buffers, OpenMP, no torch); ``_torch_impl`` is the pure-torch reference, the specification
(``backend="torch"``). What is computed (projection, tiles, cut-offs) is described in ``_torch_impl``.

The C++ core uses ``torch.get_num_threads()`` OpenMP threads. When the cores are busy with other work,
fewer threads are faster: every parallel region waits for a descheduled thread (the pipeline's
``num_threads: 0`` picks the count from the free cores, :mod:`h2g_points.utils.threads`).
Memory: the backward keeps one [N, C] gradient buffer per extra thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral, Real

import numpy as np
import torch

from h2g_points.errors import InputError
from h2g_points.render import _torch_impl
from h2g_points.render._constants import DEPTH_ALPHA_FLOOR

__all__ = ["RasterOutput", "core_available", "rasterize"]

_FLOATS = (torch.float32, torch.float64)


@dataclass
class RasterOutput:
    """What :func:`rasterize` returns."""

    values: torch.Tensor  # [H, W, C] sum_i w_i values_i + T * background
    alpha: torch.Tensor  # [H, W] 1 - T (T: final transmittance)
    depth: torch.Tensor  # [H, W] expected depth sum_i w_i z_i / alpha (0 where alpha = 0)
    ids: torch.Tensor | None = None  # [H, W, K] int64 splat index, -1 padding (top_k > 0 only)
    weights: torch.Tensor | None = None  # [H, W, K] w_i = alpha_i T_i, decreasing, 0 padding


def core_available() -> bool:
    """Whether the compiled C++ core can be imported."""
    from h2g_points.render import _wrapper

    return _wrapper.load_core(required=False) is not None


def _shape(t) -> str:
    return str(list(t.shape))


def _tensor(name: str, x) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(x)
    elif not isinstance(x, torch.Tensor):
        try:
            x = torch.as_tensor(x)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise InputError(f"{name} must be a tensor or array, got {type(x).__name__}") from exc
    if x.dtype not in _FLOATS:
        raise InputError(f"{name} must be float32 or float64, got {x.dtype}")
    return x


def _check_numbers_torch(means, quats, scales, opacities, values) -> list[int]:
    """The counts of ``_core.check_splats``, computed with torch (any device)."""
    with torch.no_grad():
        counts = [int((~torch.isfinite(t)).sum()) for t in (means, quats, scales, opacities, values)]
        counts.append(int((scales < 0).sum()))
        counts.append(int(((opacities < 0) | (opacities > 1)).sum()))
        counts.append(int((quats.square().sum(dim=1) == 0).sum()))
    return counts


def _raise_for_counts(counts, tensors: dict) -> None:
    for (name, t), bad in zip(tensors.items(), counts[:5]):
        if bad:
            raise InputError(f"{name} must be finite, found {bad} non-finite entries in {_shape(t)}")
    if counts[5]:
        raise InputError(f"scales must be >= 0, found {counts[5]} negative entries")
    if counts[6]:
        raise InputError(f"opacities must lie in [0, 1], found {counts[6]} outside")
    if counts[7]:
        raise InputError(f"quats must have a non-zero norm, found {counts[7]} zero")


def _camera(cam_from_world, K) -> tuple[np.ndarray, np.ndarray]:
    def as_f64(name, x, shape):
        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().numpy()
        try:
            a = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{name} must be a {list(shape)} float array, got {type(x).__name__}") from exc
        if a.shape != shape:
            raise InputError(f"{name} must be {list(shape)}, got {list(a.shape)}")
        if not np.isfinite(a).all():
            raise InputError(f"{name} must be finite, got {a.tolist()}")
        return np.ascontiguousarray(a)

    vm = as_f64("cam_from_world", cam_from_world, (4, 4))
    if not np.array_equal(vm[3], [0.0, 0.0, 0.0, 1.0]):
        raise InputError(f"cam_from_world must have last row [0, 0, 0, 1], got {vm[3].tolist()}")
    k = as_f64("K", K, (3, 3))
    if not (
        k[0, 0] > 0 and k[1, 1] > 0 and k[0, 1] == 0 and k[1, 0] == 0 and np.array_equal(k[2], [0, 0, 1])
    ):
        raise InputError(
            f"K must be pinhole intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {k.tolist()}"
        )
    return vm, k


def _int(name: str, x, low: int) -> int:
    if isinstance(x, bool) or not isinstance(x, Integral):
        raise InputError(f"{name} must be an int >= {low}, got {x!r}")
    if int(x) < low:
        raise InputError(f"{name} must be an int >= {low}, got {int(x)}")
    return int(x)


def rasterize(
    means,  # [N, 3] world
    quats,  # [N, 4] (w, x, y, z), normalised inside
    scales,  # [N, 3] >= 0
    opacities,  # [N] in [0, 1]
    values,  # [N, C], C >= 1
    cam_from_world,  # [4, 4] OpenCV axes (x right, y down, z forward)
    K,  # [3, 3] pinhole intrinsics (pixel centres at +0.5, COLMAP)
    width: int,
    height: int,
    *,
    near: float = 0.01,
    background=None,  # [C] or None (zeros)
    top_k: int = 0,
    backend: str = "cpp",
) -> RasterOutput:
    """Alpha-composite the splats' ``values`` into an image, differentiably.

    ``out.values``, ``out.alpha`` and ``out.depth`` are differentiable with respect to ``means``,
    ``quats``, ``scales``, ``opacities``, ``values`` (and ``background``). The five splat tensors must
    share one dtype, float32 or float64; the outputs have it too. ``cam_from_world`` and ``K`` are
    constants (any float dtype, read in float64). With ``top_k = K > 0`` the K largest compositing
    weights of every pixel and their splat indices are returned too (detached). ``backend="cpp"`` uses
    the compiled core with ``torch.get_num_threads()`` threads; ``backend="torch"`` is the slow
    reference. Bad input raises :class:`~h2g_points.errors.InputError` (a ``ValueError``).
    """
    if backend not in ("cpp", "torch"):
        raise InputError(f"backend must be 'cpp' or 'torch', got {backend!r}")
    means = _tensor("means", means)
    if means.dim() != 2 or means.shape[1] != 3:
        raise InputError(f"means must be [N, 3], got {_shape(means)}")
    n = means.shape[0]
    dtype = means.dtype
    named = {
        "quats": (quats, 4),
        "scales": (scales, 3),
        "opacities": (opacities, None),
        "values": (values, 0),
    }
    ts = {}
    for name, (x, cols) in named.items():
        t = _tensor(name, x)
        if cols is None:
            ok, want = t.dim() == 1 and t.shape[0] == n, f"[N] with N={n} matching means"
        elif cols == 0:
            ok, want = (
                t.dim() == 2 and t.shape[0] == n and t.shape[1] >= 1,
                f"[N, C] with N={n} matching means, C >= 1",
            )
        else:
            ok, want = t.dim() == 2 and t.shape == (n, cols), f"[N, {cols}] with N={n} matching means"
        if not ok:
            raise InputError(f"{name} must be {want}, got {_shape(t)}")
        if t.dtype != dtype:
            raise InputError(f"{name} must have the dtype of means ({dtype}), got {t.dtype}")
        if t.device != means.device:
            raise InputError(f"{name} must be on the device of means ({means.device}), got {t.device}")
        ts[name] = t
    quats, scales, opacities, values = ts["quats"], ts["scales"], ts["opacities"], ts["values"]
    if backend == "cpp":
        from h2g_points.render import _wrapper

        if means.device.type != "cpu":
            raise InputError(f"backend='cpp' needs CPU tensors, got means on {means.device}")
        means, quats, scales, opacities, values = (
            t.contiguous() for t in (means, quats, scales, opacities, values)
        )
        counts = _wrapper.check_splats(means, quats, scales, opacities, values)
    else:
        counts = _check_numbers_torch(means, quats, scales, opacities, values)
    _raise_for_counts(
        counts, {"means": means, "quats": quats, "scales": scales, "opacities": opacities, "values": values}
    )
    vm, k = _camera(cam_from_world, K)
    width = _int("width", width, 1)
    height = _int("height", height, 1)
    if isinstance(near, bool) or not isinstance(near, Real) or not (math.isfinite(near) and near > 0):
        raise InputError(f"near must be a finite number > 0, got {near!r}")
    top_k = _int("top_k", top_k, 0)
    n_ch = values.shape[1]
    if background is not None:
        background = _tensor("background", background)
        if background.shape != (n_ch,):
            raise InputError(
                f"background must be [C] with C={n_ch} matching values, got {_shape(background)}"
            )
        if not bool(torch.isfinite(background).all()):
            raise InputError(f"background must be finite, got {background.tolist()}")
        background = background.to(dtype=dtype, device=means.device)

    if backend == "torch":
        cam = _torch_impl.make_camera(vm, k, width, height, float(near), dtype)
        cam.rot, cam.trans = cam.rot.to(means.device), cam.trans.to(means.device)
        color, t_final, depth_sum, ids, weights = _torch_impl.rasterize(
            means, quats, scales, opacities, values, cam, top_k=top_k
        )
    else:
        color, t_final, depth_sum, ids, weights = _wrapper.rasterize_cpp(
            means, quats, scales, opacities, values, vm, k, width, height, float(near), top_k
        )

    alpha = 1 - t_final
    out_values = color if background is None else color + t_final[..., None] * background
    depth = depth_sum / alpha.clamp_min(DEPTH_ALPHA_FLOOR)
    if top_k:
        return RasterOutput(out_values, alpha, depth, ids, weights)
    return RasterOutput(out_values, alpha, depth)
