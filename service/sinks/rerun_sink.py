"""Stream scans and lines to the Rerun viewer (rerun-sdk 0.41).

Per scan, on the ``scan`` (sequence) and ``sensor_time`` (timestamp) timelines:

- ``map/laser/points``: the readings as 2D points, class id = 1 + the index of
  the line that explains them (cycling through :data:`PALETTE`), 0 (grey) for
  readings no line explains; an ``AnnotationContext`` on ``map`` names them;
- ``map/laser/lines``: each line's segments as ``LineStrips2D`` labelled ``L<id>``;
- ``map/laser/origin``: the sensor origin and its forward axis (static);
- ``stats/processing_ms`` and ``stats/lines_per_scan``: time series;
- ``log``: device events (reconnects, errors) as ``TextLog``.

``map/laser`` is the scan frame (x to the device's right, y forward, metres);
a static transform on it flips y so that the 2D view, whose y axis points
down, shows forward up and does not mirror the scene.

With tracking (``stats.tracking``, a `mapping.mapper.MapperStep`), each line and its
readings take the stable colour of the line's *track* (:func:`track_palette_index`: the
same track has the same colour in every scan and in the map), labelled ``T<track>``, and
``world`` (the world frame of the poses, metres; static transforms on its children flip
y like ``map/laser``'s, since the World view's origin is ``world``) holds:

- ``world/sensor``: the sensor's current pose, an arrow along its forward (y) axis;
- ``world/scan/points`` and ``world/scan/lines``: the scan placed at that pose;
- ``world/trajectory/history`` and ``world/trajectory/recent``: the positions so far as
  two line strips that join: the history is logged at most every ``map_interval`` s, the
  recent part (the positions since) every scan, so a scan costs O(scans per interval),
  not O(run). The positions are a :class:`Trajectory`: a position within
  :data:`TRAJECTORY_MIN_STEP` of the last one kept is skipped (a standing sensor adds
  nothing), and at :data:`TRAJECTORY_MAX_POINTS` every other older position is dropped;
- ``world/map``: the line map (the ``map_lines`` callable given to the sink), each map
  line's segments as line strips in its track's colour labelled ``T<track>``, one batch
  at most every ``map_interval`` s (by the sink's ``clock``).

Without tracking nothing is logged under ``world``.

A blueprint puts the 2D map and the 2D world view beside the time series and the log.

Modes (``--rerun``): ``spawn`` the native viewer; ``connect:URL`` to a running
viewer; ``serve`` a gRPC server on 127.0.0.1 (never all interfaces) with a
64 MiB memory limit that a viewer connects to later (``rerun --connect URL``);
``save:FILE`` (``FileSink(write_footer=False)`` so a long run does not keep a
growing footer in memory). The sink runs behind the pipeline's dropping queue
and stall watchdog, so a slow viewer costs only this sink's messages, never the
pipeline. Rerun buffers without limit when a ``connect`` peer is absent (and
then blocks ``log``, see ../shared/notes/zenoh-rerun.md), so in ``connect``
mode the sink checks at most once a second that the viewer's port accepts a
TCP connection and has no stream while it does not: memory stays flat while
the viewer is away, and a new stream (same recording id) starts when it is back.

``serve`` checks that its server really listens: Rerun reports a port that is
taken only in its log and carries on without a server. The default port
(9876) moves to the next free one (the daemon of a second sensor, say); a port
the user chose that is taken is an error.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import socket
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from service import sockets
from service.sinks import DeviceEvent, ScanStats, Sink

log = logging.getLogger("scanlines.rerun")

APP_ID = "scanlines"
#: Line colours (class ids 1..len); class 0 is the outliers' grey.
PALETTE = ((230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180),
           (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128),
           (220, 190, 255), (170, 110, 40), (255, 250, 200), (128, 0, 0), (170, 255, 195),
           (128, 128, 0), (255, 215, 180), (0, 0, 128))
OUTLIER_GREY = (140, 140, 140)
SERVER_MEMORY_LIMIT = "64MiB"
VIEWER_MEMORY_LIMIT = "25%"
#: Streams that could not be flushed at close (see RerunSink.close).
_UNFLUSHABLE: list = []
#: connect mode: seconds between checks that the viewer is there, and the TCP connect timeout.
PROBE_INTERVAL = 1.0
PROBE_TIMEOUT = 0.2
#: serve: ports tried after a taken default port (9877, 9878, ...).
FALLBACK_PORTS = 16
#: serve: seconds to wait for Rerun's server to listen after set_sinks.
SERVE_BIND_WAIT = 2.0
#: Rerun's own log filter (its default, "warn") minus the FileSink warning that
#: ``write_footer=False`` prints on every save: that choice is deliberate (see above).
RUST_LOG_FOR_RERUN = "warn,re_log_encoding::rrd::file_sink=error"
#: The trajectory skips a position closer than this (metres) to the last one kept.
TRAJECTORY_MIN_STEP = 0.01
#: The trajectory's capacity (positions); when full, every other older position is dropped.
TRAJECTORY_MAX_POINTS = 4096
#: The trajectory's colour (amber: no track colour is that close to it at that width).
TRAJECTORY_COLOUR = (255, 200, 0)
#: Length (metres) of the sensor's forward arrow.
FORWARD_ARROW = 0.5
#: Fibonacci hashing: 2**64 / the golden ratio (odd), spreads consecutive track ids.
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


class RerunPortInUse(RuntimeError):
    """The serve port is taken (exit status 2)."""

    exit_code = 2


def _rerun() -> Any:
    """The ``rerun`` module. Its Rust log filter is read from RUST_LOG once, when it is first
    imported: unless the user set RUST_LOG, import it with :data:`RUST_LOG_FOR_RERUN`
    (and restore the environment, so child processes keep the defaults)."""
    if "rerun" in sys.modules or "RUST_LOG" in os.environ:
        import rerun

        return rerun
    os.environ["RUST_LOG"] = RUST_LOG_FOR_RERUN
    try:
        import rerun
    finally:
        del os.environ["RUST_LOG"]
    return rerun


def blueprint():
    rrb = _rerun().blueprint

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="Map", origin="/map"),
            rrb.Spatial2DView(name="World", origin="/world"),
            rrb.Vertical(
                rrb.TimeSeriesView(name="Processing time (ms)", origin="/stats/processing_ms"),
                rrb.TimeSeriesView(name="Lines per scan", origin="/stats/lines_per_scan"),
                rrb.TextLogView(name="Device log", origin="/log"),
            ),
            column_shares=[3, 3, 2],
        ),
        collapse_panels=True,
    )


@contextlib.contextmanager
def _port_choice_lock():
    """Serialises the check-then-bind of serve ports between the scanlines processes of
    this machine (several daemons started at once would otherwise pick the same free
    port, and Rerun reports the loser's failure only as error logs)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: the bind check afterwards still catches a lost race
        yield
        return
    path = os.path.join(tempfile.gettempdir(), f"scanlines-rerun-ports-{os.getuid()}.lock")
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _serving_on(port: int) -> bool:
    """Whether this process's Rerun server listens on 127.0.0.1:``port`` (waits for it up to
    SERVE_BIND_WAIT); False when another process holds the port. Without /proc, whether
    anyone listens there."""
    deadline = time.monotonic() + SERVE_BIND_WAIT
    while True:
        ours = sockets.listens_here("127.0.0.1", port)
        taken = not sockets.tcp_port_free("127.0.0.1", port)
        if ours or (ours is None and taken):
            return True
        if (taken and ours is False) or time.monotonic() > deadline:
            return False
        time.sleep(0.01)


def track_palette_index(track_ids) -> np.ndarray:
    """Per track id (int >= 0), its colour's index in :data:`PALETTE`: a Fibonacci hash of
    the id (upper 32 bits of id * 2**64/golden ratio) mod len(PALETTE). A fixed function of
    the id alone, so a track has one colour in every scan, in the map and in every run; ids
    born together (consecutive) get different colours."""
    ids = np.asarray(track_ids, dtype=np.int64).reshape(-1).astype(np.uint64)
    return ((ids * _GOLDEN) >> np.uint64(32)) % np.uint64(len(PALETTE))


def track_colours(track_ids) -> np.ndarray:
    """(n, 3) uint8 RGB: the stable colour of each track id (:func:`track_palette_index`)."""
    return _PALETTE_RGB[track_palette_index(track_ids).astype(np.intp)]


_PALETTE_RGB = np.array(PALETTE, dtype=np.uint8)
#: Flips y: the 2D views' y axis points down, the scan's and the world's y up.
_FLIP_Y = ((1, 0, 0), (0, -1, 0), (0, 0, 1))


def class_ids(n_readings: int, lines: list, track_ids=None) -> np.ndarray:
    """Per reading: 1 + the palette index of the line that explains it, 0 otherwise. The
    palette index is the line's index mod len(PALETTE), or with ``track_ids`` (one per
    line) its track's (:func:`track_palette_index`)."""
    ids = np.zeros(n_readings, dtype=np.uint16)
    slots = (np.arange(len(lines)) % len(PALETTE) if track_ids is None
             else track_palette_index(track_ids))
    for k, line in enumerate(lines):
        idx = np.asarray(getattr(line, "indices", ()), dtype=np.intp)
        ids[idx] = 1 + int(slots[k])
    return ids


class Trajectory:
    """The sensor's positions (world frame, metres) in bounded memory: a position within
    ``min_step`` (m) of the last one kept is skipped; at ``max_points`` every other position
    but the last is dropped (the older track coarser, its shape kept). ``logged``: how many of
    :attr:`points` the history strip holds (set by the sink)."""

    def __init__(self, min_step: float = TRAJECTORY_MIN_STEP,
                 max_points: int = TRAJECTORY_MAX_POINTS) -> None:
        if max_points < 2:
            raise ValueError(f"trajectory max_points must be at least 2 (got {max_points})")
        self.min_step = min_step
        self._xy = np.empty((max_points, 2))
        self.n = 0
        self.logged = 0

    @property
    def points(self) -> np.ndarray:
        """(n, 2) the positions kept, oldest first (a view: copy to keep)."""
        return self._xy[:self.n]

    def add(self, x: float, y: float) -> bool:
        """Adds a position unless it is within ``min_step`` of the last; returns whether the
        positions were thinned (then the history must be logged anew)."""
        if self.n and math.hypot(x - self._xy[self.n - 1, 0], y - self._xy[self.n - 1, 1]) < self.min_step:
            return False
        thinned = self.n == len(self._xy)
        if thinned:
            keep = np.r_[0:self.n - 1:2, self.n - 1]
            self.n = len(keep)
            self._xy[:self.n] = self._xy[keep]
            self.logged = 0
        self._xy[self.n] = (x, y)
        self.n += 1
        return thinned


def _annotations(rr: Any) -> list:
    """Class 0: the outliers' grey; class i + 1: PALETTE[i]."""
    return [rr.AnnotationInfo(id=0, label="outlier", color=OUTLIER_GREY)] + [
        rr.AnnotationInfo(id=i + 1, label=f"line {i}", color=c) for i, c in enumerate(PALETTE)]


class RerunSink(Sink):
    """Parameters: ``mode`` spawn|connect|serve|save; ``url`` (connect), ``path`` (save),
    ``port`` (serve, TCP on 127.0.0.1); ``port_fallback`` (serve) whether a taken ``port``
    moves to the next free one (else it is an error); ``sensor`` names the origin;
    ``recording_id`` groups several runs (default: a fresh id). After open() in serve
    mode, ``port`` is the port really served on and ``requested_port`` the one asked for.
    With tracking: ``map_lines`` (None, or a callable returning the line map's
    `mapping.linemap.MapLine` list, safe to call from the sink's thread) is logged at most
    every ``map_interval`` s (>= 0) of ``clock`` (s, default time.monotonic), as is the
    trajectory's history."""

    name = "rerun"

    def __init__(self, mode: str, *, url: str | None = None, path: str | None = None,
                 port: int = 9876, port_fallback: bool = False, sensor: str = "lms0",
                 recording_id: str | None = None, map_lines: Callable[[], list] | None = None,
                 map_interval: float = 1.0, clock: Callable[[], float] = time.monotonic) -> None:
        if mode not in ("spawn", "connect", "serve", "save"):
            raise ValueError(f"rerun mode must be spawn, connect, serve or save (got {mode!r})")
        if map_lines is not None and not callable(map_lines):
            raise ValueError(f"rerun map_lines must be a callable returning the map's lines or None "
                             f"(got {type(map_lines).__name__})")
        try:
            interval_ok = math.isfinite(map_interval) and map_interval >= 0
        except TypeError:
            interval_ok = False
        if not interval_ok:
            raise ValueError(f"rerun map_interval must be a finite number of seconds >= 0 "
                             f"(got {map_interval!r})")
        self.map_lines, self.map_interval, self.clock = map_lines, float(map_interval), clock
        self.trajectory = Trajectory()
        #: The stream the world's static entities went to (a new stream gets them again).
        self._world_stream: Any = None
        self._history_at = self._map_at = -math.inf
        self.mode, self.url, self.path, self.port = mode, url, path, port
        self.requested_port, self.port_fallback = port, port_fallback
        self.sensor = sensor
        self.recording_id = recording_id or f"scanlines-{uuid.uuid4()}"
        self.stream = None
        #: The URL a viewer connects to in serve mode (set by open()).
        self.serve_url: str | None = None
        #: connect mode: scans not logged because the viewer was not there.
        self.skipped = 0
        #: Set by close() when the stream could not be flushed: exit with os._exit.
        self.needs_hard_exit = False
        self._viewer_up: bool | None = None
        self._probed_at = -float("inf")
        self._viewer_addr: tuple[str, int] | None = None
        if mode == "connect":
            parts = urlsplit(url or "")
            if not parts.hostname:
                raise ValueError(f"rerun connect: no host in URL {url!r}")
            self._viewer_addr = (parts.hostname, parts.port or 9876)

    def viewer_reachable(self) -> bool:
        """connect mode: whether the viewer's port accepts connections (checked at most once
        per PROBE_INTERVAL); always True in the other modes."""
        if self._viewer_addr is None:
            return True
        now = time.monotonic()
        if now - self._probed_at < PROBE_INTERVAL and self._viewer_up is not None:
            return self._viewer_up
        self._probed_at = now
        try:
            with socket.create_connection(self._viewer_addr, timeout=PROBE_TIMEOUT):
                up = True
        except OSError:
            up = False
        if up != self._viewer_up:
            if up:
                log.info("rerun: viewer at %s is there; logging", self.url)
            else:
                log.warning("rerun: no viewer at %s; not logging until it is there "
                            "(start one with: rerun --port %d)", self.url, self._viewer_addr[1])
        self._viewer_up = up
        return up

    def open(self) -> None:
        if self.mode == "connect" and not self.viewer_reachable():
            return  # the stream is made when the viewer is there (see _connected_stream)
        self.stream = self._make_stream()

    def _connected_stream(self) -> Any | None:
        """The stream to log to, or None. In connect mode the stream exists only while the
        viewer is there: a GrpcSink made while its viewer is absent buffers without bound
        and, here, never delivered the per-scan data once the viewer came up; so the stream
        is made when the viewer appears and retired (not flushed) when it goes away. Every
        stream uses the same recording id, so the viewer shows one recording."""
        if self._viewer_addr is None:
            return self.stream
        if self.viewer_reachable():
            if self.stream is None:
                self.stream = self._make_stream()
            return self.stream
        if self.stream is not None:
            _UNFLUSHABLE.append(self.stream)
            self.needs_hard_exit = True
            self.stream = None
        return None

    def _serve(self) -> Any:
        """A stream with a gRPC server that really listens on 127.0.0.1; sets ``port``."""
        rr = _rerun()
        first = self.requested_port
        last = min(first + FALLBACK_PORTS, 65535) if self.port_fallback else first
        with _port_choice_lock():
            stream = self._serve_first_free(rr, first, last)
        if stream is not None:
            return stream
        if not self.port_fallback:
            raise RerunPortInUse(f"--rerun serve: 127.0.0.1:{first} is already in use "
                                 "(another scanlines run or a rerun viewer?); choose another "
                                 "port, or give none to take a free one")
        raise RerunPortInUse(f"--rerun serve: 127.0.0.1:{first}..{last} are all in use; "
                             "give a free port")

    def _serve_first_free(self, rr: Any, first: int, last: int) -> Any | None:
        for port in range(first, last + 1):
            if not sockets.tcp_port_free("127.0.0.1", port):
                continue
            stream = rr.RecordingStream(APP_ID, recording_id=self.recording_id)
            stream.set_sinks(rr.GrpcServerSink(bind_ip="127.0.0.1", port=port,
                                               server_memory_limit=SERVER_MEMORY_LIMIT),
                             default_blueprint=blueprint())
            if _serving_on(port):
                self.port = port
                self.serve_url = f"rerun+http://127.0.0.1:{port}/proxy"
                return stream
            # Another process bound it between the check and Rerun's bind: try the next.
        return None

    def _make_stream(self) -> Any:
        rr = _rerun()
        bp = blueprint()
        if self.mode == "serve":
            stream = self._serve()
        else:
            stream = rr.RecordingStream(APP_ID, recording_id=self.recording_id)
        if self.mode == "save":
            stream.set_sinks(rr.FileSink(self.path, write_footer=False), default_blueprint=bp)
        elif self.mode == "connect":
            stream.set_sinks(rr.GrpcSink(self.url), default_blueprint=bp)
        elif self.mode == "spawn":  # a native viewer of our own, with a bounded memory budget
            stream.spawn(port=self.port, memory_limit=VIEWER_MEMORY_LIMIT,
                         server_memory_limit=SERVER_MEMORY_LIMIT, default_blueprint=bp)
        stream.log("map", rr.AnnotationContext(_annotations(rr)), static=True)
        stream.log("map/laser", rr.Transform3D(mat3x3=_FLIP_Y), static=True)
        stream.log("map/laser/origin", rr.Points2D([[0.0, 0.0]], radii=0.08, colors=[(255, 255, 255)],
                                                   labels=[self.sensor], show_labels=True), static=True)
        stream.log("map/laser/origin/forward", rr.Arrows2D(origins=[[0.0, 0.0]], vectors=[[0.0, 0.5]],
                                                           colors=[(255, 255, 255)]), static=True)
        stream.log("stats/processing_ms", rr.SeriesLines(names="processing (ms)",
                                                         colors=[(255, 120, 0)]), static=True)
        stream.log("stats/lines_per_scan", rr.SeriesLines(names="lines per scan",
                                                          colors=[(0, 160, 255)]), static=True)
        return stream

    def publish(self, scan: Any, lines: list, stats: ScanStats) -> None:
        rr = _rerun()

        s = self._connected_stream()
        if s is None:
            self.skipped += 1
            return
        ranges = np.asarray(scan.ranges, dtype=np.float64)
        angles = np.asarray(scan.angles, dtype=np.float64)
        valid = np.isfinite(ranges)
        xy = np.column_stack((ranges * np.cos(angles), ranges * np.sin(angles)))[valid]
        s.set_time("scan", sequence=int(scan.sequence))
        try:
            s.set_time("sensor_time", timestamp=float(scan.timestamp))
        except (ValueError, OverflowError):  # NaN, inf, out of Rerun's range: on "scan" only
            s.disable_timeline("sensor_time")
        step = stats.tracking
        track_ids = None if step is None else list(step.track_ids)
        if track_ids is not None and len(track_ids) != len(lines):
            raise ValueError(f"stats.tracking has {len(track_ids)} track ids for {len(lines)} lines")
        ids = class_ids(len(ranges), lines, track_ids)[valid]
        s.log("map/laser/points", rr.Points2D(xy, class_ids=ids, radii=0.025))
        from service.payloads import line_segments

        pieces = [line_segments(line) for line in lines]
        strip_line = np.repeat(np.arange(len(lines), dtype=np.intp), [len(p) for p in pieces])
        strips = np.array([ab for p in pieces for ab in p], dtype=np.float64).reshape(-1, 2, 2)
        if track_ids is None:
            labels = [f"L{k}" for k in strip_line]
            colors = _PALETTE_RGB[strip_line % len(PALETTE)]
        else:
            owner = np.asarray(track_ids, dtype=np.int64)[strip_line]
            labels = [f"T{t}" for t in owner]
            colors = track_colours(owner)
        s.log("map/laser/lines", rr.LineStrips2D(strips, labels=labels, colors=colors, radii=0.03,
                                                 show_labels=True))
        s.log("stats/processing_ms", rr.Scalars(1e3 * stats.processing_s))
        s.log("stats/lines_per_scan", rr.Scalars(float(len(lines))))
        if step is not None:
            self._publish_world(rr, s, step.pose, xy, ids, strips, labels, colors)

    def _publish_world(self, rr: Any, s: Any, pose: Any, xy: np.ndarray, ids: np.ndarray,
                       strips: np.ndarray, labels: list, colors: np.ndarray) -> None:
        """``world/``: the sensor, this scan at its pose, the trajectory and (at most every
        map_interval) the line map. ``xy``/``strips``: the scan's points and line strips in
        the scan frame (metres)."""
        if self._world_stream is not s:
            s.log("world", rr.AnnotationContext(_annotations(rr)), static=True)
            # The y flip goes on world's children: a view's origin's own transform (world's,
            # to the root) is not applied in that view.
            for child in ("world/sensor", "world/scan", "world/trajectory"):
                s.log(child, rr.Transform3D(mat3x3=_FLIP_Y), static=True)
            # What does not change from scan to scan is logged once (static components).
            s.log("world/sensor", rr.Arrows2D.from_fields(colors=[(255, 255, 255)], labels=[self.sensor],
                                                          radii=0.04), static=True)
            s.log("world/scan/points", rr.Points2D.from_fields(radii=0.025), static=True)
            s.log("world/scan/lines", rr.LineStrips2D.from_fields(radii=0.03, draw_order=40.0), static=True)
            if self.map_lines is not None:
                s.log("world/map", rr.Transform3D(mat3x3=_FLIP_Y), static=True)
                s.log("world/map", rr.LineStrips2D.from_fields(radii=0.04, draw_order=20.0), static=True)
            for part in ("history", "recent"):
                s.log(f"world/trajectory/{part}", rr.LineStrips2D.from_fields(colors=[TRAJECTORY_COLOUR],
                                                                              radii=0.02), static=True)
            self._world_stream = s
            self._history_at = self._map_at = -math.inf
            self.trajectory.logged = 0
        x, y, theta = float(pose.x), float(pose.y), float(pose.theta)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(theta)):
            return  # no pose to place the scan at (nothing under world/ for this scan)
        c, sn = math.cos(theta), math.sin(theta)
        to_world = np.array([[c, sn], [-sn, c]])  # row vectors: p @ to_world = R(theta) p
        origin = np.array([x, y])
        s.log("world/sensor", rr.Arrows2D.from_fields(origins=[origin],
                                                      vectors=[FORWARD_ARROW * np.array([-sn, c])]))
        s.log("world/scan/points", rr.Points2D.from_fields(positions=xy @ to_world + origin, class_ids=ids))
        s.log("world/scan/lines", rr.LineStrips2D.from_fields(strips=strips @ to_world + origin, labels=labels,
                                                              colors=colors))
        now = self.clock()
        traj = self.trajectory
        thinned = traj.add(x, y)
        if thinned or now - self._history_at >= self.map_interval:
            s.log("world/trajectory/history", rr.LineStrips2D.from_fields(strips=traj.points.copy()))
            traj.logged, self._history_at = traj.n, now
        s.log("world/trajectory/recent", rr.LineStrips2D.from_fields(strips=traj.points[traj.logged - 1:].copy()))
        if self.map_lines is not None and now - self._map_at >= self.map_interval:
            self._map_at = now
            self._log_map(rr, s)

    def _log_map(self, rr: Any, s: Any) -> None:
        """The line map as one batch of strips, each in its track's colour, labelled
        ``T<track>`` (labels built by Arrow: a Python string per strip costs more than the
        rest of a map of thousands of lines)."""
        import pyarrow as pa
        import pyarrow.compute as pc

        map_lines = self.map_lines()
        if map_lines:
            segments = [m.segments for m in map_lines]
            strips = np.concatenate(segments).reshape(-1, 2, 2)
            owner = np.repeat(np.fromiter((m.track for m in map_lines), dtype=np.int64, count=len(map_lines)),
                              [len(g) for g in segments])
        else:
            strips, owner = np.zeros((0, 2, 2)), np.zeros(0, dtype=np.int64)
        labels = pc.binary_join_element_wise("T", pa.array(owner).cast(pa.string()), "")
        s.log("world/map", rr.LineStrips2D.from_fields(strips=strips, colors=track_colours(owner), labels=labels))

    def event(self, event: DeviceEvent) -> None:
        rr = _rerun()

        stream = self._connected_stream()
        if stream is None:
            return
        level = {"warn": rr.TextLogLevel.WARN, "error": rr.TextLogLevel.ERROR}.get(
            event.level, rr.TextLogLevel.INFO)
        stream.set_time("sensor_time", timestamp=event.stamp)
        stream.log("log", rr.TextLog(f"{event.kind}: {event.message}", level=level))

    def close(self) -> None:
        stream, self.stream = self.stream, None
        if stream is not None:
            if self._viewer_addr is not None and not self.viewer_reachable():
                # Nobody to flush to: disconnecting, or merely dropping the stream, waits for
                # Rerun's flush timeout. Keep it referenced and let the process exit without
                # the interpreter's teardown (needs_hard_exit); its few buffered rows are lost.
                _UNFLUSHABLE.append(stream)
                self.needs_hard_exit = True
                return
            try:
                stream.disconnect()  # flushes; bounded by the runner's stop timeout
            except Exception as exc:  # noqa: BLE001
                log.warning("rerun disconnect: %s", exc)
