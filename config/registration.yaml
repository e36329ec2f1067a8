# lie_registration parameters: the node's ROS parameters
#   ros2 run lie_registration registration_node --ros-args --params-file <this file>
# and RegistrationConfig.from_yaml() / lie-registration --params-file.
# Names are <section>.<field>. test/test_config.py keeps this file equal to the
# defaults in lie_registration/registration/config.py (regenerate with
#   python -c "from lie_registration import RegistrationConfig as C; print(C().to_yaml())").
/**:
  ros__parameters:
    preprocess:
      # edge of the voxels both clouds are downsampled to for the ML stage; also the unit of the pair model's spread and of the pair distances; 0: derived from the target cloud (its extent / 300, at least twice its point spacing) [m]
      voxel_size: 0.0
      # points closer to the sensor origin are dropped [m]
      min_range: 0.0
      # points farther from the sensor origin are dropped (not with index correspondences; map or geodetic coordinates: up to 1e8) [m]
      max_range: 100.0
      # what a voxel keeps: mean (centroid, covariance sum V / n^2), first (the first point, KISS-ICP's rule) or nearest (the point nearest the centroid), the last two with their own covariance
      downsample: mean
    covariance:
      # covariance model for clouds without covariance fields
      model: range_bearing
      # whether cloud covariances are absolute (m^2) or normalized (known up to scale)
      kind: absolute
      # isotropic model: standard deviation [m]
      sigma: 0.02
      # range_bearing model: range standard deviation [m]
      sigma_range: 0.02
      # range_bearing model: bearing standard deviation [rad]
      sigma_angle: 0.002
      # range_bearing model: sensor origin in the cloud frame [m]
      origin: [0.0, 0.0, 0.0]
      # rectified_stereo model: baseline [m]
      baseline: 0.12
      # rectified_stereo model: focal length [px]
      focal_px: 600.0
      # rectified_stereo model: disparity standard deviation [px]
      sigma_disparity: 0.5
      # rectified_stereo model: image coordinate standard deviation [px]
      sigma_px: 0.5
      # surface model: neighbours per point
      surface_k: 20
    correspondence:
      # kiss-icp (find pairs) or index (clouds of equal size, pair i with i)
      method: kiss-icp
      # voxel of the KISS-ICP map and of its source downsampling; 0: the larger of twice preprocess.voxel_size and a 40th of the target's extent [m]
      kiss_voxel_size: 0.0
      # KISS-ICP adaptive threshold before any motion is seen; pairs farther than 3x the threshold are not formed; 0: the larger of 4 voxels and a 20th of the target's extent [m]
      initial_threshold: 0.0
      # KISS-ICP: motions smaller than this do not update the threshold; 0: 0.2 voxels [m]
      min_motion_threshold: 0.0
      # KISS-ICP voxel map capacity
      max_points_per_voxel: 20
      # KISS-ICP ICP iteration limit (a start that has not converged in 50 gains nothing from 450 more)
      kiss_max_iterations: 50
      # KISS-ICP ICP convergence criterion
      kiss_convergence: 0.0001
      # pairs whose Mahalanobis distance exceeds this chi-square (3 d.o.f.) quantile are rejected
      gating_probability: 0.99
      # error of a nearest-neighbour pair: surface (an offset along the local surface added to every point's covariance) or none (measurement covariances alone)
      pair_model: surface
      # neighbours that define a point's local surface
      pair_k: 10
      # standard deviation of the along-surface offset of a pair, per cloud, in voxels [voxels]
      surface_spread: 2.0
      # the pair distance shrinks with the residuals (3 RMS) but not below this many voxels [voxels]
      distance_floor: 2.0
    estimation:
      # similarity (R, t, s), rigid (s = 1) or rotation (t = 0, s = 1)
      model: similarity
      # Levenberg-Marquardt iteration limit per estimate
      max_iterations: 100
      # relative change of J that ends the iterations
      ftol: 1.0e-10
      # index correspondences: outliers among the given pairs (robust_similarity: consistency pruning, GNC, ML on the inliers)
      robust: false
      # robust estimates: largest Mahalanobis distance of an inlier pair (0: 4.03, chi-square 99.9 % for absolute covariances)
      noise_bound: 0.0
    outer:
      # start: identity, centroid (centroids and spreads, for two scans of one whole object) or global (FPFH feature matches and a robust estimate with scale, no guess needed; see features.*)
      initial: identity
      # global: when the verdict is failed (or no estimate could be made), register again from a global start and report that one
      fallback: none
      # outer (associate + estimate) iteration limit
      max_iterations: 50
      # stop when the rotation changes less [rad]
      rotation_tolerance: 0.0001
      # stop when the translation changes less; 0: a hundredth of a voxel [m]
      translation_tolerance: 0.0
      # stop when the scale changes less
      scale_tolerance: 1.0e-05
      # also stop when the estimate changes by less than this many of its standard deviations (given its pairs, a lower bound of the real ones): iterating further moves it less than its error [sd]
      precision_tolerance: 1.0
      # similarity model: KISS-ICP runs again on the rescaled source while the ML stage still changes the scale, at most this many times in all
      kiss_rounds: 4
      # outer iterations between KISS-ICP runs
      round_iterations: 5
      # relative scale change that sends the estimate back to KISS-ICP
      rescale_threshold: 0.005
      # worker threads for KISS-ICP and KD-tree queries (0: all cores)
      threads: 0
    features:
      # voxel of the feature clouds, in target units (0: preprocess.voxel_size); the source's is divided by each scale hypothesis [m]
      voxel_size: 0.0
      # normals from neighbours within this many voxels [voxels]
      normal_radius: 2.0
      # FPFH histograms over neighbours within this many voxels [voxels]
      feature_radius: 5.0
      # FPFH: at most this many neighbours
      max_neighbours: 100
      # keep a feature match only when it is the nearest both ways
      mutual: true
      # keep a match when its nearest descriptor is nearer than this times the second (Lowe; 1: off)
      ratio: 1.0
      # at most this many matches (best ratio first) enter the robust estimate
      max_matches: 3000
      # standard deviation of a match's position (two independent samplings of one surface), added to both clouds' covariances [voxels]
      match_sigma: 0.5
      # similarity: source features at scale prior * factor^k, k up to this many steps each way (prior: ratio of the clouds' spreads)
      scale_hypotheses: 2
      # ratio between scale hypotheses
      scale_factor: 1.25
    odometry:
      # what each frame estimates: rigid (LiDAR) or similarity (visual and monocular clouds whose scale drifts; the accumulated scale goes on ~/scale)
      model: rigid
      # correct the motion during a sweep from per-point times (field t, time, timestamp or offset_time) with the constant-velocity motion; clouds without times are registered as they are
      deskew: true
    node:
      # pair: register source/points to target/points; sequential: each points cloud to the previous one
      mode: pair
      # approximate-time queue length per topic
      queue_size: 10
      # largest stamp difference of a pair [s]
      slop: 0.05
      # subscribe with reliable QoS instead of sensor-data (best effort)
      reliable: false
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
      # sequential mode: pose of the sensor in base_frame, x y z qx qy qz qw (m, unit quaternion), where tf2_ros is not importable; empty: not given
      sensor_to_base: []
      # sequential mode: broadcast odom_frame -> base_frame on /tf
      publish_odom_tf: true
      # sequential mode: broadcast base_frame -> odom_frame instead (for a base that already has a parent, e.g. from an EKF)
      invert_odom_tf: false
      # sequential mode: a frame whose tf to base_frame (e.g. an EKF's odom) gives the motion prior between clouds (needs tf2_ros); empty: constant velocity
      prior_frame: ''
      # sequential mode: broadcast sensor_to_base on /tf_static (base_frame -> cloud frame), for set-ups without robot_state_publisher
      publish_extrinsic_tf: false
