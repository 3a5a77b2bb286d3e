"""The simulated world: floor plan, path, raycast and noise model."""

from __future__ import annotations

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
