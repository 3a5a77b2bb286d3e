"""CDR encoding of the ROS 2 messages scanlines publishes, without ROS.

The layout is plain CDR (XCDR1) little-endian as Fast-CDR writes it for ROS 2: a
4-byte encapsulation header ``00 01 00 00`` (CDR_LE), then the fields in their
``.msg`` order (:mod:`service.ros2.messages`), each primitive aligned to its own
size counted from the end of the header (float64 and int64 to 8), a string as a
uint32 length that counts its terminating NUL, the UTF-8 bytes and the NUL, a
sequence as a uint32 count and its elements, a nested message inline.

Frames: the LMS's scan frame has angle 0 to the device's right and pi/2 straight
ahead (:mod:`driver.scan`); ROS (REP 103) wants x forward, so the messages use the
scan frame turned by :data:`ROS_ANGLE_OFFSET` (-pi/2): a 180 deg scan spans
-pi/2..pi/2 and a point (x, y) of the scan frame is (y, -x) in the ROS frame. Times
in seconds, lengths in metres, angles in radians.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from driver.scan import DeviceConfig, Reason, Scan, Units
from driver.timing import REVOLUTION, delivery_interval, scan_period, scan_telegram_size

#: CDR_LE: plain CDR, little-endian, no options.
ENCAPSULATION = b"\x00\x01\x00\x00"
#: Scan-frame angle -> ROS laser-frame angle (x forward, y left), radians.
ROS_ANGLE_OFFSET = -math.pi / 2
#: visualization_msgs/msg/Marker constants.
LINE_LIST, ADD, DELETEALL = 5, 0, 3


class CdrWriter:
    """Appends CDR little-endian values to a buffer that starts with the encapsulation
    header; :meth:`bytes` is the message."""

    __slots__ = ("buf",)

    def __init__(self) -> None:
        self.buf = bytearray(ENCAPSULATION)

    def align(self, size: int) -> None:
        pad = -(len(self.buf) - len(ENCAPSULATION)) % size
        if pad:
            self.buf += b"\x00" * pad

    def pack(self, fmt: struct.Struct, *values: Any, alignment: int) -> None:
        """``values`` packed by ``fmt`` (little-endian, no padding inside) after aligning
        to ``alignment``: for runs of fields of one size, such as a Time or a Pose."""
        self.align(alignment)
        self.buf += fmt.pack(*values)

    def uint32(self, value: int) -> None:
        self.pack(_U32, value, alignment=4)

    def boolean(self, value: bool) -> None:
        self.buf.append(1 if value else 0)

    def string(self, text: str) -> None:
        data = text.encode("utf-8")
        self.uint32(len(data) + 1)
        self.buf += data
        self.buf.append(0)

    def array(self, values: np.ndarray, dtype: str) -> None:
        """A sequence of primitives: its length, then ``values`` as ``dtype`` (``"<f4"``,
        ``"<f8"``...) in one copy; a 2-D array is a sequence of its rows (a Point[] is
        an (n, 3) float64 array)."""
        values = np.ascontiguousarray(values, dtype=dtype)
        self.uint32(len(values))
        if values.size:
            self.align(values.dtype.itemsize)
            self.buf += values.tobytes()

    def time(self, seconds: float) -> None:
        """A builtin_interfaces Time or Duration from seconds (0 when not finite)."""
        self.pack(_TIME, *split_time(seconds), alignment=4)

    def header(self, stamp: float, frame_id: str) -> None:
        self.time(stamp)
        self.string(frame_id)

    def bytes(self) -> bytes:
        return bytes(self.buf)


_U32 = struct.Struct("<I")
_TIME = struct.Struct("<iI")
_F32x7 = struct.Struct("<7f")
_I32x3 = struct.Struct("<3i")
_POSE_SCALE = struct.Struct("<10d")
_F32x4 = struct.Struct("<4f")


def split_time(seconds: float) -> tuple[int, int]:
    """``(sec, nanosec)`` of a time in seconds, nanosec in [0, 1e9); (0, 0) if not finite."""
    if not math.isfinite(seconds):
        return 0, 0
    sec = math.floor(seconds)
    nanosec = round((seconds - sec) * 1e9)  # the fraction is exact in float64
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return int(sec), int(nanosec)


# ------------------------------------------------------------------- LaserScan

@dataclass(frozen=True, slots=True)
class LaserScanFields:
    """The scalar fields of a LaserScan. Radians, seconds, metres."""

    angle_min: float
    angle_max: float
    angle_increment: float
    time_increment: float
    scan_time: float
    range_min: float
    range_max: float


def laser_scan_fields(scan: Scan) -> LaserScanFields:
    """:func:`scan_fields` of ``scan``'s configuration, size and first angle (the same for
    every scan of a stream, so computed once per stream)."""
    n = len(scan.ranges)
    return scan_fields(scan.config, n, scan.partial is not None, scan.first, scan.means,
                       float(scan.angles[0]) if n else None)


@lru_cache(maxsize=64)
def scan_fields(config: DeviceConfig, n: int, interlaced: bool, first: int, means: int,
                first_angle: float | None) -> LaserScanFields:
    """Angles, timing and range limits of ``scan`` as a LaserScan states them.

    Angles from the scan's own beam angles (variant, sub-range or interlaced partial) in
    the ROS frame; ``time_increment`` the mirror's time from one beam angle to the next
    (1/75 s per revolution; with 0.5 and 0.25 deg neighbours come from different
    revolutions, which LaserScan cannot say); ``scan_time`` the time between delivered
    scans at the configured rate (:func:`driver.timing.delivery_interval`: 213 ms at
    38400 Bd 180/0.5, 26.7 ms at 500 kBd); ``range_min`` one count of the units,
    ``range_max`` the measuring mode's largest distance in those units."""
    increment = math.radians(1.0) if interlaced else config.variant.step
    angle_min = first_angle + ROS_ANGLE_OFFSET if n else ROS_ANGLE_OFFSET
    subrange = None
    if not interlaced and n != config.variant.n_values:
        subrange = (first + 1, first + n)
    size = scan_telegram_size(n if interlaced else config.variant.n_values, subrange,
                              means, config.realtime_indices)
    period = scan_period(config.variant.resolution, interlaced=interlaced, means=means)
    units = Units(config.units)
    return LaserScanFields(
        angle_min=angle_min,
        angle_max=angle_min + max(n - 1, 0) * increment,
        angle_increment=increment,
        time_increment=REVOLUTION * increment / (2 * math.pi),
        scan_time=delivery_interval(size, period, config.baud),
        range_min=units.metres,
        range_max=config.measuring_mode.max_range(units),
    )


#: Reasons that mean nothing was seen in range: +inf by REP 117 (the others, a reading
#: that failed, are NaN).
NOTHING_IN_RANGE = (Reason.TOO_FAR, Reason.NO_MEASUREMENT)


def ros_ranges(scan: Scan) -> np.ndarray:
    """float32 ranges per REP 117: metres, +inf for "too far" and "no measurement" (no
    echo), NaN for dazzle, overflow, low SNR and read errors."""
    ranges = scan.ranges.astype(np.float32)
    reasons = scan.reasons
    if reasons.any():  # Reason.OK is 0; (np.isin costs more than the rest of the message)
        ranges[reasons != Reason.OK] = np.nan
        ranges[(reasons == NOTHING_IN_RANGE[0]) | (reasons == NOTHING_IN_RANGE[1])] = np.inf
    return ranges


def encode_laser_scan(scan: Scan, frame_id: str = "laser") -> bytes:
    """The CDR of a ``sensor_msgs/msg/LaserScan`` of ``scan``: stamp its host timestamp,
    ``frame_id``, fields from :func:`laser_scan_fields`, ranges from :func:`ros_ranges`,
    no intensities. Everything between the stamp and the ranges is the same for every
    scan of a stream (:func:`_laser_scan_middle`, computed once): per scan only the stamp
    and the ranges are encoded."""
    ranges = ros_ranges(scan)
    middle = _laser_scan_middle(frame_id, laser_scan_fields(scan), len(ranges))
    return b"".join((ENCAPSULATION, _TIME.pack(*split_time(scan.timestamp)), middle,
                     ranges.tobytes(), _NO_INTENSITIES))


#: An empty intensities sequence (its uint32 count, 4-aligned after float32 ranges).
_NO_INTENSITIES = b"\x00\x00\x00\x00"


@lru_cache(maxsize=64)
def _laser_scan_middle(frame_id: str, f: LaserScanFields, n: int) -> bytes:
    """The LaserScan's bytes after the stamp and before the range values: ``frame_id``,
    the seven float32 fields, the ranges' count (the values then need no padding)."""
    w = CdrWriter()
    w.time(0.0)
    start = len(w.buf)
    w.string(frame_id)
    w.pack(_F32x7, f.angle_min, f.angle_max, f.angle_increment, f.time_increment,
           f.scan_time, f.range_min, f.range_max, alignment=4)
    w.uint32(n)
    return bytes(w.buf[start:])


# ------------------------------------------------------------------ MarkerArray

@dataclass(frozen=True, slots=True)
class MarkerStyle:
    """How the lines look in rviz2 / Foxglove: ``ns`` the markers' namespace, ``width``
    the line width (scale.x, metres), ``color`` RGBA in 0..1, ``lifetime`` seconds a
    marker lasts without an update (0 = forever)."""

    frame_id: str = "laser"
    ns: str = "scanlines"
    width: float = 0.03
    color: tuple[float, float, float, float] = (1.0, 0.55, 0.0, 1.0)
    lifetime: float = 1.0


def segment_points(line: Any) -> np.ndarray:
    """(2 k, 3) float64 end points of a line's k segments in the ROS frame, pairwise as a
    LINE_LIST draws them (z = 0)."""
    segments = getattr(line, "segments", None) or ()
    if segments:
        ends = np.array([(s.start, s.end) for s in segments], dtype=np.float64).reshape(-1, 2)
    else:
        ends = np.array([line.start, line.end], dtype=np.float64)
    points = np.zeros((len(ends), 3))
    points[:, 0] = ends[:, 1]   # ROS x = scan-frame y (forward)
    points[:, 1] = -ends[:, 0]  # ROS y = -scan-frame x (left)
    return points


@lru_cache(maxsize=32)
def _marker_layout(style: MarkerStyle, phase: int) -> tuple[bytes, bytes, bytes, bytes]:
    """The constant bytes of a Marker in ``style`` that starts ``phase`` bytes (mod 8)
    after the encapsulation header: (padding before the stamp, frame_id and ns after it,
    pose to frame_locked after id/type/action, padding between the points' count and the
    points). Fields in ``.msg`` order, each aligned as :class:`CdrWriter` aligns it."""
    w = CdrWriter()
    w.buf += b"\x00" * phase
    mark = len(w.buf)
    w.align(4)
    before_stamp = bytes(w.buf[mark:])
    w.time(0.0)
    mark = len(w.buf)
    w.string(style.frame_id)
    w.string(style.ns)
    w.align(4)
    names = bytes(w.buf[mark:])
    w.pack(_I32x3, 0, 0, 0, alignment=4)
    mark = len(w.buf)
    # pose (position 0, orientation identity), scale (x = line width)
    w.pack(_POSE_SCALE, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, style.width, 0.0, 0.0, alignment=8)
    w.pack(_F32x4, *style.color, alignment=4)
    w.time(style.lifetime)
    w.boolean(False)  # frame_locked
    w.align(4)
    look = bytes(w.buf[mark:])
    w.uint32(0)  # the points' count
    mark = len(w.buf)
    w.align(8)
    return before_stamp, names, look, bytes(w.buf[mark:])


def _marker_tail() -> bytes:
    """A Marker's bytes after its points, the same at any 4-aligned start (no field in
    them is aligned to 8): colors, texture_resource, texture, uv_coordinates, text,
    mesh_resource, mesh_file, mesh_use_embedded_materials."""
    w = CdrWriter()
    w.uint32(0)  # colors
    w.string("")  # texture_resource
    w.header(0.0, "")  # texture: CompressedImage header, format, data
    w.string("")
    w.uint32(0)
    w.uint32(0)  # uv_coordinates
    w.string("")  # text
    w.string("")  # mesh_resource
    w.string("")  # mesh_file: filename, data
    w.uint32(0)
    w.boolean(False)  # mesh_use_embedded_materials
    return bytes(w.buf[len(ENCAPSULATION):])


_MARKER_TAIL = _marker_tail()


#: One LINE_LIST segment: two geometry_msgs/Point (x, y, z float64).
_SEGMENT = struct.Struct("<6d")


def _segment_bytes(line: Any) -> tuple[int, bytes]:
    """(number of points, their float64 bytes) of :func:`segment_points`, packed straight
    from the end points (a handful per line: cheaper than building arrays)."""
    segments = getattr(line, "segments", None) or ()
    ends = [(s.start, s.end) for s in segments] if segments else [(line.start, line.end)]
    # ROS (x, y) = scan-frame (y, -x)
    return 2 * len(ends), b"".join(_SEGMENT.pack(float(a[1]), -float(a[0]), 0.0,
                                                 float(b[1]), -float(b[0]), 0.0)
                                   for a, b in ends)


def _marker(w: CdrWriter, stamp: bytes, style: MarkerStyle, marker_id: int, kind: int,
            action: int, points: tuple[int, bytes] | None) -> None:
    """One Marker from the cached constant bytes of ``style``; ``stamp`` the packed Time,
    ``points`` (count, float64 bytes) as :func:`_segment_bytes` gives them, or None."""
    before_stamp, names, look, before_points = _marker_layout(
        style, (len(w.buf) - len(ENCAPSULATION)) % 8)
    buf = w.buf
    buf += before_stamp
    buf += stamp
    buf += names
    buf += _I32x3.pack(marker_id, kind, action)
    buf += look
    if points is None or not points[0]:
        buf += _U32.pack(0)
    else:
        buf += _U32.pack(points[0])
        buf += before_points
        buf += points[1]
    buf += _MARKER_TAIL


def encode_marker_array(scan: Scan, lines: Sequence[Any], style: MarkerStyle = MarkerStyle(),
                        ids: Sequence[int] | None = None) -> bytes:
    """The CDR of a ``visualization_msgs/msg/MarkerArray`` of a scan's lines: a DELETEALL
    marker in ``style.ns`` first (stale lines vanish), then one LINE_LIST marker per line,
    id = the line's id (its index, as in the lines JSON; ``ids``, one per line, instead:
    the lines' track ids with tracking on, stable across scans), its segments as point pairs;
    stamp the scan's host timestamp. Per marker only the stamp, id and points are
    encoded; the rest is cached per style (:func:`_marker_layout`)."""
    w = CdrWriter()
    w.uint32(1 + len(lines))
    stamp = _TIME.pack(*split_time(scan.timestamp))
    _marker(w, stamp, style, 0, 0, DELETEALL, None)
    if ids is not None and len(ids) != len(lines):
        raise ValueError(f"{len(ids)} marker ids for {len(lines)} lines")
    for line_id, line in zip(range(len(lines)) if ids is None else ids, lines, strict=True):
        _marker(w, stamp, style, int(line_id), LINE_LIST, ADD, _segment_bytes(line))
    return w.bytes()


__all__ = ["ENCAPSULATION", "NOTHING_IN_RANGE", "ROS_ANGLE_OFFSET", "CdrWriter", "LaserScanFields",
           "MarkerStyle", "encode_laser_scan", "encode_marker_array", "laser_scan_fields",
           "ros_ranges", "scan_fields", "segment_points", "split_time"]
