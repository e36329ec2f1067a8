"""
Compiled kernels against their numpy twins (agreement to 1e-12).

Every numba kernel of estimation/kernels.py is compared with the numpy
function it replaces on random inputs, including the cases where the twins
take a special branch (singular weights, non-finite, asymmetric or
indefinite covariances); register() against itself with the twins, and
the warm-up compiles every kernel.  The clouds room's kernels are in
test_kernel_twins_clouds.py.
"""

import numpy as np
import pytest

from conftest import random_covariances, random_rotation
from lie_registration.clouds import kernels as ck
from lie_registration.clouds import shape_kernels as sk
from lie_registration.estimation import check_kernels, checks, pair_kernels
from lie_registration.estimation import kernels as ek
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.problem import Problem
from lie_registration.registration.correspondence import pair_distances, Pairs

TIGHT = 1e-12


def _close(a, b, rtol=TIGHT):
    """Assert agreement relative to the largest entry of b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = max(float(np.max(np.abs(b))), np.finfo(float).tiny)
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * scale)


def _problem(rng, n, *, with_source=True, with_target=True, shared=False):
    src = rng.normal(size=(n, 3)) * 5.0 + [100.0, -20.0, 3.0]
    rot = random_rotation(rng)
    tgt = 1.3 * src @ rot.T + [1.0, 2.0, 3.0] + rng.normal(size=(n, 3))
    vs = random_covariances(rng, n, 100.0) if with_source else None
    vt = random_covariances(rng, n, 100.0) if with_target else None
    if shared and vs is not None:
        vs = np.broadcast_to(vs[0], (n, 3, 3))
    return Problem(src, tgt, vs, vt, centre=True), rot


@pytest.mark.parametrize("case", ["full", "source only", "target only",
                                  "identity", "one shared"])
def test_cost_derivatives_match_numpy(case, rng):
    """J, gradient, H and sum tr W agree with the numpy twin."""
    kw = {"full": {}, "source only": {"with_target": False},
          "target only": {"with_source": False},
          "identity": {"with_source": False, "with_target": False},
          "one shared": {"shared": True}}[case]
    prob, rot = _problem(rng, 500, **kw)
    for _ in range(3):
        r = random_rotation(rng, 0.3) @ rot
        tn = rng.normal(size=3) * 0.2
        s = rng.uniform(0.5, 2.0)
        bad, cost, g, h, wtrace = ek.cost_derivatives(
            r, tn, s, prob.src, prob.tgt, prob.c, prob.cp, prob.inv_l,
            prob.vs, prob.vt)
        twin = prob.derivatives_numpy(r, tn, s)
        assert bad == -1
        _close(cost, twin.cost)
        _close(g, twin.gradient)
        _close(h, twin.hessian)
        _close(wtrace, twin.wtrace)
        np.testing.assert_array_equal(h, h.T)
        cost_only = prob.derivatives(r, tn, s, full=False)
        assert cost_only.cost == cost and cost_only.hessian is None


def test_residual_kernel_matches_numpy_and_one_singularity_test(rng):
    """
    The one pair kernel: q, e, M, W, u as Problem.evaluate; one singular rule.

    A pair whose V is invertible in exact arithmetic but has det below
    SINGULAR tr^3 (a flat source and target with the same normal) is
    singular for the kernel, every pass that inlines it and the twins.
    """
    prob, rot = _problem(rng, 300)
    r, tn, s = random_rotation(rng, 0.2) @ rot, rng.normal(size=3), 1.3
    ok, q, e, u, m6, w6 = pair_kernels.residuals(
        r, tn, s, prob.src, prob.tgt, prob.c, prob.cp, prob.inv_l, prob.vs,
        prob.vt)
    ev = prob.evaluate(r, tn, s)
    assert ok.all()
    for x, y in ((q, ev.q), (e, ev.e), (u, ev.u), (m6, ev.m6), (w6, ev.w6)):
        _close(x, y)
    prob, _ = _problem(rng, 300)            # fresh: no cached twins
    flat = np.diag([1.0, 1.0, 1e-22])
    prob.vs[41] = r.T @ flat @ r            # R V R^T = flat
    prob.vt[41] = flat
    ok = pair_kernels.residuals(r, tn, s, prob.src, prob.tgt, prob.c,
                                prob.cp, prob.inv_l, prob.vs, prob.vt)[0]
    assert np.flatnonzero(~ok).tolist() == [41] == [
        prob.singular_point(r, s)]
    args = (prob.src, prob.tgt, prob.c, prob.cp, prob.inv_l, prob.vs,
            prob.vt)
    assert ek.cost_derivatives(r, tn, s, *args)[0] == 41
    assert ek.weighted_sums(r, s, *args)[0] == 41
    assert pair_kernels.point_gradients(r, tn, s, *args)[0] == 41
    assert prob.evaluate(r, tn, s) is None
    np.testing.assert_array_equal(prob.best_translation_numpy(r, s, tn), tn)


def test_point_gradients_match_numpy(rng):
    """Per-point gradients as sandwich.point_gradients, summing to g."""
    from lie_registration.estimation.sandwich import point_gradients
    prob, rot = _problem(rng, 400)
    r, tn, s = random_rotation(rng, 0.2) @ rot, rng.normal(size=3), 1.2
    bad, g = pair_kernels.point_gradients(r, tn, s, prob.src, prob.tgt,
                                          prob.c, prob.cp, prob.inv_l,
                                          prob.vs, prob.vt)
    assert bad == -1
    twin = point_gradients(prob.evaluate(r, tn, s), s)
    _close(g, twin)
    _close(g.sum(axis=1), prob.derivatives_numpy(r, tn, s).gradient)
    groups = rng.integers(0, 7, len(prob.src))
    bad, sums = pair_kernels.point_gradients(
        r, tn, s, prob.src, prob.tgt, prob.c, prob.cp, prob.inv_l, prob.vs,
        prob.vt, groups=groups, count=9)
    assert bad == -1 and sums.shape == (7, 9) and not sums[:, 7:].any()
    _close(sums, np.stack([np.bincount(groups, weights=row, minlength=9)
                           for row in twin]))


def _index_pairs(rng, n=300, m=200, pairs=900):
    """Two clouds, their covariances and random index pairs between them."""
    src = rng.normal(size=(n, 3)) * 3 + [40.0, -5.0, 2.0]
    tgt = rng.normal(size=(m, 3)) * 3 + [41.0, -4.0, 2.5]
    vs = random_covariances(rng, n, 50.0, 1e-2)
    vt = random_covariances(rng, m, 50.0, 1e-2)
    return (src, tgt, vs, vt, rng.integers(0, n, pairs),
            rng.integers(0, m, pairs))


@pytest.mark.parametrize("centre", [True, False])
def test_index_pairs_read_in_place_as_gathered(centre, rng):
    """Pairs indexing whole clouds: the gathered problem's J, g, H, W sums."""
    src, tgt, vs, vt, si, ti = _index_pairs(rng)
    indexed = Problem(src, tgt, vs, vt, centre, cov_index=(si, ti),
                      point_index=(si, ti))
    gathered = Problem(src[si], tgt[ti], vs[si], vt[ti], centre)
    _close(indexed.c, gathered.c)
    _close(indexed.cp, gathered.cp)
    _close(indexed.length, gathered.length)
    r, s = random_rotation(rng), 0.9
    tn = rng.normal(size=3) * 0.1
    a, b = indexed.derivatives(r, tn, s), gathered.derivatives(r, tn, s)
    for x, y in ((a.cost, b.cost), (a.gradient, b.gradient),
                 (a.hessian, b.hessian), (a.wtrace, b.wtrace)):
        _close(x, y)
    _close(indexed.best_translation(r, s, tn),
           gathered.best_translation(r, s, tn))
    twin = indexed.derivatives_numpy(r, tn, s)
    _close(twin.gradient, a.gradient)
    moments = pair_kernels.pair_moments(src, tgt, si, ti, centre)
    assert moments[2] == pytest.approx(gathered.length ** 2 * len(si),
                                       rel=1e-12)


def test_index_pairs_checked_in_place(rng):
    """Fewer than 3 pairs or one point for all: the errors of check_pair."""
    src, tgt, _, _, si, ti = _index_pairs(rng)
    checks.check_index_pairs(src, tgt, si, ti)
    for a, b, what in ((si[:2], ti[:2], "at least 3"),
                       (np.full(9, 4), ti[:9], "source points coincide"),
                       (si[:9], np.full(9, 7), "target points coincide")):
        with pytest.raises(checks.EstimationInputError, match=what):
            checks.check_index_pairs(src, tgt, a, b)
    assert check_kernels.coincide(src, np.full(5, 3))
    assert not check_kernels.coincide(src, np.array([3, 3, 4]))


def test_cost_derivatives_find_the_singular_point(rng):
    """A point with no noise at all is reported at its index, like numpy."""
    prob, rot = _problem(rng, 50)
    prob.vs[17] = 0.0
    prob.vt[17] = 0.0
    bad = ek.cost_derivatives(rot, np.zeros(3), 1.0, prob.src, prob.tgt,
                              prob.c, prob.cp, prob.inv_l, prob.vs,
                              prob.vt)[0]
    assert bad == 17 == prob.singular_point(rot, 1.0)
    assert prob.derivatives(rot, np.zeros(3), 1.0) is None
    assert prob.derivatives_numpy(rot, np.zeros(3), 1.0) is None


def test_weighted_sums_give_the_numpy_best_translation(rng):
    """The kernel's best translation equals the numpy twin's."""
    prob, rot = _problem(rng, 400)
    r, s, tn = random_rotation(rng, 0.2) @ rot, 1.1, np.zeros(3)
    _close(prob.best_translation(r, s, tn),
           prob.best_translation_numpy(r, s, tn))
    bad, wsum, rhs = ek.weighted_sums(r, s, prob.src, prob.tgt, prob.c,
                                      prob.cp, prob.inv_l, prob.vs, prob.vt)
    assert bad == -1
    v6 = (s * s) * (np.kron(r, r)[[0, 1, 2, 4, 5, 8]] @ prob.v9) + prob.vp6
    from lie_registration.estimation.sym3 import inv_sym
    _close(wsum, inv_sym(v6)[0].sum(axis=1))


def test_gate_pairs_match_numpy(rng):
    """The gate's d^2 test as the numpy twin; a singular pair is at inf."""
    n, m = 300, 200
    src = rng.normal(size=(n, 3)) * 3
    tgt = rng.normal(size=(m, 3)) * 3
    vs = random_covariances(rng, n, 50.0, 1e-2)
    vt = random_covariances(rng, m, 50.0, 1e-2)
    vs[5] = 0.0
    vt[9] = 0.0
    est = SimilarityEstimate(rotation=random_rotation(rng),
                             translation=rng.normal(size=3), scale=0.8)
    mapped = est.apply(src)
    pairs = Pairs(rng.integers(0, n, 1000), rng.integers(0, m, 1000))
    pairs.source[:3] = 5
    pairs.target[:3] = 9
    twin = pair_distances(pairs, mapped, tgt, vs, vt, est)
    assert np.isinf(twin[:3]).all()
    for limit in (np.median(twin), np.inf):
        keep, w_sum, we_sum = pair_kernels.gate_pairs(
            mapped, tgt, pairs.source, pairs.target, vs, vt, est.rotation,
            est.scale, limit)
        np.testing.assert_array_equal(keep, twin <= limit)
        assert keep[:3].all() == np.isinf(limit)
    kept = pairs.select(twin <= np.median(twin))    # no singular pair
    w_twin, we_twin = pair_kernels.translation_sums_numpy(
        mapped, tgt, kept.source, kept.target, vs, vt, est.rotation,
        est.scale)
    keep, w_sum, we_sum = pair_kernels.gate_pairs(
        mapped, tgt, pairs.source, pairs.target, vs, vt, est.rotation,
        est.scale, np.median(twin))
    _close(w_sum, w_twin)
    _close(we_sum, we_twin)


@pytest.mark.parametrize("faults", [[], [(40, "psd")], [(3, "symmetric")],
                                    [(11, "finite")],
                                    [(2, "psd"), (5, "finite")],
                                    [(9, "symmetric"), (30, "finite")]])
def test_covariance_status_matches_numpy(faults, rng):
    """First fault and its kind as the numpy blocks find them."""
    covs = random_covariances(rng, 64, 10.0)
    for i, what in faults:
        if what == "psd":
            covs[i] = -covs[i]
        elif what == "symmetric":
            covs[i, 0, 1] += 1.0
        else:
            covs[i, 2, 2] = np.nan
    flat = covs.reshape(-1, 9)
    block = 8                       # small blocks: the order of the tests
    expected = (None, "")
    for start in range(0, len(flat), block):
        bad, what = checks._check_block(flat[start:start + block], 1e-9,
                                        1e-6)
        if bad is not None:
            expected = (start + bad, what)
            break
    i, what = check_kernels.covariance_status(flat, 1e-9, 1e-6, block)
    assert ((None if i < 0 else i), what) == expected


def test_check_covariances_same_messages_both_ways(rng, monkeypatch):
    """The public check raises the same message with kernels or numpy."""
    covs = random_covariances(rng, 20000, 10.0)
    covs[12345] = -covs[12345]
    messages = []
    for enabled in (True, False):
        monkeypatch.setattr(ek, "ENABLED", enabled)
        with pytest.raises(ValueError) as err:
            checks.check_covariances(covs, "v")
        messages.append(str(err.value))
    assert messages[0] == messages[1]
    assert "v[12345] is not positive semi-definite" in messages[0]


def test_register_same_result_with_numpy_twins(monkeypatch):
    """The whole pipeline gives the same estimate with kernels or twins."""
    from lie_registration.clouds import simulate
    from lie_registration.registration.pipeline import register

    src, tgt, _ = simulate.lidar_pair(3, beams=8, azimuth_steps=360,
                                      outlier_fraction=0.05, scale=1.02)
    out = {}
    for enabled in (True, False):
        monkeypatch.setattr(ek, "ENABLED", enabled)
        out[enabled] = register(src, tgt)
    a, b = out[True], out[False]
    np.testing.assert_array_equal(a.pairs, b.pairs)
    np.testing.assert_allclose(a.estimate.matrix(), b.estimate.matrix(),
                               rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(a.estimate.covariance, b.estimate.covariance,
                               rtol=1e-7, atol=1e-16)


ENTRY_KERNELS = {ek: ("_cost_derivatives", "_weighted_sums"),
                 pair_kernels: ("_pair_moments", "_point_gradients",
                                "_gate_pairs"),
                 check_kernels: ("_covariance_status", "_coincide"),
                 ck: ("_voxel_groups", "_group_sums", "_inside_range",
                      "_range_bearing"),
                 sk: ("_plane_covariances", "_neighbourhood_covariances",
                      "_neighbourhood_normals", "_pair_shapes")}


def test_warm_up_compiles_every_kernel():
    """warm_up runs every kernel (from the disk cache after the first)."""
    assert ek.warm_up() >= 0.0 and ck.warm_up() >= 0.0
    pair_kernels.warm_up()
    check_kernels.warm_up()
    for module, names in ENTRY_KERNELS.items():
        compiled = [name for name in dir(module)
                    if getattr(getattr(module, name), "signatures", None)]
        assert set(names) <= set(compiled), module.__name__
