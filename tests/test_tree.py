"""Trees from affinities: spectral bisection, exact sparsest cut, Dasgupta's cost, flattening."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from h2g_points.errors import InputError
from h2g_points.supervision.tree import (
    MAX_EXACT_LEAVES,
    Tree,
    dasgupta_cost,
    flatten,
    leaf_indicator,
    sparsest_cut_tree,
    spectral_tree,
)


def clusters(tree: Tree) -> set[frozenset]:
    """Leaf sets of the internal nodes."""
    X = tree.leaf_sets()
    return {frozenset(np.flatnonzero(X[v]).tolist()) for v in range(tree.n_leaves, tree.n_nodes)}


def check_tree(tree: Tree, n: int) -> None:
    assert tree.n_leaves == n and tree.parents.shape == tree.heights.shape
    assert (tree.parents[:n] >= n).all() or n == 1  # leaves hang under internal nodes
    assert (tree.parents == -1).sum() == 1
    kids = tree.children()
    assert all(len(kids[v]) >= 2 for v in range(n, tree.n_nodes))  # no unary internal node
    assert tree.leaf_sets()[tree.parents.tolist().index(-1)].all()


def planted(perm: np.ndarray) -> np.ndarray:
    """Two-level block affinity over 8 leaves: pairs (1.0) inside halves (0.5), halves apart (0.05)."""
    W = np.full((8, 8), 0.05)
    W[:4, :4] = W[4:, 4:] = 0.5
    for k in range(0, 8, 2):
        W[k : k + 2, k : k + 2] = 1.0
    return W[np.ix_(perm, perm)]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_planted_two_level_blocks_give_the_planted_tree(seed):
    perm = np.random.default_rng(seed).permutation(8)
    inv = np.argsort(perm)  # original leaf i sits at row inv[i]
    W = planted(perm)
    W = W + np.random.default_rng(seed).uniform(0, 0.01, W.shape)
    W = 0.5 * (W + W.T)
    tree = spectral_tree(W)
    check_tree(tree, 8)
    want = {
        frozenset(inv[list(g)].tolist())
        for g in [range(8), range(4), range(4, 8), *[(k, k + 1) for k in range(0, 8, 2)]]
    }
    assert clusters(tree) == want
    assert clusters(sparsest_cut_tree(W)) == want


def test_disconnected_graph_splits_by_components_first():
    W = np.zeros((7, 7))
    comps = [[0, 3, 5], [1, 6], [2, 4]]
    for c in comps:
        W[np.ix_(c, c)] = 1.0
    tree = spectral_tree(W)
    check_tree(tree, 7)
    root = tree.parents.tolist().index(-1)
    X = tree.leaf_sets()
    child_sets = {frozenset(np.flatnonzero(X[c]).tolist()) for c in tree.children()[root]}
    assert child_sets == {frozenset(c) for c in comps}
    assert tree.heights[root] == pytest.approx(1.0)  # no affinity across components


@pytest.mark.parametrize("n", [1, 2, 3, 6, 9])
def test_degenerate_inputs_are_deterministic(n):
    # a clique (a constant Fiedler problem) and an empty graph (all components)
    for W in (np.ones((n, n)), np.zeros((n, n))):
        a, b = spectral_tree(W), spectral_tree(W.copy())
        np.testing.assert_array_equal(a.parents, b.parents)
        check_tree(a, n)
    if n >= 3:
        t = spectral_tree(np.zeros((n, n)))
        assert t.n_nodes == n + 1  # one multi-way root over singletons


def brute_dasgupta(tree: Tree, W: np.ndarray) -> float:
    X = tree.leaf_sets()
    sizes = X.sum(1)
    cost = 0.0
    for a, b in itertools.combinations(range(tree.n_leaves), 2):
        common = np.flatnonzero(X[:, a] & X[:, b])
        cost += W[a, b] * (sizes[common].min() if common.size else tree.n_leaves)
    return cost


def random_affinity(rng, n: int, k: int = 3, noise: float = 0.8) -> np.ndarray:
    """Dense DINO-like affinity: max(0, cos) of noisy cluster centres."""
    c = rng.normal(size=(k, 16))
    z = c[rng.integers(0, k, n)] + noise * rng.normal(size=(n, 16))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    return np.maximum(0.0, z @ z.T)


@pytest.mark.parametrize("seed", range(4))
def test_dasgupta_cost_matches_its_definition(seed):
    rng = np.random.default_rng(seed)
    W = random_affinity(rng, 9)
    for tree in (spectral_tree(W), sparsest_cut_tree(W), flatten(spectral_tree(W), 0.2)):
        ref = brute_dasgupta(tree, np.where(np.eye(9, dtype=bool), 0.0, W))
        assert dasgupta_cost(tree, W) == pytest.approx(ref, rel=1e-12)
    # a forest: pairs in different trees meet at a virtual root over all leaves
    forest = Tree(np.array([3, 3, -1, -1]), 3, np.zeros(4))
    W3 = np.array([[0, 1, 2], [1, 0, 3], [2, 3, 0]], float)
    assert dasgupta_cost(forest, W3) == pytest.approx(1 * 2 + 2 * 3 + 3 * 3)
    star = Tree(np.array([3, 3, 3, -1]), 3, np.zeros(4))
    assert dasgupta_cost(star, W3, normalized=True) == pytest.approx(1.0)


def test_exact_sparsest_cut_splits_the_root_optimally():
    rng = np.random.default_rng(5)
    W = random_affinity(rng, 8)
    tree = sparsest_cut_tree(W)
    W0 = np.where(np.eye(8, dtype=bool), 0.0, W)
    best = min(
        W0[np.ix_(A, [j for j in range(8) if j not in A])].sum() / (len(A) * (8 - len(A)))
        for r in range(1, 8)
        for A in map(list, itertools.combinations(range(8), r))
    )
    root = tree.parents.tolist().index(-1)
    A = np.flatnonzero(tree.leaf_sets()[tree.children()[root][0]])
    B = [j for j in range(8) if j not in A]
    assert W0[np.ix_(A, B)].sum() / (len(A) * len(B)) == pytest.approx(best, rel=1e-12)


def test_spectral_cost_is_close_to_the_exact_recursive_sparsest_cut():
    rng = np.random.default_rng(0)
    gaps = []
    for _ in range(24):
        n = int(rng.integers(6, 13))
        W = random_affinity(rng, n, k=int(rng.integers(2, 5)))
        gaps.append(dasgupta_cost(spectral_tree(W), W) / dasgupta_cost(sparsest_cut_tree(W), W) - 1.0)
    gaps = np.array(gaps)
    assert np.median(gaps) < 0.03, gaps
    assert gaps.max() < 0.15, gaps


def test_flattening_merges_nodes_of_similar_height():
    # three equally distant clusters: bisection makes two nodes of the same height; flatten joins them
    W = np.full((6, 6), 0.1)
    for k in range(0, 6, 2):
        W[k : k + 2, k : k + 2] = 1.0
    binary = spectral_tree(W)
    assert binary.n_nodes == 6 + 5
    flat = spectral_tree(W, flatten_gap=0.05)
    check_tree(flat, 6)
    root = flat.parents.tolist().index(-1)
    assert len(flat.children()[root]) == 3
    assert clusters(flat) == {frozenset(range(6)), frozenset({0, 1}), frozenset({2, 3}), frozenset({4, 5})}
    # a large gap flattens everything into one star; leaves are never merged
    star = spectral_tree(W, flatten_gap=10.0)
    assert star.n_nodes == 7 and (star.parents[:6] == 6).all()


def test_leaf_indicator_and_depths():
    parents = np.array([4, 4, 5, 5, 6, 6, -1])
    X = leaf_indicator(parents, 4)
    assert X[6].all() and X[4].tolist() == [True, True, False, False]
    t = Tree(parents, 4, np.zeros(7))
    assert t.depths().tolist() == [2, 2, 2, 2, 1, 1, 0]
    assert t.roots().tolist() == [6] * 7


@pytest.mark.parametrize(
    "W, match",
    [
        (np.ones((3, 4)), "square"),
        (np.array([[0, 1], [2, 0]], float), "symmetric"),
        (np.array([[0, -1], [-1, 0]], float), "non-negative"),
        (np.array([[0, np.nan], [np.nan, 0]]), "finite"),
    ],
)
def test_bad_affinities_are_input_errors(W, match):
    with pytest.raises(InputError, match=match):
        spectral_tree(W)


def test_exact_tree_refuses_large_n():
    with pytest.raises(InputError, match="n <= "):
        sparsest_cut_tree(np.ones((MAX_EXACT_LEAVES + 1, MAX_EXACT_LEAVES + 1)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_tree_type_answers_for_every_stage(seed):
    """ParentTree against chains walked by hand; the losses' Forest reads the same depths and roots."""
    import torch

    from h2g_points.train.forest import Forest
    from h2g_points.trees import ParentTree

    rng = np.random.default_rng(seed)
    L, inner = 9, 6
    parents = np.full(L + inner, -1, np.int64)
    for v in range(L + inner):  # a random forest: every node's parent is a later internal node
        later = np.arange(max(L, v + 1), L + inner)
        if later.size and rng.random() < 0.85:
            parents[v] = rng.choice(later)
    tree = ParentTree(parents, L)
    for v in range(L + inner):
        chain = [v]
        while parents[chain[-1]] >= 0:
            chain.append(int(parents[chain[-1]]))
        assert tree.depths[v] == len(chain) - 1 and tree.roots[v] == chain[-1]
        row = tree.ancestors([v])[0]
        assert row[: len(chain)].tolist() == chain[::-1] and (row[len(chain) :] == -1).all()
        assert tree.leaf_sets()[v].tolist() == [v in _chain(parents, a) for a in range(L)]
    forest = Forest.from_parents(torch.from_numpy(parents), L)
    assert forest.depths.tolist() == tree.depths.tolist() and forest.roots.tolist() == tree.roots.tolist()
    with pytest.raises(InputError, match="cycle"):
        ParentTree(np.array([1, 2, 1]))


def _chain(parents, v):
    out = [v]
    while parents[out[-1]] >= 0:
        out.append(int(parents[out[-1]]))
    return out
