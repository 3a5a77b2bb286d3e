"""The cost of a line set (mapping.cost): its terms, a case by hand, and what it prefers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping import METHODS, extract_lines
from mapping.cost import line_set_cost, params_cost
from mapping.line import Line, Segment
from service.benchmark.real_logs import RealLog, RealScan, run_real_logs
from service.benchmark.report import format_ple, format_summary
from service.benchmark.synthetic import BenchConfig, default_params, run_benchmark
from tests.test_freespace import ANGLES, SIGMA, K, flat_wall, real_scans, wall_line

GAUSS = math.log(SIGMA * math.sqrt(2 * math.pi))  # the on-line cost of a reading exactly on its line


def horizontal_line(y, indices, x0, x1) -> Line:
    """The line y = ``y`` (metres; r = y, alpha = pi/2) with one segment from x0 to x1."""
    start, end = np.array([x0, y]), np.array([x1, y])
    idx = np.asarray(indices, dtype=np.intp)
    return Line(r=y, alpha=math.pi / 2, indices=idx, start=start, end=end, covariance=np.eye(2) * 1e-4,
                n_points=idx.size, segments=(Segment(start=start, end=end, indices=idx),))


def wall_and_clutter(seed=0):
    """Ranges over ANGLES: 30 readings on the wall y = 3 (noise SIGMA), 40 readings of
    clutter uniform in [0.5, 8] m elsewhere, NaN for the rest; and the two index sets."""
    rng = np.random.default_rng(seed)
    r = np.full(ANGLES.size, np.nan)
    wall = np.arange(165, 195)
    r[wall] = 3.0 / np.sin(ANGLES[wall]) + rng.normal(0.0, SIGMA, wall.size)
    clutter = np.arange(100, 140)
    r[clutter] = rng.uniform(0.5, 8.0, clutter.size)
    return r, wall, clutter


def assert_terms_add_up(c):
    assert c.readings == pytest.approx(c.on_lines + c.clutter, rel=1e-12, abs=1e-9)
    assert c.total == pytest.approx(c.readings + c.free_space + c.model, rel=1e-12, abs=1e-9)
    assert c.free_space == pytest.approx(c.violations * 0.5 * K ** 2)
    assert c.model == pytest.approx((c.lines + c.segments) * 2 * math.log(c.n_valid))


def test_a_tiny_scan_by_hand():
    deg = np.radians([60.0, 90.0, 120.0, 100.0, 80.0, 110.0])
    r = np.array([2 / math.sin(deg[0]) + 0.01, 2.0 - 0.02, 2 / math.sin(deg[2]) + 0.03,
                  5.0,       # through the segment, 3 m beyond it: clutter and one violation
                  np.nan,    # no return: left out
                  0.005])    # below min_range: not valid, so neither a violation nor clutter
    line = horizontal_line(2.0, [0, 1, 2], 2 / math.tan(deg[0]), 2 / math.tan(deg[2]))
    c = line_set_cost(r, deg, [line], SIGMA)
    e = r[:3] - 2.0 / np.cos(deg[:3] - math.pi / 2)
    on = float(np.sum(0.5 * (e / SIGMA) ** 2 + GAUSS))
    n = 4
    clutter = math.log(5.0)  # max_range: the largest finite range
    free = 0.5 * K ** 2
    model = 2 * 2 * math.log(n)  # one line and one segment, 2 log N each
    assert (c.n_valid, c.lines, c.segments, c.violations) == (n, 1, 1, 1)
    for got, want in ((c.on_lines, on), (c.clutter, clutter), (c.free_space, free), (c.model, model),
                      (c.readings, on + clutter), (c.total, on + clutter + free + model)):
        assert got == pytest.approx(want, rel=1e-12, abs=1e-12)
    assert line_set_cost(r, deg, [line], SIGMA, max_range=8.0).clutter == pytest.approx(math.log(8.0), rel=1e-12)


def test_grazing_residuals_are_bounded_and_a_reading_far_off_costs_what_clutter_does():
    a = np.radians([3.0, -3.0 + 180.0, 90.0])  # 87 deg from the normal of y = 2 on both sides; one square on
    r = 2.0 / np.sin(a) + np.array([0.01, 0.01, 1.0])  # the third 1 m beyond the line
    c = line_set_cost(r, a, [horizontal_line(2.0, [0, 1, 2], 30.0, -30.0)], SIGMA, max_range=8.0)
    e_orth = r[:2] * np.abs(np.sin(a[:2])) - 2.0  # orthogonal residuals, metres
    e = e_orth / 0.1  # along the beam, |cos| bounded at a tenth
    want = float(np.sum(0.5 * (e / SIGMA) ** 2 + GAUSS)) + math.log(8.0)  # the far reading: clutter's cost
    assert c.on_lines == pytest.approx(want, rel=1e-12)


def test_a_reading_on_two_lines_costs_what_it_costs_on_the_one_it_fits():
    a = np.radians([80.0, 90.0, 100.0])
    r = 2.0 / np.sin(a)
    near = horizontal_line(2.0, [0, 1, 2], 0.5, -0.5)
    off = horizontal_line(2.5, [1], 0.1, -0.1)  # claims reading 1, 0.5 m off
    both = line_set_cost(r, a, [near, off], SIGMA)
    assert both.on_lines == pytest.approx(line_set_cost(r, a, [near], SIGMA).on_lines, rel=1e-12)
    assert both.on_lines == pytest.approx(3 * GAUSS, rel=1e-12)


def test_a_wall_line_lowers_the_cost_and_a_line_of_clutter_raises_it():
    r, wall, clutter = wall_and_clutter()
    wall_ln, junk = wall_line(r, ANGLES, wall), wall_line(r, ANGLES, clutter)
    none, on_wall = line_set_cost(r, ANGLES, [], SIGMA), line_set_cost(r, ANGLES, [wall_ln], SIGMA)
    with_junk, only_junk = (line_set_cost(r, ANGLES, lines, SIGMA) for lines in ([wall_ln, junk], [junk]))
    assert none.total == pytest.approx(70 * math.log(np.nanmax(r))) and none.on_lines == 0.0
    assert on_wall.total < none.total
    assert with_junk.total > on_wall.total and only_junk.total > none.total
    for c in (none, on_wall, with_junk, only_junk):
        assert_terms_add_up(c)


def test_a_segment_across_a_hole_or_behind_an_occluder_costs_its_rays():
    r = flat_wall()
    members = np.flatnonzero(np.isfinite(r))
    seen = wall_line(r, ANGLES, members)
    assert line_set_cost(r, ANGLES, [seen], SIGMA).violations == 0
    through, front, noise = r.copy(), r.copy(), r.copy()
    through[178:183] = 6.0  # 5 rays through a hole, 3 m beyond the wall
    front[200:203] = 1.0  # 3 rays on an occluder 2 m in front of it
    noise[200] += 4.5 * SIGMA  # within the threshold
    for ranges, n in ((through, 5), (front, 3), (noise, 0)):
        c = line_set_cost(ranges, ANGLES, [seen], SIGMA)
        assert c.violations == n and c.free_space == pytest.approx(n * 0.5 * K ** 2)
        assert_terms_add_up(c)


def test_return_cost_gives_the_same_lines_and_their_cost():
    scans = list(real_scans_of_carmen(per_log=2))
    for method in METHODS:
        for _, r, a in scans:
            plain = extract_lines(r, a, method=method, seed=3)
            lines, cost = extract_lines(r, a, method=method, seed=3, return_cost=True)
            assert [(ln.r, ln.alpha, ln.indices.tolist(), [s.indices.tolist() for s in ln.segments])
                    for ln in lines] == [(ln.r, ln.alpha, ln.indices.tolist(),
                                          [s.indices.tolist() for s in ln.segments]) for ln in plain]
            assert cost == params_cost(r, a, lines, default_params(method))
            assert_terms_add_up(cost)
    lines, cost = extract_lines(np.full(5, np.nan), np.arange(5.0), return_cost=True)
    assert lines == [] and (cost.total, cost.n_valid) == (0.0, 0)


def real_scans_of_carmen(per_log=12):
    """The real CARMEN scans of tests.test_freespace's sample."""
    from tests.conftest import DATA

    if not DATA.is_dir():
        pytest.skip(f"shared data not found at {DATA} (set SCANLINES_SHARED)")
    return ((name, r, a) for name, r, a in real_scans(DATA, per_log) if ".clf" in name)


def test_every_methods_lines_beat_no_lines_and_violate_no_ray_on_real_scans():
    checked = 0
    for name, r, a in real_scans_of_carmen():
        for method in ("wsac", "smsm", "iepf"):
            lines, cost = extract_lines(r, a, method=method, seed=0, return_cost=True)
            assert cost.total < line_set_cost(r, a, [], SIGMA).total, (method, name)
            assert cost.violations == 0, (method, name)  # the free-space rule, both sides
        checked += 1
    assert checked == 36


def test_bad_arguments_are_refused():
    r, a = np.array([1.0, 2.0]), np.array([0.0, 1.0])
    for kw in ({"sigma": 0.0}, {"sigma": SIGMA, "max_range": 0.0}, {"sigma": SIGMA, "free_space_sigmas": 0.0}):
        with pytest.raises(ValueError):
            line_set_cost(r, a, [], **kw)
    with pytest.raises(ValueError):
        line_set_cost(r, a[:1], [], SIGMA)


def test_the_benchmarks_report_each_methods_mean_cost_per_scan():
    r, wall, clutter = wall_and_clutter()
    scans = [RealScan(r, ANGLES, 8.0, "scan 0"), RealScan(flat_wall(), ANGLES, 8.0, "scan 1")]
    real = run_real_logs([RealLog("room", scans, 2, "test")], {"smsm": None, "iepf": None}, progress=False)
    text = format_ple(real)
    for m in ("smsm", "iepf"):
        want = np.mean([extract_lines(s.ranges, s.angles, method=m, seed=i, return_cost=True)[1].total
                        for i, s in enumerate(scans)])
        got = real.tallies["room"][m].summary()["cost_per_scan"]
        assert got == pytest.approx(want, rel=1e-12)
        assert f"| room | {m.upper()} | 2 |" in text and f"| {got:.1f} |" in text
    assert "cost/scan (nats)" in text

    seen = {}
    config = BenchConfig(scans=3)
    synthetic = run_benchmark(config, {"iepf": None}, progress=False,
                              on_scan=lambda name, i, scan, lines: seen.setdefault(i, params_cost(
                                  scan.ranges, config.angles(), lines, default_params("iepf")).total))
    mean = synthetic.methods["iepf"].overall()["cost_per_scan"]
    assert mean == pytest.approx(np.mean(list(seen.values())), rel=1e-12) and len(seen) == 3
    assert "cost/scan (nats)" in format_summary([synthetic]) and f"| {mean:.1f} |" in format_summary([synthetic])
