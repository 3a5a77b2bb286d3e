"""Line tracking across scans, sans-I/O: lines that keep their identity.

    tracker = LineTracker(TrackerParams())
    track_ids = tracker.update(lines, motion=None)   # one track id per line, in line order

Each scan's lines (`mapping.line.Line`, Hesse form (r, alpha) with its covariance) are
associated to the tracks of the previous scans after moving the tracks into the new
sensor frame by ``motion`` (the sensor's rigid motion since the previous scan, if known).
A line may join a track when its (r, alpha) lies within a chi-square gate of the track's
and its segments overlap the track's extent or continue it within a gap (two collinear
walls far apart are two tracks). The association is solved globally per scan (an exact
minimum-cost assignment over the gated Mahalanobis costs), each matched track is fused
with its line by a Kalman update, an unmatched line starts a tentative track, a track is
confirmed after ``hits`` hits and deleted after ``misses`` consecutive misses. Track ids
come from a counter and are never reused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mapping.line import Line

__all__ = ["LineTracker", "Track", "TrackerParams", "assign", "transform_line"]

_TWO_PI = 2.0 * math.pi


def _wrap(angle: float) -> float:
    """``angle`` (rad) wrapped into (-pi, pi]."""
    return math.pi - (math.pi - angle) % _TWO_PI


@dataclass(frozen=True)
class TrackerParams:
    """Parameters of :class:`LineTracker`.

    gate: chi-square threshold (2 dof) on the Mahalanobis distance of (r, alpha) between a
        line and a track; 13.82 passes 99.9 % of true matches (9.21, 99 %, loses a wall
        about once per 100 sightings: each loss is an identity switch).
    extent_gap: metres; a line's segments must overlap the track's extent or lie within
        this distance of it along the line to continue the track.
    hits: hits (the birth scan included) that confirm a track.
    misses: consecutive scans without a line that delete a track.
    process_r: standard deviation (m) of the random walk added to a track's r per scan.
    process_alpha: standard deviation (rad) of the random walk added to a track's alpha per scan.

    The world-frame line map (`mapping.linemap.LineMap`) uses the fields above with the same
    meaning (``misses`` there turns a confirmed track dormant, not deleted) and these:

    map_process_offset: standard deviation (m) of the random walk of a map track's
        perpendicular offset per scan it is active (a static wall: small; it keeps the fused
        covariance from shrinking below the poses' and the extraction's correlated errors).
    map_process_rotation: standard deviation (rad) of the random walk of a map track's
        direction per active scan, about the centre of its extent.
    pose_sigma_xy: metres; pose_sigma_theta: rad. The uncertainty of a pose given without a
        covariance (a trusted pose is not exact), added to every line's world covariance.
    sigma: range noise standard deviation along the beam (m), and free_space_sigmas: the
        carving threshold in sigmas: a map extent is carved where a ray crossed it more than
        this many sigmas (with the map line's and the pose's uncertainty along the ray) in
        front of its reading (`mapping.freespace`'s rule; same names and defaults as WSAC's).
    carve_min_rays: a cut needs this many adjacent rays of one scan seeing through the
        extent (1: every such ray cuts, the extraction's rule; 3: a reading or two beyond a
        wall, spurious or through a gap narrower than three beams, do not).
    """

    gate: float = 13.82
    extent_gap: float = 1.0
    hits: int = 2
    misses: int = 5
    process_r: float = 0.01
    process_alpha: float = 0.005
    map_process_offset: float = 0.001
    map_process_rotation: float = 0.0002
    pose_sigma_xy: float = 0.05
    pose_sigma_theta: float = 0.01
    sigma: float = 0.03
    free_space_sigmas: float = 5.0
    carve_min_rays: int = 3

    def __post_init__(self) -> None:
        for name in ("gate", "process_r", "process_alpha", "sigma", "free_space_sigmas"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"TrackerParams.{name} must be a finite number > 0, got {value!r}")
        for name in ("map_process_offset", "map_process_rotation", "pose_sigma_xy", "pose_sigma_theta"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"TrackerParams.{name} must be a finite number >= 0, got {value!r}")
        if not (math.isfinite(self.extent_gap) and self.extent_gap >= 0):
            raise ValueError(f"TrackerParams.extent_gap must be a finite number >= 0 (metres), got {self.extent_gap!r}")
        for name in ("hits", "misses", "carve_min_rays"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"TrackerParams.{name} must be an integer >= 1, got {value!r}")


def transform_line(r: float, alpha: float, dx: float, dy: float, dtheta: float) -> tuple[float, float, np.ndarray]:
    """The line (r m, alpha rad) of the old sensor frame in the new one, and its Jacobian.

    (dx m, dy m, dtheta rad) is the new frame's pose in the old frame: a point p_old is
    ``R(dtheta) p_new + (dx, dy)``. Then ``alpha' = alpha - dtheta`` and
    ``r' = r - dx cos(alpha) - dy sin(alpha)``, normalised to r' >= 0, alpha' in (-pi, pi].
    Returns (r', alpha', J), J the 2x2 Jacobian of (r', alpha') in (r, alpha).
    """
    r_new = r - dx * math.cos(alpha) - dy * math.sin(alpha)
    alpha_new = alpha - dtheta
    jacobian = np.array([[1.0, dx * math.sin(alpha) - dy * math.cos(alpha)], [0.0, 1.0]])
    if r_new < 0:  # the same line seen from its other side: flip the normal
        r_new, alpha_new = -r_new, alpha_new + math.pi
        jacobian[0] = -jacobian[0]
    return float(r_new), float(_wrap(alpha_new)), jacobian


def assign(cost: np.ndarray) -> list[tuple[int, int]]:
    """Exact minimum-cost assignment of rows to columns (Hungarian, potentials, O(n^3)).

    cost: (n_rows, n_cols), ``inf`` where a pair is not allowed. Returns the (row, col)
    pairs of a minimum total cost matching that uses no ``inf`` entry, as many rows
    matched as the allowed pairs permit at that cost (the rectangular matrix is padded
    square with a cost above any finite total, so a forbidden pair is never preferred).
    """
    cost = np.asarray(cost, dtype=float)
    n_rows, n_cols = cost.shape
    n = max(n_rows, n_cols)
    if n == 0:
        return []
    finite = cost[np.isfinite(cost)]
    big = (float(np.abs(finite).sum()) + 1.0) * 2.0 if finite.size else 1.0
    square = np.full((n, n), big)
    square[:n_rows, :n_cols] = np.where(np.isfinite(cost), cost, big)
    # e-maxx formulation, 1-based with a virtual column 0.
    u = np.zeros(n + 1)
    v = np.zeros(n + 1)
    owner = np.zeros(n + 1, dtype=int)  # owner[col] = row matched to col
    way = np.zeros(n + 1, dtype=int)
    for row in range(1, n + 1):
        owner[0] = row
        col0 = 0
        minv = np.full(n + 1, np.inf)
        used = np.zeros(n + 1, dtype=bool)
        while True:
            used[col0] = True
            row0 = owner[col0]
            reduced = square[row0 - 1] - u[row0] - v[1:]
            free = ~used[1:]
            better = free & (reduced < minv[1:])
            minv[1:][better] = reduced[better]
            way[1:][better] = col0
            candidates = np.where(free, minv[1:], np.inf)
            col1 = int(np.argmin(candidates)) + 1
            delta = candidates[col1 - 1]
            u[owner[used]] += delta
            v[used] -= delta
            minv[1:][free] -= delta
            col0 = col1
            if owner[col0] == 0:
                break
        while col0:
            col1 = way[col0]
            owner[col0] = owner[col1]
            col0 = col1
    pairs = [(int(owner[col]) - 1, col - 1) for col in range(1, n + 1)]
    return sorted((i, j) for i, j in pairs if i < n_rows and j < n_cols and np.isfinite(cost[i, j]))


def _union(intervals: np.ndarray) -> np.ndarray:
    """The union of intervals (k, 2) [lo, hi] (metres along a line), sorted, as (m, 2)."""
    if len(intervals) == 0:
        return np.zeros((0, 2))
    intervals = np.sort(np.asarray(intervals, dtype=float), axis=1)
    intervals = intervals[np.argsort(intervals[:, 0])]
    merged = [intervals[0].copy()]
    for lo, hi in intervals[1:]:
        if lo <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], hi)
        else:
            merged.append(np.array([lo, hi]))
    return np.array(merged)


@dataclass(eq=False)
class Track:
    """A line followed across scans, in the current sensor frame.

    id: never reused. r: metres >= 0, alpha: rad in (-pi, pi] (Hesse form, as `Line`).
    covariance: 2x2 of (r, alpha) (m^2, m rad, rad^2).
    extent: (k, 2) sorted disjoint intervals [lo, hi], metres along the line direction
        (-sin alpha, cos alpha): the union of the observed segments' end points projected
        on the line.
    hits: scans with a line, the birth scan included. misses: consecutive scans without.
    confirmed: True once ``hits`` reached the params' ``hits`` (stays True).
    """

    id: int
    r: float
    alpha: float
    covariance: np.ndarray
    extent: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    hits: int = 1
    misses: int = 0
    confirmed: bool = False

    @property
    def direction(self) -> np.ndarray:
        """Unit direction of the line, (-sin alpha, cos alpha)."""
        return np.array([-math.sin(self.alpha), math.cos(self.alpha)])

    def _flip_if_negative(self) -> None:
        if self.r < 0:  # same line, opposite normal: r and alpha's cross terms and the extent flip
            self.r, self.alpha = -self.r, self.alpha + math.pi
            self.covariance = self.covariance * np.array([[1.0, -1.0], [-1.0, 1.0]])
            self.extent = -self.extent[::-1, ::-1]
        self.alpha = _wrap(self.alpha)


def _segment_intervals(line: Line, direction: np.ndarray) -> np.ndarray:
    """(k, 2) the line's segments' end points projected on ``direction`` (metres)."""
    return np.sort(np.array([[seg.start @ direction, seg.end @ direction] for seg in line.segments]), axis=1)


def _extent_compatible(track_extent: np.ndarray, line_intervals: np.ndarray, gap: float) -> bool:
    """True when some segment interval overlaps or lies within ``gap`` metres of the extent."""
    if len(track_extent) == 0:
        return True
    lo = np.maximum(line_intervals[:, None, 0], track_extent[None, :, 0])
    hi = np.minimum(line_intervals[:, None, 1], track_extent[None, :, 1])
    return bool(np.any(lo - hi <= gap))


def _innovations(r: float, alpha: float, track_r: np.ndarray, track_alpha: np.ndarray) -> np.ndarray:
    """(n, 2) the line (r m, alpha rad) minus each track's (r, alpha), alpha wrapped, in the
    track's sign convention: near r = 0 a line may be written with the opposite normal
    (-r, alpha + pi), and the writing nearer in alpha is the one compared."""
    straight = np.mod(alpha - track_alpha + math.pi, _TWO_PI) - math.pi
    flipped = np.mod(alpha + math.pi - track_alpha + math.pi, _TWO_PI) - math.pi
    use_flipped = np.abs(flipped) < np.abs(straight)
    return np.column_stack([np.where(use_flipped, -r, r) - track_r, np.where(use_flipped, flipped, straight)])


def _innovation(line: Line, track: Track) -> np.ndarray:
    """(2,) the line's (r, alpha) minus the track's (see :func:`_innovations`)."""
    return _innovations(line.r, line.alpha, np.array([track.r]), np.array([track.alpha]))[0]


class LineTracker:
    """Tracks of lines across scans; feed it each scan's lines with :meth:`update`."""

    def __init__(self, params: TrackerParams | None = None) -> None:
        self.params = params if params is not None else TrackerParams()
        if not isinstance(self.params, TrackerParams):
            raise ValueError(f"params must be a TrackerParams, got {type(self.params).__name__}")
        self._tracks: list[Track] = []
        self._next_id = 0

    @property
    def tracks(self) -> list[Track]:
        """The live tracks (tentative and confirmed), oldest first."""
        return list(self._tracks)

    def _predict(self, motion) -> None:
        p = self.params
        noise = np.diag([p.process_r ** 2, p.process_alpha ** 2])
        for track in self._tracks:
            if motion is not None:
                dx, dy, dtheta = (float(m) for m in motion)
                direction = track.direction
                r, alpha, jac = transform_line(track.r, track.alpha, dx, dy, dtheta)
                shift = direction @ np.array([dx, dy])  # the extent moves along the old direction
                flipped = jac[0, 0] < 0
                extent = track.extent - shift
                track.extent = -extent[::-1, ::-1] if flipped else extent
                track.r, track.alpha = r, alpha
                track.covariance = jac @ track.covariance @ jac.T
            track.covariance = track.covariance + noise

    def _cost(self, lines: list[Line]) -> np.ndarray:
        """(lines, tracks) squared Mahalanobis distances of (r, alpha), inf outside the gate
        or where the line's segments neither overlap nor continue the track's extent."""
        cost = np.full((len(lines), len(self._tracks)), np.inf)
        if not self._tracks:
            return cost
        track_r = np.array([t.r for t in self._tracks])
        track_alpha = np.array([t.alpha for t in self._tracks])
        track_cov = np.array([t.covariance for t in self._tracks])
        for i, line in enumerate(lines):
            innov = _innovations(line.r, line.alpha, track_r, track_alpha)
            s = track_cov + np.asarray(line.covariance)
            det = s[:, 0, 0] * s[:, 1, 1] - s[:, 0, 1] * s[:, 1, 0]
            # innov^T S^-1 innov with the closed-form 2x2 inverse
            d2 = (s[:, 1, 1] * innov[:, 0] ** 2 - (s[:, 0, 1] + s[:, 1, 0]) * innov[:, 0] * innov[:, 1]
                  + s[:, 0, 0] * innov[:, 1] ** 2) / det
            ends = np.array([(seg.start, seg.end) for seg in line.segments])  # (k, 2, 2) metres
            for j in np.flatnonzero(d2 <= self.params.gate):
                track = self._tracks[j]
                intervals = np.sort(ends @ track.direction, axis=1)
                if _extent_compatible(track.extent, intervals, self.params.extent_gap):
                    cost[i, j] = d2[j]
        return cost

    def update(self, lines: list[Line], motion=None) -> list[int]:
        """Associate one scan's ``lines`` to the tracks; returns each line's track id, in order.

        motion: None, or (dx m, dy m, dtheta rad), the sensor's pose in the previous scan's
        frame (see :func:`transform_line`); None keeps the tracks where they are.
        A line that joins no track starts a new (tentative) track with a fresh id.
        """
        if motion is not None:
            motion = tuple(float(m) for m in motion)
            if len(motion) != 3 or not all(math.isfinite(m) for m in motion):
                raise ValueError(f"motion must be None or three finite numbers (dx m, dy m, dtheta rad), got {motion!r}")
        self._predict(motion)
        pairs = assign(self._cost(lines))
        matched_lines = {i: j for i, j in pairs}
        matched_tracks = set(matched_lines.values())
        ids: list[int] = []
        for i, line in enumerate(lines):
            j = matched_lines.get(i)
            if j is None:
                track = Track(id=self._next_id, r=line.r, alpha=line.alpha,
                              covariance=np.array(line.covariance, dtype=float))
                self._next_id += 1
                track.extent = _union(_segment_intervals(line, track.direction))
                track.confirmed = self.params.hits <= 1
                self._tracks.append(track)
            else:
                track = self._tracks[j]
                self._fuse(track, line)
            ids.append(track.id)
        survivors = []
        born = len(self._tracks) - (len(lines) - len(matched_lines))  # tracks before index born are old
        for j, track in enumerate(self._tracks):
            if j < born and j not in matched_tracks:
                track.misses += 1
                if track.misses >= self.params.misses:
                    continue
            survivors.append(track)
        self._tracks = survivors
        return ids

    def _fuse(self, track: Track, line: Line) -> None:
        """Kalman update of the track's (r, alpha) with the line's, and its extent's union."""
        innov = _innovation(line, track)
        p = track.covariance
        s = p + np.asarray(line.covariance)
        s_inv = np.array([[s[1, 1], -s[0, 1]], [-s[1, 0], s[0, 0]]]) / (s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0])
        gain = p @ s_inv
        track.r += float(gain[0, 0] * innov[0] + gain[0, 1] * innov[1])
        track.alpha += float(gain[1, 0] * innov[0] + gain[1, 1] * innov[1])
        covariance = p - gain @ p
        track.covariance = 0.5 * (covariance + covariance.T)
        track._flip_if_negative()
        track.extent = _union(np.vstack([track.extent, _segment_intervals(line, track.direction)]))
        track.hits += 1
        track.misses = 0
        track.confirmed = track.confirmed or track.hits >= self.params.hits
