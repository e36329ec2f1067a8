"""
Checking and regularizing covariances (clouds/covariance_checks.py).

``validate`` names the field, shape or index at fault; ``regularize``
clamps eigenvalues, for given matrices and for any finite ones (hypothesis).
"""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from lie_registration.clouds import covariance_checks as checks
from lie_registration.clouds.covariance_checks import CovarianceError
from lie_registration.estimation import so3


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
