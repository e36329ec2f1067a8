"""
The clouds room's compiled kernels against their numpy twins.

clouds/kernels.py and clouds/shape_kernels.py: voxel order, groups and
downsampling, neighbourhood shapes, range gates, plane and range-bearing
covariances on random inputs (voxels across the origin, duplicate and
collinear neighbourhoods); the KD-tree wrapper against scipy's.
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import random_covariances
from lie_registration.clouds import kernels as ck
from lie_registration.clouds import shape_kernels as sk
from lie_registration.clouds.cloud import (Cloud, group_sums_numpy,
                                           inside_range_numpy,
                                           occupied_voxels,
                                           voxel_groups_numpy)
from lie_registration.clouds.covariance import (
    neighbourhood_covariances_numpy, plane_covariances_numpy,
    range_bearing_numpy)
from lie_registration.estimation.sym3 import smallest_eigenvector
from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.estimation import kernels as ek
from lie_registration.registration.correspondence import (LINE_RATIO,
                                                          pair_shapes_numpy,
                                                          PLANE_EPSILON)
from project.test_kernel_twins import _close


def test_voxel_order_is_lexsort(rng):
    """Packed keys sort as the columns do, wide keys take the lexsort."""
    keys = np.unique(rng.integers(-2 ** 20, 2 ** 20, size=(3000, 3)), axis=0)
    keys = keys[rng.permutation(len(keys))]
    lex = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    np.testing.assert_array_equal(ck.voxel_order(keys), lex)
    wide = keys * [4, 1, 1]                   # beyond 21 bits on x
    np.testing.assert_array_equal(
        ck.voxel_order(wide), np.lexsort((wide[:, 2], wide[:, 1],
                                          wide[:, 0])))
    assert len(ck.voxel_order(np.zeros((0, 3), dtype=np.int64))) == 0


def test_column_bounds_and_means_are_numpy_axis_0(rng):
    """Column bounds and means are numpy's axis-0 reductions (int, float)."""
    pts = rng.normal(size=(5000, 3)) * [30.0, 5.0, 1e6]
    keys = np.floor(pts / 0.3).astype(np.int64)
    for values in (pts, keys):
        lo, hi = ck.bounds(values)
        np.testing.assert_array_equal(lo, values.min(axis=0))
        np.testing.assert_array_equal(hi, values.max(axis=0))
        assert lo.dtype == values.dtype
    np.testing.assert_allclose(ck.means(pts), pts.mean(axis=0), rtol=1e-13)


@pytest.mark.parametrize("voxel", [0.05, 0.5, 3.0])
def test_occupied_voxels_match_numpy(voxel, rng, monkeypatch):
    """The hash grid's count of voxels is the twin's count of unique keys."""
    pts = rng.normal(size=(4000, 3)) * [20.0, 20.0, 2.0]
    pts[:100] = pts[100:200]
    compiled = occupied_voxels(pts, voxel)
    assert compiled == len(voxel_groups_numpy(pts, voxel)[1])
    monkeypatch.setattr(ek, "ENABLED", False)
    assert occupied_voxels(pts, voxel) == compiled
    assert occupied_voxels(pts[:0], voxel) == 0


@pytest.mark.parametrize("voxel", [0.05, 0.5, 3.0])
def test_voxel_groups_match_numpy(voxel, rng):
    """Same voxel per point, first points and counts as the sort."""
    pts = rng.normal(size=(5000, 3)) * [20.0, 20.0, 2.0]
    pts[:100] = pts[100:200]                  # exact duplicates
    pts[200:210] = 0.0                        # on voxel corners
    pts[210:220] = -1e-300
    group, first, counts, sums = ck.voxel_groups(pts, voxel)
    g2, f2, c2, s2 = voxel_groups_numpy(pts, voxel)
    np.testing.assert_array_equal(group, g2)
    np.testing.assert_array_equal(first, f2)
    np.testing.assert_array_equal(counts, c2)
    _close(sums, s2)
    assert counts.sum() == len(pts) and len(np.unique(first)) == len(first)
    values = rng.normal(size=(len(pts), 9))
    _close(ck.group_sums(values, group, len(first)),
           group_sums_numpy(values, group, len(first)))


def test_voxel_downsample_same_cloud_both_ways(rng, monkeypatch):
    """Cloud.voxel_downsample gives the same cloud with kernels or numpy."""
    pts = rng.normal(size=(3000, 3)) * 10
    cloud = Cloud(pts, random_covariances(rng, 3000, 5.0, 1e-4),
                  attributes={"intensity": rng.uniform(size=3000),
                              "ring": rng.integers(0, 16, 3000)})
    out = {}
    for enabled in (True, False):
        monkeypatch.setattr(ek, "ENABLED", enabled)
        out[enabled] = {m: cloud.voxel_downsample(1.0, m, True, True)
                        for m in ("mean", "nearest", "first")}
    for m in ("mean", "nearest", "first"):
        (a, ia, ca), (b, ib, cb) = out[True][m], out[False][m]
        np.testing.assert_array_equal(ia, ib)
        np.testing.assert_array_equal(ca, cb)
        _close(a.points, b.points)
        _close(a.covariances, b.covariances)
        _close(a.attributes["intensity"], b.attributes["intensity"])
        np.testing.assert_array_equal(a.attributes["ring"],
                                      b.attributes["ring"])


def test_neighbourhood_kernels_match_numpy(rng):
    """Covariances and normals of k-neighbourhoods, degenerate ones too."""
    plane = rng.normal(size=(300, 3)) * [5.0, 5.0, 0.01]
    line = np.outer(np.linspace(0, 1, 40), [1.0, 2.0, 3.0])
    dup = np.tile([[1.0, 2.0, 3.0]], (20, 1))
    blob = rng.normal(size=(200, 3))
    pts = np.concatenate([plane, line + 50, dup + 100, blob - 50])
    nbr = cKDTree(pts).query(pts, k=10)[1]
    covs = sk.neighbourhood_covariances(pts, nbr)
    twin = neighbourhood_covariances_numpy(pts, nbr)
    _close(covs, twin)
    normal, trace = sk.neighbourhood_normals(pts, nbr)
    n2, t2 = smallest_eigenvector(twin)
    _close(trace, t2)
    # Normals agree up to sign where the smallest eigenvalue is simple.
    dots = np.abs(np.einsum("ij,ij->i", normal, n2))
    simple = np.linalg.eigvalsh(twin)
    simple = simple[:, 1] - simple[:, 0] > 1e-6 * (simple[:, 2] + 1e-300)
    assert simple[:300].all() and not simple[300 + 40:300 + 60].any()
    _close(dots[simple], np.ones(simple.sum()))
    _close(normal[simple], n2[simple], rtol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0,
                               rtol=1e-14)


def test_pair_shapes_match_numpy(rng):
    """The pipeline's pair model: planes, lines (balls) and blobs."""
    plane = rng.normal(size=(400, 3)) * [1.0, 1.0, 0.01]
    line = np.c_[np.linspace(0, 10, 200), np.zeros((200, 2))] + \
        rng.normal(size=(200, 3)) * 1e-4
    blob = rng.normal(size=(300, 3))
    for pts in (plane, line, blob):
        nbr, _ = NeighbourIndex(pts).knn(pts, 10)
        for base2 in (1e-6, 0.01, 10.0):
            _close(sk.pair_shapes(pts, nbr, base2, LINE_RATIO,
                                  PLANE_EPSILON),
                   pair_shapes_numpy(pts, nbr, base2))


@pytest.mark.parametrize("backend", ["small_gicp", "scipy"])
def test_neighbour_index_matches_scipy(backend, rng):
    """Nearest and k nearest: scipy's distances, indices where unique."""
    pts = rng.normal(size=(2000, 3))
    queries = rng.normal(size=(500, 3))
    index = NeighbourIndex(pts, backend=backend)
    dist, idx = cKDTree(pts).query(queries, k=5)
    i5, d5 = index.knn(queries, 5)
    assert i5.dtype == np.int64 and i5.shape == (500, 5)
    np.testing.assert_allclose(d5, dist ** 2, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(i5, idx)
    i1, d1 = index.nearest(queries)
    np.testing.assert_array_equal(i1, idx[:, 0])
    with pytest.raises(ValueError, match="k must be"):
        index.knn(queries, 2001)


def test_inside_range_matches_numpy(rng):
    """The range filter keeps what the numpy twin keeps, bounds included."""
    pts = rng.normal(size=(2000, 3)) * 30
    pts[:3] = [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 0.0, 60.0]]
    for lo, hi in ((0.0, 100.0), (5.0, 60.0), (10.0, 20.0)):
        np.testing.assert_array_equal(ck.inside_range(pts, lo, hi),
                                      inside_range_numpy(pts, lo, hi))


def test_plane_covariances_match_numpy(rng):
    """The plane form of GICP from unit normals, flat ones as I."""
    normal = rng.normal(size=(300, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    flat = rng.uniform(size=300) < 0.1
    _close(sk.plane_covariances(normal, flat, 1e-3, 0.7),
           plane_covariances_numpy(normal, flat, 1e-3, 0.7))


def test_range_bearing_matches_numpy(rng):
    """The LiDAR model's covariances, the sensor origin included."""
    pts = rng.normal(size=(500, 3)) * 20
    pts[0] = [1.0, 2.0, 3.0]                  # at the origin below
    origin = np.array([1.0, 2.0, 3.0])
    _close(ck.range_bearing(pts, origin, 0.03, 0.004),
           range_bearing_numpy(pts, origin, 0.03, 0.004))
