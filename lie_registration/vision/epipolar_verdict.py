"""
Whether a fundamental matrix can be used: better than chance, within noise.

``chance_reason``: any 8 random matches have an F that fits them, and a
robust search over thousands of samples finds one that fits a dozen of
100 random matches.  The a contrario test of Moisan and Stival (ORSA,
IJCV 2004) asks how often chance would do as well: with ``alpha_k`` the
probability that a random point of the image lies within ``e_k`` of a
given line (``2 e_k D / A``, D the image's diagonal and A its area, here
the bounding box of the matches in each image, the larger of the two),
``e_k`` the k-th smallest distance of a match to its epipolar lines (the
larger of the two images'), the number of false alarms is::

    NFA(k) = 3 (n - 7) C(n, k) C(k, 7) alpha_k^(k - 7)

(3 solutions of the 7-point problem, n - 7 choices of k, the k of n
matches, the 7 that fix F).  F is meaningful when ``min_k NFA(k) < 1``:
fewer than one F as good is expected from random matches.  A 100-point
two-view scene gives ``log10 NFA`` of about -150, Balbianello's real pairs
-16 (19 matches) to -470, 100 random matches +10 to +13.

``noise_reason``: given the pixel noise sigma, ``sum r_a^2 / sigma^2``
over the n inliers is chi-square with n - 7 degrees of freedom (each
Sampson residual has variance sigma^2 to first order, sampson.py); far
beyond it the matches do not satisfy one epipolar geometry at that noise.
"""

import numpy as np
from scipy.special import gammaln
from scipy.stats import chi2

from lie_registration.vision.epipolar_robust import DEGREES_OF_FREEDOM

# The chi-square test's level: residuals beyond its 99.9 % quantile.
NOISE_P_VALUE = 1e-3


def _log10_binomial(n, k):
    return (gammaln(n + 1) - gammaln(k + 1) - gammaln(n - k + 1)) / np.log(10)


def _line_probability(x: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Return 2 d D / A for the bounding box of x (at most 1)."""
    span = np.maximum(np.ptp(x, axis=0), 1e-12)
    return np.minimum(2.0 * dist * np.hypot(*span) / np.prod(span), 1.0)


def log10_false_alarms(fmat: np.ndarray, x1: np.ndarray, x2: np.ndarray):
    """Return (min_k log10 NFA(k), the k that attains it) of F on matches."""
    h1 = np.column_stack([x1, np.ones(len(x1))])
    h2 = np.column_stack([x2, np.ones(len(x2))])
    line1, line2 = h2 @ fmat.T, h1 @ fmat        # F x2 in image 1, F^T x1
    e = np.abs(np.einsum("ni,ni->n", h1, line1))
    with np.errstate(divide="ignore", invalid="ignore"):
        d1 = e / np.hypot(line1[:, 0], line1[:, 1])
        d2 = e / np.hypot(line2[:, 0], line2[:, 1])
    alpha = np.maximum(_line_probability(x1, np.nan_to_num(d1, nan=np.inf)),
                       _line_probability(x2, np.nan_to_num(d2, nan=np.inf)))
    alpha = np.sort(alpha)
    n = len(alpha)
    k = np.arange(DEGREES_OF_FREEDOM + 1, n + 1)
    log_nfa = (np.log10(3.0 * (n - DEGREES_OF_FREEDOM))
               + _log10_binomial(n, k)
               + _log10_binomial(k, DEGREES_OF_FREEDOM)
               + (k - DEGREES_OF_FREEDOM)
               * np.log10(np.maximum(alpha[k - 1], 1e-300)))
    best = int(np.argmin(log_nfa))
    return float(log_nfa[best]), int(k[best])


def chance_reason(fmat: np.ndarray, x1: np.ndarray, x2: np.ndarray,
                  num_inliers: int) -> str:
    """Return why F is no better than chance (a contrario), or ""."""
    log_nfa, k = log10_false_alarms(fmat, x1, x2)
    if log_nfa < 0.0:
        return ""
    return (f"the matches fit F no better than random ones: 10^"
            f"{log_nfa:.1f} sets of random matches are expected to fit as "
            f"well (a contrario test of the best {k} of {len(x1)}, "
            f"meaningful below 1; {num_inliers} of {len(x1)} inliers)")


def noise_reason(residuals: np.ndarray, sigma_px: float) -> str:
    """Return why the Sampson residuals exceed the pixel noise, or ""."""
    dof = len(residuals) - DEGREES_OF_FREEDOM
    if not (dof > 0 and sigma_px > 0):
        return ""
    stat = float(np.sum(np.square(residuals)) / sigma_px ** 2)
    if chi2.sf(stat, dof) >= NOISE_P_VALUE:
        return ""
    rms = float(np.sqrt(np.mean(np.square(residuals))))
    return (f"the Sampson residuals (RMS {rms:.3g} px) are too large for a "
            f"pixel noise of {sigma_px:g} px: chi-square {stat:.4g} for "
            f"{dof} degrees of freedom (p < {NOISE_P_VALUE:g})")
