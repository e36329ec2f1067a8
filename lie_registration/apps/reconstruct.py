"""
``lie-registration reconstruct MATCHES.csv --intrinsics ... -o OUT.ply``.

Pixel matches of two images -> F (vision.epipolar) -> the relative pose and
the triangulated points with their covariances (vision.reconstruction),
written as a cloud in camera 1's frame with the baseline as unit length, and
with ``--json`` F, its covariance, the pose and the verdict (docs/cli.md).
"""

import json
import math
import os
import sys

import numpy as np

from lie_registration.errors import require
from lie_registration.apps.options import (add_overwrite, csv_rows,
                                           HelpFormatter)
from lie_registration.apps.options import CliError as ReconstructError

MATCH_COLUMNS = ("x1", "y1", "x2", "y2")


def add_parser(subparsers) -> None:
    """Add the ``reconstruct`` subcommand to ``lie-registration``."""
    p = subparsers.add_parser(
        "reconstruct", help="two images' pixel matches -> a cloud with "
        "covariances",
        description="Estimate the fundamental matrix of pixel matches (CSV "
        "x1 y1 x2 y2), the relative pose from the intrinsics, and the "
        "optimally triangulated points with their covariances (N&K "
        "Appendix A plus the pose's error); write them as a cloud in camera "
        "1's frame, baseline = 1.  F's convention: (x1, y1, 1) F (x2, y2, "
        "1)^T = 0.", formatter_class=HelpFormatter)
    p.add_argument("matches", metavar="MATCHES.csv",
                   help="CSV with columns x1 y1 x2 y2 (pixels), header "
                   "optional")
    p.add_argument("--intrinsics", nargs="+", required=True,
                   metavar="K", help="camera 1 (and 2): F CX CY, FX FY CX "
                   "CY, the 9 entries of K row by row, or a file (9 numbers; "
                   "YAML/JSON with camera_matrix.data as ROS camera_info "
                   "writes it, K, or fx fy cx cy)")
    p.add_argument("--intrinsics2", nargs="+", metavar="K",
                   help="camera 2 when it differs, same forms")
    p.add_argument("-o", "--output", required=True, metavar="OUT.ply",
                   help="the cloud to write (.ply/.pcd/.csv/.npz)")
    p.add_argument("--json", metavar="OUT.json",
                   help="write F, its covariance, the pose and the verdict")
    p.add_argument("--robust", action="store_true",
                   help="find inliers with USAC_MAGSAC first")
    p.add_argument("--threshold", type=float, default=2.0,
                   help="USAC threshold (px) with --robust")
    p.add_argument("--sigma-px", type=float,
                   help="pixel noise for the covariances (default: the F "
                   "fit's sigma_hat)")
    p.add_argument("--no-pose-uncertainty", action="store_true",
                   help="covariances given the cameras (Appendix A alone)")
    add_overwrite(p, "OUT.ply and OUT.json")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run the subcommand; return the exit status."""
    require("cv2", "vision", "lie-registration reconstruct")
    from lie_registration.clouds.cloud import CloudError
    from lie_registration.clouds.files import write_cloud
    from lie_registration.estimation import so3
    from lie_registration.vision.epipolar import fundamental_matrix
    from lie_registration.vision.matches import EpipolarInputError
    from lie_registration.vision.reconstruction import reconstruct_two_view

    outputs = _claim_outputs(args)              # before any work
    x1, x2 = read_matches(args.matches)
    k1 = intrinsics(args.intrinsics, "--intrinsics")
    k2 = (None if args.intrinsics2 is None
          else intrinsics(args.intrinsics2, "--intrinsics2"))
    try:
        fe = fundamental_matrix(x1, x2, robust=args.robust,
                                threshold=args.threshold)
    except EpipolarInputError as err:
        raise ReconstructError(f"{args.matches}: {err}") from None
    try:
        rec = reconstruct_two_view(
            x1, x2, k1, k2, fundamental=fe, sigma_px=args.sigma_px,
            pose_uncertainty=not args.no_pose_uncertainty)
    except EpipolarInputError as err:
        raise ReconstructError(str(err)) from None
    axis, angle = so3.axis_angle(rec.rotation)
    if fe.duplicates:
        print(f"duplicates   {fe.duplicates} of {len(x1)} matches repeat an "
              f"earlier match (within 0.5 px): counted once")
    print(f"matches      {len(x1)}, F inliers {fe.num_inliers}, Sampson RMS "
          f"{fe.rms:.3f} px, sigma_hat {fe.noise_level:.3f} px, "
          f"{fe.iterations} LM iterations (8-point J {fe.initial_cost:.4g} "
          f"-> {fe.cost:.4g})")
    print("F            " + "  ".join(
        "[" + " ".join(f"{v:+.6e}" for v in row) + "]" for row in fe.matrix))
    print(f"rotation     {math.degrees(angle):.4f} deg about "
          f"[{axis[0]:+.4f} {axis[1]:+.4f} {axis[2]:+.4f}]")
    print("baseline     [" + " ".join(f"{v:+.5f}" for v in rec.translation)
          + "] (unit length: the gauge)")
    print(f"points       {len(rec.cloud)} of {len(x1)} (in front of both "
          f"cameras), covariances at sigma {rec.sigma_px:.3f} px")
    if rec.status == "failed":
        raise ReconstructError("no point could be reconstructed: "
                               + "; ".join(rec.reasons or ["no inliers"]))
    doc = rec.to_dict()
    doc["matches"] = os.path.abspath(args.matches)
    try:                  # all outputs or none: temporary names, then rename
        with outputs:
            write_cloud(rec.cloud, outputs.temporary(args.output))
            if args.json:
                outputs.write_text(args.json, json.dumps(doc, indent=2))
    except (OSError, CloudError) as err:
        text = err.strerror if isinstance(err, OSError) else str(err)
        raise ReconstructError(f"cannot write the outputs: {text}") \
            from None
    for path in outputs.committed:
        print(f"wrote {path}")
    if rec.reasons:
        print("warning: " + "; ".join(rec.reasons), file=sys.stderr)
    return 0


def read_matches(path: str):
    """
    Return x1, x2 (N, 2) from a CSV file (header x1 y1 x2 y2 optional).

    With a header every row has as many fields as the header (columns
    other than x1 y1 x2 y2 are ignored); without one every row is the four
    numbers x1 y1 x2 y2.  Errors name the line.
    """
    rows = csv_rows(path, "expected CSV x1,y1,x2,y2", ReconstructError)
    if not rows:
        raise ReconstructError(f"{path}: no matches")
    cols = list(range(4))
    width, fields = 4, "x1 y1 x2 y2"
    header = [c.strip().lower() for c in rows[0][1]]
    if not _numeric(rows[0][1]):
        missing = [c for c in MATCH_COLUMNS if c not in header]
        if missing:
            raise ReconstructError(f"{path}: header {rows[0][1]} lacks "
                                   f"columns {missing} (expected x1 y1 x2 "
                                   f"y2)")
        cols = [header.index(c) for c in MATCH_COLUMNS]
        width, fields = len(header), f"the header's {','.join(header)}"
        rows = rows[1:]
    for line, row in rows:
        if len(row) != width:
            raise ReconstructError(f"{path}, line {line}: {len(row)} "
                                   f"fields, expected {width} ({fields})")
    try:
        data = np.array([[row[c] for c in cols] for _, row in rows],
                        dtype=np.float64).reshape(-1, 4)
    except ValueError:
        line, row = next((n, r) for n, r in rows
                         if not _numeric([r[c] for c in cols]))
        raise ReconstructError(f"{path}, line {line}: not 4 numbers x1 y1 "
                               f"x2 y2: {row}") from None
    return data[:, :2], data[:, 2:]


def _numeric(row) -> bool:
    try:
        [float(c) for c in row]
    except ValueError:
        return False
    return True


def intrinsics(values, option: str) -> np.ndarray:
    """Return K (3x3) from 3, 4 or 9 numbers, or from a file."""
    if len(values) == 1 and not _numeric(values):
        nums = _intrinsics_file(values[0], option)
    else:
        try:
            nums = [float(v) for v in values]
        except ValueError:
            raise ReconstructError(f"{option} expects numbers or one file, "
                                   f"got {values}") from None
    if len(nums) == 3:
        f, cx, cy = nums
        nums = [f, f, cx, cy]
    if len(nums) == 4:
        fx, fy, cx, cy = nums
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if len(nums) == 9:
        return np.array(nums, dtype=float).reshape(3, 3)
    raise ReconstructError(f"{option} expects 3 (f cx cy), 4 (fx fy cx cy) "
                           f"or 9 numbers, got {len(nums)}")


def _intrinsics_file(path: str, option: str):
    import yaml

    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except UnicodeDecodeError as err:
        raise ReconstructError(f"{option} {path}: not a UTF-8 text file "
                               f"(byte {err.start}); expected 9 numbers or "
                               f"YAML/JSON (camera_info)") from None
    except OSError as err:
        raise ReconstructError(f"{option} {path}: cannot read: "
                               f"{err.strerror}") from None
    try:
        doc = yaml.safe_load(text)          # YAML is a superset of JSON
    except yaml.YAMLError:
        doc = None
    if isinstance(doc, dict):
        if isinstance(doc.get("camera_matrix"), dict):
            return list(np.ravel(doc["camera_matrix"].get("data", [])))
        for key in ("K", "k", "camera_matrix", "intrinsics"):
            if key in doc:
                return list(np.ravel(doc[key]))
        if all(k in doc for k in ("fx", "fy", "cx", "cy")):
            return [doc["fx"], doc["fy"], doc["cx"], doc["cy"]]
        raise ReconstructError(f"{option} {path}: no camera_matrix, K or "
                               f"fx/fy/cx/cy in it")
    try:
        return list(np.loadtxt(text.splitlines(), ndmin=1).ravel())
    except ValueError as err:
        raise ReconstructError(f"{option} {path}: not 9 numbers nor "
                               f"YAML/JSON: {err}") from None


def _claim_outputs(args):
    """Return the run's Outputs, -o and --json claimed (before the work)."""
    from lie_registration.clouds.files import CloudFileError, extension
    from lie_registration.clouds.outputs import Outputs

    try:
        extension(args.output)
    except CloudFileError as err:
        raise ReconstructError(f"-o {err}") from None
    files = [v for v in (args.intrinsics or []) + (args.intrinsics2 or [])
             if not _numeric([v])]
    outputs = Outputs(inputs=[args.matches] + files,
                      overwrite=args.overwrite)
    outputs.claim(args.output, "-o cloud")
    if args.json:
        outputs.claim(args.json, "--json output")
    return outputs
