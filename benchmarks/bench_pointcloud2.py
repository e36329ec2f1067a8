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

"spread" is (max - min) / median over the runs.  Run through
tools/ros_env.sh (it imports rclpy's message classes).
"""

import array
import struct

import numpy as np

import harness
from lie_registration.rosmsg import pointcloud2 as pc2
from lie_registration.rosmsg import pointcloud2_write as pc2_write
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


def main() -> None:
    """Run the benchmark, print and publish the table, write the JSON."""
    parser = harness.arguments(__doc__.splitlines()[1], repeats=9)
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--naive-repeats", type=int, default=3,
                        help="timed runs of the naive per-point reader")
    args = parser.parse_args()
    if args.quick:
        args.points, args.repeats, args.naive_repeats = 100_000, 2, 1

    from rosbags.typesys import get_typestore, Stores
    from sensor_msgs.msg import PointCloud2

    rosbags_class = get_typestore(Stores.ROS2_JAZZY).types[
        "sensor_msgs/msg/PointCloud2"]
    cloud = _cloud(args.points, np.random.default_rng(0))
    classes = {"rclpy": PointCloud2, "rosbags": rosbags_class}
    msgs = {k: pc2_write.to_pointcloud2(cloud, c) for k, c in classes.items()}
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
            lambda c=cls: pc2_write.to_pointcloud2(cloud, c), nbytes)
    for flavour, cls in classes.items():
        ops[f"write float64 ({flavour})"] = (
            lambda c=cls: pc2_write.to_pointcloud2(cloud, c, dtype=np.float64),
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

    times = harness.compare({k: fn for k, (fn, _) in ops.items()},
                            args.repeats)
    naive = "naive read (struct.unpack_from loop)"
    times.update(harness.compare(
        {naive: lambda: naive_read(msgs["rclpy"], names)},
        args.naive_repeats, warmup=0))
    ops[naive] = (None, nbytes)

    rows = []
    for name, (_, size) in ops.items():
        t = times[name]
        # The whole-message reads and writes are compared with the naive
        # reader; the parts and the data assignments are not.
        speedup = (times[naive].median / t.median * nbytes / size
                   if name.startswith(("read", "write")) else None)
        rows.append({"operation": name.strip(), "median_s": t.median,
                     "gb_per_s": size / t.median / 1e9,
                     "speedup_vs_naive": speedup, "runs": len(t.wall),
                     "bytes": size, "times_s": t.wall,
                     "spread": (max(t.wall) - min(t.wall)) / t.median})
    cells = [{"operation": r["operation"].replace("*", "\\*"),
              "MB": f"{r['bytes'] / 1e6:.1f}",
              "ms": f"{1e3 * r['median_s']:.2f}",
              "rate": f"{r['gb_per_s']:.2f}",
              "vs": "" if r["speedup_vs_naive"] is None else
              f"{r['speedup_vs_naive']:.1f}x", "spread": f"{r['spread']:.0%}"}
             for r in rows]
    text = (f"One cloud of {args.points} points, {nbytes / 1e6:.1f} MB of "
            f"message data (x y z + 6 covariance fields, float32); medians "
            f"of {args.repeats} interleaved runs ({args.naive_repeats} of "
            f"the naive reader).\n\n"
            + harness.markdown_table(
                cells, ["operation", "MB", "ms", "rate", "vs", "spread"],
                ["operation", "data (MB)", "median (ms)", "GB/s",
                 "vs naive", "spread"])
            + "\n\n\\* timed on 1 MB (the per-byte check is linear in size)")
    harness.report("bench_pointcloud2", args, {
        "points": args.points, "message_bytes": nbytes,
        "point_step": msgs["rclpy"].point_step, "fields": names,
        "numpy": np.__version__, "rows": rows}, text,
        heading="PointCloud2 throughput", docs="clouds.md")


if __name__ == "__main__":
    main()
