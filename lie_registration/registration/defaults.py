"""
Settings derived from the cloud: voxel size and pair distances that fit it.

One set of metric defaults cannot serve an object of 0.25 m and a street of
100 m (a 0.5 m voxel is larger than the object).  Every length in
``config.AUTO`` whose value is 0 is derived here from the target cloud
(the reference; the source is re-voxelized at ``voxel / s`` once the scale
is known, see pipeline.py):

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
* ``correspondence.kiss_voxel_size = max(2 voxels, extent / 40)``
  (KISS-ICP's map voxel: its start needs no fine detail, and a coarse map
  keeps it cheap: 51 -> 10 ms on the KITTI pair at the derived voxel),
  ``initial_threshold = max(4 voxels, extent / 20)`` (its 2 m at 0.5 m and
  for a 40 m scan: pairs are first formed within 3x that, a start off by
  15 % of the cloud),
  ``min_motion_threshold = 0.2 voxels`` (its 0.1 m), and the outer loop
  stops when the translation changes by less than ``0.01 voxels``.

Explicit settings win.  ``derive`` returns the configuration with the
values filled in and what it chose, which the node logs and results carry.
"""

from typing import Dict, Optional, Tuple

import numpy as np
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.registration.config import AUTO, RegistrationConfig

SUBSAMPLE = 4000
MAX_POINTS = 12000
VOXELS_ACROSS = 300.0
KISS_ACROSS = 40.0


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
    grid = Cloud.trusted(pts, None)
    occupied = len(grid.voxel_downsample(voxel, "first"))
    if occupied > MAX_POINTS:
        voxel = voxel * np.sqrt(occupied / MAX_POINTS)
    return float(voxel)


def derive(cfg: RegistrationConfig, target: Cloud
           ) -> Tuple[RegistrationConfig, Dict[str, float]]:
    """
    Return (configuration with every 0 in AUTO filled in, what was chosen).

    ``cfg`` itself is not modified; when nothing is left to derive it is
    returned as it is.
    """
    todo = [name for name in AUTO if cfg.get(name) == 0.0]
    if not todo:
        return cfg, {}
    out = RegistrationConfig.from_dict(cfg.to_dict())
    chosen: Dict[str, float] = {}
    voxel = cfg.preprocess.voxel_size
    span = extent(target.points)
    if voxel == 0.0:
        voxel = voxel_for(target, span)
        chosen["preprocess.voxel_size"] = voxel
    rules = {"correspondence.kiss_voxel_size": max(2.0 * voxel,
                                                   span / KISS_ACROSS),
             "correspondence.initial_threshold": max(4.0 * voxel,
                                                     span / 20.0),
             "correspondence.min_motion_threshold": 0.2 * voxel,
             "outer.translation_tolerance": 0.01 * voxel}
    for name, value in rules.items():
        if name in todo:
            chosen[name] = float(value)
    for name, value in chosen.items():
        out.set(name, value)
    return out, chosen
