"""The loop's approach on every COARSE_STRIDE-th point (registration/loop)."""

import numpy as np

from lie_registration import register, RegistrationConfig
from lie_registration.clouds import simulate
from lie_registration.estimation import so3
from lie_registration.registration import loop
from lie_registration.registration.prepared import PairProblem


def _sd_apart(a, b) -> float:
    """Return the Mahalanobis length of a - b under b's covariance."""
    e = np.concatenate([so3.log(a.rotation @ b.rotation.T),
                        a.translation - b.translation, [a.scale - b.scale]])
    return float(np.sqrt(e @ np.linalg.solve(b.covariance, e)))


def _query_kinds(monkeypatch) -> list:
    """Record each association's queries: "all", "thinned" or "sample"."""
    kinds = []
    run = PairProblem.associate

    def spy(self, est, max_distance, inflation, subsets=(None, None)):
        thinned = [np.arange(0, len(p), loop.COARSE_STRIDE)
                   for p in (self.src.points, self.tgt.points)]
        kinds.append("all" if subsets[0] is None else "thinned"
                     if all(np.array_equal(a, b) for a, b in
                            zip(subsets, thinned)) else "sample")
        return run(self, est, max_distance, inflation, subsets)

    monkeypatch.setattr(PairProblem, "associate", spy)
    return kinds


def _config() -> RegistrationConfig:
    cfg = RegistrationConfig()
    cfg.set("preprocess.voxel_size", 0.5)
    return cfg


def test_the_approach_thins_the_queries_and_keeps_the_fixed_point(
        monkeypatch):
    """Every 4th point of each cloud first; the estimate is all points'."""
    src, tgt, _ = simulate.lidar_pair(1)
    kinds = _query_kinds(monkeypatch)
    thinned = register(src, tgt, _config())
    approach = kinds.index("all")
    assert 1 <= approach <= loop.ROUND_ITERATIONS
    assert set(kinds[:approach]) == {"thinned"}
    assert "thinned" not in kinds[approach:]
    assert thinned.status == "ok" and thinned.converged
    # Without the approach: the same fixed point, within a fraction of
    # its standard deviation (the paths differ, the stopping rule stops
    # each within one).
    monkeypatch.setattr(loop, "COARSE_POINTS", 10 ** 9)
    kinds.clear()
    whole = register(src, tgt, _config())
    assert kinds[0] == "all" and "thinned" not in kinds
    assert _sd_apart(thinned.estimate, whole.estimate) < 0.5


def test_a_global_start_is_not_thinned(monkeypatch):
    """After a global start the first round queries every point."""
    src, tgt, _ = simulate.lidar_pair(1)
    kinds = _query_kinds(monkeypatch)
    res = register(src, tgt, _config(), initial="global")
    assert res.status == "ok"
    assert kinds[0] == "all" and "thinned" not in kinds
