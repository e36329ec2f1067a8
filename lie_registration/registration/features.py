"""
A global start without an initial guess, scale included: FPFH matches.

``global_start(source, target, cfg)`` (``register(..., initial="global")``,
``outer.initial: global``):

1. FPFH features (Open3D: normals from a radius of ``NORMAL_RADIUS``
   voxels, histograms over ``FEATURE_RADIUS`` voxels) of the target at the
   feature voxel ``v`` (``preprocess.voxel_size``), and of the source for each scale hypothesis
   ``s_k`` at ``v / s_k`` with radii divided by ``s_k``: FPFH is not
   scale-invariant, its neighbourhoods must cover the same surface in both
   clouds.  The hypotheses are ``s0 * SCALE_FACTOR^k``, ``k = 0, +-1,
   ..., +-SCALE_HYPOTHESES``, nearest first, with ``s0`` the ratio of the clouds'
   RMS spreads about their centroids (exact for two views of one whole
   object, rough for scans); model "rigid" / "rotation": s = 1 only;
2. matches: nearest neighbours in feature space (exact, by blocks), kept
   when mutual (``MUTUAL``) and when the nearest is clearly nearer than the
   second (Lowe's ``RATIO``), at most ``MAX_MATCHES`` by that ratio;
3. robust_similarity on the matched points (estimation/robust.py): a
   match between two independent samplings is off by up to the sampling
   spacing, so each side's covariance gets ``(MATCH_SIGMA * voxel)^2 I``
   added to the sensor's (absolute covariances; normalized ones are left
   out, their scale being unknown);
4. among the hypotheses whose consistent set is clearly above chance, the
   one under which most source points land on the target wins (the
   search and its stopping rule: global_start's docstring);
5. ``refine``: trimmed ICP on the feature centroids, pair distance from 3
   feature voxels down to one.

The result is a start for the local ML registration (pipeline.py), not
the final estimate.  Points whose FPFH cannot be computed (no neighbour
within the radius: all-zero histograms) are left out; fewer than
``MIN_FEATURES`` usable points, no matches, or no hypothesis with a
trustworthy consistent set raise GlobalStartError with the reason.
"""

import copy
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np
from scipy.spatial import cKDTree

from lie_registration.errors import LieRegistrationError
from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation.checks import EstimationInputError
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.similarity import estimate_similarity
from lie_registration.registration.config import RegistrationConfig

ORIENT = True
MAX_FEATURES = 6000      # at most this many descriptors per cloud are matched
MIN_FEATURES = 10        # usable FPFH points needed in each cloud
MIN_INLIERS = 6          # below this, a consistent set proves little
# A hypothesis counts when its consistent set is this many times the clique
# a random graph of the same density would have: measured on unrelated
# clouds (an object against noise or another mesh) chance sets reached 2.1
# times it, right ones on the room fragment 2.9 and more.
ABOVE_CHANCE = 2.5
# The steps' settings (module docstring; radii and sigma in voxels).
NORMAL_RADIUS, FEATURE_RADIUS, MAX_NEIGHBOURS = 2.0, 5.0, 100
MUTUAL, RATIO, MAX_MATCHES, MATCH_SIGMA = True, 1.0, 3000, 0.5
SCALE_HYPOTHESES, SCALE_FACTOR = 2, 1.25


class GlobalStartError(LieRegistrationError, ValueError):
    """No global start could be found; the message says why."""


@dataclass
class Features:
    """FPFH descriptors of the usable voxel centroids of a cloud."""

    index: np.ndarray         # (M,) a cloud index per centroid (its first)
    points: np.ndarray        # (M, 3) voxel centroids
    covariances: Optional[np.ndarray]   # (M, 3, 3) of the centroids
    descriptors: np.ndarray   # (M, 33)
    voxel: float


@dataclass
class GlobalStart:
    """The chosen start with how it was found."""

    estimate: SimilarityEstimate
    matches: np.ndarray       # (M, 2) source / target cloud indices
    inliers: np.ndarray       # (M,) bool, which matches robust kept
    scale_prior: float
    hypotheses: List[Tuple[float, int]] = field(default_factory=list)
    timing: Dict[str, float] = field(default_factory=dict)


def fpfh(cloud: Cloud, voxel: float, normal_radius: float,
         feature_radius: float, max_nn: int = 100) -> Features:
    """
    Return FPFH descriptors (Open3D) of the cloud's voxel centroids.

    Cloud.voxel_downsample ("mean": centroids with covariance sum V / n^2)
    first; radii are in voxels.  A centroid with no neighbour within the
    feature radius has an all-zero histogram and is dropped; of more than
    MAX_FEATURES usable centroids a seeded random sample is kept (the
    exact matching costs their product).
    """
    import open3d as o3d
    down, index = cloud.voxel_downsample(voxel, "mean", return_index=True)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(down.points))
    search = o3d.geometry.KDTreeSearchParamHybrid
    pcd.estimate_normals(search(radius=normal_radius * voxel, max_nn=30))
    if ORIENT:
        pcd.orient_normals_towards_camera_location(down.points.mean(axis=0))
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, search(radius=feature_radius * voxel, max_nn=max_nn))
    desc = np.asarray(feat.data).T
    usable = np.flatnonzero(np.any(desc != 0.0, axis=1))
    if len(usable) > MAX_FEATURES:          # bound the matching's cost
        rng = np.random.default_rng(len(usable))
        usable = np.sort(rng.choice(usable, MAX_FEATURES, replace=False))
    covs = None if down.covariances is None else down.covariances[usable]
    if covs is not None and cloud.covariance_kind != "absolute":
        covs = None
    return Features(index[usable], down.points[usable], covs,
                    np.ascontiguousarray(desc[usable]), voxel)


def match(src: Features, tgt: Features, mutual: bool = True,
          ratio: float = 1.0, max_matches: int = 3000) -> np.ndarray:
    """
    Return (M, 2) indices into src / tgt features of the kept matches.

    Nearest neighbours in descriptor space; ``mutual``: the target's
    nearest source must be the same point; ``ratio`` < 1: Lowe's test
    ``d1 < ratio d2``.  At most ``max_matches``, best ratio first.
    """
    near, score, back = nearest_descriptors(src.descriptors,
                                            tgt.descriptors)
    keep = np.ones(len(near), bool)
    if mutual:
        keep &= back[near] == np.arange(len(near))
    if ratio < 1.0:
        keep &= score < ratio
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(score[idx], kind="stable")[:max_matches]]
    return np.stack([idx, near[idx]], axis=1)


def nearest_descriptors(a: np.ndarray, b: np.ndarray, block: int = 512):
    """
    Exact nearest neighbours both ways between descriptor sets, by blocks.

    Returns (nearest b of each a, its distance over the second nearest's,
    nearest a of each b).  Squared distances ``|a|^2 + |b|^2 - 2 a.b`` in
    float32 blocks of ``block`` rows, one matrix product each, on one BLAS
    thread (two threads on this shared 2-core machine were 3x slower):
    about 65 ms for 3,600 x 3,500 FPFH descriptors, where scipy's cKDTree
    in 33 dimensions took 200-290 ms.
    """
    a32 = np.ascontiguousarray(a, dtype=np.float32)
    bt = np.ascontiguousarray(np.asarray(b, dtype=np.float32).T)
    na = np.einsum("ij,ij->i", a32, a32)
    nb = np.einsum("ij,ji->i", bt.T, bt)
    near = np.zeros(len(a), np.int64)
    score = np.zeros(len(a))
    col_best = np.full(len(nb), np.inf, np.float32)
    col_arg = np.zeros(len(nb), np.int64)
    cols_all = np.arange(len(nb))
    from lie_registration.estimation.robust_kernels import one_blas_thread
    with one_blas_thread():
        for start in range(0, len(a), block):
            d2 = a32[start:start + block] @ bt
            d2 *= -2.0
            d2 += nb
            d2 += na[start:start + block, None]
            r = np.arange(len(d2))
            j1 = d2.argmin(axis=1)
            v1 = d2[r, j1].copy()
            if d2.shape[1] > 1:
                d2[r, j1] = np.inf
                v2 = d2.min(axis=1)
                d2[r, j1] = v1
                with np.errstate(divide="ignore", invalid="ignore"):
                    score[start:start + block] = np.where(
                        v2 > 0, np.sqrt(np.maximum(v1, 0.0) / v2), 0.0)
            near[start:start + block] = j1
            rows = d2.argmin(axis=0)
            vals = d2[rows, cols_all]
            better = vals < col_best
            col_best[better] = vals[better]
            col_arg[better] = rows[better] + start
    return near, score, col_arg


def spread(points: np.ndarray) -> float:
    """Return the RMS distance of the points from their centroid."""
    c = points.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum((points - c) ** 2, axis=1))))


def scale_hypotheses(prior: float, count: int, factor: float
                     ) -> List[float]:
    """Return prior * factor^k, k = 0, 1, -1, 2, -2, ... (|k| <= count)."""
    out = [prior]
    for k in range(1, count + 1):
        out += [prior * factor ** k, prior / factor ** k]
    return out


@dataclass
class _Hypothesis:
    scale: float              # the scale the source features were made at
    estimate: SimilarityEstimate
    inliers: int
    chance: float
    pairs: np.ndarray         # (M, 2) cloud indices of the matches
    fitness: float = 0.0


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
    features); the search stops at a hypothesis that its own estimate
    confirms with three times the chance clique.  The fittest wins.

    :param source: the (preprocessed) source cloud.
    :param target: the (preprocessed) target cloud.
    :param config: RegistrationConfig; its ``preprocess.voxel_size`` and
        ``estimation.model``.
    :raises GlobalStartError: too few usable features, no matches, or no
        consistent set of matches at any scale hypothesis.
    """
    cfg = config or RegistrationConfig()
    t0 = time.perf_counter()
    voxel = cfg.preprocess.voxel_size
    tgt_f = _features(target, voxel, "target")
    prior = spread(target.points) / max(spread(source.points), 1e-300)
    if cfg.estimation.model == "similarity":
        queue = scale_hypotheses(prior, SCALE_HYPOTHESES, SCALE_FACTOR)
    else:
        queue = [1.0]
    out = GlobalStart(SimilarityEstimate(), np.zeros((0, 2), int),
                      np.zeros(0, bool), prior,
                      timing={"target_features": time.perf_counter() - t0})
    fit = _Fitness(source, target, 2.0 * cfg.preprocess.voxel_size)
    found: List[_Hypothesis] = []
    tried: List[float] = []
    why = "no scale hypothesis was tried"
    while queue and len(tried) < 2 * SCALE_HYPOTHESES + 3:
        s = queue.pop(0)
        if any(abs(np.log(s / t)) < 0.02 for t in tried):
            continue
        tried.append(s)
        h, why = _hypothesis(source, target, tgt_f, s, voxel, cfg, why)
        out.hypotheses.append((s, 0 if h is None else h.inliers))
        if h is None:
            continue
        if h.inliers < max(MIN_INLIERS, ABOVE_CHANCE * h.chance) \
                or h.estimate.degenerate:
            why = (f"scale {s:.3g}: {h.inliers} consistent matches, chance "
                   f"{h.chance:.1f}")
            continue
        h.fitness = fit(h.estimate)
        found.append(h)
        if abs(np.log(h.estimate.scale / s)) > 0.03:
            queue.insert(0, h.estimate.scale)     # follow its scale
        elif h.inliers >= 3.0 * h.chance:
            break                                 # confirmed, clearly
    out.timing["total"] = time.perf_counter() - t0
    if not found:
        raise GlobalStartError(
            f"global start failed: no scale hypothesis "
            f"({', '.join(f'{s:.3g}' for s in tried)}) gave a consistent "
            f"set of feature matches clearly above chance (last: {why})")
    best = max(found, key=lambda h: (h.fitness, h.inliers))
    out.estimate, out.matches = best.estimate, best.pairs
    out.inliers = best.estimate.inliers
    out.estimate = refine(best.estimate, source, target, voxel,
                          cfg.estimation.model)
    out.timing["total"] = time.perf_counter() - t0
    return out


def refine(est: SimilarityEstimate, source: Cloud, target: Cloud,
           voxel: float, model: str, rounds: int = 10) -> SimilarityEstimate:
    """
    Tighten a start by trimmed ICP on the feature voxel centroids.

    Nearest target centroid of each mapped source centroid within a
    distance that starts at 3 feature voxels and shrinks by 0.7 per round
    down to one voxel; ML (isotropic) on those pairs.  Pairs beyond the
    distance are left out, so the parts outside a partial overlap do not
    pull (the robust start is good to a few degrees on the room fragment;
    this brings it to a fraction of one, which the local stage then
    keeps).  Returns ``est`` unchanged when too few pairs form.
    """
    src, _ = source.voxel_downsample(voxel, "mean", return_index=True)
    tgt, _ = target.voxel_downsample(voxel, "mean", return_index=True)
    tree = cKDTree(tgt.points)
    limit = 3.0 * voxel
    current = est
    for _ in range(rounds):
        d, j = tree.query(current.apply(src.points), k=1,
                          distance_upper_bound=limit)
        ok = np.isfinite(d)
        if ok.sum() < MIN_FEATURES:
            break
        try:
            current = estimate_similarity(src.points[ok], tgt.points[j[ok]],
                                          model=model, initial=current,
                                          max_iterations=20,
                                          statistics=False)
        except EstimationInputError:
            break
        limit = max(voxel, 0.7 * limit)
    out = copy.copy(est)
    out.rotation, out.translation = current.rotation, current.translation
    out.scale = current.scale
    return out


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
            _match_covs(src_f, a, MATCH_SIGMA * voxel / s),
            _match_covs(tgt_f, b, MATCH_SIGMA * voxel),
            model=cfg.estimation.model)
    except EstimationInputError as err:
        return None, f"scale {s:.3g}: {err}"
    return _Hypothesis(s, est, int(est.inliers.sum()), rep.chance,
                       np.stack([src_f.index[a], tgt_f.index[b]], axis=1)
                       ), why


class _Fitness:
    """Fraction of (a sample of) source points near the target under S."""

    def __init__(self, source: Cloud, target: Cloud, distance: float,
                 sample: int = 3000):
        step = max(1, len(source) // sample)
        self.points = source.points[::step]
        self.target = target.points
        self.distance = distance
        self._tree = None

    def __call__(self, est: SimilarityEstimate) -> float:
        if self._tree is None:
            self._tree = cKDTree(self.target)
        d, _ = self._tree.query(est.apply(self.points), k=1,
                                distance_upper_bound=self.distance)
        return float(np.mean(np.isfinite(d)))


def _features(cloud: Cloud, voxel: float, name: str) -> Features:
    feats = fpfh(cloud, voxel, NORMAL_RADIUS, FEATURE_RADIUS,
                 MAX_NEIGHBOURS)
    if len(feats.index) < MIN_FEATURES:
        raise GlobalStartError(
            f"only {len(feats.index)} {name} points have FPFH features at "
            f"voxel {voxel:.3g} (neighbours within {FEATURE_RADIUS} "
            f"voxels); at least {MIN_FEATURES} are needed: the cloud is "
            "too sparse for preprocess.voxel_size")
    return feats


def _match_covs(feats: Features, idx: np.ndarray, sigma: float
                ) -> np.ndarray:
    """Centroid covariances (absolute ones) plus the match offset sigma^2 I."""
    out = np.broadcast_to(np.eye(3) * sigma ** 2, (len(idx), 3, 3)).copy()
    if feats.covariances is not None:
        out += feats.covariances[idx]
    return out
