"""
Two-view stereo (clouds/stereo.py): N&K's covariance against Monte Carlo.

Noisy image pairs of two cameras with the paper's 10 degree parallax are
optimally corrected and triangulated; the sample covariance of the points
is compared with Eq. (45), the corrected image points' with Eq. (38).
"""

import numpy as np
import pytest
from scipy.optimize import least_squares

from conftest import covariance_agreement
from lie_registration.clouds import stereo as two_view
from lie_registration.clouds.covariance_checks import CovarianceError
from lie_registration.estimation import so3

N_SAMPLES = 20000


def _rot_y(angle: float) -> np.ndarray:
    return so3.exp(np.array([0.0, angle, 0.0]))


def paper_cameras(distance=4.0, parallax_deg=10.0, focal=600.0, f0=600.0):
    """Two cameras facing the world origin with the paper's 10 deg parallax."""
    half = np.radians(parallax_deg) / 2
    cams = []
    for sign in (1.0, -1.0):
        centre = distance * np.array([-sign * np.sin(half), 0.0, -np.cos(half)])
        # Optical axis R e3 = (sign sin, 0, cos) points from the centre to O.
        cams.append(two_view.camera_matrix(_rot_y(sign * half), centre, focal, f0))
    return cams


def pixels(cam, pts, f0=600.0):
    q = np.column_stack([pts, np.ones(len(pts))]) @ cam.T
    return f0 * q[:, :2] / q[:, 2:3]


STEREO_POINTS = np.array([[0.0, 0.0, 0.0], [0.5, -0.3, 0.4],
                          [-1.0, 0.8, -1.0], [0.3, 0.2, 6.0]])


@pytest.mark.parametrize("sigma_px", [0.1, 0.5])
def test_stereo_monte_carlo(rng, sigma_px):
    """Noisy image pairs, optimally corrected and triangulated, give Eq. (45)."""
    left, right = paper_cameras()
    model = two_view.stereo(STEREO_POINTS, left, right, sigma_px=sigma_px)
    u1, u2 = pixels(left, STEREO_POINTS), pixels(right, STEREO_POINTS)
    m = len(STEREO_POINTS)
    noisy1 = np.repeat(u1, N_SAMPLES, axis=0) + sigma_px * rng.normal(
        size=(m * N_SAMPLES, 2))
    noisy2 = np.repeat(u2, N_SAMPLES, axis=0) + sigma_px * rng.normal(
        size=(m * N_SAMPLES, 2))
    recon = two_view.triangulate(left, right, noisy1, noisy2).reshape(m, N_SAMPLES, 3)
    for i in range(m):
        err, se = covariance_agreement(recon[i], model[i])
        assert err < 4 * se, (i, err, se)


def test_corrected_image_covariance_monte_carlo(rng):
    """Optimally corrected image points have the covariance of Eq. (38)."""
    left, right = paper_cameras()
    fmat = two_view.fundamental_from_cameras(left, right)
    sigma_px, f0 = 0.5, 600.0
    for p in STEREO_POINTS:
        u1, u2 = pixels(left, p[None]) / f0, pixels(right, p[None]) / f0
        true1, true2 = np.append(u1, 1.0), np.append(u2, 1.0)
        noise = sigma_px / f0 * rng.normal(size=(N_SAMPLES, 4))
        ones = np.ones((N_SAMPLES, 1))
        hat1, hat2 = two_view._optimal_correction(
            fmat, np.hstack([u1 + noise[:, :2], ones]),
            np.hstack([u2 + noise[:, 2:], ones]))
        assert np.max(np.abs(np.einsum("ni,ij,nj->n", hat1, fmat, hat2))) < 1e-15
        v0 = two_view._corrected_covariance(fmat, true1[None], true2[None], f0)[0]
        keep = [0, 1, 3, 4]                      # the third components are 1
        model = sigma_px ** 2 * v0[np.ix_(keep, keep)]
        assert np.linalg.matrix_rank(model, tol=1e-12 * np.abs(model).max()) == 3
        err, se = covariance_agreement(np.hstack([hat1[:, :2], hat2[:, :2]]), model)
        assert err < 4 * se, (p, err, se)


def test_stereo_unit_noise_is_v0():
    """sigma_px scales the covariance as sigma_px^2 (V0 at sigma_px = 1)."""
    left, right = paper_cameras()
    v0 = two_view.stereo(STEREO_POINTS, left, right)
    np.testing.assert_allclose(two_view.stereo(STEREO_POINTS, left, right, 0.3),
                               0.09 * v0, rtol=1e-12)
    # At O, the lateral standard deviation is about (distance / f) / sqrt(2)
    # per pixel: two views of 4 m at 600 px, each 6.7 mm per pixel.
    lateral = np.sqrt(np.linalg.eigvalsh(v0[0])[0])
    np.testing.assert_allclose(lateral, 4.0 / 600.0 / np.sqrt(2), rtol=0.01)


def test_stereo_elongated_along_depth():
    """The error ellipsoid's long axis is the viewing direction (N&K Sec. 6)."""
    left, right = paper_cameras()
    pts = np.array([[0.0, 0.0, 0.0], [0.8, -0.5, 0.5], [-0.6, 0.4, 2.0]])
    out = two_view.stereo(pts, left, right)
    values, vectors = np.linalg.eigh(out)
    midpoint = np.array([0.0, 0.0, -4.0 * np.cos(np.radians(5.0))])
    for i, p in enumerate(pts):
        view = (p - midpoint) / np.linalg.norm(p - midpoint)
        assert abs(vectors[i, :, 2] @ view) > np.cos(np.radians(3.0))
        assert np.sqrt(values[i, 2] / values[i, 1]) > 8.0   # depth >> lateral


def test_stereo_invariances():
    """The principal point and the choice of f0 do not change Eq. (45)."""
    rot, centre = _rot_y(0.1), np.array([-0.4, 0.1, -4.0])
    rot2, centre2 = _rot_y(-0.1), np.array([0.4, 0.0, -4.0])
    ref = two_view.stereo(STEREO_POINTS, two_view.camera_matrix(rot, centre, 700.0),
                          two_view.camera_matrix(rot2, centre2, 650.0))
    # Pixel-unit cameras with principal points, converted as documented.
    f0 = 1000.0
    cams = []
    for r, c, f, pp in ((rot, centre, 700.0, (320.0, 240.0)),
                        (rot2, centre2, 650.0, (300.0, 250.0))):
        k = np.array([[f, 0.0, pp[0]], [0.0, f, pp[1]], [0.0, 0.0, 1.0]])
        p_px = k @ np.hstack([r.T, (-r.T @ c)[:, None]])
        cams.append(np.diag([1 / f0, 1 / f0, 1.0]) @ p_px)
    np.testing.assert_allclose(two_view.stereo(STEREO_POINTS, *cams, f0=f0), ref,
                               rtol=1e-8)
    # The same cameras as paper-form matrices with another f0.
    other = two_view.stereo(STEREO_POINTS, two_view.camera_matrix(rot, centre, 700.0, f0),
                            two_view.camera_matrix(rot2, centre2, 650.0, f0), f0=f0)
    np.testing.assert_allclose(other, ref, rtol=1e-8)
    # Swapping the cameras gives the same covariance.
    swapped = two_view.stereo(STEREO_POINTS, two_view.camera_matrix(rot2, centre2, 650.0),
                              two_view.camera_matrix(rot, centre, 700.0))
    np.testing.assert_allclose(swapped, ref, rtol=1e-8)


def test_fundamental_matrix_epipolar_constraint(rng):
    """(x, F x') = 0 for the projections of any point."""
    left, right = paper_cameras()
    fmat = two_view.fundamental_from_cameras(left, right)
    pts = rng.normal(size=(50, 3))
    x1 = np.column_stack([pixels(left, pts) / 600.0, np.ones(50)])
    x2 = np.column_stack([pixels(right, pts) / 600.0, np.ones(50)])
    assert np.max(np.abs(np.einsum("ni,ij,nj->n", x1, fmat, x2))) < 1e-14
    np.testing.assert_allclose(np.linalg.norm(fmat), 1.0)
    assert np.linalg.matrix_rank(fmat) == 2


def test_triangulate_is_the_reprojection_minimum(rng):
    """Triangulation equals a brute-force minimum of the reprojection error."""
    left, right = paper_cameras()
    u1, u2 = pixels(left, STEREO_POINTS), pixels(right, STEREO_POINTS)
    np.testing.assert_allclose(two_view.triangulate(left, right, u1, u2),
                               STEREO_POINTS, atol=1e-9)
    noisy1 = u1 + 2.0 * rng.normal(size=u1.shape)
    noisy2 = u2 + 2.0 * rng.normal(size=u2.shape)
    recon = two_view.triangulate(left, right, noisy1, noisy2)
    for i, p in enumerate(STEREO_POINTS):
        def residual(r):
            return np.concatenate([pixels(left, r[None])[0] - noisy1[i],
                                   pixels(right, r[None])[0] - noisy2[i]])
        best = least_squares(residual, p, xtol=1e-15, ftol=1e-15, gtol=1e-15).x
        np.testing.assert_allclose(recon[i], best, atol=1e-7)


def test_stereo_errors():
    """Bad cameras and points that cannot be triangulated are named."""
    left, right = paper_cameras()
    with pytest.raises(CovarianceError, match=r"camera_left must be a finite 3x4"):
        two_view.stereo(STEREO_POINTS, left[:, :3], right)
    with pytest.raises(CovarianceError, match="camera_right is not a finite camera"):
        two_view.stereo(STEREO_POINTS, left, np.zeros((3, 4)))
    with pytest.raises(CovarianceError, match="same centre"):
        two_view.stereo(STEREO_POINTS, left, left)
    behind = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -10.0]])
    with pytest.raises(CovarianceError, match=r"points\[1\] .* not in front of"):
        two_view.stereo(behind, left, right)
    # A point on the line through both centres, in front of both cameras.
    c1 = -np.linalg.solve(left[:, :3], left[:, 3])
    c2 = -np.linalg.solve(right[:, :3], right[:, 3])
    cams = [two_view.camera_matrix(np.eye(3), c1, 600.0),
            two_view.camera_matrix(np.eye(3), c1 + [0.0, 0.0, 1.0], 600.0)]
    with pytest.raises(CovarianceError, match=r"points\[0\] .* baseline"):
        two_view.stereo([c1 + [0.0, 0.0, 5.0]], *cams)
    assert np.all(np.isfinite(two_view.stereo([c2 + [0.0, 0.0, 1.0]], left, right)))
    with pytest.raises(CovarianceError, match="rotation must be a 3x3 rotation"):
        two_view.camera_matrix(2 * np.eye(3), [0, 0, 0], 600.0)
    with pytest.raises(CovarianceError, match="focal must be"):
        two_view.camera_matrix(np.eye(3), [0, 0, 0], -600.0)
