"""
The demo: a generated bag through the node, over DDS, and a table of results.

``make demo`` / ``lie-registration demo`` / ``python -m
lie_registration.apps.demo``:

1. apps/demo_bag.py writes the demo bag: a simulated street seen by a
   LiDAR and a stereo rig, pairs with known similarities (some scaled),
   the truth of each pair on ``/demo/truth``;
2. ``run_demo`` starts RegistrationNode in this process with the default
   parameters (but a worker queue that holds every pair, so that a slow
   machine drops none), replays the bag into it through DDS (ros/replay.py),
   collects its outputs and prints, per pair, the estimated against the
   true rotation, translation and scale, sigma_hat and the node's latency
   (from the completing cloud's arrival to the outputs).
3. Then the GPS example (examples/gps_istanbul.py: N&K's Table 2).

``--bag PATH`` keeps the bag: an existing PATH is refused unless
``--overwrite``, and even then replaced only if it is a bag
(clouds/outputs.py).  DDS stays on this machine: the demo sets
ROS_AUTOMATIC_DISCOVERY_RANGE to LOCALHOST (and a ROS_DOMAIN_ID of its own
when none is set) before it creates its rclpy context.
"""

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np

from lie_registration.apps.demo_bag import (BAG_NAME, read_truth,
                                            truth_estimate, write_demo_bag)
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate


# ---------------------------------------------------------------------------
# Comparison and the table
# ---------------------------------------------------------------------------

def errors(estimate: SimilarityEstimate, truth: SimilarityEstimate) -> dict:
    """Return rotation (deg), translation (m) and scale errors."""
    angle = so3.axis_angle(estimate.rotation.T @ truth.rotation)[1]
    return {"rotation_deg": math.degrees(angle),
            "translation_m": float(np.linalg.norm(
                estimate.translation - truth.translation)),
            "scale": float(estimate.scale - truth.scale)}


def _vec(v) -> str:
    return "[" + " ".join(f"{x:+8.4f}" for x in v) + "]"


# (title, unit, width) of the table's columns after "# sensor row".
_COLUMNS = (("rotation", "(deg)", 9), ("translation", "(m)", 29),
            ("scale", "", 9), ("rot err", "(deg)", 8),
            ("trans err", "(mm)", 9), ("scale err", "", 9),
            ("sigma_hat", "", 9), ("latency", "(ms)", 8))


def _row(lead: str, cells: Sequence[str]) -> str:
    return lead + "  ".join(
        f"{c:^{w}}" if title == "translation" else f"{c:>{w}}"
        for c, (title, _, w) in zip(cells, _COLUMNS))


def format_table(truth: Sequence[dict], results: dict) -> str:
    """
    Return the per-pair table: estimate vs truth, errors, sigma_hat, latency.

    ``results`` maps a stamp to (SimilarityEstimate, diagnostics values).
    Two rows per pair: the node's estimate with its errors, then the truth
    with the pair's description.
    """
    lead = f"{'#':>2}  {'sensor':6}  {'':4}  "
    lines = [_row(lead, [c[0] for c in _COLUMNS]),
             _row(" " * len(lead), [c[1] for c in _COLUMNS])]
    lines.append("-" * len(lines[0]))
    for rec in truth:
        true = truth_estimate(rec)
        got = results.get(rec["stamp_ns"])
        first = f"{rec['index']:>2}  {rec['kind']:6}  {'est':4}  "
        if got is None:
            lines.append(first + "no output (the pair failed or was "
                         "dropped)")
        else:
            est, diag = got
            err = errors(est, true)
            lines.append(_row(first, [
                f"{math.degrees(so3.axis_angle(est.rotation)[1]):.4f}",
                _vec(est.translation), f"{est.scale:.6f}",
                f"{err['rotation_deg']:.4f}",
                f"{1e3 * err['translation_m']:.1f}",
                f"{err['scale']:+.1e}", diag.get("sigma_hat", "?"),
                diag.get("latency_ms", "?")]))
        lines.append(_row(f"{'':2}  {'':6}  {'true':4}  ", [
            f"{math.degrees(so3.axis_angle(true.rotation)[1]):.4f}",
            _vec(true.translation), f"{true.scale:.6f}"])
            + "  " + rec["label"])
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# Running it
# ---------------------------------------------------------------------------

def isolate_dds() -> None:
    """Keep DDS discovery on this machine (before any rclpy context)."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ROS_STATIC_PEERS"] = ""
    os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100 + 1))


def gps_example() -> Optional[Path]:
    """Return examples/gps_istanbul.py of the source tree, if present."""
    path = Path(__file__).resolve().parents[2] / "examples" / "gps_istanbul.py"
    return path if path.is_file() else None


def run_gps_example(out=None) -> bool:
    """Run the GPS Istanbul example's main(); False if it is not there."""
    import contextlib
    import importlib.util

    out = out or sys.stdout
    path = gps_example()
    if path is None:
        print("(examples/gps_istanbul.py is not installed with the package; "
              "run it from a source checkout)", file=out)
        return False
    spec = importlib.util.spec_from_file_location("gps_istanbul", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    with contextlib.redirect_stdout(out):
        module.main()
    return True


def run_demo(bag: Optional[str] = None, *, rate: float = 1.0,
             gps: bool = True, generate_only: bool = False,
             overwrite: bool = False, out=None) -> int:
    """
    Generate the bag, run the node on it through DDS, print the table.

    ``bag``: where to write (and keep) the demo bag, refused if it exists
    unless ``overwrite`` (and then only a bag is replaced); default a
    temporary directory that is removed at the end.  Returns the exit
    status: 0 when every pair came out of the node.  ``out``: where to
    print (default sys.stdout).
    """
    out = out or sys.stdout
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="lie_registration_demo_") as tmp:
        path = Path(bag) if bag else Path(tmp) / BAG_NAME
        pairs = write_demo_bag(path, overwrite=overwrite)
        size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
        kinds = {k: sum(p.kind == k for p in pairs)
                 for k in ("lidar", "stereo")}
        print(f"demo bag: {path} ({size / 1e6:.1f} MB, {len(pairs)} pairs: "
              f"{kinds['lidar']} LiDAR, {kinds['stereo']} stereo; "
              f"generated in {time.perf_counter() - t_start:.1f} s)",
              file=out)
        if generate_only:
            return 0
        isolate_dds()
        from lie_registration.rosmsg.node_config import NodeConfig
        from lie_registration.ros.online import replay_through_node

        # The defaults, except that a slow machine must not drop pairs
        # while the first registration warms up (newest pairs win).
        config = NodeConfig()
        config.set("node.worker_queue", max(2, len(pairs)))
        print(f"registration_node (default parameters, node.worker_queue="
              f"{config.node.worker_queue}) <- bag_replay at rate {rate:g}, "
              f"through DDS ...", file=out, flush=True)
        t_run = time.perf_counter()
        run = replay_through_node(path, config, rate=rate,
                                  expected=len(pairs))
        truth = read_truth(path)
    results = {o.stamp_ns: (o.estimate(), o.diagnostics)
               for o in run.outputs}
    print(f"{len(run.outputs)} of {len(pairs)} pairs registered in "
          f"{time.perf_counter() - t_run:.1f} s ({run.replay.messages} "
          f"clouds replayed)\n", file=out)
    print(format_table(truth, results), file=out)
    print("rotation: the angle of R; rot err: the angle of R_est^T R_true; "
          "trans err: |t_est - t_true|;\nsigma_hat: sqrt(2 J / (3N - 7)), "
          "the residuals against their modelled covariances (1: as "
          "modelled);\nlatency: from the arrival of the pair's second cloud "
          "to the outputs, in the node.\n", file=out, flush=True)
    for err in run.errors:
        print(f"node error: {err.get('error', err)}", file=out)
    if gps:
        run_gps_example(out)
    print(f"\ndemo finished in {time.perf_counter() - t_start:.1f} s",
          file=out)
    return 0 if len(results) == len(pairs) else 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the demo's options to ``parser``."""
    parser.add_argument("--bag", metavar="PATH",
                        help="write the demo bag here and keep it (a new "
                        "path; default: a temporary directory)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the bag at PATH if it exists (only a "
                        "bag: never a directory with other content)")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="replay speed factor (default 1)")
    parser.add_argument("--generate-only", action="store_true",
                        help="only write the bag (with --bag), e.g. for "
                        "ros2 bag play or lie-registration bag")
    parser.add_argument("--no-gps", dest="gps", action="store_false",
                        help="skip the GPS Istanbul example")


def run_from_args(args) -> int:
    """Run the demo from parsed ``add_arguments`` options."""
    if args.generate_only and not args.bag:
        raise ValueError("--generate-only needs --bag PATH")
    if not args.rate > 0:
        raise ValueError(f"--rate must be > 0, got {args.rate}")
    return run_demo(args.bag, rate=args.rate, gps=args.gps,
                    generate_only=args.generate_only,
                    overwrite=args.overwrite)


def run(args) -> int:
    """Run ``lie-registration demo``; return the exit status."""
    from lie_registration.apps.options import CliError

    try:
        return run_from_args(args)
    except ValueError as err:          # BagError, OutputError, options
        raise CliError(str(err)) from None


def add_parser(sub) -> None:
    """Add ``demo`` to the ``lie-registration`` subcommands."""
    demo = sub.add_parser(
        "demo", help="run the node on a generated bag and compare with the "
        "truth",
        description="Generate the demo bag (a simulated street seen by a "
        "LiDAR and a stereo rig, known similarities), start the node in this "
        "process, replay the bag through DDS, print estimated against true "
        "rotation, translation and scale with sigma_hat and latency, then "
        "the GPS Istanbul example.")
    add_arguments(demo)
    demo.set_defaults(func=run)


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``python -m lie_registration.apps.demo`` (make demo)."""
    parser = argparse.ArgumentParser(
        prog="python -m lie_registration.apps.demo",
        description="Generate the demo bag, run the node on it through DDS "
        "and print estimated against true transforms; then the GPS example.")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_from_args(args)
    except ValueError as err:          # BagError, OutputError, options
        print(f"demo: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
