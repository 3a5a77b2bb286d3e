"""mapping.scanmatch: the dense refinement of a motion between two scans of one sensor."""

import math

import numpy as np
import pytest

import mapping.scanmatch as scanmatch
from fixtures.world import Wall, World, raycast
from mapping.lineset import compose, invert
from mapping.scanmatch import ScanMatchParams, dense_scan, refine_motion

ANGLES = np.radians(np.arange(-90.0, 90.25, 0.5))
SENSOR = (0.0, 0.0, -math.pi / 2)  # the scan frame in the robot frame (raycast takes robot poses)
ROOM = World(walls=(Wall(1, (-4, -3), (6, -3)), Wall(2, (6, -3), (6, 5)), Wall(3, (6, 5), (-4, 5)),
                    Wall(4, (-4, 5), (-4, -3)), Wall(5, (1.0, 1.0), (2.0, 1.5)), Wall(6, (-2.0, 2.0), (-1.0, 3.0))),
             path=np.zeros((2, 2)))
CORRIDOR = World(walls=(Wall(1, (-1.5, -40.0), (-1.5, 40.0)), Wall(2, (1.5, -40.0), (1.5, 40.0))),
                 path=np.zeros((2, 2)))


@pytest.fixture(params=["numpy", "compiled"])
def path(request, monkeypatch):
    """Each test on the numpy path and on the compiled kernels."""
    if request.param == "compiled":
        assert scanmatch.load_compiled()
        monkeypatch.setattr(scanmatch, "_KERNELS", scanmatch._KERNELS)
    else:
        monkeypatch.setattr(scanmatch, "_KERNELS", None)
    return request.param


def scan_at(world, robot, noise=0.0, seed=0):
    ranges, _ = raycast(world, robot, ANGLES)
    return ranges + np.random.default_rng(seed).normal(0.0, noise, ranges.shape)


def true_motion(robot_a, robot_b):
    return compose(invert(compose(robot_a, SENSOR)), compose(robot_b, SENSOR))


def test_a_known_rigid_motion_is_recovered_from_a_prior_off_by_centimetres(path):
    a, b = (0.0, 0.0, 0.3), (0.12, 0.05, 0.33)
    earlier, later = dense_scan(scan_at(ROOM, a, 0.01, 1), ANGLES), dense_scan(scan_at(ROOM, b, 0.01, 2), ANGLES)
    truth = true_motion(a, b)
    prior = truth + (0.05, -0.04, math.radians(1.5))
    motion = refine_motion(earlier, later, prior, np.diag([0.1, 0.1, 0.05]) ** 2)
    assert math.hypot(*(motion.pose[:2] - truth[:2])) < 0.003
    assert abs(motion.pose[2] - truth[2]) < math.radians(0.05)
    assert not motion.degenerate and motion.matched > 300 and motion.support > 0.9
    assert np.all(np.linalg.eigvalsh(motion.covariance) > 0)


def test_a_static_scan_stays_put(path):
    robot = (0.5, -0.5, 1.0)
    earlier = dense_scan(scan_at(ROOM, robot, 0.01, 3), ANGLES)
    later = dense_scan(scan_at(ROOM, robot, 0.01, 4), ANGLES)
    motion = refine_motion(earlier, later, (0.03, 0.02, -0.01), np.eye(3) * 0.01)
    assert math.hypot(motion.x, motion.y) < 0.002 and abs(motion.theta) < math.radians(0.05)


def test_the_prior_holds_the_direction_a_corridor_leaves_free(path):
    # noiseless: the walls' normals are exact, so the readings say nothing along the axis
    robot = (0.3, 0.0, math.pi / 2)  # looking along the corridor (+y)
    earlier, later = dense_scan(scan_at(CORRIDOR, robot), ANGLES), dense_scan(scan_at(CORRIDOR, robot), ANGLES)
    prior = np.array([0.05, 0.2, 0.0])  # scan frame: x across the corridor, y along it
    motion = refine_motion(earlier, later, prior, np.diag([0.1, 0.05, 0.02]) ** 2)
    assert abs(motion.x) < 0.002  # across: the walls fix it
    assert abs(motion.y - 0.2) < 0.005  # along: the prior's
    assert motion.degenerate
    assert math.sqrt(motion.covariance[1, 1]) > 0.9 * 0.05  # the prior's uncertainty remains there


def test_too_few_readings_in_common_give_the_prior(path):
    ranges = np.full(ANGLES.shape, np.inf)
    ranges[:10] = 2.0
    empty = dense_scan(ranges, ANGLES)
    room = dense_scan(scan_at(ROOM, (0.0, 0.0, 0.0)), ANGLES)
    cov = np.eye(3) * 0.01
    motion = refine_motion(room, empty, (0.1, 0.0, 0.0), cov)
    assert motion.matched == 0 and motion.degenerate and motion.support == 0.0
    assert np.array_equal(motion.pose, [0.1, 0.0, 0.0]) and np.array_equal(motion.covariance, cov)


def test_no_returns_and_gaps_have_no_points_and_no_surface(path):
    ranges = np.full(ANGLES.shape, 3.0)
    ranges[100] = np.inf
    ranges[200] = 40.0  # beyond max_range (30 m)
    ranges[300] = 6.0  # a jump: not on its neighbours' surface
    prepared = dense_scan(ranges, ANGLES, ScanMatchParams(window=2))
    assert np.isnan(prepared.points[[100, 200]]).all() and not np.isnan(prepared.points[300]).any()
    no_surface = np.isnan(prepared.normals[:, 0])
    near = np.zeros(len(ANGLES), dtype=bool)
    near[:2] = near[-2:] = True  # the first and last beams have no neighbours on one side
    for beam in (100, 200, 300):
        near[beam - 2:beam + 3] = True
    assert np.array_equal(no_surface, near)
    assert np.array_equal(np.isnan(prepared.centres[:, 0]), near)
    # a circle about the sensor: its normals point along the beams, its centres just inside it
    assert np.allclose(np.abs(np.sum(prepared.normals[10] * prepared.points[10] / 3.0)), 1.0)
    assert 2.99 < math.hypot(*prepared.centres[10]) < 3.0


def test_the_compiled_kernels_give_the_numpy_paths_motion(monkeypatch):
    a, b = (0.0, 0.0, 0.3), (0.25, -0.1, 0.2)
    ranges_a, ranges_b = scan_at(ROOM, a, 0.02, 5), scan_at(ROOM, b, 0.02, 6)
    ranges_b[50:60] = np.inf
    ranges_b.setflags(write=False)  # a driver scan's are read-only
    prior, cov = true_motion(a, b) + (0.03, 0.03, 0.02), np.diag([0.2, 0.2, 0.1]) ** 2
    out = {}
    for name in ("numpy", "compiled"):
        if name == "compiled":
            assert scanmatch.load_compiled()
            monkeypatch.setattr(scanmatch, "_KERNELS", scanmatch._KERNELS)
        else:
            monkeypatch.setattr(scanmatch, "_KERNELS", None)
        earlier, later = dense_scan(ranges_a, ANGLES), dense_scan(ranges_b, ANGLES)
        out[name] = (earlier, refine_motion(earlier, later, prior, cov))
    (e0, m0), (e1, m1) = out["numpy"], out["compiled"]
    assert np.array_equal(e0.points, e1.points, equal_nan=True)
    assert np.allclose(e0.centres, e1.centres, equal_nan=True, atol=1e-12)
    assert np.allclose(e0.normals, e1.normals, equal_nan=True, atol=1e-12)
    assert np.allclose(m0.pose, m1.pose, atol=1e-9) and np.allclose(m0.covariance, m1.covariance, rtol=1e-6)
    assert (m0.matched, m0.degenerate) == (m1.matched, m1.degenerate)


def test_bad_input_is_refused_with_what_is_wrong(path):
    room = dense_scan(scan_at(ROOM, (0.0, 0.0, 0.0)), ANGLES)
    with pytest.raises(ValueError, match="one shape"):
        dense_scan(np.ones(10), ANGLES)
    for angles in (np.array([0.0, 0.1, 0.3, 0.4]), np.array([0.0, np.nan, 0.2, 0.3])):
        with pytest.raises(ValueError, match="evenly spaced"):
            dense_scan(np.ones(4), angles)
    with pytest.raises(ValueError, match="at least 3"):
        dense_scan(np.ones(2), np.array([0.0, 0.1]))
    with pytest.raises(ValueError, match="positive definite"):
        refine_motion(room, room, (0.0, 0.0, 0.0), np.diag([1.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match="positive definite"):
        refine_motion(room, room, (0.0, 0.0, 0.0), np.array([[1.0, 0.5, 0], [0, 1.0, 0], [0, 0, 1.0]]))
    with pytest.raises(ValueError, match="positive definite"):
        refine_motion(room, room, (0.0, 0.0, 0.0), np.diag([1.0, math.inf, 1.0]))
    with pytest.raises(ValueError, match="3x3"):
        refine_motion(room, room, (0.0, 0.0, 0.0), np.eye(2))
    with pytest.raises(ValueError, match="finite"):
        refine_motion(room, room, (math.nan, 0.0, 0.0), np.eye(3))
    coarse = dense_scan(np.ones(181), np.radians(np.arange(-90.0, 90.5, 1.0)))
    with pytest.raises(ValueError, match="one sensor"):
        refine_motion(room, coarse, (0.0, 0.0, 0.0), np.eye(3))
    for bad in (dict(sigma_floor=0.0), dict(robust_scale=math.inf), dict(iterations=0), dict(min_points=1.5),
                dict(min_range=40.0), dict(max_distance=-1.0), dict(window=0)):
        with pytest.raises(ValueError, match="ScanMatchParams"):
            ScanMatchParams(**bad)


def test_the_beams_kept_between_scans_follow_the_angles(monkeypatch):
    """The compiled path keeps the beams' cos/sin for the next scan with the same angles: a
    scan with other angles of the same count gets its own, and uneven ones still raise."""
    assert scanmatch.load_compiled()
    monkeypatch.setattr(scanmatch, "_KERNELS", scanmatch._KERNELS)
    ranges = scan_at(ROOM, (0.0, 0.0, 0.0))
    first = dense_scan(ranges, ANGLES)
    turned = ANGLES + 0.1
    second = dense_scan(ranges, turned)
    finite = np.isfinite(ranges)
    assert np.allclose(first.points[finite, 0], ranges[finite] * np.cos(ANGLES[finite]), atol=1e-12)
    assert np.allclose(second.points[finite, 0], ranges[finite] * np.cos(turned[finite]), atol=1e-12)
    assert second.first_angle == pytest.approx(turned[0])
    assert np.array_equal(dense_scan(ranges, ANGLES).points, first.points, equal_nan=True)
    uneven = ANGLES.copy()
    uneven[100] += 0.004
    with pytest.raises(ValueError, match="evenly spaced"):
        dense_scan(ranges, uneven)


def test_a_readings_bearing_follows_a_small_turn_to_first_order_and_a_large_one_exactly():
    rng = np.random.default_rng(3)
    bearing = rng.uniform(-1.5, 1.5, 200)
    dist = rng.uniform(1.0, 8.0, 200)
    lx, ly = dist * np.cos(bearing), dist * np.sin(bearing)

    def moved(dx, dy, dtheta):
        c, s = math.cos(dtheta), math.sin(dtheta)
        return c * lx - s * ly + dx, s * lx + c * ly + dy

    qx, qy = moved(0.002, -0.001, 0.004)  # a Gauss-Newton step late on: turns under 0.01 rad
    assert np.allclose(scanmatch._turned(bearing, (lx, ly), qx, qy), np.arctan2(qy, qx), rtol=0, atol=1e-6)
    qx, qy = moved(0.0, 0.0, 0.3)  # beyond the first order's reach: atan2 itself
    assert np.array_equal(scanmatch._turned(bearing, (lx, ly), qx, qy), np.arctan2(qy, qx))


def test_the_residuals_median_is_numpys_to_the_bit():
    """The refinement's robust scale takes the median by an in-place selection: the value
    np.median gives, for odd and even counts, ties and a few readings."""
    from mapping._scanmatch_numba import _median
    rng = np.random.default_rng(7)
    for n in (1, 2, 3, 4, 5, 10, 11, 300, 301):
        for values in (np.abs(rng.normal(0.0, 0.01, n)), np.round(rng.uniform(0.0, 0.05, n), 3)):
            assert _median(values.copy(), n) == np.median(values)
    values = np.array([0.3, 0.1, 0.2, 9.0, 9.0])  # only the first n count
    assert _median(values, 3) == 0.2


def test_neighbours_join_where_they_are_within_the_gap_to_the_last_bit():
    """dense_scan's neighbour test decides most pairs on squared distances: pairs at the gap,
    where the rounded squares and the distance itself disagree, are joined as the distance
    says (as before)."""
    assert scanmatch.load_compiled()
    from mapping import _scanmatch_numba
    gap = 0.3
    # hypot(dx, dy) <= 0.3 but dx^2 + dy^2 > 0.09 as rounded; then a pair clearly apart
    for dx, dy in ((0.2824366630510006, -0.10114114575490801), (0.2944757657346484, 0.057306399249930876),
                   (0.3, 0.0), (np.nextafter(0.3, 1.0), 0.0), (0.31, 0.0)):
        # beam 0 at the origin, beam 1 at (dx, dy), beam 2 a centimetre on: beam 1's piece
        # exists where beams 0 and 1 are joined
        ranges, cos_a, sin_a = np.array([0.0, 1.0, 1.0]), np.array([1.0, dx, dx + 0.01]), np.array([0.0, dy, dy])
        centres = _scanmatch_numba.dense_scan(ranges, cos_a, sin_a, 0.0, 30.0, gap, 1)[1]
        assert (not np.isnan(centres[1, 0])) == (math.hypot(dx, dy) <= gap), (dx, dy)


def test_a_step_below_what_the_readings_resolve_ends_the_iterations(path):
    """Gauss-Newton stops once a step moves under `_STEP_DONE` (a few mm, a fraction of a
    milliradian): a static scan from a right prior is done after its first step, a prior
    off by centimetres is not (and still ends within 3 mm)."""
    robot = (0.5, -0.5, 1.0)
    earlier = dense_scan(scan_at(ROOM, robot, 0.01, 3), ANGLES)
    later = dense_scan(scan_at(ROOM, robot, 0.01, 4), ANGLES)
    cov = np.diag([0.05, 0.05, 0.02]) ** 2
    once = refine_motion(earlier, later, (0.0, 0.0, 0.0), cov, ScanMatchParams(iterations=1))
    assert 1e-4 < math.hypot(once.x, once.y) < 5e-3  # a step the old 0.1 mm rule would have gone on from
    assert np.array_equal(refine_motion(earlier, later, (0.0, 0.0, 0.0), cov).pose, once.pose)
    far = (0.06, -0.04, 0.02)
    first = refine_motion(earlier, later, far, cov, ScanMatchParams(iterations=1))
    settled = refine_motion(earlier, later, far, cov)
    assert not np.array_equal(settled.pose, first.pose)
    assert math.hypot(settled.x, settled.y) < 0.003 and abs(settled.theta) < math.radians(0.05)


def test_the_mappers_dense_scan_is_dense_scans_to_the_bit(monkeypatch):
    # dense_scan_own skips dense_scan's conversions for the mapper's own arrays; without the
    # compiled kernels or with mismatched shapes it is dense_scan (which raises)
    from mapping.scanmatch import dense_scan_own

    assert scanmatch.load_compiled()
    p = ScanMatchParams()
    for kernels in (scanmatch._KERNELS, None):
        monkeypatch.setattr(scanmatch, "_KERNELS", kernels)
        for k, robot in enumerate([(0.0, 0.0, 0.0), (1.0, 0.5, 0.3), (-2.0, 1.0, 2.5)]):
            ranges = np.ascontiguousarray(scan_at(ROOM, robot, noise=0.01, seed=k))
            ranges[[5, 6, 40]] = np.nan  # no returns
            want, got = dense_scan(ranges, ANGLES, p), dense_scan_own(ranges, ANGLES, p)
            for name in ("points", "centres", "normals"):
                x, y = getattr(want, name), getattr(got, name)
                assert x.shape == y.shape and x.tobytes() == y.tobytes(), name
            assert (got.first_angle, got.step) == (want.first_angle, want.step)
        with pytest.raises(ValueError, match="one shape"):
            dense_scan_own(np.ones(10), ANGLES, p)


def test_the_refinements_weighted_sums_are_the_loop_over_a_and_b_to_the_bit():
    # _weighted_sums keeps the sums in locals; each term and each sum's order is the loop's
    # that wrote them into the arrays element by element
    from mapping import _scanmatch_numba as kernels

    rng = np.random.default_rng(11)
    for m in (1, 7, 361):
        res = rng.normal(0.0, 0.03, m)
        jac = np.column_stack([rng.normal(size=m), rng.normal(size=m), rng.normal(0.0, 5.0, m)])
        matched = max(1, m - 3)
        sigma, share, inv_c2 = 0.013, 0.2, 1.0 / 0.05 ** 2
        grad, info = np.full(3, np.nan), np.full((3, 3), np.nan)
        kernels._weighted_sums(res, jac, matched, sigma, share, inv_c2, grad, info)
        old_grad, old_info = np.zeros(3), np.zeros((3, 3))
        for j in range(matched):
            e = float(res[j])
            w = share / (sigma * sigma * (1.0 + e * e * inv_c2))
            for a in range(3):
                old_grad[a] += w * float(jac[j, a]) * e
                for b in range(a, 3):
                    old_info[a, b] += w * float(jac[j, a]) * float(jac[j, b])
        old_info[1, 0], old_info[2, 0], old_info[2, 1] = old_info[0, 1], old_info[0, 2], old_info[1, 2]
        assert grad.tobytes() == old_grad.tobytes() and info.tobytes() == old_info.tobytes()


@pytest.mark.parametrize("compiled", [True, False])
def test_the_dense_scan_fused_with_its_refinement_is_the_two_calls_to_the_bit(monkeypatch, compiled):
    # dense_refined_own: one compiled call for the scan's readings and its refinement, the
    # same DenseScan and Motion as dense_scan then refine_motion; other beams still raise
    from mapping.scanmatch import dense_refined_own, refine_checked

    assert scanmatch.load_compiled()
    monkeypatch.setattr(scanmatch, "_KERNELS", scanmatch._KERNELS if compiled else None)
    p = ScanMatchParams()
    cov = np.diag([0.01, 0.01, 0.003])
    earlier = dense_scan(scan_at(ROOM, (0.0, 0.0, 0.0), noise=0.005, seed=1), ANGLES, p)
    moves = [((0.1, 0.05, 0.02), p), ((0.3, -0.1, 0.1), p), ((0.0, 0.0, 0.0), ScanMatchParams(min_points=400))]
    for k, (robot, params) in enumerate(moves):
        ranges = np.ascontiguousarray(scan_at(ROOM, robot, noise=0.005, seed=k + 2))
        prior = np.array(true_motion((0.0, 0.0, 0.0), robot)) + 0.01
        scan, motion = dense_refined_own(earlier, ranges, ANGLES, prior, cov, params)
        want_scan = dense_scan(ranges, ANGLES, params)
        want = refine_checked(earlier, want_scan, prior, cov, params)
        for name in ("points", "centres", "normals"):
            assert getattr(scan, name).tobytes() == getattr(want_scan, name).tobytes(), name
        assert (scan.first_angle, scan.step) == (want_scan.first_angle, want_scan.step)
        assert (motion.x, motion.y, motion.theta, motion.degenerate, motion.matched, motion.support) == \
            (want.x, want.y, want.theta, want.degenerate, want.matched, want.support)
        assert motion.covariance.tobytes() == want.covariance.tobytes()
        assert motion.matched == (0 if params.min_points == 400 else motion.matched) and (k < 2) == (motion.matched > 0)
    finer = np.radians(np.arange(-90.0, 90.1, 0.25))
    with pytest.raises(ValueError, match="one sensor"):
        dense_refined_own(earlier, np.full(finer.shape, 3.0), finer, np.zeros(3), cov, p)
