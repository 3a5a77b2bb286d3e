"""``scanlines replay FILE``: run a recording through the live pipeline.

FILE is a ``scanlines record`` file (the raw device bytes, decoded again by
the driver's codec), a CARMEN log (``FLASER`` lines, plain or ``.gz``, as in
``../shared/data``), a host's text log of the device's telegrams ('Got message'
lines with the host's receive time, plain, ``.gz`` or ``.xz``, such as
``lms200-real-38400.log.xz``; timed by that clock), or a bare device-to-host
byte capture without header (such as ``lms200-real-38400.bin``; timed by its
wire time at 38400 Bd). Scans
go through the same hand-off, line extraction and sinks as ``scanlines run``,
so the same subscribers and viewer work. Speed: ``recorded`` (the file's own
timing), ``max`` (as fast as extraction allows), or a factor such as ``2``
(twice as fast). Nothing is dropped at any speed: a replay that cannot keep
up falls behind.

Tracking (on unless --no-tracking) follows the lines from scan to scan and builds
the line map; on a CARMEN log, --poses odom takes its ODOM records (the last
before each scan) as the odometry the lines correct, --poses log its FLASER
poses as they are (the robot's, x forward: the scan frame's pose is
compose(p, (0, 0, -pi/2))). A file without ODOM records, or --poses odom|log on
anything but a CARMEN log, is refused before the replay starts.

Device streams are decoded in the measuring mode the stream itself gives (the
header, then each 74h/77h/B1h reply; ``--measuring-mode`` overrides). What is
skipped is counted in the summary (malformed FLASER lines, B0 telegrams that do
not fit the variant, records re-timed, time jumps not waited out). Exit status:
0; 2 for a file of no known format or a bad recording header; 1 for a file that
ends early or is corrupt (after replaying the scans before that point).
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from typing import Any

from service import validators
from service.config import ConfigError, add_arguments, from_sources
from service.console import plural, setup_logging
from service.sinks import DeviceEvent

DESCRIPTION = __doc__


def parse_speed(text: str) -> float | None:
    """``recorded`` -> 1.0, ``max`` -> None (no waiting), a number > 0 -> that factor."""
    t = str(text).lower()
    if t == "recorded":
        return 1.0
    if t == "max":
        return None
    try:
        factor = float(t)
    except ValueError:
        factor = 0.0
    if not factor > 0:
        raise ConfigError(f"--speed: invalid value {text!r}; accepted: recorded, max, or a factor > 0")
    return factor


#: A jump between two scans' timestamps longer than this (s, file time, either way) is
#: not waited out: the replay's clock restarts at the later scan (counted as a time jump).
MAX_GAP = 10.0


class ReplaySource:
    """A finite :class:`service.pipeline.ScanSource` over an iterator of scans.

    ``speed``: None = as fast as the pipeline takes them; a factor = the recorded
    gaps divided by it. A replay is ``lossless`` either way (the pump waits for the
    worker and the worker for the sinks), so its result never depends on the load
    of the machine: a replay that cannot keep up falls behind instead of dropping.
    ``limit`` stops after that many scans.

    A replay never waits on a bad clock: a scan whose timestamp is not finite is
    skipped (``bad_timestamps``), and a jump of more than ``max_gap`` seconds
    between consecutive scans restarts the replay's clock there (``time_jumps``).
    An error while reading the file ends the replay (``failure`` says what).
    """

    def __init__(self, scans: Any, speed: float | None = 1.0, limit: int | None = None,
                 name: str = "", max_gap: float = MAX_GAP) -> None:
        self._counters = getattr(scans, "counters", None)
        self.reader = scans
        self._scans = iter(scans)
        self.speed = speed
        self.limit = limit
        self.name = name
        self.max_gap = max_gap
        self.lossless = True
        self.exhausted = False
        self.sent = 0
        self.bad_timestamps = 0
        self.time_jumps = 0
        self.failure = ""
        self._t0_file: float | None = None
        self._t0_wall = 0.0
        self._last_stamp: float | None = None
        self._pending: Any = None
        self._stop = threading.Event()
        self._events: list[DeviceEvent] = []

    def start(self) -> None:
        self._events.append(DeviceEvent("info", f"replaying {self.name}"))

    def _next_scan(self) -> Any | None:
        """The next scan with a finite timestamp, or None at the end (or on a read error)."""
        while True:
            try:
                scan = next(self._scans, None)
            except Exception as exc:  # noqa: BLE001 - a file that cannot be read further
                self.failure = f"{type(exc).__name__}: {exc}"
                return None
            if scan is None or math.isfinite(scan.timestamp):
                return scan
            self.bad_timestamps += 1

    def read(self, timeout: float) -> Any | None:
        if self.exhausted:
            return None
        if self._pending is None:
            if self.limit is not None and self.sent >= self.limit:
                self.exhausted = True
                return None
            self._pending = self._next_scan()
            if self._pending is None:
                self.exhausted = True
                return None
        scan = self._pending
        if self.speed is not None:
            now = time.monotonic()
            if self._t0_file is None:
                self._t0_file, self._t0_wall = scan.timestamp, now
            elif abs(scan.timestamp - self._last_stamp) > self.max_gap:
                self.time_jumps += 1
                self._t0_file, self._t0_wall = scan.timestamp, now
            self._last_stamp = scan.timestamp
            due = self._t0_wall + (scan.timestamp - self._t0_file) / self.speed
            wait = due - time.monotonic()
            if wait > timeout:
                self._stop.wait(timeout)
                return None
            if wait > 0:
                self._stop.wait(wait)
        self._pending = None
        self.sent += 1
        return scan

    def skip_report(self) -> list[str]:
        """One phrase per kind of record the replay skipped or treated, with its count."""
        report = getattr(self.reader, "skip_report", None)
        out = list(report()) if report else []
        if self.bad_timestamps:
            out.append(f"{plural(self.bad_timestamps, 'scan')} with a non-finite timestamp")
        if self.time_jumps:
            out.append(f"{plural(self.time_jumps, 'time jump')} over {self.max_gap:g} s "
                       "not waited out")
        return out

    def problem(self) -> str:
        """Why the file could not be read to its end ("" if it could)."""
        return getattr(self.reader, "truncated", "") or self.failure

    def stop(self) -> None:
        self._stop.set()

    def counters(self) -> dict[str, int]:
        return self._counters() if self._counters else {}

    def poll_events(self) -> list[DeviceEvent]:
        ev, self._events = self._events, []
        return ev


#: Exit status of a replay that could not read its file to the end (cut or corrupt).
EXIT_TRUNCATED = 1


#: ``--measuring-mode``: a 77h mode code (``4``, ``0x04``, ``04h``) or name, with distances.
parse_measuring_mode = validators.measuring_mode("measuring-mode", distances_only=True)


def describe_mode(config: Any) -> str:
    """E.g. ``measuring mode 0x04 (14-bit distances, up to 16.37 m), units mm``."""
    mode = config.measuring_mode
    return (f"measuring mode {mode.value:#04x} ({mode.distance_bits}-bit distances, up to "
            f"{mode.max_range(config.units):.2f} m), units {config.units}")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("replay", help="run a recording (scanlines record or CARMEN log) "
                              "through the pipeline", description=DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE", help="a scanlines record file, a bare device capture "
                   "or a CARMEN log (.clf[.gz])")
    p.add_argument("--speed", default="recorded", metavar="S",
                   help="recorded, max, or a factor such as 2 (default: recorded)")
    p.add_argument("--limit", type=int, default=None, metavar="N",
                   help="stop after N scans (default: the whole file)")
    p.add_argument("--measuring-mode", default=None, metavar="M",
                   help="decode device streams in this 77h measuring mode (0x00-0x06, 0x0f), "
                        "whatever the stream says (default: the mode the stream's own "
                        "74h/77h/B1h replies and header say, else 0x00)")
    add_arguments(p, exclude=("port", "baud"))
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    import os
    import sys

    from service.app import build_service, serve
    from service.recordings import CarmenReplay, RawRecording, detect_format
    from service.tracking import CarmenPoses, check_pose_options

    speed = parse_speed(args.speed)
    if args.limit is not None and args.limit < 1:
        raise ConfigError(f"--limit: invalid value {args.limit}; accepted: an integer >= 1")
    mode = None if args.measuring_mode is None else parse_measuring_mode(args.measuring_mode)
    if not os.path.isfile(args.file):
        raise ConfigError(f"replay: file not found: {args.file}")
    cfg = from_sources(args)
    fmt = detect_format(args.file)
    poses = CarmenPoses(cfg.poses) if fmt == "carmen" and cfg.poses != "none" else None
    if fmt == "carmen":
        scans: Any = CarmenReplay(args.file, on_scan=poses.record if poses else None)
        kind = "CARMEN log"
        check_pose_options(cfg, None, has_odometry=cfg.poses != "odom" or scans.has_odometry())
    else:
        scans = RawRecording(args.file, cfg.variant if "variant" in cfg.given else None,
                             cfg.units if "units" in cfg.given else None, measuring_mode=mode,
                             bare=fmt == "bare", host_log=fmt == "host-log")
        kind = {"raw": "scanlines-raw recording", "bare": "bare device capture",
                "host-log": "host log of the device's telegrams"}[fmt]
        check_pose_options(cfg, f"a {kind}")
    setup_logging()
    source = ReplaySource(scans, speed=speed, limit=args.limit, name=f"{kind} {args.file}")

    def finish(service: Any, st: dict) -> int:
        """The replay's summary; EXIT_TRUNCATED when the file could not be read to its end."""
        pipeline = service.pipeline
        per_scan = pipeline.lines_total / max(1, pipeline.scans)
        print(f"scanlines replay: {pipeline.scans} scans, {per_scan:.2f} lines/scan, dropped "
              f"{st['dropped']}, extraction errors {pipeline.extract_errors}, crc errors "
              f"{st['crc_errors']}", flush=True)
        if isinstance(scans, RawRecording):
            given = {"option": " (--measuring-mode)", "data": " (inferred from the readings: "
                     "nothing in the stream says the mode; --measuring-mode sets it)"}.get(
                         scans.mode_source, "")
            print(f"scanlines replay: decoded in {describe_mode(scans.config)}{given}", flush=True)
        skipped = source.skip_report()
        if skipped:
            print(f"scanlines replay: skipped {'; '.join(skipped)}", flush=True)
        problem = source.problem()
        if problem:
            print(f"scanlines replay: error: {args.file} ends early or is corrupt ({problem}); "
                  f"replayed the {pipeline.scans} scans before", file=sys.stderr, flush=True)
            return EXIT_TRUNCATED
        return 0

    at = "maximum" if speed is None else f"{speed:g}x recorded"
    motion = {"odom": ", tracking with its ODOM records as odometry",
              "log": ", tracking at its FLASER poses"}.get(cfg.poses if poses else "", "")
    return serve(build_service("scanlines replay", cfg, source, pose_hint=poses),
                 started=lambda: [f"{kind} {args.file} at {at} speed{motion}"], finish=finish)
