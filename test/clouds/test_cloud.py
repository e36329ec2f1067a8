"""Cloud: operations that keep covariances right, and file round trips."""

import numpy as np
import pytest

from lie_registration import SimilarityEstimate
from lie_registration.clouds.cloud import Cloud, CloudError
from lie_registration.clouds.files import (CloudFileError, read_cloud,
                                           write_cloud)

from conftest import random_covariances, random_rotation, sample_noise


@pytest.fixture
def cloud(rng):
    """Return a cloud with covariances and two attributes."""
    n = 500
    return Cloud(rng.uniform(-5, 5, size=(n, 3)),
                 random_covariances(rng, n, scale=1e-3), frame_id="lidar",
                 stamp=1_700_000_000_123_456_789,
                 attributes={"intensity": rng.random(n).astype(np.float32),
                             "ring": rng.integers(0, 64, n).astype(np.uint16)})


def test_transform_propagates_covariances(rng, cloud):
    """Mapping p -> sRp + t maps each V to s^2 R V R^T (checked by sampling)."""
    est = SimilarityEstimate(rotation=random_rotation(rng),
                             translation=np.array([1.0, -2.0, 3.0]),
                             scale=2.5)
    moved = cloud.transformed(est, frame_id="map")
    assert moved.frame_id == "map" and moved.stamp == cloud.stamp
    np.testing.assert_allclose(moved.points, est.apply(cloud.points))
    # Monte Carlo on one point: transformed samples have the new covariance.
    k = 17
    samples = cloud.points[k] + sample_noise(
        rng, np.broadcast_to(cloud.covariances[k], (40000, 3, 3)))
    emp = np.cov(est.apply(samples).T)
    np.testing.assert_allclose(emp, moved.covariances[k], rtol=0,
                               atol=0.03 * np.abs(moved.covariances[k]).max())
    r, s = est.rotation, est.scale
    np.testing.assert_allclose(moved.covariances[3],
                               s * s * r @ cloud.covariances[3] @ r.T)


def test_select_and_mask(cloud):
    """Masks and index arrays pick points, covariances and attributes."""
    mask = cloud.points[:, 0] > 0
    part = cloud.select(mask)
    assert len(part) == mask.sum()
    np.testing.assert_array_equal(part.covariances, cloud.covariances[mask])
    np.testing.assert_array_equal(part.attributes["ring"],
                                  cloud.attributes["ring"][mask])
    idx = np.array([4, 2, 2])
    np.testing.assert_array_equal(cloud.select(idx).points,
                                  cloud.points[idx])
    with pytest.raises(CloudError, match="mask has shape"):
        cloud.select(mask[:-1])


def test_voxel_downsample_keeps_a_covariance_for_every_point(cloud):
    """Nearest keeps measured points with their own V; mean gives sum V/n^2."""
    near = cloud.voxel_downsample(2.0)
    keys = np.floor(cloud.points / 2.0)
    assert len(near) == len(np.unique(keys, axis=0))
    # Every kept point is an original point with its original covariance.
    rows = [np.flatnonzero((cloud.points == p).all(axis=1))[0]
            for p in near.points]
    np.testing.assert_array_equal(near.covariances, cloud.covariances[rows])
    assert len(np.unique(np.floor(near.points / 2.0), axis=0)) == len(near)
    mean = cloud.voxel_downsample(2.0, method="mean")
    assert len(mean) == len(near)
    key0 = np.floor(mean.points[0] / 2.0)
    members = (keys == key0).all(axis=1)
    np.testing.assert_allclose(mean.points[0],
                               cloud.points[members].mean(axis=0))
    np.testing.assert_allclose(
        mean.covariances[0],
        cloud.covariances[members].sum(axis=0) / members.sum() ** 2)
    assert mean.attributes["ring"].dtype == np.uint16
    with pytest.raises(CloudError, match="voxel_size must be positive"):
        cloud.voxel_downsample(0.0)


def test_concatenate(cloud):
    """Concatenation joins points, covariances, shared attributes."""
    a, b = cloud.select(np.arange(10)), cloud.select(np.arange(10, 30))
    b.stamp = cloud.stamp + 5
    both = Cloud.concatenate([a, b])
    assert len(both) == 30 and both.stamp == cloud.stamp + 5
    np.testing.assert_array_equal(both.covariances, cloud.covariances[:30])
    other = Cloud(a.points, frame_id="camera")
    with pytest.raises(CloudError, match="different frames"):
        Cloud.concatenate([a, other])
    with pytest.raises(CloudError, match="with and without covariances"):
        Cloud.concatenate([a, Cloud(a.points, frame_id="lidar")])


def test_construction_errors(rng):
    """Shapes, non-finite points and bad covariances are named."""
    with pytest.raises(CloudError, match=r"points must have shape \(N, 3\)"):
        Cloud(np.zeros((4, 2)))
    with pytest.raises(CloudError, match="non-finite values"):
        Cloud(np.array([[0, 0, np.nan]]))
    with pytest.raises(CloudError, match=r"covariances\[1\] is not positive"):
        Cloud(np.zeros((2, 3)), np.stack([np.eye(3), -np.eye(3)]))
    with pytest.raises(CloudError, match="covariance_kind"):
        Cloud(np.zeros((1, 3)), covariance_kind="relative")
    assert len(Cloud(np.zeros((0, 3)))) == 0


@pytest.mark.parametrize("ext", ["ply", "pcd", "csv", "npz"])
def test_file_round_trip(tmp_path, cloud, ext):
    """Points, covariances and 1-D attributes come back exactly."""
    path = tmp_path / f"cloud.{ext}"
    write_cloud(cloud, path)
    back = read_cloud(path)
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.covariances, cloud.covariances)
    np.testing.assert_allclose(back.attributes["intensity"],
                               cloud.attributes["intensity"])
    no_cov = Cloud(cloud.points)
    write_cloud(no_cov, path)
    assert read_cloud(path).covariances is None


def test_reads_the_shared_kitti_scan():
    """The real PLY of ../shared/data reads with its intensity."""
    from conftest import shared_data

    scan = read_cloud(shared_data("kitti_pair", "source.ply"))
    assert len(scan) == 69792 and scan.covariances is None
    assert scan.attributes["intensity"].shape == (69792,)


def test_bad_files(tmp_path):
    """Missing, unknown, truncated and wrongly-columned files are named."""
    with pytest.raises(CloudFileError, match="no such file"):
        read_cloud(tmp_path / "none.ply")
    with pytest.raises(CloudFileError, match="unknown cloud file type"):
        read_cloud(tmp_path / "x.xyz")
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b,c\n1,2,3\n")
    with pytest.raises(CloudFileError, match=r"missing columns \['x', 'y'"):
        read_cloud(bad)
    part = tmp_path / "part.csv"
    part.write_text("x,y,z,cxx,cyy\n1,2,3,1,1\n")
    with pytest.raises(CloudFileError, match="covariance columns incomplete"):
        read_cloud(part)
    ragged = tmp_path / "ragged.csv"
    ragged.write_text("x,y,z\n1,2,3\n1,2\n")
    with pytest.raises(CloudFileError, match="cannot read"):
        read_cloud(ragged)
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"this is not a ply file\n" * 10)
    with pytest.raises(CloudFileError, match="not a complete PLY file"):
        read_cloud(junk)
    notpsd = tmp_path / "notpsd.csv"
    notpsd.write_text("x,y,z,cxx,cxy,cxz,cyy,cyz,czz\n0,0,0,1,0,0,-1,0,1\n")
    with pytest.raises(CloudFileError, match="not positive semi-definite"):
        read_cloud(notpsd)


def test_public_api_and_no_ros_in_the_core():
    """The public names import from the package; the core needs no rclpy."""
    import subprocess
    import sys

    code = ("import sys\n"
            "class Block:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name.split('.')[0] in ('rclpy', 'sensor_msgs'):\n"
            "            raise ImportError('blocked ' + name)\n"
            "sys.meta_path.insert(0, Block())\n"
            "from lie_registration import (estimate_similarity,\n"
            "    closed_form_similarity, SimilarityEstimate, Cloud, register,\n"
            "    RegistrationConfig, RegistrationResult)\n"
            "import lie_registration.rosmsg.pointcloud2, lie_registration.apps.cli\n"
            "import lie_registration.registration.pipeline\n"
            "import lie_registration.registration.correspondence\n"
            "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True,
                         text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
