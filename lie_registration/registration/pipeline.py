"""
Registration of two clouds without given correspondences.

``register(source, target, config, initial)``:

1. preprocess both clouds: range filter, covariances from the configured
   model where the cloud has none, voxel downsampling that keeps the first
   point of each voxel (KISS-ICP's rule) with its own covariance;
2. start from ``initial`` (identity, centroid, or a given transform) and
   refine it rigidly with KISS-ICP (correspondence.KissFrontEnd);
3. outer loop: nearest-neighbour pairs under the current estimate within
   KISS-ICP's 3-sigma distance, chi-square gating, ML estimate
   (similarity.estimate_similarity) with measurement plus pair covariances;
   repeat until the estimate and the pair set stop changing.

With ``correspondence.method = "index"`` the clouds must have equal size and
point i pairs with point i: one ML estimate, nothing else.
"""

import time
from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple, Union

import numpy as np

from lie_registration.clouds import covariance
from lie_registration.estimation import so3
from lie_registration.clouds.cloud import Cloud
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.correspondence import (Associator, gate,
                                                          gate_inflation,
                                                          KissFrontEnd, Pairs,
                                                          surface_covariances)
from lie_registration.estimation.checks import EstimationInputError, MODELS
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.similarity import estimate_similarity


class RegistrationError(RuntimeError):
    """Registration could not produce an estimate; the message says why."""


@dataclass
class RegistrationResult:
    """An estimate with the pairs that produced it and how it went."""

    estimate: SimilarityEstimate
    pairs: np.ndarray                 # (M, 2) indices into the input clouds
    num_inliers: int
    inlier_ratio: float               # inliers / preprocessed source points
    outer_iterations: int
    converged: bool
    stop_reason: str
    timing: Dict[str, float]          # seconds per stage
    num_source: int                   # points after preprocessing
    num_target: int
    initial: SimilarityEstimate       # where the ML stage started
    config: RegistrationConfig = field(default_factory=RegistrationConfig)

    def to_dict(self) -> dict:
        """Return a JSON-ready dict: estimate fields plus pipeline fields."""
        d = self.estimate.to_dict()
        d.update({"num_inliers": int(self.num_inliers),
                  "inlier_ratio": float(self.inlier_ratio),
                  "outer_iterations": int(self.outer_iterations),
                  "pipeline_converged": bool(self.converged),
                  "pipeline_stop_reason": self.stop_reason,
                  "timing": {k: float(v) for k, v in self.timing.items()},
                  "num_source": int(self.num_source),
                  "num_target": int(self.num_target),
                  "initial_matrix": self.initial.matrix().tolist(),
                  "config": self.config.to_dict()})
        return d


InitialSpec = Union[None, str, SimilarityEstimate, np.ndarray]


def fill_covariances(cloud: Cloud, cfg: RegistrationConfig) -> Cloud:
    """Return the cloud with covariances, from the model if it has none."""
    return covariance.apply_model(cloud, cfg.covariance.model_spec(),
                                  kind=cfg.covariance.kind)


def preprocess(cloud: Cloud, cfg: RegistrationConfig, downsample: bool = True,
               range_filter: bool = True) -> Tuple[Cloud, np.ndarray]:
    """
    Range-filter, fill covariances, voxel-downsample.

    Returns the cloud and, per point, the index of a point of the input
    cloud it stands for (itself, or its voxel's first point for "mean").
    A cloud without covariances downsampled by "mean" gets the model's
    covariance at the centroid divided by the voxel's count: the
    covariance of a mean of n points whose model covariances are alike
    (they vary slowly across a voxel), without evaluating the model at
    every input point.
    """
    p = cfg.preprocess
    if range_filter:
        rng2 = np.einsum("ij,ij->i", cloud.points, cloud.points)
        inside = (rng2 >= p.min_range ** 2) & (rng2 <= p.max_range ** 2)
        keep = np.flatnonzero(inside)
        if len(cloud) and not len(keep):
            near = float(np.sqrt(rng2.min()))
            raise RegistrationError(
                f"all {len(cloud)} points lie outside preprocess.min_range.."
                f"max_range = {p.min_range:g}..{p.max_range:g} m from the "
                f"sensor origin (nearest at {near:.4g} m); for map or "
                f"geodetic coordinates raise preprocess.max_range (up to "
                f"1e8 m)")
    else:
        keep = np.arange(len(cloud))
    out = cloud if len(keep) == len(cloud) else cloud.select(keep)
    if not downsample or not len(out):
        return fill_covariances(out, cfg), keep
    if p.downsample == "mean" and out.covariances is None:
        out, kept, counts = out.voxel_downsample(
            p.voxel_size, "mean", return_index=True, return_counts=True)
        model = covariance.model_from_config(cfg.covariance.model_spec())
        covs = model(out.points) / counts[:, None, None]
        return out.with_covariances(covs, kind=cfg.covariance.kind), \
            keep[kept]
    out = fill_covariances(out, cfg)
    out, kept = out.voxel_downsample(p.voxel_size, p.downsample,
                                     return_index=True)
    return out, keep[kept]


def resolve_initial(initial: InitialSpec, source: Cloud, target: Cloud,
                    cfg: RegistrationConfig) -> SimilarityEstimate:
    """Turn identity / centroid / a transform into a SimilarityEstimate."""
    spec = cfg.outer.initial if initial is None else initial
    if isinstance(spec, SimilarityEstimate):
        return spec
    if isinstance(spec, str):
        if spec == "identity":
            return SimilarityEstimate()
        if spec == "centroid":
            c, cp = source.points.mean(axis=0), target.points.mean(axis=0)
            a = np.sqrt(np.mean(np.sum((source.points - c) ** 2, axis=1)))
            b = np.sqrt(np.mean(np.sum((target.points - cp) ** 2, axis=1)))
            s = float(b / a) if a > 0 else 1.0
            if cfg.estimation.model != "similarity":
                s = 1.0
            return SimilarityEstimate(translation=cp - s * c, scale=s)
        raise RegistrationError(f"initial must be identity, centroid or a "
                                f"transform, got {spec!r}")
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
    :param initial: "identity", "centroid", a SimilarityEstimate or a 4x4
        matrix; None takes config.outer.initial.
    :param front_end: a KissFrontEnd to reuse (sequential mode keeps its
        adaptive threshold); None builds one.
    :returns: RegistrationResult.
    :raises RegistrationError: too few points or pairs, or no estimate.
    """
    cfg = config or RegistrationConfig()
    cfg.validate()
    t_start = time.perf_counter()
    timing: Dict[str, float] = {}
    index_mode = cfg.correspondence.method == "index"
    if index_mode and len(source) != len(target):
        raise RegistrationError(
            f"index correspondences need clouds of equal size, got "
            f"{len(source)} and {len(target)} points")
    # Given correspondences are not sensor returns: no range filter.
    src, src_idx = preprocess(source, cfg, downsample=not index_mode,
                              range_filter=not index_mode)
    tgt, tgt_idx = preprocess(target, cfg, downsample=not index_mode,
                              range_filter=not index_mode)
    _check_size(src, "source")
    _check_size(tgt, "target")
    absolute = (src.covariance_kind == "absolute"
                and tgt.covariance_kind == "absolute")
    start = resolve_initial(initial, src, tgt, cfg)
    timing["preprocess"] = time.perf_counter() - t_start
    if index_mode:
        every = np.arange(len(src))
        est = _estimate(src, tgt, Pairs(every, every),
                        src.covariances, tgt.covariances, cfg, start,
                        absolute, cfg.estimation.max_iterations)
        timing["estimation"] = time.perf_counter() - t_start - timing[
            "preprocess"]
        timing["total"] = time.perf_counter() - t_start
        pairs = np.stack([src_idx, tgt_idx], axis=1)
        return RegistrationResult(
            est, pairs, len(src), 1.0, 1, est.converged, est.stop_reason,
            timing, len(src), len(tgt), start, cfg)
    return _register_unpaired(src, tgt, src_idx, tgt_idx, cfg, start,
                              absolute, front_end, timing, t_start)


@dataclass
class _Loop:
    """State of the associate-and-estimate loop."""

    estimate: SimilarityEstimate
    pairs: Pairs
    iterations: int
    converged: bool
    reason: str
    max_distance: float


def _register_unpaired(src, tgt, src_idx, tgt_idx, cfg, start, absolute,
                       front_end, timing, t_start):
    t0 = time.perf_counter()
    c = cfg.correspondence
    voxel = cfg.preprocess.voxel_size
    assoc = Associator(tgt.points, cfg.outer.threads)
    src_cov, tgt_cov = src.covariances, tgt.covariances
    if c.pair_model == "surface":
        src_cov = src_cov + surface_covariances(src.points, voxel,
                                                c.surface_spread, c.pair_k)
        tgt_cov = tgt_cov + surface_covariances(tgt.points, voxel,
                                                c.surface_spread, c.pair_k)
    timing["association"] = time.perf_counter() - t0
    timing["estimation"] = 0.0
    timing["kiss_icp"] = 0.0
    front = front_end or KissFrontEnd(cfg)

    def kiss(guess):
        # KISS-ICP downsamples again (1.5 and 0.5 of its voxel), so the
        # preprocessed clouds serve as well as the raw ones, 2x faster.
        t0 = time.perf_counter()
        pose = front.align(src.points, tgt.points, guess)
        timing["kiss_icp"] += time.perf_counter() - t0
        return pose

    def loop(guess, max_iterations, max_distance=None, gated=False):
        return _associate_and_estimate(
            src, tgt, src_cov, tgt_cov, assoc, guess,
            3.0 * front.sigma if max_distance is None else max_distance,
            cfg, absolute, max_iterations, timing, gated)

    current = kiss(start)
    kiss_pose = current
    total_iterations = 0
    state = None
    # KISS-ICP is rigid: when the ML stage finds a scale change, KISS-ICP
    # runs again on the rescaled source, and so on until the scale settles
    # (a scale error of 20 % moves points 30 m away by 6 m, beyond the
    # nearest-neighbour basin of a single rigid start).
    for _ in range(cfg.outer.kiss_rounds - 1):
        if cfg.estimation.model != "similarity":
            break
        trial = loop(current, cfg.outer.round_iterations)
        total_iterations += trial.iterations
        moved = abs(trial.estimate.scale - current.scale)
        if moved <= cfg.outer.rescale_threshold * current.scale:
            state = trial
            break
        current = kiss(trial.estimate)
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
    final = _estimate(src, tgt, state.pairs, src_cov, tgt_cov, cfg,
                      state.estimate, absolute,
                      max_iterations=cfg.estimation.max_iterations)
    timing["estimation"] += time.perf_counter() - t0
    timing["total"] = time.perf_counter() - t_start
    pairs_out = np.stack([src_idx[state.pairs.source],
                          tgt_idx[state.pairs.target]], axis=1)
    return RegistrationResult(
        estimate=final, pairs=pairs_out, num_inliers=len(pairs_out),
        inlier_ratio=len(pairs_out) / len(src),
        outer_iterations=total_iterations,
        converged=state.converged and final.converged,
        stop_reason=state.reason, timing=timing, num_source=len(src),
        num_target=len(tgt), initial=kiss_pose, config=cfg)


def _associate_and_estimate(src, tgt, src_cov, tgt_cov, assoc, current,
                            max_distance, cfg, absolute, max_iterations,
                            timing, gated=False) -> _Loop:
    """
    Alternate nearest-neighbour pairs, gating and one LM step.

    The pair distance starts at KISS-ICP's 3 sigma and follows 3x the RMS
    residual down to ``distance_floor`` voxels.  The first association is
    not gated unless ``gated`` (``current`` then carries sigma_hat).  Stops
    when the pair set and the estimate stop changing (or the estimate twice
    in a row).
    """
    c = cfg.correspondence
    outer = cfg.outer
    floor = c.distance_floor * cfg.preprocess.voxel_size
    est = current if gated else None
    prev = None
    stable = 0
    state = _Loop(current, None, 0, False, "outer iteration limit",
                  max_distance)
    mapped = current.apply(src.points)
    for iteration in range(1, max_iterations + 1):
        t0 = time.perf_counter()
        pairs = assoc.nearest(mapped, max_distance)
        inflation = gate_inflation(est, absolute)
        if np.isfinite(inflation) and len(pairs.source):
            pairs = pairs.select(gate(pairs, mapped, tgt.points, src_cov,
                                      tgt_cov, current, c.gating_probability,
                                      inflation))
        timing["association"] += time.perf_counter() - t0
        if len(pairs.source) < _min_pairs(cfg):
            raise RegistrationError(
                f"only {len(pairs.source)} point pairs within "
                f"{max_distance:.3g} m after gating: the clouds do not "
                f"overlap under the current estimate")
        t0 = time.perf_counter()
        # One LM step per association (as ICP and GICP take one Gauss-
        # Newton step); the full ML solve runs once the pairs have settled.
        est = _estimate(src, tgt, pairs, src_cov, tgt_cov, cfg, current,
                        absolute, max_iterations=1, statistics=False)
        timing["estimation"] += time.perf_counter() - t0
        change = _change(est, current)
        same = prev is not None and _same_pairs(prev, pairs)
        prev, current = pairs, est
        mapped = est.apply(src.points)      # also the next association's
        residual = np.linalg.norm(tgt.points[pairs.target]
                                  - mapped[pairs.source], axis=1)
        max_distance = float(np.clip(3.0 * np.sqrt(np.mean(residual ** 2)),
                                     floor, max_distance))
        state = _Loop(est, pairs, iteration, False, "outer iteration limit",
                      max_distance)
        small = (change[0] <= outer.rotation_tolerance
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


def _estimate(src, tgt, pairs, src_cov, tgt_cov, cfg, start, absolute,
              max_iterations, statistics=True):
    e = cfg.estimation
    si, ti = pairs.source, pairs.target
    try:
        return estimate_similarity(
            src.points[si], tgt.points[ti], src_cov[si], tgt_cov[ti],
            model=e.model, initial=start, max_iterations=max_iterations,
            ftol=e.ftol, absolute_covariance=absolute, validate=False,
            statistics=statistics)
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


def _same_pairs(a, b) -> bool:
    return (len(a.source) == len(b.source)
            and np.array_equal(a.source, b.source)
            and np.array_equal(a.target, b.target))
