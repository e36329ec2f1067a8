"""
Bundle adjustment on the Lie algebra (Kanatani, Sec. 10.8).

``bundle_adjust(problem)`` minimizes the reprojection error of Eq. (10.83)
over every camera (rotation, lens centre, chosen intrinsics) and point by
Levenberg-Marquardt as the paper's steps 1-6: Gauss-Newton second
derivatives (10.87), camera rotations updated as ``R <- exp([dw]x) R``
(Eqs. (10.88)-(10.89), cameras.py), the linear system (10.90) solved by the
Schur complement on the point blocks (schur.py).  The cost is in pixels,
``E = sum |x_pred - x_obs|^2`` (Eq. (10.83) times f0^2).

Gauge (the world frame and scale are not observable; a stated choice):

* ``"paper"`` (default): the first camera is held where it is (it defines
  the world) and the distance between the first two lens centres is held
  at its starting value (the paper's unit distance, in the problem's own
  units; the result stays in the input frame).  Camera 1's centre moves on
  that sphere (two unknowns in its tangent plane).
* ``"camera0"``: the first camera alone is held, for problems whose
  scale is observed: stereo rigs, whose second camera is an observation
  offset (formats.py's ``offsets``).
* ``"free"``: every unknown is free; the LM damping keeps the steps
  finite.  Covariances are then reported in the inner-constraint gauge of
  the points (their centroid, orientation and scale held: the similarity
  a later registration of the cloud estimates), bundle_covariance.py.

Bad input (``BundleInputError`` unless dropped; ``result.dropped`` counts):
NaN / Inf observations are dropped; points seen by fewer than two cameras
(a rig's offset camera counts as one) are dropped with their observations;
cameras left with no observation are dropped; a point behind a camera
raises (``behind="drop"`` drops those observations instead); a view graph
in several pieces raises, naming them.
"""

import time
from functools import cached_property
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from threadpoolctl import threadpool_limits

from lie_registration.errors import LieRegistrationError
from lie_registration.estimation import so3
from lie_registration.vision import cameras
from lie_registration.vision.problem import BundleProblem
from lie_registration.vision.schur import (Normal, Pattern, ReducedSystem,
                                           normal_equations)

GAUGES = ("paper", "free", "camera0")


class BundleInputError(LieRegistrationError, ValueError):
    """A bundle-adjustment problem that cannot be adjusted; says why."""


def _screen(problem: BundleProblem, behind: str):
    """Return (clean problem, camera ids, point ids, dropped counts)."""
    if behind not in ("raise", "drop"):
        raise BundleInputError(f"behind must be 'raise' or 'drop', got "
                               f"{behind!r}")
    dropped = dict(nonfinite_observations=0, behind_camera=0,
                   points_fewer_than_two_views=0, cameras_without_views=0)
    bad_f = ~(problem.focal > 0)
    if bad_f.any():
        c = int(np.argmax(bad_f))
        raise BundleInputError(f"focal[{c}] = {problem.focal[c]:g}: focal "
                               f"lengths must be > 0 (drop unregistered "
                               f"cameras first)")
    for name in ("points", "translations", "rotations"):
        arr = getattr(problem, name)
        if not np.isfinite(arr).all():
            i = int(np.argmax(~np.isfinite(arr.reshape(len(arr), -1)
                                           ).all(axis=1)))
            raise BundleInputError(f"{name}[{i}] is not finite")
    keep = np.isfinite(problem.observations).all(axis=1)
    dropped["nonfinite_observations"] = int((~keep).sum())
    front = cameras.model_sign(problem.camera_model) * \
        problem.in_camera()[:, 2] > 0
    if behind == "raise" and not front[keep].all():
        m = int(np.flatnonzero(keep & ~front)[0])
        raise BundleInputError(
            f"point {problem.point_index[m]} is behind camera "
            f"{problem.camera_index[m]} (observation {m}; "
            f"{int((keep & ~front).sum())} such observations; "
            f"behind='drop' drops them)")
    dropped["behind_camera"] = int((keep & ~front).sum())
    keep &= front
    cam, pt = problem.camera_index, problem.point_index
    view = cam            # a rig's offset cameras are views of their own
    if problem.offsets is not None:
        _, group = np.unique(problem.offsets, axis=0, return_inverse=True)
        view = cam * (int(group.max()) + 1) + group.ravel()
    while True:           # dropping points can empty a camera, and back
        pairs = np.unique(np.column_stack([pt[keep], view[keep]]), axis=0)
        views = np.bincount(pairs[:, 0], minlength=problem.n_points)
        few = keep & (views[pt] < 2)
        if not few.any():
            break
        keep &= ~few
    used_pts = np.unique(pt[keep])
    used_cams = np.unique(cam[keep])
    dropped["points_fewer_than_two_views"] = problem.n_points - len(used_pts)
    dropped["cameras_without_views"] = problem.n_cameras - len(used_cams)
    if len(used_cams) < 2:
        raise BundleInputError(f"need at least two cameras that share "
                               f"points; {len(used_cams)} left after "
                               f"screening ({dropped})")
    cam_new = np.full(problem.n_cameras, -1)
    cam_new[used_cams] = np.arange(len(used_cams))
    pt_new = np.full(problem.n_points, -1)
    pt_new[used_pts] = np.arange(len(used_pts))
    c_idx, p_idx = cam_new[cam[keep]], pt_new[pt[keep]]
    _check_connected(c_idx, p_idx, len(used_cams), len(used_pts), used_cams)
    pp = problem.principal_point[used_cams]
    clean = BundleProblem(
        problem.rotations[used_cams], problem.translations[used_cams],
        problem.focal[used_cams], problem.points[used_pts], c_idx, p_idx,
        problem.observations[keep], k1=problem.k1[used_cams],
        k2=problem.k2[used_cams], principal_point=pp,
        camera_model=problem.camera_model, name=problem.name,
        offsets=None if problem.offsets is None else problem.offsets[keep])
    return clean, used_cams, used_pts, dropped


def _check_connected(cam, pt, n_cam, n_pts, cam_ids) -> None:
    """Raise if the camera-point graph falls into several pieces."""
    graph = scipy.sparse.coo_matrix(
        (np.ones(len(cam)), (cam, n_cam + pt)),
        shape=(n_cam + n_pts, n_cam + n_pts))
    count, label = scipy.sparse.csgraph.connected_components(
        graph, directed=False)
    if count > 1:
        cam_label = label[:n_cam]
        sizes = np.bincount(cam_label, minlength=count)
        other = int(cam_ids[np.flatnonzero(cam_label != cam_label[0])[0]])
        raise BundleInputError(
            f"the view graph is disconnected: {count} groups of cameras "
            f"that share no point (cameras per group {sizes.tolist()}; "
            f"camera {other} is not linked to camera {int(cam_ids[0])}); "
            f"adjust each group on its own")


class _State:
    """Camera and point unknowns during the iterations."""

    def __init__(self, prob: BundleProblem):
        """Start from a screened problem (world-to-camera in the file)."""
        self.rw = prob.rotations.copy()               # world to camera
        self.center = prob.camera_centers()
        self.intr = np.column_stack([prob.focal, prob.k1, prob.k2,
                                     prob.principal_point])
        self.points = prob.points.copy()

    def copy(self) -> "_State":
        """Return an independent copy."""
        new = object.__new__(_State)
        new.rw, new.center = self.rw.copy(), self.center.copy()
        new.intr, new.points = self.intr.copy(), self.points.copy()
        return new


_INTR_COLUMN = {"focal": [0], "k1": [1], "k2": [2], "principal_point": [3, 4]}


class _Model:
    """Residuals, Jacobians and updates of one screened problem."""

    def __init__(self, prob: BundleProblem, intrinsics, gauge: str):
        """Fix the layout: intrinsic columns, gauge, sparsity."""
        self.source = prob
        self.offsets = prob.offsets
        self.cam, self.pt = prob.camera_index, prob.point_index
        self.obs = prob.observations
        self.sign = cameras.model_sign(prob.camera_model)
        self.intrinsics = intrinsics
        self.columns = [c for n in intrinsics for c in _INTR_COLUMN[n]]
        self.nc = 6 + len(self.columns)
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

    def _set_basis(self, base: np.ndarray) -> None:
        """Camera 1's translation unknowns: two tangent directions, 0."""
        n = base / np.linalg.norm(base)
        a = np.eye(3)[int(np.argmin(np.abs(n)))]     # least aligned axis
        u1 = np.cross(n, a)
        u1 /= np.linalg.norm(u1)
        self.basis = np.column_stack([u1, np.cross(n, u1), np.zeros(3)])

    def residuals(self, s: _State):
        """Return predicted minus observed pixels (M, 2), and intermediates."""
        c = self.cam
        x, parts = cameras.project(
            s.rw[c], s.center[c], s.intr[c, 0], s.intr[c, 1], s.intr[c, 2],
            s.intr[c, 3:5], s.points[self.pt], self.sign, self.offsets)
        return x - self.obs, parts

    def linearize(self, s: _State, res, parts) -> Normal:
        """Return the normal equations at s (gauge applied)."""
        c = self.cam
        j_cam, j_pt = cameras.jacobians(
            s.rw[c], s.intr[c, 0], s.intr[c, 1], s.intr[c, 2], self.sign,
            parts, self.intrinsics)
        if self.gauge == "paper":
            one = c == 1
            j_cam[one, :, 3:6] = j_cam[one, :, 3:6] @ self.basis
        if self.gauge != "free":
            j_cam *= 1.0 - self.fixed[c][:, None, :]
        return normal_equations(self.pattern, res, j_cam, j_pt, self.fixed)

    def update(self, s: _State, d_cam: np.ndarray, d_pt: np.ndarray
               ) -> _State:
        """Return the state moved by a step (rotations on the Lie algebra)."""
        new = s.copy()
        d_cam = d_cam.copy()
        if self.gauge == "paper":
            d_cam[1, 3:6] = self.basis @ d_cam[1, 3:6]
        # R <- exp([dw]x) R for R camera-to-world: Rw <- Rw exp(-[dw]x).
        new.rw = s.rw @ so3.exp(-d_cam[:, 0:3])
        new.center = s.center + d_cam[:, 3:6]
        if self.gauge == "paper":         # back onto the sphere exactly
            base = new.center[1] - new.center[0]
            new.center[1] = new.center[0] + \
                base * (self.distance / np.linalg.norm(base))
        new.intr[:, self.columns] += d_cam[:, 6:]
        new.points = s.points + d_pt
        return new

    def moved_basis(self, s: _State) -> None:
        """Re-centre camera 1's tangent plane at the current state."""
        if self.gauge == "paper":
            self._set_basis(s.center[1] - s.center[0])

    def problem(self, s: _State, prob: BundleProblem) -> BundleProblem:
        """Return the problem with the state's values."""
        return prob.with_parameters(
            rotations=s.rw, translations=-np.einsum("cij,cj->ci", s.rw,
                                                    s.center),
            focal=s.intr[:, 0], k1=s.intr[:, 1], k2=s.intr[:, 2],
            principal_point=s.intr[:, 3:5], points=s.points)


class BundleResult:
    """
    What bundle_adjust found, with uncertainties computed on first use.

    ``problem`` (the refined, screened problem), ``rms_reprojection_error``
    and ``initial_rms`` (px, per observation), ``cost`` (E, px^2),
    ``noise_level`` (sigma_hat = sqrt(E / (2 M - n)), px), ``iterations``,
    ``converged``, ``history`` (E per accepted iteration), ``gauge``,
    ``intrinsics`` (the free ones), ``camera_ids`` / ``point_ids`` (the
    input's indices of the kept cameras and points), ``dropped`` (counts),
    ``timing`` (s).  ``point_covariances`` (P, 3, 3) and
    ``camera_covariances`` (C, nc, nc; order w, t, intrinsics) are
    sigma_hat^2 times the inverse Gauss-Newton matrix in the chosen gauge
    (bundle_covariance.py).
    """

    def __init__(self, **fields):
        """Store the fields (see the class docstring)."""
        self.__dict__.update(fields)

    @cached_property
    def _covariances(self):
        from lie_registration.vision.bundle_covariance import covariances
        return covariances(self._model, self._state, self.noise_level ** 2)

    @property
    def point_covariances(self) -> np.ndarray:
        """Return each point's 3x3 covariance (world units^2), (P, 3, 3)."""
        return self._covariances[1]

    @property
    def camera_covariances(self) -> np.ndarray:
        """Return each camera's covariance of (w, t, intrinsics)."""
        return self._covariances[0]

    def cloud(self, frame_id: str = ""):
        """Return the points as a Cloud with their covariances (absolute)."""
        from lie_registration.clouds.cloud import Cloud
        return Cloud(self.problem.points, self.point_covariances,
                     frame_id=frame_id, covariance_kind="absolute",
                     attributes={"point_id": self.point_ids})


def bundle_adjust(problem: BundleProblem, *, intrinsics=None,
                  gauge: str = "paper", max_iterations: int = 100,
                  function_tolerance: float = 1e-10,
                  initial_damping: float = 1e-4, damping: str = "additive",
                  behind: str = "raise", blas_threads: int = 1
                  ) -> BundleResult:
    """
    Refine cameras and points by LM on the Lie algebra (module docstring).

    ``intrinsics``: which camera intrinsics are unknowns, a subset of
    ("focal", "k1", "k2", "principal_point"); default ("focal", "k1",
    "k2") for the "bal" model and none (calibrated) for "pinhole".  Stops
    when ``|E~ - E| <= function_tolerance * E`` (step 6) or after
    ``max_iterations`` accepted steps; ``initial_damping`` is step 1's c,
    added to the diagonal (``damping="additive"``, Eq. (10.90)) or
    multiplying it (``"multiplicative"``, Marquardt; schur.py).
    ``blas_threads`` limits BLAS threads while it runs (threadpoolctl).
    """
    with threadpool_limits(limits=blas_threads, user_api="blas"):
        return _adjust(problem, intrinsics, gauge, max_iterations,
                       function_tolerance, initial_damping, damping, behind)


def _adjust(problem, intrinsics, gauge, max_iterations, function_tolerance,
            initial_damping, damping, behind) -> BundleResult:
    """Run bundle_adjust's steps 1-6 (arguments as there)."""
    t0 = time.perf_counter()
    if not isinstance(problem, BundleProblem):
        raise BundleInputError(f"problem must be a BundleProblem, got "
                               f"{type(problem).__name__}")
    if gauge not in GAUGES:
        raise BundleInputError(f"gauge must be one of {GAUGES}, got "
                               f"{gauge!r}")
    try:
        names = cameras.check_intrinsics(intrinsics, problem.camera_model)
    except ValueError as err:
        raise BundleInputError(str(err)) from None
    prob, cam_ids, pt_ids, dropped = _screen(problem, behind)
    model = _Model(prob, names, gauge)
    state = _State(prob)
    res, parts = model.residuals(state)
    cost = float(np.sum(res * res))
    initial = cost
    history = [cost]
    if damping not in ("additive", "multiplicative"):
        raise BundleInputError(f"damping must be 'additive' or "
                               f"'multiplicative', got {damping!r}")
    mode, damping = damping, float(initial_damping)
    converged, iterations = False, 0
    t_setup = time.perf_counter() - t0
    while iterations < max_iterations:
        normal = model.linearize(state, res, parts)          # step 2
        while True:
            try:
                system = ReducedSystem(model.pattern, normal, damping, mode)
                d_cam, d_pt = system.step()                  # step 3
            except (np.linalg.LinAlgError, RuntimeError):
                t_cost = np.inf       # numerically indefinite: damp more
            else:
                trial = model.update(state, d_cam, d_pt)     # step 4
                t_res, t_parts = model.residuals(trial)
                t_cost = float(np.sum(t_res * t_res))        # step 5
            if np.isfinite(t_cost) and t_cost <= cost:
                break
            damping *= 10.0
            if damping > 1e16:
                break
        if damping > 1e16:          # no step lowers E: a stationary point
            converged = True
            break
        iterations += 1                                      # step 6
        change = cost - t_cost
        state, res, parts, cost = trial, t_res, t_parts, t_cost
        model.moved_basis(state)
        history.append(cost)
        # Step 6's c <- c / 10.  (More's gain-ratio rule, c kept for a
        # fair prediction, was measured: 9 against 5 iterations on
        # Balbianello, 52 against 13 on dubrovnik-3-7-18.)
        damping = max(damping / 10.0, 1e-12)
        if change <= function_tolerance * max(cost, 1e-300):
            converged = True
            break
    m = len(res)
    n_free = m * 2 - (model.nc * prob.n_cameras - int(model.fixed.sum()) +
                      3 * prob.n_points -
                      ((6 if model.rig else 7) if gauge == "free" else 0))
    refined = model.problem(state, prob)
    return BundleResult(
        problem=refined, rms_reprojection_error=float(np.sqrt(cost / m)),
        initial_rms=float(np.sqrt(initial / m)), cost=cost,
        noise_level=float(np.sqrt(cost / n_free)) if n_free > 0 else
        float("nan"), iterations=iterations, converged=converged,
        history=np.array(history), gauge=gauge, intrinsics=names,
        camera_ids=cam_ids, point_ids=pt_ids, dropped=dropped,
        timing=dict(setup=t_setup, total=time.perf_counter() - t0),
        _model=model, _state=state)
