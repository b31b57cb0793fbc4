"""The hierarchy losses of the paper (Sec. 3.2) over a batch of ray features, and a Euclidean baseline.

A batch is ``s: [B, D+1]`` ray features on the Lorentz hyperboloid (curvature ``c``), their leaf
labels ``[B]`` (int, a subset of ``0..L-1`` of one image's forest) and the image's :class:`Forest`.

    forest = Forest.from_parents(sup.parents, n_leaves)
    total, parts = hierarchy_loss(s, leaf_labels, forest, cfg.loss, c, generator=g)

Terms (each a function here, combined by :func:`hierarchy_loss`):

- prototypes ``p_l``: Einstein midpoints of the rays of each observed leaf (:func:`batch_prototypes`);
- ``L_leaf`` (:func:`leaf_angle_loss`): every ray classified against the observed leaf prototypes,
  logits ``-theta(p_v, s_r) / tau_leaf``;
- ``L_root`` (:func:`root_angle_loss`): every observed prototype classified against root centroids,
  logits ``-theta(q_rho, p_l) / tau_root``;
- ``L_comp`` (:func:`compactness_loss`): ``ReLU(d(s_r, sg(p_{y_r})) - epsilon)^2``;
- ``L_LCA`` (:func:`lca_order_loss`): softmax ranking of ``d_o(i,j)`` above ``d_o(i,k)``, ``d_o(j,k)``
  for triplets from :func:`sample_lca_triplets`;
- ``L_norm`` (:func:`max_norm_loss`): ``ReLU(|log0(s_r)| - max_norm)^2``.

Leaf labels are relabelled to the observed set internally, so every loss is invariant to a
permutation of leaf ids (with the forest permuted alike). A term with nothing to compare (one observed
leaf, one observed root, no valid triplet) is exactly 0, with zero and finite gradients.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from h2g_points.config.train import LossConfig
from h2g_points.errors import InputError
from h2g_points.geometry import lorentz

__all__ = [
    "Forest",
    "BatchPrototypes",
    "batch_prototypes",
    "leaf_angle_loss",
    "root_angle_loss",
    "compactness_loss",
    "sample_lca_triplets",
    "lca_order_loss",
    "max_norm_loss",
    "hierarchy_loss",
    "euclidean_loss",
]


# ----------------------------------------------------------------------------------------------
# the forest


@dataclass(frozen=True)
class Forest:
    """One image's hierarchy forest over ``L`` leaves and ``I`` internal nodes (``N = L + I``).

    Nodes ``0..L-1`` are the leaves, ``L..N-1`` internal nodes; ``parents[n]`` is -1 at roots. Besides
    roots and depths it holds what triplet sampling needs: leaves sorted so that the leaves under
    every node are one contiguous run ``order[lo[n]:hi[n]]``, and every leaf's ancestor at every depth.
    All tensors are int64 on the CPU.
    """

    parents: Tensor  # [N]
    n_leaves: int
    roots: Tensor  # [N] root node of every node (a root is its own)
    depths: Tensor  # [N] root = 0
    order: Tensor  # [L] leaf ids in depth-first order
    lo: Tensor  # [N] first position (in `order`) of the node's leaves
    hi: Tensor  # [N] one past the last position (lo == hi: no leaf below)
    ancestors: Tensor  # [L, max_depth + 1] ancestor of each leaf at each depth, -1 below the leaf
    lca_nodes: Tensor  # [P] internal nodes with a parent and >= 2 children: candidate LCAs of (i, j)

    @property
    def n_nodes(self) -> int:
        return int(self.parents.numel())

    @property
    def leaf_roots(self) -> Tensor:
        """Root node of every leaf ``[L]``."""
        return self.roots[: self.n_leaves]

    @classmethod
    def from_parents(cls, parents, n_leaves: int) -> Forest:
        """Build from ``parents [L+I]`` (leaves first, then internal nodes, -1 at roots), e.g. an
        ``ImageSupervision.parents``. Raises :class:`InputError` for a parent out of range, a leaf
        with children, or a cycle."""
        par = torch.as_tensor(np.asarray(parents) if not isinstance(parents, Tensor) else parents)
        if par.dim() != 1 or par.dtype.is_floating_point or par.dtype == torch.bool:
            raise InputError(
                f"parents: expected a 1-D integer array [L+I], got {tuple(par.shape)} {par.dtype}"
            )
        par = par.detach().to("cpu", torch.int64)
        N, L = int(par.numel()), int(n_leaves)
        if not 1 <= L <= N:
            raise InputError(f"n_leaves: expected 1..{N} (the length of parents), got {n_leaves}")
        bad = (par < -1) | (par >= N)
        if bool(bad.any()):
            n = int(bad.nonzero()[0, 0])
            raise InputError(f"parents: expected values in -1..{N - 1}, got parents[{n}] = {int(par[n])}")
        leafpar = (par >= 0) & (par < L)
        if bool(leafpar.any()):
            n = int(leafpar.nonzero()[0, 0])
            raise InputError(
                f"parents: leaves 0..{L - 1} cannot have children, got parents[{n}] = {int(par[n])}"
            )
        # depths and roots by walking all chains up at once (at most N steps)
        depths = torch.zeros(N, dtype=torch.int64)
        roots = torch.arange(N)
        cur = par.clone()
        for _ in range(N + 1):
            up = cur >= 0
            if not bool(up.any()):
                break
            depths += up.long()
            roots = torch.where(up, cur, roots)
            cur = torch.where(up, par[cur.clamp_min(0)], cur)
        else:
            n = int((cur >= 0).nonzero()[0, 0])
            raise InputError(f"parents: expected a forest, got a cycle through node {n}")
        # every leaf's ancestor at every depth
        dmax = int(depths[:L].max())
        anc = torch.full((L, dmax + 1), -1, dtype=torch.int64)
        leaf = torch.arange(L)
        node = leaf.clone()
        for k in range(dmax + 1):
            alive = node >= 0
            anc[leaf[alive], depths[node[alive]]] = node[alive]
            if k < dmax:
                node = torch.where(alive, par[node.clamp_min(0)], node)
        # depth-first leaf order: sorting root-to-leaf paths lexicographically makes every subtree's
        # leaves one contiguous run
        keys = anc.numpy()
        order = torch.from_numpy(np.lexsort(keys[:, ::-1].T).astype(np.int64))
        pos = torch.empty(L, dtype=torch.int64)
        pos[order] = torch.arange(L)
        valid = anc >= 0
        nodes_flat = anc[valid]
        pos_flat = pos.unsqueeze(1).expand_as(anc)[valid]
        lo = torch.full((N,), L, dtype=torch.int64).scatter_reduce(0, nodes_flat, pos_flat, "amin")
        hi = torch.zeros(N, dtype=torch.int64).scatter_reduce(0, nodes_flat, pos_flat + 1, "amax")
        lo = torch.minimum(lo, hi)  # nodes without leaves: empty run
        n_children = torch.zeros(N, dtype=torch.int64).index_add_(
            0, par[par >= 0], torch.ones(int((par >= 0).sum()), dtype=torch.int64)
        )
        is_cand = (torch.arange(N) >= L) & (par >= 0) & (n_children >= 2)
        return cls(
            parents=par,
            n_leaves=L,
            roots=roots,
            depths=depths,
            order=order,
            lo=lo,
            hi=hi,
            ancestors=anc,
            lca_nodes=is_cand.nonzero().flatten(),
        )


# ----------------------------------------------------------------------------------------------
# prototypes and the angle / compactness terms


@dataclass
class BatchPrototypes:
    """The observed leaves of a batch and their Einstein-midpoint prototypes."""

    leaves: Tensor  # [M] observed leaf ids (sorted), into 0..L-1
    inverse: Tensor  # [B] each ray's index into `leaves`
    prototypes: Tensor  # [M, D+1] on the hyperboloid
    counts: Tensor  # [M] rays per observed leaf


@dataclass
class _Rays:
    """A batch split once into time and space parts (every slice of ``s`` used in the graph costs a
    full-size zero-fill and copy in the backward pass, so the losses share one split)."""

    s: Tensor  # [B, D+1] the batch itself
    s0: Tensor  # [B]
    ss: Tensor  # [B, D]
    r: Tensor  # [B] |ss|


def _rays(s: Tensor) -> _Rays:
    s0, ss = torch.split(s, [1, s.shape[1] - 1], dim=1)
    return _Rays(s, s0.squeeze(1), ss, torch.linalg.vector_norm(ss, dim=-1))


def _check_batch(s: Tensor, leaf_labels: Tensor, n_leaves: int | None, name: str = "s") -> None:
    if s.dim() != 2 or s.shape[0] == 0 or s.shape[1] < 2:
        raise InputError(f"{name}: expected ray features [B, D+1] with B >= 1, got {tuple(s.shape)}")
    if not s.dtype.is_floating_point:
        raise InputError(f"{name}: expected a float tensor, got {s.dtype}")
    if leaf_labels.shape != (s.shape[0],) or leaf_labels.dtype.is_floating_point:
        raise InputError(
            f"leaf_labels: expected integer labels [B] with B={s.shape[0]}, got "
            f"{tuple(leaf_labels.shape)} {leaf_labels.dtype}"
        )
    lo, hi = int(leaf_labels.min()), int(leaf_labels.max())
    if lo < 0 or (n_leaves is not None and hi >= n_leaves):
        top = "" if n_leaves is None else f"..{n_leaves - 1}"
        raise InputError(f"leaf_labels: expected values in 0{top} (leaves of the forest), got {lo}..{hi}")


def _prototypes(rays: _Rays, leaf_labels: Tensor, c) -> BatchPrototypes:
    leaves, inverse, counts = torch.unique(leaf_labels.long(), return_inverse=True, return_counts=True)
    protos = lorentz.segment_midpoint_parts(rays.s0, rays.ss, inverse, int(leaves.numel()), c, xs_norm=rays.r)
    return BatchPrototypes(leaves, inverse, protos, counts)


def batch_prototypes(s: Tensor, leaf_labels: Tensor, c=1.0) -> BatchPrototypes:
    """Leaf prototypes ``p_l = E_mid({s_r : y_r = l})`` of the observed leaves (segmented, no loop)."""
    _check_batch(s, leaf_labels, None)
    return _prototypes(_rays(s), leaf_labels, c)


def _zero(s: Tensor) -> Tensor:
    """A 0 connected to the graph of ``s`` (so that ``backward()`` works when a term is 0)."""
    return s.reshape(-1)[:1].sum() * 0.0


def leaf_angle_loss(s: Tensor, protos: BatchPrototypes, c=1.0, tau: float = 0.22) -> Tensor:
    """``L_leaf``: mean over rays of ``-log softmax_v(-theta(p_v, s_r) / tau)[y_r]`` over the observed
    leaves (:func:`~h2g_points.geometry.lorentz.pairwise_exterior_angle`); 0 with one leaf."""
    if protos.leaves.numel() < 2:
        return _zero(s)
    theta = lorentz.pairwise_exterior_angle(protos.prototypes, s, c)  # [B, M]
    return F.cross_entropy(-theta / tau, protos.inverse)


def compactness_loss(s: Tensor, protos: BatchPrototypes, c=1.0, margin: float = 0.25) -> Tensor:
    """``L_comp``: mean over rays of ``ReLU(d(s_r, sg(p_{y_r})) - margin)^2`` (prototype detached)."""
    d = lorentz.distance(s, protos.prototypes.detach()[protos.inverse], c)
    return F.relu(d - margin).square().mean()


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


def _root_loss(
    rays: _Rays | None, protos: BatchPrototypes, forest: Forest, c, tau: float, centroid: str
) -> Tensor | None:
    roots = forest.leaf_roots.to(protos.leaves.device)[protos.leaves]  # [M] root node per leaf
    uroots, rinv = torch.unique(roots, return_inverse=True)
    R = int(uroots.numel())
    if R < 2:
        return None
    if centroid == "prototypes":
        q = lorentz.segment_einstein_midpoint(protos.prototypes, rinv, R, c)
    elif centroid == "rays":
        q = lorentz.segment_midpoint_parts(rays.s0, rays.ss, rinv[protos.inverse], R, c, xs_norm=rays.r)
    else:
        raise InputError(f"centroid: expected 'prototypes' or 'rays', got {centroid!r}")
    theta = lorentz.pairwise_exterior_angle(q, protos.prototypes, c)  # [M, R]
    return F.cross_entropy(-theta / tau, rinv)


def root_angle_loss(
    s: Tensor,
    protos: BatchPrototypes,
    forest: Forest,
    c=1.0,
    tau: float = 0.20,
    centroid: str = "prototypes",
) -> Tensor:
    """``L_root``: mean over observed leaves of ``-log softmax_rho(-theta(q_rho, p_l) / tau)[root(l)]``.

    The root centroid ``q_rho`` is the Einstein midpoint of the observed prototypes under rho
    (``centroid="prototypes"``, the paper's text: every leaf counts once, so large leaves do not
    dominate the root's direction; the default) or of all rays under rho (``"rays"``, the paper's
    formula). 0 when only one root is observed.
    """
    out = _root_loss(_rays(s) if centroid == "rays" else None, protos, forest, c, tau, centroid)
    return _zero(s) if out is None else out


# ----------------------------------------------------------------------------------------------
# LCA ordering


def _nth_observed(cum: Tensor, start: Tensor, r: Tensor) -> Tensor:
    """Position of the r-th (0-based) observed leaf at or after position ``start``; ``cum[p]`` counts
    the observed leaves at positions ``< p``."""
    return torch.searchsorted(cum, cum[start] + r + 1) - 1


def _pick_two_ranges(cum: Tensor, a0: Tensor, a1: Tensor, b0: Tensor, b1: Tensor, u: Tensor) -> Tensor:
    """A uniform observed position in ``[a0, a1) U [b0, b1)`` (at least one observed), from ``u ~ U[0,1)``."""
    n1 = cum[a1] - cum[a0]
    tot = n1 + cum[b1] - cum[b0]
    r = torch.minimum((u * tot).long(), tot - 1)
    first = r < n1
    start = torch.where(first, a0, b0)
    return _nth_observed(cum, start, torch.where(first, r, r - n1))


def sample_lca_triplets(
    forest: Forest, leaves: Tensor, n: int, generator: torch.Generator | None = None
) -> Tensor:
    """``n`` triplets ``(i, j, k)`` of observed leaves for the LCA ordering loss, as indices into
    ``leaves`` (the observed leaf ids) -> ``[n, 3]`` int64, or ``[0, 3]`` when none is valid.

    The paper's rule "i and j come from the same parent, k from a different sibling branch under the
    same grandparent", read with "parent" = the LCA of i and j (so it also applies to binary trees,
    where two leaves rarely share their direct parent): pick an internal node P (uniformly among those
    with a parent G, observed leaves under >= 2 of its children and an observed leaf under G outside
    P), then i uniformly among the observed leaves under P, j uniformly among those under another
    child of P (so LCA(i, j) = P), and k uniformly among the observed leaves under G but not under P
    (so LCA(i, k) = LCA(j, k) = G, above P). Vectorised over triplets (prefix counts over the forest's
    depth-first leaf order and ``searchsorted``); ``generator`` makes it deterministic.
    """
    dev = leaves.device
    leaves = leaves.detach().to("cpu", torch.int64)
    L = forest.n_leaves
    none = torch.zeros((0, 3), dtype=torch.int64, device=dev)
    if n <= 0 or leaves.numel() < 3 or forest.lca_nodes.numel() == 0:
        return none
    obs = torch.zeros(L, dtype=torch.bool)
    obs[leaves] = True
    cum = torch.zeros(L + 1, dtype=torch.int64)
    cum[1:] = torch.cumsum(obs[forest.order].long(), 0)
    cnt = cum[forest.hi] - cum[forest.lo]  # observed leaves under each node
    par = forest.parents
    child = (par >= 0) & (cnt > 0)
    busy = torch.zeros(forest.n_nodes, dtype=torch.int64).index_add_(
        0, par[child], torch.ones(int(child.sum()), dtype=torch.int64)
    )
    P = forest.lca_nodes
    G = par[P]
    ok = (busy[P] >= 2) & (cnt[G] > cnt[P])
    P = P[ok]
    if P.numel() == 0:
        return none
    P = P[torch.randint(int(P.numel()), (n,), generator=generator)]
    G = par[P]
    u = torch.rand((n, 3), generator=generator, dtype=torch.float64)
    lo, hi = forest.lo, forest.hi
    r = torch.minimum((u[:, 0] * cnt[P]).long(), cnt[P] - 1)
    leaf_i = forest.order[_nth_observed(cum, lo[P], r)]
    C = forest.ancestors[leaf_i, forest.depths[P] + 1]  # the child of P holding i
    leaf_j = forest.order[_pick_two_ranges(cum, lo[P], lo[C], hi[C], hi[P], u[:, 1])]
    leaf_k = forest.order[_pick_two_ranges(cum, lo[G], lo[P], hi[P], hi[G], u[:, 2])]
    local = torch.full((L,), -1, dtype=torch.int64)
    local[leaves] = torch.arange(leaves.numel())
    return torch.stack([local[leaf_i], local[leaf_j], local[leaf_k]], dim=1).to(dev)


def lca_order_loss(prototypes: Tensor, triplets: Tensor, c=1.0, tau: float = 0.5) -> Tensor:
    """``L_LCA``: mean over triplets of ``-log softmax(d_o(i,j), d_o(i,k), d_o(j,k)) / tau)[0]``;
    ``triplets [T, 3]`` index ``prototypes [M, D+1]``. 0 when ``T == 0``. The depths come from one
    all-pairs :func:`~h2g_points.geometry.lorentz.pairwise_lca_depth` of the M prototypes."""
    if triplets.numel() == 0:
        return _zero(prototypes)
    depth = lorentz.pairwise_lca_depth(prototypes, c)  # [M, M]
    i, j, k = triplets.unbind(1)
    d = torch.stack([depth[i, j], depth[i, k], depth[j, k]], dim=1)
    return -torch.log_softmax(d / tau, dim=1)[:, 0].mean()


def max_norm_loss(s: Tensor, c=1.0, max_norm: float = 4.0) -> Tensor:
    """``L_norm``: mean of ``ReLU(|log0(s_r)| - max_norm)^2`` (``|log0(s)|`` = distance from the origin)."""
    return F.relu(lorentz.distance0(s, c) - max_norm).square().mean()


# ----------------------------------------------------------------------------------------------
# the objective


def hierarchy_loss(
    s: Tensor,
    leaf_labels: Tensor,
    forest: Forest,
    cfg: LossConfig,
    c=1.0,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The paper's objective for one image's batch of rays -> ``(total, parts)``.

    ``total = hierarchy_weight * (leaf_weight L_leaf + root_weight L_root + compact_weight L_comp
    + lca_weight L_LCA) + norm_weight L_norm``.

    How "the hierarchy loss is weighted by 0.5" reads: the paper's overall objective is
    ``sum_t lambda_t L_t`` with, in its appendix, "hierarchy loss weighted by 0.5" next to
    "compactness weight 1.0, root coarse weight 2.0, LCA order weight 0.05" (and no separate leaf
    weight). We read 0.5 as a factor on the whole hierarchy objective, the four terms with their
    relative weights (leaf 1.0 implicit), i.e. ``lambda_leaf = 0.5, lambda_root = 1.0,
    lambda_comp = 0.5, lambda_LCA = 0.025``, as GARField weights its grouping loss as a whole; the
    max-norm regulariser "does not define hierarchy relations" and stays outside with its own weight.

    A term whose ``use_*`` flag is off is skipped (reported as 0), as is the norm term when
    ``norm_weight`` is 0. ``parts`` holds detached scalars: ``leaf, root, compact, lca, norm, total``
    and the counts ``n_leaves, n_roots, n_triplets``. ``s [B, D+1]`` on the hyperboloid of curvature
    ``c``; ``leaf_labels [B]`` in ``0..L-1``. The terms share one split of ``s`` and one float64
    matrix of ray-prototype dot products that also yields the prototypes (see :func:`_fused`); the
    standalone term functions compute the same values separately (the tests hold them equal).
    """
    _check_batch(s, leaf_labels, forest.n_leaves)
    zero = s.new_zeros(())
    if isinstance(c, Tensor) and c.requires_grad:  # a learnable curvature: autograd through the reference
        rays = _rays(s)
        fused = _fused(rays, leaf_labels, c)
        protos = fused.protos
        leaf = _fused_leaf(fused, c, cfg.tau_leaf, s.dtype) if cfg.use_leaf else None
        leaf = zero if leaf is None else leaf
        comp = _fused_compact(fused, c, cfg.compact_margin, s.dtype) if cfg.use_compact else zero
        norm = zero
        if cfg.norm_weight > 0:
            sc = lorentz._curv(c, fused.r).sqrt()
            norm = F.relu(torch.asinh(sc * fused.r) / sc - cfg.max_norm).square().mean().to(s.dtype)
    else:  # the same values with a hand-written backward (_RayTerms)
        leaves, inv, counts = torch.unique(leaf_labels.long(), return_inverse=True, return_counts=True)
        leaf, comp, norm, p = _RayTerms.apply(
            s[:, 1:],
            inv,
            int(leaves.numel()),
            float(c),
            cfg.tau_leaf,
            cfg.compact_margin,
            cfg.max_norm,
            cfg.use_leaf,
            cfg.use_compact,
            cfg.norm_weight > 0,
        )
        protos = BatchPrototypes(leaves, inv, p, counts)
        rays = _rays(s) if cfg.use_root and cfg.root_centroid == "rays" else None
    root = _root_loss(rays, protos, forest, c, cfg.tau_root, cfg.root_centroid) if cfg.use_root else None
    root = zero if root is None else root
    n_trip = 0
    lca = zero
    if cfg.use_lca:
        trip = sample_lca_triplets(forest, protos.leaves, cfg.lca_triplets, generator)
        n_trip = int(trip.shape[0])
        if n_trip:
            lca = lca_order_loss(protos.prototypes, trip, c, cfg.tau_lca)
    hier = cfg.leaf_weight * leaf + cfg.root_weight * root + cfg.compact_weight * comp + cfg.lca_weight * lca
    total = cfg.hierarchy_weight * hier + cfg.norm_weight * norm
    if s.requires_grad and not total.requires_grad:  # every term 0: keep backward() working
        total = total + _zero(s)
    n_roots = int(torch.unique(forest.leaf_roots[protos.leaves.cpu()]).numel())
    parts = _parts(
        s,
        leaf=leaf,
        root=root,
        compact=comp,
        lca=lca,
        norm=norm,
        total=total,
        n_leaves=protos.leaves.numel(),
        n_roots=n_roots,
        n_triplets=n_trip,
    )
    return total, parts


def _parts(ref: Tensor, **values) -> dict[str, Tensor]:
    out = {}
    for k, v in values.items():
        if isinstance(v, Tensor):
            out[k] = v.detach().to(ref.dtype).reshape(())
        else:
            out[k] = torch.tensor(float(v), dtype=ref.dtype, device=ref.device)
    return out


# ----------------------------------------------------------------------------------------------
# Euclidean baseline


def euclidean_loss(
    f: Tensor,
    leaf_labels: Tensor,
    forest: Forest,
    cfg: LossConfig,
    temperature: float = 0.1,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The "Euclidean variant": the same supervision on the unit sphere, no hyperbolic geometry.

    ``f [B, D]`` ray features, l2-normalised here (idempotent for unit vectors). Leaf prototypes are
    the normalised means of their rays; ``L_leaf`` classifies every ray against the observed leaf
    prototypes with cosine logits ``f.p_v / temperature``; ``L_root`` classifies every prototype
    against root prototypes (normalised mean of the root's leaf prototypes, or of its rays with
    ``cfg.root_centroid == "rays"``) with the same temperature; ``L_comp`` (if ``cfg.use_compact``) is
    ``ReLU(|f_r - sg(p_{y_r})| - cfg.euclidean_margin)^2`` with the chord distance on the sphere.
    ``total = hierarchy_weight * (leaf_weight L_leaf + root_weight L_root + compact_weight L_comp)``;
    there is no LCA term (no notion of depth on the sphere) and no norm term (unit norm by
    construction). Returns ``(total, parts)`` like :func:`hierarchy_loss`.
    """
    _check_batch(f, leaf_labels, forest.n_leaves, name="f")
    fn = F.normalize(f, dim=-1, eps=1e-12)
    leaves, inverse = torch.unique(leaf_labels.long(), return_inverse=True)
    M = int(leaves.numel())
    sums = fn.new_zeros(M, fn.shape[1]).index_add_(0, inverse, fn)
    protos = F.normalize(sums, dim=-1, eps=1e-12)
    zero = f.new_zeros(())
    if cfg.use_leaf and M >= 2:
        leaf = F.cross_entropy(fn @ protos.T / temperature, inverse)
    else:
        leaf = zero
    roots = forest.leaf_roots.to(leaves.device)[leaves]
    uroots, rinv = torch.unique(roots, return_inverse=True)
    R = int(uroots.numel())
    if cfg.use_root and R >= 2:
        if cfg.root_centroid == "rays":
            rsum = fn.new_zeros(R, fn.shape[1]).index_add_(0, rinv[inverse], fn)
        else:
            rsum = fn.new_zeros(R, fn.shape[1]).index_add_(0, rinv, protos)
        q = F.normalize(rsum, dim=-1, eps=1e-12)
        root = F.cross_entropy(protos @ q.T / temperature, rinv)
    else:
        root = zero
    if cfg.use_compact:
        chord = (fn - protos.detach()[inverse]).square().sum(-1).clamp_min(lorentz.NORM_SQ_FLOOR).sqrt()
        comp = F.relu(chord - cfg.euclidean_margin).square().mean()
    else:
        comp = zero
    total = cfg.hierarchy_weight * (
        cfg.leaf_weight * leaf + cfg.root_weight * root + cfg.compact_weight * comp
    )
    if f.requires_grad and not total.requires_grad:  # every term 0: keep backward() working
        total = total + _zero(f)
    parts = _parts(f, leaf=leaf, root=root, compact=comp, total=total, n_leaves=M, n_roots=R)
    return total, parts
