"""
Outliers among image matches, and when a homography explains them instead.

``magsac_inliers`` asks OpenCV's USAC framework (MAGSAC++ scoring) which
matches agree with one fundamental matrix; the LM of epipolar.py then runs
on those.  ``homography_preferred`` is Torr's GRIC model selection between
F and a homography H: when the matches are explained by H within the noise
(a plane, or a camera that only rotated), F is not determined by them and
the estimate says so (a degeneracy verdict, not an error).
"""

import numpy as np

from lie_registration.vision.matches import EpipolarInputError


def magsac_inliers(x1: np.ndarray, x2: np.ndarray, threshold: float,
                   confidence: float = 0.9999,
                   max_iterations: int = 10000) -> np.ndarray:
    """
    Return the (N,) bool inlier mask of OpenCV's USAC_MAGSAC for F.

    ``threshold`` (pixels) is OpenCV's ``ransacReprojThreshold``: for
    MAGSAC++ the largest noise scale it marginalizes over.  OpenCV seeds
    its sampler with a fixed state, so the mask is reproducible.  Its F
    (transposed: OpenCV's is ``x2^T F x1 = 0``) is not used; LM refines.
    """
    import cv2

    if not (np.isfinite(threshold) and threshold > 0):
        raise EpipolarInputError(f"threshold must be a positive number of "
                                 f"pixels, got {threshold!r}")
    _, mask = cv2.findFundamentalMat(
        np.ascontiguousarray(x1), np.ascontiguousarray(x2), cv2.USAC_MAGSAC,
        float(threshold), float(confidence), int(max_iterations))
    if mask is None:
        return np.zeros(len(x1), dtype=bool)
    return mask.ravel().astype(bool)


def homography_errors(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """
    Return each match's squared first-order error (px^2) under the best H.

    H maps image 2 to image 1 (``x1 ~ H x2``; OpenCV's least-squares DLT
    with its Levenberg-Marquardt refinement, method 0).  The error of a
    match is the Sampson approximation of its squared distance to the
    nearest pair that H relates exactly: with the transfer residual
    ``e = x1 - h(x2)`` and A the 2x2 Jacobian of h at x2,
    ``e^T (I + A A^T)^-1 e``, chi-square with 2 degrees of freedom.
    """
    import cv2

    hmat, _ = cv2.findHomography(np.ascontiguousarray(x2),
                                 np.ascontiguousarray(x1), 0)
    if hmat is None or not np.all(np.isfinite(hmat)):
        return np.full(len(x1), np.inf)
    h = np.column_stack([x2, np.ones(len(x2))]) @ hmat.T
    w = h[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = h[:, :2] / w[:, None]
        e = x1 - proj
        # d(h_i / w) / dx2_j = (H_ij - proj_i H_2j) / w
        a = (hmat[None, :2, :2]
             - proj[:, :, None] * hmat[None, 2:3, :2]) / w[:, None, None]
        s = np.eye(2) + a @ a.transpose(0, 2, 1)
        sol = np.linalg.solve(s, e[:, :, None])[:, :, 0]
        err = np.sum(e * sol, axis=1)
    return np.where(np.isfinite(err), err, np.inf)


def homography_preferred(x1: np.ndarray, x2: np.ndarray,
                         f_residuals: np.ndarray, sigma: float) -> bool:
    """
    Return True when GRIC prefers a homography to F (F poorly determined).

    Torr's GRIC for 4-dimensional data (two image points), robust kernel
    ``rho(e2) = min(e2 / sigma^2, 2 (4 - d))``::

        GRIC = sum rho + ln(4) d n + ln(4 n) k

    with d = 3, k = 7 for F (``f_residuals``: the Sampson residuals) and
    d = 2, k = 8 for H.  A plane or a pure rotation gives a homography as
    good as F at 2 parameters' fewer penalty per point.
    """
    n = len(x1)
    s2 = max(float(sigma), 1e-9) ** 2
    e_f = np.minimum(f_residuals ** 2 / s2, 2.0)
    e_h = np.minimum(homography_errors(x1, x2) / s2, 4.0)
    gric_f = e_f.sum() + np.log(4.0) * 3 * n + np.log(4.0 * n) * 7
    gric_h = e_h.sum() + np.log(4.0) * 2 * n + np.log(4.0 * n) * 8
    return bool(gric_h < gric_f)
