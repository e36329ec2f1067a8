"""
Bag replay through DDS: the schedule, /clock, and offline == online.

Every test creates its own rclpy context (the domain and LOCALHOST
discovery come from conftest.py), spins its executor in a thread and
shuts everything down.  The node under test is RegistrationNode fed by
BagReplayer; the offline half is lie_registration.apps.bag.process_bag.
"""

import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import String

from lie_registration.apps import bag
from lie_registration.apps import demo_bag as demo_data
from lie_registration.rosmsg import bags
from lie_registration.clouds import simulate
from lie_registration.rosmsg.node_config import NodeConfig
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.ros.online import replay_through_node
from lie_registration.ros.replay import BagReplayer

pytestmark = pytest.mark.ros
T0_NS = 1_000_000_000 * 10 ** 9          # 2001: far from the wall clock
STEP_NS = 200_000_000                    # 0.2 s between messages
COUNT = 11


@pytest.fixture(scope="module")
def chatter_bag(tmp_path_factory):
    """Write COUNT std_msgs/String on /chatter, received 0.2 s apart."""
    store = bags.typestore()
    path = tmp_path_factory.mktemp("chatter") / "chatter"
    with bags.AtomicBagWriter(path, "sqlite3") as out:
        for k in range(COUNT):
            out.write("/chatter", "std_msgs/msg/String", T0_NS + k * STEP_NS,
                      store.types["std_msgs/msg/String"](data=str(k)))
    return path


class Listener:
    """A context with one node that records /chatter arrivals."""

    def __init__(self, use_sim_time=False):
        """Start the context, the node and its executor thread."""
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = Node("listener", context=self.ctx, parameter_overrides=[
            Parameter("use_sim_time", value=use_sim_time)])
        self.got = []
        self.node.create_subscription(String, "/chatter", self._on, 50)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin,
                                       daemon=True)
        self.thread.start()

    def _on(self, msg):
        self.got.append((int(msg.data), time.monotonic(),
                         self.node.get_clock().now().nanoseconds))

    def wait(self, count, timeout=20.0):
        """Wait until ``count`` messages arrived."""
        end = time.monotonic() + timeout
        while len(self.got) < count and time.monotonic() < end:
            time.sleep(0.01)

    def close(self):
        """Stop the executor, destroy the node, shut the context down."""
        self.executor.shutdown()
        self.thread.join(timeout=5)
        self.node.destroy_node()
        self.ctx.try_shutdown()
        assert not self.thread.is_alive()


def _play(path, listener, **kw):
    replayer = BagReplayer(path, context=listener.ctx, **kw)
    try:
        assert replayer.wait_for_subscribers(timeout=10.0)
        stats = replayer.play()
    finally:
        replayer.destroy()
    listener.wait(COUNT)
    return stats


def test_rate_2_plays_the_bag_twice_as_fast(chatter_bag):
    """Receive times 0.2 s apart arrive 0.1 s apart at --rate 2."""
    listener = Listener()
    try:
        stats = _play(chatter_bag, listener, rate=2.0)
    finally:
        listener.close()
    assert [k for k, _, _ in listener.got] == list(range(COUNT))
    arrivals = np.array([t for _, t, _ in listener.got])
    gaps = np.diff(arrivals)
    assert abs(np.median(gaps) - 0.1) < 0.02, gaps
    assert abs((arrivals[-1] - arrivals[0]) - 1.0) < 0.1, gaps
    assert abs(stats.seconds - 1.0) < 0.15
    assert stats.messages == COUNT and stats.clock_ticks == 0


def test_clock_gives_a_sim_time_node_the_bag_time(chatter_bag):
    """With /clock, a use_sim_time node's now() is the bag time, at rate 2."""
    listener = Listener(use_sim_time=True)
    try:
        stats = _play(chatter_bag, listener, rate=2.0, clock_hz=50.0)
    finally:
        listener.close()
    assert len(listener.got) == COUNT
    for k, _, now in listener.got:
        bag_time = T0_NS + k * STEP_NS
        # One clock period (0.02 s wall = 0.04 s bag) plus scheduling slack.
        assert abs(now - bag_time) < 0.12e9, (k, (now - bag_time) / 1e9)
    wall = listener.got[-1][1] - listener.got[0][1]
    sim = (listener.got[-1][2] - listener.got[0][2]) / 1e9
    assert abs(sim / wall - 2.0) < 0.3
    assert abs(stats.clock_ticks - 50 * stats.seconds) <= 3


def test_bag_replay_console_script(chatter_bag, tmp_path):
    """``bag_replay BAG --rate 2 --clock`` in its own process; bad bags fail."""
    listener = Listener()
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "lie_registration.ros.replay",
             str(chatter_bag), "--rate", "2", "--clock", "20",
             "--topics", "/chatter", "--wait-for-subscribers", "20"],
            capture_output=True, text=True, timeout=60)
        listener.wait(COUNT, timeout=5)
    finally:
        listener.close()
    assert proc.returncode == 0, proc.stderr
    assert [k for k, _, _ in listener.got] == list(range(COUNT))
    gaps = np.diff([t for _, t, _ in listener.got])
    assert abs(np.median(gaps) - 0.1) < 0.03
    bad = subprocess.run([sys.executable, "-m", "lie_registration.ros.replay",
                          str(tmp_path / "missing")], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 1
    assert bad.stderr.strip().splitlines() == [
        f"bag_replay: error: {tmp_path / 'missing'}: no such bag (expected "
        f"a rosbag2 directory or a .db3 / .mcap file)"]
    topics = subprocess.run([sys.executable, "-m",
                             "lie_registration.ros.replay", str(chatter_bag),
                             "--topics", "/nope"], capture_output=True,
                            text=True, timeout=60)
    assert topics.returncode == 1
    assert "no topic /nope in the bag (topics: /chatter)" in topics.stderr


@pytest.fixture(scope="module")
def demo_bag(tmp_path_factory):
    """Write the demo bag and process it offline (default parameters)."""
    d = tmp_path_factory.mktemp("demo")
    demo_data.write_demo_bag(d / "demo")
    summary = bag.process_bag(d / "demo", d / "offline", progress=False)
    return d / "demo", summary


def _assert_same(online, offline):
    assert [o.stamp_ns for o in online] == [o.stamp_ns for o in offline]
    for on, off in zip(online, offline):
        a, b = on.estimate(), off.estimate
        assert np.allclose(a.matrix(), b.matrix(), rtol=0, atol=1e-9)
        assert np.allclose(a.covariance, b.covariance, rtol=1e-9,
                           atol=1e-15)
        assert on.transform.header.frame_id == off.parent_frame
        assert on.transform.child_frame_id == off.child_frame
        if off.diagnostics:
            for key in ("sigma_hat", "cost_J", "scale", "inliers"):
                assert on.diagnostics[key] == off.diagnostics[key], key


def test_offline_and_online_agree_on_the_demo_bag(demo_bag):
    """Node + replay (with /clock, use_sim_time) == lie-registration bag."""
    path, summary = demo_bag
    cfg = NodeConfig()
    cfg.set("node.worker_queue", 50)        # a busy node drops nothing
    run = replay_through_node(path, cfg, rate=3.0, clock_hz=100.0,
                              use_sim_time=True, expected=summary.pairs)
    assert run.errors == []
    _assert_same(run.outputs, bag.read_outputs(summary.output))
    # The node ran on bag time: its diagnostics are stamped with it.
    first, last = run.replay.first_ns, run.replay.last_ns
    assert run.diagnostic_stamps
    assert all(first - 10 ** 9 <= s <= last + 10 * 10 ** 9
               for s in run.diagnostic_stamps), run.diagnostic_stamps


def test_offline_and_online_agree_in_sequential_mode(tmp_path):
    """A scan sequence: the accumulated poses agree to 1e-9 as well."""
    scene = simulate.urban_scene(4)
    rng = np.random.default_rng(9)
    store = bags.typestore()
    with bags.AtomicBagWriter(tmp_path / "seq", "mcap") as out:
        for k in range(4):
            scan = simulate.lidar_scan(
                scene, simulate.pose(0.02 * k, (k * 1.0, 0.0, 1.8)), rng,
                beams=16, azimuth_steps=450, frame_id="lidar",
                stamp=T0_NS + k * 5 * STEP_NS)
            out.write("/velodyne/points", bags.POINTCLOUD2, scan.stamp + 10,
                      to_pointcloud2(scan, store.types[bags.POINTCLOUD2],
                                     typestore=store))
    cfg = NodeConfig()
    cfg.set("node.mode", "sequential")
    summary = bag.process_bag(tmp_path / "seq", tmp_path / "off", config=cfg,
                              progress=False)
    run = replay_through_node(tmp_path / "seq", cfg, rate=2.0,
                              expected=summary.pairs)
    assert summary.pairs == 4                   # the first is the origin
    _assert_same(run.outputs, bag.read_outputs(summary.output))
    assert run.outputs[-1].transform.header.frame_id == "odom_lidar"
