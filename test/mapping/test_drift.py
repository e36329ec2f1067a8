"""
The odometry's drift per metre in the pose graph (mapping/drift.py).

A level circular drive whose odometry edges all carry one rotation per
metre, drawn per drive from the drift's prior, besides noise drawn from
their stated covariance (the magnitudes of the ray-cast HDL-64 drives:
about 5e-5 rad and a millimetre a step), and one stretch of every step,
closed at the start.  Loop closures cannot see the pitch and the stretch,
so the pose covariances after optimization must hold them: with
independent edges alone the median d^2 is several times chi-square.
"""

import numpy as np
import pytest

from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.mapping import drift
from lie_registration.mapping.graph import PoseGraph
from mapping.test_graph import pose_d2

gtsam = pytest.importorskip("gtsam")
SIGMA = np.array([4.5e-5, 4.5e-5, 4.5e-5, 1e-3, 7.5e-4, 2.6e-4])


def _circle(n, radius):
    """Return n level poses on a circle through the origin, heading along."""
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n - np.pi / 2
        poses.append(SimilarityEstimate(
            rotation=so3.exp([0.0, 0.0, a + np.pi / 2]),
            translation=radius * np.array([np.cos(a), np.sin(a) + 1, 0.0]),
            model="rigid"))
    return poses


def _noisy(rng, truth: SimilarityEstimate, rate=np.zeros(4)):
    """Return truth turned by rate[:3]/m and stretched by rate[3], noisy."""
    length = np.linalg.norm(truth.translation)
    e = rng.normal(size=6) * SIGMA
    cov = np.zeros((7, 7))
    cov[:6, :6] = np.diag(SIGMA ** 2)
    rotation = truth.rotation @ so3.exp(length * rate[:3])
    return SimilarityEstimate(rotation=so3.exp(-e[:3]) @ rotation,
                              translation=(1 + rate[3]) * truth.translation
                              - e[3:], covariance=cov, model="rigid")


def _drifting_loop(rng, n=60, radius=30.0):
    truth = _circle(n, radius)
    rate = rng.normal(size=4) * drift.DRIFT_SIGMA
    g = PoseGraph("rigid")
    pose = truth[0]
    g.add_node(pose)
    for k in range(1, n):
        z = _noisy(rng, truth[k - 1].inverse() @ truth[k], rate)
        pose = pose @ z
        g.add_node(pose)
        g.add_edge(k - 1, k, z, "odometry")
    for i, j in ((0, n - 1), (2, n - 3)):
        g.add_edge(i, j, _noisy(rng, truth[i].inverse() @ truth[j]), "loop")
    return g, truth


def test_pose_covariances_hold_the_drift():
    """d^2 of the poses against the marginals over Monte Carlo drives."""
    from scipy.stats import chi2
    rng = np.random.default_rng(3)
    d2 = []
    for _ in range(24):
        g, truth = _drifting_loop(rng)
        sol = g.optimize()
        assert set(sol.drift) == {0}
        d2 += [pose_d2(sol.poses[k], truth[k])
               for k in range(5, len(truth), 5)]
    ratio = np.median(d2) / chi2.median(6)
    assert 0.5 < ratio < 2.0, ratio


def test_drift_factor_jacobians_are_the_central_differences():
    """The CustomFactor's Jacobians against central differences."""
    rng = np.random.default_rng(4)
    xi = gtsam.Pose3(gtsam.Rot3.Rodrigues(rng.normal(size=3)),
                     rng.normal(size=3))
    xj = gtsam.Pose3(gtsam.Rot3.Rodrigues(rng.normal(size=3)),
                     rng.normal(size=3))
    z = xi.between(xj).retract(0.01 * rng.normal(size=6))
    b = 1e-3 * rng.normal(size=4)
    factor = drift.biased_between(0, 1, 7, z,
                                  gtsam.noiseModel.Unit.Create(6))
    values = gtsam.Values()
    values.insert(0, xi)
    values.insert(1, xj)
    values.insert(drift.key(7), b)
    jf = factor.linearize(values)
    a = jf.jacobian()[0]
    eps = 1e-6
    for block, (k, dim) in enumerate(((0, 6), (1, 6), (drift.key(7), 4))):
        for c in range(dim):
            d = np.zeros(dim)
            d[c] = eps
            errs = []
            for sign in (1, -1):
                v = gtsam.Values(values)
                if dim == 6:
                    v.update(k, values.atPose3(k).retract(sign * d))
                else:
                    v.update(k, values.atVector(k) + sign * d)
                errs.append(factor.unwhitenedError(v))
            numeric = (errs[0] - errs[1]) / (2 * eps)
            col = 6 * min(block, 2) + c
            np.testing.assert_allclose(a[:, col], numeric, atol=1e-6)
    # The drift's whole effect: |t_Z| b_w turns, b_s stretches the step.
    t = z.translation()
    np.testing.assert_allclose(
        factor.unwhitenedError(values),
        gtsam.Pose3.Logmap(z.between(xi.between(xj)))
        + np.r_[np.linalg.norm(t) * b[:3],
                b[3] * z.rotation().matrix().T @ t], atol=1e-12)
