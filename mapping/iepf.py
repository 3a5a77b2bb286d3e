"""Iterative End Point Fit (IEPF), the split-and-merge baseline (WSAC paper, Algorithm 2).

1. Split: a set of scan-consecutive points is split at the point farthest from
   the chord joining its first and last points while that distance exceeds
   ``split_distance``; the farthest point starts the second set (Algorithm 2,
   step 2e).
2. Fit: every final set with at least ``min_split_points`` readings gets a TLS
   line; smaller sets (isolated outliers, slivers) are dropped.
3. Merge: neighbouring lines (consecutive in scan order) are merged while the
   TLS line of their union keeps every member within ``merge_distance`` (the
   classic split-and-merge criterion; it needs no noise model).
4. Lines: a merged set with at least ``min_points`` readings spanning at least
   ``min_length`` is a line, one segment from its first to its last reading;
   `mapping.extract_lines` then cuts it where rays show it was not observed.

Plain IEPF has no outlier handling: a spurious reading inside a wall splits it,
and what survives the merge is what it is. That is the point of the baseline.
The recursion runs over sets, never over points: each split is one vectorised
distance evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mapping._params import check_fields, shared_checks
from mapping.fit import LineFit, make_line
from mapping.line import Line

__all__ = ["IEPFParams", "BaselineParams", "extract_iepf", "split_at_farthest", "merge_neighbours", "valid_points",
           "moments", "fits_from_moments"]


@dataclass(frozen=True)
class BaselineParams:
    """The fields SMSM and IEPF share (``SMSMParams`` and `IEPFParams` add their own).

    sigma, min_range, min_points (after the merge), free_space_sigmas: as in `WSACParams`
        (same name, meaning, unit and default); each line is one segment from its first to
        its last reading until the free-space rule (:mod:`mapping.freespace`) cuts it.
    min_length: a line must span at least this from its first to its last reading, after the
        merge, metres (0.3).
    fit: the final fit, "tls" or "range" (range-noise WTLS, the maximum-likelihood line; see
        :func:`lines_from_groups`) ("tls").
    """

    sigma: float = 0.03
    min_range: float = 0.01
    min_points: int = 10
    min_length: float = 0.3
    free_space_sigmas: float = 5.0
    fit: str = "tls"

    def baseline_checks(self) -> list[tuple[str, bool, str]]:
        """The shared fields' checks, for `mapping._params.check_fields`."""
        return [*shared_checks(self), ("min_length", self.min_length >= 0, ">= 0 (metres)"),
                ("fit", self.fit in FIT_KINDS, f"one of {FIT_KINDS}")]


@dataclass(frozen=True)
class IEPFParams(BaselineParams):
    """Parameters of IEPF. Lengths in metres, counts in readings; defaults in parentheses.

    The fields shared with WSACParams and SMSMParams have the same name, meaning and default
    (``min_length`` is SMSM's). How the IEPF-specific defaults were chosen on the benchmark
    is in docs/tuning.md.

    The shared fields (sigma, min_range, min_points, min_length, free_space_sigmas, fit):
        `BaselineParams`; "tls" is the paper's Algorithm 2.
    split_distance: a set is split while its farthest point is more than this from the
        chord, metres (0.08).
    min_split_points: a set the split leaves needs at least this many readings to enter the
        merge; smaller ones (isolated outliers, slivers) are dropped (5).
    merge_distance: neighbouring lines merge while every member of the union is within this
        of the union's TLS line, metres (0.10; 0 disables the merge).
    """

    split_distance: float = 0.08
    min_split_points: int = 5
    merge_distance: float = 0.10

    def __post_init__(self) -> None:
        check_fields(self, [
            *self.baseline_checks(),
            ("split_distance", self.split_distance > 0, "> 0 (metres)"),
            ("min_split_points", isinstance(self.min_split_points, int) and self.min_split_points >= 2,
             "an int >= 2"),
            ("merge_distance", self.merge_distance >= 0, ">= 0 (metres)"),
        ])


def valid_points(ranges, angles, min_range: float = 0.0) -> tuple[np.ndarray, ...]:
    """(indices, x, y, angles) of the finite readings beyond ``min_range`` (m), in scan order."""
    r = np.asarray(ranges, dtype=float)
    a = np.asarray(angles, dtype=float)
    idx = np.flatnonzero(np.isfinite(r) & (r > min_range))
    return idx, r[idx] * np.cos(a[idx]), r[idx] * np.sin(a[idx]), a[idx]


def split_at_farthest(x: np.ndarray, y: np.ndarray, threshold: float, min_size: int = 1,
                      ranges: list[tuple[int, int]] | None = None) -> list[tuple[int, int]]:
    """IEPF's split of points (m, in scan order) into half-open ranges [lo, hi), in order.

    A range is split at its point farthest from the chord of its end points while that
    distance exceeds ``threshold`` (m); the farthest point starts the second part. Ranges
    shorter than ``min_size`` are not split further (they are dropped anyway). ``ranges``
    are the initial sets (default: all points as one). All ranges of one recursion level
    are processed in one vectorised pass, so the cost is a few numpy calls per level,
    not per set.
    """
    n = len(x)
    if ranges is None:
        ranges = [(0, n)] if n else []
    if not ranges:
        return []
    lo = np.array([r[0] for r in ranges], dtype=np.intp)
    hi = np.array([r[1] for r in ranges], dtype=np.intp)
    done_lo, done_hi = [], []
    while lo.size:
        size = hi - lo
        final = (size <= 2) | (size < min_size)
        if final.any():
            done_lo.append(lo[final])
            done_hi.append(hi[final])
            lo, hi, size = lo[~final], hi[~final], size[~final]
            if not lo.size:
                break
        offsets = np.concatenate([[0], np.cumsum(size)[:-1]])
        owner = np.repeat(np.arange(lo.size), size)
        pos = np.arange(int(size.sum())) - offsets[owner] + lo[owner]
        x0, y0 = x[lo], y[lo]
        dx, dy = x[hi - 1] - x0, y[hi - 1] - y0
        length = np.hypot(dx, dy)
        closed = length <= 1e-12
        px, py = x[pos] - x0[owner], y[pos] - y0[owner]
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.abs(dy[owner] * px - dx[owner] * py) / length[owner]
        if closed.any():  # a closed chord: distance to the end point
            c = closed[owner]
            d[c] = np.hypot(px[c], py[c])
        dmax = np.maximum.reduceat(d, offsets)
        hit = np.flatnonzero(d == dmax[owner])
        _, first = np.unique(owner[hit], return_index=True)
        k = pos[hit[first]]  # global position of each set's farthest point
        split = (dmax > threshold) & (k > lo)
        done_lo.append(lo[~split])
        done_hi.append(hi[~split])
        lo, hi, k = lo[split], hi[split], k[split]
        lo, hi = np.concatenate([lo, k]), np.concatenate([k, hi])
    all_lo = np.concatenate(done_lo)
    all_hi = np.concatenate(done_hi)
    order = np.argsort(all_lo, kind="stable")
    return list(zip(all_lo[order].tolist(), all_hi[order].tolist(), strict=True))


def moments(x: np.ndarray, y: np.ndarray, groups: list[np.ndarray],
            weights: np.ndarray | None = None) -> np.ndarray:
    """(k, 6) sums (n, Sx, Sy, Sxx, Syy, Sxy) of each group of positions into x, y (metres).

    ``weights``: one weight per position of the concatenated groups; the sums are then
    weighted (Sw, Swx, ...).
    """
    if not groups:
        return np.zeros((0, 6))
    sizes = np.array([len(g) for g in groups])
    allpos = np.concatenate(groups)
    xs, ys = x[allpos], y[allpos]
    cols = np.column_stack([np.ones(allpos.size), xs, ys, xs * xs, ys * ys, xs * ys])
    if weights is not None:
        cols *= weights[:, None]
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    return np.add.reduceat(cols, offsets, axis=0)


def fits_from_moments(m: np.ndarray, sigma: float | None = None, counts: np.ndarray | None = None):
    """TLS lines of groups from their sums (see :func:`moments`), vectorised.

    Returns (r m, alpha rad, covariance (k, 2, 2), rms m), identical to
    :func:`mapping.fit.fit_tls` on each group, or to :func:`mapping.fit.fit_wtls` when the
    sums are weighted and ``counts`` gives the number of points of each group (``sigma``:
    orthogonal noise of a point of weight 1, metres; None estimates it from the residuals
    with n - 2 degrees of freedom).
    """
    n, sx, sy, sxx, syy, sxy = m.T
    dof = (counts if counts is not None else n) - 2
    mx, my = sx / n, sy / n
    cxx, cyy, cxy = sxx - n * mx * mx, syy - n * my * my, sxy - n * mx * my
    alpha = 0.5 * np.arctan2(-2.0 * cxy, cyy - cxx)
    r = mx * np.cos(alpha) + my * np.sin(alpha)
    flip = r < 0
    r = np.abs(r)
    alpha = np.where(flip, alpha + np.pi, alpha)
    alpha = np.pi - np.mod(np.pi - alpha, 2 * np.pi)
    c, s = np.cos(alpha), np.sin(alpha)
    sse = np.maximum(c * c * cxx + s * s * cyy + 2 * c * s * cxy, 0.0)
    s1 = c * sy - s * sx
    s2 = c * c * syy + s * s * sxx - 2 * c * s * sxy
    with np.errstate(invalid="ignore", divide="ignore"):
        var = np.full(n.shape, sigma * sigma) if sigma is not None else np.where(dof > 0, sse / dof, np.inf)
        det = n * s2 - s1 * s1
        scale = np.where(det > 1e-300, var / det, np.inf)
        rms = np.sqrt(sse / n)
    cov = np.empty((len(n), 2, 2))
    cov[:, 0, 0] = scale * s2
    cov[:, 0, 1] = cov[:, 1, 0] = scale * s1
    cov[:, 1, 1] = scale * n
    return r, alpha, cov, rms


def _fit_one(m: np.ndarray, sigma: float | None):
    """:func:`fits_from_moments` for one group, in scalar arithmetic (faster).

    Returns (r, alpha, cov_rr, cov_ra, cov_aa).
    """
    n, sx, sy, sxx, syy, sxy = (float(v) for v in m)
    mx, my = sx / n, sy / n
    cxx, cyy, cxy = sxx - n * mx * mx, syy - n * my * my, sxy - n * mx * my
    alpha = 0.5 * math.atan2(-2.0 * cxy, cyy - cxx)
    r = mx * math.cos(alpha) + my * math.sin(alpha)
    if r < 0:
        r, alpha = -r, alpha + math.pi
    alpha = math.pi - (math.pi - alpha) % (2 * math.pi)
    c, s = math.cos(alpha), math.sin(alpha)
    sse = max(c * c * cxx + s * s * cyy + 2 * c * s * cxy, 0.0)
    s1 = c * sy - s * sx
    s2 = c * c * syy + s * s * sxx - 2 * c * s * sxy
    var = sigma * sigma if sigma is not None else (sse / (n - 2) if n > 2 else math.inf)
    det = n * s2 - s1 * s1
    scale = var / det if det > 1e-300 else math.inf
    return r, alpha, scale * s2, scale * s1, scale * n


def merge_neighbours(groups: list[np.ndarray], x: np.ndarray, y: np.ndarray,
                     distance: float) -> list[np.ndarray]:
    """Merge consecutive groups (arrays of positions into x, y) while the union's TLS line
    keeps every member within ``distance`` (m); greedy, in scan order."""
    if distance <= 0 or len(groups) < 2:
        return list(groups)
    mom = moments(x, y, groups)
    out = [groups[0]]
    current = mom[0]
    for g, m in zip(groups[1:], mom[1:], strict=True):
        union_m = current + m
        r, alpha = _fit_one(union_m, None)[:2]
        union = np.concatenate([out[-1], g])
        if np.max(np.abs(x[union] * math.cos(alpha) + y[union] * math.sin(alpha) - r)) <= distance:
            out[-1] = union
            current = union_m
        else:
            out.append(g)
            current = m
    return out


FIT_KINDS = ("tls", "range")


def lines_from_groups(groups, idx, x, y, phi, fit: str = "tls", min_points: int = 2,
                      min_length: float = 0.0) -> list[Line]:
    """A `Line` per group of positions (into idx/x/y/phi, in scan order), each one segment
    from its first to its last reading (`mapping.extract_lines`' free-space rule cuts it
    where rays show it was not observed).

    fit: "tls" (total least squares) or "range" (WTLS with the inverse variances of range
        noise, 1 / cos^2 of the beam-to-normal angle, capped at 100: the maximum-likelihood
        line for a range scanner, the same weighting WSAC's "range" fit uses).
    The covariance is the first-order one of :mod:`mapping.fit`, sigma estimated from the
    residuals. Groups with fewer than ``min_points`` readings or spanning less than
    ``min_length`` metres give no line.
    """
    groups = [g for g in groups if len(g) >= max(min_points, 2)]
    if not groups:
        return []
    r, alpha, cov, rms = fits_from_moments(moments(x, y, groups))
    if fit == "range":  # weights from the TLS line, then the weighted fit, all groups at once
        sizes = np.array([len(g) for g in groups])
        allpos = np.concatenate(groups)
        w = 1.0 / np.maximum(np.cos(phi[allpos] - np.repeat(alpha, sizes)) ** 2, 0.01)
        r, alpha, cov, rms = fits_from_moments(moments(x, y, groups, w), counts=sizes)
    lines = []
    for k, g in enumerate(groups):
        line_fit = LineFit(float(r[k]), float(alpha[k]), cov[k], float(rms[k]))
        line = make_line(x[g], y[g], idx[g], line_fit, gap=math.inf)
        if line.length >= min_length:
            lines.append(line)
    return lines


def extract_iepf(ranges, angles, params: IEPFParams | None = None, rng=None) -> list[Line]:
    """Lines of one scan by IEPF (``ranges`` m with NaN = no return, ``angles`` rad).

    ``rng`` is accepted for a uniform interface and unused: IEPF is deterministic.
    """
    params = params if params is not None else IEPFParams()
    idx, x, y, phi = valid_points(ranges, angles, params.min_range)
    parts = split_at_farthest(x, y, params.split_distance, params.min_split_points)
    groups = [np.arange(lo, hi) for lo, hi in parts if hi - lo >= params.min_split_points]
    groups = merge_neighbours(groups, x, y, params.merge_distance)
    return lines_from_groups(groups, idx, x, y, phi, params.fit, params.min_points, params.min_length)
