"""
The node's configuration: RegistrationConfig plus its own ``node.*``.

``NodeConfig`` is what registration_node declares as ROS parameters and
what ``lie-registration bag`` and ``batch`` read to process a bag as the
node would (rosmsg/session.py): every section of RegistrationConfig, and
``node`` (``NodeSection``): the pairing or sequence of clouds, the
outputs and /tf, the queues.  One default differs from register()'s:
``outer.fallback`` is ``none`` (a stream does not wait for a global
start); ``batch``, which can wait, takes ``BatchConfig``'s ``global``.
Declared, checked and written like the registration's
(registration/parameters.py).  QoS is not here: the node
takes ``qos_overrides.<topic>...`` (ros/qos.py).
"""

import math
from typing import Literal

from pydantic import Field

from lie_registration.registration.config import (ConfigError,
                                                  OuterLoopConfig,
                                                  RegistrationConfig)
from lie_registration.registration.parameters import (auto, Count, Flag,
                                                      Number, retired,
                                                      Section, unit, vector)

__all__ = ["BatchConfig", "ConfigError", "NodeConfig", "NodeSection"]


class NodeSection(Section):
    """ROS node behaviour (ros/registration_core.py, rosmsg/session.py)."""

    mode: Literal["pair", "sequential"] = Field(
        "pair", description="pair: register source/points to "
        "target/points; sequential: each points cloud to the previous one")
    queue_size: Count = Field(
        10, ge=1, le=10000,
        description="approximate-time queue length per topic")
    slop: Number = Field(0.05, ge=0.0, le=3600.0, json_schema_extra=unit("s"),
                         description="largest stamp difference of a pair")
    publish_tf: Flag = Field(
        True, description="pair mode: broadcast target <- source on /tf "
        "(tf2_ros, or the tf2_msgs make venv builds)")
    publish_aligned: Flag = Field(
        False, description="publish the source cloud mapped into the target "
        "frame on ~/aligned")
    odom_frame: str = Field(
        "odom_lidar", description="sequential mode: parent frame of the "
        "odometry (the base frame's pose at the first cloud); not odom, "
        "which wheel odometry or an EKF publishes")
    worker_queue: Count = Field(
        2, ge=1, le=1000, description="pairs waiting for the registration "
        "worker; newest win, older ones are dropped and counted")
    queue_megabytes: Number = Field(
        256.0, ge=1.0, le=1e5, json_schema_extra=unit("MB"),
        description="largest total size of the clouds waiting to be paired; "
        "beyond it the oldest are dropped and counted")
    diagnostics_period: Number = Field(
        1.0, ge=0.05, le=3600.0, json_schema_extra=unit("s"),
        description="period of the steady /diagnostics status with the "
        "counters (each pair also gets its own)")
    base_frame: str = Field(
        "", description="sequential mode: the frame whose motion every "
        "output gives, child of odom_frame (empty: the cloud's frame); its "
        "mount comes from tf (tf2_ros) or else from sensor_to_base")
    sensor_to_base: auto(vector(7, -1e8, 1e8)) = Field(
        None, description="sequential mode: pose of the sensor in "
        "base_frame, x y z qx qy qz qw (m, unit quaternion); auto: looked "
        "up on tf (needs tf2_ros)")
    publish_odom_tf: Flag = Field(
        True, description="sequential mode: broadcast odom_frame -> "
        "base_frame on /tf")
    invert_odom_tf: Flag = Field(
        False, description="sequential mode: broadcast base_frame -> "
        "odom_frame instead (for a base that already has a parent, e.g. "
        "from an EKF)")
    prior_frame: str = Field(
        "", description="sequential mode: a frame whose tf to base_frame "
        "(e.g. an EKF's odom) gives the motion prior between clouds (needs "
        "tf2_ros); empty: constant velocity")
    publish_extrinsic_tf: Flag = Field(
        False, description="sequential mode: broadcast sensor_to_base on "
        "/tf_static (base_frame -> cloud frame), for set-ups without "
        "robot_state_publisher")
    mapping: Flag = Field(
        False, description="sequential mode: loop closures on the odometry; "
        "the correction map -> odom_frame on /tf, the optimized path on "
        "~/path")
    map_file: str = Field(
        "", description="sequential mode: localize in this map (a directory "
        "written by lie-registration map): map -> odom_frame on /tf, the "
        "pose in the map with its covariance on ~/map_pose; empty: no map")


class NodeConfig(RegistrationConfig):
    """The node's parameters: the registration's sections and ``node``."""

    RETIRED = dict(RegistrationConfig.RETIRED, **{
        "node.reliable": retired(
            "node.reliable", "set qos_overrides.<input topic>.subscription."
            "reliability:=reliable (and .depth) instead, e.g. -p "
            "qos_overrides./points.subscription.reliability:=reliable")})

    node: NodeSection = Field(default_factory=NodeSection)
    # A stream of pairs is not held up by a global start unless asked.
    outer: OuterLoopConfig = Field(
        default_factory=lambda: OuterLoopConfig(fallback="none"))

    def relations(self) -> None:
        """Also: node.sensor_to_base holds a unit quaternion."""
        super().relations()
        if self.node.sensor_to_base is None:
            return
        q = self.node.sensor_to_base[3:]
        norm = math.sqrt(sum(v * v for v in q))
        if abs(norm - 1.0) > 1e-3:
            raise ConfigError(
                f"node.sensor_to_base: the quaternion {q} has norm {norm:.9g}"
                f", not 1 (within 1e-3)")


class BatchConfig(NodeConfig):
    """The node's parameters as ``batch`` takes them: it can wait."""

    outer: OuterLoopConfig = Field(default_factory=OuterLoopConfig)
