"""
Damaged bags offline: skip and count, never lose the good pairs.

A corrupt message is skipped and counted (as the node skips it), in
``bag`` and in ``batch``; a bag where every pair failed writes nothing and
says why; out-of-order clouds are named in the summary; the first bag of
a fresh batch over a directory of bags is done like the others.
"""

import json

import pytest

from lie_registration.apps import bag, batch
from lie_registration.apps.cli import main
from lie_registration.clouds import simulate
from lie_registration.rosmsg import bags
from rosmsg.test_bags import cloud_msg, write_bag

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
