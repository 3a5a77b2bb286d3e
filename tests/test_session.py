"""driver.session.LMS2xx against fixtures.emulator.Emulator, through a real pty and pyserial.

Ground truth is the emulator's ``history``: every scan telegram it started,
with the value words it sent, the ranges a correct decoder makes of them, the
time its last byte left and whether a fault touched it. A delivered scan is
matched to the history entry whose ``t_end`` is nearest its timestamp, and
must equal it.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from driver.errors import DriverError, NoDeviceError, PortError
from driver.messages import RequestStatus
from driver.scan import VARIANTS, MeasuringMode, Units, Variant
from driver.session import BAUD_RATES, LMS2xx, ScanSequencer, Timeouts
from tests._helpers import emulate, wait_until

emulator = pytest.importorskip("fixtures.emulator")
Emulator, DeviceSettings, Faults = emulator.Emulator, emulator.DeviceSettings, emulator.Faults

pytestmark = pytest.mark.timeout(60)

#: Session timing: the device's rules, but a short pause after a baud switch.
FAST = Timeouts(baud_settle=0.02)


def session_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("lms2xx")]


def variant_of(value) -> Variant:
    if isinstance(value, Variant):
        return value
    if isinstance(value, tuple | list):
        return Variant(int(value[0]), int(value[1]))
    return Variant.parse(value)


def matching_entry(emu, scan, window: float = 0.5):
    """The history entry a scan came from: the one sent nearest the scan's timestamp
    (within ``window`` seconds) whose ranges equal the scan's, or None.

    The content decides (the simulated noise makes every scan different); the
    time only narrows the search, so a reader thread delayed by a loaded
    machine cannot pair a scan with its neighbour.
    """
    near = [e for e in list(emu.history) if abs(e.t_end - scan.timestamp) <= window
            and len(e.ranges) == len(scan.ranges)]
    near.sort(key=lambda e: abs(e.t_end - scan.timestamp))
    for entry in near:
        if np.array_equal(entry.ranges, scan.ranges, equal_nan=True):
            return entry
    return None


def assert_matches_history(emu, scans, window: float = 0.5):
    """Every scan equals a distinct history entry; returns timestamp - t_end per scan."""
    errors = []
    used = set()
    for scan in scans:
        entry = matching_entry(emu, scan, window)
        assert entry is not None, \
            f"scan {scan.sequence} at {scan.timestamp:.4f} equals nothing the emulator sent"
        assert entry.index not in used, f"two scans matched history entry {entry.index}"
        used.add(entry.index)
        errors.append(scan.timestamp - entry.t_end)
    return np.asarray(errors)


def assert_host_promises(emu, scans, received) -> tuple[list, dict]:
    """What the host promises about streamed ``scans`` (handed over at the times
    ``received``, time.time()), however loaded the machine: each matches a telegram the
    emulator sent; its timestamp is never before that telegram's last byte left (1 ms for the
    two clocks' epoch offsets) nor after the scan was handed over (how close it comes is the
    host's load, measured by benchmarks/bench_soak.py, not here); its sequence number steps by
    as many telegrams as the device sent, except where the emulator's own bytes came late (a
    loaded machine holding its thread up), which the line cannot tell from scans lost
    (ScanSequencer's limit): there the step is larger, and each slot too many shows as that
    scan's timestamp late by at least half an interval more. Returns (the history index of
    each scan's telegram, the history by index)."""
    errors = assert_matches_history(emu, scans)
    assert np.all(errors > -0.001), f"timestamp errors {errors}"
    assert np.all(np.array([s.timestamp for s in scans]) <= received), (scans, received)
    history = {e.index: e for e in emu.history}
    interval = float(np.median(np.diff([e.t_end for e in history.values()])))
    seqs = [s.sequence for s in scans]
    sent = [matching_entry(emu, s).index for s in scans]
    extra = np.diff(seqs) - np.diff(sent)
    explained = errors[1:] >= (extra - 0.5) * interval - 0.001
    assert np.all((extra == 0) | ((extra > 0) & explained)), \
        (seqs, sent, (errors / interval).round(2).tolist())
    return sent, history


def read_scans(session: LMS2xx, n: int, timeout: float = 5.0) -> list:
    return [session.read_scan(timeout) for _ in range(n)]


def assert_closed_cleanly(emu) -> None:
    assert emu.wait_for(lambda e: e.baud == 9600 and e.mode == 0x25, timeout=2.0), \
        f"device left at {emu.baud} Bd, mode {emu.mode:#04x}"
    assert session_threads() == []


class Recording(LMS2xx):
    """A session that records the requests it sends (a spy, not a mock: it sends them)."""

    def __init__(self, *args, **kwargs):
        self.sent: list[str] = []
        super().__init__(*args, **kwargs)

    def _transact(self, request, codes, timeout, *args, **kwargs):
        self.sent.append(type(request).__name__)
        return super()._transact(request, codes, timeout, *args, **kwargs)


# ------------------------------------------------------------------ baud rates

@pytest.mark.parametrize("initial", BAUD_RATES)
def test_finds_the_device_at_each_starting_rate(initial):
    with emulate(initial_baud=initial, variant=(100, 100)) as emu:
        with LMS2xx(emu.path, baud=500000, variant="100/1", timeouts=FAST) as lms:
            assert lms.found_baud == initial
            assert emu.baud == 500000
            assert len(lms.read_scan(2.0)) == 101
        assert_closed_cleanly(emu)


@pytest.mark.parametrize("baud", BAUD_RATES)
def test_switches_to_each_rate(baud):
    with emulate(initial_baud=9600, variant=(100, 100)) as emu:
        with LMS2xx(emu.path, baud=baud, variant="100/1", timeouts=FAST) as lms:
            assert emu.baud == baud
            assert lms.config.baud == baud
            scans = read_scans(lms, 2)
            assert_matches_history(emu, scans, window=2.0)
        assert_closed_cleanly(emu)


def test_nothing_attached_fails_within_2_s_naming_port_and_rates():
    master, slave = os.openpty()
    try:
        path = os.ttyname(slave)
        lms = LMS2xx(path, baud=38400)
        t0 = time.monotonic()
        with pytest.raises(NoDeviceError) as err:
            lms.open()
        elapsed = time.monotonic() - t0
        assert elapsed <= 2.0, f"rate detection took {elapsed:.2f} s"
        text = str(err.value)
        assert path in text
        for rate in BAUD_RATES:
            assert str(rate) in text
        assert session_threads() == []
        assert not lms.is_open and lms._ser is None
        lms.close()  # closing a session that never opened is harmless
    finally:
        os.close(master)
        os.close(slave)


def test_missing_port_is_a_port_error_and_leaves_no_thread(tmp_path):
    path = str(tmp_path / "ttyNONE")
    with pytest.raises(PortError, match="does not exist") as err:
        LMS2xx(path).open()
    assert path in str(err.value)
    assert session_threads() == []


# ---------------------------------------------------------- variant and units

@pytest.mark.parametrize("variant", [Variant(a, r) for a, r in VARIANTS], ids=str)
def test_each_variant(variant):
    with emulate(initial_baud=500000) as emu, \
            LMS2xx(emu.path, baud=500000, variant=variant, timeouts=FAST) as lms:
        assert variant_of(emu.variant) == variant
        scans = read_scans(lms, 3)
        for scan in scans:
            assert len(scan) == variant.n_values
            np.testing.assert_allclose(scan.angles[[0, -1]],
                                       np.deg2rad([(180 - variant.angle) / 2,
                                                   (180 + variant.angle) / 2]))
        assert_matches_history(emu, scans)


@pytest.mark.parametrize("units", [Units.MM, Units.CM], ids=str)
def test_each_unit(units):
    other = Units.CM if units is Units.MM else Units.MM
    with emulate(initial_baud=500000, units=other) as emu, \
            Recording(emu.path, baud=500000, units=units, timeouts=FAST) as lms:
        assert Units.parse(emu.units) is units
        assert lms.config.units is units
        assert lms.sent.count("WriteConfig") == 1
        scans = read_scans(lms, 3)
        assert all(s.config.units is units for s in scans)
        assert_matches_history(emu, scans)


def test_configuration_is_not_written_when_nothing_changes():
    with emulate(initial_baud=500000, units="mm") as emu, \
            Recording(emu.path, baud=500000, units="mm", timeouts=FAST) as lms:
        assert "ReadConfig" in lms.sent
        assert "WriteConfig" not in lms.sent  # EEPROM: only written on a change
        assert "SetVariant" not in lms.sent   # already 180/0.5
        assert len(lms.read_scan(2.0)) == 361


def test_measuring_mode_and_realtime_indices():
    with emulate(initial_baud=500000) as emu, \
            LMS2xx(emu.path, baud=500000, measuring_mode=MeasuringMode.REFLECTOR_32M,
                   realtime_indices=True, timeouts=FAST) as lms:
        assert int(emu.measuring_mode) == MeasuringMode.REFLECTOR_32M
        assert lms.config.realtime_indices
        scans = read_scans(lms, 4)
        assert all(s.scan_counter is not None for s in scans)
        assert np.nanmax(np.concatenate([s.ranges for s in scans])) > 8.2  # beyond the 8 m mode
        assert_matches_history(emu, scans)
        counters = [s.telegram_counter for s in scans]
        assert all((b - a) % 256 == 1 for a, b in zip(counters, counters[1:], strict=False))


# ------------------------------------------------------------------ streaming

def test_streamed_scans_equal_ground_truth_with_timestamps_and_sequence():
    with emulate(initial_baud=9600) as emu, \
            LMS2xx(emu.path, baud=500000, timeouts=FAST) as lms:
        scans, received = [], []
        for _ in range(40):
            scans.append(lms.read_scan(5.0))
            received.append(time.time())
        sent, history = assert_host_promises(emu, scans, received)
        stats = lms.stats
        assert stats.scans >= 40 and stats.crc_errors == 0
        # At 500 kBd nothing is lost on the wire: a telegram the reads skipped was dropped
        # from the session's queue, and counted, or came with a pause longer than the device
        # makes (the emulator's thread held up: "late") and was fairly abandoned.
        unread = set(range(sent[0], sent[-1] + 1)) - set(sent)
        assert len({i for i in unread if "late" not in history[i].faults}) <= stats.dropped, \
            (sent, stats)


def test_polling_mode_request_scan_and_queries():
    with emulate(initial_baud=500000) as emu, \
            LMS2xx(emu.path, baud=500000, stream=False, timeouts=FAST) as lms:
        assert emu.mode == 0x25
        scan = lms.request_scan()
        assert len(scan) == 361
        assert_matches_history(emu, [scan])
        assert lms.device_type().startswith("LMS200;")
        assert lms.status().baud == 500000
        assert lms.errors() == ()


def test_queries_while_streaming():
    with emulate(initial_baud=500000) as emu, \
            LMS2xx(emu.path, baud=500000, timeouts=FAST) as lms:
        lms.read_scan(2.0)
        assert lms.status().variant == Variant(180, 50)
        assert lms.device_type().startswith("LMS200")
        assert len(lms.read_scan(2.0)) == 361  # the stream goes on


def test_slow_consumer_keeps_the_newest_scans_and_counts_drops():
    with emulate(initial_baud=500000) as emu, \
            LMS2xx(emu.path, baud=500000, queue_size=4, timeouts=FAST) as lms:
        assert wait_until(lambda: lms.stats.dropped >= 3, 5.0)
        before = lms.stats.scans
        newest = [lms.read_scan(1.0) for _ in range(4)]
        seqs = [s.sequence for s in newest]
        assert seqs == sorted(seqs)
        # Sequence numbers start at 0 and have no gaps at 500 kBd: the queue holds
        # the newest scans, not the first ones.
        assert seqs[0] >= before - 5


# ---------------------------------------------------------------------- faults

FAULTS = {
    "bit_flips": Faults(bit_flip_rate=3e-4),
    "dropped_bytes": Faults(drop_rate=3e-4),
    "false_headers": Faults(false_header_rate=0.3),
    "stalls": Faults(stall_rate=0.2, stall_seconds=0.06),
}


@pytest.mark.parametrize("kind", FAULTS)
def test_stream_recovers_from_faults_and_delivers_every_intact_telegram(kind):
    with emulate(initial_baud=500000) as emu, \
            LMS2xx(emu.path, baud=500000, timeouts=FAST, queue_size=1000) as lms:
        lms.read_scan(2.0)
        t0 = time.time()
        emu.set_faults(FAULTS[kind])
        got = []
        while time.time() < t0 + 1.5:
            got.append(lms.read_scan(2.0))
        emu.set_faults(Faults())
        t1 = time.time()
        got += read_scans(lms, 5)  # clean again: the stream goes on
        window = [e for e in list(emu.history) if t0 + 0.05 < e.t_end < t1 - 0.05]
        intact = [e for e in window if e.intact]
        hit = [e for e in window if not e.intact]
        if kind == "false_headers":  # a false header leaves the telegram after it intact
            assert emu.stats.false_headers > 5
        else:
            assert hit, f"the {kind} fault touched no telegram"
        assert len(intact) >= 10
        delivered = {}
        for scan in got:
            entry = matching_entry(emu, scan)
            assert entry is not None and entry.intact, \
                f"delivered scan {scan.sequence} is not an intact telegram ({kind})"
            delivered[entry.index] = scan
        # A telegram the emulator itself sent late (its thread held up > 14 ms mid-telegram
        # on a loaded machine) may fairly be abandoned by the driver's idle timeout.
        missing = [e.index for e in intact if e.index not in delivered and "late" not in e.faults]
        assert not missing, f"{len(missing)} of {len(intact)} intact telegrams lost: {missing}"
        assert lms.stats.resyncs > 0


def test_nak_storm_is_answered_by_resending():
    with emulate(initial_baud=500000, faults=None) as emu:
        emu.set_faults(Faults(nak_storm=4))
        with LMS2xx(emu.path, baud=500000, timeouts=FAST) as lms:
            assert len(lms.read_scan(2.0)) == 361
            assert lms.stats.naks >= 3  # the detection probe took the first NAK
            emu.set_faults(Faults(nak_storm=3))
            naks = lms.stats.naks
            assert lms.status().baud == 500000
            assert lms.stats.naks >= naks + 3
            assert lms.stats.timeouts == 0  # NAKs are retried at once, not after a timeout
        assert_closed_cleanly(emu)


class _HeldUpWriter(LMS2xx):
    """A session whose thread is descheduled for 12 ms in the middle of its next status
    request at 500 kBd (the GIL or a loaded machine does this for real): the device
    drops a request whose bytes come > 6 ms apart."""

    hold_next_status = False

    def _write_raw(self, payload: bytes, rate: int) -> None:
        if self.hold_next_status and payload == RequestStatus().encode():
            self.hold_next_status = False
            super()._write_raw(payload[:3], rate)
            time.sleep(0.012)  # the descheduling being reproduced, not synchronisation
            super()._write_raw(payload[3:], rate)
            return
        super()._write_raw(payload, rate)


def test_a_request_held_up_mid_write_is_resent_at_once_not_after_a_timeout():
    with emulate(initial_baud=500000) as emu:
        with _HeldUpWriter(emu.path, baud=500000, timeouts=FAST) as lms:
            assert len(lms.read_scan(2.0)) == 361
            dropped = emu.stats.dropped_requests
            lms.hold_next_status = True
            t0 = time.monotonic()
            assert lms.status().baud == 500000
            took = time.monotonic() - t0
            assert emu.stats.dropped_requests == dropped + 1  # the device did drop it
            assert lms.stats.timeouts == 0, f"waited out a reply timeout ({took:.2f} s)"
            assert lms.stats.late_writes >= 1 and lms.stats.resends >= 1
        assert_closed_cleanly(emu)


# ------------------------------------------------------------ unplug, power

def test_unplug_mid_stream_reconnects_and_sequence_shows_the_gap():
    events = []
    with emulate(initial_baud=500000) as emu, \
            LMS2xx(emu.path, baud=500000, timeouts=FAST, on_event=events.append) as lms:
        before = read_scans(lms, 3)[-1]
        t_unplug = time.time()
        emu.unplug(seconds=0.5)
        after = lms.read_scan(10.0)
        while after.timestamp < t_unplug:  # scans queued before the unplug
            after = lms.read_scan(10.0)
        assert lms.stats.reconnects == 1
        kinds = [e.kind for e in events]
        assert "disconnected" in kinds and "reconnected" in kinds
        # 0.5 s off the line at 26.6 ms per scan: at least ~18 slots skipped.
        assert after.sequence - before.sequence > 0.5 / 0.0267 * 0.9
        assert_matches_history(emu, read_scans(lms, 3))
    assert_closed_cleanly(emu)


def test_power_cycle_at_9600_is_seen_by_its_90h_and_streaming_resumes():
    events = []
    with emulate(initial_baud=9600, variant=(100, 100)) as emu, \
            LMS2xx(emu.path, baud=9600, variant="100/1", timeouts=FAST,
                   on_event=events.append) as lms:
        before = read_scans(lms, 2)[-1]
        t_cycle = time.time()
        emu.power_cycle()
        after = lms.read_scan(10.0)
        while after.timestamp < t_cycle:
            after = lms.read_scan(10.0)
        assert "power_cycle" in [e.kind for e in events]
        assert lms.stats.reconnects == 1
        assert after.sequence > before.sequence + 1
        assert len(after) == 101
    assert_closed_cleanly(emu)


def test_power_cycle_at_500k_is_seen_as_a_stall_and_the_configuration_is_reapplied():
    events = []
    with emulate(initial_baud=500000) as emu, \
            LMS2xx(emu.path, baud=500000, variant="100/1",
                   timeouts=Timeouts(baud_settle=0.02, stall=0.4), on_event=events.append) as lms:
        before = read_scans(lms, 2)[-1]
        t_cycle = time.time()
        emu.power_cycle()  # back to 9600: at 500 kBd the host hears nothing more
        after = lms.read_scan(10.0)
        while after.timestamp < t_cycle:
            after = lms.read_scan(10.0)
        assert "stalled" in [e.kind for e in events]
        assert lms.stats.reconnects == 1
        # The device came back at 9600 with its power-on variant (180/0.5): both re-applied.
        assert emu.baud == 500000 and variant_of(emu.variant) == Variant(100, 100)
        assert len(after) == 101
        assert after.sequence - before.sequence > 10
        assert_matches_history(emu, read_scans(lms, 3))
    assert_closed_cleanly(emu)


def test_close_while_reconnecting_stops_every_thread():
    with emulate(initial_baud=500000) as emu:
        lms = LMS2xx(emu.path, baud=500000, timeouts=FAST).open()
        lms.read_scan(2.0)
        emu.unplug(seconds=3.0)
        assert wait_until(lambda: lms.stats.reconnect_attempts >= 1, 3.0)
        lms.close()
        assert session_threads() == []
        assert not lms.is_open


def test_without_reconnect_a_vanished_port_ends_the_scans_with_an_error():
    with emulate(initial_baud=500000) as emu:
        lms = LMS2xx(emu.path, baud=500000, reconnect=False, timeouts=FAST).open()
        try:
            lms.read_scan(2.0)
            emu.unplug(seconds=0.3)
            with pytest.raises(DriverError, match="reconnect is off"):
                for _ in lms.scans(timeout=5.0):
                    pass
            assert lms.stats.reconnects == 0
        finally:
            lms.close()
        assert session_threads() == []


@pytest.mark.parametrize("left_at", [9600, 38400, 500000])
def test_finds_a_device_left_streaming_by_a_killed_program(left_at):
    with emulate(initial_baud=9600, variant=(100, 100)) as emu:
        first = LMS2xx(emu.path, baud=left_at, variant="100/1", timeouts=FAST,
                       restore_on_close=False).open()
        first.read_scan(2.0)
        first.close()  # like a killed program: the device keeps streaming at left_at
        assert emu.mode == 0x24 and emu.baud == left_at
        with LMS2xx(emu.path, baud=500000, variant="100/1", timeouts=FAST) as lms:
            assert lms.found_baud == left_at
            assert_matches_history(emu, read_scans(lms, 3))
        assert_closed_cleanly(emu)


# ------------------------------------------------------------ sequence numbers

@pytest.mark.parametrize("spacing, nominal", [(1, 1), (8, 8), (9, 8)])
def test_sequencer_counts_lost_scans_and_ignores_host_delays(spacing, nominal):
    """Arrival times on the device's lattice, each late by up to 45 % of the
    interval or 30 ms (a busy host), with known scans missing: the gaps are
    exactly those, also when the nominal spacing is one period off."""
    period = 2 * 0.01332
    interval = spacing * period
    rng = np.random.default_rng(1)
    slots = np.arange(400)
    lost = rng.choice(slots[5:], 40, replace=False)
    kept = np.setdiff1d(slots, lost)
    arrivals = 100.0 + kept * interval + rng.uniform(0, min(0.45 * interval, 0.03), len(kept))
    seq = ScanSequencer(period, nominal_spacing=nominal)
    numbers = np.array([seq.next(t) for t in arrivals])
    np.testing.assert_array_equal(numbers - numbers[0], kept - kept[0])
    assert seq.interval == pytest.approx(interval)


class _ScriptedPort:
    """A serial port for the reader loop alone: each read returns the next scripted bytes,
    moves the fake clock by what the read took (its wait, and any time the thread then lost)
    and leaves ``in_waiting`` the bytes that came meanwhile; when the script ends the reader
    is stopped."""

    def __init__(self, clock: list[float], script, stop: threading.Event) -> None:
        self.clock, self.script, self.stop = clock, list(script), stop
        self.in_waiting = 0

    def read(self, size: int = 1) -> bytes:
        if not self.script:
            self.stop.set()
            return b""
        data, took, self.in_waiting = self.script.pop(0)
        self.clock[0] += took
        return data


def _scripted_reader(monkeypatch, record):
    """(session, clock, what its conversation received, stop): an unopened session (no
    thread, no port) whose reader runs on the fake clock ``clock`` (seconds, from 100) and
    hands its conversation ``record(data)`` with the time (s since 100) of each hand-over."""
    import driver.session as session_module

    lms = LMS2xx("/dev/null-scripted")
    clock = [100.0]
    monkeypatch.setattr(session_module, "time", type("FakeTime", (), {
        "monotonic": staticmethod(lambda: clock[0])}))
    seen = []
    monkeypatch.setattr(lms, "_conv", type("Recorder", (), {
        "receive_data": lambda self, data, now: seen.append((record(data), round(now - 100.0, 6)))})())
    return lms, clock, seen, threading.Event()


@pytest.mark.parametrize("came_meanwhile", [432, 0])
def test_an_empty_read_held_up_after_its_wait_proves_the_line_idle_only_if_nothing_came(
        monkeypatch, came_meanwhile):
    """The reader's empty read waited its 10 ms, then its thread lost 40 ms more (a loaded
    machine). If the rest of the telegram came meanwhile (the device paused 11 ms, within its
    14 ms), the line was not idle for 50 ms: the empty read is not reported, so the telegram
    is not abandoned (the pty run lost one so, counted as none the emulator was late with).
    If nothing came, it was, and the read is reported at the time it returned."""
    lms, clock, seen, stop = _scripted_reader(monkeypatch, lambda data: data)
    partial = b"\x02\x80" + bytes(298)
    script = [(partial, 0.001, 0), (b"", 0.050, came_meanwhile), (bytes(432), 0.001, 0)]
    lms._read_loop(_ScriptedPort(clock, script, stop), stop)
    empty_read = [(b"", 0.051)] if not came_meanwhile else []
    assert seen == [(partial, 0.001), *empty_read, (bytes(432), 0.052)]


def test_the_reader_hands_a_backlog_over_in_one_go(monkeypatch):
    """An emulator thread held 650 ms wrote 18 KB at once; the kernel handed it over in 4 KB
    reads, and each read's scans were stamped as if its last byte had just come (the first
    0.62 s late, numbered 24 slots on). What is waiting after a read goes with it, so the
    scans of the backlog are spaced back from its end (``lattice_times``)."""
    lms, clock, seen, stop = _scripted_reader(monkeypatch, len)
    script = [(bytes(4095), 0.0002, 4095), (bytes(4095), 0.0002, 2270), (bytes(2270), 0.0002, 0),
              (bytes(199), 0.004, 0)]
    lms._read_loop(_ScriptedPort(clock, script, stop), stop)
    assert seen == [(4095 + 4095 + 2270, 0.0006), (199, 0.0046)]


def test_sequencer_jumps_across_a_reconnect():
    period = 2 * 0.01332
    seq = ScanSequencer(period, nominal_spacing=1)
    for i in range(10):
        seq.next(i * period)
    seq.resume()
    # 1.0 s away, at a new phase (the device restarted)
    assert seq.next(9 * period + 1.0 + 0.3 * period) == 9 + round(1.0 / period)
    assert seq.next(9 * period + 1.0 + 1.3 * period) == 10 + round(1.0 / period)


def test_opens_and_streams_through_bit_errors_on_every_reply():
    """Replies and ACKs hit by bit errors are retried after their timeout."""
    timeouts = Timeouts(baud_settle=0.02, reply=0.3, mode_switch=0.5, tries=5)
    with emulate(initial_baud=500000, faults=Faults(bit_flip_rate=2e-3)) as emu, \
            LMS2xx(emu.path, baud=500000, timeouts=timeouts) as lms:
        scans = read_scans(lms, 10)
        assert_matches_history(emu, scans)
        assert all(matching_entry(emu, s).intact for s in scans)
        assert lms.stats.crc_errors > 0
        assert lms.status().baud == 500000
        emu.set_faults(Faults())
    assert_closed_cleanly(emu)


def test_close_does_not_hang_when_the_device_went_silent():
    with emulate(initial_baud=500000) as emu:
        lms = LMS2xx(emu.path, baud=500000,
                     timeouts=Timeouts(baud_settle=0.02, mode_switch=0.5, stall=30.0)).open()
        lms.read_scan(2.0)
        emu.power_cycle(boot_delay=10.0)  # silent: booting, and at 9600 while the host is at 500k
        t0 = time.monotonic()
        lms.close()
        assert time.monotonic() - t0 < 2.0  # one try of the 0.5 s mode switch, not 2 x 3 tries
        assert session_threads() == [] and not lms.is_open


@pytest.mark.parametrize("missed", [1, 2])
def test_close_resends_a_stop_request_the_device_missed(missed):
    # The LMS can miss a request while it scans; close() must still leave it at 25h and
    # 9600 Bd, and must not sit out a 3 s mode-switch timeout per miss to get there.
    with emulate(initial_baud=500000) as emu:
        lms = LMS2xx(emu.path, baud=500000, timeouts=FAST).open()
        lms.read_scan(2.0)
        emu.set_faults(Faults(missed_requests=missed))
        t0 = time.monotonic()
        lms.close()
        took = time.monotonic() - t0
        assert emu.stats.ignored_requests >= missed
        assert_closed_cleanly(emu)
        assert took < 1.5, f"close took {took:.2f} s"


class _WriteSpy:
    """Wraps a pyserial port to record when each write() starts (perf_counter)."""

    def __init__(self, ser):
        self._ser, self.calls = ser, []

    def write(self, data):
        self.calls.append((time.perf_counter(), bytes(data)))
        return self._ser.write(data)

    def __getattr__(self, name):
        return getattr(self._ser, name)


@pytest.mark.parametrize("rate", [38400, 500000])
def test_request_bytes_are_paced_at_500k_and_written_at_once_below(rate):
    import serial

    from driver import messages as msg

    master, slave = os.openpty()
    try:
        lms = LMS2xx(os.ttyname(slave))
        spy = lms._ser = _WriteSpy(serial.Serial(os.ttyname(slave), rate, timeout=0.1))
        payload = msg.SwitchMode.installation().to_telegram().encode()  # 16 bytes
        lms._write_raw(payload, rate)
        assert b"".join(d for _, d in spy.calls) == payload
        received = b""
        deadline = time.monotonic() + 2.0
        while len(received) < len(payload) and time.monotonic() < deadline:
            received += os.read(master, 64)  # the pty may hand it over in pieces
        assert received == payload
        if rate <= 38400:
            assert len(spy.calls) == 1  # back to back: far inside the 6 ms inter-byte limit
        else:
            gaps = np.diff([t for t, _ in spy.calls])
            assert len(spy.calls) == len(payload)
            assert gaps.min() >= 55e-6  # the device needs >= 55 us between bytes
        spy.close()
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize("request_in_flight", ["cut", "finish"])
@pytest.mark.parametrize("baud", [9600, 38400, 500000])
def test_requests_while_streaming_succeed_whether_the_device_cuts_or_finishes_its_telegram(
        request_in_flight, baud):
    # A device that finishes the telegram on the line before it ACKs a request can
    # keep a request waiting one 732-byte scan (762 ms at 9600) longer: a status
    # query and the stop on close must still succeed, without a timeout.
    with emulate(initial_baud=baud, request_in_flight=request_in_flight) as emu:
        with LMS2xx(emu.path, baud=baud, timeouts=FAST) as lms:
            read_scans(lms, 1, timeout=5.0)
            assert emu.wait_for(lambda e: not e.line_idle, 2.0)  # a scan is on the line
            assert lms.status().operating_mode == 0x24
            read_scans(lms, 1, timeout=5.0)
            assert emu.wait_for(lambda e: not e.line_idle, 2.0)
            lms.close()
            assert lms.stats.timeouts == 0
        assert_closed_cleanly(emu)
        if request_in_flight == "finish":
            assert not any("truncated" in s.faults for s in emu.history)
