"""ROS 2 interface: the only subpackage that imports rclpy or message packages."""
