"""Reader for CARMEN log files (``FLASER`` laser messages), for real-data evaluation.

A CARMEN ``FLASER`` line is::

    FLASER n r_1 ... r_n x y theta odom_x odom_y odom_theta ipc_timestamp hostname logger_timestamp

with ``n`` ranges in metres. The message carries no angles: the logs used here
(``../shared/data``, see its README) span 180 deg counter-clockwise starting at
-90 deg (the robot's right). We map them to the LMS scan-frame convention of
``docs/DESIGN.md`` (beam angle 0 = the device's right, pi/2 straight ahead) by
adding pi/2, so a 361-beam log covers 0..pi and a 180-beam log 0..179 deg.

The LMS2xx reports "no return" with reserved distance words 0x1FF7..0x1FFF
(:data:`NO_RETURN_CODES`); the logs keep them as ranges, in metres: 81.83 /
81.91 m in cm mode, 8.183 .. 8.191 m in mm mode. They become NaN here (any
code of the device, in either unit, not only the two named in the data
README: laserazos also holds 1111 readings of 8.187 m = 0x1FFB, "signal to
noise too low", which no real 8 m-mode distance can be). Other message types
(``PARAM``, ``ODOM``, ``NEFF``, comments) are skipped; malformed ``FLASER``
lines are counted in :class:`CarmenStats` and skipped, never raised.
"""

from __future__ import annotations

import gzip
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: The LMS2xx's reserved distance words (no measurement, dazzle, overflow, SNR too
#: low, read error, too far: 1FFF, 1FFE, 1FFD, 1FFB, 1FFA, 1FF7) and 1FF8/1FF9/1FFC,
#: which the device also reserves. Any distance equal to one of them in cm or in mm
#: is a no-return.
NO_RETURN_CODES = tuple(range(0x1FF7, 0x2000))
_CODE_METRES = np.array([c / 100.0 for c in NO_RETURN_CODES] + [c / 1000.0 for c in NO_RETURN_CODES])
#: A code matches a logged range within this tolerance (m); logs print >= 3 decimals
#: in mm mode and 2 in cm mode, so no real distance is within it of a code.
_CODE_TOLERANCE = 5e-5


@dataclass(frozen=True)
class CarmenScan:
    """One ``FLASER`` message.

    ``ranges`` in metres (NaN for no-return codes), ``angles`` in radians in the
    LMS scan frame (0 = right, counter-clockwise), ``timestamp`` the IPC timestamp
    (seconds), ``pose`` the logged (x, y, theta) (metres, radians), ``line`` the
    1-based line number in the file.
    """

    ranges: np.ndarray
    angles: np.ndarray
    timestamp: float
    pose: tuple[float, float, float]
    line: int


@dataclass
class CarmenStats:
    """What a read saw: ``scans`` yielded, ``skipped`` malformed FLASER lines,
    ``no_return`` readings mapped to NaN."""

    scans: int = 0
    skipped: int = 0
    no_return: int = 0


def beam_angles(n: int, first_deg: float = -90.0, fov_deg: float = 180.0) -> np.ndarray:
    """Scan-frame angles (rad) of an ``n``-beam CARMEN scan starting at ``first_deg``.

    The resolution is the one of the LMS variants (1, 0.5 or 0.25 deg) for which
    ``n`` beams fill ``fov_deg``, with or without the closing beam (180 beams at
    1 deg end at +89 deg; 361 beams at 0.5 deg end at +90 deg).
    """
    for res in (1.0, 0.5, 0.25):
        steps = round(fov_deg / res)
        if n in (steps, steps + 1):
            break
    else:
        raise ValueError(
            f"cannot infer the angular resolution of a {n}-beam scan over {fov_deg} deg "
            f"(expected {fov_deg / 1.0:.0f}/{fov_deg / 0.5:.0f}/{fov_deg / 0.25:.0f} beams, or one more)"
        )
    return np.deg2rad(first_deg + res * np.arange(n)) + math.pi / 2


def no_return_mask(ranges: np.ndarray) -> np.ndarray:
    """True where a logged range (m) is one of the device's no-return codes."""
    r = np.asarray(ranges, dtype=float)
    near = np.abs(r[:, None] - _CODE_METRES[None, :]) <= _CODE_TOLERANCE
    return near.any(axis=1)


def parse_flaser(text: str, line: int = 0) -> CarmenScan | None:
    """Parse one log line; ``None`` if it is not a ``FLASER`` message.

    Raises ValueError for a ``FLASER`` line that is malformed (wrong count,
    non-numeric fields).
    """
    if not text.startswith("FLASER"):
        return None
    fields = text.split()
    try:
        n = int(fields[1])
    except (IndexError, ValueError):
        raise ValueError(f"line {line}: FLASER without a beam count") from None
    if n <= 0 or len(fields) < 2 + n + 7:
        raise ValueError(f"line {line}: FLASER with {n} beams has {len(fields)} fields, expected {2 + n + 9}")
    try:
        values = np.array(fields[2:2 + n + 7], dtype=float)
    except ValueError:
        raise ValueError(f"line {line}: FLASER with non-numeric ranges or pose") from None
    ranges = values[:n]
    if not np.all(np.isfinite(ranges)) or np.any(ranges < 0):
        raise ValueError(f"line {line}: FLASER with negative or non-finite ranges")
    ranges = np.where(no_return_mask(ranges), np.nan, ranges)
    x, y, theta = values[n:n + 3]
    timestamp = float(values[n + 6])
    return CarmenScan(ranges, beam_angles(n), timestamp, (float(x), float(y), float(theta)), line)


def read_carmen(path: str | Path, stats: CarmenStats | None = None,
                limit: int | None = None) -> Iterator[CarmenScan]:
    """Yield the ``FLASER`` scans of a CARMEN log (plain or ``.gz``), in file order.

    Malformed ``FLASER`` lines are counted in ``stats.skipped`` and skipped;
    ``limit`` stops after that many scans.
    """
    stats = stats if stats is not None else CarmenStats()
    path = Path(path)
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", encoding="ascii", errors="replace") as fh:
        for number, text in enumerate(fh, start=1):
            try:
                scan = parse_flaser(text, number)
            except ValueError:
                stats.skipped += 1
                continue
            if scan is None:
                continue
            stats.scans += 1
            stats.no_return += int(np.isnan(scan.ranges).sum())
            yield scan
            if limit is not None and stats.scans >= limit:
                return
