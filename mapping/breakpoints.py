"""The adaptive breakpoint detector of Borges and Aldon (2004), vectorised.

Two consecutive readings (r_{n-1}, phi_{n-1}) and (r_n, phi_n) belong to the same
run unless the distance between their points exceeds

    D_max = r_{n-1} sin(dphi) / sin(lambda - dphi) + 3 sigma_r,

dphi = |phi_n - phi_{n-1}|: the largest jump a surface seen at incidence no worse
than ``lambda`` (angle between the beam and the surface) can produce, plus three
standard deviations of range noise. Readings ``lambda`` or more apart in angle
are always split. Because dphi is the actual angular step, the detector also
works on a subset of a scan (readings missing in between widen the tolerance).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["LAMBDA_ANGLE", "BreakpointParams", "adaptive_breakpoints", "max_jump", "split_runs",
           "keep_long_runs"]

#: radians: the default most grazing incidence still taken as one surface (5 deg: the
#: benchmark's corridor walls are seen down to ~5 deg; Borges and Aldon use ~10 deg).
LAMBDA_ANGLE = math.radians(5.0)


@dataclass(frozen=True)
class BreakpointParams:
    """Parameters of the adaptive breakpoint detector.

    lambda_angle: radians, the most grazing incidence (beam to surface) still taken as one
        surface; default :data:`LAMBDA_ANGLE` (5 deg).
    sigma_r: metres, range noise standard deviation; default 0.03 (the LMS2xx and the benchmark).
    """

    lambda_angle: float = LAMBDA_ANGLE
    sigma_r: float = 0.03

    def __post_init__(self) -> None:
        if not 0.0 < self.lambda_angle < math.pi / 2:
            raise ValueError(f"BreakpointParams.lambda_angle must be in (0, pi/2) rad, got {self.lambda_angle}")
        if not self.sigma_r >= 0:
            raise ValueError(f"BreakpointParams.sigma_r must be >= 0 (metres), got {self.sigma_r}")


def max_jump(r_prev, dphi, lambda_angle: float, sigma_r: float):
    """D_max (metres): the largest distance between the points of two readings of one surface,
    the first at range ``r_prev`` (m), ``dphi`` (rad, < ``lambda_angle``) apart in angle:
    ``r_prev sin(dphi) / sin(lambda_angle - dphi) + 3 sigma_r``. Scalars or numpy arrays."""
    return r_prev * np.sin(dphi) / np.sin(lambda_angle - dphi) + 3.0 * sigma_r


def adaptive_breakpoints(ranges, angles, params: BreakpointParams = BreakpointParams()) -> np.ndarray:
    """Bool mask over the readings, True where a reading starts a new run (always True at 0).

    ``ranges`` metres, ``angles`` radians, in scan order (may be a subset of a scan).
    A non-finite range is a run of its own and breaks the runs around it.
    """
    r = np.asarray(ranges, dtype=float)
    phi = np.asarray(angles, dtype=float)
    if r.shape != phi.shape:
        raise ValueError(f"ranges and angles must have the same length, got {r.size} and {phi.size}")
    mask = np.ones(r.shape, dtype=bool)
    if r.size < 2:
        return mask
    r0, r1 = r[:-1], r[1:]
    dphi = np.abs(np.diff(phi))
    with np.errstate(invalid="ignore", divide="ignore"):
        dist = np.sqrt(np.maximum(r0 * r0 + r1 * r1 - 2.0 * r0 * r1 * np.cos(dphi), 0.0))
        d_max = max_jump(r0, dphi, params.lambda_angle, params.sigma_r)
        same = (dphi < params.lambda_angle) & (dist <= d_max)
    mask[1:] = ~same  # NaN ranges compare False: a break on both sides
    return mask


def split_runs(indices, ranges, angles, params: BreakpointParams = BreakpointParams()) -> list[np.ndarray]:
    """Split scan ``indices`` (sorted) into runs of the breakpoint detector; ranges/angles are the full scan's."""
    indices = np.asarray(indices, dtype=np.intp)
    if indices.size == 0:
        return []
    starts = np.flatnonzero(adaptive_breakpoints(np.asarray(ranges)[indices], np.asarray(angles)[indices], params))
    return np.split(indices, starts[1:])


def keep_long_runs(
    indices, ranges, angles, min_length: int, params: BreakpointParams = BreakpointParams()
) -> np.ndarray:
    """The scan ``indices`` (sorted) that lie in runs of at least ``min_length`` readings."""
    indices = np.asarray(indices, dtype=np.intp)
    if indices.size == 0:
        return indices
    starts = np.flatnonzero(adaptive_breakpoints(np.asarray(ranges)[indices], np.asarray(angles)[indices], params))
    lengths = np.diff(np.append(starts, indices.size))
    return indices[np.repeat(lengths >= min_length, lengths)]
