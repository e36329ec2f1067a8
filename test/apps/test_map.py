"""
``lie-registration map``: its outputs, its inputs and its refusals.

Eight consecutive frames of a simulated drive (clouds/drive_files.py
writes them as PLY with covariances, their truth and stamps), mapped as a
sequence, as loose scans and through a manifest of pairs.
"""

import importlib.util
import json

import numpy as np
import pytest

from lie_registration.apps.cli import main
from lie_registration.clouds import drive, lidar, streets
from lie_registration.clouds.drive_files import read_tum, write_drive
from lie_registration.clouds.files import read_cloud
from lie_registration.mapping.graph import PoseGraph
from lie_registration.mapping.mapfile import read_map

pytest.importorskip("gtsam")
FRAMES = 8
FILES = ("map.ply", "poses.tum", "poses.kitti", "graph.g2o", "places.npz",
         "trajectory.png", "map.json", "map.params.yaml")


@pytest.fixture(scope="module")
def clouds(tmp_path_factory):
    """Write FRAMES PLY clouds with their truth and stamps."""
    town = streets.street_world(seed=3, blocks=(2, 1), block_size=44.0,
                                moving_cars=0)
    dr = drive.Drive(town, lidar.hdl64(azimuth_steps=360), route="block",
                     frames=FRAMES, seed=0, distortion=False)
    return write_drive(dr, tmp_path_factory.mktemp("map") / "drive")


def _run(*args):
    return main(["map", *map(str, args), "--no-progress"])


@pytest.fixture(scope="module")
def mapped(clouds, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "map"
    assert _run(clouds, "--output", out) == 0
    return out


def test_outputs_of_a_sequence(clouds, mapped):
    """Every file; one pose per cloud, near the truth; a readable graph."""
    assert sorted(p.name for p in mapped.iterdir()) == sorted(FILES)
    stamps, poses = read_tum(mapped / "poses.tum")
    truth_stamps, truth = read_tum(clouds / "poses.tum")
    np.testing.assert_array_equal(stamps, truth_stamps)
    rel = np.linalg.inv(truth[0]) @ truth
    assert np.abs(poses[:, :3, 3] - rel[:, :3, 3]).max() < 0.05
    kitti = np.loadtxt(mapped / "poses.kitti")
    np.testing.assert_allclose(kitti.reshape(-1, 3, 4), poses[:, :3],
                               atol=1e-6)
    graph = PoseGraph.read_g2o(mapped / "graph.g2o")
    assert len(graph.nodes) == FRAMES
    assert [e.kind for e in graph.edges] == ["odometry"] * (FRAMES - 1)
    cloud = read_cloud(mapped / "map.ply")
    assert cloud.covariances is not None and len(cloud) > 1000
    record = json.loads((mapped / "map.json").read_text())
    assert record["clouds"] == FRAMES and record["parts"] == 1
    saved = read_map(mapped)
    assert saved.poses.shape == (FRAMES, 4, 4)


def test_an_existing_output_is_refused_and_replaced_on_request(
        clouds, mapped, tmp_path, capsys):
    """A map DIR: refused, replaced with --overwrite; other content never."""
    import shutil
    out = tmp_path / "again"
    shutil.copytree(mapped, out)
    (out / "poses.tum").write_text("old")
    assert _run(clouds, "--output", out) == 1
    assert "exists already" in capsys.readouterr().err
    assert (out / "poses.tum").read_text() == "old"
    assert _run(clouds, "--output", out, "--overwrite") == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(FILES)
    assert (out / "poses.tum").read_text() != "old"
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "thesis.tex").write_text("precious")
    assert _run(clouds, "--output", taken, "--overwrite") == 1
    assert "not replaced" in capsys.readouterr().err
    assert (taken / "thesis.tex").read_text() == "precious"
    assert _run(clouds, "--output", clouds / "map") == 1
    assert "inside the input" in capsys.readouterr().err
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("args,message", [
    (("{missing}",), "no such bag, directory or manifest"),
    (("{empty}",), "no rosbag2 bag"),
    (("{clouds}", "--voxel", "-1"), "--voxel"),
    (("{clouds}", "--workers", "-1"), "--workers"),
    (("{clouds}", "--set", "estimation.model=rotation"), "rotation"),
])
def test_bad_input_and_options_are_one_line(clouds, tmp_path, capsys, args,
                                            message):
    """Exit 1, one line naming the problem, no output directory."""
    (tmp_path / "empty").mkdir()
    names = {"missing": tmp_path / "nowhere", "empty": tmp_path / "empty",
             "clouds": clouds}
    args = [a.format(**names) for a in args]
    out = tmp_path / "out"
    assert _run(*args, "--output", out) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_loose_scans_are_placed_by_their_descriptors(clouds, tmp_path):
    """--unordered: no odometry; place closures join them into one part."""
    out = tmp_path / "loose"
    assert _run(clouds, "--unordered", "--output", out) == 0
    record = json.loads((out / "map.json").read_text())
    assert record["scans"] == FRAMES and record["drives"] == 0
    assert record["parts"] == 1
    _, poses = read_tum(out / "poses.tum")
    _, truth = read_tum(clouds / "poses.tum")
    rel = np.linalg.inv(truth[0]) @ truth
    assert np.abs(poses[:, :3, 3] - rel[:, :3, 3]).max() < 0.05


def test_a_manifest_of_pairs_on_worker_processes(clouds, tmp_path):
    """Rows are the pairs registered (on --workers); files are the scans."""
    rows = ["source,target,initial"] + [
        f"{clouds / f'{k + 1:06d}.ply'},{clouds / f'{k:06d}.ply'},identity"
        for k in range(3)]
    manifest = tmp_path / "pairs.csv"
    manifest.write_text("\n".join(rows) + "\n")
    out = tmp_path / "pairs"
    assert _run(manifest, "--workers", "1", "--output", out) == 0
    record = json.loads((out / "map.json").read_text())
    assert record["scans"] == 4 and record["parts"] == 1
    assert record["closures"]["accepted"] == 3


def test_ray_registers_the_same_pairs(clouds, tmp_path):
    """
    --ray (a local instance on loopback): the poses of local workers.

    Both register in worker processes of one thread each, so the numbers
    agree to the last digit (in this process, more BLAS threads may sum in
    another order).
    """
    if importlib.util.find_spec("ray") is None:   # not imported: see Ray
        pytest.skip("ray is not installed (the ray extra)")
    rows = ["source,target,initial"] + [
        f"{clouds / f'{k + 1:06d}.ply'},{clouds / f'{k:06d}.ply'},identity"
        for k in range(2)]
    manifest = tmp_path / "pairs.csv"
    manifest.write_text("\n".join(rows) + "\n")
    poses = {}
    for name, extra in (("here", ("--workers", "1")),
                        ("ray", ("--ray", "--workers", "1"))):
        assert _run(manifest, *extra, "--output", tmp_path / name) == 0
        record = json.loads((tmp_path / name / "map.json").read_text())
        assert record["closures"]["accepted"] == 2
        poses[name] = read_tum(tmp_path / name / "poses.tum")[1]
    assert np.allclose(poses["ray"], poses["here"], atol=1e-9)
