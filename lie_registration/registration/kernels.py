"""
Compiled kernels of the registration (numba), each with a numpy twin.

* ``nearest_among``: the nearest of each query's cached candidates and
  whether the cache proves it the nearest of the whole cloud (the
  association's candidate cache, association.py), the queries mapped by
  an affine map on the way (a similarity or its inverse); twin:
  ``nearest_among_numpy``.
* ``pool_pairs``: the forward and reverse nearest neighbours within their
  distances, pooled, mutual pairs once (association.SymmetricAssociator);
  twin: ``pool_pairs_numpy``.
* ``residual_sum``: the sum of squared pair distances under a similarity
  (the pair distance's rule, loop.py); twin: ``residual_sum_numpy``.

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
def _nearest_among(points, rows, a, b, base, candidates, reach, reference,
                   max_d):
    n = rows.shape[0]
    k = candidates.shape[1]
    idx = np.empty(n, dtype=np.int64)
    d2 = np.empty(n)
    ok = np.empty(n, dtype=np.bool_)
    pos = np.empty((n, 3))
    a00, a01, a02 = a[0, 0], a[0, 1], a[0, 2]
    a10, a11, a12 = a[1, 0], a[1, 1], a[1, 2]
    a20, a21, a22 = a[2, 0], a[2, 1], a[2, 2]
    b0, b1, b2 = b[0], b[1], b[2]
    for q in range(n):
        i = rows[q]
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        qx = a00 * x + a01 * y + a02 * z + b0
        qy = a10 * x + a11 * y + a12 * z + b1
        qz = a20 * x + a21 * y + a22 * z + b2
        pos[q, 0] = qx
        pos[q, 1] = qy
        pos[q, 2] = qz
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
        ok[q] = dist <= margin or (dist > max_d and margin > max_d)
        idx[q] = arg
        d2[q] = best
    return idx, d2, ok, pos


def nearest_among(points, rows, a, b, base, candidates, reach, reference,
                  max_distance: float):
    """
    Return (index (Q,), squared distance (Q,), proven (Q,) bool, (Q, 3)).

    Query q is ``a @ points[rows[q]] + b`` (its position, the last array).
    Its row i = rows[q] was last looked up at ``base[i]``, where its K
    nearest points of ``reference`` were ``candidates[i]``, every other
    point lying at least ``reach[i]`` away.  Having moved by delta, the
    query is at least ``reach - delta`` from every point that is not a
    candidate, so the nearest candidate, at distance d, is the nearest
    point of the whole reference when ``d <= reach - delta``; and no point
    lies within ``max_distance`` when both d and ``reach - delta`` exceed
    it (then the index and distance are those of the nearest candidate,
    and the caller only needs to know the query has no partner).
    ``proven`` is false where neither holds (or the base is NaN: never
    looked up).
    """
    return _nearest_among(_c(points), _ci(rows), _c(a), _c(b), _c(base),
                          _ci(candidates), _c(reach), _c(reference),
                          float(max_distance))


def nearest_among_numpy(points, rows, a, b, base, candidates, reach,
                        reference, max_distance: float):
    """Numpy twin of ``nearest_among``."""
    queries = points[rows] @ a.T + b
    cand = candidates[rows]
    diff = reference[cand] - queries[:, None, :]
    dd = np.einsum("qkc,qkc->qk", diff, diff)
    best = np.argmin(dd, axis=1)
    q = np.arange(len(queries))
    d2 = dd[q, best]
    with np.errstate(invalid="ignore"):
        margin = reach[rows] - np.linalg.norm(queries - base[rows], axis=1)
        dist = np.sqrt(d2)
        ok = (dist <= margin) | ((dist > max_distance)
                                 & (margin > max_distance))
    return cand[q, best].astype(np.int64), d2, ok, queries


@jit
def _pool_pairs(f_rows, f_idx, f_d2, f_max2, r_rows, r_idx, r_d2, r_max2,
                n_source):
    partner = np.full(n_source, -1, dtype=np.int64)
    total = f_rows.shape[0] + r_rows.shape[0]
    si = np.empty(total, dtype=np.int64)
    ti = np.empty(total, dtype=np.int64)
    m = 0
    for q in range(f_rows.shape[0]):
        if f_d2[q] <= f_max2:
            si[m] = f_rows[q]
            ti[m] = f_idx[q]
            partner[f_rows[q]] = f_idx[q]
            m += 1
    for q in range(r_rows.shape[0]):
        if r_d2[q] <= r_max2 and partner[r_idx[q]] != r_rows[q]:
            si[m] = r_idx[q]
            ti[m] = r_rows[q]
            m += 1
    return si[:m], ti[:m]


def pool_pairs(forward, reverse, n_source: int):
    """
    Return (source, target) indices of the pooled two-way pairs.

    ``forward`` = (rows, nearest, d2, max2): source rows, the nearest
    target point of each and its squared distance, kept where d2 <= max2;
    ``reverse`` likewise for target rows and their nearest source points.
    The forward pairs come first, then the reverse ones that are not
    already among them (mutual nearest neighbours appear once).
    """
    (fr, fi, fd, fm), (rr, ri, rd, rm) = forward, reverse
    return _pool_pairs(_ci(fr), _ci(fi), _c(fd), float(fm), _ci(rr),
                       _ci(ri), _c(rd), float(rm), int(n_source))


def pool_pairs_numpy(forward, reverse, n_source: int):
    """Numpy twin of ``pool_pairs``."""
    (fr, fi, fd, fm), (rr, ri, rd, rm) = forward, reverse
    f = fd <= fm
    src_fwd, tgt_fwd = fr[f], fi[f]
    partner = np.full(n_source, -1, dtype=np.int64)
    partner[src_fwd] = tgt_fwd
    r = rd <= rm
    rev_src, rev_tgt = ri[r], rr[r]
    new = partner[rev_src] != rev_tgt
    return (np.concatenate([src_fwd, rev_src[new]]),
            np.concatenate([tgt_fwd, rev_tgt[new]]))


@jit
def _residual_sum(src, tgt, si, ti, a, b):
    a00, a01, a02 = a[0, 0], a[0, 1], a[0, 2]
    a10, a11, a12 = a[1, 0], a[1, 1], a[1, 2]
    a20, a21, a22 = a[2, 0], a[2, 1], a[2, 2]
    total = 0.0
    for p in range(si.shape[0]):
        i = si[p]
        k = ti[p]
        x, y, z = src[i, 0], src[i, 1], src[i, 2]
        e0 = tgt[k, 0] - (a00 * x + a01 * y + a02 * z + b[0])
        e1 = tgt[k, 1] - (a10 * x + a11 * y + a12 * z + b[1])
        e2 = tgt[k, 2] - (a20 * x + a21 * y + a22 * z + b[2])
        total += e0 * e0 + e1 * e1 + e2 * e2
    return total


def residual_sum(src, tgt, si, ti, a, b) -> float:
    """Return sum_a |tgt[ti[a]] - (A src[si[a]] + b)|^2."""
    return float(_residual_sum(_c(src), _c(tgt), _ci(si), _ci(ti), _c(a),
                               _c(b)))


def residual_sum_numpy(src, tgt, si, ti, a, b) -> float:
    """Numpy twin of ``residual_sum``."""
    e = tgt[ti] - (src[si] @ a.T + b)
    return float(np.einsum("ij,ij->", e, e))


def warm_up() -> float:
    """Compile (or load from the disk cache) every kernel; return seconds."""
    t0 = time.perf_counter()
    pts = np.random.default_rng(0).normal(size=(8, 3))
    cand = np.tile(np.arange(4), (8, 1))
    rows, a, b = np.arange(8), np.eye(3), np.zeros(3)
    idx, d2, _, _ = nearest_among(pts, rows, a, b, pts, cand, np.ones(8),
                                  pts, 1.0)
    pool_pairs((rows, idx, d2, 1.0), (rows, idx, d2, 1.0), 8)
    residual_sum(pts, pts, rows, idx, a, b)
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"registration kernels ready in {warm_up():.2f} s")
