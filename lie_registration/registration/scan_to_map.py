"""
One scan registered to the local map: the ML stage, its uncertainty, a verdict.

The stages are the pair registration's (pipeline.py), run on a scan and the
map's voxel Gaussians (localmap.py) instead of two clouds:

1. pairs: each mapped scan point with the nearest voxel mean within the
   pair distance (the map's hash lookup in place of a KD-tree, one
   direction: the map is the larger cloud), chi-square gated with the
   scan point's measurement covariance and the voxel's pair covariance
   (correspondence.gate);
2. the associate-and-estimate loop (``loop.associate_and_estimate``:
   one LM step per association, Anderson acceleration, the pair distance
   following 3x the RMS residual), then the full ML solve on the settled
   pairs (``loop.estimate_on``);
3. the covariance of the fixed point of association and the Newton polish
   (``pipeline.fixed_point_uncertainty`` -> uncertainty.py), optionally
   with the stiffness of an earlier frame carried over;
4. a verdict from the shared pieces (verdict.py): the fraction of the scan
   that the map covers, the pairs' RMS, precision, iteration limits and
   sigma_hat.

The estimate maps scan points (sensor frame) into the map (odometry frame):
S_odom_sensor.
"""

import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.estimation.checks import MODELS
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration import (defaults, loop, map_nearest,
                                           pipeline, verdict)
from lie_registration.registration.association import Pairs
from lie_registration.registration.correspondence import (gate,
                                                          GATING_PROBABILITY)
from lie_registration.registration.localmap import LocalMap

# Iterations of the associate-and-estimate loop (a frame starts from the
# constant-velocity prediction, a few voxels off at most).
MAX_ITERATIONS = 30
# The loop first runs on every loop.COARSE_STRIDE-th scan point until one
# small step, then on all of them (loop.py, the approach).
# sigma_hat (absolute covariances) above which a frame is suspect.  The
# voxels' pair covariances model where a partner lies on the surface, not
# an exact noise: the benchmark drives give 0.95-1.1, a chi-square test
# at 5,000 pairs refuses 1.03; residuals half again as large as the model
# are a frame registered to something else (moving cars, a wrong basin).
MAX_NOISE_LEVEL = 1.5


@dataclass
class MapRegistration:
    """A scan's pose in the map, its covariance, and how it went."""

    estimate: SimilarityEstimate    # S_odom_sensor, honest covariance
    num_pairs: int
    iterations: int
    converged: bool
    status: str
    reasons: List[str]
    evidence: Dict[str, float]
    timing: Dict[str, float]
    stiffness: Optional[np.ndarray] = None     # A (7, 7) at the estimate
    covariance_given_pairs: Optional[np.ndarray] = None
    extent: float = 0.0                         # of the scan (m)
    pairs: Optional[Pairs] = field(default=None, repr=False)


class _Points:
    """The ``.points`` a pipeline problem reads from its target."""

    def __init__(self, points: np.ndarray):
        self.points = points


class MapProblem:
    """A scan and the map, as the pipeline's stages read a cloud pair."""

    def __init__(self, scan: Cloud, lmap: LocalMap, cfg, voxel: float,
                 cached: bool = True):
        """
        Pair ``scan`` (sensor frame, covariances) with ``lmap``.

        ``cached``: keep each scan point's last search of the map
        (map_nearest.SearchCache) for the associations of all the scan's
        points; worth it where they move by millimetres between them
        (the loop's last iterations, the uncertainty), not for the approach.
        """
        self.src = scan
        self.src_cov = scan.covariances
        self.lmap = lmap
        self.tgt = _Points(lmap.means)
        self.tgt_cov = lmap.covariances
        # No sampling terms (sampling_terms.py): the scan has no pair
        # model, and the map's voxel means, accumulated over frames taken
        # from many places, carry no one scan's ring pattern to pull the
        # estimate; each voxel's plane is fitted to its own points, not
        # shared with overlapping neighbourhoods.
        self.planes = (None, None)
        self.cfg = cfg
        self.voxel = voxel
        self.absolute = scan.covariance_kind == "absolute"
        self.timing = {"association": 0.0, "estimation": 0.0}
        # The map stays as it is while the scan registers.
        self.cache = map_nearest.SearchCache(len(scan)) if cached else None

    def associate(self, est: SimilarityEstimate, max_distance: float,
                  inflation: float, mapped=None, subsets=(None, None)
                  ) -> Pairs:
        """
        Pairs (scan index, voxel) under ``est``, gated (inflation inf: not).

        ``subsets[0]`` restricts the queries to those scan points (the
        uncertainty's subsample); ``subsets[1]`` is ignored (no queries
        from the map).  ``mapped``: the scan already mapped by est.
        """
        query = subsets[0]
        if query is None:
            pts = est.apply(self.src.points) if mapped is None else mapped
            cov = self.src_cov
        else:
            query = np.asarray(query)
            pts = est.apply(self.src.points[query]) if mapped is None \
                else mapped[query]
            cov = self.src_cov[query]
        voxel, _ = self.lmap.nearest(pts, max_distance, self.cache
                                     if query is None else None)
        local = np.flatnonzero(voxel >= 0)
        pairs = Pairs(local, voxel[local])
        if np.isfinite(inflation) and len(local):
            pairs = pairs.select(gate(
                pairs, pts, self.tgt.points, cov, self.tgt_cov, est,
                GATING_PROBABILITY, inflation))
        if query is not None:
            pairs = Pairs(query[pairs.source], pairs.target)
        return pairs


@dataclass
class Alignment:
    """The loop's result on one scan, before its uncertainty and verdict."""

    prob: MapProblem
    state: object                   # pipeline's loop state
    estimate: SimilarityEstimate    # the ML estimate on the settled pairs
    guess: SimilarityEstimate
    timing: Dict[str, float]


def align_to_map(scan: Cloud, lmap: LocalMap, guess: SimilarityEstimate,
                 max_distance: float, cfg, voxel: float) -> Alignment:
    """
    Run the associate-and-estimate loop and the ML solve (stages 1-2).

    :param scan: the scan in its sensor frame, downsampled, covariances
        filled (registration/preprocess.py).
    :param lmap: the local map (odometry frame), not empty.
    :param guess: S_odom_sensor to start from (the prediction).
    :param max_distance: the first pairs' distance (KISS-ICP's 3 sigma).
    :param cfg: the configuration, lengths derived (``estimation.model``
        is the odometry's model).
    :param voxel: the scan's voxel (m): the unit of the pair distance's
        floor and of the uncertainty's steps.
    :raises RegistrationError: too few pairs (the scan is off the map).
    """
    t0 = time.perf_counter()
    prob = MapProblem(scan, lmap, cfg, voxel)
    start, gated, used = guess, False, 0
    rows = loop.approach_rows(len(scan))
    if rows is not None:
        # The approach on every COARSE_STRIDE-th point (the scan is in
        # voxel order: an even thinning), until its first small step.
        coarse = MapProblem(scan.select(rows), lmap, cfg, voxel,
                            cached=False)
        first = loop.associate_and_estimate(coarse, guess, max_distance,
                                            MAX_ITERATIONS, confirm=1)
        start, gated, used = first.estimate, True, first.iterations
        max_distance = first.max_distance
        for key, value in coarse.timing.items():
            prob.timing[key] += value
    # drift=False, the per-step rule: with the drift test, bench_odometry
    # --quick gave the same drift (64-beam 0.063 %; 16-beam 0.495 %, then
    # 0.478 %), step errors 0.15-0.2 mm larger, 16-beam pose d2 6.5 -> 7.5
    state = loop.associate_and_estimate(prob, start, max_distance,
                                        max(1, MAX_ITERATIONS - used), gated,
                                        drift=False)
    final = loop.estimate_on(prob, state.pairs, state.estimate)
    return Alignment(prob, state, final, guess,
                     dict(prob.timing, loop=time.perf_counter() - t0))


def finish(alignment: Alignment,
           previous: Optional[MapRegistration] = None) -> MapRegistration:
    """
    Return the registration with its uncertainty and verdict (stages 3-4).

    :param previous: an earlier frame's registration whose loss of
        stiffness is carried over (``carried_stiffness``) instead of
        measured again; None measures it.
    """
    t1 = time.perf_counter()
    prob, state, final = alignment.prob, alignment.state, alignment.estimate
    scan, voxel = prob.src, prob.voxel
    extent = defaults.extent(scan.points)
    cell = verdict.cell_size(scan.points, voxel)
    stiffness = None if previous is None or previous.stiffness is None \
        else carried_stiffness(previous, final.hessian, final.model)
    final, unc, given = pipeline.fixed_point_uncertainty(
        prob, state, final, cell, stiffness)
    t2 = time.perf_counter()
    status, reasons, evidence = judge(prob, final, state, unc,
                                      alignment.guess, extent)
    timing = dict(alignment.timing, uncertainty=t2 - t1,
                  verdict=time.perf_counter() - t2)
    return MapRegistration(
        final, len(state.pairs.source), state.iterations,
        bool(state.converged and final.converged), status, reasons, evidence,
        timing, None if unc is None else unc.stiffness, given, extent,
        state.pairs)


def carried_stiffness(previous: MapRegistration,
                      hessian: np.ndarray, model: str) -> np.ndarray:
    """
    Return A for a new Hessian from an earlier frame's loss of stiffness.

    The fraction of H that re-association leaves, ``H_prev^-1 A_prev``,
    changes slowly along a drive; applied to the new H it gives the new A
    without the finite differences.
    """
    idx = np.asarray(MODELS[model])
    sub = np.ix_(idx, idx)
    loss = np.linalg.lstsq(previous.estimate.hessian[sub],
                           previous.stiffness[sub], rcond=None)[0]
    out = np.zeros((7, 7))
    out[sub] = hessian[sub] @ loss
    return out


def judge(prob: MapProblem, est: SimilarityEstimate, state, unc,
          guess: SimilarityEstimate, extent: float):
    """Return (status, reasons, evidence) of a scan-to-map registration."""
    ev: Dict[str, float] = {}
    failed: List[str] = []
    suspect: List[str] = []
    pairs = state.pairs
    residual = np.sqrt(np.sum((prob.tgt.points[pairs.target] - est.apply(
        prob.src.points[pairs.source])) ** 2, axis=1))
    # The scan's fraction within FITNESS_VOXELS of the map, from the final
    # pairs (their distance is at least that: the pair distance's floor).
    reach = verdict.FITNESS_VOXELS * prob.voxel
    covered = float(np.count_nonzero(residual <= reach)) / max(
        len(prob.src.points), 1)
    ev["overlap_source"] = covered
    ev["rms_voxels"] = float(np.sqrt(np.mean(residual ** 2)) / prob.voxel)
    ev["noise_level"] = float(est.noise_level)
    # The map covers the scan's surroundings: the scan's fraction decides.
    verdict.overlap_evidence(covered, None, ev, failed, suspect)
    if unc is not None:
        ev["stiffness_ratio"] = float(unc.stiffness_ratio)
        ev["groups"] = float(unc.groups)
    else:
        suspect.append("no covariance by association could be computed")
    verdict.precision_evidence(est, extent, ev, failed, suspect,
                               None if unc is None else unc.spread)
    verdict.limits_evidence(prob.cfg, est, state, True, state.iterations,
                            guess.scale, ev, suspect)
    if prob.absolute and est.noise_level > MAX_NOISE_LEVEL:
        suspect.append(f"residuals exceed the map's model: sigma_hat = "
                       f"{est.noise_level:.3g} (1 expected)")
    return verdict.status(failed, suspect), failed + suspect, ev


@dataclass
class PairTerms:
    """Per-pair Jacobians and weights of a registration, on a sample."""

    source: np.ndarray      # (n,) scan indices
    target: np.ndarray      # (n,) voxel indices
    scale: float            # pairs / sample: sums scale to all pairs
    jacobian: np.ndarray    # (n, 3, 7) d e / d(w, t, s), e = m - (sRp + t)
    weight: np.ndarray      # (n, 3, 3) (s^2 R V R^T + V_voxel)^-1
    covariance: np.ndarray  # (n, 3, 3) s^2 R V R^T + V_voxel
    points: np.ndarray      # (n, 3) the scan points (sensor frame)


def pair_terms(reg: MapRegistration, scan: Cloud, lmap: LocalMap,
               sample: int = 2000, seed: int = 0) -> PairTerms:
    """
    Return the Jacobians and weights of the final pairs (a random sample).

    ``J = [s [R p]x, -I, -R p]`` (left rotation perturbation; the scale
    column zero for a rigid model) and ``W`` the pair's inverse
    covariance: what the ML stage weighs each pair with.
    """
    si, ti = np.asarray(reg.pairs.source), np.asarray(reg.pairs.target)
    scale = 1.0
    if len(si) > sample:
        pick = np.random.default_rng(seed).choice(len(si), sample,
                                                  replace=False)
        si, ti, scale = si[pick], ti[pick], len(reg.pairs.source) / sample
    est = reg.estimate
    p = scan.points[si]
    q = p @ est.rotation.T
    jac = np.zeros((len(si), 3, 7))
    jac[:, :, :3] = est.scale * so3.hat(q)
    jac[:, :, 3:6] = -np.eye(3)
    if est.model == "similarity":
        jac[:, :, 6] = -q
    cov = est.apply_covariances(scan.covariances[si]) + lmap.covariances[ti]
    return PairTerms(si, ti, scale, jac, np.linalg.inv(cov), cov, p)
