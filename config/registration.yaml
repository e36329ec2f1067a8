# lie_registration parameters: the node's ROS parameters
#   ros2 run lie_registration registration_node --ros-args --params-file <this file>
# and lie-registration --params-file (align reads the registration's sections).
# Names are <section>.<field>; auto: derived from the data. test/rosmsg/test_node_config.py
# keeps this file equal to the models (lie_registration/registration/config.py,
# lie_registration/rosmsg/node_config.py); regenerate with
#   python -c "from lie_registration.rosmsg.node_config import NodeConfig as C; print(C().to_yaml(), end='')"
/**:
  ros__parameters:
    preprocess:
      # edge of the voxels both clouds are downsampled to for the ML stage; also the unit of the pair model's spread and of the pair distances; auto: derived from the target cloud (its extent / 300, at least twice its point spacing) [m]
      voxel_size: auto
      # points closer to the sensor origin are dropped [m]
      min_range: 0.0
      # points farther from the sensor origin are dropped (not with index correspondences; map or geodetic coordinates: up to 1e8) [m]
      max_range: 100.0
    covariance:
      # covariance model for clouds without covariance fields (stereo clouds get theirs from disparity_node)
      model: range_bearing
      # whether cloud covariances are absolute (m^2) or normalized (known up to scale)
      kind: absolute
      # the sensor's noise: range_bearing model: standard deviation along the ray; isotropic model: in every direction [m]
      sigma: 0.02
      # range_bearing model: bearing standard deviation [rad]
      sigma_angle: 0.002
      # range_bearing model: sensor origin in the cloud frame [m]
      origin: [0.0, 0.0, 0.0]
    correspondence:
      # kiss-icp (find pairs) or index (clouds of equal size, pair i with i)
      method: kiss-icp
    estimation:
      # similarity (R, t, s), rigid (s = 1) or rotation (t = 0, s = 1)
      model: similarity
      # index correspondences: outliers among the given pairs (robust_similarity: consistency pruning, GNC, ML on the inliers)
      robust: false
    outer:
      # start: identity, centroid (centroids and spreads, for two scans of one whole object) or global (FPFH feature matches and a robust estimate with scale, no guess needed)
      initial: identity
      # global: when the verdict is failed (or no estimate could be made), register again from a global start and report that one; none: report the failure (the node's default: a stream does not wait for a global start unless asked)
      fallback: none
      # worker threads for KISS-ICP and KD-tree queries (auto: all cores)
      threads: auto
    odometry:
      # what each frame estimates: rigid (LiDAR) or similarity (visual and monocular clouds whose scale drifts; the accumulated scale goes on ~/scale)
      model: rigid
    node:
      # pair: register source/points to target/points; sequential: each points cloud to the previous one
      mode: pair
      # approximate-time queue length per topic
      queue_size: 10
      # largest stamp difference of a pair [s]
      slop: 0.05
      # pair mode: broadcast target <- source on /tf (tf2_ros, or the tf2_msgs make venv builds)
      publish_tf: true
      # publish the source cloud mapped into the target frame on ~/aligned
      publish_aligned: false
      # sequential mode: parent frame of the odometry (the base frame's pose at the first cloud); not odom, which wheel odometry or an EKF publishes
      odom_frame: odom_lidar
      # pairs waiting for the registration worker; newest win, older ones are dropped and counted
      worker_queue: 2
      # largest total size of the clouds waiting to be paired; beyond it the oldest are dropped and counted [MB]
      queue_megabytes: 256.0
      # period of the steady /diagnostics status with the counters (each pair also gets its own) [s]
      diagnostics_period: 1.0
      # sequential mode: the frame whose motion every output gives, child of odom_frame (empty: the cloud's frame); its mount comes from tf (tf2_ros) or else from sensor_to_base
      base_frame: ''
      # sequential mode: pose of the sensor in base_frame, x y z qx qy qz qw (m, unit quaternion); auto: looked up on tf (needs tf2_ros)
      sensor_to_base: auto
      # sequential mode: broadcast odom_frame -> base_frame on /tf
      publish_odom_tf: true
      # sequential mode: broadcast base_frame -> odom_frame instead (for a base that already has a parent, e.g. from an EKF)
      invert_odom_tf: false
      # sequential mode: a frame whose tf to base_frame (e.g. an EKF's odom) gives the motion prior between clouds (needs tf2_ros); empty: constant velocity
      prior_frame: ''
      # sequential mode: broadcast sensor_to_base on /tf_static (base_frame -> cloud frame), for set-ups without robot_state_publisher
      publish_extrinsic_tf: false
      # sequential mode: loop closures on the odometry; the correction map -> odom_frame on /tf, the optimized path on ~/path
      mapping: false
      # sequential mode: localize in this map (a directory written by lie-registration map): map -> odom_frame on /tf, the pose in the map with its covariance on ~/map_pose; empty: no map
      map_file: ''
