"""Stage 1: fit the splats to the photos (the paper's RGB stage, on splats).

L1 + D-SSIM photometric loss (3DGS: ``(1 - lambda) L1 + lambda (1 - SSIM)``, lambda = 0.2) on one
training view per iteration at ``colour.image_scale``, Adam on unconstrained parameters (means,
quaternions, log scales, logit opacities, colour logits) with 3DGS's learning rates, and an adaptive
density control in the spirit of 3DGS: splats whose view-space positional gradient is large are
cloned (small ones) or split (large ones), splats that became transparent are pruned.

The rasteriser exposes no 2D means, so the view-space gradient is estimated from the 3D one:
``|dL/dmean2d| ~ |dL/dmean3d| * z / f`` (the lateral part of the projection Jacobian), in NDC units
as 3DGS thresholds it.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch
import torch.nn.functional as F

from h2g_points.layout import WorkDir
from h2g_points.splats import Splats
from h2g_points.train.checkpoint import load_checkpoint, save_checkpoint
from h2g_points.train.ssim import gaussian_window, ssim
from h2g_points.train.views import camera_tensors, scaled_size, view_image
from h2g_points.utils.progress import progress
from h2g_points.utils.threads import ThreadGovernor

_PARAMS = ("means", "quats", "log_scales", "logit_opacities", "color_logits")


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    mse = float(((a - b) ** 2).mean())
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def _logit(x: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    x = x.clamp(eps, 1 - eps)
    return torch.log(x) - torch.log1p(-x)


def scene_extent(scene) -> float:
    """3DGS's spatial scale: 1.1 x the radius of the camera centres around their mean."""
    centres = []
    for v in scene.views:
        m = np.asarray(v.cam_from_world, dtype=np.float64)
        centres.append(-m[:3, :3].T @ m[:3, 3])
    c = np.stack(centres)
    r = np.linalg.norm(c - c.mean(0), axis=1).max() if len(c) > 1 else 1.0
    return float(max(r, 1e-3) * 1.1)


class ColourTrainer:
    def __init__(self, scene, work: WorkDir, splats: Splats, cfg):
        self.scene, self.work, self.cfg = scene, work, cfg
        self.extent = scene_extent(scene)
        self.generator = torch.Generator().manual_seed(cfg.seed + 10)
        self.iteration = 0
        self.history: list[dict] = []
        self.fingerprint = None  # h2g_points.utils.fingerprint.Fingerprint of the run (train.resume)
        self._set_params(
            {
                "means": splats.means.detach().float().clone(),
                "quats": F.normalize(splats.quats.detach().float(), dim=-1).clone(),
                "log_scales": torch.log(splats.scales.detach().float().clamp_min(1e-8)),
                "logit_opacities": _logit(splats.opacities.detach().float()),
                "color_logits": _logit(splats.colors.detach().float()),
            },
            state=None,
        )
        self._reset_stats()
        self._window = gaussian_window()
        self._cache: dict = {}

    # -- parameters and optimiser ----------------------------------------------------------------
    def _lrs(self) -> dict:
        c = self.cfg.colour
        return {
            "means": c.lr_means * self.extent,
            "quats": c.lr_quats,
            "log_scales": c.lr_scales,
            "logit_opacities": c.lr_opacities,
            "color_logits": c.lr_colors,
        }

    def _set_params(self, tensors: dict, state: dict | None) -> None:
        self.params = {k: torch.nn.Parameter(tensors[k].contiguous()) for k in _PARAMS}
        lrs = self._lrs()
        self.opt = torch.optim.Adam(
            [{"params": [self.params[k]], "lr": lrs[k], "name": k} for k in _PARAMS], eps=1e-15
        )
        if state is not None:
            for k in _PARAMS:
                self.opt.state[self.params[k]] = state[k]

    def _reset_stats(self) -> None:
        n = self.params["means"].shape[0]
        self.grad_accum = torch.zeros(n)
        self.grad_count = torch.zeros(n)

    def splats(self) -> Splats:
        p = self.params
        return Splats(
            p["means"].detach().clone(),
            F.normalize(p["quats"].detach(), dim=-1),
            torch.exp(p["log_scales"].detach()),
            torch.sigmoid(p["logit_opacities"].detach()),
            torch.sigmoid(p["color_logits"].detach()),
        )

    def render(self, view, width: int, height: int, background=None):
        from h2g_points.render import rasterize

        p = self.params
        cam, K = camera_tensors(view, width, height)
        out = rasterize(
            p["means"],
            p["quats"],
            torch.exp(p["log_scales"]),
            torch.sigmoid(p["logit_opacities"]),
            torch.sigmoid(p["color_logits"]),
            cam,
            K,
            width,
            height,
            background=background,
        )
        return out

    # -- adaptive density control ---------------------------------------------------------------
    @torch.no_grad()
    def _accumulate_grad(self, view, width: int) -> None:
        g = self.params["means"].grad
        if g is None:
            return
        m = torch.as_tensor(np.asarray(view.cam_from_world), dtype=torch.float32)
        z = (self.params["means"].detach() @ m[:3, :3].T + m[:3, 3])[:, 2].clamp_min(1e-6)
        fx = float(view.K[0, 0]) * width / view.width
        g2d = g.norm(dim=1) * z / fx * (width / 2.0)
        seen = g2d > 0
        self.grad_accum[seen] += g2d[seen]
        self.grad_count[seen] += 1

    @torch.no_grad()
    def densify_and_prune(self) -> dict:
        c = self.cfg.colour
        p = self.params
        n = p["means"].shape[0]
        avg = self.grad_accum / self.grad_count.clamp_min(1)
        big_grad = avg >= c.densify_grad_threshold
        scale_max = torch.exp(p["log_scales"]).max(dim=1).values
        small = scale_max <= 0.01 * self.extent
        room = max(min(c.max_splats - n, int(c.densify_max_growth * n)), 0)
        clone = big_grad & small
        split = big_grad & ~small
        # keep within the budget: the largest gradients first
        cand = torch.nonzero(clone | split).squeeze(1)
        if cand.numel() > room:
            keep = cand[torch.argsort(avg[cand], descending=True)[:room]]
            mask = torch.zeros(n, dtype=torch.bool)
            mask[keep] = True
            clone &= mask  # a clone adds one splat, a split two minus its original: one each
            split &= mask
        new = {k: [p[k].detach()] for k in _PARAMS}
        # clone: a copy at the same place (the optimiser moves them apart)
        for k in _PARAMS:
            new[k].append(p[k].detach()[clone])
        # split: two samples from the Gaussian, scales / 1.6
        if split.any():
            from h2g_points.geometry.rotation import quat_to_rotmat

            idx = torch.nonzero(split).squeeze(1)
            scales = torch.exp(p["log_scales"].detach()[idx])
            R = quat_to_rotmat(p["quats"].detach()[idx])
            for _ in range(2):
                eps = torch.randn(idx.numel(), 3, generator=self.generator) * scales
                new["means"].append(p["means"].detach()[idx] + (R @ eps[..., None]).squeeze(-1))
                new["quats"].append(p["quats"].detach()[idx])
                new["log_scales"].append(p["log_scales"].detach()[idx] - math.log(1.6))
                new["logit_opacities"].append(p["logit_opacities"].detach()[idx])
                new["color_logits"].append(p["color_logits"].detach()[idx])
        counts = (int(clone.sum()), int(split.sum()))
        tensors = {k: torch.cat(v) for k, v in new.items()}
        n_new = tensors["means"].shape[0]
        # prune: transparent splats, and the split originals
        keep = torch.ones(n_new, dtype=torch.bool)
        keep[:n][split] = False
        keep &= torch.sigmoid(tensors["logit_opacities"]) >= c.prune_opacity
        scale_max_new = torch.exp(tensors["log_scales"]).max(dim=1).values
        keep &= scale_max_new <= 0.5 * self.extent
        # optimiser state follows the splats: appended rows start at zero moments
        state = {}
        for k in _PARAMS:
            old = self.opt.state.get(self.params[k], {})
            st = {}
            for name in ("exp_avg", "exp_avg_sq"):
                if name in old:
                    extra = torch.zeros((n_new - n, *old[name].shape[1:]), dtype=old[name].dtype)
                    st[name] = torch.cat([old[name], extra])[keep]
            if "step" in old:
                st["step"] = old["step"]
            state[k] = st
        self._set_params({k: v[keep] for k, v in tensors.items()}, state)
        self._reset_stats()
        return {
            "cloned": counts[0],
            "split": counts[1],
            "pruned": int((~keep).sum()),
            "splats": int(keep.sum()),
        }

    # -- state ----------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "kind": "colour",
            "iteration": self.iteration,
            "params": {k: v.detach() for k, v in self.params.items()},
            "opt_state": {k: self.opt.state.get(self.params[k], {}) for k in _PARAMS},
            "grad_accum": self.grad_accum,
            "grad_count": self.grad_count,
            "generator": self.generator.get_state(),
            "history": self.history,
            "extent": self.extent,
            "fingerprint": None if self.fingerprint is None else self.fingerprint.to_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self._set_params(state["params"], state["opt_state"])
        self.grad_accum = state["grad_accum"]
        self.grad_count = state["grad_count"]
        self.generator.set_state(state["generator"])
        self.iteration = int(state["iteration"])
        self.history = list(state["history"])

    def save(self) -> None:
        save_checkpoint(self.work.colour_checkpoint, self.state_dict())

    # -- loop -----------------------------------------------------------------------------------
    def step(self) -> dict:
        c = self.cfg.colour
        views = self.scene.train_views
        view = views[int(torch.randint(len(views), (1,), generator=self.generator))]
        w, h = scaled_size(view, c.image_scale)
        target = self._image(view, w, h)
        out = self.render(view, w, h)
        l1 = (out.values - target).abs().mean()
        loss = (1 - c.ssim_weight) * l1 + c.ssim_weight * (1 - ssim(out.values, target, self._window))
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if c.densify:
            self._accumulate_grad(view, w)
        self._decay_means_lr()
        self.opt.step()
        self.iteration += 1
        info = {
            "loss": float(loss.detach()),
            "l1": float(l1.detach()),
            "splats": int(self.params["means"].shape[0]),
        }
        if (
            c.densify
            and c.densify_from <= self.iteration <= c.densify_until
            and self.iteration % c.densify_every == 0
        ):
            info.update(self.densify_and_prune())
        return info

    def _decay_means_lr(self) -> None:
        c = self.cfg.colour
        t = min(self.iteration / max(c.iterations, 1), 1.0)
        lr0 = c.lr_means * self.extent
        lr = math.exp(math.log(lr0) * (1 - t) + math.log(lr0 * 0.01) * t)
        for group in self.opt.param_groups:
            if group["name"] == "means":
                group["lr"] = lr

    def _image(self, view, w: int, h: int) -> torch.Tensor:
        key = (view.name, w, h)
        img = self._cache.get(key)
        if img is None:
            img = view_image(view, w, h)
            self._cache[key] = img
        return img

    @torch.no_grad()
    def evaluate(self, views=None) -> dict:
        c = self.cfg.colour
        views = self.scene.test_views if views is None else views
        vals = []
        for view in views:
            w, h = scaled_size(view, c.image_scale)
            out = self.render(view, w, h)
            vals.append(psnr(out.values.clamp(0, 1), self._image(view, w, h)))
        return {"psnr": float(np.mean(vals)) if vals else float("nan"), "views": len(vals)}

    def train(self, stop_at: int | None = None) -> Splats:
        c = self.cfg.colour
        end = c.iterations if stop_at is None else min(stop_at, c.iterations)
        bar = progress(total=c.iterations, initial=self.iteration, desc="colour", unit="it")
        t0 = time.perf_counter()
        start = self.iteration
        governor = ThreadGovernor(self.cfg)
        while self.iteration < end:
            governor.tick()
            info = self.step()
            if self.iteration % 10 == 0:
                bar.set_postfix(loss=f"{info['loss']:.4f}", splats=info["splats"], refresh=False)
            if self.iteration % 100 == 0 or self.iteration == end:
                self.history.append({"iteration": self.iteration, **info})
            if c.eval_every and self.iteration % c.eval_every == 0:
                self.history[-1].update({"test_" + k: v for k, v in self.evaluate().items()})
            bar.update(1)
            if c.checkpoint_every and self.iteration % c.checkpoint_every == 0 and self.iteration < end:
                self.save()
        bar.close()
        self.elapsed = time.perf_counter() - t0
        self.iterations_run = self.iteration - start
        self.save()
        return self.splats()


def train_colour(
    scene,
    work: WorkDir,
    splats: Splats,
    cfg,
    resume: bool = False,
    stop_at: int | None = None,
    *,
    state: dict | None = None,
    fingerprint=None,
) -> ColourTrainer:
    """Run stage 1 and write ``WORK/colour/splats.npz`` (with the held-out PSNR in its trainer).

    Continues from ``state`` (a loaded checkpoint), or with ``resume`` from ``WORK/colour/checkpoint.pt``
    when there is one; ``fingerprint`` (:mod:`h2g_points.train.resume`) goes into the checkpoints and
    the splat file.
    """
    trainer = ColourTrainer(scene, work, splats, cfg)
    trainer.fingerprint = fingerprint
    if state is None and resume and work.colour_checkpoint.exists():
        state = load_checkpoint(work.colour_checkpoint, "colour")
    if state is not None:
        trainer.load_state_dict(state)
    if trainer.iteration == 0:
        trainer.initial_metrics = trainer.evaluate()
    trainer.train(stop_at=stop_at)
    if trainer.iteration >= cfg.colour.iterations:
        trainer.metrics = trainer.evaluate()
        extra = {} if fingerprint is None else {"fingerprint": np.array(fingerprint.to_json())}
        trainer.splats().save(work.splats_file, **extra)
    return trainer
