"""The compiled kernels of the grouping stage (``h2g_points.train._grouping_core``, from
``h2g_points/train/csrc/grouping.cpp``) behind functions on torch tensors, each with the pure-torch
code it replaces as the fallback and the specification (tests compare both).

The core is optional: without it (not built) every caller takes the torch path, which computes the
same values more slowly. ``H2G_GROUPING_CORE=0`` in the environment forces the torch path.
"""

from __future__ import annotations

import os

import torch

_CORE: object | None = None
_TRIED = False


def core():
    """The compiled module, or None when it is not built (or disabled by ``H2G_GROUPING_CORE=0``)."""
    global _CORE, _TRIED
    if os.environ.get("H2G_GROUPING_CORE", "1") == "0":
        return None
    if not _TRIED:
        _TRIED = True
        try:
            from h2g_points.train import _grouping_core
        except ImportError:
            _grouping_core = None
        _CORE = _grouping_core
    return _CORE


def _suffix(dtype: torch.dtype) -> str | None:
    return {torch.float32: "f32", torch.float64: "f64"}.get(dtype)


def leaf_angle(a, r2, s0, p0, rp, inv, c: float, tau: float, rel: float, dtype: torch.dtype, grad: bool):
    """The leaf angle term with the compiled kernel: ``(loss, g_a [B,M], coef [B], g_p0 [M], g_rp [M])``
    for an upstream gradient of 1 (``None`` gradients without ``grad``), or None without the core.
    ``a, r2, s0, p0, rp`` float64, ``inv`` int64; gradients in ``dtype``. See :class:`losses._RayTerms`."""
    mod, sfx = core(), _suffix(dtype)
    if mod is None or sfx is None:
        return None
    B, M = a.shape
    g_a = torch.empty((B, M) if grad else (0, 0), dtype=dtype)
    coef = torch.empty(B if grad else 0, dtype=dtype)
    g_p0 = torch.empty(M if grad else 0, dtype=dtype)
    g_rp = torch.empty(M if grad else 0, dtype=dtype)
    np_ = [t.detach().contiguous().numpy() for t in (a, r2, s0, p0, rp)]
    loss = getattr(mod, f"leaf_angle_{sfx}")(
        *np_,
        inv.contiguous().numpy(),
        float(c),
        float(tau),
        float(rel),
        bool(grad),
        g_a.numpy(),
        coef.numpy(),
        g_p0.numpy(),
        g_rp.numpy(),
        torch.get_num_threads(),
    )
    if not grad:
        return loss, None, None, None, None
    return loss, g_a, coef, g_p0, g_rp


def scatter_rows(grad_h: torch.Tensor, local: torch.Tensor, w: torch.Tensor, n_rows: int) -> torch.Tensor:
    """``out[r] = sum over (b, k) with local[b, k] == r of w[b, k] grad_h[b]`` for ``r < n_rows``
    (``local == n_rows`` is padding): ``[n_rows, d]``."""
    mod, sfx = core(), _suffix(grad_h.dtype)
    if mod is not None and sfx is not None and w.dtype == grad_h.dtype:
        out = grad_h.new_zeros(n_rows, grad_h.shape[1])
        getattr(mod, f"scatter_rows_{sfx}")(
            grad_h.detach().contiguous().numpy(),
            local.to(torch.int64).contiguous().numpy(),
            w.contiguous().numpy(),
            out.numpy(),
        )
        return out
    out = grad_h.new_zeros(n_rows + 1, grad_h.shape[1])
    local_t, w_t = local.t().contiguous(), w.t().contiguous()
    for k in range(local_t.shape[0]):
        out.index_add_(0, local_t[k], grad_h * w_t[k].unsqueeze(1))
    return out[:n_rows]


def row_adam(param, exp_avg, exp_avg_sq, row_steps, rows, grad_rows, lr, b1, b2, eps, wd) -> bool:
    """Adam on ``rows`` in place with the compiled kernel; False (nothing done) without it."""
    mod, sfx = core(), _suffix(param.dtype)
    if mod is None or sfx is None or grad_rows.dtype != param.dtype:
        return False
    if not all(t.is_contiguous() for t in (param, exp_avg, exp_avg_sq, row_steps)):
        return False
    getattr(mod, f"row_adam_{sfx}")(
        param.detach().numpy(),
        exp_avg.numpy(),
        exp_avg_sq.numpy(),
        row_steps.numpy(),
        rows.to(torch.int64).contiguous().numpy(),
        grad_rows.detach().contiguous().numpy(),
        float(lr),
        float(b1),
        float(b2),
        float(eps),
        float(wd),
        torch.get_num_threads(),
    )
    return True
