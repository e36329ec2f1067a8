"""
``lie-registration bag INPUT_BAG --output OUTPUT_BAG``: a bag, offline.

The command around ``apps.bag.process_bag``: options, the configuration,
the report.  Exit status 0 when at least one pair registered, 1 when none
could (nothing is written then) or the input is refused.
"""

import sys

from lie_registration.apps.options import (add_config_options,
                                           add_overwrite, CliError,
                                           HelpFormatter, read_config)

TOPIC_RULE = (
    "Topics: in pair mode (node.mode, --mode) the source clouds are the "
    "PointCloud2 topic named source/points or ending in /source/points, the "
    "target clouds the one ending in target/points, unless --source-topic / "
    "--target-topic name them; in sequential mode --topic, by default the "
    "only PointCloud2 topic, or else the only one whose last name component "
    "is points.")


def report(s, mode: str) -> str:
    """Return the lines ``bag`` prints about a BagSummary."""
    lines = [f"{s.pairs} pairs from {s.clouds} clouds on "
             f"{', '.join(s.topics)} ({mode} mode): {s.ok} registered, "
             f"{s.failed} failed; {s.seconds:.1f} s"]
    skipped = [(s.unpaired, "cloud", "left unpaired"),
               (s.out_of_order, "cloud", "dropped as out of order (stamp "
                "older than the last one)"),
               (s.bad_stamps, "cloud", "without a usable stamp"),
               (s.corrupt, "corrupt message", "skipped")]
    notes = [f"{n} {noun}{'s' if n != 1 else ''} {what}"
             for n, noun, what in skipped if n]
    if notes:
        lines.append("; ".join(notes))
    written = ", ".join(f"{t} {n}" for t, n in s.written.items())
    lines.append(f"wrote {s.output} ({written})")
    lines.append(f"wrote {s.params}" + (f" and {s.csv}" if s.csv else ""))
    return "\n".join(lines)


def run(args) -> int:
    """Register the clouds of a bag offline; write the outputs."""
    from lie_registration.apps.bag import process_bag
    from lie_registration.rosmsg.bags import BagError

    cfg = read_config(args, {"node.mode": args.mode}, node=True)
    # Open3D (which registration needs) before any output exists: a signal
    # inside its initialization leaves the process exiting 1 whatever the
    # handler says.
    import open3d  # noqa: F401
    try:
        s = process_bag(args.input, args.output, config=cfg,
                        csv_path=args.csv, source_topic=args.source_topic,
                        target_topic=args.target_topic, topic=args.topic,
                        storage=args.storage, overwrite=args.overwrite,
                        progress=False if args.no_progress else None,
                        inputs=[args.params_file])
    except BagError as err:
        raise CliError(str(err)) from None
    print(report(s, cfg.node.mode))
    if s.failed:
        where = f"/diagnostics{' and the CSV' if s.csv else ''}"
        print(f"warning: {s.failed} of {s.pairs} pairs failed (see {where})",
              file=sys.stderr)
    return 0


def add_bag_options(group) -> None:
    """Add the options of how a bag is read and written (bag, batch)."""
    from lie_registration.rosmsg.bags import STORAGES

    group.add_argument("--mode", choices=("pair", "sequential"),
                       help="override node.mode")
    group.add_argument("--source-topic",
                       help="pair mode: the source clouds")
    group.add_argument("--target-topic",
                       help="pair mode: the target clouds")
    group.add_argument("--topic", help="sequential mode: the cloud stream")
    group.add_argument("--storage", choices=STORAGES,
                       help="output storage (default: as the input)")


def add_parser(sub) -> None:
    """Add ``bag`` to the ``lie-registration`` subcommands."""
    bag = sub.add_parser(
        "bag", help="register the point clouds of a rosbag2 bag offline",
        description="Read the PointCloud2 topics of a rosbag2 bag (sqlite3 "
        "or mcap), pair them by the node's rules (approximate time, or "
        "sequential), register each pair as the node does and write the "
        "node's outputs (/registration_node/transform, pose, scale, "
        "/diagnostics, /tf) with the source stamps into a new bag, plus one "
        "CSV row per pair and OUTPUT_BAG.params.yaml (the configuration "
        "used). " + TOPIC_RULE + " A corrupt message is skipped and "
        "counted. The outputs appear only when complete, and not at all "
        "when no pair registered.", formatter_class=HelpFormatter)
    bag.add_argument("input", metavar="INPUT_BAG",
                     help="rosbag2 directory, or a .db3 / .mcap file")
    bag.add_argument("--output", "-o", required=True, metavar="OUTPUT_BAG",
                     help="the bag to write (a new directory)")
    bag.add_argument("--csv", metavar="RESULTS.csv",
                     help="write one row per pair here")
    add_config_options(bag, "node.slop=0.1")
    add_bag_options(bag)
    add_overwrite(bag, "OUTPUT_BAG (a bag), its parameter file and the CSV")
    bag.add_argument("--no-progress", action="store_true",
                     help="no progress bar (it shows only on a terminal)")
    bag.set_defaults(func=run)
