"""
Launch registration_node (and RViz) with topics and parameters as arguments.

    ros2 launch lie_registration registration.launch.py \
        source_topic:=/lidar_a/points target_topic:=/lidar_b/points
    ros2 launch lie_registration registration.launch.py mode:=sequential \
        points_topic:=/velodyne_points base_frame:=base_link

Arguments (``ros2 launch ... --show-args``): mode, params_file (default:
the installed config/registration.yaml), source_topic, target_topic,
points_topic, base_frame, publish_aligned, use_sim_time, rviz,
rviz_config (default: the installed config/registration.rviz) and
fixed_frame (RViz's).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

PACKAGE = "lie_registration"
ARGUMENTS = (
    ("mode", "pair", "pair (source_topic to target_topic) or sequential "
     "(points_topic, odometry)"),
    ("params_file", None, "ROS 2 parameter file (every <section>.<field>)"),
    ("source_topic", "/source/points", "pair mode: the clouds to map"),
    ("target_topic", "/target/points", "pair mode: the reference clouds"),
    ("points_topic", "/points", "sequential mode: the cloud stream"),
    ("base_frame", "", "sequential mode: child frame of ~/odom and /tf "
     "(empty: the cloud's frame)"),
    ("publish_aligned", "true", "publish ~/aligned (RViz shows it)"),
    ("use_sim_time", "false", "use /clock (bag replay)"),
    ("rviz", "true", "start RViz with rviz_config"),
    ("rviz_config", None, "RViz configuration"),
    ("fixed_frame", "odom", "RViz's fixed frame (the target cloud's frame "
     "in pair mode)"),
)


def generate_launch_description():
    """Return the launch description (arguments, node, RViz)."""
    share = FindPackageShare(PACKAGE)
    defaults = {
        "params_file": PathJoinSubstitution([share, "config",
                                             "registration.yaml"]),
        "rviz_config": PathJoinSubstitution([share, "config",
                                             "registration.rviz"]),
    }
    args = [DeclareLaunchArgument(name, default_value=defaults.get(
        name, default), description=text) for name, default, text in
        ARGUMENTS]
    arg = LaunchConfiguration
    node = Node(
        package=PACKAGE, executable="registration_node",
        name="registration_node", output="screen",
        parameters=[arg("params_file"), {
            "node.mode": arg("mode"),
            "node.base_frame": arg("base_frame"),
            "node.publish_aligned": ParameterValue(arg("publish_aligned"),
                                                   value_type=bool),
            "use_sim_time": ParameterValue(arg("use_sim_time"),
                                           value_type=bool)}],
        remappings=[("source/points", arg("source_topic")),
                    ("target/points", arg("target_topic")),
                    ("points", arg("points_topic"))])
    rviz = Node(
        package="rviz2", executable="rviz2", name="rviz2",
        arguments=["-d", arg("rviz_config"), "-f", arg("fixed_frame")],
        parameters=[{"use_sim_time": ParameterValue(arg("use_sim_time"),
                                                    value_type=bool)}],
        condition=IfCondition(arg("rviz")))
    return LaunchDescription(args + [node, rviz])
