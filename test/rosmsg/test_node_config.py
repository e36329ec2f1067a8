"""NodeConfig: the node's parameters, config/registration.yaml, node.*."""

import pytest
import yaml

from lie_registration.registration.config import (ConfigError,
                                                  RegistrationConfig)
from lie_registration.rosmsg.node_config import BatchConfig, NodeConfig

INSTALLED_YAML = "config/registration.yaml"


def test_installed_yaml_is_the_defaults_written_by_the_models():
    """config/registration.yaml == NodeConfig().to_yaml() under its header."""
    text = open(INSTALLED_YAML).read()
    assert text.endswith(NodeConfig().to_yaml())
    assert NodeConfig.from_yaml(INSTALLED_YAML) == NodeConfig()
    params = yaml.safe_load(text)["/**"]["ros__parameters"]
    flat = {f"{sec}.{k}" for sec, block in params.items() for k in block}
    assert flat == set(NodeConfig().flat())
    # The registration alone reads the same file, node.* left out: the
    # node's defaults, which differ from register()'s in the fallback only.
    reg = RegistrationConfig()
    reg.set("outer.fallback", "none")
    assert RegistrationConfig.from_yaml(INSTALLED_YAML) == reg


def test_only_callers_that_can_wait_fall_back_to_a_global_start():
    """register() and batch fall back by default; the node and bag not."""
    assert RegistrationConfig().outer.fallback == "global"
    assert BatchConfig().outer.fallback == "global"
    assert NodeConfig().outer.fallback == "none"
    # a file that says nothing of it leaves each at its own default
    assert BatchConfig.from_dict({"node.mode": "pair"}).outer.fallback == \
        "global"
    assert NodeConfig.from_dict({"node.mode": "pair"}).outer.fallback == \
        "none"


def test_node_section_adds_to_the_registration_sections():
    """Every RegistrationConfig parameter, then node.*; same names."""
    flat = NodeConfig().flat()
    reg = dict(RegistrationConfig().flat(), **{"outer.fallback": "none"})
    assert {k: v for k, v in flat.items() if k in reg} == reg
    node = [k for k in flat if k not in reg]
    assert node and all(k.startswith("node.") for k in node)
    assert isinstance(NodeConfig(), RegistrationConfig)


@pytest.mark.parametrize("name,value,reason", [
    ("node.publish_tf", "yes", "must be true or false"),
    ("node.mode", "bogus", "must be one of pair, sequential"),
    ("node.slop", "abc", "node.slop must be a number"),
    ("node.sensor_to_base", [0, 0, 0], "must have 7 values"),
    ("node.odom_frame", 3, "must be a string"),
])
def test_invalid_node_values_are_refused(name, value, reason):
    """The same one-line reasons as the registration's parameters."""
    with pytest.raises(ConfigError, match=reason):
        NodeConfig().set(name, value)


def test_node_reliable_is_refused_naming_the_qos_override(tmp_path):
    """The refusal of node.reliable names the QoS override instead."""
    with pytest.raises(ConfigError, match=r"qos_overrides\.<input topic>"
                       r"\.subscription\.reliability:=reliable"):
        NodeConfig().set("node.reliable", True)
    path = tmp_path / "old.yaml"
    path.write_text("/**:\n  ros__parameters:\n    node:\n"
                    "      reliable: true\n")
    with pytest.raises(ConfigError, match="node.reliable is no longer"):
        NodeConfig.from_yaml(path)
    with pytest.raises(ConfigError, match="pair_k is no longer"):
        NodeConfig().set("correspondence.pair_k", 3)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), 1e308])
def test_sensor_to_base_refuses_nan_inf_and_absurd_values(bad):
    """node.sensor_to_base elements are checked by index."""
    with pytest.raises(ConfigError, match=r"node.sensor_to_base\[0\]"):
        NodeConfig().set("node.sensor_to_base", [bad, 0, 0, 0, 0, 0, 1])


def test_sensor_to_base_needs_a_unit_quaternion():
    """A quaternion of norm 2 is refused by validate, with its norm."""
    cfg = NodeConfig()
    cfg.set("node.sensor_to_base", [0.1, 0, 0.3, 0, 0, 0, 2.0])
    with pytest.raises(ConfigError, match="norm 2"):
        cfg.validate()
    cfg.set("node.sensor_to_base", [0.1, 0, 0.3, 0, 0, 0.7071068, 0.7071068])
    cfg.validate()


def test_the_docs_name_no_former_parameter():
    """A retired name appears in the docs only in its own refusal."""
    import pathlib
    import re

    pages = [pathlib.Path("README.md"), *pathlib.Path("docs").glob("*.md")]
    for name in NodeConfig.RETIRED:
        used = re.compile(re.escape(name) + r"\b(?!\s+is (no longer|now))")
        for page in pages:
            text = " ".join(page.read_text().split())
            assert not used.search(text), f"{page} names {name}"
