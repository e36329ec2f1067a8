"""
``lie-registration odometry``: bags and directories of clouds to poses.

A simulated drive written as PLY (with per-point times), as KITTI .bin
and as a bag: the poses come out as TUM and KITTI text that evo reads,
close to the drive's truth; existing outputs are kept; a corrupt cloud is
skipped and counted.
"""

import numpy as np
import pytest

from lie_registration.apps import cli
from lie_registration.clouds import drive, lidar, streets
from lie_registration.clouds.drive_files import read_tum, write_drive
from lie_registration.rosmsg.drive_bag import write_drive_bag

evo_io = pytest.importorskip("evo.tools.file_interface")


@pytest.fixture(scope="module")
def drive6():
    return drive.Drive(streets.street_world(seed=0), lidar.vlp16(900),
                       route="figure8", frames=6, seed=3)


def _check_tum(path, truth_path, tol=0.05):
    traj = evo_io.read_tum_trajectory_file(str(path))
    stamps, truth = read_tum(truth_path)
    np.testing.assert_allclose(traj.timestamps, stamps * 1e-9, atol=1e-9)
    rel = np.linalg.inv(truth[0]) @ truth
    err = np.linalg.norm(traj.positions_xyz - rel[:, :3, 3], axis=1)
    assert err.max() < tol, err


def test_a_directory_of_ply_clouds_to_tum_and_kitti(drive6, tmp_path,
                                                    capsys):
    write_drive(drive6, tmp_path / "ply")
    out = tmp_path / "poses.tum"
    assert cli.main(["odometry", str(tmp_path / "ply"), "--output",
                     str(out), "--csv", str(tmp_path / "steps.csv"),
                     "--no-progress"]) == 0
    _check_tum(out, tmp_path / "ply" / "poses.tum")
    assert "6 frames: " in capsys.readouterr().out
    rows = (tmp_path / "steps.csv").read_text().splitlines()
    assert rows[0] == "stamp_ns,status,reasons" and len(rows) == 7
    kitti = tmp_path / "poses.kitti"
    assert cli.main(["odometry", str(tmp_path / "ply"), "--output",
                     str(kitti), "--format", "kitti", "--no-progress"]) == 0
    poses = evo_io.read_kitti_poses_file(str(kitti))
    tum = evo_io.read_tum_trajectory_file(str(out))
    np.testing.assert_allclose(poses.positions_xyz, tum.positions_xyz,
                               atol=1e-6)
    # The outputs exist now: kept unless --overwrite.
    assert cli.main(["odometry", str(tmp_path / "ply"), "--output",
                     str(out), "--no-progress"]) == cli.EXIT_ERROR
    assert "exists" in capsys.readouterr().err


def test_kitti_bin_without_times_and_a_corrupt_cloud(drive6, tmp_path,
                                                     capsys):
    d = tmp_path / "bin"
    write_drive(drive6, d, fmt="bin")
    (d / "000003.bin").write_bytes(b"\x00" * 10)          # not 16-byte rows
    (d / "times.txt").unlink()
    out = tmp_path / "bin.tum"
    assert cli.main(["odometry", str(d), "--output", str(out),
                     "--rate", "10", "--no-progress"]) == 0
    text = capsys.readouterr()
    assert "1 unreadable" in text.out and "000003.bin" in text.err
    traj = evo_io.read_tum_trajectory_file(str(out))
    assert len(traj.timestamps) == 5
    np.testing.assert_allclose(np.diff(traj.timestamps)[:2], 0.1)


def test_a_bag(drive6, tmp_path):
    bag, truth = write_drive_bag(drive6, tmp_path / "bag",
                                 covariances=False)
    out = tmp_path / "odom.tum"
    assert cli.main(["odometry", str(bag), "--output", str(out),
                     "--no-progress"]) == 0
    _check_tum(out, truth)
