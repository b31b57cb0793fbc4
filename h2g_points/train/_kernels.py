"""The compiled kernels of the grouping stage (``h2g_points.train._grouping_core``, from
``h2g_points/train/csrc/grouping.cpp``) behind functions on torch tensors, each with the pure-torch
code it replaces as the fallback and the specification (tests compare both).

The core is optional: without it (not built) every caller takes the torch path, which computes the
same values more slowly. ``H2G_GROUPING_CORE=0`` in the environment forces the torch path.
"""

from __future__ import annotations

import torch

from h2g_points.utils.native import optional_core


def core():
    """The compiled module, or None when it is not built (or disabled by ``H2G_GROUPING_CORE=0``)."""
    return optional_core("h2g_points.train._grouping_core", "H2G_GROUPING_CORE")


def core_available() -> bool:
    """Whether the compiled grouping kernels can be imported (``H2G_GROUPING_CORE=0`` says no)."""
    return core() is not None


def _kernel(name: str, dtype: torch.dtype):
    """The compiled ``{name}_f32`` / ``{name}_f64`` for ``dtype``, or None (no core, another dtype, or
    a stale build without that kernel)."""
    mod = core()
    sfx = {torch.float32: "f32", torch.float64: "f64"}.get(dtype)
    if mod is None or sfx is None:
        return None
    return getattr(mod, f"{name}_{sfx}", None)


def leaf_angle(a, r2, s0, p0, rp, inv, c: float, tau: float, rel: float, dtype: torch.dtype, grad: bool):
    """The leaf angle term with the compiled kernel: ``(loss, g_a [B,M], coef [B], g_p0 [M], g_rp [M])``
    for an upstream gradient of 1 (``None`` gradients without ``grad``), or None without the core.
    ``a, r2, s0, p0, rp`` float64, ``inv`` int64; gradients in ``dtype``. See :class:`losses._RayTerms`."""
    fn = _kernel("leaf_angle", dtype)
    if fn is None:
        return None
    B, M = a.shape
    g_a = torch.empty((B, M) if grad else (0, 0), dtype=dtype)
    coef = torch.empty(B if grad else 0, dtype=dtype)
    g_p0 = torch.empty(M if grad else 0, dtype=dtype)
    g_rp = torch.empty(M if grad else 0, dtype=dtype)
    np_ = [t.detach().contiguous().numpy() for t in (a, r2, s0, p0, rp)]
    loss = fn(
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


def ray_stats(ss: torch.Tensor, inv: torch.Tensor, M: int):
    """``(ss64 [B,D], r [B], V [M,D])`` float64: the batch cast to float64, its norms (floored at
    ``sqrt(NORM_SQ_FLOOR)``) and the per-leaf sums of its rows, in one pass (or torch)."""
    from h2g_points.geometry.lorentz import NORM_SQ_FLOOR

    fn = _kernel("ray_stats", ss.dtype)
    if fn is not None:
        x = ss.detach().contiguous()
        ss64 = torch.empty(x.shape, dtype=torch.float64)
        r = torch.empty(x.shape[0], dtype=torch.float64)
        V = torch.empty(M, x.shape[1], dtype=torch.float64)
        fn(x.numpy(), inv.contiguous().numpy(), ss64.numpy(), r.numpy(), V.numpy())
        return ss64, r, V
    ss64 = ss.detach().double()
    r = torch.linalg.vector_norm(ss64, dim=-1).clamp_min_(NORM_SQ_FLOOR**0.5)
    return ss64, r, ss64.new_zeros(M, ss.shape[1]).index_add_(0, inv, ss64)


def scatter_rows(grad_h: torch.Tensor, local: torch.Tensor, w: torch.Tensor, n_rows: int) -> torch.Tensor:
    """``out[r] = sum over (b, k) with local[b, k] == r of w[b, k] grad_h[b]`` for ``r < n_rows``
    (``local == n_rows`` is padding): ``[n_rows, d]``."""
    fn = _kernel("scatter_rows", grad_h.dtype)
    if fn is not None and w.dtype == grad_h.dtype:
        out = grad_h.new_zeros(n_rows, grad_h.shape[1])
        fn(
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
    fn = _kernel("row_adam", param.dtype)
    if fn is None or grad_rows.dtype != param.dtype:
        return False
    if not all(t.is_contiguous() for t in (param, exp_avg, exp_avg_sq, row_steps)):
        return False
    fn(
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
