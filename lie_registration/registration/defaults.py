"""
Settings derived from the cloud: voxel size and pair distances that fit it.

One set of metric defaults cannot serve an object of 0.25 m and a street of
100 m (a 0.5 m voxel is larger than the object).  ``preprocess.voxel_size``
left at auto (None), and the lengths of KISS-ICP's start, are derived here
from the target cloud (the reference; the source is re-voxelized at
``voxel / s`` once the scale is known, see pipeline.py):

* ``preprocess.voxel_size = max(extent / 300, 2 x step,
  step x sqrt(n / 12000))``: fine enough to keep the shape (300 voxels
  across), coarse enough that a voxel holds several points (twice the
  sampling step: about four points of a surface) and that the ML stage
  sees about 12,000 points at most (the occupied voxels are counted and the
  voxel widened once when there are more).  ``extent`` is the diagonal of the box
  spanned by the 1st and 99th percentiles of the coordinates (a few far
  points do not count); ``step`` the sampling step of the surface,
  sqrt(area per point), estimated as twice the median nearest-neighbour
  distance (its value for points spread at random over a surface) on a
  random subsample of up to 4,000 points (times sqrt(m / n)).  A 100 m street gets about
  0.5 m (KISS-ICP's 100 m range and 1 m map voxel, halved), an object of
  0.25 m a few millimetres.
* KISS-ICP's map voxel ``kiss_voxel_size = max(2 voxels, extent / 40)``
  (KISS-ICP's map voxel: its start needs no fine detail, and a coarse map
  keeps it cheap: 51 -> 10 ms on the KITTI pair at the derived voxel),
  ``initial_threshold = max(4 voxels, extent / 20)`` (its 2 m at 0.5 m and
  for a 40 m scan: pairs are first formed within 3x that, a start off by
  15 % of the cloud),
  ``min_motion_threshold = 0.2 voxels`` (its 0.1 m).  These are not
  parameters: they travel with the derived configuration (``length``).

An explicit voxel size wins.  ``derive`` returns the configuration with the
values filled in and what it chose, which the node logs and results carry.
"""

from typing import Dict, Optional, Tuple

import numpy as np
from lie_registration.clouds.cloud import Cloud, occupied_voxels
from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.errors import RegistrationError

SUBSAMPLE = 4000
MAX_POINTS = 12000
VOXELS_ACROSS = 300.0
KISS_ACROSS = 40.0
KISS_VOXELS = 2.0               # the KISS-ICP map voxel, at least (voxels)
THRESHOLD_VOXELS = 4.0          # KISS-ICP's initial threshold, at least
THRESHOLD_ACROSS = 20.0         # ... and at least the extent / this
MIN_MOTION_VOXELS = 0.2


def extent(points: np.ndarray) -> float:
    """Return the diagonal of the 1st-99th percentile box of the points."""
    if len(points) < 2:
        return 0.0
    lo, hi = np.percentile(points, [1.0, 99.0], axis=0)
    return float(np.linalg.norm(hi - lo))


def spacing(points: np.ndarray, seed: int = 0) -> float:
    """
    Return the sampling step of the surface the points sample (m).

    Twice the median nearest-neighbour distance (for points spread at
    random over a surface, the median is 0.47 sqrt(area / n)), on a random
    subsample of at most SUBSAMPLE points, scaled by sqrt(m / n): the step
    of a surface sampled n times shrinks as 1 / sqrt(n).  Duplicate points
    (distance 0) are left out.
    """
    n = len(points)
    if n < 2:
        return 0.0
    m = min(n, SUBSAMPLE)
    pick = points if m == n else points[
        np.random.default_rng(seed).choice(n, m, replace=False)]
    _, d2 = NeighbourIndex(pick).knn(pick, 2)
    d = np.sqrt(d2[:, 1])
    d = d[d > 0]
    if not len(d):
        return 0.0
    return float(2.0 * np.median(d) * np.sqrt(m / n))


def voxel_for(cloud: Cloud, span: Optional[float] = None) -> float:
    """
    Return the voxel size this module's rule gives for one cloud (m).

    ``span``: the cloud's extent when the caller has it.
    """
    pts = cloud.points
    span = extent(pts) if span is None else span
    gap = spacing(pts)
    voxel = max(span / VOXELS_ACROSS, 2.0 * gap,
                gap * np.sqrt(len(pts) / MAX_POINTS))
    if not voxel > 0:
        return 1.0
    voxel = max(float(voxel), 1e-4)
    # A cloud denser near its sensor than far from it has more occupied
    # voxels than n (step / voxel)^2 says: count them, and widen once.
    occupied = occupied_voxels(pts, voxel)
    if occupied > MAX_POINTS:
        voxel = voxel * np.sqrt(occupied / MAX_POINTS)
    return float(voxel)


def derive(cfg: RegistrationConfig, target: Cloud
           ) -> Tuple[RegistrationConfig, Dict[str, float]]:
    """
    Return (configuration with the derived lengths, what was chosen).

    ``cfg`` itself is not modified; a configuration derived before (in
    sequential mode: from the first cloud) is returned as it is.
    """
    if cfg.preprocess.voxel_size is not None and cfg._lengths:
        return cfg, {}
    out = cfg.model_copy(deep=True)
    chosen: Dict[str, float] = {}
    voxel = cfg.preprocess.voxel_size
    span = extent(target.points)
    if voxel is None:
        voxel = voxel_for(target, span)
        chosen["preprocess.voxel_size"] = voxel
        out.preprocess.voxel_size = voxel
    out._lengths = {
        "kiss_voxel_size": float(max(KISS_VOXELS * voxel,
                                     span / KISS_ACROSS)),
        "initial_threshold": float(max(THRESHOLD_VOXELS * voxel,
                                       span / THRESHOLD_ACROSS)),
        "min_motion_threshold": float(MIN_MOTION_VOXELS * voxel)}
    chosen.update(out._lengths)
    return out, chosen


def length(cfg: RegistrationConfig, name: str) -> float:
    """
    Return a length ``derive`` put on ``cfg`` (m).

    ``name``: kiss_voxel_size, initial_threshold or min_motion_threshold.
    """
    try:
        return cfg._lengths[name]
    except KeyError:
        raise RegistrationError(
            f"{name} is derived from the target cloud: pass the "
            f"configuration through defaults.derive first") from None


def with_length(cfg: RegistrationConfig, name: str, value: float
                ) -> RegistrationConfig:
    """Return a copy of a derived ``cfg`` with one length changed."""
    length(cfg, name)
    out = cfg.model_copy(deep=True)
    out._lengths = dict(cfg._lengths, **{name: float(value)})
    return out


def after_global_start(cfg: RegistrationConfig) -> RegistrationConfig:
    """
    Return the (derived) config for the local stage after a global start.

    The start is good to about a voxel, so KISS-ICP's initial threshold
    (the pair distance is 3x it) is cut to at most the voxel: wider pairs
    reach across the edges of a partial overlap and drag the
    estimate off a start that was right (measured on the room fragment of
    benchmarks/bench_global.py: 13 % of the extent with 0.5 m, 0.3 % with
    0.05 m; the object and KITTI do not care).
    """
    voxel = cfg.preprocess.voxel_size
    if 0 < length(cfg, "initial_threshold") <= voxel:
        return cfg
    return with_length(cfg, "initial_threshold", voxel)
