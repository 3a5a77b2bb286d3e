"""Latency of the live service: a telegram's last byte leaving the emulator -> its lines
arriving in a subscriber process.

Three processes, loopback only (no scouting):

- this one runs the LMS2xx emulator (pty), which records when each telegram's last
  byte left (``SentScan.t_end``, ``time.time()``);
- ``scanlines run --port <emulator> --baud 500000 --variant V --rerun off`` (the daemon);
- a subscriber (``python -c``) that prints the arrival time of every lines message.

A lines message is matched to the telegram it came from by its ``stamp`` (the driver's
estimate of that telegram's last byte) and the latency is arrival - t_end, i.e. what the
service adds on top of the wire time. Baseline measured in the same run: Zenoh alone, the
same subscriber receiving a message of the same size put by this process (put -> arrival).
Also: dropped scans (sent by the emulator but never published), the daemon's CPU use
(psutil, from the `test` extra: % of one core) and its own processing p50/p99 from its status messages.

    nice .venv/bin/python benchmarks/bench_latency.py              # 60 s per variant
    .venv/bin/python benchmarks/bench_latency.py --duration 10     # quick look

Bars (issue 4): p99 <= 5 ms added, 0 drops, <= 25 % of one core.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from _daemon import stop_daemon  # benchmarks/_daemon.py: this script's directory is on sys.path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

SUBSCRIBER = r"""
import json, sys, time, zenoh
from service.zenoh_config import client_config
conf = client_config(sys.argv[1:])
out = sys.stdout
def on(sample):
    t = time.time()
    key = str(sample.key_expr)
    body = sample.payload.to_bytes()
    if key.endswith("/lines"):
        m = json.loads(body)
        out.write(f"L {t!r} {m['stamp']!r} {m['sequence']} {len(body)} {m['processing_s']!r}\n")
    elif key.endswith("/status"):
        out.write("S " + body.decode() + "\n")
    else:
        out.write(f"B {t!r} {body[:24].decode()}\n")
    out.flush()
with zenoh.open(conf) as s:
    subs = [s.declare_subscriber(k, on) for k in ("scanlines/*/lines", "scanlines/*/status", "bench/**")]
    out.write("READY\n"); out.flush()
    sys.stdin.read()   # until the parent closes our stdin
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


class Subscriber:
    """The subscriber process (``script``: SUBSCRIBER, or a variant of it) and what it printed."""

    def __init__(self, *endpoints: str, script: str = SUBSCRIBER, preexec_fn=None) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", script, *endpoints], cwd=REPO, preexec_fn=preexec_fn,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.lines: list[tuple[float, float, int, int, float]] = []
        self.status: list[dict] = []
        self.baseline: list[tuple[float, float]] = []
        self.ready = threading.Event()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for row in self.proc.stdout:
            if row.startswith("READY"):
                self.ready.set()
            elif row.startswith("L "):
                _, t, stamp, seq, size, proc = row.split()
                self.lines.append((float(t), float(stamp), int(seq), int(size), float(proc)))
            elif row.startswith("S "):
                self.status.append(json.loads(row[2:]))
            elif row.startswith("B "):
                _, t, sent = row.split(maxsplit=2)
                self.baseline.append((float(t), float(sent.strip().split("|")[0])))

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(10)
        self._t.join(5)


def zenoh_baseline(endpoint: str, sub: Subscriber, rate: float, size: int, seconds: float) -> np.ndarray:
    """Put -> arrival latency of Zenoh alone (same subscriber process, same payload size)."""
    import zenoh

    from service.zenoh_config import session_config

    before = len(sub.baseline)
    with zenoh.open(session_config(listen=[endpoint])) as s:
        pub = s.declare_publisher("bench/baseline", encoding=zenoh.Encoding.APPLICATION_JSON,
                                  congestion_control=zenoh.CongestionControl.DROP)
        deadline = time.monotonic() + 5
        while len(sub.baseline) == before and time.monotonic() < deadline:  # wait for the link
            pub.put(f"{time.time()!r}|".ljust(size, "x"))
            time.sleep(0.05)
        start = len(sub.baseline)
        n = int(seconds * rate)
        next_at = time.monotonic()
        for _ in range(n):
            next_at += 1 / rate
            time.sleep(max(0.0, next_at - time.monotonic()))
            pub.put(f"{time.time()!r}|".ljust(size, "x"))
        time.sleep(0.2)
    got = sub.baseline[start:]
    return np.array([t - sent for t, sent in got]) * 1e3


def run_variant(variant: str, seconds: float) -> dict:
    import tempfile

    import psutil

    from fixtures.emulator import DeviceSettings, Emulator

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    baseline_endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon_log = tempfile.TemporaryFile("w+")  # noqa: SIM115 - lives as long as the daemon
    with Emulator(DeviceSettings(mode_switch_delay=0.01, boot_delay=0.05)) as emu:
        daemon = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--port", emu.path,
                                   "--baud", "500000", "--variant", variant, "--rerun", "off",
                                   "--listen", endpoint, "--status-interval", "1"],
                                  cwd=REPO, stdout=daemon_log, stderr=subprocess.STDOUT,
                                  text=True, start_new_session=True)
        sub = Subscriber(endpoint, baseline_endpoint)
        try:
            sub.ready.wait(10)
            deadline = time.monotonic() + 30
            while not sub.lines and time.monotonic() < deadline:
                time.sleep(0.05)
            if not sub.lines:
                daemon_log.seek(0)
                raise RuntimeError("no lines from the daemon; its output:\n" + daemon_log.read()[-3000:])
            time.sleep(1.0)  # settle (first scans include connection set-up)
            proc = psutil.Process(daemon.pid)
            cpu0, wall0 = proc.cpu_times(), time.monotonic()
            t_start = time.time()
            n_before = len(sub.lines)
            # emu.history is bounded (~2000 scans): collect it as it grows.
            sent: dict[int, object] = {}
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                time.sleep(min(1.0, max(0.0, end - time.monotonic())))
                sent.update((h.index, h) for h in list(emu.history))
            t_stop = time.time()
            cpu1, wall1 = proc.cpu_times(), time.monotonic()
            time.sleep(0.3)  # let the last messages arrive
            sent.update((h.index, h) for h in list(emu.history))
            # Telegrams that ended inside the window, each looked for among all messages.
            history = sorted((h for h in sent.values() if t_start <= h.t_end <= t_stop),
                             key=lambda h: h.index)
            window = [m for m in sub.lines[max(0, n_before - 10):] if t_start - 0.05 <= m[1] <= t_stop + 0.05]
            size = int(np.median([m[3] for m in window])) if window else 1000
            rate = len(history) / seconds
            baseline = zenoh_baseline(baseline_endpoint, sub, rate, size,
                                      min(seconds, 10.0))
        finally:
            stop_daemon(daemon)
            sub.close()
    t_end = np.array([h.t_end for h in history])
    index = {h.index: i for i, h in enumerate(history)}
    # The driver numbers scans by the device's scan slots; the emulator counts telegrams. Learn
    # the offset from the messages whose stamp is within 2 ms of a telegram's end, then match
    # every message by sequence (a timestamp estimate that is off cannot fake a loss).
    offsets = []
    for _arrival, stamp, seq, _size, _proc in window:
        k = int(np.argmin(np.abs(t_end - stamp)))
        if abs(t_end[k] - stamp) < 0.002:
            offsets.append(history[k].index - seq)
    offset = int(np.median(offsets)) if offsets else 0
    lat, stamp_err, extract = [], [], []
    matched = set()
    for arrival, stamp, seq, _size, proc_s in window:
        k = index.get(seq + offset)
        if k is not None and k not in matched and abs(t_end[k] - stamp) < 0.02:
            matched.add(k)
            lat.append(arrival - t_end[k])
            extract.append(proc_s)
            stamp_err.append(stamp - t_end[k])
    lat_ms = np.array(lat) * 1e3
    # What the service adds besides line extraction (driver, hand-off, JSON, Zenoh).
    overhead_ms = lat_ms - np.array(extract) * 1e3
    cpu = ((cpu1.user + cpu1.system) - (cpu0.user + cpu0.system)) / (wall1 - wall0) * 100
    statuses = [s for s in sub.status if t_start <= s.get("stamp", 0) <= t_stop + 1]
    proc_p50 = [s["processing_p50_s"] for s in statuses if s.get("processing_p50_s") is not None]
    proc_p99 = [s["processing_p99_s"] for s in statuses if s.get("processing_p99_s") is not None]
    return {
        "variant": variant, "seconds": seconds, "sent": len(history), "rate_hz": rate,
        "received": len(matched), "matched": len(matched),
        "dropped": len(history) - len(matched),
        "daemon_dropped": statuses[-1]["dropped"] if statuses else None,
        "p50_ms": pct(lat_ms, 50), "p99_ms": pct(lat_ms, 99), "max_ms": float(lat_ms.max()) if lat_ms.size else float("nan"),
        "overhead_p50_ms": pct(overhead_ms, 50), "overhead_p99_ms": pct(overhead_ms, 99),
        "stamp_err_ms": float(np.median(stamp_err) * 1e3) if stamp_err else float("nan"),
        "cpu_pct": cpu,
        "proc_p50_ms": 1e3 * float(np.median(proc_p50)) if proc_p50 else float("nan"),
        "proc_p99_ms": 1e3 * float(np.max(proc_p99)) if proc_p99 else float("nan"),
        "baseline_p50_ms": pct(baseline, 50), "baseline_p99_ms": pct(baseline, 99),
        "msg_bytes": size,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per variant (default: 60)")
    ap.add_argument("--variants", nargs="+", default=["180/1", "180/0.5"],
                    help="variants to run at 500 kBd (default: 180/1 = 75 Hz, 180/0.5 = 37.5 Hz)")
    args = ap.parse_args()
    results = [run_variant(v, args.duration) for v in args.variants]
    print(f"\nlatency: emulator last byte -> lines in a subscriber process, 500 kBd, "
          f"{args.duration:g} s per variant, {os.cpu_count()} cores")
    head = (f"{'variant':>8} {'rate':>7} {'sent':>6} {'lost':>5} {'p50 ms':>7} {'p99 ms':>7} "
            f"{'max ms':>7} {'zenoh-only p50/p99':>19} {'p99 ratio':>9} {'extract p50/p99 ms':>19} "
            f"{'daemon CPU':>10}")
    print(head)
    print("-" * len(head))
    for r in results:
        ratio = r["p99_ms"] / r["baseline_p99_ms"] if r["baseline_p99_ms"] else float("nan")
        print(f"{r['variant']:>8} {r['rate_hz']:6.1f}Hz {r['sent']:6d} {r['dropped']:5d} "
              f"{r['p50_ms']:7.2f} {r['p99_ms']:7.2f} {r['max_ms']:7.2f} "
              f"{r['baseline_p50_ms']:9.3f}/{r['baseline_p99_ms']:<9.3f} {ratio:8.1f}x "
              f"{r['proc_p50_ms']:9.2f}/{r['proc_p99_ms']:<9.2f} {r['cpu_pct']:9.1f}%")
    print("\nlatency minus that scan's extraction time (driver + hand-off + JSON + Zenoh), "
          "p50/p99: " + ", ".join(f"{r['variant']} {r['overhead_p50_ms']:.2f}/{r['overhead_p99_ms']:.2f} ms"
                                   for r in results))
    print("stamp error (driver timestamp - emulator t_end), median: "
          + ", ".join(f"{r['variant']} {r['stamp_err_ms']:+.3f} ms" for r in results))
    print("bars: p99 <= 5 ms added, 0 lost, <= 25 % of one core: "
          + ", ".join(f"{r['variant']} "
                      + ("PASS" if r["p99_ms"] <= 5 and r["dropped"] == 0 and r["cpu_pct"] <= 25
                         else "FAIL") for r in results))
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
