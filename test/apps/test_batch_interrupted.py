"""
A batch stopped midway: by SIGTERM, Ctrl-C, a signal inside C code, a lock.

The results written stand, nothing is left half-written, a rerun goes on,
and two batches never write one directory at once.
"""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from lie_registration.apps import batch, batch_dir, batch_tasks
from lie_registration.apps.batch_tasks import run_item
from lie_registration.clouds.outputs import is_temporary
from apps.test_batch import config, leftovers, VOXEL, write_manifest


def test_a_directory_in_use_is_refused(scans, tmp_path):
    """Two batches never write the same directory at once."""
    d, _ = scans
    man = write_manifest(d / "one.csv", ["scan1_a.npz,scan1_b.pcd,,,"])
    out = tmp_path / "out"
    out.mkdir()
    with batch_dir.Lock(str(out)):
        with pytest.raises(batch_dir.BatchError, match="another batch is "
                           f"writing here \\(pid {os.getpid()}\\)"):
            batch.run_batch(man, out, workers=0, progress=False)


def test_a_terminated_run_leaves_no_partial_files(scans, tmp_path):
    """SIGTERM: the results written stand, nothing half-written; rerun."""
    d, _ = scans
    lines = [f"scan{k % 2}_a.npz,scan{k % 2}_b.pcd,{start},,{k}"
             for k, start in enumerate(["", "", "identity", "identity"])]
    man = write_manifest(d / "many.csv", lines)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "lie_registration.apps.cli", "batch",
           str(man), "-o", str(out), "--workers", "1", "--set",
           f"preprocess.voxel_size={VOXEL}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not results(out) and proc.poll() is None:     # a result, whole
        assert time.monotonic() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "rerun the same command to go on" in err
    assert not leftovers(out)
    assert not (out / "results.csv").exists()
    done = results(out)
    assert 1 <= len(done) < 4
    for path in done:
        assert json.loads(path.read_text())["status"] == "ok"
    s = batch.run_batch(man, out, config=config(), workers=0,
                        progress=False)
    assert s.skipped == len(done) and s.ran == 4 - len(done)
    assert s.counts == {"ok": 4}


def results(out) -> list:
    """Return the pair results written whole (not their hidden temporaries)."""
    return sorted(p for p in (out / "pairs").glob("*.json")
                  if not is_temporary(p.name))


def interrupted_task(item, settings):
    """run_item, but Ctrl-C arrives while writing the second result."""
    if item.id == "second":
        real = batch_tasks.os.replace

        def replace(src, dst):
            raise KeyboardInterrupt
        batch_tasks.os.replace = replace
        try:
            return run_item(item, settings)
        finally:
            batch_tasks.os.replace = real
    return run_item(item, settings)


def test_ctrl_c_while_a_result_is_written(scans, tmp_path):
    """No temporary file, no table; the first result stands."""
    d, _ = scans
    man = write_manifest(d / "two.csv", ["scan1_a.npz,scan1_b.pcd,,,first",
                                         "scan2_a.npz,scan2_b.pcd,,,second"])
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        batch.run_batch(man, out, config=config(), workers=0,
                        progress=False, task=interrupted_task)
    assert [p.name for p in (out / "pairs").iterdir()] == ["first.json"]
    assert not leftovers(out) and not (out / "results.csv").exists()


def test_a_signal_wrapped_by_c_code_leaves_no_result(
        scans, tmp_path, monkeypatch):
    """SIGTERM as numba's SystemError's cause: the worker unwinds, no file."""
    def pair(item, settings):
        try:
            raise SystemExit(143)
        except SystemExit as err:
            raise SystemError("returned a result with an exception set") \
                from err
    monkeypatch.setattr(batch_tasks, "_run_pair", pair)
    d, _ = scans
    man = write_manifest(d / "one.csv", ["scan1_a.npz,scan1_b.pcd,,,one"])
    out = tmp_path / "out"
    with pytest.raises(SystemExit):
        batch.run_batch(man, out, config=config(), workers=0,
                        progress=False)
    assert not list((out / "pairs").glob("*.json"))
    assert not leftovers(out) and not (out / "results.csv").exists()
