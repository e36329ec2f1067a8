#!/usr/bin/env python3
"""
Cloud files: read_cloud (plyfile for PLY, Open3D for PCD) beside Open3D alone.

One cloud of 100,000 points (x y z and the six cov_* properties, float64)
written as binary PLY, ASCII PLY and binary PCD.  ``read_cloud`` checks
each file against its header before it reads (file_formats.py) and builds
a Cloud (covariances checked); Open3D's ``t.io.read_point_cloud`` reads
the file without either.  Both interleaved, medians of ``--repeats``
runs, the load average beside.  Then the hostile files: a binary PLY and
a PCD whose headers claim 208 million points in 24 KB, and a PLY cut at
95 %: how long read_cloud takes to refuse each (Open3D allocates the
claim, or reads the cut file as complete).
"""

import os
import tempfile
import time

import numpy as np

import harness
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.files import (CloudFileError, read_cloud,
                                           write_cloud)


def _cloud(n: int) -> Cloud:
    rng = np.random.default_rng(7)
    a = rng.normal(size=(n, 3, 3)) * 0.01
    return Cloud(rng.normal(size=(n, 3)) * 20.0,
                 a @ a.transpose(0, 2, 1) + 1e-6 * np.eye(3))


def _files(folder: str, cloud: Cloud) -> dict:
    import open3d as o3d
    import plyfile

    paths = {"PLY binary": os.path.join(folder, "c.ply"),
             "PCD binary": os.path.join(folder, "c.pcd"),
             "PLY ASCII": os.path.join(folder, "a.ply")}
    write_cloud(cloud, paths["PLY binary"])
    write_cloud(cloud, paths["PCD binary"])
    ply = plyfile.PlyData.read(paths["PLY binary"])
    ply.text = True
    ply.write(paths["PLY ASCII"])
    assert o3d                               # imported before the timing
    return paths


def _refusal_seconds(path: str) -> float:
    start = time.perf_counter()
    try:
        read_cloud(path)
    except CloudFileError:
        return time.perf_counter() - start
    raise AssertionError(f"{path} was read")


def _hostile(folder: str, paths: dict) -> list:
    rows = []
    for name, old, new in (
            ("PLY binary", b"element vertex ", b"element vertex 208000000 "),
            ("PCD binary", b"POINTS ", b"POINTS 208000000 ")):
        data = open(paths[name], "rb").read()
        head, rest = data.split(old, 1)
        rest = rest.split(b"\n", 1)[1]
        bad = os.path.join(folder, "claim_" + os.path.basename(paths[name]))
        with open(bad, "wb") as f:
            f.write((head + new.rstrip() + b"\n" + rest)[:24_000])
        rows.append({"file": f"{name}, 24 KB claiming 208 million points",
                     "refused_ms": 1e3 * _refusal_seconds(bad)})
    data = open(paths["PLY binary"], "rb").read()
    cut = os.path.join(folder, "cut.ply")
    with open(cut, "wb") as f:
        f.write(data[:int(0.95 * len(data))])
    rows.append({"file": "PLY binary cut at 95 %",
                 "refused_ms": 1e3 * _refusal_seconds(cut)})
    return rows


def main() -> int:
    """Time the readers; write the results and the table."""
    import open3d as o3d

    args = harness.arguments(__doc__.splitlines()[1]).parse_args()
    n = 10_000 if args.quick else 100_000
    repeats = 3 if args.quick else args.repeats
    cloud = _cloud(n)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        paths = _files(folder, cloud)
        for name, path in paths.items():
            t = harness.compare(
                {"ours": lambda p=path: read_cloud(p),
                 "open3d": lambda p=path: o3d.t.io.read_point_cloud(p)},
                repeats)
            rows.append({"file": name, "points": n,
                         "ours_ms": 1e3 * t["ours"].median,
                         "open3d_ms": 1e3 * t["open3d"].median,
                         "ratio": harness.ratio(t),
                         "load": harness.load_average()})
        hostile = _hostile(folder, paths)
    text = (harness.markdown_table(
        rows, ["file", "points", "ours_ms", "open3d_ms", "ratio", "load"],
        ["file", "points", "read_cloud (ms)", "Open3D (ms)", "ratio",
         "load average"])
        + f"\n\nMedians of {repeats} interleaved runs.  Refused by "
        "read_cloud:\n\n" + harness.markdown_table(
            hostile, ["file", "refused_ms"], ["file", "refused in (ms)"]))
    harness.report("bench_cloud_files", args,
                   {"points": n, "repeats": repeats, "reads": rows,
                    "hostile": hostile}, text,
                   heading="Reading cloud files", docs="clouds.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
