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

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from mapping import METHODS, params_class
from service.benchmark.progress import progress_bar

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


def tally_matches(result: MethodResult, lines, scan: BenchScan, angles: np.ndarray, config: BenchConfig):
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
    return params_class(method)()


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
        value = get_path(params, path, method)
        if value is not None:
            params = replace_path(params, path, value * scale)
    return params


def method_of(label: str) -> str:
    """The algorithm of a result label: "wsac-x" -> "wsac" (a variant of a method)."""
    return label if label in METHODS else label.partition("-")[0]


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
    bar = progress_bar(len(scans), f"bench {label or 'run'}", progress)
    try:
        for i, scan in enumerate(scans):
            for name, res in results.items():
                c0 = time.thread_time()
                t0 = time.perf_counter()
                lines = extract_lines(scan.ranges, angles, method=method_of(name),
                                      seed=config.seed * 100_003 + i, params=res.params)
                res.times.append(time.perf_counter() - t0)
                res.cpu_times.append(time.thread_time() - c0)
                tally_matches(res, lines, scan, angles, config)
                res.costs.append(params_cost(scan.ranges, angles, lines, res.params).total)
                if on_scan is not None:
                    on_scan(name, i, scan, lines)
                if i == example:
                    res.example_lines = list(lines)
            bar.update(1)
    finally:
        bar.close()
    return BenchResult(config, results, scans[example], label)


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
            ("clean_pct", f"beats {baseline.upper()} on every wall in point association (clean %)", above),
            ("aimed_pct", f"beats {baseline.upper()} on every wall in point association (aimed %)", above),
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


def paired_abs_dr(a: WallTally, b: WallTally) -> tuple[np.ndarray, np.ndarray]:
    """|dr| (m) of two methods' matched lines for one wall, on the scans where both matched it."""
    ia = {s: k for k, s in enumerate(a.scan_ids)}
    common = [(ia[s], k) for k, s in enumerate(b.scan_ids) if s in ia]
    if not common:
        return np.zeros(0), np.zeros(0)
    ka, kb = np.array(common).T
    return np.abs(np.asarray(a.dr)[ka]), np.abs(np.asarray(b.dr)[kb])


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


def above(a, b):
    """a > b, False when a is NaN (a figure a run could not measure beats nothing)."""
    return not math.isnan(a) and a > b


def _lt_fn(a, b):
    return not math.isnan(a) and a < b



# --------------------------------------------------------------------------- parameter paths

def get_path(obj, path: str, method: str):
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


