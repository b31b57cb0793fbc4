"""SSIM of the colour stage's loss: the mean structural similarity of two ``[H, W, C]`` images with
an 11x11 Gaussian window (sigma 1.5, applied separably, zero padding), as 3DGS uses it.

:func:`ssim` runs the compiled kernel (``h2g_points.train._colour_core``, from
``h2g_points/train/csrc/ssim.cpp``: the five filtered maps, the per-pixel SSIM and its derivatives in
one pass, three filtered maps for the backward) when it is built and the target needs no gradient;
:func:`ssim_torch` is the pure-torch specification it replaces (depthwise convolutions; 10-20x slower
on the CPU, forward and backward together, at the colour stage's image sizes). ``H2G_COLOUR_CORE=0``
in the environment forces the torch path. The two agree to float rounding (tests compare them).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from h2g_points.utils.native import optional_core

C1, C2 = 0.01**2, 0.03**2


def _core():
    return optional_core("h2g_points.train._colour_core", "H2G_COLOUR_CORE")


def core_available() -> bool:
    """Whether the compiled SSIM kernel can be imported (``H2G_COLOUR_CORE=0`` says no)."""
    return _core() is not None


def gaussian_window(size: int = 11, sigma: float = 1.5, dtype=torch.float32) -> torch.Tensor:
    """The 1-D Gaussian of SSIM's 11x11 window (the 2-D window is its outer product)."""
    x = torch.arange(size, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def _blur(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian filter of ``x [1, C, H, W]`` with zero padding (same as the 2-D window)."""
    c, k = x.shape[1], g.numel()
    pad = k // 2
    x = F.conv2d(x, g.view(1, 1, 1, k).expand(c, 1, 1, k), padding=(0, pad), groups=c)
    return F.conv2d(x, g.view(1, 1, k, 1).expand(c, 1, k, 1), padding=(pad, 0), groups=c)


def ssim_torch(a: torch.Tensor, b: torch.Tensor, window: torch.Tensor | None = None) -> torch.Tensor:
    """Mean SSIM of two images ``[H, W, C]`` in [0, 1] in torch (the specification of :func:`ssim`)."""
    g = window if window is not None else gaussian_window(dtype=a.dtype)
    x = a.permute(2, 0, 1)[None]
    y = b.permute(2, 0, 1)[None]
    # the five filtered maps in one batched call: mu_x, mu_y, E[x^2], E[y^2], E[xy]
    stats = _blur(torch.cat([x, y, x * x, y * y, x * y], dim=1), g)
    c = x.shape[1]
    mu_x, mu_y, exx, eyy, exy = stats.split(c, dim=1)
    sxx = exx - mu_x**2
    syy = eyy - mu_y**2
    sxy = exy - mu_x * mu_y
    s = ((2 * mu_x * mu_y + C1) * (2 * sxy + C2)) / ((mu_x**2 + mu_y**2 + C1) * (sxx + syy + C2))
    return s.mean()


class _SsimFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a, b, g, threads):
        core = _core()
        sfx = "f32" if a.dtype == torch.float32 else "f64"
        h, w, c = a.shape
        grad = a.requires_grad
        maps = [torch.empty((c, h, w) if grad else (0, 0, 0), dtype=a.dtype) for _ in range(3)]
        x, y, gg = (t.detach().contiguous() for t in (a, b, g))
        value = getattr(core, f"ssim_fwd_{sfx}")(
            x.numpy(), y.numpy(), gg.numpy(), C1, C2, grad, *(m.numpy() for m in maps), threads
        )
        ctx.save_for_backward(x, y, gg, *maps)
        ctx.threads, ctx.sfx = threads, sfx
        return torch.tensor(value, dtype=a.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        x, y, gg, dmx, dexx, dexy = ctx.saved_tensors
        dx = torch.empty_like(x)
        getattr(_core(), f"ssim_bwd_{ctx.sfx}")(
            x.numpy(), y.numpy(), gg.numpy(), dmx.numpy(), dexx.numpy(), dexy.numpy(),
            float(grad_out), dx.numpy(), ctx.threads,
        )  # fmt: skip
        return dx, None, None, None


def ssim(a: torch.Tensor, b: torch.Tensor, window: torch.Tensor | None = None) -> torch.Tensor:
    """Mean SSIM of two images ``[H, W, C]`` in [0, 1] (11x11 Gaussian window, sigma 1.5), differentiable
    with respect to ``a``. The compiled kernel when it applies (CPU float32/float64 tensors of one dtype,
    an odd window, ``b`` without gradient), else :func:`ssim_torch`."""
    g = window if window is not None else gaussian_window(dtype=a.dtype)
    use_core = (
        _core() is not None
        and a.dim() == 3
        and a.shape == b.shape
        and a.dtype in (torch.float32, torch.float64)
        and a.dtype == b.dtype == g.dtype
        and a.device.type == b.device.type == "cpu"
        and g.dim() == 1
        and g.numel() % 2 == 1
        and g.numel() <= 31
        and not b.requires_grad
        and not g.requires_grad
    )
    if not use_core:
        return ssim_torch(a, b, window)
    return _SsimFn.apply(a, b, g, max(1, torch.get_num_threads()))
