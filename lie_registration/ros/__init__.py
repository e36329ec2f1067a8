"""
ROS 2 interface: the only subpackage that imports rclpy.

* registration_node.py: the registration node (``registration_node``).
* disparity_node.py: DisparityImage -> PointCloud2 with covariances.
* spin.py: the nodes' main loop (spin until Ctrl-C or shutdown).
* tf.py: /tf and /tf_static through tf2_ros, else tf2_msgs publishers.
* replay.py: BagReplayer and ``bag_replay``; online.py: the node on a bag,
  in-process (the demo's engine).
"""
