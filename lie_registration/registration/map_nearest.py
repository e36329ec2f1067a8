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

``SearchCache`` keeps, per query of a registration (the map does not
change during one), the nearest mean of the cube of cells its search
spans and a lower bound on the distance of every other mean there
(``_cube``: the cells within MARGIN voxels beyond the nearest are
searched too).  A query that stays in its cell and moves by delta keeps
its nearest while ``2 delta`` is below the bound's lead; then one
distance answers it, the same answer as the search (``nearest``), which
runs for the others.  The loop's last iterations and the uncertainty's
association move the queries by millimetres: most are answered so.
"""

import math
import time

import numpy as np

from lie_registration.estimation.kernels import _c, jit
from lie_registration.registration.map_kernels import (empty_state,
                                                       find_cell, insert)

# A looked-up query also bounds the means within this many voxels beyond
# its nearest (SearchCache): the room it may move and keep its answer.
MARGIN = 0.25
# Rounding room (voxels) of a kept answer's lead over the others.
EPSILON = 1e-9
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
def _mean_d2(table, cells, kx, ky, kz, mask, x, y, z):
    """Return (the valid voxel of cell k or -1, its mean's d2 from x)."""
    g = find_cell(table, cells, float(kx), float(ky), float(kz), mask)
    if g < 0 or cells[g, 3] == 0.0:
        return -1, np.inf
    return g, ((cells[g, 4] - x) ** 2 + (cells[g, 5] - y) ** 2
               + (cells[g, 6] - z) ** 2)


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
    g, d2 = _mean_d2(table, cells, own[0], own[1], own[2], mask, x, y, z)
    if g >= 0:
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
                g, d2 = _mean_d2(table, cells, kx, ky, kz, mask, x, y, z)
                if g < 0:
                    continue
                at = ((kx - b[0]) * ny + ky - b[1]) * nz + kz - b[2]
                if d2 <= limit and (d2 < found_d2 or (d2 == found_d2
                                                      and at < found_at)):
                    found, found_d2, found_at = g, d2, at
                    bound = d2
    return found, found_d2


@jit
def _query(queries, i, inv_voxel, max_distance, reach):
    """Return query i's coordinates, its box (``_box``) and its own cell."""
    x, y, z = queries[i, 0], queries[i, 1], queries[i, 2]
    own = (math.floor(x * inv_voxel), math.floor(y * inv_voxel),
           math.floor(z * inv_voxel))
    return x, y, z, _box(x, y, z, inv_voxel, max_distance, reach), own


def nearest(state, queries, max_distance, cache=None, rows=None):
    """
    Return (voxel (Q,) or -1, squared distance (Q,)) of each query.

    ``cache``: a SearchCache of the registration's queries, ``rows`` the
    queries' numbers in it (None: 0..Q-1); the answers are the same.
    """
    s = state
    c = _NO_CACHE if cache is None else cache
    if cache is None:
        rows = c.found                  # not read without a cache
    elif rows is None:
        rows = np.arange(len(queries))
    else:
        rows = np.ascontiguousarray(rows, dtype=np.int64)
    return _nearest(s.table, s.cells, _c(queries), rows, s.voxel,
                    float(max_distance), reach(max_distance, s.voxel),
                    np.uint64(len(s.table) - 1), MARGIN * s.voxel,
                    cache is not None, c.base, c.key, c.found, c.found_d,
                    c.bound)


class SearchCache:
    """Each query's last look-up: where, its cell and reach, its answer."""

    def __init__(self, num_queries: int):
        """Room for queries 0..num_queries-1, none looked up yet."""
        self.base = np.zeros((num_queries, 3))
        self.key = np.full((num_queries, 4), -1, dtype=np.int64)
        self.found = np.full(num_queries, -1, dtype=np.int64)
        self.found_d = np.full(num_queries, np.inf)
        self.bound = np.zeros(num_queries)


_NO_CACHE = SearchCache(0)


@jit
def _cube(table, cells, x, y, z, own, r, mask, voxel, margin):
    """
    Return (nearest valid voxel of the cube or -1, its d2, bound).

    The cube: the cells within ``r`` of ``own``, own first, ties to the
    first in the box's order (as ``_search``).  ``bound``: no other valid
    mean of the cube is nearer than it (the second nearest of the cells
    looked at, or nearest + margin: a cell is skipped when its slab lies
    beyond that).
    """
    n = 2 * r + 1
    found, found_d, found_d2, found_at = -1, np.inf, np.inf, 1 << 62
    second = np.inf
    for pass_ in range(2):
        for kx in range(own[0] - r, own[0] + r + 1):
            gx = _gap(x, kx, voxel)
            for ky in range(own[1] - r, own[1] + r + 1):
                gy = gx + _gap(y, ky, voxel)
                for kz in range(own[2] - r, own[2] + r + 1):
                    is_own = kx == own[0] and ky == own[1] and kz == own[2]
                    if is_own != (pass_ == 0):
                        continue
                    reach_ = found_d + margin
                    if gy + _gap(z, kz, voxel) > reach_ * reach_:
                        continue
                    g, d2 = _mean_d2(table, cells, kx, ky, kz, mask, x, y,
                                     z)
                    if g < 0:
                        continue
                    at = ((kx - own[0] + r) * n + ky - own[1] + r) * n + \
                        kz - own[2] + r
                    if d2 < found_d2 or (d2 == found_d2 and at < found_at):
                        second = min(second, found_d)
                        found, found_d2, found_at = g, d2, at
                        found_d = math.sqrt(d2)
                    else:
                        second = min(second, math.sqrt(d2))
    return found, found_d, min(second, found_d + margin)


@jit
def _in_box(cells, g, b):
    return (b[0] <= cells[g, 0] <= b[3] and b[1] <= cells[g, 1] <= b[4]
            and b[2] <= cells[g, 2] <= b[5])


@jit
def _nearest(table, cells, queries, rows, voxel, max_distance, reach_,
             mask, margin, cached, base, key, found, found_d, bound):
    """Return each query's search, or its kept answer (``cached``)."""
    q = queries.shape[0]
    best = np.full(q, -1, dtype=np.int64)
    best_d2 = np.full(q, np.inf)
    limit = max_distance * max_distance
    inv_voxel = 1.0 / voxel
    for i in range(q):
        x, y, z, b, own = _query(queries, i, inv_voxel, max_distance,
                                 reach_)
        if not cached:
            best[i], best_d2[i] = _search(table, cells, x, y, z, b, limit,
                                          mask, voxel, own)
            continue
        k = rows[i]
        same = (key[k, 3] == reach_ and key[k, 0] == own[0]
                and key[k, 1] == own[1] and key[k, 2] == own[2])
        delta = math.sqrt((x - base[k, 0]) ** 2 + (y - base[k, 1]) ** 2
                          + (z - base[k, 2]) ** 2)
        if not (same and (found[k] < 0 or 2.0 * delta + EPSILON * voxel
                          < bound[k] - found_d[k])):
            g, d, lead = _cube(table, cells, x, y, z, own, reach_, mask,
                               voxel, margin)
            base[k, 0], base[k, 1], base[k, 2] = x, y, z
            key[k, 0], key[k, 1], key[k, 2], key[k, 3] = \
                own[0], own[1], own[2], reach_
            found[k], found_d[k], bound[k] = g, d, lead
        g = found[k]
        if g < 0:
            continue
        d2 = ((cells[g, 4] - x) ** 2 + (cells[g, 5] - y) ** 2
              + (cells[g, 6] - z) ** 2)
        if d2 > limit:
            continue                # every other mean is farther still
        if _in_box(cells, g, b):
            best[i], best_d2[i] = g, d2
            continue
        # Within the distance but in a cell the search leaves out (a mean
        # rounded onto the box's face): the search decides.
        best[i], best_d2[i] = _search(table, cells, x, y, z, b, limit,
                                      mask, voxel, own)
    return best, best_d2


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
