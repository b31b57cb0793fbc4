import math

import torch

from h2g_points.train.optim import RowSparseAdam, lr_at


def test_lr_schedule_warms_up_then_decays_to_final():
    lrs = [lr_at(s, 1e-3, 1e-4, 100, 1000) for s in range(1001)]
    assert lrs[0] < 1e-6
    assert all(a <= b + 1e-15 for a, b in zip(lrs[:100], lrs[1:101]))  # warm-up rises
    assert math.isclose(lrs[100], 1e-3, rel_tol=1e-9)
    assert all(a >= b - 1e-15 for a, b in zip(lrs[100:], lrs[101:]))  # then falls
    assert math.isclose(lrs[1000], 1e-4, rel_tol=1e-9)
    # log-linear: halfway through the decay is the geometric mean
    assert math.isclose(lr_at(550, 1e-3, 1e-4, 100, 1000), math.sqrt(1e-7), rel_tol=1e-9)


def test_row_sparse_adam_equals_adamw_when_every_row_is_touched():
    torch.manual_seed(0)
    p1 = torch.randn(20, 5, dtype=torch.float64)
    p2 = p1.clone().requires_grad_(True)
    opt_ref = torch.optim.AdamW([p2], lr=1e-2, eps=1e-15, weight_decay=1e-3)
    opt = RowSparseAdam(p1, eps=1e-15, weight_decay=1e-3)
    rows = torch.arange(20)
    for _ in range(30):
        g = torch.randn(20, 5, dtype=torch.float64)
        p2.grad = g.clone()
        opt_ref.step()
        opt.step(rows, g, 1e-2)
    assert torch.allclose(p1, p2.detach(), rtol=1e-10, atol=1e-12)


def test_row_sparse_adam_leaves_untouched_rows_alone():
    p = torch.randn(10, 3)
    before = p.clone()
    opt = RowSparseAdam(p, weight_decay=0.1)
    opt.step(torch.tensor([2, 7]), torch.ones(2, 3), 0.1)
    changed = (p != before).any(dim=1)
    assert changed.tolist() == [i in (2, 7) for i in range(10)]
    assert opt.row_steps.tolist() == [1 if i in (2, 7) else 0 for i in range(10)]
