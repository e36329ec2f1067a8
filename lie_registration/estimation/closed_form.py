"""
Closed forms: the rotation of N&K Appendix B and the paper's Method 1.

``svd_rotation`` is the least-squares rotation between centred point sets
(Appendix B); ``closed_form_similarity`` adds centroids and the spread
ratio as scale (Method 1, isotropic homogeneous noise, N&K Sec. 6) and
reports J, sigma_hat and the covariance of the isotropic model at its
solution.  It is also the ML solver's default start.
"""

import numpy as np

from lie_registration.estimation.checks import as_points, check_pair
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.problem import finish, Problem
from lie_registration.estimation.sym3 import centroid, Mat3, Points


def svd_rotation(source: Points, target: Points) -> Mat3:
    """
    Least-squares rotation with ``target ~ R source`` (N&K Appendix B).

    ``N = sum r'_a r_a^T`` (Eq. (46)), ``N = U diag V^T`` (Eq. (47)),
    ``R = U diag(1, 1, det(U V^T)) V^T`` (Eq. (48)).
    """
    n_mat = np.asarray(target).T @ np.asarray(source)
    u, _, vt = np.linalg.svd(n_mat)
    d = np.linalg.det(u @ vt)
    return (u * np.array([1.0, 1.0, d])) @ vt


def closed_form_params(src: Points, tgt: Points, model: str):
    if model == "rotation":
        return svd_rotation(src, tgt), np.zeros(3), 1.0
    c = centroid(src)
    cp = centroid(tgt)
    a = src - c
    b = tgt - cp
    s = 1.0
    if model == "similarity":
        den = float(np.sum(a * a))
        s = float(np.sqrt(np.sum(b * b) / den)) if den > 0 else 1.0
    r = svd_rotation(a, b / s)
    return r, cp - s * r @ c, s


def closed_form_similarity(source, target, with_scale: bool = True,
                           ) -> SimilarityEstimate:
    """
    Solve the paper's Method 1 (isotropic homogeneous noise; N&K Sec. 6).

    Centroids ``r_c, r'_c``; scale ``s = sqrt(sum |r'~|^2 / sum |r~|^2)``
    (the spread ratio); R from the SVD of Appendix B applied to ``r~`` and
    ``r'~ / s``; ``t = r'_c - s R r_c``.  With ``with_scale=False`` s = 1
    (Arun et al.).  Cost, noise level and covariance are those of the
    isotropic model (identity covariances) at this solution.
    """
    src = as_points(source, "source")
    tgt = as_points(target, "target")
    check_pair(src, tgt)
    model = "similarity" if with_scale else "rigid"
    r, t, s = closed_form_params(src, tgt, model)
    prob = Problem(src, tgt, None, None, centre=True)
    return finish(prob, model, r, prob.to_normalized(r, t, s), s, 0, True,
                  "closed form", absolute=False)
