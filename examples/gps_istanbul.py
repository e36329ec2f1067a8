#!/usr/bin/env python3
"""
GPS deformation near Istanbul: N&K Table 1 through Methods 1, 2 and 3.

Prints the paper's Table 2 (t, s, rotation axis l, angle in degrees, J) as
computed here, beside the printed values, and the ML estimate's standard
deviations.  test/apps/test_datasets.py explains where and why the columns
differ in their last digits.
"""

import math

from lie_registration import estimation as sim
from lie_registration.apps.datasets import GPS_TABLE2, gps_istanbul


def _row_values(est, cost):
    axis, angle = est.axis_angle()
    return (list(est.translation) + [est.scale] + list(axis)
            + [math.degrees(angle), cost])


def main() -> None:
    """Run the three methods and print Table 2."""
    a, b, va, vb = gps_istanbul()
    methods = {
        "Method 1": sim.closed_form_similarity(a, b),
        "Method 2": sim.decoupled_similarity(a, b, va, vb),
        "Method 3": sim.estimate_similarity(a, b, va, vb),
    }
    ours = {}
    for name, est in methods.items():
        cost, _ = sim.cost_and_gradient(a, b, va, vb, rotation=est.rotation,
                                        translation=est.translation,
                                        scale=est.scale)
        ours[name] = _row_values(est, cost)
    labels = ["t1 (m)", "t2 (m)", "t3 (m)", "s", "l1", "l2", "l3",
              "angle (deg)", "J"]
    print("GPS Istanbul, Oct 1997 -> Mar 1998 (N&K Table 2): ours / printed")
    header = f"{'':12s}" + "".join(f"{n:>34s}" for n in methods)
    print(header)
    for k, label in enumerate(labels):
        cells = []
        for name in methods:
            row = GPS_TABLE2[name]
            printed = (list(row["t"]) + [row["s"]] + list(row["l"])
                       + [row["angle"], row["J"]])[k]
            fmt = "{:.4e}" if label == "J" else "{:.8f}"
            cells.append(f"{fmt.format(ours[name][k]):>16s} /"
                         f"{fmt.format(printed):>16s}")
        print(f"{label:12s}" + "".join(f"{c:>34s}" for c in cells))
    ml = methods["Method 3"]
    sd = ml.standard_deviations
    print(f"\nMethod 3: {ml.iterations} LM iterations, converged="
          f"{ml.converged} ({ml.stop_reason}); sigma_hat = "
          f"{ml.noise_level:.4g} (covariances as printed, x1e-8 m^2)")
    print("standard deviations: rotation (deg) "
          + " ".join(f"{math.degrees(x):.2e}" for x in sd[:3])
          + ", translation (m) " + " ".join(f"{x:.3g}" for x in sd[3:6])
          + f", scale {sd[6]:.3g}")


if __name__ == "__main__":
    main()
