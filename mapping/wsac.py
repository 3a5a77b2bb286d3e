"""WSAC: Window SAmple Consensus line extraction (the WSAC paper, section 3; docs: paper/NOTES.md).

Algorithm 3 (local search): from a reference position ``l`` in the remaining readings,
``m`` times draw a slide ``k_s`` in 0..k_d, take the window of ``c_l`` consecutive
remaining readings starting ``k_s`` after ``l``, draw two distinct readings of it and
score the line through them with the MSAC weighted consensus over the window,
``C = sum_{e_i < t} (1 - e_i^2 / t^2)``. All ``m`` hypotheses are scored at once as an
(m, c_l) array.

Algorithm 4 (the scan), with the OCR's inverted test fixed (``C* >= C_min``):
gather the readings of the WHOLE remaining scan within ``t`` of the best hypothesis,
drop those in runs shorter than ``min_run`` (adaptive breakpoint detector), and if
enough are left refit the line, re-gather (our addition: ``refit_iterations`` times, at
``gate_sigma`` standard deviations of the refitted line, so the final inliers are the
full band of the wall and not the hypothesis's), fit the final line (TLS, or WTLS with
MSAC or range-noise weights), remove its readings and keep the reference position;
otherwise advance ``l`` by ``k``. Our additions after the loop: lines that ended up
collinear are merged (``merge_sigma``), and lines shorter than ``min_length`` or with
fewer than ``min_points`` readings are dropped.

Because the gather looks at the whole scan, one line collects every piece of a wall
(across doors and occluders) with no separate merge of collinear segments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mapping.breakpoints import BreakpointParams, keep_long_runs
from mapping.fit import LineFit, line_covariance, make_line, tls_params
from mapping.line import Line

__all__ = ["WSACParams", "extract_wsac"]

FIT_KINDS = ("tls", "wtls", "range")


@dataclass(frozen=True)
class WSACParams:
    """Parameters of WSAC. Lengths in metres, angles in radians, counts in readings.

    sigma: range noise standard deviation of the scanner, metres (0.03: LMS2xx, the benchmark).
        The tolerances below are multiples of it.
    t_sigma: the MSAC tolerance t of the local search and first gather, in sigmas (3.0 -> t = 9 cm).
    gate_sigma: the tolerance of the re-gathers around the refitted line, in sigmas (3.0).
    c_l: window size, readings (12).
    k_d: slide constant: a window starts 0..k_d readings after l (4).
    m: hypotheses per window (16).
    k: advance of l after an unsuccessful local search, readings (4).
    c_min: minimum weighted consensus C* of a successful local search, readings (6.0).
    min_run: runs of the gathered readings shorter than this are dropped, readings (5).
    min_points: a line needs at least this many readings, readings (10).
    min_length: a line must span at least this, metres (0.3).
    refit_iterations: refit + re-gather rounds after the first gather (2).
    fit: final fit: "tls", "wtls" (MSAC weights 1 - e^2/gate^2) or "range" (WTLS with the
        inverse variances of range noise, 1 / cos^2(beam to normal): maximum likelihood for
        a range scanner) ("range").
    merge_sigma: lines whose (r, alpha) agree within this many standard deviations
        (Mahalanobis distance of the difference, both covariances) and that explain each
        other's readings are merged (3.0); 0 disables the merge.
    min_range: readings at or below this are no returns, metres (0.01).
    breakpoints: the adaptive breakpoint detector (its sigma_r defaults to ``sigma``).
    seed: default seed of the random search when extract_lines gets none (None = fresh entropy).
    """

    sigma: float = 0.03
    t_sigma: float = 3.0
    gate_sigma: float = 3.0
    c_l: int = 12
    k_d: int = 4
    m: int = 16
    k: int = 4
    c_min: float = 6.0
    min_run: int = 5
    min_points: int = 10
    min_length: float = 0.3
    refit_iterations: int = 2
    fit: str = "range"
    merge_sigma: float = 3.0
    min_range: float = 0.01
    breakpoints: BreakpointParams | None = None
    seed: int | None = None
    _bp: BreakpointParams = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        checks = [
            ("sigma", self.sigma > 0, "> 0 (metres)"),
            ("t_sigma", self.t_sigma > 0, "> 0"),
            ("gate_sigma", self.gate_sigma > 0, "> 0"),
            ("c_l", isinstance(self.c_l, int) and self.c_l >= 3, "an int >= 3"),
            ("k_d", isinstance(self.k_d, int) and self.k_d >= 0, "an int >= 0"),
            ("m", isinstance(self.m, int) and self.m >= 1, "an int >= 1"),
            ("k", isinstance(self.k, int) and self.k >= 1, "an int >= 1"),
            ("c_min", self.c_min >= 0, ">= 0"),
            ("min_run", isinstance(self.min_run, int) and self.min_run >= 1, "an int >= 1"),
            ("min_points", isinstance(self.min_points, int) and self.min_points >= 2, "an int >= 2"),
            ("min_length", self.min_length >= 0, ">= 0 (metres)"),
            ("refit_iterations", isinstance(self.refit_iterations, int) and self.refit_iterations >= 0, "an int >= 0"),
            ("fit", self.fit in FIT_KINDS, f"one of {FIT_KINDS}"),
            ("merge_sigma", self.merge_sigma >= 0, ">= 0"),
            ("min_range", self.min_range >= 0, ">= 0 (metres)"),
        ]
        for name, ok, accepted in checks:
            if not ok:
                raise ValueError(f"WSACParams.{name} must be {accepted}, got {getattr(self, name)!r}")
        bp = self.breakpoints if self.breakpoints is not None else BreakpointParams(sigma_r=self.sigma)
        object.__setattr__(self, "_bp", bp)

    @property
    def t(self) -> float:
        """The MSAC tolerance t, metres."""
        return self.t_sigma * self.sigma


def _final_fit(x, y, phi, kind: str, gate: float) -> tuple[float, float, np.ndarray | None]:
    """(r, alpha, weights) of the final fit of a line's readings."""
    r, alpha = tls_params(x, y)
    if kind == "tls":
        return r, alpha, None
    if kind == "wtls":
        e = x * math.cos(alpha) + y * math.sin(alpha) - r
        w = np.maximum(1.0 - (e / gate) ** 2, 0.0) + 1e-9
    else:
        w = 1.0 / np.maximum(np.cos(phi - alpha) ** 2, 0.01)  # cap at 10x: beams within ~6 deg of grazing
    r, alpha = tls_params(x, y, w)
    return r, alpha, w


def extract_wsac(ranges: np.ndarray, angles: np.ndarray, params: WSACParams, rng: np.random.Generator) -> list[Line]:
    """WSAC lines of one scan. ``ranges`` metres (NaN = no return), ``angles`` radians, validated by the caller."""
    valid = np.isfinite(ranges) & (ranges > params.min_range)
    scan_index = np.flatnonzero(valid)
    n = scan_index.size
    if n < params.min_points:
        return []
    rho = ranges[scan_index]
    phi = angles[scan_index]
    x = rho * np.cos(phi)
    y = rho * np.sin(phi)
    t = params.t
    gate = params.gate_sigma * params.sigma
    c_l, m, k_d = params.c_l, params.m, params.k_d
    inv_t2 = 1.0 / (t * t)
    offsets = np.arange(c_l)
    rows = np.arange(m)

    alive = np.ones(n, dtype=bool)
    remaining = np.arange(n)
    found: list[tuple[np.ndarray, float, float]] = []  # (positions, r, alpha)
    ref = 0
    while ref <= remaining.size - c_l:
        nrem = remaining.size
        # Algorithm 3: m hypotheses in sliding windows, scored at once.
        first = np.minimum(ref + rng.integers(0, k_d + 1, m), nrem - c_l)
        window = remaining[first[:, None] + offsets]  # (m, c_l) positions
        i1 = rng.integers(0, c_l, m)
        i2 = (i1 + rng.integers(1, c_l, m)) % c_l
        p1, p2 = window[rows, i1], window[rows, i2]
        nx, ny = y[p1] - y[p2], x[p2] - x[p1]
        norm = np.hypot(nx, ny)
        norm[norm == 0] = np.inf  # coincident points: a null hypothesis
        nx /= norm
        ny /= norm
        c = x[p1] * nx + y[p1] * ny
        e = x[window] * nx[:, None] + y[window] * ny[:, None] - c[:, None]
        consensus = np.maximum(1.0 - e * e * inv_t2, 0.0).sum(axis=1)
        best = int(np.argmax(consensus))
        if consensus[best] < params.c_min:
            ref += params.k
            continue
        # Algorithm 4: gather over the whole remaining scan, drop short runs, refit.
        e_all = x[remaining] * nx[best] + y[remaining] * ny[best] - c[best]
        members = keep_long_runs(remaining[np.abs(e_all) < t], rho, phi, params.min_run, params._bp)
        if members.size < params.min_points:
            ref += params.k
            continue
        r_line, a_line = tls_params(x[members], y[members])
        for _ in range(params.refit_iterations):
            e_all = x[remaining] * math.cos(a_line) + y[remaining] * math.sin(a_line) - r_line
            regathered = keep_long_runs(remaining[np.abs(e_all) < gate], rho, phi, params.min_run, params._bp)
            if regathered.size < params.min_points:
                break
            members = regathered
            r_line, a_line, _ = _final_fit(x[members], y[members], phi[members], params.fit, gate)
        found.append((members, r_line, a_line))
        ref_position = remaining[ref]
        alive[members] = False
        remaining = np.flatnonzero(alive)
        ref = int(np.searchsorted(remaining, ref_position))

    lines = []
    for members, _, _ in _merge_collinear(found, x, y, phi, params, gate):
        if members.size < params.min_points:
            continue
        xs, ys, ps = x[members], y[members], phi[members]
        r_line, a_line, w = _final_fit(xs, ys, ps, params.fit, gate)
        cov, rms = line_covariance(xs, ys, r_line, a_line, w=w)
        line = make_line(xs, ys, scan_index[members], LineFit(r_line, a_line, cov, rms))
        if line.length >= params.min_length:
            lines.append(line)
    lines.sort(key=lambda line: int(line.indices[0]))
    return lines


def _merge_collinear(found, x, y, phi, params: WSACParams, gate: float):
    """Merge found lines that are the same line: each one's readings lie within the other's gate."""
    if params.merge_sigma <= 0 or len(found) < 2:
        return found
    found = list(found)
    merged = True
    while merged:
        merged = False
        for i in range(len(found)):
            for j in range(i + 1, len(found)):
                mi, ri, ai = found[i]
                mj, rj, aj = found[j]
                da = math.remainder(ai - aj, 2 * math.pi)
                if abs(da) > 0.2 or abs(ri - rj) > 0.5:
                    continue
                ej = np.abs(x[mj] * math.cos(ai) + y[mj] * math.sin(ai) - ri)
                ei = np.abs(x[mi] * math.cos(aj) + y[mi] * math.sin(aj) - rj)
                limit = params.merge_sigma * params.sigma
                if np.mean(ej < limit) < 0.9 or np.mean(ei < limit) < 0.9:
                    continue
                members = np.union1d(mi, mj)
                r, a, _ = _final_fit(x[members], y[members], phi[members], params.fit, gate)
                found[i] = (members, r, a)
                del found[j]
                merged = True
                break
            if merged:
                break
    return found
