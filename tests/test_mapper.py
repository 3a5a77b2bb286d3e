"""The line mapper's motion sources (mapping.mapper.LineMapper): a static sensor stays put,
lines alone follow the synthetic path under the issue's bar, a noisy odometry prior is
corrected, trusted poses are used as given, a failed registration falls back to the prior
and says so, and on the first scans of a real log the odometry-prior motion beats the raw
odometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fixtures.world import NoiseModel, paper_world, poses_along_path, simulate_scan
from mapping import extract_lines
from mapping.lineset import LineSet, compose, invert, wrap_angle
from mapping.mapper import POSE_SOURCES, LineMapper, MapperParams

ANGLES = np.deg2rad(np.arange(361) * 0.5)


def sensor(robot_pose) -> np.ndarray:
    """The sensor's pose of a robot pose (x forward): the scan frame's x is the robot's right."""
    return compose(robot_pose, (0.0, 0.0, -math.pi / 2))


def path_scans(n_path: int, count: int, seed: int = 5):
    """(sensor poses, [(lines, ranges)]) of the first ``count`` scans of an ``n_path``-scan run
    along the paper world's path, under the paper's noise."""
    world = paper_world()
    rng = np.random.default_rng(seed)
    poses, scans = [], []
    for k, robot in enumerate(poses_along_path(world, n_path)[:count]):
        sim = simulate_scan(world, robot, ANGLES, NoiseModel(), rng)
        scans.append((extract_lines(sim.ranges, ANGLES, seed=k), sim.ranges))
        poses.append(sensor(robot))
    return poses, scans


def relative_errors(estimate, truth) -> np.ndarray:
    """(n-1, 2): per consecutive pair, the error of the estimated motion (m, rad)."""
    out = []
    for k in range(1, len(truth)):
        e = compose(invert(compose(invert(estimate[k - 1]), estimate[k])), compose(invert(truth[k - 1]), truth[k]))
        out.append((math.hypot(e[0], e[1]), abs(float(wrap_angle(e[2])))))
    return np.array(out)


@pytest.fixture(scope="module")
def short_path():
    return path_scans(1000, 80)


def test_a_static_sensor_stays_put():
    world = paper_world()
    robot = poses_along_path(world, 10)[3]
    rng = np.random.default_rng(11)
    mapper = LineMapper()
    for k in range(60):
        sim = simulate_scan(world, robot, ANGLES, NoiseModel(), rng)
        step = mapper.update(extract_lines(sim.ranges, ANGLES, seed=k), sim.ranges, ANGLES, stamp=k / 75, sequence=k)
    assert step.pose.source == "lines"
    assert math.hypot(step.pose.x, step.pose.y) < 0.01 and abs(step.pose.theta) < math.radians(0.2)


def test_a_static_sensor_in_a_corridor_does_not_run_away_along_it():
    # Two long parallel walls: the lines leave the corridor's axis unconstrained (degenerate);
    # the constant-velocity prior must not carry the sensor along it (a degenerate step is
    # partly the prior's own, and fed back as velocity it ran away by metres in seconds).
    from fixtures.world import Wall, World

    corridor = World(walls=(Wall(1, (-1.5, -40.0), (-1.5, 40.0)), Wall(2, (1.5, -40.0), (1.5, 40.0))),
                     path=np.array([[0.0, 0.0], [0.0, 1.0]]))
    robot = (0.0, 0.0, math.pi / 2)
    rng = np.random.default_rng(12)
    mapper = LineMapper()
    degenerate = []
    for k in range(150):
        sim = simulate_scan(corridor, robot, ANGLES, NoiseModel(), rng)
        step = mapper.update(extract_lines(sim.ranges, ANGLES, seed=k), sim.ranges, ANGLES, stamp=k / 75, sequence=k)
        degenerate.append(step.pose.degenerate)
    assert np.mean(degenerate[1:]) > 0.9  # the corridor is what it is
    # The axis stays unobservable: what is left is a random walk of the lines' weak pull
    # (0.36-0.38 m over these 150 scans); the prior fed back ran away by 26-30 m.
    assert math.hypot(step.pose.x, step.pose.y) < 1.0 and abs(step.pose.theta) < math.radians(0.5), step.pose


@pytest.mark.parametrize("reference", ["previous", "map"])
def test_lines_alone_follow_the_synthetic_path(short_path, reference):
    truth, scans = short_path
    mapper = LineMapper(MapperParams(reference=reference))
    estimate, sources = [], []
    for k, (lines, ranges) in enumerate(scans):
        step = mapper.update(lines, ranges, ANGLES, stamp=k / 75, sequence=k)
        estimate.append(step.pose.xytheta)
        sources.append(step.pose.source)
    assert sources[0] == "first" and set(sources[1:]) == {"lines"}
    errors = relative_errors(estimate, truth)
    assert np.median(errors[:, 0]) <= 0.01 and np.median(errors[:, 1]) <= math.radians(0.2), np.median(errors, axis=0)
    # the world frame is the first scan's: the estimated path is the true one seen from there
    drift = compose(invert(compose(invert(truth[0]), truth[-1])), estimate[-1])
    assert math.hypot(drift[0], drift[1]) < 0.1 and abs(drift[2]) < math.radians(1.0)


def test_a_noisy_odometry_prior_is_corrected(short_path):
    truth, scans = short_path
    rng = np.random.default_rng(2)
    odometry = [np.array(truth[0])]
    for k in range(1, len(truth)):  # each step off by a few centimetres and about a degree
        step = compose(invert(truth[k - 1]), truth[k]) + rng.normal(0, [0.03, 0.03, math.radians(1.5)])
        odometry.append(compose(odometry[-1], step))
    mapper = LineMapper()
    estimate = []
    for k, (lines, ranges) in enumerate(scans):
        step = mapper.update(lines, ranges, ANGLES, stamp=k / 75, sequence=k, odometry=odometry[k])
        estimate.append(step.pose.xytheta)
        assert step.pose.source == ("first" if k == 0 else "odom+lines")
    assert np.allclose(estimate[0], odometry[0])  # the world frame is the odometry's
    ours, raw = np.median(relative_errors(estimate, truth), axis=0), np.median(relative_errors(odometry, truth), axis=0)
    assert ours[0] < raw[0] / 3 and ours[1] < raw[1] / 3, (ours, raw)


def test_trusted_poses_are_used_as_given(short_path):
    truth, scans = short_path
    mapper = LineMapper()
    for k, (lines, ranges) in enumerate(scans[:10]):
        given = truth[k] + [0.01 * k, 0.0, 0.0]  # not even consistent with the lines
        step = mapper.update(lines, ranges, ANGLES, stamp=k / 75, sequence=k, pose=given)
        assert step.pose.source == "log" and step.motion is None
        assert np.array_equal(step.pose.xytheta, given) and step.pose.sequence == k


def test_without_lines_the_prior_carries_on_and_says_so(short_path):
    _, scans = short_path
    mapper = LineMapper()
    poses = [mapper.update(lines, ranges, ANGLES, stamp=k / 75, sequence=k).pose.xytheta
             for k, (lines, ranges) in enumerate(scans[:7])]
    blind = mapper.update([], None, None, stamp=7 / 75, sequence=7)
    assert blind.pose.source == "velocity" and blind.pose.degenerate and blind.pose.source in POSE_SOURCES
    assert np.allclose(blind.pose.xytheta, compose(poses[-1], compose(invert(poses[-2]), poses[-1])))
    assert blind.pose.covariance[0, 0] > 0.01  # the constant-velocity prior's, not the lines'
    odo = LineMapper()
    odo.update(scans[0][0], scans[0][1], ANGLES, odometry=(0.0, 0.0, 0.0))
    step = odo.update([], None, None, odometry=(0.2, 0.1, 0.05))
    assert step.pose.source == "odom" and np.allclose(step.pose.xytheta, (0.2, 0.1, 0.05))


def test_bad_params_name_the_option():
    with pytest.raises(ValueError, match=r"MapperParams.odometry_per_metre must be \(metres, rad\)"):
        MapperParams(odometry_per_metre=(0.1, -1.0))
    with pytest.raises(ValueError, match=r"MapperParams.min_reference must be an integer >= 0"):
        MapperParams(min_reference=-1)
    with pytest.raises(ValueError, match=r"MapperParams.reference must be one of previous, map, got 'tracks'"):
        MapperParams(reference="tracks")
    with pytest.raises(ValueError, match=r"MapperParams.scan_match must be a ScanMatchParams or None"):
        MapperParams(scan_match={"sigma_floor": 0.01})


def test_the_dense_refinement_moves_the_lines_pose_a_little_and_turns_off(short_path):
    truth, scans = short_path
    on, off = LineMapper(), LineMapper(MapperParams(scan_match=None))
    moved = []
    for k, (lines, ranges) in enumerate(scans[:10]):
        refined = on.update(lines, ranges, ANGLES, stamp=k / 75, sequence=k)
        plain = off.update(lines, ranges, ANGLES, stamp=k / 75, sequence=k)
        if k:
            assert np.array_equal(plain.pose.xytheta, plain.motion.pose)  # off: the lines' pose as it was
            moved.append(math.hypot(*(refined.pose.xytheta[:2] - refined.motion.pose[:2])))
    assert 0 < max(moved) < 0.02, moved


def test_the_maps_cos_sin_cache_follows_its_rows_across_scans(short_path):
    # the map's cos/sin of each track's alpha is kept from scan to scan (births, merges and
    # deletions reorder the rows): after an update with rays it is every row's, in row order
    from mapping.line import Line, Segment

    def stray(k):  # a line far off, a new tentative track each time, gone at its first miss
        r, alpha = 40.0 + k, 0.3 * k
        n, d = np.array([math.cos(alpha), math.sin(alpha)]), np.array([-math.sin(alpha), math.cos(alpha)])
        piece = Segment(start=r * n - d, end=r * n + d, indices=np.arange(2))
        return Line(r=r, alpha=alpha, indices=np.arange(2), start=piece.start, end=piece.end,
                    covariance=np.diag([1e-4, 1e-5]), n_points=2, segments=(piece,))

    truth, scans = short_path
    mapper = LineMapper()
    removed = 0
    for k, (lines, ranges) in enumerate(scans[:30]):
        before = mapper.map._state.ids.tolist()
        mapper.update(lines + ([stray(k)] if k % 3 == 0 else []), ranges, ANGLES, stamp=k / 75, sequence=k)
        alpha = mapper.map._state.alpha
        cached, cos_a, sin_a = mapper.map._trig
        assert np.array_equal(cached, alpha)
        np.testing.assert_allclose(cos_a, np.cos(alpha), rtol=0, atol=1e-15)
        np.testing.assert_allclose(sin_a, np.sin(alpha), rtol=0, atol=1e-15)
        removed += len(set(before) - set(mapper.map._state.ids.tolist()))
    assert removed >= 5  # rows left the map and the ones after them moved up


def test_the_previous_scan_is_the_reference_and_the_map_after_a_scan_that_saw_little(short_path, monkeypatch):
    import mapping.mapper as mapper_module

    _, scans = short_path
    mapper = LineMapper()
    seen = []

    def spy(scan, reference, *args):
        motion, pose = mapper_module.register_own.__wrapped__(scan, reference, *args)
        seen.append((reference is mapper._previous, motion.support))
        return motion, pose

    spy.__wrapped__ = mapper_module.register_own
    monkeypatch.setattr(mapper_module, "register_own", spy)
    for k, (lines, ranges) in enumerate(scans[:12]):
        seen.clear()
        mapper.update(lines, ranges, ANGLES, stamp=k / 75, sequence=k)
        if k:
            assert [first for first, _ in seen] == [True], "registered to the previous scan alone"
    blind = LineMapper()
    blind.update(scans[0][0], scans[0][1], ANGLES, pose=(0.0, 0.0, 0.0))
    for _ in range(3):  # three more trusted scans confirm the map's tracks
        blind.update(scans[0][0], scans[0][1], ANGLES, pose=(0.0, 0.0, 0.0))
    blind.update(scans[0][0][:1], scans[0][1], ANGLES)  # a scan that saw one line: its successor uses the map
    seen.clear()
    mapper = blind
    step = blind.update(scans[1][0], scans[1][1], ANGLES)
    assert not seen[0][0] and seen[0][1] > 0.9 and step.pose.source == "lines"


def test_odometry_prior_beats_raw_odometry_on_intel_lab(shared_data):
    from mapping.carmen import read_carmen

    mapper, lines_only = LineMapper(), LineMapper(MapperParams(scan_match=None))
    estimate, plain, odometry, truth = [], [], [], []
    for k, scan in enumerate(read_carmen(shared_data / "intel-lab.clf.gz", limit=60)):
        odo = sensor(scan.odometry)
        step = mapper.update(extract_lines(scan.ranges, scan.angles, seed=k), scan.ranges, scan.angles,
                             stamp=scan.timestamp, sequence=k, odometry=odo)
        estimate.append(step.pose.xytheta)
        plain.append(lines_only.update(extract_lines(scan.ranges, scan.angles, seed=k), scan.ranges, scan.angles,
                                       stamp=scan.timestamp, sequence=k, odometry=odo).pose.xytheta)
        odometry.append(odo)
        truth.append(sensor(scan.pose))
    ours, raw = np.median(relative_errors(estimate, truth), axis=0), np.median(relative_errors(odometry, truth), axis=0)
    assert ours[0] < raw[0] and ours[1] < raw[1], (ours, raw)
    # the dense refinement on the raw readings agrees with the corrected poses better than the lines alone
    lines = np.median(relative_errors(plain, truth), axis=0)
    assert ours[0] < lines[0] and ours[1] < lines[1], (ours, lines)


def test_a_big_map_is_cut_to_the_lines_within_reach():
    from mapping.line import Line, Segment

    def wall(x0: float) -> Line:  # a 1 m wall along y at x = x0 (world = scan frame here)
        start, end = np.array([x0, 0.0]), np.array([x0, 1.0])
        idx = np.arange(10)
        return Line(r=abs(x0), alpha=0.0 if x0 >= 0 else math.pi, indices=idx, start=start, end=end,
                    covariance=np.diag([1e-4, 1e-5]), n_points=10, segments=(Segment(start, end, idx),))

    walls = [wall(1.0 + 2.0 * k) for k in range(60)]  # x = 1, 3, ..., 119 m
    mapper = LineMapper()
    for k in range(3):
        mapper.update(walls, stamp=float(k), sequence=k, pose=(0.0, 0.0, 0.0))
    assert len(mapper.map.reference()) == 60
    scan = LineSet.from_lines([wall(1.0), wall(5.0)])  # its farthest end point, (5, 1), sets the reach
    near = mapper._reference(scan, np.array([50.0, 0.0, 0.0]))
    # the scan reaches 5.1 m, plus the 2 m margin: the walls from x = 43 to 57 m stay
    assert np.allclose(np.sort(near.r), np.arange(43.0, 58.0, 2.0))


@pytest.mark.parametrize("first", [298, 722, 806])
def test_lines_alone_keep_the_pose_through_a_corner_where_the_path_turns_on_the_spot(first):
    # Twelve scans of the paper world's 1000-scan path around each of its corners (scans 305,
    # 728, 813), where the sensor turns 79-92 degrees between two scans, 5-6 sigma of the
    # constant-velocity prior: the registration's turn rule (RegistrationParams.turn_cost,
    # jump_d2) keeps the turn; without it every wall in view was born again.
    from mapping.registration import RegistrationParams

    world = paper_world()
    path = poses_along_path(world, 1000)[first:first + 12]
    rng = np.random.default_rng(5)
    scans = []
    for k, robot in enumerate(path):
        sim = simulate_scan(world, robot, ANGLES, NoiseModel(), rng)
        scans.append((extract_lines(sim.ranges, ANGLES, seed=k), sim.ranges))
    truth = [sensor(robot) for robot in path]
    assert max(abs(wrap_angle(b[2] - a[2])) for a, b in zip(truth, truth[1:], strict=False)) > math.radians(75)
    for turn_cost, kept in ((RegistrationParams().turn_cost, True), (math.inf, False)):
        mapper = LineMapper(MapperParams(registration=RegistrationParams(turn_cost=turn_cost)))
        estimate = [mapper.update(lines, ranges, ANGLES, stamp=k / 37.5, sequence=k).pose.xytheta
                    for k, (lines, ranges) in enumerate(scans)]
        worst = relative_errors(estimate, truth).max(axis=0)
        if kept:
            assert worst[0] < 0.05 and worst[1] < math.radians(0.5), worst
        else:
            assert worst[1] > math.radians(45), worst


def test_a_scan_of_other_beams_is_refused_by_the_dense_refinement():
    """The mapper hands the dense refinement its own scans unchecked; one whose beam step
    changed still gets `refine_motion`'s error, as when every call was checked."""
    world = paper_world()
    robot = poses_along_path(world, 400)[0]
    coarse = ANGLES[::2]
    mapper = LineMapper()
    for k, angles in enumerate((ANGLES, ANGLES, coarse)):
        ranges = simulate_scan(world, robot, angles, NoiseModel(), np.random.default_rng(k)).ranges
        lines = extract_lines(ranges, angles, seed=k)
        if k < 2:
            mapper.update(lines, ranges, angles, stamp=k / 75, sequence=k)
            continue
        with pytest.raises(ValueError, match="one sensor's"):
            mapper.update(lines, ranges, angles, stamp=k / 75, sequence=k)


def test_a_scans_readings_are_placed_along_its_own_beams_when_the_angles_change(short_path):
    # the beams' cos/sin are kept from scan to scan: other angles (even one beam, by one ulp) get their own
    _, scans = short_path
    lines, ranges = scans[0]
    idx = np.concatenate([ln.indices for ln in lines])
    nudged = ANGLES.copy()
    nudged[idx[0]] = np.nextafter(nudged[idx[0]], 10.0)
    for angles in (ANGLES, nudged, ANGLES + 0.01, ANGLES):
        points = LineSet.from_lines(lines, ranges, angles).points
        assert np.array_equal(points, np.column_stack([ranges[idx] * np.cos(angles[idx]),
                                                       ranges[idx] * np.sin(angles[idx])]))


def test_the_mappers_own_map_entry_gives_the_public_updates_tracks(short_path):
    # LineMap.update_own skips update's conversions and checks for the mapper's own arrays
    from mapping.linemap import LineMap

    poses, scans = short_path
    public, own = LineMap(), LineMap()
    for k, ((lines, ranges), pose) in enumerate(zip(scans[:40], poses, strict=False)):
        world = LineSet.from_lines(lines, ranges, ANGLES).transformed(pose)
        expected = public.update(world, float(k), origin=pose, ranges=ranges, angles=ANGLES)
        assert own.update_own(world, float(k), pose, ranges, ANGLES).tolist() == expected.tolist()
    assert len(own) == len(public) > 0
    for a, b in zip(own.map_lines(), public.map_lines(), strict=True):
        assert (a.track, a.r, a.alpha, a.hits) == (b.track, b.r, b.alpha, b.hits)
        assert a.segments.tobytes() == b.segments.tobytes() and a.covariance.tobytes() == b.covariance.tobytes()


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # the NaN pose moves the lines first
def test_a_bad_pose_or_scan_given_to_the_mapper_still_raises_as_the_maps_update():
    lines = [extract_lines(np.full(361, 3.0), ANGLES, seed=0)]
    for kwargs, message in (({"pose": (0.0, math.nan, 0.0)}, "origin"), ({"odometry": (math.inf, 0.0, 0.0)}, "origin")):
        with pytest.raises(ValueError, match=message):
            LineMapper(MapperParams(scan_match=None)).update(lines[0], np.full(361, 3.0), ANGLES, **kwargs)
    with pytest.raises(ValueError, match="ranges and angles go together"):
        LineMapper(MapperParams(scan_match=None)).update(lines[0], np.full(361, 3.0), None, pose=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="same shape"):
        LineMapper(MapperParams(scan_match=None)).update([], np.full(361, 3.0), ANGLES[:10], pose=(0.0, 0.0, 0.0))


@pytest.mark.parametrize("reference", ["previous", "map"])
def test_the_mappers_arrays_need_no_new_compiled_registration(short_path, reference):
    # register_own hands the mapper's arrays to the kernels as they are: one of another dtype or
    # layout would make numba compile a new specialisation in the middle of a stream
    from mapping import _registration_numba as kernels
    from mapping.registration import load_compiled

    assert load_compiled()
    names = ("register_lines", "fast_path", "global_candidates", "finish")
    before = {name: len(getattr(kernels, name).signatures) for name in names}
    poses, scans = short_path
    mapper = LineMapper(MapperParams(reference=reference))
    sources = set()
    for k, (lines, ranges) in enumerate(scans[:40]):
        odometry = compose(poses[k], (0.01 * (k % 3), 0.0, 0.002)) if k % 2 else None
        sources.add(mapper.update(lines, ranges, ANGLES, stamp=k / 75, sequence=k, odometry=odometry).pose.source)
    assert {"lines", "odom+lines"} <= sources
    assert {name: len(getattr(kernels, name).signatures) for name in before} == before


def test_the_mappers_shortcuts_give_the_public_calls_steps(short_path, monkeypatch):
    # the world-frame set without readings (transformed_lines), dense_scan_own and the dense
    # scan fused with its refinement (dense_refined_own) give the steps of the public
    # transformed, dense_scan and refine_motion, to the bit, with odometry and without
    from mapping import mapper as mapper_module
    from mapping.scanmatch import dense_scan, refine_motion

    def two_calls(reference, ranges, angles, prior, prior_cov, p):
        scan = dense_scan(ranges, angles, p)
        return scan, refine_motion(reference, scan, prior, prior_cov, p)

    poses, scans = short_path

    def run():
        mapper, steps = LineMapper(), []
        for k, (lines, ranges) in enumerate(scans[:50]):
            odometry = compose(poses[k], (0.01 * (k % 3), 0.0, 0.002)) if k % 4 else None
            step = mapper.update(lines, ranges, ANGLES, stamp=k / 75, sequence=k, odometry=odometry)
            steps.append((step.track_ids, step.pose.x, step.pose.y, step.pose.theta, step.pose.covariance.tobytes(),
                          step.pose.source, step.pose.degenerate, None if step.motion is None else
                          (step.motion.pose.tobytes(), step.motion.covariance.tobytes(), step.motion.support)))
        return steps

    own = run()
    monkeypatch.setattr(LineSet, "transformed_lines", LineSet.transformed)
    monkeypatch.setattr(mapper_module, "dense_scan_own", dense_scan)
    monkeypatch.setattr(mapper_module, "dense_refined_own", two_calls)
    public = run()
    assert own == public
    assert {"odom+lines", "lines"} <= {s[5] for s in own}


def test_the_constant_velocity_prior_is_the_last_motion_made_when_needed(short_path):
    # the mapper keeps the last (previous pose, pose) and makes the step only for a scan
    # without odometry: the step between the last two published poses, none after a
    # degenerate one
    from mapping.mapper import _between

    poses, scans = short_path
    mapper, last = LineMapper(), None
    for k, (lines, ranges) in enumerate(scans[:30]):
        odometry = compose(poses[k], (0.0, 0.0, 0.001 * k)) if k % 2 else None
        step = mapper.update(lines, ranges, ANGLES, stamp=k / 75, sequence=k, odometry=odometry)
        pose = step.pose.xytheta
        if last is None or step.pose.degenerate:
            assert mapper._moved is None
        else:
            assert _between(*mapper._moved).tobytes() == _between(last, pose).tobytes()
        last = pose


def test_the_mappers_world_lines_and_fused_refinement_need_no_new_compiled_kernel(short_path):
    # transformed_lines' empty readings are of the layout transform is compiled for, and the
    # mapper's arguments to dense_refined those of the warm-up's call (load_compiled)
    from mapping import _lineset_numba as kernels
    from mapping import _scanmatch_numba
    from mapping.linemap import compile_kernels
    from mapping.scanmatch import load_compiled

    assert compile_kernels() and load_compiled()
    before = (len(kernels.transform.signatures), len(_scanmatch_numba.dense_refined.signatures))
    poses, scans = short_path
    mapper = LineMapper()
    for k, (lines, ranges) in enumerate(scans[:10]):
        mapper.update(lines, ranges, ANGLES, stamp=k / 75, sequence=k, odometry=poses[k] if k % 2 else None)
    assert mapper.update(*scans[10], ANGLES, stamp=0.2, sequence=10).motion is not None
    assert (len(kernels.transform.signatures), len(_scanmatch_numba.dense_refined.signatures)) == before


def test_the_mappers_covariance_rotations_are_the_matmul_ones_to_the_bit():
    # one rotation per update, its transpose for the way back, and ndarray.dot instead of @:
    # the products R cov R^T of R(theta) and R(-theta) built from their own cos and sin
    from mapping.mapper import _rotated_covariance, _rotation

    rng = np.random.default_rng(7)
    for k in range(3000):
        theta = rng.uniform(-4.0, 4.0) if k % 2 else rng.uniform(-1e-3, 1e-3)
        m = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-6.0, 0.0)
        cov = m @ m.T
        rot = _rotation(math.cos(theta), math.sin(theta))
        for angle, got in ((theta, _rotated_covariance(cov, rot)), (-theta, _rotated_covariance(cov, rot.T))):
            c, s = math.cos(angle), math.sin(angle)
            old = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            assert got.tobytes() == (old @ cov @ old.T).tobytes()
    isotropic = np.diag([0.04, 0.04, 0.001])
    assert _rotated_covariance(isotropic, _rotation(0.6, 0.8)) is isotropic


def test_the_mappers_float_steps_are_the_pose_algebras_to_the_bit():
    from mapping.mapper import _between, _step

    rng = np.random.default_rng(8)
    params = MapperParams()
    for _ in range(2000):
        a, b = rng.uniform(-50.0, 50.0, 3), rng.uniform(-50.0, 50.0, 3)
        a[2], b[2] = wrap_angle(a[2]), wrap_angle(b[2])
        step = _step(a, b)
        assert np.array(step).tobytes() == compose(invert(a), b).tobytes() == _between(a, b).tobytes()
        x, y, theta = step
        nested = params._odometry_covariance(x, y, theta)
        sxy = params.odometry_std[0] + params.odometry_per_metre[0] * math.hypot(x, y) + \
            params.odometry_per_rad[0] * abs(theta)
        sth = params.odometry_std[1] + params.odometry_per_metre[1] * math.hypot(x, y) + \
            params.odometry_per_rad[1] * abs(theta)
        expected = np.array([[sxy * sxy, 0.0, 0.0], [0.0, sxy * sxy, 0.0], [0.0, 0.0, sth * sth]])
        assert nested.tobytes() == expected.tobytes() and nested.flags.c_contiguous
        assert params.odometry_covariance(step).tobytes() == expected.tobytes()
