"""The CDR of LaserScan and MarkerArray, decoded by mcap-ros2-support (not scanlines' code) with
the official message definitions, field by field."""

import dataclasses
import math
import struct

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic

from driver.messages import MeasuredValues
from driver.scan import DeviceConfig, MeasuringMode, Reason, Units, decode_scan, encode_values
from mapping import extract_lines
from service.ros2.cdr import (
    ENCAPSULATION,
    MarkerStyle,
    encode_laser_scan,
    encode_marker_array,
    split_time,
)
from service.ros2.messages import LASER_SCAN, MARKER_ARRAY, schema_text

STAMP = 1765630000.123456789


def decoder(type_name):
    return generate_dynamic(type_name, schema_text(type_name))[type_name]


def room_scan(variant="180/0.5", units="mm", mode=MeasuringMode.DEFAULT, baud=500000):
    """A scan of a 4 x 3 m room (walls at y = 2 m, x = +-2 m) through the driver's own decoder,
    with one reading of each no-return reason."""
    config = DeviceConfig(variant=variant, units=units, measuring_mode=mode, baud=baud)
    angles = config.variant.angles()
    with np.errstate(divide="ignore"):
        wall_y = 2.0 / np.abs(np.sin(angles))
        wall_x = 2.0 / np.abs(np.cos(angles))
    ranges = np.minimum(wall_y, wall_x)
    reasons = np.zeros(len(ranges), dtype=np.uint16)
    for i, reason in enumerate([Reason.TOO_FAR, Reason.NO_MEASUREMENT, Reason.DAZZLE,
                                Reason.OPERATION_OVERFLOW, Reason.SNR_TOO_LOW, Reason.READ_ERROR]):
        reasons[40 + i] = reason
    words = encode_values(ranges, config, reasons=reasons)
    values = MeasuredValues(words, units=Units.parse(units))
    return decode_scan(values, config, timestamp=STAMP, sequence=7)


@pytest.mark.parametrize("variant, units, mode, baud, scan_time", [
    ("180/0.5", "mm", MeasuringMode.DEFAULT, 500000, 2 / 75),
    ("180/1", "cm", MeasuringMode.DEFAULT, 500000, 1 / 75),
    ("100/0.25", "mm", MeasuringMode.FIELDS_16M, 500000, 4 / 75),
    ("180/0.5", "mm", MeasuringMode.DEFAULT, 38400, 16 / 75),  # one telegram every 213 ms
])
def test_laser_scan_decodes_field_by_field(variant, units, mode, baud, scan_time):
    scan = room_scan(variant, units, mode, baud)
    data = encode_laser_scan(scan, frame_id="front_laser")
    assert data[:4] == ENCAPSULATION
    msg = decoder(LASER_SCAN)(data)
    sec, nanosec = split_time(STAMP)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (sec, nanosec)
    assert sec == 1765630000 and abs(sec + nanosec * 1e-9 - STAMP) < 1e-6
    assert msg.header.frame_id == "front_laser"
    fov = math.radians(scan.config.variant.angle)
    step = math.radians(scan.config.variant.resolution / 100)
    assert msg.angle_min == pytest.approx(-fov / 2, abs=1e-6)
    assert msg.angle_max == pytest.approx(fov / 2, abs=1e-6)
    assert msg.angle_increment == pytest.approx(step, rel=1e-6)
    assert msg.time_increment == pytest.approx(step / (2 * math.pi) / 75, rel=1e-6)
    assert msg.scan_time == pytest.approx(scan_time, rel=1e-6)
    metres = 0.01 if units == "cm" else 0.001
    assert msg.range_min == pytest.approx(metres)
    assert msg.range_max == pytest.approx(mode.max_value * metres, rel=1e-6)
    ranges = np.asarray(msg.ranges, dtype=np.float32)
    assert len(ranges) == scan.config.variant.n_values
    ok = scan.reasons == Reason.OK
    np.testing.assert_array_equal(ranges[ok], scan.ranges[ok].astype(np.float32))
    assert np.isposinf(ranges[40]) and np.isposinf(ranges[41])  # too far, no measurement
    assert np.isnan(ranges[42:46]).all()  # dazzle, overflow, SNR too low, read error
    assert ok.sum() == len(ranges) - 6
    assert list(msg.intensities) == []


def test_a_reading_straight_ahead_is_on_the_ros_x_axis():
    scan = room_scan("180/1")
    msg = decoder(LASER_SCAN)(encode_laser_scan(scan))
    ahead = round((0 - msg.angle_min) / msg.angle_increment)
    assert msg.angle_min + ahead * msg.angle_increment == pytest.approx(0, abs=1e-6)
    assert msg.ranges[ahead] == pytest.approx(2.0, abs=1e-3)  # the wall 2 m in front


def test_marker_array_decodes_field_by_field():
    scan = room_scan("180/0.5")
    lines = extract_lines(scan.ranges, scan.angles, "iepf", seed=1)
    assert len(lines) >= 3
    style = MarkerStyle(frame_id="laser", ns="scanlines", width=0.05, color=(0.1, 0.2, 0.3, 0.9),
                        lifetime=1.5)
    msg = decoder(MARKER_ARRAY)(encode_marker_array(scan, lines, style))
    first, *markers = msg.markers
    assert (first.action, first.ns, first.header.frame_id) == (3, "scanlines", "laser")  # DELETEALL
    assert len(markers) == len(lines)
    sec, nanosec = split_time(STAMP)
    for line_id, (marker, line) in enumerate(zip(markers, lines, strict=True)):
        assert (marker.header.stamp.sec, marker.header.stamp.nanosec) == (sec, nanosec)
        assert marker.header.frame_id == "laser" and marker.ns == "scanlines"
        assert (marker.id, marker.type, marker.action) == (line_id, 5, 0)  # LINE_LIST, ADD
        p, q = marker.pose.position, marker.pose.orientation
        assert (p.x, p.y, p.z, q.x, q.y, q.z, q.w) == (0, 0, 0, 0, 0, 0, 1)
        assert (marker.scale.x, marker.scale.y, marker.scale.z) == (0.05, 0, 0)
        c = marker.color
        assert (c.r, c.g, c.b, c.a) == pytest.approx((0.1, 0.2, 0.3, 0.9))
        assert (marker.lifetime.sec, marker.lifetime.nanosec) == (1, 500_000_000)
        assert marker.frame_locked is False
        got = np.array([(pt.x, pt.y, pt.z) for pt in marker.points])
        want = np.array([(end[1], -end[0], 0.0) for s in line.segments for end in (s.start, s.end)])
        np.testing.assert_array_equal(got, want)
        assert len(got) == 2 * len(line.segments)
        assert list(marker.colors) == [] and list(marker.uv_coordinates) == []
        assert marker.texture_resource == "" and marker.text == "" and marker.mesh_resource == ""
        assert marker.texture.format == "" and list(marker.texture.data) == []
        assert marker.mesh_file.filename == "" and list(marker.mesh_file.data) == []
        assert marker.mesh_use_embedded_materials is False


def test_no_lines_is_only_the_deleteall():
    msg = decoder(MARKER_ARRAY)(encode_marker_array(room_scan(), []))
    assert [m.action for m in msg.markers] == [3]


def test_unknown_stamp_is_zero():
    assert split_time(float("nan")) == (0, 0)
    assert split_time(1.9999999999) == (2, 0)


def test_interlaced_partial_and_subrange_angles():
    config = DeviceConfig(variant="180/0.5", baud=500000)
    partial = decode_scan(MeasuredValues(np.full(180, 1000, dtype=np.uint16), partial=2,
                                         interlaced=True), config, timestamp=STAMP)
    msg = decoder(LASER_SCAN)(encode_laser_scan(partial))
    assert msg.angle_min == pytest.approx(math.radians(0.5) - math.pi / 2, abs=1e-6)
    assert msg.angle_increment == pytest.approx(math.radians(1.0), rel=1e-6)
    assert msg.angle_max == pytest.approx(msg.angle_min + 179 * msg.angle_increment, abs=1e-5)
    assert msg.scan_time == pytest.approx(1 / 75, rel=1e-6)  # one revolution per partial
    assert list(msg.ranges) == [1.0] * 180

    full = room_scan("180/0.5")
    sub = dataclasses.replace(full, ranges=full.ranges[161:202], angles=full.angles[161:202],
                              reasons=full.reasons[161:202], flags=full.flags[161:202], first=161)
    msg = decoder(LASER_SCAN)(encode_laser_scan(sub))
    assert msg.angle_min == pytest.approx(math.radians(80.5) - math.pi / 2, abs=1e-6)
    assert msg.angle_max == pytest.approx(math.radians(100.5) - math.pi / 2, abs=1e-6)
    assert len(msg.ranges) == 41


def test_laser_scan_bytes_equal_the_field_by_field_writer():
    """encode_laser_scan caches what is the same for every scan of a stream; the bytes
    stay those of writing every field in .msg order."""
    from service.ros2.cdr import CdrWriter, laser_scan_fields, ros_ranges

    for scan in (room_scan("180/0.5"), room_scan("100/0.25", "cm"),
                 dataclasses.replace(room_scan("180/1"), timestamp=float("nan"))):
        f = laser_scan_fields(scan)
        w = CdrWriter()
        w.header(scan.timestamp, "base_laser")
        for value in (f.angle_min, f.angle_max, f.angle_increment, f.time_increment,
                      f.scan_time, f.range_min, f.range_max):
            w.pack(struct.Struct("<f"), value, alignment=4)
        w.array(ros_ranges(scan), "<f4")
        w.uint32(0)
        assert encode_laser_scan(scan, "base_laser") == w.bytes()


def _reference_marker_array(scan, lines, style):
    """Every Marker field written in .msg order with CdrWriter (what encode_marker_array's
    cached layout must equal)."""
    from service.ros2.cdr import CdrWriter, segment_points

    w = CdrWriter()
    w.uint32(1 + len(lines))
    for marker_id, kind, action, points in [(0, 0, 3, None)] + [
            (i, 5, 0, segment_points(line)) for i, line in enumerate(lines)]:
        w.header(scan.timestamp, style.frame_id)
        w.string(style.ns)
        for value in (marker_id, kind, action):
            w.pack(struct.Struct("<i"), value, alignment=4)
        for value in (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, style.width, 0.0, 0.0):
            w.pack(struct.Struct("<d"), value, alignment=8)
        for value in style.color:
            w.pack(struct.Struct("<f"), value, alignment=4)
        w.time(style.lifetime)
        w.boolean(False)
        if points is None:
            w.uint32(0)
        else:
            w.array(points, "<f8")
        w.uint32(0)
        w.string("")
        w.header(0.0, "")
        w.string("")
        w.uint32(0)
        w.uint32(0)
        w.string("")
        w.string("")
        w.string("")
        w.uint32(0)
        w.boolean(False)
    return w.bytes()


@pytest.mark.parametrize("frame_id, ns", [("laser", "scanlines"), ("l", "n"), ("base_laser", "ab"),
                                          ("front/laser", "scanlines_lines")])
def test_marker_array_bytes_equal_the_field_by_field_writer(frame_id, ns):
    scan = room_scan("180/0.5")
    lines = extract_lines(scan.ranges, scan.angles, "iepf", seed=1)
    style = MarkerStyle(frame_id=frame_id, ns=ns, width=0.05, color=(0.1, 0.2, 0.3, 0.9))
    for some in (lines, lines[:1], []):
        assert encode_marker_array(scan, some, style) == _reference_marker_array(scan, some, style)
