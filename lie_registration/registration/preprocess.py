"""
Preprocessing of a cloud for registration: range, covariances, voxels.

``preprocess(cloud, cfg, voxel)``: the range filter about the sensor
origin (``preprocess.min_range`` / ``max_range``), covariances from the
configured model where the cloud has none (clouds/covariance.py), and
voxel downsampling that keeps a covariance for every kept point
(clouds/cloud.py: the mean's covariance is sum V / n^2).  The voxel is an
argument because the source is voxelized at ``voxel / s`` once the scale
is known (pipeline.py), so that both clouds are sampled alike relative to
the scene.
"""

from typing import Tuple

import numpy as np

from lie_registration.clouds import covariance
from lie_registration.clouds.cloud import Cloud, inside_range
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.errors import RegistrationError

# What a voxel keeps: "mean" (centroid, covariance sum V / n^2), "first"
# (the first point, KISS-ICP's rule) or "nearest" (the point nearest the
# centroid), the last two with their own covariance.
DOWNSAMPLE = "mean"


def fill_covariances(cloud: Cloud, cfg: RegistrationConfig) -> Cloud:
    """Return the cloud with covariances, from the model if it has none."""
    return covariance.apply_model(cloud, cfg.covariance.model_spec(),
                                  kind=cfg.covariance.kind)


def range_filter(cloud: Cloud, cfg: RegistrationConfig
                 ) -> Tuple[Cloud, np.ndarray]:
    """
    Return the points within [min_range, max_range] and their indices.

    Raises RegistrationError naming the limits and the nearest distance
    when no point is left (map or geodetic coordinates far from the
    origin need a larger max_range).
    """
    p = cfg.preprocess
    keep = np.flatnonzero(inside_range(cloud.points, p.min_range,
                                       p.max_range))
    if len(cloud) and not len(keep):
        x, y, z = cloud.points.T             # hypot: no overflow at 1e300
        near = float(np.hypot(np.hypot(x, y), z).min())
        raise RegistrationError(
            f"all {len(cloud)} points lie outside preprocess.min_range.."
            f"max_range = {p.min_range:g}..{p.max_range:g} m from the "
            f"sensor origin (nearest at {near:.4g} m); for map or geodetic "
            f"coordinates raise preprocess.max_range (up to 1e8 m)")
    return (cloud if len(keep) == len(cloud) else cloud.select(keep)), keep


def preprocess(cloud: Cloud, cfg: RegistrationConfig, voxel: float,
               downsample: bool = True, range_filter_: bool = True,
               return_counts: bool = False) -> Tuple[Cloud, np.ndarray]:
    """
    Range-filter, fill covariances, voxel-downsample (``voxel`` in m).

    ``range_filter_=False`` keeps every point (given correspondences are
    not sensor returns).

    Returns the cloud and, per point, the index of a point of the input
    cloud it stands for (itself, or its voxel's first point for "mean").
    A cloud without covariances downsampled by "mean" gets the model's
    covariance at the centroid divided by the voxel's count: the
    covariance of a mean of n points whose model covariances are alike
    (they vary slowly across a voxel), without evaluating the model at
    every input point.  Attributes (intensity, ring...) are not carried:
    registration reads points and covariances only.  ``return_counts``
    adds a third array: per point, how many input points its covariance
    averages (a voxel mean's count, else 1; surface.py).
    """
    cloud = Cloud.trusted(cloud.points, cloud.covariances, cloud.frame_id,
                          cloud.stamp, cloud.covariance_kind)
    if range_filter_:
        out, keep = range_filter(cloud, cfg)
    else:
        out, keep = cloud, np.arange(len(cloud))
    if not downsample or not len(out):
        out = fill_covariances(out, cfg)
        return _with_counts(out, keep, np.ones(len(out)), return_counts)
    mode = DOWNSAMPLE
    if mode == "mean" and out.covariances is None:
        out, kept, counts = out.voxel_downsample(
            voxel, "mean", return_index=True, return_counts=True)
        model = covariance.model_from_config(cfg.covariance.model_spec())
        covs = model(out.points) / counts[:, None, None]
        return _with_counts(
            out.with_covariances(covs, kind=cfg.covariance.kind),
            keep[kept], counts, return_counts)
    out = fill_covariances(out, cfg)
    out, kept, counts = out.voxel_downsample(voxel, mode, return_index=True,
                                             return_counts=True)
    if mode != "mean":
        counts = np.ones(len(out))      # a measured point, its own noise
    return _with_counts(out, keep[kept], counts, return_counts)


def _with_counts(cloud, index, counts, return_counts):
    return (cloud, index, counts) if return_counts else (cloud, index)
