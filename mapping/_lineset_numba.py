"""`mapping._lineset_kernel`'s functions compiled by numba (``cache=True``, as
`mapping._linemap_numba`)."""

from __future__ import annotations

from numba import njit

from mapping import _lineset_kernel

__all__ = ["scan_points", "transform"]

scan_points = njit(cache=True)(_lineset_kernel.scan_points)
transform = njit(cache=True)(_lineset_kernel.transform)
