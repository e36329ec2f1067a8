"""
launch/registration.launch.py and config/registration.rviz.

The launch file runs against the recording stand-ins of conftest.py: it
must declare every argument with a description, start the installed
executables with the installed parameter and RViz files, give each launch
argument to its parameter with the type the node declares (rclpy refuses
another type at start), refuse a bad argument in one line and follow the
topics and the namespace in RViz (test_launch_args_processes.py: the bag
player, the DDS profile, the lifecycle node).  What only a real ROS
install exercises (ros2 launch itself, processes starting, RViz drawing)
is said in docs/limits.md and docs/node.md.
"""

import ast
import os
import types

import pytest
import yaml

from lie_registration.rosmsg.node_config import NodeConfig
from lie_registration.ros import launch_args as la
from ros.conftest import DeclareLaunchArgument, REPO

RVIZ = os.path.join(REPO, "config", "registration.rviz")


def _declared(launch):
    actions = launch.generate_launch_description().args[0]
    return {a.args[0]: a.kwargs for a in actions
            if isinstance(a, DeclareLaunchArgument)}, actions


def _run(launch, tmp_path, **given):
    """Perform the launch with these arguments; return its actions."""
    declared, actions = _declared(launch)
    context = types.SimpleNamespace(launch_configurations={})
    for name, kw in declared.items():
        default = kw["default_value"]
        context.launch_configurations[name] = (
            default.perform(context) if hasattr(default, "perform")
            else default)
    assert set(given) <= set(declared), set(given) - set(declared)
    context.launch_configurations.update(given)
    opaque = actions[-1]
    assert type(opaque).__name__ == "OpaqueFunction"
    monkey = pytest.MonkeyPatch()
    real = la.tempfile.mkdtemp
    os.makedirs(tmp_path, exist_ok=True)
    monkey.setattr(la.tempfile, "mkdtemp",
                   lambda prefix: real(prefix=prefix, dir=str(tmp_path)))
    try:
        return opaque.kwargs["function"](context)
    finally:
        monkey.undo()


def _nodes(actions):
    return {a.kwargs["executable"]: a for a in actions
            if type(a).__name__ in ("Node", "LifecycleNode")}


def _entry_points():
    tree = ast.parse(open(os.path.join(REPO, "setup.py")).read())
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) \
                and " = lie_registration." in node.value:
            yield node.value.split(" = ")[0]


def test_launch_declares_every_argument_with_a_description(launch):
    """Frames, tf, model, topics, namespace, params, bag, DDS, lifecycle."""
    declared, _ = _declared(launch)
    assert {"mode", "model", "odom_frame", "base_frame", "sensor_to_base",
            "publish_tf", "publish_odom_tf", "publish_extrinsic_tf",
            "publish_aligned", "source_topic", "target_topic",
            "points_topic", "namespace", "params_file", "bag", "rate",
            "use_sim_time", "large_data", "lifecycle", "autostart", "rviz",
            "rviz_config", "fixed_frame"} <= set(declared)
    assert all(kw["description"] for kw in declared.values())
    assert declared["source_topic"]["default_value"] == "/source/points"
    assert declared["mode"]["default_value"] in \
        NodeConfig.metadata("node.mode")["choices"]
    # The node arguments' texts come from the parameters' metadata.
    assert "sensor_to_base" in declared["sensor_to_base"]["description"]
    assert declared["model"]["choices"] == ["similarity", "rigid",
                                            "rotation", ""]


def test_defaults_start_the_installed_node_with_installed_files(
        launch, tmp_path):
    """registration_node and rviz2, with share/ files that exist."""
    actions = _run(launch, tmp_path)
    nodes = _nodes(actions)
    assert set(nodes) == {"registration_node", "rviz2"}
    reg = nodes["registration_node"]
    assert reg.kwargs["package"] == "lie_registration"
    assert reg.kwargs["executable"] in set(_entry_points())
    params_file, params = reg.kwargs["parameters"]
    assert params_file == os.path.join(REPO, "config", "registration.yaml")
    assert params == {"node.mode": "pair", "node.publish_aligned": True,
                      "use_sim_time": False}
    assert dict(reg.kwargs["remappings"]) == {
        "source/points": "/source/points", "target/points": "/target/points",
        "points": "/points"}
    assert reg.kwargs["namespace"] is None
    assert reg.kwargs["additional_env"] is None
    rviz = nodes["rviz2"]
    flag, path, fixed, frame = rviz.kwargs["arguments"]
    assert (flag, fixed, frame) == ("-d", "-f", "odom_lidar")
    assert os.path.dirname(os.path.dirname(path)) == str(tmp_path)
    assert os.path.basename(os.path.dirname(path)).startswith(
        "lie_registration_rviz_")


@pytest.mark.parametrize("argument,text,value", [
    ("model", "rigid", "rigid"),
    ("odom_frame", "map", "map"),
    ("base_frame", "base_link", "base_link"),
    ("sensor_to_base", "[0.1, 0, 0.3, 0, 0, 0, 1]",
     [0.1, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0]),
    ("publish_odom_tf", "false", False),
    ("publish_tf", "False", False),
    ("publish_extrinsic_tf", "true", True),
    ("mode", "sequential", "sequential")])
def test_each_argument_sets_its_parameter_with_the_declared_type(
        launch, tmp_path, argument, text, value):
    """The value has the type rclpy expects (it refuses others at start)."""
    reg = _nodes(_run(launch, tmp_path, **{argument: text}))[
        "registration_node"]
    params = reg.kwargs["parameters"][1]
    name = la.NODE_ARGUMENTS[argument]
    assert params[name] == value
    default = NodeConfig().flat()[name]
    # An auto parameter (default None) is declared with dynamic typing.
    assert type(params[name]) is type(value if default is None else default)
    if isinstance(params[name], list):
        assert all(type(v) is float for v in params[name])


def test_empty_node_arguments_leave_the_params_file_in_charge(
        launch, tmp_path):
    """Only mode and publish_aligned have launch defaults."""
    reg = _nodes(_run(launch, tmp_path))["registration_node"]
    assert set(reg.kwargs["parameters"][1]) == {
        "node.mode", "node.publish_aligned", "use_sim_time"}


@pytest.mark.parametrize("argument,text,named", [
    ("model", "affine", "estimation.model must be one of"),
    ("sensor_to_base", "[1, 2]", "must have 7 values"),
    ("sensor_to_base", "[1, 2", "launch argument sensor_to_base"),
    ("publish_odom_tf", "maybe", "must be true or false"),
    ("large_data", "yes", "must be true or false")])
def test_a_bad_argument_is_one_line_naming_it(launch, tmp_path, argument,
                                              text, named):
    """ros2 launch prints the exception's message: one line, the name."""
    with pytest.raises(ValueError) as err:
        _run(launch, tmp_path, **{argument: text})
    assert named in str(err.value) and "\n" not in str(err.value)
    assert f"{argument}:=" in str(err.value)


def test_every_default_is_one_of_its_choices(launch):
    """Jazzy's DeclareLaunchArgument raises otherwise (the stand-in too)."""
    declared, _ = _declared(launch)
    for name, kw in declared.items():
        if kw.get("choices") is not None:
            assert kw["default_value"] in kw["choices"], name


def test_rviz_follows_the_topics_mode_namespace_and_frame(launch,
                                                          tmp_path):
    """The RViz file launched shows the topics the arguments give."""
    actions = _run(launch, tmp_path, mode="sequential", namespace="robot1",
                   points_topic="lidar/points", fixed_frame="map",
                   source_topic="/a")
    path = _nodes(actions)["rviz2"].kwargs["arguments"][1]
    doc = yaml.safe_load(open(path))
    shown = {d["Name"]: (d["Topic"]["Value"], d["Enabled"])
             for d in doc["Visualization Manager"]["Displays"]
             if "Topic" in d}
    assert shown["Sequential input"] == ("/robot1/lidar/points", True)
    assert shown["Odometry"] == ("/robot1/registration_node/odom", True)
    assert shown["Pose with covariance"][0] == \
        "/robot1/registration_node/pose"
    assert shown["Source cloud"] == ("/a", False)
    assert shown["Aligned source"] == (
        "/robot1/registration_node/aligned", False)
    assert doc["Visualization Manager"]["Global Options"]["Fixed Frame"] \
        == "map"
    reg = _nodes(actions)["registration_node"]
    assert reg.kwargs["namespace"] == "/robot1"
    assert dict(reg.kwargs["remappings"])["points"] == "lidar/points"


def test_rviz_config_shows_both_clouds_aligned_frames_and_odometry():
    """The RViz file is YAML with the displays the launch file sets."""
    doc = yaml.safe_load(open(RVIZ))
    displays = doc["Visualization Manager"]["Displays"]
    names = {d["Name"] for d in displays if "Topic" in d}
    assert set(la.RVIZ_DISPLAYS) == names
    classes = {d["Class"] for d in displays}
    assert "rviz_default_plugins/TF" in classes
    assert doc["Visualization Manager"]["Global Options"]["Fixed Frame"]
