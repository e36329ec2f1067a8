"""
Whether a registration can be used: "ok", "suspect" or "failed", and why.

``converged`` says the iterations stopped, not that they stopped in the
right place: over a basin test a quarter of the runs flagged converged
were wrong.  The verdict weighs evidence that predicts a wrong result
(benchmarks/bench_trust.py measures how well), gathered at the final
estimate into ``RegistrationResult.evidence``:

* **overlap**: the fraction of each cloud within two voxels of the other
  (Open3D's "fitness", both ways); a wrong alignment leaves much of both
  clouds without a partner, a scan registered into a larger map covers
  little of the map but nearly all of itself (so the larger of the two
  counts);
* **residuals**: the RMS distance of the pairs in voxels, and sigma_hat
  against absolute covariances (chi-square);
* **stability** (evidence only): how much of the stiffness re-association
  leaves (uncertainty.py); it is below zero where a direction is nearly
  free, which the precision test below judges by its consequence;
* **precision**: the standard deviations of the fit's spread against the
  tolerances of a right result (2 deg, 2 % of the extent, 1 % scale):
  an estimate that cannot be told from a wrong one is not "ok".  The
  spread is the reported covariance without its bias term ``b b^T``
  (``Uncertainty.spread``, sampling_terms.py): b is the pull of the
  pairs' along-surface offsets, the same in every trial, which the fit
  cannot see and no other pose would fit better; it is bounded by their
  RMS along-surface offset, which the residual test judges.  Judged with
  b, a right estimate on sparse or nearly free geometry would be called
  unusable for a bias of a fraction of a voxel, not for an imprecise fit;
* **conditioning**: a rank-deficient Hessian (collinear points, a plane,
  a corridor) and absurd point covariances (larger than the cloud);
* **limits**: iteration limits, a scale that never settled, a scale
  implausibly far from the start;
* **ambiguity**: a second, distinct pose that a symmetry of the scene
  gives (a room turned by 180 deg) and that fits nearly as many points
  (ambiguity.py): "suspect", the reason naming that pose.

``judge`` returns the status, the reasons (empty when "ok"), the
evidence and the ambiguous alternative pose (None when there is none).
Thresholds are the named constants below, chosen on a basin test of three
scene kinds and checked on another (bench_trust.py).
"""

from typing import Dict, List, Optional, Tuple

import numpy as np
from scipy.stats import chi2

from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration import ambiguity, defaults
from lie_registration.registration.association import maps
from lie_registration.registration.loop import KISS_ROUNDS

# A right result is within these (the basin test's definition).
RIGHT_ROTATION = np.radians(2.0)
RIGHT_TRANSLATION = 0.02          # of the extent
RIGHT_SCALE = 0.01
# "failed" below these overlaps (fraction of a cloud near the other).
FAILED_OVERLAP = 0.15
# "suspect" below these.
SUSPECT_OVERLAP = 0.5
# Standard deviations above this fraction of the right-result tolerance
# make a result "suspect", above the tolerance itself "failed" (it cannot
# be told from a wrong one).
SUSPECT_PRECISION = 1.0 / 3.0
FAILED_PRECISION = 1.0
# RMS pair distance, in voxels, above which the alignment is doubtful.
SUSPECT_RMS_VOXELS = 2.5
# sigma_hat against absolute covariances: chi-square beyond this
# probability, or covariances this many times larger than the residuals.
CHI2_PROBABILITY = 0.999999
TOO_SMALL_SIGMA = 0.01
# A scale beyond this factor of the start is implausible (a local
# registration gets scales of 0.5-2 right from the identity).
SCALE_RANGE = 5.0
# Point covariances with a standard deviation beyond this fraction of the
# cloud's extent are absurd.
ABSURD_COVARIANCE = 0.25
FITNESS_VOXELS = 2.0
CELLS_ACROSS = 8.0
MIN_CELL_VOXELS = 3.0


def cell_size(points: np.ndarray, voxel: float) -> float:
    """Return the grid cell that groups pairs for the sandwich (m)."""
    return max(defaults.extent(points) / CELLS_ACROSS,
               MIN_CELL_VOXELS * voxel)


def _fitness(assoc, est: SimilarityEstimate, distance: float):
    """Fractions of source and target points within distance of the other."""
    fwd, back = maps(est)
    near = distance / est.scale
    d2_f = assoc.forward.nearest(assoc.source, *fwd,
                                 max_distance=distance)[1]
    d2_r = assoc.reverse.nearest(assoc.target, *back, max_distance=near)[1]
    return (np.count_nonzero(d2_f <= distance * distance) / len(d2_f),
            np.count_nonzero(d2_r <= near * near) / len(d2_r))


def _covariance_sd(covs: np.ndarray) -> float:
    """Median standard deviation (sqrt of the largest variance) of covs."""
    diag = np.einsum("nii->ni", covs)
    return float(np.sqrt(np.median(diag.max(axis=1))))


def judge(prob, est: SimilarityEstimate, state, unc, scale_settled: bool,
          outer_iterations: int, start_scale: float = 1.0
          ) -> Tuple[str, List[str], Dict[str, float],
                     Optional[SimilarityEstimate]]:
    """Return (status, reasons, evidence, alternative) (module doc)."""
    cfg = prob.cfg
    voxel = prob.voxel
    span = defaults.extent(prob.tgt.points)
    ev: Dict[str, float] = {}
    failed: List[str] = []
    suspect: List[str] = []
    fit_s, fit_t = _fitness(prob.assoc, est, FITNESS_VOXELS * voxel)
    ev["overlap_source"], ev["overlap_target"] = fit_s, fit_t
    pairs = state.pairs
    residual = (prob.tgt.points[pairs.target]
                - est.apply(prob.src.points[pairs.source]))
    ev["rms_voxels"] = float(np.sqrt(np.mean(np.sum(residual ** 2, 1)))
                             / voxel)
    ev["noise_level"] = float(est.noise_level)
    overlap_evidence(fit_s, fit_t, ev, failed, suspect)
    if unc is not None:
        ev["stable"] = float(unc.stable)
        ev["stiffness_ratio"] = float(unc.stiffness_ratio)
        ev["groups"] = float(unc.groups)
    else:
        suspect.append("no covariance by association could be computed")
    precision_evidence(est, span, ev, failed, suspect,
                       None if unc is None else unc.spread)
    alt, ev["ambiguity"] = ambiguity.alternative(
        prob.src.points, prob.assoc.forward.index, est, voxel)
    if alt is not None:
        suspect.append(alt.reason())
    _covariance_evidence(prob, span, ev, suspect)
    limits_evidence(cfg, est, state, scale_settled, outer_iterations,
                    start_scale, ev, suspect)
    residual_evidence(est, prob.absolute, ev, suspect)
    return (status(failed, suspect), failed + suspect, ev,
            None if alt is None else alt.estimate)


def overlap_evidence(fit_s: float, fit_t: Optional[float], ev, failed,
                     suspect) -> None:
    """
    Judge the overlap fractions and the pairs' RMS (``ev["rms_voxels"]``).

    The better-covered cloud decides: a scan inside a map covers little of
    the map but all of itself.  ``fit_t`` None: the target is a map, only
    the scan's fraction is known.
    """
    overlap = fit_s if fit_t is None else max(fit_s, fit_t)
    within = f"within {FITNESS_VOXELS:g} voxels of the"
    if overlap < FAILED_OVERLAP:
        failed.append(
            f"only {100 * overlap:.0f} % of "
            + ("the scan lies " + within + " map" if fit_t is None else
               "either cloud lies " + within + " other")
            + ": the clouds do not overlap under the estimate")
    elif overlap < SUSPECT_OVERLAP:
        suspect.append(
            f"low overlap: {100 * fit_s:.0f} % of the "
            + ("scan lies " + within + " map" if fit_t is None else
               f"source and {100 * fit_t:.0f} % of the target lie "
               + within + " other"))
    if ev["rms_voxels"] > SUSPECT_RMS_VOXELS:
        suspect.append(f"the pairs are {ev['rms_voxels']:.2f} voxels apart "
                       "(RMS): the surfaces do not meet")


def precision_evidence(est: SimilarityEstimate, span: float, ev, failed,
                       suspect, spread: Optional[np.ndarray] = None) -> None:
    """
    Judge the standard deviations against a right result's tolerances.

    Those of ``spread``, the fit's (module doc), where given; else those
    of ``est.covariance``.
    """
    sd = est.standard_deviations if spread is None else np.sqrt(
        np.maximum(np.diag(spread), 0.0))
    ev["sd_rotation_deg"] = float(np.degrees(np.linalg.norm(sd[:3])))
    ev["sd_translation"] = float(np.linalg.norm(sd[3:6]))
    ev["sd_scale"] = float(sd[6] / est.scale)
    limits = (RIGHT_ROTATION, RIGHT_TRANSLATION * span, RIGHT_SCALE)
    values = (np.linalg.norm(sd[:3]), ev["sd_translation"], ev["sd_scale"])
    for name, value, limit in zip(("rotation", "translation", "scale"),
                                  values, limits):
        if value > FAILED_PRECISION * limit:
            failed.append(f"no usable {name}: standard deviation "
                          f"{_fmt(name, value)} exceeds "
                          f"{_fmt(name, limit)}")
        elif value > SUSPECT_PRECISION * limit:
            suspect.append(f"imprecise {name}: standard deviation "
                           f"{_fmt(name, value)} is over a third of "
                           f"{_fmt(name, limit)}")
    if est.degenerate:
        suspect.append(f"degenerate geometry: {est.degeneracy}")


def _fmt(name: str, value: float) -> str:
    if name == "rotation":
        return f"{np.degrees(value):.3g} deg"
    if name == "translation":
        return f"{value:.3g} m"
    return f"{100 * value:.3g} %"


def _covariance_evidence(prob, span, ev, suspect) -> None:
    sd = max(_covariance_sd(prob.src.covariances) * prob.source_voxel_scale,
             _covariance_sd(prob.tgt.covariances))
    ev["covariance_sd_over_extent"] = sd / span if span > 0 else np.inf
    if not sd <= ABSURD_COVARIANCE * span:
        suspect.append(f"absurd point covariances: a typical standard "
                       f"deviation of {sd:.3g} m against a cloud extent of "
                       f"{span:.3g} m")


def limits_evidence(cfg, est, state, scale_settled, outer_iterations,
                    start_scale, ev, suspect) -> None:
    """Judge iteration limits and a scale implausibly far from the start."""
    if not state.converged:
        suspect.append(f"the outer loop stopped before settling "
                       f"({state.reason}; {outer_iterations} iterations)")
    if not est.converged:
        suspect.append(f"the final ML solve did not converge "
                       f"({est.stop_reason})")
    if not scale_settled:
        suspect.append("the scale was still changing after "
                       f"{KISS_ROUNDS} KISS-ICP rounds")
    change = est.scale / start_scale
    ev["scale_change"] = float(change)
    if est.model == "similarity" and not (
            1.0 / SCALE_RANGE <= change <= SCALE_RANGE):
        suspect.append(f"the scale changed by a factor {change:.4g} from the "
                       "start: a local registration rarely gets that far "
                       "right")


def residual_evidence(est, absolute, ev, suspect) -> None:
    """Judge sigma_hat against absolute covariances (chi-square)."""
    if not absolute:
        return
    dof = 3 * est.num_points - int(np.count_nonzero(np.diag(est.hessian)))
    sigma2 = est.noise_level ** 2
    if dof > 0 and sigma2 * dof > chi2.ppf(CHI2_PROBABILITY, dof):
        suspect.append(f"residuals exceed their covariances: sigma_hat = "
                       f"{est.noise_level:.3g} (1 expected)")
    if est.noise_level < TOO_SMALL_SIGMA:
        suspect.append(f"the covariances are far larger than the residuals "
                       f"(sigma_hat = {est.noise_level:.3g}): are they in "
                       "m^2?")


def status(failed: List[str], suspect: List[str]) -> str:
    """Return "failed", "suspect" or "ok" from the two lists of reasons."""
    if failed:
        return "failed"
    return "suspect" if suspect else "ok"


def judge_known_pairs(est: SimilarityEstimate, absolute: bool, cfg
                      ) -> Tuple[str, List[str], Dict[str, float]]:
    """Return (status, reasons, evidence) for given correspondences."""
    suspect: List[str] = []
    ev = {"noise_level": float(est.noise_level)}
    if est.degenerate:
        suspect.append(f"degenerate geometry: {est.degeneracy}")
    if not est.converged:
        suspect.append(f"the ML solve did not converge ({est.stop_reason})")
    residual_evidence(est, absolute, ev, suspect)
    return status([], suspect), suspect, ev
