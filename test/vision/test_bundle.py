"""
Bundle adjustment (Sec. 10.8): recovery, real data, input, rigs, stopping.

The model's derivatives are in test_bundle_model.py, the covariances in
test_bundle_covariance.py; the helpers here serve all three.
"""

import numpy as np
import pytest

from lie_registration.estimation import so3
from lie_registration.vision import BundleProblem, cameras
from lie_registration.vision.bundle import BundleInputError, bundle_adjust
from lie_registration.vision.bundle_screen import screen as _screen
from lie_registration.vision.bundle_covariance import _gauge_null_space


def make_problem(rng, n_cam=4, n_pts=30, model="pinhole", sigma=0.0,
                 k=(0.0, 0.0)):
    """Return (problem with noisy observations, true problem)."""
    pts = rng.uniform(-1, 1, (n_pts, 3)) + [0, 0, 6]
    if model == "bal":
        pts[:, 2] *= -1
    rot, trans = [], []
    for i in range(n_cam):
        centre = np.array([i * 0.5 - 0.75, 0.1 * i, 0.0])
        r = so3.exp(rng.normal(scale=0.05, size=3))        # world->camera
        rot.append(r)
        trans.append(-r @ centre)
    cam = np.repeat(np.arange(n_cam), n_pts)
    pt = np.tile(np.arange(n_pts), n_cam)
    pp = [320.0, 240.0] if model == "pinhole" else 0.0
    truth = BundleProblem(np.array(rot), np.array(trans), 500.0, pts, cam,
                          pt, np.zeros((len(cam), 2)), k1=k[0], k2=k[1],
                          principal_point=pp, camera_model=model)
    truth.observations = truth.predicted()
    noisy = truth.with_parameters()
    noisy.observations = truth.observations + rng.normal(
        scale=sigma, size=truth.observations.shape)
    return noisy, truth


def perturbed(prob, rng, angle=0.01, shift=0.02, keep_gauge=True):
    """Return a start: cameras and points moved, the gauge kept."""
    rot = prob.rotations @ so3.exp(rng.normal(scale=angle,
                                              size=(prob.n_cameras, 3)))
    centres = prob.camera_centers() + rng.normal(scale=shift,
                                                 size=(prob.n_cameras, 3))
    if keep_gauge:
        rot[0] = prob.rotations[0]
        centres[0] = prob.camera_centers()[0]
        base = centres[1] - centres[0]
        true_d = np.linalg.norm(prob.camera_centers()[1] - centres[0])
        centres[1] = centres[0] + base * true_d / np.linalg.norm(base)
    trans = -np.einsum("cij,cj->ci", rot, centres)
    pts = prob.points + rng.normal(scale=shift, size=prob.points.shape)
    return prob.with_parameters(rotations=rot, translations=trans,
                                points=pts)


@pytest.mark.parametrize("camera_model", ["bal", "pinhole"])
def test_noise_free_recovery(rng, camera_model):
    """From a perturbed start, noise-free data are fitted exactly."""
    _, truth = make_problem(rng, 5, 25, camera_model, 0.0)
    start = perturbed(truth, rng)
    ba = bundle_adjust(start, intrinsics=("focal",) if camera_model == "bal"
                       else ())
    assert ba.converged
    assert ba.initial_rms > 1.0
    assert ba.rms_reprojection_error < 1e-6
    np.testing.assert_allclose(ba.problem.points, truth.points, atol=1e-7)
    np.testing.assert_allclose(ba.problem.camera_centers(),
                               truth.camera_centers(), atol=1e-7)
    free = bundle_adjust(start, gauge="free", intrinsics=("focal",)
                         if camera_model == "bal" else ())
    assert free.rms_reprojection_error < 1e-6


def _jacobians(model, state):
    res, _ = model.residuals(state)
    c = model.cam
    parts = cameras.project(
        state.rw[c], state.center[c], state.intr[c, 0], state.intr[c, 1],
        state.intr[c, 2], state.intr[c, 3:5], state.points[model.pt],
        model.sign, model.offsets)[1]
    return res, cameras.jacobians(state.rw[c], state.intr[c, 0],
                                  state.intr[c, 1], state.intr[c, 2],
                                  model.sign, parts, model.intrinsics)


def test_real_bundler_problem():
    """Balbianello (Bundler, real photographs): a better, stable minimum."""
    from lie_registration.vision import gtsam_data_path, read_bundler
    try:
        prob = read_bundler(gtsam_data_path("Balbianello.out"))
    except FileNotFoundError as err:
        pytest.skip(str(err))
    ba = bundle_adjust(prob)
    assert ba.converged and ba.iterations <= 20
    assert ba.rms_reprojection_error < ba.initial_rms
    assert ba.rms_reprojection_error == pytest.approx(0.420319, abs=1e-6)
    assert np.all(np.diff(ba.history) <= 0)
    # The file's rotations are orthonormal to 8e-12 only; ours are rotations.
    rot = ba.problem.rotations
    assert np.abs(rot @ np.swapaxes(rot, 1, 2) - np.eye(3)).max() < 1e-14
    free = bundle_adjust(prob, gauge="free")
    assert free.rms_reprojection_error == pytest.approx(
        ba.rms_reprojection_error, rel=1e-9)


def test_bad_input_dropped_and_counted(rng):
    """Drop NaN observations, single-view points and empty cameras."""
    prob, _ = make_problem(rng, 4, 10, "pinhole", 0.3)
    obs = prob.observations.copy()
    obs[3] = np.nan
    # Point 9 is seen by camera 0 only; camera 3 sees nothing else.
    keep = ~((prob.point_index == 9) & (prob.camera_index != 0)) & \
        ~((prob.camera_index == 3) & (prob.point_index != 9))
    bad = BundleProblem(prob.rotations, prob.translations, prob.focal,
                        prob.points, prob.camera_index[keep],
                        prob.point_index[keep], obs[keep],
                        principal_point=prob.principal_point,
                        camera_model="pinhole")
    ba = bundle_adjust(bad)
    assert ba.dropped == dict(nonfinite_observations=1, behind_camera=0,
                              points_fewer_than_two_views=1,
                              cameras_without_views=1)
    assert ba.camera_ids.tolist() == [0, 1, 2]
    assert ba.point_ids.tolist() == list(range(9))
    assert ba.problem.n_observations == 3 * 9 - 1


def test_bad_input_raises(rng):
    """Points behind a camera, disconnected views, bad options: errors."""
    prob, _ = make_problem(rng, 4, 10, "pinhole", 0.3)
    behind = prob.with_parameters(points=prob.points * [1, 1, -1])
    with pytest.raises(BundleInputError, match="behind camera"):
        bundle_adjust(behind)
    pts = prob.points.copy()
    pts[2] = [0, 0, -5]
    moved = prob.with_parameters(points=pts)
    ba = bundle_adjust(moved, behind="drop")
    assert ba.dropped["behind_camera"] == 4
    assert ba.dropped["points_fewer_than_two_views"] == 1
    sel = ((prob.camera_index < 2) & (prob.point_index < 5)) | \
        ((prob.camera_index >= 2) & (prob.point_index >= 5))
    split = BundleProblem(prob.rotations, prob.translations, prob.focal,
                          prob.points, prob.camera_index[sel],
                          prob.point_index[sel], prob.observations[sel],
                          principal_point=prob.principal_point,
                          camera_model="pinhole")
    with pytest.raises(BundleInputError, match="disconnected.*camera 2"):
        bundle_adjust(split)
    with pytest.raises(BundleInputError, match="gauge"):
        bundle_adjust(prob, gauge="world")
    with pytest.raises(BundleInputError, match="intrinsics"):
        bundle_adjust(prob, intrinsics=("skew",))
    with pytest.raises(BundleInputError, match="focal"):
        bundle_adjust(prob.with_parameters(focal=np.array([500, 0, 500,
                                                           500.0])))
    with pytest.raises(BundleInputError, match="BundleProblem"):
        bundle_adjust({"points": []})
    prob2, _ = make_problem(rng, 2, 10, "pinhole", 0.3)
    same = prob2.with_parameters(translations=prob2.translations[[0, 0]],
                                 rotations=prob2.rotations[[0, 0]])
    with pytest.raises(BundleInputError, match="distinct centres"):
        bundle_adjust(same)
    _screen(prob, "raise")


def test_stereo_rig_offsets_and_camera0_gauge(rng):
    """A rig's second camera as offsets: scale observed, camera 0 held."""
    _, truth = make_problem(rng, 4, 20, "pinhole", 0.0)
    m = truth.n_observations
    offsets = np.concatenate([np.zeros((m, 3)),
                              np.tile([-0.5, 0.0, 0.0], (m, 1))])
    rig = BundleProblem(truth.rotations, truth.translations, truth.focal,
                        truth.points, np.tile(truth.camera_index, 2),
                        np.tile(truth.point_index, 2), np.zeros((2 * m, 2)),
                        principal_point=truth.principal_point,
                        camera_model="pinhole", offsets=offsets)
    exact = rig.predicted()
    # The right image of point P is the left one of P - (b, 0, 0).
    assert np.all(exact[m:, 0] < exact[:m, 0])
    start = perturbed(rig, rng, keep_gauge=False)
    start.rotations[0] = rig.rotations[0]
    start.translations[0] = rig.translations[0]
    start.observations = exact
    ba = bundle_adjust(start, intrinsics=(), gauge="camera0")
    assert ba.rms_reprojection_error < 1e-6      # scale from the baseline
    np.testing.assert_allclose(ba.problem.points, truth.points, atol=1e-7)
    noisy = rig.with_parameters()
    noisy.observations = exact + rng.normal(scale=0.5, size=exact.shape)
    for gauge in ("camera0", "free"):
        ba = bundle_adjust(noisy, intrinsics=(), gauge=gauge)
        res, (j_cam, j_pt) = _jacobians(ba._model, ba._state)
        nc = ba._model.nc
        jac = np.zeros((2 * len(res), 4 * nc + 60))
        for k, (c, p) in enumerate(zip(ba._model.cam, ba._model.pt)):
            jac[2 * k:2 * k + 2, c * nc:(c + 1) * nc] = j_cam[k]
            jac[2 * k:2 * k + 2, 4 * nc + 3 * p:4 * nc + 3 * p + 3] = j_pt[k]
        if gauge == "camera0":
            keep = np.arange(6, jac.shape[1])
            sig = np.zeros((jac.shape[1],) * 2)
            sig[np.ix_(keep, keep)] = np.linalg.inv(jac[:, keep].T @
                                                    jac[:, keep])
        else:
            n_c, n_p = _gauge_null_space(ba._state, 4, nc, 20)
            null = np.vstack([n_c.reshape(-1, 7), n_p.reshape(-1, 7)])[:, :6]
            a = null.copy()
            a[:4 * nc] = 0.0
            sig = np.linalg.inv(np.block([[jac.T @ jac, a],
                                          [a.T, np.zeros((6, 6))]])
                                )[:jac.shape[1], :jac.shape[1]]
        sig *= ba.noise_level ** 2
        np.testing.assert_allclose(ba.camera_covariances[2],
                                   sig[2 * nc:3 * nc, 2 * nc:3 * nc],
                                   rtol=1e-6, atol=1e-14)
        np.testing.assert_allclose(ba.point_covariances[5],
                                   sig[4 * nc + 15:4 * nc + 18,
                                       4 * nc + 15:4 * nc + 18],
                                   rtol=1e-6, atol=1e-14)
    with pytest.raises(BundleInputError, match="camera0"):
        bundle_adjust(truth, gauge="camera0")
    # A point seen by one rig only (its left and right images) is kept.
    one = (np.tile(truth.point_index, 2) != 7) | \
        (np.tile(truth.camera_index, 2) == 2)
    single = BundleProblem(rig.rotations, rig.translations, rig.focal,
                           rig.points, rig.camera_index[one],
                           rig.point_index[one], noisy.observations[one],
                           principal_point=rig.principal_point,
                           camera_model="pinhole", offsets=offsets[one])
    ba = bundle_adjust(single, intrinsics=(), gauge="camera0")
    assert ba.dropped["points_fewer_than_two_views"] == 0
    assert ba.problem.n_points == 20


def test_sparse_reduced_system_equals_dense(rng, monkeypatch):
    """Take the dense Cholesky's steps with SuperLU on the sparse S."""
    from lie_registration.vision import schur, schur_blocks
    from lie_registration.vision.simulate import street_views
    start, _ = street_views(12, rng, points_per_camera=8)
    dense = bundle_adjust(start, max_iterations=3)
    monkeypatch.setattr(schur, "DENSE_LIMIT", 20)
    monkeypatch.setattr(schur_blocks, "DENSE_LIMIT", 20)
    monkeypatch.setattr(schur, "CHUNK_OBSERVATIONS", 50)
    sparse = bundle_adjust(start, max_iterations=3)
    pat = sparse._model.pattern      # the compiled path or its numpy twin
    assert pat.blocks.solver == "sparse" if pat.blocks is not None else \
        pat.slot is not None
    np.testing.assert_allclose(sparse.history, dense.history, rtol=1e-9)
    np.testing.assert_allclose(sparse.problem.points, dense.problem.points,
                               atol=1e-8)


def test_a_noise_free_problem_stops_at_the_rounding_floor(rng):
    """Once the fit is exact to rounding, no further LM step is taken."""
    from lie_registration.vision import bundle
    prob, truth = make_problem(rng, 4, 30, "pinhole", 0.0)
    start = perturbed(truth, rng)
    ba = bundle_adjust(start, intrinsics=())
    floor = ba.problem.n_observations * (
        bundle.ROUNDING_FLOOR * np.abs(start.observations).max()) ** 2
    assert ba.converged and ba.history[-1] <= floor
    assert np.all(ba.history[:-1] > floor)      # the first step below it
    assert ba.iterations == len(ba.history) - 1


def test_the_creep_rule_stops_only_a_slow_creep_at_a_negligible_gain():
    """Ratio 0.975 and 1 sigma^2 to go of 38k unknowns: stop; else go on."""
    from lie_registration.vision.bundle import _creeping
    sigma2, n_free, unknowns = 1.0, 290000, 38000
    cost = sigma2 * n_free
    assert _creeping(0.028, 0.028 / 0.975, cost, unknowns, n_free)
    # Fast linear convergence (ratio 0.5) is finished by the tolerance.
    assert not _creeping(2e-4, 4e-4, cost, unknowns, n_free)
    # A creep with much still to gain goes on.
    assert not _creeping(1.0, 1.0 / 0.975, cost, unknowns, n_free)
    # More unknowns than equations: no sigma_hat, no statistical stop.
    assert not _creeping(0.028, 0.028 / 0.975, cost, unknowns, -3)


def _extended_cost(prob):
    """Return E of a "bal" problem evaluated in extended precision."""
    ld = np.longdouble
    c, p = prob.camera_index, prob.point_index
    cam = np.einsum("mij,mj->mi", prob.rotations[c].astype(ld),
                    prob.points[p].astype(ld)) + prob.translations[c]
    xy = -cam[:, :2] / cam[:, 2:]
    r2 = np.sum(xy * xy, axis=1)
    scale = prob.focal[c] * (1 + prob.k1[c] * r2 + prob.k2[c] * r2 * r2)
    return np.sum((scale[:, None] * xy - prob.observations) ** 2)


def test_the_stopping_rule_ends_at_the_minimum_not_a_step_short():
    """
    A street with 1 px noise ends at its minimum to the rounding of E.

    The reference minimum: LM run on with no tolerance until E stops
    moving, both costs evaluated in extended precision.  Step 6's test
    alone stops 2.2e-13 of E above it (the last step gained 1.1e-11 of E;
    the remainder is that gain times rho / (1 - rho)); the final step
    takes it to the rounding of a float64 E (5e-15 here).
    """
    from lie_registration.vision.simulate import street_views
    start, _ = street_views(10, np.random.default_rng(10),
                            points_per_camera=10)
    ba = bundle_adjust(start)
    ref = bundle_adjust(start, function_tolerance=0.0, max_iterations=60)
    assert ref.iterations > ba.iterations
    e_min = _extended_cost(ref.problem)
    assert (_extended_cost(ba.problem) - e_min) / e_min < 2e-14
    assert ba.converged and ba.history[-1] < ba.history[-2]
    assert ba.iterations == len(ba.history) - 1
    # Step 6's test alone (the final step cut off by the step limit).
    short = bundle_adjust(start, max_iterations=ba.iterations - 1)
    assert (_extended_cost(short.problem) - e_min) / e_min > 1e-13
    assert short.iterations == ba.iterations - 1
