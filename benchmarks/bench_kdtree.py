#!/usr/bin/env python3
"""
KD-tree choice: small_gicp, Open3D tensor NNS and scipy's cKDTree.

The pipeline builds one tree over each downsampled cloud and asks it, per
outer iteration, for the nearest target point of every mapped source
point, and once per cloud for the k = 10 nearest neighbours of every point
(the surface covariances).  This times exactly that, in one process, the
libraries interleaved (medians of ``--repeats``), on the clouds the
pipeline sees: the KITTI pair of ../shared/data and a simulated 100k-point
LiDAR pair (two frames of the node's drive, peers.drive_pair), both after
register()'s preprocessing at voxel 0.5 m.

* ``small_gicp``: ``KdTree(points, 1)``, ``batch_knn_search(q, k, 1)``;
* ``open3d``: ``core.nns.NearestNeighborSearch``, ``knn_index`` then
  ``knn_search`` (float64 tensors, CPU);
* ``scipy``: ``cKDTree(points)``, ``query(q, k)``; for the nearest
  neighbour with ``distance_upper_bound`` = 1 m, a gate on the pair distance.

Every library answers the same queries; the answers are checked equal
(distances to 1e-9).  Single thread throughout, with a row ``small_gicp 2
threads`` to show what a second thread buys on a 2-core machine.
"""

import numpy as np

import harness
import peers
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.pipeline import preprocess

OPS = ("build", "nearest", "knn")
VOXEL = 0.5


def clouds():
    """Return {case: (source points, target points)} after preprocessing."""
    cfg = RegistrationConfig()
    out = {}
    kitti = harness.kitti_pair()
    if kitti is not None:
        out["KITTI pair"] = tuple(preprocess(c, cfg, VOXEL)[0].points
                                  for c in kitti[:2])
    source, target, _ = peers.drive_pair(0)
    out["100k-point pair"] = tuple(preprocess(c, cfg, VOXEL)[0].points
                                   for c in (source, target))
    return out


def libraries(k):
    """Return {name: (build(points), nearest(tree, q), knn(tree, q))}."""
    import open3d as o3d
    import small_gicp
    from scipy.spatial import cKDTree

    def o3d_build(points):
        nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points))
        nns.knn_index()
        return nns

    def o3d_query(tree, q, kk):
        idx, d2 = tree.knn_search(o3d.core.Tensor(q), kk)
        return idx.numpy().astype(np.int64), d2.numpy()

    def sg(threads):
        return (lambda p: small_gicp.KdTree(p, threads),
                lambda t, q: t.batch_knn_search(q, 1, threads),
                lambda t, q: t.batch_knn_search(q, k, threads))

    return {
        "small_gicp": sg(1),
        "small_gicp 2 threads": sg(2),
        "open3d": (o3d_build, lambda t, q: o3d_query(t, q, 1),
                   lambda t, q: o3d_query(t, q, k)),
        "scipy": (cKDTree,
                  lambda t, q: t.query(q, k=1, distance_upper_bound=1.0),
                  lambda t, q: t.query(q, k=k)),
    }


def run(source, target, libs, repeats):
    """
    Time build, nearest and knn per library, interleaved.

    Every round builds each library's tree anew and queries that tree.
    Returns ({library: {op: median ms}}, {library: (nearest, knn)}).
    """
    mapped = source + 0.05                  # a mapped source, slightly off
    methods = {}
    for name, (build, nearest, knn) in libs.items():
        tree = {}
        methods[name, "build"] = lambda b=build, t=tree: t.update(
            tree=b(target))
        methods[name, "nearest"] = lambda f=nearest, t=tree: f(
            t["tree"], mapped)
        methods[name, "knn"] = lambda f=knn, t=tree: f(t["tree"], target)
    times = harness.compare(methods, repeats)
    med = {name: {op: 1e3 * times[name, op].median for op in OPS}
           for name in libs}
    return med, {name: (times[name, "nearest"].result,
                        times[name, "knn"].result) for name in libs}


def _distances(answer):
    """Sorted squared distances from any library's (idx, d2) or (d, idx)."""
    a, b = answer
    a, b = np.asarray(a), np.asarray(b)
    if np.issubdtype(a.dtype, np.floating) and not np.issubdtype(
            b.dtype, np.floating):
        d2 = np.square(a)                   # scipy: (distance, index)
    else:
        d2 = b
    return np.sort(np.asarray(d2, float).reshape(len(d2), -1), axis=1)


def check(answers):
    """Raise unless every library's distances equal scipy's."""
    ref = answers["scipy"]
    for name, (near, nbrs) in answers.items():
        for got, want in ((near, ref[0]), (nbrs, ref[1])):
            got, want = _distances(got), _distances(want)
            seen = np.isfinite(want)        # scipy: inf beyond the bound
            if not np.allclose(got[seen], want[seen], rtol=1e-9,
                               atol=1e-12):
                raise RuntimeError(f"{name} disagrees with scipy")


def main():
    """Run the benchmark, print and publish the table, write the JSON."""
    parser = harness.arguments(__doc__.splitlines()[1], repeats=15)
    parser.add_argument("--k", type=int, default=10)
    args = parser.parse_args()
    if args.quick:
        args.repeats = 2
    libs = libraries(args.k)
    rows = []
    load = [harness.load_average()]
    for case, (source, target) in clouds().items():
        med, answers = run(source, target, libs, args.repeats)
        check(answers)
        for name, m in med.items():
            ratio = {op: m[op] / med["scipy"][op] for op in OPS}
            rows.append({"case": case, "library": name,
                         "points": [len(source), len(target)],
                         "median_ms": m, "ratio_to_scipy": ratio})
    load.append(harness.load_average())
    cells = [{"case": f"{r['case']} ({r['points'][0]} / {r['points'][1]})",
              "library": r["library"],
              **{op: f"{r['median_ms'][op]:.2f}" for op in OPS},
              "ratio": f"{r['ratio_to_scipy']['nearest']:.2f}"}
             for r in rows]
    text = (f"KD-tree medians of {args.repeats} interleaved rounds, single "
            f"thread, load average {load[0]:.2f} -> {load[1]:.2f}.\n\n"
            + harness.markdown_table(
                cells, ["case", "library", *OPS, "ratio"],
                ["case (source / target points)", "library", "build (ms)",
                 "nearest, every source point (ms)",
                 f"{args.k} nearest, every target point (ms)",
                 "nearest / scipy"]))
    harness.report("bench_kdtree", args,
                   {"k": args.k, "load_average": load, "rows": rows}, text,
                   heading="KD-tree libraries", docs="speed.md")


if __name__ == "__main__":
    main()
