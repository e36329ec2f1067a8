"""
Compiled per-point kernels of the clouds (numba), each with a numpy twin.

* ``voxel_groups``: one pass of a hash grid over the points gives each
  point's voxel, each voxel's first point, count and sum of points (voxels
  then put in the order of their coordinates); twin:
  ``cloud.voxel_groups_numpy`` (a sort of packed keys).  ``group_sums``
  adds rows per voxel (covariance sums ``sum V``, attributes); twin:
  ``cloud.group_sums_numpy``.
* ``inside_range``: the range filter; twin: ``cloud.inside_range_numpy``.
* ``bounds``, ``means``: per-column minima, maxima and means of (N, 3)
  arrays, a 1-d pass per column (numpy's ``min(axis=0)`` over three
  columns costs 20x that, 2.6 against 0.12 ms for 70k points).
* ``range_bearing``: the LiDAR covariance model; twin:
  ``covariance.range_bearing_numpy``.
* The neighbourhood shape kernels (covariances, normals, GICP planes, the
  pair model) are clouds/shape_kernels.py; ``warm_up`` loads both.

The hash grid replaces an argsort of the packed keys.  As in
estimation/kernels.py: cached on disk, ``warm_up()`` compiles or loads
them, ``LIE_REGISTRATION_KERNELS=numpy`` selects the twins.
"""

import math
import time

import numpy as np

from lie_registration.estimation.kernels import _c, _ci, jit
from lie_registration.estimation import kernels as _estimation_kernels
from lie_registration.clouds import shape_kernels

# The spatial hash of Teschner et al. (2003), as in KISS-ICP's voxel map.
_P1, _P2, _P3 = 73856093, 19349669, 83492791


def enabled() -> bool:
    """Return whether the compiled kernels run (one switch for the package)."""
    return _estimation_kernels.ENABLED


@jit
def _slot(kx, ky, kz, mask):
    """Home slot of a voxel key in a table of mask + 1 (a power of 2)."""
    h = ((np.uint64(kx) * np.uint64(_P1)) ^ (np.uint64(ky) * np.uint64(_P2))
         ^ (np.uint64(kz) * np.uint64(_P3)))
    return ((h * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(32)) & mask


@jit
def _voxel_groups(points, inv_voxel):
    n = points.shape[0]
    # Open addressing, linear probing, kept at most half full: the table
    # grows with the voxels found (a few thousand), not with the points,
    # so that it stays in cache.
    size = 1024
    mask = np.uint64(size - 1)
    slots = np.full(size, -1, dtype=np.int64)
    keys = np.empty((n, 3), dtype=np.int64)
    group = np.empty(n, dtype=np.int64)
    first = np.empty(n, dtype=np.int64)
    counts = np.empty(n, dtype=np.int64)
    sums = np.empty((n, 3))
    m = 0
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        kx = np.int64(math.floor(x * inv_voxel))
        ky = np.int64(math.floor(y * inv_voxel))
        kz = np.int64(math.floor(z * inv_voxel))
        h = _slot(kx, ky, kz, mask)
        while True:
            g = slots[h]
            if g < 0:
                slots[h] = m
                keys[m, 0] = kx
                keys[m, 1] = ky
                keys[m, 2] = kz
                first[m] = i
                counts[m] = 1
                group[i] = m
                sums[m, 0], sums[m, 1], sums[m, 2] = x, y, z
                m += 1
                break
            if keys[g, 0] == kx and keys[g, 1] == ky and keys[g, 2] == kz:
                counts[g] += 1
                group[i] = g
                sums[g, 0] += x
                sums[g, 1] += y
                sums[g, 2] += z
                break
            h = (h + np.uint64(1)) & mask
        if 2 * m > size:                    # grow and re-insert
            size *= 2
            mask = np.uint64(size - 1)
            slots = np.full(size, -1, dtype=np.int64)
            for g in range(m):
                h = _slot(keys[g, 0], keys[g, 1], keys[g, 2], mask)
                while slots[h] >= 0:
                    h = (h + np.uint64(1)) & mask
                slots[h] = g
    return group, first[:m].copy(), counts[:m].copy(), sums[:m].copy(), \
        keys[:m].copy()


def voxel_groups(points, voxel_size: float):
    """
    Group (N, 3) points by voxel ``floor(p / voxel_size)`` (a hash grid).

    Returns ``(group (N,), first (M,), counts (M,), sums (M, 3))``: each
    point's voxel number, each voxel's first point, its number of points
    and the sum of its points (for the centroid, in the same pass).
    Voxels are numbered in the lexicographic order of their integer
    coordinates, as the numpy twin's sort numbers them: the order of the
    downsampled cloud feeds order-dependent steps (KISS-ICP keeps the
    first point of each of its voxels), so it stays what it was.
    """
    group, first, counts, sums, keys = _voxel_groups(
        _c(points), 1.0 / float(voxel_size))
    order = voxel_order(keys)
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return rank[group], first[order], counts[order], sums[order]


def voxel_count(points, voxel_size: float) -> int:
    """Return the number of voxels the (N, 3) points occupy (the hash grid)."""
    return len(_voxel_groups(_c(points), 1.0 / float(voxel_size))[1])


def bounds(values: np.ndarray):
    """Return (minima, maxima) of the columns of a non-empty (N, D) array."""
    cols = range(values.shape[1])
    return (np.array([values[:, i].min() for i in cols]),
            np.array([values[:, i].max() for i in cols]))


def means(values: np.ndarray) -> np.ndarray:
    """Return the means of the columns of a non-empty (N, D) array."""
    return np.array([values[:, i].mean() for i in range(values.shape[1])])


def voxel_order(keys: np.ndarray) -> np.ndarray:
    """
    Return the permutation that sorts (M, 3) integer keys lexicographically.

    Keys spanning less than 2^21 per axis are packed into one int64
    (21 bits an axis, as cloud._voxel_keys packs them): one sort of
    distinct integers, the order np.lexsort of the columns gives, at a
    third of its cost; wider clouds take the lexsort.
    """
    if not len(keys):
        return np.zeros(0, dtype=np.int64)
    lo, hi = bounds(keys)
    span = hi - lo
    if np.all(span < 2 ** 21):
        k = keys - lo
        return np.argsort((k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2])
    return np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))


@jit
def _inside_range(points, lo2, hi2):
    out = np.empty(points.shape[0], dtype=np.bool_)
    for i in range(points.shape[0]):
        r2 = (points[i, 0] * points[i, 0] + points[i, 1] * points[i, 1]
              + points[i, 2] * points[i, 2])
        out[i] = lo2 <= r2 <= hi2
    return out


def inside_range(points, min_range: float, max_range: float):
    """Return whether ``min_range <= |p| <= max_range`` for (N, 3) points."""
    return _inside_range(_c(points), float(min_range) ** 2,
                         float(max_range) ** 2)


@jit
def _group_sums(values, group, m):
    out = np.zeros((m, values.shape[1]))
    for i in range(values.shape[0]):
        g = group[i]
        for k in range(values.shape[1]):
            out[g, k] += values[i, k]
    return out


def group_sums(values, group, m: int):
    """Return the (M, k) sums of the rows of (N, k) ``values`` per group."""
    return _group_sums(_c(values), _ci(group), int(m))


@jit
def _range_bearing(points, origin, var_range, var_angle):
    n = points.shape[0]
    out = np.empty((n, 3, 3))
    for i in range(n):
        x = points[i, 0] - origin[0]
        y = points[i, 1] - origin[1]
        z = points[i, 2] - origin[2]
        rho = math.sqrt(x * x + y * y + z * z)
        if rho == 0.0:
            for a in range(3):
                for b in range(3):
                    out[i, a, b] = var_range if a == b else 0.0
            continue
        u = (x / rho, y / rho, z / rho)
        lateral = rho * rho * var_angle
        for a in range(3):
            for b in range(3):
                uu = u[a] * u[b]
                out[i, a, b] = var_range * uu + lateral * (
                    (1.0 if a == b else 0.0) - uu)
    return out


def range_bearing(points, origin, sigma_range: float, sigma_angle: float):
    """
    Return ``sigma_r^2 u u^T + (rho sigma_a)^2 (I - u u^T)`` per point.

    covariance.range_bearing's model on checked arguments (its twin is
    that function's numpy body, ``covariance.range_bearing_numpy``).
    """
    return _range_bearing(_c(points), _c(origin), float(sigma_range) ** 2,
                          float(sigma_angle) ** 2)


def warm_up() -> float:
    """Compile (or load from the disk cache) every kernel; return seconds."""
    t0 = time.perf_counter()
    pts = np.random.default_rng(0).normal(size=(8, 3))
    group, first, counts, _ = voxel_groups(pts, 0.5)
    group_sums(pts, group, len(first))
    inside_range(pts, 0.0, 1.0)
    range_bearing(pts, np.zeros(3), 0.02, 0.002)
    shape_kernels.warm_up()
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"cloud kernels ready in {warm_up():.2f} s")
