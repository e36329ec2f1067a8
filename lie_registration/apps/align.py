"""
``lie-registration align SOURCE TARGET``: register two cloud files.

Prints a summary and writes the result as JSON (``--json``, the configuration
beside it as ``<name>.params.yaml``) and the source mapped into the target
frame (``--aligned``), all under the output rule of clouds/outputs.py.  Exit
status 0 for a verdict "ok" or "suspect", 3 for "failed", 1 for bad input.
"""

import json
import math
import os
import sys
from lie_registration.apps.options import (add_config_options,
                                           add_overwrite, CliError,
                                           EXIT_FAILED, HelpFormatter,
                                           read_config)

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
    "sigma_angle": "covariance.sigma_angle",
    "sensor_origin": "covariance.origin",
}


def summary(result) -> str:
    """Return the human summary of a RegistrationResult."""
    import numpy as np

    est = result.estimate
    axis, angle = est.axis_angle()
    sd = est.standard_deviations
    paired = int(round(result.inlier_ratio * result.num_source))
    lines = [
        f"rotation     {math.degrees(angle):.4f} deg about "
        f"[{axis[0]:+.4f} {axis[1]:+.4f} {axis[2]:+.4f}]  "
        f"(sd {math.degrees(np.linalg.norm(sd[:3])):.2g} deg)",
        "translation  [" + " ".join(f"{x:+.4f}" for x in est.translation)
        + "] m  (sd " + " ".join(f"{x:.2g}" for x in sd[3:6]) + ")",
        f"scale        {est.scale:.6f} +- {sd[6]:.2g}   (model "
        f"{est.model})",
        f"sigma_hat    {est.noise_level:.3g}   J = {est.cost:.6g}",
        f"pairs        {result.num_inliers}; {paired} of "
        f"{result.num_source} source points paired "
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


def run(args) -> int:
    """Register two cloud files; write the outputs; return the status."""
    from lie_registration.clouds.files import (CloudFileError, extension,
                                               read_cloud_pair, write_cloud)
    from lie_registration.clouds.outputs import Outputs
    from lie_registration.registration.errors import RegistrationInputError
    from lie_registration.registration.initial import parse_initial
    from lie_registration.registration.pipeline import (register,
                                                        RegistrationError)

    initial_file = args.initial if args.initial and os.path.isfile(
        args.initial) else None
    outputs = Outputs(inputs=[args.source, args.target, initial_file,
                              args.params_file], overwrite=args.overwrite)
    params = None
    if args.json:
        outputs.claim(args.json, "--json output")
        params = os.path.splitext(args.json)[0] + ".params.yaml"
        outputs.claim(params, "--json parameter file")
    if args.aligned:
        try:
            extension(args.aligned)
        except CloudFileError as err:
            raise CliError(f"--aligned {err}") from None
        outputs.claim(args.aligned, "--aligned cloud")
    cfg = read_config(args, {name: getattr(args, dest)
                             for dest, name in CONFIG_OPTIONS.items()})
    try:
        initial = parse_initial(args.initial)
    except RegistrationInputError as err:
        raise CliError(str(err)) from None
    try:
        source, target, dropped = read_cloud_pair(
            args.source, args.target,
            paired=cfg.correspondence.method == "index",
            covariance_kind=cfg.covariance.kind)
    except CloudFileError as err:
        raise CliError(str(err)) from None
    for name, n in dropped.items():
        if n and name == "pairs":
            print(f"dropped {n} pairs with a NaN/Inf value in "
                  f"{args.source} or {args.target}", file=sys.stderr)
        elif n:
            print(f"{getattr(args, name)}: dropped {n} points with NaN/Inf "
                  f"values", file=sys.stderr)
    try:
        result = register(source, target, cfg, initial=initial)
    except (RegistrationError, ValueError) as err:
        raise CliError(f"registration failed: {err}") from None
    print(summary(result))
    failed = result.status == "failed"
    try:
        with outputs:
            if args.aligned and not failed:
                write_cloud(source.transformed(result.estimate,
                                               frame_id=target.frame_id),
                            outputs.temporary(args.aligned))
            if args.json:
                doc = result.to_dict()
                doc.update({"source": os.path.abspath(args.source),
                            "target": os.path.abspath(args.target),
                            "pairs": result.pairs.tolist() if args.pairs
                            else None})
                outputs.write_text(args.json, json.dumps(doc, indent=2))
                outputs.write_text(params, cfg.to_yaml())
    except (OSError, CloudFileError) as err:
        text = err.strerror if isinstance(err, OSError) else str(err)
        raise CliError(f"cannot write the outputs: {text}") from None
    for path in outputs.committed:
        print(f"wrote {path}")
    if failed:
        if args.aligned:
            print(f"not writing {args.aligned}: the verdict is failed")
        print("lie-registration: the registration failed its verdict "
              "(reasons above)", file=sys.stderr)
        return EXIT_FAILED
    return 0


def add_parser(sub) -> None:
    """Add ``align`` to the ``lie-registration`` subcommands."""
    align = sub.add_parser(
        "align", help="register SOURCE to TARGET (cloud files)",
        description="Estimate target ~ s R source + t between two cloud "
        "files (.ply, .pcd, .csv, .npz, KITTI .bin; covariances as "
        "cov_xx..cov_zz properties or cxx..czz columns, else from "
        "--covariance-model). Points with a NaN or infinite coordinate or "
        "covariance are dropped and counted, as from PointCloud2 (with "
        "--correspondences index the pair is dropped). In brackets: the "
        "configuration's default and its parameter name.",
        formatter_class=HelpFormatter)
    align.add_argument("source", help="cloud to map")
    align.add_argument("target", help="reference cloud")
    g = align.add_argument_group("registration")
    add_config_options(g, "covariance.sigma=0.05")
    g.add_argument("--model", choices=("similarity", "rigid", "rotation"),
                   help="what to estimate")
    g.add_argument("--correspondences", choices=("kiss-icp", "index"),
                   help="kiss-icp: find pairs; index: point i <-> point i "
                   "(equal sizes)")
    g.add_argument("--initial", help="identity, centroid, global (FPFH "
                   "features, robust, with scale: no guess needed), 16 "
                   "numbers (a 4x4 matrix), 7 (x y z qx qy qz qw), or a "
                   "JSON file with a transform ('matrix', or rotation/"
                   "translation/scale; a --json output works)")
    g.add_argument("--fallback", choices=("none", "global"),
                   help="global (the default): when the verdict is "
                   "failed, register again from a global start; none: report "
                   "the failure (outer.fallback)")
    g.add_argument("--robust", action="store_const", const=True,
                   help="with --correspondences index: outliers among the "
                   "pairs (estimation.robust)")
    g.add_argument("--voxel-size", type=float, help="downsampling voxel (m)")
    g.add_argument("--min-range", type=float, help="drop nearer points (m)")
    g.add_argument("--max-range", type=float, help="drop farther points (m)")
    c = align.add_argument_group("covariances for clouds that have none")
    c.add_argument("--covariance-model", choices=(
        "isotropic", "range_bearing", "surface"))
    c.add_argument("--covariance-kind", choices=("absolute", "normalized"),
                   help="absolute (m^2) or normalized (up to scale)")
    c.add_argument("--sigma", type=float, help="the sensor's noise: "
                   "range_bearing: along the ray; isotropic: in every "
                   "direction (m)")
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
    add_overwrite(o, "the --json, parameter and --aligned files")
    _show_config_defaults(align)
    align.set_defaults(func=run)


def _show_config_defaults(parser) -> None:
    """Append ``[value, section.field]`` to the help of config options."""
    from lie_registration.registration.config import RegistrationConfig

    flat = RegistrationConfig().flat()
    for action in parser._actions:
        name = CONFIG_OPTIONS.get(action.dest)
        if name is not None:
            value = flat[name]
            text = " ".join(f"{v:g}" for v in value) if isinstance(
                value, list) else ("auto" if value is None else value)
            action.help = f"{action.help or ''} [{text}; {name}]".strip()
