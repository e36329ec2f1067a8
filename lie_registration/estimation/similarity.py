"""
Maximum-likelihood similarity between point sets with per-point covariances.

Conventions (stated once for the package; the other modules point here)
-----------------------------------------------------------------------
* Model: ``r'_a = s R r_a + t`` maps *source* points ``r_a`` into the
  *target* frame (``S_target_source``); N&K Eq. (2).
* Noise: independent Gaussian, ``V[r_a] = sigma^2 V0[r_a]`` and
  ``V[r'_a] = sigma^2 V0[r'_a]``.  The covariances given to the estimator are
  *normalized* (known up to the common factor sigma^2); missing ones are the
  identity (homogeneous isotropic noise).
* Cost, N&K Eqs. (8)-(9)::

      J(R, t, s) = 1/2 sum_a (e_a, W_a e_a),   e_a = r'_a - s R r_a - t,
      W_a = (s^2 R V0[r_a] R^T + V0[r'_a])^-1

* Updates: ``R <- exp([w]x) R`` (left perturbation, see so3.py),
  ``t <- t + dt``, ``s <- s + ds`` (additive scale), N&K Eq. (33).
* Parameter order of gradients, Hessians and covariances:
  ``theta = (w1, w2, w3, t1, t2, t3, s)``.  Every covariance is 7x7; a
  parameter the model holds fixed (rigid: s = 1; rotation: t = 0, s = 1)
  has zero rows and columns.
* Noise level ``sigma_hat^2 = 2 J / (3N - p)`` (p = 3, 6, 7 free
  parameters) and ``covariance = sigma_hat^2 H^-1`` with H the Gauss-Newton
  Hessian of J at the solution.  When the caller states that the input
  covariances are absolute (m^2), ``covariance_absolute = H^-1`` too.
"""

from typing import Tuple

import numpy as np

from lie_registration.estimation import so3
from lie_registration.estimation.checks import (as_covariances, as_points,
                                                check_model, check_pair,
                                                EstimationInputError, MODELS)
from lie_registration.estimation.closed_form import closed_form_params
from lie_registration.estimation.estimate import (as_initial, InitialGuess,
                                                  pull_back_hessian,
                                                  SimilarityEstimate)
from lie_registration.estimation.problem import finish, Problem
from lie_registration.estimation.sym3 import centroid
from lie_registration.estimation.threads import single_blas_thread

# Levenberg-Marquardt's limits: accepted steps, and the relative change of
# J that ends the iterations (Steps 6-7).
MAX_ITERATIONS = 100
FTOL = 1e-10


def estimate_similarity(source, target, source_cov=None, target_cov=None, *,
                        model: str = "similarity",
                        initial: InitialGuess = None,
                        max_iterations: int = MAX_ITERATIONS,
                        ftol: float = FTOL,
                        xtol: float = 1e-12,
                        absolute_covariance: bool = False,
                        validate: bool = True,
                        statistics: bool = True,
                        ) -> SimilarityEstimate:
    """
    Estimate the maximum-likelihood similarity ``target ~ s R source + t``.

    Levenberg-Marquardt on the Lie algebra (N&K Sec. 5) with the exact
    gradient of J, in centred and scaled coordinates.

    :param source: (N, 3) points r_a, N >= 3.
    :param target: (N, 3) corresponding points r'_a.
    :param source_cov: (N, 3, 3) or (3, 3) normalized covariances V0[r_a];
        None means the identity.
    :param target_cov: likewise V0[r'_a].
    :param model: "similarity" (R, t, s), "rigid" (s = 1) or "rotation"
        (t = 0, s = 1; Kanatani Sec. 10.6).
    :param initial: starting (R, t, s) as a SimilarityEstimate, a 4x4
        matrix or a tuple; None starts from the closed form (Method 1).
    :param max_iterations: limit on accepted LM steps.
    :param ftol: stop when ``|J~ - J| <= ftol * J`` (relative; Steps 6-7).
    :param xtol: stop when the step in normalized coordinates is below it.
    :param absolute_covariance: the covariances are absolute (m^2); then
        ``covariance_absolute = H^-1`` is reported too.
    :param validate: check the covariances (finite, symmetric, PSD); an
        inner loop that passes the same checked arrays again may skip it.
    :param statistics: compute H, the covariance and the degeneracy verdict
        at the solution; an inner loop that needs only (R, t, s), J and
        sigma_hat may skip it (the covariance is then zero and the hessian
        that of the last step's start).
    :returns: SimilarityEstimate in the conventions at the top of this
        module.
    :raises EstimationInputError: malformed shapes, N < 3, NaN/Inf,
        covariances that are not symmetric PSD, or s^2 R V R^T + V'
        singular.
    """
    with single_blas_thread():          # small BLAS calls: see threads.py
        return _estimate_similarity(
            source, target, source_cov, target_cov, model, initial,
            max_iterations, ftol, xtol, absolute_covariance, validate,
            statistics)


def _estimate_similarity(source, target, source_cov, target_cov, model,
                         initial, max_iterations, ftol, xtol,
                         absolute_covariance, validate, statistics):
    check_model(model)
    src = as_points(source, "source")
    tgt = as_points(target, "target")
    check_pair(src, tgt)
    n = src.shape[0]
    if validate:
        vs = as_covariances(source_cov, n, "source_cov")
        vt = as_covariances(target_cov, n, "target_cov")
    else:
        vs = None if source_cov is None else np.asarray(source_cov, float)
        vt = None if target_cov is None else np.asarray(target_cov, float)
    if not (isinstance(max_iterations, (int, np.integer))
            and max_iterations >= 0):
        raise EstimationInputError(
            f"max_iterations must be a non-negative integer, got "
            f"{max_iterations!r}")
    guess = as_initial(initial)
    if guess is None:
        guess = closed_form_params(src, tgt, model)
    return refine_similarity(src, tgt, vs, vt, guess, model=model,
                             max_iterations=max_iterations, ftol=ftol,
                             xtol=xtol,
                             absolute_covariance=absolute_covariance,
                             statistics=statistics)


def refine_similarity(source: np.ndarray, target: np.ndarray, source_cov,
                      target_cov, initial, *, model: str = "similarity",
                      max_iterations: int = MAX_ITERATIONS, ftol: float = FTOL,
                      xtol: float = 1e-12, absolute_covariance: bool = False,
                      statistics: bool = True, cov_index=None,
                      point_index=None,
                      translation_optimal: bool = False
                      ) -> SimilarityEstimate:
    """
    ``estimate_similarity`` on inputs that are already checked.

    For inner loops (registration/pipeline.py) that pass arrays they have
    validated once: float64 (N, 3) points (N >= 3, finite), covariances
    (N, 3, 3) symmetric PSD or None, a known model and ``initial`` as an
    (R, t, s) tuple.  Nothing is checked again; the LM iterations and the
    statistics are those of estimate_similarity.  ``cov_index`` = (si, ti):
    the covariances are whole clouds' and pair a has ``source_cov[si[a]]``
    and ``target_cov[ti[a]]``; ``point_index`` likewise for the points
    (problem.Problem).  ``translation_optimal``: the initial t is already
    the best at the initial (R, s) (the pipeline's gate found it), so the
    pass that would find it is skipped.
    """
    r, t, s = initial
    if model != "similarity":
        s = 1.0
    if model == "rotation":
        t = np.zeros(3)
    with single_blas_thread():
        prob = Problem(source, target, source_cov, target_cov,
                       centre=(model != "rotation"), cov_index=cov_index,
                       point_index=point_index)
        tn = prob.to_normalized(r, t, s)
        if model != "rotation" and not translation_optimal:
            tn = prob.best_translation(r, s, tn)
        return _levenberg_marquardt(prob, model, MODELS[model], r, tn, s,
                                    max_iterations, ftol, xtol,
                                    absolute_covariance, statistics)


def _levenberg_marquardt(prob: Problem, model: str, free, r, tn, s,
                         max_iterations, ftol, xtol, absolute,
                         statistics=True):
    """N&K Sec. 5, Steps 1-7, with D[H] damping and C <- 10C / C/10."""
    idx = np.asarray(free)
    ev = prob.derivatives(r, tn, s)
    if ev is None:
        i = prob.singular_point(r, s)
        raise EstimationInputError(
            f"s^2 R V R^T + V' is singular at point {i}: source_cov[{i}] and "
            f"target_cov[{i}] leave a direction with no noise at all")
    # Costs below this are rounding noise (residuals ~1e-14 in normalized
    # units), so the relative test of Steps 6-7 cannot be met exactly.
    floor = 1e-28 * ev.wtrace
    c_damp = 1e-4                                   # Step 1
    iterations = 0
    converged = False
    reason = "iteration limit"
    hessian = ev.hessian
    while iterations < max_iterations:
        g = ev.gradient[idx]                          # Step 2
        hessian = ev.hessian
        h = hessian[np.ix_(idx, idx)]
        dh = np.diag(np.diag(h))
        while True:
            delta = lm_solve(h + c_damp * dh, -g)          # Step 3, Eq. (32)
            step = np.zeros(7)
            step[idx] = delta
            r_new = so3.exp(step[:3]) @ r                # Step 4, Eq. (33)
            tn_new = tn + step[3:6]
            s_new = s + step[6]
            # The gradient and H at the new point serve the next step and
            # the statistics; a last step without statistics needs J only.
            full = statistics or iterations + 1 < max_iterations
            ev_new = (prob.derivatives(r_new, tn_new, s_new, full)
                      if s_new > 0 else None)             # Step 5
            same = (ev_new is not None and abs(ev_new.cost - ev.cost)
                    <= ftol * ev.cost + floor)
            if ev_new is not None and (ev_new.cost < ev.cost or same):
                break                                    # Step 6
            c_damp *= 10.0
            if c_damp > 1e20:
                ev_new = None
                break
        if ev_new is None:
            reason = "no decrease of J at any damping"
            converged = bool(np.linalg.norm(g) <= 1e-8 * (1 + ev.cost))
            break
        r, tn, s, ev = r_new, tn_new, s_new, ev_new      # Step 7
        iterations += 1
        if same:
            converged, reason = True, "relative change of J below ftol"
            break
        if np.linalg.norm(delta) <= xtol:
            converged, reason = True, "step below xtol"
            break
        c_damp /= 10.0
    if not statistics:
        sigma2 = 2.0 * ev.cost / (3 * prob.n - len(idx))
        return SimilarityEstimate(
            rotation=r, translation=prob.from_normalized(r, tn, s),
            scale=float(s), cost=ev.cost, noise_level=float(np.sqrt(sigma2)),
            iterations=iterations, converged=bool(converged),
            stop_reason=reason, model=model, num_points=prob.n,
            hessian=_last_hessian(prob, idx, hessian, r, s))
    return finish(prob, model, r, tn, s, iterations, converged, reason,
                  absolute, ev)


def _last_hessian(prob: Problem, idx, hessian, r, s) -> np.ndarray:
    """
    H of the last full evaluation, in original coordinates (7 x 7).

    Without statistics the last step's end point is evaluated for J only;
    the H of its start (one LM step before the end) stands in for it.
    """
    h_full = np.zeros((7, 7))
    sub = np.ix_(idx, idx)
    h_full[sub] = hessian[sub]
    return pull_back_hessian(h_full, prob.parameter_jacobian(r, s))


def lm_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return the LM step ``a^-1 b``, by least squares where ``a`` is singular."""
    try:
        return np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(a, b, rcond=None)[0]


def decoupled_similarity(source, target, source_cov=None, target_cov=None,
                         ) -> SimilarityEstimate:
    """
    Solve the paper's Method 2: Method 1's centroids and scale, ML rotation.

    The deviations ``r~`` and ``r'~ / s`` get the normalized covariances
    ``V0[r]`` and ``V0[r'] / s^2`` and the rotation is estimated by maximum
    likelihood (model "rotation"), then ``t = r'_c - s R r_c`` (N&K Sec. 6).
    Cost and noise level are J of Eq. (9) at the result; the covariance is
    that of the rotation alone.
    """
    src = as_points(source, "source")
    tgt = as_points(target, "target")
    check_pair(src, tgt)
    n = src.shape[0]
    vs = as_covariances(source_cov, n, "source_cov")
    vt = as_covariances(target_cov, n, "target_cov")
    r1, _, s = closed_form_params(src, tgt, "similarity")
    c, cp = centroid(src), centroid(tgt)
    rot = estimate_similarity(
        src - c, (tgt - cp) / s, vs, None if vt is None else vt / s ** 2,
        model="rotation", initial=(r1, np.zeros(3), 1.0))
    r = rot.rotation
    prob = Problem(src, tgt, vs, vt, centre=True)
    tn = prob.to_normalized(r, cp - s * r @ c, s)
    est = finish(prob, "rotation", r, tn, s, rot.iterations, rot.converged,
                 rot.stop_reason, absolute=False)
    est.model = "similarity"
    return est


def cost_and_gradient(source, target, source_cov=None, target_cov=None, *,
                      rotation=None, translation=None, scale: float = 1.0,
                      ) -> Tuple[float, np.ndarray]:
    """
    Return J (Eq. (9)) and its exact gradient in (w, t, s) at (R, t, s).

    In original coordinates; the gradient is with respect to the left
    perturbation of R, t and s (7 components, all models).
    """
    src = as_points(source, "source")
    tgt = as_points(target, "target")
    n = src.shape[0]
    r = np.eye(3) if rotation is None else np.asarray(rotation, float)
    t = np.zeros(3) if translation is None else np.asarray(translation,
                                                           float)
    prob = Problem(src, tgt, as_covariances(source_cov, n, "source_cov"),
                   as_covariances(target_cov, n, "target_cov"),
                   centre=False)
    tn = prob.to_normalized(r, t, scale)
    ev = prob.derivatives(r, tn, scale)
    if ev is None:
        i = prob.singular_point(r, scale)
        raise EstimationInputError(f"s^2 R V R^T + V' is singular at point "
                                   f"{i}")
    g = ev.gradient.copy()
    # back from (w, t^, s) to (w, t, s): t^ = (t + s R c - c') / L, c = 0.
    g[3:6] /= prob.length
    return ev.cost, g
