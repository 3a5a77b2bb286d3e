"""Mean values (20h 26h -> B6h), sub-ranges (20h 27h -> B7h) and mean sub-ranges (20h 28h -> BFh).

Layouts from ../shared/protocol/lms2xx.md (20h table; "Other replies a driver
may see"), the byte order of the reference host's B6/B7/BF parsers
(sicktoolbox SickLMS2xx.cc, _parseSickScanProfileB6/B7/BF): after the
response code, B6 = BYTE n, count word, values, [scan, telegram index], status;
B7 = WORD first, WORD last, count word, values, [indices], status; BF = BYTE n,
WORD first, WORD last, count word, values, [indices], status.
"""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from driver import messages as m
from driver.errors import ConfigError, ProtocolError
from driver.framing import Telegram, TelegramDecoder, sick_crc16_reference
from driver.scan import DeviceConfig, Units, Variant, decode_scan
from driver.session import LMS2xx, Timeouts
from fixtures.device import Device, DeviceSettings
from fixtures.world import NoiseModel
from tests._helpers import emulate
from tests.test_scan_cli import assert_usage_error, scan_cli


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


# ------------------------------------------------------- the emulated device (virtual clock)



def stream_replies(request: m.SwitchMode, seconds: float = 1.0, **settings) -> tuple[Device, list]:
    """Boot a Device at 500 kBd, send ``request``, run ``seconds``: the device and its replies."""
    device = Device(DeviceSettings(**{"initial_baud": 500000, "boot_delay": 0.0,
                                      "mode_switch_delay": 0.01, **settings}))
    t, out = 0.01, bytearray(device.transmit(0.01))
    device.receive(request.encode(), t)
    while t < seconds:
        t += 0.001
        out += device.transmit(t)
    return device, [m.parse_reply(e) for e in TelegramDecoder().feed(bytes(out))
                    if isinstance(e, Telegram) and e.command != 0x90]


@pytest.mark.parametrize("request_, kind, n, first, means", [
    (m.SwitchMode.mean(5), m.MeanValues, 361, 0, 5),
    (m.SwitchMode.subrange(27, 299), m.SubrangeValues, 273, 26, 1),
    (m.SwitchMode.mean_subrange(3, 10, 20), m.MeanSubrangeValues, 11, 9, 3),
])
def test_device_answers_the_mode_with_a0_and_streams_it(request_, kind, n, first, means):
    device, replies = stream_replies(request_)
    assert replies[0] == m.ModeSwitched(True)
    scans = replies[1:]
    assert scans and all(type(r) is kind for r in scans)
    assert {(len(r.values), r.first_index, r.means) for r in scans} == {(n, first, means)}
    # 180/0.5 at 500 kBd: a scan every 2 revolutions (37.5 Hz), a mean every `means` scans
    assert len(scans) == pytest.approx(0.99 * 37.5 / means, abs=1.5)
    sent = list(device.history)
    assert [s.values.tolist() for s in sent][:len(scans)] == [r.values.tolist() for r in scans]


def test_mean_values_are_the_mean_of_that_many_scans():
    """A still robot and Gaussian noise only: consecutive B0 scans differ by sigma * sqrt(2)
    per beam, consecutive means of 16 scans by a quarter of that."""
    still = dict(robot_speed=0.0, noise=NoiseModel(sigma=0.05, spurious_fraction=0.0),
                 variant=(180, 100))

    def spread(request, seconds):
        device, replies = stream_replies(request, seconds, **still)
        config = device.device_config
        ranges = np.array([decode_scan(r, config).ranges for r in replies[1:]])
        return np.nanstd(np.diff(ranges, axis=0))

    single = spread(m.SwitchMode.stream_all(), 0.5)
    mean16 = spread(m.SwitchMode.mean(16), 2.5)
    assert single == pytest.approx(0.05 * np.sqrt(2), rel=0.1)
    assert mean16 / single == pytest.approx(1 / 4, rel=0.15)


@pytest.mark.parametrize("params", ["26 01", "26 FB", "27 00 00 05 00", "27 0A 00 6A 01",
                                    "28 05 14 00 0A 00"])
def test_device_refuses_out_of_range_parameters(params):
    # 27h 10..362: beyond the 361 values of 180/0.5
    _, replies = stream_replies(m.SwitchMode(int(params[:2], 16), H(params[3:])), 0.3)
    assert replies == [m.ModeSwitched(False)]


@pytest.mark.parametrize("params", ["26", "27 01 00 05", "28 05 01 00"])
def test_device_answers_92h_to_parameters_of_the_wrong_size(params):
    _, replies = stream_replies(m.SwitchMode(int(params[:2], 16), H(params[3:])), 0.3)
    assert [r.CODE for r in replies] == [0x92]


def test_stop_streaming_ends_a_value_mode():
    device, _ = stream_replies(m.SwitchMode.mean_subrange(2, 1, 5), 0.3)
    device.receive(m.SwitchMode.on_request().encode(), 0.3)
    device.transmit(0.5)
    sent = device.stats.scans_sent
    assert device.transmit(1.0) == b"" and device.stats.scans_sent == sent


# ------------------------------------------------- the driver against the emulator, through a pty



@pytest.mark.timeout(60)
@pytest.mark.parametrize("options, n, first, means", [
    (dict(means=4), 361, 0, 4),
    (dict(subrange=(27, 299)), 273, 26, 1),
    (dict(means=3, subrange=(1, 10)), 10, 0, 3),
    (dict(subrange=(361, 361)), 1, 360, 1),
])
def test_driver_streams_each_mode_from_the_emulator(options, n, first, means):
    with emulate(initial_baud=500000) as emu, \
            LMS2xx(emu.path, baud=500000, variant="180/0.5", timeouts=Timeouts(baud_settle=0.02),
                   **options) as lms:
        scans = [lms.read_scan(timeout=5.0) for _ in range(4)]
        sent = list(emu.history)
    angles = Variant(180, 50).angles()[first:first + n]
    for scan in scans:
        assert (len(scan), scan.first, scan.means) == (n, first, means)
        assert np.array_equal(scan.angles, angles)
        assert any(np.array_equal(e.ranges, scan.ranges, equal_nan=True) for e in sent)
    assert lms.stats.protocol_errors == 0


@pytest.mark.parametrize("options, text", [
    (dict(means=1000), "2..250"),
    (dict(subrange=(0, 3)), "1 <= FIRST <= LAST <= 401"),
    (dict(subrange=(1, 362)), "beyond the 361 values of variant 180/0.5"),
    (dict(means=2, interlaced=True), "do not go with interlaced or polled"),
])
def test_driver_options_are_checked_before_opening(options, text):
    with pytest.raises(ConfigError, match=text):
        LMS2xx("/dev/null-not-opened", variant="180/0.5", **options)


# ------------------------------------------------------------------ scanlines scan



@pytest.mark.timeout(90)
def test_scan_command_streams_a_mean_subrange_from_the_emulator():
    with emulate(initial_baud=9600) as emu:
        proc = scan_cli("--port", emu.path, "--baud", "500000", "--variant", "180/1",
                        "--mean", "3", "--subrange", "10:20", "--count", "2")
    assert proc.returncode == 0, proc.stderr
    objs = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(objs) == 2
    for obj in objs:
        assert (len(obj["ranges"]), obj["first"], obj["means"]) == (11, 9, 3)
        assert np.degrees(obj["angles"][0]) == pytest.approx(9.0, abs=1e-3)


@pytest.mark.parametrize("args, words", [
    (["--mean", "1"], ["--mean", "'1'", "2..250"]),
    (["--mean", "many"], ["--mean", "2..250"]),
    (["--subrange", "5"], ["--subrange", "FIRST:LAST", "1 <= FIRST <= LAST <= 401"]),
    (["--subrange", "20:10"], ["--subrange", "1 <= FIRST <= LAST <= 401"]),
    (["--subrange", "1:402"], ["--subrange", "401"]),
    (["--variant", "180/1", "--subrange", "1:200"], ["--subrange", "181 values", "--variant"]),
])
def test_bad_mode_options_exit_2_naming_the_option_and_accepted_values(args, words):
    assert_usage_error(scan_cli("--port", "/dev/null", *args), *words)
