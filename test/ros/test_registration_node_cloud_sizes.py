"""
Inputs of every size arrive: growing and shrinking, between processes.

A LiDAR's scans and a stereo camera's disparity images change size from
frame to frame.  Each node runs as a process of its own (``python -m``, as
``ros2 run`` starts it) and this process publishes to it through DDS with
the loopback profile conftest sets (shared memory with 16 MB segments):
sizes growing by 1 %, by 10 %, doubling, shrinking to a quarter and
jumping up by 9x, across rmw_fastrtps's default 512 KB segment.  Every
input must arrive and give its output: registration_node counts every
cloud on both inputs and registers every pair; disparity_node turns every
image into its cloud with the points the ROS-free conversion gives.

A best-effort sample published while the subscriber has not yet matched
the publisher (``get_subscription_count`` counts the publisher's side of
the match only) is lost by DDS whatever its size, so each test first
sends a message of the first size until one arrives (``prime``) and
counts from there.
"""

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytestmark = pytest.mark.ros
rclpy = pytest.importorskip("rclpy")

# Azimuth steps of the 16-beam scans (0.9 * 16 * steps points, 36 bytes
# each): +1 %, +10 %, 2x, /4, 9x, 2x (1.4 MB), /4.
AZIMUTHS = (300, 303, 333, 666, 150, 1332, 2664, 600)
# Disparity images (width, height): +0.6 %, +10 %, 2x, /8, 32x (1.2 MB),
# /4, 8x (2.4 MB).
IMAGES = ((160, 120), (161, 120), (176, 120), (352, 120), (80, 60),
          (640, 480), (320, 240), (1280, 480))


class NodeProcess:
    """A node in a process of its own, with this process's DDS settings."""

    def __init__(self, module: str, args=()):
        """Start ``python -m lie_registration.ros.<module> --ros-args ...``."""
        self.proc = subprocess.Popen(
            [sys.executable, "-m", f"lie_registration.ros.{module}",
             "--ros-args"] + list(args),
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env=dict(os.environ, RCUTILS_COLORIZED_OUTPUT="0"))

    def stop(self) -> str:
        """Stop it as launch does (SIGINT); return what it printed."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            out, _ = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        return out


@pytest.fixture
def ros():
    """Return (context, helper node, received); spin until the test ends."""
    from rclpy.executors import SingleThreadedExecutor
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    helper = rclpy.create_node("sizes_helper", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(helper)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield ctx, helper
    executor.shutdown()
    helper.destroy_node()
    ctx.try_shutdown()
    thread.join(timeout=10)


def wait(predicate, timeout: float, what: str, node=None) -> None:
    """Wait for ``predicate``; fail naming ``what`` (and the node's log)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        if node is not None and node.proc.poll() is not None:
            break
        time.sleep(0.05)
    log = node.stop()[-3000:] if node is not None else ""
    raise AssertionError(f"{what} (within {timeout:g} s)\n{log}")


def prime(publish, arrived, what: str, node) -> None:
    """Publish until ``arrived()``: both sides of the DDS match are up."""
    end = time.monotonic() + 60
    while time.monotonic() < end and node.proc.poll() is None:
        publish()
        for _ in range(20):
            if arrived():
                time.sleep(1.5)             # the next steady status
                return
            time.sleep(0.1)
    wait(arrived, 0, f"{what}: no message arrived", node)


def sizes_of(counts) -> list:
    """Return the relative size steps of a sequence (for failure texts)."""
    return [round(b / a, 3) for a, b in zip(counts, counts[1:])]


def test_registration_node_receives_clouds_that_grow_and_shrink(ros):
    """Pair mode: every cloud on both inputs arrives, every pair registers."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import TransformStamped
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    from lie_registration.clouds import simulate
    from lie_registration.rosmsg import messages
    from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
    from lie_registration.rosmsg.status import STATUS_NAME

    ctx, helper = ros
    pairs = []
    for k, steps in enumerate(AZIMUTHS):
        src, tgt, _ = simulate.lidar_pair(k, beams=16, azimuth_steps=steps)
        stamp = (100 + k) * 10 ** 9
        src.stamp = tgt.stamp = stamp
        pairs.append((stamp, to_pointcloud2(src, PointCloud2),
                      to_pointcloud2(tgt, PointCloud2)))
    primer = [to_pointcloud2(c, PointCloud2) for c in simulate.lidar_pair(
        99, beams=16, azimuth_steps=AZIMUTHS[0])[:2]]
    for msg in primer:
        msg.header.stamp.sec = 99
    counts = [len(p[1].data) for p in pairs]
    assert max(counts) > 2 ** 20 > min(counts) * 4   # across 512 KB
    status, stamps = {}, []
    helper.create_subscription(
        DiagnosticArray, "/diagnostics",
        lambda m: status.update(messages.status_values(m))
        if m.status[0].name == STATUS_NAME else None, 10)
    helper.create_subscription(
        TransformStamped, "/registration_node/transform",
        lambda m: stamps.append(m.header.stamp.sec * 10 ** 9
                                + m.header.stamp.nanosec), 20)
    pubs = [helper.create_publisher(PointCloud2, topic,
                                    qos_profile_sensor_data)
            for topic in ("/source/points", "/target/points")]
    node = NodeProcess("registration_node", [
        "-p", f"node.worker_queue:={len(pairs)}"])
    try:
        wait(lambda: all(p.get_subscription_count() for p in pubs), 60,
             "registration_node never subscribed", node)
        prime(lambda: [pub.publish(m) for pub, m in zip(pubs, primer)],
              lambda: int(status.get("clouds_received", 0)) >= 2,
              "registration_node", node)
        before = dict(status)
        expected = int(before["clouds_received"]) + 2 * len(pairs)
        for stamp, src, tgt in pairs:
            pubs[0].publish(src)
            pubs[1].publish(tgt)
            time.sleep(0.3)
        wait(lambda: status.get("clouds_received") == str(expected),
             60, f"clouds received {status.get('clouds_received')} of "
             f"{expected}, sizes {counts} (steps {sizes_of(counts)})", node)
        wait(lambda: len(mine(stamps)) == len(pairs), 120,
             f"pairs registered: {status}", node)
    finally:
        log = node.stop()
    assert sorted(mine(stamps)) == [p[0] for p in pairs], log[-2000:]
    for counter in ("pairs_failed", "clouds_unpaired_dropped"):
        assert status[counter] == before[counter], (counter, status)


def mine(stamps) -> list:
    """Return the transforms' stamps of the test's pairs (not the primer's)."""
    return [s for s in stamps if s >= 100 * 10 ** 9]


def disparity_messages(width: int, height: int, stamp_ns: int):
    """Return (DisparityImage, CameraInfo) of a wall 3-6 m ahead."""
    from sensor_msgs.msg import CameraInfo
    from stereo_msgs.msg import DisparityImage

    f, baseline = 0.8 * width, 0.12
    v, u = np.mgrid[0:height, 0:width].astype(float)
    depth = 3.0 + 3.0 * u / width + 0.3 * np.sin(v / 7.0)
    disp = (f * baseline / depth).astype("<f4")
    disp[::5, ::7] = np.nan                      # holes, dropped
    msg = DisparityImage()
    msg.header.frame_id = "left_optical"
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10 ** 9)
    msg.image.height, msg.image.width = height, width
    msg.image.encoding, msg.image.step = "32FC1", 4 * width
    msg.image.data = disp.tobytes()
    msg.f, msg.t = f, baseline
    msg.min_disparity, msg.max_disparity = 0.5, 1000.0
    info = CameraInfo()
    info.height, info.width = height, width
    info.p = [f, 0.0, width / 2.0, 0.0, 0.0, f, height / 2.0, 0.0,
              0.0, 0.0, 1.0, 0.0]
    return msg, info


def test_disparity_node_converts_images_that_grow_and_shrink(ros):
    """Every disparity image arrives and becomes its cloud, in order."""
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, PointCloud2
    from stereo_msgs.msg import DisparityImage

    from lie_registration.rosmsg.disparity import (DisparityConfig,
                                                   disparity_to_cloud)

    ctx, helper = ros
    frames = [disparity_messages(w, h, (200 + k) * 10 ** 9)
              for k, (w, h) in enumerate(IMAGES)]
    counts = [len(m.image.data) for m, _ in frames]
    assert max(counts) > 2 ** 21 > min(counts) * 64
    config = DisparityConfig()
    config.stride = 2
    expected = [len(disparity_to_cloud(m, i, config)[0]) for m, i in frames]
    clouds = []
    helper.create_subscription(
        PointCloud2, "/points",
        lambda m: clouds.append((m.header.stamp.sec, m.width)), 20)
    pub_d = helper.create_publisher(DisparityImage, "/disparity",
                                    qos_profile_sensor_data)
    pub_i = helper.create_publisher(CameraInfo, "/camera_info",
                                    qos_profile_sensor_data)
    node = NodeProcess("disparity_node", ["-p", "stride:=2"])
    try:
        wait(lambda: pub_d.get_subscription_count()
             and pub_i.get_subscription_count(), 60,
             "disparity_node never subscribed", node)
        wait(lambda: helper.count_publishers("/points") > 0, 30,
             "disparity_node never advertised points", node)
        primer = disparity_messages(*IMAGES[0], 199 * 10 ** 9)

        def send(msg, info):
            pub_i.publish(info)
            time.sleep(0.1)                 # the image's camera_info first
            pub_d.publish(msg)
        prime(lambda: send(*primer), lambda: clouds, "disparity_node", node)
        del clouds[:]
        for k, (msg, info) in enumerate(frames):
            send(msg, info)
            wait(lambda: len(clouds) > k, 30,
                 f"image {k} ({IMAGES[k]}, {counts[k]} bytes, after "
                 f"{IMAGES[k - 1] if k else 'none'}) never became a cloud",
                 node)
    finally:
        log = node.stop()
    assert clouds == [(200 + k, n) for k, n in enumerate(expected)], log
