"""
The launch file's other processes: a bag player, the DDS profile, lifecycle.

bag:=PATH plays the bag into the inputs with sim time everywhere,
large_data:=true gives every process the installed Fast DDS profile, and
lifecycle:=true configures, then activates the managed node; setup.py
installs the files and the helpers import with system packages only.
"""

import os
import sys

import pytest

from ros.conftest import REPO
from ros.test_launch_args import _entry_points, _nodes, _run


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
