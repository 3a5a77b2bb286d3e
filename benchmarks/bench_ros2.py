"""What ``--ros2`` costs the daemon: CPU (% of one core) and drops at 75 Hz, with and
without ``--ros2`` in the same run, alternating.

Per repeat, loopback only (no scouting): this process runs the LMS2xx emulator (pty) at
500 kBd, 180/1 (75 scans/s); ``scanlines run --port <emulator> --rerun off --listen
<free port>`` runs with or without ``--ros2``; a subscriber process (a Zenoh client)
takes every sample the daemon puts (native lines, scan and status, and with ``--ros2``
the LaserScan and MarkerArray keys), so Zenoh really sends them. Once the daemon streams
on the compiled WSAC kernel, its CPU is sampled once a second with psutil for
``--duration`` s. Drops: the daemon's own counters (scans dropped or missed, per-sink
drops, from its status and delivery lines) and gaps in the rmw_zenoh sequence numbers
the subscriber sees.

    nice .venv/bin/python benchmarks/bench_ros2.py                  # 3 pairs x 20 s
    .venv/bin/python benchmarks/bench_ros2.py --repeats 1 --duration 5

Bar (issue 11): --ros2 adds at most 3 % of one core (median) and no drops.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _daemon import (  # benchmarks/_daemon.py: this script's directory is on sys.path
    DELIVERY,
    STATUS,
    free_port,
    stop_daemon,
    wait_compiled,
)

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

#: Counts samples per key and, for rmw_zenoh keys, sequence-number gaps per key.
SUBSCRIBER = r"""
import struct, sys, zenoh
from service.zenoh_config import client_config
counts, gaps, last = {}, {}, {}
def on(sample):
    key = str(sample.key_expr)
    counts[key] = counts.get(key, 0) + 1
    att = sample.attachment
    if "::msg::dds_::" in key and att is not None:
        seq = struct.unpack_from("<q", att.to_bytes())[0]
        if key in last and seq != last[key] + 1:
            gaps[key] = gaps.get(key, 0) + seq - last[key] - 1
        last[key] = seq
with zenoh.open(client_config(sys.argv[1:])) as s:
    sub = s.declare_subscriber("**", on)
    print("READY", flush=True)
    for line in sys.stdin:   # a line: print the counts so far
        print(repr((dict(counts), dict(gaps))), flush=True)
"""


def one_run(ros2: bool, seconds: float, label: str, variant: str) -> dict:
    """One daemon run; returns its per-second CPU samples (% of one core) and drop counts."""
    import ast

    import psutil

    from fixtures.emulator import DeviceSettings, Emulator

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tempfile.TemporaryFile("w+")  # noqa: SIM115 - lives as long as the daemon
    with Emulator(DeviceSettings(mode_switch_delay=0.01, boot_delay=0.05)) as emu:
        args = [sys.executable, "-m", "service.cli", "run", "--port", emu.path, "--baud",
                "500000", "--variant", variant, "--rerun", "off", "--listen", endpoint,
                "--status-interval", "1", *(["--ros2"] if ros2 else [])]
        daemon = subprocess.Popen(args, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                                  text=True, start_new_session=True)
        sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint], cwd=REPO,
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            sub.stdout.readline()  # READY

            def log_text() -> str:
                log.seek(0)
                return log.read()

            wait_compiled(daemon, log_text)
            sub.stdin.write("\n")
            sub.stdin.flush()
            counts0, gaps0 = ast.literal_eval(sub.stdout.readline())
            status0 = STATUS.findall(log_text())[-1]
            proc = psutil.Process(daemon.pid)
            samples = []
            t0, w0 = proc.cpu_times(), time.monotonic()
            start_cpu, start_wall = t0.user + t0.system, w0
            for i in range(int(seconds)):
                time.sleep(max(0.0, start_wall + i + 1 - time.monotonic()))
                t1, w1 = proc.cpu_times(), time.monotonic()
                samples.append(((t1.user + t1.system) - (t0.user + t0.system)) / (w1 - w0) * 100)
                t0, w0 = t1, w1
                print(f"\r  {label}: {i + 1:3d}/{int(seconds)} s, CPU {samples[-1]:5.1f} % of a core",
                      end="", flush=True)
            total_cpu = (t0.user + t0.system - start_cpu) / (w0 - start_wall) * 100
            sub.stdin.write("\n")
            sub.stdin.flush()
            counts1, gaps1 = ast.literal_eval(sub.stdout.readline())
            time.sleep(1.2)  # one more status line after the window
            status1 = STATUS.findall(log_text())[-1]
        finally:
            stop_daemon(daemon)
            sub.stdin.close()
            sub.wait(10)
        text = log_text()
    print()
    window = {k: counts1.get(k, 0) - counts0.get(k, 0) for k in counts1}
    ros_gaps = {k: gaps1.get(k, 0) - gaps0.get(k, 0) for k in gaps1}
    delivery = {m[0]: {"delivered": int(m[1]), "failed": int(m[2]), "dropped": int(m[3])}
                for m in DELIVERY.findall(text)}
    lines_key = next((k for k in window if k.endswith("/lines") and "dds_" not in k), None)
    return {
        "ros2": ros2, "cpu_samples": samples, "cpu_pct": total_cpu,
        "rate_hz": window.get(lines_key, 0) / seconds if lines_key else 0.0,
        "pipeline_dropped": int(status1[1]) - int(status0[1]),
        "pipeline_missed": int(status1[2]) - int(status0[2]),
        "sink_dropped": sum(d["dropped"] for d in delivery.values()),
        "sink_failed": sum(d["failed"] for d in delivery.values()),
        "ros_samples": {k.split("/")[1]: v for k, v in window.items() if "dds_" in k},
        "ros_sequence_gaps": sum(ros_gaps.values()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per run (default: 20)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="pairs of runs, without then with --ros2 (default: 3)")
    ap.add_argument("--variant", default="180/1", help="variant at 500 kBd (default: 180/1, 75 Hz)")
    ap.add_argument("--json", action="store_true", help="print every run as JSON too")
    args = ap.parse_args()
    runs = []
    for i in range(args.repeats):
        for ros2 in (False, True):
            label = f"pair {i + 1}/{args.repeats} {'with' if ros2 else 'without'} --ros2"
            runs.append(one_run(ros2, args.duration, label, args.variant))
    print(f"\n--ros2 cost: 500 kBd {args.variant}, {args.repeats} pairs x {args.duration:g} s, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")
    head = (f"{'':>14} {'rate':>7} {'CPU median':>10} {'p90':>6} {'run means':>24} "
            f"{'dropped':>7} {'missed':>6} {'sink drops':>10} {'ROS gaps':>8}")
    print(head)
    print("-" * len(head))
    summary = {}
    for ros2 in (False, True):
        rs = [r for r in runs if r["ros2"] == ros2]
        cpu = np.concatenate([r["cpu_samples"] for r in rs])
        summary[ros2] = float(np.median(cpu))
        means = " ".join(f"{r['cpu_pct']:.1f}" for r in rs)
        print(f"{'with --ros2' if ros2 else 'without':>14} {np.mean([r['rate_hz'] for r in rs]):5.1f}Hz "
              f"{np.median(cpu):9.1f}% {np.percentile(cpu, 90):5.1f}% {means:>24} "
              f"{sum(r['pipeline_dropped'] for r in rs):7d} {sum(r['pipeline_missed'] for r in rs):6d} "
              f"{sum(r['sink_dropped'] for r in rs):10d} "
              f"{sum(r['ros_sequence_gaps'] for r in rs) if ros2 else '-':>8}")
    diff = summary[True] - summary[False]
    pair_diffs = [b["cpu_pct"] - a["cpu_pct"] for a, b in zip(runs[::2], runs[1::2], strict=True)]
    ros = [r for r in runs if r["ros2"]]
    print(f"difference (median of per-second samples): {diff:+.1f} % of one core; per pair: "
          + ", ".join(f"{d:+.1f}" for d in pair_diffs))
    print("ROS samples per run (LaserScan / MarkerArray keys): "
          + "; ".join(", ".join(f"{k}={v}" for k, v in r["ros_samples"].items()) for r in ros))
    drops = sum(r["pipeline_dropped"] + r["pipeline_missed"] + r["sink_dropped"]
                + r["ros_sequence_gaps"] for r in ros)
    base_drops = sum(r["pipeline_dropped"] + r["pipeline_missed"] + r["sink_dropped"]
                     for r in runs if not r["ros2"])
    ok = diff <= 3.0 and drops <= base_drops
    print(f"bar: at most +3 % of one core and no drops added: {'PASS' if ok else 'FAIL'}")
    if args.json:
        print(json.dumps(runs, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
