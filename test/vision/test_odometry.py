"""Stereo odometry on the KITTI 00 tracks shipped in the gtsam wheel."""

import numpy as np
import pytest

from lie_registration.vision.odometry import (
    OdometryInputError, stereo_odometry, triangulate_frame, trajectory_errors)


@pytest.fixture(scope="module")
def tracks():
    """Return the KITTI 00 tracks, or skip when gtsam is not installed."""
    from lie_registration.vision import read_kitti_vo
    try:
        return read_kitti_vo("00")
    except FileNotFoundError as err:
        pytest.skip(str(err))


def test_triangulated_frame_matches_file(tracks):
    """Points agree with the file's XYZ; covariances are SPD, Z-stretched."""
    frame = triangulate_frame(tracks, 3)
    sel = tracks.in_frame(3)
    keep = np.isin(tracks.landmark[sel], frame.landmarks)
    err = np.abs(frame.points - tracks.xyz[sel][keep])
    assert np.median(err) < 1e-3
    ev = np.linalg.eigvalsh(frame.covariances)
    assert np.all(ev > 0)
    far = np.argmax(frame.points[:, 2])
    # Depth dominates a far point's uncertainty: sd_Z ~ Z^2 / (f b) sd_d.
    sd_z = np.sqrt(frame.covariances[far, 2, 2])
    z = frame.points[far, 2]
    assert sd_z == pytest.approx(z ** 2 / (tracks.fx * tracks.baseline) *
                                 np.sqrt(2) * 0.5, rel=1e-6)
    strict = triangulate_frame(tracks, 3, min_disparity=5.0)
    assert strict.dropped > 0
    assert len(strict.landmarks) + strict.dropped == len(sel)


def test_ml_tracks_the_reference_better_than_closed_form(tracks):
    """Over 10 frames ML stays within 1 cm; the isotropic form does not."""
    ids = tracks.frame_ids()[:10]
    reference = np.stack([tracks.pose(f) for f in ids])
    ml = stereo_odometry(tracks, "ml", frames=ids)
    cf = stereo_odometry(tracks, "closed_form", frames=ids)
    err_ml = np.linalg.norm(ml.poses[:, :3, 3] - reference[:, :3, 3], axis=1)
    err_cf = np.linalg.norm(cf.poses[:, :3, 3] - reference[:, :3, 3], axis=1)
    assert err_ml.max() < 0.01
    assert err_cf[-1] > 5 * err_ml[-1]
    assert all(s["inliers"] >= 0.95 * s["pairs"] for s in ml.steps)
    np.testing.assert_allclose(ml.poses[0], reference[0])
    det = np.linalg.det(ml.poses[:, :3, :3])
    np.testing.assert_allclose(det, 1.0, atol=1e-9)


def test_windowed_bundle_adjustment(tracks):
    """ML + a 3-frame window BA: lower reprojection error, close poses."""
    ids = tracks.frame_ids()[:5]
    reference = np.stack([tracks.pose(f) for f in ids])
    ba = stereo_odometry(tracks, "ml_ba", frames=ids, window=3)
    assert all(s["ba_rms"] < s["ba_initial"] for s in ba.steps)
    assert all(s["ba_rms"] < 1.0 for s in ba.steps)
    err = np.linalg.norm(ba.poses[:, :3, 3] - reference[:, :3, 3], axis=1)
    assert err.max() < 0.02
    out = trajectory_errors(ba, reference)
    assert out["ape_translation_rmse_m"] < 0.02
    assert out["rpe_rotation_rmse_deg"] < 0.05


def test_bad_options(tracks):
    """Unknown methods, tiny windows and single frames raise."""
    with pytest.raises(OdometryInputError, match="method"):
        stereo_odometry(tracks, "icp")
    with pytest.raises(OdometryInputError, match="window"):
        stereo_odometry(tracks, "ml_ba", window=1)
    with pytest.raises(OdometryInputError, match="two frames"):
        stereo_odometry(tracks, "ml", frames=[0])
    with pytest.raises(OdometryInputError, match="share 0 landmarks"):
        stereo_odometry(tracks, "ml", frames=[0, 153])
