"""Ablation of WSAC's stages: each stage off, one at a time, on the synthetic benchmark's
paper setting and on the real CARMEN logs (PLE ray-cast protocol). docs/tuning.md holds
the result ("what each stage adds").

    nice .venv/bin/python benchmarks/wsac_ablation.py --scans 300 --real-scans 100 [--real-data ../shared/data]

A stage with a WSACParams switch is turned off through it; a stage without one
(seed-run refit, piece test, junction reassignment) is turned off by patching the
numpy path of `mapping.wsac` for the duration of the call (measurement only: the
product has no such switch). Every variant runs on the numpy path (the numba
kernel cannot be patched), so its time per scan is numpy time; the default's
compiled time is printed as a reference row.

Synthetic: `scanlines bench` conditions (paper world, 361 beams over 180 deg,
sigma 3 cm, 20 % spurious), the bench's own matching and tallies. Real logs: a ray
is valid iff its range is finite (the CARMEN reader maps no-returns and readings at
the log's max range to NaN); it meets a segment iff its bearing lies strictly between
the bearings of the segment's ends; its predicted range is the range along the ray
to the nearest segment it meets (`mapping.raycast.predicted_ranges`); dr = measured -
predicted; RMSE over valid rays that meet a segment; f = those rays / valid rays.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mapping import WSACParams, extract_lines
from mapping import wsac as wsac_module
from mapping.bench import BenchConfig, MethodResult, _tally, simulate
from mapping.carmen import read_carmen
from mapping.raycast import predicted_ranges, segment_end_points

BASE = WSACParams(backend="numpy")


@contextlib.contextmanager
def _no_seed_refit():
    """The first refit uses every gathered long run, not only the runs the window lies on."""
    original = wsac_module._Scan.long_runs

    def long_runs(self, members, seed_span=None, min_run=0):
        kept = original(self, members, None, min_run)
        return kept if seed_span is None else (kept, kept)

    wsac_module._Scan.long_runs = long_runs
    try:
        yield
    finally:
        wsac_module._Scan.long_runs = original


@contextlib.contextmanager
def _patched(name: str, replacement):
    """``mapping.wsac.NAME`` (or ``_Scan.METHOD``) replaced for the duration."""
    owner, attr = (wsac_module, name) if "." not in name else (wsac_module._Scan, name.split(".")[1])
    original = getattr(owner, attr)
    setattr(owner, attr, replacement)
    try:
        yield
    finally:
        setattr(owner, attr, original)


#: label -> (params, patch context factory or None, the stage it removes)
VARIANTS = {
    "default": (BASE, None, "every stage on (numpy path)"),
    "-seed refit": (BASE, _no_seed_refit, "first refit on the window's runs only"),
    "-regather": (dataclasses.replace(BASE, refit_iterations=0), None, "refit + re-gather rounds (refit_iterations)"),
    "-piece test": (BASE, lambda: _patched("_Scan.prune_pieces", lambda self, *a, **k: None),
                    "drop short / unpredicted pieces (prune_pieces)"),
    "-merge": (dataclasses.replace(BASE, merge_sigma=0.0), None, "both collinear merges (merge_sigma=0)"),
    "-merge again": (dataclasses.replace(BASE, merge_again=False), None, "second merge (merge_again)"),
    "-reassign": (BASE, lambda: _patched("_reassign", lambda found, scan, params: found),
                  "junction reassignment (both passes)"),
    "-junction core": (dataclasses.replace(BASE, junction_core=False), None, "reassignment judged without ambiguous readings"),
    "-completion": (dataclasses.replace(BASE, complete=False), None, "completion (complete)"),
    "-end test": (dataclasses.replace(BASE, end_sigma=0.0), None, "end trim (end_sigma=0)"),
    "-alpha std": (dataclasses.replace(BASE, max_alpha_std=1e9), None, "orientation filter (max_alpha_std)"),
    "-min length": (dataclasses.replace(BASE, min_length=0.0), None, "length filter (min_length=0)"),
    "fit tls": (dataclasses.replace(BASE, fit="tls"), None, "final fit TLS instead of range-noise WTLS"),
    # Field merges the next step may make (not stages): does the simpler form lose anything?
    "complete_min_run=min_run": (dataclasses.replace(BASE, complete_min_run=BASE.min_run), None,
                                 "one minimum run for the loop and the completion"),
    "no merge preselect": (dataclasses.replace(BASE, merge_angle=math.pi, merge_offset=1e9), None,
                           "merge candidates decided by the union test alone"),
    "refit_iterations=2": (dataclasses.replace(BASE, refit_iterations=2), None, "at most 2 re-gathers"),
}
#: The one-at-a-time stage ablation (the default --variants); the field merges are asked for by name.
STAGES = [v for v in VARIANTS if v not in ("complete_min_run=min_run", "no merge preselect", "refit_iterations=2")]


def _call(variant: str, ranges, angles, seed: int, sigma: float = 0.03):
    params, patch, _ = VARIANTS[variant]
    if sigma != params.sigma:
        params = dataclasses.replace(params, sigma=sigma)
    with patch() if patch else contextlib.nullcontext():
        t0 = time.perf_counter()
        lines = extract_lines(ranges, angles, method="wsac", seed=seed, params=params)
        return lines, time.perf_counter() - t0


def run_synthetic(n_scans: int, variants: list[str], progress: bool, sigma: float = 0.03,
                  spurious: float = 0.2, seed: int = 0) -> dict:
    """{variant: MethodResult} on the benchmark's scans; every variant is told ``sigma`` (m)."""
    config = BenchConfig(scans=n_scans, sigma=sigma, spurious=spurious, seed=seed)
    scans = simulate(config)
    angles = config.angles()
    results = {v: MethodResult(v, VARIANTS[v][0], {}) for v in variants}
    compiled = MethodResult("default (numba)", WSACParams(sigma=sigma), {})
    extract_lines(scans[0].ranges, angles, method="wsac", seed=0, params=compiled.params)  # compile / load
    for i, scan in enumerate(tqdm(scans, desc="synthetic", file=sys.stderr, disable=not progress)):
        seed = config.seed * 100_003 + i
        for v in variants:
            lines, dt = _call(v, scan.ranges, angles, seed, sigma)
            results[v].times.append(dt)
            _tally(results[v], lines, scan, angles, config)
        t0 = time.perf_counter()
        lines = extract_lines(scan.ranges, angles, method="wsac", seed=seed, params=compiled.params)
        compiled.times.append(time.perf_counter() - t0)
        _tally(compiled, lines, scan, angles, config)
    results["default (numba)"] = compiled
    return results


@dataclasses.dataclass
class PLETally:
    """PLE ray-cast figures of one method on one log."""

    scans: int = 0
    valid: int = 0
    met: int = 0
    sq_dr: float = 0.0
    big_per_scan: list = dataclasses.field(default_factory=list)
    lines_per_scan: list = dataclasses.field(default_factory=list)
    segments_per_scan: list = dataclasses.field(default_factory=list)
    times: list = dataclasses.field(default_factory=list)

    def add(self, lines, ranges, angles, dt: float) -> None:
        valid = np.isfinite(ranges) & (ranges >= 0)
        starts, ends = segment_end_points(lines)
        predicted = predicted_ranges(angles, starts, ends)
        met = valid & np.isfinite(predicted)
        dr = ranges[met] - predicted[met]
        self.scans += 1
        self.valid += int(valid.sum())
        self.met += int(met.sum())
        self.sq_dr += float(dr @ dr)
        self.big_per_scan.append(int(np.count_nonzero(np.abs(dr) > 0.5)))
        self.lines_per_scan.append(len(lines))
        self.segments_per_scan.append(len(starts))
        self.times.append(dt)

    def summary(self) -> dict:
        t = np.array(self.times) * 1e3
        return {"rmse_mm": 1e3 * math.sqrt(self.sq_dr / self.met) if self.met else math.nan,
                "f": self.met / self.valid if self.valid else math.nan,
                "big_per_scan": float(np.mean(self.big_per_scan)),
                "big_p90": float(np.percentile(self.big_per_scan, 90)),
                "lines": float(np.mean(self.lines_per_scan)), "segments": float(np.mean(self.segments_per_scan)),
                "median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99))}


def run_real(data_dir: Path, per_log: int, variants: list[str], progress: bool) -> dict:
    """{log: {variant or "smsm"/"iepf": PLETally}} on ``per_log`` evenly spaced scans of every
    CARMEN log (``*.clf.gz``) in ``data_dir``."""
    out = {}
    known = ("intel-lab.clf.gz", "fr079.clf.gz", "laserazos-sm3.clf.gz")  # the order of docs/tuning.md
    logs = sorted(data_dir.glob("*.clf.gz"), key=lambda p: (known.index(p.name) if p.name in known else 3, p.name))
    if not logs:
        print(f"wsac_ablation: --real-data: no CARMEN log (*.clf.gz) in {data_dir}", file=sys.stderr)
    for path in logs:
        name = path.name
        scans = list(read_carmen(path))
        picks = np.unique(np.linspace(0, len(scans) - 1, min(per_log, len(scans))).astype(int))
        tallies = {v: PLETally() for v in [*variants, "smsm", "iepf"]}
        for i in tqdm(picks.tolist(), desc=name, file=sys.stderr, disable=not progress):
            scan = scans[i]
            for v in variants:
                lines, dt = _call(v, scan.ranges, scan.angles, i)
                tallies[v].add(lines, scan.ranges, scan.angles, dt)
            for m in ("smsm", "iepf"):
                t0 = time.perf_counter()
                lines = extract_lines(scan.ranges, scan.angles, method=m, seed=i)
                tallies[m].add(lines, scan.ranges, scan.angles, time.perf_counter() - t0)
        out[name] = tallies
    return out


def format_synthetic(results: dict) -> str:
    rows = ["| variant | worst mean\\|dr\\|/CRB | worst mean\\|dα\\|/CRB | worst det % (pooled) | "
            "worst lines/det | false/scan | lines/scan | median ms | p99 ms |",
            "|---|---|---|---|---|---|---|---|---|"]
    for label, res in results.items():
        o = res.overall()
        rows.append(f"| {label} | {o['max_dr_over_crb']:.2f} | {o['max_dalpha_over_crb']:.2f} | "
                    f"{o['min_detection_pct']:.2f} ({o['pooled_detection_pct']:.2f}) | "
                    f"{o['max_lines_per_detection']:.3f} | {o['false_per_scan']:.4f} | {o['lines_per_scan']:.2f} | "
                    f"{o['median_ms']:.2f} | {o['p99_ms']:.2f} |")
    return "\n".join(rows)


def format_real(real: dict) -> str:
    labels = list(next(iter(real.values())))
    rows = ["| variant | RMSE mm (per log) | mean RMSE mm | f mean | rays \\|dr\\|>0.5 m /scan (p90) | "
            "lines/scan | segments/scan | median ms | p99 ms |",
            "|---|---|---|---|---|---|---|---|---|"]
    for label in labels:
        s = [real[log][label].summary() for log in real]
        per_log = " / ".join(f"{x['rmse_mm']:.0f}" for x in s)
        rows.append(f"| {label} | {per_log} | {np.mean([x['rmse_mm'] for x in s]):.0f} | "
                    f"{np.mean([x['f'] for x in s]):.3f} | {np.mean([x['big_per_scan'] for x in s]):.2f} "
                    f"({np.mean([x['big_p90'] for x in s]):.1f}) | {np.mean([x['lines'] for x in s]):.1f} | "
                    f"{np.mean([x['segments'] for x in s]):.1f} | {np.median([x['median_ms'] for x in s]):.2f} | "
                    f"{np.max([x['p99_ms'] for x in s]):.2f} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=300, help="synthetic scans, paper setting (default 300)")
    ap.add_argument("--sigma", type=float, default=0.03, help="synthetic range noise, metres (default 0.03)")
    ap.add_argument("--spurious", type=float, default=0.2, help="synthetic spurious fraction (default 0.2)")
    ap.add_argument("--seed", type=int, default=0, help="synthetic seed, as scanlines bench --seed (default 0)")
    ap.add_argument("--real-scans", type=int, default=100, help="evenly spaced scans per real log (default 100; 0 = none)")
    ap.add_argument("--real-data", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared" / "data",
                    help="directory with the CARMEN logs (default ../shared/data)")
    ap.add_argument("--variants", default=",".join(STAGES), help="comma-separated subset of: " + ", ".join(VARIANTS))
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        print(f"wsac_ablation: --variants: unknown {unknown}; accepted: {', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    for label in variants:
        print(f"  {label}: {VARIANTS[label][2]}")
    if args.scans > 0:
        print(f"\nSynthetic benchmark, paper world, sigma {100 * args.sigma:g} cm, {100 * args.spurious:g} % spurious, "
              f"{args.scans} scans, seed {args.seed}\n")
        print(format_synthetic(run_synthetic(args.scans, variants, not args.no_progress, args.sigma, args.spurious,
                                             args.seed)))
    if args.real_scans > 0:
        real = run_real(args.real_data, args.real_scans, variants, not args.no_progress)
        if real:
            print(f"\nReal logs ({', '.join(real)}), {args.real_scans} evenly spaced scans each, PLE ray-cast\n")
            print(format_real(real))
    return 0


if __name__ == "__main__":
    sys.exit(main())
