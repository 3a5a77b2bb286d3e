"""The cost of a whole set of lines for one scan: the measure line sets and methods are
compared by (issue 8, the PLE paper's "global cost").

All costs are in nats (natural-log units of negative log-likelihood); lower is better. For a
scan (ranges metres, NaN = no return; angles radians), lines (`mapping.Line`: each with its
``indices``, the readings it explains, and its ``segments``), ``sigma`` (the range noise
along the beam, metres), ``max_range`` (metres; default the largest finite range of the
scan), ``free_space_sigmas`` (k, default 5) and ``min_range`` (metres, default 0.01):

- valid readings are finite and > ``min_range``; N is their number. No-returns cost the same
  in every line set of the scan, so they are left out.
- **readings** (the mixture's negative log-likelihood, each reading taking its likelier
  component): a valid reading among a line's ``indices`` costs
  ``min(0.5 * (e / sigma)**2 + log(sigma * sqrt(2 pi)), log(max_range))``: the Gaussian range
  noise of its beam, e = the orthogonal residual / max(|cos(beam to normal)|, 0.1) (metres,
  the range residual along the beam, bounded at grazing incidence), or clutter when that is
  likelier; a reading among several lines' indices takes the line it fits best. Every other
  valid reading is clutter, uniform over [0, max_range]: ``log(max_range)``. Reported as
  ``on_lines`` + ``clutter``. Readings of a line that are not valid cost nothing.
- **free space**: each (ray, segment) pair where a valid ray meets the segment
  (:func:`mapping.raycast.segment_ranges`) and its measured range is more than
  ``k * sigma`` from the segment's range along it, beyond or in front, costs ``0.5 * k**2``
  (the Gaussian cost of a reading k sigma off); their count is ``violations``.
- **model** (description length): each line costs ``2 log(N)`` and each segment
  ``2 log(N)``: a line's two parameters (r, alpha) and a segment's two ends each name one of
  ~N distinguishable values (log N nats each). BIC's 0.5 log N per parameter understates
  what parameters chosen by a search over the whole scan cost; docs/tuning.md has both
  measured. With no valid reading, nothing.

total = readings + free space + model. The free-space and clutter terms make a segment
across an opening, or a line through readings that do not fit it, cost more than leaving
them out; a line through many readings that fit pays for itself many times over.

WSAC decides its merges with the same per-reading cost and the same 2 log(N) per line
(`mapping._wsac_kernel._reading_cost`, `_merge_lines`), and drops a line its readings do not
pay for.

Cost (numpy, one core): about 0.1 ms CPU per 361-reading scan (median on real scans).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mapping.raycast import segment_end_points, segment_ranges

__all__ = ["LineSetCost", "line_set_cost", "params_cost", "MIN_ABS_COS", "MODEL_LOGS"]

#: log(N) nats per parameter: a line has two (r, alpha), a segment two (its ends).
MODEL_LOGS = 2.0

#: Incidence bound of the on-line term: |cos(beam to normal)| is taken as at least this.
MIN_ABS_COS = 0.1


@dataclass(frozen=True)
class LineSetCost:
    """The cost of one scan's line set (see the module docstring).

    total: readings + free_space + model, nats.
    readings: on_lines + clutter, nats.
    on_lines: Gaussian range cost of the valid readings on a line, nats.
    clutter: log(max_range) per valid reading on no line, nats.
    free_space: 0.5 * free_space_sigmas**2 per violation, nats.
    violations: (ray, segment) pairs where a valid ray meets a segment and returns more
        than free_space_sigmas * sigma from it along the ray (count).
    model: 2 log(n_valid) per line and per segment, nats.
    lines, segments: how many of each the set has (count).
    n_valid: valid readings of the scan, N (count).
    """

    total: float
    readings: float
    on_lines: float
    clutter: float
    free_space: float
    violations: int
    model: float
    lines: int
    segments: int
    n_valid: int


def _on_line_costs(r: np.ndarray, a: np.ndarray, valid: np.ndarray, lines, sigma: float,
                   log_clutter: float) -> np.ndarray:
    """(N,) the on-line cost (nats) of every reading on a line, the best line's where several
    claim it; inf for readings on none (and for invalid ones)."""
    best = np.full(r.size, np.inf)
    if not lines:
        return best
    members = [np.asarray(line.indices, dtype=np.intp) for line in lines]
    idx = np.concatenate(members)
    line_of = np.repeat(np.arange(len(lines)), [m.size for m in members])
    keep = valid[idx]
    idx, line_of = idx[keep], line_of[keep]
    line_r = np.array([line.r for line in lines], dtype=float)[line_of]
    line_alpha = np.array([line.alpha for line in lines], dtype=float)[line_of]
    c = np.cos(a[idx] - line_alpha)
    e = (r[idx] * c - line_r) / np.maximum(np.abs(c), MIN_ABS_COS)
    gauss = 0.5 * (e / sigma) ** 2 + math.log(sigma * math.sqrt(2.0 * math.pi))
    np.minimum.at(best, idx, np.minimum(gauss, log_clutter))
    return best


def line_set_cost(ranges, angles, lines, sigma: float, max_range: float | None = None,
                  free_space_sigmas: float = 5.0, min_range: float = 0.01) -> LineSetCost:
    """The cost (nats, total and per term) of ``lines`` for the scan (ranges metres, NaN = no
    return; angles radians), under the module's model. sigma: range noise along the beam,
    metres (> 0). max_range: clutter is uniform over [0, max_range] metres (default: the
    largest finite range of the scan). free_space_sigmas: the free-space threshold in sigmas.
    min_range: readings at or below it (metres) are not valid."""
    r = np.asarray(ranges, dtype=float)
    a = np.asarray(angles, dtype=float)
    if r.shape != a.shape or r.ndim != 1:
        raise ValueError(f"ranges and angles must be 1-D of the same length, got {r.shape} and {a.shape}")
    if not (sigma > 0 and math.isfinite(sigma)):
        raise ValueError(f"sigma must be a finite number of metres > 0, got {sigma!r}")
    if not free_space_sigmas > 0:
        raise ValueError(f"free_space_sigmas must be > 0, got {free_space_sigmas!r}")
    finite = np.isfinite(r)
    valid = finite & (r > min_range)
    n_valid = int(np.count_nonzero(valid))
    if max_range is None:
        max_range = float(r[finite].max()) if finite.any() else 1.0
    if not (max_range > 0 and math.isfinite(max_range)):
        raise ValueError(f"max_range must be a finite number of metres > 0, got {max_range!r}")

    best = _on_line_costs(r, a, valid, lines, sigma, math.log(max_range))
    on = np.isfinite(best)
    on_lines = float(best[on].sum())
    clutter = (n_valid - int(np.count_nonzero(on))) * math.log(max_range)

    starts, ends = segment_end_points(lines)
    violations = 0
    if starts.size:
        t = segment_ranges(a, starts, ends)
        with np.errstate(invalid="ignore"):
            violations = int(np.count_nonzero(valid[None, :] & (np.abs(r[None, :] - t) > free_space_sigmas * sigma)))
    free_space = violations * 0.5 * free_space_sigmas ** 2 if violations else 0.0

    n_segments = len(starts)
    model = (len(lines) + n_segments) * MODEL_LOGS * math.log(n_valid) if n_valid else 0.0
    readings = on_lines + clutter
    return LineSetCost(total=readings + free_space + model, readings=readings, on_lines=on_lines, clutter=clutter,
                       free_space=free_space, violations=violations, model=model, lines=len(lines),
                       segments=n_segments, n_valid=n_valid)


def params_cost(ranges, angles, lines, params, max_range: float | None = None) -> LineSetCost:
    """:func:`line_set_cost` with a method's parameter dataclass' ``sigma``,
    ``free_space_sigmas`` and ``min_range`` (WSACParams, SMSMParams and IEPFParams all have
    them): the cost `mapping.extract_lines` reports with ``return_cost=True``."""
    return line_set_cost(ranges, angles, lines, params.sigma, max_range=max_range,
                         free_space_sigmas=params.free_space_sigmas, min_range=params.min_range)
