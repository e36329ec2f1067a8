"""
Association: cached candidates give exactly the tree's nearest neighbours.

registration/association.py answers moving queries from each query's
cached K nearest points while it can prove the answer, and goes back to the
tree otherwise; registration/kernels.py's nearest_among does the proof.
Checked against scipy's cKDTree (an independent tree) on clouds of a
simulated street, with moves from a millimetre to metres.
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lie_registration.clouds import simulate
from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration import kernels
from lie_registration.registration.association import (NearestCache,
                                                       SymmetricAssociator)


def _scans():
    src, tgt, _ = simulate.lidar_pair(3, azimuth_steps=300)
    return src.points, tgt.points


def test_nearest_among_matches_its_numpy_twin():
    """Kernel and twin agree on index, distance, proof and position."""
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(200, 3))
    points = rng.normal(size=(600, 3))
    rows = np.sort(rng.choice(600, 500, replace=False))
    a, b = so3.exp([0.1, -0.2, 0.3]) * 1.1, np.array([0.2, 0.0, -0.1])
    cand = rng.integers(0, 200, size=(600, 5))
    base = points @ a.T + b + rng.normal(scale=0.1, size=(600, 3))
    base[::7] = np.nan
    reach = rng.uniform(0.0, 2.0, size=600)
    for max_distance in (0.3, np.inf):
        got = kernels.nearest_among(points, rows, a, b, base, cand, reach,
                                    ref, max_distance)
        want = kernels.nearest_among_numpy(points, rows, a, b, base, cand,
                                           reach, ref, max_distance)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_allclose(got[1], want[1], rtol=1e-14, atol=0)
        np.testing.assert_array_equal(got[2], want[2])
        np.testing.assert_allclose(got[3], want[3], rtol=1e-14, atol=1e-15)
    assert not got[2][np.isnan(base[rows, 0])].any()


@pytest.mark.parametrize("kernel", [True, False])
def test_cache_answers_as_a_fresh_tree(kernel, monkeypatch):
    """Every answer of a moving cache is the nearest point, and it saves."""
    monkeypatch.setattr(kernels, "enabled", lambda: kernel)
    src, tgt = _scans()
    tree = cKDTree(tgt)
    cache = NearestCache(NeighbourIndex(tgt), len(src))
    rng = np.random.default_rng(1)
    lookups = []
    turn, shift = so3.exp([0.0, 0.0, 0.01]), np.zeros(3)
    for step, max_distance in ((0.0, np.inf), (0.002, np.inf), (0.01, 2.0),
                               (0.05, 0.5), (1.0, 1.0), (0.0, np.inf)):
        moved = src + rng.normal(scale=step, size=src.shape)
        before = cache.lookups
        idx, d2, pos = cache.nearest(moved @ turn, turn, shift,
                                     max_distance=max_distance)
        lookups.append(cache.lookups - before)
        np.testing.assert_allclose(pos, moved + shift, atol=1e-9)
        dist, ref = tree.query(pos)
        near = dist <= max_distance
        np.testing.assert_array_equal(idx[near], ref[near])
        np.testing.assert_allclose(d2[near], dist[near] ** 2, rtol=1e-12)
        assert np.all(d2[~near] > max_distance ** 2)
    assert lookups[0] == len(src)          # first call: the tree
    assert lookups[1] < 0.05 * len(src)    # millimetres: the cache


def test_far_queries_stay_proven_without_a_partner():
    """Queries far from the cloud need the tree once, not every call."""
    src, tgt = _scans()
    far = src + [500.0, 0.0, 0.0]
    cache = NearestCache(NeighbourIndex(tgt), len(src))
    cache.nearest(far, max_distance=2.0)
    before = cache.lookups
    _, d2, _ = cache.nearest(far + 0.5, max_distance=2.0)
    assert cache.lookups == before and np.all(d2 > 4.0)


def test_cache_rows_move_alone():
    """Queries restricted to rows update only those rows' candidates."""
    src, tgt = _scans()
    cache = NearestCache(NeighbourIndex(tgt), len(src))
    rows = np.arange(0, len(src), 3)
    idx, _, _ = cache.nearest(src + 0.3, rows=rows)
    np.testing.assert_array_equal(idx, cKDTree(tgt).query(src[rows] + 0.3)[1])
    assert np.isnan(cache.base[1]).all() and not np.isnan(cache.base[0]).any()


def test_pool_and_residuals_match_their_twins():
    """The pooled pairs and the squared distances as numpy has them."""
    rng = np.random.default_rng(3)
    n, m = 400, 300
    f = (np.arange(n), rng.integers(0, m, n), rng.uniform(0, 2, n), 1.0)
    r = (np.arange(m), rng.integers(0, n, m), rng.uniform(0, 2, m), 1.2)
    r[1][:50] = np.flatnonzero(f[2] <= 1.0)[:50]    # some mutual pairs
    r[0][:50] = f[1][r[1][:50]]
    r = (np.sort(r[0]) * 0 + r[0], r[1], r[2], r[3])
    got = kernels.pool_pairs(f, r, n)
    want = kernels.pool_pairs_numpy(f, r, n)
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)
    src, tgt = rng.normal(size=(n, 3)), rng.normal(size=(m, 3))
    a, b = so3.exp([0.2, 0.1, 0.0]) * 0.9, np.array([1.0, 2.0, 3.0])
    assert kernels.residual_sum(src, tgt, got[0], got[1], a, b) == \
        pytest.approx(kernels.residual_sum_numpy(src, tgt, got[0], got[1],
                                                 a, b), rel=1e-13)


def test_symmetric_pairs_as_brute_force():
    """Pooled two-way pairs under a similarity, as two cKDTree queries give."""
    src, tgt = _scans()
    est = SimilarityEstimate(rotation=so3.exp([0.0, 0.0, 0.02]),
                             translation=[0.3, -0.1, 0.0], scale=1.01)
    assoc = SymmetricAssociator(NeighbourIndex(src), NeighbourIndex(tgt))
    for _ in range(2):                      # from the tree, then the cache
        pairs = assoc.pairs(est, 0.8)
    np.testing.assert_allclose(assoc.mapped, est.apply(src), atol=1e-12)
    mapped = est.apply(src)
    d_f, j = cKDTree(tgt).query(mapped)
    d_r, i = cKDTree(mapped).query(tgt)
    want = {(a, b) for a, b in zip(np.flatnonzero(d_f <= 0.8),
                                   j[d_f <= 0.8])}
    want |= {(a, b) for a, b in zip(i[d_r <= 0.8], np.flatnonzero(d_r <= 0.8))}
    got = list(zip(pairs.source, pairs.target))
    assert len(got) == len(set(got)) == len(want)
    assert set(got) == want
