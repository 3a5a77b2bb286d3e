"""The real logs' ray-cast evaluation (the PLE protocol, no ground truth): each method's
segments against the measured ranges of CARMEN logs and LMS2xx device captures."""

from __future__ import annotations

import contextlib
import hashlib
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from service.benchmark.progress import progress_bar
from service.benchmark.synthetic import default_params, method_of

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
        bar = progress_bar(len(log.scans), log.name, progress)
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


def common_rmse_mm(sums) -> float:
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
        mean["common_rmse_mm"] = float(np.nanmean([common_rmse_mm(c[m]) for c in result.common.values()]))
        mean["scans"] = sum(r["scans"] for r in rows)
        mean["errors"] = sum(r["errors"] for r in rows)
        out[m] = mean
    return out


