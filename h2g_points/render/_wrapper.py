"""The thin autograd layer between torch tensors and the C++ core (``_core``, raw buffers, no torch).

``_RasterizeFn.forward`` runs ``project_fwd`` (EWA projection + tile footprints) and ``rasterize_fwd``
(binning, depth sort, front-to-back compositing, optional top-k); ``backward`` runs ``rasterize_bwd``
(back-to-front, recomputing alpha) then ``project_bwd``. Tensors cross as zero-copy numpy views.
"""

from __future__ import annotations

import numpy as np
import torch

from h2g_points.errors import MissingExtraError

_CORE = None
BUILD_HINT = (
    "the C++ rasteriser core h2g_points.render._core is not built: run "
    "`pip install --no-build-isolation -e .` in the repository root (needs a C++17 compiler, CMake and "
    "pybind11), or pass backend='torch' for the slow reference"
)


class CoreMissingError(MissingExtraError):
    """The compiled core is not importable; the message says how to build it."""

    def __init__(self, detail: str = ""):
        ImportError.__init__(self, BUILD_HINT + (f" ({detail})" if detail else ""))
        self.package = "h2g_points.render._core"
        self.extra = ""


def load_core(required: bool = True):
    """The ``_core`` extension module, or None / :class:`CoreMissingError` when it is not built."""
    global _CORE
    if _CORE is None:
        try:
            from h2g_points.render import _core
        except ImportError as exc:
            if required:
                raise CoreMissingError(str(exc)) from exc
            return None
        if not hasattr(_core, "rasterize_fwd"):
            if required:
                raise CoreMissingError("the installed _core is an old build without the kernels")
            return None
        _CORE = _core
    return _CORE


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().numpy()


class _RasterizeFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, opacities, values, vm, k, width, height, near, top_k, threads):
        core = load_core()
        mean2d, conic, depth, rect = core.project_fwd(
            _np(means), _np(quats), _np(scales), vm, k, width, height, near, threads
        )
        color, t_final, depth_sum, n_contrib, offsets, isect, ids, weights = core.rasterize_fwd(
            mean2d, conic, depth, _np(opacities), _np(values), rect, width, height, top_k, threads
        )
        ctx.core_state = (vm, k, width, height, near, threads, mean2d, conic, depth, rect, offsets, isect)
        ctx.save_for_backward(means, quats, scales, opacities, values)
        ctx.t_final_np, ctx.n_contrib = t_final, n_contrib
        ids_t = torch.from_numpy(ids)
        weights_t = torch.from_numpy(weights)
        ctx.mark_non_differentiable(ids_t, weights_t)
        return (
            torch.from_numpy(color),
            torch.from_numpy(t_final),
            torch.from_numpy(depth_sum),
            ids_t,
            weights_t,
        )

    @staticmethod
    def backward(ctx, v_color, v_t_final, v_depth_sum, _v_ids, _v_weights):
        core = load_core()
        means, quats, scales, opacities, values = ctx.saved_tensors
        vm, k, width, height, near, threads, mean2d, conic, depth, rect, offsets, isect = ctx.core_state
        dtype = means.dtype

        def cot(t, shape):
            if t is None:
                return np.zeros(shape, dtype=np.float32 if dtype == torch.float32 else np.float64)
            return np.ascontiguousarray(_np(t.to(dtype)))

        hw = (height, width)
        v_mean2d, v_conic, v_opac, v_values, v_depth = core.rasterize_bwd(
            mean2d,
            conic,
            depth,
            _np(opacities),
            _np(values),
            offsets,
            isect,
            ctx.t_final_np,
            ctx.n_contrib,
            cot(v_color, (*hw, values.shape[1])),
            cot(v_t_final, hw),
            cot(v_depth_sum, hw),
            width,
            height,
            threads,
        )
        need = ctx.needs_input_grad
        g_means = g_quats = g_scales = None
        if need[0] or need[1] or need[2]:
            v_means, v_quats, v_scales = core.project_bwd(
                _np(means),
                _np(quats),
                _np(scales),
                vm,
                k,
                width,
                height,
                near,
                rect,
                v_mean2d,
                v_conic,
                v_depth,
                threads,
            )
            g_means, g_quats, g_scales = (torch.from_numpy(a) for a in (v_means, v_quats, v_scales))
        g_opac = torch.from_numpy(v_opac) if need[3] else None
        g_values = torch.from_numpy(v_values) if need[4] else None
        return g_means, g_quats, g_scales, g_opac, g_values, None, None, None, None, None, None, None


def check_splats(means, quats, scales, opacities, values) -> list[int]:
    """One C++ pass over the inputs: non-finite counts of the five arrays, negative scales, opacities
    outside [0, 1], zero-norm quaternions (contiguous CPU tensors of one dtype)."""
    core = load_core()
    return core.check_splats(_np(means), _np(quats), _np(scales), _np(opacities), _np(values)).tolist()


def rasterize_cpp(means, quats, scales, opacities, values, vm, k, width, height, near, top_k):
    """Contiguous CPU tensors of one float dtype in; ``color, t_final, depth_sum, ids, weights`` out."""
    load_core()
    threads = max(1, torch.get_num_threads())
    return _RasterizeFn.apply(
        means, quats, scales, opacities, values, vm.astype(np.float64), k.astype(np.float64),
        width, height, near, top_k, threads,
    )  # fmt: skip
