"""
stereo_msgs/DisparityImage + sensor_msgs/CameraInfo -> a Cloud with covariances.

What ``disparity_node`` (ros/disparity_node.py) does with each disparity
image, without rclpy (either message flavour).  stereo_image_proc
publishes clouds without covariances; this gives every point the
first-order covariance of the rectified-stereo model
(clouds/covariance.rectified_stereo, N&K's stereo noise in its rectified
form) so a stereo rig feeds registration_node directly.

Geometry: the disparity image is 32FC1 (either endianness, any row step),
in the left rectified camera; the left CameraInfo's projection matrix P
gives the principal point (cx, cy) and focal lengths (fx, fy) (K if P is
zero), the DisparityImage its own focal length ``f`` and baseline ``t``::

    Z = f t / d,   X = (u - cx) Z / fx,   Y = (v - cy) Z / fy

(OpenCV's zero-disparity rectification: both principal points equal).
Pixels are used where d is finite, inside ``valid_window`` (all of the
image when it is empty) and within ``[min_disparity, max_disparity]``.
The covariance is that of independent pixel noise ``sigma_px`` on (u, v)
and ``sigma_disparity`` on d; it is first-order, so pixels whose relative
disparity error ``sigma_disparity / d`` exceeds ``max_relative_error``
(far points, where Z = f t / d is skewed) are dropped and counted, as are
invalid pixels.  ``stride`` keeps every stride-th row and column.
"""

from typing import Tuple

import numpy as np
from pydantic import Field

from lie_registration.clouds import covariance
from lie_registration.clouds.cloud import Cloud
from lie_registration.registration.parameters import (Count, Number,
                                                      Parameters, unit)
from lie_registration.rosmsg.pointfields import _data_bytes, CloudFormatError
from lie_registration.rosmsg.sync import stamp_to_ns


class DisparityConfig(Parameters):
    """The disparity node's parameters (names without a section)."""

    sigma_disparity: Number = Field(
        0.25, ge=1e-6, le=100.0, json_schema_extra=unit("px"),
        description="disparity standard deviation (a block matcher's "
        "subpixel error)")
    sigma_px: Number = Field(
        0.5, ge=1e-6, le=100.0, json_schema_extra=unit("px"),
        description="image coordinate standard deviation")
    max_relative_error: Number = Field(
        0.1, ge=1e-4, le=1.0, description="pixels whose sigma_disparity / "
        "disparity exceeds this are dropped (the first-order covariance no "
        "longer holds)")
    stride: Count = Field(1, ge=1, le=64,
                          description="keep every stride-th row and column")


def _camera(info) -> Tuple[float, float, float, float]:
    """Return (fx, fy, cx, cy) of a CameraInfo (P, else K)."""
    p = np.asarray(info.p, dtype=float).reshape(-1)
    k = np.asarray(info.k, dtype=float).reshape(-1)
    if p.size == 12 and p[0] > 0 and p[5] > 0:
        return p[0], p[5], p[2], p[6]
    if k.size == 9 and k[0] > 0 and k[4] > 0:
        return k[0], k[4], k[2], k[5]
    raise CloudFormatError("camera_info has neither P nor K with positive "
                           "focal lengths")


def disparity_array(image) -> np.ndarray:
    """Return a sensor_msgs/Image of encoding 32FC1 as (height, width)."""
    if image.encoding.lower() != "32fc1":
        raise CloudFormatError(f"disparity image encoding must be 32FC1, got "
                               f"{image.encoding!r}")
    h, w, step = int(image.height), int(image.width), int(image.step)
    if step < 4 * w:
        raise CloudFormatError(f"disparity image step {step} is below "
                               f"4 * width = {4 * w}")
    raw = _data_bytes(image.data)
    if raw.size != step * h:
        raise CloudFormatError(f"disparity image data has {raw.size} bytes, "
                               f"step * height = {step * h}")
    dtype = np.dtype(">f4" if image.is_bigendian else "<f4")
    rows = raw.reshape(h, step)[:, :4 * w]
    return np.ascontiguousarray(rows).view(dtype).reshape(h, w).astype(
        np.float64)


def disparity_to_cloud(msg, camera_info, config: DisparityConfig = None
                       ) -> Tuple[Cloud, int]:
    """
    Return (cloud, dropped): the 3-D points of a DisparityImage.

    The cloud has the disparity's frame and stamp and absolute covariances
    (m^2); ``dropped`` counts the pixels (of the strided grid) that gave
    no point.  Raises CloudFormatError for a malformed message.
    """
    cfg = config or DisparityConfig()
    f, base = float(msg.f), float(msg.t)
    if not (f > 0 and np.isfinite(f)) or not (base > 0 and np.isfinite(base)):
        raise CloudFormatError(f"disparity f and t must be positive, got "
                               f"f={f!r} t={base!r}")
    fx, fy, cx, cy = _camera(camera_info)
    d = disparity_array(msg.image)
    h, w = d.shape
    roi = msg.valid_window
    x0, y0 = int(roi.x_offset), int(roi.y_offset)
    rw, rh = int(roi.width), int(roi.height)
    if rw == 0 or rh == 0:
        x0, y0, rw, rh = 0, 0, w, h
    v, u = np.mgrid[0:h:cfg.stride, 0:w:cfg.stride]
    dd = d[v, u]
    lo, hi = float(msg.min_disparity), float(msg.max_disparity)
    ok = np.isfinite(dd) & (dd > 0)
    if hi > lo:
        ok &= (dd >= lo) & (dd <= hi)
    ok &= (u >= x0) & (u < x0 + rw) & (v >= y0) & (v < y0 + rh)
    with np.errstate(divide="ignore", invalid="ignore"):
        ok &= cfg.sigma_disparity / dd <= cfg.max_relative_error
    dropped = int(ok.size - np.count_nonzero(ok))
    dd, u, v = dd[ok], u[ok].astype(float), v[ok].astype(float)
    z = f * base / dd
    pts = np.column_stack([(u - cx) * z / fx, (v - cy) * z / fy, z])
    cov = covariance.rectified_stereo(pts, base, f, cfg.sigma_disparity,
                                      cfg.sigma_px) if len(pts) else None
    cloud = Cloud(pts, cov, frame_id=msg.header.frame_id,
                  stamp=stamp_to_ns(msg.header.stamp))
    return cloud, dropped
