"""
launch/registration.launch.py and config/registration.rviz.

No ``launch`` / ``launch_ros`` wheel exists, so the launch file runs here
against recording stand-ins of their classes, with the names and the
checks of Jazzy's launch 3.4 / launch_ros 0.26 that matter here (a
DeclareLaunchArgument default outside its choices is refused; substitutions
perform in a context): it must declare every argument with a description,
start the installed executables with the installed parameter and RViz
files, give each launch argument to its parameter with the type the node
declares (rclpy refuses another type at start), follow the topics and the
namespace in RViz, play a bag with sim time, set the DDS profile, and
bring the lifecycle node up.  What only a real ROS install exercises
(ros2 launch itself, processes starting, RViz drawing) is said in
docs/limits.md and docs/node.md.
"""

import ast
import importlib.util
import os
import sys
import types

import pytest
import yaml

from lie_registration.rosmsg.node_config import NodeConfig
from lie_registration.ros import launch_args as la

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
LAUNCH = os.path.join(REPO, "launch", "registration.launch.py")
RVIZ = os.path.join(REPO, "config", "registration.rviz")


class Recorded:
    """Any launch class: remembers how it was built."""

    def __init__(self, *args, **kwargs):
        """Record the arguments."""
        self.args, self.kwargs = args, kwargs

    def __repr__(self):
        """Show the class and arguments."""
        return f"{type(self).__name__}{self.args}{self.kwargs}"


class DeclareLaunchArgument(Recorded):
    """launch's check: a plain default must be one of the choices."""

    def __init__(self, name, **kwargs):
        """Refuse what Jazzy's DeclareLaunchArgument refuses."""
        super().__init__(name, **kwargs)
        choices, default = kwargs.get("choices"), kwargs.get("default_value")
        if choices is not None:
            if not choices:
                raise RuntimeError("Provided choices arg is empty")
            if isinstance(default, str) and default not in choices:
                raise RuntimeError(f"default {default!r} not in {choices}")


class LaunchConfiguration(Recorded):
    """Performs to the context's value of the argument."""

    def perform(self, context):
        """Return the value the launch was given (or its default)."""
        return context.launch_configurations[self.args[0]]


class PathJoinSubstitution(Recorded):
    """Joins performed parts."""

    def perform(self, context):
        """Return the joined path."""
        return os.path.join(*[p.perform(context) if hasattr(p, "perform")
                              else p for p in self.args[0]])


class FindPackageShare(Recorded):
    """The package's share directory: the repository here."""

    def perform(self, context):
        """Return the share directory (files laid out as in the repo)."""
        return REPO


def _stub_modules():
    names = {
        "launch": ["LaunchDescription"],
        "launch.actions": ["OpaqueFunction", "EmitEvent",
                           "RegisterEventHandler"],
        "launch.events": [],
        "launch.substitutions": [],
        "launch_ros": [],
        "launch_ros.actions": ["Node", "LifecycleNode"],
        "launch_ros.event_handlers": ["OnStateTransition"],
        "launch_ros.events": [],
        "launch_ros.events.lifecycle": ["ChangeState"],
        "launch_ros.substitutions": [],
    }
    mods = {}
    for mod, classes in names.items():
        m = types.ModuleType(mod)
        for cls in classes:
            setattr(m, cls, type(cls, (Recorded,), {}))
        mods[mod] = m
    mods["launch.actions"].DeclareLaunchArgument = DeclareLaunchArgument
    mods["launch.substitutions"].LaunchConfiguration = LaunchConfiguration
    mods["launch.substitutions"].PathJoinSubstitution = PathJoinSubstitution
    mods["launch_ros.substitutions"].FindPackageShare = FindPackageShare
    mods["launch.events"].matches_action = lambda action: ("matches", action)
    return mods


@pytest.fixture
def launch(monkeypatch):
    """Return the launch module, loaded against the stand-ins."""
    for name, module in _stub_modules().items():
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location("registration_launch",
                                                  LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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


def test_a_bag_is_played_into_the_inputs_with_sim_time(launch, tmp_path):
    """bag:=PATH starts bag_replay with /clock; sim time is on everywhere."""
    nodes = _nodes(_run(launch, tmp_path, mode="sequential",
                        points_topic="/ouster/points", bag="/data/run1",
                        rate="2.0"))
    bag = nodes["bag_replay"]
    assert bag.kwargs["executable"] in set(_entry_points())
    args = bag.kwargs["arguments"]
    assert args[0] == "/data/run1" and "--clock" in args
    assert args[args.index("--rate") + 1] == "2.0"
    assert args[args.index("--topics") + 1:] == ["/ouster/points"]
    # bag_replay's own parser accepts the command line.
    from lie_registration.ros.replay import build_parser
    opts = build_parser().parse_args(args)
    assert opts.clock and opts.topics == ["/ouster/points"]
    assert nodes["registration_node"].kwargs["parameters"][1][
        "use_sim_time"] is True
    assert nodes["rviz2"].kwargs["parameters"] == [{"use_sim_time": True}]
    nodes = _nodes(_run(launch, tmp_path / "b", bag="/data/run1",
                        use_sim_time="false"))
    assert nodes["registration_node"].kwargs["parameters"][1][
        "use_sim_time"] is False


def test_large_data_profile_for_every_process_and_not_loopback(launch,
                                                               tmp_path):
    """large_data:=true: the installed profile, which is not confined."""
    nodes = _nodes(_run(launch, tmp_path, large_data="true", bag="/b"))
    profile = os.path.join(REPO, "config", "fastdds_large_data.xml")
    for node in nodes.values():
        assert node.kwargs["additional_env"] == {
            "FASTRTPS_DEFAULT_PROFILES_FILE": profile}
    text = open(profile).read()
    body = text[text.index("<profiles"):]
    assert "<segment_size>16777216</segment_size>" in body
    assert "interfaceWhiteList" not in body and "127.0.0.1" not in body
    loopback = open(os.path.join(REPO, "tools", "fastdds_loopback.xml")).read()
    assert "<address>127.0.0.1</address>" in loopback
    # The installed profile is the loopback one (which every test here runs
    # Fast DDS with) less its interface list: the same elements otherwise.
    import xml.etree.ElementTree as ET

    def shape(path, drop=()):
        root = ET.parse(path).getroot()
        return sorted(e.tag.split("}")[-1] + "=" + (e.text or "").strip()
                      for e in root.iter() if e.tag.split("}")[-1]
                      not in drop and "transport_id" not in e.tag
                      and "profile" not in e.tag)
    strip = ("interfaceWhiteList", "address")
    assert shape(profile) == shape(os.path.join(
        REPO, "tools", "fastdds_loopback.xml"), strip)
    assert "fastdds_loopback.xml" in open(
        os.path.join(REPO, "tools", "ros_env.sh")).read()


def test_lifecycle_node_is_configured_then_activated(launch, tmp_path):
    """lifecycle:=true: the managed node, configure, then on inactive activate."""
    lifecycle_msgs = pytest.importorskip("lifecycle_msgs.msg")
    Transition = lifecycle_msgs.Transition
    actions = _run(launch, tmp_path, lifecycle="true", rviz="false")
    kinds = [type(a).__name__ for a in actions]
    assert kinds == ["RegisterEventHandler", "LifecycleNode", "EmitEvent"]
    handler, node, configure = actions
    assert node.kwargs["executable"] == "registration_lifecycle_node"
    assert node.kwargs["executable"] in set(_entry_points())
    assert node.kwargs["name"] == "registration_node"
    assert "namespace" in node.kwargs      # required by LifecycleNode
    event = configure.kwargs["event"]
    assert event.kwargs["transition_id"] == Transition.TRANSITION_CONFIGURE
    assert event.kwargs["lifecycle_node_matcher"] == ("matches", node)
    on_inactive = handler.args[0]
    assert on_inactive.kwargs["goal_state"] == "inactive"
    assert on_inactive.kwargs["target_lifecycle_node"] is node
    (activate,) = on_inactive.kwargs["entities"]
    assert activate.kwargs["event"].kwargs["transition_id"] == \
        Transition.TRANSITION_ACTIVATE
    actions = _run(launch, tmp_path / "b", lifecycle="true", rviz="false",
                   autostart="false")
    assert [type(a).__name__ for a in actions] == ["LifecycleNode"]


def test_rviz_config_shows_both_clouds_aligned_frames_and_odometry():
    """The RViz file is YAML with the displays the launch file sets."""
    doc = yaml.safe_load(open(RVIZ))
    displays = doc["Visualization Manager"]["Displays"]
    names = {d["Name"] for d in displays if "Topic" in d}
    assert set(la.RVIZ_DISPLAYS) == names
    classes = {d["Class"] for d in displays}
    assert "rviz_default_plugins/TF" in classes
    assert doc["Visualization Manager"]["Global Options"]["Fixed Frame"]


def test_setup_installs_launch_and_rviz_files():
    """setup.py's data_files carry launch/ and the .rviz file."""
    text = open(os.path.join(REPO, "setup.py")).read()
    assert '"/launch", glob("launch/*.launch.py")' in text
    assert 'glob("config/*.rviz")' in text


def test_launch_helpers_import_with_system_packages_only():
    """ros2 launch runs the system Python: no pip key may be needed there."""
    import subprocess
    import textwrap
    code = textwrap.dedent("""
        import sys
        BLOCKED = ("open3d", "kiss_icp", "rosbags", "small_gicp", "numba",
                   "scipy", "cv2")

        class Refuse:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(name + " is blocked for this test")

        sys.meta_path.insert(0, Refuse())
        from lie_registration.ros import launch_args as la
        print(la.node_parameters({"model": "rigid", "mode": "pair"}))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "'estimation.model': 'rigid'" in out.stdout
