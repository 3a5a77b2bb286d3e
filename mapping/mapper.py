"""Tracked lines and a line map from a stream of scans, sans-I/O: the one object the
service feeds.

    mapper = LineMapper(MapperParams())
    step = mapper.update(lines, ranges, angles, stamp=t, sequence=n,
                         odometry=None, pose=None)
    step.track_ids     # one stable track id per line, in line order
    step.pose          # the sensor's pose in the world frame, with covariance and source
    mapper.map_lines() # the line map (world frame), safe to call from another thread

Three sources of motion, one mechanism:
- nothing given: a constant-velocity prior that the lines correct (a static sensor stays put);
- ``odometry``: the sensor's pose in the odometry's frame at this scan; its change since the
  previous scan is the prior that the lines correct;
- ``pose``: a trusted pose of the sensor in the world frame, used as it is.
The world frame is the first scan's sensor frame, the odometry's frame (the first pose is
the first odometry reading) or the given poses' frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mapping.line import Line
from mapping.linemap import LineMap, MapLine
from mapping.lineset import LineSet, compose, invert
from mapping.registration import Motion, RegistrationParams, register
from mapping.tracking import TrackerParams

__all__ = ["LineMapper", "MapperParams", "MapperStep", "Pose", "POSE_SOURCES"]

#: What a published pose came from: ``lines`` (registration, constant-velocity prior),
#: ``odom+lines`` (registration with the odometry as prior), ``odom`` (odometry only: the
#: lines did not constrain it), ``log`` (a trusted pose, as given), ``first`` (the first scan).
POSE_SOURCES = ("first", "lines", "odom+lines", "odom", "log")


@dataclass(frozen=True)
class MapperParams:
    """Parameters of :class:`LineMapper`.

    tracker: the map's association, fusion, birth and death (`TrackerParams`).
    registration: the line registration (`RegistrationParams`).
    """

    tracker: TrackerParams = field(default_factory=TrackerParams)
    registration: RegistrationParams = field(default_factory=RegistrationParams)


@dataclass(frozen=True, eq=False)
class Pose:
    """The sensor's pose in the world frame at one scan.

    stamp: s (the scan's); sequence: the scan's. x, y: metres; theta: rad (the scan frame's
    axes in the world). covariance: 3x3 of (x, y, theta). source: one of :data:`POSE_SOURCES`.
    degenerate: the lines did not constrain the pose in some direction.
    """

    stamp: float
    sequence: int
    x: float
    y: float
    theta: float
    covariance: np.ndarray
    source: str
    degenerate: bool = False

    @property
    def xytheta(self) -> np.ndarray:
        return np.array([self.x, self.y, self.theta])


@dataclass(frozen=True, eq=False)
class MapperStep:
    """What one :meth:`LineMapper.update` gives: ``track_ids`` (one per line, in order),
    ``pose`` and ``motion`` (the registration's result, None when it did not run)."""

    track_ids: list[int]
    pose: Pose
    motion: Motion | None


class LineMapper:
    """Tracks, poses and the line map of one sensor's stream of scans."""

    def __init__(self, params: MapperParams | None = None) -> None:
        self.params = params if params is not None else MapperParams()
        if not isinstance(self.params, MapperParams):
            raise ValueError(f"params must be a MapperParams, got {type(self.params).__name__}")
        self.map = LineMap(self.params.tracker)
        self._pose: np.ndarray | None = None
        self._velocity = np.zeros(3)  # last motion, previous sensor frame
        self._odometry: np.ndarray | None = None

    def update(self, lines: list[Line], ranges=None, angles=None, *, stamp: float = math.nan,
               sequence: int = 0, odometry=None, pose=None) -> MapperStep:
        """One scan: its ``lines`` (scan frame), the scan's ``ranges``/``angles`` (metres,
        radians; for the point-to-line refinement and the free-space rule), its ``stamp``
        (s) and ``sequence``, and at most one of ``odometry`` / ``pose`` (x m, y m, theta rad)."""
        scan = LineSet.from_lines(lines, ranges, angles)
        motion = None
        if pose is not None:
            world_pose = np.asarray(pose, dtype=float)
            cov, source, degenerate = np.zeros((3, 3)), "log", False
        elif self._pose is None:
            world_pose = np.asarray(odometry, dtype=float) if odometry is not None else np.zeros(3)
            cov, source, degenerate = np.zeros((3, 3)), "first", False
        else:
            if odometry is not None and self._odometry is not None:
                step = compose(invert(self._odometry), odometry)
                source = "odom+lines"
            else:
                step = self._velocity
                source = "lines"
            prior = compose(self._pose, step)
            motion = register(scan, self.map.reference(), prior=prior, params=self.params.registration)
            world_pose, cov, degenerate = motion.pose, motion.covariance, motion.degenerate
        if self._pose is not None:
            self._velocity = compose(invert(self._pose), world_pose)
        self._pose = world_pose
        if odometry is not None:
            self._odometry = np.asarray(odometry, dtype=float)
        ids = self.map.update(scan.transformed(world_pose), stamp, origin=world_pose, ranges=ranges, angles=angles)
        return MapperStep([int(i) for i in ids],
                          Pose(stamp, int(sequence), *(float(v) for v in world_pose), cov, source, degenerate),
                          motion)

    def map_lines(self) -> list[MapLine]:
        """The line map (world frame): see `mapping.linemap.LineMap.map_lines`."""
        return self.map.map_lines()
