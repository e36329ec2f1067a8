"""
Localization in a saved map: each scan registered to the map.

``Localizer(saved_map, config)``; ``step = loc.localize(cloud, motion)``
for each scan in time order, ``motion`` the odometry's ``previous <-
current`` (None: the last motion again, constant velocity).

* First fix (and again after LOST_AFTER failures in a row): the scan's
  context is compared with the context of every node of the map
  (descriptors.py); for the FIX_CANDIDATES nearest places within
  PLACE_DISTANCE, best first, the scan is registered to the map around
  that place, from the place's pose turned by the yaw the contexts agree
  at, and if that fails, from a global start (features.py), to the map
  within FIX_RADIUS of the scan; then again from that result to the map
  near it, and the first "ok" one is the fix.  Without a recognized place the
  step is "searching".
* Then: the scan is registered to the map from the prediction (last
  pose times the motion), to the map points within NEAR_VOXELS voxels of
  the scan's points under the prediction (``_near``).  An "ok" or
  "suspect" result is the new pose; a "failed" one keeps the prediction
  (dead reckoning) and counts towards being lost.

``step.pose`` is ``map <- sensor`` with the registration's covariance:
the scan against the map taken as given (the map's own uncertainty is in
its points' covariances).  ``map <- odom`` is ``step.pose @
odom_pose.inverse()``.
"""

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.mapping import descriptors
from lie_registration.mapping.closures import PLACE_DISTANCE
from lie_registration.mapping.mapfile import SavedMap
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.errors import RegistrationError

FIX_CANDIDATES = 3
LOST_AFTER = 5
MAP_RANGE = 1e8              # m: no range filter on map coordinates
NEAR_VOXELS = 3.0            # map points this near the predicted scan
FIX_RADIUS = 3.0             # m: the same from a recognized place
CELL = 4.0                   # m: cells that cut the map first
MIN_MAP_POINTS = 100


@dataclass
class LocalizationStep:
    """One scan: its pose in the map, the verdict, whether it is fixed."""

    pose: Optional[SimilarityEstimate]     # map <- sensor (None: no fix)
    status: str                            # ok | suspect | failed | searching
    reasons: List[str] = field(default_factory=list)
    fixed: bool = False                    # a fix was made at this scan

    @property
    def ok(self) -> bool:
        """Whether the pose is the registration's ("ok" or "suspect")."""
        return self.status in ("ok", "suspect")


class Localizer:
    """Register scans to a saved map (module docstring)."""

    def __init__(self, saved_map: SavedMap,
                 config: Optional[RegistrationConfig] = None):
        """Keep the map; the voxel defaults to the map's."""
        cfg = RegistrationConfig.from_dict((config or RegistrationConfig()
                                            ).to_dict())
        if cfg.estimation.model == "rotation":
            cfg.estimation.model = "rigid"
        if cfg.preprocess.voxel_size is None:
            cfg.preprocess.voxel_size = saved_map.voxel
        cfg.validate()
        self.config = cfg
        # The map is in map coordinates: the range filter is applied to the
        # scan here, and the registration itself keeps every map point.
        self._register_cfg = RegistrationConfig.from_dict(cfg.to_dict())
        self._register_cfg.preprocess.min_range = 0.0
        self._register_cfg.preprocess.max_range = MAP_RANGE
        self.map = saved_map
        self.pose: Optional[SimilarityEstimate] = None
        self.motion = SimilarityEstimate(model=cfg.estimation.model)
        self.failures = 0
        self._keys = None            # KD-tree of the ring keys
        self._map_keys = None        # cell codes of the map's points
        self._keys_cell = 0.0

    @property
    def _track_radius(self) -> float:
        return NEAR_VOXELS * self.config.preprocess.voxel_size

    def localize(self, cloud: Cloud,
                 motion: Optional[SimilarityEstimate] = None
                 ) -> LocalizationStep:
        """Return the pose of ``cloud`` in the map (module docstring)."""
        if motion is not None:
            self.motion = motion
        if self.pose is None:
            return self._first_fix(cloud)
        guess = _bare(self.pose @ self.motion)
        result = self._register(cloud, guess, guess, self._track_radius)
        if result is not None and result.status != "failed":
            self.failures = 0
            self.pose = result.estimate
            return LocalizationStep(result.estimate, result.status,
                                    list(result.reasons))
        self.failures += 1
        reasons = ["registration to the map failed"] if result is None \
            else list(result.reasons)
        self.pose = None if self.failures >= LOST_AFTER else guess
        if self.pose is None:
            reasons.append(f"lost after {LOST_AFTER} failures: searching")
        return LocalizationStep(self.pose, "failed", reasons)

    def _register(self, cloud, guess, initial, radius):
        """Register the scan to the map points near it under ``guess``."""
        from lie_registration.registration.pipeline import register
        from lie_registration.registration.preprocess import range_filter
        try:
            scan = range_filter(cloud, self.config)[0]
            near = self._near(guess.apply(scan.points), radius)
            if len(near) < MIN_MAP_POINTS:
                return None
            return register(scan, self.map.cloud.select(near),
                            self._register_cfg, initial=initial)
        except (RegistrationError, ValueError):
            return None

    def _near(self, points: np.ndarray, radius: float) -> np.ndarray:
        """
        Return the map points within ``radius`` of the scan's points.

        A map is denser than a scan (a 64-beam sweep's rings are metres
        apart at 50 m): map points between the rings would pair with ring
        points far away, so only the map near the scan under the guess is
        registered.  Cells of CELL first (an int64 code per cell), then a
        KD-tree of the scan's voxel centres.
        """
        from lie_registration.clouds.neighbours import NeighbourIndex
        cell = max(radius, CELL)
        if self._keys_cell != cell:
            self._map_keys = _cell_keys(self.map.cloud.points, cell)
            self._keys_cell = cell
        cells = np.unique(np.floor(points / cell).astype(np.int64), axis=0)
        steps = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3,
                                     indexing="ij"), -1).reshape(-1, 3)
        wide = (cells[:, None, :] + steps[None]).reshape(-1, 3)
        box = np.flatnonzero(np.isin(self._map_keys, _encode(wide)))
        if len(box) == 0:
            return box
        centres = np.unique(np.floor(points / (0.5 * radius)), axis=0)
        index = NeighbourIndex((centres + 0.5) * (0.5 * radius))
        _, d2 = index.nearest(self.map.cloud.points[box])
        return box[d2 <= radius * radius]

    def places(self, cloud: Cloud) -> List[tuple]:
        """Return (distance, node, yaw) of the best places for a scan."""
        from scipy.spatial import cKDTree
        if self._keys is None:
            self._keys = cKDTree(descriptors.ring_key(self.map.contexts))
        ctx = descriptors.scan_context(cloud.points)
        k = min(descriptors.RING_KEY_NEIGHBOURS * FIX_CANDIDATES,
                len(self.map.contexts))
        _, idx = self._keys.query(descriptors.ring_key(ctx), k=k)
        found = []
        for node in np.atleast_1d(idx):
            d, yaw = descriptors.distance(self.map.contexts[node], ctx)
            if d < PLACE_DISTANCE:
                found.append((d, int(node), yaw))
        return sorted(found)[:FIX_CANDIDATES]

    def _first_fix(self, cloud: Cloud) -> LocalizationStep:
        places = self.places(cloud)
        if not places:
            return LocalizationStep(None, "searching",
                                    ["no place of the map recognized"])
        for _, node, yaw in places:
            place = SimilarityEstimate.from_matrix(self.map.poses[node],
                                                   model="rigid")
            guess = _bare(place @ SimilarityEstimate(
                rotation=so3.exp([0.0, 0.0, yaw]), model="rigid"))
            for start in (guess, "global"):
                # Loosely cut first (the place is metres away), then again
                # around the result: the fix needs the verdict "ok" there.
                coarse = self._register(cloud, guess, start, FIX_RADIUS)
                if coarse is None or coarse.status == "failed":
                    continue
                result = self._register(cloud, coarse.estimate,
                                        coarse.estimate, self._track_radius)
                if result is not None and result.status == "ok":
                    self.pose, self.failures = result.estimate, 0
                    return LocalizationStep(result.estimate, "ok",
                                            fixed=True)
        return LocalizationStep(None, "searching",
                                [f"{len(places)} places recognized, none "
                                 f"registered with verdict ok"])


def _encode(cells: np.ndarray) -> np.ndarray:
    """Return one int64 code per integer cell (each index within 2^20)."""
    c = cells + (1 << 20)
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def _cell_keys(points: np.ndarray, cell: float) -> np.ndarray:
    return _encode(np.floor(points / cell).astype(np.int64))


def _bare(est: SimilarityEstimate) -> SimilarityEstimate:
    return SimilarityEstimate(rotation=so3.project(est.rotation),
                              translation=np.array(est.translation),
                              scale=float(est.scale), model=est.model)
