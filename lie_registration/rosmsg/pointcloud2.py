"""
Convert sensor_msgs/PointCloud2 messages to and from ``Cloud``.

The functions are duck-typed: they read any object with the PointCloud2
members (header.frame_id, header.stamp.sec/nanosec, height, width, fields,
is_bigendian, point_step, row_step, data), so an rclpy message and a rosbags
message (``get_typestore(Stores.ROS2_JAZZY).types[...]``) both work, and
this module imports neither rclpy nor any message package.

Reading (``from_pointcloud2``)
    The field table becomes one numpy structured dtype (names, offsets,
    formats in the message's byte order, itemsize = point_step) and the data
    buffer is viewed through it without a copy, as a (height, width) array
    with strides (row_step, point_step); row padding and padding inside a
    point are skipped by the strides.  Then, column by column (in blocks of
    8192 points, so that a block's bytes stay in cache while its columns
    are copied; no Python loop runs per point):

    * x, y, z (any numeric datatype, count 1) -> ``Cloud.points`` (N, 3)
      float64, organized clouds flattened row by row (N = height * width);
    * ``cov_xx cov_xy cov_xz cov_yy cov_yz cov_zz`` (count 1 each), or one
      field ``covariance`` with count 6 (the same order) or 9 (row-major),
      float32 or float64 -> ``Cloud.covariances`` (N, 3, 3) float64, or
      None when the message has no covariance fields;
    * every other field -> ``Cloud.attributes[name]``, a copy in native byte
      order with the field's dtype, shape (N,) for count 1, (N, count) else;
    * header.frame_id -> ``frame_id``; header.stamp -> ``stamp`` as integer
      nanoseconds sec * 10**9 + nanosec.

    Points with a NaN or infinite coordinate or covariance entry are
    dropped (their attributes too); ``return_dropped=True`` says how many.
    Covariances must be symmetric positive semi-definite (the check of
    estimation.checks.check_covariances).  A message that cannot be read in this
    way raises ``CloudFormatError`` naming the field, size or point at fault.

Writing (``to_pointcloud2``)
    The reverse, as an unorganized cloud (height 1) in native byte order:
    x y z, then the covariance (six ``cov_*`` fields by default), then the
    attributes, each field at an offset aligned to its size.  The message,
    its PointField list and its Header and Time are built from the classes
    that belong to ``message_class``: for rclpy from the packages its member
    types name (std_msgs, builtin_interfaces, sensor_msgs); for rosbags from
    the dataclass annotations, resolved in the module that defines the class
    or in ``typestore`` when one is given.  rclpy messages get their data as
    an ``array.array('B')``, rosbags messages as a uint8 numpy array.
"""

import array
import sys
from typing import Tuple

import numpy as np

from lie_registration.clouds.cloud import (COV_FIELDS, COVARIANCE_KINDS, Cloud,
                                           CloudError)
from lie_registration.estimation.checks import check_covariances
from lie_registration.rosmsg.msgtypes import member_class
from lie_registration.rosmsg.pointfields import (BLOCK, CloudFormatError,
                                                 COVARIANCE_FIELD,
                                                 COVARIANCE_LAYOUTS,
                                                 covariance_source,
                                                 DATATYPE_OF, integer, member,
                                                 pointcloud2_array,
                                                 pointcloud2_dtype,
                                                 split_index, UINT32_MAX, UPPER,
                                                 XYZ)

# ---------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------


def _read_arrays(msg):
    """
    Decode the points, covariances and attributes of a message.

    Return (points, covariances or None, attributes, keep, table shape);
    ``keep`` is None when every point is finite, else the boolean mask of
    finite points (not applied yet).  No validation beyond the layout.
    """
    table = pointcloud2_array(msg)
    with np.errstate(all="ignore"):          # signalling NaNs in casts
        return _decode(table)


def _blocks(table: np.ndarray):
    """
    Yield (start, stop, block): views of consecutive points of ``table``.

    Blocks of about BLOCK points keep the message bytes and the output
    rows of one block in cache while each column is copied.  ``block`` has
    shape (stop - start,) or (rows, width) (organized, padded rows).
    """
    height, width = table.shape
    if height <= 1 or table.strides[0] == width * table.strides[1]:
        flat = table.reshape(-1)                  # a view in these cases
        for start in range(0, flat.size, BLOCK):
            stop = min(start + BLOCK, flat.size)
            yield start, stop, flat[start:stop]
        return
    rows = max(1, BLOCK // max(width, 1))
    for r0 in range(0, height, rows):
        block = table[r0:r0 + rows]
        yield r0 * width, (r0 + len(block)) * width, block


def _decode(table: np.ndarray):
    names = table.dtype.names or ()
    shape = table.shape
    n = table.size
    if not names and n == 0:
        return np.zeros((0, 3)), None, {}, None, shape
    missing = [c for c in XYZ if c not in names]
    if missing:
        raise CloudFormatError(f"the message has no field "
                               f"{' or '.join(map(repr, missing))} (fields: "
                               f"{', '.join(names) or 'none'})")
    for c in XYZ:
        if table.dtype.fields[c][0].shape:
            raise CloudFormatError(f"field {c!r} has count "
                                   f"{table.dtype.fields[c][0].shape[0]}, "
                                   f"expected 1")
    source = covariance_source(table.dtype)
    points = np.empty((n, 3))
    cov = None if source is None else np.empty((n, 3, 3))
    for start, stop, block in _blocks(table):
        grid = points[start:stop].reshape(block.shape + (3,))
        for k, c in enumerate(XYZ):
            grid[..., k] = block[c]
        if cov is None:
            continue
        cgrid = cov[start:stop].reshape(block.shape + (3, 3))
        if source == "count9":
            cgrid.reshape(block.shape + (9,))[...] = block[COVARIANCE_FIELD]
            continue
        for k, (i, j) in enumerate(UPPER):
            column = (block[COV_FIELDS[k]] if source == "fields"
                      else block[COVARIANCE_FIELD][..., k])
            cgrid[..., i, j] = column
            if i != j:
                cgrid[..., j, i] = column
    skip = set(XYZ) | set(COV_FIELDS) | {COVARIANCE_FIELD}
    attributes = {}
    for name in names:
        if name in skip:
            continue
        column = table[name]
        native = column.dtype.newbyteorder("=")
        attributes[name] = np.array(column, dtype=native, order="C").reshape(
            (n,) + column.shape[2:])
    keep = None
    if not (np.isfinite(points).all()
            and (cov is None or np.isfinite(cov).all())):
        keep = np.isfinite(points).all(axis=1)
        if cov is not None:
            keep &= np.isfinite(cov.reshape(n, 9)).all(axis=1)
    return points, cov, attributes, keep, shape


def _header(msg) -> Tuple[str, int]:
    frame_id = member(msg, "header.frame_id")
    if not isinstance(frame_id, str):
        raise CloudFormatError(f"header.frame_id must be a string, got "
                               f"{frame_id!r:.60}")
    sec = integer(member(msg, "header.stamp.sec"), "header.stamp.sec",
                  maximum=None, minimum=None)
    nanosec = integer(member(msg, "header.stamp.nanosec"),
                      "header.stamp.nanosec")
    return frame_id, sec * 10 ** 9 + nanosec


def _covariance_error(err, cov, keep, shape) -> CloudFormatError:
    """Name the point of the message whose covariance failed the check."""
    if cov is None:                                # pragma: no cover
        return CloudFormatError(str(err))
    full = cov
    if keep is not None:                           # index the message's points
        full = np.zeros((len(keep), 3, 3))
        full[keep] = cov
    try:
        with np.errstate(all="ignore"):
            check_covariances(full, "point covariance",
                              error=CloudFormatError)
    except CloudFormatError as found:
        text = str(found)
        index, _ = split_index(text, "point covariance")
        if index is not None and shape[0] > 1:
            text += f" (row {index // shape[1]}, column {index % shape[1]})"
        return CloudFormatError(text)
    return CloudFormatError(str(err))              # pragma: no cover


def from_pointcloud2(msg, *, covariance_kind: str = "absolute",
                     return_dropped: bool = False):
    """
    Read a PointCloud2 message (rclpy or rosbags) into a Cloud.

    See the module docstring for the mapping of fields.

    :param msg: any object with the sensor_msgs/PointCloud2 members.
    :param covariance_kind: ``"absolute"`` (m^2) or ``"normalized"``; how
        the covariance fields are to be understood.
    :param return_dropped: also return how many points were dropped for a
        NaN or infinite coordinate or covariance entry.
    :returns: the Cloud, or ``(cloud, n_dropped)``.
    :raises CloudFormatError: the message is malformed (the text says how),
        or a covariance is not symmetric positive semi-definite.
    """
    if covariance_kind not in COVARIANCE_KINDS:
        raise CloudError(f"covariance_kind must be one of "
                         f"{COVARIANCE_KINDS}, got {covariance_kind!r}")
    frame_id, stamp = _header(msg)
    points, cov, attributes, keep, shape = _read_arrays(msg)
    dropped = 0
    if keep is not None:
        dropped = int(len(keep) - np.count_nonzero(keep))
        points = points[keep]
        attributes = {k: v[keep] for k, v in attributes.items()}
    kept_cov = cov if keep is None or cov is None else cov[keep]
    if kept_cov is not None:
        try:
            with np.errstate(all="ignore"):
                check_covariances(kept_cov, "point covariance",
                                  error=CloudFormatError)
        except CloudFormatError as err:
            raise _covariance_error(err, kept_cov, keep, shape) from None
        if covariance_source(pointcloud2_dtype(msg)) == "count9":
            kept_cov = 0.5 * (kept_cov + kept_cov.transpose(0, 2, 1))
    # Decoded, finite, checked: no second validation pass in Cloud.
    cloud = Cloud.trusted(points, kept_cov, frame_id=frame_id, stamp=stamp,
                          covariance_kind=covariance_kind,
                          attributes=attributes)
    return (cloud, dropped) if return_dropped else cloud


# ---------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------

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


__all__ = ["CloudFormatError", "from_pointcloud2", "to_pointcloud2",
           "pointcloud2_dtype", "pointcloud2_array", "COVARIANCE_LAYOUTS"]
