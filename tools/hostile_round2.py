#!/usr/bin/env python3
"""
The second hostile-input pass: the pydantic configuration, odd clouds, outputs.

New cases beside tools/hostile_pass.py's (tools/hostile_harness.py holds
the machinery, inputs and checks they share: exit status, one line and no
traceback on stderr, no input changed or removed, no temporary left):
parameter files and
``--set`` values and the nodes' ROS parameters of the configuration
(retired names refused naming what replaced them, ``auto``, out of range,
wrong types), clouds with NaN, inf, huge, duplicate or no points, files
that are truncated or lie about their size, and outputs that exist, are
devices or lie on a read-only file system.  Each case states the clean
behaviour: the exit status and a word the one-line message must hold.
Run from the repository: ``.venv/bin/python tools/hostile_round2.py``
(``--json FILE`` writes the outcomes; about 8 minutes on 2 cores).
"""

import argparse
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import hostile_harness as hp  # noqa: E402

A = ["align", "s.npz", "t.npz", "--voxel-size", "1"]
N = hp.PY + ["-m", "lie_registration.ros.registration_node"]
Q = hp.PY + ["-m", "lie_registration.ros.disparity_node"]
RO = "/sys/lie_registration_hostile"        # a read-only file system


def params(name, body):
    """Write a parameter file with ``body`` under /**: ros__parameters:."""
    text = "/**:\n  ros__parameters:\n" + "".join(
        f"    {line}\n" for line in body.splitlines())
    return hp.write(name, text)


def unchanged(name, content):
    """Return a check that ``name`` still holds ``content``."""
    def check(rc, out, err):
        now = (hp.D / name).read_bytes()
        return [] if now == content else [f"{name} was changed"]
    return check


def configuration():
    """--set and --params-file of the pydantic configuration (align, bag)."""
    for name, value, rc, needs in [
        ("outer.max_iterations", "20", 1, "OUTER_ITERATIONS"),
        ("correspondence.kiss_voxel_size", "1", 1, "no longer a parameter"),
        ("covariance.sigma_range", "0.1", 1, "covariance.sigma"),
        ("features.voxel_size", "1", 1, "preprocess.voxel_size"),
        ("estimation.noise_bound", "1", 1, "estimation.robust"),
        ("preprocess.voxel_size", "auto", 0, ""),
        ("preprocess.voxel_size", "AUTO", 0, ""),
        ("preprocess.voxel_size", "0", 1, "auto (formerly 0)"),
        ("outer.threads", "auto", 0, ""),
        ("outer.threads", "1.5", 1, "integer"),
        ("outer.threads", "true", 1, "integer"),
        ("outer.threads", "0", 1, "out of range"),
        ("covariance.sigma", "-0.1", 1, "out of range"),
        ("covariance.sigma", ".nan", 1, "finite"),
        ("covariance.sigma", "'0.05 m'", 1, "covariance.sigma"),
        ("covariance.model", "bogus", 1, "one of"),
        ("estimation.robust", "1", 1, "true or false"),
        ("covariance.origin", "[1, 2]", 1, "3 values"),
        ("covariance.origin", "[1, 2, .inf]", 1, "finite"),
        ("preprocess.max_range", "1e8", 0, ""),
        ("nosuch.thing", "1", 1, "unknown parameter"),
        ("node.slop", "0.1", 1, "node.slop"),
    ]:
        hp.case("params", f"align --set {name}={value}",
                A + ["--set", f"{name}={value}"], rc, needs)
    params("retired.yaml", "outer:\n  max_iterations: 20")
    hp.case("params", "align --params-file with a retired name",
            A + ["--params-file", "retired.yaml"], 1, "OUTER_ITERATIONS")
    params("nodeblock.yaml", "node:\n  slop: 0.1\npreprocess:\n"
           "  voxel_size: auto")
    hp.case("params", "align --params-file with node.* (the node's file)",
            A + ["--params-file", "nodeblock.yaml"], 0)
    hp.write("dupkey.yaml", "/**:\n  ros__parameters:\n    covariance:\n"
             "      sigma: 0.05\n      sigma: 5.0\n")
    hp.case("params", "align --params-file with a key given twice",
            A + ["--params-file", "dupkey.yaml"], 1, "sigma")
    hp.write("scalar.yaml", "just a string\n")
    hp.case("params", "align --params-file holding a scalar",
            A + ["--params-file", "scalar.yaml"], 1, "scalar.yaml")
    params("listval.yaml", "covariance:\n  sigma: [1, 2]")
    hp.case("params", "align --params-file: a list for a number",
            A + ["--params-file", "listval.yaml"], 1, "covariance.sigma")
    hp.case("params", "align --params-file /dev/zero (endless)",
            A + ["--params-file", "/dev/zero"], 1, "/dev/zero", timeout=60)
    B = ["bag", "bag", "-o", "ob"]
    for name, value, needs in [
        ("node.reliable", "true", "qos_overrides"),
        ("node.mode", "bogus", "one of"),
        ("node.slop", "-1", "out of range"),
        ("node.sensor_to_base", "[0, 0, 0, 0, 0, 0, 2]", "norm"),
        ("node.queue_size", "0", "out of range"),
        ("correspondence.initial_threshold", "3", "no longer a parameter"),
    ]:
        hp.case("params", f"bag --set {name}={value}",
                B + ["--set", f"{name}={value}"], 1, needs)
    hp.case("params", "batch --set outer.rotation_tolerance=1e-3",
            ["batch", "pairs.csv", "-o", "bp", "--set",
             "outer.rotation_tolerance=1e-3"], 1, "ROTATION_TOLERANCE")


def nodes():
    """The nodes' ROS parameters of the new configuration: exit 2."""
    params("retired.yaml", "outer:\n  max_iterations: 20")
    hp.write("dupkey.yaml", "/**:\n  ros__parameters:\n    covariance:\n"
             "      sigma: 0.05\n      sigma: 5.0\n")
    for name, value, needs in [
        ("outer.max_iterations", "5", "OUTER_ITERATIONS"),
        ("node.reliable", "true", "qos_overrides"),
        ("preprocess.voxel_size", "0.0", "auto (formerly 0)"),
        ("preprocess.voxel_size", "bogus", "preprocess.voxel_size"),
        ("outer.threads", "1.5", "outer.threads"),
        ("covariance.sigma", "nan", "covariance.sigma"),
        ("node.sensor_to_base", "[0.,0.,0.,0.,0.,0.,2.]", "norm"),
        ("correspondence.method", "bogus", "one of"),
        ("node.queue_size", "0", "node.queue_size"),
    ]:
        hp.case("nodes", f"registration_node -p {name}:={value}",
                ["--ros-args", "-p", f"{name}:={value}"], 2, needs,
                timeout=90, base=N)
    hp.case("nodes", "registration_node --params-file with a retired name",
            ["--ros-args", "--params-file", str(hp.D / "retired.yaml")], 2,
            "OUTER_ITERATIONS", timeout=90, base=N)
    hp.case("nodes", "registration_node --params-file: key given twice",
            ["--ros-args", "--params-file", str(hp.D / "dupkey.yaml")], 2,
            "sigma", timeout=90, base=N)
    hp.case("nodes", "disparity_node -p stride:=0",
            ["--ros-args", "-p", "stride:=0"], 2, "stride", timeout=90,
            base=Q)


def clouds():
    """Clouds with NaN, inf, huge, duplicate or no points; lying files."""
    import numpy as np
    from lie_registration.clouds.files import read_cloud
    src = read_cloud(hp.D / "s.npz")
    pts = src.points.copy()
    nan = pts.copy()
    nan[::10] = np.nan
    np.savez(hp.D / "nan10.npz", x=nan[:, 0], y=nan[:, 1], z=nan[:, 2])
    hp.case("clouds", "10 % NaN rows: dropped, counted, registered",
            ["align", "nan10.npz", "t.npz", "--voxel-size", "1"], 0,
            "dropped 131 points with NaN/Inf")
    np.savez(hp.D / "allnan.npz", x=np.full(50, np.nan),
             y=np.full(50, np.nan), z=np.full(50, np.nan))
    hp.case("clouds", "an all-NaN cloud", ["align", "allnan.npz", "t.npz"],
            1, "finite")
    inf = pts.copy()
    inf[5] = np.inf
    np.savez(hp.D / "inf.npz", x=inf[:, 0], y=inf[:, 1], z=inf[:, 2])
    hp.case("clouds", "one inf point", ["align", "inf.npz", "t.npz",
                                        "--voxel-size", "1"], 0,
            "dropped 1 points with NaN/Inf")
    np.savez(hp.D / "huge.npz", x=pts[:, 0] * 1e300, y=pts[:, 1] * 1e300,
             z=pts[:, 2] * 1e300)
    hp.case("clouds", "coordinates of 1e300 m", ["align", "huge.npz",
                                                 "t.npz"], 1, "huge.npz")
    same = np.tile(pts[:1], (500, 1))
    np.savez(hp.D / "same.npz", x=same[:, 0], y=same[:, 1], z=same[:, 2])
    hp.case("clouds", "500 copies of one point", ["align", "same.npz",
                                                  "t.npz"], "fail")
    twice = np.vstack([pts, pts])
    np.savez(hp.D / "twice.npz", x=twice[:, 0], y=twice[:, 1],
             z=twice[:, 2])
    hp.case("clouds", "every point twice: still registers",
            ["align", "twice.npz", "t.npz", "--voxel-size", "1"], 0)
    np.savez(hp.D / "zero.npz", x=np.zeros(0), y=np.zeros(0), z=np.zeros(0))
    hp.case("clouds", "a cloud of no points", ["align", "zero.npz", "t.npz"],
            1, "zero.npz")
    np.savez(hp.D / "ragged.npz", x=np.zeros(10), y=np.zeros(9),
             z=np.zeros(10))
    hp.case("clouds", "NPZ columns of unequal length",
            ["align", "ragged.npz", "t.npz"], 1, "ragged.npz")
    raw = (hp.D / "s.npz").read_bytes()
    hp.write("cutzip.npz", raw[:len(raw) // 2])
    hp.case("clouds", "NPZ cut in half", ["align", "cutzip.npz", "t.npz"], 1,
            "cutzip.npz")
    hp.write("fake.npz", b"PK\x03\x04" + b"\x00" * 100)
    hp.case("clouds", "NPZ that is a zip header only",
            ["align", "fake.npz", "t.npz"], 1, "fake.npz")
    ply = (hp.D / "s.ply").read_bytes()
    hp.write("lie.ply", ply.replace(b"element vertex ",
                                    b"element vertex 2147483647\ncomment ",
                                    1))
    hp.case("clouds", "PLY claims 2^31 points (24 KB body)",
            ["align", "lie.ply", "t.ply"], 1, "lie.ply", timeout=60)
    pcd = (hp.D / "s.pcd").read_bytes()
    n = len(src.points)
    hp.write("lie.pcd", pcd.replace(f"POINTS {n}".encode(),
                                    f"POINTS {n * 1000}".encode(), 1)
             .replace(f"WIDTH {n}".encode(), f"WIDTH {n * 1000}".encode(),
                      1))
    hp.case("clouds", "PCD claims 1000x its points",
            ["align", "lie.pcd", "t.pcd"], 1, "lie.pcd", timeout=60)
    hp.write("short.pcd", b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 "
             b"4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 5\nHEIGHT 1\nPOINTS 5\n"
             b"DATA ascii\n1 2 3\n4 5 6\n")
    hp.case("clouds", "ASCII PCD with 2 of 5 rows",
            ["align", "short.pcd", "t.pcd"], 1, "short.pcd")
    hp.write("inf.csv", "x,y,z\n" + "".join(
        f"{x!r},{y!r},{'inf' if i == 3 else repr(z)}\n"
        for i, (x, y, z) in enumerate(pts.tolist())))
    hp.case("clouds", "CSV with an inf cell: dropped, counted",
            ["align", "inf.csv", "t.npz", "--voxel-size", "1"], 0,
            "dropped 1 points with NaN/Inf")
    hp.case("clouds", "index pairs between clouds of unequal size",
            ["align", "s.npz", "twice.npz", "--correspondences", "index"], 1,
            "index")
    hp.case("clouds", "a cloud path that is /dev/null",
            ["align", "/dev/null", "t.npz"], 1, "/dev/null")


def outputs():
    """Existing, device and read-only outputs of every command."""
    precious = b"precious results\n"
    for name in ("r.json", "al.npz", "r.ply", "rr.json", "bagcsv.csv"):
        hp.write(name, precious)
    hp.case("outputs", "align --json an existing file",
            A + ["--json", "r.json"], 1, "r.json",
            check=unchanged("r.json", precious))
    hp.case("outputs", "align --aligned an existing file",
            A + ["--aligned", "al.npz"], 1, "al.npz",
            check=unchanged("al.npz", precious))
    hp.case("outputs", "align --json a directory, --overwrite",
            A + ["--json", "bags", "--overwrite"], 1, "bags")
    hp.case("outputs", "align --json /dev/full (a device), --overwrite",
            A + ["--json", "/dev/full", "--overwrite"], 1, "/dev/full")
    hp.case("outputs", "align --json on a read-only file system",
            A + ["--json", f"{RO}/r.json"], 1, RO)
    hp.case("outputs", "align --aligned on a read-only file system",
            A + ["--aligned", f"{RO}/a.ply"], 1, RO)
    R = ["reconstruct", "m.csv", "--intrinsics", "600", "320", "240"]
    hp.case("outputs", "reconstruct -o an existing file",
            R + ["-o", "r.ply"], 1, "r.ply",
            check=unchanged("r.ply", precious))
    hp.case("outputs", "reconstruct --json an existing file",
            R + ["-o", "new.ply", "--json", "rr.json"], 1, "rr.json",
            check=unchanged("rr.json", precious))
    hp.case("outputs", "reconstruct -o on a read-only file system",
            R + ["-o", f"{RO}/r.ply"], 1, RO)
    hp.case("outputs", "bag -o the existing bag of another name",
            ["bag", "bag", "-o", "bags/one"], 1, "bags/one")
    hp.case("outputs", "bag --csv an existing file",
            ["bag", "bag", "-o", "oc", "--csv", "bagcsv.csv"], 1,
            "bagcsv.csv", check=unchanged("bagcsv.csv", precious))
    hp.case("outputs", "bag -o on a read-only file system",
            ["bag", "bag", "-o", f"{RO}/out"], 1, RO)
    hp.case("outputs", "batch -o on a read-only file system",
            ["batch", "pairs.csv", "-o", f"{RO}/out"], 1, RO)
    hp.case("outputs", "demo --bag an existing file (no --overwrite)",
            ["demo", "--bag", "afile2", "--generate-only"], 1, "afile2",
            setup_fn=lambda: hp.write("afile2", precious),
            check=unchanged("afile2", precious))
    hp.case("outputs", "demo --bag on a read-only file system",
            ["demo", "--bag", f"{RO}/demo", "--generate-only"], 1, RO)


def inputs():
    """Reconstruct, bag and batch inputs that are odd or lie."""
    R = ["reconstruct", "--intrinsics", "600", "320", "240", "-o"]
    hp.write("minf.csv", "x1,y1,x2,y2\n" + "".join(
        f"{i},{i * 2},{i + 1},{'inf' if i == 4 else i}\n" for i in range(20)))
    hp.case("inputs", "reconstruct: an inf match",
            ["reconstruct", "minf.csv"] + R[1:] + ["q1.ply"], 1, "non-finite")
    hp.write("msame.csv", "x1,y1,x2,y2\n" + "10,20,30,40\n" * 30)
    hp.case("inputs", "reconstruct: 30 copies of one match",
            ["reconstruct", "msame.csv"] + R[1:] + ["q2.ply"], 1,
            "only 1 distinct")
    good = (hp.D / "m.csv").read_text().splitlines()
    hp.write("mtwice.csv", "\n".join(good + good[1:]) + "\n")
    hp.case("inputs", "reconstruct: every match twice (F's variance halved)",
            ["reconstruct", "mtwice.csv"] + R[1:] + ["q5.ply"], 0,
            "40 of 80 matches repeat an earlier")
    hp.case("inputs", "reconstruct: negative focal length",
            ["reconstruct", "m.csv", "--intrinsics", "-600", "320", "240",
             "-o", "q3.ply"], 1, "fx, fy > 0")
    hp.case("inputs", "reconstruct: NaN principal point",
            ["reconstruct", "m.csv", "--intrinsics", "600", "nan", "240",
             "-o", "q4.ply"], 1, "intrinsics")
    db3 = next((hp.D / "bag").glob("*.db3"))
    cut = hp.D / "cutbag"
    shutil.copytree(hp.D / "bag", cut)
    data = db3.read_bytes()
    (cut / db3.name).write_bytes(data[:len(data) // 2])
    hp.case("inputs", "bag: storage file cut in half",
            ["bag", "cutbag", "-o", "ocut"], 1, "cutbag")
    hp.write("bagrow.csv", "bag\nnowhere_bag\n")
    hp.case("inputs", "batch: a bag row naming a missing bag",
            ["batch", "bagrow.csv", "-o", "bq", "--workers", "0"], "fail")
    hp.write("missing.csv", "source,target\nnope.npz,t.npz\ns.npz,t.npz\n")
    hp.case("inputs", "batch: one missing cloud among good rows",
            ["batch", "missing.csv", "-o", "bm", "--workers", "0"], 3,
            check=lambda rc, o, e: [] if "nope.npz" in (
                hp.D / "bm" / "results.csv").read_text() else
            ["row lacks the missing file"])


def main():
    """Run every new case; print one line each and the counts."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--json", help="write the cases and outcomes here")
    parser.add_argument("--only", help="run one group (params, nodes, "
                        "clouds, outputs, inputs)")
    args = parser.parse_args()
    hp.setup()
    groups = {"params": configuration, "nodes": nodes, "clouds": clouds,
              "outputs": outputs, "inputs": inputs}
    for name, run in groups.items():
        if args.only in (None, name):
            run()
    hp.finish(args.json)


if __name__ == "__main__":
    main()
