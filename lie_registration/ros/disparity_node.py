"""
disparity_node: stereo_msgs/DisparityImage -> PointCloud2 with covariances.

Each disparity image becomes a PointCloud2 (x y z and the six ``cov_*``
fields, in the disparity's frame and stamp) through the rectified-stereo
model of rosmsg/disparity.py, with the latest CameraInfo (a disparity before
any is counted and skipped), so stereo_image_proc feeds registration_node
with per-point covariances.  Parameters, QoS and diagnostics: docs/node.md.
"""

import sys
from typing import List, Optional

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, PointCloud2
from stereo_msgs.msg import DisparityImage

from lie_registration.clouds.cloud import CloudError
from lie_registration.ros import qos
from lie_registration.registration.config import ConfigError
from lie_registration.ros.parameters import declare, StartupError
from lie_registration.ros.spin import spin_node
from lie_registration.rosmsg import messages
from lie_registration.rosmsg.disparity import (DisparityConfig,
                                               disparity_to_cloud)
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.rosmsg.usage import node_usage, wants_help

NAME = "disparity_node"


class DisparityNode(Node):
    """Turn disparity images into clouds with covariances (module doc)."""

    def __init__(self, **kwargs):
        """Declare the parameters, subscribe and advertise."""
        super().__init__(NAME, **kwargs)
        try:
            self._set_up()
        except StartupError:
            self.destroy_node()         # no half-made node left in the graph
            raise
        self.get_logger().info("ready")

    def _set_up(self) -> None:
        self.config = DisparityConfig()
        for name, value, meta in self.config.parameters():
            try:
                self.config.set(name, declare(self, name, value, meta))
            except ConfigError as err:
                raise StartupError(f"parameter {err}") from None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.info = None
        self.counts = {"disparities": 0, "clouds_published": 0,
                       "points_published": 0, "pixels_dropped": 0,
                       "without_camera_info": 0, "malformed": 0}
        self.last_error = ""
        endpoints = qos.Endpoints(self)
        self.qos_events = endpoints.events
        self.inputs = [endpoints.subscription(
            CameraInfo, "camera_info", self._on_info, qos.input_qos()),
            endpoints.subscription(DisparityImage, "disparity",
                                   self._on_disparity, qos.input_qos())]
        self.pub = endpoints.publisher(PointCloud2, "points", qos.output_qos(
            qos.CLOUD_OUTPUT_DEPTH))
        self.diag = endpoints.publisher(DiagnosticArray, "/diagnostics",
                                        qos.output_qos())
        self._seen = 0                  # disparities at the last status
        self.create_timer(1.0, self._status)

    def _on_set_parameters(self, params):
        staged = self.config.model_copy()
        for p in params:
            if p.name in staged.flat():
                try:
                    staged.set(p.name, p.value)
                except ConfigError as err:
                    return SetParametersResult(successful=False,
                                               reason=str(err))
                self.get_logger().info(f"parameter {p.name}: "
                                       f"{self.config.get(p.name)!r} "
                                       f"-> {p.value!r}")
        self.config = staged
        return SetParametersResult(successful=True)

    def _on_info(self, msg: CameraInfo) -> None:
        self.info = msg

    def _on_disparity(self, msg: DisparityImage) -> None:
        self.counts["disparities"] += 1
        if self.info is None:
            self.counts["without_camera_info"] += 1
            return
        try:
            cloud, dropped = disparity_to_cloud(msg, self.info, self.config)
        except (CloudError, ValueError) as err:
            self.counts["malformed"] += 1
            self.last_error = str(err)
            self.get_logger().error(f"disparity: {err}")
            return
        self.counts["pixels_dropped"] += dropped
        self.counts["points_published"] += len(cloud)
        self.counts["clouds_published"] += 1
        self.pub.publish(to_pointcloud2(cloud, PointCloud2))

    def _status(self) -> None:
        if not rclpy.ok(context=self.context):
            return
        c = self.counts
        level, text = messages.OK, "converting"
        if c["disparities"] == 0:
            text = "waiting for disparity images"
        elif self.info is None:
            level, text = messages.WARN, "no camera_info yet"
        elif self.last_error:
            level, text = messages.WARN, f"last error: {self.last_error}"
        silent = [s.topic_name for s in self.inputs] if \
            c["disparities"] == self._seen else []
        self._seen = c["disparities"]
        problems = self.qos_events.problems(silent)
        self.qos_events.tick()
        if problems:
            level = max(level, messages.WARN)
            text += "; " + "; ".join(problems)
        self.diag.publish(messages.diagnostic_array(
            messages.rclpy_types(), self.get_clock().now().nanoseconds,
            f"{NAME}: status", level, text,
            dict(c, **self.qos_events.values()),
            self.get_fully_qualified_name()))


def main(args: Optional[List[str]] = None) -> int:
    """Entry point of ``ros2 run lie_registration disparity_node``."""
    argv = sys.argv if args is None else args
    if wants_help(argv[1:]):
        print(node_usage(
            NAME, "Turn stereo_msgs/DisparityImage (with the left "
            "CameraInfo) into PointCloud2 with per-point covariances "
            "(cov_xx..cov_zz) of the rectified-stereo model.",
            DisparityConfig(), (),
            "topics (remap with -r NAME:=TOPIC):\n  in  disparity, "
            "camera_info\n  out points, /diagnostics"))
        return 0
    return spin_node(DisparityNode, args, NAME)


if __name__ == "__main__":
    sys.exit(main())
