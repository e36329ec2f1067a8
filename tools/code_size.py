#!/usr/bin/env python3
"""Count the package's lines against issue 22's target: round 3's start, a fifth shorter.

The baseline is commit e64bdd6 (start of round 3): its 89 modules of lie_registration/, 19,548
physical lines. Much of that code has since been moved into new modules by splits, so counting
only the 89 old paths flatters. Every module now is therefore classified below as either

- EXISTING: a baseline path, or a module that holds code moved out of one (wholly or partly; a
  module that is partly moved code and partly new counts whole as existing), or
- NEW: a capability an issue of round 3 added (odometry stack, mapping room, drive simulator,
  ambiguity/descriptors/surface/hopeless, bundle adjustment's compiled kernels, ...).

The classification was decided from `git log --follow` and the numstat of the commit that added
each module. A module of lie_registration/ that is neither a baseline path nor in the table
makes the script fail, so a new module must be classified when it is added.

Lines are physical lines (what `wc -l` counts), the unit of the baseline figure.
"""

import argparse
import subprocess
import sys
from pathlib import Path

BASELINE_COMMIT = "e64bdd6"
BASELINE_LINES = 19548
TARGET_LINES = round(BASELINE_LINES * 0.8)
PACKAGE = "lie_registration"

# Modules not at the baseline: (class, where the code came from / what it is).
MODULES = {
    # apps/cli.py split (31c108c): align, bag, batch and demo commands, argparse options.
    "apps/align.py": ("existing", "from apps/cli.py"),
    "apps/bag_command.py": ("existing", "from apps/cli.py and apps/bag.py"),
    "apps/batch_command.py": ("existing", "from apps/cli.py and apps/batch.py"),
    "apps/batch_dir.py": ("existing", "from apps/batch.py"),
    "apps/demo_bag.py": ("existing", "from apps/demo.py"),
    "apps/options.py": ("existing", "argparse shared by the commands, from apps/cli.py"),
    "apps/ray_executor.py": ("existing", "from apps/executors.py (881a394)"),
    "apps/map.py": ("new", "mapping room: the map command (issue 25)"),
    "apps/map_inputs.py": ("new", "mapping room: the map command's inputs (issue 25)"),
    "apps/map_plot.py": ("new", "mapping room: the map command's plot (issue 25)"),
    "apps/odometry.py": ("new", "odometry command (issue 21)"),
    # clouds/
    "clouds/file_formats.py": ("existing", "from clouds/files.py (b7204a6)"),
    "clouds/shape_kernels.py": ("existing", "from clouds/kernels.py (881a394)"),
    "clouds/outputs.py": ("existing", "partly new (the output rule of issue 19), partly the "
                          "atomic writers it replaced in apps/bag.py, rosmsg/bags.py, ..."),
    "clouds/drive.py": ("new", "drive simulator (785aa85)"),
    "clouds/drive_files.py": ("new", "drive simulator's writers (785aa85)"),
    "clouds/lidar.py": ("new", "drive simulator's sensor (fe271c1)"),
    "clouds/paths.py": ("new", "drive simulator's paths (785aa85)"),
    "clouds/streets.py": ("new", "drive simulator's street world (785aa85)"),
    "clouds/world.py": ("new", "drive simulator's ray-cast world (785aa85)"),
    "errors.py": ("existing", "the common base of the 20 existing error classes (20a8ba8)"),
    # estimation/
    "estimation/check_kernels.py": ("existing", "from estimation/kernels.py (6c51f6f)"),
    "estimation/pair_kernels.py": ("existing", "from estimation/kernels.py (6c51f6f)"),
    "estimation/degeneracy.py": ("new", "rotation about a line reported unknown (98f60af), "
                                 "a pure addition"),
    # mapping/: the mapping room (71b782a, issue 25).
    "mapping/__init__.py": ("new", "mapping room"),
    "mapping/closures.py": ("new", "mapping room"),
    "mapping/descriptors.py": ("new", "mapping room"),
    "mapping/drift.py": ("new", "mapping room: the drives' drift term"),
    "mapping/graph.py": ("new", "mapping room"),
    "mapping/localize.py": ("new", "mapping room"),
    "mapping/mapfile.py": ("new", "mapping room"),
    "mapping/mapper.py": ("new", "mapping room"),
    "mapping/merged.py": ("new", "mapping room"),
    "mapping/scan_odometry.py": ("new", "mapping room"),
    "mapping/tangent.py": ("new", "mapping room"),
    # registration/
    "registration/association.py": ("existing", "pipeline split by stage (037a107), partly "
                                    "new (cached candidates)"),
    "registration/kernels.py": ("existing", "pipeline split by stage (037a107), partly new"),
    "registration/loop.py": ("existing", "from registration/pipeline.py (037a107)"),
    "registration/prepared.py": ("existing", "from registration/pipeline.py and "
                                 "correspondence.py (037a107)"),
    "registration/initial.py": ("existing", "the --initial grammar of apps/cli.py, "
                                "batch_tasks.py and config.py (9e08d6f)"),
    "registration/parameters.py": ("existing", "from registration/config.py (9104a16)"),
    "registration/parameter_files.py": ("existing", "from registration/config.py (9104a16)"),
    "registration/kernel_cache.py": ("new", "compiled kernels ready at an installed node's "
                                     "first start (fce9ebc), a pure addition"),
    "registration/ambiguity.py": ("new", "ambiguity verdict (issue 23)"),
    "registration/descriptors.py": ("new", "global start on partial overlap (issue 23)"),
    "registration/hopeless.py": ("new", "hopeless-overlap stop (issue 23)"),
    "registration/surface.py": ("new", "surface-moved centroids (issue 23)"),
    "registration/surface_kernels.py": ("new", "surface-moved centroids (issue 23)"),
    "registration/degeneracy.py": ("new", "odometry stack (42d00ed, issue 21)"),
    "registration/deskew.py": ("new", "odometry stack (issue 21)"),
    "registration/localmap.py": ("new", "odometry stack (issue 21)"),
    "registration/map_kernels.py": ("new", "odometry stack (issue 21)"),
    "registration/sampling_terms.py": ("new", "issue 23: the covariance's "
                                        "sampling terms on sparse scans"),
    "registration/map_nearest.py": ("new", "odometry stack: map_kernels' "
                                    "search, moved out of it (issue 20)"),
    "registration/motion.py": ("new", "odometry stack (issue 21)"),
    "registration/odometry.py": ("new", "odometry stack (issue 21)"),
    "registration/odometry_step.py": ("new", "odometry stack (issue 21)"),
    "registration/scan_to_map.py": ("new", "odometry stack (issue 21)"),
    "registration/sweeps.py": ("new", "odometry stack (issue 21)"),
    # ros/
    "ros/registration_core.py": ("existing", "from ros/registration_node.py (827648a)"),
    "ros/lifecycle_node.py": ("existing", "from ros/registration_node.py (827648a), partly "
                              "new (the lifecycle transitions)"),
    "ros/parameters.py": ("existing", "the node's start-up parameters (f7c46d8), partly new"),
    "ros/qos.py": ("existing", "QoS of ros/registration_node.py, partly new (overrides)"),
    "ros/launch_args.py": ("existing", "from launch/registration.launch.py (outside the "
                           "baseline count) and new arguments; counted as existing"),
    "ros/odometry_ros.py": ("new", "odometry on the node (issue 21)"),
    # rosmsg/
    "rosmsg/pointcloud2_write.py": ("existing", "from rosmsg/pointcloud2.py (881a394)"),
    "rosmsg/node_config.py": ("existing", "node.* parameters from registration/config.py "
                              "(e6a5d4e)"),
    "rosmsg/qos_events.py": ("existing", "partly new (incompatible-QoS events), with ros/qos.py"),
    "rosmsg/sequential.py": ("existing", "sequential mode from rosmsg/session.py (f6e2adc), "
                             "partly new (odometry)"),
    "rosmsg/drive_bag.py": ("new", "drive simulator's bag writer (785aa85)"),
    "rosmsg/map_session.py": ("new", "mapping room on the node (issue 25)"),
    # vision/
    "vision/problem.py": ("existing", "from vision/formats.py (6a280ce)"),
    "vision/epipolar_lm.py": ("existing", "LM moved from vision/epipolar.py (b2cb13d)"),
    "vision/bundle_model.py": ("existing", "from vision/bundle.py (0e1d41c)"),
    "vision/bundle_screen.py": ("existing", "from vision/bundle.py (0e1d41c)"),
    "vision/schur_blocks.py": ("existing", "from vision/schur.py and bundle.py (0e1d41c), "
                               "partly new (banded solver)"),
    "vision/kernels.py": ("new", "bundle adjustment's compiled kernels (0e1d41c)"),
    "vision/schur_kernels.py": ("new", "bundle adjustment's compiled Schur kernels (0e1d41c)"),
    "vision/epipolar_verdict.py": ("new", "fundamental matrix verdict (a09b18a, issue 23)"),
}


def count_lines(path: Path) -> int:
    """Return the physical lines of a file, as `wc -l` counts them."""
    return path.read_bytes().count(b"\n")


def baseline_paths(root: Path) -> set:
    """Return the baseline's module paths relative to the package, from git."""
    out = subprocess.run(["git", "ls-tree", "-r", "--name-only", BASELINE_COMMIT, "--", PACKAGE],
                         cwd=root, capture_output=True, text=True, check=True).stdout
    return {p[len(PACKAGE) + 1:] for p in out.split() if p.endswith(".py")}


def main(argv=None) -> int:
    """Print the count: baseline, existing capability now, the reduction, the target."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--list", action="store_true", help="print every module's class")
    args = parser.parse_args(argv)
    root = Path(__file__).resolve().parent.parent
    base = baseline_paths(root)
    totals = {"existing": 0, "new": 0}
    rows = []
    for path in sorted((root / PACKAGE).rglob("*.py")):
        rel = path.relative_to(root / PACKAGE).as_posix()
        if rel in base:
            kind, note = "existing", "baseline path"
        elif rel in MODULES:
            kind, note = MODULES[rel]
        else:
            sys.exit(f"code_size: {PACKAGE}/{rel} is not classified in tools/code_size.py")
        lines = count_lines(path)
        totals[kind] += lines
        rows.append((kind, lines, rel, note))
    if args.list:
        for kind, lines, rel, note in rows:
            print(f"{kind:8} {lines:5} {rel:40} {note}")
    existing = totals["existing"]
    print(f"baseline ({BASELINE_COMMIT}, {len(base)} modules): {BASELINE_LINES:,} lines")
    print(f"existing capability now: {existing:,} lines "
          f"({sum(r[0] == 'existing' for r in rows)} modules)")
    print(f"reduction: {100 * (1 - existing / BASELINE_LINES):.1f} %")
    print(f"target (a fifth shorter): {TARGET_LINES:,} lines; "
          f"{max(0, existing - TARGET_LINES):,} to go")
    print(f"new this round: {totals['new']:,} lines "
          f"({sum(r[0] == 'new' for r in rows)} modules)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
