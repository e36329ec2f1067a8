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
    out = run_main(module, ["--ros-args"] + args)
    assert out[0].endswith(f"[{module}]: {expected}"), out


def run_main(module: str, args) -> list:
    """Run a node's main as ``ros2 run`` does; return its one output line."""
    proc = subprocess.run(
        [sys.executable, "-m", f"lie_registration.ros.{module}"] + args,
        capture_output=True, text=True, timeout=120,
        env=dict(os.environ, RCUTILS_COLORIZED_OUTPUT="0"))
    out = (proc.stdout + proc.stderr).strip().splitlines()
    assert proc.returncode == 2, out
    assert len(out) == 1 and out[0].startswith("[ERROR]"), out
    return out


@pytest.mark.parametrize("module,name", [
    ("registration_node", "registration_node"),
    ("lifecycle_node", "registration_node"),
    ("disparity_node", "disparity_node")])
def test_main_of_each_node_refuses_a_bad_params_file(tmp_path, module, name):
    """The console scripts: a non-UTF-8 --params-file, one line, exit 2."""
    path = params_file(tmp_path, "not UTF-8")
    out = run_main(module, ["--ros-args", "-p", "use_sim_time:=false",
                            "--params-file", path])
    assert out[0].endswith(f"[{name}]: --params-file {path}: not UTF-8 "
                           f"text (byte 56); a parameter file is YAML "
                           f"(node_name: ros__parameters: ...)"), out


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


# -- the command line's --params-file, before rclpy.init ---------------------
PARAMS_FILES = {   # name: (file content or None for no file, expected text)
    "bad YAML": (b"registration_node:\n  ros__parameters:\n"
                 b"    node.mode: [unclosed\n",
                 "not valid YAML at line 4, column 1: expected ',' or ']', "
                 "but got '<stream end>' (while parsing a flow sequence "
                 "from line 3, column 16)"),
    "not UTF-8": (b"registration_node:\n  ros__parameters:\n"
                  b"    node.mode: caf\xe9\n",
                  "not UTF-8 text (byte 56); a parameter file is YAML"),
    "a key twice": (b"/**:\n  ros__parameters:\n    covariance:\n"
                    b"      sigma: 0.05\n      sigma: 5.0\n",
                    "not valid YAML at line 5, column 7: the key 'sigma' is "
                    "given twice in one mapping"),
    "missing": (None, "cannot read it: No such file or directory"),
    "a directory": ("dir", "is a directory, not a file"),
    "a scalar": (b"just a string\n",
                 "the top level must map node names to ros__parameters"),
    "mixed list (rcl's rule)": (
        b"/**:\n  ros__parameters:\n    node.sensor_to_base: [0.0, 'a']\n",
        "Couldn't parse params file: '--params-file {path}'. Error: "
        "Sequence should be of same type. Value type 'string' do not "
        "belong at line_num 3"),
    "wrong type": (b"/**:\n  ros__parameters:\n    node:\n      slop: abc\n"
                   b"    stride: abc\n",
                   "parameter {name} must be {kind}, got 'abc' (from "
                   "--params-file {path})"),
}
WRONG_TYPE = {"disparity_node": ("stride", "an integer")}


def params_file(tmp_path, case: str) -> str:
    """Write the parameter file of ``case``; return its path."""
    content = PARAMS_FILES[case][0]
    path = tmp_path / "params.yaml"
    if content == "dir":
        path.mkdir()
    elif content is not None:
        path.write_bytes(content)
    return str(path)


def node_class(module: str):
    """Return the node class of ``lie_registration.ros.<module>``."""
    from lie_registration.ros import (disparity_node, lifecycle_node,
                                      registration_node)
    return {"registration_node": registration_node.RegistrationNode,
            "registration_lifecycle_node":
                lifecycle_node.RegistrationLifecycleNode,
            "disparity_node": disparity_node.DisparityNode}[module]


@pytest.mark.parametrize("case", list(PARAMS_FILES))
@pytest.mark.parametrize("module", ["registration_node",
                                    "registration_lifecycle_node",
                                    "disparity_node"])
def test_a_bad_params_file_is_one_line_naming_it(tmp_path, capfd, case,
                                                 module):
    """spin_node: each malformed --params-file is one line, exit 2."""
    from lie_registration.ros.spin import spin_node
    path = params_file(tmp_path, case)

    def accepted():
        raise AssertionError(f"the node was built: {case} accepted")
    # Only a refused value needs the node; the rest end before rclpy.init.
    make = node_class(module) if case == "wrong type" else accepted
    status = spin_node(make, [module, "--ros-args", "--params-file", path],
                       module)
    err = capfd.readouterr().err.strip().splitlines()
    assert status == 2, err
    assert len(err) == 1 and "Traceback" not in err[0], err
    name, kind = WRONG_TYPE.get(module, (
        "node.slop", "a number with a decimal point (e.g. 0.5)"))
    expected = PARAMS_FILES[case][1].format(path=path, name=name, kind=kind)
    assert f"[{module}]: " in err[0] and expected in err[0], err
    assert path in err[0], err
    assert not rclpy.ok()                 # no context left behind
