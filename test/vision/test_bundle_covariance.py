"""Bundle adjustment's covariances: the dense inverse and Monte Carlo."""

import numpy as np
import pytest
from scipy import stats

from lie_registration.vision.bundle import bundle_adjust
from lie_registration.vision.bundle_covariance import _gauge_null_space
from vision.test_bundle import _jacobians, make_problem


def _dense_covariance(ba, gauge):
    """Invert the full J^T J (or its bordered free form): the reference."""
    model, state = ba._model, ba._state
    res, (j_cam, j_pt) = _jacobians(model, state)
    cams, pts, nc = ba.problem.n_cameras, ba.problem.n_points, model.nc
    jac = np.zeros((2 * len(res), cams * nc + 3 * pts))
    for m, (c, p) in enumerate(zip(model.cam, model.pt)):
        jac[2 * m:2 * m + 2, c * nc:(c + 1) * nc] = j_cam[m]
        jac[2 * m:2 * m + 2, cams * nc + 3 * p:cams * nc + 3 * p + 3] = \
            j_pt[m]
    n = jac.shape[1]
    if gauge == "paper":
        basis = np.eye(n)
        basis[nc + 3:nc + 6, nc + 3:nc + 6] = model.basis
        keep = [i for i in range(n) if not (i < 6 or i == nc + 5)]
        jg = (jac @ basis)[:, keep]
        sig = np.zeros((n, n))
        sig[np.ix_(keep, keep)] = np.linalg.inv(jg.T @ jg)
        return basis @ sig @ basis.T
    n_c, n_p = _gauge_null_space(state, cams, nc, pts)
    null = np.vstack([n_c.reshape(-1, 7), n_p.reshape(-1, 7)])
    assert np.abs(jac @ null).max() < 1e-9 * np.abs(jac).max()
    a = null.copy()
    a[:cams * nc] = 0.0
    bordered = np.block([[jac.T @ jac, a], [a.T, np.zeros((7, 7))]])
    return np.linalg.inv(bordered)[:n, :n]


@pytest.mark.parametrize("gauge", ["paper", "free"])
def test_covariances_match_dense_inverse(rng, gauge):
    """Schur-complement blocks equal the blocks of the dense inverse."""
    prob, _ = make_problem(rng, 4, 20, "pinhole", 0.5)
    ba = bundle_adjust(prob, gauge=gauge, intrinsics=("focal",))
    sig = _dense_covariance(ba, gauge) * ba.noise_level ** 2
    cams, nc = ba.problem.n_cameras, ba._model.nc
    off = cams * nc
    for p in range(0, 20, 7):
        np.testing.assert_allclose(
            ba.point_covariances[p],
            sig[off + 3 * p:off + 3 * p + 3, off + 3 * p:off + 3 * p + 3],
            rtol=1e-7, atol=1e-14)
    for c in range(cams):
        np.testing.assert_allclose(
            ba.camera_covariances[c],
            sig[c * nc:(c + 1) * nc, c * nc:(c + 1) * nc], rtol=1e-7,
            atol=1e-14)
    if gauge == "paper":
        assert np.all(ba.camera_covariances[0][:6, :6] == 0)
    cloud = ba.cloud()
    assert cloud.covariances.shape == (20, 3, 3)
    assert np.all(np.linalg.eigvalsh(cloud.covariances) > 0)


def test_point_covariance_monte_carlo(rng):
    """Point errors against the reported covariance (small Monte Carlo)."""
    _, truth = make_problem(rng, 4, 15, "pinhole", 0.0)
    d2 = []
    for _ in range(40):
        noisy = truth.with_parameters()
        noisy.observations = truth.observations + rng.normal(
            scale=0.5, size=truth.observations.shape)
        ba = bundle_adjust(noisy)
        err = ba.problem.points - truth.points
        d2.append(np.einsum("pi,pij,pj->p", err,
                            np.linalg.inv(ba.point_covariances), err))
    ratio = np.median(np.concatenate(d2)) / stats.chi2.median(3)
    assert 0.75 < ratio < 1.33
