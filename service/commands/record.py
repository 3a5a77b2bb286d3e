"""``scanlines record``: save the raw device byte stream with timestamps.

The driver sets the device up (rate, variant, units, streaming) exactly as
``scanlines run`` does; every byte the host receives is written as it arrives,
the set-up replies included. ``scanlines replay FILE`` decodes it again.

File format ``scanlines-raw`` version 1 (all integers little-endian)::

    b"SCANLINES-RAW/1\\n"                     16-byte magic
    one line of JSON, then b"\\n":            {"format": "scanlines-raw", "version": 1,
                                              "port": ..., "baud": 500000, "variant": "180/0.5",
                                              "units": "mm", "measuring_mode": 0,
                                              "model": "LMS200", "started": <epoch s>}
    then records, back to back, until EOF:
        float64  t       time.time() when the read that returned these bytes completed
        uint32   n       number of bytes
        n bytes          the bytes as received (device-to-host direction only)

The rate in the header is the one requested; ``units`` and ``measuring_mode``
(the 77h code: how many bits of a value word are distance) are what the device
reported once it was set up (its F4h reply), ``model`` its type (BAh). The
bytes before the switch (at 9600 Bd and the rate probes) are in the file too
and decode as noise or set-up replies (the 74h/77h/B1h replies among them, which
replay reads the device's configuration from). A telegram's last byte left the
device at about ``t - (bytes after it in the same record) * 10 / baud``; replay
uses that. The header line is at most :data:`MAX_HEADER` bytes. A file cut
short (power loss) is read up to its last complete record, and the reader
says so (:attr:`RawRecords.truncated`).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import struct
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

from driver.framing import TelegramDecoder
from service import validators
from service.config import ConfigError

MAGIC = b"SCANLINES-RAW/1\n"
RECORD = struct.Struct("<dI")
#: Longest header line read (bytes); a longer one is not a scanlines-raw header.
MAX_HEADER = 64 * 1024
#: Largest record a reader accepts (bytes): a serial read returns far less, so a
#: longer length is a corrupt record, not a reason to allocate it.
MAX_RECORD = 16 * 1024 * 1024
#: A record time (time.time()) must be within [0, MAX_TIME) s, else it is re-timed.
MAX_TIME = 1e10

log = logging.getLogger("scanlines")


class RawWriter:
    """Appends timestamped chunks to a ``scanlines-raw`` file (thread-safe).

    With ``header`` the magic and header are written at once; without, chunks are
    kept in memory until :meth:`start` writes the header (known only once the
    device is set up) and then them.
    """

    def __init__(self, fh: BinaryIO, header: dict[str, Any] | None = None) -> None:
        self.fh = fh
        self.lock = threading.Lock()
        self.bytes = 0
        self.records = 0
        self._early: list[tuple[float, bytes]] | None = []
        if header is not None:
            self.start(header)

    @property
    def started(self) -> bool:
        return self._early is None

    def start(self, header: dict[str, Any]) -> None:
        """Write the magic and ``header``, then the chunks received before."""
        with self.lock:
            if self._early is None:
                return
            self.fh.write(MAGIC)
            self.fh.write(json.dumps({"format": "scanlines-raw", "version": 1} | header).encode() + b"\n")
            early, self._early = self._early, None
            for t, data in early:
                self._put(t, data)

    def write(self, t: float, data: bytes) -> None:
        with self.lock:
            if self._early is not None:
                self._early.append((t, data))
            else:
                self._put(t, data)

    def _put(self, t: float, data: bytes) -> None:
        self.fh.write(RECORD.pack(t, len(data)))
        self.fh.write(data)
        self.bytes += len(data)
        self.records += 1


class TappedDecoder(TelegramDecoder):
    """A TelegramDecoder that also hands every chunk it is fed to ``tap(t, bytes)``."""

    def __init__(self, tap, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._tap = tap

    def feed(self, data):
        if data:
            self._tap(time.time(), bytes(data))
        return super().feed(data)


class RecordingError(ValueError):
    """A file that is not a readable ``scanlines-raw`` recording (exit status 2)."""

    exit_code = 2


#: Header keys a reader uses, with the JSON types they must have.
HEADER_TYPES: dict[str, tuple[type, ...]] = {
    "format": (str,), "version": (int,), "port": (str,), "baud": (int,), "variant": (str,),
    "units": (str,), "measuring_mode": (int,), "model": (str,), "started": (int, float),
}


def parse_header(line: bytes, path: str | Path = "") -> dict[str, Any]:
    """The header object of a ``scanlines-raw`` file from its JSON line; RecordingError
    (one line, naming the file) if it is no JSON object or a key has the wrong type."""
    try:
        header = json.loads(line)
    except (ValueError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{path}: the scanlines-raw header is not valid JSON ({exc})") from None
    if not isinstance(header, dict):
        raise RecordingError(f"{path}: the scanlines-raw header is a JSON {type(header).__name__}, "
                             "not an object")
    for key, types in HEADER_TYPES.items():
        value = header.get(key)
        if value is not None and (not isinstance(value, types) or isinstance(value, bool)):
            names = " or ".join({int: "an integer", float: "a number", str: "a string"}[t] for t in types)
            raise RecordingError(f"{path}: header key {key!r} is {value!r}; accepted: {names}")
    return header


class RawRecords:
    """Iterates over the ``(t, bytes)`` records of an open ``scanlines-raw`` file
    (positioned after the header), closing it at the end.

    A record whose time is not a time (NaN, infinite, outside [0, MAX_TIME)) keeps its
    bytes and is timed after the one before it (counted in ``retimed``). A record
    length beyond :data:`MAX_RECORD` or the end of the file ends the read there
    (``truncated`` says why), as does a file cut inside a record.
    """

    def __init__(self, fh: BinaryIO, baud: int = 38400) -> None:
        self._fh = fh
        self._byte_time = 10 / baud
        self.records = 0
        self.retimed = 0
        self.truncated = ""

    def __iter__(self) -> Iterator[tuple[float, bytes]]:
        last_t = 0.0
        with self._fh as fh:
            while True:
                offset = fh.tell()
                head = fh.read(RECORD.size)
                if not head:
                    return
                if len(head) < RECORD.size:
                    self.truncated = f"cut inside a record header at byte {offset}"
                    return
                t, n = RECORD.unpack(head)
                if n > MAX_RECORD:
                    self.truncated = (f"corrupt record length {n} at byte {offset} "
                                      f"(at most {MAX_RECORD}); the rest is not read")
                    return
                data = fh.read(n)
                if len(data) < n:
                    self.truncated = (f"cut inside a record at byte {offset} "
                                      f"({len(data)} of {n} bytes)")
                    return
                if not (math.isfinite(t) and 0 <= t < MAX_TIME):
                    self.retimed += 1
                    t = last_t + n * self._byte_time
                last_t = t
                self.records += 1
                yield t, data


def read_raw(path: str | Path) -> tuple[dict[str, Any], RawRecords]:
    """The header and an iterator over ``(t, bytes)`` records of a ``scanlines-raw`` file.

    Raises :class:`RecordingError` for a file without the magic, a header line
    longer than :data:`MAX_HEADER`, bad JSON, or a key of the wrong type.
    """
    fh = open(path, "rb")  # noqa: SIM115 - closed by the iterator
    try:
        if fh.read(len(MAGIC)) != MAGIC:
            raise RecordingError(f"{path} is not a scanlines-raw recording")
        line = fh.readline(MAX_HEADER + 1)
        if not line.endswith(b"\n"):
            raise RecordingError(f"{path}: the scanlines-raw header line has no end within "
                                 f"{MAX_HEADER} bytes")
        header = parse_header(line, path)
        baud = header.get("baud") or 38400
        if baud <= 0:
            raise RecordingError(f"{path}: header key 'baud' is {baud!r}; accepted: an integer > 0")
    except BaseException:
        fh.close()
        raise
    return header, RawRecords(fh, baud)


def is_raw(path: str | Path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(len(MAGIC)) == MAGIC


def device_header(config: Any) -> dict[str, Any]:
    """Header keys from the session's ``DeviceConfig`` (None before set-up: nothing)."""
    if config is None:
        return {}
    return {"units": str(config.units), "measuring_mode": int(config.measuring_mode),
            "model": config.model}


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("record", help="save the raw byte stream of a laser (for replay)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", required=True, metavar="PATH", help="serial port of the laser")
    p.add_argument("--out", required=True, metavar="FILE", help="recording to write (overwritten)")
    p.add_argument("--baud", default="38400", metavar="B",
                   help="rate to stream at: 9600, 19200, 38400, 500000 (default: 38400)")
    p.add_argument("--variant", default="180/0.5", metavar="A/R",
                   help="angle/resolution in degrees (default: 180/0.5)")
    p.add_argument("--units", default="mm", metavar="U", help="mm or cm (default: mm)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until Ctrl-C / SIGTERM)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from driver.session import LMS2xx
    from service.console import setup_logging
    from service.pipeline import ShutdownSignals

    baud, variant = validators.baud()(args.baud), validators.variant()(args.variant)
    units = validators.units()(args.units)
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration: invalid value {args.duration}; accepted: seconds > 0")
    setup_logging()
    out = Path(args.out)
    try:
        fh = out.open("wb")
    except OSError as exc:
        raise ConfigError(f"--out: cannot write {out}: {exc.strerror}") from None
    stop = threading.Event()
    scans = 0
    with fh, ShutdownSignals(stop):
        header = {"port": args.port, "baud": baud, "variant": variant, "units": units,
                  "started": time.time()}
        # The header waits for the device's own configuration (units, measuring mode);
        # the set-up bytes received meanwhile are kept and written after it.
        writer = RawWriter(fh)
        session = LMS2xx(args.port, baud=baud, variant=variant, units=units, queue_size=8)
        # Every byte the reader thread receives goes to the file first (no driver change needed).
        session._decoder = TappedDecoder(writer.write, from_device=True, address=session.address)
        try:
            session.open()
        finally:
            writer.start(header | device_header(session.config))
        t0 = time.monotonic()
        print(f"scanlines record: recording {args.port} at {baud} Bd to {out}; Ctrl-C to stop",
              file=sys.stderr, flush=True)
        try:
            while not stop.is_set():
                if args.duration is not None and time.monotonic() - t0 >= args.duration:
                    break
                try:
                    session.read_scan(0.2)
                    scans += 1
                except Exception as exc:  # noqa: BLE001 - timeouts while reconnecting
                    if getattr(exc, "exit_code", None) is not None and not session.is_open:
                        raise
        finally:
            session.close()
    print(f"scanlines record: {scans} scans, {writer.bytes} bytes in {writer.records} records "
          f"-> {out}", file=sys.stderr)
    return 0
