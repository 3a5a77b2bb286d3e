"""Mode-switch timing and a request while streaming, against the real LMS200 log.

The log (../shared/data/lms200-real-38400.log.xz) stamps, to the millisecond, when
the host logged each request and when it had each reply. Every request in it takes
60-75 ms through that host, a 32h (errors) as much as a mode switch, so only the
differences between requests tell the device's own time: the switch to 9600 Bd
against the same host's 20h 40h at the rate the unit already had, and the stop reply
against the telegram then on the line.
"""

from __future__ import annotations

import lzma
import re
import statistics
from datetime import datetime

import pytest

from driver import messages as m
from fixtures.device import Device, DeviceSettings

_LINE = re.compile(r"\[MyLMS @ \S+\]\[\w+\] (\S+ \S+): (.*)")
_BITS_PER_BYTE = 10


def _log_events(shared_data) -> list[tuple[float, str]]:
    """(host time s, message) of every line the LMS stream logged."""
    path = shared_data / "lms200-real-38400.log.xz"
    events = []
    with lzma.open(path, "rt", errors="replace") as f:
        for line in f:
            match = _LINE.match(line)
            if match:
                stamp = datetime.strptime(match.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
                events.append((stamp, match.group(2)))
    return events


def _reply_after(events, i: int, code: str) -> float:
    """Time of the first reply with payload code ``code`` (e.g. r"\\xa0") after event i."""
    for t, text in events[i + 1:]:
        if text.startswith("Got message") and f"payload = b'{code}" in text:
            return t
    raise AssertionError(f"no {code} reply after {events[i]}")


def test_the_real_rate_switch_costs_the_default_mode_switch_delay(shared_data):
    events = _log_events(shared_data)
    waits = {}
    for i, (t, text) in enumerate(events):
        rate = re.fullmatch(r"Changing baud to: (\d+)", text)
        if rate and any("Got message" in e for _, e in events[i + 1:i + 3]):
            waits[int(rate.group(1))] = _reply_after(events, i, r"\xa0") - t
    # 20h 40h at 38400 while the unit is at 38400 (74 ms) and 20h 42h, a real change (134 ms).
    assert waits[38400] == pytest.approx(0.074, abs=0.0015)
    assert waits[9600] == pytest.approx(0.134, abs=0.0015)
    assert DeviceSettings().mode_switch_delay == pytest.approx(waits[9600] - waits[38400],
                                                               abs=0.003)


def test_the_real_stop_reply_came_before_the_telegram_in_flight_could_end(shared_data):
    """The evidence for request_in_flight="cut": the stop (20h 25h) was answered 109 ms
    after the host sent it, while the B0 then on the line had ~177 ms of wire time left;
    finishing it first would have made the reply come after that."""
    events = _log_events(shared_data)
    b0 = [t for t, text in events if text.startswith("Got message: length = 726")]
    i_stop = next(i for i, (_, text) in enumerate(events)
                  if text == "Swiching to operating mode: MONITOR_REQUEST_VALUES")
    t_request = events[i_stop][0]
    t_reply = _reply_after(events, i_stop, r"\xa0")
    period = statistics.median(b - a for a, b in zip(b0, b0[1:], strict=False))
    wire = 732 * _BITS_PER_BYTE / 38400
    last_end = max(t for t in b0 if t < t_request)
    next_end = last_end + period          # when the scan on the line would have ended
    next_start = next_end - wire
    assert next_start < t_request < next_end  # a telegram was on the line
    left = next_end - t_request
    assert t_reply - t_request == pytest.approx(0.109, abs=0.0015)
    assert left == pytest.approx(0.177, abs=0.005)
    assert t_reply < next_end
    assert DeviceSettings().request_in_flight == "cut"


def _byte_times(device: Device, t: float, until: float, step: float = 0.0001):
    """Run the device on a fake clock until ``until``; (bytes sent, the time each byte
    was handed out, within ``step`` of its wire time's end)."""
    data, times = bytearray(), []
    while t < until:
        t += step
        out = device.transmit(t)
        data += out
        times += [t] * len(out)
    return bytes(data), times


@pytest.mark.parametrize("request_, new_baud", [(m.SwitchMode.baud(9600), 9600),
                                                (m.SwitchMode.stream_all(), 38400)])
def test_a0_leaves_mode_switch_delay_after_the_ack(request_, new_baud):
    settings = DeviceSettings(initial_baud=38400, boot_delay=0.0)
    device = Device(settings, now=0.0)
    _byte_times(device, 0.0, 0.1)               # the 90h
    device.receive(request_.encode(), 0.1)
    data, times = _byte_times(device, 0.1, 0.4)
    assert data[:6] == bytes.fromhex("06 02 80 03 00 a0")
    byte = _BITS_PER_BYTE / 38400
    # The A0's first byte leaves one byte time after it starts: the delay after the ACK.
    delay = (times[1] - byte) - times[0]
    assert delay == pytest.approx(settings.mode_switch_delay, abs=0.001)
    assert device.baud == new_baud
