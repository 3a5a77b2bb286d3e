"""Tracking in the service: the one :class:`mapping.mapper.LineMapper` of a sensor, fed by
the pipeline's worker, and the pose sources that give it a hint per scan.

::

    worker: lines = extract(scan) ─► ScanTracker(scan, lines) ─► MapperStep ─► ScanStats.tracking
                                       │ hint = pose_hint(scan)      (kind, x, y, theta) | None
                                       │   CarmenPoses  --poses odom|log (a CARMEN replay)
                                       │   PoseBuffer   --pose-key KEY  (JSON poses over Zenoh)
                                       └ map_snapshot() ─► the map publisher (another thread)

A pose hint is the *robot's* pose (x forward, REP 103), as CARMEN logs and odometry
publishers give it; the mapper works in sensor poses (the scan frame: x to the device's
right, y forward), so the hint is turned by ``compose(p, (0, 0, -pi/2))``
(:func:`sensor_pose`). ``kind`` is ``"odometry"`` (its change since the last scan is the
prior the lines correct) or ``"pose"`` (trusted, used as it is).
"""

from __future__ import annotations

import bisect
import json
import logging
import math
import threading
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from mapping.lineset import compose

log = logging.getLogger("scanlines")

#: What a pose hint is: fed to the mapper as ``odometry=`` or as ``pose=``.
HINT_KINDS = ("odometry", "pose")
#: The robot frame (x forward) to the scan frame (x to the device's right): -90 deg.
ROBOT_TO_SCAN = (0.0, 0.0, -math.pi / 2)

PoseHint = tuple[str, float, float, float]


def sensor_pose(robot_pose: Any) -> np.ndarray:
    """The scan frame's pose (x m, y m, theta rad) of a robot pose (x forward)."""
    return compose(robot_pose, ROBOT_TO_SCAN)


class CarmenPoses:
    """The pose hints of a CARMEN replay: ``mode`` ``"odom"`` (each scan's last ODOM record
    before it, as odometry) or ``"log"`` (its FLASER pose, trusted). ``record(sequence,
    pose, odometry)`` is called by the reader as it yields each scan; the worker's
    :meth:`__call__` takes the scan's entry (and forgets older ones, so the table stays as
    short as the hand-off between them)."""

    def __init__(self, mode: str) -> None:
        if mode not in ("odom", "log"):
            raise ValueError(f"CarmenPoses mode must be odom or log, got {mode!r}")
        self.mode = mode
        self._by_sequence: dict[int, tuple[float, float, float] | None] = {}
        self._lock = threading.Lock()

    def record(self, sequence: int, pose: tuple[float, float, float],
               odometry: tuple[float, float, float] | None) -> None:
        with self._lock:
            self._by_sequence[int(sequence)] = pose if self.mode == "log" else odometry

    def __call__(self, scan: Any) -> PoseHint | None:
        seq = int(scan.sequence)
        with self._lock:
            robot = self._by_sequence.pop(seq, None)
            for old in [s for s in self._by_sequence if s < seq]:
                del self._by_sequence[old]
        if robot is None:
            return None
        return ("pose" if self.mode == "log" else "odometry", *(float(v) for v in robot))


def parse_pose_sample(data: bytes) -> tuple[float, float, float, float]:
    """``{"stamp", "x", "y", "theta"}`` (s, m, m, rad; finite numbers) -> the tuple;
    ValueError saying what is wrong otherwise."""
    try:
        msg = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"not JSON ({exc})") from None
    if not isinstance(msg, dict):
        raise ValueError("not a JSON object")
    out = []
    for key in ("stamp", "x", "y", "theta"):
        v = msg.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{key!r} is {v!r}, not a finite number")
        out.append(float(v))
    return out[0], out[1], out[2], out[3]


class PoseBuffer:
    """The odometry poses of ``--pose-key`` (robot frame), newest last, and the hint of a
    scan: the last pose at or before the scan's stamp, if at most ``max_age`` s older.

    ``feed(payload)`` runs on Zenoh's thread: a malformed sample is counted
    (``malformed``) and skipped; ``__call__(scan)`` on the worker: a scan without a fresh
    pose (none yet, all newer, or stale) gets no hint (the mapper's constant-velocity
    prior), counted in ``missing`` and logged once."""

    def __init__(self, key: str, capacity: int = 512, max_age: float = 0.5) -> None:
        self.key = key
        self.max_age = max_age
        self._stamps: deque[float] = deque(maxlen=capacity)
        self._poses: deque[tuple[float, float, float]] = deque(maxlen=capacity)
        self._lock = threading.Lock()
        self.received = 0
        self.malformed = 0
        self.missing = 0
        self._reported_malformed = False
        self._reported_missing = False

    def feed(self, payload: bytes) -> None:
        try:
            stamp, x, y, theta = parse_pose_sample(payload)
        except ValueError as exc:
            self.malformed += 1
            if not self._reported_malformed:
                self._reported_malformed = True
                log.warning("--pose-key %s: skipping a malformed pose sample (%s); accepted: "
                            'JSON {"stamp": s, "x": m, "y": m, "theta": rad}', self.key, exc)
            return
        with self._lock:
            if self._stamps and stamp < self._stamps[-1]:  # out of order: keep the buffer sorted
                i = bisect.bisect_right(list(self._stamps), stamp)
                self._stamps.insert(i, stamp)
                self._poses.insert(i, (x, y, theta))
            else:
                self._stamps.append(stamp)
                self._poses.append((x, y, theta))
            self.received += 1

    def __call__(self, scan: Any) -> PoseHint | None:
        stamp = float(scan.timestamp)
        with self._lock:
            i = bisect.bisect_right(self._stamps, stamp) - 1 if math.isfinite(stamp) else -1
            found = (self._stamps[i], self._poses[i]) if i >= 0 else None
            newest = self._stamps[-1] if self._stamps else None
        if found is not None and stamp - found[0] <= self.max_age:
            return ("odometry", *found[1])
        self.missing += 1
        if not self._reported_missing:
            self._reported_missing = True
            why = ("no pose received yet" if newest is None else
                   "every pose is newer than the scan" if found is None else
                   f"the last pose before it is {stamp - found[0]:.2f} s old (> {self.max_age:g} s)")
            log.warning("--pose-key %s: no odometry for scan %s (%s): using the constant-velocity "
                        "prior while there is none (reported once)", self.key, scan.sequence, why)
        return None

    def counters(self) -> dict[str, int]:
        return {"poses_received": self.received, "poses_malformed": self.malformed,
                "poses_missing": self.missing}


def check_pose_options(cfg: Any, stream: str | None = None, has_odometry: bool = True) -> None:
    """ConfigError (naming the option) for pose sources ``cfg`` cannot use: ``--poses`` or
    ``--pose-key`` with ``--no-tracking``, both at once, ``--poses odom|log`` on a ``stream``
    that is not a CARMEN log (``stream``: what it is, e.g. "a live device"; None: a CARMEN
    log), ``--poses odom`` on a log ``has_odometry`` False (no ODOM records)."""
    from service.validators import OptionError

    if not cfg.tracking:
        for option, given in (("poses", cfg.poses != "none"), ("pose-key", cfg.pose_key)):
            if given:
                raise OptionError(option, "feeds tracking, which --no-tracking (tracking = "
                                  "false) turns off; drop one of them")
    if cfg.poses != "none" and cfg.pose_key is not None:
        raise OptionError("poses", f"{cfg.poses} and --pose-key {cfg.pose_key} are two motion "
                          "sources; give one")
    if cfg.poses != "none" and stream is not None:
        raise OptionError("poses", f"{cfg.poses}: only a CARMEN log carries poses, and this is "
                          f"{stream}; accepted here: none (odometry over Zenoh: --pose-key KEY)")
    if cfg.poses == "odom" and not has_odometry:
        raise OptionError("poses", "odom: the log has no ODOM records (raw odometry); "
                          "accepted for it: none, log (its FLASER poses)")


class ScanTracker:
    """One sensor's :class:`~mapping.mapper.LineMapper` behind the pipeline's ``track``
    hook: ``tracker(scan, lines) -> MapperStep``, with the scan's ``pose_hint`` (None: no
    hint source). :meth:`map_snapshot` may be called from any thread."""

    def __init__(self, mapper: Any = None, pose_hint: Callable[[Any], PoseHint | None] | None = None) -> None:
        if mapper is None:
            from mapping.mapper import LineMapper

            mapper = LineMapper()
        self.mapper = mapper
        self.pose_hint = pose_hint
        self._last: tuple[float, int] | None = None

    def __call__(self, scan: Any, lines: list) -> Any:
        hint = self.pose_hint(scan) if self.pose_hint is not None else None
        kwargs = {}
        if hint is not None:
            kind, x, y, theta = hint
            kwargs[kind] = sensor_pose((x, y, theta))
        step = self.mapper.update(lines, scan.ranges, scan.angles, stamp=float(scan.timestamp),
                                  sequence=int(scan.sequence), **kwargs)
        self._last = (float(scan.timestamp), int(scan.sequence))
        return step

    def map_snapshot(self) -> tuple[float, int, list] | None:
        """(stamp, sequence, map lines) of the map so far, None before the first scan; the
        stamp and sequence are the last scan's taken *before* the snapshot, so the map holds
        at least that scan."""
        last = self._last
        if last is None:
            return None
        return last[0], last[1], self.mapper.map_lines()

    def map_lines(self) -> list:
        return self.mapper.map_lines()

    def counters(self) -> dict[str, int]:
        get = getattr(self.pose_hint, "counters", None)
        return dict(get()) if get else {}


__all__ = ["HINT_KINDS", "ROBOT_TO_SCAN", "CarmenPoses", "PoseBuffer", "ScanTracker",
           "check_pose_options", "parse_pose_sample", "sensor_pose"]
