"""
Covariance of an estimate whose residuals are correlated: the sandwich.

``estimate_similarity`` reports ``sigma_hat^2 H^-1``, the ML covariance
*given the pairs*: right when every residual e_a is an independent draw
from its covariance, as with known correspondences (it attains the KCR
bound, test/estimation/test_kcr.py).  Pairs found by nearest neighbours
between two samplings of a surface are not: neighbouring pairs share the
same stretch of surface, the same sampling offsets and the same
association errors, so their residuals are correlated over a few voxels
and sigma_hat^2 H^-1 is too small by a factor that grows with the
correlation length.

The cluster-robust ("sandwich") covariance keeps the ML estimate and
replaces the assumption: with the per-pair contributions
``psi_a = dJ_a/dtheta`` to the gradient (J = sum_a J_a, N&K Eq. (9);
psi_a are Eqs. (19)-(21) before the sum, the dW/ds term included) summed
over groups of pairs that may be correlated, ``G_c = sum_{a in c} psi_a``,

    V[theta] = H^-1 (C / (C - 1) sum_c G_c G_c^T) H^-1

with H the Gauss-Newton Hessian (Eqs. (23)-(31)) and C the number of
groups.  Residuals correlated within a group and independent between
groups are then accounted for, whatever their covariance; with
independent residuals that follow the model it equals sigma^2 H^-1 to
first order.  Groups are the caller's choice (the pipeline uses cells of
a coarse grid over the target); the number of groups should exceed the
number of parameters several times (at least 4p is enforced).
"""

import numpy as np

from lie_registration.estimation import pair_kernels
from lie_registration.estimation.checks import (as_covariances, as_points,
                                                check_model, check_pair,
                                                EstimationInputError)
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.problem import (Evaluation,
                                                 gauss_newton_hessian,
                                                 inverse_on, Problem)
from lie_registration.estimation.sym3 import cross, sym_matvec


def point_gradients(ev: Evaluation, s: float) -> np.ndarray:
    """
    Return the (7, N) per-point gradients ``dJ_a/d(w, t^, s)``.

    The terms of Problem.gradient before the sum over a:
    ``s u_a x (q_a + s m_a)``, ``-u_a``, ``-(q_a, u_a) - s (u_a, m_a)``
    with ``u_a = W_a e_a`` and ``m_a = R V0[r_a] R^T u_a``.
    """
    m = sym_matvec(ev.m6, ev.u)
    n = ev.u.shape[1]
    g = np.empty((7, n))
    g[:3] = s * cross(ev.u, ev.q + s * m)
    g[3:6] = -ev.u
    g[6] = -np.einsum("ij,ij->j", ev.q, ev.u) - s * np.einsum(
        "ij,ij->j", ev.u, m)
    return g


def pair_gradients(source, target, source_cov, target_cov,
                   estimate: SimilarityEstimate, pairs=None, groups=None,
                   count: int = 0, cov_pairs=None) -> np.ndarray:
    """
    Return the (7, K) gradients ``dJ_a/d(w, t, s)`` at ``estimate``.

    In original coordinates (the rotation perturbed about the source
    origin, ``R <- exp([w]x) R`` with t fixed), so that gradients of
    different pair sets at different estimates can be compared, as a
    finite difference over re-associated pairs needs.  Inputs are trusted
    (checked arrays); the sum over pairs is the gradient of
    cost_and_gradient.  ``pairs`` = (si, ti): the points and covariances
    are whole clouds' and pair a is ``source[si[a]]``, ``target[ti[a]]``
    with ``source_cov[si[a]]``, ``target_cov[ti[a]]`` (nothing gathered);
    None: pair a is point a of equal-length arrays.  ``groups`` None: one
    column a pair (K = N); else pair a is added to column ``groups[a]`` of
    K = ``count`` (sums by group, as a sandwich's cells need).
    ``cov_pairs`` = (si, ti) with ``pairs`` None: the points are given per
    pair, the covariances are whole clouds' (pair a's are
    ``source_cov[si[a]]``, ``target_cov[ti[a]]``).
    """
    prob = Problem(np.asarray(source, float), np.asarray(target, float),
                   source_cov, target_cov, centre=False,
                   cov_index=pairs if cov_pairs is None else cov_pairs,
                   point_index=pairs)
    r, s = estimate.rotation, estimate.scale
    tn = prob.to_normalized(r, estimate.translation, s)
    if prob.compiled:               # pair_kernels.point_gradients: one pass
        bad, g = pair_kernels.point_gradients(
            r, tn, s, prob.src, prob.tgt, prob.c, prob.cp, prob.inv_l,
            prob.vs, prob.vt, prob.vsi, prob.vti, prob.psi, prob.pti,
            groups, count)
        singular = bad >= 0
    else:
        ev = prob.evaluate(r, tn, s)
        singular = ev is None
        if not singular:
            g = point_gradients(ev, s)
            if groups is not None:
                g = np.stack([np.bincount(groups, weights=row,
                                          minlength=count) for row in g])
    if singular:
        raise EstimationInputError("s^2 R V R^T + V' is singular at the "
                                   "estimate")
    g[3:6] /= prob.length
    return g


def sandwich_covariance(source, target, source_cov, target_cov,
                        estimate: SimilarityEstimate, groups,
                        *, model: str = "similarity") -> np.ndarray:
    """
    Return the 7x7 cluster-robust covariance of ``estimate`` (see above).

    :param source: (N, 3) paired source points (as given to the estimator).
    :param target: (N, 3) their target points.
    :param source_cov: (N, 3, 3) covariances used in the estimate (any
        common scale: the result does not depend on it).
    :param target_cov: likewise for the target.
    :param estimate: the estimate (R, t, s) at which to evaluate, normally
        the ML solution on these pairs.
    :param groups: (N,) integer label per pair; pairs with the same label
        may be correlated, pairs of different labels are taken as
        independent.
    :param model: which parameters are free (others get zero rows).
    :returns: (7, 7) covariance of (w, t, s) in original coordinates.
    :raises EstimationInputError: malformed input, or fewer than 4p groups.
    """
    idx = np.asarray(check_model(model))
    src = as_points(source, "source")
    tgt = as_points(target, "target")
    check_pair(src, tgt)
    n = len(src)
    labels = np.asarray(groups)
    if labels.shape != (n,) or not np.issubdtype(labels.dtype, np.integer):
        raise EstimationInputError(
            f"groups must be ({n},) integers, got {labels.shape} "
            f"{labels.dtype}")
    _, labels = np.unique(labels, return_inverse=True)
    count = int(labels.max()) + 1
    if count < 4 * len(idx):
        raise EstimationInputError(
            f"{count} groups are too few for a sandwich covariance of "
            f"{len(idx)} parameters (at least {4 * len(idx)})")
    prob = Problem(src, tgt, as_covariances(source_cov, n, "source_cov"),
                   as_covariances(target_cov, n, "target_cov"),
                   centre=(model != "rotation"))
    r, s = estimate.rotation, estimate.scale
    tn = prob.to_normalized(r, estimate.translation, s)
    ev = prob.evaluate(r, tn, s)
    if ev is None:
        raise EstimationInputError("s^2 R V R^T + V' is singular at the "
                                   "estimate")
    psi = point_gradients(ev, s)[idx]                     # (p, N)
    sums = np.stack([np.bincount(labels, weights=row, minlength=count)
                     for row in psi])                      # (p, C)
    meat = (sums @ sums.T) * (count / (count - 1.0))
    h = gauss_newton_hessian(ev.q, ev.w6, s)
    h_inv, _, _ = inverse_on(h, idx, prob, r)
    sub = np.ix_(idx, idx)
    cov_norm = np.zeros((7, 7))
    cov_norm[sub] = h_inv[sub] @ meat @ h_inv[sub]
    g = prob.parameter_jacobian(r, s)
    cov = g @ cov_norm @ g.T
    return 0.5 * (cov + cov.T)
