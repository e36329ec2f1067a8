"""
Offline bag processing: round trip against the truth, the rules, outputs.

The demo generator writes the input; ``lie-registration bag`` (and
process_bag) must reproduce the known similarities, write the node's
topics with the source stamps, one CSV row per pair and the parameters,
and leave nothing half-written when interrupted; test_bags_damage.py
feeds it damaged and unreadable bags.  The bag helpers here serve the
other tests that write bags.
"""

import csv
import dataclasses
import os
import shutil

import numpy as np
import pytest
import yaml

from lie_registration.apps import bag, demo, tables
from lie_registration.apps import demo_bag as demo_data
from lie_registration.rosmsg import bags
from lie_registration.clouds import simulate
from lie_registration.apps.cli import main
from lie_registration.registration.config import RegistrationConfig
from lie_registration.rosmsg.node_config import NodeConfig
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.rosmsg.sync import stamp_to_ns

STRING = "std_msgs/msg/String"
SMALL = {"beams": 16, "azimuth_steps": 450}


@pytest.fixture(scope="module")
def demo_bag(tmp_path_factory):
    """Write the demo bag (mcap) once; return its path and truth records."""
    path = tmp_path_factory.mktemp("demo") / "demo_bag"
    demo_data.write_demo_bag(path)
    return path, demo_data.read_truth(path)


@pytest.fixture(scope="module")
def processed(demo_bag, tmp_path_factory):
    """Process the demo bag once with the defaults; return the summary."""
    out = tmp_path_factory.mktemp("out")
    summary = bag.process_bag(demo_bag[0], out / "result", csv_path=out /
                              "result.csv", progress=False)
    return summary


def write_bag(path, items, storage="sqlite3"):
    """Write (topic, msgtype, log_ns, rosbags message) items to a new bag."""
    with bags.AtomicBagWriter(path, storage) as out:
        for topic, msgtype, log_ns, msg in items:
            out.write(topic, msgtype, log_ns, msg)
    return path


def cloud_msg(cloud, stamp_ns):
    """Return a rosbags PointCloud2 of ``cloud`` stamped ``stamp_ns``."""
    store = bags.typestore()
    cloud.stamp = stamp_ns
    return to_pointcloud2(cloud, store.types[bags.POINTCLOUD2],
                          typestore=store)


def copy_bag(src, dst, storage):
    """Copy a bag message by message (raw CDR) into another storage."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = {"sqlite3": StoragePlugin.SQLITE3,
              "mcap": StoragePlugin.MCAP}[storage]
    reader = bags.open_reader(src)
    with Writer(dst, version=9, storage_plugin=plugin) as writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype,
                                             typestore=bags.typestore())
                 for c in reader.connections}
        for conn, stamp, raw in reader.messages():
            writer.write(conns[conn.id], stamp, raw)
    reader.close()
    return dst


def test_round_trip_matches_the_generators_truth(demo_bag, processed):
    """Generated bag -> bag processing -> output bag: the known transforms."""
    _, truth = demo_bag
    outputs = bag.read_outputs(processed.output)
    assert [o.stamp_ns for o in outputs] == [r["stamp_ns"] for r in truth]
    assert processed.pairs == processed.ok == len(truth) == 7
    for out, rec in zip(outputs, truth):
        err = demo.errors(out.estimate, demo_data.truth_estimate(rec))
        assert err["rotation_deg"] < 0.3, (rec["label"], err)
        assert err["translation_m"] < 0.02, (rec["label"], err)
        assert abs(err["scale"]) < 2e-3, (rec["label"], err)
        assert out.parent_frame == rec["target_frame"]
        assert out.child_frame == rec["source_frame"]
        assert out.diagnostics["converged"] == "True"
        # The pose covariance came through: positive definite 6x6 block.
        assert np.all(np.linalg.eigvalsh(
            out.estimate.covariance[:6, :6]) > 0)
    assert any(abs(r["scale"] - 1.0) > 0.05 for r in truth)


def test_output_topics_types_and_log_times_are_the_source_stamps(processed):
    """Each output is logged at its header stamp, with the node's types."""
    reader = bags.open_reader(processed.output)
    types = bags.bag_topics(reader)
    expected = {bag.OUTPUT_TOPICS[k][0]: bag.OUTPUT_TOPICS[k][1]
                for k in ("transform", "pose", "scale", "diagnostics", "tf")}
    assert types == expected
    count = 0
    for topic, log_ns, msg in bags.iter_messages(reader, list(types)):
        header = msg.transforms[0].header if topic == "/tf" else msg.header
        assert stamp_to_ns(header.stamp) == log_ns
        count += 1
    reader.close()
    assert count == 5 * processed.pairs
    meta = yaml.safe_load((processed.output / "metadata.yaml").read_text())
    custom = meta["rosbag2_bagfile_information"]["custom_data"]
    assert NodeConfig.from_dict(yaml.safe_load(
        custom["lie_registration.params"])["/**"]["ros__parameters"]
    ) == NodeConfig()


def test_csv_has_one_row_per_pair_equal_to_the_bag(processed):
    """The CSV rows carry the published numbers exactly."""
    rows = list(csv.DictReader(open(processed.csv)))
    assert tuple(rows[0]) == tables.BAG_ROW_COLUMNS
    outputs = bag.read_outputs(processed.output)
    assert len(rows) == len(outputs)
    for row, out in zip(rows, outputs):
        assert int(row["stamp_ns"]) == out.stamp_ns
        assert row["status"] == "ok" and row["error"] == ""
        assert float(row["scale"]) == out.estimate.scale
        t = [float(row[f"translation_{c}"]) for c in "xyz"]
        assert np.allclose(t, out.estimate.translation, rtol=0, atol=1e-15)
        assert f"{float(row['noise_level']):.4g}" == \
            out.diagnostics["sigma_hat"]
        assert int(row["num_inliers"]) == int(out.diagnostics["inliers"])
        assert float(row["scale_sd"]) > 0 and float(row["cost"]) > 0
    params = NodeConfig.from_yaml(processed.params)
    assert params == NodeConfig()
    assert processed.params.name == "result.params.yaml"


def test_sqlite3_and_mcap_inputs_give_the_same_numbers(demo_bag, processed,
                                                       tmp_path):
    """The storage does not matter; the output takes the input's storage."""
    sql = copy_bag(demo_bag[0], tmp_path / "demo_sqlite", "sqlite3")
    summary = bag.process_bag(sql, tmp_path / "out", progress=False)
    assert list((tmp_path / "out").glob("*.db3"))
    assert list(processed.output.glob("*.mcap"))
    a = bag.read_outputs(summary.output)
    b = bag.read_outputs(processed.output)
    assert [o.stamp_ns for o in a] == [o.stamp_ns for o in b]
    for x, y in zip(a, b):
        assert np.allclose(x.estimate.matrix(), y.estimate.matrix(),
                           rtol=0, atol=1e-9)
        assert np.allclose(x.estimate.covariance, y.estimate.covariance,
                           rtol=1e-9, atol=1e-15)


@pytest.fixture(scope="module")
def sequential_bag(tmp_path_factory):
    """Four LiDAR scans along the street on /lidar/points, with the truth."""
    scene = simulate.urban_scene(3)
    rng = np.random.default_rng(5)
    poses = [simulate.pose(0.03 * k, (1.2 * k, 0.1 * k, 1.8))
             for k in range(4)]
    stamp0 = 1_000_000_000 * 10 ** 9
    items = []
    for k, p in enumerate(poses):
        scan = simulate.lidar_scan(scene, p, rng, frame_id="lidar", **SMALL)
        items.append(("/lidar/points", bags.POINTCLOUD2, stamp0 + k * 10 ** 8,
                      cloud_msg(scan, stamp0 + k * 10 ** 8)))
    path = tmp_path_factory.mktemp("seq") / "seq_bag"
    write_bag(path, items)
    truth = [np.linalg.inv(poses[0]) @ p for p in poses]
    return path, truth


def test_sequential_mode_accumulates_the_pose(sequential_bag, tmp_path):
    """Sequential mode: odom_lidar <- sensor at each stamp, the only topic."""
    path, truth = sequential_bag
    cfg = NodeConfig()
    cfg.set("node.mode", "sequential")
    summary = bag.process_bag(path, tmp_path / "out", config=cfg,
                              csv_path=tmp_path / "seq.csv", progress=False)
    assert summary.topics == ("/lidar/points",) and summary.pairs == 4
    outputs = bag.read_outputs(summary.output)
    for out, true in zip(outputs, truth):
        assert out.parent_frame == "odom_lidar" and out.child_frame == "lidar"
        assert np.linalg.norm(out.estimate.translation - true[:3, 3]) < 0.05
        rot = out.estimate.rotation.T @ true[:3, :3]
        assert np.degrees(np.arccos(min(1.0, (np.trace(rot) - 1) / 2))) < 0.3
    rows = list(csv.DictReader(open(tmp_path / "seq.csv")))
    assert [float(r["translation_x"]) for r in rows] == [
        o.estimate.translation[0] for o in outputs]


@pytest.mark.parametrize("topics,mode,kw,result", [
    ({"/a/source/points": bags.POINTCLOUD2, "/a/target/points":
      bags.POINTCLOUD2, "/b": STRING}, "pair", {},
     ("/a/source/points", "/a/target/points")),
    ({"source/points": bags.POINTCLOUD2, "target/points": bags.POINTCLOUD2},
     "pair", {}, ("source/points", "target/points")),
    ({"/x": bags.POINTCLOUD2, "/y": bags.POINTCLOUD2}, "pair",
     {"source_topic": "/y", "target_topic": "/x"}, ("/y", "/x")),
    ({"/x": bags.POINTCLOUD2, "/y": bags.POINTCLOUD2}, "pair", {},
     "no PointCloud2 topic ends in source/points .*--source-topic"),
    ({"/l/source/points": bags.POINTCLOUD2, "/r/source/points":
      bags.POINTCLOUD2, "/target/points": bags.POINTCLOUD2}, "pair", {},
     "more than one PointCloud2 topic ends in source/points"),
    ({"/x": bags.POINTCLOUD2}, "pair", {"source_topic": "/x",
                                        "target_topic": "/x"},
     "source and target are the same topic"),
    ({"/scan": bags.POINTCLOUD2, "/b": STRING}, "sequential", {},
     ("/scan",)),
    ({"/velodyne/points": bags.POINTCLOUD2, "/filtered": bags.POINTCLOUD2},
     "sequential", {}, ("/velodyne/points",)),
    ({"/x": bags.POINTCLOUD2, "/y": bags.POINTCLOUD2}, "sequential",
     {"topic": "/y"}, ("/y",)),
    ({"/x": bags.POINTCLOUD2, "/y": bags.POINTCLOUD2}, "sequential", {},
     "several .*--topic"),
    ({"/x": bags.POINTCLOUD2}, "sequential", {"topic": "/z"},
     "--topic /z is not a PointCloud2 topic"),
    ({"/b": STRING}, "pair", {}, "no sensor_msgs/msg/PointCloud2 topic "
     r"\(topics: /b \(std_msgs/msg/String\)\)"),
])
def test_topic_rule(topics, mode, kw, result):
    """The documented source/target/stream rule, and its errors."""
    if isinstance(result, tuple):
        assert bags.select_cloud_topics(topics, mode, **kw) == result
    else:
        with pytest.raises(bags.BagError, match=result):
            bags.select_cloud_topics(topics, mode, **kw)


def test_a_bad_cloud_fails_its_pair_and_processing_goes_on(tmp_path):
    """As in the node: the pair's diagnostics say ERROR, the next pair runs."""
    src, tgt, truth = simulate.lidar_pair(1, **SMALL)
    items = []
    for k in range(3):
        stamp = (50 + k) * 10 ** 9
        s_msg, t_msg = cloud_msg(src, stamp), cloud_msg(tgt, stamp)
        if k == 1:
            s_msg = dataclasses.replace(s_msg, data=s_msg.data[:-7])
        items += [("/source/points", bags.POINTCLOUD2, stamp, s_msg),
                  ("/target/points", bags.POINTCLOUD2, stamp + 1, t_msg)]
    bad_stamp = cloud_msg(src, 0)
    bad_stamp.header.stamp.sec = -5
    items.append(("/source/points", bags.POINTCLOUD2, 60 * 10 ** 9,
                  bad_stamp))
    write_bag(tmp_path / "in", items)
    rc = main(["bag", str(tmp_path / "in"), "--output",
               str(tmp_path / "out"), "--csv", str(tmp_path / "r.csv")])
    assert rc == 0
    rows = list(csv.DictReader(open(tmp_path / "r.csv")))
    assert [r["status"] for r in rows] == ["ok", "error", "ok"]
    assert "source cloud: data has" in rows[1]["error"]
    reader = bags.open_reader(tmp_path / "out")
    levels = [msg.status[0].level for _, _, msg in
              bags.iter_messages(reader, ["/diagnostics"])]
    reader.close()
    assert levels == [0, 2, 0, 2]              # the last: the bad stamp
    assert len(bag.read_outputs(tmp_path / "out")) == 2


def test_existing_output_needs_overwrite(processed, demo_bag, tmp_path,
                                         capsys):
    """An existing bag is replaced only with --overwrite; other dirs never."""
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep").write_text("x")
    argv = ["bag", str(demo_bag[0]), "-o", str(out), "--no-progress",
            "--set", "covariance.sigma=0.03"]
    for extra in ([], ["--overwrite"]):
        assert main(argv + extra) == 1
        assert "not replaced, even with --overwrite" in \
            capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["keep"]
    (out / "keep").unlink()
    out.rmdir()
    shutil.copytree(processed.output, out)      # a bag: replaceable
    assert main(argv) == 1
    assert "exists already (use --overwrite" in capsys.readouterr().err
    assert main(argv + ["--overwrite"]) == 0
    assert (out / "metadata.yaml").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o",
                                                          "o.params.yaml"]
    assert RegistrationConfig.from_yaml(
        tmp_path / "o.params.yaml").covariance.sigma == 0.03
    assert main(["bag", str(demo_bag[0]), "-o", str(demo_bag[0]),
                 "--overwrite"]) == 1
    assert "is an input of this run" in capsys.readouterr().err


def test_an_interrupted_run_leaves_nothing(demo_bag, tmp_path, monkeypatch):
    """Ctrl-C part-way: no bag, no CSV, no temporary directory remain."""
    from lie_registration.rosmsg import session

    calls = []
    real = session.RegistrationSession.process

    def interrupt(self, pair, received=None):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(self, pair, received)

    monkeypatch.setattr(session.RegistrationSession, "process", interrupt)
    with pytest.raises(KeyboardInterrupt):
        bag.process_bag(demo_bag[0], tmp_path / "out",
                        csv_path=tmp_path / "out.csv", progress=False)
    assert os.listdir(tmp_path) == []
