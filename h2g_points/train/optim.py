"""Optimisation helpers of both training stages.

* :func:`lr_at`: linear warm-up, then log-linear (exponential) decay from ``lr`` to ``lr_final`` —
  nerfstudio's ``ExponentialDecayScheduler`` with warm-up, which GARField (and so the paper) uses.
* :class:`RowSparseAdam`: Adam for a large table of per-splat vectors of which one batch touches a
  few thousand rows. Only the touched rows' moments are read and written ("lazy" Adam: a row's bias
  correction uses the number of times that row was updated), with decoupled weight decay on those
  rows (AdamW). A dense Adam over 10^5 x 256 parameters costs more per step than everything else
  in the grouping stage together; this makes the step proportional to the batch.
"""

from __future__ import annotations

import math

import torch


def lr_at(
    step: int, lr: float, lr_final: float, warmup: int, total: int, lr_pre_warmup: float = 1e-8
) -> float:
    """Learning rate of (0-based) ``step``: warm-up from ``lr_pre_warmup`` to ``lr`` over ``warmup``
    steps, then log-linear decay reaching ``lr_final`` at ``total``."""
    if warmup > 0 and step < warmup:
        return lr_pre_warmup + (lr - lr_pre_warmup) * math.sin(0.5 * math.pi * step / warmup)
    if total <= warmup:
        return lr
    t = min(max((step - warmup) / max(total - warmup, 1), 0.0), 1.0)
    return math.exp(math.log(lr) * (1 - t) + math.log(lr_final) * t)


class RowSparseAdam:
    """Adam (with decoupled weight decay) on the rows of one 2-D parameter that a step touches.

    ``step(rows, grad_rows, lr)``: ``rows`` [R] unique int64 row indices, ``grad_rows`` [R, D].
    """

    def __init__(
        self, param: torch.Tensor, betas=(0.9, 0.999), eps: float = 1e-15, weight_decay: float = 0.0
    ):
        if param.ndim != 2:
            raise ValueError(f"RowSparseAdam needs a 2-D parameter, got shape {list(param.shape)}")
        self.param = param
        self.beta1, self.beta2 = betas
        self.eps = eps
        self.weight_decay = weight_decay
        self.exp_avg = torch.zeros_like(param)
        self.exp_avg_sq = torch.zeros_like(param)
        self.row_steps = torch.zeros(param.shape[0], dtype=torch.int64)

    @torch.no_grad()
    def step(self, rows: torch.Tensor, grad_rows: torch.Tensor, lr: float) -> None:
        from h2g_points.train._kernels import row_adam

        b1, b2 = self.beta1, self.beta2
        if row_adam(
            self.param,
            self.exp_avg,
            self.exp_avg_sq,
            self.row_steps,
            rows,
            grad_rows,
            lr,
            b1,
            b2,
            self.eps,
            self.weight_decay,
        ):
            return
        steps = self.row_steps.index_select(0, rows).add_(1)
        self.row_steps.index_copy_(0, rows, steps)
        m = self.exp_avg.index_select(0, rows).mul_(b1).add_(grad_rows, alpha=1 - b1)
        v = self.exp_avg_sq.index_select(0, rows).mul_(b2).addcmul_(grad_rows, grad_rows, value=1 - b2)
        self.exp_avg.index_copy_(0, rows, m)
        self.exp_avg_sq.index_copy_(0, rows, v)
        steps_f = steps.to(grad_rows.dtype)
        bc1 = 1 - b1**steps_f
        bc2 = 1 - b2**steps_f
        # m / bc1 / (sqrt(v / bc2) + eps), in place on the copies (as torch's Adam: sqrt(v) / sqrt(bc2))
        denom = v.sqrt_().div_(bc2.sqrt_().unsqueeze(1)).add_(self.eps)
        update = m.div_(bc1.unsqueeze(1)).div_(denom)
        p = self.param.data
        if self.weight_decay:
            update.add_(p.index_select(0, rows), alpha=self.weight_decay)
        p.index_add_(0, rows, update, alpha=-lr)

    def state_dict(self) -> dict:
        return {
            "exp_avg": self.exp_avg,
            "exp_avg_sq": self.exp_avg_sq,
            "row_steps": self.row_steps,
            "betas": (self.beta1, self.beta2),
            "eps": self.eps,
            "weight_decay": self.weight_decay,
        }

    def load_state_dict(self, state: dict) -> None:
        for name in ("exp_avg", "exp_avg_sq", "row_steps"):
            t = state[name]
            if tuple(t.shape) != tuple(getattr(self, name).shape):
                raise ValueError(
                    f"optimizer state '{name}' has shape {list(t.shape)}, expected {list(getattr(self, name).shape)}"
                )
            getattr(self, name).copy_(t)
        self.beta1, self.beta2 = state["betas"]
        self.eps = state["eps"]
        self.weight_decay = state["weight_decay"]
