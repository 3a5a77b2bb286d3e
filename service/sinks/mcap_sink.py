"""Record scans and lines to an MCAP file (``--mcap FILE``) that Foxglove opens and
``ros2 bag play`` replays.

Three channels:

- ``/scan``: ``sensor_msgs/msg/LaserScan``, schema encoding ``ros2msg``, message
  encoding ``cdr`` (:func:`service.ros2.cdr.encode_laser_scan`);
- ``/lines``: ``visualization_msgs/msg/MarkerArray`` likewise (a DELETEALL, then one
  LINE_LIST marker per line);
- ``<prefix>/<sensor>/lines``: the native lines message (``scanlines/lines/v1`` JSON, the
  payload of the Zenoh key of the same name), schema encoding ``jsonschema``.

Log and publish time of every message: the scan's host timestamp in nanoseconds (the
time of writing when the scan has none). The ``mcap`` writer keeps one chunk in memory
(:data:`CHUNK_SIZE`, compressed with zstd, else lz4, else not) and writes it out when
full, so memory stays bounded however long the run; the summary and footer are
written by :meth:`McapSink.close`, which the service calls on SIGINT/SIGTERM and at
the end of a replay, so the file is complete then.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from service import payloads
from service.ros2 import cdr
from service.ros2.messages import LASER_SCAN, MARKER_ARRAY, schema_text
from service.sinks import ScanStats, Sink

log = logging.getLogger("scanlines.mcap")

#: Bytes of messages the writer collects before it compresses and writes a chunk.
CHUNK_SIZE = 1024 * 1024

#: JSON schema of the native lines message (README "Payload schema", service.payloads).
LINES_JSON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": payloads.LINES_SCHEMA,
    "description": "The lines scanlines found in one scan; metres, radians, seconds since "
                   "the epoch, in the LMS scan frame (x to the device's right, y forward).",
    "type": "object",
    "required": ["schema", "sensor", "sequence", "stamp", "method", "n_readings", "lines"],
    "properties": {
        "schema": {"const": payloads.LINES_SCHEMA},
        "sensor": {"type": "string"},
        "sequence": {"type": "integer"},
        "stamp": {"type": ["number", "null"]},
        "method": {"type": "string"},
        "n_readings": {"type": "integer"},
        "processing_s": {"type": ["number", "null"]},
        "lines": {"type": "array", "items": {
            "type": "object",
            "required": ["id", "r", "alpha", "start", "end", "segments", "covariance", "n_points"],
            "properties": {
                "id": {"type": "integer"},
                "r": {"type": ["number", "null"]},
                "alpha": {"type": ["number", "null"]},
                "start": {"$ref": "#/$defs/point"},
                "end": {"$ref": "#/$defs/point"},
                "segments": {"type": "array", "items": {
                    "type": "array", "items": {"$ref": "#/$defs/point"},
                    "minItems": 2, "maxItems": 2}},
                "covariance": {"type": ["array", "null"]},
                "n_points": {"type": "integer"},
                "track": {"type": "integer", "description": "the line's track in the line "
                          "map (stable across scans, never reused); absent without tracking"},
            },
        }},
    },
    "$defs": {"point": {"type": "array", "items": {"type": ["number", "null"]},
                        "minItems": 2, "maxItems": 2}},
}


def best_compression() -> CompressionType:
    """zstd if its module imports, else lz4, else none."""
    for kind, module in ((CompressionType.ZSTD, "zstandard"), (CompressionType.LZ4, "lz4.frame")):
        try:
            __import__(module)
        except ImportError:
            continue
        return kind
    return CompressionType.NONE


def numbered(path: Path, n: int) -> Path:
    """``run.mcap`` -> ``run.2.mcap`` for the ``n``-th file of one run (n >= 2)."""
    return path.with_name(f"{path.stem}.{n}{path.suffix}")


class McapSink(Sink):
    """Parameters: ``path`` the file (created or truncated on open); ``prefix``,
    ``sensor``, ``method`` as the lines message states them; ``frame_id`` and ``style``
    of the ROS 2 messages; ``compression`` None for :func:`best_compression`.

    A reopen after a broken write (disk full, say) does not overwrite what was recorded:
    it starts ``<stem>.2<suffix>``, then ``.3``, ... (``paths`` lists every file)."""

    name = "mcap"

    def __init__(self, path: str | Path, *, prefix: str = "scanlines", sensor: str = "lms0",
                 method: str = "wsac", frame_id: str = "laser",
                 style: cdr.MarkerStyle | None = None,
                 compression: CompressionType | None = None, chunk_size: int = CHUNK_SIZE) -> None:
        self.path = Path(path)
        self.sensor = sensor
        self.method = method
        self.frame_id = frame_id
        self.style = style or cdr.MarkerStyle(frame_id=frame_id)
        self.compression = best_compression() if compression is None else compression
        self.chunk_size = chunk_size
        self.lines_topic = f"{prefix}/{sensor}/lines"
        self.paths: list[Path] = []
        self.messages = 0
        self._file = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}

    def open(self) -> None:
        path = self.path if not self.paths else numbered(self.path, len(self.paths) + 1)
        fh = path.open("wb")
        try:
            writer = Writer(fh, chunk_size=self.chunk_size, compression=self.compression)
            writer.start(profile="ros2", library="scanlines")
            scan_schema = writer.register_schema(LASER_SCAN, SchemaEncoding.ROS2,
                                                 schema_text(LASER_SCAN).encode())
            marker_schema = writer.register_schema(MARKER_ARRAY, SchemaEncoding.ROS2,
                                                   schema_text(MARKER_ARRAY).encode())
            lines_schema = writer.register_schema(payloads.LINES_SCHEMA, SchemaEncoding.JSONSchema,
                                                  json.dumps(LINES_JSON_SCHEMA).encode())
            self._channels = {
                "/scan": writer.register_channel("/scan", MessageEncoding.CDR, scan_schema),
                "/lines": writer.register_channel("/lines", MessageEncoding.CDR, marker_schema),
                self.lines_topic: writer.register_channel(self.lines_topic, MessageEncoding.JSON,
                                                          lines_schema),
            }
        except BaseException:
            fh.close()
            raise
        self._file, self._writer = fh, writer
        self.paths.append(path)
        if len(self.paths) > 1:
            log.warning("mcap: recording goes on in %s (after a failed write to %s)", path,
                        self.paths[-2])

    def publish(self, scan: Any, lines: list, stats: ScanStats) -> None:
        writer = self._writer
        if writer is None:
            raise RuntimeError("mcap: publish before open")
        stamp = scan.timestamp
        log_time = round(stamp * 1e9) if math.isfinite(stamp) else time.time_ns()
        sequence = int(scan.sequence) & 0xFFFFFFFF
        ids = None if stats.tracking is None else stats.tracking.track_ids
        native = payloads.encode_lines(scan, lines, sensor=self.sensor, method=self.method,
                                       processing_s=stats.processing_s, track_ids=ids)
        for topic, data in (("/scan", cdr.encode_laser_scan(scan, self.frame_id)),
                            ("/lines", cdr.encode_marker_array(scan, lines, self.style, ids)),
                            (self.lines_topic, native)):
            writer.add_message(self._channels[topic], log_time=log_time, data=data,
                               publish_time=log_time, sequence=sequence)
        self.messages += 3

    def close(self) -> None:
        writer, fh = self._writer, self._file
        self._writer = self._file = None
        try:
            if writer is not None:
                writer.finish()
        except Exception as exc:  # a full disk: what was written before stays readable
            log.warning("mcap: could not finish %s: %s", self.paths[-1], exc)
        finally:
            if fh is not None:
                try:
                    fh.close()
                except OSError as exc:
                    log.warning("mcap: could not close %s: %s", self.paths[-1], exc)


__all__ = ["CHUNK_SIZE", "LINES_JSON_SCHEMA", "McapSink", "best_compression", "numbered"]
