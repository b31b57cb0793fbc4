"""Pure-torch reference rasteriser: the specification of what the C++ core computes.

Readable and slow on purpose; every operation is differentiable by torch autograd. The C++ core
(``_core``, wrapped by ``_wrapper.py``) must give the same values and gradients (tests compare them).

Pipeline (3DGS / gsplat, OpenCV camera axes, pixel centres at +0.5):

1. ``project``: world means to camera space; splats with ``z <= near`` are culled; covariance
   ``R S S^T R^T`` from the normalised quaternion (w, x, y, z) and the scales; EWA projection with the
   perspective Jacobian (its x/z and y/z clamped to 1.3x the field of view, as 3DGS does), plus an
   ``EPS2D`` px^2 low-pass on the diagonal; conic = inverse 2D covariance; footprint = the tiles
   touched by the bounding box of the 3-sigma ellipse.
2. ``bin``: every tile's list of the splats whose footprint covers it, in (depth, index) order.
3. composite every pixel front to back: ``sigma = 0.5 (A dx^2 + C dy^2) + B dx dy`` with
   ``d = mean2d - pixel``; skip when ``sigma < 0``; ``alpha = min(ALPHA_MAX, opacity exp(-sigma))``;
   skip when ``alpha < ALPHA_MIN``; stop (without that splat) when ``T (1 - alpha) <= T_MIN``;
   otherwise weight ``w = alpha T`` and ``T <- T (1 - alpha)``.

Outputs of :func:`rasterize`: ``color [H,W,C] = sum w v``, ``t_final [H,W]`` (final transmittance),
``depth_sum [H,W] = sum w z``, and the top-k weights and ids when asked (not differentiable).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from h2g_points.geometry.rotation import quat_to_rotmat
from h2g_points.render._constants import ALPHA_MAX, ALPHA_MIN, EPS2D, EXTENT_SIGMA, T_MIN, TILE

FOV_CLAMP = 1.3  # the Jacobian's x/z, y/z are clamped to FOV_CLAMP x the half field of view


@dataclass
class Camera:
    """Camera constants as Python floats (computed in float64, cast by torch to the splats' dtype)."""

    rot: torch.Tensor  # [3, 3] cam_from_world rotation (in the splats' dtype)
    trans: torch.Tensor  # [3]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    near: float

    @property
    def lim_x(self) -> tuple[float, float]:
        """(-lower, upper) limits of x/z for the Jacobian."""
        tan = 0.5 * self.width / self.fx
        return self.cx / self.fx + (FOV_CLAMP - 1.0) * tan, (self.width - self.cx) / self.fx + (
            FOV_CLAMP - 1.0
        ) * tan

    @property
    def lim_y(self) -> tuple[float, float]:
        tan = 0.5 * self.height / self.fy
        return self.cy / self.fy + (FOV_CLAMP - 1.0) * tan, (self.height - self.cy) / self.fy + (
            FOV_CLAMP - 1.0
        ) * tan

    @property
    def tiles(self) -> tuple[int, int]:
        """(tiles_x, tiles_y)"""
        return (self.width + TILE - 1) // TILE, (self.height + TILE - 1) // TILE


def make_camera(cam_from_world, K, width: int, height: int, near: float, dtype: torch.dtype) -> Camera:
    """``cam_from_world`` [4,4] and ``K`` [3,3] as float64 arrays or tensors."""
    vm = torch.as_tensor(cam_from_world, dtype=torch.float64)
    k = torch.as_tensor(K, dtype=torch.float64)
    return Camera(
        rot=vm[:3, :3].to(dtype),
        trans=vm[:3, 3].to(dtype),
        fx=float(k[0, 0]),
        fy=float(k[1, 1]),
        cx=float(k[0, 2]),
        cy=float(k[1, 2]),
        width=int(width),
        height=int(height),
        near=float(near),
    )


@dataclass
class Projection:
    index: torch.Tensor  # [M] int64: the visible splats (ascending)
    mean2d: torch.Tensor  # [M, 2] pixels
    conic: torch.Tensor  # [M, 3] (A, B, C) of the inverse 2D covariance [[A, B], [B, C]]
    depth: torch.Tensor  # [M] camera z
    rect: torch.Tensor  # [M, 4] int64 tile rectangle x0, y0, x1, y1 (x1, y1 exclusive)


def project(means, quats, scales, cam: Camera) -> Projection:
    """EWA projection of the splats in front of the camera whose footprint touches a tile."""
    p_all = means @ cam.rot.T + cam.trans  # [N, 3] camera space
    index = torch.nonzero(p_all[:, 2] > cam.near).squeeze(1)
    p = p_all[index]
    x, y, z = p.unbind(-1)
    rot = quat_to_rotmat(quats[index])
    m = rot * scales[index][:, None, :]  # R S
    cov3 = cam.rot @ (m @ m.transpose(1, 2)) @ cam.rot.T  # [M, 3, 3] camera-space covariance

    lo_x, hi_x = cam.lim_x
    lo_y, hi_y = cam.lim_y
    tx = z * torch.clamp(x / z, -lo_x, hi_x)
    ty = z * torch.clamp(y / z, -lo_y, hi_y)
    zero = torch.zeros_like(z)
    jac = torch.stack(
        [cam.fx / z, zero, -cam.fx * tx / (z * z), zero, cam.fy / z, -cam.fy * ty / (z * z)], dim=-1
    ).reshape(-1, 2, 3)
    cov2 = jac @ cov3 @ jac.transpose(1, 2)
    a = cov2[:, 0, 0] + EPS2D
    b = cov2[:, 0, 1]
    c = cov2[:, 1, 1] + EPS2D
    det = a * c - b * b
    conic = torch.stack([c / det, -b / det, a / det], dim=-1)
    mean2d = torch.stack([cam.fx * x / z + cam.cx, cam.fy * y / z + cam.cy], dim=-1)

    with torch.no_grad():
        tiles_x, tiles_y = cam.tiles
        ext_x = EXTENT_SIGMA * torch.sqrt(a)
        ext_y = EXTENT_SIGMA * torch.sqrt(c)
        u, v = mean2d[:, 0], mean2d[:, 1]
        x0 = torch.floor((u - ext_x) / TILE).clamp(0, tiles_x)
        x1 = (torch.floor((u + ext_x) / TILE) + 1).clamp(0, tiles_x)
        y0 = torch.floor((v - ext_y) / TILE).clamp(0, tiles_y)
        y1 = (torch.floor((v + ext_y) / TILE) + 1).clamp(0, tiles_y)
        rect = torch.stack([x0, y0, x1, y1], dim=-1).long()
        keep = (det > 0) & (rect[:, 2] > rect[:, 0]) & (rect[:, 3] > rect[:, 1])
    return Projection(index[keep], mean2d[keep], conic[keep], z[keep], rect[keep])


def bin_tiles(proj: Projection, cam: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """Tile lists: ``order [I]`` (positions into the projection, tile by tile, each tile in
    (depth, index) order) and ``offsets [n_tiles + 1]`` (tile t is ``order[offsets[t]:offsets[t+1]]``)."""
    tiles_x, tiles_y = cam.tiles
    n_tiles = tiles_x * tiles_y
    depth = proj.depth.detach()
    rank = torch.sort(depth, stable=True).indices  # ties keep ascending splat index
    rect = proj.rect[rank]
    wx = rect[:, 2] - rect[:, 0]
    counts = wx * (rect[:, 3] - rect[:, 1])
    owner = torch.repeat_interleave(torch.arange(len(rank)), counts)  # position in depth order
    start = torch.cumsum(counts, 0) - counts
    k = torch.arange(int(counts.sum())) - start[owner]
    tile = (rect[owner, 1] + k // wx[owner]) * tiles_x + rect[owner, 0] + k % wx[owner]
    by_tile = torch.sort(tile, stable=True).indices  # stable: depth order within a tile
    order = rank[owner[by_tile]]
    offsets = torch.zeros(n_tiles + 1, dtype=torch.long)
    offsets[1:] = torch.cumsum(torch.bincount(tile, minlength=n_tiles), 0)
    return order, offsets


def rasterize(
    means, quats, scales, opacities, values, cam: Camera, top_k: int = 0, stats: dict | None = None
):
    """Reference forward (autograd gives the backward).

    Returns ``color [H,W,C], t_final [H,W], depth_sum [H,W], ids [H,W,K] int64, weights [H,W,K]``
    (``ids``/``weights`` have K = 0 columns when ``top_k == 0``). A ``stats`` dict, when given, receives
    counts that tests use to check that their scenes exercise the cut-offs: ``clamped`` (contributions
    with alpha clamped to ALPHA_MAX), ``terminated`` (pixels that stopped early), ``contributions``.
    """
    dtype = means.dtype
    n_ch = values.shape[1]
    proj = project(means, quats, scales, cam)
    order, offsets = bin_tiles(proj, cam)
    opac = opacities[proj.index]
    vals = values[proj.index]
    tiles_x, tiles_y = cam.tiles
    k_out = int(top_k)

    # pixel centres of one tile, relative to the tile's corner: [TILE*TILE]
    iy, ix = torch.meshgrid(torch.arange(TILE), torch.arange(TILE), indexing="ij")
    pix_x = (ix.reshape(-1) + 0.5).to(dtype)
    pix_y = (iy.reshape(-1) + 0.5).to(dtype)
    npix = TILE * TILE

    colors, t_finals, depth_sums, ids_out, weights_out = [], [], [], [], []
    for t in range(tiles_x * tiles_y):
        ty, tx = divmod(t, tiles_x)
        sel = order[offsets[t] : offsets[t + 1]]  # [M] in depth order
        if len(sel) == 0:
            colors.append(torch.zeros(npix, n_ch, dtype=dtype))
            t_finals.append(torch.ones(npix, dtype=dtype))
            depth_sums.append(torch.zeros(npix, dtype=dtype))
            ids_out.append(torch.full((npix, k_out), -1, dtype=torch.long))
            weights_out.append(torch.zeros(npix, k_out, dtype=dtype))
            continue
        dx = proj.mean2d[sel, 0][None, :] - (pix_x + tx * TILE)[:, None]  # [P, M]
        dy = proj.mean2d[sel, 1][None, :] - (pix_y + ty * TILE)[:, None]
        ca, cb, cc = proj.conic[sel].unbind(-1)
        sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
        alpha = torch.clamp(opac[sel] * torch.exp(-sigma), max=ALPHA_MAX)
        counted = (sigma >= 0) & (alpha >= ALPHA_MIN)
        alpha = torch.where(counted, alpha, torch.zeros_like(alpha))
        t_after = torch.cumprod(1 - alpha, dim=1)  # transmittance after each splat
        live = t_after > T_MIN  # non-increasing, so this is "not yet terminated"
        t_before = torch.cat([torch.ones_like(t_after[:, :1]), t_after[:, :-1]], dim=1)
        w = torch.where(live, alpha * t_before, torch.zeros_like(alpha))  # [P, M]
        if stats is not None:
            with torch.no_grad():
                used = live & counted
                raw = opac[sel] * torch.exp(-sigma)
                stats["clamped"] = stats.get("clamped", 0) + int((used & (raw > ALPHA_MAX)).sum())
                stats["terminated"] = stats.get("terminated", 0) + int((~live[:, -1]).sum())
                stats["contributions"] = stats.get("contributions", 0) + int(used.sum())
        colors.append(w @ vals[sel])
        depth_sums.append(w @ proj.depth[sel])
        t_finals.append(torch.where(live, 1 - alpha, torch.ones_like(alpha)).prod(dim=1))
        if k_out:
            with torch.no_grad():
                kk = min(k_out, len(sel))
                top_w, top_pos = torch.topk(w.detach(), kk, dim=1)
                top_id = torch.where(top_w > 0, proj.index[sel][top_pos], torch.full_like(top_pos, -1))
                top_w = torch.where(top_w > 0, top_w, torch.zeros_like(top_w))
                pad = k_out - kk
                ids_out.append(torch.nn.functional.pad(top_id, (0, pad), value=-1))
                weights_out.append(torch.nn.functional.pad(top_w, (0, pad), value=0.0))
        else:
            ids_out.append(torch.zeros(npix, 0, dtype=torch.long))
            weights_out.append(torch.zeros(npix, 0, dtype=dtype))

    def assemble(parts: list[torch.Tensor]) -> torch.Tensor:
        x = torch.stack(parts)  # [tiles, P, ...]
        rest = x.shape[2:]
        x = x.reshape(tiles_y, tiles_x, TILE, TILE, *rest).transpose(1, 2)
        x = x.reshape(tiles_y * TILE, tiles_x * TILE, *rest)
        return x[: cam.height, : cam.width]

    if tiles_x * tiles_y == 0:  # pragma: no cover - width, height >= 1 are validated upstream
        raise ValueError("empty image")
    return (
        assemble(colors),
        assemble(t_finals),
        assemble(depth_sums),
        assemble(ids_out),
        assemble(weights_out),
    )
