"""Rigid motion from lines (mapping.registration.register) on synthetic line sets: exact
recovery, a big step from a poor prior, outlier lines, a corridor's degeneracy, the
covariance against noise, empty inputs and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.lineset import LineSet, compose, invert, wrap_angle
from mapping.registration import Motion, RegistrationParams, register

#: An L-shaped room with a pillar and a cabinet (world frame, metres): no symmetry that
#: would let another pose explain the walls as well.
ROOM = np.array([
    [(0, 0), (8, 0)], [(8, 0), (8, 3)], [(8, 3), (4, 3)], [(4, 3), (4, 7)], [(4, 7), (0, 7)], [(0, 7), (0, 0)],
    [(2, 2), (2.6, 2)], [(2.6, 2), (2.6, 2.8)], [(6, 0.8), (7.2, 0.8)],
], dtype=float)


def lineset(segments, pose=(0.0, 0.0, 0.0), noise: float = 0.0, rng=None, per_metre: int = 40,
            r_sigma: float = 0.0) -> LineSet:
    """The lines along ``segments`` (world frame) seen from ``pose`` (the set's frame in the
    world), with readings every 1/per_metre m moved across the line by Gaussian ``noise`` (m)."""
    inv = invert(pose)
    c, s = math.cos(inv[2]), math.sin(inv[2])
    rot = np.array([[c, -s], [s, c]])
    segs = np.asarray(segments, float) @ rot.T + inv[:2]
    rs, alphas, pts, owner, counts = [], [], [], [], []
    for i, (a, b) in enumerate(segs):
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([d[1], -d[0]])
        r = float(n @ a)
        if r < 0:
            n, r = -n, -r
        rs.append(r)
        alphas.append(math.atan2(n[1], n[0]))
        k = max(int(np.linalg.norm(b - a) * per_metre), 3)
        t = np.linspace(0, 1, k)[:, None]
        p = a + t * (b - a)
        if noise:
            p = p + rng.normal(0, noise, (k, 1)) * n
        pts.append(p)
        owner.append(np.full(k, i))
        counts.append(k)
    cov = np.tile(np.diag([max(r_sigma, 1e-9) ** 2, 1e-12]), (len(rs), 1, 1))
    return LineSet(np.array(rs), np.array(alphas), cov, segs.copy(), np.arange(len(rs)),
                   np.concatenate(pts), np.concatenate(owner), np.array(counts))


def error(motion: Motion, truth) -> np.ndarray:
    e = compose(invert(truth), motion.pose)
    return np.array([math.hypot(e[0], e[1]), abs(float(wrap_angle(e[2])))])


def test_exact_recovery_of_a_known_motion():
    truth = (3.1, 1.7, 0.4)
    scan = lineset(ROOM, truth)
    motion = register(scan, lineset(ROOM), prior=(3.0, 1.8, 0.35), prior_covariance=np.diag([0.04, 0.04, 0.01]))
    assert error(motion, truth)[0] < 1e-6 and error(motion, truth)[1] < 1e-7
    assert motion.matched == len(ROOM) and not motion.degenerate and motion.support == pytest.approx(1.0)


def test_without_readings_the_segments_serve():
    truth = (3.1, 1.7, 0.4)
    full = lineset(ROOM, truth)
    scan = LineSet(full.r, full.alpha, full.covariance, full.segments, full.segment_line, np.zeros((0, 2)),
                   np.zeros(0, dtype=np.intp), full.n_points)
    motion = register(scan, lineset(ROOM), prior=(3.0, 1.8, 0.35), prior_covariance=np.diag([0.04, 0.04, 0.01]))
    assert error(motion, truth)[0] < 1e-6 and error(motion, truth)[1] < 1e-7


def test_a_one_metre_forty_degree_step_from_a_poor_prior():
    start, step = np.array([2.0, 1.5, 0.2]), np.array([0.8, 0.6, math.radians(40)])
    truth = compose(start, step)
    reference = lineset(ROOM).transformed(invert(start))  # the reference in the start's frame
    motion = register(lineset(ROOM, truth), reference, prior=(0.0, 0.0, 0.0),
                      prior_covariance=np.diag([1.0, 1.0, 1.0]))
    assert error(motion, step)[0] < 1e-5 and error(motion, step)[1] < 1e-6


def test_the_prior_breaks_a_symmetry():
    """A square room looks the same turned by 90 degrees: the hypothesis nearest the prior wins."""
    square = np.array([[(0, 0), (5, 0)], [(5, 0), (5, 5)], [(5, 5), (0, 5)], [(0, 5), (0, 0)]], float)
    truth = (2.5, 2.5, math.radians(30))
    for prior_theta in (math.radians(10), math.radians(100)):
        motion = register(lineset(square, truth), lineset(square), prior=(2.5, 2.5, prior_theta),
                          prior_covariance=np.diag([0.01, 0.01, 0.3]))
        assert abs(wrap_angle(motion.theta - prior_theta)) < math.radians(25)
        assert abs(wrap_angle(motion.theta - math.radians(30)) % (math.pi / 2)) < 1e-6 or \
            abs(abs(wrap_angle(motion.theta - math.radians(30)) % (math.pi / 2)) - math.pi / 2) < 1e-6


def test_outlier_lines_do_not_pull():
    rng = np.random.default_rng(3)
    truth = (5.5, 1.2, -0.3)
    clutter = np.array([[(1.0, 5.0), (2.5, 5.6)], [(5.0, 1.5), (5.3, 2.6)], [(0.5, 0.5), (1.5, 1.2)]])
    scan = lineset(np.concatenate([ROOM[:6], clutter]), truth, noise=0.005, rng=rng)
    ghosts = np.array([[(3.0, 4.5), (3.0, 6.5)], [(6.5, 2.0), (7.5, 2.4)]])  # in the map, not seen now
    reference = lineset(np.concatenate([ROOM, ghosts]))
    motion = register(scan, reference, prior=(5.3, 1.0, -0.2), prior_covariance=np.diag([0.1, 0.1, 0.05]))
    e = error(motion, truth)
    assert e[0] < 0.005 and e[1] < math.radians(0.1)
    assert motion.matched == 6


def test_corridor_along_its_axis_is_degenerate_and_the_prior_fills_in():
    corridor = np.array([[(-20, 0), (20, 0)], [(-20, 2), (20, 2)]], float)
    truth = (0.5, 1.0, 0.05)
    prior, sigma = (0.0, 0.9, 0.0), 0.1
    motion = register(lineset(corridor, truth), lineset(corridor), prior=prior,
                      prior_covariance=np.diag([sigma ** 2, sigma ** 2, 0.01]))
    assert motion.degenerate
    assert motion.y == pytest.approx(1.0, abs=1e-5) and motion.theta == pytest.approx(0.05, abs=1e-6)
    assert abs(motion.x - prior[0]) < 0.05  # along the axis the lines say nothing: the prior stays
    assert math.sqrt(motion.covariance[0, 0]) == pytest.approx(sigma, rel=0.05)
    assert math.sqrt(motion.covariance[1, 1]) < sigma / 20


def test_one_wall_is_degenerate_and_two_are_not():
    truth = (3.0, 2.0, 0.1)
    kwargs = dict(prior=(3.05, 1.95, 0.12), prior_covariance=np.diag([0.01, 0.01, 0.01]))
    assert register(lineset(ROOM[:1], truth), lineset(ROOM), **kwargs).degenerate
    assert not register(lineset(ROOM[:2], truth), lineset(ROOM), **kwargs).degenerate


def test_covariance_matches_the_spread_under_noise():
    rng = np.random.default_rng(7)
    truth, noise = np.array([3.0, 1.5, 0.3]), 0.01
    reference = lineset(ROOM)
    errors, covs = [], []
    for _ in range(60):
        motion = register(lineset(ROOM, truth, noise=noise, rng=rng, per_metre=10), reference,
                          prior=truth + [0.05, -0.05, 0.02], prior_covariance=np.diag([1.0, 1.0, 1.0]))
        errors.append(motion.pose - truth)
        covs.append(motion.covariance)
    spread = np.std(errors, axis=0)
    predicted = np.sqrt(np.diag(np.mean(covs, axis=0)))
    assert np.all(spread / predicted > 0.6) and np.all(spread / predicted < 1.6), (spread, predicted)


def test_reference_uncertainty_widens_the_covariance():
    truth = (3.0, 1.5, 0.3)
    sharp = register(lineset(ROOM, truth), lineset(ROOM), prior=truth)
    vague = register(lineset(ROOM, truth), lineset(ROOM, r_sigma=0.05), prior=truth)
    assert np.trace(vague.covariance[:2, :2]) > 10 * np.trace(sharp.covariance[:2, :2])


@pytest.mark.parametrize("which", ["scan", "reference"])
def test_empty_inputs_give_the_prior(which):
    full, empty = lineset(ROOM), LineSet.empty()
    scan, reference = (empty, full) if which == "scan" else (full, empty)
    cov = np.diag([0.04, 0.09, 0.01])
    motion = register(scan, reference, prior=(1.0, 2.0, 0.5), prior_covariance=cov)
    assert (motion.x, motion.y, motion.theta) == (1.0, 2.0, 0.5)
    assert motion.degenerate and motion.matched == 0 and motion.support == 0.0
    # the xy block is rotated in and out of the prior's frame: the same covariance back
    assert np.allclose(motion.covariance, cov, atol=1e-9)


def test_no_line_matches_gives_the_prior():
    far = np.array([[(50, 50), (52, 50)], [(52, 50), (52, 53)]], float)
    motion = register(lineset(far), lineset(ROOM), prior=(0.0, 0.0, 0.0), prior_covariance=np.eye(3) * 0.01)
    assert motion.matched == 0 and motion.degenerate and np.allclose(motion.pose, 0.0)


def test_bad_input_names_what_is_wrong():
    with pytest.raises(ValueError, match="prior_covariance must be a finite 3x3"):
        register(lineset(ROOM), lineset(ROOM), prior_covariance=np.eye(2))
    with pytest.raises(ValueError, match=r"RegistrationParams.r_gate must be a finite number > 0"):
        RegistrationParams(r_gate=0.0)
    with pytest.raises(ValueError, match=r"RegistrationParams.accept_support must be a fraction"):
        RegistrationParams(accept_support=1.5)
    with pytest.raises(ValueError, match=r"RegistrationParams.iterations must be an integer >= 1"):
        RegistrationParams(iterations=0)


def test_the_compiled_fast_path_gives_the_numpy_motion():
    pytest.importorskip("numba")
    rng = np.random.default_rng(5)
    corridor = np.array([[(-20, 0), (20, 0)], [(-20, 2), (20, 2)]], float)
    cases = [(ROOM, (3.1, 1.7, 0.4), (3.0, 1.8, 0.35), 0.005),          # fast path
             (ROOM, (2.8, 2.1, 1.1), (2.0, 1.5, 0.2), 0.005),           # global search
             (corridor, (0.5, 1.0, 0.05), (0.0, 0.9, 0.0), 0.0)]        # degenerate
    for segments, truth, prior, noise in cases:
        scan, reference = lineset(segments, truth, noise=noise, rng=rng), lineset(segments, r_sigma=0.01)
        kwargs = dict(prior=prior, prior_covariance=np.diag([0.25, 0.25, 0.3]))
        numpy_motion = register(scan, reference, compiled=False, **kwargs)
        compiled_motion = register(scan, reference, compiled=True, **kwargs)
        assert np.allclose(numpy_motion.pose, compiled_motion.pose, atol=1e-9)
        assert np.allclose(numpy_motion.covariance, compiled_motion.covariance, rtol=1e-6, atol=1e-15)
        assert (numpy_motion.degenerate, numpy_motion.matched, numpy_motion.support) == \
            (compiled_motion.degenerate, compiled_motion.matched, pytest.approx(compiled_motion.support))


def test_the_compiled_closed_form_algebra_matches_numpy():
    pytest.importorskip("numba")
    from mapping import _registration_numba as kernels

    rng = np.random.default_rng(9)
    for scale in (1.0, 1e-6, 1e6):
        a = rng.normal(size=(3, 3))
        spd = scale * (a @ a.T + 0.1 * np.eye(3))
        assert np.allclose(kernels._inverse3(spd), np.linalg.inv(spd), rtol=1e-9)
        assert kernels._smallest_eigenvalue3(spd) == pytest.approx(np.linalg.eigvalsh(spd)[0], rel=1e-6)
        theta = float(rng.uniform(-math.pi, math.pi))
        rot = np.eye(3)
        rot[:2, :2] = [[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]]
        assert np.allclose(kernels._rotate_covariance(spd, theta), rot @ spd @ rot.T, rtol=1e-12)
    # a corridor's information: one direction (nearly) unconstrained, and a diagonal one
    corridor = np.diag([4e4, 1e-3, 2e3])
    corridor[0, 2] = corridor[2, 0] = 50.0
    assert kernels._smallest_eigenvalue3(corridor) == pytest.approx(np.linalg.eigvalsh(corridor)[0], abs=1e-8)
    assert kernels._smallest_eigenvalue3(np.diag([3.0, 0.5, 2.0])) == 0.5


def test_the_compiled_path_without_a_prior_covariance_gives_the_numpy_motion():
    pytest.importorskip("numba")
    scan, reference = lineset(ROOM, (3.1, 1.7, 0.4)), lineset(ROOM, r_sigma=0.01)
    numpy_motion = register(scan, reference, prior=(3.0, 1.8, 0.35), compiled=False)
    compiled_motion = register(scan, reference, prior=(3.0, 1.8, 0.35), compiled=True)
    assert np.allclose(numpy_motion.pose, compiled_motion.pose, atol=1e-9)
    assert np.allclose(numpy_motion.covariance, compiled_motion.covariance, rtol=1e-6, atol=1e-15)


def test_the_compiled_score_gives_the_numpy_score():
    pytest.importorskip("numba")
    from mapping import _registration_numba as kernels
    from mapping.registration import _prepare_reference, _prepare_scan, _score

    rng = np.random.default_rng(4)
    scan, reference = lineset(ROOM, (2.8, 2.1, 1.1), noise=0.005, rng=rng), lineset(ROOM, r_sigma=0.01)
    prior = np.array([2.0, 1.5, 0.2])
    lines, ref, p = _prepare_scan(scan, 0.005), _prepare_reference(reference, prior), RegistrationParams()
    truth = compose(invert(prior), (2.8, 2.1, 1.1))
    poses = np.vstack([truth, np.zeros(3), rng.normal(0, [0.5, 0.5, 0.5], (200, 3))])
    expected = _score(lines, ref, poses, p)
    got = kernels.score(lines.alpha, lines.r, lines.ends, lines.length, ref.alpha, ref.r, ref.normal, ref.lo, ref.hi,
                        poses, p.alpha_gate, p.r_gate, p.extent_margin)
    assert np.allclose(got, expected, rtol=1e-12, atol=1e-12)
    assert got[0] == pytest.approx(lines.length.sum()) and got[1] < got[0]  # all agrees at the truth only


def test_the_compiled_global_search_gives_the_numpy_hypotheses_and_fits():
    pytest.importorskip("numba")
    from mapping import _registration_numba as kernels
    from mapping.registration import (
        _global_candidates_compiled,
        _hypotheses,
        _prepare_reference,
        _prepare_scan,
        _refine,
        _score,
    )

    rng = np.random.default_rng(8)
    p = RegistrationParams()
    # the room, and the room beside three copies of itself (a reference of 36 lines: more
    # than 128 votes near a rotation peak, numpy's pairwise summation beyond one block)
    copies = np.concatenate([ROOM + offset for offset in ((0, 0), (9, 0), (0, 8), (9, 8))])
    for segments in (ROOM, copies):
        scan = lineset(ROOM, (2.8, 2.1, 1.1), noise=0.005, rng=rng)
        reference = lineset(segments, r_sigma=0.01)
        prior = np.array([2.0, 1.5, 0.2])
        lines, ref = _prepare_scan(scan, p.sigma_floor), _prepare_reference(reference, prior)
        expected = _hypotheses(lines, ref, p)
        got = kernels.hypotheses(lines.alpha, lines.r, lines.length, ref.alpha, ref.r, ref.normal, ref.length,
                                 p.alpha_gate, p.rotation_bin, p.rotations, p.anchors, p.min_pair_angle, p.max_step)
        assert len(expected) > 10 and np.array_equal(got, expected)  # the same poses, in the same order
        prior_info = np.diag([4.0, 4.0, 3.0])
        order = np.argsort(-_score(lines, ref, expected, p), kind="stable")[: p.refine_best]
        fits = _global_candidates_compiled(kernels, lines, ref, prior_info, p)
        assert len(fits) == p.refine_best
        for k, fit in zip(order, fits, strict=True):
            numpy_fit = _refine(lines, ref, expected[k], prior_info, p)
            assert np.allclose(fit.pose, numpy_fit.pose, atol=1e-9)
            assert (fit.matched, fit.support) == (numpy_fit.matched, pytest.approx(numpy_fit.support))


def test_the_compiled_sum_adds_in_numpys_order():
    pytest.importorskip("numba")
    from mapping._registration_numba import _pairwise_sum

    rng = np.random.default_rng(2)
    for n in (0, 1, 7, 8, 9, 127, 128, 129, 300, 1031):
        x = rng.normal(size=n) * 10.0 ** rng.uniform(-6, 6, size=n)  # wide magnitudes: order shows in the bits
        assert _pairwise_sum(x, n) == x.sum()


def test_a_sudden_turn_on_the_spot_is_found_though_the_prior_says_straight_on():
    # The synthetic path's corners: the sensor turns 90 degrees between two scans while the
    # constant-velocity prior (0.3 m, 15 deg) expects no turn, 6 sigma away: beyond
    # prior_gate, where only the turn's own rule (turn_cost) keeps the hypothesis.
    truth = (3.0, 2.0, math.pi / 2)
    prior, cov = (3.0, 2.0, 0.0), np.diag([0.09, 0.09, math.radians(15.0) ** 2])
    scan, reference = lineset(ROOM, truth), lineset(ROOM, r_sigma=0.01)
    for compiled in (False, True):
        if compiled:
            pytest.importorskip("numba")
        motion = register(scan, reference, prior=prior, prior_covariance=cov, compiled=compiled)
        assert np.all(error(motion, truth) < [0.01, math.radians(0.2)]), motion.pose
        # without the rule the turn is out of reach: the prior's straight-on answer stands
        strict = register(scan, reference, prior=prior, prior_covariance=cov, compiled=compiled,
                          params=RegistrationParams(turn_cost=math.inf))
        assert error(strict, truth)[1] > math.radians(45), strict.pose


def test_only_a_turn_on_the_spot_that_two_lines_fix_is_cheap():
    from mapping.registration import _Fit, _prior_cost

    p = RegistrationParams()
    cov = np.diag([0.09, 0.09, math.radians(15.0) ** 2])
    info = np.linalg.inv(cov)

    def cost(pose, matched):
        pose = np.asarray(pose, float)
        return _prior_cost(_Fit(pose, np.eye(3), 1.0, matched, float(pose @ info @ pose)), cov, p)

    turn = (0.03, -0.02, math.pi / 2)
    assert cost(turn, 2) == pytest.approx(p.turn_cost + (0.03 ** 2 + 0.02 ** 2) / 0.09)
    assert cost(turn, 1) == pytest.approx(36.0 + (0.03 ** 2 + 0.02 ** 2) / 0.09)   # one line fixes no turn
    assert cost((1.8, 0.0, math.pi / 2), 3) == pytest.approx(36.0 + 36.0)          # a jump is no turn on the spot
    assert cost((0.05, 0.0, 0.05), 3) == pytest.approx(0.05 ** 2 / 0.09 + 0.05 ** 2 / cov[2, 2])  # small: as it is


def test_after_a_jump_a_turn_on_the_spot_that_explains_nearly_as_much_wins():
    # The synthetic path's corner at scan 728: the fast path explains 0.65 of the scan by a
    # 0.78 m jump (2.6 sigma); a 79 deg turn on the spot explains 0.57 and costs less.
    from mapping.registration import _Fit, _jumped, _turn_instead

    p = RegistrationParams()
    cov = np.diag([0.09, 0.09, math.radians(15.0) ** 2])
    info = np.linalg.inv(cov)

    def fit(pose, support, matched=2):
        pose = np.asarray(pose, float)
        return _Fit(pose, np.eye(3), support, matched, float(pose @ info @ pose))

    jump = fit((-0.78, 0.27, -0.197), 0.65)
    turn = fit((-0.026, -0.021, 1.371), 0.57)
    assert _jumped(jump, cov, p) and not _jumped(turn, cov, p)
    assert not _jumped(fit((-0.78, 0.27, -0.197), 0.5), cov, p)          # a poor fit: the search runs anyway
    assert _turn_instead(jump, [fit((1.8, 0.0, 0.0), 0.9), turn], cov, p) is turn
    assert _turn_instead(jump, [fit(turn.pose, 0.50)], cov, p) is jump      # explains too little
    assert _turn_instead(jump, [fit(turn.pose, 0.57, matched=1)], cov, p) is jump  # one line fixes no turn
    assert _turn_instead(jump, [fit((0.5, 0.0, 1.371), 0.9)], cov, p) is jump      # moved: no turn on the spot


def _same_motion(a: Motion, b: Motion) -> bool:
    """Two motions equal to the bit: pose, covariance bytes, flags, counts, support."""
    return (a.x, a.y, a.theta, a.degenerate, a.matched, a.support) == (b.x, b.y, b.theta, b.degenerate, b.matched,
                                                                        b.support) and \
        a.covariance.tobytes() == b.covariance.tobytes() and type(a.degenerate) is type(b.degenerate) is bool


@pytest.mark.parametrize("compiled", [False, True])
def test_the_mappers_own_entry_gives_registers_motion_to_the_bit(compiled, monkeypatch):
    import mapping.registration as registration
    from mapping.registration import _load, register_own

    monkeypatch.setattr(registration, "_KERNELS", _load() if compiled else None)
    rng = np.random.default_rng(3)
    reference = lineset(ROOM, r_sigma=0.01)
    p = RegistrationParams()
    cases = [((3.1, 1.7, 0.4), (3.0, 1.8, 0.35), np.diag([0.01, 0.01, 0.003])),      # fast path
             ((2.8, 2.1, 1.1), (2.0, 1.5, 0.2), np.diag([0.25, 0.25, 0.09])),        # global search
             ((3.1, 1.7, 0.4), (3.1, 1.7, 0.4), np.array([[0.02, 0.004, 0.001], [0.004, 0.03, -0.002],
                                                          [0.001, -0.002, 0.01]]))]  # correlated prior
    searched = 0
    for truth, prior, cov in cases:
        scan = lineset(ROOM, truth, noise=0.005, rng=rng)
        prior = np.array(prior)
        motion, pose = register_own(scan, reference, prior, cov, p)
        public = register(scan, reference, prior=prior, prior_covariance=cov, params=p)
        assert _same_motion(motion, public)
        assert pose.dtype == np.float64 and pose.tobytes() == public.pose.tobytes()
        searched += public.support < 1.0
    empty = LineSet.empty()
    motion, pose = register_own(empty, reference, np.array([1.0, 2.0, 0.3]), np.diag([0.1, 0.1, 0.01]), p)
    assert _same_motion(motion, register(empty, reference, prior=(1.0, 2.0, 0.3),
                                         prior_covariance=np.diag([0.1, 0.1, 0.01]), params=p))
    assert motion.matched == 0 and motion.degenerate and pose.tolist() == [1.0, 2.0, 0.3]


def test_the_mappers_own_entry_takes_the_global_search_and_the_turn_as_register_does():
    from mapping.registration import _load, register_own

    _load()
    p = RegistrationParams()
    reference = lineset(ROOM)
    # far from the prior: the fast path's answer does not stand, the global search runs
    scan = lineset(ROOM, (2.8, 2.1, 1.1))
    prior, cov = np.array([2.0, 1.5, 0.2]), np.diag([0.25, 0.25, 0.09])
    motion, _ = register_own(scan, reference, prior, cov, p)
    assert _same_motion(motion, register(scan, reference, prior=prior, prior_covariance=cov, params=p, compiled=True))
    assert np.allclose(motion.pose, (2.8, 2.1, 1.1), atol=1e-6)
    # two walls only and a turn on the spot (test_a_sudden_turn_on_the_spot_...'s corner)
    corner = np.array([[(4, -3), (4, 3)], [(-2, 3), (4, 3)]], float)
    scan = lineset(corner, (0.0, 0.0, math.radians(80)))
    prior, cov = np.zeros(3), np.diag([0.04, 0.04, 0.01])
    motion, _ = register_own(scan, lineset(corner), prior, cov, p)
    assert _same_motion(motion, register(scan, lineset(corner), prior=prior, prior_covariance=cov, params=p,
                                         compiled=True))


def test_the_mappers_own_entry_refuses_a_non_finite_prior_as_register():
    from mapping.registration import _load, register_own

    _load()
    scan, reference = lineset(ROOM, (0.1, 0.0, 0.0)), lineset(ROOM)
    bad_cov = np.diag([0.01, np.nan, 0.01])
    with pytest.raises(ValueError, match="prior_covariance"):
        register_own(scan, reference, np.zeros(3), bad_cov, RegistrationParams())
    with pytest.raises(ValueError, match="prior_covariance"):
        register(scan, reference, prior=np.zeros(3), prior_covariance=bad_cov)
    motion, pose = register_own(scan, reference, np.array([np.nan, 0.0, 0.0]), np.eye(3) * 0.01,
                                RegistrationParams())
    public = register(scan, reference, prior=(np.nan, 0.0, 0.0), prior_covariance=np.eye(3) * 0.01)
    assert math.isnan(motion.x) and math.isnan(public.x) and motion.matched == public.matched


def _angles_near(rng, centres, gates, k):
    """Angles (rad) at the gates' edges about ``centres`` and their opposites (mod pi, both
    ways round the circle), nudged by a few ulps to 1e-12, with uniform ones among them."""
    picks = []
    for gate in gates:
        for c in centres:
            for side in (-1.0, 1.0):
                for turn in (-2 * math.pi, -math.pi, 0.0, math.pi, 2 * math.pi):
                    edge = c + turn + side * gate
                    picks.extend(edge + rng.choice([-1e-12, -1e-15, 0.0, 1e-15, 1e-12], k))
    return np.concatenate([np.array(picks), rng.uniform(-3 * math.pi, 3 * math.pi, 20 * k)])


def test_the_sine_gate_skips_only_pairs_the_exact_gate_rejects():
    pytest.importorskip("numba")
    from mapping._registration_numba import _facing, _far_apart, _sine_gate

    rng = np.random.default_rng(11)
    centres = rng.uniform(-math.pi, math.pi, 6)
    gates = [math.radians(3.0), math.radians(5.0), math.radians(48.0), 1.49, 1.6]
    skipped = 0
    for gate in gates:
        sine_gate = _sine_gate(gate)
        for ref in centres:
            normal = np.array([[math.cos(ref), math.sin(ref)]])
            for a in _angles_near(rng, [ref], [gate], 4):
                far = _far_apart(math.cos(a), math.sin(a), normal, 0, sine_gate)
                inside = abs(_facing(a, 1.0, ref)[0]) <= gate
                assert not (far and inside), (a, ref, gate)
                skipped += far
    assert skipped > 1000  # and it does skip: most uniform angles are far from a 3 or 5 deg gate
    assert _sine_gate(1.6) >= 1.0  # a gate near pi/2: nothing is skipped


def test_the_vote_window_skips_only_votes_the_exact_window_rejects():
    pytest.importorskip("numba")
    from mapping._registration_numba import _surely_apart, _wrap

    rng = np.random.default_rng(12)
    window = 1.5 * math.radians(2.0)
    centres = np.concatenate([rng.uniform(-math.pi, math.pi, 6), [-math.pi + 1e-3, math.pi - 1e-3]])
    skipped = 0
    for centre in centres:
        votes = [_wrap(v) for v in _angles_near(rng, [centre], [window], 4)]
        for vote in votes + [math.pi, -math.pi]:
            apart = _surely_apart(vote, centre, window + 1e-9)
            assert not (apart and abs(_wrap(vote - centre)) <= window), (vote, centre)
            skipped += apart
    assert skipped > 500


def test_the_one_kernel_searches_where_register_does_and_gives_its_motion():
    # register_lines decides in the kernel what register decides in Python (support under
    # accept_support: 1; a jump, _jumped: 2; neither: 0), and register_own's motion stays
    # register's to the bit on each
    pytest.importorskip("numba")
    from mapping.registration import _Fit, _jumped, _load, _register_lines, register_own

    kernels = _load()
    p = RegistrationParams()
    corner = np.array([[(4, -3), (4, 3)], [(-2, 3), (4, 3)]], float)
    cases = [(ROOM, (3.1, 1.7, 0.4), (3.0, 1.8, 0.35), np.diag([0.01, 0.01, 0.003]), 0),   # the fast path stands
             (ROOM, (2.8, 2.1, 1.1), (2.0, 1.5, 0.2), np.diag([0.25, 0.25, 0.09]), 1),     # support too low
             (corner, (0.2, 0.15, 0.0), (0.0, 0.0, 0.0), np.diag([0.01, 0.01, 0.01]), 2)]  # two lines, a jump
    for segments, truth, prior, cov, expected in cases:
        scan, reference = lineset(segments, truth), lineset(segments, r_sigma=0.01)
        prior = np.array(prior)
        out = _register_lines(kernels, scan, reference, *prior.tolist(), cov, p)
        support, matched, search, local, prior_cov_local = out[2], out[3], out[5], out[6], out[9]
        assert search == expected
        jumped = _jumped(_Fit(local, out[7], support, matched, out[8]), prior_cov_local, p)
        assert search == (1 if support < p.accept_support else 2 if jumped else 0)
        assert (len(out[11]) > 0) == (search > 0)
        motion, pose = register_own(scan, reference, prior, cov, p)
        assert _same_motion(motion, register(scan, reference, prior=prior, prior_covariance=cov, params=p,
                                             compiled=True))
        assert pose.tobytes() == motion.pose.tobytes()
