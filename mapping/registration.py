"""Rigid motion from lines: register a scan's lines to reference lines (the map's tracks).

    motion = register(scan, reference, prior=(x, y, theta), prior_covariance=cov3, params=None)

``scan`` and ``reference`` are `mapping.lineset.LineSet`; the result is the pose of the
scan's frame in the reference's frame (a point p of the scan is R(theta) p + (x, y) there),
with its covariance and a flag where the geometry does not constrain it.

SKELETON: returns the prior (to be replaced by the registration itself).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapping.lineset import LineSet

__all__ = ["Motion", "RegistrationParams", "register"]


@dataclass(frozen=True)
class RegistrationParams:
    """Parameters of :func:`register` (skeleton: none yet)."""


@dataclass(frozen=True, eq=False)
class Motion:
    """A registration's result.

    x, y: metres; theta: rad: the scan frame's pose in the reference frame.
    covariance: 3x3 of (x, y, theta) (m^2, m rad, rad^2).
    degenerate: True where the lines do not constrain the pose in some direction (a
        corridor along its axis, one wall, no lines): there the prior fills in.
    matched: scan lines associated to reference lines.
    """

    x: float
    y: float
    theta: float
    covariance: np.ndarray
    degenerate: bool
    matched: int

    @property
    def pose(self) -> np.ndarray:
        return np.array([self.x, self.y, self.theta])


def register(scan: LineSet, reference: LineSet, prior=(0.0, 0.0, 0.0), prior_covariance=None,
             params: RegistrationParams | None = None) -> Motion:
    """The pose of ``scan``'s frame in ``reference``'s frame (see the module docstring)."""
    cov = np.diag([1.0, 1.0, 1.0]) if prior_covariance is None else np.asarray(prior_covariance, dtype=float)
    x, y, theta = (float(v) for v in prior)
    return Motion(x, y, theta, cov, True, 0)
