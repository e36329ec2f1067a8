#!/usr/bin/env python3
"""
Batch throughput: 200 pairs of 20k-point clouds, local workers and local Ray.

The pairs are simulated street scans (24-beam LiDAR, 900 azimuth steps,
about 19,400 points a cloud, 10 % outliers, independent scans of one
scene from two poses, target scales 0.95-1.05) written as binary PCD files
into a temporary directory.  ``lie-registration batch`` runs as a process
of its own (as a user runs it), with voxel 0.5 m and one thread per
worker, in rounds that interleave the configurations (1 and 2 local worker
processes, a local Ray instance with 2 CPUs started by the batch, and a
one-node Ray cluster on 127.0.0.1 started before it with ``ray start
--head`` and joined with ``--ray ADDRESS``), each into a fresh output
directory.  Per run: the driver's wall time from start to table (worker
start-up and Ray's start included), pairs/s, the ratio to 1 worker, the
driver's and the workers' peak RSS, the machine's load average, and the
CPU seconds the workers spent on the pairs (the ``cpu_seconds`` column):
their sum over the wall time is the cores the batch obtained on a machine
shared with other jobs.  Ray's start-up cost: the time of a run of two
rows that need no registration (missing files) with Ray against local
processes, and ``ray.init`` alone.
What the driver and its children listen on is sampled every second
(psutil): loopback only for every Ray run.

Then the crashes: a batch of ``--crash-pairs`` pairs plus a row whose file
is corrupt and a row whose cloud has two points (they raise in the
worker), during which one worker process is killed with SIGKILL; for local
processes and for Ray.  Every row must be in the table and the batch must
exit with the status the rows ask for (3: the two bad rows).  Also plots
pairs/s per configuration.  Run through tools/ros_env.sh.
"""

import collections
import csv
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

import harness
from lie_registration.apps.ray_executor import (_loopback,
                                                listening_addresses)
from lie_registration.clouds import simulate
from lie_registration.clouds.files import write_cloud

CONFIGS = {"local-1": ["--workers", "1"], "local-2": ["--workers", "2"],
           "ray-2": ["--ray", "--workers", "2"],
           "ray-cluster": ["--ray", "127.0.0.1:PORT"]}


def generate(folder: str, n: int) -> str:
    """Write n scan pairs as PCD files and a manifest; return its path."""
    rows = ["source,target,id"]
    rng = np.random.default_rng(16)
    for k in range(n):
        yaw, dx, dy = rng.uniform(-0.1, 0.1), *rng.uniform(-2.0, 2.0, 2)
        src, tgt, _ = simulate.lidar_pair(
            k, scale=float(rng.uniform(0.95, 1.05)), beams=24,
            azimuth_steps=900,
            target_pose=simulate.pose(yaw, (dx, dy, 1.8)))
        write_cloud(src, os.path.join(folder, f"scan{k:03d}_a.pcd"))
        write_cloud(tgt, os.path.join(folder, f"scan{k:03d}_b.pcd"))
        rows.append(f"scan{k:03d}_a.pcd,scan{k:03d}_b.pcd,pair{k:03d}")
    path = os.path.join(folder, "manifest.csv")
    with open(path, "w") as f:
        f.write("\n".join(rows) + "\n")
    return path


class Load:
    """Sample the load average, and what ``pids`` listen on, every second."""

    def __init__(self):
        self.samples = []
        self.pids = []
        self.listening = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.wait(1.0):
            self.samples.append(os.getloadavg()[0])
            for pid in self.pids:
                try:
                    self.listening.update(listening_addresses(pid))
                except Exception:           # the process has just ended
                    pass

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def _execute(cmd, out, load, kill_after):
    """Start the batch, kill a worker if asked, wait; (proc, killed, err)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    load.pids.append(proc.pid)
    killed = (None if kill_after is None else
              kill_a_worker(proc.pid, out, kill_after))
    return proc, killed, proc.communicate()[1]


def run_batch(manifest, out, options, voxel, kill_after=None):
    """Run the command; return its record, table rows, wall time, load."""
    cmd = [sys.executable, "-m", "lie_registration.apps.cli", "batch",
           manifest, "-o", out, "--no-progress", "--set",
           f"preprocess.voxel_size={voxel}"] + options
    with Load() as load:
        (proc, killed, stderr), wall, _ = harness.timed(
            _execute, cmd, out, load, kill_after)
    if not os.path.exists(os.path.join(out, "batch.json")):
        raise SystemExit(f"{' '.join(cmd)}: exit {proc.returncode}, no "
                         f"batch.json:\n{stderr[-3000:]}")
    with open(os.path.join(out, "batch.json")) as f:
        record = json.load(f)
    with open(os.path.join(out, "results.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    mean_load = float(np.mean(load.samples or [os.getloadavg()[0]]))
    return {"record": record, "rows": rows, "wall": wall, "load": mean_load,
            "returncode": proc.returncode, "killed": killed,
            "listening": sorted(load.listening), "stderr": stderr[-2000:]}


def kill_a_worker(driver: int, out: str, after: int):
    """Once ``after`` results exist, SIGKILL one worker of the driver."""
    import psutil

    pairs = os.path.join(out, "pairs")
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        done = len(os.listdir(pairs)) if os.path.isdir(pairs) else 0
        if done >= after:
            break
        time.sleep(0.05)
    root = psutil.Process(driver)
    for proc in root.children(recursive=True):
        try:
            line = " ".join(proc.cmdline())
            name = proc.name()
        except psutil.Error:
            continue
        if "spawn_main" in line or "ray::run_item" in line + name:
            proc.send_signal(signal.SIGKILL)
            return f"{name} (pid {proc.pid})"
    return None


def summarize(run) -> dict:
    """Return the figures of one throughput run."""
    rec, rows = run["record"], run["rows"]
    statuses = dict(collections.Counter(r["status"] for r in rows))
    cpu = sum(float(r["cpu_seconds"]) for r in rows if r["cpu_seconds"])
    return {"wall_s": run["wall"], "driver_s": rec["seconds"],
            "pairs_per_s": rec["ran"] / run["wall"],
            "cpu_s_per_pair": cpu / len(rows),
            "cores_used": cpu / run["wall"],
            "driver_peak_rss_mb": rec["driver_peak_rss_mb"],
            "worker_peak_rss_mb": max(float(r["peak_rss_mb"]) for r in rows
                                      if r["peak_rss_mb"]),
            "load": run["load"], "statuses": statuses,
            "listening": run["listening"],
            "loopback_only": all(map(_loopback, run["listening"])),
            "executor": rec["executor"], "returncode": run["returncode"]}


class RayHead:
    """A one-node Ray cluster on loopback (``ray start --head --block``)."""

    def __enter__(self):
        import socket

        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0",
                   RAY_USAGE_STATS_ENABLED="0")
        ray = os.path.join(os.path.dirname(sys.executable), "ray")
        self.log = tempfile.TemporaryFile("w+")
        t0 = time.perf_counter()
        self.proc = subprocess.Popen(
            [ray, "start", "--head", "--block", "--node-ip-address",
             "127.0.0.1", "--port", str(port), "--num-cpus", "2",
             "--include-dashboard", "false", "--disable-usage-stats"],
            env=env, stdout=self.log, stderr=subprocess.STDOUT)
        self.address = f"127.0.0.1:{port}"
        while True:
            with socket.socket() as sock:
                if sock.connect_ex(("127.0.0.1", port)) == 0:
                    break
            if self.proc.poll() is not None or time.perf_counter() - t0 > 120:
                self.log.seek(0)
                raise SystemExit(f"ray start failed: {self.log.read()[-800:]}")
            time.sleep(0.2)
        time.sleep(3.0)                     # the raylet registers
        self.start_seconds = time.perf_counter() - t0
        self.listening = listening_addresses(self.proc.pid)
        return self

    def __exit__(self, *exc):
        self.proc.send_signal(signal.SIGTERM)   # drains, stops its children
        self.proc.wait(timeout=120)
        self.log.close()


def startup_cost(folder: str, rounds: int) -> dict:
    """Time runs of two rows that need no registration, Ray and local."""
    manifest = os.path.join(folder, "empty.csv")
    with open(manifest, "w") as f:
        f.write("source,target\nnone1.pcd,none2.pcd\nnone3.pcd,none4.pcd\n")
    got = {"local-2": [], "ray-2": [], "ray_init": []}
    for k in range(rounds):
        for name in ("local-2", "ray-2"):
            out = os.path.join(folder, f"startup-{name}-{k}")
            run = run_batch(manifest, out, CONFIGS[name], 0.5)
            got[name].append(run["wall"])
            if name == "ray-2":
                got["ray_init"].append(
                    run["record"]["executor"]["init_seconds"])
                got["listening"] = run["record"]["executor"]["listening"]
                got["loopback_only"] = run["record"]["executor"][
                    "loopback_only"]
            shutil.rmtree(out)
    return got


def crashes(folder: str, manifest: str, n: int, voxel: float) -> dict:
    """Run two raising rows and a SIGKILLed worker, on both engines."""
    with open(manifest) as f:
        lines = f.read().splitlines()[:n + 1]
    with open(os.path.join(folder, "corrupt.pcd"), "wb") as f:
        f.write(b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\n")
    np.savez(os.path.join(folder, "tiny.npz"), x=[0.0, 1.0], y=[0.0, 0.0],
             z=[0.0, 0.0])
    lines += ["corrupt.pcd,scan000_b.pcd,corrupt",
              "tiny.npz,scan000_b.pcd,tiny"]
    path = os.path.join(folder, "crash.csv")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    got = {}
    for name in ("local-2", "ray-2"):
        out = os.path.join(folder, f"crash-{name}")
        run = run_batch(path, out, CONFIGS[name], voxel, kill_after=n // 3)
        rows = {r["id"]: r for r in run["rows"]}
        got[name] = {
            "killed": run["killed"], "returncode": run["returncode"],
            "rows": len(rows), "expected_rows": n + 2,
            "statuses": summarize(run)["statuses"],
            "corrupt": rows["corrupt"]["error"],
            "tiny": rows["tiny"]["error"],
            "died": [r["id"] for r in rows.values()
                     if "died" in r["error"]],
            "executor": run["record"]["executor"], "wall_s": run["wall"]}
        shutil.rmtree(out)
    return got


def rounds(args, manifest, folder, runs) -> dict:
    """Run every configuration once a round, interleaved; return the head's."""
    cluster = {"start_seconds": [], "listening": set()}
    for k in range(args.repeats):
        for name, options in CONFIGS.items():
            out = os.path.join(folder, f"out-{name}-{k}")
            if name == "ray-cluster":       # running before the batch starts
                with RayHead() as head:
                    cluster["start_seconds"].append(head.start_seconds)
                    cluster["listening"].update(head.listening)
                    run = run_batch(manifest, out, ["--ray", head.address],
                                    args.voxel)
            else:
                run = run_batch(manifest, out, options, args.voxel)
            runs[name].append(summarize(run))
            shutil.rmtree(out)
            s = runs[name][-1]
            print(f"round {k + 1} {name}: {s['wall_s']:.1f} s, "
                  f"{s['pairs_per_s']:.3f} pairs/s, {s['cores_used']:.2f} "
                  f"cores, load "
                  f"{s['load']:.1f}, {s['statuses']}", flush=True)
    cluster["listening"] = sorted(cluster["listening"])
    return cluster


def plot(result: dict, args):
    """Bar chart: pairs/s per configuration, each run a dot."""
    plt = harness.pyplot()
    if plt is None:
        return None
    names = list(CONFIGS)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for i, name in enumerate(names):
        rates = [r["pairs_per_s"] for r in result["runs"][name]]
        ax.bar(i, statistics.median(rates), color="#9bb7d4")
        ax.plot([i] * len(rates), rates, "o", color="#1f4e79")
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("pairs / s (wall, start-up included)")
    ax.set_title(f"{result['pairs']} pairs of ~20k points, "
                 f"load {result['load_mean']:.1f} on 2 cores")
    return harness.save_figure(fig, "bench_batch", args)


def table(result: dict) -> str:
    """Return the published text: the throughput table, start-up, crashes."""
    runs, startup = result["runs"], result["startup"]
    cluster, med = result["cluster"], statistics.median
    columns = [("wall_s", "wall (s)", "{:.1f}", med),
               ("pairs_per_s", "pairs/s", "{:.3f}", med),
               ("ratio", "ratio to 1 worker (per round)", "{:.2f}", med),
               ("cpu_s_per_pair", "CPU s / pair", "{:.3f}", med),
               ("cores_used", "cores obtained", "{:.2f}", med),
               ("driver_peak_rss_mb", "driver peak RSS (MB)", "{:.0f}", med),
               ("worker_peak_rss_mb", "worker peak RSS (MB)", "{:.0f}", max)]
    cells = [{"executor": name, **{k: fmt.format(agg(r[k] for r in rs))
                                   for k, _, fmt, agg in columns}}
             for name, rs in runs.items()]
    lines = [
        f"{result['pairs']} pairs of about 19,400 points, "
        f"{result['rounds']} interleaved rounds, medians; load average "
        f"{result['load_mean']:.1f} on {result['cores']} cores.", "",
        harness.markdown_table(cells, ["executor", *(c[0] for c in columns)],
                               ["executor", *(c[1] for c in columns)]), "",
        f"Start-up (2 rows, no registration): local processes "
        f"{med(startup['local-2']):.1f} s, Ray {med(startup['ray-2']):.1f} s"
        f" (ray.init {med(startup['ray_init']):.1f} s); Ray listened on "
        f"{', '.join(startup['listening'])} (loopback only: "
        f"{startup['loopback_only']}).", "",
        f"One-node cluster (ray start --head on 127.0.0.1): up in "
        f"{med(cluster['start_seconds']):.1f} s, listened on "
        f"{', '.join(cluster['listening'])}."]
    for name in runs:
        seen = sorted({a for r in runs[name] for a in r["listening"]})
        if seen:
            lines += ["", f"{name}: the driver and its children listened on "
                      f"{len(seen)} addresses, loopback only: "
                      f"{all(map(_loopback, seen))}."]
    for name, c in result["crash"].items():
        lines += ["", f"Crash run {name}: killed {c['killed']}; {c['rows']} "
                  f"of {c['expected_rows']} rows, {c['statuses']}, exit "
                  f"{c['returncode']}; died: {c['died']}; restarts/retries "
                  f"{c['executor']}."]
    return "\n".join(lines)


def main() -> int:
    """Generate, run the rounds, the start-up and crash runs; report."""
    parser = harness.arguments(__doc__.splitlines()[1])
    parser.add_argument("--pairs", type=int, default=200)
    parser.add_argument("--voxel", type=float, default=0.5)
    parser.add_argument("--crash-pairs", type=int, default=30)
    parser.add_argument("--keep", action="store_true",
                        help="keep the temporary directory")
    args = parser.parse_args()
    if args.quick:
        args.pairs, args.repeats, args.crash_pairs = 6, 1, 6
    folder = tempfile.mkdtemp(prefix="bench_batch_")
    try:
        t0 = time.perf_counter()
        manifest = generate(folder, args.pairs)
        sizes = [os.path.getsize(os.path.join(folder, f))
                 for f in os.listdir(folder) if f.endswith(".pcd")]
        print(f"generated {args.pairs} pairs in "
              f"{time.perf_counter() - t0:.0f} s "
              f"({np.mean(sizes) / 1e6:.2f} MB a cloud)", flush=True)
        runs = {name: [] for name in CONFIGS}
        cluster = rounds(args, manifest, folder, runs)
        startup = startup_cost(folder, args.repeats)
        crash = crashes(folder, manifest, args.crash_pairs, args.voxel)
    finally:
        if args.keep:
            print(f"kept {folder}")
        else:
            shutil.rmtree(folder, ignore_errors=True)
    for rs in runs.values():                # against the same round's
        for r, b in zip(rs, runs["local-1"]):
            r["ratio"] = r["pairs_per_s"] / b["pairs_per_s"]
    result = {"pairs": args.pairs, "rounds": args.repeats,
              "voxel": args.voxel, "cores": os.cpu_count(),
              "cloud_points": "about 19,400", "runs": runs,
              "startup": startup, "crash": crash, "cluster": cluster,
              "load_mean": float(np.mean([r["load"] for v in runs.values()
                                          for r in v]))}
    result["figure"] = plot(result, args)
    harness.report("bench_batch", args, result, table(result),
                   heading="Batch throughput", docs="cli.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
