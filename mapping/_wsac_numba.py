"""The compiled WSAC backend: the same algorithm as `mapping.wsac`'s numpy path, step by step.

Used when numba is importable and ``WSACParams.backend`` is "auto" or "numba". It
consumes the very same random draws and makes the same decisions as the numpy path
(tests/test_wsac.py checks that both give the same lines), but runs as one compiled
function per scan: the per-scan cost is then no longer the ~2 us overhead of each of
the ~2000 small numpy operations the numpy path needs.

Readings are positions 0..n-1 into the scan's valid readings; a line's readings are
the positions whose ``label`` is its number, so they are always in scan order.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

FIT_CODES = {"tls": 0, "wtls": 1, "range": 2}


@njit(cache=True)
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


@njit(cache=True)
def _normalize(r, alpha):
    if r < 0:
        r = -r
        alpha = alpha + math.pi
    alpha = math.pi - (math.pi - alpha) % (2.0 * math.pi)
    return r, alpha


@njit(cache=True)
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


@njit(cache=True)
def _weights(x, y, rho, mem, count, kind, r, alpha, gate):
    ca, sa = math.cos(alpha), math.sin(alpha)
    w = np.empty(count)
    for q in range(count):
        i = mem[q]
        if kind == 1:
            e = (x[i] * ca + y[i] * sa - r) * (1.0 / gate)
            w[q] = max(1.0 - e * e, 0.0) + 1e-9
        else:
            ci = (x[i] * ca + y[i] * sa) / rho[i]
            w[q] = 1.0 / max(ci * ci, 0.1)
    return w


@njit(cache=True)
def _fit(x, y, rho, mem, count, kind, r, alpha, gate):
    if kind == 0:
        return _tls(x, y, mem, count, np.empty(0))
    return _tls(x, y, mem, count, _weights(x, y, rho, mem, count, kind, r, alpha, gate))


@njit(cache=True)
def _gather(x, y, alive, nx, ny, nc, tol, out):
    count = 0
    for i in range(x.size):
        if alive[i] and abs(x[i] * nx + y[i] * ny + nc) < tol:
            out[count] = i
            count += 1
    return count


@njit(cache=True)
def _gather_band(x, y, alive, r, alpha, fitted, n_fitted, gate, max_band2, out):
    """Mirror of `_Scan.gather_band`."""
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


@njit(cache=True)
def _long_runs(x, y, rho, phi, mem, count, min_run, lam, three_sigma_r, lo, hi, kept, seed):
    """Keep the runs of >= min_run readings (adaptive breakpoints); seed = kept runs overlapping [lo, hi]."""
    n_kept = n_seed = 0
    start = 0
    for q in range(1, count + 1):
        brk = True
        if q < count:
            a, b = mem[q - 1], mem[q]
            dphi = abs(phi[b] - phi[a])
            dx, dy = x[b] - x[a], y[b] - y[a]
            if dphi < lam:
                d_max = rho[a] * math.sin(dphi) / math.sin(lam - dphi) + three_sigma_r
                brk = dx * dx + dy * dy > d_max * d_max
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


@njit(cache=True)
def _prune(x, y, scan_index, mem, count, r, alpha, min_run, gap, gap_readings, max_step, sigma, max_band2, keep_out,
           completed, completed_min_run):
    """Mirror of `_Scan.prune_pieces`: writes the kept members to keep_out, returns their count (-1: all kept).

    ``completed``: per reading of the scan, given by the completion (empty: none);
    ``completed_min_run``: the shortest piece kept when it holds such a reading.
    """
    ca, sa = math.cos(alpha), math.sin(alpha)
    n_cut = 0
    for q in range(1, count):
        a, b = mem[q - 1], mem[q]
        step = abs((y[b] * ca - x[b] * sa) - (y[a] * ca - x[a] * sa))
        if (scan_index[b] - scan_index[a] > gap_readings and step > gap) or step > max_step:
            n_cut += 1
    if n_cut == 0:
        return -1
    bounds = np.empty(n_cut + 2, np.int64)
    bounds[0] = 0
    p = 1
    for q in range(1, count):
        a, b = mem[q - 1], mem[q]
        step = abs((y[b] * ca - x[b] * sa) - (y[a] * ca - x[a] * sa))
        if (scan_index[b] - scan_index[a] > gap_readings and step > gap) or step > max_step:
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


@njit(cache=True)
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


@njit(cache=True)
def _reassign_lines(x, y, rho, label, line_r, line_a, active, n_lines, gate, gap, min_points, kind, junction_core, buf):
    """Mirror of `_reassign`: each reading to the nearest line that reaches it (in place)."""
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
        if junction_core:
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
                    core_r[li], core_a[li] = _fit(x, y, rho, buf, n_core, kind, line_r[li], line_a[li], gate)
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
                line_r[li], line_a[li] = _fit(x, y, rho, mem, mem.size, kind, line_r[li], line_a[li], gate)


@njit(cache=True)
def _merge_lines(x, y, rho, label, line_r, line_a, active, n_lines, kind, gate, limit, merge_angle, merge_offset, buf):
    """Mirror of `_merge_collinear`: merges line j into line i in place (label, line_r/a, active)."""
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
            da = (ai - aj) - 2 * math.pi * round((ai - aj) / (2 * math.pi))
            if abs(da) > merge_angle or abs(ri - rj) > merge_offset:
                j += 1
                continue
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
            r, a = _fit(x, y, rho, buf, n_u, kind, ri if big else rj, ai if big else aj, gate)
            ca, sa = math.cos(a), math.sin(a)
            in_i = in_j = 0
            for p in range(n):
                if label[p] == i or label[p] == j:
                    inside = abs(x[p] * ca + y[p] * sa - r) < limit
                    if label[p] == i:
                        in_i += inside
                    else:
                        in_j += inside
            if in_i / n_i < 0.9 or in_j / n_j < 0.9:
                j += 1
                continue
            for p in range(n):
                if label[p] == j:
                    label[p] = i
            line_r[i], line_a[i] = r, a
            active[j] = False
            j = i + 1
        i += 1


@njit(cache=True)
def _end_outlier(x, y, rho, mem, lo, hi, end, z2sigma2):
    """Mirror of `_Scan.end_outlier`: is reading mem[end] off the TLS line of mem[lo:hi] without it?"""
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


@njit(cache=True)
def _trim_ends(x, y, rho, mem, count, min_points, end_sigma, sigma, max_trim):
    """Mirror of `_Scan.trim_ends`: (lo, hi) of the members kept."""
    lo, hi = 0, count
    z2sigma2 = end_sigma * end_sigma * sigma * sigma
    for _ in range(max_trim):
        if hi - lo <= min_points or not _end_outlier(x, y, rho, mem, lo, hi, lo, z2sigma2):
            break
        lo += 1
    for _ in range(max_trim):
        if hi - lo <= min_points or not _end_outlier(x, y, rho, mem, lo, hi, hi - 1, z2sigma2):
            break
        hi -= 1
    return lo, hi


@njit(cache=True)
def wsac_kernel(
    x, y, rho, phi, scan_index, draws, pair_i, pair_j,
    c_l, k_d, k, c_min, t, first_gather, gate, min_run, min_points, refit_iterations, kind,
    lam, three_sigma_r, gap, gap_readings, max_step, sigma, merge_sigma, min_length, max_alpha_std, complete, complete_min_run, max_band2,
    band_regather, junction_core, merge_angle, merge_offset, merge_again, end_sigma, max_trim,
):  # fmt: skip
    """The whole of WSAC for one scan. Returns (label, r, alpha, cov, ends, seg_line, seg_lo, seg_hi, seg_ends)."""
    n = x.size
    n_pairs = pair_i.size
    n_draws, m = draws.shape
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
        count = _gather(x, y, alive, best_nx, best_ny, best_nc, first_gather, buf)
        n_kept, n_seed = _long_runs(x, y, rho, phi, buf, count, min_run, lam, three_sigma_r, lo, hi, kept, seed)
        if n_kept < min_points or n_seed < 2:
            ref += k
            continue
        n_mem = n_kept
        members[:n_mem] = kept[:n_mem]
        r_line, a_line = _tls(x, y, seed, n_seed, np.empty(0))
        for it in range(refit_iterations):
            if band_regather:
                if it == 0:
                    count = _gather_band(x, y, alive, r_line, a_line, seed, n_seed, gate, max_band2, buf)
                else:
                    count = _gather_band(x, y, alive, r_line, a_line, members, n_mem, gate, max_band2, buf)
            else:
                ca, sa = math.cos(a_line), math.sin(a_line)
                count = _gather(x, y, alive, ca, sa, -r_line, gate, buf)
            n_kept, _unused = _long_runs(x, y, rho, phi, buf, count, min_run, lam, three_sigma_r, -1, -1, kept, seed)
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
            r_line, a_line = _fit(x, y, rho, members, n_mem, kind, r_line, a_line, gate)
        n_pruned = _prune(x, y, scan_index, members, n_mem, r_line, a_line, min_run, gap, gap_readings, max_step, sigma,
                          max_band2, pruned, no_completed, 0)  # fmt: skip
        if n_pruned >= 0:
            n_mem = n_pruned
            members[:n_mem] = pruned[:n_mem]
            if n_mem < min_points:
                ref += k
                continue
            r_line, a_line = _fit(x, y, rho, members, n_mem, kind, r_line, a_line, gate)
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
    # Merge collinear lines (mirror of `_merge_collinear`).
    if merge_sigma > 0 and n_lines >= 2:
        _merge_lines(x, y, rho, label, line_r, line_a, active, n_lines, kind, gate, merge_sigma * sigma, merge_angle,
                     merge_offset, buf)  # fmt: skip

    # Reassign readings to the nearest line that reaches them (mirror of `_reassign`).
    _reassign_lines(x, y, rho, label, line_r, line_a, active, n_lines, gate, gap, min_points, kind, junction_core, buf)

    # Complete the lines with runs of unexplained readings in their prediction band (mirror of `_complete`).
    completed = np.zeros(n, np.bool_)  # readings the completion gave to a line
    if complete:
        free = label < 0
        for li in range(n_lines):
            if not active[li]:
                continue
            mem = _members(label, li)
            count = _gather_band(x, y, free, line_r[li], line_a[li], mem, mem.size, gate, max_band2, buf)
            n_kept, _unused = _long_runs(x, y, rho, phi, buf, count, complete_min_run, lam, three_sigma_r, -1, -1,
                                         kept, seed)  # fmt: skip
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
            n_pruned = _prune(x, y, scan_index, union, n_union, line_r[li], line_a[li], complete_min_run, gap, gap_readings,
                              max_step, sigma, max_band2, pruned, no_completed, 0)  # fmt: skip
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
                line_r[li], line_a[li] = _fit(x, y, rho, union, n_union, kind, line_r[li], line_a[li], gate)

    if complete:  # the completion extends lines: readings near junctions may now have a nearer line
        _reassign_lines(x, y, rho, label, line_r, line_a, active, n_lines, gate, gap, min_points, kind, junction_core,
                        buf)  # fmt: skip
    if merge_sigma > 0 and n_lines >= 2 and merge_again:  # the moves can leave two pieces of one wall
        _merge_lines(x, y, rho, label, line_r, line_a, active, n_lines, kind, gate, merge_sigma * sigma, merge_angle,
                     merge_offset, buf)  # fmt: skip

    # Final fits, covariance and segments (mirror of the numpy path's last loop and `make_line`).
    # A piece shorter than min_run survives only if the completion gave it a reading: a piece
    # found in the loop that the reassignment whittled below min_run (a crossing wall's
    # readings moved to that wall's line) is a remnant, not a collinear piece.
    final_completed = completed if complete else no_completed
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
        n_pruned = _prune(x, y, scan_index, mem, count, line_r[li], line_a[li], min_run, gap, gap_readings,
                          max_step, sigma, max_band2, pruned, final_completed, complete_min_run)  # fmt: skip
        if n_pruned >= 0:
            mem = pruned[:n_pruned].copy()
            count = n_pruned
        if end_sigma > 0 and count > min_points:
            lo, hi = _trim_ends(x, y, rho, mem, count, min_points, end_sigma, sigma, max_trim)
            mem = mem[lo:hi].copy()
            count = hi - lo
        if count < min_points:
            continue
        weighted = kind != 0
        w = _weights(x, y, rho, mem, count, kind, line_r[li], line_a[li], gate) if weighted else np.ones(count)
        r, a = _tls(x, y, mem, count, w if weighted else np.empty(0))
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
        orient = 1.0 if along[count - 1] >= along[0] else -1.0
        lo_t, hi_t = along.min(), along.max()
        ta, tb = (lo_t, hi_t) if orient > 0 else (hi_t, lo_t)
        fx, fy, dx, dy = r * c, r * s, -s, c
        if math.hypot((tb - ta) * dx, (tb - ta) * dy) < min_length:
            continue
        if not (det > 1e-300 * max(1.0, s0 * s2) and var / det * s0 <= max_alpha_std * max_alpha_std):
            continue  # orientation not determined (mirror of the numpy path)
        if det > 1e-300 * max(1.0, s0 * s2):
            out_cov[n_out, 0, 0] = var / det * s2
            out_cov[n_out, 0, 1] = var / det * s1
            out_cov[n_out, 1, 0] = var / det * s1
            out_cov[n_out, 1, 1] = var / det * s0
        else:
            out_cov[n_out] = np.inf
        out_r[n_out], out_a[n_out] = r, a
        out_ends[n_out, 0], out_ends[n_out, 1] = fx + ta * dx, fy + ta * dy
        out_ends[n_out, 2], out_ends[n_out, 3] = fx + tb * dx, fy + tb * dy
        out_first[n_out] = scan_index[mem[0]]
        start = 0
        for q in range(1, count + 1):
            cut = q == count
            if not cut:
                step = abs(along[q] - along[q - 1])
                cut = (scan_index[mem[q]] - scan_index[mem[q - 1]] > gap_readings and step > gap) or step > max_step
            if cut:
                lo_t, hi_t = along[start:q].min(), along[start:q].max()
                ta, tb = (lo_t, hi_t) if orient > 0 else (hi_t, lo_t)
                seg_line[n_seg], seg_lo[n_seg], seg_hi[n_seg] = n_out, start, q
                seg_ends[n_seg, 0], seg_ends[n_seg, 1] = fx + ta * dx, fy + ta * dy
                seg_ends[n_seg, 2], seg_ends[n_seg, 3] = fx + tb * dx, fy + tb * dy
                n_seg += 1
                start = q
        for q in range(count):
            out_label[mem[q]] = n_out
        n_out += 1
    return (
        out_label, out_r[:n_out], out_a[:n_out], out_cov[:n_out], out_ends[:n_out], out_first[:n_out],
        seg_line[:n_seg], seg_lo[:n_seg], seg_hi[:n_seg], seg_ends[:n_seg],
    )  # fmt: skip
