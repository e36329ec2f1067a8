#!/usr/bin/env python3
"""
PointCloud2 throughput: lie_registration.rosmsg.pointcloud2 beside a naive reader.

One cloud of 1,000,000 points with x y z and the six cov_* fields, all
float32 (36 bytes a point, 36 MB of message data), as an rclpy and as a
rosbags message.  Throughput is message data bytes per second (GB/s, 10^9);
every number is the median of several runs, the operations interleaved so
machine noise hits all of them alike.

* ``read``: from_pointcloud2, all included (layout checks, decoding, the
  NaN scan, and the covariance check: finite, symmetric, PSD up to float32
  rounding);
* ``decode only`` and ``check_covariances``: the two halves of ``read``;
* ``naive read``: a per-point loop of struct.unpack_from with NaN
  skipping, as sensor_msgs_py's read_points does without numpy, ending in
  the same (N, 3) and (N, 3, 3) arrays (and no validation);
* ``write``: to_pointcloud2, float32 and float64;
* rclpy ``data`` assignment: what the message setter costs for an
  array.array and for bytes (the reason to_pointcloud2 hands it an array).

Prints a table and writes benchmarks/results/bench_pointcloud2.json.
"""

import argparse
import array
import json
import os
import platform
import struct
import time

import numpy as np

from lie_registration.rosmsg import pointcloud2 as pc2
from lie_registration.clouds.cloud import Cloud, covariances_from_upper
from lie_registration.estimation.checks import check_covariances

_CODES = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}


def naive_read(msg, names):
    """Read fields ``names`` point by point with struct.unpack_from."""
    fields = {f.name: f for f in msg.fields}
    fmt, pos = ">" if msg.is_bigendian else "<", 0
    for name in names:
        f = fields[name]
        fmt += "x" * (f.offset - pos) + _CODES[f.datatype] * f.count
        pos = f.offset + struct.calcsize("<" + _CODES[f.datatype]) * f.count
    unpack_from = struct.Struct(fmt).unpack_from
    data = msg.data
    rows = []
    append = rows.append
    isnan = np.isnan
    for v in range(msg.height):
        offset = v * msg.row_step
        for _ in range(msg.width):
            p = unpack_from(data, offset)
            offset += msg.point_step
            if not (isnan(p[0]) or isnan(p[1]) or isnan(p[2])):
                append(p)
    table = np.array(rows, dtype=np.float64).reshape(-1, len(names))
    return table[:, :3], covariances_from_upper(table[:, 3:9])


def _cloud(n, rng):
    points = rng.uniform(-50.0, 50.0, size=(n, 3))
    rot = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    ev = np.exp(rng.uniform(0.0, np.log(30.0), size=(n, 3))) * 1e-4
    return Cloud(points, np.einsum("nij,nj,nkj->nik", rot, ev, rot))


def _timed(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    """Run the benchmark and write its JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--rounds", type=int, default=9,
                        help="timed runs of each fast operation")
    parser.add_argument("--naive-rounds", type=int, default=3,
                        help="timed runs of the naive per-point reader")
    parser.add_argument("--out", default=os.path.join(
        os.path.dirname(os.path.abspath(__file__)), "results",
        "bench_pointcloud2.json"))
    args = parser.parse_args()

    from rosbags.typesys import get_typestore, Stores
    from sensor_msgs.msg import PointCloud2

    rosbags_class = get_typestore(Stores.ROS2_JAZZY).types[
        "sensor_msgs/msg/PointCloud2"]
    cloud = _cloud(args.points, np.random.default_rng(0))
    classes = {"rclpy": PointCloud2, "rosbags": rosbags_class}
    msgs = {k: pc2.to_pointcloud2(cloud, c) for k, c in classes.items()}
    nbytes = len(msgs["rclpy"].data)
    names = ["x", "y", "z", *pc2.COV_FIELDS]
    assert [f.name for f in msgs["rclpy"].fields] == names
    decoded = pc2._read_arrays(msgs["rclpy"])
    points, cov = decoded[0], decoded[1]
    naive_points, naive_cov = naive_read(msgs["rclpy"], names)
    np.testing.assert_array_equal(naive_points, points)
    np.testing.assert_array_equal(naive_cov, cov)
    raw = np.frombuffer(msgs["rclpy"].data, dtype=np.uint8)
    data_array = array.array("B", raw.tobytes())
    data_bytes = raw.tobytes()
    slice_bytes = data_bytes[:1_000_000]

    def assign(value, **kw):
        msg = PointCloud2(**kw)
        msg.data = value

    ops = {}
    for flavour, msg in msgs.items():
        ops[f"read ({flavour})"] = (
            lambda m=msg: pc2.from_pointcloud2(m), nbytes)
    ops["  decode only (rclpy)"] = (
        lambda: pc2._read_arrays(msgs["rclpy"]), nbytes)
    ops["  of which check_covariances"] = (
        lambda: check_covariances(cov, "c"), nbytes)
    for flavour, cls in classes.items():
        ops[f"write float32 ({flavour})"] = (
            lambda c=cls: pc2.to_pointcloud2(cloud, c), nbytes)
    for flavour, cls in classes.items():
        ops[f"write float64 ({flavour}, 72 MB)"] = (
            lambda c=cls: pc2.to_pointcloud2(cloud, c, dtype=np.float64),
            2 * nbytes)
    ops["rclpy msg.data = array.array"] = (
        lambda: assign(data_array), nbytes)
    ops["rclpy msg.data = bytes"] = (lambda: assign(data_bytes), nbytes)
    ops["rclpy PointCloud2(data=array.array)"] = (
        lambda: PointCloud2(data=data_array), nbytes)
    ops["rclpy check_fields=True, data = array"] = (
        lambda: assign(data_array, check_fields=True), nbytes)
    ops["rclpy check_fields=True, data = bytes *"] = (
        lambda: assign(slice_bytes, check_fields=True), len(slice_bytes))

    times = {k: [] for k in ops}
    for fn, _ in ops.values():                            # warm-up
        fn()
    for _ in range(args.rounds):
        for name, (fn, _) in ops.items():
            times[name].append(_timed(fn))
    naive = "naive read (struct.unpack_from loop)"
    times[naive] = [_timed(lambda: naive_read(msgs["rclpy"], names))
                    for _ in range(args.naive_rounds)]
    ops[naive] = (None, nbytes)

    naive_median = float(np.median(times[naive]))
    rows = []
    print(f"{args.points} points, {nbytes / 1e6:.1f} MB of message data "
          f"(x y z + 6 covariance fields, float32)")
    print(f"{'operation':48s} {'median ms':>10s} {'GB/s':>7s} "
          f"{'vs naive':>9s} {'spread':>7s}")
    for name, (_, size) in ops.items():
        med = float(np.median(times[name]))
        spread = (max(times[name]) - min(times[name])) / med
        rate = size / med / 1e9
        # The whole-message reads and writes are compared with the naive
        # reader; the parts and the data assignments are not.
        speedup = (naive_median / med * nbytes / size
                   if name.startswith(("read", "write")) else None)
        rows.append({"operation": name.strip(), "median_s": med,
                     "gb_per_s": rate, "speedup_vs_naive": speedup,
                     "runs": len(times[name]), "bytes": size,
                     "times_s": times[name]})
        vs = "" if speedup is None else f"{speedup:.1f}x"
        print(f"{name:48s} {med * 1e3:10.2f} {rate:7.2f} {vs:>9s} "
              f"{spread:6.0%}")
    print("* timed on 1 MB (the per-byte check is linear in size)")
    result = {
        "benchmark": "bench_pointcloud2", "points": args.points,
        "message_bytes": nbytes, "point_step": msgs["rclpy"].point_step,
        "fields": names, "rounds": args.rounds,
        "naive_rounds": args.naive_rounds, "rows": rows,
        "machine": {"platform": platform.platform(),
                    "processor": platform.processor(),
                    "cpus": os.cpu_count(),
                    "python": platform.python_version(),
                    "numpy": np.__version__},
        "notes": ("GB/s = message bytes / median time; 'spread' = "
                  "(max - min) / median over the runs")}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
