"""
The uncertainty of a registration whose pairs were found by association.

With pairs found by nearest neighbours the estimate is not the solution of
one fixed least-squares problem but a fixed point: theta = argmin
J(theta; P(theta)), the pairs P depending on theta itself.  Two things then
make ``sigma_hat^2 H^-1`` (the ML covariance *given the pairs*) too small,
by 4-50x on sampled surfaces (measured: benchmarks/bench_trust.py):

1. **Re-association lowers the restoring force.**  Move the source by
   delta and the nearest neighbours move with it wherever the surface is
   sampled more densely than its noise (the closest of the noisy target
   points is the one displaced towards the query), so the gradient with
   re-associated pairs grows by A delta with A much smaller than H: 0.1-0.4
   H here when the noise is comparable to the voxel.  The linearised
   estimator is theta_hat - theta = -A^-1 sum_a psi_a, not -H^-1 sum psi.
   A is measured as a central difference of the gradient over
   re-associated pairs, ``A[:, k] = (g(theta + h e_k) - g(theta - h e_k))
   / 2h``, with steps of half a voxel (the association is piecewise
   constant: the secant spans several pair changes); this is Censi's
   point (ICP covariance must differentiate through the correspondences)
   carried to our cost.
2. **Residuals are correlated.**  Neighbouring pairs share a stretch of
   surface and its sampling; the spread of ``sum_a psi_a`` is measured by
   grouping the pairs in cells of a coarse grid over the target and taking
   ``B = C/(C-1) sum_c G_c G_c^T`` (estimation/sandwich.py), plus what
   the tilt of the pair model's fitted normals adds where pairs reach
   across a sparse sampling (the rings of a spinning LiDAR).

The covariance is ``A^-1 B A^-T + b b^T``: the sandwich of an M-estimator
with the association inside its estimating equation, and the square of
the displacement b by the pull of the pairs' along-surface offsets, a bias
no spread shows (both terms: sampling_terms.py).  It is what ``estimate.
covariance`` and the node's PoseWithCovariance carry; the ML covariance
given the pairs stays in ``RegistrationResult.covariance_given_pairs``.
When A is not positive definite the estimate is not a stable fixed point
of the association (a slope of the cost, not a basin): reported for the
verdict.
"""

import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from lie_registration.clouds.kernels import bounds
from lie_registration.estimation import so3
from lie_registration.estimation.checks import MODELS
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.sandwich import pair_gradients
from lie_registration.registration.sampling_terms import (
    held_displacement, SamplingTerms, TILT_CELL)

# Stiffness left by re-association is floored at this fraction of H's.
MIN_STIFFNESS = 0.01
# A stiffness measured on the subsample that comes out below this fraction
# of H's in some direction is measured again on RETRY_FACTOR times the
# queries: 1,500 queries made two right street pairs of 200 (20k-point
# scans, bench_batch) "failed" with rotation deviations of 2.8-4.0 deg for
# errors of 0.06-0.14 deg (ratios 0.018 and -0.68, the subsample's noise);
# measured again they are ok / suspect.  Rare, so the common case keeps
# the small subsample's cost.
RETRY_RATIO = 0.1
RETRY_FACTOR = 4


@dataclass
class Uncertainty:
    """The covariance of a registration and what went into it."""

    covariance: np.ndarray           # (7, 7) A^-1 B A^-T + b b^T, (w, t, s)
    stiffness: np.ndarray            # (7, 7) A, re-associated
    groups: int                      # cells the pairs fell into
    stable: bool                     # A's symmetric part positive definite
    stiffness_ratio: float           # min eig of L^-1 A L^-T, H = L L^T
    newton_step: np.ndarray          # (7,) -A^-1 g: to the fixed point
    # (7, 7) A^-1 B A^-T alone: the spread of the fit, what the verdict's
    # precision test judges (verdict.precision_evidence).
    spread: Optional[np.ndarray] = None
    terms_seconds: float = 0.0       # seconds the sampling terms took


def grid_groups(points: np.ndarray, cell: float) -> np.ndarray:
    """Return an integer label per point: its cell of a grid of ``cell`` m."""
    keys = np.floor(np.asarray(points) / cell).astype(np.int64)
    if not len(keys):
        return np.zeros(0, dtype=np.int64)
    lo, hi = bounds(keys)
    keys -= lo
    span = hi - lo + 1
    packed = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    if np.prod(span.astype(float)) <= 8.0 * len(packed):
        # The rank of each occupied cell, as np.unique's inverse numbers
        # them, without its sort.
        occupied = np.bincount(packed) > 0
        return (np.cumsum(occupied) - 1)[packed]
    _, labels = np.unique(packed, return_inverse=True)
    return labels.ravel()


def perturbed(est: SimilarityEstimate, step: np.ndarray
              ) -> SimilarityEstimate:
    """Move an estimate by a (w, t, s) step: exp([w]x) R, t + dt, s + ds."""
    return SimilarityEstimate(rotation=so3.exp(step[:3]) @ est.rotation,
                              translation=est.translation + step[3:6],
                              scale=est.scale + step[6], model=est.model)


def association_covariance(source: np.ndarray, target: np.ndarray,
                           source_cov: np.ndarray, target_cov: np.ndarray,
                           estimate: SimilarityEstimate,
                           associate: Callable, *, voxel: float,
                           cell: float, hessian: np.ndarray,
                           queries: int = 1500, seed: int = 0,
                           stiffness: Optional[np.ndarray] = None,
                           planes=(None, None)) -> Uncertainty:
    """
    Return the covariance of a fixed point of association (module doc).

    :param source: (N, 3) source points (all of them, not only paired).
    :param target: (M, 3) target points.
    :param source_cov: (N, 3, 3) the covariances the estimate used (pair
        model included); any common scale.
    :param target_cov: (M, 3, 3) likewise.
    :param estimate: the final estimate.
    :param associate: ``associate(estimate, subsets=(src_idx, tgt_idx),
        gated=True) -> (source_idx, target_idx)``: the pipeline's
        association rule (distance, symmetry, gate) frozen at its final
        settings, the queries of each direction restricted to the subsets
        (None: all), the chi-square gate applied or not.
    :param voxel: the voxel size (m, target units): sets the steps.
    :param cell: edge of the grid cells that group pairs (m, target units).
    :param hessian: the Gauss-Newton H of J at the estimate (7, 7, zero rows
        for fixed parameters) on all pairs.
    :param queries: A is measured with at most this many queries per
        direction (a random subsample): A = H (H_sub^-1 A_sub), the loss of
        stiffness measured on the subsample and applied to all pairs.
    :param stiffness: A measured before (at an estimate this one is a
        Newton step from); None measures it here.
    :param planes: the (source, target) sampling_terms.Planes of the
        clouds' pair models (None: a cloud without one).
    :returns: Uncertainty.
    """
    idx = np.asarray(MODELS[estimate.model])

    def gradient(est, pairs, groups, count):
        # The pairs' gradients at est summed by group (uncertainty's cells,
        # a finite difference's two pair sets).
        return pair_gradients(source, target, source_cov, target_cov, est,
                              pairs, groups, count)

    pairs = associate(estimate, (None, None))
    labels = grid_groups(target[pairs[1]], cell)
    count = int(labels.max()) + 1 if len(labels) else 0
    sums = gradient(estimate, pairs, labels, count)[idx]
    meat = (sums @ sums.T) * (count / max(count - 1.0, 1.0))
    terms = part = None
    t0 = time.perf_counter()
    if any(p is not None for p in planes):
        # The sampling terms: F on all pairs, the rest on a random
        # subsample of the stiffness's size (sampling_terms.py).
        terms = SamplingTerms(source, target, source_cov, target_cov,
                              estimate, pairs, planes)
        rows = np.random.default_rng(seed).permutation(len(pairs[0]))[
            :2 * queries]
        part = terms if len(rows) == len(pairs[0]) else terms.subset(rows)
        tilt = grid_groups(target[part.rows[1]], TILT_CELL * voxel)
        meat = meat + part.tilt_meat(
            tilt, count and int(tilt.max()) + 1,
            len(rows) / max(len(pairs[0]), 1))[np.ix_(idx, idx)]
    seconds = time.perf_counter() - t0
    h = hessian[np.ix_(idx, idx)]
    if stiffness is not None:
        stiff = stiffness
        a, ratio = regularized(stiff[np.ix_(idx, idx)], h)
    else:
        stiff = _stiffness(source, target, estimate, associate, gradient,
                           idx, voxel, hessian, queries, seed)
        a, ratio = regularized(stiff[np.ix_(idx, idx)], h)
        if not ratio >= RETRY_RATIO and max(len(source), len(target)) > \
                queries:
            stiff = _stiffness(source, target, estimate, associate,
                               gradient, idx, voxel, hessian,
                               RETRY_FACTOR * queries, seed + 1)
            a, ratio = regularized(stiff[np.ix_(idx, idx)], h)
    stable = ratio > 0
    a_inv = np.linalg.inv(a)
    cov = np.zeros((7, 7))
    t0 = time.perf_counter()
    bias = np.zeros(len(idx)) if terms is None else \
        _bias(terms, part, a, idx, _steps(source, estimate, voxel))
    seconds += time.perf_counter() - t0
    sub = a_inv @ meat @ a_inv
    cov[np.ix_(idx, idx)] = 0.5 * (sub + sub.T)
    spread = cov.copy()
    cov[np.ix_(idx, idx)] += np.outer(bias, bias)
    newton = np.zeros(7)
    newton[idx] = -a_inv @ sums.sum(axis=1)
    return Uncertainty(cov, stiff, count, stable, ratio, newton, spread,
                       seconds)


def _stiffness(source, target, estimate, associate, gradient, idx, voxel,
               hessian, queries, seed) -> np.ndarray:
    """Measure A = H (H_sub^-1 A_sub) by central differences (subsample)."""
    rng = np.random.default_rng(seed)
    subsets = tuple(None if len(p) <= queries else
                    np.sort(rng.choice(len(p), queries, replace=False))
                    for p in (source, target))
    # The chi-square gate is left out here: pairs crossing a hard gate make
    # the gradient jump (measured: a stiffness of -0.9 H where the
    # distance-bounded pairs give 0.9 H), which is no slope of the fit.
    # The loss of stiffness is a ratio on the ungated subsample, applied to
    # the H of the gated pairs.
    base = associate(estimate, subsets, False)
    steps = _steps(source, estimate, voxel)
    a_sub = np.zeros((7, 7))
    h_sub = np.zeros((7, 7))

    def both(est):
        # The gradient on the pairs re-associated at est and on the base
        # pairs, from one pass over the pairs' gradients.
        new = associate(est, subsets, False)
        which = np.ones(len(new[0]) + len(base[0]), dtype=np.int64)
        which[:len(new[0])] = 0
        g = gradient(est, (np.concatenate([new[0], base[0]]),
                           np.concatenate([new[1], base[1]])), which, 2)
        return g[:, 0], g[:, 1]

    for k in idx:
        step = np.zeros(7)
        step[k] = steps[k]
        (a_plus, h_plus), (a_minus, h_minus) = (
            both(perturbed(estimate, step)), both(perturbed(estimate, -step)))
        a_sub[:, k] = (a_plus - a_minus) / (2.0 * steps[k])
        h_sub[:, k] = (h_plus - h_minus) / (2.0 * steps[k])
    sub = np.ix_(idx, idx)
    stiff = np.zeros((7, 7))
    try:
        loss = np.linalg.solve(h_sub[sub], a_sub[sub])
    except np.linalg.LinAlgError:
        loss = np.linalg.lstsq(h_sub[sub], a_sub[sub], rcond=None)[0]
    stiff[sub] = hessian[sub] @ loss
    return stiff


def _steps(source, estimate, voxel) -> np.ndarray:
    """Return (7,) steps of half a voxel of motion at the source's radius."""
    radius = float(np.sqrt(np.mean(np.sum(source ** 2, axis=1))))
    radius = max(radius * estimate.scale, voxel)
    return np.array([0.5 * voxel / radius] * 3 + [0.5 * voxel] * 3
                    + [0.5 * voxel * estimate.scale / radius])


def _bias(terms: SamplingTerms, part: SamplingTerms, a: np.ndarray,
          idx: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """
    Return the along-surface offsets' displacement of the estimate.

    F on all pairs ``terms`` (a sum whose parts cancel: a subsample's
    would be mostly its own noise); H_in, a sum of positive parts like H,
    on the random subsample ``part`` scaled to all, by forward
    differences: with the pairs fixed the along-surface gradient is
    linear in t and, over half a voxel, in w and s.
    """
    force, bound = terms.pull()
    if not bound > 0:
        return np.zeros(len(idx))           # no offsets, no pull
    force = force[idx]
    base = force if part is terms else part.along_gradient(terms.est)[idx]
    along = np.zeros((len(idx), len(idx)))
    for col, k in enumerate(idx):
        step = np.zeros(7)
        step[k] = steps[k]
        along[:, col] = (part.along_gradient(perturbed(terms.est, step))[idx]
                         - base) / steps[k]
    along *= len(terms.surface[0]) / max(len(part.surface[0]), 1)
    bias = held_displacement(a, along, force)
    # No pull by offsets of some size moves the points further than that:
    # b's motion at the source's radius (steps: radius = t / w step) is
    # bounded by the RMS along-surface offset (a nearly free direction
    # would otherwise turn a small pull into a large b).
    radius = steps[3] / steps[0]
    motion = np.linalg.norm(bias * np.r_[[radius] * 3, [1.0] * 3,
                                         [radius]][idx])
    return bias * min(1.0, bound / motion) if motion > 0 else bias


def regularized(a: np.ndarray, h: np.ndarray):
    """
    Return (A symmetrized and floored, its smallest stiffness ratio).

    In H's metric (whitened by the Cholesky factor L of H) the eigenvalues
    of the symmetric part of A are the fractions of H's stiffness that
    re-association leaves in each direction.  Where a direction is nearly
    free (sliding along a corridor, a plane) the finite difference measures
    mostly noise and may come out negative; such fractions are floored at
    MIN_STIFFNESS, which caps the widening of the covariance there at
    1 / MIN_STIFFNESS in variance.  The smallest fraction before the floor
    is returned as evidence for the verdict.
    """
    sym = 0.5 * (a + a.T)
    try:
        chol = np.linalg.cholesky(h)
    except np.linalg.LinAlgError:
        return sym + 1e-12 * np.eye(len(sym)) * np.trace(sym), float("nan")
    inv = np.linalg.inv(chol)
    ratios, vec = np.linalg.eigh(inv @ sym @ inv.T)
    floored = (vec * np.maximum(ratios, MIN_STIFFNESS)) @ vec.T
    return chol @ floored @ chol.T, float(ratios.min())
