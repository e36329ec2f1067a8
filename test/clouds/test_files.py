"""
Cloud files under hostile input: each reader checks the file against its header.

A truncated body, a short ASCII line, a header that claims far more points
than the file holds: refused at once with one line naming the file, never
read as zeros, uninitialised values or 15 GB of garbage.  Every format
round-trips its points, covariances and attributes.
"""

import resource
import time
import zipfile

import numpy as np
import pytest

from lie_registration.apps.cli import main
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.files import (CloudFileError, read_cloud,
                                           read_cloud_pair, write_cloud)

N = 2000


@pytest.fixture(scope="module")
def cloud():
    """Return a cloud with covariances and two attributes."""
    rng = np.random.default_rng(5)
    a = rng.normal(size=(N, 3, 3)) * 0.01
    return Cloud(rng.normal(size=(N, 3)) * 10, a @ a.transpose(0, 2, 1)
                 + 1e-6 * np.eye(3),
                 attributes={"intensity": rng.random(N).astype(np.float32),
                             "ring": rng.integers(0, 64, N).astype(
                                 np.uint16)})


@pytest.fixture(scope="module")
def files(cloud, tmp_path_factory):
    """Write the cloud as binary PLY, ASCII PLY, PCD (binary, ascii), NPZ."""
    import open3d as o3d
    import plyfile

    d = tmp_path_factory.mktemp("files")
    for ext in ("ply", "pcd", "npz", "csv"):
        write_cloud(cloud, d / f"c.{ext}")
    ply = plyfile.PlyData.read(str(d / "c.ply"))
    ply.text = True
    ply.write(str(d / "ascii.ply"))
    pcd = o3d.t.geometry.PointCloud()
    pcd.point.positions = o3d.core.Tensor(cloud.points)
    o3d.t.io.write_point_cloud(str(d / "ascii.pcd"), pcd, write_ascii=True)
    o3d.t.io.write_point_cloud(str(d / "packed.pcd"), pcd, compressed=True)
    return d


def _cut(src, dst, fraction=None, size=None):
    data = src.read_bytes()
    dst.write_bytes(data[:size if size is not None
                         else int(len(data) * fraction)])
    return dst


def _claim(src, dst, old: bytes, new: bytes, size=24_000):
    dst.write_bytes(src.read_bytes().replace(old, new)[:size])
    return dst


@pytest.mark.parametrize("name", ["c.ply", "c.pcd", "c.npz", "c.csv"])
def test_round_trip(cloud, files, name):
    """Points, covariances and 1-D attributes come back exactly."""
    back = read_cloud(files / name)
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_allclose(back.covariances, cloud.covariances,
                               rtol=1e-15, atol=0)
    np.testing.assert_array_equal(back.attributes["ring"],
                                  cloud.attributes["ring"])


@pytest.mark.parametrize("name, fraction, message", [
    ("c.ply", 0.5, "not a complete PLY file: .*early end-of-file"),
    ("c.ply", 0.95, "not a complete PLY file: .*early end-of-file"),
    ("ascii.ply", 0.5, "not a complete PLY file"),
    ("ascii.ply", 0.95, "not a complete PLY file"),
    ("c.pcd", 0.5, "truncated: its header promises 2000 points"),
    ("c.pcd", 0.95, "truncated: its header promises 2000 points"),
    ("ascii.pcd", 0.5, "truncated: its header promises 2000 points"),
    ("packed.pcd", 0.9, "truncated or corrupt"),
    ("c.npz", 0.9, "cannot read"),
])
def test_a_truncated_file_is_refused(files, tmp_path, name, fraction,
                                     message):
    """A body cut anywhere is an error naming the file, never zeros."""
    bad = _cut(files / name, tmp_path / name, fraction)
    with pytest.raises(CloudFileError, match=f"{bad}: {message}"):
        read_cloud(bad)


def test_an_ascii_body_cut_inside_a_line(files, tmp_path):
    """A last line missing values: refused (PLY and PCD)."""
    for name in ("ascii.ply", "ascii.pcd"):
        text = (files / name).read_text().rstrip()
        bad = tmp_path / name
        bad.write_text(text.rsplit(" ", 1)[0] + "\n")
        with pytest.raises(CloudFileError, match=str(bad)):
            read_cloud(bad)


@pytest.mark.parametrize("name, old, new", [
    ("c.ply", b"element vertex 2000", b"element vertex 208000000"),
    ("ascii.ply", b"element vertex 2000", b"element vertex 208000000"),
    ("c.pcd", b"POINTS 2000", b"POINTS 208000000"),
    ("ascii.pcd", b"POINTS 2000", b"POINTS 208000000"),
])
def test_a_header_claiming_208_million_points_is_refused_at_once(
        files, tmp_path, name, old, new):
    """24 KB claiming 208 million points: refused in well under a second."""
    bad = _claim(files / name, tmp_path / name, old, new)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    start = time.perf_counter()
    with pytest.raises(CloudFileError, match=str(bad)):
        read_cloud(bad)
    assert time.perf_counter() - start < 1.0
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                - before) / 1024
    assert grown_mb < 200


def test_an_npz_member_claiming_more_than_it_holds(tmp_path):
    """An array header claiming 10^9 rows in a small archive member."""
    path = tmp_path / "big.npz"
    np.savez(path, x=np.zeros(10), y=np.zeros(10), z=np.zeros(10))
    with zipfile.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    members["x.npy"] = members["x.npy"].replace(b"(10,)", b"(1000000000,)")
    with zipfile.ZipFile(path, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    with pytest.raises(CloudFileError, match="claims an array of shape"):
        read_cloud(path)


def test_kitti_bin(tmp_path):
    """float32 x y z intensity; a size that is not whole records: refused."""
    data = np.arange(40, dtype="<f4").reshape(10, 4)
    data.tofile(tmp_path / "scan.bin")
    scan = read_cloud(tmp_path / "scan.bin")
    np.testing.assert_array_equal(scan.points, data[:, :3])
    np.testing.assert_array_equal(scan.attributes["intensity"], data[:, 3])
    (tmp_path / "bad.bin").write_bytes(data.tobytes()[:-3])
    with pytest.raises(CloudFileError, match="not a whole number of KITTI"):
        read_cloud(tmp_path / "bad.bin")
    with pytest.raises(CloudFileError, match="KITTI .bin is read only"):
        write_cloud(scan, tmp_path / "out.bin")


def test_a_directory_and_an_all_nan_cloud_say_so(tmp_path, capsys):
    """Not "no such file", not "0 points after range filtering"."""
    folder = tmp_path / "scan.ply"
    folder.mkdir()
    with pytest.raises(CloudFileError, match="is a directory, not a cloud"):
        read_cloud(folder)
    nan = tmp_path / "nan.csv"
    nan.write_text("x,y,z\n" + "nan,1,2\n" * 5)
    with pytest.raises(CloudFileError, match="every one of its 5 points "
                       "has a NaN or infinite"):
        read_cloud(nan)
    assert main(["align", str(nan), str(nan)]) == 1
    err = capsys.readouterr().err
    assert "every one of its 5 points" in err and "range" not in err


def test_align_refuses_a_truncated_ply_and_a_huge_claim(files, tmp_path,
                                                        capsys):
    """The CLI: exit 1, one line, in milliseconds (no registration)."""
    cut = _cut(files / "c.ply", tmp_path / "cut.ply", 0.95)
    huge = _claim(files / "c.ply", tmp_path / "huge.ply",
                  b"element vertex 2000", b"element vertex 208000000")
    for bad in (cut, huge):
        start = time.perf_counter()
        assert main(["align", str(bad), str(files / "c.ply")]) == 1
        assert time.perf_counter() - start < 2.0
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and str(bad) in err, err
        assert "\x1b[" not in err


def test_index_pairs_drop_a_bad_row_from_both_clouds(tmp_path):
    """A NaN row in one file removes that pair, the others stay paired."""
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(30, 3))
    write_cloud(Cloud(pts), tmp_path / "a.csv")
    write_cloud(Cloud(pts + 1.0), tmp_path / "b.csv")
    lines = (tmp_path / "a.csv").read_text().splitlines()
    lines[4] = "nan," + lines[4].split(",", 1)[1]     # row 3
    (tmp_path / "a.csv").write_text("\n".join(lines) + "\n")
    a, b, dropped = read_cloud_pair(tmp_path / "a.csv", tmp_path / "b.csv",
                                    paired=True)
    assert dropped == {"pairs": 1} and len(a) == len(b) == 29
    np.testing.assert_allclose(b.points - a.points, 1.0)
    a, b, dropped = read_cloud_pair(tmp_path / "a.csv", tmp_path / "b.csv")
    assert dropped == {"source": 1, "target": 0} and len(b) == 30


def test_batch_records_a_huge_claim_as_one_clean_line(files, tmp_path):
    """Not Open3D's raw 'CPU malloc failed' with terminal escape codes."""
    import csv

    from lie_registration.apps import batch

    huge = _claim(files / "c.ply", tmp_path / "huge.ply",
                  b"element vertex 2000", b"element vertex 208000000")
    (tmp_path / "m.csv").write_text(f"source,target\n{huge},"
                                    f"{files / 'c.ply'}\n")
    s = batch.run_batch(tmp_path / "m.csv", tmp_path / "out", workers=1,
                        progress=False)
    assert s.counts == {"error": 1}
    with open(tmp_path / "out" / "results.csv", newline="") as f:
        row = next(csv.DictReader(f))
    assert row["error"].startswith(f"{huge}: not a complete PLY file")
    assert "\x1b" not in row["error"] and "malloc" not in row["error"]


def test_more_hostile_headers_and_columns(files, tmp_path, capsys):
    """A negative PLY count, a string NPZ column, a CSV of a header only."""
    neg = _claim(files / "c.ply", tmp_path / "neg.ply", b"element vertex ",
                 b"element vertex -", size=None)
    with pytest.raises(CloudFileError, match="not a complete PLY file"):
        read_cloud(neg)
    np.savez(tmp_path / "s.npz", x=np.array(["a", "b", "c"]),
             y=np.zeros(3), z=np.zeros(3))
    with pytest.raises(CloudFileError, match="column x is not numeric"):
        read_cloud(tmp_path / "s.npz")
    (tmp_path / "h.csv").write_text("x,y,z\n")
    assert len(read_cloud(tmp_path / "h.csv")) == 0
    assert capsys.readouterr().err == ""          # no numpy warning


def test_columns_of_different_lengths_and_a_pair_of_no_points(tmp_path):
    """One line naming the file: not numpy's traceback, not "0 points"."""
    np.savez(tmp_path / "ragged.npz", x=np.zeros(10), y=np.zeros(9),
             z=np.zeros(10))
    with pytest.raises(CloudFileError, match=r"ragged.npz: its columns have "
                       r"different lengths \(x 10, y 9, z 10\)"):
        read_cloud(tmp_path / "ragged.npz")
    np.savez(tmp_path / "none.npz", x=np.zeros(0), y=np.zeros(0),
             z=np.zeros(0))
    np.savez(tmp_path / "three.npz", x=np.arange(3.0), y=np.ones(3),
             z=np.zeros(3))
    assert len(read_cloud(tmp_path / "none.npz")) == 0
    with pytest.raises(CloudFileError, match="none.npz: holds no points"):
        read_cloud_pair(tmp_path / "three.npz", tmp_path / "none.npz")
