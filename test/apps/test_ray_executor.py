"""The batch on a local Ray instance: the same code, on loopback only."""

import os
import sys
from pathlib import Path

import numpy as np

from lie_registration.apps import batch, ray_executor
from apps.test_batch import (assert_near, config, dying_task, estimate_of,
                             table, write_manifest)


def test_ray_runs_the_same_code_on_loopback_only(scans, tmp_path,
                                                 monkeypatch):
    """A local Ray instance: the same numbers, a dead worker, 127.0.0.1."""
    d, truths = scans
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        [str(Path(__file__).parents[1])] + sys.path))  # dying_task: apps.test_batch
    man = write_manifest(d / "ray.csv", [
        "scan1_a.npz,scan1_b.pcd,,,one", "scan2_a.npz,scan2_b.pcd,,,two",
        "scan1_a.npz,scan1_b.pcd,identity,,dies", "nowhere.npz,x.pcd,,,bad"])
    out = tmp_path / "ray"
    s = batch.run_batch(man, out, config=config(), ray="local", workers=2,
                        task=dying_task, progress=False)
    rows = {r["id"]: r for r in table(out)}
    assert rows["one"]["status"] == rows["two"]["status"] == "ok"
    assert_near(estimate_of(rows["two"]), truths[2])
    assert "worker process died" in rows["dies"]["error"]
    assert "no such file" in rows["bad"]["error"]
    ex = s.executor
    assert ex["kind"] == "ray" and ex["cpus"] == 2
    assert ex["listening"] and ex["loopback_only"], ex["listening"]
    assert ex["init_seconds"] > 0
    local = batch.run_batch(man, tmp_path / "here", config=config(),
                            workers=0, progress=False)
    assert local.counts["ok"] >= 1
    here = {r["id"]: r for r in table(tmp_path / "here")}
    assert np.allclose(estimate_of(here["one"]).matrix(),
                       estimate_of(rows["one"]).matrix(), atol=1e-12)


def test_loopback_rule():
    """What counts as listening on loopback only."""
    assert ray_executor._loopback("127.0.0.1:5")
    assert ray_executor._loopback("::ffff:127.0.0.1:5")
    assert ray_executor._loopback("::1:5")
    assert not ray_executor._loopback("0.0.0.0:5")
    assert not ray_executor._loopback(":::5")
    assert not ray_executor._loopback("192.0.2.2:5")
    assert ray_executor._loopback_address("127.0.0.1:6379")
    assert ray_executor._loopback_address("ray://localhost:10001")
    assert not ray_executor._loopback_address("auto")
    assert not ray_executor._loopback_address("head.example:6379")
