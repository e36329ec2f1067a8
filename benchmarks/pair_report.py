"""
The pair benchmark's tables and plot, from its rows and summary.

bench_pair.py measures; this formats: the KITTI table (one row per method
and voxel), the synthetic tables (mean / median / max over seeds, per true
scale) and the pair-model ablation (sigma_hat, d^2 and its coverage), all
in the harness's units (deg, m, relative scale), and the error-against-time
plot.  ``catalog`` maps a method's name to its Method (scale_capable,
threads).
"""

from typing import Dict, List, Optional, Sequence

import numpy as np

import harness

TITLES = {
    "kitti": "KITTI pair (reference: the data set's T_target_source, itself "
             "good to a few mrad and cm)",
    "synthetic s=1": "Synthetic LiDAR pairs, s = 1 (all methods)",
    "synthetic s!=1": "Synthetic LiDAR pairs, s != 1 (scale-capable methods)",
    "ablation": "Pair-model ablation of this pipeline: surface vs none "
                "(measurement covariances alone)",
}


def tables(rows: List[dict], summary: List[dict], catalog) -> Dict[str, str]:
    """Return every table by its TITLES key."""
    out = {"kitti": kitti_table(rows, catalog)}
    for group in ("synthetic s=1", "synthetic s!=1"):
        out[group] = synthetic_table(summary, group, catalog)
    out["ablation"] = ablation_table(summary)
    return out


def _f(x, fmt="{:.4f}") -> str:
    return "fail" if x is None or not np.isfinite(x) else fmt.format(x)


def kitti_table(rows: List[dict], catalog: dict) -> str:
    """Return the KITTI markdown table."""
    cells = [{"method": r["method"], "voxel": f"{r['voxel']:g}",
              "rot": _f(r.get("rotation_deg")),
              "tra": _f(r.get("translation_m")),
              "scale": _f(r.get("scale_rel"), "{:+.1e}")
              if catalog[r["method"]].scale_capable else "-",
              "time": _f(1e3 * r["time"], "{:.0f}"),
              "threads": catalog[r["method"]].threads}
             for r in rows if r["group"] == "kitti"]
    return harness.markdown_table(
        cells, ["method", "voxel", "rot", "tra", "scale", "time", "threads"],
        ["method", "voxel (m)", "rot. error (deg)", "transl. error (m)",
         "scale error", "time (ms)", "threads"])


def synthetic_table(summary: List[dict], group: str,
                    catalog: dict) -> str:
    """Return the markdown table of one synthetic group (per true scale)."""
    chosen = [s for s in summary if s["group"] == group]
    if group != "synthetic s=1":
        chosen = [s for s in chosen if s["true_scale"] is not None]
    order = list(catalog)
    chosen.sort(key=lambda s: (order.index(s["method"]),
                               s["true_scale"] or 0.0))

    def three(s, k):
        return " / ".join(_f(s[k][q]) for q in ("mean", "median", "max"))
    cells = []
    for s in chosen:
        rate = f"{round(s['success_rate'] * s['cases'])}/{s['cases']}"
        if s["failed"]:
            rate += f" ({s['failed']} raised)"
        cells.append({
            "method": s["method"], "s": f"{s['true_scale'] or 1.0:g}",
            "success": rate, "rot": three(s, "rotation_deg"),
            "tra": three(s, "translation_m"),
            "scale": _f(s["scale_rel"]["max"], "{:.1e}")
            if catalog[s["method"]].scale_capable else "-",
            "time": _f(1e3 * s["time"]["median"], "{:.0f}")
            if s["time"]["median"] is not None else "fail"})
    return harness.markdown_table(
        cells, ["method", "s", "success", "rot", "tra", "scale", "time"],
        ["method", "s", "success", "rot. error mean / median / max (deg)",
         "transl. error mean / median / max (m)", "max scale error",
         "median time (ms)"])


def ablation_table(summary: List[dict]) -> str:
    """Return the pair-model ablation table (ours only)."""
    cells = []
    for s in summary:
        if "noise_level" not in s or s["true_scale"] is not None:
            continue
        d2, d2a = s["d2"], s["d2_absolute"]
        cells.append({
            "case": s["group"], "voxel": f"{s['voxel']:g}",
            "model": "similarity" if "similarity" in s["method"]
            else "rigid",
            "pairs": "none" if "none" in s["method"] else "surface",
            "rot": _f(s["rotation_deg"]["median"]),
            "tra": _f(s["translation_m"]["median"]),
            "sigma": _f(s["noise_level"]["median"], "{:.2f}"),
            "d2": f"{_f(d2['median_d2'], '{:.3g}')} ({d2['dof']})",
            "covered": f"{d2['covered_95']:.0%} / {d2a['covered_95']:.0%}"})
    return harness.markdown_table(
        cells, ["case", "voxel", "model", "pairs", "rot", "tra", "sigma",
                "d2", "covered"],
        ["case", "voxel (m)", "model", "pair model",
         "rot. error median (deg)", "transl. error median (m)",
         "sigma_hat median", "d^2 median (p dof)",
         "covered 95 % (cov / H^-1)"])


def plot(summary: List[dict], order: List[str], args, success: dict,
         groups: Sequence[str]) -> Optional[str]:
    """
    Plot median error against median time, one panel per case group.

    Bars reach up to the largest error over the seeds; dashed lines are the
    ``success`` thresholds; panels in the order of ``groups``.
    """
    plt = harness.pyplot()
    if plt is None:
        return None
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    summary = [s for s in summary if s["true_scale"] is None
               and s["time"]["median"] is not None]
    panels = sorted({(s["group"], s["voxel"]) for s in summary},
                    key=lambda k: (groups.index(k[0]), -k[1]))
    style = {name: (marker, color) for name, marker, color in zip(
        order, "^PvXsD*oh<>", plt.cm.tab10.colors)}
    fig, axes = plt.subplots(2, len(panels), squeeze=False, sharey="row",
                             figsize=(3.6 * len(panels), 6.6))
    for col, (group, voxel) in enumerate(panels):
        for row, (key, unit) in enumerate((("translation_m", "m"),
                                           ("rotation_deg", "deg"))):
            ax = axes[row, col]
            for s in summary:
                if (s["group"], s["voxel"]) != (group, voxel):
                    continue
                marker, color = style[s["method"]]
                x, y = s["time"]["median"] * 1e3, s[key]["median"]
                ax.errorbar(x, y, yerr=[[0.0], [s[key]["max"] - y]],
                            fmt=marker, color=color, ms=7, capsize=2,
                            lw=0.8, label=s["method"])
            ax.axhline(success[key], color="grey", lw=0.8, ls="--")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.xaxis.set_major_formatter(ScalarFormatter())
            ax.xaxis.set_minor_formatter(NullFormatter())
            ax.grid(True, which="both", alpha=0.3)
            if row == 1:
                ax.set_xlabel("median wall time (ms)")
            if col == 0:
                ax.set_ylabel(f"{key.split('_')[0]} error ({unit})")
            ax.set_title(f"{group}, voxel {voxel:g} m", fontsize=10)
    labels = {}
    for ax in axes.flat:
        for h, label in zip(*ax.get_legend_handles_labels()):
            labels.setdefault(label, h)
    names = [n for n in order if n in labels]
    fig.legend([labels[n] for n in names], names, loc="lower center",
               ncol=4, fontsize=8)
    fig.suptitle("accuracy against time (median; bar: max over seeds; "
                 "dashed: success threshold)", fontsize=10)
    return harness.save_figure(fig, "bench_pair", args,
                               rect=(0, 0.08, 1, 1))
