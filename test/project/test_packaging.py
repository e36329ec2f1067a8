"""
The colcon build of the package, and the installed node coming up.

The repository is copied into ``<tmp>/src/lie_registration`` and built there
with colcon (colcon-core, colcon-ros, colcon-python-setup-py from PyPI,
the ``test`` extra), so nothing is written into the repository.  The tests
then check the files ``ros2 run lie_registration registration_node`` looks
for (the ament index marker, ``lib/lie_registration/<executable>``, and
``share/lie_registration``) and start the installed executable in the
environment ``. install/setup.sh`` gives, with the installed parameter
file, as ``ros2 run`` would: it must log ``ready``, warm up loading every
compiled kernel from the disk cache the build filled (none compiled at the
first start), appear in the ROS graph with its topics, and on SIGINT exit
promptly with status 0, leaving no process behind.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest

PACKAGE = "lie_registration"
REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
# Left out of the copy: VCS data, environments, earlier builds, caches.
IGNORE = shutil.ignore_patterns(
    ".git", ".venv", "venv", "build", "install", "log", "__pycache__",
    "*.egg-info", ".pytest_cache", ".hypothesis", "results", "*.pyc")
# s, for colcon: about 25 s on an idle machine, most of it compiling the
# numba kernels into the installed copy (80 s at load 12).
BUILD_TIMEOUT = 600.0
READY_TIMEOUT = 60.0        # s, from start to the "warmed up" log line
GRAPH_TIMEOUT = 15.0        # s, for discovery of the node and its topics
EXIT_TIMEOUT = 10.0         # s, from SIGINT to exit


def _colcon() -> str:
    """Return the colcon executable beside this interpreter, or on PATH."""
    path = os.pathsep.join([os.path.dirname(sys.executable),
                            os.environ.get("PATH", "")])
    exe = shutil.which("colcon", path=path)
    if exe is None:
        pytest.fail("colcon is not installed: pip install -e '.[test]' "
                    "(colcon-core, colcon-ros, colcon-python-setup-py)")
    return exe


def _without_this_package(pythonpath: str) -> str:
    """Drop PYTHONPATH entries from which lie_registration is importable."""
    keep = [p for p in pythonpath.split(os.pathsep) if p and not
            os.path.isfile(os.path.join(p, PACKAGE, "__init__.py"))]
    return os.pathsep.join(keep)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """Build the package with colcon in a fresh workspace; return its path."""
    ws = tmp_path_factory.mktemp("colcon_ws")
    shutil.copytree(REPO, ws / "src" / PACKAGE, ignore=IGNORE, symlinks=True)
    env = dict(os.environ, COLCON_HOME=str(ws / "colcon_home"))
    env["PYTHONPATH"] = _without_this_package(env.get("PYTHONPATH", ""))
    proc = subprocess.run(
        [_colcon(), "--log-base", str(ws / "log"), "build",
         "--base-paths", str(ws / "src"), "--build-base", str(ws / "build"),
         "--install-base", str(ws / "install")],
        cwd=ws, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, timeout=BUILD_TIMEOUT)
    assert proc.returncode == 0, f"colcon build failed:\n{proc.stdout}"
    assert not os.path.exists(os.path.join(REPO, "install"))
    return ws


@pytest.fixture(scope="module")
def installed_env(workspace):
    """Return the environment ``. install/setup.sh`` gives (as a dict)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = _without_this_package(env.get("PYTHONPATH", ""))
    env["ROS_LOG_DIR"] = str(workspace / "ros_log")
    dump = "import json, os; print(json.dumps(dict(os.environ)))"
    out = subprocess.run(
        ["sh", "-c", '. "$1" && exec "$2" -c "$3"', "sh",
         str(workspace / "install" / "setup.sh"), sys.executable, dump],
        env=env, stdout=subprocess.PIPE, text=True, check=True, timeout=30)
    return json.loads(out.stdout)


def _prefix(workspace):
    return workspace / "install" / PACKAGE


@pytest.mark.slow
def test_ros2_run_finds_the_installed_files(workspace, installed_env,
                                            monkeypatch):
    """Check the index marker, executables and share/ files."""
    prefix = _prefix(workspace)
    marker = (prefix / "share" / "ament_index" / "resource_index"
              / "packages" / PACKAGE)
    assert marker.is_file()
    lib = prefix / "lib" / PACKAGE
    for name in ("registration_node", "registration_lifecycle_node"):
        node = lib / name
        assert node.is_file() and os.access(node, os.X_OK), name
    for name in ("bag_replay", "lie-registration", "disparity_node"):
        exe = lib / name
        assert not exe.exists() or os.access(exe, os.X_OK), exe
    share = prefix / "share" / PACKAGE
    with open(os.path.join(REPO, "package.xml"), "rb") as f:
        assert (share / "package.xml").read_bytes() == f.read()
    for rel in ("config/registration.yaml", "config/registration.rviz",
                "launch/registration.launch.py"):
        with open(os.path.join(REPO, rel), "rb") as f:
            assert (share / rel).read_bytes() == f.read(), rel
    # interfaces/tf2_msgs (for the wheel venv only) is not built by colcon.
    assert not (workspace / "install" / "tf2_msgs").exists()
    # The look-up of ros2run / ros2pkg, through ament_index_python.
    ament_index_python = pytest.importorskip("ament_index_python")
    monkeypatch.setenv("AMENT_PREFIX_PATH",
                       installed_env["AMENT_PREFIX_PATH"])
    assert ament_index_python.get_package_prefix(PACKAGE) == str(prefix)
    assert ament_index_python.get_package_share_directory(PACKAGE) \
        == str(share)
    # The installed package is the one the environment imports.
    where = subprocess.run(
        [sys.executable, "-c", "import lie_registration.ros.registration_node"
         " as m; print(m.__file__)"], env=installed_env, cwd=workspace,
        stdout=subprocess.PIPE, text=True, check=True, timeout=30)
    assert where.stdout.strip().startswith(str(prefix)), where.stdout
    # The installed copy ships the typed-package marker beside __init__.py.
    installed = os.path.dirname(os.path.dirname(where.stdout.strip()))
    assert os.path.isfile(os.path.join(installed, "py.typed")), installed


@pytest.mark.slow
def test_build_compiled_the_kernels_into_the_installed_copy(workspace,
                                                            installed_env):
    """A fresh process of the installed copy loads every kernel, compiles none."""
    site = next((_prefix(workspace) / "lib").glob("python3*/site-packages"))
    for module in ("estimation/kernels", "estimation/robust_kernels",
                   "clouds/kernels", "clouds/shape_kernels"):
        folder = site / PACKAGE / os.path.dirname(module) / "__pycache__"
        name = os.path.basename(module)
        assert list(folder.glob(f"{name}.*.nbi")), (folder, name)
    code = ("from lie_registration.registration import kernel_cache as k\n"
            "k.warm_up(); print(k.__file__, *k.cache_counts())\n")
    out = subprocess.run([sys.executable, "-c", code], env=installed_env,
                         cwd=workspace, stdout=subprocess.PIPE, text=True,
                         check=True, timeout=300).stdout.split()
    path, loaded, compiled = out[0], int(out[1]), int(out[2])
    assert path.startswith(str(site)), path
    assert compiled == 0 and loaded > 0, out


def _group_members(pgid: int):
    """Return the pids of live (non-zombie) processes in process group pgid."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if fields[0] != "Z" and int(fields[2]) == pgid:
            found.append(int(entry))
    return found


class _Lines:
    """Collect a process's output lines in a thread; wait for a pattern."""

    def __init__(self, stream):
        self.lines = []
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(stream,),
                                        daemon=True)
        self._thread.start()

    def _read(self, stream):
        for line in stream:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()

    def wait_for(self, text: str, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(
                lambda: any(text in line for line in self.lines), timeout)

    def text(self) -> str:
        self._thread.join(timeout=2.0)
        with self._cond:
            return "\n".join(self.lines)


def _wait_for_graph(node, timeout: float):
    """Return the registration node's publishers and subscriptions."""
    end = time.monotonic() + timeout
    pubs = subs = set()
    while time.monotonic() < end:
        names = node.get_node_names_and_namespaces()
        if ("registration_node", "/") in names:
            pubs = {t for t, _ in node.get_publisher_names_and_types_by_node(
                "registration_node", "/")}
            subs = {t for t, _ in
                    node.get_subscriber_names_and_types_by_node(
                        "registration_node", "/")}
            if {"/source/points", "/target/points"} <= subs and \
                    "/registration_node/transform" in pubs:
                break
        time.sleep(0.1)
    return pubs, subs


@pytest.mark.slow
@pytest.mark.ros
def test_installed_node_comes_up_and_stops_on_sigint(workspace,
                                                     installed_env):
    """Start lib/lie_registration/registration_node as ``ros2 run`` would."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.signals import SignalHandlerOptions
    prefix = _prefix(workspace)
    params = prefix / "share" / PACKAGE / "config" / "registration.yaml"
    proc = subprocess.Popen(
        [str(prefix / "lib" / PACKAGE / "registration_node"),
         "--ros-args", "--params-file", str(params)],
        env=installed_env, cwd=workspace, stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, start_new_session=True)
    out = _Lines(proc.stdout)
    context = rclpy.Context()
    probe = None
    try:
        ready = out.wait_for("ready:", READY_TIMEOUT)
        assert ready, f"no 'ready' line (exit {proc.poll()}):\n{out.text()}"
        assert out.wait_for("warmed up", READY_TIMEOUT), out.text()
        assert "0 compiled now" in out.text(), out.text()
        assert proc.poll() is None, out.text()
        rclpy.init(context=context,
                   signal_handler_options=SignalHandlerOptions.NO)
        probe = rclpy.create_node("packaging_probe", context=context)
        pubs, subs = _wait_for_graph(probe, GRAPH_TIMEOUT)
        assert {"/source/points", "/target/points"} <= subs, (subs,
                                                              out.text())
        assert {"/registration_node/transform", "/registration_node/pose",
                "/registration_node/scale", "/diagnostics"} <= pubs, pubs
        assert proc.poll() is None, out.text()
        start = time.monotonic()
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=EXIT_TIMEOUT)
        took = time.monotonic() - start
        assert code == 0, f"exit status {code}:\n{out.text()}"
        assert took < EXIT_TIMEOUT
        deadline = time.monotonic() + 2.0
        while _group_members(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _group_members(proc.pid) == [], "processes left behind"
        assert "Traceback" not in out.text(), out.text()
    finally:
        if probe is not None:
            probe.destroy_node()
        if context.ok():
            rclpy.shutdown(context=context)
        if proc.poll() is None or _group_members(proc.pid):
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(timeout=5)
        proc.stdout.close()
