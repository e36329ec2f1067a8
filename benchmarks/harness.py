"""
What every benchmark shares: timing, pose errors, data, results.

- Timing: ``compare({"ours": f, "peer": g}, repeats)`` runs the methods
  interleaved (ours, peer, ours, peer, ...) after one warm-up each, and
  returns wall and CPU seconds per run with their medians; ``ratio`` of
  two medians.  Interleaving exposes both methods to the same load; the
  load average before and after is recorded with the times, since on a
  shared machine absolute times move by 2x and ratios with the load.
- Pose errors in one convention: ``pose_errors(est, truth)`` gives
  ``rotation_deg`` (degrees, the angle of R_est R_true^T),
  ``translation_m`` (metres, |t_est - t_true|) and ``scale_rel``
  (s_est / s_true - 1).  Estimates are anything with ``rotation``,
  ``translation`` and ``scale`` or a 4x4 matrix.
- Data: ``kitti_pair()`` (the real scans in ../shared/data), ``gtsam_data``
  (files shipped in the gtsam wheel).
- Results: ``write_json(name, payload)`` writes benchmarks/results/
  <name>.json with the machine's state; ``publish(path, section, text)``
  replaces one marked section of a Markdown file (benchmarks/RESULTS.md or
  a docs/ page), so measured tables are written by the benchmarks
  themselves, never copied by hand; ``markdown_table`` formats rows.
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS_DIR = os.path.join(HERE, "results")
RESULTS_MD = os.path.join(HERE, "RESULTS.md")
if ROOT not in sys.path:             # run as a script from anywhere
    sys.path.insert(0, ROOT)


# --- timing -------------------------------------------------------------

@dataclass
class Timing:
    """Wall and CPU seconds of repeated runs of one method."""

    wall: List[float] = field(default_factory=list)
    cpu: List[float] = field(default_factory=list)
    result: object = None            # what the warm-up run returned

    @property
    def median(self) -> float:
        """Median wall seconds."""
        return float(np.median(self.wall)) if self.wall else float("nan")

    @property
    def median_cpu(self) -> float:
        """Median CPU seconds of this process (all its threads)."""
        return float(np.median(self.cpu)) if self.cpu else float("nan")

    def to_dict(self) -> dict:
        """Return the JSON form (seconds)."""
        return {"median_s": self.median, "median_cpu_s": self.median_cpu,
                "wall_s": self.wall, "cpu_s": self.cpu}


def timed(fn: Callable, *args, **kwargs):
    """Return (result, wall seconds, CPU seconds) of one call."""
    c0, t0 = time.process_time(), time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0, time.process_time() - c0


def compare(methods: Dict[str, Callable[[], object]], repeats: int = 5,
            warmup: int = 1) -> Dict[str, Timing]:
    """
    Time argument-less callables interleaved; return a Timing per name.

    Each method runs ``warmup`` times first (compilation, caches); the
    first warm-up's return value is kept in ``Timing.result``.  Then
    ``repeats`` rounds, each running every method once in turn.
    """
    out = {name: Timing() for name in methods}
    for name, fn in methods.items():
        for k in range(warmup):
            res = fn()
            if k == 0:
                out[name].result = res
    for _ in range(repeats):
        for name, fn in methods.items():
            _, wall, cpu = timed(fn)
            out[name].wall.append(wall)
            out[name].cpu.append(cpu)
    return out


def ratio(timings: Dict[str, Timing], ours: str = "ours",
          peer: Optional[str] = None) -> float:
    """Return the median wall time of ``ours`` over the peer's."""
    peer = peer or next(k for k in timings if k != ours)
    return timings[ours].median / timings[peer].median


def load_average() -> float:
    """Return the one-minute load average."""
    return float(os.getloadavg()[0])


# --- pose errors --------------------------------------------------------

def _parts(pose):
    if hasattr(pose, "rotation"):
        return (np.asarray(pose.rotation), np.asarray(pose.translation),
                float(getattr(pose, "scale", 1.0)))
    m = np.asarray(pose, dtype=float)
    sr = m[:3, :3]
    s = float(np.cbrt(np.linalg.det(sr)))
    return sr / s, m[:3, 3], s


def pose_errors(est, truth) -> Dict[str, float]:
    """Return rotation_deg, translation_m and scale_rel of est against truth."""
    r, t, s = _parts(est)
    r0, t0, s0 = _parts(truth)
    c = np.clip((np.trace(r @ r0.T) - 1.0) / 2.0, -1.0, 1.0)
    return {"rotation_deg": float(np.degrees(np.arccos(c))),
            "translation_m": float(np.linalg.norm(t - t0)),
            "scale_rel": float(s / s0 - 1.0)}


# --- data ---------------------------------------------------------------

def kitti_pair():
    """
    Return (source, target, truth 4x4) of the real KITTI pair, or None.

    None (with the reason on stderr) when ../shared/data is not there.
    """
    from lie_registration.apps.datasets import shared_data_dir
    from lie_registration.clouds.files import read_cloud
    try:
        d = os.path.join(shared_data_dir(), "kitti_pair")
    except FileNotFoundError as err:
        print(f"KITTI pair skipped: {err}", file=sys.stderr)
        return None
    truth = np.loadtxt(os.path.join(d, "T_target_source.txt"))
    return (read_cloud(os.path.join(d, "source.ply")),
            read_cloud(os.path.join(d, "target.ply")), truth)


def gtsam_data(name: str) -> Optional[str]:
    """Return the path of a file in the gtsam wheel's Data folder, or None."""
    try:
        import gtsam
    except ImportError:
        return None
    path = os.path.join(os.path.dirname(gtsam.__file__), "Data", name)
    return path if os.path.exists(path) else None


# --- results ------------------------------------------------------------

def machine() -> dict:
    """Return what the figures depend on: host, cores, load, commit, time."""
    try:
        commit = subprocess.run(["git", "-C", ROOT, "rev-parse", "HEAD"],
                                capture_output=True, text=True,
                                timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {"host": platform.node(), "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_average": list(os.getloadavg()), "commit": commit,
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds")}


def _replace(path: str, text: str) -> None:
    tmp = f"{path}.part{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def write_json(name: str, payload: dict) -> str:
    """Write benchmarks/results/<name>.json (payload + machine); its path."""
    os.makedirs(RESULTS_DIR, exist_ok=True)
    path = os.path.join(RESULTS_DIR, f"{name}.json")
    doc = {"benchmark": name, "machine": machine(), **payload}
    _replace(path, json.dumps(doc, indent=2, default=_jsonable) + "\n")
    return path


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if hasattr(x, "to_dict"):
        return x.to_dict()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def publish(path: str, section: str, text: str) -> None:
    """
    Replace the section ``section`` of a Markdown file with ``text``.

    A section is the text between ``<!-- section:begin -->`` and
    ``<!-- section:end -->``; a missing one is appended under a heading of
    its name.  The stamp line under it says when and at what load it was
    measured.
    """
    begin, end = f"<!-- {section}:begin -->", f"<!-- {section}:end -->"
    m = machine()
    stamp = (f"_Written by the benchmark on {m['date'][:10]}, commit "
             f"{m['commit'][:7]}, {m['cpus']} cores, load average "
             f"{m['load_average'][0]:.1f}._")
    block = f"{begin}\n{stamp}\n\n{text.rstrip()}\n{end}"
    old = ""
    if os.path.exists(path):
        with open(path, encoding="utf-8") as f:
            old = f.read()
    if begin in old and end in old:
        head, rest = old.split(begin, 1)
        new = head + block + rest.split(end, 1)[1]
    else:
        new = (old.rstrip() + "\n\n" if old else "") + \
            f"## {section}\n\n{block}\n"
    _replace(path, new)


def markdown_table(rows: Sequence[dict], columns: Sequence[str],
                   headers: Optional[Sequence[str]] = None) -> str:
    """Return rows (dicts) as a Markdown table of the given columns."""
    def cell(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)
    head = list(headers or columns)
    lines = ["| " + " | ".join(head) + " |",
             "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(cell(r.get(c, "")) for c in columns) + " |"
              for r in rows]
    return "\n".join(lines)


def arguments(description: str) -> argparse.ArgumentParser:
    """Return a parser with the options every benchmark takes."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--repeats", type=int, default=5,
                   help="timed runs per method (medians of these)")
    p.add_argument("--quick", action="store_true",
                   help="fewer cases and repeats, for a smoke run")
    p.add_argument("--no-publish", action="store_true",
                   help="write results/*.json only, leave the Markdown alone")
    return p
