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
    """Kernel and twin agree on index, distance and proof, NaN bases too."""
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(200, 3))
    queries = rng.normal(size=(500, 3))
    cand = rng.integers(0, 200, size=(500, 5))
    base = queries + rng.normal(scale=0.1, size=(500, 3))
    base[::7] = np.nan
    reach = rng.uniform(0.0, 2.0, size=500)
    for max_distance in (0.3, np.inf):
        a = kernels.nearest_among(queries, base, cand, reach, ref,
                                  max_distance)
        b = kernels.nearest_among_numpy(queries, base, cand, reach, ref,
                                        max_distance)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_allclose(a[1], b[1], rtol=1e-14, atol=0)
        np.testing.assert_array_equal(a[2], b[2])
    assert not a[2][::7].any()


@pytest.mark.parametrize("kernel", [True, False])
def test_cache_answers_as_a_fresh_tree(kernel, monkeypatch):
    """Every answer of a moving cache is the nearest point, and it saves."""
    monkeypatch.setattr(kernels, "enabled", lambda: kernel)
    src, tgt = _scans()
    tree = cKDTree(tgt)
    cache = NearestCache(NeighbourIndex(tgt), len(src))
    rng = np.random.default_rng(1)
    lookups = []
    for step, max_distance in ((0.0, np.inf), (0.002, np.inf), (0.01, 2.0),
                               (0.05, 0.5), (1.0, 1.0), (0.0, np.inf)):
        moved = src + rng.normal(scale=step, size=src.shape)
        before = cache.lookups
        idx, d2 = cache.nearest(moved, max_distance=max_distance)
        lookups.append(cache.lookups - before)
        dist, ref = tree.query(moved)
        near = dist <= max_distance
        np.testing.assert_array_equal(idx[near], ref[near])
        np.testing.assert_allclose(d2[near], dist[near] ** 2, rtol=1e-12)
        assert np.all(d2[~near] > max_distance ** 2)
    assert lookups[0] == len(src)          # first call: the tree
    assert lookups[1] < 0.05 * len(src)    # millimetres: the cache


def test_cache_rows_move_alone():
    """Queries restricted to rows update only those rows' candidates."""
    src, tgt = _scans()
    cache = NearestCache(NeighbourIndex(tgt), len(src))
    rows = np.arange(0, len(src), 3)
    idx, _ = cache.nearest(src[rows] + 0.3, rows)
    np.testing.assert_array_equal(idx, cKDTree(tgt).query(src[rows] + 0.3)[1])
    assert np.isnan(cache.base[1]).all() and not np.isnan(cache.base[0]).any()


def test_symmetric_pairs_as_brute_force():
    """Pooled two-way pairs under a similarity, as two cKDTree queries give."""
    src, tgt = _scans()
    est = SimilarityEstimate(rotation=so3.exp([0.0, 0.0, 0.02]),
                             translation=[0.3, -0.1, 0.0], scale=1.01)
    assoc = SymmetricAssociator(NeighbourIndex(src), NeighbourIndex(tgt))
    for _ in range(2):                      # from the tree, then the cache
        pairs = assoc.pairs(est, 0.8)
    mapped = est.apply(src)
    d_f, j = cKDTree(tgt).query(mapped)
    d_r, i = cKDTree(mapped).query(tgt)
    want = {(a, b) for a, b in zip(np.flatnonzero(d_f <= 0.8),
                                   j[d_f <= 0.8])}
    want |= {(a, b) for a, b in zip(i[d_r <= 0.8], np.flatnonzero(d_r <= 0.8))}
    got = list(zip(pairs.source, pairs.target))
    assert len(got) == len(set(got)) == len(want)
    assert set(got) == want
