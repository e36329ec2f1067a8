"""benchmarks/harness.py: the conventions every benchmark's figures rely on."""

import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__)))), "benchmarks"))

import harness  # noqa: E402
import peers  # noqa: E402
from lie_registration.estimation import so3  # noqa: E402
from lie_registration.estimation.estimate import SimilarityEstimate  # noqa


def test_pose_errors_units_and_matrix_form():
    truth = SimilarityEstimate(rotation=so3.exp([0.0, 0.0, 0.3]),
                               translation=[1.0, 2.0, 3.0], scale=2.0)
    est = SimilarityEstimate(
        rotation=so3.exp([0.0, 0.0, 0.3 + np.radians(2.0)]),
        translation=[1.0, 2.0, 3.5], scale=2.02)
    e = harness.pose_errors(est, truth)
    assert np.isclose(e["rotation_deg"], 2.0)
    assert np.isclose(e["translation_m"], 0.5)
    assert np.isclose(e["scale_rel"], 0.01)
    m = harness.pose_errors(est.matrix(), truth.matrix())
    assert np.allclose([m[k] for k in e], list(e.values()))


def test_compare_interleaves_and_keeps_the_warmup_result():
    calls = []
    out = harness.compare({"a": lambda: calls.append("a") or 1,
                           "b": lambda: calls.append("b") or 2}, repeats=3)
    assert calls == ["a", "b"] + ["a", "b"] * 3
    assert out["a"].result == 1 and len(out["b"].wall) == 3
    assert harness.ratio(out, "a", "b") > 0


def test_publish_replaces_only_its_own_section(tmp_path):
    path = str(tmp_path / "R.md")
    with open(path, "w") as f:
        f.write("# Results\n\nkept text\n")
    harness.publish(path, "speed", "| a |\n|---|\n| 1 |")
    harness.publish(path, "trust", "trust table")
    harness.publish(path, "speed", "| a |\n|---|\n| 2 |")
    text = open(path).read()
    assert "kept text" in text and "trust table" in text
    assert "| 2 |" in text and "| 1 |" not in text
    assert text.count("<!-- speed:begin -->") == 1


def test_markdown_table():
    t = harness.markdown_table([{"x": 1.23456, "y": "s"}], ["x", "y"])
    assert t.splitlines() == ["| x | y |", "|---|---|", "| 1.235 | s |"]


def test_pose_errors_relative_translation_uses_the_true_scale():
    truth = SimilarityEstimate(translation=[0.0, 0.0, 0.0], scale=2.0)
    est = SimilarityEstimate(translation=[0.0, 0.3, 0.4], scale=2.0)
    e = harness.pose_errors(est, truth, extent=5.0)
    assert np.isclose(e["translation_m"], 0.5)
    assert np.isclose(e["translation_rel"], 0.5 / (2.0 * 5.0))
    assert "translation_rel" not in harness.pose_errors(est, truth)


def test_error_vector_is_the_log_of_the_rotation_error():
    w = np.array([0.01, -0.02, 0.03])
    est = SimilarityEstimate(rotation=so3.exp([0.2, 0.1, -0.4]),
                             translation=[1.0, 2.0, 3.0], scale=1.5)
    truth = SimilarityEstimate(rotation=so3.exp(w) @ est.rotation,
                               translation=[1.1, 2.0, 2.9], scale=1.6)
    e = harness.error_vector(est, truth)
    assert np.allclose(e, [*w, 0.1, 0.0, -0.1, 0.1])


def test_d2_monte_carlo_matches_chi_square():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(7, 7))
    cov = a @ a.T + 0.1 * np.eye(7)
    cov[6, :] = cov[:, 6] = 0.0            # scale fixed: six free
    e = rng.multivariate_normal(np.zeros(7), cov, size=4000)
    d2 = [harness.mahalanobis2(x, cov) for x in e]
    s = harness.d2_summary(d2 + [float("nan")], 6)
    assert s["runs"] == 4001 and s["dof"] == 6
    assert abs(s["median_d2"] - s["chi2_median"]) < 0.25
    assert abs(s["covered_95"] - 0.95) < 0.015
    assert np.isnan(harness.mahalanobis2(e[0], None))
    assert np.isnan(harness.mahalanobis2(e[0], np.zeros((7, 7)), range(7)))


def test_write_json_is_strict_json(tmp_path, monkeypatch):
    monkeypatch.setattr(harness, "RESULTS_DIR", str(tmp_path))
    timing = harness.compare({"a": lambda: None}, repeats=2)["a"]
    path = harness.write_json("x", {"v": np.float32(1.5), "bad": np.inf,
                                    "a": np.arange(2), "t": timing,
                                    "pair": (1, float("nan"))})
    text = open(path).read()
    assert "Infinity" not in text and "NaN" not in text
    doc = json.loads(text)
    assert doc["v"] == 1.5 and doc["bad"] is None and doc["a"] == [0, 1]
    assert doc["pair"] == [1, None] and len(doc["t"]["wall_s"]) == 2
    assert doc["machine"]["cpus"] == os.cpu_count()


def _args(**kw):
    p = harness.arguments("x")
    return p.parse_args([f"--{k.replace('_', '-')}" for k, v in kw.items()
                         if v])


def test_report_publishes_to_results_and_a_new_docs_page(
        tmp_path, monkeypatch):
    monkeypatch.setattr(harness, "RESULTS_DIR", str(tmp_path / "results"))
    monkeypatch.setattr(harness, "RESULTS_MD", str(tmp_path / "R.md"))
    monkeypatch.setattr(harness, "ROOT", str(tmp_path))
    harness.report("bench_x", _args(quick=True), {"a": 1}, "smoke",
                   heading="X", docs="speed.md")
    assert os.path.exists(tmp_path / "results" / "bench_x_quick.json")
    assert not os.path.exists(tmp_path / "R.md")           # quick: no tables
    harness.report("bench_x", _args(), {"a": 1}, "| t |\n|---|\n| 1 |",
                   heading="X", docs="speed.md")
    page = open(tmp_path / "docs" / "speed.md").read()
    assert page.startswith("# Speed\n")
    assert "## X (`benchmarks/bench_x.py`)\n" in page
    assert "<!-- bench_x:begin -->" in page and "| 1 |" in page
    assert "| 1 |" in open(tmp_path / "R.md").read()
    doc = json.load(open(tmp_path / "results" / "bench_x.json"))
    assert doc["a"] == 1 and doc["arguments"]["repeats"] == 5
    harness.report("bench_x", _args(no_publish=True), {}, "new",
                   docs="speed.md")
    assert "new" not in open(tmp_path / "docs" / "speed.md").read()
    # A script option's section of its own: headed by the command, and
    # the script's other section left as it was.
    harness.report("bench_x_curve", _args(), {}, "| c |\n|---|\n| 2 |",
                   heading="C", docs="speed.md", command="bench_x.py --c")
    page = open(tmp_path / "docs" / "speed.md").read()
    assert "## C (`benchmarks/bench_x.py --c`)\n" in page
    assert "| 1 |" in page and "| 2 |" in page
    assert os.path.exists(tmp_path / "results" / "bench_x_curve.json")


def test_to_estimate_round_trip_and_reflection():
    s = SimilarityEstimate(rotation=so3.exp([0.3, -0.2, 0.1]),
                           translation=[1.0, 2.0, 3.0], scale=0.7)
    back = peers.to_estimate(s.matrix())
    assert np.allclose(back.matrix(), s.matrix())
    assert peers.to_estimate(np.diag([1.0, 1.0, -1.0, 1.0])) is None


def test_small_gicp_peer_recovers_the_drive_motion():
    source, target, truth = peers.drive_pair(0, beams=16, azimuth_steps=360)
    assert np.isclose(np.linalg.norm(truth.translation), np.hypot(1, 0.05))
    run = peers.small_gicp_gicp(0.5, 1)
    est, info = run(source, target)
    e = harness.pose_errors(est, truth)
    assert e["rotation_deg"] < 0.5 and e["translation_m"] < 0.1
    assert run.params["downsampling_resolution"] == 0.5
    assert info["converged"]
