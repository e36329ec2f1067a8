"""
The ``lie-registration`` command.

``lie-registration align SOURCE TARGET [options]`` registers two cloud
files (PLY, PCD, CSV, NPZ), prints a short summary and writes the full
result as JSON (with the configuration used, also written beside it as a
parameter file the node and ``--params-file`` accept).

``lie-registration bag INPUT_BAG --output OUTPUT_BAG [--csv FILE]``
registers the point clouds of a rosbag2 bag offline, as the node would,
and writes the node's outputs into a new bag (lie_registration.apps.bag).

``lie-registration odometry BAG_OR_DIR --output poses.txt`` runs the
odometry over a bag or a directory of clouds (lie_registration.apps.odometry).

``lie-registration demo`` generates the demo bag, runs the node on it
through DDS and prints estimated against true transforms
(lie_registration.apps.demo).

Exit status: 0 when the registration ran and its verdict is "ok" or
"suspect" (the summary prints the verdict and its reasons), 3 when it is
"failed" (the JSON is still written, with status and reasons; ``--aligned``
is not), 1 for bad files, options or a registration that could not run, 2
for usage errors (argparse), 130 on Ctrl-C and 143 on SIGTERM (partial
outputs removed); a closed stdout, as with ``| head``, ends quietly.
Errors are one line on stderr.  Output paths are checked before any work,
and the outputs of ``align`` are written together at the end: a failure
leaves none of them behind.
"""

import argparse
import json
import math
import os
import sys
from typing import List, Optional

from lie_registration.errors import LieRegistrationError
from lie_registration.apps import signals
from lie_registration.apps.signals import EXIT_INTERRUPTED, EXIT_TERMINATED

EXIT_ERROR = 1
# The registration ran but its verdict is "failed" (argparse uses 2).
EXIT_FAILED = 3
EXIT_BROKEN_PIPE = 141


# align's options that set a configuration value: argparse dest -> name.
CONFIG_OPTIONS = {
    "voxel_size": "preprocess.voxel_size",
    "min_range": "preprocess.min_range",
    "max_range": "preprocess.max_range",
    "model": "estimation.model",
    "correspondences": "correspondence.method",
    "robust": "estimation.robust",
    "fallback": "outer.fallback",
    "covariance_model": "covariance.model",
    "covariance_kind": "covariance.kind",
    "sigma": "covariance.sigma",
    "sigma_range": "covariance.sigma_range",
    "sigma_angle": "covariance.sigma_angle",
    "sensor_origin": "covariance.origin",
}


class CliError(LieRegistrationError):
    """A user error: printed as one line, exit status 1."""


def _config_from_args(args):
    return config_from(args.params_file, args.set,
                       {name: getattr(args, dest)
                        for dest, name in CONFIG_OPTIONS.items()})


def config_from(params_file, sets, values=None):
    """
    Return the configuration of a parameter file, values and ``--set``s.

    ``values``: {name: value} applied first (None values skipped).
    """
    from lie_registration.registration.config import (ConfigError,
                                                      RegistrationConfig)

    try:
        cfg = (RegistrationConfig.from_yaml(params_file) if params_file
               else RegistrationConfig())
        for name, value in (values or {}).items():
            if value is not None:
                cfg.set(name, value)
        apply_sets(cfg, sets)
        cfg.validate()
    except ConfigError as err:
        raise CliError(str(err)) from None
    return cfg


def apply_sets(cfg, items) -> None:
    """Apply ``--set NAME=VALUE`` items (YAML values) to a config."""
    import yaml

    for item in items or []:
        name, sep, text = item.partition("=")
        if not sep or not name.strip():
            raise CliError(f"--set expects NAME=VALUE, got {item!r}")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as err:
            problem = str(err).splitlines()[0]
            raise CliError(f"--set {item}: the value is not valid YAML "
                           f"({problem})") from None
        cfg.set(name.strip(), value)


def _initial(spec: str):
    if spec in ("identity", "centroid", "global"):
        return spec
    from lie_registration.estimation.checks import EstimationInputError
    from lie_registration.estimation.estimate import SimilarityEstimate

    try:
        with open(spec) as f:
            data = json.load(f)
        if isinstance(data, list):
            return SimilarityEstimate.from_matrix(data)
        return SimilarityEstimate.from_dict(data)
    except OSError as err:
        raise CliError(f"--initial {spec}: cannot read: {err.strerror}") \
            from None
    except (json.JSONDecodeError, TypeError, ValueError,
            EstimationInputError) as err:
        raise CliError(f"--initial {spec}: not a transform (JSON with "
                       f"'matrix' or 'rotation'/'translation'/'scale'): "
                       f"{err}") from None


def summary(result, seconds: Optional[float] = None) -> str:
    """Return the human summary of a RegistrationResult."""
    import numpy as np

    est = result.estimate
    axis, angle = est.axis_angle()
    sd = est.standard_deviations
    lines = [
        f"rotation     {math.degrees(angle):.4f} deg about "
        f"[{axis[0]:+.4f} {axis[1]:+.4f} {axis[2]:+.4f}]  "
        f"(sd {math.degrees(np.linalg.norm(sd[:3])):.2g} deg)",
        "translation  [" + " ".join(f"{x:+.4f}" for x in est.translation)
        + "] m  (sd " + " ".join(f"{x:.2g}" for x in sd[3:6]) + ")",
        f"scale        {est.scale:.6f} +- {sd[6]:.2g}   (model "
        f"{est.model})",
        f"sigma_hat    {est.noise_level:.3g}   J = {est.cost:.6g}",
        f"inliers      {result.num_inliers} of {result.num_source} "
        f"({100 * result.inlier_ratio:.1f} %), "
        f"{result.outer_iterations} outer iterations, converged="
        f"{result.converged} ({result.stop_reason})",
        f"time         {1e3 * result.timing['total']:.1f} ms  ("
        + ", ".join(f"{k} {1e3 * v:.1f}" for k, v in result.timing.items()
                    if k != "total") + ")",
    ]
    lines.append(f"verdict      {result.status}")
    lines.extend(f"  - {reason}" for reason in result.reasons)
    return "\n".join(lines)


def cmd_align(args) -> int:
    """Register two cloud files."""
    from lie_registration.clouds.cloud import CloudError
    from lie_registration.clouds.files import read_cloud, write_cloud
    from lie_registration.registration.pipeline import (register,
                                                        RegistrationError)

    cfg = _config_from_args(args)
    initial = _initial(args.initial) if args.initial else None
    outputs = []
    if args.json:
        outputs += [args.json, os.path.splitext(args.json)[0]
                    + ".params.yaml"]
    if args.aligned:
        _cloud_extension(args.aligned)
        outputs.append(args.aligned)
    for path in outputs:
        _check_writable(path)
    try:
        source, dropped_s = read_cloud(
            args.source, covariance_kind=cfg.covariance.kind,
            return_dropped=True)
        target, dropped_t = read_cloud(
            args.target, covariance_kind=cfg.covariance.kind,
            return_dropped=True)
    except CloudError as err:
        raise CliError(str(err)) from None
    for name, n in ((args.source, dropped_s), (args.target, dropped_t)):
        if n:
            print(f"{name}: dropped {n} points with NaN/Inf values",
                  file=sys.stderr)
    try:
        result = register(source, target, cfg, initial=initial)
    except (RegistrationError, ValueError) as err:
        raise CliError(f"registration failed: {err}") from None
    print(summary(result))
    failed = result.status == "failed"
    written = []
    try:
        if args.aligned and not failed:
            tmp = _part(args.aligned)
            written.append((tmp, args.aligned))
            write_cloud(source.transformed(result.estimate,
                                           frame_id=target.frame_id), tmp)
        if args.json:
            doc = result.to_dict()
            doc.update({"source": os.path.abspath(args.source),
                        "target": os.path.abspath(args.target),
                        "pairs": result.pairs.tolist() if args.pairs
                        else None})
            for path, text in ((outputs[0], json.dumps(doc, indent=2)),
                               (outputs[1], cfg.to_yaml())):
                written.append((_part(path), path))
                with open(written[-1][0], "w") as f:
                    f.write(text)
    except (OSError, CloudError) as err:
        for tmp, _ in written:
            _remove(tmp)
        text = err.strerror if isinstance(err, OSError) else str(err)
        raise CliError(f"cannot write the outputs: {text}") from None
    except BaseException:
        for tmp, _ in written:
            _remove(tmp)
        raise
    for tmp, path in written:
        os.replace(tmp, path)
    for _, path in written:
        print(f"wrote {path}")
    if failed:
        if args.aligned:
            print(f"not writing {args.aligned}: the verdict is failed")
        print("lie-registration: the registration failed its verdict "
              "(reasons above)", file=sys.stderr)
        return EXIT_FAILED
    return 0


def _part(path: str) -> str:
    """Return a hidden temporary name beside ``path`` (same extension)."""
    head, tail = os.path.split(path)
    return os.path.join(head, f".{tail}.part{os.getpid()}"
                        + os.path.splitext(tail)[1])


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def _cloud_extension(path: str) -> None:
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".ply", ".pcd", ".csv", ".npz"):
        raise CliError(f"--aligned {path}: unknown cloud file type "
                       f"{ext or '(none)'!r} (expected .ply, .pcd, .csv or "
                       f".npz)")


def _check_writable(path: str) -> None:
    """Fail now, before any work, if ``path`` cannot be written."""
    if os.path.isdir(path):
        raise CliError(f"{path}: is a directory, not a file to write")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise CliError(f"{path}: cannot write: directory {folder} does not "
                       f"exist")
    probe = os.path.join(folder, f".{os.path.basename(path)}.probe"
                         f"{os.getpid()}")
    try:
        with open(probe, "w"):
            pass
        os.unlink(probe)
    except OSError as err:
        raise CliError(f"{path}: cannot write: {err.strerror}") from None


def cmd_bag(args) -> int:
    """Register the clouds of a bag offline; write the outputs."""
    from lie_registration.apps.bag import process_bag
    from lie_registration.rosmsg.bags import BagError

    cfg = config_from(args.params_file, args.set, {"node.mode": args.mode})
    # Open3D (which registration needs) before any output exists: a signal
    # inside its initialization leaves the process exiting 1 whatever the
    # handler says.
    import open3d  # noqa: F401
    try:
        s = process_bag(args.input, args.output, config=cfg,
                        csv_path=args.csv, source_topic=args.source_topic,
                        target_topic=args.target_topic, topic=args.topic,
                        storage=args.storage, overwrite=args.overwrite,
                        progress=False if args.no_progress else None)
    except BagError as err:
        raise CliError(str(err)) from None
    print(f"{s.pairs} pairs from {s.clouds} clouds on "
          f"{', '.join(s.topics)} ({cfg.node.mode} mode): {s.ok} "
          f"registered, {s.failed} failed; {s.seconds:.1f} s")
    if s.unpaired or s.bad_stamps:
        print(f"{s.unpaired} clouds left unpaired, {s.bad_stamps} without a "
              f"usable stamp")
    written = ", ".join(f"{t} {n}" for t, n in s.written.items())
    print(f"wrote {s.output} ({written})")
    print(f"wrote {s.params}" + (f" and {s.csv}" if s.csv else ""))
    if s.failed:
        where = f"/diagnostics{' and the CSV' if s.csv else ''}"
        if s.failed == s.pairs:
            print(f"lie-registration: error: every pair failed ({s.failed} "
                  f"of {s.pairs}; see {where})", file=sys.stderr)
            return EXIT_ERROR
        print(f"warning: {s.failed} of {s.pairs} pairs failed (see {where})",
              file=sys.stderr)
    return 0


def cmd_demo(args) -> int:
    """Generate the demo bag, run the node on it, print the table."""
    from lie_registration.rosmsg.bags import BagError
    from lie_registration.apps.demo import run_from_args

    try:
        return run_from_args(args)
    except (BagError, ValueError) as err:
        raise CliError(str(err)) from None


class HelpFormatter(argparse.HelpFormatter):
    """Show an option's default only when it has one (no "default: None")."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "%(default)" in text or action.default in (None, False,
                                                      argparse.SUPPRESS):
            return text
        if action.option_strings or action.nargs in ("?", "*"):
            text += " (default: %(default)s)"
        return text


def version() -> str:
    """Return the installed package's version number, or "unknown"."""
    from importlib import metadata
    try:
        return metadata.version("lie_registration")
    except Exception:               # not installed: the source tree
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser (all subcommands)."""
    parser = argparse.ArgumentParser(
        prog="lie-registration",
        description="Maximum-likelihood similarity registration of point "
        "clouds whose points carry covariances (Kanatani's Lie-algebra "
        "Levenberg-Marquardt, KISS-ICP correspondences).")
    parser.add_argument("--version", action="version",
                        version=f"%(prog)s {version()}")
    sub = parser.add_subparsers(dest="command", required=True,
                                metavar="COMMAND")
    align = sub.add_parser(
        "align", help="register SOURCE to TARGET (cloud files)",
        description="Estimate target ~ s R source + t between two cloud "
        "files (.ply, .pcd, .csv, .npz; covariances as cov_xx..cov_zz "
        "properties or cxx..czz columns, else from --covariance-model). "
        "Points with a NaN or infinite coordinate or covariance are dropped "
        "and counted, as from PointCloud2. In brackets: the "
        "configuration's default and its parameter name.",
        formatter_class=HelpFormatter)
    align.add_argument("source", help="cloud to map (PLY/PCD/CSV/NPZ)")
    align.add_argument("target", help="reference cloud")
    g = align.add_argument_group("registration")
    g.add_argument("--params-file", help="ROS 2 parameter YAML "
                   "(/**: ros__parameters:) with any RegistrationConfig "
                   "values; options below override it")
    g.add_argument("--model", choices=("similarity", "rigid", "rotation"),
                   help="what to estimate")
    g.add_argument("--correspondences", choices=("kiss-icp", "index"),
                   help="kiss-icp: find pairs; index: point i <-> point i "
                   "(equal sizes)")
    g.add_argument("--initial", help="identity, centroid, global (FPFH "
                   "features, robust, with scale: no guess needed), or a "
                   "JSON file with a transform ('matrix', or rotation/"
                   "translation/scale; a --json output works)")
    g.add_argument("--fallback", choices=("none", "global"),
                   help="global: when the verdict is failed, register "
                   "again from a global start (outer.fallback)")
    g.add_argument("--robust", action="store_const", const=True,
                   help="with --correspondences index: outliers among the "
                   "pairs (estimation.robust)")
    g.add_argument("--voxel-size", type=float, help="downsampling voxel (m)")
    g.add_argument("--min-range", type=float, help="drop nearer points (m)")
    g.add_argument("--max-range", type=float, help="drop farther points (m)")
    g.add_argument("--set", action="append", metavar="NAME=VALUE",
                   help="any parameter, e.g. --set outer.max_iterations=80 "
                   "(repeatable)")
    c = align.add_argument_group("covariances for clouds that have none")
    c.add_argument("--covariance-model", choices=(
        "isotropic", "range_bearing", "rectified_stereo", "surface"))
    c.add_argument("--covariance-kind", choices=("absolute", "normalized"),
                   help="absolute (m^2) or normalized (up to scale)")
    c.add_argument("--sigma", type=float, help="isotropic sigma (m)")
    c.add_argument("--sigma-range", type=float,
                   help="range_bearing range sigma (m)")
    c.add_argument("--sigma-angle", type=float,
                   help="range_bearing bearing sigma (rad)")
    c.add_argument("--sensor-origin", type=float, nargs=3,
                   metavar=("X", "Y", "Z"),
                   help="range_bearing sensor position in the cloud (m)")
    o = align.add_argument_group("output")
    o.add_argument("--json", help="write the full result here (and the "
                   "configuration used as <name>.params.yaml)")
    o.add_argument("--pairs", action="store_true",
                   help="include the index pairs in the JSON")
    o.add_argument("--aligned", help="write the source mapped into the "
                   "target frame (.ply/.pcd/.csv/.npz)")
    _show_config_defaults(align)
    align.set_defaults(func=cmd_align)
    _add_bag_parser(sub)
    _add_demo_parser(sub)
    from lie_registration.apps import reconstruct
    reconstruct.add_parser(sub)
    from lie_registration.apps import batch
    batch.add_parser(sub)
    from lie_registration.apps import odometry
    odometry.add_parser(sub)
    return parser


def _show_config_defaults(parser) -> None:
    """Append ``[value, section.field]`` to the help of config options."""
    from lie_registration.registration.config import RegistrationConfig

    flat = RegistrationConfig().flat()
    for action in parser._actions:
        name = CONFIG_OPTIONS.get(action.dest)
        if name is not None:
            value = flat[name]
            text = " ".join(f"{v:g}" for v in value) if isinstance(
                value, list) else value
            action.help = f"{action.help or ''} [{text}; {name}]".strip()


BAG_TOPIC_RULE = (
    "Topics: in pair mode (node.mode, --mode) the source clouds are the "
    "PointCloud2 topic named source/points or ending in /source/points, the "
    "target clouds the one ending in target/points, unless --source-topic / "
    "--target-topic name them; in sequential mode --topic, by default the "
    "only PointCloud2 topic, or else the only one whose last name component "
    "is points.")


def _add_bag_parser(sub) -> None:
    from lie_registration.rosmsg.bags import STORAGES

    bag = sub.add_parser(
        "bag", help="register the point clouds of a rosbag2 bag offline",
        description="Read the PointCloud2 topics of a rosbag2 bag (sqlite3 "
        "or mcap), pair them by the node's rules (approximate time, or "
        "sequential), register each pair as the node does and write the "
        "node's outputs (/registration_node/transform, pose, scale, "
        "/diagnostics, /tf) with the source stamps into a new bag, plus one "
        "CSV row per pair and OUTPUT_BAG.params.yaml (the configuration "
        "used). " + BAG_TOPIC_RULE + " The output appears only when "
        "complete.")
    bag.add_argument("input", metavar="INPUT_BAG",
                     help="rosbag2 directory, or a .db3 / .mcap file")
    bag.add_argument("--output", "-o", required=True, metavar="OUTPUT_BAG",
                     help="the bag to write (a new directory)")
    bag.add_argument("--csv", metavar="RESULTS.csv",
                     help="write one row per pair here")
    bag.add_argument("--params-file", help="ROS 2 parameter YAML "
                     "(/**: ros__parameters:), as for the node")
    bag.add_argument("--mode", choices=("pair", "sequential"),
                     help="override node.mode")
    bag.add_argument("--set", action="append", metavar="NAME=VALUE",
                     help="any parameter, e.g. --set node.slop=0.1 "
                     "(repeatable)")
    bag.add_argument("--source-topic", help="pair mode: the source clouds")
    bag.add_argument("--target-topic", help="pair mode: the target clouds")
    bag.add_argument("--topic", help="sequential mode: the cloud stream")
    bag.add_argument("--storage", choices=STORAGES,
                     help="output storage (default: as the input)")
    bag.add_argument("--overwrite", action="store_true",
                     help="replace an existing OUTPUT_BAG / CSV")
    bag.add_argument("--no-progress", action="store_true",
                     help="no progress bar (it shows only on a terminal)")
    bag.set_defaults(func=cmd_bag)


def _add_demo_parser(sub) -> None:
    from lie_registration.apps.demo import add_arguments

    demo = sub.add_parser(
        "demo", help="run the node on a generated bag and compare with the "
        "truth",
        description="Generate the demo bag (a simulated street seen by a "
        "LiDAR and a stereo rig, known similarities), start the node in this "
        "process, replay the bag through DDS, print estimated against true "
        "rotation, translation and scale with sigma_hat and latency, then "
        "the GPS Istanbul example.")
    add_arguments(demo)
    demo.set_defaults(func=cmd_demo)


def main(argv: Optional[List[str]] = None) -> int:
    """Run the command line; return the exit status."""
    try:
        with signals.handlers():
            parser = build_parser()
            args = parser.parse_args(argv)
            return args.func(args)
    except CliError as err:
        print(f"lie-registration: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("lie-registration: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemExit as err:
        if err.code == EXIT_TERMINATED:
            print("lie-registration: terminated", file=sys.stderr)
        raise
    except BrokenPipeError:
        # The reader went away (| head): no traceback, no second error
        # when Python flushes stdout at exit.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except Exception as err:
        # A signal that C code wrapped: pybind11's "initialization failed"
        # (ImportError) during a lazy import of Open3D, numba's SystemError
        # while it unpickles a kernel; the signal's exception is the cause.
        cause = signals.signal_cause(err)
        if cause is None:
            raise
        interrupted = isinstance(cause, KeyboardInterrupt)
        print(f"lie-registration: "
              f"{'interrupted' if interrupted else 'terminated'}",
              file=sys.stderr)
        code = EXIT_INTERRUPTED if interrupted else EXIT_TERMINATED
        if not isinstance(err, ImportError):
            return code
        # The outputs are cleaned up by now; the half-loaded extension can
        # fail the interpreter's own shutdown (exit status 1 seen here in
        # test_rough_edges under load), so leave without it.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def console() -> None:
    """Run main() and exit: the console script and ``python -m``."""
    code = main()
    signals.ignore_interrupts()     # outputs complete: see apps/signals.py
    sys.exit(code)


if __name__ == "__main__":
    console()
