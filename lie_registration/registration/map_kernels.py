"""
Compiled kernels of the local map (numba), each with a numpy twin.

The map (localmap.py) is a hash of voxels, each accumulating the points
that fall into it (at most a capacity) as sums: count, sum of offsets from
the voxel's corner, sum of their outer products, sum of their measurement
covariances.  The kernels work on those arrays in place:

* ``insert``: add points with their covariances, a new voxel for a new
  key, nothing to a full voxel; twin: ``localmap.insert_numpy``.
* ``remove_far``: free the voxels whose mean lies beyond a radius of a
  point (the sensor); twin: ``localmap.remove_far_numpy``.
* ``rebuild``: refill the open-addressing table from the live voxels
  (after removals, or when the table grew).
* ``deskew``: each point moved by the twist scaled to its time; twin:
  ``deskew.deskew_numpy``.
* ``find_cell``: the voxel of a key (map_nearest.py searches with it).

Keys hash with Teschner et al.'s spatial hash (KISS-ICP's), as in
clouds/kernels.py; the table is open addressing with linear probing, kept
at most half full by the caller (localmap.py grows it before inserting).
As in estimation/kernels.py: cached on disk, ``warm_up()`` compiles or
loads them, ``LIE_REGISTRATION_KERNELS=numpy`` selects the twins.
"""

import math
import time
from dataclasses import dataclass

import numpy as np

from lie_registration.clouds.kernels import _slot
from lie_registration.estimation.kernels import _c, jit


@dataclass
class MapState:
    """The map's arrays (capacity rows; rows below nused are voxels)."""

    voxel: float
    capacity: int
    table: np.ndarray      # (H,) voxel id or -1, H a power of two
    count: np.ndarray      # (V,) points accumulated
    s1: np.ndarray         # (V, 3) sum of offsets from the corner
    s2: np.ndarray         # (V, 6) sum of outer products (upper)
    s3: np.ndarray         # (V, 6) sum of measurement covariances (upper)
    dirty: np.ndarray      # (V,) changed since the Gaussians were made
    alive: np.ndarray      # (V,)
    free: np.ndarray       # (V,) ids of freed voxels (the first nfree)
    cells: np.ndarray      # (V, 8) key (integers), valid, mean, frame
    mean: np.ndarray       # (V, 3)
    pair: np.ndarray       # (V, 3, 3)
    valid: np.ndarray      # (V,) alive with >= localmap.MIN_POINTS points
    nused: int = 0
    nfree: int = 0


def empty_table(rows: int) -> np.ndarray:
    """Return an empty hash table for ``rows`` voxels (a power of two)."""
    return np.full(1 << int(np.ceil(np.log2(4 * max(rows, 1)))), -1,
                   np.int32)


def empty_state(voxel: float, capacity: int, rows: int) -> "MapState":
    """Return the arrays of an empty map with room for ``rows`` voxels."""
    return MapState(voxel, capacity, empty_table(rows),
                    np.zeros(rows, np.int64), np.zeros((rows, 3)),
                    np.zeros((rows, 6)), np.zeros((rows, 6)),
                    np.zeros(rows, bool), np.zeros(rows, bool),
                    np.zeros(rows, np.int64), np.zeros((rows, 8)),
                    np.zeros((rows, 3)), np.zeros((rows, 3, 3)),
                    np.zeros(rows, bool))


# Upper-triangle order of the 3x3 sums: xx xy xz yy yz zz.
_UPPER_A = (0, 0, 0, 1, 1, 2)
_UPPER_B = (0, 1, 2, 1, 2, 2)


@jit
def _place(table, kx, ky, kz, mask, g):
    h = _slot(kx, ky, kz, mask)
    while table[h] >= 0:
        h = (h + np.uint64(1)) & mask
    table[h] = g


@jit
def _insert(table, cells, count, s1, s2, s3, dirty, alive, free, nfree,
            nused, points, covs, inv_voxel, voxel, capacity, mask, frame):
    added = 0
    for i in range(points.shape[0]):
        kx = np.int64(math.floor(points[i, 0] * inv_voxel))
        ky = np.int64(math.floor(points[i, 1] * inv_voxel))
        kz = np.int64(math.floor(points[i, 2] * inv_voxel))
        g = find_cell(table, cells, float(kx), float(ky), float(kz), mask)
        if g < 0:
            if nfree > 0:
                nfree -= 1
                g = free[nfree]
            else:
                g = nused
                nused += 1
            cells[g, 0], cells[g, 1], cells[g, 2] = kx, ky, kz
            cells[g, 3] = 0.0
            cells[g, 7] = frame
            count[g] = 0
            for a in range(3):
                s1[g, a] = 0.0
            for a in range(6):
                s2[g, a] = 0.0
                s3[g, a] = 0.0
            alive[g] = True
            _place(table, kx, ky, kz, mask, g)
        if count[g] >= capacity:
            continue
        # The mean frame of the voxel's points (the frames its error is of).
        cells[g, 7] = (cells[g, 7] * count[g] + frame) / (count[g] + 1)
        d0 = points[i, 0] - kx * voxel
        d1 = points[i, 1] - ky * voxel
        d2 = points[i, 2] - kz * voxel
        d = (d0, d1, d2)
        s1[g, 0] += d0
        s1[g, 1] += d1
        s1[g, 2] += d2
        for a in range(6):
            ia, ib = _UPPER_A[a], _UPPER_B[a]
            s2[g, a] += d[ia] * d[ib]
            s3[g, a] += covs[i, ia, ib]
        count[g] += 1
        dirty[g] = True
        added += 1
    return nused, nfree, added


def insert(state, points, covs, frame=0):
    """Add points (M, 3) and covariances (M, 3, 3); new voxels get frame."""
    s = state
    s.nused, s.nfree, added = _insert(
        s.table, s.cells, s.count, s.s1, s.s2, s.s3, s.dirty, s.alive,
        s.free, s.nfree, s.nused, _c(points), _c(covs), 1.0 / s.voxel,
        s.voxel, s.capacity, np.uint64(len(s.table) - 1), float(frame))
    return added


@jit
def _remove_far(cells, count, s1, alive, free, nfree, nused, origin,
                radius2, voxel):
    removed = 0
    for g in range(nused):
        if not alive[g]:
            continue
        n = max(count[g], 1)
        dx = cells[g, 0] * voxel + s1[g, 0] / n - origin[0]
        dy = cells[g, 1] * voxel + s1[g, 1] / n - origin[1]
        dz = cells[g, 2] * voxel + s1[g, 2] / n - origin[2]
        if dx * dx + dy * dy + dz * dz > radius2:
            alive[g] = False
            cells[g, 3] = 0.0
            free[nfree] = g
            nfree += 1
            removed += 1
    return nfree, removed


def remove_far(state, origin, radius):
    """Free the voxels whose mean is farther than radius from origin."""
    s = state
    s.nfree, removed = _remove_far(
        s.cells, s.count, s.s1, s.alive, s.free, s.nfree, s.nused,
        _c(origin), float(radius) ** 2, s.voxel)
    return removed


@jit
def _rebuild(table, cells, alive, nused, mask):
    table[:] = -1
    for g in range(nused):
        if alive[g]:
            _place(table, np.int64(cells[g, 0]), np.int64(cells[g, 1]),
                   np.int64(cells[g, 2]), mask, g)


def rebuild(state):
    """Refill the hash table from the live voxels."""
    s = state
    _rebuild(s.table, s.cells, s.alive, s.nused, np.uint64(len(s.table) - 1))


@jit
def find_cell(table, cells, kx, ky, kz, mask):
    """Return the voxel of key (kx, ky, kz) from the cell rows, or -1."""
    h = _slot(np.int64(kx), np.int64(ky), np.int64(kz), mask)
    while True:
        g = table[h]
        if g < 0:
            return -1
        if cells[g, 0] == kx and cells[g, 1] == ky and cells[g, 2] == kz:
            return g
        h = (h + np.uint64(1)) & mask


@jit
def _deskew(points, a, axis, theta, v, wxv, wxwxv):
    n = points.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        phi = a[i] * theta
        c, s = math.cos(phi), math.sin(phi)
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        kx = axis[1] * z - axis[2] * y
        ky = axis[2] * x - axis[0] * z
        kz = axis[0] * y - axis[1] * x
        kd = (x * axis[0] + y * axis[1] + z * axis[2]) * (1.0 - c)
        f1 = (1.0 - c) / (theta * theta)
        f2 = (phi - s) / (theta * theta * theta)
        out[i, 0] = (x * c + kx * s + kd * axis[0] + a[i] * v[0]
                     + f1 * wxv[0] + f2 * wxwxv[0])
        out[i, 1] = (y * c + ky * s + kd * axis[1] + a[i] * v[1]
                     + f1 * wxv[1] + f2 * wxwxv[1])
        out[i, 2] = (z * c + kz * s + kd * axis[2] + a[i] * v[2]
                     + f1 * wxv[2] + f2 * wxwxv[2])
    return out


def deskew(points, a, w, v):
    """
    Return ``exp(a_i (w, v)) p_i`` per point: SE(3) of a shared twist.

    Rodrigues about the twist's axis and ``V(a w) a v`` (deskew.py); twin:
    ``deskew.deskew_numpy``.  Needs |w| >= deskew.SMALL_ANGLE.
    """
    theta = float(np.linalg.norm(w))
    wxv = np.cross(w, v)
    return _deskew(_c(points), _c(a), _c(w / theta), theta, _c(v), wxv,
                   np.cross(w, wxv))


def warm_up() -> float:
    """Compile (or load from the disk cache) every kernel; return seconds."""
    t0 = time.perf_counter()
    pts = np.random.default_rng(0).normal(size=(16, 3))
    state = empty_state(0.5, 4, 16)
    insert(state, pts, np.tile(np.eye(3) * 1e-4, (16, 1, 1)))
    remove_far(state, np.zeros(3), 10.0)
    rebuild(state)
    deskew(pts, np.zeros(16), np.array([0.0, 0.0, 0.1]), np.ones(3))
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"map kernels ready in {warm_up():.2f} s")
