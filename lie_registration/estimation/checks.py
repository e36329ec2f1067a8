"""
Input checks of the estimators: shapes, finiteness, covariances, models.

Every check raises ``EstimationInputError`` (a ValueError) whose message
names the argument, the shape or the value at fault; no ``assert``.
``check_covariances`` is shared with clouds/ and rosmsg/ (vectorized, in
cache-sized blocks), so a covariance is judged the same way everywhere.
"""

from typing import Dict, Optional, Tuple

import numpy as np

from lie_registration.errors import LieRegistrationError
from lie_registration.estimation import check_kernels, kernels
from lie_registration.estimation.sym3 import Covs, Points

MODELS: Dict[str, Tuple[int, ...]] = {
    "rotation": (0, 1, 2),
    "rigid": (0, 1, 2, 3, 4, 5),
    "similarity": (0, 1, 2, 3, 4, 5, 6),
}


class EstimationInputError(LieRegistrationError, ValueError):
    """Input to the estimator is malformed; the message names what is wrong."""


def as_points(x, name: str) -> Points:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as err:
        raise EstimationInputError(f"{name} is not numeric: {err}") from None
    if a.ndim != 2 or a.shape[1] != 3:
        raise EstimationInputError(
            f"{name} must have shape (N, 3), got {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        row = int(np.argwhere(bad)[0, 0])
        raise EstimationInputError(
            f"{name} has {int(bad.sum())} non-finite values (first in row "
            f"{row}: {a[row].tolist()})")
    return a


def as_covariances(v, n: int, name: str) -> Optional[Covs]:
    """
    Validate (N,3,3) or (3,3) covariances: finite, symmetric, PSD.

    None (the identity) stays None, so that the isotropic case takes the
    constant-weight path of _Problem.
    """
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError) as err:
        raise EstimationInputError(f"{name} is not numeric: {err}") from None
    if a.shape == (3, 3):
        a = np.broadcast_to(a, (n, 3, 3))
    if a.shape != (n, 3, 3):
        raise EstimationInputError(
            f"{name} must have shape ({n}, 3, 3) or (3, 3), got {a.shape}")
    check_covariances(a, name, error=EstimationInputError)
    return a


def check_covariances(a: Covs, name: str, error=ValueError,
                      rtol: float = 1e-9, psd_rtol: float = 1e-6) -> None:
    """
    Raise ``error`` unless every a[i] is finite, symmetric and PSD.

    Vectorized (in blocks that stay in cache): symmetry to ``rtol`` of the
    diagonal's size, and positive semi-definiteness by the principal minors,
    each allowed to be negative by ``psd_rtol`` times the matching power of
    the trace, which is float32 rounding of a singular (plane- or
    line-shaped) covariance.  The offending index and its eigenvalues go in
    the message.
    """
    a = np.asarray(a)
    n = a.shape[0]
    flat = a.reshape(n, 9)
    i, what = _first_fault(flat, rtol, psd_rtol)
    if i is not None:
        if what == "finite":
            raise error(f"{name}[{i}] has non-finite entries: "
                        f"{a[i].tolist()}")
        if what == "symmetric":
            asym = np.abs(a[i] - a[i].T).max()
            raise error(f"{name}[{i}] is not symmetric (|V - V^T| = "
                        f"{asym:.3g}): {a[i].tolist()}")
        eig = np.linalg.eigvalsh(a[i])
        raise error(f"{name}[{i}] is not positive semi-definite "
                    f"(eigenvalues {eig.tolist()})")


_CHECK_BLOCK = 8192


def _first_fault(flat: np.ndarray, rtol: float, psd_rtol: float):
    """
    Return (index, fault) of the first bad row, or (None, "").

    The compiled check_kernels.covariance_status when kernels are enabled,
    else
    its numpy twin: _check_block over blocks that stay in cache.
    """
    if kernels.ENABLED:
        i, what = check_kernels.covariance_status(flat, rtol, psd_rtol,
                                                  _CHECK_BLOCK)
        return (i, what) if i >= 0 else (None, "")
    for start in range(0, len(flat), _CHECK_BLOCK):
        bad, what = _check_block(flat[start:start + _CHECK_BLOCK], rtol,
                                 psd_rtol)
        if bad is not None:
            return start + bad, what
    return None, ""


def _check_block(flat: np.ndarray, rtol: float, psd_rtol: float):
    """Return (index, what failed) of the first bad row, or (None, "")."""
    # Component-major copy: row-wise reductions over (N, 9) are slow.
    comp = np.ascontiguousarray(flat.T)
    finite = np.isfinite(comp).all(axis=0)
    if not finite.all():
        return int(np.argmin(finite)), "finite"
    xx, xy, xz, yx, yy, yz, zx, zy, zz = comp
    scale = np.abs(xx) + np.abs(yy) + np.abs(zz) + np.finfo(float).tiny
    asym = np.maximum(np.maximum(np.abs(xy - yx), np.abs(xz - zx)),
                      np.abs(yz - zy))
    bad = asym > rtol * scale
    if bad.any():
        return int(np.argmax(bad)), "symmetric"
    tr = np.maximum(xx + yy + zz, 0.0)
    tol = psd_rtol * tr
    tol2 = tol * tr
    det = (xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz)
           + xz * (xy * yz - yy * xz))
    ok = ((xx >= -tol) & (yy >= -tol) & (zz >= -tol)
          & (xx * yy - xy * xy >= -tol2) & (xx * zz - xz * xz >= -tol2)
          & (yy * zz - yz * yz >= -tol2) & (det >= -tol2 * tr))
    if not ok.all():
        return int(np.argmin(ok)), "psd"
    return None, ""


def check_model(model: str) -> Tuple[int, ...]:
    if model not in MODELS:
        raise EstimationInputError(
            f"model must be one of {sorted(MODELS)}, got {model!r}")
    return MODELS[model]


def check_transform(r, t, s) -> None:
    r = np.asarray(r, dtype=float)
    t = np.asarray(t, dtype=float)
    if r.shape != (3, 3) or t.shape != (3,):
        raise EstimationInputError(
            f"a transform needs a 3x3 rotation and a 3-vector translation, "
            f"got {r.shape} and {t.shape}")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(t))
            and np.isfinite(s)):
        raise EstimationInputError("the transform has non-finite values")
    if not s > 0:
        raise EstimationInputError(f"the scale must be positive, got {s}")
    if (not np.allclose(r.T @ r, np.eye(3), atol=1e-6)
            or np.linalg.det(r) < 0):
        raise EstimationInputError("the rotation is not orthonormal with "
                                   "determinant +1")


def check_pair(src: Points, tgt: Points) -> None:
    if src.shape[0] != tgt.shape[0]:
        raise EstimationInputError(
            f"source and target must have the same number of points, got "
            f"{src.shape[0]} and {tgt.shape[0]}")
    check_index_pairs(src, tgt)


def check_index_pairs(src: Points, tgt: Points, si=None, ti=None) -> None:
    """
    Refuse fewer than 3 pairs, or pairs whose points are all one point.

    The pairs are (src[si[a]], tgt[ti[a]]) of two clouds, read in place
    (check_kernels.coincide when kernels are enabled), or (src[a], tgt[a])
    without indices.
    """
    n = src.shape[0] if si is None else len(si)
    if n < 3:
        raise EstimationInputError(
            f"at least 3 point pairs are needed, got {n}")
    for name, pts, idx in (("source", src, si), ("target", tgt, ti)):
        if idx is None:
            same = bool(np.all(pts == pts[0]))
        elif kernels.ENABLED:
            same = check_kernels.coincide(pts, idx)
        else:
            same = bool(np.all(pts[idx] == pts[idx[0]]))
        if same:
            raise EstimationInputError(
                f"all {name} points coincide: rotation and scale are "
                "undefined")
