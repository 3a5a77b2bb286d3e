"""Value words to scans and back: variants, measuring modes, no-return codes, the
real recordings."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from driver.errors import ConfigError, ProtocolError
from driver.framing import TelegramDecoder
from driver.messages import MeasuredValues, parse_reply
from driver.scan import (
    VARIANTS,
    DeviceConfig,
    MeasuringMode,
    Reason,
    Scan,
    Units,
    Variant,
    decode_scan,
    encode_values,
)

pytestmark = pytest.mark.timeout(120)

DISTANCE_MODES = [m for m in MeasuringMode if m.has_distances]
NO_RETURN = [r for r in Reason if r is not Reason.OK]
HALF_DEGREE = Variant(180, 50)


# --------------------------------------------------------------------- variant

@pytest.mark.parametrize("text,angle,res,n", [
    ("180/1", 180, 100, 181), ("180/0.5", 180, 50, 361), ("100/1", 100, 100, 101),
    ("100/0.5", 100, 50, 201), ("100/0.25", 100, 25, 401), (" 180 / .5 ", 180, 50, 361),
    ("180/1.0", 180, 100, 181),
])
def test_variant_parse(text, angle, res, n):
    v = Variant.parse(text)
    assert (v.angle, v.resolution, v.n_values) == (angle, res, n)
    assert Variant.parse(str(v)) == v
    assert Variant.from_n_values(n) == v


@pytest.mark.parametrize("text", ["180/0.25", "90/0.5", "180", "180/0.3", "", "abc/def", "360/1"])
def test_variant_parse_rejects_with_the_accepted_values(text):
    with pytest.raises(ConfigError) as info:
        Variant.parse(text)
    msg = str(info.value)
    assert "variant" in msg and "180/1, 180/0.5, 100/1, 100/0.5, 100/0.25" in msg
    assert repr(text) in msg
    assert info.value.exit_code == 2 and isinstance(info.value, ValueError)


def test_variant_angles_follow_the_scan_frame():
    full = Variant(180, 50).angles()
    assert len(full) == 361
    assert full[0] == 0.0 and full[-1] == pytest.approx(math.pi)
    assert full[180] == pytest.approx(math.pi / 2)  # straight ahead
    assert np.allclose(np.diff(full), math.radians(0.5))
    narrow = Variant(100, 25).angles()
    assert narrow[0] == pytest.approx(math.radians(40))
    assert narrow[-1] == pytest.approx(math.radians(140))
    assert Variant(100, 25).start_angle == pytest.approx(math.radians(40))
    assert Variant(100, 25).step == pytest.approx(math.radians(0.25))
    with pytest.raises(ValueError):
        full[0] = 1.0  # shared between scans, so read-only
    for angle, res in VARIANTS:
        v = Variant(angle, res)
        assert len(v.angles()) == v.n_values


def test_units_and_modes():
    assert Units.parse("MM") is Units.MM and Units.parse("cm") is Units.CM
    assert Units.parse(1) is Units.MM and str(Units.CM) == "cm"
    with pytest.raises(ConfigError, match=r"units must be one of: mm, cm \(got 'inch'\)"):
        Units.parse("inch")
    assert [MeasuringMode(m).distance_bits for m in (0, 1, 2, 3, 4, 5, 6)] == \
        [13, 13, 13, 14, 14, 15, 15]
    assert MeasuringMode(0).too_far_code == 0x1FF7
    assert MeasuringMode(4).too_far_code == 0x3FF7
    assert MeasuringMode(6).too_far_code == 0x7FF7
    assert MeasuringMode(0).max_range(Units.CM) == pytest.approx(81.82)
    assert MeasuringMode(4).max_range(Units.MM) == pytest.approx(16.374)
    assert MeasuringMode(0).flag_names == ("field_a", "field_b", "dazzle")
    assert MeasuringMode.parse("0x04") is MeasuringMode.FIELDS_16M
    with pytest.raises(ConfigError, match="measuring mode must be one of"):
        MeasuringMode.parse(7)
    assert Reason.DAZZLE.code(MeasuringMode.FIELDS_16M) == 0x3FFE
    assert Reason.TOO_FAR.code(MeasuringMode.FIELD_A_32M) == 0x7FF7
    assert DeviceConfig(variant="100/1", units="cm", measuring_mode=4).variant == Variant(100, 100)
    with pytest.raises(ConfigError):
        DeviceConfig(units="furlong")


# -------------------------------------------------------------------- decoding

def config_for(mode=0, units=Units.MM, variant=HALF_DEGREE, **kw) -> DeviceConfig:
    return DeviceConfig(variant=variant, units=units, measuring_mode=mode, **kw)


@pytest.mark.parametrize("mode", DISTANCE_MODES, ids=lambda m: m.name)
def test_every_no_return_code_becomes_nan_with_its_reason(mode):
    n = 181
    words = np.full(n, 1234, dtype=np.uint16)
    codes = {1 + i: r for i, r in enumerate(NO_RETURN)}
    for i, r in codes.items():
        words[i] = r.code(mode)
    if mode.flag_bits:  # flags stay readable on codes and distances alike
        words[100] |= 1 << mode.distance_bits
        words[1] |= 1 << 15
    mv = MeasuredValues(words, Units.MM)
    scan = decode_scan(mv, config_for(mode, variant=Variant(180, 100)), 12.5, 7)
    for i, r in codes.items():
        assert math.isnan(scan.ranges[i]) and scan.reasons[i] == r
    others = np.setdiff1d(np.arange(n), list(codes))
    assert np.all(scan.ranges[others] == pytest.approx(1.234))
    assert np.all(scan.reasons[others] == Reason.OK)
    assert scan.valid.sum() == n - len(codes)
    if mode.flag_bits:
        assert scan.flags[100] == 1 and scan.flags[1] == 1 << (mode.flag_bits - 1)
        assert scan.flags.sum() == scan.flags[100] + scan.flags[1]
    assert (scan.timestamp, scan.sequence, scan.partial) == (12.5, 7, None)


def test_the_largest_distance_is_a_range_and_the_next_word_is_too_far():
    for mode in DISTANCE_MODES:
        words = np.array([mode.max_value, mode.too_far_code] + [0] * 179, dtype=np.uint16)
        scan = decode_scan(MeasuredValues(words, Units.CM), config_for(mode, Units.CM,
                                                                       Variant(180, 100)))
        assert scan.ranges[0] == pytest.approx(mode.max_value * 0.01)
        assert math.isnan(scan.ranges[1]) and scan.reasons[1] == Reason.TOO_FAR


def test_undocumented_codes_count_as_too_far():
    words = np.array([0x1FF8, 0x1FF9, 0x1FFC] + [5] * 178, dtype=np.uint16)
    scan = decode_scan(MeasuredValues(words), config_for(0, variant=Variant(180, 100)))
    assert np.all(np.isnan(scan.ranges[:3])) and np.all(scan.reasons[:3] == Reason.TOO_FAR)


def test_decode_checks_the_value_count_and_keeps_counters_and_partials():
    with pytest.raises(ProtocolError, match="361 values, but variant 180/1 has 181"):
        decode_scan(MeasuredValues(np.zeros(361, np.uint16)), config_for(variant=Variant(180, 100)))
    mv = MeasuredValues(np.full(181, 1000, np.uint16), Units.CM, 0, False, 17, 200)
    scan = decode_scan(mv, config_for(variant=Variant(180, 100), realtime_indices=True))
    assert (scan.scan_counter, scan.telegram_counter) == (17, 200)
    # The count word's units win over a stale configuration.
    assert scan.config.units is Units.CM and scan.ranges[0] == pytest.approx(10.0)
    # An interlaced partial: a 180 deg field in 1 deg steps, offset by partial x 0.25 deg.
    part = MeasuredValues(np.full(180, 500, np.uint16), Units.MM, 3, True)
    scan = decode_scan(part, config_for(variant=Variant(180, 50)))
    assert scan.partial == 3 and len(scan) == 180
    assert scan.angles[0] == pytest.approx(math.radians(0.75))
    assert np.allclose(np.diff(scan.angles), math.radians(1))


def test_reflectivity_mode_is_refused():
    with pytest.raises(ConfigError, match="REFLECTIVITY"):
        decode_scan(MeasuredValues(np.zeros(361, np.uint16)), config_for(0x3F))


def test_points_follow_the_scan_frame():
    words = np.full(181, 0x1FFF, np.uint16)
    words[0], words[90], words[180] = 1000, 2000, 3000
    scan = decode_scan(MeasuredValues(words), config_for(variant=Variant(180, 100)))
    pts = scan.points()
    assert pts[0] == pytest.approx([1.0, 0.0])       # right of the device
    assert pts[90] == pytest.approx([0.0, 2.0], abs=1e-12)  # straight ahead
    assert pts[180] == pytest.approx([-3.0, 0.0], abs=1e-12)
    assert np.isnan(pts[1]).all()


# ------------------------------------------------------------ real recordings

def test_real_732_byte_scan(shared_data):
    raw = (shared_data / "lms2xx-b0-361-mm.bin").read_bytes()
    (t,) = TelegramDecoder().feed(raw)
    scan = decode_scan(parse_reply(t), DeviceConfig(), timestamp=1.0, sequence=1)
    assert isinstance(scan, Scan) and len(scan) == 361 and t.status == 0x10
    assert scan.config.units is Units.MM
    assert scan.ranges[:3] == pytest.approx([2.251, 2.251, 2.242])
    assert scan.valid.all()
    assert np.min(scan.ranges) > 0.3 and np.max(scan.ranges) < 8.0
    # Bit 13 in measuring mode 00h is "field A": set exactly on the near readings
    # (an object inside the protective field), never on far ones.
    field_a = (scan.flags & 1).astype(bool)
    assert 50 < field_a.sum() < 120
    assert np.max(scan.ranges[field_a]) < 1.0 < np.min(scan.ranges[~field_a])
    assert np.array_equal(encode_values(scan.ranges, scan.config, scan.reasons, scan.flags),
                          parse_reply(t).values)


@pytest.fixture(scope="module")
def real_stream_scans(shared_data):
    events = TelegramDecoder().feed((shared_data / "lms200-real-38400.bin").read_bytes())
    values = [parse_reply(t) for t in events if t.command == 0xB0]
    (status,) = {parse_reply(t).measuring_mode for t in events if t.command == 0xB1}
    return values, status


def test_real_stream_decodes_to_plausible_ranges(real_stream_scans):
    values, status_mode = real_stream_scans
    assert len(values) == 227 and status_mode == 0x04
    cfg = DeviceConfig(measuring_mode=status_mode, baud=38400)
    scans = [decode_scan(v, cfg, timestamp=i * 0.2, sequence=i) for i, v in enumerate(values)]
    ranges = np.array([s.ranges for s in scans])
    reasons = np.array([s.reasons for s in scans])
    assert ranges.shape == (227, 361)
    valid = ~np.isnan(ranges)
    assert np.array_equal(valid, reasons == Reason.OK)
    assert valid.mean() > 0.99
    assert set(np.unique(reasons)) <= {Reason.OK, Reason.NO_MEASUREMENT, Reason.SNR_TOO_LOW,
                                       Reason.OPERATION_OVERFLOW}
    # An LMS200 sees nothing nearer than about 0.1 m; in 16 m mode a room gives up to ~10 m.
    assert np.nanmin(ranges) > 0.1 and np.nanmax(ranges) < 12.0
    # Readings beyond 8.191 m exist: only the 14-bit mode the device reported can say so.
    assert (ranges > 8.191).sum() > 500
    # Scans are consecutive views of one place: most readings barely change scan to scan.
    assert np.nanmedian(np.abs(np.diff(ranges, axis=0))) < 0.05
    assert np.all(np.array([s.flags for s in scans]) == 0)


def test_real_stream_needs_the_reported_measuring_mode(real_stream_scans):
    values, _ = real_stream_scans

    def jumps(mode):
        r = np.array([decode_scan(v, DeviceConfig(measuring_mode=mode)).ranges for v in values])
        return int(np.nansum(np.abs(np.diff(r, axis=1)) > 4.0))

    # Read with the 13-bit default mode, far walls wrap to near ranges: more jumps.
    assert jumps(0x04) < jumps(0x00)


# ------------------------------------------------------------------ encoding

def test_encode_values_edge_cases():
    cfg = config_for(0)
    words = encode_values([1.0, math.nan, 9.0, math.inf, -0.5, 8.1824, 8.1826], cfg)
    assert list(words) == [1000, 0x1FFF, 0x1FF7, 0x1FF7, 0, 0x1FF6, 0x1FF7]
    words = encode_values([1.0, 2.0, math.nan], cfg, reasons=[Reason.DAZZLE, Reason.OK, Reason.OK],
                          flags=[0b100, 0b011, 0])
    assert list(words) == [0x1FFE | 0x8000, 2000 | 0x6000, 0x1FFF]
    words = encode_values([20.0, math.nan], config_for(4), reasons=[0, Reason.SNR_TOO_LOW])
    assert list(words) == [0x3FF7, 0x3FFB]
    assert encode_values([1.0], config_for(0, Units.CM))[0] == 100
    assert encode_values(np.empty(0), cfg).dtype == np.uint16


@st.composite
def ranges_and_reasons(draw):
    mode = draw(st.sampled_from(DISTANCE_MODES))
    units = draw(st.sampled_from(list(Units)))
    variant = draw(st.sampled_from([Variant(a, r) for a, r in VARIANTS]))
    n = variant.n_values
    top = mode.max_range(units)
    ranges = draw(hnp.arrays(np.float64, n, elements=st.floats(0.0, top)))
    reasons = draw(hnp.arrays(np.uint16, n, elements=st.sampled_from([int(r) for r in Reason])))
    flags = draw(hnp.arrays(np.uint8, n, elements=st.integers(0, (1 << mode.flag_bits) - 1)))
    return config_for(mode, units, variant), ranges, reasons, flags


@settings(max_examples=150, deadline=None)
@given(case=ranges_and_reasons(), realtime=st.booleans())
def test_encode_then_decode_is_identity_up_to_rounding(case, realtime):
    cfg, ranges, reasons, flags = case
    words = encode_values(ranges, cfg, reasons, flags)
    counters = (3, 4) if realtime else (None, None)
    mv = MeasuredValues(words, cfg.units, 0, False, *counters)
    back = parse_reply(TelegramDecoder().feed(mv.encode())[0])
    scan = decode_scan(back, cfg)
    assert np.array_equal(scan.reasons, reasons)
    assert np.array_equal(scan.flags, flags)
    ok = reasons == Reason.OK
    assert np.all(np.isnan(scan.ranges[~ok]))
    assert np.allclose(scan.ranges[ok], ranges[ok], rtol=0, atol=cfg.units.metres / 2 + 1e-12)
    assert (scan.scan_counter, scan.telegram_counter) == counters
