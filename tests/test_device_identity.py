"""What the emulated device says it is (type strings) and how it counts its scans (real-time indices).

Issue 9 items 5 and 6: checked against the reference host's type table and the
real LMS200 capture in ../shared/data.
"""

from __future__ import annotations

import pytest

from driver import messages as m
from driver.framing import Telegram, TelegramDecoder, encode_request
from driver.session import LMS2xx, Timeouts
from fixtures.device import TYPE_KEYS, Device, DeviceSettings
from service.commands.emulate import MODELS
from tests._helpers import emulate

pytestmark = pytest.mark.timeout(60)

#: The type-string starts sicktoolbox accepts (ros-drivers/sicktoolbox,
#: c++/drivers/lms2xx/sicklms2xx/SickLMS2xx.cc, _setSickTypeFromString via
#: SickLMS2xx.hh's type enum; also ../shared/protocol/lms2xx.md, 3Ah). Anything
#: else it reports as SICK_LMS_TYPE_UNKNOWN.
SICKTOOLBOX_TYPES = (
    "LMS200;30106",
    "LMS211;30106", "LMS211;30206", "LMS211;S07", "LMS211;S14", "LMS211;S15",
    "LMS211;S19", "LMS211;S20",
    "LMS220;30106",
    "LMS221;30106", "LMS221;30206", "LMS221;S07", "LMS221;S14", "LMS221;S15",
    "LMS221;S16", "LMS221;S19", "LMS221;S20",
    "LMS291;S05", "LMS291;S14", "LMS291;S15",
)


def type_string_sent(device: Device) -> str:
    """The BAh text the device answers a 3Ah with (virtual clock, no I/O)."""
    t = device.settings.boot_delay + 0.01
    device.transmit(t)  # the 90h power-on message
    device.receive(encode_request(0x3A), t)
    out = device.transmit(t + 1.0)
    replies = [m.parse_reply(e) for e in TelegramDecoder().feed(out)
               if isinstance(e, Telegram) and e.command == 0xBA]
    assert len(replies) == 1, out.hex(" ")
    return replies[0].text


@pytest.mark.parametrize("model", MODELS)
def test_every_model_sends_a_type_string_the_reference_host_knows(model):
    device = Device(DeviceSettings(model=model, boot_delay=0.0))
    text = type_string_sent(device)
    assert text.startswith(f"{model};")
    known = [p for p in SICKTOOLBOX_TYPES if text.startswith(p)]
    assert known, f"{text!r} is an unknown type to sicktoolbox"
    assert len(text) == 21, "real type strings are 21 bytes: LMS200;S18063;V02.19 "


def test_every_model_the_emulator_offers_has_a_type_key():
    assert set(MODELS) == set(TYPE_KEYS)


@pytest.mark.parametrize("model", ["LMS291", "LMS211"])
def test_the_driver_reports_the_model_from_the_type_string(model):
    with emulate(model=model, initial_baud=500000, units="cm") as emu, \
            LMS2xx(emu.path, baud=500000, variant="180/1", units="cm",
                   timeouts=Timeouts(baud_settle=0.02)) as lms:
        assert lms.config.model == model
        assert lms.model_text == emu.settings.type_string.strip()
        assert lms.model_text.startswith(tuple(SICKTOOLBOX_TYPES))


# ------------------------------------------------------------ real-time indices
#
# The protocol sheet (3. 30h, B0h layout): with 77h block C bit 1 set, a B0
# ends with BYTE scan counter (+1 per mirror revolution, mod 256) and BYTE
# telegram counter (+1 per measured-value telegram). The emulator keeps the
# scan counter as the number of the revolution that completed the scan, so it
# advances by 2 per 180/0.5 scan at 500 kBd and by the revolutions between two
# sent scans at lower rates. The real capture cannot show the counter itself:
# that unit ran with the indices off (availability 0, every B0 exactly 2 + 2 * 361
# data bytes). What it does show is that the telegrams are a whole number of
# mirror revolutions apart (16 at 38400 Bd, 213.3 ms), the unit a revolution
# counter counts in.

REVOLUTION = 1 / 75  # s, the LMS2xx mirror (75 Hz)


def real_capture_replies(shared_data) -> list[m.Reply]:
    data = (shared_data / "lms200-real-38400.bin").read_bytes()
    return [m.parse_reply(e) for e in TelegramDecoder().feed(data) if isinstance(e, Telegram)]


def real_b0_receive_times(shared_data) -> list[float]:
    """The host's receive time (s) of every B0 in the real text log."""
    import datetime
    import lzma
    import re
    stamp = re.compile(r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}): Got message: .*payload = b['\"]\\xb0")
    times = []
    with lzma.open(shared_data / "lms200-real-38400.log.xz", "rt", errors="replace") as log:
        for line in log:
            if found := stamp.search(line):
                when = datetime.datetime.strptime(found.group(1), "%Y-%m-%d %H:%M:%S,%f")
                times.append(when.timestamp())
    return times


def test_the_real_unit_sent_no_realtime_indices(shared_data):
    replies = real_capture_replies(shared_data)
    scans = [r for r in replies if isinstance(r, m.MeasuredValues)]
    config = next(r for r in replies if isinstance(r, m.ConfigReply)).config
    assert len(scans) == 227
    assert config.availability & 0b10 == 0  # block C bit 1 "send real-time indices" off
    assert {(len(s.values), s.scan_counter, s.telegram_counter) for s in scans} == {(361, None, None)}


def test_real_telegrams_are_whole_mirror_revolutions_apart(shared_data):
    import numpy as np
    times = real_b0_receive_times(shared_data)
    assert len(times) == 227
    gaps = np.diff(times)
    # The real log: median 213.0 ms = 15.98 revolutions; 223 of the 226 gaps round to
    # 16 revolutions, one to 14 and two to 17 (the host's receive jitter, 1 ms stamps).
    assert np.median(gaps) == pytest.approx(16 * REVOLUTION, rel=0.005)
    revolutions = np.round(gaps / REVOLUTION)
    assert np.sum(revolutions == 16) >= 220
    assert np.all(np.abs(revolutions - 16) <= 2)


@pytest.mark.parametrize("baud", [500000, 38400])
def test_emulator_scan_counter_counts_mirror_revolutions(baud):
    device = Device(DeviceSettings(initial_baud=baud, realtime_indices=True, variant=(180, 50),
                                   boot_delay=0.0, mode_switch_delay=0.01))
    t, step = 0.0, 0.001
    device.receive(m.SwitchMode.stream_all().encode(), 0.05)
    out = bytearray()
    while t < 3.0:
        t += step
        out += device.transmit(t)
    scans = [r for r in map(m.parse_reply, (e for e in TelegramDecoder().feed(bytes(out))
                                            if isinstance(e, Telegram) and e.command == 0xB0))]
    sent = list(device.history)
    assert len(scans) >= 10
    assert [s.scan_counter for s in scans] == [h.scan_counter & 0xFF for h in sent][:len(scans)]
    telegram_steps = {(b.telegram_counter - a.telegram_counter) % 256
                      for a, b in zip(scans, scans[1:], strict=False)}
    assert telegram_steps == {1}
    for a, b in zip(sent, sent[1:], strict=False):
        revolutions = round((b.t_end - a.t_end) / device.settings.revolution_period)
        assert (b.scan_counter - a.scan_counter) % 256 == revolutions
    if baud == 500000:  # every 180/0.5 scan: two revolutions each
        assert {(b.scan_counter - a.scan_counter) % 256
                for a, b in zip(sent, sent[1:], strict=False)} == {2}
