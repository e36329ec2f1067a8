"""
lie-registration batch: many pairs or bags, local processes or Ray, resumable.

The clouds are simulated street scans written as files (independent scans
of one scene, known similarities); the batch must reproduce the truths,
record every bad row with its reason, survive workers that die, resume
without redoing complete results and record a worker over its memory
limit.  The helpers here serve the other batch tests too.
"""

import csv
import json
import os
import resource
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

from lie_registration.apps import batch
from lie_registration.apps.batch_tasks import run_item
from lie_registration.apps.cli import main
from lie_registration.clouds import simulate
from lie_registration.clouds.outputs import is_temporary
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration.config import RegistrationConfig
from rosmsg.test_bags import cloud_msg, write_bag

VOXEL = 0.8
HEADER = "source,target,initial,model,id"


def config() -> RegistrationConfig:
    """Return the configuration the tests register with."""
    cfg = RegistrationConfig()
    cfg.set("preprocess.voxel_size", VOXEL)
    return cfg


def write_manifest(path, lines, header=HEADER) -> Path:
    """Write a manifest file; return its path."""
    path = Path(path)
    path.write_text("\n".join([header] + list(lines)) + "\n")
    return path


def table(out) -> list:
    """Return the rows of DIR/results.csv."""
    with open(Path(out) / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def estimate_of(row) -> SimilarityEstimate:
    """Return the estimate a table row carries."""
    q = [float(row[f"rotation_q{k}"]) for k in "xyzw"]
    return SimilarityEstimate(
        rotation=so3.from_quaternion(q),
        translation=np.array([float(row[f"translation_{k}"])
                              for k in "xyz"]), scale=float(row["scale"]))


def assert_near(est, truth):
    """Assert bench_pair's success: 10 mrad, 0.1 m, scale within 1e-3."""
    rel = est.rotation @ truth.rotation.T
    assert np.linalg.norm(so3.log(rel)) < 1e-2
    assert np.linalg.norm(est.translation - truth.translation) < 0.1
    assert abs(est.scale - truth.scale) < 1e-3


def leftovers(out) -> list:
    """Return temporary files or folders anywhere below ``out``."""
    return [str(p) for p in Path(out).rglob("*") if is_temporary(p.name)]


def dying_task(item, settings):
    """run_item, except that the worker dies on "dies" (and once on "flaky")."""
    if item.id == "dies":
        os.kill(os.getpid(), signal.SIGKILL)
    if item.id == "flaky":
        marker = Path(settings.output) / "flaky-died-once"
        if not marker.exists():
            marker.touch()
            os.kill(os.getpid(), signal.SIGKILL)
    return run_item(item, settings)


def _bad_rows(d):
    """Manifest rows that must each fail with their own reason."""
    (d / "truncated.npz").write_bytes(
        (d / "scan0_a.npz").read_bytes()[:300])
    shear = "1 0.3 0 0  0 1 0 0  0 0 1 0  0 0 0 1"
    return {
        "missing": ("nowhere.ply,scan0_b.pcd,,,missing",
                    "nowhere.ply: no such file"),
        "truncated": ("truncated.npz,scan0_b.pcd,,,truncated",
                      "truncated.npz: cannot read"),
        "few": ("scan0_a.npz,scan0_b.pcd,1 2 3,,few",
                "3 numbers; expected 16"),
        "shear": (f"scan0_a.npz,scan0_b.pcd,{shear},,shear",
                  "not s R (a scaled rotation)"),
        "nojson": ("scan0_a.npz,scan0_b.pcd,guess.json,,nojson",
                   "guess.json: cannot read"),
        "model": ("scan0_a.npz,scan0_b.pcd,,affine,model",
                  "estimation.model must be one of"),
        "empty": (",scan0_b.pcd,,,empty", "the row has no source file"),
    }


def test_pairs_on_worker_processes(scans, tmp_path):
    """Truths recovered, bad rows recorded, dead workers survived, one table."""
    d, truths = scans
    t1 = truths[1]
    q = so3.to_quaternion(t1.rotation)
    start7 = " ".join(repr(float(v)) for v in [*t1.translation, *q])
    (d / "start2.json").write_text(json.dumps(
        {"matrix": truths[2].matrix().tolist()}))
    bad = _bad_rows(d)
    lines = ["scan0_a.npz,scan0_b.pcd,,rigid,",
             f"scan1_a.npz,scan1_b.pcd,{start7},,",
             "scan2_a.npz,scan2_b.pcd,start2.json,,",
             "scan0_a.npz,scan0_b.pcd,,rigid,"]          # a duplicate
    lines += [row for row, _ in bad.values()]
    lines += ["scan1_a.npz,scan1_b.pcd,identity,,flaky",
              "scan2_a.npz,scan2_b.pcd,centroid,,dies"]
    man = write_manifest(d / "pairs.csv", lines)
    out = tmp_path / "out"
    s = batch.run_batch(man, out, config=config(), workers=2,
                        task=dying_task, progress=False)
    rows = table(out)
    assert [int(r["row"]) for r in rows] == list(range(2, 15))
    for r, truth in zip(rows[:3], truths):
        assert r["status"] == "ok", r
        assert_near(estimate_of(r), truth)
    assert rows[0]["model"] == "rigid" and float(rows[0]["scale"]) == 1.0
    assert rows[3]["status"] == "duplicate" and "line 2" in rows[3]["reasons"]
    assert rows[-2]["id"] == "flaky" and rows[-2]["status"] == "ok"
    assert rows[-1]["id"] == "dies" and rows[-1]["status"] == "error"
    assert "worker process died" in rows[-1]["error"]
    by_id = {r["id"]: r for r in rows}
    for key, (_, message) in bad.items():
        assert by_id[key]["status"] == "error"
        assert message in by_id[key]["error"], by_id[key]["error"]
    assert s.counts == {"ok": 4, "duplicate": 1, "error": 8}
    assert s.failures == 8 and s.ran == 12 and s.skipped == 0
    assert s.executor["pool_restarts"] >= 1          # flaky and dies
    assert s.executor["retried_alone"] >= 2
    # Each row's JSON: align's document with the batch section.
    doc = json.loads((out / rows[1]["result"]).read_text())
    assert doc["status"] == "ok" and doc["source"] == rows[1]["source"]
    est = SimilarityEstimate.from_dict(doc)
    assert np.allclose(est.matrix(), estimate_of(rows[1]).matrix(),
                       atol=1e-12)
    assert doc["batch"]["id"] == rows[1]["id"] and doc["batch"]["key"]
    assert 0 < float(rows[1]["peak_rss_mb"]) < s_memory(s)
    # The Parquet file: the same table, with typed columns.
    import pyarrow.parquet as pq
    pt = pq.read_table(out / "results.parquet").to_pylist()
    assert [p["id"] for p in pt] == [r["id"] for r in rows]
    assert pt[1]["scale"] == float(rows[1]["scale"])
    assert pt[1]["row"] == 3 and pt[1]["converged"] is True
    used = RegistrationConfig.from_yaml(out / "batch.params.yaml")
    assert used.preprocess.voxel_size == VOXEL and used.outer.threads == 1
    record = json.loads((out / "batch.json").read_text())
    assert record["counts"] == s.counts and record["ran"] == 12
    assert record["driver_peak_rss_mb"] > 0
    assert not leftovers(out)


def s_memory(summary) -> float:
    """Return the worker memory limit a run used (MB)."""
    record = json.loads(Path(summary.record).read_text())
    return record["worker_memory_mb"]


def test_rerun_skips_complete_results(scans, tmp_path):
    """Errors and changed inputs are done again; nothing else is."""
    d, _ = scans
    work = tmp_path / "work"
    work.mkdir()
    for name in ("scan0_a.npz", "scan0_b.pcd", "scan1_a.npz", "scan1_b.pcd"):
        (work / name).write_bytes((d / name).read_bytes())
    man = write_manifest(work / "m.csv", [
        "scan0_a.npz,scan0_b.pcd,,,a", "scan1_a.npz,scan1_b.pcd,,,b",
        "later.npz,scan1_b.pcd,,,c"])
    out = tmp_path / "out"
    run = {"config": config(), "workers": 0, "progress": False}
    limit = resource.getrlimit(resource.RLIMIT_DATA)
    s = batch.run_batch(man, out, **run)
    assert (s.ran, s.skipped, s.counts) == (3, 0, {"ok": 2, "error": 1})
    # In-process: no memory cap is left behind in the caller's process.
    assert resource.getrlimit(resource.RLIMIT_DATA) == limit
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "pairs").iterdir()}
    s = batch.run_batch(man, out, **run)            # the error is redone
    assert (s.ran, s.skipped) == (1, 2)
    (work / "later.npz").write_bytes((d / "scan1_a.npz").read_bytes())
    os.utime(work / "scan0_a.npz", ns=(1, 10 ** 18))   # a changed file
    s = batch.run_batch(man, out, **run)
    assert (s.ran, s.skipped, s.counts) == (2, 1, {"ok": 3})
    assert (out / "pairs" / "b.json").stat().st_mtime_ns == stamps["b.json"]
    s = batch.run_batch(man, out, **run)
    assert (s.ran, s.skipped) == (0, 3)
    assert [r["status"] for r in table(out)] == ["ok"] * 3
    write_manifest(work / "m.csv", [                # rows moved, one more
        "# the same pairs, reordered", "later.npz,scan1_b.pcd,,,c",
        "scan0_a.npz,scan0_b.pcd,,,a", "scan1_a.npz,scan1_b.pcd,,,b"])
    s = batch.run_batch(man, out, **run)
    assert (s.ran, s.skipped) == (0, 3)
    assert [(r["row"], r["id"]) for r in table(out)] == [
        ("3", "c"), ("4", "a"), ("5", "b")]
    other = config()
    other.set("estimation.model", "rigid")
    with pytest.raises(batch.BatchError, match=r"another configuration "
                       r"\(estimation.model 'similarity' -> 'rigid'\)"):
        batch.run_batch(man, out, **dict(run, config=other))
    s = batch.run_batch(man, out, **dict(run, config=other), overwrite=True)
    assert s.ran == 3 and {r["model"] for r in table(out)} == {""}
    assert {float(r["scale"]) for r in table(out)} == {1.0}


def test_cli_exit_status_report_and_fail_fast(scans, tmp_path, capsys):
    """0 when every row is ok, 3 when one is not; --fail-fast stops feeding."""
    d, _ = scans
    good = write_manifest(d / "good.csv", ["scan1_a.npz,scan1_b.pcd,,,"])
    args = ["batch", str(good), "--workers", "0", "--no-progress",
            "--set", f"preprocess.voxel_size={VOXEL}"]
    assert main(args + ["-o", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    assert "1 pair: 1 done now, 0 complete from an earlier run" in out
    assert "1 row: 1 ok" in out and "results.parquet" in out
    mixed = write_manifest(d / "mixed.csv", [
        "nothing.npz,scan1_b.pcd,,,", "scan1_a.npz,scan1_b.pcd,,,",
        "scan1_a.npz,scan1_b.pcd,,rigid,"])
    args[1] = str(mixed)
    assert main(args + ["-o", str(tmp_path / "b")]) == 3
    captured = capsys.readouterr()
    assert "1 of 3 rows failed or have an error" in captured.err
    assert main(args + ["-o", str(tmp_path / "c"), "--fail-fast"]) == 3
    captured = capsys.readouterr()
    assert "2 items not run (--fail-fast)" in captured.err
    assert [r["status"] for r in table(tmp_path / "c")] == ["error"]
    assert main(args + ["-o", str(tmp_path / "d"), "--threads", "0"]) == 1
    assert "--threads must be at least 1" in capsys.readouterr().err


def test_a_worker_over_its_memory_limit_records_the_pair(tmp_path):
    """RLIMIT_DATA turns a runaway pair into a recorded MemoryError."""
    rng = np.random.default_rng(3)
    big = rng.uniform(-50, 50, size=(1_500_000, 3))
    np.savez(tmp_path / "big.npz", x=big[:, 0], y=big[:, 1], z=big[:, 2])
    man = write_manifest(tmp_path / "m.csv", ["big.npz,big.npz,,,big"])
    s = batch.run_batch(man, tmp_path / "out", config=config(), workers=1,
                        worker_memory=400, progress=False)
    row = table(tmp_path / "out")[0]
    assert s.counts == {"error": 1}
    assert row["error"] == ("out of memory: the worker's limit is 400 MB "
                            "(--worker-memory)")


def test_bags_in_a_directory_one_row_per_pair(tmp_path):
    """Each bag as ``lie-registration bag`` does it; a broken bag, one row."""
    src, tgt, truth = simulate.lidar_pair(2, beams=8, azimuth_steps=180)
    items = []
    for k in range(2):
        stamp = (10 + k) * 10 ** 9
        items += [("/source/points", "sensor_msgs/msg/PointCloud2", stamp,
                   cloud_msg(src, stamp)),
                  ("/target/points", "sensor_msgs/msg/PointCloud2",
                   stamp + 1, cloud_msg(tgt, stamp))]
    root = tmp_path / "fleet"
    (root / "robot1").mkdir(parents=True)
    write_bag(root / "robot1" / "day1", items)
    write_bag(tmp_path / "m", items, storage="mcap")
    mcap = next((tmp_path / "m").glob("*.mcap"))
    mcap.rename(root / "robot1" / "day2.mcap")
    (root / "broken").mkdir()
    (root / "broken" / "metadata.yaml").write_text("not: [a bag")
    out = tmp_path / "out"
    s = batch.run_batch(root, out, config=config(), workers=0,
                        progress=False)
    rows = table(out)
    assert [r["bag"].split("fleet/")[1] for r in rows] == [
        "broken", "robot1/day1", "robot1/day1", "robot1/day2.mcap",
        "robot1/day2.mcap"]
    assert rows[0]["status"] == "error" and "broken" in rows[0]["error"]
    for r in rows[1:]:
        assert r["status"] == "ok" and r["stamp_ns"]
        assert_near(estimate_of(r), truth)
    assert s.counts == {"ok": 4, "error": 1}
    day1 = rows[1]["id"]
    assert (out / "bags" / day1 / "metadata.yaml").exists()
    assert (out / "bags" / f"{day1}.params.yaml").exists()
    s = batch.run_batch(root, out, config=config(), workers=0,
                        progress=False)
    assert (s.ran, s.skipped) == (1, 2)


def test_without_pyarrow_only_the_csv(monkeypatch, tmp_path):
    """Parquet is written only where pyarrow imports."""
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    assert batch.write_parquet([{"row": 1}], ("row",), str(tmp_path / "t")) \
        is None
    assert list(tmp_path.iterdir()) == []
