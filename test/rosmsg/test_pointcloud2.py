"""
Reading PointCloud2 messages into Cloud (rosmsg/pointcloud2.py).

The messages are packed with ``struct`` by test_pointfields.py's helpers,
independently of the module: random layouts (hypothesis) are read exactly,
then NaN points, empty, organized, big-endian and PCL clouds, attributes
and the covariance forms.
"""

import subprocess
import sys

from hypothesis import HealthCheck, given, settings, strategies as st
from lie_registration.clouds.cloud import Cloud, CloudError, COV_FIELDS
from lie_registration.rosmsg.pointcloud2 import from_pointcloud2
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.rosmsg.pointfields import (CloudFormatError,
                                                 pointcloud2_array,
                                                 pointcloud2_dtype)
import numpy as np
import pytest
from rosmsg.test_pointfields import (BLOCKS, block_size, FLAVOURS, make_msg,
                                     NUMPY_TYPE, pack, packed_layout,
                                     random_values, RB_CLOUD, simple_msg, spd,
                                     UPPER)
from sensor_msgs.msg import PointCloud2


# ---------------------------------------------------------------------------
# Random layouts: hypothesis
# ---------------------------------------------------------------------------

@st.composite
def layouts(draw):
    """Draw a random valid PointCloud2 layout and its expected content."""
    xyz_type = draw(st.sampled_from([7, 8, 7, 8, 1, 2, 3, 4, 5, 6]))
    cov_form = draw(st.sampled_from([None, "fields", "count6", "count9"]))
    cov_type = draw(st.sampled_from([7, 8]))
    extras = draw(st.lists(st.tuples(st.integers(1, 8),
                                     st.sampled_from([1, 1, 2, 3])),
                           max_size=3))
    spec = [(c, xyz_type, 1) for c in "xyz"]
    if cov_form == "fields":
        spec += [(c, cov_type, 1) for c in COV_FIELDS]
    elif cov_form:
        spec.append(("covariance", cov_type, 6 if cov_form == "count6"
                     else 9))
    spec += [(f"attr{k}", d, c) for k, (d, c) in enumerate(extras)]
    order = draw(st.permutations(range(len(spec))))
    spec = [spec[k] for k in order]
    gaps = draw(st.lists(st.integers(0, 7), min_size=len(spec),
                         max_size=len(spec)))
    rows, used = packed_layout(spec, gaps, draw(st.integers(0, 9)))
    if draw(st.booleans()):                       # PCL style 16/32 bytes
        used = -(-used // 16) * 16
    height = draw(st.integers(0, 4))
    width = draw(st.integers(0, 6))
    row_step = width * used + draw(st.sampled_from([0, 0, 1, 3, 8, 13]))
    return dict(rows=rows, point_step=used, height=height, width=width,
                row_step=row_step, bigendian=draw(st.booleans()),
                flavour=draw(st.sampled_from(FLAVOURS)), cov_form=cov_form,
                cov_type=cov_type, seed=draw(st.integers(0, 2 ** 32 - 1)))


def fill_layout(lay):
    """Return (message, expected points, covs, attributes) for a layout."""
    rng = np.random.default_rng(lay["seed"])
    n = lay["height"] * lay["width"]
    types = {r[0]: r[2] for r in lay["rows"]}
    counts = {r[0]: r[3] for r in lay["rows"]}
    values, expected_attrs = {}, {}
    points = np.column_stack([random_values(rng, types[c], n)
                              for c in "xyz"]).astype(np.float64)
    for k, c in enumerate("xyz"):
        values[c] = [(v,) for v in points[:, k].tolist()]
        if types[c] != 7 and types[c] != 8:
            values[c] = [(int(v[0]),) for v in values[c]]
    covs = None
    if lay["cov_form"]:
        kind = NUMPY_TYPE[lay["cov_type"]]
        covs = spd(rng, n).astype(kind).astype(np.float64)
        if lay["cov_form"] == "fields":
            for c, (i, j) in zip(COV_FIELDS, UPPER):
                values[c] = [(v,) for v in covs[:, i, j].tolist()]
        elif lay["cov_form"] == "count6":
            values["covariance"] = [tuple(r) for r in np.stack(
                [covs[:, i, j] for i, j in UPPER], axis=1).tolist()]
        else:
            values["covariance"] = [tuple(r) for r in
                                    covs.reshape(n, 9).tolist()]
    for name in types:
        if name.startswith("attr"):
            shape = (n,) if counts[name] == 1 else (n, counts[name])
            vals = random_values(rng, types[name], shape)
            expected_attrs[name] = vals
            values[name] = [tuple(np.atleast_1d(v).tolist()) for v in vals]
    data = pack(lay["rows"], values, lay["height"], lay["width"],
                lay["point_step"], lay["row_step"], lay["bigendian"])
    msg = make_msg(lay["flavour"], lay["rows"], data, lay["height"],
                   lay["width"], lay["point_step"], lay["row_step"],
                   lay["bigendian"])
    return msg, points, covs, expected_attrs


@settings(max_examples=500, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(layouts(), st.sampled_from(BLOCKS))
def test_random_layouts_read_exactly(lay, block):
    msg, points, covs, attrs = fill_layout(lay)
    with block_size(block):
        cloud, dropped = from_pointcloud2(msg, return_dropped=True)
    n = lay["height"] * lay["width"]
    assert dropped == 0
    assert cloud.points.dtype == np.float64 and cloud.points.shape == (n, 3)
    np.testing.assert_array_equal(cloud.points, points)
    if covs is None:
        assert cloud.covariances is None
    else:
        assert cloud.covariances.shape == (n, 3, 3)
        np.testing.assert_array_equal(cloud.covariances, covs)
    assert set(cloud.attributes) == set(attrs)
    for name, vals in attrs.items():
        got = cloud.attributes[name]
        assert got.dtype == vals.dtype and got.dtype.isnative
        assert got.shape == vals.shape
        np.testing.assert_array_equal(got, vals)
    assert cloud.frame_id == "sensor"
    assert cloud.stamp == 12 * 10 ** 9 + 345


# ---------------------------------------------------------------------------
# Specific behaviour
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("flavour", FLAVOURS)
def test_nan_and_inf_points_are_dropped_and_counted(flavour, rng):
    pts = rng.normal(size=(7, 3))
    covs = spd(rng, 7)
    pts[1, 0] = np.nan
    pts[3, 2] = np.inf
    pts[5, 1] = -np.inf
    covs[4, 0, 1] = covs[4, 1, 0] = np.nan
    covs[6, 2, 2] = np.inf
    ring = np.arange(7, dtype=np.uint16)
    msg = simple_msg(flavour, pts, covs, {"ring": (4, ring)}, cov_type=8,
                     xyz_type=8)
    cloud, dropped = from_pointcloud2(msg, return_dropped=True)
    assert dropped == 5
    np.testing.assert_array_equal(cloud.points, pts[[0, 2]])
    np.testing.assert_array_equal(cloud.covariances, covs[[0, 2]])
    np.testing.assert_array_equal(cloud.attributes["ring"], [0, 2])
    assert isinstance(from_pointcloud2(msg), Cloud)


def test_all_points_non_finite_gives_an_empty_cloud():
    pts = np.full((4, 3), np.nan)
    cloud, dropped = from_pointcloud2(
        simple_msg("rosbags", pts, spd(np.random.default_rng(0), 4),
                   {"i": (7, np.ones(4, np.float32))}),
        return_dropped=True)
    assert dropped == 4 and len(cloud) == 0
    assert cloud.covariances.shape == (0, 3, 3)
    assert cloud.attributes["i"].shape == (0,)


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize("height,width", [(1, 0), (0, 5), (0, 0), (3, 0)])
def test_empty_clouds(flavour, height, width):
    rows, step = packed_layout([(c, 7, 1) for c in "xyz"]
                               + [(c, 7, 1) for c in COV_FIELDS]
                               + [("intensity", 2, 1)])
    row_step = width * step + 4
    msg = make_msg(flavour, rows, b"\0" * (height * row_step), height,
                   width, step, row_step)
    cloud, dropped = from_pointcloud2(msg, return_dropped=True)
    assert len(cloud) == 0 and dropped == 0
    assert cloud.points.shape == (0, 3)
    assert cloud.covariances.shape == (0, 3, 3)
    assert cloud.attributes["intensity"].dtype == np.uint8


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_default_message_is_an_empty_cloud(flavour):
    msg = PointCloud2() if flavour == "rclpy" else make_msg(
        flavour, [], b"", 0, 0, 0, 0)
    cloud = from_pointcloud2(msg)
    assert len(cloud) == 0 and cloud.covariances is None
    assert cloud.stamp == (0 if flavour == "rclpy" else 12 * 10 ** 9 + 345)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_organized_cloud_is_flattened_row_by_row(flavour):
    h, w = 3, 4
    pts = np.array([[r, c, 10 * r + c] for r in range(h) for c in range(w)],
                   dtype=float)
    msg = simple_msg(flavour, pts, height=h, row_pad=5)
    assert msg.row_step == w * msg.point_step + 5
    np.testing.assert_array_equal(from_pointcloud2(msg).points, pts)
    table = pointcloud2_array(msg)
    assert table.shape == (h, w)
    np.testing.assert_array_equal(table["z"][2], [20, 21, 22, 23])


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_big_endian(flavour, rng):
    pts = rng.normal(size=(5, 3)).astype(np.float32).astype(float)
    covs = spd(rng, 5)
    intensity = rng.integers(0, 60000, 5).astype(np.uint16)
    msg = simple_msg(flavour, pts, covs, {"i": (4, intensity)},
                     bigendian=True, cov_type=8)
    assert msg.is_bigendian
    cloud = from_pointcloud2(msg)
    np.testing.assert_array_equal(cloud.points, pts)
    np.testing.assert_array_equal(cloud.covariances, covs)
    assert cloud.attributes["i"].dtype == np.dtype("=u2")
    np.testing.assert_array_equal(cloud.attributes["i"], intensity)
    assert pointcloud2_dtype(msg)["x"] == np.dtype(">f4")


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_pcl_point_xyzi_layout(flavour):
    # PCL's PointXYZI: x y z at 0 4 8, padding, intensity at 16, 32 bytes.
    rows = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1),
            ("intensity", 16, 7, 1)]
    vals = {"x": [(1.0,), (4.0,)], "y": [(2.0,), (5.0,)],
            "z": [(3.0,), (6.0,)], "intensity": [(0.5,), (0.25,)]}
    msg = make_msg(flavour, rows, pack(rows, vals, 1, 2, 32, 64, False), 1,
                   2, 32, 64)
    cloud = from_pointcloud2(msg)
    np.testing.assert_array_equal(cloud.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(cloud.attributes["intensity"],
                                  [0.5, 0.25])


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_count_greater_than_one_attribute(flavour, rng):
    pts = rng.normal(size=(4, 3))
    rgb = rng.integers(0, 255, size=(4, 3)).astype(np.uint8)
    normals = rng.normal(size=(4, 3)).astype(np.float32)
    cloud = from_pointcloud2(simple_msg(flavour, pts, extra={
        "rgb": (2, rgb), "normal": (7, normals)}, xyz_type=8))
    assert cloud.attributes["rgb"].shape == (4, 3)
    np.testing.assert_array_equal(cloud.attributes["rgb"], rgb)
    np.testing.assert_array_equal(cloud.attributes["normal"], normals)


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize("form", ["fields", "count6", "count9"])
@pytest.mark.parametrize("cov_type", [7, 8])
def test_covariance_forms(flavour, form, cov_type, rng):
    pts = rng.normal(size=(6, 3))
    covs = spd(rng, 6).astype(NUMPY_TYPE[cov_type]).astype(float)
    cloud = from_pointcloud2(simple_msg(flavour, pts, covs, cov_form=form,
                                        cov_type=cov_type, xyz_type=8))
    np.testing.assert_array_equal(cloud.covariances, covs)
    assert cloud.attributes == {}


def test_covariance_kind_is_passed_on():
    msg = simple_msg("rosbags", np.zeros((2, 3)),
                     spd(np.random.default_rng(1), 2))
    assert from_pointcloud2(msg).covariance_kind == "absolute"
    cloud = from_pointcloud2(msg, covariance_kind="normalized")
    assert cloud.covariance_kind == "normalized"
    with pytest.raises(CloudError, match="covariance_kind"):
        from_pointcloud2(msg, covariance_kind="metres")


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_not_psd_covariance_names_the_point(flavour, rng):
    covs = spd(rng, 5)
    covs[3] = np.diag([1.0, -0.5, 1.0])
    pts = rng.normal(size=(5, 3))
    pts[1, 0] = np.nan                        # dropped: index stays 3
    msg = simple_msg(flavour, pts, covs, cov_type=8)
    with pytest.raises(CloudFormatError,
                       match=r"point covariance\[3\] is not positive semi"):
        from_pointcloud2(msg)


def test_asymmetric_count9_covariance_and_organized_position(rng):
    covs = spd(rng, 6)
    covs[4, 0, 2] += 0.5
    msg = simple_msg("rosbags", rng.normal(size=(6, 3)), covs, height=2,
                     cov_form="count9", cov_type=8)
    with pytest.raises(CloudFormatError,
                       match=r"\[4\] is not symmetric.*row 1, column 1"):
        from_pointcloud2(msg)


def test_large_organized_cloud_across_blocks(rng):
    # 40 x 300 points with padded rows: more than one real block.
    h, w = 40, 300
    pts = rng.normal(size=(h * w, 3)).astype(np.float32).astype(float)
    covs = spd(rng, h * w).astype(np.float32).astype(float)
    pts[[5, 8191, 8192, 11999], 1] = np.nan
    msg = simple_msg("rclpy", pts, covs, {"i": (4, np.arange(h * w) % 999)},
                     height=h, row_pad=12)
    cloud, dropped = from_pointcloud2(msg, return_dropped=True)
    keep = np.isfinite(pts).all(axis=1)
    assert dropped == 4
    np.testing.assert_array_equal(cloud.points, pts[keep])
    np.testing.assert_array_equal(cloud.covariances, covs[keep])
    np.testing.assert_array_equal(cloud.attributes["i"],
                                  (np.arange(h * w) % 999)[keep])
    again = from_pointcloud2(to_pointcloud2(cloud, RB_CLOUD))
    np.testing.assert_array_equal(again.covariances, cloud.covariances)


def test_module_imports_without_ros():
    code = (
        "import sys\n"
        "for m in ('rclpy', 'sensor_msgs', 'std_msgs', 'builtin_interfaces',"
        " 'rosbags'):\n"
        "    sys.modules[m] = None\n"
        "import lie_registration.rosmsg.pointcloud2 as p\n"
        "import lie_registration.rosmsg.pointcloud2_write as w\n"
        "assert p.from_pointcloud2 and w.to_pointcloud2\n")
    subprocess.run([sys.executable, "-c", code], check=True)
