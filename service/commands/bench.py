"""``scanlines bench``: the WSAC paper's synthetic experiment, Cramer-Rao bounds, real logs.

Runs WSAC, SMSM and IEPF on the same simulated scans (:mod:`service.benchmark.synthetic`),
prints Table 1 per method and wall, the time per scan, WSAC against SMSM, a
pass/fail summary against WSAC's quality bars and, by default, the same summary at
sigma 1 / 5 cm and 0 / 40 % spurious. Writes ``bench.md`` and ``bench.png``
into ``--out`` (default: scanlines/bench in the user's cache folder, never the
current directory) and says where. ``--sweep METHOD.FIELD=V1,V2`` re-runs one method per value
(the sweeps that chose the defaults); ``--real-data DIR`` runs every method on
every log there (CARMEN logs and LMS2xx device captures), evaluates the lines
with the ray-cast protocol of the PLE paper and writes ``real.md``, ``real.png``
(scans with the rays that pass through segments) and ``real-summary.png``.
``--furnished`` (on by default) adds the furnished rooms
(:mod:`service.benchmark.furnished`): rays that pass through each method's segments, in
``bench.md`` and ``furnished.png``. ``--tracking`` (on by default) adds the line map's
section (:mod:`service.benchmark.tracking`): identity switches, fragmentation and keep
rate per wall and the motion error on the synthetic path, the mapper's time per scan (and,
unless ``--no-furnished``, the same on the furnished path as information) and, with
``--real-data``, the relative pose error against the logs' corrected poses (odometry
prior, lines alone, raw odometry) and the map's ray-cast consistency, in ``tracking.md``
and ``tracking.png``. The progress bar goes to stderr, the tables to stdout.
"""

from __future__ import annotations

import argparse
import os
import sys
import zlib
from pathlib import Path

from mapping import METHODS


class BenchUsageError(ValueError):
    """A bad ``scanlines bench`` option (exit status 2)."""

    exit_code = 2


def _positive_int(name: str):
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            n = 0
        if n < 1:
            raise argparse.ArgumentTypeError(f"{name} must be a whole number >= 1, got {text!r}")
        return n
    return parse


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"--spurious must be a fraction in [0, 1] (0.2 = 20 %), got {text!r}")
    return v


def _sigma(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"--sigma must be metres in (0, 1) (0.03 = 3 cm), got {text!r}")
    return v


def _methods(text: str) -> list[str]:
    names = [t.strip().lower() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in METHODS]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"--methods takes a comma-separated list of {', '.join(METHODS)}; got {text!r}")
    return list(dict.fromkeys(names))


def default_out_dir(env=os.environ) -> Path:
    """Where ``bench`` writes without ``--out``: ``$XDG_CACHE_HOME/scanlines/bench``, else
    ``~/.cache/scanlines/bench`` (outside any checkout, so a run never dirties one)."""
    cache = env.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "scanlines" / "bench"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bench", help="benchmark WSAC, SMSM and IEPF (the paper's experiment, CRBs, real logs)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scans", type=_positive_int("--scans"), default=1000,
                   help="scans along the path (default 1000, the paper's)")
    p.add_argument("--seed", type=int, default=0,
                   help="simulator seed, and the seed of the --real-scans sample (default 0)")
    p.add_argument("--spurious", type=_fraction, default=0.2,
                   help="fraction of readings replaced by uniform values in [0, 32 m] (default 0.2)")
    p.add_argument("--sigma", type=_sigma, default=0.03, help="range noise, metres (default 0.03)")
    p.add_argument("--methods", type=_methods, default=list(METHODS),
                   help="comma-separated methods (default wsac,smsm,iepf)")
    p.add_argument("--baseline", choices=METHODS, default="smsm",
                   help="method the time ratios and the WSAC comparison refer to (default smsm)")
    p.add_argument("--out", type=Path, default=None,
                   help="directory for bench.md, bench.png, real.md, real.png, real-summary.png, sweep.md "
                        "(default $XDG_CACHE_HOME/scanlines/bench, else ~/.cache/scanlines/bench)")
    p.add_argument("--conditions", action=argparse.BooleanOptionalAction, default=True,
                   help="also run sigma 1 / 5 cm and spurious 0 / 40 %% (default on)")
    p.add_argument("--condition-scans", type=_positive_int("--condition-scans"), default=1000,
                   help="scans per extra condition (default 1000; never more than --scans)")
    p.add_argument("--furnished", action=argparse.BooleanOptionalAction, default=True,
                   help="also run the furnished rooms (doorways, clutter, railing, curved wall, mixed "
                        "pixels): rays through segments per method, in bench.md and furnished.png, and with "
                        "--tracking the furnished path's identity and motion in tracking.md (default on)")
    p.add_argument("--furnished-scans", type=_positive_int("--furnished-scans"), default=300,
                   help="scans of the furnished rooms (default 300; never more than --scans)")
    p.add_argument("--tracking", action=argparse.BooleanOptionalAction, default=True,
                   help="also measure the line map (mapping.mapper.LineMapper): identity switches per wall and "
                        "motion error on the synthetic path, time per scan; with --real-data the relative pose "
                        "error against the logs' corrected poses and the map's consistency; in tracking.md and "
                        "tracking.png (default on)")
    p.add_argument("--tracking-scans", type=_positive_int("--tracking-scans"), default=1000,
                   help="scans of the tracking section's synthetic path and of its furnished path (default "
                        "1000; never more than --scans)")
    p.add_argument("--tracking-real-scans", type=_positive_int("--tracking-real-scans"), default=None,
                   metavar="N", help="the first N scans of each real log in the tracking section (consecutive: "
                                     "motion needs them; default --real-scans if given, else every scan)")
    p.add_argument("--sweep", action="append", default=[], metavar="METHOD.FIELD=V1,V2,...",
                   help="run METHOD once per value of one parameter (e.g. wsac.t_sigma=2.5,3,3.5, "
                        "smsm.split_distance=0.1,0.12); repeatable; replaces the main run")
    p.add_argument("--real-data", type=Path, default=None, metavar="DIR",
                   help="also run every method on every log in DIR (CARMEN logs, scanlines-raw "
                        "recordings, bare LMS2xx captures; e.g. ../shared/data) and evaluate them "
                        "with the PLE paper's ray-cast protocol")
    p.add_argument("--real-scans", type=_positive_int("--real-scans"), default=None, metavar="N",
                   help="N random scans per real log, seeded by --seed (the PLE paper used 50; "
                        "default every scan)")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                   help="progress bar on stderr (default on)")
    p.set_defaults(func=run)


def run(args) -> int:
    from service.benchmark import plots, real_logs, report, sweep, synthetic

    if args.baseline not in args.methods and "wsac" in args.methods and len(args.methods) > 1:
        args.baseline = next(m for m in args.methods if m != "wsac")
    if args.real_data is not None and not args.real_data.is_dir():
        raise BenchUsageError(f"--real-data: {args.real_data} is not a directory")
    specs = []
    for spec in args.sweep:  # checked before anything is created
        try:
            specs.append((spec, sweep.parse_sweep(spec)))
        except ValueError as exc:
            raise BenchUsageError(str(exc)) from None
    if args.out is None:
        args.out = default_out_dir()
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BenchUsageError(f"--out: cannot create {args.out}: {exc.strerror}") from None
    config = synthetic.BenchConfig(scans=args.scans, seed=args.seed, sigma=args.sigma, spurious=args.spurious)
    out = sys.stdout

    if specs:
        texts = []
        for spec, _ in specs:
            _, text = sweep.run_sweep(config, spec, args.progress, baseline=None)
            print(text + "\n", file=out, flush=True)
            texts.append(text)
        (args.out / "sweep.md").write_text("\n\n".join(texts) + "\n")
        print(f"wrote {args.out / 'sweep.md'}", file=out)
        return 0

    methods = {m: None for m in args.methods}
    result = synthetic.run_benchmark(config, methods, args.progress,
                                 label="main")
    conditions = []
    if args.conditions:
        n = min(args.condition_scans, args.scans)
        for label, sigma, spurious in (
            (f"sigma 1 cm, {n} scans", 0.01, args.spurious),
            (f"sigma 5 cm, {n} scans", 0.05, args.spurious),
            (f"spurious 0 %, {n} scans", args.sigma, 0.0),
            (f"spurious 40 %, {n} scans", args.sigma, 0.4),
        ):
            cfg = synthetic.BenchConfig(scans=n, seed=args.seed, sigma=sigma, spurious=spurious)
            conditions.append(synthetic.run_benchmark(cfg, methods, args.progress, label=label))
    result.label = f"sigma {args.sigma * 100:g} cm, spurious {args.spurious * 100:g} %, {args.scans} scans"
    bench_md = report.format_report(result, conditions, baseline=args.baseline)
    furnished = None
    if args.furnished:
        from service.benchmark import furnished as furnished_rooms

        cfg = furnished_rooms.furnished_config(min(args.furnished_scans, args.scans), args.seed, args.sigma)
        furnished = furnished_rooms.run_furnished(cfg, methods, args.progress)
        bench_md += "\n\n" + furnished_rooms.format_furnished(furnished)
    print(bench_md, file=out, flush=True)
    (args.out / "bench.md").write_text(bench_md + "\n")
    plots.plot_benchmark(result, args.out / "bench.png")
    print(f"wrote {args.out / 'bench.md'} and {args.out / 'bench.png'}", file=out)
    if furnished is not None:
        plots.plot_furnished(furnished, args.out / "furnished.png")
        print(f"wrote {args.out / 'furnished.png'}", file=out)

    tracking_synthetic = tracking_furnished = None
    if args.tracking:
        from service.benchmark import tracking

        cfg = synthetic.BenchConfig(scans=min(args.tracking_scans, args.scans), seed=args.seed, sigma=args.sigma,
                                    spurious=args.spurious)
        tracking_synthetic = tracking.run_synthetic_tracking(cfg, args.progress)
        tracking_md = report.format_tracking_synthetic(tracking_synthetic)
        print("\n" + tracking_md, file=out, flush=True)
        if args.furnished:
            cfg = tracking.furnished_tracking_config(min(args.tracking_scans, args.scans), args.seed, args.sigma)
            tracking_furnished = tracking.run_furnished_tracking(cfg, args.progress)
            text = report.format_tracking_synthetic(tracking_furnished)
            print("\n" + text, file=out, flush=True)
            tracking_md += "\n\n" + text

    if args.real_data is not None:
        logs, skipped = load_real_logs(args.real_data, args.real_scans, args.seed)
        if not logs:
            raise BenchUsageError(f"--real-data: no log in {args.real_data} (accepted: CARMEN logs, "
                                  "scanlines-raw recordings, bare LMS2xx captures)")
        result = real_logs.run_real_logs(logs, methods, args.progress)
        sample = (f"{args.real_scans} random scans per log (seed {args.seed}; every scan of a log with fewer)"
                  if args.real_scans is not None else "every scan of each log")
        text = "## Real data (ray-cast evaluation, no ground truth)\n\n" + report.format_ple(
            result, args.baseline if args.baseline in methods else next(iter(methods)), sample)
        if skipped:
            text += "\n\nNot evaluated: " + "; ".join(skipped) + "."
        print("\n" + text, file=out, flush=True)
        (args.out / "real.md").write_text(text + "\n")
        plots.plot_real(result.kept, args.out / "real.png")
        plots.plot_real_summary(result, args.out / "real-summary.png")
        print(f"wrote {args.out / 'real.md'}, {args.out / 'real.png'} and {args.out / 'real-summary.png'}",
              file=out)
    if args.tracking:
        real = []
        if args.real_data is not None:
            real = run_real_tracking(args.real_data, args.tracking_real_scans or args.real_scans, args.progress)
            text = report.format_tracking_real(*real)
            print("\n" + text, file=out, flush=True)
            tracking_md += "\n\n" + text
            real = real[0]
        (args.out / "tracking.md").write_text(tracking_md + "\n")
        plots.plot_tracking(tracking_synthetic, real, args.out / "tracking.png", furnished=tracking_furnished)
        print(f"wrote {args.out / 'tracking.md'} and {args.out / 'tracking.png'}", file=out)
    return 0


def run_real_tracking(data_dir: Path, n: int | None, progress: bool) -> tuple[list, list[str]]:
    """The tracking section on every file of ``data_dir`` (file name order): the
    :class:`service.benchmark.tracking.RealTracking` of each log with raw odometry and
    corrected poses (its first ``n`` scans, or all), and a phrase per other file saying why
    it is not applicable."""
    from service.benchmark import tracking

    logs, skipped = [], []
    for path in sorted(p for p in data_dir.iterdir() if p.is_file()):
        log, why = tracking.read_pose_log(path, n)
        if log is None:
            if why != "not a log":
                skipped.append(f"{path.name} ({why})")
        else:
            logs.append(log)
    return tracking.run_real_tracking(logs, progress), skipped


def carmen_log(path: Path, n: int | None = None, seed: int = 0):
    """A CARMEN log (``mapping.carmen.read_carmen``) as a ``service.benchmark.real_logs.RealLog``, ``n``
    random scans of it (``real_logs.sample_indices``) or all; a cut or corrupt ``.gz``
    gives the scans before the cut and says so in ``problem``."""
    from mapping.carmen import CarmenStats, read_carmen
    from service.benchmark import real_logs

    stats = CarmenStats()
    scans, problem = [], ""
    try:
        scans.extend(read_carmen(path, stats))  # malformed lines are counted by reason and skipped
    except (EOFError, OSError, zlib.error) as exc:
        problem = f"ends early ({type(exc).__name__}: {exc})"
    if stats.skipped:
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(stats.skipped_by_reason.items()))
        problem = "; ".join(filter(None, [problem, f"skipped {stats.skipped} malformed FLASER lines: {skipped}"]))
    top, source = real_logs.carmen_max_range(stats.rules)  # after the read: PARAM lines may come late
    keep = real_logs.sample_indices(len(scans), n, seed)
    return real_logs.RealLog(path.name, [real_logs.RealScan(scans[i].ranges, scans[i].angles, top, f"line {scans[i].line}")
                                     for i in keep], len(scans), source, problem,
                         real_logs.ranges_fingerprint(s.ranges for s in scans))


def device_capture_log(path: Path, fmt: str, n: int | None, seed: int):
    """A device capture (``fmt`` as ``service.recordings.detect_format`` names it: a scanlines-raw
    recording, a bare LMS2xx capture, a host's text log of the telegrams) as a
    ``service.benchmark.real_logs.RealLog``: decoded with the driver's codec in the measuring mode the
    stream says (``RawRecording``); each scan's maximum range is its measuring mode's
    largest distance."""
    from service.benchmark import real_logs
    from service.recordings import RawRecording

    kind = {"bare": {"bare": True}, "host-log": {"host_log": True}}.get(fmt, {})
    recording = RawRecording(str(path), **kind)
    scans = [real_logs.RealScan(s.ranges, s.angles, s.config.measuring_mode.max_range(s.config.units),
                            f"scan {s.sequence}") for s in recording]
    tops = sorted({s.max_range for s in scans})
    source = f"LMS2xx measuring mode's maximum {', '.join(f'{t:g}' for t in tops)} m"
    keep = real_logs.sample_indices(len(scans), n, seed)
    crc = recording.counters()["crc_errors"]
    problem = "; ".join(filter(None, [f"ends early ({recording.truncated})" if recording.truncated else "",
                                      *(f"skipped {what}" for what in recording.skip_report()),
                                      f"{crc} telegrams with a bad CRC" if crc else ""]))
    return real_logs.RealLog(path.name, [scans[i] for i in keep], len(scans), source, problem,
                         real_logs.ranges_fingerprint(s.ranges for s in scans))


def load_real_logs(data_dir: Path, n: int | None = None, seed: int = 0) -> tuple[list, list[str]]:
    """Every log in ``data_dir`` (file name order) as ``service.benchmark.real_logs.RealLog`` (``n`` random
    scans of each, or all), and a phrase per file not evaluated and why (not a log, too few
    scans to be one, unreadable, the same scans as a file before it: one recording in two
    formats counts once)."""
    from service.benchmark import real_logs
    from service.recordings import RecordingError, ReplayFormatError, detect_format

    logs, skipped = [], []
    for path in sorted(p for p in data_dir.iterdir() if p.is_file()):
        try:
            fmt = detect_format(str(path))
            log = carmen_log(path, n, seed) if fmt == "carmen" else device_capture_log(path, fmt, n, seed)
        except ReplayFormatError:
            skipped.append(f"{path.name} (not a log)")
            continue
        except (OSError, EOFError, ValueError, RecordingError, zlib.error) as exc:
            skipped.append(f"{path.name} (unreadable: {exc})")
            continue
        if log.total < real_logs.MIN_LOG_SCANS:
            skipped.append(f"{path.name} ({log.total} scan{'' if log.total == 1 else 's'}: fewer than {real_logs.MIN_LOG_SCANS}, a sample, not a log)")
            continue
        same = next((other.name for other in logs if other.fingerprint == log.fingerprint), None)
        if same is not None:
            skipped.append(f"{path.name} (the same {log.total} scans as {same})")
            continue
        logs.append(log)
    return logs, skipped
