#!/usr/bin/env python3
"""
KD-tree choice: small_gicp, Open3D tensor NNS and scipy's cKDTree.

The pipeline builds one tree over each downsampled cloud and asks it, per
outer iteration, for the nearest target point of every mapped source
point, and once per cloud for the k = 10 nearest neighbours of every point
(the surface covariances).  This times exactly that, in one process, the
libraries interleaved (medians of ``--rounds``), on the clouds the pipeline
sees: the KITTI pair of ../shared/data and a simulated 100k-point LiDAR
pair (bench_node.py's 64 x 1730 scans), both after register()'s
preprocessing at voxel 0.5 m.

* ``small_gicp``: ``KdTree(points, 1)``, ``batch_knn_search(q, k, 1)``;
* ``open3d``: ``core.nns.NearestNeighborSearch``, ``knn_index`` then
  ``knn_search`` (float64 tensors, CPU);
* ``scipy``: ``cKDTree(points)``, ``query(q, k)``; for the nearest
  neighbour with ``distance_upper_bound`` = 1 m as the pipeline did.

Every library answers the same queries; the answers are checked equal
(distances to 1e-9).  Prints a table with ratios to scipy and writes
benchmarks/results/bench_kdtree.json.  Single thread throughout: on this
2-core shared machine two threads were slower for every library at these
sizes (small_gicp 0.4 -> 8 ms; the row ``small_gicp 2 threads`` shows it).
"""

import argparse
import json
import os
import platform
import time

import numpy as np

from lie_registration.apps.datasets import shared_data_dir
from lie_registration.clouds import simulate
from lie_registration.clouds.files import read_cloud
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.pipeline import preprocess

HERE = os.path.dirname(os.path.abspath(__file__))


def clouds():
    """Return {case: (source points, target points)} after preprocessing."""
    cfg = RegistrationConfig()
    out = {}
    try:
        kitti = os.path.join(shared_data_dir(), "kitti_pair")
        pair = [read_cloud(os.path.join(kitti, f"{n}.ply"))
                for n in ("source", "target")]
        out["KITTI pair"] = tuple(preprocess(c, cfg)[0].points for c in pair)
    except FileNotFoundError:
        print("no KITTI pair: skipped")
    scene = simulate.urban_scene(0)
    rng = np.random.default_rng(0)
    scans = [simulate.lidar_scan(scene, simulate.pose(0.01 * k, (
        -6.0 + k, 0.05 * k, 1.8)), rng, beams=64, azimuth_steps=1730)
        for k in range(2)]
    out["100k-point pair"] = tuple(preprocess(c, cfg)[0].points
                                   for c in scans[::-1])
    return out


def libraries(k):
    """Return {name: (build(points), nearest(tree, q), knn(tree, q))}."""
    import open3d as o3d
    import small_gicp
    from scipy.spatial import cKDTree

    def o3d_build(points):
        nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points))
        nns.knn_index()
        return nns

    def o3d_query(tree, q, kk):
        idx, d2 = tree.knn_search(o3d.core.Tensor(q), kk)
        return idx.numpy().astype(np.int64), d2.numpy()

    def sg(threads):
        return (lambda p: small_gicp.KdTree(p, threads),
                lambda t, q: t.batch_knn_search(q, 1, threads),
                lambda t, q: t.batch_knn_search(q, k, threads))

    return {
        "small_gicp": sg(1),
        "small_gicp 2 threads": sg(2),
        "open3d": (o3d_build, lambda t, q: o3d_query(t, q, 1),
                   lambda t, q: o3d_query(t, q, k)),
        "scipy": (cKDTree,
                  lambda t, q: t.query(q, k=1, distance_upper_bound=1.0),
                  lambda t, q: t.query(q, k=k)),
    }


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - t0, out


def run(source, target, libs, rounds):
    """Time build, nearest and knn per library; return medians in ms."""
    mapped = source + 0.05                  # a mapped source, slightly off
    times = {name: {"build": [], "nearest": [], "knn": []} for name in libs}
    answers = {}
    for _ in range(rounds):
        for name, (build, nearest, knn) in libs.items():
            dt, tree = _timed(build, target)
            times[name]["build"].append(dt)
            dt, near = _timed(nearest, tree, mapped)
            times[name]["nearest"].append(dt)
            dt, nbrs = _timed(knn, tree, target)
            times[name]["knn"].append(dt)
            answers[name] = (near, nbrs)
    return {name: {k: 1e3 * float(np.median(v)) for k, v in t.items()}
            for name, t in times.items()}, answers


def _distances(answer):
    """Sorted squared distances from any library's (idx, d2) or (d, idx)."""
    a, b = answer
    a, b = np.asarray(a), np.asarray(b)
    if np.issubdtype(a.dtype, np.floating) and not np.issubdtype(
            b.dtype, np.floating):
        d2 = np.square(a)                   # scipy: (distance, index)
    else:
        d2 = b
    return np.sort(np.asarray(d2, float).reshape(len(d2), -1), axis=1)


def main():
    """Run the benchmark, print the table, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--out", default=os.path.join(HERE, "results",
                                                      "bench_kdtree.json"))
    args = parser.parse_args()
    libs = libraries(args.k)
    rows = []
    load = [os.getloadavg()[0]]
    for case, (source, target) in clouds().items():
        med, answers = run(source, target, libs, args.rounds)
        ref = answers["scipy"]
        for name, (near, nbrs) in answers.items():
            for got, want in ((near, ref[0]), (nbrs, ref[1])):
                got, want = _distances(got), _distances(want)
                seen = np.isfinite(want)    # scipy: inf beyond the bound
                if not np.allclose(got[seen], want[seen], rtol=1e-9,
                                   atol=1e-12):
                    raise RuntimeError(f"{name} disagrees with scipy")
        for name, m in med.items():
            rows.append({"case": case, "library": name,
                         "points": [len(source), len(target)],
                         "median_ms": m,
                         "ratio_to_scipy": {
                             k: m[k] / med["scipy"][k] for k in m},
                         "per_iteration_ms": m["nearest"]})
    load.append(os.getloadavg()[0])
    print(f"KD-tree medians of {args.rounds} interleaved rounds, "
          f"load average {load[0]:.2f} -> {load[1]:.2f}")
    print("| case | library | build (ms) | nearest, every source point "
          "(ms) | 10 nearest, every target point (ms) | nearest / scipy |")
    print("|---|---|---:|---:|---:|---:|")
    for r in rows:
        m = r["median_ms"]
        print(f"| {r['case']} ({r['points'][0]} / {r['points'][1]}) | "
              f"{r['library']} | {m['build']:.2f} | {m['nearest']:.2f} | "
              f"{m['knn']:.2f} | {r['ratio_to_scipy']['nearest']:.2f} |")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"benchmark": "kdtree", "machine": platform.platform(),
                   "cpus": os.cpu_count(), "k": args.k,
                   "rounds": args.rounds, "load_average": load,
                   "rows": rows}, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
