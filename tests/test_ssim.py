"""The colour stage's SSIM: the compiled kernel against its torch specification, gradients in float64."""

from __future__ import annotations

import pytest
import torch

from h2g_points.train import ssim as ssim_mod
from h2g_points.train.ssim import gaussian_window, ssim, ssim_torch

needs_core = pytest.mark.skipif(not ssim_mod.core_available(), reason="the SSIM kernel is not built")


def _pair(h, w, c, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    y = torch.rand(h, w, c, generator=g, dtype=dtype)
    x = (y + 0.15 * torch.randn(h, w, c, generator=g, dtype=dtype)).clamp(0, 1)
    return x, y


@needs_core
@pytest.mark.parametrize("shape", [(37, 53, 3), (12, 9, 1), (64, 48, 4), (5, 30, 3)])
def test_kernel_matches_torch_float64(shape):
    x, y = _pair(*shape, torch.float64, seed=sum(shape))
    xa = x.clone().requires_grad_(True)
    xb = x.clone().requires_grad_(True)
    va, vb = ssim(xa, y), ssim_torch(xb, y)
    assert abs(va.detach().item() - vb.detach().item()) < 1e-12
    va.backward()
    vb.backward()
    assert torch.allclose(xa.grad, xb.grad, rtol=1e-9, atol=1e-14)


@needs_core
def test_kernel_matches_torch_float32():
    x, y = _pair(120, 160, 3, torch.float32, seed=1)
    xa = x.clone().requires_grad_(True)
    xb = x.clone().requires_grad_(True)
    va, vb = ssim(xa, y), ssim_torch(xb, y)
    assert va.dtype == torch.float32
    assert abs(va.detach().item() - vb.detach().item()) < 1e-6
    (2.5 * va).backward()
    (2.5 * vb).backward()
    err = (xa.grad - xb.grad).abs().max() / xb.grad.abs().max()
    assert err < 1e-4


@needs_core
def test_gradcheck_float64():
    x, y = _pair(9, 13, 2, torch.float64, seed=3)
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: ssim(t, y), (x,), eps=1e-6, atol=1e-8)


@needs_core
def test_uneven_window_is_the_adjoint():
    """An asymmetric window (not SSIM's, but the kernel takes any odd one): the backward must use the
    reversed taps, which a symmetric window would not reveal."""
    x, y = _pair(11, 17, 3, torch.float64, seed=5)
    g = torch.tensor([0.1, 0.5, 0.2, 0.15, 0.05], dtype=torch.float64)
    xa = x.clone().requires_grad_(True)
    xb = x.clone().requires_grad_(True)
    ssim(xa, y, g).backward()
    ssim_torch(xb, y, g).backward()
    assert torch.allclose(xa.grad, xb.grad, rtol=1e-9, atol=1e-14)


def test_identical_images_and_fallbacks(monkeypatch):
    x, _ = _pair(20, 24, 3, torch.float32, seed=7)
    assert abs(float(ssim(x, x)) - 1.0) < 1e-5
    # a target that needs a gradient takes the torch path, and so does H2G_COLOUR_CORE=0
    y = x.flip(0).clone().requires_grad_(True)
    v = ssim(x, y)
    v.backward()
    assert y.grad is not None and float(y.grad.abs().sum()) > 0
    monkeypatch.setenv("H2G_COLOUR_CORE", "0")
    assert not ssim_mod.core_available()
    assert abs(float(ssim(x, x.flip(1))) - float(ssim_torch(x, x.flip(1)))) < 1e-7
    assert torch.equal(gaussian_window(), gaussian_window(11, 1.5))
