#!/usr/bin/env python3
"""
Speed: register() with the verdict and the covariance, beside small_gicp.

Same raw points, same process, the methods interleaved (harness.compare:
medians of ``--repeats`` warm runs, the load average beside each row), one
thread each (``outer.threads = 1``: KISS-ICP and the KD-tree queries; BLAS
is held at one thread by register() itself):

* ``ours``: ``register(source, target, cfg)``, the default configuration
  (the voxel derived from the target), verdict and covariance included;
* ``small_gicp``: ``small_gicp.align(target, source, "GICP",
  downsampling_resolution=voxel, num_threads=1)`` (its own voxel grid,
  k = 10 covariances, KD-tree), max correspondence distance 1 m.

Cases: the KITTI pair of ../shared/data (peer at 0.25 m), a 100k-point
street pair (peers.drive_pair: simulated 64-beam scans, 1730 azimuth
steps, two frames of a drive 1 m and 0.6 deg apart; peer at 0.5 m), a
64-beam scan pair of about 65k points (1152 azimuth steps; peer at
0.5 m), and the sequential case: each 64-beam frame of the drive
registered to the previous one with one KissFrontEnd, as the node's
sequential mode does (the last source prepared is the next target; no
peer).  Errors in harness's convention beside the times.

The stage budget: the median seconds of each stage of
``RegistrationResult.timing`` and its share of the total, per case, with
the uncertainty's sampling terms (``sampling_terms``, a part of it).
``--before FILE`` prints the stage budget of an earlier run (its JSON)
beside this one's.  Writes benchmarks/results/bench_speed.json and
publishes the tables to docs/speed.md and benchmarks/RESULTS.md
(harness.report).  ``--curve`` instead: the error against the number of
points the ML stage sees, registering the KITTI pair and the 64-beam pair
at a range of voxels (what the derived voxel trades), as a section of its
own (results/bench_speed_curve.json), which the run without it leaves as
it is.
"""

import json
import sys

import numpy as np

import harness
import peers

from lie_registration.registration import defaults
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.correspondence import KissFrontEnd
from lie_registration.registration.pipeline import register

VOXELS = (0.1, 0.137, 0.18, 0.25, 0.35, 0.5)
STAGES = ("preprocess", "pair_model", "kiss_icp", "association",
          "estimation", "uncertainty", "verdict")
# Parts of a stage, shown beside it (not in "other"'s sum).
PARTS = ("sampling_terms",)


def drive(frames: int, azimuth_steps: int):
    """Return 64-beam scans of the drive and the motions between them."""
    scans, poses = peers.drive_scans(frames, azimuth_steps=azimuth_steps)
    rel = [np.linalg.inv(poses[k]) @ poses[k + 1] for k in range(frames - 1)]
    return scans, rel


def config() -> RegistrationConfig:
    """Return the default configuration on one thread."""
    cfg = RegistrationConfig()
    cfg.outer.threads = 1
    return cfg


def pair_case(name, source, target, truth, peer_voxel, repeats):
    """Time ours and small_gicp on one pair; return a row."""
    cfg = config()
    results = []

    def ours():
        res = register(source, target, cfg)
        results.append(res)
        return res
    peer = peers.small_gicp_gicp(peer_voxel, 1)
    load = harness.load_average()
    t = harness.compare({"ours": ours, "small_gicp": lambda: peer(
        source, target)[0]}, repeats)
    res = t["ours"].result
    return {"case": name, "points": [len(source), len(target)],
            "ours_ms": 1e3 * t["ours"].median,
            "peer_ms": 1e3 * t["small_gicp"].median,
            "ratio": harness.ratio(t, "ours", "small_gicp"),
            "peer": f"small_gicp GICP {peer_voxel:g} m", "peer_params":
            peer.params,
            "status": res.status, "voxel": res.config.preprocess.voxel_size,
            "ml_points": [res.num_source, res.num_target],
            "errors": harness.pose_errors(res.estimate, truth),
            "peer_errors": harness.pose_errors(t["small_gicp"].result, truth),
            "stages": stage_budget(results[1:]),
            "load": [load, harness.load_average()],
            "timing": {k: v.to_dict() for k, v in t.items()}}


def sequential_case(frames, repeats):
    """Register each 64-beam frame to the previous one, one front end."""
    scans, rel = drive(frames, 1152)
    cfg, _ = defaults.derive(config(), scans[0])
    load = harness.load_average()
    walls, results, errs = [], [], []
    for rep in range(repeats + 1):
        front = KissFrontEnd(cfg)
        for k in range(1, frames):
            res, wall, _ = harness.timed(register, scans[k], scans[k - 1],
                                         cfg, front_end=front)
            if rep:                     # the first pass warms up
                walls.append(wall)
                results.append(res)
                errs.append(harness.pose_errors(res.estimate, rel[k - 1]))
    return {"case": "64-beam frames in sequence", "points":
            [len(scans[1]), len(scans[0])], "ours_ms": 1e3 * np.median(walls),
            "p95_ms": 1e3 * float(np.percentile(walls, 95)),
            "status": ",".join(sorted({r.status for r in results})),
            "voxel": cfg.preprocess.voxel_size,
            "ml_points": [results[0].num_source, results[0].num_target],
            "errors": {k: float(np.median([e[k] for e in errs]))
                       for k in errs[0]},
            "stages": stage_budget(results),
            "load": [load, harness.load_average()]}


def stage_budget(results) -> dict:
    """Median seconds of each stage and its share of the median total."""
    total = float(np.median([r.timing["total"] for r in results]))
    out = {"total_ms": 1e3 * total}
    for stage in STAGES + PARTS:
        v = float(np.median([r.timing.get(stage, 0.0) for r in results]))
        out[stage] = {"ms": 1e3 * v, "share": v / total}
    named = sum(out[s]["ms"] for s in STAGES)
    out["other"] = {"ms": out["total_ms"] - named,
                    "share": 1.0 - named / out["total_ms"]}
    return out


def cases_table(rows) -> str:
    """Return the Markdown table of the cases."""
    lines = ["| case | points | ML points | ours (ms) | peer | peer (ms) | "
             "ours / peer | error ours (mm, deg) | error peer (mm, deg) | "
             "status | load |",
             "|---|---:|---:|---:|---|---:|---:|---:|---:|---|---:|"]
    for r in rows:
        e, p = r["errors"], r.get("peer_errors")
        ours = f"{r['ours_ms']:.1f}"
        if "p95_ms" in r:
            ours += f" (p95 {r['p95_ms']:.1f})"
        peer = ["-"] * 4 if p is None else [
            r["peer"], f"{r['peer_ms']:.1f}", f"{r['ratio']:.2f}",
            f"{1e3 * p['translation_m']:.1f}, {p['rotation_deg']:.3f}"]
        cells = [r["case"], f"{r['points'][0]:,}", f"{r['ml_points'][0]:,}",
                 ours] + peer[:3] + [
            f"{1e3 * e['translation_m']:.1f}, {e['rotation_deg']:.3f}",
            peer[3], r["status"], f"{r['load'][0]:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def budget_table(rows, before=None) -> str:
    """Return the stage budget (ms and share), with an earlier run's."""
    old = {r["case"]: r["stages"] for r in (before or {}).get("rows", [])}
    columns = STAGES + PARTS + ("other",)
    head = "| case | " + " | ".join(STAGES + tuple(
        f"({p} of uncertainty)" for p in PARTS) + ("other", "total")) + " |"
    lines = [head, "|---|" + "---:|" * (len(columns) + 1)]
    for r in rows:
        for label, st in (("before", old.get(r["case"])),
                          ("", r["stages"])):
            if st is None:
                continue
            cells = [f"{st[s]['ms']:.1f} ({100 * st[s]['share']:.0f} %)"
                     if s in st else "-" for s in columns]
            name = r["case"] + (f", {label}" if label else "")
            lines.append(f"| {name} | " + " | ".join(cells)
                         + f" | {st['total_ms']:.1f} |")
    return "\n".join(lines)


def curve(voxels, repeats) -> list:
    """Errors and time against the points the ML stage sees (--curve)."""
    out = []
    scans, rel = drive(2, 1152)
    cases = [("64-beam scan pair", scans[1], scans[0], rel[0])]
    pair = harness.kitti_pair()
    if pair is not None:
        cases.insert(0, ("KITTI pair", *pair))
    for name, source, target, truth in cases:
        for voxel in voxels:
            cfg = config()
            cfg.preprocess.voxel_size = voxel
            t = harness.compare({"ours": lambda: register(source, target,
                                                          cfg)}, repeats)
            res = t["ours"].result
            e = harness.pose_errors(res.estimate, truth)
            sd = res.estimate.standard_deviations
            out.append({"case": name, "voxel": voxel,
                        "ml_points": res.num_source,
                        "ms": 1e3 * t["ours"].median,
                        "translation_mm": 1e3 * e["translation_m"],
                        "rotation_deg": e["rotation_deg"],
                        "sd_translation_mm": 1e3 * float(
                            np.linalg.norm(sd[3:6])),
                        "status": res.status,
                        "load": harness.load_average()})
    return out


def curve_table(rows) -> str:
    """Return the --curve rows as a Markdown table."""
    return harness.markdown_table(
        rows, ["case", "voxel", "ml_points", "ms", "translation_mm",
               "rotation_deg", "sd_translation_mm", "status", "load"],
        ["case", "voxel (m)", "ML points", "ms", "error (mm)",
         "error (deg)", "reported sd (mm)", "status", "load"])


def main(argv=None) -> int:
    """Run the cases, print and publish the tables, write the JSON."""
    p = harness.arguments(__doc__.splitlines()[1])
    p.add_argument("--frames", type=int, default=8,
                   help="frames of the sequential case")
    p.add_argument("--before", help="an earlier bench_speed.json whose "
                   "stage budget to print beside this one's")
    p.add_argument("--curve", action="store_true",
                   help="instead: the error against the ML stage's points")
    args = p.parse_args(argv)
    repeats = 3 if args.quick else args.repeats
    if args.curve:
        rows = curve(VOXELS, repeats)
        harness.report("bench_speed_curve", args, {"curve": rows},
                       f"Medians of {repeats} runs, one thread, the voxel "
                       f"set.\n\n{curve_table(rows)}\n",
                       "Error against the points of the ML stage", "speed.md",
                       "bench_speed.py --curve")
        return 0
    rows = []
    pair = harness.kitti_pair()
    if pair is not None:
        rows.append(pair_case("KITTI pair", *pair, 0.25, repeats))
    scans, rel = drive(2, 1730)
    rows.append(pair_case("100k-point street pair", scans[1], scans[0],
                          rel[0], 0.5, repeats))
    scans, rel = drive(2, 1152)
    rows.append(pair_case("64-beam scan pair", scans[1], scans[0], rel[0],
                          0.5, repeats))
    rows.append(sequential_case(4 if args.quick else args.frames,
                                max(1, repeats // 3)))
    before = None
    if args.before:
        with open(args.before) as f:
            before = json.load(f)
    text = (f"Medians of {repeats} interleaved runs, one thread each.\n\n"
            f"{cases_table(rows)}\n\nStage budget, ms (share of the "
            f"total):\n\n{budget_table(rows, before)}\n")
    payload = {"repeats": repeats, "rows": rows}
    harness.report("bench_speed", args, payload, text,
                   "register() beside small_gicp, stage budget", "speed.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
