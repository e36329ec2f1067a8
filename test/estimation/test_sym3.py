"""The closed-form eigen-decomposition of stacked symmetric 3x3 matrices."""

import numpy as np

from lie_registration.estimation import sym3


def test_eigenvalues3_match_lapack_on_planes_lines_and_balls(rng):
    """
    Ascending eigenvalues as eigvalsh's, degenerate spectra included.

    At a double eigenvalue the cubic's root is ill-conditioned: the closed
    form is then good to about 1e-8 of the largest eigenvalue (square root
    of the rounding error), ample for the shape tests that use it.
    """
    q = np.linalg.qr(rng.normal(size=(600, 3, 3)))[0]
    spectra = np.concatenate([
        rng.uniform(0.0, 1.0, size=(300, 3)),          # general
        np.tile([1e-4, 1.0, 1.0], (100, 1)),            # a plane (l2 = l3)
        np.tile([1e-4, 1e-4, 1.0], (100, 1)),           # a line
        np.tile([2.0, 2.0, 2.0], (100, 1))])            # a ball
    covs = np.einsum("nij,nj,nkj->nik", q, spectra, q)
    got = sym3.eigenvalues3(covs)
    want = np.linalg.eigvalsh(covs)
    np.testing.assert_allclose(got, want, rtol=0, atol=3e-8)
    general = np.abs(got[:300] - want[:300]).max()
    assert general < 1e-12
    assert np.all(np.diff(got, axis=1) >= -1e-12)
