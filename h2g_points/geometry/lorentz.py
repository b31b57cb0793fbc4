"""The Lorentz (hyperboloid) model of hyperbolic space, as pure functions of torch tensors.

Conventions (fixed; checked against MERU, geoopt and HypHC):

- A point is ``x: [..., D+1]`` with the time coordinate first, on the hyperboloid
  ``{x : <x,x>_L = -1/c, x0 > 0}`` of curvature ``-c`` (``c > 0``); the origin is
  ``O = (1/sqrt(c), 0, ..., 0)``; ``<x,y>_L = -x0*y0 + xs.ys``.
- Tangent vectors at the origin are ``v: [..., D]`` (the time component is 0 there and is dropped).
- ``c`` is a positive float or a tensor (a 0-dim tensor, or one that broadcasts against the leading
  dimensions ``[...]``, e.g. a learnable curvature); every function takes float32 and float64.

Numerics. The textbook forms ``arccosh(-c<x,y>_L)``, ``arccos(...)`` of the exterior angle and
``1 - |k|^2`` of Klein points all cancel catastrophically in float32 (``1 + 1e-8 == 1``), near the
origin, for nearby points and far from the origin. Every function here uses an equivalent form made
of non-negative terms that are computed from coordinate *differences* (``asinh``, ``atan2`` and
``artanh``-as-``asinh`` forms), so no ``arccosh``/``arccos`` argument needs clamping at all. What
remains are the named constants below: a floor on squared norms (so that unit vectors and square
roots have finite gradients at zero), a test for exactly coincident points (whose angle and distance
are 0 with a zero gradient), a floor on ``|k_j - k_i|^2`` in :func:`lca_depth`, the Klein boundary
margin of :func:`from_klein` and the largest argument of :func:`exp0`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "NORM_SQ_FLOOR",
    "COINCIDENT_REL",
    "PAIRWISE_COINCIDENT_REL",
    "KLEIN_DIFF_SQ_FLOOR",
    "KLEIN_BOUNDARY_EPS",
    "EXP0_MAX_ARG",
    "inner",
    "project",
    "origin",
    "distance",
    "distance0",
    "log0",
    "exp0",
    "to_klein",
    "from_klein",
    "einstein_midpoint",
    "segment_einstein_midpoint",
    "segment_midpoint_parts",
    "exterior_angle",
    "pairwise_exterior_angle",
    "angle_from_dots",
    "lca_depth",
    "pairwise_lca_depth",
]

NORM_SQ_FLOOR = 1e-30
"""Floor on squared norms before a square root or a division: ``sqrt(1e-30) = 1e-15`` is far below
float32 resolution of any O(1) coordinate (6e-8) and representable in float32 (min normal 1.2e-38),
so a zero vector gets a finite (zero) gradient instead of 0/0 while no real norm is changed."""

COINCIDENT_REL = {torch.float32: 1e-5, torch.float64: 1e-12}
"""Two points whose space parts differ by at most this times the reference point's time coordinate
``p0`` (its largest coordinate) are the same point at that precision: their exterior angle is 0 with a
zero gradient. This is the case ``s == p`` of a leaf seen by one ray (or by identical rays), whose
prototype lands within a few ulps (~1e-7 p0 in float32) of the ray; its angle would otherwise be
rounding noise anywhere in [0, pi] with gradients ~1/|s - p|."""

PAIRWISE_COINCIDENT_REL = {torch.float32: 1e-5, torch.float64: 1e-7}
"""The same for the matmul forms (:func:`pairwise_exterior_angle`, :func:`angle_from_dots`): their
float64 ``|ss|^2 - a^2`` resolves ``|s - p|`` down to ~1e-8 |ss| only, so float64 inputs closer than
1e-7 p0 count as coincident there."""

KLEIN_DIFF_SQ_FLOOR = {torch.float32: 1e-12, torch.float64: 1e-24}
"""Floor on ``|k_j - k_i|^2`` in :func:`lca_depth` (the segment parameter t is 0/0 for coincident
points). Below it the segment is shorter than ~1e-6 (float32) and both ends have the same depth, so
the value of t does not matter; t carries no gradient (see :func:`lca_depth`)."""

KLEIN_BOUNDARY_EPS = {torch.float32: 1e-6, torch.float64: 1e-14}
""":func:`from_klein` clamps ``1 - |k|^2`` to at least this: the largest float32 Klein radius it can
lift is at hyperbolic distance ~7.3/sqrt(c) from the origin (float64: ~16.5/sqrt(c)). Klein points
closer to the boundary than that are not resolved by their own coordinates."""

EXP0_MAX_ARG = 30.0
""":func:`exp0` clamps ``sqrt(c)|v|`` to this (``sinh(30)^2 = 2.8e25``, so inner products over a few
hundred dimensions stay finite in float32). ``log0(exp0(v)) == v`` holds below it."""


# ----------------------------------------------------------------------------------------------
# helpers


def _curv(c, ref: Tensor) -> Tensor:
    """Curvature as a tensor of ``ref``'s dtype and device (shape as given: scalar or ``[...]``)."""
    if isinstance(c, Tensor):
        return c.to(dtype=ref.dtype, device=ref.device)
    return torch.tensor(float(c), dtype=ref.dtype, device=ref.device)


def _col(t: Tensor) -> Tensor:
    """A per-point scalar ``[...]`` as a column ``[..., 1]`` to scale vectors ``[..., D]``."""
    return t.unsqueeze(-1) if t.dim() > 0 else t


def _norm(x: Tensor) -> Tensor:
    """``|x|`` over the last dim, floored at ``sqrt(NORM_SQ_FLOOR)`` (finite, zero gradient at x == 0)."""
    return torch.linalg.vector_norm(x, dim=-1).clamp_min(NORM_SQ_FLOOR**0.5)


def _safe_sqrt(x: Tensor) -> Tensor:
    return x.clamp_min(NORM_SQ_FLOOR).sqrt()


def _split(x: Tensor) -> tuple[Tensor, Tensor]:
    return x[..., 0], x[..., 1:]


def _cosh_dist_minus_one(x: Tensor, y: Tensor, c: Tensor) -> Tensor:
    """``z = -c<x,y>_L - 1 = cosh(sqrt(c) d(x,y)) - 1 >= 0`` without cancellation.

    With ``rho = asinh(sqrt(c)|xs|)`` (so ``sqrt(c)x0 = cosh rho``) and ``phi`` the angle between the
    space parts, ``-c<x,y>_L = cosh(rho_x - rho_y) + sinh(rho_x) sinh(rho_y) (1 - cos phi)``, i.e.
    ``z = 2 sinh^2((rho_x - rho_y)/2) + c (|xs||ys| - xs.ys)``: two non-negative terms. The radial
    difference is formed from ``delta = xs - ys`` and ``sigma = xs + ys``, never by subtracting
    rounded values: ``rho_x - rho_y = asinh(delta.sigma / (|xs| y0 + |ys| x0))``. The angular term,
    for nearby points (``|delta| <= max(|xs|, |ys|) / 2``), is
    ``| |ys| delta - ys (delta.sigma)/(|xs| + |ys|) |^2 / (2|xs||ys|)`` (also from ``delta``), and
    ``|xs||ys| - xs.ys`` otherwise (whose rounding is then small against z). So nearby points keep
    full relative precision. Points are read from their space parts (``x0 = sqrt(1/c + |xs|^2)``).
    """
    xs, ys = x[..., 1:], y[..., 1:]
    delta, sigma = xs - ys, xs + ys
    rx, ry = _norm(xs), _norm(ys)
    inv_c = 1.0 / c
    x0 = (inv_c + rx.square()).sqrt()
    y0 = (inv_c + ry.square()).sqrt()
    ds = (delta * sigma).sum(-1)  # |xs|^2 - |ys|^2
    drho = torch.asinh(ds / (rx * y0 + ry * x0))
    near = delta.square().sum(-1) <= 0.25 * torch.maximum(rx, ry).square()
    one = torch.ones_like(rx)
    rxn, ryn = torch.where(near, rx, one), torch.where(near, ry, one)  # no 1/0 in the unused branch
    vec = ryn.unsqueeze(-1) * delta - ys * (ds / (rxn + ryn)).unsqueeze(-1)
    ang_near = 0.5 * vec.square().sum(-1) / (rxn * ryn)
    ang_far = (rx * ry - (xs * ys).sum(-1)).clamp_min(0)
    return 2.0 * torch.sinh(0.5 * drho).square() + c * torch.where(near, ang_near, ang_far)


# ----------------------------------------------------------------------------------------------
# the model


def inner(x: Tensor, y: Tensor) -> Tensor:
    """Lorentz inner product ``<x,y>_L = -x0*y0 + xs.ys``: ``[..., D+1] x [..., D+1] -> [...]``."""
    return -x[..., 0] * y[..., 0] + (x[..., 1:] * y[..., 1:]).sum(-1)


def project(u: Tensor, c=1.0) -> Tensor:
    """The paper's Pi_c: ``u [..., D] -> (sqrt(1/c + |u|^2), u) [..., D+1]`` on the hyperboloid."""
    cv = _curv(c, u)
    x0 = (1.0 / cv + u.square().sum(-1)).sqrt()
    return torch.cat([x0.unsqueeze(-1), u], dim=-1)


def origin(dim: int, c=1.0, *, dtype=torch.float32, device=None) -> Tensor:
    """The origin ``(1/sqrt(c), 0, ..., 0)`` of ``H^dim`` as a ``[dim+1]`` tensor."""
    o = torch.zeros(dim + 1, dtype=dtype, device=device)
    o[0] = 1.0 / math.sqrt(float(c))
    return o


def distance(x: Tensor, y: Tensor, c=1.0) -> Tensor:
    """Geodesic distance ``arccosh(-c<x,y>_L) / sqrt(c)``: ``[..., D+1] x [..., D+1] -> [...]``.

    Computed as ``2 asinh(sqrt(z/2)) / sqrt(c)`` with ``z = -c<x,y>_L - 1`` from
    :func:`_cosh_dist_minus_one` (no cancellation near the origin, for nearby points or far out).
    ``distance(x, x) == 0`` with a zero (sub)gradient. Broadcasting materialises ``[..., D]``
    differences: for all pairs of two large sets use a matmul form instead.
    """
    cv = _curv(c, x)
    z = _cosh_dist_minus_one(x, y, cv)
    return 2.0 * torch.asinh(_safe_sqrt(0.5 * z)) / cv.sqrt()


def distance0(x: Tensor, c=1.0) -> Tensor:
    """Distance from the origin ``asinh(sqrt(c)|xs|) / sqrt(c)`` (= ``|log0(x)|``): ``[..., D+1] -> [...]``."""
    cv = _curv(c, x)
    sc = cv.sqrt()
    return torch.asinh(sc * _norm(x[..., 1:])) / sc


def log0(x: Tensor, c=1.0) -> Tensor:
    """Logarithmic map at the origin ``asinh(sqrt(c)|xs|) / (sqrt(c)|xs|) * xs``: ``[..., D+1] -> [..., D]``."""
    cv = _curv(c, x)
    xs = x[..., 1:]
    z = _col(cv.sqrt()) * _norm(xs).unsqueeze(-1)
    return torch.asinh(z) / z * xs


def exp0(v: Tensor, c=1.0) -> Tensor:
    """Exponential map at the origin (inverse of :func:`log0`): ``v [..., D] -> [..., D+1]``.

    ``xs = sinh(sqrt(c)|v|) / (sqrt(c)|v|) * v`` and ``x0`` from :func:`project`, so the result is on
    the hyperboloid to rounding. ``sqrt(c)|v|`` is clamped to :data:`EXP0_MAX_ARG`.
    """
    cv = _curv(c, v)
    n = _norm(v).unsqueeze(-1)
    z = _col(cv.sqrt()) * n
    zc = z.clamp_max(EXP0_MAX_ARG)
    xs = torch.sinh(zc) / z * v
    return project(xs, cv)


def to_klein(x: Tensor) -> Tensor:
    """Klein coordinates ``k = xs / x0`` in the open unit ball (for every c): ``[..., D+1] -> [..., D]``."""
    return x[..., 1:] / x[..., :1]


def from_klein(k: Tensor, c=1.0) -> Tensor:
    """Inverse of :func:`to_klein`: ``(1, k) / (sqrt(c) sqrt(1 - |k|^2))``; ``k [..., D] -> [..., D+1]``.

    ``1 - |k|^2`` is clamped to :data:`KLEIN_BOUNDARY_EPS` (points on or outside the unit sphere are
    pulled inside; see the constant for the reach).
    """
    cv = _curv(c, k)
    gap = (1.0 - k.square().sum(-1)).clamp_min(KLEIN_BOUNDARY_EPS[k.dtype])
    scale = 1.0 / (cv.sqrt() * gap.sqrt())
    return torch.cat([scale.unsqueeze(-1), _col(scale) * k], dim=-1)


# ----------------------------------------------------------------------------------------------
# Einstein midpoints


def _midpoint_from_sums(A: Tensor, V: Tensor, gap: Tensor, c: Tensor) -> Tensor:
    """Normalise ``S = (A, V)`` (a positive combination of points) onto the hyperboloid, given
    ``gap = A - |V| >= 0`` computed without cancellation: ``S / (sqrt(c) sqrt((A - |V|)(A + |V|)))``."""
    n = _norm(V)
    lorentz_sq = gap.clamp_min(0) * (A + n)  # = -<S,S>_L = A^2 - |V|^2
    scale = 1.0 / (c.sqrt() * _safe_sqrt(lorentz_sq))
    return torch.cat([(A * scale).unsqueeze(-1), _col(scale) * V], dim=-1)


def einstein_midpoint(x: Tensor, c=1.0, weights: Tensor | None = None) -> Tensor:
    """The paper's Klein-coordinate Einstein midpoint, reducing over dim -2: ``[..., M, D+1] -> [..., D+1]``.

    ``kappa^-1( sum_i w_i gamma_i k_i / sum_i w_i gamma_i )`` with ``k_i = kappa(x_i)`` and Lorentz factor
    ``gamma_i = 1/sqrt(1 - |k_i|^2) = sqrt(c) x0_i``; equivalently ``S / (sqrt(c) sqrt(-<S,S>_L))`` with
    ``S = sum_i w_i x_i``. ``weights [..., M]`` (>= 0, not all 0) multiply the Lorentz factors.

    ``-<S,S>_L = A^2 - |V|^2`` (``A = sum w x0``, ``V = sum w xs``) cancels for clustered points far
    from the origin; it is computed as ``(A - |V|)(A + |V|)`` with
    ``A - |V| = sum_i w_i [ (1/c)/(x0_i + |xs_i|) + |xs_i| |xs_i^ - V^|^2 / 2 ]`` (non-negative terms;
    ``+ |xs_i| (1 - |V^|^2) / 2`` keeps it exact where ``V = 0`` and ``V^`` is not a unit vector).
    """
    cv = _curv(c, x)
    x0, xs = _split(x)
    w = torch.ones_like(x0) if weights is None else weights.to(x.dtype)
    A = (w * x0).sum(-1)
    V = (w.unsqueeze(-1) * xs).sum(-2)
    r = _norm(xs)
    vhat = V / _norm(V).unsqueeze(-1)
    short = 1.0 - vhat.square().sum(-1)  # 0, or 1 where V == 0
    dev = (xs / r.unsqueeze(-1) - vhat.unsqueeze(-2)).square().sum(-1)
    cm = _col(cv)  # per-point curvature broadcasts against [..., M]
    gap = (w * ((1.0 / cm) / (x0 + r) + 0.5 * r * (dev + short.unsqueeze(-1)))).sum(-1)
    return _midpoint_from_sums(A, V, gap, cv)


def segment_einstein_midpoint(
    x: Tensor, segment_ids: Tensor, n_segments: int, c=1.0, weights: Tensor | None = None
) -> Tensor:
    """Einstein midpoints of many groups at once: ``x [N, D+1]``, ``segment_ids [N]`` in
    ``0..n_segments-1`` -> ``[n_segments, D+1]`` (e.g. leaf prototypes of a batch of rays).

    The same stable form as :func:`einstein_midpoint`, with sums by ``index_add`` (one pass over the
    rows, no loop over groups). ``c`` is a scalar here. An empty segment gives the origin.
    """
    return segment_midpoint_parts(x[:, 0], x[:, 1:], segment_ids, n_segments, c, weights)


def segment_midpoint_parts(
    x0: Tensor,
    xs: Tensor,
    segment_ids: Tensor,
    n_segments: int,
    c=1.0,
    weights: Tensor | None = None,
    xs_norm: Tensor | None = None,
) -> Tensor:
    """:func:`segment_einstein_midpoint` of points given as time ``x0 [N]`` and space ``xs [N, D]``
    parts (``xs_norm = |xs|`` if already computed), so that a caller slicing a batch once does not
    pay a slice's backward pass per use."""
    cv = _curv(c, xs)
    seg = segment_ids.long()
    r = _norm(xs) if xs_norm is None else xs_norm.clamp_min(NORM_SQ_FLOOR**0.5)
    wx0 = x0 if weights is None else weights.to(xs.dtype) * x0
    A = x0.new_zeros(n_segments).index_add_(0, seg, wx0)
    wxs = xs if weights is None else weights.to(xs.dtype).unsqueeze(-1) * xs
    V = xs.new_zeros(n_segments, xs.shape[-1]).index_add_(0, seg, wxs)
    vhat = V / _norm(V).unsqueeze(-1)
    short = 1.0 - vhat.square().sum(-1)  # 0, or 1 where V == 0
    dev = torch.linalg.vector_norm(xs / r.unsqueeze(-1) - vhat[seg], dim=-1).square() + short[seg]
    per = (1.0 / cv) / (x0 + r) + 0.5 * r * dev
    if weights is not None:
        per = weights.to(xs.dtype) * per
    gap = x0.new_zeros(n_segments).index_add_(0, seg, per)
    empty = A <= 0
    if bool(empty.any()):  # the origin: A = 1/sqrt(c), V = 0, gap = A
        one = 1.0 / cv.sqrt()
        A = torch.where(empty, one, A)
        gap = torch.where(empty, one, gap)
    return _midpoint_from_sums(A, V, gap, cv)


# ----------------------------------------------------------------------------------------------
# exterior angle


def _angle_from_components(perp: Tensor, radial: Tensor, coincident: Tensor) -> Tensor:
    """``atan2(perp, radial)`` with 0 (and zero gradient) where the points coincide."""
    if not bool(coincident.any()):
        return torch.atan2(perp, radial)
    one = torch.ones_like(radial)
    a = torch.atan2(torch.where(coincident, one, perp), torch.where(coincident, one, radial))
    return torch.where(coincident, torch.zeros_like(a), a)


def exterior_angle(p: Tensor, s: Tensor, c=1.0) -> Tensor:
    """The paper's theta(p, s) (MERU's ``oxy_angle``), broadcasting: ``[..., D+1] x [..., D+1] -> [...]``.

    The angle at ``p`` of the triangle (O, p, s) between the geodesic from p to s and the ray from
    the origin through p (continued beyond p), in ``[0, pi]``; equal to
    ``arccos((s0 + c p0 <p,s>_L) / (|ps| sqrt((c<p,s>_L)^2 - 1)))``. Small when s lies "outward" of p.

    Computed in the tangent space at p: ``log_p(s)`` has radial component (along the outward unit
    vector ``sqrt(c)(|ps|, p0 ps^)``) ``sqrt(c)(p0 a - s0 |ps|)`` with ``a = ps^.ss``, and
    perpendicular component ``|ss - a ps^|``; ``theta = atan2(perp, radial)``. Both are formed from
    ``delta = ss - ps``: ``perp = |delta - (ps^.delta) ps^|`` and, for ``a > 0``, the radial part as
    ``((a - r)(a + r)/c - perp^2 r^2) / (p0 a + s0 r)`` with ``a - r = ps^.delta`` (``r = |ps|``); so
    the angle keeps full relative precision for nearby points. Coincident points (``|delta|`` at most
    :data:`COINCIDENT_REL` ``* p0``) give 0 with a zero gradient. At ``ps == 0`` (p at the origin) the
    angle is undefined; the result is pi/2 there.
    """
    cv = _curv(c, p)
    p0, ps = _split(p)
    s0, ss = _split(s)
    delta = ss - ps
    r = _norm(ps)
    phat = ps / r.unsqueeze(-1)
    a_minus_r = (phat * delta).sum(-1)
    a = r + a_minus_r
    perp_vec = delta - a_minus_r.unsqueeze(-1) * phat
    perp = _norm(perp_vec)
    direct = p0 * a - s0 * r
    pos = a > 0
    den = torch.where(pos, p0 * a + s0 * r, torch.ones_like(a))
    rational = (a_minus_r * (a + r) / cv - perp.square() * r.square()) / den
    radial = cv.sqrt() * torch.where(pos, rational, direct)
    coincident = delta.square().sum(-1) <= (COINCIDENT_REL[p.dtype] * p0).square()
    return _angle_from_components(perp, radial, coincident)


def pairwise_exterior_angle(p: Tensor, s: Tensor, c=1.0) -> Tensor:
    """theta(p_m, s_b) for all pairs by matrix products: ``p [M, D+1]``, ``s [B, D+1]`` -> ``[B, M]``
    in ``s``'s dtype.

    The same ``atan2(perp, radial)`` as :func:`exterior_angle`, with ``a = ss.ps^`` from one matmul,
    ``perp^2 = |ss|^2 - a^2`` and ``radial = sqrt(c)(p0 a - s0 |ps|)``: O(B M + (B + M) D) memory. Those
    two cancel for nearby pairs, so they are formed in float64 with the time coordinates recomputed
    from the space parts (``x0 = sqrt(1/c + |xs|^2)``: a float32 ``x0`` is rounded on its own); the
    absolute angle error is then ~1e-8 |ss| / d for a pair at distance d, below what float32 inputs
    resolve. Coincident pairs (closer than :data:`PAIRWISE_COINCIDENT_REL` ``* p0``) give 0. ``c`` is a
    scalar.
    """
    rel = PAIRWISE_COINCIDENT_REL[s.dtype]
    cv = _curv(c, p).double()
    ps, ss = p.double()[:, 1:], s.double()[:, 1:]
    rp = _norm(ps)
    ss_sq = ss.square().sum(-1)
    p0 = (1.0 / cv + rp.square()).sqrt()  # time coordinates from the space parts, in float64
    s0 = (1.0 / cv + ss_sq).sqrt()
    a = (ss @ ps.transpose(0, 1)) / rp
    return angle_from_dots(a, ss_sq, s0, p0, rp, cv, rel, s.dtype)


def angle_from_dots(
    a: Tensor,
    ss_sq: Tensor,
    s0: Tensor,
    p0: Tensor,
    rp: Tensor,
    c: Tensor,
    rel: float,
    out_dtype: torch.dtype | None = None,
) -> Tensor:
    """The core of :func:`pairwise_exterior_angle`: ``a [B, M] = ss.ps^``, ``ss_sq = |ss|^2 [B]``,
    ``s0 [B]``, ``p0 [M]``, ``rp = |ps| [M]`` (float64 for accuracy) -> theta ``[B, M]``; pairs with
    ``|ss - ps| <= rel * p0`` give 0. The two cancelling differences are formed in the inputs'
    dtype; the rest (square root, atan2) runs in ``out_dtype`` (default: the same)."""
    perp_sq = (ss_sq.unsqueeze(-1) - a.square()).clamp_min(NORM_SQ_FLOOR)
    sc = c.sqrt()
    radial = (sc * p0).unsqueeze(0) * a - (sc * s0).unsqueeze(-1) * rp.unsqueeze(0)
    with torch.no_grad():
        coincident = perp_sq + (a - rp).square() <= (rel * p0).square()
    if out_dtype is not None:
        perp_sq, radial = perp_sq.to(out_dtype), radial.to(out_dtype)
    return _angle_from_components(perp_sq.sqrt(), radial, coincident)


# ----------------------------------------------------------------------------------------------
# LCA depth


def lca_depth(p: Tensor, q: Tensor, c=1.0) -> Tensor:
    """The paper's d_o(p, q): distance from the origin of the point of the geodesic segment [p, q]
    closest to it (HypHC's continuous LCA), broadcasting: ``[..., D+1] x [..., D+1] -> [...]``.

    In Klein coordinates (geodesics are straight), ``t = clip(-k_i.(k_j - k_i) / |k_j - k_i|^2, 0, 1)``
    and ``k^ = k_i + t (k_j - k_i)``, ``d_o = artanh(|k^|) / sqrt(c)``. Here the Klein point ``k^`` is
    lifted as the combination ``M = alpha p + beta q`` (``alpha = (1-t)/p0``, ``beta = t/q0``), whose
    ``-c<M,M>_L = (alpha + beta)^2 + 2 alpha beta z`` with ``z = -c<p,q>_L - 1 >= 0``, so
    ``d_o = asinh(sqrt(c)|Ms| / sqrt((alpha + beta)^2 + 2 alpha beta z)) / sqrt(c)``: no ``1 - |k|^2``
    near the boundary. ``k_j - k_i`` is formed from ``qs - ps``; its square is floored by
    :data:`KLEIN_DIFF_SQ_FLOOR`. ``t`` carries no gradient: at an interior t it minimises the depth
    (so the derivative through t is 0 there) and a clipped t is constant, hence the gradient is the
    exact one, while the ill-conditioned t of nearby points cannot inject large gradients.
    ``d_o <= min(distance0(p), distance0(q))``.
    """
    cv = _curv(c, p)
    p0, ps = _split(p)
    q0, qs = _split(q)
    with torch.no_grad():
        delta = qs - ps
        sigma = qs + ps
        dt = (delta * sigma).sum(-1) / (p0 + q0)  # = q0 - p0
        dk = delta / q0.unsqueeze(-1) - ps * (dt / (p0 * q0)).unsqueeze(-1)  # k_j - k_i
        ki = ps / p0.unsqueeze(-1)
        den = dk.square().sum(-1).clamp_min(KLEIN_DIFF_SQ_FLOOR[p.dtype])
        t = (-(ki * dk).sum(-1) / den).clamp(0.0, 1.0)
    alpha = (1.0 - t) / p0
    beta = t / q0
    m_space = alpha.unsqueeze(-1) * ps + beta.unsqueeze(-1) * qs
    z = _cosh_dist_minus_one(p, q, cv)
    lorentz = (alpha + beta).square() + 2.0 * alpha * beta * z
    sc = cv.sqrt()
    return torch.asinh(sc * _norm(m_space) / lorentz.sqrt()) / sc


def pairwise_lca_depth(p: Tensor, c=1.0) -> Tensor:
    """:func:`lca_depth` for all pairs of ``p [M, D+1]`` -> ``[M, M]`` (symmetric; the diagonal is
    each point's distance from the origin), in ``p``'s dtype.

    The same segment parameter and ``asinh`` form, from Gram matrices of the space and Klein
    coordinates computed in float64 (their differences cancel for nearby pairs; float64 leaves an
    absolute error ~1e-8, far below float32 resolution of the inputs). ``t`` carries no gradient, as in
    :func:`lca_depth`. A few matmuls of M x D: use it to score many triplets of few prototypes.
    """
    cv = _curv(c, p).double()
    x = p.double()
    p0, ps = x[:, 0], x[:, 1:]
    gram = ps @ ps.transpose(0, 1)  # ps_i . ps_j
    sq = torch.diagonal(gram)
    with torch.no_grad():
        k_gram = gram / (p0.unsqueeze(0) * p0.unsqueeze(1))
        k_sq = torch.diagonal(k_gram)
        dk_sq = (k_sq.unsqueeze(1) + k_sq.unsqueeze(0) - 2.0 * k_gram).clamp_min(
            KLEIN_DIFF_SQ_FLOOR[torch.float64]
        )
        t = ((k_sq.unsqueeze(1) - k_gram) / dk_sq).clamp(0.0, 1.0)  # row i: from p_i towards p_j
    alpha = (1.0 - t) / p0.unsqueeze(1)
    beta = t / p0.unsqueeze(0)
    m_sq = alpha.square() * sq.unsqueeze(1) + 2.0 * alpha * beta * gram + beta.square() * sq.unsqueeze(0)
    z = (cv * (p0.unsqueeze(1) * p0.unsqueeze(0) - gram) - 1.0).clamp_min(0)
    lorentz = (alpha + beta).square() + 2.0 * alpha * beta * z
    sc = cv.sqrt()
    depth = torch.asinh(sc * _safe_sqrt(m_sq.clamp_min(0)) / lorentz.sqrt()) / sc
    return depth.to(p.dtype)
