"""``scanlines record``: save the raw device byte stream with timestamps.

The driver sets the device up (rate, variant, units, streaming) exactly as
``scanlines run`` does; every byte the host receives is written as it arrives,
the set-up replies included. ``scanlines replay FILE`` decodes it again.

File format ``scanlines-raw`` version 1 (all integers little-endian)::

    b"SCANLINES-RAW/1\\n"                     16-byte magic
    one line of JSON, then b"\\n":            {"format": "scanlines-raw", "version": 1,
                                              "port": ..., "baud": 500000, "variant": "180/0.5",
                                              "units": "mm", "started": <epoch s>}
    then records, back to back, until EOF:
        float64  t       time.time() when the read that returned these bytes completed
        uint32   n       number of bytes
        n bytes          the bytes as received (device-to-host direction only)

The rate in the header is the one requested; the bytes before the switch (at
9600 Bd and the rate probes) are in the file too and decode as noise or
set-up replies. A telegram's last byte left the device at about
``t - (bytes after it in the same record) * 10 / baud``; replay uses that.
A file cut short (power loss) is read up to its last complete record.
"""

from __future__ import annotations

import argparse
import json
import logging
import struct
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

from driver.framing import TelegramDecoder
from service.config import ConfigError, _baud, _choice, _variant

MAGIC = b"SCANLINES-RAW/1\n"
RECORD = struct.Struct("<dI")

log = logging.getLogger("scanlines")


class RawWriter:
    """Appends timestamped chunks to a ``scanlines-raw`` file (thread-safe)."""

    def __init__(self, fh: BinaryIO, header: dict[str, Any]) -> None:
        self.fh = fh
        self.lock = threading.Lock()
        self.bytes = 0
        self.records = 0
        fh.write(MAGIC)
        fh.write(json.dumps({"format": "scanlines-raw", "version": 1} | header).encode() + b"\n")

    def write(self, t: float, data: bytes) -> None:
        with self.lock:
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


def read_raw(path: str | Path) -> tuple[dict[str, Any], Iterator[tuple[float, bytes]]]:
    """The header and an iterator over ``(t, bytes)`` records of a ``scanlines-raw`` file."""
    fh = open(path, "rb")  # noqa: SIM115 - closed by the iterator
    if fh.read(len(MAGIC)) != MAGIC:
        fh.close()
        raise ValueError(f"{path} is not a scanlines-raw recording")
    header = json.loads(fh.readline())

    def records() -> Iterator[tuple[float, bytes]]:
        with fh:
            while True:
                head = fh.read(RECORD.size)
                if len(head) < RECORD.size:
                    return
                t, n = RECORD.unpack(head)
                data = fh.read(n)
                if len(data) < n:
                    return
                yield t, data

    return header, records()


def is_raw(path: str | Path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(len(MAGIC)) == MAGIC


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
    from service.commands.run import setup_logging
    from service.pipeline import ShutdownSignals

    baud, variant = _baud(args.baud), _variant(args.variant)
    units = _choice("units", ("mm", "cm"))(args.units)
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
        writer = RawWriter(fh, {"port": args.port, "baud": baud, "variant": variant,
                                "units": units, "started": time.time()})
        session = LMS2xx(args.port, baud=baud, variant=variant, units=units, queue_size=8)
        # Every byte the reader thread receives goes to the file first (no driver change needed).
        session._decoder = TappedDecoder(writer.write, from_device=True, address=session.address)
        session.open()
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
