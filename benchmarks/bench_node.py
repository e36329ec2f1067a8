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

Clouds: simulated LiDAR scans of one urban scene from a driving vehicle,
serialized before the timing (node_driver.py, the driver's side).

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
import subprocess
import sys
import tempfile
import time

import numpy as np

from node_driver import (cloud_qos, Harness, IN_FLIGHT, Pairs, percentiles,
                         PERIOD, run, SIZES, start_load, start_process,
                         stop_load, stop_process)

from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.registration.correspondence import (
    PAIR_K, SURFACE_SPREAD, surface_covariances)
from lie_registration.registration.pipeline import register
from lie_registration.registration.preprocess import preprocess
from lie_registration.rosmsg.pointcloud2 import from_pointcloud2

CONFIGS = ("default", "shm64", "reliable")
# The node's inputs reliable, keep last 10 (QoS overrides, ros/qos.py).
RELIABLE_INPUTS = [f"qos_overrides./{side}/points.subscription.{policy}:="
                   f"{value}" for side in ("source", "target")
                   for policy, value in (("reliability", "reliable"),
                                         ("depth", "10"))]
MODES = ("10hz", "max", "echo")
NODE_OUTPUTS = ("transform", "pose", "scale")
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
    return {k: percentiles(v) for k, v in stages.items()}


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
                                 cloud_qos(reliable))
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
