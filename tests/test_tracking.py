"""The line tracker (mapping.tracking): transform, exact assignment, identity over real
extracted lines of simulated scans, birth, death, fusion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fixtures.world import NoiseModel, paper_world, poses_along_path, simulate_scan, world_to_scan
from mapping import extract_lines
from mapping.line import Line, Segment
from mapping.tracking import LineTracker, TrackerParams, assign, transform_line

ANGLES = np.deg2rad(np.arange(361) * 0.5)
MIN_POINTS = 15  # lines this long are a wall's, not a fragment


def _line(r: float, alpha: float, t0: float, t1: float, sigma_r: float = 0.01, sigma_alpha: float = 0.005) -> Line:
    """A synthetic `Line` (r m, alpha rad) observed from t0 to t1 metres along its direction."""
    n = np.array([math.cos(alpha), math.sin(alpha)])
    d = np.array([-math.sin(alpha), math.cos(alpha)])
    start, end = r * n + t0 * d, r * n + t1 * d
    idx = np.arange(10)
    return Line(r=r, alpha=alpha, indices=idx, start=start, end=end,
                covariance=np.diag([sigma_r ** 2, sigma_alpha ** 2]), n_points=10,
                segments=(Segment(start=start, end=end, indices=idx),))


def _wall_of(line: Line, wall_ids: np.ndarray) -> int:
    hit = wall_ids[line.indices]
    hit = hit[hit >= 0]
    return int(np.bincount(hit).argmax()) if hit.size else -1


def _switches(scans: list[tuple[list[int], list[int], list[int]]]) -> tuple[int, int]:
    """(identity switches, consecutive wall sightings): per wall, the track id of its longest
    line in one scan against the next scan's, over scans where both see the wall."""
    previous: dict[int, int] = {}
    switches = sightings = 0
    for walls, ids, sizes in scans:
        longest: dict[int, tuple[int, int]] = {}
        for wall, track, size in zip(walls, ids, sizes, strict=True):
            if wall >= 0 and size >= MIN_POINTS and size > longest.get(wall, (-1, 0))[1]:
                longest[wall] = (track, size)
        for wall, (track, _) in longest.items():
            if wall in previous:
                sightings += 1
                switches += previous[wall] != track
        previous = {wall: track for wall, (track, _) in longest.items()}
    return switches, sightings


def _run(poses: np.ndarray, with_motion: bool, seed: int = 5):
    world = paper_world()
    rng = np.random.default_rng(seed)
    tracker = LineTracker(TrackerParams())
    scans = []
    for k, pose in enumerate(poses):
        sim = simulate_scan(world, pose, ANGLES, NoiseModel(), rng)
        lines = extract_lines(sim.ranges, ANGLES, seed=k)
        motion = None
        if with_motion and k > 0:
            (dx, dy), = world_to_scan(np.array([pose[:2]]), poses[k - 1])
            motion = (dx, dy, pose[2] - poses[k - 1][2])
        ids = tracker.update(lines, motion)
        scans.append(([_wall_of(line, sim.wall_ids) for line in lines], ids, [line.n_points for line in lines]))
    return scans


def test_transform_line_round_trip_and_two_points():
    rng = np.random.default_rng(0)
    for _ in range(200):
        r, alpha = rng.uniform(0.1, 10), rng.uniform(-math.pi, math.pi)
        dx, dy, dtheta = rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-math.pi, math.pi)
        r1, a1, _ = transform_line(r, alpha, dx, dy, dtheta)
        assert r1 >= 0 and -math.pi < a1 <= math.pi
        # The inverse motion: the old frame's pose in the new one.
        c, s = math.cos(dtheta), math.sin(dtheta)
        r2, a2, _ = transform_line(r1, a1, -(c * dx + s * dy), -(-s * dx + c * dy), -dtheta)
        assert r2 == pytest.approx(r, abs=1e-9)
        assert abs(math.remainder(a2 - alpha, 2 * math.pi)) < 1e-9
        # Two points of the line, moved into the new frame, lie on the moved line.
        n, d = np.array([math.cos(alpha), math.sin(alpha)]), np.array([-math.sin(alpha), math.cos(alpha)])
        points_old = np.array([r * n - 2 * d, r * n + 5 * d])
        points_new = (points_old - (dx, dy)) @ np.array([[c, -s], [s, c]])  # R(-dtheta) (p - t)
        residual = points_new @ np.array([math.cos(a1), math.sin(a1)]) - r1
        assert np.abs(residual).max() < 1e-9


def test_transform_line_jacobian_matches_finite_differences():
    r, alpha, motion = 3.0, 0.7, (0.4, -1.2, 0.3)
    _, _, jac = transform_line(r, alpha, *motion)
    eps = 1e-6
    for k, (dr, da) in enumerate(((eps, 0.0), (0.0, eps))):
        hi = transform_line(r + dr, alpha + da, *motion)
        lo = transform_line(r - dr, alpha - da, *motion)
        column = np.array([hi[0] - lo[0], math.remainder(hi[1] - lo[1], 2 * math.pi)]) / (2 * eps)
        np.testing.assert_allclose(jac[:, k], column, atol=1e-6)


def test_assignment_is_global_where_greedy_would_swap():
    # Greedy takes (0, 0) at cost 1 and leaves line 1 with track 1 at 8: total 9.
    # The optimum is (0, 1) + (1, 0) = 2 + 3 = 5.
    cost = np.array([[1.0, 2.0], [3.0, 8.0]])
    assert assign(cost) == [(0, 1), (1, 0)]
    # Forbidden pairs are never used; a row with none allowed stays unmatched.
    cost = np.array([[np.inf, 1.0], [np.inf, 0.5], [4.0, np.inf]])
    assert assign(cost) == [(1, 1), (2, 0)]
    assert assign(np.full((2, 3), np.inf)) == []
    assert assign(np.zeros((0, 4))) == []


def test_assignment_matches_brute_force():
    import itertools
    rng = np.random.default_rng(3)
    for _ in range(100):
        n = int(rng.integers(1, 6))
        cost = rng.uniform(0, 10, (n, n))
        best = min(sum(cost[i, p[i]] for i in range(n)) for p in itertools.permutations(range(n)))
        assert sum(cost[i, j] for i, j in assign(cost)) == pytest.approx(best)


def test_tracker_global_association_of_two_close_lines():
    # Two parallel lines 6 cm apart; the scan's lines both moved 4 cm outwards: greedy
    # would give the first scan line the nearer (wrong) track; the global cost keeps ids.
    params = TrackerParams(gate=50.0, process_r=1e-3, process_alpha=1e-4)
    tracker = LineTracker(params)
    first = tracker.update([_line(2.00, 0.0, -1, 1), _line(2.06, 0.0, -1, 1)])
    second = tracker.update([_line(2.035, 0.0, -1, 1), _line(2.10, 0.0, -1, 1)])
    assert second == first


def test_static_scene_keeps_every_wall_id():
    pose = poses_along_path(paper_world(), 10)[3]
    scans = _run(np.repeat(pose[None], 200, axis=0), with_motion=False)
    switches, sightings = _switches(scans)
    assert sightings > 5 * 199  # five walls or more seen scan after scan
    assert switches == 0


def test_moving_sensor_with_true_motion_keeps_ids():
    # The whole path in 200 scans: steps of about 26 cm, turns of up to 90 degrees at corners.
    poses = poses_along_path(paper_world(), 200)
    switches, sightings = _switches(_run(poses, with_motion=True))
    assert sightings > 600
    assert switches == 0


def test_moving_sensor_without_motion_loses_ids():
    # The motion is what keeps identity: without it, the same run switches (the test above can fail).
    poses = poses_along_path(paper_world(), 200)[:100]
    switches, _ = _switches(_run(poses, with_motion=False))
    assert switches > 0


def test_collinear_walls_far_apart_stay_two_tracks():
    tracker = LineTracker(TrackerParams(extent_gap=1.0))
    for _ in range(10):
        ids = tracker.update([_line(3.0, 0.5, -6, -3), _line(3.0, 0.5, 4, 7)])
        assert ids[0] != ids[1]
    assert len(tracker.tracks) == 2
    # A segment continuing one within the gap joins it.
    assert tracker.update([_line(3.0, 0.5, -2.5, -1)]) == [ids[0]]


def test_collinear_wall_seen_alone_far_from_the_track_is_a_new_track():
    # The same (r, alpha) exactly: only the extent check tells the walls apart.
    tracker = LineTracker(TrackerParams(extent_gap=1.0))
    for _ in range(5):
        (first,) = tracker.update([_line(3.0, 0.5, -6, -3)])
    (second,) = tracker.update([_line(3.0, 0.5, 4, 7)])
    assert second != first
    np.testing.assert_allclose(tracker.tracks[0].extent, [[-6, -3]], atol=1e-9)


def test_wall_that_disappears_dies_after_misses_and_a_new_one_gets_a_new_id():
    params = TrackerParams(misses=5)
    tracker = LineTracker(params)
    (wall,) = tracker.update([_line(2.0, 0.3, -1, 1)])
    for _ in range(2):
        assert tracker.update([_line(2.0, 0.3, -1, 1)]) == [wall]
    assert tracker.tracks[0].confirmed
    for _ in range(params.misses):
        assert [t.id for t in tracker.tracks] == [wall]
        tracker.update([])
    assert tracker.tracks == []
    (again,) = tracker.update([_line(2.0, 0.3, -1, 1)])
    assert again != wall and again > wall


def test_confirmed_after_hits():
    tracker = LineTracker(TrackerParams(hits=3))
    for k in range(3):
        tracker.update([_line(4.0, -1.0, 0, 2)])
        assert tracker.tracks[0].confirmed == (k == 2)
        assert tracker.tracks[0].hits == k + 1


def test_fused_covariance_shrinks_with_hits():
    tracker = LineTracker(TrackerParams(process_r=1e-4, process_alpha=1e-5))
    rng = np.random.default_rng(2)
    traces = []
    for _ in range(8):
        tracker.update([_line(5.0 + rng.normal(0, 0.01), 1.0 + rng.normal(0, 0.005), -1, 1)])
        traces.append(np.trace(tracker.tracks[0].covariance))
    assert all(b < a for a, b in zip(traces, traces[1:], strict=False))
    assert traces[-1] < traces[0] / 4
    assert tracker.tracks[0].r == pytest.approx(5.0, abs=0.01)


def test_extent_is_union_of_observed_segments():
    tracker = LineTracker()
    tracker.update([_line(3.0, 0.0, -1, 1)])
    tracker.update([_line(3.0, 0.0, 0.5, 2.5)])
    tracker.update([_line(3.0, 0.0, 3.0, 4.0)])
    np.testing.assert_allclose(tracker.tracks[0].extent, [[-1, 2.5], [3.0, 4.0]], atol=1e-6)


def test_motion_moves_tracks_and_extent_into_new_frame():
    tracker = LineTracker()
    tracker.update([_line(3.0, 0.0, -1, 1)])  # the wall x = 3, y in [-1, 1]
    tracker.update([], motion=(1.0, 0.5, 0.0))  # sensor moved 1 m towards it, 0.5 m along
    track = tracker.tracks[0]
    assert track.r == pytest.approx(2.0) and track.alpha == pytest.approx(0.0)
    np.testing.assert_allclose(track.extent, [[-1.5, 0.5]])
    tracker.update([], motion=(3.0, 0.0, math.pi))  # past it and turned round: seen from behind
    track = tracker.tracks[0]
    assert track.r == pytest.approx(1.0) and abs(track.alpha) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(track.extent, [[-0.5, 1.5]], atol=1e-9)


def test_bad_params_and_motion_name_the_problem():
    with pytest.raises(ValueError, match="TrackerParams.gate"):
        TrackerParams(gate=0.0)
    with pytest.raises(ValueError, match="TrackerParams.misses"):
        TrackerParams(misses=0)
    with pytest.raises(ValueError, match="motion"):
        LineTracker().update([], motion=(1.0, float("nan"), 0.0))


def test_line_through_the_sensor_keeps_its_track_across_the_normal_flip():
    # A wall passing 1 cm from the sensor: the fit may write it with either normal.
    tracker = LineTracker()
    (wall,) = tracker.update([_line(0.01, 0.4, -2, 2)])
    flipped = _line(0.005, 0.4 - math.pi, -2, 2)  # the same wall, 1.5 cm away, the other normal
    assert tracker.update([flipped]) == [wall]
    track = tracker.tracks[0]
    assert track.r >= 0 and abs(math.remainder(track.alpha - 0.4, math.pi)) < 0.01
    same_normal = abs(math.remainder(track.alpha - 0.4, 2 * math.pi)) < 0.01
    signed_r = track.r if same_normal else -track.r  # in the first scan's normal (0.4 rad)
    assert -0.005 < signed_r < 0.01  # fused between the two sightings, not at 0.005 + 0.01 apart


def test_ids_are_never_reused():
    tracker = LineTracker(TrackerParams(misses=1))
    seen = []
    for k in range(20):
        seen += tracker.update([_line(1.0 + k, 0.1 * k, -1, 1)])  # every scan a new wall, the old one dies
        assert len(tracker.tracks) == 1
    assert seen == sorted(set(seen)) and len(seen) == 20
