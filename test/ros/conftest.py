"""
Shared set-up of the ROS tests: the launch file against launch stand-ins.

No ``launch`` / ``launch_ros`` wheel exists, so the ``launch`` fixture
loads launch/registration.launch.py against recording stand-ins of their
classes, with the names and the checks of Jazzy's launch 3.4 / launch_ros
0.26 that matter here (a DeclareLaunchArgument default outside its
choices is refused; substitutions perform in a context).
"""

import importlib.util
import os
import sys
import types

import pytest

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
LAUNCH = os.path.join(REPO, "launch", "registration.launch.py")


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
