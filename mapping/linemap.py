"""The line map: tracks of lines in a world frame, sans-I/O.

    line_map = LineMap(TrackerParams())
    ids = line_map.update(world_lines, stamp, origin=pose)   # one track id per line
    reference = line_map.reference()                          # LineSet of the confirmed tracks
    snapshot = line_map.map_lines()                           # list of MapLine (thread safe)

SKELETON: an adapter over `mapping.tracking.LineTracker` fed world-frame lines (to be
replaced by the world-frame map: dormant tracks, loop re-association, free-space carving).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mapping.line import Line, Segment
from mapping.lineset import LineSet
from mapping.tracking import LineTracker, TrackerParams

__all__ = ["LineMap", "MapLine"]


@dataclass(frozen=True, eq=False)
class MapLine:
    """One track of the map, in the world frame.

    track: the track id (never reused). r: metres >= 0, alpha: rad (Hesse form, world frame).
    covariance: 2x2 of (r, alpha). segments: (k, 2, 2) end points (metres, world frame) of
    the observed extent, the union of what was seen. hits: scans that saw it.
    last_seen: stamp (s) of the last scan that saw it.
    """

    track: int
    r: float
    alpha: float
    covariance: np.ndarray
    segments: np.ndarray
    hits: int
    last_seen: float


def _to_lines(world: LineSet) -> list[Line]:
    out = []
    for i in range(len(world)):
        segs = world.segments[world.segment_line == i]
        pieces = tuple(Segment(start=s[0], end=s[1], indices=np.zeros(0, dtype=np.intp)) for s in segs)
        out.append(Line(r=float(world.r[i]), alpha=float(world.alpha[i]), indices=np.zeros(0, dtype=np.intp),
                        start=segs[0, 0], end=segs[-1, 1], covariance=world.covariance[i],
                        n_points=int(world.n_points[i]), segments=pieces))
    return out


class LineMap:
    """Tracks in the world frame; feed it each scan's lines (already in the world frame)."""

    def __init__(self, params: TrackerParams | None = None) -> None:
        self.params = params if params is not None else TrackerParams()
        self._tracker = LineTracker(self.params)
        self._last_seen: dict[int, float] = {}

    def update(self, world: LineSet, stamp: float = math.nan, origin=None, ranges=None, angles=None) -> np.ndarray:
        """Associate one scan's lines (world frame) to the tracks; returns (n,) track ids.

        origin: the sensor's pose (x m, y m, theta rad) in the world at this scan; with
        ``ranges``/``angles`` (the scan, sensor frame) it carves the free space the rays
        crossed out of the map's extents (skeleton: ignored).
        """
        ids = self._tracker.update(_to_lines(world), motion=None)
        for track in ids:
            self._last_seen[track] = stamp
        return np.asarray(ids, dtype=np.intp)

    def reference(self) -> LineSet:
        """The confirmed tracks as a `LineSet` (world frame; segments = extents; no points)."""
        tracks = [t for t in self._tracker.tracks if t.confirmed]
        if not tracks:
            return LineSet.empty()
        segs, owner = [], []
        for i, t in enumerate(tracks):
            n = np.array([math.cos(t.alpha), math.sin(t.alpha)])
            d = t.direction
            for lo, hi in t.extent:
                segs.append((t.r * n + lo * d, t.r * n + hi * d))
                owner.append(i)
        return LineSet(np.array([t.r for t in tracks]), np.array([t.alpha for t in tracks]),
                       np.array([t.covariance for t in tracks]), np.array(segs).reshape(-1, 2, 2),
                       np.array(owner, dtype=np.intp), np.zeros((0, 2)), np.zeros(0, dtype=np.intp),
                       np.array([t.hits for t in tracks], dtype=np.intp))

    def map_lines(self) -> list[MapLine]:
        """A snapshot of the confirmed tracks (safe to call from another thread)."""
        out = []
        for t in list(self._tracker.tracks):
            if not t.confirmed:
                continue
            n = np.array([math.cos(t.alpha), math.sin(t.alpha)])
            d = t.direction
            segs = np.array([(t.r * n + lo * d, t.r * n + hi * d) for lo, hi in t.extent]).reshape(-1, 2, 2)
            out.append(MapLine(t.id, t.r, t.alpha, t.covariance.copy(), segs, t.hits,
                               self._last_seen.get(t.id, math.nan)))
        return out
