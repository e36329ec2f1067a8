"""What the surfaces under a frame's pairs constrain (degeneracy.py)."""

import numpy as np

from lie_registration.estimation import so3
from lie_registration.registration import degeneracy
from lie_registration.registration.scan_to_map import PairTerms


def _terms(rng, n=400):
    p = rng.normal(size=(n, 3)) * [20.0, 20.0, 2.0]
    jac = rng.normal(size=(n, 3, 7))
    a = rng.normal(size=(n, 3, 3)) * 0.05
    covs = a @ a.transpose(0, 2, 1) + 1e-4 * np.eye(3)
    return PairTerms(np.arange(n), np.arange(n), 3.0, jac,
                     np.linalg.inv(covs), covs, p)


def test_geometric_covariance_is_the_inverse_of_the_planes_information(rng):
    """
    Against the definition term by term: eigh's normals, sum of J^T W J.

    Shapes mix planes (counted), lines and balls (not counted); the model
    is the similarity, so all seven parameters are there.
    """
    terms = _terms(rng)
    n = len(terms.source)
    q = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    kind = rng.integers(0, 3, size=n)
    spectra = np.choose(kind[:, None], [[[0.01, 1.5, 2.0]],
                                        [[0.01, 0.02, 3.0]],
                                        [[1.0, 1.1, 1.2]]])
    shapes = np.einsum("nij,nj,nkj->nik", q, spectra, q)
    rotation = so3.exp(np.array([0.1, -0.2, 0.3]))
    got = degeneracy.geometric_covariance(terms, rotation, shapes,
                                          "similarity")
    values, vectors = np.linalg.eigh(shapes)
    h = np.zeros((7, 7))
    for a in range(n):
        if not (values[a, 0] < degeneracy.THIN * values[a, 1]
                and values[a, 1] >= degeneracy.THIN * values[a, 2]):
            continue
        normal = rotation @ vectors[a, :, 0]
        w = np.outer(normal, normal) / (normal @ terms.covariance[a]
                                        @ normal)
        h += terms.jacobian[a].T @ w @ terms.jacobian[a]
    assert np.count_nonzero(kind == 0) > 100
    np.testing.assert_allclose(got, np.linalg.inv(terms.scale * h),
                               rtol=1e-9, atol=0)
