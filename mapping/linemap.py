"""The line map: tracks of lines in a world frame, sans-I/O.

    line_map = LineMap(TrackerParams())
    ids = line_map.update(world_lines, stamp, origin=pose, ranges=r, angles=a)  # a track id per line
    reference = line_map.reference(near=(x, y), radius=30.0)  # LineSet of the confirmed tracks
    snapshot = line_map.map_lines()                            # list of MapLine (thread safe)

Each scan's lines arrive in the world frame (`LineSet.transformed(pose)`). A line may join
a track when its (r, alpha) lies within the chi-square ``gate`` of the track's (the
Mahalanobis distance with the line's covariance, the pose's uncertainty propagated into it,
and the track's) and one of its segments overlaps the track's extent or continues it within
``extent_gap`` metres (two collinear walls far apart are two tracks). The association is
solved globally per scan over the gated sub-problem only (`mapping.tracking.assign`,
compiled, on the lines and tracks that share a gated pair; a pair alone in its row and
column is taken as is), so a map of thousands of tracks costs what its gated pairs cost; a
line that gated but lost the assignment (a second line of the wall) joins its best track.
A matched track is fused by a Kalman update and its extent becomes the union of what was
observed; an unmatched line starts a tentative track, confirmed after ``hits`` hits; a
tentative track unseen for ``misses`` scans is deleted, a confirmed one becomes dormant: it
stays in the map and in the gate, so a wall seen again after a loop gets its old id back.
Two tracks of one wall merge into the older id: an updated track and one whose extent it
overlaps or continues within the gate (two parts of a wall that have met), or two tracks
one line was compatible with that also agree with each other within the pose's
uncertainty. Ids come from a counter and are never reused (a merged id is retired).

Free space: with the scan's ``ranges``/``angles`` and ``origin``, the extents of the
confirmed tracks near the sensor are carved where a ray of this scan crossed them clearly
in front of its reading (the laser saw through: `mapping.freespace`'s "beyond" rule, the
margin ``free_space_sigmas`` times the range noise combined with the map line's and the
pose's uncertainty along the ray; a run of at least ``carve_min_rays`` adjacent rays).
Each crossing removes the extent up to halfway to its neighbouring rays' crossings, so no
map segment is left where such a ray passed; a piece shorter than 2 cm left by a cut goes
too. A track carved to nothing leaves the map.

State is struct-of-arrays in buffers with room for the rows to come; each update is one
compiled call (`mapping._linemap_kernel.update_map`) in place in them, under a lock, or in
new ones once :meth:`LineMap.map_lines` (another thread) holds the state, so a reader holds
one consistent state, never changed under it.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from mapping import _linemap_kernel as _plain_kernels
from mapping.lineset import KernelSwitch, LineSet, kernel_array
from mapping.tracking import TrackerParams

__all__ = ["LineMap", "MapLine", "TENTATIVE", "CONFIRMED", "DORMANT", "compile_kernels"]

#: Track states.
TENTATIVE, CONFIRMED, DORMANT = 0, 1, 2
_STATE_NAMES = {TENTATIVE: "tentative", CONFIRMED: "confirmed", DORMANT: "dormant"}
#: Metres: a piece of an extent that a cut leaves shorter than this goes too (the end of an
#: extent between the last ray that saw through it and its tip: less than a beam spacing).
_MIN_PIECE = 0.02
#: No scan rays (an update without ``ranges``/``angles`` or without ``origin``).
_NO_RAYS = np.zeros(0)


@dataclass(frozen=True, eq=False)
class MapLine:
    """One track of the map, in the world frame.

    track: the track id (never reused). r: metres >= 0, alpha: rad (Hesse form, world frame).
    covariance: 2x2 of (r, alpha). segments: (k, 2, 2) end points (metres, world frame) of
    the observed extent, the union of what was seen (less what the free space carved).
    hits: scans that saw it. last_seen: stamp (s) of the last scan that saw it.
    dormant: not seen for ``misses`` scans (kept in the map, re-associated when seen again).
    """

    track: int
    r: float
    alpha: float
    covariance: np.ndarray
    segments: np.ndarray
    hits: int
    last_seen: float
    dormant: bool = False


@dataclass(eq=False)
class _State:
    """The map's tracks as arrays (T rows): views of the first T rows of ``buffers`` (the
    same arrays, longer: room for the rows to come, `mapping._linemap_kernel.grow`). Not
    mutated once a reader holds it (`LineMap.map_lines`).

    ext: (T, K, 2) extent intervals [lo, hi] (metres along the direction (-sin alpha,
    cos alpha) from the projection of the world origin), the first ext_n[t] valid, sorted
    and disjoint; the rest NaN. hull: (T, 2) each row's (first, last) extent end, kept with
    ext (`mapping._linemap_kernel.hull_of`)."""

    ids: np.ndarray
    r: np.ndarray
    alpha: np.ndarray
    cov: np.ndarray
    ext: np.ndarray
    ext_n: np.ndarray
    hits: np.ndarray
    misses: np.ndarray
    status: np.ndarray
    last_seen: np.ndarray
    hull: np.ndarray
    buffers: tuple

    @classmethod
    def empty(cls) -> _State:
        arrays = (np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros((0, 2, 2)), np.zeros((0, 1, 2)),
                  np.zeros(0, np.intp), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int8),
                  np.zeros(0), np.zeros((0, 2)))
        return cls(*arrays, arrays)

    @classmethod
    def of(cls, buffers: tuple, rows: int) -> _State:
        """The state of the first ``rows`` rows of ``buffers`` (ids ... last_seen, hull)."""
        return cls(*[b[:rows] for b in buffers], tuple(buffers))

    def arrays(self) -> tuple:
        return (self.ids, self.r, self.alpha, self.cov, self.ext, self.ext_n, self.hits, self.misses, self.status,
                self.last_seen, self.hull)


def _kernels():
    """The kernels to run (`mapping.lineset.KernelSwitch`: interpreted until
    :func:`compile_kernels`, then compiled); ``_KERNELS`` when set (a test's choice)."""
    return _KERNELS if _KERNELS is not None else SWITCH.current()


_KERNELS = None
SWITCH = KernelSwitch(_plain_kernels, "_linemap_numba")


def _mapped(st: _State):
    """(rows, r, alpha, cov, hits, segments, owner) of the confirmed and dormant tracks with
    some extent (`mapping._linemap_kernel.mapped_lines`)."""
    return _kernels().mapped_lines(st.status, TENTATIVE, st.r, st.alpha, st.cov, st.ext, st.ext_n, st.hits)


def _check_pose(name: str, value, shape) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be {' x '.join(map(str, shape))} finite numbers, got {value!r}")
    return arr


class LineMap:
    """Tracks in the world frame; feed it each scan's lines (already in the world frame)."""

    def __init__(self, params: TrackerParams | None = None) -> None:
        self.params = params if params is not None else TrackerParams()
        if not isinstance(self.params, TrackerParams):
            raise ValueError(f"params must be a TrackerParams, got {type(self.params).__name__}")
        # The state: the buffers (ids ... last_seen, hull; `_State`) whose first _rows rows
        # are the tracks, with room for _room rows; _State views of them made when read.
        self._buffers = _State.empty().buffers
        self._rows = 0
        self._room = 0
        self._view = None
        self._lock = threading.Lock()
        # A reader (map_lines) holds the published state: the next update copies it rather
        # than updating it in place. An update in place holds the lock, so no reader takes
        # the state halfway.
        self._shared = False
        self._next_id = 0
        # cos/sin of the state's alpha, row for row (`_linemap_kernel.trig`), as long as the
        # buffers: the writer's own
        self._trig_buffers = (np.zeros(0), np.zeros(0), np.zeros(0))
        p = self.params
        self._pose_cov = np.diag([p.pose_sigma_xy ** 2, p.pose_sigma_xy ** 2, p.pose_sigma_theta ** 2])
        self._born_status = CONFIRMED if p.hits <= 1 else TENTATIVE
        self._pose_cov_nonzero = bool(self._pose_cov.any())
        # update_map's params (`mapping._linemap_kernel.update_map`), the same every update
        self._params = np.array([p.map_process_offset ** 2, p.map_process_rotation ** 2, p.gate, p.extent_gap,
                                 p.hits, p.misses, self._born_status, p.sigma, p.free_space_sigmas,
                                 p.carve_min_rays, _MIN_PIECE, TENTATIVE, CONFIRMED, DORMANT], dtype=float)

    @property
    def _state(self) -> _State:
        """The state: views of the first rows of the buffers (made once per update, when read)."""
        view = self._view
        if view is None:
            view = self._view = _State.of(self._buffers, self._rows)
        return view

    @property
    def _trig(self) -> tuple:
        """(cached, cos, sin) of the state's rows (`mapping._linemap_kernel.trig`)."""
        return tuple(b[:self._rows] for b in self._trig_buffers)

    # -- queries -------------------------------------------------------------------------

    def __len__(self) -> int:
        """Tracks in the map: tentative, confirmed and dormant."""
        return self._rows

    def status(self, track: int) -> str | None:
        """"tentative", "confirmed" or "dormant"; None for a track deleted (or never made)."""
        st = self._state
        row = np.flatnonzero(st.ids == track)
        return _STATE_NAMES[int(st.status[row[0]])] if row.size else None

    def reference(self, near=None, radius: float | None = None) -> LineSet:
        """The confirmed (and dormant) tracks as a `LineSet` in the world frame: segments =
        their extents, n_points = their hits, no points. ``near=(x, y)`` with ``radius`` (m)
        keeps the tracks with some extent within ``radius`` of that point."""
        with self._lock:  # the arrays read out are copies: the state stays unshared
            rows, r, alpha, cov, hits, segs, owner = _mapped(self._state)
        if near is not None:
            if radius is None or not (math.isfinite(radius) and radius > 0):
                raise ValueError(f"reference(near=...) needs radius, a finite number > 0 (metres), got {radius!r}")
            p = _check_pose("near", near, (2,))
            e = segs[:, 1] - segs[:, 0]
            u = np.clip(np.einsum("ij,ij->i", p - segs[:, 0], e) / np.maximum(np.einsum("ij,ij->i", e, e), 1e-12),
                        0.0, 1.0)
            close = np.hypot(*(segs[:, 0] + u[:, None] * e - p).T) <= radius
            keep = np.zeros(len(rows), dtype=bool)
            keep[owner[close]] = True
            sel = keep[owner]
            remap = np.cumsum(keep) - 1
            rows, r, alpha, cov, hits = rows[keep], r[keep], alpha[keep], cov[keep], hits[keep]
            segs, owner = segs[sel], remap[owner[sel]]
        if rows.size == 0:
            return LineSet.empty()
        return LineSet(r, alpha, cov, segs, owner, np.zeros((0, 2)), np.zeros(0, dtype=np.intp), hits)

    def map_lines(self) -> list[MapLine]:
        """A snapshot of the confirmed and dormant tracks (safe to call from another thread:
        it reads one published state, which the worker never mutates)."""
        with self._lock:
            st = self._state
            self._shared = True
        rows, r, alpha, cov, hits, segs, owner = _mapped(st)
        bounds = np.searchsorted(owner, np.arange(len(rows) + 1))
        return [MapLine(int(st.ids[row]), float(r[k]), float(alpha[k]), cov[k].copy(), segs[bounds[k]:bounds[k + 1]],
                        int(hits[k]), float(st.last_seen[row]), bool(st.status[row] == DORMANT))
                for k, row in enumerate(rows.tolist())]

    # -- update --------------------------------------------------------------------------

    def update(self, world: LineSet, stamp: float = math.nan, origin=None, ranges=None, angles=None,
               pose_covariance=None) -> np.ndarray:
        """Associate one scan's lines (world frame) to the tracks; returns (n,) track ids.

        origin: the sensor's pose (x m, y m, theta rad) in the world at this scan.
        pose_covariance: 3x3 of (x, y, theta) (m^2, m rad, rad^2) of ``origin``, propagated
        into the lines' world covariance; None: the params' ``pose_sigma_xy`` /
        ``pose_sigma_theta``. With ``ranges``/``angles`` (the scan, sensor frame: metres,
        NaN = no return, radians) and ``origin``, the rays carve the free space they
        crossed out of the confirmed tracks' extents.
        """
        if origin is not None:
            origin = _check_pose("origin", origin, (3,))
        if pose_covariance is not None:
            if origin is None:
                raise ValueError("pose_covariance needs origin (the pose it is the covariance of)")
            pose_cov = np.ascontiguousarray(_check_pose("pose_covariance", pose_covariance, (3, 3)))
        else:
            pose_cov = self._pose_cov
        if (ranges is None) != (angles is None):
            raise ValueError("ranges and angles go together (both or neither)")
        if ranges is not None and np.shape(ranges) != np.shape(angles):
            raise ValueError(f"ranges and angles must have the same shape, got {np.shape(ranges)} and {np.shape(angles)}")
        carve_rays = ranges is not None and origin is not None
        if carve_rays:
            ranges, angles = kernel_array(ranges), kernel_array(angles)
        else:
            ranges = angles = _NO_RAYS
        ox, oy, theta = (float(origin[0]), float(origin[1]), float(origin[2])) if origin is not None else (0.0, 0.0, 0.0)
        add_pose = origin is not None and bool(pose_cov.any())
        return self._update_map(np.ascontiguousarray(world.r, dtype=float),
                                np.ascontiguousarray(world.alpha, dtype=float),
                                np.ascontiguousarray(world.covariance, dtype=float),
                                np.ascontiguousarray(world.segments, dtype=float),
                                np.asarray(world.segment_line, dtype=np.intp), stamp, ox, oy, theta, pose_cov, add_pose,
                                ranges, angles, carve_rays)

    def update_own(self, world: LineSet, stamp: float, origin: np.ndarray, ranges=None, angles=None) -> np.ndarray:
        """:meth:`update` with the params' pose covariance, for a caller's own `LineSet` (the
        mapper's: made by `LineSet.from_lines` and `LineSet.transformed`, so its arrays are
        C-contiguous float64 and intp already; not converted here). ``origin`` (3,) and the
        scan get only cheap checks; what they reject goes to :meth:`update`, which raises."""
        if origin.shape != (3,) or (ranges is None) != (angles is None):
            return self.update(world, stamp, origin=origin, ranges=ranges, angles=angles)
        ox, oy, theta = origin.tolist()
        carve_rays = ranges is not None
        if carve_rays:
            ranges, angles = kernel_array(ranges), kernel_array(angles)
        if not (math.isfinite(ox) and math.isfinite(oy) and math.isfinite(theta)) or (
                carve_rays and ranges.shape != angles.shape):
            return self.update(world, stamp, origin=origin, ranges=ranges, angles=angles)
        if not carve_rays:
            ranges = angles = _NO_RAYS
        return self._update_map(world.r, world.alpha, world.covariance, world.segments, world.segment_line, stamp,
                                float(ox), float(oy), float(theta), self._pose_cov, self._pose_cov_nonzero, ranges,
                                angles, carve_rays)

    def _update_map(self, r, alpha, cov, segments, segment_line, stamp, ox, oy, theta, pose_cov, add_pose, ranges,
                    angles, carve_rays) -> np.ndarray:
        """One compiled `update_map` on the scan's arrays, as they are, in place in the state's
        buffers (new ones first if a reader holds them or they lack room for a row per line)."""
        with self._lock:
            if self._shared or self._rows + r.size > self._room:
                self._make_room(r.size)
            ids, self._next_id, self._rows, ext = _kernels().update_map(
                self._buffers, self._trig_buffers, self._rows, r, alpha, cov, segments, segment_line, float(stamp),
                self._next_id, ox, oy, theta, pose_cov, add_pose, ranges, angles, carve_rays, self._params)
            if ext is not self._buffers[4]:  # widened
                buffers = self._buffers
                self._buffers = (*buffers[:4], ext, *buffers[5:])
                self._room = min(self._room, ext.shape[0])
            self._view = None
        return ids

    def _make_room(self, n: int) -> None:
        """New buffers (and trig cache) holding the state's rows, with room for twice the rows
        and ``n`` more (amortised); the old ones stay as they are (a reader may hold them)."""
        t = self._rows
        room = 2 * (t + n)
        buffers = []
        for b in self._buffers:
            out = np.empty((room, *b.shape[1:]), b.dtype)
            out[:t] = b[:t]
            buffers.append(out)
        cached, tc, ts = (np.full(room, np.nan), np.empty(room), np.empty(room))
        m = min(t, self._trig_buffers[0].size)
        for new, old in zip((cached, tc, ts), self._trig_buffers, strict=True):
            new[:m] = old[:m]
        self._buffers, self._trig_buffers, self._room, self._shared = tuple(buffers), (cached, tc, ts), room, False


def compile_kernels() -> bool:
    """Compile (or load from numba's cache) the line map's and `LineSet`'s kernels and use
    them from now on in this process; until this has run, the interpreted ones are used (the
    same results, slower: the service runs this off the scan path, in its warm-up). False
    without numba (the interpreted kernels stay)."""
    from mapping import lineset

    if not (SWITCH.load() and lineset.SWITCH.load()):
        return False
    with SWITCH.compiling(), lineset.SWITCH.compiling():
        _exercise_kernels()
    SWITCH.ready()
    lineset.SWITCH.ready()
    return True


def _exercise_kernels() -> None:
    """Run every kernel of the map once on a small made-up scene, so numba compiles them (or
    loads them from its cache) now rather than on a scan: a wall seen whole, a line that
    two tracks share, a door opened in it, the reference read back; and `LineSet`'s kernels
    (`mapping._lineset_numba`: a scan's lines with their readings, moved by a pose)."""
    from mapping.line import Line, Segment

    def wall(r, alpha, *pieces):
        n, d = np.array([math.cos(alpha), math.sin(alpha)]), np.array([-math.sin(alpha), math.cos(alpha)])
        idx = np.arange(2)
        segs = tuple(Segment(start=r * n + a * d, end=r * n + b * d, indices=idx) for a, b in pieces)
        return Line(r=r, alpha=alpha, indices=idx, start=segs[0].start, end=segs[-1].end,
                    covariance=np.diag([1e-4, 1e-5]), n_points=2, segments=segs)

    angles = np.deg2rad(np.arange(181.0))
    ranges = np.where(np.abs(3.0 / np.tan(np.maximum(angles, 1e-3))) < 4.0, 3.0 / np.sin(np.maximum(angles, 1e-3)),
                      np.nan)
    line_map = LineMap(TrackerParams(hits=1))
    for _ in range(2):
        line_map.update(LineSet.from_lines([wall(3.0, math.pi / 2, (-4, -1)), wall(3.0, math.pi / 2, (1, 4))]),
                        origin=(0.0, 0.0, 0.0), ranges=ranges, angles=angles)
    line_map.map_lines()  # shared: the next update copies the state
    line_map.update(LineSet.from_lines([wall(3.0, math.pi / 2, (-4, 4)), wall(3.02, math.pi / 2, (-1, 1))]),
                    origin=(0.0, 0.0, 0.0), ranges=ranges, angles=angles)
    opened = np.where(np.abs(3.0 / np.tan(np.maximum(angles, 1e-3))) < 1.0, 9.0, ranges)
    line_map.update(LineSet.empty(), origin=(0.0, 0.0, 0.0), ranges=opened, angles=angles)
    line_map.reference()
    LineSet.from_lines([wall(3.0, math.pi / 2, (-4, 4))], ranges, angles).transformed((0.1, -0.2, 0.3))
