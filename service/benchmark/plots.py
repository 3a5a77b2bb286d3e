"""The benchmark's figures (PNG, matplotlib imported only when one is drawn)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from service.benchmark.furnished import FurnishedResult, example_indices
from service.benchmark.real_logs import (
    FAR_DR,
    PASS_SIGMAS,
    QUOTED_ROS,
    RealResult,
    RealScan,
    ray_errors,
    real_means,
)
from service.benchmark.synthetic import METHODS, REFERENCE_SIGMA, BenchResult, WallTally, method_of

# --------------------------------------------------------------------------- figures

def _scan_frame(ranges, angles, line_sets) -> tuple[float, float, float] | None:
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
    frame = frame if frame is not None else _scan_frame(ranges, angles, [lines])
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
    frame = (_scan_frame(result.example.ranges, result.config.angles(),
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
        frame = _scan_frame(scan.ranges, scan.angles, list(found.values()))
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


def plot_furnished(result: FurnishedResult, path: str | Path) -> Path:
    """PNG: a few furnished scans (rows) per method (columns), segments drawn, the rays
    that pass through a segment in red from the scanner to their reading."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result.tallies)
    indices = example_indices(result)
    angles = result.config.angles()
    fig, axes = plt.subplots(max(len(indices), 1), max(len(names), 1),
                             figsize=(4.2 * max(len(names), 1), 4.0 * max(len(indices), 1)), squeeze=False)
    for row, i in enumerate(indices):
        scan = result.scans[i]
        frame = _scan_frame(scan.ranges, angles, [result.tallies[n].examples[i][0] for n in names])
        for col, name in enumerate(names):
            lines, passing = result.tallies[name].examples[i]
            ax = axes[row, col]
            _draw_scan(ax, scan.ranges, angles, lines,
                       f"scan {i}: {name.upper()} {len(lines)} lines, {int(passing.sum())} pass-through", frame)
            for k in np.flatnonzero(passing):
                r = scan.ranges[k]
                ax.plot([0, r * math.cos(angles[k])], [0, r * math.sin(angles[k])], "-", color="red", lw=0.6)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def _cdf(ax, values, label, color=None, ls="-"):
    v = np.sort(np.asarray(values, dtype=float))
    if v.size:
        ax.plot(v, np.arange(1, v.size + 1) / v.size, ls, lw=1.5, label=label, color=color)


def _clip_x(ax, value_sets):
    """x from 0 to 1.2 x the largest p95 of ``value_sets`` (the CDFs' tails stay off the axes' scale)."""
    tops = [float(np.percentile(v, 95)) for v in value_sets if len(v)]
    if tops and max(tops) > 0:
        ax.set_xlim(0.0, 1.2 * max(tops))


def _synthetic_tracking_row(axes, result, what: str, bars: bool) -> None:
    """One row of :func:`plot_tracking`: switches per wall per pose source, and the
    lines-alone motion error CDFs, of ``result`` (``what`` names the path); the bars'
    lines drawn only when ``bars`` (the paper path)."""
    from service.benchmark.tracking import BARS

    ax = axes[0]
    walls = sorted({w for t in result.identity.values() for w in t.sightings})
    width = 0.8 / max(len(result.identity), 1)
    for k, (name, tally) in enumerate(result.identity.items()):
        per = tally.per_wall()
        ax.bar(np.arange(len(walls)) + k * width, [per[w]["switches_per_1000"] if w in per else 0 for w in walls],
               width, label=name)
    if bars:
        ax.axhline(BARS["switches_per_1000"], color="k", lw=1, ls="--", label="bar")
    ax.set_xticks(np.arange(len(walls)) + width * (len(result.identity) - 1) / 2, [str(w) for w in walls])
    ax.set_xlabel("wall")
    ax.set_ylabel("identity switches per 1000 scans")
    ax.set_title(f"{what}, {result.config.scans} scans: switches per wall", fontsize=9)
    ax.legend(fontsize=7)
    trans, rot, _ = result.motion
    for ax, values, unit, bar in ((axes[1], trans * 100, "translation, cm", BARS["motion_median_cm"]),
                                  (axes[2], np.degrees(rot), "rotation, deg", BARS["motion_median_deg"])):
        _cdf(ax, values, "lines alone")
        if bars:
            ax.axvline(bar, color="k", lw=1, ls="--", label="bar (median)")
        ax.axhline(0.5, color="0.7", lw=0.8)
        _clip_x(ax, [values, [bar]] if bars else [values])
        ax.set_xlabel(f"motion error per scan ({unit})")
        ax.set_ylabel("fraction of scans")
        ax.set_title(f"{what}: motion error CDF ({unit.split(',')[0]})", fontsize=9)
        if ax.get_legend_handles_labels()[0]:  # a one-scan run has no motion and, without bars, nothing to label
            ax.legend(fontsize=7)


def plot_tracking(synthetic, real=(), path: str | Path = "tracking.png", furnished=None) -> Path:
    """PNG of the tracking section. Synthetic path (``synthetic``:
    :class:`service.benchmark.tracking.SyntheticTracking`, or None): identity switches per
    wall per pose source, and the lines-alone motion error CDFs (translation, rotation); the
    furnished path (``furnished``, the same kind, or None) the same in its own row, without
    the bars (information). Per applicable real log
    (:class:`service.benchmark.tracking.RealTracking`): the translation and rotation RPE
    CDFs of the odometry prior, lines alone and the raw odometry, and the map's ray-cast
    RMSE and f beside the per-scan lines'."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from service.benchmark.tracking import REAL_SOURCES

    logs = [r for r in real if not r.reason]
    paths = [(r, what, bars) for r, what, bars in ((synthetic, "synthetic path", True),
                                                    (furnished, "furnished path (information)", False))
             if r is not None]
    rows = max(len(paths) + len(logs), 1)
    fig, axes = plt.subplots(rows, 3, figsize=(14.0, 3.4 * rows), squeeze=False)
    for row, (result, what, bars) in enumerate(paths):
        _synthetic_tracking_row(axes[row], result, what, bars)
    row = len(paths)
    styles = {"odom+lines": ("tab:blue", "-"), "lines": ("tab:orange", "-"), "odometry": ("0.2", "--")}
    for r in logs:
        for col, (k, scale, unit) in enumerate(((0, 100.0, "translation, cm"), (1, math.degrees(1.0), "rotation, deg"))):
            ax = axes[row, col]
            for source in REAL_SOURCES:
                _cdf(ax, r.rpe[source][k] * scale, source, *styles[source])
            ax.axhline(0.5, color="0.7", lw=0.8)
            # Framed on the bar's two (the lines-alone tail reaches metres: its p90 is in the table).
            _clip_x(ax, [r.rpe[source][k] * scale for source in ("odom+lines", "odometry")])
            ax.set_xlabel(f"relative pose error per scan pair ({unit})")
            ax.set_ylabel("fraction of pairs")
            ax.set_title(f"{r.name}: {len(r.rpe[REAL_SOURCES[0]][0])} pairs against the corrected poses", fontsize=9)
            ax.legend(fontsize=7)
        ax = axes[row, 2]
        m, on, ln = r.map_tally.summary(), r.map_on_lines_tally.summary(), r.lines_tally.summary()
        lv, lvon = r.live_tally.summary(), r.live_on_lines_tally.summary()
        fl, flon = r.floor_tally.summary(), r.floor_on_lines_tally.summary()
        ax.bar(range(7), [m["rmse_mm"], on["rmse_mm"], lv["rmse_mm"], lvon["rmse_mm"], fl["rmse_mm"], flon["rmse_mm"],
                          ln["rmse_mm"]],
               color=["tab:green", "tab:olive", "tab:blue", "tab:cyan", "tab:red", "salmon", "0.5"])
        ax.set_xticks(range(7), [f"final map\nall rays\nf {m['f']:.3f}", f"final map\nlines' rays\nf {on['f']:.3f}",
                                 f"live map\nall rays\nf {lv['f']:.3f}", f"live map\nlines' rays\nf {lvon['f']:.3f}",
                                 f"floor*\nall rays\nf {fl['f']:.3f}", f"floor*\nlines' rays\nf {flon['f']:.3f}",
                                 f"per-scan\nlines\nf {ln['f']:.3f}"], fontsize=6)
        ax.text(0.98, 0.97, "* floor: the previous scan's\nlines, no map", transform=ax.transAxes, ha="right", va="top",
                fontsize=6)
        ax.set_ylabel("ray-cast RMSE (mm)")
        ax.set_title(f"{r.name}: map consistency at the corrected poses", fontsize=9)
        row += 1
    if not paths and not logs:
        axes[0, 0].text(0.5, 0.5, "nothing measured", ha="center")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return Path(path)
