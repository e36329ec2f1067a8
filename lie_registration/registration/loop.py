"""
The associate-and-estimate loop: pairs under the estimate, one ML step.

``associate_and_estimate`` alternates symmetric nearest-neighbour pairs
(association.py) within a pair distance that follows the residuals, the
chi-square gate (correspondence.gate) and one Levenberg-Marquardt step of
the ML estimator (estimation/similarity.py) on those pairs, accelerated
by Anderson's extrapolation (anderson.py), until the pairs and the
estimate stop changing: a fixed point of association.  ``settle`` is the
pipeline's stage around it: KISS-ICP's rigid start, its rounds while the
scale moves, the loop to convergence and the full ML solve on the settled
pairs (``estimate_on``); ``estimate`` is the one call into the estimator
that every stage shares.
"""

import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from lie_registration.estimation import so3
from lie_registration.estimation.checks import (check_index_pairs,
                                                check_pair,
                                                EstimationInputError, MODELS)
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.sym3 import FULL9
from lie_registration.estimation.similarity import (MAX_ITERATIONS,
                                                    refine_similarity)
from lie_registration.registration import kernels
from lie_registration.registration.anderson import Anderson
from lie_registration.registration.association import Pairs
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.correspondence import gate_inflation
from lie_registration.registration.errors import RegistrationError
from lie_registration.registration.hopeless import no_overlap_in_sight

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
# The source is voxelized at voxel / s at the scale of the round that
# settled it, and again (REVOXELIZATIONS times at most) while the loop's
# scale ends elsewhere (prepared.REVOXEL_TOLERANCE).
REVOXELIZATIONS = 2
# The approach, the first round (ROUND_ITERATIONS at most), queries every
# COARSE_STRIDE-th point of each cloud (clouds of at least COARSE_STRIDE *
# COARSE_POINTS points, in voxel order: an even thinning) against the
# whole other cloud, until its first small step; the loop then goes on
# with every point and its own stopping rule: the early iterations only
# bring the clouds into their basin, and the fixed point is that of all
# the points.  Not after a global start: good to about a voxel on a
# partial overlap (bench_global's fragments), its first round is no
# approach but the search for the basin; thinned, that round lost 4 of
# bench_global's 300 starts (seed 11) that every point brought home.
COARSE_STRIDE = 4
COARSE_POINTS = 500


@dataclass
class Fit:
    """What the associate-and-estimate stage hands on (pipeline.py)."""

    state: "LoopState"              # the loop's last pairs and estimate
    final: SimilarityEstimate       # the full ML solve on those pairs
    kiss_pose: SimilarityEstimate   # KISS-ICP's first rigid alignment
    iterations: int                 # outer iterations in all
    scale_settled: bool


def settle(prob, start: SimilarityEstimate, front, approach=True) -> Fit:
    """
    KISS-ICP from ``start``, the loop until the pairs settle, the ML solve.

    KISS-ICP is rigid: when the ML stage finds a scale change, KISS-ICP
    runs again on the rescaled source, and so on until the scale settles
    (a scale error of 20 % moves points 30 m away by 6 m, beyond the
    nearest-neighbour basin of a single rigid start).  ``front`` is the
    KissFrontEnd (correspondence.py).  ``approach``: the first round on
    thinned queries (COARSE_STRIDE); a global start leaves it out.
    """
    cfg, timing = prob.cfg, prob.timing

    def kiss(guess):
        # KISS-ICP downsamples again (1.5 and 0.5 of its voxel), so the
        # preprocessed clouds serve as well as the raw ones, 2x faster.
        t0 = time.perf_counter()
        pose = front.align(prob.src.points, prob.tgt.points, guess)
        timing["kiss_icp"] += time.perf_counter() - t0
        return pose

    def loop(guess, max_iterations, max_distance=None, gated=False,
             subsets=(None, None)):
        return associate_and_estimate(
            prob, guess,
            3.0 * front.sigma if max_distance is None else max_distance,
            max_iterations, gated, confirm=1 if subsets[0] is not None
            else 2, subsets=subsets)

    current = kiss_pose = kiss(start)
    total, state = 0, None
    similarity = cfg.estimation.model == "similarity"
    coarse = (coarse_subsets(len(prob.src.points), len(prob.tgt.points))
              if approach else (None, None))
    for _ in range(KISS_ROUNDS - 1 if similarity
                   else int(coarse[0] is not None)):
        trial = loop(current, ROUND_ITERATIONS, subsets=coarse)
        total += trial.iterations
        moved = abs(trial.estimate.scale - current.scale)
        if not similarity or moved <= RESCALE_THRESHOLD * current.scale:
            state = trial
            break
        # A scale still moving: KISS-ICP starts again from the rescaled
        # source, and the rounds after the approach see every point.
        current, coarse = kiss(trial.estimate), (None, None)
    scale_settled = state is not None or not similarity
    if state is not None and prob.revoxelize_source(state.estimate.scale):
        current, state = state.estimate, None   # new source: associate anew
    if state is None:
        state = loop(current, max(1, OUTER_ITERATIONS - total))
        total += state.iterations
    elif coarse[0] is not None or not state.converged:
        # The scale has settled: go on where the trial round stopped, with
        # its pair distance and its gate (no fresh ungated association),
        # on every point.
        state = loop(state.estimate, max(1, OUTER_ITERATIONS - total),
                     state.max_distance, gated=True)
        total += state.iterations
    # The round's scale is a few percent from the loop's final one (it
    # settled within RESCALE_THRESHOLD a round, not at the fixed point):
    # a source voxelized 4 % finer than the target, relative to the scene,
    # is 4 % denser and biased the scale by -0.2 % on the scanned object.
    for _ in range(REVOXELIZATIONS if similarity else 0):
        if not prob.revoxelize_source(state.estimate.scale):
            break
        state = loop(state.estimate, max(ROUND_ITERATIONS,
                                         OUTER_ITERATIONS - total),
                     state.max_distance, gated=True)
        total += state.iterations
    t0 = time.perf_counter()
    final = estimate_on(prob, state.pairs, state.estimate)
    timing["estimation"] += time.perf_counter() - t0
    return Fit(state, final, kiss_pose, total, scale_settled)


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
                           gated=False, confirm=2,
                           drift=True, subsets=(None, None)) -> LoopState:
    """
    Alternate symmetric nearest-neighbour pairs, gating and one LM step.

    The pair distance starts at KISS-ICP's 3 sigma and follows 3x the RMS
    residual down to ``DISTANCE_FLOOR`` voxels.  The first association is
    not gated unless ``gated`` (``current`` then carries sigma_hat).  Stops
    when the pair set and the estimate stop changing (or the estimate
    ``confirm`` times in a row).  With ``drift``, those small steps must
    also add up to a small change: a steady creep of steps each within a
    standard deviation (the edge pairs of a partial overlap pulling it
    along a wall) is not a fixed point, and runs on to the iteration
    limit, which the verdict and the global fallback see.  ``subsets``:
    (source, target) rows that query (prob.associate), None: all.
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
    for iteration in range(1, max_iterations + 1):
        t0 = time.perf_counter()
        pairs = prob.associate(current, max_distance,
                               gate_inflation(est, prob.absolute),
                               subsets=subsets)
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
        est = estimate(prob.src.points, prob.tgt.points, prob.src_cov,
                       prob.tgt_cov, cfg, *_best_start(current, pairs, cfg),
                       prob.absolute, 1, statistics=False, pairs=(si, ti))
        timing["estimation"] += time.perf_counter() - t0
        same = prev is not None and _same_pairs(prev, pairs)
        prev = pairs
        small = _small(est, current, prob.voxel)
        stable = stable + 1 if small else 0
        if stable == 1:
            anchor = current          # where the run of small steps began
        # The next estimate: Anderson's extrapolation of the plain steps
        # (anderson.py), the plain step where it is refused.
        current = accel.step(current, est) or est
        rms = np.sqrt(_residual_sum(prob, pairs, est) / len(si))
        max_distance = float(np.clip(3.0 * rms, floor, max_distance))
        state = LoopState(est, pairs, iteration, False,
                          "outer iteration limit", max_distance)
        if small and same:
            state.converged, state.reason = True, ("pairs and estimate "
                                                   "unchanged")
            break
        if stable >= confirm and (not drift
                                  or _small(est, anchor, prob.voxel)):
            state.converged, state.reason = True, (
                "estimate unchanged (pair set still changes at the gate "
                "boundary)")
            break
        hopeless = no_overlap_in_sight(prob, iteration, est, si, ti)
        if hopeless:
            state.reason = hopeless
            break
    return state


def approach_rows(num_points: int) -> Optional[np.ndarray]:
    """Return the approach's query rows of a cloud, None: too small to thin."""
    if num_points < COARSE_STRIDE * COARSE_POINTS:
        return None
    return np.arange(0, num_points, COARSE_STRIDE)


def coarse_subsets(num_source: int, num_target: int) -> tuple:
    """Return the approach's query rows of each cloud, (None, None): all."""
    rows = (approach_rows(num_source), approach_rows(num_target))
    return rows if all(r is not None for r in rows) else (None, None)


def _best_start(current, pairs: Pairs, cfg):
    """
    Return (start, whether its translation is the best at its R and s).

    The gate summed W and W e over the pairs it kept (Pairs): the best
    translation is then ``t + (sum W)^-1 sum W e``, without a pass of its
    own (estimation/problem.py's best_translation finds the same).
    """
    if pairs.translation_sums is None or cfg.estimation.model == "rotation":
        return current, False
    w_sum, we_sum = pairs.translation_sums
    step = np.linalg.solve(w_sum[FULL9].reshape(3, 3), we_sum)
    return SimilarityEstimate(rotation=current.rotation,
                              translation=current.translation + step,
                              scale=current.scale, model=current.model), True


def estimate(src, tgt, src_cov, tgt_cov, cfg, start, optimal, absolute,
             max_iterations, statistics=True, pairs=None):
    """
    ML estimate on pairs (points and covariances checked before).

    ``optimal``: the start's translation is the best at its R and s
    (refine_similarity's translation_optimal).  ``pairs`` = (si, ti): the
    points and covariances are whole clouds' and pair a is ``src[si[a]]``,
    ``tgt[ti[a]]`` with ``src_cov[si[a]]``, ``tgt_cov[ti[a]]``
    (refine_similarity, nothing gathered); None: pair a is point a.
    """
    e = cfg.estimation
    try:
        # Points and covariances were checked once, when the clouds were
        # made: no second validation per outer iteration.
        if pairs is None:
            check_pair(src, tgt)
        else:
            check_index_pairs(src, tgt, *pairs)
        return refine_similarity(
            src, tgt, src_cov, tgt_cov,
            (start.rotation, start.translation, start.scale), model=e.model,
            max_iterations=max_iterations,
            absolute_covariance=absolute, statistics=statistics,
            cov_index=pairs, point_index=pairs, translation_optimal=optimal)
    except EstimationInputError as err:
        raise RegistrationError(f"estimation failed: {err}") from None


def min_pairs(cfg: RegistrationConfig) -> int:
    """Return the fewest pairs the model's parameters need."""
    return max(3, len(MODELS[cfg.estimation.model]))


def _change(a: SimilarityEstimate, b: SimilarityEstimate):
    return (float(so3.angle(a.rotation @ b.rotation.T)),
            float(np.linalg.norm(a.translation - b.translation)),
            abs(a.scale - b.scale))


def _small(est: SimilarityEstimate, previous: SimilarityEstimate,
           voxel: float) -> bool:
    """Whether the change from ``previous`` is within the loop's tolerances."""
    change = _change(est, previous)
    return _in_sd(est, previous) <= PRECISION_TOLERANCE or (
        change[0] <= ROTATION_TOLERANCE
        and change[1] <= TRANSLATION_TOLERANCE * voxel
        and change[2] <= SCALE_TOLERANCE)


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


def _residual_sum(prob, pairs: Pairs, est: SimilarityEstimate) -> float:
    """Return the sum of the pairs' squared distances under est."""
    run = (kernels.residual_sum if kernels.enabled()
           else kernels.residual_sum_numpy)
    return run(prob.src.points, prob.tgt.points, pairs.source, pairs.target,
               est.scale * est.rotation, est.translation)


def _same_pairs(a, b) -> bool:
    return (len(a.source) == len(b.source)
            and np.array_equal(a.source, b.source)
            and np.array_equal(a.target, b.target))


def estimate_on(prob, pairs: Pairs, start) -> SimilarityEstimate:
    """Solve the full ML estimate on the given pairs."""
    return estimate(prob.src.points, prob.tgt.points, prob.src_cov,
                    prob.tgt_cov, prob.cfg, start, False, prob.absolute,
                    MAX_ITERATIONS, pairs=(pairs.source, pairs.target))
