#!/usr/bin/env python3
"""
A hostile-input pass over every command and the two nodes.

Runs about 65 bad inputs (files that lie about their size, outputs that
are inputs, options out of range, nodes started with bad parameters, a
malformed cloud through DDS) as a careful user with bad data would, each
in a process of its own under tools/ros_env.sh, and checks what a user
would: the exit status, one line and no traceback on stderr, no input
changed or removed, no temporary left.  Prints one line per case and the
counts; ``--json FILE`` writes them.  Run from the repository:
``.venv/bin/python tools/hostile_pass.py`` (about 10 minutes on 2 cores).
"""

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hostile_harness import (case, D, finish, NODE_SCRIPT, PY,  # noqa: E402
                             setup, write, WT)


def corrupt_bag():
    """Copy the small bag with its second cloud's CDR cut short."""
    from rosbags.rosbag2 import Writer
    sys.path.insert(0, str(WT))
    from lie_registration.rosmsg import bags
    store = bags.typestore()
    reader = bags.open_reader(D / "bag")
    msgs = list(bags.iter_raw(reader, ["/source/points", "/target/points"]))
    reader.close()
    with Writer(D / "corrupt_bag", version=9) as w:
        conns = {}
        for conn, stamp, data in msgs:
            if conn.topic not in conns:
                conns[conn.topic] = w.add_connection(
                    conn.topic, conn.msgtype, typestore=store)
            if conn.topic == "/target/points" and stamp == msgs[1][1]:
                data = data[:len(data) // 3]
            w.write(conns[conn.topic], stamp, data)


def main():
    """Run every case; print one line each and the counts."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--json", help="write the cases and outcomes here")
    args = parser.parse_args()
    setup()
    ply = (D / "s.ply").read_bytes()
    pcd = (D / "s.pcd").read_bytes()
    A = ["align"]
    # -- align: files ------------------------------------------------------
    (D / "dir.pcd").mkdir()
    case("align", "directory as a cloud", A + ["dir.pcd", "t.npz"], 1,
         "is a directory")
    case("align", "unknown extension", A + ["s.xyz", "t.npz"], 1,
         "unknown cloud file type")
    write("empty.ply", b"")
    case("align", "empty PLY", A + ["empty.ply", "t.ply"], 1, "empty file")
    write("magic.ply", b"plx\nformat ascii 1.0\nend_header\n")
    case("align", "PLY with a wrong magic line", A + ["magic.ply", "t.ply"],
         1, "not a complete PLY")
    write("hdr.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex "
          b"10\nproperty float x\nproperty float y\nproperty float z\n"
          b"end_header\n")
    case("align", "PLY header only, claims 10 points",
         A + ["hdr.ply", "t.ply"], 1, "early end-of-file")
    write("nox.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty "
          b"float y\nproperty float z\nend_header\n1 2\n")
    case("align", "PLY without an x property", A + ["nox.ply", "t.ply"], 1,
         "missing columns")
    write("be.ply", ply.replace(b"binary_little_endian", b"binary_big_endian"))
    case("align", "PLY declared big-endian (body little): garbage values",
         A + ["be.ply", "t.ply", "--voxel-size", "1"], "fail")
    write("trail.ply", ply + b"\x00" * 1000)
    case("align", "PLY with trailing bytes after the body",
         A + ["trail.ply", "t.ply", "--voxel-size", "1"], 0)
    write("cut.ply", ply[:len(ply) - 7])
    case("align", "PLY cut by 7 bytes", A + ["cut.ply", "t.ply"], 1,
         "early end-of-file")
    write("neg.ply", ply.replace(b"element vertex ", b"element vertex -", 1))
    case("align", "PLY with a negative count", A + ["neg.ply", "t.ply"], 1)
    write("kind.pcd", pcd.replace(b"DATA binary", b"DATA foo"))
    case("align", "PCD with an unknown DATA kind", A + ["kind.pcd", "t.pcd"],
         1, "DATA")
    write("sizes.pcd", pcd.replace(b"SIZE 8 8 8", b"SIZE 8 8", 1))
    case("align", "PCD with SIZE shorter than FIELDS",
         A + ["sizes.pcd", "t.pcd"], 1, "inconsistent PCD header")
    write("nodata.pcd", pcd.split(b"DATA")[0])
    case("align", "PCD without a DATA line", A + ["nodata.pcd", "t.pcd"], 1,
         "no DATA line")
    write("hdr.csv", "x,y,z\n")
    case("align", "CSV with a header and no rows", A + ["hdr.csv", "t.npz"],
         1)
    write("word.csv", "x,y,z\n1,2,3\n4,five,6\n")
    case("align", "CSV with a word in a number column",
         A + ["word.csv", "t.npz"], 1, "word.csv")
    write("neg.csv", "x,y,z,cxx,cxy,cxz,cyy,cyz,czz\n" +
          "".join(f"{i},{i % 7},{i % 3},-1,0,0,1,0,1\n" for i in range(20)))
    case("align", "CSV covariances not PSD", A + ["neg.csv", "t.npz"], 1,
         "neg.csv")
    import numpy as np
    np.savez(D / "obj.npz", x=np.array(["a", "b", "c"]), y=np.zeros(3),
             z=np.zeros(3))
    case("align", "NPZ with a string column", A + ["obj.npz", "t.npz"], 1)
    np.savez(D / "noz.npz", x=np.zeros(3), y=np.zeros(3))
    case("align", "NPZ without z", A + ["noz.npz", "t.npz"], 1,
         "missing columns")
    case("align", "a one-point cloud", A + ["one.npz", "t.npz"], 1)
    case("align", "source and target the same file (kiss-icp)",
         A + ["s.npz", "s.npz", "--voxel-size", "1"], 0)
    # -- align: options and outputs --------------------------------------
    case("align", "--json into a missing directory",
         A + ["s.npz", "t.npz", "--json", "nowhere/r.json"], 1,
         "does not exist")
    case("align", "--aligned .bin (read-only type)",
         A + ["s.npz", "t.npz", "--aligned", "out.bin"], 1, "read only")
    write("bin.json", b"\x89\xff\x00binary")
    case("align", "--initial a binary file",
         A + ["s.npz", "t.npz", "--initial", "bin.json"], 1, "--initial")
    write("nan.json", json.dumps({"matrix": [[float("nan")] * 4] * 4}))
    case("align", "--initial JSON with NaN matrix",
         A + ["s.npz", "t.npz", "--initial", "nan.json"], 1, "--initial")
    case("align", "--set voxel_size=inf",
         A + ["s.npz", "t.npz", "--set", "preprocess.voxel_size=.inf"], 1,
         "voxel_size")
    case("align", "--params-file a directory",
         A + ["s.npz", "t.npz", "--params-file", "dir.pcd"], 1,
         "cannot read")
    case("align", "--min-range above --max-range",
         A + ["s.npz", "t.npz", "--min-range", "50", "--max-range", "10"], 1,
         "min_range")
    (D / "link.json").symlink_to(D / "t.npz")
    case("align", "--json a symlink to the target",
         A + ["s.npz", "t.npz", "--json", "link.json", "--overwrite"], 1,
         "input")
    os.link(D / "s.npz", D / "hard.npz")
    case("align", "--aligned a hard link to the source",
         A + ["s.npz", "t.npz", "--aligned", "hard.npz", "--overwrite"], 1,
         "input")
    case("align", "--json x.json --aligned x.params.yaml (not a cloud type)",
         A + ["s.npz", "t.npz", "--json", "x.json", "--aligned",
              "x.params.yaml"], 1, "unknown cloud file type")
    case("align", "--json x.ply --aligned x.ply",
         A + ["s.npz", "t.npz", "--json", "x.ply", "--aligned", "x.ply"], 1,
         "twice")
    # -- bag ---------------------------------------------------------------
    B = ["bag"]
    case("bag", "output = input", B + ["bag", "-o", "bag", "--overwrite"], 1,
         "input")
    case("bag", "output inside the input bag",
         B + ["bag", "-o", "bag/out", "--overwrite"], 1, "inside the input")
    write("afile", "precious")
    case("bag", "output an existing file, --overwrite",
         B + ["bag", "-o", "afile", "--overwrite"], 1, "not replaced")
    db3 = next((D / "bag").glob("*.db3")).name
    case("bag", "--csv the input's storage file",
         B + ["bag", "-o", "o1", "--csv", f"bag/{db3}", "--overwrite"], 1,
         "input")
    write("p.yaml", "outer:\n  max_iterations: 20\n")
    case("bag", "--csv = --params-file",
         B + ["bag", "-o", "o2", "--csv", "p.yaml", "--params-file",
              "p.yaml", "--overwrite"], 1, "input")
    case("bag", "--topic that is not in the bag",
         B + ["bag", "-o", "o3", "--mode", "sequential", "--topic", "/nope"],
         1, "/nope")
    (D / "junkbag").mkdir()
    write("junkbag/metadata.yaml", "rosbag2_bagfile_information: [oops")
    case("bag", "metadata.yaml that is not YAML",
         B + ["junkbag", "-o", "o4"], 1, "junkbag")
    case("bag", "--storage bogus (usage)", B + ["bag", "-o", "o5",
                                                "--storage", "bogus"], 2,
         usage=True)
    # -- batch -------------------------------------------------------------
    C = ["batch"]
    write("empty.csv", "")
    case("batch", "empty manifest", C + ["empty.csv", "-o", "b1"], 1,
         "empty manifest")
    write("latin.csv", b"source,target\n\xe9t\xe9.npz,t.npz\n")
    case("batch", "non-UTF-8 manifest", C + ["latin.csv", "-o", "b2"], 1,
         "UTF-8")
    write("dirrow.csv", "source,target\ndir.pcd,t.npz\n")
    case("batch", "a row naming a directory as a cloud",
         C + ["dirrow.csv", "-o", "b3", "--workers", "0"], 3,
         check=lambda rc, o, e: [] if "is a directory" in (
             D / "b3" / "results.csv").read_text() else ["row lacks reason"])
    case("batch", "-o the manifest itself",
         C + ["pairs.csv", "-o", "pairs.csv"], 1)
    case("batch", "-o inside the scanned bag directory",
         C + ["bags", "-o", "bags/out", "--overwrite"], 1, "input")
    case("batch", "--workers -1", C + ["pairs.csv", "-o", "b4", "--workers",
                                       "-1"], 1, "--workers")
    write("naninit.csv", "source,target,initial\ns.npz,t.npz," +
          " ".join(["nan"] * 16) + "\n")
    case("batch", "a 16-number initial cell of NaN",
         C + ["naninit.csv", "-o", "b5", "--workers", "0"], 3,
         check=lambda rc, o, e: [] if "not a finite number" in (
             D / "b5" / "results.csv").read_text() else ["row lacks reason"])
    case("batch", "-o an existing file", C + ["pairs.csv", "-o", "afile",
                                              "--overwrite"], 1, "afile")
    # -- reconstruct ---------------------------------------------------------
    R = ["reconstruct"]
    write("mnan.csv", "x1,y1,x2,y2\n" + "1,2,3,4\n" * 9 + "nan,2,3,4\n")
    case("reconstruct", "a NaN match", R + ["mnan.csv", "--intrinsics",
                                            "600", "320", "240", "-o",
                                            "r1.ply"], 1, "non-finite")
    write("m7.csv", "x1,y1,x2,y2\n" + "1,2,3,4\n" * 7)
    case("reconstruct", "7 matches", R + ["m7.csv", "--intrinsics", "600",
                                          "320", "240", "-o", "r2.ply"], 1,
         "at least 8")
    case("reconstruct", "zero focal length",
         R + ["m.csv", "--intrinsics", "0", "320", "240", "-o", "r3.ply"], 1)
    write("cam8.yaml", "camera_matrix:\n  data: [600, 0, 320, 0, 600, 240, "
          "0, 0]\n")
    case("reconstruct", "camera_info with 8 numbers",
         R + ["m.csv", "--intrinsics", "cam8.yaml", "-o", "r4.ply"], 1,
         "expects 3")
    case("reconstruct", "--json = -o",
         R + ["m.csv", "--intrinsics", "600", "320", "240", "-o", "r5.ply",
              "--json", "r5.ply"], 1, "twice")
    case("reconstruct", "-o .txt", R + ["m.csv", "--intrinsics", "600",
                                        "320", "240", "-o", "r6.txt"], 1,
         "unknown cloud file type")
    # -- demo ------------------------------------------------------------------
    case("demo", "--rate 0", ["demo", "--rate", "0"], 1, "--rate")
    case("demo", "--generate-only without --bag", ["demo",
                                                   "--generate-only"], 1,
         "--bag")
    (D / "emptydir").mkdir()
    case("demo", "--bag an empty directory", ["demo", "--bag", "emptydir",
                                              "--generate-only"], 1,
         "emptydir")
    case("demo", "--bag the existing bag, --overwrite (a bag: replaced)",
         ["demo", "--bag", "bags/one", "--generate-only", "--overwrite"], 0,
         setup_fn=lambda: None, replaces="bags/one/",
         check=lambda rc, o, e: [] if (D / "bags" / "one" /
                                       "metadata.yaml").exists() else
         ["bag gone"])
    # -- nodes -----------------------------------------------------------------
    N = PY + ["-m", "lie_registration.ros.registration_node"]
    Q = PY + ["-m", "lie_registration.ros.disparity_node"]
    case("nodes", "registration_node -p node.mode:=bogus",
         ["--ros-args", "-p", "node.mode:=bogus"], "fail", timeout=60,
         base=N)
    case("nodes", "registration_node -p preprocess.voxel_size:=-1.0",
         ["--ros-args", "-p", "preprocess.voxel_size:=-1.0"], "fail",
         timeout=60, base=N)
    case("nodes", "registration_node -p node.slop:=abc",
         ["--ros-args", "-p", "node.slop:=abc"], "fail", timeout=60, base=N)
    case("nodes", "registration_node --params-file non-UTF-8",
         ["--ros-args", "--params-file", str(D / "latin.csv")], "fail",
         timeout=60, base=N)
    case("nodes", "disparity_node -p stride:=abc",
         ["--ros-args", "-p", "stride:=abc"], "fail", timeout=60, base=Q)
    case("nodes", "disparity_node -p sigma_px:=-1.0",
         ["--ros-args", "-p", "sigma_px:=-1.0"], "fail", timeout=60, base=Q)
    case("nodes", "bag_replay a missing bag", ["nowhere"], "fail",
         timeout=60, base=PY + ["-m", "lie_registration.ros.replay"])
    case("nodes", "registration_node via DDS: a malformed cloud, then a "
         "good pair", [str(D / "badmsg_bag")], 0, timeout=200,
         base=PY + [str(NODE_SCRIPT)])
    case("nodes", "bag_replay of a bag with a corrupt message",
         [str(D / "corrupt_bag"), "--wait-for-all-acked", "1"], "any",
         timeout=90, base=PY + ["-m", "lie_registration.ros.replay"],
         setup_fn=corrupt_bag)
    finish(args.json)


if __name__ == "__main__":
    main()
