"""
The nodes' QoS: defaults that connect, overrides by parameter, events named.

Through real DDS in an own context (test_node.Harness).  Each common
driver is stood in for by a publisher with the QoS its source code uses
(velodyne_pointcloud's transform node: depth 10, reliable by default;
ouster-ros: sensor data, reliable with use_system_default_qos;
stereo_image_proc's point_cloud / disparity nodes: depth 1, reliable,
best effort by qos_overrides; camera drivers' camera_info), in both
reliability settings: the node must receive its clouds from every one.
Its outputs must reach reliable and best-effort subscribers (RViz offers
both).  An incompatible endpoint must be counted and named, with the
parameter that fixes it, on /diagnostics.
"""

import time

import numpy as np
import pytest
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile,
                       ReliabilityPolicy)
from sensor_msgs.msg import PointCloud2

from lie_registration.clouds.cloud import Cloud
from lie_registration.rosmsg import messages
from lie_registration.rosmsg.qos_events import QosEvents
from lie_registration.rosmsg.status import STATUS_NAME
from ros.test_registration_node import _msg, Harness

pytestmark = pytest.mark.ros
BEST, RELIABLE = ReliabilityPolicy.BEST_EFFORT, ReliabilityPolicy.RELIABLE
# (driver, depth, durability) as the drivers' sources set them.
DRIVERS = [("velodyne_pointcloud", 10, DurabilityPolicy.VOLATILE),
           ("ouster_ros", 5, DurabilityPolicy.VOLATILE),
           ("stereo_image_proc", 1, DurabilityPolicy.VOLATILE),
           ("latched bag or driver", 1, DurabilityPolicy.TRANSIENT_LOCAL)]
# The publisher QoS matrix this file tests (docs/node.md shows it).
MATRIX = [(name, depth, durability, reliability)
          for name, depth, durability in DRIVERS
          for reliability in (RELIABLE, BEST)]


def _wait(predicate, timeout=20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not predicate():
        time.sleep(0.02)
    return predicate()


def _profile(depth, durability, reliability):
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      durability=durability, reliability=reliability)


def _cloud():
    rng = np.random.default_rng(3)
    return Cloud(rng.normal(size=(200, 3)) * 5.0, frame_id="lidar")


@pytest.fixture(scope="module")
def sequential():
    """One sequential node with default QoS and its helper."""
    h = Harness([("node.mode", "sequential"),
                 ("node.diagnostics_period", 0.2)],
                tf_broadcaster_factory=lambda node: None)
    yield h
    h.close()


@pytest.mark.parametrize("driver,depth,durability,reliability", MATRIX,
                         ids=[f"{m[0]}-{m[3].name.lower()}" for m in MATRIX])
def test_default_input_receives_every_driver_qos(sequential, driver, depth,
                                                 durability, reliability):
    """The sensor-data subscription matches and receives each publisher."""
    h = sequential
    pub = h.helper.create_publisher(
        PointCloud2, "points", _profile(depth, durability, reliability))
    try:
        assert _wait(lambda: pub.get_subscription_count() >= 1, 10), driver
        before = h.node._session.received[0]
        cloud = _cloud()
        stamp = time.time_ns()

        def arrived():
            pub.publish(_msg(cloud, stamp))
            time.sleep(0.05)
            return h.node._session.received[0] > before
        assert _wait(arrived, 10), driver
    finally:
        h.helper.destroy_publisher(pub)
    assert h.node.qos_events.total() == 0


@pytest.mark.parametrize("reliability", [RELIABLE, BEST])
def test_outputs_reach_reliable_and_best_effort_subscribers(reliability):
    """~/pose, ~/aligned and /diagnostics match either kind of subscriber."""
    h = Harness([("node.publish_aligned", True)])
    try:
        profile = _profile(5, DurabilityPolicy.VOLATILE, reliability)
        outputs = (("/registration_node/pose", _pose_type()),
                   ("/registration_node/aligned", PointCloud2),
                   ("/diagnostics", _diag_type()))
        subs = [h.helper.create_subscription(typ, t, lambda m: None,
                                             profile) for t, typ in outputs]
        assert _wait(lambda: all(s.get_publisher_count() >= 1
                                 for s in subs), 10)
        assert h.node.qos_events.total() == 0
    finally:
        h.close()


def _pose_type():
    from geometry_msgs.msg import PoseWithCovarianceStamped
    return PoseWithCovarianceStamped


def _diag_type():
    from diagnostic_msgs.msg import DiagnosticArray
    return DiagnosticArray


def _statuses(h):
    return [d for d in h.got["diag"] if d.status[0].name == STATUS_NAME]


def test_incompatible_input_is_counted_and_named_on_diagnostics():
    """A reliable subscription and a best-effort driver: WARN, named."""
    h = Harness([("node.mode", "sequential"),
                 ("node.diagnostics_period", 0.2),
                 ("qos_overrides./points.subscription.reliability",
                  "reliable")], tf_broadcaster_factory=lambda node: None)
    try:
        def ours():
            # An earlier test's node of the same name can linger in the DDS
            # graph of this process: the override shows as one reliable
            # subscription among them (the incompatible event below
            # proves it is this node's).
            info = h.node.get_subscriptions_info_by_topic("/points")
            return [i.qos_profile.reliability for i in info
                    if i.node_name == "registration_node"]
        assert _wait(lambda: RELIABLE in ours(), 10), ours()
        pub = h.helper.create_publisher(
            PointCloud2, "points", _profile(5, DurabilityPolicy.VOLATILE,
                                            BEST))
        assert _wait(lambda: h.node.qos_events.total() >= 1, 10)
        pub.publish(_msg(_cloud(), time.time_ns()))

        def named():
            return [d for d in _statuses(h) if "incompatible QoS on /points"
                    in d.status[0].message]
        assert _wait(named, 10)
        d = named()[-1]
        assert messages.status_level(d) == messages.WARN
        text = d.status[0].message
        assert "RELIABILITY" in text and \
            "qos_overrides./points.subscription.reliability" in text
        values = messages.status_values(d)
        assert values["qos_incompatible"] == "1"
        assert values["qos_incompatible /points (subscription)"] == \
            "RELIABILITY x1"
        assert h.node._session.received[0] == 0
    finally:
        h.close()


def test_incompatible_subscriber_of_an_output_is_named():
    """A transient-local subscriber of the volatile ~/pose: named, WARN."""
    h = Harness([("node.diagnostics_period", 0.2)])
    try:
        h.helper.create_subscription(
            _pose_type(), "/registration_node/pose", lambda m: None,
            _profile(1, DurabilityPolicy.TRANSIENT_LOCAL, RELIABLE))
        assert _wait(lambda: h.node.qos_events.total() >= 1, 10)
        assert _wait(lambda: any(
            "incompatible QoS on /registration_node/pose" in d.status[0]
            .message and "DURABILITY" in d.status[0].message
            for d in _statuses(h)), 10)
    finally:
        h.close()


def test_output_qos_override_by_parameter():
    """qos_overrides for ~/pose: transient local, matching a latched reader."""
    h = Harness([("qos_overrides./registration_node/pose.publisher."
                  "durability", "transient_local"),
                 ("qos_overrides./registration_node/pose.publisher.depth",
                  1)])
    try:
        def info():
            return [i for i in h.node.get_publishers_info_by_topic(
                "/registration_node/pose")
                if i.node_name == "registration_node"]
        # An earlier test's node of the same name can linger in the graph of
        # this process: the override shows as a transient-local publisher
        # among them.  (Discovery carries no history depth: it reports 0.)
        assert _wait(lambda: DurabilityPolicy.TRANSIENT_LOCAL in [
            i.qos_profile.durability for i in info()], 10), info()
        assert h.node.get_parameter(
            "qos_overrides./registration_node/pose.publisher.depth"
        ).value == 1
        sub = h.helper.create_subscription(
            _pose_type(), "/registration_node/pose", lambda m: None,
            _profile(1, DurabilityPolicy.TRANSIENT_LOCAL, RELIABLE))
        assert _wait(lambda: sub.get_publisher_count() >= 1, 10)
        assert h.node.qos_events.total() == 0
        assert h.node.get_parameter(
            "qos_overrides./registration_node/pose.publisher.durability"
        ).value == "transient_local"
    finally:
        h.close()


def test_disparity_node_connects_like_image_pipeline():
    """Inputs from reliable or best-effort publishers; points reliable."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import CameraInfo
    from stereo_msgs.msg import DisparityImage

    from lie_registration.ros.disparity_node import DisparityNode
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = helper = None
    try:
        node = DisparityNode(context=ctx, cli_args=[
            "--ros-args", "-r", "points:=/qos_test/points"])
        helper = rclpy.create_node("qos_helper", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ex.add_node(helper)
        pubs = [helper.create_publisher(typ, topic, _profile(
            depth, DurabilityPolicy.VOLATILE, rel))
            for typ, topic, depth in ((DisparityImage, "disparity", 1),
                                      (CameraInfo, "camera_info", 10))
            for rel in (RELIABLE, BEST)]
        subs = [helper.create_subscription(PointCloud2, "/qos_test/points",
                                           lambda m: None, _profile(
                                               5, DurabilityPolicy.VOLATILE,
                                               rel))
                for rel in (RELIABLE, BEST)]
        end = time.monotonic() + 10
        while time.monotonic() < end and not (
                all(p.get_subscription_count() for p in pubs)
                and all(s.get_publisher_count() for s in subs)):
            ex.spin_once(timeout_sec=0.05)
        assert all(p.get_subscription_count() == 1 for p in pubs)
        assert all(s.get_publisher_count() == 1 for s in subs)
        assert node.qos_events.total() == 0
    finally:
        for n in (node, helper):
            if n is not None:
                n.destroy_node()
        ctx.try_shutdown()


def test_qos_events_text_and_warn_window():
    """ROS-free: counts, names, the fix, and how long it stays WARN."""
    events = QosEvents()
    text = events.add("/points", "subscription", "RELIABILITY", 1)
    assert "qos_overrides./points.subscription.reliability" in text
    events.add("/x/pose", "publisher", "DEADLINE", 2)
    assert events.total() == 3
    assert len(events.problems()) == 2
    events.tick()
    # A subscription stays WARN while its topic stays silent.
    assert [p for p in events.problems(["/points"]) if "/points" in p]
    assert not [p for p in events.problems([]) if "/points" in p]
    for _ in range(10):
        events.tick()
    assert not events.problems([])
    assert "qos_overrides" not in events.values()["qos_incompatible "
                                                  "/x/pose (publisher)"]
    with pytest.raises(ValueError, match="kind"):
        events.add("/t", "service", "RELIABILITY", 1)
