"""Publish lines, scans and status over Zenoh.

Keys under ``<prefix>/<sensor>/``: ``lines`` (JSON, ``application/json``),
``scan`` (binary, ``application/octet-stream;scanlines/scan/v1``), ``status``
(JSON); payloads in :mod:`service.payloads`. A liveliness token
``<prefix>/<sensor>/alive`` exists while scans are arriving, and a queryable
on ``<prefix>/<sensor>/**`` answers a get with the latest lines, scan and
status, each on its own concrete key. Publishers use
``CongestionControl.DROP`` so a slow subscriber never throttles the service.

The session is closed in :meth:`ZenohSink.close` (always: a Zenoh session
with live callbacks keeps the interpreter from exiting, see
``../shared/notes/zenoh-rerun.md``).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import zenoh

from service import payloads, sockets
from service.sinks import DeviceEvent, ScanStats, Sink
from service.zenoh_config import (
    configured_listen,
    endpoint_host_port,
    open_error_message,
    real_endpoints,
)

log = logging.getLogger("scanlines.zenoh")

SCAN_ENCODING = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(payloads.SCAN_SCHEMA)
JSON = zenoh.Encoding.APPLICATION_JSON


#: Seconds open() waits for the meeting point's listener to appear (Zenoh binds it in the
#: background when the open's listen timeout is short, see zenoh_config.local_mesh_config).
MEETING_BIND_WAIT = 1.0


class ZenohOpenError(RuntimeError):
    """The session could not open (an endpoint in use, a bad TLS file, ...): exit status 2,
    one short line (Zenoh's own message carries Rust source paths)."""

    exit_code = 2


class ZenohSink(Sink):
    """Parameters: ``config`` a :class:`zenoh.Config` (see :mod:`service.zenoh_config`);
    ``prefix``, ``sensor`` the key chunks; ``method`` reported in the lines message;
    ``publish_scan`` whether to publish every scan too; ``meeting`` the local meeting
    point when ``config`` is :func:`~service.zenoh_config.local_mesh_config`;
    ``listen_option`` the option an endpoint-in-use error names.

    After :meth:`open`: ``listening`` the endpoints the session really listens on (from
    the kernel's socket table; the configured ones where that is unavailable) and
    ``holds_meeting`` whether this session got the meeting point (None: unknown)."""

    name = "zenoh"

    def __init__(self, config: zenoh.Config, *, prefix: str = "scanlines", sensor: str = "lms0",
                 method: str = "wsac", publish_scan: bool = True, meeting: str | None = None,
                 listen_option: str = "--listen") -> None:
        self.config = config
        self.meeting = meeting
        self.listen_option = listen_option
        self.listening: list[str] = []
        self.holds_meeting: bool | None = None
        self.prefix, self.sensor, self.method = prefix, sensor, method
        self.publish_scan = publish_scan
        base = f"{prefix}/{sensor}"
        self.keys = {"lines": f"{base}/lines", "scan": f"{base}/scan", "status": f"{base}/status"}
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
        try:
            self.session = zenoh.open(self.config)
        except zenoh.ZError as exc:
            raise ZenohOpenError(open_error_message(exc, self.listen_option)) from None
        self._find_listeners(before)
        try:
            s = self.session
            drop = zenoh.CongestionControl.DROP
            self._pubs = {
                "lines": s.declare_publisher(self.keys["lines"], encoding=JSON, congestion_control=drop),
                "scan": s.declare_publisher(self.keys["scan"], encoding=SCAN_ENCODING,
                                            congestion_control=drop),
                "status": s.declare_publisher(self.keys["status"], encoding=JSON, congestion_control=drop),
            }
            self._queryable = s.declare_queryable(f"{self.prefix}/{self.sensor}/**", self._on_query)
        except BaseException:
            self.close()
            raise

    def publish(self, scan: Any, lines: list, stats: ScanStats) -> None:
        body = payloads.encode_lines(scan, lines, sensor=self.sensor, method=self.method,
                                     processing_s=stats.processing_s)
        att = payloads.attachment(scan)
        self._pubs["lines"].put(body, attachment=att)
        with self._lock:
            self._latest["lines"] = (body, JSON)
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
        session, self.session = self.session, None
        self._pubs, self._queryable, self._token = {}, None, None
        if session is not None:
            try:
                session.close()  # undeclares the token, the queryable and the publishers
            except Exception as exc:  # noqa: BLE001 - close can time out on a lossy link
                log.warning("zenoh session close: %s", exc)

    # -- internals --------------------------------------------------------------------

    def _find_listeners(self, before: set | None) -> None:
        """Set ``listening`` and ``holds_meeting`` from the sockets that appeared in open()."""
        configured = configured_listen(self.config)
        if before is None:
            self.listening = configured
            return
        meeting = endpoint_host_port(self.meeting) if self.meeting else None
        deadline = time.monotonic() + MEETING_BIND_WAIT
        while True:
            new = (sockets.own_listening() or set()) - before
            held = meeting is not None and any(b.port == meeting[2] for b in new)
            if (meeting is None or held or time.monotonic() > deadline
                    or not sockets.tcp_port_free(meeting[1], meeting[2])):
                break
            time.sleep(0.02)  # the meeting point is free: Zenoh's listener is about to bind it
        self.listening = real_endpoints(configured, new)
        self.holds_meeting = held if meeting is not None else None

    def _set_alive(self, alive: bool) -> None:
        if self.session is None:
            return
        if alive and self._token is None:
            self._token = self.session.liveliness().declare_token(self.alive_key)
        elif not alive and self._token is not None:
            token, self._token = self._token, None
            token.undeclare()

    def _on_query(self, query: zenoh.Query) -> None:
        # Runs on a Zenoh thread: only reads the latest payloads under the lock.
        with query:
            with self._lock:
                latest = dict(self._latest)
            for name, (body, encoding) in latest.items():
                key = self.keys[name]
                if query.key_expr.intersects(zenoh.KeyExpr(key)):
                    query.reply(key, body, encoding=encoding)
