"""Dense refinement of a motion between two consecutive scans of one sensor: point-to-line
matching of the raw readings with projective association, fused with a prior.

    earlier = dense_scan(prev_ranges, prev_angles)     # each scan once: the later one is
    later = dense_scan(ranges, angles)                 # the next step's reference
    motion = refine_motion(earlier, later, prior=(x, y, theta), prior_covariance=cov)

The earlier scan's readings are points; where a beam and its ``window`` neighbours on
either side lie on one surface, their centroid and normal (the scatter's weakest axis) are
that beam's piece of surface. Each iteration moves the later scan's readings
into the earlier frame by the current pose, looks up the earlier beam at each one's bearing
(the beams are evenly spaced, so this is an index: O(N), no search tree), and takes the
point-to-line distance to that beam's piece of surface. Gauss-Newton on those
distances with a Cauchy weight, fused with the prior (MAP), gives the pose and its
covariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mapping.line import frozen_instance
from mapping.lineset import kernel_array
from mapping.registration import Motion

__all__ = ["DenseScan", "ScanMatchParams", "compiled_loaded", "dense_refined_own", "dense_scan", "dense_scan_own",
           "load_compiled", "refine_checked", "refine_motion"]


@dataclass(frozen=True)
class ScanMatchParams:
    """Parameters of :func:`dense_reference` and :func:`refine_motion`.

    sigma_floor: metres; the least point-to-line standard deviation of a reading in the
        information (the weight of the readings against the prior); above it, the deviation
        is estimated from the residuals each iteration (1.4826 x their median absolute value).
    information_share: the share (0..1] of the readings' information that counts: a
        reading's residual shares its surface piece's readings with its neighbours', so they
        are not independent (and the lines' motion, the prior, came from the same readings).
    robust_scale: metres; a reading this far from its line weighs half (Cauchy weight).
    max_distance: metres; a reading farther than this from the earlier beam's point it is
        associated with is left out (occlusion, a surface not seen before).
    neighbour_gap: metres; two neighbouring readings farther apart than this are not one
        surface.
    window: beams on either side of a beam whose readings, with its own, make its piece of
        surface (none where one of them is missing or not on it).
    min_range, max_range: metres; readings outside [min_range, max_range) are no returns.
    iterations: at most this many Gauss-Newton iterations (each re-associates; fewer once a
        step moves less than `_STEP_DONE`).
    min_points: fewer associated readings than this: the prior is returned as it is.
    degenerate_std: metres (rotation in metres at ``lever``); the readings leave a direction
        unconstrained when its standard deviation exceeds this.
    lever: metres; rotation is compared with translation at this distance.
    """

    sigma_floor: float = 0.01
    information_share: float = 0.2
    robust_scale: float = 0.05
    max_distance: float = 0.3
    neighbour_gap: float = 0.3
    window: int = 1
    min_range: float = 0.01
    max_range: float = 30.0
    iterations: int = 6
    min_points: int = 20
    degenerate_std: float = 0.1
    lever: float = 1.0

    def __post_init__(self) -> None:
        for name in ("sigma_floor", "robust_scale", "max_distance", "neighbour_gap", "max_range", "degenerate_std",
                     "lever"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ScanMatchParams.{name} must be a finite number > 0, got {value!r}")
        if not 0 < self.information_share <= 1:
            raise ValueError(f"ScanMatchParams.information_share must be in (0, 1], got {self.information_share!r}")
        if not (math.isfinite(self.min_range) and 0 <= self.min_range < self.max_range):
            raise ValueError(f"ScanMatchParams.min_range must be >= 0 and below max_range, got {self.min_range!r}")
        for name in ("iterations", "min_points", "window"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"ScanMatchParams.{name} must be an integer >= 1, got {value!r}")


@dataclass(frozen=True, eq=False)
class DenseScan:
    """One scan as :func:`refine_motion` matches it, made by :func:`dense_scan`.

    points: (n, 2) metres, one per beam (NaN where no return). centres, normals: (n, 2)
    metres and unit vectors, each beam's piece of surface: the centroid and the normal of its
    readings and its ``window`` neighbours' (NaN where they are not one surface).
    first_angle: rad, the first beam's bearing; step: rad between beams.
    """

    points: np.ndarray
    centres: np.ndarray
    normals: np.ndarray
    first_angle: float
    step: float


def _beam_grid(angles: np.ndarray) -> tuple[float, float]:
    """(first bearing, step) rad of ``angles``, the step from the ends; ValueError when there
    are under 3 or they do not increase (:func:`_check_even` checks the spacing)."""
    if angles.ndim != 1 or angles.size < 3:
        raise ValueError(f"angles must be a 1-d array of at least 3 bearings, got shape {angles.shape}")
    step = (float(angles[-1]) - float(angles[0])) / (angles.size - 1)
    if not (math.isfinite(step) and step > 0):
        raise ValueError("angles must be increasing and evenly spaced (one sensor's beams)")
    return float(angles[0]), step


def _check_even(deviation: float, step: float) -> None:
    """ValueError unless the beams' largest ``deviation`` (rad) from the even ``step`` is rounding."""
    if not deviation <= 1e-6 + 1e-3 * step:
        raise ValueError("angles must be increasing and evenly spaced (one sensor's beams)")


def dense_scan(ranges, angles, params: ScanMatchParams | None = None) -> DenseScan:
    """The scan of ``ranges`` (metres) at ``angles`` (rad, evenly spaced) prepared for
    :func:`refine_motion`: its points and each beam's piece of surface (the centroid and
    normal of the beam's and its ``window`` neighbours' readings on either side, where each
    is within ``neighbour_gap`` of the next)."""
    p = params if params is not None else ScanMatchParams()
    ranges = np.asarray(ranges, dtype=float)
    angles = np.asarray(angles, dtype=float)
    if ranges.shape != angles.shape:
        raise ValueError(f"ranges and angles must have one shape, got {ranges.shape} and {angles.shape}")
    kernels = _KERNELS
    if kernels is not None:
        first, step, cos_a, sin_a = _beam_directions(kernels, angles)
        # a C-contiguous writable copy where it is not one (a driver scan's is read-only):
        # numba specialises on that (`kernel_array`'s rule, without np.require's cost)
        flags = ranges.flags
        if not (flags.writeable and flags.c_contiguous):
            ranges = np.array(ranges, order="C")
        block = kernels.dense_scan(ranges, cos_a, sin_a, p.min_range, p.max_range, p.neighbour_gap, p.window)
        # C-contiguous views
        return frozen_instance(DenseScan, points=block[0], centres=block[1], normals=block[2], first_angle=first,
                               step=step)
    first, step = _beam_grid(angles)
    _check_even(float(np.max(np.abs(np.diff(angles) - step))), step)
    with np.errstate(invalid="ignore"):
        valid = (ranges >= p.min_range) & (ranges < p.max_range)
    r = np.where(valid, ranges, np.nan)
    points = np.column_stack([r * np.cos(angles), r * np.sin(angles)])
    w = p.window
    centres = np.full_like(points, np.nan)
    normals = np.full_like(points, np.nan)
    if len(points) < 2 * w + 1:
        return DenseScan(points, centres, normals, first, step)
    with np.errstate(invalid="ignore"):
        joined = np.hypot(*(points[1:] - points[:-1]).T) <= p.neighbour_gap  # False next to a missing return
    ok = np.lib.stride_tricks.sliding_window_view(joined, 2 * w).all(axis=1)
    window = np.lib.stride_tricks.sliding_window_view(points[:, 0] + 1j * points[:, 1], 2 * w + 1)[ok]
    centre = window.mean(axis=1)
    d = window - centre[:, None]
    sxx, syy, sxy = np.sum(d.real * d.real, axis=1), np.sum(d.imag * d.imag, axis=1), np.sum(d.real * d.imag, axis=1)
    # the scatter's strongest axis at half the angle of (sxx - syy, 2 sxy), by half-angle
    # formulas (no trig): the normal is (-sin, cos) of it
    a, b = sxx - syy, 2.0 * sxy
    rho = np.sqrt(a * a + b * b)  # as the compiled kernel (no hypot: metres neither over- nor underflow)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_full = np.where(rho > 0, a / rho, 1.0)
    half_cos = np.sqrt(np.maximum(0.0, 0.5 * (1.0 + cos_full)))
    half_sin = np.copysign(np.sqrt(np.maximum(0.0, 0.5 * (1.0 - cos_full))), np.where(b < 0, -1.0, 1.0))
    rows = np.flatnonzero(ok) + w
    centres[rows] = np.column_stack([centre.real, centre.imag])
    normals[rows] = np.column_stack([-half_sin, half_cos])
    return DenseScan(points, centres, normals, first, step)


def dense_scan_own(ranges: np.ndarray, angles: np.ndarray, p: ScanMatchParams) -> DenseScan:
    """:func:`dense_scan` of a `mapping.mapper.LineMapper`'s own scan: ``ranges`` and ``angles``
    C-contiguous writable float64 (`mapping.lineset.kernel_array`), ``p`` given. Without the
    compiled kernels, or with mismatched shapes, it is :func:`dense_scan`'s (which raises there)."""
    kernels = _KERNELS
    if kernels is None or ranges.shape != angles.shape:
        return dense_scan(ranges, angles, p)
    first, step, cos_a, sin_a = _beam_directions(kernels, angles)
    points, centres, normals = kernels.dense_scan(ranges, cos_a, sin_a, p.min_range, p.max_range, p.neighbour_gap,
                                                  p.window)
    return frozen_instance(DenseScan, points=points, centres=centres, normals=normals, first_angle=first, step=step)


def _beam_directions(kernels, angles: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
    """(first bearing rad, step rad, cos, sin) of the beams' ``angles`` (rad; `_beam_grid`,
    `_scanmatch_numba.beam_grid`), checked even once and kept for the next scan with the same
    angles (a sensor's are the same every scan); ValueError where they are not evenly spaced."""
    cached = _DIRECTIONS  # one tuple, replaced whole: safe to read from any thread
    # the same bytes, the same angles to the bit (a fraction of np.array_equal's cost)
    if cached is not None and cached[0].shape == angles.shape and cached[3] == angles.tobytes():
        return cached[4], cached[5], cached[1], cached[2]
    first, step = _beam_grid(angles)
    cos_a, sin_a, deviation = kernels.beam_grid(kernel_array(angles), step)
    _check_even(deviation, step)
    return _remember_directions(angles, first, step, cos_a, sin_a)


def _remember_directions(angles: np.ndarray, first: float, step: float, cos_a: np.ndarray,
                         sin_a: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
    global _DIRECTIONS
    _DIRECTIONS = (angles.copy(), cos_a, sin_a, angles.tobytes(), first, step)
    return first, step, cos_a, sin_a


#: (angles, their cos, their sin, the angles' bytes, the first bearing, the step) of the last
#: scan's beams
_DIRECTIONS: tuple[np.ndarray, np.ndarray, np.ndarray, bytes, float, float] | None = None


def refine_motion(reference: DenseScan, scan: DenseScan, prior, prior_covariance,
                  params: ScanMatchParams | None = None) -> Motion:
    """The pose (x m, y m, theta rad) of ``scan`` in the frame of ``reference`` (the earlier
    scan of the same sensor; both from :func:`dense_scan`), refined from ``prior`` with its
    3x3 ``prior_covariance`` (m^2, m rad, rad^2): a :class:`mapping.registration.Motion`
    with the posterior covariance, ``matched`` readings associated at the end, ``support``
    their share of the scan's returns and ``degenerate`` where the readings alone leave a
    direction free. With fewer than ``min_points`` readings associated it is the prior
    (``matched`` 0, ``degenerate``)."""
    p = params if params is not None else ScanMatchParams()
    prior = kernel_array(prior)
    prior_cov = kernel_array(prior_covariance)
    if prior.shape != (3,) or not all(map(math.isfinite, prior.tolist())):
        raise ValueError(f"prior must be a finite (x, y, theta), got {prior!r}")
    if prior_cov.shape != (3, 3):
        raise ValueError(f"prior_covariance must be a 3x3 matrix, got shape {prior_cov.shape}")
    if not _positive_definite(prior_cov):
        raise ValueError("prior_covariance must be symmetric positive definite")
    if not math.isclose(reference.step, scan.step, rel_tol=1e-6):
        raise ValueError(f"reference and scan must be one sensor's: beam steps {reference.step!r} and {scan.step!r} rad")
    return refine_checked(reference, scan, prior, prior_cov, p)


def refine_checked(reference: DenseScan, scan: DenseScan, prior: np.ndarray, prior_cov: np.ndarray,
                   p: ScanMatchParams) -> Motion:
    """:func:`refine_motion` of arguments already known good: ``prior`` a finite float64
    (3,), ``prior_cov`` a C-contiguous float64 symmetric positive definite (3, 3), both
    scans one sensor's (`mapping.mapper.LineMapper`'s own, checked once where they are made)."""
    inv_c2 = 1.0 / (p.robust_scale * p.robust_scale)
    kernels = _KERNELS
    if kernels is not None:  # one call: the prior's information, the refinement, its covariance
        return _motion(*kernels.refine_finished(
            reference.centres, reference.normals, reference.first_angle, reference.step, scan.points, prior,
            prior_cov, p.sigma_floor, p.information_share, inv_c2, p.max_distance ** 2, p.iterations, p.min_points,
            p.lever), prior, prior_cov, p)
    prior_info = np.linalg.inv(prior_cov)
    pose, dense_info, matched = _refine(reference, scan.points, prior, prior_info, inv_c2, p)
    if matched < p.min_points:
        return Motion(*(float(v) for v in prior), prior_cov, True, 0, 0.0)
    covariance, weakest = _finish(dense_info, prior_info, p.lever)
    returns = int(np.count_nonzero(scan.points[:, 0] == scan.points[:, 0]))
    return _motion(pose, covariance, weakest, matched, returns, prior, prior_cov, p)


def _motion(pose: np.ndarray, covariance: np.ndarray, weakest: float, matched: int, returns: int, prior: np.ndarray,
            prior_cov: np.ndarray, p: ScanMatchParams) -> Motion:
    """The refinement's `Motion` of its pose (3,), covariance (3, 3), the readings' weakest
    information, readings associated and the scan's returns; the prior's with too few associated."""
    if matched < p.min_points:
        return Motion(*(float(v) for v in prior), prior_cov, True, 0, 0.0)
    x, y, theta = pose.tolist()  # Python floats, as float() of each
    return frozen_instance(Motion, x=x, y=y, theta=theta, covariance=covariance,
                           degenerate=bool(weakest < 1.0 / p.degenerate_std ** 2), matched=int(matched),
                           support=matched / max(returns, 1))


def dense_refined_own(reference: DenseScan, ranges: np.ndarray, angles: np.ndarray, prior: np.ndarray,
                      prior_cov: np.ndarray, p: ScanMatchParams) -> tuple[DenseScan, Motion]:
    """(`dense_scan_own` of the scan, `refine_checked` of ``reference`` and it): a
    `mapping.mapper.LineMapper`'s own arguments (``prior``, ``prior_cov`` as `refine_checked`
    takes them, the scan's arrays as `dense_scan_own`), in one compiled call where the beams'
    step is the reference's; else the two calls, `refine_motion` instead of `refine_checked`
    (which raises where the steps differ) and `dense_scan` without the compiled kernels."""
    kernels = _KERNELS
    if kernels is not None and ranges.shape == angles.shape:
        first, step, cos_a, sin_a = _beam_directions(kernels, angles)
        if step == reference.step:
            inv_c2 = 1.0 / (p.robust_scale * p.robust_scale)
            block, *refined = kernels.dense_refined(
                ranges, cos_a, sin_a, p.min_range, p.max_range, p.neighbour_gap, p.window, reference.centres,
                reference.normals, reference.first_angle, reference.step, prior, prior_cov, p.sigma_floor,
                p.information_share, inv_c2, p.max_distance ** 2, p.iterations, p.min_points, p.lever)
            points, centres, normals = block  # C-contiguous views
            scan = frozen_instance(DenseScan, points=points, centres=centres, normals=normals, first_angle=first,
                                   step=step)
            return scan, _motion(*refined, prior, prior_cov, p)
    scan = dense_scan_own(ranges, angles, p)
    refine = refine_checked if reference.step == scan.step else refine_motion
    return scan, refine(reference, scan, prior, prior_cov, p)


def _positive_definite(a: np.ndarray) -> bool:
    """Whether the 3x3 ``a`` is finite, symmetric (to rounding) and positive definite
    (leading minors > 0)."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a.tolist()
    if not all(map(math.isfinite, (a00, a01, a02, a10, a11, a12, a20, a21, a22))):
        return False
    tol = 1e-9 * max(abs(a00), abs(a11), abs(a22))
    if abs(a01 - a10) > tol or abs(a02 - a20) > tol or abs(a12 - a21) > tol:
        return False
    det = a00 * (a11 * a22 - a12 * a21) - a01 * (a10 * a22 - a12 * a20) + a02 * (a10 * a21 - a11 * a20)
    return a00 > 0 and a00 * a11 - a01 * a10 > 0 and det > 0


def _finish(info: np.ndarray, prior_info: np.ndarray, lever: float) -> tuple[np.ndarray, float]:
    """(posterior covariance (3x3), the readings' weakest information with rotation as
    metres at ``lever``) of the readings' ``info`` and the prior's."""
    covariance = np.linalg.inv(info + prior_info)
    unscale = np.diag([1.0, 1.0, 1.0 / lever])
    return 0.5 * (covariance + covariance.T), float(np.linalg.eigvalsh(unscale @ info @ unscale).min())


def _refine(reference: DenseScan, points: np.ndarray, prior: np.ndarray, prior_info: np.ndarray, inv_c2: float,
            p: ScanMatchParams) -> tuple[np.ndarray, np.ndarray, int]:
    """(pose, the readings' information (3x3), readings associated) of the Gauss-Newton
    refinement from ``prior``: numpy, as `mapping._scanmatch_numba.refine` in loops."""
    points = points[~np.isnan(points[:, 0])]
    n_ref = len(reference.points)
    max_d2 = p.max_distance * p.max_distance
    pose = prior.copy()
    dense_info = np.zeros((3, 3))
    matched = 0
    bearing = last = None
    for _ in range(p.iterations):
        c, s = math.cos(pose[2]), math.sin(pose[2])
        rx = c * points[:, 0] - s * points[:, 1]
        ry = s * points[:, 0] + c * points[:, 1]
        qx, qy = rx + pose[0], ry + pose[1]
        bearing = np.arctan2(qy, qx) if last is None else _turned(bearing, last, qx, qy)
        last = (qx, qy)
        beam = np.floor((bearing - reference.first_angle) / reference.step + 0.5).astype(np.intp)
        inside = np.flatnonzero((beam >= 0) & (beam < n_ref))
        ref = reference.centres[beam[inside]]
        nrm = reference.normals[beam[inside]]
        dx, dy = qx[inside] - ref[:, 0], qy[inside] - ref[:, 1]
        with np.errstate(invalid="ignore"):
            keep = (dx * dx + dy * dy <= max_d2) & ~np.isnan(nrm[:, 0])
        matched = int(np.count_nonzero(keep))
        if matched < p.min_points:
            return prior, np.zeros((3, 3)), matched
        idx = inside[keep]
        nx, ny = nrm[keep, 0], nrm[keep, 1]
        e = nx * dx[keep] + ny * dy[keep]
        sigma = max(p.sigma_floor, _MAD_TO_SIGMA * float(np.median(np.abs(e))))
        w = p.information_share / (sigma * sigma * (1.0 + e * e * inv_c2))
        # d e / d theta = n . (d R / d theta) p = n . (-ry, rx)
        jac = np.column_stack([nx, ny, ny * rx[idx] - nx * ry[idx]])
        wj = jac * w[:, None]
        dense_info = jac.T @ wj
        offset = pose - prior
        offset[2] = _wrap(offset[2])
        delta = np.linalg.solve(dense_info + prior_info, -(wj.T @ e + prior_info @ offset))
        pose = pose + delta
        pose[2] = _wrap(pose[2])
        if abs(delta[0]) + abs(delta[1]) < _STEP_DONE[0] and abs(delta[2]) < _STEP_DONE[1]:
            break
    return pose, dense_info, matched


def _turned(bearing: np.ndarray, last: tuple[np.ndarray, np.ndarray], qx: np.ndarray, qy: np.ndarray) -> np.ndarray:
    """The bearings (rad) of the points (qx, qy), the readings moved by this iteration's
    pose: their ``bearing`` at the ``last`` iteration's points plus the first-order turn
    since (up to `_FIRST_ORDER_TURN`; atan2 beyond), as `mapping._scanmatch_numba.refine`."""
    lx, ly = last
    along = lx * qx + ly * qy
    with np.errstate(divide="ignore", invalid="ignore"):
        turn = np.where(along > 0, (lx * qy - ly * qx) / along, np.inf)
    small = np.abs(turn) <= _FIRST_ORDER_TURN
    return np.where(small, bearing + np.where(small, turn, 0.0), np.arctan2(qy, qx))


#: A normal distribution's standard deviation over its median absolute deviation.
_MAD_TO_SIGMA = 1.4826
#: rad; a reading's bearing is its last one plus the first-order turn (tan ~ angle: off by
#: turn^3 / 3, 3e-7 rad here) up to this turn between iterations, atan2 beyond.
_FIRST_ORDER_TURN = 0.01
#: Gauss-Newton stops once a step moves less than this: (|dx| + |dy| m, |dtheta| rad).
_STEP_DONE = (5e-3, 5e-4)


def _wrap(angle: float) -> float:
    """``angle`` (rad) wrapped into (-pi, pi], as `mapping.lineset.wrap_angle` (scalar)."""
    return math.pi - (math.pi - angle) % (2 * math.pi)


# --------------------------------------------------------------------------- compiled path

#: The compiled kernels (`mapping._scanmatch_numba`) once :func:`load_compiled` made them
#: ready in this process; None: the numpy path.
_KERNELS = None


def load_compiled() -> bool:
    """Make the compiled kernels ready in this process (compiles them, seconds, or loads
    them from numba's cache) so that :func:`dense_scan` and :func:`refine_motion` use them.
    False when numba is not importable (the numpy path stays)."""
    global _KERNELS
    if _KERNELS is None:
        try:
            from mapping import _scanmatch_numba
        except ImportError:  # pragma: no cover - numba is a dependency
            return False
        angles = np.linspace(-1.0, 1.0, 41)
        ranges = 2.0 / np.cos(angles)
        cos_a, sin_a, _ = _scanmatch_numba.beam_grid(angles, 0.05)
        points, centres, normals = _scanmatch_numba.dense_scan(ranges, cos_a, sin_a, 0.01, 30.0, 0.3, 1)  # (3, n, 2): its rows
        _scanmatch_numba.refine(centres, normals, -1.0, 0.05, points, np.zeros(3), np.eye(3), 1.0, 1.0, 1.0, 0.09, 2, 5)
        _scanmatch_numba.finish(np.eye(3), _scanmatch_numba.inverse3(np.eye(3)), 1.0)
        _scanmatch_numba.refine_finished(centres, normals, -1.0, 0.05, points, np.zeros(3), np.eye(3), 1.0, 1.0, 1.0,
                                         0.09, 2, 5, 1.0)
        _scanmatch_numba.dense_refined(ranges, cos_a, sin_a, 0.01, 30.0, 0.3, 1, centres, normals, -1.0, 0.05,
                                       np.zeros(3), np.eye(3), 1.0, 1.0, 1.0, 0.09, 2, 5, 1.0)
        _KERNELS = _scanmatch_numba
    return True


def compiled_loaded() -> bool:
    """Whether :func:`refine_motion` runs the compiled kernels in this process."""
    return _KERNELS is not None
