"""
First start of an installed registration_node: compiled kernels ready or not.

Each run copies the package into a fresh colcon workspace, builds it, and
starts the installed ``lib/lie_registration/registration_node`` twice with
the installed parameter file, as ``ros2 run`` would; a start is timed from
the spawn to the node's "warmed up" log line (imports, compiled kernels,
one small registration: the node registers from then on).  Two builds,
interleaved:

* ``ours``: ``colcon build`` as it is (setup.py compiles the kernels into
  the installed copy's numba cache);
* ``peer``: the same tree built with ``LIE_REGISTRATION_KERNELS=numpy`` in
  the build's environment only, which skips that step: the installed copy
  starts with an empty cache, as every install did before.

Also the colcon build's own time (where the compilation went).  Run it
through tools/ros_env.sh (the node joins DDS):

    tools/ros_env.sh .venv/bin/python benchmarks/bench_first_start.py [--quick]

Writes benchmarks/results/bench_first_start.json and the table in
benchmarks/RESULTS.md and docs/node.md.
"""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

import harness
from harness import ROOT, load_average

IGNORE = shutil.ignore_patterns(
    ".git", ".venv", "venv", "build", "install", "log", "__pycache__",
    "*.egg-info", ".pytest_cache", ".hypothesis", "results", "*.pyc")
START_TIMEOUT = 300.0


def _env_without_checkout():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in env.get("PYTHONPATH", "").split(os.pathsep)
        if p and not os.path.isfile(os.path.join(p, "lie_registration",
                                                 "__init__.py")))
    env.pop("LIE_REGISTRATION_KERNELS", None)
    return env


def build(ws: str, compile_kernels: bool) -> float:
    """Copy the package into ``ws``/src and colcon build it; return s."""
    shutil.copytree(ROOT, os.path.join(ws, "src", "lie_registration"),
                    ignore=IGNORE, symlinks=True)
    env = _env_without_checkout()
    if not compile_kernels:
        env["LIE_REGISTRATION_KERNELS"] = "numpy"   # the build step only
    colcon = shutil.which("colcon", path=os.path.dirname(sys.executable)
                          + os.pathsep + env.get("PATH", ""))
    t0 = time.perf_counter()
    subprocess.run([colcon, "build"], cwd=ws, env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   timeout=1800)
    return time.perf_counter() - t0


def installed_env(ws: str) -> dict:
    """Return the environment ``. install/setup.sh`` gives."""
    out = subprocess.run(
        ["sh", "-c", '. "$1" && exec "$2" -c "$3"', "sh",
         os.path.join(ws, "install", "setup.sh"), sys.executable,
         "import json, os; print(json.dumps(dict(os.environ)))"],
        env=_env_without_checkout(), capture_output=True, text=True,
        check=True, timeout=60)
    return json.loads(out.stdout)


def start(ws: str, env: dict) -> dict:
    """Start the installed node once; return seconds to warmed up, etc."""
    prefix = os.path.join(ws, "install", "lie_registration")
    cmd = [os.path.join(prefix, "lib", "lie_registration",
                        "registration_node"), "--ros-args", "--params-file",
           os.path.join(prefix, "share", "lie_registration", "config",
                        "registration.yaml")]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    line, seconds = "", None
    try:
        end = time.monotonic() + START_TIMEOUT
        for line in proc.stdout:
            if "warmed up in" in line:
                seconds = time.perf_counter() - t0
                break
            if time.monotonic() > end:
                break
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stdout.close()
    if seconds is None:
        raise RuntimeError(f"no 'warmed up' line from the node: {line}")
    m = re.search(r"warmed up in ([0-9.]+) s .*?(\d+) loaded from the disk "
                  r"cache, (\d+) compiled", line)
    return {"to_warm_s": seconds, "warm_up_s": float(m.group(1)),
            "loaded": int(m.group(2)), "compiled": int(m.group(3))}


def one_run(tmp: str, name: str, k: int) -> dict:
    """Build fresh, start twice; return the figures."""
    ws = os.path.join(tmp, f"{name}_{k}")
    build_s = build(ws, compile_kernels=name == "ours")
    env = installed_env(ws)
    first, second = start(ws, env), start(ws, env)
    shutil.rmtree(ws)
    return {"build_s": build_s, "first": first, "second": second,
            "load": load_average()}


def main() -> int:
    """Run the interleaved builds and starts; write and print the table."""
    args = harness.arguments(__doc__.splitlines()[1]).parse_args()
    if os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE") != "LOCALHOST":
        print("run through tools/ros_env.sh (the node joins DDS)",
              file=sys.stderr)
        return 2
    repeats = 1 if args.quick else args.repeats
    runs = {"ours": [], "peer": []}
    load0 = load_average()
    with tempfile.TemporaryDirectory(prefix="bench_first_start_") as tmp:
        for k in range(repeats):
            for name in ("ours", "peer"):
                runs[name].append(one_run(tmp, name, k))
                r = runs[name][-1]
                print(f"{name} {k}: build {r['build_s']:.1f} s, first start "
                      f"{r['first']['to_warm_s']:.1f} s, second "
                      f"{r['second']['to_warm_s']:.1f} s (load "
                      f"{r['load']:.1f})", flush=True)
    rows = []
    for name, label in (("ours", "kernels compiled at colcon build"),
                        ("peer", "empty cache (no install-time compile)")):
        rs = runs[name]
        med = {key: float(np.median([r[key]["to_warm_s"] for r in rs]))
               for key in ("first", "second")}
        rows.append({"build": label, "build_s": float(np.median(
            [r["build_s"] for r in rs])), "first_s": med["first"],
            "compiled": int(np.median([r["first"]["compiled"] for r in rs])),
            "second_s": med["second"]})
    ratio = rows[0]["first_s"] / rows[1]["first_s"]
    load1 = load_average()
    table = harness.markdown_table(
        rows, ["build", "build_s", "first_s", "compiled", "second_s"],
        ["installed with", "colcon build (s)", "first start to warmed up (s)",
         "kernel signatures compiled at first start", "second start (s)"])
    text = (f"{table}\n\nFirst start ours / peer: {ratio:.2f} (medians of "
            f"{repeats}, interleaved; load average {load0:.1f} before, "
            f"{load1:.1f} after).")
    harness.report("bench_first_start", args,
                   {"runs": runs, "rows": rows, "ratio": ratio,
                    "repeats": repeats, "load_before": load0,
                    "load_after": load1}, text,
                   heading="First start of an installed node",
                   docs="node.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
