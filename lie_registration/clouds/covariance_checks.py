"""
Checking and regularizing covariances, and the covariance models' arguments.

``validate`` checks (N, 3, 3) covariances from any source (finite,
symmetric, positive semi-definite; the estimator's check), ``regularize``
clamps their eigenvalues; the ``CHECKS`` validators, by parameter name,
are what model_from_config and the model functions check arguments with.
Everything raises ``CovarianceError`` naming the argument or the point.
"""

import numbers
from typing import Callable, Dict, Optional

import numpy as np

from lie_registration.errors import LieRegistrationError
from lie_registration.estimation.checks import check_covariances

EYE = np.eye(3)


class CovarianceError(LieRegistrationError, ValueError):
    """Bad covariances or a bad covariance model; the message names it."""


def number_arg(name: str, value, positive: bool = False) -> float:
    if (isinstance(value, (bool, np.bool_))
            or not isinstance(value, numbers.Real)
            or not np.isfinite(value)
            or value < 0 or (positive and value == 0)):
        bound = "> 0" if positive else ">= 0"
        raise CovarianceError(f"{name} must be a finite number {bound}, "
                              f"got {value!r}")
    return float(value)


def sigma_arg(name: str, value) -> float:
    return number_arg(name, value)


def positive_arg(name: str, value) -> float:
    return number_arg(name, value, positive=True)


def ratio_arg(name: str, value, allow_zero: bool = False) -> float:
    value = number_arg(name, value, positive=not allow_zero)
    if value > 1.0:
        raise CovarianceError(f"{name} must be at most 1, got {value!r}")
    return value


def neighbours_arg(name: str, value) -> int:
    integral = (isinstance(value, numbers.Integral)
                or (isinstance(value, float) and value.is_integer()))
    if isinstance(value, (bool, np.bool_)) or not integral or value < 3:
        raise CovarianceError(f"{name} must be an integer >= 3, got "
                              f"{value!r}")
    return int(value)


def flag_arg(name: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise CovarianceError(f"{name} must be true or false, got "
                              f"{value!r}")
    return bool(value)


def vector3_arg(name: str, value) -> np.ndarray:
    try:
        vec = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        vec = None
    if vec is None or vec.shape != (3,) or not np.all(np.isfinite(vec)):
        raise CovarianceError(f"{name} must be 3 finite numbers, got "
                              f"{value!r}")
    return vec


def camera_arg(name: str, value) -> np.ndarray:
    try:
        cam = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        cam = None
    if cam is None or cam.shape != (3, 4) or not np.all(np.isfinite(cam)):
        shape = None if cam is None else cam.shape
        raise CovarianceError(f"{name} must be a finite 3x4 projection "
                              f"matrix, got shape {shape}")
    sv = np.linalg.svd(cam[:, :3], compute_uv=False)
    if not sv[-1] > 1e-12 * sv[0]:
        raise CovarianceError(f"{name} is not a finite camera (its left "
                              f"3x3 block is singular)")
    return cam


def points_arg(points) -> np.ndarray:
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise CovarianceError(f"points is not a numeric array: {err}") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        if pts.size == 0:
            return pts.reshape(0, 3)
        raise CovarianceError(f"points must have shape (N, 3), got "
                              f"{pts.shape}")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        i = int(np.argmin(finite))
        raise CovarianceError(f"points[{i}] is not finite: {pts[i].tolist()}")
    return pts


def first_index(bad: np.ndarray) -> int:
    return int(np.argmax(bad))


# Validators by parameter name: model_from_config checks a spec with these,
# and the functions check their arguments with the same ones.
CHECKS: Dict[str, Callable] = {
    "sigma": sigma_arg, "sigma_range": sigma_arg, "sigma_angle": sigma_arg,
    "sigma_px": sigma_arg, "sigma_disparity": sigma_arg,
    "baseline": positive_arg, "focal_px": positive_arg, "f0": positive_arg,
    "origin": vector3_arg, "camera_left": camera_arg, "camera_right": camera_arg,
    "k": neighbours_arg, "min_eigenvalue_ratio": ratio_arg, "gicp": flag_arg,
}


def validate(covs, name: str = "covariances",
             n: Optional[int] = None) -> np.ndarray:
    """
    Check covariances and return them as a float64 (N, 3, 3) array.

    Raise CovarianceError unless ``covs`` has shape (N, 3, 3) (N = ``n``
    when given) and every matrix is finite, symmetric and positive
    semi-definite; the message names ``name`` and the first bad index.
    """
    try:
        arr = np.asarray(covs, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise CovarianceError(f"{name} is not a numeric array: {err}") from None
    if arr.ndim != 3 or arr.shape[1:] != (3, 3):
        if arr.size == 0 and n in (None, 0):
            return arr.reshape(0, 3, 3)
        raise CovarianceError(f"{name} must have shape (N, 3, 3), got "
                              f"{arr.shape}")
    if n is not None and len(arr) != n:
        raise CovarianceError(f"{name} has {len(arr)} matrices for {n} "
                              f"points")
    check_covariances(arr, name, error=CovarianceError)
    return arr


def eigen_clamp(values: np.ndarray, vectors: np.ndarray,
                floor: np.ndarray) -> np.ndarray:
    """Rebuild V from eigenpairs with the eigenvalues clamped below."""
    values = np.maximum(values, floor[:, None])
    out = (vectors * values[:, None, :]) @ vectors.transpose(0, 2, 1)
    return 0.5 * (out + out.transpose(0, 2, 1))


def regularize(covs, min_eigenvalue: float = 0.0,
               min_eigenvalue_ratio: float = 0.0) -> np.ndarray:
    """
    Symmetrize covariances and clamp their eigenvalues from below.

    Every eigenvalue becomes at least ``max(min_eigenvalue,
    min_eigenvalue_ratio * largest)``, the largest of the same matrix; the
    eigenvectors are kept.  With both bounds 0 this only symmetrizes and
    removes negative eigenvalues (rounding), giving PSD matrices; with
    ``min_eigenvalue > 0`` they are positive definite, and with a positive
    ratio alone so is every matrix whose largest eigenvalue is positive.
    """
    min_eigenvalue = sigma_arg("min_eigenvalue", min_eigenvalue)
    ratio = ratio_arg("min_eigenvalue_ratio", min_eigenvalue_ratio,
                      allow_zero=True)
    try:
        arr = np.asarray(covs, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise CovarianceError(f"covariances is not a numeric array: "
                              f"{err}") from None
    if arr.ndim != 3 or arr.shape[1:] != (3, 3):
        if arr.size == 0:
            return arr.reshape(0, 3, 3)
        raise CovarianceError(f"covariances must have shape (N, 3, 3), got "
                              f"{arr.shape}")
    finite = np.isfinite(arr).all(axis=(1, 2))
    if not finite.all():
        i = int(np.argmin(finite))
        raise CovarianceError(f"covariances[{i}] has non-finite entries: "
                              f"{arr[i].tolist()}")
    sym = 0.5 * (arr + arr.transpose(0, 2, 1))
    values, vectors = np.linalg.eigh(sym)
    floor = np.maximum(min_eigenvalue, ratio * np.maximum(values[:, 2], 0.0))
    return eigen_clamp(values, vectors, floor)
