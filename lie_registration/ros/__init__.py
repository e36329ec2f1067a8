"""
ROS 2 interface: the only subpackage that imports rclpy.

* registration_node.py: the registration node (``registration_node``).
* replay.py: BagReplayer and ``bag_replay``; online.py: the node on a bag,
  in-process (the demo's engine).
"""
