"""
ROS 2 interface: the only subpackage that imports rclpy.

* registration_node.py: the registration node (``registration_node``);
  lifecycle_node.py: the same as a managed node
  (``registration_lifecycle_node``); registration_core.py: what both run.
* disparity_node.py: DisparityImage -> PointCloud2 with covariances.
* qos.py: the nodes' QoS defaults, overrides and incompatible-QoS events;
  parameters.py: parameters declared from config metadata, StartupError.
* spin.py: the nodes' main loop (spin until Ctrl-C or shutdown).
* tf.py: /tf and /tf_static through tf2_ros, else tf2_msgs publishers.
* launch_args.py: what launch/registration.launch.py makes of its
  arguments (no rclpy, no launch).
* replay.py: BagReplayer and ``bag_replay``; online.py: the node on a bag,
  in-process (the demo's engine).
"""
