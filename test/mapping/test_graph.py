"""
The pose graph: construction, GTSAM optimization, closure rejection, g2o.

Synthetic loops with known truth: odometry edges with noise drawn from
their stated covariance (in our (w, t) convention), loop edges exact up to
the same noise, and wrong loop edges far from the truth.
"""

import numpy as np
import pytest

from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.mapping import drift, tangent
from lie_registration.mapping.graph import PoseGraph
from lie_registration.mapping.tangent import GraphInputError

pytest.importorskip("gtsam")
SIGMA = np.array([2e-3, 2e-3, 4e-3, 0.02, 0.01, 0.01])   # w (rad), t (m)


def _circle(n, radius=20.0):
    """Return n poses around a circle (world <- node), heading tangential."""
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        poses.append(SimilarityEstimate(
            rotation=so3.exp([0.0, 0.0, a + np.pi / 2]),
            translation=np.array([radius * np.cos(a), radius * np.sin(a),
                                  0.1 * np.sin(3 * a)]), model="rigid"))
    return poses


def _noisy(rng, truth: SimilarityEstimate, sigma=SIGMA):
    """Return truth with noise drawn from diag(sigma^2) in (w, t)."""
    e = rng.normal(size=6) * sigma
    cov = np.zeros((7, 7))
    cov[:6, :6] = np.diag(sigma ** 2)
    return SimilarityEstimate(rotation=so3.exp(-e[:3]) @ truth.rotation,
                              translation=truth.translation - e[3:],
                              covariance=cov, model="rigid")


def _loop_graph(rng, n=60, loops=((0, 59), (5, 55), (10, 50)), wrong=()):
    truth = _circle(n)
    g = PoseGraph("rigid")
    pose = truth[0]
    g.add_node(pose)
    for k in range(1, n):
        z = _noisy(rng, truth[k - 1].inverse() @ truth[k])
        pose = pose @ z
        g.add_node(pose)
        g.add_edge(k - 1, k, z, "odometry")
    for i, j in loops:
        g.add_edge(i, j, _noisy(rng, truth[i].inverse() @ truth[j]), "loop")
    for i, j in wrong:
        z = truth[i].inverse() @ truth[j]
        z = SimilarityEstimate(rotation=so3.exp([0, 0, 0.3]) @ z.rotation,
                               translation=z.translation + [3.0, -2.0, 0.5],
                               model="rigid")
        z.covariance[:6, :6] = np.diag(SIGMA ** 2)
        g.add_edge(i, j, z, "loop")
    return g, truth


def _position_errors(poses, truth):
    return np.array([np.linalg.norm(p.translation - t.translation)
                     for p, t in zip(poses, truth)])


def pose_d2(pose: SimilarityEstimate, truth: SimilarityEstimate) -> float:
    """Return the pose error's d^2 against its marginal (rotation, translation)."""
    e = np.concatenate([so3.log(truth.rotation @ pose.rotation.T),
                        truth.translation - pose.translation])
    return float(e @ np.linalg.solve(pose.covariance[:6, :6], e))


def test_a_two_node_graph_returns_the_edge_covariance():
    """X1 = A Z, A fixed: its marginal is Z's (and the drift's) carried by A."""
    rng = np.random.default_rng(0)
    a = SimilarityEstimate(rotation=so3.exp([0.3, -0.2, 1.0]),
                           translation=np.array([4.0, -1.0, 2.0]),
                           model="rigid")
    z = _noisy(rng, SimilarityEstimate(rotation=so3.exp([0.1, 0.2, 0.3]),
                                       translation=np.array([1.0, 2.0, 0.0]),
                                       model="rigid"))
    m = rng.normal(size=(6, 6)) * 1e-2
    z.covariance[:6, :6] = m @ m.T + 1e-6 * np.eye(6)
    g = PoseGraph("rigid")
    g.add_node(a)
    g.add_node(a @ z)
    g.add_edge(0, 1, z)
    sol = g.optimize()
    # a's covariance is zero: Z's, plus its share of the drift's prior
    # (mapping/drift.py: L diag(sigma^2) L^T in GTSAM's tangent at Z).
    t = z.translation
    lift = np.zeros((6, 4))
    lift[:3, :3] = np.linalg.norm(t) * np.eye(3)
    lift[3:, 3] = z.rotation.T @ t
    c = tangent.covariance_to_gtsam(z) + \
        lift @ np.diag(drift.DRIFT_SIGMA ** 2) @ lift.T
    expected = (a @ SimilarityEstimate(
        rotation=z.rotation, translation=z.translation, model="rigid",
        covariance=tangent.covariance_from_gtsam(z, c))).covariance
    np.testing.assert_allclose(sol.poses[1].covariance, expected,
                               rtol=1e-4, atol=1e-10)
    np.testing.assert_allclose(sol.poses[1].matrix(), (a @ z).matrix(),
                               atol=1e-9)
    assert np.all(np.abs(sol.poses[0].covariance) < 1e-10)


def test_loop_closure_reduces_drift():
    """A circle with closures: the optimized poses are nearer the truth."""
    rng = np.random.default_rng(1)
    g, truth = _loop_graph(rng)
    before = _position_errors(g.nodes, truth)
    sol = g.optimize()
    after = _position_errors(sol.poses, truth)
    assert sol.inlier.all()
    assert after.max() < 0.5 * before.max()
    assert after[-1] < 0.2 * before[-1]


def test_pose_covariances_are_calibrated():
    """d^2 of the pose errors against the marginals, over Monte Carlo runs."""
    from scipy.stats import chi2
    rng = np.random.default_rng(2)
    d2 = []
    for _ in range(40):
        g, truth = _loop_graph(rng, n=30, loops=((0, 29), (3, 25)))
        sol = g.optimize()
        d2 += [pose_d2(sol.poses[k], truth[k]) for k in (10, 20, 29)]
    ratio = np.median(d2) / chi2.median(6)
    assert 0.8 < ratio < 1.25, ratio


def test_wrong_closures_are_rejected():
    """Closures 3 m and 17 deg off are outliers; the map is as without."""
    rng = np.random.default_rng(3)
    g, truth = _loop_graph(rng, wrong=((20, 40), (15, 45)))
    sol = g.optimize()
    kinds = np.array([e.kind for e in g.edges])
    assert sol.inlier[kinds == "odometry"].all()
    assert list(sol.inlier[-2:]) == [False, False]
    assert sol.inlier[-5:-2].all()
    clean = PoseGraph("rigid", g.nodes, g.edges[:-2]).optimize()
    np.testing.assert_allclose(_position_errors(sol.poses, truth),
                               _position_errors(clean.poses, truth),
                               atol=1e-6)
    naive = g.optimize(robust=False)
    assert _position_errors(naive.poses, truth).max() > \
        3 * _position_errors(sol.poses, truth).max()


def test_parts_without_edges_between_them_are_anchored_each():
    """Two chains without a link: each is fixed at its first node."""
    rng = np.random.default_rng(4)
    truth = _circle(8)
    g = PoseGraph("rigid")
    for t in truth:
        g.add_node(t)
    for k in (1, 2, 3, 5, 6, 7):
        g.add_edge(k - 1, k, _noisy(rng, truth[k - 1].inverse() @ truth[k]))
    assert g.anchors() == [0, 4]
    sol = g.optimize()
    assert np.all(np.abs(sol.poses[4].covariance) < 1e-10)


def test_g2o_round_trip(tmp_path):
    """
    write_g2o then read_g2o gives the same nodes, edges, covariances.

    gtsam.writeG2o prints 6 significant digits: equal to that precision.
    """
    rng = np.random.default_rng(5)
    g, _ = _loop_graph(rng, n=12, loops=((0, 11),))
    path = tmp_path / "graph.g2o"
    g.write_g2o(path)
    back = PoseGraph.read_g2o(path)
    assert len(back.nodes) == len(g.nodes)
    assert [(e.target, e.source, e.kind) for e in back.edges] == \
        [(e.target, e.source, e.kind) for e in g.edges]
    for a, b in zip(g.nodes, back.nodes):
        np.testing.assert_allclose(a.matrix(), b.matrix(), rtol=1e-5,
                                   atol=1e-5)
    for a, b in zip(g.edges, back.edges):
        np.testing.assert_allclose(a.measurement.matrix(),
                                   b.measurement.matrix(), rtol=1e-5,
                                   atol=1e-5)
        ca, cb = a.measurement.covariance, b.measurement.covariance
        assert np.abs(ca - cb).max() < 1e-4 * np.abs(ca).max()


def test_bad_edges_are_refused():
    """Unknown kinds, missing nodes and self-loops raise GraphInputError."""
    g = PoseGraph("rigid")
    g.add_node(SimilarityEstimate())
    g.add_node(SimilarityEstimate())
    with pytest.raises(GraphInputError, match="kind"):
        g.add_edge(0, 1, SimilarityEstimate(), "wheel")
    with pytest.raises(GraphInputError, match="two different"):
        g.add_edge(0, 0, SimilarityEstimate())
    with pytest.raises(GraphInputError, match="two different"):
        g.add_edge(0, 5, SimilarityEstimate())
    with pytest.raises(GraphInputError, match="no nodes"):
        PoseGraph().optimize()
    with pytest.raises(GraphInputError, match="SE\\(3\\)"):
        PoseGraph("similarity").write_g2o("x.g2o")


def test_similarity_graph_corrects_scale_drift():
    """Sim(3) edges whose scale wanders: a closure restores it and the place."""
    rng = np.random.default_rng(6)
    truth = _circle(40)
    g = PoseGraph("similarity")
    pose = SimilarityEstimate(rotation=truth[0].rotation,
                              translation=truth[0].translation)
    g.add_node(pose)
    sigma = np.concatenate([SIGMA, [0.02]])     # 2 % of scale a step
    cov = np.diag(sigma ** 2)
    for k in range(1, 40):
        z = truth[k - 1].inverse() @ truth[k]
        e = rng.normal(size=7) * sigma
        z = SimilarityEstimate(rotation=so3.exp(-e[:3]) @ z.rotation,
                               translation=z.translation - e[3:6],
                               scale=1.0 - e[6], covariance=cov.copy())
        pose = pose @ z
        g.add_node(pose)
        g.add_edge(k - 1, k, z, "odometry")
    loop = truth[0].inverse() @ truth[39]
    loop = SimilarityEstimate(rotation=loop.rotation,
                              translation=loop.translation,
                              covariance=np.diag(sigma ** 2) * 1e-2)
    g.add_edge(0, 39, loop, "loop")
    before = abs(g.nodes[39].scale - 1.0)
    sol = g.optimize()
    assert sol.inlier.all()
    assert abs(sol.poses[39].scale - 1.0) < 0.1 * before
    assert sol.poses[39].covariance[6, 6] > 0
    assert np.linalg.norm(sol.poses[39].translation
                          - truth[39].translation) < 0.1


def test_confident_wrong_closures_are_gated_by_the_odometry():
    """Two places 40 m apart claimed the same, at mm: dropped before GNC."""
    rng = np.random.default_rng(8)
    g, truth = _loop_graph(rng)
    for i, j in ((10, 40), (25, 55)):
        z = SimilarityEstimate(model="rigid")     # "the same place"
        z.covariance[:6, :6] = np.diag((SIGMA * 1e-2) ** 2)
        g.add_edge(i, j, z, "loop")
    keep = g.gate()
    assert list(keep[-2:]) == [False, False] and keep[:-2].all()
    sol = g.optimize()
    clean = PoseGraph("rigid", g.nodes, g.edges[:-2]).optimize()
    np.testing.assert_allclose(_position_errors(sol.poses, truth),
                               _position_errors(clean.poses, truth),
                               atol=1e-6)
