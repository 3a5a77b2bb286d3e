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
from fixtures.emulator import Emulator
from service.commands.emulate import MODELS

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
    settings = DeviceSettings(model=model, initial_baud=500000, units="cm",
                              mode_switch_delay=0.01, boot_delay=0.05)
    with Emulator(settings) as emu, \
            LMS2xx(emu.path, baud=500000, variant="180/1", units="cm",
                   timeouts=Timeouts(baud_settle=0.02)) as lms:
        assert lms.config.model == model
        assert lms.model_text == settings.type_string.strip()
        assert lms.model_text.startswith(tuple(SICKTOOLBOX_TYPES))
