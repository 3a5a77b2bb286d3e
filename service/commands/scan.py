"""``scanlines scan``: read scans from an LMS2xx and print them, one per line.

JSON (the default) prints one object per scan: ``sequence``, ``timestamp``
(seconds since the epoch of the telegram's last byte), ``scan_counter`` (the
device's, null unless real-time indices are on), ``ranges`` in metres (null for
no return) and ``angles`` in radians (0 at the device's right, counter-clockwise),
``first`` (the 0-based number of the first value, 0 unless ``--subrange``) and
``means`` (scans averaged into each value, 1 unless ``--mean``).
``--mean N`` streams the mean of every N scans (20h 26h), ``--subrange
FIRST:LAST`` only values FIRST..LAST, 1-based (20h 27h); both together: 20h 28h.
``--format text`` prints a short human line per scan instead. Without
``--port`` the built-in emulator is started, so the command always works.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import time

import numpy as np

from driver import messages
from driver.errors import ConfigError
from driver.scan import Scan, Units, Variant
from driver.session import LMS2xx
from service import arguments


def _count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of scans (0 or more; "
                                         "0 reads until interrupted)")
    return n


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"{text!r} is not a time in seconds (> 0)")
    return value


def _means(text: str) -> int:
    lo, hi = messages.MEANS_RANGE
    try:
        return messages.check_means(int(text))
    except (ValueError, ConfigError):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of scans to average "
                                         f"({lo}..{hi})") from None


def _subrange(text: str) -> tuple[int, int]:
    lo, hi = messages.SUBRANGE_LIMITS
    try:
        first, last = (int(part) for part in text.split(":"))
        return messages.check_subrange(first, last)
    except (ValueError, ConfigError):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a sub-range FIRST:LAST of value numbers, "
            f"{lo} <= FIRST <= LAST <= {hi} (and at most the variant's values: 181 for "
            "180/1, 361 for 180/0.5, 101, 201, 401 for 100/1, 100/0.5, 100/0.25)") from None


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "scan", help="read scans from an LMS2xx and print them",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", metavar="PATH",
                   help="serial device of the scanner (default: start the built-in emulator)")
    p.add_argument("--baud", type=arguments.baud, default=38400, metavar="B",
                   help=f"rate to talk at: {arguments.RATES_TEXT} (default 38400)")
    p.add_argument("--variant", type=arguments.variant, default=Variant(180, 50), metavar="FOV/RES",
                   help=f"field of view / resolution in degrees: {arguments.VARIANTS_TEXT} "
                        "(default 180/0.5)")
    p.add_argument("--units", type=arguments.units, default=Units.MM, metavar="U",
                   help="distance unit of the device: mm or cm (default mm)")
    p.add_argument("--mean", type=_means, default=1, metavar="N",
                   help="stream the mean of every N scans, 2..250 (20h 26h; default: every scan)")
    p.add_argument("--subrange", type=_subrange, default=None, metavar="FIRST:LAST",
                   help="stream only values FIRST..LAST of each scan, 1-based, 1..401 and at "
                        "most the variant's values (20h 27h; with --mean 20h 28h)")
    p.add_argument("--count", type=_count, default=10, metavar="N",
                   help="scans to print, 0 for no limit (default 10)")
    p.add_argument("--format", choices=("json", "text"), default="json",
                   help="one JSON object or one short text line per scan (default json)")
    p.add_argument("--timeout", type=_seconds, default=10.0, metavar="S",
                   help="give up when no scan arrives for this long (default 10 s)")
    p.set_defaults(func=run)


def scan_to_json(scan: Scan) -> str:
    """One scan as a JSON object: ranges in metres (null for no return), angles in radians."""
    ranges = np.round(scan.ranges, 4).astype(object)
    ranges[~np.isfinite(scan.ranges)] = None
    return json.dumps({
        "sequence": scan.sequence,
        "timestamp": round(scan.timestamp, 6),
        "scan_counter": scan.scan_counter,
        "ranges": ranges.tolist(),
        "angles": np.round(scan.angles, 6).tolist(),
        "first": scan.first,
        "means": scan.means,
    }, separators=(",", ":"))


def scan_to_text(scan: Scan) -> str:
    """A short human line: sequence, time, how many readings have a range, their spread."""
    valid = scan.ranges[np.isfinite(scan.ranges)]
    when = time.strftime("%H:%M:%S", time.localtime(scan.timestamp))
    when += f".{int(scan.timestamp % 1 * 1000):03d}"
    line = f"#{scan.sequence:<6d} {when}  {len(valid):3d}/{len(scan)} returns"
    if len(valid):
        line += (f"  min {valid.min():6.3f} m  median {np.median(valid):6.3f} m"
                 f"  max {valid.max():6.3f} m")
    return line


class _Terminated(Exception):
    """SIGTERM arrived: unwind like Ctrl-C, so the session's close() puts the device back
    to 25h and 9600 Bd (the default action would kill the process with it streaming)."""


def _on_sigterm(signum, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second one kills at once
    raise _Terminated()


def run(args: argparse.Namespace) -> int:
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _run(args)
    except _Terminated:
        return 0
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run(args: argparse.Namespace) -> int:
    if args.subrange and args.subrange[1] > args.variant.n_values:
        print(f"scanlines scan: error: argument --subrange: {args.subrange[0]}:"
              f"{args.subrange[1]} goes beyond the {args.variant.n_values} values of "
              f"--variant {args.variant} (LAST 1..{args.variant.n_values})", file=sys.stderr)
        return 2
    with contextlib.ExitStack() as stack:
        port = args.port
        if port is None:
            from fixtures.emulator import Emulator

            emulator = stack.enter_context(Emulator())
            emulator.wait_for(lambda e: not e.booting, timeout=5.0)  # its 90h is out
            port = emulator.path
            print(f"scanlines scan: no --port given, using the built-in emulator at {port}",
                  file=sys.stderr)
        session = stack.enter_context(
            LMS2xx(port, baud=args.baud, variant=args.variant, units=args.units,
                   means=args.mean, subrange=args.subrange))
        print(f"scanlines scan: {port}: {session.model_text or 'LMS2xx'} at {args.baud} Bd, "
              f"variant {args.variant}, {args.units}", file=sys.stderr)
        fmt = scan_to_json if args.format == "json" else scan_to_text
        printed = 0
        try:
            for scan in session.scans(timeout=args.timeout):
                sys.stdout.write(fmt(scan) + "\n")
                sys.stdout.flush()
                printed += 1
                if args.count and printed >= args.count:
                    break
        except BrokenPipeError:
            # The reader went away (e.g. `| head`): not an error. Point stdout at
            # /dev/null so the interpreter's final flush does not complain.
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0
