"""`mapping.scanmatch`'s numpy functions (``dense_scan``'s preparation, ``_refine``) in
loops, compiled by numba (``cache=True``): the numpy path's per-call overhead is most of its
cost on a few hundred beams. tests/test_scanmatch.py pins that both give the same motion."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mapping._registration_numba import _inverse3, _solve3, _wrap
from mapping._registration_numba import (
    posterior as finish,  # (covariance, weakest) of the fit and its prior
)

__all__ = ["beam_grid", "dense_refined", "dense_scan", "finish", "inverse3", "refine", "refine_finished"]

#: A normal distribution's standard deviation over its median absolute deviation.
_MAD_TO_SIGMA = 1.4826
#: Gauss-Newton stops once a step moves less than this: (|dx| + |dy| m, |dtheta| rad).
_STEP_DONE = (5e-3, 5e-4)

#: rad; a reading's bearing is its last one plus the first-order turn (tan ~ angle: off by
#: turn^3 / 3, 3e-7 rad here) up to this turn between iterations, atan2 beyond.
_FIRST_ORDER_TURN = 0.01

#: The inverse of a 3x3 matrix (the prior's information).
inverse3 = _inverse3


@njit(cache=True)
def beam_grid(angles, step):
    """(cos, sin) of the beams' ``angles`` (rad) and their largest deviation (rad) from the
    even ``step``: what `dense_scan` needs of the angles, the same every scan of a sensor."""
    n = angles.shape[0]
    deviation = 0.0
    for i in range(n - 1):
        d = abs(angles[i + 1] - angles[i] - step)
        deviation = math.inf if d != d else max(deviation, d)
    cos_a, sin_a = np.empty(n), np.empty(n)
    for i in range(n):
        cos_a[i], sin_a[i] = math.cos(angles[i]), math.sin(angles[i])
    return cos_a, sin_a, deviation


@njit(cache=True)
def dense_scan(ranges, cos_a, sin_a, min_range, max_range, neighbour_gap, window):
    """(3, n, 2): the points, centres and normals (NaN where none) of ``ranges`` along the
    beams of `beam_grid`'s ``cos_a``, ``sin_a``: see `mapping.scanmatch.dense_scan`."""
    n = ranges.shape[0]
    # one block (one allocation, one array handed back): points, centres, normals
    block = np.full((3, n, 2), np.nan)
    points, centres, normals = block[0], block[1], block[2]
    for i in range(n):
        r = ranges[i]
        if r >= min_range and r < max_range:
            points[i, 0] = r * cos_a[i]
            points[i, 1] = r * sin_a[i]
    joined = np.zeros(max(n - 1, 0), dtype=np.bool_)
    # the squared distance decides where it is clearly on one side of the gap's square (its
    # rounding is ~1e-16 relative); hypot, as before, where it is within 1e-9 of it
    below, above = neighbour_gap * neighbour_gap * (1.0 - 1e-9), neighbour_gap * neighbour_gap * (1.0 + 1e-9)
    for i in range(n - 1):
        dx, dy = points[i + 1, 0] - points[i, 0], points[i + 1, 1] - points[i, 1]
        d2 = dx * dx + dy * dy
        if d2 < below:
            joined[i] = True
        elif not d2 > above:  # near the gap, or NaN (a missing return: hypot gives NaN, not joined)
            joined[i] = math.hypot(dx, dy) <= neighbour_gap
    size = 2 * window + 1
    for i in range(window, n - window):
        ok = True
        for j in range(i - window, i + window):
            if not joined[j]:
                ok = False
                break
        if not ok:
            continue
        cx = cy = 0.0
        for j in range(i - window, i + window + 1):
            cx += points[j, 0]
            cy += points[j, 1]
        cx /= size
        cy /= size
        sxx = syy = sxy = 0.0
        for j in range(i - window, i + window + 1):
            dx, dy = points[j, 0] - cx, points[j, 1] - cy
            sxx += dx * dx
            syy += dy * dy
            sxy += dx * dy
        # the scatter's strongest axis at half the angle of (sxx - syy, 2 sxy), by half-angle
        # formulas (no trig): the normal is (-sin, cos) of it
        a, b = sxx - syy, 2.0 * sxy
        rho = math.sqrt(a * a + b * b)  # not hypot (~13 ns each): a scatter of metres has no over- or underflow
        cos_full = a / rho if rho > 0 else 1.0
        half_cos = math.sqrt(max(0.0, 0.5 * (1.0 + cos_full)))
        half_sin = math.sqrt(max(0.0, 0.5 * (1.0 - cos_full)))
        if b < 0:
            half_sin = -half_sin
        centres[i, 0], centres[i, 1] = cx, cy
        normals[i, 0], normals[i, 1] = -half_sin, half_cos
    return block


@njit(cache=True)
def _median(values, n):
    """The median of ``values[:n]`` (n >= 1, no NaN), the value np.median gives (the middle
    one, or the mean of the two middle ones as (a + b) / 2); reorders ``values[:n]`` in place
    (a selection, Wirth's: no copy, no sort)."""
    half = n >> 1
    lo, hi = 0, n - 1
    while lo < hi:
        pivot = values[half]
        i, j = lo, hi
        while i <= j:
            while values[i] < pivot:
                i += 1
            while pivot < values[j]:
                j -= 1
            if i <= j:
                values[i], values[j] = values[j], values[i]
                i += 1
                j -= 1
        if j < half:
            lo = i
        if half < i:
            hi = j
    upper = values[half]
    if n & 1:
        return upper
    lower = values[0]  # the largest of those below the middle: the (half - 1)-th smallest
    for i in range(1, half):
        lower = max(lower, values[i])
    return (lower + upper) / 2


@njit(cache=True)
def _weighted_sums(res, jac, matched, sigma, share, inv_c2, grad, info):
    """Into ``grad`` (3,) and ``info`` (3, 3): the sums over the first ``matched`` readings of
    w J^T e and w J^T J, w = share / (sigma^2 (1 + e^2 inv_c2)) the Cauchy weight of the
    residual e (``res``) with its Jacobian row J (``jac``)."""
    sigma2 = sigma * sigma
    # the sums in locals (registers: an array's element is stored and reloaded on every +=);
    # each term w * J[a] * (e or J[b]) and each sum over j in order, as one loop over (a, b)
    g0 = g1 = g2 = 0.0
    i00 = i01 = i02 = i11 = i12 = i22 = 0.0
    for j in range(matched):
        e = res[j]
        w = share / (sigma2 * (1.0 + e * e * inv_c2))
        j0, j1, j2 = jac[j, 0], jac[j, 1], jac[j, 2]
        w0, w1, w2 = w * j0, w * j1, w * j2
        g0 += w0 * e
        g1 += w1 * e
        g2 += w2 * e
        i00 += w0 * j0
        i01 += w0 * j1
        i02 += w0 * j2
        i11 += w1 * j1
        i12 += w1 * j2
        i22 += w2 * j2
    grad[0], grad[1], grad[2] = g0, g1, g2
    info[0, 0], info[0, 1], info[0, 2] = i00, i01, i02
    info[1, 0], info[1, 1], info[1, 2] = i01, i11, i12
    info[2, 0], info[2, 1], info[2, 2] = i02, i12, i22


@njit(cache=True)
def refine(ref_centres, ref_normals, first_angle, step, points, prior, prior_info, sigma_floor, share, inv_c2, max_d2,
           iterations, min_points):
    """(pose (3,), the readings' information (3,3), readings associated): see
    `mapping.scanmatch._refine`."""
    n_ref = ref_centres.shape[0]
    m = points.shape[0]
    pose = prior.copy()
    info = np.zeros((3, 3))
    grad = np.zeros(3)
    total = np.empty((3, 3))
    rhs = np.empty(3)
    res = np.empty(m)
    spread = np.empty(m)  # |res|, reordered by the median's selection
    jac = np.empty((m, 3))
    bearing = np.empty(m)
    last = np.empty((m, 2))
    matched = 0
    for it in range(iterations):
        c, s = math.cos(pose[2]), math.sin(pose[2])
        matched = 0
        for j in range(m):
            px, py = points[j, 0], points[j, 1]
            if px != px:
                continue
            rx, ry = c * px - s * py, s * px + c * py
            qx, qy = rx + pose[0], ry + pose[1]
            if it == 0:
                bearing[j] = math.atan2(qy, qx)
            else:  # the turn from the last iteration's point, first order (`_FIRST_ORDER_TURN`)
                lx, ly = last[j, 0], last[j, 1]
                along = lx * qx + ly * qy
                turn = (lx * qy - ly * qx) / along if along > 0 else math.inf
                if abs(turn) <= _FIRST_ORDER_TURN:
                    bearing[j] += turn
                else:
                    bearing[j] = math.atan2(qy, qx)
            last[j, 0], last[j, 1] = qx, qy
            k = int(math.floor((bearing[j] - first_angle) / step + 0.5))
            if k < 0 or k >= n_ref:
                continue
            nx, ny = ref_normals[k, 0], ref_normals[k, 1]
            dx, dy = qx - ref_centres[k, 0], qy - ref_centres[k, 1]
            if not (dx * dx + dy * dy <= max_d2) or nx != nx:
                continue
            e = nx * dx + ny * dy
            res[matched] = e
            spread[matched] = abs(e)
            jac[matched, 0], jac[matched, 1], jac[matched, 2] = nx, ny, ny * rx - nx * ry
            matched += 1
        if matched < min_points:
            return prior.copy(), np.zeros((3, 3)), matched
        sigma = max(sigma_floor, _MAD_TO_SIGMA * _median(spread, matched))
        _weighted_sums(res, jac, matched, sigma, share, inv_c2, grad, info)
        o0, o1 = pose[0] - prior[0], pose[1] - prior[1]
        o2 = _wrap(pose[2] - prior[2])
        for i in range(3):
            rhs[i] = -(grad[i] + prior_info[i, 0] * o0 + prior_info[i, 1] * o1 + prior_info[i, 2] * o2)
            for k in range(3):
                total[i, k] = info[i, k] + prior_info[i, k]
        delta = _solve3(total, rhs)
        pose[0] += delta[0]
        pose[1] += delta[1]
        pose[2] = _wrap(pose[2] + delta[2])
        if abs(delta[0]) + abs(delta[1]) < _STEP_DONE[0] and abs(delta[2]) < _STEP_DONE[1]:
            break
    return pose, info, matched


@njit(cache=True)
def refine_finished(ref_centres, ref_normals, first_angle, step, points, prior, prior_cov, sigma_floor, share, inv_c2,
                    max_d2, iterations, min_points, lever):
    """`refine` from the prior's covariance, and `finish` where enough readings matched, in
    one call: (pose (3,), posterior covariance (3,3; zeros when too few matched), the
    readings' weakest information, readings associated, the scan's returns)."""
    prior_info = _inverse3(prior_cov)
    pose, info, matched = refine(ref_centres, ref_normals, first_angle, step, points, prior, prior_info, sigma_floor,
                                 share, inv_c2, max_d2, iterations, min_points)
    returns = 0
    for j in range(points.shape[0]):
        if points[j, 0] == points[j, 0]:
            returns += 1
    if matched < min_points:
        return pose, np.zeros((3, 3)), 0.0, matched, returns
    cov, weakest = finish(info, prior_info, lever)
    return pose, cov, weakest, matched, returns


@njit(cache=True)
def dense_refined(ranges, cos_a, sin_a, min_range, max_range, neighbour_gap, window, ref_centres, ref_normals,
                  first_angle, step, prior, prior_cov, sigma_floor, share, inv_c2, max_d2, iterations, min_points,
                  lever):
    """`dense_scan` of the scan and `refine_finished` of its points against the earlier scan's
    pieces of surface, in one call: (the scan's (3, n, 2) block, then `refine_finished`'s five)."""
    block = dense_scan(ranges, cos_a, sin_a, min_range, max_range, neighbour_gap, window)
    pose, cov, weakest, matched, returns = refine_finished(ref_centres, ref_normals, first_angle, step, block[0],
                                                           prior, prior_cov, sigma_floor, share, inv_c2, max_d2,
                                                           iterations, min_points, lever)
    return block, pose, cov, weakest, matched, returns
