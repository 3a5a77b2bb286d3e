"""The registration compiled (numba): the same preparation, Gauss-Newton refinement and
global search as `mapping.registration`'s numpy functions (``_prepare_scan``,
``_prepare_reference``, ``_refine``, ``_hypotheses``, ``_score``), in loops, for a 75 Hz
stream where the numpy path's per-call overhead dominates (tens of microseconds instead of
about a millisecond).

numba keeps the machine code in its on-disk cache (``cache=True``); the first call compiles
(seconds) or loads it. tests/test_registration.py pins that both paths give the same motion.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["fast_path", "finish", "global_candidates", "hypotheses", "posterior", "register_lines", "score",
           "prepare_reference", "prepare_scan", "refine"]


@njit(cache=True)
def _wrap(a):
    return math.pi - (math.pi - a) % (2.0 * math.pi)


@njit(cache=True)
def prepare_scan(alpha, r, segments, segment_line, points, point_line, n_points, sigma_floor):
    """(ends (n,2,2), length (n,), count (n,), m1 (n,2), m2 (n,2,2), sigma2): see
    `mapping.registration._prepare_scan`."""
    n = alpha.shape[0]
    lo = np.full(n, np.inf)
    hi = np.full(n, -np.inf)
    length = np.zeros(n)
    for k in range(segments.shape[0]):
        i = segment_line[k]
        dx, dy = -math.sin(alpha[i]), math.cos(alpha[i])
        for e in range(2):
            u = segments[k, e, 0] * dx + segments[k, e, 1] * dy
            lo[i] = min(lo[i], u)
            hi[i] = max(hi[i], u)
        length[i] += math.hypot(segments[k, 1, 0] - segments[k, 0, 0], segments[k, 1, 1] - segments[k, 0, 1])
    ends = np.zeros((n, 2, 2))
    for i in range(n):
        ca, sa = math.cos(alpha[i]), math.sin(alpha[i])
        a = lo[i] if np.isfinite(lo[i]) else 0.0
        b = hi[i] if np.isfinite(hi[i]) else 0.0
        ends[i, 0, 0], ends[i, 0, 1] = r[i] * ca - a * sa, r[i] * sa + a * ca
        ends[i, 1, 0], ends[i, 1, 1] = r[i] * ca - b * sa, r[i] * sa + b * ca
        length[i] = max(length[i], 1e-3)
    count = np.zeros(n)
    m1 = np.zeros((n, 2))
    m2 = np.zeros((n, 2, 2))
    floor2 = sigma_floor * sigma_floor
    if points.shape[0] > 0:
        for k in range(points.shape[0]):
            i = point_line[k]
            x, y = points[k, 0], points[k, 1]
            count[i] += 1.0
            m1[i, 0] += x
            m1[i, 1] += y
            m2[i, 0, 0] += x * x
            m2[i, 0, 1] += x * y
            m2[i, 1, 1] += y * y
        across, dof = 0.0, 0.0
        for i in range(n):
            m2[i, 1, 0] = m2[i, 0, 1]
            if count[i] <= 0:
                continue
            mx, my = m1[i, 0] / count[i], m1[i, 1] / count[i]
            ca, sa = math.cos(alpha[i]), math.sin(alpha[i])
            sxx = m2[i, 0, 0] - count[i] * mx * mx
            sxy = m2[i, 0, 1] - count[i] * mx * my
            syy = m2[i, 1, 1] - count[i] * my * my
            across += max(ca * ca * sxx + 2 * ca * sa * sxy + sa * sa * syy, 0.0)
            dof += max(count[i] - 2.0, 0.0)
        sigma2 = across / dof if dof > 0 else floor2
    else:
        for i in range(n):
            c = max(float(n_points[i]), 2.0)
            count[i] = c
            mx, my = 0.5 * (ends[i, 0, 0] + ends[i, 1, 0]), 0.5 * (ends[i, 0, 1] + ends[i, 1, 1])
            dx, dy = ends[i, 1, 0] - ends[i, 0, 0], ends[i, 1, 1] - ends[i, 0, 1]
            m1[i, 0], m1[i, 1] = c * mx, c * my
            m2[i, 0, 0] = c * (mx * mx + dx * dx / 12.0)
            m2[i, 0, 1] = c * (mx * my + dx * dy / 12.0)
            m2[i, 1, 0] = m2[i, 0, 1]
            m2[i, 1, 1] = c * (my * my + dy * dy / 12.0)
        sigma2 = floor2
    return ends, length, count, m1, m2, max(sigma2, floor2)


@njit(cache=True)
def prepare_reference(alpha, r, covariance, segments, segment_line, px, py, ptheta):
    """(alpha, r, normal, lo, hi, var_r, length) in the prior's frame: see
    `mapping.registration._prepare_reference`."""
    m = alpha.shape[0]
    c, s = math.cos(ptheta), math.sin(ptheta)
    la = np.empty(m)
    lr = np.empty(m)
    normal = np.empty((m, 2))
    var_r = np.empty(m)
    for j in range(m):
        ca, sa = math.cos(alpha[j]), math.sin(alpha[j])
        la[j] = _wrap(alpha[j] - ptheta)
        lr[j] = r[j] - (px * ca + py * sa)
        lever = px * sa - py * ca
        v = covariance[j, 0, 0] + 2 * lever * covariance[j, 0, 1] + lever * lever * covariance[j, 1, 1]
        var_r[j] = max(v, 0.0)
        normal[j, 0], normal[j, 1] = math.cos(la[j]), math.sin(la[j])
    lo = np.full(m, np.inf)
    hi = np.full(m, -np.inf)
    for k in range(segments.shape[0]):
        j = segment_line[k]
        dx, dy = -normal[j, 1], normal[j, 0]
        for e in range(2):
            gx, gy = segments[k, e, 0] - px, segments[k, e, 1] - py
            lx, ly = c * gx + s * gy, -s * gx + c * gy
            u = lx * dx + ly * dy
            lo[j] = min(lo[j], u)
            hi[j] = max(hi[j], u)
    length = np.empty(m)
    for j in range(m):
        if not np.isfinite(lo[j]):
            lo[j], hi[j], length[j] = -np.inf, np.inf, 1.0
        else:
            length[j] = max(hi[j] - lo[j], 1e-3)
    return la, lr, normal, lo, hi, var_r, length


@njit(cache=True)
def _solve3(a, b):
    """x with a x = b, a 3x3 symmetric positive definite (Cholesky; numba's np.linalg needs scipy)."""
    l00 = math.sqrt(a[0, 0])
    l10 = a[1, 0] / l00
    l20 = a[2, 0] / l00
    l11 = math.sqrt(a[1, 1] - l10 * l10)
    l21 = (a[2, 1] - l20 * l10) / l11
    l22 = math.sqrt(a[2, 2] - l20 * l20 - l21 * l21)
    y0 = b[0] / l00
    y1 = (b[1] - l10 * y0) / l11
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22
    x = np.empty(3)
    x[2] = y2 / l22
    x[1] = (y1 - l21 * x[2]) / l11
    x[0] = (y0 - l10 * x[1] - l20 * x[2]) / l00
    return x


@njit(cache=True)
def _placed(s_alpha, s_r, ends, i, x, y, th, c, s):
    """Scan line i placed at the pose (x m, y m, th rad; c, s = cos, sin th): (alpha rad,
    r m, the segment's ends' x0, y0, x1, y1 m, cos and sin of alpha) in the reference frame."""
    a = s_alpha[i] + th
    ca, sa = math.cos(a), math.sin(a)
    rr = s_r[i] + x * ca + y * sa
    e0x = c * ends[i, 0, 0] - s * ends[i, 0, 1] + x
    e0y = s * ends[i, 0, 0] + c * ends[i, 0, 1] + y
    e1x = c * ends[i, 1, 0] - s * ends[i, 1, 1] + x
    e1y = s * ends[i, 1, 0] + c * ends[i, 1, 1] + y
    return a, rr, e0x, e0y, e1x, e1y, ca, sa


@njit(cache=True)
def _sine_gate(gate):
    """A bound on |sin| of the alpha difference (mod pi) of two lines within ``gate`` (rad)
    of each other: a pair whose |sin(a - a_ref)| exceeds it fails the gate for sure, so the
    exact test (two `_wrap`, each a float modulo) is skipped for it. The margin, 1e-9, is far
    above the rounding of the sines and of `_wrap` (~1e-15): the pairs the bound lets through
    are the exact test's and more, never fewer. 2 (nothing skipped) for a gate near pi/2."""
    return math.sin(gate) + 1e-9 if gate < 1.5 else 2.0


@njit(cache=True)
def _far_apart(ca, sa, normal, j, sine_gate):
    """Whether the line with normal (ca, sa) lies beyond ``sine_gate`` (see `_sine_gate`) of
    reference line j's normal, mod pi: |sin(a - a_j)| = |sa cos a_j - ca sin a_j|."""
    return abs(sa * normal[j, 0] - ca * normal[j, 1]) > sine_gate


@njit(cache=True)
def _facing(a, rr, ref_alpha):
    """(alpha difference rad, r m) of a line (a, rr) written as (rr, a) or (-rr, a + pi),
    whichever faces the reference line's alpha ``ref_alpha``."""
    da = _wrap(a - ref_alpha)
    rs = rr
    if abs(da) > math.pi / 2:
        da = _wrap(da - math.pi)
        rs = -rr
    return da, rs


@njit(cache=True)
def _overlaps(e0x, e0y, e1x, e1y, normal, lo, hi, j, margin):
    """Whether the segment (e0x, e0y)-(e1x, e1y) (m), projected along reference line j,
    overlaps its extent [lo[j], hi[j]] widened by ``margin`` (m)."""
    dx, dy = -normal[j, 1], normal[j, 0]
    u0 = e0x * dx + e0y * dy
    u1 = e1x * dx + e1y * dy
    return not (max(u0, u1) < lo[j] - margin or min(u0, u1) > hi[j] + margin)


@njit(cache=True)
def _match(s_alpha, s_r, ends, r_alpha, r_r, normal, lo, hi, x, y, th, ga, gr, margin, out):
    n, m = s_alpha.shape[0], r_alpha.shape[0]
    c, s = math.cos(th), math.sin(th)
    found = 0
    sine_gate = _sine_gate(ga)
    for i in range(n):
        a, rr, e0x, e0y, e1x, e1y, ca, sa = _placed(s_alpha, s_r, ends, i, x, y, th, c, s)
        best, bj = np.inf, -1
        for j in range(m):
            if _far_apart(ca, sa, normal, j, sine_gate):
                continue
            da, rs = _facing(a, rr, r_alpha[j])
            dr = rs - r_r[j]
            if abs(da) > ga or abs(dr) > gr:
                continue
            if not _overlaps(e0x, e0y, e1x, e1y, normal, lo, hi, j, margin):
                continue
            cost = (da / ga) ** 2 + (dr / gr) ** 2
            if cost < best:
                best, bj = cost, j
        out[i] = bj
        if bj >= 0:
            found += 1
    return found


@njit(cache=True)
def _normal_equations(count, m1, m2, sigma2, r_r, normal, var_r, x, y, th, match, robust_scale, info, grad, rms):
    """Fills info (3x3), grad (3,) and rms (n,) (-1 where unmatched) at the pose."""
    c, s = math.cos(th), math.sin(th)
    sigma = math.sqrt(sigma2)
    for a in range(3):
        grad[a] = 0.0
        for b in range(3):
            info[a, b] = 0.0
    for i in range(match.shape[0]):
        j = match[i]
        if j < 0:
            rms[i] = -1.0
            continue
        nx, ny = normal[j, 0], normal[j, 1]
        ux, uy = ny, -nx
        q1x = c * m1[i, 0] - s * m1[i, 1]
        q1y = s * m1[i, 0] + c * m1[i, 1]
        # R M2 R^T
        a00, a01, a11 = m2[i, 0, 0], m2[i, 0, 1], m2[i, 1, 1]
        b00 = c * c * a00 - 2 * c * s * a01 + s * s * a11
        b01 = c * s * a00 + (c * c - s * s) * a01 - c * s * a11
        b11 = s * s * a00 + 2 * c * s * a01 + c * c * a11
        k = count[i]
        cc = nx * x + ny * y - r_r[j]
        nq1 = nx * q1x + ny * q1y
        uq1 = ux * q1x + uy * q1y
        nq2n = nx * nx * b00 + 2 * nx * ny * b01 + ny * ny * b11
        uq2u = ux * ux * b00 + 2 * ux * uy * b01 + uy * uy * b11
        uq2n = ux * nx * b00 + (ux * ny + uy * nx) * b01 + uy * ny * b11
        sse = nq2n + 2 * cc * nq1 + k * cc * cc
        e = math.sqrt(max(sse, 0.0) / k)
        rms[i] = e
        w = 1.0 / (1.0 + (e / (robust_scale * sigma)) ** 2)
        w = w * sigma2 / (sigma2 + k * var_r[j]) / sigma2
        info[0, 0] += w * k * nx * nx
        info[0, 1] += w * k * nx * ny
        info[1, 1] += w * k * ny * ny
        info[0, 2] += w * nx * uq1
        info[1, 2] += w * ny * uq1
        info[2, 2] += w * uq2u
        grad[0] += w * nx * (nq1 + k * cc)
        grad[1] += w * ny * (nq1 + k * cc)
        grad[2] += w * (uq2n + cc * uq1)
    info[1, 0] = info[0, 1]
    info[2, 0] = info[0, 2]
    info[2, 1] = info[1, 2]


@njit(cache=True)
def refine(s_alpha, s_r, ends, length, count, m1, m2, sigma2, r_alpha, r_r, normal, lo, hi, var_r,
           start, prior_info, alpha_gate, r_gate, extent_margin, robust_scale, iterations, widen_a, widen_r):
    """(pose (3,), info (3,3), support, matched): see `mapping.registration._refine`."""
    n = s_alpha.shape[0]
    pose = start.copy()
    info = np.zeros((3, 3))
    grad = np.zeros(3)
    rms = np.zeros(n)
    match = np.full(n, -1, dtype=np.int64)
    system = np.zeros((3, 3))
    rhs = np.zeros(3)
    for it in range(iterations):
        shrink = 0.5 ** it
        ga, gr = alpha_gate + widen_a * shrink, r_gate + widen_r * shrink
        if _match(s_alpha, s_r, ends, r_alpha, r_r, normal, lo, hi, pose[0], pose[1], pose[2], ga, gr,
                  extent_margin + widen_r * shrink, match) == 0:
            break
        _normal_equations(count, m1, m2, sigma2, r_r, normal, var_r, pose[0], pose[1], pose[2], match,
                          robust_scale, info, grad, rms)
        for a in range(3):
            rhs[a] = -(grad[a] + prior_info[a, 0] * pose[0] + prior_info[a, 1] * pose[1] + prior_info[a, 2] * pose[2])
            for b in range(3):
                system[a, b] = info[a, b] + prior_info[a, b] + (1e-9 if a == b else 0.0)
        step = _solve3(system, rhs)
        pose += step
        pose[2] = _wrap(pose[2])
        if it >= 2 and abs(step[0]) + abs(step[1]) < 1e-6 and abs(step[2]) < 1e-7:
            break
    matched = _match(s_alpha, s_r, ends, r_alpha, r_r, normal, lo, hi, pose[0], pose[1], pose[2], alpha_gate,
                     r_gate, extent_margin, match)
    agree, total = 0.0, 0.0
    for i in range(n):
        total += length[i]
    if matched > 0:
        _normal_equations(count, m1, m2, sigma2, r_r, normal, var_r, pose[0], pose[1], pose[2], match,
                          robust_scale, info, grad, rms)
        limit = robust_scale * math.sqrt(sigma2)
        for i in range(n):
            if match[i] >= 0 and rms[i] <= limit:
                agree += length[i]
    else:
        for a in range(3):
            for b in range(3):
                info[a, b] = 0.0
    return pose, info, agree / total, matched


@njit(cache=True)
def _inverse3(a):
    """The inverse of a 3x3 matrix (adjugate over determinant)."""
    out = np.empty((3, 3))
    out[0, 0] = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    out[0, 1] = a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]
    out[0, 2] = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
    out[1, 0] = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    out[1, 1] = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
    out[1, 2] = a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]
    out[2, 0] = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    out[2, 1] = a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]
    out[2, 2] = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    det = a[0, 0] * out[0, 0] + a[0, 1] * out[1, 0] + a[0, 2] * out[2, 0]
    for i in range(3):
        for j in range(3):
            out[i, j] /= det
    return out


@njit(cache=True)
def _smallest_eigenvalue3(a):
    """The smallest eigenvalue of a symmetric 3x3 matrix (closed form, trigonometric)."""
    off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
    if off == 0.0:
        return min(a[0, 0], a[1, 1], a[2, 2])
    q = (a[0, 0] + a[1, 1] + a[2, 2]) / 3.0
    d0, d1, d2 = a[0, 0] - q, a[1, 1] - q, a[2, 2] - q
    p = math.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * off) / 6.0)
    if p == 0.0:
        return q
    b00, b11, b22 = d0 / p, d1 / p, d2 / p
    b01, b02, b12 = a[0, 1] / p, a[0, 2] / p, a[1, 2] / p
    half_det = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
    phi = math.acos(min(max(half_det, -1.0), 1.0)) / 3.0
    return q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)


@njit(cache=True)
def _rotate_covariance(cov, theta):
    """R cov R^T with R the rotation by ``theta`` about z (x, y turn, theta stays); by hand:
    numba's matrix product needs scipy."""
    c, s = math.cos(theta), math.sin(theta)
    rot = np.zeros((3, 3))
    rot[0, 0], rot[0, 1], rot[1, 0], rot[1, 1], rot[2, 2] = c, -s, s, c, 1.0
    tmp = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for k in range(3):
                tmp[i, j] += rot[i, k] * cov[k, j]
    out = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for k in range(3):
                out[i, j] += tmp[i, k] * rot[j, k]
    return out


@njit(cache=True)
def fast_path(s_alpha, s_r, s_segments, s_segment_line, s_points, s_point_line, s_n_points,
              r_alpha, r_r, r_covariance, r_segments, r_segment_line, px, py, ptheta, prior_covariance,
              sigma_floor, alpha_gate, r_gate, extent_margin, prior_sigmas, robust_scale, iterations, lever):
    """`mapping.registration.register`'s fast path in one call: the prior's information,
    the scan and the reference prepared, the refinement from the prior, the covariance and
    the lines' weakest information. ``prior_covariance``: 3x3, reference frame.

    Returns (pose (3,) and covariance (3,3) in the reference frame; the refinement's pose
    (prior frame), the lines' information (3,3), support, matched and prior_d2 (the pose's
    squared Mahalanobis distance from the prior), for the global search when the fast path's
    answer does not stand; weakest: the smallest eigenvalue of the lines' information with
    rotation at ``lever``; prepared: what the global search starts from, the prepared scan
    (ends, length, count, m1, m2, sigma2), the prepared reference (alpha, r, normal, lo, hi,
    var_r, length) and the prior's covariance and information in its own frame)."""
    cov = _rotate_covariance(prior_covariance, -ptheta)
    for i in range(3):
        for j in range(i + 1, 3):
            v = 0.5 * (cov[i, j] + cov[j, i])
            cov[i, j], cov[j, i] = v, v
    cov[0, 0] += 1e-12
    cov[1, 1] += 1e-12
    cov[2, 2] += 1e-14
    prior_info = _inverse3(cov)
    ends, length, count, m1, m2, sigma2 = prepare_scan(s_alpha, s_r, s_segments, s_segment_line, s_points,
                                                       s_point_line, s_n_points, sigma_floor)
    la, lr, normal, lo, hi, var_r, r_length = prepare_reference(r_alpha, r_r, r_covariance, r_segments,
                                                                 r_segment_line, px, py, ptheta)
    widen_a = prior_sigmas * math.sqrt(cov[2, 2])
    widen_r = prior_sigmas * math.sqrt(max(cov[0, 0], cov[1, 1]))
    pose, info, support, matched = refine(s_alpha, s_r, ends, length, count, m1, m2, sigma2, la, lr, normal, lo,
                                          hi, var_r, np.zeros(3), prior_info, alpha_gate, r_gate, extent_margin,
                                          robust_scale, iterations, widen_a, widen_r)
    prior_d2 = 0.0
    for i in range(3):
        for j in range(3):
            prior_d2 += pose[i] * prior_info[i, j] * pose[j]
    out, covariance, weakest = finish(px, py, ptheta, pose, info, prior_info, lever)
    prepared = (ends, length, count, m1, m2, sigma2, la, lr, normal, lo, hi, var_r, r_length, cov, prior_info)
    return out, covariance, pose, info, support, matched, prior_d2, weakest, prepared


@njit(cache=True)
def posterior(info, prior_info, lever):
    """(covariance (3,3), weakest) of a fit with information ``info`` (3x3, of x m, y m,
    theta rad) fused with the prior's ``prior_info``: the inverse of their sum, made exactly
    symmetric, and the smallest eigenvalue of ``info`` with its rotation scaled to metres at
    ``lever`` (m): how well the fit alone fixes its weakest direction."""
    cov = _inverse3(info + prior_info)
    for i in range(3):
        for j in range(i + 1, 3):
            v = 0.5 * (cov[i, j] + cov[j, i])
            cov[i, j], cov[j, i] = v, v
    scaled = info.copy()
    for i in range(3):
        scaled[i, 2] /= lever
        scaled[2, i] /= lever
    return cov, _smallest_eigenvalue3(scaled)


@njit(cache=True)
def finish(px, py, ptheta, pose, info, prior_info, lever):
    """(pose (3,), covariance (3,3), both in the reference frame, weakest) of a refinement's
    ``pose`` (prior frame) and the lines' ``info``: see :func:`fast_path`."""
    cov_local, weakest = posterior(info, prior_info, lever)
    c, s = math.cos(ptheta), math.sin(ptheta)
    out = np.empty(3)
    out[0] = px + c * pose[0] - s * pose[1]
    out[1] = py + s * pose[0] + c * pose[1]
    out[2] = _wrap(ptheta + pose[2])
    return out, _rotate_covariance(cov_local, ptheta), weakest


@njit(cache=True)
def score(s_alpha, s_r, ends, length, r_alpha, r_r, normal, lo, hi, poses, alpha_gate, r_gate, margin):
    """(h,) the scan line length that agrees with the reference at each pose (prior
    frame): see `mapping.registration._score`."""
    h, n, m = poses.shape[0], s_alpha.shape[0], r_alpha.shape[0]
    out = np.zeros(h)
    sine_gate = _sine_gate(alpha_gate)
    for k in range(h):
        x, y, th = poses[k, 0], poses[k, 1], poses[k, 2]
        c, s = math.cos(th), math.sin(th)
        total = 0.0
        for i in range(n):
            a, rr, e0x, e0y, e1x, e1y, ca, sa = _placed(s_alpha, s_r, ends, i, x, y, th, c, s)
            for j in range(m):
                if _far_apart(ca, sa, normal, j, sine_gate):
                    continue
                da, rs = _facing(a, rr, r_alpha[j])
                if abs(da) > alpha_gate or abs(rs - r_r[j]) > r_gate:
                    continue
                if _overlaps(e0x, e0y, e1x, e1y, normal, lo, hi, j, margin):
                    total += length[i]
                    break
        out[k] = total
    return out


@njit(cache=True)
def _block_sum(x, lo, n):
    """numpy's sum of a block of at most 128 contiguous float64 (eight running sums)."""
    if n < 8:
        total = 0.0
        for i in range(lo, lo + n):
            total += x[i]
        return total
    r = np.empty(8)
    for k in range(8):
        r[k] = x[lo + k]
    i = 8
    while i < n - (n % 8):
        for k in range(8):
            r[k] += x[lo + i + k]
        i += 8
    total = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        total += x[lo + i]
        i += 1
    return total


@njit(cache=True)
def _pairwise_sum(x, n):
    """The sum of ``x[:n]`` in numpy's own order (its pairwise summation of a contiguous
    float64 array: halves, rounded down to a multiple of 8, down to blocks of 128), so that
    averages agree with numpy's to the last bit. The halving is walked with a stack (numba
    does not cache recursive functions reliably)."""
    if n <= 128:
        return _block_sum(x, 0, n)
    los = np.zeros(64, dtype=np.int64)
    ns = np.zeros(64, dtype=np.int64)
    stage = np.zeros(64, dtype=np.int64)
    sums = np.zeros(64)
    ns[0] = n
    top, done = 0, 0
    while top >= 0:
        lo, k = los[top], ns[top]
        if k <= 128:
            sums[done] = _block_sum(x, lo, k)
            done += 1
            top -= 1
            continue
        half = k // 2
        half -= half % 8
        if stage[top] == 2:
            sums[done - 2] = sums[done - 2] + sums[done - 1]
            done -= 1
            top -= 1
            continue
        stage[top] += 1
        top += 1
        los[top], ns[top], stage[top] = (lo, half, 0) if stage[top - 1] == 1 else (lo + half, k - half, 0)
    return sums[0]


@njit(cache=True)
def _stable_descending(values, k):
    """The indices of the ``k`` largest ``values``, largest first, equal values in index
    order: ``np.argsort(-values, kind="stable")[:k]``."""
    n = values.shape[0]
    k = min(k, n)
    taken = np.zeros(n, dtype=np.bool_)
    out = np.empty(k, dtype=np.int64)
    for t in range(k):
        best = -1
        for i in range(n):
            if not taken[i] and (best < 0 or values[i] > values[best]):
                best = i
        taken[best] = True
        out[t] = best
    return out


@njit(cache=True)
def _append(rows, count, x, y, th):
    if count == rows.shape[0]:
        grown = np.empty((2 * rows.shape[0], 3))
        grown[:count] = rows[:count]
        rows = grown
    rows[count, 0], rows[count, 1], rows[count, 2] = x, y, th
    return rows, count + 1


@njit(cache=True)
def _surely_apart(vote, centre, beyond):
    """Whether two angles in [-pi, pi] (rad) differ by more than ``beyond`` either way round
    the circle, without `_wrap`'s float modulo; ``beyond`` is the window plus a margin
    (1e-9) far above the rounding of the difference and of `_wrap` (~1e-15), so every angle
    `_wrap` puts within the window is kept."""
    apart = abs(vote - centre)
    return apart > beyond and abs(2 * math.pi - apart) > beyond


@njit(cache=True)
def hypotheses(s_alpha, s_r, s_length, r_alpha, r_r, normal, r_length, alpha_gate, rotation_bin, rotations,
               anchors, min_pair_angle, max_step):
    """(h, 3) candidate poses (prior frame) from the rotation votes and two non-parallel
    correspondences: see `mapping.registration._hypotheses` (the same poses, in its order)."""
    n, m = s_alpha.shape[0], r_alpha.shape[0]
    nv = n * m
    votes = np.empty(2 * nv)
    weight = np.empty(2 * nv)
    for i in range(n):
        for j in range(m):
            votes[i * m + j] = _wrap(r_alpha[j] - s_alpha[i])
            weight[i * m + j] = min(s_length[i], r_length[j])
    for k in range(nv):
        votes[nv + k] = _wrap(votes[k] + math.pi)
        weight[nv + k] = weight[k]
    bins = int(math.ceil(2 * math.pi / rotation_bin))
    hist = np.zeros(bins)
    for k in range(2 * nv):
        hist[int(math.floor((votes[k] + math.pi) / (2 * math.pi) * bins)) % bins] += weight[k]
    smooth = np.empty(bins)
    for b in range(bins):
        smooth[b] = hist[b] + 0.5 * (hist[(b - 1) % bins] + hist[(b + 1) % bins])
    n_peaks = 0
    for b in range(bins):
        if smooth[b] >= smooth[(b - 1) % bins] and smooth[b] > smooth[(b + 1) % bins] and smooth[b] > 0:
            n_peaks += 1
    peak_bins = np.empty(n_peaks, dtype=np.int64)
    peak_values = np.empty(n_peaks)
    n_peaks = 0
    for b in range(bins):
        if smooth[b] >= smooth[(b - 1) % bins] and smooth[b] > smooth[(b + 1) % bins] and smooth[b] > 0:
            peak_bins[n_peaks] = b
            peak_values[n_peaks] = smooth[b]
            n_peaks += 1
    peaks = peak_bins[_stable_descending(peak_values, rotations)]
    chosen = _stable_descending(s_length, anchors)
    na = chosen.shape[0]
    rows = np.zeros((64, 3))
    count = 1
    near = alpha_gate + rotation_bin
    sin_min = math.sin(min_pair_angle)
    offsets = np.empty(2 * nv)
    weighted = np.empty(2 * nv)
    ok = np.zeros((na, m), dtype=np.bool_)
    rhs = np.zeros((na, m))
    beyond = rotation_bin * 1.5 + 1e-9  # see _surely_apart
    sine_near = _sine_gate(near)
    for b in peaks:
        centre = -math.pi + (b + 0.5) * 2 * math.pi / bins
        close = 0
        for k in range(2 * nv):
            if _surely_apart(votes[k], centre, beyond):
                continue
            d = _wrap(votes[k] - centre)
            if abs(d) <= rotation_bin * 1.5:
                offsets[close] = d
                weighted[close] = weight[k] + 1e-12
                close += 1
        scale = _pairwise_sum(weighted, close)
        for k in range(close):
            offsets[k] *= weighted[k]
        theta = centre + _pairwise_sum(offsets, close) / scale
        for k in range(na):
            i = chosen[k]
            a = s_alpha[i] + theta
            ca, sa = math.cos(a), math.sin(a)
            for j in range(m):
                if _far_apart(ca, sa, normal, j, sine_near):
                    ok[k, j] = False  # its rhs is read only where ok
                    continue
                da = _wrap(a - r_alpha[j])
                sign = 1.0
                if abs(da) > math.pi / 2:
                    sign = -1.0
                    da = _wrap(da - math.pi)
                rhs[k, j] = r_r[j] - sign * s_r[i]
                ok[k, j] = abs(da) <= near and abs(rhs[k, j]) <= max_step
        pairs = 0
        for k1 in range(na):
            for k2 in range(k1 + 1, na):
                if abs(math.sin(s_alpha[chosen[k1]] - s_alpha[chosen[k2]])) < sin_min:
                    continue
                any_pair = False
                for j1 in range(m):
                    if not ok[k1, j1]:
                        continue
                    for j2 in range(m):
                        if not ok[k2, j2]:
                            continue
                        any_pair = True
                        det = normal[j1, 0] * normal[j2, 1] - normal[j1, 1] * normal[j2, 0]
                        if not abs(det) >= sin_min:
                            continue
                        b1, b2 = rhs[k1, j1], rhs[k2, j2]
                        tx = (b1 * normal[j2, 1] - b2 * normal[j1, 1]) / det
                        ty = (normal[j1, 0] * b2 - normal[j2, 0] * b1) / det
                        if math.hypot(tx, ty) <= max_step:
                            rows, count = _append(rows, count, tx, ty, theta)
                if any_pair:
                    pairs += 1
        if pairs == 0:  # parallel lines only: each correspondence fixes the offset along its normal
            for k in range(na):
                for j in range(m):
                    if ok[k, j]:
                        rows, count = _append(rows, count, normal[j, 0] * rhs[k, j], normal[j, 1] * rhs[k, j], theta)
    return rows[:count].copy()


@njit(cache=True)
def global_candidates(s_alpha, s_r, ends, length, count, m1, m2, sigma2, r_alpha, r_r, normal, lo, hi, var_r,
                      r_length, prior_info, alpha_gate, r_gate, extent_margin, robust_scale, iterations,
                      rotation_bin, rotations, anchors, min_pair_angle, max_step, refine_best):
    """The global search's refined hypotheses, best scored first: (poses (k, 3), infos
    (k, 3, 3), supports (k,), matched (k,)); see `mapping.registration._global_search`."""
    hyps = hypotheses(s_alpha, s_r, length, r_alpha, r_r, normal, r_length, alpha_gate, rotation_bin, rotations,
                      anchors, min_pair_angle, max_step)
    scores = score(s_alpha, s_r, ends, length, r_alpha, r_r, normal, lo, hi, hyps, alpha_gate, r_gate, extent_margin)
    order = _stable_descending(scores, refine_best)
    k = order.shape[0]
    poses = np.empty((k, 3))
    infos = np.empty((k, 3, 3))
    supports = np.empty(k)
    matched = np.empty(k, dtype=np.int64)
    for t in range(k):
        pose, info, support, hits = refine(s_alpha, s_r, ends, length, count, m1, m2, sigma2, r_alpha, r_r, normal,
                                           lo, hi, var_r, hyps[order[t]], prior_info, alpha_gate, r_gate,
                                           extent_margin, robust_scale, iterations, 0.0, 0.0)
        poses[t] = pose
        infos[t] = info
        supports[t] = support
        matched[t] = hits
    return poses, infos, supports, matched


@njit(cache=True)
def register_lines(s_alpha, s_r, s_segments, s_segment_line, s_points, s_point_line, s_n_points,
                   r_alpha, r_r, r_covariance, r_segments, r_segment_line, px, py, ptheta, prior_covariance,
                   sigma_floor, alpha_gate, r_gate, extent_margin, prior_sigmas, robust_scale, iterations, lever,
                   accept_support, jump_d2, rotation_bin, rotations, anchors, min_pair_angle, max_step, refine_best):
    """:func:`fast_path` and, where its answer does not stand on its own, :func:`global_candidates`
    on what it prepared, in one call: `mapping.registration.register_own`'s kernels. The
    search runs (``search`` 1) when the fast path's support is under ``accept_support``, or
    (``search`` 2) when it stands on its support but only by a jump: at most two lines matched
    and its translation farther than ``jump_d2`` from the prior (squared Mahalanobis distance
    under the prior's xy covariance, as `mapping.registration._translation_d2` computes it).

    Returns (pose (3,), covariance (3,3), support, matched, weakest: :func:`fast_path`'s answer;
    search; the fast path's fit (pose (3,), prior frame, info (3,3), prior_d2) and the prior's
    covariance and information in its own frame (3,3 each); the search's poses (k,3), infos
    (k,3,3), supports (k,), matched (k,), k = 0 where it did not run)."""
    out, covariance, local, info, support, matched, prior_d2, weakest, prepared = fast_path(
        s_alpha, s_r, s_segments, s_segment_line, s_points, s_point_line, s_n_points, r_alpha, r_r, r_covariance,
        r_segments, r_segment_line, px, py, ptheta, prior_covariance, sigma_floor, alpha_gate, r_gate, extent_margin,
        prior_sigmas, robust_scale, iterations, lever)
    ends, length, count, m1, m2, sigma2, la, lr, normal, lo, hi, var_r, r_length, cov, prior_info = prepared
    search = 0
    if support < accept_support:
        search = 1
    elif matched <= 2 and math.isfinite(jump_d2):
        a, b, d = cov[0, 0], cov[0, 1], cov[1, 1]
        x, y = local[0], local[1]
        if (d * x * x - 2 * b * x * y + a * y * y) / (a * d - b * b) > jump_d2:
            search = 2
    if search:
        poses, infos, supports, hits = global_candidates(
            s_alpha, s_r, ends, length, count, m1, m2, sigma2, la, lr, normal, lo, hi, var_r, r_length, prior_info,
            alpha_gate, r_gate, extent_margin, robust_scale, iterations, rotation_bin, rotations, anchors,
            min_pair_angle, max_step, refine_best)
    else:
        poses, infos = np.empty((0, 3)), np.empty((0, 3, 3))
        supports, hits = np.empty(0), np.empty(0, dtype=np.int64)
    return (out, covariance, support, matched, weakest, search, local, info, prior_d2, cov, prior_info, poses, infos,
            supports, hits)
