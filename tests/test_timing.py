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
