"""The benchmark's furnished-rooms condition: rays that pass through a returned segment.

The world is :func:`fixtures.world.furnished_world` (doorways, openings, table and chair
legs, a pillar, a person, a see-through railing, a curved wall), scans along its path
with the benchmark's noise plus mixed pixels at depth edges (:data:`MIXED`). Every method
sees the same scans (:func:`service.benchmark.synthetic.run_benchmark`, which also gives detection of
the straight walls, false lines and time with the paper setting's matching rules).

Per scan and method, with the simulator's ground truth:

- *pass-through rays*: valid rays (0 <= measured range <= max range) that meet a
  returned segment (:func:`mapping.raycast.predicted_ranges`, the nearest segment) and
  whose TRUE range exceeds the segment's predicted range by more than
  :data:`PASS_SIGMAS` sigma of the range noise: the laser saw through where the segment
  claims a surface. Split by what the segment's line lies on (the kind of the surface
  most of its clean readings hit: "wall", "post", "leg", ...; "spurious" when it has none).
- the PLE-style scores against the MEASURED ranges: dr = measured - predicted over the
  valid rays that meet a segment; RMSE of dr, f = those rays / valid rays, and rays with
  |dr| > :data:`BIG_DR` per scan, and the RMSE of the rest (|dr| <= BIG_DR: how well the
  segments sit on their surfaces once the gross errors are set apart).
- false lines per scan split by the kind of surface they lie on (a line on the railing's
  posts or on the curved wall matches no wall: it is false by the matching rules).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from mapping.raycast import predicted_ranges, segment_end_points, segment_ranges
from service.benchmark.real_logs import FAR_DR, PLETally, ray_errors, valid_rays
from service.benchmark.report import cell
from service.benchmark.synthetic import BenchConfig, BenchResult, match_lines, run_benchmark

#: A ray passes through a segment when its true range exceeds the predicted one by more than this many sigma.
PASS_SIGMAS = 3.0
#: metres: a ray-cast error beyond this is a gross one (the PLE protocol's 0.5 m).
BIG_DR = FAR_DR
#: Probability of a mixed pixel at a depth edge in this condition.
MIXED = 0.5
#: Fraction of spurious readings (uniform in [0, max range]) in this condition: none. The
#: paper setting covers them; here even 2 % (7 readings a scan, errors of metres) would make
#: the measured-range RMSE theirs. The mixed pixels are this world's stray readings.
SPURIOUS = 0.0
#: Scans of the condition by default.
FURNISHED_SCANS = 300


def furnished_config(scans: int = FURNISHED_SCANS, seed: int = 0, sigma: float = 0.03) -> BenchConfig:
    """The condition's run: ``scans`` poses along the furnished path, :data:`SPURIOUS`,
    :data:`MIXED`, the benchmark's scanner otherwise."""
    return BenchConfig(scans=scans, seed=seed, sigma=sigma, spurious=SPURIOUS, mixed=MIXED)


@dataclass
class FurnishedTally(PLETally):
    """What one method did on the furnished scans: the real logs' ray-cast tally
    (:class:`service.benchmark.real_logs.PLETally`: the same RMSE, f and |dr| > BIG_DR) and what ground
    truth adds."""

    sq_small_dr: float = 0.0  # the sum of dr^2 over the rays with |dr| <= BIG_DR
    passing: int = 0
    passing_by_kind: Counter = field(default_factory=Counter)
    false_by_kind: Counter = field(default_factory=Counter)
    examples: dict = field(default_factory=dict)  # scan index -> (lines, pass-through mask), every scan

    def summary(self) -> dict:
        n = self.scans or math.nan
        s = super().summary()
        return {
            "scans": self.scans,
            "pass_per_scan": self.passing / n,
            "rmse_mm": s["rmse_mm"],
            "f": s["f"],
            "big_dr_per_scan": s["far_per_scan"],
            "rmse_small_mm": (1e3 * math.sqrt(self.sq_small_dr / (self.hits - self.far))
                              if self.hits > self.far else math.nan),
            "lines_per_scan": s["lines_per_scan"],
            "segments_per_scan": s["segments_per_scan"],
        }


def pass_through_rays(lines, ranges, true_ranges, angles, sigma: float, max_range: float) -> np.ndarray:
    """Valid rays that meet a segment of ``lines`` and truly return from more than
    PASS_SIGMAS * sigma (m) beyond it (true range inf, nothing hit, counts as beyond)."""
    starts, ends = segment_end_points(lines)
    predicted = predicted_ranges(angles, starts, ends)
    met = valid_rays(ranges, max_range) & np.isfinite(predicted)
    with np.errstate(invalid="ignore"):
        return met & (np.asarray(true_ranges, dtype=float) - predicted > PASS_SIGMAS * sigma)


def line_kind(line, scan, kind_of) -> str:
    """The kind of surface most of ``line``'s clean readings hit ("spurious" when none is clean)."""
    idx = np.asarray(line.indices, dtype=int)
    clean = idx[~scan.spurious[idx] & (scan.wall_ids[idx] > 0)]
    if not clean.size:
        return "spurious"
    ids, counts = np.unique(scan.wall_ids[clean], return_counts=True)
    return kind_of(int(ids[np.argmax(counts)]))


def tally_scan(tally: FurnishedTally, lines, scan, angles, config: BenchConfig, kind_of) -> np.ndarray:
    """Add one scan's figures to ``tally``; returns its pass-through mask."""
    starts, ends = segment_end_points(lines)
    dr_all, valid = ray_errors(scan.ranges, angles, lines, config.max_range)
    tally.add(dr_all, valid, lines)
    dr = dr_all[np.isfinite(dr_all)]
    small = dr[np.abs(dr) <= BIG_DR]
    tally.sq_small_dr += float(small @ small)
    passing = pass_through_rays(lines, scan.ranges, scan.true_ranges, angles, config.sigma, config.max_range)
    tally.passing += int(passing.sum())
    if passing.any():
        # Which segment each passing ray meets first, and what that segment's line lies on.
        owner = np.array([k for k, line in enumerate(lines) for _ in line.segments], dtype=int)
        t = segment_ranges(angles[passing], starts, ends)
        first = owner[np.nanargmin(np.where(np.isfinite(t), t, np.inf), axis=0)]
        kinds = [line_kind(line, scan, kind_of) for line in lines]
        tally.passing_by_kind.update(kinds[k] for k in first)
    for k in match_lines(lines, scan, config.gate).false:
        tally.false_by_kind[line_kind(lines[k], scan, kind_of)] += 1
    return passing


@dataclass
class FurnishedResult:
    """The condition's figures: ``bench`` (detection, false lines, time: BenchResult) and
    ``tallies`` (method -> FurnishedTally), ``scans`` (the BenchScans, for the figure)."""

    config: BenchConfig
    bench: BenchResult
    tallies: dict
    scans: list


def example_indices(result: FurnishedResult, count: int = 3) -> list[int]:
    """The figure's scans: the ``count`` with the most pass-through rays over all methods
    (ties: the earlier scan), at least an eighth of the path apart (neighbouring scans
    look alike)."""
    totals = Counter()
    for tally in result.tallies.values():
        for i, (_, passing) in tally.examples.items():
            totals[i] += int(passing.sum())
    apart = max(1, len(totals) // 8)
    chosen: list[int] = []
    for i in sorted(totals, key=lambda i: (-totals[i], i)):
        if all(abs(i - j) >= apart for j in chosen):
            chosen.append(i)
        if len(chosen) == count:
            break
    return sorted(chosen)


def run_furnished(config: BenchConfig, methods: dict, progress: bool = True,
                  label: str = "furnished rooms") -> FurnishedResult:
    """Run ``methods`` (label -> params or None) on the furnished world (``config.mixed``
    and ``config.spurious`` as given; the condition's are :data:`MIXED`, :data:`SPURIOUS`)."""
    from fixtures.world import furnished_world

    world = furnished_world()
    angles = config.angles()
    tallies = {name: FurnishedTally() for name in methods}
    scans: dict[int, object] = {}

    def on_scan(name, i, scan, lines):
        passing = tally_scan(tallies[name], lines, scan, angles, config, world.kind)
        tallies[name].examples[i] = (list(lines), passing)
        scans[i] = scan

    bench = run_benchmark(config, methods, progress, label=label, world=world, on_scan=on_scan)
    return FurnishedResult(config, bench, tallies, [scans[i] for i in sorted(scans)])


def format_furnished(result: FurnishedResult) -> str:
    """Markdown: the condition's table per method, and the pass-through / false-line splits."""
    cfg = result.config
    head = (f"## Furnished rooms (doorways, legs, pillar, person, railing, curved wall), {cfg.scans} scans\n\n"
            f"sigma {cfg.sigma * 100:g} cm, spurious {cfg.spurious * 100:g} %, mixed pixels at "
            f"{cfg.mixed * 100:g} % of depth edges. A pass-through ray meets a returned segment and "
            f"truly returns from more than {PASS_SIGMAS:g} sigma behind it; RMSE, f and |dr| > "
            f"{BIG_DR:g} m are against the measured ranges (PLE protocol); detection, lines per "
            "detection and false lines are the paper setting's matching on the straight walls.\n")
    rows = ["| method | pass-through rays/scan | RMSE (mm) | f | |dr| > 0.5 m /scan | RMSE of |dr| <= 0.5 m (mm) | "
            "lines/scan | segments/scan | detection % (pooled) | lines/detection | false lines/scan | median ms |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    splits = []
    for name, tally in result.tallies.items():
        s = tally.summary()
        o = result.bench.methods[name].overall()
        rows.append(f"| {name.upper()} | {cell(s['pass_per_scan'])} | {cell(s['rmse_mm'], '{:.1f}')} | "
                    f"{cell(s['f'], '{:.3f}')} | {cell(s['big_dr_per_scan'])} | {cell(s['rmse_small_mm'], '{:.1f}')} | "
                    f"{cell(s['lines_per_scan'])} | "
                    f"{cell(s['segments_per_scan'])} | {cell(o['pooled_detection_pct'], '{:.1f}')} | "
                    f"{cell(o['pooled_lines_per_detection'])} | {cell(o['false_per_scan'])} | "
                    f"{cell(o['median_ms'], '{:.3f}')} |")
        n = max(tally.scans, 1)
        passing = ", ".join(f"{k} {v / n:.2f}" for k, v in tally.passing_by_kind.most_common()) or "none"
        false = ", ".join(f"{k} {v / n:.2f}" for k, v in tally.false_by_kind.most_common()) or "none"
        splits.append(f"- {name.upper()}: pass-through rays per scan by what the segment lies on: {passing}; "
                      f"false lines per scan by what they lie on: {false}")
    return head + "\n" + "\n".join(rows) + "\n\n" + "\n".join(splits)
