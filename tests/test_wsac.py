"""WSAC on hand-built scans with known answers, and a small run of the paper's benchmark."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fixtures.world import (
    NoiseModel,
    Wall,
    World,
    paper_world,
    poses_along_path,
    raycast,
    simulate_scan,
)
from mapping import WSACParams, extract_lines
from mapping.fit import cramer_rao_bound

ANGLES = np.deg2rad(np.arange(361) * 0.5)
pytestmark = pytest.mark.timeout(180)  # the first WSAC call may compile the numba kernel (~20 s)


def scan_of(walls, sigma=0.01, spurious=0.0, seed=0, pose=(0.0, 0.0, math.pi / 2)):
    """A scan from the origin (heading north: scan frame = world frame) of the given walls."""
    world = World(walls=tuple(Wall(i + 1, p0, p1) for i, (p0, p1) in enumerate(walls)), path=np.zeros((2, 2)))
    sim = simulate_scan(world, pose, ANGLES, NoiseModel(sigma=sigma, spurious_fraction=spurious, max_range=32.0),
                        np.random.default_rng(seed))
    return world, sim


def matching(lines, r, alpha, dr=0.05, dalpha=0.03):
    return [ln for ln in lines if abs(ln.r - r) < dr and abs(math.remainder(ln.alpha - alpha, 2 * math.pi)) < dalpha]


def test_single_wall():
    _, sim = scan_of([((-10.0, 3.0), (10.0, 3.0))])
    lines = extract_lines(sim.ranges, ANGLES, seed=1, params=WSACParams(sigma=0.01))
    assert len(lines) == 1
    line = lines[0]
    assert line.r == pytest.approx(3.0, abs=0.005)
    assert line.alpha == pytest.approx(math.pi / 2, abs=0.003)
    assert line.n_points >= 0.97 * np.isfinite(sim.ranges).sum()
    assert np.all(np.diff(line.indices) > 0)
    assert len(line.segments) == 1
    assert line.covariance.shape == (2, 2) and np.all(np.linalg.eigvalsh(line.covariance) > 0)
    # The end points are the projections of the extreme readings onto the line.
    assert line.start[1] == pytest.approx(3.0, abs=0.01) and line.end[1] == pytest.approx(3.0, abs=0.01)
    assert line.start[0] > 5 and line.end[0] < -5  # scan order runs right to left


def test_corner():
    # A room corner: a wall on the right (x = 2) meets a wall ahead (y = 3).
    _, sim = scan_of([((2.0, -5.0), (2.0, 3.0)), ((-8.0, 3.0), (2.0, 3.0))])
    lines = extract_lines(sim.ranges, ANGLES, seed=2, params=WSACParams(sigma=0.01))
    assert len(lines) == 2
    right = matching(lines, 2.0, 0.0)
    ahead = matching(lines, 3.0, math.pi / 2)
    assert len(right) == 1 and len(ahead) == 1
    assert right[0].indices[-1] < ahead[0].indices[0]  # in scan order: right wall first


def test_door_gap_gives_one_line_with_two_segments():
    # A wall at y = 3 with a 1.2 m door in it; through the door the beams hit a wall at y = 8.
    _, sim = scan_of([((-10.0, 3.0), (-0.6, 3.0)), ((0.6, 3.0), (10.0, 3.0)), ((-3.0, 8.0), (3.0, 8.0))])
    lines = extract_lines(sim.ranges, ANGLES, seed=3, params=WSACParams(sigma=0.01))
    near = matching(lines, 3.0, math.pi / 2)
    assert len(near) == 1, lines
    assert len(near[0].segments) == 2
    left, right = near[0].segments
    assert right.indices[0] - left.indices[-1] > 10  # the beams through the door are between
    assert abs(left.end[0] - right.start[0]) == pytest.approx(1.2, abs=0.1)
    assert len(matching(lines, 8.0, math.pi / 2)) == 1  # the wall seen through the door


def test_wall_with_heavy_outliers():
    _, sim = scan_of([((-10.0, 3.0), (10.0, 3.0))], sigma=0.03, spurious=0.4, seed=4)
    lines = extract_lines(sim.ranges, ANGLES, seed=4)
    wall = matching(lines, 3.0, math.pi / 2, dr=0.03, dalpha=0.01)
    assert len(wall) == 1
    on_wall = np.flatnonzero((sim.wall_ids == 1) & ~sim.spurious)
    assert np.isin(on_wall, wall[0].indices).mean() > 0.95
    # Spurious readings on the line are only those that landed within its band by chance.
    assert np.isin(wall[0].indices, np.flatnonzero(sim.spurious)).mean() < 0.05
    assert len(lines) - len(wall) <= 1


def test_all_nan_and_few_points():
    assert extract_lines(np.full(361, np.nan), ANGLES) == []
    ranges = np.full(361, np.nan)
    ranges[100:105] = 2.0
    assert extract_lines(ranges, ANGLES, seed=0) == []
    assert extract_lines(np.array([1.0, 1.0, 1.0]), np.array([0.0, 0.01, 0.02]), seed=0) == []


def test_determinism_under_a_seed():
    world = paper_world()
    pose = poses_along_path(world, 20)[7]
    sim = simulate_scan(world, pose, ANGLES, NoiseModel(), np.random.default_rng(9))
    a = extract_lines(sim.ranges, ANGLES, seed=42)
    b = extract_lines(sim.ranges, ANGLES, seed=42)
    c = extract_lines(sim.ranges, ANGLES, seed=np.random.default_rng(42))
    assert len(a) == len(b) == len(c) > 0
    for la, lb, lc in zip(a, b, c, strict=True):
        assert (la.r, la.alpha) == (lb.r, lb.alpha) == (lc.r, lc.alpha)
        assert np.array_equal(la.indices, lb.indices)


@pytest.mark.parametrize(
    ("change", "message"),
    [({"c_l": 2}, "c_l"), ({"k": 0}, "k"), ({"sigma": 0.0}, "sigma"), ({"m": 0}, "m"), ({"min_points": 1}, "min_points"),
     ({"gate_sigma": -1.0}, "gate_sigma"), ({"c_l": 12.0}, "c_l"), ({"free_space_sigmas": 0.0}, "free_space_sigmas")],
)
def test_params_validation(change, message):
    with pytest.raises(ValueError, match=f"WSACParams.{message}"):
        WSACParams(**change)


def test_params_document_t():
    assert WSACParams(sigma=0.01, t_sigma=3.0).t == pytest.approx(0.03)


def test_small_benchmark_run():
    """50 scans of the paper's experiment: the bars, loosened to stay stable on few scans."""
    world = paper_world()
    poses = poses_along_path(world, 50)
    rng = np.random.default_rng(2024)
    noise = NoiseModel()
    detected = needed = false_lines = 0
    dr_ratio, clean_on = [], []
    for i, pose in enumerate(poses):
        sim = simulate_scan(world, pose, ANGLES, noise, rng)
        lines = extract_lines(sim.ranges, ANGLES, seed=i)
        claimed = np.zeros(len(lines), bool)
        for wall in world.walls:
            clean = np.flatnonzero((sim.wall_ids == wall.id) & ~sim.spurious)
            r0, a0 = wall.in_scan_frame(pose)
            owners = [j for j, ln in enumerate(lines) if np.isin(ln.indices, clean).mean() > 0.5]
            best = [j for j in owners if abs(lines[j].r - r0) < 0.3]
            claimed[best] = True
            if clean.size < 15:
                continue
            needed += 1
            if not best:
                continue
            j = max(best, key=lambda j: np.isin(lines[j].indices, clean).sum())
            detected += 1
            crb = cramer_rao_bound(sim.true_ranges[clean] * np.cos(ANGLES[clean]),
                                   sim.true_ranges[clean] * np.sin(ANGLES[clean]), noise.sigma)
            dr_ratio.append(abs(lines[j].r - r0) / math.sqrt(crb[0, 0]))
            clean_on.append(np.isin(clean, lines[j].indices).mean())
        false_lines += int((~claimed).sum())
    print(f"detected {detected}/{needed}, mean |dr|/CRB {np.mean(dr_ratio):.3f}, "
          f"clean {np.mean(clean_on):.4f}, false/scan {false_lines / len(poses):.3f}")
    assert detected >= 0.98 * needed
    assert np.mean(dr_ratio) < 1.15  # an efficient fit gives ~0.8; measured ~0.85
    assert np.mean(clean_on) > 0.97  # measured ~0.99
    assert false_lines / len(poses) < 0.06


def test_raycast_sanity_for_the_scans_above():
    world = World(walls=(Wall(1, (-10.0, 3.0), (10.0, 3.0)),), path=np.zeros((2, 2)))
    r, _ = raycast(world, (0.0, 0.0, math.pi / 2), np.array([math.pi / 2]))
    assert r[0] == pytest.approx(3.0)


def test_adaptive_breakpoints():
    from mapping.breakpoints import (
        BreakpointParams,
        adaptive_breakpoints,
        keep_long_runs,
        split_runs,
    )

    angles = np.deg2rad(np.arange(0, 30, 0.5))
    ranges = np.full(angles.size, 2.0)  # an arc: one surface
    ranges[20:30] = 4.0  # a jump of 2 m: a breakpoint each side
    ranges[40] = np.nan  # no return: a run of its own
    mask = adaptive_breakpoints(ranges, angles, BreakpointParams(sigma_r=0.01))
    assert np.flatnonzero(mask).tolist() == [0, 20, 30, 40, 41]
    runs = split_runs(np.arange(angles.size), ranges, angles, BreakpointParams(sigma_r=0.01))
    assert [r.size for r in runs] == [20, 10, 10, 1, 19]
    kept = keep_long_runs(np.arange(angles.size), ranges, angles, 15, BreakpointParams(sigma_r=0.01))
    assert kept.tolist() == list(range(20)) + list(range(41, 60))
    # Readings far apart in angle (beyond lambda) are always split; a few missing ones are not.
    assert adaptive_breakpoints(np.array([2.0, 2.0]), np.deg2rad([0.0, 6.0])).tolist() == [True, True]
    assert adaptive_breakpoints(np.array([2.0, 2.0]), np.deg2rad([0.0, 1.5])).tolist() == [True, False]


def test_at_most_twelve_fields_each_documented():
    fields = [f.name for f in dataclasses.fields(WSACParams)]
    assert len(fields) <= 12
    doc = WSACParams.__doc__
    assert all(f"    {name}:" in doc or f" {name}," in doc for name in fields)


@pytest.mark.timeout(240)  # the first compiled call compiles the kernel (cached afterwards)
def test_compiled_and_interpreted_kernels_give_the_same_lines():
    pytest.importorskip("numba")
    world = paper_world()
    rng = np.random.default_rng(77)
    noise = NoiseModel(sigma=0.03, spurious_fraction=0.3)
    for i, pose in enumerate(poses_along_path(world, 12)):
        sim = simulate_scan(world, pose, ANGLES, noise, rng)
        ref = extract_lines(sim.ranges, ANGLES, seed=i, compiled=False)
        fast = extract_lines(sim.ranges, ANGLES, seed=i, compiled=True)
        assert len(ref) == len(fast) > 0
        for a, b in zip(ref, fast, strict=True):
            assert np.array_equal(a.indices, b.indices)
            assert (a.r, a.alpha) == pytest.approx((b.r, b.alpha), abs=1e-9)
            assert np.allclose(a.covariance, b.covariance, rtol=1e-6)
            assert np.allclose(a.start, b.start) and np.allclose(a.end, b.end)
            assert [s.indices.tolist() for s in a.segments] == [s.indices.tolist() for s in b.segments]


@pytest.fixture
def kernel(monkeypatch):
    """The interpreted kernel module, to switch a stage off in one test (compiled=False runs it)."""
    from mapping import _wsac_kernel

    return _wsac_kernel


def test_every_reading_of_a_line_lies_near_it():
    """No step (merge, reassignment, completion, pruning) may leave far readings on a line."""
    world = paper_world()
    rng = np.random.default_rng(11)
    noise = NoiseModel(sigma=0.03, spurious_fraction=0.4)
    for i, pose in enumerate(poses_along_path(world, 60)):
        sim = simulate_scan(world, pose, ANGLES, noise, rng)
        for line in extract_lines(sim.ranges, ANGLES, seed=i):
            x, y = sim.ranges[line.indices] * np.cos(ANGLES[line.indices]), sim.ranges[line.indices] * np.sin(
                ANGLES[line.indices]
            )
            e = line.distance(x, y)
            assert np.abs(e).max() < 2 * 3 * 0.03 + 1e-9, (i, line)  # within the widest band used
            assert math.sqrt(np.mean(e * e)) < 0.045, (i, line)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("compiled", [False, True])
def test_corner_readings_of_the_other_wall_do_not_bias_a_line(compiled, kernel, monkeypatch, bench_scan):
    """Benchmark scan 42 at 0 % spurious: wall 10 is seen at grazing incidence up to its corner
    with wall 1, whose first readings lie within wall 10's band; the line found first took them
    and settled 17 CRB off in alpha. The junction test (fit without the ambiguous readings,
    reassign again after the completion) gives them back to wall 1."""
    from service.benchmark.synthetic import BenchConfig

    scan = bench_scan(BenchConfig(scans=1000, seed=0, spurious=0.0), 42)
    r_true, a_true = scan.truth[10]
    crb = np.sqrt(np.diag(scan.crb[10]))

    def wall10_error(compiled=compiled):
        lines = extract_lines(scan.ranges, ANGLES, seed=42, compiled=compiled)
        line = max(lines, key=lambda ln: np.count_nonzero(scan.wall_ids[ln.indices] == 10))
        assert np.mean(scan.wall_ids[line.indices] == 10) > 0.5
        foreign = np.count_nonzero(scan.wall_ids[line.indices] != 10)
        return abs(line.r - r_true) / crb[0], abs(math.remainder(line.alpha - a_true, 2 * math.pi)) / crb[1], foreign

    dr, da, foreign = wall10_error()
    assert dr < 3 and da < 3 and foreign <= 1
    monkeypatch.setattr(kernel, "END_TRIM", 0)
    dr, da, foreign = wall10_error(compiled=False)
    assert dr < 3 and da < 3  # the junction test alone gives wall 1's readings back
    monkeypatch.setattr(kernel, "_reassign_lines", lambda *args: None)
    monkeypatch.setattr(kernel, "_beam_test", lambda x, y, rho, phi, mem, count, r, alpha, *rest: (count, r, alpha))
    dr, da, foreign = wall10_error(compiled=False)
    assert da > 4  # the test can fail: without the junction, end and beam tests the line stays biased


@pytest.mark.parametrize("compiled", [False, True])
def test_an_end_reading_that_tilts_a_short_line_is_dropped(compiled, kernel, monkeypatch, bench_scan):
    """Benchmark scan 634 at sigma 5 cm: one spurious reading 0.9 m beyond the end of a
    20-reading wall (wall 12) tilted the line 0.8 rad, and then lay in its band; the end test
    (its residual to the fit of the other readings) drops it and the wall is found."""
    from service.benchmark.synthetic import BenchConfig, match_lines, sensor_params

    scan = bench_scan(BenchConfig(scans=1000, seed=0, sigma=0.05), 634)
    params = sensor_params("wsac", 0.05)

    def found(compiled=compiled):
        lines = extract_lines(scan.ranges, ANGLES, seed=634, params=params, compiled=compiled)
        return 12 in match_lines(lines, scan).best

    assert found()
    monkeypatch.setattr(kernel, "END_TRIM", 0)
    assert not found(compiled=False)  # the test can fail: without the end test the line is 0.8 rad off


@pytest.mark.parametrize("compiled", [False, True])
def test_a_remnant_of_a_crossing_wall_does_not_stay_on_a_line(compiled, bench_scan):
    """Benchmark seed 1, scan 25: wall 10's line, extended 3 m, crosses wall 5; the loop's gather
    took a run of wall 5's readings there, the reassignment moved most of them to wall 5's line,
    and the 3 left (2 of wall 5, 1 spurious) stayed as a piece of wall 10's line under the
    completion's shorter minimum run, 4 CRB off in r. A piece shorter than min_run is kept only
    if the completion gave it a reading."""
    from service.benchmark.synthetic import BenchConfig, match_lines, sensor_params

    scan = bench_scan(BenchConfig(scans=1000, seed=1), 25)
    # free-space rule off: its 20 % spurious readings beyond wall 10 would cut the segment (by design)
    params = dataclasses.replace(sensor_params("wsac", 0.03), free_space_sigmas=math.inf)
    lines = extract_lines(scan.ranges, ANGLES, seed=100_003 + 25, params=params, compiled=compiled)
    best = match_lines(lines, scan).best
    assert 10 in best and 5 in best
    line = lines[best[10]]
    assert np.all(scan.wall_ids[line.indices] == 10)
    assert len(line.segments) == 1
    assert abs(line.r - scan.truth[10][0]) < 3 * math.sqrt(scan.crb[10][0, 0])


def test_the_cost_keeps_two_parallel_walls_apart_and_merges_a_wall_across_a_door():
    # Two walls side by side, 15 cm (5 sigma) apart: their readings would cost far more on
    # the fit of their union than the line a merge saves (mapping.cost), so they stay two;
    # the two pieces of one wall either side of a door cost nothing more as one line.
    _, sim = scan_of([((-4.0, 3.0), (-0.05, 3.0)), ((0.05, 3.15), (4.0, 3.15))], sigma=0.03, seed=5)
    lines = extract_lines(sim.ranges, ANGLES, seed=5)
    assert len(matching(lines, 3.0, math.pi / 2, dr=0.04)) == 1
    assert len(matching(lines, 3.15, math.pi / 2, dr=0.04)) == 1
    _, sim = scan_of([((-4.0, 3.0), (-0.5, 3.0)), ((0.5, 3.0), (4.0, 3.0)), ((-2.0, 6.0), (2.0, 6.0))],
                     sigma=0.03, seed=5)
    (wall,) = matching(extract_lines(sim.ranges, ANGLES, seed=5), 3.0, math.pi / 2, dr=0.04)
    assert len(wall.segments) == 2


def test_every_line_lowers_the_cost_of_the_line_set():
    """The kernel keeps a line only if its readings pay for it and its segments: removing
    any one line from the answer raises the cost `extract_lines` reports (synthetic scans at
    20 % spurious and real ones)."""
    from mapping.cost import params_cost
    from tests.conftest import DATA
    from tests.test_freespace import real_scans

    world = paper_world()
    rng = np.random.default_rng(3)
    scans = [(simulate_scan(world, pose, ANGLES, NoiseModel(), rng).ranges, ANGLES)
             for pose in poses_along_path(world, 10)]
    if DATA.is_dir():
        scans += [(r, a) for _, r, a in real_scans(DATA, per_log=12)]  # without the keep test 8 of 318 lines fail here
    checked = 0
    for i, (r, a) in enumerate(scans):
        lines, cost = extract_lines(r, a, seed=i, return_cost=True)
        for k in range(len(lines)):
            without = params_cost(r, a, lines[:k] + lines[k + 1:], WSACParams())
            assert without.total > cost.total, (i, k)
            checked += 1
    assert checked > 50
