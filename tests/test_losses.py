"""Hierarchy losses: each term does what it is for (lower for features arranged as the hierarchy says
than for shuffled ones), invariance to relabelling leaves, edge cases give 0 and finite gradients,
triplet sampling follows the rule, gradcheck in float64, and Adam on free features separates a toy
hierarchy."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
import torch

from h2g_points.errors import InputError
from h2g_points.geometry import lorentz as L
from h2g_points.train.config import LossConfig
from h2g_points.train.losses import (
    Forest,
    batch_prototypes,
    compactness_loss,
    euclidean_loss,
    hierarchy_loss,
    lca_order_loss,
    leaf_angle_loss,
    leaf_floor_loss,
    max_norm_loss,
    root_angle_loss,
    sample_lca_triplets,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def toy_parents() -> tuple[list[int], int]:
    """14 leaves under 3 roots: A = (((0,1),(2,3)),((4,5),(6,7))), B = ((8,9),(10,11)), C = (12,13)."""
    L_ = 14
    par = [-1] * L_

    def mk(children):
        n = len(par)
        par.append(-1)
        for ch in children:
            par[ch] = n
        return n

    a, b, c, d = mk([0, 1]), mk([2, 3]), mk([4, 5]), mk([6, 7])
    mk([mk([a, b]), mk([c, d])])
    mk([mk([8, 9]), mk([10, 11])])
    mk([12, 13])
    return par, L_


@pytest.fixture(scope="module")
def forest() -> Forest:
    par, n = toy_parents()
    return Forest.from_parents(torch.tensor(par), n)


def ancestors_of(par, n):
    out = [n]
    while par[n] >= 0:
        n = par[n]
        out.append(n)
    return out


def lca(par, a, b):
    anc = ancestors_of(par, a)
    for n in ancestors_of(par, b):
        if n in anc:
            return n
    return None


def arranged_features(par, n_leaves, rays_per_leaf, D, seed, noise=0.05, dtype=torch.float64):
    """Features laid out as the forest says: a node's direction is its parent's plus a perturbation
    that shrinks with depth, radius grows with depth; rays are their leaf's point plus noise."""
    g = torch.Generator().manual_seed(seed)
    N = len(par)
    dirs = [None] * N
    depth = [len(ancestors_of(par, n)) - 1 for n in range(N)]
    for n in sorted(range(N), key=lambda n: depth[n]):
        r = torch.randn(D, generator=g, dtype=torch.float64)
        v = r if par[n] < 0 else dirs[par[n]] + 0.8 * 0.5 ** depth[n] * r / r.norm()
        dirs[n] = v / v.norm()
    pts = torch.stack([(1.0 + 0.8 * depth[n]) * dirs[n] for n in range(n_leaves)])
    labels = torch.arange(n_leaves).repeat_interleave(rays_per_leaf)
    u = pts[labels] + noise * torch.randn(len(labels), D, generator=g, dtype=torch.float64)
    return u.to(dtype), labels


# ----------------------------------------------------------------------------------------------
# the forest


def test_forest_structure(forest):
    par, n = toy_parents()
    N = len(par)
    assert forest.n_leaves == n and forest.n_nodes == N
    for v in range(N):
        chain = ancestors_of(par, v)
        assert int(forest.roots[v]) == chain[-1]
        assert int(forest.depths[v]) == len(chain) - 1
    # every node's leaves are one contiguous run of the depth-first order
    order = forest.order.tolist()
    assert sorted(order) == list(range(n))
    for v in range(N):
        below = {leaf for leaf in range(n) if v in ancestors_of(par, leaf)}
        assert set(order[int(forest.lo[v]) : int(forest.hi[v])]) == below
    for leaf in range(n):
        chain = ancestors_of(par, leaf)[::-1]
        assert forest.ancestors[leaf, : len(chain)].tolist() == chain
        assert torch.all(forest.ancestors[leaf, len(chain) :] == -1)
    assert forest.leaf_roots.tolist() == [int(forest.roots[v]) for v in range(n)]


def test_forest_singletons_and_numpy_input():
    import numpy as np

    f = Forest.from_parents(np.array([-1, -1, 3, -1], dtype=np.int32), 3)  # two isolated leaves + (2)
    assert f.roots.tolist() == [0, 1, 3, 3] and f.depths.tolist() == [0, 0, 1, 0]
    assert f.lca_nodes.numel() == 0


@pytest.mark.parametrize(
    "parents,n_leaves,match",
    [
        ([2, 2, 5], 2, r"parents: expected values in -1\.\.2, got parents\[2\] = 5"),
        ([1, -1, -1], 2, r"parents: leaves 0\.\.1 cannot have children"),
        ([2, 2, 3, 2], 2, r"parents: expected a forest, got a cycle"),
        ([2, 2, -1], 4, r"n_leaves: expected 1\.\.3"),
        ([[2, 2, -1]], 2, r"parents: expected a 1-D integer array"),
        ([0.5, 1.0], 1, r"parents: expected a 1-D integer array"),
    ],
)
def test_forest_rejects_bad_input(parents, n_leaves, match):
    with pytest.raises(InputError, match=match):
        Forest.from_parents(torch.tensor(parents), n_leaves)


# ----------------------------------------------------------------------------------------------
# triplet sampling


def valid_triplets(par, observed):
    """Brute force: (i, j, k) with LCA(i,j) = P, P's parent G, LCA(i,k) = LCA(j,k) = G (unordered i,j)."""
    out = set()
    for i, j in itertools.combinations(observed, 2):
        P = lca(par, i, j)
        if P is None or par[P] < 0:
            continue
        G = par[P]
        if G < 0:
            continue
        for k in observed:
            if k not in (i, j) and lca(par, i, k) == G and lca(par, j, k) == G:
                out.add((min(i, j), max(i, j), k))
    return out


def test_sampled_triplets_follow_the_rule(forest):
    par, n = toy_parents()
    for observed in [list(range(n)), [0, 2, 3, 5, 8, 9, 11, 12], [0, 1, 2, 4, 12, 13]]:
        leaves = torch.tensor(observed)
        trip = sample_lca_triplets(forest, leaves, 3000, torch.Generator().manual_seed(0))
        assert trip.shape == (3000, 3) and trip.dtype == torch.int64
        glob = leaves[trip].tolist()
        valid = valid_triplets(par, observed)
        seen = set()
        for i, j, k in glob:
            key = (min(i, j), max(i, j), k)
            assert key in valid, key
            seen.add(key)
        # every merge node P with a valid triplet is sampled, roughly uniformly
        nodes = [lca(par, i, j) for i, j, _ in glob]
        want = {lca(par, i, j) for i, j, _ in valid}
        assert set(nodes) == want
        counts = [nodes.count(p) for p in want]
        assert min(counts) > 0.6 * 3000 / len(want)
        if len(valid) < 100:
            assert seen == valid  # small cases: all are reached


def test_triplet_sampling_is_deterministic_and_handles_no_valid_triplet(forest):
    leaves = torch.arange(14)
    a = sample_lca_triplets(forest, leaves, 50, torch.Generator().manual_seed(3))
    b = sample_lca_triplets(forest, leaves, 50, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    for observed in ([0, 1], [0, 2, 8], [12, 13, 0], [0, 8, 12]):  # no P with a cousin under its parent
        t = sample_lca_triplets(forest, torch.tensor(observed), 50, torch.Generator().manual_seed(0))
        assert t.shape == (0, 3)


def test_scene_scope_adds_the_triplets_across_trees(forest):
    """``loss.lca_scope: scene``: the roots under one virtual root; the triplets are the rule's on
    that tree, so k may lie in another tree of the forest (and the forest's own ones stay)."""
    par, n = toy_parents()
    scene = forest.under_scene_root
    assert scene is forest.under_scene_root  # built once per forest
    N = len(par)
    assert scene.n_nodes == N + 1 and scene.n_leaves == n
    assert scene.parents[:N].tolist() == [p if p >= 0 else N for p in par]
    assert int(scene.parents[N]) == -1
    par_scene = scene.parents.tolist()
    observed = list(range(n))
    trip = sample_lca_triplets(scene, torch.arange(n), 4000, torch.Generator().manual_seed(1))
    got = {(min(i, j), max(i, j), k) for i, j, k in trip.tolist()}
    valid = valid_triplets(par_scene, observed)
    assert got <= valid
    across = {t for t in got if lca(par, t[0], t[2]) is None}  # k in another tree
    assert across and valid_triplets(par, observed) <= valid
    single = Forest.from_parents(torch.tensor([2, 2, -1]), 2)
    assert single.under_scene_root is single  # one root: nothing to add


# ----------------------------------------------------------------------------------------------
# each term does what it is for


def test_losses_prefer_the_hierarchy(forest):
    par, n = toy_parents()
    c = 1.0
    u, labels = arranged_features(par, n, 12, 16, seed=0)
    s = L.project(u, c)
    g = torch.Generator().manual_seed(0)
    shuffled = labels[torch.randperm(len(labels), generator=g)]  # rays shuffled between leaves
    perm = torch.randperm(n, generator=g)
    relabelled = perm[labels]  # whole leaves moved to other places of the tree

    def terms(lab):
        pr = batch_prototypes(s, lab, c)
        trip = sample_lca_triplets(forest, pr.leaves, 4000, torch.Generator().manual_seed(1))
        return dict(
            leaf=float(leaf_angle_loss(s, pr, c, 0.22)),
            root=float(root_angle_loss(s, pr, forest, c, 0.2)),
            root_rays=float(root_angle_loss(s, pr, forest, c, 0.2, centroid="rays")),
            compact=float(compactness_loss(s, pr, c, 0.1)),
            lca=float(lca_order_loss(pr.prototypes, trip, c, 0.5)),
        )

    good, bad_rays, bad_leaves = terms(labels), terms(shuffled), terms(relabelled)
    assert good["leaf"] < 0.5 * bad_rays["leaf"]
    assert good["compact"] < 0.2 * bad_rays["compact"]
    assert good["root"] < 0.5 * bad_leaves["root"]
    assert good["root_rays"] < 0.5 * bad_leaves["root_rays"]
    assert good["lca"] < bad_leaves["lca"] - 0.1
    # LCA ordering holds for the arranged prototypes: d_o(i,j) > d_o(i,k), d_o(j,k) for most triplets
    pr = batch_prototypes(s, labels, c)
    trip = sample_lca_triplets(forest, pr.leaves, 2000, torch.Generator().manual_seed(2))
    p = pr.prototypes
    dij, dik, djk = (L.lca_depth(p[trip[:, a]], p[trip[:, b]], c) for a, b in [(0, 1), (0, 2), (1, 2)])
    assert float(((dij > dik) & (dij > djk)).double().mean()) > 0.9


def test_max_norm_loss():
    c = 1.0
    v = torch.tensor([[1.0, 0, 0], [0, 5.0, 0], [0, 0, 7.0]], dtype=torch.float64)
    s = L.exp0(v, c)  # distances 1, 5, 7 from the origin
    assert float(max_norm_loss(s, c, 4.0)) == pytest.approx((1.0 + 9.0) / 3, rel=1e-9)
    assert float(max_norm_loss(s, c, 8.0)) == 0.0


def test_leaf_floor_loss_and_its_gradient_through_the_fused_terms(forest):
    c = 1.0
    v = torch.tensor([[0.5, 0, 0], [0, 2.0, 0], [0, 0, 1.0]], dtype=torch.float64)
    p = L.exp0(v, c)  # prototypes 0.5, 2 and 1 from the origin
    assert float(leaf_floor_loss(p, c, 1.5)) == pytest.approx((1.0 + 0.25) / 3, rel=1e-9)
    assert float(leaf_floor_loss(p, c, 0.4)) == 0.0
    # inside the objective: the term on the batch's prototypes, its weight, and a float64 gradcheck of
    # the hand-written backward (the floor's gradient reaches the rays through the prototypes)
    par, n = toy_parents()
    u, labels = arranged_features(par, n, 2, 3, seed=3, noise=0.3)
    u = 0.3 * u  # prototypes near the origin, below the floor
    base = LossConfig(lca_triplets=0, use_compact=False, min_norm=0.0)
    cfg = dataclasses.replace(base, min_norm=1.0, min_norm_weight=0.7)
    s = L.project(u, c)
    t0, _ = hierarchy_loss(s, labels, forest, base, c)
    t1, parts = hierarchy_loss(s, labels, forest, cfg, c)
    want = leaf_floor_loss(batch_prototypes(s, labels, c).prototypes, c, 1.0)
    assert float(want) > 0.05
    torch.testing.assert_close(parts["floor"], want)
    torch.testing.assert_close(t1, t0 + 0.7 * want)
    _, parts_rays = hierarchy_loss(s, labels, forest, dataclasses.replace(cfg, floor_on="rays"), c)
    torch.testing.assert_close(parts_rays["floor"], leaf_floor_loss(s, c, 1.0))  # every ray instead
    assert torch.autograd.gradcheck(
        lambda u: hierarchy_loss(L.project(u, c), labels, forest, cfg, c)[0],
        (u.clone().requires_grad_(True),),
        eps=1e-6,
        atol=1e-6,
    )


# ----------------------------------------------------------------------------------------------
# the objective


def relabel(par, n_leaves, perm_leaves, perm_internal):
    """The same forest with leaf ids perm_leaves[l] and internal ids n_leaves + perm_internal[i]."""
    N = len(par)
    new_id = list(perm_leaves) + [n_leaves + int(p) for p in perm_internal]
    out = [-1] * N
    for v in range(N):
        out[new_id[v]] = -1 if par[v] < 0 else new_id[par[v]]
    return out


@pytest.mark.parametrize("centroid", ["prototypes", "rays"])
def test_invariant_to_relabelling_leaves_and_ray_order(forest, centroid):
    par, n = toy_parents()
    u, labels = arranged_features(par, n, 6, 8, seed=1, noise=0.3, dtype=torch.float32)
    s = L.project(u)
    cfg = LossConfig(use_lca=False, root_centroid=centroid, max_norm=1.5)
    total, parts = hierarchy_loss(s, labels, forest, cfg, 1.0)
    g = torch.Generator().manual_seed(5)
    pl = torch.randperm(n, generator=g)
    pi = torch.randperm(len(par) - n, generator=g)
    f2 = Forest.from_parents(torch.tensor(relabel(par, n, pl.tolist(), pi.tolist())), n)
    order = torch.randperm(len(labels), generator=g)
    total2, parts2 = hierarchy_loss(s[order], pl[labels][order], f2, cfg, 1.0)
    for k in ("leaf", "root", "compact", "norm", "total"):
        assert float(parts[k]) > 0, k
        torch.testing.assert_close(parts2[k], parts[k], rtol=1e-5, atol=1e-6)
    # the LCA term given corresponding triplets
    pr, pr2 = batch_prototypes(s, labels), batch_prototypes(s[order], pl[labels][order])
    trip = sample_lca_triplets(forest, pr.leaves, 500, torch.Generator().manual_seed(0))
    local2 = torch.empty(n, dtype=torch.int64)
    local2[pr2.leaves] = torch.arange(n)
    trip2 = local2[pl[pr.leaves[trip]]]
    torch.testing.assert_close(
        lca_order_loss(pr2.prototypes, trip2), lca_order_loss(pr.prototypes, trip), rtol=1e-5, atol=1e-6
    )
    # and every sampled triplet of the relabelled forest is valid there too (same law)
    glob2 = pr2.leaves[sample_lca_triplets(f2, pr2.leaves, 200, torch.Generator().manual_seed(0))].tolist()
    par2 = f2.parents.tolist()
    assert all(lca(par2, i, k) == par2[lca(par2, i, j)] for i, j, k in glob2)


def test_total_combines_the_parts_with_the_weights(forest):
    par, n = toy_parents()
    u, labels = arranged_features(par, n, 5, 8, seed=2, noise=0.4)
    s = L.project(u)
    cfg = LossConfig(
        max_norm=1.0,
        compact_margin=0.05,
        hierarchy_weight=0.5,
        leaf_weight=1.3,
        norm_weight=0.2,
        min_norm_weight=0.6,
    )
    total, parts = hierarchy_loss(s, labels, forest, cfg, 1.0, torch.Generator().manual_seed(0))
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 and not v.requires_grad for v in parts.values())
    want = (
        cfg.hierarchy_weight
        * (
            cfg.leaf_weight * parts["leaf"]
            + cfg.root_weight * parts["root"]
            + cfg.compact_weight * parts["compact"]
            + cfg.lca_weight * parts["lca"]
        )
        + cfg.norm_weight * parts["norm"]
        + cfg.min_norm_weight * parts["floor"]
    )
    torch.testing.assert_close(total.detach(), want)
    assert all(float(parts[k]) > 0 for k in ("leaf", "root", "compact", "lca", "norm", "floor"))
    assert float(parts["n_leaves"]) == n and float(parts["n_roots"]) == 3
    assert float(parts["n_triplets"]) == cfg.lca_triplets
    # the ablations: a switched-off term is 0 and leaves the total
    for flag, key in [
        ("use_leaf", "leaf"),
        ("use_root", "root"),
        ("use_compact", "compact"),
        ("use_lca", "lca"),
    ]:
        t2, p2 = hierarchy_loss(
            s,
            labels,
            forest,
            dataclasses.replace(cfg, **{flag: False}),
            1.0,
            torch.Generator().manual_seed(0),
        )
        assert float(p2[key]) == 0.0
        weight = {
            "leaf": cfg.leaf_weight,
            "root": cfg.root_weight,
            "compact": cfg.compact_weight,
            "lca": cfg.lca_weight,
        }[key]
        torch.testing.assert_close(t2.detach(), total.detach() - cfg.hierarchy_weight * weight * parts[key])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_objective_equals_the_separate_terms(forest, dtype):
    """hierarchy_loss computes its terms from one shared dot-product matrix; the standalone functions
    compute each separately (elementwise stable distance, pairwise angles): same values, same
    gradients."""
    par, n = toy_parents()
    c = 0.8
    u, labels = arranged_features(par, n, 7, 8, seed=4, noise=0.5, dtype=dtype)
    cfg = LossConfig(max_norm=1.0, compact_margin=0.05, norm_weight=0.3)
    tol = dict(rtol=1e-4, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-10)
    ua = u.clone().requires_grad_(True)
    total, parts = hierarchy_loss(L.project(ua, c), labels, forest, cfg, c, torch.Generator().manual_seed(0))
    total.backward()
    ub = u.clone().requires_grad_(True)
    s = L.project(ub, c)
    pr = batch_prototypes(s, labels, c)
    trip = sample_lca_triplets(forest, pr.leaves, cfg.lca_triplets, torch.Generator().manual_seed(0))
    sep = dict(
        leaf=leaf_angle_loss(s, pr, c, cfg.tau_leaf),
        root=root_angle_loss(s, pr, forest, c, cfg.tau_root),
        compact=compactness_loss(s, pr, c, cfg.compact_margin),
        lca=lca_order_loss(pr.prototypes, trip, c, cfg.tau_lca),
        norm=max_norm_loss(s, c, cfg.max_norm),
        floor=leaf_floor_loss(pr.prototypes, c, cfg.min_norm),
    )
    for k, v in sep.items():
        assert float(v.detach()) > 0, k
        torch.testing.assert_close(parts[k], v.detach(), **tol, msg=k)
    want = (
        cfg.hierarchy_weight
        * (
            cfg.leaf_weight * sep["leaf"]
            + cfg.root_weight * sep["root"]
            + cfg.compact_weight * sep["compact"]
            + cfg.lca_weight * sep["lca"]
        )
        + cfg.norm_weight * sep["norm"]
        + cfg.min_norm_weight * sep["floor"]
    )
    want.backward()
    torch.testing.assert_close(ua.grad, ub.grad, **tol)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_edge_cases_give_zero_not_nan(forest, dtype):
    cfg = LossConfig(max_norm=10.0, min_norm=0.0)  # the floor has its own test
    g = torch.Generator().manual_seed(0)

    def run(labels, u=None):
        labels = torch.tensor(labels)
        if u is None:
            u = torch.randn(len(labels), 6, generator=g, dtype=torch.float64).to(dtype)
        u = u.clone().requires_grad_(True)
        total, parts = hierarchy_loss(
            L.project(u), labels, forest, cfg, 1.0, torch.Generator().manual_seed(0)
        )
        total.backward()
        assert torch.isfinite(total) and torch.isfinite(u.grad).all()
        assert all(torch.isfinite(v) for v in parts.values())
        return parts, u.grad

    parts, _ = run([3] * 7)  # one leaf: no leaf, root or LCA comparison
    assert float(parts["leaf"]) == 0 and float(parts["root"]) == 0 and float(parts["lca"]) == 0
    parts, _ = run([0, 0, 1, 2, 2, 3])  # one root (A), no cousin for any pair's parent... (0,1 | 2,3): valid
    assert float(parts["root"]) == 0 and float(parts["leaf"]) > 0
    # singleton leaves: every ray is its own prototype, so its target angle is 0 (not rounding noise)
    s1 = L.project(torch.randn(4, 6, generator=g, dtype=torch.float64).to(dtype) * 2)
    pr1 = batch_prototypes(s1, torch.tensor([0, 1, 8, 12]))
    assert torch.all(torch.diagonal(L.pairwise_exterior_angle(pr1.prototypes, s1)) == 0)
    far = 20.0 * torch.eye(4, 6, dtype=dtype)  # others at right angles: the leaf loss is ~0
    parts, _ = run([0, 1, 8, 12], far)
    assert float(parts["leaf"]) < 1e-4  # a target angle of pi/2 (rounding noise) would give ~5e-3
    parts, _ = run([0, 1, 8, 12])  # singleton leaves, no valid triplet
    assert float(parts["compact"]) == 0 and float(parts["lca"]) == 0 and float(parts["n_triplets"]) == 0
    pr = batch_prototypes(L.project(torch.eye(4, 6, dtype=dtype)), torch.tensor([0, 1, 8, 12]))
    assert torch.all(L.exterior_angle(pr.prototypes, L.project(torch.eye(4, 6, dtype=dtype))) == 0)
    parts, grad = run([5])  # a single ray: every term 0, backward still works
    assert float(parts["total"]) == 0 and torch.all(grad == 0)
    # identical rays in a leaf (prototype == every ray) and huge norms stay finite
    u = torch.cat([torch.ones(3, 6), -torch.ones(3, 6), 1e4 * torch.eye(6)[:2]]).to(dtype)
    run([0, 0, 0, 4, 4, 4, 8, 9], u)


def test_rejects_bad_batches(forest):
    s = L.project(torch.randn(4, 3))
    with pytest.raises(InputError, match=r"leaf_labels: expected values in 0\.\.13"):
        hierarchy_loss(s, torch.tensor([0, 1, 2, 14]), forest, LossConfig(), 1.0)
    with pytest.raises(InputError, match=r"leaf_labels: expected integer labels \[B\] with B=4"):
        hierarchy_loss(s, torch.tensor([0, 1, 2]), forest, LossConfig(), 1.0)
    with pytest.raises(InputError, match=r"s: expected ray features \[B, D\+1\]"):
        hierarchy_loss(s[0], torch.tensor([0]), forest, LossConfig(), 1.0)


def test_gradcheck_hierarchy_loss_float64(forest):
    par, n = toy_parents()
    c = 0.7
    u, labels = arranged_features(par, n, 2, 3, seed=3, noise=0.3)
    # the compactness term stops the gradient through the prototype, which finite differences
    # cannot: it is checked below with the prototypes held fixed
    cfg = LossConfig(max_norm=1.2, lca_triplets=64, use_compact=False)

    def fn(u, c):
        total, parts = hierarchy_loss(
            L.project(u, c), labels, forest, cfg, c, torch.Generator().manual_seed(0)
        )
        assert all(float(parts[k]) > 0 for k in ("leaf", "root", "lca", "norm"))
        return total

    ct = torch.tensor(c, dtype=torch.float64, requires_grad=True)  # a learnable curvature too
    assert torch.autograd.gradcheck(fn, (u.clone().requires_grad_(True), ct), eps=1e-6, atol=1e-6)
    protos = batch_prototypes(L.project(u, c), labels, c)
    v = (
        u + 0.2 * torch.randn(u.shape, generator=torch.Generator().manual_seed(1), dtype=u.dtype)
    ).requires_grad_(True)
    assert float(compactness_loss(L.project(v.detach(), c), protos, c, 0.05)) > 0
    assert torch.autograd.gradcheck(
        lambda v: compactness_loss(L.project(v, c), protos, c, 0.05), (v,), eps=1e-6, atol=1e-6
    )
    # the Euclidean baseline (without its stop-gradient term) too
    f = torch.randn(len(labels), 5, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    ecfg = LossConfig(use_compact=False)
    assert torch.autograd.gradcheck(
        lambda f: euclidean_loss(f, labels, forest, ecfg, 0.1)[0],
        (f.requires_grad_(True),),
        eps=1e-6,
        atol=1e-6,
    )


def _train_toy(forest, cfg, steps=200, seed=0):
    par, n = toy_parents()
    c, R, D = 1.0, 12, 8
    g = torch.Generator().manual_seed(seed)
    labels = torch.arange(n).repeat_interleave(R)
    u = (0.1 * torch.randn(len(labels), D, generator=g)).requires_grad_(True)
    opt = torch.optim.Adam([u], lr=0.03)
    first = None
    for _ in range(steps):
        total, parts = hierarchy_loss(L.project(u, c), labels, forest, cfg, c, g)
        first = float(total.detach()) if first is None else first
        opt.zero_grad()
        total.backward()
        opt.step()
    with torch.no_grad():
        s = L.project(u, c)
        p = batch_prototypes(s, labels, c).prototypes
        leaf_acc = float((L.pairwise_exterior_angle(p, s, c).argmin(1) == labels).float().mean())
        roots = forest.leaf_roots
        uroots = torch.unique(roots)
        q = torch.stack([L.einstein_midpoint(p[roots == r], c) for r in uroots])
        root_ok = torch.equal(uroots[L.pairwise_exterior_angle(q, p, c).argmin(1)], roots)
        trip = sample_lca_triplets(forest, torch.arange(n), 2000, torch.Generator().manual_seed(1))
        dij, dik, djk = (L.lca_depth(p[trip[:, a]], p[trip[:, b]], c) for a, b in [(0, 1), (0, 2), (1, 2)])
        lca_ok = float(((dij > dik) & (dij > djk)).float().mean())
    return first, float(total.detach()), leaf_acc, root_ok, lca_ok


@pytest.mark.slow
def test_adam_on_free_features_separates_a_toy_hierarchy(forest):
    """200 Adam steps on free ray features from a tiny random init: leaves become separable by
    angle, leaves group under their roots, and the prototypes' LCA order follows the tree.

    With the paper's LCA weight (0.05, times 0.5) the ordering term is too weak to act within a few
    hundred steps (ordering stays near chance), so it is checked with a larger weight against the
    same run without the term: the term is what orders the prototypes."""
    first, last, leaf_acc, root_ok, _ = _train_toy(forest, LossConfig())
    assert last < 0.2 * first
    assert leaf_acc > 0.98 and root_ok
    _, _, leaf_acc, root_ok, lca_ok = _train_toy(forest, LossConfig(lca_weight=2.0))
    assert leaf_acc > 0.97 and root_ok and lca_ok > 0.95
    _, _, _, _, lca_off = _train_toy(forest, LossConfig(use_lca=False))
    assert lca_off < 0.7


# ----------------------------------------------------------------------------------------------
# Euclidean baseline


def test_euclidean_loss(forest):
    par, n = toy_parents()
    g = torch.Generator().manual_seed(0)
    labels = torch.arange(n).repeat_interleave(6)
    f = torch.randn(len(labels), 8, generator=g).requires_grad_(True)
    cfg = LossConfig()
    opt = torch.optim.Adam([f], lr=0.05)
    first = None
    for _ in range(60):
        total, parts = euclidean_loss(f, labels, forest, cfg, temperature=0.1)
        assert torch.isfinite(total)
        first = float(total.detach()) if first is None else first
        opt.zero_grad()
        total.backward()
        assert torch.isfinite(f.grad).all()
        opt.step()
    assert float(total.detach()) < 0.5 * first
    assert set(parts) >= {"leaf", "root", "compact", "total"}
    # arranged beats shuffled, and a lone leaf gives 0
    u, lab = arranged_features(par, n, 8, 16, seed=0)
    good, _ = euclidean_loss(u, lab, forest, cfg, 0.1)
    bad, _ = euclidean_loss(u, lab[torch.randperm(len(lab), generator=g)], forest, cfg, 0.1)
    assert float(good.detach()) < 0.5 * float(bad.detach())
    lone, parts = euclidean_loss(u[:5], torch.zeros(5, dtype=torch.int64), forest, cfg, 0.1)
    assert float(parts["leaf"]) == 0 and float(parts["root"]) == 0 and math.isfinite(float(lone.detach()))


# ----------------------------------------------------------------------------------------------
# the level-ball term (not in the paper; loss.levels_weight)


def _level_forest():
    # two trees: root 6 -> {4, 5}; 4 -> {0, 1}; 5 -> {2}; leaf 3 a tree of its own
    from h2g_points.train.losses import Forest

    return Forest.from_parents(torch.tensor([4, 4, 5, -1, 6, 6, -1]), 4)


def test_level_nodes_follow_relative_depth():
    from h2g_points.train.loss_levels import level_nodes
    from h2g_points.train.losses import Forest

    f = _level_forest()
    nodes = level_nodes(f, torch.arange(4), 3)
    assert nodes[0].tolist() == [6, 6, 6, 3]  # the roots
    assert nodes[1].tolist() == [4, 4, 5, 3]  # halfway down a path of 2 edges
    assert nodes[2].tolist() == [0, 1, 2, 3]  # the leaves
    chair = level_nodes(Forest.from_parents(torch.tensor([3, 3, 3, -1]), 3), torch.arange(3), 3)
    assert chair.tolist() == [[3, 3, 3], [3, 3, 3], [0, 1, 2]]  # a 2-level tree: its root twice


def test_level_ball_loss_is_zero_for_separated_balls_and_positive_otherwise():
    from h2g_points.geometry.lorentz import exp0
    from h2g_points.train.loss_levels import level_ball_loss

    f = _level_forest()
    # tangent points: trees far apart, the two children of root 6 apart, leaves 0 and 1 apart
    centre = {0: [0.0, 0, 0], 1: [0.6, 0, 0], 2: [0.0, 2.0, 0], 3: [6.0, 0, 0]}
    labels = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])
    z = torch.tensor([centre[int(i)] for i in labels], dtype=torch.float64)
    s = exp0(z, 1.0)
    radii, seps = [1.5, 0.35, 0.1], [4.5, 1.5, 0.5]
    assert float(level_ball_loss(s, labels, f, 1.0, radii, seps)) == pytest.approx(0.0, abs=1e-10)
    z2 = z.clone()
    z2[labels == 3] = torch.tensor([1.0, 0, 0], dtype=torch.float64)  # tree 3 too close to tree 6
    assert float(level_ball_loss(exp0(z2, 1.0), labels, f, 1.0, radii, seps)) > 0.1


def test_level_ball_loss_gradcheck():
    from h2g_points.geometry.lorentz import exp0
    from h2g_points.train.loss_levels import level_ball_loss

    f = _level_forest()
    g = torch.Generator().manual_seed(0)
    labels = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])
    z = (torch.randn(8, 4, generator=g, dtype=torch.float64) * 0.8).requires_grad_(True)
    fn = lambda v: level_ball_loss(exp0(v, 1.0), labels, f, 1.0, [1.0, 0.35, 0.1], [4.5, 1.5, 0.5])  # noqa: E731
    assert torch.autograd.gradcheck(fn, (z,), eps=1e-6, atol=1e-6)
