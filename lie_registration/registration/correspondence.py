"""
Correspondences from KISS-ICP: initial pose, threshold, index pairs, gating.

KISS-ICP (``kiss-icp`` 1.x, its public Python API) does what it does well:
its voxel hash map and robust point-to-point ICP give the initial rigid
pose, and its adaptive threshold bounds the pair distance (3 sigma, as in
KISS-ICP).  Its API returns poses, not pairs, so the pairs are formed here:
the nearest target point (clouds/neighbours.py) of every mapped source point
within that distance, each pair keeping the covariances of both its points.

A nearest-neighbour pair between two independent scans is not two
measurements of one physical point: along the surface the two points are
apart by up to the sampling spacing, which for a spinning LiDAR is the gap
between rings (several voxels on the ground) rather than the voxel.
``surface_covariances`` models that offset for every point of both clouds
as a plane-shaped covariance, GICP's ``(eps, 1, 1)`` shape of the local
k-neighbourhood, scaled to a standard deviation of ``spread * voxel``
along the surface.  Across the surface it adds almost nothing, so there
the measurement covariances decide: the estimate becomes a covariance-
weighted plane-to-plane fit with the sensor's real depth/lateral noise.

The pairs themselves, in both directions, come from association.py.

Pairs are gated by their Mahalanobis distance under the current W
(chi-square with 3 d.o.f.); while the residuals still exceed the model
(sigma_hat > 1 on absolute covariances) the gate widens by sigma_hat^2.
"""

import functools
from typing import Optional, Tuple

import numpy as np
from scipy.stats import chi2

from lie_registration.clouds import covariance
from lie_registration.clouds import kernels as cloud_kernels
from lie_registration.clouds import shape_kernels
from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.registration.association import Pairs
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.defaults import length
from lie_registration.estimation import kernels, pair_kernels, so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.sym3 import mahalanobis2

# KISS-ICP's settings other than its lengths (those come from
# defaults.derive): voxel map capacity and its ICP's limits (a start that
# has not converged in 50 iterations gains nothing from 450 more).
MAX_POINTS_PER_VOXEL = 20
KISS_MAX_ITERATIONS = 50
KISS_CONVERGENCE = 1e-4
# Pairs whose Mahalanobis distance exceeds this chi-square (3 d.o.f.)
# quantile are rejected (gate).
GATING_PROBABILITY = 0.99
# The error of a nearest-neighbour pair: "surface" (surface_covariances:
# an offset along the local surface of PAIR_K neighbours, SURFACE_SPREAD
# voxels per cloud, added to every point's covariance) or "none"
# (measurement covariances alone).
PAIR_MODEL = "surface"
PAIR_K = 10
SURFACE_SPREAD = 2.0


def kiss_config(cfg: RegistrationConfig):
    """
    Return the KISSConfig equivalent of our configuration.

    Cached by value: building it (pydantic-settings reads the environment
    and .env files) cost 0.25 ms, 1 % of a registration.
    """
    return _kiss_config(cfg.preprocess.max_range, cfg.preprocess.min_range,
                        length(cfg, "kiss_voxel_size"), MAX_POINTS_PER_VOXEL,
                        KISS_MAX_ITERATIONS, KISS_CONVERGENCE,
                        cfg.outer.threads or 0,
                        length(cfg, "initial_threshold"),
                        length(cfg, "min_motion_threshold"))


@functools.lru_cache(maxsize=32)
def _kiss_config(max_range, min_range, voxel_size, max_points_per_voxel,
                 max_iterations, convergence, threads, initial_threshold,
                 min_motion):
    from kiss_icp.config.config import (AdaptiveThresholdConfig, DataConfig,
                                        MappingConfig)
    from kiss_icp.config.config import RegistrationConfig as KissRegistration
    from kiss_icp.config.parser import KISSConfig

    return KISSConfig(
        data=DataConfig(max_range=max_range, min_range=min_range,
                        deskew=False),
        mapping=MappingConfig(voxel_size=voxel_size,
                              max_points_per_voxel=max_points_per_voxel),
        registration=KissRegistration(
            max_num_iterations=max_iterations,
            convergence_criterion=convergence, max_num_threads=threads),
        adaptive_threshold=AdaptiveThresholdConfig(
            initial_threshold=initial_threshold, min_motion_th=min_motion))


class KissFrontEnd:
    """
    KISS-ICP's rigid alignment and adaptive threshold.

    One instance per stream: in sequential mode the adaptive threshold
    learns from the model deviation of every registration, as KISS-ICP's
    odometry does; in pair mode it stays at its initial value.
    """

    def __init__(self, cfg: RegistrationConfig):
        """Build the KISS-ICP pieces from the configuration."""
        from kiss_icp.registration import get_registration
        from kiss_icp.threshold import get_threshold_estimator

        self.cfg = cfg
        # The stream's last source as (input cloud, prepared.PreparedCloud):
        # the next registration's target (prepared.kept_target).
        self.kept = None
        self._kiss = kiss_config(cfg)
        self._threshold = get_threshold_estimator(self._kiss)
        self._registration = get_registration(self._kiss)

    @property
    def sigma(self) -> float:
        """Return KISS-ICP's current adaptive threshold (m)."""
        return float(self._threshold.get_threshold())

    def align(self, source_points: np.ndarray, target_points: np.ndarray,
              initial: SimilarityEstimate, sigma: Optional[float] = None
              ) -> SimilarityEstimate:
        """
        Return the rigid KISS-ICP pose, keeping the initial scale.

        The source is first scaled by the initial scale s0 about its own
        origin, so the rigid ICP aligns ``s0 * source`` to the target and
        the result is (R, t, s0).  ``sigma``: the threshold to use instead
        of the adaptive one (pairs within 3 sigma).
        """
        from kiss_icp.mapping import get_voxel_hash_map
        from kiss_icp.voxelization import voxel_down_sample

        v = length(self.cfg, "kiss_voxel_size")
        s0 = initial.scale
        source = voxel_down_sample(
            np.ascontiguousarray(source_points * s0), v * 1.5)
        vmap = get_voxel_hash_map(self._kiss)
        vmap.add_points(np.ascontiguousarray(
            voxel_down_sample(np.ascontiguousarray(target_points), v * 0.5)))
        guess = np.eye(4)
        guess[:3, :3] = initial.rotation
        guess[:3, 3] = initial.translation
        sigma = self.sigma if sigma is None else sigma
        pose = self._registration.align_points_to_map(
            points=source, voxel_map=vmap, initial_guess=guess,
            max_correspondance_distance=3.0 * sigma, kernel=sigma)
        rotation, translation = snapped(pose, v)
        return SimilarityEstimate(rotation=rotation, translation=translation,
                                  scale=s0, model="rigid")

    def update(self, predicted: SimilarityEstimate,
               final: SimilarityEstimate) -> None:
        """Feed the model deviation (prediction vs result) to the threshold."""
        dev = np.linalg.inv(_rigid(predicted)) @ _rigid(final)
        self._threshold.update_model_deviation(dev)


# KISS-ICP's pose is rounded to these steps (rad; fractions of its voxel).
SNAP_ROTATION = 1e-9
SNAP_TRANSLATION = 1e-9


def snapped(pose: np.ndarray, voxel: float):
    """
    Return (R, t) of a 4x4 pose rounded to a grid far below its accuracy.

    KISS-ICP sums its normal equations with TBB's parallel reduction, whose
    order follows thread timing (with one thread too): the same input
    gives poses that differ by 1e-15, and on a pair without a clear basin
    the outer loop amplifies that into a different result and verdict.
    Rounding the rotation vector to SNAP_ROTATION rad and the translation
    to SNAP_TRANSLATION voxels makes equal inputs give equal starts (a
    difference survives only where a value lies within 1e-15 of a step's
    boundary), so that a registration is a function of its input.
    """
    w = np.round(so3.log(pose[:3, :3]) / SNAP_ROTATION) * SNAP_ROTATION
    step = SNAP_TRANSLATION * voxel
    return so3.exp(w), np.round(pose[:3, 3] / step) * step


def _rigid(est: SimilarityEstimate) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = est.rotation
    m[:3, 3] = est.translation
    return m


def surface_covariances(points: np.ndarray, spacing: float, spread: float,
                        k: int, adaptive: bool = True,
                        index: Optional[NeighbourIndex] = None,
                        planes: bool = False):
    """
    Covariance of the along-surface offset of a nearest-neighbour pair.

    GICP's plane shape of each point's k-neighbourhood (eigenvalues
    ``(1e-3, 1, 1)``) times ``sd^2`` with ``sd = spread * spacing``.
    With ``adaptive`` the local sampling decides where it is coarser than
    the voxels: ``sd = max(spread * spacing, sqrt(l1))`` with l1 the
    largest eigenvalue of the neighbourhood's own covariance (the far,
    sparse part of a LiDAR or stereo cloud), and a neighbourhood that is a
    line rather than a patch (``l2 < LINE_RATIO l1``: one ring of a
    spinning LiDAR, whose neighbours on the next ring are out of reach)
    gets ``sd^2 I``, since its surface orientation is unknown: GICP's plane
    through a line has an arbitrary normal, which biased the street scans'
    pitch by 0.9 of its standard deviation.  ``index``: a NeighbourIndex
    over these points to reuse (the target's, built for the association
    anyway).  ``planes`` (adaptive only): return (covariances, the fitted
    planes' (normals, tilt covariances), zero for lines), which the
    uncertainty's sampling terms read (registration/sampling_terms.py).
    """
    base = spread * spacing
    pts = np.asarray(points, dtype=float)
    if not adaptive:
        if len(pts) < 3:
            return covariance.surface(pts, k=k, gicp=True) * base ** 2
        return covariance.local_shape(pts, k, 1e-3, True, index, base ** 2)
    if len(pts) < 3:
        local = covariance.surface(pts, k=k, min_eigenvalue_ratio=1e-6)
        out = pair_shapes_from(local, base ** 2)
        return (out, (np.zeros((len(pts), 3)), np.zeros_like(out))) \
            if planes else out
    index = index if index is not None else NeighbourIndex(pts)
    nbr, _ = index.knn(pts, min(k, len(pts)))
    if cloud_kernels.enabled():
        return shape_kernels.pair_shapes(pts, nbr, base ** 2, LINE_RATIO,
                                         PLANE_EPSILON, planes)
    local = covariance.neighbourhood_covariances_numpy(pts, nbr)
    out = pair_shapes_from(local, base ** 2)
    if not planes:
        return out
    return out, plane_tilts_numpy(local, nbr.shape[1])


def pair_shapes_numpy(points: np.ndarray, neighbours: np.ndarray,
                      base2: float) -> np.ndarray:
    """Twin of clouds.shape_kernels.pair_shapes: the pair model from neighbours."""
    return pair_shapes_from(
        covariance.neighbourhood_covariances_numpy(points, neighbours), base2)


def plane_tilts_numpy(covs: np.ndarray, k) -> Tuple[np.ndarray, np.ndarray]:
    """
    Twin of clouds.shape_kernels.pair_shapes' planes (numpy's eigh).

    The planes' (normals, tilt covariances) from the covariances ``covs``
    of their ``k`` points (registration/sampling_terms.py, 2.).
    """
    values, vectors = np.linalg.eigh(covs)
    normal = vectors[:, :, 0]
    big = np.argmax(np.abs(normal), axis=1)
    normal = normal * np.sign(normal[np.arange(len(normal)), big])[:, None]
    inplane = np.einsum("nij,nkj->nik",
                        vectors[:, :, 1:] / np.where(
                            values[:, None, 1:] > 0, values[:, None, 1:],
                            1.0), vectors[:, :, 1:])
    f = np.maximum(values[:, 0], 0.0) / np.broadcast_to(k, len(covs))
    plane = (values[:, 1] >= LINE_RATIO * values[:, 2]) & (
        values.sum(axis=1) > 0)
    return (np.where(plane[:, None], normal, 0.0),
            np.where(plane[:, None, None], f[:, None, None] * inplane, 0.0))


def pair_shapes_from(local: np.ndarray, base2: float) -> np.ndarray:
    """
    Return the pair model's covariances from neighbourhood spreads.

    ``local`` (N, 3, 3): the covariance of each point's neighbourhood (or
    of a map voxel's points); the plane through its two largest
    eigenvectors with variance ``max(base2, l1)`` along it and
    PLANE_EPSILON of that across, or ``max(base2, l1) I`` for a line.
    """
    values, vectors = np.linalg.eigh(local)            # ascending
    l1, l2 = values[:, 2], values[:, 1]
    sd2 = np.maximum(base2, l1)
    normal = vectors[:, :, 0]
    plane = np.eye(3) - (1.0 - PLANE_EPSILON) * normal[:, :, None] * \
        normal[:, None, :]
    line = l2 < LINE_RATIO * l1
    plane[line] = np.eye(3)
    return plane * sd2[:, None, None]


# A neighbourhood whose second spread is below this fraction of its first
# is a line (its surface orientation unknown); a plane keeps this fraction
# of its in-plane variance across it (GICP's epsilon).
LINE_RATIO = 0.05
PLANE_EPSILON = 1e-3


def gate(pairs: Pairs, mapped_source, target_points, source_cov,
         target_cov, estimate: SimilarityEstimate, probability: float,
         inflation: float = 1.0, sums: bool = False):
    """
    Return the mask of pairs that pass the chi-square gate.

    ``d^2 = e^T (s^2 R V R^T + V')^-1 e <= inflation * chi2(p, 3)`` with
    the target covariances as given (measurement plus pair term);
    ``mapped_source`` is the source already mapped by ``estimate``.  The
    test is estimation/pair_kernels.py's gate_pairs (one pass, no (M, 3, 3)
    temporaries), or the numpy twin ``pair_distances``.  ``sums``: return
    (mask, (sum W, sum W e)) over the pairs kept, ``W = V^-1`` as 6
    entries (pair_kernels.gate_pairs): the best translation at the
    estimate's R and s from the same pass.
    """
    limit = inflation * chi2_quantile(probability, 3)
    if kernels.ENABLED:
        keep, w_sum, we_sum = pair_kernels.gate_pairs(
            mapped_source, target_points, pairs.source, pairs.target,
            source_cov, target_cov, estimate.rotation, estimate.scale, limit)
        return (keep, (w_sum, we_sum)) if sums else keep
    keep = pair_distances(pairs, mapped_source, target_points, source_cov,
                          target_cov, estimate) <= limit
    if not sums:
        return keep
    kept = pairs.select(keep)
    return keep, pair_kernels.translation_sums_numpy(
        mapped_source, target_points, kept.source, kept.target, source_cov,
        target_cov, estimate.rotation, estimate.scale)


@functools.lru_cache(maxsize=64)
def chi2_quantile(probability: float, dof: int) -> float:
    """Return chi2.ppf(probability, dof), cached (scipy's costs 0.2 ms)."""
    return float(chi2.ppf(probability, dof))


def pair_distances(pairs: Pairs, mapped_source, target_points, source_cov,
                   target_cov, estimate: SimilarityEstimate) -> np.ndarray:
    """Numpy twin of pair_kernels.gate_pairs: the gate's d^2 per pair."""
    e = target_points[pairs.target] - mapped_source[pairs.source]
    v = estimate.apply_covariances(source_cov[pairs.source]) + \
        target_cov[pairs.target]
    return mahalanobis2(e, v)


def gate_inflation(estimate: Optional[SimilarityEstimate],
                   absolute: bool) -> float:
    """
    How much wider than chi-square the gate must be for this estimate.

    Absolute covariances: sigma_hat^2 when above 1 (residuals the model
    does not yet explain: the alignment is still converging).  Normalized
    covariances: sigma_hat^2 always (their scale is unknown).  No estimate
    yet: no Mahalanobis gate (infinite).
    """
    if estimate is None or not np.isfinite(estimate.noise_level):
        return np.inf
    s2 = estimate.noise_level ** 2
    return max(1.0, s2) if absolute else s2
