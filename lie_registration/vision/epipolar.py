"""
The fundamental matrix by Levenberg-Marquardt on the Lie algebra (Sec. 10.7).

Convention (docs/architecture.md, Eq. (10.61)): pixel matches x1 (image 1) and x2
(image 2) satisfy ``(x1, y1, 1) F (x2, y2, 1)^T = 0``; OpenCV's F is the
transpose.  ``fundamental_matrix`` returns F in pixels with ``||F|| = 1``,
rank 2, its largest-magnitude entry positive.

Method: minimize the Sampson error J of Eq. (10.62) (sampson.py) over
``F = U diag(cos phi, sin phi, 0) V^T`` (Eqs. (10.64)-(10.65)), U and V
orthogonal and updated on the Lie algebra, ``U <- exp([w_U]x) U``,
``V <- exp([w_V]x) V`` (Eq. (10.79)), phi additively; Hartley's normalized
8-point start (hartley.py); the LM of Steps 1-10.  Computed in the
internal frame of matches.py (centred, common scale f0), where the pixel
Sampson error is f0 times the internal one.

Checked against central differences (test/vision/test_epipolar_equations.py):

* Eq. (10.66) as printed writes ``Delta V = A(w_V) U``; it is
  ``A(w_V) V``, which is what Eqs. (10.67), (10.70) and (10.79) use.
* Eq. (10.62)'s second denominator term is ``||P_k F^T x_a||^2`` (printed
  with x'_a); the sums of Eqs. (10.74)-(10.75) run to N (printed 2).
* Eq. (10.74) drops the derivative of the denominator; we use the exact
  gradient (sampson.py), so the solution is a stationary point of J
  itself.  The Gauss-Newton matrix is that of the exact residual Jacobian.
* Step 10 reads ``phi~ <- phi`` for ``phi <- phi~`` and ``J <- J'`` for
  ``J <- J~``.

Decisions where the section is silent: the damping is ``c`` times the
mean diagonal of the Gauss-Newton matrix (c = 1e-4 at Step 1, x10 / /10 as
printed), so that it does not depend on units; "F~ ~ F" is a step below
``xtol`` in the internal frame or a relative change of J below ``ftol``;
U, V, phi parameterize F times a fixed matrix chosen at the start so that
phi starts at pi/8, away from the form's singular point phi = pi/4
(epipolar_lm.py's ``levenberg_marquardt`` says why).
"""

from dataclasses import dataclass, field, replace
from typing import List, Optional

import numpy as np

from lie_registration.vision.epipolar_covariance import pixel_covariance
from lie_registration.vision.epipolar_lm import (best_of_two_starts,
                                                 levenberg_marquardt)
from lie_registration.vision.epipolar_robust import (
    DEGREES_OF_FREEDOM, homography_preferred, magsac, reselect)
from lie_registration.vision.epipolar_verdict import chance_reason
from lie_registration.vision.hartley import eight_point_internal, normalized
from lie_registration.vision.matches import (check_matches, check_matrix,
                                             distinct_matches, DUPLICATE_PX,
                                             EpipolarInputError, ImageFrame,
                                             MIN_MATCHES)
from lie_registration.vision.sampson import residuals, sampson

UNDETERMINED = "F undetermined"     # stop_reason when the 8-point rank < 8
# Re-selections of the inliers from the refined F before giving up on a
# stable set (measured: 2-4 suffice).
MAX_RESELECTIONS = 10


@dataclass
class FundamentalEstimate:
    """
    A fundamental matrix with its uncertainty and how the solver ended.

    ``matrix`` (3, 3): F in pixels, ``x1^T F x2 = 0``, unit norm, rank 2.
    ``cost``: the Sampson error J (px^2) over the inliers, Eq. (10.62).
    ``residuals`` (N,): each match's Sampson residual (px), for all N.
    ``inliers`` (N,) bool: the matches F was fitted to (all, unless
    robust).  ``noise_level``: sigma_hat = sqrt(2 J / (n - 7)) px.
    ``covariance`` (9, 9): of the row-major vec(matrix), rank 7,
    sigma_hat^2 times the first-order covariance of epipolar_covariance.py
    (its KCR form evaluated at the estimate; NaN when F is undetermined).
    ``initial_cost``: J of the
    8-point start.  ``degenerate`` and ``degeneracy``: F is not (or poorly)
    determined by the matches, and why.  ``distinct`` (N,) bool: False for
    a match that repeats an earlier one (within DUPLICATE_PX in both
    images); F, its cost and its covariance count each match once, and a
    repeat has the residual and inlier flag of the match it repeats.
    ``status``: "failed" (F undetermined), "suspect" (``reasons`` say why:
    the degeneracy, or matches that fit F no better than random ones,
    epipolar_verdict.py) or "ok".
    """

    matrix: np.ndarray
    cost: float
    residuals: np.ndarray
    inliers: np.ndarray
    iterations: int
    converged: bool
    stop_reason: str
    noise_level: float
    covariance: np.ndarray = field(default_factory=lambda: np.zeros((9, 9)))
    initial_cost: float = 0.0
    degenerate: bool = False
    degeneracy: str = ""
    distinct: Optional[np.ndarray] = None
    reasons: List[str] = field(default_factory=list)

    @property
    def num_inliers(self) -> int:
        """Return the number of distinct matches F was fitted to."""
        return int(np.count_nonzero(self._fitted))

    @property
    def duplicates(self) -> int:
        """Return how many matches repeat an earlier one."""
        return 0 if self.distinct is None else int(np.sum(~self.distinct))

    @property
    def rms(self) -> float:
        """Return the RMS Sampson residual (px) over the inliers."""
        r = self.residuals[self._fitted]
        return float(np.sqrt(np.mean(r ** 2))) if len(r) else 0.0

    @property
    def status(self) -> str:
        """Return "ok", "suspect" (reasons given) or "failed"."""
        if self.stop_reason == UNDETERMINED:
            return "failed"
        return "suspect" if self.reasons else "ok"

    @property
    def _fitted(self) -> np.ndarray:
        if self.distinct is None:
            return self.inliers
        return self.inliers & self.distinct

    def to_dict(self) -> dict:
        """Return the JSON-ready fields (docs/architecture.md names)."""
        return {"matrix": self.matrix.tolist(), "cost": self.cost,
                "rms": self.rms, "noise_level": self.noise_level,
                "num_inliers": self.num_inliers,
                "num_matches": int(len(self.inliers)),
                "iterations": self.iterations, "converged": self.converged,
                "stop_reason": self.stop_reason,
                "initial_cost": self.initial_cost,
                "degenerate": self.degenerate,
                "degeneracy": self.degeneracy,
                "duplicates": self.duplicates, "status": self.status,
                "reasons": list(self.reasons),
                "covariance": self.covariance.tolist()}


def fundamental_matrix(x1, x2, *, robust: bool = False,
                       threshold: float = 2.0,
                       initial=None,
                       max_iterations: int = 100,
                       ftol: float = 1e-10,
                       xtol: float = 1e-12) -> FundamentalEstimate:
    """
    Estimate F from pixel matches by minimizing the Sampson error.

    :param x1: (N, 2) pixels in image 1, N >= 8.
    :param x2: (N, 2) the matching pixels in image 2.
    :param robust: first find the inliers with OpenCV's USAC_MAGSAC
        (``threshold`` px), then run LM on them and re-select the inliers
        from the refined F until the set is stable: the matches whose
        studentized residual is within 3.29 robust standard deviations
        (1.4826 times the median) and, when the residuals show wrong
        matches, whose leverage is at most max(0.5, 49 / n)
        (epipolar_robust.py).
    :param initial: a 3x3 F in pixels (our convention) to start from
        instead of the 8-point method.
    :param max_iterations: limit on accepted LM steps.
    :param ftol: stop when ``|J~ - J| <= ftol * J`` (1e-10: F is then
        within about 1e-4 of its standard deviation of the minimum).
    :param xtol: stop when the change of F (internal frame) is below it.
    :returns: FundamentalEstimate.  Matches that leave F undetermined
        (fewer than 8 independent epipolar equations: points on a line, a
        plane seen by a pure rotation) or that a homography explains
        within the noise give ``degenerate=True`` with the reason; matches
        that fit F no better than random ones give status "suspect".
        A match given more than once is counted once (``distinct``).
    :raises EpipolarInputError: fewer than 8 distinct matches, NaN/Inf
        pixels, shapes other than (N, 2) or different lengths, a bad
        ``initial``.
    """
    x1, x2 = check_matches(x1, x2)
    if (isinstance(max_iterations, bool)
            or not isinstance(max_iterations, (int, np.integer))
            or max_iterations < 0):
        raise EpipolarInputError(f"max_iterations must be a non-negative "
                                 f"integer, got {max_iterations!r}")
    start = None if initial is None else check_matrix(initial, "initial")
    rep = distinct_matches(x1, x2)
    first = rep == np.arange(len(x1))
    if first.sum() < MIN_MATCHES:
        raise EpipolarInputError(
            f"{len(x1)} matches given but only {int(first.sum())} distinct "
            f"({int((~first).sum())} repeat another within {DUPLICATE_PX} "
            f"px): at least {MIN_MATCHES} distinct matches are needed")
    y1, y2 = x1[first], x2[first]
    fe = _estimate(y1, y2, robust, threshold, start, max_iterations, ftol,
                   xtol)
    reasons = [fe.degeneracy] if fe.degenerate else []
    if fe.stop_reason != UNDETERMINED:
        reasons.append(chance_reason(fe.matrix, y1, y2, fe.num_inliers))
    row = (np.cumsum(first) - 1)[rep]      # each match's distinct row
    return replace(fe, residuals=fe.residuals[row], inliers=fe.inliers[row],
                   distinct=first, reasons=[r for r in reasons if r])


def _estimate(x1, x2, robust, threshold, start, max_iterations, ftol,
              xtol) -> FundamentalEstimate:
    """Run fundamental_matrix on distinct matches (arguments as there)."""
    n = len(x1)
    inliers = np.ones(n, dtype=bool)
    if robust:
        inliers = magsac(x1, x2, threshold)[1]
        if inliers.sum() < MIN_MATCHES:
            inliers = np.ones(n, dtype=bool)
            return _fit(x1, x2, inliers, start, max_iterations, ftol,
                        xtol, verdict="USAC_MAGSAC found fewer than 8 "
                        "inliers")
    fe = _fit(x1, x2, inliers, start, max_iterations, ftol, xtol)
    if not robust or fe.degenerate:
        return fe
    seen = {fe.inliers.tobytes()}
    for _ in range(MAX_RESELECTIONS):
        new = reselect(fe.matrix, x1, x2, fe.inliers)
        if new.sum() < MIN_MATCHES or new.tobytes() in seen:
            break                    # stable, or cycling between two sets
        seen.add(new.tobytes())
        fe = _fit(x1, x2, new, fe.matrix, max_iterations, ftol, xtol)
    return fe


def _fit(x1, x2, inliers, start, max_iterations, ftol, xtol,
         verdict: str = "") -> FundamentalEstimate:
    """Run 8-point + LM on the inliers; residuals for every match."""
    frame = ImageFrame.of(x1[inliers], x2[inliers])
    y1, y2 = frame.to_internal(x1, x2)
    z1, z2 = y1[inliers], y2[inliers]
    eight = eight_point_internal(z1, z2)
    f_int = eight.matrix
    if start is not None:
        f_int = frame.fundamental_to_internal(start)
        f_int /= np.linalg.norm(f_int)
    initial_cost = sampson(f_int, z1, z2, frame.f0).cost
    reasons = [verdict] if verdict else []
    if eight.underdetermined:
        reasons.append("the matches give fewer than 8 independent epipolar "
                       "equations (points on a line or a conic, or a "
                       "plane seen by a pure rotation): F is not unique")
        f_int, cost, it, conv, why = (f_int, initial_cost, 0, False,
                                      UNDETERMINED)
    else:
        f_int, cost, it, conv, why = levenberg_marquardt(
            z1, z2, frame.f0, f_int, max_iterations, ftol, xtol)
        if start is None:
            f_int, cost, it, conv, why = best_of_two_starts(
                x1[inliers], x2[inliers], frame, z1, z2,
                (f_int, cost, it, conv, why), max_iterations, ftol, xtol)
    res = residuals(f_int, y1, y2, frame.f0)
    dof = int(inliers.sum()) - DEGREES_OF_FREEDOM
    sigma = float(np.sqrt(2.0 * cost / dof)) if dof > 0 else 0.0
    if not reasons and homography_preferred(x1[inliers], x2[inliers],
                                            sigma):
        reasons.append("a homography explains the matches within the "
                       "noise (a planar scene or a pure rotation): F is "
                       "poorly determined")
    if eight.underdetermined:      # no covariance: F is not determined
        fpix = frame.fundamental_to_pixels(f_int)
        cov = np.full((9, 9), np.nan)
    else:
        jac = sampson(f_int, z1, z2, frame.f0).jacobian
        fpix, cov = pixel_covariance(frame, f_int, jac, sigma)
    out = normalized(fpix)
    sign = float(np.sign(np.sum(out * fpix)))
    return FundamentalEstimate(
        matrix=out, cost=cost, residuals=sign * res, inliers=inliers,
        iterations=it, converged=conv, stop_reason=why, noise_level=sigma,
        covariance=cov, initial_cost=initial_cost,
        degenerate=bool(reasons), degeneracy="; ".join(reasons))


def sampson_rms(fmat, x1, x2) -> float:
    """Return the RMS Sampson residual (px) of a pixel F on matches."""
    x1, x2 = check_matches(x1, x2, minimum=1)
    fmat = check_matrix(fmat, "fmat")
    frame = ImageFrame.of(x1, x2)
    f_int = frame.fundamental_to_internal(fmat)
    r = residuals(f_int / np.linalg.norm(f_int),
                  *frame.to_internal(x1, x2), frame.f0)
    return float(np.sqrt(np.mean(r ** 2)))
