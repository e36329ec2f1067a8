"""
The LM of Sec. 10.7 (Steps 1-10) for F on the Lie algebra.

``F = U diag(cos phi, sin phi, 0) V^T`` (Eqs. (10.64)-(10.65)) with U and
V updated on the Lie algebra, ``U <- exp([w_U]x) U``, ``V <- exp([w_V]x)
V`` (Eq. (10.79)), and phi additively; the Sampson residuals and their
exact Jacobian are sampson.py's.  ``levenberg_marquardt`` runs from one
start, ``best_of_two_starts`` from the 8-point start and from USAC's F.
epipolar.py's docstring lists the decisions where the section is silent.
"""

import numpy as np

from lie_registration.estimation import so3
from lie_registration.estimation.similarity import lm_solve
from lie_registration.vision.epipolar_robust import magsac
from lie_registration.vision.hartley import compose, rank_two
from lie_registration.vision.sampson import sampson


def svd_jacobian(u: np.ndarray, v: np.ndarray, phi: float) -> np.ndarray:
    """
    Return dvec(F)/d(w_U, w_V, phi) (9x7), Eqs. (10.69)-(10.71).

    ``F_U`` and ``F_V`` of Eq. (10.70), read off ``Delta F = A(w_U) F +
    F A(w_V)^T`` (Eq. (10.67) with Delta V = A(w_V) V), and theta_phi of
    Eq. (10.71), ``U diag(-sin phi, cos phi, 0) V^T``.
    """
    f = compose(u, phi, v)
    fu = np.einsum("kij,jl->ilk", _GENERATORS, f)        # A(e_k) F
    fv = np.einsum("ij,klj->ilk", f, _GENERATORS)        # F A(e_k)^T
    theta = (u[:, :2] * [-np.sin(phi), np.cos(phi)]) @ v[:, :2].T
    return np.column_stack([fu.reshape(9, 3), fv.reshape(9, 3),
                            theta.ravel()])


def _rotate(w: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Return ``exp([w]x) m`` (OpenCV's Rodrigues: the same formula, in C)."""
    import cv2

    return cv2.Rodrigues(np.ascontiguousarray(w, dtype=np.float64))[0] @ m


_GENERATORS = so3.hat(np.eye(3))        # A(e_1), A(e_2), A(e_3)


def best_of_two_starts(x1, x2, frame, z1, z2, first, max_iterations,
                       ftol, xtol):
    """
    Return the better of LM from the 8-point start and from USAC's F.

    The 8-point start's rank-2 projection can be far off when the scene
    leaves F weak; LM from it then ended in a local minimum with 6 times
    the Sampson error in 2 of 400 trials of a shallow scene
    (benchmarks/bench_fundamental.py).  USAC's F (a minimal-sample start,
    0.6 ms) is a second start; LM runs from it unless it starts at more
    than 1.5 times the first minimum.  The iterations of both are counted.
    """
    fmat, _ = magsac(x1, x2, 2.0)
    if fmat is None:
        return first
    f_int = frame.fundamental_to_internal(fmat)
    f_int /= np.linalg.norm(f_int)
    if not sampson(f_int, z1, z2, frame.f0).cost < 1.5 * first[1]:
        return first
    second = levenberg_marquardt(z1, z2, frame.f0, f_int, max_iterations,
                                 ftol, xtol)
    best = second if second[1] < first[1] else first
    return best[:2] + (first[2] + second[2],) + best[3:]


def levenberg_marquardt(x1, x2, f0, f_start, max_iterations, ftol, xtol):
    """
    Sec. 10.7, Steps 1-10; returns (F, J, iterations, converged, why).

    The SVD form loses a direction at equal singular values (phi = pi/4),
    and a sideways camera motion gives nearly equal ones in any isotropic
    image frame; there LM crawled (30 iterations at a ratio of 0.57 on a
    real pair).  So U, V and phi parameterize ``F_p = F N`` with the fixed
    ``N = V0 diag(1, rho, 1) V0^T`` of the start ``U0 diag(s1, s2, 0)
    V0^T``, ``rho = tan(pi/8) s1 / s2``: the start has phi = pi/8, as far
    from pi/4 as from the rank-1 end phi = 0.  J is evaluated at
    ``F = F_p N^-1`` (the Sampson error does not depend on F's scale).
    """
    u0, s0, v0t = np.linalg.svd(f_start)
    rho = np.tan(np.pi / 8) * s0[0] / max(s0[1], 1e-300)
    n_inv = v0t.T @ np.diag([1.0, 1.0 / rho, 1.0]) @ v0t
    chain = np.kron(np.eye(3), n_inv.T)         # vec(F_p N^-1) = chain vec
    u, phi, v = rank_two(f_start @ np.linalg.inv(n_inv))         # Step 1

    def evaluate(u, phi, v):
        raw = compose(u, phi, v) @ n_inv
        norm = np.linalg.norm(raw)
        fmat = raw / norm
        return fmat, sampson(fmat, x1, x2, f0), chain / norm

    fmat, cur, dchain = evaluate(u, phi, v)
    floor = 1e-28 * len(x1) * f0 ** 2
    c_rel = 1e-4
    iterations, converged, reason = 0, False, "iteration limit"
    while iterations < max_iterations:
        jac = cur.jacobian @ dchain                # dr / dvec(F_p)
        grad9 = jac.T @ cur.residuals              # Step 2 (exact gradient)
        gn9 = jac.T @ jac
        g_mat = svd_jacobian(u, v, phi)            # Step 3
        grad = g_mat.T @ grad9                     # Step 4, Eq. (10.73)
        hess = g_mat.T @ gn9 @ g_mat               # Eq. (10.77)
        scale = max(float(np.trace(hess)) / 7.0, 1e-300)
        while True:
            step = lm_solve(hess + c_rel * scale * np.eye(7), -grad)  # Step 5
            u_new = _rotate(step[:3], u)                           # Step 6
            v_new = _rotate(step[3:6], v)
            phi_new = phi + step[6]
            f_new, new, d_new = evaluate(u_new, phi_new, v_new)    # Steps 7-8
            same = abs(new.cost - cur.cost) <= ftol * cur.cost + floor
            if new.cost < cur.cost or same:
                break
            c_rel *= 10.0                                          # Step 9
            if c_rel > 1e16:
                new = None
                break
        if new is None:
            converged = bool(np.linalg.norm(grad) <= 1e-8 * (1 + cur.cost)
                             * np.sqrt(scale))
            reason = "no decrease of J at any damping"
            break
        moved = float(np.linalg.norm(f_new - fmat))
        u, v, phi, fmat, cur, dchain = (u_new, v_new, phi_new, f_new, new,
                                        d_new)                     # Step 10
        iterations += 1
        if same:
            converged, reason = True, "relative change of J below ftol"
            break
        if moved <= xtol:
            converged, reason = True, "change of F below xtol"
            break
        c_rel /= 10.0
    return fmat, cur.cost, iterations, converged, reason
