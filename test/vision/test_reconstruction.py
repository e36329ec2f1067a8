"""
Two-view reconstruction: pose, points, covariances against Monte Carlo.

The gauge is the paper's: camera 1 = world, |t| = 1.  Points are compared
with the truth divided by the true baseline length.
"""

import numpy as np
import pytest

from lie_registration.clouds.stereo import stereo
from lie_registration.estimation import so3
from lie_registration.vision.epipolar_covariance import (
    tangent_basis, transform_fundamental)
from lie_registration.vision.matches import EpipolarInputError
from lie_registration.vision.reconstruction import (
    essential_from_fundamental, pose_candidates, reconstruct_two_view)
from lie_registration.vision.simulate import project, two_view_scene
from lie_registration.vision.two_view_covariance import (
    essential_jacobian, point_pose_jacobian, pose_from_fundamental)

H = 1e-6


def _closest_pose(candidates, rot, t):
    return min(candidates, key=lambda c: np.linalg.norm(c[0] - rot)
               + np.linalg.norm(c[1] - t))


@pytest.mark.parametrize("angle,elevation", [(30.0, 5.0), (-15.0, 30.0),
                                             (60.0, 0.0)])
def test_noise_free_reconstruction_is_exact(rng, angle, elevation):
    """Pose and points up to the baseline length; every match kept."""
    scene = two_view_scene(rng, n=50, angle_deg=angle,
                           elevation_deg=elevation)
    base = np.linalg.norm(scene.translation)
    rec = reconstruct_two_view(scene.x1, scene.x2, scene.intrinsics,
                               sigma_px=1.0)
    assert rec.status == "ok", rec.reasons
    assert rec.valid.all() and len(rec.cloud) == 50
    np.testing.assert_allclose(rec.rotation, scene.rotation, atol=1e-9)
    np.testing.assert_allclose(rec.translation, scene.translation / base,
                               atol=1e-9)
    np.testing.assert_allclose(rec.cloud.points, scene.points / base,
                               atol=1e-8)
    assert rec.cloud.covariance_kind == "absolute"
    assert rec.cloud.frame_id == "camera1"
    np.testing.assert_array_equal(rec.cloud.attributes["match_index"],
                                  np.arange(50))
    # The pixel cameras reproduce the pixels.
    for cam, x in zip(rec.cameras, (scene.x1, scene.x2)):
        q = np.column_stack([rec.cloud.points, np.ones(50)]) @ cam.T
        np.testing.assert_allclose(q[:, :2] / q[:, 2:], x, atol=1e-7)
    np.testing.assert_allclose(
        rec.essential, so3.hat(rec.translation) @ rec.rotation, atol=1e-15)


def test_two_cameras_with_different_intrinsics(rng):
    """K2 differs from K1 (focal, principal point, skew)."""
    scene = two_view_scene(rng, n=40)
    k2 = np.array([[750.0, 0.5, 300.0], [0.0, 720.0, 260.0], [0, 0, 1.0]])
    base = np.linalg.norm(scene.translation)
    cam2 = k2 @ np.hstack([scene.rotation.T,
                           (-scene.rotation.T @ scene.translation)[:, None]])
    q = np.column_stack([scene.points, np.ones(40)]) @ cam2.T
    x2 = q[:, :2] / q[:, 2:]
    rec = reconstruct_two_view(scene.x1, x2, scene.intrinsics, k2)
    np.testing.assert_allclose(rec.cloud.points, scene.points / base,
                               atol=1e-8)


def test_cheirality_picks_one_of_four_and_drops_points_behind(rng):
    """Each candidate factors E; matches behind a camera are left out."""
    scene = two_view_scene(rng, n=40)
    ess = essential_from_fundamental(scene.fundamental, scene.intrinsics,
                                     scene.intrinsics)
    cands = pose_candidates(ess)
    assert len(cands) == 4
    for rot, t in cands:
        assert np.linalg.det(rot) == pytest.approx(1.0)
        prod = so3.hat(t) @ rot
        assert abs(abs(np.sum(prod * ess)) - 2.0) < 1e-9   # = +-E
    # Two matches of points behind camera 1 (they satisfy the epipolar
    # constraint, but no point in front of both cameras explains them).
    x1, x2 = scene.x1.copy(), scene.x2.copy()
    behind = scene.points[:2] * [1.0, 1.0, -1.0]
    cams = scene.cameras()
    x1[:2] = project(cams[0], behind)
    x2[:2] = project(cams[1], behind)
    rec = reconstruct_two_view(x1, x2, scene.intrinsics, sigma_px=1.0)
    assert not rec.valid[:2].any() and rec.valid[2:].all()
    assert len(rec.cloud) == 38


def test_pose_jacobian_matches_central_differences(rng):
    """L = d theta / dF through E = K1^T F K2 and its factorization."""
    scene = two_view_scene(rng, n=40)
    # A well-scaled image frame (F's entries alike): x_n = T x, K_n = T K.
    tmat = np.array([[1 / 600, 0, -0.5], [0, 1 / 600, -0.4], [0, 0, 1.0]])
    k = tmat @ scene.intrinsics
    rot = scene.rotation
    t = scene.translation / np.linalg.norm(scene.translation)
    fmat = transform_fundamental(scene.fundamental, tmat, tmat)[0]
    lmap = pose_from_fundamental(fmat, k, k, rot, t)
    _, basis = essential_jacobian(rot, t)
    tangent = tangent_basis(fmat)
    for k_dir in range(7):
        d = tangent[:, k_dir].reshape(3, 3)
        thetas = []
        for sign in (1.0, -1.0):
            ess = essential_from_fundamental(fmat + sign * H * d, k, k)
            r2, t2 = _closest_pose(pose_candidates(ess), rot, t)
            thetas.append(np.concatenate([so3.log(r2 @ rot.T),
                                          basis.T @ (t2 - t)]))
        num = (thetas[0] - thetas[1]) / (2 * H)
        np.testing.assert_allclose(lmap @ tangent[:, k_dir], num,
                                   atol=1e-5 * (1 + np.abs(num).max()))


def test_point_pose_jacobian_matches_central_differences(rng):
    """Q = d r / d theta of the optimal triangulation (noise-free points)."""
    from lie_registration.clouds.stereo import camera_matrix, triangulate

    scene = two_view_scene(rng, n=10)
    k = scene.intrinsics
    base = np.linalg.norm(scene.translation)
    rot, t = scene.rotation, scene.translation / base
    pts = scene.points / base
    q = point_pose_jacobian(pts, rot, t, k, k)
    _, basis = essential_jacobian(rot, t)
    cam1 = camera_matrix(np.eye(3), np.zeros(3), k)
    for j in range(5):
        out = []
        for sign in (1.0, -1.0):
            step = np.zeros(5)
            step[j] = sign * H
            r2 = so3.exp(step[:3]) @ rot
            t2 = t + basis @ step[3:]
            out.append(triangulate(cam1, camera_matrix(r2, t2, k),
                                   scene.x1, scene.x2))
        num = (out[0] - out[1]) / (2 * H)
        np.testing.assert_allclose(q[:, :, j], num, rtol=1e-5, atol=1e-6)


def test_covariances_match_the_monte_carlo_spread(rng):
    """With the pose's share, d^2 of the point errors is chi-square(3)."""
    scene = two_view_scene(np.random.default_rng(4), n=30, depth=6.0,
                           angle_deg=20.0)
    base = np.linalg.norm(scene.translation)
    errs, covs = [], []
    for _ in range(150):
        y1, y2 = scene.noisy(rng, 1.0)
        rec = reconstruct_two_view(y1, y2, scene.intrinsics, sigma_px=1.0)
        assert len(rec.cloud) == 30
        errs.append(rec.cloud.points - scene.points / base)
        covs.append(rec.cloud.covariances)
    errs = np.array(errs)
    mean_cov = np.mean(covs, axis=0)
    d2 = np.einsum("kni,nij,knj->kn", errs, np.linalg.inv(mean_cov), errs)
    assert d2.mean() / 3 == pytest.approx(1.0, abs=0.1)
    # Appendix A alone (the cameras taken as known) is far too small here.
    cams = scene.cameras()
    v_a = stereo(scene.points, *cams, sigma_px=1.0) / base ** 2
    d2_a = np.einsum("kni,nij,knj->kn", errs, np.linalg.inv(v_a), errs)
    assert d2_a.mean() / 3 > 2.0


def test_without_pose_uncertainty_the_covariance_is_appendix_a(rng):
    """pose_uncertainty=False gives stereo() at the estimated cameras."""
    scene = two_view_scene(rng, n=30)
    y1, y2 = scene.noisy(rng, 1.0)
    rec = reconstruct_two_view(y1, y2, scene.intrinsics, sigma_px=0.7,
                               pose_uncertainty=False, f0=600.0)
    f0 = np.diag([1 / 600.0, 1 / 600.0, 1.0])
    ref = stereo(rec.cloud.points, f0 @ rec.cameras[0], f0 @ rec.cameras[1],
                 sigma_px=0.7)
    np.testing.assert_allclose(rec.cloud.covariances, ref, rtol=1e-9)
    full = reconstruct_two_view(y1, y2, scene.intrinsics, sigma_px=0.7)
    assert np.all(np.trace(full.cloud.covariances, axis1=1, axis2=2)
                  > np.trace(rec.cloud.covariances, axis1=1, axis2=2))
    default = reconstruct_two_view(y1, y2, scene.intrinsics)
    assert default.sigma_px == pytest.approx(default.fundamental.noise_level)


def test_pure_rotation_is_suspect(rng):
    """No baseline: F undetermined, the reconstruction says so."""
    scene = two_view_scene(rng, n=40)
    k = scene.intrinsics
    h = np.column_stack([scene.x2, np.ones(40)]) @ (
        k @ scene.rotation @ np.linalg.inv(k)).T
    x1 = h[:, :2] / h[:, 2:] + rng.normal(size=(40, 2))
    rec = reconstruct_two_view(x1, scene.x2 + rng.normal(size=(40, 2)), k)
    assert rec.status in ("suspect", "failed") and rec.reasons


def test_bad_input(rng):
    """Intrinsics, sigma and a mismatched F are checked."""
    scene = two_view_scene(rng, n=20)
    with pytest.raises(EpipolarInputError, match="intrinsics"):
        reconstruct_two_view(scene.x1, scene.x2, np.eye(2))
    with pytest.raises(EpipolarInputError, match="intrinsics2"):
        reconstruct_two_view(scene.x1, scene.x2, scene.intrinsics,
                             -scene.intrinsics)
    with pytest.raises(EpipolarInputError, match="sigma_px"):
        reconstruct_two_view(scene.x1, scene.x2, scene.intrinsics,
                             sigma_px=-1.0)
    other = reconstruct_two_view(scene.x1[:10], scene.x2[:10],
                                 scene.intrinsics).fundamental
    with pytest.raises(EpipolarInputError, match="fitted to 10 matches"):
        reconstruct_two_view(scene.x1, scene.x2, scene.intrinsics,
                             fundamental=other)
    doc = reconstruct_two_view(scene.x1, scene.x2, scene.intrinsics,
                               sigma_px=1.0).to_dict()
    assert doc["status"] == "ok" and doc["num_points"] == 20


def test_registration_covariance_holds_the_common_pose_error(rng):
    """Two-view cloud -> metric target: the scale error against its sd."""
    from lie_registration import estimate_similarity
    from lie_registration.vision.simulate import measured_in_map

    scene = two_view_scene(np.random.default_rng(5), n=60, depth=6.0,
                           angle_deg=20.0)
    base = np.linalg.norm(scene.translation)
    z_full, z_own = [], []
    for _ in range(100):
        y1, y2 = scene.noisy(rng, 1.0)
        rec = reconstruct_two_view(y1, y2, scene.intrinsics, sigma_px=1.0)
        target, tcov, _, _ = measured_in_map(scene, rng)
        rows = rec.cloud.attributes["match_index"]
        est = estimate_similarity(rec.cloud.points, target[rows],
                                  rec.cloud.covariances, tcov[rows],
                                  absolute_covariance=True)
        full = rec.registration_covariance(est, rec.cloud.covariances,
                                           tcov[rows])
        err = est.scale - base
        z_full.append(err ** 2 / full[6, 6])
        z_own.append(err ** 2 / est.covariance_absolute[6, 6])
    assert 0.7 < np.mean(z_full) < 1.4, np.mean(z_full)
    assert np.mean(z_own) > 5.0       # the estimator alone cannot know
