"""
A global start without an initial guess, scale included: FPFH matches.

``global_start(source, target, cfg)`` (``register(..., initial="global")``,
``outer.initial: global``):

1. FPFH features (Open3D: normals from a radius of ``NORMAL_RADIUS``
   voxels, histograms over ``FEATURE_RADIUS`` voxels) of the target at the
   feature voxel ``v`` (``feature_voxel``: a FEATURE_ACROSS-th of the
   target's extent), and of the source for each scale hypothesis ``s_k``
   at ``v / s_k`` with radii divided by ``s_k``: FPFH is not
   scale-invariant, its neighbourhoods must cover the same surface in both
   clouds.  The hypotheses are ``s0 * SCALE_FACTOR^k``, ``k = 0, +-1,
   ..., +-SCALE_HYPOTHESES``, nearest first, with ``s0`` the ratio of the
   clouds' RMS spreads about their centroids (exact for two views of one whole
   object, rough for scans), and, if none of those gives a clear start or
   one that puts the source wholly on the target (``WHOLLY``), the half
   steps between them, ``s0 * SCALE_FACTOR^(k + 1/2)``; model "rigid" /
   "rotation": s = 1 only;
2. matches (descriptors.py): nearest neighbours in feature space, kept
   when mutual (``MUTUAL``) and when the nearest is clearly nearer than the
   second (Lowe's ``RATIO``), at most ``MAX_MATCHES`` by that ratio;
3. robust_similarity on the matched points (estimation/robust.py): a
   match between two independent samplings is off by up to the sampling
   spacing, so each side's covariance gets ``(MATCH_SIGMA * voxel)^2 I``
   added to the sensor's (absolute covariances; normalized ones are left
   out, their scale being unknown);
4. among the hypotheses whose consistent set is clearly above chance, the
   one under which most source points land on the target wins (the
   search and its stopping rule: global_start's docstring; the fit:
   start_fit.py);
5. ``refine`` (start_fit.py): trimmed ICP on the feature centroids, pair
   distance from 3 feature voxels down to one.

The result is a start for the local ML registration (pipeline.py), not
the final estimate.  Points whose FPFH cannot be computed (no neighbour
within the radius: all-zero histograms) are left out; fewer than
``MIN_FEATURES`` usable points, no matches, or no hypothesis with a
trustworthy consistent set raise GlobalStartError with the reason.
"""

import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

from lie_registration.errors import LieRegistrationError
from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation.checks import EstimationInputError
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration import defaults
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.descriptors import Features, fpfh, match
from lie_registration.registration.start_fit import Fitness, refine

MIN_FEATURES = 10        # usable FPFH points needed in each cloud
MIN_INLIERS = 6          # below this, a consistent set proves little
FEATURE_ACROSS = 50.0    # the derived feature voxel: extent / this
# A hypothesis counts when its consistent set is this many times the clique
# a random graph of the same density would have: measured on unrelated
# clouds (an object against noise or another mesh) chance sets reached 2.1
# times it, right ones on the room fragment 2.9 and more.
ABOVE_CHANCE = 2.5
# A hypothesis below that but with this many times the chance clique still
# hints at the scale: its estimate's scale is tried next (features made at
# a scale 10 % off match too poorly to pass, but their consistent few
# estimate the scale; a fragment's spread ratio to the whole misleads).
FOLLOW = 1.5
# When no set is above chance, one of those weaker ones still stands if,
# refined, it puts this fraction of the source on the target: on a third
# of a room against the whole room, right starts reached 0.70-1.0 and
# wrong ones (the fragment turned onto the other end) at most 0.82.
CONFIRMED = 0.9
# The search stops at a set this many times the chance clique: its pose is
# clear.
CLEARLY = 3.0
# A start found on the grid of scale hypotheses whose set is not clear and
# that puts less than this of the source on the target, refined, gives way
# to one of the half steps that puts more (global_start): on the room
# third, a start turned onto another corner at a scale between the grid's
# (2.7 times chance) fitted 0.75 and the right one of the half steps 0.996;
# on two fragments of a room, whose true pose fits 0.83, starts slid along
# a wall reached 0.9 (0.98 kept all the fragments' runs on three sequences
# of motions, 0.95 on the one tried, 0.9 lost 6 of its 30).
WHOLLY = 0.98
# The steps' settings (module docstring; radii and sigma in voxels).
NORMAL_RADIUS, FEATURE_RADIUS, MAX_NEIGHBOURS = 2.0, 5.0, 100
# MATCH_SIGMA: the other grid's voxel centroid lies anywhere in a voxel,
# 1/sqrt(12) of it along each axis.
MUTUAL, RATIO, MAX_MATCHES, MATCH_SIGMA = True, 1.0, 3000, 0.25
SCALE_HYPOTHESES, SCALE_FACTOR = 2, 1.25


class GlobalStartError(LieRegistrationError, ValueError):
    """No global start could be found; the message says why."""


@dataclass
class GlobalStart:
    """The chosen start with how it was found."""

    estimate: SimilarityEstimate
    matches: np.ndarray       # (M, 2) source / target cloud indices
    inliers: np.ndarray       # (M,) bool, which matches robust kept
    hypotheses: List[Tuple[float, int]] = field(default_factory=list)
    timing: Dict[str, float] = field(default_factory=dict)
    clear: bool = False       # its set CLEARLY times the chance clique
    fitness: float = 0.0      # share of the source it puts on the target


def spread(points: np.ndarray) -> float:
    """Return the RMS distance of the points from their centroid."""
    c = points.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum((points - c) ** 2, axis=1))))


def scale_hypotheses(prior: float, count: int, factor: float,
                     half: bool = False) -> List[float]:
    """
    Return prior * factor^k, nearest first: k = 0, 1, -1, ..., -count.

    With ``half``, the steps between those: k = 1/2, -1/2, ...,
    -(count - 1/2).
    """
    out = [] if half else [prior]
    for k in range(1, count + 1):
        e = k - 0.5 * half
        out += [prior * factor ** e, prior / factor ** e]
    return out


@dataclass
class _Hypothesis:
    scale: float              # the scale the source features were made at
    estimate: SimilarityEstimate
    inliers: int
    chance: float
    pairs: np.ndarray         # (M, 2) cloud indices of the matches
    fitness: float = 0.0      # of its estimate (refined, once chosen)


def global_start(source: Cloud, target: Cloud,
                 config: Optional[RegistrationConfig] = None
                 ) -> GlobalStart:
    """
    Find S_target_source from FPFH matches, with scale (module docstring).

    Each scale hypothesis whose robust estimate is clearly above chance is
    scored by its *fitness*: the fraction of source points that land within
    two voxels of a target point (a check of the whole clouds, not of the
    features, which repeat on walls and floors).  "Above chance": at least
    ABOVE_CHANCE times the clique a random graph of that density would
    have (robust.py).  A hypothesis whose estimate's scale differs from it by
    more than 3 % is followed by one at the estimated scale (better matched
    features), also one below the bar with FOLLOW times the chance clique;
    the search stops at a hypothesis that its own estimate
    confirms with three times the chance clique.  The fittest wins.  When
    no set stands (none above chance, no weaker one confirmed by its fit:
    ``_confirmed``), the search runs again with features at the
    registration's voxel, then on the half steps between the hypotheses
    at both voxels, before the start gives up.  A start that stands but
    is not clear (CLEARLY times chance) and, refined, puts less than
    WHOLLY of the source on the target is not final: the half steps are
    searched at its voxel too, and their start wins if it puts at least
    WHOLLY there (a fragment whose scale lies between two hypotheses,
    turned onto a part of the scene it resembles at the wrong one); else
    the first stands.

    :param source: the (preprocessed) source cloud.
    :param target: the (preprocessed) target cloud.
    :param config: RegistrationConfig; its ``preprocess.voxel_size`` and
        ``estimation.model``.
    :raises GlobalStartError: too few usable features, no matches, or no
        consistent set of matches at any scale hypothesis.
    """
    cfg = config or RegistrationConfig()
    t0 = time.perf_counter()
    voxel = feature_voxel(cfg, target)
    # a cloud too sparse or too small for the coarse features: the
    # registration's voxel, as fine as the clouds were prepared at
    voxels = [voxel] + [cfg.preprocess.voxel_size] * (
        voxel > cfg.preprocess.voxel_size)
    prior = spread(target.points) / max(spread(source.points), 1e-300)
    queues = [[1.0]]
    if cfg.estimation.model == "similarity":
        # then the grid's half steps: features 10 % off the scale rarely
        # match well enough, and a fragment's spread ratio to the whole
        # misses the scale by 20-40 %, often between two hypotheses
        queues = [scale_hypotheses(prior, SCALE_HYPOTHESES, SCALE_FACTOR),
                  scale_hypotheses(prior, SCALE_HYPOTHESES, SCALE_FACTOR,
                                   half=True)]
    targets: Dict[float, Features] = {}
    fit = Fitness(source, target, 2.0 * cfg.preprocess.voxel_size)  # 1 tree
    first = None                    # (start, its voxel)
    for queue in queues:
        for v in voxels:
            if first is not None and v != first[1]:
                continue            # the half steps at the start's voxel
            try:
                out = _global_start_at(source, target, cfg, v, queue,
                                       targets, fit)
            except GlobalStartError as err:
                failure = err
                continue
            out.timing["total"] = time.perf_counter() - t0
            if (first is None and out.clear) or out.fitness >= WHOLLY:
                return out
            first = first or (out, v)
    if first is None:
        raise failure
    first[0].timing["total"] = time.perf_counter() - t0
    return first[0]


def _global_start_at(source: Cloud, target: Cloud, cfg: RegistrationConfig,
                     voxel: float, queue: List[float],
                     targets: Dict[float, Features], fit) -> GlobalStart:
    """Return global_start's result from ``queue``, features at ``voxel``."""
    t0 = time.perf_counter()
    if voxel not in targets:
        targets[voxel] = _features(target, voxel, "target")
    out = GlobalStart(SimilarityEstimate(), matches=np.zeros((0, 2), int),
                      inliers=np.zeros(0, bool),
                      timing={"target_features": time.perf_counter() - t0})
    search = _Search(source, target, targets[voxel], voxel, cfg, out, fit)
    best = search.run(queue)
    if best is None:
        raise GlobalStartError(
            f"global start failed: no scale hypothesis "
            f"({', '.join(f'{s:.3g}' for s in search.tried)}) gave a "
            f"consistent set of feature matches clearly above chance "
            f"(last: {search.why})")
    out.estimate, out.matches = best.estimate, best.pairs
    out.inliers = best.estimate.inliers
    out.clear = best.inliers >= CLEARLY * best.chance
    out.fitness = best.fitness
    return out


class _Search:
    """The scale hypotheses tried so far, the sets they gave, the choice."""

    def __init__(self, source, target, tgt_f, voxel, cfg, out, fit):
        self.source, self.target, self.tgt_f = source, target, tgt_f
        self.voxel, self.cfg, self.out, self.fit = voxel, cfg, out, fit
        self.tried: List[float] = []
        self.why = "no scale hypothesis was tried"

    def run(self, queue: List[float]) -> Optional[_Hypothesis]:
        """
        Try the queue's scales (and the ones their estimates hint at).

        At most len(queue) + 2 hypotheses; returns the chosen one, refined,
        or None (global_start's docstring).
        """
        found: List[_Hypothesis] = []
        weak: List[_Hypothesis] = []        # FOLLOW times chance, not ABOVE
        queue, budget = list(queue), len(queue) + 2
        while queue and budget > 0:
            s = queue.pop(0)
            if any(abs(np.log(s / t)) < 0.02 for t in self.tried):
                continue
            budget -= 1
            self.tried.append(s)
            h, self.why = _hypothesis(self.source, self.target, self.tgt_f,
                                      s, self.voxel, self.cfg, self.why)
            self.out.hypotheses.append((s, 0 if h is None else h.inliers))
            if h is None:
                continue
            usable = not h.estimate.degenerate
            strong = usable and h.inliers >= max(MIN_INLIERS,
                                                 ABOVE_CHANCE * h.chance)
            if strong:
                h.fitness = self.fit(h.estimate)
                found.append(h)
            else:
                self.why = (f"scale {s:.3g}: {h.inliers} consistent "
                            f"matches, chance {h.chance:.1f}")
                if not (usable and h.inliers >= max(MIN_INLIERS,
                                                    FOLLOW * h.chance)):
                    continue
                weak.append(h)
            if abs(np.log(h.estimate.scale / s)) > 0.03:
                queue.insert(0, h.estimate.scale)     # follow its scale
            elif strong and h.inliers >= CLEARLY * h.chance:
                break                                 # confirmed, clearly
        model = self.cfg.estimation.model
        if found:
            best = max(found, key=lambda h: (h.fitness, h.inliers))
            best.estimate = refine(best.estimate, self.source, self.target,
                                   self.voxel, model)
            best.fitness = self.fit(best.estimate)
            return best
        return _confirmed(weak, self.fit, self.source, self.target,
                          self.voxel, model)


def _confirmed(weak, fit, source, target, voxel, model):
    """
    Return the fittest weak hypothesis, refined, if its fitness confirms it.

    Used only when no consistent set is clearly above chance: each set of
    FOLLOW times the chance clique is refined (``refine``) and the fittest
    stands if at least CONFIRMED of the source lands on the target; else
    None.
    """
    for h in weak:
        h.estimate = refine(h.estimate, source, target, voxel, model)
        h.fitness = fit(h.estimate)
    best = max(weak, key=lambda h: h.fitness, default=None)
    return best if best is not None and best.fitness >= CONFIRMED else None


def feature_voxel(cfg: RegistrationConfig, target: Cloud) -> float:
    """
    Return the feature voxel: a FEATURE_ACROSS-th of the target's extent.

    Not finer than the registration's voxel (``preprocess.voxel_size``),
    which global_start falls back to when no start is found at this one.
    FPFH describes a neighbourhood of FEATURE_RADIUS feature voxels: a
    tenth of the scene holds enough shape to tell places apart, where the
    registration's voxel (a 300th) gives descriptors of flat patches that
    match anywhere and cost 10-20 times more to compute and match.
    """
    return max(cfg.preprocess.voxel_size,
               defaults.extent(target.points) / FEATURE_ACROSS)


def _hypothesis(source, target, tgt_f, s, voxel, cfg, why):
    """Features at scale s, matches, robust estimate; (None, why) if none."""
    # numba loads with robust.py: not at pipeline import (start-up time)
    from lie_registration.estimation.robust import robust_estimate
    try:
        src_f = _features(source, voxel / s, "source")
    except GlobalStartError as err:
        return None, str(err)
    pairs = match(src_f, tgt_f, MUTUAL, RATIO, MAX_MATCHES)
    if len(pairs) < 3:
        return None, f"only {len(pairs)} feature matches at scale {s:.3g}"
    a, b = pairs[:, 0], pairs[:, 1]
    try:
        est, rep = robust_estimate(
            src_f.points[a], tgt_f.points[b],
            src_f.match_covariances(a, MATCH_SIGMA * voxel / s),
            tgt_f.match_covariances(b, MATCH_SIGMA * voxel),
            model=cfg.estimation.model)
    except EstimationInputError as err:
        return None, f"scale {s:.3g}: {err}"
    return _Hypothesis(s, est, int(est.inliers.sum()), rep.chance,
                       np.stack([src_f.index[a], tgt_f.index[b]], axis=1)
                       ), why


def _features(cloud: Cloud, voxel: float, name: str) -> Features:
    feats = fpfh(cloud, voxel, NORMAL_RADIUS, FEATURE_RADIUS,
                 MAX_NEIGHBOURS)
    if len(feats.index) < MIN_FEATURES:
        raise GlobalStartError(
            f"only {len(feats.index)} {name} points have FPFH features at "
            f"voxel {voxel:.3g} (neighbours within {FEATURE_RADIUS} "
            f"voxels); at least {MIN_FEATURES} are needed: the cloud is "
            "too sparse for the feature voxel")
    return feats
