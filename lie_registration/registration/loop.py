"""
The associate-and-estimate loop: pairs under the estimate, one ML step.

``associate_and_estimate`` alternates symmetric nearest-neighbour pairs
(association.py) within a pair distance that follows the residuals, the
chi-square gate (correspondence.gate) and one Levenberg-Marquardt step of
the ML estimator (estimation/similarity.py) on those pairs, accelerated
by Anderson's extrapolation (anderson.py), until the pairs and the
estimate stop changing: a fixed point of association.  ``estimate_on``
is the full ML solve on settled pairs; ``estimate`` the one call into the
estimator that every stage shares.
"""

import time
from dataclasses import dataclass

import numpy as np

from lie_registration.estimation import so3
from lie_registration.estimation.checks import (check_pair,
                                                EstimationInputError, MODELS)
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.similarity import (MAX_ITERATIONS,
                                                    refine_similarity)
from lie_registration.registration.anderson import Anderson
from lie_registration.registration.association import Pairs
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.correspondence import gate_inflation
from lie_registration.registration.errors import RegistrationError

# The outer loop stops after OUTER_ITERATIONS, or when the estimate changes
# by less than these (rotation rad, translation voxels, scale), or by less
# than PRECISION_TOLERANCE of its standard deviations (given its pairs, a
# lower bound of the real ones: iterating further moves it less than its
# error).
OUTER_ITERATIONS = 50
ROTATION_TOLERANCE = 1e-4
TRANSLATION_TOLERANCE = 0.01
SCALE_TOLERANCE = 1e-5
PRECISION_TOLERANCE = 1.0
# The pair distance shrinks with the residuals (3 RMS), not below this many
# voxels.
DISTANCE_FLOOR = 2.0
# Similarity model: KISS-ICP runs again on the rescaled source while the
# ML stage still changes the scale by more than RESCALE_THRESHOLD
# (relative), every ROUND_ITERATIONS outer iterations, KISS_ROUNDS times
# at most in all (pipeline.py).
KISS_ROUNDS = 4
ROUND_ITERATIONS = 5
RESCALE_THRESHOLD = 0.005


@dataclass
class LoopState:
    """State of the associate-and-estimate loop."""

    estimate: SimilarityEstimate
    pairs: Pairs
    iterations: int
    converged: bool
    reason: str
    max_distance: float


def associate_and_estimate(prob, current, max_distance, max_iterations,
                           gated=False) -> LoopState:
    """
    Alternate symmetric nearest-neighbour pairs, gating and one LM step.

    The pair distance starts at KISS-ICP's 3 sigma and follows 3x the RMS
    residual down to ``DISTANCE_FLOOR`` voxels.  The first association is
    not gated unless ``gated`` (``current`` then carries sigma_hat).  Stops
    when the pair set and the estimate stop changing (or the estimate twice
    in a row).
    """
    cfg, timing = prob.cfg, prob.timing
    floor = DISTANCE_FLOOR * prob.voxel
    est = current if gated else None
    prev = None
    stable = 0
    radius = float(np.sqrt(np.mean(np.sum(prob.src.points ** 2, axis=1))))
    accel = Anderson(current, radius * current.scale)
    state = LoopState(current, None, 0, False, "outer iteration limit",
                      max_distance)
    mapped = current.apply(prob.src.points)
    for iteration in range(1, max_iterations + 1):
        t0 = time.perf_counter()
        pairs = prob.associate(current, max_distance,
                               gate_inflation(est, prob.absolute), mapped)
        timing["association"] += time.perf_counter() - t0
        if len(pairs.source) < min_pairs(cfg):
            raise RegistrationError(
                f"only {len(pairs.source)} point pairs within "
                f"{max_distance:.3g} m after gating: the clouds do not "
                f"overlap under the current estimate")
        t0 = time.perf_counter()
        # One LM step per association (as ICP and GICP take one Gauss-
        # Newton step); the full ML solve runs once the pairs have settled.
        si, ti = pairs.source, pairs.target
        est = estimate(prob.src.points[si], prob.tgt.points[ti],
                       prob.src_cov, prob.tgt_cov, cfg, current,
                       prob.absolute, 1, statistics=False,
                       cov_index=(si, ti))
        timing["estimation"] += time.perf_counter() - t0
        change = _change(est, current)
        within = _in_sd(est, current) <= PRECISION_TOLERANCE
        same = prev is not None and _same_pairs(prev, pairs)
        prev = pairs
        # The next estimate: Anderson's extrapolation of the plain steps
        # (anderson.py), the plain step where it is refused.
        current = accel.step(current, est) or est
        mapped = est.apply(prob.src.points)
        residual = np.linalg.norm(prob.tgt.points[ti] - mapped[si], axis=1)
        if current is not est:
            mapped = current.apply(prob.src.points)
        max_distance = float(np.clip(3.0 * np.sqrt(np.mean(residual ** 2)),
                                     floor, max_distance))
        state = LoopState(est, pairs, iteration, False,
                          "outer iteration limit", max_distance)
        small = within or (change[0] <= ROTATION_TOLERANCE
                           and change[1] <= TRANSLATION_TOLERANCE * prob.voxel
                           and change[2] <= SCALE_TOLERANCE)
        stable = stable + 1 if small else 0
        if small and same:
            state.converged, state.reason = True, ("pairs and estimate "
                                                   "unchanged")
            break
        if stable >= 2:
            state.converged, state.reason = True, (
                "estimate unchanged (pair set still changes at the gate "
                "boundary)")
            break
    return state


def estimate(src, tgt, src_cov, tgt_cov, cfg, start, absolute,
             max_iterations, statistics=True, cov_index=None):
    """
    ML estimate on pairs (points and covariances checked before).

    ``cov_index`` = (si, ti): the covariances are whole clouds' and pair a
    has ``src_cov[si[a]]``, ``tgt_cov[ti[a]]`` (refine_similarity).
    """
    e = cfg.estimation
    try:
        # Points and covariances were checked once, when the clouds were
        # made: no second validation per outer iteration.
        check_pair(src, tgt)
        return refine_similarity(
            src, tgt, src_cov, tgt_cov,
            (start.rotation, start.translation, start.scale), model=e.model,
            max_iterations=max_iterations,
            absolute_covariance=absolute, statistics=statistics,
            cov_index=cov_index)
    except EstimationInputError as err:
        raise RegistrationError(f"estimation failed: {err}") from None


def min_pairs(cfg: RegistrationConfig) -> int:
    """Return the fewest pairs the model's parameters need."""
    return max(3, len(MODELS[cfg.estimation.model]))


def _change(a: SimilarityEstimate, b: SimilarityEstimate):
    return (float(so3.angle(a.rotation @ b.rotation.T)),
            float(np.linalg.norm(a.translation - b.translation)),
            abs(a.scale - b.scale))


def _in_sd(est: SimilarityEstimate, previous: SimilarityEstimate) -> float:
    """
    Return the change from ``previous`` in standard deviations of ``est``.

    ``sqrt(d^T H d) / sigma_hat`` with d = (w, t, s) of the change and H
    the Gauss-Newton Hessian at est: the Mahalanobis length of the change
    under the covariance given the pairs.
    """
    if est.noise_level <= 0:
        return np.inf
    d = np.concatenate([so3.log(est.rotation @ previous.rotation.T),
                        est.translation - previous.translation,
                        [est.scale - previous.scale]])
    return float(np.sqrt(max(d @ est.hessian @ d, 0.0)) / est.noise_level)


def _same_pairs(a, b) -> bool:
    return (len(a.source) == len(b.source)
            and np.array_equal(a.source, b.source)
            and np.array_equal(a.target, b.target))


def estimate_on(prob, pairs: Pairs, start) -> SimilarityEstimate:
    """Solve the full ML estimate on the given pairs."""
    si, ti = pairs.source, pairs.target
    return estimate(prob.src.points[si], prob.tgt.points[ti], prob.src_cov,
                    prob.tgt_cov, prob.cfg, start, prob.absolute,
                    MAX_ITERATIONS, cov_index=(si, ti))
