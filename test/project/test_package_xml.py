"""
package.xml: every run dependency under a rosdep key that exists.

``rosdep install --from-paths src`` installs what package.xml names, and
refuses a key no rosdep source defines.  rosdep/keys.yaml records each key
the package uses and where it is defined (ros/rosdistro's
jazzy/distribution.yaml, rosdep/base.yaml or rosdep/python.yaml, checked
at the commit it names, or this repository's rosdep/lie_registration.yaml
for the keys rosdistro lacks).  Here: package.xml parses and validates as
format 3 (catkin_pkg, what rosdep and colcon read it with), names exactly
the recorded keys, declares every Python distribution setup.py requires,
follows rosdistro's key naming rules, and the install commands of
docs/node.md skip exactly the pip keys and pip-install exactly their
packages, into a virtual environment.
"""

import ast
import os
import re

import pytest
import yaml

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
KEYS = yaml.safe_load(open(os.path.join(REPO, "rosdep", "keys.yaml")))
OURS = yaml.safe_load(open(os.path.join(REPO, "rosdep",
                                        "lie_registration.yaml")))
ROSDISTRO_FILES = {"jazzy/distribution.yaml", "rosdep/base.yaml",
                   "rosdep/python.yaml"}


@pytest.fixture(scope="module")
def package():
    """Return package.xml parsed by catkin_pkg."""
    catkin_pkg = pytest.importorskip(
        "catkin_pkg.package", reason="catkin_pkg comes with colcon-ros")
    return catkin_pkg.parse_package(os.path.join(REPO, "package.xml"))


def _depends(package):
    return {d.name for group in (
        package.build_depends, package.buildtool_depends,
        package.exec_depends, package.test_depends, package.doc_depends,
        package.build_export_depends) for d in group}


def _install_requires():
    tree = ast.parse(open(os.path.join(REPO, "setup.py")).read())
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == "install_requires":
            return [re.split(r"[<>=!\[ ]", ast.literal_eval(n))[0]
                    for n in node.value.elts]
    raise AssertionError("setup.py has no install_requires")


def test_package_xml_is_valid_format_3(package):
    """What rosdep, colcon and bloom read: format 3, ament_python."""
    package.validate()
    assert package.package_format == 3
    assert package.get_build_type() == "ament_python"
    assert package.name == "lie_registration"


def test_every_key_is_recorded_with_where_it_is_defined(package):
    """package.xml names exactly the keys of rosdep/keys.yaml."""
    used = _depends(package)
    assert used == set(KEYS["keys"]), (used ^ set(KEYS["keys"]))
    assert re.fullmatch(r"[0-9a-f]{40}", KEYS["rosdistro"]["commit"])
    for key, entry in KEYS["keys"].items():
        where = entry["defined_in"]
        assert where in ROSDISTRO_FILES | {"rosdep/lie_registration.yaml"}, key
        if where == "jazzy/distribution.yaml":
            assert entry["repository"], key       # a released ROS package
        else:
            assert ("apt" in entry) != ("pip" in entry), key
    # The keys rosdistro lacks are defined here, with the recorded rule.
    ours = {k for k, e in KEYS["keys"].items()
            if e["defined_in"] == "rosdep/lie_registration.yaml"}
    assert ours == set(OURS)
    for key in ours:
        entry = KEYS["keys"][key]
        rule = OURS[key]
        if "pip" in entry:
            assert rule == {"*": {"pip": {"packages": [entry["pip"]]}}}, key
        else:
            assert rule["ubuntu"] == [entry["apt"]], key


def test_no_key_that_rosdep_cannot_resolve(package):
    """ament_python is a build type, not a key: rosdep install fails on it."""
    assert "ament_python" not in _depends(package)
    for d in package.exec_depends:
        assert d.name in KEYS["keys"]


def test_every_setup_py_requirement_has_a_key(package):
    """The keys install all that setup.py requires (colcon does not)."""
    provided = {e["pypi"] for e in KEYS["keys"].values() if "pypi" in e}
    required = set(_install_requires()) - {"setuptools"}
    assert required <= provided, required - provided
    exec_names = {d.name for d in package.exec_depends}
    for key, entry in KEYS["keys"].items():
        if entry.get("pypi") in required:
            assert key in exec_names, key


def test_key_names_follow_rosdistro_rules():
    """python3-<name> for Python, python3-<name>-pip for PyPI-only ones."""
    for key, entry in KEYS["keys"].items():
        if "pip" in entry:
            assert re.fullmatch(r"python3-[a-z0-9-]+-pip", key), key
        elif "apt" in entry:
            assert key.startswith("python3-"), key


def _install_section():
    text = open(os.path.join(REPO, "docs", "node.md")).read()
    start = text.index("## Install")
    return text[start:text.index("\n## ", start + 1)]


def test_docs_install_skips_the_pip_keys_and_installs_them_in_a_venv():
    """docs/node.md: rosdep for apt keys, the pip keys into a venv."""
    section = _install_section()
    pip_keys = {k for k, e in KEYS["keys"].items() if "pip" in e}
    skip = re.search(r'--skip-keys "([^"]+)"', section)
    assert skip and set(skip.group(1).split()) == pip_keys
    installs = re.findall(r"^\s*(\S*) -m pip install (.+)$", section, re.M)
    assert len(installs) == 1, installs
    python, packages = installs[0]
    assert python.startswith("venv/")            # never the system Python
    assert set(packages.split()) == {KEYS["keys"][k]["pip"]
                                     for k in pip_keys}
    assert "--system-site-packages" in section   # sees ROS and apt packages
    assert "COLCON_IGNORE" in section
    assert "python -m colcon build" in section   # scripts run the venv's
    assert "sudo pip" not in section and "break-system-packages" not in \
        section
    assert "rosdep/lie_registration.yaml" in section
