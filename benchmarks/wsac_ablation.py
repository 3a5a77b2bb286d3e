"""Ablation of WSAC's stages: each stage off, one at a time, on the synthetic benchmark and on
the real logs (PLE ray-cast protocol). docs/tuning.md holds the result ("What each stage adds").

    nice .venv/bin/python benchmarks/wsac_ablation.py --scans 1000 --real-scans 200 [--real-data ../shared/data]

A stage is turned off by patching the interpreted kernel, `mapping._wsac_kernel` (a function
replaced or a module constant set, restored afterwards), and running
``extract_lines(..., compiled=False)``; a few variants change a WSACParams field instead. The
product has no such switches: this is measurement only. Every variant runs interpreted, so
its time per scan is interpreted time (compare variants with each other, not with the bar);
the default also runs compiled ("default (compiled)": the real time; the table says whether
its lines are the interpreted default's).

Synthetic: `scanlines bench` conditions (paper world, 361 beams over 180 deg), tallied by
`service.benchmark.synthetic`'s own matching. Real logs: every log `scanlines bench --real-data` reads
(`service.commands.bench.load_real_logs`, ``--real-scans`` random scans per log, seed
``--real-seed``), evaluated by `service.benchmark.real_logs.ray_errors` / `PLETally` (the PLE protocol),
with SMSM and IEPF at their defaults beside. The cost per scan (`mapping.cost`) is always
taken under the default WSACParams (sigma of the run), so variants that change a field are
comparable.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mapping import WSACParams, _wsac_kernel, extract_lines
from mapping.cost import params_cost
from mapping.freespace import cut_lines
from service.benchmark.real_logs import PLETally, ray_errors
from service.benchmark.synthetic import (
    BenchConfig,
    MethodResult,
    same_results,
    sensor_params,
    simulate,
    tally_matches,
)

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@dataclasses.dataclass(frozen=True)
class Variant:
    """One ablation variant: ``kernel`` {`mapping._wsac_kernel` attribute: replacement} patched
    for the call, ``params`` {WSACParams field: value} changed, ``rule_after``: the free-space
    rule applied afterwards (`mapping.freespace.cut_lines` at the default free_space_sigmas,
    as `extract_lines` does for SMSM and IEPF), ``what`` the stage it removes."""

    what: str
    kernel: dict = dataclasses.field(default_factory=dict)
    params: dict = dataclasses.field(default_factory=dict)
    rule_after: bool = False


_long_runs = _wsac_kernel._long_runs  # the original, for the seed-refit variant


def _long_runs_every_run_a_seed(x, y, rho, phi, mem, count, min_run, three_sigma_r, lo, hi, kept, seed):
    """`_long_runs` where, when asked for the window's runs (lo >= 0), every kept run is one."""
    n_kept, _ = _long_runs(x, y, rho, phi, mem, count, min_run, three_sigma_r, -1, -1, kept, seed)
    if lo < 0:
        return n_kept, 0
    seed[:n_kept] = kept[:n_kept]
    return n_kept, n_kept


def _unexplained_beyond_only(rho_p, phi_p, r, alpha, fs_margin):
    """`_unexplained` with the rule one-sided: only a ray that returned beyond the line."""
    cos_inc = math.cos(phi_p - alpha)
    return cos_inc > 1e-9 and rho_p - r / cos_inc > fs_margin


def _none(*_args):
    return None


VARIANTS = {
    "default": Variant("every stage on (interpreted)"),
    "-seed refit": Variant("the first refit uses every gathered long run, not only the window's runs",
                           kernel={"_long_runs": _long_runs_every_run_a_seed}),
    "-regather": Variant("no refit + re-gather rounds (REFIT_ROUNDS = 0): the line of the window's runs, "
                         "the first gather's runs as its readings", kernel={"REFIT_ROUNDS": 0}),
    "-piece test": Variant("no piece test (_prune keeps every piece: loop, completion, final)",
                           kernel={"_prune": lambda *a: -1}),
    "-reassign": Variant("no junction reassignment (_reassign_lines, both passes)",
                         kernel={"_reassign_lines": _none}),
    "-completion": Variant("no completion (_gather_band finds nothing)", kernel={"_gather_band": lambda *a: 0}),
    "-merge": Variant("no cost merge (_merge_lines, both passes)", kernel={"_merge_lines": _none}),
    "-end test": Variant("no end test (END_TRIM = 0)", kernel={"END_TRIM": 0}),
    "-beam test": Variant("no beam test (_beam_test keeps every member)",
                          kernel={"_beam_test": lambda x, y, rho, phi, mem, count, r, alpha, *rest: (count, r, alpha)}),
    "-cost keep": Variant("every line and segment kept (_pays_for_itself always true)",
                          kernel={"_pays_for_itself": lambda *a: True}),
    "-observation cut": Variant("no in-kernel observation cut and no rule (free_space_sigmas = inf)",
                                params={"free_space_sigmas": math.inf}),
    "-observation cut +rule after": Variant("no in-kernel cut (free_space_sigmas = inf), then "
                                            "freespace.cut_lines at 5 sigma, as for SMSM/IEPF",
                                            params={"free_space_sigmas": math.inf}, rule_after=True),
    # Single constants (not stages): is the value one that matters?
    "COMPLETE_MIN_RUN=min_run": Variant("the completion's shortest run = min_run (5, not 3)",
                                        kernel={"COMPLETE_MIN_RUN": WSACParams().min_run}),
    "REACH_GATES=1": Variant("the reassignment's reach 1 gate (not 2.5)", kernel={"REACH_GATES": 1.0}),
    "LAMBDA_ANGLE=10deg": Variant("breakpoint angle 10 deg (not 5)", kernel={"LAMBDA_ANGLE": math.radians(10.0)}),
    "LAMBDA_ANGLE=7.5deg": Variant("breakpoint angle 7.5 deg (not 5)", kernel={"LAMBDA_ANGLE": math.radians(7.5)}),
    "MAX_BAND=1": Variant("prediction bands not widened by extrapolation (MAX_BAND = 1, not 2)",
                          kernel={"MAX_BAND": 1.0}),
    # The free-space rule (docs/tuning.md's section on it): one side only, and its multiple (a field).
    "free space beyond only": Variant("the in-kernel cut one-sided: a ray returning in front of a segment "
                                      "does not end it", kernel={"_unexplained": _unexplained_beyond_only}),
    "free_space_sigmas=2.5": Variant("free-space rule at 2.5 sigma (not 5)", params={"free_space_sigmas": 2.5}),
    "free_space_sigmas=3.5": Variant("free-space rule at 3.5 sigma (not 5)", params={"free_space_sigmas": 3.5}),
}
#: The default --variants: the stages, one at a time, and one value of each constant.
STAGES = [v for v in VARIANTS if not v.startswith("free") and v != "LAMBDA_ANGLE=7.5deg"]
COMPILED = "default (compiled)"


@contextlib.contextmanager
def patched_kernel(changes: dict) -> Iterator[None]:
    """`mapping._wsac_kernel`'s attributes set to ``changes`` for the duration (each must exist)."""
    originals = {name: getattr(_wsac_kernel, name) for name in changes}
    try:
        for name, value in changes.items():
            setattr(_wsac_kernel, name, value)
        yield
    finally:
        for name, value in originals.items():
            setattr(_wsac_kernel, name, value)


def run_variant(variant: Variant, ranges, angles, seed: int, base: WSACParams) -> tuple[list, float]:
    """(lines, seconds) of WSAC on one scan with ``variant`` applied to ``base`` (interpreted)."""
    params = dataclasses.replace(base, **variant.params)
    with patched_kernel(variant.kernel):
        t0 = time.perf_counter()
        lines = extract_lines(ranges, angles, method="wsac", seed=seed, params=params, compiled=False)
        if variant.rule_after:
            with np.errstate(invalid="ignore"):
                returns = np.where(ranges > base.min_range, ranges, np.nan)
            lines = cut_lines(lines, returns, angles, base.sigma, base.free_space_sigmas)
        return lines, time.perf_counter() - t0


def _compiled(ranges, angles, seed: int, base: WSACParams) -> tuple[list, float]:
    t0 = time.perf_counter()
    lines = extract_lines(ranges, angles, method="wsac", seed=seed, params=base, compiled=True)
    return lines, time.perf_counter() - t0


def run_synthetic(config: BenchConfig, variants: list[str], progress: bool) -> dict:
    """{variant: MethodResult} on the benchmark's scans of ``config``, plus the compiled default;
    every variant is told the condition's sigma."""
    base = WSACParams(sigma=config.sigma)
    scans = simulate(config)
    angles = config.angles()
    results = {v: MethodResult(v, base, {}) for v in [*variants, COMPILED]}
    _compiled(scans[0].ranges, angles, 0, base)  # compile or load from numba's cache, untimed
    for i, scan in enumerate(tqdm(scans, desc=f"synthetic seed {config.seed}", file=sys.stderr,
                                  disable=not progress)):
        seed = config.seed * 100_003 + i
        for v in [*variants, COMPILED]:
            lines, dt = _compiled(scan.ranges, angles, seed, base) if v == COMPILED else \
                run_variant(VARIANTS[v], scan.ranges, angles, seed, base)
            results[v].times.append(dt)
            tally_matches(results[v], lines, scan, angles, config)
            results[v].costs.append(params_cost(scan.ranges, angles, lines, base).total)
    return results


def run_real(data_dir: Path, per_log: int, variants: list[str], progress: bool, seed: int = 0,
             sigma: float = 0.03) -> dict:
    """{log: {variant, COMPILED, "smsm", "iepf": PLETally}} on ``per_log`` random scans of every
    log in ``data_dir``; every method told ``sigma`` (metres) as `scanlines bench` does."""
    from service.commands.bench import load_real_logs

    logs, skipped = load_real_logs(data_dir, per_log, seed)
    for phrase in skipped:
        print(f"wsac_ablation: not evaluated: {phrase}", file=sys.stderr)
    base = WSACParams(sigma=sigma)
    baselines = {m: sensor_params(m, sigma) for m in ("smsm", "iepf")}
    out = {}
    for log in logs:
        tallies = {v: PLETally() for v in [*variants, COMPILED, *baselines]}
        if log.scans:
            _compiled(log.scans[0].ranges, log.scans[0].angles, 0, base)
        for i, scan in enumerate(tqdm(log.scans, desc=log.name, file=sys.stderr, disable=not progress)):
            for v in tallies:
                if v in baselines:
                    t0 = time.perf_counter()
                    lines = extract_lines(scan.ranges, scan.angles, method=v, seed=i, params=baselines[v])
                    dt = time.perf_counter() - t0
                    cost_params = baselines[v]
                else:
                    lines, dt = _compiled(scan.ranges, scan.angles, i, base) if v == COMPILED else \
                        run_variant(VARIANTS[v], scan.ranges, scan.angles, i, base)
                    cost_params = base
                dr, valid = ray_errors(scan.ranges, scan.angles, lines, scan.max_range)
                tallies[v].times.append(dt)
                tallies[v].add(dr, valid, lines, params_cost(scan.ranges, scan.angles, lines, cost_params).total)
        out[log.name] = tallies
    return out


SYNTHETIC_HEAD = ("| variant | worst mean\\|dr\\|/CRB | worst mean\\|dα\\|/CRB | worst det % (pooled) | "
                  "worst lines/det | false/scan | lines/scan | cost/scan (nats) | median ms | p99 ms |")


def format_synthetic(results: dict) -> str:
    rows = [SYNTHETIC_HEAD, "|" + "---|" * 10]
    for label, res in results.items():
        o = res.overall()
        rows.append(f"| {label} | {o['max_dr_over_crb']:.2f} | {o['max_dalpha_over_crb']:.2f} | "
                    f"{o['min_detection_pct']:.2f} ({o['pooled_detection_pct']:.2f}) | "
                    f"{o['max_lines_per_detection']:.3f} | {o['false_per_scan']:.4f} | {o['lines_per_scan']:.2f} | "
                    f"{o['cost_per_scan']:.1f} | {o['median_ms']:.2f} | {o['p99_ms']:.2f} |")
    if "default" in results:
        same = same_results(results["default"], results[COMPILED])
        rows.append(f"\nCompiled default's lines the interpreted default's: {'yes' if same else 'NO'}.")
    return "\n".join(rows)


REAL_HEAD = ("| variant | RMSE mm (per log) | mean RMSE mm | f mean | rays \\|dr\\|>0.5 m /scan | lines/scan | "
             "segments/scan | cost/scan (nats) | median ms | p99 ms |")


def format_real(real: dict) -> str:
    logs = list(real)
    rows = [f"Logs: {' / '.join(logs)}.", "", REAL_HEAD, "|" + "---|" * 10]
    for label in real[logs[0]]:
        s = [real[log][label].summary() for log in logs]

        def mean(key, s=s):
            return float(np.mean([x[key] for x in s]))

        per_log = " / ".join(f"{x['rmse_mm']:.0f}" for x in s)
        rows.append(f"| {label} | {per_log} | {mean('rmse_mm'):.1f} | {mean('f'):.3f} | {mean('far_per_scan'):.2f} | "
                    f"{mean('lines_per_scan'):.2f} | {mean('segments_per_scan'):.2f} | {mean('cost_per_scan'):.1f} | "
                    f"{np.median([x['median_ms'] for x in s]):.2f} | {max(x['p99_ms'] for x in s):.2f} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=300, help="synthetic scans (default 300; 0 = none)")
    ap.add_argument("--sigma", type=float, default=0.03, help="synthetic range noise, metres (default 0.03)")
    ap.add_argument("--spurious", type=float, default=0.2, help="synthetic spurious fraction (default 0.2)")
    ap.add_argument("--seed", type=int, default=0, help="synthetic seed, as scanlines bench --seed (default 0)")
    ap.add_argument("--real-scans", type=int, default=0, help="random scans per real log (default 0 = none)")
    ap.add_argument("--real-seed", type=int, default=0, help="seed of the real-log sample (default 0)")
    ap.add_argument("--real-sigma", type=float, default=0.03,
                    help="sigma every method is told on the real logs, metres (default 0.03)")
    ap.add_argument("--real-data", type=Path, default=DEFAULT_DATA,
                    help="directory with the logs (default ../shared/data)")
    ap.add_argument("--variants", default=",".join(STAGES), help="comma-separated subset of: " + ", ".join(VARIANTS))
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        print(f"wsac_ablation: --variants: unknown {unknown}; accepted: {', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    for label in variants:
        print(f"- {label}: {VARIANTS[label].what}")
    if args.scans > 0:
        config = BenchConfig(scans=args.scans, sigma=args.sigma, spurious=args.spurious, seed=args.seed)
        print(f"\nSynthetic benchmark, paper world, sigma {100 * args.sigma:g} cm, {100 * args.spurious:g} % "
              f"spurious, {args.scans} scans, seed {args.seed}\n")
        print(format_synthetic(run_synthetic(config, variants, not args.no_progress)), flush=True)
    if args.real_scans > 0:
        real = run_real(args.real_data, args.real_scans, variants, not args.no_progress, args.real_seed,
                        args.real_sigma)
        if real:
            print(f"\nReal logs, {args.real_scans} random scans each (seed {args.real_seed}), sigma "
                  f"{100 * args.real_sigma:g} cm, PLE ray-cast\n")
            print(format_real(real))
    return 0


if __name__ == "__main__":
    sys.exit(main())
