"""
N&K Table 2: the GPS Istanbul data (Table 1) through Methods 1, 2 and 3.

How far the printed digits can be reproduced
--------------------------------------------
Methods 1 and 2 match every printed digit of s, of the axis l, of the angle
and of J.  The translation matches to 3e-8 m, not always to the last
printed digit (1e-8 m): t = r'_c - s R r_c with |r_c| = 6.4e6 m, so one
unit in the last place of R or s (1.1e-16) moves t by 7e-10 m, and equally
valid orderings of the same float64 arithmetic (SVD, sums, where the 1/s of
Method 1 is applied) spread t over 1-2e-8 m.  The test
``test_translation_digits_are_float64_noise`` shows that spread, and that
the exact-decimal Method 1 differs from every float64 one by 2e-6 m: the
last three printed digits of t carry no information about the data.

Method 3 (the simultaneous ML estimate) differs from the printed column:
our J = 6.40922e-6 is below the printed 6.4095e-6 and our gradient is zero
to rounding, while the printed R and s are not a stationary point (with
the printed R and s the best translation gives J = 6.40955e-6, the printed
6.4095e-6 up to the rounding of the printed R and s).  The paper stopped
its iterations on an absolute change of J below 1e-10 (a relative 1.6e-5
here) on raw coordinates 6,000 km from the origin, where LM creeps; we
converge on a relative criterion in centred coordinates.  The two
solutions differ by at most 0.03 standard deviations in every parameter,
so they are statistically the same answer.
"""

import math

import numpy as np
import pytest

from lie_registration import estimation as sim
from lie_registration.estimation import so3
from lie_registration.apps.datasets import GPS_TABLE2, gps_istanbul


def _method1():
    a, b, _, _ = gps_istanbul()
    return sim.closed_form_similarity(a, b)


def _method2():
    """N&K Sec. 6: Method 1's s and centroids, R by ML rotation [21]."""
    a, b, va, vb = gps_istanbul()
    est = sim.decoupled_similarity(a, b, va, vb)
    assert est.converged
    assert est.scale == _method1().scale
    return est


def _cost(est):
    a, b, va, vb = gps_istanbul()
    return sim.cost_and_gradient(a, b, va, vb, rotation=est.rotation,
                                 translation=est.translation,
                                 scale=est.scale)[0]


def _printed_digits(value, printed, decimals):
    return round(value, decimals) == pytest.approx(printed, abs=1e-14)


@pytest.mark.parametrize("method", ["Method 1", "Method 2"])
def test_methods_1_and_2_reproduce_the_printed_column(method):
    """Every printed digit of s, l, angle and J; t to 3e-8 m (see above)."""
    est = _method1() if method == "Method 1" else _method2()
    row = GPS_TABLE2[method]
    axis, angle = so3.axis_angle(est.rotation)
    assert _printed_digits(est.scale, row["s"], 8)
    for got, want in zip(axis, row["l"]):
        assert _printed_digits(got, want, 8)
    assert _printed_digits(math.degrees(angle), row["angle"], 8)
    j = _cost(est)
    assert float(f"{j:.4e}") == row["J"]
    np.testing.assert_allclose(est.translation, row["t"], rtol=0, atol=3e-8)


def test_method_3_is_the_ml_solution_and_beats_the_printed_one():
    """J <= 6.4095e-6, gradient zero, printed R and s not stationary."""
    a, b, va, vb = gps_istanbul()
    est = sim.estimate_similarity(a, b, va, vb)
    assert est.converged and not est.degenerate
    assert est.cost <= GPS_TABLE2["Method 3"]["J"]
    assert est.cost == pytest.approx(6.40922e-6, rel=1e-5)
    j, g = sim.cost_and_gradient(a, b, va, vb, rotation=est.rotation,
                                 translation=est.translation,
                                 scale=est.scale)
    # "Gradient ~ 0": the Newton decrement g^T H^-1 g / 2 is at rounding
    # level relative to J (the raw gradient has the 6e6 m lever arm in it).
    decrement = 0.5 * g @ np.linalg.solve(est.hessian, g)
    assert decrement < 1e-12 * j
    # The printed R and s with their best translation give the printed J.
    row = GPS_TABLE2["Method 3"]
    r = so3.exp(np.radians(row["angle"]) * np.array(row["l"]))
    s = row["s"]
    w = np.linalg.inv(s * s * np.einsum("ij,njk,lk->nil", r, va, r) + vb)
    d = b - s * a @ r.T
    t = np.linalg.solve(w.sum(axis=0), np.einsum("nij,nj->i", w, d))
    j_printed, g_printed = sim.cost_and_gradient(
        a, b, va, vb, rotation=r, translation=t, scale=s)
    assert abs(j_printed - row["J"]) < 1e-10
    assert j_printed > est.cost
    assert 0.5 * g_printed @ np.linalg.solve(est.hessian, g_printed) > \
        1e-8 * j_printed
    # ... and it is within 0.03 standard deviations of ours.
    sd = np.sqrt(np.diag(est.covariance))
    diff = np.concatenate([so3.log(r @ est.rotation.T),
                           np.array(row["t"]) - est.translation,
                           [s - est.scale]])
    assert np.all(np.abs(diff / sd) < 0.03)


def test_method_3_improves_on_methods_1_and_2():
    """The printed ordering J1 > J2 > J3 holds for our three methods."""
    a, b, va, vb = gps_istanbul()
    j3 = sim.estimate_similarity(a, b, va, vb).cost
    assert _cost(_method1()) > _cost(_method2()) > j3


def test_translation_digits_are_float64_noise():
    """Equivalent float64 orderings spread t by ~1e-8; exact decimals by 1e-6."""
    from decimal import Decimal, getcontext
    from fractions import Fraction

    from lie_registration.apps.datasets import _MAR_1998, _OCT_1997

    a, b, _, _ = gps_istanbul()
    c, cp = a.mean(axis=0), b.mean(axis=0)
    m1 = _method1()
    # Same maths, 1/s applied before or after the SVD.
    r_alt = sim.svd_rotation(a - c, b - cp)
    t_alt = cp - m1.scale * r_alt @ c
    spread = np.abs(t_alt - m1.translation).max()
    assert 1e-9 < spread < 3e-8

    # The spread-ratio scale in exact arithmetic on the printed decimals.
    def spread2(rows):
        pts = [[Fraction(str(x)) for x in p] for p in rows]
        cen = [sum(p[k] for p in pts) / 5 for k in range(3)]
        return sum((p[k] - cen[k]) ** 2 for p in pts for k in range(3))

    getcontext().prec = 40
    ratio = spread2(_MAR_1998) / spread2(_OCT_1997)
    s_exact = (Decimal(ratio.numerator) / Decimal(ratio.denominator)).sqrt()
    ds = float(s_exact - Decimal(m1.scale))
    assert 1e-14 < abs(ds) < 1e-11
    # That scale error alone moves t = r'_c - s R r_c by micrometres, a
    # thousand times the last printed digit.
    assert np.abs(ds * m1.rotation @ c).max() > 1e-7
