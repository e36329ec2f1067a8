"""Bundle-adjustment kernels (vision/kernels.py) against their numpy twins."""

import numpy as np
import pytest

from lie_registration.vision import kernels, schur, schur_blocks
from lie_registration.vision.bundle_model import Model, State
from lie_registration.vision.simulate import street_views

pytestmark = pytest.mark.skipif(not kernels.enabled(),
                                reason="LIE_REGISTRATION_KERNELS=numpy")


def _models(prob, intrinsics, gauge, monkeypatch):
    """Return (compiled model, numpy twin) of one problem."""
    compiled = Model(prob, intrinsics, gauge)
    with monkeypatch.context() as m:
        m.setattr(kernels, "enabled", lambda: False)
        twin = Model(prob, intrinsics, gauge)
    assert compiled.compiled and not twin.compiled
    return compiled, twin


def _moved(prob, rng):
    """Return a state away from the solution: every derivative non-zero."""
    state = State(prob)
    state.points = state.points + rng.normal(scale=0.05,
                                             size=state.points.shape)
    state.intr[:, 1] = rng.normal(scale=0.02, size=len(state.intr))
    state.intr[:, 3:5] = rng.normal(scale=3.0, size=(len(state.intr), 2))
    return state


CASES = [("bal", ("focal", "k1", "k2"), "paper"),
         ("bal", ("focal", "principal_point"), "free"),
         ("pinhole", (), "paper"),
         ("pinhole", ("focal", "k1", "k2", "principal_point"), "paper")]


@pytest.fixture(params=CASES, ids=["-".join([c[0], c[2], str(len(c[1]))])
                                   for c in CASES])
def case(request, rng, monkeypatch):
    """Return a street problem's compiled model, its twin, a moved state."""
    camera_model, intrinsics, gauge = request.param
    prob, _ = street_views(8, rng, points_per_camera=6,
                           camera_model=camera_model)
    compiled, twin = _models(prob, intrinsics, gauge, monkeypatch)
    return compiled, twin, _moved(prob, rng)


def test_residuals_and_normal_equations_equal_the_twins(case):
    """One pass of the kernels = cameras.project / jacobians + sums."""
    compiled, twin, state = case
    res, parts = compiled.residuals(state)
    res_t, parts_t = twin.residuals(state)
    assert parts is None and parts_t is not None
    np.testing.assert_allclose(res, res_t, rtol=1e-12, atol=1e-9)
    n, n_t = compiled.linearize(state, res, None), \
        twin.linearize(state, res_t, parts_t)
    for name in ("u", "v", "w", "g_c", "g_p"):
        a, b = getattr(n, name), getattr(n_t, name)
        np.testing.assert_allclose(a, b, rtol=1e-10,
                                   atol=1e-10 * np.abs(b).max())


def _assert_solves(pattern, normal, system, dc, dp):
    """Check that the step solves the damped normal equations (10.90)."""
    nc = normal.u.shape[1]
    idx, idx3 = np.arange(nc), np.arange(3)
    u, v = normal.u.copy(), normal.v.copy()
    u[:, idx, idx] += system.d_u + normal.fixed
    v[:, idx3, idx3] += system.d_v
    cams = np.einsum("cij,cj->ci", u, dc) + pattern.times_w(normal.w, dp)
    pts = np.einsum("pij,pj->pi", v, dp) + pattern.times_wt(normal.w, dc)
    scale = max(np.abs(normal.g_c).max(), np.abs(normal.g_p).max())
    free = 1.0 - normal.fixed
    np.testing.assert_allclose(cams * free, -normal.g_c * free,
                               atol=1e-8 * scale)
    np.testing.assert_allclose(pts, -normal.g_p, atol=1e-8 * scale)


@pytest.mark.parametrize("mode", ["additive", "multiplicative"])
def test_reduced_system_and_step_equal_the_twin(case, mode):
    """S's blocks, its right-hand side and the LM step, both paths."""
    compiled, twin, state = case
    res, _ = twin.residuals(state)
    normal = twin.linearize(state, res, None)
    fast = schur.ReducedSystem(compiled.pattern, normal, 1e-3, mode)
    slow = schur.ReducedSystem(twin.pattern, normal, 1e-3, mode)
    np.testing.assert_allclose(fast.v_inv, slow.v_inv, rtol=1e-12)
    np.testing.assert_allclose(fast.t, slow.t, rtol=1e-11, atol=1e-15)
    (dc, dp), (dc_t, dp_t) = fast.step(), slow.step()
    _assert_solves(twin.pattern, normal, fast, dc, dp)
    _assert_solves(twin.pattern, normal, slow, dc_t, dp_t)
    if twin.gauge != "free":          # S well conditioned: equal steps
        np.testing.assert_allclose(dc, dc_t, rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(dp, dp_t, rtol=1e-8, atol=1e-12)
    moved, moved_t = compiled.update(state, dc, dp), \
        twin.update(state, dc, dp)
    for name in ("rw", "center", "intr", "points"):
        np.testing.assert_allclose(getattr(moved, name),
                                   getattr(moved_t, name), rtol=1e-13,
                                   atol=1e-13)


def test_dense_trial_is_the_twins_trial(case):
    """One fused trial = ReducedSystem, step, update and residuals."""
    compiled, twin, state = case
    assert compiled.pattern.blocks.solver == "dense"
    res, _ = twin.residuals(state)
    normal = twin.linearize(state, res, None)
    # The free gauge's S is singular but for the damping: its steps agree
    # to the rounding error times its condition number.
    tol = 1e-5 if twin.gauge == "free" else 1e-7
    for damping in (1e-4, 1.0):
        new, r, cost = compiled.trial(state, normal, damping, "additive")
        new_t, r_t, cost_t = twin.trial(state, normal, damping, "additive")
        assert cost == pytest.approx(cost_t, rel=tol)
        np.testing.assert_allclose(r, r_t, rtol=tol, atol=tol)
        np.testing.assert_allclose(new.points, new_t.points, atol=tol)
    normal.u[:] = -normal.u            # S indefinite: E is inf, no raise
    assert compiled.trial(state, normal, 1e-4, "additive")[2] == np.inf
    assert twin.trial(state, normal, 1e-4, "additive")[2] == np.inf


@pytest.mark.parametrize("solver", ["banded", "sparse"])
def test_banded_and_sparse_solvers_take_the_dense_step(rng, monkeypatch,
                                                       solver):
    """A 30-camera street: S banded (ordered), or SuperLU, or dense."""
    prob, _ = street_views(30, rng, points_per_camera=6)
    if solver == "banded":
        monkeypatch.setattr(schur_blocks, "BAND_MIN", 50)
        monkeypatch.setattr(schur_blocks, "BAND_FRACTION", 0.9)
    else:
        monkeypatch.setattr(schur_blocks, "BAND_FRACTION", 0.0)
        monkeypatch.setattr(schur_blocks, "DENSE_LIMIT", 50)
    model = Model(prob, ("focal", "k1", "k2"), "paper")
    assert model.pattern.blocks.solver == solver
    monkeypatch.undo()
    dense = Model(prob, ("focal", "k1", "k2"), "paper")
    assert dense.pattern.blocks.solver == "dense"
    state = _moved(prob, rng)
    res, _ = dense.residuals(state)
    normal = dense.linearize(state, res, None)
    a = schur.ReducedSystem(model.pattern, normal, 1e-4).step()
    b = schur.ReducedSystem(dense.pattern, normal, 1e-4).step()
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-7,
                                   atol=1e-9 * np.abs(y).max())
    if solver == "banded":            # reverse Cuthill-McKee: a narrow band
        assert model.pattern.blocks.band < 0.5 * model.pattern.n_cam * model.nc
