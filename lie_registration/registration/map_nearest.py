"""
The local map's nearest-voxel search (numba), with a cache per query.

``nearest``: for each query the valid voxel whose mean is nearest, among
the voxels its ball of ``max_distance`` touches (at most the 27 around
it, 125 for far distances: ``reach``); twin: ``localmap.nearest_numpy``.
It reads one row of ``cells`` per voxel (key, valid, mean: one cache
line), since the lookups of a query scatter over the map.

The associate-and-estimate loop asks for the same scan points again and
again, each moved by less than a cell.  A ``NearestCache`` keeps each
query's search box and the valid voxels in it (the map does not change
within a frame): a later query of the same row whose box lies inside the
cached one reads those voxels, keeps the ones inside its own box, in the
same order, instead of hashing every cell, so it gets the same answer.
The cache is of one map version (localmap.py invalidates it).
"""

import math
import time
from dataclasses import dataclass

import numpy as np

from lie_registration.estimation.kernels import _c, _ci, jit
from lie_registration.registration.map_kernels import (empty_state,
                                                       find_cell, insert)

# Pair distances beyond this many voxels search two cells each way.
FAR_DISTANCE = 1.5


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
def _search(table, cells, x, y, z, b, limit, mask, ids, row):
    """
    Return (voxel or -1, d2, valid voxels seen) of a query in box ``b``.

    With ``row >= 0`` the box's valid voxels go into ``ids[row]`` in
    search order (as many as fit).
    """
    found = -1
    found_d2 = np.inf
    seen = 0
    for kx in range(b[0], b[3] + 1):
        for ky in range(b[1], b[4] + 1):
            for kz in range(b[2], b[5] + 1):
                g = find_cell(table, cells, float(kx), float(ky),
                              float(kz), mask)
                if g < 0 or cells[g, 3] == 0.0:
                    continue
                if row >= 0 and seen < ids.shape[1]:
                    ids[row, seen] = g
                seen += 1
                d2 = ((cells[g, 4] - x) ** 2 + (cells[g, 5] - y) ** 2
                      + (cells[g, 6] - z) ** 2)
                if d2 <= limit and d2 < found_d2:
                    found, found_d2 = g, d2
    return found, found_d2, seen


@jit
def _nearest(table, cells, queries, inv_voxel, max_distance, reach, mask):
    q = queries.shape[0]
    best = np.full(q, -1, dtype=np.int64)
    best_d2 = np.full(q, np.inf)
    limit = max_distance * max_distance
    none = np.zeros((1, 1), np.int64)
    for i in range(q):
        x, y, z = queries[i, 0], queries[i, 1], queries[i, 2]
        b = _box(x, y, z, inv_voxel, max_distance, reach)
        best[i], best_d2[i], _ = _search(table, cells, x, y, z, b, limit,
                                         mask, none, -1)
    return best, best_d2


@jit
def _nearest_cached(table, cells, queries, rows, inv_voxel, max_distance,
                    reach, mask, box, ids, nids):
    q = queries.shape[0]
    best = np.full(q, -1, dtype=np.int64)
    best_d2 = np.full(q, np.inf)
    limit = max_distance * max_distance
    for i in range(q):
        x, y, z = queries[i, 0], queries[i, 1], queries[i, 2]
        b = _box(x, y, z, inv_voxel, max_distance, reach)
        r = rows[i]
        if nids[r] < 0 or box[r, 0] > b[0] or box[r, 1] > b[1] or \
                box[r, 2] > b[2] or box[r, 3] < b[3] or box[r, 4] < b[4] \
                or box[r, 5] < b[5]:
            best[i], best_d2[i], seen = _search(table, cells, x, y, z, b,
                                                limit, mask, ids, r)
            nids[r] = seen if seen <= ids.shape[1] else -1
            for a in range(6):
                box[r, a] = b[a]
            continue
        found = -1
        found_d2 = np.inf
        for j in range(nids[r]):
            g = ids[r, j]
            if cells[g, 0] < b[0] or cells[g, 0] > b[3] or \
                    cells[g, 1] < b[1] or cells[g, 1] > b[4] or \
                    cells[g, 2] < b[2] or cells[g, 2] > b[5]:
                continue
            d2 = ((cells[g, 4] - x) ** 2 + (cells[g, 5] - y) ** 2
                  + (cells[g, 6] - z) ** 2)
            if d2 <= limit and d2 < found_d2:
                found, found_d2 = g, d2
        best[i], best_d2[i] = found, found_d2
    return best, best_d2


# Valid voxels a query's cached box keeps; a box with more is searched
# again at every query (a ball of 2 cells each way on a surface holds
# about 25).
CACHED = 48


@dataclass
class NearestCache:
    """Each query's last search box and its valid voxels (one map)."""

    box: np.ndarray         # (n, 6) int64: lo, hi cell per axis
    ids: np.ndarray         # (n, CACHED) the box's valid voxels
    nids: np.ndarray        # (n,) how many; -1: none cached
    version: int = -1       # the map's version the voxels are of


def nearest_cache(rows: int) -> NearestCache:
    """Return an empty cache for ``rows`` queries."""
    return NearestCache(np.zeros((rows, 6), np.int64),
                        np.zeros((rows, CACHED), np.int64),
                        np.full(rows, -1, np.int64))


def nearest(state, queries, max_distance, cache=None, rows=None):
    """
    Return (voxel (Q,) or -1, squared distance (Q,)) of each query.

    With a ``cache`` (of the map as it is now) and each query's ``rows``
    in it, a query whose search box lies inside the cached box of its row
    reads the valid voxels kept there instead of hashing every cell:
    the same voxels in the same order, so the same answer.
    """
    s = state
    args = (1.0 / s.voxel, float(max_distance), reach(max_distance, s.voxel),
            np.uint64(len(s.table) - 1))
    if cache is None:
        return _nearest(s.table, s.cells, _c(queries), *args)
    return _nearest_cached(s.table, s.cells, _c(queries), _ci(rows), *args,
                           cache.box, cache.ids, cache.nids)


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
    nearest(state, pts, 1.0, nearest_cache(16), np.arange(16))
    return time.perf_counter() - t0
