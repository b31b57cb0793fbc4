"""The fast paths of stage 2 against their references: the hand-written backward of the ray-level
loss terms (``_RayTerms``) against autograd through the reference ``_fused`` path, the folded linear
head against the explicit ``D``-dimensional features, the hand-scattered row gradient against
``embedding_bag``'s, and the mark-array row set against ``torch.unique``."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from h2g_points.geometry import lorentz as L
from h2g_points.train import losses as Lm
from h2g_points.train.config import LossConfig
from h2g_points.train.field import GroupingField
from h2g_points.train.grouping import GroupingTrainer, _scatter_rows

pytestmark = pytest.mark.usefixtures("one_thread")


def toy_forest() -> Lm.Forest:
    """8 leaves: A = ((0,1),(2,3)), B = ((4,5),6), C = 7 (a singleton root)."""
    par = [8, 8, 9, 9, 10, 10, 11, -1, 12, 12, 11, -1, -1]
    return Lm.Forest.from_parents(torch.tensor(par), 8)


def _reference_terms(ss, inv, M, c, cfg):
    """leaf, compact, norm and prototypes through the reference path (autograd)."""
    s = L.project(ss, c)
    fused = Lm._fused(Lm._rays(s), inv, c)
    leaf = Lm._fused_leaf(fused, c, cfg.tau_leaf, ss.dtype)
    leaf = ss.new_zeros(()) if leaf is None else leaf
    comp = Lm._fused_compact(fused, c, cfg.compact_margin, ss.dtype)
    sc = c**0.5
    norm = F.relu(torch.asinh(sc * fused.r) / sc - cfg.max_norm).square().mean().to(ss.dtype)
    return leaf, comp, norm, fused.protos.prototypes


def _batch(B, D, M, seed, dtype, scale=0.8):
    g = torch.Generator().manual_seed(seed)
    ss = (torch.randn(B, D, generator=g, dtype=torch.float64) * scale).to(dtype)
    inv = torch.randint(M, (B,), generator=g)
    inv[:M] = torch.arange(M)
    return ss, inv


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("M", [7, 19])  # the float kernel's vectors: one padded, and more than one
def test_ray_terms_equal_the_reference(dtype, seed, M):
    c = [1.0, 0.7, 1.6][seed]
    cfg = LossConfig(compact_margin=0.05, max_norm=1.0)
    B, D = 300, 9
    ss, inv = _batch(B, D, M, seed, dtype)
    ss[5] = ss[6]  # identical rays
    inv[6] = inv[5]
    w = torch.randn(M, D + 1, generator=torch.Generator().manual_seed(9), dtype=dtype)
    weights = torch.tensor([0.7, 1.3, 0.4])
    x = ss.clone().requires_grad_(True)
    ref = _reference_terms(x, inv, M, c, cfg)
    (sum(wt * t for wt, t in zip(weights, ref[:3])) + (ref[3] * w).sum()).backward()
    y = ss.clone().requires_grad_(True)
    out = Lm._RayTerms.apply(y, inv, M, c, cfg.tau_leaf, cfg.compact_margin, cfg.max_norm, True, True, True)
    (sum(wt * t for wt, t in zip(weights, out[:3])) + (out[3] * w).sum()).backward()
    tol = dict(rtol=1e-5, atol=1e-6) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-13)
    for name, a, b in zip(("leaf", "compact", "norm", "prototypes"), ref, out):
        assert float(a.detach().abs().max()) > 0, name
        torch.testing.assert_close(b.detach(), a.detach(), **tol, msg=name)
    torch.testing.assert_close(y.grad, x.grad, **tol)


def test_ray_terms_gradcheck_float64():
    """Finite differences of the hand-written backward (compactness off: its stop-gradient is not a
    derivative of the value), with a learnable-curvature-free float c."""
    ss, inv = _batch(40, 5, 4, 3, torch.float64)
    w = torch.randn(4, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1))

    def fn(x):
        leaf, _, norm, p = Lm._RayTerms.apply(x, inv, 4, 0.8, 0.22, 0.0, 0.5, True, False, True)
        return leaf + 0.3 * norm + (p * w).sum()

    assert torch.autograd.gradcheck(fn, (ss.requires_grad_(True),), eps=1e-6, atol=1e-6)


def test_hierarchy_loss_gradcheck_with_a_float_curvature():
    """The whole objective through the fast path (root and LCA terms on top of _RayTerms)."""
    forest = toy_forest()
    g = torch.Generator().manual_seed(4)
    labels = torch.arange(8).repeat_interleave(3)
    centres = torch.randn(8, 6, generator=g, dtype=torch.float64)
    u = centres[labels] + 0.3 * torch.randn(len(labels), 6, generator=g, dtype=torch.float64)
    cfg = LossConfig(max_norm=1.2, lca_triplets=64, use_compact=False)

    def fn(u):
        total, parts = Lm.hierarchy_loss(
            L.project(u, 0.9), labels, forest, cfg, 0.9, torch.Generator().manual_seed(0)
        )
        assert all(float(parts[k]) > 0 for k in ("leaf", "root", "lca", "norm"))
        return total

    assert torch.autograd.gradcheck(fn, (u.requires_grad_(True),), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ray_terms_edge_cases_are_finite(dtype):
    # one leaf (no angle term), singleton leaves (every ray its own prototype), huge norms
    for ss, inv, M in [
        (torch.randn(5, 4, dtype=dtype), torch.zeros(5, dtype=torch.int64), 1),
        (torch.randn(4, 4, dtype=dtype) * 2, torch.arange(4), 4),
        (torch.cat([torch.ones(3, 4), 1e4 * torch.eye(4)[:2]]).to(dtype), torch.tensor([0, 0, 0, 1, 2]), 3),
    ]:
        x = ss.clone().requires_grad_(True)
        out = Lm._RayTerms.apply(x, inv, M, 1.0, 0.22, 0.25, 4.0, True, True, True)
        (out[0] + out[1] + out[2] + out[3].sum()).backward()
        assert all(torch.isfinite(t).all() for t in out) and torch.isfinite(x.grad).all()
        if M == 4:  # singletons: target angle 0, leaf loss from the others only
            assert float(out[1].detach()) == 0


@pytest.mark.parametrize("variant", ["hyperbolic", "euclidean"])
def test_folded_linear_head_gives_the_same_loss_and_gradients(variant):
    forest = toy_forest()
    g = torch.Generator().manual_seed(0)
    field = GroupingField(
        50, feature_dim=40, splat_dim=6, head="linear", variant=variant, generator=g
    ).double()
    with torch.no_grad():
        field.head.bias.normal_(generator=g)
        field.u.normal_(generator=g)
    labels = torch.randint(8, (64,), generator=g)
    ids = torch.randint(50, (64, 3), generator=g)
    w = torch.rand(64, 3, generator=g, dtype=torch.float64)
    cfg = LossConfig()
    grads, values = [], []
    for fold in (False, True):
        field.zero_grad()
        h = field.aggregate(field.u, ids, w)
        s = field.loss_features(h) if fold else field.embed(h)
        assert s.shape[1] == (8 if fold else 41) - (variant == "euclidean")
        if variant == "euclidean":
            total, _ = Lm.euclidean_loss(s, labels, forest, cfg)
        else:
            total, _ = Lm.hierarchy_loss(
                s, labels, forest, cfg, field.curvature, torch.Generator().manual_seed(1)
            )
        total.backward()
        values.append(total.detach())
        grads.append([p.grad.clone() for p in field.parameters()])
    torch.testing.assert_close(values[1], values[0], rtol=1e-12, atol=1e-12)
    for a, b in zip(*grads):
        torch.testing.assert_close(b, a, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("variant", ["hyperbolic", "euclidean"])
def test_compact_ray_tangents_are_an_isometric_copy(variant):
    """``ray_tangent(compact=True)``: d + 1 coordinates with the norms and pairwise distances of the
    D-dimensional tangent features (what 3D Completeness and group recall read); rays without a
    contributor stay 0; heads without a compact copy give the D dimensions."""
    g = torch.Generator().manual_seed(3)
    field = GroupingField(50, feature_dim=40, splat_dim=6, head="linear", variant=variant, generator=g)
    with torch.no_grad():
        field.head.bias.normal_(generator=g)
        field.u.normal_(generator=g)
    ids = torch.randint(50, (300, 4), generator=g)
    ids[:5] = -1
    w = torch.rand(300, 4, generator=g)
    full = field.ray_tangent(ids, w).double()
    small = field.ray_tangent(ids, w, compact=True).double()
    assert full.shape == (300, 40) and small.shape == (300, 7)
    assert torch.all(small[:5] == 0)
    torch.testing.assert_close(small.norm(dim=1), full.norm(dim=1), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(torch.cdist(small, small), torch.cdist(full, full), rtol=1e-5, atol=2e-6)
    free = GroupingField(50, feature_dim=40, splat_dim=0, head="none", generator=g)
    assert free.compact_head() is None
    assert free.ray_tangent(ids, w, compact=True).shape == (300, 40)


def test_scattered_row_gradient_equals_embedding_bag():
    g = torch.Generator().manual_seed(0)
    R, K, B, d = 30, 4, 50, 5
    local = torch.randint(R + 1, (B, K), generator=g)  # R = padding
    w = torch.rand(B, K, generator=g, dtype=torch.float64)
    w[local == R] = 0
    table = torch.randn(R + 1, d, generator=g, dtype=torch.float64)
    table[R] = 0
    table.requires_grad_(True)
    gh = torch.randn(B, d, generator=g, dtype=torch.float64)
    F.embedding_bag(local, table, per_sample_weights=w, mode="sum").backward(gh)
    torch.testing.assert_close(_scatter_rows(gh, local, w, R), table.grad[:R])


def test_touched_rows_equal_unique():
    trainer = GroupingTrainer.__new__(GroupingTrainer)
    trainer.field = GroupingField(100, feature_dim=4)
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        ids = torch.randint(-1, 100, (40, 5), generator=g, dtype=torch.int32)
        rows, local = trainer._touched_rows(ids)
        want_rows, want_inv = torch.unique(ids[ids >= 0].long(), return_inverse=True)
        assert torch.equal(rows, want_rows)
        assert torch.equal(local[ids >= 0], want_inv)
        assert bool((local[ids < 0] == rows.numel()).all())


# -- the compiled kernels against the torch code they replace (skipped when the core is not built) --

needs_core = pytest.mark.skipif(
    __import__("h2g_points.train._kernels", fromlist=["core"]).core() is None,
    reason="h2g_points.train._grouping_core is not built",
)


def _both_paths(monkeypatch, fn):
    """fn() with the compiled kernels, then with the torch fallback."""
    monkeypatch.setenv("H2G_GROUPING_CORE", "1")
    a = fn()
    monkeypatch.setenv("H2G_GROUPING_CORE", "0")
    b = fn()
    return a, b


@needs_core
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_leaf_kernel_equals_torch_path(monkeypatch, dtype):
    ss, inv = _batch(500, 12, 9, 5, dtype, scale=1.5)
    ss[7] = ss[8]
    inv[8] = inv[7]
    w = torch.randn(9, 13, generator=torch.Generator().manual_seed(2), dtype=dtype)

    def run():
        x = ss.clone().requires_grad_(True)
        out = Lm._RayTerms.apply(x, inv, 9, 0.9, 0.22, 0.25, 4.0, True, True, True)
        (out[0] * 0.8 + out[1] + (out[3] * w).sum()).backward()
        return out[0].detach(), x.grad

    (la, ga), (lb, gb) = _both_paths(monkeypatch, run)
    tol = dict(rtol=2e-5, atol=1e-6) if dtype == torch.float32 else dict(rtol=1e-11, atol=1e-12)
    torch.testing.assert_close(la, lb, **tol)
    torch.testing.assert_close(ga, gb, **tol)


@needs_core
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_scatter_and_adam_kernels_equal_torch_path(monkeypatch, dtype):
    from h2g_points.train.optim import RowSparseAdam

    g = torch.Generator().manual_seed(3)
    local = torch.randint(41, (64, 5), generator=g)  # 40 = padding
    w = torch.rand(64, 5, generator=g, dtype=dtype)
    gh = torch.randn(64, 7, generator=g, dtype=dtype)
    a, b = _both_paths(monkeypatch, lambda: _scatter_rows(gh, local, w, 40))
    torch.testing.assert_close(a, b)

    def adam():
        p = torch.randn(50, 7, generator=torch.Generator().manual_seed(4), dtype=dtype)
        opt = RowSparseAdam(p, weight_decay=0.01)
        gg = torch.Generator().manual_seed(5)
        for _ in range(6):
            rows = torch.unique(torch.randint(50, (20,), generator=gg))
            opt.step(rows, torch.randn(rows.numel(), 7, generator=gg, dtype=dtype), 0.05)
        return p, opt.exp_avg, opt.exp_avg_sq, opt.row_steps

    for x, y in zip(*_both_paths(monkeypatch, adam)):
        tol = dict(rtol=1e-5, atol=2e-6) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(x, y, **tol)
