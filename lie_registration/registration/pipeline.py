"""
Registration of two clouds without given correspondences.

``register(source, target, config, initial)``:

1. settings: lengths left at 0 are derived from the target cloud
   (defaults.py: voxel from extent and spacing, KISS-ICP distances);
2. preprocess both clouds (preprocess.py: range filter, covariances from
   the configured model where the cloud has none, voxel downsampling that
   keeps a covariance per point);
3. start from ``initial`` (identity, centroid, or a given transform) and
   refine it rigidly with KISS-ICP (correspondence.KissFrontEnd);
4. outer loop: nearest-neighbour pairs in both directions under the
   current estimate (correspondence.SymmetricAssociator) within KISS-ICP's
   3-sigma distance, chi-square gating, one ML step with measurement plus
   pair covariances; repeat until the estimate and the pair set stop
   changing.  While the scale moves, KISS-ICP runs again on the rescaled
   source; once it has settled, the source is voxelized again at
   ``voxel / s`` so that both clouds are sampled alike relative to the
   scene (a fixed metric voxel on a target scaled by 2 would sample it
   twice as finely as the source and bias the scale);
5. the full ML solve on the settled pairs, the covariance of a fixed point
   of association (uncertainty.py) and the verdict (verdict.py).

With ``correspondence.method = "index"`` the clouds must have equal size and
point i pairs with point i: one ML estimate, its covariance given the
pairs (which are then the true ones), and a verdict from its residuals;
with ``estimation.robust``: robust_similarity, its inliers as the pairs.

``initial="global"`` (``outer.initial: global``) starts from FPFH matches
and a robust estimate with scale (features.py); ``outer.fallback: global``
registers again that way when the verdict is "failed".
"""

import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Union

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.registration.features import (after_global_start,
                                                    global_start,
                                                    GlobalStartError)
from lie_registration.estimation import so3
from lie_registration.estimation.checks import (check_pair,
                                                EstimationInputError, MODELS)
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.similarity import refine_similarity
from lie_registration.estimation.threads import single_blas_thread
from lie_registration.registration import defaults, robust_paths, verdict
from lie_registration.registration.anderson import Anderson
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.correspondence import (
    gate, gate_inflation, KissFrontEnd, Pairs, surface_covariances,
    SymmetricAssociator)
from lie_registration.registration.errors import RegistrationError
from lie_registration.registration.frames import LocalFrame
from lie_registration.registration.preprocess import preprocess
from lie_registration.registration.uncertainty import (association_covariance,
                                                       perturbed)

# A Newton step to the fixed point longer than this many standard
# deviations is taken before the result is reported.
NEWTON_POLISH = 0.5


@dataclass
class RegistrationResult:
    """An estimate with the pairs that produced it, how it went, a verdict."""

    estimate: SimilarityEstimate
    pairs: np.ndarray                 # (M, 2) indices into the input clouds
    num_inliers: int                  # pairs (both directions, gated)
    inlier_ratio: float               # paired / preprocessed source points
    outer_iterations: int
    converged: bool
    stop_reason: str
    timing: Dict[str, float]          # seconds per stage
    num_source: int                   # points after preprocessing
    num_target: int
    initial: SimilarityEstimate       # where the ML stage started
    config: RegistrationConfig = field(default_factory=RegistrationConfig)
    status: str = "ok"                # "ok" | "suspect" | "failed"
    reasons: List[str] = field(default_factory=list)
    evidence: Dict[str, float] = field(default_factory=dict)
    derived: Dict[str, float] = field(default_factory=dict)
    # The ML covariance as if the pairs were true correspondences.
    covariance_given_pairs: Optional[np.ndarray] = None

    @property
    def ok(self) -> bool:
        """Whether the verdict is "ok"."""
        return self.status == "ok"

    def to_dict(self) -> dict:
        """Return a JSON-ready dict: estimate fields plus pipeline fields."""
        d = self.estimate.to_dict()
        d.update({"status": self.status, "reasons": list(self.reasons),
                  "evidence": {k: float(v) for k, v in self.evidence.items()},
                  "num_inliers": int(self.num_inliers),
                  "inlier_ratio": float(self.inlier_ratio),
                  "outer_iterations": int(self.outer_iterations),
                  "pipeline_converged": bool(self.converged),
                  "pipeline_stop_reason": self.stop_reason,
                  "timing": {k: float(v) for k, v in self.timing.items()},
                  "num_source": int(self.num_source),
                  "num_target": int(self.num_target),
                  "initial_matrix": self.initial.matrix().tolist(),
                  "derived": {k: float(v) for k, v in self.derived.items()},
                  "config": self.config.to_dict()})
        if self.covariance_given_pairs is not None:
            d["covariance_given_pairs"] = self.covariance_given_pairs.tolist()
        return d


InitialSpec = Union[None, str, SimilarityEstimate, np.ndarray]


def resolve_initial(initial: InitialSpec, source: Cloud, target: Cloud,
                    cfg: RegistrationConfig) -> SimilarityEstimate:
    """Turn identity / centroid / global / a transform into an estimate."""
    spec = cfg.outer.initial if initial is None else initial
    if isinstance(spec, SimilarityEstimate):
        return spec
    if isinstance(spec, str):
        if spec == "identity":
            return SimilarityEstimate()
        if spec == "global":
            try:
                return global_start(source, target, cfg).estimate
            except GlobalStartError as err:
                raise RegistrationError(str(err)) from None
        if spec == "centroid":
            c, cp = source.points.mean(axis=0), target.points.mean(axis=0)
            a = np.sqrt(np.mean(np.sum((source.points - c) ** 2, axis=1)))
            b = np.sqrt(np.mean(np.sum((target.points - cp) ** 2, axis=1)))
            s = float(b / a) if a > 0 else 1.0
            if cfg.estimation.model != "similarity":
                s = 1.0
            return SimilarityEstimate(translation=cp - s * c, scale=s)
        raise RegistrationError(f"initial must be identity, centroid, "
                                f"global or a transform, got {spec!r}")
    try:
        return SimilarityEstimate.from_matrix(spec)
    except EstimationInputError as err:
        raise RegistrationError(f"initial transform: {err}") from None


def register(source: Cloud, target: Cloud,
             config: Optional[RegistrationConfig] = None,
             initial: InitialSpec = None, *,
             front_end: Optional[KissFrontEnd] = None
             ) -> RegistrationResult:
    """
    Estimate S_target_source between two clouds (see the module docstring).

    :param source: the cloud to map (any frame).
    :param target: the reference cloud.
    :param config: RegistrationConfig; None uses the defaults.
    :param initial: "identity", "centroid", "global", a SimilarityEstimate
        or a 4x4 matrix; None takes config.outer.initial.
    :param front_end: a KissFrontEnd to reuse (sequential mode keeps its
        adaptive threshold); None builds one.
    :returns: RegistrationResult; its ``status`` says whether to use it.
    :raises RegistrationError: too few points or pairs, or no estimate.
    """
    with single_blas_thread():          # see estimation/threads.py
        return _register(source, target, config, initial, front_end)


def _register(source, target, config, initial, front_end):
    cfg = config or RegistrationConfig()
    cfg.validate()
    if cfg.outer.fallback == "global" and cfg.correspondence.method != \
            "index":
        return robust_paths.with_global_fallback(register, source, target,
                                                 cfg, initial, front_end)
    t_start = time.perf_counter()
    timing: Dict[str, float] = {}
    if cfg.correspondence.method == "index":
        return _register_index(source, target, cfg, initial, timing,
                               t_start)
    cfg, derived = defaults.derive(cfg, target)
    voxel = cfg.preprocess.voxel_size
    src, src_idx = preprocess(source, cfg, voxel)
    tgt, tgt_idx = preprocess(target, cfg, voxel)
    _check_size(src, "source")
    _check_size(tgt, "target")
    t0 = time.perf_counter()
    start = resolve_initial(initial, src, tgt, cfg)
    timing["initial"] = time.perf_counter() - t0
    if (cfg.outer.initial if initial is None else initial) == "global":
        cfg = after_global_start(cfg)
    frame = LocalFrame.for_clouds(src, tgt)
    timing["preprocess"] = time.perf_counter() - t_start
    problem = _Problem(source, frame.cloud(src, "source"), src_idx,
                       frame.cloud(tgt, "target"), tgt_idx, cfg, voxel,
                       timing, frame)
    result = _register_unpaired(problem, frame.to_local(start), front_end,
                                t_start)
    result.derived = derived
    if not frame.identity:
        result.covariance_given_pairs = frame.covariance(
            result.estimate, result.covariance_given_pairs)
        frame.from_local(result.estimate)
        frame.from_local(result.initial)
    return result


def _register_index(source, target, cfg, initial, timing, t_start):
    if len(source) != len(target):
        raise RegistrationError(
            f"index correspondences need clouds of equal size, got "
            f"{len(source)} and {len(target)} points")
    # Given correspondences are not sensor returns: no range filter.
    src, src_idx = preprocess(source, cfg, 0.0, downsample=False,
                              range_filter_=False)
    tgt, tgt_idx = preprocess(target, cfg, 0.0, downsample=False,
                              range_filter_=False)
    common = np.intersect1d(src_idx, tgt_idx)
    src = src.select(np.searchsorted(src_idx, common))
    tgt = tgt.select(np.searchsorted(tgt_idx, common))
    _check_size(src, "source")
    _check_size(tgt, "target")
    absolute = _absolute(src, tgt)
    robust = cfg.estimation.robust
    start = (SimilarityEstimate() if robust else
             resolve_initial(initial, src, tgt, cfg))
    timing["preprocess"] = time.perf_counter() - t_start
    t0 = time.perf_counter()
    if robust:
        est = robust_paths.robust_index_estimate(src, tgt, cfg, absolute)
        keep = est.inliers
    else:
        est = _estimate(src.points, tgt.points, src.covariances,
                        tgt.covariances, cfg, start, absolute,
                        cfg.estimation.max_iterations)
        keep = np.ones(len(src), bool)
    timing["estimation"] = time.perf_counter() - t0
    status, reasons, evidence = verdict.judge_known_pairs(est, absolute, cfg)
    timing["total"] = time.perf_counter() - t_start
    pairs = np.stack([common[keep], common[keep]], axis=1)
    return RegistrationResult(
        est, pairs, int(keep.sum()), float(keep.mean()), 1, est.converged,
        est.stop_reason, timing, len(src), len(tgt), start, cfg, status,
        reasons, evidence, covariance_given_pairs=est.covariance.copy())


def _absolute(src: Cloud, tgt: Cloud) -> bool:
    return (src.covariance_kind == "absolute"
            and tgt.covariance_kind == "absolute")


class _Problem:
    """The preprocessed pair: clouds, covariances with the pair model, trees."""

    def __init__(self, source_raw, src, src_idx, tgt, tgt_idx, cfg, voxel,
                 timing, frame: LocalFrame):
        t0 = time.perf_counter()
        self.source_raw = source_raw
        self.frame = frame
        self.cfg = cfg
        self.voxel = voxel
        self.timing = timing
        self.absolute = _absolute(src, tgt)
        self.tgt, self.tgt_idx = tgt, tgt_idx
        self.tgt_cov = self._pair_model(tgt, voxel)
        self.source_voxel_scale = 1.0
        self._set_source(src, src_idx)
        timing["association"] = time.perf_counter() - t0
        timing["estimation"] = 0.0
        timing["kiss_icp"] = 0.0

    def _pair_model(self, cloud: Cloud, spacing: float) -> np.ndarray:
        c = self.cfg.correspondence
        if c.pair_model != "surface":
            return cloud.covariances
        return cloud.covariances + surface_covariances(
            cloud.points, spacing, c.surface_spread, c.pair_k)

    def _set_source(self, src, src_idx):
        self.src, self.src_idx = src, src_idx
        self.src_cov = self._pair_model(
            src, self.voxel / self.source_voxel_scale)
        self.assoc = SymmetricAssociator(src.points, self.tgt.points,
                                         self.cfg.outer.threads)

    def revoxelize_source(self, scale: float) -> bool:
        """Voxelize the source at voxel / scale; False if nothing changed."""
        if abs(scale / self.source_voxel_scale - 1.0) < 0.02:
            return False
        t0 = time.perf_counter()
        self.source_voxel_scale = scale
        src, idx = preprocess(self.source_raw, self.cfg, self.voxel / scale)
        _check_size(src, "source")
        self._set_source(self.frame.cloud(src, "source"), idx)
        self.timing["association"] += time.perf_counter() - t0
        return True

    def associate(self, est: SimilarityEstimate, max_distance: float,
                  inflation: float, mapped=None, subsets=(None, None)
                  ) -> Pairs:
        """
        Symmetric pairs within max_distance, gated (inflation inf: none).

        ``subsets``: (source, target) index arrays that restrict the
        queries of each direction (SymmetricAssociator.pairs).
        """
        if mapped is None:
            mapped = est.apply(self.src.points)
        pairs = self.assoc.pairs(est, max_distance, mapped, *subsets)
        if np.isfinite(inflation) and len(pairs.source):
            pairs = pairs.select(gate(
                pairs, mapped, self.tgt.points, self.src_cov, self.tgt_cov,
                est, self.cfg.correspondence.gating_probability, inflation))
        return pairs


@dataclass
class _Loop:
    """State of the associate-and-estimate loop."""

    estimate: SimilarityEstimate
    pairs: Pairs
    iterations: int
    converged: bool
    reason: str
    max_distance: float


def _register_unpaired(prob: _Problem, start, front_end, t_start):
    cfg, timing = prob.cfg, prob.timing
    front = front_end or KissFrontEnd(cfg)

    def kiss(guess):
        # KISS-ICP downsamples again (1.5 and 0.5 of its voxel), so the
        # preprocessed clouds serve as well as the raw ones, 2x faster.
        t0 = time.perf_counter()
        pose = front.align(prob.src.points, prob.tgt.points, guess)
        timing["kiss_icp"] += time.perf_counter() - t0
        return pose

    def loop(guess, max_iterations, max_distance=None, gated=False):
        return associate_and_estimate(
            prob, guess,
            3.0 * front.sigma if max_distance is None else max_distance,
            max_iterations, gated)

    current = kiss(start)
    kiss_pose = current
    total_iterations = 0
    state = None
    rounds_left = cfg.outer.kiss_rounds - 1
    # KISS-ICP is rigid: when the ML stage finds a scale change, KISS-ICP
    # runs again on the rescaled source, and so on until the scale settles
    # (a scale error of 20 % moves points 30 m away by 6 m, beyond the
    # nearest-neighbour basin of a single rigid start).
    while rounds_left > 0 and cfg.estimation.model == "similarity":
        rounds_left -= 1
        trial = loop(current, cfg.outer.round_iterations)
        total_iterations += trial.iterations
        moved = abs(trial.estimate.scale - current.scale)
        if moved <= cfg.outer.rescale_threshold * current.scale:
            state = trial
            break
        current = kiss(trial.estimate)
    scale_settled = state is not None or cfg.estimation.model != "similarity"
    if state is not None and prob.revoxelize_source(state.estimate.scale):
        current, state = state.estimate, None   # new source: associate anew
    if state is None:
        state = loop(current, max(1, cfg.outer.max_iterations
                                  - total_iterations))
        total_iterations += state.iterations
    elif not state.converged:
        # The scale has settled: go on where the trial round stopped, with
        # its pair distance and its gate (no fresh ungated association).
        more = loop(state.estimate, max(1, cfg.outer.max_iterations
                                        - total_iterations),
                    state.max_distance, gated=True)
        total_iterations += more.iterations
        state = more
    t0 = time.perf_counter()
    final = estimate_on(prob, state.pairs, state.estimate)
    timing["estimation"] += time.perf_counter() - t0
    return _finish(prob, state, final, kiss_pose, total_iterations,
                   scale_settled, t_start)


def estimate_on(prob: _Problem, pairs: Pairs, start) -> SimilarityEstimate:
    """Solve the full ML estimate on the given pairs."""
    si, ti = pairs.source, pairs.target
    return _estimate(prob.src.points[si], prob.tgt.points[ti],
                     prob.src_cov[si], prob.tgt_cov[ti], prob.cfg, start,
                     prob.absolute, prob.cfg.estimation.max_iterations)


def _uncertainty(prob, est, associate, cell, stiffness=None):
    try:
        return association_covariance(
            prob.src.points, prob.tgt.points, prob.src_cov, prob.tgt_cov,
            est, associate, voxel=prob.voxel, cell=cell,
            hessian=est.hessian, stiffness=stiffness)
    except EstimationInputError:
        return None


def _sd_units(step: np.ndarray, cov: np.ndarray) -> float:
    """Return sqrt(step^T cov^+ step): a step in standard deviations."""
    return float(np.sqrt(max(step @ np.linalg.pinv(cov) @ step, 0.0)))


def settle(prob, state: "_Loop", final: SimilarityEstimate, cell: float,
           stiffness: Optional[np.ndarray] = None):
    """
    Return (final estimate, Uncertainty or None, covariance given pairs).

    The covariance of association (uncertainty.py) under the loop's final
    pair rule; when the loop stopped short of the fixed point by more than
    NEWTON_POLISH standard deviations (it creeps where the association
    absorbs motion), one Newton step with the measured stiffness, the
    pairs there (``state.pairs`` is updated), the ML estimate on them and
    its covariance.  ``final.covariance`` becomes the honest one, the ML
    covariance given the pairs is returned beside it.  ``stiffness``: A
    measured before, reused instead of measured.
    """
    inflation = gate_inflation(final, prob.absolute)

    def associate(est, subsets=(None, None), gated=True):
        p = prob.associate(est, state.max_distance,
                           inflation if gated else np.inf, subsets=subsets)
        return p.source, p.target

    unc = _uncertainty(prob, final, associate, cell, stiffness)
    if unc is not None and _sd_units(unc.newton_step, unc.covariance) > \
            NEWTON_POLISH:
        step = perturbed(final, unc.newton_step)
        pairs = prob.associate(step, state.max_distance, inflation)
        if len(pairs.source) >= _min_pairs(prob.cfg):
            state.pairs = pairs
            final = estimate_on(prob, pairs, step)
            unc = _uncertainty(prob, final, associate, cell, unc.stiffness)
    given_pairs = final.covariance.copy()
    if unc is not None:
        final.covariance = unc.covariance
        final.covariance_absolute = None
    return final, unc, given_pairs


def _finish(prob, state, final, kiss_pose, total_iterations, scale_settled,
            t_start):
    """Covariance by association, verdict, and the result."""
    cfg, timing = prob.cfg, prob.timing
    t0 = time.perf_counter()
    cell = verdict.cell_size(prob.tgt.points, prob.voxel)
    final, unc, given_pairs = settle(prob, state, final, cell)
    timing["uncertainty"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    status, reasons, evidence = verdict.judge(
        prob, final, state, unc, scale_settled, total_iterations,
        kiss_pose.scale)
    timing["verdict"] = time.perf_counter() - t0
    timing["total"] = time.perf_counter() - t_start
    pairs = state.pairs
    pairs_out = np.stack([prob.src_idx[pairs.source],
                          prob.tgt_idx[pairs.target]], axis=1)
    return RegistrationResult(
        estimate=final, pairs=pairs_out, num_inliers=len(pairs_out),
        inlier_ratio=len(np.unique(pairs.source)) / len(prob.src),
        outer_iterations=total_iterations,
        converged=state.converged and final.converged,
        stop_reason=state.reason, timing=timing, num_source=len(prob.src),
        num_target=len(prob.tgt), initial=kiss_pose, config=cfg,
        status=status, reasons=reasons, evidence=evidence,
        covariance_given_pairs=given_pairs)


def associate_and_estimate(prob: _Problem, current, max_distance,
                           max_iterations, gated=False) -> _Loop:
    """
    Alternate symmetric nearest-neighbour pairs, gating and one LM step.

    The pair distance starts at KISS-ICP's 3 sigma and follows 3x the RMS
    residual down to ``distance_floor`` voxels.  The first association is
    not gated unless ``gated`` (``current`` then carries sigma_hat).  Stops
    when the pair set and the estimate stop changing (or the estimate twice
    in a row).
    """
    cfg, timing = prob.cfg, prob.timing
    outer = cfg.outer
    floor = cfg.correspondence.distance_floor * prob.voxel
    est = current if gated else None
    prev = None
    stable = 0
    radius = float(np.sqrt(np.mean(np.sum(prob.src.points ** 2, axis=1))))
    accel = Anderson(current, radius * current.scale)
    state = _Loop(current, None, 0, False, "outer iteration limit",
                  max_distance)
    mapped = current.apply(prob.src.points)
    for iteration in range(1, max_iterations + 1):
        t0 = time.perf_counter()
        pairs = prob.associate(current, max_distance,
                               gate_inflation(est, prob.absolute), mapped)
        timing["association"] += time.perf_counter() - t0
        if len(pairs.source) < _min_pairs(cfg):
            raise RegistrationError(
                f"only {len(pairs.source)} point pairs within "
                f"{max_distance:.3g} m after gating: the clouds do not "
                f"overlap under the current estimate")
        t0 = time.perf_counter()
        # One LM step per association (as ICP and GICP take one Gauss-
        # Newton step); the full ML solve runs once the pairs have settled.
        si, ti = pairs.source, pairs.target
        est = _estimate(prob.src.points[si], prob.tgt.points[ti],
                        prob.src_cov[si], prob.tgt_cov[ti], cfg, current,
                        prob.absolute, max_iterations=1)
        timing["estimation"] += time.perf_counter() - t0
        change = _change(est, current)
        within = _in_sd(est, current) <= outer.precision_tolerance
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
        state = _Loop(est, pairs, iteration, False, "outer iteration limit",
                      max_distance)
        small = within or (change[0] <= outer.rotation_tolerance
                           and change[1] <= outer.translation_tolerance
                           and change[2] <= outer.scale_tolerance)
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


def _estimate(src, tgt, src_cov, tgt_cov, cfg, start, absolute,
              max_iterations, statistics=True):
    e = cfg.estimation
    try:
        # Points and covariances were checked once, when the clouds were
        # made: no second validation per outer iteration.
        check_pair(src, tgt)
        return refine_similarity(
            src, tgt, src_cov, tgt_cov,
            (start.rotation, start.translation, start.scale), model=e.model,
            max_iterations=max_iterations, ftol=e.ftol,
            absolute_covariance=absolute, statistics=statistics)
    except EstimationInputError as err:
        raise RegistrationError(f"estimation failed: {err}") from None


def _min_pairs(cfg: RegistrationConfig) -> int:
    return max(3, len(MODELS[cfg.estimation.model]))


def _check_size(cloud: Cloud, name: str) -> None:
    if len(cloud) < 3:
        raise RegistrationError(
            f"the {name} cloud has {len(cloud)} points after range filtering "
            "and downsampling; at least 3 are needed")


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
