"""``scanlines record``: save the raw device byte stream with timestamps.

The driver sets the device up (rate, variant, units, streaming) exactly as
``scanlines run`` does; every byte the host receives is written as it arrives,
the set-up replies included. ``scanlines replay FILE`` decodes it again.

File format ``scanlines-raw`` version 1: see :mod:`service.recordings`.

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
import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any

from service import validators
from service.config import ConfigError

log = logging.getLogger("scanlines")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("record", help="save the raw byte stream of a laser (for replay)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", required=True, metavar="PATH", help="serial port of the laser")
    p.add_argument("--out", required=True, metavar="FILE", help="recording to write (overwritten)")
    p.add_argument("--baud", default="38400", metavar="B",
                   help=f"rate to stream at: {validators.RATES_TEXT} (default: 38400)")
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
    from service.recordings import RawRecording, RawWriter, device_header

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
    with fh, ShutdownSignals(stop):
        header = {"port": args.port, "baud": baud, "variant": variant, "units": units,
                  "started": time.time()}
        # The header waits for the device's own configuration (units, measuring mode);
        # the set-up bytes received meanwhile are kept and written after it.
        writer = RawWriter(fh)
        # Every byte of the device's stream goes to the file first.
        session = LMS2xx(args.port, baud=baud, variant=variant, units=units, queue_size=8,
                         on_bytes=writer.write)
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
                except Exception as exc:  # noqa: BLE001 - timeouts while reconnecting
                    if getattr(exc, "exit_code", None) is not None and not session.is_open:
                        raise
        finally:
            session.close()
    # Counted as a replay will find them: the file also holds the scans the loop did not
    # take from the session's queue, and those that arrived while the stream stopped.
    scans = sum(1 for _ in RawRecording(str(out)))
    print(f"scanlines record: {scans} scans, {writer.bytes} bytes in {writer.records} records "
          f"-> {out}", file=sys.stderr)
    return 0
