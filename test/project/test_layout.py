"""
The package's rooms: the core needs no ROS, and imports point down only.

Rooms and their rank (docs/architecture.md): a module may import from
its own room and from rooms of lower rank, never from a room above it or
beside it (registration and vision are peers and stay apart).  Imports
inside functions count too: a lazy import that runs upward is still an
arrow running back up.
"""

import ast
import pathlib
import subprocess
import sys
import textwrap

import numpy as np
import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[2] / "lie_registration"
RANK = {"_lazy": -1, "errors": -1, "estimation": 0, "clouds": 1,
        "registration": 2, "vision": 2, "mapping": 3, "rosmsg": 4, "ros": 5,
        "apps": 6}
# ROS client library and the rosidl-generated message packages: what the
# core must not need (rosbags' own message classes are not ROS 2).
ROS_ONLY = ("rclpy", "rpyutils", "rosidl_runtime_py", "builtin_interfaces",
            "std_msgs", "sensor_msgs", "geometry_msgs", "diagnostic_msgs",
            "rcl_interfaces", "rosgraph_msgs", "nav_msgs", "stereo_msgs",
            "tf2_msgs", "tf2_ros")
MAX_LINES = 400


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(parts), path


def _room(module: str):
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def _imports(path: pathlib.Path):
    """Yield (line, imported module) for every import of lie_registration."""
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.module and \
                node.level == 0:
            if node.module == "lie_registration":
                for alias in node.names:     # from lie_registration import X
                    yield node.lineno, f"lie_registration.{alias.name}"
            else:
                yield node.lineno, node.module


def test_every_module_is_in_a_room():
    """No module sits loose beside the rooms (the public __init__ aside)."""
    loose = [m for m, _ in _modules()
             if m != "lie_registration" and _room(m) not in RANK]
    assert not loose, f"modules outside the rooms {sorted(RANK)}: {loose}"


def test_imports_point_down():
    """No module imports from a room above it or from a peer room."""
    wrong = []
    for module, path in _modules():
        room = _room(module)
        if room is None:            # lie_registration/__init__: the API table
            continue
        for line, target in _imports(path):
            if not target.startswith("lie_registration."):
                continue
            other = _room(target)
            if other == room or RANK.get(other) == -1:
                continue
            if other not in RANK or RANK[other] >= RANK[room]:
                wrong.append(f"{path.relative_to(PACKAGE.parent)}:{line}: "
                             f"{room} imports {target}")
    assert not wrong, "imports running up or sideways:\n" + "\n".join(wrong)


def test_only_ros_imports_rclpy():
    """The ROS client library and message packages appear in ros/ only."""
    wrong = []
    for module, path in _modules():
        if _room(module) == "ros":
            continue
        for line, target in _imports(path):
            if target.split(".")[0] in ROS_ONLY:
                wrong.append(f"{path.relative_to(PACKAGE.parent)}:{line}: "
                             f"{target}")
    # rosmsg builds messages of either family from classes it is *given*
    # (messages.rclpy_types() imports them on request, for the node).
    allowed = {"lie_registration/rosmsg/messages.py"}
    wrong = [w for w in wrong if w.split(":")[0] not in allowed]
    assert not wrong, "ROS imports outside ros/:\n" + "\n".join(wrong)


def _import_core(blocked, then: str = "") -> subprocess.CompletedProcess:
    """Import every module outside ros/ with ``blocked`` unimportable."""
    core = [m for m, _ in _modules() if _room(m) != "ros"]
    code = textwrap.dedent(f"""
        import importlib, sys
        BLOCKED = {tuple(blocked)!r}

        class Refuse:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(f"{{name}} is blocked for this test")
                return None

        sys.meta_path.insert(0, Refuse())
        for name in {core!r}:
            importlib.import_module(name)
        loaded = sorted(m for m in sys.modules
                        if m.split(".")[0] in BLOCKED)
        assert not loaded, loaded
        print(len({core!r}))
    """) + textwrap.dedent(then)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert int(proc.stdout.split()[0]) == len(core) >= 25
    return proc


def test_core_imports_with_rclpy_unimportable():
    """Every module outside ros/ imports while rclpy cannot be imported."""
    _import_core(ROS_ONLY)


# What only the extras bring (setup.py): a core install has none of them.
# gtsam is left out: the mapping room needs it at import.
EXTRAS_ONLY = ("cv2", "pycolmap", "ray", "psutil", "pyarrow", "evo",
               "matplotlib", "pyceres", "kiss_matcher")


def test_core_imports_without_the_extras(tmp_path):
    """A core install imports, and what needs an extra names it in one line."""
    proc = _import_core(ROS_ONLY + EXTRAS_ONLY, f"""
        import contextlib, io
        from lie_registration.apps.cli import main
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            rc = main(["reconstruct", "m.csv", "--intrinsics", "600",
                       "-o", {str(tmp_path / "out.ply")!r}])
        print(rc, err.getvalue().strip())
    """)
    rc, message = proc.stdout.strip().splitlines()[-1].split(" ", 1)
    assert rc == "1"
    assert message == ("lie-registration: error: lie-registration reconstruct "
                       "needs cv2, which is not installed: pip install "
                       "'lie_registration[vision]'")


def test_require_names_the_extra():
    """require() returns the module when it is there, else names the extra."""
    from lie_registration.errors import (LieRegistrationError,
                                         MissingExtraError, require)

    assert require("json", "vision", "x") is __import__("json")
    with pytest.raises(MissingExtraError, match=r"^--ray needs "
                       r"no_such_module_xyz, which is not installed: pip "
                       r"install 'lie_registration\[batch\]'$") as info:
        require("no_such_module_xyz.sub", "batch", "--ray")
    assert isinstance(info.value, ImportError)
    assert isinstance(info.value, LieRegistrationError)


@pytest.mark.parametrize("module,path", list(_modules()),
                         ids=[m for m, _ in _modules()])
def test_modules_read_in_one_sitting(module, path):
    """No module grows past one sitting (a sign it holds two ideas)."""
    lines = path.read_text().count("\n")
    assert lines <= MAX_LINES, f"{module}: {lines} lines (at most {MAX_LINES})"


SCRIPTS = sorted(p for folder in ("benchmarks", "tools", "test")
                 for p in (PACKAGE.parent / folder).rglob("*.py"))


@pytest.mark.parametrize("path", SCRIPTS,
                         ids=[str(p.relative_to(PACKAGE.parent)) for p in SCRIPTS])
def test_scripts_and_tests_read_in_one_sitting(path):
    """Benchmarks, tools and test files stay as short as modules."""
    lines = path.read_text().count("\n")
    assert lines <= MAX_LINES, \
        f"{path.relative_to(PACKAGE.parent)}: {lines} lines (at most {MAX_LINES})"


def _imported_modules(path: pathlib.Path, known):
    """Yield the package's modules a file imports (``from a import b`` too)."""
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and \
                node.level == 0:
            targets = [f"{node.module}.{alias.name}" for alias in node.names]
        else:
            continue
        for target in targets:           # b may be a module or a name in a
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target:
                yield target


# Rooms whose modules still import each other in a circle: apps/'s
# subcommands take CliError from cli.py, which imports them (issue 22).
CIRCLES_LEFT = {"apps"}


def test_no_import_circle_inside_a_room():
    """The module graph has no cycle: within a room imports point one way."""
    import scipy.sparse
    import scipy.sparse.csgraph

    modules = {m: p for m, p in _modules() if _room(m) not in CIRCLES_LEFT}
    names = sorted(modules)
    index = {m: i for i, m in enumerate(names)}
    edges = {(index[module], index[target])
             for module, path in modules.items()
             for target in _imported_modules(path, index)
             if target != module and not module.startswith(target + ".")}
    rows, cols = zip(*edges)
    graph = scipy.sparse.coo_matrix(([1] * len(rows), (rows, cols)),
                                    shape=(len(names), len(names)))
    count, label = scipy.sparse.csgraph.connected_components(
        graph, directed=True, connection="strong")
    circles = [[n for n, c in zip(names, label) if c == k]
               for k in range(count) if np.sum(label == k) > 1]
    assert not circles, f"modules that import each other: {circles}"
