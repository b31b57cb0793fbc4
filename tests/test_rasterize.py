"""The splat rasteriser: C++ core against the pure-torch reference, gradients, exact small cases,
top-k, edge cases and input validation."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import torch

from h2g_points.errors import InputError
from h2g_points.render import _constants, _torch_impl, core_available, rasterize

needs_core = pytest.mark.skipif(not core_available(), reason="C++ core not built (pip install -e .)")


def _rotation(angles) -> np.ndarray:
    ax, ay, az = angles
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rz = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def make_scene(
    n=300,
    width=48,
    height=40,
    channels=3,
    seed=0,
    dtype=torch.float64,
    opacity=(0.1, 0.95),
    scale=(0.02, 0.1),
    depth=(2.0, 5.0),
    extras=True,
    opaque=0.0,
):
    """Random splats in front of a rotated, translated camera, as (args, kwargs) for rasterize.

    With ``extras``: a splat behind the near plane, one straddling it, and a large splat outside the
    Jacobian's field-of-view clamp that still reaches the image. A fraction ``opaque`` of the splats
    has opacity 1 (so that alpha is clamped near their centres)."""
    g = np.random.default_rng(seed)
    f = 0.9 * width
    K = np.array([[f, 0, width / 2 + 0.3], [0, 1.05 * f, height / 2 - 0.2], [0, 0, 1]])
    z = g.uniform(*depth, n)
    x = (g.uniform(-0.6, 0.6, n) * width / f) * z
    y = (g.uniform(-0.6, 0.6, n) * height / f) * z
    cam_pts = np.stack([x, y, z], 1)
    scales = np.exp(g.uniform(math.log(scale[0]), math.log(scale[1]), (n, 3)))
    opac = g.uniform(*opacity, n)
    opac[: int(opaque * n)] = 1.0
    if extras:
        cam_pts = np.concatenate(
            [cam_pts, [[0.0, 0.0, -1.0], [0.01, 0.02, 0.005], [1.0 * depth[0], 0.0, depth[0]]]]
        )
        scales = np.concatenate([scales, [[0.1, 0.1, 0.1], [0.05, 0.05, 0.05], [1.2, 0.3, 0.4]]])
        opac = np.concatenate([opac, [0.5, 0.5, 0.6]])
    m = len(cam_pts)
    rot = _rotation(g.uniform(-0.3, 0.3, 3))
    trans = g.uniform(-0.5, 0.5, 3)
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3] = rot
    cam_from_world[:3, 3] = trans
    means = (cam_pts - trans) @ rot  # world = R^T (cam - t)
    quats = g.normal(size=(m, 4)) * g.uniform(0.5, 2.0, (m, 1))  # not normalised on purpose
    values = g.uniform(-1, 1, (m, channels))
    tensors = [torch.tensor(a, dtype=dtype) for a in (means, quats, scales, opac, values)]
    return tensors, (cam_from_world, K, width, height)


def run(tensors, cam, backend, cotangent_seed=1, **kw):
    """Render with gradients; returns (out, grads) for a random linear loss on values, alpha, depth."""
    leaves = [t.detach().clone().requires_grad_(True) for t in tensors]
    out = rasterize(*leaves, *cam, backend=backend, **kw)
    g = torch.Generator().manual_seed(cotangent_seed)
    dt = out.values.dtype

    def cot(t):  # drawn in float64 so that both dtypes see the same cotangents
        return torch.randn(t.shape, generator=g, dtype=torch.float64).to(dt)

    loss = (
        (out.values * cot(out.values)).sum()
        + (out.alpha * cot(out.alpha)).sum()
        + (out.depth * cot(out.depth)).sum()
    )
    loss.backward()
    return out, [t.grad for t in leaves]


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| relative to max |b| (b the reference)."""
    scale = float(b.detach().abs().max()) if b.numel() else 0.0
    return float((a.detach() - b.detach()).abs().max()) / max(scale, 1e-30) if b.numel() else 0.0


NAMES = ("means", "quats", "scales", "opacities", "values")


def num(t) -> float:
    return float(t.detach()) if isinstance(t, torch.Tensor) else float(t)


def test_api_surface():
    import h2g_points.render as render

    assert sorted(render.__all__) == ["RasterOutput", "core_available", "rasterize"]
    for name in render.__all__:
        assert hasattr(render, name), name
    if core_available():
        from h2g_points.render import _core

        names = {"project_fwd", "project_bwd", "rasterize_fwd", "rasterize_bwd", "check_splats", "constants"}
        assert names <= set(dir(_core))


def test_constants_match_the_core():
    assert _constants.ALPHA_MIN == pytest.approx(1 / 255)
    if not core_available():
        pytest.skip("C++ core not built")
    from h2g_points.render import _core

    c = _core.constants()
    for name in ("TILE", "EPS2D", "EXTENT_SIGMA", "ALPHA_MAX", "ALPHA_MIN", "T_MIN"):
        assert c[name] == getattr(_constants, name), name
    assert c["FOV_CLAMP"] == _torch_impl.FOV_CLAMP


@needs_core
@pytest.mark.parametrize("channels", [1, 3, 32, 256])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cpp_matches_torch_float64(channels, seed):
    size = {0: (48, 40), 1: (37, 23), 2: (16, 16)}[seed]
    n = {0: 300, 1: 250, 2: 300}[seed]
    tensors, cam = make_scene(n, *size, channels=channels, seed=seed, opaque=0.3, scale=(0.1, 0.3))
    stats: dict = {}
    ref_cam = _torch_impl.make_camera(cam[0], cam[1], cam[2], cam[3], 0.01, torch.float64)
    with torch.no_grad():
        _torch_impl.rasterize(*tensors, ref_cam, stats=stats)
    # the scenes exercise the clamp and early termination
    assert stats["clamped"] > 0 and stats["terminated"] > 0 and stats["contributions"] > 1000
    ref, g_ref = run(tensors, cam, "torch", cotangent_seed=seed)
    out, g_cpp = run(tensors, cam, "cpp", cotangent_seed=seed)
    for name in ("values", "alpha", "depth"):
        assert rel_err(getattr(out, name), getattr(ref, name)) < 1e-9, name
    for name, a, b in zip(NAMES, g_cpp, g_ref):
        assert rel_err(a, b) < 1e-9, name
        # sparsity guard: no gradient is silently zero where the reference has one (and vice versa)
        nz_ref = (b.reshape(len(b), -1) != 0).any(1)
        nz_cpp = (a.reshape(len(a), -1) != 0).any(1)
        assert torch.equal(nz_ref, nz_cpp), name
        assert int(nz_ref.sum()) > 0.5 * len(b), name
    # the splat behind the near plane gets no gradient, the clamped-Jacobian splat does
    assert num(g_cpp[0][n].abs().sum()) == 0.0
    assert num(g_cpp[0][n + 2].abs().sum()) > 0.0


@needs_core
@pytest.mark.parametrize("channels", [1, 3, 16, 32, 64, 100])
def test_cpp_matches_torch_float32(channels):
    tensors, cam = make_scene(250, 40, 33, channels=channels, seed=3 + channels, dtype=torch.float32)
    ref, g_ref = run(tensors, cam, "torch")
    out, g_cpp = run(tensors, cam, "cpp")
    assert out.values.dtype == torch.float32 and g_cpp[0].dtype == torch.float32
    assert rel_err(out.values, ref.values) < 1e-5
    assert rel_err(out.alpha, ref.alpha) < 1e-5
    assert rel_err(out.depth, ref.depth) < 1e-4
    for name, a, b in zip(NAMES, g_cpp, g_ref):
        assert rel_err(a, b) < 2e-3, name
        assert torch.equal((b.reshape(len(b), -1) != 0).any(1), (a.reshape(len(a), -1) != 0).any(1)), name


@needs_core
def test_float32_close_to_float64():
    t64, cam = make_scene(200, 32, 32, channels=8, seed=7)
    t32 = [t.float() for t in t64]
    o64, g64 = run(t64, cam, "cpp")
    o32, g32 = run(t32, cam, "cpp")
    assert rel_err(o32.values.double(), o64.values) < 1e-4
    for a, b in zip(g32, g64):
        assert rel_err(a.double(), b) < 5e-3


@needs_core
def test_thread_count_does_not_change_results():
    tensors, cam = make_scene(400, 64, 48, channels=5, seed=11, dtype=torch.float32)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        o1, g1 = run(tensors, cam, "cpp")
        torch.set_num_threads(2)
        o2, g2 = run(tensors, cam, "cpp")
    finally:
        torch.set_num_threads(before)
    assert torch.equal(o1.values, o2.values) and torch.equal(o1.alpha, o2.alpha)
    for a, b in zip(g1, g2):
        assert rel_err(a, b) < 1e-5  # per-thread buffers are summed in another order


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpp", marks=needs_core)])
def test_gradcheck_tiny_scene(backend):
    tensors, cam = make_scene(
        4, 12, 10, channels=2, seed=5, opacity=(0.3, 0.7), scale=(0.08, 0.15), extras=False
    )
    vm, K, w, h = cam
    leaves = [t.clone().requires_grad_(True) for t in tensors]
    with torch.no_grad():
        assert num(rasterize(*tensors, *cam, backend=backend).alpha.max()) > 0.2  # the splats are seen

    def f(means, quats, scales, opacities, values):
        out = rasterize(means, quats, scales, opacities, values, vm, K, w, h, backend=backend)
        return out.values, out.alpha, out.depth

    assert torch.autograd.gradcheck(f, leaves, eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("backend", ["torch", pytest.param("cpp", marks=needs_core)])
def test_gradcheck_clamped_jacobian(backend):
    # one large splat beyond the 1.3 x field-of-view clamp of the Jacobian, reaching into the image
    means = torch.tensor([[1.5, 0.3, 1.5]], dtype=torch.float64)  # x/z = 1 > 0.65
    quats = torch.tensor([[0.9, 0.1, -0.2, 0.3]], dtype=torch.float64)
    scales = torch.tensor([[1.2, 0.5, 0.6]], dtype=torch.float64)
    opac = torch.tensor([0.6], dtype=torch.float64)
    values = torch.tensor([[0.5]], dtype=torch.float64)
    K = np.array([[20.0, 0, 10.0], [0, 20.0, 8.0], [0, 0, 1]])
    leaves = [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, values)]
    out = rasterize(*leaves, np.eye(4), K, 20, 16, backend=backend)
    assert num(out.alpha.max()) > 0.05
    pc = means[0]  # camera = world here
    assert num(pc[0] / pc[2]) > (20 - 10) / 20 + 0.3 * 0.5  # beyond the clamp

    def f(*ts):
        o = rasterize(*ts, np.eye(4), K, 20, 16, backend=backend)
        return o.values[4:12:2, ::3], o.alpha[::4, 10:]

    assert torch.autograd.gradcheck(f, leaves, eps=1e-6, atol=1e-6, rtol=1e-4)


# ------------------------------------------------------------------------------ exact small cases
def stacked(opacities, values, depths, scale=0.05, f=40.0, size=16):
    """Isotropic splats on the optical axis, all centred on pixel (8, 8) of a 16x16 image."""
    n = len(opacities)
    means = torch.tensor([[0.0, 0.0, z] for z in depths], dtype=torch.float64)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * n, dtype=torch.float64)
    scales = torch.full((n, 3), scale, dtype=torch.float64)
    opac = torch.tensor(opacities, dtype=torch.float64)
    vals = torch.tensor(values, dtype=torch.float64).reshape(n, -1)
    K = np.array([[f, 0, 8.5], [0, f, 8.5], [0, 0, 1]])
    return [means, quats, scales, opac, vals], (np.eye(4), K, size, size)


BACKENDS = ["torch", pytest.param("cpp", marks=needs_core)]


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_splat_exact(backend):
    z, s, f, o = 2.0, 0.05, 40.0, 0.6
    tensors, cam = stacked([o], [[0.25, -0.5]], [z], scale=s, f=f)
    out = rasterize(*tensors, *cam, backend=backend)
    var = (f * s / z) ** 2 + _constants.EPS2D  # isotropic 2D variance at the image centre
    assert num(out.alpha[8, 8]) == pytest.approx(o, rel=1e-12)
    assert out.values[8, 8].tolist() == pytest.approx([0.25 * o, -0.5 * o], rel=1e-12)
    assert num(out.depth[8, 8]) == pytest.approx(z, rel=1e-12)
    a1 = o * math.exp(-0.5 * 1.0 / var)  # one pixel to the right
    assert num(out.alpha[8, 9]) == pytest.approx(a1, rel=1e-12)
    a2 = o * math.exp(-0.5 * 2.0 / var)  # one pixel diagonally
    assert num(out.alpha[9, 7]) == pytest.approx(a2, rel=1e-12)
    # far outside the footprint
    assert num(out.alpha[0, 0]) == 0.0 and num(out.depth[0, 0]) == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_splats_exact(backend):
    a1, a2 = 0.6, 0.7
    tensors, cam = stacked([a2, a1], [[2.0], [1.0]], [3.0, 2.0])  # listed back to front on purpose
    for t in tensors:
        t.requires_grad_(True)
    out = rasterize(*tensors, *cam, backend=backend)
    assert num(out.values[8, 8, 0]) == pytest.approx(a1 * 1.0 + (1 - a1) * a2 * 2.0, rel=1e-12)
    assert num(out.alpha[8, 8]) == pytest.approx(1 - (1 - a1) * (1 - a2), rel=1e-12)
    expected_depth = (a1 * 2.0 + (1 - a1) * a2 * 3.0) / (1 - (1 - a1) * (1 - a2))
    assert num(out.depth[8, 8]) == pytest.approx(expected_depth, rel=1e-12)
    out.values[8, 8, 0].backward()
    # d value / d opacity at the centre: front = v1 - a2 v2, back = (1 - a1) v2
    assert num(tensors[3].grad[1]) == pytest.approx(1.0 - a2 * 2.0, rel=1e-10)
    assert num(tensors[3].grad[0]) == pytest.approx((1 - a1) * 2.0, rel=1e-10)
    assert tensors[4].grad[:, 0].tolist() == pytest.approx([(1 - a1) * a2, a1], rel=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_alpha_clamp_exact(backend):
    tensors, cam = stacked([1.0, 0.5], [[1.0], [3.0]], [2.0, 3.0])
    for t in tensors:
        t.requires_grad_(True)
    out = rasterize(*tensors, *cam, backend=backend)
    amax = _constants.ALPHA_MAX
    assert num(out.alpha[8, 8]) == pytest.approx(1 - (1 - amax) * 0.5, rel=1e-12)
    assert num(out.values[8, 8, 0]) == pytest.approx(amax + (1 - amax) * 0.5 * 3.0, rel=1e-12)
    out.values[8, 8, 0].backward()
    # the clamped front splat passes no gradient to its opacity and position at that pixel
    assert num(tensors[3].grad[0]) == 0.0
    assert num(tensors[0].grad[0].abs().sum()) == 0.0
    assert num(tensors[3].grad[1]) == pytest.approx((1 - amax) * 3.0, rel=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_terminating_splat_is_excluded(backend):
    # T after 0.99 and 0.9 is 1e-3; the third (0.95) would take it to 5e-5 <= T_MIN: the pixel stops
    # there, so neither the third nor the fourth (0.5, which alone would leave 5e-4) contribute
    tensors, cam = stacked([0.99, 0.9, 0.95, 0.5], [[1.0], [2.0], [4.0], [8.0]], [2.0, 2.5, 3.0, 3.5])
    for t in tensors:
        t.requires_grad_(True)
    out = rasterize(*tensors, *cam, backend=backend, top_k=4)
    assert num(out.values[8, 8, 0]) == pytest.approx(0.99 * 1.0 + 0.01 * 0.9 * 2.0, rel=1e-12)
    assert num(out.alpha[8, 8]) == pytest.approx(1 - 0.01 * 0.1, rel=1e-12)
    assert out.ids[8, 8].tolist() == [0, 1, -1, -1]
    out.values[8, 8, 0].backward()
    assert tensors[4].grad[:, 0].tolist() == pytest.approx([0.99, 0.009, 0.0, 0.0], abs=1e-15)
    assert num(tensors[3].grad[2]) == 0.0 and num(tensors[3].grad[3]) == 0.0


# -------------------------------------------------------------------------------------- top-k
@pytest.mark.parametrize("backend", BACKENDS)
def test_top_k_weights_sum_to_alpha(backend):
    tensors, cam = make_scene(120, 32, 32, channels=4, seed=21, opacity=(0.05, 0.3))
    k = 128  # at least the number of contributors of every pixel
    with torch.no_grad():
        out = rasterize(*tensors, *cam, backend=backend, top_k=k)
    assert out.ids.shape == (32, 32, k) and out.ids.dtype == torch.int64 and out.weights.shape == (32, 32, k)
    assert int((out.ids[..., -1] >= 0).sum()) == 0  # K was enough
    assert torch.allclose(out.weights.sum(-1), out.alpha, rtol=1e-12, atol=1e-14)
    gathered = (out.weights[..., None] * tensors[4][out.ids.clamp_min(0)]).sum(-2)
    assert torch.allclose(gathered, out.values, rtol=1e-10, atol=1e-12)
    assert bool((out.weights[..., :-1] >= out.weights[..., 1:]).all())  # decreasing
    assert bool(((out.ids < 0) == (out.weights == 0)).all())  # -1 padding with zero weight
    assert int((out.ids[..., 0] >= 0).sum()) > 500


@needs_core
@pytest.mark.parametrize(
    "dtype, k",  # K up to the SIMD width (8 doubles, 16 floats) keeps the lists in vectors; beyond, scalar
    [(torch.float64, 5), (torch.float64, 8), (torch.float64, 12), (torch.float32, 16), (torch.float32, 20)],
)
def test_top_k_agrees_between_backends(dtype, k):
    tensors, cam = make_scene(
        300 if k <= 12 else 900, 40, 24, channels=1, seed=4, dtype=dtype, scale=(0.05, 0.2)
    )
    with torch.no_grad():
        a = rasterize(*tensors, *cam, backend="cpp", top_k=k)
        b = rasterize(*tensors, *cam, backend="torch", top_k=k)
    assert int((a.ids[..., k - 1] >= 0).sum()) > 50  # some lists are full
    assert torch.equal(a.ids, b.ids)
    assert rel_err(a.weights, b.weights) < (1e-12 if dtype == torch.float64 else 1e-5)
    assert a.ids.requires_grad is False and a.weights.requires_grad is False


# ---------------------------------------------------------------------------------- edge cases
@pytest.mark.parametrize("backend", BACKENDS)
def test_zero_splats_and_all_behind(backend):
    empty = [torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 3)]
    empty = [t.double().requires_grad_(True) for t in empty]
    K = np.array([[10.0, 0, 5], [0, 10.0, 4], [0, 0, 1]])
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64, requires_grad=True)
    out = rasterize(*empty, np.eye(4), K, 10, 8, background=bg, backend=backend)
    assert out.values.shape == (8, 10, 3) and torch.allclose(out.values, bg.expand(8, 10, 3))
    assert num(out.alpha.abs().max()) == 0.0 and num(out.depth.abs().max()) == 0.0
    out.values.sum().backward()
    assert bg.grad.tolist() == [80.0, 80.0, 80.0]
    assert empty[0].grad is None or empty[0].grad.shape == (0, 3)

    tensors, cam = make_scene(50, 20, 20, seed=3, extras=False)
    behind = np.diag([1.0, 1.0, -1.0, 1.0]) @ cam[0]  # flip z: everything is behind the camera
    leaves = [t.clone().requires_grad_(True) for t in tensors]
    out = rasterize(*leaves, behind, *cam[1:], backend=backend)
    assert num(out.alpha.abs().max()) == 0.0 and num(out.values.abs().max()) == 0.0
    if out.values.requires_grad:
        out.values.sum().backward()
        assert num(leaves[0].grad.abs().sum()) == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_huge_splat_and_one_pixel(backend):
    means = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    scales = torch.tensor([[50.0, 40.0, 1.0]], dtype=torch.float64)
    opac = torch.tensor([0.8], dtype=torch.float64)
    vals = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
    K = np.array([[30.0, 0, 20.0], [0, 30.0, 15.0], [0, 0, 1]])
    out = rasterize(means, quats, scales, opac, vals, np.eye(4), K, 40, 30, backend=backend)
    assert torch.allclose(out.alpha, torch.full((30, 40), 0.8, dtype=torch.float64), rtol=1e-3)
    K1 = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]])
    one = rasterize(
        means,
        quats,
        torch.full((1, 3), 0.1, dtype=torch.float64),
        opac,
        vals,
        np.eye(4),
        K1,
        1,
        1,
        backend=backend,
    )
    assert one.values.shape == (1, 1, 2)
    assert num(one.alpha[0, 0]) == pytest.approx(0.8, rel=1e-9)


@needs_core
def test_background_gradient_and_nonsquare_sizes():
    tensors, cam = make_scene(150, 37, 21, channels=3, seed=9)
    bg_ref = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64, requires_grad=True)
    bg_cpp = bg_ref.detach().clone().requires_grad_(True)
    ref = rasterize(*tensors, *cam, background=bg_ref, backend="torch")
    out = rasterize(*tensors, *cam, background=bg_cpp, backend="cpp")
    assert out.values.shape == (21, 37, 3)
    assert rel_err(out.values, ref.values) < 1e-9
    ref.values.sum().backward()
    out.values.sum().backward()
    assert rel_err(bg_cpp.grad, bg_ref.grad) < 1e-9
    assert num(bg_cpp.grad[0]) == pytest.approx(num((1 - out.alpha).sum()), rel=1e-9)


# ------------------------------------------------------------------------------ bad input
def _good():
    tensors, cam = make_scene(10, 16, 16, seed=0, extras=False, dtype=torch.float32)
    return tensors, cam


@pytest.mark.parametrize(
    "change, words",
    [
        (lambda t, c: (t[0][:, :2], t[1], t[2], t[3], t[4]) + c, ["means", "[N, 3]", "[10, 2]"]),
        (lambda t, c: (t[0], t[1], t[2], t[3], t[4][:9]) + c, ["values", "N=10", "[9, 3]"]),
        (lambda t, c: (t[0], t[1][:, :3], t[2], t[3], t[4]) + c, ["quats", "[N, 4]", "[10, 3]"]),
        (lambda t, c: (t[0], t[1], t[2], t[3][:, None], t[4]) + c, ["opacities", "[N]", "[10, 1]"]),
        (lambda t, c: (t[0], t[1], t[2], t[3], t[4][:, :0]) + c, ["values", "C >= 1"]),
        (lambda t, c: (t[0], t[1], t[2].double(), t[3], t[4]) + c, ["scales", "dtype", "float64"]),
        (lambda t, c: (t[0].int(), t[1], t[2], t[3], t[4]) + c, ["means", "float32 or float64", "int32"]),
        (
            lambda t, c: (t[0] * float("nan"), t[1], t[2], t[3], t[4]) + c,
            ["means", "finite", "30 non-finite"],
        ),
        (lambda t, c: (t[0], t[1], t[2], t[3], t[4] * float("inf")) + c, ["values", "finite"]),
        (lambda t, c: (t[0], t[1], -t[2], t[3], t[4]) + c, ["scales", ">= 0"]),
        (lambda t, c: (t[0], t[1], t[2], t[3] + 1, t[4]) + c, ["opacities", "[0, 1]"]),
        (lambda t, c: (t[0], t[1] * 0, t[2], t[3], t[4]) + c, ["quats", "non-zero"]),
        (lambda t, c: (*t, c[0][:3], c[1], c[2], c[3]), ["cam_from_world", "[4, 4]", "[3, 4]"]),
        (lambda t, c: (*t, c[0], np.eye(4), c[2], c[3]), ["K", "[3, 3]", "[4, 4]"]),
        (lambda t, c: (*t, c[0], c[1] * 0, c[2], c[3]), ["K", "fx, fy > 0"]),
        (lambda t, c: (*t, c[0], c[1], 0, c[3]), ["width", ">= 1", "0"]),
        (lambda t, c: (*t, c[0], c[1], c[2], -3), ["height", ">= 1", "-3"]),
        (lambda t, c: (*t, c[0], c[1], 16.0, c[3]), ["width", "int"]),
    ],
)
def test_bad_input_raises_one_line(change, words):
    tensors, cam = _good()
    with pytest.raises(InputError) as exc:
        rasterize(*change(tensors, cam))
    msg = str(exc.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, (w, msg)


@pytest.mark.parametrize(
    "kw, words",
    [
        ({"near": 0.0}, ["near", "> 0"]),
        ({"near": float("nan")}, ["near"]),
        ({"top_k": -1}, ["top_k", ">= 0"]),
        ({"backend": "cuda"}, ["backend", "'cpp' or 'torch'"]),
        ({"background": torch.zeros(2)}, ["background", "C=3", "[2]"]),
    ],
)
def test_bad_keyword_raises(kw, words):
    tensors, cam = _good()
    with pytest.raises(InputError) as exc:
        rasterize(*tensors, *cam, **kw)
    for w in words:
        assert w in str(exc.value), (w, str(exc.value))


def test_missing_core_says_how_to_build(monkeypatch):
    import h2g_points.render as render
    from h2g_points.render import _wrapper

    monkeypatch.setattr(_wrapper, "_CORE", None)
    monkeypatch.delattr(render, "_core", raising=False)
    monkeypatch.setitem(sys.modules, "h2g_points.render._core", None)  # makes the import fail
    tensors, cam = _good()
    with pytest.raises(ImportError) as exc:
        rasterize(*tensors, *cam, backend="cpp")
    assert "pip install" in str(exc.value) and "backend='torch'" in str(exc.value)
    assert not core_available()
    rasterize(*tensors, *cam, backend="torch")  # the reference still works
