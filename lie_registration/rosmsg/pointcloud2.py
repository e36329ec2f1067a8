"""
Read sensor_msgs/PointCloud2 messages into ``Cloud``.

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

Writing is rosmsg/pointcloud2_write.py.
"""

from typing import Tuple

import numpy as np

from lie_registration.clouds.cloud import (COV_FIELDS, COVARIANCE_KINDS, Cloud,
                                           CloudError)
from lie_registration.estimation.checks import check_covariances
from lie_registration.rosmsg.pointfields import (BLOCK, CloudFormatError,
                                                 COVARIANCE_FIELD,
                                                 covariance_source, integer,
                                                 member, pointcloud2_array,
                                                 pointcloud2_dtype,
                                                 split_index, UPPER, XYZ)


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
