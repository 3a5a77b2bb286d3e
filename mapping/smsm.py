"""Split-and-Merge Split-and-Merge (SMSM), the paper's baseline (Borges and Aldon 2004).

G. A. Borges and M.-J. Aldon, "Line extraction in 2D range images for mobile
robotics", J. Intelligent and Robotic Systems 40, 2004; WSAC paper section 2.2.

1. Clusters: the adaptive breakpoint detector (:mod:`mapping.breakpoints`) splits
   the finite readings into runs; runs shorter than ``min_cluster_points`` are
   dropped as outliers.
2. Cluster merge: consecutive surviving clusters whose facing end points are
   closer than ``cluster_merge_distance`` are joined (a spurious reading dropped
   in step 1 no longer cuts its wall in two).
3. Split: IEPF (:func:`mapping.iepf.split_at_farthest`) inside every cluster;
   final sets with fewer than ``min_split_points`` readings are dropped.
4. Fit: TLS with first-order covariance per set.
5. Collinear merge: any two lines (not only neighbours: a door or an occluder
   may separate the pieces of one wall) whose (r, alpha) agree under their fit
   covariances (orthogonal noise ``sigma``), d^T (C_1 + C_2)^-1 d <= ``merge_chi2``
   with d = (dr, dalpha), are merged, closest pair first, and refitted, until no
   pair passes. The union's TLS line must also keep its members within
   ``merge_max_residual``, which stops a long, precise line from absorbing a
   short, vague one that only agrees within the short one's wide covariance.
6. Lines: a merged set with at least ``min_points`` readings spanning at least
   ``min_length`` is a line, one segment from its first to its last reading;
   `mapping.extract_lines` then cuts it where rays show it was not observed.

Vectorised numpy: clusters and splits work on index ranges, the pairwise test
on all pairs at once; Python loops run over clusters, sets and merges only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mapping._params import check_fields
from mapping.breakpoints import BreakpointParams, adaptive_breakpoints
from mapping.iepf import (
    BaselineParams,
    _fit_one,
    fits_from_moments,
    lines_from_groups,
    moments,
    split_at_farthest,
    valid_points,
)
from mapping.line import Line

__all__ = ["SMSMParams", "extract_smsm", "clusters", "merge_collinear"]


@dataclass(frozen=True)
class SMSMParams(BaselineParams):
    """Parameters of SMSM. Lengths in metres, counts in readings; defaults in parentheses.

    The fields shared with WSACParams and IEPFParams have the same name, meaning and default
    (``min_length`` is IEPF's), and the same fit choices, so the comparison measures the
    segmentation, not a post-filter. How the SMSM-specific defaults were chosen on the
    benchmark is in docs/tuning.md.

    The shared fields (sigma, min_range, min_points, min_length, free_space_sigmas, fit):
        `mapping.iepf.BaselineParams`. SMSM's collinearity test takes ``sigma`` as the
        orthogonal noise of the fit covariances (an upper bound of its orthogonal part;
        estimating it from each fit's residuals makes short pieces overconfident).
    breakpoints: the adaptive breakpoint detector (lambda 10 deg as Borges and Aldon,
        sigma_r 0.03 m, the LMS2xx's range noise).
    min_cluster_points: clusters with fewer readings are outliers (2: a spurious reading is
        a cluster of one).
    cluster_merge_distance: consecutive clusters whose facing end points are closer than
        this merge, metres (1.0: on far walls beams are up to 0.25 m apart).
    split_distance: IEPF's threshold inside a cluster, metres (0.12 = 4 sigma).
    min_split_points: a set the split leaves needs at least this many readings to enter the
        collinear merge (3).
    merge_chi2: chi-square (2 dof) gate of the collinearity test on (r, alpha) (13.8, the
        99.9 % quantile).
    merge_max_residual: the merged line must keep every member within this, metres (0.15, 5 sigma).
    """

    breakpoints: BreakpointParams = field(
        default_factory=lambda: BreakpointParams(lambda_angle=math.radians(10.0), sigma_r=0.03))
    min_cluster_points: int = 2
    cluster_merge_distance: float = 1.0
    split_distance: float = 0.12
    min_split_points: int = 3
    merge_chi2: float = 13.8
    merge_max_residual: float = 0.15

    def __post_init__(self) -> None:
        check_fields(self, [
            *self.baseline_checks(),
            ("min_cluster_points", self.min_cluster_points >= 1, ">= 1"),
            ("cluster_merge_distance", self.cluster_merge_distance >= 0, ">= 0 (metres)"),
            ("split_distance", self.split_distance > 0, "> 0 (metres)"),
            ("min_split_points", isinstance(self.min_split_points, int) and self.min_split_points >= 2,
             "an int >= 2"),
            ("merge_chi2", self.merge_chi2 >= 0, ">= 0"),
        ])


def clusters(ranges_valid: np.ndarray, angles_valid: np.ndarray, x: np.ndarray, y: np.ndarray,
             params: SMSMParams) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Steps 1-2 on the valid readings (arrays in scan order).

    Returns (kept, ranges): ``kept`` the positions of the readings in surviving clusters,
    ``ranges`` half-open [lo, hi) ranges of positions into ``kept``, one per merged cluster,
    in scan order. The readings of dropped clusters are not in ``kept``, so a merged
    cluster does not take back the outliers that separated its parts.
    """
    n = len(x)
    if n == 0:
        return np.zeros(0, dtype=np.intp), []
    starts = np.flatnonzero(adaptive_breakpoints(ranges_valid, angles_valid, params.breakpoints))
    ends = np.append(starts[1:], n)
    keep = (ends - starts) >= params.min_cluster_points
    starts, ends = starts[keep], ends[keep]
    if starts.size == 0:
        return np.zeros(0, dtype=np.intp), []
    sizes = ends - starts
    kept = np.repeat(ends - np.cumsum(sizes), sizes) + np.arange(int(sizes.sum()))
    # Gap between the last point of one cluster and the first of the next.
    gap = np.hypot(x[starts[1:]] - x[ends[:-1] - 1], y[starts[1:]] - y[ends[:-1] - 1])
    join = gap < params.cluster_merge_distance
    bounds = np.concatenate([[0], np.cumsum(sizes)])
    first = np.flatnonzero(np.concatenate([[True], ~join]))
    lo = bounds[first]
    hi = np.append(bounds[first[1:]], bounds[-1])
    return kept, list(zip(lo.tolist(), hi.tolist(), strict=True))


def _chi2(r, alpha, crr, cra, caa, r0, a0, c0rr, c0ra, c0aa) -> np.ndarray:
    """Mahalanobis distance^2 of (r, alpha) between lines (arrays, broadcast) and line(s) 0."""
    dr = r - r0
    da = np.pi - np.mod(np.pi - (alpha - a0), 2 * np.pi)
    a, b, d = crr + c0rr, cra + c0ra, caa + c0aa
    det = a * d - b * b
    chi2 = (d * dr * dr - 2 * b * dr * da + a * da * da) / det
    chi2[~(det > 0) | ~np.isfinite(chi2)] = np.inf
    return chi2


def merge_collinear(groups: list[np.ndarray], x: np.ndarray, y: np.ndarray, chi2_gate: float,
                    max_residual: float, sigma: float | None) -> list[np.ndarray]:
    """Step 5: merge groups (positions into x, y) whose TLS lines are collinear.

    The test uses each fit's first-order covariance with orthogonal noise ``sigma`` (m; the
    sensor's range noise, so that a short piece's covariance is not made overconfident by a
    lucky residual; None estimates it from the residuals). Closest pair first; the union is refitted from summed
    moments and its row of the chi-square matrix recomputed, until no pair passes.
    """
    k = len(groups)
    if k < 2:
        return list(groups)
    cap = 2 * k
    mom = np.zeros((cap, 6))
    mom[:k] = moments(x, y, groups)
    members: list[np.ndarray | None] = list(groups) + [None] * k
    alive = np.zeros(cap, dtype=bool)
    alive[:k] = True
    r, alpha = np.zeros(cap), np.zeros(cap)
    crr, cra, caa = np.ones(cap), np.zeros(cap), np.ones(cap)
    r[:k], alpha[:k], cov, _ = fits_from_moments(mom[:k], sigma)
    crr[:k], cra[:k], caa[:k] = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    chi2 = np.full((cap, cap), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        chi2[:k, :k] = _chi2(r[:k], alpha[:k], crr[:k], cra[:k], caa[:k], r[:k, None], alpha[:k, None],
                             crr[:k, None], cra[:k, None], caa[:k, None])
    np.fill_diagonal(chi2, np.inf)
    top = k
    while True:
        flat = int(np.argmin(chi2))
        i, j = divmod(flat, cap)
        if not chi2[i, j] <= chi2_gate:
            break
        m = mom[i] + mom[j]
        fit = _fit_one(m, sigma)
        union = np.sort(np.concatenate([members[i], members[j]]))
        resid = np.abs(x[union] * math.cos(fit[1]) + y[union] * math.sin(fit[1]) - fit[0])
        if resid.max() > max_residual:
            chi2[i, j] = chi2[j, i] = np.inf
            continue
        alive[i] = alive[j] = False
        chi2[i, :] = chi2[j, :] = np.inf
        chi2[:, i] = chi2[:, j] = np.inf
        members[i] = members[j] = None
        u = top
        top += 1
        mom[u] = m
        members[u] = union
        alive[u] = True
        r[u], alpha[u], crr[u], cra[u], caa[u] = fit
        with np.errstate(divide="ignore", invalid="ignore"):
            row = _chi2(r[:u], alpha[:u], crr[:u], cra[:u], caa[:u], *fit)
        row[~alive[:u]] = np.inf
        chi2[u, :u] = row
        chi2[:u, u] = row
    out = [members[i] for i in np.flatnonzero(alive)]
    out.sort(key=lambda g: int(g[0]))
    return out


def extract_smsm(ranges, angles, params: SMSMParams | None = None, rng=None) -> list[Line]:
    """Lines of one scan by SMSM (``ranges`` m with NaN = no return, ``angles`` rad).

    ``rng`` is accepted for a uniform interface and unused: SMSM is deterministic.
    """
    params = params if params is not None else SMSMParams()
    idx, x, y, phi = valid_points(ranges, angles, params.min_range)
    r_valid = np.asarray(ranges, dtype=float)[idx]
    kept, ranges = clusters(r_valid, phi, x, y, params)
    parts = split_at_farthest(x[kept], y[kept], params.split_distance, params.min_split_points, ranges)
    groups = [kept[lo:hi] for lo, hi in parts if hi - lo >= params.min_split_points]
    groups = merge_collinear(groups, x, y, params.merge_chi2, params.merge_max_residual, params.sigma)
    return lines_from_groups(groups, idx, x, y, phi, params.fit, params.min_points, params.min_length)
