"""
Write a ``Cloud`` as a sensor_msgs/PointCloud2 message.

The reverse of rosmsg/pointcloud2.py, as an unorganized cloud (height 1) in
native byte order: x y z, then the covariance (six ``cov_*`` fields by
default), then the attributes, each field at an offset aligned to its size.
The message, its PointField list and its Header and Time are built from the
classes that belong to ``message_class``: for rclpy from the packages its
member types name (std_msgs, builtin_interfaces, sensor_msgs); for rosbags
from the dataclass annotations, resolved in the module that defines the
class or in ``typestore`` when one is given.  rclpy messages get their data
as an ``array.array('B')``, rosbags messages as a uint8 numpy array.

Like the reading it is duck-typed and imports
neither rclpy nor any message package.
"""

import array
import sys
from typing import Tuple

import numpy as np

from lie_registration.clouds.cloud import COV_FIELDS, Cloud
from lie_registration.rosmsg.msgtypes import member_class
from lie_registration.rosmsg.pointfields import (BLOCK, CloudFormatError,
                                                 COVARIANCE_FIELD,
                                                 COVARIANCE_LAYOUTS,
                                                 DATATYPE_OF, UINT32_MAX, UPPER,
                                                 XYZ)


def _float_dtype(value, what: str) -> np.dtype:
    try:
        dtype = np.dtype(value)
    except TypeError:
        dtype = None
    if (dtype is None or value is None
            or dtype.name not in ("float32", "float64")):
        raise CloudFormatError(f"{what} must be np.float32 or np.float64, "
                               f"got {value!r}")
    return dtype


def _attribute_column(name: str, values: np.ndarray):
    """Return (values in a PointField dtype, count) for one attribute."""
    values = np.asarray(values)
    if values.ndim not in (1, 2) or (values.ndim == 2 and values.shape[1] == 0):
        raise CloudFormatError(f"attribute {name!r} has shape {values.shape};"
                               f" only (N,) and (N, count) can be written")
    count = 1 if values.ndim == 1 else values.shape[1]
    if count == 1:
        values = values.reshape(-1)           # (N, 1) is written as (N,)
    kind, size = values.dtype.kind, values.dtype.itemsize
    if kind == "b":
        return values.astype(np.uint8), count
    if kind in "iu" and size <= 4 or kind == "f" and size in (4, 8):
        return values, count
    if kind == "f" and size < 4:
        return values.astype(np.float32), count
    if kind in "iu" and size == 8:
        target = np.dtype(np.int32 if kind == "i" else np.uint32)
        info = np.iinfo(target)
        if values.size == 0 or (values.min() >= info.min
                                and values.max() <= info.max):
            return values.astype(target), count
        raise CloudFormatError(
            f"attribute {name!r} ({values.dtype}) has values outside the "
            f"{target} range; PointCloud2 has no 64-bit integer datatype")
    raise CloudFormatError(f"attribute {name!r} has dtype {values.dtype}, "
                           f"which no PointField datatype can hold")


def _layout(columns):
    """Return (offsets, point_step, has_gaps) for (name, dtype, count)."""
    offsets = []
    offset = 0
    align = 1
    for _, dtype, count in columns:
        size = dtype.itemsize
        align = max(align, size)
        offset = -(-offset // size) * size
        offsets.append(offset)
        offset += size * count
    point_step = -(-offset // align) * align
    packed = sum(d.itemsize * c for _, d, c in columns)
    return offsets, point_step, packed != point_step


def to_pointcloud2(cloud: Cloud, message_class, *, with_covariance=True,
                   dtype=np.float32, covariance_dtype=None,
                   covariance_layout: str = "fields", attributes=True,
                   typestore=None):
    """
    Build a PointCloud2 message of ``message_class`` from a Cloud.

    The message is unorganized (height 1), dense and in native byte order;
    ``from_pointcloud2`` reads it back to the same points, covariances and
    attributes (exactly for float64, to float32 rounding for float32).

    :param cloud: the Cloud to write.
    :param message_class: the PointCloud2 class to build: rclpy's
        ``sensor_msgs.msg.PointCloud2`` or a rosbags typestore class.
    :param with_covariance: write the covariances (when the cloud has them).
    :param dtype: np.float32 (default) or np.float64 for x, y, z.
    :param covariance_dtype: the same for the covariance; default ``dtype``.
        Rounding to float32 can make a (nearly) singular covariance
        indefinite: that raises CloudFormatError, use np.float64 then.
    :param covariance_layout: ``"fields"`` (cov_xx cov_xy cov_xz cov_yy
        cov_yz cov_zz), ``"count6"`` or ``"count9"`` (one ``covariance``
        field holding the upper triangle or the row-major matrix).
    :param attributes: True for all attributes, False for none, or an
        iterable of attribute names.
    :param typestore: the rosbags typestore the class comes from; needed
        only if its Header, Time and PointField cannot be found otherwise.
    :returns: the message.
    :raises CloudFormatError: the cloud cannot be written as asked.
    """
    if not isinstance(cloud, Cloud):
        raise TypeError(f"cloud must be a Cloud, got {type(cloud).__name__}")
    if not isinstance(message_class, type):
        raise TypeError(f"message_class must be a message class, got "
                        f"{message_class!r}")
    xyz_dtype = _float_dtype(dtype, "dtype")
    cov_dtype = _float_dtype(xyz_dtype if covariance_dtype is None
                             else covariance_dtype, "covariance_dtype")
    if covariance_layout not in COVARIANCE_LAYOUTS:
        raise CloudFormatError(f"covariance_layout must be one of "
                               f"{COVARIANCE_LAYOUTS}, got "
                               f"{covariance_layout!r}")
    n = len(cloud)
    points = cloud.points
    cov = cloud.covariances if with_covariance else None
    columns = [(c, xyz_dtype, 1) for c in XYZ]
    if cov is not None:
        if covariance_layout == "fields":
            columns += [(c, cov_dtype, 1) for c in COV_FIELDS]
        else:
            columns.append((COVARIANCE_FIELD, cov_dtype,
                            int(covariance_layout[-1])))
    if attributes is True:
        names = list(cloud.attributes)
    elif not attributes:
        names = []
    else:
        names = list(attributes)
    reserved = set(XYZ) | set(COV_FIELDS) | {COVARIANCE_FIELD}
    extra = {}
    for name in names:
        if name not in cloud.attributes:
            raise CloudFormatError(f"the cloud has no attribute {name!r}")
        if name in reserved or not isinstance(name, str) or not name:
            raise CloudFormatError(f"attribute name {name!r} cannot be a "
                                   f"PointCloud2 field name here")
        values, count = _attribute_column(name, cloud.attributes[name])
        extra[name] = values
        columns.append((name, values.dtype.newbyteorder("="), count))
    offsets, point_step, gaps = _layout(columns)
    if point_step * n > UINT32_MAX:
        raise CloudFormatError(f"{n} points of {point_step} bytes do not fit "
                               f"one PointCloud2 (row_step is a uint32)")
    sec, nanosec = _stamp_parts(cloud.stamp)
    classes = (member_class(message_class, "header", typestore),
               member_class(message_class, "fields", typestore))
    classes += (member_class(classes[0], "stamp", typestore),)
    if xyz_dtype == np.float32:
        _check_fits_float32(points, "points")
    if cov is not None and cov_dtype == np.float32:
        _check_fits_float32(cov, "covariances")
    native = "<" if sys.byteorder == "little" else ">"
    record = np.dtype({
        "names": [c[0] for c in columns],
        "formats": [d.newbyteorder(native) if c == 1
                    else (d.newbyteorder(native), (c,))
                    for _, d, c in columns],
        "offsets": offsets, "itemsize": point_step})
    # Fill the buffer the message will own: a uint8 array for rosbags; an
    # array.array for rclpy, given to the data setter (the constructor
    # would copy it twice; the setter keeps it as is when
    # ROS_PYTHON_CHECK_FIELDS=1 and makes one memcpy copy otherwise).
    rclpy_flavour = hasattr(message_class, "get_fields_and_field_types")
    if rclpy_flavour:
        data = array.array("B", [0]) * (point_step * n)
        table = np.frombuffer(data, dtype=record)
    else:
        data = (np.zeros if gaps else np.empty)(point_step * n, np.uint8)
        table = data.view(record)
    _fill(table, points, cov, covariance_layout)
    for name, values in extra.items():
        table[name] = values
    del table                                  # release the buffer export
    header_class, field_class, time_class = classes
    header = header_class(stamp=time_class(sec=sec, nanosec=nanosec),
                          frame_id=cloud.frame_id)
    members = dict(
        header=header, height=1, width=n,
        fields=[field_class(name=c[0], offset=off,
                            datatype=DATATYPE_OF[c[1].newbyteorder("<")],
                            count=c[2])
                for c, off in zip(columns, offsets)],
        is_bigendian=native == ">", point_step=point_step,
        row_step=point_step * n, is_dense=True)
    if rclpy_flavour:           # the constructor would copy data
        msg = message_class(**members)
        msg.data = data
        return msg
    return message_class(data=data, **members)


def _stamp_parts(stamp) -> Tuple[int, int]:
    stamp = 0 if stamp is None else int(stamp)
    sec, nanosec = divmod(stamp, 10 ** 9)
    if not -2 ** 31 <= sec < 2 ** 31:
        raise CloudFormatError(f"stamp {stamp} ns is outside the int32 "
                               f"seconds of builtin_interfaces/Time")
    return sec, nanosec


def _check_fits_float32(values: np.ndarray, what: str) -> None:
    limit = float(np.finfo(np.float32).max)
    if values.size and np.abs(values).max() > limit:
        raise CloudFormatError(f"{what} exceed the float32 range ({limit:.3g})"
                               f"; write them as np.float64")


def _fill(table, points, cov, layout: str) -> None:
    """Copy points and covariances into ``table`` block by block."""
    n = len(points)
    for start in range(0, n, BLOCK):
        stop = min(n, start + BLOCK)
        block = table[start:stop]
        for k, c in enumerate(XYZ):
            block[c] = points[start:stop, k]
        if cov is None:
            continue
        part = cov[start:stop]
        if layout == "count9":
            block[COVARIANCE_FIELD] = part.reshape(-1, 9)
        else:
            for k, (i, j) in enumerate(UPPER):
                if layout == "count6":
                    block[COVARIANCE_FIELD][:, k] = part[:, i, j]
                else:
                    block[COV_FIELDS[k]] = part[:, i, j]
