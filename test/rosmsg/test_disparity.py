"""
DisparityImage + CameraInfo -> PointCloud2 with covariances (rosmsg/disparity.py).

A disparity image rendered from known points gives those points back (to
float32 rounding of the disparity) with the rectified-stereo covariance;
invalid, out-of-window and too-far pixels are dropped and counted.
"""

import numpy as np
import pytest

from lie_registration.clouds import covariance
from lie_registration.rosmsg.disparity import (DisparityConfig,
                                               disparity_array,
                                               disparity_to_cloud)
from lie_registration.rosmsg.pointfields import CloudFormatError

W, H, F, B, CX, CY = 160, 120, 200.0, 0.12, 80.5, 60.5

stereo_msgs = pytest.importorskip("stereo_msgs.msg")
sensor_msgs = pytest.importorskip("sensor_msgs.msg")


def render(depth_of, pose=np.eye(4)):
    """Return a disparity array of the scene ``depth_of(u, v, pose)``."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    z = depth_of(u, v, pose)
    return np.where(np.isfinite(z), F * B / z, np.nan).astype(np.float32)


def wall(u, v, pose):
    """Depth of a tilted wall 3-6 m ahead, seen from ``pose``."""
    return 3.0 + 3.0 * (u / W) + 0.5 * np.sin(v / 9.0)


def messages_for(disp, stamp_ns=5 * 10 ** 9, frame="left_optical",
                 bigendian=False, pad=0):
    """Return (DisparityImage, CameraInfo) rclpy messages for an array."""
    msg = stereo_msgs.DisparityImage()
    msg.header.frame_id = frame
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10 ** 9)
    img = msg.image
    img.height, img.width, img.encoding = H, W, "32FC1"
    img.is_bigendian = bigendian
    rows = disp.astype(">f4" if bigendian else "<f4").view(np.uint8)
    rows = np.hstack([rows, np.zeros((H, pad), np.uint8)])
    img.step = 4 * W + pad
    img.data = rows.tobytes()
    msg.f, msg.t = F, B
    msg.min_disparity, msg.max_disparity = 0.5, 200.0
    info = sensor_msgs.CameraInfo()
    info.height, info.width = H, W
    info.p = [F, 0.0, CX, 0.0, 0.0, F, CY, 0.0, 0.0, 0.0, 1.0, 0.0]
    return msg, info


@pytest.mark.parametrize("bigendian, pad", [(False, 0), (True, 12)])
def test_points_and_covariances_come_back(bigendian, pad):
    """Noise-free disparity: exact points, rectified-stereo covariances."""
    disp = render(wall)
    disp[10, 20] = np.nan                   # invalid pixels
    disp[11, 20] = -1.0
    msg, info = messages_for(disp, bigendian=bigendian, pad=pad)
    cloud, dropped = disparity_to_cloud(msg, info)
    assert dropped == 2 and len(cloud) == W * H - 2
    assert cloud.frame_id == "left_optical" and cloud.stamp == 5 * 10 ** 9
    v, u = np.mgrid[0:H, 0:W].astype(float)
    keep = np.isfinite(disp) & (disp > 0)
    z = wall(u, v, None)[keep]
    truth = np.column_stack([(u[keep] - CX) * z / F, (v[keep] - CY) * z / F,
                             z])
    np.testing.assert_allclose(cloud.points, truth, rtol=2e-7, atol=1e-9)
    expected = covariance.rectified_stereo(cloud.points, B, F, 0.25, 0.5)
    np.testing.assert_allclose(cloud.covariances, expected, rtol=1e-12)
    # The depth variance grows as Z^4: sigma_Z = Z^2 sigma_d / (f b).
    k = np.argmax(cloud.points[:, 2])
    zmax = cloud.points[k, 2]
    assert np.sqrt(cloud.covariances[k, 2, 2]) == pytest.approx(
        zmax ** 2 * 0.25 / (F * B))


def test_window_range_stride_and_first_order_limit():
    """valid_window, min/max disparity, stride and far pixels are honoured."""
    disp = render(wall)
    msg, info = messages_for(disp)
    msg.valid_window.x_offset, msg.valid_window.width = 10, 100
    msg.valid_window.y_offset, msg.valid_window.height = 5, 50
    cloud, dropped = disparity_to_cloud(msg, info,
                                        DisparityConfig(stride=2))
    assert len(cloud) + dropped == (H // 2) * (W // 2)
    assert len(cloud) == 50 * 25           # even u in 10..109, v in 6..54
    cfg = DisparityConfig(max_relative_error=0.05)       # d >= 5 px only
    cloud, dropped = disparity_to_cloud(messages_for(disp)[0], info, cfg)
    assert cloud.points[:, 2].max() <= F * B / 5.0 + 1e-9
    assert dropped == int(np.count_nonzero(disp < 5.0))


@pytest.mark.parametrize("change, text", [
    (lambda m, i: setattr(m.image, "encoding", "16UC1"), "32FC1"),
    (lambda m, i: setattr(m.image, "step", 8), "step"),
    (lambda m, i: setattr(m.image, "data", b"\0" * 10), "bytes"),
    (lambda m, i: setattr(m, "t", 0.0), "positive"),
    (lambda m, i: setattr(i, "p", [0.0] * 12), "focal"),
])
def test_malformed_messages_raise_with_the_reason(change, text):
    """Each malformed message names its problem (a ValueError)."""
    msg, info = messages_for(render(wall))
    change(msg, info)
    with pytest.raises(CloudFormatError, match=text):
        disparity_to_cloud(msg, info)
    assert issubclass(CloudFormatError, ValueError)


def test_disparity_array_reads_padded_rows():
    """Row padding (step > 4 width) is skipped."""
    disp = render(wall)
    msg, _ = messages_for(disp, pad=8)
    np.testing.assert_array_equal(disparity_array(msg.image), disp)
