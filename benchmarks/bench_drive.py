#!/usr/bin/env python3
"""
How fast the ray-cast drive simulator makes scans (clouds/drive.py).

Builds the default town (streets.street_world) and times, in one process:
the world (meshes) and its first cast (Open3D builds the BVH), then
``--frames`` frames of each sensor (VLP-16 at 1800 steps, HDL-64 at 1024
and 2048 steps), frames cast one after the other as a drive makes them;
and, with ``--write``, the same HDL-64 drive written to a bag.  Prints a
table (time a frame: median and total; points a scan) with the machine's
load average, and writes benchmarks/results/bench_drive.json.
``--quick``: 30 frames.
"""

import os
import tempfile
import time

import numpy as np

from harness import (ROOT, arguments, load_average, markdown_table, publish,
                     write_json)
from lie_registration.clouds import drive, lidar, streets


def run(frames: int, write: bool) -> dict:
    """Return the timings and point counts."""
    t0 = time.perf_counter()
    town = streets.street_world()
    out = {"world_s": time.perf_counter() - t0,
           "triangles": int(len(town.static.triangles))}
    t0 = time.perf_counter()
    drive.Drive(town, lidar.vlp16(), frames=1).frame(0)
    out["first_cast_s"] = time.perf_counter() - t0
    rows = []
    for name, sensor in (("VLP-16 x 1800", lidar.vlp16()),
                         ("HDL-64 x 1024", lidar.hdl64()),
                         ("HDL-64 x 2048", lidar.hdl64(2048))):
        dr = drive.Drive(town, sensor, frames=frames)
        times, sizes = [], []
        start = time.perf_counter()
        for i in range(frames):
            t = time.perf_counter()
            f = dr.frame(i)
            times.append(time.perf_counter() - t)
            sizes.append(len(f.cloud))
        rows.append({"sensor": name, "frames": frames,
                     "median_ms": 1e3 * float(np.median(times)),
                     "total_s": time.perf_counter() - start,
                     "points_min": int(min(sizes)),
                     "points_median": int(np.median(sizes)),
                     "points_max": int(max(sizes))})
    out["sensors"] = rows
    if write:
        from lie_registration.rosmsg.drive_bag import write_drive_bag
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            write_drive_bag(drive.Drive(town, lidar.hdl64(), frames=frames),
                            os.path.join(tmp, "drive"))
            out["bag_hdl64_s"] = time.perf_counter() - t0
    return out


def main(argv=None) -> None:
    """Run, print the table, write the JSON and docs/simulation.md's table."""
    ap = arguments(__doc__.splitlines()[1])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--write", action="store_true",
                    help="also time writing the HDL-64 drive to a bag")
    args = ap.parse_args(argv)
    frames = 30 if args.quick else args.frames
    load = load_average()
    res = run(frames, args.write)
    res["load_before"], res["load_after"] = load, load_average()
    print(f"world {res['world_s']:.2f} s ({res['triangles']} triangles), "
          f"first cast {res['first_cast_s']:.2f} s; load "
          f"{load:.2f} -> {res['load_after']:.2f}")
    table = markdown_table(
        res["sensors"], ["sensor", "frames", "median_ms", "total_s",
                         "points_min", "points_median", "points_max"],
        ["sensor x azimuth steps", "frames", "ms a frame (median)",
         "total s", "points min", "median", "max"])
    if "bag_hdl64_s" in res:
        table += (f"\n\nThe HDL-64 x 1024 drive written to a bag: "
                  f"{res['bag_hdl64_s']:.1f} s.")
    print(table)
    write_json("bench_drive", res)
    if not args.no_publish:
        publish(os.path.join(ROOT, "docs", "simulation.md"), "drive speed",
                table)


if __name__ == "__main__":
    main()
