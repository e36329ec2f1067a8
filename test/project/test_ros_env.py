"""tools/ros_env.sh: LOCALHOST discovery always, the caller's domain kept."""

import os
import subprocess

import pytest

SCRIPT = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__)))), "tools", "ros_env.sh")


def _run(**env):
    base = {k: v for k, v in os.environ.items()
            if k not in ("ROS_DOMAIN_ID", "LIE_REGISTRATION_DOMAIN_ID",
                         "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    base.update(env)
    out = subprocess.run(
        [SCRIPT, "sh", "-c", 'echo "$ROS_DOMAIN_ID '
         '$ROS_AUTOMATIC_DISCOVERY_RANGE [$ROS_STATIC_PEERS]"'],
        env=base, capture_output=True, text=True, timeout=10)
    return out.returncode, out.stdout.split(), out.stderr


def test_keeps_the_callers_domain_and_forces_localhost():
    """Two terminals exporting ROS_DOMAIN_ID=42 land in the same domain."""
    for _ in range(2):
        rc, out, _ = _run(ROS_DOMAIN_ID="42",
                          ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET")
        assert rc == 0 and out == ["42", "LOCALHOST", "[]"]


def test_project_variable_wins_then_a_domain_of_its_own():
    """LIE_REGISTRATION_DOMAIN_ID overrides; without any, 1..100."""
    rc, out, _ = _run(ROS_DOMAIN_ID="42", LIE_REGISTRATION_DOMAIN_ID="13")
    assert rc == 0 and out[:2] == ["13", "LOCALHOST"]
    rc, out, _ = _run()
    assert rc == 0 and 1 <= int(out[0]) <= 100 and out[1] == "LOCALHOST"


@pytest.mark.parametrize("bad", ["abc", "-1", "233"])
def test_refuses_a_domain_that_is_not_one(bad):
    """A malformed id is refused before anything starts."""
    rc, out, err = _run(ROS_DOMAIN_ID=bad)
    assert rc == 2 and not out and "ROS_DOMAIN_ID" in err


def test_the_loopback_profile_whatever_the_caller_exported():
    """An exported (unconfined) profile is replaced by the loopback one."""
    base = dict(os.environ, FASTRTPS_DEFAULT_PROFILES_FILE=os.path.join(
        os.path.dirname(SCRIPT), "..", "config", "fastdds_large_data.xml"))
    out = subprocess.run([SCRIPT, "sh", "-c",
                          'echo "$FASTRTPS_DEFAULT_PROFILES_FILE"'],
                         env=base, capture_output=True, text=True, timeout=10)
    path = out.stdout.strip()
    assert out.returncode == 0 and path.endswith("tools/fastdds_loopback.xml")
    with open(path) as f:
        assert "<address>127.0.0.1</address>" in f.read()
    assert os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] == path  # conftest
