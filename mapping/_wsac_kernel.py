"""WSAC, the whole algorithm for one scan: the one implementation (see `mapping.wsac`).

Plain Python over numpy arrays, written in the subset numba compiles: `mapping._wsac_numba`
compiles these very functions (the same source); run as they are, they give the same lines
50-100x slower (20-50 ms per 361-reading scan), which is what the service uses in the first
seconds of a first run while the compiled kernels are built.

Readings are positions 0..n-1 into the scan's valid readings; a line's readings are
the positions whose ``label`` is its number, so they are always in scan order.

The module's constants are fixed choices, not parameters (what they were, and what was
measured when they stopped being fields of WSACParams: docs/tuning.md).
"""

from __future__ import annotations

import math

import numpy as np

# The adaptive breakpoint detector's angle (Borges and Aldon), radians: the detector's default.
from mapping.breakpoints import LAMBDA_ANGLE

#: Refit + re-gather rounds after the first gather, at most (they stop when converged).
REFIT_ROUNDS = 5
#: End readings the end test may peel per end.
END_TRIM = 8
#: Prediction bands widen with a line's extrapolation uncertainty up to this factor.
MAX_BAND = 2.0
#: The shortest run of leftover readings the completion adds to a line, readings.
COMPLETE_MIN_RUN = 3
#: A junction reading may move to a line whose extent it lies within, extended by this many
#: gates (the reassignment's reach).
REACH_GATES = 2.5



def valid_readings(ranges, angles, min_range):
    """(scan_index, rho, phi, x, y) of the finite readings above min_range, in scan order."""
    n = 0
    for i in range(ranges.size):
        n += np.isfinite(ranges[i]) and ranges[i] > min_range
    scan_index = np.empty(n, np.int64)
    rho, phi, x, y = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    q = 0
    for i in range(ranges.size):
        if np.isfinite(ranges[i]) and ranges[i] > min_range:
            scan_index[q] = i
            rho[q] = ranges[i]
            phi[q] = angles[i]
            x[q] = ranges[i] * math.cos(angles[i])
            y[q] = ranges[i] * math.sin(angles[i])
            q += 1
    return scan_index, rho, phi, x, y


def _normalize(r, alpha):
    if r < 0:
        r = -r
        alpha = alpha + math.pi
    alpha = math.pi - (math.pi - alpha) % (2.0 * math.pi)
    return r, alpha


def _tls(x, y, mem, count, w):
    """(r, alpha) of the (weighted when w[0] >= 0) TLS line of x[mem[:count]], y[mem[:count]]."""
    sw = sx = sy = sxx = syy = sxy = 0.0
    weighted = w.size > 0
    for q in range(count):
        i = mem[q]
        wi = w[q] if weighted else 1.0
        xi, yi = x[i], y[i]
        wx, wy = wi * xi, wi * yi
        sw += wi
        sx += wx
        sy += wy
        sxx += wx * xi
        syy += wy * yi
        sxy += wx * yi
    mx, my = sx / sw, sy / sw
    cxx, cyy, cxy = sxx - sx * mx, syy - sy * my, sxy - sx * my
    alpha = 0.5 * math.atan2(-2.0 * cxy, cyy - cxx)
    return _normalize(mx * math.cos(alpha) + my * math.sin(alpha), alpha)


def _fit(x, y, rho, mem, count, r, alpha):
    """(r, alpha) of the range-weighted TLS line of the members: each reading weighted by the
    inverse of its orthogonal range-noise variance under the line (r, alpha),
    1 / max(cos^2(beam to normal), 0.1) (maximum likelihood for a range scanner)."""
    return _tls(x, y, mem, count, _range_weights(x, y, rho, mem, count, r, alpha))


def _range_weights(x, y, rho, mem, count, r, alpha):
    ca, sa = math.cos(alpha), math.sin(alpha)
    w = np.empty(count)
    for q in range(count):
        i = mem[q]
        ci = (x[i] * ca + y[i] * sa) / rho[i]
        w[q] = 1.0 / max(ci * ci, 0.1)
    return w


def _gather(x, y, alive, nx, ny, nc, tol, out):
    count = 0
    for i in range(x.size):
        if alive[i] and abs(x[i] * nx + y[i] * ny + nc) < tol:
            out[count] = i
            count += 1
    return count


def _gather_band(x, y, alive, r, alpha, fitted, n_fitted, gate, out):
    """The alive readings within the prediction band of the line (r, alpha) fitted on
    ``fitted``: ``gate`` widened by the line's extrapolation uncertainty, at most MAX_BAND times."""
    max_band2 = MAX_BAND * MAX_BAND
    ca, sa = math.cos(alpha), math.sin(alpha)
    t_mean = 0.0
    for q in range(n_fitted):
        t_mean += y[fitted[q]] * ca - x[fitted[q]] * sa
    t_mean /= n_fitted
    s_tt = 0.0
    for q in range(n_fitted):
        d = y[fitted[q]] * ca - x[fitted[q]] * sa - t_mean
        s_tt += d * d
    s_tt = max(s_tt, 1e-12)
    count = 0
    for i in range(x.size):
        if alive[i]:
            e = x[i] * ca + y[i] * sa - r
            t = y[i] * ca - x[i] * sa - t_mean
            if e * e < gate * gate * min(1.0 + 1.0 / n_fitted + t * t * (1.0 / s_tt), max_band2):
                out[count] = i
                count += 1
    return count


def _breaks(x, y, rho, phi, a, b, three_sigma_r):
    """Whether readings a and b (in scan order, maybe not adjacent) are separated by a
    breakpoint of the adaptive detector (Borges and Aldon): further apart than a surface at
    LAMBDA_ANGLE to the beam could put them, plus 3 sigma."""
    dphi = abs(phi[b] - phi[a])
    if dphi >= LAMBDA_ANGLE:
        return True
    dx, dy = x[b] - x[a], y[b] - y[a]
    # mapping.breakpoints.max_jump inlined: numba compiles only this module's functions (_wsac_numba).
    d_max = rho[a] * math.sin(dphi) / math.sin(LAMBDA_ANGLE - dphi) + three_sigma_r
    return dx * dx + dy * dy > d_max * d_max


def _long_runs(x, y, rho, phi, mem, count, min_run, three_sigma_r, lo, hi, kept, seed):
    """Keep the runs of >= min_run readings (adaptive breakpoints); seed = kept runs overlapping [lo, hi]."""
    n_kept = n_seed = 0
    start = 0
    for q in range(1, count + 1):
        brk = q == count or _breaks(x, y, rho, phi, mem[q - 1], mem[q], three_sigma_r)
        if brk:
            if q - start >= min_run:
                is_seed = mem[q - 1] >= lo and mem[start] <= hi
                for p in range(start, q):
                    kept[n_kept] = mem[p]
                    n_kept += 1
                    if is_seed:
                        seed[n_seed] = mem[p]
                        n_seed += 1
            start = q
    return n_kept, n_seed


def _piece_break(x, y, rho, phi, a, b, hole, three_sigma_r):
    """Whether consecutive members a < b of a line lie in different pieces: a breakpoint
    between them (`_breaks`), or ``hole`` or more valid readings between them that the line
    does not have (something else was seen there)."""
    return b - a - 1 >= hole or _breaks(x, y, rho, phi, a, b, three_sigma_r)


def _prune(x, y, rho, phi, mem, count, min_run, hole, three_sigma_r, sigma, keep_out, completed, completed_min_run):
    """The piece test: writes the kept members to keep_out, returns their count (-1: all kept).

    A line's pieces are split where `_piece_break` says so. A piece shorter than ``min_run`` goes, unless it holds a reading
    the completion gave (``completed``, per reading; empty: none) and has at least
    ``completed_min_run``; when two or more pieces are kept, a piece of which fewer than 80 %
    of the readings lie in the 3-sigma prediction band of the longest piece's TLS line goes
    (a reading of another surface on the extension of a wall seen at grazing incidence has
    high leverage).
    """
    max_band2 = MAX_BAND * MAX_BAND
    n_cut = 0
    for q in range(1, count):
        n_cut += _piece_break(x, y, rho, phi, mem[q - 1], mem[q], hole, three_sigma_r)
    if n_cut == 0:
        return -1
    bounds = np.empty(n_cut + 2, np.int64)
    bounds[0] = 0
    p = 1
    for q in range(1, count):
        if _piece_break(x, y, rho, phi, mem[q - 1], mem[q], hole, three_sigma_r):
            bounds[p] = q
            p += 1
    bounds[p] = count
    n_pieces = n_cut + 1
    keep = np.empty(n_pieces, np.bool_)
    n_keep = 0
    main = 0
    for j in range(n_pieces):
        length = bounds[j + 1] - bounds[j]
        keep[j] = length >= min_run
        if not keep[j] and completed.size and length >= completed_min_run:
            for q in range(bounds[j], bounds[j + 1]):
                if completed[mem[q]]:
                    keep[j] = True
                    break
        n_keep += keep[j]
        if length > bounds[main + 1] - bounds[main]:
            main = j
    if n_keep >= 2:
        lo, hi = bounds[main], bounds[main + 1]
        r0, a0 = _tls(x, y, mem[lo:hi], hi - lo, np.empty(0))
        c0, s0 = math.cos(a0), math.sin(a0)
        t_mean = 0.0
        for q in range(lo, hi):
            t_mean += y[mem[q]] * c0 - x[mem[q]] * s0
        t_mean /= hi - lo
        s_tt = 0.0
        for q in range(lo, hi):
            d = y[mem[q]] * c0 - x[mem[q]] * s0 - t_mean
            s_tt += d * d
        s_tt = max(s_tt, 1e-12)
        sigma2 = sigma * sigma
        for j in range(n_pieces):
            inside = 0
            for q in range(bounds[j], bounds[j + 1]):
                i = mem[q]
                t = y[i] * c0 - x[i] * s0 - t_mean
                e = x[i] * c0 + y[i] * s0 - r0
                if e * e < 9.0 * sigma2 * min(1.0 + 1.0 / (hi - lo) + t * t / s_tt, max_band2):
                    inside += 1
            if inside / (bounds[j + 1] - bounds[j]) < 0.8:
                keep[j] = False
    all_kept = True
    for j in range(n_pieces):
        all_kept = all_kept and keep[j]
    if all_kept:
        return -1
    n_out = 0
    for j in range(n_pieces):
        if keep[j]:
            for q in range(bounds[j], bounds[j + 1]):
                keep_out[n_out] = mem[q]
                n_out += 1
    return n_out


def _members(label, line):
    count = 0
    for i in range(label.size):
        count += label[i] == line
    out = np.empty(count, np.int64)
    count = 0
    for i in range(label.size):
        if label[i] == line:
            out[count] = i
            count += 1
    return out


def _reassign_lines(x, y, rho, label, line_r, line_a, active, n_lines, gate, min_points, buf):
    """At junctions, each reading to the nearest line that reaches it (in place).

    A reading reaches a line when it lies within ``gate`` of it and within its extent
    extended by REACH_GATES gates. Nearest is judged by each line's fit WITHOUT the
    ambiguous readings (those that reach two lines), so that a line found first does not
    keep the other wall's readings near the corner that biased it. A line left with fewer
    than ``min_points`` readings goes."""
    gap = REACH_GATES * gate
    n = x.size
    n_active = 0
    for i in range(n_lines):
        n_active += active[i]
    if n_active >= 2:
        cos_a = np.cos(line_a[:n_lines])
        sin_a = np.sin(line_a[:n_lines])
        lo_along = np.full(n_lines, np.inf)
        hi_along = np.full(n_lines, -np.inf)
        for p in range(n):
            li = label[p]
            if li >= 0:
                t_along = y[p] * cos_a[li] - x[p] * sin_a[li]
                lo_along[li] = min(lo_along[li], t_along)
                hi_along[li] = max(hi_along[li], t_along)
        core_r = line_r.copy()
        core_a = line_a.copy()
        ambiguous = np.zeros(n, np.bool_)
        has_ambiguous = np.zeros(n_lines, np.bool_)
        for p in range(n):
            own = label[p]
            if own < 0:
                continue
            for li in range(n_lines):
                if not active[li] or li == own:
                    continue
                ca, sa = cos_a[li], sin_a[li]
                d = abs(x[p] * ca + y[p] * sa - line_r[li])
                t_along = y[p] * ca - x[p] * sa
                if d < gate and lo_along[li] - gap <= t_along <= hi_along[li] + gap:
                    ambiguous[p] = True
                    has_ambiguous[own] = True
                    break
        for li in range(n_lines):
            if not (active[li] and has_ambiguous[li]):
                continue
            n_core = 0
            for p in range(n):
                if label[p] == li and not ambiguous[p]:
                    buf[n_core] = p
                    n_core += 1
            if n_core >= min_points:
                core_r[li], core_a[li] = _fit(x, y, rho, buf, n_core, line_r[li], line_a[li])
        cos_core = np.cos(core_a[:n_lines])
        sin_core = np.sin(core_a[:n_lines])
        new_label = label.copy()
        changed = np.zeros(n_lines, np.bool_)
        for p in range(n):
            own = label[p]
            if own < 0:
                continue
            best = own
            best_d = abs(x[p] * cos_core[own] + y[p] * sin_core[own] - core_r[own])
            for li in range(n_lines):
                if not active[li] or li == own:
                    continue
                ca, sa = cos_a[li], sin_a[li]
                t_along = y[p] * ca - x[p] * sa
                if abs(x[p] * ca + y[p] * sa - line_r[li]) >= gate or t_along < lo_along[li] - gap or t_along > hi_along[li] + gap:
                    continue
                d = abs(x[p] * cos_core[li] + y[p] * sin_core[li] - core_r[li])
                if d < best_d or (d == best_d and li < best):
                    best, best_d = li, d
            if best != own:
                new_label[p] = best
                changed[own] = True
                changed[best] = True
        label[:] = new_label
        for li in range(n_lines):
            if active[li] and changed[li]:
                mem = _members(label, li)
                if mem.size < min_points:
                    active[li] = False
                    for q in range(mem.size):
                        label[mem[q]] = -1
                    continue
                line_r[li], line_a[li] = _fit(x, y, rho, mem, mem.size, line_r[li], line_a[li])


def _reading_cost(x, y, rho, i, ca, sa, r, sigma, log_clutter):
    """The cost (nats) of reading i on the line x ca + y sa = r, under the mixture of
    `mapping.cost`: the Gaussian range noise of its beam, or clutter (uniform over the
    scan's range, cost log_clutter) when that is likelier. The range residual along the beam
    is the orthogonal one over |cos(beam to normal)|, at least 0.1."""
    e_orth = x[i] * ca + y[i] * sa - r
    cos_inc = max(abs((x[i] * ca + y[i] * sa) / rho[i]), 0.1)
    z = e_orth / (cos_inc * sigma)
    return min(0.5 * z * z + math.log(sigma * math.sqrt(2.0 * math.pi)), log_clutter)


def _pays_for_itself(x, y, rho, mem, count, r, alpha, sigma, log_clutter, model_cost):
    """Whether the line (r, alpha) lowers the cost of the line set: its readings cost less
    on it than as clutter by more than ``model_cost`` (nats: the line and its segments)."""
    ca, sa = math.cos(alpha), math.sin(alpha)
    gain = 0.0
    for q in range(count):
        gain += log_clutter - _reading_cost(x, y, rho, mem[q], ca, sa, r, sigma, log_clutter)
    return gain > model_cost


def _merge_lines(x, y, rho, label, line_r, line_a, active, n_lines, sigma, log_clutter, line_cost, buf):
    """Merges lines in place (label, line_r/a, active) while that lowers the cost of the line
    set: line j joins line i when the readings of both cost less than ``line_cost`` (nats,
    the model cost of the line the merge saves) more on the fit of their union than on
    their own two lines."""
    n = x.size
    i = 0
    while i < n_lines:
        if not active[i]:
            i += 1
            continue
        j = i + 1
        while j < n_lines:
            if not active[j]:
                j += 1
                continue
            ri, ai, rj, aj = line_r[i], line_a[i], line_r[j], line_a[j]
            n_i = n_j = n_u = 0
            for p in range(n):
                if label[p] == i:
                    n_i += 1
                    buf[n_u] = p
                    n_u += 1
                elif label[p] == j:
                    n_j += 1
                    buf[n_u] = p
                    n_u += 1
            big = n_i >= n_j
            r, a = _fit(x, y, rho, buf, n_u, ri if big else rj, ai if big else aj)
            ca, sa = math.cos(a), math.sin(a)
            cai, sai, caj, saj = math.cos(ai), math.sin(ai), math.cos(aj), math.sin(aj)
            delta = 0.0
            for q in range(n_u):
                p = buf[q]
                delta += _reading_cost(x, y, rho, p, ca, sa, r, sigma, log_clutter)
                if label[p] == i:
                    delta -= _reading_cost(x, y, rho, p, cai, sai, ri, sigma, log_clutter)
                else:
                    delta -= _reading_cost(x, y, rho, p, caj, saj, rj, sigma, log_clutter)
            if delta >= line_cost:
                j += 1
                continue
            for p in range(n):
                if label[p] == j:
                    label[p] = i
            line_r[i], line_a[i] = r, a
            active[j] = False
            j = i + 1
        i += 1


def _end_outlier(x, y, rho, mem, lo, hi, end, z2sigma2):
    """Is reading mem[end] off the TLS line of mem[lo:hi] without it? Off = its residual
    exceeds z sigmas of its prediction: its orthogonal range noise, sigma^2 max(cos^2(beam to
    normal), 0.1), plus that line's extrapolation to it (z2sigma2 = z^2 sigma^2)."""
    n_core = hi - lo - 1
    core = np.empty(n_core, np.int64)
    q = 0
    for p in range(lo, hi):
        if p != end:
            core[q] = mem[p]
            q += 1
    r0, a0 = _tls(x, y, core, n_core, np.empty(0))
    c0, s0 = math.cos(a0), math.sin(a0)
    t_mean = 0.0
    f2_mean = 0.0
    for q in range(n_core):
        i = core[q]
        t_mean += y[i] * c0 - x[i] * s0
        cos_inc = (x[i] * c0 + y[i] * s0) / rho[i]
        f2_mean += max(cos_inc * cos_inc, 0.1)
    t_mean /= n_core
    f2_mean /= n_core
    s_tt = 0.0
    for q in range(n_core):
        d = y[core[q]] * c0 - x[core[q]] * s0 - t_mean
        s_tt += d * d
    i = mem[end]
    t = y[i] * c0 - x[i] * s0 - t_mean
    e = x[i] * c0 + y[i] * s0 - r0
    cos_inc = (x[i] * c0 + y[i] * s0) / rho[i]
    f2 = max(cos_inc * cos_inc, 0.1)
    return e * e > z2sigma2 * (f2 + f2_mean * (1.0 / n_core + t * t / max(s_tt, 1e-12)))


def _trim_ends(x, y, rho, mem, count, min_points, gate):
    """The end test: (lo, hi) of the members kept. An end reading goes while `_end_outlier`
    finds it more than ``gate`` (z sigma, metres) off the rest, at most END_TRIM per end,
    never below ``min_points``: a reading of another surface a short line took after it
    tilted, or the end of the other wall at a corner taken by a wall seen at grazing incidence."""
    lo, hi = 0, count
    max_trim = END_TRIM
    z2sigma2 = gate * gate
    for _ in range(max_trim):
        if hi - lo <= min_points or not _end_outlier(x, y, rho, mem, lo, hi, lo, z2sigma2):
            break
        lo += 1
    for _ in range(max_trim):
        if hi - lo <= min_points or not _end_outlier(x, y, rho, mem, lo, hi, hi - 1, z2sigma2):
            break
        hi -= 1
    return lo, hi


def _unexplained(rho_p, phi_p, r, alpha, fs_margin):
    """Whether a ray (range rho_p, bearing phi_p) that meets the line (r, alpha) returned more
    than fs_margin metres from it along the ray, beyond or in front."""
    cos_inc = math.cos(phi_p - alpha)
    return cos_inc > 1e-9 and abs(rho_p - r / cos_inc) > fs_margin


def _observed_ends(rho, phi, mem, along, lo, hi, r, alpha, fs_margin):
    """(lo, hi): the piece mem[lo:hi] without the end readings whose projection reaches past
    an unexplained ray (at grazing incidence an end's projection onto the line can lie beyond
    its neighbours' beams). A ray meets the piece iff it meets the line ahead (cos > 0) at a
    position along it strictly between the piece's extreme projections: r tan(phi - alpha),
    which grows with phi: walking out from either end, a ray the piece does not yet reach
    may be followed by one it does, until the position passes the piece's far end."""
    n = rho.size
    up = phi[n - 1] >= phi[0]  # scan order is increasing bearing: positions along grow with it
    while hi - lo >= 2:
        lo_t, hi_t = along[lo:hi].min(), along[lo:hi].max()
        bad_lo = bad_hi = False
        for step in (-1, 1):
            p = mem[lo] - 1 if step < 0 else mem[hi - 1] + 1
            growing = up == (step > 0)
            while 0 <= p < n:
                cos_inc = math.cos(phi[p] - alpha)
                if cos_inc <= 1e-9:
                    break
                t_p = r * math.tan(phi[p] - alpha)
                if (growing and t_p >= hi_t) or (not growing and t_p <= lo_t):
                    break  # past the piece's far end: no ray further out meets it
                if lo_t < t_p < hi_t and _unexplained(rho[p], phi[p], r, alpha, fs_margin):
                    if step < 0:
                        bad_lo = True
                    else:
                        bad_hi = True
                    break
                p += step
        if not (bad_lo or bad_hi):
            break
        lo += bad_lo
        hi -= bad_hi
    return lo, hi


def _beam_test(x, y, rho, phi, mem, count, r, alpha, fs_margin, min_points):
    """The beam test: (count, r, alpha) after the members more than fs_margin off the line
    along their beam leave (moved to the front of mem, in order), refitting until none does
    (at most REFIT_ROUNDS times; stops below min_points). Such a reading lies within the gate
    across the beam, near grazing incidence, but its range disagrees with the line by more
    than the range noise the fit weights by allows: it is not of this line."""
    for _round in range(REFIT_ROUNDS):
        kept = 0
        for q in range(count):
            if not _unexplained(rho[mem[q]], phi[mem[q]], r, alpha, fs_margin):
                mem[kept] = mem[q]
                kept += 1
        if kept == count:
            break
        count = kept
        if count < min_points:
            break
        r, alpha = _fit(x, y, rho, mem, count, r, alpha)
    return count, r, alpha


def wsac_kernel(x, y, rho, phi, draws, pair_i, pair_j, c_l, k, m, c_min, t, gate, min_run, min_points, sigma,
                fs_margin):
    """The whole of WSAC for one scan (the arguments are `mapping.wsac.WSACParams`' fields in
    metres: t = t_sigma sigma, gate = gate_sigma sigma, fs_margin = free_space_sigmas sigma).

    Returns (label, r, alpha, cov, ends, first, seg_line, seg_lo, seg_hi, seg_ends): per
    valid reading its line (-1: none); per line its fit, covariance, end points and first
    reading; per segment its line, the range [lo, hi) of its readings among the line's and
    its end points.
    """
    k_d = k
    three_sigma_r = 3.0 * sigma
    n = x.size
    n_pairs = pair_i.size
    n_draws = draws.shape[0]
    alive = np.ones(n, np.bool_)
    remaining = np.arange(n)
    nrem = n
    label = np.full(n, -1, np.int64)
    line_r = np.empty(n)
    line_a = np.empty(n)
    n_lines = 0
    buf = np.empty(n, np.int64)
    kept = np.empty(n, np.int64)
    seed = np.empty(n, np.int64)
    pruned = np.empty(n, np.int64)
    no_completed = np.zeros(0, np.bool_)
    members = np.empty(n, np.int64)
    inv_t = 1.0 / t
    used = 0
    ref = 0
    chunk = 1
    while ref <= nrem - c_l:
        kd = k_d if nrem >= c_l + k_d else nrem - c_l
        n_combos = (kd + 1) * n_pairs
        ext = c_l + kd
        last = nrem - ext
        n_win = min(chunk, (nrem - c_l - ref) // k + 1)
        hit = -1
        best_nx = best_ny = best_nc = 0.0
        for j in range(n_win):
            wref = min(ref + k * j, last)
            row = (used + j) % n_draws
            best_c = -1.0
            bx = by = bc = 0.0
            for h in range(m):
                combo = draws[row, h] % n_combos
                slide = combo // n_pairs
                pair = combo % n_pairs
                p1 = remaining[wref + slide + pair_i[pair]]
                p2 = remaining[wref + slide + pair_j[pair]]
                nx, ny = y[p1] - y[p2], x[p2] - x[p1]
                norm = math.hypot(nx, ny)
                if norm == 0.0:
                    cons = 0.0
                    nx = ny = nc = 0.0
                else:
                    nx /= norm
                    ny /= norm
                    nc = -(x[p1] * nx + y[p1] * ny)
                    cons = 0.0
                    for o in range(slide, slide + c_l):
                        i = remaining[wref + o]
                        e = (x[i] * nx + y[i] * ny + nc) * inv_t
                        cons += max(1.0 - e * e, 0.0)
                if cons > best_c:
                    best_c, bx, by, bc = cons, nx, ny, nc
            if best_c >= c_min:
                hit = j
                best_nx, best_ny, best_nc = bx, by, bc
                break
        used += n_win
        if hit < 0:
            ref += k * n_win
            chunk *= 2
            continue
        ref += k * hit
        chunk = 1
        window_ref = min(ref, last)
        lo = remaining[window_ref]
        hi = remaining[min(window_ref + ext, nrem) - 1]
        count = _gather(x, y, alive, best_nx, best_ny, best_nc, t, buf)
        n_kept, n_seed = _long_runs(x, y, rho, phi, buf, count, min_run, three_sigma_r, lo, hi, kept, seed)
        if n_kept < min_points or n_seed < 2:
            ref += k
            continue
        n_mem = n_kept
        members[:n_mem] = kept[:n_mem]
        r_line, a_line = _tls(x, y, seed, n_seed, np.empty(0))
        for _round in range(REFIT_ROUNDS):
            ca, sa = math.cos(a_line), math.sin(a_line)
            count = _gather(x, y, alive, ca, sa, -r_line, gate, buf)
            n_kept, _unused = _long_runs(x, y, rho, phi, buf, count, min_run, three_sigma_r, -1, -1, kept, seed)
            if n_kept < min_points:
                break
            same = n_kept == n_mem
            if same:
                for q in range(n_mem):
                    if kept[q] != members[q]:
                        same = False
                        break
            if same:
                break  # converged
            n_mem = n_kept
            members[:n_mem] = kept[:n_mem]
            r_line, a_line = _fit(x, y, rho, members, n_mem, r_line, a_line)
        n_pruned = _prune(x, y, rho, phi, members, n_mem, min_run, min_run, three_sigma_r, sigma, pruned, no_completed, 0)
        if n_pruned >= 0:
            n_mem = n_pruned
            members[:n_mem] = pruned[:n_mem]
            if n_mem < min_points:
                ref += k
                continue
            r_line, a_line = _fit(x, y, rho, members, n_mem, r_line, a_line)
        ref_position = remaining[ref]
        for q in range(n_mem):
            alive[members[q]] = False
            label[members[q]] = n_lines
        line_r[n_lines] = r_line
        line_a[n_lines] = a_line
        n_lines += 1
        nrem = 0
        for i in range(n):
            if alive[i]:
                remaining[nrem] = i
                nrem += 1
        ref = np.searchsorted(remaining[:nrem], ref_position)

    active = np.ones(n_lines, np.bool_)
    # The cost of the line set (mapping.cost): clutter is uniform over the scan's range,
    # a line and a segment each cost 2 log(n) (two parameters, each one of ~n values).
    log_clutter = math.log(rho.max())
    line_cost = 2.0 * math.log(n)
    if n_lines >= 2:
        _merge_lines(x, y, rho, label, line_r, line_a, active, n_lines, sigma, log_clutter, line_cost, buf)
    _reassign_lines(x, y, rho, label, line_r, line_a, active, n_lines, gate, min_points, buf)

    # The completion: each line gets the runs of unexplained readings in its prediction band
    # (collinear pieces beyond an occluder that a short piece's fit missed).
    completed = np.zeros(n, np.bool_)  # readings the completion gave to a line
    free = label < 0
    for li in range(n_lines):
        if not active[li]:
            continue
        mem = _members(label, li)
        count = _gather_band(x, y, free, line_r[li], line_a[li], mem, mem.size, gate, buf)
        n_kept, _unused = _long_runs(x, y, rho, phi, buf, count, COMPLETE_MIN_RUN, three_sigma_r, -1, -1, kept, seed)
        if n_kept == 0:
            continue
        union = np.empty(mem.size + n_kept, np.int64)
        a = b = 0
        for q in range(union.size):
            if b >= n_kept or (a < mem.size and mem[a] < kept[b]):
                union[q] = mem[a]
                a += 1
            else:
                union[q] = kept[b]
                b += 1
        n_union = union.size
        n_pruned = _prune(x, y, rho, phi, union, n_union, COMPLETE_MIN_RUN, min_run, three_sigma_r, sigma, pruned,
                          no_completed, 0)  # fmt: skip
        if n_pruned >= 0:
            union = pruned[:n_pruned].copy()
            n_union = n_pruned
        if n_union > mem.size:
            for q in range(mem.size):
                label[mem[q]] = -1
            for q in range(n_union):
                label[union[q]] = li
                if free[union[q]]:
                    completed[union[q]] = True
                free[union[q]] = False
            line_r[li], line_a[li] = _fit(x, y, rho, union, n_union, line_r[li], line_a[li])

    # The completion extends lines: readings near junctions may now have a nearer line, and
    # the moves can leave two pieces of one wall.
    _reassign_lines(x, y, rho, label, line_r, line_a, active, n_lines, gate, min_points, buf)
    if n_lines >= 2:
        _merge_lines(x, y, rho, label, line_r, line_a, active, n_lines, sigma, log_clutter, line_cost, buf)

    # Final fits, covariance and segments. A piece shorter than min_run survives only if the
    # completion gave it a reading: a piece found in the loop that the reassignment whittled
    # below min_run (a crossing wall's readings moved to that wall's line) is a remnant.
    out_label = np.full(n, -1, np.int64)
    out_r = np.empty(n_lines)
    out_a = np.empty(n_lines)
    out_cov = np.empty((n_lines, 2, 2))
    out_ends = np.empty((n_lines, 4))
    out_first = np.empty(n_lines, np.int64)
    seg_line = np.empty(n, np.int64)
    seg_lo = np.empty(n, np.int64)
    seg_hi = np.empty(n, np.int64)
    seg_ends = np.empty((n, 4))
    n_out = n_seg = 0
    for li in range(n_lines):
        if not active[li]:
            continue
        mem = _members(label, li)
        count = mem.size
        n_pruned = _prune(x, y, rho, phi, mem, count, min_run, min_run, three_sigma_r, sigma, pruned, completed,
                          COMPLETE_MIN_RUN)  # fmt: skip
        if n_pruned >= 0:
            mem = pruned[:n_pruned].copy()
            count = n_pruned
        if count > min_points:
            lo, hi = _trim_ends(x, y, rho, mem, count, min_points, gate)
            mem = mem[lo:hi].copy()
            count = hi - lo
        if count < min_points:
            continue
        line_r[li], line_a[li] = _fit(x, y, rho, mem, count, line_r[li], line_a[li])
        count, line_r[li], line_a[li] = _beam_test(x, y, rho, phi, mem, count, line_r[li], line_a[li], fs_margin,
                                                   min_points)  # fmt: skip
        if count < min_points:
            continue
        mem = mem[:count]
        w = _range_weights(x, y, rho, mem, count, line_r[li], line_a[li])
        r, a = _tls(x, y, mem, count, w)
        c, s = math.cos(a), math.sin(a)
        s0 = s1 = s2 = wss = 0.0
        along = np.empty(count)
        for q in range(count):
            i = mem[q]
            e = x[i] * c + y[i] * s - r
            tq = y[i] * c - x[i] * s
            along[q] = tq
            s0 += w[q]
            s1 += w[q] * tq
            s2 += w[q] * tq * tq
            wss += w[q] * e * e
        var = wss / (count - 2) if count > 2 else np.inf
        det = s0 * s2 - s1 * s1
        if det > 1e-300 * max(1.0, s0 * s2):
            out_cov[n_out, 0, 0] = var / det * s2
            out_cov[n_out, 0, 1] = var / det * s1
            out_cov[n_out, 1, 0] = var / det * s1
            out_cov[n_out, 1, 1] = var / det * s0
        else:
            out_cov[n_out] = np.inf
        orient = 1.0 if along[count - 1] >= along[0] else -1.0
        lo_t, hi_t = along.min(), along.max()
        ta, tb = (lo_t, hi_t) if orient > 0 else (hi_t, lo_t)
        fx, fy, dx, dy = r * c, r * s, -s, c
        out_r[n_out], out_a[n_out] = r, a
        out_ends[n_out, 0], out_ends[n_out, 1] = fx + ta * dx, fy + ta * dy
        out_ends[n_out, 2], out_ends[n_out, 3] = fx + tb * dx, fy + tb * dy
        out_first[n_out] = mem[0]
        seg_first = n_seg
        # Segments are what was observed: a segment ends where a ray between two of its
        # readings returned more than fs_margin off the line along the ray (beyond: seen
        # through; in front: not observed there); a reading of the line whose own ray is that
        # far off (at grazing incidence) stays on the line but in no segment. A piece of one
        # reading is no segment.
        start = -1
        for q in range(count + 1):
            close = q == count
            skip = False
            if not close:
                i = mem[q]
                skip = _unexplained(rho[i], phi[i], r, a, fs_margin)
                close = skip
                if start >= 0 and not skip:
                    for p in range(mem[q - 1] + 1, i):
                        if _unexplained(rho[p], phi[p], r, a, fs_margin):
                            close = True
                            break
            if close and start >= 0:
                lo, hi = _observed_ends(rho, phi, mem, along, start, q, r, a, fs_margin)
                if hi - lo >= 2 and _pays_for_itself(x, y, rho, mem[lo:hi], hi - lo, r, a, sigma, log_clutter,
                                                     line_cost):
                    lo_t, hi_t = along[lo:hi].min(), along[lo:hi].max()
                    ta, tb = (lo_t, hi_t) if orient > 0 else (hi_t, lo_t)
                    seg_line[n_seg], seg_lo[n_seg], seg_hi[n_seg] = n_out, lo, hi
                    seg_ends[n_seg, 0], seg_ends[n_seg, 1] = fx + ta * dx, fy + ta * dy
                    seg_ends[n_seg, 2], seg_ends[n_seg, 3] = fx + tb * dx, fy + tb * dy
                    n_seg += 1
                start = -1
            if q < count and not skip and start < 0:
                start = q
        if n_seg == seg_first or not _pays_for_itself(x, y, rho, mem, count, r, a, sigma, log_clutter,
                                                       line_cost * (1 + n_seg - seg_first)):
            n_seg = seg_first
            continue
        for q in range(count):
            out_label[mem[q]] = n_out
        n_out += 1
    return (
        out_label, out_r[:n_out], out_a[:n_out], out_cov[:n_out], out_ends[:n_out], out_first[:n_out],
        seg_line[:n_seg], seg_lo[:n_seg], seg_hi[:n_seg], seg_ends[:n_seg],
    )  # fmt: skip
