"""The tracking section of ``scanlines bench``: its metrics on cases with known answers, small
runs of the synthetic path and of real logs, and the CLI."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.linemap import MapLine
from mapping.lineset import LineSet, compose
from service.benchmark.real_logs import ray_errors
from service.benchmark.report import format_tracking_real, format_tracking_synthetic
from service.benchmark.synthetic import TOO_FEW, BenchConfig
from service.benchmark.tracking import (
    FURNISHED_PATH,
    ConsistencyTally,
    IdentityTally,
    RealTracking,
    furnished_tracking_config,
    identity_stats,
    line_walls,
    lines_in_world,
    live_map,
    map_in_scan_frame,
    map_on_line_rays,
    read_pose_log,
    real_bars,
    relative_motions,
    relative_pose_errors,
    rpe_summary,
    run_furnished_tracking,
    run_real_tracking,
    run_synthetic_tracking,
    segments_ray_errors,
    sensor_pose,
    sighted_walls,
    synthetic_bars,
    times_summary,
    wall_tracks,
)
from service.cli import main
from tests._helpers import cli, line_of_beams, two_wall_scan

_line, _two_wall_scan = line_of_beams, two_wall_scan


# --------------------------------------------------------------------------- identity

def test_a_switch_is_counted_when_the_track_changes_between_consecutive_sightings():
    # Scans 0-1 keep track 5, 1->2 switches to 7, 2-3 keep, 3 and 5 are not consecutive, 5->6 switches.
    s = identity_stats([(0, 5), (1, 5), (2, 7), (3, 7), (5, 7), (6, 9)], scans=10)
    assert s == {"sightings": 6, "pairs": 4, "switches": 2, "switches_per_1000": 200.0,
                 "keep_pct": 50.0, "fragments": 3}
    steady = identity_stats([(i, 4) for i in range(20)], scans=20)
    assert steady["switches"] == 0 and steady["keep_pct"] == 100.0 and steady["fragments"] == 1
    alone = identity_stats([(0, 1), (2, 2)], scans=3)  # never seen twice in a row: no pair to judge
    assert alone["pairs"] == 0 and math.isnan(alone["keep_pct"]) and alone["fragments"] == 2


def test_a_lines_wall_is_the_majority_of_its_clean_readings_and_a_wall_takes_its_longest_line():
    ranges, angles, wall_ids = _two_wall_scan()
    spurious = np.zeros(100, dtype=bool)
    spurious[55:60] = True
    # Line 0 on wall 1, line 1 a fragment of wall 1 (10 readings), line 2 across the corner:
    # beams 50..64 are 10 of wall 1 (5 of them spurious) and 5 of wall 2.
    lines = [_line(ranges, angles, range(0, 40)), _line(ranges, angles, range(40, 50)),
             _line(ranges, angles, range(50, 65)), _line(ranges, angles, range(65, 100))]
    walls, counts = line_walls(lines, wall_ids)
    assert walls.tolist() == [1, 1, 1, 2] and counts.tolist() == [40, 10, 10, 35]
    walls, counts = line_walls(lines, wall_ids, spurious)
    assert walls.tolist() == [1, 1, 1, 2] and counts.tolist() == [40, 10, 5, 35]
    all_spurious = np.ones(100, dtype=bool)
    assert line_walls(lines[:1], wall_ids, all_spurious)[0].tolist() == [-1]
    assert wall_tracks(walls, counts, [11, 12, 13, 14]) == {1: 11, 2: 14}


def test_a_scan_sights_a_wall_only_with_enough_clean_readings_of_it():
    ranges, _, wall_ids = _two_wall_scan()  # 60 readings of wall 1, 40 of wall 2
    wall_ids = wall_ids.copy()
    wall_ids[:5] = 0  # beams that hit nothing straight
    spurious = np.zeros(100, dtype=bool)
    spurious[60:80] = True  # wall 2 keeps 20 clean readings
    ranges = ranges.copy()
    ranges[80:86] = np.nan  # ... and then 14
    assert sighted_walls(wall_ids, spurious, ranges, min_clean=15) == {1}
    assert sighted_walls(wall_ids, spurious, ranges, min_clean=14) == {1, 2}
    assert sighted_walls(wall_ids, np.ones(100, dtype=bool), ranges, min_clean=1) == set()


def test_identity_tally_summarises_switches_fragments_and_keep_per_wall():
    tally = IdentityTally()
    for i in range(10):
        tally.add(i, {1: 100, 2: 200 if i < 5 else 201})
    s = tally.summary()
    assert tally.scans == 10 and s["walls"] == 2 and s["pairs"] == 18 and s["switches"] == 1
    assert s["max_switches_per_1000"] == 100.0 and s["mean_switches_per_1000"] == 50.0
    assert s["min_keep_pct"] == pytest.approx(100 * 8 / 9) and s["pooled_keep_pct"] == pytest.approx(100 * 17 / 18)
    assert s["mean_fragments"] == 1.5 and s["max_fragments"] == 2


# --------------------------------------------------------------------------- motion

def _path(n=12):
    steps = np.column_stack([np.full(n - 1, 0.5), np.full(n - 1, 0.1), np.full(n - 1, 0.05)])
    poses = [np.array([1.0, -2.0, 0.3])]
    for step in steps:
        poses.append(compose(poses[-1], step))
    return np.array(poses), steps


def test_rpe_of_identical_poses_is_zero_and_of_a_rigidly_moved_copy_too():
    truth, steps = _path()
    assert np.allclose(relative_motions(truth), steps)
    for estimated in (truth, np.array([compose((5.0, 3.0, -2.0), p) for p in truth])):
        trans, rot, travelled = relative_pose_errors(estimated, truth)
        assert np.allclose(trans, 0.0, atol=1e-12) and np.allclose(rot, 0.0, atol=1e-12)
        assert np.allclose(travelled, math.hypot(0.5, 0.1))


def test_rpe_of_a_known_offset_per_step():
    truth, steps = _path()
    # Each estimated step is the true one followed by 3 cm sideways and 0.01 rad more.
    estimated = [truth[0]]
    for step in steps:
        estimated.append(compose(estimated[-1], compose(step, (0.0, 0.03, 0.01))))
    trans, rot, travelled = relative_pose_errors(np.array(estimated), truth)
    assert np.allclose(trans, 0.03) and np.allclose(rot, 0.01)
    s = rpe_summary(trans, rot, travelled)
    assert s["pairs"] == 11 and s["trans_median_cm"] == pytest.approx(3.0) and s["trans_p90_cm"] == pytest.approx(3.0)
    assert s["rot_median_deg"] == pytest.approx(math.degrees(0.01))
    assert s["trans_cm_per_m"] == pytest.approx(3.0 / math.hypot(0.5, 0.1))
    assert s["rot_deg_per_m"] == pytest.approx(math.degrees(0.01) / math.hypot(0.5, 0.1))
    assert math.isnan(rpe_summary([], [], [])["trans_median_cm"])


def test_times_summary_gives_the_tails_and_a_median_per_thousand_scans():
    # 2500 scans: the first thousand take 1 ms, the second 2 ms, the last 500 3 ms, one 50 ms outlier.
    seconds = np.r_[np.full(1000, 1e-3), np.full(1000, 2e-3), np.full(500, 3e-3)]
    seconds[10] = 50e-3
    t = times_summary(seconds)
    assert t["n"] == 2500 and t["median_ms"] == pytest.approx(2.0)
    assert t["p90_ms"] == pytest.approx(3.0) and t["p99_ms"] == pytest.approx(3.0)
    assert t["per_block_ms"] == pytest.approx([1.0, 2.0, 3.0])  # the last block is the 500 left
    empty = times_summary([])
    assert empty["n"] == 0 and empty["per_block_ms"] == [] and math.isnan(empty["p99_ms"])


def _record_scan_path(monkeypatch) -> list[str]:
    """The calls of WSAC's extraction ("extract") and of LineMapper.update ("update:" and what
    it was given: odometry, pose or nothing), in order."""
    import mapping
    from mapping.mapper import LineMapper

    calls: list[str] = []
    extract, update = mapping.extract_lines, LineMapper.update

    def extract_lines(*args, **kwargs):
        calls.append("extract")
        return extract(*args, **kwargs)

    def recorded_update(self, *args, **kwargs):
        calls.append("update:" + next((k for k in ("odometry", "pose") if k in kwargs), "nothing"))
        return update(self, *args, **kwargs)

    monkeypatch.setattr(mapping, "extract_lines", extract_lines)
    monkeypatch.setattr(LineMapper, "update", recorded_update)
    return calls


def test_the_timed_pass_runs_the_scan_path_alone_extraction_then_one_mapper(monkeypatch, shared_data):
    log, _ = read_pose_log(shared_data / "intel-lab.clf.gz", limit=5)
    calls = _record_scan_path(monkeypatch)
    (res,) = run_real_tracking([log], progress=False)
    timed = calls[1:11]  # after the untimed warm-up extraction
    assert timed == ["extract", "update:odometry"] * 5  # nothing else between the timed calls
    assert sorted(calls[11:]) == ["update:nothing"] * 5 + ["update:pose"] * 5  # the other two: no extraction again
    assert set(res.update_times) == {"odom+lines"} and len(res.update_times["odom+lines"]) == 5
    calls.clear()
    result = run_synthetic_tracking(BenchConfig(scans=4, seed=3), progress=False)
    assert calls[1:9] == ["extract", "update:nothing"] * 4 and calls[9:] == ["update:pose"] * 4
    assert set(result.update_times) == {"lines alone"}


def test_sensor_pose_looks_along_the_robots_heading():
    # A robot at (1, 2) heading +y: the scan frame's y axis (forward) is the world's +y.
    x, y, theta = sensor_pose((1.0, 2.0, math.pi / 2))
    assert (x, y) == pytest.approx((1.0, 2.0)) and theta == pytest.approx(0.0, abs=1e-12)


# --------------------------------------------------------------------------- map consistency

def test_the_maps_figures_equal_the_lines_when_the_map_is_those_lines():
    ranges, angles, _ = _two_wall_scan()
    ranges = ranges + np.random.default_rng(1).normal(0, 0.01, 100)
    lines = [_line(ranges, angles, range(0, 60)), _line(ranges, angles, range(60, 100))]
    ranges[[20, 70]] = 1.0  # two readings in front of the walls, after the fit
    pose = np.array([4.0, -1.5, 2.2])
    world = LineSet.from_lines(lines).transformed(pose)
    the_map = [MapLine(k, float(world.r[k]), float(world.alpha[k]), world.covariance[k],
                       world.segments[world.segment_line == k], 1, 0.0) for k in range(len(lines))]
    placed = map_in_scan_frame(the_map, pose)
    expected, got = ConsistencyTally(), ConsistencyTally()
    expected.add(*ray_errors(ranges, angles, lines, 30.0), lines)
    got.add(*ray_errors(ranges, angles, placed, 30.0), placed)
    e, g = expected.summary(), got.summary()
    assert e["f"] > 0.9 and e["rmse_mm"] > 100.0  # the two readings in front count ...
    assert e["far_per_scan"] == 2 and 5.0 < e["rmse_near_mm"] < 20.0  # ... and only they are gross
    for key in ("rmse_mm", "f", "far_per_scan", "rmse_near_mm", "segments_per_scan"):
        assert g[key] == pytest.approx(e[key], rel=1e-9)
    # The same map placed at a pose 20 cm off is no longer consistent.
    shifted = ConsistencyTally()
    off = map_in_scan_frame(the_map, compose(pose, (0.2, 0.0, 0.0)))
    shifted.add(*ray_errors(ranges, angles, off, 30.0), off)
    assert shifted.summary()["rmse_mm"] > 2 * e["rmse_mm"]


def test_the_live_map_is_the_published_map_within_reach():
    from mapping.mapper import LineMapper

    ranges, angles, _ = _two_wall_scan()
    lines = [_line(ranges, angles, range(0, 60)), _line(ranges, angles, range(60, 100))]
    pose = np.array([4.0, -1.5, 2.2])
    mapper = LineMapper()
    mapper.update(lines, ranges, angles, stamp=0.0, sequence=0, pose=pose)
    assert len(live_map(mapper, pose, 30.0)) == 0  # a wall seen once is not confirmed yet: not published
    mapper.update(lines, ranges, angles, stamp=0.1, sequence=1, pose=pose)
    live = live_map(mapper, pose, 30.0)
    assert not mapper.map._shared  # read without making the next (timed) update copy the state
    published = mapper.map_lines()
    np.testing.assert_array_equal(live.segments, np.concatenate([m.segments for m in published]))
    dr, valid = segments_ray_errors(ranges, angles, live.segments, pose, 30.0)
    assert np.isfinite(dr).mean() > 0.9 and np.nanmax(np.abs(dr)) < 0.01
    assert len(live_map(mapper, pose, math.inf)) == 2
    assert len(live_map(mapper, pose, 1.5)) == 0  # both walls are 2 m and more from the sensor
    assert len(live_map(mapper, compose(pose, (-2.5, 0.0, 0.0)), 1.5)) == 1  # beside wall 2 (x = -3)


def test_segments_ray_errors_equal_the_full_cast():
    # Segments all around the sensor, behind it, across the scan's edges and through the
    # bearing +-pi: leaving out those no beam can meet changes no ray's dr.
    rng = np.random.default_rng(3)
    angles = np.linspace(-0.2, math.pi + 0.2, 181)
    ranges = rng.uniform(0.5, 12.0, 181)
    ranges[::17] = np.nan
    centres = rng.uniform(-10, 10, (400, 2))
    heading = rng.uniform(-math.pi, math.pi, 400)
    half = rng.uniform(0.05, 4.0, 400)[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    world = np.stack([centres - half, centres + half], axis=1)
    pose = np.array([1.0, -2.0, 0.7])
    the_map = [MapLine(k, 0.0, 0.0, np.eye(2), world[k:k + 1], 1, 0.0) for k in range(len(world))]
    want, want_valid = ray_errors(ranges, angles, map_in_scan_frame(the_map, pose), 11.0)
    got, got_valid = segments_ray_errors(ranges, angles, world, pose, 11.0)
    np.testing.assert_array_equal(got_valid, want_valid)
    np.testing.assert_array_equal(got, want)
    assert np.isfinite(got).sum() > 100
    from service.benchmark.tracking import _facing

    c, s = math.cos(pose[2]), math.sin(pose[2])
    facing = _facing((world - pose[:2]) @ np.array([[c, -s], [s, c]]), angles)
    assert 0.2 < facing.mean() < 0.9  # some segments were left out, not all
    tally = ConsistencyTally()
    tally.add_cast(got, got_valid, 7, 9)
    assert (tally.lines, tally.segments, tally.scans) == (7, 9, 1)


def test_a_scans_lines_in_the_world_cast_from_its_pose_are_its_own_cast():
    ranges, angles, _ = _two_wall_scan()
    ranges = ranges + np.random.default_rng(2).normal(0, 0.01, 100)
    lines = [_line(ranges, angles, range(0, 60)), _line(ranges, angles, range(60, 100))]
    pose = np.array([-3.0, 2.5, -2.0])
    world = lines_in_world(lines, pose)
    assert world.shape == (2, 2, 2)
    want, want_valid = ray_errors(ranges, angles, lines, 30.0)
    got, got_valid = segments_ray_errors(ranges, angles, world, pose, 30.0)
    np.testing.assert_array_equal(got_valid, want_valid)
    np.testing.assert_allclose(got, want, atol=1e-9)
    # The floor's cast: a neighbour scan's lines placed 20 cm off in the scan frame.
    off, _ = segments_ray_errors(ranges, angles, lines_in_world(lines, compose(pose, (0.0, 0.2, 0.0))), pose, 30.0)
    assert np.nanmax(np.abs(off - want)) > 0.1
    assert lines_in_world([], pose).shape == (0, 2, 2)


def test_the_map_on_the_lines_rays_leaves_out_clutter_no_line_explains():
    # A person (beams 20..29) 1 m in front of wall 1; the lines skip those beams, the map does not.
    ranges, angles, _ = _two_wall_scan()
    measured = ranges.copy()
    measured[20:30] -= 1.0
    lines = [_line(ranges, angles, range(0, 20)), _line(ranges, angles, range(30, 60)),
             _line(ranges, angles, range(60, 100))]
    wall = [_line(ranges, angles, range(0, 60)), _line(ranges, angles, range(60, 100))]
    line_dr, valid = ray_errors(measured, angles, lines, 30.0)
    map_dr, _ = ray_errors(measured, angles, wall, 30.0)
    full, on_lines = ConsistencyTally(), ConsistencyTally()
    full.add(map_dr, valid, wall)
    on_lines.add(*map_on_line_rays(map_dr, line_dr), wall)
    assert full.summary()["far_per_scan"] >= 9 and full.summary()["rmse_mm"] > 300.0
    assert on_lines.valid == int(np.isfinite(line_dr).sum()) and on_lines.far == 0
    assert on_lines.summary()["rmse_mm"] < 20.0 and on_lines.summary()["f"] == pytest.approx(1.0)
    # A map missing wall 2 meets only the share of the lines' rays that fall on wall 1.
    half, _ = ray_errors(measured, angles, wall[:1], 30.0)
    missing = ConsistencyTally()
    missing.add(*map_on_line_rays(half, line_dr), wall[:1])
    assert missing.summary()["f"] == pytest.approx(np.isfinite(line_dr[:60]).sum() / np.isfinite(line_dr).sum())


def test_real_bars_judge_the_odometry_prior_against_raw_odometry_and_the_map_against_the_lines():
    ranges, angles, _ = _two_wall_scan()
    lines = [_line(ranges, angles, range(0, 60)), _line(ranges, angles, range(60, 100))]
    lines_tally, empty_map = ConsistencyTally(), ConsistencyTally()
    lines_tally.add(*ray_errors(ranges + 0.01, angles, lines, 30.0), lines)
    empty_map.add(*ray_errors(ranges, angles, [], 30.0), [])
    travelled = np.ones(5)
    raw = (np.full(5, 0.04), np.full(5, 0.02), travelled)
    half = (np.full(5, 0.02), np.full(5, 0.004), travelled)  # translation 0.5x (passes), rotation 0.2x
    on_lines = ConsistencyTally()
    on_lines.add(*map_on_line_rays(*(ray_errors(ranges + 0.01, angles, lines, 30.0)[0],) * 2), lines)
    res = RealTracking("log", rpe={"odom+lines": half, "lines": raw, "odometry": raw},
                       map_tally=lines_tally, lines_tally=lines_tally, map_on_lines_tally=on_lines,
                       live_tally=lines_tally, live_on_lines_tally=on_lines,
                       update_times={"odom+lines": [0.2e-3] * 3 + [0.5e-3] * 2})  # median 0.2 ms: passes
    assert [ok for _, _, ok in real_bars(res)] == [True] * 11
    assert not any("previous scan" in text for _, text, _ in real_bars(res))  # no floor measured: none said
    res.floor_tally = res.floor_on_lines_tally = on_lines
    texts = [text for _, text, _ in real_bars(res)]
    assert sum("the previous scan's own lines at these poses, no map: " in t for t in texts) == 4  # the RMSE bars
    assert [ok for _, _, ok in real_bars(res)] == [True] * 11  # information: no verdict changes
    res.rpe["odom+lines"] = (np.full(5, 0.021), np.full(5, 0.004), travelled)  # 0.525x: above the bar
    res.map_tally = res.map_on_lines_tally = empty_map  # a final map no ray meets: f 0, no RMSE
    res.update_times = {"odom+lines": [0.2e-3] * 2 + [0.5e-3] * 3}  # median 0.5 ms: above the bar
    verdicts = [ok for _, _, ok in real_bars(res)]
    assert verdicts == [False, True, None, False, None, False] + [True] * 4 + [False]  # the live map keeps its own
    assert real_bars(res)[-1][1] == "0.500 ms (p90 0.500, p99 0.500)"
    res.live_tally = res.live_on_lines_tally = empty_map
    res.update_times = {}
    names = [name for name, _, _ in real_bars(res)]
    assert [ok for _, _, ok in real_bars(res)][6:] == [None, False, None, False, None]  # no times: no verdict
    assert all("live map (right after each scan)" in n for n in names[6:10])
    assert not any("live" in n for n in names[:6])
    assert real_bars(RealTracking("x", reason="a device capture: no poses")) == []


# --------------------------------------------------------------------------- runs

def test_synthetic_run_measures_every_scan_and_the_true_path():
    result = run_synthetic_tracking(BenchConfig(scans=24, seed=3), progress=False)
    assert set(result.identity) == {"trusted poses", "lines alone"}
    assert all(t.scans == 24 for t in result.identity.values())
    assert set(result.identity["trusted poses"].sightings) <= set(range(1, 13))  # the paper world's walls
    trans, rot, travelled = result.motion
    assert trans.shape == rot.shape == (23,)
    from fixtures.world import paper_world, poses_along_path

    path = poses_along_path(paper_world(), 24)
    assert np.allclose(travelled, np.hypot(*np.diff(path[:, :2], axis=0).T))
    assert len(result.extract_times) == 24 and all(len(t) == 24 for t in result.update_times.values())
    from mapping.registration import compiled_loaded
    from service.benchmark.synthetic import simulate

    assert compiled_loaded()  # timed as the service runs it, not the numpy fallback
    scans = simulate(BenchConfig(scans=24, seed=3))
    sighted = [sighted_walls(s.wall_ids, s.spurious, s.ranges, BenchConfig().min_clean) for s in scans]
    for tally in result.identity.values():
        for wall, seen in tally.sightings.items():
            assert all(wall in sighted[i] for i, _ in seen)
        assert tally.sightings
    bars = synthetic_bars(result)
    assert len(bars) == 7
    switch_verdicts = [ok for name, _, ok in bars if "switch" in name]
    assert all(ok in (True, TOO_FEW) for ok in switch_verdicts)  # 24 scans: never a FAIL on switches
    text = format_tracking_synthetic(result)
    assert "## Tracking: synthetic path, 24 scans" in text and "| trusted poses | " in text
    assert "Small sample: 24 scans" in text and "| LineMapper.update, lines alone |" in text
    assert "| time per scan, one pass | median (ms) | p90 (ms) | p99 (ms) | median per 1000 scans (ms) |" in text


def test_the_furnished_run_judges_its_straight_walls_only_and_no_bar():
    config = furnished_tracking_config(scans=8)
    assert config.mixed > 0 and config.spurious == 0  # the furnished condition's scans
    result = run_furnished_tracking(config, progress=False)
    assert result.world == FURNISHED_PATH and all(t.scans == 8 for t in result.identity.values())
    from fixtures.world import furnished_world
    from service.benchmark.synthetic import simulate

    straight = set(furnished_world().wall_ids.tolist())
    sighted = [sighted_walls(s.wall_ids, s.spurious, s.ranges, config.min_clean)
               for s in simulate(config, furnished_world())]
    assert any(w not in straight for seen in sighted for w in seen)  # the curved wall and the pillar are sighted
    for tally in result.identity.values():
        assert tally.sightings and set(tally.sightings) <= straight
        for wall, seen in tally.sightings.items():
            assert all(wall in sighted[i] for i, _ in seen)
    assert result.motion[0].shape == (7,) and all(len(t) == 8 for t in result.update_times.values())
    assert synthetic_bars(result) == []  # information: the bars are on the paper path
    text = format_tracking_synthetic(result)
    assert text.startswith("## Tracking: furnished path, 8 scans (information: no bar)")
    assert "| trusted poses | " in text and "| LineMapper.update, lines alone |" in text
    assert "| tracking bar |" not in text and "Small sample" not in text


def test_the_plot_draws_the_furnished_path_in_its_own_row(tmp_path):
    from service.benchmark.plots import plot_tracking

    furnished = run_furnished_tracking(furnished_tracking_config(scans=4), progress=False)
    data = plot_tracking(None, (), tmp_path / "t.png", furnished=furnished).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_read_pose_log_says_why_a_log_is_not_applicable(tmp_path, shared_data):
    log, why = read_pose_log(shared_data / "laserazos-sm3.clf.gz")
    assert log is None and why.startswith("no ODOM records")
    log, why = read_pose_log(shared_data / "lms200-real-38400.bin")
    assert log is None and why == "a device capture: no poses"
    ranges = " ".join(["2.5"] * 180)
    text = "".join(f"ODOM {i * 0.1} 0.0 0.0 0 0 0 {i} host {i}\n"
                   f"FLASER 180 {ranges} {i * 0.1} 0.0 0.0 {i * 0.1} 0.0 0.0 {i} host {i}\n" for i in range(3))
    (tmp_path / "uncorrected.clf").write_text(text)
    log, why = read_pose_log(tmp_path / "uncorrected.clf")
    assert log is None and why == "its FLASER poses are its ODOM records: not corrected"
    (tmp_path / "notes.txt").write_text("no log\n")
    assert read_pose_log(tmp_path / "notes.txt") == (None, "not a log")


def test_real_run_on_a_few_scans_of_a_log(shared_data):
    log, why = read_pose_log(shared_data / "intel-lab.clf.gz", limit=4)
    assert why == "" and len(log.scans) == 4 and log.total == 910
    (res,) = run_real_tracking([log], progress=False)
    from mapping.registration import compiled_loaded

    assert compiled_loaded()  # timed on the compiled registration the service warms up, not numpy's
    truth = np.array([sensor_pose(s.pose) for s in log.scans])
    odometry = np.array([sensor_pose(s.odometry) for s in log.scans])
    for got, want in zip(res.rpe["odometry"], relative_pose_errors(odometry, truth), strict=True):
        assert np.allclose(got, want)
    assert rpe_summary(*res.rpe["odometry"])["trans_median_cm"] > 1.0  # raw odometry is not the corrected path
    assert all(res.rpe[s][0].shape == (3,) for s in ("odom+lines", "lines", "odometry"))
    assert res.map_tally.scans == res.lines_tally.scans == 4
    assert res.lines_tally.summary()["f"] > 0.5
    bars = real_bars(res)
    assert [name.split(": ", 1)[0] for name, _, _ in bars] == ["intel-lab.clf.gz"] * 11
    speed = bars[-1]
    assert speed[0] == "intel-lab.clf.gz: mapper update (tracking + motion, odometry prior) median <= 0.3 ms per scan"
    t = times_summary(res.update_times["odom+lines"])
    assert speed[1].startswith(f"{t['median_ms']:.3f} ms (p90 ") and speed[2] == (t["median_ms"] <= 0.3)
    assert len(res.extract_times) == 4 and len(t["per_block_ms"]) == 1
    on = res.map_on_lines_tally.summary()
    assert res.map_on_lines_tally.valid == res.lines_tally.hits  # judged on exactly the lines' rays
    assert res.map_on_lines_tally.hits <= res.map_tally.hits and 0.0 < on["f"] <= 1.0
    assert res.live_tally.scans == res.live_on_lines_tally.scans == 4
    assert res.live_on_lines_tally.valid == res.lines_tally.hits
    assert res.live_on_lines_tally.hits <= res.live_tally.hits
    assert res.live_tally.hits < res.map_tally.hits  # the first scan's live map is empty (nothing confirmed)
    assert res.floor_tally.scans == res.floor_on_lines_tally.scans == 3  # every scan but the first
    assert 0 < res.floor_on_lines_tally.valid <= res.lines_tally.hits
    assert res.floor_tally.summary()["rmse_mm"] > res.lines_tally.summary()["rmse_mm"]  # a neighbour is not the scan
    text = format_tracking_real([res], ["x.bin (a device capture: no poses)"])
    assert "| intel-lab.clf.gz | odom+lines | 3 |" in text and "| intel-lab.clf.gz | odometry | 3 |" in text
    assert "| intel-lab.clf.gz | map (final, corrected poses), all rays | 4 |" in text
    assert "| intel-lab.clf.gz | map (final, corrected poses), the lines' rays | 4 |" in text
    assert "| intel-lab.clf.gz | map (live: right after each scan), all rays | 4 |" in text
    assert "| intel-lab.clf.gz | map (live: right after each scan), the lines' rays | 4 |" in text
    assert "| intel-lab.clf.gz | the previous scan's lines (no map: the data's floor), all rays | 3 |" in text
    assert "| intel-lab.clf.gz | the previous scan's lines (no map: the data's floor), the lines' rays | 3 |" in text
    assert "the previous scan's own lines at these poses, no map: " in bars[2][1]  # beside the map's RMSE
    assert "Not applicable: x.bin (a device capture: no poses)." in text
    assert "| time per scan, one pass (intel-lab.clf.gz) | median (ms) |" in text
    assert "| LineMapper.update, odom+lines | " in text and "| LineMapper.update, lines |" not in text


# --------------------------------------------------------------------------- CLI

@pytest.mark.timeout(120)
def test_cli_prints_the_tracking_tables_and_writes_the_png(tmp_path, capsys, shared_data):
    out = tmp_path / "o"
    assert main(["bench", "--scans", "12", "--no-conditions", "--no-furnished", "--methods", "wsac",
                 "--out", str(out), "--no-progress", "--real-data", str(shared_data), "--real-scans", "3"]) == 0
    text = capsys.readouterr().out
    md = (out / "tracking.md").read_text()
    synthetic, real = md.split("\n\n## Tracking: real logs")  # printed apart: the real logs' PLE between
    assert synthetic in text and real.strip() in text
    assert "## Tracking: synthetic path, 12 scans" in md and "## Tracking: real logs" in md
    assert "| tracking bar | measured | |" in md
    for log in ("intel-lab.clf.gz", "fr079.clf.gz"):
        assert f"| {log} | odom+lines | 2 |" in md and f"{log}: 3 of " in md
        assert f"| {log} | map (final, corrected poses), the lines' rays | 3 |" in md
        assert f"{log}: map f on the rays the scan's lines explain >= 0.9" in md  # beside the full one's bars
        assert f"{log}: map f >= 0.9 x the per-scan lines'" in md
    assert "laserazos-sm3.clf.gz (no ODOM records" in md
    assert "furnished path" not in md  # --no-furnished skips it
    data = (out / "tracking.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


@pytest.mark.timeout(120)
def test_cli_adds_the_furnished_path_to_the_tracking_section(tmp_path, capsys):
    assert main(["bench", "--scans", "4", "--no-conditions", "--methods", "wsac", "--out", str(tmp_path),
                 "--no-progress"]) == 0
    text = capsys.readouterr().out
    md = (tmp_path / "tracking.md").read_text()
    paper, furnished = md.split("\n\n## Tracking: furnished path, 4 scans (information: no bar)")
    assert paper.startswith("## Tracking: synthetic path, 4 scans") and "| tracking bar |" in paper
    assert "| trusted poses | " in furnished and "| tracking bar |" not in furnished
    assert "## Tracking: furnished path, 4 scans" in text


def test_cli_no_tracking_writes_no_tracking_section(tmp_path, capsys):
    assert main(["bench", "--scans", "3", "--no-conditions", "--no-furnished", "--methods", "wsac",
                 "--out", str(tmp_path), "--no-progress", "--no-tracking"]) == 0
    assert "## Tracking" not in capsys.readouterr().out and not (tmp_path / "tracking.md").exists()


@pytest.mark.parametrize("option", ["--tracking-scans", "--tracking-real-scans"])
def test_cli_bad_tracking_options_exit_2(tmp_path, option):
    proc = cli("bench", "--scans", "2", "--no-conditions", "--no-progress", "--out", str(tmp_path),
               option, "0", timeout=120)
    assert proc.returncode == 2
    assert f"{option} must be a whole number >= 1, got '0'" in proc.stderr and "Traceback" not in proc.stderr
