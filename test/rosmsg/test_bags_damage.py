"""
Damaged bags offline: skip and count, never lose the good pairs.

A corrupt message is skipped and counted (as the node skips it), in
``bag`` and in ``batch``; a bag where every pair failed writes nothing and
says why; out-of-order clouds are named in the summary; the first bag of
a fresh batch over a directory of bags is done like the others.  A bag
that cannot be read at all (cut, empty, not a bag, no clouds) is refused
in one clear line, and nothing is left half-written.
"""

import json
import os
import re
import shutil
from pathlib import Path

import pytest

from lie_registration.apps import bag, batch
from lie_registration.apps.cli import main
from lie_registration.clouds import simulate
from lie_registration.rosmsg import bags
from rosmsg.test_bags import cloud_msg, STRING, write_bag

SMALL = {"beams": 8, "azimuth_steps": 180}
SOURCE, TARGET = "/source/points", "/target/points"


@pytest.fixture(scope="module")
def scans():
    """Return the source and target scans of a small pair."""
    src, tgt, _ = simulate.lidar_pair(2, **SMALL)
    return src, tgt


def _pair_bag(path, scans, pairs=3, corrupt=None):
    """Write ``pairs`` pairs; the target of pair ``corrupt`` cut short."""
    from rosbags.rosbag2 import Writer

    store = bags.typestore()
    src, tgt = scans
    with Writer(path, version=9) as w:
        conns = [w.add_connection(t, bags.POINTCLOUD2, typestore=store)
                 for t in (SOURCE, TARGET)]
        for k in range(pairs):
            stamp = (10 + k) * 10 ** 9
            for conn, cloud, dt in ((conns[0], src, 0), (conns[1], tgt, 1)):
                raw = store.serialize_cdr(cloud_msg(cloud, stamp),
                                          bags.POINTCLOUD2)
                if k == corrupt and conn is conns[1]:
                    raw = raw[:len(raw) // 3]
                w.write(conn, stamp + dt, raw)
    return path


def test_a_corrupt_message_is_skipped_and_counted(scans, tmp_path, capsys):
    """Two of three pairs registered, exit 0, the summary counts it."""
    path = _pair_bag(tmp_path / "in", scans, corrupt=1)
    out = tmp_path / "out"
    assert main(["bag", str(path), "-o", str(out), "--csv",
                 str(tmp_path / "r.csv"), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "2 pairs from 5 clouds" in text and "2 registered" in text
    assert "1 corrupt message skipped" in text
    assert len(bag.read_outputs(out)) == 2
    reader = bags.open_reader(out)
    try:
        errors = [m for _, _, m in bags.iter_messages(reader,
                                                      ["/diagnostics"])
                  if m.status[0].level == 2]
    finally:
        reader.close()
    assert any("not a valid sensor_msgs/msg/PointCloud2" in m.status[0]
               .message for m in errors)


def test_every_pair_failed_writes_nothing(scans, tmp_path, capsys):
    """Exit 1, no bag, no CSV, no parameter file: the reasons tallied."""
    path = _pair_bag(tmp_path / "in", scans)
    assert main(["bag", str(path), "-o", str(tmp_path / "out"), "--csv",
                 str(tmp_path / "r.csv"), "--no-progress", "--set",
                 "preprocess.max_range=0.5"]) == 1
    err = capsys.readouterr().err
    assert "every pair failed (3 of 3)" in err and "nothing written" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]


def test_out_of_order_clouds_are_named(scans, tmp_path, capsys):
    """Sequential mode: a cloud older than the last one is dropped, named."""
    src, _ = scans
    items = [("/points", bags.POINTCLOUD2, k, cloud_msg(src, stamp))
             for k, stamp in enumerate([10 ** 9, 2 * 10 ** 9, 10 ** 9 // 2,
                                        3 * 10 ** 9], start=1)]
    path = write_bag(tmp_path / "seq", items)
    assert main(["bag", str(path), "-o", str(tmp_path / "out"),
                 "--mode", "sequential", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "1 cloud dropped as out of order" in text, text


@pytest.mark.parametrize("workers", [0, 1])
def test_a_fresh_batch_over_bags_does_the_first_bag(scans, tmp_path,
                                                    workers):
    """No "directory .../bags does not exist"; a corrupt message counted."""
    root = tmp_path / "bags"
    root.mkdir()
    _pair_bag(root / "a", scans, pairs=2)
    _pair_bag(root / "b", scans, pairs=2, corrupt=0)
    s = batch.run_batch(root, tmp_path / "out", workers=workers,
                        progress=False)
    assert s.counts == {"ok": 3}, s.counts
    docs = sorted((tmp_path / "out" / "bags").glob("*.json"))
    corrupt = [json.loads(p.read_text())["corrupt_messages"] for p in docs]
    assert corrupt == [0, 1]


def _small_pair_bag(path, storage):
    src, tgt, _ = simulate.lidar_pair(2, beams=4, azimuth_steps=90)
    stamp = 7 * 10 ** 9
    return write_bag(path, [
        ("/source/points", bags.POINTCLOUD2, stamp, cloud_msg(src, stamp)),
        ("/target/points", bags.POINTCLOUD2, stamp + 1,
         cloud_msg(tgt, stamp))], storage)


def _truncate(path, fraction):
    for f in Path(path).iterdir():
        if f.suffix in (".db3", ".mcap"):
            data = f.read_bytes()
            f.write_bytes(data[:int(len(data) * fraction)])
    return path


def _bad_bag(kind, d):
    """Build the bad input ``kind`` in directory d; return its path."""
    if kind == "missing":
        return d / "nothing"
    if kind == "truncated sqlite3":
        return _truncate(_small_pair_bag(d / "b", "sqlite3"), 0.5)
    if kind == "truncated mcap":
        return _truncate(_small_pair_bag(d / "b", "mcap"), 0.9)
    if kind == "no metadata":
        b = _small_pair_bag(d / "b", "sqlite3")
        (b / "metadata.yaml").unlink()
        return b
    if kind == "no clouds":
        store = bags.typestore()
        return write_bag(d / "b", [("/chatter", STRING, 1, store.types[
            STRING](data="hi"))])
    if kind == "truncated message":
        from rosbags.rosbag2 import Writer
        raw = bags.typestore().serialize_cdr(cloud_msg(
            simulate.lidar_pair(2, beams=4, azimuth_steps=90)[0], 5),
            bags.POINTCLOUD2)
        with Writer(d / "b", version=9) as w:
            c = w.add_connection("/source/points", bags.POINTCLOUD2,
                                 typestore=bags.typestore())
            t = w.add_connection("/target/points", bags.POINTCLOUD2,
                                 typestore=bags.typestore())
            w.write(c, 5, raw)
            w.write(t, 6, raw[:len(raw) // 3])
        return d / "b"
    if kind == "not a bag":
        (d / "b.mcap").write_text("this is not an mcap file\n")
        return d / "b.mcap"
    if kind == "other file":
        (d / "b.bag").write_text("rosbag1?\n")
        return d / "b.bag"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind,message", [
    ("missing", r"nothing: no such bag \(expected a rosbag2 directory or a "
     r"\.db3 / \.mcap file\)"),
    ("truncated sqlite3", r"b: cannot read the bag \(truncated or "
     r"corrupt\?\): .*malformed"),
    ("truncated mcap", r"b: cannot read the bag \(truncated or corrupt\?\)"),
    ("no metadata", r"b: not a rosbag2 bag \(no metadata.yaml; an "
     r"interrupted recording\? its storage file .*b\.db3 can be read "
     r"directly\)"),
    ("no clouds", r"b: no sensor_msgs/msg/PointCloud2 topic \(topics: "
     r"/chatter \(std_msgs/msg/String\)\)"),
    ("truncated message", r"b: no pair formed from 1 clouds .*1 corrupt "
     r"message skipped\): nothing written"),
    ("not a bag", r"b\.mcap: cannot read the bag \(truncated or corrupt\?"),
    ("other file", r"b\.bag: not a rosbag2 bag \(expected a directory"),
])
def test_bad_bags_give_one_clear_line_and_leave_nothing(kind, message,
                                                        tmp_path, capsys):
    """Each bad input: exit 1, one line naming it, no output of any kind."""
    src = tmp_path / "in"
    src.mkdir()
    path = _bad_bag(kind, src)
    outdir = tmp_path / "results"
    outdir.mkdir()
    rc = main(["bag", str(path), "--output", str(outdir / "out"), "--csv",
               str(outdir / "out.csv")])
    err = capsys.readouterr().err.strip()
    assert rc == 1
    assert len(err.splitlines()) == 1, err
    assert err.startswith("lie-registration: error: ")
    assert re.search(message, err), err
    assert os.listdir(outdir) == []


def test_unreadable_bag(tmp_path, capsys, monkeypatch):
    """A bag without read permission names the problem."""
    path = _small_pair_bag(tmp_path / "b", "sqlite3")
    meta = path / "metadata.yaml"
    os.chmod(meta, 0)
    if os.geteuid() == 0:
        # Root reads a file whatever its mode: the kernel's refusal is
        # played by the file system calls instead.
        import builtins
        import pathlib
        real_open, real_path_open = builtins.open, pathlib.Path.open

        def denied(name):
            if os.path.abspath(str(name)) == str(meta):
                raise PermissionError(13, "Permission denied", str(name))

        def fake_open(file, *args, **kwargs):
            denied(file)
            return real_open(file, *args, **kwargs)

        def fake_path_open(self, *args, **kwargs):
            denied(self)
            return real_path_open(self, *args, **kwargs)

        monkeypatch.setattr(builtins, "open", fake_open)
        monkeypatch.setattr(pathlib.Path, "open", fake_path_open)
    try:
        assert main(["bag", str(path), "-o", str(tmp_path / "o")]) == 1
    finally:
        os.chmod(meta, 0o644)
    assert "permission denied" in capsys.readouterr().err


def test_atomic_writer_removes_a_failed_bag(tmp_path):
    """An exception inside the writer leaves neither bag nor temp dir."""
    store = bags.typestore()
    with pytest.raises(RuntimeError):
        with bags.AtomicBagWriter(tmp_path / "x", "mcap") as out:
            out.write("/c", STRING, 1, store.types[STRING](data="a"))
            assert len(os.listdir(tmp_path)) == 1       # the hidden temp
            assert not (tmp_path / "x").exists()
            raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []
    shutil.rmtree(tmp_path / "x", ignore_errors=True)
