#!/usr/bin/env python3
"""
Soak: registration_node fed 100k-point pairs at 10 Hz for ten minutes.

Memory must stay flat.  The node runs as a process of its own (default
parameters: pair mode, best-effort QoS, worker queue 2, pairing queues
bounded by ``node.queue_megabytes``); the driver (this process, through
benchmarks/node_driver.py's Harness) first sends a burst of ``--burst``
pairs as fast as DDS takes them (a burst is what would fill unbounded
queues and leave the memory high), then pairs at 10 Hz for ``--minutes``.
Every ``--sample`` seconds it reads the node's RSS from
/proc/<pid>/status; the steady /diagnostics status gives the node's
counters.

Flat means: the largest RSS of the last fifth of the run is at most 5 %
above the largest of the first two minutes after the burst, and the
least-squares slope over the second half is below 1 MB/min (a leak of
1.7 kB a pair shows as 1 MB/min at 10 Hz).  Also plots RSS against time.
Run through tools/ros_env.sh.
"""

import sys
import tempfile
import time

import numpy as np

import harness
from node_driver import Harness, Pairs, SIZES, start_process, stop_process


def rss_mb(pid: int) -> float:
    """Return the resident set size of a process in MB."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for {pid}")


def main() -> int:
    """Run the soak; print and store the results."""
    parser = harness.arguments(__doc__.splitlines()[1])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--burst", type=int, default=200)
    parser.add_argument("--rate", type=float, default=10.0)
    parser.add_argument("--sample", type=float, default=5.0)
    parser.add_argument("--size", choices=sorted(SIZES), default="100k")
    parser.add_argument("--frames", type=int, default=6)
    args = parser.parse_args()
    if args.quick:
        args.minutes, args.burst, args.sample = 0.5, 20, 2.0
    pairs = Pairs(*SIZES[args.size], args.frames)
    log = tempfile.NamedTemporaryFile("w+", prefix="soak_node_",
                                      suffix=".log", delete=False)
    node = start_process(["-m", "lie_registration.ros.registration_node"],
                         log)
    driver = Harness()
    samples, diag = [], []
    try:
        driver.listen("/registration_node", ("transform",), True)
        if not driver.wait_matched(60):
            raise SystemExit("the node never subscribed")
        time.sleep(3.0)                     # the worker's warm-up
        t0 = time.monotonic()

        def sample(phase):
            samples.append({"t": time.monotonic() - t0, "phase": phase,
                            "rss_mb": rss_mb(node.pid),
                            "outputs": len(driver.done)})

        sample("start")
        stamp = 1_000 * 10 ** 9
        for k in range(args.burst):         # as fast as publish() goes
            driver.publish(pairs, k, stamp)
            stamp += 10 ** 8
        time.sleep(5.0)
        sample("after burst")
        end = time.monotonic() + 60.0 * args.minutes
        next_pub = next_sample = time.monotonic()
        k = args.burst
        sent = args.burst
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= next_pub:
                driver.publish(pairs, k, stamp)
                k, sent, stamp = k + 1, sent + 1, stamp + 10 ** 8
                next_pub += 1.0 / args.rate
            if now >= next_sample:
                sample("10 Hz")
                next_sample += args.sample
            time.sleep(max(0.0, min(next_pub, next_sample)
                           - time.monotonic()))
        time.sleep(3.0)
        sample("end")
        with driver.cond:
            diag = [d for d in driver.diag if "clouds_waiting" in d]
    finally:
        driver.close()
        code = stop_process(node)
    t = np.array([s["t"] for s in samples])
    rss = np.array([s["rss_mb"] for s in samples])
    steady = t >= t[1]
    half = t >= (t[1] + t[-1]) / 2
    slope = float(np.polyfit(t[half] / 60.0, rss[half], 1)[0])
    last_fifth = rss[t >= t[-1] - (t[-1] - t[1]) / 5]
    after_burst = float(rss[1])
    early = float(rss[(t >= t[1]) & (t <= t[1] + 120.0)].max())
    counters = diag[-1] if diag else {}
    result = {
        "size": args.size, "points": pairs.points[0],
        "cloud_mb": pairs.bytes / 1e6, "minutes": args.minutes,
        "burst": args.burst, "rate_hz": args.rate, "pairs_sent": sent,
        "outputs": len(driver.done), "node_exit": code,
        "rss_start_mb": float(rss[0]), "rss_after_burst_mb": after_burst,
        "rss_peak_mb": float(rss[steady].max()),
        "rss_end_mb": float(rss[-1]),
        "rss_last_fifth_max_mb": float(last_fifth.max()),
        "slope_mb_per_min_second_half": slope,
        "rss_first_2_min_max_mb": early,
        "flat": bool(last_fifth.max() <= 1.05 * early and abs(slope) < 1.0),
        "node_counters": counters, "samples": samples,
    }
    plt = harness.pyplot()
    if plt is not None:
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.plot(t / 60.0, rss, ".-")
        ax.set_xlabel("minutes")
        ax.set_ylabel("node RSS (MB)")
        ax.set_title(f"registration_node, {args.size} pairs: burst of "
                     f"{args.burst}, then {args.rate:g} Hz")
        result["figure"] = harness.save_figure(fig, "bench_soak", args,
                                               dpi=100)
    cells = [{"what": "pairs sent", "value": sent},
             {"what": "outputs", "value": len(driver.done)}]
    cells += [{"what": key, "value": f"{result[key]:.1f}"} for key in (
        "rss_start_mb", "rss_after_burst_mb", "rss_first_2_min_max_mb",
        "rss_peak_mb", "rss_end_mb")]
    cells += [{"what": "slope_mb_per_min_second_half",
               "value": f"{slope:.2f}"},
              {"what": "flat", "value": result["flat"]}]
    cells += [{"what": f"node: {key}", "value": counters.get(key)}
              for key in ("pairs_registered", "pairs_failed",
                          "clouds_unpaired_dropped",
                          "clouds_dropped_for_memory",
                          "pairs_dropped_by_worker")]
    text = (f"registration_node fed {args.size}-point pairs: a burst of "
            f"{args.burst}, then {args.rate:g} Hz for {args.minutes:g} "
            f"min; RSS sampled every {args.sample:g} s.\n\n"
            + harness.markdown_table(cells, ["what", "value"]))
    harness.report("bench_soak", args, result, text,
                   heading="Soak: memory under a steady stream",
                   docs="node.md")
    return 0 if result["flat"] else 1


if __name__ == "__main__":
    sys.exit(main())
