"""
Start-up parameters the nodes refuse: one line naming the parameter, exit 2.

``-p node.mode:=bogus``, ``-p preprocess.voxel_size:=-1.0``,
``-p node.slop:=abc`` (and their kin for disparity_node, the QoS
overrides and the relations between parameters) end the start with one
logged line that names the parameter, what it takes and what it got: no
traceback.  In-process the node raises StartupError (a ValueError).
"""

import os
import subprocess
import sys
import time

import pytest
import rclpy
from rclpy.parameter import Parameter

from lie_registration.ros.parameters import StartupError

pytestmark = pytest.mark.ros


@pytest.fixture
def context():
    """Return an initialised rclpy context; shut it down after."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    ctx.try_shutdown()


@pytest.mark.parametrize("name,value,expected", [
    ("node.mode", "bogus",
     "parameter node.mode must be one of pair, sequential; got 'bogus'"),
    ("preprocess.voxel_size", -1.0,
     "parameter preprocess.voxel_size must be within 0..1e+07 m, got -1.0"),
    ("node.slop", "abc", "parameter node.slop must be a number with a "
     "decimal point (e.g. 0.5), got 'abc'"),
    ("preprocess.voxel_size", 0.0,
     "parameter preprocess.voxel_size = 0.0 is out of range (0.0, 10000000.0]"
     " m or auto; auto (formerly 0) derives it"),
    ("outer.threads", 2.5,
     "parameter outer.threads must be an integer or auto, got 2.5"),
    ("correspondence.pair_k", 3, "correspondence.pair_k is no longer a "
     "parameter (fixed: PAIR_K = 10 in lie_registration/registration/"
     "correspondence.py)"),
    ("node.reliable", True, "node.reliable is no longer a parameter: set "
     "qos_overrides.<input topic>.subscription.reliability:=reliable"),
    ("node.sensor_to_base", [0.0, 0.0, 0.0],
     "parameter node.sensor_to_base must have 7 values, got 3"),
    ("covariance.sigma", 0.0, "parameter covariance.sigma must be within"),
    ("node.publish_tf", "yes",
     "parameter node.publish_tf must be true or false, got 'yes'"),
    ("qos_overrides./source/points.subscription.reliability", "bogus",
     "qos_overrides./source/points.subscription: a value is not a QoS "
     "setting"),
])
def test_registration_node_refuses_in_one_line(context, name, value,
                                               expected):
    """The registration node raises StartupError with a one-line reason."""
    from lie_registration.ros.registration_node import RegistrationNode
    with pytest.raises(StartupError) as err:
        RegistrationNode(context=context, parameter_overrides=[
            Parameter(name, value=value)])
    assert str(err.value).startswith(expected), str(err.value)
    assert "\n" not in str(err.value)
    assert isinstance(err.value, ValueError)


def test_relations_between_parameters_are_refused_too(context):
    """min_range above max_range: both in range, together refused."""
    from lie_registration.ros.registration_node import RegistrationNode
    with pytest.raises(StartupError, match=r"preprocess.min_range \(90.0\) "
                       r"must be below preprocess.max_range \(50.0\)"):
        RegistrationNode(context=context, parameter_overrides=[
            Parameter("preprocess.min_range", value=90.0),
            Parameter("preprocess.max_range", value=50.0)])


@pytest.mark.parametrize("name,value,expected", [
    ("stride", "abc", "parameter stride must be an integer, got 'abc'"),
    ("sigma_px", -1.0, "parameter sigma_px must be within 1e-06..100 px, "
     "got -1.0"),
    ("max_relative_error", 2.0, "parameter max_relative_error must be "
     "within 0.0001..1, got 2.0"),
])
def test_disparity_node_refuses_in_one_line(context, name, value, expected):
    """DisparityNode: the same one-line refusals."""
    from lie_registration.ros.disparity_node import DisparityNode
    with pytest.raises(StartupError) as err:
        DisparityNode(context=context, parameter_overrides=[
            Parameter(name, value=value)])
    assert str(err.value) == expected


@pytest.mark.parametrize("module,args,expected", [
    ("registration_node", ["-p", "node.mode:=bogus"],
     "parameter node.mode must be one of pair, sequential; got 'bogus'"),
    ("disparity_node", ["-p", "stride:=abc"],
     "parameter stride must be an integer, got 'abc'"),
])
def test_main_logs_one_line_and_exits_2(module, args, expected):
    """``ros2 run`` of a bad value: one ERROR line, status 2, no traceback."""
    proc = subprocess.run(
        [sys.executable, "-m", f"lie_registration.ros.{module}",
         "--ros-args"] + args, capture_output=True, text=True, timeout=120,
        env=dict(os.environ, RCUTILS_COLORIZED_OUTPUT="0"))
    out = (proc.stdout + proc.stderr).strip().splitlines()
    assert proc.returncode == 2, out
    assert len(out) == 1 and out[0].startswith("[ERROR]"), out
    assert out[0].endswith(f"[{module}]: {expected}"), out


def test_a_refused_node_leaves_the_graph(context):
    """The half-made node is destroyed: no registration_node stays behind."""
    from lie_registration.ros.disparity_node import DisparityNode
    from lie_registration.ros.lifecycle_node import RegistrationLifecycleNode
    from lie_registration.ros.registration_node import RegistrationNode
    probe = rclpy.create_node("startup_probe", context=context)
    try:
        for make, bad in ((RegistrationNode, ("node.slop", "abc")),
                          (RegistrationLifecycleNode, ("node.slop", "abc")),
                          (DisparityNode, ("stride", "abc"))):
            with pytest.raises(StartupError) as err:
                make(context=context, parameter_overrides=[
                    Parameter(bad[0], value=bad[1])])
            del err

            def gone():
                names = [n for n, _ in
                         probe.get_node_names_and_namespaces()]
                return not {"registration_node", "disparity_node"} & set(
                    names)
            end = time.monotonic() + 10
            while time.monotonic() < end and not gone():
                time.sleep(0.05)
            assert gone(), make
    finally:
        probe.destroy_node()
