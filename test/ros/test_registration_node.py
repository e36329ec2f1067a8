"""
The ROS 2 node, in-process: own context, own domain, LOCALHOST discovery.

Clouds go out through real DDS (Fast DDS on this machine) to the node and
its outputs come back to a helper node that records them.
"""

import threading
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import (PoseWithCovarianceStamped, TransformStamped,
                               Vector3Stamped)
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from scipy.stats import chi2
from sensor_msgs.msg import PointCloud2

from lie_registration.clouds import simulate
from lie_registration.estimation import so3
from lie_registration.clouds.cloud import Cloud
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.rosmsg import messages
from lie_registration.ros.registration_node import RegistrationNode
from lie_registration.estimation.estimate import SimilarityEstimate

pytestmark = pytest.mark.ros
OUT = "/registration_node/"
SMALL = {"beams": 16, "azimuth_steps": 450}


class RecordingBroadcaster:
    """Stand-in for tf2_ros.TransformBroadcaster: records what it is sent."""

    def __init__(self, node):
        """Remember the node it belongs to."""
        self.node = node
        self.sent = []

    def sendTransform(self, transform):      # noqa: N802 (tf2_ros's name)
        """Record a transform instead of sending it on /tf."""
        self.sent.append(transform)


class Harness:
    """A context, an executor thread, a helper node and the node under test."""

    def __init__(self, overrides=(), **node_kwargs):
        """Start everything; ``overrides`` are (name, value) parameters."""
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = RegistrationNode(
            context=self.ctx,
            parameter_overrides=[Parameter(n, value=v) for n, v in overrides],
            **node_kwargs)
        self.helper = rclpy.create_node("test_helper", context=self.ctx)
        self.got = {k: [] for k in ("transform", "pose", "scale", "diag")}
        for key, typ, topic in (
                ("transform", TransformStamped, OUT + "transform"),
                ("pose", PoseWithCovarianceStamped, OUT + "pose"),
                ("scale", Vector3Stamped, OUT + "scale"),
                ("diag", DiagnosticArray, "/diagnostics")):
            self.helper.create_subscription(
                typ, topic, lambda m, k=key: self.got[k].append(m), 50)
        self.pubs = {t: self.helper.create_publisher(PointCloud2, t, 10)
                     for t in ("source/points", "target/points", "points")}
        self.clock = self.helper.create_publisher(Clock, "/clock", 10)
        self.executor = MultiThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.executor.add_node(self.helper)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def wait_matched(self, topics, timeout=10.0):
        """Wait until the node subscribes to these topics."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(self.pubs[t].get_subscription_count() for t in topics):
                return
            time.sleep(0.02)
        raise AssertionError(f"node never subscribed to {topics}")

    def wait_for(self, key, count, timeout=30.0):
        """Wait until ``count`` messages arrived on output ``key``."""
        end = time.monotonic() + timeout
        while time.monotonic() < end and len(self.got[key]) < count:
            time.sleep(0.02)
        assert len(self.got[key]) >= count, (key, len(self.got[key]))

    def wait_outputs(self, count):
        """Wait for ``count`` transforms, poses and scales (three topics)."""
        for key in ("transform", "pose", "scale"):
            self.wait_for(key, count)

    def wait_status(self, key, value=None, timeout=10.0):
        """
        Return (message, values) of the newest status with ``key`` (= value).

        A pair's status goes out after its transform, on its own topic, so
        it may arrive after the outputs a test waited for.
        """
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for d in reversed(self.got["diag"]):
                values = messages.status_values(d)
                if key in values and value in (None, values[key]):
                    return d, values
            time.sleep(0.02)
        raise AssertionError(f"no status with {key}={value} on /diagnostics")

    def close(self):
        """Shut down; the node's worker must be gone afterwards."""
        self.node.wait_ready(60)     # a worker still warming up is left
        self.executor.shutdown()
        self.node.destroy_node()
        self.helper.destroy_node()
        self.ctx.try_shutdown()
        self.thread.join(timeout=5)
        assert not self.node._worker.is_alive()
        assert not self.thread.is_alive()


@pytest.fixture
def harness(request):
    """Return a Harness with the test's parameter overrides; close after."""
    marker = request.node.get_closest_marker("params")
    h = Harness(marker.args[0] if marker else (),
                tf_broadcaster_factory=RecordingBroadcaster)
    yield h
    h.close()


def _msg(cloud, stamp_ns):
    cloud.stamp = stamp_ns
    return to_pointcloud2(cloud, PointCloud2)


def _estimate(h, k=0):
    return messages.estimate_from_messages(h.got["transform"][k],
                                           h.got["scale"][k],
                                           h.got["pose"][k])


@pytest.mark.params([("correspondence.method", "index"),
                     ("node.publish_tf", True)])
def test_pair_mode_outputs_match_truth_within_reported_uncertainty(harness):
    """
    Known pairs (index mode): R, t and s within the published covariance.

    With given correspondences the estimate is the exact ML one, so its
    published uncertainty is calibrated: the Mahalanobis distance of the
    pose error under the 6x6 pose covariance is a chi-square(6) draw.
    """
    rng = np.random.default_rng(3)
    n = 400
    pts = rng.uniform(-20, 20, size=(n, 3))
    covs = np.einsum("nij,nj,nkj->nik", so3.exp(rng.normal(size=(n, 3))),
                     rng.uniform(1e-4, 3e-3, size=(n, 3)),
                     so3.exp(rng.normal(size=(n, 3))))
    covs = 0.5 * (covs + covs.transpose(0, 2, 1)) + 1e-5 * np.eye(3)
    covs = np.einsum("nij,nkj->nik", covs, covs) * 30      # SPD, anisotropic
    truth = SimilarityEstimate(rotation=so3.exp([0.05, -0.1, 0.3]),
                               translation=np.array([2.0, -1.0, 0.5]),
                               scale=1.07)
    src = Cloud(pts + np.einsum("nij,nj->ni", np.linalg.cholesky(covs),
                                rng.normal(size=(n, 3))), covs,
                frame_id="camera")
    tgt_true = Cloud(pts, covs).transformed(truth)
    tgt = Cloud(tgt_true.points + np.einsum(
        "nij,nj->ni", np.linalg.cholesky(tgt_true.covariances),
        rng.normal(size=(n, 3))), tgt_true.covariances, frame_id="map")
    h = harness
    h.wait_matched(["source/points", "target/points"])
    stamp = 1_700_000_000_250_000_000
    h.pubs["target/points"].publish(_msg(tgt, stamp + 1_000_000))
    h.pubs["source/points"].publish(_msg(src, stamp))
    h.wait_outputs(1)
    tr, pose, scale = h.got["transform"][0], h.got["pose"][0], \
        h.got["scale"][0]
    for m in (tr, pose, scale):
        assert m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec == stamp
        assert m.header.frame_id == "map"
    assert tr.child_frame_id == "camera"
    est = _estimate(h)
    err = np.concatenate([est.translation - truth.translation,
                          so3.log(est.rotation @ truth.rotation.T)])
    cov6 = np.asarray(pose.pose.covariance).reshape(6, 6)
    assert err @ np.linalg.solve(cov6, err) < chi2.ppf(0.999, 6)
    assert scale.vector.x == scale.vector.y == scale.vector.z
    diag, values = h.wait_status("scale_sd")
    s_sd = float(values["scale_sd"])
    assert abs(scale.vector.x - truth.scale) < 4 * s_sd
    assert messages.status_level(diag) == messages.OK
    for key in ("cost_J", "sigma_hat", "inliers", "outer_iterations",
                "latency_ms", "pairs_dropped_by_worker",
                "clouds_unpaired_dropped"):
        assert key in values
    # tf went through the broadcaster (a stand-in here: tf2_ros has no wheel)
    assert len(h.node._tf.sent) == 1
    assert h.node._tf.sent[0].child_frame_id == "camera"


def test_pair_mode_lidar_scans_with_kiss_icp_correspondences(harness):
    """Two scans with a scale change, no correspondences given."""
    src, tgt, truth = simulate.lidar_pair(0, scale=1.1, **SMALL)
    h = harness
    h.wait_matched(["source/points", "target/points"])
    h.pubs["source/points"].publish(_msg(src, 5_000_000_000))
    h.pubs["target/points"].publish(_msg(tgt, 5_020_000_000))   # 20 ms slop
    h.wait_outputs(1)
    est = _estimate(h)
    assert so3.angle(est.rotation @ truth.rotation.T) < 5e-3
    assert np.linalg.norm(est.translation - truth.translation) < 0.1
    assert abs(est.scale - 1.1) < 2e-3
    assert h.got["transform"][0].header.frame_id == "lidar_target"


@pytest.mark.params([("node.mode", "sequential")])
def test_sequential_mode_accumulates_odometry(harness):
    """Each cloud registered to the map; odom_lidar <- sensor published."""
    scene = simulate.urban_scene(2)
    rng = np.random.default_rng(2)
    poses = [simulate.pose(0.02 * k, (1.0 * k, 0.05 * k, 1.8))
             for k in range(4)]
    h = harness
    h.wait_matched(["points"])
    for k, p in enumerate(poses):
        scan = simulate.lidar_scan(scene, p, rng, outlier_fraction=0.05,
                                   frame_id="lidar", **SMALL)
        h.pubs["points"].publish(_msg(scan, (10 + k) * 10 ** 9))
        # wait for this cloud's outputs before the next cloud (the worker
        # keeps only the newest jobs: this test wants all of them)
        h.wait_for("transform", k + 1)
    for key in ("scale", "pose"):       # published after the transform
        h.wait_for(key, 4)
    assert len(h.got["transform"]) == 4
    first_inv = np.linalg.inv(poses[0])
    for k, tr in enumerate(h.got["transform"]):
        assert tr.header.frame_id == "odom_lidar"
        assert tr.child_frame_id == "lidar"
        assert tr.header.stamp.sec == 10 + k
        est = _estimate(h, k)
        true = first_inv @ poses[k]            # odom (= first scan) <- k
        assert np.linalg.norm(est.translation - true[:3, 3]) < 0.05 * k + 1e-9
        assert so3.angle(est.rotation @ true[:3, :3].T) < 4e-3 * k + 1e-9
    # the first pose is the origin; the covariance grows along the chain
    c = [np.trace(np.asarray(p.pose.covariance).reshape(6, 6)[:3, :3])
         for p in h.got["pose"]]
    assert c[0] == 0.0 and c[1] < c[3]


def test_bad_messages_interleaved_with_good_ones(harness):
    """A malformed cloud: one log line, an ERROR status, the node goes on."""
    src, tgt, truth = simulate.lidar_pair(1, **SMALL)
    h = harness
    h.wait_matched(["source/points", "target/points"])
    bad = _msg(src, 7_000_000_000)
    bad.fields = [f for f in bad.fields if f.name != "y"]      # no y field
    h.pubs["source/points"].publish(bad)
    h.pubs["target/points"].publish(_msg(tgt, 7_000_000_000))
    end = time.monotonic() + 20
    while time.monotonic() < end and not any(
            messages.status_level(d) == messages.ERROR for d in h.got["diag"]):
        time.sleep(0.02)
    errors = [d for d in h.got["diag"]
              if messages.status_level(d) == messages.ERROR]
    assert errors and "source cloud" in errors[0].status[0].message
    assert "'y'" in errors[0].status[0].message
    assert not h.got["transform"]              # nothing else for that pair
    h.pubs["source/points"].publish(_msg(src, 8_000_000_000))
    h.pubs["target/points"].publish(_msg(tgt, 8_000_000_000))
    h.wait_for("transform", 1)
    assert h.got["transform"][0].header.stamp.sec == 8
    _, values = h.wait_status("pairs_registered", "1")
    assert values["pairs_failed"] == "1" and values["pairs_registered"] == "1"


def test_parameters_validated_with_a_reason(harness):
    """Out-of-range, wrong choice, read-only: refused; valid: applied."""
    node = harness.node
    bad = node.set_parameters([Parameter("estimation.model", value="affine")])
    assert not bad[0].successful and "must be one of" in bad[0].reason
    bad = node.set_parameters([Parameter("preprocess.voxel_size",
                                         value=-1.0)])
    assert not bad[0].successful
    ro = node.set_parameters([Parameter("node.mode", value="sequential")])
    assert not ro[0].successful
    ok = node.set_parameters([Parameter("preprocess.voxel_size", value=0.3)])
    assert ok[0].successful
    assert node._session.config.preprocess.voxel_size == 0.3
    # Dynamic typing: auto (derived) and a number both work, 0 does not.
    assert node.get_parameter("outer.threads").value == "auto"
    ok = node.set_parameters([Parameter("preprocess.voxel_size",
                                        value="auto")])
    assert ok[0].successful
    assert node._session.config.preprocess.voxel_size is None
    bad = node.set_parameters([Parameter("preprocess.voxel_size", value=0.0)])
    assert not bad[0].successful and "auto" in bad[0].reason
    desc = node.describe_parameter("preprocess.voxel_size")
    assert "downsampled" in desc.description and "[m]" in desc.description
    assert desc.floating_point_range[0].from_value == 0.0
    assert desc.dynamic_typing and "(or auto)" in desc.description
    assert len(node.get_parameters_by_prefix("correspondence")) == 1


@pytest.mark.params([("use_sim_time", True)])
def test_use_sim_time_follows_clock(harness):
    """With use_sim_time the node's clock (diagnostics stamps) is /clock."""
    h = harness
    h.wait_matched(["source/points"])
    msg = Clock()
    msg.clock.sec = 4242
    end = time.monotonic() + 10
    while time.monotonic() < end and \
            h.node.get_clock().now().nanoseconds // 10 ** 9 != 4242:
        h.clock.publish(msg)
        time.sleep(0.05)
    assert h.node.get_clock().now().nanoseconds // 10 ** 9 == 4242
    bad = _msg(Cloud(np.zeros((5, 3))), 1)
    bad.fields = bad.fields[:1]
    h.pubs["source/points"].publish(bad)
    h.pubs["target/points"].publish(_msg(Cloud(np.zeros((5, 3))), 1))
    h.wait_for("diag", 1)
    assert h.got["diag"][0].header.stamp.sec == 4242


def test_worker_queue_keeps_the_newest_pairs_and_counts_drops():
    """A slow registration: the executor is not blocked, old pairs drop."""
    h = Harness([("node.worker_queue", 2)])
    try:
        gate = threading.Event()
        seen = []
        original = h.node._session.process

        def slow(pair, received=None):
            gate.wait(10)
            seen.append(pair[0].header.stamp.sec)
            return original(pair, received)

        h.node._session.process = slow
        assert h.node.wait_ready(30)            # start-up registration done
        src, tgt, _ = simulate.lidar_pair(0, **SMALL)
        for sec in range(1, 7):                 # 6 pairs, straight in
            h.node._on_cloud(0, _msg(src, sec * 10 ** 9))
            h.node._on_cloud(1, _msg(tgt, sec * 10 ** 9))
            time.sleep(0.05)
        gate.set()
        h.wait_for("transform", 3)
        time.sleep(0.3)
        assert seen[0] == 1                     # in hand when the rest came
        assert seen[1:] == [5, 6]               # the newest two, in order
        assert h.node.pairs_dropped == 3        # 2, 3, 4
    finally:
        h.close()


@pytest.mark.params([("node.mode", "sequential"), ("node.worker_queue", 1)])
def test_sequential_burst_skips_clouds_without_breaking_the_chain(harness):
    """A busy worker drops clouds; the odometry still ends where it should."""
    scene = simulate.urban_scene(4)
    rng = np.random.default_rng(4)
    poses = [simulate.pose(0.01 * k, (0.5 * k, 0.02 * k, 1.8))
             for k in range(6)]
    scans = [simulate.lidar_scan(scene, p, rng, outlier_fraction=0.05,
                                 frame_id="lidar", **SMALL) for p in poses]
    h = harness
    h.wait_matched(["points"])
    assert h.node.wait_ready(30)
    # The first cloud starts the chain (the truth is relative to it): let
    # the worker take it before the burst, which may otherwise drop it too.
    h.pubs["points"].publish(_msg(scans[0], 20 * 10 ** 9))
    end = time.monotonic() + 10
    while time.monotonic() < end and h.node._session.odometry is None:
        time.sleep(0.01)
    for k, scan in enumerate(scans[1:], start=1):   # as fast as DDS goes
        h.pubs["points"].publish(_msg(scan, (20 + k) * 10 ** 9))
    end = time.monotonic() + 30
    while time.monotonic() < end and not (
            h.got["transform"]
            and h.got["transform"][-1].header.stamp.sec == 25):
        time.sleep(0.05)
    last = h.got["transform"][-1]
    assert last.header.stamp.sec == 25
    stamps = [t.header.stamp.sec for t in h.got["transform"]]
    assert stamps == sorted(stamps) and len(stamps) < 6
    assert h.node.pairs_dropped >= 1            # the chain skipped clouds
    est = _estimate(h, len(stamps) - 1)
    true = np.linalg.inv(poses[0]) @ poses[5]
    assert np.linalg.norm(est.translation - true[:3, 3]) < 0.1
    assert so3.angle(est.rotation @ true[:3, :3].T) < 0.01
