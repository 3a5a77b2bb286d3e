"""Soak of the live service from the start of its process: sequence gaps a subscriber sees
against the drops the daemon counts, latency and timestamp error, at start and in steady state.

Three processes, loopback only (no scouting), as in ``bench_latency.py`` (whose subscriber
this reuses):

- this one runs the LMS2xx emulator (pty), which records when each telegram's last byte
  left (``SentScan.t_end``) and numbers the telegrams (``index``);
- ``scanlines run --port <emulator> --baud 500000 --variant 180/1 --rerun off`` (75 Hz),
  started after the subscriber, so the subscriber sees its very first message;
- the subscriber process, printing every lines message (arrival, stamp, sequence) and status;
  it listens and the daemon connects to it (``--connect``), so the link is up before the
  daemon's first scan.

Reported, for the first ``--start-window`` seconds of the stream (from the first telegram the
emulator sent) and for the rest:

- *gaps*: scans missing between consecutive sequence numbers the subscriber received (what a
  user of the lines sees);
- *lost*: telegrams the emulator sent whose lines never arrived (the truth; a gap can also be
  a sequencer mistake, a loss a gap the numbering hid);
- the daemon's own count (``dropped`` + ``sink_dropped`` + ``missed`` of its statuses);
- latency (arrival - telegram end) and timestamp error (stamp - telegram end), p50/p99/max.

The bar (issue 7): no gap the daemon does not count, and none in the first 10 s.

    .venv/bin/python benchmarks/bench_soak.py --duration 600     # the 10-minute soak
    .venv/bin/python benchmarks/bench_soak.py --duration 20      # a start-up check

``NUMBA_CACHE_DIR`` is passed on to the daemon: point it at an empty directory to measure
a first run (cold compile), leave it to measure a start with the cache warm.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from _daemon import stop_daemon  # benchmarks/_daemon.py: this script's directory is on sys.path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path[:0] = [str(REPO), str(HERE)]

from bench_latency import SUBSCRIBER, Subscriber, free_port, pct  # noqa: E402

#: The subscriber listens and the daemon connects to it: the link exists before the daemon's
#: first scan (a subscriber connecting to a daemon not up yet retries, and misses the start).
LISTENING_SUBSCRIBER = SUBSCRIBER.replace(
    "from service.zenoh_config import client_config\nconf = client_config(sys.argv[1:])",
    "from service.zenoh_config import session_config\nconf = session_config(listen=sys.argv[1:])")
assert LISTENING_SUBSCRIBER != SUBSCRIBER

VARIANT = "180/1"
BAUD = 500000
#: Seconds between scans at 180/1 (one mirror revolution, 75 Hz).
PERIOD = 1 / 75


@dataclass
class Window:
    """Figures over one stretch of the stream (times relative to the first telegram, s)."""

    name: str
    sent: int
    lost: int
    gaps: int
    fake_gaps: int
    latency_ms: np.ndarray
    stamp_err_ms: np.ndarray
    emulator_late: int = 0

    def row(self) -> str:
        lat, err = self.latency_ms, np.abs(self.stamp_err_ms)
        return (f"{self.name:>14} {self.sent:7d} {self.lost:6d} {self.gaps:6d} {self.fake_gaps:6d} "
                f"{pct(lat, 50):8.2f} {pct(lat, 99):8.2f} {(lat.max() if lat.size else np.nan):8.2f} "
                f"{pct(err, 50):8.3f} {pct(err, 99):8.3f} {(err.max() if err.size else np.nan):8.3f} "
                f"{self.emulator_late:8d}")


HEADER = (f"{'window':>14} {'sent':>7} {'lost':>6} {'gaps':>6} {'fake':>6} {'lat p50':>8} "
          f"{'lat p99':>8} {'lat max':>8} {'|err|p50':>8} {'|err|p99':>8} {'|err|max':>8} {'emu late':>8}")


def match_telegrams(messages: list[tuple], sent: dict[int, float], period: float) -> list[int | None]:
    """The telegram index each lines message came from: the telegram whose end is nearest to
    the message's stamp, if within half a scan period (``period``, s) and not matched before;
    then, for a message still without one (its stamp off by more), the nearest telegram not
    taken within 5 periods. By time, not by sequence number: a numbering mistake must show,
    not shift the match. None if nothing fits."""
    index = np.array(sorted(sent))
    t_end = np.array([sent[i] for i in index])
    taken: set[int] = set()
    out: list[int | None] = [None] * len(messages)
    for limit in (period / 2, 5 * period):
        for n, (_arrival, stamp, *_) in enumerate(messages):
            if out[n] is not None:
                continue
            lo, hi = np.searchsorted(t_end, [stamp - limit, stamp + limit])
            free = [k for k in range(lo, hi) if int(index[k]) not in taken]
            if free:
                k = min(free, key=lambda k: abs(t_end[k] - stamp))
                taken.add(int(index[k]))
                out[n] = int(index[k])
    return out


def analyse(sent: dict[int, float], messages: list[tuple], start_window: float,
            period: float, late: set[int] = frozenset()) -> tuple[list[Window], dict]:
    """Figures for the start window and the steady state. ``sent``: telegram index -> t_end
    (epoch s); ``messages``: the subscriber's (arrival, stamp, sequence, ...) in arrival order."""
    matched = match_telegrams(messages, sent, period)
    t0 = min(sent.values())
    got = {i: (m[0] - sent[i], m[1] - sent[i]) for m, i in zip(messages, matched, strict=True) if i is not None}
    # The last telegrams may still be on their way when the daemon stops: not counted lost.
    last_seen = max(got) if got else -1
    seqs = [m[2] for m in messages]
    windows = []
    for name, lo, hi in ((f"first {start_window:g} s", 0.0, start_window),
                         ("steady state", start_window, np.inf)):
        idx = [i for i in sorted(sent) if lo <= sent[i] - t0 < hi and i <= last_seen]
        lost = sum(i not in got for i in idx)
        gaps = fake = 0
        for (s1, i1), (s2, i2) in zip(zip(seqs, matched, strict=True), zip(seqs[1:], matched[1:], strict=True), strict=False):
            if s2 - s1 > 1 and i2 is not None and lo <= sent[i2] - t0 < hi:
                gaps += s2 - s1 - 1
                if i1 is not None:
                    fake += max(0, (s2 - s1) - (i2 - i1))
        vals = np.array([got[i] for i in idx if i in got]).reshape(-1, 2) * 1e3
        windows.append(Window(name, len(idx), lost, gaps, fake, vals[:, 0], vals[:, 1],
                              sum(i in late for i in idx)))
    extra = {"t_first_telegram": t0, "received": len(got), "unmatched": len(messages) - len(got)}
    return windows, extra


def collect(history, sent: dict[int, float], late: set[int]) -> None:
    for h in list(history):
        sent[h.index] = h.t_end
        if "late" in h.faults:
            late.add(h.index)


def measure(args: argparse.Namespace) -> dict:
    """Run the soak; returns what was measured (the ``--raw`` file's content)."""
    from fixtures.emulator import DeviceSettings, Emulator

    # The emulator stands in for the laser, whose bytes leave on time whatever the host does:
    # give its thread the GIL promptly (the subscriber's reader thread shares this process)
    # and, where allowed, the CPU before the other processes. The daemon and the subscriber
    # keep the ordinary priority (``as_usual``).
    sys.setswitchinterval(0.0005)
    raised = 0
    with contextlib.suppress(OSError):
        os.nice(-10)
        raised = 10

    def as_usual() -> None:
        with contextlib.suppress(OSError):
            os.nice(raised)

    endpoint, sub_endpoint = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    daemon_log = tempfile.NamedTemporaryFile("w+", prefix="soak-daemon-", suffix=".log", delete=False)  # noqa: SIM115
    sent: dict[int, float] = {}
    late: set[int] = set()  # telegrams the emulator's own thread was held up on (its bytes late)
    load0 = os.getloadavg()
    with Emulator(DeviceSettings()) as emu:
        sub = Subscriber(sub_endpoint, script=LISTENING_SUBSCRIBER, preexec_fn=as_usual)
        if not sub.ready.wait(20):
            raise RuntimeError("the subscriber did not start")
        t_process = time.time()
        daemon = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--port", emu.path,
                                   "--baud", str(BAUD), "--variant", VARIANT, "--rerun", "off",
                                   "--listen", endpoint, "--connect", sub_endpoint, "--status-interval", "1"],
                                  cwd=REPO, stdout=daemon_log, stderr=subprocess.STDOUT, text=True,
                                  start_new_session=True, preexec_fn=as_usual)
        try:
            end = time.monotonic() + args.duration
            next_progress = time.monotonic() + args.progress
            while time.monotonic() < end and daemon.poll() is None:
                time.sleep(min(0.5, max(0.0, end - time.monotonic())))
                collect(emu.history, sent, late)  # bounded: collect as it grows
                if time.monotonic() >= next_progress:
                    next_progress += args.progress
                    st = sub.status[-1] if sub.status else {}
                    seqs = [m[2] for m in sub.lines]
                    gaps = sum(b - a - 1 for a, b in zip(seqs, seqs[1:], strict=False) if b - a > 1)
                    print(f"  {time.time() - t_process:6.0f} s: sent {len(sent)}, received {len(seqs)}, "
                          f"gaps {gaps}, daemon dropped {st.get('dropped', '-')} "
                          f"(sinks {st.get('sink_dropped', '-')}), backend {st.get('backend', '-')}, "
                          f"load {os.getloadavg()[0]:.2f}", flush=True)
        finally:
            rc = stop_daemon(daemon)
            time.sleep(0.3)
            collect(emu.history, sent, late)
            sub.close()
    daemon_log.seek(0)
    return {"duration_s": args.duration, "t_process": t_process, "load_start": load0,
            "load_end": os.getloadavg(), "exit_status": rc, "daemon_log": daemon_log.name,
            "log": daemon_log.read(), "sent": sorted(sent.items()), "late": sorted(late),
            "lines": sub.lines, "status": sub.status}


def report(raw: dict, start_window: float, json_out: Path | None) -> int:
    """Print the figures of one soak (``raw``: what :func:`measure` returned); 0 if the bar holds."""
    sent = {int(i): t for i, t in raw["sent"]}
    lines = [tuple(m) for m in raw["lines"]]
    status, t_process, load0, load1 = raw["status"], raw["t_process"], raw["load_start"], raw["load_end"]
    if not lines or not sent:
        print("no lines received; the daemon's output:\n" + raw["log"][-3000:])
        return 1
    windows, extra = analyse(sent, lines, start_window, PERIOD, set(raw["late"]))
    st = status[-1] if status else {}

    def counted(key: str) -> int:  # the largest any status gave (a source's may be gone at the end)
        return max((int(s.get(key) or 0) for s in status), default=0)

    # Scans the daemon knows it lost: dropped (queue, backlog), sink_dropped, and missed (the
    # sequence numbers its driver skipped: telegrams lost on the line, failing their CRC
    # (crc_errors) or abandoned (resyncs)). A daemon before "missed" existed: resyncs + CRC.
    dropped, sink_dropped = counted("dropped"), counted("sink_dropped")
    resyncs, crc_errors = counted("resyncs"), counted("crc_errors")
    missed = counted("missed") if any("missed" in s for s in status) else resyncs + crc_errors
    daemon_counted = dropped + sink_dropped + missed
    gaps = sum(w.gaps for w in windows)
    start = windows[0]
    print(f"\nsoak: emulator {BAUD} Bd {VARIANT}, {raw['duration_s']:g} s from the daemon's start, "
          f"{os.cpu_count()} cores, load average {load0[0]:.2f} at start, {load1[0]:.2f}/{load1[1]:.2f}/"
          f"{load1[2]:.2f} (1/5/15 min) at the end; daemon exit status {raw['exit_status']}")
    print(f"process start -> first telegram {extra['t_first_telegram'] - t_process:.2f} s, "
          f"-> first lines {min(m[0] for m in lines) - t_process:.2f} s; backend at the end: {st.get('backend')}")
    print(HEADER)
    print("-" * len(HEADER))
    for w in windows:
        print(w.row())
    print("(lost: telegrams sent, never received; gaps: missing sequence numbers the subscriber saw; "
          "fake: of those, numbers skipped where no telegram was lost; latency and |stamp error| in ms;\n"
          " emu late: telegrams the emulator itself sent late, its thread held up by the machine's load)")
    print(f"daemon's own count: dropped {dropped}, sink_dropped {sink_dropped}, missed {missed} "
          f"(resyncs {resyncs}, crc errors {crc_errors}); subscriber saw {gaps} missing; "
          f"{extra['unmatched']} messages matched no telegram")
    ok = gaps <= daemon_counted and start.gaps == 0 and start.lost == 0
    print(f"bar: no gap the daemon does not count ({gaps} <= {daemon_counted}), none in the first "
          f"{start_window:g} s ({start.gaps} gaps, {start.lost} lost): {'PASS' if ok else 'FAIL'}")
    for ln in raw["log"].splitlines():
        if "WSAC" in ln:
            print("daemon: " + ln.split("scanlines: ", 1)[-1])
    if json_out:
        json_out.write_text(json.dumps({
            "duration_s": raw["duration_s"], "load_start": load0, "load_end": load1, "daemon_status": st,
            "daemon_counted": daemon_counted, "subscriber_gaps": gaps,
            "windows": [{"name": w.name, "sent": w.sent, "lost": w.lost, "gaps": w.gaps, "fake_gaps": w.fake_gaps,
                         "latency_p50_ms": pct(w.latency_ms, 50), "latency_p99_ms": pct(w.latency_ms, 99),
                         "stamp_err_abs_p99_ms": pct(np.abs(w.stamp_err_ms), 99),
                         "emulator_late": w.emulator_late} for w in windows],
            **extra}, indent=1))
    print(f"daemon log: {raw['daemon_log']}")
    return 0 if ok else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0,
                    help="seconds from the daemon's start (default: 600)")
    ap.add_argument("--start-window", type=float, default=10.0,
                    help="seconds of the stream reported separately as the start (default: 10)")
    ap.add_argument("--progress", type=float, default=10.0, help="seconds between progress lines (default: 10)")
    ap.add_argument("--json", type=Path, help="also write the figures to this file")
    ap.add_argument("--raw", type=Path, help="also write what was measured (telegram ends, messages, "
                    "statuses) to this JSON file, for another look")
    ap.add_argument("--analyse", type=Path, metavar="RAW",
                    help="measure nothing: report the figures of a --raw file")
    args = ap.parse_args()
    if args.analyse:
        try:
            raw = json.loads(args.analyse.read_text())
        except (OSError, ValueError) as exc:
            ap.error(f"--analyse: cannot read {args.analyse}: {exc}")
        return report(raw, args.start_window, args.json)
    if args.duration <= args.start_window:
        ap.error(f"--duration must be longer than --start-window ({args.start_window:g} s)")
    raw = measure(args)
    if args.raw:
        args.raw.write_text(json.dumps(raw))
    return report(raw, args.start_window, args.json)


if __name__ == "__main__":
    sys.exit(main())
