#!/usr/bin/env python3
"""
Mapping: loop closures, wrong closures, pose covariances, localization.

Simulated drives through the ray-cast town (clouds/drive.py; HDL-64, 1 m
a frame, snapshot scans): the figure eight twice (605 frames, 599 m a lap
pass, ending where it started: the start revisited at 299 m and 599 m).

1. closure: our map (odometry edges, closures, GTSAM) against the
   odometry alone and against Open3D's multiway registration (its
   tutorial recipe, peers.open3d_multiway) on the same clouds and the same
   candidate pairs; end-to-end position error (the last frame against the
   first), RMS and largest error; time of each pipeline (timed runs on
   the first TIMING_FRAMES frames, interleaved, medians).
2. wrong closures: WRONG_SHARE of the candidates registered to a wrong
   keyframe on purpose (through the verdict), and the same share of wrong
   edges put straight into the graph (the verdict bypassed); the map's
   errors against the map without them.
3. pose covariances after optimization: d^2 of every pose's error against
   its marginal covariance, over Monte Carlo drives (noise seeds), median
   over the chi-square median (6 dof).
4. localization: a second drive of the same streets (another seed, started
   137 m along the route 50 s later) against the first drive's saved map,
   from an unknown start: error of every frame after the first fix.
5. two drives merged: both drives in one graph, the second placed by
   closures between the drives (place descriptors); errors of both in the
   first drive's frame.

``--quick``: the block route at 2 m a frame, shorter second drive, two
Monte Carlo drives, one timed run.  ``--mc N`` and ``--second FRAMES``
shrink the full plan (fewer Monte Carlo drives, a shorter second drive)
where the whole of it cannot run.  Drives are cast once into --cache (a
temporary directory by default), with their odometry.
"""

import os
import shutil
import tempfile
import time

import numpy as np

import harness
import map_drives as md
import peers
from lie_registration.clouds import drive, lidar, streets
from lie_registration.mapping.closures import run_in_process
from lie_registration.mapping.localize import Localizer
from lie_registration.mapping.mapfile import read_map, write_map
from lie_registration.mapping.mapper import MapBuilder
from lie_registration.registration.config import RegistrationConfig

WRONG_SHARE = 0.2
TIMING_FRAMES = 60
FULL = dict(route="figure8", frames=605, speed=10.0, second=300, mc=4)
QUICK = dict(route="block", frames=152, speed=20.0, second=40, mc=1)


def _config() -> RegistrationConfig:
    cfg = RegistrationConfig()
    cfg.estimation.model = "rigid"
    return cfg


def _drives(cache, town, plan):
    """Cast the first drive, the Monte Carlo drives and the second one."""
    def make(seed, frames, start=0.0, time0=0.0):
        return drive.Drive(town, lidar.hdl64(), route=plan["route"],
                           frames=frames, speed=plan["speed"], seed=seed,
                           distortion=False, start=start, time0=time0)
    names = {"first": make(0, plan["frames"])}
    for k in range(plan["mc"]):
        names[f"mc{k + 1}"] = make(100 + k, plan["frames"])
    names[f"second-{plan['second']}"] = make(1, plan["second"], start=137.0,
                                             time0=50.0)
    for name, dr in names.items():
        t0 = time.perf_counter()
        cache.cast(name, dr)
        print(f"cast {name}: {len(dr)} frames, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    return list(names)


def _map(cache, name, steps, runner=None):
    b = MapBuilder(_config(), runner)
    md.replay(b, cache, name, steps)
    t0 = time.perf_counter()
    b.close_loops()
    return b, time.perf_counter() - t0


def closure_row(cache, steps, odo_seconds):
    """Row 1: ours, the odometry alone and Open3D multiway."""
    truth = md.relative(cache.truth("first"))
    ours, seconds = _map(cache, "first", steps)
    loops = sorted(ours._tried)
    voxel = ours.registration_config(cache.cloud("first", 0)
                                     ).preprocess.voxel_size
    points = [c.points for c in cache.clouds("first")]
    t0 = time.perf_counter()
    o3d_poses, _ = peers.open3d_multiway(points, voxel, loops)
    o3d_seconds = time.perf_counter() - t0
    rows = {"odometry": md.trajectory_errors(ours.initial, truth),
            "ours": md.trajectory_errors(ours.poses, truth),
            "open3d_multiway": md.trajectory_errors(o3d_poses, truth)}
    rows["odometry"]["seconds"] = odo_seconds
    rows["ours"]["seconds"] = odo_seconds + seconds
    rows["open3d_multiway"]["seconds"] = o3d_seconds
    s = ours.stats
    info = {"candidates": s.candidates, "accepted": s.accepted,
            "rejected_by_verdict": s.rejected_by_verdict,
            "rejected_by_graph": s.rejected_by_graph,
            "variance_factor": ours.solution.variance_factor,
            "drift_rad_per_m": {str(k): v.tolist() for k, v in
                                ours.solution.drift.items()},
            "voxel": voxel, "loops": len(loops)}
    return rows, info, ours


def timing_row(cache, repeats, voxel):
    """Interleaved timed runs of both pipelines on the first frames."""
    frames = range(min(TIMING_FRAMES, len(cache.truth("first"))))
    clouds = [cache.cloud("first", i) for i in frames]
    points = [c.points for c in clouds]

    def ours():
        b = MapBuilder(_config())
        b.add_drive(clouds)
        b.close_loops()
        return b

    def theirs():
        return peers.open3d_multiway(points, voxel, [])
    t = harness.compare({"ours": ours, "open3d_multiway": theirs},
                        repeats=repeats, warmup=0 if repeats == 1 else 1)
    return {k: v.to_dict() for k, v in t.items()}, harness.ratio(t)


def wrong_runner(share, keyframes, rng, log):
    """Register a share of the tasks to a wrong keyframe on purpose."""
    def run(tasks, clouds, config):
        for task in tasks:
            target = task.target
            if rng.random() < share:
                far = [k for k in keyframes if abs(k - task.target) > 50
                       and abs(k - task.source) > 50]
                target = int(rng.choice(far))
                log.append(task)
            out = next(run_in_process([task], {**clouds, task.target:
                                               clouds[target]}, config))
            out.task.wrong = target != task.target
            yield out
    return run


def wrong_rows(cache, steps, clean, rng):
    """Row 2: wrong closures through the verdict and straight into it."""
    truth = md.relative(cache.truth("first"))
    keys = sorted(clean.clouds)
    log = []
    via, _ = _map(cache, "first", steps, wrong_runner(WRONG_SHARE, keys,
                                                      rng, log))
    passed = sum(o.ok and o.task.wrong for o in via.outcomes)
    kept = sum(ok and e.kind == "loop" and _wrong_edge(via, e)
               for e, ok in zip(via.graph.edges, via.solution.inlier))
    # The verdict bypassed: wrong edges with a good closure's covariance.
    forced = MapBuilder(_config())
    md.replay(forced, cache, "first", steps)
    good = [o for o in clean.outcomes if o.ok]
    for o in good:
        forced.graph.add_edge(o.task.target, o.task.source, o.estimate,
                              "loop")
    n_bad = max(1, int(round(WRONG_SHARE * len(good) / (1 - WRONG_SHARE))))
    first_bad = len(forced.graph.edges)
    for o in rng.choice(good, size=n_bad):
        # The closure's measurement, claimed between the wrong keyframes.
        j = int(rng.choice([k for k in keys if abs(k - o.task.source) > 50
                            and abs(k - o.task.target) > 50]))
        forced.graph.add_edge(j, o.task.source, o.estimate, "loop")
    forced.optimize()
    kept_bad = int(np.sum(forced.solution.inlier[first_bad:]))
    return {"none": md.trajectory_errors(clean.poses, truth),
            "via_registration": dict(md.trajectory_errors(via.poses, truth),
                                     injected=len(log), passed_verdict=passed,
                                     kept_by_graph=int(kept)),
            "into_graph": dict(md.trajectory_errors(forced.poses, truth),
                               injected=n_bad, kept_by_graph=kept_bad)}


def _wrong_edge(builder, edge) -> bool:
    return any(o.task.wrong and o.task.target == edge.target
               and o.task.source == edge.source for o in builder.outcomes)


def calibration_row(cache, names, steps_of, first):
    """Row 3: d^2 of the optimized poses over Monte Carlo drives."""
    from scipy.stats import chi2
    d2, per_drive = [], []
    for name in names:
        b = first if name == "first" else _map(cache, name,
                                               steps_of(name))[0]
        v = md.pose_d2(b.poses, md.relative(cache.truth(name)))
        d2.extend(v)
        per_drive.append(float(np.median(v) / chi2.median(6)))
    summary = harness.d2_summary(d2, 6)
    summary["ratio"] = summary["median_d2"] / summary["chi2_median"]
    summary["per_drive_ratio"] = per_drive
    summary["drives"] = len(names)
    return summary


def localization_row(cache, ours, steps, directory):
    """Row 4: the second drive localized in the first drive's saved map."""
    write_map(directory, ours, ours.registration_config(
        cache.cloud("first", 0)).preprocess.voxel_size)
    loc = Localizer(read_map(directory), _config())
    world = cache.truth("first")[0]
    name = f"second-{len(steps)}"
    truth = cache.truth(name)
    errors, first_fix, seconds = [], None, []
    for k, (cloud, step) in enumerate(zip(cache.clouds(name), steps)):
        t0 = time.perf_counter()
        out = loc.localize(cloud, step.motion if k else None)
        seconds.append(time.perf_counter() - t0)
        if first_fix is None and out.fixed:
            first_fix = k
        if first_fix is not None:
            est = world @ out.pose.matrix() if out.pose is not None else None
            errors.append(np.inf if est is None else float(
                np.linalg.norm(est[:3, 3] - truth[k][:3, 3])))
    errors = np.array(errors)
    return {"frames": len(truth), "first_fix": first_fix,
            "max_m": float(errors.max()) if len(errors) else float("nan"),
            "median_m": float(np.median(errors)) if len(errors) else
            float("nan"), "within_0.2m": int(np.sum(errors <= 0.2)),
            "after_fix": int(len(errors)),
            "median_ms": 1e3 * float(np.median(seconds))}


def merge_row(cache, steps_first, steps_second):
    """Row 5: both drives in one graph, the second placed by closures."""
    b = MapBuilder(_config())
    md.replay(b, cache, "first", steps_first)
    second = f"second-{len(steps_second)}"
    md.replay(b, cache, second, steps_second)
    b.close_loops()
    n = len(steps_first)
    origin = cache.truth("first")[0]
    truth = np.concatenate([md.relative(cache.truth("first")),
                            md.relative(cache.truth(second), origin)])
    first = md.trajectory_errors(b.poses[:n], truth[:n])
    second = md.trajectory_errors(b.poses[n:], truth[n:])
    s = b.stats
    return {"parts": len(b.solution.anchors), "first": first,
            "second": second, "accepted": s.accepted,
            "candidates": s.candidates,
            "rejected_by_graph": s.rejected_by_graph}


def _table(r, plan) -> str:
    c = r["closure"]
    o, ours, o3d = c["odometry"], c["ours"], c["open3d_multiway"]
    t = r["timing"]
    w, cal, loc, m = r["wrong"], r["calibration"], r["localization"], \
        r["merge"]
    lines = [
        f"Drive: {plan['route']}, {plan['frames']} frames, "
        f"{o['path_m']:.0f} m, HDL-64 snapshot scans; load average "
        f"{r['load']:.1f}.", "",
        "| | end-to-end error | % of path | RMS | largest | time |",
        "|---|---:|---:|---:|---:|---:|"]
    for name, e in (("odometry", o), ("ours (closures, GTSAM)", ours),
                    ("Open3D multiway", o3d)):
        lines.append(f"| {name} | {100 * e['end_m']:.2f} cm | "
                     f"{e['end_percent']:.4f} % | {100 * e['rms_m']:.2f} cm "
                     f"| {100 * e['max_m']:.2f} cm | {e['seconds']:.0f} s |")
    tm = t["medians"]
    lines += ["", f"Timed on the first {TIMING_FRAMES} frames, interleaved, "
              f"median of {t['repeats']}: ours {tm['ours']:.1f} s, Open3D "
              f"{tm['open3d_multiway']:.1f} s (ratio {t['ratio']:.2f}).", "",
              "| target | measured | met |", "|---|---|---|"]

    def row(target, measured, ok):
        lines.append(f"| {target} | {measured} | {'yes' if ok else 'no'} |")
    row("end-to-end error after closure <= 0.1 % of path",
        f"{ours['end_percent']:.4f} %", ours["end_percent"] <= 0.1)
    ratio = o["end_m"] / max(ours["end_m"], 1e-12)
    row("<= a fifth of the odometry's", f"{ratio:.1f}x smaller", ratio >= 5)
    row("lower error than Open3D multiway (end, RMS)",
        f"{100 * ours['end_m']:.2f} / {100 * o3d['end_m']:.2f} cm, "
        f"{100 * ours['rms_m']:.2f} / {100 * o3d['rms_m']:.2f} cm",
        ours["end_m"] < o3d["end_m"] and ours["rms_m"] < o3d["rms_m"])
    row("at no more time than Open3D multiway",
        f"ratio {t['ratio']:.2f} (whole drive: {ours['seconds']:.0f} / "
        f"{o3d['seconds']:.0f} s)", t["ratio"] <= 1.0)
    for key, label in (("via_registration", "through the verdict"),
                       ("into_graph", "straight into the graph")):
        v = w[key]
        row(f"{int(100 * WRONG_SHARE)} % wrong closures ({label}): map no "
            f"worse than with none",
            f"RMS {100 * v['rms_m']:.2f} vs {100 * w['none']['rms_m']:.2f} "
            f"cm; {v['injected']} injected, {v['kept_by_graph']} kept",
            v["rms_m"] <= w["none"]["rms_m"] * 1.05 + 1e-3)
    row("pose covariances: median d^2 / chi2 median in [0.5, 2]",
        f"{cal['ratio']:.2f} over {cal['drives']} drives ({cal['runs']} "
        f"poses)", 0.5 <= cal["ratio"] <= 2.0)
    row("localization from an unknown start: <= 0.2 m after the first fix",
        f"fix at frame {loc['first_fix']}, largest {loc['max_m']:.3f} m, "
        f"{loc['within_0.2m']} / {loc['after_fix']} frames",
        loc["first_fix"] is not None and loc["max_m"] <= 0.2)
    row("two drives merged: one part, errors as above",
        f"{m['parts']} part(s); second drive RMS "
        f"{100 * m['second']['rms_m']:.2f} cm, largest "
        f"{100 * m['second']['max_m']:.2f} cm",
        m["parts"] == 1 and m["second"]["max_m"] <= 0.2)
    return "\n".join(lines)


def main() -> None:
    """Run the five studies; print, store and publish the table."""
    parser = harness.arguments(__doc__.splitlines()[1], repeats=5)
    parser.add_argument("--cache", help="directory for the cast drives "
                        "(kept; default: a temporary one, removed)")
    parser.add_argument("--mc", type=int, help="Monte Carlo drives "
                        "besides the first (default: the plan's)")
    parser.add_argument("--second", type=int, help="frames of the second "
                        "drive (default: the plan's)")
    args = parser.parse_args()
    plan = dict(QUICK if args.quick else FULL)
    for key in ("mc", "second"):
        if getattr(args, key) is not None:
            plan[key] = getattr(args, key)
    repeats = 1 if args.quick else args.repeats
    cache_dir = args.cache or tempfile.mkdtemp(prefix="bench_map.")
    try:
        cache = md.DriveCache(os.path.join(
            cache_dir, "{route}-{frames}-{speed:g}".format(**plan)))
        town = streets.street_world(seed=0)
        names = _drives(cache, town, plan)
        steps, seconds = {}, {}

        def steps_of(name):
            if name not in steps:
                steps[name], seconds[name] = md.odometry_steps(
                    cache, name, _config())
            return steps[name]
        rows, info, ours = closure_row(cache, steps_of("first"), 0.0)
        rows["odometry"]["seconds"] = seconds["first"]
        rows["ours"]["seconds"] += seconds["first"]
        print("closure", rows, info, flush=True)
        timings, ratio = timing_row(cache, repeats, info["voxel"])
        rng = np.random.default_rng(0)
        result = {
            "plan": plan, "load": harness.load_average(), "closure": rows,
            "closure_info": info,
            "timing": {"repeats": repeats, "ratio": ratio, "runs": timings,
                       "medians": {k: v["median_s"]
                                   for k, v in timings.items()}},
            "wrong": wrong_rows(cache, steps_of("first"), ours, rng)}
        print("wrong", result["wrong"], flush=True)
        mc = ["first"] + [n for n in names if n.startswith("mc")]
        result["calibration"] = calibration_row(cache, mc, steps_of, ours)
        print("calibration", result["calibration"], flush=True)
        with tempfile.TemporaryDirectory() as saved:
            result["localization"] = localization_row(
                cache, ours, steps_of(f"second-{plan['second']}"), saved)
        print("localization", result["localization"], flush=True)
        result["merge"] = merge_row(cache, steps_of("first"),
                                    steps_of(f"second-{plan['second']}"))
        result["odometry_seconds"] = seconds
    finally:
        if not args.cache:
            shutil.rmtree(cache_dir, ignore_errors=True)
    harness.report("bench_map", args, result, _table(result, plan),
                   heading="Mapping", docs="mapping.md")


if __name__ == "__main__":
    main()
