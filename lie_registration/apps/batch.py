"""
``lie-registration batch MANIFEST --output DIR``: many pairs or bags at once.

Every item of the manifest (apps/manifest.py) is done by
``batch_tasks.run_item`` on an executor (apps/executors.py) and leaves its
JSON result in DIR/pairs or DIR/bags; the run writes DIR/results.csv (and
.parquet where pyarrow is importable), DIR/batch.params.yaml and DIR/batch.json
(docs/cli.md lists the layout and the exit statuses).  A rerun skips every item
whose result file carries its key (``item_key``) and a verdict.  Failures are
recorded against their row and never stop the batch unless ``--fail-fast``.
"""

import dataclasses
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence

from lie_registration.apps import batch_dir
from lie_registration.apps import batch_tasks as tasks
from lie_registration.apps.batch_dir import (BatchError, PARAMS, RECORD,
                                             TABLE)
from lie_registration.apps.batch_tasks import (PAIR_COLUMNS, BAG_COLUMNS,
                                               result_path, run_item,
                                               Settings)
from lie_registration.apps.manifest import Item, read_manifest
from lie_registration.apps.options import version
from lie_registration.apps.tables import write_csv, write_parquet
from lie_registration.clouds.outputs import atomic
from lie_registration.rosmsg.node_config import BatchConfig, NodeConfig

KEY_VERSION = 1


@dataclass
class BatchSummary:
    """What ``run_batch`` did."""

    output: str
    kind: str                          # "pair" or "bag"
    items: int = 0
    ran: int = 0                       # done by this run
    skipped: int = 0                   # complete from an earlier run
    duplicates: int = 0
    not_run: int = 0                   # left by --fail-fast
    counts: Dict[str, int] = field(default_factory=dict)   # table statuses
    rows: int = 0
    seconds: float = 0.0
    table: str = ""
    parquet: Optional[str] = None
    params: str = ""
    record: str = ""
    executor: Dict[str, Any] = field(default_factory=dict)

    @property
    def failures(self) -> int:
        """Rows whose verdict is failed or that have an error."""
        return self.counts.get("failed", 0) + self.counts.get("error", 0)


def default_workers(threads: int = 1) -> int:
    """Return the usable cores divided by the threads per worker."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:                  # not Linux
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, threads))


def default_worker_memory(workers: int) -> int:
    """Return min(4096 MB, 80 % of this machine's memory / workers)."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    return int(min(4096, 0.8 * total / 2 ** 20 / max(1, workers)))


def run_batch(manifest, output, *, config: Optional[NodeConfig] = None,
              workers: Optional[int] = None, ray: Optional[str] = None,
              threads: int = 1, worker_memory: Optional[int] = None,
              max_tasks_per_worker: int = 100, overwrite: bool = False,
              fail_fast: bool = False, progress: Optional[bool] = None,
              bag_options: Optional[Dict[str, Optional[str]]] = None,
              task: Callable = run_item, command: Optional[List[str]] = None,
              inputs: Sequence = ()) -> BatchSummary:
    """
    Do every item of ``manifest``; write the results and the table to DIR.

    :param workers: local worker processes (None: the cores / threads; 0:
        in this process); with ``ray="local"`` the local instance's CPUs.
    :param ray: None (local processes), "local" (a local Ray instance on
        loopback) or a Ray cluster address.
    :param threads: threads per worker (OpenMP/BLAS pools; also
        ``outer.threads`` when the configuration leaves it at auto).
    :param worker_memory: MB per worker (RLIMIT_DATA; Ray: the task's
        memory); None: ``default_worker_memory``; 0: no limit.
    :param overwrite: redo every item; also use a DIR that is not a batch
        directory (apps/batch_dir.py) or was made with another
        configuration.
    :param inputs: other files the run reads (a parameter file).
    :raises ManifestError, BatchError, ExecutorError: before any work.
    """
    from lie_registration.apps.executors import InProcess, LocalProcesses
    from lie_registration.apps.ray_executor import RayCluster

    start = time.perf_counter()
    cfg = BatchConfig.from_dict((config or BatchConfig()).to_dict())
    if cfg.outer.threads is None:
        cfg.set("outer.threads", threads)
    man = read_manifest(manifest)
    out = batch_dir.claim(output, overwrite, [man.path, *inputs])
    if workers is None:
        workers = default_workers(threads)
    if worker_memory is None:
        worker_memory = default_worker_memory(workers or 1) \
            if ray in (None, "local") else 4096
    if workers == 0 and ray is None:
        # In-process: the driver's own memory is not capped (a cap would
        # outlast the batch in a caller's process, e.g. a test session).
        worker_memory = 0
    bag_options = dict(bag_options or {})
    settings = Settings(output=out, config=cfg.to_dict(), threads=threads,
                        memory_mb=int(worker_memory),
                        bag_options=bag_options)
    summary = BatchSummary(out, man.kind, items=len(man.items),
                           duplicates=len(man.duplicates))
    with batch_dir.Lock(out):
        _check_config(out, cfg, overwrite)
        batch_dir.mark(out, man.kind, "pairs" if man.kind == "pair"
                       else "bags", {"manifest": man.path, "command": command,
                                     "version": version(),
                                     "status": "started"})
        batch_dir.sweep(out)
        summary.params = _write_params(out, cfg)
        common = json.dumps([KEY_VERSION, version(), _normalized(cfg),
                             bag_options], sort_keys=True)
        items = [dataclasses.replace(i, key=item_key(i, common))
                 for i in man.items]
        rows: Dict[str, List[dict]] = {}
        todo = []
        for item in items:
            doc = None if overwrite else tasks.read_result(
                result_path(out, item))
            if tasks.is_complete(doc, item.key):
                rows[item.id] = doc["batch"]["rows"]
            else:
                todo.append(item)
        summary.skipped = len(items) - len(todo)
        if ray is not None:
            executor = RayCluster(None if ray == "local" else ray,
                                  workers=workers or None, threads=threads,
                                  memory_mb=worker_memory,
                                  max_calls=max_tasks_per_worker)
        elif workers == 0:
            executor = InProcess()
        else:
            executor = LocalProcesses(
                workers, max_tasks_per_child=max_tasks_per_worker,
                threads=threads)
        stop = []

        def feed():
            for item in todo:
                if stop:
                    return
                yield item

        try:
            with executor, _bar(len(todo), man.kind, progress) as bar:
                tally = dict.fromkeys(tasks.STATUSES[:4], 0)
                for item, value, failure in executor.run(task, feed(),
                                                         settings):
                    if failure is not None:
                        doc = tasks.error_doc(item, settings, failure)
                        tasks.write_json(result_path(out, item), doc)
                        value = {"status": "error",
                                 "rows": doc["batch"]["rows"]}
                    rows[item.id] = value["rows"]
                    summary.ran += 1
                    for row in value["rows"]:
                        tally[row["status"]] = tally.get(row["status"], 0) + 1
                    if fail_fast and value["status"] == "error":
                        stop.append(item)
                    bar.set_postfix(tally, refresh=False)
                    bar.update(1)
        finally:
            batch_dir.sweep(out)
        summary.executor = executor.info()
        summary.not_run = len(todo) - summary.ran
        table = _table(man, items, rows, settings)
        summary.rows = len(table)
        for row in table:
            summary.counts[row["status"]] = summary.counts.get(
                row["status"], 0) + 1
        columns = PAIR_COLUMNS if man.kind == "pair" else BAG_COLUMNS
        summary.table = write_csv(table, columns,
                                  os.path.join(out, TABLE + ".csv"))
        summary.parquet = write_parquet(table, columns,
                                        os.path.join(out, TABLE + ".parquet"))
        summary.seconds = time.perf_counter() - start
        summary.record = _write_record(out, man, summary, settings,
                                       command, stop)
    return summary


def item_key(item: Item, common: str) -> str:
    """
    Hash what makes a result: the row, its files' sizes and times, the rest.

    ``common``: key version, package version, configuration, bag options.
    """
    paths = [item.source, item.target, item.bag]
    if os.path.isabs(item.initial):
        paths.append(item.initial)
    blob = json.dumps([item.identity(), [_stat(p) for p in paths if p],
                       common])
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def _stat(path: str):
    try:
        if os.path.isdir(path):             # a bag: its files
            return sorted((e.name, e.stat().st_size, e.stat().st_mtime_ns)
                          for e in os.scandir(path) if e.is_file())
        st = os.stat(path)
        return [st.st_size, st.st_mtime_ns]
    except OSError:
        return None


def _normalized(cfg: NodeConfig) -> str:
    """Return the configuration as text, without what leaves results alone."""
    flat = cfg.flat()
    flat.pop("outer.threads")
    return json.dumps(flat, sort_keys=True)


def _check_config(out: str, cfg: NodeConfig, overwrite: bool):
    """Refuse a DIR whose results were made with another configuration."""
    from lie_registration.registration.config import ConfigError

    path = os.path.join(out, PARAMS)
    if overwrite or not os.path.exists(path):
        return
    try:
        before = json.loads(_normalized(BatchConfig.from_yaml(path)))
    except ConfigError as err:
        raise BatchError(f"{path}: unreadable ({err}); use --overwrite to "
                         f"start this directory again") from None
    now = json.loads(_normalized(cfg))
    changed = [k for k in now if before.get(k) != now[k]]
    if changed:
        shown = ", ".join(f"{k} {before.get(k)!r} -> {now[k]!r}"
                          for k in changed[:3])
        raise BatchError(
            f"{out} holds results made with another configuration ({shown}"
            f"{', ...' if len(changed) > 3 else ''}): use --overwrite to "
            f"redo them, or another --output")


def _write_params(out: str, cfg: NodeConfig) -> str:
    path = os.path.join(out, PARAMS)
    with atomic(path) as tmp:
        cfg.to_yaml(tmp)
    return path


def _bar(total: int, kind: str, show: Optional[bool]):
    from tqdm import tqdm

    if show is None:
        show = sys.stderr.isatty()
    return tqdm(total=total, unit=kind, desc="registering", file=sys.stderr,
                dynamic_ncols=True, disable=not show)


def _table(man, items, rows, settings) -> List[dict]:
    """Return the table rows in manifest order (duplicates where they are)."""
    # A result from an earlier run carries that manifest's line: renumber.
    table = [(item.row, dict(r, row=item.row)) for item in items
             for r in rows.get(item.id, [])]
    for dup, first in man.duplicates:
        # The first row's result file, the duplicate's own id (if it has one).
        row = tasks.base_row(dataclasses.replace(dup, id=first.id), settings)
        row.update(id=dup.id or first.id, status="duplicate", reasons=(
            f"repeats line {first.row} (the same work): done once, under "
            f"id {first.id}"))
        table.append((dup.row, row))
    table.sort(key=lambda pair: pair[0])
    return [r for _, r in table]


def _write_record(out, man, summary, settings, command, stop) -> str:
    """Write DIR/batch.json: what ran, how, how long, how much memory."""
    record = {
        "command": command, "manifest": man.path, "kind": man.kind,
        "version": version(), "python": sys.version.split()[0],
        "items": summary.items, "ran": summary.ran,
        "skipped_complete": summary.skipped,
        "duplicates": summary.duplicates, "not_run": summary.not_run,
        "stopped_by_fail_fast": stop[0].id if stop else None,
        "status": "interrupted by --fail-fast" if stop else "complete",
        "rows": summary.rows, "counts": summary.counts,
        "seconds": round(summary.seconds, 3),
        "items_per_second": (round(summary.ran / summary.seconds, 4)
                             if summary.seconds else None),
        "threads": settings.threads,
        "worker_memory_mb": settings.memory_mb,
        "driver_peak_rss_mb": tasks.peak_rss_mb(),
        "executor": summary.executor, "table": summary.table,
        "parquet": summary.parquet, "params": summary.params}
    path = os.path.join(out, RECORD)
    tasks.write_json(path, record)
    return path
