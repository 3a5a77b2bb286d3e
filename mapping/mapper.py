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

The prior's covariance grows with the odometry step's distance and rotation
(``MapperParams.odometry_*``) or is the constant-velocity prediction's
(``velocity_std``). The scan is registered (`mapping.registration.register`) to the previous
scan's lines (world frame), or to the map's confirmed tracks while the previous scan has
fewer than ``min_reference`` lines. ``MapperParams.reference="map"``: to the map's tracks
within reach of the prior pose, and when those explain less of the scan than the
registration's ``accept_support`` (new ground, tracks not yet confirmed) also to the
previous scan's lines, the better-supported motion winning.
When no line matches at all, the pose is the prior's, with its covariance, ``degenerate``
and ``source`` ``odom`` or ``velocity``. A registered step is refined on the raw readings
against the previous scan's (`mapping.scanmatch`, ``MapperParams.scan_match``), the lines'
step as its prior; ``MapperStep.motion`` stays the registration's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mapping.line import Line, frozen_instance
from mapping.linemap import LineMap, MapLine
from mapping.lineset import LineSet, kernel_array
from mapping.registration import Motion, RegistrationParams, register_own
from mapping.scanmatch import ScanMatchParams, dense_refined_own, dense_scan_own
from mapping.tracking import TrackerParams

__all__ = ["LineMapper", "MapperParams", "MapperStep", "Pose", "POSE_SOURCES", "REFERENCES"]

#: What a published pose came from: ``lines`` (registration, constant-velocity prior),
#: ``odom+lines`` (registration with the odometry as prior), ``odom`` (odometry only: the
#: lines matched nothing), ``velocity`` (the constant-velocity prediction only: the lines
#: matched nothing), ``log`` (a trusted pose, as given), ``first`` (the first scan).
POSE_SOURCES = ("first", "lines", "odom+lines", "odom", "velocity", "log")

#: What a scan is registered to first (`MapperParams.reference`).
REFERENCES = ("previous", "map")


@dataclass(frozen=True)
class MapperParams:
    """Parameters of :class:`LineMapper`.

    tracker: the map's association, fusion, birth and death (`TrackerParams`).
    registration: the line registration (`RegistrationParams`).
    odometry_std: (metres, rad) standard deviations of an odometry step of no motion.
    odometry_per_metre: (metres, rad) standard deviations added per metre travelled.
    odometry_per_rad: (metres, rad) standard deviations added per radian turned.
    velocity_std: (metres, rad) standard deviations of the constant-velocity prediction
        (per scan; a sensor may start, stop or turn at any time).
    min_reference: reference lines below which the scan is registered to the previous
        scan's lines instead of the map's (the first scans, before tracks are confirmed).
    reference_margin: metres; map lines farther from the prior pose than the scan's
        farthest line end point plus this are not given to the registration.
    scan_match: the dense refinement of each registered step on the raw readings against the
        previous scan's (`mapping.scanmatch`), the lines' motion as its prior; None: off.
    """

    tracker: TrackerParams = field(default_factory=TrackerParams)
    registration: RegistrationParams = field(default_factory=RegistrationParams)
    odometry_std: tuple[float, float] = (0.02, math.radians(1.0))
    odometry_per_metre: tuple[float, float] = (0.1, math.radians(5.0))
    odometry_per_rad: tuple[float, float] = (0.05, 0.15)
    velocity_std: tuple[float, float] = (0.3, math.radians(15.0))
    reference: str = "previous"
    min_reference: int = 3
    reference_margin: float = 2.0
    scan_match: ScanMatchParams | None = field(default_factory=ScanMatchParams)

    def __post_init__(self) -> None:
        for name in ("odometry_std", "odometry_per_metre", "odometry_per_rad", "velocity_std"):
            value = getattr(self, name)
            if len(value) != 2 or not all(math.isfinite(v) and v >= 0 for v in value):
                raise ValueError(f"MapperParams.{name} must be (metres, rad), both finite and >= 0, got {value!r}")
        if self.reference not in REFERENCES:
            raise ValueError(f"MapperParams.reference must be one of {', '.join(REFERENCES)}, got {self.reference!r}")
        if not (isinstance(self.min_reference, int) and self.min_reference >= 0):
            raise ValueError(f"MapperParams.min_reference must be an integer >= 0, got {self.min_reference!r}")
        if self.scan_match is not None and not isinstance(self.scan_match, ScanMatchParams):
            raise ValueError(f"MapperParams.scan_match must be a ScanMatchParams or None, got {self.scan_match!r}")
        if not (math.isfinite(self.reference_margin) and self.reference_margin >= 0):
            raise ValueError(f"MapperParams.reference_margin must be a finite number >= 0 (metres), "
                             f"got {self.reference_margin!r}")

    def odometry_covariance(self, step) -> np.ndarray:
        """3x3 covariance (m^2, m rad, rad^2) of an odometry ``step`` (x m, y m, theta rad)."""
        return self._odometry_covariance(*_floats(step))

    def _odometry_covariance(self, x: float, y: float, theta: float) -> np.ndarray:
        dist, turn = math.hypot(x, y), abs(theta)
        sxy = self.odometry_std[0] + self.odometry_per_metre[0] * dist + self.odometry_per_rad[0] * turn
        sth = self.odometry_std[1] + self.odometry_per_metre[1] * dist + self.odometry_per_rad[1] * turn
        vxy, vth = sxy * sxy, sth * sth
        # from a flat list: the same C-contiguous 3x3 as a nested list's, in less time
        return np.array([vxy, 0.0, 0.0, 0.0, vxy, 0.0, 0.0, 0.0, vth]).reshape(3, 3)

    def velocity_covariance(self) -> np.ndarray:
        """3x3 covariance of the constant-velocity prediction of one scan."""
        sxy, sth = self.velocity_std
        return np.diag([sxy * sxy, sxy * sxy, sth * sth])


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


#: Map lines above which the reference is cut to those within reach (below, the cut costs
#: more than the registration saves).
_FILTER_ABOVE = 48


class LineMapper:
    """Tracks, poses and the line map of one sensor's stream of scans."""

    def __init__(self, params: MapperParams | None = None) -> None:
        self.params = params if params is not None else MapperParams()
        if not isinstance(self.params, MapperParams):
            raise ValueError(f"params must be a MapperParams, got {type(self.params).__name__}")
        self.map = LineMap(self.params.tracker)
        self._pose: np.ndarray | None = None
        # (previous pose, pose) of the last motion, or None for none: its step (the
        # constant-velocity prior) is made only for a scan without odometry
        self._moved: tuple[np.ndarray, np.ndarray] | None = None
        self._odometry: np.ndarray | None = None
        self._previous: LineSet = LineSet.empty()  # the previous scan's lines, world frame
        self._dense = None  # the previous scan's readings (`mapping.scanmatch.DenseScan`)

    def update(self, lines: list[Line], ranges=None, angles=None, *, stamp: float = math.nan,
               sequence: int = 0, odometry=None, pose=None) -> MapperStep:
        """One scan: its ``lines`` (scan frame), the scan's ``ranges``/``angles`` (metres,
        radians; for the point-to-line refinement and the free-space rule), its ``stamp``
        (s) and ``sequence``, and at most one of ``odometry`` / ``pose`` (x m, y m, theta rad)."""
        # once for every kernel below (a driver's scan is read-only: each would copy it)
        ranges = kernel_array(ranges) if ranges is not None else None
        angles = kernel_array(angles) if angles is not None else None
        scan = LineSet.from_lines(lines, ranges, angles)
        motion = None
        if pose is not None:
            world_pose = np.array(pose, dtype=float)  # a copy: kept as the next scan's previous pose
            cov, source, degenerate = np.zeros((3, 3)), "log", False
        elif self._pose is None:
            world_pose = np.array(odometry, dtype=float) if odometry is not None else np.zeros(3)
            cov, source, degenerate = np.zeros((3, 3)), "first", False
        else:
            if odometry is not None and self._odometry is not None:
                step = _step(self._odometry, odometry)
                step_cov, source, fallback = self.params._odometry_covariance(*step), "odom+lines", "odom"
            else:
                step = (0.0, 0.0, 0.0) if self._moved is None else _step(*self._moved)
                step_cov, source, fallback = self.params.velocity_covariance(), "lines", "velocity"
            # the previous pose's floats and trig, once for the prior and the dense refinement
            ax, ay, at = self._pose.tolist()  # float64 (3,): every path below makes the pose so
            previous = (ax, ay, at, math.cos(at), math.sin(at))
            prior = np.array(_composed_floats(*previous, *step))
            # The step's covariance is in the previous sensor frame, the prior's in the world. Both
            # step covariances are isotropic in (x, y) and uncorrelated with theta: the same in any
            # frame (what `_rotated_covariance` returns for them).
            prior_cov = step_cov
            reg = self.params.registration
            if self.params.reference == "previous" and len(self._previous) >= self.params.min_reference:
                motion, registered = register_own(scan, self._previous, prior, prior_cov, reg)
            else:
                reference = self._reference(scan, prior)
                motion, registered = register_own(scan, reference, prior, prior_cov, reg)
                if motion.support < reg.accept_support and reference is not self._previous and len(self._previous):
                    # the map does not explain the scan (new ground, tracks not yet confirmed): the
                    # previous scan may
                    again = register_own(scan, self._previous, prior, prior_cov, reg)
                    if again[0].support > motion.support:
                        motion, registered = again
            if motion.matched == 0:
                world_pose, cov, degenerate, source = prior, motion.covariance, True, fallback
            else:
                world_pose, cov, degenerate = registered, motion.covariance, motion.degenerate
        dense = None
        if self.params.scan_match is not None and pose is None and ranges is not None and angles is not None:
            if motion is not None and motion.matched and self._dense is not None:
                dense, world_pose, cov, degenerate = self._scan_match(ranges, angles, world_pose, cov, degenerate,
                                                                      previous)
            else:
                dense = dense_scan_own(ranges, angles, self.params.scan_match)
        self._dense = dense
        if self._pose is not None:
            # A degenerate registration's step is partly the prior's own: fed back as the next
            # velocity it would carry a static sensor along a corridor's axis for ever.
            self._moved = None if degenerate else (self._pose, world_pose)
        self._pose = world_pose
        if odometry is not None:
            self._odometry = np.asarray(odometry, dtype=float)
        # its readings are not needed in the world frame (the map and the next registration's
        # reference read none)
        world = scan.transformed_lines(world_pose)
        self._previous = world
        ids = self.map.update_own(world, stamp, world_pose, ranges, angles)
        x, y, theta = world_pose.tolist()  # a float64 (3,) array on every path above
        published = frozen_instance(Pose, stamp=stamp, sequence=int(sequence), x=x, y=y, theta=theta, covariance=cov,
                                    source=source, degenerate=degenerate)
        return frozen_instance(MapperStep, track_ids=np.asarray(ids, dtype=np.int64).tolist(), pose=published,
                               motion=motion)

    def _scan_match(self, ranges, angles, world_pose, cov, degenerate, previous):
        """(the scan's readings as `dense_scan` makes them, pose, covariance, degenerate) of the
        registered ``world_pose`` refined on the raw readings against the previous scan's, the
        registered step as the prior. ``degenerate`` stays the lines'. ``previous``: (x, y,
        theta, cos theta, sin theta) of the previous pose (`update`'s)."""
        ax, ay, at, c, s = previous
        # _between(self._pose, world_pose), its terms as there
        step = _composed(-c * ax - s * ay, s * ax - c * ay, _wrap(-at), world_pose)
        # R(at) for the covariance into the previous sensor frame and back: R(-at) is its
        # transpose to the bit (cos(-at), sin(-at) are cos(at), -sin(at) exactly)
        rot = _rotation(c, s)
        # the mapper's own arrays, the step finite and the covariance the registration's (or the
        # prior's) rotated: checked only where the beams changed (refine_motion raises there)
        dense, refined = dense_refined_own(self._dense, ranges, angles, step, _rotated_covariance(cov, rot.T),
                                           self.params.scan_match)
        if not refined.matched:
            return dense, world_pose, cov, degenerate
        # _compose(self._pose, refined.pose), from the motion's floats
        pose = np.array([ax + c * refined.x - s * refined.y, ay + s * refined.x + c * refined.y,
                         _wrap(at + refined.theta)])
        return dense, pose, _rotated_covariance(refined.covariance, rot), degenerate

    def _reference(self, scan: LineSet, prior: np.ndarray) -> LineSet:
        """What the scan is registered to: the map's confirmed tracks within reach of the
        prior pose, or the previous scan's lines while the map has fewer than
        ``min_reference``."""
        reference = self.map.reference()
        if len(reference) > _FILTER_ABOVE and len(scan.segments):
            reach = float(np.max(np.hypot(scan.segments[..., 0], scan.segments[..., 1]))) + self.params.reference_margin
            ends = reference.segments - prior[:2]
            near = np.min(np.hypot(ends[..., 0], ends[..., 1]), axis=1) <= reach
            keep = np.zeros(len(reference), dtype=bool)
            keep[reference.segment_line[near]] = True
            if not keep.all():
                reference = _subset(reference, keep)
        if len(reference) < self.params.min_reference:
            return self._previous
        return reference

    def map_lines(self) -> list[MapLine]:
        """The line map (world frame): see `mapping.linemap.LineMap.map_lines`."""
        return self.map.map_lines()


def _wrap(angle: float) -> float:
    """``angle`` (rad) wrapped into (-pi, pi], as `mapping.lineset.wrap_angle` (scalar)."""
    return math.pi - (math.pi - angle) % (2 * math.pi)


def _floats(pose):
    """(x, y, theta) of a pose as Python floats, each as ``float()`` of its element gives it
    (a float64 (3,) array's ``tolist()``: a fraction of three indexings)."""
    if type(pose) is np.ndarray and pose.dtype == _FLOAT64 and pose.shape == (3,):
        return pose.tolist()
    return float(pose[0]), float(pose[1]), float(pose[2])


_FLOAT64 = np.dtype(float)


def _compose(a, b) -> np.ndarray:
    """`mapping.lineset.compose` of two poses, in scalar arithmetic (the mapper's per-scan
    poses: numpy's per-call overhead is most of the cost)."""
    return _composed(*_floats(a), b)


def _composed(ax: float, ay: float, at: float, b) -> np.ndarray:
    return np.array(_composed_floats(ax, ay, at, math.cos(at), math.sin(at), *_floats(b)))


def _between(a, b) -> np.ndarray:
    """The pose of ``b`` in the frame of ``a``: ``compose(invert(a), b)``, in scalar
    arithmetic, step for step as those two (the same numbers to the last bit)."""
    return np.array(_step(a, b))


def _step(a, b) -> tuple[float, float, float]:
    """`_between` of ``a`` and ``b`` as floats."""
    ax, ay, at = _floats(a)
    c, s = math.cos(at), math.sin(at)
    at = _wrap(-at)
    return _composed_floats(-c * ax - s * ay, s * ax - c * ay, at, math.cos(at), math.sin(at), *_floats(b))


def _composed_floats(ax: float, ay: float, at: float, c: float, s: float, bx: float, by: float,
                     bt: float) -> tuple[float, float, float]:
    """(ax, ay, at) composed with (bx, by, bt), ``c``, ``s`` the cos and sin of ``at``."""
    return ax + c * bx - s * by, ay + s * bx + c * by, _wrap(at + bt)


def _rotation(c: float, s: float) -> np.ndarray:
    """The 3x3 rotation of (x, y) whose angle has cosine ``c`` and sine ``s``."""
    # from a flat list: the same C-contiguous 3x3 as a nested list's, in 0.7 of the time
    return np.array([c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0]).reshape(3, 3)


def _rotated_covariance(cov: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """rot cov rot^T of the 3x3 ``cov`` and rotation ``rot`` (`_rotation`, or its transpose);
    ``cov`` itself when it is isotropic in (x, y) and uncorrelated with theta (as the odometry
    and constant-velocity covariances are), which no rotation changes."""
    (c00, c01, c02), (c10, c11, c12), (c20, c21, _) = cov.tolist()
    if c00 == c11 and not (c01 or c10 or c02 or c12 or c20 or c21):
        return cov
    # ndarray.dot: the same BLAS product as @ to the bit, without the matmul ufunc's overhead
    return rot.dot(cov).dot(rot.T)


def _subset(lines: LineSet, keep: np.ndarray) -> LineSet:
    """The lines of ``lines`` where ``keep`` (n,) is True, renumbered."""
    new_index = np.cumsum(keep) - 1
    seg = keep[lines.segment_line]
    pts = keep[lines.point_line]
    return LineSet(lines.r[keep], lines.alpha[keep], lines.covariance[keep], lines.segments[seg],
                   new_index[lines.segment_line[seg]], lines.points[pts], new_index[lines.point_line[pts]],
                   lines.n_points[keep])
