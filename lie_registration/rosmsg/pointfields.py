"""
The PointCloud2 layout: PointField datatypes and the field table as a dtype.

Shared by reading and writing (rosmsg/pointcloud2.py): the eight
sensor_msgs/PointField datatypes, the checked field table of a message as
one numpy structured dtype (names, offsets, formats in the message's byte
order, itemsize = point_step), the data buffer viewed through it without a
copy, and which covariance layout a message uses (six ``cov_*`` fields, or
one ``covariance`` field of count 6 or 9).  Duck-typed: any object with the
PointCloud2 members works, rclpy's or rosbags'.
"""

import operator
from typing import Optional

import numpy as np

from lie_registration.clouds.cloud import CloudError, COV_FIELDS

# sensor_msgs/PointField datatypes.
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)


DATATYPES = {INT8: np.dtype("i1"), UINT8: np.dtype("u1"),
             INT16: np.dtype("i2"), UINT16: np.dtype("u2"),
             INT32: np.dtype("i4"), UINT32: np.dtype("u4"),
             FLOAT32: np.dtype("f4"), FLOAT64: np.dtype("f8")}


DATATYPE_NAMES = ("INT8", "UINT8", "INT16", "UINT16", "INT32", "UINT32",
                  "FLOAT32", "FLOAT64")


DATATYPE_OF = {dt.newbyteorder("<"): code for code, dt in DATATYPES.items()}


COVARIANCE_FIELD = "covariance"


COVARIANCE_LAYOUTS = ("fields", "count6", "count9")


XYZ = ("x", "y", "z")


UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


UINT32_MAX = 2 ** 32 - 1


BLOCK = 8192                # points per cache-sized block


class CloudFormatError(CloudError):
    """A PointCloud2 message cannot be read (or built) as a Cloud."""


def integer(value, what: str, maximum: Optional[int] = UINT32_MAX,
            minimum: Optional[int] = 0) -> int:
    """Return ``value`` as an int in [minimum, maximum] or raise."""
    try:
        number = operator.index(value)
    except TypeError:
        raise CloudFormatError(f"{what} must be an integer, got "
                               f"{value!r:.60}") from None
    if minimum is not None and number < minimum:
        raise CloudFormatError(f"{what} must be >= {minimum}, got {number}")
    if maximum is not None and number > maximum:
        raise CloudFormatError(f"{what} must be <= {maximum}, got {number}")
    return number


def member(obj, path: str):
    """Return the attribute at a dotted ``path`` or raise CloudFormatError."""
    for part in path.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise CloudFormatError(
                f"the message has no {path} (not a PointCloud2?)") from None
    return obj


def _field_table(msg):
    """Return the checked (name, offset, datatype, count) rows of msg.fields."""
    fields = member(msg, "fields")
    try:
        fields = list(fields)
    except TypeError:
        raise CloudFormatError(f"fields must be a sequence of PointField, "
                               f"got {type(fields).__name__}") from None
    rows = []
    seen = set()
    for i, field in enumerate(fields):
        try:
            name, offset = field.name, field.offset
            datatype, count = field.datatype, field.count
        except AttributeError:
            raise CloudFormatError(
                f"fields[{i}] is not a PointField (it lacks name, offset, "
                f"datatype or count)") from None
        if not isinstance(name, str) or not name:
            raise CloudFormatError(f"fields[{i}] has an invalid name "
                                   f"{name!r:.60} (expected a non-empty "
                                   f"string)")
        if name in seen:
            raise CloudFormatError(f"field {name!r} appears more than once")
        seen.add(name)
        offset = integer(offset, f"field {name!r} offset")
        datatype = integer(datatype, f"field {name!r} datatype",
                           maximum=None, minimum=None)
        if datatype not in DATATYPES:
            raise CloudFormatError(
                f"field {name!r} has unknown datatype {datatype} (expected "
                f"1..8: {', '.join(DATATYPE_NAMES)})")
        count = integer(count, f"field {name!r} count", minimum=1)
        rows.append((name, offset, datatype, count))
    return rows


def pointcloud2_dtype(msg) -> np.dtype:
    """
    Return the structured dtype of one point of a PointCloud2 message.

    Names, offsets and formats come from ``msg.fields`` (a field with count
    > 1 is a sub-array), the byte order from ``msg.is_bigendian`` and the
    itemsize is ``msg.point_step``.  Fields that overlap each other or
    extend past point_step, unknown datatypes, zero counts and duplicate
    names raise CloudFormatError.
    """
    rows = _field_table(msg)
    point_step = integer(member(msg, "point_step"), "point_step")
    bigendian = member(msg, "is_bigendian")
    if not isinstance(bigendian, (bool, int, np.bool_, np.integer)):
        raise CloudFormatError(f"is_bigendian must be a bool, got "
                               f"{bigendian!r:.60}")
    order = ">" if bigendian else "<"
    previous = None
    for name, offset, datatype, count in sorted(rows, key=lambda r: r[1]):
        end = offset + DATATYPES[datatype].itemsize * count
        if end > point_step:
            raise CloudFormatError(
                f"field {name!r} (offset {offset}, {count} x "
                f"{DATATYPE_NAMES[datatype - 1]}) ends at byte {end}, past "
                f"point_step {point_step}")
        if previous is not None and offset < previous[1]:
            raise CloudFormatError(
                f"fields {previous[0]!r} and {name!r} overlap ({previous[0]!r}"
                f" ends at byte {previous[1]}, {name!r} starts at {offset})")
        previous = (name, end)
    formats = []
    for _, _, datatype, count in rows:
        base = DATATYPES[datatype].newbyteorder(order)
        formats.append(base if count == 1 else (base, (count,)))
    try:
        return np.dtype({"names": [r[0] for r in rows], "formats": formats,
                         "offsets": [r[1] for r in rows],
                         "itemsize": point_step})
    except (ValueError, TypeError) as err:       # pragma: no cover
        raise CloudFormatError(f"cannot build the point layout: {err}"
                               ) from None


def _data_bytes(data) -> np.ndarray:
    """View msg.data (array.array, ndarray, bytes, ...) as 1-D uint8."""
    if isinstance(data, np.ndarray):
        if data.dtype not in (np.uint8, np.int8) or data.ndim != 1:
            raise CloudFormatError(f"data must be a 1-D uint8 array, got "
                                   f"{data.dtype} with shape {data.shape}")
        return np.ascontiguousarray(data).view(np.uint8)
    try:
        view = memoryview(data)
    except TypeError:
        view = None
    if view is not None:
        if view.ndim != 1 or view.itemsize != 1:
            raise CloudFormatError(
                f"data must be a byte buffer, got a buffer of shape "
                f"{view.shape} with items of {view.itemsize} bytes")
        if not view.c_contiguous:
            return np.frombuffer(view.tobytes(), dtype=np.uint8)
        return np.frombuffer(view, dtype=np.uint8)
    # A plain sequence of ints (e.g. a list in a hand-built message).
    try:
        values = np.asarray(data)
    except (ValueError, TypeError, OverflowError):
        values = None
    if values is not None and values.ndim == 1 and values.size == 0:
        return np.zeros(0, dtype=np.uint8)
    if (values is None or values.ndim != 1 or values.dtype.kind not in "iu"
            or values.min() < 0 or values.max() > 255):
        raise CloudFormatError(f"data must be a sequence of bytes, got "
                               f"{type(data).__name__}")
    return values.astype(np.uint8)


def pointcloud2_array(msg) -> np.ndarray:
    """
    Return the points of a PointCloud2 as a (height, width) structured array.

    The array is a view of ``msg.data`` (no copy for array.array, bytes or
    numpy data) with the dtype of ``pointcloud2_dtype(msg)`` and strides
    (row_step, point_step).  A data length other than height * row_step, or
    a row_step below width * point_step, raises CloudFormatError.
    """
    dtype = pointcloud2_dtype(msg)
    height = integer(member(msg, "height"), "height")
    width = integer(member(msg, "width"), "width")
    row_step = integer(member(msg, "row_step"), "row_step")
    point_step = dtype.itemsize
    if row_step < width * point_step:
        raise CloudFormatError(
            f"row_step {row_step} is less than width * point_step = "
            f"{width} * {point_step} = {width * point_step}")
    data = _data_bytes(member(msg, "data"))
    if data.size != height * row_step:
        raise CloudFormatError(
            f"data has {data.size} bytes, but height * row_step = {height} * "
            f"{row_step} = {height * row_step}")
    try:
        return np.ndarray((height, width), dtype=dtype, buffer=data,
                          strides=(row_step, point_step))
    except (ValueError, TypeError) as err:       # pragma: no cover
        raise CloudFormatError(f"cannot view data as {height} x {width} "
                               f"points: {err}") from None


def covariance_source(dtype: np.dtype) -> Optional[str]:
    """Return "fields", "count6", "count9" or None; check the cov fields."""
    names = dtype.names or ()
    split = [n for n in COV_FIELDS if n in names]
    if split and COVARIANCE_FIELD in names:
        raise CloudFormatError(
            f"the message has both a {COVARIANCE_FIELD!r} field and "
            f"{', '.join(split)}: use one of the two forms")
    if split:
        if len(split) < len(COV_FIELDS):
            missing = [n for n in COV_FIELDS if n not in names]
            raise CloudFormatError(f"covariance fields incomplete: has "
                                   f"{', '.join(split)}, lacks "
                                   f"{', '.join(missing)}")
        for name in COV_FIELDS:
            sub, shape = dtype.fields[name][0], dtype.fields[name][0].shape
            if shape:
                raise CloudFormatError(f"field {name!r} has count "
                                       f"{shape[0]}, expected 1")
            _check_float(name, sub)
        return "fields"
    if COVARIANCE_FIELD in names:
        sub = dtype.fields[COVARIANCE_FIELD][0]
        count = sub.shape[0] if sub.shape else 1
        if count not in (6, 9):
            raise CloudFormatError(
                f"field {COVARIANCE_FIELD!r} has count {count}, expected 6 "
                f"(xx xy xz yy yz zz) or 9 (row-major 3x3)")
        _check_float(COVARIANCE_FIELD, sub.base)
        return f"count{count}"
    return None


def _check_float(name: str, dtype: np.dtype) -> None:
    if dtype.base.kind != "f":
        raise CloudFormatError(f"covariance field {name!r} has datatype "
                               f"{dtype.base.name}, expected FLOAT32 or "
                               f"FLOAT64")


def split_index(text: str, name: str):
    """Split ``name[i] rest`` (a check_covariances message) into (i, rest)."""
    if text.startswith(name + "["):
        head, sep, rest = text[len(name) + 1:].partition("]")
        if sep and head.isdigit():
            return int(head), rest
    return None, " " + text
