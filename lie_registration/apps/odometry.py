"""
``lie-registration odometry INPUT --output poses.txt --format tum|kitti``.

Runs lie_registration.Odometry (the node's sequential mode, the same
class) over a sequence of clouds and writes the poses as evo reads them:

* INPUT a rosbag2 bag (a directory with metadata.yaml, or a .db3 / .mcap
  file): the PointCloud2 stream chosen by the sequential rule of
  ``lie-registration bag`` (``--topic``), each cloud at its header stamp;
* INPUT a directory of clouds, in name order: ``.ply`` / ``.pcd`` (per-
  point fields such as ``time`` kept) or KITTI Velodyne ``.bin`` (float32
  x y z intensity).  Stamps come from ``times.txt`` beside them (one a
  line: integer nanoseconds, or seconds with a point) or else from the
  frame index at ``--rate`` Hz.

``--format tum``: ``stamp tx ty tz qx qy qz qw`` a line (stamp in seconds,
the instant each pose refers to); ``kitti``: the 3x4 matrix row-major, a
line per frame.  Every frame has a row (a "failed" frame carries the
odometry's prediction, as the step does); ``--csv`` adds one row a frame
with the stamp, status and reasons.  Poses are ``odom <- sensor`` (the
cloud's frame; ``node.sensor_to_base`` moves them to the base frame).
The outputs appear only when complete (written beside, then renamed).
"""

import csv
import sys
from pathlib import Path

import numpy as np

from lie_registration.apps.options import (add_config_options,
                                           add_overwrite, CliError,
                                           EXIT_FAILED, read_config)
from lie_registration.clouds.outputs import Outputs, write_text
from lie_registration.rosmsg.bags import BagError

FORMATS = ("tum", "kitti")
CLOUD_FILES = (".ply", ".pcd", ".bin")


def add_parser(sub) -> None:
    """Add the ``odometry`` subcommand to the CLI's subparsers."""
    p = sub.add_parser(
        "odometry", help="odometry of a bag or a directory of clouds",
        description="Register each cloud of a sequence to a local map "
        "(lie_registration.Odometry, as the node's sequential mode) and "
        "write the poses as TUM or KITTI text, which evo reads.")
    p.add_argument("input", metavar="BAG_OR_DIR",
                   help="rosbag2 bag, or a directory of .ply/.pcd/.bin")
    p.add_argument("--output", "-o", required=True, help="poses file")
    p.add_argument("--format", choices=FORMATS, default="tum")
    p.add_argument("--csv", help="also one row a frame: stamp, status, "
                   "reasons")
    add_config_options(p, "odometry.model=similarity")
    p.add_argument("--topic", help="the bag's cloud stream")
    p.add_argument("--rate", type=float, default=10.0,
                   help="frames a second of a directory without times.txt")
    add_overwrite(p, "the outputs")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (it shows only on a terminal)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run the subcommand; return the exit status."""
    from lie_registration.apps.bag import _progress_bar
    from lie_registration.registration.odometry import Odometry
    from lie_registration.rosmsg.sequential import extrinsic

    cfg = read_config(args, node="bag")
    outputs = Outputs([args.input], args.overwrite)
    outputs.claim(args.output, "poses")
    if args.csv:
        outputs.claim(args.csv, "table")
    try:
        frames = frames_of(Path(args.input), args.topic, args.rate, cfg)
    except (BagError, ValueError) as err:
        raise CliError(str(err)) from None
    odom = Odometry(cfg, extrinsic(cfg) if cfg.node.sensor_to_base
                    else None)
    rows, stats = [], {"ok": 0, "suspect": 0, "failed": 0, "unreadable": 0}
    bar = _progress_bar(frames.count, False if args.no_progress else None)
    try:
        for stamp, cloud in frames:
            bar.update(1)
            if isinstance(cloud, str):          # skipped and counted
                stats["unreadable"] += 1
                print(f"skipped: {cloud}", file=sys.stderr)
                continue
            step = odom.register_frame(cloud)
            stats[step.status] += 1
            rows.append((stamp, step))
            bar.set_postfix(refresh=False, **stats)
    finally:
        bar.close()
    if not rows:
        raise CliError(f"{args.input}: no clouds")
    with outputs:
        write_text(outputs.temporary(args.output),
                   "".join(pose_lines(rows, args.format)))
        if args.csv:
            with open(outputs.temporary(args.csv), "w", newline="") as f:
                table = csv.writer(f)
                table.writerow(("stamp_ns", "status", "reasons"))
                table.writerows((s, st.status, "; ".join(st.reasons))
                                for s, st in rows)
    print(f"{len(rows)} frames: {stats['ok']} ok, {stats['suspect']} "
          f"suspect, {stats['failed']} failed; {stats['unreadable']} "
          f"unreadable; {odom.resets} resets")
    print(f"wrote {args.output}" + (f" and {args.csv}" if args.csv else ""))
    if stats["failed"] == len(rows) - 1 and len(rows) > 1:
        print("lie-registration: error: every frame after the first failed",
              file=sys.stderr)
        return EXIT_FAILED
    return 0


def pose_lines(rows, fmt: str) -> list:
    """Return the poses of (stamp_ns, OdometryStep) rows in TUM or KITTI."""
    if fmt == "tum":
        from lie_registration.clouds.drive_files import tum_lines
        return tum_lines([s for s, _ in rows],
                         [st.pose.matrix() for _, st in rows])
    return [" ".join(f"{v:.9g}" for v in st.pose.matrix()[:3].ravel())
            + "\n" for _, st in rows]


class _Frames:
    """(stamp_ns, Cloud) in order, with a count for the progress bar."""

    def __init__(self, count, items):
        self.count = count
        self._items = items

    def __iter__(self):
        return iter(self._items())


def frames_of(path: Path, topic, rate: float, cfg) -> _Frames:
    """Return the frames of a bag or a directory of clouds."""
    if path.is_dir() and not (path / "metadata.yaml").exists():
        return _directory(path, rate, cfg)
    return _bag(path, topic, cfg)


def _directory(path: Path, rate: float, cfg) -> _Frames:
    from lie_registration.clouds.cloud import CloudError
    from lie_registration.clouds.files import read_cloud
    files = sorted(p for p in path.iterdir()
                   if p.suffix.lower() in CLOUD_FILES)
    if not files:
        raise ValueError(f"{path}: no .ply, .pcd or .bin clouds")
    stamps = _stamps(path, len(files), rate)

    def items():
        for stamp, name in zip(stamps, files):
            try:
                cloud = read_cloud(name, covariance_kind=cfg.covariance.kind)
            except CloudError as err:
                yield int(stamp), str(err)
                continue
            cloud.stamp = int(stamp)
            yield int(stamp), cloud
    return _Frames(len(files), items)


def _stamps(path: Path, n: int, rate: float) -> np.ndarray:
    times = path / "times.txt"
    if not times.exists():
        if not rate > 0:
            raise ValueError(f"--rate must be positive, got {rate}")
        return np.round(np.arange(n) * 1e9 / rate).astype(np.int64)
    text = times.read_text().split()
    if len(text) != n:
        raise ValueError(f"{times}: {len(text)} stamps for {n} clouds")
    if any("." in t or "e" in t.lower() for t in text):
        return np.round(np.array(text, float) * 1e9).astype(np.int64)
    return np.array(text, dtype=np.int64)


def _bag(path: Path, topic, cfg) -> _Frames:
    from lie_registration.rosmsg.bags import (cloud_stream, iter_messages,
                                              open_reader, typestore)
    from lie_registration.rosmsg.pointcloud2 import from_pointcloud2
    from lie_registration.rosmsg.sync import stamp_to_ns

    name, count = cloud_stream(path, topic)

    def items():
        store = typestore()
        reader = open_reader(path)
        try:
            for _, log_ns, msg in iter_messages(reader, [name], store):
                try:
                    yield stamp_to_ns(msg.header.stamp), from_pointcloud2(
                        msg, covariance_kind=cfg.covariance.kind)
                except ValueError as err:        # CloudError, bad stamps
                    yield log_ns, f"message at {log_ns} ns: {err}"
        finally:
            reader.close()
    return _Frames(count, items)
