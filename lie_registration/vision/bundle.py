"""
Bundle adjustment on the Lie algebra (Kanatani, Sec. 10.8).

``bundle_adjust(problem)`` minimizes the reprojection error of Eq. (10.83)
over every camera (rotation, lens centre, chosen intrinsics) and point by
Levenberg-Marquardt as the paper's steps 1-6: Gauss-Newton second
derivatives (10.87), camera rotations updated as ``R <- exp([dw]x) R``
(Eqs. (10.88)-(10.89), cameras.py), the linear system (10.90) solved by the
Schur complement on the point blocks (schur.py).  The cost is in pixels,
``E = sum |x_pred - x_obs|^2`` (Eq. (10.83) times f0^2).

Gauge (the world frame and scale are not observable; a stated choice):

* ``"paper"`` (default): the first camera is held where it is (it defines
  the world) and the distance between the first two lens centres is held
  at its starting value (the paper's unit distance, in the problem's own
  units; the result stays in the input frame).  Camera 1's centre moves on
  that sphere (two unknowns in its tangent plane).
* ``"camera0"``: the first camera alone is held, for problems whose
  scale is observed: stereo rigs, whose second camera is an observation
  offset (formats.py's ``offsets``).
* ``"free"``: every unknown is free; the LM damping keeps the steps
  finite.  Covariances are then reported in the inner-constraint gauge of
  the points (their centroid, orientation and scale held: the similarity
  a later registration of the cloud estimates), bundle_covariance.py.

Bad input (``BundleInputError`` unless dropped; ``result.dropped`` counts):
NaN / Inf observations are dropped; points seen by fewer than two cameras
(a rig's offset camera counts as one) are dropped with their observations;
cameras left with no observation are dropped; a point behind a camera
raises (``behind="drop"`` drops those observations instead); a view graph
in several pieces raises, naming them.
"""

import time
from functools import cached_property
import numpy as np

from lie_registration.estimation.threads import blas_limit
from lie_registration.vision import cameras
from lie_registration.vision.bundle_covariance import covariances
from lie_registration.vision.bundle_model import Model, State
from lie_registration.vision.bundle_screen import BundleInputError, screen
from lie_registration.vision.problem import BundleProblem

GAUGES = ("paper", "free", "camera0")
# A fit exact to rounding: an RMS residual below this fraction of the
# largest pixel coordinate stops the iterations (a noise-free problem;
# dubrovnik-3-7-18 went on from 1.6e-13 px to 9e-14 px in 7 more steps).
ROUNDING_FLOOR = 1e-12
# Stop a creep (_creeping): decreases whose ratio from one step to the next
# is above CREEP_RATIO, once what is still to gain is below STOP_SHARE n
# sigma_hat^2.  (At 0.5 a 300-camera street, whose ratio rises to 0.51
# near the end, stopped 5 steps early, 3e-9 above the minimum.)
CREEP_RATIO = 0.9
STOP_SHARE = 1e-4


class BundleResult:
    """
    What bundle_adjust found, with uncertainties computed on first use.

    ``problem`` (the refined, screened problem), ``rms_reprojection_error``
    and ``initial_rms`` (px, per observation), ``cost`` (E, px^2),
    ``noise_level`` (sigma_hat = sqrt(E / (2 M - n)), px), ``iterations``,
    ``converged``, ``history`` (E per accepted iteration), ``gauge``,
    ``intrinsics`` (the free ones), ``camera_ids`` / ``point_ids`` (the
    input's indices of the kept cameras and points), ``dropped`` (counts),
    ``timing`` (s).  ``point_covariances`` (P, 3, 3) and
    ``camera_covariances`` (C, nc, nc; order w, t, intrinsics) are
    sigma_hat^2 times the inverse Gauss-Newton matrix in the chosen gauge
    (bundle_covariance.py).
    """

    def __init__(self, **fields):
        """Store the fields (see the class docstring)."""
        self.__dict__.update(fields)

    @cached_property
    def _covariances(self):
        with blas_limit(self._blas_threads):
            return covariances(self._model, self._state,
                               self.noise_level ** 2)

    @property
    def point_covariances(self) -> np.ndarray:
        """Return each point's 3x3 covariance (world units^2), (P, 3, 3)."""
        return self._covariances[1]

    @property
    def camera_covariances(self) -> np.ndarray:
        """Return each camera's covariance of (w, t, intrinsics)."""
        return self._covariances[0]

    def cloud(self, frame_id: str = ""):
        """Return the points as a Cloud with their covariances (absolute)."""
        from lie_registration.clouds.cloud import Cloud
        return Cloud(self.problem.points, self.point_covariances,
                     frame_id=frame_id, covariance_kind="absolute",
                     attributes={"point_id": self.point_ids})


def bundle_adjust(problem: BundleProblem, *, intrinsics=None,
                  gauge: str = "paper", max_iterations: int = 100,
                  function_tolerance: float = 1e-10,
                  initial_damping: float = 1e-5, damping: str = "additive",
                  behind: str = "raise", blas_threads: int = 1
                  ) -> BundleResult:
    """
    Refine cameras and points by LM on the Lie algebra (module docstring).

    ``intrinsics``: which camera intrinsics are unknowns, a subset of
    ("focal", "k1", "k2", "principal_point"); default ("focal", "k1",
    "k2") for the "bal" model and none (calibrated) for "pinhole".  Stops
    when ``|E~ - E| <= function_tolerance * E`` (step 6) or after
    ``max_iterations`` accepted steps; ``initial_damping`` is step 1's c,
    added to the diagonal (``damping="additive"``, Eq. (10.90)) or
    multiplying it (``"multiplicative"``, Marquardt; schur.py); the
    paper calls its 1e-4 empirical (for E in units of f0^2); with E in
    pixels the default is 1e-5, where GTSAM's LM starts too.
    Step 6's test looks back: it bounds the gain of the step just taken,
    while the minimum lies about ``dE rho / (1 - rho)`` lower still (rho
    the ratio of the last two gains).  So when that test ends the
    iterations, one final trial at the current c follows, kept only when
    it lowers E: it shrinks that remainder by the factor rho for the price
    of one step, so the result does not end a step short of an LM that
    stops by the same test.
    It also stops when the RMS residual is at the rounding level of the
    pixel coordinates (ROUNDING_FLOOR), and when LM creeps along a valley
    to a gain that is statistically negligible (``_creeping``).
    ``blas_threads`` limits BLAS threads while it runs and while the
    covariances are computed (threadpoolctl: OpenBLAS's own threads spin
    on a busy machine, even for an S of a few hundred unknowns).
    """
    t0 = time.perf_counter()
    if not isinstance(problem, BundleProblem):
        raise BundleInputError(f"problem must be a BundleProblem, got "
                               f"{type(problem).__name__}")
    if gauge not in GAUGES:
        raise BundleInputError(f"gauge must be one of {GAUGES}, got "
                               f"{gauge!r}")
    if damping not in ("additive", "multiplicative"):
        raise BundleInputError(f"damping must be 'additive' or "
                               f"'multiplicative', got {damping!r}")
    try:
        names = cameras.check_intrinsics(intrinsics, problem.camera_model)
    except ValueError as err:
        raise BundleInputError(str(err)) from None
    prob, cam_ids, pt_ids, dropped = screen(problem, behind)
    model = Model(prob, names, gauge)
    state = State(prob)
    t1 = time.perf_counter()
    unknowns = (model.nc * prob.n_cameras - int(model.fixed.sum()) +
                3 * prob.n_points -
                ((6 if model.rig else 7) if gauge == "free" else 0))
    m = prob.n_observations
    n_free = 2 * m - unknowns
    with blas_limit(blas_threads):
        out = _iterate(model, state, max_iterations, function_tolerance,
                       float(initial_damping), damping, unknowns, n_free)
    state, res, cost, history, iterations, converged, t_setup = out
    refined = model.problem(state, prob)
    return BundleResult(
        problem=refined, rms_reprojection_error=float(np.sqrt(cost / m)),
        initial_rms=float(np.sqrt(history[0] / m)), cost=cost,
        noise_level=float(np.sqrt(cost / n_free)) if n_free > 0 else
        float("nan"), iterations=iterations, converged=converged,
        history=np.array(history), gauge=gauge, intrinsics=names,
        camera_ids=cam_ids, point_ids=pt_ids, dropped=dropped,
        timing=dict(setup=t_setup + t1 - t0,
                    total=time.perf_counter() - t0),
        _model=model, _state=state, _blas_threads=blas_threads)


def _creeping(change, last, cost, unknowns, n_free) -> bool:
    """
    Return whether LM creeps along a valley to a negligible gain.

    The decrease per step shrinks by less than a tenth (a ratio above
    CREEP_RATIO: linear convergence that would take hundreds of steps) and
    the decrease still to come, ``dE rho / (1 - rho)`` with ``rho`` the
    ratio of the last two decreases, is below STOP_SHARE of
    ``n sigma_hat^2``: the estimate is then nearer the minimum than 1 % of
    the minimum's own standard error (``E - E_min = sigma^2 d^2`` for a
    Mahalanobis distance d, whose square has the expectation n at the
    minimum).
    """
    if not (n_free > 0 and np.isfinite(last) and last > 0):
        return False
    rho = change / last
    if not CREEP_RATIO < rho < 1.0:
        return False
    sigma2 = cost / n_free
    return change * rho / (1.0 - rho) < STOP_SHARE * unknowns * sigma2


def _sum_squares(res: np.ndarray) -> float:
    flat = res.ravel()
    return float(flat @ flat)


def _iterate(model, state, max_iterations, function_tolerance, damping,
             mode, unknowns, n_free):
    """Run steps 1-6 from ``state``; return what bundle_adjust reports."""
    t0 = time.perf_counter()
    res, parts = model.residuals(state)
    cost = _sum_squares(res)
    history = [cost]
    floor = len(res) * (ROUNDING_FLOOR * max(
        float(np.max(np.abs(model.obs))), 1.0)) ** 2
    converged, iterations, last, settled = cost <= floor, 0, np.inf, False
    t_setup = time.perf_counter() - t0
    while iterations < max_iterations and not converged:
        normal = model.linearize(state, res, parts)          # step 2
        step = _lm_step(model, state, normal, cost, damping, mode)
        if step is None:            # no step lowers E: a stationary point
            converged = True
            break
        trial, t_res, t_cost, damping = step                 # steps 3-5
        iterations += 1                                      # step 6
        change = cost - t_cost
        state, res, cost = trial, t_res, t_cost
        parts = None                 # linearize projects again
        model.moved_basis(state)
        history.append(cost)
        # Step 6's c <- c / 10.  (More's gain-ratio rule, c kept for a
        # fair prediction, was measured: 9 against 5 iterations on
        # Balbianello, 52 against 13 on dubrovnik-3-7-18.)
        damping = max(damping / 10.0, 1e-12)
        settled = change <= function_tolerance * max(cost, 1e-300)
        converged = (settled or cost <= floor
                     or _creeping(change, last, cost, unknowns, n_free))
        last = change
    if settled and cost > floor and iterations < max_iterations:
        # The final step (bundle_adjust's docstring): one trial at the
        # current c, kept only when it lowers E.
        step = _lm_step(model, state, model.linearize(state, res, parts),
                        cost, damping, mode, retry=False)
        if step is not None and step[2] < cost:
            state, res, cost = step[:3]
            model.moved_basis(state)
            iterations += 1
            history.append(cost)
    return state, res, cost, history, iterations, converged, t_setup


def _lm_step(model, state, normal, cost, damping, mode, retry=True):
    """
    Return steps 3-5's (state, residuals, E, c) of a trial that lowers E.

    The damping c is multiplied by 10 after each trial that does not lower
    E (step 5); None when c passes 1e16 (no step lowers E) or, with
    ``retry`` False, when the first trial does not lower E.
    """
    while damping <= 1e16:
        trial, t_res, t_cost = model.trial(state, normal, damping, mode)
        if np.isfinite(t_cost) and t_cost <= cost:
            return trial, t_res, t_cost, damping
        if not retry:
            return None
        damping *= 10.0
    return None
