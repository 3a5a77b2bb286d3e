"""Free space is evidence: no returned segment spans a ray that saw through it.

A reading whose ray meets a segment (its bearing strictly between the bearings of the
segment's ends, `mapping.raycast.segment_ranges`) and whose measured range exceeds the
segment's range along that ray by more than ``free_space_sigmas`` times the beam's range
noise ``sigma`` shows there is no surface there: the laser saw through it (a doorway, a
hole, a gap between two posts of a railing, past the edge of an occluder).

The rule, applied by `mapping.extract_lines` after every method (WSAC, SMSM, IEPF; the
parameters ``sigma`` and ``free_space_sigmas`` have the same name and meaning in all three):

- every such ray cuts the segments it meets: a segment's readings (scan order) are split
  between the readings on either side of the ray's beam; a reading of the segment whose own
  ray violates it leaves the segment (it stays among the line's readings);
- a piece's ends are the extreme projections of its readings onto the line, the start on the
  side of the line's start, as `mapping.fit.make_line` makes every segment: a piece is what
  was actually observed. A piece the cut leaves with fewer than 2 readings is no segment (a
  point meets no ray); its reading stays on the line;
- a piece whose end still reaches past a violating beam (a projection lands beyond its
  reading's beam at grazing incidence) loses that end reading, until no violating ray meets
  any piece: the rule holds exactly, whatever the geometry;
- a line keeps its (r, alpha), covariance, readings, start and end (the fit is the same
  evidence); only its ``segments`` change. A line left with no segment is dropped.

Rays in front of a segment (an occluder, a person) are no evidence against it; NaN (no
return) says nothing about where a surface is. The comparison is along the ray, where the
range noise is: measured > predicted + free_space_sigmas * sigma. On the real logs in
../shared/data the rays that a comparison along the normal (dr |cos(beam to normal)|)
would keep return a median 12-19 cm beyond the segment along the ray (4-6 sigma), grazing
rays past a wall's end that the ray-cast RMSE counts. The default, 5 sigma (15 cm at 3
cm), makes a false cut by range noise alone unlikely in a scan (a one-sided 5-sigma tail
over 361 rays: 1e-4 per scan; at 3 sigma a clean 20 m wall seen from 3 m was cut in 29 %
of scans) and gave the same ray-cast RMSE on those logs as 3 sigma (within 2 mm).
Uniformly spurious readings beyond a wall (the WSAC paper's benchmark) cut it too: a single
reading beyond a surface is the same evidence whatever caused it.
"""

from __future__ import annotations

import math

import numpy as np

from mapping.line import Line, Segment
from mapping.raycast import segment_ranges

__all__ = ["violations", "cut_lines", "DEFAULT_FREE_SPACE_SIGMAS"]

DEFAULT_FREE_SPACE_SIGMAS = 5.0


def violations(ranges: np.ndarray, angles: np.ndarray, starts: np.ndarray, ends: np.ndarray,
               margin: float) -> np.ndarray:
    """(S, N) bool: ray n meets segment s and its measured range exceeds the segment's range
    along it by more than ``margin`` metres. ranges metres (NaN = no return), angles radians,
    starts/ends (S, 2) metres."""
    t = segment_ranges(angles, starts, ends)
    with np.errstate(invalid="ignore"):
        return np.asarray(ranges, dtype=float)[None, :] > t + margin


def _piece_ends(lines, line_of, pieces, x, y) -> tuple[np.ndarray, np.ndarray]:
    """(P, 2) starts and ends (metres) of pieces, as `mapping.fit.make_line` makes segments:
    the extreme projections of the piece's readings onto its line, the start on the side of
    the line's start. line_of: (P,) line of each piece; pieces: list of P scan-index arrays."""
    sizes = np.array([p.size for p in pieces])
    idx = np.concatenate(pieces)
    at = np.concatenate(([0], np.cumsum(sizes)[:-1]))
    rho = np.array([lines[li].r for li in line_of])
    alpha = np.array([lines[li].alpha for li in line_of])
    c, s = np.cos(alpha), np.sin(alpha)
    rep = np.repeat(np.arange(sizes.size), sizes)
    t = y[idx] * c[rep] - x[idx] * s[rep]  # position along the line, metres
    lo, hi = np.minimum.reduceat(t, at), np.maximum.reduceat(t, at)
    # the line's own orientation: its start is the extreme on its first reading's side
    forward = np.array([float(np.dot(lines[li].end - lines[li].start, (-math.sin(lines[li].alpha), math.cos(lines[li].alpha)))) >= 0
                        for li in line_of])
    a, b = np.where(forward, lo, hi), np.where(forward, hi, lo)
    foot = np.stack([rho * c, rho * s], axis=1)
    direction = np.stack([-s, c], axis=1)
    return foot + a[:, None] * direction, foot + b[:, None] * direction


def _pieces(indices: np.ndarray, cuts: np.ndarray) -> list[np.ndarray]:
    """Split scan indices (scan order) at the sorted beams ``cuts``: readings on either side of
    a cutting beam go to different pieces, a reading at a cutting beam to none."""
    group = np.searchsorted(cuts, indices, side="left")
    at_cut = cuts[np.minimum(group, cuts.size - 1)] == indices
    kept, grp = indices[~at_cut], group[~at_cut]
    if kept.size == 0:
        return []
    return np.split(kept, np.flatnonzero(np.diff(grp)) + 1)


def _first_pieces(segs, bad: np.ndarray, hit: np.ndarray):
    """The pieces of the violated segments, all at once: (segment row, first, last) of every
    piece of >= 2 readings (positions into the concatenated ``indices``) and those indices."""
    rows = np.flatnonzero(hit)
    idx = [np.asarray(segs[k][1].indices, dtype=np.intp) for k in rows.tolist()]
    sizes = np.array([i.size for i in idx])
    indices = np.concatenate(idx)
    row = np.repeat(np.arange(rows.size), sizes)
    cum = np.cumsum(bad[rows], axis=1)  # violating beams of the segment up to each beam
    at_cut = bad[rows[row], indices]
    key = row * (bad.shape[1] + 1) + cum[row, indices]
    keep = np.flatnonzero(~at_cut)
    if keep.size == 0:
        return rows, np.empty(0, np.intp), np.empty(0, np.intp), np.empty(0, np.intp), indices
    k = key[keep]
    new = np.flatnonzero(np.diff(k)) + 1
    first = keep[np.concatenate(([0], new))]
    last = keep[np.concatenate((new - 1, [keep.size - 1]))]
    big = last > first
    return rows, row[first[big]], first[big], last[big], indices


def cut_lines(lines: list[Line], ranges: np.ndarray, angles: np.ndarray, sigma: float,
              free_space_sigmas: float = DEFAULT_FREE_SPACE_SIGMAS) -> list[Line]:
    """``lines`` with every segment cut where a ray saw through it (the module's rule).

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
    starts = np.array([s.start for _, s in segs], dtype=float)
    ends = np.array([s.end for _, s in segs], dtype=float)
    bad = violations(r, a, starts, ends, margin)
    hit = bad.any(axis=1)
    if not hit.any():
        return lines
    x, y = r * np.cos(a), r * np.sin(a)
    seg_line = np.array([li for li, _ in segs])
    kept: dict[int, list[Segment]] = {li: [] for li in seg_line[hit].tolist()}
    for (li, seg), violated in zip(segs, hit.tolist(), strict=True):
        if not violated and li in kept:
            kept[li].append(seg)
    rows, piece_row, first, last, indices = _first_pieces(segs, bad, hit)
    # A piece lies within its segment, on the same line: only the segment's violating rays can
    # violate it, where a projected end reaches past its reading's beam (grazing incidence).
    line_of = seg_line[rows[piece_row]].tolist()
    pieces = [indices[f: e + 1] for f, e in zip(first.tolist(), last.tolist(), strict=True)]
    if pieces:
        p0, p1 = _piece_ends(lines, line_of, pieces, x, y)
    else:
        p0 = p1 = np.empty((0, 2))
    cols = np.flatnonzero(bad[rows].any(axis=0))
    still = violations(r[cols], a[cols], p0, p1, margin) & bad[rows[piece_row]][:, cols]
    todo = []
    for k, (li, piece) in enumerate(zip(line_of, pieces, strict=True)):
        if still[k].any():
            todo.append((li, piece))
        else:
            kept[li].append(Segment(start=p0[k], end=p1[k], indices=piece))
    for li, piece in todo:
        kept[li].extend(_recut(lines, li, piece, r, a, x, y, margin))
    result = []
    for li, line in enumerate(lines):
        if li not in kept:
            result.append(line)
        elif kept[li]:
            pieces = tuple(sorted(kept[li], key=lambda s: int(s.indices[0])))
            result.append(Line(r=line.r, alpha=line.alpha, indices=line.indices, start=line.start, end=line.end,
                               covariance=line.covariance, n_points=line.n_points, segments=pieces))
    return result


def _recut(lines, li: int, indices: np.ndarray, r, a, x, y, margin: float) -> list[Segment]:
    """The pieces of ``indices`` (on line ``li``) that no violating ray meets, cutting and
    trimming until none does (the rare pieces whose extreme projection reaches past a
    violating beam, at grazing incidence)."""
    todo, done = [indices], []
    while todo:
        idx = todo.pop()
        if idx.size < 2:
            continue
        p0, p1 = _piece_ends(lines, [li], [idx], x, y)
        cuts = np.flatnonzero(violations(r, a, p0, p1, margin)[0])
        if cuts.size == 0:
            done.append(Segment(start=p0[0], end=p1[0], indices=idx))
            continue
        inside = cuts[(cuts > idx[0]) & (cuts < idx[-1])]
        if inside.size:
            todo.extend(_pieces(idx, inside))
        elif abs(int(cuts[0]) - int(idx[0])) <= abs(int(cuts[0]) - int(idx[-1])):
            todo.append(idx[1:])  # the piece reaches past a violating beam before its first reading
        else:
            todo.append(idx[:-1])
    return done
