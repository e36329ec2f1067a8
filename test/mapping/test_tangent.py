"""
Our (w, t, s) covariances against GTSAM's Pose3 / Similarity3 tangents.

The Jacobian of mapping/tangent.py is checked against central differences
of the exact map from GTSAM's retraction to our coordinates, and the
covariance conversion against a Monte Carlo of GTSAM's retraction.
"""

import numpy as np
import pytest

from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.mapping import tangent

gtsam = pytest.importorskip("gtsam")


def _pose(rng, scale=1.0):
    return SimilarityEstimate(rotation=so3.exp(rng.normal(size=3)),
                              translation=rng.normal(scale=5.0, size=3),
                              scale=scale)


def _ours(base, moved):
    """Return our coordinates (w, t, s) of ``moved`` around ``base``."""
    return np.concatenate([so3.log(moved.rotation @ base.rotation.T),
                           moved.translation - base.translation,
                           [moved.scale - base.scale]])


@pytest.mark.parametrize("model,scale", [("rigid", 1.0),
                                         ("similarity", 1.7),
                                         ("similarity", 0.3)])
def test_jacobian_is_the_central_difference(model, scale):
    """J = d(ours)/d(xi) of X -> X.retract(xi), at several poses."""
    rng = np.random.default_rng(4)
    n = tangent.dof(model)
    for _ in range(5):
        est = _pose(rng, scale if model == "similarity" else 1.0)
        x = tangent.to_gtsam(est, model)
        h = 1e-6
        numeric = np.zeros((n, n))
        for k in range(n):
            d = np.zeros(n)
            d[k] = h
            plus = tangent.from_gtsam(x.retract(d))
            minus = tangent.from_gtsam(x.retract(-d))
            numeric[:, k] = (_ours(est, plus) - _ours(est, minus))[:n] / (2 * h)
        np.testing.assert_allclose(tangent.jacobian(est, model), numeric,
                                   atol=1e-7 * max(1.0, scale))


@pytest.mark.parametrize("model", ["rigid", "similarity"])
def test_round_trip_of_values_and_covariances(model):
    """to_gtsam/from_gtsam and to/from covariances are inverses."""
    rng = np.random.default_rng(1)
    est = _pose(rng, 1.3 if model == "similarity" else 1.0)
    back = tangent.from_gtsam(tangent.to_gtsam(est, model))
    np.testing.assert_allclose(back.matrix(), est.matrix(), atol=1e-12)
    n = tangent.dof(model)
    a = rng.normal(size=(n, n))
    cov = np.zeros((7, 7))
    cov[:n, :n] = a @ a.T
    g = tangent.covariance_to_gtsam(est, cov, model)
    np.testing.assert_allclose(tangent.covariance_from_gtsam(est, g), cov,
                               atol=1e-12)


@pytest.mark.parametrize("model", ["rigid", "similarity"])
def test_conversion_matches_a_monte_carlo(model):
    """Samples X.retract(xi), xi ~ N(0, C_gtsam), have our covariance."""
    rng = np.random.default_rng(7)
    n = tangent.dof(model)
    est = _pose(rng, 2.0 if model == "similarity" else 1.0)
    x = tangent.to_gtsam(est, model)
    a = rng.normal(size=(n, n)) * 0.01
    c_g = a @ a.T + 1e-5 * np.eye(n)
    samples = np.array([_ours(est, tangent.from_gtsam(x.retract(xi)))[:n]
                        for xi in rng.multivariate_normal(np.zeros(n), c_g,
                                                          size=4000)])
    mc = np.cov(samples.T)
    expected = tangent.covariance_from_gtsam(est, c_g)[:n, :n]
    # Sampling error of a covariance entry: sqrt((C_ii C_jj + C_ij^2) / N).
    sd = np.sqrt((np.outer(np.diag(expected), np.diag(expected))
                  + expected ** 2) / len(samples))
    assert np.all(np.abs(mc - expected) < 5 * sd + 1e-9)


def test_bad_covariances_are_refused():
    """A wrong shape or a NaN raises GraphInputError naming it."""
    est = SimilarityEstimate()
    with pytest.raises(tangent.GraphInputError, match="7x7"):
        tangent.covariance_to_gtsam(est, np.eye(3), "rigid")
    bad = np.eye(7)
    bad[0, 0] = np.nan
    with pytest.raises(tangent.GraphInputError, match="non-finite"):
        tangent.covariance_to_gtsam(est, bad, "rigid")
    with pytest.raises(tangent.GraphInputError, match="model"):
        tangent.dof("affine")
