"""
Compiled kernels of the registration (numba), each with a numpy twin.

* ``nearest_among``: the nearest of each query's cached candidates and
  whether the cache proves it the nearest of the whole cloud (the
  association's candidate cache, association.py); twin:
  ``nearest_among_numpy``.
* ``surface_positions``: voxel centroids moved onto the surface they
  sample (surface.py); twin: ``surface.surface_positions_numpy``.

As in estimation/kernels.py: cached on disk, ``warm_up()`` compiles or
loads them, ``LIE_REGISTRATION_KERNELS=numpy`` selects the twins (one
switch for the package).
"""

import math
import time

import numpy as np

from lie_registration.clouds.shape_kernels import (_eigenvalues3,
                                                   _smallest_eigenvector)
from lie_registration.estimation import kernels as _estimation_kernels
from lie_registration.estimation.kernels import _c, _ci, jit


def enabled() -> bool:
    """Return whether the compiled kernels run (one switch for the package)."""
    return _estimation_kernels.ENABLED


@jit
def _nearest_among(queries, base, candidates, reach, reference, max_d):
    n, k = candidates.shape
    idx = np.empty(n, dtype=np.int64)
    d2 = np.empty(n)
    ok = np.empty(n, dtype=np.bool_)
    for i in range(n):
        qx, qy, qz = queries[i, 0], queries[i, 1], queries[i, 2]
        best = np.inf
        arg = candidates[i, 0]
        for c in range(k):
            j = candidates[i, c]
            dx = reference[j, 0] - qx
            dy = reference[j, 1] - qy
            dz = reference[j, 2] - qz
            dd = dx * dx + dy * dy + dz * dz
            if dd < best:
                best = dd
                arg = j
        mx = qx - base[i, 0]
        my = qy - base[i, 1]
        mz = qz - base[i, 2]
        margin = reach[i] - math.sqrt(mx * mx + my * my + mz * mz)
        dist = math.sqrt(best)
        ok[i] = dist <= margin or (dist > max_d and margin > max_d)
        idx[i] = arg
        d2[i] = best
    return idx, d2, ok


def nearest_among(queries, base, candidates, reach, reference,
                  max_distance: float):
    """
    Return (index (Q,), squared distance (Q,), proven (Q,) bool).

    Query i was last looked up at ``base[i]``, where its K nearest points
    of ``reference`` were ``candidates[i]`` and the K-th of them lay at
    ``reach[i]``.  Having moved by delta to ``queries[i]``, it is at least
    ``reach - delta`` from every point that is not a candidate, so the
    nearest candidate, at distance d, is the nearest point of the whole
    reference when ``d <= reach - delta``; and no point lies within
    ``max_distance`` when both d and ``reach - delta`` exceed it (then the
    index and distance are those of the nearest candidate, and the caller
    only needs to know the query has no partner).  ``proven`` is false
    where neither holds (or the base is NaN: never looked up).
    """
    return _nearest_among(_c(queries), _c(base), _ci(candidates), _c(reach),
                          _c(reference), float(max_distance))


def nearest_among_numpy(queries, base, candidates, reach, reference,
                        max_distance: float):
    """Numpy twin of ``nearest_among``."""
    diff = reference[candidates] - queries[:, None, :]
    dd = np.einsum("qkc,qkc->qk", diff, diff)
    best = np.argmin(dd, axis=1)
    rows = np.arange(len(queries))
    d2 = dd[rows, best]
    with np.errstate(invalid="ignore"):
        margin = reach - np.linalg.norm(queries - base, axis=1)
        dist = np.sqrt(d2)
        ok = (dist <= margin) | ((dist > max_distance)
                                 & (margin > max_distance))
    return candidates[rows, best].astype(np.int64), d2, ok


@jit
def _surface_positions(points, covs, nbr, d2, r2, min_count, line_ratio,
                       crease, floor2):
    n, k = nbr.shape
    moved = points.copy()
    out = covs.copy()
    shell = np.zeros(n, dtype=np.bool_)
    scatter = np.empty((3, 3))
    for i in range(n):
        cnt = 0
        mx = my = mz = 0.0
        for c in range(k):
            if d2[i, c] <= r2:
                j = nbr[i, c]
                mx += points[j, 0]
                my += points[j, 1]
                mz += points[j, 2]
                cnt += 1
        if cnt < min_count:
            continue
        mx /= cnt
        my /= cnt
        mz /= cnt
        scatter[:, :] = 0.0
        for c in range(k):
            if d2[i, c] <= r2:
                j = nbr[i, c]
                dx = points[j, 0] - mx
                dy = points[j, 1] - my
                dz = points[j, 2] - mz
                scatter[0, 0] += dx * dx
                scatter[0, 1] += dx * dy
                scatter[0, 2] += dx * dz
                scatter[1, 1] += dy * dy
                scatter[1, 2] += dy * dz
                scatter[2, 2] += dz * dz
        scatter[1, 0] = scatter[0, 1]
        scatter[2, 0] = scatter[0, 2]
        scatter[2, 1] = scatter[1, 2]
        for a in range(3):
            for b in range(3):
                scatter[a, b] /= cnt
        l0, l1, l2 = _eigenvalues3(scatter)
        if l1 < line_ratio * l2:
            continue
        nrm, _ = _smallest_eigenvector(scatter)
        wsum = 0.0
        woff = 0.0
        vsum = 0.0
        for c in range(k):
            if d2[i, c] <= r2:
                j = nbr[i, c]
                var = 0.0
                for a in range(3):
                    for b in range(3):
                        var += nrm[a] * covs[j, a, b] * nrm[b]
                var = max(var, 1e-300)
                off = ((points[j, 0] - points[i, 0]) * nrm[0]
                       + (points[j, 1] - points[i, 1]) * nrm[1]
                       + (points[j, 2] - points[i, 2]) * nrm[2])
                wsum += 1.0 / var
                woff += off / var
                vsum += var
        if l0 > crease * (vsum / cnt + floor2):
            continue
        shell[i] = True
        delta = woff / wsum
        for a in range(3):
            moved[i, a] = points[i, a] + delta * nrm[a]
        # (I - n n^T) V (I - n n^T) + n n^T / sum w
        vn = np.empty(3)
        for a in range(3):
            vn[a] = (covs[i, a, 0] * nrm[0] + covs[i, a, 1] * nrm[1]
                     + covs[i, a, 2] * nrm[2])
        nvn = vn[0] * nrm[0] + vn[1] * nrm[1] + vn[2] * nrm[2]
        for a in range(3):
            for b in range(3):
                out[i, a, b] = (covs[i, a, b] - nrm[a] * vn[b]
                                - vn[a] * nrm[b]
                                + nrm[a] * nrm[b] * (nvn + 1.0 / wsum))
    return moved, out, shell


def surface_positions(points, covariances, neighbours, d2, radius2: float,
                      min_count: int, line_ratio: float, crease: float,
                      floor2: float):
    """
    Return (moved points, covariances, moved mask): surface.py's step.

    ``neighbours`` / ``d2`` (N, K): each point's K nearest (itself first)
    and their squared distances; the neighbourhood is those within
    ``radius2``.  Twin: ``surface.surface_positions_numpy``.
    """
    return _surface_positions(
        _c(points), _c(covariances), _ci(neighbours), _c(d2),
        float(radius2), int(min_count), float(line_ratio), float(crease),
        float(floor2))


def warm_up() -> float:
    """Compile (or load from the disk cache) every kernel; return seconds."""
    t0 = time.perf_counter()
    pts = np.random.default_rng(0).normal(size=(8, 3))
    cand = np.tile(np.arange(4), (8, 1))
    nearest_among(pts, pts, cand, np.ones(8), pts, 1.0)
    covs = np.broadcast_to(np.eye(3), (8, 3, 3))
    surface_positions(pts, covs, cand, np.zeros((8, 4)), 1.0, 3, 0.05, 4.0,
                      0.0)
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"registration kernels ready in {warm_up():.2f} s")
