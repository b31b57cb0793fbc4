"""The grouping field on the splat cloud.

Every splat ``i`` carries a Euclidean vector ``u_i`` (``[N, d]``). A ray's feature is the sum of
its top-K splats' vectors weighted by their normalised, detached compositing weights (the paper's
high-weight sample set), passed through an optional small head ``G`` to ``D`` dimensions and
projected onto the Lorentz hyperboloid (``variant='hyperbolic'``), or l2-normalised onto the unit
sphere (``variant='euclidean'``, the baseline the paper argues against):

    h_r = sum_k w~_rk u_{id_rk};   s_r = project(G(h_r), c)   # [B, D+1]

The per-splat feature (what the export clusters) is the same map applied to one splat:
``s_i = project(G(u_i), c)``, given in the tangent space at the origin, ``z_i = log0(s_i)``.

Training does not need the ``D``-dimensional features themselves: every loss term is a function of
inner products and norms of the space parts (hyperbolic geometry is invariant under rotations of
the space coordinates), so any isometric copy of ``G(h)`` gives the same loss. With a linear head
``G(h) = W h + b`` (``W [D, d]``) and ``d + 1 < D``, let ``Q [D, d+1]`` be an orthonormal basis of the
range of ``[W | b]`` (reduced QR, computed without gradient). ``G(h) = Q Q^T G(h)``, so
:meth:`GroupingField.loss_features` returns ``g = Q^T W h + Q^T b`` (``[B, d+1]``), an isometric copy
of the batch. Its gradients are exact too: a function of the batch's inner products has its gradient
with respect to each ``G(h_b)`` in the span of the batch, i.e. in the range of ``Q``, so
``dL/dW = Q dL/d(Q^T W)``. The loss then costs ``(d+1)/D`` of the full one. Rendering and export use
``G(h)`` itself.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from h2g_points.errors import InputError
from h2g_points.geometry.lorentz import log0, project


def normalise_weights(weights: torch.Tensor, ids: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Top-K weights ``[..., K]`` scaled to sum to one per ray (padding ids -1 get weight 0)."""
    w = torch.where(ids >= 0, weights, torch.zeros_like(weights))
    return w / w.sum(dim=-1, keepdim=True).clamp_min(eps)


class GroupingField(nn.Module):
    def __init__(
        self,
        num_splats: int,
        feature_dim: int = 256,
        splat_dim: int = 0,
        head: str = "none",
        curvature: float = 1.0,
        variant: str = "hyperbolic",
        init_std: float = 0.1,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        splat_dim = splat_dim or feature_dim
        if head == "none" and splat_dim != feature_dim:
            raise InputError(
                f"config key 'grouping.splat_dim': without a head it must equal feature_dim ({feature_dim}), got {splat_dim}"
            )
        self.feature_dim = feature_dim
        self.splat_dim = splat_dim
        self.head_kind = head
        self.curvature = float(curvature)
        self.variant = variant
        self.u = nn.Parameter(torch.randn(num_splats, splat_dim, generator=generator) * init_std)
        if head == "none":
            self.head = None
        elif head == "linear":
            self.head = nn.Linear(splat_dim, feature_dim)
        elif head == "mlp":
            self.head = nn.Sequential(
                nn.Linear(splat_dim, feature_dim), nn.ReLU(), nn.Linear(feature_dim, feature_dim)
            )
        else:
            raise InputError(f"config key 'grouping.head': expected 'none', 'linear' or 'mlp', got {head!r}")
        if self.head is not None and generator is not None:
            with torch.no_grad():
                for p in self.head.parameters():
                    if p.ndim == 2:
                        bound = 1.0 / np.sqrt(p.shape[1])
                        p.copy_(torch.rand(p.shape, generator=generator) * 2 * bound - bound)
                    else:
                        p.zero_()

    @property
    def num_splats(self) -> int:
        return int(self.u.shape[0])

    # -- ray features --------------------------------------------------------------------------
    def aggregate(self, table: torch.Tensor, ids: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """``h = sum_k w~_k table[ids_k]`` for ids ``[B, K]`` into ``table [R, d]`` (pad -1 allowed)."""
        w = normalise_weights(weights, ids).to(table.dtype)
        return F.embedding_bag(ids.clamp_min(0), table, per_sample_weights=w.reshape(ids.shape), mode="sum")

    def _to_manifold(self, x: torch.Tensor) -> torch.Tensor:
        """Head outputs (or an isometric copy of them) onto the hyperboloid or the unit sphere."""
        if self.variant == "euclidean":
            return F.normalize(x, dim=-1)
        return project(x, self.curvature)

    @torch.no_grad()
    def _head_range_basis(self, dtype: torch.dtype | None = None) -> torch.Tensor | None:
        """An orthonormal basis ``Q [D, d+1]`` of the range of the linear head ``[W | b]`` (reduced QR,
        no gradient; in ``dtype``, default the head's), or None without such a head or when
        ``d + 1 >= D`` (no smaller isometric copy)."""
        if self.head_kind != "linear" or self.splat_dim + 1 >= self.feature_dim:
            return None
        Wb = torch.cat([self.head.weight, self.head.bias.unsqueeze(1)], dim=1)
        return torch.linalg.qr(Wb if dtype is None else Wb.to(dtype), mode="reduced").Q

    def embed(self, h: torch.Tensor) -> torch.Tensor:
        """Head and projection: ``[..., d] -> [..., D+1]`` (Lorentz) or ``[..., D]`` (unit sphere)."""
        if self.head is not None:
            h = self.head(h)
        return self._to_manifold(h)

    def loss_features(self, h: torch.Tensor) -> torch.Tensor:
        """What the losses see for ray features ``h [B, d]``: :meth:`embed` of an isometric copy of
        ``G(h)`` (``[B, d+2]`` or ``[B, d+1]`` with a linear head and ``d + 1 < D``, see the module
        docstring; otherwise exactly :meth:`embed`). Inner products, norms and therefore every loss
        value equal those of ``embed(h)`` up to rounding."""
        q = self._head_range_basis()
        if q is None:
            return self.embed(h)
        lin = self.head
        g = torch.addmm(q.transpose(0, 1) @ lin.bias, h, (q.transpose(0, 1) @ lin.weight).transpose(0, 1))
        return self._to_manifold(g)

    def forward(self, ids: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        return self.embed(self.aggregate(self.u, ids, weights))

    def to_tangent(self, s: torch.Tensor) -> torch.Tensor:
        """Features in the space the export and evaluation cluster: ``log0`` (or the unit vector)."""
        if self.variant == "euclidean":
            return s
        return log0(s, self.curvature)

    @torch.no_grad()
    def splat_tangent(self, chunk: int = 65536) -> torch.Tensor:
        """``[N, D]`` per-splat features in the tangent space at the origin."""
        out = []
        for i in range(0, self.num_splats, chunk):
            out.append(self.to_tangent(self.embed(self.u[i : i + chunk])))
        return torch.cat(out) if out else torch.zeros(0, self.feature_dim)

    @torch.no_grad()
    def compact_head(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(A [d, d+1], c [d+1])`` with ``G(h) = Q (h A + c)`` for an orthonormal basis ``Q [D, d+1]``
        of the range of the linear head ``[W | b]`` (reduced QR in float64), or None when there is no
        such head or ``d + 1 >= D``. ``h A + c`` is an isometric copy of ``G(h)`` (the same norm, the
        same distances), so its tangent features (``log0`` of its projection, or its unit vector) are
        an isometric copy of the rendered ones in d + 1 coordinates."""
        q = self._head_range_basis(torch.float64)
        if q is None:
            return None
        W, b = self.head.weight.double(), self.head.bias.double()
        return (q.T @ W).T.contiguous().float(), (q.T @ b).float()

    @torch.no_grad()
    def ray_tangent(
        self, ids: torch.Tensor, weights: torch.Tensor, chunk: int = 65536, compact: bool = False
    ) -> torch.Tensor:
        """Tangent features of rays ``[..., K] -> [..., D]`` (rays with no contributor get zeros).

        compact: in the d + 1 coordinates of :meth:`compact_head` where the head allows it (every
        distance between rays the same as in the D dimensions, to float32 rounding), else ``[..., D]``."""
        shape = ids.shape[:-1]
        ids2 = ids.reshape(-1, ids.shape[-1])
        w2 = weights.reshape(-1, ids.shape[-1])
        head = self.compact_head() if compact else None
        dim = self.feature_dim if head is None else int(head[1].numel())
        out = torch.zeros(ids2.shape[0], dim)
        for i in range(0, ids2.shape[0], chunk):
            if head is None:
                z = self.to_tangent(self(ids2[i : i + chunk], w2[i : i + chunk]))
            else:
                g = torch.addmm(
                    head[1], self.aggregate(self.u, ids2[i : i + chunk], w2[i : i + chunk]), head[0]
                )
                z = self.to_tangent(self._to_manifold(g))
            out[i : i + chunk] = z
        empty = (ids2 < 0).all(dim=1)
        out[empty] = 0
        return out.reshape(*shape, dim)

    @torch.no_grad()
    def render_tangent(
        self,
        view,
        splats,
        top_k: int = 8,
        width: int | None = None,
        height: int | None = None,
        compact: bool = False,
    ):
        """Render a view's tangent feature map ``[H, W, D]`` and alpha ``[H, W]`` through the splats.

        ``width``/``height`` default to the view's size (intrinsics scaled accordingly). compact: the
        map in the d + 1 isometric coordinates of :meth:`compact_head` where the head allows it.
        """
        from h2g_points.train.views import render_topk

        ids, weights, alpha = render_topk(splats, view, top_k=top_k, width=width, height=height)
        return self.ray_tangent(ids, weights, compact=compact), alpha

    # -- files ---------------------------------------------------------------------------------
    def config_dict(self) -> dict:
        return {
            "num_splats": self.num_splats,
            "feature_dim": self.feature_dim,
            "splat_dim": self.splat_dim,
            "head": self.head_kind,
            "curvature": self.curvature,
            "variant": self.variant,
        }

    def save_features(
        self, path: str | os.PathLike, lifted=None, field: str = "lifted", **extra: np.ndarray
    ) -> Path:
        """``features.npz``: ``tangent`` [N,D], ``u`` [N,d], ``curvature``, ``variant``, head weights;
        with ``lifted`` (:class:`~h2g_points.train.lift.LiftedFeatures`) also ``lifted`` [N,D],
        ``lifted_u`` [N,d], ``supervised_weight`` [N], the ``pair_*`` arrays and ``field`` (which
        vectors :meth:`load` renders with: 'lifted' or 'table', ``grouping.field``); ``extra`` arrays
        as given (``splats_id``, ``fingerprint``)."""
        from h2g_points.utils.io import atomic_savez

        arrays = {
            "tangent": self.splat_tangent().numpy().astype(np.float32),
            "u": self.u.detach().numpy().astype(np.float32),
            "curvature": np.float64(self.curvature),
            "variant": np.str_(self.variant),
            "head": np.str_(self.head_kind),
            "feature_dim": np.int64(self.feature_dim),
        }
        if self.head is not None:
            for k, v in self.head.state_dict().items():
                arrays[f"head.{k}"] = v.detach().numpy()
        if lifted is not None:
            arrays["lifted"] = lifted.tangent
            arrays["lifted_u"] = lifted.vectors
            arrays["field"] = np.str_(field)
            arrays["supervised_weight"] = lifted.weight
            arrays["pair_views"] = np.array(lifted.views, dtype=np.str_)
            arrays["pair_view"] = lifted.pair_view
            arrays["pair_splat"] = lifted.pair_splat
            arrays["pair_leaf"] = lifted.pair_leaf
            arrays["pair_weight"] = lifted.pair_weight
        arrays.update(extra)
        # float features barely compress (20%), and zlib took 3 s of the tumbler's grouping stage
        return atomic_savez(path, compressed=False, **arrays)

    @staticmethod
    def load_features(path: str | os.PathLike, table: bool = False) -> GroupingField:
        """The field of a features file: its per-splat vectors are the lifted ones (``lifted_u``) when
        the file says ``field = 'lifted'`` (``grouping.field``, the default), else the trained table
        ``u``; ``table=True`` always takes the table."""
        path = Path(path)
        if not path.exists():
            raise InputError(f"{path}: no grouping features; run 'h2g-points train' first")
        try:
            data = dict(np.load(path, allow_pickle=False))
        except Exception as exc:
            raise InputError(f"{path}: cannot read grouping features ({type(exc).__name__}: {exc})") from None
        for key in ("u", "curvature", "variant", "head", "feature_dim"):
            if key not in data:
                raise InputError(f"{path}: not a grouping feature file, missing '{key}'")
        u = torch.from_numpy(data["u"])
        if not table and str(data.get("field", "table")) == "lifted" and "lifted_u" in data:
            lifted_u = torch.from_numpy(data["lifted_u"])
            if lifted_u.shape != u.shape:
                raise InputError(
                    f"{path}: 'lifted_u' has shape {list(lifted_u.shape)}, 'u' {list(u.shape)}; train again"
                )
            u = lifted_u
        field = GroupingField(
            u.shape[0],
            feature_dim=int(data["feature_dim"]),
            splat_dim=u.shape[1],
            head=str(data["head"]),
            curvature=float(data["curvature"]),
            variant=str(data["variant"]),
        )
        with torch.no_grad():
            field.u.copy_(u)
            if field.head is not None:
                state = {k[5:]: torch.from_numpy(v) for k, v in data.items() if k.startswith("head.")}
                field.head.load_state_dict(state)
        return field

    @staticmethod
    def load(work: str | os.PathLike, table: bool = False) -> GroupingField:
        """The work folder's field (:meth:`load_features`)."""
        from h2g_points.layout import WorkDir

        return GroupingField.load_features(WorkDir(work).features_file, table=table)
