"""The ray-level terms of :func:`h2g_points.train.losses.hierarchy_loss` (leaf angle, compactness, max
norm) fused around one float64 matrix of ray-prototype dot products that also yields the prototypes:
:func:`_fused` (+ :func:`_fused_leaf`, :func:`_fused_compact`) differentiated by autograd, and
:class:`_RayTerms`, the same values with a hand-written backward (the training path)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from h2g_points.geometry import lorentz
from h2g_points.train.loss_terms import BatchPrototypes, _Rays


def _precise(x: Tensor, x64: Tensor) -> Tensor:
    """``x64``'s value (float64, computed without a graph) with ``x``'s gradient (the batch's dtype):
    the differences that cancel need float64 values, gradients do not need float64 arithmetic."""
    x = x.double()
    return x + (x64 - x).detach()


class _PreciseDots(torch.autograd.Function):
    """``x @ y.T`` as a float64 value from ``x64`` (= ``x`` in float64), returned twice; the second
    copy passes no gradient to ``y`` (the stop-gradient on the prototypes of the compactness term).
    Backward runs in ``x``'s dtype; both copies share one matmul forward and backward."""

    @staticmethod
    def forward(ctx, x, x64, y):
        ctx.save_for_backward(x, y)
        d = x64 @ y.to(x64.dtype).transpose(0, 1)
        return d, d.clone()

    @staticmethod
    def backward(ctx, g_full, g_sg):
        x, y = ctx.saved_tensors
        dt = x.dtype
        gx = (g_full + g_sg).to(dt) @ y.to(dt) if ctx.needs_input_grad[0] else None
        gy = (g_full.to(dt).transpose(0, 1) @ x).to(y.dtype) if ctx.needs_input_grad[2] else None
        return gx, None, gy


@dataclass
class _Fused:
    """Per-batch quantities shared by the terms of :func:`hierarchy_loss` (float64 values)."""

    protos: BatchPrototypes  # prototypes in the batch's dtype
    a: Tensor  # [B, M] ss . p^_m (p^ = unit direction of the prototype's space part)
    a_sg: Tensor  # [B, M] the same, passing no gradient to the prototypes
    s0: Tensor  # [B]
    r: Tensor  # [B] |ss|
    p0: Tensor  # [M]
    rp: Tensor  # [M] |ps|


def _fused(rays: _Rays, leaf_labels: Tensor, c) -> _Fused:
    """Prototypes and the ray-prototype dot products from ONE matmul.

    The prototype of leaf g is ``(A_g, V_g) / (sqrt(c) sqrt((A_g - |V_g|)(A_g + |V_g|)))`` with
    ``A_g = sum x0``, ``V_g = sum xs`` over its rays (the Einstein midpoint). Its space direction is
    ``V^_g``, so the matrix ``a = ss . V^`` [B, M] serves the leaf angles (``ss . p^``), the
    compactness distances and the midpoint itself: ``A_g - |V_g| = sum_i [(1/c)/(x0_i + |xs_i|) +
    (|xs_i| - xs_i . V^_g)]``, non-negative terms (the stable form of
    :func:`~h2g_points.geometry.lorentz.segment_einstein_midpoint`, its per-ray term read off the
    matrix instead of another pass over the rays). ``a``, ``|xs|`` and ``V`` get float64 values (the
    angle's ``|ss|^2 - a^2`` and the distance's ``-c<s,p>_L - 1`` cancel for nearby pairs), their
    gradients are computed in the batch's dtype. Time coordinates are read from the space parts
    (``x0 = sqrt(1/c + |xs|^2)``), so that they agree with them to float64 precision.
    """
    dt = rays.ss.dtype
    leaves, inv, counts = torch.unique(leaf_labels.long(), return_inverse=True, return_counts=True)
    M = int(leaves.numel())
    ss = rays.ss
    with torch.no_grad():
        ss64 = rays.s.detach().double()[:, 1:]  # casting the contiguous batch is faster than the view
        r64 = torch.linalg.vector_norm(ss64, dim=-1)
        V64 = ss64.new_zeros(M, ss.shape[1]).index_add_(0, inv, ss64)
    r = _precise(rays.r, r64).clamp_min(lorentz.NORM_SQ_FLOOR**0.5)
    V = _precise(ss.new_zeros(M, ss.shape[1]).index_add_(0, inv, ss), V64)
    cv = lorentz._curv(c, r)
    s0 = (1.0 / cv + r.square()).sqrt()  # from the space part: consistent with |xs| in float64
    nV = lorentz._norm(V)
    vhat = V / nV.unsqueeze(1)
    a, a_sg = _PreciseDots.apply(ss, ss64, vhat)
    a_own = a.gather(1, inv.unsqueeze(1)).squeeze(1)
    A = s0.new_zeros(M).index_add_(0, inv, s0)
    gap = s0.new_zeros(M).index_add_(0, inv, (1.0 / cv) / (s0 + r) + (r - a_own).clamp_min(0))
    scale = 1.0 / (cv.sqrt() * lorentz._safe_sqrt(gap * (A + nV)))
    p0, ps = A * scale, V * scale.unsqueeze(1)
    protos = torch.cat([p0.unsqueeze(1), ps], dim=1).to(dt)
    return _Fused(BatchPrototypes(leaves, inv, protos, counts), a, a_sg, s0, r, p0, nV * scale)


def _fused_leaf(f: _Fused, c, tau: float, dt: torch.dtype) -> Tensor | None:
    if f.protos.leaves.numel() < 2:
        return None
    cv = lorentz._curv(c, f.a)
    theta = lorentz.angle_from_dots(
        f.a, f.r.square(), f.s0, f.p0, f.rp, cv, lorentz.PAIRWISE_COINCIDENT_REL[dt], dt
    )
    return F.cross_entropy(-theta / tau, f.protos.inverse)


def _fused_compact(f: _Fused, c, margin: float, dt: torch.dtype) -> Tensor:
    inv = f.protos.inverse
    cv = lorentz._curv(c, f.a)
    dot = f.a_sg.gather(1, inv.unsqueeze(1)).squeeze(1) * f.rp.detach()[inv]  # ss . sg(ps_y)
    z = (cv * (f.s0 * f.p0.detach()[inv] - dot) - 1.0).clamp_min(0)  # -c<s, sg(p)>_L - 1
    d = 2.0 * torch.asinh(lorentz._safe_sqrt(0.5 * z)) / cv.sqrt()
    return F.relu(d.to(dt) - margin).square().mean()


class _RayTerms(torch.autograd.Function):
    """The ray-level terms of :func:`hierarchy_loss` with a hand-written backward: the same values as
    :func:`_fused` + :func:`_fused_leaf` + :func:`_fused_compact` + the max-norm term (the reference,
    which autograd differentiates), in a few passes over the batch.

    ``forward(ss [B, D], inv [B], M, c, tau, margin, max_norm, use_leaf, use_compact, use_norm)
    -> (leaf, compact, norm, prototypes [M, D+1])``. Values are formed in float64 as in :func:`_fused`
    (the cancelling differences need it); gradients in ``ss``'s dtype. The backward is the exact
    derivative of the mathematical expressions: the leaf angle ``theta = atan2(perp, radial)`` with
    ``perp^2 = |ss|^2 - a^2``, ``radial = sqrt(c)(p0 a - s0 |ps|)``, ``a = ss . ps^``; the compactness
    distance with the prototype detached; and the prototype ``p = S / (sqrt(c) n)``, ``S = (A, V)``
    the sum of the leaf's rays, ``n^2 = A^2 - |V|^2``, whose gradient is
    ``dL/dS = (g_p - c (g_p . p) J p) / (sqrt(c) n)`` (``J = diag(-1, 1, ..)``), so the gradient that
    the root and LCA terms send to the prototypes reaches the rays without a graph through the
    midpoint. ``c`` is a float here (a learnable curvature takes the autograd path).
    """

    @staticmethod
    def forward(ctx, ss, inv, M, c, tau, margin, max_norm, use_leaf, use_compact, use_norm):
        dt = ss.dtype
        B = ss.shape[0]
        sc = c**0.5
        floor = lorentz.NORM_SQ_FLOOR
        from h2g_points.train._kernels import ray_stats

        ss64, r, V = ray_stats(ss, inv, M)
        r2 = r.square()
        s0 = (1.0 / c + r2).sqrt_()
        nV = lorentz._norm(V)
        vhat = V / nV.unsqueeze(1)
        a = ss64 @ vhat.transpose(0, 1)  # [B, M]
        a_own = a.gather(1, inv.unsqueeze(1)).squeeze(1)
        A = s0.new_zeros(M).index_add_(0, inv, s0)
        gap = s0.new_zeros(M).index_add_(0, inv, (1.0 / c) / (s0 + r) + (r - a_own).clamp_min_(0))
        scale = 1.0 / (sc * lorentz._safe_sqrt(gap * (A + nV)))
        p0, rp = A * scale, nV * scale
        ps = V * scale.unsqueeze(1)
        zero = ss.new_zeros(())
        saved = {"dt": dt, "c": c, "M": M, "B": B, "tau": tau}
        leaf = zero
        kernel = None
        if use_leaf and M >= 2:
            from h2g_points.train._kernels import leaf_angle

            rel = lorentz.PAIRWISE_COINCIDENT_REL[dt]
            kernel = leaf_angle(a, r2, s0, p0, rp, inv, c, tau, rel, dt, ctx.needs_input_grad[0])
        if kernel is not None:  # compiled: the value and, for an upstream 1, the gradient pieces
            leaf = ss.new_tensor(kernel[0])
            saved.update(leaf_kernel=kernel[1:])
        elif use_leaf and M >= 2:
            # the two cancelling differences in float64, the rest in the batch's dtype
            perp_sq = a.square().neg_().add_(r2.unsqueeze(1)).clamp_min_(floor)
            radial = (a * (sc * p0)).sub_(torch.outer(sc * s0, rp)).to(dt)
            free = perp_sq > floor  # where the clamp holds perp, it has no gradient
            perp = perp_sq.sqrt_().to(dt)
            a_t, rp_t, p0_t = a.to(dt), rp.to(dt), p0.to(dt)
            rel = lorentz.PAIRWISE_COINCIDENT_REL[dt]
            coincident = (a_t - rp_t).square_().addcmul_(perp, perp) <= (rel * p0_t).square()
            inv_perp = torch.where(free, perp.reciprocal(), 0.0)
            theta = torch.atan2(perp, radial).masked_fill_(coincident, 0.0)
            logp = torch.log_softmax(theta.mul_(-1.0 / tau), dim=1)
            leaf = -logp.gather(1, inv.unsqueeze(1)).mean()
            saved.update(logp=logp, perp=perp, radial=radial, coincident=coincident, inv_perp=inv_perp, a=a_t)
        comp = zero
        if use_compact:
            z = (c * (s0 * p0.index_select(0, inv) - a_own * rp.index_select(0, inv)) - 1.0).clamp_min_(0)
            u = lorentz._safe_sqrt(0.5 * z)
            d = 2.0 * torch.asinh(u) / sc
            excess = F.relu(d.to(dt) - margin)
            comp = excess.square().mean()
            dd_dz = torch.where(u > floor**0.5, 1.0 / (2.0 * sc * u * (1.0 + u.square()).sqrt()), 0.0)
            saved.update(comp_excess=excess, dd_dz=dd_dz.to(dt))
        norm = zero
        if use_norm:
            excess = F.relu(torch.asinh(sc * r) / sc - max_norm)
            norm = excess.square().mean().to(dt)
            saved.update(norm_excess=excess.to(dt))
        saved.update(
            r=r.to(dt),
            s0=s0.to(dt),
            vhat=vhat.to(dt),
            p0=p0.to(dt),
            rp=rp.to(dt),
            scale=scale.to(dt),
            ps=ps.to(dt),
        )
        ctx.saved = saved
        ctx.save_for_backward(ss, inv)
        return leaf, comp, norm, torch.cat([p0.unsqueeze(1), ps], dim=1).to(dt)

    @staticmethod
    def backward(ctx, g_leaf, g_comp, g_norm, g_protos):
        ss, inv = ctx.saved_tensors
        S = ctx.saved
        dt, c, M, B = S["dt"], S["c"], S["M"], S["B"]
        sc = c**0.5
        r, s0, vhat, p0, rp = S["r"], S["s0"], S["vhat"], S["p0"], S["rp"]
        coef = ss.new_zeros(B)  # the gradient's component along ss_b
        g_a = ss.new_zeros(B, M)  # dL/da where a passes gradient to the rays and to the prototypes
        g_p0 = g_protos[:, 0].to(dt) if g_protos is not None else ss.new_zeros(M)
        g_ps = g_protos[:, 1:].to(dt) if g_protos is not None else ss.new_zeros(M, ss.shape[1])
        g_rp = ss.new_zeros(M)
        if "leaf_kernel" in S and g_leaf is not None:
            k_a, k_coef, k_p0, k_rp = S["leaf_kernel"]
            gl = g_leaf.to(dt)
            g_a = k_a * gl
            coef = k_coef * gl
            g_p0 = g_p0 + k_p0 * gl
            g_rp = k_rp * gl
        if "logp" in S and g_leaf is not None:
            G = S["logp"].exp()  # softmax
            G.scatter_add_(1, inv.unsqueeze(1), G.new_full((B, 1), -1.0))
            perp, radial, a = S["perp"], S["radial"], S["a"]
            den = perp.square().addcmul_(radial, radial).clamp_min_(lorentz.NORM_SQ_FLOOR)
            G.mul_(g_leaf.to(dt) * (-1.0 / (S["tau"] * B))).div_(den).masked_fill_(S["coincident"], 0.0)
            GE = G * radial  # dL/dperp
            GF = G.mul_(perp).neg_()  # dL/dradial
            GEp = GE.mul_(S["inv_perp"])  # dL/dperp / perp
            torch.addcmul(GF * (sc * p0), GEp, a, value=-1.0, out=g_a)  # d perp/da = -a/perp
            coef += GEp.sum(1)  # d perp/d ss = ss / perp through |ss|^2
            coef -= (GF @ rp) * (sc / s0)
            g_p0 = g_p0 + sc * (GF * a).sum(0)
            g_rp -= sc * (s0 @ GF)
        # through the prototypes: p = (p0, ps), ps = rp vhat, p = S / (sqrt(c) n)
        g_vhat = g_a.transpose(0, 1) @ ss  # [M, D]
        g_vhat -= (g_vhat * vhat).sum(1, keepdim=True) * vhat
        g_ps = (
            g_ps + g_rp.unsqueeze(1) * vhat + g_vhat / rp.clamp_min(lorentz.NORM_SQ_FLOOR**0.5).unsqueeze(1)
        )
        ps, scale = S["ps"], S["scale"]
        k = g_p0 * p0 + (g_ps * ps).sum(1)
        g_A = scale * (g_p0 - c * k * p0)
        g_V = scale.unsqueeze(1) * (g_ps + (c * k).unsqueeze(1) * ps)
        coef += g_A.index_select(0, inv) / s0
        if "comp_excess" in S and g_comp is not None:  # the prototype is detached here
            gz = (g_comp.to(dt) * 2.0 / B) * S["comp_excess"] * S["dd_dz"]
            coef += gz * c * p0.index_select(0, inv) / s0
            g_a.scatter_add_(1, inv.unsqueeze(1), (-c * gz * rp.index_select(0, inv)).unsqueeze(1))
        if "norm_excess" in S and g_norm is not None:
            coef += (g_norm.to(dt) * 2.0 / B) * S["norm_excess"] / ((1.0 + c * r.square()).sqrt() * r)
        g_ss = torch.addmm(g_V.index_select(0, inv), g_a, vhat).addcmul_(coef.unsqueeze(1), ss)
        return g_ss, None, None, None, None, None, None, None, None, None
