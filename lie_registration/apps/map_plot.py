"""
The trajectory plot of ``lie-registration map``: before and after closure.

Seen from above (x, y of the map frame): each drive's odometry as it came
(moved so that its first cloud sits where the optimized map puts it),
the optimized trajectory, and the accepted loop closures as lines between
the two clouds they join.  Written with matplotlib's Agg backend; without
matplotlib nothing is written (``plot_trajectory`` returns False).
"""

import numpy as np


def pyplot():
    """Return matplotlib.pyplot on the Agg backend, None without it."""
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_trajectory(builder, path) -> bool:
    """Write the plot of a MapBuilder's trajectories; whether it did."""
    plt = pyplot()
    if plt is None:
        return False
    after = np.array([p.translation for p in builder.poses])
    before = np.zeros_like(after)
    drives = np.array([n.drive for n in builder.nodes])
    for d in np.unique(drives):
        idx = np.flatnonzero(drives == d)
        first = idx[0]
        move = builder.poses[first] @ builder.initial[first].inverse()
        before[idx] = move.apply(np.array([builder.initial[k].translation
                                           for k in idx]))
    fig, ax = plt.subplots(figsize=(7, 7))
    for d in np.unique(drives):
        idx = np.flatnonzero(drives == d)
        label = "" if d else "odometry (before closure)"
        ax.plot(before[idx, 0], before[idx, 1], color="0.6", lw=1,
                label=label)
        ax.plot(after[idx, 0], after[idx, 1], lw=1.5,
                label=f"optimized, drive {d}" if len(idx) > 1 else "")
    sol = builder.solution
    for edge, kept in zip(builder.graph.edges, sol.inlier):
        if edge.kind != "loop":
            continue
        a, b = after[edge.target], after[edge.source]
        ax.plot([a[0], b[0]], [a[1], b[1]], color="C3" if kept else "C1",
                lw=0.8, alpha=0.8 if kept else 0.4)
    loose = [k for k, n in enumerate(builder.nodes)
             if np.sum(drives == n.drive) == 1]
    if loose:
        ax.plot(after[loose, 0], after[loose, 1], "o", ms=4,
                label="loose scans")
    ax.plot([], [], color="C3", lw=0.8, label="loop closures kept")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{len(builder.nodes)} clouds, {sol.inlier.size} edges, "
                 f"{int(np.sum(~sol.inlier))} closures rejected")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(str(path), dpi=110)
    plt.close(fig)
    return True
