"""
Deskewing (registration/deskew.py) and motions within a frame (motion.py).

Time fields in every unit and origin the drivers use, the SE(3) motion at
a fraction of a frame (identities), deskewing against points moved by a
known constant velocity (exact), the kernel against its numpy twin, and
the simulator's truth: a distorted sweep deskewed with the true motion is
the sweep taken from one pose, up to the motion's change within it.
"""

import numpy as np
import pytest

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration import deskew, motion
from lie_registration.registration import map_kernels as kernels

STAMP = 1_700_000_000_123_456_789


def _cloud(**fields):
    n = len(next(iter(fields.values())))
    return Cloud(np.zeros((n, 3)), attributes=fields, stamp=STAMP)


@pytest.mark.parametrize("field,values,expected", [
    # Ouster: t, uint32 ns from the stamp.
    ("t", np.array([0, 50_000_000, 99_000_000], np.uint32),
     [0.0, 0.05, 0.099]),
    # Velodyne (ROS 1 driver): time, float32 s before the stamp.
    ("time", np.array([-0.1, -0.05, 0.0], np.float32), [-0.1, -0.05, 0.0]),
    # Livox: offset_time, uint32 ns.
    ("offset_time", np.array([10, 20_000_010], np.uint32),
     [1e-8, 0.02000001]),
    # Hesai: timestamp, float64 s since the epoch.
    ("timestamp", np.array([1_700_000_000.0, 1_700_000_000.1]),
     [-0.123456789, -0.023456789]),
    # Absolute int64 ns.
    ("timestamp", np.array([STAMP - 10, STAMP + 5_000_000], np.int64),
     [-1e-8, 0.005]),
    # A float field in ns (its span is no sweep in seconds).
    ("t", np.array([0.0, 5e7, 9e7]), [0.0, 0.05, 0.09]),
])
def test_point_times_by_field_type_and_range(field, values, expected):
    times = deskew.point_times(_cloud(**{field: values}))
    np.testing.assert_allclose(times, expected, atol=5e-7)   # float64 s


def test_absolute_times_without_a_stamp_count_from_the_last_point():
    cloud = _cloud(timestamp=np.array([1_700_000_000.0, 1_700_000_000.1]))
    cloud.stamp = None
    np.testing.assert_allclose(deskew.point_times(cloud), [-0.1, 0.0],
                               atol=1e-6)


def test_no_time_field_and_bad_times():
    assert deskew.point_times(_cloud(intensity=np.ones(3))) is None
    with pytest.raises(deskew.TimeFieldError, match="non-finite"):
        deskew.point_times(_cloud(time=np.array([0.0, np.nan])))


def _motion():
    return SimilarityEstimate(rotation=so3.exp([0.01, -0.02, 0.08]),
                              translation=np.array([1.0, 0.1, 0.02]),
                              model="rigid")


def test_motion_over_a_fraction_of_a_frame():
    m = _motion()
    whole = motion.over(m, 0.1, 0.1)
    np.testing.assert_allclose(whole.matrix(), m.matrix(), atol=1e-12)
    np.testing.assert_allclose(motion.over(m, 0.0, 0.1).matrix(),
                               np.eye(4), atol=1e-15)
    a, b = motion.over(m, 0.03, 0.1), motion.over(m, 0.05, 0.1)
    np.testing.assert_allclose((a @ b).matrix(),
                               motion.over(m, 0.08, 0.1).matrix(),
                               atol=1e-12)
    back = motion.over(m, -0.04, 0.1) @ motion.over(m, 0.04, 0.1)
    np.testing.assert_allclose(back.matrix(), np.eye(4), atol=1e-12)
    w, v = motion.twist(m)
    np.testing.assert_allclose(motion.left_jacobian(w) @ v, m.translation,
                               atol=1e-14)


def test_deskew_undoes_a_constant_velocity_exactly():
    """Points seen at their own times, mapped back to the reference."""
    rng = np.random.default_rng(0)
    m = _motion()
    ref = rng.uniform(-30, 30, (500, 3))       # in the reference frame
    tau = rng.uniform(-0.05, 0.05, 500)
    # The sensor at tau is over(m, tau) from the reference: it sees
    # p_tau = over(m, tau)^-1 p_ref.
    seen = np.array([motion.over(m, t, 0.1).inverse().apply(p[None])[0]
                     for t, p in zip(tau, ref)])
    np.testing.assert_allclose(deskew.deskew(seen, tau, m, 0.1), ref,
                               atol=1e-9)


def test_deskew_kernel_matches_its_numpy_twin():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(2000, 3)) * 20
    a = rng.uniform(-0.5, 0.5, 2000)
    w, v = motion.twist(_motion())
    np.testing.assert_allclose(kernels.deskew(p, a, w, v),
                               deskew.deskew_numpy(p, a, w, v), atol=1e-12)
    # Below the small-angle threshold the first-order branch: the same
    # motion to second order.
    small = SimilarityEstimate(rotation=so3.exp([0, 0, 1e-8]),
                               translation=np.array([1.0, 0, 0]))
    np.testing.assert_allclose(
        deskew.deskew(p, a, small, 1.0),
        p + a[:, None] * np.array([1.0, 0, 0]), atol=1e-6)


def test_a_simulated_sweep_deskewed_with_its_motion():
    """The drive's truth: deskewing removes the skew but the sway."""
    from lie_registration.clouds import drive, lidar, streets
    town = streets.street_world(seed=0, blocks=(2, 1), moving_cars=0)
    dr = drive.Drive(town, lidar.vlp16(450), route="block", frames=3,
                     distortion=True, reference="middle")
    frame, before = dr.frame(2), dr.frame(1)
    cloud = frame.cloud
    world = np.einsum("nij,nj->ni", dr.trajectory.matrix(
        frame.cast_time)[:, :3, :3], cloud.points) + dr.trajectory.matrix(
        frame.cast_time)[:, :3, 3]
    ref = frame.pose
    truth = (world - ref[:3, 3]) @ ref[:3, :3]
    step = np.linalg.inv(before.pose) @ frame.pose
    m = SimilarityEstimate(rotation=step[:3, :3], translation=step[:3, 3])
    times = deskew.point_times(cloud)
    fixed = deskew.deskew(cloud.points, times, m, dr.sensor.period)
    raw_err = np.linalg.norm(cloud.points - truth, axis=1)
    err = np.linalg.norm(fixed - truth, axis=1)
    assert np.median(raw_err) > 0.1
    assert np.median(err) < 0.05 * np.median(raw_err)
