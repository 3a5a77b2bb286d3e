"""SMSM and IEPF on hand-built scans with known answers."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mapping import extract_lines
from mapping.fit import fit_tls
from mapping.iepf import IEPFParams, fits_from_moments, moments, split_at_farthest
from mapping.smsm import SMSMParams, clusters, extract_smsm, merge_collinear

BASELINES = ("smsm", "iepf")
ANGLES = np.linspace(0.0, math.pi, 361)


def ranges_to_line(angles, r, alpha):
    """Noiseless ranges (m) from the origin along ``angles`` to the line (r, alpha); inf if missed."""
    c = np.cos(angles - alpha)
    with np.errstate(divide="ignore"):
        rho = np.where(c > 1e-9, r / c, np.inf)
    return rho


def scan_of(*lines_and_spans, sigma=0.01, seed=0, angles=ANGLES):
    """A scan where beams in each (lo_deg, hi_deg) span hit the given (r, alpha) line."""
    rng = np.random.default_rng(seed)
    ranges = np.full(angles.shape, np.nan)
    for (r, alpha), (lo, hi) in lines_and_spans:
        beams = (angles >= math.radians(lo) - 1e-9) & (angles <= math.radians(hi) + 1e-9)
        ranges[beams] = ranges_to_line(angles[beams], r, alpha)
    ranges = ranges + rng.normal(0, sigma, ranges.shape)
    return ranges


def angle_diff(a, b):
    return abs(math.remainder(a - b, 2 * math.pi))


def close_to(line, r, alpha, dr=0.03, dalpha=0.02):
    return abs(line.r - r) <= dr and angle_diff(line.alpha, alpha) <= dalpha


@pytest.mark.parametrize("method", BASELINES)
def test_single_wall(method):
    ranges = scan_of(((3.0, math.pi / 2), (30, 150)))
    lines = extract_lines(ranges, ANGLES, method=method)
    assert len(lines) == 1
    line = lines[0]
    assert close_to(line, 3.0, math.pi / 2, dr=0.01, dalpha=0.005)
    expected = np.flatnonzero(np.isfinite(ranges))
    assert np.array_equal(line.indices, expected)
    assert line.n_points == expected.size
    assert line.covariance.shape == (2, 2) and np.all(np.linalg.eigvalsh(line.covariance) > 0)
    assert len(line.segments) == 1


@pytest.mark.parametrize("method", BASELINES)
def test_corner(method):
    # x = 2 on the right (alpha 0), y = 3 ahead (alpha pi/2): they meet at (2, 3), 56.3 deg.
    corner = math.degrees(math.atan2(3.0, 2.0))
    ranges = scan_of(((2.0, 0.0), (5, corner - 0.01)), ((3.0, math.pi / 2), (corner, 160)))
    lines = extract_lines(ranges, ANGLES, method=method)
    assert len(lines) == 2
    right, ahead = lines  # in scan order
    assert close_to(right, 2.0, 0.0)
    assert close_to(ahead, 3.0, math.pi / 2)
    assert set(right.indices).isdisjoint(ahead.indices)
    # Every reading but a few at the corner is on its wall's line.
    assert right.n_points + ahead.n_points >= np.isfinite(ranges).sum() - 3


def door_scan(seed=0):
    # A wall y = 3 with a 1 m door at x in [-0.5, 0.5]; through the door a far wall y = 6.
    door_lo = math.degrees(math.atan2(3.0, 0.5))
    door_hi = math.degrees(math.atan2(3.0, -0.5))
    return scan_of(((3.0, math.pi / 2), (20, door_lo - 0.01)), ((6.0, math.pi / 2), (door_lo, door_hi)),
                   ((3.0, math.pi / 2), (door_hi + 0.01, 160)), seed=seed), (door_lo, door_hi)


def test_door_gap_smsm_returns_one_line_with_two_segments():
    ranges, (door_lo, door_hi) = door_scan()
    lines = extract_lines(ranges, ANGLES, method="smsm")
    near = [ln for ln in lines if close_to(ln, 3.0, math.pi / 2)]
    far = [ln for ln in lines if close_to(ln, 6.0, math.pi / 2, dr=0.05, dalpha=0.05)]
    assert len(near) == 1, lines
    assert len(far) == 1, lines
    assert len(lines) == 2
    wall = near[0]
    assert len(wall.segments) == 2
    gap_start, gap_end = wall.segments[0].end, wall.segments[1].start
    # The gap between the pieces is the door: from x = 0.5 to x = -0.5 (scan order runs right to left).
    assert gap_start[0] == pytest.approx(0.5, abs=0.05)
    assert gap_end[0] == pytest.approx(-0.5, abs=0.05)
    mid, half = math.radians(door_lo + door_hi) / 2, math.radians(door_hi - door_lo) / 2
    door = np.abs(ANGLES - mid) <= half
    assert not np.any(door[wall.indices])


def test_smsm_line_is_one_segment_until_the_free_space_rule_cuts_it_at_the_door():
    # The extractor draws each line from its first to its last reading; the rays through
    # the door, returning from the far wall, are what cuts it (extract_lines).
    ranges, _ = door_scan()
    uncut = [ln for ln in extract_smsm(ranges, ANGLES) if close_to(ln, 3.0, math.pi / 2)]
    assert len(uncut) == 1 and len(uncut[0].segments) == 1
    assert np.array_equal(uncut[0].segments[0].indices, uncut[0].indices)
    cut = [ln for ln in extract_lines(ranges, ANGLES, method="smsm") if close_to(ln, 3.0, math.pi / 2)]
    assert len(cut) == 1 and len(cut[0].segments) == 2


@pytest.mark.parametrize("method", BASELINES)
def test_wall_across_no_returns_is_one_segment(method):
    # 1.5 m of a wall gives no return (glass, a black surface): no ray saw through it, so
    # nothing cuts the line there (no gap rule).
    gap_lo, gap_hi = (math.degrees(math.atan2(3.0, x)) for x in (0.75, -0.75))
    ranges = scan_of(((3.0, math.pi / 2), (20, gap_lo)), ((3.0, math.pi / 2), (gap_hi, 160)))
    lines = extract_lines(ranges, ANGLES, method=method)
    assert len(lines) == 1 and close_to(lines[0], 3.0, math.pi / 2)
    (segment,) = lines[0].segments
    assert segment.start[0] > 0.75 + 1.0 and segment.end[0] < -0.75 - 1.0


def test_door_gap_iepf_keeps_two_pieces():
    # Plain IEPF merges only neighbours in scan order; the far wall sits between the pieces.
    ranges, _ = door_scan()
    lines = extract_lines(ranges, ANGLES, method="iepf")
    near = [ln for ln in lines if close_to(ln, 3.0, math.pi / 2)]
    assert len(near) == 2


@pytest.mark.parametrize("seed", range(5))
def test_wall_with_heavy_outliers_smsm(seed):
    rng = np.random.default_rng(100 + seed)
    ranges = scan_of(((3.0, math.pi / 2), (20, 160)), sigma=0.03, seed=seed)
    spurious = (rng.random(ranges.size) < 0.3) & np.isfinite(ranges)
    ranges[spurious] = rng.uniform(0.0, 32.0, spurious.sum())
    lines = extract_lines(ranges, ANGLES, method="smsm")
    wall = [ln for ln in lines if close_to(ln, 3.0, math.pi / 2, dr=0.02, dalpha=0.02)]
    assert len(wall) == 1, lines
    clean = np.isfinite(ranges) & ~spurious
    on = np.zeros(ranges.size, dtype=bool)
    on[wall[0].indices] = True
    assert (on & clean).sum() >= 0.85 * clean.sum()
    # What the line took besides clean readings are spurious values that fell on the wall.
    stray = wall[0].indices[spurious[wall[0].indices]]
    assert np.all(np.abs(ranges[stray] * np.sin(ANGLES[stray]) - 3.0) < 0.15)
    assert len(lines) == 1  # no false line built from spurious readings


@pytest.mark.parametrize("method", BASELINES)
def test_all_nan_and_very_few_points(method):
    assert extract_lines(np.full(361, np.nan), ANGLES, method=method) == []
    few = np.full(361, np.nan)
    few[100:103] = 2.0
    assert extract_lines(few, ANGLES, method=method) == []


@pytest.mark.parametrize("method", BASELINES)
def test_deterministic_and_seed_independent(method):
    ranges, _ = door_scan(seed=3)
    a = extract_lines(ranges, ANGLES, method=method, seed=1)
    b = extract_lines(ranges, ANGLES, method=method, seed=2)
    assert [(ln.r, ln.alpha, tuple(ln.indices)) for ln in a] == [(ln.r, ln.alpha, tuple(ln.indices)) for ln in b]


@pytest.mark.parametrize("method", BASELINES)
def test_lines_are_well_formed(method):
    ranges, _ = door_scan(seed=5)
    for line in extract_lines(ranges, ANGLES, method=method):
        assert line.r >= 0 and -math.pi < line.alpha <= math.pi
        assert np.all(np.diff(line.indices) > 0)
        assert np.array_equal(np.concatenate([s.indices for s in line.segments]), line.indices)
        x = ranges[line.indices] * np.cos(ANGLES[line.indices])
        y = ranges[line.indices] * np.sin(ANGLES[line.indices])
        assert np.max(np.abs(line.distance(x, y))) < 0.15


def test_moments_fit_matches_fit_tls():
    rng = np.random.default_rng(7)
    x = rng.uniform(-5, 5, 60)
    y = -0.7 * x - 4 + rng.normal(0, 0.05, 60)
    groups = [np.arange(10), np.arange(10, 60), np.arange(60)]
    r, alpha, cov, rms = fits_from_moments(moments(x, y, groups))
    for k, g in enumerate(groups):
        ref = fit_tls(x[g], y[g])
        assert r[k] == pytest.approx(ref.r, abs=1e-9)
        assert alpha[k] == pytest.approx(ref.alpha, abs=1e-9)
        assert np.allclose(cov[k], ref.covariance, rtol=1e-6, atol=1e-15)
        assert rms[k] == pytest.approx(ref.rms, abs=1e-9)


def test_split_at_farthest_splits_a_v_at_its_apex():
    t = np.linspace(0, 1, 21)
    x = np.concatenate([t, 1 + t[1:]])
    y = np.concatenate([t, 1 - t[1:]])  # apex at position 20
    assert split_at_farthest(x, y, 0.05) == [(0, 20), (20, 41)]
    assert split_at_farthest(x, y, 2.0) == [(0, 41)]
    # Several initial sets are split in the same pass and come back in order.
    xx = np.concatenate([x, x + 10])
    yy = np.concatenate([y, y])
    assert split_at_farthest(xx, yy, 0.05, ranges=[(0, 41), (41, 82)]) == [(0, 20), (20, 41), (41, 61), (61, 82)]


def test_clusters_drop_outliers_and_rejoin_the_wall():
    ranges = np.full(40, 3.0)
    ranges[10] = 12.0  # an outlier in the middle of a wall
    angles = np.linspace(1.2, 1.9, 40)
    x, y = ranges * np.cos(angles), ranges * np.sin(angles)
    kept, spans = clusters(ranges, angles, x, y, SMSMParams())
    assert 10 not in kept
    assert spans == [(0, 39)]
    assert kept.size == 39


def test_merge_collinear_joins_pieces_but_not_parallel_walls():
    t = np.linspace(-1, 1, 30)
    x = np.concatenate([t - 3, t + 3, t])
    y = np.concatenate([np.full(30, 3.0), np.full(30, 3.0), np.full(30, 3.5)])
    groups = [np.arange(30), np.arange(30, 60), np.arange(60, 90)]
    merged = merge_collinear(groups, x, y, 13.8, 0.15, 0.03)
    assert len(merged) == 2
    assert sorted(len(g) for g in merged) == [30, 60]


def test_params_validate_with_named_fields():
    with pytest.raises(ValueError, match="SMSMParams.fit"):
        SMSMParams(fit="ls")
    with pytest.raises(ValueError, match="IEPFParams.split_distance"):
        IEPFParams(split_distance=0)
    with pytest.raises(ValueError, match="SMSMParams.min_points"):
        dataclasses.replace(SMSMParams(), min_points=1)
    with pytest.raises(ValueError, match="IEPFParams.min_split_points"):
        dataclasses.replace(IEPFParams(), min_split_points=1)
    with pytest.raises(ValueError, match="must be a SMSMParams"):
        extract_lines(np.ones(361), ANGLES, method="smsm", params=IEPFParams())


def test_weighted_moments_fit_matches_fit_wtls():
    from mapping.fit import fit_wtls

    rng = np.random.default_rng(8)
    x = rng.uniform(1, 6, 50)
    y = 0.3 * x + 2 + rng.normal(0, 0.03, 50)
    w = rng.uniform(0.5, 10, 50)
    groups = [np.arange(20), np.arange(20, 50)]
    r, alpha, cov, rms = fits_from_moments(moments(x, y, groups, w), counts=np.array([20, 30]))
    for k, g in enumerate(groups):
        ref = fit_wtls(x[g], y[g], w[g])
        assert r[k] == pytest.approx(ref.r, abs=1e-9)
        assert alpha[k] == pytest.approx(ref.alpha, abs=1e-9)
        assert np.allclose(cov[k], ref.covariance, rtol=1e-6, atol=1e-15)
        assert rms[k] == pytest.approx(ref.rms, abs=1e-9)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("method", BASELINES)
def test_arbitrary_scans_never_crash_and_give_well_formed_lines(method):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    values = st.one_of(st.just(math.nan), st.just(0.0), st.floats(0.0, 40.0), st.sampled_from([1.0, 2.0, 5.0]))

    @settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(st.lists(values, min_size=1, max_size=400), st.booleans())
    def check(ranges, repeat_angles):
        r = np.array(ranges)
        a = np.linspace(0.0, math.pi, r.size)
        if repeat_angles:  # duplicate beams: zero-length chords, coincident points
            a = np.round(a, 1)
        for line in extract_lines(r, a, method=method):
            assert line.r >= 0 and -math.pi < line.alpha <= math.pi
            assert line.n_points == line.indices.size >= 2
            assert np.all(np.diff(line.indices) > 0)
            assert np.all(np.isfinite(r[line.indices])) and np.all(r[line.indices] > 0)
            assert np.all(np.isfinite(line.covariance) | np.isinf(line.covariance))

    check()
