"""
Covariance models (clouds/covariance.py) against Monte Carlo simulations.

Each model's covariance is compared with the sample covariance of points
rebuilt from perturbed raw measurements (range and angles, pixels and
disparity); the two-view model is tested in test_stereo.py, the checks and
the regularization in test_covariance_checks.py.
"""

import subprocess
import sys

import numpy as np
import pytest

from clouds.test_stereo import N_SAMPLES, paper_cameras
from conftest import covariance_agreement
from lie_registration.clouds import covariance as cov
from lie_registration.clouds import covariance_checks as checks
from lie_registration.clouds import stereo as two_view
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.covariance_checks import CovarianceError
from lie_registration.estimation import so3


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
    err, se = covariance_agreement(samples, model)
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
    err, se = covariance_agreement(samples, model)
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
# model_from_config and apply_model
# ---------------------------------------------------------------------------

def test_model_from_config_matches_functions(rng):
    """Each spec builds the function with those parameters."""
    pts = rng.normal(size=(60, 3)) + [0.0, 0.0, 5.0]
    left, right = paper_cameras()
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
    left, _ = paper_cameras()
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
