"""`mapping.lineset`'s loops, plain Python over numpy arrays: compiled by numba in
`mapping._lineset_numba` (``cache=True``), run as they are where numba is missing."""

from __future__ import annotations

import math

import numpy as np

_TWO_PI = 2.0 * math.pi


def scan_points(ranges, cos_a, sin_a, idx, counts):
    """(m, 2) the readings ``idx`` (m,) of the scan as points (metres: x = r cos angle, y =
    r sin angle, from the beams' ``cos_a``, ``sin_a``), and (m,) the line each belongs to
    (``counts[i]`` readings for line i, in order). An index outside the scan raises IndexError."""
    n_beams = min(ranges.size, cos_a.size)
    for k in range(idx.size):
        if idx[k] < 0 or idx[k] >= n_beams:
            raise IndexError("a line's reading index is outside the scan (ranges/angles)")
    points = np.empty((idx.size, 2))
    owner = np.empty(idx.size, np.intp)
    k = 0
    for i in range(counts.size):
        for _ in range(counts[i]):
            rng = ranges[idx[k]]
            points[k, 0], points[k, 1] = rng * cos_a[idx[k]], rng * sin_a[idx[k]]
            owner[k] = i
            k += 1
    return points, owner


def transform(r, alpha, cov, segments, points, x, y, theta):
    """Lines (r m, alpha rad, cov (n, 2, 2) of (r, alpha)), segments (k, 2, 2) and points
    (m, 2) moved into the frame where theirs has the pose (x m, y m, theta rad): a point p
    becomes R(theta) p + (x, y); the covariance propagated with J = [[1, d r'/d alpha], [0,
    1]], d r'/d alpha = -x sin alpha' + y cos alpha' (the pose exact); a line whose r turns
    negative written with the opposite normal (J's first row negated). Returns (r, alpha
    wrapped into (-pi, pi], cov, segments, points)."""
    n = r.size
    r2, a2, cov2 = np.empty(n), np.empty(n), np.empty((n, 2, 2))
    for i in range(n):
        a = alpha[i] + theta
        ca, sa = math.cos(a), math.sin(a)
        rr = r[i] + x * ca + y * sa
        j = -x * sa + y * ca
        sign = 1.0
        if rr < 0:
            rr, a, sign = -rr, a + math.pi, -1.0
        r2[i] = rr
        a2[i] = math.pi - (math.pi - a) % _TWO_PI
        c00, c01, c10, c11 = cov[i, 0, 0], cov[i, 0, 1], cov[i, 1, 0], cov[i, 1, 1]
        # (J C)[0] = sign (c00 + j c10, c01 + j c11); (J C)[1] = (c10, c11)
        m00, m01 = sign * (c00 + j * c10), sign * (c01 + j * c11)
        cov2[i, 0, 0] = m00 * sign + m01 * (sign * j)
        cov2[i, 0, 1] = m01
        cov2[i, 1, 0] = c10 * sign + c11 * (sign * j)
        cov2[i, 1, 1] = c11
    c, s = math.cos(theta), math.sin(theta)
    segs2 = np.empty_like(segments)
    for k in range(segments.shape[0]):
        for e in range(2):
            px, py = segments[k, e, 0], segments[k, e, 1]
            segs2[k, e, 0], segs2[k, e, 1] = px * c + py * -s + x, px * s + py * c + y
    points2 = np.empty_like(points)
    for k in range(points.shape[0]):
        px, py = points[k, 0], points[k, 1]
        points2[k, 0], points2[k, 1] = px * c + py * -s + x, px * s + py * c + y
    return r2, a2, cov2, segs2, points2
