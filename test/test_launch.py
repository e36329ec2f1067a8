"""
launch/registration.launch.py and config/registration.rviz.

No ``launch`` / ``launch_ros`` wheel exists, so the launch file runs here
against recording stand-ins of their classes: it must load, declare its
arguments with descriptions, start the installed executables with the
installed parameter and RViz files, and remap the node's inputs to the
topic arguments.  What only a real ROS install exercises (ros2 launch
itself, substitutions resolving, RViz drawing) is said in docs/limits.md.
"""

import ast
import importlib.util
import os
import sys
import types

import pytest
import yaml

from lie_registration.registration.config import RegistrationConfig

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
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


def _stub_modules():
    names = {
        "launch": ["LaunchDescription"],
        "launch.actions": ["DeclareLaunchArgument"],
        "launch.conditions": ["IfCondition"],
        "launch.substitutions": ["LaunchConfiguration",
                                 "PathJoinSubstitution"],
        "launch_ros": [],
        "launch_ros.actions": ["Node"],
        "launch_ros.parameter_descriptions": ["ParameterValue"],
        "launch_ros.substitutions": ["FindPackageShare"],
    }
    mods = {}
    for mod, classes in names.items():
        m = types.ModuleType(mod)
        for cls in classes:
            setattr(m, cls, type(cls, (Recorded,), {}))
        mods[mod] = m
    return mods


@pytest.fixture
def description(monkeypatch):
    """Return the LaunchDescription the file builds, with stand-ins."""
    for name, module in _stub_modules().items():
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location("registration_launch",
                                                  LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description()


def _entry_points():
    tree = ast.parse(open(os.path.join(REPO, "setup.py")).read())
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) \
                and " = lie_registration." in node.value:
            yield node.value.split(" = ")[0]


def test_launch_declares_its_arguments(description):
    """Every argument has a description; the topics are arguments."""
    actions = description.args[0]
    declared = {a.args[0]: a.kwargs for a in actions
                if type(a).__name__ == "DeclareLaunchArgument"}
    assert {"mode", "params_file", "source_topic", "target_topic",
            "points_topic", "base_frame", "use_sim_time", "rviz",
            "rviz_config", "fixed_frame"} <= set(declared)
    assert all(kw["description"] for kw in declared.values())
    assert declared["source_topic"]["default_value"] == "/source/points"
    assert declared["mode"]["default_value"] in \
        RegistrationConfig().metadata("node.mode")["choices"]


def test_launch_starts_installed_executables_with_installed_files(
        description):
    """registration_node and rviz2, with share/ files that exist."""
    nodes = [a for a in description.args[0] if type(a).__name__ == "Node"]
    reg, rviz = nodes
    assert reg.kwargs["package"] == "lie_registration"
    assert reg.kwargs["executable"] in set(_entry_points())
    assert rviz.kwargs["package"] == "rviz2"
    assert type(rviz.kwargs["condition"]).__name__ == "IfCondition"
    declared = {a.args[0]: a.kwargs for a in description.args[0]
                if type(a).__name__ == "DeclareLaunchArgument"}
    for name in ("params_file", "rviz_config"):
        path = declared[name]["default_value"]
        share, folder, filename = path.args[0]
        assert share.args == ("lie_registration",)
        assert os.path.isfile(os.path.join(REPO, folder, filename))
    remaps = dict((k, v.args[0]) for k, v in reg.kwargs["remappings"])
    assert remaps == {"source/points": "source_topic",
                      "target/points": "target_topic",
                      "points": "points_topic"}
    params = reg.kwargs["parameters"][1]
    for name in params:
        if name != "use_sim_time":
            RegistrationConfig().metadata(name)        # a real parameter


def test_rviz_config_shows_both_clouds_aligned_frames_and_odometry():
    """The RViz file is YAML with the displays a user needs."""
    doc = yaml.safe_load(open(RVIZ))
    displays = doc["Visualization Manager"]["Displays"]
    topics = {d["Topic"]["Value"] for d in displays if "Topic" in d}
    assert {"/source/points", "/target/points", "/registration_node/aligned",
            "/registration_node/odom", "/registration_node/pose"} <= topics
    classes = {d["Class"] for d in displays}
    assert "rviz_default_plugins/TF" in classes
    assert doc["Visualization Manager"]["Global Options"]["Fixed Frame"]


def test_setup_installs_launch_and_rviz_files():
    """setup.py's data_files carry launch/ and the .rviz file."""
    text = open(os.path.join(REPO, "setup.py")).read()
    assert '"/launch", glob("launch/*.launch.py")' in text
    assert 'glob("config/*.rviz")' in text
