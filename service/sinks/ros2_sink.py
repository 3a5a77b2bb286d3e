"""Publish every scan as a ROS 2 ``sensor_msgs/msg/LaserScan`` and its lines as a
``visualization_msgs/msg/MarkerArray`` the way ``rmw_zenoh`` does (``--ros2``), so ROS 2
tools on an rmw_zenoh system (``ros2 topic echo /scan``, rviz2) see them with no ROS
installed here.

Wire conventions: :mod:`service.ros2.rmw_zenoh` (keys, liveliness tokens, GIDs, the
attachment); payloads: :mod:`service.ros2.cdr`. On open the sink declares the liveliness
tokens of one node (id 0) and of its two publishers (ids 1 and 2: the scan topic with
``SENSOR_DATA_QOS``, the lines topic with ``DEFAULT_QOS``) and a publisher on each data
key; per scan it puts the CDR of each message (each Marker's id the line's track id
with tracking on, so rviz2 keeps a wall's marker from scan to scan; else its index) with its own attachment (a per-publisher
sequence number from 1, the scan's host timestamp in ns, the publisher's GID). Close
undeclares the tokens, so a ROS graph sees the node leave.

The sink uses the native Zenoh sink's session (``session_of()``), not a session of its
own: that session already has the service's endpoints (the local meeting point,
``--listen``, ``--connect`` to ``rmw_zenohd``, ``--zenoh-config``), and a second session
with the same config could not listen on the same ports, while one that only connected to
the first would not be routed on by it (Zenoh peers do not forward for each other). The
two sinks keep their own SinkRunner threads; a reopened Zenoh sink (a new session, a new
Zenoh id) makes this sink's next put raise :class:`SinkBroken`, and its reopen declares
the node anew on the new session.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

import zenoh

from service.ros2 import cdr, rmw_zenoh
from service.ros2.messages import LASER_SCAN, MARKER_ARRAY
from service.ros2.typehash import type_hash
from service.sinks import ScanStats, Sink, SinkBroken

log = logging.getLogger("scanlines.ros2")

#: Entity ids within the sink's node (rmw_zenoh numbers a context's entities from 0).
NODE_ID, SCAN_PUBLISHER_ID, LINES_PUBLISHER_ID = 0, 1, 2


def _stamp_ns(timestamp: float) -> int:
    """The source timestamp of a sample, ns since the UNIX epoch: the scan's host
    timestamp (s), or now when the scan has none."""
    return round(timestamp * 1e9) if math.isfinite(timestamp) else time.time_ns()


class Ros2Publisher:
    """One rmw_zenoh publisher: its :class:`~service.ros2.rmw_zenoh.Entity`, the Zenoh
    publisher on its data key, its liveliness token and its sequence number (the last
    one put; the first put is 1)."""

    def __init__(self, session: zenoh.Session, entity: rmw_zenoh.Entity,
                 qos: rmw_zenoh.QoS) -> None:
        self.entity = entity
        self.sequence = 0
        reliability = (zenoh.Reliability.BEST_EFFORT
                       if qos.reliability == rmw_zenoh.Reliability.BEST_EFFORT
                       else zenoh.Reliability.RELIABLE)
        # DROP for both: a slow ROS subscriber never throttles the scan path.
        self.publisher = session.declare_publisher(
            entity.key, congestion_control=zenoh.CongestionControl.DROP, reliability=reliability)
        self.token = session.liveliness().declare_token(entity.token)

    def put(self, payload: bytes, stamp_ns: int) -> None:
        self.sequence += 1
        self.publisher.put(payload, attachment=rmw_zenoh.encode_attachment(
            self.sequence, stamp_ns, self.entity.gid))

    def undeclare(self) -> None:
        for what in (self.token, self.publisher):
            try:
                what.undeclare()
            except Exception as exc:  # noqa: BLE001 - the session may be closed already
                log.debug("ros2: undeclare %s: %s", self.entity.key, exc)


class Ros2Sink(Sink):
    """Parameters: ``session_of`` returns the open Zenoh session to publish on (the Zenoh
    sink's), None while there is none; ``domain_id`` the ROS domain (``ROS_DOMAIN_ID``);
    ``node_name``, ``namespace`` the node's; ``scan_topic``, ``lines_topic`` relative to
    the namespace or absolute; ``frame_id`` and ``style`` of the messages.

    After :meth:`open`: ``node`` the node's entity, ``scan`` and ``lines`` the
    publishers (:class:`Ros2Publisher`)."""

    name = "ros2"

    def __init__(self, session_of: Callable[[], zenoh.Session | None], *, domain_id: int = 0,
                 node_name: str = "scanlines", namespace: str = "/", scan_topic: str = "scan",
                 lines_topic: str = "lines", frame_id: str = "laser",
                 style: cdr.MarkerStyle | None = None) -> None:
        self.session_of = session_of
        self.domain_id = domain_id
        self.node_name = rmw_zenoh.check_node_name(node_name)
        self.namespace = rmw_zenoh.check_namespace(namespace)
        self.scan_topic = rmw_zenoh.fully_qualified_name(scan_topic, self.namespace)
        self.lines_topic = rmw_zenoh.fully_qualified_name(lines_topic, self.namespace)
        self.frame_id = frame_id
        self.style = style or cdr.MarkerStyle(frame_id=frame_id)
        self.node: rmw_zenoh.Entity | None = None
        self.scan: Ros2Publisher | None = None
        self.lines: Ros2Publisher | None = None
        self._session: zenoh.Session | None = None
        self._node_token = None

    def open(self) -> None:
        session = self.session_of()
        if session is None:
            raise SinkBroken("ros2: the Zenoh session is not open (yet)")
        zid = str(session.info.zid())
        self._session = session
        try:
            self.node = rmw_zenoh.node_entity(self.domain_id, zid, NODE_ID, self.node_name,
                                              self.namespace)
            self._node_token = session.liveliness().declare_token(self.node.token)
            self.scan = Ros2Publisher(session, rmw_zenoh.publisher_entity(
                self.domain_id, zid, NODE_ID, SCAN_PUBLISHER_ID, self.node_name, self.scan_topic,
                LASER_SCAN, type_hash(LASER_SCAN), rmw_zenoh.SENSOR_DATA_QOS, self.namespace),
                rmw_zenoh.SENSOR_DATA_QOS)
            self.lines = Ros2Publisher(session, rmw_zenoh.publisher_entity(
                self.domain_id, zid, NODE_ID, LINES_PUBLISHER_ID, self.node_name,
                self.lines_topic, MARKER_ARRAY, type_hash(MARKER_ARRAY), rmw_zenoh.DEFAULT_QOS,
                self.namespace), rmw_zenoh.DEFAULT_QOS)
        except BaseException:
            self.close()
            raise

    def publish(self, scan: Any, lines: list, stats: ScanStats) -> None:
        if self.scan is None or self.lines is None:
            raise SinkBroken("ros2: publish before open")
        if self.session_of() is not self._session:
            raise SinkBroken("ros2: the Zenoh session was reopened; declaring the node anew")
        stamp = _stamp_ns(scan.timestamp)
        self.scan.put(cdr.encode_laser_scan(scan, self.frame_id), stamp)
        ids = None if stats.tracking is None else stats.tracking.track_ids
        self.lines.put(cdr.encode_marker_array(scan, lines, self.style, ids), stamp)

    def close(self) -> None:
        publishers = [p for p in (self.lines, self.scan) if p is not None]
        token, self._node_token = self._node_token, None
        self.scan = self.lines = None
        self._session = None
        for pub in publishers:
            pub.undeclare()
        if token is not None:
            try:
                token.undeclare()
            except Exception as exc:  # noqa: BLE001 - the session may be closed already
                log.debug("ros2: undeclare the node token: %s", exc)


__all__ = ["LINES_PUBLISHER_ID", "NODE_ID", "SCAN_PUBLISHER_ID", "Ros2Publisher", "Ros2Sink"]
