"""Mean values (20h 26h -> B6h), sub-ranges (20h 27h -> B7h) and mean sub-ranges (20h 28h -> BFh).

Layouts from ../shared/protocol/lms2xx.md (20h table; "Other replies a driver
may see"), the byte order of the reference host's B6/B7/BF parsers
(sicktoolbox SickLMS2xx.cc, _parseSickScanProfileB6/B7/BF): after the
response code, B6 = BYTE n, count word, values, [scan, telegram index], status;
B7 = WORD first, WORD last, count word, values, [indices], status; BF = BYTE n,
WORD first, WORD last, count word, values, [indices], status.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest

from driver import messages as m
from driver.errors import ConfigError, ProtocolError
from driver.framing import Telegram, TelegramDecoder, sick_crc16_reference
from driver.scan import DeviceConfig, Units, Variant, decode_scan


def H(text: str) -> bytes:
    return bytes.fromhex(text)


def by_hand(code: int, data: bytes, status: int = 0x10) -> bytes:
    """A reply telegram built from the sheet's framing rules alone: STX, 80h,
    length of code + data + status, and the reference CRC."""
    body = bytes((code,)) + data + bytes((status,))
    frame = bytes((0x02, 0x80)) + struct.pack("<H", len(body)) + body
    return frame + struct.pack("<H", sick_crc16_reference(frame))


def decode_one(raw: bytes) -> m.Reply:
    events = TelegramDecoder().feed(raw)
    assert len(events) == 1 and isinstance(events[0], Telegram), events
    return m.parse_reply(events[0])


# ------------------------------------------------------------------ requests

def test_subrange_request_is_the_sheets_example():
    # protocol sheet, example telegrams: "stream sub-range 27 to 299 (20h 27h)" [TL 7-14]
    assert m.SwitchMode.subrange(27, 299).encode() == H("02 00 06 00 20 27 1B 00 2B 01 FF FE")


def test_mean_and_mean_subrange_requests():
    assert m.SwitchMode.mean(10).encode_data() == H("26 0A")
    assert m.SwitchMode.mean_subrange(250, 1, 401).encode_data() == H("28 FA 01 00 91 01")
    req = m.parse_request(Telegram(0x00, 0x20, H("28 05 0A 00 14 00")))
    assert (req.means, req.value_range) == (5, (10, 20))
    assert (m.SwitchMode.subrange(3, 4).means, m.SwitchMode.subrange(3, 4).value_range) == \
        (None, (3, 4))


@pytest.mark.parametrize("make, text", [
    (lambda: m.SwitchMode.mean(1), "2..250"),
    (lambda: m.SwitchMode.mean(251), "2..250"),
    (lambda: m.SwitchMode.subrange(0, 10), "1 <= FIRST <= LAST <= 401"),
    (lambda: m.SwitchMode.subrange(20, 10), "1 <= FIRST <= LAST <= 401"),
    (lambda: m.SwitchMode.mean_subrange(5, 1, 402), "1 <= FIRST <= LAST <= 401"),
])
def test_bad_mode_parameters_say_what_is_accepted(make, text):
    with pytest.raises(ConfigError, match=text):
        make()


# ------------------------------------------------------------------- replies

def test_hand_built_b7_decodes_as_the_sheet_says():
    values = [1000, 1001, 0x1FFF, 1003, 1004]  # mm; 1FFFh: no return
    count = len(values) | 1 << 14  # N, units bits 15:14 = 01 mm
    data = struct.pack("<HHH", 27, 31, count) + struct.pack("<5H", *values)
    r = decode_one(by_hand(0xB7, data))
    assert isinstance(r, m.SubrangeValues)
    assert (r.first, r.last, r.first_index, r.means, r.units) == (27, 31, 26, 1, Units.MM)
    assert r.values.tolist() == values and r.scan_counter is None
    scan = decode_scan(r, DeviceConfig(variant=Variant(180, 50)))
    assert (scan.first, scan.means, len(scan)) == (26, 1, 5)
    # value 27 of a 180/0.5 scan looks at 13 deg
    assert np.degrees(scan.angles).tolist() == pytest.approx([13.0, 13.5, 14.0, 14.5, 15.0])
    assert scan.ranges[0] == pytest.approx(1.0) and np.isnan(scan.ranges[2])


def test_hand_built_b6_with_realtime_indices():
    values = list(range(2000, 2181))  # 180/1: 181 values
    data = bytes((7,)) + struct.pack("<H", 181 | 1 << 14) + struct.pack("<181H", *values) \
        + bytes((42, 9))
    r = decode_one(by_hand(0xB6, data))
    assert isinstance(r, m.MeanValues)
    assert (r.means, r.first_index, r.scan_counter, r.telegram_counter) == (7, 0, 42, 9)
    scan = decode_scan(r, DeviceConfig(variant=Variant(180, 100)))
    assert (scan.means, scan.first, len(scan)) == (7, 0, 181)
    assert scan.ranges[-1] == pytest.approx(2.180)


def test_hand_built_bf():
    data = struct.pack("<BHHH", 4, 2, 3, 2 | 1 << 14) + struct.pack("<2H", 500, 600)
    r = decode_one(by_hand(0xBF, data))
    assert isinstance(r, m.MeanSubrangeValues)
    assert (r.means, r.first, r.last, r.values.tolist()) == (4, 2, 3, [500, 600])
    scan = decode_scan(r, DeviceConfig(variant=Variant(100, 100)))
    assert np.degrees(scan.angles).tolist() == pytest.approx([41.0, 42.0])


@pytest.mark.parametrize("reply", [
    m.MeanValues(np.arange(361, dtype=np.uint16), n_means=250),
    m.MeanValues(np.arange(181, dtype=np.uint16), Units.CM, n_means=2, scan_counter=255,
                 telegram_counter=0),
    m.SubrangeValues(np.arange(401, dtype=np.uint16), first=1, last=401),
    m.SubrangeValues(np.arange(1, dtype=np.uint16), first=361, last=361, scan_counter=3,
                     telegram_counter=4),
    m.MeanSubrangeValues(np.arange(11, dtype=np.uint16), n_means=3, first=10, last=20),
])
def test_round_trip(reply):
    raw = Telegram(0x80, reply.CODE, reply.encode_data(), 0x10).encode()
    back = decode_one(raw)
    assert type(back) is type(reply) and back == reply
    assert back != m.MeasuredValues(reply.values, reply.units)


@pytest.mark.parametrize("code, data, text", [
    (0xB6, H("01") + struct.pack("<HH", 1 | 1 << 14, 5), "mean of 1 scans"),
    (0xB7, struct.pack("<HHHH", 5, 9, 1 | 1 << 14, 5), "sub-range 5..9 with 1 values"),
    (0xB7, H("01 00"), "no sub-range"),
    (0xBF, struct.pack("<BHHHH", 3, 0, 0, 1 | 1 << 14, 5), "sub-range 0..0"),
    (0xBF, struct.pack("<BHHH", 3, 1, 2, 2 | 1 << 14) + H("05 00"), "count word says 2 values"),
])
def test_corrupt_replies_name_what_is_wrong(code, data, text):
    with pytest.raises(ProtocolError, match=text):
        decode_one(by_hand(code, data))


def test_subrange_beyond_the_variant_is_refused():
    r = m.SubrangeValues(np.arange(10, dtype=np.uint16), first=180, last=189)
    with pytest.raises(ProtocolError, match="variant 180/1 has 181 values"):
        decode_scan(r, DeviceConfig(variant=Variant(180, 100)))
