"""RegistrationConfig: defaults, YAML with ros__parameters, validation."""

import pytest
import yaml

from lie_registration.registration.config import (ConfigError,
                                                  RegistrationConfig)

INSTALLED_YAML = "config/registration.yaml"


def test_installed_yaml_equals_the_defaults():
    """config/registration.yaml is the defaults, every parameter present."""
    cfg = RegistrationConfig.from_yaml(INSTALLED_YAML)
    assert cfg == RegistrationConfig()
    with open(INSTALLED_YAML) as f:
        params = yaml.safe_load(f)["/**"]["ros__parameters"]
    flat = {f"{sec}.{k}" for sec, block in params.items() for k in block}
    assert flat == set(RegistrationConfig().flat())


def test_every_parameter_is_documented_with_type_and_range():
    """Each field carries a description and a range or choices."""
    for name, value, meta in RegistrationConfig().parameters():
        assert meta["description"], name
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            lo, hi = meta["range"]
            assert lo is not None and lo <= value <= hi, name
        if isinstance(value, str) and meta["choices"]:
            assert value in meta["choices"], name


def test_yaml_round_trip_and_node_name_keys(tmp_path):
    """to_yaml / from_yaml round-trip; a node-name key works like /**."""
    cfg = RegistrationConfig()
    cfg.set("preprocess.voxel_size", 0.25)
    cfg.set("estimation.model", "rigid")
    cfg.set("covariance.origin", [0, 0, 1.8])
    path = tmp_path / "p.yaml"
    cfg.to_yaml(path)
    assert RegistrationConfig.from_yaml(path) == cfg
    named = tmp_path / "named.yaml"
    named.write_text("registration_node:\n  ros__parameters:\n"
                     "    use_sim_time: true\n"
                     "    outer:\n      max_iterations: 7\n")
    got = RegistrationConfig.from_yaml(named, node_name="registration_node")
    assert got.outer.max_iterations == 7
    bare = tmp_path / "bare.yaml"
    bare.write_text("correspondence:\n  gating_probability: 0.95\n")
    assert RegistrationConfig.from_yaml(
        bare).correspondence.gating_probability == 0.95


def test_flat_names_and_coercion():
    """Flat ROS names work; an int for a float is accepted, 2.0 for an int."""
    cfg = RegistrationConfig.from_dict({"preprocess.voxel_size": 1,
                                        "outer.max_iterations": 12.0})
    assert cfg.preprocess.voxel_size == 1.0
    assert isinstance(cfg.preprocess.voxel_size, float)
    assert cfg.outer.max_iterations == 12
    assert RegistrationConfig.from_dict(cfg.flat()) == cfg


@pytest.mark.parametrize("name,value,reason", [
    ("preprocess.voxel_size", -1.0, r"out of range \[0.0, 10000000.0\] m"),
    ("preprocess.voxel_size", "big", "must be a number"),
    ("estimation.model", "affine", "must be one of similarity, rigid"),
    ("outer.max_iterations", 2.5, "must be an integer"),
    ("node.publish_tf", "yes", "must be true or false"),
    ("covariance.origin", [0, 0], "must have 3 values"),
    ("correspondence.gating_probability", 1.5, "out of range"),
    ("preprocess.nothing", 1.0, "unknown parameter 'preprocess.nothing'"),
    ("nosection.x", 1.0, "unknown parameter 'nosection.x'"),
])
def test_invalid_values_are_refused_with_a_reason(name, value, reason):
    """Each bad value names the parameter and why."""
    with pytest.raises(ConfigError, match=reason):
        RegistrationConfig.from_dict({name: value})


def test_relations_between_values_are_checked():
    """min_range must stay below max_range."""
    with pytest.raises(ConfigError, match="min_range"):
        RegistrationConfig.from_dict({"preprocess.min_range": 50.0,
                                      "preprocess.max_range": 10.0})


def test_bad_files(tmp_path):
    """Missing and malformed YAML files give one clear line."""
    with pytest.raises(ConfigError, match="cannot read"):
        RegistrationConfig.from_yaml(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        RegistrationConfig.from_yaml(bad)


def test_covariance_model_spec_follows_the_chosen_model():
    """model_spec() passes only the chosen model's parameters."""
    cfg = RegistrationConfig()
    cfg.set("covariance.model", "isotropic")
    assert cfg.covariance.model_spec() == {"model": "isotropic",
                                           "sigma": 0.02}
    cfg.set("covariance.model", "surface")
    assert cfg.covariance.model_spec() == {"model": "surface", "k": 20}


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"),
                                 1e308])
def test_origin_refuses_nan_inf_and_absurd_values(bad):
    """covariance.origin and node.sensor_to_base elements are checked."""
    cfg = RegistrationConfig()
    with pytest.raises(ConfigError, match=r"covariance.origin\[1\]"):
        cfg.set("covariance.origin", [0.0, bad, 0.0])
    with pytest.raises(ConfigError, match=r"node.sensor_to_base\[0\]"):
        cfg.set("node.sensor_to_base", [bad, 0, 0, 0, 0, 0, 1])
    cfg.set("covariance.origin", [4.2e6, 2.3e6, 4.16e6])    # ECEF is fine


def test_sensor_to_base_needs_a_unit_quaternion():
    """A quaternion of norm 2 is refused by validate, with its norm."""
    cfg = RegistrationConfig()
    cfg.set("node.sensor_to_base", [0.1, 0, 0.3, 0, 0, 0, 2.0])
    with pytest.raises(ConfigError, match="norm 2"):
        cfg.validate()
    cfg.set("node.sensor_to_base", [0.1, 0, 0.3, 0, 0, 0.7071068, 0.7071068])
    cfg.validate()
