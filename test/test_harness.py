"""benchmarks/harness.py: the conventions every benchmark's figures rely on."""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__))), "benchmarks"))

import harness  # noqa: E402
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
