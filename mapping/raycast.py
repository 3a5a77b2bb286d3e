"""Where the rays of a scan meet line segments: the geometry shared by the free-space
rule of line extraction and the ray-cast evaluation of a line map.

A ray is the half-line from the scanner (the origin of the scan frame) at a beam's
angle. It meets a segment iff its bearing lies strictly between the bearings of the
segment's two ends (the segment seen from the scanner, as in Schaefer et al., "A
Maximum Likelihood Approach to Extract Polylines from 2-D Laser Range Scans", IROS
2018); its predicted range is then the distance along the ray to the segment.
"""

from __future__ import annotations

import numpy as np

__all__ = ["segment_ranges", "predicted_ranges", "segment_end_points"]


def segment_ranges(angles: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Range (metres) along each ray to each segment, NaN where the ray does not meet it.

    angles: (N,) beam angles, radians. starts, ends: (S, 2) segment end points, metres,
    in the scan frame. Returns an (S, N) array. A ray meets a segment iff its bearing is
    strictly between the bearings of the segment's ends and the segment lies ahead of
    the scanner along it; a segment through the scanner meets no ray.
    """
    a = np.asarray(angles, dtype=float)
    p = np.asarray(starts, dtype=float).reshape(-1, 2)
    q = np.asarray(ends, dtype=float).reshape(-1, 2)
    if p.shape != q.shape:
        raise ValueError(f"starts and ends must have the same shape, got {p.shape} and {q.shape}")
    d = np.stack([np.cos(a), np.sin(a)])  # (2, N)
    e = q - p  # (S, 2)
    # Ray t d meets p + u e where t = (p x e) / (d x e) and u = (p x d) / (d x e).
    d_cross_e = d[0][None, :] * e[:, 1:2] - d[1][None, :] * e[:, 0:1]  # (S, N)
    p_cross_e = (p[:, 0] * e[:, 1] - p[:, 1] * e[:, 0])[:, None]  # (S, 1)
    p_cross_d = p[:, 0:1] * d[1][None, :] - p[:, 1:2] * d[0][None, :]  # (S, N)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = p_cross_e / d_cross_e
        u = p_cross_d / d_cross_e
    meets = (u > 0.0) & (u < 1.0) & (t > 0.0) & np.isfinite(t)
    return np.where(meets, t, np.nan)


def predicted_ranges(angles: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(N,) range (metres) along each ray to the nearest segment it meets, NaN where it
    meets none: what a laser at the scan's origin would measure if the segments were
    the only surfaces."""
    a = np.asarray(angles, dtype=float)
    if np.asarray(starts).size == 0:
        return np.full(a.shape, np.nan)
    t = segment_ranges(a, starts, ends)
    hit = np.isfinite(t).any(axis=0)
    nearest = np.full(a.shape, np.nan)
    nearest[hit] = np.nanmin(t[:, hit], axis=0)
    return nearest


def segment_end_points(lines) -> tuple[np.ndarray, np.ndarray]:
    """(S, 2) starts and ends (metres) of every segment of ``lines`` (`mapping.Line`), in
    the order of the lines and their segments."""
    segs = [s for line in lines for s in line.segments]
    if not segs:
        return np.empty((0, 2)), np.empty((0, 2))
    return (np.array([s.start for s in segs], dtype=float), np.array([s.end for s in segs], dtype=float))
