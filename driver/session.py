"""The LMS2xx device session over pyserial: threads and a port around the conversation.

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

What is said and when (rate detection, ACK/NAK, retries, timeouts, the
configuration sequence, streaming, scan numbering and timestamps, stall
detection, reconnecting with backoff) is decided by the sans-I/O
:class:`driver.conversation.Conversation`, whose docstrings hold those rules.
Here, a reader thread owns every read of the port and hands the bytes, with the
time the read returned, to the conversation; a service thread performs what it
asks (open or close the port, set the UART's rate, flush input, write a request:
in one write at <= 38400 Bd, byte by byte >= 55 us apart at 500 kBd, busy-waiting
since sleeps are far coarser), wakes it at its deadlines, puts scans in a bounded
queue (the newest are kept; drops are counted), answers the waiting callers and
calls ``on_event``. One lock guards the conversation; commands may come from any
thread and run one at a time.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Iterator

import serial

from driver import events as ev
from driver import messages as msg
from driver import serial_port, timing
from driver.conversation import Conversation
from driver.errors import ConfigError, DeviceTimeout, DriverError
from driver.events import SessionEvent, SessionStats
from driver.framing import TelegramDecoder
from driver.scan import DeviceConfig, MeasuringMode, Scan, Units, Variant
from driver.settings import DEFAULT_VARIANT, Backoff, SessionSettings, Timeouts
from driver.timing import BAUD_RATES, BITS_PER_BYTE, ScanSequencer, lattice_times, wire_times

log = logging.getLogger(__name__)

#: Most bytes one hand-over to the conversation drains from the port (1.3 s at 500 kBd).
_DRAIN_LIMIT = 1 << 16
#: Longest the service thread sleeps without a deadline, seconds.
_IDLE_WAKE = 0.1
_TIMEOUTS, _BACKOFF = Timeouts(), Backoff()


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
    on_bytes:
        Called with (time.time(), bytes) for every chunk of the device's stream once
        the rate is found (the bytes the scans are decoded from; ``scanlines record``
        writes them to its file), from the reader thread.
    restore_on_close:
        On close stop streaming and return the device to 9600 Bd.

    The checked options are in ``settings`` (:class:`SessionSettings`) and, read-only,
    attributes of the same names.
    """

    def __init__(self, port: str, baud: int = 38400, variant: Variant | str = DEFAULT_VARIANT,
                 units: Units | str = Units.MM, measuring_mode: MeasuringMode | int | None = None,
                 realtime_indices: bool = False, address: int = 0, reconnect: bool = True, *,
                 stream: bool = True, interlaced: bool = False, means: int = 1,
                 subrange: tuple[int, int] | None = None, queue_size: int = 64,
                 on_event: Callable[[SessionEvent], None] | None = None,
                 on_bytes: Callable[[float, bytes], None] | None = None,
                 timeouts: Timeouts = _TIMEOUTS, backoff: Backoff = _BACKOFF,
                 restore_on_close: bool = True) -> None:
        self.settings = SessionSettings(
            port=port, baud=baud, variant=variant, units=units, measuring_mode=measuring_mode,
            realtime_indices=realtime_indices, address=address, reconnect=reconnect,
            streaming=stream, interlaced=interlaced, means=means, subrange=subrange,
            timeouts=timeouts, backoff=backoff, restore_on_close=restore_on_close)
        if queue_size < 1:
            raise ConfigError(f"queue_size must be at least 1 (got {queue_size!r})")
        for f in dataclasses.fields(self.settings):
            setattr(self, f.name, getattr(self.settings, f.name))
        self.on_event = on_event
        self._conv = Conversation(self.settings, epoch_offset=time.time() - time.monotonic())
        if on_bytes is not None:
            self._conv.decoder = _TappedDecoder(on_bytes, from_device=True, address=address)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)   # the service thread waits on it
        self._ready = threading.Condition(self._lock)  # consumers and callers wait on it
        self._queue: collections.deque[Scan] = collections.deque(maxlen=queue_size)
        self._results: dict[int, ev.RequestDone] = {}
        self._ser: serial.Serial | None = None
        self._port_cond = threading.Condition()  # reads against rate changes and flushes
        self._reading, self._holding, self._epoch = False, 0, 0
        self._reader: threading.Thread | None = None
        self._reader_stop = threading.Event()
        self._service: threading.Thread | None = None
        self._service_stop = False
        self._is_open = False
        self._closed = True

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
        return self._conv.connected

    @property
    def config(self) -> DeviceConfig | None:
        """What the device is set to (None until connected)."""
        return self._conv.config

    @property
    def model_text(self) -> str:
        """The device's type string (BAh), e.g. "LMS200;301063;V02.10"."""
        return self._conv.model_text

    @property
    def found_baud(self) -> int | None:
        """The rate the device was found at when the session last connected."""
        return self._conv.found_baud

    @property
    def stats(self) -> SessionStats:
        """A snapshot of the counters."""
        with self._lock:
            return self._conv.counters()

    def open(self) -> LMS2xx:
        """Connect and configure the device (see the module docstring).

        Raises :class:`PortError` (cannot open the port), :class:`NoDeviceError`
        (nothing answers at any rate) or another :class:`DriverError`; the port
        is closed and no thread is left behind when it does.
        """
        if self._is_open:
            return self
        self._closed = False
        self._start_service()
        try:
            self._call(self._conv.open)
        except BaseException:
            self._shutdown()
            raise
        self._is_open = True
        return self

    def close(self) -> None:
        """Stop streaming, return the device to 9600 Bd, close the port, end the threads."""
        with self._lock:
            self._closed = True
            self._ready.notify_all()
        if self._service is not None:
            self._shutdown()

    def read_scan(self, timeout: float | None = 1.0) -> Scan:
        """The oldest unread scan, waiting up to ``timeout`` seconds (None: forever).

        Raises :class:`DeviceTimeout` when none arrives in time and
        :class:`DriverError` when the session is closed or has given up.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._lock:
            while True:
                if self._queue:
                    return self._queue.popleft()
                if self._conv.failure is not None:
                    raise self._conv.failure
                if self._closed:
                    raise DriverError(f"{self.port}: session closed")
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    raise DeviceTimeout(f"{self.port}: no scan within {timeout:g} s")
                self._ready.wait(_IDLE_WAKE if remaining is None else min(remaining, _IDLE_WAKE))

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
                if self._closed and self._conv.failure is None:
                    return
                raise

    def request_scan(self, timeout: float | None = None) -> Scan:
        """One scan: the next streamed one, or (``stream=False``) one polled with 30h 01h
        (30h 08h, the current partial scan, when ``interlaced``)."""
        if self.streaming:
            return self.read_scan(self.timeouts.reply if timeout is None else timeout)
        return self._call(lambda now: self._conv.poll_scan(now, timeout))

    def status(self) -> msg.StatusReply:
        """The device's status block (31h -> B1h)."""
        return self._call(lambda now: self._conv.ask(msg.RequestStatus(), now))

    def device_type(self) -> str:
        """The device's type string (3Ah -> BAh), e.g. ``"LMS200;301063;V02.10"``."""
        return self._call(lambda now: self._conv.ask(msg.RequestType(), now)).text.strip()

    def errors(self):
        """The device's error memory (32h -> B2h): list of (type, number) pairs."""
        return self._call(lambda now: self._conv.ask(msg.RequestErrors(), now)).errors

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
        self._call(self._conv.reset_device)

    # --------------------------------------------------------- the service

    def _call(self, intend: Callable[[float], int]):
        """Hand an intention to the conversation and wait for its outcome."""
        with self._lock:
            if self._service is None:
                raise ev.PortLost(f"{self.port} is not open")
            handle = intend(time.monotonic())
            self._wake.notify()
            while handle not in self._results:
                self._ready.wait()
            done = self._results.pop(handle)
        if done.error is not None:
            raise done.error
        return done.value

    def _start_service(self) -> None:
        self._service_stop = False
        self._service = threading.Thread(target=self._serve, name="lms2xx-session", daemon=True)
        self._service.start()

    def _shutdown(self) -> None:
        """Close through the conversation (restoring the device when it is running),
        then end the service thread."""
        try:
            self._call(self._conv.close)
        finally:
            with self._lock:
                self._service_stop = True
                self._wake.notify()
            service, self._service = self._service, None
            if service is not None and service is not threading.current_thread():
                service.join()
            self._close_port()  # in case the service ended before the conversation did
            with self._lock:
                self._is_open = False
                self._closed = True
                self._ready.notify_all()

    def _serve(self) -> None:
        conv = self._conv
        while True:
            with self._lock:
                while True:
                    if self._service_stop:
                        return
                    now = time.monotonic()
                    conv.tick(now)
                    out = conv.next_output()
                    if out is not None:
                        break
                    deadline = conv.next_deadline()
                    self._wake.wait(_IDLE_WAKE if deadline is None
                                    else min(_IDLE_WAKE, max(0.0, deadline - now)))
                if isinstance(out, ev.ScanReceived):
                    if len(self._queue) == self._queue.maxlen:
                        conv.stats.dropped += 1
                    self._queue.append(out.scan)
                    self._ready.notify_all()
                elif isinstance(out, ev.RequestDone):
                    self._results[out.handle] = out
                    self._ready.notify_all()
                elif isinstance(out, SessionEvent):
                    self._ready.notify_all()  # a failure may have come with it
            if isinstance(out, ev.Action):
                self._perform(out)
            elif isinstance(out, ev.RequestStarted):
                self._transact(out.request, out.codes, out.timeout, out.tries, out.ack_wait)
            elif isinstance(out, SessionEvent) and self.on_event is not None:
                try:
                    self.on_event(out)
                except Exception:  # noqa: BLE001 - a broken hook must not stop the session
                    log.exception("on_event hook failed")

    def _transact(self, request, codes: frozenset[int], timeout: float, tries: int | None = None,
                  ack_wait: float | None = None) -> None:
        """Called (on the service thread) as the conversation starts each request/reply
        exchange: a hook for logs and spies."""
        log.debug("%s: %s, waiting %g s for %s", self.port, type(request).__name__, timeout,
                  "/".join(f"{c:02X}h" for c in sorted(codes)))

    def _perform(self, action: ev.Action) -> None:
        error, took = None, 0.0
        try:
            if isinstance(action, ev.Write):
                started = time.perf_counter()
                self._write_raw(action.data, action.rate)
                took = time.perf_counter() - started
            elif isinstance(action, ev.SetBaud):
                with self._reader_held():
                    self._ser.baudrate = action.rate
            elif isinstance(action, ev.FlushInput):
                with self._reader_held():
                    self._ser.reset_input_buffer()
            elif isinstance(action, ev.OpenPort):
                self._open_port(action.rate)
            elif isinstance(action, ev.ClosePort):
                self._close_port()
        except Exception as exc:  # noqa: BLE001 - the conversation decides what a failure means
            error = exc
        with self._lock:
            self._conv.action_done(action, time.monotonic(), error, took)

    # ---------------------------------------------------------------- the port

    def _open_port(self, rate: int) -> None:
        ser = serial_port.open_port(self.port, rate)
        self._ser = ser
        self._reader_stop = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, args=(ser, self._reader_stop),
                                        name="lms2xx-reader", daemon=True)
        self._reader.start()

    def _close_port(self) -> None:
        """Stop the reader and close the port; safe to call in any state."""
        reader, self._reader = self._reader, None
        if reader is not None:
            self._reader_stop.set()
            with self._port_cond:
                self._port_cond.notify_all()
            if reader is not threading.current_thread():
                reader.join()
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception as exc:  # noqa: BLE001 - a dead port may fail to close
                log.debug("%s: close failed: %s", self.port, exc)

    def _read_loop(self, ser: serial.Serial, stop: threading.Event) -> None:
        port = self._port_cond
        while not stop.is_set():
            with port:
                while self._holding and not stop.is_set():
                    port.wait()
                self._reading, epoch = True, self._epoch
            try:
                data = ser.read(max(1, ser.in_waiting))
                # What is already waiting goes with it (the kernel hands a backlog over in
                # 4 KB reads): each read is stamped as if its last byte had just arrived.
                while data and len(data) < _DRAIN_LIMIT and (waiting := ser.in_waiting):
                    data += ser.read(waiting)
            except Exception as exc:  # noqa: BLE001 - any failure of the port ends the reader
                if not stop.is_set():
                    with self._lock:
                        self._conv.port_failed(exc, time.monotonic())
                        self._wake.notify()
                return
            finally:
                with port:
                    self._reading = False
                    port.notify_all()
            now = time.monotonic()
            if not data and not _still_idle(ser):
                # Bytes came after the empty read's wait, while the thread was held up: the line
                # was not idle until now, and the next read brings them (a device's pause
                # within its limit must not look long enough to expire a frame).
                continue
            with self._lock:  # an empty read too: the line was idle (a partial frame may expire)
                if epoch == self._epoch and not stop.is_set():
                    self._conv.receive_data(data, now)
                    self._wake.notify()

    @contextlib.contextmanager
    def _reader_held(self):
        """Keep the reader between two reads: a flush or rate change between its select
        and its read fails the read (pyserial takes the port for disconnected); what
        it read before is stale (``_epoch``)."""
        port = self._port_cond
        with port:
            self._holding += 1
            while self._reading:
                port.wait()
            self._epoch += 1
        try:
            yield
        finally:
            with port:
                self._holding -= 1
                port.notify_all()

    def _write_raw(self, payload: bytes, rate: int) -> None:
        """Write ``payload`` paced as a request at ``rate`` must go out."""
        if self._ser is None:
            raise OSError(f"{self.port} is not open")
        serial_port.write_paced(self._ser, payload, timing.byte_gap(rate))


def _still_idle(ser: serial.Serial) -> bool:
    """Nothing waiting on ``ser`` (checked after the caller took its time): the line has been
    idle since the last read; False also when the port cannot say (the next read will fail)."""
    try:
        return not ser.in_waiting
    except Exception:  # noqa: BLE001 - a failing port is the next read's to report
        return False


# With the names tests and callers took from here before the conversation moved out.
class _TappedDecoder(TelegramDecoder):
    """A TelegramDecoder that first hands every chunk it is fed to ``tap(t, bytes)``."""

    def __init__(self, tap: Callable[[float, bytes], None], **kwargs) -> None:
        super().__init__(**kwargs)
        self._tap = tap

    def feed(self, data):
        if data:
            self._tap(time.time(), bytes(data))
        return super().feed(data)


__all__ = ["BAUD_RATES", "BITS_PER_BYTE", "Backoff", "LMS2xx", "ScanSequencer", "SessionEvent",
           "SessionSettings", "SessionStats", "Timeouts", "lattice_times", "wire_times"]
