"""
ROS message conventions without rclpy, and the node's behaviour.

Everything here works on rclpy messages *and* rosbags messages (duck-typed
or built from either's classes) and imports no rclpy, so the node (ros/)
and the offline bag tools (apps/) share it:

* pointfields.py, pointcloud2.py (reading), pointcloud2_write.py:
  sensor_msgs/PointCloud2 <-> Cloud.
* msgtypes.py, messages.py: building TransformStamped, PoseWithCovariance,
  diagnostics... for either message family.
* sync.py: message_filters' approximate-time pairing rules.
* bags.py: rosbag2 bags through rosbags (read, choose topics, write).
* session.py: RegistrationSession, what the node does with each message,
  with node_config.py's NodeConfig (the registration's parameters and
  ``node.*``); status.py: its steady 1 Hz status; usage.py: ``--help``.
* disparity.py: DisparityImage + CameraInfo -> Cloud with covariances.
"""

from lie_registration._lazy import exports

_PUBLIC = {
    "from_pointcloud2": __name__ + ".pointcloud2",
    "to_pointcloud2": __name__ + ".pointcloud2_write",
    "CloudFormatError": __name__ + ".pointfields",
    "ApproximateTimePairer": __name__ + ".sync",
    "RegistrationSession": __name__ + ".session",
    "NodeConfig": __name__ + ".node_config",
    "disparity_to_cloud": __name__ + ".disparity",
}

__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = exports(__name__, _PUBLIC, globals())
