"""
Covariance models against Monte Carlo simulations of their own sensors.

Each model's covariance is compared with the sample covariance of points
rebuilt from perturbed raw measurements (range and angles, pixels and
disparity, two noisy images triangulated after optimal correction).  The
tolerance is a few sampling standard errors of a sample covariance:
``E ||S - V||_F^2 = (||V||_F^2 + tr(V)^2) / n`` for Gaussian samples.
"""

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays
from scipy.optimize import least_squares

from lie_registration.clouds import covariance as cov
from lie_registration.clouds import covariance_checks as checks
from lie_registration.clouds import stereo as two_view
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.covariance_checks import CovarianceError
from lie_registration.estimation import so3

N_SAMPLES = 20000


def _sampling_error(model: np.ndarray, n: int) -> float:
    """Return the expected relative Frobenius error of an n-sample covariance."""
    norm = np.linalg.norm(model)
    return np.sqrt((norm ** 2 + np.trace(model) ** 2) / n) / norm


def _agreement(samples: np.ndarray, model: np.ndarray):
    """Return (relative Frobenius error, its sampling standard error)."""
    sample_cov = np.cov(samples.T)
    err = np.linalg.norm(sample_cov - model) / np.linalg.norm(model)
    return err, _sampling_error(model, len(samples))


def _perpendicular_basis(u: np.ndarray):
    """Return two unit vectors completing u to an orthonormal basis."""
    helper = _EYE_ROWS[np.argmin(np.abs(u))]
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1)


_EYE_ROWS = np.eye(3)


# ---------------------------------------------------------------------------
# isotropic
# ---------------------------------------------------------------------------

def test_isotropic():
    """sigma^2 I for every point; empty input gives an empty stack."""
    pts = np.arange(12.0).reshape(4, 3)
    out = cov.isotropic(pts, 0.05)
    assert out.shape == (4, 3, 3)
    np.testing.assert_allclose(out, np.broadcast_to(0.0025 * np.eye(3), (4, 3, 3)))
    out[0, 0, 0] = 9.0                    # a real array, not a broadcast view
    assert cov.isotropic(np.zeros((0, 3)), 1.0).shape == (0, 3, 3)
    with pytest.raises(CovarianceError, match=r"sigma must be a finite number >= 0"):
        cov.isotropic(pts, -1.0)
    with pytest.raises(CovarianceError, match=r"points must have shape \(N, 3\)"):
        cov.isotropic(pts[:, :2], 1.0)
    bad = pts.copy()
    bad[2, 1] = np.nan
    with pytest.raises(CovarianceError, match=r"points\[2\] is not finite"):
        cov.isotropic(bad, 1.0)


# ---------------------------------------------------------------------------
# range_bearing
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("point", [(1.0, 0.5, -0.2), (8.0, -6.0, 1.5),
                                   (-30.0, 40.0, 5.0), (100.0, 60.0, -20.0)])
def test_range_bearing_monte_carlo(rng, point):
    """Perturbed range and two perpendicular angles give the model covariance."""
    origin = np.array([0.5, -1.0, 0.3])
    sigma_range, sigma_angle = 0.02, 0.002
    p = np.asarray(point) + origin
    model = cov.range_bearing(p[None], origin, sigma_range, sigma_angle)[0]
    ray = p - origin
    rho = np.linalg.norm(ray)
    u = ray / rho
    e1, e2 = _perpendicular_basis(u)
    noise = rng.normal(size=(N_SAMPLES, 3))
    rng_ = rho + sigma_range * noise[:, :1]
    angle = sigma_angle * np.hypot(noise[:, 1], noise[:, 2])
    across = noise[:, 1:2] * e1 + noise[:, 2:3] * e2
    across /= np.linalg.norm(across, axis=1, keepdims=True)
    direction = np.cos(angle)[:, None] * u + np.sin(angle)[:, None] * across
    samples = origin + rng_ * direction
    err, se = _agreement(samples, model)
    assert err < 4 * se, (err, se)
    # Along the ray: sigma_range^2; across it: (rho sigma_angle)^2.
    np.testing.assert_allclose(u @ model @ u, sigma_range ** 2, rtol=1e-12)
    np.testing.assert_allclose(e1 @ model @ e1, (rho * sigma_angle) ** 2,
                               rtol=1e-12)


def test_range_bearing_origin_and_growth():
    """The origin gets sigma_range^2 I; the lateral part grows as rho^2."""
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 10.0], [0.0, 0.0, 20.0]])
    out = cov.range_bearing(pts, sigma_range=0.03, sigma_angle=0.01)
    np.testing.assert_allclose(out[0], 0.03 ** 2 * np.eye(3))
    np.testing.assert_allclose(np.diag(out[1]), [0.01, 0.01, 0.0009])
    np.testing.assert_allclose(out[2, 0, 0] / out[1, 0, 0], 4.0)
    shifted = cov.range_bearing(pts + 1.0, origin=[1.0, 1.0, 1.0],
                                sigma_range=0.03, sigma_angle=0.01)
    np.testing.assert_allclose(shifted, out)
    with pytest.raises(CovarianceError, match="origin must be 3 finite numbers"):
        cov.range_bearing(pts, origin=[0.0, 0.0])
    with pytest.raises(CovarianceError, match="sigma_angle must be"):
        cov.range_bearing(pts, sigma_angle=float("inf"))


# ---------------------------------------------------------------------------
# rectified_stereo
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("point, sigma_disparity, sigma_px", [
    ((0.1, -0.2, 1.0), 0.5, 0.5),
    ((-0.8, 0.4, 3.0), 0.5, 0.5),
    ((1.5, 0.6, 8.0), 0.1, 0.5),
    ((-4.0, 1.0, 25.0), 0.02, 0.3),
])
def test_rectified_stereo_monte_carlo(rng, point, sigma_disparity, sigma_px):
    """Noisy (x, y, d) triangulated by Z = f b / d give the model covariance."""
    baseline, focal = 0.12, 500.0
    p = np.asarray(point)
    model = cov.rectified_stereo(p[None], baseline, focal, sigma_disparity,
                                 sigma_px)[0]
    x, y, d = focal * p[0] / p[2], focal * p[1] / p[2], focal * baseline / p[2]
    noise = rng.normal(size=(N_SAMPLES, 3))
    xs = x + sigma_px * noise[:, 0]
    ys = y + sigma_px * noise[:, 1]
    ds = d + sigma_disparity * noise[:, 2]
    zs = focal * baseline / ds
    samples = np.column_stack([xs * zs / focal, ys * zs / focal, zs])
    err, se = _agreement(samples, model)
    assert err < 4 * se, (err, se)


def test_rectified_stereo_errors():
    """Points behind the camera and bad parameters are named."""
    with pytest.raises(CovarianceError, match=r"points\[1\] .* not in front"):
        cov.rectified_stereo([[0, 0, 1.0], [0, 0, -1.0]], 0.1, 500.0)
    with pytest.raises(CovarianceError, match="baseline must be a finite number > 0"):
        cov.rectified_stereo([[0, 0, 1.0]], 0.0, 500.0)
    with pytest.raises(CovarianceError, match="focal_px must be"):
        cov.rectified_stereo([[0, 0, 1.0]], 0.1, "500")


# ---------------------------------------------------------------------------
# stereo: N&K Appendix A
# ---------------------------------------------------------------------------

def _rot_y(angle: float) -> np.ndarray:
    return so3.exp(np.array([0.0, angle, 0.0]))


def _paper_cameras(distance=4.0, parallax_deg=10.0, focal=600.0, f0=600.0):
    """Two cameras facing the world origin with the paper's 10 deg parallax."""
    half = np.radians(parallax_deg) / 2
    cams = []
    for sign in (1.0, -1.0):
        centre = distance * np.array([-sign * np.sin(half), 0.0, -np.cos(half)])
        # Optical axis R e3 = (sign sin, 0, cos) points from the centre to O.
        cams.append(two_view.camera_matrix(_rot_y(sign * half), centre, focal, f0))
    return cams


def _pixels(cam, pts, f0=600.0):
    q = np.column_stack([pts, np.ones(len(pts))]) @ cam.T
    return f0 * q[:, :2] / q[:, 2:3]


STEREO_POINTS = np.array([[0.0, 0.0, 0.0], [0.5, -0.3, 0.4],
                          [-1.0, 0.8, -1.0], [0.3, 0.2, 6.0]])


@pytest.mark.parametrize("sigma_px", [0.1, 0.5])
def test_stereo_monte_carlo(rng, sigma_px):
    """Noisy image pairs, optimally corrected and triangulated, give Eq. (45)."""
    left, right = _paper_cameras()
    model = two_view.stereo(STEREO_POINTS, left, right, sigma_px=sigma_px)
    u1, u2 = _pixels(left, STEREO_POINTS), _pixels(right, STEREO_POINTS)
    m = len(STEREO_POINTS)
    noisy1 = np.repeat(u1, N_SAMPLES, axis=0) + sigma_px * rng.normal(
        size=(m * N_SAMPLES, 2))
    noisy2 = np.repeat(u2, N_SAMPLES, axis=0) + sigma_px * rng.normal(
        size=(m * N_SAMPLES, 2))
    recon = two_view.triangulate(left, right, noisy1, noisy2).reshape(m, N_SAMPLES, 3)
    for i in range(m):
        err, se = _agreement(recon[i], model[i])
        assert err < 4 * se, (i, err, se)


def test_corrected_image_covariance_monte_carlo(rng):
    """Optimally corrected image points have the covariance of Eq. (38)."""
    left, right = _paper_cameras()
    fmat = two_view.fundamental_from_cameras(left, right)
    sigma_px, f0 = 0.5, 600.0
    for p in STEREO_POINTS:
        u1, u2 = _pixels(left, p[None]) / f0, _pixels(right, p[None]) / f0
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
        err, se = _agreement(np.hstack([hat1[:, :2], hat2[:, :2]]), model)
        assert err < 4 * se, (p, err, se)


def test_stereo_unit_noise_is_v0():
    """sigma_px scales the covariance as sigma_px^2 (V0 at sigma_px = 1)."""
    left, right = _paper_cameras()
    v0 = two_view.stereo(STEREO_POINTS, left, right)
    np.testing.assert_allclose(two_view.stereo(STEREO_POINTS, left, right, 0.3),
                               0.09 * v0, rtol=1e-12)
    # At O, the lateral standard deviation is about (distance / f) / sqrt(2)
    # per pixel: two views of 4 m at 600 px, each 6.7 mm per pixel.
    lateral = np.sqrt(np.linalg.eigvalsh(v0[0])[0])
    np.testing.assert_allclose(lateral, 4.0 / 600.0 / np.sqrt(2), rtol=0.01)


def test_stereo_elongated_along_depth():
    """The error ellipsoid's long axis is the viewing direction (N&K Sec. 6)."""
    left, right = _paper_cameras()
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
    left, right = _paper_cameras()
    fmat = two_view.fundamental_from_cameras(left, right)
    pts = rng.normal(size=(50, 3))
    x1 = np.column_stack([_pixels(left, pts) / 600.0, np.ones(50)])
    x2 = np.column_stack([_pixels(right, pts) / 600.0, np.ones(50)])
    assert np.max(np.abs(np.einsum("ni,ij,nj->n", x1, fmat, x2))) < 1e-14
    np.testing.assert_allclose(np.linalg.norm(fmat), 1.0)
    assert np.linalg.matrix_rank(fmat) == 2


def test_triangulate_is_the_reprojection_minimum(rng):
    """Triangulation equals a brute-force minimum of the reprojection error."""
    left, right = _paper_cameras()
    u1, u2 = _pixels(left, STEREO_POINTS), _pixels(right, STEREO_POINTS)
    np.testing.assert_allclose(two_view.triangulate(left, right, u1, u2),
                               STEREO_POINTS, atol=1e-9)
    noisy1 = u1 + 2.0 * rng.normal(size=u1.shape)
    noisy2 = u2 + 2.0 * rng.normal(size=u2.shape)
    recon = two_view.triangulate(left, right, noisy1, noisy2)
    for i, p in enumerate(STEREO_POINTS):
        def residual(r):
            return np.concatenate([_pixels(left, r[None])[0] - noisy1[i],
                                   _pixels(right, r[None])[0] - noisy2[i]])
        best = least_squares(residual, p, xtol=1e-15, ftol=1e-15, gtol=1e-15).x
        np.testing.assert_allclose(recon[i], best, atol=1e-7)


def test_stereo_errors():
    """Bad cameras and points that cannot be triangulated are named."""
    left, right = _paper_cameras()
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


# ---------------------------------------------------------------------------
# surface
# ---------------------------------------------------------------------------

def _plane(rng, n=400, size=2.0):
    """Return points on a tilted plane and its unit normal."""
    rot = so3.exp(np.array([0.4, -0.3, 0.2]))
    local = np.column_stack([rng.uniform(-size, size, (n, 2)), np.zeros(n)])
    return local @ rot.T + [1.0, 2.0, 3.0], rot[:, 2]


def test_surface_plane(rng):
    """A plane's covariances have the normal as the smallest axis, and are PD."""
    pts, normal = _plane(rng)
    out = cov.surface(pts, k=15, min_eigenvalue_ratio=1e-3)
    values, vectors = np.linalg.eigh(out)
    assert np.all(np.abs(vectors[:, :, 0] @ normal) > 1 - 1e-9)
    np.testing.assert_allclose(values[:, 0], 1e-3 * values[:, 2], rtol=1e-6)
    np.linalg.cholesky(out)                      # positive definite
    checks.validate(out)


def test_surface_metric_is_neighbourhood_spread(rng):
    """gicp=False gives the k-neighbourhood's own covariance (m^2)."""
    pts = rng.normal(size=(150, 3)) * [1.0, 0.5, 0.2]
    k = 12
    out = cov.surface(pts, k=k, min_eigenvalue_ratio=1e-6)
    dist = np.sum((pts[:, None] - pts[None]) ** 2, axis=2)
    near = pts[np.argsort(dist, axis=1)[:, :k]]
    centred = near - near.mean(axis=1, keepdims=True)
    brute = np.einsum("nki,nkj->nij", centred, centred) / k
    np.testing.assert_allclose(out, brute, atol=1e-12)


def test_surface_gicp_form(rng):
    """gicp=True has eigenvalues (eps, 1, 1) along the metric form's axes."""
    pts, normal = _plane(rng)
    pts = pts + 1e-3 * rng.normal(size=pts.shape)
    gicp = cov.surface(pts, k=20, min_eigenvalue_ratio=1e-3, gicp=True)
    values, vectors = np.linalg.eigh(gicp)
    np.testing.assert_allclose(values, np.broadcast_to([1e-3, 1.0, 1.0],
                                                       values.shape), atol=1e-12)
    metric = cov.surface(pts, k=20, min_eigenvalue_ratio=1e-3)
    normals = np.linalg.eigh(metric)[1][:, :, 0]
    assert np.all(np.abs(np.sum(normals * vectors[:, :, 0], axis=1)) > 1 - 1e-9)
    assert np.median(np.abs(vectors[:, :, 0] @ normal)) > 0.999


def test_surface_degenerate(rng):
    """Duplicate points get an isotropic covariance; too few points raise."""
    pts, _ = _plane(rng, n=200)
    pts = np.vstack([pts, np.repeat([[9.0, 9.0, 9.0]], 10, axis=0)])
    out = cov.surface(pts, k=5)
    typical = np.median(np.linalg.eigvalsh(out[:200])[:, 2])
    np.testing.assert_allclose(out[-1], typical * np.eye(3), rtol=1e-6)
    np.linalg.cholesky(out)
    np.testing.assert_allclose(cov.surface(pts, k=5, gicp=True)[-1], np.eye(3))
    with pytest.raises(CovarianceError, match="at least 3 points, got 2"):
        cov.surface(pts[:2])
    with pytest.raises(CovarianceError, match="not all identical"):
        cov.surface(np.ones((10, 3)))
    with pytest.raises(CovarianceError, match="k must be an integer >= 3, got 2"):
        cov.surface(pts, k=2)
    with pytest.raises(CovarianceError, match="min_eigenvalue_ratio must be a finite "
                       "number > 0, got 0"):
        cov.surface(pts, min_eigenvalue_ratio=0)
    assert cov.surface(np.zeros((0, 3))).shape == (0, 3, 3)


# ---------------------------------------------------------------------------
# regularize and validate
# ---------------------------------------------------------------------------

def test_regularize():
    """Symmetrize, clamp below at max(min_eigenvalue, ratio * largest)."""
    rot = so3.exp(np.array([0.3, 0.2, -0.5]))
    raw = np.stack([rot @ np.diag(d) @ rot.T for d in
                    ([4.0, 1.0, -1e-12], [4.0, 0.0, 0.0], [1.0, 1.0, 1.0])])
    raw[0, 0, 1] += 1e-9                                  # slightly asymmetric
    out = checks.regularize(raw, min_eigenvalue=0.01, min_eigenvalue_ratio=0.1)
    np.testing.assert_array_equal(out, out.transpose(0, 2, 1))
    np.testing.assert_allclose(np.linalg.eigvalsh(out),
                               [[0.4, 1.0, 4.0], [0.4, 0.4, 4.0], [1.0, 1.0, 1.0]],
                               atol=1e-8)
    psd = checks.regularize(raw)
    assert np.linalg.eigvalsh(psd).min() >= -1e-15 * 4.0   # rounding only
    checks.validate(psd)
    assert checks.regularize(np.zeros((0, 3, 3))).shape == (0, 3, 3)
    with pytest.raises(CovarianceError, match="min_eigenvalue must be"):
        checks.regularize(raw, min_eigenvalue=-1.0)
    with pytest.raises(CovarianceError, match="min_eigenvalue_ratio must be at most 1"):
        checks.regularize(raw, min_eigenvalue_ratio=2.0)
    with pytest.raises(CovarianceError, match=r"covariances\[1\] has non-finite"):
        checks.regularize(np.stack([np.eye(3), np.full((3, 3), np.inf)]))
    with pytest.raises(CovarianceError, match=r"shape \(N, 3, 3\), got \(2, 3\)"):
        checks.regularize(np.ones((2, 3)))


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, (5, 3, 3), elements=st.floats(-10, 10)),
       st.floats(0.0, 1.0), st.floats(0.0, 2.0))
def test_regularize_properties(raw, ratio, floor):
    """Any finite matrices become valid ones whose eigenvalues obey the floor."""
    out = checks.regularize(raw, min_eigenvalue=floor, min_eigenvalue_ratio=ratio)
    checks.validate(out)
    values = np.linalg.eigvalsh(out)
    bound = np.maximum(floor, ratio * np.maximum(values[:, 2], 0.0))
    assert np.all(values >= bound[:, None] - 1e-9 * (1 + np.abs(values).max()))


def test_validate_messages():
    """Validation names the field, the shape or the offending index."""
    good = np.stack([np.eye(3)] * 4)
    assert checks.validate(good.astype(np.float32)).dtype == np.float64
    with pytest.raises(CovarianceError, match=r"source_cov must have shape "
                       r"\(N, 3, 3\), got \(4, 9\)"):
        checks.validate(good.reshape(4, 9), "source_cov")
    with pytest.raises(CovarianceError, match="has 4 matrices for 5 points"):
        checks.validate(good, n=5)
    bad = good.copy()
    bad[2, 1, 1] = np.nan
    with pytest.raises(CovarianceError, match=r"covariances\[2\] has non-finite"):
        checks.validate(bad)
    bad = good.copy()
    bad[1, 0, 2] = 0.5
    with pytest.raises(CovarianceError, match=r"covariances\[1\] is not symmetric"):
        checks.validate(bad)
    bad = good.copy()
    bad[3] = np.diag([1.0, -1.0, 1.0])
    with pytest.raises(CovarianceError, match=r"covariances\[3\] is not positive "
                       r"semi-definite \(eigenvalues"):
        checks.validate(bad)
    with pytest.raises(CovarianceError, match="not a numeric array"):
        checks.validate([["a"] * 3] * 3)


# ---------------------------------------------------------------------------
# model_from_config and apply_model
# ---------------------------------------------------------------------------

def test_model_from_config_matches_functions(rng):
    """Each spec builds the function with those parameters."""
    pts = rng.normal(size=(60, 3)) + [0.0, 0.0, 5.0]
    left, right = _paper_cameras()
    specs = [
        ({"model": "isotropic", "sigma": 0.01}, cov.isotropic(pts, 0.01)),
        ({"model": "range_bearing", "origin": [0, 0, 1], "sigma_range": 0.05,
          "sigma_angle": 0.003},
         cov.range_bearing(pts, (0, 0, 1), 0.05, 0.003)),
        ({"model": "range_bearing"}, cov.range_bearing(pts)),
        ({"model": "rectified_stereo", "baseline": 0.1, "focal_px": 400},
         cov.rectified_stereo(pts, 0.1, 400.0)),
        ({"model": "stereo", "camera_left": left.tolist(),
          "camera_right": right.tolist(), "sigma_px": 0.5},
         two_view.stereo(pts, left, right, 0.5)),
        ({"model": "surface", "k": 10, "gicp": True},
         cov.surface(pts, k=10, gicp=True)),
        ({"model": "surface", "k": 10.0}, cov.surface(pts, k=10)),
    ]
    for spec, expected in specs:
        model = cov.model_from_config(spec)
        np.testing.assert_allclose(model(pts), expected, rtol=1e-12)
        assert model.name == spec["model"]
    assert cov.model_from_config(specs[5][0]).covariance_kind == "normalized"
    assert cov.model_from_config(specs[6][0]).covariance_kind == "absolute"
    assert "sigma=0.01" in repr(cov.model_from_config(specs[0][0]))


@pytest.mark.parametrize("spec, message", [
    ({"sigma": 1.0}, "has no 'model' \\(one of isotropic, range_bearing"),
    ({"model": "lidar"}, "unknown covariance model 'lidar' \\(expected one of"),
    ({"model": "isotropic"}, "'isotropic': missing parameter 'sigma'"),
    ({"model": "rectified_stereo", "baseline": 0.1},
     "'rectified_stereo': missing parameter 'focal_px'"),
    ({"model": "isotropic", "sigma": 1.0, "sigma_range": 1.0},
     "'isotropic': unknown parameter 'sigma_range' \\(expected sigma\\)"),
    ({"model": "isotropic", "sigma": -0.1},
     "'isotropic': sigma must be a finite number >= 0, got -0.1"),
    ({"model": "isotropic", "sigma": "0.1"}, "sigma must be a finite number"),
    ({"model": "range_bearing", "sigma_range": float("nan")},
     "'range_bearing': sigma_range must be a finite number"),
    ({"model": "range_bearing", "origin": [0, 0]},
     "'range_bearing': origin must be 3 finite numbers"),
    ({"model": "surface", "k": 2}, "'surface': k must be an integer >= 3, got 2"),
    ({"model": "surface", "k": 7.5}, "k must be an integer >= 3, got 7.5"),
    ({"model": "surface", "k": True}, "k must be an integer >= 3, got True"),
    ({"model": "surface", "gicp": "yes"}, "gicp must be true or false, got 'yes'"),
    ({"model": "surface", "min_eigenvalue_ratio": 1.5},
     "min_eigenvalue_ratio must be at most 1"),
    ({"model": "rectified_stereo", "baseline": 0.0, "focal_px": 500},
     "baseline must be a finite number > 0, got 0.0"),
    ({"model": "stereo", "camera_left": [[1, 0, 0]], "camera_right": [[1, 0, 0]]},
     "'stereo': camera_left must be a finite 3x4 projection matrix, got shape"),
])
def test_model_from_config_errors(spec, message):
    """Every bad spec raises CovarianceError naming the model and parameter."""
    with pytest.raises(CovarianceError, match=message):
        cov.model_from_config(spec)


def test_model_from_config_rejects_non_dict_and_coincident_cameras():
    """A spec must be a dict; stereo cameras are checked as a pair at once."""
    with pytest.raises(CovarianceError, match="must be a dict, got list"):
        cov.model_from_config([("model", "isotropic")])
    left, _ = _paper_cameras()
    with pytest.raises(CovarianceError, match="'stereo': .* same centre"):
        cov.model_from_config({"model": "stereo", "camera_left": left,
                               "camera_right": left})


def test_apply_model(rng):
    """Fill missing covariances only, with the model's covariance kind."""
    pts = rng.normal(size=(30, 3))
    bare = Cloud(pts, frame_id="lidar")
    filled = cov.apply_model(bare, {"model": "isotropic", "sigma": 0.1})
    np.testing.assert_allclose(filled.covariances, cov.isotropic(pts, 0.1))
    assert filled.frame_id == "lidar" and filled.covariance_kind == "absolute"
    assert bare.covariances is None
    assert cov.apply_model(filled, {"model": "isotropic", "sigma": 9.0}) is filled
    gicp = cov.apply_model(bare, {"model": "surface", "k": 8, "gicp": True})
    assert gicp.covariance_kind == "normalized"
    by_callable = cov.apply_model(bare, lambda p: cov.range_bearing(p))
    np.testing.assert_allclose(by_callable.covariances, cov.range_bearing(pts))
    unit = cov.apply_model(bare, lambda p: cov.isotropic(p, 1.0),
                           kind="normalized")
    assert unit.covariance_kind == "normalized"
    with pytest.raises(CovarianceError, match=r"model covariances has 29 "
                       r"matrices for 30 points"):
        cov.apply_model(bare, lambda p: cov.isotropic(p[1:], 1.0))
    with pytest.raises(CovarianceError, match=r"model covariances\[0\] is not "
                       r"positive semi-definite"):
        cov.apply_model(bare, lambda p: -cov.isotropic(p, 1.0))
    with pytest.raises(CovarianceError, match="spec dict or a callable, got str"):
        cov.apply_model(bare, "isotropic")


def test_no_rclpy_or_open3d_on_import():
    """The module imports without rclpy, and open3d only when surface runs."""
    code = ("import sys, lie_registration.clouds.covariance; "
            "assert 'rclpy' not in sys.modules; "
            "assert 'open3d' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
