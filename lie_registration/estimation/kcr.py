"""
The KCR lower bound on the covariance of any unbiased estimate of (w, t, s).

Kanatani's bound (Kanatani 1996; N&K ref. [15]): ``V[theta] >= sigma^2
(sum_a J_a^T W_a J_a)^-1`` at the true values.  The ML estimator attains it
to first order (test/estimation/test_kcr.py); benchmarks compare with it.
"""

import numpy as np

from lie_registration.estimation.checks import (as_covariances, as_points,
                                                check_model,
                                                EstimationInputError)
from lie_registration.estimation.problem import (gauss_newton_hessian,
                                                 inverse_on, Problem)


def kcr_bound(source, rotation, scale: float = 1.0, source_cov=None,
              target_cov=None, *, model: str = "similarity",
              noise_level: float = 1.0) -> np.ndarray:
    """
    KCR lower bound on the 7x7 covariance of (w, t, s).

    ``V[theta] >= sigma^2 (sum_a J_a^T W_a J_a)^-1`` evaluated at the true
    source points, true R and s, with ``W_a`` of Eq. (8) (Kanatani 1996;
    N&K ref. [15]).  The translation does not enter.  ``source_cov`` and
    ``target_cov`` are normalized covariances; ``noise_level`` is sigma.
    Fixed parameters of the model have zero rows and columns.
    """
    idx = np.asarray(check_model(model))
    src = as_points(source, "source")
    n = src.shape[0]
    r = np.asarray(rotation, dtype=float)
    prob = Problem(src, src, as_covariances(source_cov, n, "source_cov"),
                   as_covariances(target_cov, n, "target_cov"),
                   centre=(model != "rotation"))
    ev = prob.evaluate(r, np.zeros(3), scale)
    if ev is None:
        raise EstimationInputError("s^2 R V R^T + V' is singular")
    cov, _, _ = inverse_on(gauss_newton_hessian(ev.q, ev.w6, scale), idx,
                           prob, r)
    g = prob.parameter_jacobian(r, scale)
    return noise_level ** 2 * (g @ cov @ g.T)
