"""The result types of line extraction: a `Line` and its collinear pieces, `Segment`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Line", "Segment"]


def frozen_instance(cls, **fields):
    """``cls(**fields)`` for a frozen dataclass of `mapping` without ``__post_init__`` (`Line`,
    `Segment`, `mapping.lineset.LineSet`), at a third of the cost, for a caller's own values
    (every field given, as the constructor takes them): the generated ``__init__`` sets each
    field through ``object.__setattr__`` (what keeps them frozen), about 0.15 us a field; this
    fills the instance's ``__dict__`` at once."""
    instance = object.__new__(cls)
    instance.__dict__.update(fields)
    return instance


@dataclass(frozen=True, eq=False)
class Segment:
    """One contiguous piece of a line.

    start, end: (2,) end points in metres (scan frame), the projections onto the
        line of the piece's first and last readings in scan order.
    indices: int array of the scan indices of the piece's readings, in scan order.
    """

    start: np.ndarray
    end: np.ndarray
    indices: np.ndarray

    @property
    def length(self) -> float:
        """Length in metres."""
        return float(np.hypot(*(self.end - self.start)))


@dataclass(frozen=True, eq=False)
class Line:
    """A line found in a scan, in Hesse normal form ``x cos(alpha) + y sin(alpha) = r``.

    r: distance of the line from the scanner, metres, >= 0.
    alpha: direction of the line's normal, radians, in (-pi, pi].
    indices: int array of the scan indices of the readings the line explains, in scan order.
    start, end: (2,) metres, the extreme projections of those readings onto the line
        (start = the first in scan order's side).
    covariance: 2x2 covariance of (r, alpha) from the fit (m^2, m rad, rad^2).
    n_points: number of readings (len(indices)).
    segments: the collinear pieces of the line, split across gaps (doors, occluders).
    """

    r: float
    alpha: float
    indices: np.ndarray
    start: np.ndarray
    end: np.ndarray
    covariance: np.ndarray
    n_points: int
    segments: tuple[Segment, ...]

    @property
    def length(self) -> float:
        """Distance from start to end, metres (gaps included)."""
        return float(np.hypot(*(self.end - self.start)))

    @property
    def normal(self) -> np.ndarray:
        """Unit normal (cos alpha, sin alpha)."""
        return np.array([np.cos(self.alpha), np.sin(self.alpha)])

    def distance(self, x, y) -> np.ndarray:
        """Signed orthogonal distance of points (metres) to the line, metres."""
        return np.asarray(x) * np.cos(self.alpha) + np.asarray(y) * np.sin(self.alpha) - self.r

    def __repr__(self) -> str:
        return (
            f"Line(r={self.r:.4f} m, alpha={self.alpha:.4f} rad, n_points={self.n_points}, "
            f"segments={len(self.segments)}, length={self.length:.2f} m)"
        )
