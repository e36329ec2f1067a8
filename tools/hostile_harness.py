"""
The machinery of the hostile-input passes: inputs, one case, the counts.

``setup`` writes the inputs (clouds in every format, matches, a bag, a
directory of bags) into a fresh temporary directory; ``case`` runs one
bad input in a process of its own under tools/ros_env.sh and checks what
a user would: the exit status, one line and no traceback on stderr, no
input changed or removed, no temporary left; ``finish`` prints the counts
(and writes them with ``--json``).  tools/hostile_pass.py and
tools/hostile_round2.py hold the cases.
"""

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

WT = Path(__file__).resolve().parents[1]
PY = [str(WT / "tools/ros_env.sh"), sys.executable]
CLI = PY + ["-m", "lie_registration.apps.cli"]
ENV = dict(os.environ, PYTHONPATH=str(WT))
D = Path(tempfile.mkdtemp(prefix="lie_registration_hostile_")) / "data"
NODE_SCRIPT = Path(__file__).resolve().parent / "hostile_node.py"
RESULTS = []


def setup():
    """Write the inputs: clouds, matches, a bag, a directory of bags."""
    sys.path.insert(0, str(WT))
    import numpy as np
    from lie_registration.clouds import simulate
    from lie_registration.clouds.cloud import Cloud
    from lie_registration.clouds.files import write_cloud
    from lie_registration.rosmsg import bags
    from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
    from lie_registration.vision.simulate import two_view_scene

    shutil.rmtree(D, ignore_errors=True)
    D.mkdir(parents=True)
    src, tgt, _ = simulate.lidar_pair(0, beams=8, azimuth_steps=180)
    for ext in ("npz", "ply", "pcd", "csv"):
        write_cloud(src, D / f"s.{ext}")
        write_cloud(tgt, D / f"t.{ext}")
    scene = two_view_scene(np.random.default_rng(3), n=40)
    y1, y2 = scene.noisy(np.random.default_rng(4), 0.5)
    np.savetxt(D / "m.csv", np.column_stack([y1, y2]), delimiter=",",
               header="x1,y1,x2,y2", comments="")
    (D / "cam.yaml").write_text("camera_matrix:\n  data: [600, 0, 320, 0, "
                                "600, 240, 0, 0, 1]\n")
    (D / "pairs.csv").write_text("source,target\ns.npz,t.npz\n")
    store = bags.typestore()
    cls = store.types[bags.POINTCLOUD2]
    with bags.AtomicBagWriter(D / "bag", "sqlite3") as out:
        for k in range(2):
            stamp = (10 + k) * 10 ** 9
            for topic, cloud in (("/source/points", src),
                                 ("/target/points", tgt)):
                cloud.stamp = stamp
                out.write(topic, bags.POINTCLOUD2, stamp,
                          to_pointcloud2(cloud, cls, typestore=store))
    (D / "bags").mkdir()
    shutil.copytree(D / "bag", D / "bags" / "one")
    rng = np.random.default_rng(0)
    write_cloud(Cloud(rng.normal(size=(3, 3))), D / "three.npz")
    write_cloud(Cloud(np.zeros((1, 3))), D / "one.npz")


def snapshot():
    """Return {file: digest} of everything below the data directory."""
    out = {}
    for p in sorted(D.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(D))] = hashlib.md5(p.read_bytes()).digest()
    return out


def run(argv, timeout=240, cwd=None):
    """Return (exit status, stdout, stderr, seconds) of one process."""
    t0 = time.perf_counter()
    try:
        p = subprocess.run(argv, cwd=cwd or D, env=ENV, capture_output=True,
                           text=True, timeout=timeout)
        return p.returncode, p.stdout, p.stderr, time.perf_counter() - t0
    except subprocess.TimeoutExpired:
        return None, "", "TIMEOUT", time.perf_counter() - t0


def case(group, name, argv, expect, needs="", setup_fn=None, check=None,
         timeout=240, base=CLI, usage=False, replaces=""):
    """Run one case; expect: 0, 1, 3, or 'fail' (any non-zero)."""
    if setup_fn:
        setup_fn()
    before = snapshot()
    rc, out, err, sec = run(base + argv, timeout)
    after = snapshot()
    problems = []
    if rc is None:
        problems.append("timeout")
    elif expect == "any":
        pass
    elif expect == "fail":
        if rc == 0:
            problems.append("exit 0 for bad input")
    elif rc != expect:
        problems.append(f"exit {rc}, expected {expect}")
    if "Traceback" in err:
        problems.append("traceback")
    lines = [ln for ln in err.strip().splitlines()
             if not ln.startswith(("warning:", "dropped "))
             and "dropped" not in ln]
    if usage:                              # argparse: usage, then the error
        lines = lines[-1:]
    if rc not in (0, None) and len(lines) != 1:
        problems.append(f"{len(lines)} error lines")
    if needs and needs not in err + out:
        problems.append(f"message lacks {needs!r}")
    changed = [k for k in before if k in after and before[k] != after[k]
               and not (replaces and k.startswith(replaces))]
    gone = [k for k in before if k not in after
            and not (replaces and k.startswith(replaces))]
    if changed or gone:
        problems.append(f"inputs changed {changed} removed {gone}")
    leaked = [k for k in after if ".lie-registration-part-" in k
              or k.endswith(".part")]
    if leaked:
        problems.append(f"leaked {leaked}")
    if check:
        problems += check(rc, out, err)
    RESULTS.append({"group": group, "case": name, "exit": rc,
                    "seconds": round(sec, 2),
                    "message": (lines[-1] if lines else out.strip()
                                .splitlines()[-1:] or [""])[-1][:200]
                    if (lines or out) else "",
                    "outcome": "clean" if not problems else "DEFECT",
                    "problems": problems})
    print(f"{RESULTS[-1]['outcome']:7} {group:11} {name:48} rc={rc} "
          f"{sec:5.1f}s {'; '.join(problems)}", flush=True)


def write(name, data):
    """Write a file into the data directory; return its name."""
    p = D / name
    if isinstance(data, bytes):
        p.write_bytes(data)
    else:
        p.write_text(data)
    return name


def finish(json_path=None):
    """Print the counts, write the outcomes to ``json_path``, clean up."""
    if json_path:
        with open(json_path, "w") as f:
            json.dump(RESULTS, f, indent=1)
    n = len(RESULTS)
    bad = [r for r in RESULTS if r["outcome"] != "clean"]
    print(f"{n} cases: {n - len(bad)} clean, {len(bad)} defects")
    shutil.rmtree(D.parent, ignore_errors=True)
