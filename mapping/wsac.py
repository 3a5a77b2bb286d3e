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

Our additions, each one fixing a failure seen on the benchmark: the first refit uses
only the runs the window lies on (a hypothesis crossing two walls otherwise settles
between them); pieces of a line shorter than ``min_run`` or not predicted by its main
piece are dropped (a reading of another surface on the extension of a wall seen at
grazing incidence has high leverage); collinear lines are merged; at junctions each
reading goes to the nearest line that reaches it, judged by each line's fit without the
readings that lie in two lines' bands (``junction_core``), again after the completion;
lines whose orientation the readings do not determine (``max_alpha_std``) are dropped.

The defaults, and the benchmark evidence behind each stage and value, are in docs/tuning.md.
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from mapping._params import check_fields
from mapping.breakpoints import BreakpointParams
from mapping.fit import LineFit, line_covariance, make_line, tls_params
from mapping.line import Line, Segment

__all__ = ["WSACParams", "extract_wsac"]

FIT_KINDS = ("tls", "wtls", "range")


@dataclass(frozen=True)
class WSACParams:
    """Parameters of WSAC. Lengths in metres, angles in radians, counts in readings.

    Defaults in parentheses; how each was chosen (the sweeps, old values, the walls that
    failed) is in docs/tuning.md.

    sigma: range noise standard deviation of the scanner, metres (0.03, the LMS2xx). The
        tolerances below are multiples of it.
    t_sigma: the MSAC tolerance t of the local search, in sigmas (3.0: t = 9 cm).
    gate_sigma: the tolerance of the re-gathers around the refitted line, in sigmas (3.5: at
        3.0 a short wall whose first refit is tilted by noise locks out its own end readings).
    first_gather_sigma: the tolerance of the global gather around the best hypothesis, in
        sigmas (3.0 = t); wider lets the first refit of a short, noisy wall see all of it.
    c_l: window size, readings (12).
    k_d: slide constant: a window starts 0..k_d readings after l (4).
    m: hypotheses per window (16).
    k: advance of l after an unsuccessful local search, readings (4).
    c_min: minimum weighted consensus C* of a successful local search, readings (4.0: a
        15-18-reading wall at 40 % spurious has no window of consensus 5).
    min_run: runs of the gathered readings shorter than this are dropped, readings (5).
    min_points: a line needs at least this many readings, readings (10).
    min_length: a line must span at least this, metres (0.2).
    refit_iterations: at most this many refit + re-gather rounds after the first gather; they
        stop early when the re-gathered readings do not change (5).
    fit: final fit: "tls", "wtls" (MSAC weights 1 - e^2/gate^2) or "range" (WTLS with the
        inverse variances of range noise, 1 / cos^2(beam to normal) capped at 10: maximum
        likelihood for a range scanner) ("range").
    merge_sigma: two lines within ``merge_angle`` and ``merge_offset`` of each other are merged
        when the fit of their union keeps >= 90 % of each one's readings within merge_sigma
        sigmas (3.0); 0 disables it.
    merge_angle, merge_offset: the candidates of that merge test, radians and metres (0.8, 0.5).
        The union test decides; this only pre-selects (at 5 cm two interleaved pieces of one
        short wall can disagree by 0.3-0.6 rad).
    merge_again: merge once more after the reassignment and the completion (True): moving the
        readings at junctions can leave a wall as two pieces.
    end_sigma, end_trim: before the final fit, an end reading of a line is dropped while its
        residual to the TLS line of the line's other readings exceeds ``end_sigma`` prediction
        standard deviations, at most ``end_trim`` readings per end, never below ``min_points``
        (3.5, 8; end_sigma 0 disables it). The prediction variance is the reading's orthogonal
        range noise, sigma^2 max(cos^2(beam to normal), 0.1), plus that line's extrapolation to
        it (`_Scan.end_outlier`): a reading of another surface a short line took after it tilted,
        or the end of the other wall at a corner taken by a wall seen at grazing incidence.
    max_alpha_std: a line whose fitted alpha has a standard deviation (from its covariance)
        above this is dropped, radians (0.2): a short noisy piece whose orientation the readings
        do not determine (a 0.3-0.5 m sliver at 1.8 m has a CRB alpha std of 0.14-0.17 rad at 5 cm).
    complete: after the loop, give each line the runs of unexplained readings within its
        prediction band (collinear pieces beyond an occluder a short piece's fit missed) (True).
    complete_min_run: the shortest run the completion adds, readings (3: the band is narrow).
    max_band: the prediction bands of the completion and of the piece test widen with the
        extrapolation uncertainty up to this factor of their base (2.0; unbounded, a line fitted
        on a short piece took readings 1.9 m away on a real log).
    band_regather: the re-gathers after each refit use the line's prediction band (``gate_sigma``
        sigmas of reading noise plus the refitted line's extrapolation uncertainty, capped at
        ``max_band``) instead of a fixed band (False: measured worse on the benchmark).
    junction_core: at junctions, each reading within the band of two lines goes to the nearer
        line as fitted WITHOUT such ambiguous readings (True; False: as fitted with them, so a
        line found first keeps the other wall's readings near the corner that biased it).
    min_range: readings at or below this are no returns, metres (0.01).
    gap, gap_readings: a line's readings are split into segments where consecutive ones are
        more than ``gap_readings`` readings (6) and more than ``gap`` metres (0.25) apart along
        the line, or more than ``max_step`` metres (1.0) apart whatever the readings between;
        segments shorter than ``min_run`` are dropped from the line (a few readings of another
        surface where it crosses the extension of a wall seen at grazing incidence).
    free_space_sigmas: the free-space rule (:mod:`mapping.freespace`): a segment is cut where a
        ray meets it and returns more than this many ``sigma`` beyond it (5.0; the same field
        in SMSMParams and IEPFParams).
    breakpoints: the adaptive breakpoint detector (its sigma_r defaults to ``sigma``).
    seed: default seed of the random search when extract_lines gets none (None = fresh entropy).
    backend: "numpy" (the reference implementation), "numba" (the same algorithm compiled,
        same draws and decisions, ~10-20x faster; needs the numba package) or "auto" (numba
        when importable, else numpy) ("auto").
    """

    sigma: float = 0.03
    t_sigma: float = 3.0
    gate_sigma: float = 3.5
    first_gather_sigma: float = 3.0
    c_l: int = 12
    k_d: int = 4
    m: int = 16
    k: int = 4
    c_min: float = 4.0
    min_run: int = 5
    min_points: int = 10
    min_length: float = 0.2
    refit_iterations: int = 5
    fit: str = "range"
    merge_sigma: float = 3.0
    merge_angle: float = 0.8
    merge_offset: float = 0.5
    merge_again: bool = True
    end_sigma: float = 3.5
    end_trim: int = 8
    min_range: float = 0.01
    gap: float = 0.25
    gap_readings: int = 6
    max_step: float = 1.0
    max_alpha_std: float = 0.2
    complete: bool = True
    complete_min_run: int = 3
    max_band: float = 2.0
    band_regather: bool = False
    junction_core: bool = True
    free_space_sigmas: float = 5.0
    breakpoints: BreakpointParams | None = None
    seed: int | None = None
    backend: str = "auto"
    _bp: BreakpointParams = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        checks = [
            ("sigma", self.sigma > 0, "> 0 (metres)"),
            ("t_sigma", self.t_sigma > 0, "> 0"),
            ("gate_sigma", self.gate_sigma > 0, "> 0"),
            ("first_gather_sigma", self.first_gather_sigma > 0, "> 0"),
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
            ("merge_angle", self.merge_angle >= 0, ">= 0 (radians)"),
            ("merge_offset", self.merge_offset >= 0, ">= 0 (metres)"),
            ("end_sigma", self.end_sigma >= 0, ">= 0 (0 = off)"),
            ("end_trim", isinstance(self.end_trim, int) and self.end_trim >= 0, "an int >= 0"),
            ("min_range", self.min_range >= 0, ">= 0 (metres)"),
            ("max_step", self.max_step > 0, "> 0 (metres)"),
            ("max_band", self.max_band >= 1, ">= 1"),
            ("max_alpha_std", self.max_alpha_std > 0, "> 0 (radians)"),
            ("free_space_sigmas", self.free_space_sigmas > 0, "> 0 (sigmas)"),
            ("complete_min_run", isinstance(self.complete_min_run, int) and self.complete_min_run >= 1, "an int >= 1"),
            ("backend", self.backend in ("auto", "numpy", "numba"), "one of ('auto', 'numpy', 'numba')"),
        ]
        check_fields(self, checks)
        bp = self.breakpoints if self.breakpoints is not None else BreakpointParams(sigma_r=self.sigma)
        object.__setattr__(self, "_bp", bp)

    @property
    def t(self) -> float:
        """The MSAC tolerance t, metres."""
        return self.t_sigma * self.sigma


@functools.lru_cache(maxsize=32)
def _hypothesis_tables(c_l: int, k_d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (slide k_s, pair of window readings) combination, as offsets from the reference.

    Returns (first, second, mask): the two sampled readings' offsets in the extended
    window of ``c_l + k_d`` readings after the reference, and the 0/1 mask of the
    ``c_l`` window readings the hypothesis is scored on. Drawing a combination
    uniformly draws k_s uniformly in 0..k_d and then a uniform pair of distinct readings.
    """
    i1, i2 = np.triu_indices(c_l, 1)
    slide = np.repeat(np.arange(k_d + 1), i1.size)
    first = slide + np.tile(i1, k_d + 1)
    second = slide + np.tile(i2, k_d + 1)
    offsets = np.arange(c_l + k_d)
    mask = ((offsets >= slide[:, None]) & (offsets < slide[:, None] + c_l)).astype(float)
    for table in (first, second, mask):
        table.flags.writeable = False
    return first, second, mask


class _Scan:
    """The valid readings of one scan as arrays, and the lean vectorised steps of WSAC on them."""

    def __init__(self, ranges: np.ndarray, angles: np.ndarray, params: WSACParams):
        valid = np.isfinite(ranges) & (ranges > params.min_range)
        self.scan_index = np.flatnonzero(valid)
        self.rho = ranges[self.scan_index]
        self.phi = angles[self.scan_index]
        self.xy1 = np.empty((self.rho.size, 3))
        self.xy1[:, 0] = self.rho * np.cos(self.phi)
        self.xy1[:, 1] = self.rho * np.sin(self.phi)
        self.xy1[:, 2] = 1.0
        self.x = self.xy1[:, 0]
        self.y = self.xy1[:, 1]
        self.params = params
        self.lam = params._bp.lambda_angle
        self.three_sigma_r = 3.0 * params._bp.sigma_r
        self.max_band2 = params.max_band**2

    def local_search(self, remaining, refs, combos, tables) -> tuple[np.ndarray, np.ndarray]:
        """Algorithm 3 for several reference positions at once.

        refs: (B,) first positions of the extended windows in ``remaining``;
        combos: (B, m) drawn hypothesis combinations. Returns (best consensus (B,),
        best line (B, 3) as (cos a, sin a, -r) up to a common scale with a unit normal).
        """
        first, second, mask = tables
        p1 = self.xy1[remaining[refs[:, None] + first[combos]]]  # (B, m, 3)
        p2 = self.xy1[remaining[refs[:, None] + second[combos]]]
        normal = np.empty_like(p1)
        normal[..., 0] = p1[..., 1] - p2[..., 1]
        normal[..., 1] = p2[..., 0] - p1[..., 0]
        norm = np.hypot(normal[..., 0], normal[..., 1])
        norm[norm == 0] = np.inf  # coincident readings: a null hypothesis
        normal[..., :2] /= norm[..., None]
        normal[..., 2] = -(p1[..., 0] * normal[..., 0] + p1[..., 1] * normal[..., 1])
        normal[..., 2][norm == np.inf] = np.inf  # a null hypothesis explains nothing
        window = self.xy1[remaining[refs[:, None] + np.arange(mask.shape[1])]]  # (B, L, 3)
        e = np.matmul(normal, window.transpose(0, 2, 1)) * (1.0 / self.params.t)  # (B, m, L)
        consensus = (np.maximum(1.0 - e * e, 0.0) * mask[combos]).sum(axis=2)
        best = consensus.argmax(axis=1)
        rows = np.arange(refs.size)
        return consensus[rows, best], normal[rows, best]

    def gather(self, line: np.ndarray, tol: float, alive: np.ndarray) -> np.ndarray:
        """Positions of the alive readings within ``tol`` metres of ``line`` = (cos a, sin a, -r)."""
        return np.flatnonzero((np.abs(self.xy1 @ line) < tol) & alive)

    def gather_band(self, r: float, alpha: float, fitted_on: np.ndarray, gate: float, alive: np.ndarray) -> np.ndarray:
        """Alive readings within ``gate`` prediction standard deviations (in units of sigma) of a line.

        The tolerance at a reading is ``gate * sqrt(1 + 1/n + (t - t_mean)^2 / S_tt)``: its own
        noise plus the uncertainty of the line fitted on ``fitted_on`` (n readings at positions
        t along the line) extrapolated to it.
        """
        ca, sa = math.cos(alpha), math.sin(alpha)
        t_fit = self.y[fitted_on] * ca - self.x[fitted_on] * sa
        t_mean = float(t_fit.mean())
        dt = t_fit - t_mean
        s_tt = max(float(dt @ dt), 1e-12)
        e = self.xy1 @ np.array([ca, sa, -r])
        t = self.y * ca - self.x * sa - t_mean
        tol2 = (gate * gate) * np.minimum(1.0 + 1.0 / fitted_on.size + t * t * (1.0 / s_tt), self.max_band2)
        return np.flatnonzero((e * e < tol2) & alive)

    def long_runs(self, members: np.ndarray, seed_span: tuple[int, int] | None = None, min_run: int = 0):
        """``members`` less the readings in runs shorter than min_run (adaptive breakpoints).

        With ``seed_span`` = (first, last) positions of a window, also returns the kept
        members of the runs that overlap the window (the seed of the refit).
        """
        if members.size < 2:
            empty = members[:0]
            return empty if seed_span is None else (empty, empty)
        pm = self.phi[members]
        xm = self.x[members]
        ym = self.y[members]
        dphi = np.abs(pm[1:] - pm[:-1])
        dx = xm[1:] - xm[:-1]
        dy = ym[1:] - ym[:-1]
        with np.errstate(divide="ignore", invalid="ignore"):
            d_max = self.rho[members[:-1]] * np.sin(dphi) / np.sin(self.lam - dphi) + self.three_sigma_r
        brk = (dx * dx + dy * dy > d_max * d_max) | (dphi >= self.lam)
        cut = np.flatnonzero(brk)
        bounds = np.empty(cut.size + 2, dtype=np.intp)
        bounds[0] = 0
        bounds[1:-1] = cut + 1
        bounds[-1] = members.size
        lengths = bounds[1:] - bounds[:-1]
        long = lengths >= (min_run or self.params.min_run)
        kept = members[np.repeat(long, lengths)]
        if seed_span is None:
            return kept
        lo, hi = seed_span
        seed = long & (members[bounds[1:] - 1] >= lo) & (members[bounds[:-1]] <= hi)
        return kept, members[np.repeat(seed, lengths)]

    def prune_pieces(
        self, members: np.ndarray, r: float, alpha: float, min_run: int = 0, completed: np.ndarray | None = None,
        completed_min_run: int = 0,
    ) -> np.ndarray | None:
        """Mask of the pieces of a line to keep, or None if all are kept (our addition).

        Pieces are split like `make_line` segments: where consecutive members are more than
        ``gap_readings`` scan readings and more than ``gap`` metres (along the line) apart.
        Pieces of fewer than min_run readings are dropped (a reading of another surface on the
        line's extension, seen at grazing incidence, passes the breakpoint detector but has
        high leverage). Then the line of the largest piece alone must predict every other
        piece: at least 80 % of a piece's readings within 3 standard deviations of the
        prediction (reading noise plus the extrapolation of the piece's own fit), else the
        piece (a short run of another wall the line happens to cross) is dropped.
        ``completed`` (per reading of the scan: given by the completion) keeps a piece of
        completed_min_run or more readings that holds such a reading.
        """
        ca, sa = math.cos(alpha), math.sin(alpha)
        xm, ym = self.x[members], self.y[members]
        along = ym * ca - xm * sa
        jump = self.scan_index[members[1:]] - self.scan_index[members[:-1]]
        step = np.abs(along[1:] - along[:-1])
        cut = np.flatnonzero(((jump > self.params.gap_readings) & (step > self.params.gap)) | (step > self.params.max_step))
        if cut.size == 0:
            return None
        bounds = np.concatenate(([0], cut + 1, [members.size]))
        lengths = bounds[1:] - bounds[:-1]
        keep = lengths >= (min_run or self.params.min_run)
        if completed is not None:
            given = np.add.reduceat(completed[members].astype(np.intp), bounds[:-1]) > 0
            keep |= given & (lengths >= completed_min_run)
        if keep.sum() >= 2:
            main = int(np.argmax(lengths))
            lo, hi = bounds[main], bounds[main + 1]
            r0, a0 = tls_params(xm[lo:hi], ym[lo:hi])
            c0, s0 = math.cos(a0), math.sin(a0)
            t_main = ym[lo:hi] * c0 - xm[lo:hi] * s0
            t_mean = float(t_main.mean())
            s_tt = float(((t_main - t_mean) ** 2).sum())
            n_main = hi - lo
            sigma2 = self.params.sigma**2
            t = ym * c0 - xm * s0 - t_mean
            band2 = 9.0 * sigma2 * np.minimum(1.0 + 1.0 / n_main + t * t / max(s_tt, 1e-12), self.max_band2)
            e = xm * c0 + ym * s0 - r0
            inside = np.add.reduceat((e * e < band2).astype(float), bounds[:-1]) / lengths
            keep &= inside >= 0.8
        if keep.all():
            return None
        return np.repeat(keep, lengths)

    def end_outlier(self, members: np.ndarray, end: int, z2sigma2: float) -> bool:
        """Is reading ``members[end]`` off the TLS line of the other ``members`` (our addition)?

        Off: its residual exceeds ``sqrt(z2sigma2)`` prediction standard deviations. The
        prediction variance is the reading's orthogonal range noise plus the extrapolation of
        that line to it; range noise is ``sigma |cos(beam to normal)|`` across the line (floored
        at sqrt(0.1), as the "range" weights), so a wall seen at grazing incidence predicts
        tightly and the end of the other wall at a corner stands out.
        """
        core = np.delete(members, end)
        xc, yc = self.x[core], self.y[core]
        r0, a0 = tls_params(xc, yc)
        c0, s0 = math.cos(a0), math.sin(a0)
        t_core = yc * c0 - xc * s0
        t_mean = float(t_core.mean())
        cos_core = (xc * c0 + yc * s0) / self.rho[core]
        f2_mean = float(np.maximum(cos_core * cos_core, 0.1).mean())
        s_tt = float(((t_core - t_mean) ** 2).sum())
        i = members[end]
        t = float(self.y[i] * c0 - self.x[i] * s0) - t_mean
        e = float(self.x[i] * c0 + self.y[i] * s0) - r0
        cos_inc = float(self.x[i] * c0 + self.y[i] * s0) / float(self.rho[i])
        f2 = max(cos_inc * cos_inc, 0.1)
        return e * e > z2sigma2 * (f2 + f2_mean * (1.0 / core.size + t * t / max(s_tt, 1e-12)))

    def trim_ends(self, members: np.ndarray) -> np.ndarray:
        """``members`` without the end readings that the rest of the line does not predict (our addition).

        A reading of another surface next to a short wall's end joins the wall's band once it has
        tilted the line; it is a high-leverage end reading. Up to ``end_trim`` readings are peeled
        from the first end, then from the last, while the line keeps more than ``min_points``.
        """
        p = self.params
        z2sigma2 = (p.end_sigma * p.sigma) ** 2
        lo, hi = 0, members.size
        for _ in range(p.end_trim):
            if hi - lo <= p.min_points or not self.end_outlier(members[lo:hi], 0, z2sigma2):
                break
            lo += 1
        for _ in range(p.end_trim):
            if hi - lo <= p.min_points or not self.end_outlier(members[lo:hi], hi - lo - 1, z2sigma2):
                break
            hi -= 1
        return members[lo:hi]

    def fit(self, members: np.ndarray, kind: str, r: float, alpha: float) -> tuple[float, float, np.ndarray | None]:
        """(r, alpha, weights) of the fit of ``members``; WTLS weights from the estimate (r, alpha)."""
        xm = self.x[members]
        ym = self.y[members]
        if kind == "tls":
            r, alpha = tls_params(xm, ym)
            return r, alpha, None
        ca, sa = math.cos(alpha), math.sin(alpha)
        if kind == "wtls":
            gate = self.params.gate_sigma * self.params.sigma
            e = (xm * ca + ym * sa - r) * (1.0 / gate)
            w = np.maximum(1.0 - e * e, 0.0) + 1e-9
        else:
            # Range noise sigma along the beam is sigma |cos(beam - normal)| across the line;
            # inverse variances, capped at 10 (beams within ~18 deg of grazing): a higher cap
            # lets a reading of another surface near a grazing end pull the line.
            cos_inc = (xm * ca + ym * sa) / self.rho[members]
            w = 1.0 / np.maximum(cos_inc * cos_inc, 0.1)
        r, alpha = tls_params(xm, ym, w)
        return r, alpha, w


_numba_failed: str | None = None  # why "auto" gave up on the compiled backend, if it did


def _give_up_numba(exc: Exception) -> None:
    global _numba_failed
    _numba_failed = f"{type(exc).__name__}: {exc}"
    warnings.warn(f"WSAC: the numba backend failed ({_numba_failed}); using the numpy path", RuntimeWarning, stacklevel=3)


def _use_numba(params: WSACParams) -> bool:
    if params.backend == "numpy" or (params.backend == "auto" and _numba_failed):
        return False
    try:
        from mapping import _wsac_numba  # noqa: F401
    except ImportError:
        if params.backend == "numba":
            raise ValueError("WSACParams.backend='numba' needs the numba package (pip install numba)") from None
        return False
    return True


@dataclass(frozen=True)
class _ScanArrays:
    """The valid readings of a scan (as `_Scan` has them), prepared by the compiled backend."""

    scan_index: np.ndarray
    rho: np.ndarray
    phi: np.ndarray
    x: np.ndarray
    y: np.ndarray


@functools.lru_cache(maxsize=8)
def _pairs(c_l: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(c_l, 1)


def _extract_numba(scan: _ScanArrays, draws: np.ndarray, params: WSACParams) -> list[Line]:
    from mapping._wsac_numba import FIT_CODES, wsac_kernel

    pair_i, pair_j = _pairs(params.c_l)
    bp = params._bp
    label, r, alpha, cov, ends, first, seg_line, seg_lo, seg_hi, seg_ends = wsac_kernel(
        scan.x, scan.y, scan.rho, scan.phi, scan.scan_index, draws, pair_i, pair_j,
        params.c_l, params.k_d, params.k, float(params.c_min), params.t, params.first_gather_sigma * params.sigma,
        params.gate_sigma * params.sigma,
        params.min_run, params.min_points, params.refit_iterations, FIT_CODES[params.fit],
        bp.lambda_angle, 3.0 * bp.sigma_r, params.gap, params.gap_readings, params.max_step, params.sigma,
        params.merge_sigma, params.min_length, params.max_alpha_std, params.complete, params.complete_min_run,
        params.max_band**2, params.band_regather, params.junction_core, params.merge_angle, params.merge_offset,
        params.merge_again, params.end_sigma, params.end_trim,
    )  # fmt: skip
    if r.size == 0:
        return []
    # The readings of every line in one pass: stable sort by line keeps scan order within each.
    on_line = np.flatnonzero(label >= 0)
    by_line = on_line[np.argsort(label[on_line], kind="stable")]
    bounds = np.concatenate(([0], np.cumsum(np.bincount(label[on_line], minlength=r.size)))).tolist()
    all_indices = scan.scan_index[by_line]
    seg_line, seg_lo, seg_hi = seg_line.tolist(), seg_lo.tolist(), seg_hi.tolist()
    segments_of: list[list[Segment]] = [[] for _ in range(r.size)]
    for s_i, li in enumerate(seg_line):
        base = bounds[li]
        segments_of[li].append(
            Segment(start=seg_ends[s_i, :2], end=seg_ends[s_i, 2:], indices=all_indices[base + seg_lo[s_i] : base + seg_hi[s_i]])
        )
    r_list, a_list = r.tolist(), alpha.tolist()
    lines = []
    for li in np.argsort(first, kind="stable").tolist():
        indices = all_indices[bounds[li] : bounds[li + 1]]
        lines.append(
            Line(
                r=r_list[li], alpha=a_list[li], indices=indices, start=ends[li, :2], end=ends[li, 2:],
                covariance=cov[li], n_points=len(indices), segments=tuple(segments_of[li]),
            )  # fmt: skip
        )
    return lines


def _line_vector(r: float, alpha: float) -> np.ndarray:
    return np.array([math.cos(alpha), math.sin(alpha), -r])


def extract_wsac(ranges: np.ndarray, angles: np.ndarray, params: WSACParams, rng: np.random.Generator) -> list[Line]:
    """WSAC lines of one scan. ``ranges`` metres (NaN = no return), ``angles`` radians, validated by the caller."""
    c_l, k_d, m, k = params.c_l, params.k_d, params.m, params.k
    tables = _hypothesis_tables(c_l, k_d)
    n_combos = tables[0].size
    fast = _use_numba(params)
    if fast:
        try:
            from mapping._wsac_numba import valid_readings

            scan = _ScanArrays(*valid_readings(ranges, angles, params.min_range))
        except Exception as exc:  # a numba that cannot compile here: "auto" falls back to numpy
            if params.backend == "numba":
                raise
            _give_up_numba(exc)
            fast = False
    if not fast:
        scan = _Scan(ranges, angles, params)
    n = scan.rho.size
    if n < max(params.min_points, c_l):
        return []
    # Random draws for the whole scan at once (reused cyclically in the rare scans that need
    # more windows); both backends consume them identically.
    draws = (rng.random((n // k + 16, m)) * n_combos).astype(np.intp)
    if fast:
        try:
            return _extract_numba(scan, draws, params)
        except Exception as exc:
            if params.backend == "numba":
                raise
            _give_up_numba(exc)
            scan = _Scan(ranges, angles, params)  # same draws: the numpy path gives the same lines
    gate = params.gate_sigma * params.sigma
    first_gather = params.first_gather_sigma * params.sigma
    used = 0

    alive = np.ones(n, dtype=bool)
    remaining = np.arange(n)
    found: list[tuple[np.ndarray, float, float]] = []  # (positions, r, alpha)
    ref = 0
    chunk = 1  # windows evaluated at once: 1 after a success, doubling over failures
    while ref <= remaining.size - c_l:
        nrem = remaining.size
        if nrem < c_l + k_d:  # fewer readings than an extended window: shrink the slide
            tables = _hypothesis_tables(c_l, nrem - c_l)
            n_combos = tables[0].size
        last = nrem - tables[2].shape[1]
        n_win = min(chunk, (nrem - c_l - ref) // k + 1)
        combos = draws[(used + np.arange(n_win)) % draws.shape[0]] % n_combos
        used += n_win
        refs = np.minimum(ref + k * np.arange(n_win), last)
        consensus, hypotheses = scan.local_search(remaining, refs, combos, tables)
        ok = consensus >= params.c_min
        hit = int(ok.argmax())
        if not ok[hit]:
            ref += k * n_win
            chunk *= 2
            continue
        ref += k * hit
        chunk = 1
        # Algorithm 4: gather over the whole remaining scan, drop short runs, refit, re-gather.
        window_ref = int(refs[hit])
        span = (int(remaining[window_ref]), int(remaining[min(window_ref + tables[2].shape[1], nrem) - 1]))
        members, seed = scan.long_runs(scan.gather(hypotheses[hit], first_gather, alive), span)
        if members.size < params.min_points or seed.size < 2:
            ref += k
            continue
        # Our addition: the first refit uses only the runs the window lies on, so that a
        # hypothesis crossing two walls does not settle between them; the re-gathers then
        # collect every piece of the wall across the scan.
        r_line, a_line = tls_params(scan.x[seed], scan.y[seed])
        fitted_on = seed
        for _ in range(params.refit_iterations):
            if params.band_regather:
                band = scan.gather_band(r_line, a_line, fitted_on, gate, alive)
            else:
                band = scan.gather(_line_vector(r_line, a_line), gate, alive)
            regathered = scan.long_runs(band)
            if regathered.size < params.min_points:
                break
            if regathered.size == members.size and np.array_equal(regathered, members):
                break  # converged
            members = regathered
            fitted_on = members
            r_line, a_line, _ = scan.fit(members, params.fit, r_line, a_line)
        pieces = scan.prune_pieces(members, r_line, a_line)
        if pieces is not None:
            members = members[pieces]
            if members.size < params.min_points:
                ref += k
                continue
            r_line, a_line, _ = scan.fit(members, params.fit, r_line, a_line)
        found.append((members, r_line, a_line))
        ref_position = remaining[ref]
        alive[members] = False
        remaining = np.flatnonzero(alive)
        ref = int(np.searchsorted(remaining, ref_position))

    found = _reassign(_merge_collinear(found, scan, params), scan, params)
    completed = None  # readings the completion gave to a line
    if params.complete and found:
        free = np.ones(n, dtype=bool)
        free[np.concatenate([f[0] for f in found])] = False
        before = free.copy()
        # The completion extends lines: readings near a junction may now have a nearer line.
        found = _reassign(_complete(found, scan, params, free), scan, params)
        completed = before & ~free
    if params.merge_again:  # the moves of the reassignment can leave two pieces of one wall
        found = _merge_collinear(found, scan, params)
    # A piece shorter than min_run survives only if the completion gave it a reading: a piece
    # found in the loop that the reassignment whittled below min_run (a crossing wall's
    # readings moved to that wall's line) is a remnant, not a collinear piece.
    lines = []
    for members, r_line, a_line in found:
        # again: merges and moves add pieces
        pieces = scan.prune_pieces(members, r_line, a_line, params.min_run, completed, params.complete_min_run)
        if pieces is not None:
            members = members[pieces]
        if params.end_sigma > 0 and members.size > params.min_points:
            members = scan.trim_ends(members)
        if members.size < params.min_points:
            continue
        xs, ys = scan.x[members], scan.y[members]
        r_line, a_line, w = scan.fit(members, params.fit, r_line, a_line)
        cov, rms = line_covariance(xs, ys, r_line, a_line, w=w)
        if not cov[1, 1] <= params.max_alpha_std**2:
            continue  # orientation not determined: a short, noisy piece
        line = make_line(
            xs, ys, scan.scan_index[members], LineFit(r_line, a_line, cov, rms), params.gap, params.gap_readings,
            params.max_step,
        )
        if line.length >= params.min_length:
            lines.append(line)
    lines.sort(key=lambda line: int(line.indices[0]))
    return lines


def _complete(found, scan: _Scan, params: WSACParams, free: np.ndarray):
    """Give each line the runs of still unexplained readings its prediction band covers (our addition).

    A line fitted on a short piece of a wall can miss a collinear piece far beyond an
    occluder when the gathers use a fixed band; once every line is found, the leftover
    readings (spurious ones and such pieces) are gathered within ``gate_sigma`` prediction
    standard deviations (reading noise plus the line's extrapolation uncertainty), kept if
    in runs of min_run and predicted by the line's main piece (`_Scan.prune_pieces`).
    """
    gate = params.gate_sigma * params.sigma
    result = []
    for members, r, a in found:
        extra = scan.long_runs(scan.gather_band(r, a, members, gate, free), None, params.complete_min_run)
        if extra.size:
            union = np.union1d(members, extra)
            pieces = scan.prune_pieces(union, r, a, params.complete_min_run)
            if pieces is not None:
                union = union[pieces]
            if union.size > members.size:
                members = union
                r, a, _ = scan.fit(members, params.fit, r, a)
                free[members] = False
        result.append((members, r, a))
    return result


def _reassign(found, scan: _Scan, params: WSACParams):
    """Give each reading to the nearest line that reaches it (our addition).

    The sequential removal of Algorithm 4 lets the first line found at a junction (a stub
    meeting a wall, a corner) take the other wall's readings that lie within its band next to
    the junction; those readings bias both lines. Each line is refitted if its readings changed.
    """
    if len(found) < 2:
        return found
    sizes = np.array([f[0].size for f in found])
    members = np.concatenate([f[0] for f in found])
    owner = np.repeat(np.arange(len(found)), sizes)
    vectors = np.array([_line_vector(r, a) for _, r, a in found])  # (L, 3)
    xy1 = scan.xy1[members]
    dist = np.abs(xy1 @ vectors.T)  # (N, L)
    # Position along each line; a reading may only move to a line whose readings extend to
    # within ``gap`` of it (a junction), not to the far extension of a line.
    along = xy1[:, 1:2] * vectors[:, 0] - xy1[:, 0:1] * vectors[:, 1]  # (N, L)
    rows = np.arange(members.size)
    own_along = along[rows, owner]
    starts = np.concatenate(([0], np.cumsum(sizes)[:-1]))
    lo = np.minimum.reduceat(own_along, starts) - params.gap
    hi = np.maximum.reduceat(own_along, starts) + params.gap
    gate = params.gate_sigma * params.sigma
    far = (along < lo) | (along > hi) | (dist >= gate)
    far[rows, owner] = False
    if params.junction_core:
        # Judge the readings near a junction by each line's fit without them: a line found
        # first fits some readings of the other wall and is pulled towards them.
        near = ~far
        near[rows, owner] = False
        ambiguous = near.any(axis=1)
        if ambiguous.any():
            for i in np.unique(owner[ambiguous]).tolist():
                core = members[(owner == i) & ~ambiguous]
                if core.size >= params.min_points:
                    _, r, a = found[i]
                    r, a, _ = scan.fit(core, params.fit, r, a)
                    vectors[i] = _line_vector(r, a)
            dist = np.abs(xy1 @ vectors.T)
    dist[far] = np.inf
    nearest = dist.argmin(axis=1)
    moved = nearest != owner
    if not moved.any():
        return found
    changed = set(owner[moved]) | set(nearest[moved])
    result = []
    for i, (mem, r, a) in enumerate(found):
        if i in changed:
            mem = np.sort(members[nearest == i])
            if mem.size < params.min_points:
                continue
            r, a, _ = scan.fit(mem, params.fit, r, a)
        result.append((mem, r, a))
    return result


def _merge_collinear(found, scan: _Scan, params: WSACParams):
    """Merge found lines that are one line (our addition to the paper).

    Two lines within ``merge_angle`` and ``merge_offset`` of each other are merged when the line fitted
    to their union keeps at least 90 % of each one's readings within ``merge_sigma`` sigmas:
    pieces of one wall whose separate fits disagree only by their extrapolation error.
    """
    if params.merge_sigma <= 0 or len(found) < 2:
        return found
    limit = params.merge_sigma * params.sigma
    found = list(found)
    i = 0
    while i < len(found):
        j = i + 1
        while j < len(found):
            mi, ri, ai = found[i]
            mj, rj, aj = found[j]
            if abs(math.remainder(ai - aj, 2 * math.pi)) > params.merge_angle or abs(ri - rj) > params.merge_offset:
                j += 1
                continue
            members = np.union1d(mi, mj)
            big = mi.size >= mj.size
            r, a, _ = scan.fit(members, params.fit, ri if big else rj, ai if big else aj)
            line = _line_vector(r, a)
            if (np.abs(scan.xy1[mi] @ line) < limit).mean() < 0.9 or (np.abs(scan.xy1[mj] @ line) < limit).mean() < 0.9:
                j += 1
                continue
            found[i] = (members, r, a)
            del found[j]
            j = i + 1
        i += 1
    return found
