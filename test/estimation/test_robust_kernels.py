"""The robust estimator's compiled kernels agree with their numpy twins."""

import numpy as np
import pytest

from lie_registration.clouds import meshes
from lie_registration.estimation import cliques, invariants
from lie_registration.estimation.robust_kernels import COMPILED, warm_up

pytestmark = pytest.mark.skipif(not COMPILED, reason="numba is missing")


@pytest.fixture(scope="module")
def problem():
    """Return 150 pairs with 60 % outliers and anisotropic covariances."""
    rng = np.random.default_rng(4)
    return meshes.correspondences(meshes.object_mesh(), 150, rng,
                                  outlier_rate=0.6)


@pytest.mark.parametrize("sides", ["both", "source", "target", "none"])
def test_pair_invariants(problem, sides):
    """Lengths and length variances to 1e-12, with or without covs."""
    vs = problem.source_cov if sides in ("both", "source") else None
    vt = problem.target_cov if sides in ("both", "target") else None
    args = (problem.source, problem.target, vs, vt, 3.3)
    a = invariants.pair_invariants(*args, compiled=True)
    b = invariants.pair_invariants(*args, compiled=False)
    assert a.n == b.n == 150
    for name in ("la", "lb", "va", "vb"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.shape == (150 * 149 // 2,)
            scale = np.abs(y).max()
            assert np.allclose(x, y, rtol=1e-12, atol=1e-12 * scale), name


def test_length_variance_is_the_directional_variance(problem):
    """va_ij = u^T (V_i + V_j) u against an explicit loop over a few pairs."""
    inv = invariants.pair_invariants(problem.source, problem.target,
                                     problem.source_cov, None, 3.0)
    n = inv.n
    x = problem.source
    for i, j in [(0, 1), (3, 77), (148, 149)]:
        k = n * i - i * (i + 1) // 2 + (j - i - 1)     # condensed index
        u = (x[j] - x[i]) / np.linalg.norm(x[j] - x[i])
        want = u @ (problem.source_cov[i] + problem.source_cov[j]) @ u
        assert inv.va[k] == pytest.approx(want, rel=1e-12)
        assert inv.la[k] == pytest.approx(np.linalg.norm(x[j] - x[i]))


@pytest.mark.parametrize("widen", [0.0, 0.03])
def test_consistency_graph(problem, widen):
    """The same adjacency, symmetric, without self-loops."""
    inv = invariants.pair_invariants(problem.source, problem.target,
                                     problem.source_cov, problem.target_cov,
                                     3.3)
    s = problem.truth.scale
    a = invariants.consistency_graph(inv, s, widen, compiled=True)
    b = invariants.consistency_graph(inv, s, widen, compiled=False)
    assert np.array_equal(a, b)
    assert np.array_equal(a, a.T) and not a.diagonal().any()
    # the true inliers are (almost) all mutually consistent
    sub = a[np.ix_(problem.inliers, problem.inliers)]
    k = problem.inliers.sum()
    assert sub.sum() >= 0.999 * k * (k - 1)


def test_scale_votes(problem):
    """Votes, grid and modes agree; inliers vote for the true scale."""
    inv = invariants.pair_invariants(problem.source, problem.target,
                                     problem.source_cov, problem.target_cov,
                                     3.3)
    a = invariants.scale_votes(inv, compiled=True)
    b = invariants.scale_votes(inv, compiled=False)
    assert np.array_equal(a.grid, b.grid) and a.width == b.width
    assert np.array_equal(a.best, b.best)
    assert np.array_equal(a.mode, b.mode)
    best = invariants.scale_candidates(a)[0][0]
    assert abs(best - np.log(problem.truth.scale)) < 3 * a.width


def test_cliques(problem):
    """Peeling and growing give the same cliques compiled and in numpy."""
    inv = invariants.pair_invariants(problem.source, problem.target,
                                     problem.source_cov, problem.target_cov,
                                     3.3)
    adj = invariants.consistency_graph(inv, problem.truth.scale)
    p1 = cliques.peel_clique(adj, compiled=True)
    p2 = cliques.peel_clique(adj, compiled=False)
    assert np.array_equal(p1, p2) and cliques.is_clique(adj, p1)
    deg = adj.sum(axis=1)
    for seed in np.argsort(-deg)[:5]:
        g1 = cliques.grow_clique(adj, seed, compiled=True)
        g2 = cliques.grow_clique(adj, seed, compiled=False)
        assert np.array_equal(g1, g2) and cliques.is_clique(adj, g1)
    best = cliques.large_clique(adj)
    assert len(best) >= problem.inliers.sum() - 2


def test_random_graphs_and_a_planted_clique():
    """Cliques of random graphs with a planted 30-clique, both kernels."""
    rng = np.random.default_rng(9)
    n = 300
    adj = rng.random((n, n)) < 0.1
    adj = np.triu(adj, 1)
    planted = rng.choice(n, 30, replace=False)
    adj[np.ix_(planted, planted)] = True
    adj = np.triu(adj, 1)
    adj = adj | adj.T
    for compiled in (True, False):
        c = cliques.large_clique(adj, compiled=compiled)
        assert cliques.is_clique(adj, c)
        assert set(planted) <= set(c.tolist())
    assert cliques.chance_clique_size(n, 0.1) < 10


def test_warm_up_runs():
    """warm_up compiles (or loads) every kernel without error."""
    warm_up()
