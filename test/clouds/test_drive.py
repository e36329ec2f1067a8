"""
The simulated LiDAR drive (clouds/drive.py, streets.py, world.py, paths.py).

Truth consistency (noise-free points on their triangles through the true
pose at their own time), fields, determinism, moving cars, distortion,
scan sizes, noise against its covariance, the routes' loops and the
writers (PLY, KITTI .bin, TUM, rosbag2).
"""

import time
import tracemalloc

import numpy as np
import pytest

from lie_registration.clouds import drive, drive_files, lidar, streets, world
from lie_registration.clouds.files import CloudFileError, read_cloud
from lie_registration.clouds.paths import Path, PathError


@pytest.fixture(scope="module")
def town():
    return streets.street_world(seed=3)


@pytest.fixture(scope="module")
def busy():
    """Return a small town full of moving cars."""
    return streets.street_world(seed=1, blocks=(2, 1), block_size=60.0,
                                moving_cars=40)


def _plane_distance(points, vertices, triangles):
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.abs(np.einsum("ij,ij->i", points - a, n))


def _world_points(dr, frame):
    m = dr.trajectory.matrix(frame.cast_time)
    return np.einsum("nij,nj->ni", m[:, :3, :3], frame.clean) + m[:, :3, 3]


def _static_distance(w, points):
    import open3d as o3d
    return w.scene().compute_distance(o3d.core.Tensor(
        points.astype(np.float32))).numpy()


@pytest.mark.parametrize("distortion", [True, False])
def test_noise_free_points_lie_on_their_triangles(busy, distortion):
    dr = drive.Drive(busy, lidar.vlp16(900), frames=40, route="block",
                     distortion=distortion)
    seen_car = False
    for i in (0, 13, 31):
        f = dr.frame(i)
        pw = _world_points(dr, f)
        static = f.car < 0
        d = _plane_distance(pw[static], busy.static.vertices,
                            busy.static.triangles[f.triangle[static]])
        assert d.max() < 1e-6
        for k in np.unique(f.car[~static]):
            sel = f.car == k
            rot, pos = busy.cars[k].pose(busy.terrain, f.cast_time[sel])
            body = np.einsum("nji,nj->ni", rot, pw[sel] - pos)
            shape = busy.car_shapes[busy.cars[k].shape]
            d = _plane_distance(body, shape.vertices,
                                shape.triangles[f.triangle[sel]])
            assert d.max() < 1e-6
            seen_car = True
    assert seen_car


def test_cars_found_by_bearing_are_those_every_ray_finds(busy):
    """The candidate rays of each car miss none that brute force hits."""
    import open3d as o3d
    dr = drive.Drive(busy, lidar.vlp16(900), frames=40, route="block")
    f = dr.frame(20)
    nb = len(dr.sensor.elevations)
    t_col = f.time_s + dr.sensor.column_times()
    rot, pos = dr.trajectory.pose(t_col)
    d = np.matmul(dr.sensor.directions(), rot.transpose(0, 2, 1))
    o = np.broadcast_to(pos[:, None], d.shape)
    static = busy.scene().cast_rays(o3d.core.Tensor(np.concatenate(
        [o, d], -1).reshape(-1, 6).astype(np.float32)))["t_hit"].numpy()
    best, who = static.astype(np.float64), np.full(len(static), -1)
    for k, mover in enumerate(busy.cars):
        c_rot, c_pos = mover.pose(busy.terrain, t_col)
        o_b = np.einsum("kji,kbj->kbi", c_rot, o - c_pos[:, None])
        d_b = np.einsum("kji,kbj->kbi", c_rot, d)
        tc = busy.scene(mover.shape).cast_rays(o3d.core.Tensor(
            np.concatenate([o_b, d_b], -1).reshape(-1, 6).astype(
                np.float32)))["t_hit"].numpy()
        who = np.where(tc < best - 1e-3, k, who)
        best = np.minimum(best, tc)
    assert np.count_nonzero(f.car >= 0) > 50
    gap = np.linalg.norm(f.clean, axis=1) - best[f.ray]
    assert np.abs(gap).max() < 1e-3             # the nearest hit, always
    np.testing.assert_array_equal(f.car, who[f.ray])
    assert f.ray.max() < nb * dr.sensor.azimuth_steps


def test_fields_ring_time_and_reference(town):
    sensor = lidar.vlp16(600)
    period = sensor.period
    for reference, lo, hi in (("start", 0.0, period),
                              ("middle", -period / 2, period / 2),
                              ("end", -period, 0.0)):
        dr = drive.Drive(town, sensor, frames=3, reference=reference,
                         noise=False)
        f = dr.frame(2)
        t = f.cloud.attributes["time"]
        assert t.dtype == np.float32
        assert lo - 1e-7 <= t.min() and t.max() < hi
        assert np.all(np.diff(t) >= 0)                  # firing order
        np.testing.assert_allclose(t, f.cast_time - f.time_s, atol=1e-8)
        assert f.stamp_ns == dr.stamps_ns()[2]
        np.testing.assert_allclose(f.pose, dr.trajectory.matrix(f.time_s)[0])
    ring = f.cloud.attributes["ring"]
    assert ring.dtype == np.uint16 and ring.max() == 15
    elev = np.arcsin(f.clean[:, 2] / np.linalg.norm(f.clean, axis=1))
    np.testing.assert_allclose(elev, np.asarray(sensor.elevations)[ring],
                               atol=1e-9)


def test_deterministic_by_seed(town, busy):
    a = drive.Drive(town, lidar.vlp16(600), frames=5, seed=7).frame(4)
    b = drive.Drive(town, lidar.vlp16(600), frames=5, seed=7).frame(4)
    c = drive.Drive(town, lidar.vlp16(600), frames=5, seed=8).frame(4)
    np.testing.assert_array_equal(a.cloud.points, b.cloud.points)
    np.testing.assert_array_equal(a.cloud.covariances, b.cloud.covariances)
    assert a.cloud.points.shape != c.cloud.points.shape or \
        not np.allclose(a.cloud.points, c.cloud.points)
    again = streets.street_world(seed=1, blocks=(2, 1), block_size=60.0,
                                 moving_cars=40)
    np.testing.assert_array_equal(again.static.vertices, busy.static.vertices)
    assert [c.phase for c in again.cars] == [c.phase for c in busy.cars]


def test_moving_cars_move_between_scans(busy):
    dr = drive.Drive(busy, lidar.vlp16(900), frames=40, route="block")
    f0, f1 = dr.frame(0), dr.frame(5)
    both = np.intersect1d(f0.car[f0.car >= 0], f1.car[f1.car >= 0])
    assert len(both)
    for k in both:
        car = busy.cars[k]
        p0 = car.pose(busy.terrain, [f0.time_s])[1][0]
        p1 = car.pose(busy.terrain, [f1.time_s])[1][0]
        assert np.linalg.norm(p1 - p0) == pytest.approx(
            car.speed * 0.5, rel=0.2)
    # The car's returns are not where the static world is.
    pw = _world_points(dr, f1)
    assert np.median(_static_distance(busy, pw[f1.car >= 0])) > 0.1


def test_distortion_skews_the_scan_and_off_is_a_snapshot(town):
    on = drive.Drive(town, lidar.vlp16(900), frames=3, noise=False)
    off = drive.Drive(town, lidar.vlp16(900), frames=3, noise=False,
                      distortion=False)
    for dr, skewed in ((on, True), (off, False)):
        f = dr.frame(1)
        rigid = f.clean @ f.pose[:3, :3].T + f.pose[:3, 3]
        d = _static_distance(town, rigid[f.car < 0])
        if skewed:
            assert np.percentile(d, 99) > 0.3       # up to 1 m at 10 m/s
        else:
            assert d.max() < 1e-3
            assert np.all(f.cloud.attributes["time"] == 0.0)


@pytest.mark.parametrize("sensor, lo, hi", [
    (lidar.vlp16(), 20000, 28800), (lidar.hdl64(), 60000, 65536)])
def test_scan_sizes(town, sensor, lo, hi):
    f = drive.Drive(town, sensor, frames=1).frame(0)
    assert f.rays == len(sensor.elevations) * sensor.azimuth_steps
    assert lo <= len(f.cloud) <= hi
    labels = set(np.unique(f.cloud.attributes["label"]))
    assert {world.LABELS["ground"], world.LABELS["building"]} <= labels


def test_one_64_beam_scan_time_and_memory(town):
    dr = drive.Drive(town, lidar.hdl64(), frames=3)
    dr.frame(0)                                     # BVH built
    tracemalloc.start()
    t0 = time.perf_counter()
    f = dr.frame(1)
    elapsed = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert elapsed < 2.0
    assert peak < 250e6
    assert len(f.cloud) > 60000


def test_noise_matches_its_covariance(town):
    f = drive.Drive(town, lidar.hdl64(), frames=1, seed=2).frame(0)
    e = f.cloud.points - f.clean
    d2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(f.cloud.covariances), e)
    assert np.mean(d2) == pytest.approx(3.0, abs=0.05)
    assert np.median(d2) == pytest.approx(2.366, abs=0.05)   # chi2(3)


def test_routes_revisit_the_start(town):
    for name, passes in (("figure8", 2), ("block", 1)):
        path = town.routes[name]
        s = np.linspace(0.0, path.length, 400001)
        xy, heading, _ = path.evaluate(s)
        near = np.linalg.norm(xy - xy[0], axis=1) < 0.01
        runs = np.count_nonzero(np.diff(near.astype(int)) == 1)
        assert runs == passes                        # besides s = 0
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        np.testing.assert_allclose(step, s[1] - s[0], rtol=1e-6)  # unit speed
        assert np.abs(np.angle(np.exp(1j * np.diff(heading)))).max() < 1e-3
    dr = drive.Drive(town, frames=2)
    v = np.diff(dr.trajectory.pose([1.0, 1.0 + 1e-6])[1][:, :2], axis=0)
    assert np.linalg.norm(v) / 1e-6 == pytest.approx(10.0, rel=1e-6)


def test_a_second_drive_starts_elsewhere_later(town):
    first = drive.Drive(town, lidar.vlp16(300), frames=2)
    second = drive.Drive(town, lidar.vlp16(300), frames=2, start=150.0,
                         time0=1000.0)
    xy = town.routes["figure8"].evaluate([0.0, 150.0])[0]
    np.testing.assert_allclose(first.poses()[0][:2, 3], xy[0])
    np.testing.assert_allclose(second.poses()[0][:2, 3], xy[1])
    assert second.stamps_ns()[0] - first.stamps_ns()[0] == 1000 * 10 ** 9
    f = second.frame(1)
    pw = _world_points(second, f)[f.car < 0]
    d = _plane_distance(pw, town.static.vertices,
                        town.static.triangles[f.triangle[f.car < 0]])
    assert d.max() < 1e-6


def test_dropout_removes_that_share_of_returns(town):
    sizes = [len(drive.Drive(town, lidar.vlp16(900, dropout=p),
                             frames=1).frame(0).cloud) for p in (0.0, 0.2)]
    assert sizes[1] / sizes[0] == pytest.approx(0.8, abs=0.015)


def test_tunnel_is_featureless_along_its_axis():
    tunnel = streets.tunnel_world(length=120.0)
    f = drive.Drive(tunnel, lidar.vlp16(600), route="tunnel",
                    frames=2).frame(1)
    v, tri = tunnel.static.vertices, tunnel.static.triangles[f.triangle]
    n = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    assert np.abs(n[:, 0] / np.linalg.norm(n, axis=1)).max() < 1e-12
    assert len(f.cloud) > 0.8 * f.rays


def test_bad_settings_are_named(town):
    with pytest.raises(drive.DriveError, match="route"):
        drive.Drive(town, route="nowhere")
    with pytest.raises(drive.DriveError, match="reference"):
        drive.Drive(town, reference="later")
    with pytest.raises(lidar.SensorError, match="elevations"):
        lidar.Sensor(elevations=(0.1, 0.0))
    with pytest.raises(PathError, match="too short"):
        Path([(0, 0), (10, 0), (10, 10), (0, 10)], radius=8.0)
    with pytest.raises(world.WorldError, match="blocks"):
        streets.street_world(blocks=(1, 1))


def test_directory_writers_round_trip(town, tmp_path):
    dr = drive.Drive(town, lidar.vlp16(300), frames=2)
    out = drive_files.write_drive(dr, tmp_path / "ply")
    cloud = read_cloud(out / "000001.ply")
    f = dr.frame(1)
    np.testing.assert_allclose(cloud.points, f.cloud.points)
    np.testing.assert_array_equal(cloud.attributes["time"],
                                  f.cloud.attributes["time"])
    stamps, poses = drive_files.read_tum(out / "poses.tum")
    np.testing.assert_array_equal(stamps, dr.stamps_ns())
    np.testing.assert_allclose(poses, dr.poses(), atol=1e-8)
    bins = drive_files.write_drive(dr, tmp_path / "bin", "bin")
    table = np.fromfile(bins / "000001.bin", np.float32).reshape(-1, 4)
    np.testing.assert_allclose(table[:, :3], f.cloud.points, atol=1e-4)
    with pytest.raises(CloudFileError, match="exists"):
        drive_files.write_drive(dr, bins, "bin")


def test_bag_carries_clouds_times_and_truth(town, tmp_path):
    from lie_registration.rosmsg.bags import iter_messages, open_reader
    from lie_registration.rosmsg.drive_bag import write_drive_bag
    from lie_registration.rosmsg.pointcloud2 import from_pointcloud2

    dr = drive.Drive(town, lidar.vlp16(300), frames=2)
    bag, tum = write_drive_bag(dr, tmp_path / "drive")
    reader = open_reader(bag)
    try:
        got = list(iter_messages(reader, ["/points", "/truth/pose"]))
    finally:
        reader.close()
    clouds = [from_pointcloud2(m) for t, _, m in got if t == "/points"]
    truth = [m for t, _, m in got if t == "/truth/pose"]
    assert len(clouds) == len(truth) == 2
    f = dr.frame(1)
    assert clouds[1].stamp == f.stamp_ns
    np.testing.assert_array_equal(clouds[1].attributes["time"],
                                  f.cloud.attributes["time"])
    np.testing.assert_allclose(clouds[1].covariances, f.cloud.covariances)
    assert truth[1].pose.position.x == pytest.approx(f.pose[0, 3])
    np.testing.assert_allclose(drive_files.read_tum(tum)[1], dr.poses(),
                               atol=1e-8)
