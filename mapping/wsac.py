"""WSAC: Window SAmple Consensus line extraction (the WSAC paper, section 3; docs: paper/NOTES.md).

Algorithm 3 (local search): from a reference position ``l`` in the remaining readings,
``m`` times draw a slide in 0..k, take the window of ``c_l`` consecutive remaining
readings starting there, draw two distinct readings of it and score the line through them
with the MSAC weighted consensus over the window, ``C = sum_{e_i < t} (1 - e_i^2 / t^2)``.

Algorithm 4 (the scan), with the OCR's inverted test fixed (``C* >= c_min``): gather the
readings of the WHOLE remaining scan within ``t`` of the best hypothesis, drop those in runs
shorter than ``min_run`` (adaptive breakpoint detector), and if ``min_points`` are left
refit the line, re-gather at ``gate_sigma`` until the readings stop changing, remove them
and keep the reference position; otherwise advance ``l`` by ``k``. Because the gather looks
at the whole scan, one line collects every piece of a wall, across doors and occluders.

Our additions, each fixing a failure seen on the benchmark, with what each adds on the
benchmark and on real logs in docs/tuning.md ("What each stage adds"): the first refit uses
only the runs the window lies on (a hypothesis crossing two walls otherwise settles between
them); a line's pieces (runs by the breakpoint detector) shorter than ``min_run``, or not
predicted by its longest piece, are dropped (a reading of another surface on the extension
of a wall seen at grazing incidence has high leverage); at junctions each reading goes to
the nearest line that reaches it, judged by each line's fit without the readings two lines
claim; each line gets the runs of leftover readings in its prediction band (the
completion); an end reading the rest of the line does not predict within ``gate_sigma`` is
peeled, and a reading more than ``free_space_sigmas`` sigma off the line along its beam
(near grazing incidence) leaves it. The final fit weights each reading by its range noise
(maximum likelihood for a range scanner).

The cost of the line set decides what the windowed search proposes (`mapping.cost`: each
reading costs its Gaussian range noise on its line, or log(max range) as clutter when that
is likelier; each line and each segment 2 log(N), N valid readings): two lines are merged when
the fit of their union costs their readings less than the line it saves, and a line whose
readings do not pay for it and its segments is dropped. ``extract_lines(...,
return_cost=True)`` reports that cost.

Segments are what was observed: a line's segment ends where a ray between two of its
readings returned more than ``free_space_sigmas`` sigma off the line along the ray (beyond:
seen through; in front: not observed there), the rule `mapping.extract_lines` then enforces
exactly for every method (:mod:`mapping.freespace`).

The algorithm exists once, in `mapping._wsac_kernel` (plain Python in the subset numba
compiles); it runs compiled (`mapping._wsac_numba`, the same functions through numba) or, while
those are not built yet, interpreted: the same lines, 50-100x slower.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass

import numpy as np

from mapping._params import check_fields, shared_checks
from mapping.line import Line, Segment, frozen_instance
from mapping.lineset import ExtractedLines, LineSet

__all__ = ["WSACParams", "extract_wsac", "compiled_available", "compiled_kernels"]


@dataclass(frozen=True)
class WSACParams:
    """Parameters of WSAC. Lengths in metres, counts in readings; tolerances in ``sigma``.

    sigma: range noise standard deviation of the scanner along the beam, metres (0.03, the
        LMS2xx). Every tolerance below is a multiple of it.
    t_sigma: the MSAC tolerance t of the local search and of the first gather, sigmas (3.0).
    gate_sigma: the band of the re-gathers around the refitted line, of the junction
        reassignment and of the end test, sigmas (3.5).
    c_l: window size, readings (12).
    m: hypotheses per window (16).
    k: advance of the reference after an unsuccessful local search, and the largest slide of
        a window after the reference, readings (4).
    c_min: minimum weighted consensus C* of a successful local search, readings (4.0).
    min_run: runs (adaptive breakpoint detector) of a line's readings shorter than this are
        dropped, readings (5).
    min_points: a line needs at least this many readings (10; the same field in SMSMParams
        and IEPFParams).
    min_range: readings at or below this are no returns, metres (0.01).
    free_space_sigmas: a segment is cut where a ray meets it and returns more than this many
        ``sigma`` beyond or in front of it along the ray (5.0; :mod:`mapping.freespace`; the
        same field in SMSMParams and IEPFParams); a reading that far off its line along its
        own beam leaves the line before the final fit (the beam test).
    """

    sigma: float = 0.03
    t_sigma: float = 3.0
    gate_sigma: float = 3.5
    c_l: int = 12
    m: int = 16
    k: int = 4
    c_min: float = 4.0
    min_run: int = 5
    min_points: int = 10
    min_range: float = 0.01
    free_space_sigmas: float = 5.0

    def __post_init__(self) -> None:
        def count(v, lo):
            return isinstance(v, int) and not isinstance(v, bool) and v >= lo

        check_fields(self, [
            *shared_checks(self),
            ("t_sigma", self.t_sigma > 0, "> 0 (sigmas)"),
            ("gate_sigma", self.gate_sigma > 0, "> 0 (sigmas)"),
            ("c_l", count(self.c_l, 3), "an int >= 3 (readings)"),
            ("m", count(self.m, 1), "an int >= 1"),
            ("k", count(self.k, 1), "an int >= 1 (readings)"),
            ("c_min", self.c_min >= 0, ">= 0 (readings)"),
            ("min_run", count(self.min_run, 1), "an int >= 1 (readings)"),
        ])

    @property
    def t(self) -> float:
        """The MSAC tolerance t, metres."""
        return self.t_sigma * self.sigma


def compiled_available() -> bool:
    """Whether the compiled kernel can be used here (numba importable)."""
    return importlib.util.find_spec("numba") is not None


def compiled_kernels() -> tuple:
    """WSAC's numba-compiled entry points (``valid_readings``, ``wsac_kernel``): what a
    warm-up compiles or loads from numba's on-disk cache. ImportError without numba."""
    from mapping import _wsac_numba

    return _wsac_numba.valid_readings, _wsac_numba.wsac_kernel


def _kernels(compiled: bool):
    if compiled:
        from mapping import _wsac_numba as kernels
    else:
        from mapping import _wsac_kernel as kernels
    return kernels


def _pairs(c_l: int) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.triu_indices(c_l, 1)
    return i.astype(np.int64), j.astype(np.int64)


def extract_wsac(ranges: np.ndarray, angles: np.ndarray, params: WSACParams, rng: np.random.Generator,
                 compiled: bool | None = None) -> ExtractedLines:
    """WSAC lines of one scan, sorted by their first reading (a list of `Line` that also
    carries them as arrays: `mapping.lineset.ExtractedLines`).

    ranges: metres (NaN = no return); angles: radians; validated by the caller
    (`mapping.extract_lines`). compiled: run the numba-compiled kernel (True), the same
    kernel interpreted (False), or compiled when numba is importable (None). Both give the
    same lines for the same ``rng``.
    """
    if compiled is None:
        compiled = compiled_available()
    kernels = _kernels(compiled)
    ranges = np.ascontiguousarray(ranges, dtype=np.float64)
    angles = np.ascontiguousarray(angles, dtype=np.float64)
    scan_index, rho, phi, x, y = kernels.valid_readings(ranges, angles, float(params.min_range))
    n = rho.size
    if n < max(params.min_points, params.c_l):
        return _no_lines()
    pair_i, pair_j = _pairs(params.c_l)
    n_combos = (params.k + 1) * pair_i.size
    # Random draws for the whole scan at once (reused cyclically in the rare scans that need more).
    draws = (rng.random((n // params.k + 16, params.m)) * n_combos).astype(np.int64)
    sigma = float(params.sigma)
    label, r, alpha, cov, ends, first, seg_line, seg_lo, seg_hi, seg_ends = kernels.wsac_kernel(
        x, y, rho, phi, draws, pair_i, pair_j, params.c_l, params.k, params.m, float(params.c_min), params.t,
        params.gate_sigma * sigma, params.min_run, params.min_points, sigma, params.free_space_sigmas * sigma,
    )  # fmt: skip
    if r.size == 0:
        return _no_lines()
    return _lines(scan_index, label, r, alpha, cov, ends, first, seg_line, seg_lo, seg_hi, seg_ends)


#: The points of a LineSet without readings (empty: nothing to write into, shared).
_NO_POINTS, _NO_OWNERS = np.zeros((0, 2)), np.zeros(0, dtype=np.intp)


def _no_lines() -> ExtractedLines:
    return ExtractedLines([], LineSet.empty(), np.zeros(0, dtype=np.intp))


def _lines(scan_index, label, r, alpha, cov, ends, first, seg_line, seg_lo, seg_hi, seg_ends) -> ExtractedLines:
    """The kernel's arrays as `Line` objects (readings as scan indices), by first reading,
    with the same lines as a `LineSet` (`ExtractedLines`: the lines share its arrays). Every
    line of the kernel has a segment (it drops a line whose pieces were all single readings)."""
    n = r.size
    order = np.argsort(first, kind="stable")
    rank = np.empty(n + 1, dtype=np.intp)  # each kernel line's place in the result; rank[-1]: no line
    rank[order], rank[n] = np.arange(n), n
    line_of = rank[label]
    by_line = np.argsort(line_of, kind="stable")  # stable: scan order within a line
    counts = np.bincount(line_of, minlength=n + 1)[:n]
    bounds = np.zeros(n + 1, dtype=np.intp)
    np.cumsum(counts, out=bounds[1:])
    indices = scan_index[by_line[:bounds[n]]].astype(np.intp, copy=False)
    seg_order = np.argsort(rank[seg_line], kind="stable")  # the kernel writes a line's pieces in order
    segment_line = rank[seg_line[seg_order]]
    arrays = frozen_instance(LineSet, r=r[order], alpha=alpha[order], covariance=cov[order],
                             segments=seg_ends[seg_order].reshape(-1, 2, 2), segment_line=segment_line,
                             points=_NO_POINTS, point_line=_NO_OWNERS, n_points=counts.astype(np.intp, copy=False))
    segs, line_covariance, line_ends = arrays.segments, arrays.covariance, ends[order]
    base = bounds[segment_line]
    pieces_of: list[list[Segment]] = [[] for _ in range(n)]
    for k, (li, lo, hi) in enumerate(zip(segment_line.tolist(), (base + seg_lo[seg_order]).tolist(),
                                         (base + seg_hi[seg_order]).tolist(), strict=True)):
        pieces_of[li].append(frozen_instance(Segment, start=segs[k, 0], end=segs[k, 1], indices=indices[lo:hi]))
    b = bounds.tolist()
    lines = [frozen_instance(Line, r=rk, alpha=ak, indices=indices[b[k]:b[k + 1]], start=line_ends[k, :2],
                             end=line_ends[k, 2:], covariance=line_covariance[k], n_points=b[k + 1] - b[k],
                             segments=tuple(pieces_of[k]))
             for k, (rk, ak) in enumerate(zip(arrays.r.tolist(), arrays.alpha.tolist(), strict=True))]
    return ExtractedLines(lines, arrays, indices)
