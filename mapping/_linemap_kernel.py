"""The line map's hot loops (`mapping.linemap`), plain Python over numpy arrays: compiled by
numba in `mapping._linemap_numba` (``cache=True``), run as they are where numba is missing.

Tracks are rows of struct-of-arrays: r (T,), alpha (T,), cov (T, 2, 2), ext (T, K, 2) the
extent intervals [lo, hi] (metres along (-sin alpha, cos alpha)), the first ext_n[t] valid,
sorted and disjoint; hull (T, 2) each row's (first, last): the lowest and the highest end of its
extent (ext[t, 0, 0], ext[t, ext_n[t] - 1, 1]; NaN with no extent), kept with every write of
ext so that a test of a row against the scan reads 16 contiguous bytes, not the row's extent.
A line's segments are rows seg_start[i]:seg_start[i + 1] of segs
(k, 2, 2), world end points (metres).

`update_map` is the one entry point of an update (the others are its steps; the map's
reads use `mapped_lines`): one call per scan, no numpy glue between the steps.
"""

from __future__ import annotations

import math

import numpy as np

_TWO_PI = 2.0 * math.pi
# Beams per run of `carve`'s free-space test (a speed choice: the cuts are the same for any).
CARVE_BLOCK = 32
# Rows from which `gate_pairs` and `merge_pairs` look only at the rows `near_rows` leaves (a
# speed choice, the pairs are the same: below it the pass that finds them costs more than it saves).
NEAR_ROWS_FROM = 600


def wrapped(angle):
    """``angle`` (rad) wrapped into [-pi, pi) (branches, not a modulo: the hot loops' inputs
    are differences of wrapped angles, at most a turn or two off)."""
    while angle >= math.pi:
        angle -= _TWO_PI
    while angle < -math.pi:
        angle += _TWO_PI
    return angle


def meets_extent(lo, hi, ext, ext_n, row, gap):
    """Whether the interval [lo, hi] (metres along a track) overlaps a piece of row ``row``'s
    extent or lies within ``gap`` of one."""
    for e in range(ext_n[row]):  # noqa: SIM110 - numba compiles the loop, not a generator
        if max(lo, ext[row, e, 0]) - min(hi, ext[row, e, 1]) <= gap:
            return True
    return False


def hull_of(ext, ext_n, hull, row):
    """hull[row] = (first, last) of row ``row``'s extent (metres along the track; NaN with no
    extent), in place: the write that keeps the hull with the extent."""
    n = ext_n[row]
    if n > 0:
        hull[row, 0], hull[row, 1] = ext[row, 0, 0], ext[row, n - 1, 1]
    else:
        hull[row, 0], hull[row, 1] = np.nan, np.nan


def extent_hulls(ext, ext_n):
    """(T, 2) the hull of every row's extent (`hull_of`), computed from ext."""
    hull = np.empty((ext_n.size, 2))
    for j in range(ext_n.size):
        hull_of(ext, ext_n, hull, j)
    return hull


def pair_arrays(first, second, cost):
    """Lists of pairs (int, int) and their costs as arrays (int64, int64, float64)."""
    n = len(first)
    a, b, c = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n)
    for k in range(n):
        a[k], b[k], c[k] = first[k], second[k], cost[k]
    return a, b, c


def nearer(r_x, a_x, r_y, a_y):
    """(dr, dalpha, sign) of line x (r m, alpha rad) from line y, x written as (r, alpha)
    (sign 1) or (-r, alpha + pi) (sign -1), whichever is nearer y's alpha."""
    da = wrapped(a_x - a_y)
    sign = 1.0
    flipped = wrapped(a_x + math.pi - a_y)
    if abs(flipped) < abs(da):
        da, sign = flipped, -1.0
    return sign * r_x - r_y, da, sign


def fused(r_old, a_old, p00, p01, p11, r_x, a_x, q00, q01, q11):
    """(r, alpha, c00, c01, c11): a row's line (r_old m, a_old rad, covariance [[p00, p01],
    [p01, p11]]) updated in the Kalman manner by line x (r_x, a_x, covariance [[q00, q01],
    [q01, q11]]) in its writing nearer a_old (`nearer`); the result with r >= 0, alpha in
    (-pi, pi] and a symmetric covariance."""
    dr, da, sign = nearer(r_x, a_x, r_old, a_old)
    s00, s01, s11 = p00 + q00, p01 + sign * q01, p11 + q11
    det = s00 * s11 - s01 * s01
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    g00, g01 = p00 * i00 + p01 * i01, p00 * i01 + p01 * i11
    g10, g11 = p01 * i00 + p11 * i01, p01 * i01 + p11 * i11
    r_new = r_old + g00 * dr + g01 * da
    a_new = a_old + g10 * dr + g11 * da
    c00 = p00 - (g00 * p00 + g01 * p01)
    c01 = 0.5 * ((p01 - (g00 * p01 + g01 * p11)) + (p01 - (g10 * p00 + g11 * p01)))
    c11 = p11 - (g10 * p01 + g11 * p11)
    if r_new < 0:
        r_new, a_new, c01 = -r_new, a_new + math.pi, -c01
    a_new = math.pi - (math.pi - a_new) % _TWO_PI
    return r_new, a_new, c00, c01, c11


def line_d2(r_x, a_x, cov_x, r_y, a_y, cov_y):
    """Squared Mahalanobis distance of line x's (r, alpha) from line y's, their 2x2
    covariances summed, x written as (r, alpha) or (-r, alpha + pi), whichever is nearer y's
    alpha (a line near r = 0 has both writings)."""
    dr, da, sign = nearer(r_x, a_x, r_y, a_y)
    s00 = cov_y[0, 0] + cov_x[0, 0]
    s01 = cov_y[0, 1] + sign * cov_x[0, 1]
    s11 = cov_y[1, 1] + cov_x[1, 1]
    return (s11 * dr * dr - 2.0 * s01 * dr * da + s00 * da * da) / (s00 * s11 - s01 * s01)


def gathered(rows, tc, ts, tr_r, tr_cov):
    """cos, sin (tc, ts), r and the covariance's diagonal (r r, alpha alpha) of ``rows``, each
    contiguous (`bounds_pass`'s loop over them vectorises)."""
    m = rows.size
    g_c, g_s, g_r, g_v00, g_v11 = np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    for q in range(m):
        j = rows[q]
        g_c[q], g_s[q], g_r[q], g_v00[q], g_v11[q] = tc[j], ts[j], tr_r[j], tr_cov[j, 0, 0], tr_cov[j, 1, 1]
    return g_c, g_s, g_r, g_v00, g_v11


def bounds_pass(lc, ls, r, v00, v11, g_c, g_s, g_r, g_v00, g_v11, gate, passed):
    """passed[q]: the lower bounds of the squared Mahalanobis distance between (r, alpha)
    (lc, ls: cos, sin of alpha; v00, v11: its covariance's diagonal) and the q-th gathered row
    (`gathered`) are within ``gate``: |da| >= |sin da| so d2 >= sin(da)^2 / s11, and d2 >=
    dr^2 / s00, dr in the writing (r, alpha) or (-r, alpha + pi) nearer the row's alpha.
    Branch-free, so it vectorises (the parallel walls of a building pass the first bound
    often: a branch on each would be mispredicted)."""
    for q in range(g_c.size):
        c, s = g_c[q], g_s[q]
        cross = ls * c - lc * s
        same, flipped = r - g_r[q], -r - g_r[q]
        near_r = same if lc * c + ls * s >= 0 else flipped
        passed[q] = not ((cross * cross > gate * (g_v11[q] + v11)) | (near_r * near_r > gate * (g_v00[q] + v00)))


def gate_pairs(line_r, line_a, line_cov, segs, seg_start, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n, hull, gate, gap):
    """The (line, row, cost) triples whose squared Mahalanobis distance of (r, alpha) is
    within ``gate`` and where a segment of the line overlaps the row's extent or lies
    within ``gap`` metres of it. A line near r = 0 is compared in the writing (r, alpha)
    or (-r, alpha + pi) nearer the track's alpha. tc, ts: cos, sin of tr_a (`trig`); hull:
    the rows' extent hulls (`hull_of`). From ``NEAR_ROWS_FROM`` rows on only the rows
    `near_rows` leaves are looked at."""
    out_l, out_t, out_c = [], [], []
    n_lines = line_r.size
    use_near = tr_r.size >= NEAR_ROWS_FROM and n_lines > 0
    near = np.empty(0, np.int64)
    if use_near:
        circles = np.empty((n_lines, 3))
        for i in range(n_lines):
            circles[i, 0], circles[i, 1], circles[i, 2] = segments_circle(segs, seg_start[i], seg_start[i + 1])
        near = near_rows(one_circle(circles), tc, ts, ext_n, hull, gap)
    rows = near if use_near else np.arange(tr_r.size)
    g_c, g_s, g_r, g_v00, g_v11 = gathered(rows, tc, ts, tr_r, tr_cov)
    passed = np.empty(rows.size, np.bool_)
    for i in range(n_lines):
        lc, ls = math.cos(line_a[i]), math.sin(line_a[i])
        cx, cy, reach = segments_circle(segs, seg_start[i], seg_start[i + 1])
        bounds_pass(lc, ls, line_r[i], line_cov[i, 0, 0], line_cov[i, 1, 1], g_c, g_s, g_r, g_v00, g_v11, gate, passed)
        for q in range(rows.size):
            if not passed[q]:
                continue
            j = rows[q]
            if ext_n[j] == 0:
                continue
            c, s = tc[j], ts[j]
            # The line's circle projected on the row's line against the extent's hull: every
            # segment's projection lies within it, so none could pass the test below (the
            # collinear rows of other walls fail here, cheaper than d2).
            first, last = hull[j, 0], hull[j, 1]
            along = cx * -s + cy * c
            if max(along - reach, first) - min(along + reach, last) > gap:
                continue
            d2 = line_d2(line_r[i], line_a[i], line_cov[i], tr_r[j], tr_a[j], tr_cov[j])
            if not d2 <= gate:
                continue
            dx, dy = -s, c
            ok = False
            for g in range(seg_start[i], seg_start[i + 1]):
                t0 = segs[g, 0, 0] * dx + segs[g, 0, 1] * dy
                t1 = segs[g, 1, 0] * dx + segs[g, 1, 1] * dy
                lo, hi = min(t0, t1), max(t0, t1)
                if max(lo, first) - min(hi, last) > gap:
                    continue
                if meets_extent(lo, hi, ext, ext_n, j, gap):
                    ok = True
                    break
            if ok:
                out_l.append(i)
                out_t.append(j)
                out_c.append(d2)
    return pair_arrays(out_l, out_t, out_c)


def one_circle(circles):
    """(x, y, radius): one circle (metres) holding the (k, 3) ``circles`` (x, y, radius;
    radius -inf: none, left out), widened by a rounding allowance (1e-9 of the coordinates)
    so that a projection of a point of theirs computed in floating point never falls outside
    its; none: radius -inf."""
    x0, x1, y0, y1 = math.inf, -math.inf, math.inf, -math.inf
    for i in range(circles.shape[0]):
        if circles[i, 2] > -math.inf:
            x0, x1 = min(x0, circles[i, 0]), max(x1, circles[i, 0])
            y0, y1 = min(y0, circles[i, 1]), max(y1, circles[i, 1])
    if x0 > x1:
        return 0.0, 0.0, -math.inf
    mx, my = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    radius = -math.inf
    for i in range(circles.shape[0]):
        radius = max(radius, math.hypot(circles[i, 0] - mx, circles[i, 1] - my) + circles[i, 2])
    return mx, my, radius + 1e-9 * (1.0 + abs(mx) + abs(my) + radius)


def near_rows(circle, tc, ts, ext_n, hull, gap):
    """The rows with some extent whose hull the projection of ``circle`` (x, y, radius,
    metres; `one_circle`) on the row's line meets or continues within ``gap`` metres, in
    order. A row left out is missed, by more than ``gap``, by the projection of any point
    inside the circle: of every line of the scan (`gate_pairs`: each line's
    `segments_circle` inside it), or of every touched row's hull (`merge_pairs`)."""
    mx, my, radius = circle
    rows = np.empty(ext_n.size, np.int64)
    if radius == -math.inf:  # nothing to meet
        return rows[:0]
    n = 0
    for j in range(ext_n.size):
        if ext_n[j] == 0:
            continue
        along = mx * -ts[j] + my * tc[j]
        if max(along - radius, hull[j, 0]) - min(along + radius, hull[j, 1]) > gap:
            continue
        rows[n] = j
        n += 1
    return rows[:n]


def hull_circles(rows, tr_r, tc, ts, ext_n, hull):
    """(len(rows), 3): for each of ``rows`` a circle (x, y, radius, metres, world) holding
    the world end points of its extent's hull, the radius widened by 1e-6 m as
    `segments_circle`'s; a row with no extent: radius -inf."""
    out = np.empty((rows.size, 3))
    for q in range(rows.size):
        j = rows[q]
        if ext_n[j] == 0:
            out[q, 0], out[q, 1], out[q, 2] = 0.0, 0.0, -math.inf
            continue
        c, s = tc[j], ts[j]
        mid = 0.5 * (hull[j, 0] + hull[j, 1])
        out[q, 0], out[q, 1] = tr_r[j] * c - mid * s, tr_r[j] * s + mid * c
        out[q, 2] = 0.5 * (hull[j, 1] - hull[j, 0]) + 1e-6
    return out


def segments_circle(segs, start, stop):
    """(x, y, radius): a circle (metres) holding the end points of segs[start:stop], its
    radius widened by 1e-6 m so that a projection of an end point computed in floating point
    never falls outside the circle's; no segments: radius -inf (no projection meets it)."""
    if stop == start:
        return 0.0, 0.0, -math.inf
    x0, y0 = segs[start, 0, 0], segs[start, 0, 1]
    x1, y1 = x0, y0
    for q in range(start, stop):
        for e in range(2):
            x0, x1 = min(x0, segs[q, e, 0]), max(x1, segs[q, e, 0])
            y0, y1 = min(y0, segs[q, e, 1]), max(y1, segs[q, e, 1])
    mx, my = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    return mx, my, 0.5 * math.hypot(x1 - x0, y1 - y0) + 1e-6


def merge_sorted(lo, hi, n, out, row):
    """Sort the n intervals (lo, hi) by lo, merge the overlapping ones into out[row];
    returns how many."""
    order = np.argsort(lo[:n])
    m = 0
    for k in order:
        a, b = lo[k], hi[k]
        if m > 0 and a <= out[row, m - 1, 1]:
            if b > out[row, m - 1, 1]:
                out[row, m - 1, 1] = b
        else:
            out[row, m, 0] = a
            out[row, m, 1] = b
            m += 1
    for k in range(m, out.shape[1]):
        out[row, k, 0] = np.nan
        out[row, k, 1] = np.nan
    return m


def fuse(li, rows, line_r, line_a, line_cov, segs, seg_start, tr_r, tr_a, tr_cov, ext, ext_n, hull, kalman):
    """For each pair (li[k], rows[k]): with ``kalman``, the Kalman update of the row's (r,
    alpha, cov) with the line's (normal flipped back when r turns negative); then the row's
    extent becomes the union of its intervals (re-projected on the updated line) and the
    line's segments (and hull, `hull_of`). In place; ext must be wide enough (ext_n + the
    line's segments)."""
    width = ext.shape[1]
    lo = np.empty(width)
    hi = np.empty(width)
    for k in range(li.size):
        i, j = li[k], rows[k]
        r_old, a_old = tr_r[j], tr_a[j]
        if kalman:
            r_new, a_new, c00, c01, c11 = fused(r_old, a_old, tr_cov[j, 0, 0], tr_cov[j, 0, 1], tr_cov[j, 1, 1],
                                                line_r[i], line_a[i], line_cov[i, 0, 0], line_cov[i, 0, 1],
                                                line_cov[i, 1, 1])
            tr_r[j], tr_a[j] = r_new, a_new
            tr_cov[j, 0, 0], tr_cov[j, 0, 1], tr_cov[j, 1, 0], tr_cov[j, 1, 1] = c00, c01, c01, c11
        a_new = tr_a[j]
        dx, dy = -math.sin(a_new), math.cos(a_new)
        # old interval end p = r_old n_old + t d_old, projected on d_new
        base = r_old * (math.cos(a_old) * dx + math.sin(a_old) * dy)
        scale = -math.sin(a_old) * dx + math.cos(a_old) * dy
        n = 0
        for e in range(ext_n[j]):
            t0, t1 = base + scale * ext[j, e, 0], base + scale * ext[j, e, 1]
            lo[n], hi[n] = min(t0, t1), max(t0, t1)
            n += 1
        for s in range(seg_start[i], seg_start[i + 1]):
            t0 = segs[s, 0, 0] * dx + segs[s, 0, 1] * dy
            t1 = segs[s, 1, 0] * dx + segs[s, 1, 1] * dy
            lo[n], hi[n] = min(t0, t1), max(t0, t1)
            n += 1
        ext_n[j] = merge_sorted(lo, hi, n, ext, j)
        hull_of(ext, ext_n, hull, j)


def end_boxes(ranges, ray_x, ray_y, ox, oy, block):
    """(blocks, 4): the bounding box (x_lo, x_hi, y_lo, y_hi, metres, world) of the end
    points of the finite readings in each run of ``block`` adjacent beams (the last run
    shorter); an empty box (inf, -inf, inf, -inf) where a run has none."""
    n_blocks = (ranges.size + block - 1) // block
    boxes = np.empty((n_blocks, 4))
    boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3] = math.inf, -math.inf, math.inf, -math.inf
    for k in range(ranges.size):
        if math.isfinite(ranges[k]):
            b = k // block
            x, y = ox + ranges[k] * ray_x[k], oy + ranges[k] * ray_y[k]
            boxes[b, 0], boxes[b, 1] = min(boxes[b, 0], x), max(boxes[b, 1], x)
            boxes[b, 2], boxes[b, 3] = min(boxes[b, 2], y), max(boxes[b, 3], y)
    return boxes


def first_at_least(angles, value, per_rad):
    """``np.searchsorted(angles, value)`` (the first index whose angle is >= ``value``;
    angles increasing) by a walk from a guess of a uniform grid of ``per_rad`` beams per
    radian: a step or two where the beams are evenly spaced."""
    n = angles.size
    if not math.isfinite(value) or n == 0:
        return int(np.searchsorted(angles, value))
    guess = (value - angles[0]) * per_rad
    i = n if guess >= n else (min(int(guess) + 1, n) if guess > 0.0 else 0)
    while i > 0 and angles[i - 1] >= value:
        i -= 1
    while i < n and angles[i] < value:
        i += 1
    return i


def carve(ranges, angles, ox, oy, theta, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n, hull, mapped,
          sigma, sigmas, pose_var_xy, pose_var_theta, min_rays, block):
    """The cuts of this scan's rays in the mapped rows' extents: (row, lo, hi) triples.

    A finite reading's ray crossing a mapped row's line inside its extent, at a range
    ``dist`` more than ``sigmas`` * sqrt(sigma^2 + (line and pose variance across the line)
    / cos(incidence)^2) in front of the reading, sees through it; each ray of a run of at
    least ``min_rays`` adjacent such rays (one row) cuts the extent from halfway to the
    previous beam's crossing to halfway to the next's (where a neighbour does not cross the
    line ahead, as far as the other side, at least 0.05 m).

    block: with block > 0, the beams go in runs of ``block`` (`end_boxes`), and a run none of
    whose readings ends beyond a row's line (seen from the sensor) is passed over for that
    row without a look at its beams; the same cuts as ``block`` = 0 (every beam looked at)."""
    out_row, out_lo, out_hi = [], [], []
    reach, longest = 0.0, 0.0  # m: the longest reading, the longest finite one
    for k in range(ranges.size):
        if ranges[k] > reach:
            reach = ranges[k]
        if ranges[k] > longest and math.isfinite(ranges[k]):
            longest = ranges[k]
    base_margin = sigmas * sigma
    n_rays = ranges.size
    ray_x = np.cos(angles + theta)
    ray_y = np.sin(angles + theta)
    boxes = end_boxes(ranges, ray_x, ray_y, ox, oy, block) if block > 0 else np.empty((0, 4))
    # the box of all the runs' boxes: a row none of whose runs could be seen through (no box beyond its line) is passed over whole
    wx0, wx1, wy0, wy1 = math.inf, -math.inf, math.inf, -math.inf
    for b in range(boxes.shape[0]):
        wx0, wx1 = min(wx0, boxes[b, 0]), max(wx1, boxes[b, 1])
        wy0, wy1 = min(wy0, boxes[b, 2]), max(wy1, boxes[b, 3])
    # A reading ends beyond a line only if its end point's projection on the normal passes
    # r: a run whose box does not is skipped (by a rounding allowance short of r).
    beyond_tol = 1e-9 * (1.0 + abs(ox) + abs(oy) + longest)
    mid_bearing = 0.5 * (angles[0] + angles[n_rays - 1])  # rad, the scan's central beam
    span = angles[n_rays - 1] - angles[0]
    per_rad = (n_rays - 1) / span if span > 0.0 else 0.0  # beams per radian, were they even
    run_t = np.empty(n_rays)  # the run's cuts: run_t[q] to run_h[q]
    run_h = np.empty(n_rays)
    for j in range(tr_r.size):
        if not mapped[j] or ext_n[j] == 0:
            continue
        ca, sa = tc[j], ts[j]
        offset = tr_r[j] - ox * ca - oy * sa
        t_o = -ox * sa + oy * ca
        lo_all, hi_all = hull[j, 0], hull[j, 1]
        beside = t_o - min(max(t_o, lo_all), hi_all)
        if offset * offset + beside * beside >= reach * reach or abs(offset) < 1e-6:
            continue
        if block > 0:  # every run's box test below would pass over every run (the whole box's corner bounds theirs)
            if offset > 0.0:
                far = ca * (wx1 if ca > 0.0 else wx0) + sa * (wy1 if sa > 0.0 else wy0)
                if not far > tr_r[j] - beyond_tol:
                    continue
            else:
                near = ca * (wx0 if ca > 0.0 else wx1) + sa * (wy0 if sa > 0.0 else wy1)
                if not near < tr_r[j] + beyond_tol:
                    continue
        # Only the beams between the bearings of the extent's ends can cross it.
        x0, y0 = ca * tr_r[j] - sa * lo_all - ox, sa * tr_r[j] + ca * lo_all - oy
        x1, y1 = ca * tr_r[j] - sa * hi_all - ox, sa * tr_r[j] + ca * hi_all - oy
        b0 = mid_bearing + wrapped(math.atan2(y0, x0) - theta - mid_bearing)
        b1 = mid_bearing + wrapped(math.atan2(y1, x1) - theta - mid_bearing)
        k_first, k_last = 0, n_rays
        if abs(wrapped(b1 - b0)) == abs(b1 - b0) or abs(abs(wrapped(b1 - b0)) - abs(b1 - b0)) < 1e-9:
            k_first = max(first_at_least(angles, min(b0, b1), per_rad) - 1, 0)
            k_last = min(first_at_least(angles, max(b0, b1), per_rad) + 1, n_rays)
        run = 0
        # One beam a step; a run of beams the box test passes over is one step, a ray not
        # through; the step at k_last ends the row. A ray not through ends the run so far.
        k = k_first
        block_end = k_first  # the beams before it are in runs already tested
        while k <= k_last:
            through = False
            k_next = k + 1
            if k < k_last:
                skipped = False
                if block > 0 and k >= block_end:
                    block_end = min((k // block + 1) * block, k_last)
                    b = k // block
                    if offset > 0.0:  # a reading ends beyond the line: n . p > r (the box's corner furthest along n)
                        far = ca * (boxes[b, 1] if ca > 0.0 else boxes[b, 0]) + sa * (boxes[b, 3] if sa > 0.0 else boxes[b, 2])
                        skipped = not far > tr_r[j] - beyond_tol
                    else:
                        near = ca * (boxes[b, 0] if ca > 0.0 else boxes[b, 1]) + sa * (boxes[b, 2] if sa > 0.0 else boxes[b, 3])
                        skipped = not near < tr_r[j] + beyond_tol
                    if skipped:
                        k_next = block_end
                rng = ranges[k]
                if not skipped and math.isfinite(rng):
                    ux, uy = ray_x[k], ray_y[k]
                    nu = ca * ux + sa * uy
                    dist = offset / nu if nu != 0.0 else -1.0
                    if dist > 0.0 and rng - dist > base_margin:
                        t = t_o + dist * (-sa * ux + ca * uy)
                        for e in range(ext_n[j]):
                            if t <= ext[j, e, 0]:  # sorted: no later interval holds t
                                break
                            if t < ext[j, e, 1]:
                                var_line = tr_cov[j, 0, 0] - 2.0 * t * tr_cov[j, 0, 1] + t * t * tr_cov[j, 1, 1]
                                var_pose = pose_var_xy + dist * dist * pose_var_theta
                                margin = sigmas * math.sqrt(sigma * sigma + (var_line + var_pose) / (nu * nu))
                                through = rng - dist > margin
                                break
            if not through:
                if run >= min_rays:
                    for q in range(run):
                        out_row.append(j)
                        out_lo.append(run_t[q])
                        out_hi.append(run_h[q])
                run = 0
                k = k_next
                continue
            cut_lo, cut_hi = t, t
            for nb in (k - 1, k + 1):
                if nb < 0 or nb >= n_rays:
                    continue
                nv = ca * ray_x[nb] + sa * ray_y[nb]
                if nv == 0.0:
                    continue
                s_nb = offset / nv
                if s_nb <= 0.0:
                    continue
                halfway = 0.5 * (t + t_o + s_nb * (-sa * ray_x[nb] + ca * ray_y[nb]))
                cut_lo, cut_hi = min(cut_lo, halfway), max(cut_hi, halfway)
            if cut_lo == t:
                cut_lo = t - max(cut_hi - t, 0.05)
            if cut_hi == t:
                cut_hi = t + max(t - cut_lo, 0.05)
            run_t[run] = cut_lo
            run_h[run] = cut_hi
            run += 1
            k = k_next
    n = len(out_row)
    rows, lo, hi = np.empty(n, np.int64), np.empty(n), np.empty(n)
    for k in range(n):
        rows[k], lo[k], hi[k] = out_row[k], out_lo[k], out_hi[k]
    return rows, lo, hi


def subtract(ext, ext_n, cut_rows, cut_lo, cut_hi, out, out_n, min_piece):
    """out[g] = the extent of the g-th row of ``cut_rows`` (sorted, grouped) less its cuts,
    out_n[g] how many intervals; out is (groups, width, 2), wide enough (ext_n + cuts). A
    piece a cut leaves shorter than ``min_piece`` metres is dropped."""
    k = 0
    g = 0
    while k < cut_rows.size:
        j = cut_rows[k]
        end = k
        while end < cut_rows.size and cut_rows[end] == j:
            end += 1
        order = np.argsort(cut_lo[k:end]) + k
        m = 0
        for e in range(ext_n[j]):
            start, stop = ext[j, e, 0], ext[j, e, 1]
            for c in order:
                c0, c1 = cut_lo[c], cut_hi[c]
                if c1 <= start or c0 >= stop:
                    continue
                if c0 - start >= min_piece:
                    out[g, m, 0], out[g, m, 1] = start, c0
                    m += 1
                start = max(start, c1)
                if start >= stop:
                    break
            if stop - start >= min_piece or (start == ext[j, e, 0] and stop > start):
                out[g, m, 0], out[g, m, 1] = start, stop
                m += 1
        out_n[g] = m
        g += 1
        k = end


def trig(alpha, cached, tc, ts):
    """(cached, tc, ts): cos and sin of ``alpha`` (tc, ts), from the previous ones where
    alpha equals ``cached`` (the alpha they were computed for), computed for the rest (rows
    changed or new); the arrays themselves, updated in place, where their length is alpha's."""
    n = alpha.size
    if cached.size != n:
        m = min(n, cached.size)
        c2, tc2, ts2 = np.full(n, np.nan), np.empty(n), np.empty(n)
        c2[:m], tc2[:m], ts2[:m] = cached[:m], tc[:m], ts[:m]
        cached, tc, ts = c2, tc2, ts2
    for j in range(n):
        if alpha[j] != cached[j]:
            cached[j] = alpha[j]
            tc[j], ts[j] = math.cos(alpha[j]), math.sin(alpha[j])
    return cached, tc, ts


def predict(status, hull, ext_n, cov, var_offset, var_rotation, dormant):
    """The random walk of the rows not ``dormant``: ``var_offset`` (m^2) on r and
    ``var_rotation`` (rad^2) about the centre of the extent's hull, in place."""
    for j in range(status.size):
        if status[j] == dormant:
            continue
        centre = 0.0
        if ext_n[j] > 0:
            centre = 0.5 * (hull[j, 0] + hull[j, 1])
        cov[j, 0, 0] += var_offset + var_rotation * centre * centre
        cov[j, 0, 1] += var_rotation * centre
        cov[j, 1, 0] += var_rotation * centre
        cov[j, 1, 1] += var_rotation


def merge_pairs(rows, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n, hull, gate, gap):
    """(a, b, cost) for each row a in ``rows`` and every other row b whose (r, alpha) is
    within ``gate`` of a's (squared Mahalanobis, both covariances) and whose extent a's
    overlaps or continues within ``gap`` metres (a's intervals projected on b's line).
    tc, ts: cos, sin of tr_a (`trig`); hull: the rows' extent hulls (`hull_of`). From
    ``NEAR_ROWS_FROM`` rows on only the rows `near_rows` leaves for the circle of ``rows``'
    hulls (`hull_circles`) are looked at."""
    out_a, out_b, out_c = [], [], []
    use_near = tr_r.size >= NEAR_ROWS_FROM
    near = np.empty(0, np.int64)
    if use_near:
        near = near_rows(one_circle(hull_circles(rows, tr_r, tc, ts, ext_n, hull)), tc, ts, ext_n, hull, gap)
    rows_b = near if use_near else np.arange(tr_r.size)
    g_c, g_s, g_r, g_v00, g_v11 = gathered(rows_b, tc, ts, tr_r, tr_cov)
    passed = np.empty(rows_b.size, np.bool_)
    for a in rows:
        if ext_n[a] == 0:
            continue
        ca, sa, ra = tc[a], ts[a], tr_r[a]
        a_first, a_last = hull[a, 0], hull[a, 1]
        # the lower bounds of d2 (as `gate_pairs`), then the hulls, then d2
        bounds_pass(ca, sa, ra, tr_cov[a, 0, 0], tr_cov[a, 1, 1], g_c, g_s, g_r, g_v00, g_v11, gate, passed)
        for q in range(rows_b.size):
            if not passed[q]:
                continue
            b = rows_b[q]
            if b == a or ext_n[b] == 0:
                continue
            dx, dy = -ts[b], tc[b]
            base = ra * (ca * dx + sa * dy)
            scale = -sa * dx + ca * dy
            t0, t1 = base + scale * a_first, base + scale * a_last
            if max(min(t0, t1), hull[b, 0]) - min(max(t0, t1), hull[b, 1]) > gap:
                continue
            d2 = line_d2(ra, tr_a[a], tr_cov[a], tr_r[b], tr_a[b], tr_cov[b])
            if not d2 <= gate:
                continue
            ok = False
            for e in range(ext_n[a]):
                t0, t1 = base + scale * ext[a, e, 0], base + scale * ext[a, e, 1]
                lo, hi = min(t0, t1), max(t0, t1)
                if meets_extent(lo, hi, ext, ext_n, b, gap):
                    ok = True
                    break
            if ok:
                out_a.append(a)
                out_b.append(b)
                out_c.append(d2)
    return pair_arrays(out_a, out_b, out_c)


def assign_dense(cost):
    """`mapping.tracking.assign` compiled: (rows, cols) of an exact minimum-cost assignment
    of the (n_rows, n_cols) ``cost`` using no ``inf`` entry (Hungarian with potentials, the
    matrix padded square with a cost above any finite total)."""
    n_rows, n_cols = cost.shape
    n = max(n_rows, n_cols)
    total = 0.0
    for i in range(n_rows):
        for j in range(n_cols):
            if math.isfinite(cost[i, j]):
                total += abs(cost[i, j])
    big = (total + 1.0) * 2.0
    square = np.full((n, n), big)
    for i in range(n_rows):
        for j in range(n_cols):
            if math.isfinite(cost[i, j]):
                square[i, j] = cost[i, j]
    u = np.zeros(n + 1)
    v = np.zeros(n + 1)
    owner = np.zeros(n + 1, np.int64)
    way = np.zeros(n + 1, np.int64)
    for row in range(1, n + 1):
        owner[0] = row
        col0 = 0
        minv = np.full(n + 1, np.inf)
        used = np.zeros(n + 1, np.bool_)
        while True:
            used[col0] = True
            row0 = owner[col0]
            delta = np.inf
            col1 = 0
            for j in range(1, n + 1):
                if not used[j]:
                    cur = square[row0 - 1, j - 1] - u[row0] - v[j]
                    if cur < minv[j]:
                        minv[j] = cur
                        way[j] = col0
                    if minv[j] < delta:
                        delta = minv[j]
                        col1 = j
            for j in range(n + 1):
                if used[j]:
                    u[owner[j]] += delta
                    v[j] -= delta
                else:
                    minv[j] -= delta
            col0 = col1
            if owner[col0] == 0:
                break
        while col0:
            col1 = way[col0]
            owner[col0] = owner[col1]
            col0 = col1
    out_r, out_c = [], []
    for col in range(1, n + 1):
        i, j = owner[col] - 1, col - 1
        if i < n_rows and j < n_cols and math.isfinite(cost[i, j]):
            out_r.append(i)
            out_c.append(j)
    m = len(out_r)
    rows, cols = np.empty(m, np.int64), np.empty(m, np.int64)
    for k in range(m):
        rows[k], cols[k] = out_r[k], out_c[k]
    return rows, cols


def lines_agree(line_r, line_a, cov, i, k, gate):
    """Whether lines i and k are within ``gate`` (squared Mahalanobis distance of (r, alpha),
    their covariances ``cov`` summed; the writing of k nearer i's alpha)."""
    return line_d2(line_r[k], line_a[k], cov[k], line_r[i], line_a[i], cov[i]) <= gate


def associate(line_r, line_a, line_cov, own_cov, segs, seg_start, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n, hull,
              gate, gap):
    """The scan's association over the gated pairs (`gate_pairs`): (lines, rows) of a
    minimum-cost assignment (a pair alone in its line and its row taken as is, the rest by
    `assign_dense`), then each line left out with its best gated row (one wall, two lines);
    and (first, second) the row pairs one line was compatible with (its best row and each
    other one: the same wall, to merge)."""
    li, rows, cost = gate_pairs(line_r, line_a, line_cov, segs, seg_start, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n,
                                hull, gate, gap)
    n_lines, n_rows = line_r.size, tr_r.size
    line_deg = np.zeros(n_lines, np.int64)
    row_deg = np.zeros(n_rows, np.int64)
    best = np.full(n_lines, -1, np.int64)
    best_cost = np.full(n_lines, np.inf)
    for k in range(li.size):
        line_deg[li[k]] += 1
        row_deg[rows[k]] += 1
        if cost[k] < best_cost[li[k]]:
            best_cost[li[k]] = cost[k]
            best[li[k]] = rows[k]
    m = li.size
    pl, pr = np.empty(m, np.int64), np.empty(m, np.int64)  # at most one pair per gated pair
    ca, cb = np.empty(m, np.int64), np.empty(m, np.int64)
    n_pairs = n_cog = 0
    line_at = np.full(n_lines, -1, np.int64)
    row_at = np.full(n_rows, -1, np.int64)
    tangled_l = np.empty(m, np.int64)
    tangled_r = np.empty(m, np.int64)
    n_tl = n_tr = 0
    for k in range(m):
        i, j = li[k], rows[k]
        if line_deg[i] > 1 and j != best[i]:
            ca[n_cog], cb[n_cog] = best[i], j
            n_cog += 1
        if line_deg[i] == 1 and row_deg[j] == 1:
            pl[n_pairs], pr[n_pairs] = i, j
            n_pairs += 1
            continue
        if line_at[i] < 0:
            line_at[i] = n_tl
            tangled_l[n_tl] = i
            n_tl += 1
        if row_at[j] < 0:
            row_at[j] = n_tr
            tangled_r[n_tr] = j
            n_tr += 1
    if n_tl > 0:
        matrix = np.full((n_tl, n_tr), np.inf)
        for k in range(m):
            i, j = li[k], rows[k]
            if not (line_deg[i] == 1 and row_deg[j] == 1):
                matrix[line_at[i], row_at[j]] = cost[k]
        si, sj = assign_dense(matrix)
        for k in range(si.size):
            pl[n_pairs], pr[n_pairs] = tangled_l[si[k]], tangled_r[sj[k]]
            n_pairs += 1
    # A line that gated but lost the assignment (a second line of a wall its first took in
    # this scan, one each side of an occluder) joins its best track too, after the others,
    # if it is the same surface as the line that took that track: both are in this scan's
    # frame, so their own covariances (``own_cov``, no pose term) compare them; a step in a
    # wall or a desk in front of it (cm apart: one track within the pose's uncertainty) is
    # a line of its own.
    assigned = np.zeros(n_lines, np.bool_)
    winner = np.full(n_rows, -1, np.int64)
    for k in range(n_pairs):
        assigned[pl[k]] = True
        winner[pr[k]] = pl[k]
    for i in range(n_lines):
        if not assigned[i] and best[i] >= 0 and n_pairs < m:
            w = winner[best[i]]
            if w >= 0 and not lines_agree(line_r, line_a, own_cov, i, w, gate):
                continue
            pl[n_pairs], pr[n_pairs] = i, best[i]
            n_pairs += 1
    pl, pr, ca, cb = pl[:n_pairs], pr[:n_pairs], ca[:n_cog], cb[:n_cog]
    return pl, pr, ca, cb


def bookkeep(pair_rows, status, hits, misses, last_seen, stamp, hits_needed, misses_max,
             tentative, confirmed, dormant):
    """After the fusion, in place: the rows seen (``pair_rows``) gain a hit, lose their misses,
    take ``stamp``, wake (dormant) or get confirmed (``hits_needed``); the others not
    dormant count a miss, and at ``misses_max`` a confirmed row turns dormant. Returns
    (seen, drop): the rows seen, and the tentative rows to delete."""
    n = status.size
    seen = np.zeros(n, np.bool_)
    drop = np.zeros(n, np.bool_)
    for k in range(pair_rows.size):
        seen[pair_rows[k]] = True
    for j in range(n):
        if seen[j]:
            hits[j] += 1
            misses[j] = 0
            last_seen[j] = stamp
            if status[j] == dormant or hits[j] >= hits_needed:
                status[j] = confirmed
        elif status[j] != dormant:
            misses[j] += 1
            if misses[j] >= misses_max:
                if status[j] == confirmed:
                    status[j] = dormant
                elif status[j] == tentative:
                    drop[j] = True
    return seen, drop


def merge_rows(a, b, cost, ids, r, alpha, cov, ext, ext_n, hull, hits, misses, last_seen, status,
               hits_needed, tentative, confirmed):
    """Merge the row pairs (a[k], b[k]) in order of ``cost``, each row at most once: the
    younger (larger id) into the older, by a Kalman update with the younger's line and the
    union of both extents (on the updated line); hits add up, misses take the smaller,
    last_seen the later, and the older is confirmed if either was or the hits reach
    ``hits_needed`` (the older's hull too, `hull_of`). A pair whose union may not fit ext's width waits. Returns into (T,):
    for each merged row the row it went into, else -1."""
    into = np.full(r.size, -1, np.int64)
    width = ext.shape[1]
    lo = np.empty(2 * width)
    hi = np.empty(2 * width)
    for k in np.argsort(cost):
        x, y = a[k], b[k]
        if into[x] >= 0 or into[y] >= 0 or x == y:
            continue
        keep, drop = (x, y) if ids[x] < ids[y] else (y, x)
        if ext_n[keep] + ext_n[drop] > width:
            continue
        r_old, a_old = r[keep], alpha[keep]
        dr_, da_ = r[drop], alpha[drop]
        r_new, a_new, c00, c01, c11 = fused(r_old, a_old, cov[keep, 0, 0], cov[keep, 0, 1], cov[keep, 1, 1], dr_, da_,
                                            cov[drop, 0, 0], cov[drop, 0, 1], cov[drop, 1, 1])
        r[keep], alpha[keep] = r_new, a_new
        cov[keep, 0, 0], cov[keep, 0, 1], cov[keep, 1, 0], cov[keep, 1, 1] = c00, c01, c01, c11
        dx, dy = -math.sin(a_new), math.cos(a_new)
        n = 0
        for row, rr, aa in ((keep, r_old, a_old), (drop, dr_, da_)):
            base = rr * (math.cos(aa) * dx + math.sin(aa) * dy)
            scale = -math.sin(aa) * dx + math.cos(aa) * dy
            for e in range(ext_n[row]):
                t0, t1 = base + scale * ext[row, e, 0], base + scale * ext[row, e, 1]
                lo[n], hi[n] = min(t0, t1), max(t0, t1)
                n += 1
        ext_n[keep] = merge_sorted(lo, hi, n, ext, keep)
        hull_of(ext, ext_n, hull, keep)
        hits[keep] += hits[drop]
        misses[keep] = min(misses[keep], misses[drop])
        if last_seen[drop] > last_seen[keep] or not math.isfinite(last_seen[keep]):
            last_seen[keep] = last_seen[drop]
        if status[keep] != tentative or status[drop] != tentative or hits[keep] >= hits_needed:
            status[keep] = confirmed
        into[drop] = keep
    return into


def add_pose_term(line_cov, alpha, ox, oy, pose_cov):
    """(n, 2, 2) ``line_cov`` plus J P J^T: the pose covariance P (3x3 of x m, y m, theta
    rad) of the origin (``ox``, ``oy``) propagated into world lines (alpha rad) seen from
    it, J = d(r, alpha)/d(x, y, theta) = [[cos alpha, sin alpha, -ox sin alpha + oy cos alpha],
    [0, 0, 1]]."""
    out = np.empty_like(line_cov)
    for i in range(alpha.size):
        c, s = math.cos(alpha[i]), math.sin(alpha[i])
        j0, j1, j2 = c, s, -ox * s + oy * c
        p0 = j0 * pose_cov[0, 0] + j1 * pose_cov[1, 0] + j2 * pose_cov[2, 0]
        p1 = j0 * pose_cov[0, 1] + j1 * pose_cov[1, 1] + j2 * pose_cov[2, 1]
        p2 = j0 * pose_cov[0, 2] + j1 * pose_cov[1, 2] + j2 * pose_cov[2, 2]
        out[i, 0, 0] = line_cov[i, 0, 0] + (p0 * j0 + p1 * j1 + p2 * j2)
        out[i, 0, 1] = line_cov[i, 0, 1] + p2
        out[i, 1, 0] = line_cov[i, 1, 0] + p2
        out[i, 1, 1] = line_cov[i, 1, 1] + pose_cov[2, 2]
    return out


def seen_apart(a, b, cost, line_row, line_r, line_a, own_cov, gate):
    """The merge pairs (a, b, cost) less those whose two rows this scan saw as two lines
    that are not one surface (`lines_agree` on their own covariances ``own_cov``: one scan,
    one pose, so the pose's uncertainty does not widen the test); ``line_row`` the row of
    each line."""
    if a.size == 0:
        return a, b, cost
    keep = np.ones(a.size, np.bool_)
    for k in range(a.size):
        i = w = -1
        for q in range(line_row.size):
            if line_row[q] == a[k]:
                i = q
            elif line_row[q] == b[k]:
                w = q
        if i >= 0 and w >= 0 and not lines_agree(line_r, line_a, own_cov, i, w, gate):
            keep[k] = False
    return a[keep], b[keep], cost[keep]


def merge_candidates(rows, cog_a, cog_b, ids, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n, hull, gate, gap, ox, oy,
                     pose_cov):
    """(a, b, cost): the pairs of `merge_pairs` for ``rows``, then the track pairs of
    (``cog_a``, ``cog_b``) (ids, ``ids`` sorted) that one line was compatible with, both
    still in the map, when they are within ``gate`` of each other (squared Mahalanobis),
    each covariance widened by the pose covariance ``pose_cov`` of the origin (``ox``,
    ``oy``) propagated into the second's line."""
    first, second, cost = merge_pairs(rows, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n, hull, gate, gap)
    n_cog = cog_a.size
    if n_cog == 0:
        return first, second, cost
    n0 = first.size
    out_a = np.empty(n0 + n_cog, np.int64)
    out_b = np.empty(n0 + n_cog, np.int64)
    out_c = np.empty(n0 + n_cog)
    out_a[:n0], out_b[:n0], out_c[:n0] = first, second, cost
    n = n0
    last = ids.size - 1
    for k in range(n_cog):
        a = min(np.searchsorted(ids, cog_a[k]), last)
        b = min(np.searchsorted(ids, cog_b[k]), last)
        if ids[a] != cog_a[k] or ids[b] != cog_b[k] or ext_n[a] == 0 or ext_n[b] == 0:
            continue
        c, s = tc[b], ts[b]
        j0, j1, j2 = c, s, -ox * s + oy * c
        p0 = j0 * pose_cov[0, 0] + j1 * pose_cov[1, 0] + j2 * pose_cov[2, 0]
        p1 = j0 * pose_cov[0, 1] + j1 * pose_cov[1, 1] + j2 * pose_cov[2, 1]
        p2 = j0 * pose_cov[0, 2] + j1 * pose_cov[1, 2] + j2 * pose_cov[2, 2]
        s00 = tr_cov[a, 0, 0] + tr_cov[b, 0, 0] + 2.0 * (p0 * j0 + p1 * j1 + p2 * j2)
        s01 = tr_cov[a, 0, 1] + tr_cov[b, 0, 1] + 2.0 * p2
        s11 = tr_cov[a, 1, 1] + tr_cov[b, 1, 1] + 2.0 * pose_cov[2, 2]
        straight = (tr_a[a] - tr_a[b] + math.pi) % _TWO_PI - math.pi
        flipped = (tr_a[a] - tr_a[b]) % _TWO_PI - math.pi
        if abs(flipped) < abs(straight):
            dr, da, s01 = -tr_r[a] - tr_r[b], flipped, -s01
        else:
            dr, da = tr_r[a] - tr_r[b], straight
        d2 = (s11 * dr * dr - 2.0 * s01 * dr * da + s00 * da * da) / (s00 * s11 - s01 * s01)
        if d2 <= gate:
            out_a[n], out_b[n], out_c[n] = a, b, d2
            n += 1
    return out_a[:n], out_b[:n], out_c[:n]


def mapped_lines(status, tentative, r, alpha, cov, ext, ext_n, hits):
    """The rows not ``tentative`` with some extent: (rows, r, alpha, cov, hits) of those
    rows, (k, 2, 2) the world end points of their valid extent intervals and (k,) the
    position in rows each belongs to."""
    n_rows, n_segs = 0, 0
    for j in range(status.size):
        if status[j] != tentative and ext_n[j] > 0:
            n_rows += 1
            n_segs += ext_n[j]
    rows = np.empty(n_rows, np.int64)
    out_r, out_a, out_cov = np.empty(n_rows), np.empty(n_rows), np.empty((n_rows, 2, 2))
    out_hits = np.empty(n_rows, np.intp)
    segs = np.empty((n_segs, 2, 2))
    owner = np.empty(n_segs, np.intp)
    q, k = 0, 0
    for j in range(status.size):
        if status[j] == tentative or ext_n[j] == 0:
            continue
        rows[q], out_r[q], out_a[q], out_hits[q] = j, r[j], alpha[j], hits[j]
        out_cov[q] = cov[j]
        c, s = math.cos(alpha[j]), math.sin(alpha[j])
        fx, fy = r[j] * c, r[j] * s
        for e in range(ext_n[j]):
            lo, hi = ext[j, e, 0], ext[j, e, 1]
            segs[k, 0, 0], segs[k, 0, 1] = fx + lo * -s, fy + lo * c
            segs[k, 1, 0], segs[k, 1, 1] = fx + hi * -s, fy + hi * c
            owner[k] = q
            k += 1
        q += 1
    return rows, out_r, out_a, out_cov, out_hits, segs, owner


def widened(ext, width):
    """A copy of ``ext`` (T, K, 2) ``width`` intervals wide, the new ones NaN."""
    out = np.empty((ext.shape[0], width, 2))
    out[:, :ext.shape[1]] = ext
    out[:, ext.shape[1]:] = np.nan
    return out


def extend(li, rows, line_r, line_a, line_cov, segs, seg_start, tr_r, tr_a, tr_cov, ext, ext_n, hull, kalman):
    """`fuse`, ext first widened (`widened`) if a row would hold more intervals than it has
    room for (a row may take two lines of the scan); returns ext (the same array or the wider)."""
    added = np.zeros(ext_n.size, np.int64)
    for k in range(li.size):
        added[rows[k]] += seg_start[li[k] + 1] - seg_start[li[k]]
    need = 0
    for j in range(ext_n.size):
        need = max(need, ext_n[j] + added[j])
    if need > ext.shape[1]:
        ext = widened(ext, need)
    fuse(li, rows, line_r, line_a, line_cov, segs, seg_start, tr_r, tr_a, tr_cov, ext, ext_n, hull, kalman)
    return ext


def carve_map(ranges, angles, ox, oy, theta, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n, hull, status, tentative,
              sigma, sigmas, pose_var_xy, pose_var_theta, min_rays, min_piece):
    """`carve` the rows not ``tentative`` and `subtract` the cuts from their extents, in
    place (ext_n and hull too); returns ext (the same array, or a wider copy where a cut row needs
    more intervals)."""
    cut_rows, lo, hi = carve(ranges, angles, ox, oy, theta, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n, hull, status != tentative,
                             sigma, sigmas, pose_var_xy, pose_var_theta, min_rays, CARVE_BLOCK)
    if cut_rows.size == 0:
        return ext
    groups, width, k = 0, 0, 0
    while k < cut_rows.size:  # cut_rows is sorted: carve goes through the rows in order
        end = k
        while end < cut_rows.size and cut_rows[end] == cut_rows[k]:
            end += 1
        width = max(width, ext_n[cut_rows[k]] + end - k)
        groups += 1
        k = end
    out = np.full((groups, width, 2), np.nan)
    out_n = np.zeros(groups, np.intp)
    subtract(ext, ext_n, cut_rows, lo, hi, out, out_n, min_piece)
    if out_n.max() > ext.shape[1]:
        ext = widened(ext, out_n.max())
    g, k = 0, 0
    while k < cut_rows.size:
        j = cut_rows[k]
        while k < cut_rows.size and cut_rows[k] == j:
            k += 1
        ext[j] = np.nan
        ext[j, :out_n[g]] = out[g, :out_n[g]]
        ext_n[j] = out_n[g]
        hull_of(ext, ext_n, hull, j)
        g += 1
    return ext


def grow(ids, r, alpha, cov, ext, ext_n, hits, misses, status, last_seen, hull, t, born, line_r, line_a, line_cov,
         first_id, born_status, stamp):
    """The state's buffers (ids ... last_seen, hull, their first ``t`` rows the tracks) with a
    new row per line of ``born`` after row ``t``: ids from ``first_id`` on, the line's (r,
    alpha, cov), no extent (hull NaN), one hit, ``born_status``, ``stamp``. A buffer with room is written in
    place; one without is replaced by one twice as long (the new rows' room amortised: no
    copy of the whole map per scan)."""
    k = born.size
    n = t + k
    ids = _with_room(ids, t, n)
    r = _with_room(r, t, n)
    alpha = _with_room(alpha, t, n)
    if cov.shape[0] < n:
        cov2 = np.empty((2 * n, 2, 2))
        cov2[:t] = cov[:t]
        cov = cov2
    if ext.shape[0] < n:
        ext2 = np.empty((2 * n, ext.shape[1], 2))
        ext2[:t] = ext[:t]
        ext = ext2
    ext_n = _with_room(ext_n, t, n)
    hits = _with_room(hits, t, n)
    misses = _with_room(misses, t, n)
    status = _with_room(status, t, n)
    last_seen = _with_room(last_seen, t, n)
    if hull.shape[0] < n:
        hull2 = np.empty((2 * n, 2))
        hull2[:t] = hull[:t]
        hull = hull2
    ext[t:n] = np.nan
    hull[t:n] = np.nan
    for q in range(k):
        i = born[q]
        ids[t + q], r[t + q], alpha[t + q], cov[t + q] = first_id + q, line_r[i], line_a[i], line_cov[i]
        ext_n[t + q], hits[t + q], misses[t + q], status[t + q], last_seen[t + q] = 0, 1, 0, born_status, stamp
    return ids, r, alpha, cov, ext, ext_n, hits, misses, status, last_seen, hull


def _with_room(a, t, n):
    """``a`` (a 1-d buffer whose first ``t`` entries count) if it holds ``n`` entries, else a
    buffer ``2 n`` long holding those ``t`` (the room amortised)."""
    if a.shape[0] >= n:
        return a
    out = np.empty(2 * n, a.dtype)
    out[:t] = a[:t]
    return out


def compact(ids, r, alpha, cov, ext, ext_n, hits, misses, status, last_seen, hull, t):
    """In place in the state's buffers (ids ... last_seen, hull, their first ``t`` rows the
    tracks): the rows with no extent (ext_n 0) out, the others moved up in order; returns
    the rows left. (ext keeps its width: trimming it to the widest row changes which merges
    of three rows in one scan fit, `merge_rows`.)"""
    w = 0
    for j in range(t):
        if ext_n[j] == 0:
            continue
        if w != j:
            ids[w], r[w], alpha[w], ext_n[w] = ids[j], r[j], alpha[j], ext_n[j]
            hits[w], misses[w], status[w], last_seen[w] = hits[j], misses[j], status[j], last_seen[j]
            hull[w, 0], hull[w, 1] = hull[j, 0], hull[j, 1]
            # element by element: a row assigned as a slice of its own array is copied
            # through a temporary first (numba cannot tell the two rows apart)
            cov[w, 0, 0], cov[w, 0, 1], cov[w, 1, 0], cov[w, 1, 1] = cov[j, 0, 0], cov[j, 0, 1], cov[j, 1, 0], cov[j, 1, 1]
            for e in range(ext.shape[1]):
                ext[w, e, 0], ext[w, e, 1] = ext[j, e, 0], ext[j, e, 1]
        w += 1
    return w


def compact_trig(cached, tc, ts, ext_n, t):
    """The `trig` cache of the first ``t`` rows, compacted as `compact` will compact them
    (ext_n before it; the rows `trig` never reached get NaN, computed when next used): in
    place (the first rows of the same arrays; the cache is the writer's own) where it holds
    all ``t`` rows."""
    w = 0
    if cached.size >= t:
        for j in range(t):
            if ext_n[j] == 0:
                continue
            if w != j:
                cached[w], tc[w], ts[w] = cached[j], tc[j], ts[j]
            w += 1
        return cached[:w], tc[:w], ts[:w]
    for j in range(t):
        if ext_n[j] > 0:
            w += 1
    c2, tc2, ts2 = np.empty(w), np.empty(w), np.empty(w)
    w = 0
    for j in range(t):
        if ext_n[j] == 0:
            continue
        if j < cached.size:
            c2[w], tc2[w], ts2[w] = cached[j], tc[j], ts[j]
        else:
            c2[w] = np.nan
        w += 1
    return c2, tc2, ts2


def copied(ids, r, alpha, cov, ext, ext_n, hits, misses, status, last_seen, hull):
    """Copies of the state's arrays (ids ... last_seen, hull)."""
    return (ids.copy(), r.copy(), alpha.copy(), cov.copy(), ext.copy(), ext_n.copy(), hits.copy(), misses.copy(),
            status.copy(), last_seen.copy(), hull.copy())


def update_map(buffers, trig_buffers, t, line_r, line_a, line_cov, segs, segment_line, stamp, next_id,
               ox, oy, theta, pose_cov, add_pose, ranges, angles, carve_rays, params):
    """One scan's update of the map, `mapping.linemap.LineMap.update`'s steps in one call, in
    place in the state's buffers.

    buffers: the state's buffers (ids ... last_seen, hull) whose first ``t`` rows are the
    tracks, with room for ``t`` plus one row per line (the caller's: `room`); updated in
    place (`grow`, `compact`), ext replaced where it widens. trig_buffers: (cached, tc, ts),
    the cos/sin cache of the rows (`trig`: the alpha each was computed for, its cos, its
    sin; the writer's own, never published), as long as ``buffers``; updated in place.
    The scan's lines: r, alpha, cov (their world covariance, plus the pose term
    (`add_pose_term`) of ``pose_cov`` at (``ox``, ``oy``) if ``add_pose``) and their
    segments (segs, (k, 2, 2), of the lines ``segment_line``, (k,) sorted). params: float64
    (var_offset m^2, var_rotation rad^2, gate, gap m, hits_needed, misses_max, born_status,
    sigma m, sigmas, min_rays, min_piece m, tentative, confirmed, dormant)
    (`mapping.linemap.LineMap`'s, made once). In order: `predict`; `associate`; the pairs
    fused (`extend`); `bookkeep`; the tentative rows at their last miss out; a row per
    unmatched line, ids from ``next_id`` (`grow`, `extend`); the rows seen or born merged
    (`merge_candidates`, `merge_rows`); with ``carve_rays``, the scan's ``ranges``/``angles``
    from (``ox``, ``oy``, ``theta``) carve the free space (`carve_map`); the rows left with
    no extent out (`compact`). Returns (track id per line, the next free id, the number of
    tracks now, the ext buffer: ``buffers``' own unless it widened)."""
    var_offset, var_rotation, gate, gap = params[0], params[1], params[2], params[3]
    hits_needed, misses_max, born_status = int(params[4]), int(params[5]), int(params[6])
    sigma, sigmas, min_rays, min_piece = params[7], params[8], int(params[9]), params[10]
    tentative, confirmed, dormant = int(params[11]), int(params[12]), int(params[13])
    b_ids, b_r, b_alpha, b_cov, b_ext, b_ext_n, b_hits, b_misses, b_status, b_last_seen, b_hull = buffers
    trig_cached, trig_cos, trig_sin = trig_buffers
    cached, tc, ts = trig_cached[:t], trig_cos[:t], trig_sin[:t]
    ids, r, alpha, cov, ext, ext_n = b_ids[:t], b_r[:t], b_alpha[:t], b_cov[:t], b_ext[:t], b_ext_n[:t]
    hull = b_hull[:t]
    hits, misses, status, last_seen = b_hits[:t], b_misses[:t], b_status[:t], b_last_seen[:t]
    n = line_r.size
    # cos, sin of alpha kept across scans, computed again only for the rows whose alpha changed (`trig`)
    seg_start = np.searchsorted(segment_line, np.arange(n + 1))
    own_cov = line_cov
    if add_pose and n > 0:
        line_cov = add_pose_term(line_cov, line_a, ox, oy, pose_cov)
    if t > 0:
        predict(status, hull, ext_n, cov, var_offset, var_rotation, dormant)
    if n > 0 and t > 0:
        cached, tc, ts = trig(alpha, cached, tc, ts)
        pl, pr, ca, cb = associate(line_r, line_a, line_cov, own_cov, segs, seg_start, r, alpha, tc, ts, cov, ext,
                                   ext_n, hull, gate, gap)
    else:
        pl, pr = np.zeros(0, np.int64), np.zeros(0, np.int64)
        ca, cb = np.zeros(0, np.int64), np.zeros(0, np.int64)
    cog_a, cog_b = ids[ca], ids[cb]
    if pl.size > 0:
        ext = extend(pl, pr, line_r, line_a, line_cov, segs, seg_start, r, alpha, cov, ext, ext_n, hull, True)
        if ext.shape[1] != b_ext.shape[1]:  # widened: a new array, t rows
            b_ext = ext
    seen, drop = bookkeep(pr, status, hits, misses, last_seen, stamp, hits_needed, misses_max,
                          tentative, confirmed, dormant)
    line_row = np.full(n, -1, np.int64)
    line_row[pl] = pr
    # Rows leave the map with ext_n = 0 (a tentative track's last miss, a merge, carving),
    # compacted once at the end: row indices stay valid until then.
    for j in range(t):
        if drop[j]:
            ext_n[j] = 0
    born = np.flatnonzero(line_row < 0)
    touched = np.flatnonzero(seen)
    if born.size > 0:
        b_ids, b_r, b_alpha, b_cov, b_ext, b_ext_n, b_hits, b_misses, b_status, b_last_seen, b_hull = grow(
            b_ids, b_r, b_alpha, b_cov, b_ext, b_ext_n, b_hits, b_misses, b_status, b_last_seen, b_hull, t, born,
            line_r, line_a, line_cov, next_id, born_status, stamp)
        next_id += born.size
        rows = np.arange(t, t + born.size)
        t += born.size
        ids, r, alpha, cov, ext, ext_n = b_ids[:t], b_r[:t], b_alpha[:t], b_cov[:t], b_ext[:t], b_ext_n[:t]
        hits, misses, status, last_seen = b_hits[:t], b_misses[:t], b_status[:t], b_last_seen[:t]
        hull = b_hull[:t]
        ext = extend(born, rows, line_r, line_a, line_cov, segs, seg_start, r, alpha, cov, ext, ext_n, hull, False)
        if ext.shape[1] != b_ext.shape[1]:
            b_ext = ext
        line_row[born] = rows
        touched = np.concatenate((touched, rows))
    if touched.size > 0:
        cached, tc, ts = trig(alpha, trig_cached[:t], trig_cos[:t], trig_sin[:t])
        a, b, cost = merge_candidates(touched, cog_a, cog_b, ids, r, alpha, tc, ts, cov, ext, ext_n, hull, gate, gap,
                                      ox, oy, pose_cov)
        a, b, cost = seen_apart(a, b, cost, line_row, line_r, line_a, own_cov, gate)
        if a.size > 0:
            need = 0
            for k in range(a.size):
                need = max(need, ext_n[a[k]] + ext_n[b[k]])
            if need > ext.shape[1]:
                ext = widened(ext, need)
                b_ext = ext
            into = merge_rows(a, b, cost, ids, r, alpha, cov, ext, ext_n, hull, hits, misses, last_seen, status,
                              hits_needed, tentative, confirmed)
            for i in range(n):  # chains: a -> b -> c
                while into[line_row[i]] >= 0:
                    line_row[i] = into[line_row[i]]
            for j in range(into.size):
                if into[j] >= 0:
                    ext_n[j] = 0
    track = np.empty(n, np.intp)
    for i in range(n):
        track[i] = ids[line_row[i]]
    if carve_rays and ids.size > 0:
        cached, tc, ts = trig(alpha, trig_cached[:t], trig_cos[:t], trig_sin[:t])
        ext = carve_map(ranges, angles, ox, oy, theta, r, alpha, tc, ts, cov, ext, ext_n, hull, status, tentative,
                        sigma, sigmas, 0.5 * (pose_cov[0, 0] + pose_cov[1, 1]), pose_cov[2, 2], min_rays,
                        min_piece)
        if ext.shape[1] != b_ext.shape[1]:
            b_ext = ext
    compact_trig(trig_cached, trig_cos, trig_sin, b_ext_n, t)
    t = compact(b_ids, b_r, b_alpha, b_cov, b_ext, b_ext_n, b_hits, b_misses, b_status, b_last_seen, b_hull, t)
    return track, next_id, t, b_ext
