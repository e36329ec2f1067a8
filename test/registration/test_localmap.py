"""
The odometry's local map: localmap.py, map_kernels.py, map_nearest.py.

The compiled kernels against their numpy twins, the nearest mean against
a brute-force search, the bounds that keep the memory flat (points per
voxel, radius around the sensor) and the voxels' Gaussians.
"""

import numpy as np
import pytest

from lie_registration.estimation import kernels as switch
from lie_registration.registration import map_nearest
from lie_registration.registration.localmap import LocalMap, MIN_POINTS


def _cloud(rng, n, spread=6.0):
    """Points on a few planes with small covariances."""
    pts = rng.uniform(-spread, spread, (n, 3))
    pts[: n // 2, 2] = rng.normal(0.0, 0.01, n // 2)          # ground
    pts[n // 2:, 1] = 3.0 + rng.normal(0.0, 0.01, n - n // 2)  # a wall
    covs = np.tile(np.diag([1e-4, 2e-4, 3e-4]), (n, 1, 1))
    return pts, covs


def _build(rng, twins: bool, monkeypatch):
    monkeypatch.setattr(switch, "ENABLED", not twins)
    m = LocalMap(0.8, 6, 7.0)
    for frame in range(3):
        pts, covs = _cloud(rng, 600)
        m.insert(pts + [0.5 * frame, 0.0, 0.0], covs, frame)
    m.remove_far(np.array([4.0, 0.0, 0.0]))
    return m


def test_kernels_and_numpy_twins_build_the_same_map(monkeypatch):
    maps = [_build(np.random.default_rng(3), twins, monkeypatch)
            for twins in (False, True)]
    a, b = (m._s for m in maps)
    assert a.nused == b.nused and a.nfree == b.nfree
    for name in ("count", "s1", "s2", "s3", "alive", "mean", "pair",
                 "valid", "cells"):
        np.testing.assert_allclose(getattr(a, name)[:a.nused],
                                   getattr(b, name)[:b.nused], atol=1e-12,
                                   err_msg=name)
    queries = np.random.default_rng(4).uniform(-7, 7, (400, 3))
    for distance in (0.3, 1.0, 1.9):          # one and two cells each way
        monkeypatch.setattr(switch, "ENABLED", True)
        vk, dk = maps[0].nearest(queries, distance)
        monkeypatch.setattr(switch, "ENABLED", False)
        vn, dn = maps[1].nearest(queries, distance)
        np.testing.assert_array_equal(vk, vn)
        np.testing.assert_allclose(dk[vk >= 0], dn[vn >= 0], rtol=1e-12)


def test_nearest_is_the_nearest_valid_mean_within_reach(monkeypatch):
    m = _build(np.random.default_rng(5), False, monkeypatch)
    means, _ = m.gaussians()
    queries = np.random.default_rng(6).uniform(-6, 6, (300, 3))
    vox, d2 = m.nearest(queries, 0.7)
    brute = np.sum((queries[:, None] - means[None]) ** 2, axis=2)
    best = brute.min(axis=1)
    found = vox >= 0
    # Within 0.7 m (less than a cell) the search sees every candidate.
    np.testing.assert_allclose(d2[found], best[found], rtol=1e-12)
    assert np.all(best[~found] > 0.7 ** 2)
    np.testing.assert_allclose(m.means[vox[found]], means[np.argmin(
        brute[found], axis=1)])


def test_the_pruned_search_breaks_ties_as_the_twin(monkeypatch):
    """Queries at means, on cell faces, equidistant from two means."""
    m = _build(np.random.default_rng(8), False, monkeypatch)
    means, _ = m.gaussians()
    rng = np.random.default_rng(9)
    a, b = means[rng.choice(len(means), 300)], means[rng.choice(
        len(means), 300)]
    faces = rng.uniform(-7, 7, (300, 3))
    faces[:, 0] = np.round(faces[:, 0] / m.voxel) * m.voxel
    queries = np.concatenate([means[:200], 0.5 * (a + b), faces,
                              rng.uniform(-7, 7, (600, 3))])
    for distance in (0.2, 0.7, 1.3, 1.9, 3.0):
        got = m.nearest(queries, distance)
        monkeypatch.setattr(switch, "ENABLED", False)
        want = m.nearest(queries, distance)
        monkeypatch.setattr(switch, "ENABLED", True)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_allclose(got[1], want[1], rtol=1e-12)
    assert np.all(m.nearest(means, 0.2)[1] == 0.0)


def test_kept_searches_give_the_searchs_answers(monkeypatch):
    """
    A kept search answers as a fresh search does, bit for bit.

    Queries that move, shrink and widen their distance (one and two cells
    each way), a subset at a time, ties at midpoints and queries at means.
    """
    m = _build(np.random.default_rng(10), False, monkeypatch)
    means, _ = m.gaussians()
    rng = np.random.default_rng(11)
    a, b = means[rng.choice(len(means), 200)], means[rng.choice(
        len(means), 200)]
    queries = np.concatenate([0.5 * (a + b), means[:200],
                              rng.uniform(-7, 7, (1600, 3))])
    cache = map_nearest.SearchCache(len(queries))
    kept = 0
    for it in range(24):
        queries = queries + rng.normal(0.0, (0.1, 0.01, 0.001)[it % 3], 3)
        distance = (0.3, 0.9, 1.3, 1.9)[it % 4]
        rows = None if it % 5 else np.sort(rng.choice(len(queries), 500,
                                                      replace=False))
        q = queries if rows is None else queries[rows]
        before = cache.base.copy()
        got = m.nearest(q, distance, cache, rows)
        want = m.nearest(q, distance)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        asked = np.arange(len(queries)) if rows is None else rows
        kept += np.count_nonzero(np.all(cache.base[asked] == before[asked],
                                        axis=1))
    assert kept > 5 * len(queries)        # many answers from the cache


def test_a_voxel_keeps_its_first_points_only():
    m = LocalMap(1.0, MIN_POINTS + 2, 100.0)
    first = np.array([[0.2, 0.2, 0.2], [0.4, 0.2, 0.2], [0.2, 0.4, 0.2],
                      [0.2, 0.2, 0.4], [0.4, 0.4, 0.4]])
    covs = np.tile(np.eye(3) * 1e-4, (5, 1, 1))
    assert m.insert(first, covs, frame=2) == 5
    assert m.insert(first + 0.5, covs, frame=9) == 0      # the voxel is full
    means, pair = m.gaussians()
    np.testing.assert_allclose(means[0], first.mean(axis=0))
    assert m.frames([0])[0] == 2
    # The pair covariance: at least a cell's spread in every direction of
    # the plane, plus the mean's covariance (V / n).
    assert np.all(np.linalg.eigvalsh(pair[0]) > 1e-4 / 5 - 1e-15)
    assert len(m) == 1 and m.oldest() == 2


def test_fewer_than_min_points_give_no_partner():
    m = LocalMap(1.0, 20, 100.0)
    m.insert(np.array([[0.5, 0.5, 0.5], [0.6, 0.5, 0.5]]),
             np.tile(np.eye(3) * 1e-4, (2, 1, 1)))
    vox, _ = m.nearest(np.array([[0.5, 0.5, 0.5]]), 1.0)
    assert vox[0] == -1


def test_memory_is_flat_along_a_long_drive():
    """Radius and capacity bound the map: 2 km of road, flat bytes."""
    rng = np.random.default_rng(7)
    m = LocalMap(1.0, 10, 50.0)
    sizes = []
    for step in range(400):
        x = 5.0 * step
        pts = np.column_stack([rng.uniform(x - 40, x + 40, 3000),
                               rng.uniform(-10, 10, 3000),
                               rng.normal(0.0, 0.02, 3000)])
        m.insert(pts, np.tile(np.eye(3) * 1e-4, (3000, 1, 1)), step)
        m.remove_far(np.array([x, 0.0, 0.0]))
        sizes.append((len(m), m.nbytes))
    voxels = [s[0] for s in sizes]
    assert max(voxels[200:]) <= 1.05 * max(voxels[20:200])
    assert sizes[-1][1] == sizes[100][1]       # no growth of the arrays


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="voxel > 0"):
        LocalMap(0.0, 10, 10.0)
    with pytest.raises(ValueError, match="capacity"):
        LocalMap(1.0, 1, 10.0)


def test_reach_is_two_cells_for_far_pair_distances():
    assert map_nearest.reach(1.0, 1.0) == 1
    assert map_nearest.reach(map_nearest.FAR_DISTANCE * 1.01, 1.0) == 2
