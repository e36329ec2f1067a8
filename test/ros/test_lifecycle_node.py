"""
registration_lifecycle_node: the same node, brought up by transitions.

Through real DDS in an own context: unconfigured it has no topics;
configure creates the outputs and warms up; activate subscribes and a pair
comes out as from the plain node; deactivate unsubscribes and publishes
nothing; cleanup stops the worker; the wiring parameters change only while
unconfigured; a configuration the node refuses fails configure and leaves
it unconfigured, to be fixed and configured again.
"""

import threading
import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import TransformStamped
from rclpy.executors import MultiThreadedExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2

from lie_registration.clouds.cloud import Cloud
from lie_registration.ros.lifecycle_node import RegistrationLifecycleNode
from lie_registration.ros.registration_core import RegistrationCore
from lie_registration.ros.registration_node import RegistrationNode
from ros.test_registration_node import _msg, RecordingBroadcaster

pytestmark = pytest.mark.ros
SUCCESS, FAILURE = (TransitionCallbackReturn.SUCCESS,
                    TransitionCallbackReturn.FAILURE)


def _wait(predicate, timeout=20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not predicate():
        time.sleep(0.02)
    return predicate()


class Managed:
    """A lifecycle node, a helper with publishers and a transform reader."""

    def __init__(self, overrides):
        """Start the node (unconfigured) and the executor."""
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = RegistrationLifecycleNode(
            context=self.ctx, tf_broadcaster_factory=RecordingBroadcaster,
            parameter_overrides=[Parameter(n, value=v) for n, v in overrides])
        self.helper = rclpy.create_node("lifecycle_helper", context=self.ctx)
        self.pubs = {t: self.helper.create_publisher(PointCloud2, t, 10)
                     for t in ("source/points", "target/points", "points")}
        self.got = []
        self.reader = self.helper.create_subscription(
            TransformStamped, "/registration_node/transform", self.got.append,
            10)
        self.executor = MultiThreadedExecutor(context=self.ctx)
        for n in (self.node, self.helper):
            self.executor.add_node(n)
        self.thread = threading.Thread(target=self.executor.spin,
                                       daemon=True)
        self.thread.start()

    def state(self):
        """Return the node's lifecycle state label."""
        return self.node._state_machine.current_state[1]

    def send_pair(self, stamp_ns):
        """Publish one index-paired pair of clouds."""
        rng = np.random.default_rng(stamp_ns % 1000)
        target = rng.normal(size=(300, 3)) * 4.0
        source = target - np.array([0.5, 0.0, 0.0])
        self.pubs["source/points"].publish(_msg(Cloud(source, frame_id="a"),
                                                stamp_ns))
        self.pubs["target/points"].publish(_msg(Cloud(target, frame_id="b"),
                                                stamp_ns))

    def close(self):
        """Shut everything down."""
        self.executor.shutdown()
        self.node.destroy_node()
        self.helper.destroy_node()
        self.ctx.try_shutdown()
        self.thread.join(timeout=5)


@pytest.fixture
def managed():
    """Return a Managed node in pair mode with index correspondences."""
    m = Managed([("correspondence.method", "index"),
                 ("estimation.model", "rigid")])
    yield m
    m.close()


def test_one_implementation_for_both_nodes():
    """The plain and the managed node are the same core."""
    assert issubclass(RegistrationNode, RegistrationCore)
    assert issubclass(RegistrationLifecycleNode, RegistrationCore)


def test_transitions_bring_the_node_up_and_down(managed):
    """Configure, activate, a pair out, deactivate, cleanup."""
    m = managed
    source = m.pubs["source/points"]
    assert m.state() == "unconfigured"
    time.sleep(0.5)
    assert source.get_subscription_count() == 0
    assert m.reader.get_publisher_count() == 0
    assert m.node.trigger_configure() == SUCCESS
    assert m.state() == "inactive"
    assert m.node.wait_ready(60)
    assert _wait(lambda: m.reader.get_publisher_count() == 1, 10)
    assert source.get_subscription_count() == 0
    assert m.node.trigger_activate() == SUCCESS
    assert _wait(lambda: source.get_subscription_count() == 1, 10)
    m.send_pair(5 * 10 ** 9)
    assert _wait(lambda: len(m.got) == 1, 30)
    assert m.got[0].transform.translation.x == pytest.approx(0.5, abs=1e-6)
    # Wiring parameters are fixed while configured; the others change.
    result = m.node.set_parameters([Parameter("node.mode",
                                              value="sequential")])[0]
    assert not result.successful and "unconfigured" in result.reason
    assert m.node.set_parameters([Parameter("covariance.sigma",
                                            value=0.03)])[0].successful
    assert m.node.trigger_deactivate() == SUCCESS
    assert _wait(lambda: source.get_subscription_count() == 0, 10)
    m.send_pair(6 * 10 ** 9)
    time.sleep(1.5)
    assert len(m.got) == 1
    worker = m.node._worker
    assert m.node.trigger_cleanup() == SUCCESS
    assert m.state() == "unconfigured" and not worker.is_alive()
    assert _wait(lambda: m.reader.get_publisher_count() == 0, 10)
    # Unconfigured, the wiring may change; configure again in sequential.
    assert m.node.set_parameters([Parameter("node.mode",
                                            value="sequential")])[0].successful
    assert m.node.trigger_configure() == SUCCESS
    assert m.node.trigger_activate() == SUCCESS
    assert _wait(lambda: m.pubs["points"].get_subscription_count() == 1, 10)
    assert source.get_subscription_count() == 0
    assert m.node.trigger_shutdown() == SUCCESS
    assert m.state() == "finalized"
    assert not m.node._worker.is_alive()


def test_refused_configuration_fails_configure_and_can_be_fixed():
    """min_range above max_range: FAILURE, unconfigured; fix; SUCCESS."""
    m = Managed([("preprocess.min_range", 90.0),
                 ("preprocess.max_range", 50.0)])
    try:
        assert m.node.trigger_configure() == FAILURE
        assert m.state() == "unconfigured"
        assert m.reader.get_publisher_count() == 0
        assert m.node.set_parameters([Parameter(
            "preprocess.min_range", value=1.0)])[0].successful
        assert m.node.trigger_configure() == SUCCESS
        assert m.state() == "inactive"
        assert m.node.wait_ready(60)
    finally:
        m.close()
