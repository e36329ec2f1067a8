"""
``lie-registration batch MANIFEST --output DIR``: the command.

Options, the configuration and the report around ``apps.batch.run_batch``
(see apps/batch.py for what a batch does and apps/batch_dir.py for what
it does with DIR).
"""

import sys

from lie_registration.apps.bag_command import add_bag_options
from lie_registration.apps.batch import BatchError, BatchSummary, run_batch
from lie_registration.apps.options import (add_config_options, CliError,
                                           EXIT_FAILED, HelpFormatter,
                                           read_config)


def add_parser(sub) -> None:
    """Add ``batch`` to the ``lie-registration`` subcommands."""
    p = sub.add_parser(
        "batch", help="register many pairs or bags: local worker processes "
        "or Ray, resumable, one table",
        description="Register every pair (or bag) of MANIFEST on local "
        "worker processes or a Ray cluster; per item a JSON result in "
        "DIR/pairs (DIR/bags), one table DIR/results.csv (and .parquet with "
        "pyarrow), the configuration in DIR/batch.params.yaml and the run "
        "in DIR/batch.json.  A rerun skips complete results and redoes the "
        "rest; failures are recorded, never stop the batch; exit 3 when any "
        "row failed or has an error, 1 when the manifest, the options or DIR "
        "are refused (before any work).  DIR must be new, empty or an "
        "earlier batch's; the batch never removes a file it did not make.",
        formatter_class=HelpFormatter)
    p.add_argument("manifest", metavar="MANIFEST", help="CSV of cloud pairs "
                   "(header: source,target[,initial][,model][,id]), CSV "
                   "with a 'bag' column, or a directory of bags; relative "
                   "paths are relative to the manifest")
    p.add_argument("--output", "-o", required=True, metavar="DIR",
                   help="results directory (created; reused by a rerun; "
                   "another existing directory only with --overwrite)")
    e = p.add_argument_group("where it runs")
    e.add_argument("--workers", type=int, metavar="N", help="worker "
                   "processes (default: the cores / --threads; 0: in this "
                   "process, for debugging); with a local --ray, its CPUs")
    e.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                   help="run as Ray tasks: without ADDRESS a local Ray "
                   "instance on loopback only; else a running cluster "
                   "(auto, HOST:6379, ray://HOST:10001)")
    e.add_argument("--threads", type=int, default=1, metavar="N",
                   help="threads per worker: KISS-ICP and KD-tree "
                   "(outer.threads, when it is 0), OpenMP and BLAS pools")
    e.add_argument("--worker-memory", type=int, metavar="MB",
                   help="memory limit per worker (data segment; Ray: the "
                   "task's memory); default min(4096, 80%% of RAM / "
                   "workers), 0: none")
    e.add_argument("--max-tasks-per-worker", type=int, default=100,
                   metavar="N", help="replace a worker process after N "
                   "items (0: never)")
    add_config_options(p.add_argument_group("registration"),
                       "preprocess.voxel_size=0.5")
    add_bag_options(p.add_argument_group("bags (as lie-registration bag)"))
    r = p.add_argument_group("run")
    r.add_argument("--overwrite", action="store_true", help="redo every "
                   "item, also in a DIR made with another configuration; use "
                   "a DIR that is not a batch directory (its other files "
                   "are left alone)")
    r.add_argument("--fail-fast", action="store_true", help="stop feeding "
                   "items after the first error (a 'failed' verdict is not "
                   "one)")
    r.add_argument("--no-progress", action="store_true",
                   help="no progress bar (it shows only on a terminal)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``lie-registration batch``; return the exit status."""
    from lie_registration.apps.executors import ExecutorError
    from lie_registration.apps.manifest import ManifestError

    for name in ("threads", "workers", "worker_memory",
                 "max_tasks_per_worker"):
        value = getattr(args, name)
        if value is not None and value < (1 if name == "threads" else 0):
            raise CliError(f"--{name.replace('_', '-')} must be at least "
                           f"{1 if name == 'threads' else 0}, got {value}")
    cfg = read_config(args, {"node.mode": args.mode}, node=True)
    bag_options = {k: getattr(args, k) for k in (
        "source_topic", "target_topic", "topic", "storage")
        if getattr(args, k) is not None}
    try:
        s = run_batch(args.manifest, args.output, config=cfg,
                      workers=args.workers, ray=args.ray,
                      threads=args.threads, worker_memory=args.worker_memory,
                      max_tasks_per_worker=args.max_tasks_per_worker,
                      overwrite=args.overwrite, fail_fast=args.fail_fast,
                      progress=False if args.no_progress else None,
                      bag_options=bag_options, command=sys.argv,
                      inputs=[args.params_file])
    except (ManifestError, BatchError, ExecutorError) as err:
        raise CliError(str(err)) from None
    except (KeyboardInterrupt, SystemExit):
        print("lie-registration batch: stopped; the results written so "
              "far stand, rerun the same command to go on",
              file=sys.stderr)
        raise
    print(_report(s))
    if s.failures or s.not_run:
        print(f"lie-registration: {s.failures} of {s.rows} rows failed or "
              f"have an error" + (f", {s.not_run} items not run "
                                  f"(--fail-fast)" if s.not_run else "")
              + f" (see {s.table})", file=sys.stderr)
        return EXIT_FAILED
    return 0


def _report(s: BatchSummary) -> str:
    """Return the lines ``batch`` prints after a run."""
    what = "pairs" if s.kind == "pair" else "bags"
    counts = ", ".join(f"{n} {k}" for k, n in sorted(s.counts.items()))
    ex = s.executor
    where = ex.get("kind", "")
    if where == "local":
        n = ex["workers"]
        where = f"{n} local worker process{'es' if n != 1 else ''}"
    elif where == "ray":
        where = (f"Ray ({ex['address']}, {ex['cpus']} CPUs, started in "
                 f"{ex['init_seconds']:.1f} s)")
    rate = s.ran / s.seconds if s.seconds else 0.0
    noun = what if s.items != 1 else what[:-1]
    lines = [f"{s.items} {noun}: {s.ran} done now, {s.skipped} complete "
             f"from an earlier run" + (f", {s.duplicates} duplicate row"
                                       f"{'s' if s.duplicates != 1 else ''}"
                                       if s.duplicates else ""),
             f"{s.rows} row{'s' if s.rows != 1 else ''}: {counts or 'none'}",
             f"{where}: {s.seconds:.1f} s, {rate:.2f} {what}/s"
             if s.ran else f"nothing to do ({s.seconds:.1f} s)",
             f"wrote {s.table}" + (f", {s.parquet}" if s.parquet else
                                   " (no pyarrow: no Parquet)"),
             f"wrote {s.params} and {s.record}"]
    return "\n".join(lines)
