"""
``lie-registration map INPUT --output DIR``: many clouds to one map.

INPUT (apps/map_inputs.py) is a bag, a directory of clouds or a batch
manifest.  Each drive goes through the odometry, loose scans are added as
they are, and the loop closures are searched, registered and optimized
(mapping/mapper.py).  The pairwise registrations of the closures run in
this process, on ``--workers`` local processes or, with ``--ray``, as Ray
tasks: the executors of ``lie-registration batch`` (apps/executors.py,
apps/ray_executor.py).

DIR gets the map files of mapping/mapfile.py (map.ply, poses.tum,
poses.kitti, graph.g2o, places.npz), ``trajectory.png`` (the trajectory
before and after the closures, with matplotlib), ``map.json`` (what was
read, the closures, timings, the variance factor) and ``map.params.yaml``
(the configuration used).  DIR follows the one output rule
(clouds/outputs.py): it appears only when complete, from a hidden
directory beside it; an existing DIR is replaced only with
``--overwrite`` and only when it holds nothing but these files.  Exit
status 0, or 1 when INPUT, DIR or the options are refused (before any
work) or nothing could be mapped.
"""

import json
import os
import sys
import time
from pathlib import Path

RECORD = "map.json"
PARAMS = "map.params.yaml"
PLOT = "trajectory.png"


def add_parser(sub) -> None:
    """Add ``map`` to the ``lie-registration`` subcommands."""
    from lie_registration.apps.options import (add_config_options,
                                               add_overwrite, HelpFormatter)
    p = sub.add_parser(
        "map", help="many clouds to one map: odometry, loop closures, a "
        "pose graph (GTSAM)", formatter_class=HelpFormatter,
        description="Build one map from a bag, a directory of clouds or a "
        "batch manifest: odometry edges between consecutive clouds, loop "
        "closures from place descriptors and the current estimate, each "
        "registered and kept only with verdict ok, a pose graph optimized "
        "by GTSAM against wrong closures.  DIR gets map.ply (with per-point "
        "covariances), poses.tum and poses.kitti (one row per cloud), "
        "graph.g2o, places.npz (for localization), trajectory.png, map.json "
        "and map.params.yaml; it appears only when complete.")
    p.add_argument("input", metavar="INPUT", help="rosbag2 bag, directory "
                   "of clouds (PLY/PCD/CSV/NPZ, name order), or a batch "
                   "manifest (bags: drives; pairs: loose scans)")
    p.add_argument("--output", "-o", required=True, metavar="DIR",
                   help="the map directory to write (new)")
    p.add_argument("--unordered", action="store_true", help="a directory "
                   "of loose scans of one site, not a sequence")
    p.add_argument("--topic", help="the bags' cloud topic")
    p.add_argument("--model", choices=("rigid", "similarity"),
                   default="rigid", help="SE(3) edges (LiDAR) or Sim(3) "
                   "(clouds whose scale drifts)")
    p.add_argument("--voxel", type=float, default=0.0, metavar="M",
                   help="voxel of map.ply (0: the registration's)")
    add_config_options(p, "preprocess.voxel_size=0.4")
    e = p.add_argument_group("where the closures' registrations run")
    e.add_argument("--workers", type=int, default=0, metavar="N",
                   help="local worker processes (0: in this process)")
    e.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                   help="as Ray tasks: a local instance on loopback, or a "
                   "running cluster")
    add_overwrite(p, "DIR (a map directory this command wrote)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (it shows only on a terminal)")
    p.set_defaults(func=run)


def is_map_output(path) -> bool:
    """Whether ``path`` is a directory holding only what ``map`` writes."""
    from lie_registration.mapping.mapfile import FILES
    ours = set(FILES) | {RECORD, PARAMS, PLOT}
    return Path(path).is_dir() and all(
        p.is_file() and p.name in ours for p in Path(path).iterdir())


def executor_runner(executor):
    """Return a MapBuilder runner that registers on an executor."""
    from lie_registration.mapping.closures import PairOutcome, register_item

    def run(tasks, clouds, config):
        items = ((t, clouds[t.source], clouds[t.target]) for t in tasks)
        for item, value, failure in executor.run(register_item, items,
                                                 config.to_dict()):
            yield value if failure is None else PairOutcome(
                item[0], "failed", [failure])
    return run


def _executor(args):
    from lie_registration.apps.executors import LocalProcesses
    from lie_registration.apps.ray_executor import RayCluster
    if args.ray is not None:
        return RayCluster(None if args.ray == "local" else args.ray,
                          workers=args.workers or None)
    if args.workers:
        return LocalProcesses(args.workers)
    return None


def build(inputs, cfg, runner=None, progress=None):
    """Return a MapBuilder with every drive, scan and closure of INPUT."""
    from lie_registration.mapping.closures import PairTask
    from lie_registration.mapping.mapper import MapBuilder
    builder = MapBuilder(cfg, runner)
    for drive in inputs.drives:
        bar = _bar(drive.count, drive.name, progress)
        with bar:
            builder.add_drive(drive.clouds(), bar.update)
    first = len(builder.nodes)
    for _, cloud in inputs.scans:
        builder.add_scan(cloud)
    if inputs.pairs:
        builder.add_closures([PairTask(first + t, first + s,
                                       cfg.outer.initial if i is None else i,
                                       "given")
                              for t, s, i in inputs.pairs])
    else:
        builder.close_loops()
    return builder


def _bar(total, name, show):
    from tqdm import tqdm
    if show is None:
        show = sys.stderr.isatty()
    return tqdm(total=total, unit="cloud", desc=name, file=sys.stderr,
                dynamic_ncols=True, disable=not show)


def run(args) -> int:
    """Run ``lie-registration map``; return the exit status."""
    from lie_registration.apps.executors import ExecutorError
    from lie_registration.apps.map_inputs import MapInputError, read_input
    from lie_registration.apps.options import CliError, read_config
    from lie_registration.clouds.outputs import Outputs
    from lie_registration.mapping.mapfile import MapFileError
    from lie_registration.mapping.tangent import GraphInputError
    from lie_registration.rosmsg.bags import BagError
    if args.workers < 0:
        raise CliError(f"--workers must be at least 0, got {args.workers}")
    if not args.voxel >= 0:
        raise CliError(f"--voxel must be >= 0 m, got {args.voxel}")
    cfg = read_config(args, {"estimation.model": args.model})
    outputs = Outputs(inputs=[args.input], overwrite=args.overwrite)
    out = outputs.claim(args.output, "map directory",
                        replaceable=is_map_output)
    try:
        inputs = read_input(args.input, unordered=args.unordered,
                            topic=args.topic,
                            covariance_kind=cfg.covariance.kind)
    except (BagError, MapInputError) as err:
        raise CliError(str(err)) from None
    if not inputs.drives and not inputs.scans:
        raise CliError(f"{args.input}: no clouds to map")
    t0 = time.perf_counter()
    executor = _executor(args)
    show = False if args.no_progress else None
    try:
        if executor is None:
            builder = build(inputs, cfg, progress=show)
        else:
            with executor:
                builder = build(inputs, cfg, executor_runner(executor),
                                progress=show)
    except (BagError, ExecutorError, GraphInputError) as err:
        raise CliError(str(err)) from None
    if not builder.nodes:
        raise CliError(f"{args.input}: no readable cloud "
                       f"({len(inputs.skipped)} skipped)")
    try:
        with outputs:
            record = _write(outputs, out, builder, inputs, cfg, args,
                            time.perf_counter() - t0)
    except MapFileError as err:
        raise CliError(str(err)) from None
    print(_report(record, out))
    return 0


def _write(outputs, out: Path, builder, inputs, cfg, args, seconds
           ) -> dict:
    """Write DIR into its temporary (committed by ``outputs``)."""
    from lie_registration.apps.map_plot import plot_trajectory
    from lie_registration.mapping.mapfile import write_map
    voxel = args.voxel or builder.registration_config(
        next(iter(builder.clouds.values()))).preprocess.voxel_size
    tmp = outputs.temporary(out)
    tmp.mkdir()
    files = write_map(tmp, builder, voxel)
    plotted = plot_trajectory(builder, tmp / PLOT)
    record = _record(builder, inputs, args, seconds, voxel, plotted)
    record["files"] = sorted(os.path.basename(f) for f in files.values()) \
        + ([PLOT] if plotted else [])
    (builder._cfg or cfg).to_yaml(str(tmp / PARAMS))
    with open(tmp / RECORD, "w") as f:
        json.dump(record, f, indent=1)
    return record


def _record(builder, inputs, args, seconds, voxel, plotted) -> dict:
    import numpy as np
    s, sol = builder.stats, builder.solution
    failed = sum(n.status == "failed" for n in builder.nodes)
    return {"input": os.path.abspath(args.input), "kind": inputs.kind,
            "model": builder.model, "clouds": len(builder.nodes),
            "drives": len(inputs.drives), "scans": len(inputs.scans),
            "keyframes": len(builder.clouds),
            "odometry_failed": int(failed), "skipped": inputs.skipped,
            "closures": {"candidates": s.candidates,
                         "accepted": s.accepted,
                         "rejected_by_verdict": s.rejected_by_verdict,
                         "rejected_by_graph": s.rejected_by_graph},
            "parts": len(sol.anchors), "variance_factor":
            float(sol.variance_factor) if np.isfinite(sol.variance_factor)
            else None, "voxel": float(voxel), "seconds": float(seconds),
            "stage_seconds": dict(s.seconds),
            "trajectory_plot": bool(plotted)}


def _report(r: dict, out: Path) -> str:
    c = r["closures"]
    lines = [f"{r['clouds']} clouds ({r['drives']} drives, {r['scans']} "
             f"loose scans), {r['keyframes']} keyframes, "
             f"{r['odometry_failed']} odometry steps failed, "
             f"{len(r['skipped'])} inputs skipped",
             f"closures: {c['candidates']} candidates, {c['accepted']} "
             f"accepted, {c['rejected_by_verdict']} rejected by the verdict, "
             f"{c['rejected_by_graph']} by the graph; {r['parts']} "
             f"part{'s' if r['parts'] != 1 else ''}",
             f"{r['seconds']:.1f} s; wrote {out}: "
             + ", ".join(r["files"] + [RECORD, PARAMS])]
    if not r["trajectory_plot"]:
        lines.append(f"{PLOT} not written: matplotlib is not installed")
    return "\n".join(lines)
