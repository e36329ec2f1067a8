"""
Compiled kernel of surface.py (numba): voxel centroids moved onto the surface they sample.

Twin: ``surface.surface_positions_numpy``.  As in estimation/kernels.py: cached on
disk, ``warm_up()`` compiles or loads it, ``LIE_REGISTRATION_KERNELS=numpy`` selects
the twin (one switch for the package).
"""

import time

import numpy as np

from lie_registration.clouds.shape_kernels import (_cross, _eigenvalues3,
                                                   _smallest_vector)
from lie_registration.estimation.kernels import _c, _ci, jit


@jit
def _normals(points, nbr, d2, r2, min_count, line_ratio):
    """Per point: the neighbourhood's normal, its spread, known, a plane."""
    n, k = nbr.shape
    normals = np.zeros((n, 3))
    spread = np.zeros(n)
    known = np.zeros(n, dtype=np.bool_)     # MIN_NEIGHBOURS or more
    plane = np.zeros(n, dtype=np.bool_)     # known and not a line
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
        normals[i, 0], normals[i, 1], normals[i, 2] = _smallest_vector(
            scatter, l0)
        spread[i] = l0
        known[i] = True
        plane[i] = l1 >= line_ratio * l2
    return normals, spread, known, plane


@jit
def _tangents(nrm, t1, t2):
    """Fill t1, t2: unit vectors completing the normal (tangent_basis)."""
    axis = 0
    for a in range(1, 3):
        if abs(nrm[a]) < abs(nrm[axis]):
            axis = a
    e0, e1 = (1.0 if axis == 0 else 0.0), (1.0 if axis == 1 else 0.0)
    t1[0], t1[1], t1[2] = _cross(nrm[0], nrm[1], nrm[2], e0, e1,
                                 1.0 - e0 - e1)
    size = max(np.sqrt(t1[0] ** 2 + t1[1] ** 2 + t1[2] ** 2), 1e-300)
    for a in range(3):
        t1[a] /= size
    t2[0], t2[1], t2[2] = _cross(nrm[0], nrm[1], nrm[2], t1[0], t1[1], t1[2])


@jit
def _surface_positions(points, covs, counts, nbr, d2, r2, min_count,
                       line_ratio, crease, floor2, coherent, min_quadric,
                       poorly_spread, ridge):
    n, k = nbr.shape
    normals, spread, known, plane = _normals(points, nbr, d2, r2,
                                             min_count, line_ratio)
    moved = points.copy()
    shell = np.zeros(n, dtype=np.bool_)
    scale = 1.0 / np.sqrt(r2)
    phi = np.empty(6)
    t1, t2 = np.empty(3), np.empty(3)
    normal_eq, rhs = np.empty((6, 6)), np.empty((6, 2))
    for i in range(n):
        if not plane[i]:
            continue
        nrm = normals[i]
        _tangents(nrm, t1, t2)
        normal_eq[:, :] = 0.0
        rhs[:, :] = 0.0
        wsum = 0.0
        woff = 0.0
        noise = 0.0
        cnt = 0
        agree = 0.0
        told = 0
        for c in range(k):
            if d2[i, c] <= r2:
                j = nbr[i, c]
                var = 0.0
                for a in range(3):
                    for b in range(3):
                        var += nrm[a] * covs[j, a, b] * nrm[b]
                var = max(var, 1e-300)
                off = u = v = 0.0
                for a in range(3):
                    rel = points[j, a] - points[i, a]
                    off += rel * nrm[a]
                    u += rel * t1[a]
                    v += rel * t2[a]
                u *= scale
                v *= scale
                phi[0], phi[1], phi[2] = 1.0, u, v
                phi[3], phi[4], phi[5] = u * u, u * v, v * v
                for a in range(6):
                    rhs[a, 0] += phi[a] * off / var
                    for b in range(6):
                        normal_eq[a, b] += phi[a] * phi[b] / var
                wsum += 1.0 / var
                woff += off / var
                noise += var * counts[j]
                cnt += 1
                if known[j]:
                    agree += abs(normals[j, 0] * nrm[0]
                                 + normals[j, 1] * nrm[1]
                                 + normals[j, 2] * nrm[2])
                    told += 1
        delta = woff / wsum
        if cnt >= min_quadric:
            load = ridge * normal_eq[0, 0]
            for a in range(6):
                normal_eq[a, a] += load
            rhs[0, 1] = 1.0
            sol = np.linalg.solve(normal_eq, rhs)
            if sol[0, 1] * wsum <= poorly_spread:
                delta = sol[0, 0]
        if (spread[i] > crease * (noise / cnt + floor2)
                and agree < coherent * told):
            own = 0.0
            for a in range(3):
                for b in range(3):
                    own += nrm[a] * covs[i, a, b] * nrm[b]
            reach = np.sqrt(max(own, 0.0) * counts[i])
            delta = min(max(delta, -reach), reach)
        else:
            shell[i] = True
        for a in range(3):
            moved[i, a] = points[i, a] + delta * nrm[a]
    return moved, shell


def surface_positions(points, covariances, counts, neighbours, d2,
                      radius2: float, min_count: int, line_ratio: float,
                      crease: float, floor2: float, coherent: float,
                      quadric=None):
    """
    Return (moved points, moved mask): surface.py's step.

    ``neighbours`` / ``d2`` (N, K): each point's K nearest (itself first)
    and their squared distances; the neighbourhood is those within
    ``radius2``.  ``quadric``: (fewest neighbours, poorly spread, ridge)
    of the quadric fit, None for the plane's mean offset alone.  Twin:
    ``surface.surface_positions_numpy``.
    """
    fewest, poorly, ridge = (quadric if quadric is not None
                             else (np.iinfo(np.int64).max, 0.0, 0.0))
    return _surface_positions(
        _c(points), _c(covariances), _c(counts), _ci(neighbours), _c(d2),
        float(radius2), int(min_count), float(line_ratio), float(crease),
        float(floor2), float(coherent), int(fewest), float(poorly),
        float(ridge))


def plane_spreads(points, neighbours, d2, radius2: float, min_count: int,
                  line_ratio: float) -> np.ndarray:
    """
    Return the smallest eigenvalue of each neighbourhood that is a plane.

    As ``_normals`` finds them (rows of ``neighbours`` / ``d2`` within
    ``radius2``, ``min_count`` points or more, not a line).  Twin:
    ``surface.plane_spreads_numpy``.
    """
    _, spread, _, plane = _normals(_c(points), _ci(neighbours), _c(d2),
                                   float(radius2), int(min_count),
                                   float(line_ratio))
    return spread[plane]


def warm_up() -> float:
    """Compile (or load from the disk cache) the kernel; return seconds."""
    t0 = time.perf_counter()
    pts = np.random.default_rng(0).normal(size=(8, 3))
    cand = np.tile(np.arange(4), (8, 1))
    covs = np.broadcast_to(np.eye(3), (8, 3, 3))
    surface_positions(pts, covs, np.ones(8), cand, np.zeros((8, 4)), 1.0, 3,
                      0.05, 4.0, 0.0, 0.95, (3, 20.0, 1e-12))
    plane_spreads(pts, cand, np.zeros((8, 4)), 1.0, 3, 0.05)
    return time.perf_counter() - t0
