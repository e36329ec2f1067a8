#!/usr/bin/env python3
"""
Node latency and rate: registration_node fed PointCloud2 pairs through DDS.

The node runs as a process of its own (``python -m
lie_registration.ros.registration_node``: default parameters, so pair
mode, sensor-data (best-effort) QoS, worker queue 1), a fresh one per run,
on Fast DDS (rmw_fastrtps_cpp) on localhost.  A driver process publishes
``source/points`` and ``target/points`` (sensor-data QoS, as a LiDAR
driver does) and subscribes to the node's ``~/transform``, ``~/pose``,
``~/scale`` and ``/diagnostics``.

Clouds: simulated LiDAR scans (``simulate.lidar_scan``: x y z and the six
float32 ``cov_*`` fields, 36 bytes a point) of one urban scene from a
vehicle driving 1 m and turning 0.01 rad per frame; pair k is (source scan
k + 1, target scan k), cycling over the frames, with the known relative
pose as ground truth.  Every message is serialized before the timing; a
publication only writes a fresh header.stamp (one for both clouds of a
pair) into the CDR bytes.

DDS set-ups (``--configs``), each run in a driver process of its own
because Fast DDS reads its XML profile once per process:

* ``default``: what ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST gives, i.e.
  rmw_fastrtps's own shared-memory transport (512 KB segments) and UDP;
* ``shm64``: the same plus an XML profile (FASTRTPS_DEFAULT_PROFILES_FILE)
  declaring a shared-memory transport with 64 MB segments (and UDP on
  127.0.0.1 only); no node parameter changes;
* ``reliable``: default transports, reliable QoS on both sides (the node
  with ``RELIABLE_INPUTS``, QoS overrides of its two inputs, its only
  non-default parameters here).

Per size (about 20k and 100k points a cloud) and set-up, three runs:

* ``10hz``: a pair every 100 ms (open loop);
* ``max``: closed loop, two pairs in flight (one in the worker, one
  queued), so the node is never idle and never has to drop: the rate is
  its sustained throughput (not run with ``default``, where lost clouds
  and not the node would set the pace);
* ``echo``: the 10 Hz stream to a trivial subscriber process (this script
  with ``--echo``: rclpy deserializes both clouds, pairs them by stamp and
  answers with a TransformStamped): the DDS transfer and rclpy's share of
  the latency, without registration.

Latency of a pair: the arrival here of the last of its outputs minus the
start of the publish() of its source cloud (so it includes writing both
clouds), p50 / p95 / max over the timed pairs (warm-up pairs left out);
the node's own ``latency_ms`` (callback that completed the pair to the
outputs) and ``registration_ms`` (register() alone) from /diagnostics;
the rate (outputs per second between the first and the last output);
drops: timed pairs without outputs, and the node's counters
(``pairs_dropped_by_worker``, ``clouds_unpaired_dropped``).  An offline
pass (no DDS) splits a pair's work into rclpy deserialization,
from_pointcloud2 and the RegistrationResult.timing stages.

The machine is shared (two cores, other jobs): the load average is stored
with every run, numbers are percentiles over many pairs.  ``--load N``
runs N CPU-bound processes (a Python busy loop each) meanwhile, the
"another CPU-bound process" case.  The first pair after each node start
is reported apart (the node warms up, compiled kernels included, while
the driver waits for the topics to match; its log gives the warm-up
time).  Prints a table
and writes benchmarks/results/bench_node.json.  Run it through
tools/ros_env.sh (local discovery, a domain of its own).
"""

import argparse
import json
import os
import platform
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

import peers

from lie_registration.estimation import so3
from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.registration.correspondence import (
    PAIR_K, SURFACE_SPREAD, surface_covariances)
from lie_registration.registration.pipeline import register
from lie_registration.registration.preprocess import preprocess
from lie_registration.rosmsg.pointcloud2 import from_pointcloud2
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.rosmsg.messages import estimate_from_messages
from lie_registration.estimation.estimate import SimilarityEstimate

# Cloud sizes: (beams, azimuth steps) of the simulated LiDAR.
SIZES = {"20k": (32, 690), "100k": (64, 1730)}
CONFIGS = ("default", "shm64", "reliable")
# The node's inputs reliable, keep last 10 (QoS overrides, ros/qos.py).
RELIABLE_INPUTS = [f"qos_overrides./{side}/points.subscription.{policy}:="
                   f"{value}" for side in ("source", "target")
                   for policy, value in (("reliability", "reliable"),
                                         ("depth", "10"))]
MODES = ("10hz", "max", "echo")
PERIOD = 0.1                    # s, the 10 Hz runs
IN_FLIGHT = 2                   # pairs outstanding in the max-rate runs
LOST_AFTER = 1.0                # s without outputs: the pair counts as lost
NODE_OUTPUTS = ("transform", "pose", "scale")
_STAMP = struct.Struct("<iI")   # header.stamp, after the 4-byte CDR header
SHM_SEGMENT = 64 * 1024 * 1024
SHM_PROFILE = f"""<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large</transport_id>
      <type>SHM</type>
      <segment_size>{SHM_SEGMENT}</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="bench_node_large_shm" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large</transport_id>
        <transport_id>udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
"""


def _percentiles(values):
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


# -- offline split of the work ----------------------------------------------
def offline_breakdown(pairs, rounds=2):
    """Time deserialization, from_pointcloud2 and register()'s stages."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2
    stages = {}

    def add(key, value):
        stages.setdefault(key, []).append(value)

    register(from_pointcloud2(deserialize_message(pairs.source[0],
                                                  PointCloud2)),
             from_pointcloud2(deserialize_message(pairs.target[0],
                                                  PointCloud2)))   # warm-up
    for _ in range(rounds):
        for k in range(len(pairs)):
            t0 = time.perf_counter()
            src = deserialize_message(pairs.source[k], PointCloud2)
            tgt = deserialize_message(pairs.target[k], PointCloud2)
            t1 = time.perf_counter()
            source, target = from_pointcloud2(src), from_pointcloud2(tgt)
            t2 = time.perf_counter()
            result = register(source, target)
            add("deserialize", 1e3 * (t1 - t0))
            add("from_pointcloud2", 1e3 * (t2 - t1))
            for key, value in result.timing.items():
                add(key, 1e3 * value)
            add("outer_iterations", result.outer_iterations)
            # The fixed part of "association": the pair model's surface
            # covariances of both clouds and the target KD-tree.
            used = result.config            # the voxel derived, if so
            voxel = used.preprocess.voxel_size
            down = [preprocess(cl, used, voxel)[0] for cl in (source, target)]
            t0 = time.perf_counter()
            for cl in down:
                surface_covariances(cl.points, voxel, SURFACE_SPREAD, PAIR_K)
            t1 = time.perf_counter()
            NeighbourIndex(down[1].points)
            t2 = time.perf_counter()
            add("association: surface covariances", 1e3 * (t1 - t0))
            add("association: KD-tree build", 1e3 * (t2 - t1))
            add("points after downsampling", len(down[0]))
    return {k: _percentiles(v) for k, v in stages.items()}


# -- the ROS side ----------------------------------------------------------
def _cloud_qos(reliable):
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
                                               _cloud_qos(reliable))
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
           "latency_ms": _percentiles(latency),
           "publish_call_ms": _percentiles(publish_ms),
           "rate_hz": (len(arrivals) - 1) / span if span > 0 else None}
    if t_err:
        out["translation_error_m"] = _percentiles(t_err)
        out["rotation_error_rad"] = _percentiles(r_err)
    if lateness is not None:
        out["publish_lateness_ms"] = _percentiles(lateness)
    if diag:
        mine = diag[warm_diag:]
        out["node_latency_ms"] = _percentiles(
            [float(d["latency_ms"]) for d in mine if "latency_ms" in d])
        out["node_registration_ms"] = _percentiles(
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


def echo_main(reliable):
    """Pair the clouds by stamp and answer each pair with its stamp."""
    import rclpy
    from geometry_msgs.msg import TransformStamped
    from rclpy.executors import ExternalShutdownException
    from sensor_msgs.msg import PointCloud2
    rclpy.init()
    node = rclpy.create_node("echo_node")
    pub = node.create_publisher(TransformStamped, "~/transform", 10)
    seen = [set(), set()]

    def on_cloud(index, msg):
        stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        seen[index].add(stamp)
        if stamp in seen[1 - index]:
            seen[0].discard(stamp)
            seen[1].discard(stamp)
            out = TransformStamped()
            out.header = msg.header
            pub.publish(out)

    for i, topic in enumerate(("source/points", "target/points")):
        node.create_subscription(PointCloud2, topic,
                                 lambda m, i=i: on_cloud(i, m),
                                 _cloud_qos(reliable))
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def measure(harness, pairs, mode, args):
    """Run one mode against a fresh node (or echo) process."""
    reliable = args.child == "reliable"
    log = tempfile.TemporaryFile(mode="w+")
    if mode == "echo":
        proc = start_process([os.path.abspath(__file__), "--echo"]
                             + (["--reliable"] if reliable else []), log)
        harness.listen("/echo_node", ("transform",), diagnostics=False)
    else:
        extra = ["--ros-args"] + [a for p in RELIABLE_INPUTS
                                  for a in ("-p", p)] if reliable else []
        proc = start_process(["-m", "lie_registration.ros.registration_node"]
                             + extra, log)
        harness.listen("/registration_node", NODE_OUTPUTS, diagnostics=True)
    try:
        if not harness.wait_matched():
            raise RuntimeError(f"{mode}: topics not matched in time")
        load = os.getloadavg()[0]
        out = run(harness, pairs, timed_pairs=args.pairs, warmup=args.warmup,
                  paced=mode != "max")
        out["load_average"] = [load, os.getloadavg()[0]]
    finally:
        code = stop_process(proc)
        log.seek(0)
        lines = log.read().splitlines()
        log.close()
        if code:
            print("\n".join(lines[-20:]), file=sys.stderr)
    out["process_exit"] = code
    out["process_log_tail"] = [ln for ln in lines if "ready" not in ln][-5:]
    warm = [ln.split("warmed up in ")[1].split(" s")[0] for ln in lines
            if "warmed up in " in ln]
    if warm:
        out["node_warm_up_s"] = float(warm[0])
    return out


def child_main(args):
    """Run every size and mode under one DDS set-up; write a part file."""
    harness = Harness(reliable=args.child == "reliable")
    part = {}
    try:
        for size in args.sizes:
            pairs = Pairs(*SIZES[size], args.frames)
            part[size] = {}
            for mode in args.modes:
                if args.child == "default" and mode == "max":
                    # Bound by cloud losses, not by the node: every lost
                    # pair stalls the closed loop for LOST_AFTER.
                    continue
                print(f"  {args.child} {size} {mode}", flush=True)
                part[size][mode] = measure(harness, pairs, mode, args)
    finally:
        harness.close()
    with open(args.part, "w") as f:
        json.dump(part, f)


# -- report ----------------------------------------------------------------
def _f(stats, key="p50", digits=1):
    return f"{stats[key]:.{digits}f}" if stats and stats.get("n") else "-"


def print_table(rows, configs, modes):
    """Print the DDS runs and the offline split."""
    head = (f"{'cloud':>5s} {'dds':>8s} {'mode':>4s} {'pairs':>5s} "
            f"{'out':>4s} {'rate':>5s} {'p50':>6s} {'p95':>6s} {'max':>6s} "
            f"{'node50':>6s} {'node95':>6s} {'reg50':>6s} {'wdrop':>5s} "
            f"{'unpair':>6s} {'t_err':>6s} {'first':>6s} {'warm':>5s}")
    print("latency in ms (end to end, node's latency_ms, registration_ms); "
          "first: the first pair after the node started (ms), warm: the "
          "node's warm-up (s)")
    print(head)
    for r in rows:
        for config in configs:
            for mode in modes:
                m = r["runs"].get(config, {}).get(mode)
                if m is None:
                    continue
                cnt = m.get("node_counters_timed", {})
                rate = f"{m['rate_hz']:.2f}" if m["rate_hz"] else "-"
                print(f"{r['size']:>5s} {config:>8s} {mode:>4s} "
                      f"{m['pairs_published']:5d} {m['outputs_received']:4d} "
                      f"{rate:>5s} {_f(m['latency_ms']):>6s} "
                      f"{_f(m['latency_ms'], 'p95'):>6s} "
                      f"{_f(m['latency_ms'], 'max'):>6s} "
                      f"{_f(m.get('node_latency_ms')):>6s} "
                      f"{_f(m.get('node_latency_ms'), 'p95'):>6s} "
                      f"{_f(m.get('node_registration_ms')):>6s} "
                      f"{cnt.get('pairs_dropped_by_worker', '-')!s:>5s} "
                      f"{cnt.get('clouds_unpaired_dropped', '-')!s:>6s} "
                      f"{_f(m.get('translation_error_m'), 'p50', 3):>6s} "
                      f"{m.get('first_pair_latency_ms', float('nan')):6.0f} "
                      f"{m.get('node_warm_up_s', float('nan')):5.2f}")
    print()
    print("offline, one pair at a time in one process (median / p95 ms):")
    for r in rows:
        print(f"  {r['size']}: {r['points_mean']:.0f} points, "
              f"{r['message_bytes'] / 1e6:.2f} MB a cloud")
        for key, v in r["offline"].items():
            print(f"    {key:34s} {v['p50']:8.1f} {v['p95']:8.1f}")


def main():
    """Run the benchmark and write its JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--sizes", nargs="+", default=list(SIZES),
                        choices=list(SIZES))
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS),
                        choices=CONFIGS)
    parser.add_argument("--modes", nargs="+", default=list(MODES),
                        choices=MODES)
    parser.add_argument("--pairs", type=int, default=150,
                        help="timed pairs per run")
    parser.add_argument("--warmup", type=int, default=5,
                        help="pairs before the timing (not counted)")
    parser.add_argument("--frames", type=int, default=12,
                        help="distinct scans (frames - 1 distinct pairs)")
    parser.add_argument("--load", type=int, default=0,
                        help="CPU-bound processes to run meanwhile (each a "
                        "busy loop; they stop themselves after an hour)")
    parser.add_argument("--out", default=os.path.join(
        os.path.dirname(os.path.abspath(__file__)), "results",
        "bench_node.json"))
    parser.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--reliable", action="store_true",
                        help=argparse.SUPPRESS)
    parser.add_argument("--child", choices=CONFIGS, help=argparse.SUPPRESS)
    parser.add_argument("--part", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE") != "LOCALHOST" or \
            not os.environ.get("ROS_DOMAIN_ID"):
        sys.exit("run through tools/ros_env.sh (local discovery, own domain)")
    if args.echo:
        return echo_main(args.reliable)
    if args.child:
        return child_main(args)
    tmp = tempfile.mkdtemp(prefix="bench_node_")
    rows = []
    hogs = start_load(args.load)
    try:
        profile = os.path.join(tmp, "fastdds_large_shm.xml")
        with open(profile, "w") as f:
            f.write(SHM_PROFILE)
        for size in args.sizes:
            print(f"{size}: simulating and timing offline", flush=True)
            pairs = Pairs(*SIZES[size], args.frames)
            rows.append({"size": size, "beams": SIZES[size][0],
                         "azimuth_steps": SIZES[size][1],
                         "points_mean": float(np.mean(pairs.points)),
                         "message_bytes": pairs.bytes,
                         "offline": offline_breakdown(pairs), "runs": {}})
        for config in args.configs:
            env = dict(os.environ)
            if config == "shm64":
                env["FASTRTPS_DEFAULT_PROFILES_FILE"] = profile
            part = os.path.join(tmp, f"{config}.json")
            cmd = [sys.executable, os.path.abspath(__file__), "--child",
                   config, "--part", part, "--pairs", str(args.pairs),
                   "--warmup", str(args.warmup), "--frames", str(args.frames),
                   "--sizes", *args.sizes, "--modes", *args.modes]
            subprocess.run(cmd, env=env, check=True)
            with open(part) as f:
                result = json.load(f)
            for row in rows:
                row["runs"][config] = result[row["size"]]
    finally:
        stop_load(hogs)
        shutil.rmtree(tmp, ignore_errors=True)
    print()
    if args.load:
        print(f"with {args.load} CPU-bound process(es) running (a Python "
              f"busy loop each) on the {os.cpu_count()}-core machine")
    print_table(rows, args.configs, args.modes)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"benchmark": "node", "machine": platform.platform(),
                   "cpus": os.cpu_count(),
                   "rmw": os.environ.get("RMW_IMPLEMENTATION",
                                         "rmw_fastrtps_cpp (default)"),
                   "node_parameters": "defaults (reliable set-up: "
                                      + " ".join(RELIABLE_INPUTS) + ")",
                   "period_s": PERIOD, "in_flight_max_mode": IN_FLIGHT,
                   "load_processes": args.load,
                   "load_description": "each a Python busy loop "
                                       "(while True: pass), started before "
                                       "the first run, stopped after the "
                                       "last",
                   "warmup_pairs": args.warmup, "timed_pairs": args.pairs,
                   "shm_profile": SHM_PROFILE, "rows": rows}, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
