"""
Compiled kernels of the input checks (numba), each with a numpy twin.

* ``covariance_status``: finite, symmetric, PSD per matrix; twin:
  ``checks._check_block``.
* ``coincide``: whether the points an index array picks are all one point
  (rotation and scale are then undefined); twin: a comparison of the
  gathered points with the first.

As in kernels.py: cached on disk, warmed by ``warm_up()``.
"""

import numpy as np

from lie_registration.estimation.kernels import _c, _ci, jit


@jit
def _covariance_status(flat, rtol, psd_rtol, block):
    tiny = np.finfo(np.float64).tiny
    n = flat.shape[0]
    for start in range(0, n, block):
        stop = min(n, start + block)
        for p in range(start, stop):            # the twin's order of tests
            for k in range(9):
                if not np.isfinite(flat[p, k]):
                    return p, 1
        for p in range(start, stop):
            scale = abs(flat[p, 0]) + abs(flat[p, 4]) + abs(flat[p, 8]) + tiny
            asym = max(max(abs(flat[p, 1] - flat[p, 3]),
                           abs(flat[p, 2] - flat[p, 6])),
                       abs(flat[p, 5] - flat[p, 7]))
            if asym > rtol * scale:
                return p, 2
        for p in range(start, stop):
            xx, xy, xz = flat[p, 0], flat[p, 1], flat[p, 2]
            yy, yz, zz = flat[p, 4], flat[p, 5], flat[p, 8]
            tr = max(xx + yy + zz, 0.0)
            tol = psd_rtol * tr
            tol2 = tol * tr
            det = (xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz)
                   + xz * (xy * yz - yy * xz))
            if not (xx >= -tol and yy >= -tol and zz >= -tol
                    and xx * yy - xy * xy >= -tol2
                    and xx * zz - xz * xz >= -tol2
                    and yy * zz - yz * yz >= -tol2 and det >= -tol2 * tr):
                return p, 3
    return -1, 0


# What covariance_status found at its index.
COVARIANCE_FAULTS = ("", "finite", "symmetric", "psd")


def covariance_status(flat, rtol, psd_rtol, block=8192):
    """
    Return ``(index, fault)`` of the first (N, 9) row that is not a covariance.

    ``fault`` is "finite", "symmetric" or "psd": the tests of
    checks._check_block, its numpy twin, with the same tolerances and in
    the same order (per block of ``block`` rows: finiteness of every row,
    then symmetry, then the principal minors); ``(-1, "")`` when every row
    passes.
    """
    i, code = _covariance_status(_c(flat), float(rtol), float(psd_rtol),
                                 int(block))
    return int(i), COVARIANCE_FAULTS[code]


@jit
def _coincide(points, index):
    i0 = index[0]
    x, y, z = points[i0, 0], points[i0, 1], points[i0, 2]
    for p in range(index.shape[0]):
        i = index[p]
        if points[i, 0] != x or points[i, 1] != y or points[i, 2] != z:
            return False
    return True


def coincide(points, index) -> bool:
    """Return whether ``points[index]`` (a non-empty index) are all equal."""
    return bool(_coincide(_c(points), _ci(index)))


def warm_up() -> None:
    """Compile (or load from the disk cache) every kernel."""
    covs = np.tile(np.eye(3), (4, 1, 1))
    covariance_status(covs.reshape(4, 9), 1e-9, 1e-6)
    coincide(np.zeros((4, 3)), np.arange(4))
