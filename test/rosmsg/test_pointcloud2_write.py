"""
Writing Cloud as PointCloud2 messages (rosmsg/pointcloud2_write.py).

What is written is decoded with ``struct`` (test_pointfields.py's helpers)
and read back: random clouds (hypothesis), the message members, options,
refusals, rclpy, rosbags and plain dataclass flavours, serialization.
"""

import array
import dataclasses
import sys
import typing

from hypothesis import HealthCheck, given, settings, strategies as st
from lie_registration.clouds.cloud import Cloud, COV_FIELDS
from lie_registration.rosmsg import pointcloud2_write as pc2_write
from lie_registration.rosmsg.pointcloud2 import from_pointcloud2
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.rosmsg.pointfields import CloudFormatError
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import get_typestore, Stores
from rosmsg.test_pointfields import (Bare, BLOCKS, block_size, CLASSES,
                                     FLAVOURS, NUMPY_TYPE, random_values,
                                     RB_CLOUD, RB_FIELD, RB_HEADER, RB_TIME,
                                     spd, TS, unpack)
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header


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
        to_pointcloud2(cloud, Bare)
    with pytest.raises(TypeError, match=r"Header\.header"):
        to_pointcloud2(cloud, RB_HEADER)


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
