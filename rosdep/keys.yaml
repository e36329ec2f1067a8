# Every rosdep key in package.xml: where it is defined, what it installs on
# Ubuntu 24.04 (noble) and, for Python packages, the distribution setup.py
# requires (test/project/test_package_xml.py checks package.xml, setup.py,
# rosdep/lie_registration.yaml and docs/node.md against this table).
#
# Checked by hand against ros/rosdistro at the commit below: ROS packages in
# jazzy/distribution.yaml (release repository named), system and pip keys in
# rosdep/base.yaml or rosdep/python.yaml; the keys rosdistro lacks are
# defined in this repository's rosdep/lie_registration.yaml.
rosdistro:
  commit: 8468e88ccd523427f9131e39d2af0938f1c298b2
  date: 2026-08-22
keys:
  rclpy: {defined_in: jazzy/distribution.yaml, repository: rclpy}
  builtin_interfaces: {defined_in: jazzy/distribution.yaml, repository: rcl_interfaces}
  rcl_interfaces: {defined_in: jazzy/distribution.yaml, repository: rcl_interfaces}
  rosgraph_msgs: {defined_in: jazzy/distribution.yaml, repository: rcl_interfaces}
  lifecycle_msgs: {defined_in: jazzy/distribution.yaml, repository: rcl_interfaces}
  std_msgs: {defined_in: jazzy/distribution.yaml, repository: common_interfaces}
  sensor_msgs: {defined_in: jazzy/distribution.yaml, repository: common_interfaces}
  geometry_msgs: {defined_in: jazzy/distribution.yaml, repository: common_interfaces}
  diagnostic_msgs: {defined_in: jazzy/distribution.yaml, repository: common_interfaces}
  nav_msgs: {defined_in: jazzy/distribution.yaml, repository: common_interfaces}
  stereo_msgs: {defined_in: jazzy/distribution.yaml, repository: common_interfaces}
  tf2_msgs: {defined_in: jazzy/distribution.yaml, repository: geometry2}
  tf2_ros_py: {defined_in: jazzy/distribution.yaml, repository: geometry2}
  launch: {defined_in: jazzy/distribution.yaml, repository: launch}
  launch_ros: {defined_in: jazzy/distribution.yaml, repository: launch_ros}
  ros2launch: {defined_in: jazzy/distribution.yaml, repository: launch_ros}
  rviz2: {defined_in: jazzy/distribution.yaml, repository: rviz}
  ament_flake8: {defined_in: jazzy/distribution.yaml, repository: ament_lint}
  ament_pep257: {defined_in: jazzy/distribution.yaml, repository: ament_lint}
  python3-numpy: {defined_in: rosdep/python.yaml, apt: python3-numpy, pypi: numpy}
  python3-scipy: {defined_in: rosdep/python.yaml, apt: python3-scipy, pypi: scipy}
  python3-yaml: {defined_in: rosdep/python.yaml, apt: python3-yaml, pypi: pyyaml}
  python3-opencv: {defined_in: rosdep/python.yaml, apt: python3-opencv, pypi: opencv-python-headless}
  python3-numba: {defined_in: rosdep/python.yaml, apt: python3-numba, pypi: numba}
  python3-tqdm: {defined_in: rosdep/python.yaml, apt: python3-tqdm, pypi: tqdm}
  python3-pytest: {defined_in: rosdep/python.yaml, apt: python3-pytest, pypi: pytest}
  python3-hypothesis: {defined_in: rosdep/python.yaml, apt: python3-hypothesis, pypi: hypothesis}
  python3-open3d-pip: {defined_in: rosdep/python.yaml, pip: open3d, pypi: open3d}
  python3-rosbags-pip: {defined_in: rosdep/python.yaml, pip: rosbags, pypi: rosbags}
  python3-threadpoolctl: {defined_in: rosdep/lie_registration.yaml, apt: python3-threadpoolctl, pypi: threadpoolctl}
  python3-kiss-icp-pip: {defined_in: rosdep/lie_registration.yaml, pip: kiss-icp, pypi: kiss-icp}
  python3-small-gicp-pip: {defined_in: rosdep/lie_registration.yaml, pip: small_gicp, pypi: small_gicp}
  python3-plyfile-pip: {defined_in: rosdep/lie_registration.yaml, pip: plyfile, pypi: plyfile}
  python3-pydantic-pip: {defined_in: rosdep/lie_registration.yaml, pip: pydantic, pypi: pydantic}
  python3-gtsam-pip: {defined_in: rosdep/lie_registration.yaml, pip: gtsam, pypi: gtsam}
