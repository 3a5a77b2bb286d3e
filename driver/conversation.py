"""The conversation with an LMS2xx as a sans-I/O state machine.

:class:`Conversation` is everything the host decides in a session with the
device (rate detection, the configuration sequence, ACK/NAK and retries,
timeouts, streaming start and stop, scan numbering and timestamps, stall
detection, reconnecting with backoff, resets), with no thread, port or clock
of its own. Its caller (:class:`driver.session.LMS2xx`, or a test with a fake
clock) owns the port and the time, in the shape of h11 and of the emulator's
:class:`fixtures.device.Device`:

Inputs (``now``: seconds on the caller's monotonic clock)
    ``receive_data(data, now)`` what a read of the port returned (b"": nothing),
    ``now`` when it returned; ``port_failed(error, now)`` a read failed; ``tick(now)`` time
    passed (call it by :meth:`next_deadline`); host intentions ``open(now)``,
    ``close(now)``, ``ask(request, now)`` (a query such as 31h),
    ``poll_scan(now)`` (30h), ``reset_device(now)``: each returns a handle that
    a :class:`RequestDone` output answers later.

Outputs (:meth:`next_output`, oldest first)
    Actions the caller performs on the port and then confirms with
    :meth:`action_done` (the conversation waits for that before its next step):
    :class:`OpenPort`, :class:`ClosePort`, :class:`SetBaud`, :class:`FlushInput`,
    :class:`Write` (bytes with the gap to leave between them). Notices:
    :class:`ScanReceived` (a decoded :class:`~driver.scan.Scan`),
    :class:`SessionEvent` (connected, disconnected, power_cycle, stalled,
    reconnect_failed, reconnected, gave_up, reset, reset_failed) and
    :class:`RequestStarted` (a request/reply exchange begins) and
    :class:`RequestDone` (an intention's value or error). ``next_deadline()`` is
    when :meth:`tick` is next needed; ``failure`` is set once the session has
    given up (or lost the device with reconnecting off).

Each sequence (connect, configure, a query, the restore on close, a reset, a
reconnect) is a generator that yields what it waits for: an action, or
:class:`_Until` (a deadline and a condition on what has been received). One
runs at a time; host intentions queue behind it.
"""

from __future__ import annotations

import dataclasses
import logging
from collections import deque
from collections.abc import Callable, Generator
from dataclasses import dataclass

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
from driver.events import (
    Aborted,
    Action,
    ClosePort,
    FlushInput,
    OpenPort,
    PortLost,
    RequestDone,
    RequestStarted,
    ScanReceived,
    SessionEvent,
    SessionStats,
    SetBaud,
    Write,
)
from driver.framing import Ack, Nak, Telegram, TelegramDecoder
from driver.scan import DeviceConfig, MeasuringMode, Scan, Units, decode_scan
from driver.settings import SessionSettings
from driver.timing import (
    BITS_PER_BYTE,
    BYTE_PACING,
    DEFAULT_BAUD,
    REVOLUTION,
    ScanSequencer,
    delivery_interval,
    in_flight_allowance,
    lattice_times,
    scan_period,
    scan_telegram_size,
    wire_times,
)

log = logging.getLogger(__name__)

_POWER_ON = 0x90
_BAD_COMMAND = 0x92
_MODE_SWITCHED = 0xA0
_MEASURED_VALUES = 0xB0
#: Every reply that carries a scan's values: B0h, mean values B6h, sub-range B7h,
#: mean sub-range BFh.
SCAN_REPLIES = frozenset((0xB0, 0xB6, 0xB7, 0xBF))


# ------------------------------------------------------------- internals

@dataclass(eq=False, slots=True)
class _Until:
    """Resume when ``ready()`` holds or at ``deadline`` (None: no deadline)."""

    deadline: float | None
    ready: Callable[[], bool] | None = None


@dataclass(eq=False, slots=True)
class _Pending:
    """The request waiting for its reply."""

    codes: frozenset[int]
    heard: bool = False  # ACK, NAK or reply
    done: bool = False   # NAK or reply
    reply: Telegram | None = None
    reply_time: float = 0.0
    acked: bool = False
    nak: bool = False


@dataclass(eq=False, slots=True)
class _Listener:
    """Rate detection at one rate: a decoder of its own and what it heard."""

    decoder: TelegramDecoder
    last_rx: float = 0.0
    accept_ack: bool = False
    telegram: bool = False
    candidate_at: float | None = None  # an ACK/NAK that may prove the rate
    discarded: int = 0
    changed: bool = False
    probed: bool = False    # the probe (20h 25h) went out
    answered: bool = False  # and its A0h (or 92h) came back


@dataclass(eq=False, slots=True)
class _Procedure:
    steps: Generator
    handle: int | None  # None: the conversation's own (no RequestDone)
    kind: str           # "open", "close", "recover" or "user"


Steps = Generator[object, object, object]


class Conversation:
    """The host's side of a session with one LMS2xx (see the module docstring).

    ``settings`` what to set the device to; ``epoch_offset`` seconds added to the
    caller's clock for scan timestamps and event times (seconds since the epoch).
    Public state: ``stats`` (:class:`SessionStats`), ``decoder`` (the telegram
    decoder of the main stream; replaceable before :meth:`open`), ``config``
    (:class:`~driver.scan.DeviceConfig` once configured), ``model_text``,
    ``found_baud``, ``wire_baud`` (the host UART's rate), ``connected``,
    ``is_open``, ``failure``.
    """

    def __init__(self, settings: SessionSettings | None = None, epoch_offset: float = 0.0) -> None:
        self.settings = s = settings or SessionSettings()
        self.timeouts = s.timeouts
        self.epoch_offset = epoch_offset
        self.stats = SessionStats()
        self.decoder = TelegramDecoder(from_device=True, address=s.address)
        self.config: DeviceConfig | None = None
        self.model_text = ""
        self.found_baud: int | None = None
        self.wire_baud = DEFAULT_BAUD
        self.is_open = False
        self.failure: BaseException | None = None
        self._running = False          # configured and delivering
        self._now = 0.0
        self._outputs: deque = deque()
        self._queue: deque[_Procedure] = deque()
        self._proc: _Procedure | None = None
        self._wait: _Until | None = None
        self._awaiting: Action | None = None
        self._handles = 0
        self._port_open = False
        self._port_error: BaseException | None = None
        self._closing = True           # until open()
        self._abort = False            # throw Aborted into the running sequence
        self._lost = False
        self._gave_up = False
        self._pending: _Pending | None = None
        self._listener: _Listener | None = None
        self._last_rx = 0.0
        self._last_baud: int | None = None  # the rate the device was last seen at
        self._sequencer = ScanSequencer()
        self._last_scan_end: int | None = None  # stream offset just past the last scan made
        self._fresh = True
        self._stream_since = 0.0
        self._revolution = REVOLUTION
        self._resetting = False        # a reset owns the 90h
        self._powered_on = False

    # ------------------------------------------------------------- state

    @property
    def connected(self) -> bool:
        """True while the device is configured and delivering (not reconnecting)."""
        return self._running

    def counters(self) -> SessionStats:
        """A snapshot of :attr:`stats` with the decoder's counts filled in."""
        snap = dataclasses.replace(self.stats)
        d = self.decoder.stats
        snap.crc_errors, snap.resyncs, snap.bytes_in = d.crc_errors, d.resyncs, d.bytes_in
        return snap

    def next_output(self):
        """The oldest output not yet taken, or None."""
        return self._outputs.popleft() if self._outputs else None

    def next_deadline(self) -> float | None:
        """When :meth:`tick` is next needed (the caller's clock), or None."""
        times = []
        if self._wait is not None and self._wait.deadline is not None and self._awaiting is None:
            times.append(self._wait.deadline)
        if self._watching_stall():
            times.append(self._stall_since() + self._stall_limit())
        return min(times) if times else None

    # ------------------------------------------------------------- inputs

    def receive_data(self, data: bytes, now: float) -> None:
        """What a read of the port returned at ``now``: bytes, or b"" (nothing came).

        Only an empty read abandons a partial frame, once the line has been idle
        ``Timeouts.idle`` (the device pauses at most 14 ms inside a telegram): a
        reader held up by a busy host finds the rest of the frame waiting, so the
        time alone proves nothing."""
        self._now = max(self._now, now)
        if self._port_open:
            lst, idle = self._listener, self.timeouts.idle
            if lst is not None:
                if data or (lst.decoder.pending and now >= lst.last_rx + idle):
                    self._listen_feed(lst, data, now, expire=not data)
            elif data:
                self._last_rx = now
                events = self.decoder.feed(data)
                for ev, t_end in zip(events, self._arrival_times(events, now), strict=True):
                    self._dispatch(ev, t_end)
            elif self.decoder.pending and now >= self._last_rx + idle:
                for ev in self.decoder.expire():
                    self._dispatch(ev, now)
        self._advance()

    def tick(self, now: float) -> None:
        """Time has passed: waits and timeouts expire, the stall watch looks."""
        self._now = max(self._now, now)
        self._advance()

    def port_failed(self, error: BaseException, now: float) -> None:
        """A read of the port failed (unplugged adapter, vanished pty)."""
        self._now = max(self._now, now)
        if self._port_open and self._port_error is None:
            self._port_error = error
            self._signal_lost("disconnected", f"{self.settings.port} failed: {error}", error)
        self._advance()

    def action_done(self, action: Action, now: float, error: BaseException | None = None,
                    took: float = 0.0) -> None:
        """The caller performed ``action`` (``error``: it failed; ``took``: seconds a
        :class:`Write` lasted)."""
        self._now = max(self._now, now)
        if action is not self._awaiting:
            raise RuntimeError(f"{action!r} is not the action the conversation waits for")
        self._awaiting = None
        if error is None:
            if isinstance(action, OpenPort):
                self._port_open, self._port_error = True, None
                self.wire_baud, self._last_rx = action.rate, now
                self.decoder.reset()
            elif isinstance(action, SetBaud):
                self.wire_baud = action.rate
            elif isinstance(action, ClosePort):
                self._port_open, self._port_error, self._listener = False, None, None
        self._step(self._proc, took, error)
        self._advance()

    # --------------------------------------------------------- intentions

    def open(self, now: float) -> int:
        """Connect: find the rate, configure, start streaming; done with None."""
        self._now = max(self._now, now)
        self._closing = self._abort = self._lost = self._gave_up = False
        self.failure = None
        self._fresh = True  # learn the scan spacing anew
        return self._submit(self._open_steps(), "open")

    def close(self, now: float) -> int:
        """Stop streaming and return the device to 9600 Bd (``restore_on_close``), then
        close the port; the running sequence is aborted, queued ones fail."""
        self._now = max(self._now, now)
        self._closing = True
        if self._proc is not None and self._proc.kind != "close":
            self._abort = True
        while self._queue:
            self._finish(self._queue.popleft(), None, DriverError(f"{self.settings.port}: session closed"))
        return self._submit(self._close_steps(), "close")

    def ask(self, request: msg.Request, now: float, timeout: float | None = None) -> int:
        """Send a query (31h, 32h, 3Ah, ...); done with its parsed reply."""
        self._now = max(self._now, now)
        timeout = self.timeouts.reply if timeout is None else timeout
        return self._submit(self._request(request, request.REPLY, timeout), "user")

    def poll_scan(self, now: float, timeout: float | None = None) -> int:
        """Ask for one scan (30h 01h; 30h 08h when interlaced); done with the Scan."""
        self._now = max(self._now, now)
        return self._submit(self._poll_steps(self.timeouts.reply if timeout is None else timeout),
                            "user")

    def reset_device(self, now: float) -> int:
        """Reset the device (10h) and re-apply the configuration; done with None."""
        self._now = max(self._now, now)
        return self._submit(self._reset_steps(), "user")

    # ------------------------------------------------------------- runner

    def _submit(self, steps: Steps, kind: str) -> int:
        self._handles += 1
        proc = _Procedure(steps, self._handles, kind)
        if kind == "user" and not self.is_open:
            self._finish(proc, None, PortLost(f"{self.settings.port} is not open"))
        elif kind == "user" and self.settings.reconnect and \
                (self._lost or (self._proc is not None and self._proc.kind == "recover")):
            self._finish(proc, None, DriverError(f"{self.settings.port}: not connected "
                                                 "(reconnecting)"))
        elif kind == "close":
            self._queue.appendleft(proc)
        else:
            self._queue.append(proc)
        self._advance()
        return proc.handle

    def _advance(self) -> None:
        while True:
            proc = self._proc
            if proc is None:
                self._check_stall()
                proc = self._next_procedure()
                if proc is None:
                    return
                self._proc = proc
                self._step(proc, None, None)
                continue
            if self._awaiting is not None:
                return
            error = self._interruption(proc)
            wait = self._wait
            if error is None and not (wait.ready is not None and wait.ready()) and \
                    not (wait.deadline is not None and self._now >= wait.deadline):
                return
            self._wait = None
            self._step(proc, self._now, error)

    def _interruption(self, proc: _Procedure) -> BaseException | None:
        """What to throw into the suspended sequence, if anything."""
        if self._abort and proc.kind != "close":
            self._abort = False
            return Aborted()
        if self._port_error is not None and self._port_open:
            return PortLost(self._port_error)
        if self._lost and self.settings.reconnect and proc.kind == "user":
            return PortLost(f"{self.settings.port} was lost")
        return None

    def _step(self, proc: _Procedure, value, error: BaseException | None) -> None:
        try:
            op = proc.steps.throw(error) if error is not None else proc.steps.send(value)
        except StopIteration as stop:
            self._proc = None
            self._finish(proc, stop.value, None)
            return
        except Exception as exc:  # noqa: BLE001 - a sequence's error is its outcome
            self._proc = None
            self._finish(proc, None, exc)
            return
        if isinstance(op, Action):
            self._awaiting = op
            self._outputs.append(op)
        else:
            self._wait = op

    def _finish(self, proc: _Procedure, value, error: BaseException | None) -> None:
        if proc.handle is not None:
            self._outputs.append(RequestDone(proc.handle, value, error))
        elif error is not None:
            log.debug("%s: %s ended: %s", self.settings.port, proc.kind, error)

    def _next_procedure(self) -> _Procedure | None:
        if self._lost and self.settings.reconnect and self.is_open and not self._closing \
                and not self._gave_up:
            return _Procedure(self._recover_steps(), None, "recover")
        return self._queue.popleft() if self._queue else None

    # ------------------------------------------------------ primitives

    def _sleep(self, seconds: float) -> Steps:
        yield _Until(self._now + seconds)

    def _write(self, payload: bytes, rate: int) -> Steps:
        """Write ``payload`` paced for ``rate``; the seconds it took."""
        try:
            took = yield Write(payload, rate)
        except (OSError, ValueError) as exc:
            raise PortLost(exc) from None
        return took

    def _set_host_baud(self, rate: int) -> Steps:
        try:
            yield SetBaud(rate)
        except (OSError, ValueError) as exc:
            if rate == 500000:
                raise PortError(f"{self.settings.port}: the serial adapter cannot do 500000 Bd "
                                f"({exc}); use an RS-422 adapter with an FTDI chip or a lower "
                                "--baud") from None
            raise PortLost(exc) from None

    def _teardown(self) -> Steps:
        self._running = False
        self._listener = None
        if self._port_open:
            yield ClosePort()

    # ------------------------------------------------------ open, close

    def _open_steps(self) -> Steps:
        try:
            yield from self._connect()
        except PortLost as exc:
            yield from self._teardown()
            raise PortError(f"{self.settings.port} failed while connecting: {exc}") from None
        except Exception:
            yield from self._teardown()
            raise
        self.is_open = True
        self._emit("connected", f"{self.settings.port}: {self.describe()}")

    def _close_steps(self) -> Steps:
        self._abort = False
        try:
            if self._running and self.settings.restore_on_close:
                yield from self._restore_defaults()
        except DriverError as exc:
            log.info("%s: could not return the device to its defaults: %s",
                     self.settings.port, exc)
        self._running = False
        yield from self._teardown()
        self.is_open = False

    def _connect(self) -> Steps:
        """Open the port, find the rate, configure, start delivering."""
        yield OpenPort(self._last_baud or self.settings.baud)
        rate = yield from self._detect_baud()
        self._last_baud = self.found_baud = rate
        self.decoder.reset()
        self._last_scan_end = None
        yield from self._configure(rate)
        self._running = True

    def _restore_defaults(self) -> Steps:
        # The device can miss a request while it scans, so each one is resent when not
        # ACKed within ack_wait; a device that went silent therefore holds close() up
        # for tries x ack_wait, not 2 x 9 s of mode-switch timeouts.
        ack = self.timeouts.ack_wait
        yield from self._switch_mode(msg.SwitchMode.on_request(), "stop streaming (20h 25h)",
                                     ack_wait=ack)
        if self.wire_baud != DEFAULT_BAUD:
            yield from self._switch_mode(msg.SwitchMode.baud(DEFAULT_BAUD),
                                         f"switch to {DEFAULT_BAUD} Bd", ack_wait=ack)
            yield from self._set_host_baud(DEFAULT_BAUD)
            self._last_baud = DEFAULT_BAUD

    # ---------------------------------------------------- rate detection

    def _detect_baud(self) -> Steps:
        """The rate the device answers at (the port open, nothing configured).

        Each rate, the last known / requested one first: flush, listen for a
        CRC-valid frame (a streaming device gives its rate away), then send a
        harmless 20h 25h; an ACK or NAK followed by a quiet line, or any valid
        frame, proves the rate (line noise at a wrong rate is never quiet). After
        the probe, nothing is sent before its A0h is back (or ``mode_switch`` has
        passed): so no later request takes it for its own. With nothing attached
        the four rates take 4 x (``detect_listen`` + ``detect_probe``), 1.24 s."""
        s = self.settings
        first = self._last_baud or s.baud
        order = [first] + [r for r in (s.baud, DEFAULT_BAUD, 38400, 19200, 500000) if r != first]
        order = list(dict.fromkeys(order))
        probe = msg.SwitchMode.on_request().to_telegram(s.address).encode()
        tried: list[int | str] = []
        try:
            for rate in order:
                tried.append(rate)
                try:
                    yield from self._set_host_baud(rate)
                except PortError:
                    if rate == 500000:  # the adapter cannot do it, so the device is not there
                        tried[-1] = "500000 (not possible on this adapter)"
                        continue
                    raise
                yield FlushInput()
                listener = self._listener = _Listener(TelegramDecoder(from_device=True,
                                                                      address=s.address))
                if (yield from self._listen(listener, self.timeouts.detect_listen, rate, False)):
                    return rate
                yield from self._write(probe, rate)
                listener.probed = True
                if (yield from self._listen(listener, self.timeouts.detect_probe, rate, True)):
                    if not listener.answered:
                        # An ACK and a quiet line proved the rate; let the probe's own A0h
                        # come before anything else is said. A request the device gets
                        # while it still switches is ignored, or (handled late) earns a
                        # second A0h, which a later 20h request would take for its own.
                        yield _Until(self._now + self.timeouts.mode_switch
                                     + in_flight_allowance(rate), lambda lst=listener: lst.answered)
                    return rate
        finally:
            self._listener = None
        rates = ", ".join(map(str, tried))
        raise NoDeviceError(f"no LMS2xx answers on {s.port} (tried {rates} Bd); is it powered, "
                            "connected to this port, and wired for RS-232/RS-422 as the port is?")

    def _listen(self, lst: _Listener, window: float, rate: int, accept_ack: bool) -> Steps:
        """Listen for ``window`` seconds: True on a valid frame, or (``accept_ack``)
        on an ACK/NAK that the line stays quiet after."""
        deadline = self._now + window
        quiet = max(0.02, 20 * BITS_PER_BYTE / rate)
        lst.accept_ack, lst.candidate_at, lst.last_rx = accept_ack, None, self._now
        while True:
            now = self._now
            if lst.telegram:
                return True
            # (Deadlines are compared as sums, the way they are waited for: a difference
            # can fall an ulp short of its sum and never come true.)
            quiet_at = None if lst.candidate_at is None else max(lst.candidate_at, lst.last_rx) + quiet
            if quiet_at is not None and now >= quiet_at:
                return True
            if now >= deadline:
                return quiet_at is not None and now >= lst.last_rx + quiet / 2
            wake = deadline if quiet_at is None else min(deadline, quiet_at)
            lst.changed = False
            yield _Until(wake, lambda: lst.changed)

    def _listen_feed(self, lst: _Listener, data: bytes, now: float, expire: bool) -> None:
        lst.changed = True
        if expire:
            events = lst.decoder.expire()
        else:
            lst.last_rx = now
            events = lst.decoder.feed(data)
        for ev in events:
            if isinstance(ev, Telegram):
                lst.telegram = True
                if lst.probed and ev.command in (_MODE_SWITCHED, _BAD_COMMAND):
                    lst.answered = True
            elif lst.accept_ack and isinstance(ev, Ack | Nak):
                lst.candidate_at, lst.discarded = now, lst.decoder.stats.bytes_discarded
        if lst.candidate_at is not None and lst.decoder.stats.bytes_discarded > lst.discarded:
            lst.candidate_at = None  # noise after it: the 06/15 was noise too

    # ------------------------------------------------------- configuring

    def _configure(self, rate: int) -> Steps:
        s, t = self.settings, self.timeouts
        yield from self._switch_mode(msg.SwitchMode.on_request(), "stop streaming (20h 25h)")
        if rate != s.baud:
            yield from self._switch_baud(s.baud)
        type_reply = yield from self._request(msg.RequestType(), 0xBA, t.reply)
        status = yield from self._request(msg.RequestStatus(), 0xB1, t.reply)
        current = (int(status.angle), int(status.resolution))
        if current != (s.variant.angle, s.variant.resolution):
            reply = yield from self._request(msg.SetVariant(s.variant.angle, s.variant.resolution),
                                             0xBB, t.reply)
            if not reply.ok:
                raise CommandRefused(f"{s.port}: the device refused variant {s.variant} "
                                     f"(it reports {reply.angle}/{reply.resolution / 100:g})")
        block = (yield from self._request(msg.ReadConfig(), 0xF4, t.reply)).config
        wanted = {"units": int(s.units), "realtime_indices": s.realtime_indices}
        if s.measuring_mode is not None:
            wanted["measuring_mode"] = int(s.measuring_mode)
        changes = {k: v for k, v in wanted.items() if _as_int(getattr(block, k)) != int(v)}
        if changes:
            log.info("%s: writing configuration (77h): %s", s.port, changes)
            yield from self._switch_mode(msg.SwitchMode.installation(), "installation mode (20h 00h)")
            written = yield from self._request(msg.WriteConfig(block.replace(**changes)), 0xF7,
                                               t.configure)
            if not written.ok:
                raise CommandRefused(f"{s.port}: the device refused the configuration {changes}")
            block = written.config if written.config is not None else block.replace(**changes)
            yield from self._switch_mode(msg.SwitchMode.on_request(),
                                         "leave installation mode (20h 25h)")
        self.model_text = type_reply.text.strip()
        self.config = DeviceConfig(
            variant=s.variant, units=Units(_as_int(block.units)),
            measuring_mode=MeasuringMode(_as_int(block.measuring_mode)), baud=s.baud,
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
        if s.streaming and s.interlaced:
            yield from self._switch_mode(msg.SwitchMode.interlaced(),
                                         "stream partial scans (20h 2Ah)")
        elif s.streaming:
            yield from self._switch_mode(*self._stream_request())
        self._stream_since = self._now

    def _stream_request(self) -> tuple[msg.SwitchMode, str]:
        """The 20h request that streams what was asked for, and what it does."""
        means, sub = self.settings.means, self.settings.subrange
        if sub and means > 1:
            return (msg.SwitchMode.mean_subrange(means, *sub),
                    f"stream the mean of {means} scans, values {sub[0]}..{sub[1]} (20h 28h)")
        if sub:
            return msg.SwitchMode.subrange(*sub), f"stream values {sub[0]}..{sub[1]} (20h 27h)"
        if means > 1:
            return msg.SwitchMode.mean(means), f"stream the mean of {means} scans (20h 26h)"
        return msg.SwitchMode.stream_all(), "stream all values (20h 24h)"

    def _switch_mode(self, request, what: str, tries: int | None = None,
                     ack_wait: float | None = None) -> Steps:
        reply = yield from self._request(request, _MODE_SWITCHED, self.timeouts.mode_switch,
                                         tries, ack_wait)
        if not reply.ok:
            raise CommandRefused(f"{self.settings.port}: the device refused to {what}")

    def _switch_baud(self, rate: int) -> Steps:
        """The device's way: ask at the old rate, the reply comes at the old rate,
        then the host follows and checks that the device answers."""
        # First make sure the host's UART can do the rate at all: once the device
        # has switched, a host that cannot follow has lost it.
        old = self.wire_baud
        yield from self._set_host_baud(rate)
        yield from self._set_host_baud(old)
        yield from self._switch_mode(msg.SwitchMode.baud(rate), f"switch to {rate} Bd")
        yield from self._set_host_baud(rate)
        self.decoder.reset()
        self._last_baud = rate
        yield from self._sleep(self.timeouts.baud_settle)
        yield from self._request(msg.RequestErrors(), 0xB2, self.timeouts.reply)

    def describe(self) -> str:
        """The configuration in words, for logs and events."""
        c, s = self.config, self.settings
        if c is None:
            return "not configured"
        mode = "streaming" if s.streaming else "polled"
        if s.interlaced:
            mode += " interlaced partial scans"
        if s.means > 1:
            mode += f", mean of {s.means} scans"
        if s.subrange:
            mode += f", values {s.subrange[0]}..{s.subrange[1]}"
        return (f"{c.model or 'LMS2xx'} {c.firmware} at {c.baud} Bd, variant {c.variant}, "
                f"{c.units}, mode {c.measuring_mode.value:#04x}, {mode}")

    # ---------------------------------------------------------- requests

    def _request(self, request, code: int, timeout: float, tries: int | None = None,
                 ack_wait: float | None = None) -> Steps:
        """Send ``request``; the parsed reply with response ``code``."""
        telegram, _ = yield from self._transact(request, frozenset((code,)), timeout, tries,
                                                ack_wait)
        try:
            return msg.parse_reply(telegram)
        except ProtocolError as exc:
            self.stats.protocol_errors += 1
            raise ProtocolError(f"{self.settings.port}: {exc}") from None

    def _transact(self, request, codes: frozenset[int], timeout: float, tries: int | None = None,
                  ack_wait: float | None = None) -> Steps:
        """Send ``request`` until a reply with one of ``codes`` arrives; (telegram, arrival).

        A NAK is answered by a resend after ``nak_wait``; a timeout by a resend
        up to ``tries`` attempts; a 92h "bad command" raises CommandRefused.
        With ``ack_wait``, an attempt that gets no ACK, NAK or reply within that
        time counts as timed out at once (the device missed it). Both waits are
        lengthened by :func:`in_flight_allowance`, so a device that sends the rest
        of a telegram before it answers is not taken for one that missed the request.
        """
        port, t = self.settings.port, self.timeouts
        self._outputs.append(RequestStarted(request, codes, timeout, tries, ack_wait))
        payload = request.to_telegram(self.settings.address).encode()
        name = type(request).__name__
        allowance = in_flight_allowance(self.wire_baud)
        timeout += allowance
        if ack_wait is not None:
            ack_wait += allowance
        attempts = naks = resends = 0
        while True:
            if not self._port_open:
                raise PortLost(f"{port} is not open")
            pending = self._pending = _Pending(codes | {_BAD_COMMAND})
            try:
                took = yield from self._write(payload, self.wire_baud)
                if self.wire_baud > 38400 and took > (len(payload) - 1) * BYTE_PACING + t.write_gap:
                    # Held up mid-telegram: the device may have dropped it (> 6 ms
                    # between bytes). An ACK, NAK or reply says it did not; silence
                    # for nak_wait (>= 30 ms, so its partial frame has expired) means
                    # resend now rather than after the full reply timeout.
                    self.stats.late_writes += 1
                    yield _Until(self._now + t.nak_wait, lambda p=pending: p.heard)
                    if not pending.heard and resends < t.nak_retries:
                        resends += 1
                        self.stats.resends += 1
                        log.debug("%s: %s write was held up; resending", port, name)
                        continue
                if ack_wait is not None:
                    yield _Until(self._now + ack_wait, lambda p=pending: p.heard)
                if ack_wait is None or pending.heard:
                    yield _Until(self._now + timeout, lambda p=pending: p.done)
            finally:
                self._pending = None
            reply = pending.reply
            if reply is not None:
                if reply.command == _BAD_COMMAND and _BAD_COMMAND not in codes:
                    raise CommandRefused(f"{port}: the device rejected {name} (92h)")
                return reply, pending.reply_time
            if pending.nak:
                naks += 1
                self.stats.naks += 1
                if naks > t.nak_retries:
                    raise DeviceTimeout(f"{port}: {name} NAKed {naks} times in a row")
                yield from self._sleep(t.nak_wait)
                continue
            attempts += 1
            self.stats.timeouts += 1
            if attempts >= (tries or t.tries):
                waited = f"{timeout:g} s" if ack_wait is None or pending.acked else \
                    f"{ack_wait:g} s without an ACK"
                raise DeviceTimeout(f"{port}: no reply to {name} after {attempts} tries "
                                    f"of {waited} at {self.wire_baud} Bd")
            log.debug("%s: %s timed out (try %d of %d)", port, name, attempts, t.tries)

    def _poll_steps(self, timeout: float) -> Steps:
        s = self.settings
        if s.streaming:
            raise DriverError(f"{s.port}: the session streams; scans arrive by themselves")
        try:
            request = msg.RequestScan(8 if s.interlaced else 1)
            telegram, t_end = yield from self._transact(request, frozenset((_MEASURED_VALUES,)),
                                                        timeout)
        except DeviceTimeout:
            # Polled, nobody else notices a device that went away: look for it again.
            if self._running and s.reconnect:
                self._signal_lost("stalled", f"{s.port}: no answer to a scan request")
            raise
        scan = self._make_scan(telegram, t_end)
        if scan is None:
            raise ProtocolError(f"{s.port}: measured values did not decode")
        return scan

    # ------------------------------------------------------------- reset

    def _reset_steps(self) -> Steps:
        port, t = self.settings.port, self.timeouts
        if not self._running:
            raise DriverError(f"{port}: not connected (reconnecting); cannot reset now")
        self._powered_on = False
        self._resetting = True
        self._running = False  # the old configuration's scans are no longer delivered
        try:
            try:
                yield from self._request(msg.Reset(), msg.Reset.REPLY, t.reset)
                yield from self._set_host_baud(DEFAULT_BAUD)
                self.decoder.reset()
                self._last_baud = DEFAULT_BAUD
                yield _Until(self._now + t.power_on, lambda: self._powered_on)
                if not self._powered_on:
                    self.stats.timeouts += 1
                    raise DeviceTimeout(f"{port}: no power-on message (90h) within "
                                        f"{t.power_on:g} s of the reset, listening at "
                                        f"{DEFAULT_BAUD} Bd")
            finally:
                self._resetting = False
            yield from self._configure(DEFAULT_BAUD)
        except (DriverError, OSError) as exc:
            if isinstance(exc, Aborted) or self._closing:
                raise DriverError(f"{port}: the session closed during the reset") from None
            self._signal_lost("reset_failed", f"{port}: reset failed: {exc}", exc)
            if isinstance(exc, DriverError) and not isinstance(exc, PortLost):
                raise
            raise PortError(f"{port} failed during the reset: {exc}") from None
        self.stats.resets += 1
        self._emit("reset", f"{port}: device reset; {self.describe()}")

    # ------------------------------------------------------ loss, recovery

    def _signal_lost(self, kind: str, message: str, error: BaseException | None = None) -> None:
        if self._lost:
            return
        self._running = False
        self._emit(kind, message, error)
        if not self.settings.reconnect and self.is_open:
            self.failure = DriverError(f"{message} (reconnect is off)")
        self._lost = True

    def _stall_limit(self) -> float:
        if self.timeouts.stall is not None:
            return self.timeouts.stall
        return max(1.5, 5 * self._sequencer.interval)

    def _stall_since(self) -> float:
        return max(self._sequencer.last or 0.0, self._stream_since)

    def _watching_stall(self) -> bool:
        s = self.settings
        return (self._proc is None and not self._queue and self._running and s.streaming
                and s.reconnect and self.is_open and not self._closing and not self._lost)

    def _check_stall(self) -> None:
        if self._watching_stall() and self._now >= self._stall_since() + self._stall_limit():
            since = self._now - self._stall_since()
            self._signal_lost("stalled", f"{self.settings.port}: no scan for {since:.1f} s")

    def _recover_steps(self) -> Steps:
        port, backoff = self.settings.port, self.settings.backoff
        self._running = False
        yield from self._teardown()
        attempt = 0
        while not self._closing:
            attempt += 1
            self.stats.reconnect_attempts += 1
            try:
                self._lost = False
                yield from self._connect()
            except Aborted:
                yield from self._teardown()
                return
            except (DriverError, OSError) as exc:
                yield from self._teardown()
                if backoff.attempts is not None and attempt >= backoff.attempts:
                    self.failure = DriverError(f"{port}: gave up reconnecting after "
                                               f"{attempt} attempts: {exc}")
                    self._gave_up = True
                    self._emit("gave_up", str(self.failure), exc, attempt)
                    return
                delay = backoff.delay(attempt)
                self._emit("reconnect_failed", f"{port}: reconnect attempt {attempt} failed "
                           f"({exc}); next in {delay:.2f} s", exc, attempt, delay)
                yield _Until(self._now + delay, lambda: self._closing)
                continue
            self._lost = False
            self.stats.reconnects += 1
            self._emit("reconnected", f"{port}: reconnected after {attempt} attempt(s): "
                       f"{self.describe()}", None, attempt)
            return

    def _emit(self, kind: str, message: str, error: BaseException | None = None,
              attempt: int = 0, delay: float = 0.0) -> None:
        level = logging.INFO if kind in ("connected", "reconnected") else logging.WARNING
        log.log(level, "%s", message)
        self._outputs.append(SessionEvent(kind, message, self._now + self.epoch_offset, error,
                                          attempt, delay))

    # ------------------------------------------------------ received data

    def _arrival_times(self, events: list, now: float) -> list[float]:
        """When each event's last byte arrived (the caller's clock); the read returned at ``now``."""
        byte_time = BITS_PER_BYTE / self.wire_baud
        times = wire_times([ev.end for ev in events], self.decoder.offset, now, byte_time)
        if self._running and self._pending is None:  # streaming: scans leave on a lattice
            scans = [i for i, ev in enumerate(events)
                     if isinstance(ev, Telegram) and ev.command in SCAN_REPLIES]
            refined = lattice_times([times[i] for i in scans], [events[i].end for i in scans],
                                    [len(events[i]) for i in scans], self._sequencer.interval)
            for i, t in zip(scans, refined, strict=True):
                times[i] = t
        return times

    def _dispatch(self, ev, t_end: float) -> None:
        pending = self._pending
        if isinstance(ev, Telegram):
            self.stats.telegrams += 1
            if pending is not None and pending.reply is None and ev.command in pending.codes:
                pending.reply, pending.reply_time = ev, t_end
                pending.heard = pending.done = True
            elif ev.command in SCAN_REPLIES:
                self._deliver(ev, t_end)
            elif ev.command == _POWER_ON:
                if self._resetting:
                    self._powered_on = True  # the reset's own 90h, not a power cycle
                elif self._running:
                    self._signal_lost("power_cycle", "the device powered up again (90h)")
            else:
                self.stats.unrelated += 1
        elif isinstance(ev, Ack):
            if pending is not None:
                pending.acked = pending.heard = True
        elif isinstance(ev, Nak) and pending is not None and pending.reply is None:
            # Honoured even after an ACK: the decoder's ACK/NAK are hints (a 06h or
            # 15h before a false STX inside a cut-off scan fakes one), and resending
            # an idempotent request costs 30 ms where a missed NAK costs a timeout.
            pending.nak = pending.heard = pending.done = True
        # CorruptTelegram: counted by the decoder, skipped

    def _deliver(self, telegram: Telegram, t_end: float) -> None:
        if not self._running or self.config is None:
            self.stats.unrelated += 1
            return
        scan = self._make_scan(telegram, t_end)
        if scan is not None:
            self._outputs.append(ScanReceived(scan))

    def _make_scan(self, telegram: Telegram, t_end: float) -> Scan | None:
        try:
            values = msg.parse_reply(telegram)
            start = telegram.end - len(telegram) if telegram.end is not None else None
            between = None if start is None or self._last_scan_end is None \
                else start - self._last_scan_end  # bytes discarded since the last scan
            self._last_scan_end = telegram.end
            lost_at_most = None if between is None or between < 0 \
                else -(-between // len(telegram))
            seq = self._sequencer.next(t_end, lost_at_most=lost_at_most)
            self.stats.missed = self._sequencer.skipped
            # The lattice point is the better estimate: it keeps most of a late reader's delay out.
            stamp = t_end - max(0.0, t_end - self._sequencer.expected) + self.epoch_offset
            scan = decode_scan(values, self.config, timestamp=stamp, sequence=seq)
        except (ProtocolError, ConfigError) as exc:
            self.stats.protocol_errors += 1
            log.debug("%s: measured values rejected: %s", self.settings.port, exc)
            return None
        self.stats.scans += 1
        return scan

    def _scan_period(self) -> float:
        s = self.settings
        variant = self.config.variant if self.config else s.variant
        return scan_period(variant.resolution, self._revolution, s.interlaced, s.means)

    def _nominal_interval(self) -> float:
        """Expected time between delivered complete scans, seconds."""
        s = self.settings
        variant = self.config.variant if self.config else s.variant
        size = scan_telegram_size(181 if s.interlaced else variant.n_values, s.subrange,
                                  s.means, s.realtime_indices)
        return delivery_interval(size, self._scan_period(), self.wire_baud)


def _as_int(value) -> int:
    return int(value.value if hasattr(value, "value") else value)


__all__ = ["SCAN_REPLIES", "Conversation"]
