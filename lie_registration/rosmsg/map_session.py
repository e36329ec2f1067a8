"""
The node's map side in sequential mode, without ROS: closures or a map.

``MapSession(config, types)`` follows the odometry of rosmsg/session.py
(``node.mapping`` or ``node.map_file``; both off by default) and returns
the extra messages of each cloud from ``step``:

* mapping (``node.mapping``): every cloud becomes a node of a pose graph
  (mapping/mapper.py) with the odometry step as its edge; at each keyframe
  the loop-closure candidates of the estimate are registered, and when
  one is kept the graph is optimized.  The correction ``map <-
  odom_frame`` (the optimized pose of the newest node times the inverse
  of its odometry pose) goes on /tf (``map_tf``) with every cloud, the
  optimized keyframe poses on ``~/path`` (``path``) after each keyframe.
* localization (``node.map_file``, a directory ``lie-registration map``
  wrote): each cloud is registered to the saved map (mapping/
  localize.py: a place-recognition fix first, then from the odometry's
  prediction); ``map <- odom_frame`` goes on /tf and the base's pose in
  the map with the registration's covariance on ``~/map_pose``
  (``map_pose``).  While there is no fix, nothing is published.

Frames (REP 105): ``map`` is the parent of ``odom_frame``.  Odometry poses
are the sensor's (``S``: the first cloud's sensor frame <- sensor); with
the mount ``E`` = base <- sensor, ``odom_frame`` is the base at the first
cloud (``odom <- base = E S E^-1``).  Localization: the saved map's frame
is ``map``; the sensor's pose ``X`` in it gives ``map <- base = X E^-1``
and ``map <- odom = X S^-1 E^-1``.  Mapping: ``map`` is the base at the
first cloud, corrected by the closures: with ``C = X S^-1`` (the newest
node's optimized pose over its odometry pose), ``map <- odom = E C E^-1``
and the path's poses ``E X E^-1``.
"""

from dataclasses import dataclass
from typing import Any, Dict, List

from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration.config import RegistrationConfig
from lie_registration.rosmsg import messages

MAP_FRAME = "map"


@dataclass
class _Step:
    pose: SimilarityEstimate
    motion: SimilarityEstimate
    status: str


class MapSession:
    """Closures or localization on top of the odometry (module doc)."""

    def __init__(self, config: RegistrationConfig,
                 types: messages.MessageTypes):
        """Load the map (``node.map_file``) or start an empty graph."""
        from lie_registration.mapping.localize import Localizer
        from lie_registration.mapping.mapfile import read_map
        from lie_registration.mapping.mapper import MapBuilder
        self.types = types
        cfg = RegistrationConfig.from_dict({     # without node.*
            k: v for k, v in config.to_dict().items()
            if k in RegistrationConfig.sections()})
        if cfg.estimation.model != "similarity":
            cfg.estimation.model = "rigid"
        self.localizer = self.builder = None
        if config.node.map_file:
            self.localizer = Localizer(read_map(config.node.map_file), cfg)
        else:
            self.builder = MapBuilder(cfg)
            self.builder.marginals = False     # poses only, online
            self._drive = self.builder.start_drive()
        self.correction = SimilarityEstimate(model="rigid")  # map <- odom
        self.closures = 0
        self.fixes = 0

    def first(self, cloud, stamp: int, extrinsic: SimilarityEstimate
              ) -> None:
        """Take the odometry's first cloud (its pose is the identity)."""
        identity = SimilarityEstimate(model="rigid")
        self.step(cloud, identity, identity, "ok", stamp, extrinsic, "", "")

    def reset(self) -> None:
        """Start a new drive of the graph (mapping): the odometry restarted."""
        if self.builder is not None:
            self._drive = self.builder.start_drive()
            self.correction = SimilarityEstimate(model="rigid")

    @property
    def mode(self) -> str:
        """Return "localization" or "mapping"."""
        return "localization" if self.localizer is not None else "mapping"

    def step(self, cloud, pose: SimilarityEstimate,
             motion: SimilarityEstimate, status: str, stamp: int,
             extrinsic: SimilarityEstimate, odom_frame: str,
             base_frame: str) -> Dict[str, Any]:
        """
        Return the map messages for the odometry's newest cloud.

        ``pose``: odom <- sensor (the odometry), ``motion``: previous <-
        this, ``extrinsic``: base <- sensor.
        """
        if self.localizer is not None:
            return self._localize(cloud, pose, motion, stamp, extrinsic,
                                  odom_frame, base_frame)
        return self._map(cloud, pose, motion, status, stamp, extrinsic,
                         odom_frame)

    def _map(self, cloud, pose, motion, status, stamp, extrinsic,
             odom_frame) -> Dict[str, Any]:
        b = self.builder
        k = b.add_frame(self._drive, cloud, _Step(pose, motion, status),
                        offset=self.correction)
        out: Dict[str, Any] = {}
        if b.nodes[k].keyframe:
            tasks = b.candidates([k])
            if tasks and b.add_closures(tasks):
                self.closures += 1
                self.correction = _bare(b.poses[k] @ pose.inverse())
            out["path"] = self._path(extrinsic, stamp)
        m = extrinsic @ self.correction @ extrinsic.inverse()
        out["map_tf"] = messages.transform_stamped(self.types, m, stamp,
                                                   MAP_FRAME, odom_frame)
        return out

    def _path(self, extrinsic, stamp):
        b = self.builder
        keys = sorted(b.clouds)
        e_inv = extrinsic.inverse()
        poses: List[SimilarityEstimate] = [extrinsic @ b.poses[k] @ e_inv
                                           for k in keys]
        stamps = [b.nodes[k].stamp if b.nodes[k].stamp is not None
                  else stamp for k in keys]
        return messages.path(self.types, poses, stamps, stamp, MAP_FRAME)

    def _localize(self, cloud, pose, motion, stamp, extrinsic, odom_frame,
                  base_frame) -> Dict[str, Any]:
        step = self.localizer.localize(cloud, motion)
        if step.fixed:
            self.fixes += 1
        if not step.ok:
            return {}
        base = step.pose @ extrinsic.inverse()
        m = step.pose @ pose.inverse() @ extrinsic.inverse()
        return {"map_tf": messages.transform_stamped(self.types, m, stamp,
                                                     MAP_FRAME, odom_frame),
                "map_pose": messages.pose_with_covariance(
                    self.types, base, stamp, MAP_FRAME)}


def map_session_for(config: RegistrationConfig,
                    types: messages.MessageTypes):
    """Return a MapSession when sequential mode asks for one, else None."""
    n = config.node
    if n.mode == "sequential" and (n.mapping or n.map_file):
        return MapSession(config, types)
    return None


def _bare(est: SimilarityEstimate) -> SimilarityEstimate:
    return SimilarityEstimate(rotation=est.rotation,
                              translation=est.translation, scale=est.scale,
                              model="rigid")
