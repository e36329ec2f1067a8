"""
What every benchmark shares: timing, pose errors, data, results.

- Timing: ``compare({"ours": f, "peer": g}, repeats)`` runs the methods
  interleaved (ours, peer, ours, peer, ...) after one warm-up each, and
  returns wall and CPU seconds per run with their medians; ``ratio`` of
  two medians.  Interleaving exposes both methods to the same load (on a
  shared machine absolute times move by 2x); every results file and
  published table carries the load average.
- Pose errors in one convention: ``pose_errors(est, truth)`` gives
  ``rotation_deg`` (degrees, the angle of R_est R_true^T),
  ``translation_m`` (metres, |t_est - t_true|) and ``scale_rel``
  (s_est / s_true - 1); with ``extent``, also ``translation_rel`` (over
  s_true extent, for thresholds that scale with the cloud).  Estimates:
  anything with ``rotation``, ``translation`` and ``scale``, or a 4x4.
- Covariances: ``error_vector`` (w, t, s), ``mahalanobis2`` (its d^2)
  and ``d2_summary`` (a Monte Carlo of d^2 against chi-square(p)).
- Data: ``kitti_pair()`` (the real scans in ../shared/data), ``gtsam_data``
  (files of the gtsam wheel).  The peer methods, and the simulated drive
  the speed benchmarks time them on, are in peers.py.
- Results: ``write_json(name, payload)`` writes benchmarks/results/
  <name>.json with the machine's state; ``publish(path, section, text)``
  replaces one marked section of a Markdown file (benchmarks/RESULTS.md or
  a docs/ page), so measured tables are written by the benchmarks
  themselves, never copied by hand; ``markdown_table`` formats rows;
  ``report`` does all three for a benchmark's table, ``save_figure`` its
  plot.  A ``--quick`` run writes <name>_quick.* and publishes nothing:
  smoke figures are not measurements.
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


# --- pose errors and covariance checks -------------------------------

def _parts(pose):
    if hasattr(pose, "rotation"):
        return (np.asarray(pose.rotation), np.asarray(pose.translation),
                float(getattr(pose, "scale", 1.0)))
    m = np.asarray(pose, dtype=float)
    sr = m[:3, :3]
    s = float(np.cbrt(np.linalg.det(sr)))
    return sr / s, m[:3, 3], s


def pose_errors(est, truth, extent: Optional[float] = None
                ) -> Dict[str, float]:
    """
    Return rotation_deg, translation_m and scale_rel of est against truth.

    With ``extent``, also translation_rel = translation_m / (s_true extent).
    """
    from lie_registration.estimation import so3
    r, t, s = _parts(est)
    r0, t0, s0 = _parts(truth)
    out = {"rotation_deg": float(np.degrees(so3.angle(r @ r0.T))),
           "translation_m": float(np.linalg.norm(t - t0)),
           "scale_rel": float(s / s0 - 1.0)}
    if extent is not None:
        out["translation_rel"] = out["translation_m"] / (s0 * extent)
    return out


def error_vector(est, truth) -> np.ndarray:
    """Return (w, t, s) with R_true = exp([w]x) R_est: the covariance's order."""
    from lie_registration.estimation import so3
    r, t, s = _parts(est)
    r0, t0, s0 = _parts(truth)
    return np.concatenate([so3.log(r0 @ r.T), t0 - t, [s0 - s]])


def mahalanobis2(e, cov, free: Optional[Sequence[int]] = None) -> float:
    """Return e^T C^-1 e over ``free`` (default: positive variances), or nan."""
    if cov is None:
        return float("nan")
    cov = np.asarray(cov, dtype=float)
    free = np.flatnonzero(np.diag(cov) > 0) if free is None else list(free)
    e = np.asarray(e, dtype=float)[free]
    try:
        return float(e @ np.linalg.solve(cov[np.ix_(free, free)], e))
    except np.linalg.LinAlgError:
        return float("nan")


def d2_summary(d2: Sequence[float], dof: int) -> dict:
    """
    Return the median of d^2 values and their coverage against chi2(dof).

    An honest covariance gives a median near chi2.median(dof) and d^2 <=
    chi2_95 in 95 % of the runs (``covered_95``; nan is not covered).
    """
    from scipy.stats import chi2
    v = np.asarray(d2, dtype=float)
    ok, bound = v[np.isfinite(v)], float(chi2.ppf(0.95, dof))
    return {"runs": len(v), "dof": int(dof), "chi2_95": bound,
            "median_d2": float(np.median(ok)) if len(ok) else float("nan"),
            "chi2_median": float(chi2.median(dof)),
            "covered_95": float(np.mean(v <= bound)) if len(v) else
            float("nan")}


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
            "python": platform.python_version(), "versions": _versions(),
            "load_average": list(os.getloadavg()), "commit": commit,
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds")}


# The libraries the figures depend on (ours' and the peers').
PACKAGES = ("numpy", "scipy", "numba", "open3d", "kiss-icp", "small_gicp",
            "kiss-matcher", "opencv-python-headless", "gtsam", "ray")


def _versions() -> dict:
    from importlib import metadata
    out = dict.fromkeys(PACKAGES)
    for pkg in PACKAGES:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def _replace(path: str, text: str) -> None:
    tmp = f"{path}.part{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def write_json(name: str, payload: dict) -> str:
    """
    Write benchmarks/results/<name>.json (payload + machine); its path.

    Arrays become lists, numpy scalars numbers, objects with ``to_dict``
    their dict, and non-finite floats null (strict JSON).
    """
    os.makedirs(RESULTS_DIR, exist_ok=True)
    path = os.path.join(RESULTS_DIR, f"{name}.json")
    doc = {"benchmark": name, "machine": machine(), **payload}
    _replace(path, json.dumps(_jsonable(doc), indent=1) + "\n")
    return path


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, set)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic)):
        return _jsonable(x.tolist())
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if hasattr(x, "to_dict"):
        return _jsonable(x.to_dict())
    if x is None or isinstance(x, (str, int, float, bool)):
        return x
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def publish(path: str, section: str, text: str,
            heading: Optional[str] = None, title: Optional[str] = None
            ) -> None:
    """
    Replace the section ``section`` of a Markdown file with ``text``.

    A section is the text between ``<!-- section:begin -->`` and
    ``<!-- section:end -->``; a missing one is appended under the heading
    ``heading`` (default: its name), a missing file starts with the line
    ``# title``.  The stamp line under it says when and at what load it was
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
    elif title:
        old = f"# {title}\n"
    if begin in old and end in old:
        head, rest = old.split(begin, 1)
        new = head + block + rest.split(end, 1)[1]
    else:
        new = (old.rstrip() + "\n\n" if old else "") + \
            f"## {heading or section}\n\n{block}\n"
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    _replace(path, new)


def markdown_table(rows: Sequence[dict], columns: Sequence[str],
                   headers: Optional[Sequence[str]] = None) -> str:
    """Return rows (dicts) as a Markdown table of the given columns."""
    def cell(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)
    head = list(headers or columns)
    lines = ["| " + " | ".join(head) + " |",
             "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(cell(r.get(c, "")) for c in columns) + " |"
              for r in rows]
    return "\n".join(lines)


# The docs pages a benchmark publishes to, with the title a new page gets.
DOCS = {"speed.md": "Speed", "accuracy.md": "Accuracy and trust",
        "cli.md": "Command line and batch", "node.md": "The ROS 2 node",
        "clouds.md": "Clouds and covariances",
        "bundle-adjustment.md": "Bundle adjustment", "two-views.md": "Two views",
        "mapping.md": "Mapping: many clouds, one map"}


def result_name(name: str, args) -> str:
    """Return the results file stem: ``name``, ``name_quick`` for --quick."""
    return f"{name}_quick" if args.quick else name


def report(name: str, args, payload: dict, text: str,
           heading: Optional[str] = None, docs: Optional[str] = None,
           command: Optional[str] = None) -> str:
    """
    Print ``text``, write the JSON; publish ``text`` as section ``name``.

    To RESULTS.md and docs/<docs>, headed "heading (benchmarks/name.py)"
    where new (``command``: what follows benchmarks/ instead, for a section
    of a script's option); not on --quick or --no-publish.  Returns the
    JSON's path.
    """
    print(text)
    path = write_json(result_name(name, args),
                      dict(payload, arguments=vars(args), table=text))
    if not (args.quick or args.no_publish):
        pages = [RESULTS_MD] + ([os.path.join(ROOT, "docs", docs)]
                                if docs else [])
        head = f"{heading or name} (`benchmarks/{command or name + '.py'}`)"
        for page in pages:
            publish(page, name, text, head, DOCS.get(os.path.basename(page)))
    print(f"wrote {path}")
    return path


def pyplot():
    """Return matplotlib.pyplot on the Agg backend, None without it."""
    from lie_registration.apps.map_plot import pyplot
    return pyplot()


def save_figure(fig, name: str, args, dpi: int = 110,
                rect=(0.0, 0.0, 1.0, 1.0)) -> str:
    """Save a figure as benchmarks/results/<name>[_quick].png; its path."""
    os.makedirs(RESULTS_DIR, exist_ok=True)
    path = os.path.join(RESULTS_DIR, f"{result_name(name, args)}.png")
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path


def arguments(description: str, repeats: int = 5) -> argparse.ArgumentParser:
    """Return a parser with the options every benchmark takes."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--repeats", type=int, default=repeats,
                   help="timed runs per method (medians of these)")
    p.add_argument("--quick", action="store_true",
                   help="fewer cases and repeats, for a smoke run (writes "
                   "results/<name>_quick.json, publishes nothing)")
    p.add_argument("--no-publish", action="store_true",
                   help="write results/*.json only, leave the Markdown alone")
    return p
