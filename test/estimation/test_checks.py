"""Bad input: each kind gives its own clear EstimationInputError."""

import numpy as np
import pytest

from lie_registration import EstimationInputError, estimate_similarity
from lie_registration import estimation as sim


@pytest.fixture
def pair(rng):
    """Return a small valid problem."""
    src = rng.normal(size=(10, 3))
    return src, src + 1.0


def _raises(match, *args, **kwargs):
    with pytest.raises(EstimationInputError, match=match):
        estimate_similarity(*args, **kwargs)


def test_error_is_a_value_error():
    """Callers can catch ValueError."""
    assert issubclass(EstimationInputError, ValueError)


def test_shapes(pair):
    """Wrong point shapes, mismatched counts and too few points."""
    src, tgt = pair
    _raises(r"source must have shape \(N, 3\), got \(10, 2\)", src[:, :2],
            tgt)
    _raises(r"target must have shape \(N, 3\), got \(30,\)", src,
            tgt.ravel())
    _raises("same number of points, got 10 and 9", src, tgt[:9])
    _raises("at least 3 point pairs are needed, got 2", src[:2], tgt[:2])
    _raises("source is not numeric", [["a", "b", "c"]] * 3, tgt[:3])


def test_non_finite_values(pair):
    """Non-finite points or covariances are named with their row."""
    src, tgt = pair
    bad = src.copy()
    bad[4, 1] = np.nan
    _raises(r"source has 1 non-finite values \(first in row 4", bad, tgt)
    bad = tgt.copy()
    bad[2, 0] = np.inf
    _raises(r"target has 1 non-finite values \(first in row 2", src, bad)
    cov = np.tile(np.eye(3), (10, 1, 1))
    cov[3, 2, 2] = np.nan
    _raises(r"source_cov\[3\] has non-finite entries", src, tgt, cov)


def test_covariances_not_symmetric_psd(pair):
    """Asymmetric, indefinite and wrongly shaped covariances."""
    src, tgt = pair
    cov = np.tile(np.eye(3), (10, 1, 1))
    asym = cov.copy()
    asym[5, 0, 1] = 0.5
    _raises(r"target_cov\[5\] is not symmetric", src, tgt, None, asym)
    indef = cov.copy()
    indef[7] = np.diag([1.0, -0.1, 1.0])
    _raises(r"source_cov\[7\] is not positive semi-definite \(eigenvalues",
            src, tgt, indef)
    _raises(r"source_cov must have shape \(10, 3, 3\) or \(3, 3\), got "
            r"\(9, 3, 3\)", src, tgt, cov[:9])


def test_singular_weight(pair):
    """s^2 R V R^T + V' singular: both covariances miss the same direction."""
    src, tgt = pair
    flat = np.tile(np.diag([1.0, 1.0, 0.0]), (10, 1, 1))
    _raises(r"s\^2 R V R\^T \+ V' is singular at point 0", src, tgt, flat,
            flat, initial=np.eye(4))


def test_model_initial_and_options(pair):
    """Unknown model, malformed initial guesses, bad iteration limits."""
    src, tgt = pair
    _raises("model must be one of", src, tgt, model="affine")
    _raises("4x4 matrix", src, tgt, initial=np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = -1.0
    _raises("determinant", src, tgt, initial=bad)
    shear = np.eye(4)
    shear[0, 1] = 0.5
    _raises("not s R", src, tgt, initial=shear)
    _raises("scale must be positive", src, tgt,
            initial=(np.eye(3), np.zeros(3), -1.0))
    _raises("max_iterations", src, tgt, max_iterations=-1)


def test_coincident_points(pair):
    """All source points at one place: nothing to rotate or scale."""
    src, tgt = pair
    _raises("all source points coincide", np.ones((5, 3)), tgt[:5])


def test_collinear_points_give_a_degeneracy_verdict_not_nan(rng):
    """Rotation about the line is unobservable: flagged, no NaN, no raise."""
    line = np.outer(np.linspace(-5, 5, 12), [1.0, 2.0, -1.0])
    est = estimate_similarity(line, line * 1.5 + 3.0 + rng.normal(
        size=line.shape) * 1e-3)
    assert est.degenerate
    assert "collinear" in est.degeneracy and "rank 6 of 7" in est.degeneracy
    assert np.all(np.isfinite(est.covariance))
    assert np.all(np.isfinite(est.matrix()))
    assert est.scale == pytest.approx(1.5, rel=1e-3)
    good = estimate_similarity(rng.normal(size=(12, 3)),
                               rng.normal(size=(12, 3)))
    assert not good.degenerate and good.degeneracy == ""


def test_cost_and_gradient_and_kcr_validate_too(pair):
    """The helper functions share the estimator's checks."""
    src, tgt = pair
    with pytest.raises(EstimationInputError, match="source must have shape"):
        sim.cost_and_gradient(src[:, :2], tgt)
    with pytest.raises(EstimationInputError, match="model must be one of"):
        sim.kcr_bound(src, np.eye(3), model="nope")
