"""
What a ROS user expects of the node: --help, steady diagnostics, odometry, /tf.

Through real DDS in an own context (test_node.Harness).  /tf and /tf_static
are the real tf2_msgs/TFMessage (built into the venv by ``make venv``),
received by a plain subscriber, as a tf2 listener would.
"""

import os
import subprocess
import sys
import time

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from lie_registration.clouds import simulate
from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.rosmsg import messages
from lie_registration.rosmsg.status import STATUS_NAME
from lie_registration.rosmsg.usage import wants_help
from ros.test_registration_node import _msg, Harness, OUT, SMALL

pytestmark = pytest.mark.ros
# Reliable inputs (a test's publisher and the node's subscriptions): the
# QoS override the node takes per topic.
RELIABLE_PAIR = [(f"qos_overrides./{side}/points.subscription.reliability",
                  "reliable") for side in ("source", "target")]
tf2_msgs = pytest.importorskip(
    "tf2_msgs.msg", reason="tf2_msgs is built by make venv")


def _statuses(h, name=STATUS_NAME):
    return [d for d in h.got["diag"] if d.status[0].name == name]


def _wait(predicate, timeout=20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not predicate():
        time.sleep(0.02)
    return predicate()


@pytest.fixture
def make_harness():
    """Build Harnesses with given parameters; close them after the test."""
    made = []

    def make(overrides=(), **kwargs):
        h = Harness(overrides, **kwargs)
        made.append(h)
        return h
    yield make
    for h in made:
        h.close()


def test_help_prints_usage_without_starting_rclpy():
    """--help lists the parameters and exits 0; rclpy.init never runs."""
    code = ("import rclpy, sys\n"
            "def boom(*a, **k):\n"
            "    sys.exit('rclpy.init was called')\n"
            "rclpy.init = boom\n"
            "from lie_registration.ros.registration_node import main\n"
            "sys.exit(main(['registration_node', '--help']))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True,
                         text=True, timeout=60, env=os.environ)
    assert out.returncode == 0, out.stderr
    for text in ("usage: ros2 run lie_registration registration_node",
                 "preprocess.voxel_size (default auto; m; 0..1e+07 or auto)",
                 "node.base_frame",
                 "read-only after start", "~/odom"):
        assert text in out.stdout
    assert wants_help(["-h"]) and wants_help(["--ros-args", "-p", "a:=1",
                                              "--", "--help"])
    assert not wants_help(["--ros-args", "--help"])     # rclpy's own


def test_steady_status_at_1_hz_with_counters(make_harness):
    """Nothing published: a status every second, 'waiting for clouds'."""
    h = make_harness()
    assert _wait(lambda: len(_statuses(h)) >= 1, 5)
    t0 = time.monotonic()
    n0 = len(_statuses(h))
    time.sleep(2.5)
    rate = (len(_statuses(h)) - n0) / (time.monotonic() - t0)
    assert 0.6 < rate < 1.4
    last = _statuses(h)[-1]
    assert messages.status_level(last) == messages.OK
    assert "waiting for clouds on /source/points, /target/points" in \
        last.status[0].message
    values = messages.status_values(last)
    for key in ("clouds_received", "clouds_unpaired_dropped",
                "points_dropped_nonfinite", "clouds_without_frame_id",
                "pairs_dropped_by_worker", "clouds_dropped_for_memory",
                "clouds_waiting", "queued_megabytes"):
        assert key in values


def test_stamps_that_never_match_are_a_warning_not_silence(make_harness):
    """Clouds 1 s apart with 0.05 s slop: WARN naming the gap and the slop."""
    h = make_harness([("node.diagnostics_period", 0.2),
                      ("node.queue_size", 2)] + RELIABLE_PAIR)
    h.wait_matched(["source/points", "target/points"])
    src, tgt, _ = simulate.lidar_pair(0, beams=8, azimuth_steps=90)
    for k in range(4):
        h.pubs["source/points"].publish(_msg(src, (10 + k) * 10 ** 9))
        later = (10 + k) * 10 ** 9 + 500_000_000
        h.pubs["target/points"].publish(_msg(tgt, later))
        time.sleep(0.1)

    def warned():
        return [d for d in _statuses(h)
                if "stamps never matched" in d.status[0].message]
    assert _wait(lambda: warned(), 15)
    d = warned()[-1]
    assert messages.status_level(d) == messages.WARN
    assert "0.5 s" in d.status[0].message and "0.05 s" in \
        d.status[0].message
    assert _wait(lambda: messages.status_values(_statuses(h)[-1])[
        "clouds_received"] == "8", 15)
    values = messages.status_values(_statuses(h)[-1])
    assert values["clouds_unpaired_dropped"] == "4"     # 8 sent, 2 + 2 kept
    assert values["clouds_waiting"] == "/source/points=2 /target/points=2"
    assert not h.got["transform"]


@pytest.mark.filterwarnings("ignore")
def test_nan_points_and_empty_frame_ids_are_counted_and_warned(make_harness):
    """A pair with NaN rows and no frame_id: registered, WARN, counted."""
    h = make_harness(RELIABLE_PAIR, tf_broadcaster_factory=None)
    h.wait_matched(["source/points", "target/points"])
    src, tgt, truth = simulate.lidar_pair(0, **SMALL)
    src = Cloud(src.points, src.covariances, frame_id="")
    tgt = Cloud(tgt.points, tgt.covariances, frame_id="")
    msg = _msg(src, 5 * 10 ** 9)
    x = next(f.offset for f in msg.fields if f.name == "x")
    data = bytearray(bytes(msg.data))
    for i in range(7):                      # seven NaN rows, as drivers do
        at = i * msg.point_step + x
        data[at:at + 4] = np.float32(np.nan).tobytes()
    msg.data = bytes(data)
    h.pubs["source/points"].publish(msg)
    h.pubs["target/points"].publish(_msg(tgt, 5 * 10 ** 9))
    h.wait_for("transform", 1)
    tr = h.got["transform"][0]
    assert (tr.header.frame_id, tr.child_frame_id) == ("unnamed_target",
                                                       "unnamed_source")
    assert _wait(lambda: _statuses(h, "registration_node: registration"))
    per_pair = _statuses(h, "registration_node: registration")[-1]
    assert messages.status_level(per_pair) == messages.WARN
    values = messages.status_values(per_pair)
    assert values["points_dropped_nonfinite"] == "7"
    assert values["clouds_without_frame_id"] == "2"
    assert "7 NaN/Inf points dropped" in values["reasons"]
    assert "empty header.frame_id" in values["reasons"]


def test_sequential_odometry_with_base_frame_extrinsic_and_real_tf(
        make_harness):
    """~/odom of base_link = E S E^-1; odom_lidar -> base_link on /tf."""
    sensor_to_base = SimilarityEstimate(
        rotation=so3.exp([0.0, 0.0, np.pi / 2]),
        translation=np.array([0.3, -0.1, 1.2]), model="rigid")
    q = so3.to_quaternion(sensor_to_base.rotation)
    h = make_harness([("node.mode", "sequential"),
                      ("node.base_frame", "base_link"),
                      ("node.sensor_to_base",
                       [0.3, -0.1, 1.2] + [float(v) for v in q]),
                      ("node.publish_extrinsic_tf", True),
                      ("qos_overrides./points.subscription.reliability",
                       "reliable")],
                     tf_broadcaster_factory=None)
    odoms, tfs, statics = [], [], []
    h.helper.create_subscription(Odometry, OUT + "odom", odoms.append, 10)
    h.helper.create_subscription(tf2_msgs.TFMessage, "/tf", tfs.append,
                                 QoSProfile(depth=100))
    h.helper.create_subscription(
        tf2_msgs.TFMessage, "/tf_static", statics.append, QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL))
    scene = simulate.urban_scene(2)
    rng = np.random.default_rng(2)
    poses = [simulate.pose(0.02 * k, (1.0 * k, 0.05 * k, 1.8))
             for k in range(3)]
    h.wait_matched(["points"])
    assert h.node.wait_ready(30)
    for k, p in enumerate(poses):
        scan = simulate.lidar_scan(scene, p, rng, outlier_fraction=0.05,
                                   frame_id="lidar", **SMALL)
        h.pubs["points"].publish(_msg(scan, (10 + k) * 10 ** 9))
        assert _wait(lambda: len(odoms) >= k + 1)
    assert _wait(lambda: len(tfs) >= 3 and statics)
    e = sensor_to_base.matrix()
    for k, od in enumerate(odoms[1:], start=1):
        assert (od.header.frame_id, od.child_frame_id) == ("odom_lidar",
                                                           "base_link")
        sensor = np.linalg.inv(poses[0]) @ poses[k]
        base = e @ sensor @ np.linalg.inv(e)
        p = od.pose.pose.position
        assert np.linalg.norm([p.x - base[0, 3], p.y - base[1, 3],
                               p.z - base[2, 3]]) < 0.05 * k
        cov = np.asarray(od.pose.covariance).reshape(6, 6)
        assert np.all(np.linalg.eigvalsh(cov) >= 0) and cov[0, 0] > 0
        # Twist: about 1 m/s forward in the sensor's x, i.e. base's y.
        assert od.twist.twist.linear.y == pytest.approx(1.0, abs=0.1)
    tr = tfs[-1].transforms[0]
    assert (tr.header.frame_id, tr.child_frame_id) == ("odom_lidar",
                                                       "base_link")
    assert tr.transform.translation.x == pytest.approx(
        odoms[-1].pose.pose.position.x)
    st = statics[-1].transforms[0]
    assert (st.header.frame_id, st.child_frame_id) == ("base_link", "lidar")
    assert st.transform.translation.z == pytest.approx(1.2)


def test_pair_mode_tf_is_a_real_tfmessage_and_parameter_changes_log(
        make_harness, capfd):
    """Pair mode: target <- source on /tf; parameter changes are logged."""
    from rclpy.parameter import Parameter
    h = make_harness(RELIABLE_PAIR, tf_broadcaster_factory=None)
    tfs = []
    h.helper.create_subscription(tf2_msgs.TFMessage, "/tf", tfs.append,
                                 QoSProfile(depth=100))
    result = h.node.set_parameters([Parameter("preprocess.voxel_size",
                                              value=0.6)])
    assert result[0].successful
    bad = h.node.set_parameters([Parameter("covariance.origin",
                                           value=[0.0, float("nan"), 0.0])])
    assert not bad[0].successful and "covariance.origin[1]" in \
        bad[0].reason
    src, tgt, truth = simulate.lidar_pair(0, **SMALL)
    h.wait_matched(["source/points", "target/points"])
    h.pubs["source/points"].publish(_msg(src, 7 * 10 ** 9))
    h.pubs["target/points"].publish(_msg(tgt, 7 * 10 ** 9))
    assert _wait(lambda: tfs)
    tr = tfs[0].transforms[0]
    assert tr.header.frame_id == tgt.frame_id
    assert tr.child_frame_id == src.frame_id
    err = capfd.readouterr().err
    assert "parameter preprocess.voxel_size: auto -> 0.6" in err
    assert "parameter refused: covariance.origin[1]" in err


def test_sequential_node_refuses_a_base_frame_without_a_mount(monkeypatch):
    """No tf2_ros, no node.sensor_to_base: an error, not a silent identity."""
    import rclpy
    from rclpy.parameter import Parameter
    from lie_registration.ros.registration_node import RegistrationNode
    pytest.importorskip("std_srvs.srv")
    # Where tf2_ros is installed the mount would come from tf: the test
    # plays a machine without it (``import tf2_ros`` raises ImportError).
    monkeypatch.setitem(sys.modules, "tf2_ros", None)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        with pytest.raises(ValueError, match="sensor's mount is unknown"):
            RegistrationNode(context=ctx, parameter_overrides=[
                Parameter("node.mode", value="sequential"),
                Parameter("node.base_frame", value="base_link")])
    finally:
        ctx.try_shutdown()


def test_reset_service_restarts_the_odometry(make_harness):
    """~/reset (std_srvs/Trigger): counted, the next cloud is the origin."""
    srv = pytest.importorskip("std_srvs.srv")
    h = make_harness([("node.mode", "sequential")])
    scene = simulate.urban_scene(2)
    rng = np.random.default_rng(3)
    h.wait_matched(["points"])
    assert h.node.wait_ready(30)
    for k in range(2):
        scan = simulate.lidar_scan(scene, simulate.pose(0.0, (1.0 * k, 0, 1.8)),
                                   rng, frame_id="lidar", **SMALL)
        h.pubs["points"].publish(_msg(scan, (30 + k) * 10 ** 9))
        h.wait_for("transform", k + 1)
    client = h.helper.create_client(srv.Trigger,
                                    "/registration_node/reset")
    assert client.wait_for_service(timeout_sec=10.0)
    future = client.call_async(srv.Trigger.Request())
    assert _wait(future.done)
    assert future.result().success and "1 resets" in \
        future.result().message
    scan = simulate.lidar_scan(scene, simulate.pose(0.0, (2.0, 0, 1.8)), rng,
                               frame_id="lidar", **SMALL)
    h.pubs["points"].publish(_msg(scan, 32 * 10 ** 9))
    h.wait_for("transform", 3)
    t = h.got["transform"][2].transform.translation
    assert (t.x, t.y, t.z) == (0.0, 0.0, 0.0)        # the new origin
    assert h.node._session.counters()["odometry_resets"] == "1"
