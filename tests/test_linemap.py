"""The world-frame line map (mapping.linemap): identity over the synthetic path at trusted
poses, collinear walls, loop re-association, dormant and deleted tracks, free-space carving,
the pose's uncertainty, a snapshot from another thread, and the map of a real log."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from fixtures.world import NoiseModel, Wall, World, paper_world, poses_along_path, simulate_scan
from mapping import extract_lines
from mapping._linemap_kernel import NEAR_ROWS_FROM
from mapping.line import Line, Segment
from mapping.linemap import LineMap, MapLine
from mapping.lineset import LineSet, compose
from mapping.raycast import segment_ranges
from mapping.tracking import TrackerParams
from tests._helpers import REPO

ANGLES = np.deg2rad(np.arange(361) * 0.5)
MIN_POINTS = 15  # lines this long are a wall's, not a fragment


def _line(r: float, alpha: float, *pieces: tuple[float, float], sigma_r: float = 0.01,
          sigma_alpha: float = 0.005) -> Line:
    """A `Line` (r m, alpha rad) observed over ``pieces`` (t0, t1) metres along its direction."""
    n = np.array([math.cos(alpha), math.sin(alpha)])
    d = np.array([-math.sin(alpha), math.cos(alpha)])
    idx = np.arange(10)
    segs = tuple(Segment(start=r * n + t0 * d, end=r * n + t1 * d, indices=idx) for t0, t1 in pieces)
    return Line(r=r, alpha=alpha, indices=idx, start=segs[0].start, end=segs[-1].end,
                covariance=np.diag([sigma_r ** 2, sigma_alpha ** 2]), n_points=10, segments=segs)


def _lines(*lines: Line) -> LineSet:
    return LineSet.from_lines(list(lines))


def _sensor_pose(robot_pose) -> np.ndarray:
    return compose(robot_pose, (0.0, 0.0, -math.pi / 2))


def _wall_of(line: Line, wall_ids: np.ndarray) -> int:
    hit = wall_ids[line.indices]
    hit = hit[hit >= 0]
    return int(np.bincount(hit).argmax()) if hit.size else -1


def _drive(line_map: LineMap, world: World, poses: np.ndarray, seed: int = 5, noise: NoiseModel | None = None):
    """Scans along ``poses`` (robot poses) fed to the map at the true sensor poses; per scan
    the (wall, track id) of each wall's longest line."""
    rng = np.random.default_rng(seed)
    noise = noise if noise is not None else NoiseModel()
    out = []
    for k, pose in enumerate(poses):
        sim = simulate_scan(world, pose, ANGLES, noise, rng)
        lines = extract_lines(sim.ranges, ANGLES, seed=k)
        sensor = _sensor_pose(pose)
        ids = line_map.update(LineSet.from_lines(lines, sim.ranges, ANGLES).transformed(sensor), float(k),
                              origin=sensor, ranges=sim.ranges, angles=ANGLES)
        longest: dict[int, tuple[int, int]] = {}
        for line, track in zip(lines, ids.tolist(), strict=True):
            wall = _wall_of(line, sim.wall_ids)
            if wall >= 0 and line.n_points >= MIN_POINTS and line.n_points > longest.get(wall, (-1, 0))[1]:
                longest[wall] = (track, line.n_points)
        out.append({wall: track for wall, (track, _) in longest.items()})
    return out


def _switches(scans: list[dict[int, int]]) -> tuple[dict[int, int], int]:
    """Per wall the identity switches between consecutive scans that both see it, and the
    number of such consecutive sightings."""
    switches: dict[int, int] = {}
    sightings = 0
    for before, after in zip(scans, scans[1:], strict=False):
        for wall, track in after.items():
            if wall in before:
                sightings += 1
                switches[wall] = switches.get(wall, 0) + (before[wall] != track)
    return switches, sightings


def _see_through(line_map: LineMap, ranges: np.ndarray, sensor, margin: float = 0.15) -> int:
    """Rays of the scan (taken at ``sensor``) that cross a map segment more than ``margin``
    metres in front of their reading."""
    segments = np.concatenate([m.segments for m in line_map.map_lines()] or [np.zeros((0, 2, 2))])
    if len(segments) == 0:
        return 0
    x, y, theta = sensor
    local = (segments - (x, y)) @ np.array([[math.cos(theta), -math.sin(theta)],
                                            [math.sin(theta), math.cos(theta)]])
    along = segment_ranges(ANGLES, local[:, 0], local[:, 1])
    with np.errstate(invalid="ignore"):
        return int(np.count_nonzero((ranges[None, :] - along > margin).any(axis=0)))


def test_identity_over_the_synthetic_path_at_trusted_poses():
    world = paper_world()
    line_map = LineMap()
    scans = _drive(line_map, world, poses_along_path(world, 300))
    switches, sightings = _switches(scans)
    assert sightings > 1000
    # Bar: at most 1 switch per wall per 1000 scans (300 here), a wall kept in >= 99 %.
    assert max(switches.values()) <= 1
    assert 1 - sum(switches.values()) / sightings >= 0.99
    # One track per wall, or close: the map is not a pile of duplicates.
    mapped = line_map.map_lines()
    assert len(mapped) <= len(world.walls) + 3


def test_collinear_walls_far_apart_stay_two_tracks():
    line_map = LineMap(TrackerParams(extent_gap=1.0))
    for _ in range(10):
        ids = line_map.update(_lines(_line(3.0, 0.5, (-6, -3)), _line(3.0, 0.5, (4, 7))))
        assert ids[0] != ids[1]
    assert len(line_map) == 2
    # A segment continuing one within the gap joins it; the other keeps its extent.
    assert line_map.update(_lines(_line(3.0, 0.5, (-2.5, -1))))[0] == ids[0]
    extents = {m.track: m.segments for m in line_map.map_lines()}
    assert len(extents[ids[0]]) == 2 and len(extents[ids[1]]) == 1


def test_parts_of_one_wall_that_meet_become_one_track_the_older_id():
    line_map = LineMap(TrackerParams(extent_gap=0.5))
    for _ in range(4):
        first, second = line_map.update(_lines(_line(3.0, 0.5, (-6, -4)), _line(3.0, 0.5, (-2, 0))))
    assert first != second
    (joined,) = line_map.update(_lines(_line(3.0, 0.5, (-4.2, -1.8))))
    assert joined == min(first, second)
    assert [m.track for m in line_map.map_lines()] == [joined]
    assert line_map.status(max(first, second)) is None


def test_dormant_after_misses_and_back_with_its_id_tentative_deleted():
    params = TrackerParams(hits=3, misses=4)
    line_map = LineMap(params)
    for _ in range(3):
        (wall,) = line_map.update(_lines(_line(2.0, 0.3, (-1, 1))))
    (glimpse,) = line_map.update(_lines(_line(5.0, -1.0, (0, 1))))  # seen once: tentative
    assert line_map.status(wall) == "confirmed" and line_map.status(glimpse) == "tentative"
    for _ in range(params.misses):
        line_map.update(LineSet.empty())
    assert line_map.status(wall) == "dormant"
    assert line_map.status(glimpse) is None  # deleted
    (snapshot,) = line_map.map_lines()
    assert snapshot.track == wall and snapshot.dormant
    assert len(line_map.reference()) == 1  # the registration still sees it
    for _ in range(20):  # a long time away
        line_map.update(LineSet.empty())
    assert line_map.status(wall) == "dormant"
    (again,) = line_map.update(_lines(_line(2.01, 0.302, (0.5, 2))))
    assert again == wall and line_map.status(wall) == "confirmed"
    (fresh,) = line_map.update(_lines(_line(5.0, -1.0, (0, 1))))
    assert fresh > glimpse  # the deleted one's id is not reused


def test_two_lines_of_one_wall_in_a_scan_both_get_its_id():
    line_map = LineMap()
    for _ in range(3):
        (wall,) = line_map.update(_lines(_line(3.0, 0.5, (-3, 3))))
    # An occluder splits the wall into two lines: one takes the track, the other is not a new wall.
    ids = line_map.update(_lines(_line(3.0, 0.5, (-3, -1)), _line(3.005, 0.501, (1, 3))))
    assert ids.tolist() == [wall, wall]
    assert [m.track for m in line_map.map_lines()] == [wall] and len(line_map) == 1


@pytest.mark.parametrize("kernels", ["_linemap_numba", "_linemap_kernel"])
def test_two_lines_of_a_scan_a_step_apart_are_two_tracks_though_the_pose_gate_joins_them(monkeypatch, kernels):
    # A wall with a 15 cm step: both parts gate to the wall's track once the pose's 5 cm are
    # added, but one scan sees them as two lines 15 sigma apart on their own covariances.
    import importlib

    import mapping.linemap

    monkeypatch.setattr(mapping.linemap, "_KERNELS", importlib.import_module(f"mapping.{kernels}"))
    line_map = LineMap()
    for _ in range(3):
        (wall,) = line_map.update(_lines(_line(3.0, 0.5, (-3, -0.5))), origin=(0.0, 0.0, 0.0))
    for _ in range(4):
        ids = line_map.update(_lines(_line(3.0, 0.5, (-3, -0.5)), _line(3.15, 0.5, (0, 3))), origin=(0.0, 0.0, 0.0))
        assert ids[0] == wall and ids[1] != wall
    tracks = {m.track: m for m in line_map.map_lines()}
    assert set(tracks) == {wall, int(ids[1])}
    assert tracks[wall].r == pytest.approx(3.0, abs=0.01) and tracks[int(ids[1])].r == pytest.approx(3.15, abs=0.01)


def test_update_in_place_unless_a_reader_holds_the_state():
    line_map = LineMap(TrackerParams(hits=1))
    for k in range(3):  # a wall seen again, and a new wall each scan (births)
        line_map.update(_lines(_line(3.0, 0.5, (-3, 3)), _line(2.0 + k, 1.5 + 0.3 * k, (-1, 1))))
    held = line_map._state
    before = [a.copy() for a in held.arrays()]
    line_map.map_lines()  # a reader holds this state: the next update must not change it
    line_map.update(_lines(_line(3.0, 0.5, (-3, 3)), _line(9.0, -1.0, (0, 1))))
    assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(held.arrays(), before, strict=True))
    assert len(line_map) == len(held.ids) + 1 == 5
    buffers = line_map._state.buffers
    line_map.update(_lines(_line(3.0, 0.5, (-3, 3))))  # no reader, no birth: the same buffers
    assert line_map._state.buffers[0] is buffers[0] and line_map._state.buffers[1] is buffers[1]


def test_compile_kernels_compiles_every_entry_point():
    # In a fresh process (this one has run the kernels already): the warm-up alone reaches
    # every kernel mapping.linemap and mapping.lineset call.
    import inspect
    import re
    import subprocess
    import sys

    import mapping.linemap
    import mapping.lineset

    def called(module) -> list[str]:
        return sorted(set(re.findall(r"_kernels\(\)\.(\w+)\(", inspect.getsource(module))))

    entry_points = {"_linemap_numba": called(mapping.linemap), "_lineset_numba": called(mapping.lineset)}
    assert {"update_map", "mapped_lines"} <= set(entry_points["_linemap_numba"])
    assert {"scan_points", "transform"} <= set(entry_points["_lineset_numba"])
    code = ("import importlib; from mapping.linemap import compile_kernels; compile_kernels(); "
            f"print(' '.join(m + '.' + n for m, names in {entry_points!r}.items() for n in names "
            "if not getattr(importlib.import_module('mapping.' + m), n).signatures))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == ""  # no entry point left uncompiled


def test_ids_are_never_reused():
    line_map = LineMap(TrackerParams(misses=1))
    seen = []
    for k in range(30):
        seen += line_map.update(_lines(_line(1.0 + k, 0.1 * k, (-1, 1)))).tolist()  # a new wall each scan
    assert seen == sorted(set(seen)) and len(seen) == 30


def test_loop_reassociation_gives_the_old_ids_back():
    world = paper_world()
    poses = poses_along_path(world, 150)
    line_map = LineMap(TrackerParams(misses=3))
    out = _drive(line_map, world, poses)
    first_pass = {track for scan in out for track in scan.values()}
    mapped = len(line_map.map_lines())
    assert any(m.dormant for m in line_map.map_lines())  # walls left behind went dormant
    back = _drive(line_map, world, poses[::-1][::2], seed=6)  # the way back
    back_ids = {track for scan in back for track in scan.values()}
    assert len(back_ids & first_pass) >= len(first_pass) - 2  # the walls got their old ids back
    # A part of a wall the first pass did not see starts a track of its own, which merges
    # into the old one (the older id) once their extents meet: nothing is left duplicated.
    assert all(line_map.status(track) is None for track in back_ids - first_pass)
    assert len(line_map.map_lines()) <= mapped


def _door_world(door_open: bool, occluder: bool = False) -> World:
    walls = [Wall(1, (-4.0, 3.0), (-0.6, 3.0)), Wall(2, (0.6, 3.0), (4.0, 3.0)), Wall(4, (-6.0, 8.0), (6.0, 8.0))]
    if not door_open:
        walls.append(Wall(3, (-0.6, 3.0), (0.6, 3.0)))
    if occluder:
        walls.append(Wall(5, (-1.0, 1.5), (0.0, 1.5)))
    return World(walls=tuple(walls), path=np.array([[0.0, 0.0], [0.0, 1.0]]))


def _scan_at_origin(line_map: LineMap, world: World, n: int, rng) -> np.ndarray:
    robot = np.array([0.0, 0.0, math.pi / 2])  # facing +y: the sensor frame is the world frame
    sensor = _sensor_pose(robot)
    for k in range(n):
        sim = simulate_scan(world, robot, ANGLES, NoiseModel(spurious_fraction=0.0), rng)
        lines = extract_lines(sim.ranges, ANGLES, seed=k)
        line_map.update(LineSet.from_lines(lines, sim.ranges, ANGLES).transformed(sensor), float(k),
                        origin=sensor, ranges=sim.ranges, angles=ANGLES)
    return sim.ranges


def test_a_door_opened_is_carved_out_of_the_map():
    rng = np.random.default_rng(1)
    line_map = LineMap()
    _scan_at_origin(line_map, _door_world(door_open=False), 5, rng)
    (front,) = [m for m in line_map.map_lines() if abs(m.r - 3.0) < 0.05]
    assert front.segments[:, :, 0].min() < -3.5 and front.segments[:, :, 0].max() > 3.5  # the door is wall
    ranges = _scan_at_origin(line_map, _door_world(door_open=True), 1, rng)
    assert _see_through(line_map, ranges, (0.0, 0.0, 0.0)) == 0
    (front,) = [m for m in line_map.map_lines() if abs(m.r - 3.0) < 0.05]
    xs = np.sort(front.segments[:, :, 0], axis=1)
    assert not ((xs[:, 0] < -0.3) & (xs[:, 1] > 0.3)).any()  # nothing spans the doorway
    assert xs[:, 0].min() < -3.5 and xs[:, 1].max() > 3.5  # the wall either side stays


def test_the_wall_behind_a_removed_occluder_is_completed_and_the_occluder_carved():
    rng = np.random.default_rng(2)
    line_map = LineMap()
    _scan_at_origin(line_map, _door_world(door_open=False, occluder=True), 5, rng)
    occluder = [m.track for m in line_map.map_lines() if abs(m.r - 1.5) < 0.05]
    assert len(occluder) == 1
    ranges = _scan_at_origin(line_map, _door_world(door_open=False), 3, rng)
    assert _see_through(line_map, ranges, (0.0, 0.0, 0.0)) == 0
    left = {m.track: m for m in line_map.map_lines()}
    assert occluder[0] not in left or len(left[occluder[0]].segments) == 0
    (front,) = [m for m in left.values() if abs(m.r - 3.0) < 0.05]
    xs = np.sort(front.segments[:, :, 0], axis=1)
    assert len(front.segments) == 1 and xs[0, 0] < -3.5 and xs[0, 1] > 3.5  # seen whole now


@pytest.mark.parametrize("kernels", ["_linemap_numba", "_linemap_kernel"])
def test_two_rows_seen_through_in_one_scan_are_both_carved(monkeypatch, kernels):
    # Two walls, a hole in each, seen through in one scan from a sensor away from the world
    # origin (so a cut's position along a wall, metres, is far from the scan's bearings):
    # each wall loses its hole, whichever row is carved first.
    import importlib

    import mapping.linemap

    monkeypatch.setattr(mapping.linemap, "_KERNELS", importlib.import_module(f"mapping.{kernels}"))
    sensor = (10.0, 6.0, 0.0)
    # Sensor frame: wall A along y = 3 (x in [-4, 4], a door at |x| < 0.5), wall B along
    # x = 2 (y in [0.2, 1.2], a hole at y in [0.5, 0.8]); world = sensor frame + (10, 6).
    front = _line(9.0, math.pi / 2, (-14.0, -6.0))  # t = -x (world)
    side = _line(12.0, 0.0, (6.2, 7.2))  # t = y (world)
    sin_a, cos_a = np.sin(ANGLES), np.cos(ANGLES)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_front, y_side = 3.0 * cos_a / sin_a, 2.0 * sin_a / cos_a
        ranges = np.where(np.abs(x_front) <= 4.0, 3.0 / sin_a, np.nan)
        ranges = np.where((cos_a > 0) & (y_side >= 0.2) & (y_side <= 1.2), 2.0 / cos_a, ranges)
        holed = np.where((np.abs(x_front) < 0.5) | ((cos_a > 0) & (y_side > 0.5) & (y_side < 0.8)), 9.0, ranges)
    for order in ((front, side), (side, front)):
        line_map = LineMap(TrackerParams(hits=1))
        for k in range(3):
            line_map.update(_lines(*order), float(k), origin=sensor, ranges=ranges, angles=ANGLES)
        assert _see_through(line_map, holed, sensor) > 10  # both holes are still wall
        line_map.update(LineSet.empty(), 3.0, origin=sensor, ranges=holed, angles=ANGLES)
        assert _see_through(line_map, holed, sensor) == 0
        walls = {round(m.r): np.sort(m.segments @ np.array([-math.sin(m.alpha), math.cos(m.alpha)]), axis=1)
                 for m in line_map.map_lines()}
        assert set(walls) == {9, 12}
        for r, (hole_lo, hole_hi), (end_lo, end_hi) in ((9, (-10.4, -9.6), (-14.0, -6.0)),
                                                       (12, (6.55, 6.75), (6.2, 7.2))):
            t = walls[r]
            assert not ((t[:, 0] < hole_lo) & (t[:, 1] > hole_hi)).any()  # nothing spans the hole
            assert t[:, 0].min() < end_lo + 0.1 and t[:, 1].max() > end_hi - 0.1  # the wall either side stays


def test_pose_covariance_is_propagated_into_the_world_lines():
    from mapping._linemap_kernel import add_pose_term
    rng = np.random.default_rng(3)
    alpha = rng.uniform(-math.pi, math.pi, 5)
    origin = np.array([2.0, -3.0, 0.4])
    sensor_lines = LineSet(rng.uniform(1, 5, 5), alpha, np.zeros((5, 2, 2)), np.zeros((0, 2, 2)),
                           np.zeros(0, np.intp), np.zeros((0, 2)), np.zeros(0, np.intp), np.zeros(5, np.intp))
    world = sensor_lines.transformed(origin)
    # Finite differences of the world (r, alpha) in the pose.
    jac = np.zeros((5, 2, 3))
    eps = 1e-6
    for k in range(3):
        step = np.zeros(3)
        step[k] = eps
        hi, lo = sensor_lines.transformed(origin + step), sensor_lines.transformed(origin - step)
        jac[:, 0, k] = (hi.r - lo.r) / (2 * eps)
        jac[:, 1, k] = np.remainder(hi.alpha - lo.alpha + math.pi, 2 * math.pi) - math.pi
        jac[:, 1, k] /= 2 * eps
    pose_cov = np.diag([0.04, 0.01, 0.003]) + 0.001
    expected = jac @ pose_cov @ np.swapaxes(jac, 1, 2)
    np.testing.assert_allclose(add_pose_term(np.zeros((5, 2, 2)), world.alpha, *origin[:2], pose_cov), expected,
                               atol=1e-8)
    # A large pose covariance widens the gate: a line 30 cm off joins the track.
    for pose_covariance, joins in ((None, False), (np.diag([0.1 ** 2, 0.1 ** 2, 0.01 ** 2]), True)):
        line_map = LineMap()
        (wall,) = line_map.update(_lines(_line(3.0, 0.2, (-1, 1))), origin=(0, 0, 0))
        (again,) = line_map.update(_lines(_line(3.3, 0.2, (-1, 1))), origin=(0, 0, 0),
                                   pose_covariance=pose_covariance)
        assert (again == wall) == joins


def test_reference_near_keeps_the_tracks_within_the_radius():
    line_map = LineMap(TrackerParams(hits=1))
    ids = line_map.update(_lines(_line(2.0, 0.0, (-1, 1)), _line(40.0, 0.0, (-1, 1)), _line(3.0, math.pi / 2, (-1, 1))))
    assert len(line_map.reference()) == 3
    near = line_map.reference(near=(0.0, 0.0), radius=5.0)
    assert sorted(near.r.tolist()) == [2.0, 3.0]
    assert len(near.segments) == 2 and set(near.segment_line.tolist()) == {0, 1}
    assert len(ids) == 3


def test_bad_input_names_the_problem():
    line_map = LineMap()
    with pytest.raises(ValueError, match="origin"):
        line_map.update(LineSet.empty(), origin=(0.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match="pose_covariance"):
        line_map.update(LineSet.empty(), origin=(0, 0, 0), pose_covariance=np.eye(2))
    with pytest.raises(ValueError, match="pose_covariance needs origin"):
        line_map.update(LineSet.empty(), pose_covariance=np.eye(3))
    with pytest.raises(ValueError, match="ranges and angles"):
        line_map.update(LineSet.empty(), origin=(0, 0, 0), ranges=np.ones(3))
    with pytest.raises(ValueError, match="same shape"):
        line_map.update(LineSet.empty(), origin=(0, 0, 0), ranges=np.ones(3), angles=np.ones(4))
    with pytest.raises(ValueError, match="radius"):
        line_map.reference(near=(0, 0))
    with pytest.raises(ValueError, match="TrackerParams.carve_min_rays"):
        TrackerParams(carve_min_rays=0)
    with pytest.raises(ValueError, match="TrackerParams.map_process_offset"):
        TrackerParams(map_process_offset=-1.0)
    with pytest.raises(ValueError, match="params must be a TrackerParams"):
        LineMap(params=object())


def _consistent(snapshot: list[MapLine]) -> bool:
    """Every segment of a snapshot lies on its own line: r, alpha and extents of one state."""
    for m in snapshot:
        n = np.array([math.cos(m.alpha), math.sin(m.alpha)])
        if m.segments.size and np.abs(m.segments @ n - m.r).max() > 1e-6:
            return False
    return True


def test_snapshot_from_another_thread_while_updating():
    world = paper_world()
    poses = poses_along_path(world, 40)
    rng = np.random.default_rng(4)
    scans = []
    for k, pose in enumerate(poses):
        sim = simulate_scan(world, pose, ANGLES, NoiseModel(), rng)
        sensor = _sensor_pose(pose)
        scans.append((LineSet.from_lines(extract_lines(sim.ranges, ANGLES, seed=k), sim.ranges, ANGLES)
                      .transformed(sensor), sensor, sim.ranges))
    line_map = LineMap()
    started = threading.Event()  # the map has its first lines
    reading = threading.Event()  # the reader has taken a snapshot: the updates go on meanwhile
    done = threading.Event()
    taken: list[int] = []
    bad: list[list[MapLine]] = []

    def reader() -> None:
        started.wait()
        while True:
            snapshot = line_map.map_lines()
            taken.append(len(snapshot))
            if not _consistent(snapshot):
                bad.append(snapshot)
            reading.set()
            if done.is_set():
                break

    thread = threading.Thread(target=reader)
    thread.start()
    try:
        for k, (lines, sensor, ranges) in enumerate(scans):
            line_map.update(lines, float(k), origin=sensor, ranges=ranges, angles=ANGLES)
            if k == 4:
                started.set()
                assert reading.wait(timeout=60)
    finally:
        started.set()
        done.set()
        thread.join(timeout=60)
    assert not thread.is_alive()
    assert len(taken) >= 2 and max(taken) > 0 and not bad
    assert _consistent(line_map.map_lines())


def test_intel_lab_map_at_corrected_poses_reassociates(shared_data):
    from mapping.carmen import read_carmen
    line_map = LineMap()
    scans = list(read_carmen(shared_data / "intel-lab.clf.gz"))
    half = len(scans) // 2
    born_at: dict[int, int] = {}
    sightings = []  # (scan, born at) of every long line
    counts, positions = [], []
    for k, scan in enumerate(scans):
        sensor = _sensor_pose(scan.pose)
        positions.append(sensor[:2])
        lines = extract_lines(scan.ranges, scan.angles, seed=k)
        ids = line_map.update(LineSet.from_lines(lines, scan.ranges, scan.angles).transformed(sensor),
                              scan.timestamp, origin=sensor, ranges=scan.ranges, angles=scan.angles)
        for track, line in zip(ids.tolist(), lines, strict=True):
            born_at.setdefault(track, k)
            if line.n_points >= MIN_POINTS:
                sightings.append((k, born_at[track]))
        counts.append(len(line_map))
    # Sublinear growth: the second half, much of it a revisit, adds fewer tracks than the first made.
    assert counts[-1] - counts[half - 1] < 0.8 * counts[half - 1]
    # Where the second half comes back within 0.5 m of a first-half pose, most of its walls
    # are first-half tracks (measured: 0.74; 0.61 with the poses taken as exact).
    positions = np.array(positions)
    revisit = {k for k in range(half, len(scans))
               if np.hypot(*(positions[:half] - positions[k]).T).min() < 0.5}
    assert len(revisit) > 100
    old = [born < half for k, born in sightings if k in revisit]
    assert np.mean(old) > 0.65


def test_compiled_and_interpreted_kernels_agree(monkeypatch):
    # The kernels run as plain Python where numba is missing: the same map, id for id.
    import mapping.linemap
    import mapping.lineset
    from mapping import _linemap_kernel, _linemap_numba, _lineset_kernel, _lineset_numba

    world = paper_world()
    rng = np.random.default_rng(5)
    scans = []
    for k, pose in enumerate(poses_along_path(world, 150)[:40]):
        sim = simulate_scan(world, pose, ANGLES, NoiseModel(), rng)
        scans.append((extract_lines(sim.ranges, ANGLES, seed=k), sim.ranges, _sensor_pose(pose)))
    runs = {}
    for name, kernels in (("compiled", (_linemap_numba, _lineset_numba)),
                          ("interpreted", (_linemap_kernel, _lineset_kernel))):
        monkeypatch.setattr(mapping.linemap, "_KERNELS", kernels[0])
        monkeypatch.setattr(mapping.lineset, "_KERNELS", kernels[1])
        line_map = LineMap(TrackerParams(misses=3))
        ids = []
        for k, (lines, ranges, sensor) in enumerate(scans):
            world_lines = LineSet.from_lines(lines, ranges, ANGLES).transformed(sensor)
            ids.append(line_map.update(world_lines, float(k), origin=sensor, ranges=ranges, angles=ANGLES).tolist())
        runs[name] = ids, line_map.map_lines(), world_lines
    (ids_c, map_c, last_c), (ids_i, map_i, last_i) = runs["compiled"], runs["interpreted"]
    assert ids_c == ids_i
    assert len(map_c) == len(map_i) > 5
    for a, b in zip(map_c, map_i, strict=True):
        assert (a.track, a.hits, a.dormant) == (b.track, b.hits, b.dormant)
        np.testing.assert_allclose([a.r, a.alpha], [b.r, b.alpha], rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.segments, b.segments, rtol=0, atol=1e-12)
    for field in ("r", "alpha", "covariance", "segments", "points"):
        np.testing.assert_allclose(getattr(last_c, field), getattr(last_i, field), rtol=0, atol=1e-12)


def test_transformed_is_the_rigid_motion_with_the_covariance_propagated():
    rng = np.random.default_rng(4)
    n = 40
    r = rng.uniform(0.0, 3.0, n)  # short normals: some turn negative and flip
    alpha = rng.uniform(-math.pi, math.pi, n)
    a = rng.normal(size=(n, 2, 2))
    cov = a @ np.swapaxes(a, 1, 2) * 1e-3
    segs = rng.uniform(-5, 5, (n, 2, 2))
    points = rng.uniform(-5, 5, (3 * n, 2))
    lines = LineSet(r, alpha, cov, segs, np.arange(n), points, np.repeat(np.arange(n), 3), np.full(n, 3))
    x, y, theta = 1.5, -2.0, 2.5
    moved = lines.transformed((x, y, theta))
    # The matrix form: alpha' = alpha + theta, r' = r + t . n', J = [[1, t . d'], [0, 1]]
    # (its first row negated where r' < 0, written with the opposite normal).
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    a2 = alpha + theta
    r2 = r + x * np.cos(a2) + y * np.sin(a2)
    jac = np.zeros((n, 2, 2))
    jac[:, 0, 0], jac[:, 0, 1], jac[:, 1, 1] = 1.0, -x * np.sin(a2) + y * np.cos(a2), 1.0
    flip = r2 < 0
    assert 0 < flip.sum() < n
    jac[flip, 0] *= -1.0
    np.testing.assert_allclose(moved.r, np.abs(r2), atol=1e-12)
    np.testing.assert_allclose(moved.alpha, np.angle(np.exp(1j * np.where(flip, a2 + math.pi, a2))), atol=1e-12)
    assert np.all((moved.alpha > -math.pi) & (moved.alpha <= math.pi))
    np.testing.assert_allclose(moved.covariance, jac @ cov @ np.swapaxes(jac, 1, 2), atol=1e-15)
    np.testing.assert_allclose(moved.segments, segs @ rot.T + (x, y), atol=1e-12)
    np.testing.assert_allclose(moved.points, points @ rot.T + (x, y), atol=1e-12)
    assert moved.segment_line is lines.segment_line and moved.point_line is lines.point_line


def test_from_lines_with_a_reading_outside_the_scan_says_so():
    line = _line(3.0, 0.5, (-1, 1))  # readings 0..9
    with pytest.raises(IndexError, match="outside the scan"):
        LineSet.from_lines([line], np.ones(5), np.linspace(0.0, 1.0, 5))
    points = LineSet.from_lines([line], np.full(10, 2.0), np.zeros(10)).points
    assert np.allclose(points, [[2.0, 0.0]] * 10)


def test_the_map_runs_interpreted_until_compile_kernels_then_compiled_without_a_new_compile():
    # In a fresh process: before compile_kernels no scan waits for numba (the interpreted
    # kernels run); after it the compiled ones take over the same map mid-stream, with the
    # signatures the warm-up compiled (no compile on a scan) and the same ids as all-compiled.
    import subprocess
    import sys

    code = """
import numpy as np, mapping.linemap as lm, mapping.lineset as ls
from mapping import _linemap_numba, _linemap_kernel, _lineset_numba, extract_lines
def sig_counts():
    return (len(_linemap_numba.update_map.signatures), len(_linemap_numba.mapped_lines.signatures),
            len(_lineset_numba.scan_points.signatures))
from mapping.lineset import LineSet, compose
from mapping.tracking import TrackerParams
from fixtures.world import paper_world, poses_along_path, simulate_scan, NoiseModel
angles = np.deg2rad(np.arange(361) * 0.5)
angles.setflags(write=False)  # a driver scan's arrays are read-only, the warm-up's are not
world = paper_world(); rng = np.random.default_rng(3); scans = []
for k, pose in enumerate(poses_along_path(world, 150)[:30]):
    sim = simulate_scan(world, pose, angles, NoiseModel(), rng)
    sim.ranges.setflags(write=False)
    scans.append((extract_lines(sim.ranges, angles, seed=k), sim.ranges, compose(pose, (0, 0, -np.pi / 2))))
def run(switch_at):
    line_map, ids, kinds = lm.LineMap(TrackerParams(misses=3)), [], []
    for k, (lines, ranges, sensor) in enumerate(scans):
        if k == switch_at:
            assert lm.compile_kernels()
            counts = sig_counts()
        kinds.append(lm._kernels() is _linemap_numba)
        world_lines = LineSet.from_lines(lines, ranges, angles).transformed(sensor)
        ids.append(line_map.update(world_lines, float(k), origin=sensor, ranges=ranges, angles=angles).tolist())
        line_map.reference()
    after = sig_counts()
    return ids, kinds, counts, after
ids_switched, kinds, counts, after = run(12)
assert kinds == [False] * 12 + [True] * 18, kinds
assert counts == after, (counts, after)
ids_compiled, kinds, _, _ = run(0)
assert all(kinds) and ids_switched == ids_compiled
print("ok")
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-3000:]


def _carve_scene(rng, angles: np.ndarray, n_rows: int):
    """A random scene for `carve`: a sensor pose, ``n_rows`` mapped rows near it (1-4 extent
    intervals each, some rows behind others), and a scan of them with doors: runs of 1-40
    beams that read further than the nearest row, several starting or ending at a multiple
    of 32 beams, plus no-returns (NaN, inf) and clutter in front."""
    ox, oy, theta = rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-math.pi, math.pi)
    alpha = rng.uniform(-math.pi, math.pi, n_rows)
    tc, ts = np.cos(alpha), np.sin(alpha)
    offset = rng.choice([-1.0, 1.0], n_rows) * rng.uniform(0.3, 7.0, n_rows)  # the sensor's distance to the line
    r = ox * tc + oy * ts + offset
    t_o = -ox * ts + oy * tc
    width = 5
    ext = np.full((n_rows, width, 2), np.nan)
    ext_n = rng.integers(1, width, n_rows)
    for j in range(n_rows):
        ends = np.sort(rng.uniform(-8.0, 8.0, 2 * ext_n[j])) + t_o[j]
        ext[j, :ext_n[j]] = ends.reshape(-1, 2)
    cov = np.zeros((n_rows, 2, 2))
    cov[:, 0, 0], cov[:, 1, 1] = rng.uniform(1e-6, 1e-5, n_rows), rng.uniform(1e-8, 1e-6, n_rows)
    cov[:, 0, 1] = cov[:, 1, 0] = 0.5 * np.sqrt(cov[:, 0, 0] * cov[:, 1, 1]) * rng.uniform(-1, 1, n_rows)
    # Ray cast: each beam's range to the nearest extent interval in front of the sensor.
    ux, uy = np.cos(angles + theta), np.sin(angles + theta)
    with np.errstate(divide="ignore", invalid="ignore"):
        nu = tc[:, None] * ux + ts[:, None] * uy  # (rows, beams)
        dist = offset[:, None] / nu
        t = t_o[:, None] + dist * (-ts[:, None] * ux + tc[:, None] * uy)
        inside = np.zeros_like(dist, dtype=bool)
        for e in range(width):
            inside |= (t > ext[:, e, 0, None]) & (t < ext[:, e, 1, None])
        hit = np.where((dist > 0) & inside, dist, np.inf).min(axis=0)
    ranges = np.where(np.isfinite(hit), hit, 12.0)
    for _ in range(6):  # doors: this many beams see beyond the nearest row
        length = int(rng.integers(1, 41))
        start = int(rng.choice([rng.integers(0, angles.size), 32 * rng.integers(0, angles.size // 32 + 1) - length,
                                32 * rng.integers(0, angles.size // 32 + 1) + rng.integers(-1, 2)]))
        door = slice(max(start, 0), max(start + length, 0))
        ranges[door] += rng.uniform(0.5, 4.0) if rng.random() < 0.5 else rng.uniform(0.03, 0.1)  # far, or about the margin
    ranges[rng.random(angles.size) < 0.05] = np.nan
    ranges[rng.random(angles.size) < 0.02] = np.inf
    clutter = rng.random(angles.size) < 0.05
    ranges[clutter] *= rng.uniform(0.2, 0.9, clutter.sum())
    mapped = rng.random(n_rows) < 0.9
    return ranges, (ox, oy, theta, r, alpha, tc, ts, cov, ext, ext_n, mapped)


@pytest.mark.parametrize("kernels", ["_linemap_numba", "_linemap_kernel"])
def test_carve_by_runs_of_beams_cuts_what_carve_beam_by_beam_cuts(kernels):
    # `carve` passes over a run of beams whose readings all end short of a row's line: the
    # same cuts, bit for bit, as looking at every beam (block 0), whatever the runs' length,
    # on 0.5- and 1-degree scans and a full turn (bearings across +-pi), with doors at and
    # across the runs' edges.
    import importlib

    carve = importlib.import_module(f"mapping.{kernels}").carve
    rng = np.random.default_rng(18)
    scans = (ANGLES - math.pi / 2, np.deg2rad(np.arange(181) - 90.0), np.deg2rad(np.arange(360) - 180.0))
    cuts, rows_cut = 0, 0
    for scene in range(12 if kernels == "_linemap_numba" else 3):
        angles = scans[scene % 3]
        ranges, (ox, oy, theta, r, alpha, tc, ts, cov, ext, ext_n, mapped) = _carve_scene(rng, angles, 60)
        for min_rays in (1, 3):
            args = (ranges, angles, ox, oy, theta, r, alpha, tc, ts, cov, ext, ext_n, _hulls(ext, ext_n), mapped, 0.01,
                    3.0, 1e-6, 1e-7, min_rays)
            beam_by_beam = carve(*args, 0)
            for block in (1, 3, 8, 32, 400):
                blocked = carve(*args, block)
                for a, b in zip(beam_by_beam, blocked, strict=True):
                    assert a.dtype == b.dtype and np.array_equal(a, b), (scene, min_rays, block)
            cuts += beam_by_beam[0].size
            rows_cut += np.unique(beam_by_beam[0]).size
    assert cuts > 100 and rows_cut > 10  # the scenes do carve


@pytest.mark.parametrize("kernels", ["_linemap_numba", "_linemap_kernel"])
def test_first_at_least_is_searchsorted(kernels):
    # The bearing window's index lookup: np.searchsorted's answer on even and uneven beams,
    # for values between, on and beyond the beams' angles.
    import importlib

    first_at_least = importlib.import_module(f"mapping.{kernels}").first_at_least
    rng = np.random.default_rng(3)
    even = ANGLES - math.pi / 2
    uneven = np.sort(rng.uniform(-2.0, 2.0, 200))
    for angles in (even, uneven, even[:1]):
        per_rad = (angles.size - 1) / (angles[-1] - angles[0]) if angles.size > 1 else 0.0
        values = np.concatenate((rng.uniform(angles[0] - 1.0, angles[-1] + 1.0, 300), angles, angles + 1e-15,
                                 angles - 1e-15, [-math.inf, math.inf, math.nan]))
        for value in values:
            assert first_at_least(angles, value, per_rad) == np.searchsorted(angles, value), value


def _hulls(ext: np.ndarray, ext_n: np.ndarray) -> np.ndarray:
    """(T, 2) each row's (first, last) extent end, NaN with no extent: the hull buffer's
    values, computed here in numpy (not by the kernels under test)."""
    hull = np.full((ext_n.size, 2), np.nan)
    live = ext_n > 0
    hull[live, 0] = ext[live, 0, 0]
    hull[live, 1] = ext[np.flatnonzero(live), ext_n[live] - 1, 1]
    return hull


def _random_map(rng, n_rows: int = 300, width: int = 4):
    """Rows of a building's walls (four directions, a few degrees off), many collinear and
    apart, some with no extent: r, alpha, cos, sin, cov, ext, ext_n."""
    alpha = rng.choice([0.0, 0.5 * math.pi, math.pi, -0.5 * math.pi], n_rows) + rng.normal(0, 0.03, n_rows)
    alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
    r = rng.choice([0.05, 1.0, 2.5, 4.0], n_rows) + rng.normal(0, 0.05, n_rows)
    cov = np.zeros((n_rows, 2, 2))
    cov[:, 0, 0] = rng.uniform(1e-4, 4e-3, n_rows)
    cov[:, 1, 1] = rng.uniform(1e-5, 4e-4, n_rows)
    cov[:, 0, 1] = cov[:, 1, 0] = 0.5 * np.sqrt(cov[:, 0, 0] * cov[:, 1, 1]) * rng.uniform(-1, 1, n_rows)
    ext = np.full((n_rows, width, 2), np.nan)
    ext_n = rng.integers(0, width + 1, n_rows).astype(np.intp)
    for j in range(n_rows):
        ends = np.sort(rng.uniform(-12, 12, 2 * ext_n[j]))
        ext[j, :ext_n[j]] = ends.reshape(-1, 2)
    return r, alpha, np.cos(alpha), np.sin(alpha), cov, ext, ext_n


@pytest.mark.parametrize("kernels", ["_linemap_numba", "_linemap_kernel"])
def test_the_gating_and_merge_search_find_what_a_pair_by_pair_check_finds(kernels):
    # The searches' cheap rejections (bounds of d2, a line's bounding circle against a row's
    # hull) must reject only pairs the full test rejects, and the pairs come in the order of
    # a loop over lines (or the rows given), then rows. Lines are placed off rows' extents
    # by about the gap, in both directions, so the hull tests decide many pairs.
    import importlib


    k = importlib.import_module(f"mapping.{kernels}")
    rng = np.random.default_rng(3)
    gate, gap = 13.8, 0.3
    r, alpha, tc, ts, cov, ext, ext_n = _random_map(rng)
    live = np.flatnonzero(ext_n > 0)
    n_lines = 12
    line_r, line_a = np.empty(n_lines), np.empty(n_lines)
    line_cov = np.tile(np.diag([2e-4, 5e-5]), (n_lines, 1, 1))
    segs, owner = [], []
    for i in range(n_lines):
        j = rng.choice(live)
        line_r[i], line_a[i] = r[j] + rng.normal(0, 0.01), alpha[j] + rng.normal(0, 0.003)
        n, d = np.array([math.cos(line_a[i]), math.sin(line_a[i])]), np.array([-math.sin(line_a[i]), math.cos(line_a[i])])
        for _ in range(rng.integers(1, 4)):
            edge = ext[j, rng.integers(ext_n[j]), rng.integers(2)]
            off = rng.choice([-1, 1]) * gap * rng.uniform(0.8, 1.2)
            t0 = edge + off
            t1 = t0 + np.sign(off) * rng.uniform(0.2, 2.0)
            segs.append((line_r[i] * n + t0 * d, line_r[i] * n + t1 * d))
            owner.append(i)
    segs = np.array(segs)
    seg_start = np.searchsorted(np.array(owner), np.arange(n_lines + 1))

    expected = _pairs_by_brute_force(line_r, line_a, line_cov, segs, seg_start, r, alpha, tc, ts, cov, ext, ext_n,
                                     gate, gap)
    li, rows, cost = k.gate_pairs(line_r, line_a, line_cov, segs, seg_start, r, alpha, tc, ts, cov, ext, ext_n,
                                  _hulls(ext, ext_n), gate, gap)
    assert len(expected) >= 10
    assert list(zip(li.tolist(), rows.tolist(), cost.tolist(), strict=True)) == expected

    queries = np.unique(np.concatenate((rows, rng.choice(live, 20))))[::-1].copy()  # not sorted
    expected = _merge_pairs_by_brute_force(queries, r, alpha, tc, ts, cov, ext, ext_n, gate, gap)
    first, second, cost = k.merge_pairs(queries, r, alpha, tc, ts, cov, ext, ext_n, _hulls(ext, ext_n), gate, gap)
    assert len(expected) >= 10
    assert list(zip(first.tolist(), second.tolist(), cost.tolist(), strict=True)) == expected


@pytest.mark.parametrize("kernels", ["_linemap_numba", "_linemap_kernel"])
def test_compact_moves_the_rows_left_up_whole(kernels):
    # Each row left is moved whole (its extent's NaN tail too) and in order, as a boolean
    # selection of every buffer would; the buffers past the rows left are not read.
    import importlib

    k = importlib.import_module(f"mapping.{kernels}")
    rng = np.random.default_rng(4)
    r, alpha, _, _, cov, ext, ext_n = _random_map(rng, n_rows=200, width=5)
    t = 180  # the buffers hold 20 rows of room
    ids = np.arange(200, dtype=np.int64) * 3
    hits, misses = rng.integers(0, 9, 200), rng.integers(0, 9, 200)
    status, last_seen = rng.integers(0, 3, 200).astype(np.int8), rng.uniform(0, 9, 200)
    buffers = [ids, r, alpha, cov, ext, ext_n, hits, misses, status, last_seen, _hulls(ext, ext_n)]
    keep = ext_n[:t] > 0
    expected = [b[:t][keep].copy() for b in buffers]
    assert 0 < keep.sum() < t and not keep[0]
    left = k.compact(*buffers, t)
    assert left == keep.sum()
    for got, want in zip(buffers, expected, strict=True):
        assert np.array_equal(got[:left], want, equal_nan=True)


@pytest.mark.parametrize("kernels", ["_linemap_numba", "_linemap_kernel"])
def test_carve_passes_over_only_the_rows_beyond_the_longest_reading(kernels):
    # `carve` skips a row out of the longest reading's reach: a row whose line is 0.1 m short
    # of that reading, seen through by it and its neighbours, is still cut; rows at and just
    # beyond it are not.
    import importlib

    carve = importlib.import_module(f"mapping.{kernels}").carve
    angles = ANGLES - math.pi / 2
    ox, oy, theta = 1.0, 2.0, 0.3
    k0 = 200
    bearing = angles[k0] + theta
    longest = 8.0
    ranges = np.full(angles.size, 3.0)
    ranges[k0 - 4:k0 + 5] = longest
    rows = []
    for distance in (longest - 0.1, longest, longest + 0.01, longest + 3.0):
        n = np.array([math.cos(bearing), math.sin(bearing)])
        r = float(n @ (ox, oy)) + distance
        rows.append((r, bearing))
    r = np.array([a for a, _ in rows])
    alpha = np.array([b for _, b in rows])
    tc, ts = np.cos(alpha), np.sin(alpha)
    t_o = -ox * ts + oy * tc
    ext = np.full((len(rows), 2, 2), np.nan)
    ext[:, 0, 0], ext[:, 0, 1] = t_o - 2.0, t_o + 2.0
    ext_n = np.ones(len(rows), np.intp)
    cov = np.tile(np.diag([1e-6, 1e-8]), (len(rows), 1, 1))
    mapped = np.ones(len(rows), bool)
    cut_rows, lo, hi = carve(ranges, angles, ox, oy, theta, r, alpha, tc, ts, cov, ext, ext_n, _hulls(ext, ext_n),
                             mapped, 0.01, 3.0, 1e-6, 1e-7, 3, 32)
    assert set(cut_rows.tolist()) == {0}
    assert cut_rows.size >= 3 and (lo < hi).all()


@pytest.mark.parametrize("kernels", ["_linemap_numba", "_linemap_kernel"])
def test_the_hull_buffer_is_the_extents_hull_after_every_update(monkeypatch, kernels):
    # The (first, last) hull kept per row equals the hull recomputed from the extents after
    # every update of a synthetic stream (births, fusions, merges, carving, compaction, and a
    # reader's copy), and after each writer of the extents called alone on random rows.
    import importlib

    import mapping.linemap

    k = importlib.import_module(f"mapping.{kernels}")
    monkeypatch.setattr(mapping.linemap, "_KERNELS", k)

    def assert_hull(hull, ext, ext_n, where):
        live = ext_n > 0
        assert np.array_equal(hull[live], _hulls(ext, ext_n)[live]), where

    world, rng = paper_world(), np.random.default_rng(19)
    line_map = LineMap(TrackerParams(misses=3))
    for step, pose in enumerate(poses_along_path(world, 150)[:40 if kernels == "_linemap_numba" else 12]):
        sim = simulate_scan(world, pose, ANGLES, NoiseModel(), rng)
        sensor = compose(pose, (0, 0, -math.pi / 2))
        lines = LineSet.from_lines(extract_lines(sim.ranges, ANGLES, seed=step), sim.ranges, ANGLES)
        line_map.update(lines.transformed(sensor), float(step), origin=sensor, ranges=sim.ranges, angles=ANGLES)
        if step % 5 == 0:
            line_map.map_lines()  # a reader: the next update copies the state
        st = line_map._state
        assert st.hull.shape == (st.ids.size, 2) and (st.ext_n > 0).all()
        assert_hull(st.hull, st.ext, st.ext_n, step)
    assert len(line_map) >= 5

    # The writers alone, on random rows (the rows past the map's are the buffers' room).
    r, alpha, tc, ts, cov, ext, ext_n = _random_map(rng, n_rows=200, width=3)
    hull = _hulls(ext, ext_n)
    live = np.flatnonzero(ext_n > 0)
    n_lines = 10
    line_r, line_a = r[live[:n_lines]] + 0.01, alpha[live[:n_lines]] + 0.002
    line_cov = np.tile(np.diag([2e-4, 5e-5]), (n_lines, 1, 1))
    segs = np.empty((2 * n_lines, 2, 2))
    for i in range(n_lines):
        n, d = np.array([math.cos(line_a[i]), math.sin(line_a[i])]), np.array([-math.sin(line_a[i]), math.cos(line_a[i])])
        for q, (t0, t1) in enumerate(((-14.0, -13.0), (rng.uniform(-3, 0), rng.uniform(1, 14)))):
            segs[2 * i + q] = (line_r[i] * n + t0 * d, line_r[i] * n + t1 * d)
    seg_start = np.arange(0, 2 * n_lines + 1, 2)
    li = np.arange(n_lines, dtype=np.int64)
    ext = k.extend(li, live[:n_lines].astype(np.int64), line_r, line_a, line_cov, segs, seg_start, r, alpha, cov, ext,
                   ext_n, hull, True)  # fused: a new piece at either end of each row's hull
    assert_hull(hull, ext, ext_n, "fuse")
    assert (hull[live[:n_lines], 1] - hull[live[:n_lines], 0] > 13.9).all()
    ids = np.arange(200, dtype=np.int64)
    hits, misses = np.ones(200, np.int64), np.zeros(200, np.int64)
    last_seen, status = np.zeros(200), np.ones(200, np.int8)
    a, b = live[:n_lines:2].astype(np.int64), live[1:n_lines:2].astype(np.int64)
    ext = k.widened(ext, 2 * ext.shape[1])
    into = k.merge_rows(a, b, np.arange(a.size, dtype=float), ids, r, alpha, cov, ext, ext_n, hull, hits, misses,
                        last_seen, status, 2, 0, 1)
    assert (into[b] == a).all()  # each older row took its pair: its hull is the union's
    assert_hull(hull, ext, ext_n, "merge_rows")
    angles = ANGLES - math.pi / 2
    ends_cut = 0
    for _ in range(6):
        ranges, (ox, oy, theta, r2, alpha2, tc2, ts2, cov2, ext2, ext_n2, mapped) = _carve_scene(rng, angles, 60)
        hull2 = _hulls(ext2, ext_n2)
        first = hull2.copy()
        status2 = np.where(mapped, 1, 0).astype(np.int8)
        ext2 = k.carve_map(ranges, angles, ox, oy, theta, r2, alpha2, tc2, ts2, cov2, ext2, ext_n2, hull2, status2, 0,
                           0.01, 3.0, 1e-6, 1e-7, 1, 0.02)
        assert_hull(hull2, ext2, ext_n2, "carve_map")
        ends_cut += int(((hull2 != first) & (ext_n2 > 0)[:, None]).sum())
    assert ends_cut > 0  # cuts took an end of some rows' hulls
    grown = k.grow(ids, r, alpha, cov, ext, ext_n, hits, misses, status, last_seen, hull, 190, np.arange(3), line_r,
                   line_a, line_cov, 500, 0, 0.0)
    assert grown[-1].shape[0] >= 193 and np.array_equal(grown[-1][:190], hull[:190], equal_nan=True)
    assert np.isnan(grown[-1][190:193]).all()
    buffers = k.copied(ids, r, alpha, cov, ext, ext_n, hits, misses, status, last_seen, hull)
    assert buffers[-1] is not hull and np.array_equal(buffers[-1], hull, equal_nan=True)


def _pairs_by_brute_force(line_r, line_a, line_cov, segs, seg_start, r, alpha, tc, ts, cov, ext, ext_n, gate, gap):
    """`gate_pairs`' (line, row, cost) triples by the full test of every pair, in numpy (``tc``,
    ``ts``: the rows' cos and sin of alpha, as the kernel is given them)."""
    from mapping import _linemap_kernel as plain

    out = []
    for i in range(line_r.size):
        for j in range(r.size):
            if ext_n[j] == 0:
                continue
            d2 = plain.line_d2(line_r[i], line_a[i], line_cov[i], r[j], alpha[j], cov[j])
            t = segs[seg_start[i]:seg_start[i + 1]] @ np.array([-ts[j], tc[j]])
            if d2 <= gate and any(plain.meets_extent(min(t0, t1), max(t0, t1), ext, ext_n, j, gap) for t0, t1 in t):
                out.append((i, j, d2))
    return out


def _scan_near_far_rows(rng, n_lines: int, gap: float):
    """A scan of ``n_lines`` lines 35 m from the origin among 700 rows (more than `NEAR_ROWS_FROM`) of a building's walls
    over 80 x 80 m, plus for each line rows on its line whose extents begin or end within
    0.9-1.1 gaps of the line's segments' ends (the pair decided at the gap). Returns the
    scan's (line_r, line_a, line_cov, segs, seg_start) and the rows' (r, alpha, cov, ext, ext_n)."""
    centre = np.array([35.0, 3.0]) + rng.uniform(-1, 1, 2)
    line_a = rng.uniform(-math.pi, math.pi, n_lines)
    line_r = np.empty(n_lines)
    segs, owner = [], []
    for i in range(n_lines):
        n = np.array([math.cos(line_a[i]), math.sin(line_a[i])])
        d = np.array([-math.sin(line_a[i]), math.cos(line_a[i])])
        p = centre + rng.uniform(-4, 4, 2)
        line_r[i] = n @ p
        if line_r[i] < 0:
            line_r[i], line_a[i], n, d = -line_r[i], line_a[i] + math.pi if line_a[i] < 0 else line_a[i] - math.pi, -n, -d
        t = d @ p
        pieces = np.sort(rng.uniform(t - 3, t + 3, 2 * int(rng.integers(1, 3))))
        for t0, t1 in pieces.reshape(-1, 2):
            segs.append((line_r[i] * n + t0 * d, line_r[i] * n + t1 * d))
            owner.append(i)
    segs = np.array(segs)
    seg_start = np.searchsorted(np.array(owner), np.arange(n_lines + 1))
    line_cov = np.tile(np.diag([4e-4, 1e-4]), (n_lines, 1, 1))
    alpha = rng.choice([0.0, 0.5 * math.pi, math.pi, -0.5 * math.pi], 700) + rng.normal(0, 0.03, 700)
    r = rng.uniform(0, 80, 700)
    width = 4
    ext_rows, ext_n, extra_r, extra_a = [], [], [], []
    for _ in range(700):
        count = int(rng.integers(0, width + 1))
        ext_rows.append(np.sort(rng.uniform(-40, 40, 2 * count)).reshape(-1, 2))
        ext_n.append(count)
    for i in range(n_lines):
        d = np.array([-math.sin(line_a[i]), math.cos(line_a[i])])
        t = segs[seg_start[i]:seg_start[i + 1]] @ d
        for u in (0.9, 0.99, 1.01, 1.1):
            lo = t.max() + u * gap
            ext_rows.append(np.array([[lo, lo + rng.uniform(0.1, 5)]]))
            hi = t.min() - u * gap
            ext_rows.append(np.array([[hi - rng.uniform(0.1, 5), hi]]))
            extra_r += [line_r[i] + rng.normal(0, 0.005)] * 2
            extra_a += [line_a[i] + rng.normal(0, 0.001)] * 2
            ext_n += [1, 1]
    r, alpha = np.concatenate((r, extra_r)), np.concatenate((alpha, extra_a))
    alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
    ext = np.full((r.size, width, 2), np.nan)
    for j, e in enumerate(ext_rows):
        ext[j, :len(e)] = e
    cov = np.zeros((r.size, 2, 2))
    cov[:, 0, 0], cov[:, 1, 1] = rng.uniform(1e-4, 4e-3, r.size), rng.uniform(1e-5, 4e-4, r.size)
    return (line_r, line_a, line_cov, segs, seg_start), (r, alpha, cov, ext, np.array(ext_n, np.intp))


@pytest.mark.parametrize("kernels", ["_linemap_numba", "_linemap_kernel"])
def test_gate_pairs_looking_only_at_the_near_rows_finds_every_pair(kernels):
    # `near_rows` leaves out the rows no line of the scan can pair with along its line: the
    # pairs of `gate_pairs` (which looks only at the rows it leaves) are those of the full
    # test over every row, on scans 35 m out among rows far and near, some of them on a
    # scan line's line with their extent within 0.9-1.1 gaps of the line's ends. The bound
    # tightened by one gap leaves out rows that pair: it must not be any tighter.
    import importlib

    k = importlib.import_module(f"mapping.{kernels}")
    rng = np.random.default_rng(19)
    gate, gap = 13.8, 0.3
    far = near_pairs = lost_if_tighter = 0
    scenes = 8 if kernels == "_linemap_numba" else 3
    for scene in range(scenes):
        n_lines = 1 if scene % 2 == 0 else 8
        (line_r, line_a, line_cov, segs, seg_start), (r, alpha, cov, ext, ext_n) = _scan_near_far_rows(rng, n_lines,
                                                                                                         gap)
        tc, ts, hull = np.cos(alpha), np.sin(alpha), _hulls(ext, ext_n)
        assert r.size >= NEAR_ROWS_FROM  # the path with the cut
        expected = _pairs_by_brute_force(line_r, line_a, line_cov, segs, seg_start, r, alpha, tc, ts, cov, ext, ext_n,
                                         gate, gap)
        li, rows, cost = k.gate_pairs(line_r, line_a, line_cov, segs, seg_start, r, alpha, tc, ts, cov, ext, ext_n,
                                      hull, gate, gap)
        assert list(zip(li.tolist(), rows.tolist(), cost.tolist(), strict=True)) == expected, scene
        circles = np.array([k.segments_circle(segs, seg_start[i], seg_start[i + 1]) for i in range(n_lines)])
        near = set(k.near_rows(k.one_circle(circles), tc, ts, ext_n, hull, gap).tolist())
        paired = {j for _, j, _ in expected}
        assert paired <= near
        near_pairs += len(paired & near)
        far += int((ext_n > 0).sum()) - len(near)
        lost_if_tighter += len(paired - set(k.near_rows(k.one_circle(circles), tc, ts, ext_n, hull, 0.0).tolist()))
    assert near_pairs > 4 * scenes and far > 60 * scenes  # the scenes pair near rows and leave most rows out
    assert lost_if_tighter > 0


def _merge_pairs_by_brute_force(queries, r, alpha, tc, ts, cov, ext, ext_n, gate, gap):
    """`merge_pairs`' (a, b, cost) triples by the full test of every pair, in numpy (``tc``,
    ``ts``: the rows' cos and sin of alpha, as the kernel is given them)."""
    from mapping import _linemap_kernel as plain

    out = []
    for a in queries:
        for b in range(r.size):
            if b == a or ext_n[a] == 0 or ext_n[b] == 0:
                continue
            d2 = plain.line_d2(r[a], alpha[a], cov[a], r[b], alpha[b], cov[b])
            dx, dy = -ts[b], tc[b]
            base, scale = r[a] * (tc[a] * dx + ts[a] * dy), -ts[a] * dx + tc[a] * dy
            t = base + scale * ext[a, :ext_n[a]]
            if d2 <= gate and any(plain.meets_extent(min(t0, t1), max(t0, t1), ext, ext_n, b, gap) for t0, t1 in t):
                out.append((int(a), b, d2))
    return out


@pytest.mark.parametrize("kernels", ["_linemap_numba", "_linemap_kernel"])
def test_merge_pairs_looking_only_at_the_rows_near_the_touched_ones_finds_every_pair(kernels):
    # `merge_pairs` looks only at the rows `near_rows` leaves for one circle around the
    # touched rows' hulls: its pairs are those of the full test over every row, on maps 35 m
    # out where the touched rows (the rows a scan's lines paired with) have partners on their
    # line whose extents begin or end within 0.9-1.1 gaps of theirs. The bound one gap
    # tighter leaves out partners that pair.
    import importlib

    k = importlib.import_module(f"mapping.{kernels}")
    rng = np.random.default_rng(7)
    gate, gap = 13.8, 0.3
    scenes = 6 if kernels == "_linemap_numba" else 2
    found = far = lost_if_tighter = 0
    for _ in range(scenes):
        (line_r, line_a, line_cov, segs, seg_start), (r, alpha, cov, ext, ext_n) = _scan_near_far_rows(rng, 3, gap)
        tc, ts, hull = np.cos(alpha), np.sin(alpha), _hulls(ext, ext_n)
        _, rows, _ = k.gate_pairs(line_r, line_a, line_cov, segs, seg_start, r, alpha, tc, ts, cov, ext, ext_n, hull,
                                  gate, gap)
        queries = np.unique(rows)[::-1].copy()
        assert queries.size > 0
        # partners of the touched rows on their line, just within and beyond a gap of their hull's ends
        extra_r, extra_a, extra_ext = [], [], []
        for a in queries[:4]:
            for u in (0.9, 0.99, 1.01, 1.1):
                lo = hull[a, 1] + u * gap
                extra_ext += [(lo, lo + rng.uniform(0.1, 3)), (hull[a, 0] - u * gap - rng.uniform(0.1, 3),
                                                                hull[a, 0] - u * gap)]
                extra_r += [r[a] + rng.normal(0, 0.005)] * 2
                extra_a += [alpha[a] + rng.normal(0, 0.001)] * 2
        n0 = r.size
        r, alpha = np.concatenate((r, extra_r)), np.concatenate((alpha, extra_a))
        cov = np.concatenate((cov, np.tile(np.diag([1e-3, 1e-4]), (len(extra_r), 1, 1))))
        ext = np.concatenate((ext, np.full((len(extra_r), ext.shape[1], 2), np.nan)))
        ext[n0:, 0] = extra_ext
        ext_n = np.concatenate((ext_n, np.ones(len(extra_r), np.intp)))
        tc, ts, hull = np.cos(alpha), np.sin(alpha), _hulls(ext, ext_n)
        assert r.size >= NEAR_ROWS_FROM
        expected = _merge_pairs_by_brute_force(queries, r, alpha, tc, ts, cov, ext, ext_n, gate, gap)
        first, second, cost = k.merge_pairs(queries, r, alpha, tc, ts, cov, ext, ext_n, hull, gate, gap)
        assert list(zip(first.tolist(), second.tolist(), cost.tolist(), strict=True)) == expected
        found += len(expected)
        circle = k.one_circle(k.hull_circles(queries, r, tc, ts, ext_n, hull))
        far += int((ext_n > 0).sum()) - k.near_rows(circle, tc, ts, ext_n, hull, gap).size
        tighter = set(k.near_rows(circle, tc, ts, ext_n, hull, 0.0).tolist())
        lost_if_tighter += sum(b not in tighter for _, b, _ in expected)
    assert found > 8 * scenes and far > 60 * scenes
    assert lost_if_tighter > 0


def _synthetic_scans(n_scans: int, seed: int) -> list:
    world, rng, scans = paper_world(), np.random.default_rng(seed), []
    for k, pose in enumerate(poses_along_path(world, 150)[:n_scans]):
        sim = simulate_scan(world, pose, ANGLES, NoiseModel(), rng)
        sim.ranges.setflags(write=False)  # a driver scan's arrays are read-only
        scans.append((extract_lines(sim.ranges, ANGLES, seed=k), sim.ranges, _sensor_pose(pose)))
    return scans


def test_a_map_read_every_scan_is_the_map_updated_in_place():
    # A reader makes the next update copy the state into new buffers; without one the update
    # runs in place in buffers with room: the two give the same map, id for id and bit for bit.
    scans = _synthetic_scans(40, seed=7)
    runs = {}
    for read_every in (1, 0):
        line_map, ids, moved = LineMap(TrackerParams(misses=3)), [], 0
        for k, (lines, ranges, sensor) in enumerate(scans):
            buffers = line_map._state.buffers
            world_lines = LineSet.from_lines(lines, ranges, ANGLES).transformed(sensor)
            ids.append(line_map.update_own(world_lines, float(k), sensor, ranges, ANGLES).tolist())
            moved += line_map._state.buffers[0] is not buffers[0]
            if read_every:
                line_map.map_lines()
        st = line_map._state
        runs[read_every] = ids, [a.copy() for a in st.arrays()], moved
    (ids_read, arrays_read, moved_read), (ids_own, arrays_own, moved_own) = runs[1], runs[0]
    assert ids_read == ids_own
    assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(arrays_read, arrays_own, strict=True))
    assert moved_read == len(scans) and moved_own < len(scans) // 4  # new buffers only to grow
    assert len(arrays_own[0]) > 5


def test_a_stream_adds_no_compiled_update_map():
    # update_map takes the state's buffers, the trig cache and the params as they are: a
    # buffer of another dtype or layout (after a grow, a copy for a reader, a widened extent)
    # would make numba compile a new specialisation in the middle of a stream
    from mapping import _linemap_numba
    from mapping.linemap import compile_kernels

    assert compile_kernels()
    before = len(_linemap_numba.update_map.signatures)
    line_map = LineMap(TrackerParams(misses=3))
    widths = set()
    for k, (lines, ranges, sensor) in enumerate(_synthetic_scans(60, seed=11)):
        world_lines = LineSet.from_lines(lines, ranges, ANGLES).transformed(sensor)
        line_map.update_own(world_lines, float(k), sensor, ranges if k % 4 else None, ANGLES if k % 4 else None)
        if k % 7 == 0:
            line_map.map_lines()
        widths.add(line_map._state.ext.shape[1])
    line_map.update(LineSet.empty(), 60.0)
    assert len(widths) > 1  # the extent buffer widened during the stream
    assert len(_linemap_numba.update_map.signatures) == before


@pytest.mark.parametrize("kernels", ["_linemap_numba", "_linemap_kernel"])
def test_bounds_pass_is_the_row_by_row_bound_test(kernels):
    # gate_pairs' and merge_pairs' lower bounds of d2, in one branch-free pass over gathered
    # rows: the same decision as the test row by row, in either writing of (r, alpha), NaN
    # rows rejected as before
    import importlib

    k = importlib.import_module(f"mapping.{kernels}")
    rng = np.random.default_rng(23)
    m = 500
    r, alpha = rng.uniform(0.0, 8.0, m), rng.uniform(-math.pi, math.pi, m)
    cov = np.zeros((m, 2, 2))
    cov[:, 0, 0], cov[:, 1, 1] = rng.uniform(1e-4, 0.05, m), rng.uniform(1e-5, 0.02, m)
    cov[::37, 1, 1] = np.nan
    rows = np.sort(rng.choice(m, 300, replace=False))
    r[rows[5]] = 0.03  # a row near r = 0, seen by a line in the other writing
    tc, ts = np.cos(alpha), np.sin(alpha)
    g = k.gathered(rows, tc, ts, r, cov)
    passed, gate, counts = np.empty(rows.size, np.bool_), 9.21, [0, 0]
    lines = [(r[j] + 0.01, alpha[j] + 0.005) for j in rows[10:200:20]] + [(0.02, alpha[rows[5]] + math.pi - 0.01)]
    for lr, la in lines:
        lc, ls, v00, v11 = math.cos(la), math.sin(la), 2e-3, 1e-3
        k.bounds_pass(lc, ls, lr, v00, v11, *g, gate, passed)
        expected = []
        for j in rows:
            cross = ls * tc[j] - lc * ts[j]
            near_r = lr - r[j] if lc * tc[j] + ls * ts[j] >= 0 else -lr - r[j]
            expected.append(not (cross * cross > gate * (cov[j, 1, 1] + v11) or near_r * near_r > gate * (cov[j, 0, 0] + v00)))
        assert passed.tolist() == expected
        counts[0] += int(passed.sum())
        counts[1] += int((~passed).sum())
    assert passed[5]  # the last line, in the flipped writing
    assert counts[0] > 10 and counts[1] > 10
