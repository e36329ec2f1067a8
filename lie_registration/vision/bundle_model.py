"""
The unknowns of bundle adjustment and how a step moves them (Sec. 10.8).

``State`` holds the cameras (world-to-camera rotations, lens centres,
intrinsics) and the points during the iterations; ``Model`` fixes one
screened problem's layout (which intrinsics are unknowns, the gauge, the
sparsity) and gives the residuals, the normal equations and the update
``R <- exp([dw]x) R`` (Eqs. (10.88)-(10.89)).  Each runs a compiled
kernel (kernels.py) or its numpy twin (cameras.py, schur.py).

Gauge (bundle.py's module docstring says what each choice holds): the
held unknowns get zero Jacobian columns (``fixed``); in the paper gauge
camera 1's centre moves in the tangent plane of the sphere about camera
0 (``basis``) and is put back on it after each step.
"""

import math

import numpy as np

from lie_registration.estimation import so3
from lie_registration.vision import cameras, kernels, schur_kernels
from lie_registration.vision.bundle_screen import BundleInputError
from lie_registration.vision.problem import BundleProblem
from lie_registration.vision.schur import (damping_terms, Normal, Pattern,
                                           normal_equations, ReducedSystem)


class State:
    """Camera and point unknowns during the iterations."""

    def __init__(self, prob: BundleProblem):
        """
        Start from a screened problem (world-to-camera in the file).

        The rotations start on SO(3): a file's are rotations to its printed
        digits only (Bundler's, 8e-12 off orthonormal), and the updates
        ``exp([dw]x) R`` would carry that shear along as if it were data.
        """
        self.rw = so3.project(prob.rotations)         # world to camera
        self.center = prob.camera_centers()
        self.intr = np.column_stack([prob.focal, prob.k1, prob.k2,
                                     prob.principal_point])
        self.points = prob.points.copy()

    def copy(self) -> "State":
        """Return an independent copy."""
        new = object.__new__(State)
        new.rw, new.center = self.rw.copy(), self.center.copy()
        new.intr, new.points = self.intr.copy(), self.points.copy()
        return new


_INTR_COLUMN = {"focal": [0], "k1": [1], "k2": [2], "principal_point": [3, 4]}


class Model:
    """Residuals, Jacobians and updates of one screened problem."""

    def __init__(self, prob: BundleProblem, intrinsics, gauge: str):
        """Fix the layout: intrinsic columns, gauge, sparsity."""
        self.source = prob
        self.offsets = prob.offsets
        self.cam = np.ascontiguousarray(prob.camera_index, dtype=np.int64)
        self.pt = np.ascontiguousarray(prob.point_index, dtype=np.int64)
        self.obs = np.ascontiguousarray(prob.observations, dtype=np.float64)
        self.sign = cameras.model_sign(prob.camera_model)
        self.intrinsics = intrinsics
        self.columns = [c for n in intrinsics for c in _INTR_COLUMN[n]]
        self.nc = 6 + len(self.columns)
        self.compiled = kernels.enabled()
        self._columns = np.array(self.columns, dtype=np.int64)
        self._offsets = (np.zeros((0, 3)) if self.offsets is None
                         else np.ascontiguousarray(self.offsets, float))
        self.tmap = np.tile(np.eye(3), (prob.n_cameras, 1, 1))
        self.gauge = gauge
        self.pattern = Pattern(self.cam, self.pt, prob.n_cameras,
                               prob.n_points, self.nc)
        self.fixed = np.zeros((prob.n_cameras, self.nc))
        self.basis = None
        self.rig = prob.offsets is not None and bool(np.any(prob.offsets))
        if gauge == "camera0":
            if not self.rig:
                raise BundleInputError(
                    "gauge 'camera0' leaves the scale free: it is for "
                    "problems whose offsets (a stereo rig) fix the scale; "
                    "use 'paper' or 'free'")
            self.fixed[0, :6] = 1.0
        if gauge == "paper":
            self.fixed[0, :6] = 1.0
            self.fixed[1, 5] = 1.0
            self._start = prob.camera_centers()[:2]
            base = self._start[1] - self._start[0]
            self.distance = float(np.linalg.norm(base))
            if not self.distance > 0:
                raise BundleInputError(
                    "gauge 'paper' needs distinct centres of cameras 0 and "
                    "1 (they coincide); use gauge='free'")
            self._set_basis(base)
        self.free = 1.0 - self.fixed

    def _set_basis(self, base: np.ndarray) -> None:
        """Camera 1's translation unknowns: two tangent directions, 0."""
        bx, by, bz = (float(v) for v in base)
        norm = math.sqrt(bx * bx + by * by + bz * bz)
        nx, ny, nz = bx / norm, by / norm, bz / norm
        # u1 = n x a, a the axis least aligned with n; u2 = n x u1.
        k = min(range(3), key=lambda i: abs((nx, ny, nz)[i]))
        ax, ay, az = (1.0 if k == 0 else 0.0, 1.0 if k == 1 else 0.0,
                      1.0 if k == 2 else 0.0)
        ux, uy, uz = ny * az - nz * ay, nz * ax - nx * az, nx * ay - ny * ax
        un = math.sqrt(ux * ux + uy * uy + uz * uz)
        ux, uy, uz = ux / un, uy / un, uz / un
        self.basis = np.array([[ux, ny * uz - nz * uy, 0.0],
                               [uy, nz * ux - nx * uz, 0.0],
                               [uz, nx * uy - ny * ux, 0.0]])
        self.tmap[1] = self.basis

    def residuals(self, s: State):
        """
        Return predicted minus observed pixels (M, 2), and intermediates.

        The intermediates (cameras.project's) are None when the compiled
        kernel ran; ``linearize`` then recomputes what it needs.
        """
        if self.compiled:
            out = np.empty(self.obs.shape)
            kernels.residuals(s.rw, s.center, s.intr, s.points, self.cam,
                              self.pt, self.obs, self.sign, self._offsets,
                              out)
            return out, None
        c = self.cam
        x, parts = cameras.project(
            s.rw[c], s.center[c], s.intr[c, 0], s.intr[c, 1], s.intr[c, 2],
            s.intr[c, 3:5], s.points[self.pt], self.sign, self.offsets)
        return x - self.obs, parts

    def linearize(self, s: State, res, parts) -> Normal:
        """Return the normal equations at s (gauge applied)."""
        if self.compiled and parts is None:
            n_cam, nc, n_pts = len(self.fixed), self.nc, self.pattern.n_pts
            out = Normal(np.zeros((n_cam, nc, nc)), np.zeros((n_pts, 3, 3)),
                         np.empty((len(self.cam), nc, 3)),
                         np.zeros((n_cam, nc)), np.zeros((n_pts, 3)),
                         self.fixed)
            kernels.normal_equations(
                s.rw, s.center, s.intr, s.points, self.cam, self.pt, res,
                self.sign, self._offsets, self._columns, self.tmap,
                self.free, out.u, out.v, out.w, out.g_c, out.g_p)
            return out
        j_cam, j_pt = self.jacobians(s, parts)
        return normal_equations(self.pattern, res, j_cam, j_pt, self.fixed)

    def jacobians(self, s: State, parts=None):
        """Return d(residual)/d(camera unknowns) and /d(point), gauge applied."""
        c = self.cam
        if parts is None:
            parts = cameras.project(
                s.rw[c], s.center[c], s.intr[c, 0], s.intr[c, 1],
                s.intr[c, 2], s.intr[c, 3:5], s.points[self.pt], self.sign,
                self.offsets)[1]
        j_cam, j_pt = cameras.jacobians(
            s.rw[c], s.intr[c, 0], s.intr[c, 1], s.intr[c, 2], self.sign,
            parts, self.intrinsics)
        if self.gauge == "paper":
            one = c == 1
            j_cam[one, :, 3:6] = j_cam[one, :, 3:6] @ self.basis
        if self.gauge != "free":
            j_cam *= 1.0 - self.fixed[c][:, None, :]
        return j_cam, j_pt

    def update(self, s: State, d_cam: np.ndarray, d_pt: np.ndarray
               ) -> State:
        """Return the state moved by a step (rotations on the Lie algebra)."""
        if self.compiled:
            new = object.__new__(State)
            new.rw, new.center = np.empty_like(s.rw), np.empty_like(s.center)
            new.intr, new.points = np.empty_like(s.intr), \
                np.empty_like(s.points)
            kernels.update_state(s.rw, s.center, s.intr, s.points, d_cam,
                                 d_pt, self._columns, self.tmap, new.rw,
                                 new.center, new.intr, new.points)
            self._onto_sphere(new)
            return new
        new = s.copy()
        d_cam = d_cam.copy()
        if self.gauge == "paper":
            d_cam[1, 3:6] = self.basis @ d_cam[1, 3:6]
        # R <- exp([dw]x) R for R camera-to-world: Rw <- Rw exp(-[dw]x).
        new.rw = s.rw @ so3.exp(-d_cam[:, 0:3])
        new.center = s.center + d_cam[:, 3:6]
        self._onto_sphere(new)
        new.intr[:, self.columns] += d_cam[:, 6:]
        new.points = s.points + d_pt
        return new

    def _onto_sphere(self, s: State) -> None:
        """Put camera 1 back onto the sphere about camera 0 (paper gauge)."""
        if self.gauge == "paper":
            base = s.center[1] - s.center[0]
            s.center[1] = s.center[0] + \
                base * (self.distance / np.linalg.norm(base))

    def trial(self, s: State, normal: Normal, damping: float, mode: str):
        """
        Return (moved state, its residuals, its E) of one LM trial.

        Steps 3-5: the damped system (schur.ReducedSystem), its solution
        and the update; E is inf when the damped S is not positive
        definite.  A dense S on the compiled path is one kernel call.
        """
        pat = self.pattern
        if self.compiled and pat.blocks.solver == "dense":
            d_u, d_v = damping_terms(normal, damping, mode)
            new = object.__new__(State)
            new.rw, new.center = np.empty_like(s.rw), np.empty_like(s.center)
            new.intr, new.points = np.empty_like(s.intr), \
                np.empty_like(s.points)
            res = np.empty(self.obs.shape)
            cost = schur_kernels.dense_trial(
                normal.u, normal.v, normal.w, normal.g_c, normal.g_p,
                d_u + self.fixed, d_v, self.cam, self.pt, pat.by_pt,
                pat.pt_starts, pat.blocks.block_ptr, pat.blocks.block_col,
                pat.blocks.block_row,
                s.rw, s.center, s.intr, s.points, self._columns, self.tmap,
                self.distance if self.gauge == "paper" else 0.0, self.obs,
                self.sign, self._offsets, new.rw, new.center, new.intr,
                new.points, res)
            return new, res, cost
        try:
            d_cam, d_pt = ReducedSystem(pat, normal, damping, mode).step()
        except (np.linalg.LinAlgError, RuntimeError):
            return s, None, np.inf       # numerically indefinite
        new = self.update(s, d_cam, d_pt)
        res, _ = self.residuals(new)
        flat = res.ravel()
        return new, res, float(flat @ flat)

    def moved_basis(self, s: State) -> None:
        """Re-centre camera 1's tangent plane at the current state."""
        if self.gauge == "paper":
            self._set_basis(s.center[1] - s.center[0])

    def problem(self, s: State, prob: BundleProblem) -> BundleProblem:
        """Return the problem with the state's values."""
        return prob.with_parameters(
            rotations=s.rw, translations=-np.einsum("cij,cj->ci", s.rw,
                                                    s.center),
            focal=s.intr[:, 0], k1=s.intr[:, 1], k2=s.intr[:, 2],
            principal_point=s.intr[:, 3:5], points=s.points)
