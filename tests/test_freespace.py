"""The free-space rule: no segment `extract_lines` returns spans a ray it does not explain
(a reading clearly beyond it, or clearly in front of it)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fixtures.world import NoiseModel, Wall, World, simulate_scan
from mapping import METHODS, extract_lines
from mapping.fit import fit_tls, make_line
from mapping.freespace import cut_lines
from mapping.raycast import segment_end_points, segment_ranges
from service.benchmark.synthetic import default_params

SIGMA = 0.03  # every method's default range noise, metres
K = 5.0  # every method's default free_space_sigmas
MIN_RANGE = 0.01  # every method's default min_range: a reading at or below it is no return
ANGLES = np.radians(np.arange(361) * 0.5)
ROBOT = (0.0, 0.0, math.pi / 2)  # facing north: the scan's pi/2 beam points along +y


def unexplained(lines, ranges, angles, margin=K * SIGMA, side=0) -> np.ndarray:
    """Indices of the rays with a return (finite, beyond ``MIN_RANGE``) that meet a segment
    of ``lines`` and return more than ``margin`` metres from it along the ray: beyond it
    (side > 0), in front (side < 0) or either (0)."""
    p, q = segment_end_points(lines)
    if p.size == 0:
        return np.empty(0, dtype=int)
    ranges = np.asarray(ranges, dtype=float)
    ranges = np.where(ranges > MIN_RANGE, ranges, np.nan)  # no return: no evidence
    dr = ranges[None, :] - segment_ranges(angles, p, q)
    with np.errstate(invalid="ignore"):
        off = dr > margin if side > 0 else dr < -margin if side < 0 else np.abs(dr) > margin
    return np.flatnonzero(off.any(axis=0))


def see_through(lines, ranges, angles, margin=K * SIGMA) -> np.ndarray:
    """The rays that pass through a segment of ``lines`` and return beyond it."""
    return unexplained(lines, ranges, angles, margin, side=1)


def assert_pieces_observed(lines, ranges, angles):
    """Every segment: some of its line's readings, in scan order; its ends the extreme
    projections of its readings onto the line (as `mapping.fit.make_line` makes them)."""
    x, y = ranges * np.cos(angles), ranges * np.sin(angles)
    for line in lines:
        assert line.segments
        direction = np.array([-math.sin(line.alpha), math.cos(line.alpha)])
        for seg in line.segments:
            idx = np.asarray(seg.indices)
            assert idx.size >= 1 and np.all(np.diff(idx) > 0)
            assert np.isin(idx, line.indices).all()
            t = np.column_stack([x[idx], y[idx]]) @ direction
            along = sorted([float(seg.start @ direction), float(seg.end @ direction)])
            np.testing.assert_allclose(along, [t.min(), t.max()], atol=1e-9)
            np.testing.assert_allclose(line.distance(*seg.start), 0.0, atol=1e-9)
            np.testing.assert_allclose(line.distance(*seg.end), 0.0, atol=1e-9)


def assert_free_space_rule(ranges, angles, method, seed=0):
    lines = extract_lines(ranges, angles, method=method, seed=seed)
    bad = unexplained(lines, ranges, angles)
    assert bad.size == 0, f"{method}: rays {bad.tolist()} meet a segment and return off it"
    assert_pieces_observed(lines, ranges, angles)
    return lines


def slatted_world(slots, wall_y=3.0, far_y=6.0, x0=-4.0, x1=4.0) -> World:
    """A wall along y = wall_y from x0 to x1 with open slots [(a, b), ...] (metres, x), and
    a far wall at far_y behind it."""
    walls, x, wid = [], x0, 1
    for a, b in sorted(slots):
        walls.append(Wall(wid, (x, wall_y), (a, wall_y)))
        x, wid = b, wid + 1
    walls.append(Wall(wid, (x, wall_y), (x1, wall_y)))
    walls.append(Wall(wid + 1, (-8.0, far_y), (8.0, far_y)))
    return World(walls=tuple(walls), path=np.zeros((1, 2)))


def scan_of(world, seed=0, spurious=0.0):
    noise = NoiseModel(sigma=SIGMA, spurious_fraction=spurious)
    return simulate_scan(world, ROBOT, ANGLES, noise, np.random.default_rng(seed)).ranges


# --- the cutting itself ---------------------------------------------------------------

def wall_line(ranges, angles, members):
    """A `Line` through the readings ``members`` as one segment (no gap splitting)."""
    x, y = ranges[members] * np.cos(angles[members]), ranges[members] * np.sin(angles[members])
    return make_line(x, y, members, fit_tls(x, y, sigma=SIGMA), gap=1e9, max_index_gap=10**6)


def flat_wall(y=3.0):
    """Noiseless ranges of a wall along y (metres) for every beam within 60 deg of ahead."""
    r = np.full(ANGLES.size, np.nan)
    ahead = np.abs(ANGLES - math.pi / 2) < math.radians(60)
    r[ahead] = y / np.sin(ANGLES[ahead])
    return r


def test_a_hole_in_a_wall_cuts_its_segment_in_two():
    r = flat_wall()
    hole = np.arange(178, 183)  # 5 beams at 3 m: 13 cm of wall missing
    r[hole] = 6.0
    members = np.setdiff1d(np.flatnonzero(np.isfinite(r)), hole)
    line = wall_line(r, ANGLES, members)
    assert len(line.segments) == 1 and see_through([line], r, ANGLES).size == hole.size
    (cut,) = cut_lines([line], r, ANGLES, SIGMA, K)
    assert [(int(s.indices[0]), int(s.indices[-1])) for s in cut.segments] == [(members[0], 177), (183, members[-1])]
    assert see_through([cut], r, ANGLES).size == 0
    assert (cut.r, cut.alpha, cut.n_points) == (line.r, line.alpha, line.n_points)
    np.testing.assert_array_equal(cut.indices, line.indices)
    np.testing.assert_array_equal(cut.covariance, line.covariance)


def test_a_ray_far_behind_cuts_but_one_within_noise_does_not():
    r = flat_wall()
    members = np.flatnonzero(np.isfinite(r))
    line = wall_line(r, ANGLES, members)
    r_far, r_near = r.copy(), r.copy()
    r_far[200] += 0.5  # 17 sigma beyond: a reading through a crack
    r_near[200] += 4.5 * SIGMA  # within the threshold: noise, not free space
    (far,) = cut_lines([line], r_far, ANGLES, SIGMA, K)
    (near,) = cut_lines([line], r_near, ANGLES, SIGMA, K)
    assert len(far.segments) == 2 and 200 not in np.concatenate([s.indices for s in far.segments])
    assert near is line


def test_a_ray_in_front_cuts_too_and_the_noise_band_does_not():
    r = flat_wall()
    members = np.flatnonzero(np.isfinite(r))
    line = wall_line(r, ANGLES, members)
    r_leg, r_near = r.copy(), r.copy()
    r_leg[200:203] -= 1.0  # a chair leg 1 m in front of the wall: the wall was not seen there
    r_near[200] -= 4.5 * SIGMA
    (leg,) = cut_lines([line], r_leg, ANGLES, SIGMA, K)
    (near,) = cut_lines([line], r_near, ANGLES, SIGMA, K)
    assert [(int(s.indices[0]), int(s.indices[-1])) for s in leg.segments] == [(members[0], 199), (203, members[-1])]
    assert unexplained([leg], r_leg, ANGLES).size == 0
    assert near is line


def test_an_occluder_in_front_leaves_the_walls_observed_pieces_on_each_side():
    # A pillar 0.3 m wide at 1.5 m in front of the wall, and a 15 cm crack in the wall
    # beside it: the wall is kept on both sides of each, and spans neither.
    world = World(walls=(Wall(1, (-4.0, 3.0), (1.5, 3.0)), Wall(2, (1.65, 3.0), (4.0, 3.0)),
                         Wall(3, (-8.0, 6.0), (8.0, 6.0)),
                         Wall(4, (-0.15, 1.5), (0.15, 1.5))), path=np.zeros((1, 2)))
    r = scan_of(world)
    lines = assert_free_space_rule(r, ANGLES, "wsac")
    wall = min((ln for ln in lines if abs(ln.r - 3.0) < 0.1), key=lambda ln: -ln.n_points)
    x = np.concatenate([[s.start[0], s.end[0]] for s in wall.segments])
    assert x.min() < -3.0 and x.max() > 3.0  # both sides of the pillar and of the crack kept
    pillar = np.flatnonzero(np.abs(r * np.sin(ANGLES) - 1.5) < 0.1)
    assert pillar.size > 5 and unexplained([wall], r, ANGLES).size == 0
    behind = segment_ranges(ANGLES[pillar], *segment_end_points([wall]))
    assert np.isnan(behind).all()  # no piece of the wall is drawn behind the pillar


# --- the property, on every method -----------------------------------------------------

@pytest.mark.parametrize("method", METHODS)
def test_no_segment_bridges_the_slots_of_a_slatted_wall(method):
    # Slots of 12-20 cm (narrower than the methods' gap of 0.25 m) with the far wall behind.
    world = slatted_world([(-2.0, -1.85), (-0.6, -0.45), (0.5, 0.7), (1.9, 2.05)])
    r = scan_of(world, seed=3)
    lines = assert_free_space_rule(r, ANGLES, method)
    wall = [s for ln in lines if abs(ln.r - 3.0) < 0.1 for s in ln.segments]
    assert len(wall) >= 5  # the five slats between and beside the four slots, each observed


@pytest.mark.parametrize("method", METHODS)
@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(slots=st.lists(st.tuples(st.floats(-3.5, 3.3), st.floats(0.05, 0.4)), max_size=5),
       wall_y=st.floats(1.5, 5.0), depth=st.floats(0.5, 4.0), spurious=st.sampled_from([0.0, 0.2]),
       seed=st.integers(0, 2**16))
# a spurious 7 mm reading (at or below min_range: no return) inside a segment of the wall
@example(slots=[], wall_y=2.0, depth=1.0, spurious=0.2, seed=44895)
def test_no_segment_spans_a_ray_that_saw_through_it(method, slots, wall_y, depth, spurious, seed):
    merged = []
    for a, w in sorted(slots):
        if merged and a <= merged[-1][1] + 0.05:
            merged[-1] = (merged[-1][0], max(merged[-1][1], a + w))
        else:
            merged.append((a, a + w))
    world = slatted_world(merged, wall_y=wall_y, far_y=wall_y + depth)
    r = scan_of(world, seed=seed, spurious=spurious)
    assert_free_space_rule(r, ANGLES, method, seed=seed)


def real_scans(data_dir, per_log=12):
    from mapping.carmen import read_carmen
    from service.recordings import RawRecording

    for name in ("intel-lab.clf.gz", "fr079.clf.gz", "laserazos-sm3.clf.gz"):
        scans = list(read_carmen(data_dir / name))
        for i in np.linspace(0, len(scans) - 1, per_log).astype(int):
            yield f"{name}#{i}", scans[i].ranges, scans[i].angles
    raw = list(RawRecording(str(data_dir / "lms200-real-38400.bin"), bare=True))
    for i in np.linspace(0, len(raw) - 1, per_log).astype(int):
        yield f"lms200#{i}", np.asarray(raw[i].ranges, dtype=float), np.asarray(raw[i].angles, dtype=float)


@pytest.mark.parametrize("method", METHODS)
def test_the_rule_holds_on_real_scans(shared_data, method):
    cut_somewhere = 0
    for name, r, a in real_scans(shared_data):
        lines = extract_lines(r, a, method=method, seed=0)
        bad = unexplained(lines, r, a)
        assert bad.size == 0, f"{method} on {name}: rays {bad.tolist()} meet a segment and return off it"
        assert_pieces_observed(lines, r, a)
        uncut = extract_lines(r, a, method=method, seed=0,
                              params=_replace(default_params(method), free_space_sigmas=math.inf))
        if method != "wsac":  # WSAC's beam test uses free_space_sigmas before its final fit
            # the fit is the same evidence: every line is one of the uncut ones, (r, alpha) and all
            fits = {(ln.r, ln.alpha, ln.n_points, ln.indices.tobytes()) for ln in uncut}
            assert all((ln.r, ln.alpha, ln.n_points, ln.indices.tobytes()) in fits for ln in lines)
        cut_somewhere += sum(len(ln.segments) for ln in lines) > sum(len(ln.segments) for ln in uncut)
    assert cut_somewhere > 0  # the real logs do have rays through uncut segments


def _replace(params, **kw):
    import dataclasses

    return dataclasses.replace(params, **kw)
