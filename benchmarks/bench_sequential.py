#!/usr/bin/env python3
"""
The node in sequential mode: 64-beam scans at 10 Hz through DDS.

registration_node runs as a process of its own with ``node.mode:=
sequential`` (every other parameter default: best-effort QoS, the voxel
derived from the first cloud), on Fast DDS on localhost.  This driver
publishes ``points`` (sensor-data QoS, as a LiDAR driver does) every
100 ms: simulated 64-beam scans (``simulate.lidar_scan``, 1152 azimuth
steps, about 65k points, x y z and the six float32 ``cov_*`` fields) of
one street from a car driving 0.5 m and turning 5 mrad a frame; every
message is serialized before the timing, a publication only writes a fresh
header.stamp.  It subscribes to ``registration_node/odom``.

Per run: the frames that got an ``~/odom`` (a frame's odometry has its
stamp; the first frame only starts the chain), the latency of each (its
arrival here minus the start of its publish()), p50 / p95 / max, and the
node's own ``registration_ms`` from /diagnostics.  ``--load N`` runs N
CPU-bound processes meanwhile (node_driver.py's busy loops): the "one more
CPU-bound process" case is ``--load 1``.  Warm-up frames (the node warms
up while the driver waits for the topics to match, then for its first
odom) are published first and not counted.  The node's ``stages_ms``
(rosmsg/session.py) give the budget of each frame: the wait in the worker
queue, decoding, the registration's stages, the outputs, publishing, and
``transport`` the rest of the latency (DDS both ways, the executor).
Prints the tables, writes benchmarks/results/bench_sequential.json and
publishes them to docs/speed.md and benchmarks/RESULTS.md
(harness.report).  The drive is slower than peers.drive_scans' (0.5 m a
frame) so that a hundred frames stay in the street.  Run it through
tools/ros_env.sh (local discovery, a domain of its own).
"""

import os
import sys
import tempfile
import threading
import time

import numpy as np

import harness
from node_driver import (cloud_qos, RosDriver, serialize, start_load,
                         start_process, stop_load, stop_process, with_stamp)

from lie_registration.clouds import simulate

PERIOD = 0.1                    # s: 10 Hz
LOST_AFTER = 1.0                # s without its odom: the frame is lost
WARM_UP_TIMEOUT = 180.0         # s for the node's first odom


def frames(count: int, azimuth_steps: int = 1152, seed: int = 0):
    """Return serialized 64-beam scans along a drive, 0.5 m a frame."""
    scene = simulate.urban_scene(seed)
    rng = np.random.default_rng(seed)
    out, points = [], []
    for k in range(count):
        pose = simulate.pose(0.005 * k, (-6.0 + 0.5 * k, 0.02 * k, 1.8))
        cloud = simulate.lidar_scan(scene, pose, rng, beams=64,
                                    azimuth_steps=azimuth_steps,
                                    frame_id="lidar")
        points.append(len(cloud))
        out.append(serialize(cloud, "lidar"))
    return out, points


class Driver(RosDriver):
    """A publisher of ``points`` and a subscriber of the node's odometry."""

    def __init__(self):
        """Create a context, the node, and an executor thread."""
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import PointCloud2
        super().__init__("bench_sequential_driver")
        self.pub = self.node.create_publisher(PointCloud2, "points",
                                              cloud_qos(False))
        self.lock = threading.Lock()
        self.arrival = {}               # stamp -> arrival of its odom
        self.registration_ms = []
        self.stages = {}                # stamp -> the frame's diagnostics
        self.subs = [
            self.node.create_subscription(
                Odometry, "registration_node/odom", self._on_odom, 50),
            self.node.create_subscription(
                DiagnosticArray, "/diagnostics", self._on_diag, 50)]
        self.spin()

    def _on_odom(self, msg):
        now = time.perf_counter()
        stamp = msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec
        with self.lock:
            self.arrival[stamp] = now

    def _on_diag(self, msg):
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if status.name.startswith("registration_node") and \
                    "registration_ms" in values:
                with self.lock:
                    self.registration_ms.append(
                        float(values["registration_ms"]))
                    self.stages[int(values["source_stamp_ns"])] = values

    def wait_matched(self, timeout=30.0) -> bool:
        """Wait until the node subscribes to points and publishes odom."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.pub.get_subscription_count() and \
                    self.subs[0].get_publisher_count():
                return True
            time.sleep(0.05)
        return False


def run(data, warmup: int, load: int) -> dict:
    """Start a node, stream the frames at 10 Hz, return the figures."""
    log = tempfile.NamedTemporaryFile("w+", prefix="bench_sequential_",
                                      suffix=".log", delete=False)
    hogs = start_load(load)
    node = start_process(["-m", "lie_registration.ros.registration_node",
                          "--ros-args", "-p", "node.mode:=sequential"], log)
    driver = Driver()
    try:
        if not driver.wait_matched():
            raise RuntimeError(f"the node did not come up; see {log.name}")
        base = time.time_ns()
        published = {}
        for k in range(warmup):         # the chain starts, kernels load
            driver.pub.publish(with_stamp(data[k], base + k * 10 ** 8))
            time.sleep(0.5)
        end = time.monotonic() + WARM_UP_TIMEOUT
        while not driver.arrival and time.monotonic() < end:
            time.sleep(0.1)             # compiling kernels: wait for them
        time.sleep(1.0)
        load_before = harness.load_average()
        with driver.lock:
            driver.registration_ms.clear()
            driver.stages.clear()
        t0 = time.perf_counter()
        for k in range(warmup, len(data)):
            delay = t0 + (k - warmup) * PERIOD - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            stamp = base + k * 10 ** 8
            published[stamp] = time.perf_counter()
            driver.pub.publish(with_stamp(data[k], stamp))
        time.sleep(LOST_AFTER + 0.5)
        with driver.lock:
            arrival = dict(driver.arrival)
            reg = list(driver.registration_ms)
            diags = dict(driver.stages)
    finally:
        driver.close()
        stop_process(node)
        stop_load(hogs)
    latency = [1e3 * (arrival[s] - t) for s, t in published.items()
               if s in arrival and arrival[s] - t < LOST_AFTER]
    frames_out = len(latency)
    out = {"load_processes": load, "frames": len(published),
           "frames_with_odom": frames_out,
           "fraction": frames_out / len(published),
           "load_average": [load_before, harness.load_average()],
           "node_log": log.name}
    for name, values in (("latency_ms", latency),
                         ("registration_ms", reg)):
        if values:
            out[name] = _percentiles(values)
    out["stages_ms"] = budget(published, arrival, diags)
    return out


def _percentiles(values) -> dict:
    return {"p50": float(np.percentile(values, 50)),
            "p95": float(np.percentile(values, 95)),
            "max": float(np.max(values))}


def budget(published, arrival, diags) -> dict:
    """
    Return p50 / p95 / max of each stage of the frames that got an odom.

    The node's stages come from its ``stages_ms`` on /diagnostics;
    ``transport`` is the rest of the latency: DDS to the node and back,
    the executor's hand-over (the end-to-end latency minus the node's own
    ``latency_ms``, callback to outputs built).
    """
    stages = {}
    for stamp, t in published.items():
        values = diags.get(stamp)
        if stamp not in arrival or values is None:
            continue
        for item in values.get("stages_ms", "").split():
            name, ms = item.split("=")
            stages.setdefault(name, []).append(float(ms))
        stages.setdefault("transport", []).append(
            1e3 * (arrival[stamp] - t) - float(values["latency_ms"]))
    return {name: _percentiles(v) for name, v in stages.items()}


def budget_table(rows) -> str:
    """Return the stage budget of each run (p50 / p95 in ms)."""
    names = []
    for r in rows:
        names += [n for n in r["stages_ms"] if n not in names]
    lines = ["| stage | " + " | ".join(
        f"{r['load_processes']} extra: p50 / p95 (ms)" for r in rows) + " |",
        "|---|" + "---:|" * len(rows)]
    for name in names:
        cells = [r["stages_ms"].get(name) for r in rows]
        lines.append(f"| {name} | " + " | ".join(
            f"{c['p50']:.1f} / {c['p95']:.1f}" if c else "-"
            for c in cells) + " |")
    return "\n".join(lines)


def table(rows) -> str:
    """Return the Markdown table of the runs."""
    lines = ["| extra CPU-bound processes | frames | with ~/odom | latency "
             "p50 / p95 / max (ms) | register() p50 / p95 (ms) | load |",
             "|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lat, reg = r.get("latency_ms"), r.get("registration_ms")
        lat = (f"{lat['p50']:.0f} / {lat['p95']:.0f} / {lat['max']:.0f}"
               if lat else "-")
        reg = f"{reg['p50']:.0f} / {reg['p95']:.0f}" if reg else "-"
        lines.append(f"| {r['load_processes']} | {r['frames']} | "
                     f"{r['frames_with_odom']} "
                     f"({100 * r['fraction']:.0f} %) | {lat} | {reg} | "
                     f"{r['load_average'][0]:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    """Run the node at 10 Hz without and with extra load; publish."""
    p = harness.arguments(__doc__.splitlines()[1])
    p.add_argument("--frames", type=int, default=100,
                   help="timed frames a run")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--load", type=int, nargs="+", default=[0, 1],
                   help="extra CPU-bound processes, one run each")
    args = p.parse_args(argv)
    if os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE") != "LOCALHOST" or \
            not os.environ.get("ROS_DOMAIN_ID"):
        sys.exit("run through tools/ros_env.sh (local discovery, own domain)")
    count = 30 if args.quick else args.frames
    data, points = frames(args.warmup + count)
    rows = [run(data, args.warmup, load) for load in args.load]
    text = (f"registration_node, `node.mode:=sequential`, 64-beam scans of "
            f"{np.mean(points):,.0f} points at 10 Hz through DDS:\n\n"
            f"{table(rows)}\n\nWhere a frame's time goes (the node's "
            f"``stages_ms`` on /diagnostics; ``transport``: the latency "
            f"outside the node's callback-to-outputs):\n\n"
            f"{budget_table(rows)}\n")
    harness.report("bench_sequential", args, {
        "points_mean": float(np.mean(points)), "period_s": PERIOD,
        "rows": rows}, text, "The node in sequential mode", "speed.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
