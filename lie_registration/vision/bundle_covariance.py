"""
Covariances of bundle adjustment from the Gauss-Newton matrix (Sec. 10.8).

At the solution, the covariance of the unknowns is ``sigma^2 H^-1`` with
``H = J^T J`` the Gauss-Newton matrix of Eq. (10.87) (halved) and sigma the
pixel noise (bundle.py reports sigma_hat).  Through the Schur complement
of schur.py, with ``T = W V^-1`` and ``S = U - W V^-1 W^T``::

    cameras:         S^-1
    point alpha:     V_a^-1 + sum_{m, m' sees a} T_m^T [S^-1]_{c(m) c(m')} T_m'

(the point block of the block inverse), computed for chunks of points from
``S^-1 T``.  That is the covariance in the paper's gauge (camera 0 and the
distance of cameras 0-1 held; their rows are zero).

For ``gauge="free"`` the same matrix is projected onto the inner-constraint
gauge of the points: with N the 7 infinitesimal similarities (6 motions
when a stereo rig's offsets fix the scale) of the world
(rotation, translation, scale) acting on every unknown and A their point
rows, ``P = I - N (A^T N)^-1 A^T`` removes the gauge null space so that the
reported errors keep the points' centroid, orientation and scale.  Any
fixed-gauge covariance gives the same ``P Sigma P^T`` (they differ by
terms in N, which P annihilates).
"""

from typing import Tuple

import numpy as np

from lie_registration.errors import LieRegistrationError
from lie_registration.estimation import so3
from lie_registration.vision.schur import ReducedSystem

# Beyond this many camera unknowns the dense S^-1 would not fit (~290 MB).
MAX_CAMERA_UNKNOWNS = 6000
# Points per chunk when forming S^-1 T.
CHUNK = 2000


class CovarianceSizeError(LieRegistrationError, ValueError):
    """Too many camera unknowns for the dense inverse of S."""


def _camera_maps(model, n_cam: int) -> np.ndarray:
    """Return per-camera maps from solver unknowns to (w, t, intrinsics)."""
    maps = np.tile(np.eye(model.nc), (n_cam, 1, 1))
    if model.basis is not None:
        maps[1, 3:6, 3:6] = model.basis
    return maps


def _gauge_null_space(state, n_cam: int, nc: int, n_pts: int
                      ) -> Tuple[np.ndarray, np.ndarray]:
    """Return N's camera rows (C, nc, 7) and point rows (P, 3, 7)."""
    cam = np.zeros((n_cam, nc, 7))
    cam[:, 0:3, 0:3] = np.eye(3)                       # dw = dtheta
    cam[:, 3:6, 0:3] = -so3.hat(state.center)          # dtheta x t
    cam[:, 3:6, 3:6] = np.eye(3)
    cam[:, 3:6, 6] = state.center
    pts = np.zeros((n_pts, 3, 7))
    pts[:, :, 0:3] = -so3.hat(state.points)
    pts[:, :, 3:6] = np.eye(3)
    pts[:, :, 6] = state.points
    return cam, pts


def covariances(model, state, sigma2: float
                ) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return the camera (C, nc, nc) and point (P, 3, 3) covariances.

    ``model`` and ``state`` are bundle.py's at the solution, ``sigma2`` the
    pixel variance that scales ``H^-1``.  Computed in the paper's gauge,
    then projected for the free gauge (module docstring).
    """
    from lie_registration.vision.bundle import _Model
    prob = model.problem(state, model.source)
    # A fixed gauge to invert in: the model's own, or for "free" the
    # paper's (the stereo rig's camera0 when offsets fix the scale).
    fixed_gauge = model.gauge if model.gauge != "free" else \
        ("camera0" if model.rig else "paper")
    paper = _Model(prob, model.intrinsics, fixed_gauge)
    n_cam, nc = prob.n_cameras, paper.nc
    if n_cam * nc > MAX_CAMERA_UNKNOWNS:
        raise CovarianceSizeError(
            f"{n_cam * nc} camera unknowns: the dense inverse of the reduced "
            f"camera system needs at most {MAX_CAMERA_UNKNOWNS}")
    res, parts = paper.residuals(state)
    system = ReducedSystem(paper.pattern, paper.linearize(state, res, parts),
                           0.0)
    s_inv = system.solve_cameras(np.eye(system.size))
    free = ~paper.fixed.astype(bool).ravel()
    s_inv *= free[:, None] * free[None, :]
    maps = _camera_maps(paper, n_cam)
    blocks = s_inv.reshape(n_cam, nc, n_cam, nc)[np.arange(n_cam), :,
                                                 np.arange(n_cam), :]
    cam_cov = maps @ blocks @ maps.transpose(0, 2, 1)
    pt_cov = _point_blocks(paper.pattern, system, s_inv)
    if model.gauge == "free":
        cam_cov, pt_cov = _free_gauge(paper, system, s_inv, maps, state,
                                      cam_cov, pt_cov)
    cam_cov = 0.5 * (cam_cov + cam_cov.transpose(0, 2, 1))
    pt_cov = 0.5 * (pt_cov + pt_cov.transpose(0, 2, 1))
    return sigma2 * cam_cov, sigma2 * pt_cov


def _point_blocks(pattern, system, s_inv: np.ndarray) -> np.ndarray:
    """Return the point blocks V^-1 + T^T S^-1 T, (P, 3, 3)."""
    out = system.v_inv.copy()
    n_cam, nc = pattern.n_cam, pattern.nc
    for lo in range(0, pattern.n_pts, CHUNK):
        hi = min(lo + CHUNK, pattern.n_pts)
        obs = pattern.by_pt[pattern.pt_starts[lo]:
                            pattern.pt_starts[hi] if hi < pattern.n_pts
                            else len(pattern.pt)]
        t_cols = pattern.scatter(system.t[obs], n_cam, hi - lo,
                                 pattern.cam[obs], pattern.pt[obs] - lo)
        y = s_inv @ t_cols
        y = y.reshape(n_cam, nc, hi - lo, 3)[pattern.cam[obs], :,
                                             pattern.pt[obs] - lo, :]
        contrib = np.einsum("mip,miq->mpq", system.t[obs], y)
        starts = pattern.pt_starts[lo:hi] - pattern.pt_starts[lo]
        out[lo:hi] += np.add.reduceat(contrib, starts, axis=0)
    return out


def _free_gauge(paper, system, s_inv, maps, state, cam_cov, pt_cov):
    """Project the paper-gauge covariances onto the points' inner gauge."""
    pattern = paper.pattern
    n_cam, n_pts, nc = pattern.n_cam, pattern.n_pts, pattern.nc
    n_c, n_p = _gauge_null_space(state, n_cam, nc, n_pts)
    if paper.rig:                        # the rig's baseline fixes scale
        n_c, n_p = n_c[..., :6], n_p[..., :6]
    # M = Sigma A with A = N's point rows: solve H x = (0; A_p) by Schur.
    k_dim = n_p.shape[2]
    x_c = (s_inv @ -pattern.times_w(system.t, n_p).reshape(-1, k_dim)
           ).reshape(n_cam, nc, k_dim)
    back = n_p - pattern.times_wt(system.normal.w, x_c)
    x_p = np.einsum("pij,pjk->pik", system.v_inv, back)
    m_c = maps @ x_c
    k = np.linalg.inv(np.einsum("pia,pib->ab", n_p, n_p))
    g = np.einsum("pia,pib->ab", n_p, x_p)
    kgk = k @ g @ k.T

    def project(cov, n, m):
        nk = n @ k
        return cov - nk @ m.transpose(0, 2, 1) - m @ nk.transpose(0, 2, 1) \
            + n @ kgk @ n.transpose(0, 2, 1)

    return project(cam_cov, n_c, m_c), project(pt_cov, n_p, x_p)
