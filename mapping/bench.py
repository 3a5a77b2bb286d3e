"""The line-extraction benchmark: the WSAC paper's synthetic experiment, measured against physics.

What it reproduces (paper section 4.1, ``../shared/paper/NOTES.md``): the
12-wall world of :func:`fixtures.world.paper_world`, scans taken at poses
evenly spaced along the path A..K, 361 readings over 180 deg at 0.5 deg,
32 m maximum range, a fraction (default 20 %) of readings replaced by values
uniform in [0, 32 m], the others with Gaussian range noise (default 3 cm).
Every method sees the very same scans, interleaved scan by scan, so timing
ratios are measured under the same machine load.

How lines are matched to walls (documented because every number depends on it):

1. For every scan, each wall's true line is transformed into the scan frame
   (:meth:`fixtures.world.Wall.in_scan_frame`).
2. A line is *a candidate for* wall w when the majority (``MatchGate.min_share``,
   default more than half) of the readings the line explains were aimed at w
   (the simulator knows which wall each beam hits, spurious or not), and its
   (r, alpha) is within the gate of w's true (r, alpha). The gate is the union
   of a fixed box, ``|dr| <= max_dr`` (0.3 m) and ``|dalpha| <= max_dalpha``
   (0.1 rad), and the physical uncertainty of any estimate from the wall's
   clean readings in that scan: the Mahalanobis distance of (dr, dalpha) under
   the wall's Cramer-Rao covariance C, ``d^T C^-1 d <= chi2`` (13.8, the
   99.9 % point of chi-square with 2 degrees of freedom), inside a hard cap
   ``|dr| <= cap_dr`` (1 m), ``|dalpha| <= cap_dalpha`` (0.5 rad). The fixed box
   is the floor; the CRB term matters only for walls seen in few readings or
   over a short span (15 readings over 0.3 m at 1.8 m and sigma 3 cm: CRB std
   of alpha ~0.09 rad, so an efficient fit leaves a 0.1 rad box one time in
   four). The same gate also admits a line close to the *evidence*: the TLS fit
   of exactly the wall's clean readings in that scan (what an oracle that knew
   which readings are the wall's would estimate). On such short walls the CRB
   is not tight: Monte-Carlo of that oracle on the slivers the benchmark
   misses (20 000 noise draws each) puts it outside the CRB gate in 1.4 %
   (27 readings) to 15 % (15 readings) of draws; a line that agrees with the
   scan's own evidence is the wall's line. dr and dalpha are always measured
   against the true wall. Every method is matched through the same gate. The
   majority rule makes a line match at most one wall.
3. Each wall takes as *its* line the candidate holding most of its clean
   readings; further candidates of the same wall are *fragments*; lines that
   are no wall's candidate are *false lines*.

Per-wall statistics are taken over the scans where the wall has at least
``min_clean`` (15) clean readings (not spurious, finite): detection rate,
lines per detection (the matched line plus its fragments), |dalpha| (mrad)
and |dr| (mm) of the matched line, the % of the readings aimed at the wall
(spurious included, as in the paper's last column: at most ~80 % at 20 %
spurious) that lie on any line matched to the wall, and the % of its clean
readings on the matched line. The "lines" column counts every line matched
to the wall in any scan (the paper's "line qty").

The Cramer-Rao bound (CRB) per wall and scan is that of (r, alpha) from the
wall's clean readings under the simulator's noise model: Gaussian noise of
std sigma *along each beam* at known beam angles (:func:`mapping.fit.cramer_rao_bound`).
Printed are its standard deviations sqrt(diag(CRB)), averaged over the same
scans as the errors, and the ratios mean|d| / mean CRB-std. An efficient
unbiased estimator has mean|d| = sqrt(2/pi) * std ~ 0.80 CRB-std, so a ratio
of 1.5 leaves room for a little inefficiency, none for bias. (Ratios a little
under 0.8 on walls seen in few readings come from the gate: the rare line
with a large error on such a wall is a false line, not a detection.)

WSAC against SMSM in |dr| is compared on the scans where both matched the
wall (a paired t statistic is printed: both methods sit near the CRB, so most
differences are within noise).

Fairness of the set-up: each method's defaults assume a 3 cm sensor; at
another sigma every method is told it by scaling its noise-tied lengths
(:data:`NOISE_FIELDS`, :func:`sensor_params`). Timing: one untimed warm-up call
per method (a JIT backend compiles there), then wall-clock and thread CPU time
of every ``extract_lines`` call. WSAC runs compiled (numba), the baselines are
numpy: the ratios compare the implementations a user gets.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: The parameter dataclass of each method, as (module, class name).
METHOD_PARAMS = {
    "wsac": ("mapping.wsac", "WSACParams"),
    "smsm": ("mapping.smsm", "SMSMParams"),
    "iepf": ("mapping.iepf", "IEPFParams"),
}
METHODS = tuple(METHOD_PARAMS)

#: The quality bars WSAC is held to (at the paper's 1000 scans).
BARS = {
    "dr_over_crb": 1.5,
    "dalpha_over_crb": 1.5,
    "clean_pct": 95.0,
    "detection_pct": 99.5,
    "lines_per_detection": 1.05,
    "false_per_scan": 0.01,
    "median_ms": 0.5,
    "p99_ms": 1.0,
}

#: Scans along the path in the paper's experiment.
PAPER_SCANS = 1000

#: A bar's verdict when the samples it rests on are too few to tell (instead of FAIL).
TOO_FEW = "too few"

#: The fewest samples a failure is judged on, per bar; below them one unlucky sample decides
#: it. A rate bar needs one event to stay within it (1 / the rate it allows): 200 scans of a
#: wall for detection >= 99.5 %, 100 scans for 0.01 false lines per scan, 20 detections for
#: 1.05 lines per detection, 20 clean readings for 95 %; a p99 needs 100 scans. A mean abs
#: error (and a comparison of two) needs 30 matched scans of the wall: its relative standard
#: error is then about 14 %, a third of the way from an efficient fit (~1.0 x CRB) to the bar.
MIN_SAMPLES = {
    "dr_over_crb": 30,
    "dalpha_over_crb": 30,
    "clean_pct": 20,
    "detection_pct": 200,
    "lines_per_detection": 20,
    "false_per_scan": 100,
    "compare": 30,
    "median_ms": 1,
    "p99_ms": 100,
}

#: What each per-wall bar's sample size counts, for the messages.
SAMPLE_UNITS = {"dr_over_crb": "matched scans", "dalpha_over_crb": "matched scans",
                "clean_pct": "clean readings", "detection_pct": "scans seeing it",
                "lines_per_detection": "detections", "compare": "scans both match it"}


def wall_samples(tally: WallTally, key: str) -> int:
    """How many samples a per-wall figure ``key`` of ``tally`` rests on (see MIN_SAMPLES)."""
    return {"dr_over_crb": len(tally.dr), "dalpha_over_crb": len(tally.dalpha),
            "clean_pct": tally.clean, "detection_pct": tally.eligible,
            "lines_per_detection": tally.detected, "compare": len(tally.dr)}[key]


def verdict(failing: dict[int, int], key: str, verb: str = "fails") -> tuple[str, bool | str]:
    """A per-wall bar's verdict from its failing walls (wall -> samples): FAIL when a wall
    with enough samples fails, TOO_FEW when only walls with too few do, else PASS; and the
    text that says which ("" for a pass)."""
    need = MIN_SAMPLES[key]
    judged = sorted(w for w, n in failing.items() if n >= need)
    if judged:
        return f"{verb} on walls {judged}", False
    if failing:
        few = ", ".join(f"{w} ({n})" for w, n in sorted(failing.items()))
        return (f"{verb} only on walls with too few {SAMPLE_UNITS[key]} to judge, {few}; "
                f"a verdict needs >= {need}"), TOO_FEW
    return "", True


@dataclass(frozen=True)
class MatchGate:
    """When a line counts as a wall's line (see the module docstring).

    max_dr: metres, fixed gate on |r_line - r_wall| (default 0.3).
    max_dalpha: radians, fixed gate on |alpha_line - alpha_wall| wrapped to (-pi, pi] (default 0.1).
    min_share: fraction of the line's readings that must be aimed at the wall; > 0.5 makes
        the wall unique (default 0.5, compared with ``>``).
    chi2: a line outside the fixed gate still passes when (dr, dalpha)^T C^-1 (dr, dalpha)
        <= chi2, C the wall's Cramer-Rao covariance from its clean readings in the scan
        (default 13.8 = chi-square 2 dof at 99.9 %; 0 = the fixed gate only).
    cap_dr, cap_dalpha: metres / radians, no line beyond these passes (1.0, 0.5).
    """

    max_dr: float = 0.3
    max_dalpha: float = 0.1
    min_share: float = 0.5
    chi2: float = 13.8
    cap_dr: float = 1.0
    cap_dalpha: float = 0.5

    def admits(self, dr: float, dalpha: float, crb: np.ndarray | None = None) -> bool:
        """True when an error (dr m, dalpha rad) of a line passes the gate; ``crb``: the wall's
        2x2 Cramer-Rao covariance of (r, alpha) in that scan (None or non-finite: box only)."""
        if abs(dr) <= self.max_dr and abs(dalpha) <= self.max_dalpha:
            return True
        if crb is None or self.chi2 <= 0 or abs(dr) > self.cap_dr or abs(dalpha) > self.cap_dalpha:
            return False
        if not np.all(np.isfinite(crb)):
            return False
        d = np.array([dr, dalpha])
        try:
            return float(d @ np.linalg.solve(crb, d)) <= self.chi2
        except np.linalg.LinAlgError:
            return False


@dataclass(frozen=True)
class BenchConfig:
    """One benchmark run.

    scans: number of poses along the path (paper: 1000). seed: seeds the simulator; scan i
    gives method seed ``seed * 100_003 + i``. sigma: range noise, metres. spurious: fraction
    of readings replaced by uniform values in [0, max_range]. max_range: metres.
    n_beams: readings over ``fov`` radians starting at 0 (361 over pi = 0.5 deg).
    min_clean: a wall counts in a scan's statistics when it has at least this many clean
    readings. example_scan: index of the scan drawn in the figure (default: a third of the way).
    mixed: probability of a mixed pixel at a depth edge (:class:`fixtures.world.NoiseModel`
    ``mixed_fraction``; default 0, the paper's model). A mixed reading counts as spurious
    (not clean) in every statistic.
    """

    scans: int = 1000
    seed: int = 0
    sigma: float = 0.03
    spurious: float = 0.2
    max_range: float = 32.0
    n_beams: int = 361
    fov: float = math.pi
    min_clean: int = 15
    gate: MatchGate = MatchGate()
    example_scan: int | None = None
    mixed: float = 0.0

    def __post_init__(self) -> None:
        if self.scans < 1:
            raise ValueError(f"scans must be >= 1, got {self.scans}")
        if not (self.sigma >= 0 and math.isfinite(self.sigma)):
            raise ValueError(f"sigma must be a finite number of metres >= 0, got {self.sigma}")
        if not 0.0 <= self.spurious <= 1.0:
            raise ValueError(f"spurious must be a fraction in [0, 1], got {self.spurious}")

    def angles(self) -> np.ndarray:
        return np.linspace(0.0, self.fov, self.n_beams)


# --------------------------------------------------------------------------- physics

def wall_crb_cov(true_ranges: np.ndarray, angles: np.ndarray, sigma: float) -> np.ndarray:
    """Cramer-Rao covariance (2x2 of r m, alpha rad) of a wall from its clean readings (all
    NaN when sigma is 0, fewer than 3 readings, or the bound is not finite)."""
    from mapping.fit import cramer_rao_bound

    if not sigma > 0 or true_ranges.size < 3:
        return np.full((2, 2), np.nan)
    cov = cramer_rao_bound(true_ranges * np.cos(angles), true_ranges * np.sin(angles), sigma)
    return cov if np.all(np.isfinite(cov)) else np.full((2, 2), np.nan)


def wall_crb(true_ranges: np.ndarray, angles: np.ndarray, sigma: float) -> tuple[float, float]:
    """Cramer-Rao bound std (r m, alpha rad) of a wall from its clean readings.

    ``true_ranges``/``angles``: the noiseless ranges (m) and beam angles (rad) of the
    readings; the bound itself is :func:`mapping.fit.cramer_rao_bound` (Gaussian noise of
    std ``sigma`` metres along each beam). (nan, nan) when sigma is 0 or too few readings.
    """
    from mapping.fit import cramer_rao_bound

    if not sigma > 0 or true_ranges.size < 3:
        return math.nan, math.nan
    cov = cramer_rao_bound(true_ranges * np.cos(angles), true_ranges * np.sin(angles), sigma)
    if not np.all(np.isfinite(cov)):
        return math.nan, math.nan
    return math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1])


def wrap_angle(a):
    """Angle(s) wrapped into (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)


def line_residuals(line, ranges: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Orthogonal distances (m) of the readings a line explains to that line."""
    idx = np.asarray(line.indices, dtype=int)
    x = ranges[idx] * np.cos(angles[idx])
    y = ranges[idx] * np.sin(angles[idx])
    return x * math.cos(line.alpha) + y * math.sin(line.alpha) - line.r


# --------------------------------------------------------------------------- simulation

@dataclass(frozen=True)
class BenchScan:
    """One simulated scan and its ground truth (see :class:`fixtures.world.SimulatedScan`)."""

    pose: np.ndarray
    ranges: np.ndarray
    true_ranges: np.ndarray
    wall_ids: np.ndarray
    spurious: np.ndarray
    truth: dict  # wall id -> (r m, alpha rad) in the scan frame
    crb: dict = field(default_factory=dict)  # wall id -> 2x2 CRB covariance of (r, alpha), clean readings
    evidence: dict = field(default_factory=dict)  # wall id -> (r, alpha) TLS of its clean readings in the scan


def simulate(config: BenchConfig, world=None) -> list[BenchScan]:
    """The scans of a run, deterministic in ``config.seed``.

    Only straight walls have a true line (``truth``); a beam on an arc (a leg, a post, a
    curved wall) keeps the arc's id in ``wall_ids``, so a line on it is a false line.
    Mixed pixels are flagged in ``spurious`` (not clean readings). Collinear walls (a wall
    with a door or an opening in it, :meth:`fixtures.world.World.wall_lines`) are one line:
    their beams carry the id of the first of them, so one line with a segment on each is
    that wall's line.
    """
    from fixtures.world import NoiseModel, paper_world, poses_along_path, simulate_scan
    from mapping.fit import tls_params

    world = world if world is not None else paper_world()
    noise = NoiseModel(sigma=config.sigma, spurious_fraction=config.spurious, max_range=config.max_range,
                       mixed_fraction=config.mixed)
    rng = np.random.default_rng(config.seed)
    angles = config.angles()
    straight = set(world.wall_ids.tolist())
    merged = {w: line for w, line in world.wall_lines().items() if w != line}
    scans = []
    for pose in poses_along_path(world, config.scans):
        sim = simulate_scan(world, pose, angles, noise, rng)
        if merged:
            ids = sim.wall_ids.copy()
            for w, line in merged.items():
                ids[sim.wall_ids == w] = line
            sim = dataclasses.replace(sim, wall_ids=ids)
        if sim.mixed is not None and sim.mixed.any():
            sim = dataclasses.replace(sim, spurious=sim.spurious | sim.mixed)
        seen = [w for w in np.unique(sim.wall_ids[sim.wall_ids > 0]) if int(w) in straight]
        truth = {int(w): world.wall(int(w)).in_scan_frame(pose) for w in seen}
        clean = (~sim.spurious) & np.isfinite(sim.ranges)
        crb = {w: wall_crb_cov(sim.true_ranges[clean & (sim.wall_ids == w)],
                               angles[clean & (sim.wall_ids == w)], config.sigma) for w in truth}
        evidence = {}
        for w in truth:
            on = clean & (sim.wall_ids == w)
            if np.count_nonzero(on) >= 3:
                evidence[w] = tls_params(sim.ranges[on] * np.cos(angles[on]), sim.ranges[on] * np.sin(angles[on]))
        scans.append(BenchScan(pose, sim.ranges, sim.true_ranges, sim.wall_ids, sim.spurious, truth, crb, evidence))
    return scans


# --------------------------------------------------------------------------- matching

@dataclass(frozen=True)
class ScanMatch:
    """Lines of one scan matched to walls: ``best`` wall id -> line index, ``fragments``
    wall id -> list of line indices, ``false`` line indices matching no wall."""

    best: dict
    fragments: dict
    false: list


def match_lines(lines: Sequence, scan: BenchScan, gate: MatchGate = MatchGate()) -> ScanMatch:
    """Match the lines extracted from ``scan`` to its walls (rules in the module docstring)."""
    clean = (~scan.spurious) & np.isfinite(scan.ranges)
    candidates: dict[int, list[tuple[int, int]]] = {}
    false = []
    for k, line in enumerate(lines):
        idx = np.asarray(line.indices, dtype=int)
        wall, share = -1, 0
        if idx.size:
            ids = scan.wall_ids[idx]
            walls, counts = np.unique(ids, return_counts=True)
            j = int(np.argmax(counts))
            wall, share = int(walls[j]), int(counts[j])
        ok = wall > 0 and share > gate.min_share * idx.size and wall in scan.truth
        if ok:
            crb = scan.crb.get(wall)
            ok = any(gate.admits(line.r - r, float(wrap_angle(line.alpha - alpha)), crb)
                     for r, alpha in (scan.truth[wall], *((scan.evidence[wall],) if wall in scan.evidence else ())))
        if ok:
            n_clean = int(np.count_nonzero(clean[idx] & (scan.wall_ids[idx] == wall)))
            candidates.setdefault(wall, []).append((n_clean, k))
        else:
            false.append(k)
    best, fragments = {}, {}
    for wall, cands in candidates.items():
        cands.sort(key=lambda c: (-c[0], c[1]))
        best[wall] = cands[0][1]
        fragments[wall] = [k for _, k in cands[1:]]
    return ScanMatch(best, fragments, false)


# --------------------------------------------------------------------------- tallies

@dataclass
class WallTally:
    """Accumulated statistics of one wall for one method."""

    lines: int = 0            # every line matched to the wall, any scan
    eligible: int = 0         # scans with >= min_clean clean readings
    detected: int = 0         # ... of which the wall has a matched line
    lines_when_detected: int = 0
    aimed: int = 0
    aimed_on_lines: int = 0
    clean: int = 0
    clean_on_best: int = 0
    dr: list = field(default_factory=list)
    scan_ids: list = field(default_factory=list)   # the scan of each dr / dalpha entry
    dalpha: list = field(default_factory=list)
    crb_r: list = field(default_factory=list)
    crb_alpha: list = field(default_factory=list)

    def summary(self) -> dict:
        dr = np.abs(np.array(self.dr))
        da = np.abs(np.array(self.dalpha))
        crb_r = float(np.mean(self.crb_r)) if self.crb_r else math.nan
        crb_a = float(np.mean(self.crb_alpha)) if self.crb_alpha else math.nan
        nan = math.nan
        return {
            "lines": self.lines,
            "eligible": self.eligible,
            "detected": self.detected,
            "detection_pct": 100.0 * self.detected / self.eligible if self.eligible else nan,
            "lines_per_detection": self.lines_when_detected / self.detected if self.detected else nan,
            "dalpha_mean": float(da.mean()) if da.size else nan,
            "dalpha_std": float(da.std()) if da.size else nan,
            "dr_mean": float(dr.mean()) if dr.size else nan,
            "dr_std": float(dr.std()) if dr.size else nan,
            "crb_r": crb_r,
            "crb_alpha": crb_a,
            "dr_over_crb": float(dr.mean()) / crb_r if dr.size else nan,
            "dalpha_over_crb": float(da.mean()) / crb_a if da.size else nan,
            "aimed_pct": 100.0 * self.aimed_on_lines / self.aimed if self.aimed else nan,
            "clean_pct": 100.0 * self.clean_on_best / self.clean if self.clean else nan,
        }


@dataclass
class MethodResult:
    """Everything measured for one method in one run."""

    name: str
    params: object
    walls: dict                       # wall id -> WallTally
    times: list = field(default_factory=list)   # seconds per scan (wall clock)
    cpu_times: list = field(default_factory=list)  # seconds per scan (this thread's CPU time)
    lines: int = 0
    false_lines: int = 0
    scans: int = 0
    example_lines: list = field(default_factory=list)
    costs: list = field(default_factory=list)  # nats per scan (mapping.cost, the params' sigma)

    def timing(self) -> dict:
        t = np.array(self.times) * 1e3
        if not t.size:
            return {"median_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
        c = np.array(self.cpu_times) * 1e3 if self.cpu_times else np.full(1, math.nan)
        return {"median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99)),
                "max_ms": float(t.max()), "cpu_median_ms": float(np.median(c)),
                "cpu_p99_ms": float(np.percentile(c, 99))}

    def overall(self) -> dict:
        walls = [w.summary() for w in self.walls.values() if w.eligible]

        def worst(key, fn):
            vals = [w[key] for w in walls if not math.isnan(w[key])]
            return fn(vals) if vals else math.nan

        tallies = [w for w in self.walls.values() if w.eligible]
        clean = sum(w.clean for w in tallies)
        eligible = sum(w.eligible for w in tallies)
        detected = sum(w.detected for w in tallies)
        return {
            "pooled_clean_pct": 100.0 * sum(w.clean_on_best for w in tallies) / clean if clean else math.nan,
            "pooled_detection_pct": 100.0 * detected / eligible if eligible else math.nan,
            "pooled_lines_per_detection": (sum(w.lines_when_detected for w in tallies) / detected
                                           if detected else math.nan),
            "mean_dr_over_crb": worst("dr_over_crb", np.mean),
            "mean_dalpha_over_crb": worst("dalpha_over_crb", np.mean),
            "lines_per_scan": self.lines / self.scans if self.scans else math.nan,
            "false_per_scan": self.false_lines / self.scans if self.scans else math.nan,
            "cost_per_scan": float(np.mean(self.costs)) if self.costs else math.nan,
            "max_dr_over_crb": worst("dr_over_crb", max),
            "max_dalpha_over_crb": worst("dalpha_over_crb", max),
            "min_clean_pct": worst("clean_pct", min),
            "min_aimed_pct": worst("aimed_pct", min),
            "min_detection_pct": worst("detection_pct", min),
            "max_lines_per_detection": worst("lines_per_detection", max),
            **self.timing(),
        }


@dataclass
class BenchResult:
    config: BenchConfig
    methods: dict            # name -> MethodResult
    example: BenchScan | None = None
    label: str = ""


def _tally(result: MethodResult, lines, scan: BenchScan, angles: np.ndarray, config: BenchConfig):
    match = match_lines(lines, scan, config.gate)
    result.lines += len(lines)
    result.false_lines += len(match.false)
    result.scans += 1
    clean_mask = (~scan.spurious) & np.isfinite(scan.ranges)
    for wall, (r_true, a_true) in scan.truth.items():
        tally = result.walls.setdefault(wall, WallTally())
        matched = ([match.best[wall]] + match.fragments[wall]) if wall in match.best else []
        tally.lines += len(matched)
        aimed = scan.wall_ids == wall
        clean = aimed & clean_mask
        n_clean = int(np.count_nonzero(clean))
        if n_clean < config.min_clean:
            continue
        tally.eligible += 1
        tally.aimed += int(np.count_nonzero(aimed))
        tally.clean += n_clean
        if not matched:
            continue
        best = lines[match.best[wall]]
        tally.detected += 1
        tally.lines_when_detected += len(matched)
        on_lines = np.zeros(len(scan.ranges), dtype=bool)
        for k in matched:
            on_lines[np.asarray(lines[k].indices, dtype=int)] = True
        tally.aimed_on_lines += int(np.count_nonzero(on_lines & aimed))
        on_best = np.zeros(len(scan.ranges), dtype=bool)
        on_best[np.asarray(best.indices, dtype=int)] = True
        tally.clean_on_best += int(np.count_nonzero(on_best & clean))
        tally.scan_ids.append(result.scans - 1)
        tally.dr.append(best.r - r_true)
        tally.dalpha.append(float(wrap_angle(best.alpha - a_true)))
        cov = scan.crb.get(wall)
        if cov is None:
            cov = wall_crb_cov(scan.true_ranges[clean], angles[clean], config.sigma)
        tally.crb_r.append(math.sqrt(cov[0, 0]))
        tally.crb_alpha.append(math.sqrt(cov[1, 1]))


def default_params(method: str):
    """The default parameter dataclass instance of ``method``."""
    module, name = METHOD_PARAMS[method]
    return getattr(importlib.import_module(module), name)()


#: The sensor noise every method's defaults assume (metres).
REFERENCE_SIGMA = 0.03
#: Parameters of each method that are tied to the sensor's range noise (lengths that are
#: multiples of sigma in their defaults). A run at another sigma tells each method its
#: sensor's noise by scaling these by sigma / REFERENCE_SIGMA (a user configures the same
#: from the scanner's data sheet); geometric parameters are left alone.
NOISE_FIELDS = {
    "wsac": ("sigma",),
    "smsm": ("breakpoints.sigma_r", "split_distance", "merge_max_residual", "sigma"),
    "iepf": ("split_distance", "merge_distance", "sigma"),
}


def sensor_params(method: str, sigma: float, params=None):
    """``params`` (default: the method's defaults) told a sensor of range noise ``sigma`` (m)."""
    params = params if params is not None else default_params(method)
    scale = sigma / REFERENCE_SIGMA
    if scale == 1.0:
        return params
    for path in NOISE_FIELDS.get(method, ()):
        value = _get_path(params, path, method)
        if value is not None:
            params = replace_path(params, path, value * scale)
    return params


def method_of(label: str) -> str:
    """The algorithm of a result label: "wsac-x" -> "wsac" (a variant of a method)."""
    return label if label in METHOD_PARAMS else label.partition("-")[0]


def same_results(a: MethodResult, b: MethodResult) -> bool:
    """True when two results matched the same lines with the same errors on every scan."""
    if (a.lines, a.false_lines, a.scans) != (b.lines, b.false_lines, b.scans) or set(a.walls) != set(b.walls):
        return False
    return all(np.allclose(a.walls[w].dr, b.walls[w].dr, atol=1e-9, rtol=0)
               and a.walls[w].scan_ids == b.walls[w].scan_ids and a.walls[w].clean_on_best == b.walls[w].clean_on_best
               for w in a.walls)


def run_benchmark(config: BenchConfig, methods: dict, progress: bool = True,
                  label: str = "", world=None, on_scan: Callable | None = None) -> BenchResult:
    """Run ``methods`` (label -> params or None for defaults) on the same simulated scans.

    A label is a method name or a variant of one ("wsac-x": see :func:`method_of`).
    ``world``: default :func:`fixtures.world.paper_world`. ``on_scan(label, i, scan, lines)``
    is called after every method's lines of every scan (untimed).

    Methods are interleaved scan by scan; each call of :func:`mapping.extract_lines` is
    timed with ``time.perf_counter``.
    """
    from mapping import extract_lines
    from mapping.cost import params_cost

    scans = simulate(config, world)
    angles = config.angles()
    results = {name: MethodResult(name, params if params is not None
                                  else sensor_params(method_of(name), config.sigma), {})
               for name, params in methods.items()}
    example = config.example_scan if config.example_scan is not None else len(scans) // 3
    example = min(max(example, 0), len(scans) - 1)
    # One untimed call per method first: a JIT backend compiles on its first call, and
    # import-time caches fill; neither is the cost of a scan in a running service.
    for name, res in results.items():
        extract_lines(scans[0].ranges, angles, method=method_of(name), seed=config.seed, params=res.params)
    bar = _progress(len(scans), f"bench {label or 'run'}", progress)
    try:
        for i, scan in enumerate(scans):
            for name, res in results.items():
                c0 = time.thread_time()
                t0 = time.perf_counter()
                lines = extract_lines(scan.ranges, angles, method=method_of(name),
                                      seed=config.seed * 100_003 + i, params=res.params)
                res.times.append(time.perf_counter() - t0)
                res.cpu_times.append(time.thread_time() - c0)
                _tally(res, lines, scan, angles, config)
                res.costs.append(params_cost(scan.ranges, angles, lines, res.params).total)
                if on_scan is not None:
                    on_scan(name, i, scan, lines)
                if i == example:
                    res.example_lines = list(lines)
            bar.update(1)
    finally:
        bar.close()
    return BenchResult(config, results, scans[example], label)


def _progress(total: int, desc: str, enabled: bool):
    import sys

    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, disable=not enabled, leave=False,
                dynamic_ncols=True)


# --------------------------------------------------------------------------- bars

def check_bars(result: BenchResult, method: str = "wsac",
               baseline: str = "smsm") -> list[tuple[str, str, bool | str | None]]:
    """The quality bars for ``method``: a list of (bar, measured, verdict); the verdict is True
    (pass), False (fail), TOO_FEW (it fails only where the run has too few samples to tell,
    see MIN_SAMPLES) or None (information, not a bar)."""
    res = result.methods.get(method)
    if res is None:
        return []
    out = []
    summaries = {w: t.summary() for w, t in sorted(res.walls.items()) if t.eligible}

    def per_wall(key, op, bar, fmt):
        bad = {w: wall_samples(res.walls[w], key) for w, s in summaries.items() if not op(s[key], bar)}
        vals = [s[key] for s in summaries.values()]
        worst = max(vals) if op is _le else min(vals)
        why, ok = verdict(bad, key)
        return f"worst {fmt.format(worst)}" + (f"; {why}" if why else ""), ok

    _le = _le_fn
    _ge = _ge_fn
    for key, op, name, fmt in (
        ("dr_over_crb", _le, "mean abs dr <= 1.5 x CRB on every wall", "{:.2f}x"),
        ("dalpha_over_crb", _le, "mean abs dalpha <= 1.5 x CRB on every wall", "{:.2f}x"),
        ("clean_pct", _ge, ">= 95 % of clean readings on the matched line", "{:.2f} %"),
        ("detection_pct", _ge, "detection >= 99.5 % (walls with >= 15 clean readings)", "{:.2f} %"),
        ("lines_per_detection", _le, "<= 1.05 lines per detected wall", "{:.3f}"),
    ):
        text, ok = per_wall(key, op, BARS[key], fmt)
        out.append((name, text, ok))
    fps = res.false_lines / res.scans
    out.append(("<= 0.01 false lines per scan", f"{fps:.4f}",
                _or_too_few(fps <= BARS["false_per_scan"], res.scans, "false_per_scan")))
    base = result.methods.get(baseline)
    if base is not None:
        bsum = {w: t.summary() for w, t in base.walls.items() if t.eligible}
        for key, name, better in (
            ("clean_pct", f"beats {baseline.upper()} on every wall in point association (clean %)", _gt_fn),
            ("aimed_pct", f"beats {baseline.upper()} on every wall in point association (aimed %)", _gt_fn),
        ):
            bad = {w: wall_samples(res.walls[w], "compare") for w, s in summaries.items()
                   if w in bsum and not (math.isnan(bsum[w][key]) or better(s[key], bsum[w][key]))}
            out.append((name, *_comparison(bad)))
        bad = {}
        for w in summaries:
            pa, pb = paired_abs_dr(res.walls[w], base.walls.get(w, WallTally()))
            if pa.size and not pa.mean() < pb.mean():
                bad[w] = pa.size
        out.append((f"beats {baseline.upper()} on every wall in mean abs dr (scans where both match it)",
                    *_comparison(bad)))
    t = res.timing()
    out.append(("median <= 0.5 ms per scan", f"{t['median_ms']:.3f} ms", t["median_ms"] <= BARS["median_ms"]))
    out.append((f"p99 <= {BARS['p99_ms']:g} ms per scan", f"{t['p99_ms']:.3f} ms",
                _or_too_few(t["p99_ms"] <= BARS["p99_ms"], len(res.times), "p99_ms")))
    return out


def _comparison(failing: dict[int, int]) -> tuple[str, bool | str]:
    why, ok = verdict(failing, "compare", verb="not ahead")
    return why or "all walls", ok


def _or_too_few(passed: bool, samples: int, key: str) -> bool | str:
    """A whole-run bar's verdict: a failure on fewer than MIN_SAMPLES[key] samples is TOO_FEW."""
    return passed or (False if samples >= MIN_SAMPLES[key] else TOO_FEW)


def _le_fn(a, b):
    return not math.isnan(a) and a <= b


def _ge_fn(a, b):
    return not math.isnan(a) and a >= b


def _gt_fn(a, b):
    return not math.isnan(a) and a > b


def _lt_fn(a, b):
    return not math.isnan(a) and a < b


# --------------------------------------------------------------------------- Markdown

def _f(v, fmt="{:.2f}"):
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v)


def format_table1(res: MethodResult) -> str:
    """Table 1 of one method, per wall, as Markdown."""
    head = ("| wall | lines | det/elig | det % | lines/det | mean abs dα (mrad) | std (mrad) | "
            "CRB α (mrad) | dα/CRB | mean abs dr (mm) | std (mm) | CRB r (mm) | dr/CRB | "
            "aimed on lines % | clean on line % |")
    rows = [head, "|" + "|".join(["---"] * 15) + "|"]
    for wall in sorted(res.walls):
        s = res.walls[wall].summary()
        rows.append("| " + " | ".join([
            str(wall), str(s["lines"]), f"{s['detected']}/{s['eligible']}", _f(s["detection_pct"]),
            _f(s["lines_per_detection"], "{:.3f}"),
            _f(s["dalpha_mean"] * 1e3), _f(s["dalpha_std"] * 1e3), _f(s["crb_alpha"] * 1e3),
            _f(s["dalpha_over_crb"]),
            _f(s["dr_mean"] * 1e3, "{:.1f}"), _f(s["dr_std"] * 1e3, "{:.1f}"), _f(s["crb_r"] * 1e3, "{:.1f}"),
            _f(s["dr_over_crb"]), _f(s["aimed_pct"], "{:.1f}"), _f(s["clean_pct"], "{:.1f}"),
        ]) + " |")
    o = res.overall()
    rows.append("")
    rows.append(f"lines per scan {o['lines_per_scan']:.2f}, false lines per scan {o['false_per_scan']:.4f}, "
                f"cost per scan {_f(o['cost_per_scan'], '{:.1f}')} nats (mapping.cost), "
                f"time per scan median {o['median_ms']:.3f} ms, p99 {o['p99_ms']:.3f} ms, max {o['max_ms']:.3f} ms")
    return "\n".join(rows)


def format_timing(result: BenchResult, baseline: str = "smsm") -> str:
    b = baseline.upper()
    rows = [f"| method | median (ms) | p99 (ms) | max (ms) | median / {b} | p99 / {b} | "
            "CPU median (ms) | CPU p99 (ms) |", "|---|---|---|---|---|---|---|---|"]
    base = result.methods[baseline].timing() if baseline in result.methods else None
    for name, res in result.methods.items():
        t = res.timing()
        rm = t["median_ms"] / base["median_ms"] if base else math.nan
        rp = t["p99_ms"] / base["p99_ms"] if base else math.nan
        rows.append(f"| {name.upper()} | {t['median_ms']:.3f} | {t['p99_ms']:.3f} | {t['max_ms']:.3f} | "
                    f"{_f(rm)} | {_f(rp)} | {_f(t['cpu_median_ms'], '{:.3f}')} | {_f(t['cpu_p99_ms'], '{:.3f}')} |")
    rows += ["", "Wall-clock time of each extract_lines call (the bars use it); CPU time is this thread's "
             "(time.thread_time, CLOCK_THREAD_CPUTIME_ID): a wall p99 far above the CPU p99 means the "
             "process was preempted by other load on the machine."]
    return "\n".join(rows)


def paired_abs_dr(a: WallTally, b: WallTally) -> tuple[np.ndarray, np.ndarray]:
    """|dr| (m) of two methods' matched lines for one wall, on the scans where both matched it."""
    ia = {s: k for k, s in enumerate(a.scan_ids)}
    common = [(ia[s], k) for k, s in enumerate(b.scan_ids) if s in ia]
    if not common:
        return np.zeros(0), np.zeros(0)
    ka, kb = np.array(common).T
    return np.abs(np.asarray(a.dr)[ka]), np.abs(np.asarray(b.dr)[kb])


def format_comparison(result: BenchResult, method: str = "wsac", baseline: str = "smsm") -> str:
    """Per wall, ``method`` against ``baseline``: clean %, aimed % and mean |dr| side by side."""
    if method not in result.methods or baseline not in result.methods:
        return ""
    a, b = result.methods[method], result.methods[baseline]
    m, bn = method.upper(), baseline.upper()
    rows = [f"| wall | clean % {m} | clean % {bn} | aimed % {m} | aimed % {bn} | mean abs dr (mm) {m} | "
            f"mean abs dr (mm) {bn} | paired scans | paired mean abs dr (mm) {m} / {bn} | "
            f"paired t of abs dr ({m} - {bn}) | {m} better on all three (paired dr) |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for wall in sorted(a.walls):
        sa, sb = a.walls[wall].summary(), b.walls.get(wall, WallTally()).summary()
        if not a.walls[wall].eligible:
            continue
        pa, pb = paired_abs_dr(a.walls[wall], b.walls.get(wall, WallTally()))
        better = (_gt_fn(sa["clean_pct"], sb["clean_pct"]) and _gt_fn(sa["aimed_pct"], sb["aimed_pct"])
                  and (not pa.size or pa.mean() < pb.mean()))  # the bar's rule (check_bars)
        diff = pa - pb
        z = (diff.mean() / (diff.std(ddof=1) / math.sqrt(diff.size))
             if diff.size > 1 and diff.std() > 0 else math.nan)
        rows.append(f"| {wall} | {_f(sa['clean_pct'], '{:.1f}')} | {_f(sb['clean_pct'], '{:.1f}')} | "
                    f"{_f(sa['aimed_pct'], '{:.1f}')} | {_f(sb['aimed_pct'], '{:.1f}')} | "
                    f"{_f(sa['dr_mean'] * 1e3, '{:.1f}')} | {_f(sb['dr_mean'] * 1e3, '{:.1f}')} | {pa.size} | "
                    f"{_f(pa.mean() * 1e3 if pa.size else math.nan, '{:.2f}')} / "
                    f"{_f(pb.mean() * 1e3 if pb.size else math.nan, '{:.2f}')} | {_f(z, '{:+.1f}')} | "
                    f"{'yes' if better else 'NO'} |")
    return "\n".join(rows)


def verdict_word(ok: bool | str | None) -> str:
    return {None: "info", TOO_FEW: "too few to judge", True: "PASS", False: "FAIL"}[ok]


def format_bars(bars: list[tuple[str, str, bool | str | None]], method: str = "wsac") -> str:
    rows = [f"| {method.upper()} bar | measured | |", "|---|---|---|"]
    rows += [f"| {name} | {text} | {verdict_word(ok)} |" for name, text, ok in bars]
    return "\n".join(rows)


def small_sample_note(scans: int) -> str | None:
    """What a run smaller than the paper's says about its verdicts (None at full size)."""
    if scans >= PAPER_SCANS:
        return None
    return (f"Small sample: {scans} scans (the paper's experiment has {PAPER_SCANS}), so every "
            "figure is noisy. A bar that fails only on fewer samples than a verdict needs says "
            f"'{verdict_word(TOO_FEW)}' instead of FAIL (a verdict needs, per wall: "
            f"{MIN_SAMPLES['detection_pct']} scans for detection, {MIN_SAMPLES['dr_over_crb']} "
            f"matched scans for a mean error or a comparison; per run: "
            f"{MIN_SAMPLES['false_per_scan']} scans for false lines and the p99).")


SUMMARY_HEAD = ("| run | method | max (mean) dr/CRB | max (mean) dα/CRB | min (pooled) clean % | "
                "min aimed % | min (pooled) det % | max (pooled) lines/det | false/scan | lines/scan | "
                "cost/scan (nats) | median ms | p99 ms | CPU p99 ms |")


def summary_row(label: str, res: MethodResult) -> str:
    o = res.overall()
    return (f"| {label} | {res.name.upper()} | {_f(o['max_dr_over_crb'])} ({_f(o['mean_dr_over_crb'])}) | "
            f"{_f(o['max_dalpha_over_crb'])} ({_f(o['mean_dalpha_over_crb'])}) | "
            f"{_f(o['min_clean_pct'], '{:.1f}')} ({_f(o['pooled_clean_pct'], '{:.1f}')}) | "
            f"{_f(o['min_aimed_pct'], '{:.1f}')} | "
            f"{_f(o['min_detection_pct'], '{:.2f}')} ({_f(o['pooled_detection_pct'], '{:.2f}')}) | "
            f"{_f(o['max_lines_per_detection'], '{:.3f}')} ({_f(o['pooled_lines_per_detection'], '{:.3f}')}) | "
            f"{_f(o['false_per_scan'], '{:.4f}')} | {_f(o['lines_per_scan'])} | {_f(o['cost_per_scan'], '{:.1f}')} | "
            f"{_f(o['median_ms'], '{:.3f}')} | "
            f"{_f(o['p99_ms'], '{:.3f}')} | {_f(o['cpu_p99_ms'], '{:.3f}')} |")


def format_summary(results: Sequence[BenchResult]) -> str:
    rows = [SUMMARY_HEAD, "|" + "|".join(["---"] * 14) + "|"]
    for result in results:
        for name, res in result.methods.items():
            if name == method_of(name):
                rows.append(summary_row(result.label, res))
    return "\n".join(rows)


def format_report(result: BenchResult, conditions: Sequence[BenchResult] = (),
                  baseline: str = "smsm") -> str:
    """The whole Markdown report of a run (Table 1 per method, timing, comparison, bars, conditions)."""
    c = result.config
    out = [f"# scanlines bench: {c.scans} scans, seed {c.seed}, sigma {c.sigma * 100:g} cm, "
           f"spurious {c.spurious * 100:g} %, {c.n_beams} readings over {math.degrees(c.fov):g} deg, "
           f"max range {c.max_range:g} m", "",
           f"Matching gate (the same for every method): |dr| <= {c.gate.max_dr} m and |dα| <= "
           f"{c.gate.max_dalpha} rad, or within the wall's Cramer-Rao uncertainty in that scan "
           f"((dr, dα) C⁻¹ (dr, dα)ᵀ <= {c.gate.chi2:g}, chi-square 2 dof 99.9 %; at most "
           f"{c.gate.cap_dr} m, {c.gate.cap_dalpha} rad), against the true wall or against the TLS fit of "
           "the wall's clean readings in the scan (the CRB is not tight on short walls); more than "
           f"{c.gate.min_share:.0%} of the line's readings aimed at the wall. Per-wall statistics over "
           f"scans with >= {c.min_clean} clean readings of the wall. Angles in mrad, distances in mm. "
           "CRB = Cramer-Rao bound std of the wall's clean readings under range noise; "
           "an efficient estimator has mean abs error ~ 0.80 CRB. Every method sees the same scans and is "
           f"told the sensor's noise (its noise-tied lengths scaled by sigma / {REFERENCE_SIGMA * 100:g} cm).", ""]
    for name, res in result.methods.items():
        if name != method_of(name) and method_of(name) in result.methods:
            same = same_results(res, result.methods[method_of(name)])
            out += [f"## {name.upper()}", "", f"params: `{res.params}`", "",
                    f"Same lines, matches and errors as {method_of(name).upper()} on every scan: "
                    f"{'yes' if same else 'NO'} (timed below).", ""]
            continue
        out += [f"## {name.upper()} (Table 1)", "", f"params: `{res.params}`", "", format_table1(res), ""]
    out += ["## Time per scan", "", format_timing(result, baseline), ""]
    comp = format_comparison(result, "wsac", baseline)
    if comp:
        out += ["## WSAC against " + baseline.upper(), "", comp, ""]
    bars = check_bars(result, "wsac", baseline)
    if bars:
        note = small_sample_note(c.scans)
        out += ["## Pass/fail against WSAC's quality bars", "", *([note, ""] if note else []),
                format_bars(bars), ""]
    if conditions:
        out += ["## Other conditions", "", format_summary([result, *conditions]), "",
                "Times are wall clock (the bars use them); CPU p99 is this thread's CPU time: a wall p99 "
                "far above it means the process was preempted by other load on the shared machine.", ""]
        # "The same quality holds" outside the paper's setting: the quality bars are
        # asserted there; beating the baseline is the paper's claim for its own setting,
        # so it is reported separately.
        for cond in conditions:
            b = check_bars(cond, "wsac", baseline)
            if b:
                out.append(condition_line(cond.label, b, baseline))
        note = small_sample_note(min(cond.config.scans for cond in conditions))
        out += ([note] if note and small_sample_note(c.scans) is None else []) + [""]
    return "\n".join(out)


def condition_line(label: str, bars: list[tuple[str, str, bool | str | None]], baseline: str) -> str:
    """One condition's verdict in a sentence: the quality bars it fails, those it has too few
    samples for, and the walls where WSAC is not ahead of ``baseline`` (the paper's claim,
    held as a bar only in the paper's own setting)."""
    def topic(name: str) -> str:  # "beats SMSM on every wall in mean abs dr (...)" -> "mean abs dr (...)"
        return name.split(" on every wall in ", 1)[-1]

    quality = [(n, t, ok) for n, t, ok in bars if not n.startswith("beats")]
    failed = [f"{n} ({t})" for n, t, ok in quality if ok is False]
    few = [n for n, _, ok in quality if ok == TOO_FEW]
    behind = [f"{topic(n)} {t.removeprefix('not ahead ')}" for n, t, ok in bars
              if n.startswith("beats") and ok is False]
    line = f"- {label}: WSAC " + ("fails " + "; ".join(failed) if failed
                                  else "meets every quality bar it has enough samples for" if few
                                  else "meets every quality bar")
    if few:
        line += "; too few samples to judge " + "; ".join(few)
    if behind:
        line += (f"; not ahead of {baseline.upper()} (the paper's claim, a bar only in the paper's "
                 "setting) in " + "; ".join(behind))
    return line


# --------------------------------------------------------------------------- sweeps

def sweep_example(method: str = "wsac") -> str:
    """A valid ``--sweep`` value for ``method`` from its first float parameter other than the
    noise ``sigma`` (which the sensor's noise sets): its default and 1.25 times it."""
    params = default_params(method)
    name, value = next((f.name, getattr(params, f.name)) for f in dataclasses.fields(params)
                       if f.init and f.name != "sigma" and type(getattr(params, f.name)) is float)
    return f"{method}.{name}={value:g},{value * 1.25:g}"


def parse_sweep(spec: str) -> tuple[str, str, list]:
    """``"wsac.t_sigma=2.5,3,3.5"`` -> ("wsac", "t_sigma", [2.5, 3.0, 3.5]).

    The field may be dotted into nested dataclasses (``smsm.breakpoints.sigma_r=...``).
    Values are converted to the type of the field's default. Raises ValueError naming the
    accepted methods and fields.
    """
    if "=" not in spec or "." not in spec.split("=", 1)[0]:
        raise ValueError(f"--sweep expects METHOD.FIELD=V1,V2,... (e.g. {sweep_example()}), got {spec!r}")
    key, values = spec.split("=", 1)
    method, path = key.split(".", 1)
    if method not in METHOD_PARAMS:
        raise ValueError(f"--sweep: unknown method {method!r}; accepted: {', '.join(METHODS)}")
    default = default_params(method)
    current = _get_path(default, path, method)
    out = []
    for text in values.split(","):
        text = text.strip()
        try:
            if isinstance(current, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                out.append(text.lower() in ("true", "1"))
            elif isinstance(current, int):
                out.append(int(text))
            elif current is None or isinstance(current, float):
                out.append(None if text.lower() == "none" else float(text))
            else:
                out.append(type(current)(text))
        except ValueError:
            raise ValueError(f"--sweep {key}: cannot read {text!r} as {type(current).__name__}") from None
    if not out:
        raise ValueError(f"--sweep {key}: no values")
    return method, path, out


def _get_path(obj, path: str, method: str):
    for part in path.split("."):
        if not dataclasses.is_dataclass(obj) or part not in {f.name for f in dataclasses.fields(obj) if f.init}:
            names = ([f.name for f in dataclasses.fields(obj) if f.init and not f.name.startswith("_")]
                     if dataclasses.is_dataclass(obj) else [])
            raise ValueError(f"--sweep: {method} has no parameter {path!r}; fields here: {', '.join(names)}")
        obj = getattr(obj, part)
    return obj


def replace_path(obj, path: str, value):
    """``dataclasses.replace`` along a dotted path of nested frozen dataclasses."""
    head, _, rest = path.partition(".")
    if not rest:
        return dataclasses.replace(obj, **{head: value})
    return dataclasses.replace(obj, **{head: replace_path(getattr(obj, head), rest, value)})


def run_sweep(config: BenchConfig, spec: str, progress: bool = True,
              baseline: str | None = "smsm") -> tuple[list[BenchResult], str]:
    """Run one method once per value of one parameter; returns the runs and a Markdown table."""
    method, path, values = parse_sweep(spec)
    default = sensor_params(method, config.sigma)
    runs = []
    for v in values:
        params = replace_path(default, path, v)
        methods = {method: params}
        if baseline and baseline != method:
            methods[baseline] = None
        runs.append(run_benchmark(config, methods, progress, label=f"{method}.{path}={v}"))
    rows = [f"## Sweep {method}.{path} (default {_get_path(default, path, method)}), "
            f"{config.scans} scans, sigma {config.sigma * 100:g} cm, spurious {config.spurious * 100:g} %",
            "", SUMMARY_HEAD, "|" + "|".join(["---"] * 14) + "|"]
    for run in runs:
        rows.append(summary_row(run.label, run.methods[method]))
    return runs, "\n".join(rows)


# --------------------------------------------------------------------------- real data

#: The PLE protocol's threshold on |dr| (m): a ray beyond it is a gross error of the line map.
FAR_DR = 0.5
#: A ray that returns more than this many sigma (the sensor noise the defaults assume,
#: REFERENCE_SIGMA) beyond the segment it meets passed through it; drawn in the figure.
PASS_SIGMAS = 3.0
#: A device capture or log with fewer scans than this is a sample telegram, not a log.
MIN_LOG_SCANS = 20
#: Figures quoted from the issue that asked for this evaluation, measured by its author on
#: other Radish logs with the ROS extractor kam3k/laser_line_extraction (C++); not run here.
QUOTED_ROS = {"rmse_mm": 121.0, "f": 0.577, "far_per_scan": 0.5, "median_ms": 0.91}


@dataclass(frozen=True)
class RealScan:
    """One real scan: ``ranges`` metres (NaN = no return), ``angles`` radians (scan frame),
    ``max_range`` metres (a range beyond it is no valid ray), ``label`` where it is in its
    log (e.g. "line 1234", "scan 17")."""

    ranges: np.ndarray
    angles: np.ndarray
    max_range: float
    label: str


@dataclass
class RealLog:
    """The scans of one real log evaluated: ``name`` (file name), ``scans`` (a sample or all),
    ``total`` scans in the log, ``max_range_source`` where the maximum range comes from,
    ``problem`` what was wrong with it, e.g. it ends early (its scans before the cut count)
    or records were skipped ("" for a sound log)."""

    name: str
    scans: list
    total: int
    max_range_source: str
    problem: str = ""
    fingerprint: str = ""  # of every scan's ranges (:func:`ranges_fingerprint`): the same recording twice


def ranges_fingerprint(ranges_of_scans) -> str:
    """A digest of the ranges (m) of every scan of a log, in order: two files with the same
    digest hold the same recording (e.g. a device capture and the host's text log of it)."""
    digest = hashlib.sha256()
    for ranges in ranges_of_scans:
        r = np.asarray(ranges, dtype=np.float64)
        digest.update(np.where(np.isnan(r), np.nan, r).tobytes())  # one NaN bit pattern
        digest.update(b"|")
    return digest.hexdigest()


def carmen_max_range(rules) -> tuple[float, str]:
    """A CARMEN log's maximum range (m) and where it comes from: its ``PARAM
    robot_front_laser_max``, else the largest distance the LMS2xx can give in the log's unit
    (one unit below its no-return codes, :meth:`mapping.carmen.RangeRules.code_floor`), else
    no limit (inf)."""
    if rules.max_range is not None:
        return rules.max_range, f"PARAM robot_front_laser_max {rules.max_range:g} m"
    floor = rules.code_floor()
    if floor is not None and rules.resolution:
        top = round(floor - rules.resolution, 6)
        unit = "cm" if rules.resolution == 0.01 else "mm"
        return top, f"sensor maximum {top:g} m (LMS2xx, {unit} values)"
    return math.inf, "no maximum known: every finite range"


def sample_indices(total: int, n: int | None, seed: int = 0) -> np.ndarray:
    """Indices (in file order) of ``n`` scans drawn at random without replacement from
    ``total`` (every scan when ``n`` is None or >= total), seeded by ``seed``."""
    if n is None or n >= total:
        return np.arange(total)
    return np.sort(np.random.default_rng(seed).choice(total, size=n, replace=False))


def valid_rays(ranges: np.ndarray, max_range: float) -> np.ndarray:
    """The PLE protocol's valid rays: 0 <= range <= max_range (m); NaN (no return) is not."""
    r = np.asarray(ranges, dtype=float)
    with np.errstate(invalid="ignore"):
        return (r >= 0.0) & (r <= max_range)


def ray_errors(ranges: np.ndarray, angles: np.ndarray, lines, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """(dr, valid): per ray, dr = measured - predicted range (m), the predicted range being
    the distance along the ray to the nearest segment of ``lines`` it meets
    (:func:`mapping.raycast.predicted_ranges`), NaN where the ray is not valid
    (:func:`valid_rays`) or meets no segment; ``valid`` the valid rays."""
    from mapping.raycast import predicted_ranges, segment_end_points

    valid = valid_rays(ranges, max_range)
    predicted = predicted_ranges(angles, *segment_end_points(lines))
    return np.where(valid & np.isfinite(predicted), np.asarray(ranges, dtype=float) - predicted, np.nan), valid


@dataclass
class PLETally:
    """The PLE ray-cast evaluation of one method on one log, accumulated over scans."""

    scans: int = 0
    valid: int = 0           # valid rays
    hits: int = 0            # valid rays that meet a segment
    sq_dr: float = 0.0       # sum of dr^2 over those, m^2
    far: int = 0             # ... of which |dr| > FAR_DR
    lines: int = 0
    segments: int = 0
    times: list = field(default_factory=list)   # seconds per extract_lines call
    errors: int = 0          # scans where the method raised
    cost: float = 0.0        # sum of the scans' line-set costs, nats (mapping.cost); NaN if one is not given

    def add(self, dr: np.ndarray, valid: np.ndarray, lines, cost: float = math.nan) -> None:
        hit = np.isfinite(dr)
        self.scans += 1
        self.cost += cost
        self.valid += int(np.count_nonzero(valid))
        self.hits += int(np.count_nonzero(hit))
        self.sq_dr += float(np.sum(dr[hit] ** 2))
        self.far += int(np.count_nonzero(np.abs(dr[hit]) > FAR_DR))
        self.lines += len(lines)
        self.segments += sum(len(line.segments) for line in lines)

    def summary(self) -> dict:
        """rmse_mm over valid rays that meet a segment; f = those / valid rays; far, lines,
        segments and cost (nats, total of :func:`mapping.cost.params_cost`) per scan; median
        / p99 ms."""
        t = np.array(self.times) * 1e3
        per = (lambda v: v / self.scans) if self.scans else (lambda v: math.nan)
        return {
            "scans": self.scans,
            "rmse_mm": 1e3 * math.sqrt(self.sq_dr / self.hits) if self.hits else math.nan,
            "f": self.hits / self.valid if self.valid else math.nan,
            "far_per_scan": per(self.far),
            "lines_per_scan": per(self.lines),
            "segments_per_scan": per(self.segments),
            "cost_per_scan": per(self.cost),
            "median_ms": float(np.median(t)) if t.size else math.nan,
            "p99_ms": float(np.percentile(t, 99)) if t.size else math.nan,
            "errors": self.errors,
        }


@dataclass
class RealResult:
    """Per log: ``tallies`` {log: {method: PLETally}}, ``common`` {log: (sum dr^2 m^2, rays)
    per method} over the rays every method's segments meet, ``kept`` {log: [(RealScan,
    {method: lines}), ...]} for the figure, ``logs`` the RealLog of each (scans dropped)."""

    tallies: dict
    common: dict
    kept: dict
    logs: dict


def run_real_logs(logs: Sequence[RealLog], methods: dict, progress: bool = True,
                  examples: int = 2) -> RealResult:
    """Run ``methods`` (label -> params or None) on every scan of ``logs``, interleaved scan
    by scan, and evaluate each with the PLE protocol (:func:`ray_errors`). A method raising
    on a scan is counted in ``errors``; ``examples`` scans per log are kept for the figure."""
    from mapping import extract_lines
    from mapping.cost import params_cost

    params = {m: (p if p is not None else default_params(method_of(m))) for m, p in methods.items()}
    tallies, common, kept, info = {}, {}, {}, {}
    for log in logs:
        per = {m: PLETally() for m in params}
        sums = {m: [0.0, 0] for m in params}
        if log.scans:  # untimed warm-up, as in run_benchmark
            for m, p in params.items():
                with contextlib.suppress(Exception):
                    extract_lines(log.scans[0].ranges, log.scans[0].angles, method=method_of(m), seed=0, params=p)
        keep_at = set(np.linspace(0, len(log.scans) - 1, examples + 2)[1:-1].astype(int).tolist())
        kept[log.name] = []
        bar = _progress(len(log.scans), log.name, progress)
        for i, scan in enumerate(log.scans):
            found, drs = {}, {}
            for m, p in params.items():
                t0 = time.perf_counter()
                try:
                    lines = extract_lines(scan.ranges, scan.angles, method=method_of(m), seed=i, params=p)
                except Exception:  # noqa: BLE001 - counted and reported
                    per[m].errors += 1
                    continue
                per[m].times.append(time.perf_counter() - t0)
                drs[m], valid = ray_errors(scan.ranges, scan.angles, lines, scan.max_range)
                per[m].add(drs[m], valid, lines, params_cost(scan.ranges, scan.angles, lines, p).total)
                found[m] = lines
            if len(drs) == len(params):
                every = np.logical_and.reduce([np.isfinite(d) for d in drs.values()])
                for m, d in drs.items():
                    sums[m][0] += float(np.sum(d[every] ** 2))
                    sums[m][1] += int(np.count_nonzero(every))
            if i in keep_at:
                kept[log.name].append((scan, found))
            bar.update(1)
        bar.close()
        tallies[log.name], common[log.name] = per, sums
        info[log.name] = RealLog(log.name, [], log.total, log.max_range_source, log.problem)
    return RealResult(tallies, common, kept, info)


def _common_rmse_mm(sums) -> float:
    sq, n = sums
    return 1e3 * math.sqrt(sq / n) if n else math.nan


def real_means(result: RealResult) -> dict:
    """{method: summary} averaged over logs (each log weighs the same, as in the PLE paper)."""
    out = {}
    methods = list(next(iter(result.tallies.values()), {}))
    for m in methods:
        rows = [per[m].summary() for per in result.tallies.values()]
        mean = {k: float(np.nanmean([r[k] for r in rows])) if rows else math.nan
                for k in ("rmse_mm", "f", "far_per_scan", "lines_per_scan", "segments_per_scan", "cost_per_scan",
                          "median_ms", "p99_ms")}
        mean["common_rmse_mm"] = float(np.nanmean([_common_rmse_mm(c[m]) for c in result.common.values()]))
        mean["scans"] = sum(r["scans"] for r in rows)
        mean["errors"] = sum(r["errors"] for r in rows)
        out[m] = mean
    return out


PLE_HEAD = ("| log | method | scans | ray-cast RMSE (mm) | f | rays \\|dr\\| > 0.5 m per scan | "
            "RMSE on rays every method meets (mm) | lines/scan | segments/scan | cost/scan (nats) | median ms | p99 ms | "
            "median / {b} | p99 / {b} | errors |")


def format_ple(result: RealResult, baseline: str = "smsm", sample: str = "") -> str:
    """The PLE table: per log and method, then the mean over logs and the quoted ROS figures."""
    b = baseline.upper()
    rows = [PLE_HEAD.format(b=b), "|" + "|".join(["---"] * 15) + "|"]

    def row(log, m, s, common, base):
        rm = s["median_ms"] / base["median_ms"] if base else math.nan
        rp = s["p99_ms"] / base["p99_ms"] if base else math.nan
        return (f"| {log} | {m.upper()} | {s['scans']} | {_f(s['rmse_mm'], '{:.1f}')} | {_f(s['f'], '{:.3f}')} | "
                f"{_f(s['far_per_scan'])} | {_f(common, '{:.1f}')} | {_f(s['lines_per_scan'])} | "
                f"{_f(s['segments_per_scan'])} | {_f(s['cost_per_scan'], '{:.1f}')} | "
                f"{_f(s['median_ms'], '{:.3f}')} | {_f(s['p99_ms'], '{:.3f}')} | "
                f"{_f(rm)} | {_f(rp)} | {s['errors']} |")

    for log, per in result.tallies.items():
        base = per[baseline].summary() if baseline in per else None
        for m, t in per.items():
            rows.append(row(log, m, t.summary(), _common_rmse_mm(result.common[log][m]), base))
    means = real_means(result)
    for m, s in means.items():
        rows.append(row("**mean over logs**", m, s, s["common_rmse_mm"], means.get(baseline)))
    q = QUOTED_ROS
    rows.append(f"| quoted, not measured here | ROS extractor (kam3k/laser_line_extraction, C++) | - | "
                f"{q['rmse_mm']:.0f} | {q['f']:.3f} | {q['far_per_scan']:.1f} | - | - | - | - | {q['median_ms']:.2f} | "
                "- | - | - | - |")
    logs = "; ".join(f"{name}: {info.total} scans{' (' + info.problem + ')' if info.problem else ''}, "
                     f"max range {info.max_range_source}" for name, info in result.logs.items())
    text = [
        "PLE protocol (Schaefer et al., IROS 2018): a ray is valid iff 0 <= range <= the log's maximum "
        "range (no return is not valid); it meets a segment iff its bearing lies strictly between the "
        "bearings of the segment's ends, and its predicted range is the distance along it to the nearest "
        "segment it meets; dr = measured - predicted. RMSE over the valid rays that meet a segment; "
        "f = those rays / valid rays. Cost: the line set's total cost (mapping.cost, nats; lower is better) "
        "under the method's sigma, free_space_sigmas and min_range, clutter uniform up to the scan's largest "
        "finite range. Times are wall clock per extract_lines call.",
        "", f"Scans: {sample or 'every scan of each log'}. Logs: {logs}.", "", *rows, "",
        "The ROS extractor's row is quoted from the issue that asked for this evaluation (measured by its "
        "author on other Radish logs, 50 random scans per log); it is not run here.",
    ]
    return "\n".join(text)


# --------------------------------------------------------------------------- figures

def _frame(ranges, angles, line_sets) -> tuple[float, float, float] | None:
    """(centre x, centre y, half-width) in metres framing the scanner and every line's readings."""
    on = [np.asarray(line.indices, dtype=int) for lines in line_sets for line in lines]
    if not on:
        return None
    on = np.concatenate(on)
    xs = np.append(ranges[on] * np.cos(angles[on]), 0.0)
    ys = np.append(ranges[on] * np.sin(angles[on]), 0.0)
    span = max(np.ptp(xs), np.ptp(ys)) / 2 + 1.0
    return (xs.max() + xs.min()) / 2, (ys.max() + ys.min()) / 2, span


def _draw_scan(ax, ranges, angles, lines, title, frame=None):
    x, y = ranges * np.cos(angles), ranges * np.sin(angles)
    ax.plot(x, y, ".", ms=2, color="0.6")
    cmap = _colors()
    for k, line in enumerate(lines):
        color = cmap[k % len(cmap)]
        segs = getattr(line, "segments", None) or [line]
        for seg in segs:
            (x0, y0), (x1, y1) = np.asarray(seg.start), np.asarray(seg.end)
            ax.plot([x0, x1], [y0, y1], "-", lw=2, color=color)
        idx = np.asarray(line.indices, dtype=int)
        ax.plot(x[idx], y[idx], ".", ms=3, color=color)
    ax.plot([0], [0], "k^", ms=6)
    frame = frame if frame is not None else _frame(ranges, angles, [lines])
    if frame is not None:  # frame the lines (and the scanner), not the spurious readings out to 32 m
        cx, cy, span = frame
        ax.set_xlim(cx - span, cx + span)
        ax.set_ylim(cy - span, cy + span)
    ax.set_aspect("equal", adjustable="box")
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=7)


def _colors():
    import matplotlib

    return [matplotlib.colormaps["tab10"](i) for i in range(10)]


def plot_benchmark(result: BenchResult, path: str | Path) -> Path:
    """PNG: the world and path, the example scan with each method's lines, per-wall bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fixtures.world import paper_world, poses_along_path, scan_to_world

    world = paper_world()
    names = list(result.methods)
    fig = plt.figure(figsize=(4.2 * (1 + len(names)), 9.0))
    grid = fig.add_gridspec(2, 1 + len(names))
    ax = fig.add_subplot(grid[0, 0])
    for w in world.walls:
        ax.plot([w.p0[0], w.p1[0]], [w.p0[1], w.p1[1]], "k-", lw=2)
        ax.text((w.p0[0] + w.p1[0]) / 2, (w.p0[1] + w.p1[1]) / 2, str(w.id), color="tab:red", fontsize=8)
    poses = poses_along_path(world, result.config.scans)
    ax.plot(poses[:, 0], poses[:, 1], "-", color="tab:blue", lw=1)
    for name, (px, py) in zip(world.waypoint_names, world.path, strict=False):
        ax.text(px, py, name, color="tab:blue", fontsize=8)
    if result.example is not None:
        p = result.example.pose
        ax.plot(p[0], p[1], "o", color="tab:orange")
        ex = result.example
        pts = scan_to_world(np.column_stack([ex.ranges * np.cos(result.config.angles()),
                                             ex.ranges * np.sin(result.config.angles())]), p)
        ax.plot(pts[:, 0], pts[:, 1], ".", ms=1, color="tab:orange", alpha=0.5)
    xmin, ymin, xmax, ymax = world.bounds
    ax.set_xlim(xmin - 1, xmax + 1)
    ax.set_ylim(ymin - 1, ymax + 1)
    ax.set_aspect("equal")
    ax.set_title("world, path A..K, example scan (orange)", fontsize=9)
    frame = (_frame(result.example.ranges, result.config.angles(),
                    [r.example_lines for r in result.methods.values()]) if result.example is not None else None)
    for k, name in enumerate(names):
        res = result.methods[name]
        a = fig.add_subplot(grid[0, 1 + k])
        if result.example is not None:
            _draw_scan(a, result.example.ranges, result.config.angles(), res.example_lines,
                       f"{name.upper()}: {len(res.example_lines)} lines (scan frame)", frame)
    walls = sorted({w for res in result.methods.values() for w in res.walls})
    width = 0.8 / max(len(names), 1)
    panels = (("clean_pct", "clean readings on matched line (%)"),
              ("dr_over_crb", "mean |dr| / CRB"), ("dalpha_over_crb", "mean |dα| / CRB"))
    sub = grid[1, :].subgridspec(1, len(panels))
    for j, (key, title) in enumerate(panels):
        a = fig.add_subplot(sub[0, j])
        for k, name in enumerate(names):
            vals = [result.methods[name].walls.get(w, WallTally()).summary()[key] for w in walls]
            a.bar(np.arange(len(walls)) + k * width, vals, width, label=name.upper())
        a.set_xticks(np.arange(len(walls)) + width * (len(names) - 1) / 2, [str(w) for w in walls])
        a.set_xlabel("wall")
        a.set_title(title, fontsize=9)
        if key.endswith("crb"):
            a.axhline(1.5, color="k", ls="--", lw=1)
            a.set_yscale("log")
        else:
            a.axhline(95, color="k", ls="--", lw=1)
        a.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _draw_pass_through(ax, scan: RealScan, lines) -> tuple[int, int]:
    """Draw the rays of ``scan`` that return beyond the segment they meet: more than FAR_DR
    (red) or more than PASS_SIGMAS sigma (orange), from the scanner to the reading. Returns
    (far, beyond sigma) counts."""
    dr, _ = ray_errors(scan.ranges, scan.angles, lines, scan.max_range)
    with np.errstate(invalid="ignore"):
        far = dr > FAR_DR
        near = (dr > PASS_SIGMAS * REFERENCE_SIGMA) & ~far
    for mask, color in ((near, "tab:orange"), (far, "tab:red")):
        x = scan.ranges[mask] * np.cos(scan.angles[mask])
        y = scan.ranges[mask] * np.sin(scan.angles[mask])
        for xi, yi in zip(x, y, strict=True):
            ax.plot([0.0, xi], [0.0, yi], "-", lw=0.6, color=color, alpha=0.8)
        ax.plot(x, y, "x", ms=4, color=color)
    return int(far.sum()), int(near.sum())


def plot_real(kept: dict, path: str | Path) -> Path:
    """PNG: a few real scans per log, one column per method, with their segments and the rays
    that pass through a segment marked (red: |dr| > 0.5 m beyond it; orange: > 3 sigma)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(log, scan, found) for log, items in kept.items() for scan, found in items]
    methods = sorted({m for _, _, found in rows for m in found}, key=lambda m: (METHODS.index(method_of(m)), m))
    fig, axes = plt.subplots(max(len(rows), 1), max(len(methods), 1),
                             figsize=(4.0 * max(len(methods), 1), 3.8 * max(len(rows), 1)), squeeze=False)
    for i, (log, scan, found) in enumerate(rows):
        frame = _frame(scan.ranges, scan.angles, list(found.values()))
        for j, m in enumerate(methods):
            lines = found.get(m, [])
            ax = axes[i, j]
            far, near = _draw_pass_through(ax, scan, lines)
            _draw_scan(ax, scan.ranges, scan.angles, lines,
                       f"{log} {scan.label}: {m.upper()} {len(lines)} lines\n"
                       f"rays through a segment: {far} > {FAR_DR:g} m, {near} > {PASS_SIGMAS:g} sigma", frame)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def plot_real_summary(result: RealResult, path: str | Path) -> Path:
    """PNG: ray-cast RMSE and f per log and method (bars), the mean over logs, and the quoted
    ROS extractor's figures as a dashed line (quoted, not measured here)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    logs = list(result.tallies)
    methods = list(next(iter(result.tallies.values()), {}))
    means = real_means(result)
    labels = logs + ["mean over logs"]
    fig, axes = plt.subplots(1, 2, figsize=(5.0 + 1.6 * len(labels), 4.6), squeeze=False)
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(labels))
    for ax, key, title, quoted in ((axes[0, 0], "rmse_mm", "ray-cast RMSE (mm)", QUOTED_ROS["rmse_mm"]),
                                   (axes[0, 1], "f", "f = rays meeting a segment / valid rays",
                                    QUOTED_ROS["f"])):
        for k, m in enumerate(methods):
            vals = [result.tallies[log][m].summary()[key] for log in logs] + [means[m][key]]
            ax.bar(x + k * width, vals, width, label=m.upper())
        ax.axhline(quoted, color="k", ls="--", lw=1, label="ROS extractor, quoted (other logs)")
        ax.set_xticks(x + width * (len(methods) - 1) / 2, [lb.removesuffix(".clf.gz") for lb in labels],
                      fontsize=7, rotation=15)
        ax.set_title(title, fontsize=9)
    handles, names = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=len(names), fontsize=8)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
