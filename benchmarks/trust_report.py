"""
The trust benchmark's tables, from its studies' data.

bench_trust.py measures; this formats one Markdown table per study (basin,
calibration, scale, accuracy) in the harness's units, for harness.report.
"""

import numpy as np

AXES = ("w1", "w2", "w3", "t1", "t2", "t3", "s")
KIND_NAMES = {"object": "object", "indoor": "room",
              "street": "street (simulated, 16 beams)",
              "street64": "street (simulated, 64 beams)", "kitti": "KITTI pair",
              "all": "**all**"}


def basin_table(data: dict) -> str:
    """Return the basin test's counts against its targets, per kind."""
    lines = ["| clouds | runs | right | wrong | wrong and not \"ok\" | right "
             "and \"failed\" | right and \"ok\" | wrong but `converged` |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for kind, s in data["summary"].items():
        wrong = f"{s['wrong_not_ok']}"
        right = f"{s['right_failed']}"
        if kind == "all":
            wrong += f" ({100 * s['wrong_not_ok'] / max(s['wrong'], 1):.0f} %)"
            right += f" ({100 * s['right_failed'] / max(s['right'], 1):.0f} %)"
        lines.append(f"| {KIND_NAMES.get(kind, kind)} | {s['runs']} | "
                     f"{s['right']} | {s['wrong']} | {wrong} | {right} | "
                     f"{s['right_ok']} | {s['converged_wrong']} |")
    return "\n".join(lines)


def calibration_table(data: dict) -> str:
    """Return the median d^2 against the chi-square median, per kind."""
    lines = ["| clouds | runs | median d^2, 7 dof (x chi-square median) | "
             "node pose, 6 dof | given-pairs covariance, 7 dof | "
             "largest mean error / its sd x sqrt(n) | largest RMS error / "
             "reported sd |", "|---|---:|---:|---:|---:|---:|---:|"]
    for kind, v in data.items():
        lines.append(
            f"| {KIND_NAMES.get(kind, kind)} | {v['runs']} | "
            f"{v['median_d2']:.2f} ({v['median_d2'] / v['chi2_median']:.2f}x)"
            f" | {v['median_d2_pose']:.2f} "
            f"({v['median_d2_pose'] / v['chi2_median_pose']:.2f}x) | "
            f"{v['median_d2_given_pairs']:.1f} | {_worst(v, 'bias')} | "
            f"{_worst(v, 'rms_over_sd')} |")
    return "\n".join(lines)


def _worst(v: dict, key: str) -> str:
    vals = v.get("axes", {}).get(key, {})
    if not vals:
        return ""
    axis = max(vals, key=lambda a: abs(vals[a]))
    return f"{vals[axis]:+.1f} ({axis})"


def basin_summary(records, kinds) -> dict:
    """Count the results against the targets, per kind and in all."""
    out = {}
    for kind in tuple(kinds) + ("all",):
        rs = [r for r in records if kind == "all" or r["kind"] == kind]
        wrong = [r for r in rs if not r["right"]]
        right = [r for r in rs if r["right"]]
        out[kind] = {
            "runs": len(rs), "right": len(right), "wrong": len(wrong),
            "wrong_not_ok": sum(r["status"] != "ok" for r in wrong),
            "right_failed": sum(r["status"] in ("failed", "error")
                                for r in right),
            "right_ok": sum(r["status"] == "ok" for r in right),
            "converged_wrong": sum(r.get("converged", False) for r in wrong)}
    return out


def axes(rows) -> dict:
    """
    Per axis of (w, t, s): the mean error against its spread, and coverage.

    ``bias``: mean / sd * sqrt(n), the mean error's t statistic (a bias of
    the same sign in every trial shows as |bias| >> 1); ``rms_over_sd``:
    the RMS error over the median reported standard deviation.
    """
    err = np.array([r["error"] for r in rows])
    sd = np.median(np.array([r["sd"] for r in rows]), axis=0)
    spread = err.std(axis=0, ddof=1) if len(err) > 1 else np.full(7, np.nan)
    live = sd > 0
    return {"bias": {a: float(m / d * np.sqrt(len(err))) for a, m, d, ok in
                     zip(AXES, err.mean(axis=0), spread, live) if ok},
            "rms_over_sd": {a: float(q / d) for a, q, d, ok in
                            zip(AXES, np.sqrt((err ** 2).mean(axis=0)), sd,
                                live) if ok}}


def scale_table(data: dict) -> str:
    """Return the median scale error (and its MAD) per cloud and scale."""
    lines = ["| clouds, true scale | runs | median scale error | MAD |",
             "|---|---:|---:|---:|"]
    for case, v in data.items():
        lines.append(f"| {case} | {v['runs']} | {100 * v['median']:+.3f} % | "
                     f"{100 * v['mad']:.3f} % |")
    return "\n".join(lines)


def accuracy_table(data: dict) -> str:
    """Return the median errors, ours beside Open3D GICP; the room."""
    lines = ["| clouds | runs | ours: rotation (deg), translation (of the "
             "extent) | Open3D GICP |", "|---|---:|---:|---:|"]
    for kind, v in data.items():
        if not isinstance(v, dict):
            continue
        o, g = v["ours"], v["open3d_gicp"]
        lines.append(f"| {KIND_NAMES.get(kind, kind)} | {o['runs']} | "
                     f"{o['rotation_deg']:.4f}, {o['translation']:.2e} | "
                     f"{g['rotation_deg']:.4f}, {g['translation']:.2e} |")
    room = data.get("room_1cm_defaults_translation_m")
    if room is not None:
        lines.append(f"\nThe room with 1 cm noise under default parameters: "
                     f"median translation error {1e3 * room:.2f} mm.")
    return "\n".join(lines)


TABLES = {"basin": basin_table, "calibration": calibration_table,
          "scale": scale_table, "accuracy": accuracy_table}
