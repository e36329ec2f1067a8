#!/usr/bin/env python3
"""
Odometry against KISS-ICP and small_gicp's scan-to-model VGICP, one process.

Drives (clouds/drive.py, ray cast through the simulated town: turns,
moving cars, trees, motion distortion during each sweep): a 64-beam and a
16-beam sensor on the figure-eight route, 300 frames (1 m a frame).  The
clouds reach the odometry without covariances (its range-bearing model
fills them, as for a real sensor) and with their per-point ``time``.  Each
frame is cast once and handed to every method in turn (interleaved, so
that load hits them alike); each keeps its own state:

* ours: ``lie_registration.Odometry`` with the defaults (sweeps deskewed), and on
  the 64-beam drive again without the per-point times (not deskewed);
* KISS-ICP: its Python pipeline (``KissICP``, default configuration,
  deskewing from the same per-point times);
* small_gicp: VGICP against a Gaussian voxel map (1 m, LRU 100), scans
  downsampled at 0.25 m, the prediction the last motion (its example's
  scan-to-model odometry), one thread.

Errors (harness.pose_errors' units): drift as KISS-ICP's KITTI metric
(``kiss_icp.metrics.sequence_error``: mean translation error over
segments, % of their length) and the end point's error over the path;
the relative error of each frame's motion (median mm, deg).  Each method
is scored against the truth at the instant its poses refer to: ours at
the stamp (docs/odometry.md), the peers at the start, middle or end of the
sweep, whichever gives them the lower drift (KISS-ICP's poses refer to the
sweep's end).  Calibration of ours: the median d^2 of each frame's motion
error under the step's covariance, and of the accumulated pose error
under the pose's covariance, over the chi-square median (6 dof).

The KITTI pair (../shared/data) is a two-frame smoke run.  Memory: the
node's core (rosmsg/session.py, sequential mode) over ``--memory-frames``
16-beam frames; RSS and the map's bytes sampled along (flat: the last
fifth's largest RSS within 5 % of the largest after the first fifth).

``--quick``: 60 frames a drive, 300 for memory.  Writes
benchmarks/results/bench_odometry.json, prints the table and publishes it
to docs/odometry.md and benchmarks/RESULTS.md.
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import harness  # noqa: E402

SECTION = "odometry benchmark"


def _truth(drive, where: str) -> np.ndarray:
    """Return world_from_sensor at each frame's sweep start/middle/end."""
    period = drive.sensor.period
    shift = {"start": 0.0, "middle": 0.5, "end": 1.0}[where] * period
    t = drive.time0 + np.arange(drive.frames) * period + shift
    return drive.trajectory.matrix(t)


class Ours:
    """lie_registration.Odometry."""

    def __init__(self, deskew: bool = True):
        from lie_registration import Odometry, RegistrationConfig
        self.odom = Odometry(RegistrationConfig())
        self.deskew = deskew
        self.steps = []

    def __call__(self, cloud):
        from lie_registration.registration.deskew import without_times
        step = self.odom.register_frame(
            cloud if self.deskew else without_times(cloud))
        self.steps.append(step)
        return step.pose.matrix()


class Kiss:
    """KISS-ICP's pipeline, default configuration."""

    def __init__(self):
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP
        self.kiss = KissICP(load_config(None))

    def __call__(self, cloud):
        times = np.asarray(cloud.attributes.get("time", np.zeros(0)),
                           dtype=np.float64)
        self.kiss.register_frame(cloud.points, times)
        return self.kiss.last_pose.copy()


class SmallGicp:
    """small_gicp's scan-to-model VGICP odometry."""

    def __init__(self):
        import small_gicp
        self.sg = small_gicp
        self.pose, self.delta = np.eye(4), np.eye(4)
        self.map = small_gicp.GaussianVoxelMap(1.0)
        self.map.set_lru(horizon=100, clear_cycle=10)

    def __call__(self, cloud):
        down, _ = self.sg.preprocess_points(cloud.points, 0.25,
                                            num_threads=1)
        if self.map.size() == 0:
            self.map.insert(down)
            return self.pose.copy()
        result = self.sg.align(self.map, down, self.pose @ self.delta,
                               num_threads=1)
        new = result.T_target_source
        self.delta = np.linalg.inv(self.pose) @ new
        self.pose = new
        self.map.insert(down, self.pose)
        return self.pose.copy()


def errors(poses: np.ndarray, truth: np.ndarray) -> dict:
    """Return drift and per-frame relative errors of poses against truth."""
    from kiss_icp.metrics import sequence_error
    rel = np.linalg.inv(truth[0]) @ truth
    est = np.linalg.inv(poses[0]) @ poses
    path = float(np.sum(np.linalg.norm(np.diff(rel[:, :3, 3], axis=0),
                                       axis=1)))
    steps = [harness.pose_errors(np.linalg.inv(est[k - 1]) @ est[k],
                                 np.linalg.inv(rel[k - 1]) @ rel[k])
             for k in range(1, len(est))]
    out = {"path_m": path,
           "end_error_pct": 100.0 * float(np.linalg.norm(
               est[-1, :3, 3] - rel[-1, :3, 3])) / max(path, 1e-9),
           "step_mm": 1e3 * float(np.median([s["translation_m"]
                                             for s in steps])),
           "step_deg": float(np.median([s["rotation_deg"] for s in steps]))}
    if path >= 100.0:
        t_err, r_err = sequence_error(list(rel), list(est))
        out["drift_pct"] = float(t_err)
    else:
        out["drift_pct"] = out["end_error_pct"]
    return out


def calibration(steps, truth) -> dict:
    """Return median d^2 / chi2 median of ours' steps and poses (6 dof)."""
    from scipy.stats import chi2
    from lie_registration.estimation import so3
    rel = np.linalg.inv(truth[0]) @ truth
    d_step, d_pose = [], []
    for k in range(1, len(steps)):
        if steps[k].status == "failed":
            continue
        for est, ref, out in (
                (steps[k].motion, np.linalg.inv(rel[k - 1]) @ rel[k],
                 d_step), (steps[k].pose, rel[k], d_pose)):
            e = np.concatenate([so3.log(est.rotation @ ref[:3, :3].T),
                                est.translation - ref[:3, 3]])
            cov = est.covariance[:6, :6]
            out.append(float(e @ np.linalg.solve(cov, e)))
    med = chi2.median(6)
    return {"step_d2_ratio": float(np.median(d_step)) / med,
            "pose_d2_ratio": float(np.median(d_pose)) / med,
            "status": {s: sum(x.status == s for x in steps)
                       for s in ("ok", "suspect", "failed")}}


def run_drive(name, sensor, frames, methods):
    """Cast a drive, run every method on each frame; return the rows."""
    from lie_registration.clouds import drive, streets
    town = streets.street_world(seed=0)
    dr = drive.Drive(town, sensor, route="figure8", frames=frames, seed=0,
                     distortion=True)
    runners = {k: make() for k, make in methods.items()}
    poses = {k: [] for k in runners}
    wall = {k: [] for k in runners}
    cpu = {k: [] for k in runners}
    loads = [harness.load_average()]
    for frame in dr:
        cloud = frame.cloud.with_covariances(None)
        for key, run in runners.items():
            pose, w, c = harness.timed(run, cloud)
            poses[key].append(pose)
            wall[key].append(w)
            cpu[key].append(c)
    loads.append(harness.load_average())
    rows = []
    for key in runners:
        scored = {where: errors(np.array(poses[key]), _truth(dr, where))
                  for where in (("start",) if key.startswith("ours") else
                                ("start", "middle", "end"))}
        where = min(scored, key=lambda w: scored[w]["drift_pct"])
        row = dict(drive=name, method=key, frames=frames, truth_at=where,
                   **scored[where],
                   ms_wall=1e3 * float(np.median(wall[key][1:])),
                   ms_cpu=1e3 * float(np.median(cpu[key][1:])),
                   load=float(np.mean(loads)))
        if key.startswith("ours"):
            row.update(calibration(runners[key].steps, _truth(dr, where)))
        rows.append(row)
    return rows


def kitti_smoke(methods):
    """Run every method on the KITTI pair as two frames (target, source)."""
    data = harness.kitti_pair()
    if data is None:
        return []
    source, target, truth = data
    rows = []
    for key, make in methods.items():
        run = make()
        target.stamp, source.stamp = 0, 100_000_000
        run(target)
        pose, wall, cpu = harness.timed(run, source)
        err = harness.pose_errors(pose, truth)
        rows.append(dict(drive="KITTI pair", method=key, frames=2,
                         step_mm=1e3 * err["translation_m"],
                         step_deg=err["rotation_deg"], ms_wall=1e3 * wall,
                         ms_cpu=1e3 * cpu, load=harness.load_average()))
    return rows


def memory(frames: int) -> dict:
    """RSS of the node's core over a long 16-beam drive (module doc)."""
    from lie_registration.clouds import drive, lidar, streets
    from lie_registration.rosmsg import messages
    from lie_registration.rosmsg.bags import typestore
    from lie_registration.rosmsg.node_config import NodeConfig
    from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
    from lie_registration.rosmsg.session import RegistrationSession
    cfg = NodeConfig()
    cfg.node.mode = "sequential"
    store = typestore()
    types = messages.rosbags_types(store)
    session = RegistrationSession(cfg, types)
    dr = drive.Drive(streets.street_world(seed=0),
                     lidar.vlp16(azimuth_steps=900), route="figure8",
                     frames=frames, seed=0, distortion=True)
    samples = []
    for k, frame in enumerate(dr):
        msg = to_pointcloud2(frame.cloud.with_covariances(None),
                             types.PointCloud2, typestore=store)
        session.process(session.add(0, msg))
        if k % max(frames // 30, 1) == 0:
            odom = session.odometry
            samples.append((k, _rss_mb(), 0.0 if odom is None or odom.map
                            is None else odom.map.nbytes / 1e6))
    rss = np.array([s[1] for s in samples])
    fifth = max(len(rss) // 5, 1)
    flat = bool(rss[-fifth:].max() <= 1.05 * rss[fifth:2 * fifth].max())
    return {"frames": frames, "samples": samples, "flat": flat,
            "rss_first_mb": float(rss[fifth]), "rss_last_mb": float(rss[-1]),
            "map_mb_last": float(samples[-1][2])}


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


COLUMNS = ("drive", "method", "truth_at", "drift_pct", "end_error_pct",
           "step_mm", "step_deg", "ms_wall", "ms_cpu", "step_d2_ratio",
           "pose_d2_ratio", "load")
HEADERS = ("drive", "method", "truth at", "drift %", "end error %",
           "step error mm", "step error deg", "ms a frame", "CPU ms",
           "step d2 / chi2", "pose d2 / chi2", "load")


def verdicts(rows, mem) -> list:
    """Return the targets, each with its figure and met or missed."""
    out = []
    for drive in sorted({r["drive"] for r in rows}):
        here = {r["method"]: r for r in rows if r["drive"] == drive}
        ours = here["ours"]
        peers = [here["kiss-icp"], here["small_gicp"]]
        best = min(p["ms_wall"] for p in peers)
        out.append((f"{drive}: time <= 1.5x the faster peer",
                    f"{ours['ms_wall'] / best:.2f}x",
                    ours["ms_wall"] <= 1.5 * best))
        step = min(p["step_mm"] for p in peers)
        out.append((f"{drive}: relative error <= the better peer's",
                    f"{ours['step_mm']:.2f} / {step:.2f} mm",
                    ours["step_mm"] <= step))
        if "drift_pct" in ours:
            drift = min(p["drift_pct"] for p in peers)
            out.append((f"{drive}: drift <= the better peer's",
                        f"{ours['drift_pct']:.4f} / {drift:.4f} %",
                        ours["drift_pct"] <= drift))
        if "step_d2_ratio" in ours:
            r = ours["step_d2_ratio"]
            out.append((f"{drive}: step covariance calibrated [0.5, 2]",
                        f"{r:.2f}", 0.5 <= r <= 2.0))
            r = ours["pose_d2_ratio"]
            out.append((f"{drive}: pose covariance grows as the errors "
                        f"[0.5, 2]", f"{r:.2f}", 0.5 <= r <= 2.0))
        if "ours, no deskew" in here:
            a, b = ours["drift_pct"], here["ours, no deskew"]["drift_pct"]
            out.append((f"{drive}: drift with deskew <= half without",
                        f"{a:.4f} / {b:.4f} %", a <= 0.5 * b))
    if mem:
        out.append((f"memory flat over {mem['frames']} frames",
                    f"{mem['rss_first_mb']:.0f} -> {mem['rss_last_mb']:.0f} "
                    f"MB RSS", mem["flat"]))
    return out


def main() -> int:
    """Run the drives, print and store the results."""
    parser = harness.arguments(__doc__.split("\n")[1])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--memory-frames", type=int, default=3000)
    args = parser.parse_args()
    from lie_registration.clouds import lidar
    frames = 60 if args.quick else args.frames
    methods = {"ours": Ours, "kiss-icp": Kiss, "small_gicp": SmallGicp}
    rows = run_drive("64-beam", lidar.hdl64(), frames,
                     dict(methods, **{"ours, no deskew":
                                      lambda: Ours(deskew=False)}))
    rows += run_drive("16-beam", lidar.vlp16(), frames, methods)
    rows += kitti_smoke(methods)
    mem = memory(300 if args.quick else args.memory_frames) \
        if args.memory_frames else None
    table = harness.markdown_table(rows, COLUMNS, HEADERS)
    targets = "\n".join(f"- {name}: {figure} ({'met' if ok else 'missed'})"
                        for name, figure, ok in verdicts(rows, mem))
    print(table)
    print(targets)
    harness.write_json("bench_odometry", {"rows": rows, "memory": mem,
                                          "quick": args.quick})
    if not args.no_publish:
        text = table + "\n\n" + targets
        for path in (os.path.join(harness.ROOT, "docs", "odometry.md"),
                     harness.RESULTS_MD):
            harness.publish(path, SECTION, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
