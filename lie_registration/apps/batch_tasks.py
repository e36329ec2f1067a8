"""
The work of one batch item, as a worker process (or a Ray task) does it.

``run_item(item, settings)`` is the one function every executor runs, so a
pair is registered by the same code on a local worker or a Ray task.  The
worker reads the clouds itself (items carry paths, never arrays), registers
them (a bag: ``process_bag``) and writes the item's JSON result atomically,
so a result file that exists is complete.  What goes wrong with one item is
recorded in its result (status "error" and the reason), never raised.  A
pair's JSON is ``align --json``'s document plus a ``batch`` section (the key,
the table rows, time, peak memory, host).  With ``settings.memory_mb`` the
worker's data segment is capped (``RLIMIT_DATA``), so a runaway pair raises
MemoryError, recorded against it, instead of taking the machine down; thread
pools are held at ``settings.threads``.
"""

import errno
import json
import os
import resource
import socket
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from lie_registration.apps.tables import BAG_ROW_COLUMNS, ESTIMATE_COLUMNS
from lie_registration.apps.options import version
from lie_registration.apps.manifest import Item
from lie_registration.apps.signals import signal_cause
from lie_registration.errors import LieRegistrationError

# Table columns.  Pair manifests: one row per pair; bag manifests: one row
# per registered pair of every bag (a bag that cannot be read: one row).
ITEM_COLUMNS = ("row", "id")
RUN_COLUMNS = ("seconds", "cpu_seconds", "peak_rss_mb", "host", "result")
PAIR_COLUMNS = (ITEM_COLUMNS + ("source", "target", "initial", "model",
                                "status", "reasons", "error")
                + ESTIMATE_COLUMNS + RUN_COLUMNS)
BAG_COLUMNS = ITEM_COLUMNS + ("bag",) + BAG_ROW_COLUMNS + RUN_COLUMNS
# Statuses of a table row: the verdict, or why there is none.
VERDICTS = ("ok", "suspect", "failed")
STATUSES = VERDICTS + ("error", "duplicate")
# A bag item that was processed (its pairs carry their own status).
DONE = "done"
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                    "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


class ItemError(LieRegistrationError, ValueError):
    """What is wrong with one manifest row (recorded, not raised further)."""


@dataclass(frozen=True)
class Settings:
    """What every worker needs besides its item (small, picklable)."""

    output: str                        # the batch's output directory
    config: Dict[str, Any]             # NodeConfig.to_dict()
    threads: int = 1
    memory_mb: int = 0                 # RLIMIT_DATA per worker; 0: none
    bag_options: Dict[str, Optional[str]] = field(default_factory=dict)


def result_path(output: str, item: Item) -> str:
    """Return where an item's JSON result lives."""
    folder = "pairs" if item.kind == "pair" else "bags"
    return os.path.join(output, folder, item.id + ".json")


def bag_output(output: str, item: Item) -> str:
    """Return the output bag of a bag item (its CSV is beside it)."""
    return os.path.join(output, "bags", item.id)


def run_item(item: Item, settings: Settings) -> Dict[str, Any]:
    """Do one item and write its JSON result; return status and rows."""
    _prepare_process(settings)
    start, cpu = time.perf_counter(), time.process_time()
    try:
        if item.kind == "pair":
            doc = _run_pair(item, settings)
        else:
            doc = _run_bag(item, settings)
    except Exception as err:
        cause = signal_cause(err)
        if cause is not None:
            # SIGTERM (the driver stopping its workers) that C code wrapped
            # (numba's SystemError while it loads a kernel): unwind as the
            # signal does, no result file (seen once in test_batch's
            # terminated run as an "error" result).
            raise cause
        if out_of_memory(err):
            doc = error_doc(item, settings, (
                f"out of memory: the worker's limit is {settings.memory_mb} "
                f"MB (--worker-memory)" if settings.memory_mb
                else "out of memory"))
        else:
            doc = error_doc(item, settings, describe(err))
        if not isinstance(err, (ValueError, MemoryError)):  # not known input
            doc["batch"]["traceback"] = traceback.format_exc()
    run = {"seconds": round(time.perf_counter() - start, 4),
           "cpu_seconds": round(time.process_time() - cpu, 4),
           "peak_rss_mb": peak_rss_mb(), "host": socket.gethostname()}
    doc["batch"].update(run, pid=os.getpid(), version=version())
    for row in doc["batch"]["rows"]:
        row.update(run)
    write_json(result_path(settings.output, item), doc)
    return {"status": doc["status"], "rows": doc["batch"]["rows"]}


def out_of_memory(err: BaseException) -> bool:
    """
    Whether ``err`` means the process ran out of memory.

    A MemoryError, or what a memory limit does to a library that loads a
    compiled extension (ImportError "failed to map segment from shared
    object") or maps a file (OSError ENOMEM, "Cannot allocate memory").
    """
    if isinstance(err, MemoryError):
        return True
    if isinstance(err, OSError) and err.errno == errno.ENOMEM:
        return True
    text = str(err).lower()
    return isinstance(err, (ImportError, OSError)) and (
        "failed to map segment" in text or "cannot allocate memory" in text)


def peak_rss_mb() -> float:
    """
    Return this process's peak resident memory (MB) since it started.

    Linux's VmHWM: ``ru_maxrss`` would carry the parent's peak across the
    fork and exec that started the process.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024.0, 1)
    except OSError:
        pass
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                 / 1024.0, 1)


def describe(err: BaseException) -> str:
    """Return an exception as one line; our input errors need no type."""
    from lie_registration.rosmsg.bags import one_line

    text = one_line(err)
    return text if isinstance(err, ValueError) else (
        f"{type(err).__name__}: {text}")


def error_doc(item: Item, settings: Settings, message: str) -> dict:
    """Return the result document of an item that produced no estimate."""
    row = base_row(item, settings)
    row.update(status="error", error=message)
    doc = {"status": "error", "reasons": [message], "error": message}
    if item.kind == "pair":
        doc.update(source=item.source, target=item.target)
    else:
        doc["bag"] = item.bag
    doc["batch"] = _info(item, [row])
    return doc


def base_row(item: Item, settings: Settings) -> Dict[str, Any]:
    """Return a table row with the item's own columns filled in."""
    if item.kind == "pair":
        row = dict.fromkeys(PAIR_COLUMNS, "")
        row.update(source=item.source, target=item.target,
                   initial=item.initial, model=item.model)
    else:
        row = dict.fromkeys(BAG_COLUMNS, "")
        row["bag"] = item.bag
    row.update(row=item.row, id=item.id, result=os.path.relpath(
        result_path(settings.output, item), settings.output))
    return row


def _info(item: Item, rows: List[dict]) -> Dict[str, Any]:
    return {"id": item.id, "row": item.row, "kind": item.kind,
            "key": item.key, "rows": rows}


def _run_pair(item: Item, settings: Settings) -> dict:
    from lie_registration.apps.tables import estimate_columns
    from lie_registration.clouds.files import read_cloud_pair
    from lie_registration.registration.errors import RegistrationInputError
    from lie_registration.registration.initial import parse_initial
    from lie_registration.registration.pipeline import register
    from lie_registration.rosmsg.node_config import NodeConfig

    cfg = NodeConfig.from_dict(settings.config)
    if item.model:
        cfg.set("estimation.model", item.model)
    for name in ("source", "target"):
        if not getattr(item, name):
            raise ItemError(f"the row has no {name} file")
    try:
        initial = parse_initial(item.initial)
    except RegistrationInputError as err:
        raise ItemError(str(err)) from None
    source, target, dropped = read_cloud_pair(
        item.source, item.target,
        paired=cfg.correspondence.method == "index",
        covariance_kind=cfg.covariance.kind)
    result = register(source, target, cfg, initial=initial)
    doc = result.to_dict()
    doc.update(source=item.source, target=item.target,
               dropped_nonfinite=dropped)
    row = base_row(item, settings)
    row.update(status=result.status, reasons="; ".join(result.reasons))
    row.update(estimate_columns(result))
    doc["batch"] = _info(item, [row])
    return doc


def _run_bag(item: Item, settings: Settings) -> dict:
    import csv

    from lie_registration.apps.bag import process_bag
    from lie_registration.rosmsg.node_config import NodeConfig

    cfg = NodeConfig.from_dict(settings.config)
    output = bag_output(settings.output, item)
    opts = settings.bag_options
    summary = process_bag(item.bag, output, config=cfg,
                          csv_path=output + ".csv", overwrite=True,
                          progress=False,
                          source_topic=opts.get("source_topic"),
                          target_topic=opts.get("target_topic"),
                          topic=opts.get("topic"),
                          storage=opts.get("storage"))
    rows = []
    with open(output + ".csv", newline="") as f:
        for values in csv.DictReader(f):
            row = base_row(item, settings)
            row.update(values)
            rows.append(row)
    doc = {"status": DONE, "bag": item.bag, "output": output,
           "csv": output + ".csv", "params": str(summary.params),
           "topics": list(summary.topics), "clouds": summary.clouds,
           "pairs": summary.pairs, "registered": summary.ok,
           "failed": summary.failed, "unpaired": summary.unpaired,
           "bad_stamps": summary.bad_stamps,
           "out_of_order": summary.out_of_order,
           "corrupt_messages": summary.corrupt,
           "bag_seconds": summary.seconds}
    doc["batch"] = _info(item, rows)
    return doc


def write_json(path: str, doc: dict) -> None:
    """Write ``doc`` under ``path`` atomically (clouds/outputs.py)."""
    from lie_registration.clouds.outputs import atomic, write_text

    text = json.dumps(doc, indent=1, allow_nan=True, default=_plain)
    with atomic(path) as tmp:
        write_text(tmp, text)


def _plain(value):
    """JSON for numpy scalars and arrays."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def read_result(path: str) -> Optional[dict]:
    """Return a result document, or None if it is missing or unreadable."""
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or not isinstance(doc.get("batch"), dict):
        return None
    return doc


def is_complete(doc: Optional[dict], key: str) -> bool:
    """Whether a result stands: made with ``key`` and not an error."""
    return (doc is not None and doc["batch"].get("key") == key
            and doc.get("status") in VERDICTS + (DONE,))


_PREPARED: Dict[str, Any] = {}


def limit_threads(threads: int) -> None:
    """Hold the thread pools of libraries loaded from now on at ``threads``."""
    for name in THREAD_VARIABLES:
        os.environ[name] = str(threads)


def _prepare_process(settings: Settings) -> None:
    """Cap this process's memory and threads (once per process)."""
    if _PREPARED.get("settings") == (settings.threads, settings.memory_mb):
        return
    limit_threads(settings.threads)
    soft, hard = resource.getrlimit(resource.RLIMIT_DATA)
    _PREPARED.setdefault("rlimit", soft)
    limit = (settings.memory_mb * 2 ** 20 if settings.memory_mb
             else _PREPARED["rlimit"])
    if hard != resource.RLIM_INFINITY and limit > hard:
        limit = hard
    resource.setrlimit(resource.RLIMIT_DATA, (limit, hard))
    _PREPARED["settings"] = (settings.threads, settings.memory_mb)
