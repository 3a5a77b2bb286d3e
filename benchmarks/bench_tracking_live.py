"""What tracking costs the live daemon: processing and tracking time per scan, drops, and
the map messages a subscriber gets, with tracking on (the map published at 5 Hz) and with
``--no-tracking``, alternating in one run.

Per repeat, loopback only (no scouting): this process runs the LMS2xx emulator (pty) at
500 kBd, 180/1 (75 scans/s); ``scanlines run --port <emulator> --rerun off --listen
<free port> --status-interval 1`` runs with ``--map-rate 5`` or with ``--no-tracking``; a
subscriber process (a Zenoh client) takes every sample the daemon puts (lines, scan,
status, pose, map), so Zenoh really sends them, and keeps the status messages. Once the
daemon streams on the compiled WSAC kernel, ``--duration`` s are measured: the status
windows' processing (line extraction) and tracking p50/p99 (medians over the 1 s
windows), the daemon's drops (scans dropped or missed, per-sink drops from its delivery
lines), and the map messages received (and the size of the last one). Then the last
tracking run's scans (as the emulator sent them) go through the same scan path in this
process, paced at the scan rate and back to back (:func:`replay_scan_path`): the hook's
wall clock (what ``tracking_p50_s`` times), its thread's CPU time and ``LineMapper.update``'s
share, so the daemon's figure can be told apart from offline ones (a scan path that runs
once per 13 ms runs on cold caches).

    nice .venv/bin/python benchmarks/bench_tracking_live.py                # 3 pairs x 20 s
    .venv/bin/python benchmarks/bench_tracking_live.py --repeats 1 --duration 5

Bar (issue 12): tracking and motion add at most 0.3 ms per scan (median); the map publish
stays off the scan path (no drops at 75 Hz).
"""

from __future__ import annotations

import argparse
import ast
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

#: Counts samples per key, keeps the status messages and the last map's size.
SUBSCRIBER = r"""
import json, sys, zenoh
from service.zenoh_config import client_config
counts, statuses, last_map = {}, [], {}
def on(sample):
    key = str(sample.key_expr)
    counts[key] = counts.get(key, 0) + 1
    if key.endswith("/status"):
        statuses.append(json.loads(sample.payload.to_bytes()))
    elif key.endswith("/map"):
        body = sample.payload.to_bytes()
        last_map.update(lines=len(json.loads(body)["lines"]), bytes=len(body))
with zenoh.open(client_config(sys.argv[1:])) as s:
    sub = s.declare_subscriber("**", on)
    print("READY", flush=True)
    for line in sys.stdin:   # a line: print what came so far
        print(repr((dict(counts), list(statuses), dict(last_map))), flush=True)
"""


def one_run(tracking: bool, seconds: float, label: str, variant: str, map_rate: float) -> dict:
    """One daemon run; returns its status windows, drops and what the subscriber counted, and
    ``sent``: the complete scans the emulator sent while it was measured ((stamp s, ranges m)
    each, in order) with their ``angles`` (rad), for :func:`replay_scan_path`."""
    from fixtures.emulator import DeviceSettings, Emulator

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tempfile.TemporaryFile("w+")  # noqa: SIM115 - lives as long as the daemon
    with Emulator(DeviceSettings(mode_switch_delay=0.01, boot_delay=0.05)) as emu:
        args = [sys.executable, "-m", "service.cli", "run", "--port", emu.path, "--baud",
                "500000", "--variant", variant, "--rerun", "off", "--listen", endpoint,
                "--status-interval", "1",
                *(["--map-rate", f"{map_rate:g}"] if tracking else ["--no-tracking"])]
        daemon = subprocess.Popen(args, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                                  text=True, start_new_session=True)
        sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint], cwd=REPO,
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

        def log_text() -> str:
            log.seek(0)
            return log.read()

        def ask() -> tuple[dict, list, dict]:
            sub.stdin.write("\n")
            sub.stdin.flush()
            return ast.literal_eval(sub.stdout.readline())

        try:
            sub.stdout.readline()  # READY
            wait_compiled(daemon, log_text)
            counts0, statuses0, _ = ask()
            status0 = STATUS.findall(log_text())[-1]
            start, start_epoch = time.monotonic(), time.time()
            for i in range(int(seconds)):
                time.sleep(max(0.0, start + i + 1 - time.monotonic()))
                print(f"\r  {label}: {i + 1:3d}/{int(seconds)} s", end="", flush=True)
            counts1, statuses1, last_map = ask()
            sent = [(scan.t_end, scan.ranges) for scan in emu.history
                    if scan.partial is None and scan.t_end >= start_epoch][: int(seconds * 80)]
            angles = np.asarray(emu.variant.angles(), dtype=float)
            time.sleep(1.2)  # one more status line after the window
            status1 = STATUS.findall(log_text())[-1]
        finally:
            stop_daemon(daemon)
            sub.stdin.close()
            sub.wait(10)
        text = log_text()
    print()
    window = {k: counts1.get(k, 0) - counts0.get(k, 0) for k in counts1}
    windows = [s for s in statuses1[len(statuses0):] if s.get("scans_per_s")]
    delivery = {m[0]: {"delivered": int(m[1]), "failed": int(m[2]), "dropped": int(m[3])}
                for m in DELIVERY.findall(text)}

    def series(name: str) -> list[float]:
        return [1e3 * s[name] for s in windows if s.get(name) is not None]

    key = next((k for k in window if k.endswith("/lines")), None)
    return {
        "tracking": tracking,
        "rate_hz": window.get(key, 0) / seconds if key else 0.0,
        "processing_p50_ms": series("processing_p50_s"),
        "processing_p99_ms": series("processing_p99_s"),
        "tracking_p50_ms": series("tracking_p50_s"),
        "tracking_p99_ms": series("tracking_p99_s"),
        "tracking_errors": max((s.get("tracking_errors", 0) for s in windows), default=0),
        "pipeline_dropped": int(status1[1]) - int(status0[1]),
        "pipeline_missed": int(status1[2]) - int(status0[2]),
        "sink_dropped": sum(d["dropped"] for d in delivery.values()),
        "sink_failed": sum(d["failed"] for d in delivery.values()),
        "pose_msgs": sum(v for k, v in window.items() if k.endswith("/pose")),
        "map_msgs": sum(v for k, v in window.items() if k.endswith("/map")),
        "map_lines": last_map.get("lines", 0), "map_bytes": last_map.get("bytes", 0),
        "sent": sent, "angles": angles,
    }


class _SentScan:
    """A sent scan as the pipeline's hook reads it."""

    def __init__(self, sequence: int, stamp: float, ranges: np.ndarray, angles: np.ndarray) -> None:
        self.sequence, self.timestamp, self.ranges, self.angles = sequence, stamp, ranges, angles


def replay_scan_path(sent: list, angles: np.ndarray, period: float | None) -> dict:
    """The daemon's scan path over the scans it was sent, in this process: per scan the
    service's extraction (``LineExtractor``, compiled WSAC), then a fresh ``ScanTracker`` (one
    LineMapper, no pose hint), as the worker runs them. ``period`` s: each scan starts on its
    own tick, as they arrive (the process sleeps in between); None: back to back. Returns
    the hook's time per scan (ms: wall clock, as the daemon's ``tracking_p50_s``, and the
    thread's CPU time) and ``LineMapper.update``'s inside it (wall), p50 and p99 each."""
    from service.tracking import ScanTracker
    from service.warmup import LineExtractor, load_kernels, load_tracking_kernels

    load_kernels()
    load_tracking_kernels()
    extract, tracker = LineExtractor("wsac", "compiled"), ScanTracker()
    inner: list[float] = []
    update = tracker.mapper.update

    def timed_update(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return update(*args, **kwargs)
        finally:
            inner.append(time.perf_counter() - t0)

    tracker.mapper.update = timed_update
    wall, cpu = [], []
    tick = time.perf_counter()
    for seq, (stamp, ranges) in enumerate(sent):
        if period is not None:
            tick += period
            time.sleep(max(0.0, tick - time.perf_counter()))
        scan = _SentScan(seq, stamp, ranges, angles)
        lines = extract(scan)
        t0, c0 = time.perf_counter(), time.thread_time()
        tracker(scan, lines)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    out = {"scans": len(sent), "map_lines": len(tracker.map_lines())}
    for name, values in (("hook", wall), ("hook_cpu", cpu), ("update", inner)):
        ms = 1e3 * np.asarray(values)
        out[f"{name}_p50_ms"], out[f"{name}_p99_ms"] = (float(np.percentile(ms, q)) for q in (50, 99))
    return out


def map_encode_ms(n_lines: int, repeats: int = 5) -> float:
    """Median ms to encode a map of ``n_lines`` lines of 2 segments each (what the map
    thread holds the GIL for, beside the worker)."""
    from mapping.linemap import MapLine
    from service.payloads import encode_map

    rng = np.random.default_rng(0)
    lines = [MapLine(i, float(rng.uniform(0, 20)), float(rng.uniform(-3, 3)), np.eye(2) * 1e-5,
                     rng.uniform(-20, 20, (2, 2, 2)), int(rng.integers(1, 500)), 1.7e9)
             for i in range(n_lines)]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        encode_map(1.7e9, 1, lines, sensor="lms0")
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def stress_map(n_lines: int, seconds: float, map_rate: float) -> dict:
    """The Zenoh sink in this process behind a SinkRunner (as the pipeline drives it), fed a
    scan at 75 Hz while its map thread publishes a map of ``n_lines`` lines at ``map_rate``
    (0: none); a second session over loopback receives. Returns the runner's drops and the
    lines' latency (ms, the scan's stamp to the subscriber's callback)."""
    import threading

    import zenoh

    from fixtures.world import paper_world, poses_along_path, raycast
    from mapping import extract_lines
    from mapping.linemap import MapLine
    from mapping.mapper import MapperStep, Pose
    from service.sinks import ScanStats, SinkRunner
    from service.sinks.zenoh_sink import ZenohSink
    from service.zenoh_config import client_config, session_config

    rng = np.random.default_rng(1)
    big_map = [MapLine(i, float(rng.uniform(0, 20)), float(rng.uniform(-3, 3)), np.eye(2) * 1e-5,
                       rng.uniform(-20, 20, (2, 2, 2)), 100, 1.7e9) for i in range(n_lines)]
    world = paper_world()
    angles = np.linspace(0.0, np.pi, 361)
    ranges = np.asarray(raycast(world, poses_along_path(world, 2)[0], angles)[0], float)
    lines = extract_lines(ranges, angles, method="iepf")

    class StressScan:
        def __init__(self, seq: int) -> None:
            self.sequence, self.timestamp, self.ranges, self.angles = seq, time.time(), ranges, angles
            self.reasons, self.partial = None, False

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    latest = [0]
    sink = ZenohSink(session_config(listen=[endpoint]), sensor="stress",
                     map_source=lambda: (time.time(), latest[0], big_map), map_rate=map_rate)
    runner = SinkRunner(sink, capacity=4)
    lat, maps, lock = [], [0], threading.Lock()

    def on_lines(sample) -> None:
        stamp = json.loads(sample.payload.to_bytes())["stamp"]
        with lock:
            lat.append(1e3 * (time.time() - stamp))

    def on_map(sample) -> None:
        maps[0] += 1

    with zenoh.open(client_config([endpoint])) as session:
        runner.start(open_first=True)
        session.declare_subscriber("scanlines/stress/lines", on_lines)
        session.declare_subscriber("scanlines/stress/map", on_map)
        time.sleep(0.5)  # the link
        t0, n = time.monotonic(), int(seconds * 75)
        for seq in range(n):
            time.sleep(max(0.0, t0 + seq / 75 - time.monotonic()))
            latest[0] = seq
            step = MapperStep(list(range(len(lines))), Pose(time.time(), seq, 0.0, 0.0, 0.0,
                                                            np.zeros((3, 3)), "lines"), None)
            runner.submit("publish", StressScan(seq), lines, ScanStats(0.0, time.time(), len(lines),
                                                                      tracking=step))
        time.sleep(0.5)
        runner.stop(10.0)
    with lock:
        got = np.asarray(lat)
    return {"n_lines": n_lines, "map_rate": map_rate, "scans": n, "received": int(got.size),
            "runner_dropped": runner.counters.dropped, "maps": maps[0],
            "latency_p50_ms": float(np.percentile(got, 50)) if got.size else float("nan"),
            "latency_p99_ms": float(np.percentile(got, 99)) if got.size else float("nan"),
            "latency_max_ms": float(got.max()) if got.size else float("nan")}


def med(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per run (default: 20)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="pairs of runs, --no-tracking then tracking (default: 3)")
    ap.add_argument("--variant", default="180/1", help="variant at 500 kBd (default: 180/1, 75 Hz)")
    ap.add_argument("--map-rate", type=float, default=5.0, help="--map-rate of the tracking runs "
                    "(default: 5 Hz)")
    ap.add_argument("--stress-lines", type=int, default=5000, help="lines of the synthetic map "
                    "of the in-process stress of the map publisher (default: 5000; 0: skip it)")
    ap.add_argument("--json", action="store_true", help="print every run as JSON too")
    args = ap.parse_args()
    if args.stress_lines:
        print(f"map publisher stress: the Zenoh sink in-process at 75 Hz, a {args.stress_lines}-line "
              f"map at {args.map_rate:g} Hz vs none, {args.duration:g} s each")
        for rate in (0.0, args.map_rate):
            r = stress_map(args.stress_lines, args.duration, rate)
            print(f"  map {'off' if rate == 0 else f'{rate:g} Hz'}: {r['received']}/{r['scans']} lines "
                  f"received, runner dropped {r['runner_dropped']}, maps {r['maps']}, lines latency "
                  f"p50 {r['latency_p50_ms']:.2f} ms p99 {r['latency_p99_ms']:.2f} ms max "
                  f"{r['latency_max_ms']:.1f} ms")
    runs = []
    for i in range(args.repeats):
        for tracking in (False, True):
            label = f"pair {i + 1}/{args.repeats} {'tracking' if tracking else '--no-tracking'}"
            runs.append(one_run(tracking, args.duration, label, args.variant, args.map_rate))
    print(f"\ntracking cost: 500 kBd {args.variant}, {args.repeats} pairs x {args.duration:g} s, "
          f"map at {args.map_rate:g} Hz, {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.1f}; times: medians of the 1 s status windows' p50 / p99")
    head = (f"{'':>13} {'rate':>7} {'processing p50/p99':>19} {'tracking p50/p99':>17} "
            f"{'dropped':>7} {'missed':>6} {'sink drops':>10} {'poses':>6} {'maps':>5} {'map lines':>9}")
    print(head)
    print("-" * len(head))
    agg = {}
    for tracking in (False, True):
        rs = [r for r in runs if r["tracking"] == tracking]

        def pooled(name: str, rs=rs) -> float:
            return med([v for r in rs for v in r[name]])

        agg[tracking] = {n: pooled(n) for n in ("processing_p50_ms", "processing_p99_ms",
                                                "tracking_p50_ms", "tracking_p99_ms")}
        a = agg[tracking]
        track = f"{a['tracking_p50_ms']:.3f}/{a['tracking_p99_ms']:.3f} ms" if tracking else "-"
        print(f"{'tracking' if tracking else '--no-tracking':>13} "
              f"{np.mean([r['rate_hz'] for r in rs]):5.1f}Hz "
              f"{a['processing_p50_ms']:8.3f}/{a['processing_p99_ms']:.3f} ms {track:>17} "
              f"{sum(r['pipeline_dropped'] for r in rs):7d} {sum(r['pipeline_missed'] for r in rs):6d} "
              f"{sum(r['sink_dropped'] for r in rs):10d} {sum(r['pose_msgs'] for r in rs):6d} "
              f"{sum(r['map_msgs'] for r in rs):5d} {max(r['map_lines'] for r in rs):9d}")
    off, on = agg[False], agg[True]
    total50 = on["processing_p50_ms"] + on["tracking_p50_ms"]
    total99 = on["processing_p99_ms"] + on["tracking_p99_ms"]
    print(f"per scan with tracking (extraction + tracking): p50 {total50:.3f} ms, p99 {total99:.3f} ms; "
          f"ratio to --no-tracking: p50 {total50 / off['processing_p50_ms']:.2f}x, "
          f"p99 {total99 / off['processing_p99_ms']:.2f}x")
    tracked = [r for r in runs if r["tracking"]]
    drops = sum(r["pipeline_dropped"] + r["pipeline_missed"] + r["sink_dropped"] for r in tracked)
    errors = sum(r["tracking_errors"] for r in tracked)
    ok = on["tracking_p50_ms"] <= 0.3 and drops == 0 and all(r["map_msgs"] for r in tracked)
    print(f"tracking errors {errors}; bar: tracking adds at most 0.3 ms per scan (median), no drops "
          f"with the map at {args.map_rate:g} Hz, maps received: {'PASS' if ok else 'FAIL'}")
    print("map encode (payloads.encode_map, off the scan path but sharing the GIL): "
          + ", ".join(f"{n} lines {map_encode_ms(n):.1f} ms" for n in (100, 1000, 5000)))
    last = tracked[-1]
    print(f"the last tracking run's {len(last['sent'])} scans through the same scan path in this process "
          "(extraction, then a fresh ScanTracker), hook wall / CPU / LineMapper.update inside, p50 and p99:")
    for what, period in ((f"paced at {last['rate_hz']:.0f} Hz", 1.0 / max(last["rate_hz"], 1.0)),
                         ("back to back", None)):
        r = replay_scan_path(last["sent"], last["angles"], period)
        print(f"  {what:>16}: hook {r['hook_p50_ms']:.3f}/{r['hook_p99_ms']:.3f} ms, CPU {r['hook_cpu_p50_ms']:.3f}/"
              f"{r['hook_cpu_p99_ms']:.3f} ms, update {r['update_p50_ms']:.3f}/{r['update_p99_ms']:.3f} ms, "
              f"{r['map_lines']} map lines")
    if args.json:
        print(json.dumps([{k: v for k, v in r.items() if k not in ("sent", "angles")} for r in runs], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
