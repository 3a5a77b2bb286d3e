"""``scanlines replay FILE``: run a recording through the live pipeline.

FILE is a ``scanlines record`` file (the raw device bytes, decoded again by
the driver's codec), a CARMEN log (``FLASER`` lines, plain or ``.gz``, as in
``../shared/data``), or a bare device-to-host byte capture without header
(such as ``lms200-real-38400.bin``; timed by its wire time at 38400 Bd). Scans go through the same hand-off, line extraction and
sinks as ``scanlines run``, so the same subscribers and viewer work. Speed:
``recorded`` (the file's own timing), ``max`` (as fast as extraction allows),
or a factor such as ``2`` (twice as fast). Nothing is dropped at any speed: a
replay that cannot keep up falls behind.
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from service.config import ConfigError, add_arguments, from_sources
from service.sinks import DeviceEvent, report_delivery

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


#: The rate a bare capture (no header) is assumed to have been taken at.
BARE_CAPTURE_BAUD = 38400


def _bare_records(path: str, chunk: int = 4096) -> Iterator[tuple[float, bytes]]:
    t0 = time.time()
    sent = 0
    with open(path, "rb") as fh:
        while data := fh.read(chunk):
            sent += len(data)
            yield t0 + sent * 10 / BARE_CAPTURE_BAUD, data


def is_text_log(path: str) -> bool:
    """A CARMEN log: gzip, or printable ASCII at the start."""
    with open(path, "rb") as fh:
        head = fh.read(512)
    if head[:2] == b"\x1f\x8b":
        return True
    return bool(head) and all(b in b"\t\r\n" or 32 <= b < 127 for b in head)


class RawRecording:
    """Iterates over the ``driver.scan.Scan`` objects of a ``scanlines-raw`` recording,
    decoded with the driver's codec; corrupt telegrams are counted by ``decoder`` and
    skipped, B0 replies that do not fit the variant are skipped."""

    def __init__(self, path: str, variant: str | None = None, units: str | None = None) -> None:
        from driver.framing import TelegramDecoder
        from driver.scan import DeviceConfig
        from service.commands.record import is_raw, read_raw

        if is_raw(path):
            self.header, self._records = read_raw(path)
        else:  # a bare capture: no timestamps, so time it by its bytes on the wire
            self.header, self._records = {"baud": BARE_CAPTURE_BAUD}, _bare_records(path)
        self.baud = int(self.header.get("baud", 38400))
        self.config = DeviceConfig(variant=variant or self.header.get("variant", "180/0.5"),
                                   units=units or self.header.get("units", "mm"), baud=self.baud)
        self.decoder = TelegramDecoder(from_device=True, address=None)

    def __iter__(self) -> Iterator[Any]:
        from driver import messages
        from driver.errors import DriverError
        from driver.framing import Telegram
        from driver.scan import decode_scan

        byte_time = 10 / self.baud
        seq = 0
        for t, data in self._records:
            events = self.decoder.feed(data)
            offset = self.decoder.offset
            for ev in events:
                if not isinstance(ev, Telegram) or ev.command != 0xB0:
                    continue
                try:
                    values = messages.parse_reply(ev)
                    scan = decode_scan(values, self.config,
                                       timestamp=t - (offset - ev.end) * byte_time, sequence=seq)
                except (DriverError, ValueError):
                    continue
                seq += 1
                yield scan

    def counters(self) -> dict[str, int]:
        st = self.decoder.stats
        return {"crc_errors": st.crc_errors, "resyncs": st.resyncs}


def carmen_scans(path: str) -> Iterator[Any]:
    """``driver.scan.Scan`` objects from a CARMEN log (``mapping.carmen.read_carmen``)."""
    from driver.scan import DeviceConfig, Reason, Scan, Variant
    from mapping.carmen import read_carmen

    configs: dict[int, DeviceConfig] = {}
    for seq, cs in enumerate(read_carmen(path)):
        n = len(cs.ranges)
        if n not in configs:
            try:
                configs[n] = DeviceConfig(variant=Variant.from_n_values(n))
            except Exception:  # noqa: BLE001 - e.g. 180 beams: not a device variant; metadata only
                configs[n] = DeviceConfig()
        reasons = np.where(np.isnan(cs.ranges), Reason.NO_MEASUREMENT, Reason.OK).astype(np.uint16)
        yield Scan(np.asarray(cs.ranges, dtype=float), np.asarray(cs.angles, dtype=float), reasons,
                   np.zeros(n, np.uint8), float(cs.timestamp), seq, None, None, None, configs[n])


class ReplaySource:
    """A finite :class:`service.pipeline.ScanSource` over an iterator of scans.

    ``speed``: None = as fast as the pipeline takes them; a factor = the recorded
    gaps divided by it. A replay is ``lossless`` either way (the pump waits for the
    worker and the worker for the sinks), so its result never depends on the load
    of the machine: a replay that cannot keep up falls behind instead of dropping.
    ``limit`` stops after that many scans.
    """

    def __init__(self, scans: Any, speed: float | None = 1.0, limit: int | None = None,
                 name: str = "") -> None:
        self._counters = getattr(scans, "counters", None)
        self._scans = iter(scans)
        self.speed = speed
        self.limit = limit
        self.name = name
        self.lossless = True
        self.exhausted = False
        self.sent = 0
        self._t0_file: float | None = None
        self._t0_wall = 0.0
        self._pending: Any = None
        self._stop = threading.Event()
        self._events: list[DeviceEvent] = []

    def start(self) -> None:
        self._events.append(DeviceEvent("info", f"replaying {self.name}"))

    def read(self, timeout: float) -> Any | None:
        if self.exhausted:
            return None
        if self._pending is None:
            if self.limit is not None and self.sent >= self.limit:
                self.exhausted = True
                return None
            self._pending = next(self._scans, None)
            if self._pending is None:
                self.exhausted = True
                return None
        scan = self._pending
        if self.speed is not None:
            if self._t0_file is None:
                self._t0_file, self._t0_wall = scan.timestamp, time.monotonic()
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

    def stop(self) -> None:
        self._stop.set()

    def counters(self) -> dict[str, int]:
        return self._counters() if self._counters else {}

    def poll_events(self) -> list[DeviceEvent]:
        ev, self._events = self._events, []
        return ev


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("replay", help="run a recording (scanlines record or CARMEN log) "
                              "through the pipeline", description=DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE", help="a scanlines record file or a CARMEN log (.clf[.gz])")
    p.add_argument("--speed", default="recorded", metavar="S",
                   help="recorded, max, or a factor such as 2 (default: recorded)")
    p.add_argument("--limit", type=int, default=None, metavar="N",
                   help="stop after N scans (default: the whole file)")
    add_arguments(p, exclude=("port", "baud"))
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    import os
    import sys

    from service.commands.record import is_raw
    from service.commands.run import build_sinks, describe_outputs, setup_logging
    from service.pipeline import Pipeline, ShutdownSignals
    from service.warmup import LineExtractor, NumbaWarmup

    speed = parse_speed(args.speed)
    if args.limit is not None and args.limit < 1:
        raise ConfigError(f"--limit: invalid value {args.limit}; accepted: an integer >= 1")
    if not os.path.isfile(args.file):
        raise ConfigError(f"replay: file not found: {args.file}")
    cfg = from_sources(args)
    setup_logging()
    if is_raw(args.file) or not is_text_log(args.file):
        scans = RawRecording(args.file, cfg.variant if "variant" in cfg.given else None,
                             cfg.units if "units" in cfg.given else None)
        kind = "scanlines-raw recording" if is_raw(args.file) else "bare device capture"
    else:
        scans = carmen_scans(args.file)
        kind = "CARMEN log"
    source = ReplaySource(scans, speed=speed, limit=args.limit, name=f"{kind} {args.file}")
    sinks = build_sinks(cfg)
    # As in `scanlines run`: numpy at once, numba when its kernels are ready. Both backends
    # make the same decisions on the same draws, so the switch does not change the lines.
    extractor = LineExtractor(cfg.method, backend="numpy")
    pipeline = Pipeline(source, sinks, extract=extractor, sensor=cfg.sensor, method=cfg.method,
                        lossless=source.lossless, lost_after=float("inf"), warmup=NumbaWarmup(extractor))
    stop = threading.Event()
    with ShutdownSignals(stop):
        pipeline.start(open_sinks_first=True)
        for line in describe_outputs(cfg, sinks):
            print(f"scanlines replay: {line}", flush=True)
        print(f"scanlines replay: {kind} {args.file} at "
              f"{'maximum' if speed is None else f'{speed:g}x recorded'} speed", flush=True)
        try:
            pipeline.run(stop, cfg.status_interval)
        finally:
            clean = pipeline.stop()
    st = pipeline.status(reset_window=False)
    per_scan = pipeline.lines_total / max(1, pipeline.scans)
    print(f"scanlines replay: {pipeline.scans} scans, {per_scan:.2f} lines/scan, dropped "
          f"{st['dropped']}, extraction errors {pipeline.extract_errors}, crc errors "
          f"{st['crc_errors']}", flush=True)
    status = report_delivery("scanlines replay", st)  # 1 if a sink got none of the scans
    if not clean or any(getattr(s, "needs_hard_exit", False) for s in sinks):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status
