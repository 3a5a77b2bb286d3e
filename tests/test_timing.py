"""driver.timing.ScanSequencer on a fake clock: arrival patterns a loaded host produced in the
pty session test (``tests/test_session.py``), replayed without threads or a pty.

The device streams 180/0.5 at 500 kBd: a 732-byte telegram (14.6 ms on the line) every two
mirror revolutions (26.7 ms), so 12 ms of idle line separate two scans.
"""

from __future__ import annotations

import pytest

from driver.timing import REVOLUTION, ScanSequencer

PERIOD = 2 * REVOLUTION  # 180/0.5: one scan per two revolutions


def streaming_sequencer() -> ScanSequencer:
    """A sequencer as the conversation leaves it when streaming starts: reset for the
    configured period, then told the first scan follows a gap of unknown phase."""
    seq = ScanSequencer()
    seq.reset(PERIOD, nominal_spacing=1)
    seq.resume()
    return seq


@pytest.mark.parametrize("late", [0.6, 0.9])
def test_the_second_scan_of_a_stream_back_to_back_with_the_first_is_not_counted_lost(late):
    """The reader held up after the first scan of a stream: the second arrives 1.6 or 1.9
    intervals after it, with its first byte right after the first scan's last. Nothing was
    lost between them, as for any later pair; the first scan of a stream must not leave the
    sequencer waiting to resume at the second (which judged by time alone and counted a gap)."""
    seq = streaming_sequencer()
    t0 = 100.0
    assert seq.next(t0) == 0
    assert seq.next(t0 + (1 + late) * PERIOD, back_to_back=True) == 1
    assert seq.skipped == 0
    assert seq.next(t0 + 2 * PERIOD, back_to_back=True) == 2  # on time again: no gap either


def test_a_resume_after_the_first_scan_still_jumps_by_the_time_across_it():
    """The fix for the stream's first scan keeps what resume() is for: after a reconnect (the
    byte stream starts anew, so nothing is back to back) the gap is counted in periods."""
    seq = streaming_sequencer()
    for i in range(10):
        seq.next(100.0 + i * PERIOD, back_to_back=i > 0)
    seq.resume()
    assert seq.next(100.0 + 9 * PERIOD + 1.0) == 9 + round(1.0 / PERIOD)


def on_the_lattice(seq: ScanSequencer, n: int, t0: float = 100.0) -> float:
    """``n`` scans back to back, each on its slot; the last one's time (s)."""
    for i in range(n):
        seq.next(t0 + i * PERIOD, back_to_back=i > 0)
    return t0 + (n - 1) * PERIOD


def test_a_scan_abandoned_mid_way_and_the_next_one_late_count_one_lost_scan():
    """The failing pty run, replayed: the emulator's thread was held 51 ms inside a telegram,
    so the host abandoned it after its 40 ms idle time; the next telegram arrived 0.98
    interval late, 2.96 intervals after the last slot. Time alone says two scans were lost;
    the 732 bytes discarded between hold one telegram, so one was (the device's step of 2)."""
    seq = streaming_sequencer()
    last = on_the_lattice(seq, 17)
    number = seq.sequence
    assert seq.next(last + 2.96 * PERIOD, lost_at_most=1) == number + 2
    assert seq.skipped == 1
    # the same arrival with nothing said about the bytes between: a step of 3, as before
    seq = streaming_sequencer()
    last = on_the_lattice(seq, 17)
    assert seq.next(last + 2.96 * PERIOD) == number + 3


def test_the_bytes_between_bound_the_lost_scans_only_by_one_step_of_lateness():
    """Two telegrams' worth of bytes discarded (two lost) on time: a step of 3. One telegram's
    worth, arriving 2 intervals late (3.96 after the last slot): counted 4, the limit the
    docstring states (the line cannot tell that lateness from scans lost without a trace)."""
    seq = streaming_sequencer()
    last = on_the_lattice(seq, 17)
    number = seq.sequence
    assert seq.next(last + 3 * PERIOD, lost_at_most=2) == number + 3
    seq = streaming_sequencer()
    last = on_the_lattice(seq, 17)
    assert seq.next(last + 3.96 * PERIOD, lost_at_most=1) == number + 4


def test_back_to_back_is_none_lost_between():
    """``back_to_back`` says what ``lost_at_most=0`` says: a step of two is a late arrival."""
    for kwargs in (dict(back_to_back=True), dict(lost_at_most=0)):
        seq = streaming_sequencer()
        last = on_the_lattice(seq, 17)
        assert seq.next(last + 1.7 * PERIOD, **kwargs) == 17


def test_the_conversation_counts_the_scan_abandoned_mid_way_once():
    """The same run through the conversation on a fake clock: 180/0.5 streaming at 500 kBd, a
    telegram stops 300 bytes in (the emulator's thread held up), an empty read abandons it
    after the idle time, then its last 432 bytes and the next telegram arrive together 0.98
    interval late. The 732 bytes discarded between the two scans bound the lost ones to one,
    so the step is 2 (it was 3: the conversation said only "not back to back")."""
    import numpy as np

    from driver.messages import MeasuredValues
    from driver.scan import encode_values
    from driver.settings import Timeouts
    from driver.timing import BITS_PER_BYTE
    from fixtures.device import DeviceSettings
    from tests.test_conversation import Wire, settings

    wire = Wire(settings(baud=500000), DeviceSettings(initial_baud=500000)).open()
    wire.wait_scans(10)
    conv = wire.conv
    assert not conv.decoder.pending  # between two telegrams: the line is idle
    telegram = MeasuredValues(encode_values(2.0 + 0.001 * np.arange(361), conv.config)).encode()
    assert len(telegram) == 732
    byte_time = BITS_PER_BYTE / 500000
    slot = wire.now  # the last scan ended on its slot
    numbers = []

    def read(data: bytes, t: float) -> None:
        conv.receive_data(data, t)
        while (out := conv.next_output()) is not None:
            if hasattr(out, "scan"):
                numbers.append(out.scan.sequence)

    read(telegram, slot + PERIOD)  # on time
    cut = slot + 2 * PERIOD - 432 * byte_time
    read(telegram[:300], cut)
    read(b"", cut + Timeouts().idle)  # abandoned
    assert not conv.decoder.pending
    missed = conv.counters().missed
    read(telegram[300:] + telegram, slot + 3.98 * PERIOD)
    assert np.diff(numbers).tolist() == [2]
    assert conv.counters().missed == missed + 1
