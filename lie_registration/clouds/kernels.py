"""
Compiled per-point kernels of the clouds (numba), each with a numpy twin.

* ``voxel_groups``: one pass of a hash grid over the points gives each
  point's voxel, each voxel's first point, count and sum of points (voxels
  then put in the order of their coordinates); twin:
  ``cloud.voxel_groups_numpy`` (a sort of packed keys).  ``group_sums``
  adds rows per voxel (covariance sums ``sum V``, attributes); twin:
  ``cloud.group_sums_numpy``.
* ``inside_range``: the range filter; twin: ``cloud.inside_range_numpy``.
* ``range_bearing``: the LiDAR covariance model; twin:
  ``covariance.range_bearing_numpy``.
* ``neighbourhood_covariances``: the covariance of each point's
  k-neighbourhood (given as indices from a KD-tree); twin:
  ``covariance.neighbourhood_covariances_numpy``.
* ``neighbourhood_normals``: the same covariance and the unit eigenvector of
  its smallest eigenvalue (closed form, as ``covariance.smallest_eigenvector``)
  with the trace; twin: those two numpy functions in turn.
  ``plane_covariances``: GICP's plane form from the normals; twin:
  ``covariance.plane_covariances_numpy``.
* ``pair_shapes``: the pipeline's pair model (the plane or, for a line, a
  ball, sized by the local sampling); twin:
  ``registration.correspondence.pair_shapes_numpy``.

The hash grid replaces an argsort of 70k keys (5x faster on the KITTI
scans); the neighbourhood kernels replace (k, 3, 3) temporaries per point.
As in estimation/kernels.py: cached on disk, ``warm_up()`` compiles or
loads them, ``LIE_REGISTRATION_KERNELS=numpy`` selects the twins.
"""

import math
import time

import numpy as np

from lie_registration.estimation.kernels import _c, _ci, jit
from lie_registration.estimation import kernels as _estimation_kernels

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
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return rank[group], first[order], counts[order], sums[order]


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


@jit
def _neighbourhood_covariances(points, nbr):
    n, k = nbr.shape
    out = np.empty((n, 3, 3))
    for i in range(n):
        mx = my = mz = 0.0
        for j in range(k):
            p = nbr[i, j]
            mx += points[p, 0]
            my += points[p, 1]
            mz += points[p, 2]
        mx /= k
        my /= k
        mz /= k
        xx = xy = xz = yy = yz = zz = 0.0
        for j in range(k):
            p = nbr[i, j]
            dx = points[p, 0] - mx
            dy = points[p, 1] - my
            dz = points[p, 2] - mz
            xx += dx * dx
            xy += dx * dy
            xz += dx * dz
            yy += dy * dy
            yz += dy * dz
            zz += dz * dz
        out[i, 0, 0] = xx / k
        out[i, 0, 1] = out[i, 1, 0] = xy / k
        out[i, 0, 2] = out[i, 2, 0] = xz / k
        out[i, 1, 1] = yy / k
        out[i, 1, 2] = out[i, 2, 1] = yz / k
        out[i, 2, 2] = zz / k
    return out


def neighbourhood_covariances(points, neighbours):
    """
    Covariance (divided by k) of each point's k neighbours.

    ``neighbours`` (N, k) indices into ``points`` (M, 3), e.g. a KD-tree's
    k nearest (the point itself among them); two-pass (mean first).
    """
    return _neighbourhood_covariances(_c(points), _ci(neighbours))


@jit
def _trig(a):
    """Return (q, p, phi) of a symmetric 3x3: l_k = q + 2 p cos(phi + 2 pi k / 3)."""
    q = (a[0, 0] + a[1, 1] + a[2, 2]) / 3.0
    off = a[0, 1] ** 2 + a[0, 2] ** 2 + a[1, 2] ** 2
    diag = (a[0, 0] - q) ** 2 + (a[1, 1] - q) ** 2 + (a[2, 2] - q) ** 2
    p = math.sqrt((diag + 2.0 * off) / 6.0)
    safe = p if p > 0 else 1.0
    b00 = (a[0, 0] - q) / safe
    b11 = (a[1, 1] - q) / safe
    b22 = (a[2, 2] - q) / safe
    b01 = a[0, 1] / safe
    b02 = a[0, 2] / safe
    b12 = a[1, 2] / safe
    det = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
           + b02 * (b01 * b12 - b11 * b02))
    return q, p, math.acos(min(max(det / 2.0, -1.0), 1.0)) / 3.0


@jit
def _smallest_eigenvector(a):
    """Return the unit eigenvector of the smallest eigenvalue, and 3 q."""
    q, p, phi = _trig(a)
    smallest = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    m = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            m[i, j] = a[i, j] - (smallest if i == j else 0.0)
    best = -1.0
    vec = np.zeros(3)
    for i, j in ((0, 1), (0, 2), (1, 2)):
        cx = m[i, 1] * m[j, 2] - m[i, 2] * m[j, 1]
        cy = m[i, 2] * m[j, 0] - m[i, 0] * m[j, 2]
        cz = m[i, 0] * m[j, 1] - m[i, 1] * m[j, 0]
        size = math.sqrt(cx * cx + cy * cy + cz * cz)
        if size > best:
            best = size
            vec[0], vec[1], vec[2] = cx, cy, cz
    scale = 0.0
    for i in range(3):
        for j in range(3):
            scale = max(scale, abs(m[i, j]))
    if not best > 1e-10 * max(scale, 1e-300) ** 2:
        # rank(C - lambda I) <= 1: orthogonal to its dominant row.
        row = 0
        norm = -1.0
        for i in range(3):
            size = math.sqrt(m[i, 0] ** 2 + m[i, 1] ** 2 + m[i, 2] ** 2)
            if size > norm:
                norm = size
                row = i
        x, y, z = m[row, 0], m[row, 1], m[row, 2]
        if abs(x) < 0.9:                    # row x (1, 0, 0)
            vec[0], vec[1], vec[2] = 0.0, z, -y
        else:                               # row x (0, 1, 0)
            vec[0], vec[1], vec[2] = -z, 0.0, x
        if not math.sqrt(vec[0] ** 2 + vec[1] ** 2 + vec[2] ** 2) > 0:
            vec[0], vec[1], vec[2] = 0.0, 0.0, 1.0
    size = math.sqrt(vec[0] ** 2 + vec[1] ** 2 + vec[2] ** 2)
    return vec / size, 3.0 * q


@jit
def _neighbourhood_normals(points, nbr):
    covs = _neighbourhood_covariances(points, nbr)
    n = covs.shape[0]
    normals = np.empty((n, 3))
    traces = np.empty(n)
    for i in range(n):
        normals[i], traces[i] = _smallest_eigenvector(covs[i])
    return normals, traces


def neighbourhood_normals(points, neighbours):
    """
    Return (unit normal (N, 3), trace (N,)) of each point's neighbourhood.

    The normal is the eigenvector of the smallest eigenvalue of the
    neighbourhood covariance (``neighbourhood_covariances``), by the closed
    form of ``covariance.smallest_eigenvector``; the trace is the total
    spread.
    """
    return _neighbourhood_normals(_c(points), _ci(neighbours))


@jit
def _plane_covariances(normal, flat, ratio, scale):
    n = normal.shape[0]
    out = np.empty((n, 3, 3))
    w = 1.0 - ratio
    for i in range(n):
        for a in range(3):
            for b in range(3):
                eye = 1.0 if a == b else 0.0
                if flat[i]:
                    out[i, a, b] = eye * scale
                else:
                    out[i, a, b] = (eye - w * normal[i, a] * normal[i, b]) \
                        * scale
    return out


def plane_covariances(normal, flat, ratio: float, scale: float):
    """
    Return ``scale (I - (1 - ratio) n n^T)`` per normal, ``scale I`` if flat.

    GICP's plane-shaped covariance (covariance.surface with gicp=True);
    twin: ``covariance.plane_covariances_numpy``.
    """
    return _plane_covariances(_c(normal), np.ascontiguousarray(flat, bool),
                              float(ratio), float(scale))


@jit
def _eigenvalues3(a):
    """Return the eigenvalues (smallest, middle, largest) of a symmetric 3x3."""
    q, p, phi = _trig(a)
    largest = q + 2.0 * p * math.cos(phi)
    smallest = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    return smallest, 3.0 * q - largest - smallest, largest


@jit
def _pair_shapes(points, nbr, base2, line_ratio, eps):
    covs = _neighbourhood_covariances(points, nbr)
    n = covs.shape[0]
    out = np.empty((n, 3, 3))
    for i in range(n):
        _, l2, l1 = _eigenvalues3(covs[i])
        sd2 = max(base2, l1)
        if l2 < line_ratio * l1:
            for a in range(3):
                for b in range(3):
                    out[i, a, b] = sd2 if a == b else 0.0
            continue
        normal, _ = _smallest_eigenvector(covs[i])
        for a in range(3):
            for b in range(3):
                eye = 1.0 if a == b else 0.0
                out[i, a, b] = (eye - (1.0 - eps) * normal[a] * normal[b]) \
                    * sd2
    return out


def pair_shapes(points, neighbours, base2: float, line_ratio: float,
                eps: float):
    """
    Return the pair model's covariances (registration/correspondence.py).

    From each point's neighbourhood covariance (eigenvalues l3 <= l2 <=
    l1, closed form): ``max(base2, l1) (I - (1 - eps) n n^T)`` with n the
    normal, or ``max(base2, l1) I`` where ``l2 < line_ratio l1`` (a line);
    twin: ``correspondence.pair_shapes_numpy``.
    """
    return _pair_shapes(_c(points), _ci(neighbours), float(base2),
                        float(line_ratio), float(eps))


def warm_up() -> float:
    """Compile (or load from the disk cache) every kernel; return seconds."""
    t0 = time.perf_counter()
    pts = np.random.default_rng(0).normal(size=(8, 3))
    group, first, counts, _ = voxel_groups(pts, 0.5)
    group_sums(pts, group, len(first))
    inside_range(pts, 0.0, 1.0)
    range_bearing(pts, np.zeros(3), 0.02, 0.002)
    nbr = np.tile(np.arange(4), (8, 1))
    neighbourhood_covariances(pts, nbr)
    normal, _ = neighbourhood_normals(pts, nbr)
    plane_covariances(normal, np.zeros(8, dtype=bool), 1e-3, 1.0)
    pair_shapes(pts, nbr, 0.01, 0.05, 1e-3)
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"cloud kernels ready in {warm_up():.2f} s")
