#!/usr/bin/env python3
"""
Speed: register() beside small_gicp's GICP, and the first call after start.

Same raw points, same voxel, same process, the two interleaved (medians of
``--repeats`` warm runs), so the machine's load hits both alike; with one
thread each the CPU-time ratio (process_time) is printed too, since on a
shared machine other processes stretch long calls more than short ones:

* ``ours``: ``register(source, target, cfg)`` with the defaults,
  ``preprocess.voxel_size`` = the voxel and ``outer.threads`` = the thread
  count (KISS-ICP's threads; KD-tree queries use one thread below 50k
  points); BLAS held at one thread (estimation/threads.py);
* ``small_gicp``: ``small_gicp.align(target, source, "GICP",
  downsampling_resolution=voxel, num_threads=threads)`` (its own voxel
  grid, k = 10 covariances, KD-tree), max correspondence distance 1 m.

Cases: the KITTI pair of ../shared/data/kitti_pair against its reference
(voxels 0.5 and 0.25 m), and simulated 64-beam LiDAR pairs of about 100k
points a cloud (range noise 2 cm, bearing 2 mrad): consecutive frames of a
drive, 1 m and 0.6 deg apart (bench_node.py's stream), and two scans 1.5 m
and 3.4 deg apart with 5 % spurious returns (simulate.lidar_pair), each
from ``--seeds`` street scenes, voxel 0.5 m.  Threads 1 and 2.  Errors
(rotation, translation) beside the times; ratio = ours / small_gicp.

``--cold`` also starts fresh processes (``python -c``) that import the
package and time their first register() on the KITTI pair three ways:
with the kernels' disk cache as installed, with an empty cache
(NUMBA_CACHE_DIR of its own: compilation), and after the node's
warm_up() (what the node's first pair costs), each beside the second call.

Prints markdown tables and writes benchmarks/results/bench_speed.json.
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

from lie_registration.apps.datasets import shared_data_dir
from lie_registration.clouds import simulate
from lie_registration.clouds.files import read_cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.pipeline import register

HERE = os.path.dirname(os.path.abspath(__file__))


def kitti():
    """Return (source, target, truth) of the KITTI pair, or None."""
    try:
        d = os.path.join(shared_data_dir(), "kitti_pair")
    except FileNotFoundError:
        return None
    ref = np.loadtxt(os.path.join(d, "T_target_source.txt"))
    return (read_cloud(os.path.join(d, "source.ply")),
            read_cloud(os.path.join(d, "target.ply")),
            SimilarityEstimate.from_matrix(ref))


def synthetic(seed, hard=False):
    """
    Return (source, target, truth): two 100k-point scans of a street.

    As bench_node.py's stream (the node's case): consecutive frames of a
    drive, 1 m and 0.01 rad apart, independent noise; ``hard``: the scans
    of simulate.lidar_pair, 1.5 m and 0.06 rad apart, 5 % outliers.
    """
    if hard:
        return simulate.lidar_pair(seed, beams=64, azimuth_steps=1730,
                                   outlier_fraction=0.05)
    scene = simulate.urban_scene(seed)
    rng = np.random.default_rng(seed)
    poses = [simulate.pose(0.01 * k, (-6.0 + k, 0.05 * k, 1.8))
             for k in range(2)]
    scans = [simulate.lidar_scan(scene, p, rng, beams=64, azimuth_steps=1730)
             for p in poses]
    rel = np.linalg.inv(poses[0]) @ poses[1]
    return scans[1], scans[0], SimilarityEstimate(rotation=rel[:3, :3],
                                                  translation=rel[:3, 3])


def ours(voxel, threads):
    """Return run(source, target) -> estimate for our pipeline."""
    cfg = RegistrationConfig()
    cfg.preprocess.voxel_size = voxel
    cfg.outer.threads = threads
    cfg.validate()

    def run(source, target):
        return register(source, target, cfg).estimate
    return run


def small_gicp_run(voxel, threads):
    """Return run(source, target) -> estimate for small_gicp's GICP."""
    import small_gicp

    def run(source, target):
        res = small_gicp.align(target.points, source.points,
                               registration_type="GICP",
                               downsampling_resolution=voxel,
                               max_correspondence_distance=1.0,
                               num_threads=threads)
        return SimilarityEstimate.from_matrix(res.T_target_source)
    return run


def errors(est, truth):
    """Return (rotation error rad, translation error m)."""
    return (float(so3.angle(est.rotation @ truth.rotation.T)),
            float(np.linalg.norm(est.translation - truth.translation)))


def compare(case, source, target, truth, voxel, threads, repeats):
    """Time ours and small_gicp interleaved; return one row."""
    methods = {"ours": ours(voxel, threads),
               "small_gicp": small_gicp_run(voxel, threads)}
    times = {k: [] for k in methods}
    cpu = {k: [] for k in methods}
    err = {}
    for name, run in methods.items():           # warm-up, and the errors
        err[name] = errors(run(source, target), truth)
    load = os.getloadavg()[0]
    for _ in range(repeats):
        for name, run in methods.items():
            c0, t0 = time.process_time(), time.perf_counter()
            run(source, target)
            times[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    med = {k: float(np.median(v)) for k, v in times.items()}
    med_cpu = {k: float(np.median(v)) for k, v in cpu.items()}
    return {"case": case, "voxel": voxel, "threads": threads,
            "points": [len(source), len(target)],
            "median_s": med, "times_s": times, "median_cpu_s": med_cpu,
            "ratio": med["ours"] / med["small_gicp"],
            "cpu_ratio": med_cpu["ours"] / med_cpu["small_gicp"],
            "rotation_error": {k: v[0] for k, v in err.items()},
            "translation_error": {k: v[1] for k, v in err.items()},
            "load_average": [load, os.getloadavg()[0]]}


COLD = r"""
import json, os, sys, time
t0 = time.perf_counter()
from lie_registration.apps.datasets import shared_data_dir
from lie_registration.clouds.files import read_cloud
from lie_registration.registration.pipeline import register
d = os.path.join(shared_data_dir(), "kitti_pair")
src = read_cloud(os.path.join(d, "source.ply"))
tgt = read_cloud(os.path.join(d, "target.ply"))
t_import = time.perf_counter() - t0
t_warm = 0.0
if sys.argv[1] == "warm_up":
    from lie_registration.registration.config import RegistrationConfig
    from lie_registration.rosmsg.session import RegistrationSession
    t_warm = RegistrationSession(RegistrationConfig(), None).warm_up()
t1 = time.perf_counter(); register(src, tgt)
t2 = time.perf_counter(); register(src, tgt)
t3 = time.perf_counter()
print(json.dumps({"import_and_read_s": t_import, "warm_up_s": t_warm,
                  "first_s": t2 - t1, "second_s": t3 - t2}))
"""


def cold_starts():
    """Time the first register() of fresh processes (see module doc)."""
    out = {}
    with tempfile.TemporaryDirectory(prefix="numba_cache_") as empty:
        for name, mode, env in (
                ("cache as installed", "plain", {}),
                ("empty cache (compiles)", "plain",
                 {"NUMBA_CACHE_DIR": empty}),
                ("after the node's warm_up()", "warm_up", {})):
            proc = subprocess.run(
                [sys.executable, "-c", COLD, mode], capture_output=True,
                text=True, env=dict(os.environ, **env), timeout=600)
            if proc.returncode:
                raise RuntimeError(proc.stderr)
            out[name] = json.loads(proc.stdout.splitlines()[-1])
    return out


def main():
    """Run the benchmark, print its tables, write its JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--kitti-voxels", type=float, nargs="+",
                        default=[0.5, 0.25])
    parser.add_argument("--cold", action="store_true",
                        help="also time first registrations in new "
                        "processes")
    parser.add_argument("--out", default=os.path.join(HERE, "results",
                                                      "bench_speed.json"))
    args = parser.parse_args()
    rows = []
    pair = kitti()
    if pair is not None:
        for voxel in args.kitti_voxels:
            for threads in args.threads:
                rows.append(compare("KITTI pair", *pair, voxel, threads,
                                    args.repeats))
    for seed in range(args.seeds):
        for hard in (False, True):
            data = synthetic(seed, hard)
            name = "100k-point pair" + (", 1.5 m / 3.4 deg" if hard
                                        else ", 1 m / 0.6 deg")
            for threads in args.threads:
                rows.append(compare(f"{name}, seed {seed}", *data, 0.5,
                                    threads, args.repeats))
    print(f"register() against small_gicp GICP: medians of {args.repeats} "
          f"interleaved runs, {os.cpu_count()} CPUs")
    print("| case | voxel (m) | threads | ours (ms) | small_gicp (ms) | "
          "ours / small_gicp, wall (CPU) | rot. error ours / sg (mrad) | "
          "transl. error ours / sg (mm) | load |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        m, re, te = r["median_s"], r["rotation_error"], r[
            "translation_error"]
        # CPU time sums threads: a ratio only for one thread each.
        cpu = f" ({r['cpu_ratio']:.2f})" if r["threads"] == 1 else ""
        print(f"| {r['case']} | {r['voxel']:g} | {r['threads']} | "
              f"{1e3 * m['ours']:.1f} | {1e3 * m['small_gicp']:.1f} | "
              f"{r['ratio']:.2f}{cpu} | {1e3 * re['ours']:.2f} / "
              f"{1e3 * re['small_gicp']:.2f} | {1e3 * te['ours']:.1f} / "
              f"{1e3 * te['small_gicp']:.1f} | "
              f"{r['load_average'][0]:.1f} |")
    cold = cold_starts() if args.cold and pair is not None else {}
    if cold:
        print("\nfirst register() of a new process on the KITTI pair (s):")
        print("| start | import + read | warm_up | first call | second call "
              "|")
        print("|---|---:|---:|---:|---:|")
        for name, c in cold.items():
            print(f"| {name} | {c['import_and_read_s']:.2f} | "
                  f"{c['warm_up_s']:.2f} | {c['first_s']:.3f} | "
                  f"{c['second_s']:.3f} |")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"benchmark": "speed", "machine": platform.platform(),
                   "cpus": os.cpu_count(), "arguments": vars(args),
                   "rows": rows, "cold_starts": cold}, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
