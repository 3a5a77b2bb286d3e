"""Typed requests and replies: the protocol sheet's verified telegrams, the real
LMS200 recording, and hypothesis round trips."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from driver.errors import ConfigError, ProtocolError
from driver.framing import Telegram, TelegramDecoder
from driver.messages import (
    BAUD_CODES,
    BAUD_WORDS,
    CONFIG_BLOCK_SIZE,
    STATUS_SIZE,
    BadCommand,
    ConfigBlock,
    ConfigReply,
    ConfigWritten,
    ErrorsReply,
    MeasuredValues,
    ModeSwitched,
    OperatingMode,
    PermanentBaudReply,
    PowerOn,
    ReadConfig,
    RequestErrors,
    RequestScan,
    RequestStatus,
    RequestType,
    Reset,
    ResetAck,
    SetPermanentBaud,
    SetVariant,
    StatusReply,
    SwitchMode,
    TypeReply,
    UnknownReply,
    UnknownRequest,
    VariantReply,
    WriteConfig,
    parse_reply,
    parse_request,
)
from driver.scan import Units, Variant

pytestmark = pytest.mark.timeout(120)

TYPE_TEXT = "LMS200;301063;V02.10 "
TYPE_HEX = "4C 4D 53 32 30 30 3B 33 30 31 30 36 33 3B 56 30 32 2E 31 30 20"

# The protocol sheet's table of known-good telegrams (section 1), with the message
# each one is. Left out: the two 77h examples and the F7 example of the telegram
# listing (the sheet quotes only their last bytes, so they cannot be rebuilt
# exactly); the real F4/F7 of the LMS200 recording are checked below instead.
# The 90h telegram is the sheet's corrected one (CRC 63 5E, same text as BAh).
KNOWN_GOOD = [
    ("installation mode", "02 00 0A 00 20 00 53 49 43 4B 5F 4C 4D 53 BE C5",
     SwitchMode.installation()),
    ("request status", "02 00 01 00 31 15 12", RequestStatus()),
    ("stream all values", "02 00 02 00 20 24 34 08", SwitchMode.stream_all()),
    ("values on request", "02 00 02 00 20 25 35 08", SwitchMode.on_request()),
    ("request one scan", "02 00 02 00 30 01 31 18", RequestScan(1)),
    ("38400 Bd", "02 00 02 00 20 40 50 08", SwitchMode.baud(38400)),
    ("9600 Bd", "02 00 02 00 20 42 52 08", SwitchMode.baud(9600)),
    ("500 kBd", "02 00 02 00 20 48 58 08", SwitchMode.baud(500000)),
    ("reset", "02 00 01 00 10 34 12", Reset()),
    ("request errors", "02 00 01 00 32 16 12", RequestErrors()),
    ("request type", "02 00 01 00 3A 1E 12", RequestType()),
    ("request config", "02 00 01 00 74 50 12", ReadConfig()),
    ("variant 180/0.5", "02 00 05 00 3B B4 00 32 00 3B 1F", SetVariant(180, 50)),
    ("test password", "02 00 0A 00 20 30 53 49 43 4B 5F 4C 4D 53 EE F5",
     SwitchMode.test_password()),
    ("stream sub-range 27..299", "02 00 06 00 20 27 1B 00 2B 01 FF FE",
     SwitchMode(0x27, bytes.fromhex("1B002B01"))),
    ("permanent baud 9600", "02 00 02 00 66 00 9C 4E", SetPermanentBaud(0)),
    ("A0 mode switched", "02 80 03 00 A0 00 10 16 0A", ModeSwitched(True)),
    ("91 reset confirmed", "02 80 02 00 91 10 79 30", ResetAck()),
    ("92 bad command", "02 80 02 00 92 10 7F 33", BadCommand()),
    ("BB variant accepted", "02 80 07 00 BB 01 B4 00 32 00 10 03 9D", VariantReply(True, 180, 50)),
    ("BA type", f"02 80 17 00 BA {TYPE_HEX} 10 22 61", TypeReply(TYPE_TEXT)),
    ("B2 no errors", "02 80 02 00 B2 10 3F 13", ErrorsReply(())),
    ("90 power on", f"02 80 17 00 90 {TYPE_HEX} 10 63 5E", PowerOn(TYPE_TEXT)),
]


def decode_one(raw: bytes) -> Telegram:
    dec = TelegramDecoder(from_device=bool(raw[1] & 0x80), address=None)
    (t,) = dec.feed(raw)
    assert dec.stats.errors == 0 and dec.pending == 0
    return t


def roundtrip(t: Telegram) -> bytes:
    if t.from_device:
        return parse_reply(t).to_telegram(t.address & 0x7F, t.status).encode()
    return parse_request(t).to_telegram(t.address).encode()


@pytest.mark.parametrize("name,hexbytes,message", KNOWN_GOOD, ids=[k[0] for k in KNOWN_GOOD])
def test_known_good_telegram_decodes_and_reencodes(name, hexbytes, message):
    raw = bytes.fromhex(hexbytes)
    t = decode_one(raw)
    assert t.encode() == raw
    parsed = parse_reply(t) if t.from_device else parse_request(t)
    assert parsed == message
    assert roundtrip(t) == raw
    # Building the message from scratch gives the same bytes.
    assert message.encode() == raw


def test_real_scan_telegram_round_trips(shared_data):
    raw = (shared_data / "lms2xx-b0-361-mm.bin").read_bytes()
    t = decode_one(raw)
    mv = parse_reply(t)
    assert isinstance(mv, MeasuredValues)
    assert len(mv.values) == 361 and mv.values.dtype == np.uint16
    assert (mv.units, mv.partial, mv.interlaced) == (Units.MM, 0, False)
    assert mv.count_word == 0x4169
    assert mv.scan_counter is None and mv.telegram_counter is None
    assert t.status == 0x10
    assert mv.encode(status=0x10) == raw


# ----------------------------------------------------------- real LMS200 stream

@pytest.fixture(scope="module")
def real_replies(shared_data) -> list[tuple[Telegram, object]]:
    events = TelegramDecoder().feed((shared_data / "lms200-real-38400.bin").read_bytes())
    return [(t, parse_reply(t)) for t in events]


def test_every_real_reply_parses_and_reencodes_byte_for_byte(real_replies):
    assert len(real_replies) == 238
    for t, reply in real_replies:
        assert not isinstance(reply, UnknownReply)
        assert reply.to_telegram(0, t.status).encode() == t.encode()
    kinds = [type(r).__name__ for _, r in real_replies]
    assert kinds.count("MeasuredValues") == 227


def test_real_status_block_fields(real_replies):
    status = [r for _, r in real_replies if isinstance(r, StatusReply)]
    assert len(status) == 2
    first, second = status
    for s in status:
        assert len(s.raw) == STATUS_SIZE
        assert s.firmware == "V02.19"
        assert (s.angle, s.resolution) == (180, 50) and s.variant == Variant(180, 50)
        assert s.baud_word == 0x8019 and s.baud == 38400
        assert s.units == 1  # mm
        # The unit was in measuring mode 04h (16 m, fields A/B): 14 distance bits.
        assert s.measuring_mode == 0x04
        assert s.address == 0 and s.permanent_baud == 0
        assert s.motor_revolutions == 148
        assert s.revolution_period == pytest.approx(0.01332)
        assert s.serial_number == "05270497" and s.boot_prom == "V02.02"
    # Streaming (24h) when first asked, installation mode after the config write.
    assert first.operating_mode == OperatingMode.STREAM_ALL
    assert second.operating_mode == OperatingMode.INSTALLATION


def test_real_config_block_agrees_with_status(real_replies):
    (cfg,) = [r for _, r in real_replies if isinstance(r, ConfigReply)]
    (written,) = [r for _, r in real_replies if isinstance(r, ConfigWritten)]
    assert written.ok and written.config == cfg.config
    c = cfg.config
    assert (c.measuring_mode, c.units, c.realtime_indices) == (0x04, 1, False)
    assert c.to_bytes() == ConfigBlock.from_bytes(c.to_bytes()).to_bytes()
    assert len(c.to_bytes()) == CONFIG_BLOCK_SIZE


def test_real_type_and_errors(real_replies):
    (typ,) = [r for _, r in real_replies if isinstance(r, TypeReply)]
    assert (typ.model, typ.type_key, typ.firmware) == ("LMS200", "S18063", "V02.19")
    (errs,) = [r for _, r in real_replies if isinstance(r, ErrorsReply)]
    assert len(errs.errors) == 11
    assert errs.current == ((1, 49),)  # the others carry the 80h "no longer current" bit


# ------------------------------------------------------------------- builders

def test_status_builder_makes_a_consistent_block():
    s = StatusReply.build(firmware="V02.10", baud=500000, variant="100/0.25", units=Units.CM,
                          measuring_mode=0x06, operating_mode=OperatingMode.STREAM_ALL,
                          address=5)
    again = parse_reply(decode_one(s.encode(address=5)))
    assert again == s
    assert (again.firmware, again.baud, again.variant, again.units, again.measuring_mode,
            again.operating_mode, again.address) == ("V02.10", 500000, Variant(100, 25), 0, 6,
                                                     0x24, 5)
    assert again.raw[0:7] == b"V02.10 "  # padded as the device pads it
    assert StatusReply.build().baud == 9600  # power-on default
    assert StatusReply.build().operating_mode == OperatingMode.ON_REQUEST
    assert len(s.encode()) == 160
    with pytest.raises(ConfigError, match="baud"):
        StatusReply.build(baud=115200)
    with pytest.raises(TypeError):
        StatusReply.build(no_such_field=1)


def test_baud_tables_agree():
    assert set(BAUD_CODES) == set(BAUD_WORDS) == {9600, 19200, 38400, 500000}
    for rate in BAUD_CODES:
        assert SwitchMode.baud(rate).baud_rate == rate
        assert StatusReply.build(baud=rate).baud == rate
    assert SwitchMode.stream_all().baud_rate is None
    with pytest.raises(ConfigError, match=r"baud must be one of 9600, 19200, 38400, 500000"):
        SwitchMode.baud(115200)


def test_request_metadata():
    assert SwitchMode.REPLY == 0xA0 and SwitchMode.TIMEOUT == 3.0
    assert WriteConfig.TIMEOUT == 15.0 and RequestStatus.TIMEOUT == 1.0
    assert Reset.REPLY == 0x91 and SetPermanentBaud.REPLY == 0xE6
    assert SwitchMode.installation().password == b"SICK_LMS"
    assert SetVariant.of("100/0.5") == SetVariant(100, 50)
    with pytest.raises(ConfigError):
        SwitchMode.installation(b"short")


# ------------------------------------------------------------------- bad input

@pytest.mark.parametrize("code,data", [
    (0xB1, bytes(151)),          # status block one short
    (0xA0, b""),                 # mode switched without result
    (0xBB, b"\x01\xb4\x00"),     # variant reply cut short
    (0xB0, b"\x69"),             # no count word
    (0xB0, bytes.fromhex("6941") + bytes(720)),  # 361 values promised, 360 sent
    (0xB0, bytes.fromhex("6941") + bytes(723)),  # one byte too many for either form
    (0xB0, bytes.fromhex("01c0") + bytes(2)),    # reserved units bits 11
    (0xF4, bytes(33)),
    (0xF7, b""),
    (0xB2, b"\x01"),
    (0xE6, b""),
])
def test_reply_that_does_not_fit_its_code_raises_protocol_error(code, data):
    with pytest.raises(ProtocolError):
        parse_reply(Telegram(0x80, code, data, 0x10))


@pytest.mark.parametrize("command,data", [
    (0x20, b""), (0x3B, b"\xb4\x00"), (0x77, bytes(10)), (0x31, b"\x00"), (0x66, b""),
])
def test_malformed_request_raises_protocol_error(command, data):
    with pytest.raises(ProtocolError):
        parse_request(Telegram(0x00, command, data))


def test_unknown_codes_are_kept():
    r = parse_reply(Telegram(0x80, 0xC4, b"\x01\x02", 0x11))
    assert r == UnknownReply(0xC4, b"\x01\x02", 0x11)
    assert r.to_telegram().encode() == Telegram(0x80, 0xC4, b"\x01\x02", 0x11).encode()
    q = parse_request(Telegram(0x00, 0x44, b"\x07"))
    assert q == UnknownRequest(0x44, b"\x07")
    assert q.encode() == Telegram(0x00, 0x44, b"\x07").encode()


def test_config_errors_are_value_errors_with_exit_code_2():
    with pytest.raises(ValueError) as info:
        ConfigBlock().replace(units=300)
    assert isinstance(info.value, ConfigError) and info.value.exit_code == 2


# ------------------------------------------------------------------ properties

@st.composite
def measured_values(draw) -> MeasuredValues:
    n = draw(st.integers(0, 401))
    values = draw(hnp.arrays(np.uint16, n))
    counters = draw(st.booleans())
    interlaced = draw(st.booleans())
    return MeasuredValues(
        values, draw(st.sampled_from(list(Units))),
        draw(st.integers(0, 3)) if interlaced else 0, interlaced,
        draw(st.integers(0, 255)) if counters else None,
        draw(st.integers(0, 255)) if counters else None,
    )


@settings(max_examples=200, deadline=None)
@given(mv=measured_values(), status=st.integers(0, 255), address=st.integers(0, 0x7F))
def test_measured_values_round_trip(mv, status, address):
    raw = mv.encode(address, status)
    assert len(raw) == 10 + 2 * len(mv.values) + 2 * (mv.scan_counter is not None)
    (t,) = TelegramDecoder(address=address).feed(raw)
    back = parse_reply(t)
    assert back == mv
    assert back.values.dtype == np.uint16
    assert t.status == status
    assert back.encode(address, status) == raw


config_blocks = st.builds(
    ConfigBlock,
    blanking=st.integers(0, 0xFFFF), stop_threshold=st.integers(0, 255),
    peak_threshold=st.integers(0, 255), availability=st.integers(0, 255),
    measuring_mode=st.integers(0, 255), units=st.integers(0, 255),
    temporary_field=st.integers(0, 255), subtractive_fields=st.integers(0, 255),
    multiple_evaluation=st.integers(0, 255), restart_mode=st.integers(0, 255),
    restart_time=st.integers(0, 255), multiple_evaluation_suppressed=st.integers(0, 255),
    contour_a=st.binary(min_size=5, max_size=5), contour_b=st.binary(min_size=5, max_size=5),
    contour_c=st.binary(min_size=5, max_size=5), pixel_evaluation=st.integers(0, 255),
    single_value_evaluation=st.integers(0, 255), restart_times_bc=st.integers(0, 0xFFFF),
    dazzle_multiple_evaluation=st.integers(0, 0xFFFF),
)


@settings(max_examples=200, deadline=None)
@given(block=config_blocks, raw=st.binary(min_size=34, max_size=34), flag=st.booleans())
def test_config_block_round_trips(block, raw, flag):
    assert ConfigBlock.from_bytes(block.to_bytes()) == block
    assert ConfigBlock.from_bytes(raw).to_bytes() == raw
    # Request and both replies carry the same block.
    for msg in (WriteConfig(block), ConfigReply(block), ConfigWritten(True, block)):
        t = decode_one(msg.encode())
        assert (parse_reply(t) if t.from_device else parse_request(t)) == msg
    changed = block.replace(realtime_indices=flag)
    assert changed.realtime_indices is flag
    assert changed.availability & ~0x02 == block.availability & ~0x02
    assert changed.replace(units=1).units == 1 and changed.units == block.units


@settings(max_examples=100, deadline=None)
@given(ok=st.booleans(), angle=st.integers(0, 0xFFFF), res=st.integers(0, 0xFFFF),
       errors=st.lists(st.tuples(st.integers(0, 255), st.integers(0, 255)), max_size=20),
       text=st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=40))
def test_small_replies_round_trip(ok, angle, res, errors, text):
    for msg in (VariantReply(ok, angle, res), ErrorsReply(tuple(errors)), ModeSwitched(ok),
                PermanentBaudReply(ok), TypeReply(text), PowerOn(text), ConfigWritten(ok)):
        assert parse_reply(decode_one(msg.encode())) == msg
