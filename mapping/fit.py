"""Line fits shared by every method: TLS, WTLS, their first-order covariance, the Cramer-Rao bound.

Lines are in Hesse normal form ``x cos(alpha) + y sin(alpha) = r`` (r metres >= 0,
alpha radians in (-pi, pi]); WSAC paper section 2.1, eqs. 3-6.

Covariance: the residual of a point is ``e = x cos(alpha) + y sin(alpha) - r``, with
Jacobian ``[-1, t]`` in (r, alpha), where ``t = -x sin(alpha) + y cos(alpha)`` is the
point's position along the line. A point whose orthogonal noise has variance
``s^2 / w`` gives the Gauss-Newton covariance ``s^2 (J^T W J)^-1``, which is the
first-order covariance of the (W)TLS estimate. ``s`` is the given sigma, or estimated
from the weighted residuals with n - 2 degrees of freedom.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mapping.line import Line, Segment

__all__ = [
    "LineFit",
    "fit_tls",
    "fit_wtls",
    "orthogonal_distance",
    "normalize",
    "make_line",
    "line_covariance",
    "cramer_rao_bound",
]

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, eq=False)
class LineFit:
    """A fitted line: r (m, >= 0), alpha (rad, (-pi, pi]), covariance 2x2 of (r, alpha), rms residual (m)."""

    r: float
    alpha: float
    covariance: np.ndarray
    rms: float


def normalize(r: float, alpha: float) -> tuple[float, float]:
    """The same line with r >= 0 and alpha in (-pi, pi]."""
    if r < 0:
        r, alpha = -r, alpha + math.pi
    alpha = math.pi - (math.pi - alpha) % _TWO_PI
    return float(r), float(alpha)


def orthogonal_distance(x, y, r: float, alpha: float) -> np.ndarray:
    """Signed orthogonal distance (m) of points (m) to the line (r m, alpha rad); positive on the far side."""
    return np.asarray(x) * math.cos(alpha) + np.asarray(y) * math.sin(alpha) - r


def tls_params(x: np.ndarray, y: np.ndarray, w: np.ndarray | None = None) -> tuple[float, float]:
    """(r, alpha) of the (weighted) total-least-squares line; no covariance (the fast path)."""
    if w is None:
        sw = float(x.size)
        sx, sy = float(x.sum()), float(y.sum())
        sxx, syy, sxy = float(x @ x), float(y @ y), float(x @ y)
    else:
        sw = float(w.sum())
        wx, wy = w * x, w * y
        sx, sy = float(wx.sum()), float(wy.sum())
        sxx, syy, sxy = float(wx @ x), float(wy @ y), float(wx @ y)
    mx, my = sx / sw, sy / sw
    # Centred second moments; coordinates are metres within tens of metres, so the
    # cancellation costs at most ~1e-10 relative here.
    cxx, cyy, cxy = sxx - sx * mx, syy - sy * my, sxy - sx * my
    alpha = 0.5 * math.atan2(-2.0 * cxy, cyy - cxx)
    return normalize(mx * math.cos(alpha) + my * math.sin(alpha), alpha)


def line_covariance(
    x: np.ndarray, y: np.ndarray, r: float, alpha: float, w: np.ndarray | None = None, sigma: float | None = None
) -> tuple[np.ndarray, float]:
    """First-order covariance of (r, alpha) and the (weighted) rms residual, metres.

    ``w`` are relative inverse variances of the points' orthogonal noise (None = all 1);
    ``sigma`` the orthogonal noise of a point of weight 1 (None = estimated from the residuals).
    """
    c, s = math.cos(alpha), math.sin(alpha)
    e = x * c + y * s - r
    t = y * c - x * s
    n = len(x)
    if w is None:
        s0, s1, s2 = float(n), float(t.sum()), float(t @ t)
        wss = float(e @ e)
        rms = math.sqrt(wss / n)
    else:
        wt = w * t
        s0, s1, s2 = float(w.sum()), float(wt.sum()), float(wt @ t)
        wss = float((w * e) @ e)
        rms = math.sqrt(wss / s0)
    var = sigma * sigma if sigma is not None else (wss / (n - 2) if n > 2 else math.inf)
    det = s0 * s2 - s1 * s1
    if not det > 1e-300 * max(1.0, s0 * s2):
        return np.full((2, 2), np.inf), rms
    # Inverse of J^T W J = [[s0, -s1], [-s1, s2]].
    cov = (var / det) * np.array([[s2, s1], [s1, s0]])
    return cov, rms


def _check_points(x, y, w=None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.shape != y.shape:
        raise ValueError(f"x and y must have the same length, got {x.size} and {y.size}")
    if x.size < 2:
        raise ValueError(f"a line fit needs at least 2 points, got {x.size}")
    if w is not None:
        w = np.asarray(w, dtype=float).ravel()
        if w.shape != x.shape:
            raise ValueError(f"weights must have the length of x ({x.size}), got {w.size}")
        if np.any(w < 0) or not np.any(w > 0):
            raise ValueError("weights must be >= 0 and not all 0")
    return x, y, w


def fit_tls(x, y, sigma: float | None = None) -> LineFit:
    """Total-least-squares line through points (m), with its first-order covariance.

    ``sigma``: orthogonal noise of the points, metres; None estimates it from the residuals.
    """
    x, y, _ = _check_points(x, y)
    r, alpha = tls_params(x, y)
    cov, rms = line_covariance(x, y, r, alpha, sigma=sigma)
    return LineFit(r, alpha, cov, rms)


def fit_wtls(x, y, w, sigma: float | None = None) -> LineFit:
    """Weighted total-least-squares line (weights ``w`` >= 0, eq. 4 of the paper), with covariance.

    The weights are read as relative inverse variances of the points' orthogonal noise:
    a point of weight ``w`` has orthogonal standard deviation ``sigma / sqrt(w)``
    (``sigma`` None: estimated from the weighted residuals).
    """
    x, y, w = _check_points(x, y, w)
    r, alpha = tls_params(x, y, w)
    cov, rms = line_covariance(x, y, r, alpha, w=w, sigma=sigma)
    return LineFit(r, alpha, cov, rms)


def cramer_rao_bound(x, y, sigma: float) -> np.ndarray:
    """Cramer-Rao bound (2x2 covariance of r m, alpha rad) for a line seen by a range scanner.

    ``x, y``: the true, noiseless points (m) where the beams hit the line, in the scanner's
    frame (the scanner at the origin); ``sigma``: the range noise along each beam, metres.
    A reading's orthogonal offset from the line then has standard deviation
    ``sigma |cos(theta)|``, theta the angle between the beam and the line's normal, and the
    Fisher information is ``sum_i [1, -t_i]^T [1, -t_i] / (sigma cos(theta_i))^2``.
    """
    x, y, _ = _check_points(x, y)
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0 (metres), got {sigma}")
    r, alpha = tls_params(x, y)
    theta = np.arctan2(y, x) - alpha
    w = 1.0 / np.maximum(np.cos(theta) ** 2, 1e-12)
    cov, _ = line_covariance(x, y, r, alpha, w=w, sigma=sigma)
    return cov


def make_line(
    x,
    y,
    indices,
    fit: LineFit,
    gap: float = 0.25,
    max_index_gap: int = 6,
    max_step: float | None = None,
) -> Line:
    """Build a `Line` from its member points (m), their scan indices (scan order) and its fit.

    The line is split into segments where consecutive members are more than
    ``max_index_gap`` scan indices apart AND more than ``gap`` metres apart along the
    line: a door or an occluder, not a few spurious readings in between; and, if
    ``max_step`` (metres) is given, wherever consecutive members are more than that apart.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    indices = np.asarray(indices, dtype=np.intp)
    c, s = math.cos(fit.alpha), math.sin(fit.alpha)
    t = y * c - x * s  # position along the line, metres
    direction = np.array([-s, c])
    foot = np.array([fit.r * c, fit.r * s])
    orient = 1.0 if t[-1] >= t[0] else -1.0  # start = the side of the first reading in scan order

    def ends(tt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = float(tt.min()), float(tt.max())
        a, b = (lo, hi) if orient > 0 else (hi, lo)
        return foot + a * direction, foot + b * direction

    step = np.abs(np.diff(t))
    split = (np.diff(indices) > max_index_gap) & (step > gap)
    if max_step is not None:
        split |= step > max_step
    cuts = np.flatnonzero(split) + 1
    bounds = np.concatenate([[0], cuts, [len(indices)]])
    segments = []
    for i0, i1 in zip(bounds[:-1], bounds[1:], strict=True):
        a, b = ends(t[i0:i1])
        segments.append(Segment(start=a, end=b, indices=indices[i0:i1]))
    start, end = ends(t)
    return Line(
        r=fit.r,
        alpha=fit.alpha,
        indices=indices,
        start=start,
        end=end,
        covariance=fit.covariance,
        n_points=int(len(indices)),
        segments=tuple(segments),
    )
