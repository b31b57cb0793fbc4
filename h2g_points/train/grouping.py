"""Stage 2: the hyperbolic grouping field (paper Sec. 3.2) on frozen splats.

Per iteration, ``rays_per_iter`` rays of one training image are drawn among its pixels that have a
leaf label and rendered alpha >= ``min_alpha``. Since the paper detaches the rendering weights,
every view's top-K contributors are rendered once (:func:`build_ray_pools`) and a ray's feature is
a gather and weighted sum of per-splat vectors (:class:`GroupingField`), then the head and the
projection. The per-splat table is updated with :class:`RowSparseAdam` (only the rows a batch
touches, at ``lr * splat_lr_scale``), the head with AdamW at ``lr``; the learning rate warms up
then decays log-linearly (:func:`lr_at`), gradients are clipped by their total norm. Checkpoints
hold everything a resumed run needs to continue exactly as an uninterrupted one: parameters,
optimiser moments, the random generator's state and the iteration.

Cost of a step (B rays, K contributors, d = splat_dim, D = feature_dim, M leaves in the view):
the ray features are an ``embedding_bag`` over the table (``B K d``); with a linear head the loss
sees an isometric ``(d+1)``-dimensional copy of the ``D``-dimensional features
(:meth:`GroupingField.loss_features`), so the ray-prototype matrix is ``B x M`` over ``d+1`` instead
of ``D`` coordinates; the ray-level loss terms have a hand-written backward
(``losses._RayTerms``); the row gradient is scattered by hand (:func:`_scatter_rows`). The compiled
kernels of ``h2g_points.train._kernels`` (leaf-angle softmax, row scatter, row Adam) replace the
torch code when the core is built.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from h2g_points.errors import InputError
from h2g_points.layout import WorkDir
from h2g_points.train.checkpoint import load_checkpoint, save_checkpoint
from h2g_points.train.field import GroupingField, normalise_weights
from h2g_points.train.optim import RowSparseAdam, lr_at
from h2g_points.utils.progress import progress
from h2g_points.utils.threads import ThreadGovernor


@dataclass
class RayPool:
    """The supervised rays of one view: top-K splat ids, normalised weights and leaf labels."""

    name: str
    ids: torch.Tensor  # [P, K] int32 (-1 padding)
    weights: torch.Tensor  # [P, K] float32, rows sum to 1
    labels: torch.Tensor  # [P] int64 leaf labels of the view's forest
    forest: object  # h2g_points.train.losses.Forest
    n_leaves: int


def build_ray_pools(scene, work: WorkDir, splats, cfg, generator: torch.Generator) -> list[RayPool]:
    from h2g_points.supervision import load_supervision
    from h2g_points.train.losses import Forest
    from h2g_points.train.views import render_topk

    g = cfg.grouping
    pools: list[RayPool] = []
    missing = []
    for view in progress(scene.train_views, desc="grouping: rendering ray pools", unit="view"):
        path = work.supervision_file(view.stem)
        if not path.exists():
            missing.append(view.name)
            continue
        sup = load_supervision(path)
        labels = torch.from_numpy(np.asarray(sup.leaf_labels, dtype=np.int64))
        if labels.shape != (view.height, view.width):
            raise InputError(
                f"{path}: leaf labels are {labels.shape[1]}x{labels.shape[0]}, the view is {view.width}x{view.height}; "
                "rerun 'h2g-points supervise' for this scene"
            )
        n_leaves = int(len(sup.roots))
        if n_leaves == 0:
            continue
        ids, weights, alpha = render_topk(splats, view, top_k=g.top_k)
        valid = (labels >= 0) & (alpha >= g.min_alpha) & (ids[..., 0] >= 0)
        flat = torch.nonzero(valid.reshape(-1)).squeeze(1)
        if flat.numel() == 0:
            continue
        if g.pool_per_view and flat.numel() > g.pool_per_view:
            pick = torch.randperm(flat.numel(), generator=generator)[: g.pool_per_view]
            flat = flat[torch.sort(pick).values]
        ids_f = ids.reshape(-1, g.top_k)[flat]
        w_f = normalise_weights(weights.reshape(-1, g.top_k)[flat], ids_f).float()
        ids_f = ids_f.to(torch.int32)  # half the memory of a pool (int64 from the rasteriser)
        forest = Forest.from_parents(torch.as_tensor(sup.parents, dtype=torch.int64), n_leaves)
        pools.append(RayPool(view.name, ids_f, w_f, labels.reshape(-1)[flat], forest, n_leaves))
    if not pools:
        hint = (
            f" ({len(missing)} views have no supervision file: run 'h2g-points supervise')" if missing else ""
        )
        raise InputError(
            f"{work.root}: no training view has supervised rays with alpha >= {g.min_alpha}{hint}"
        )
    return pools


def _scatter_rows(grad_h: torch.Tensor, local: torch.Tensor, w: torch.Tensor, n_rows: int) -> torch.Tensor:
    """Gradient of ``h_b = sum_k w_bk table[local_bk]`` for the table's ``n_rows`` rows, from
    ``grad_h [B, d]`` (``local == n_rows`` marks padding). Compiled kernel, or one ``[B, d]`` scatter
    per contributor slot ``k`` (no ``[B, K, d]`` temporary; embedding_bag's backward sorts the indices
    and is ~10x slower here)."""
    from h2g_points.train._kernels import scatter_rows

    return scatter_rows(grad_h, local, w, n_rows)


def _splats_signature(splats) -> list[float]:
    m = splats.means.detach().double()
    return [float(len(splats)), float(m.sum()), float((m * m).sum())]


class GroupingTrainer:
    def __init__(self, scene, work: WorkDir, splats, cfg):
        self.scene, self.work, self.splats, self.cfg = scene, work, splats, cfg
        g = cfg.grouping
        self.generator = torch.Generator().manual_seed(cfg.seed)
        init_gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.field = GroupingField(
            len(splats),
            feature_dim=g.feature_dim,
            splat_dim=g.splat_dim,
            head=g.head,
            curvature=g.curvature,
            variant=g.variant,
            init_std=g.init_std,
            generator=init_gen,
        )
        self.row_opt = RowSparseAdam(self.field.u, weight_decay=g.weight_decay)
        head_params = list(self.field.head.parameters()) if self.field.head is not None else []
        self.head_opt = (
            torch.optim.AdamW(head_params, lr=g.lr, weight_decay=g.weight_decay) if head_params else None
        )
        self.iteration = 0
        self.pools: list[RayPool] | None = None
        self.history: list[dict] = []
        self.fingerprint = None  # h2g_points.utils.fingerprint.Fingerprint of the run (train.resume)

    # -- state ---------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "kind": "grouping",
            "iteration": self.iteration,
            "field": self.field.state_dict(),
            "field_config": self.field.config_dict(),
            "row_opt": self.row_opt.state_dict(),
            "head_opt": self.head_opt.state_dict() if self.head_opt is not None else None,
            "generator": self.generator.get_state(),
            "splats": _splats_signature(self.splats),
            "history": self.history,
            "fingerprint": None if self.fingerprint is None else self.fingerprint.to_dict(),
        }

    def load_state_dict(self, state: dict, path) -> None:
        if state["field_config"] != self.field.config_dict():
            raise InputError(
                f"{path}: checkpoint was made with grouping settings {state['field_config']}, "
                f"now {self.field.config_dict()}; run without --resume"
            )
        if not np.allclose(state["splats"], _splats_signature(self.splats), rtol=1e-9, atol=1e-6):
            raise InputError(
                f"{path}: checkpoint belongs to other splats (the colour stage changed); run without --resume"
            )
        self.field.load_state_dict(state["field"])
        self.row_opt.load_state_dict(state["row_opt"])
        if self.head_opt is not None and state["head_opt"] is not None:
            self.head_opt.load_state_dict(state["head_opt"])
        self.generator.set_state(state["generator"])
        self.iteration = int(state["iteration"])
        self.history = list(state.get("history", []))

    def save(self) -> None:
        save_checkpoint(self.work.grouping_checkpoint, self.state_dict())

    # -- one step ------------------------------------------------------------------------------
    def loss(self, s, labels, pool: RayPool):
        from h2g_points.train.losses import euclidean_loss, hierarchy_loss

        if self.cfg.grouping.variant == "euclidean":
            return euclidean_loss(
                s, labels, pool.forest, self.cfg.loss, self.cfg.grouping.euclidean_temperature
            )
        return hierarchy_loss(
            s, labels, pool.forest, self.cfg.loss, self.field.curvature, generator=self.generator
        )

    def _touched_rows(self, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sorted unique splat ids of a batch ``ids [B, K]`` (-1 padding) and every entry's index into
        them (padding -> ``R``, past the last row). A mark array over the N splats instead of a sort."""
        n = self.field.num_splats
        if getattr(self, "_present", None) is None or self._present.numel() != n + 1:
            self._present = torch.zeros(n + 1, dtype=torch.bool)  # slot n: padding
            self._local = torch.zeros(n + 1, dtype=torch.int64)
        flat = ids.reshape(-1).long()
        flat = torch.where(flat >= 0, flat, n)
        present = self._present
        present.zero_()
        present.index_fill_(0, flat, True)
        rows = torch.nonzero(present[:n]).squeeze(1)
        self._local.index_copy_(0, rows, torch.arange(rows.numel()))
        self._local[n] = rows.numel()
        return rows, self._local.index_select(0, flat).reshape(ids.shape)

    def step(self) -> dict:
        g = self.cfg.grouping
        pools = self.pools
        v = int(torch.randint(len(pools), (1,), generator=self.generator))
        pool = pools[v]
        idx = torch.randint(
            pool.labels.numel(), (min(g.rays_per_iter, pool.labels.numel()),), generator=self.generator
        )
        ids, w, labels = (t.index_select(0, idx) for t in (pool.ids, pool.weights, pool.labels))
        if g.contributors == "sample":  # one contributor per ray, drawn by its weight
            pick = torch.multinomial(w, 1, generator=self.generator)
            ids, w = ids.gather(1, pick), torch.ones_like(pick, dtype=w.dtype)

        rows, local = self._touched_rows(ids)
        field = self.field
        with torch.no_grad():  # h = sum_k w_k u[id_k]; its gradient is scattered by hand below
            h = F.embedding_bag(ids.clamp_min(0), field.u, per_sample_weights=w, mode="sum")
        h.requires_grad_(True)
        s = field.loss_features(h)
        total, parts = self.loss(s, labels, pool)

        if self.head_opt is not None:
            self.head_opt.zero_grad(set_to_none=True)
        total.backward()
        grad_rows = _scatter_rows(h.grad, local, w, rows.numel())
        head_grads = (
            [p.grad for p in field.head.parameters() if p.grad is not None] if field.head is not None else []
        )
        norm_sq = grad_rows.pow(2).sum() + sum(gr.pow(2).sum() for gr in head_grads)
        norm = float(norm_sq.sqrt())
        if g.grad_clip > 0 and norm > g.grad_clip:
            scale = g.grad_clip / (norm + 1e-6)
            grad_rows = grad_rows * scale
            for gr in head_grads:
                gr.mul_(scale)
        lr = lr_at(self.iteration, g.lr, g.lr_final, g.warmup, g.iterations)
        self.row_opt.step(rows, grad_rows, lr * g.splat_lr_scale)
        if self.head_opt is not None:
            for group in self.head_opt.param_groups:
                group["lr"] = lr
            self.head_opt.step()
        self.iteration += 1
        out = {k: float(v) for k, v in parts.items()}
        out.update(loss=float(total.detach()), lr=lr, grad_norm=norm)
        return out

    # -- the loop ------------------------------------------------------------------------------
    def train(self, iterations: int | None = None, stop_at: int | None = None) -> GroupingField:
        """Train until ``iterations`` (default: the config's); ``stop_at`` interrupts early (tests)."""
        g = self.cfg.grouping
        total = iterations if iterations is not None else g.iterations
        if self.pools is None:
            self.pools = build_ray_pools(
                self.scene, self.work, self.splats, self.cfg, torch.Generator().manual_seed(self.cfg.seed + 2)
            )
        end = total if stop_at is None else min(stop_at, total)
        bar = progress(total=total, initial=self.iteration, desc="grouping", unit="it")
        t0 = time.perf_counter()
        start_iter = self.iteration
        log: dict = {}
        governor = ThreadGovernor(self.cfg)
        while self.iteration < end:
            governor.tick()
            log = self.step()
            if self.iteration % 10 == 0 or self.iteration == end:
                bar.set_postfix(
                    {k: f"{v:.3g}" for k, v in log.items() if k not in ("lr", "grad_norm")}, refresh=False
                )
            if self.iteration % 100 == 0 or self.iteration == end:
                self.history.append({"iteration": self.iteration, **log})
            bar.update(1)
            if g.checkpoint_every and self.iteration % g.checkpoint_every == 0 and self.iteration < end:
                self.save()
        bar.close()
        self.elapsed = time.perf_counter() - t0
        self.iterations_run = self.iteration - start_iter
        self.save()
        return self.field


def train_grouping(
    scene,
    work: WorkDir,
    splats,
    cfg,
    resume: bool = False,
    stop_at: int | None = None,
    *,
    state: dict | None = None,
    fingerprint=None,
) -> GroupingTrainer:
    """Run stage 2 and write ``WORK/grouping/features.npz``; returns the trainer (its history and timings).

    Continues from ``state`` (a loaded checkpoint), or with ``resume`` from
    ``WORK/grouping/checkpoint.pt`` when there is one; ``fingerprint`` (:mod:`h2g_points.train.resume`)
    goes into the checkpoints and the features file, with the id of the splats (``splats_id``).
    """
    trainer = GroupingTrainer(scene, work, splats, cfg)
    trainer.fingerprint = fingerprint
    if state is None and resume and work.grouping_checkpoint.exists():
        state = load_checkpoint(work.grouping_checkpoint, "grouping")
    if state is not None:
        trainer.load_state_dict(state, work.grouping_checkpoint)
    trainer.train(stop_at=stop_at)
    if trainer.iteration >= cfg.grouping.iterations:
        from h2g_points.train.lift import lift_to_splats

        lifted = lift_to_splats(trainer.field, splats, scene, work, cfg)
        extra = {"splats_id": np.array(splats.digest())}
        if fingerprint is not None:
            extra["fingerprint"] = np.array(fingerprint.to_json())
        trainer.field.save_features(work.features_file, lifted=lifted, field=cfg.grouping.field, **extra)
    return trainer
