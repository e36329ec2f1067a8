"""
Tests of lie_registration.rosmsg.pointcloud2 (PointCloud2 <-> Cloud).

Messages are packed and unpacked here with ``struct``, field by field and
point by point, independently of the module under test; both rclpy and
rosbags message classes are used throughout.
"""

import array
import contextlib
import dataclasses
import struct
import subprocess
import sys
import typing

from builtin_interfaces.msg import Time
from hypothesis import HealthCheck, given, settings, strategies as st
from lie_registration.clouds.cloud import Cloud, CloudError, COV_FIELDS
from lie_registration.rosmsg import pointcloud2 as pc2
from lie_registration.rosmsg import pointcloud2_write as pc2_write
from lie_registration.rosmsg.pointcloud2 import from_pointcloud2
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.rosmsg.pointfields import (BLOCK, CloudFormatError,
                                                 pointcloud2_array,
                                                 pointcloud2_dtype)
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import get_typestore, Stores
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

TS = get_typestore(Stores.ROS2_JAZZY)
RB_CLOUD = TS.types["sensor_msgs/msg/PointCloud2"]
RB_FIELD = TS.types["sensor_msgs/msg/PointField"]
RB_HEADER = TS.types["std_msgs/msg/Header"]
RB_TIME = TS.types["builtin_interfaces/msg/Time"]
FLAVOURS = ("rclpy", "rosbags")
CLASSES = {"rclpy": PointCloud2, "rosbags": RB_CLOUD}

# The reference table, written out independently of the module.
STRUCT_CODE = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f",
               8: "d"}
NUMPY_TYPE = {1: np.int8, 2: np.uint8, 3: np.int16, 4: np.uint16,
              5: np.int32, 6: np.uint32, 7: np.float32, 8: np.float64}
UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
# Block sizes to run the module's cache blocking with: tiny ones put block
# boundaries inside the small test clouds (and inside organized rows).
BLOCKS = (1, 2, 3, 5, 8, BLOCK)


@contextlib.contextmanager
def block_size(points):
    """Run the reading and the writing with blocks of ``points`` points."""
    saved = pc2.BLOCK, pc2_write.BLOCK
    pc2.BLOCK = pc2_write.BLOCK = points
    try:
        yield
    finally:
        pc2.BLOCK, pc2_write.BLOCK = saved


def size_of(datatype):
    """Return the byte size of a PointField datatype."""
    return struct.calcsize("<" + STRUCT_CODE[datatype])


def pack(fields, values, height, width, point_step, row_step, bigendian):
    """
    Pack per-point values into PointCloud2 data with struct.

    ``fields`` are (name, offset, datatype, count) rows, ``values[name]`` a
    sequence of height*width tuples of count numbers.  Padding bytes are
    0xFF, a NaN if anyone mistook them for a float.
    """
    buf = bytearray(b"\xff" * (height * row_step))
    order = ">" if bigendian else "<"
    for name, offset, datatype, count in fields:
        fmt = struct.Struct(order + STRUCT_CODE[datatype] * count)
        for p in range(height * width):
            row, col = divmod(p, width)
            fmt.pack_into(buf, row * row_step + col * point_step + offset,
                          *values[name][p])
    return bytes(buf)


def unpack(msg):
    """Return {name: (N, count) list of tuples} decoded with struct."""
    data = bytes(msg.data)
    order = ">" if msg.is_bigendian else "<"
    out = {}
    for f in msg.fields:
        fmt = struct.Struct(order + STRUCT_CODE[f.datatype] * f.count)
        out[f.name] = [
            fmt.unpack_from(data, r * msg.row_step + c * msg.point_step
                            + f.offset)
            for r in range(msg.height) for c in range(msg.width)]
    return out


def make_msg(flavour, fields, data, height, width, point_step, row_step,
             bigendian=False, frame_id="sensor", sec=12, nanosec=345):
    """Build an rclpy or rosbags PointCloud2 from raw parts."""
    if flavour == "rclpy":
        return PointCloud2(
            header=Header(frame_id=frame_id,
                          stamp=Time(sec=sec, nanosec=nanosec)),
            height=height, width=width,
            fields=[PointField(name=n, offset=o, datatype=d, count=c)
                    for n, o, d, c in fields],
            is_bigendian=bigendian, point_step=point_step,
            row_step=row_step, data=array.array("B", data), is_dense=False)
    return RB_CLOUD(
        header=RB_HEADER(stamp=RB_TIME(sec=sec, nanosec=nanosec),
                         frame_id=frame_id),
        height=height, width=width,
        fields=[RB_FIELD(name=n, offset=o, datatype=d, count=c)
                for n, o, d, c in fields],
        is_bigendian=bigendian, point_step=point_step, row_step=row_step,
        data=np.frombuffer(data, dtype=np.uint8).copy(), is_dense=False)


def packed_layout(spec, gaps=None, end_pad=0):
    """Lay (name, datatype, count) out in order with gaps; return rows."""
    rows, offset = [], 0
    for k, (name, datatype, count) in enumerate(spec):
        offset += 0 if gaps is None else gaps[k]
        rows.append((name, offset, datatype, count))
        offset += size_of(datatype) * count
    return rows, offset + end_pad


def simple_msg(flavour, points, covs=None, extra=None, height=None,
               bigendian=False, cov_form="fields", cov_type=7, xyz_type=7,
               row_pad=0):
    """Pack points (N, 3), covs (N, 3, 3) and extra {name: (dt, vals)}."""
    n = len(points)
    height = 1 if height is None else height
    width = n // height if height else 0
    spec = [(c, xyz_type, 1) for c in "xyz"]
    values = {c: [(float(v),) for v in points[:, k]]
              for k, c in enumerate("xyz")}
    if covs is not None:
        if cov_form == "fields":
            spec += [(c, cov_type, 1) for c in COV_FIELDS]
            for c, (i, j) in zip(COV_FIELDS, UPPER):
                values[c] = [(float(v),) for v in covs[:, i, j]]
        else:
            count = 6 if cov_form == "count6" else 9
            spec.append(("covariance", cov_type, count))
            flat = (np.stack([covs[:, i, j] for i, j in UPPER], axis=1)
                    if count == 6 else covs.reshape(n, 9))
            values["covariance"] = [tuple(map(float, r)) for r in flat]
    for name, (datatype, vals) in (extra or {}).items():
        vals = np.asarray(vals)
        count = 1 if vals.ndim == 1 else vals.shape[1]
        spec.append((name, datatype, count))
        values[name] = [tuple(v.tolist()) if count > 1 else (v.item(),)
                        for v in vals]
    rows, point_step = packed_layout(spec)
    row_step = width * point_step + row_pad
    data = pack(rows, values, height, width, point_step, row_step, bigendian)
    return make_msg(flavour, rows, data, height, width, point_step, row_step,
                    bigendian)


def spd(rng, n, spread=0.3):
    """Return n diagonally dominant SPD matrices (PD in float32 too)."""
    off = rng.uniform(-spread, spread, size=(n, 3, 3))
    off = (off + off.transpose(0, 2, 1)) / 2
    return off + np.eye(3) * rng.uniform(1.0, 2.0, size=(n, 1, 1))


def random_values(rng, datatype, shape):
    """Return random values exactly representable in a datatype."""
    kind = NUMPY_TYPE[datatype]
    if np.issubdtype(kind, np.integer):
        info = np.iinfo(kind)
        return rng.integers(info.min, info.max, size=shape,
                            endpoint=True).astype(kind)
    return (rng.normal(size=shape) * 10.0).astype(kind)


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


@st.composite
def clouds(draw):
    """Draw a random finite Cloud with optional covariances/attributes."""
    n = draw(st.integers(0, 20))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    covs = spd(rng, n) * 10.0 ** rng.uniform(-6, 2) if draw(
        st.booleans()) else None
    attrs = {}
    for k, kind in enumerate(draw(st.lists(st.sampled_from(
            [np.int8, np.uint8, np.int16, np.uint16, np.int32, np.uint32,
             np.float32, np.float64]), max_size=3))):
        shape = (n,) if draw(st.booleans()) else (n, draw(st.integers(1, 4)))
        code = {v: k for k, v in NUMPY_TYPE.items()}[kind]
        attrs[f"a{k}"] = random_values(rng, code, shape)
    stamp = draw(st.integers(-2 ** 31 * 10 ** 9, 2 ** 31 * 10 ** 9 - 1))
    return Cloud(rng.normal(size=(n, 3)) * 100.0, covs, frame_id="lidar",
                 stamp=stamp, attributes=attrs)


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(clouds(), st.sampled_from(FLAVOURS), st.sampled_from(
    [np.float32, np.float64]), st.sampled_from(["fields", "count6",
                                                "count9"]),
       st.sampled_from(BLOCKS))
def test_write_read_round_trip(cloud, flavour, dtype, layout, block):
    with block_size(block):
        msg = to_pointcloud2(cloud, CLASSES[flavour], dtype=dtype,
                             covariance_layout=layout)
    assert isinstance(msg, CLASSES[flavour])
    n = len(cloud)
    assert (msg.height, msg.width) == (1, n)
    assert msg.row_step == msg.point_step * n == len(msg.data)
    assert msg.is_dense
    # The struct decoder agrees with what was meant to be written.
    raw = unpack(msg)
    np.testing.assert_array_equal(
        np.array([raw[c] for c in "xyz"]).reshape(3, n).T,
        cloud.points.astype(dtype))
    for name, vals in cloud.attributes.items():
        np.testing.assert_array_equal(
            np.array(raw[name]).reshape(vals.shape), vals)
    back = from_pointcloud2(msg)
    assert back.frame_id == cloud.frame_id and back.stamp == cloud.stamp
    np.testing.assert_array_equal(back.points,
                                  cloud.points.astype(dtype).astype(float))
    if cloud.covariances is None:
        assert back.covariances is None
    else:
        np.testing.assert_array_equal(
            back.covariances,
            cloud.covariances.astype(dtype).astype(float))
    assert set(back.attributes) == set(cloud.attributes)
    for name, vals in cloud.attributes.items():
        got = back.attributes[name]
        assert got.dtype == vals.dtype
        # (N, 1) becomes a count-1 field, read back as (N,).
        assert got.shape == (vals.shape if vals.ndim == 1 or vals.shape[1] > 1
                             else (n,))
        np.testing.assert_array_equal(got.reshape(vals.shape), vals)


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


def _xyz_msg(flavour="rosbags", rows=None, point_step=12, width=2,
             height=1, row_step=None, data=None, **kw):
    rows = rows if rows is not None else [("x", 0, 7, 1), ("y", 4, 7, 1),
                                          ("z", 8, 7, 1)]
    row_step = width * point_step if row_step is None else row_step
    data = b"\0" * (height * row_step) if data is None else data
    return make_msg(flavour, rows, data, height, width, point_step,
                    row_step, **kw)


XYZ = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]
COV6 = [(c, 12 + 4 * k, 7, 1) for k, c in enumerate(COV_FIELDS)]
MALFORMED = {
    "short data": (dict(data=b"\0" * 23), r"data has 23 bytes.* = 24"),
    "long data": (dict(data=b"\0" * 25), r"data has 25 bytes"),
    "row_step small": (dict(row_step=20), r"row_step 20 is less than"),
    "unknown datatype 9": (dict(rows=XYZ[:2] + [("z", 8, 9, 1)]),
                           r"'z' has unknown datatype 9"),
    "unknown datatype 0": (dict(rows=[("x", 0, 0, 1)] + XYZ[1:]),
                           r"'x' has unknown datatype 0"),
    "missing z": (dict(rows=XYZ[:2]), r"no field 'z'"),
    "no fields": (dict(rows=[]), r"no field 'x' or 'y' or 'z'"),
    "overlap": (dict(rows=XYZ[:2] + [("z", 6, 7, 1)]), r"'y' and 'z' overlap"),
    "past point_step": (dict(rows=XYZ[:2] + [("z", 9, 7, 1)]),
                        r"'z' .* ends at byte 13, past point_step 12"),
    "count 0": (dict(rows=XYZ + [("i", 0, 2, 0)]), r"'i' count must be >= 1"),
    "xyz count 2": (dict(rows=[("x", 0, 7, 2), ("y", 8, 7, 1),
                               ("z", 12, 7, 1)], point_step=16),
                    r"'x' has count 2"),
    "duplicate": (dict(rows=XYZ + [("x", 0, 7, 1)]), r"'x' appears more"),
    "empty name": (dict(rows=XYZ + [("", 0, 2, 1)]), r"invalid name ''"),
    "partial covariance": (dict(rows=XYZ + COV6[:4], point_step=36),
                           r"incomplete.*lacks cov_yz, cov_zz"),
    "covariance count 7": (dict(rows=XYZ + [("covariance", 12, 7, 7)],
                                point_step=40), r"count 7, expected 6"),
    "integer covariance": (dict(rows=XYZ + [("covariance", 12, 5, 6)],
                                point_step=36), r"expected FLOAT32 or FLOAT64"),
    "both covariance forms": (
        dict(rows=XYZ + COV6 + [("covariance", 36, 7, 6)], point_step=60),
        r"both a 'covariance' field"),
    "cov field count 2": (
        dict(rows=XYZ + COV6[:5] + [("cov_zz", 32, 7, 2)], point_step=40),
        r"'cov_zz' has count 2"),
}


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_messages_are_named(flavour, case):
    kwargs, pattern = MALFORMED[case]
    with pytest.raises(CloudFormatError, match=pattern):
        from_pointcloud2(_xyz_msg(flavour, **kwargs))


class _Bare:
    """An object with arbitrary attributes."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


@pytest.mark.parametrize("change,pattern", [
    (dict(header=None), r"no header.frame_id"),
    (dict(header=_Bare(frame_id=3, stamp=_Bare(sec=0, nanosec=0))),
     r"frame_id must be a string"),
    (dict(header=_Bare(frame_id="", stamp=_Bare(sec="1", nanosec=0))),
     r"header.stamp.sec must be an integer"),
    (dict(header=_Bare(frame_id="", stamp=_Bare(sec=1, nanosec=-1))),
     r"header.stamp.nanosec must be >= 0"),
    (dict(fields=None), r"fields must be a sequence"),
    (dict(fields=[1]), r"fields\[0\] is not a PointField"),
    (dict(height=-1), r"height must be >= 0"),
    (dict(width=1.5), r"width must be an integer"),
    (dict(point_step=None), r"point_step must be an integer"),
    (dict(data=None), r"data must be a sequence of bytes"),
    (dict(data="abc"), r"data must be a sequence of bytes"),
    (dict(data=[0, 300]), r"data must be a sequence of bytes"),
    (dict(data=np.zeros(6, np.float32)), r"data must be a 1-D uint8"),
    (dict(is_bigendian="yes"), r"is_bigendian must be a bool"),
])
def test_malformed_members_are_named(change, pattern):
    msg = _xyz_msg()
    for name, value in change.items():
        setattr(msg, name, value)
    with pytest.raises(CloudFormatError, match=pattern):
        from_pointcloud2(msg)
    assert not hasattr(_Bare(), "header")


def test_not_a_message():
    with pytest.raises(CloudFormatError, match="not a PointCloud2"):
        from_pointcloud2(object())


def test_data_forms_are_accepted_and_viewed_without_copy():
    msg = _xyz_msg("rosbags", data=struct.pack("<6f", 1, 2, 3, 4, 5, 6))
    for data in (bytes(msg.data), bytearray(msg.data), list(msg.data),
                 memoryview(bytes(msg.data))):
        msg2 = _xyz_msg("rosbags", data=b"\0" * 24)
        msg2.data = data
        np.testing.assert_array_equal(from_pointcloud2(msg2).points,
                                      [[1, 2, 3], [4, 5, 6]])
    table = pointcloud2_array(msg)
    assert np.shares_memory(table, msg.data)
    rmsg = _xyz_msg("rclpy", data=bytes(msg.data))
    assert isinstance(rmsg.data, array.array)
    assert np.shares_memory(pointcloud2_array(rmsg),
                            np.frombuffer(rmsg.data, dtype=np.uint8))


def test_odd_data_buffers():
    msg = _xyz_msg("rosbags", data=struct.pack("<6f", 1, 2, 3, 4, 5, 6))
    doubled = np.repeat(np.frombuffer(bytes(msg.data), np.uint8), 2)
    msg.data = memoryview(doubled.tobytes())[::2]        # strided buffer
    np.testing.assert_array_equal(from_pointcloud2(msg).points,
                                  [[1, 2, 3], [4, 5, 6]])
    msg.data = [[1], [2, 3]]                              # ragged
    with pytest.raises(CloudFormatError, match="sequence of bytes"):
        from_pointcloud2(msg)


def test_error_type_is_a_cloud_error_and_value_error():
    assert issubclass(CloudFormatError, CloudError)
    assert issubclass(CloudFormatError, ValueError)


# ---------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("flavour", FLAVOURS)
def test_written_message_members(flavour, rng):
    cloud = Cloud(rng.normal(size=(3, 3)), spd(rng, 3), frame_id="base",
                  stamp=-1_500_000_000, attributes={
                      "flag": np.array([True, False, True]),
                      "ring": np.arange(3, dtype=np.int64),
                      "half": np.ones(3, np.float16)})
    msg = to_pointcloud2(cloud, CLASSES[flavour])
    assert msg.header.frame_id == "base"
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (
        -2, 500_000_000)
    assert [f.name for f in msg.fields] == ["x", "y", "z", *COV_FIELDS,
                                            "flag", "ring", "half"]
    assert [f.datatype for f in msg.fields] == [7] * 9 + [2, 5, 7]
    assert msg.point_step == 48 and msg.row_step == 144
    if flavour == "rclpy":
        assert isinstance(msg.data, array.array)
        assert type(msg.header) is Header
        assert type(msg.fields[0]) is PointField
    else:
        assert isinstance(msg.data, np.ndarray)
        assert msg.data.dtype == np.uint8
        assert type(msg.header) is RB_HEADER
        assert type(msg.header.stamp) is RB_TIME
        assert type(msg.fields[0]) is RB_FIELD
    back = from_pointcloud2(msg)
    assert back.stamp == -1_500_000_000
    np.testing.assert_array_equal(back.attributes["flag"], [1, 0, 1])
    assert back.attributes["ring"].dtype == np.int32


def test_write_options(rng):
    cloud = Cloud(rng.normal(size=(4, 3)), spd(rng, 4),
                  attributes={"a": np.ones(4), "b": np.zeros(4, np.uint8)})
    msg = to_pointcloud2(cloud, RB_CLOUD, with_covariance=False,
                         attributes=["b"], dtype=np.float64)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "b"]
    assert msg.fields[0].datatype == 8
    back = from_pointcloud2(msg)
    assert back.covariances is None and list(back.attributes) == ["b"]
    msg = to_pointcloud2(cloud, RB_CLOUD, attributes=False,
                         covariance_dtype=np.float64,
                         covariance_layout="count9")
    assert [(f.name, f.datatype, f.count) for f in msg.fields][3:] == [
        ("covariance", 8, 9)]
    np.testing.assert_array_equal(from_pointcloud2(msg).covariances,
                                  cloud.covariances)
    no_cov = Cloud(rng.normal(size=(2, 3)))
    assert len(to_pointcloud2(no_cov, PointCloud2).fields) == 3


@pytest.mark.parametrize("kwargs,change,pattern", [
    (dict(dtype=np.int32), None, "dtype must be np.float32 or np.float64"),
    (dict(covariance_dtype="f2"), None, "covariance_dtype must be"),
    (dict(dtype="no such type"), None, "dtype must be"),
    (dict(dtype=None), None, "dtype must be"),
    (dict(covariance_layout="upper"), None, "covariance_layout must be"),
    (dict(attributes=["nope"]), None, "no attribute 'nope'"),
    ({}, {"x": np.zeros(3)}, "attribute name 'x'"),
    ({}, {"big": np.array([0, 2 ** 40, 1])}, "outside the int32 range"),
    ({}, {"m": np.zeros((3, 2, 2))}, "has shape"),
    ({}, {"s": np.array(["a", "b", "c"])}, "no PointField datatype"),
])
def test_write_errors(kwargs, change, pattern, rng):
    cloud = Cloud(rng.normal(size=(3, 3)), spd(rng, 3),
                  attributes=change or {})
    with pytest.raises(CloudFormatError, match=pattern):
        to_pointcloud2(cloud, PointCloud2, **kwargs)


def test_write_converts_attribute_byte_order_and_refuses_other_classes():
    cloud = Cloud(np.zeros((3, 3)), attributes={
        "a": np.array([1, 2, 513], ">u2"), "b": np.array([1.5, 2, 3], ">f8")})
    msg = to_pointcloud2(cloud, PointCloud2)
    assert msg.is_bigendian == (sys.byteorder == "big")
    raw = unpack(msg)
    assert [v[0] for v in raw["a"]] == [1, 2, 513]
    assert [v[0] for v in raw["b"]] == [1.5, 2.0, 3.0]
    back = from_pointcloud2(msg).attributes
    assert back["a"].dtype == np.uint16 and back["b"].dtype == np.float64
    with pytest.raises(TypeError, match="neither an rclpy"):
        to_pointcloud2(cloud, _Bare)
    with pytest.raises(TypeError, match=r"Header\.header"):
        to_pointcloud2(cloud, RB_HEADER)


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


@dataclasses.dataclass
class MyTime:
    """A message flavour of plain dataclasses with class annotations."""

    sec: int
    nanosec: int


@dataclasses.dataclass
class MyHeader:
    """Header of the dataclass flavour."""

    stamp: MyTime
    frame_id: str


@dataclasses.dataclass
class MyField:
    """PointField of the dataclass flavour."""

    name: str
    offset: int
    datatype: int
    count: int


@dataclasses.dataclass
class MyCloud:
    """PointCloud2 of the dataclass flavour."""

    header: MyHeader
    height: int
    width: int
    fields: typing.List[MyField]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: np.ndarray
    is_dense: bool


def test_plain_dataclass_flavour(rng):
    cloud = Cloud(rng.normal(size=(4, 3)), spd(rng, 4), stamp=3)
    msg = to_pointcloud2(cloud, MyCloud, dtype=np.float64)
    assert type(msg.header.stamp) is MyTime
    assert type(msg.fields[0]) is MyField
    np.testing.assert_array_equal(from_pointcloud2(msg).covariances,
                                  cloud.covariances)


def test_write_size_limit(monkeypatch):
    monkeypatch.setattr(pc2_write, "UINT32_MAX", 100)
    with pytest.raises(CloudFormatError, match="row_step is a uint32"):
        to_pointcloud2(Cloud(np.zeros((9, 3))), RB_CLOUD)
    assert to_pointcloud2(Cloud(np.zeros((8, 3))), RB_CLOUD).row_step == 96


def test_write_refuses_stamps_time_cannot_hold():
    cloud = Cloud(np.zeros((1, 3)), stamp=2 ** 31 * 10 ** 9)
    with pytest.raises(CloudFormatError, match="outside the int32 seconds"):
        to_pointcloud2(cloud, PointCloud2)
    cloud.stamp -= 1
    assert to_pointcloud2(cloud, PointCloud2).header.stamp.sec == 2 ** 31 - 1


def test_write_refuses_values_float32_cannot_hold(rng):
    big = Cloud(np.array([[1e39, 0.0, 0.0]]))
    with pytest.raises(CloudFormatError, match="float32 range"):
        to_pointcloud2(big, RB_CLOUD)
    assert from_pointcloud2(to_pointcloud2(big, RB_CLOUD, dtype=np.float64)
                            ).points[0, 0] == 1e39
    with pytest.raises(TypeError):
        to_pointcloud2(big, "sensor_msgs/msg/PointCloud2")
    with pytest.raises(TypeError):
        to_pointcloud2(big.points, RB_CLOUD)


@pytest.mark.parametrize("layout", ["fields", "count6", "count9"])
def test_singular_covariances_survive_float32(layout, rng):
    """Rank-2 (surface) covariances written as float32 read back accepted."""
    q = np.linalg.qr(rng.normal(size=(100, 3, 3)))[0]
    flat = np.einsum("nij,j,nkj->nik", q, [1.0, 0.5, 0.0], q)
    cloud = Cloud(rng.normal(size=(100, 3)),
                  (flat + flat.transpose(0, 2, 1)) / 2)
    back = from_pointcloud2(to_pointcloud2(cloud, RB_CLOUD,
                                           covariance_layout=layout))
    np.testing.assert_allclose(back.covariances, cloud.covariances,
                               atol=1e-7)
    msg = to_pointcloud2(cloud, RB_CLOUD, covariance_dtype=np.float64,
                         covariance_layout=layout)
    np.testing.assert_array_equal(from_pointcloud2(msg).covariances,
                                  cloud.covariances)


def test_typestore_argument_and_user_typestore(rng):
    store = get_typestore(Stores.EMPTY)
    store.register({name: TS.fielddefs[name] for name in (
        "sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/PointField",
        "std_msgs/msg/Header", "builtin_interfaces/msg/Time")})
    cls = store.types["sensor_msgs/msg/PointCloud2"]
    cloud = Cloud(rng.normal(size=(3, 3)), spd(rng, 3), stamp=5)
    for kwargs in ({}, {"typestore": store}):
        msg = to_pointcloud2(cloud, cls, **kwargs)
        assert type(msg.header) is store.types["std_msgs/msg/Header"]
        raw = store.serialize_cdr(msg, cls.__msgtype__)
        back = from_pointcloud2(store.deserialize_cdr(raw, cls.__msgtype__))
        np.testing.assert_array_equal(
            back.points, cloud.points.astype(np.float32).astype(float))
    msg = to_pointcloud2(cloud, RB_CLOUD, typestore=TS)
    assert type(msg.header.stamp) is RB_TIME


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_serialized_round_trip(flavour, rng):
    cloud = Cloud(rng.normal(size=(50, 3)), spd(rng, 50), frame_id="m",
                  stamp=7, attributes={"t": rng.random(50)})
    msg = to_pointcloud2(cloud, CLASSES[flavour], dtype=np.float64)
    if flavour == "rclpy":
        msg = deserialize_message(serialize_message(msg), PointCloud2)
    else:
        msg = TS.deserialize_cdr(TS.serialize_cdr(msg, RB_CLOUD.__msgtype__),
                                 RB_CLOUD.__msgtype__)
    back = from_pointcloud2(msg)
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.covariances, cloud.covariances)
    np.testing.assert_array_equal(back.attributes["t"], cloud.attributes["t"])
    assert (back.frame_id, back.stamp) == ("m", 7)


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


# ---------------------------------------------------------------------------
# Fuzz: malformed messages end in CloudFormatError and nothing else
# ---------------------------------------------------------------------------

NAMES = ["x", "y", "z", *COV_FIELDS, "covariance", "intensity", "", "x"]


def _random_table_msg(rng, flavour):
    rows = []
    for _ in range(rng.integers(0, 8)):
        valid = rng.random() < 0.85
        rows.append((str(rng.choice(NAMES)) if not valid else
                     str(rng.choice(NAMES[:-2] + [f"f{len(rows)}"])),
                     int(rng.integers(0, 48)),
                     int(rng.integers(1, 9) if valid else rng.integers(0, 11)),
                     int(1 if valid else rng.integers(0, 10))))
    if rng.random() < 0.5:                  # often a valid xyz first
        rows = XYZ + rows
    if rng.random() < 0.7:                  # mostly distinct names
        rows = list({r[0]: r for r in reversed(rows)}.values())[::-1]
    if flavour == "rclpy":
        rows = [r for r in rows if r[0]]
    point_step = int(rng.integers(0, 64))
    height, width = int(rng.integers(0, 4)), int(rng.integers(0, 6))
    row_step = max(0, width * point_step + int(rng.integers(-3, 8)))
    size = max(0, height * row_step + int(rng.choice([0, 0, 0, -1, 1, -7])))
    data = rng.integers(0, 256, size=size, dtype=np.uint8).tobytes()
    return make_msg(flavour, rows, data, height, width, point_step,
                    row_step, bigendian=bool(rng.integers(0, 2)))


def _mutated_msg(rng, flavour):
    n = int(rng.integers(1, 12))
    cloud = Cloud(rng.normal(size=(n, 3)), spd(rng, n), attributes={
        "i": rng.integers(0, 9, size=(n, int(rng.integers(1, 3))))
        .astype(np.uint8)})
    msg = to_pointcloud2(cloud, RB_CLOUD, covariance_layout=str(
        rng.choice(["fields", "count6", "count9"])),
        dtype=rng.choice([np.float32, np.float64]))
    rows = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    data = bytes(msg.data)
    h, w, ps, rs = msg.height, msg.width, msg.point_step, msg.row_step
    what = rng.integers(0, 9)
    if what == 0:
        data = data[:int(rng.integers(0, len(data)))]
    elif what == 1:
        k = int(rng.integers(0, len(rows)))
        name, off, dt, cnt = rows[k]
        choice = rng.integers(0, 4)
        rows[k] = (name if choice else str(rng.choice(NAMES)) or "q",
                   off + int(rng.integers(-6, 7)) if choice == 1 else off,
                   int(rng.integers(0, 11)) if choice == 2 else dt,
                   int(rng.integers(0, 10)) if choice == 3 else cnt)
        rows[k] = (rows[k][0], max(rows[k][1], 0)) + rows[k][2:]
    elif what == 2:
        del rows[int(rng.integers(0, len(rows)))]
    elif what == 3:
        ps = max(0, ps + int(rng.integers(-8, 9)))
    elif what == 4:
        rs = max(0, rs + int(rng.integers(-8, 9)))
    elif what == 5:
        w, h = (w * h // 2, 2) if rng.random() < 0.5 else (w + 1, h)
        rs = w * ps
        data = (data * 2)[:h * rs]
    elif what == 6:                          # random bytes: NaN, not PSD
        data = rng.integers(0, 256, size=len(data), dtype=np.uint8).tobytes()
    elif what == 7:
        rows.append(rows[int(rng.integers(0, len(rows)))])
    else:
        data = bytes(rng.integers(0, 256, size=len(data), dtype=np.uint8)
                     & 0x7F)
    return make_msg(flavour, rows, data, h, w, ps, rs,
                    bigendian=bool(rng.integers(0, 2)))


GARBAGE = [None, -1, 1.5, "2", 2 ** 40, [], [1, 2], b"\x01", object(),
           np.int64(3), np.array([1, 2]), True]


def _garbage_msg(rng):
    msg = _random_table_msg(rng, "rosbags")
    target = rng.choice(["height", "width", "point_step", "row_step", "data",
                         "fields", "is_bigendian", "header", "field",
                         "frame_id", "sec"])
    value = GARBAGE[int(rng.integers(0, len(GARBAGE)))]
    if target == "field":
        if msg.fields:
            setattr(msg.fields[0], str(rng.choice(
                ["name", "offset", "datatype", "count"])), value)
    elif target == "frame_id":
        msg.header.frame_id = value
    elif target == "sec":
        msg.header.stamp.sec = value
    else:
        setattr(msg, str(target), value)
    return msg


def test_fuzz_only_cloud_format_errors():
    rng = np.random.default_rng(4242)
    outcomes = {"parsed": 0, "rejected": 0}
    for k in range(10000):
        flavour = FLAVOURS[k % 2]
        kind = k % 4
        if kind == 0:
            msg = _random_table_msg(rng, flavour)
        elif kind == 3:
            msg = _garbage_msg(rng)
        else:
            msg = _mutated_msg(rng, flavour)
        try:
            cloud, dropped = from_pointcloud2(msg, return_dropped=True)
        except CloudFormatError as err:
            assert str(err)
            outcomes["rejected"] += 1
            continue
        outcomes["parsed"] += 1
        assert len(cloud) + dropped == msg.height * msg.width
        assert np.isfinite(cloud.points).all()
    assert outcomes["parsed"] > 600 and outcomes["rejected"] > 5000, outcomes
