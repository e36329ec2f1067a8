"""
A batch's own directory: claimed, marked, locked and cleaned.

``lie-registration batch`` writes only into its output directory DIR, and
never deletes a file it did not create.  ``claim`` decides whether DIR
may be used: a new or empty directory is made the batch's own; one that
holds the run record ``batch.json`` of an earlier batch is resumed; any
other existing directory is refused unless ``--overwrite`` (then the
batch writes its files beside what is there and touches nothing else).
The record is written at once (``mark``), before any work, so an
interrupted first run still leaves DIR recognisable.  ``sweep`` removes
only what killed writers left: hidden temporaries named by
clouds/outputs.py (``is_temporary``), in DIR, DIR/pairs and DIR/bags of a
marked directory.  ``Lock`` keeps two batches out of one directory.
"""

import fcntl
import json
import os
import shutil
from typing import Iterable

from lie_registration.clouds.outputs import input_conflict, is_temporary
from lie_registration.errors import LieRegistrationError

RECORD = "batch.json"
PARAMS = "batch.params.yaml"
LOCK = ".batch.lock"
TABLE = "results"
FOLDERS = ("pairs", "bags")
OWN_FILES = (RECORD, PARAMS, LOCK, TABLE + ".csv", TABLE + ".parquet")


class BatchError(LieRegistrationError, ValueError):
    """The output directory cannot be used as asked: nothing is run."""


def is_batch_directory(out: str) -> bool:
    """Whether ``out`` holds the run record of a batch (batch.json)."""
    try:
        with open(os.path.join(out, RECORD), encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and "manifest" in doc and "kind" in doc


def claim(output, overwrite: bool, inputs: Iterable) -> str:
    """
    Return DIR as an absolute path, created if new; BatchError if refused.

    ``inputs``: the manifest and parameter file, which no output may be
    (nor may DIR, its pairs/ or bags/ lie in an input directory).
    """
    out = os.path.abspath(os.path.expanduser(str(output)))
    inputs = [i for i in inputs if i]
    for path in [out] + [os.path.join(out, n) for n in FOLDERS + OWN_FILES]:
        why = input_conflict(path, inputs)
        if why:
            raise BatchError(f"{path}: the batch's output {why}: refused "
                             f"(choose another --output)")
    if not os.path.isdir(os.path.dirname(out)):
        raise BatchError(f"{out}: cannot create the output directory: "
                         f"{os.path.dirname(out)} does not exist")
    if os.path.exists(out) and not os.path.isdir(out):
        raise BatchError(f"{out}: exists and is not a directory")
    # The lock alone: a batch stopped before it wrote its record.
    if os.path.isdir(out) and set(os.listdir(out)) - {LOCK} \
            and not overwrite and not is_batch_directory(out):
        raise BatchError(f"{out}: exists and is not a batch directory (no "
                         f"{RECORD}): use --overwrite to write the batch's "
                         f"files beside what is there, or another --output")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as err:
        raise BatchError(f"{out}: cannot create: {err.strerror}") from None
    if not os.access(out, os.W_OK):
        raise BatchError(f"{out}: not writable")
    return out


def mark(out: str, kind: str, folder: str, record: dict) -> None:
    """Make DIR the batch's own: its folder for results and the record."""
    from lie_registration.apps.batch_tasks import write_json

    os.makedirs(os.path.join(out, folder), exist_ok=True)
    if not is_batch_directory(out):
        write_json(os.path.join(out, RECORD), dict(record, kind=kind))


class Lock:
    """One batch at a time in a directory (an flock on DIR/.batch.lock)."""

    def __init__(self, out: str):
        """Remember the lock file of ``out``."""
        self.path = os.path.join(out, LOCK)
        self.file = None

    def __enter__(self):
        """Take the lock or raise BatchError naming its holder."""
        self.file = open(self.path, "a+")
        try:
            fcntl.flock(self.file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.file.seek(0)
            owner = self.file.read().strip() or "?"
            self.file.close()
            raise BatchError(f"{os.path.dirname(self.path)}: another batch "
                             f"is writing here (pid {owner})") from None
        self.file.seek(0)
        self.file.truncate()
        self.file.write(str(os.getpid()))
        self.file.flush()
        return self

    def __exit__(self, *exc):
        """Release the lock."""
        self.file.close()
        return False


def sweep(out: str) -> None:
    """Remove the temporaries interrupted writers left in DIR (ours only)."""
    if not is_batch_directory(out):
        return
    for folder in [os.path.join(out, f) for f in FOLDERS] + [out]:
        if not os.path.isdir(folder):
            continue
        for entry in os.scandir(folder):
            if not is_temporary(entry.name):
                continue
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path, ignore_errors=True)
            else:
                os.unlink(entry.path)
