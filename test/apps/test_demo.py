"""
The demo: its generator (deterministic, as documented) and its runner.

The runner is exercised end to end as ``make demo`` runs it (a process of
its own: node in-process, replay through DDS, table, GPS example).
"""

import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from lie_registration.apps import demo
from lie_registration.apps import demo_bag as demo_data
from lie_registration.apps.cli import main
from lie_registration.rosmsg import bags


@pytest.fixture(scope="module")
def pairs():
    """Generate the demo pairs once."""
    return demo_data.demo_pairs()


def test_generator_is_deterministic_and_fast(pairs):
    """The same seed gives the same clouds, in well under 10 s."""
    t0 = time.perf_counter()
    again = demo_data.demo_pairs()
    assert time.perf_counter() - t0 < 10.0
    for a, b in zip(pairs, again):
        assert a.stamp_ns == b.stamp_ns and a.label == b.label
        assert np.array_equal(a.source.points, b.source.points)
        assert np.array_equal(a.target.covariances, b.target.covariances)
        assert np.array_equal(a.truth.matrix(), b.truth.matrix())
    other = demo_data.demo_pairs(seed=1)
    assert not np.array_equal(other[0].source.points, pairs[0].source.points)


def test_pairs_are_as_documented(pairs):
    """Check the LiDAR pairs (scale changes) and stereo pairs (anisotropic V)."""
    kinds = [p.kind for p in pairs]
    assert kinds.count("lidar") == len(demo_data.LIDAR_PAIRS) >= 3
    assert kinds.count("stereo") == len(demo_data.STEREO_PAIRS) >= 2
    assert any(p.truth.scale != 1.0 for p in pairs if p.kind == "lidar")
    assert any(p.truth.scale != 1.0 for p in pairs if p.kind == "stereo")
    for p in pairs:
        assert p.source.covariance_kind == "absolute"
        assert p.source.stamp == p.target.stamp == p.stamp_ns
        assert len(p.source) > 5000 and len(p.target) > 5000
        sd = np.sqrt(np.linalg.eigvalsh(p.source.covariances))
        ratio = np.median(sd[:, 2] / sd[:, 0])
        if p.kind == "stereo":
            assert ratio > 10        # long along the viewing ray
        else:
            assert ratio > 1.1       # range vs bearing errors
    stamps = [p.stamp_ns for p in pairs]
    assert np.all(np.diff(stamps) == demo_data.PERIOD_NS)


def test_demo_bag_content(tmp_path, pairs):
    """Clouds with cov_* fields, truth on /demo/truth, a few MB."""
    path = tmp_path / "demo"
    demo_data.write_demo_bag(path)
    size = sum(f.stat().st_size for f in path.iterdir())
    assert size < 10e6
    reader = bags.open_reader(path)
    assert bags.bag_topics(reader) == {
        demo_data.SOURCE_TOPIC: bags.POINTCLOUD2, demo_data.TARGET_TOPIC: bags.POINTCLOUD2,
        demo_data.TRUTH_TOPIC: "std_msgs/msg/String"}
    n = 0
    for topic, log_ns, msg in bags.iter_messages(
            reader, [demo_data.SOURCE_TOPIC, demo_data.TARGET_TOPIC]):
        names = [f.name for f in msg.fields]
        assert names[:3] == ["x", "y", "z"]
        assert {"cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz",
                "cov_zz"} <= set(names)
        stamp = msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec
        assert log_ns - stamp in (demo_data.SOURCE_DELAY_NS, demo_data.TARGET_DELAY_NS)
        n += 1
    reader.close()
    assert n == 2 * len(pairs)
    truth = demo_data.read_truth(path)
    assert [r["stamp_ns"] for r in truth] == [p.stamp_ns for p in pairs]
    for rec, p in zip(truth, pairs):
        assert np.allclose(demo_data.truth_estimate(rec).matrix(),
                           p.truth.matrix(), rtol=0, atol=1e-15)


def test_table_reports_a_missing_pair(pairs):
    """A pair without output says so; the others show est and true rows."""
    truth = [p.truth_dict() for p in pairs[:2]]
    results = {pairs[0].stamp_ns: (pairs[0].truth, {
        "sigma_hat": "0.97", "latency_ms": "12.5"})}
    table = demo.format_table(truth, results)
    assert "no output (the pair failed or was dropped)" in table
    first = [line for line in table.splitlines() if line.startswith(" 1")]
    assert first and "0.97" in first[0] and "12.5" in first[0]
    assert "0.0000" in first[0]              # zero rotation error


def test_generate_only_and_option_errors(tmp_path, capsys):
    """--generate-only writes the bag; bad options are one line, exit 1."""
    path = tmp_path / "kept"
    assert main(["demo", "--bag", str(path), "--generate-only"]) == 0
    assert (path / "metadata.yaml").exists()
    assert "demo bag: " in capsys.readouterr().out
    assert main(["demo", "--generate-only"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["lie-registration: error: --generate-only needs --bag "
                   "PATH"]
    assert main(["demo", "--rate", "0"]) == 1
    assert "--rate must be > 0" in capsys.readouterr().err


def test_make_demo_runs_end_to_end():
    """The demo as make runs it: exit 0, every pair, the table, GPS, < 60 s."""
    env = dict(os.environ)
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "lie_registration.apps.demo",
                           "--rate", "2"], capture_output=True, text=True,
                          timeout=120, env=env)
    wall = time.monotonic() - t0
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    n = len(demo_data.LIDAR_PAIRS) + len(demo_data.STEREO_PAIRS)
    assert f"{n} of {n} pairs registered" in out
    rows = re.findall(r"^ ?\d+  (lidar|stereo) +est +(.*)$", out, re.M)
    assert len(rows) == n
    for _, rest in rows:
        cells = rest.split()
        rot_err, trans_err_mm = float(cells[-5]), float(cells[-4])
        assert rot_err < 0.3 and trans_err_mm < 20.0, rest
    assert "GPS Istanbul" in out and "Method 3" in out
    assert wall < 60.0
