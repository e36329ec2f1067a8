"""
Registration of two clouds without given correspondences.

``register(source, target, config, initial)`` is a driver of named stages
(``_register_pair``), each a function with plain inputs and outputs:

1. settings (``_settings``, ``defaults.derive``): the voxel left at auto
   and KISS-ICP's lengths are derived from the target cloud (defaults.py:
   from its extent and spacing);
2. preprocess both clouds (``_preprocess``; preprocess.py: range filter,
   covariances from the configured model where the cloud has none, voxel
   downsampling that keeps a covariance per point), then one KD-tree and
   the pair model per cloud (``_pair_problem``, prepared.py; in sequential
   mode the stream's last source is the target, prepared already);
3. start (``_start``) from ``initial`` (identity, centroid, global or a
   given transform), refined rigidly by KISS-ICP (correspondence.py);
4. associate and estimate (loop.settle): nearest-neighbour pairs in both
   directions under the current estimate (association.py) within
   KISS-ICP's 3-sigma distance, chi-square gating, one ML step with
   measurement plus pair covariances; repeat until the estimate and the
   pair set stop changing.
   While the scale moves, KISS-ICP runs again on the rescaled source; once
   it has settled, the source is voxelized again at ``voxel / s`` so that
   both clouds are sampled alike relative to the scene (a fixed metric
   voxel on a target scaled by 2 would sample it twice as finely as the
   source and bias the scale);
5. the full ML solve on the settled pairs, the covariance of a fixed point
   of association (``_uncertainty``, uncertainty.py), the verdict
   (verdict.judge) and the result, mapped out of the local frame.

With ``correspondence.method = "index"`` the clouds must have equal size and
point i pairs with point i: one ML estimate, its covariance given the
pairs (which are then the true ones), and a verdict from its residuals;
with ``estimation.robust``: robust_similarity, its inliers as the pairs.

``initial="global"`` (``outer.initial: global``) starts from FPFH matches
and a robust estimate with scale (features.py); ``outer.fallback: global``
adds a stage (robust_paths.global_fallback): the stages again from that
start when the verdict is "failed".
"""

import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation.checks import EstimationInputError
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.threads import single_blas_thread
from lie_registration.registration import defaults, robust_paths, verdict
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.correspondence import (gate_inflation,
                                                          KissFrontEnd)
from lie_registration.registration.errors import (RegistrationError,
                                                  RegistrationInputError)
from lie_registration.registration.frames import LocalFrame
from lie_registration.registration.initial import (initial_kind,
                                                   InitialSpec,
                                                   resolve_initial)
from lie_registration.estimation.similarity import MAX_ITERATIONS
from lie_registration.registration.loop import (estimate, estimate_on, Fit,
                                                min_pairs, settle)
from lie_registration.registration.prepared import (check_size, kept_target,
                                                    PairProblem, prepare,
                                                    settings_key)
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
    timing: Dict[str, float]          # seconds per stage (and parts)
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
    # A second pose that fits nearly as well (a symmetric scene), named by
    # an "ambiguous" reason; None when there is none.
    alternative: Optional[SimilarityEstimate] = None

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
        if self.alternative is not None:
            d["alternative_matrix"] = self.alternative.matrix().tolist()
        return d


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
    :raises RegistrationInputError: a malformed argument (a ValueError).
    :raises RegistrationError: too few points or pairs, or no estimate.
    """
    cfg = _settings(source, target, config, initial)
    with single_blas_thread():          # see estimation/threads.py
        if cfg.correspondence.method == "index":
            return _register_index(source, target, cfg, initial)
        if cfg.outer.fallback == "global":
            return robust_paths.global_fallback(
                lambda start: _register_pair(source, target, cfg, start,
                                             front_end), initial, cfg)
        return _register_pair(source, target, cfg, initial, front_end)


def _settings(source, target, config, initial) -> RegistrationConfig:
    """Check the arguments; return the validated configuration."""
    for name, value in (("source", source), ("target", target)):
        if not isinstance(value, Cloud):
            raise RegistrationInputError(
                f"register(): {name} must be a Cloud (e.g. Cloud(points, "
                f"covariances)), got {type(value).__name__}")
    if config is not None and not isinstance(config, RegistrationConfig):
        raise RegistrationInputError(
            f"register(): config must be a RegistrationConfig or None, got "
            f"{type(config).__name__}")
    cfg = config or RegistrationConfig()
    initial_kind(initial, cfg)
    cfg.validate()
    return cfg


def _register_pair(source, target, cfg, initial, front_end
                   ) -> RegistrationResult:
    """One registration without given pairs: its stages, top to bottom."""
    t_start = time.perf_counter()
    timing: Dict[str, float] = {}
    cfg, derived = defaults.derive(cfg, target)
    src, tgt, kept = _preprocess(source, target, cfg, front_end)
    start, cfg = _start(initial, src, tgt, cfg, timing)
    timing["preprocess"] = time.perf_counter() - t_start
    prob = _pair_problem(source, src, tgt, kept, cfg, front_end, timing)
    front = front_end or KissFrontEnd(cfg)
    fit = settle(prob, prob.frame.to_local(start), front,
                 approach=initial_kind(initial, cfg) != "global")
    final, unc, given_pairs = _uncertainty(prob, fit)
    t0 = time.perf_counter()
    status, reasons, evidence, alternative = verdict.judge(
        prob, final, fit.state, unc, fit.scale_settled, fit.iterations,
        fit.kiss_pose.scale)
    timing["verdict"] = time.perf_counter() - t0
    timing["total"] = time.perf_counter() - t_start
    pairs = fit.state.pairs
    result = RegistrationResult(
        estimate=final, pairs=np.stack([prob.src_idx[pairs.source],
                                        prob.tgt_idx[pairs.target]], axis=1),
        num_inliers=len(pairs.source),
        inlier_ratio=np.count_nonzero(np.bincount(
            pairs.source, minlength=len(prob.src))) / len(prob.src),
        outer_iterations=fit.iterations,
        converged=fit.state.converged and final.converged,
        stop_reason=fit.state.reason, timing=timing,
        num_source=len(prob.src), num_target=len(prob.tgt),
        initial=fit.kiss_pose, config=cfg, status=status, reasons=reasons,
        evidence=evidence, derived=derived,
        covariance_given_pairs=given_pairs, alternative=alternative)
    return _to_input_frame(result, prob.frame)


def _preprocess(source, target, cfg, front_end):
    """
    Return the preprocessed (source, (target, its indices), kept target).

    The kept target is the stream's last source, prepared already
    (sequential mode), or None.
    """
    voxel = cfg.preprocess.voxel_size
    src = preprocess(source, cfg, voxel, return_counts=True)
    kept = kept_target(front_end, target, settings_key(cfg, voxel))
    tgt = ((kept.cloud, kept.index, kept.counts) if kept is not None
           else preprocess(target, cfg, voxel, return_counts=True))
    check_size(src[0], "source")
    check_size(tgt[0], "target")
    return src, tgt, kept


def _start(initial, src, tgt, cfg, timing):
    """Return the start (identity, centroid, global or given) and cfg."""
    t0 = time.perf_counter()
    start = resolve_initial(initial, src[0], tgt[0], cfg)
    timing["initial"] = time.perf_counter() - t0
    if initial_kind(initial, cfg) == "global":
        cfg = defaults.after_global_start(cfg)
    return start, cfg


def _pair_problem(source, src, tgt, kept, cfg, front_end, timing
                  ) -> PairProblem:
    """Both clouds in a local frame, with their trees and pair models."""
    (src, src_idx, src_n), (tgt, tgt_idx, tgt_n) = src, tgt
    voxel = cfg.preprocess.voxel_size
    frame = LocalFrame.for_clouds(src, tgt)
    t0 = time.perf_counter()
    if kept is None or np.any(frame.target):
        kept = prepare(frame.cloud(tgt, "target"), tgt_idx, cfg, voxel,
                       counts=tgt_n)
    prepared = prepare(frame.cloud(src, "source"), src_idx, cfg, voxel,
                       settings_key(cfg, voxel)
                       if not np.any(frame.source) else (), src_n)
    timing["pair_model"] = time.perf_counter() - t0
    problem = PairProblem(source, prepared, kept, cfg, voxel, timing, frame)
    if front_end is not None:
        front_end.kept = (source, prepared)
    return problem


def _to_input_frame(result: RegistrationResult, frame) -> RegistrationResult:
    """Map the result's estimates and covariance out of the local frame."""
    if not frame.identity:
        result.covariance_given_pairs = frame.covariance(
            result.estimate, result.covariance_given_pairs)
        frame.from_local(result.estimate)
        frame.from_local(result.initial)
        if result.alternative is not None:
            frame.from_local(result.alternative)
    return result


def _register_index(source, target, cfg, initial) -> RegistrationResult:
    """Point i pairs with point i: one ML (or robust) estimate, a verdict."""
    t_start = time.perf_counter()
    timing: Dict[str, float] = {}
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
    check_size(src, "source")
    check_size(tgt, "target")
    absolute = (src.covariance_kind == "absolute"
                and tgt.covariance_kind == "absolute")
    robust = cfg.estimation.robust
    start = (SimilarityEstimate() if robust else
             resolve_initial(initial, src, tgt, cfg))
    timing["preprocess"] = time.perf_counter() - t_start
    t0 = time.perf_counter()
    if robust:
        est = robust_paths.robust_index_estimate(src, tgt, cfg, absolute)
        keep = est.inliers
    else:
        est = estimate(src.points, tgt.points, src.covariances,
                       tgt.covariances, cfg, start, False, absolute,
                       MAX_ITERATIONS)
        keep = np.ones(len(src), bool)
    timing["estimation"] = time.perf_counter() - t0
    status, reasons, evidence = verdict.judge_known_pairs(est, absolute, cfg)
    timing["total"] = time.perf_counter() - t_start
    return RegistrationResult(
        estimate=est, pairs=np.stack([common[keep], common[keep]], axis=1),
        num_inliers=int(keep.sum()), inlier_ratio=float(keep.mean()),
        outer_iterations=1, converged=est.converged,
        stop_reason=est.stop_reason, timing=timing, num_source=len(src),
        num_target=len(tgt), initial=start, config=cfg, status=status,
        reasons=reasons, evidence=evidence,
        covariance_given_pairs=est.covariance.copy())


def _uncertainty(prob, fit: Fit):
    """Run the uncertainty stage: fixed_point_uncertainty on the fit."""
    t0 = time.perf_counter()
    cell = verdict.cell_size(prob.tgt.points, prob.voxel)
    out = fixed_point_uncertainty(prob, fit.state, fit.final, cell)
    prob.timing["uncertainty"] = time.perf_counter() - t0
    # Of which the sampling terms (uncertainty.py), Newton polish included.
    prob.timing["sampling_terms"] = 0.0 if out[1] is None else \
        out[1].terms_seconds
    return out


def fixed_point_uncertainty(prob, state, final: SimilarityEstimate,
                            cell: float,
                            stiffness: Optional[np.ndarray] = None):
    """
    Return (final estimate, Uncertainty or None, covariance given pairs).

    The covariance of the fixed point of association (uncertainty.py)
    under the loop's final pair rule replaces the one given the pairs;
    where the loop stopped short of the fixed point by more than
    NEWTON_POLISH standard deviations (it creeps where the association
    absorbs motion), one Newton step with the measured stiffness first (the
    pairs there, written to ``state.pairs``, and the ML estimate on them).
    ``stiffness``: A measured before (odometry's scan-to-map), reused
    instead of measured.
    """
    inflation = gate_inflation(final, prob.absolute)

    def associate(est, subsets=(None, None), gated=True):
        p = prob.associate(est, state.max_distance,
                           inflation if gated else np.inf, subsets=subsets)
        return p.source, p.target

    unc = _association_covariance(prob, final, associate, cell, stiffness)
    if unc is not None and _sd_units(unc.newton_step, unc.covariance) > \
            NEWTON_POLISH:
        step = perturbed(final, unc.newton_step)
        pairs = prob.associate(step, state.max_distance, inflation)
        if len(pairs.source) >= min_pairs(prob.cfg):
            state.pairs = pairs
            final = estimate_on(prob, pairs, step)
            first = unc.terms_seconds
            unc = _association_covariance(prob, final, associate, cell,
                                          unc.stiffness)
            if unc is not None:
                unc.terms_seconds += first
    given_pairs = final.covariance.copy()
    if unc is not None:
        final.covariance = unc.covariance
        final.covariance_absolute = None
    return final, unc, given_pairs


def _association_covariance(prob, est, associate, cell, stiffness=None):
    try:
        return association_covariance(
            prob.src.points, prob.tgt.points, prob.src_cov, prob.tgt_cov,
            est, associate, voxel=prob.voxel, cell=cell,
            hessian=est.hessian, stiffness=stiffness, planes=prob.planes)
    except EstimationInputError:
        return None


def _sd_units(step: np.ndarray, cov: np.ndarray) -> float:
    """Return sqrt(step^T cov^+ step): a step in standard deviations."""
    return float(np.sqrt(max(step @ np.linalg.pinv(cov) @ step, 0.0)))
