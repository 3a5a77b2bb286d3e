"""A segment is what was observed: no returned segment spans a ray it does not explain.

A reading whose ray meets a segment (its bearing strictly between the bearings of the
segment's ends, `mapping.raycast.segment_ranges`) and whose measured range differs from the
segment's range along that ray by more than ``free_space_sigmas`` times the beam's range
noise ``sigma`` is evidence against the segment there:

- **beyond** it, the laser saw through: there is no surface (a doorway, a hole, a gap
  between two posts of a railing, past the edge of an occluder);
- **in front** of it, something else was seen (an occluder, a person, a chair leg): the
  surface may continue behind, but it was not observed there, and a map that draws it
  claims a range the laser did not measure.

The rule, applied by `mapping.extract_lines` after every method (WSAC, SMSM, IEPF; the
parameters ``sigma`` and ``free_space_sigmas`` have the same name and meaning in all three):

- every such ray cuts the segments it meets: a segment's readings (scan order) are split
  between the readings on either side of the ray's beam; a reading of the segment whose own
  ray violates it leaves the segment (it stays among the line's readings);
- a piece's ends are the extreme projections of its readings onto the line, the start on the
  side of the line's start, as `mapping.fit.make_line` makes every segment. A piece the cut
  leaves with fewer than 2 readings is no segment (a point meets no ray); its reading stays
  on the line;
- a piece whose end still reaches past a violating beam (a projection lands beyond its
  reading's beam at grazing incidence) loses that end reading, until no violating ray meets
  any piece: the rule holds exactly, whatever the geometry;
- a line keeps its (r, alpha), covariance, readings, start and end (the fit is the same
  evidence); only its ``segments`` change. A line left with no segment is dropped.

NaN (no return) says nothing about where a surface is and cuts nothing. The comparison is
along the ray, where the range noise is: |measured - predicted| > free_space_sigmas * sigma.
The default, 5 sigma (15 cm at 3 cm), makes a false cut by range noise alone unlikely in a
scan (a two-sided 5-sigma tail over 361 rays: 2e-4 per scan). Spurious readings (the WSAC
paper's benchmark) cut the walls they fall in front of or behind: a single reading off a
surface is the same evidence whatever caused it. Why both sides, and the figures on real
logs: docs/tuning.md ("The free-space rule").

WSAC's kernel already ends its segments where a ray between two of its readings is not
explained (the same test), so this pass finds nothing to cut in WSAC's lines in almost every
scan: it costs the one `segment_ranges` call (about 0.05 ms per 361-reading scan) and
guarantees the rule for every method, whatever the geometry.
"""

from __future__ import annotations

import numpy as np

from mapping.line import Line, Segment
from mapping.raycast import segment_end_points, segment_ranges

__all__ = ["violations", "cut_lines", "DEFAULT_FREE_SPACE_SIGMAS"]

DEFAULT_FREE_SPACE_SIGMAS = 5.0


def violations(ranges: np.ndarray, angles: np.ndarray, starts: np.ndarray, ends: np.ndarray,
               margin: float) -> np.ndarray:
    """(S, N) bool: ray n meets segment s and its measured range differs from the segment's
    range along it by more than ``margin`` metres, beyond or in front. ranges metres (NaN =
    no return), angles radians, starts/ends (S, 2) metres."""
    t = segment_ranges(angles, starts, ends)
    with np.errstate(invalid="ignore"):
        return np.abs(np.asarray(ranges, dtype=float)[None, :] - t) > margin


def _piece_ends(t, foot, direction, forward, first, last) -> tuple[np.ndarray, np.ndarray]:
    """(P, 2) starts and ends (metres) of pieces, as `mapping.fit.make_line` makes segments:
    the extreme projections of a piece's readings onto its line, the start on the line's
    start side. t: the readings' positions along their lines (metres), a piece being
    ``t[first:last + 1]``; foot, direction: (P, 2) the foot of each piece's line and its unit
    direction; forward: (P,) the line's start is at its low t."""
    bounds = np.empty(2 * first.size, dtype=np.intp)
    bounds[0::2], bounds[1::2] = first, last + 1
    padded = np.append(t, 0.0)  # reduceat needs each piece's end bound inside the array
    lo, hi = np.minimum.reduceat(padded, bounds)[0::2], np.maximum.reduceat(padded, bounds)[0::2]
    a, b = np.where(forward, lo, hi), np.where(forward, hi, lo)
    return foot + a[:, None] * direction, foot + b[:, None] * direction


def _first_pieces(indices: np.ndarray, row: np.ndarray, bad_rows: np.ndarray):
    """Split the violated segments' readings at their violating beams, all at once.

    indices: the concatenated scan indices of the violated segments, row: (len,) which of
    them each belongs to, bad_rows: (H, N) their violating beams. Returns (row, first,
    last) of every piece of >= 2 readings (positions into ``indices``)."""
    cum = np.cumsum(bad_rows, axis=1)  # violating beams of the segment up to each beam
    keep = np.flatnonzero(~bad_rows[row, indices])  # a reading at a violating beam leaves
    if keep.size == 0:
        return np.empty(0, np.intp), np.empty(0, np.intp), np.empty(0, np.intp)
    key = (row * (bad_rows.shape[1] + 1) + cum[row, indices])[keep]
    new = np.flatnonzero(np.diff(key)) + 1
    first = keep[np.concatenate(([0], new))]
    last = keep[np.concatenate((new - 1, [keep.size - 1]))]
    big = last > first
    return row[first[big]], first[big], last[big]


def cut_lines(lines: list[Line], ranges: np.ndarray, angles: np.ndarray, sigma: float,
              free_space_sigmas: float = DEFAULT_FREE_SPACE_SIGMAS) -> list[Line]:
    """``lines`` with every segment cut where a ray does not explain it (the module's rule).

    ranges: (N,) metres, NaN = no return; angles: (N,) radians, scan order; sigma: range
    noise standard deviation along the beam, metres; free_space_sigmas: the threshold in
    sigmas. Lines with no violated segment are returned as they are (same objects).
    """
    segs = [(li, s) for li, line in enumerate(lines) for s in line.segments]
    if not segs:
        return lines
    r = np.asarray(ranges, dtype=float)
    a = np.asarray(angles, dtype=float)
    margin = free_space_sigmas * sigma
    bad = violations(r, a, *segment_end_points(lines), margin)
    hit = bad.any(axis=1)
    if not hit.any():
        return lines
    seg_line = np.array([li for li, _ in segs])
    kept: dict[int, list[Segment]] = {li: [] for li in seg_line[hit].tolist()}
    for (li, seg), violated in zip(segs, hit.tolist(), strict=True):
        if not violated and li in kept:
            kept[li].append(seg)
    rows = np.flatnonzero(hit)
    parts = [np.asarray(segs[k][1].indices, dtype=np.intp) for k in rows.tolist()]
    indices = np.concatenate(parts)
    row, first, last = _first_pieces(indices, np.repeat(np.arange(rows.size), [p.size for p in parts]), bad[rows])
    line_of = seg_line[rows[row]]
    # Each line's foot, direction and orientation, and every reading's position along it.
    alpha = np.array([ln.alpha for ln in lines])
    c, sn = np.cos(alpha), np.sin(alpha)
    direction = np.column_stack([-sn, c])
    foot = np.array([ln.r for ln in lines])[:, None] * np.column_stack([c, sn])
    forward = np.einsum("ij,ij->i", np.array([ln.end for ln in lines]) - np.array([ln.start for ln in lines]),
                        direction) >= 0
    reading_line = seg_line[rows][np.repeat(np.arange(rows.size), [p.size for p in parts])]
    t = (r[indices] * (np.sin(a[indices]) * c[reading_line] - np.cos(a[indices]) * sn[reading_line]))
    # A piece lies within its segment, on the same line, so only rays that violate a segment
    # can violate a piece: where its extreme projection reaches past the beam next to it
    # (grazing incidence). Such a piece loses an end reading: the first round checks every
    # piece as it is, each later round the rest without their first, their last and both
    # end readings at once, keeping the first of those that no violating ray meets.
    cols = np.flatnonzero(hit @ bad)
    r_c, a_c = r[cols], a[cols]
    variants = 1
    while first.size:
        n = first.size
        f4 = np.concatenate([first, first + 1, first, first + 1][:variants])
        l4 = np.maximum(np.concatenate([last, last, last - 1, last - 1][:variants]), f4)  # < 2 readings: a placeholder
        line4 = np.tile(line_of, variants)
        p0, p1 = _piece_ends(t, foot[line4], direction[line4], forward[line4], f4, l4)
        clean = ~violations(r_c, a_c, p0, p1, margin).any(axis=1)
        clean = clean.reshape(variants, n) & (l4 > f4).reshape(variants, n)
        done = np.flatnonzero(clean.any(axis=0))
        v = np.argmax(clean[:, done], axis=0) * n + done  # the first clean variant of each
        for li, start, end, f, e in zip(line_of[done].tolist(), p0[v], p1[v], f4[v].tolist(), (l4[v] + 1).tolist(),
                                        strict=True):
            kept[li].append(Segment(start=start, end=end, indices=indices[f:e]))
        again = ~clean.any(axis=0) & (last - first > (1 if variants == 1 else 3))
        first, last, line_of = first[again], last[again], line_of[again]
        if variants == 4:
            first, last = first + 1, last - 1
        variants = 4
    result = []
    for li, line in enumerate(lines):
        if li not in kept:
            result.append(line)
        elif kept[li]:
            pieces = tuple(sorted(kept[li], key=lambda s: int(s.indices[0])))
            result.append(Line(r=line.r, alpha=line.alpha, indices=line.indices, start=line.start, end=line.end,
                               covariance=line.covariance, n_points=line.n_points, segments=pieces))
    return result
