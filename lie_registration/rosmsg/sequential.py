"""
Sequential mode without ROS: one Odometry and its outputs (REP 105).

``Sequence`` runs lie_registration.Odometry on one stream of clouds for
RegistrationSession (the node and ``lie-registration bag`` alike) and
builds every output in one convention: the pose of ``node.base_frame``
(the cloud's frame when empty) in ``node.odom_frame``, stamped with the
cloud's stamp, the instant the pose refers to (odometry.py):

* ``transform`` / ``pose`` / ``scale`` / ``odom``: odom_frame <- base, the
  accumulated covariance on the pose, the step's on the twist;
* ``tf`` (``node.publish_odom_tf``): odom_frame -> base, or base ->
  odom_frame with ``node.invert_odom_tf`` (a base that has a parent);
  never a second parent: a child that already has one on /tf_static
  (``note_parent``; robot_state_publisher's base_link -> velodyne) gets no
  odometry transform, and ``parent_notice`` says once what to set;
* ``static_tf`` (``node.publish_extrinsic_tf``): base -> sensor, once.

The sensor's mount ``base <- sensor`` (``mount_source``): none when
base_frame is empty; else from tf when the node can look it up (tf2_ros
importable: ``mount_lookup``), else ``node.sensor_to_base``; with
base_frame set and neither, ``mount_source`` raises instead of guessing.
A motion prior between two stamps comes from ``prior_lookup`` (the node's
``node.prior_frame`` tf), passed to ``register_frame(prior=...)`` with
no covariance of its own (odometry.py then takes the constant-velocity
guess's spread).
"""

from typing import Callable, Dict, Optional

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration.config import ConfigError
from lie_registration.registration.odometry import Odometry, OdometryStep
from lie_registration.registration import deskew
from lie_registration.rosmsg import messages

# (frame_id, stamp_ns) -> base <- frame, or None while tf lacks it.
MountLookup = Callable[[str, int], Optional[SimilarityEstimate]]
# (previous stamp_ns, stamp_ns) -> the base's motion previous <- current.
PriorLookup = Callable[[int, int], Optional[SimilarityEstimate]]


def mount_source(config, tf_lookup: bool) -> str:
    """
    Return where the mount comes from: "none", "tf" or "sensor_to_base".

    :raises ConfigError: base_frame is set and there is neither tf nor
        node.sensor_to_base (the odometry would silently be the sensor's).
    """
    n = config.node
    if not n.base_frame:
        return "none"
    if tf_lookup:
        return "tf"
    if n.sensor_to_base:
        return "sensor_to_base"
    raise ConfigError(
        f"node.base_frame is {n.base_frame!r} but the sensor's mount is "
        f"unknown: tf2_ros is not importable, so set node.sensor_to_base "
        f"(x y z qx qy qz qw of the sensor in {n.base_frame}), or leave "
        f"node.base_frame empty for the sensor's own odometry")


def extrinsic(config) -> SimilarityEstimate:
    """Return node.sensor_to_base as the rigid motion base <- sensor."""
    v = config.node.sensor_to_base
    return SimilarityEstimate(rotation=so3.from_quaternion(v[3:]),
                              translation=list(v[:3]), model="rigid")


class Sequence:
    """An Odometry on one stream and its messages (module doc)."""

    def __init__(self, config, types: messages.MessageTypes,
                 mount_lookup: Optional[MountLookup] = None,
                 prior_lookup: Optional[PriorLookup] = None):
        """Check where the mount comes from; the odometry starts later."""
        self.config = config
        self.types = types
        self.mount_lookup = mount_lookup
        self.prior_lookup = prior_lookup
        self.source = mount_source(config, mount_lookup is not None)
        self.odometry: Optional[Odometry] = None
        self.resets = 0                 # by time jumps and by request
        self.static_tf = None
        self.no_times_notice: Optional[str] = None
        self._told_no_times = False
        # child -> parent of the static transforms seen (/tf_static): a
        # frame that has a parent gets no second one from the odometry.
        self.parents: Dict[str, str] = {}
        self.parent_notice: Optional[str] = None
        self._told_parent = False
        self._last_stamp: Optional[int] = None
        self._last_dt = 0.0
        self._finish_seconds = 0.0      # the last finish(), reported next

    def note_parent(self, parent: str, child: str) -> None:
        """Remember a static transform parent -> child seen on /tf_static."""
        self.parents[child] = parent

    def base_frame(self, cloud: Cloud) -> str:
        """Return the frame whose motion the outputs give."""
        return self.config.node.base_frame or cloud.frame_id

    def reset(self) -> None:
        """Start the odometry again at the next cloud (counted)."""
        if self.odometry is not None:
            self.odometry.reset()
        self.resets += 1
        self._last_stamp = None

    def register(self, cloud: Cloud, stamp: int):
        """
        Return (OdometryStep, None) or (None, why nothing was registered).

        The odometry is made at the first cloud whose mount is known.
        """
        if self.odometry is None:
            mount = self._mount(cloud, stamp)
            if isinstance(mount, str):
                return None, mount
            self.odometry = Odometry(self.config, mount)
            if self.config.node.publish_extrinsic_tf and mount is not None:
                self.static_tf = messages.transform_stamped(
                    self.types, mount, stamp, self.base_frame(cloud),
                    cloud.frame_id)
        if not self._told_no_times and deskew.time_field(cloud) is None:
            self._told_no_times = True
            self.no_times_notice = (
                f"clouds on {cloud.frame_id or 'the stream'} have no "
                f"per-point time field ({', '.join(deskew.TIME_FIELDS)}): "
                f"they are registered as they are, without deskewing")
        prior = None
        if self.prior_lookup is not None and self._last_stamp is not None \
                and stamp > self._last_stamp:
            prior = self.prior_lookup(self._last_stamp, stamp)
        resets = self.odometry.resets
        # The map update (and a due stiffness) waits for finish(), which
        # the node runs once the outputs are out: not in the latency.
        step = self.odometry.register_frame(cloud, prior=prior, defer=True)
        step.timing["finish_previous"] = self._finish_seconds
        self.resets += self.odometry.resets - resets
        if step.status != "failed":
            if self._last_stamp is not None and stamp > self._last_stamp:
                self._last_dt = (stamp - self._last_stamp) * 1e-9
            self._last_stamp = stamp
        return step, None

    def finish(self) -> None:
        """Do the last frame's deferred work (Odometry.flush), if any."""
        if self.odometry is not None:
            self._finish_seconds = self.odometry.flush()

    def _mount(self, cloud: Cloud, stamp: int):
        """Return base <- sensor (None: the sensor is the base) or why not."""
        if self.source == "none":
            return None
        if self.source == "sensor_to_base":
            return extrinsic(self.config)
        mount = self.mount_lookup(cloud.frame_id, stamp)
        if mount is None:
            return (f"waiting for tf {self.config.node.base_frame} <- "
                    f"{cloud.frame_id} (the sensor's mount)")
        return mount

    def messages(self, step: OdometryStep, cloud: Cloud, stamp: int) -> dict:
        """Return the outputs of a registered frame (module doc)."""
        n, t = self.config.node, self.types
        base = self.base_frame(cloud)
        pose = step.pose
        out = {
            "transform": messages.transform_stamped(t, pose, stamp,
                                                    n.odom_frame, base),
            "pose": messages.pose_with_covariance(t, pose, stamp,
                                                  n.odom_frame),
            "scale": messages.scale_stamped(t, pose, stamp, n.odom_frame),
            "odom": messages.odometry(t, pose, stamp, n.odom_frame, base,
                                      step=step.motion,
                                      dt_s=self._last_dt)}
        if n.publish_odom_tf:
            child = n.odom_frame if n.invert_odom_tf else base
            parent = self.parents.get(child)
            if parent is None or parent == (base if n.invert_odom_tf
                                            else n.odom_frame):
                out["tf"] = (messages.transform_stamped(
                    t, pose.inverse(), stamp, base, n.odom_frame)
                    if n.invert_odom_tf else out["transform"])
            elif not self._told_parent:
                self._told_parent = True
                self.parent_notice = (
                    f"not broadcasting {base if n.invert_odom_tf else n.odom_frame}"
                    f" -> {child} on /tf: {child} already has the parent "
                    f"{parent} (on /tf_static), and a frame has one parent; "
                    f"set node.base_frame:={parent} (the odometry then "
                    f"moves {parent}), or node.invert_odom_tf:=true")
        if n.publish_aligned:
            sensor = self.odometry.extrinsic.inverse() @ pose @ \
                self.odometry.extrinsic
            from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
            out["aligned"] = to_pointcloud2(
                cloud.transformed(sensor, frame_id=n.odom_frame),
                t.PointCloud2, typestore=t.typestore)
        return out
