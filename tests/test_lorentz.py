"""Lorentz geometry: identities over seeds, dtypes and curvatures; high-precision reference values
computed independently with mpmath from the textbook formulas; gradcheck in float64; finite gradients
at the edge cases (coincident points, the origin, large norms)."""

from __future__ import annotations

import math

import mpmath as mp
import pytest
import torch

from h2g_points.geometry import lorentz as L

DTYPES = [torch.float32, torch.float64]
SEEDS = [0, 1, 2, 3, 4]
CURVS = [0.1, 1.0, 2.5]
TOL = {torch.float32: dict(rtol=2e-5, atol=2e-5), torch.float64: dict(rtol=1e-11, atol=1e-11)}
mp.mp.dps = 60


pytestmark = pytest.mark.usefixtures("one_thread")


def rand_points(n, d, c, dtype, seed, scale=1.5):
    g = torch.Generator().manual_seed(seed)
    return L.project((torch.randn(n, d, generator=g, dtype=torch.float64) * scale).to(dtype), c)


def assert_on_hyperboloid(x, c):
    """``c<x,x>_L = -1`` to the rounding of ``x0^2`` (what the dtype can represent), upper sheet."""
    assert torch.all(x[..., 0] > 0)
    err = (L.inner(x, x) * c + 1).abs()
    scale = c * x[..., 0].square()
    tol = 1e-6 if x.dtype == torch.float32 else 1e-14
    assert torch.all(err <= tol * scale), float((err / scale).max())


def mp_lift(u, c):
    """An mpmath hyperboloid point from a space part (time coordinate recomputed at high precision)."""
    us = [mp.mpf(float(v)) for v in u]
    return [mp.sqrt(1 / mp.mpf(c) + sum(v * v for v in us))] + us


def mp_inner(x, y):
    return -x[0] * y[0] + sum(a * b for a, b in zip(x[1:], y[1:]))


def mp_distance(x, y, c):
    c = mp.mpf(c)
    return mp.acosh(-c * mp_inner(x, y)) / mp.sqrt(c)


def mp_theta(p, s, c):
    c = mp.mpf(c)
    ip = c * mp_inner(p, s)
    ps = mp.sqrt(sum(v * v for v in p[1:]))
    return mp.acos((s[0] + p[0] * ip) / (ps * mp.sqrt(ip * ip - 1)))


def mp_lca(p, q, c):
    ki = [v / p[0] for v in p[1:]]
    kj = [v / q[0] for v in q[1:]]
    dk = [b - a for a, b in zip(ki, kj)]
    t = -sum(a * b for a, b in zip(ki, dk)) / sum(v * v for v in dk)
    t = min(max(t, mp.mpf(0)), mp.mpf(1))
    kh = [a + t * b for a, b in zip(ki, dk)]
    nk = mp.sqrt(sum(v * v for v in kh))
    # the paper's form: arccosh(1 / sqrt(1 - |k|^2)) / sqrt(c)
    return mp.acosh(1 / mp.sqrt(1 - nk * nk)) / mp.sqrt(mp.mpf(c))


# ----------------------------------------------------------------------------------------------
# maps and identities


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("c", CURVS)
def test_project_exp_log_identities(dtype, c):
    for seed in SEEDS:
        g = torch.Generator().manual_seed(seed)
        v = (torch.randn(64, 7, generator=g, dtype=torch.float64) * 2.0 / math.sqrt(c)).to(dtype)
        x = L.exp0(v, c)
        assert x.shape == (64, 8) and x.dtype == dtype
        assert_on_hyperboloid(x, c)
        torch.testing.assert_close(L.log0(x, c), v, **TOL[dtype])
        # exp0 of log0 of a projected point
        y = L.project(v, c)
        torch.testing.assert_close(L.exp0(L.log0(y, c), c), y, **TOL[dtype])
        # |log0(x)| is the distance from the origin
        o = L.origin(7, c, dtype=dtype).expand_as(x)
        torch.testing.assert_close(L.distance0(x, c), v.norm(dim=-1), **TOL[dtype])
        torch.testing.assert_close(L.distance(o, x, c), v.norm(dim=-1), **TOL[dtype])


def test_log0_exp0_at_and_near_zero():
    for dtype in DTYPES:
        v = torch.tensor([[0.0, 0.0, 0.0], [1e-20, 0.0, 0.0], [3e-8, -1e-8, 0.0]], dtype=dtype)
        x = L.exp0(v)
        assert torch.isfinite(x).all()
        torch.testing.assert_close(L.log0(x), v, rtol=1e-6, atol=0)
        v.requires_grad_(True)
        L.log0(L.exp0(v)).sum().backward()
        assert torch.isfinite(v.grad).all()
        torch.testing.assert_close(v.grad, torch.ones_like(v), rtol=1e-6, atol=1e-6)


def test_exp0_clamps_large_arguments():
    v = torch.tensor([[1e3, 0.0], [0.0, 5e4]], dtype=torch.float32, requires_grad=True)
    x = L.exp0(v)
    assert torch.isfinite(x).all()
    torch.testing.assert_close(
        L.distance0(x.double()).float(), torch.full((2,), L.EXP0_MAX_ARG), rtol=1e-5, atol=0
    )
    x.sum().backward()
    assert torch.isfinite(v.grad).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_klein_round_trip(dtype):
    for c in CURVS:
        x = rand_points(50, 6, c, dtype, seed=3)
        k = L.to_klein(x)
        assert torch.all(k.norm(dim=-1) < 1)
        torch.testing.assert_close(L.from_klein(k, c), x, **TOL[dtype])
    # on or beyond the boundary: clamped, finite
    k = torch.tensor([[1.0, 0.0], [2.0, 0.0]], dtype=dtype)
    assert torch.isfinite(L.from_klein(k)).all()


# ----------------------------------------------------------------------------------------------
# distance


@pytest.mark.parametrize("c", CURVS)
def test_distance_matches_mpmath(c):
    for seed in SEEDS:
        x64, y64 = rand_points(8, 5, c, torch.float64, seed), rand_points(8, 5, c, torch.float64, seed + 100)
        for dtype in DTYPES:
            x, y = x64.to(dtype), y64.to(dtype)
            d = L.distance(x, y, c)
            ref = torch.tensor(
                [float(mp_distance(mp_lift(a[1:], c), mp_lift(b[1:], c), c)) for a, b in zip(x, y)],
                dtype=torch.float64,
            )
            torch.testing.assert_close(d.double(), ref, **TOL[dtype])
            torch.testing.assert_close(L.distance(y, x, c), d, rtol=1e-6, atol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_distance_of_nearby_points_keeps_relative_precision(dtype):
    # arccosh(-c<x,y>) would give 0 here in float32 (the argument rounds to 1)
    g = torch.Generator().manual_seed(0)
    u = torch.randn(20, 4, generator=g, dtype=torch.float64)
    w = u + 1e-4 * torch.randn(20, 4, generator=g, dtype=torch.float64)
    u, w = u.to(dtype), w.to(dtype)
    d = L.distance(L.project(u), L.project(w))
    ref = torch.tensor(
        [float(mp_distance(mp_lift(a, 1.0), mp_lift(b, 1.0), 1.0)) for a, b in zip(u, w)], dtype=torch.float64
    )
    assert torch.all(ref > 1e-5)
    torch.testing.assert_close(d.double(), ref, rtol=1e-5 if dtype == torch.float32 else 1e-11, atol=0)
    # coincident: exactly 0 up to the floor, with a finite zero gradient
    x = L.project(u).requires_grad_(True)
    dd = L.distance(x, x.detach().clone())
    assert float(dd.detach().abs().max()) < 1e-12
    dd.sum().backward()
    assert torch.isfinite(x.grad).all()


def test_distance_far_from_origin_float32_matches_float64():
    # two points at radius ~6 separated radially and laterally by a little
    u = torch.tensor([[200.0, 0.0, 0.0], [200.0, 3.0, 0.0], [200.0, 0.0, 0.0]], dtype=torch.float64)
    w = torch.tensor([[210.0, 0.0, 0.0], [200.0, 3.5, 1.0], [200.001, 0.0, 0.0]], dtype=torch.float64)
    u, w = u.float(), w.float()  # the reference from the rounded inputs
    ref = torch.tensor(
        [float(mp_distance(mp_lift(a, 1.0), mp_lift(b, 1.0), 1.0)) for a, b in zip(u, w)], dtype=torch.float64
    )
    d32 = L.distance(L.project(u), L.project(w))
    torch.testing.assert_close(d32.double(), ref, rtol=1e-5, atol=0)


# ----------------------------------------------------------------------------------------------
# Einstein midpoint


def klein_midpoint_reference(x, c, w=None):
    """The paper's formula literally: kappa^-1(sum gamma k / sum gamma), gamma = 1/sqrt(1-|k|^2)."""
    k = L.to_klein(x)
    gamma = 1.0 / torch.sqrt(1.0 - k.square().sum(-1))
    if w is not None:
        gamma = gamma * w
    km = (gamma.unsqueeze(-1) * k).sum(-2) / gamma.sum(-1, keepdim=True)
    return L.from_klein(km, c)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("c", CURVS)
def test_einstein_midpoint(dtype, c):
    for seed in SEEDS:
        x = rand_points(3 * 9, 6, c, dtype, seed).reshape(3, 9, 7)
        m = L.einstein_midpoint(x, c)
        assert m.shape == (3, 7)
        assert_on_hyperboloid(m, c)
        torch.testing.assert_close(m, klein_midpoint_reference(x.double(), c).to(dtype), **TOL[dtype])
        # the S / (sqrt(c) sqrt(-<S,S>)) form
        S = x.double().sum(-2)
        torch.testing.assert_close(
            m.double(), S / (math.sqrt(c) * torch.sqrt(-L.inner(S, S))).unsqueeze(-1), **TOL[dtype]
        )
        # weights
        g = torch.Generator().manual_seed(seed)
        w = torch.rand(3, 9, generator=g, dtype=torch.float64).to(dtype)
        torch.testing.assert_close(
            L.einstein_midpoint(x, c, w),
            klein_midpoint_reference(x.double(), c, w.double()).to(dtype),
            **TOL[dtype],
        )
        # one point is its own midpoint; a symmetric pair about the origin has the origin as midpoint
        torch.testing.assert_close(L.einstein_midpoint(x[:, :1], c), x[:, 0], **TOL[dtype])
        pair = torch.stack([x[:, 0], torch.cat([x[:, 0, :1], -x[:, 0, 1:]], -1)], dim=1)
        torch.testing.assert_close(
            L.einstein_midpoint(pair, c), L.origin(6, c, dtype=dtype).expand(3, 7), **TOL[dtype]
        )


@pytest.mark.parametrize("dtype", DTYPES)
def test_segment_midpoint_matches_per_group(dtype):
    c = 0.7
    x = rand_points(200, 5, c, dtype, seed=7)
    ids = torch.randint(0, 6, (200,), generator=torch.Generator().manual_seed(1))
    ids[ids == 4] = 5  # segment 4 is empty
    w = torch.rand(200, generator=torch.Generator().manual_seed(2), dtype=dtype)
    for weights in (None, w):
        m = L.segment_einstein_midpoint(x, ids, 7, c, weights)
        assert m.shape == (7, 6)
        for g in range(7):
            sel = ids == g
            if sel.any():
                ref = L.einstein_midpoint(x[sel], c, None if weights is None else weights[sel])
            else:
                ref = L.origin(5, c, dtype=dtype)
            torch.testing.assert_close(m[g], ref, **TOL[dtype])


def test_midpoint_of_a_far_cluster_is_stable_in_float32():
    # a tight cluster at radius ~7.6 (x0 ~ 1000): the textbook 1 - |k|^2 and A^2 - |V|^2 lose
    # everything in float32 (x0^2 ~ 1e6); the stable form agrees with float64 to ~1e-4
    g = torch.Generator().manual_seed(0)
    u = torch.tensor([1000.0, 0.0, 0.0], dtype=torch.float64) + 0.5 * torch.randn(
        32, 3, generator=g, dtype=torch.float64
    )
    m64 = L.einstein_midpoint(L.project(u))
    m32 = L.einstein_midpoint(L.project(u.float()))
    torch.testing.assert_close(m32.double(), m64, rtol=1e-5, atol=0)
    naive = klein_midpoint_reference(L.project(u.float()), 1.0)
    assert not torch.allclose(naive.double(), m64, rtol=1e-3, atol=0)  # the test can tell the forms apart


# ----------------------------------------------------------------------------------------------
# exterior angle


def tangent_angle_reference(p, s, c):
    """theta measured in the tangent space at p, with Lorentz inner products (float64): the angle
    between log_p(s) ~ s + c<p,s>p and the outward direction -(O + c<p,O>p)."""
    o = L.origin(p.shape[-1] - 1, c, dtype=p.dtype).expand_as(p)
    v = s + c * L.inner(p, s).unsqueeze(-1) * p
    u = -(o + c * L.inner(p, o).unsqueeze(-1) * p)
    cos = L.inner(v, u) / torch.sqrt(L.inner(v, v) * L.inner(u, u))
    return torch.arccos(cos.clamp(-1, 1))


@pytest.mark.parametrize("c", CURVS)
def test_exterior_angle_matches_mpmath_and_tangent_space(c):
    for seed in SEEDS:
        p64, s64 = rand_points(8, 5, c, torch.float64, seed), rand_points(8, 5, c, torch.float64, seed + 50)
        ref = torch.tensor(
            [float(mp_theta(mp_lift(a[1:], c), mp_lift(b[1:], c), c)) for a, b in zip(p64, s64)],
            dtype=torch.float64,
        )
        torch.testing.assert_close(tangent_angle_reference(p64, s64, c), ref, rtol=1e-9, atol=1e-9)
        for dtype in DTYPES:
            th = L.exterior_angle(p64.to(dtype), s64.to(dtype), c)
            torch.testing.assert_close(th.double(), ref, **TOL[dtype])
            pw = L.pairwise_exterior_angle(p64.to(dtype), s64.to(dtype), c)  # [B, M]
            torch.testing.assert_close(
                torch.diagonal(pw).double(),
                ref,
                rtol=1e-4 if dtype == torch.float32 else 1e-9,
                atol=1e-4 if dtype == torch.float32 else 1e-9,
            )
            full = L.exterior_angle(p64.to(dtype).unsqueeze(0), s64.to(dtype).unsqueeze(1), c)
            torch.testing.assert_close(
                pw,
                full,
                rtol=1e-4 if dtype == torch.float32 else 1e-9,
                atol=1e-4 if dtype == torch.float32 else 1e-9,
            )


@pytest.mark.parametrize("dtype", DTYPES)
def test_exterior_angle_special_positions(dtype):
    c = 1.3
    p = L.project(torch.tensor([[1.0, 2.0, -0.5]], dtype=dtype), c)
    ps = p[:, 1:]
    out = L.project(ps * 1.5, c)  # further out on the same ray: 0
    inward = L.project(ps * 0.5, c)  # towards the origin: pi
    beyond = L.project(-ps, c)  # through the origin to the other side: pi
    assert float(L.exterior_angle(p, out, c)) == pytest.approx(0.0, abs=1e-3)
    assert float(L.exterior_angle(p, inward, c)) == pytest.approx(math.pi, abs=1e-3)
    assert float(L.exterior_angle(p, beyond, c)) == pytest.approx(math.pi, abs=1e-3)
    # p itself: 0, not NaN, and a zero gradient
    pp = p.clone().requires_grad_(True)
    ss = p.clone().requires_grad_(True)
    th = L.exterior_angle(pp, ss, c)
    assert float(th.detach()) == 0.0
    th.sum().backward()
    assert torch.isfinite(pp.grad).all() and torch.isfinite(ss.grad).all()
    pw = L.pairwise_exterior_angle(pp, ss, c)
    assert torch.isfinite(pw).all()


def test_exterior_angle_of_nearby_points_in_float32():
    # s a small step from p: the textbook arccos form is 0/0-ish in float32; here it keeps precision
    c = 1.0
    g = torch.Generator().manual_seed(5)
    u = torch.randn(30, 6, generator=g, dtype=torch.float64) * 2
    step = torch.randn(30, 6, generator=g, dtype=torch.float64)
    for eps in (1e-2, 1e-3, 1e-4):
        w = u + eps * step
        ref = L.exterior_angle(L.project(u), L.project(w), c)
        th = L.exterior_angle(L.project(u.float()), L.project(w.float()), c)
        err = (th.double() - ref).abs().max()
        assert err < 200 * 6e-8 * 12 / eps, (eps, err)  # conditioning of the inputs' rounding


def test_pairwise_angle_of_nearby_points_in_float32():
    # the matmul form computes its cancelling differences in float64: as precise as the elementwise
    c = 1.0
    g = torch.Generator().manual_seed(6)
    u = torch.randn(40, 6, generator=g, dtype=torch.float64) * 2
    w = u + 1e-3 * torch.randn(40, 6, generator=g, dtype=torch.float64)
    p, s = L.project(u.float()), L.project(w.float())
    ref = L.exterior_angle(p.double(), s.double(), c)
    pw = torch.diagonal(L.pairwise_exterior_angle(p, s, c))
    assert pw.dtype == torch.float32
    assert float((pw.double() - ref).abs().max()) < 1e-4


@pytest.mark.parametrize("dtype", DTYPES)
def test_a_point_and_its_own_midpoint_have_angle_zero(dtype):
    # a leaf seen by one ray: its prototype is the ray up to rounding; the angle must be 0, not noise
    g = torch.Generator().manual_seed(8)
    s = L.project((torch.randn(200, 16, generator=g, dtype=torch.float64) * 1.5).to(dtype))
    p = L.segment_einstein_midpoint(s, torch.arange(200), 200)
    assert torch.all(L.exterior_angle(p, s) == 0)
    assert torch.all(torch.diagonal(L.pairwise_exterior_angle(p, s)) == 0)
    # while a point a little further out along the same ray is at angle ~0 and one further in at ~pi
    out = L.project(s[:, 1:] * 1.01)
    assert float(L.exterior_angle(s, out).max()) < 1e-2
    assert float(L.exterior_angle(out, s).min()) > math.pi - 1e-2


# ----------------------------------------------------------------------------------------------
# LCA depth


def geodesic_min_depth(p, q, c, n=20001):
    """Minimum distance from the origin along the geodesic p -> q, sampled densely (float64)."""
    sc = math.sqrt(c)
    d = float(L.distance(p, q, c)) * sc
    t = torch.linspace(0, 1, n, dtype=torch.float64).unsqueeze(-1)
    pts = (torch.sinh((1 - t) * d) * p + torch.sinh(t * d) * q) / math.sinh(d)
    return float(L.distance0(pts, c).min())


@pytest.mark.parametrize("c", CURVS)
def test_lca_depth_matches_mpmath_and_geodesic_minimum(c):
    for seed in SEEDS:
        p64, q64 = rand_points(6, 4, c, torch.float64, seed), rand_points(6, 4, c, torch.float64, seed + 9)
        ref = torch.tensor(
            [float(mp_lca(mp_lift(a[1:], c), mp_lift(b[1:], c), c)) for a, b in zip(p64, q64)],
            dtype=torch.float64,
        )
        for dtype in DTYPES:
            do = L.lca_depth(p64.to(dtype), q64.to(dtype), c)
            torch.testing.assert_close(do.double(), ref, **TOL[dtype])
            bound = torch.minimum(L.distance0(p64, c), L.distance0(q64, c))
            assert torch.all(do.double() <= bound + (1e-5 if dtype == torch.float32 else 1e-12))
        for a, b, r in zip(p64, q64, ref):
            assert geodesic_min_depth(a, b, c) == pytest.approx(float(r), abs=1e-6)
        # symmetric; an endpoint closest to the origin gives its own depth
        torch.testing.assert_close(L.lca_depth(q64, p64, c), L.lca_depth(p64, q64, c))
        torch.testing.assert_close(L.lca_depth(p64, p64, c), L.distance0(p64, c))


@pytest.mark.parametrize("dtype", DTYPES)
def test_pairwise_lca_depth_matches_elementwise(dtype):
    for c in CURVS:
        p = rand_points(12, 5, c, dtype, seed=11)
        pw = L.pairwise_lca_depth(p, c)
        assert pw.shape == (12, 12) and pw.dtype == dtype
        full = L.lca_depth(p.unsqueeze(1), p.unsqueeze(0), c)
        torch.testing.assert_close(pw, full, **TOL[dtype])
        torch.testing.assert_close(torch.diagonal(pw), L.distance0(p, c), **TOL[dtype])
    u = _u(5, 3, 12)
    assert torch.autograd.gradcheck(
        lambda u: L.pairwise_lca_depth(L.project(u, 0.6), 0.6), (u,), eps=1e-6, atol=1e-6
    )


def test_lca_depth_orders_siblings_above_cousins():
    # two points close together far out meet deeper than either does with a point in another direction
    c = 1.0
    p = L.project(torch.tensor([[3.0, 0.2, 0.0]], dtype=torch.float64))
    q = L.project(torch.tensor([[3.0, -0.2, 0.0]], dtype=torch.float64))
    r = L.project(torch.tensor([[0.0, 3.0, 0.0]], dtype=torch.float64))
    assert float(L.lca_depth(p, q, c)) > float(L.lca_depth(p, r, c)) + 0.5


# ----------------------------------------------------------------------------------------------
# gradients


def _u(n, d, seed, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, d, generator=g, dtype=torch.float64) * scale).requires_grad_(True)


def test_gradcheck_float64():
    c = torch.tensor(0.8, dtype=torch.float64, requires_grad=True)
    u, w = _u(4, 3, 0), _u(4, 3, 1, 1.5)
    v = _u(4, 3, 2)
    checks = {
        "distance": lambda u, w, c: L.distance(L.project(u, c), L.project(w, c), c),
        "distance0": lambda u, w, c: L.distance0(L.project(u, c), c),
        "log0": lambda u, w, c: L.log0(L.project(u, c), c),
        "exp0": lambda u, w, c: L.exp0(u, c),
        "from_klein": lambda u, w, c: L.from_klein(0.3 * torch.tanh(u), c),
        "exterior_angle": lambda u, w, c: L.exterior_angle(L.project(u, c), L.project(w, c), c),
        "pairwise_exterior_angle": lambda u, w, c: L.pairwise_exterior_angle(
            L.project(u, c), L.project(w, c), c
        ),
        "lca_depth": lambda u, w, c: L.lca_depth(L.project(u, c), L.project(w, c), c),
        "einstein_midpoint": lambda u, w, c: L.einstein_midpoint(
            L.project(torch.stack([u, w, 0.5 * u]), c), c
        ),
    }
    for name, fn in checks.items():
        assert torch.autograd.gradcheck(fn, (u, w, c), eps=1e-6, atol=1e-6), name
    ids = torch.tensor([0, 1, 1, 0])
    wts = torch.rand(4, dtype=torch.float64, generator=torch.Generator().manual_seed(3)).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda v, wts: L.segment_einstein_midpoint(L.project(v, 0.8), ids, 2, 0.8, wts),
        (v, wts),
        eps=1e-6,
        atol=1e-6,
    )
    # lca_depth in the clipped regime (nearest point is an endpoint) too
    near = _u(3, 3, 4, 0.2)
    far = (near.detach() * 8).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda a, b: L.lca_depth(L.project(a), L.project(b)), (near, far), eps=1e-6, atol=1e-6
    )


def test_per_point_curvature_broadcasts():
    c = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    u, w = _u(3, 4, 0).detach(), _u(3, 4, 1).detach()
    x, y = L.project(u, c), L.project(w, c)
    for i in range(3):
        ci = float(c[i])
        xi, yi = L.project(u[i], ci), L.project(w[i], ci)
        torch.testing.assert_close(x[i], xi)
        torch.testing.assert_close(L.distance(x, y, c)[i], L.distance(xi, yi, ci))
        torch.testing.assert_close(L.exterior_angle(x, y, c)[i], L.exterior_angle(xi, yi, ci))
        torch.testing.assert_close(L.lca_depth(x, y, c)[i], L.lca_depth(xi, yi, ci))
        torch.testing.assert_close(L.log0(x, c)[i], L.log0(xi, ci))
        torch.testing.assert_close(L.exp0(u, c)[i], L.exp0(u[i], ci))


@pytest.mark.parametrize("dtype", DTYPES)
def test_gradients_finite_at_edge_cases(dtype):
    big = torch.tensor([[1e4, 0.0, 0.0], [0.0, -3e3, 2e3]], dtype=dtype)
    small = torch.tensor([[1e-3, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=dtype)
    for a, b in [(big, small), (big, big * 1.001), (small, small), (big, big)]:
        ua, ub = a.clone().requires_grad_(True), b.clone().requires_grad_(True)
        x, y = L.project(ua), L.project(ub)
        total = (
            L.distance(x, y)
            + L.exterior_angle(x, y)
            + L.exterior_angle(y, x)
            + L.lca_depth(x, y)
            + L.distance0(x)
            + L.log0(y).sum(-1)
            + L.pairwise_exterior_angle(x, y).sum(-1)
            + L.einstein_midpoint(torch.stack([x, y], dim=-2)).sum(-1)
        )
        assert torch.isfinite(total).all()
        total.sum().backward()
        assert torch.isfinite(ua.grad).all() and torch.isfinite(ub.grad).all()


def test_public_surface():
    import h2g_points.geometry as geometry

    for name in geometry.__all__:
        assert hasattr(geometry, name), name
    for name in L.__all__:
        assert hasattr(L, name), name
