"""Publish lines, scans and status over Zenoh.

Keys under ``<prefix>/<sensor>/``: ``lines`` (JSON, ``application/json``),
``scan`` (binary, ``application/octet-stream;scanlines/scan/v1``), ``status``
(JSON); with tracking on also ``pose`` (JSON, every scan) and ``map`` (JSON, the line
map at ``map_rate`` Hz from a thread of its own, so encoding a map of thousands of lines
never holds up the scans' puts); payloads in :mod:`service.payloads`. With ``pose_key``
the sink subscribes there (odometry poses for tracking) on its own session. A liveliness token
``<prefix>/<sensor>/alive`` exists while scans are arriving, and a queryable
on ``<prefix>/<sensor>/**`` answers a get with the latest lines, scan and
status (and pose; the map as of the query), each on its own concrete key. Publishers use
``CongestionControl.DROP`` so a slow subscriber never throttles the service.

The session is closed in :meth:`ZenohSink.close` (always: a Zenoh session
with live callbacks keeps the interpreter from exiting, see
``../shared/notes/zenoh-rerun.md``).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from service import payloads, sockets
from service.sinks import DeviceEvent, ScanStats, Sink
from service.zenoh_config import (
    EPHEMERAL_LOOPBACK,
    configured_listen,
    endpoint_host_port,
    meeting_point_config,
    open_error_message,
    real_endpoints,
)

log = logging.getLogger("scanlines.zenoh")

SCAN_ENCODING = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(payloads.SCAN_SCHEMA)
JSON = zenoh.Encoding.APPLICATION_JSON


#: Seconds between a joined daemon's checks whether the meeting point is free to take over.
TAKEOVER_INTERVAL = 1.0


class ZenohOpenError(RuntimeError):
    """The session could not open (an endpoint in use, a bad TLS file, ...): exit status 2,
    one short line (Zenoh's own message carries Rust source paths)."""

    exit_code = 2


class ZenohSink(Sink):
    """Parameters: ``config`` a :class:`zenoh.Config` (see :mod:`service.zenoh_config`);
    ``prefix``, ``sensor`` the key chunks; ``method`` reported in the lines message;
    ``publish_scan`` whether to publish every scan too; ``meeting`` the local meeting
    point when ``config`` is :func:`~service.zenoh_config.local_mesh_config`, and
    ``holder_config`` the config used instead when the meeting point is free (the same
    session then listens there too, so any client on the meeting point gets its data);
    ``listen_option`` the option an endpoint-in-use error names. Tracking:
    ``map_source()`` returns ``(stamp, sequence, map lines)`` or None (no scan yet), for
    the ``map`` key; ``map_rate`` Hz at which it is published (0: only on query);
    ``pose_key`` a key expression subscribed to, each sample's payload handed to
    ``on_pose`` (on Zenoh's thread).

    After :meth:`open`: ``listening`` the endpoints the session really listens on (from
    the kernel's socket table; the configured ones where that is unavailable),
    ``holds_meeting`` whether this daemon holds the meeting point (None: not in the local
    mesh) and ``router_at_meeting`` whether a Zenoh router holds it (then it is not taken
    over). A joined daemon checks every TAKEOVER_INTERVAL whether the meeting point is
    free and then takes it (a second, data-less session, see zenoh_config)."""

    name = "zenoh"

    def __init__(self, config: zenoh.Config, *, prefix: str = "scanlines", sensor: str = "lms0",
                 method: str = "wsac", publish_scan: bool = True, meeting: str | None = None,
                 holder_config: zenoh.Config | None = None,
                 listen_option: str = "--listen",
                 map_source: Callable[[], tuple[float, int, list] | None] | None = None,
                 map_rate: float = 1.0, pose_key: str | None = None,
                 on_pose: Callable[[bytes], None] | None = None) -> None:
        self.config = config
        self.meeting = meeting
        self.holder_config = holder_config
        self.listen_option = listen_option
        self.listening: list[str] = []
        self.holds_meeting: bool | None = None
        self.router_at_meeting = False
        self._meeting_session: zenoh.Session | None = None
        self._meeting_stop = threading.Event()
        self._meeting_thread: threading.Thread | None = None
        self.prefix, self.sensor, self.method = prefix, sensor, method
        self.publish_scan = publish_scan
        base = f"{prefix}/{sensor}"
        self.keys = {"lines": f"{base}/lines", "scan": f"{base}/scan", "status": f"{base}/status",
                     "pose": f"{base}/pose", "map": f"{base}/map"}
        self.map_source, self.map_rate = map_source, map_rate
        self.pose_key, self.on_pose = pose_key, on_pose
        self.maps_published = 0
        self._map_stop = threading.Event()
        self._map_thread: threading.Thread | None = None
        self._map_lock = threading.Lock()  # one map encode and put at a time
        self._pose_sub = None
        self.alive_key = f"{base}/alive"
        self.session: zenoh.Session | None = None
        self._pubs: dict[str, Any] = {}
        self._queryable = None
        self._token = None
        self._latest: dict[str, tuple[bytes, zenoh.Encoding]] = {}
        self._lock = threading.Lock()

    # -- Sink ------------------------------------------------------------------------

    def open(self) -> None:
        before = sockets.own_listening()
        self.session, config = None, self.config
        self.holds_meeting, self.router_at_meeting = None, False  # (re)opened: found anew
        if self.holder_config is not None and self._meeting_free():
            try:
                self.session, config = zenoh.open(self.holder_config), self.holder_config
                self.holds_meeting = True
            except zenoh.ZError:
                pass  # another daemon bound it between the check and the open: join it
        if self.session is None:
            try:
                self.session = zenoh.open(self.config)
            except zenoh.ZError as exc:
                raise ZenohOpenError(open_error_message(exc, self.listen_option)) from None
        configured = configured_listen(config)
        self.listening = configured if before is None else real_endpoints(
            configured, (sockets.own_listening() or set()) - before)
        if self.meeting is not None and not self.holds_meeting:
            self._join_meeting()
        try:
            s = self.session
            drop = zenoh.CongestionControl.DROP
            self._pubs = {
                "lines": s.declare_publisher(self.keys["lines"], encoding=JSON, congestion_control=drop),
                "scan": s.declare_publisher(self.keys["scan"], encoding=SCAN_ENCODING,
                                            congestion_control=drop),
                "status": s.declare_publisher(self.keys["status"], encoding=JSON, congestion_control=drop),
            }
            if self.map_source is not None:
                for name in ("pose", "map"):
                    self._pubs[name] = s.declare_publisher(self.keys[name], encoding=JSON,
                                                           congestion_control=drop)
            if self.pose_key is not None and self.on_pose is not None:
                on_pose = self.on_pose
                self._pose_sub = s.declare_subscriber(
                    self.pose_key, lambda sample: on_pose(sample.payload.to_bytes()))
            self._queryable = s.declare_queryable(f"{self.prefix}/{self.sensor}/**", self._on_query)
        except BaseException:
            self.close()
            raise
        if self.map_source is not None and self.map_rate > 0:
            self._map_stop.clear()
            self._map_thread = threading.Thread(target=self._map_loop, daemon=True,
                                                name="zenoh-map")
            self._map_thread.start()

    def publish(self, scan: Any, lines: list, stats: ScanStats) -> None:
        step = stats.tracking
        body = payloads.encode_lines(scan, lines, sensor=self.sensor, method=self.method,
                                     processing_s=stats.processing_s,
                                     track_ids=None if step is None else step.track_ids)
        att = payloads.attachment(scan)
        self._pubs["lines"].put(body, attachment=att)
        with self._lock:
            self._latest["lines"] = (body, JSON)
        if step is not None and "pose" in self._pubs:
            pose = payloads.encode_pose(step.pose, sensor=self.sensor)
            self._pubs["pose"].put(pose, attachment=att)
            with self._lock:
                self._latest["pose"] = (pose, JSON)
        if self.publish_scan:
            raw = payloads.encode_scan(scan)
            self._pubs["scan"].put(raw, attachment=att)
            with self._lock:
                self._latest["scan"] = (raw, SCAN_ENCODING)
        if self._token is None:
            self._set_alive(True)

    def status(self, status: dict[str, Any]) -> None:
        body = payloads.encode_status(status)
        self._pubs["status"].put(body)
        with self._lock:
            self._latest["status"] = (body, JSON)

    def event(self, event: DeviceEvent) -> None:
        if event.kind in ("lost", "stopped"):
            self._set_alive(False)
        elif event.kind == "streaming":
            self._set_alive(True)

    def close(self) -> None:
        self._map_stop.set()
        if self._map_thread is not None:
            self._map_thread.join(5.0)
            self._map_thread = None
            self._publish_map()  # the final map, so a subscriber gets the whole run
        self._meeting_stop.set()
        if self._meeting_thread is not None:
            self._meeting_thread.join(5.0)
            self._meeting_thread = None
        meeting, self._meeting_session = self._meeting_session, None
        if meeting is not None:
            try:
                meeting.close()
            except Exception as exc:  # noqa: BLE001 - close can time out on a lossy link
                log.warning("zenoh meeting-point session close: %s", exc)
        session, self.session = self.session, None
        self._pubs, self._queryable, self._token, self._pose_sub = {}, None, None, None
        if session is not None:
            try:
                session.close()  # undeclares the token, the queryable and the publishers
            except Exception as exc:  # noqa: BLE001 - close can time out on a lossy link
                log.warning("zenoh session close: %s", exc)

    # -- internals --------------------------------------------------------------------

    def _meeting_free(self) -> bool:
        _, host, port = endpoint_host_port(self.meeting or "")
        return port is not None and sockets.tcp_port_free(host, port)

    def _join_meeting(self) -> None:
        """Note who holds the meeting point; a joined daemon (not next to a router) then
        watches for the chance to take it over."""
        self.holds_meeting = False
        # The data session connected to the holder while it opened.
        self.router_at_meeting = bool(list(self.session.info.routers_zid()))
        if self.router_at_meeting:
            # rmw_zenohd next to ROS 2, or a zenohd: the meeting point for good; never
            # compete for its port (a restarted router would find it taken).
            return
        self._meeting_stop.clear()
        self._meeting_thread = threading.Thread(target=self._watch_meeting, daemon=True,
                                                name="zenoh-meeting-point")
        self._meeting_thread.start()

    def _take_meeting(self) -> bool:
        """Open a data-less session that holds the meeting point (a holder that exited left
        it); False when it is taken."""
        if not self._meeting_free():
            return False
        own = [e for e in self.listening if e != EPHEMERAL_LOOPBACK]
        try:
            self._meeting_session = zenoh.open(meeting_point_config(self.meeting, own))
        except zenoh.ZError:
            return False  # another daemon took it between the check and the bind
        return True

    def _watch_meeting(self) -> None:
        while not self._meeting_stop.wait(TAKEOVER_INTERVAL):
            if self._take_meeting():
                self.holds_meeting = True
                log.info("zenoh: took over the meeting point %s (its holder exited)",
                         self.meeting)
                return

    def _set_alive(self, alive: bool) -> None:
        if self.session is None:
            return
        if alive and self._token is None:
            self._token = self.session.liveliness().declare_token(self.alive_key)
        elif not alive and self._token is not None:
            token, self._token = self._token, None
            token.undeclare()

    def _encode_map(self) -> tuple[bytes, bytes] | None:
        """The map message as of now and its attachment (the latest scan's sequence and
        stamp), None before the first scan (or without tracking)."""
        snapshot = self.map_source() if self.map_source is not None else None
        if snapshot is None:
            return None
        stamp, sequence, lines = snapshot
        return (payloads.encode_map(stamp, sequence, lines, sensor=self.sensor),
                payloads.stamp_attachment(sequence, stamp))

    def _publish_map(self) -> None:
        """Encode and put the map (on the map thread, or at close); errors are logged."""
        pub = self._pubs.get("map")
        if pub is None:
            return
        try:
            with self._map_lock:
                encoded = self._encode_map()
                if encoded is None:
                    return
                pub.put(encoded[0], attachment=encoded[1])
                self.maps_published += 1
        except Exception as exc:  # noqa: BLE001 - the next period tries again
            log.warning("zenoh: map publish failed: %s: %s", type(exc).__name__, exc)

    def _map_loop(self) -> None:
        period = 1.0 / self.map_rate
        while not self._map_stop.wait(period):
            self._publish_map()

    def _on_query(self, query: zenoh.Query) -> None:
        # Runs on a Zenoh thread: reads the latest payloads under the lock; the map is
        # snapshot and encoded here, off the scan path.
        with query:
            with self._lock:
                latest = dict(self._latest)
            for name, (body, encoding) in latest.items():
                key = self.keys[name]
                if query.key_expr.intersects(zenoh.KeyExpr(key)):
                    query.reply(key, body, encoding=encoding)
            key = self.keys["map"]
            if self.map_source is not None and query.key_expr.intersects(zenoh.KeyExpr(key)):
                try:
                    encoded = self._encode_map()
                except Exception as exc:  # noqa: BLE001 - a failed snapshot fails this reply only
                    log.warning("zenoh: map query failed: %s: %s", type(exc).__name__, exc)
                    encoded = None
                if encoded is not None:
                    query.reply(key, encoded[0], encoding=JSON)
