"""
The fundamental-matrix benchmark's tables and figure, from its results.

bench_fundamental.py measures; this formats one Markdown table per
section (kcr, real, outliers, cloud, register) for harness.report and
plots the outlier section.
"""

import numpy as np

import harness


def tables(res) -> str:
    """Return the sections' Markdown tables."""
    out = []
    for row in res.get("kcr", []):
        names = list(row["rms_over_kcr"])
        out += [f"Monte Carlo, {row['scene']}: {row['trials']} trials, 100 "
                f"points, sigma 1 px (sqrt tr KCR "
                f"{row['sqrt_trace_kcr']:.2g}); ours: mean d^2 "
                f"{row['ours_mean_d2']:.2f} (7 expected), sigma_hat "
                f"{row['ours_mean_sigma_hat']:.3f}, reported trace / KCR "
                f"{row['ours_reported_trace_over_kcr']:.3f}", "",
                harness.markdown_table(
                    [{"method": n, "rms": row["rms_over_kcr"][n],
                      "ms": row["median_ms"][n]} for n in names],
                    ["method", "rms", "ms"],
                    ["method", "RMS error / KCR", "median ms"]), ""]
    if res.get("real"):
        names = list(res["real"][0]["rms_px"])
        out += ["Balbianello (Bundler file of the gtsam wheel), every pair "
                "of views: Sampson RMS (px) / median ms", "",
                harness.markdown_table(
                    [dict(pair=r["pair"], points=r["points"],
                          **{n: f"{r['rms_px'][n]:.4f} / "
                             f"{r['median_ms'][n]:.2f}" for n in names})
                     for r in res["real"]], ["pair", "points"] + names), ""]
    if res.get("outliers"):
        rows = res["outliers"]
        names = [k for k in rows[0]["rms_over_clean_kcr"]]
        out += [f"Random matches added (the 20 deg dome, {rows[0]['trials']} "
                "trials a rate): RMS error of F over the clean KCR bound, "
                "over the clean fit's, and the Sampson RMS on the true "
                "matches over the clean fit's (wrong matches kept per "
                "trial):", "",
                harness.markdown_table(
                    [dict(outliers=f"{100 * r['outlier_fraction']:.0f} %",
                          **{n: (f"{r['rms_over_clean_kcr'][n]:.3f}; "
                                 f"{r['error_over_clean_fit'][n]:.3f}; "
                                 f"{r['sampson_over_clean_fit'][n]:.4f}"
                                 + (f" ({r['outliers_kept'][n]:.2f})"
                                    if n in r["outliers_kept"] else ""))
                             for n in names}) for r in rows],
                    ["outliers"] + names), ""]
    if res.get("cloud"):
        c = res["cloud"]
        out += [f"Two-view clouds, {c['trials']} trials, {c['points']} "
                f"points: Monte Carlo spread over the reported covariance",
                "", harness.markdown_table(
                    [dict(kind=k, trace=c[k]["median_trace_ratio"],
                          band="{:.2f}-{:.2f}".format(
                              *c[k]["trace_ratio_5_95"]),
                          d2=c[k]["mean_d2_over_3"])
                     for k in ("with pose share", "Appendix A alone")],
                    ["kind", "trace", "band", "d2"],
                    ["covariances", "spread / reported trace (median)",
                     "5-95 %", "mean d^2 / 3"]), ""]
    if res.get("register"):
        r = res["register"]
        out += [f"Registration to a LiDAR's metric cloud, {r['trials']} "
                f"trials, baseline {r['baseline_m']:.3f} m: RMS scale error "
                f"{100 * r['rms_relative_scale_error']:.2f} % (Appendix-A "
                f"weights "
                f"{100 * r['rms_relative_scale_error_appendix_a_weights']:.2f}"
                f" %, closed form "
                f"{100 * r['rms_relative_scale_error_closed_form']:.2f} %); "
                f"reported sd {100 * r['mean_reported_relative_sd']:.2f} %; "
                f"mean z^2: the estimator's sd "
                f"{r['mean_z2_estimator_sd']:.1f}, with the pose error "
                f"{r['mean_z2_with_pose_error']:.2f}."]
    return "\n".join(out)


def plot(res, args):
    """Plot F's error against the outlier rate; return the figure's path."""
    plt = harness.pyplot()
    rows = res.get("outliers")
    if plt is None or not rows:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    fr = [100 * r["outlier_fraction"] for r in rows]
    for k in rows[0]["rms_over_clean_kcr"]:
        ax.plot(fr, [r["rms_over_clean_kcr"].get(k, np.nan) for r in rows],
                "o-", label=k)
    ax.axhline(1.0, color="grey", lw=0.8)
    ax.set_xlabel("random matches added (%)")
    ax.set_ylabel("RMS error of F / KCR bound (clean)")
    ax.legend()
    return harness.save_figure(fig, "bench_fundamental", args)
