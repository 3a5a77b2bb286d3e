"""The LMS2xx device session over pyserial.

:class:`LMS2xx` is the one object a user holds::

    with LMS2xx("/dev/ttyUSB0", baud=500000, variant=Variant(180, 50)) as lms:
        for scan in lms.scans():
            ...

Lifecycle
---------
``open()`` opens the port (8N1, no flow control), finds the rate the device is
at, switches it to the requested rate, sets variant / units / measuring mode /
real-time indices (the 77h block is written only when a value differs: it is
EEPROM), and starts streaming (20h 24h) or, with ``stream=False``, leaves the
device answering 30h requests. ``close()`` stops streaming (20h 25h) and puts
the device back to 9600 Bd, so the next start finds it at its power-on rate.

``reset_device()`` resets the device (10h -> 91h), follows it to 9600 Bd, waits
for the 90h it sends once restarted and re-applies the configuration as a
reconnect does (a "reset" event, ``stats.resets``; not counted as a reconnect).
``interlaced=True`` delivers every mirror revolution as its own partial scan
(20h 2Ah, or 30h 08h when polled): ``Scan.partial`` 0..3, a 180 deg field in
1 deg steps offset by 0.25 deg x partial, one sequence number per revolution.

Finding the rate: each of the four rates is tried, the last known / requested
one first. At each rate the input is flushed and the line is listened to for a
CRC-valid frame (a streaming device gives its rate away), then a harmless
20h 25h is sent; an ACK or NAK followed by a quiet line, or any valid frame,
proves the rate (line noise at a wrong rate is never quiet). With nothing
attached all four rates take about 1.3 s, then :class:`NoDeviceError`.

Threads
-------
A reader thread owns every read of the port: it feeds
:class:`driver.framing.TelegramDecoder`, abandons a partial frame when the line
has been idle longer than ``Timeouts.idle`` (the device never pauses 14 ms
inside a telegram), timestamps each telegram, hands replies to the waiting
command and measured values (B0h) to a bounded queue of :class:`Scan` (the
newest are kept; drops are counted). A supervisor thread reconnects: when the
port vanishes (a read or write fails), the device powers up again (an
unsolicited 90h) or a stream stops delivering, it closes the port, reopens it
with exponential backoff, re-detects the rate, re-applies the configuration
and resumes streaming. Commands are serialised by a lock and may come from any
thread.

Timing rules honoured (see the protocol sheet §2): a request goes out in one
write at <= 38400 Bd (well inside the 6 ms inter-byte limit) and byte by byte
>= 55 us apart at 500 kBd (busy-wait, since sleeps are far coarser); a NAK is
answered by waiting >= 30 ms and resending (as is a 500 kBd request whose
write this thread was held up in, e.g. by the GIL, unless the device answers
within those 30 ms); replies are matched by response
code, unrelated frames (stream scans arriving mid-command) are ignored;
per-command timeouts 1 s / 3 s (mode switch) / 15 s (77h), 3 tries, each
lengthened by the wire time of one longest telegram (a device may finish the
telegram it is sending before it ACKs: ``in_flight_allowance``).

Scan timestamps are the host time (seconds since the epoch) at which the
telegram's last byte arrived: the time the read returned, minus the wire time
of the bytes that came after it in the same read (10 bits a byte); a scan that
came back to back with a later one in the same read (the reader was held up,
e.g. by another thread holding the GIL) ended at least one scan interval
before it; and no later than the lattice point :class:`ScanSequencer` expects,
so a reader's delays stay out of the timestamps (see ``lattice_times``). Sequence
numbers count the device's scan slots: consecutive delivered scans differ by 1
and a gap (lost telegrams, a reconnect) shows as a jump derived from the
elapsed time and the usual interval between scans.
"""

from __future__ import annotations

import collections
import dataclasses
import errno
import logging
import math
import statistics
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import serial

from driver import messages as msg
from driver.errors import (
    CommandRefused,
    ConfigError,
    DeviceTimeout,
    DriverError,
    NoDeviceError,
    PortError,
    ProtocolError,
)
from driver.framing import MAX_LENGTH, Ack, CorruptTelegram, Nak, Telegram, TelegramDecoder
from driver.scan import DeviceConfig, MeasuringMode, Scan, Units, Variant, decode_scan

log = logging.getLogger(__name__)

BAUD_RATES = msg.BAUD_RATES  # the driver's one list (driver.messages), kept here for importers
#: The rate the device powers up at.
DEFAULT_BAUD = 9600
#: The variant asked for unless told otherwise (180 deg, 0.5 deg).
DEFAULT_VARIANT = Variant(180, 50)
#: One mirror revolution, seconds (75 Hz).
REVOLUTION = 1 / 75
#: Bit times per byte on the line (8N1).
BITS_PER_BYTE = 10
#: Minimum gap between request bytes at 500 kBd, seconds.
BYTE_PACING = 55e-6

_POWER_ON = 0x90
_BAD_COMMAND = 0x92
_MODE_SWITCHED = 0xA0
_MEASURED_VALUES = 0xB0
#: Every reply that carries a scan's values: B0h, mean values B6h, sub-range B7h,
#: mean sub-range BFh.
_SCAN_REPLIES = frozenset((0xB0, 0xB6, 0xB7, 0xBF))


@dataclass(frozen=True, slots=True)
class Timeouts:
    """Timing of the session, seconds (defaults are the device's own rules).

    ``reply`` / ``mode_switch`` / ``configure``: how long to wait for the reply
    to a normal request, a 20h mode switch and a 77h configuration write;
    ``tries``: attempts before :class:`DeviceTimeout`; ``nak_wait``: pause
    before resending a request the device NAKed (>= 30 ms) and ``nak_retries``
    how many NAKs in a row are tolerated; ``baud_settle``: pause after the host
    changes its rate before the first request at the new rate; ``idle``: line
    idle time after which a partial frame is abandoned (the device pauses at
    most 14 ms inside a telegram); ``detect_listen`` / ``detect_probe``: passive
    listening and probe-answer window per rate during rate detection;
    ``stall``: streaming with no scan for this long means the device is gone
    (None: five scan intervals, at least 1.5 s); ``write_gap``: at 500 kBd, a
    request whose paced write took this much longer than its pacing may have
    had a byte gap beyond the device's 6 ms limit (this thread was descheduled,
    e.g. by the GIL), so unless the device answers within ``nak_wait`` it is
    resent at once instead of after the reply timeout; ``ack_wait``: on close,
    a request not even ACKed within this time (the device ACKs within 60 ms) was
    missed by the device and is resent, up to ``tries`` times; ``reset`` /
    ``power_on``: how long :meth:`LMS2xx.reset_device` waits for the 91h that
    acknowledges a 10h reset and then for the 90h the restarted device sends.
    """

    reply: float = 1.0
    mode_switch: float = 3.0
    configure: float = 15.0
    tries: int = 3
    nak_wait: float = 0.03
    nak_retries: int = 10
    baud_settle: float = 0.25
    idle: float = 0.04
    detect_listen: float = 0.06
    detect_probe: float = 0.25
    stall: float | None = None
    write_gap: float = 0.004
    ack_wait: float = 0.25
    reset: float = 60.0
    power_on: float = 30.0


@dataclass(frozen=True, slots=True)
class Backoff:
    """Reconnect delays, seconds: ``initial`` doubling up to ``maximum``;
    ``attempts`` None retries until the session is closed."""

    initial: float = 0.1
    maximum: float = 2.0
    attempts: int | None = None

    def delay(self, attempt: int) -> float:
        return min(self.maximum, self.initial * 2 ** max(0, attempt - 1))


@dataclass(slots=True)
class SessionStats:
    """Counters since the session was created.

    ``telegrams`` valid telegrams received; ``scans`` scans decoded;
    ``crc_errors`` / ``resyncs`` frames rejected by CRC / candidate frames
    abandoned (any reason) by the decoder; ``naks`` NAKs the device answered a
    request with; ``timeouts`` request attempts that got no reply in time;
    ``reconnects`` successful reconnections (``reconnect_attempts`` tries);
    ``dropped`` scans pushed out of the queue unread; ``protocol_errors``
    telegrams whose data did not fit their code; ``unrelated`` valid telegrams
    that matched no request (e.g. a late reply); ``late_writes`` requests
    whose 500 kBd write was held up long enough to break the 6 ms rule
    (``resends`` of them were resent because the device stayed silent);
    ``resets`` device resets done by :meth:`LMS2xx.reset_device`; ``missed`` sequence
    numbers skipped (scans the device sent that never became a scan here: lost on the line,
    rejected by CRC, abandoned, or the time across a reconnect).
    """

    telegrams: int = 0
    scans: int = 0
    crc_errors: int = 0
    resyncs: int = 0
    naks: int = 0
    timeouts: int = 0
    reconnects: int = 0
    dropped: int = 0
    reconnect_attempts: int = 0
    protocol_errors: int = 0
    unrelated: int = 0
    bytes_in: int = 0
    late_writes: int = 0
    resends: int = 0
    resets: int = 0
    missed: int = 0


@dataclass(frozen=True, slots=True)
class SessionEvent:
    """Something that happened to the session, for the ``on_event`` hook.

    ``kind``: "connected", "disconnected", "power_cycle", "stalled",
    "reconnect_failed", "reconnected", "gave_up", "reset" (a 10h reset done and
    the configuration re-applied), "reset_failed"; ``time`` seconds since the
    epoch; ``error`` the exception behind it, if any; ``attempt`` the reconnect
    attempt number; ``delay`` the wait before the next attempt (seconds).
    """

    #: Every ``kind`` the session emits.
    KINDS = ("connected", "disconnected", "power_cycle", "stalled", "reconnect_failed",
             "reconnected", "gave_up", "reset", "reset_failed")

    kind: str
    message: str
    time: float
    error: BaseException | None = None
    attempt: int = 0
    delay: float = 0.0


class _PortLost(DriverError):
    """The port failed under us (a reconnect follows when enabled)."""


class _Aborted(DriverError):
    """A command was interrupted because the session is closing."""


@dataclass(eq=False)
class _Pending:
    codes: frozenset[int]
    event: threading.Event = field(default_factory=threading.Event)
    heard: threading.Event = field(default_factory=threading.Event)  # ACK, NAK, reply or error
    reply: Telegram | None = None
    reply_time: float = 0.0
    acked: bool = False
    nak: bool = False
    error: BaseException | None = None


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

    ``next(t, back_to_back)`` takes a monotonic arrival time (seconds) and returns the
    scan's sequence number; ``back_to_back``: the scan's first byte came right after the
    previous scan's last one (no byte lost or discarded between), so a step of two is a
    late arrival (more than half an interval: at 500 kBd 180/1 the idle line between two
    scans is 5.8 ms of a 13.3 ms interval), not a lost scan; ``resume()`` says the next scan follows a gap of unknown
    phase (a reconnect); ``reset(period, nominal_spacing)`` starts learning anew.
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

    def next(self, t: float, back_to_back: bool = False) -> int:
        last, self.last = self.last, t
        if last is None or self._lattice is None:
            self._lattice = t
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
            if back_to_back and step == 2:
                step = 1  # nothing lost between them in the byte stream: a late arrival
            if learning:
                self._lattice = t
            else:
                self._lattice += step * interval
                late = t - self._lattice
                self._lattice += late if late < 0 else 0.05 * late
        self.sequence += step
        self.skipped += step - 1
        return self.sequence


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


class LMS2xx:
    """A session with one LMS200/211/220/221/291 on a serial port.

    Parameters
    ----------
    port:
        Serial device path (``/dev/ttyUSB0``, a pty slave, ...).
    baud:
        Rate to talk at (9600, 19200, 38400 or 500000 bit/s).
    variant:
        Field of view / resolution (:class:`Variant` or ``"180/0.5"``).
    units:
        Distance unit of the value words (:class:`Units` or ``"mm"``/``"cm"``).
    measuring_mode:
        77h measuring mode to set, or None to keep the device's.
    realtime_indices:
        Ask the device to append its scan / telegram counters to each scan.
    address:
        Device address 0..0x7F (0 reaches a default unit).
    reconnect:
        Reconnect by itself when the port vanishes or the device power-cycles.
    stream:
        Stream every scan (20h 24h); False polls with :meth:`request_scan`.
    interlaced:
        Deliver each mirror revolution as its own partial scan (streaming with
        20h 2Ah, polling with 30h 08h): ``Scan.partial`` 0..3, a 180 deg field
        at 1 deg steps offset by 0.25 deg x partial, whatever the variant (the
        variant's resolution picks the partials: 1 deg -> 0, 0.5 deg -> 0, 2,
        0.25 deg -> 0..3, so 100/0.25 gives 180 deg at 0.25 deg in four partials).
    means:
        Stream the mean of every ``means`` scans (2..250; 20h 26h, B6h); 1: every scan.
    subrange:
        (first, last): stream only values first..last of each scan (1-based value
        numbers of the variant, 1..401; 20h 27h, B7h; with ``means``: 20h 28h, BFh).
        ``Scan.first`` is then first - 1.
    queue_size:
        Scans kept for the consumer; older ones are dropped (and counted).
    on_event:
        Called with a :class:`SessionEvent` on connects, losses and reconnects
        (from the session's threads: keep it short, it must not block).
    restore_on_close:
        On close stop streaming and return the device to 9600 Bd.
    """

    def __init__(self, port: str, baud: int = 38400, variant: Variant | str = DEFAULT_VARIANT,
                 units: Units | str = Units.MM, measuring_mode: MeasuringMode | int | None = None,
                 realtime_indices: bool = False, address: int = 0, reconnect: bool = True, *,
                 stream: bool = True, interlaced: bool = False, means: int = 1,
                 subrange: tuple[int, int] | None = None, queue_size: int = 64,
                 on_event: Callable[[SessionEvent], None] | None = None,
                 timeouts: Timeouts = Timeouts(), backoff: Backoff = Backoff(),
                 restore_on_close: bool = True) -> None:
        if baud not in BAUD_RATES:
            raise ConfigError(f"baud must be one of {', '.join(map(str, BAUD_RATES))} (got {baud!r})")
        if not 0 <= int(address) <= 0x7F:
            raise ConfigError(f"address must be 0..127 (got {address!r})")
        if queue_size < 1:
            raise ConfigError(f"queue_size must be at least 1 (got {queue_size!r})")
        self.port = str(port)
        self.baud = int(baud)
        self.variant = Variant.parse(variant)
        self.means = 1 if means == 1 else msg.check_means(means)
        self.subrange = None if subrange is None else msg.check_subrange(*subrange)
        if (self.means > 1 or self.subrange) and (interlaced or not stream):
            raise ConfigError("mean values and sub-ranges are streamed scans: they do not go "
                              "with interlaced or polled scans")
        if self.subrange and self.subrange[1] > self.variant.n_values:
            raise ConfigError(f"sub-range {self.subrange[0]}:{self.subrange[1]} is beyond the "
                              f"{self.variant.n_values} values of variant {self.variant}")
        self.units = Units.parse(units)
        self.measuring_mode = None if measuring_mode is None else MeasuringMode.parse(measuring_mode)
        self.realtime_indices = bool(realtime_indices)
        self.address = int(address)
        self.reconnect = reconnect
        self.streaming = stream
        self.interlaced = bool(interlaced)
        self.on_event = on_event
        self.timeouts = timeouts
        self.backoff = backoff
        self.restore_on_close = restore_on_close
        #: What the device is set to (None until connected).
        self.config: DeviceConfig | None = None
        #: The device's type string (BAh), e.g. "LMS200;301063;V02.10".
        self.model_text = ""
        #: The rate the device was found at when the session last connected.
        self.found_baud: int | None = None

        self._stats = SessionStats()
        self._decoder = TelegramDecoder(from_device=True, address=self.address)
        self._ser: serial.Serial | None = None
        self._wire_baud = DEFAULT_BAUD
        self._last_baud: int | None = None  # the rate the device was last seen at
        self._cmd_lock = threading.RLock()
        self._pending: _Pending | None = None
        self._pending_lock = threading.Lock()
        self._reader: threading.Thread | None = None
        self._reader_stop = threading.Event()
        self._supervisor: threading.Thread | None = None
        self._lost = threading.Event()
        self._abort = threading.Event()     # interrupts commands (closing)
        self._closed = threading.Event()
        self._closed.set()                  # until open()
        self._running = False               # configured and delivering
        self._is_open = False
        self._failure: BaseException | None = None  # why the session gave up
        self._queue: collections.deque[Scan] = collections.deque(maxlen=queue_size)
        self._queue_cond = threading.Condition()
        self._sequencer = ScanSequencer()
        self._last_scan_end: int | None = None  # stream offset just past the last scan made
        self._fresh = True
        self._stream_since = 0.0
        self._revolution = REVOLUTION
        self._resetting = False             # reset_device() owns the 90h
        self._powered_on = threading.Event()

    # ------------------------------------------------------------------ public

    def __enter__(self) -> LMS2xx:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "open" if self._is_open else "closed"
        return f"LMS2xx({self.port!r}, baud={self.baud}, variant={self.variant}, {state})"

    @property
    def is_open(self) -> bool:
        return self._is_open

    @property
    def connected(self) -> bool:
        """True while the device is configured and delivering (not reconnecting)."""
        return self._running

    @property
    def stats(self) -> SessionStats:
        """A snapshot of the counters."""
        snap = dataclasses.replace(self._stats)
        d = self._decoder.stats
        snap.crc_errors, snap.resyncs, snap.bytes_in = d.crc_errors, d.resyncs, d.bytes_in
        return snap

    def open(self) -> LMS2xx:
        """Connect and configure the device (see the module docstring).

        Raises :class:`PortError` (cannot open the port), :class:`NoDeviceError`
        (nothing answers at any rate) or another :class:`DriverError`; the port
        is closed and no thread is left behind when it does.
        """
        if self._is_open:
            return self
        self._closed.clear()
        self._abort.clear()
        self._failure = None
        self._lost.clear()
        self._fresh = True  # learn the scan spacing anew
        try:
            self._connect()
        except _PortLost as exc:
            self._teardown()
            raise PortError(f"{self.port} failed while connecting: {exc}") from None
        except BaseException:
            self._teardown()
            raise
        self._is_open = True
        self._emit("connected", f"{self.port}: {self._describe()}")
        if self.reconnect:
            self._supervisor = threading.Thread(target=self._supervise, name="lms2xx-supervisor",
                                                daemon=True)
            self._supervisor.start()
        return self

    def close(self) -> None:
        """Stop streaming, return the device to 9600 Bd, close the port, end the threads."""
        if not self._is_open and self._ser is None:
            self._closed.set()
            return
        self._abort.set()
        self._closed.set()
        with self._pending_lock:
            if self._pending is not None:
                self._pending.event.set()
        self._lost.set()  # wakes the supervisor
        if self._supervisor is not None:
            self._supervisor.join()
            self._supervisor = None
        self._abort.clear()
        try:
            if self._running and self.restore_on_close:
                self._restore_defaults()
        except (DriverError, _PortLost, _Aborted) as exc:
            log.info("%s: could not return the device to its defaults: %s", self.port, exc)
        finally:
            self._running = False
            self._teardown()
            self._is_open = False
            with self._queue_cond:
                self._queue_cond.notify_all()

    def read_scan(self, timeout: float | None = 1.0) -> Scan:
        """The oldest unread scan, waiting up to ``timeout`` seconds (None: forever).

        Raises :class:`DeviceTimeout` when none arrives in time and
        :class:`DriverError` when the session is closed or has given up.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._queue_cond:
            while True:
                if self._queue:
                    return self._queue.popleft()
                if self._failure is not None:
                    raise self._failure
                if self._closed.is_set():
                    raise DriverError(f"{self.port}: session closed")
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    raise DeviceTimeout(f"{self.port}: no scan within {timeout:g} s")
                self._queue_cond.wait(0.1 if remaining is None else min(remaining, 0.1))

    def scans(self, timeout: float | None = None) -> Iterator[Scan]:
        """Iterate over scans as they arrive until the session is closed.

        ``timeout`` bounds the wait for each scan (:class:`DeviceTimeout`);
        None waits through reconnects for as long as it takes.
        """
        if not self.streaming:
            while self._is_open:
                yield self.request_scan(timeout=timeout or self.timeouts.reply)
            return
        while True:
            try:
                yield self.read_scan(timeout)
            except DriverError:
                if self._closed.is_set() and self._failure is None:
                    return
                raise

    def request_scan(self, timeout: float | None = None) -> Scan:
        """One scan: the next streamed one, or (``stream=False``) one polled with 30h 01h
        (30h 08h, the current partial scan, when ``interlaced``)."""
        if self.streaming:
            return self.read_scan(self.timeouts.reply if timeout is None else timeout)
        try:
            request = msg.RequestScan(8 if self.interlaced else 1)
            telegram, t_end = self._transact(request, frozenset((_MEASURED_VALUES,)),
                                             self.timeouts.reply if timeout is None else timeout)
        except DeviceTimeout:
            # Polled, nobody else notices a device that went away: look for it again.
            if self._running and self.reconnect:
                self._signal_lost("stalled", f"{self.port}: no answer to a scan request")
            raise
        scan = self._make_scan(telegram, t_end)
        if scan is None:
            raise ProtocolError(f"{self.port}: measured values did not decode")
        return scan

    def status(self) -> msg.StatusReply:
        """The device's status block (31h -> B1h)."""
        return self._request(msg.RequestStatus(), 0xB1, self.timeouts.reply)

    def device_type(self) -> str:
        """The device's type string (3Ah -> BAh), e.g. ``"LMS200;301063;V02.10"``."""
        return self._request(msg.RequestType(), 0xBA, self.timeouts.reply).text.strip()

    def errors(self):
        """The device's error memory (32h -> B2h): list of (type, number) pairs."""
        return self._request(msg.RequestErrors(), 0xB2, self.timeouts.reply).errors

    def reset_device(self) -> None:
        """Reset the device (10h) and bring it back to the session's configuration.

        Waits up to ``Timeouts.reset`` for the 91h, returns the host to 9600 Bd
        (the restarted device talks at its power-on rate), waits up to
        ``Timeouts.power_on`` for its 90h, then re-applies the configuration
        exactly as a reconnect does (rate, variant, the 77h block only if a value
        differs, streaming if the session streams). Counts ``stats.resets`` and
        emits a "reset" event; the reset's own 90h is not taken for a power
        cycle. The revolutions spent restarting show as a sequence gap.

        Raises :class:`DeviceTimeout` when the 91h or the 90h does not come and
        another :class:`DriverError` when the port fails or the session closes
        meanwhile; with ``reconnect`` the session then reconnects by itself
        (a "reset_failed" event).
        """
        if not self._is_open:
            raise DriverError(f"{self.port}: the session is not open")
        t = self.timeouts
        with self._cmd_lock:
            if not self._running:
                raise DriverError(f"{self.port}: not connected (reconnecting); cannot reset now")
            self._powered_on.clear()
            self._resetting = True
            self._running = False  # the old configuration's scans are no longer delivered
            try:
                try:
                    self._request(msg.Reset(), msg.Reset.REPLY, t.reset)
                    self._set_host_baud(DEFAULT_BAUD)
                    self._decoder.reset()
                    self._last_baud = DEFAULT_BAUD
                    self._wait_power_on(t.power_on)
                finally:
                    self._resetting = False
                self._configure(DEFAULT_BAUD)
            except (DriverError, _PortLost, serial.SerialException, OSError) as exc:
                if isinstance(exc, _Aborted) or self._closed.is_set():
                    raise DriverError(f"{self.port}: the session closed during the reset") from None
                self._signal_lost("reset_failed", f"{self.port}: reset failed: {exc}", exc)
                if isinstance(exc, DriverError) and not isinstance(exc, _PortLost):
                    raise
                raise PortError(f"{self.port} failed during the reset: {exc}") from None
        self._stats.resets += 1
        self._emit("reset", f"{self.port}: device reset; {self._describe()}")

    def _wait_power_on(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not self._powered_on.wait(0.02):
            if self._abort.is_set() or self._closed.is_set():
                raise _Aborted()
            if self._lost.is_set() or self._ser is None:
                raise _PortLost(f"{self.port} was lost while the device restarted")
            if time.monotonic() > deadline:
                self._stats.timeouts += 1
                raise DeviceTimeout(f"{self.port}: no power-on message (90h) within {timeout:g} s "
                                    f"of the reset, listening at {DEFAULT_BAUD} Bd")

    # ------------------------------------------------------------- connection

    def _connect(self) -> None:
        """Open the port, find the rate, configure, start delivering."""
        self._open_port(self._last_baud or self.baud)
        rate = self._detect_baud()
        self._last_baud = self.found_baud = rate
        self._start_reader()
        self._configure(rate)
        self._running = True

    def _open_port(self, rate: int) -> None:
        ser = serial.Serial(baudrate=rate, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                            stopbits=serial.STOPBITS_ONE, timeout=0.01, write_timeout=1.0,
                            xonxoff=False, rtscts=False, dsrdtr=False)
        ser.port = self.port
        try:
            ser.open()
        except serial.SerialException as exc:
            raise _port_error(self.port, exc) from None
        except (OSError, ValueError) as exc:
            raise PortError(f"cannot open {self.port}: {exc}") from None
        self._ser = ser
        self._wire_baud = rate
        self._decoder.reset()

    def _teardown(self) -> None:
        """Stop the reader and close the port; safe to call in any state."""
        self._running = False
        self._stop_reader()
        with self._pending_lock:
            if self._pending is not None:  # a command waiting on this port fails now
                self._pending.error = _PortLost(f"{self.port} was closed")
                self._pending.event.set()
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception as exc:  # noqa: BLE001 - a dead port may fail to close
                log.debug("%s: close failed: %s", self.port, exc)

    def _set_host_baud(self, rate: int) -> None:
        try:
            self._ser.baudrate = rate
        except (serial.SerialException, OSError, ValueError) as exc:
            if rate == 500000:
                raise PortError(f"{self.port}: the serial adapter cannot do 500000 Bd ({exc}); "
                                "use an RS-422 adapter with an FTDI chip or a lower --baud") from None
            raise _PortLost(exc) from None
        self._wire_baud = rate

    def _describe(self) -> str:
        c = self.config
        if c is None:
            return "not configured"
        mode = "streaming" if self.streaming else "polled"
        if self.interlaced:
            mode += " interlaced partial scans"
        if self.means > 1:
            mode += f", mean of {self.means} scans"
        if self.subrange:
            mode += f", values {self.subrange[0]}..{self.subrange[1]}"
        return (f"{c.model or 'LMS2xx'} {c.firmware} at {c.baud} Bd, variant {c.variant}, "
                f"{c.units}, mode {c.measuring_mode.value:#04x}, {mode}")

    # --------------------------------------------------------- baud detection

    def _detect_baud(self) -> int:
        """The rate the device answers at (port open, no reader running)."""
        first = self._last_baud or self.baud
        order = [first] + [r for r in (self.baud, DEFAULT_BAUD, 38400, 19200, 500000) if r != first]
        order = list(dict.fromkeys(order))
        probe = msg.SwitchMode.on_request().to_telegram(self.address).encode()
        tried: list[int | str] = []
        for rate in order:
            if self._abort.is_set():
                raise _Aborted()
            tried.append(rate)
            try:
                self._set_host_baud(rate)
            except PortError:
                if rate == 500000:  # the adapter cannot do it, so the device is not there
                    tried[-1] = "500000 (not possible on this adapter)"
                    continue
                raise
            try:
                self._ser.reset_input_buffer()
                decoder = TelegramDecoder(from_device=True, address=self.address)
                if self._listen(decoder, self.timeouts.detect_listen, rate, accept_ack=False):
                    return rate
                self._write_raw(probe, rate)
                if self._listen(decoder, self.timeouts.detect_probe, rate, accept_ack=True):
                    return rate
            except (serial.SerialException, OSError) as exc:
                raise _PortLost(exc) from None
        rates = ", ".join(map(str, tried))
        raise NoDeviceError(f"no LMS2xx answers on {self.port} (tried {rates} Bd); is it powered, "
                            "connected to this port, and wired for RS-232/RS-422 as the port is?")

    def _listen(self, decoder: TelegramDecoder, window: float, rate: int, accept_ack: bool) -> bool:
        """Read for ``window`` seconds: True on a valid frame, or (``accept_ack``)
        on an ACK/NAK that the line stays quiet after."""
        deadline = time.monotonic() + window
        quiet = max(0.02, 20 * BITS_PER_BYTE / rate)
        candidate_at: float | None = None
        discarded = 0
        last_rx = time.monotonic()
        while True:
            now = time.monotonic()
            if candidate_at is not None and now - max(candidate_at, last_rx) >= quiet:
                return True
            if now >= deadline:
                return candidate_at is not None and now - last_rx >= quiet / 2
            data = self._ser.read(max(1, self._ser.in_waiting))
            now = time.monotonic()
            if data:
                last_rx = now
                events = decoder.feed(data)
            elif decoder.pending and now - last_rx > self.timeouts.idle:
                events = decoder.expire()
            else:
                continue
            for ev in events:
                if isinstance(ev, Telegram):
                    return True
                if accept_ack and isinstance(ev, Ack | Nak):
                    candidate_at, discarded = now, decoder.stats.bytes_discarded
            if candidate_at is not None and decoder.stats.bytes_discarded > discarded:
                candidate_at = None  # noise after it: the 06/15 was noise too

    # ----------------------------------------------------------- configuring

    def _configure(self, rate: int) -> None:
        t = self.timeouts
        self._switch_mode(msg.SwitchMode.on_request(), "stop streaming (20h 25h)")
        if rate != self.baud:
            self._switch_baud(self.baud)
        type_reply = self._request(msg.RequestType(), 0xBA, t.reply)
        status = self._request(msg.RequestStatus(), 0xB1, t.reply)
        current = (int(status.angle), int(status.resolution))
        if current != (self.variant.angle, self.variant.resolution):
            reply = self._request(msg.SetVariant(self.variant.angle, self.variant.resolution),
                                  0xBB, t.reply)
            if not reply.ok:
                raise CommandRefused(f"{self.port}: the device refused variant {self.variant} "
                                     f"(it reports {reply.angle}/{reply.resolution / 100:g})")
        block = self._request(msg.ReadConfig(), 0xF4, t.reply).config
        wanted = {"units": int(self.units), "realtime_indices": self.realtime_indices}
        if self.measuring_mode is not None:
            wanted["measuring_mode"] = int(self.measuring_mode)
        changes = {k: v for k, v in wanted.items() if _as_int(getattr(block, k)) != int(v)}
        if changes:
            log.info("%s: writing configuration (77h): %s", self.port, changes)
            self._switch_mode(msg.SwitchMode.installation(), "installation mode (20h 00h)")
            written = self._request(msg.WriteConfig(block.replace(**changes)), 0xF7, t.configure)
            if not written.ok:
                raise CommandRefused(f"{self.port}: the device refused the configuration {changes}")
            block = written.config if written.config is not None else block.replace(**changes)
            self._switch_mode(msg.SwitchMode.on_request(), "leave installation mode (20h 25h)")
        self.model_text = type_reply.text.strip()
        self.config = DeviceConfig(
            variant=self.variant, units=Units(_as_int(block.units)),
            measuring_mode=MeasuringMode(_as_int(block.measuring_mode)), baud=self.baud,
            realtime_indices=bool(block.realtime_indices), model=type_reply.model,
            firmware=type_reply.firmware or status.firmware)
        period = getattr(status, "revolution_period", 0.0)
        self._revolution = period if 0.005 < period < 0.05 else REVOLUTION
        period = self._scan_period()
        if self._fresh or self._sequencer.period != period:
            self._sequencer.reset(period, round(self._nominal_interval() / period))
            self._fresh = False
        self._sequencer.resume()
        self._running = True
        if self.streaming and self.interlaced:
            self._switch_mode(msg.SwitchMode.interlaced(), "stream partial scans (20h 2Ah)")
        elif self.streaming:
            self._switch_mode(*self._stream_request())
        self._stream_since = time.monotonic()

    def _stream_request(self) -> tuple[msg.SwitchMode, str]:
        """The 20h request that streams what was asked for, and what it does."""
        if self.subrange and self.means > 1:
            return (msg.SwitchMode.mean_subrange(self.means, *self.subrange),
                    f"stream the mean of {self.means} scans, values {self.subrange[0]}.."
                    f"{self.subrange[1]} (20h 28h)")
        if self.subrange:
            return (msg.SwitchMode.subrange(*self.subrange),
                    f"stream values {self.subrange[0]}..{self.subrange[1]} (20h 27h)")
        if self.means > 1:
            return msg.SwitchMode.mean(self.means), f"stream the mean of {self.means} scans (20h 26h)"
        return msg.SwitchMode.stream_all(), "stream all values (20h 24h)"

    def _switch_mode(self, request, what: str, tries: int | None = None,
                     ack_wait: float | None = None) -> None:
        reply = self._request(request, _MODE_SWITCHED, self.timeouts.mode_switch, tries, ack_wait)
        if not reply.ok:
            raise CommandRefused(f"{self.port}: the device refused to {what}")

    def _switch_baud(self, rate: int) -> None:
        """The device's way: ask at the old rate, the reply comes at the old rate,
        then the host follows and checks that the device answers."""
        # First make sure the host's UART can do the rate at all: once the device
        # has switched, a host that cannot follow has lost it.
        old = self._wire_baud
        self._set_host_baud(rate)
        self._set_host_baud(old)
        self._switch_mode(msg.SwitchMode.baud(rate), f"switch to {rate} Bd")
        self._set_host_baud(rate)
        self._decoder.reset()
        self._last_baud = rate
        if self._abort.wait(self.timeouts.baud_settle):
            raise _Aborted()
        self._request(msg.RequestErrors(), 0xB2, self.timeouts.reply)

    def _restore_defaults(self) -> None:
        # The device can miss a request while it scans, so each one is resent when not
        # ACKed within ack_wait; a device that went silent therefore holds close() up
        # for tries x ack_wait, not 2 x 9 s of mode-switch timeouts.
        ack = self.timeouts.ack_wait
        self._switch_mode(msg.SwitchMode.on_request(), "stop streaming (20h 25h)", ack_wait=ack)
        if self._wire_baud != DEFAULT_BAUD:
            self._switch_mode(msg.SwitchMode.baud(DEFAULT_BAUD), f"switch to {DEFAULT_BAUD} Bd",
                              ack_wait=ack)
            self._set_host_baud(DEFAULT_BAUD)
            self._last_baud = DEFAULT_BAUD

    # --------------------------------------------------------------- commands

    def _request(self, request, code: int, timeout: float, tries: int | None = None,
                 ack_wait: float | None = None):
        """Send ``request`` and return the parsed reply with response ``code``."""
        telegram, _ = self._transact(request, frozenset((code,)), timeout, tries, ack_wait)
        try:
            return msg.parse_reply(telegram)
        except ProtocolError as exc:
            self._stats.protocol_errors += 1
            raise ProtocolError(f"{self.port}: {exc}") from None

    def _transact(self, request, codes: frozenset[int], timeout: float,
                  tries: int | None = None,
                  ack_wait: float | None = None) -> tuple[Telegram, float]:
        """Send ``request`` until a reply with one of ``codes`` arrives.

        A NAK is answered by a resend after ``nak_wait``; a timeout by a resend
        up to ``tries`` attempts; a 92h "bad command" raises CommandRefused.
        With ``ack_wait``, an attempt that gets no ACK, NAK or reply within that
        time counts as timed out at once (the device missed it). Both waits are
        lengthened by :func:`in_flight_allowance`, so a device that sends the rest
        of a telegram before it answers is not taken for one that missed the request.
        """
        payload = request.to_telegram(self.address).encode()
        name = type(request).__name__
        t = self.timeouts
        allowance = in_flight_allowance(self._wire_baud)
        timeout += allowance
        if ack_wait is not None:
            ack_wait += allowance
        with self._cmd_lock:
            attempts = naks = resends = 0
            while True:
                if self._abort.is_set():
                    raise _Aborted()
                if self._ser is None:
                    raise _PortLost(f"{self.port} is not open")
                pending = _Pending(codes | {_BAD_COMMAND})
                with self._pending_lock:
                    self._pending = pending
                started = time.perf_counter()
                try:
                    self._write_raw(payload, self._wire_baud)
                except _PortLost:
                    self._clear_pending()
                    raise
                except (serial.SerialException, OSError) as exc:
                    self._clear_pending()
                    raise _PortLost(exc) from None
                if self._wire_baud > 38400 and time.perf_counter() - started > \
                        (len(payload) - 1) * BYTE_PACING + t.write_gap:
                    # Held up mid-telegram: the device may have dropped it (> 6 ms
                    # between bytes). An ACK, NAK or reply says it did not; silence
                    # for nak_wait (>= 30 ms, so its partial frame has expired) means
                    # resend now rather than after the full reply timeout.
                    self._stats.late_writes += 1
                    if not pending.heard.wait(t.nak_wait) and not pending.event.is_set() \
                            and resends < t.nak_retries:
                        resends += 1
                        self._stats.resends += 1
                        self._clear_pending()
                        log.debug("%s: %s write was held up; resending", self.port, name)
                        continue
                if ack_wait is None or pending.heard.wait(ack_wait):
                    pending.event.wait(timeout)
                self._clear_pending()
                if pending.error is not None:
                    raise _PortLost(pending.error)
                if self._abort.is_set():
                    raise _Aborted()
                reply = pending.reply
                if reply is not None:
                    if reply.command == _BAD_COMMAND and _BAD_COMMAND not in codes:
                        raise CommandRefused(f"{self.port}: the device rejected {name} (92h)")
                    return reply, pending.reply_time
                if pending.nak:
                    naks += 1
                    self._stats.naks += 1
                    if naks > t.nak_retries:
                        raise DeviceTimeout(f"{self.port}: {name} NAKed {naks} times in a row")
                    if self._abort.wait(t.nak_wait):
                        raise _Aborted()
                    continue
                attempts += 1
                self._stats.timeouts += 1
                if attempts >= (tries or t.tries):
                    waited = f"{timeout:g} s" if ack_wait is None or pending.acked else \
                        f"{ack_wait:g} s without an ACK"
                    raise DeviceTimeout(f"{self.port}: no reply to {name} after {attempts} tries "
                                        f"of {waited} at {self._wire_baud} Bd")
                log.debug("%s: %s timed out (try %d of %d)", self.port, name, attempts, t.tries)

    def _clear_pending(self) -> None:
        with self._pending_lock:
            self._pending = None

    def _write_raw(self, payload: bytes, rate: int) -> None:
        ser = self._ser
        if ser is None:
            raise _PortLost(f"{self.port} is not open")
        if rate <= 38400:
            # A byte lasts >= 260 us here: one write keeps the bytes back to back,
            # far inside the 6 ms inter-byte limit.
            ser.write(payload)
            return
        # 500 kBd: >= 55 us between bytes. Busy-wait: sleep() is far coarser.
        next_at = time.perf_counter()
        for b in payload:
            while time.perf_counter() < next_at:
                pass
            ser.write(bytes((b,)))
            next_at = time.perf_counter() + BYTE_PACING

    # ----------------------------------------------------------------- reader

    def _start_reader(self) -> None:
        self._reader_stop.clear()
        self._decoder.reset()
        self._last_scan_end = None
        self._reader = threading.Thread(target=self._read_loop, args=(self._ser,),
                                        name="lms2xx-reader", daemon=True)
        self._reader.start()

    def _stop_reader(self) -> None:
        reader, self._reader = self._reader, None
        if reader is None:
            return
        self._reader_stop.set()
        if reader is not threading.current_thread():
            reader.join()

    def _read_loop(self, ser: serial.Serial) -> None:
        decoder = self._decoder
        last_rx = time.monotonic()
        while not self._reader_stop.is_set():
            try:
                data = ser.read(max(1, ser.in_waiting))
            except Exception as exc:  # noqa: BLE001 - any failure of the port ends the reader
                if not self._reader_stop.is_set():
                    self._port_failed(exc)
                return
            now = time.time()
            mono = time.monotonic()
            if data:
                last_rx = mono
                events = decoder.feed(data)
            elif decoder.pending and mono - last_rx > self.timeouts.idle:
                events = decoder.expire()
            else:
                continue
            if not events:
                continue
            for ev, t_end in zip(events, self._arrival_times(events, now, bool(data)), strict=True):
                self._dispatch(ev, t_end)

    def _arrival_times(self, events: list, now: float, read_data: bool) -> list[float]:
        """When each event's last byte arrived (epoch s); the read returned at ``now``."""
        if not read_data:
            return [now] * len(events)
        decoder = self._decoder
        byte_time = BITS_PER_BYTE / self._wire_baud
        times = wire_times([ev.end for ev in events], decoder.offset, now, byte_time)
        if self._running and self._pending is None:  # streaming: scans leave on a lattice
            scans = [i for i, ev in enumerate(events)
                     if isinstance(ev, Telegram) and ev.command in _SCAN_REPLIES]
            refined = lattice_times([times[i] for i in scans], [events[i].end for i in scans],
                                    [len(events[i]) for i in scans], self._sequencer.interval)
            for i, t in zip(scans, refined, strict=True):
                times[i] = t
        return times

    def _dispatch(self, ev, t_end: float) -> None:
        if isinstance(ev, Telegram):
            self._stats.telegrams += 1
            with self._pending_lock:
                pending = self._pending
                if pending is not None and pending.reply is None and ev.command in pending.codes:
                    pending.reply, pending.reply_time = ev, t_end
                    pending.heard.set()
                    pending.event.set()
                    return
            if ev.command in _SCAN_REPLIES:
                self._deliver(ev, t_end)
            elif ev.command == _POWER_ON:
                if self._resetting:
                    self._powered_on.set()  # the reset's own 90h, not a power cycle
                elif self._running:
                    self._signal_lost("power_cycle", "the device powered up again (90h)")
            else:
                self._stats.unrelated += 1
        elif isinstance(ev, Ack):
            with self._pending_lock:
                if self._pending is not None:
                    self._pending.acked = True
                    self._pending.heard.set()
        elif isinstance(ev, Nak):
            # Honoured even after an ACK: the decoder's ACK/NAK are hints (a 06h or
            # 15h before a false STX inside a cut-off scan fakes one), and resending
            # an idempotent request costs 30 ms where a missed NAK costs a timeout.
            with self._pending_lock:
                pending = self._pending
                if pending is not None and pending.reply is None:
                    pending.nak = True
                    pending.heard.set()
                    pending.event.set()
        elif isinstance(ev, CorruptTelegram):
            pass  # counted by the decoder

    def _deliver(self, telegram: Telegram, t_end: float) -> None:
        if not self._running or self.config is None:
            self._stats.unrelated += 1
            return
        scan = self._make_scan(telegram, t_end)
        if scan is None:
            return
        with self._queue_cond:
            if len(self._queue) == self._queue.maxlen:
                self._stats.dropped += 1
            self._queue.append(scan)
            self._queue_cond.notify()

    def _make_scan(self, telegram: Telegram, t_end: float) -> Scan | None:
        try:
            values = msg.parse_reply(telegram)
            arrival = time.monotonic() - (time.time() - t_end)
            start = telegram.end - len(telegram) if telegram.end is not None else None
            back_to_back = start is not None and start == self._last_scan_end
            self._last_scan_end = telegram.end
            seq = self._sequencer.next(arrival, back_to_back)
            self._stats.missed = self._sequencer.skipped
            # The lattice point is the better estimate: it keeps most of a late reader's delay out.
            t_end -= max(0.0, arrival - self._sequencer.expected)
            scan = decode_scan(values, self.config, timestamp=t_end, sequence=seq)
        except (ProtocolError, ConfigError) as exc:
            self._stats.protocol_errors += 1
            log.debug("%s: measured values rejected: %s", self.port, exc)
            return None
        self._stats.scans += 1
        return scan

    def _scan_period(self) -> float:
        """Seconds the device takes to measure one complete scan (one revolution for
        an interlaced partial scan)."""
        if self.interlaced:
            return self._revolution
        variant = self.config.variant if self.config else self.variant
        return {100: 1, 50: 2, 25: 4}[variant.resolution] * self._revolution * self.means

    def _nominal_interval(self) -> float:
        """Expected time between delivered complete scans, seconds: a new scan can
        only go out once the previous one has left the wire (10 bits a byte)."""
        variant = self.config.variant if self.config else self.variant
        n_values = 181 if self.interlaced else variant.n_values
        header = 0  # the bytes before the count word: BYTE n (B6h), WORD first, last (B7h)
        if self.subrange:
            n_values = self.subrange[1] - self.subrange[0] + 1
            header += 4
        if self.means > 1:
            header += 1
        size = 10 + header + 2 * n_values + (2 if self.realtime_indices else 0)
        wire = size * BITS_PER_BYTE / self._wire_baud
        period = self._scan_period()
        return math.ceil(wire / period - 1e-9) * period

    # --------------------------------------------------------- loss, reconnect

    def _port_failed(self, exc: BaseException) -> None:
        with self._pending_lock:
            if self._pending is not None:
                self._pending.error = exc
                self._pending.event.set()
        self._signal_lost("disconnected", f"{self.port} failed: {exc}", exc)

    def _signal_lost(self, kind: str, message: str, error: BaseException | None = None) -> None:
        if self._lost.is_set():
            return
        self._running = False
        self._emit(kind, message, error)
        if not self.reconnect and self._is_open:
            self._failure = DriverError(f"{message} (reconnect is off)")
            with self._queue_cond:
                self._queue_cond.notify_all()
        self._lost.set()

    def _stall_limit(self) -> float:
        if self.timeouts.stall is not None:
            return self.timeouts.stall
        return max(1.5, 5 * self._sequencer.interval)

    def _supervise(self) -> None:
        while not self._closed.is_set():
            if not self._lost.wait(0.1):
                if self._running and self.streaming and not self._cmd_lock_busy():
                    last = self._sequencer.last or 0.0
                    since = time.monotonic() - max(last, self._stream_since)
                    if since > self._stall_limit():
                        self._signal_lost("stalled", f"{self.port}: no scan for {since:.1f} s")
                continue
            if self._closed.is_set():
                return
            self._recover()

    def _cmd_lock_busy(self) -> bool:
        if self._cmd_lock.acquire(blocking=False):
            self._cmd_lock.release()
            return False
        return True

    def _recover(self) -> None:
        self._running = False
        self._teardown()
        attempt = 0
        while not self._closed.is_set():
            attempt += 1
            self._stats.reconnect_attempts += 1
            try:
                self._lost.clear()
                self._connect()
            except _Aborted:
                self._teardown()
                return
            except (DriverError, _PortLost, serial.SerialException, OSError) as exc:
                self._teardown()
                limit = self.backoff.attempts
                if limit is not None and attempt >= limit:
                    self._failure = DriverError(f"{self.port}: gave up reconnecting after "
                                                f"{attempt} attempts: {exc}")
                    self._emit("gave_up", str(self._failure), exc, attempt)
                    with self._queue_cond:
                        self._queue_cond.notify_all()
                    return
                delay = self.backoff.delay(attempt)
                self._emit("reconnect_failed", f"{self.port}: reconnect attempt {attempt} failed "
                           f"({exc}); next in {delay:.2f} s", exc, attempt, delay)
                if self._closed.wait(delay):
                    return
                continue
            self._lost.clear()
            self._stats.reconnects += 1
            self._emit("reconnected", f"{self.port}: reconnected after {attempt} attempt(s): "
                       f"{self._describe()}", None, attempt)
            return

    def _emit(self, kind: str, message: str, error: BaseException | None = None,
              attempt: int = 0, delay: float = 0.0) -> None:
        level = logging.INFO if kind in ("connected", "reconnected") else logging.WARNING
        log.log(level, "%s", message)
        if self.on_event is None:
            return
        try:
            self.on_event(SessionEvent(kind, message, time.time(), error, attempt, delay))
        except Exception:  # noqa: BLE001 - a broken hook must not stop the session
            log.exception("on_event hook failed")


def _as_int(value) -> int:
    return int(value.value if hasattr(value, "value") else value)


def _port_error(port: str, exc: serial.SerialException) -> PortError:
    code = getattr(exc, "errno", None)
    if code == errno.ENOENT:
        return PortError(f"serial port {port} does not exist (check the path; "
                         "USB adapters appear as /dev/ttyUSB* or /dev/ttyACM*)")
    if code in (errno.EACCES, errno.EPERM):
        return PortError(f"permission denied opening {port}: add your user to the 'dialout' group "
                         "(sudo usermod -aG dialout $USER, then log in again)")
    if code == errno.EBUSY or "exclusively lock" in str(exc):
        return PortError(f"serial port {port} is busy (another program has it open)")
    if code == errno.EISDIR:
        return PortError(f"{port} is a directory, not a serial port")
    if "Could not configure port" in str(exc) or code == errno.ENOTTY:
        return PortError(f"{port} is not a serial port")
    return PortError(f"cannot open serial port {port}: {exc}")


__all__ = ["BAUD_RATES", "Backoff", "LMS2xx", "ScanSequencer", "SessionEvent", "SessionStats",
           "Timeouts"]
