"""
Outliers among image matches, and when a homography explains them instead.

``magsac`` asks OpenCV's USAC framework (MAGSAC++ scoring) which
matches agree with one fundamental matrix; the LM of epipolar.py then runs
on those, and ``reselect`` re-selects the inliers from each refined F until
the set is stable.  ``homography_preferred`` says when a homography H
explains the matches within the noise (a plane, or a camera that only
rotated): F is then not determined by them and the estimate says so (a
degeneracy verdict, not an error).

``reselect`` keeps a match whose studentized residual is within the
noise, and, when the residuals show wrong matches, only if its leverage
is moderate.  A random match lands within the noise of its epipolar line
by chance (about 1 % of random matches at sigma = 1 px in a 640 x 480
image); most such matches do little harm, but one whose implied depth is
far from the scene's has a large leverage: it alone decides a direction
of F that the true matches leave weak.  No test on F can see it (its
exact deletion residual equals the studentized one); capping the leverage
keeps the worst of them out.  Without wrong matches in sight the cap is
not applied, since true matches across a depth edge have large leverage
too and are the most informative ones.
"""

import numpy as np

from lie_registration.vision.epipolar_covariance import (
    covariance_from_jacobian)
from lie_registration.vision.matches import EpipolarInputError, ImageFrame
from lie_registration.vision.sampson import sampson

DEGREES_OF_FREEDOM = 7
# A match is an inlier when its studentized Sampson residual is within
# INLIER_SIGMAS robust standard deviations (two-sided 99.9 %) ...
INLIER_SIGMAS = 3.29
# ... and, when the residuals show wrong matches (chance_inliers expected
# in the band at least MIN_CHANCE_INLIERS), its leverage h as a fitted
# match is at most max(MAX_LEVERAGE, LEVERAGE_RATIO times the mean
# leverage 7/n): a match that alone decides a direction of F cannot be
# tested by the others.  On real pairs of 19-47 matches true matches have
# h up to 0.97, so the cap acts only where such leverage is anomalous
# (n >~ 100; benchmarks/bench_fundamental.py measured both).
MAX_LEVERAGE = 0.5
LEVERAGE_RATIO = 7.0
MIN_CHANCE_INLIERS = 0.1
# OpenCV's USAC_MAGSAC: the confidence and the iteration limit it runs with.
MAGSAC_CONFIDENCE = 0.9999
MAGSAC_ITERATIONS = 10000


def magsac(x1: np.ndarray, x2: np.ndarray, threshold: float):
    """
    Return OpenCV's USAC_MAGSAC F (our convention, or None) and inliers.

    ``threshold`` (pixels) is OpenCV's ``ransacReprojThreshold``: for
    MAGSAC++ the largest noise scale it marginalizes over.  OpenCV seeds
    its sampler with a fixed state, so the result is reproducible.  Its F
    is transposed into ours (OpenCV's is ``x2^T F x1 = 0``); epipolar.py
    uses the mask for robust=True and the F as a second LM start.
    """
    import cv2

    try:
        ok = bool(np.isfinite(threshold) and threshold > 0)
    except TypeError:
        ok = False
    if not ok:
        raise EpipolarInputError(f"threshold must be a positive number of "
                                 f"pixels, got {threshold!r}")
    fmat, mask = cv2.findFundamentalMat(
        np.ascontiguousarray(x1), np.ascontiguousarray(x2), cv2.USAC_MAGSAC,
        float(threshold), MAGSAC_CONFIDENCE, MAGSAC_ITERATIONS)
    if mask is None or fmat is None or fmat.shape != (3, 3):
        return None, np.zeros(len(x1), dtype=bool)
    return fmat.T, mask.ravel().astype(bool)


def studentized_residuals(fmat: np.ndarray, x1: np.ndarray, x2: np.ndarray,
                          fitted: np.ndarray):
    """
    Return each match's Sampson residual over its own sd, and its leverage.

    A match F was fitted to has residual variance ``sigma^2 (1 - h_a)``,
    one it was not fitted to ``sigma^2 (1 + h_a)``, with the leverage
    ``h_a = j_a^T W j_a`` (W the fit's normalized covariance of F,
    epipolar_covariance.py).  A wrong match far from the others pulls F
    towards itself (h_a near 1) and so hides in a small residual; divided
    by ``sqrt(1 - h_a)`` it shows again (the deletion residual's test).
    """
    frame = ImageFrame.of(x1[fitted], x2[fitted])
    f_int = frame.fundamental_to_internal(fmat)
    f_int /= np.linalg.norm(f_int)
    s = sampson(f_int, *frame.to_internal(x1, x2), frame.f0)
    w = covariance_from_jacobian(f_int, s.jacobian[fitted], 1.0)
    h = np.einsum("ni,ij,nj->n", s.jacobian, w, s.jacobian)
    var = np.where(fitted, 1.0 - np.minimum(h, 1.0 - 1e-12), 1.0 + h)
    return s.residuals / np.sqrt(var), h


def chance_inliers(x1: np.ndarray, x2: np.ndarray, residuals: np.ndarray,
                   sigma: float) -> float:
    """
    Return how many wrong matches are expected within the inlier band.

    Wrong matches' residuals (px, as matches F was not fitted to) are
    spread nearly uniformly near zero (a random pair's Sampson residual is
    flat to within 10 % up to about 60 px in a 640 x 480 image); their
    density is counted between 6 sigma (beyond the inliers) and 6 sigma
    plus the larger of 30 sigma and 5 % of the images' diagonal, and
    times the band's width, ``2 INLIER_SIGMAS sigma``.
    """
    r = np.abs(residuals)
    span = np.ptp(np.vstack([x1, x2]), axis=0)
    lo, width = 6.0 * sigma, max(30.0 * sigma, 0.05 * float(np.hypot(*span)))
    density = np.count_nonzero((r >= lo) & (r < lo + width)) / (2 * width)
    return density * 2.0 * INLIER_SIGMAS * sigma


def reselect(fmat: np.ndarray, x1: np.ndarray, x2: np.ndarray,
             fitted: np.ndarray) -> np.ndarray:
    """
    Return the inliers of F (fitted to ``fitted``) by the tests above.

    The noise is estimated robustly from the fitted matches, 1.4826 times
    the median absolute studentized residual.  Leverages are those each
    match would have as a fitted one (``h / (1 + h)`` from the leverage
    ``h`` of a match F was not fitted to).
    """
    stud, lev = studentized_residuals(fmat, x1, x2, fitted)
    stud = np.abs(stud)
    scale = max(1.4826 * float(np.median(stud[fitted])), 1e-12)
    lev = np.where(fitted, lev, lev / (1.0 + lev))
    n_fit = int(fitted.sum())
    mean = DEGREES_OF_FREEDOM / n_fit
    new = stud <= INLIER_SIGMAS * scale
    chance = chance_inliers(
        x1, x2, stud / np.sqrt(np.maximum(1.0 - lev, 1e-12)), scale)
    if chance >= MIN_CHANCE_INLIERS:
        new &= lev <= max(MAX_LEVERAGE, LEVERAGE_RATIO * mean)
    return new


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
                         sigma: float) -> bool:
    """
    Return True when a homography explains the matches within the noise.

    Under noise of sigma px per coordinate, matches that a homography H
    relates exactly have ``E[e_H] = 2 sigma^2`` (homography_errors, 2
    degrees of freedom).  The test is ``mean e_H < 2 (2 sigma^2)`` with
    the F fit's sigma_hat.  Simulated planes and pure rotations gave
    ratios of 1.1-1.3 (sigma_hat of F is then below the true sigma: F
    over-fits), domes of a few metres' depth at 10 m 10-300.  Torr's GRIC
    needs the true sigma; with the F fit's it missed planes.
    """
    ratio = np.mean(homography_errors(x1, x2)) / (
        2.0 * max(float(sigma), 1e-9) ** 2)
    return bool(ratio < 2.0)
