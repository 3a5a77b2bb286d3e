"""Scan timestamps when the reader thread is held up (another thread holding the GIL, a busy
host): the scans it then reads in one go must keep the times they left the device at.

Bytes are real device telegrams (``driver.messages``), framed by the real
``TelegramDecoder``, as the session's reader sees them after a late read.
"""

from __future__ import annotations

import numpy as np
import pytest

from driver.framing import TelegramDecoder
from driver.messages import MeasuredValues
from driver.scan import DeviceConfig, encode_values
from driver.session import BITS_PER_BYTE, LMS2xx, ScanSequencer, lattice_times, wire_times

CONFIG = DeviceConfig(variant="180/1")
BYTE_TIME = BITS_PER_BYTE / 500000
INTERVAL = 0.01332  # one mirror revolution: 180/1 at 500 kBd sends a scan in each


def scan_bytes(n: int) -> bytes:
    rng = np.random.default_rng(n)
    ranges = 2.0 + rng.normal(0.0, 0.01, CONFIG.variant.n_values)
    return MeasuredValues(encode_values(ranges, CONFIG)).encode()


def late_read(n_scans: int, *, between: bytes = b"", tail: int = 0):
    """The events of one read holding ``n_scans`` scans (``between`` after the first one,
    ``tail`` bytes of the next scan after the last) and the decoder after it."""
    decoder = TelegramDecoder()
    data = b"".join(scan_bytes(i) + (between if i == 0 else b"") for i in range(n_scans))
    data += scan_bytes(99)[:tail]
    events = [ev for ev in decoder.feed(data) if getattr(ev, "command", None) == 0xB0]
    assert len(events) == n_scans
    return events, decoder


def test_scans_read_together_after_a_held_up_reader_are_one_interval_apart():
    """Five scans in one read: the wire-time bound alone puts them a telegram's wire time
    (7.5 ms) apart, as if no idle line separated them; they left 13.32 ms apart."""
    events, decoder = late_read(5, tail=40)
    now = 1000.0
    bound = wire_times([ev.end for ev in events], decoder.offset, now, BYTE_TIME)
    times = lattice_times(bound, [ev.end for ev in events], [len(ev) for ev in events], INTERVAL)
    np.testing.assert_allclose(np.diff(times), INTERVAL, rtol=0, atol=1e-9)
    assert times[-1] == pytest.approx(now - 40 * BYTE_TIME)  # the last keeps its wire bound
    assert all(t <= b for t, b in zip(times, bound, strict=True))  # still upper bounds
    assert np.diff(bound) == pytest.approx([len(events[0]) * BYTE_TIME] * 4)  # what it was


def test_scans_not_back_to_back_keep_their_wire_bound():
    """Bytes between two scans (line noise, another telegram): nothing says how long apart
    they left, so the first keeps its wire-time bound."""
    events, decoder = late_read(2, between=b"\x00\x42\x17")
    bound = wire_times([ev.end for ev in events], decoder.offset, 50.0, BYTE_TIME)
    assert lattice_times(bound, [ev.end for ev in events], [len(ev) for ev in events], INTERVAL) == bound


def test_the_sequencer_lattice_keeps_a_late_reader_out_of_the_timestamps():
    """Arrivals late by up to 40 % of the interval (the reader waiting for the GIL): the
    lattice point the sequencer expects is nearer the time the scan left (it follows late
    arrivals only 5 % of the way), and never after the arrival."""
    rng = np.random.default_rng(3)
    true = 100.0 + np.arange(600) * INTERVAL
    late = rng.uniform(0.0, 0.4 * INTERVAL, true.size)
    seq = ScanSequencer(INTERVAL, nominal_spacing=1)
    expected, numbers = [], []
    for t in true + late:
        numbers.append(seq.next(t))
        expected.append(seq.expected)
    expected = np.array(expected)
    assert numbers == list(range(600))
    assert np.all(expected <= true + late)
    error = np.abs(expected - true)[50:]  # after it learnt the spacing
    assert np.median(error) < 0.4 * np.median(late) and error.max() < 0.5 * late.max()


def test_a_scan_back_to_back_with_the_last_is_not_counted_lost_however_late():
    """Late by 60 % of the interval (more than the idle line between two scans at 500 kBd,
    so the wire time cannot take it back): time alone says a scan was lost; the byte stream
    says none was, and the sequence has no gap. Without that, the same arrivals show gaps."""
    true = 100.0 + np.arange(40) * INTERVAL
    arrivals = true.copy()
    arrivals[20] += 0.6 * INTERVAL
    for back_to_back, gaps in ((True, 0), (False, 1)):
        seq = ScanSequencer(INTERVAL, nominal_spacing=1)
        numbers = [seq.next(t, back_to_back) for t in arrivals]
        assert numbers[-1] - numbers[0] - (len(numbers) - 1) == gaps, numbers
    seq = ScanSequencer(INTERVAL, nominal_spacing=1)
    kept = np.delete(np.arange(40), 25)  # a scan really lost: its bytes are not back to back
    numbers = [seq.next(t, bool(k != 26)) for k, t in zip(kept, true[kept], strict=True)]
    assert np.diff(numbers).tolist() == np.diff(kept).tolist()


def test_the_sequencer_counts_the_numbers_it_skips():
    """Every gap in the sequence numbers is counted (``skipped``), so the daemon's status can
    say how many scans never arrived, whatever lost them."""
    true = 100.0 + np.arange(200) * INTERVAL
    kept = np.setdiff1d(np.arange(200), [30, 31, 32, 90, 150])
    seq = ScanSequencer(INTERVAL, nominal_spacing=1)
    numbers = [seq.next(t) for t in true[kept]]
    assert seq.skipped == 5 == sum(b - a - 1 for a, b in zip(numbers, numbers[1:], strict=False))


def test_a_live_session_counts_the_scans_lost_on_the_line():
    """Bit errors on the line at 500 kBd: scans fail their CRC and never arrive; the session's
    ``missed`` covers every gap in the sequence numbers of the scans it delivered."""
    from fixtures.emulator import Faults
    from tests.test_session import FAST, emulate, read_scans

    with emulate(initial_baud=500000, faults=Faults(bit_flip_rate=2e-4)) as emu, \
            LMS2xx(emu.path, baud=500000, variant="180/1", timeouts=FAST) as lms:
        scans = read_scans(lms, 60)
        stats = lms.stats
    numbers = [s.sequence for s in scans]
    gaps = sum(b - a - 1 for a, b in zip(numbers, numbers[1:], strict=False))
    assert stats.crc_errors + stats.resyncs > 0  # the faults did cost scans
    assert stats.missed >= gaps > 0
