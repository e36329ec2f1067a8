"""
The PointCloud2 layout (rosmsg/pointfields.py), and messages built by hand.

Messages are packed and unpacked here with ``struct``, field by field and
point by point, independently of the modules under test; both rclpy and
rosbags message classes are used throughout.  The reading, writing and
fuzz tests of pointcloud2*.py build their messages with these helpers.
Here: field tables, members and data buffers that are malformed are named.
"""

import array
import contextlib
import struct

from builtin_interfaces.msg import Time
from lie_registration.clouds.cloud import CloudError, COV_FIELDS
from lie_registration.rosmsg import pointcloud2 as pc2
from lie_registration.rosmsg import pointcloud2_write as pc2_write
from lie_registration.rosmsg.pointcloud2 import from_pointcloud2
from lie_registration.rosmsg.pointfields import (BLOCK, CloudFormatError,
                                                 pointcloud2_array)
import numpy as np
import pytest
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


XYZ = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]


def _xyz_msg(flavour="rosbags", rows=XYZ, point_step=12, width=2,
             height=1, row_step=None, data=None, **kw):
    row_step = width * point_step if row_step is None else row_step
    data = b"\0" * (height * row_step) if data is None else data
    return make_msg(flavour, rows, data, height, width, point_step,
                    row_step, **kw)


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


class Bare:
    """An object with arbitrary attributes."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


@pytest.mark.parametrize("change,pattern", [
    (dict(header=None), r"no header.frame_id"),
    (dict(header=Bare(frame_id=3, stamp=Bare(sec=0, nanosec=0))),
     r"frame_id must be a string"),
    (dict(header=Bare(frame_id="", stamp=Bare(sec="1", nanosec=0))),
     r"header.stamp.sec must be an integer"),
    (dict(header=Bare(frame_id="", stamp=Bare(sec=1, nanosec=-1))),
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
    assert not hasattr(Bare(), "header")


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
