"""
The KITTI pair from perturbed starts: the global fallback beside small_gicp.

bench_global.py's ``starts`` study: rotation up to START_LIMITS[0] deg
about a random axis, translation up to START_LIMITS[1] m, composed with
the pair's reference; register() at its defaults (which fall back to a
global start on a "failed" verdict) and with ``outer.fallback: none``,
beside small_gicp's GICP from the same starts.  Right: rotation < 0.05 rad
and translation < 0.05 m (small_gicp's own test tolerance for this pair).
"""

import numpy as np

import harness
import peers
from lie_registration.clouds import meshes
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.pipeline import (register,
                                                    RegistrationError)


START_RIGHT = (float(np.degrees(0.05)), 0.05)     # deg, m
START_LIMITS = (40.0, 12.0)                       # deg, m


def perturbed_starts(truth, count, rng):
    """Return ``count`` starts: truth o a motion of 0-40 deg and 0-12 m."""
    out = []
    for k in range(count):
        angle = np.radians(START_LIMITS[0] * (k + 0.5) / count)
        shift = START_LIMITS[1] * rng.uniform()
        out.append(truth @ meshes.similarity_at(rng, angle, shift))
    return out


def _small_gicp_from(source, target, start):
    import small_gicp
    res = small_gicp.align(target.points, source.points, start.matrix(),
                           registration_type="GICP",
                           downsampling_resolution=0.5,
                           max_correspondence_distance=1.0, num_threads=1)
    return peers.to_estimate(res.T_target_source), bool(res.converged)


def starts_study(count, rng):
    """Run the ``starts`` study (module doc); None without the data."""
    kitti = harness.kitti_pair()
    if kitti is None or count <= 0:
        return None
    source, target, ref = kitti
    truth = SimilarityEstimate.from_matrix(ref)
    none = RegistrationConfig()
    none.set("outer.fallback", "none")
    methods = {"ours (defaults)": RegistrationConfig(),
               "ours, outer.fallback: none": none}
    rows = {name: [] for name in (*methods, "small_gicp GICP")}
    for start in perturbed_starts(truth, count, rng):
        for name, cfg in methods.items():
            (res, why), sec, _ = harness.timed(_register_from, source,
                                               target, cfg, start)
            rows[name].append(_start_row(res, truth, sec, why))
            print(f"start {len(rows[name])} {name}: {rows[name][-1]['status']}"
                  f", right {rows[name][-1]['right']}, {sec:.2f} s",
                  flush=True)
        (est, conv), sec, _ = harness.timed(_small_gicp_from, source,
                                            target, start)
        row = _start_row(None, truth, sec, "")
        if est is not None:
            row.update(_start_errors(est, truth), status=(
                "converged" if conv else "not converged"))
        rows["small_gicp GICP"].append(row)
    return {"right": START_RIGHT, "limits": START_LIMITS,
            "rows": rows, "summary": {n: _start_summary(r)
                                      for n, r in rows.items()}}


def _register_from(source, target, cfg, start):
    try:
        res = register(source, target, cfg, initial=start)
    except RegistrationError as err:
        return None, str(err)
    return res, res.stop_reason


def _start_errors(est, truth):
    e = harness.pose_errors(est, truth)
    return {"rotation_deg": e["rotation_deg"],
            "translation_m": e["translation_m"],
            "right": bool(e["rotation_deg"] < START_RIGHT[0]
                          and e["translation_m"] < START_RIGHT[1])}


def _start_row(res, truth, sec, why):
    row = {"right": False, "status": "error", "seconds": sec, "why": why,
           "global": "global start" in why}
    if res is not None:
        row.update(_start_errors(res.estimate, truth), status=res.status)
        if row["global"]:      # the global stage of the second attempt
            row["global_stage_s"] = float(res.timing.get("initial", 0.0))
    return row


def _start_summary(rows):
    right = [r for r in rows if r["right"]]
    wrong = [r for r in rows if not r["right"]]
    secs = [r["seconds"] for r in rows]
    fell = [r["seconds"] for r in rows if r["global"]]
    return {"runs": len(rows), "right": len(right),
            "wrong_ok": sum(r["status"] in ("ok", "converged")
                            for r in wrong),
            "median_s": float(np.median(secs)), "max_s": float(max(secs)),
            "fell_back": len(fell),
            "fallback_max_s": float(max(fell)) if fell else None,
            "global_stage_max_s": max((r["global_stage_s"] for r in rows
                                       if "global_stage_s" in r),
                                      default=None)}


def starts_table(study) -> str:
    """Return the markdown table of the ``starts`` study."""
    cells = [{"method": n, "right": f"{v['right']}/{v['runs']}",
              "wrong, yet ok/converged": v["wrong_ok"],
              "median s": f"{v['median_s']:.2f}",
              "max s": f"{v['max_s']:.2f}",
              "fell back (max s)": "-" if not v["fell_back"] else
              f"{v['fell_back']} ({v['fallback_max_s']:.2f})",
              "global stage max s": "-" if v["global_stage_max_s"] is None
              else f"{v['global_stage_max_s']:.2f}"}
             for n, v in study["summary"].items()]
    return harness.markdown_table(cells, list(cells[0]))
