"""
Compiled kernels of a point's neighbourhood shape (numba), each with a twin.

* ``neighbourhood_covariances``: the covariance of each point's
  k-neighbourhood (given as indices from a KD-tree); twin:
  ``covariance.neighbourhood_covariances_numpy``.
* ``neighbourhood_normals``: the same covariance and the unit eigenvector of
  its smallest eigenvalue (closed form, as ``estimation.sym3.smallest_eigenvector``)
  with the trace; twin: those two numpy functions in turn.
  ``plane_covariances``: GICP's plane form from the normals; twin:
  ``covariance.plane_covariances_numpy``.
* ``pair_shapes``: the pipeline's pair model (the plane or, for a line, a
  ball, sized by the local sampling); twin:
  ``registration.correspondence.pair_shapes_numpy``.

They replace (k, 3, 3) temporaries per point.  As in estimation/kernels.py:
cached on disk, ``warm_up()`` compiles or loads them,
``LIE_REGISTRATION_KERNELS=numpy`` selects the twins (clouds.kernels
.enabled).
"""

import math
import time

import numpy as np

from lie_registration.estimation.kernels import _c, _ci, jit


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
def _cross(a0, a1, a2, b0, b1, b2):
    """Return the cross product of (a0, a1, a2) and (b0, b1, b2)."""
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@jit
def _smallest_vector(a, smallest):
    """
    Return (x, y, z): the unit eigenvector of the eigenvalue ``smallest``.

    The largest of the cross products of two rows of ``a - smallest I``
    (scalars only: no array is allocated per matrix).
    """
    m00 = a[0, 0] - smallest
    m11 = a[1, 1] - smallest
    m22 = a[2, 2] - smallest
    m01, m02, m12 = a[0, 1], a[0, 2], a[1, 2]
    m10, m20, m21 = a[1, 0], a[2, 0], a[2, 1]
    # Rows (0, 1), (0, 2), (1, 2) in turn; the first largest is kept.
    x, y, z = _cross(m00, m01, m02, m10, m11, m12)
    best = math.sqrt(x * x + y * y + z * z)
    for cx, cy, cz in (_cross(m00, m01, m02, m20, m21, m22),
                       _cross(m10, m11, m12, m20, m21, m22)):
        size = math.sqrt(cx * cx + cy * cy + cz * cz)
        if size > best:
            best, x, y, z = size, cx, cy, cz
    scale = max(abs(m00), abs(m01), abs(m02), abs(m10), abs(m11), abs(m12),
                abs(m20), abs(m21), abs(m22))
    if not best > 1e-10 * max(scale, 1e-300) ** 2:
        # rank(C - lambda I) <= 1: orthogonal to its dominant row.
        r0, r1, r2 = m00, m01, m02
        norm = math.sqrt(m00 ** 2 + m01 ** 2 + m02 ** 2)
        size = math.sqrt(m10 ** 2 + m11 ** 2 + m12 ** 2)
        if size > norm:
            norm, r0, r1, r2 = size, m10, m11, m12
        size = math.sqrt(m20 ** 2 + m21 ** 2 + m22 ** 2)
        if size > norm:
            norm, r0, r1, r2 = size, m20, m21, m22
        if abs(r0) < 0.9:                   # row x (1, 0, 0)
            x, y, z = 0.0, r2, -r1
        else:                               # row x (0, 1, 0)
            x, y, z = -r2, 0.0, r0
        if not math.sqrt(x * x + y * y + z * z) > 0:
            x, y, z = 0.0, 0.0, 1.0
    size = math.sqrt(x * x + y * y + z * z)
    return x / size, y / size, z / size


@jit
def _neighbourhood_normals(points, nbr):
    covs = _neighbourhood_covariances(points, nbr)
    n = covs.shape[0]
    normals = np.empty((n, 3))
    traces = np.empty(n)
    for i in range(n):
        smallest, _, _, q = _eigen_mean3(covs[i])
        normals[i, 0], normals[i, 1], normals[i, 2] = _smallest_vector(
            covs[i], smallest)
        traces[i] = 3.0 * q
    return normals, traces


def neighbourhood_normals(points, neighbours):
    """
    Return (unit normal (N, 3), trace (N,)) of each point's neighbourhood.

    The normal is the eigenvector of the smallest eigenvalue of the
    neighbourhood covariance (``neighbourhood_covariances``), by the closed
    form of ``estimation.sym3.smallest_eigenvector``; the trace is the total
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
    smallest, middle, largest, _ = _eigen_mean3(a)
    return smallest, middle, largest


@jit
def _eigen_mean3(a):
    """Return ``_eigenvalues3(a)`` and their mean q (the trace is 3 q)."""
    q, p, phi = _trig(a)
    largest = q + 2.0 * p * math.cos(phi)
    smallest = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    return smallest, 3.0 * q - largest - smallest, largest, q


@jit
def _pair_shapes(points, nbr, base2, line_ratio, eps, planes):
    covs = _neighbourhood_covariances(points, nbr)
    n = covs.shape[0]
    out = np.empty((n, 3, 3))
    m = n if planes else 0
    normals = np.zeros((m, 3))
    tilts = np.zeros((m, 3, 3))
    for i in range(n):
        c = covs[i]
        l0, l2, l1, q = _eigen_mean3(c)         # smallest, middle, largest
        sd2 = max(base2, l1)
        if l2 < line_ratio * l1:
            for a in range(3):
                for b in range(3):
                    out[i, a, b] = sd2 if a == b else 0.0
            continue
        x, y, z = _smallest_vector(c, l0)
        w = 1.0 - eps
        out[i, 0, 0] = (1.0 - w * x * x) * sd2
        out[i, 1, 1] = (1.0 - w * y * y) * sd2
        out[i, 2, 2] = (1.0 - w * z * z) * sd2
        out[i, 0, 1] = (0.0 - w * x * y) * sd2
        out[i, 1, 0] = (0.0 - w * y * x) * sd2
        out[i, 0, 2] = (0.0 - w * x * z) * sd2
        out[i, 2, 0] = (0.0 - w * z * x) * sd2
        out[i, 1, 2] = (0.0 - w * y * z) * sd2
        out[i, 2, 1] = (0.0 - w * z * y) * sd2
        if planes and q > 0.0:
            _plane_tilt(c, l0, x, y, z, 3.0 * q, float(nbr.shape[1]),
                        normals, tilts, i)
    return out, normals, tilts


def pair_shapes(points, neighbours, base2: float, line_ratio: float,
                eps: float, planes: bool = False):
    """
    Return the pair model's covariances (registration/correspondence.py).

    From each point's neighbourhood covariance (eigenvalues l3 <= l2 <=
    l1, closed form): ``max(base2, l1) (I - (1 - eps) n n^T)`` with n the
    normal, or ``max(base2, l1) I`` where ``l2 < line_ratio l1`` (a line);
    twin: ``correspondence.pair_shapes_numpy``.  ``planes``: return
    (covariances, (normals, tilt covariances)) of the fitted planes from
    the same eigenvalues (``_plane_tilt``; twin:
    ``correspondence.plane_tilts_numpy``).
    """
    out, normals, tilts = _pair_shapes(_c(points), _ci(neighbours),
                                       float(base2), float(line_ratio),
                                       float(eps), bool(planes))
    return (out, (normals, tilts)) if planes else out


@jit
def _plane_tilt(c, l0, vx, vy, vz, trace, k, normals, tilts, i):
    """
    Write plane i's normal and the covariance of its tilt.

    The normal ``(vx, vy, vz)`` signed so that its largest component is
    positive, and ``l0 S^+ / k``: l0 the smallest eigenvalue of the
    covariance ``c`` of the k points, S^+ the inverse of its in-plane part
    (registration/sampling_terms.py, 2.).
    """
    big = vx
    if abs(vy) > abs(big):
        big = vy
    if abs(vz) > abs(big):
        big = vz
    sign = 1.0 if big >= 0.0 else -1.0
    x, y, z = sign * vx, sign * vy, sign * vz
    normals[i, 0], normals[i, 1], normals[i, 2] = x, y, z
    # (C + (tr - l0) n n^T)^-1 - n n^T / tr: the in-plane inverse.
    lift = trace - l0
    a00 = c[0, 0] + lift * x * x
    a01 = c[0, 1] + lift * x * y
    a02 = c[0, 2] + lift * x * z
    a11 = c[1, 1] + lift * y * y
    a12 = c[1, 2] + lift * y * z
    a22 = c[2, 2] + lift * z * z
    i00 = a11 * a22 - a12 * a12
    i01 = a02 * a12 - a01 * a22
    i02 = a01 * a12 - a02 * a11
    det = a00 * i00 + a01 * i01 + a02 * i02
    f = max(l0, 0.0) / k
    g = f / det
    h = f / trace
    tilts[i, 0, 0] = g * i00 - h * x * x
    tilts[i, 1, 1] = g * (a00 * a22 - a02 * a02) - h * y * y
    tilts[i, 2, 2] = g * (a00 * a11 - a01 * a01) - h * z * z
    tilts[i, 0, 1] = tilts[i, 1, 0] = g * i01 - h * x * y
    tilts[i, 0, 2] = tilts[i, 2, 0] = g * i02 - h * x * z
    tilts[i, 1, 2] = tilts[i, 2, 1] = g * (a01 * a02 - a00 * a12) - h * y * z


def warm_up() -> float:
    """Compile (or load from the disk cache) every kernel; return seconds."""
    t0 = time.perf_counter()
    pts = np.random.default_rng(0).normal(size=(8, 3))
    nbr = np.tile(np.arange(4), (8, 1))
    neighbourhood_covariances(pts, nbr)
    normal, _ = neighbourhood_normals(pts, nbr)
    plane_covariances(normal, np.zeros(8, dtype=bool), 1e-3, 1.0)
    pair_shapes(pts, nbr, 0.01, 0.05, 1e-3)
    pair_shapes(pts, nbr, 0.01, 0.05, 1e-3, True)
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"shape kernels ready in {warm_up():.2f} s")
