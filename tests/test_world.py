"""The simulated world: floor plan, path, raycast and noise model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fixtures.world import (
    RAILING_POST,
    Arc,
    NoiseModel,
    Wall,
    World,
    depth_edges,
    furnished_world,
    paper_world,
    path_scan,
    poses_along_path,
    raycast,
    scan_to_world,
    simulate_scan,
    world_to_scan,
)

ANGLES = np.deg2rad(np.arange(361) * 0.5)


def test_paper_world_shape():
    world = paper_world()
    assert [w.id for w in world.walls] == list(range(1, 13))
    assert world.path.shape == (11, 2)
    assert world.waypoint_names == tuple("ABCDEFGHIJK")
    xmin, ymin, xmax, ymax = world.bounds
    assert (xmax - xmin, ymax - ymin) == (20.0, 15.0)


def test_beam_hits_nearest_wall():
    # Two parallel walls in front of the robot: the beam straight ahead stops at the first.
    world = World(walls=(Wall(1, (-1.0, 2.0), (1.0, 2.0)), Wall(2, (-1.0, 5.0), (1.0, 5.0))), path=np.zeros((2, 2)))
    pose = (0.0, 0.0, math.pi / 2)  # heading north: scan angle pi/2 points north
    r, ids = raycast(world, pose, np.array([math.pi / 2, 0.0]))
    assert r[0] == pytest.approx(2.0)
    assert ids[0] == 1
    assert np.isinf(r[1]) and ids[1] == -1  # to the right: nothing


def test_scan_angle_convention():
    # Heading east: scan angle 0 (the device's right) points south.
    world = World(walls=(Wall(7, (-1.0, -3.0), (1.0, -3.0)),), path=np.zeros((2, 2)))
    r, ids = raycast(world, (0.0, 0.0, 0.0), np.array([0.0]))
    assert (r[0], ids[0]) == (pytest.approx(3.0), 7)


def test_ranges_along_the_path_stay_inside_the_plan():
    world = paper_world()
    xmin, ymin, xmax, ymax = world.bounds
    for pose in poses_along_path(world, 60):
        r, ids = raycast(world, pose, ANGLES)
        assert np.all(ids >= 1), "every beam hits a wall inside the closed floor plan"
        pts = scan_to_world(np.column_stack([r * np.cos(ANGLES), r * np.sin(ANGLES)]), pose)
        assert np.all((pts[:, 0] > xmin - 1e-6) & (pts[:, 0] < xmax + 1e-6))
        assert np.all((pts[:, 1] > ymin - 1e-6) & (pts[:, 1] < ymax + 1e-6))
        assert r.min() > 0.5, "the path keeps clear of the walls"


def test_hits_lie_on_their_wall_and_hesse_form():
    world = paper_world()
    pose = poses_along_path(world, 40)[17]
    r, ids = raycast(world, pose, ANGLES)
    for wall_id in np.unique(ids):
        rr, aa = world.wall(int(wall_id)).in_scan_frame(pose)
        sel = ids == wall_id
        assert rr >= 0 and -math.pi < aa <= math.pi
        assert np.allclose(r[sel] * np.cos(ANGLES[sel] - aa), rr, atol=1e-9)


def test_frames_round_trip():
    pts = np.array([[1.0, 2.0], [-3.0, 0.5]])
    pose = (4.0, -1.0, 0.7)
    assert np.allclose(world_to_scan(scan_to_world(pts, pose), pose), pts)


def test_poses_along_path():
    world = paper_world()
    poses = poses_along_path(world, 101)
    assert poses.shape == (101, 3)
    assert np.allclose(poses[0, :2], world.path[0]) and np.allclose(poses[-1, :2], world.path[-1])
    steps = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    assert steps.max() < 1.05 * steps.mean()  # evenly spaced (corners cut a little)


def test_noise_model():
    world = paper_world()
    pose = poses_along_path(world, 10)[2]
    noise = NoiseModel(sigma=0.03, spurious_fraction=0.2)
    rng = np.random.default_rng(5)
    errors, spurious = [], []
    for _ in range(30):
        sim = simulate_scan(world, pose, ANGLES, noise, rng)
        ok = ~sim.spurious & np.isfinite(sim.true_ranges)
        errors.append(sim.ranges[ok] - sim.true_ranges[ok])
        spurious.append(sim.spurious)
        assert np.all((sim.ranges[sim.spurious] >= 0) & (sim.ranges[sim.spurious] <= 32.0))
    errors = np.concatenate(errors)
    assert abs(errors.std() - 0.03) < 0.002 and abs(errors.mean()) < 0.002
    assert abs(np.mean(spurious) - 0.2) < 0.02


def test_noise_model_rejects_bad_values():
    with pytest.raises(ValueError, match="spurious_fraction"):
        NoiseModel(spurious_fraction=1.5)
    with pytest.raises(ValueError, match="sigma"):
        NoiseModel(sigma=-1)


def test_simulation_is_reproducible():
    world = paper_world()
    pose = poses_along_path(world, 5)[1]
    a = simulate_scan(world, pose, ANGLES, NoiseModel(), np.random.default_rng(3))
    b = simulate_scan(world, pose, ANGLES, NoiseModel(), np.random.default_rng(3))
    assert np.array_equal(a.ranges, b.ranges, equal_nan=True)


# --------------------------------------------------------------------------- the furnished world

def _beam(world, pose, scan_angle=math.pi / 2):
    r, ids = raycast(world, pose, np.array([scan_angle]))
    return float(r[0]), int(ids[0])


def test_a_ray_through_a_doorway_hits_the_wall_behind():
    world = furnished_world()
    # Heading east along y = 4.5 m: through the door (x = 8 m, y 4..5 m) to the east wall.
    assert _beam(world, (4.0, 4.5, 0.0)) == (pytest.approx(12.0), 2)
    # A metre further north the partition (wall 6) stops it.
    assert _beam(world, (4.0, 5.5, 0.0)) == (pytest.approx(4.0), 6)
    # Through the hole in the east room's inner wall (x 12.5..13.3 m) to the north wall.
    assert _beam(world, (12.9, 3.0, math.pi / 2)) == (pytest.approx(7.0), 3)


def test_a_ray_at_a_railing_post_hits_the_post_and_between_posts_the_wall():
    world = furnished_world()
    post = next(a for a in world.arcs if a.kind == "post" and a.centre[0] == pytest.approx(10.6))
    south = -math.pi / 2
    assert _beam(world, (10.6, 3.5, south)) == (pytest.approx(1.5 - RAILING_POST), post.id)
    assert world.kind(post.id) == "post"
    assert _beam(world, (10.66, 3.5, south)) == (pytest.approx(3.5), 1)  # between two posts
    # Grazing a post 1 mm inside its radius still hits it, at the closed-form range.
    x = 10.6 + RAILING_POST - 0.001
    r, wall = _beam(world, (x, 3.5, south))
    assert wall == post.id and r == pytest.approx(1.5 - math.sqrt(RAILING_POST**2 - (RAILING_POST - 0.001) ** 2))


def test_the_curved_wall_at_known_distances():
    world = furnished_world()
    arc = world.arcs[0]
    assert (arc.kind, arc.centre, arc.radius) == ("curved wall", (2.0, 2.0), 2.0)
    # From its centre, every beam towards the arc's quarter turn is at its radius.
    angles = math.pi / 2 + np.linspace(-0.7, 0.7, 57)
    r, ids = raycast(world, (2.0, 2.0, 1.25 * math.pi), angles)
    assert np.allclose(r, 2.0, atol=1e-12) and np.all(ids == arc.id)
    # The rest of the circle is not there: east from the centre is the partition at 6 m.
    assert _beam(world, (2.0, 2.0, 0.0)) == (pytest.approx(6.0), 5)
    # Off centre: from (1, 3) south, x = 1 meets the circle at y = 2 - sqrt(3).
    assert _beam(world, (1.0, 3.0, -math.pi / 2)) == (pytest.approx(1.0 + math.sqrt(3.0), abs=1e-12), arc.id)


def test_the_furnished_path_sees_every_kind_and_keeps_clear():
    world = furnished_world()
    kinds = set()
    for pose in poses_along_path(world, 120):
        r, ids = raycast(world, pose, ANGLES)
        assert np.all(ids >= 1), "the rooms are closed: every beam hits a surface"
        assert r.min() > 0.3, "the path keeps clear of every surface"
        kinds |= {world.kind(int(i)) for i in np.unique(ids)}
    assert kinds == {"wall", "curved wall", "pillar", "person", "leg", "post"}


def test_mixed_pixels_lie_between_the_near_and_the_far_surface():
    world = furnished_world()
    pose = poses_along_path(world, 50)[3]
    noise = NoiseModel(sigma=0.03, spurious_fraction=0.0, mixed_fraction=1.0)
    sim = simulate_scan(world, pose, ANGLES, noise, np.random.default_rng(1))
    near, far = depth_edges(sim.true_ranges, noise.depth_edge)
    at_edge = np.isfinite(near)
    assert np.count_nonzero(sim.mixed) >= 4
    assert np.array_equal(sim.mixed, at_edge), "with probability 1 every beam at an edge, and only those"
    m = sim.mixed
    assert np.all((sim.ranges[m] >= near[m]) & (sim.ranges[m] <= far[m]))
    assert np.all(far[m] - near[m] > noise.depth_edge)
    # Mixed readings are not on either surface: most lie well away from both.
    off = np.minimum(sim.ranges[m] - near[m], far[m] - sim.ranges[m])
    assert np.median(off) > 3 * noise.sigma
    # Without mixing (the default, the paper's model) there is none.
    plain = simulate_scan(world, pose, ANGLES, NoiseModel(spurious_fraction=0.0), np.random.default_rng(1))
    assert not plain.mixed.any()


def test_depth_edges_closed_form():
    near, far = depth_edges(np.array([2.0, 2.0, 5.0, 5.1, np.inf, 3.0]), 0.3)
    assert np.allclose(near, [np.nan, 2.0, 2.0, np.nan, np.nan, np.nan], equal_nan=True)
    assert np.allclose(far, [np.nan, 5.0, 5.0, np.nan, np.nan, np.nan], equal_nan=True)


def test_the_paper_world_simulates_exactly_as_before():
    # The digest of ranges, true ranges, ids and spurious flags of 25 scans at seed 7,
    # taken from the simulator before arcs and mixed pixels were added.
    import hashlib

    world, h = paper_world(), hashlib.sha256()
    rng = np.random.default_rng(7)
    for pose in poses_along_path(world, 25):
        s = simulate_scan(world, pose, ANGLES, NoiseModel(), rng)
        for a in (s.ranges, s.true_ranges, s.wall_ids.astype(np.int64), s.spurious):
            h.update(np.ascontiguousarray(a).tobytes())
    assert h.hexdigest() == "82d4bf2c1a26701832422cecc634595a343e32b1d8da87057b8013703ddfe56c"
    assert world.arcs == () and not s.mixed.any()


def test_world_rejects_bad_surfaces():
    with pytest.raises(ValueError, match="unique"):
        World(walls=(Wall(1, (0, 0), (1, 0)),), path=np.zeros((2, 2)), arcs=(Arc(1, (0, 0), 1.0),))
    with pytest.raises(ValueError, match="radius"):
        Arc(5, (0, 0), 0.0)
    with pytest.raises(ValueError, match="mixed_fraction"):
        NoiseModel(mixed_fraction=2.0)


def test_collinear_walls_are_one_line():
    # The partition at x = 8 m is three walls around a door and an opening; the inner wall
    # at y = 6 m two around a hole: one line each. The paper world has no collinear walls.
    lines = furnished_world().wall_lines()
    assert {w: lines[w] for w in (5, 6, 7, 8, 9, 10)} == {5: 5, 6: 5, 7: 5, 8: 8, 9: 8, 10: 10}
    assert all(w == line for w, line in paper_world().wall_lines().items())


@pytest.mark.parametrize("world, noise", [
    (paper_world(), NoiseModel()),                           # the paper's setting
    (paper_world(), NoiseModel(sigma=0.0)),                  # no range noise: no normal draws
    (paper_world(), NoiseModel(spurious_fraction=0.0)),
    (furnished_world(), NoiseModel(mixed_fraction=0.5)),     # draws that depend on the world
])
def test_a_scan_made_directly_equals_that_scan_of_the_run(world, noise):
    rng = np.random.default_rng(11)
    poses = poses_along_path(world, 30)
    run = [simulate_scan(world, pose, ANGLES, noise, rng) for pose in poses]
    for i in (0, 1, 13, 29):
        pose, scan = path_scan(world, 30, i, ANGLES, noise, 11)
        assert np.array_equal(pose, poses[i])
        for field in ("ranges", "true_ranges", "wall_ids", "spurious", "mixed"):
            assert np.array_equal(getattr(scan, field), getattr(run[i], field), equal_nan=True), (i, field)
    with pytest.raises(ValueError, match="index"):
        path_scan(world, 30, 30, ANGLES, noise, 11)


@pytest.mark.parametrize("world, config", [
    (None, dict(scans=25, seed=3)),
    (None, dict(scans=25, seed=0, sigma=0.05, spurious=0.0)),
    ("furnished", dict(scans=25, seed=1, mixed=1.0)),
])
def test_the_bench_scan_fixture_equals_the_benchmarks_own(bench_scan, world, config):
    from service.benchmark.synthetic import BenchConfig, simulate

    world = furnished_world() if world == "furnished" else None
    config = BenchConfig(**config)
    run = simulate(config, world)
    for i in (0, 7, 24):
        got, want = bench_scan(config, i, world), run[i]
        for field in ("pose", "ranges", "true_ranges", "wall_ids", "spurious"):
            assert np.array_equal(getattr(got, field), getattr(want, field), equal_nan=True), (i, field)
        assert got.truth == want.truth and got.evidence == want.evidence
        assert got.crb.keys() == want.crb.keys()
        assert all(np.array_equal(got.crb[w], want.crb[w], equal_nan=True) for w in want.crb)
