"""The emulator through a real pty, with plain pyserial and driver.framing (not the driver session)."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import serial

from driver import messages as m
from driver.framing import Ack, Nak, Telegram, TelegramDecoder
from fixtures.emulator import DeviceSettings, Emulator, Faults
from tests._helpers import REPO, cli

FAST = dict(boot_delay=0.0, mode_switch_delay=0.01)

pytestmark = pytest.mark.timeout(30)


def H(text: str) -> bytes:
    return bytes.fromhex(text)


class Reader:
    """Reads a pyserial port into a decoder, keeping arrival times."""

    def __init__(self, port: serial.Serial) -> None:
        self.port = port
        self.dec = TelegramDecoder()
        self.events: list = []
        self.raw = bytearray()
        self.arrivals: list[tuple[float, object]] = []
        self.max_gap_in_frame = 0.0
        self._last_data = None

    def read_for(self, seconds: float, until=None) -> list:
        """Read for ``seconds`` or until ``until(new_events)``; the new events."""
        new: list = []
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            data = self.port.read(max(1, self.port.in_waiting))
            now = time.monotonic()
            if data:
                if self._last_data is not None and self.dec.pending:
                    self.max_gap_in_frame = max(self.max_gap_in_frame, now - self._last_data)
                self._last_data = now
                self.raw += data
                events = self.dec.feed(data)
                self.arrivals += [(now, e) for e in events]
                new += events
                if until is not None and until(new):
                    break
        self.events += new
        return new

    def ask(self, request, code: int, seconds: float = 2.0) -> list:
        """Send ``request``; events up to the reply telegram ``code``."""
        self.port.write(request.encode() if isinstance(request, m.Request) else request)
        return self.read_for(seconds, lambda ev: any(isinstance(e, Telegram) and e.command == code
                                                     for e in ev))


def telegrams(events, code=None):
    return [e for e in events if isinstance(e, Telegram) and (code is None or e.command == code)]


@pytest.fixture
def emu():
    with Emulator(DeviceSettings(initial_baud=38400, **FAST)) as e:
        yield e


@pytest.fixture
def port(emu):
    p = serial.Serial(emu.path, 38400, timeout=0.02)
    # The device has sent its 90h (at 38400: the start rate); start with a clean line.
    assert emu.wait_for(lambda e: not e.booting and e.line_idle, 2.0)
    p.reset_input_buffer()
    yield p
    p.close()


# -------------------------------------------------------------------- basics

def test_power_up_sends_90h_at_9600():
    with Emulator(DeviceSettings(boot_delay=0.3)) as emu, \
            serial.Serial(emu.path, 9600, timeout=0.02) as p:
        r = Reader(p)
        events = r.read_for(3.0, lambda ev: telegrams(ev, 0x90))
        (power_on,) = telegrams(events, 0x90)
        assert m.parse_reply(power_on) == m.PowerOn("LMS200;301063;V02.10 ")
        assert r.raw.startswith(H("02 80 17 00 90"))
        assert emu.baud == 9600 and emu.mode == 0x25


def test_status_request_gets_ack_then_b1(emu, port):
    r = Reader(port)
    events = r.ask(m.RequestStatus(), 0xB1)
    assert isinstance(events[0], Ack)
    assert r.raw[:6] == H("06 02 80 9A 00 B1") and len(r.raw) == 161
    status = m.parse_reply(telegrams(events, 0xB1)[0])
    assert status.baud == 38400 and status.operating_mode == 0x25
    assert emu.stats.requests == 1 and emu.stats.acks_sent == 1


def test_exact_variant_reply_over_the_pty(port):
    r = Reader(port)
    port.write(H("02 00 05 00 3B B4 00 32 00 3B 1F"))
    r.read_for(2.0, lambda ev: telegrams(ev, 0xBB))
    assert bytes(r.raw) == H("06 02 80 07 00 BB 01 B4 00 32 00 10 03 9D")


def test_nak_on_bad_crc_silence_on_other_address_92h_on_unknown(emu, port):
    r = Reader(port)
    bad = bytearray(m.RequestStatus().encode())
    bad[-1] ^= 0x55
    port.write(bytes(bad))
    assert r.read_for(0.5, lambda ev: ev) and bytes(r.raw) == b"\x15"
    r.read_for(0.2)
    assert bytes(r.raw) == b"\x15"  # nothing after the NAK
    port.write(m.RequestStatus().encode(address=3))
    assert r.read_for(0.4) == [] and bytes(r.raw) == b"\x15"
    r.raw.clear()
    events = r.ask(m.UnknownRequest(0x55), 0x92)
    assert bytes(r.raw) == H("06 02 80 02 00 92 10 7F 33")
    assert isinstance(events[0], Ack)
    assert emu.stats.naks_sent == 1 and emu.stats.other_address == 1


# ---------------------------------------------------------------------- baud

def test_baud_switch_old_rate_reply_then_new_rate_and_old_garbles():
    with Emulator(DeviceSettings(initial_baud=9600, **FAST)) as emu, \
            serial.Serial(emu.path, 9600, timeout=0.02) as p:
        r = Reader(p)
        r.read_for(0.2)  # the 90h
        r.raw.clear()
        events = r.ask(m.SwitchMode.baud(500000), 0xA0)
        assert bytes(r.raw) == H("06 02 80 03 00 A0 00 10 16 0A")  # at 9600
        assert isinstance(events[0], Ack)
        assert emu.wait_for(lambda e: e.baud == 500000, 1.0)
        p.baudrate = 500000
        assert telegrams(r.ask(m.RequestStatus(), 0xB1), 0xB1)
        # The old rate no longer works: the device sees garbage and says nothing.
        p.baudrate = 9600
        before = emu.stats.garbled_in
        p.write(m.RequestStatus().encode())
        assert r.read_for(0.4) == []
        assert emu.stats.garbled_in > before
        # Streaming at 500k while the host listens at 9600: bytes, but no frame.
        p.baudrate = 500000
        r.ask(m.SwitchMode.stream_all(), 0xA0)
        p.baudrate = 9600
        p.reset_input_buffer()
        r.dec.reset()
        r.raw.clear()
        assert telegrams(r.read_for(0.5)) == []
        assert len(r.raw) > 0 and emu.stats.garbled_out > 0


def scan_rate(emu, p, seconds: float) -> float:
    r = Reader(p)
    r.ask(m.SwitchMode.stream_all(), 0xA0)
    r.read_for(seconds + 1.0)
    times = [t for t, e in r.arrivals if isinstance(e, Telegram) and e.command == 0xB0]
    times = times[1:]  # from the first complete scan on
    return (len(times) - 1) / (times[-1] - times[0])


@pytest.mark.parametrize("baud, seconds, low, high", [
    (500000, 1.5, 33.0, 41.0),   # 37.5 Hz: one 180/0.5 scan per two revolutions
    (38400, 2.5, 3.8, 5.2),      # 4.2-4.7 Hz: the wire time (191 ms) skips scans
])
def test_streaming_rate(baud, seconds, low, high):
    with Emulator(DeviceSettings(initial_baud=baud, **FAST)) as emu, \
            serial.Serial(emu.path, baud, timeout=0.02) as p:
        assert low <= scan_rate(emu, p, seconds) <= high


def test_streamed_scans_equal_the_history(emu, port):
    port.baudrate = 38400
    r = Reader(port)
    r.ask(m.SwitchMode.baud(500000), 0xA0)
    port.baudrate = 500000
    r.ask(m.SwitchMode.stream_all(), 0xA0)
    r.read_for(1.0)
    got = [(t, m.parse_reply(e)) for t, e in r.arrivals if isinstance(e, Telegram)
           and e.command == 0xB0]
    history = [s for s in emu.history if s.intact]
    assert len(got) >= 25
    by_values = {s.values.tobytes(): s for s in history}
    for t_arrival, values in got:
        sent = by_values[values.values.tobytes()]
        # stamped when its last byte left; the host sees it soon after
        assert -0.005 < t_arrival + (time.time() - time.monotonic()) - sent.t_end < 0.05
    indices = [by_values[v.values.tobytes()].index for _, v in got]
    assert indices == sorted(indices) and len(set(indices)) == len(indices)


# -------------------------------------------------------------------- faults

def streaming_at_500k(faults: Faults, seconds: float = 1.0):
    emu = Emulator(DeviceSettings(initial_baud=500000, **FAST)).start()
    p = serial.Serial(emu.path, 500000, timeout=0.02)
    r = Reader(p)
    r.ask(m.SwitchMode.stream_all(), 0xA0)
    emu.set_faults(faults)
    r.read_for(seconds)
    return emu, p, r


@pytest.mark.parametrize("kind", ["bit_flip", "drop", "false_header", "stall"])
def test_fault_is_observable(kind):
    faults = {"bit_flip": Faults(bit_flip_rate=3e-4), "drop": Faults(drop_rate=3e-4),
              "false_header": Faults(false_header_rate=0.5),
              "stall": Faults(stall_rate=0.3, stall_seconds=0.05)}[kind]
    emu, p, r = streaming_at_500k(faults)
    try:
        stats = emu.stats
        history = list(emu.history)
        touched = [s for s in history if kind in s.faults]
        assert touched
        if kind == "bit_flip":
            assert stats.flipped_bits > 0 and r.dec.stats.crc_errors > 0
        elif kind == "drop":
            assert stats.dropped_bytes > 0 and r.dec.stats.errors > 0
        elif kind == "false_header":
            assert stats.false_headers > 0 and r.dec.stats.resyncs > 0
            assert all(s.intact for s in touched)
        else:
            assert stats.stalls > 0 and r.max_gap_in_frame >= 0.045
        # Every telegram no fault touched arrives.
        r.events += r.dec.expire()
        got = {m.parse_reply(t).values.tobytes() for t in telegrams(r.events, 0xB0)}
        last = history[-1].index
        intact = [s for s in history if s.intact and s.index < last]
        assert intact and all(s.values.tobytes() in got for s in intact)
    finally:
        p.close()
        emu.stop()


def test_nak_storm(emu, port):
    r = Reader(port)
    emu.set_faults(Faults(nak_storm=2))
    for _ in range(2):
        port.write(m.RequestStatus().encode())
        assert [type(e) for e in r.read_for(1.0, lambda ev: ev)] == [Nak]
    assert telegrams(r.ask(m.RequestStatus(), 0xB1), 0xB1)
    assert emu.stats.naks_sent == 2


# ------------------------------------------------------------ unplug, power

def test_unplug_makes_reads_fail_and_the_path_comes_back(emu, port):
    r = Reader(port)
    assert telegrams(r.ask(m.RequestStatus(), 0xB1), 0xB1)
    emu.unplug(seconds=0.3)
    assert not os.path.exists(emu.path)
    with pytest.raises(serial.SerialException):
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            port.read(100)
    port.close()
    assert emu.wait_for(lambda e: os.path.exists(e.path), 2.0)
    assert emu.stats.unplugs == 1
    with serial.Serial(emu.path, 38400, timeout=0.02) as again:
        assert telegrams(Reader(again).ask(m.RequestStatus(), 0xB1), 0xB1)


def test_power_cycle_returns_to_9600_and_sends_90h(emu, port):
    r = Reader(port)
    r.ask(m.SwitchMode.stream_all(), 0xA0)
    emu.power_cycle(boot_delay=0.3)
    assert emu.baud == 9600 and emu.mode == 0x25
    port.baudrate = 9600
    port.reset_input_buffer()
    r.dec.reset()
    events = r.read_for(2.0, lambda ev: telegrams(ev, 0x90))
    assert telegrams(events, 0x90)


def test_stop_leaves_no_thread_or_descriptor():
    def fds() -> int:
        return len(os.listdir("/proc/self/fd"))
    before_fds, before_threads = fds(), threading.active_count()
    emu = Emulator(DeviceSettings(**FAST)).start()
    path = emu.path
    with serial.Serial(path, 9600, timeout=0.02) as p:
        p.write(m.RequestStatus().encode())
        Reader(p).read_for(1.0, lambda ev: telegrams(ev, 0xB1))
    emu.unplug(0.05)
    assert emu.wait_for(lambda e: e.plugged, 2.0)
    emu.stop()
    emu.stop()  # idempotent
    assert threading.active_count() == before_threads
    assert fds() == before_fds
    assert not os.path.lexists(path) and not os.path.exists(os.path.dirname(path))
    assert emu.error is None


# ----------------------------------------------------------------------- CLI

def _readline(proc: subprocess.Popen, timeout: float) -> str:
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    assert ready, "no output from scanlines emulate"
    return proc.stdout.readline()


def test_cli_prints_the_path_first_and_exits_0_on_sigterm():
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "emulate", "--baud", "38400",
                             "--boot-delay", "0"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        path = _readline(proc, 20.0).strip()
        assert os.path.exists(path)
        with serial.Serial(path, 38400, timeout=0.02) as p:
            assert telegrams(Reader(p).ask(m.RequestStatus(), 0xB1), 0xB1)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert not os.path.exists(path)


@pytest.mark.parametrize("args, names", [
    (["--baud", "115200"], ["--baud", "9600, 19200, 38400, 500000"]),
    (["--variant", "180/0.25"], ["--variant", "180/1, 180/0.5, 100/1, 100/0.5, 100/0.25"]),
    (["--units", "inch"], ["--units", "mm, cm"]),
    (["--model", "LMS500"], ["--model", "LMS200"]),
    (["--drop-rate", "1.5"], ["--drop-rate", "probability"]),
])
def test_cli_bad_option_exits_2_naming_it(args, names):
    proc = cli("emulate", *args, timeout=20)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    for name in names:
        assert name in proc.stderr
    assert proc.stdout == ""


def test_values_are_numpy_words(emu, port):
    r = Reader(port)
    r.ask(m.RequestScan(), 0xB0, seconds=3.0)
    (b0,) = telegrams(r.events, 0xB0)
    values = m.parse_reply(b0)
    assert values.values.dtype == np.dtype("<u2") and len(values.values) == 361


def test_an_emulator_held_up_mid_telegram_marks_it_late(emu, port):
    # A loaded host delays the emulator's thread: the telegram on the line then reaches
    # the host with a pause the real device never makes (> 14 ms), so the ground truth
    # must say so. The hold-up is reproduced by holding the emulator's lock.
    r = Reader(port)
    r.ask(m.SwitchMode.stream_all(), 0xA0)
    index = None
    deadline = time.monotonic() + 2.0
    while index is None and time.monotonic() < deadline:
        with emu._lock:
            tx = emu._device._tx
            if tx and tx[0].scan is not None and 0 < tx[0].sent < len(tx[0].data):
                index = tx[0].scan["index"]  # a scan telegram is part way out: hold it up
                time.sleep(0.05)  # the hold-up being reproduced, not synchronisation
        if index is None:
            time.sleep(0.001)
    assert index is not None, "no scan telegram seen part way out"
    assert emu.wait_for(lambda e: any(s.index == index for s in e.history), 2.0)
    entry = next(s for s in emu.history if s.index == index)
    assert "late" in entry.faults and entry.intact  # right bytes, wrong timing
    # The scans after it, sent in time, are not late.
    assert emu.wait_for(lambda e: any(s.index > index and "late" not in s.faults
                                      for s in e.history), 2.0)


def test_inter_byte_gaps_are_timed_by_arrival_while_the_device_loop_is_held_up():
    # The device loop has taken the first bytes of a request, then is held up 100 ms
    # (the lock it runs under, as a slow scan simulation would) while the rest
    # arrives a moment later. The loop must judge the gap by the bytes' arrival
    # (the reader thread's stamps), not by when it gets to them: accepted. A 20 ms
    # limit leaves room for a loaded host between the two writes.
    with Emulator(DeviceSettings(initial_baud=38400, inter_byte_timeout=0.02, **FAST)) as emu, \
            serial.Serial(emu.path, 38400, timeout=0.02) as p:
        assert emu.wait_for(lambda e: not e.booting and e.line_idle, 2.0)
        p.reset_input_buffer()
        req = m.RequestStatus().encode()
        p.write(req[:3])
        assert emu.wait_for(lambda e: e._device._rx.pending == 3, 2.0)
        with emu._lock:
            p.write(req[3:])
            time.sleep(0.1)  # the held-up loop being reproduced, not synchronisation
        r = Reader(p)
        events = r.read_for(2.0, lambda ev: telegrams(ev, 0xB1))
        assert telegrams(events, 0xB1), f"dropped: {emu.stats.last_drop_reason}"
        assert emu.stats.dropped_requests == 0
