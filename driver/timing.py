"""Scan timing on the host side, sans-I/O: wire times, sequence numbers, allowances.

Pure functions and one small state machine over arrival times (seconds, any
monotonic clock) that the device conversation (:mod:`driver.conversation`)
uses to stamp and number scans: :func:`wire_times` and :func:`lattice_times`
bound when each telegram of one read left the wire, :class:`ScanSequencer`
numbers scans by the device's scan slots, :func:`in_flight_allowance` is the
extra wait behind a telegram already on the line.
"""

from __future__ import annotations

import collections
import math
import statistics

from driver.framing import MAX_LENGTH
from driver.messages import BAUD_RATES  # the rates an LMS2xx can talk at, bit/s (one list)

#: The rate the device powers up at.
DEFAULT_BAUD = 9600
#: One mirror revolution, seconds (75 Hz).
REVOLUTION = 1 / 75
#: Bit times per byte on the line (8N1).
BITS_PER_BYTE = 10
#: Minimum gap between request bytes at 500 kBd, seconds.
BYTE_PACING = 55e-6


class ScanSequencer:
    """Host sequence numbers for scans from their arrival times (sans-I/O).

    Scans leave the device on a lattice of whole multiples k of the scan period
    ``period`` (revolutions per scan x mirror period, seconds; k > 1 when the
    line is slower than the mirror). k starts as ``nominal_spacing`` and is then
    learnt as the median spacing of recent scans. Each step is measured from the
    lattice point of the previous scan rather than from its timestamp, so a
    reader thread delayed by a busy host (delays only make timestamps late) does
    not fake a gap: the lattice follows early arrivals at once and late ones
    slowly. A lost telegram, or the time across a reconnect, shows as a jump.

    ``next(t, back_to_back, lost_at_most=m)`` takes a monotonic arrival time (seconds) and
    returns the scan's sequence number. ``lost_at_most``: the most scan telegrams the bytes
    between the previous scan's last byte and this one's first could have been (the bytes
    discarded there, lost on the line or abandoned, over a telegram's size, rounded up);
    ``back_to_back`` (no byte between) is ``lost_at_most=0``. A step of m + 2 is then a late
    arrival (more than half an interval: at 500 kBd 180/1 the idle line between two scans is
    5.8 ms of a 13.3 ms interval), not one scan more lost, and counts m + 1.
    ``resume()`` says the next scan follows a gap of unknown phase (a reconnect);
    ``reset(period, nominal_spacing)`` starts learning anew.

    The limit: an arrival later than that, 1.5 intervals or more behind its slot beyond
    what the bytes between allow, is counted as the slots it missed. Nothing on the line
    tells it from scans lost without a trace (a line cut and restored while idle): a reader
    held up finds the later scans waiting and keeps their times, but when the bytes themselves
    come late (a device, or an emulator's thread, held up while sending) the first of them
    looks like a scan sent slots later. Each slot too many then shows in the scan's timestamp,
    which is later than the scan left by at least (slots too many - 1/2) intervals: the
    lattice never runs ahead of the device's slots, and a timestamp is never more than half
    an interval before the lattice point it was numbered by.
    """

    #: Spacings observed before the learnt k replaces the nominal one.
    LEARN = 5

    def __init__(self, period: float = 2 * REVOLUTION, nominal_spacing: int = 1) -> None:
        self.sequence = -1
        #: Sequence numbers skipped so far (the scans the gaps stand for).
        self.skipped = 0
        self.last: float | None = None
        self._lattice: float | None = None
        self._resumed = False
        self._spacings: collections.deque[float] = collections.deque(maxlen=33)
        self.reset(period, nominal_spacing)

    def reset(self, period: float, nominal_spacing: int = 1) -> None:
        self.period = period
        self.nominal_spacing = max(1, int(nominal_spacing))
        self._spacings.clear()

    def resume(self) -> None:
        self._resumed = True

    @property
    def spacing(self) -> int:
        """Scan periods between delivered scans (k)."""
        if len(self._spacings) < self.LEARN:
            return self.nominal_spacing
        return max(1, round(statistics.median(self._spacings)))

    @property
    def expected(self) -> float:
        """When the last scan given to :meth:`next` left the device, by the lattice (the same
        clock as ``t``): never later than its arrival; a late arrival moves it only 5 % of
        the way."""
        return self._lattice if self._lattice is not None else float("nan")

    @property
    def interval(self) -> float:
        """Current estimate of the time between delivered scans, seconds."""
        return self.spacing * self.period

    def next(self, t: float, back_to_back: bool = False, lost_at_most: int | None = None) -> int:
        last, self.last = self.last, t
        if last is None or self._lattice is None:
            self._lattice = t
            self._resumed = False  # the first scan is the resume: the second is judged as any other
            self.sequence += 1
            return self.sequence
        if self._resumed:
            self._resumed = False
            step = max(1, round((t - last) / self.interval))
            self._lattice = t
        else:
            self._spacings.append((t - last) / self.period)
            learning = len(self._spacings) <= self.LEARN
            interval = self.interval
            step = max(1, round((t - (last if learning else self._lattice)) / interval))
            if back_to_back:
                lost_at_most = 0
            if lost_at_most is not None and step == lost_at_most + 2:
                step -= 1  # the byte stream had room for one scan fewer: a late arrival
            if learning:
                self._lattice = t
            else:
                self._lattice += step * interval
                late = t - self._lattice
                self._lattice += late if late < 0 else 0.05 * late
        self.sequence += step
        self.skipped += step - 1
        return self.sequence


def scan_period(resolution: int, revolution: float = REVOLUTION, interlaced: bool = False,
                means: int = 1) -> float:
    """Seconds the device takes to measure what it sends as one scan: one mirror
    revolution per interlaced partial scan, else 1, 2 or 4 revolutions (``resolution``
    100, 50, 25 in 1/100 deg) times the ``means`` scans averaged."""
    if interlaced:
        return revolution
    return {100: 1, 50: 2, 25: 4}[resolution] * revolution * means


def scan_telegram_size(n_values: int, subrange: tuple[int, int] | None = None, means: int = 1,
                       realtime_indices: bool = False) -> int:
    """Bytes of one measured-values telegram on the wire (B0h; B6h with ``means`` > 1,
    B7h with a ``subrange``, BFh with both): frame, header, 2 per value, counters."""
    header = 0  # the bytes before the count word: BYTE n (B6h), WORD first, last (B7h)
    if subrange:
        n_values = subrange[1] - subrange[0] + 1
        header += 4
    if means > 1:
        header += 1
    return 10 + header + 2 * n_values + (2 if realtime_indices else 0)


def delivery_interval(size: int, period: float, baud: int) -> float:
    """Seconds between delivered scans when streaming: a scan complete while the
    previous telegram (``size`` bytes) is still on the line is skipped, so the wire
    time is rounded up to whole scan ``period`` s (213.3 ms at 38400 Bd, 180/0.5)."""
    wire = size * BITS_PER_BYTE / baud
    return math.ceil(wire / period - 1e-9) * period


def byte_gap(rate: int) -> float:
    """Seconds to leave between the bytes of a request written at ``rate``: none at
    <= 38400 Bd (a byte lasts >= 260 us, so back to back is far inside the device's
    6 ms inter-byte limit), :data:`BYTE_PACING` at 500 kBd."""
    return BYTE_PACING if rate > 38400 else 0.0


def in_flight_allowance(baud: int) -> float:
    """Seconds a request may wait for its ACK behind a telegram already on the line:
    the wire time of the longest telegram (STX, address, length, payload, CRC) at
    ``baud``, 10 bits a byte. A device that finishes the telegram it is sending
    before it answers (as some hosts see the LMS do) adds up to this to every
    ACK and reply: 0.85 s at 9600, 0.21 s at 38400, 16 ms at 500 kBd."""
    return (MAX_LENGTH + 6) * 10 / baud


def wire_times(ends: list[int], offset: int, now: float, byte_time: float) -> list[float]:
    """Arrival of each telegram's last byte (s) from one read that returned at ``now`` with
    ``offset`` bytes read in all: the bytes after a telegram's end were still on the wire,
    ``byte_time`` s each. An upper bound: it counts no idle line between telegrams, so a read
    that was late (the reader thread held up) makes every telegram but the last one late too."""
    return [now - (offset - end) * byte_time for end in ends]


def lattice_times(times: list[float], ends: list[int], sizes: list[int], interval: float) -> list[float]:
    """Sharpen the wire-time bounds ``times`` (s) of the scans of one read, knowing that a
    streaming device starts a scan at most every ``interval`` s: a scan that came back to
    back with the next one in the byte stream (``ends``: offsets just past each scan;
    ``sizes``: their lengths, bytes) ended at least ``interval`` before it.

    Each result is the smaller bound (both are upper bounds: a late reader only makes times
    late), so a reader held up for several scans gives each the time it left at, up to the
    delay of the last one, where the wire bound counts the idle line between scans as if
    bytes had been on it."""
    out = list(times)
    for k in range(len(out) - 2, -1, -1):
        if ends[k + 1] - ends[k] == sizes[k + 1]:
            out[k] = min(out[k], out[k + 1] - interval)
    return out


__all__ = ["BAUD_RATES", "BITS_PER_BYTE", "BYTE_PACING", "DEFAULT_BAUD", "REVOLUTION",
           "ScanSequencer", "byte_gap", "delivery_interval", "in_flight_allowance", "lattice_times", "scan_period", "scan_telegram_size", "wire_times"]
