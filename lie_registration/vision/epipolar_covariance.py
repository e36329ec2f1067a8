"""
The covariance of F and its KCR lower bound; F under image coordinate changes.

F (unit norm, rank 2) has 7 degrees of freedom: its variations lie in the
tangent space orthogonal to vec(F) (the norm) and to vec(F^dagger), the
cofactor matrix, which is the gradient of det F (the rank).  With residual
Jacobians ``j_a = dr_a/dvec(F)`` (sampson.py) and pixel noise sigma, the
first-order covariance of the ML estimate is::

    V[F] = sigma^2 T (T^T M T)^-1 T^T,   M = sum_a j_a j_a^T,

T a 9x7 orthonormal basis of the tangent space.  Evaluated at the true F
and noise-free points (where ``j_a = f0 xi_a / sqrt(d_a)``) this is the KCR
lower bound of Kanatani's ``(sum xi xi^T / (theta, V0[xi] theta))^-_7``;
evaluated at an estimate with sigma_hat it is the estimate's covariance.
The tangent-space form needs no parameterization, so it stays well defined
where ``U diag(cos phi, sin phi, 0) V^T`` loses a direction (phi = pi/4,
equal singular values: an essential matrix seen with f = f0).
Covariances are of the row-major ``vec(F)`` of the unit-norm F they
belong to, 9x9 and of rank 7.
"""

import numpy as np

from lie_registration.vision.matches import (check_matches, check_matrix,
                                             EpipolarInputError, ImageFrame)
from lie_registration.vision.sampson import sampson


def cofactor(fmat: np.ndarray) -> np.ndarray:
    """Return the cofactor matrix F^dagger (d det F / dF, row-major)."""
    a, b, c = fmat
    return np.stack([np.cross(b, c), np.cross(c, a), np.cross(a, b)])


def tangent_basis(fmat: np.ndarray) -> np.ndarray:
    """Return a 9x7 orthonormal basis orthogonal to vec(F) and vec(F^dagger)."""
    normal = np.stack([fmat.ravel(), cofactor(fmat).ravel()], axis=1)
    q, _ = np.linalg.qr(normal, mode="complete")
    return q[:, 2:]


def covariance_from_jacobian(fmat: np.ndarray, jacobian: np.ndarray,
                             sigma: float) -> np.ndarray:
    """Return ``sigma^2 T (T^T M T)^-1 T^T`` (pseudo-inverse if singular)."""
    basis = tangent_basis(fmat)
    jt = jacobian @ basis
    info = jt.T @ jt
    inv = np.linalg.pinv(info, rcond=1e-12, hermitian=True)
    cov = sigma ** 2 * basis @ inv @ basis.T
    return 0.5 * (cov + cov.T)


def transform_fundamental(fmat, t1, t2, covariance=None):
    """
    Return F (and its covariance) after image coordinates change by t1, t2.

    New homogeneous pixels are ``t1 @ x`` and ``t2 @ x'`` (3x3 invertible
    maps), so the new F is ``t1^-T F t2^-1``, scaled to unit norm with the
    sign kept.  The covariance goes through the Jacobian of that map,
    normalization included; returns ``(F, None)`` without one.
    """
    fmat = check_matrix(fmat, "fmat")
    t1 = check_matrix(t1, "t1")
    t2 = check_matrix(t2, "t2")
    a, b = np.linalg.inv(t1).T, np.linalg.inv(t2)
    y = a @ fmat @ b
    norm = np.linalg.norm(y)
    new = y / norm
    if covariance is None:
        return new, None
    # Row-major vec(A X B) = (A kron B^T) vec(X).
    lin = np.kron(a, b.T)
    yv = new.ravel()
    jac = (np.eye(9) - np.outer(yv, yv)) @ lin / norm
    cov = jac @ np.asarray(covariance, dtype=np.float64) @ jac.T
    return new, 0.5 * (cov + cov.T)


def pixel_covariance(frame: ImageFrame, f_internal: np.ndarray,
                     jacobian: np.ndarray, sigma: float):
    """Return (F in pixels, its covariance) from the internal frame."""
    cov = covariance_from_jacobian(f_internal, jacobian, sigma)
    return transform_fundamental(f_internal, np.linalg.inv(frame.t1),
                                 np.linalg.inv(frame.t2), cov)


def fundamental_kcr_bound(fmat, x1, x2, sigma: float = 1.0) -> np.ndarray:
    """
    Return the KCR lower bound (9x9) of the covariance of F in pixels.

    ``fmat`` is the true F in pixels (Eq. (10.61): ``x1^T F x2 = 0``), x1
    and x2 the true (noise-free) matched pixels, ``sigma`` the pixel noise
    (independent, isotropic).  The bound is of the unit-norm ``fmat``'s
    row-major vec; no unbiased estimator's covariance is below it.  Given
    an estimate and noisy points instead it is the estimate's first-order
    covariance (FundamentalEstimate.covariance is this with sigma_hat).
    """
    x1, x2 = check_matches(x1, x2)
    fmat = check_matrix(fmat, "fmat")
    if not (isinstance(sigma, (int, float, np.floating, np.integer))
            and np.isfinite(sigma) and sigma >= 0):
        raise EpipolarInputError(f"sigma must be a number >= 0 (pixels), "
                                 f"got {sigma!r}")
    frame = ImageFrame.of(x1, x2)
    f_int = frame.fundamental_to_internal(fmat)
    f_int /= np.linalg.norm(f_int)
    jac = sampson(f_int, *frame.to_internal(x1, x2), frame.f0).jacobian
    return pixel_covariance(frame, f_int, jac, float(sigma))[1]


def fundamental_error(estimate, truth) -> np.ndarray:
    """
    Return the error of an F estimate as a 9-vector in truth's tangent space.

    Both are scaled to unit norm, the estimate's sign is that of truth, and
    the difference is projected orthogonally onto the tangent space at
    truth (Kanatani's error measure for the KCR comparison).
    """
    est = check_matrix(estimate, "estimate")
    tru = check_matrix(truth, "truth")
    est = est / np.linalg.norm(est)
    tru = tru / np.linalg.norm(tru)
    if np.sum(est * tru) < 0:
        est = -est
    basis = tangent_basis(tru)
    return basis @ (basis.T @ (est - tru).ravel())
