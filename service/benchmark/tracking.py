"""The tracking section of ``scanlines bench``: line identity, motion and the line map
(:class:`mapping.mapper.LineMapper`) measured on the synthetic path and on real logs.

Synthetic path (:func:`run_synthetic_tracking`): the paper world's scans
(:func:`service.benchmark.synthetic.simulate`, ground-truth wall per reading), WSAC's lines,
fed to two mappers: one given the true sensor poses (``pose=``), one given nothing (lines
alone). A line's wall is the majority wall of its clean readings; a wall's line in a scan
is the line with most of its readings; a scan sights a wall when it has at least
``BenchConfig.min_clean`` clean readings of it (:func:`sighted_walls`), the rule of the
bench's detection statistics. Only straight walls count: a line on a round surface (a
curved wall, a pillar, a leg, a post) is a false line by the matching rules, and a curved
wall's lines take turns as the sensor moves along it. The furnished path
(:func:`run_furnished_tracking`: :func:`fixtures.world.furnished_world`, the furnished
condition's noise and mixed pixels) is the same measure on a harder world, shown as
information: the issue's bars are on the paper path. Per wall:

- an *identity switch*: the track of the wall's line changes between consecutive scans
  that both have a line for it; reported per 1000 scans of the run;
- *fragmentation*: distinct tracks the wall's line had over the run;
- *keep rate*: the share of such consecutive pairs with the same track.

The lines-alone mapper's poses give the motion error (:func:`relative_pose_errors`
against the true path) and its update time the tracking cost per scan, timed in a pass of
its own as the service's scan path runs it (the extraction, then that one mapper).

Real logs (:func:`run_real_tracking`): each CARMEN log with raw odometry (``ODOM``) and
corrected ``FLASER`` poses runs three mappers (odometry as prior, lines alone, corrected
poses trusted). The relative pose error between consecutive scans against the corrected
poses is measured for the first two and for the raw odometry itself (the odometry-prior
mapper, the service's, runs in a timed pass of its own, the extraction then that mapper per
scan: the tracking cost per scan; the other two in a second pass, untimed); the trusted-pose
mapper's final map is ray cast from every scan at its corrected pose (the PLE tally of
:mod:`service.benchmark.real_logs`) beside the scan's own lines; so is its *live* map, the
map as published right after that scan was added (what a subscriber sees at that moment).

Sensor poses are ``compose(robot pose, (0, 0, -pi/2))`` (the scan frame has x to the
device's right, y forward; a robot pose has x forward).
"""

from __future__ import annotations

import contextlib
import math
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapping.line import Segment
from mapping.lineset import LineSet, compose, wrap_angle
from service.benchmark.progress import progress_bar
from service.benchmark.real_logs import FAR_DR, PLETally, carmen_max_range, ray_errors, valid_rays
from service.benchmark.synthetic import TOO_FEW, BenchConfig, sensor_params
from service.warmup import load_tracking_kernels

#: The scan frame in the robot frame (x m, y m, theta rad): the laser looks forward.
SENSOR_IN_ROBOT = (0.0, 0.0, -math.pi / 2)
#: Seconds between simulated scans (180 deg / 0.5 deg at 500 kBd: 37.5 Hz).
SCAN_PERIOD = 1.0 / 37.5
#: The issue's bars.
BARS = {
    "switches_per_1000": 1.0,    # identity switches per wall per 1000 scans, at most
    "keep_pct": 99.0,            # consecutive sightings of a wall keeping its track, at least
    "motion_median_cm": 1.0,     # synthetic per-scan motion error, lines alone, median at most
    "motion_median_deg": 0.2,
    "rpe_ratio": 0.5,            # odometry-prior RPE median / raw odometry's, at most
    "map_rmse_ratio": 1.5,       # map ray-cast RMSE / the per-scan lines', at most
    "map_f_ratio": 0.9,          # map f / the per-scan lines', at least
    "update_median_ms": 0.3,     # mapper update (tracking + motion) per scan, median at most
}
#: The synthetic paths' names in the results: the issue's bars judge the paper path only.
PAPER_PATH = "paper"
FURNISHED_PATH = "furnished"
#: Scans of the furnished path in the tracking section by default: the paper path's count.
#: At 300 (the furnished condition's) a step is 10 cm and one switch already 3.3 per 1000
#: scans; 300 and 1000 scans put different walls worst (docs/tuning.md, "Identity on the
#: furnished path").
FURNISHED_TRACKING_SCANS = 1000
#: A switch-rate verdict needs this many scans: fewer and one switch already exceeds the bar.
MIN_SCANS_FOR_SWITCHES = 1000
#: Pose sources of the real-log runs, in table order: the mapper with the odometry prior,
#: the mapper with lines alone, and the raw odometry (no mapper).
REAL_SOURCES = ("odom+lines", "lines", "odometry")
#: Scans per block of the per-block medians of the times (:func:`times_summary`).
TIMES_BLOCK = 1000
#: The live map's name in the bars: the map right after each scan was added, ray cast from that scan.
LIVE_MAP = "live map (right after each scan)"


def sensor_pose(robot_pose) -> np.ndarray:
    """The sensor's pose (x m, y m, theta rad) of a robot pose (x forward, REP 103)."""
    return compose(robot_pose, SENSOR_IN_ROBOT)


# --------------------------------------------------------------------------- identity

def line_walls(lines, wall_ids: np.ndarray, spurious: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(wall, count) per line: the wall (id > 0) most of the line's clean readings hit and how
    many of them do; (-1, 0) for a line with none. ``spurious`` readings (True) do not count."""
    walls = np.full(len(lines), -1, dtype=int)
    counts = np.zeros(len(lines), dtype=int)
    for k, line in enumerate(lines):
        idx = np.asarray(line.indices, dtype=int)
        if spurious is not None:
            idx = idx[~spurious[idx]]
        ids = wall_ids[idx]
        ids = ids[ids > 0]
        if ids.size:
            values, n = np.unique(ids, return_counts=True)
            walls[k], counts[k] = int(values[np.argmax(n)]), int(n.max())
    return walls, counts


def wall_tracks(walls: np.ndarray, counts: np.ndarray, track_ids: Sequence[int]) -> dict[int, int]:
    """{wall: track} of one scan: each wall's line is its line with most of its readings
    (the first of equals); walls without a line are absent."""
    best: dict[int, tuple[int, int]] = {}
    for wall, count, track in zip(walls.tolist(), counts.tolist(), track_ids, strict=True):
        if wall > 0 and count > best.get(wall, (-1, 0))[0]:
            best[wall] = (count, int(track))
    return {w: t for w, (_, t) in best.items()}


def sighted_walls(wall_ids: np.ndarray, spurious: np.ndarray, ranges: np.ndarray, min_clean: int) -> set[int]:
    """The walls (id > 0) a scan sees with at least ``min_clean`` clean readings (not
    ``spurious``, finite ``ranges``): the walls the bench's detection statistics count in
    that scan (:attr:`service.benchmark.synthetic.BenchConfig.min_clean`). Fewer readings give
    a line whose (r, alpha) may be decimetres off the wall, which a tracker rightly does not
    associate; such a scan is no sighting of the wall for the identity figures."""
    clean = ~np.asarray(spurious, dtype=bool) & np.isfinite(ranges)
    ids, n = np.unique(np.asarray(wall_ids)[clean], return_counts=True)
    return {int(w) for w, k in zip(ids.tolist(), n.tolist(), strict=True) if w > 0 and k >= min_clean}


def identity_stats(sightings: Sequence[tuple[int, int]], scans: int) -> dict:
    """One wall's identity over a run of ``scans`` scans, from its ``sightings`` ((scan
    index, track) in scan order): ``sightings``, ``pairs`` (consecutive scans both seeing
    it), ``switches`` (pairs whose tracks differ), ``switches_per_1000`` (per 1000 scans of
    the run), ``keep_pct`` (pairs keeping the track, NaN without pairs), ``fragments``
    (distinct tracks)."""
    pairs = switches = 0
    for (i, a), (j, b) in zip(sightings, sightings[1:], strict=False):
        if j == i + 1:
            pairs += 1
            switches += a != b
    return {
        "sightings": len(sightings),
        "pairs": pairs,
        "switches": switches,
        "switches_per_1000": 1000.0 * switches / scans if scans else math.nan,
        "keep_pct": 100.0 * (pairs - switches) / pairs if pairs else math.nan,
        "fragments": len({t for _, t in sightings}),
    }


@dataclass
class IdentityTally:
    """Every wall's sightings (wall -> [(scan index, track)]) over a run of ``scans`` scans."""

    scans: int = 0
    sightings: dict = field(default_factory=dict)

    def add(self, index: int, tracks: dict[int, int]) -> None:
        self.scans = max(self.scans, index + 1)
        for wall, track in tracks.items():
            self.sightings.setdefault(wall, []).append((index, track))

    def per_wall(self) -> dict[int, dict]:
        return {w: identity_stats(s, self.scans) for w, s in sorted(self.sightings.items())}

    def summary(self) -> dict:
        """Worst and mean switches per wall per 1000 scans, total switches, min keep % per
        wall and pooled, mean and max fragments per wall, walls, pairs."""
        walls = self.per_wall()
        rows = list(walls.values())
        pairs = sum(r["pairs"] for r in rows)
        switches = sum(r["switches"] for r in rows)

        def agg(fn, key):
            vals = [r[key] for r in rows if not math.isnan(r[key])]
            return float(fn(vals)) if vals else math.nan

        return {
            "walls": len(rows),
            "pairs": pairs,
            "switches": switches,
            "max_switches_per_1000": agg(max, "switches_per_1000"),
            "mean_switches_per_1000": agg(np.mean, "switches_per_1000"),
            "min_keep_pct": agg(min, "keep_pct"),
            "pooled_keep_pct": 100.0 * (pairs - switches) / pairs if pairs else math.nan,
            "mean_fragments": agg(np.mean, "fragments"),
            "max_fragments": agg(max, "fragments"),
        }


# --------------------------------------------------------------------------- motion

def _compose_many(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.column_stack([a[:, 0] + c * b[:, 0] - s * b[:, 1], a[:, 1] + s * b[:, 0] + c * b[:, 1],
                            wrap_angle(a[:, 2] + b[:, 2])])


def _invert_many(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.column_stack([-c * a[:, 0] - s * a[:, 1], s * a[:, 0] - c * a[:, 1], wrap_angle(-a[:, 2])])


def relative_motions(poses) -> np.ndarray:
    """(n-1, 3): the motion between consecutive poses (x m, y m, theta rad), each in the frame
    of the earlier one: ``invert(p[i]) o p[i+1]``."""
    p = np.asarray(poses, dtype=float).reshape(-1, 3)
    return _compose_many(_invert_many(p[:-1]), p[1:])


def relative_pose_errors(estimated, truth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(translation m, rotation rad, travelled m), each (n-1,): the relative pose error
    between consecutive poses, ``e = invert(true motion) o estimated motion`` (|e_xy|,
    |e_theta|), and the true distance between them. Frame-independent: ``estimated`` and
    ``truth`` (n, 3) may be in different world frames."""
    est, true = relative_motions(estimated), relative_motions(truth)
    err = _compose_many(_invert_many(true), est)
    return np.hypot(err[:, 0], err[:, 1]), np.abs(err[:, 2]), np.hypot(true[:, 0], true[:, 1])


def rpe_summary(translation, rotation, travelled) -> dict:
    """Median and p90 per scan pair (cm, deg) and per metre travelled (sum of the errors /
    sum of the distances: cm/m, deg/m) of relative pose errors (m, rad, m)."""
    t, r, d = (np.asarray(v, dtype=float) for v in (translation, rotation, travelled))
    if not t.size:
        return {"pairs": 0, **{k: math.nan for k in ("trans_median_cm", "trans_p90_cm", "rot_median_deg",
                                                      "rot_p90_deg", "trans_cm_per_m", "rot_deg_per_m")}}
    metres = float(d.sum())
    return {
        "pairs": int(t.size),
        "trans_median_cm": 100.0 * float(np.median(t)),
        "trans_p90_cm": 100.0 * float(np.percentile(t, 90)),
        "rot_median_deg": math.degrees(float(np.median(r))),
        "rot_p90_deg": math.degrees(float(np.percentile(r, 90))),
        "trans_cm_per_m": 100.0 * float(t.sum()) / metres if metres > 0 else math.nan,
        "rot_deg_per_m": math.degrees(float(r.sum())) / metres if metres > 0 else math.nan,
    }


def times_summary(seconds) -> dict:
    """Median, p90 and p99 (ms) of per-scan times (s, in scan order), and ``per_block_ms``:
    the median of each :data:`TIMES_BLOCK` consecutive scans (the last block may be shorter),
    since the map, and with it the update's time, grows over a run."""
    t = np.asarray(seconds, dtype=float) * 1e3
    if not t.size:
        return {"median_ms": math.nan, "p90_ms": math.nan, "p99_ms": math.nan, "per_block_ms": [], "n": 0}
    blocks = [float(np.median(t[a:a + TIMES_BLOCK])) for a in range(0, t.size, TIMES_BLOCK)]
    return {"median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90)),
            "p99_ms": float(np.percentile(t, 99)), "per_block_ms": blocks, "n": int(t.size)}


# --------------------------------------------------------------------------- the map in a scan

@dataclass
class ConsistencyTally(PLETally):
    """The PLE ray-cast tally (:class:`service.benchmark.real_logs.PLETally`) and the RMSE of
    the rays within :data:`service.benchmark.real_logs.FAR_DR` (m) of their segment: how well
    the segments sit once the gross errors (a segment where the laser saw through) are set apart."""

    sq_near_dr: float = 0.0  # sum of dr^2 over the rays with |dr| <= FAR_DR, m^2

    def add(self, dr: np.ndarray, valid: np.ndarray, lines, cost: float = math.nan) -> None:
        super().add(dr, valid, lines, cost)
        near = dr[np.isfinite(dr) & (np.abs(np.nan_to_num(dr, nan=np.inf)) <= FAR_DR)]
        self.sq_near_dr += float(near @ near)

    def add_cast(self, dr: np.ndarray, valid: np.ndarray, n_lines: int, n_segments: int) -> None:
        """:meth:`add` of a ray cast given as its (dr, valid) and the lines and segments
        it cast (counts), as :func:`segments_ray_errors` returns it."""
        self.add(dr, valid, ())
        self.lines += n_lines
        self.segments += n_segments

    def summary(self) -> dict:
        near = self.hits - self.far
        return {**super().summary(),
                "rmse_near_mm": 1e3 * math.sqrt(self.sq_near_dr / near) if near else math.nan}


@dataclass(frozen=True)
class PlacedLine:
    """A map line's segments in a scan frame, as :func:`mapping.raycast.segment_end_points` reads them."""

    segments: tuple


def map_in_scan_frame(map_lines, pose) -> list[PlacedLine]:
    """The segments of ``map_lines`` (:class:`mapping.linemap.MapLine`, world frame) in the
    scan frame whose pose in the world is ``pose`` (x m, y m, theta rad)."""
    x, y, theta = (float(v) for v in pose)
    c, s = math.cos(theta), math.sin(theta)
    to_scan = np.array([[c, s], [-s, c]])  # R(theta)^T
    empty = np.zeros(0, dtype=np.intp)
    out = []
    for line in map_lines:
        segs = (np.asarray(line.segments, dtype=float).reshape(-1, 2, 2) - (x, y)) @ to_scan.T
        out.append(PlacedLine(tuple(Segment(start=seg[0], end=seg[1], indices=empty) for seg in segs)))
    return out


def lines_in_world(lines, pose) -> np.ndarray:
    """(S, 2, 2) end points (metres, world frame) of every segment of ``lines`` (`mapping.Line`,
    scan frame) of a scan whose pose in the world is ``pose`` (x m, y m, theta rad)."""
    return LineSet.from_lines(lines).transformed(pose).segments


def segments_ray_errors(ranges: np.ndarray, angles: np.ndarray, world_segments: np.ndarray, pose,
                        max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`service.benchmark.real_logs.ray_errors` of world-frame segments ((S, 2, 2) end
    points, metres) placed in the scan frame at ``pose`` (x m, y m, theta rad): the same
    (dr, valid), cast only with the segments some beam of ``angles`` can meet (those whose
    bearings from the sensor overlap the scan's; a segment behind the laser meets no ray)."""
    from mapping.raycast import predicted_ranges

    valid = valid_rays(ranges, max_range)
    x, y, theta = (float(v) for v in pose)
    c, s = math.cos(theta), math.sin(theta)
    local = (np.asarray(world_segments, dtype=float).reshape(-1, 2, 2) - (x, y)) @ np.array([[c, -s], [s, c]])
    local = local[_facing(local, angles)]
    predicted = predicted_ranges(angles, local[:, 0], local[:, 1])
    return np.where(valid & np.isfinite(predicted), np.asarray(ranges, dtype=float) - predicted, np.nan), valid


def _facing(local: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(S,) whether the arc of bearings each segment ((S, 2, 2), scan frame) spans from the
    origin overlaps the arc of the beams ``angles`` (rad), ends included."""
    b0 = np.arctan2(local[:, 0, 1], local[:, 0, 0])
    b1 = np.arctan2(local[:, 1, 1], local[:, 1, 0])
    width = wrap_angle(b1 - b0)
    low = np.where(width >= 0, b0, b1)
    width = np.abs(width)
    first, span = float(np.min(angles)), float(np.ptp(angles))
    start = np.mod(low - first, 2 * math.pi)  # where the segment's arc begins, from the first beam
    slack = 1e-9
    return (start <= span + slack) | (start + width >= 2 * math.pi - slack)


# --------------------------------------------------------------------------- synthetic path

@dataclass
class SyntheticTracking:
    """The synthetic path's figures: ``identity`` {"trusted poses" | "lines alone":
    IdentityTally}, ``motion`` (translation m, rotation rad, travelled m) of the lines-alone
    mapper, ``update_times`` {"lines alone": [s]} and ``extract_times`` [s] of WSAC, per scan
    of the timed pass (:func:`run_synthetic_tracking`)."""

    config: BenchConfig
    identity: dict
    motion: tuple
    update_times: dict
    extract_times: list
    world: str = PAPER_PATH


def run_synthetic_tracking(config: BenchConfig, progress: bool = True, mapper_params=None,
                           world=None, path_name: str = PAPER_PATH) -> SyntheticTracking:
    """The paper world's path (``world``: default :func:`fixtures.world.paper_world`) of
    ``config``'s scans, WSAC's lines (the main benchmark's seeds and sensor parameters), fed
    to a mapper given nothing (lines alone) and to one given the true sensor poses. The first
    pass is timed and runs what the service's scan path runs: per scan the extraction, then
    the lines-alone mapper; the trusted-pose mapper and the identity figures take a second,
    untimed pass over the same lines. The identity figures count the world's straight walls
    only; ``path_name`` names the path in the result (:data:`PAPER_PATH`, :data:`FURNISHED_PATH`)."""
    from fixtures.world import paper_world
    from mapping import extract_lines
    from mapping.mapper import LineMapper
    from service.benchmark.synthetic import simulate

    world = world if world is not None else paper_world()
    straight = set(world.wall_ids.tolist())
    scans = simulate(config, world)
    angles = config.angles()
    params = sensor_params("wsac", config.sigma)
    extract_lines(scans[0].ranges, angles, seed=config.seed, params=params)  # untimed: JIT, caches
    load_tracking_kernels()  # untimed: the compiled map and registration the service runs
    truth = [sensor_pose(scan.pose) for scan in scans]
    bar = progress_bar(2 * len(scans), "bench tracking" + ("" if path_name == PAPER_PATH else f", {path_name} path"),
                       progress)
    try:
        lines_of, extract_times, update_times, alone = _timed_pass(
            [(scan.ranges, angles, i * SCAN_PERIOD) for i, scan in enumerate(scans)], LineMapper(mapper_params),
            [{}] * len(scans), lambda i: {"seed": config.seed * 100_003 + i, "params": params}, bar)
        trusted = LineMapper(mapper_params)
        identity = {"trusted poses": IdentityTally(), "lines alone": IdentityTally()}
        for i, (scan, lines) in enumerate(zip(scans, lines_of, strict=True)):
            step = trusted.update(lines, scan.ranges, angles, stamp=i * SCAN_PERIOD, sequence=i, pose=truth[i])
            walls, counts = line_walls(lines, scan.wall_ids, scan.spurious)
            sighted = sighted_walls(scan.wall_ids, scan.spurious, scan.ranges, config.min_clean) & straight
            for name, track_ids in (("trusted poses", step.track_ids), ("lines alone", alone[i].track_ids)):
                identity[name].add(i, {w: t for w, t in wall_tracks(walls, counts, track_ids).items() if w in sighted})
            bar.update(1)
    finally:
        bar.close()
    return SyntheticTracking(config, identity, relative_pose_errors([s.pose.xytheta for s in alone], truth),
                             {"lines alone": update_times}, extract_times, path_name)


def furnished_tracking_config(scans: int = FURNISHED_TRACKING_SCANS, seed: int = 0, sigma: float = 0.03) -> BenchConfig:
    """The furnished path's run: the furnished condition's scans
    (:func:`service.benchmark.furnished.furnished_config`: no spurious readings, mixed pixels
    at depth edges), ``scans`` poses along :func:`fixtures.world.furnished_world`'s path."""
    from service.benchmark.furnished import furnished_config

    return furnished_config(scans, seed, sigma)


def run_furnished_tracking(config: BenchConfig, progress: bool = True, mapper_params=None) -> SyntheticTracking:
    """:func:`run_synthetic_tracking` on the furnished world (doorways, openings, tables,
    chairs, a person, a railing in front of the south wall, a curved wall, a pillar), its
    straight walls judged: information beside the paper path, which the issue's bars judge."""
    from fixtures.world import furnished_world

    return run_synthetic_tracking(config, progress, mapper_params, world=furnished_world(), path_name=FURNISHED_PATH)


def synthetic_bars(result: SyntheticTracking) -> list[tuple[str, str, bool | str | None]]:
    """(bar, measured, verdict) of the synthetic path: switches and keep rate per pose
    source, the lines-alone motion error, the update time. Empty on any path but the paper
    path (:data:`PAPER_PATH`): the issue's bars are on that one, the others are information."""
    if result.world != PAPER_PATH:
        return []
    out = []
    few = result.config.scans < MIN_SCANS_FOR_SWITCHES
    for name, tally in result.identity.items():
        s = tally.summary()
        ok = s["max_switches_per_1000"] <= BARS["switches_per_1000"] if s["walls"] else None
        out.append((f"<= {BARS['switches_per_1000']:g} identity switch per wall per 1000 scans ({name})",
                    f"worst {_fmt(s['max_switches_per_1000'], '{:.1f}')} ({s['switches']} switches in {tally.scans} scans)",
                    TOO_FEW if ok is False and few else ok))
        ok = s["min_keep_pct"] >= BARS["keep_pct"] if s["pairs"] else None
        out.append((f"a wall keeps its track in >= {BARS['keep_pct']:g} % of consecutive sightings ({name})",
                    f"worst wall {_fmt(s['min_keep_pct'], '{:.2f}')} %, pooled {_fmt(s['pooled_keep_pct'], '{:.2f}')} %",
                    ok))
    m = rpe_summary(*result.motion)
    ok = None if not m["pairs"] else m["trans_median_cm"] <= BARS["motion_median_cm"]
    out.append((f"motion error, lines alone, median <= {BARS['motion_median_cm']:g} cm per scan",
                f"{_fmt(m['trans_median_cm'], '{:.2f}')} cm (p90 {_fmt(m['trans_p90_cm'], '{:.2f}')})", ok))
    ok = None if not m["pairs"] else m["rot_median_deg"] <= BARS["motion_median_deg"]
    out.append((f"motion error, lines alone, median <= {BARS['motion_median_deg']:g} deg per scan",
                f"{_fmt(m['rot_median_deg'], '{:.3f}')} deg (p90 {_fmt(m['rot_p90_deg'], '{:.3f}')})", ok))
    out.append(_update_bar("lines alone", result.update_times["lines alone"]))
    return out


def _update_bar(what: str, seconds) -> tuple[str, str, bool | None]:
    """The speed bar of a timed pass's update times (s): the median per scan at most
    ``BARS["update_median_ms"]``; p90 and p99 beside it."""
    t = times_summary(seconds)
    return (f"mapper update (tracking + motion, {what}) median <= {BARS['update_median_ms']:g} ms per scan",
            f"{_fmt(t['median_ms'], '{:.3f}')} ms (p90 {_fmt(t['p90_ms'], '{:.3f}')}, p99 {_fmt(t['p99_ms'], '{:.3f}')})",
            t["median_ms"] <= BARS["update_median_ms"] if t["n"] else None)


# --------------------------------------------------------------------------- real logs

@dataclass
class PoseLog:
    """A real log's scans with poses: ``scans`` (:class:`mapping.carmen.CarmenScan`, those from
    the first ODOM record on), ``max_range`` m, ``skipped`` scans before the first ODOM
    record, ``total`` scans in the log, ``problem`` what was wrong with it ("" if sound)."""

    name: str
    scans: list
    max_range: float
    total: int
    skipped: int = 0
    problem: str = ""


@dataclass
class RealTracking:
    """One real log's tracking figures; ``reason`` says why it is not applicable ("" when it is).
    ``rpe`` {source: (translation m, rotation rad, travelled m)} for :data:`REAL_SOURCES`;
    ``map_tally`` / ``lines_tally`` the ray-cast tallies (:class:`ConsistencyTally`) of the final
    map and of the per-scan lines over every valid ray; ``map_on_lines_tally`` the final map's
    over the rays the scan's own lines explain (its ``valid`` counts those rays, so its f is the
    share of them the map meets: :func:`map_on_line_rays`); ``live_tally`` /
    ``live_on_lines_tally`` the same two of the *live* map (the trusted-pose mapper's map right
    after each scan was added, ray cast from that scan: what a subscriber sees then; its tracks
    within the laser's reach, :func:`live_map`); ``floor_tally`` / ``floor_on_lines_tally`` the
    same two of the previous scan's own lines placed at its corrected pose, from every scan
    but the first: no map, no fusion, the scan next in time, so what they miss is the data's
    own (the corrected poses' error between neighbouring scans, what one step of viewpoint
    hides or shows): a floor for any map built at those poses;
    ``update_times`` {"odom+lines": [s]} and ``extract_times`` [s], per scan of the timed pass
    (:func:`run_real_tracking`)."""

    name: str
    reason: str = ""
    scans: int = 0
    total: int = 0
    skipped: int = 0
    problem: str = ""
    rpe: dict = field(default_factory=dict)
    map_tally: ConsistencyTally = field(default_factory=ConsistencyTally)
    lines_tally: ConsistencyTally = field(default_factory=ConsistencyTally)
    map_on_lines_tally: ConsistencyTally = field(default_factory=ConsistencyTally)
    live_tally: ConsistencyTally = field(default_factory=ConsistencyTally)
    live_on_lines_tally: ConsistencyTally = field(default_factory=ConsistencyTally)
    floor_tally: ConsistencyTally = field(default_factory=ConsistencyTally)
    floor_on_lines_tally: ConsistencyTally = field(default_factory=ConsistencyTally)
    map_lines: int = 0
    update_times: dict = field(default_factory=dict)
    extract_times: list = field(default_factory=list)


def read_pose_log(path: Path, limit: int | None = None) -> tuple[PoseLog | None, str]:
    """(the log, "") of a CARMEN log with raw odometry and corrected poses, first ``limit``
    scans (consecutive: motion needs them; None = all), or (None, why it is not applicable).

    Raw odometry is the ODOM records (:attr:`mapping.carmen.CarmenScan.odometry`). The FLASER
    poses count as corrected only when the log has ODOM records they differ from: a log
    whose FLASER poses are all it has shows nothing that corrected them."""
    from mapping.carmen import CarmenStats, read_carmen
    from service.recordings import ReplayFormatError, detect_format

    try:
        fmt = detect_format(str(path))
    except ReplayFormatError:
        return None, "not a log"
    except OSError as exc:
        return None, f"unreadable: {exc}"
    if fmt != "carmen":
        return None, "a device capture: no poses"
    stats = CarmenStats()
    scans, problem = [], ""
    try:
        for scan in read_carmen(path, stats):
            scans.append(scan)
    except (EOFError, OSError, zlib.error) as exc:
        problem = f"ends early ({type(exc).__name__})"
    if not scans:
        return None, "no scans"
    if all(s.odometry is None for s in scans):
        return None, ("no ODOM records: no raw odometry to compare with, and its FLASER poses are then "
                      "all the poses it has, nothing shows they were corrected")
    first = next(i for i, s in enumerate(scans) if s.odometry is not None)
    kept = scans[first:]
    if all(np.allclose(s.pose, s.odometry, atol=1e-9) for s in kept):
        return None, "its FLASER poses are its ODOM records: not corrected"
    if limit is not None:
        kept = kept[:limit]
    top, _ = carmen_max_range(stats.rules)
    return PoseLog(path.name, kept, top, len(scans), first, problem), ""


def map_on_line_rays(map_dr: np.ndarray, line_dr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(dr, rays) of the map on the rays the scan's own lines explain: ``rays`` are those
    where the lines' ``line_dr`` is finite (a valid ray meeting one of the scan's segments),
    ``dr`` the map's ``map_dr`` (m) there, NaN elsewhere. Tallied with ``rays`` as the valid
    rays, the RMSE compares with the lines' over the same rays and f is the share of those
    rays the map meets (the lines' own f over them is 1): the map judged only where a line
    model explains the reading, with no clutter, people or open doors in front of a wall
    that neither the lines nor the map can explain."""
    rays = np.isfinite(line_dr)
    return np.where(rays, map_dr, np.nan), rays


def live_map(mapper, pose, max_range: float):
    """The map of ``mapper`` (:class:`mapping.mapper.LineMapper`) as published now (a
    :class:`mapping.lineset.LineSet`, world frame: the segments its ``map_lines()`` holds):
    its tracks with some extent within ``max_range`` metres of the sensor at ``pose`` (x m,
    y m, theta rad; no ray of the laser meets the others before its maximum range; inf:
    every track). Read with `mapping.linemap.LineMap.reference`, which copies the state and
    leaves it unshared, so the next update is not made to copy it."""
    near = {} if not math.isfinite(max_range) else {"near": (float(pose[0]), float(pose[1])), "radius": max_range}
    return mapper.map.reference(**near)


def run_real_tracking(logs: Sequence[PoseLog], progress: bool = True, mapper_params=None) -> list[RealTracking]:
    """Per log, two passes over its scans. The first is timed and runs what the service's
    scan path runs: per scan WSAC's lines, then the one mapper, with the raw odometry as prior
    (nothing else in between, so neither call finds its caches filled by other work). The
    second, untimed, feeds the same lines to a mapper with lines alone and to one given the
    corrected poses. Then the relative pose errors of the first two mappers and of the raw
    odometry against the corrected poses; the PLE tally of each scan's lines and of the
    trusted-pose mapper's final map placed at the scan's corrected pose, over every valid ray
    and over the rays the scan's lines explain (:func:`map_on_line_rays`); the same two of
    its live map (:func:`live_map`) right after each scan, from that scan."""
    from mapping import extract_lines
    from mapping.mapper import LineMapper

    out = []
    for log in logs:
        res = RealTracking(log.name, scans=len(log.scans), total=log.total, skipped=log.skipped, problem=log.problem)
        if not log.scans:
            res.reason = "no scans"
            out.append(res)
            continue
        with contextlib.suppress(Exception):  # untimed warm-up: JIT, caches
            extract_lines(log.scans[0].ranges, log.scans[0].angles, seed=0)
        load_tracking_kernels()  # untimed: the compiled map and registration the service runs
        truth = np.array([sensor_pose(s.pose) for s in log.scans])
        odometry = np.array([sensor_pose(s.odometry) for s in log.scans])
        bar = progress_bar(3 * len(log.scans), f"tracking {log.name}", progress)
        try:
            lines_of, res.extract_times, update_times, estimated = _timed_pass(
                [(s.ranges, s.angles, s.timestamp) for s in log.scans], LineMapper(mapper_params),
                [{"odometry": o} for o in odometry], lambda i: {"seed": i}, bar)
            res.update_times = {"odom+lines": update_times}
            mappers = {"lines": LineMapper(mapper_params), "log": LineMapper(mapper_params)}
            lines_alone = []
            explained = np.zeros((len(log.scans), 0), dtype=bool)  # the rays each scan's lines meet
            for i, (scan, lines) in enumerate(zip(log.scans, lines_of, strict=True)):
                dr, valid = ray_errors(scan.ranges, scan.angles, lines, log.max_range)
                res.lines_tally.add(dr, valid, lines)
                if explained.shape[1] != dr.size:
                    if i:
                        raise ValueError(f"{log.name}: scan {i} has {dr.size} rays, the first had {explained.shape[1]}")
                    explained = np.zeros((len(log.scans), dr.size), dtype=bool)
                explained[i] = np.isfinite(dr)
                step = mappers["lines"].update(lines, scan.ranges, scan.angles, stamp=scan.timestamp, sequence=i)
                lines_alone.append(step.pose.xytheta)
                mappers["log"].update(lines, scan.ranges, scan.angles, stamp=scan.timestamp, sequence=i, pose=truth[i])
                live = live_map(mappers["log"], truth[i], log.max_range)
                live_dr, live_valid = segments_ray_errors(scan.ranges, scan.angles, live.segments, truth[i],
                                                          log.max_range)
                res.live_tally.add_cast(live_dr, live_valid, len(live), len(live.segments))
                res.live_on_lines_tally.add_cast(*map_on_line_rays(live_dr, dr), len(live), len(live.segments))
                if i:
                    before = lines_in_world(lines_of[i - 1], truth[i - 1])
                    floor_dr, floor_valid = segments_ray_errors(scan.ranges, scan.angles, before, truth[i],
                                                                log.max_range)
                    res.floor_tally.add_cast(floor_dr, floor_valid, len(lines_of[i - 1]), len(before))
                    res.floor_on_lines_tally.add_cast(*map_on_line_rays(floor_dr, dr), len(lines_of[i - 1]),
                                                      len(before))
                bar.update(1)
            final = mappers["log"].map_lines()
            res.map_lines = len(final)
            final_segments = np.concatenate([m.segments for m in final]) if final else np.zeros((0, 2, 2))
            for i, scan in enumerate(log.scans):
                dr, valid = segments_ray_errors(scan.ranges, scan.angles, final_segments, truth[i], log.max_range)
                res.map_tally.add_cast(dr, valid, len(final), len(final_segments))
                res.map_on_lines_tally.add_cast(*map_on_line_rays(dr, np.where(explained[i], 0.0, np.nan)), len(final),
                                                len(final_segments))
                bar.update(1)
        finally:
            bar.close()
        res.rpe = {"odom+lines": relative_pose_errors([s.pose.xytheta for s in estimated], truth),
                   "lines": relative_pose_errors(lines_alone, truth),
                   "odometry": relative_pose_errors(odometry, truth)}
        out.append(res)
    return out


def _timed_pass(scans, mapper, given, extract_kw, bar) -> tuple[list, list, list, list]:
    """(lines, extraction times s, update times s, mapper steps), one each per scan: the pass
    the service's scan path makes, per scan ``(ranges, angles, stamp)`` of ``scans`` WSAC's
    ``extract_lines(ranges, angles, **extract_kw(i))``, then ``mapper.update`` given
    ``given[i]`` (``{"odometry": ...}``, ``{"pose": ...}`` or ``{}``), each call timed (wall
    clock) and nothing else done between them."""
    from mapping import extract_lines

    lines_of, extract_times, update_times, steps = [], [], [], []
    clock = time.perf_counter
    for i, (ranges, angles, stamp) in enumerate(scans):
        t0 = clock()
        lines = extract_lines(ranges, angles, **extract_kw(i))
        t1 = clock()
        step = mapper.update(lines, ranges, angles, stamp=stamp, sequence=i, **given[i])
        t2 = clock()
        extract_times.append(t1 - t0)
        update_times.append(t2 - t1)
        lines_of.append(lines)
        steps.append(step)
        bar.update(1)
    return lines_of, extract_times, update_times, steps


def real_bars(res: RealTracking) -> list[tuple[str, str, bool | str | None]]:
    """(bar, measured, verdict) of one real log: the odometry-prior RPE medians against raw
    odometry's, the final map's RMSE and f against the per-scan lines' (all rays, the lines'
    rays), then the same of the live map (:data:`LIVE_MAP`), each its own verdict, and the
    odometry-prior mapper's update time per scan (:func:`_update_bar`)."""
    if res.reason:
        return []
    o, raw = rpe_summary(*res.rpe["odom+lines"]), rpe_summary(*res.rpe["odometry"])
    out = []
    for key, unit, fmt in (("trans_median_cm", "cm", "{:.2f}"), ("rot_median_deg", "deg", "{:.3f}")):
        ratio = o[key] / raw[key] if raw[key] > 0 else math.nan
        what = "translation" if key.startswith("trans") else "rotation"
        out.append((f"{res.name}: RPE median with the odometry prior <= {BARS['rpe_ratio']:g} x raw odometry's ({what})",
                    f"{_fmt(o[key], fmt)} / {_fmt(raw[key], fmt)} {unit} = "
                    + (f"{ratio:.3f}x" if not math.isnan(ratio) else "no ratio (raw odometry's median is 0)"),
                    None if math.isnan(ratio) else ratio <= BARS["rpe_ratio"]))
    ln = res.lines_tally.summary()
    floor, floor_on = res.floor_tally.summary(), res.floor_on_lines_tally.summary()
    out += _map_bars(res.name, "map", res.map_tally, ln, floor)
    out += _on_lines_bars(res.name, "map", res.map_on_lines_tally, ln, floor_on)
    out += _map_bars(res.name, LIVE_MAP, res.live_tally, ln, floor)
    out += _on_lines_bars(res.name, LIVE_MAP, res.live_on_lines_tally, ln, floor_on)
    name, text, ok = _update_bar("odometry prior", res.update_times.get("odom+lines", ()))
    out.append((f"{res.name}: {name}", text, ok))
    return out


def _floor_text(floor: dict | None, ln: dict) -> str:
    """What the previous scan's lines at the corrected poses (the data's floor, ``floor``, a
    tally's summary) give against the lines' ``ln``: "" when not measured."""
    if not floor or not floor.get("scans") or not ln["rmse_mm"] > 0:
        return ""
    return (f" (the previous scan's own lines at these poses, no map: {_fmt(floor['rmse_mm'], '{:.1f}')} mm = "
            f"{_fmt(floor['rmse_mm'] / ln['rmse_mm'])}x)")


def _map_bars(log: str, what: str, tally: ConsistencyTally, ln: dict,
              floor: dict | None = None) -> list[tuple[str, str, bool | None]]:
    """The RMSE and f bars of the map ``tally`` over every valid ray against the lines' ``ln``;
    the RMSE's text also gives the data's floor (``floor``, :func:`_floor_text`)."""
    m = tally.summary()
    ratio = m["rmse_mm"] / ln["rmse_mm"] if ln["rmse_mm"] > 0 else math.nan
    out = [(f"{log}: {what} ray-cast RMSE <= {BARS['map_rmse_ratio']:g} x the per-scan lines'",
            f"{_fmt(m['rmse_mm'], '{:.1f}')} / {_fmt(ln['rmse_mm'], '{:.1f}')} mm = {_fmt(ratio)}x"
            + _floor_text(floor, ln),
            None if math.isnan(ratio) else ratio <= BARS["map_rmse_ratio"])]
    ratio = m["f"] / ln["f"] if ln["f"] > 0 else math.nan
    out.append((f"{log}: {what} f >= {BARS['map_f_ratio']:g} x the per-scan lines'",
                f"{_fmt(m['f'], '{:.3f}')} / {_fmt(ln['f'], '{:.3f}')} = {_fmt(ratio)}x",
                None if math.isnan(ratio) else ratio >= BARS["map_f_ratio"]))
    return out


def _on_lines_bars(log: str, what: str, tally: ConsistencyTally, ln: dict,
                   floor: dict | None = None) -> list[tuple[str, str, bool | None]]:
    """The RMSE and f bars of the map ``tally`` on the rays the scan's lines explain; the RMSE's
    text also gives the data's floor on those rays (``floor``, :func:`_floor_text`)."""
    s = tally.summary()
    ratio = s["rmse_mm"] / ln["rmse_mm"] if ln["rmse_mm"] > 0 else math.nan
    return [(f"{log}: {what} ray-cast RMSE on the rays the scan's lines explain <= {BARS['map_rmse_ratio']:g} x "
             "the lines' (same rays)",
             f"{_fmt(s['rmse_mm'], '{:.1f}')} / {_fmt(ln['rmse_mm'], '{:.1f}')} mm = {_fmt(ratio)}x"
             + _floor_text(floor, ln),
             None if math.isnan(ratio) else ratio <= BARS["map_rmse_ratio"]),
            (f"{log}: {what} f on the rays the scan's lines explain >= {BARS['map_f_ratio']:g} x the lines' "
             "(1 there)",
             f"{_fmt(s['f'], '{:.3f}')} of those rays", None if math.isnan(s["f"]) else s["f"] >= BARS["map_f_ratio"])]


def _fmt(v, fmt="{:.2f}") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v)
