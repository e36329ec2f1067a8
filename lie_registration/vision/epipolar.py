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

Checked against central differences (test/test_fundamental_equations.py):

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
(``_levenberg_marquardt`` says why).
"""

from dataclasses import dataclass, field
import numpy as np

from lie_registration.estimation import so3
from lie_registration.vision.epipolar_covariance import pixel_covariance
from lie_registration.vision.epipolar_robust import (homography_preferred,
                                                     magsac,
                                                     studentized_residuals)
from lie_registration.vision.hartley import (compose, eight_point_internal,
                                             normalized, rank_two)
from lie_registration.vision.matches import (check_matches, check_matrix,
                                             EpipolarInputError, ImageFrame,
                                             MIN_MATCHES)
from lie_registration.vision.sampson import residuals, sampson

DEGREES_OF_FREEDOM = 7
UNDETERMINED = "F undetermined"     # stop_reason when the 8-point rank < 8
# robust=True: a match is an inlier when its studentized Sampson residual
# is within INLIER_SIGMAS robust standard deviations (two-sided 99.9 %)
# and its leverage h is at most max(MAX_LEVERAGE, LEVERAGE_RATIO times
# the mean leverage 7/n).  A wrong match that happens to lie near its
# epipolar line can still pull F in a direction the others leave weak; its
# leverage then says it alone decides that direction, and no other match
# can confirm it.  On real pairs of 19-47 matches true matches have h up to
# 0.97, so the cap only applies where such leverage is anomalous (n >~ 100;
# benchmarks/bench_fundamental.py measured both).
INLIER_SIGMAS = 3.29
MAX_LEVERAGE = 0.5
LEVERAGE_RATIO = 7.0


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
    determined by the matches, and why.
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

    @property
    def num_inliers(self) -> int:
        """Return the number of matches F was fitted to."""
        return int(np.count_nonzero(self.inliers))

    @property
    def rms(self) -> float:
        """Return the RMS Sampson residual (px) over the inliers."""
        r = self.residuals[self.inliers]
        return float(np.sqrt(np.mean(r ** 2))) if len(r) else 0.0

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
                "covariance": self.covariance.tolist()}


def svd_jacobian(u: np.ndarray, v: np.ndarray, phi: float) -> np.ndarray:
    """
    Return dvec(F)/d(w_U, w_V, phi) (9x7), Eqs. (10.69)-(10.71).

    ``F_U`` and ``F_V`` of Eq. (10.70), read off ``Delta F = A(w_U) F +
    F A(w_V)^T`` (Eq. (10.67) with Delta V = A(w_V) V), and theta_phi of
    Eq. (10.71), ``U diag(-sin phi, cos phi, 0) V^T``.
    """
    f = compose(u, phi, v)
    fu = np.einsum("kij,jl->ilk", _GENERATORS, f)        # A(e_k) F
    fv = np.einsum("ij,klj->ilk", f, _GENERATORS)        # F A(e_k)^T
    theta = (u[:, :2] * [-np.sin(phi), np.cos(phi)]) @ v[:, :2].T
    return np.column_stack([fu.reshape(9, 3), fv.reshape(9, 3),
                            theta.ravel()])


_GENERATORS = so3.hat(np.eye(3))        # A(e_1), A(e_2), A(e_3)


def _rotate(w: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Return ``exp([w]x) m`` (OpenCV's Rodrigues: the same formula, in C)."""
    import cv2

    return cv2.Rodrigues(np.ascontiguousarray(w, dtype=np.float64))[0] @ m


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
        as the matches whose studentized residual is within 3.29 robust
        standard deviations (1.4826 times the median) of the refined F
        and whose leverage is at most max(0.5, 49 / n), until that set is
        stable.
    :param initial: a 3x3 F in pixels (our convention) to start from
        instead of the 8-point method.
    :param max_iterations: limit on accepted LM steps.
    :param ftol: stop when ``|J~ - J| <= ftol * J`` (1e-10: F is then
        within about 1e-4 of its standard deviation of the minimum).
    :param xtol: stop when the change of F (internal frame) is below it.
    :returns: FundamentalEstimate.  Matches that leave F undetermined
        (fewer than 8 independent epipolar equations: points on a line, a
        plane seen by a pure rotation) or that a homography explains
        within the noise give ``degenerate=True`` with the reason.
    :raises EpipolarInputError: fewer than 8 matches, NaN/Inf pixels,
        shapes other than (N, 2) or different lengths, a bad ``initial``.
    """
    x1, x2 = check_matches(x1, x2)
    if (isinstance(max_iterations, bool)
            or not isinstance(max_iterations, (int, np.integer))
            or max_iterations < 0):
        raise EpipolarInputError(f"max_iterations must be a non-negative "
                                 f"integer, got {max_iterations!r}")
    start = None if initial is None else check_matrix(initial, "initial")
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
    for _ in range(5):
        stud, lev = studentized_residuals(fe.matrix, x1, x2, fe.inliers)
        stud = np.abs(stud)
        scale = 1.4826 * np.median(stud[fe.inliers])
        new = stud <= INLIER_SIGMAS * max(scale, 1e-12)
        new &= lev <= max(MAX_LEVERAGE, LEVERAGE_RATIO * DEGREES_OF_FREEDOM
                          / fe.num_inliers)
        if np.array_equal(new, fe.inliers) or new.sum() < MIN_MATCHES:
            break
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
        f_int, cost, it, conv, why = _levenberg_marquardt(
            z1, z2, frame.f0, f_int, max_iterations, ftol, xtol)
        if start is None:
            f_int, cost, it, conv, why = _second_start(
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


def _second_start(x1, x2, frame, z1, z2, first, max_iterations, ftol,
                  xtol):
    """
    Return the better of LM from the 8-point start and from USAC's F.

    The 8-point start's rank-2 projection can be far off when the scene
    leaves F weak; LM from it then ended in a local minimum with 6 times
    the Sampson error in 2 of 400 trials of a shallow scene
    (benchmarks/bench_fundamental.py).  USAC's F (a minimal-sample start,
    0.6 ms) is a second start; LM runs from it unless it starts at more
    than 1.5 times the first minimum.  The iterations of both are counted.
    """
    fmat, _ = magsac(x1, x2, 2.0)
    if fmat is None:
        return first
    f_int = frame.fundamental_to_internal(fmat)
    f_int /= np.linalg.norm(f_int)
    if not sampson(f_int, z1, z2, frame.f0).cost < 1.5 * first[1]:
        return first
    second = _levenberg_marquardt(z1, z2, frame.f0, f_int, max_iterations,
                                  ftol, xtol)
    best = second if second[1] < first[1] else first
    return best[:2] + (first[2] + second[2],) + best[3:]


def _levenberg_marquardt(x1, x2, f0, f_start, max_iterations, ftol, xtol):
    """
    Sec. 10.7, Steps 1-10; returns (F, J, iterations, converged, why).

    The SVD form loses a direction at equal singular values (phi = pi/4),
    and a sideways camera motion gives nearly equal ones in any isotropic
    image frame; there LM crawled (30 iterations at a ratio of 0.57 on a
    real pair).  So U, V and phi parameterize ``F_p = F N`` with the fixed
    ``N = V0 diag(1, rho, 1) V0^T`` of the start ``U0 diag(s1, s2, 0)
    V0^T``, ``rho = tan(pi/8) s1 / s2``: the start has phi = pi/8, as far
    from pi/4 as from the rank-1 end phi = 0.  J is evaluated at
    ``F = F_p N^-1`` (the Sampson error does not depend on F's scale).
    """
    u0, s0, v0t = np.linalg.svd(f_start)
    rho = np.tan(np.pi / 8) * s0[0] / max(s0[1], 1e-300)
    n_inv = v0t.T @ np.diag([1.0, 1.0 / rho, 1.0]) @ v0t
    chain = np.kron(np.eye(3), n_inv.T)         # vec(F_p N^-1) = chain vec
    u, phi, v = rank_two(f_start @ np.linalg.inv(n_inv))         # Step 1

    def evaluate(u, phi, v):
        raw = compose(u, phi, v) @ n_inv
        norm = np.linalg.norm(raw)
        fmat = raw / norm
        return fmat, sampson(fmat, x1, x2, f0), chain / norm

    fmat, cur, dchain = evaluate(u, phi, v)
    floor = 1e-28 * len(x1) * f0 ** 2
    c_rel = 1e-4
    iterations, converged, reason = 0, False, "iteration limit"
    while iterations < max_iterations:
        jac = cur.jacobian @ dchain                # dr / dvec(F_p)
        grad9 = jac.T @ cur.residuals              # Step 2 (exact gradient)
        gn9 = jac.T @ jac
        g_mat = svd_jacobian(u, v, phi)            # Step 3
        grad = g_mat.T @ grad9                     # Step 4, Eq. (10.73)
        hess = g_mat.T @ gn9 @ g_mat               # Eq. (10.77)
        scale = max(float(np.trace(hess)) / 7.0, 1e-300)
        while True:
            step = _solve(hess + c_rel * scale * np.eye(7), -grad)  # Step 5
            u_new = _rotate(step[:3], u)                           # Step 6
            v_new = _rotate(step[3:6], v)
            phi_new = phi + step[6]
            f_new, new, d_new = evaluate(u_new, phi_new, v_new)    # Steps 7-8
            same = abs(new.cost - cur.cost) <= ftol * cur.cost + floor
            if new.cost < cur.cost or same:
                break
            c_rel *= 10.0                                          # Step 9
            if c_rel > 1e16:
                new = None
                break
        if new is None:
            converged = bool(np.linalg.norm(grad) <= 1e-8 * (1 + cur.cost)
                             * np.sqrt(scale))
            reason = "no decrease of J at any damping"
            break
        moved = float(np.linalg.norm(f_new - fmat))
        u, v, phi, fmat, cur, dchain = (u_new, v_new, phi_new, f_new, new,
                                        d_new)                     # Step 10
        iterations += 1
        if same:
            converged, reason = True, "relative change of J below ftol"
            break
        if moved <= xtol:
            converged, reason = True, "change of F below xtol"
            break
        c_rel /= 10.0
    return fmat, cur.cost, iterations, converged, reason


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(a, b, rcond=None)[0]


def sampson_rms(fmat, x1, x2) -> float:
    """Return the RMS Sampson residual (px) of a pixel F on matches."""
    x1, x2 = check_matches(x1, x2, minimum=1)
    fmat = check_matrix(fmat, "fmat")
    frame = ImageFrame.of(x1, x2)
    f_int = frame.fundamental_to_internal(fmat)
    r = residuals(f_int / np.linalg.norm(f_int),
                  *frame.to_internal(x1, x2), frame.f0)
    return float(np.sqrt(np.mean(r ** 2)))
