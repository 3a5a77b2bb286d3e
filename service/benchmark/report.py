"""The benchmark's Markdown: Table 1 per method, time per scan, the comparison, the bars,
the other conditions' summary and the real logs' PLE table (pure text from results)."""

from __future__ import annotations

import math
from collections.abc import Sequence

from service.benchmark.real_logs import QUOTED_ROS, RealResult, common_rmse_mm, real_means
from service.benchmark.synthetic import (
    MIN_SAMPLES,
    PAPER_SCANS,
    REFERENCE_SIGMA,
    TOO_FEW,
    BenchResult,
    MethodResult,
    WallTally,
    above,
    check_bars,
    method_of,
    paired_abs_dr,
    same_results,
)

# --------------------------------------------------------------------------- Markdown

def cell(v, fmt="{:.2f}"):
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
            str(wall), str(s["lines"]), f"{s['detected']}/{s['eligible']}", cell(s["detection_pct"]),
            cell(s["lines_per_detection"], "{:.3f}"),
            cell(s["dalpha_mean"] * 1e3), cell(s["dalpha_std"] * 1e3), cell(s["crb_alpha"] * 1e3),
            cell(s["dalpha_over_crb"]),
            cell(s["dr_mean"] * 1e3, "{:.1f}"), cell(s["dr_std"] * 1e3, "{:.1f}"), cell(s["crb_r"] * 1e3, "{:.1f}"),
            cell(s["dr_over_crb"]), cell(s["aimed_pct"], "{:.1f}"), cell(s["clean_pct"], "{:.1f}"),
        ]) + " |")
    o = res.overall()
    rows.append("")
    rows.append(f"lines per scan {o['lines_per_scan']:.2f}, false lines per scan {o['false_per_scan']:.4f}, "
                f"cost per scan {cell(o['cost_per_scan'], '{:.1f}')} nats (mapping.cost), "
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
                    f"{cell(rm)} | {cell(rp)} | {cell(t['cpu_median_ms'], '{:.3f}')} | {cell(t['cpu_p99_ms'], '{:.3f}')} |")
    rows += ["", "Wall-clock time of each extract_lines call (the bars use it); CPU time is this thread's "
             "(time.thread_time, CLOCK_THREAD_CPUTIME_ID): a wall p99 far above the CPU p99 means the "
             "process was preempted by other load on the machine."]
    return "\n".join(rows)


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
        better = (above(sa["clean_pct"], sb["clean_pct"]) and above(sa["aimed_pct"], sb["aimed_pct"])
                  and (not pa.size or pa.mean() < pb.mean()))  # the bar's rule (check_bars)
        diff = pa - pb
        z = (diff.mean() / (diff.std(ddof=1) / math.sqrt(diff.size))
             if diff.size > 1 and diff.std() > 0 else math.nan)
        rows.append(f"| {wall} | {cell(sa['clean_pct'], '{:.1f}')} | {cell(sb['clean_pct'], '{:.1f}')} | "
                    f"{cell(sa['aimed_pct'], '{:.1f}')} | {cell(sb['aimed_pct'], '{:.1f}')} | "
                    f"{cell(sa['dr_mean'] * 1e3, '{:.1f}')} | {cell(sb['dr_mean'] * 1e3, '{:.1f}')} | {pa.size} | "
                    f"{cell(pa.mean() * 1e3 if pa.size else math.nan, '{:.2f}')} / "
                    f"{cell(pb.mean() * 1e3 if pb.size else math.nan, '{:.2f}')} | {cell(z, '{:+.1f}')} | "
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
    return (f"| {label} | {res.name.upper()} | {cell(o['max_dr_over_crb'])} ({cell(o['mean_dr_over_crb'])}) | "
            f"{cell(o['max_dalpha_over_crb'])} ({cell(o['mean_dalpha_over_crb'])}) | "
            f"{cell(o['min_clean_pct'], '{:.1f}')} ({cell(o['pooled_clean_pct'], '{:.1f}')}) | "
            f"{cell(o['min_aimed_pct'], '{:.1f}')} | "
            f"{cell(o['min_detection_pct'], '{:.2f}')} ({cell(o['pooled_detection_pct'], '{:.2f}')}) | "
            f"{cell(o['max_lines_per_detection'], '{:.3f}')} ({cell(o['pooled_lines_per_detection'], '{:.3f}')}) | "
            f"{cell(o['false_per_scan'], '{:.4f}')} | {cell(o['lines_per_scan'])} | {cell(o['cost_per_scan'], '{:.1f}')} | "
            f"{cell(o['median_ms'], '{:.3f}')} | "
            f"{cell(o['p99_ms'], '{:.3f}')} | {cell(o['cpu_p99_ms'], '{:.3f}')} |")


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
        return (f"| {log} | {m.upper()} | {s['scans']} | {cell(s['rmse_mm'], '{:.1f}')} | {cell(s['f'], '{:.3f}')} | "
                f"{cell(s['far_per_scan'])} | {cell(common, '{:.1f}')} | {cell(s['lines_per_scan'])} | "
                f"{cell(s['segments_per_scan'])} | {cell(s['cost_per_scan'], '{:.1f}')} | "
                f"{cell(s['median_ms'], '{:.3f}')} | {cell(s['p99_ms'], '{:.3f}')} | "
                f"{cell(rm)} | {cell(rp)} | {s['errors']} |")

    for log, per in result.tallies.items():
        base = per[baseline].summary() if baseline in per else None
        for m, t in per.items():
            rows.append(row(log, m, t.summary(), common_rmse_mm(result.common[log][m]), base))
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




# --------------------------------------------------------------------------- tracking

def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else math.nan


def _times_table(extract_times, update_times: dict, log: str = "") -> list[str]:
    """Markdown rows of a timed pass's per-scan times (s): WSAC's extraction and each of
    ``update_times`` ({mapper: [s]}): median, p90, p99, the median of each block of
    :data:`service.benchmark.tracking.TIMES_BLOCK` scans, the median's ratio to WSAC's."""
    from service.benchmark.tracking import TIMES_BLOCK, times_summary

    e = times_summary(extract_times)
    rows = [f"| time per scan, one pass{f' ({log})' if log else ''} | median (ms) | p90 (ms) | p99 (ms) | "
            f"median per {TIMES_BLOCK} scans (ms) | median / WSAC's |", "|---|---|---|---|---|---|"]
    named = [("WSAC extract_lines", e)] + [(f"LineMapper.update, {n}", times_summary(v)) for n, v in update_times.items()]
    for name, t in named:
        blocks = ", ".join(f"{v:.3f}" for v in t["per_block_ms"]) or "-"
        rows.append(f"| {name} | {cell(t['median_ms'], '{:.3f}')} | {cell(t['p90_ms'], '{:.3f}')} | "
                    f"{cell(t['p99_ms'], '{:.3f}')} | {blocks} | {cell(_ratio(t['median_ms'], e['median_ms']))} |")
    return rows


def format_tracking_bars(bars) -> str:
    rows = ["| tracking bar | measured | |", "|---|---|---|"]
    rows += [f"| {name} | {text} | {verdict_word(ok)} |" for name, text, ok in bars]
    return "\n".join(rows)


def format_tracking_synthetic(result) -> str:
    """Markdown of :class:`service.benchmark.tracking.SyntheticTracking`: identity per pose
    source and per wall, the lines-alone motion error, the time per scan, the bars (the
    paper path's; the furnished path's figures are information)."""
    from service.benchmark.tracking import (
        MIN_SCANS_FOR_SWITCHES,
        PAPER_PATH,
        rpe_summary,
        synthetic_bars,
    )

    c = result.config
    paper = result.world == PAPER_PATH
    if paper:
        out = [f"## Tracking: synthetic path, {c.scans} scans", "",
               f"The paper world's path (seed {c.seed}, sigma {c.sigma * 100:g} cm, spurious {c.spurious * 100:g} %), "]
    else:
        out = [f"## Tracking: furnished path, {c.scans} scans (information: no bar)", "",
               "The issue's bars are on the paper path (above); these figures judge nothing. "
               f"The furnished world's path (seed {c.seed}, sigma {c.sigma * 100:g} cm, spurious "
               f"{c.spurious * 100:g} %, mixed pixels at {c.mixed * 100:g} % of depth edges: the furnished "
               "condition's scans; doorways, an opening, a hole, tables, chairs, a person, a railing of posts in "
               "front of the south wall). Only straight walls count (collinear pieces around a door, an opening or "
               "a hole are one wall): a line on the curved wall, the pillar, a leg or a post is a false line by the "
               "matching rules. "]
    out[-1] += (
           "WSAC's lines fed to mapping.mapper.LineMapper given the true sensor poses (trusted poses) and given "
           "nothing (lines alone). A line's wall is the majority wall of its clean readings; a wall's line in a scan "
           f"is the line with most of them; a scan sights a wall with >= {c.min_clean} clean readings of it. "
           "A switch: the wall's track changes between consecutive scans that both "
           "have a line for it (per wall, per 1000 scans of the run); keep: the share of such pairs with the same "
           "track; fragments: distinct tracks of the wall over the run.")
    out += ["",
           "| poses | walls | consecutive pairs | switches | switches/wall/1000 scans (worst, mean) | "
           "keep % (worst wall, pooled) | fragments per wall (mean, max) |",
           "|---|---|---|---|---|---|---|"]
    for name, tally in result.identity.items():
        s = tally.summary()
        out.append(f"| {name} | {s['walls']} | {s['pairs']} | {s['switches']} | "
                   f"{cell(s['max_switches_per_1000'], '{:.1f}')}, {cell(s['mean_switches_per_1000'], '{:.1f}')} | "
                   f"{cell(s['min_keep_pct'], '{:.2f}')}, {cell(s['pooled_keep_pct'], '{:.2f}')} | "
                   f"{cell(s['mean_fragments'], '{:.1f}')}, {cell(s['max_fragments'], '{:.0f}')} |")
    out += ["", "| wall | " + " | ".join(f"{n}: sightings, switches, keep %, fragments" for n in result.identity) + " |",
            "|---|" + "---|" * len(result.identity)]
    walls = sorted({w for t in result.identity.values() for w in t.sightings})
    per = {n: t.per_wall() for n, t in result.identity.items()}
    for w in walls:
        cells = []
        for n in result.identity:
            s = per[n].get(w)
            cells.append("-" if s is None else
                         f"{s['sightings']}, {s['switches']}, {cell(s['keep_pct'], '{:.1f}')}, {s['fragments']}")
        out.append(f"| {w} | " + " | ".join(cells) + " |")
    m = rpe_summary(*result.motion)
    out += ["", "Motion, lines alone: the error of each estimated motion between consecutive scans against the "
            "true one (invert(true) o estimated).", "",
            "| pairs | translation median (cm) | p90 (cm) | rotation median (deg) | p90 (deg) | cm per m | deg per m |",
            "|---|---|---|---|---|---|---|",
            f"| {m['pairs']} | {cell(m['trans_median_cm'])} | {cell(m['trans_p90_cm'])} | "
            f"{cell(m['rot_median_deg'], '{:.3f}')} | {cell(m['rot_p90_deg'], '{:.3f}')} | "
            f"{cell(m['trans_cm_per_m'])} | {cell(m['rot_deg_per_m'], '{:.3f}')} |", "",
            *_times_table(result.extract_times, result.update_times), "",
            "Wall-clock times of each call in one pass that runs what the service's scan path runs: per scan "
            "WSAC's extraction, then the one mapper (lines alone); LineMapper.update is tracking and motion. "
            "The trusted-pose mapper runs in a second pass over the same lines, untimed.", ""]
    if not paper:
        return "\n".join(out).rstrip()
    if c.scans < MIN_SCANS_FOR_SWITCHES:
        out += [f"Small sample: {c.scans} scans; one switch is already more than "
                f"{1000 / c.scans:.1f} per 1000 scans, so a failing switch bar says "
                f"'{verdict_word(TOO_FEW)}' below {MIN_SCANS_FOR_SWITCHES} scans.", ""]
    out.append(format_tracking_bars(synthetic_bars(result)))
    return "\n".join(out)


def format_tracking_real(results, skipped: Sequence[str] = ()) -> str:
    """Markdown of the real logs' tracking (:class:`service.benchmark.tracking.RealTracking`
    per log): relative pose errors per source, map consistency, time, the bars."""
    from service.benchmark.tracking import REAL_SOURCES, real_bars, rpe_summary

    out = ["## Tracking: real logs", "",
           "Relative pose error between consecutive scans against the logs' corrected FLASER poses "
           "(sensor poses: robot pose o (0, 0, -90 deg)): e = invert(corrected motion) o estimated motion; "
           "per scan pair (median, p90) and per metre travelled (sum of errors / corrected distance). "
           "Sources: odom+lines = LineMapper with the raw odometry (the log's last ODOM record before each "
           "scan) as prior; lines = LineMapper given nothing; odometry = the raw odometry itself.", "",
           "| log | source | pairs | translation median (cm) | p90 (cm) | rotation median (deg) | p90 (deg) | "
           "cm per m | deg per m | median / odometry's (translation, rotation) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    applicable = [r for r in results if not r.reason]
    for r in applicable:
        raw = rpe_summary(*r.rpe["odometry"])
        for source in REAL_SOURCES:
            s = rpe_summary(*r.rpe[source])
            rt = s["trans_median_cm"] / raw["trans_median_cm"] if raw["trans_median_cm"] > 0 else math.nan
            rr = s["rot_median_deg"] / raw["rot_median_deg"] if raw["rot_median_deg"] > 0 else math.nan
            out.append(f"| {r.name} | {source} | {s['pairs']} | {cell(s['trans_median_cm'])} | "
                       f"{cell(s['trans_p90_cm'])} | {cell(s['rot_median_deg'], '{:.3f}')} | "
                       f"{cell(s['rot_p90_deg'], '{:.3f}')} | {cell(s['trans_cm_per_m'])} | "
                       f"{cell(s['rot_deg_per_m'], '{:.3f}')} | {cell(rt)}, {cell(rr)} |")
    out += ["", "Map consistency at the corrected poses: the PLE ray-cast tally (RMSE over the valid rays "
            "that meet a segment, f = those / valid rays) of every scan against the final map of a LineMapper "
            "given the corrected poses (its map_lines() segments placed in the scan frame at the scan's "
            "corrected pose), beside the same tally of the scan's own lines. The final map, not the map at "
            "that scan: it is the map the run leaves (what a consumer keeps and the queryable answers), and "
            "every scan is judged against lines fused from every visit, so drift, duplicates and smeared "
            "extents after a loop count; the map at a scan holds that scan's own lines just fused (the live rows "
            "below measure it). The RMSE of the rays within 0.5 m of their segment tells a misplaced map (high) from one "
            "with segments where the laser saw through (low, with many rays beyond 0.5 m). "
            "Two comparisons, each with its bars: *all rays* (every valid ray: the map meets nearly every ray, "
            "including rays whose return is clutter, a person or a door in front of a wall, which no line model "
            "explains, while the scan's lines meet only the rays they explain) and *the lines' rays* (only the rays "
            "the scan's own lines meet: the map's RMSE over those it meets, beside the lines' over the same rays, "
            "and f = the share of those rays the map meets, 1 for the lines themselves). "
            "The *live* rows, a second view with verdicts of their own: the same map as published right after each "
            "scan was added (what a subscriber sees at that moment: confirmed and dormant tracks, not yet carved by the "
            "later scans, a wall seen once not yet confirmed), ray cast from that scan at its corrected pose; only "
            "its tracks within the laser's maximum range of the sensor are cast. "
            "The *data's floor* rows (information, no bar): every scan but the first against the previous scan's own "
            "lines placed at its corrected pose: no map and no fusion, the nearest scan in time, so what they miss "
            "is the data's own: the corrected poses' error between neighbouring scans and what one step of "
            "viewpoint hides or shows. Any map built at these poses inherits it.", "",
            "| log | what | scans | ray-cast RMSE (mm) | f | rays \\|dr\\| > 0.5 m per scan | "
            "RMSE of \\|dr\\| <= 0.5 m (mm) | segments/scan | map lines |", "|---|---|---|---|---|---|---|---|---|"]
    for r in applicable:
        for what, tally in (("map (final, corrected poses), all rays", r.map_tally),
                            ("map (final, corrected poses), the lines' rays", r.map_on_lines_tally),
                            ("map (live: right after each scan), all rays", r.live_tally),
                            ("map (live: right after each scan), the lines' rays", r.live_on_lines_tally),
                            ("the previous scan's lines (no map: the data's floor), all rays", r.floor_tally),
                            ("the previous scan's lines (no map: the data's floor), the lines' rays",
                             r.floor_on_lines_tally),
                            ("per-scan lines", r.lines_tally)):
            s = tally.summary()
            out.append(f"| {r.name} | {what} | {s['scans']} | {cell(s['rmse_mm'], '{:.1f}')} | {cell(s['f'], '{:.3f}')} | "
                       f"{cell(s['far_per_scan'])} | {cell(s['rmse_near_mm'], '{:.1f}')} | "
                       f"{cell(s['segments_per_scan'], '{:.1f}')} | "
                       f"{r.map_lines if tally in (r.map_tally, r.map_on_lines_tally) else '-'} |")
    for r in applicable:
        out += ["", *_times_table(r.extract_times, r.update_times, r.name)]
    out += ["", "Wall-clock times of each call in one pass per log that runs what the service's scan path runs: "
            "per scan WSAC's extraction, then the one mapper (odometry prior); LineMapper.update is tracking and "
            "motion. The lines-alone and trusted-pose mappers, the ray casts and the live map run in a second pass "
            "over the same lines, untimed."]
    logs = "; ".join(f"{r.name}: {r.scans} of {r.total} scans"
                     + (f" (from the first ODOM record: {r.skipped} before it)" if r.skipped else "")
                     + (f" ({r.problem})" if r.problem else "") for r in applicable)
    out += ["", f"Scans (consecutive, from the first): {logs or 'none'}."]
    na = [f"{r.name} ({r.reason})" for r in results if r.reason] + list(skipped)
    if na:
        out += ["", "Not applicable: " + "; ".join(na) + "."]
    bars = [b for r in applicable for b in real_bars(r)]
    if bars:
        out += ["", format_tracking_bars(bars)]
    return "\n".join(out)
