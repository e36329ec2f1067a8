"""
The local map of odometry: a voxel hash map of Gaussians with covariances.

Each voxel (edge ``voxel``) accumulates the points that fall into it, up to
``capacity`` of them (the first ones: a voxel, once full, no longer moves,
as in KISS-ICP's map), as sums of their offsets from the voxel's corner,
of the offsets' outer products and of their measurement covariances.  A
voxel with at least MIN_POINTS points stands for the surface inside it:

* its **mean** ``mu = corner + sum d / n``;
* its **pair covariance**: where the partner of a scan point lies along
  the surface relative to mu, the registration's pair model
  (correspondence.pair_shapes_from: the plane of the voxel's spread, a ball
  for a line) sized by the spread's largest variance but at least
  ``voxel^2 / 12`` (a point anywhere in the cell), plus the covariance of
  the mean, ``sum V / n^2``.

A scan point pairs with the nearest mean among the voxels its ball of the
pair distance touches (``nearest``), so one registration costs a hash
lookup per point and query, no tree.  ``remove_far`` drops the voxels
whose mean lies beyond ``radius`` from the sensor: with the capacity this
bounds the map's memory by the scene within the radius, flat over a drive
of any length.  Coordinates are those of the odometry frame.

No library does this with covariances: KISS-ICP's VoxelHashMap keeps
points only, small_gicp's voxel maps expose no query from Python.  The
kernels are in map_kernels.py and map_nearest.py; the ``*_numpy``
functions here are their twins (tests compare them).
"""

import numpy as np

from lie_registration.estimation import kernels as _switch
from lie_registration.registration import map_kernels as kernels
from lie_registration.registration import map_nearest
from lie_registration.registration.correspondence import pair_shapes_from
from lie_registration.registration.map_kernels import MapState as _State
from lie_registration.registration.map_kernels import \
    empty_state as _empty_state
from lie_registration.registration.map_kernels import empty_table as _table

# A voxel stands for a surface once it holds this many points.
MIN_POINTS = 3
_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_FULL = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])


def _from_upper(u: np.ndarray) -> np.ndarray:
    return u[:, _FULL].reshape(-1, 3, 3)


class LocalMap:
    """Voxel Gaussians with covariances around the sensor (module doc)."""

    def __init__(self, voxel: float, capacity: int, radius: float):
        """Set up a map of ``voxel`` m cells, ``capacity`` points, ``radius`` m."""
        if not (voxel > 0 and capacity >= MIN_POINTS and radius > 0):
            raise ValueError(f"LocalMap needs voxel > 0, capacity >= "
                             f"{MIN_POINTS} and radius > 0, got {voxel}, "
                             f"{capacity}, {radius}")
        self.voxel = float(voxel)
        self.capacity = int(capacity)
        self.radius = float(radius)
        self.clear()

    def clear(self) -> None:
        """Forget every voxel."""
        self._s = _empty_state(self.voxel, self.capacity, 1024)

    def __len__(self) -> int:
        """Return the number of live voxels."""
        return self._s.nused - self._s.nfree

    @property
    def nbytes(self) -> int:
        """Return the bytes the map's arrays hold."""
        s = self._s
        return sum(a.nbytes for a in (
            s.table, s.count, s.s1, s.s2, s.s3, s.dirty, s.alive,
            s.free, s.cells, s.mean, s.pair, s.valid))

    def _reserve(self, new: int) -> None:
        """Grow the arrays so that ``new`` more voxels fit, table half full."""
        s = self._s
        need = s.nused + new
        rows = len(s.count)
        if need > rows:
            rows = max(need, 2 * rows)
            grown = _empty_state(s.voxel, s.capacity, rows)
            for name in ("count", "s1", "s2", "s3", "dirty", "alive",
                         "free", "cells", "mean", "pair", "valid"):
                getattr(grown, name)[:s.nused] = getattr(s, name)[:s.nused]
            grown.free[:s.nfree] = s.free[:s.nfree]
            grown.nused, grown.nfree = s.nused, s.nfree
            self._s = s = grown
            self._rebuild()
        elif 2 * need > len(s.table):
            s.table = _table(need)
            self._rebuild()

    def _rebuild(self) -> None:
        if _switch.ENABLED:
            kernels.rebuild(self._s)

    def insert(self, points: np.ndarray, covariances: np.ndarray,
               frame: int = 0) -> int:
        """
        Add points (odometry frame) and covariances; return how many.

        Each voxel keeps the mean of its points' ``frame`` (``frames``).
        """
        points = np.ascontiguousarray(points, dtype=np.float64)
        self._reserve(len(points))
        if _switch.ENABLED:
            added = kernels.insert(self._s, points, covariances, frame)
        else:
            added = insert_numpy(self._s, points, covariances, frame)
        self._refresh()
        return added

    def spreads(self, voxels: np.ndarray) -> np.ndarray:
        """Return the (K, 3, 3) covariance of each voxel's own points."""
        s = self._s
        v = np.asarray(voxels)
        n = np.maximum(s.count[v], 1).astype(float)
        off = s.s1[v] / n[:, None]
        return _from_upper(s.s2[v]) / n[:, None, None] - \
            off[:, :, None] * off[:, None, :]

    def frames(self, voxels: np.ndarray) -> np.ndarray:
        """Return each voxel's mean frame, rounded: whose pose it carries."""
        return np.rint(self._s.cells[np.asarray(voxels), 7]).astype(np.int64)

    def oldest(self) -> int:
        """Return the earliest mean frame of a live voxel."""
        s = self._s
        live = s.alive[:s.nused]
        return int(np.rint(s.cells[:s.nused, 7][live].min())) \
            if live.any() else 0

    def remove_far(self, origin: np.ndarray) -> int:
        """Drop the voxels farther than radius from origin; return how many."""
        origin = np.asarray(origin, dtype=np.float64)
        if _switch.ENABLED:
            removed = kernels.remove_far(self._s, origin, self.radius)
        else:
            removed = remove_far_numpy(self._s, origin, self.radius)
        if removed:
            s = self._s
            s.valid[~s.alive] = False
            self._rebuild()
        return removed

    def nearest(self, queries: np.ndarray, max_distance: float,
                cache=None, rows=None):
        """
        Return (voxel (Q,) or -1, squared distance (Q,)) of each query.

        The voxel is the valid one with the nearest mean within
        max_distance, among the voxels the query's ball touches (its cell
        and at most one more each way; two for far distances).
        ``cache`` (map_nearest.SearchCache) and ``rows`` (the queries'
        numbers in it): answered from earlier look-ups where that is exact
        (the map must not have changed since).
        """
        if _switch.ENABLED:
            return map_nearest.nearest(self._s, queries, max_distance,
                                       cache, rows)
        return nearest_numpy(self._s, queries, max_distance)

    @property
    def means(self) -> np.ndarray:
        """Return the voxels' (V, 3) mean points, dead voxels' rows included."""
        return self._s.mean

    @property
    def covariances(self) -> np.ndarray:
        """Return the (V, 3, 3) pair covariances of the voxels."""
        return self._s.pair

    def gaussians(self):
        """Return (means (K, 3), pair covariances (K, 3, 3)) of valid voxels."""
        s = self._s
        idx = np.flatnonzero(s.valid[:s.nused])
        return s.mean[idx], s.pair[idx]

    def _refresh(self) -> None:
        """Recompute mean and pair covariance of the voxels that changed."""
        s = self._s
        idx = np.flatnonzero(s.dirty[:s.nused])
        if not len(idx):
            return
        s.dirty[idx] = False
        n = s.count[idx].astype(float)
        off = s.s1[idx] / n[:, None]
        s.mean[idx] = s.cells[idx, :3] * s.voxel + off
        spread = self.spreads(idx)
        meas = _from_upper(s.s3[idx]) / (n * n)[:, None, None]
        s.pair[idx] = pair_shapes_from(spread, s.voxel ** 2 / 12.0) + meas
        s.valid[idx] = s.count[idx] >= MIN_POINTS
        s.cells[idx, 3] = s.valid[idx]
        s.cells[idx, 4:7] = s.mean[idx]


# --- numpy twins of the kernels ----------------------------------------

def _lookup(s: _State, keys: np.ndarray) -> np.ndarray:
    """Return the live voxel of each key (K, 3), or -1 (sorted search)."""
    live = np.flatnonzero(s.alive[:s.nused])
    if not len(live):
        return np.full(len(keys), -1, np.int64)
    packed = _pack(s.cells[live, :3].astype(np.int64))
    order = np.argsort(packed)
    want = _pack(keys)
    pos = np.clip(np.searchsorted(packed[order], want), 0, len(live) - 1)
    hit = packed[order][pos] == want
    return np.where(hit, live[order][pos], -1)


def _pack(keys: np.ndarray) -> np.ndarray:
    k = (keys + (1 << 20)).astype(np.int64)
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


def insert_numpy(s: _State, points, covs, frame=0) -> int:
    """Twin of kernels.insert (one point at a time, in order)."""
    keys = np.floor(points / s.voxel).astype(np.int64)
    added = 0
    for i in range(len(points)):
        g = int(_lookup(s, keys[i:i + 1])[0])
        if g < 0:
            if s.nfree > 0:
                s.nfree -= 1
                g = int(s.free[s.nfree])
            else:
                g = s.nused
                s.nused += 1
            s.cells[g, :3] = keys[i]
            s.cells[g, 3] = 0.0
            s.cells[g, 7] = frame
            s.count[g] = 0
            s.s1[g] = s.s2[g] = s.s3[g] = 0.0
            s.alive[g] = True
        if s.count[g] >= s.capacity:
            continue
        s.cells[g, 7] = (s.cells[g, 7] * s.count[g] + frame) / (s.count[g]
                                                                + 1)
        d = points[i] - keys[i] * s.voxel
        s.s1[g] += d
        s.s2[g] += [d[a] * d[b] for a, b in _UPPER]
        s.s3[g] += [covs[i][a, b] for a, b in _UPPER]
        s.count[g] += 1
        s.dirty[g] = True
        added += 1
    return added


def remove_far_numpy(s: _State, origin, radius) -> int:
    """Twin of kernels.remove_far."""
    live = np.flatnonzero(s.alive[:s.nused])
    n = np.maximum(s.count[live], 1)[:, None]
    mean = s.cells[live, :3] * s.voxel + s.s1[live] / n
    far = live[np.sum((mean - origin) ** 2, axis=1) > radius ** 2]
    s.alive[far] = False
    s.cells[far, 3] = 0.0
    s.free[s.nfree:s.nfree + len(far)] = far
    s.nfree += len(far)
    return len(far)


def nearest_numpy(s: _State, queries, max_distance):
    """Twin of map_nearest.nearest (the neighbours of its reach, clipped)."""
    queries = np.asarray(queries, dtype=np.float64)
    q = len(queries)
    best = np.full(q, -1, np.int64)
    best_d2 = np.full(q, np.inf)
    if not q:
        return best, best_d2
    cell = np.floor(queries / s.voxel).astype(np.int64)
    r = map_nearest.reach(max_distance, s.voxel)
    lo = np.maximum(np.floor((queries - max_distance) / s.voxel), cell - r)
    hi = np.minimum(np.floor((queries + max_distance) / s.voxel), cell + r)
    limit = max_distance ** 2
    steps = np.arange(-r, r + 1)
    for off in np.stack(np.meshgrid(steps, steps, steps, indexing="ij"),
                        -1).reshape(-1, 3):
        k = cell + off
        inside = np.all((k >= lo) & (k <= hi), axis=1)
        g = _lookup(s, k)
        ok = inside & (g >= 0)
        ok[ok] = s.valid[g[ok]]
        d2 = np.full(q, np.inf)
        d2[ok] = np.sum((s.mean[g[ok]] - queries[ok]) ** 2, axis=1)
        better = ok & (d2 <= limit) & (d2 < best_d2)
        best[better] = g[better]
        best_d2[better] = d2[better]
    return best, best_d2
