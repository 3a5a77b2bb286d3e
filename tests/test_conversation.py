"""driver.conversation.Conversation against fixtures.device.Device on one fake clock.

No pty, no thread, no sleep: :class:`Wire` carries the conversation's actions out
on a simulated line (the host UART's rate, bytes in both directions, the device's
own timing) and steps one clock from deadline to deadline. Times asserted here are
that clock's, so a timeout is checked to expire exactly when it should. The pty
tests (test_session*.py) stay the integration layer over real pyserial.
"""

from __future__ import annotations

import numpy as np
import pytest

from driver import messages as msg
from driver.conversation import Conversation
from driver.errors import CommandRefused, DeviceTimeout, DriverError, NoDeviceError, PortError
from driver.events import (
    ClosePort,
    FlushInput,
    OpenPort,
    RequestDone,
    RequestStarted,
    ScanReceived,
    SessionEvent,
    SetBaud,
    Write,
)
from driver.settings import Backoff, SessionSettings, Timeouts
from driver.timing import BAUD_RATES, BYTE_PACING, in_flight_allowance
from fixtures.device import Device, DeviceSettings, Faults

#: Line quantum: the wire hands bytes over at most this often (a reader's read), seconds.
QUANTUM = 0.0005


class Wire:
    """A :class:`Conversation` and a :class:`Device` joined by a simulated serial line.

    ``device`` None: nothing is attached (the host's writes go nowhere). Everything
    the conversation outputs is kept: ``actions`` (time, action), ``requests`` (names
    of the requests started, in order), ``events``, ``scans``.
    """

    def __init__(self, settings: SessionSettings | None = None,
                 device: DeviceSettings | None = None, faults: Faults | None = None,
                 attached: bool = True, device_lag: float = 0.0) -> None:
        self.now = 0.0
        #: The device model handles host bytes this late (stamped with their arrival, as
        #: the emulator's loop does when a loaded machine holds it up).
        self.device_lag = device_lag
        self._in_flight: list[tuple[float, bytes, int]] = []
        self.device = Device(device or DeviceSettings(), faults, now=0.0) if attached else None
        self.conv = Conversation(settings or SessionSettings(port="wire"))
        self.host_baud = 9600
        self.port_open = False
        self.unplugged = False
        self.hold_next: tuple[type, float] | None = None  # (request class, gap after byte 3)
        self.actions: list[tuple[float, object]] = []
        self.requests: list[str] = []
        self.events: list[SessionEvent] = []
        self.scans = []
        self.device_baud_at_set: list[tuple[int, int]] = []  # (host's new rate, device's rate)
        self.last_scan_read = None  # when the read that completed the last scan returned
        self.results: dict[int, RequestDone] = {}
        if self.device is not None:  # let it boot (its 90h goes to nobody)
            self.run(until=self.device.settings.boot_delay + 0.01)

    # -- the line ------------------------------------------------------------------

    def _carry_out(self) -> None:
        conv = self.conv
        while (out := conv.next_output()) is not None:
            error, took = None, 0.0
            if isinstance(out, Write):
                self.actions.append((self.now, out))
                took = self._send(out)
            elif isinstance(out, SetBaud | FlushInput | OpenPort | ClosePort):
                self.actions.append((self.now, out))
                if isinstance(out, SetBaud):
                    self.host_baud = out.rate
                    if self.device is not None:
                        self.device_baud_at_set.append((out.rate, self.device.baud))
                elif isinstance(out, FlushInput) and self.device is not None:
                    self.device.transmit(self.now, self.host_baud)
                elif isinstance(out, OpenPort):
                    if self.unplugged:
                        error = PortError("serial port wire does not exist")
                    else:
                        self.port_open, self.host_baud = True, out.rate
                elif isinstance(out, ClosePort):
                    self.port_open = False
            elif isinstance(out, ScanReceived):
                self.scans.append(out.scan)
                self.last_scan_read = self.now
                continue
            elif isinstance(out, SessionEvent):
                self.events.append(out)
                continue
            elif isinstance(out, RequestDone):
                self.results[out.handle] = out
                continue
            elif isinstance(out, RequestStarted):
                self.requests.append(type(out.request).__name__)
                continue
            conv.action_done(out, self.now, error, took)

    def _send(self, write: Write) -> float:
        """The device receives the bytes as they arrive; returns how long the write took."""
        if self.device is None or not self.port_open or self.unplugged:
            return 0.0
        if self.device_lag:
            self._in_flight.append((self.now, write.data, self.host_baud))
            return 0.0
        hold = self.hold_next
        if hold is not None and write.data == hold[0]().encode():
            # The writing thread was descheduled after 3 bytes for hold[1] seconds.
            self.hold_next = None
            self.device.receive(write.data[:3], self.now, self.host_baud)
            self.device.receive(write.data[3:], self.now + hold[1], self.host_baud)
            return hold[1]
        self.device.receive(write.data, self.now, self.host_baud)
        return len(write.data) * write.byte_gap

    def step(self, until: float) -> None:
        self._carry_out()
        times = [until]
        deadline = self.conv.next_deadline()
        if deadline is not None:
            times.append(deadline)
        if self.device is not None and (d := self.device.next_deadline()) is not None:
            times.append(max(d, self.now + QUANTUM))
        times += [t + self.device_lag for t, _, _ in self._in_flight]
        self.now = max(min(times), self.now + 1e-9)
        data = b"" if self.device is None else self.device.transmit(self.now, self.host_baud)
        while self._in_flight and self._in_flight[0][0] + self.device_lag <= self.now:
            t, sent, rate = self._in_flight.pop(0)
            self.device.receive(sent, t, rate)
        if self.port_open and not self.unplugged:
            self.conv.receive_data(data, self.now)  # a read: the bytes, or nothing
        self.conv.tick(self.now)
        self._carry_out()

    def run(self, until: float | None = None, condition=None, limit: float = 60.0) -> bool:
        """Step until ``condition()`` holds (True) or the clock reaches ``until``."""
        end = self.now + limit if until is None else until
        while True:
            self._carry_out()
            if condition is not None and condition():
                return True
            if self.now >= end:
                return False
            self.step(end)

    def call(self, intend, limit: float = 60.0):
        """Hand an intention over and run until it is done; its value (or its error raised)."""
        handle = intend(self.now)
        assert self.run(condition=lambda: handle in self.results, limit=limit), "never done"
        done = self.results.pop(handle)
        if done.error is not None:
            raise done.error
        return done.value

    def open(self) -> Wire:
        self.call(self.conv.open)
        return self

    def close(self) -> None:
        self.call(self.conv.close)

    def drain_actions(self) -> list[tuple[float, object]]:
        """Carry out what the conversation asks now; the actions it asked for."""
        n = len(self.actions)
        self._carry_out()
        return self.actions[n:]

    # -- what happened -------------------------------------------------------------

    def writes(self, request_type=None, since: float = -1.0) -> list[tuple[float, Write]]:
        out = [(t, a) for t, a in self.actions if isinstance(a, Write) and t >= since]
        if request_type is not None:
            out = [(t, a) for t, a in out if a.data == request_type().encode()]
        return out

    def kinds(self) -> list[str]:
        return [e.kind for e in self.events]

    def wait_scans(self, n: int, limit: float = 20.0) -> list:
        start = len(self.scans)
        assert self.run(condition=lambda: len(self.scans) >= start + n, limit=limit)
        return self.scans[start:]

    def unplug(self) -> None:
        self.unplugged = True
        self.conv.port_failed(OSError("device reports readiness to read but returned no data"),
                              self.now)


def settings(**kw) -> SessionSettings:
    return SessionSettings(**{"port": "wire", **kw})


def from_history(device: Device, scan):
    """The history entry the scan's ranges came from (they are all different: noise)."""
    for entry in device.history:
        if len(entry.ranges) == len(scan.ranges) and \
                np.array_equal(entry.ranges, scan.ranges, equal_nan=True):
            return entry
    return None


def assert_scans_are_the_devices(wire: Wire, scans, tolerance: float = 0.002) -> None:
    """Every scan is one the device sent, stamped when its last byte left (within a
    line quantum or so), and numbered without gaps."""
    for scan in scans:
        entry = from_history(wire.device, scan)
        assert entry is not None and entry.intact
        assert scan.timestamp == pytest.approx(entry.t_end, abs=tolerance)
    assert np.all(np.diff([s.sequence for s in scans]) == 1)


# --------------------------------------------------------------- rates

@pytest.mark.parametrize("initial", BAUD_RATES)
def test_connects_at_each_starting_rate_and_says_which_it_found(initial):
    wire = Wire(settings(baud=38400), DeviceSettings(initial_baud=initial)).open()
    assert wire.conv.found_baud == initial
    assert wire.conv.connected and wire.kinds() == ["connected"]
    assert wire.device.baud == 38400 and wire.conv.config.baud == 38400
    assert_scans_are_the_devices(wire, wire.wait_scans(3))
    # It listened first at the rate it was asked for, then probed; rates tried in order.
    rates = [a.rate for _, a in wire.actions if isinstance(a, SetBaud)]
    order = [38400, 9600, 19200, 500000]
    assert rates[:order.index(initial) + 1] == order[:order.index(initial) + 1]


@pytest.mark.parametrize("baud", BAUD_RATES)
def test_switches_the_device_to_the_rate_asked_for_the_devices_way(baud):
    wire = Wire(settings(baud=baud), DeviceSettings(initial_baud=9600)).open()
    assert wire.device.baud == baud
    if baud != 9600:
        # Asked at the old rate, answered at the old rate; only then does the host follow,
        # and after baud_settle it checks the device answers at the new one (32h).
        t_ask, switch = wire.writes(lambda: msg.SwitchMode.baud(baud))[0]
        assert switch.rate == 9600
        follow = [(t, a) for t, a in wire.actions if isinstance(a, SetBaud) and t > t_ask]
        assert follow[0][1].rate == baud
        t_check, check = wire.writes(msg.RequestErrors)[0]
        assert check.rate == baud
        assert t_check - follow[0][0] == pytest.approx(Timeouts().baud_settle, abs=1e-6)
    assert_scans_are_the_devices(wire, wire.wait_scans(2))


@pytest.mark.parametrize("mode_switch_delay, lag", [(0.001, 0), (0.05, 0), (0.5, 0),
                                                    (0.05, 0.04), (0.05, 0.1)])
def test_the_probes_own_reply_is_never_taken_for_a_later_requests(mode_switch_delay, lag):
    # An ACK and a quiet line prove the rate before a slow device's A0 to the probe is
    # out. A request sent then reaches a device still switching (ignored) or, handled
    # late, one that has switched: a second A0 follows, and each later 20h request
    # would take the previous one's A0 for its own: the baud switch would have the
    # host follow a device that was never asked (the device ignores it while busy).
    wire = Wire(settings(baud=500000), DeviceSettings(initial_baud=9600,
                                                      mode_switch_delay=mode_switch_delay),
                device_lag=lag).open()
    assert wire.conv.counters().unrelated == 0
    follow = [(host, dev) for host, dev in wire.device_baud_at_set if host == 500000][-1]
    assert follow == (500000, 500000)  # the host followed a device that had switched
    assert wire.device.baud == 500000
    assert_scans_are_the_devices(wire, wire.wait_scans(2))


def test_nothing_attached_fails_after_every_rate_in_exactly_its_windows():
    wire = Wire(settings(baud=38400), attached=False)
    t0 = wire.now
    with pytest.raises(NoDeviceError) as err:
        wire.open()
    t = Timeouts()
    assert wire.now - t0 == pytest.approx(4 * (t.detect_listen + t.detect_probe), abs=1e-6)
    for rate in BAUD_RATES:
        assert str(rate) in str(err.value)
    assert "wire" in str(err.value)
    assert not wire.port_open and not wire.conv.is_open
    assert isinstance(wire.actions[-1][1], ClosePort)


def test_a_port_that_cannot_be_opened_is_a_port_error():
    wire = Wire(settings())
    wire.unplugged = True
    with pytest.raises(PortError, match="does not exist"):
        wire.open()


# ------------------------------------------------------------- configuring

def test_configuration_sequence_and_no_eeprom_write_when_nothing_differs():
    wire = Wire(settings(baud=9600), DeviceSettings(initial_baud=9600)).open()
    assert wire.requests == ["SwitchMode", "RequestType", "RequestStatus", "ReadConfig",
                             "SwitchMode"]
    assert wire.conv.model_text == "LMS200;301063;V02.10"


def test_a_changed_unit_is_written_once_in_installation_mode():
    wire = Wire(settings(baud=9600, units="cm", variant="100/1"),
                DeviceSettings(initial_baud=9600)).open()
    assert wire.requests == ["SwitchMode", "RequestType", "RequestStatus", "SetVariant",
                             "ReadConfig", "SwitchMode", "WriteConfig", "SwitchMode", "SwitchMode"]
    assert wire.device.units == wire.conv.config.units
    assert str(wire.conv.config.variant) == "100/1"


# ---------------------------------------------------------- ACK, NAK, timeouts

def test_naks_are_answered_by_resending_after_30_ms():
    wire = Wire(settings(baud=38400), DeviceSettings(initial_baud=38400)).open()
    wire.device.set_faults(Faults(nak_storm=3))
    since = wire.now
    status = wire.call(lambda now: wire.conv.ask(msg.RequestStatus(), now))
    assert status.baud == 38400
    stats = wire.conv.counters()
    assert stats.naks == 3 and stats.timeouts == 0
    times = [t for t, _ in wire.writes(msg.RequestStatus, since)]
    assert len(times) == 4
    assert min(np.diff(times)) >= Timeouts().nak_wait


def test_a_missed_request_times_out_exactly_at_reply_plus_in_flight_allowance():
    wire = Wire(settings(baud=38400, streaming=False), DeviceSettings(initial_baud=38400)).open()
    wire.device.set_faults(Faults(missed_requests=10))
    since = wire.now
    with pytest.raises(DeviceTimeout, match="no reply to RequestStatus after 3 tries"):
        wire.call(lambda now: wire.conv.ask(msg.RequestStatus(), now))
    per_try = Timeouts().reply + in_flight_allowance(38400)
    times = [t for t, _ in wire.writes(msg.RequestStatus, since)]
    assert np.diff(times) == pytest.approx([per_try, per_try], abs=1e-6)
    assert wire.now - times[0] == pytest.approx(3 * per_try, abs=1e-6)
    assert wire.conv.counters().timeouts == 3


def test_a_92h_answer_is_a_refusal_not_a_retry():
    wire = Wire(settings(baud=9600, streaming=False), DeviceSettings(initial_baud=9600)).open()
    wrong_size = msg.SwitchMode(0x26, b"")  # mean values without their count
    with pytest.raises(CommandRefused, match="92h"):
        wire.call(lambda now: wire.conv.ask(wrong_size, now))
    assert len(wire.writes(lambda: wrong_size)) == 1
    assert wire.conv.counters().timeouts == 0


def test_a_request_held_up_mid_write_at_500k_is_resent_after_nak_wait():
    wire = Wire(settings(baud=500000), DeviceSettings(initial_baud=500000)).open()
    wire.wait_scans(1)
    dropped = wire.device.stats.dropped_requests
    wire.hold_next = (msg.RequestStatus, 0.012)  # > the device's 6 ms between bytes
    since = wire.now
    assert wire.call(lambda now: wire.conv.ask(msg.RequestStatus(), now)).baud == 500000
    assert wire.device.stats.dropped_requests == dropped + 1
    stats = wire.conv.counters()
    assert stats.late_writes == 1 and stats.resends == 1 and stats.timeouts == 0
    (t1, _), (t2, _) = wire.writes(msg.RequestStatus, since)
    assert t2 - t1 == pytest.approx(Timeouts().nak_wait, abs=1e-6)


def test_writes_are_paced_at_500k_and_back_to_back_below():
    wire = Wire(settings(baud=500000), DeviceSettings(initial_baud=9600)).open()
    gaps = {a.rate: a.byte_gap for _, a in wire.writes()}
    assert gaps[500000] == BYTE_PACING
    assert gaps[9600] == 0.0


# ------------------------------------------------------------- received data

def test_a_corrupt_telegram_is_counted_and_skipped():
    wire = Wire(settings(baud=38400), DeviceSettings(initial_baud=38400)).open()
    wire.wait_scans(1)
    config = wire.conv.config
    good = msg.MeasuredValues(values=np.full(361, 1000, dtype=np.uint16), units=config.units)
    frame = bytearray(good.to_telegram().encode())
    frame[100] ^= 0x01  # one flipped bit: the CRC fails
    before, scans = wire.conv.counters(), len(wire.scans)
    # Between two device scans, as if they had come on the line.
    wire.run(condition=lambda: wire.device.line_idle)
    wire.conv.receive_data(bytes(frame), wire.now)
    wire.conv.receive_data(good.to_telegram().encode(), wire.now)
    wire.step(wire.now)
    after = wire.conv.counters()
    assert after.crc_errors == before.crc_errors + 1
    assert len(wire.scans) == scans + 1
    assert np.allclose(wire.scans[-1].ranges, 1.0)
    assert wire.conv.connected
    wire.wait_scans(2)  # and streaming goes on


def test_a_partial_frame_is_abandoned_by_an_empty_read_after_the_idle_time():
    wire = Wire(settings(baud=9600, streaming=False), DeviceSettings(initial_baud=9600)).open()
    conv, idle = wire.conv, Timeouts().idle
    start = wire.now
    conv.receive_data(b"\x02\x80\x10", start)
    resyncs = conv.counters().resyncs
    conv.tick(start + 1.0)  # time alone: a reader held up finds the rest waiting
    assert conv.decoder.pending
    conv.receive_data(b"", start + idle - 1e-4)
    assert conv.decoder.pending
    conv.receive_data(b"", start + idle)  # a read that found the line idle long enough
    assert not conv.decoder.pending
    assert conv.counters().resyncs == resyncs + 1


# ------------------------------------------------------------- streaming

@pytest.mark.parametrize("request_in_flight", ["cut", "finish"])
@pytest.mark.parametrize("baud", [9600, 38400])
def test_requests_while_a_telegram_is_in_flight_succeed_whether_cut_or_finished(
        request_in_flight, baud):
    wire = Wire(settings(baud=baud), DeviceSettings(initial_baud=baud,
                                                    request_in_flight=request_in_flight)).open()
    for _ in range(2):
        wire.wait_scans(1)
        assert wire.run(condition=lambda: not wire.device.line_idle)  # a scan is on the line
        assert wire.call(lambda now: wire.conv.ask(msg.RequestStatus(), now)).operating_mode == 0x24
    wire.wait_scans(1)
    assert wire.run(condition=lambda: not wire.device.line_idle)
    wire.close()
    assert wire.conv.counters().timeouts == 0
    assert wire.device.mode == 0x25 and wire.device.baud == 9600
    truncated = [s for s in wire.device.history if "truncated" in s.faults]
    assert bool(truncated) == (request_in_flight == "cut")


def test_close_stops_streaming_and_returns_the_device_to_9600():
    wire = Wire(settings(baud=500000), DeviceSettings(initial_baud=9600)).open()
    wire.wait_scans(2)
    since = wire.now
    wire.close()
    assert wire.device.mode == 0x25 and wire.device.baud == 9600
    assert [type(a).__name__ for t, a in wire.actions if t >= since] == \
        ["Write", "Write", "SetBaud", "ClosePort"]
    assert not wire.conv.is_open


def test_streamed_scans_are_the_devices_with_their_time_and_sequence():
    wire = Wire(settings(baud=500000, variant="180/1"),
                DeviceSettings(initial_baud=500000, variant=(180, 100))).open()
    scans = wire.wait_scans(20)
    assert_scans_are_the_devices(wire, scans)
    assert wire.conv.counters().missed == 0


def test_at_38400_the_device_skips_scans_and_the_sequence_says_so():
    wire = Wire(settings(baud=38400), DeviceSettings(initial_baud=38400)).open()
    scans = wire.wait_scans(8)
    # A telegram every 213 ms (16 revolutions, 8 scan slots): the sequencer learns that
    # spacing, so consecutive delivered scans still differ by 1 and nothing counts as lost.
    assert np.median(np.diff([s.timestamp for s in scans])) == pytest.approx(0.2131, abs=0.002)
    assert all(np.diff([s.sequence for s in scans]) == 1)
    assert wire.conv.counters().missed == 0


@pytest.mark.parametrize("options, n, first, means", [
    (dict(means=4), 361, 0, 4),
    (dict(subrange=(161, 201)), 41, 160, 1),
    (dict(means=3, subrange=(1, 50)), 50, 0, 3),
])
def test_mean_and_subrange_modes(options, n, first, means):
    wire = Wire(settings(baud=500000, **options), DeviceSettings(initial_baud=500000)).open()
    scans = wire.wait_scans(3)
    assert all(len(s.ranges) == n and s.first == first and s.means == means for s in scans)
    for scan in scans:
        entry = from_history(wire.device, scan)
        assert entry is not None
        assert scan.timestamp == pytest.approx(entry.t_end, abs=0.002)


def test_polled_scans_and_interlaced_polling():
    wire = Wire(settings(baud=38400, streaming=False), DeviceSettings(initial_baud=38400)).open()
    scan = wire.call(lambda now: wire.conv.poll_scan(now))
    assert from_history(wire.device, scan) is not None
    assert wire.scans == []  # polled: nothing streams
    with pytest.raises(DriverError, match="streams"):
        streaming = Wire(settings(baud=38400), DeviceSettings(initial_baud=38400)).open()
        streaming.call(lambda now: streaming.conv.poll_scan(now))


# -------------------------------------------------------- loss and recovery

def test_a_power_cycle_is_seen_by_its_90h_and_the_configuration_reapplied():
    wire = Wire(settings(baud=9600), DeviceSettings(initial_baud=9600)).open()
    before = wire.wait_scans(2)
    wire.device.power_cycle(wire.now)
    assert wire.run(condition=lambda: "reconnected" in wire.kinds(), limit=10)
    assert wire.kinds() == ["connected", "power_cycle", "reconnected"]
    after = wire.wait_scans(2)
    assert after[0].sequence > before[-1].sequence + 1  # the gap shows
    assert wire.conv.counters().reconnects == 1


def test_a_silent_stream_is_a_stall_after_exactly_the_stall_limit():
    wire = Wire(settings(baud=500000), DeviceSettings(initial_baud=500000)).open()
    wire.wait_scans(3)
    # Power-cycled at 500 kBd the device restarts at 9600: its 90h is noise here.
    wire.device.power_cycle(wire.now, boot_delay=0.0)
    last = wire.last_scan_read
    assert wire.run(condition=lambda: "stalled" in wire.kinds(), limit=5)
    stalled = next(e for e in wire.events if e.kind == "stalled")
    # max(1.5 s, 5 scan intervals) after the last scan's last byte (it ended its read)
    assert stalled.time - last == pytest.approx(1.5, abs=1e-6)
    assert wire.run(condition=lambda: "reconnected" in wire.kinds(), limit=10)
    assert wire.device.baud == 500000
    wire.wait_scans(2)


def test_an_unplugged_port_is_retried_with_backoff_until_it_is_back():
    wire = Wire(settings(baud=38400, backoff=Backoff(initial=0.1, maximum=0.4)),
                DeviceSettings(initial_baud=38400)).open()
    wire.wait_scans(1)
    wire.unplug()
    assert wire.run(condition=lambda: wire.kinds().count("reconnect_failed") >= 4, limit=5)
    failed = [e for e in wire.events if e.kind == "reconnect_failed"]
    assert [e.delay for e in failed[:4]] == [0.1, 0.2, 0.4, 0.4]
    assert [e.attempt for e in failed[:4]] == [1, 2, 3, 4]
    assert np.diff([e.time for e in failed[:4]]) == pytest.approx([0.1, 0.2, 0.4], abs=1e-6)
    assert not wire.conv.connected
    wire.unplugged = False
    assert wire.run(condition=lambda: "reconnected" in wire.kinds(), limit=5)
    assert wire.kinds()[:2] == ["connected", "disconnected"]
    wire.wait_scans(2)


def test_giving_up_after_the_last_attempt_sets_the_failure():
    wire = Wire(settings(baud=38400, backoff=Backoff(attempts=2)),
                DeviceSettings(initial_baud=38400)).open()
    wire.unplug()
    assert wire.run(condition=lambda: "gave_up" in wire.kinds(), limit=5)
    assert "gave up reconnecting after 2 attempts" in str(wire.conv.failure)
    wire.unplugged = False
    wire.run(until=wire.now + 3)
    assert "reconnected" not in wire.kinds()  # once given up, it stays given up


def test_without_reconnect_a_loss_is_the_failure_and_nothing_is_retried():
    wire = Wire(settings(baud=38400, reconnect=False), DeviceSettings(initial_baud=38400)).open()
    wire.unplug()
    wire.run(until=wire.now + 2)
    assert "reconnect is off" in str(wire.conv.failure)
    assert not any(isinstance(a, OpenPort) for t, a in wire.actions[1:])
    wire.close()
    assert not wire.port_open


def test_a_request_during_a_reconnect_fails_at_once():
    wire = Wire(settings(baud=38400), DeviceSettings(initial_baud=38400)).open()
    wire.unplug()
    wire.step(wire.now)
    with pytest.raises(DriverError, match="reconnecting"):
        wire.call(lambda now: wire.conv.ask(msg.RequestStatus(), now))


def test_close_while_reconnecting_ends_the_attempts():
    wire = Wire(settings(baud=38400), DeviceSettings(initial_baud=38400)).open()
    wire.unplug()
    assert wire.run(condition=lambda: "reconnect_failed" in wire.kinds(), limit=5)
    wire.close()
    n = len(wire.actions)
    wire.run(until=wire.now + 5)
    assert len(wire.actions) == n and not wire.port_open


# ------------------------------------------------------------------ reset

def test_reset_reapplies_the_configuration_without_a_reconnect():
    wire = Wire(settings(baud=500000, variant="100/1"), DeviceSettings(initial_baud=9600)).open()
    wire.wait_scans(2)
    wire.requests.clear()
    wire.call(wire.conv.reset_device)
    assert wire.requests[0] == "Reset" and "SetVariant" in wire.requests
    assert wire.kinds() == ["connected", "reset"]
    assert wire.device.baud == 500000 and str(wire.conv.config.variant) == "100/1"
    stats = wire.conv.counters()
    assert stats.resets == 1 and stats.reconnects == 0
    wire.wait_scans(2)


def test_reset_without_a_power_on_message_times_out_at_power_on_and_reconnects():
    wire = Wire(settings(baud=9600, timeouts=Timeouts(power_on=2.0)),
                DeviceSettings(initial_baud=9600, boot_delay=5.0)).open()
    wire.wait_scans(1)
    t0 = wire.now
    with pytest.raises(DeviceTimeout, match="no power-on message"):
        wire.call(wire.conv.reset_device)
    reset_ack = next(t for t, a in wire.actions if isinstance(a, SetBaud) and t > t0)
    assert wire.now - reset_ack == pytest.approx(2.0, abs=1e-6)
    assert "reset_failed" in wire.kinds()
    assert wire.run(condition=lambda: "reconnected" in wire.kinds(), limit=20)


def test_interlaced_streaming_delivers_each_partial_with_one_number_per_revolution():
    wire = Wire(settings(baud=500000, interlaced=True, variant="180/0.5"),
                DeviceSettings(initial_baud=500000)).open()
    assert wire.writes(msg.SwitchMode.interlaced)
    scans = wire.wait_scans(6)
    assert {s.partial for s in scans} == {0, 2}
    assert all(len(s.ranges) == (181 if s.partial == 0 else 180) for s in scans)
    assert all(s.angles[0] == pytest.approx(np.deg2rad(0.25 * s.partial)) for s in scans)
    assert np.all(np.diff([s.sequence for s in scans]) == 1)
    assert np.median(np.diff([s.timestamp for s in scans])) == pytest.approx(1 / 75, rel=0.01)
    for scan in scans:
        assert from_history(wire.device, scan).partial == scan.partial


# ------------------------------------------------------- scripted device bytes

def test_scripted_bytes_answer_a_query_and_a_reply_nobody_waits_for_is_unrelated():
    wire = Wire(settings(baud=9600, streaming=False), DeviceSettings(initial_baud=9600)).open()
    wire.device = None  # from here on the test is the device
    conv, t0 = wire.conv, wire.now
    handle = conv.ask(msg.RequestErrors(), t0)
    (_, write), = [a for a in wire.drain_actions()]
    assert write.data == msg.RequestErrors().encode() and write.byte_gap == 0.0
    conv.receive_data(b"\x06", t0 + 0.002)  # ACK
    reply = msg.ErrorsReply(((0x03, 0x07), (0x81, 0x02))).to_telegram().encode()
    conv.receive_data(reply, t0 + 0.010)
    wire.step(t0 + 0.010)
    done = wire.results.pop(handle)
    assert done.error is None and done.value.current == ((0x03, 0x07),)
    unrelated = conv.counters().unrelated
    conv.receive_data(reply, t0 + 0.5)  # a reply no request waits for
    assert conv.counters().unrelated == unrelated + 1


def test_scripted_bytes_a_nak_then_the_reply_to_the_resend():
    wire = Wire(settings(baud=9600, streaming=False), DeviceSettings(initial_baud=9600)).open()
    wire.device = None
    conv, t0 = wire.conv, wire.now
    handle = conv.ask(msg.RequestType(), t0)
    assert len(wire.drain_actions()) == 1
    conv.receive_data(b"\x15", t0 + 0.002)  # NAK
    assert conv.next_deadline() == pytest.approx(t0 + 0.002 + Timeouts().nak_wait)
    conv.tick(t0 + 0.002 + Timeouts().nak_wait - 1e-4)
    assert wire.drain_actions() == []  # not before the 30 ms
    conv.tick(t0 + 0.002 + Timeouts().nak_wait)
    (t, resend), = wire.drain_actions()
    assert resend.data == msg.RequestType().encode()
    conv.receive_data(b"\x06" + msg.TypeReply("LMS291;S05063;V02.10 ").to_telegram().encode(),
                      t0 + 0.05)
    wire.step(t0 + 0.05)
    assert wire.results.pop(handle).value.text.strip() == "LMS291;S05063;V02.10"
    assert conv.counters().naks == 1


# ------------------------------------------------------------ timing, pure

@pytest.mark.parametrize("baud, variant, options, interval", [
    (38400, (180, 50), {}, 16 / 75),        # 732 bytes, 190.6 ms: every 8th scan (213.3 ms)
    (500000, (180, 50), {}, 2 / 75),        # every scan
    (9600, (180, 100), {}, 30 / 75),        # 372 bytes, 387.5 ms: every 30th
    (38400, (180, 50), dict(subrange=(161, 201)), 2 / 75),  # 96 bytes fit one scan
    (38400, (180, 50), dict(means=4), 16 / 75),  # 733 bytes: every 2nd mean of 8 revolutions
])
def test_delivery_interval_is_the_wire_time_rounded_up_to_whole_scans(baud, variant, options,
                                                                      interval):
    from driver.timing import REVOLUTION, delivery_interval, scan_period, scan_telegram_size

    n = {50: 361, 100: 181}[variant[1]]
    period = scan_period(variant[1], REVOLUTION, means=options.get("means", 1))
    size = scan_telegram_size(n, options.get("subrange"), options.get("means", 1))
    assert delivery_interval(size, period, baud) == pytest.approx(interval)
