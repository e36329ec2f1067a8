"""
The ROS side of the node benchmarks: clouds, the driver node, processes.

Clouds: simulated LiDAR scans (``simulate.lidar_scan``: x y z and the six
float32 ``cov_*`` fields, 36 bytes a point) of one urban scene from a
vehicle driving 1 m and turning 0.01 rad per frame; pair k is (source scan
k + 1, target scan k), cycling over the frames, with the known relative
pose as ground truth.  Every message is serialized before the timing; a
publication only writes a fresh header.stamp (one for both clouds of a
pair) into the CDR bytes.  ``run`` publishes the pairs open loop (a pair
every PERIOD) or closed loop (IN_FLIGHT outstanding) and sums up what
came back (bench_node.py's docstring defines every figure).
"""

import os
import signal
import struct
import subprocess
import sys
import threading
import time

import numpy as np

import peers

from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.rosmsg.messages import estimate_from_messages
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2

# Cloud sizes: (beams, azimuth steps) of the simulated LiDAR.

SIZES = {"20k": (32, 690), "100k": (64, 1730)}
PERIOD = 0.1                    # s, the 10 Hz runs
IN_FLIGHT = 2                   # pairs outstanding in the max-rate runs
LOST_AFTER = 1.0                # s without outputs: the pair counts as lost
_STAMP = struct.Struct("<iI")   # header.stamp, after the 4-byte CDR header


def percentiles(values):
    """Return n, p50, p95, max and mean of the values ({"n": 0} if none)."""
    values = np.asarray(values, dtype=float)
    if not len(values):
        return {"n": 0}
    return {"n": int(len(values)), "p50": float(np.percentile(values, 50)),
            "p95": float(np.percentile(values, 95)),
            "max": float(values.max()), "mean": float(values.mean())}


# -- data ------------------------------------------------------------------
def serialize(cloud, frame_id):
    """Return the CDR bytes of the cloud as a float32 PointCloud2."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import PointCloud2
    cloud.frame_id = frame_id
    raw = serialize_message(to_pointcloud2(cloud, PointCloud2))
    if raw[:2] != b"\x00\x01":
        raise RuntimeError("expected little-endian CDR")
    return raw


def with_stamp(raw, stamp_ns):
    """Return serialized bytes with header.stamp replaced."""
    sec, nsec = divmod(stamp_ns, 10 ** 9)
    return raw[:4] + _STAMP.pack(sec, nsec) + raw[12:]


class Pairs:
    """The serialized pairs (source k + 1, target k) and their truths."""

    def __init__(self, beams, azimuth_steps, frames):
        """Simulate the frames and serialize them."""
        clouds, poses = peers.drive_scans(frames, beams=beams,
                                          azimuth_steps=azimuth_steps)
        self.points = [len(c) for c in clouds]
        self.source = [serialize(c, "lidar") for c in clouds[1:]]
        self.target = [serialize(c, "lidar_previous") for c in clouds[:-1]]
        self.truth = []
        for k in range(frames - 1):
            rel = np.linalg.inv(poses[k]) @ poses[k + 1]
            self.truth.append(SimilarityEstimate(rotation=rel[:3, :3],
                                                 translation=rel[:3, 3]))
        self.bytes = len(self.source[0])

    def __len__(self):
        return len(self.source)


# -- the ROS side ----------------------------------------------------------
def cloud_qos(reliable):
    """Return the clouds' QoS: sensor data, or reliable keep-last 10."""
    from rclpy.qos import (qos_profile_sensor_data, QoSProfile,
                           ReliabilityPolicy)
    if reliable:
        return QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    return qos_profile_sensor_data


class RosDriver:
    """A node in an rclpy context of its own (the benchmark's side)."""

    def __init__(self, name):
        """Create the context and the node; ``spin`` starts it."""
        import rclpy
        from rclpy.signals import SignalHandlerOptions
        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)

    def spin(self):
        """Spin the node in an executor thread."""
        from rclpy.executors import SingleThreadedExecutor
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin,
                                       daemon=True)
        self.thread.start()

    def close(self):
        """Stop and join the executor, then shut the context down."""
        self.executor.shutdown()
        self.thread.join()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


class Harness(RosDriver):
    """Publishers and output subscribers in an rclpy context of their own."""

    def __init__(self, reliable=False):
        """Create the context, node, publishers and an executor thread."""
        from sensor_msgs.msg import PointCloud2
        super().__init__("bench_node_driver")
        self.pub = [self.node.create_publisher(PointCloud2, topic,
                                               cloud_qos(reliable))
                    for topic in ("source/points", "target/points")]
        self.subs = []
        self.cond = threading.Condition()
        self.spin()

    def listen(self, prefix, outputs, diagnostics):
        """Subscribe to ``prefix/<output>`` (and /diagnostics); reset."""
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import (PoseWithCovarianceStamped,
                                       TransformStamped, Vector3Stamped)
        types = {"transform": TransformStamped,
                 "pose": PoseWithCovarianceStamped, "scale": Vector3Stamped}
        for sub in self.subs:
            self.node.destroy_subscription(sub)
        with self.cond:
            self.outputs = outputs
            self.arrivals = {}      # stamp -> outputs seen so far
            self.done = {}          # stamp -> arrival of its last output
            self.estimates = {}     # stamp -> TransformStamped
            self.diag = []
            self.keep_estimates = diagnostics
        self.subs = [self.node.create_subscription(
            types[name], f"{prefix}/{name}",
            lambda msg, name=name: self._on_output(name, msg), 50)
            for name in outputs]
        if diagnostics:
            self.subs.append(self.node.create_subscription(
                DiagnosticArray, "/diagnostics", self._on_diag, 50))

    def _on_output(self, name, msg):
        now = time.perf_counter()
        stamp = msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec
        with self.cond:
            seen = self.arrivals[stamp] = self.arrivals.get(stamp, 0) + 1
            if name == "transform" and self.keep_estimates:
                self.estimates[stamp] = msg
            if seen == len(self.outputs):
                self.done[stamp] = now
                self.cond.notify_all()

    def _on_diag(self, msg):
        for status in msg.status:
            if status.name.startswith("registration_node"):
                with self.cond:
                    self.diag.append({kv.key: kv.value
                                      for kv in status.values})

    def wait_matched(self, timeout=20.0):
        """Wait until the clouds and every output topic are matched."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(p.get_subscription_count() for p in self.pub) and all(
                    s.get_publisher_count() for s in self.subs):
                return True
            time.sleep(0.05)
        return False

    def publish(self, pairs, k, stamp_ns):
        """Publish pair k with the given stamp; return (start, end) times."""
        source = with_stamp(pairs.source[k % len(pairs)], stamp_ns)
        target = with_stamp(pairs.target[k % len(pairs)], stamp_ns)
        start = time.perf_counter()
        self.pub[0].publish(source)
        self.pub[1].publish(target)
        return start, time.perf_counter()


def start_process(argv, log):
    """Start a ROS process (node or echo) in a process group of its own."""
    return subprocess.Popen([sys.executable] + argv,
                            stdin=subprocess.DEVNULL, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)


def stop_process(proc):
    """Send SIGINT; SIGKILL its process group if it does not stop."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
    return proc.returncode


HOG = "import time\nend = time.time() + 3600\nwhile time.time() < end:\n" \
      "    pass\n"


def start_load(count):
    """Start ``count`` CPU-bound processes (bounded: one hour at most)."""
    return [subprocess.Popen([sys.executable, "-c", HOG],
                             stdin=subprocess.DEVNULL,
                             stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
            for _ in range(count)]


def stop_load(hogs):
    """Stop the processes start_load started (by their pid)."""
    for proc in hogs:
        proc.terminate()
    for proc in hogs:
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def _outstanding(harness, published):
    now = time.perf_counter()
    return sum(1 for s, (t0, _) in published.items()
               if s not in harness.done and now - t0 < LOST_AFTER)


def run(harness, pairs, *, timed_pairs, warmup, paced):
    """
    Publish warm-up and timed pairs; return the measurements.

    ``paced``: a pair every PERIOD (open loop); else closed loop with
    IN_FLIGHT pairs outstanding.
    """
    published = {}                  # stamp -> (start, end) of publish()
    timed = []                      # (stamp, pair index)
    lateness = []
    base = time.time_ns()
    t_start = time.perf_counter()
    warm_diag = 0
    for k in range(warmup + timed_pairs):
        if k == warmup:             # let the warm-up drain
            with harness.cond:
                harness.cond.wait_for(lambda: _outstanding(
                    harness, published) == 0, 2 * LOST_AFTER)
            time.sleep(0.2)
            warm_diag = len(harness.diag)
            t_start = time.perf_counter() - warmup * PERIOD
        if paced:
            delay = t_start + k * PERIOD - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            if k >= warmup:
                lateness.append(1e3 * max(0.0, -delay))
        else:
            with harness.cond:
                harness.cond.wait_for(lambda: _outstanding(
                    harness, published) < IN_FLIGHT, LOST_AFTER)
        stamp = base + k * int(PERIOD * 1e9)
        published[stamp] = harness.publish(pairs, k, stamp)
        if k >= warmup:
            timed.append((stamp, k))
    with harness.cond:
        harness.cond.wait_for(lambda: all(s in harness.done
                                          for s, _ in timed), LOST_AFTER)
    time.sleep(0.3)                 # the last diagnostics
    with harness.cond:
        done = dict(harness.done)
        estimates = dict(harness.estimates)
        diag = list(harness.diag)
    out = _summary(pairs, published, timed, done, estimates, diag,
                   warm_diag, lateness if paced else None)
    first = base                    # the first pair after the node started
    if first in done:
        out["first_pair_latency_ms"] = 1e3 * (done[first]
                                              - published[first][0])
    return out


def _summary(pairs, published, timed, done, estimates, diag, warm_diag,
             lateness):
    latency, publish_ms, arrivals, t_err, r_err = [], [], [], [], []
    for stamp, k in timed:
        t0, t1 = published[stamp]
        publish_ms.append(1e3 * (t1 - t0))
        if stamp in done:
            latency.append(1e3 * (done[stamp] - t0))
            arrivals.append(done[stamp])
        if stamp in estimates:
            est = estimate_from_messages(estimates[stamp])
            truth = pairs.truth[k % len(pairs)]
            t_err.append(float(np.linalg.norm(est.translation
                                              - truth.translation)))
            r_err.append(float(so3.angle(est.rotation @ truth.rotation.T)))
    arrivals.sort()
    span = arrivals[-1] - arrivals[0] if len(arrivals) > 1 else 0.0
    out = {"pairs_published": len(timed), "outputs_received": len(latency),
           "pairs_without_outputs": len(timed) - len(latency),
           "latency_ms": percentiles(latency),
           "publish_call_ms": percentiles(publish_ms),
           "rate_hz": (len(arrivals) - 1) / span if span > 0 else None}
    if t_err:
        out["translation_error_m"] = percentiles(t_err)
        out["rotation_error_rad"] = percentiles(r_err)
    if lateness is not None:
        out["publish_lateness_ms"] = percentiles(lateness)
    if diag:
        mine = diag[warm_diag:]
        out["node_latency_ms"] = percentiles(
            [float(d["latency_ms"]) for d in mine if "latency_ms" in d])
        out["node_registration_ms"] = percentiles(
            [float(d["registration_ms"]) for d in mine
             if "registration_ms" in d])
        before = diag[warm_diag - 1] if warm_diag else {}
        out["node_counters_timed"] = {
            key: int(diag[-1].get(key, 0)) - int(before.get(key, 0))
            for key in ("pairs_registered", "pairs_failed",
                        "pairs_dropped_by_worker", "clouds_unpaired_dropped")}
        out["node_errors"] = sorted({d["error"] for d in mine
                                     if "error" in d})[:5]
    return out
