"""
The Sampson error of Eq. (10.62) as residuals, with their exact Jacobian.

For image vectors ``x_a = (x/f0, y/f0, 1)`` and ``x'_a`` (Eq. (10.63)) the
Sampson error is ``J = 1/2 sum_a r_a^2`` with the residual in pixels::

    r_a = f0 (x_a, F x'_a) / sqrt(||P_k F x'_a||^2 + ||P_k F^T x_a||^2)

The denominator is the variance of ``(x_a, F x'_a)`` under unit pixel noise
(divided by f0^2); Eq. (10.62) as printed has ``P_k F^T x'_a`` in its second
term, a misprint (test/vision/test_epipolar_equations.py shows it).  For
independent isotropic Gaussian noise of sigma pixels each r_a has variance
sigma^2 to first order, so ``2 J / (N - 7)`` estimates sigma^2.

Matrices are flattened row-major: ``vec(F) = (F11, F12, ..., F33)``.  The
Jacobian here is the exact one, the derivative of the denominator
included.  Eq. (10.74) leaves it out (it is of the order of the residual);
with it the gradient ``sum r_a dr_a/dF`` is exactly that of J, so LM
converges to the minimum of Eq. (10.62) itself.
"""

from dataclasses import dataclass

import numpy as np

_PK = np.array([1.0, 1.0, 0.0])   # the diagonal of P_k, Eq. (10.63)
_TINY = np.finfo(float).tiny


@dataclass
class Sampson:
    """Residuals (N,) in pixels and their Jacobian (N, 9) at one F."""

    residuals: np.ndarray
    jacobian: np.ndarray
    denominator: np.ndarray

    @property
    def cost(self) -> float:
        """Return J = 1/2 sum r_a^2 (pixels^2), Eq. (10.62)."""
        return 0.5 * float(self.residuals @ self.residuals)


def epipolar_values(fmat: np.ndarray, x1: np.ndarray, x2: np.ndarray):
    """Return (e, P_k F x2, P_k F^T x1, denominator) for (N, 3) vectors."""
    n1 = (x2 @ fmat.T) * _PK
    n2 = (x1 @ fmat) * _PK
    e = np.einsum("ni,ni->n", x1, x2 @ fmat.T)
    denom = np.einsum("ni,ni->n", n1, n1) + np.einsum("ni,ni->n", n2, n2)
    # A point pair at both epipoles has no epipolar line (denominator 0);
    # its residual is then 0 / tiny = 0 instead of NaN.
    return e, n1, n2, np.maximum(denom, _TINY)


def residuals(fmat: np.ndarray, x1: np.ndarray, x2: np.ndarray,
              f0: float) -> np.ndarray:
    """Return the Sampson residuals r_a (pixels) of Eq. (10.62)."""
    e, _, _, denom = epipolar_values(fmat, x1, x2)
    return f0 * e / np.sqrt(denom)


def sampson(fmat: np.ndarray, x1: np.ndarray, x2: np.ndarray,
            f0: float) -> Sampson:
    """
    Return residuals and their exact Jacobian with respect to vec(F).

    ``dr/dF = f0 (xi / sqrt(d) - e / (2 d^1.5) dd/dF)`` with
    ``xi = vec(x x'^T)`` (the numerator's derivative, Eq. (10.74)) and
    ``dd/dF = 2 vec((P_k F x') x'^T + x (P_k F^T x)^T)``.
    """
    e, n1, n2, denom = epipolar_values(fmat, x1, x2)
    root = np.sqrt(denom)
    with np.errstate(over="ignore", invalid="ignore"):
        slope = 0.5 * e / (denom * root)
    slope[~np.isfinite(slope)] = 0.0
    xi = (x1[:, :, None] * x2[:, None, :]).reshape(-1, 9)
    dd = 2.0 * (n1[:, :, None] * x2[:, None, :]
                + x1[:, :, None] * n2[:, None, :]).reshape(-1, 9)
    jac = f0 * (xi / root[:, None] - slope[:, None] * dd)
    return Sampson(f0 * e / root, jac, denom)
