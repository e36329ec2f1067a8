"""
Compiled kernels of the registration (numba), each with a numpy twin.

* ``nearest_among``: the nearest of each query's cached candidates and
  whether the cache proves it the nearest of the whole cloud (the
  association's candidate cache, association.py); twin:
  ``nearest_among_numpy``.

As in estimation/kernels.py: cached on disk, ``warm_up()`` compiles or
loads them, ``LIE_REGISTRATION_KERNELS=numpy`` selects the twins (one
switch for the package).
"""

import math
import time

import numpy as np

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


def warm_up() -> float:
    """Compile (or load from the disk cache) every kernel; return seconds."""
    t0 = time.perf_counter()
    pts = np.random.default_rng(0).normal(size=(8, 3))
    cand = np.tile(np.arange(4), (8, 1))
    nearest_among(pts, pts, cand, np.ones(8), pts, 1.0)
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"registration kernels ready in {warm_up():.2f} s")
