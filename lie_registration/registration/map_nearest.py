"""
The local map's nearest-voxel search (numba).

``nearest``: for each query the valid voxel whose mean is nearest, among
the voxels its ball of ``max_distance`` touches (at most the 27 around
it, 125 for far distances: ``reach``); twin: ``localmap.nearest_numpy``.

A voxel's mean lies inside its cell, so a cell farther from the query
than the best mean found so far cannot hold a nearer one.  The query's own
cell is looked up first (on a surface it nearly always holds a mean);
then only the cells of the box nearer than the best are hashed: a few of
the 27 (or 125) instead of all, with the same answer (ties go to the
first cell in the box's order, as in the twin).  Each lookup reads one row
of ``cells`` (key, valid, mean: one cache line), since the lookups of a
query scatter over the map.
"""

import math
import time

import numpy as np

from lie_registration.estimation.kernels import _c, jit
from lie_registration.registration.map_kernels import (empty_state,
                                                       find_cell, insert)

# Pair distances beyond this many voxels search two cells each way.
FAR_DISTANCE = 1.5
# A voxel's mean lies in its cell up to rounding (the key is the floor of
# x / voxel, the mean the corner plus offsets): cells are widened by this
# fraction of a voxel each way when they are ruled out by distance.
SLACK = 1e-6


@jit
def _box(x, y, z, inv_voxel, max_distance, reach):
    """Return the cell range (lo, hi) per axis that a query's ball spans."""
    cx = math.floor(x * inv_voxel)
    cy = math.floor(y * inv_voxel)
    cz = math.floor(z * inv_voxel)
    return (max(math.floor((x - max_distance) * inv_voxel), cx - reach),
            max(math.floor((y - max_distance) * inv_voxel), cy - reach),
            max(math.floor((z - max_distance) * inv_voxel), cz - reach),
            min(math.floor((x + max_distance) * inv_voxel), cx + reach),
            min(math.floor((y + max_distance) * inv_voxel), cy + reach),
            min(math.floor((z + max_distance) * inv_voxel), cz + reach))


@jit
def _gap(x, k, voxel):
    """Return the squared distance from x to cell k's slab (slack: SLACK)."""
    lo = k * voxel - SLACK * voxel
    hi = (k + 1) * voxel + SLACK * voxel
    d = lo - x if x < lo else (x - hi if x > hi else 0.0)
    return d * d


@jit
def _search(table, cells, x, y, z, b, limit, mask, voxel, own):
    """
    Return (voxel or -1, d2) of the nearest valid mean in box ``b``.

    The query's own cell ``own`` first; then a cell whose slab distance
    (``_gap``) exceeds the best so far is not looked up.  Ties go to the
    first cell in the box's (x, y, z) order, as without the pruning.
    """
    ny, nz = b[4] - b[1] + 1, b[5] - b[2] + 1
    found, found_d2, found_at = -1, np.inf, 1 << 62
    bound = limit
    g = find_cell(table, cells, float(own[0]), float(own[1]),
                  float(own[2]), mask)
    if g >= 0 and cells[g, 3] != 0.0:
        d2 = ((cells[g, 4] - x) ** 2 + (cells[g, 5] - y) ** 2
              + (cells[g, 6] - z) ** 2)
        if d2 <= limit:
            found, found_d2 = g, d2
            found_at = ((own[0] - b[0]) * ny + own[1] - b[1]) * nz + \
                own[2] - b[2]
            bound = d2
    for kx in range(b[0], b[3] + 1):
        gx = _gap(x, kx, voxel)
        if gx > bound:
            continue
        for ky in range(b[1], b[4] + 1):
            gy = gx + _gap(y, ky, voxel)
            if gy > bound:
                continue
            for kz in range(b[2], b[5] + 1):
                if gy + _gap(z, kz, voxel) > bound or (
                        kx == own[0] and ky == own[1] and kz == own[2]):
                    continue
                g = find_cell(table, cells, float(kx), float(ky),
                              float(kz), mask)
                if g < 0 or cells[g, 3] == 0.0:
                    continue
                d2 = ((cells[g, 4] - x) ** 2 + (cells[g, 5] - y) ** 2
                      + (cells[g, 6] - z) ** 2)
                at = ((kx - b[0]) * ny + ky - b[1]) * nz + kz - b[2]
                if d2 <= limit and (d2 < found_d2 or (d2 == found_d2
                                                      and at < found_at)):
                    found, found_d2, found_at = g, d2, at
                    bound = d2
    return found, found_d2


@jit
def _nearest(table, cells, queries, voxel, max_distance, reach, mask):
    q = queries.shape[0]
    best = np.full(q, -1, dtype=np.int64)
    best_d2 = np.full(q, np.inf)
    limit = max_distance * max_distance
    inv_voxel = 1.0 / voxel
    for i in range(q):
        x, y, z = queries[i, 0], queries[i, 1], queries[i, 2]
        b = _box(x, y, z, inv_voxel, max_distance, reach)
        own = (math.floor(x * inv_voxel), math.floor(y * inv_voxel),
               math.floor(z * inv_voxel))
        best[i], best_d2[i] = _search(table, cells, x, y, z, b, limit,
                                      mask, voxel, own)
    return best, best_d2


def nearest(state, queries, max_distance):
    """Return (voxel (Q,) or -1, squared distance (Q,)) of each query."""
    s = state
    return _nearest(s.table, s.cells, _c(queries), s.voxel,
                    float(max_distance), reach(max_distance, s.voxel),
                    np.uint64(len(s.table) - 1))


def reach(max_distance: float, voxel: float) -> int:
    """
    Return how many cells each way a query's search spans.

    One (the 27 around it, KISS-ICP's search) while the pair distance is
    within FAR_DISTANCE voxels; two (125) beyond: a frame that starts far
    off (a turn's first sweep, 5 deg of yaw: 2 m at 25 m) finds its
    surfaces there, where one cell each way left it crawling.
    """
    return 2 if max_distance > FAR_DISTANCE * voxel else 1


def warm_up() -> float:
    """Compile (or load from the disk cache) the kernels; return seconds."""
    t0 = time.perf_counter()
    pts = np.random.default_rng(0).normal(size=(16, 3))
    state = empty_state(0.5, 4, 16)
    insert(state, pts, np.tile(np.eye(3) * 1e-4, (16, 1, 1)))
    nearest(state, pts, 1.0)
    return time.perf_counter() - t0
