"""LMS2xx.reset_device() and interlaced partial scans, against the emulator on a real pty.

Ground truth as in test_session: the emulator's ``history`` (value words,
decoded ranges, the time the last byte left, and the partial number).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from driver.errors import DeviceTimeout
from driver.scan import Variant, partial_angles
from driver.session import LMS2xx, Timeouts
from tests.test_session import (
    FAST,
    Recording,
    assert_closed_cleanly,
    assert_host_promises,
    assert_matches_history,
    emulate,
    matching_entry,
    read_scans,
    variant_of,
)

pytestmark = pytest.mark.timeout(60)

MODE_STREAM, MODE_ON_REQUEST, MODE_INTERLACED = 0x24, 0x25, 0x2A

#: How long the emulated device takes to restart after a reset, seconds: far less than the
#: real LMS's seconds, but not less than the host may need on a loaded machine between the
#: reset's reply and its port at 9600 Bd with a fresh decoder (driver.session.reset_device;
#: with 0.1 s the power-on message could come before that and be dropped, which no real
#: device is quick enough to cause).
BOOT_DELAY = 0.5


def scans_after(lms: LMS2xx, t: float, n: int, timeout: float = 5.0) -> list:
    """The next ``n`` scans measured after host time ``t`` (older queued ones skipped)."""
    scan = lms.read_scan(timeout)
    while scan.timestamp < t:
        scan = lms.read_scan(timeout)
    return [scan] + read_scans(lms, n - 1, timeout)


# ------------------------------------------------------------------------ reset

def test_reset_while_streaming_reapplies_rate_variant_and_stream_without_a_reconnect():
    events = []
    # The device powers up (and restarts) at 9600 with 180/0.5; the session wants 500 kBd, 100/1.
    with emulate(initial_baud=9600, boot_delay=BOOT_DELAY) as emu, \
            Recording(emu.path, baud=500000, variant="100/1", timeouts=FAST,
                      on_event=events.append) as lms:
        before = read_scans(lms, 3)[-1]
        lms.sent.clear()
        t_reset = time.time()
        lms.reset_device()
        assert emu.stats.power_ups == 2
        assert emu.baud == 500000 and variant_of(emu.variant) == Variant(100, 100)
        assert emu.mode == MODE_STREAM
        assert lms.connected and lms.config.baud == 500000
        # Exactly what a reconnect re-applies: the 77h block is unchanged, so not written.
        assert lms.sent[0] == "Reset" and "SetVariant" in lms.sent
        assert "WriteConfig" not in lms.sent
        after = scans_after(lms, t_reset, 5)
        assert_matches_history(emu, after)
        assert all(len(s) == 101 for s in after)
        # >= 0.11 s restarting at 13.3 ms per scan: the gap shows in the sequence.
        assert after[0].sequence - before.sequence >= 8
        # Consecutive in the device's slots (a loaded host may hold the emulator up; the
        # telegrams it sent, not the host's timing, decide).
        sent = [matching_entry(emu, s).index for s in after]
        assert np.diff([s.sequence for s in after]).tolist() == np.diff(sent).tolist()
        stats = lms.stats
        assert stats.resets == 1 and stats.reconnects == 0 and stats.reconnect_attempts == 0
        kinds = [e.kind for e in events]
        assert kinds.count("reset") == 1
        assert "power_cycle" not in kinds and "reconnected" not in kinds
    assert_closed_cleanly(emu)


def test_reset_while_polling_at_9600_leaves_the_device_answering_requests():
    with emulate(initial_baud=38400, boot_delay=BOOT_DELAY) as emu, \
            LMS2xx(emu.path, baud=9600, variant="100/1", stream=False, timeouts=FAST) as lms:
        assert_matches_history(emu, [lms.request_scan()], window=2.0)
        lms.reset_device()
        assert emu.stats.power_ups == 2
        assert emu.baud == 9600 and emu.mode == MODE_ON_REQUEST
        assert variant_of(emu.variant) == Variant(100, 100)
        scan = lms.request_scan(timeout=2.0)
        assert len(scan) == 101
        assert_matches_history(emu, [scan], window=2.0)
        assert lms.stats.resets == 1 and lms.stats.reconnects == 0
    assert_closed_cleanly(emu)


def test_reset_without_a_power_on_message_times_out_and_the_session_reconnects():
    events = []
    # 90h comes 0.6 s after the reset; the session waits 0.2 s for it.
    with emulate(initial_baud=500000, boot_delay=0.6) as emu:
        assert emu.wait_for(lambda e: not e.booting, timeout=3.0)
        with LMS2xx(emu.path, baud=500000, variant="100/1",
                    timeouts=Timeouts(baud_settle=0.02, power_on=0.2),
                    on_event=events.append) as lms:
            read_scans(lms, 2)
            t_reset = time.time()
            with pytest.raises(DeviceTimeout, match=r"no power-on message \(90h\) within 0.2 s"):
                lms.reset_device()
            after = scans_after(lms, t_reset, 3, timeout=10.0)
            assert_matches_history(emu, after)
            kinds = [e.kind for e in events]
            assert "reset_failed" in kinds and "reconnected" in kinds
            assert lms.stats.resets == 0 and lms.stats.reconnects == 1
            assert emu.baud == 500000 and variant_of(emu.variant) == Variant(100, 100)
    assert_closed_cleanly(emu)


# ------------------------------------------------------------------ interlaced

@pytest.mark.parametrize("variant, cycle", [("180/0.5", (0, 2)), ("100/0.25", (0, 1, 2, 3))])
def test_interlaced_stream_delivers_each_partial_with_its_angles(variant, cycle):
    with emulate(initial_baud=9600) as emu, \
            LMS2xx(emu.path, baud=500000, variant=variant, interlaced=True,
                   timeouts=FAST) as lms:
        assert emu.mode == MODE_INTERLACED
        scans, received = [], []
        for _ in range(24):
            scans.append(lms.read_scan(5.0))
            received.append(time.time())
        # Timestamps and sequence numbers as the plain stream promises (one partial per
        # revolution, one sequence number each, in the device's order: what the device sent
        # decides, not how promptly a loaded host read it).
        sent, _ = assert_host_promises(emu, scans, received)
        for scan in scans:
            entry = matching_entry(emu, scan)
            assert scan.partial == entry.partial
            assert len(scan) == (181 if scan.partial == 0 else 180)
            np.testing.assert_allclose(scan.angles, partial_angles(scan.partial, len(scan)))
            assert scan.angles[0] == pytest.approx(np.deg2rad(0.25 * scan.partial))
        first = cycle.index(scans[0].partial)
        assert [s.partial for s in scans] == [cycle[(first + i - sent[0]) % len(cycle)] for i in sent]
        spacing = np.diff([s.timestamp for s in scans])
        assert np.median(spacing) == pytest.approx(1 / 75, rel=0.1)
    assert_closed_cleanly(emu)


def test_interlaced_polling_returns_the_current_partial():
    with emulate(initial_baud=500000) as emu, \
            LMS2xx(emu.path, baud=500000, variant="180/0.5", stream=False, interlaced=True,
                   timeouts=FAST) as lms:
        assert emu.mode == MODE_ON_REQUEST
        for _ in range(4):
            scan = lms.request_scan()
            assert scan.partial in (0, 2)
            assert len(scan) == (181 if scan.partial == 0 else 180)
            assert matching_entry(emu, scan).partial == scan.partial
        assert_matches_history(emu, [lms.request_scan()])
    assert_closed_cleanly(emu)


def test_reset_resumes_interlaced_streaming():
    with emulate(initial_baud=9600, boot_delay=BOOT_DELAY) as emu, \
            LMS2xx(emu.path, baud=500000, variant="180/0.5", interlaced=True,
                   timeouts=FAST) as lms:
        read_scans(lms, 2)
        t_reset = time.time()
        lms.reset_device()
        assert emu.mode == MODE_INTERLACED and emu.baud == 500000
        after = scans_after(lms, t_reset, 4)
        assert_matches_history(emu, after)
        assert {s.partial for s in after} == {0, 2}
        assert lms.stats.resets == 1 and lms.stats.reconnects == 0
    assert_closed_cleanly(emu)
