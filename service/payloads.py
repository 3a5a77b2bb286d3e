"""Versioned wire payloads of the service (what subscribers parse).

The messages, all timestamps in seconds since the epoch (float), lengths in
metres, angles in radians, in the scan frame (x to the device's right, y
forward, angle 0 = right, counter-clockwise):

``<prefix>/<sensor>/lines`` — JSON, encoding ``application/json``::

    {"schema": "scanlines/lines/v1", "sensor": "lms0", "sequence": 42,
     "stamp": 1765630000.123456, "method": "wsac", "n_readings": 361,
     "processing_s": 0.00041,
     "lines": [{"id": 0, "r": 1.9987, "alpha": 1.5702,
                "start": [-3.1, 2.0], "end": [2.2, 2.0],
                "segments": [[[-3.1, 2.0], [-0.4, 2.0]], [[0.5, 2.0], [2.2, 2.0]]],
                "covariance": [[1.1e-05, 2.0e-07], [2.0e-07, 3.4e-06]],
                "n_points": 118}]}

``r``/``alpha`` are the Hesse normal form x cos(alpha) + y sin(alpha) = r;
``covariance`` is the 2x2 covariance of (r, alpha) (m², m·rad, rad²);
lengths are rounded to 1 µm, angles to 0.1 µrad, covariances to 4 digits;
``segments`` are the collinear pieces of the line (a wall broken by a door
is one line with two segments); ``start``/``end`` span all of them.

With tracking on (the default; ``--no-tracking`` turns it off) every line also
carries ``"track": id``, its track in the line map: the same wall keeps its id
from scan to scan, and an id is never reused (``id`` stays the line's index in
this scan). Without tracking the field is absent.

``<prefix>/<sensor>/pose`` — JSON, every scan while tracking is on::

    {"schema": "scanlines/pose/v1", "sensor": "lms0", "sequence": 42,
     "stamp": 1765630000.123456, "x": 1.2345, "y": -0.5, "theta": 0.7854,
     "covariance": [[1e-06, 0, 0], [0, 1e-06, 0], [0, 0, 1e-07]],
     "source": "odom+lines", "degenerate": false}

the pose of the scan frame (the frame of the lines message) in the world frame
(the first scan's frame, the odometry's or the given poses'): ``x``, ``y`` m,
``theta`` rad; ``covariance`` the 3x3 of (x, y, theta); ``source`` what it
came from (``mapping.mapper.POSE_SOURCES``: first, lines, odom+lines, odom,
log); ``degenerate`` true where the lines did not constrain it (a corridor).

``<prefix>/<sensor>/map`` — JSON, the line map at ``--map-rate`` and on query::

    {"schema": "scanlines/map/v1", "sensor": "lms0", "sequence": 42,
     "stamp": 1765630000.123456,
     "lines": [{"track": 7, "r": 2.0, "alpha": 1.5708,
                "covariance": [[1e-06, 0], [0, 1e-07]],
                "segments": [[[-3.1, 2.0], [2.2, 2.0]]], "hits": 120,
                "last_seen": 1765630000.1}]}

every track of the map in the world frame: ``r``/``alpha`` its fused Hesse
form, ``covariance`` of (r, alpha), ``segments`` its observed extent,
``hits`` the scans that saw it, ``last_seen`` the stamp of the last one;
``sequence``/``stamp`` the latest scan the map holds.

``<prefix>/<sensor>/scan`` — binary, encoding
``application/octet-stream;scanlines/scan/v1``, little-endian::

    offset size  field
    0      4     magic b"SLS1"
    4      2     version (uint16) = 1
    6      2     flags (uint16): bit 0 = partial scan
    8      8     sequence (uint64)
    16     8     stamp (float64, seconds since the epoch)
    24     4     n, number of readings (uint32)
    28     4n    ranges (float32, metres, NaN = no return)
    28+4n  4n    angles (float32, radians)
    28+8n  2n    reasons (uint16, driver.scan.Reason: 0 = valid reading)

:func:`decode_scan` reads it back (``numpy.frombuffer``, no copies beyond the slices).

``<prefix>/<sensor>/status`` — JSON, encoding ``application/json``:
``{"schema": "scanlines/status/v1", "sensor", "stamp", "uptime_s", "streaming",
"scans", "scans_per_s", "lines_per_scan", "processing_p50_s",
"processing_p99_s", "dropped", "crc_errors", "resyncs", "reconnects",
"sinks": {name: {"published", "dropped", "errors", "state"}}}``.

Every sample also carries a small JSON attachment ``{"sequence": n, "stamp": t}``
so a consumer can detect gaps without parsing the payload.

Non-finite numbers (NaN, inf: a stamp the host could not take, a fit that did
not converge) are JSON ``null`` in every JSON message and attachment, so each
message is strict JSON (RFC 8259) that any parser reads; the binary ``scan``
keeps IEEE floats as they are (NaN stamp = unknown). A message is never lost
because one of its numbers is not finite.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

LINES_SCHEMA = "scanlines/lines/v1"
STATUS_SCHEMA = "scanlines/status/v1"
POSE_SCHEMA = "scanlines/pose/v1"
MAP_SCHEMA = "scanlines/map/v1"
SCAN_SCHEMA = "scanlines/scan/v1"
SCAN_MAGIC = b"SLS1"
_SCAN_HEADER = struct.Struct("<4sHHQdI")


#: Decimals kept on the wire: 1 um for lengths, 0.1 urad for angles (far below the
#: device's 1 mm / 0.25 deg resolution); covariances keep 4 significant digits.
_LENGTH_DECIMALS = 6
_ANGLE_DECIMALS = 7


def finite_or_none(x: Any) -> float | None:
    """``float(x)``, or None (JSON null) when it is NaN or infinite."""
    x = float(x)
    return x if math.isfinite(x) else None


def _f(x: Any, decimals: int = _LENGTH_DECIMALS) -> float | None:
    x = float(x)
    return round(x, decimals) if math.isfinite(x) else None


def _g(x: Any) -> float | None:
    x = float(x)
    return float(f"{x:.4g}") if math.isfinite(x) else None


def _xy(p: Any) -> list[float | None]:
    a = np.asarray(p, dtype=float).reshape(-1)
    return [_f(a[0]), _f(a[1])]


def line_segments(line: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """The pieces of a :class:`mapping.Line` as (start, end) pairs; one piece if it has no ``segments``."""
    segs = getattr(line, "segments", None)
    out = []
    if segs:
        for seg in segs:
            if hasattr(seg, "start"):
                out.append((np.asarray(seg.start, float), np.asarray(seg.end, float)))
            else:
                a = np.asarray(seg, dtype=float).reshape(2, 2)
                out.append((a[0], a[1]))
    if not out:
        out.append((np.asarray(line.start, float), np.asarray(line.end, float)))
    return out


def line_to_dict(line_id: int, line: Any) -> dict[str, Any]:
    cov = getattr(line, "covariance", None)
    cov_list = None if cov is None else [[_g(v) for v in row] for row in np.asarray(cov, float).reshape(2, 2)]
    n_points = getattr(line, "n_points", None)
    if n_points is None:
        n_points = len(getattr(line, "indices", ()))
    return {
        "id": line_id,
        "r": _f(line.r),
        "alpha": _f(line.alpha, _ANGLE_DECIMALS),
        "start": _xy(line.start),
        "end": _xy(line.end),
        "segments": [[_xy(a), _xy(b)] for a, b in line_segments(line)],
        "covariance": cov_list,
        "n_points": int(n_points),
    }


def encode_lines(scan: Any, lines: Sequence[Any], *, sensor: str, method: str,
                 processing_s: float | None = None,
                 track_ids: Sequence[int] | None = None) -> bytes:
    """The ``lines`` message of one scan (UTF-8 JSON bytes); ``track_ids`` (one per line)
    adds each line's ``track``."""
    dicts = [line_to_dict(i, ln) for i, ln in enumerate(lines)]
    if track_ids is not None:
        if len(track_ids) != len(dicts):
            raise ValueError(f"{len(track_ids)} track ids for {len(dicts)} lines")
        for d, track in zip(dicts, track_ids, strict=True):
            d["track"] = int(track)
    msg = {
        "schema": LINES_SCHEMA,
        "sensor": sensor,
        "sequence": int(scan.sequence),
        "stamp": finite_or_none(scan.timestamp),
        "method": method,
        "n_readings": int(len(scan.ranges)),
        "processing_s": None if processing_s is None else _f(processing_s, 7),
        "lines": dicts,
    }
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


def _g_array(a: Any) -> list:
    """An array as nested lists with 4 significant digits, non-finite -> None."""
    return _json_safe(_round_sig(np.asarray(a, dtype=float)).tolist())


def encode_pose(pose: Any, *, sensor: str) -> bytes:
    """The ``pose`` message of one scan (UTF-8 JSON bytes) from a `mapping.mapper.Pose`."""
    msg = {
        "schema": POSE_SCHEMA,
        "sensor": sensor,
        "sequence": int(pose.sequence),
        "stamp": finite_or_none(pose.stamp),
        "x": _f(pose.x),
        "y": _f(pose.y),
        "theta": _f(pose.theta, _ANGLE_DECIMALS),
        "covariance": _g_array(np.asarray(pose.covariance, dtype=float).reshape(3, 3)),
        "source": str(pose.source),
        "degenerate": bool(pose.degenerate),
    }
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


def _round_sig(a: np.ndarray, digits: int = 4) -> np.ndarray:
    """``a`` rounded to ``digits`` significant digits, vectorised (0 and non-finite kept)."""
    a = np.asarray(a, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        mag = np.where(np.isfinite(a) & (a != 0), np.floor(np.log10(np.abs(a))), 0.0)
        scale = 10.0 ** (digits - 1 - mag)
        return np.where(np.isfinite(a), np.round(a * scale) / scale, a)


#: Map lines per ``json.dumps`` call: the C encoder holds the GIL for a whole call, so a
#: map of thousands of lines is encoded in pieces that each take about a millisecond and
#: the scan path's threads get the GIL in between.
MAP_CHUNK_LINES = 100


def encode_map(stamp: float, sequence: int, map_lines: Sequence[Any], *, sensor: str) -> bytes:
    """The ``map`` message (UTF-8 JSON bytes) of `mapping.linemap.MapLine` snapshots.

    The numbers of all lines are rounded in a few numpy calls; the JSON is written
    :data:`MAP_CHUNK_LINES` lines at a time (the map publisher runs beside the scan path,
    sharing the GIL with it)."""
    head = json.dumps({"schema": MAP_SCHEMA, "sensor": sensor, "sequence": int(sequence),
                       "stamp": finite_or_none(stamp)}, separators=(",", ":"), allow_nan=False)
    n = len(map_lines)
    if not n:
        return (head[:-1] + ',"lines":[]}').encode()
    r = np.round(np.fromiter((m.r for m in map_lines), float, n), _LENGTH_DECIMALS)
    alpha = np.round(np.fromiter((m.alpha for m in map_lines), float, n), _ANGLE_DECIMALS)
    cov = _round_sig(np.stack([np.asarray(m.covariance, float).reshape(2, 2) for m in map_lines]))
    last = np.fromiter((m.last_seen for m in map_lines), float, n)
    seg_arrays = [np.asarray(m.segments, float).reshape(-1, 2, 2) for m in map_lines]
    counts = [len(a) for a in seg_arrays]
    segs = np.round(np.concatenate(seg_arrays), _LENGTH_DECIMALS)
    finite = bool(np.isfinite(r).all() and np.isfinite(alpha).all() and np.isfinite(cov).all()
                  and np.isfinite(last).all() and np.isfinite(segs).all())
    r_l, a_l, c_l, l_l, s_l = r.tolist(), alpha.tolist(), cov.tolist(), last.tolist(), segs.tolist()
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(int).tolist()
    pieces = []
    for lo in range(0, n, MAP_CHUNK_LINES):
        chunk = [{"track": int(m.track), "r": r_l[i], "alpha": a_l[i], "covariance": c_l[i],
                  "segments": s_l[starts[i]:starts[i + 1]], "hits": int(m.hits),
                  "last_seen": l_l[i]}
                 for i, m in enumerate(map_lines[lo:lo + MAP_CHUNK_LINES], start=lo)]
        if not finite:
            chunk = _json_safe(chunk)
        pieces.append(json.dumps(chunk, separators=(",", ":"), allow_nan=False)[1:-1])
    return (head[:-1] + ',"lines":[' + ",".join(pieces) + "]}").encode()


def attachment(scan: Any) -> bytes:
    """The ``{"sequence", "stamp"}`` attachment of every sample (stamp null when not finite)."""
    return stamp_attachment(scan.sequence, scan.timestamp)


def stamp_attachment(sequence: int, stamp: float) -> bytes:
    """:func:`attachment` of a message that is not one scan's (the map: its latest scan's)."""
    return json.dumps({"sequence": int(sequence), "stamp": finite_or_none(stamp)},
                      separators=(",", ":"), allow_nan=False).encode()


def _reason_codes(scan: Any, n: int) -> np.ndarray:
    reasons = getattr(scan, "reasons", None)
    if reasons is None:
        return np.zeros(n, dtype=np.uint16)
    return np.asarray(reasons).astype(np.uint16, copy=False)


def encode_scan(scan: Any) -> bytes:
    """The binary ``scan`` message (layout in the module docstring)."""
    ranges = np.asarray(scan.ranges, dtype="<f4")
    angles = np.asarray(scan.angles, dtype="<f4")
    n = len(ranges)
    flags = 1 if getattr(scan, "partial", False) else 0
    head = _SCAN_HEADER.pack(SCAN_MAGIC, 1, flags, int(scan.sequence), float(scan.timestamp), n)
    return b"".join((head, ranges.tobytes(), angles.tobytes(),
                     _reason_codes(scan, n).astype("<u2").tobytes()))


@dataclass(frozen=True)
class DecodedScan:
    """A ``scan`` message read back: ranges/angles float32 (metres/radians), reasons uint16."""

    sequence: int
    timestamp: float
    partial: bool
    ranges: np.ndarray
    angles: np.ndarray
    reasons: np.ndarray


def decode_scan(data: bytes) -> DecodedScan:
    """Parse a ``scanlines/scan/v1`` payload; ValueError if it is not one."""
    if len(data) < _SCAN_HEADER.size:
        raise ValueError("scan payload shorter than its header")
    magic, version, flags, seq, stamp, n = _SCAN_HEADER.unpack_from(data)
    if magic != SCAN_MAGIC or version != 1:
        raise ValueError(f"not a scanlines/scan/v1 payload (magic {magic!r}, version {version})")
    if len(data) != _SCAN_HEADER.size + 10 * n:
        raise ValueError(f"scan payload length {len(data)} does not match {n} readings")
    o = _SCAN_HEADER.size
    ranges = np.frombuffer(data, "<f4", n, o)
    angles = np.frombuffer(data, "<f4", n, o + 4 * n)
    reasons = np.frombuffer(data, "<u2", n, o + 8 * n)
    return DecodedScan(seq, stamp, bool(flags & 1), ranges, angles, reasons)


def encode_status(status: dict[str, Any]) -> bytes:
    """The ``status`` message (UTF-8 JSON bytes); non-finite numbers become null."""
    msg = _json_safe({"schema": STATUS_SCHEMA} | status)
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


def _json_safe(obj: Any) -> Any:
    """``obj`` with numpy scalars as Python numbers and non-finite floats as None, recursively."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float):
        return finite_or_none(obj)
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
