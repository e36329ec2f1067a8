"""A checkout without ../shared: the data tests skip with the reason."""

import os
import subprocess
import sys

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


def test_tests_needing_shared_data_skip_without_it(tmp_path):
    """No ../shared/data: those tests skip, saying where it was looked for."""
    env = dict(os.environ, LIE_REGISTRATION_SHARED_DATA=str(tmp_path / "no"))
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
         "test/clouds/test_cloud.py::test_reads_the_shared_kitti_scan",
         "test/registration/test_pipeline.py::test_real_kitti_pair_within_the_peer_"
         "tolerance"], cwd=REPO, env=env, capture_output=True, text=True,
        timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "3 skipped" in out.stdout
    assert "needs ../shared/data" in out.stdout and str(tmp_path / "no") in \
        out.stdout
