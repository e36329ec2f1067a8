"""
Launch registration_node (and RViz, and a bag) with its settings as arguments.

    ros2 launch lie_registration registration.launch.py \
        source_topic:=/lidar_a/points target_topic:=/lidar_b/points
    ros2 launch lie_registration registration.launch.py mode:=sequential \
        points_topic:=/velodyne_points base_frame:=base_link model:=rigid
    ros2 launch lie_registration registration.launch.py mode:=sequential \
        points_topic:=/ouster/points bag:=my_bag        # use_sim_time on

Arguments (``ros2 launch ... --show-args``): the node's frames, tf options,
model and mode (lie_registration/ros/launch_args.py NODE_ARGUMENTS; empty:
the value of ``params_file``), its input topics, ``namespace``,
``params_file`` (default: the installed config/registration.yaml),
``bag`` (played by bag_replay with /clock) and ``rate``, ``use_sim_time``
(empty: on exactly when ``bag`` is given), ``large_data`` (the Fast DDS
profile config/fastdds_large_data.xml for every process started here),
``lifecycle`` (the managed node, configured and activated here when
``autostart``), ``rviz``, ``rviz_config`` and ``fixed_frame``.  RViz shows
the topics these arguments give.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = "lie_registration"
BOOL = ["true", "false"]
# (argument, default, description, choices) of the launch's own arguments.
ARGUMENTS = (
    ("namespace", "", "ROS namespace of the node (its relative input topics "
     "and its outputs move into it)", None),
    ("params_file", None, "ROS 2 parameter file (every <section>.<field>)",
     None),
    ("bag", "", "a rosbag2 bag to play into the node's inputs (bag_replay "
     "with /clock); empty: none", None),
    ("rate", "1.0", "playback rate of bag", None),
    ("use_sim_time", "", "use /clock; empty: true when bag is given",
     [""] + BOOL),
    ("large_data", "false", "Fast DDS profile for large clouds "
     "(config/fastdds_large_data.xml: 16 MB shared memory, UDP on every "
     "interface) for every process started here", BOOL),
    ("lifecycle", "false", "start registration_lifecycle_node (managed) "
     "instead of registration_node", BOOL),
    ("autostart", "true", "lifecycle: configure and activate it at launch",
     BOOL),
    ("rviz", "true", "start RViz with rviz_config", BOOL),
    ("rviz_config", None, "RViz configuration (its topics are set from "
     "these arguments)", None),
    ("fixed_frame", "odom_lidar", "RViz's fixed frame (the target cloud's frame "
     "in pair mode)", None),
)


def _values(context):
    from lie_registration.ros import launch_args as la
    names = ([a[0] for a in ARGUMENTS] + list(la.NODE_ARGUMENTS)
             + [a for a, _, _, _ in la.TOPIC_ARGUMENTS])
    return {n: LaunchConfiguration(n).perform(context) for n in names}


def launch_setup(context):
    """Return the node, bag player and RViz for the arguments given."""
    from lie_registration.ros import launch_args as la
    values = _values(context)
    sim_time = la.use_sim_time(values)
    parameters = [p for p in (values["params_file"],) if p] + [dict(
        la.node_parameters(values), use_sim_time=sim_time)]
    env = None
    if la.truth(values, "large_data"):
        env = {"FASTRTPS_DEFAULT_PROFILES_FILE": PathJoinSubstitution(
            [FindPackageShare(PACKAGE), "config", "fastdds_large_data.xml"]
        ).perform(context)}
    namespace = la.namespace_prefix(values["namespace"]) or None
    common = dict(parameters=parameters, remappings=la.remappings(values),
                  namespace=namespace, output="screen", additional_env=env)
    actions = []
    if la.truth(values, "lifecycle"):
        actions += _lifecycle(common, la.truth(values, "autostart"))
    else:
        actions.append(Node(package=PACKAGE, executable="registration_node",
                            name=la.NODE_NAME, **common))
    if values["bag"]:
        actions.append(Node(package=PACKAGE, executable="bag_replay",
                            name="bag_replay", namespace=namespace,
                            arguments=la.bag_arguments(values),
                            output="screen", additional_env=env))
    if la.truth(values, "rviz"):
        actions.append(Node(
            package="rviz2", executable="rviz2", name="rviz2",
            arguments=["-d", la.rviz_config(values["rviz_config"], values),
                       "-f", values["fixed_frame"]],
            parameters=[{"use_sim_time": sim_time}], additional_env=env))
    return actions


def _lifecycle(common, autostart):
    """The managed node and, with autostart, its configure and activate."""
    from launch.actions import EmitEvent, RegisterEventHandler
    from launch.events import matches_action
    from launch_ros.actions import LifecycleNode
    from launch_ros.event_handlers import OnStateTransition
    from launch_ros.events.lifecycle import ChangeState
    from lifecycle_msgs.msg import Transition

    from lie_registration.ros import launch_args as la
    node = LifecycleNode(package=PACKAGE,
                         executable="registration_lifecycle_node",
                         name=la.NODE_NAME, **common)
    if not autostart:
        return [node]

    def change(transition):
        return EmitEvent(event=ChangeState(
            lifecycle_node_matcher=matches_action(node),
            transition_id=transition))
    activate = RegisterEventHandler(OnStateTransition(
        target_lifecycle_node=node, goal_state="inactive",
        entities=[change(Transition.TRANSITION_ACTIVATE)]))
    return [activate, node, change(Transition.TRANSITION_CONFIGURE)]


def generate_launch_description():
    """Return the launch description (arguments, then the set-up)."""
    from lie_registration.ros import launch_args as la
    share = FindPackageShare(PACKAGE)
    defaults = {
        "params_file": PathJoinSubstitution([share, "config",
                                             "registration.yaml"]),
        "rviz_config": PathJoinSubstitution([share, "config",
                                             "registration.rviz"]),
    }
    args = [DeclareLaunchArgument(name, default_value=defaults.get(
        name, default), description=text, choices=choices)
        for name, default, text, choices in ARGUMENTS]
    args += [DeclareLaunchArgument(
        name, default_value=la.LAUNCH_DEFAULTS.get(name, ""),
        description=la.describe(name), choices=la.choices(name))
        for name in la.NODE_ARGUMENTS]
    args += [DeclareLaunchArgument(name, default_value=default,
                                   description=text)
             for name, _, default, text in la.TOPIC_ARGUMENTS]
    return LaunchDescription(args + [OpaqueFunction(function=launch_setup)])
