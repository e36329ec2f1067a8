"""RegistrationConfig: defaults, YAML with ros__parameters, validation."""

import importlib
import re

import pytest

from lie_registration.registration.config import (ConfigError,
                                                  RegistrationConfig)

# The parameters people set (issue 22): each one is public for a reason
# (docs/cli.md); a new one is a decision, not an accident.
PUBLIC = {"preprocess.voxel_size", "preprocess.min_range",
          "preprocess.max_range", "covariance.model", "covariance.kind",
          "covariance.sigma", "covariance.sigma_angle", "covariance.origin",
          "correspondence.method", "estimation.model", "estimation.robust",
          "outer.initial", "outer.fallback", "outer.threads",
          "odometry.model"}


def test_the_public_parameters_are_the_ones_people_set():
    """Fifteen parameters in six sections; auto where the data decide."""
    cfg = RegistrationConfig()
    assert set(cfg.flat()) == PUBLIC
    assert [n for n, v in cfg.flat().items() if v is None] == [
        "preprocess.voxel_size", "outer.threads"]


def test_every_parameter_is_documented_with_type_and_range():
    """Each field carries a description and a range or choices."""
    for name, value, meta in RegistrationConfig().parameters():
        assert meta["description"], name
        if meta["type"] in (int, float, list):
            lo, hi = meta["range"]
            assert lo is not None and hi is not None, name
            for v in value if isinstance(value, list) else [value]:
                assert v is None or lo <= v <= hi, name
        if meta["type"] is str:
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
    assert "voxel_size: 0.25" in path.read_text()
    auto = tmp_path / "auto.yaml"
    RegistrationConfig().to_yaml(auto)
    assert "voxel_size: auto" in auto.read_text()
    assert RegistrationConfig.from_yaml(auto) == RegistrationConfig()
    named = tmp_path / "named.yaml"
    named.write_text("registration_node:\n  ros__parameters:\n"
                     "    use_sim_time: true\n    node:\n      mode: pair\n"
                     "    outer:\n      threads: 2\n")
    got = RegistrationConfig.from_yaml(named, node_name="registration_node")
    assert got.outer.threads == 2
    bare = tmp_path / "bare.yaml"
    bare.write_text("covariance:\n  sigma: 0.05\n")
    assert RegistrationConfig.from_yaml(bare).covariance.sigma == 0.05


def test_auto_is_none_and_flat_names_coerce():
    """The text auto reads as None; an int for a float, 2.0 for an int."""
    cfg = RegistrationConfig.from_dict({"preprocess.voxel_size": 1,
                                        "outer.threads": 2.0})
    assert cfg.preprocess.voxel_size == 1.0
    assert isinstance(cfg.preprocess.voxel_size, float)
    assert cfg.outer.threads == 2 and isinstance(cfg.outer.threads, int)
    assert RegistrationConfig.from_dict(cfg.flat()) == cfg
    cfg.set("preprocess.voxel_size", "auto")
    cfg.set("outer.threads", " Auto ")
    assert cfg.preprocess.voxel_size is None and cfg.outer.threads is None
    cfg.set("preprocess.max_range", "1e8")      # YAML 1.1 reads a string
    assert cfg.preprocess.max_range == 1e8


@pytest.mark.parametrize("name,value,reason", [
    ("preprocess.voxel_size", -1.0,
     r"out of range \(0.0, 10000000.0\] m or auto"),
    ("preprocess.voxel_size", 0.0, r"auto \(formerly 0\) derives it"),
    ("preprocess.voxel_size", "big", "must be a number or auto"),
    ("preprocess.voxel_size", True, "must be a number or auto"),
    ("estimation.model", "affine", "must be one of similarity, rigid"),
    ("covariance.model", "rectified_stereo", "must be one of isotropic"),
    ("outer.threads", 2.5, "must be an integer or auto"),
    ("estimation.robust", "yes", "must be true or false"),
    ("covariance.origin", [0, 0], "must have 3 values"),
    ("covariance.origin", "0 0 0", "must be a list of numbers"),
    ("covariance.sigma", 0.0, r"out of range \[1e-09, 1000.0\] m"),
    ("preprocess.nothing", 1.0, "unknown parameter 'preprocess.nothing'; "
     "preprocess has voxel_size, min_range, max_range"),
    ("nosection.x", 1.0, "unknown parameter 'nosection.x'"),
    ("node.mode", "pair", "unknown parameter 'node.mode'"),
])
def test_invalid_values_are_refused_with_a_reason(name, value, reason):
    """Each bad value names the parameter and why, in one line."""
    with pytest.raises(ConfigError, match=reason) as err:
        RegistrationConfig.from_dict({name: value})
    assert "\n" not in str(err.value) and name in str(err.value)


@pytest.mark.parametrize("name", sorted(RegistrationConfig.RETIRED))
def test_a_former_parameter_is_refused_naming_its_successor(name, tmp_path):
    """--set, from_dict and parameter files refuse it in one line."""
    why = RegistrationConfig.RETIRED[name]
    assert why.startswith(name) and "\n" not in why
    with pytest.raises(ConfigError, match=re.escape(why)):
        RegistrationConfig().set(name, 1)
    section, key = name.split(".")
    path = tmp_path / "old.yaml"
    path.write_text(f"/**:\n  ros__parameters:\n    {section}:\n"
                    f"      {key}: 1\n")
    with pytest.raises(ConfigError, match=re.escape(why)):
        RegistrationConfig.from_yaml(path)


def test_retired_constants_are_where_the_message_says():
    """Each "fixed: NAME = value in lie_registration/x/y.py" holds."""
    fixed = re.compile(r"fixed: (\w+) = (.+) in lie_registration/(\S+)\.py")
    seen = 0
    for why in RegistrationConfig.RETIRED.values():
        m = fixed.search(why)
        if m:
            module = importlib.import_module(
                "lie_registration." + m.group(3).replace("/", "."))
            assert repr(getattr(module, m.group(1))) == m.group(2), why
            seen += 1
    assert seen >= 28


def test_relations_between_values_are_checked():
    """min_range must stay below max_range."""
    with pytest.raises(ConfigError, match="min_range"):
        RegistrationConfig.from_dict({"preprocess.min_range": 50.0,
                                      "preprocess.max_range": 10.0})


def test_validate_checks_values_changed_in_place():
    """A list edited in place is caught by validate, by name and index."""
    cfg = RegistrationConfig()
    cfg.covariance.origin[2] = float("nan")
    with pytest.raises(ConfigError, match=r"covariance.origin\[2\] must be "
                       "finite"):
        cfg.validate()


def test_bad_files(tmp_path):
    """Missing and malformed YAML files give one clear line."""
    with pytest.raises(ConfigError, match="cannot read"):
        RegistrationConfig.from_yaml(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML") as err:
        RegistrationConfig.from_yaml(bad)
    assert "\n" not in str(err.value)


def test_a_key_given_twice_is_refused_not_silently_the_last(tmp_path):
    """A key given twice is refused (PyYAML would keep the last)."""
    twice = tmp_path / "twice.yaml"
    twice.write_text("/**:\n  ros__parameters:\n    preprocess:\n"
                     "      voxel_size: 0.2\n      voxel_size: 0.5\n")
    with pytest.raises(ConfigError,
                       match="line 5.*'voxel_size' is given twice"):
        RegistrationConfig.from_yaml(twice)


def test_covariance_model_spec_follows_the_chosen_model():
    """model_spec() passes only the chosen model's parameters."""
    cfg = RegistrationConfig()
    assert cfg.covariance.model_spec() == {
        "model": "range_bearing", "origin": [0.0, 0.0, 0.0],
        "sigma_range": 0.02, "sigma_angle": 0.002}
    cfg.set("covariance.model", "isotropic")
    assert cfg.covariance.model_spec() == {"model": "isotropic",
                                           "sigma": 0.02}
    cfg.set("covariance.model", "surface")
    assert cfg.covariance.model_spec() == {"model": "surface"}


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"),
                                 1e308])
def test_origin_refuses_nan_inf_and_absurd_values(bad):
    """covariance.origin elements are checked."""
    cfg = RegistrationConfig()
    with pytest.raises(ConfigError, match=r"covariance.origin\[1\]"):
        cfg.set("covariance.origin", [0.0, bad, 0.0])
    cfg.set("covariance.origin", [4.2e6, 2.3e6, 4.16e6])    # ECEF is fine
    cfg.set("covariance.origin", ["1e3", 0, "2.5"])
    assert cfg.covariance.origin == [1000.0, 0.0, 2.5]


def test_a_new_parameter_is_one_declaration(tmp_path):
    """Field(...) with its range and text: set, checked, written, read."""
    from pydantic import Field

    from lie_registration.registration.parameters import (
        auto, Parameters, Section, unit, vector)

    class Mount(Section):
        pose: auto(vector(7, -1e8, 1e8)) = Field(
            None, json_schema_extra=unit("m"), description="x y z qx qy qz "
            "qw; auto: from tf")

    class Config(Parameters):
        mount: Mount = Field(default_factory=Mount)

    meta = Config.metadata("mount.pose")
    assert (meta["type"], meta["length"], meta["auto"], meta["unit"]) == (
        list, 7, True, "m")
    cfg = Config()
    cfg.set("mount.pose", [0, 0, 1, 0, 0, 0, 1])
    with pytest.raises(ConfigError, match=r"mount.pose\[2\] must be finite"):
        cfg.set("mount.pose", [0, 0, float("inf"), 0, 0, 0, 1])
    cfg.to_yaml(tmp_path / "m.yaml")
    assert Config.from_yaml(tmp_path / "m.yaml") == cfg
    cfg.set("mount.pose", "auto")
    assert "pose: auto" in cfg.to_yaml()
