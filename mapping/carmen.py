"""Reader for CARMEN log files (``FLASER`` laser messages), for real-data evaluation.

A CARMEN ``FLASER`` line is::

    FLASER n r_1 ... r_n x y theta odom_x odom_y odom_theta ipc_timestamp hostname logger_timestamp

with ``n`` ranges in metres. The message carries no angles: the logs used here
(``../shared/data``, see its README) span 180 deg counter-clockwise starting at
-90 deg (the robot's right). We map them to the LMS scan-frame convention of
``docs/DESIGN.md`` (beam angle 0 = the device's right, pi/2 straight ahead) by
adding pi/2, so a 361-beam log covers 0..pi and a 180-beam log 0..179 deg.

"No return" is logged as a range, and how depends on the logger and the unit
the laser was in, so it is decided per log from the log itself
(:class:`RangeRules`):

- ``PARAM robot_front_laser_max`` (CARMEN's maximum range of the front laser,
  metres), where the log has it: a range at or above it is a no-return (Radish
  logs mark one with values at or just above the maximum, e.g. 50.0-51.3 m for
  a 50 m maximum, 81.91 m for 80.99 m).
- The LMS2xx's reserved distance words (:data:`NO_RETURN_CODES`: 0x1FF7..0x1FFF
  in the 8/80 m modes; 0x3FF7.. in the 16 m, 0x7FF7.. in the 32 m modes), but
  only in the unit the log's values are in: a log whose values are all whole
  centimetres is in cm units (codes 81.83 .. 81.91 m; a real 8.19 m stays a
  range), one with millimetres in mm units (8.183 .. 8.191 m if no value exceeds
  8.191 m, else the 16 m or 32 m codes: 16.375 .. 16.383 m, 32.759 .. 32.767 m);
  values finer than 1 mm are no LMS unit and get no code table. laserazos holds
  1111 readings of 8.187 m = 0x1FFB, "signal to noise too low".

The resolution and the largest value are learnt as the log is read (the finest
resolution and largest value seen so far, this scan included), so a stream is
never read twice. Other message types (``ODOM``, ``NEFF``, comments) are
skipped; malformed ``FLASER`` lines (wrong field count, non-numeric, NaN or
infinite values, negative ranges or ranges over :data:`MAX_RANGE`, a timestamp
that is no time) are counted by
reason in :class:`CarmenStats` and skipped, never raised.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gzip
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: The LMS2xx's reserved distance words of the 8/80 m modes (no measurement, dazzle,
#: overflow, SNR too low, read error, too far: 1FFF, 1FFE, 1FFD, 1FFB, 1FFA, 1FF7, and
#: 1FF8/1FF9/1FFC, which the device also reserves); the 16 m and 32 m modes use the
#: same low nibbles on 0x3FF0 and 0x7FF0.
NO_RETURN_CODES = tuple(range(0x1FF7, 0x2000))
CM, MM = 0.01, 0.001
#: No-return bands (first code, last code) in metres, per unit: cm units exist only
#: in the 8/80 m modes; mm units in the 8, 16 and 32 m modes (13, 14, 15 bits).
CODE_BANDS = {
    CM: ((0x1FF7 * CM, 0x1FFF * CM),),
    MM: ((0x1FF7 * MM, 0x1FFF * MM), (0x3FF7 * MM, 0x3FFF * MM), (0x7FF7 * MM, 0x7FFF * MM)),
}
#: Logs print ranges with a few decimals; two values this close (m) are the same.
_TOLERANCE = 5e-5
#: A FLASER timestamp must be within [0, MAX_TIMESTAMP) seconds: since the epoch
#: (to the year 2286) or from the start of the log (laserazos counts scans).
MAX_TIMESTAMP = 1e10
#: A FLASER range beyond this (m) is no reading of any 2-D laser but a corrupt line.
MAX_RANGE = 1000.0


def _value_resolution(ranges: np.ndarray) -> float:
    """The unit the finite ``ranges`` (m) are whole multiples of: :data:`CM`, :data:`MM`,
    or 0.0 for finer values (no LMS unit)."""
    r = np.asarray(ranges, dtype=float)
    r = r[np.isfinite(r)]
    for unit in (CM, MM):
        counts = r / unit
        if np.all(np.abs(counts - np.rint(counts)) < 1e-3):
            return unit
    return 0.0


@dataclass
class RangeRules:
    """How one log marks no-return, learnt from the log (see the module docstring).

    ``max_range`` the log's ``PARAM robot_front_laser_max`` (m) or None;
    ``resolution`` the finest unit of the values seen so far (:data:`CM`,
    :data:`MM`, 0.0 for finer, None before the first scan); ``peak`` the largest
    value seen so far (m).
    """

    max_range: float | None = None
    resolution: float | None = None
    peak: float = 0.0

    def learn(self, ranges: np.ndarray) -> None:
        """Take one scan's raw ranges (m) into account."""
        res = _value_resolution(ranges)
        self.resolution = res if self.resolution is None else min(self.resolution, res)
        finite = np.asarray(ranges, dtype=float)
        finite = finite[np.isfinite(finite)]
        if finite.size:
            self.peak = max(self.peak, float(finite.max()))

    def code_floor(self) -> float | None:
        """The smallest no-return code (m) of the LMS code table that applies, or None."""
        for first, last in CODE_BANDS.get(self.resolution or 0.0, ()):
            if self.peak <= last + _TOLERANCE:
                return first
        return None

    def no_return(self, ranges: np.ndarray) -> np.ndarray:
        """True where a raw range (m) means no return under these rules."""
        r = np.asarray(ranges, dtype=float)
        mask = np.zeros(r.shape, dtype=bool)
        floor = self.code_floor()
        if floor is not None:
            mask |= r >= floor - _TOLERANCE
        if self.max_range is not None:
            mask |= r >= self.max_range - _TOLERANCE
        return mask


class MalformedLine(ValueError):
    """A ``FLASER`` line that cannot be a scan; ``reason`` is a short label for counting."""

    def __init__(self, line: int, reason: str, detail: str = "") -> None:
        super().__init__(f"line {line}: FLASER {detail or reason}")
        self.reason = reason


@dataclass(frozen=True)
class CarmenScan:
    """One ``FLASER`` message.

    ``ranges`` in metres (NaN for no-return codes), ``angles`` in radians in the
    LMS scan frame (0 = right, counter-clockwise), ``timestamp`` the IPC timestamp
    (seconds), ``pose`` the logged (x, y, theta) (metres, radians; in SLAM-corrected
    logs the corrected pose), ``line`` the 1-based line number in the file,
    ``odometry`` the raw odometry (x, y, theta) of the last ``ODOM`` record before
    this scan in the file (None if none came before it).
    """

    ranges: np.ndarray
    angles: np.ndarray
    timestamp: float
    pose: tuple[float, float, float]
    line: int
    odometry: tuple[float, float, float] | None = None


@dataclass
class CarmenStats:
    """What a read saw: ``scans`` yielded, ``skipped`` malformed FLASER lines (and
    ``skipped_by_reason``: reason -> count), ``no_return`` readings mapped to NaN,
    ``rules`` the :class:`RangeRules` the log's ranges were read with."""

    scans: int = 0
    skipped: int = 0
    no_return: int = 0
    skipped_by_reason: dict[str, int] = field(default_factory=dict)
    rules: RangeRules = field(default_factory=RangeRules)

    def skip(self, reason: str) -> None:
        self.skipped += 1
        self.skipped_by_reason[reason] = self.skipped_by_reason.get(reason, 0) + 1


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


def no_return_mask(ranges: np.ndarray, rules: RangeRules | None = None) -> np.ndarray:
    """True where a logged range (m) means no return; ``rules`` default to the ones
    ``ranges`` alone imply."""
    if rules is None:
        rules = RangeRules()
        rules.learn(ranges)
    return rules.no_return(ranges)


def _parse_param(text: str) -> tuple[str, str] | None:
    """``(name, value)`` of a ``PARAM name value ...`` line, else None."""
    fields = text.split()
    if len(fields) >= 3 and fields[0] == "PARAM":
        return fields[1], fields[2]
    return None


def parse_flaser(text: str, line: int = 0, rules: RangeRules | None = None) -> CarmenScan | None:
    """Parse one log line; ``None`` if it is not a ``FLASER`` message.

    ``rules``: the log's :class:`RangeRules`, updated with this scan (default: the
    rules this scan alone implies). Raises :class:`MalformedLine` (a ValueError)
    for a ``FLASER`` line that is malformed.
    """
    if not text.startswith("FLASER"):
        return None
    fields = text.split()
    try:
        n = int(fields[1])
    except (IndexError, ValueError):
        raise MalformedLine(line, "no beam count", "without a beam count") from None
    # n ranges, pose (3), odometry (3), ipc timestamp; then hostname and logger timestamp
    if n <= 0 or not 2 + n + 7 <= len(fields) <= 2 + n + 9:
        raise MalformedLine(line, "wrong field count",
                            f"with {n} beams has {len(fields)} fields, expected {2 + n + 9}")
    try:
        values = np.array(fields[2:2 + n + 7], dtype=float)
    except ValueError:
        raise MalformedLine(line, "non-numeric", "with non-numeric ranges or pose") from None
    if not np.all(np.isfinite(values)):
        raise MalformedLine(line, "NaN or infinite", "with NaN or infinite values")
    raw = values[:n]
    if np.any(raw < 0):
        raise MalformedLine(line, "negative range", "with negative ranges")
    if np.any(raw > MAX_RANGE):
        raise MalformedLine(line, "range over 1000 m", f"with a range of {raw.max():g} m")
    timestamp = float(values[n + 6])
    if not 0 <= timestamp < MAX_TIMESTAMP:
        raise MalformedLine(line, "bad timestamp", f"with timestamp {timestamp:g}, accepted: "
                            f"0 <= t < {MAX_TIMESTAMP:g} s")
    angles = beam_angles(n)
    if rules is None:
        rules = RangeRules()
    rules.learn(raw)
    ranges = np.where(rules.no_return(raw), np.nan, raw)
    x, y, theta = values[n:n + 3]
    return CarmenScan(ranges, angles, timestamp, (float(x), float(y), float(theta)), line)


def parse_odom(text: str) -> tuple[float, float, float] | None:
    """The (x m, y m, theta rad) of an ``ODOM x y theta tv rv accel ts host ts`` line;
    None for any other line or a malformed or non-finite one."""
    if not text.startswith("ODOM"):
        return None
    fields = text.split()
    try:
        x, y, theta = (float(v) for v in fields[1:4])
    except ValueError:
        return None
    if not all(math.isfinite(v) for v in (x, y, theta)):
        return None
    return x, y, theta


def read_carmen(path: str | Path, stats: CarmenStats | None = None,
                limit: int | None = None) -> Iterator[CarmenScan]:
    """Yield the ``FLASER`` scans of a CARMEN log (plain or gzip), in file order.

    Malformed ``FLASER`` lines are counted in ``stats.skipped`` (by reason) and
    skipped; ``PARAM robot_front_laser_max`` sets ``stats.rules.max_range``;
    ``limit`` stops after that many scans. Each scan carries the last ``ODOM``
    record before it (``CarmenScan.odometry``). A file that ends early (a cut
    ``.gz``) raises EOFError after the scans before the cut.
    """
    stats = stats if stats is not None else CarmenStats()
    rules = stats.rules
    path = Path(path)
    with open(path, "rb") as probe:
        gzipped = probe.read(2) == b"\x1f\x8b"  # whatever the file is called
    opener = gzip.open if gzipped else open
    odometry = None
    with opener(path, "rt", encoding="ascii", errors="replace") as fh:
        for number, text in enumerate(fh, start=1):
            if text.startswith("ODOM"):
                odometry = parse_odom(text) or odometry
                continue
            param = _parse_param(text) if text.startswith("PARAM") else None
            if param and param[0] == "robot_front_laser_max":
                with contextlib.suppress(ValueError):
                    value = float(param[1])
                    if math.isfinite(value) and value > 0:
                        rules.max_range = value
                continue
            try:
                scan = parse_flaser(text, number, rules)
            except MalformedLine as exc:
                stats.skip(exc.reason)
                continue
            except ValueError:  # a beam count no LMS layout has
                stats.skip("unknown beam layout")
                continue
            if scan is None:
                continue
            if odometry is not None:
                scan = dataclasses.replace(scan, odometry=odometry)
            stats.scans += 1
            stats.no_return += int(np.isnan(scan.ranges).sum())
            yield scan
            if limit is not None and stats.scans >= limit:
                return
