"""RerunSink's ``world/`` (issue 12): the sensor, the scan at its pose, the trajectory and the
line map, each track in one stable colour; written to an .rrd and read back with Rerun's reader."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from driver.scan import DeviceConfig, Reason, Scan
from fixtures.world import NoiseModel, paper_world, poses_along_path, scan_to_world, simulate_scan
from mapping import extract_lines
from mapping.mapper import LineMapper, MapperStep, Pose
from service.sinks import ScanStats
from service.sinks.rerun_sink import (
    FORWARD_ARROW,
    PALETTE,
    RerunSink,
    Trajectory,
    blueprint,
    track_colours,
    track_palette_index,
)
from tests.test_rerun_sink import column, read_chunks

pytestmark = pytest.mark.timeout(60)


class FakeClock:
    """A clock the test moves (seconds): the sink's map interval without sleeps."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def tracked_run(n: int, seed: int = 0):
    """``n`` simulated scans along the paper world's path with their lines, robot poses and
    the `MapperStep`s of a LineMapper fed the sensor poses as trusted poses; and the mapper."""
    world, cfg = paper_world(), DeviceConfig()
    angles = cfg.variant.angles()
    rng = np.random.default_rng(seed)
    mapper = LineMapper()
    out = []
    for i, robot in enumerate(poses_along_path(world, n)):
        sim = simulate_scan(world, robot, angles, NoiseModel(), rng)
        reasons = np.where(np.isnan(sim.ranges), Reason.NO_MEASUREMENT, Reason.OK).astype(np.uint16)
        scan = Scan(sim.ranges, angles, reasons, np.zeros(len(angles), np.uint8),
                    1765630000.0 + i / 37.5, i, None, None, None, cfg)
        lines = extract_lines(scan.ranges, scan.angles, seed=i)
        sensor_pose = (robot[0], robot[1], robot[2] - math.pi / 2)
        step = mapper.update(lines, scan.ranges, scan.angles, stamp=scan.timestamp, sequence=i,
                             pose=sensor_pose)
        out.append((scan, lines, robot, step))
    return out, mapper


@pytest.fixture(scope="module")
def run40():
    return tracked_run(40)


def record(path, run, *, map_lines=None, map_interval=1.0, dt=0.25, tracking=True, sink=None):
    """Publishes ``run`` to a saved recording, the fake clock advancing ``dt`` s per scan."""
    clock = FakeClock()
    sink = sink or RerunSink("save", path=str(path), sensor="front", map_lines=map_lines,
                             map_interval=map_interval, clock=clock)
    sink.clock = clock
    sink.open()
    for i, (scan, lines, _robot, step) in enumerate(run):
        clock.now = i * dt
        sink.publish(scan, lines, ScanStats(0.001, time.time(), len(lines),
                                            tracking=step if tracking else None))
    sink.close()
    return read_chunks(path)


def rgb(packed: int) -> tuple[int, int, int]:
    """Rerun's packed 0xRRGGBBAA colour as (r, g, b)."""
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


def label_colours(batches, entity) -> list[list[tuple[str, tuple]]]:
    """Per row of a LineStrips2D entity: (label, rgb) per strip."""
    return [list(zip(labels, (rgb(c) for c in colours), strict=True))
            for labels, colours in zip(column(batches[entity], "LineStrips2D:labels"),
                                       column(batches[entity], "LineStrips2D:colors"), strict=True)]


def test_world_holds_the_sensor_the_scan_at_its_pose_the_trajectory_and_the_map(tmp_path, run40):
    run, mapper = run40
    calls = []

    def map_lines():
        calls.append(1)
        return mapper.map_lines()

    rows, timelines, batches = record(tmp_path / "w.rrd", run, map_lines=map_lines)
    n = len(run)
    for entity in ("/world/sensor", "/world/scan/points", "/world/scan/lines", "/world/trajectory/recent"):
        assert rows[entity] == n, entity
        assert {"scan", "sensor_time"} <= timelines[entity]
    assert "/world:static" in rows  # the y flip and the class colours
    # the scan at its pose: the same points as the scan frame's, placed by the pose
    scan_points = column(batches["/map/laser/points"], "Points2D:positions")
    world_points = column(batches["/world/scan/points"], "Points2D:positions")
    for (scan, _lines, robot, _step), local, placed in zip(run, scan_points, world_points, strict=True):
        assert len(placed) == len(local) == int(np.count_nonzero(np.isfinite(scan.ranges)))
        np.testing.assert_allclose(placed, scan_to_world(np.array(local), robot), atol=1e-4)
    scan_strips = column(batches["/map/laser/lines"], "LineStrips2D:strips")
    world_strips = column(batches["/world/scan/lines"], "LineStrips2D:strips")
    for (_s, lines, robot, _st), local, placed in zip(run, scan_strips, world_strips, strict=True):
        assert len(placed) == len(local) >= len(lines)
        np.testing.assert_allclose(np.reshape(placed, (-1, 2)),
                                   scan_to_world(np.reshape(local, (-1, 2)), robot), atol=1e-4)
    # the sensor's arrow: at the position, along the robot's heading (the scan's y axis)
    origins = column(batches["/world/sensor"], "Arrows2D:origins")
    vectors = column(batches["/world/sensor"], "Arrows2D:vectors")
    robots = np.array([r for _s, _l, r, _st in run])
    np.testing.assert_allclose(np.reshape(origins, (-1, 2)), robots[:, :2], atol=1e-4)
    np.testing.assert_allclose(np.reshape(vectors, (-1, 2)),
                               FORWARD_ARROW * np.column_stack([np.cos(robots[:, 2]), np.sin(robots[:, 2])]),
                               atol=1e-4)
    # the map: at t = 0, 1, 2, ... s of the 0.25 s scans, i.e. every 4th scan, one batch each
    assert len(calls) == rows["/world/map"] == math.ceil(n / 4)
    assert column(batches["/world/map"], "scan") == list(range(0, n, 4))
    final = mapper.map_lines()
    last_map = column(batches["/world/map"], "LineStrips2D:strips")[-1]
    assert final and len(last_map) == sum(len(m.segments) for m in final)


def test_the_trajectory_has_one_point_per_scan_history_logged_at_the_interval(tmp_path, run40):
    run, _ = run40
    rows, _, batches = record(tmp_path / "t.rrd", run, dt=0.25)
    robots = np.array([r[:2] for _s, _l, r, _st in run])
    assert rows["/world/trajectory/history"] == math.ceil(len(run) / 4)
    assert column(batches["/world/trajectory/history"], "scan") == list(range(0, len(run), 4))
    history = column(batches["/world/trajectory/history"], "LineStrips2D:strips")
    recent = column(batches["/world/trajectory/recent"], "LineStrips2D:strips")
    for i, strips in enumerate(recent):
        logged_at = 4 * (i // 4)  # the history logged last holds scans 0..logged_at
        np.testing.assert_allclose(np.reshape(history[i // 4], (-1, 2)), robots[:logged_at + 1], atol=1e-4)
        # the recent strip starts where the history ends and reaches this scan
        np.testing.assert_allclose(np.reshape(strips, (-1, 2)), robots[logged_at:i + 1], atol=1e-4)
    assert not [e for e in rows if e.startswith("/world/map")]  # no map_lines given: no map


def test_a_track_keeps_its_colour_across_scans_and_in_the_map(tmp_path, run40):
    run, mapper = run40
    rows, _, batches = record(tmp_path / "c.rrd", run, map_lines=mapper.map_lines, map_interval=0.0)
    assert rows["/world/map"] == len(run)  # interval 0: every scan
    colour_of: dict[str, set] = {}
    seen_in_scans: dict[str, int] = {}
    for entity in ("/map/laser/lines", "/world/scan/lines", "/world/map"):
        for row in label_colours(batches, entity):
            for label, colour in row:
                colour_of.setdefault(label, set()).add(colour)
                if entity == "/map/laser/lines":
                    seen_in_scans[label] = seen_in_scans.get(label, 0) + 1
    assert all(len(c) == 1 for c in colour_of.values()), {k: c for k, c in colour_of.items() if len(c) > 1}
    assert all(label.startswith("T") for label in colour_of)
    map_labels = {label for row in label_colours(batches, "/world/map") for label, _ in row}
    recurring = {label for label, k in seen_in_scans.items() if k >= 3} & map_labels
    assert len(recurring) >= 3  # the check is not vacuous: tracks seen in many scans and mapped
    assert len({next(iter(colour_of[label])) for label in recurring}) >= 2
    # the readings of a line take its track's colour (class id 1 + palette index)
    scan, lines, _robot, step = run[5]
    valid = np.isfinite(scan.ranges)
    ids = np.array(column(batches["/map/laser/points"], "Points2D:class_ids")[5])
    reading_of = np.cumsum(valid) - 1
    for line, track in zip(lines, step.track_ids, strict=True):
        expected = 1 + int(track_palette_index([track])[0])
        assert set(ids[reading_of[np.asarray(line.indices)]]) == {expected}
        assert PALETTE[expected - 1] == tuple(track_colours([track])[0])


def flipping_transforms(path) -> set[str]:
    """The entity paths with a static Transform3D that flips y (and nothing else)."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out = set()
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        if chunk.is_static and "Transform3D:mat3x3" in batch.schema.names:
            for mat in pa.array(batch.column("Transform3D:mat3x3")).to_pylist():
                if mat and list(mat[0]) == [1, 0, 0, 0, -1, 0, 0, 0, 1]:
                    out.add(chunk.entity_path)
    return out


def test_the_world_view_shows_forward_up_like_the_map_view(tmp_path, run40):
    """A view does not apply its origin's own transform: the y flip must sit below /world
    (as below /map), once on the way to every entity the World view draws."""
    run, mapper = run40
    rows, _, _ = record(tmp_path / "f.rrd", run[:3], map_lines=mapper.map_lines)
    flips = flipping_transforms(tmp_path / "f.rrd")
    drawn = [e for e in rows if not e.endswith(":static")]
    for origin in ("/map", "/world"):
        assert origin not in flips
        for entity in (e for e in drawn if e.startswith(origin + "/")):
            parts = entity.split("/")
            on_the_way = {"/".join(parts[:k]) for k in range(len(origin.split("/")) + 1, len(parts) + 1)}
            assert len(on_the_way & flips) == 1, entity
    assert any(e.startswith("/world/") for e in drawn) and any(e.startswith("/map/") for e in drawn)


def test_track_colours_are_a_fixed_function_of_the_id():
    ids = np.arange(1000)
    slots = track_palette_index(ids)
    assert slots.min() >= 0 and slots.max() < len(PALETTE)
    np.testing.assert_array_equal(track_palette_index(ids[::-1]), slots[::-1])  # per id, not per position
    assert np.all(slots[1:] != slots[:-1])  # tracks born together differ
    counts = np.bincount(slots.astype(np.intp), minlength=len(PALETTE))
    assert counts.min() >= 0.5 * len(ids) / len(PALETTE)  # the whole palette is used
    np.testing.assert_array_equal(track_colours([7, 7]), np.array([PALETTE[int(slots[7])]] * 2))


def test_nothing_under_world_without_tracking(tmp_path, run40):
    run, mapper = run40
    calls = []
    rows, _, batches = record(tmp_path / "n.rrd", run[:6], tracking=False,
                              map_lines=lambda: calls.append(1) or mapper.map_lines())
    assert not [e for e in rows if e.startswith("/world")]
    assert calls == []
    assert rows["/map/laser/lines"] == 6
    labels = column(batches["/map/laser/lines"], "LineStrips2D:labels")[0]
    assert labels[0] == "L0"  # lines by index, as without issue 12
    assert rgb(column(batches["/map/laser/lines"], "LineStrips2D:colors")[0][0]) == PALETTE[0]


def test_trajectory_skips_a_standing_sensor_and_thins_when_full():
    traj = Trajectory(min_step=0.01, max_points=8)
    assert not traj.add(0.0, 0.0)
    for _ in range(5):
        traj.add(0.0, 0.005)  # within 1 cm: a standing sensor adds nothing
    assert traj.n == 1
    for k in range(1, 8):
        assert not traj.add(float(k), 0.0)
    assert traj.n == 8
    traj.logged = 8
    assert traj.add(8.0, 0.0)  # full: every other older point is dropped, the last kept
    np.testing.assert_array_equal(traj.points[:, 0], [0, 2, 4, 6, 7, 8])
    assert traj.logged == 0  # the history must be logged anew
    for k in range(9, 100):
        traj.add(float(k), 0.0)
    assert traj.n <= 8 and traj.points[0, 0] == 0 and traj.points[-1, 0] == 99


def test_a_thinned_trajectory_is_logged_again_at_once(tmp_path, run40):
    run, _ = run40
    sink = RerunSink("save", path=str(tmp_path / "cap.rrd"), map_interval=1e9)
    sink.trajectory = Trajectory(max_points=16)
    rows, _, batches = record(tmp_path / "cap.rrd", run, sink=sink)
    history = column(batches["/world/trajectory/history"], "LineStrips2D:strips")
    recent = column(batches["/world/trajectory/recent"], "LineStrips2D:strips")
    assert rows["/world/trajectory/history"] >= 2  # the first scan, then each thinning
    last = np.reshape(history[-1], (-1, 2))
    np.testing.assert_allclose(last[0], run[0][2][:2], atol=1e-4)  # the start stays
    assert len(last) <= 16
    # history and recent together end at the last scan's position
    np.testing.assert_allclose(np.reshape(recent[-1], (-1, 2))[-1], run[-1][2][:2], atol=1e-4)
    np.testing.assert_allclose(np.reshape(recent[-1], (-1, 2))[0], last[-1], atol=1e-4)


def test_a_direct_step_with_mismatched_ids_is_refused(tmp_path, run40):
    run, _ = run40
    scan, lines, _robot, _ = run[0]
    sink = RerunSink("save", path=str(tmp_path / "bad.rrd"))
    sink.open()
    try:
        step = MapperStep([0] * (len(lines) + 1), Pose(0.0, 0, 0.0, 0.0, 0.0, np.zeros((3, 3)), "log"), None)
        with pytest.raises(ValueError, match="track ids for"):
            sink.publish(scan, lines, ScanStats(0.001, time.time(), len(lines), tracking=step))
    finally:
        sink.close()


@pytest.mark.parametrize("interval", [-1.0, math.nan, math.inf, "fast", None])
def test_bad_map_interval_is_rejected(interval):
    with pytest.raises(ValueError, match="map_interval must be a finite number of seconds >= 0"):
        RerunSink("save", path="x.rrd", map_interval=interval)


def test_map_lines_must_be_callable():
    with pytest.raises(ValueError, match="map_lines must be a callable"):
        RerunSink("save", path="x.rrd", map_lines=[1, 2])


def test_the_blueprint_shows_the_world_beside_the_map():
    views = blueprint().root_container.contents
    assert [(type(v).__name__, v.origin, v.name) for v in views[:2]] == [
        ("Spatial2DView", "/map", "Map"), ("Spatial2DView", "/world", "World")]


def test_a_reopened_sink_logs_the_world_anew_at_once(tmp_path, run40):
    """The runner reopens a broken sink (and connect mode makes a new stream when the viewer
    returns): the new stream gets world's static entities, the trajectory's history and the
    map at its first scan, not an interval later."""
    run, mapper = run40
    clock = FakeClock()
    sink = RerunSink("save", path=str(tmp_path / "first.rrd"), map_lines=mapper.map_lines,
                     map_interval=10.0, clock=clock)
    sink.open()
    for scan, lines, _robot, step in run[:3]:
        sink.publish(scan, lines, ScanStats(0.001, time.time(), len(lines), tracking=step))
    sink.close()
    sink.path = str(tmp_path / "second.rrd")
    sink.open()
    for scan, lines, _robot, step in run[3:6]:
        sink.publish(scan, lines, ScanStats(0.001, time.time(), len(lines), tracking=step))
    sink.close()
    rows, _, batches = read_chunks(tmp_path / "second.rrd")
    assert "/world:static" in rows and "/world/scan:static" in rows
    assert column(batches["/world/map"], "scan") == [3]
    assert column(batches["/world/trajectory/history"], "scan") == [3]
    history = np.reshape(column(batches["/world/trajectory/history"], "LineStrips2D:strips")[0], (-1, 2))
    np.testing.assert_allclose(history, [r[:2] for _s, _l, r, _st in run[:4]], atol=1e-4)  # the whole path


def test_a_scan_without_a_finite_pose_is_not_placed(tmp_path, run40):
    run, _ = run40
    broken = []
    for k, (scan, lines, robot, step) in enumerate(run[:4]):
        pose = step.pose
        if k == 2:
            pose = Pose(pose.stamp, pose.sequence, math.nan, pose.y, pose.theta, pose.covariance, pose.source)
        broken.append((scan, lines, robot, MapperStep(step.track_ids, pose, step.motion)))
    rows, _, batches = record(tmp_path / "nan.rrd", broken)
    assert column(batches["/world/scan/points"], "scan") == [0, 1, 3]
    strips = column(batches["/world/trajectory/recent"], "LineStrips2D:strips")
    assert np.all(np.isfinite(np.concatenate([np.reshape(s, (-1, 2)) for s in strips])))
    assert rows["/map/laser/points"] == 4  # the scan itself is shown
