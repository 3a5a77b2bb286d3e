"""The benchmark's furnished-rooms condition: rays through segments, counted with ground truth."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from fixtures.world import furnished_world, raycast, world_to_scan
from mapping.line import Line, Segment
from service.benchmark.furnished import (
    FurnishedTally,
    format_furnished,
    furnished_config,
    pass_through_rays,
    run_furnished,
    tally_scan,
)
from service.benchmark.synthetic import BenchConfig, BenchScan, simulate
from service.cli import main

ANGLES = BenchConfig().angles()
#: Facing east along y = 4.5 m, 4 m before the door in the partition (x = 8 m, y 4..5 m).
POSE = (4.0, 4.5, 0.0)


def _line(world_ends, indices=()) -> Line:
    """A line with one segment per pair of world points (metres), in the scan frame at POSE."""
    segs = []
    for p, q in world_ends:
        a, b = world_to_scan(np.array([p, q], dtype=float), POSE)
        segs.append(Segment(a, b, np.asarray(indices, dtype=int)))
    idx = np.asarray(indices, dtype=int)
    return Line(0.0, 0.0, idx, segs[0].start, segs[-1].end, np.eye(2), len(idx), tuple(segs))


def _door_beams() -> np.ndarray:
    """Beams that go through the door from POSE: world direction within atan(0.5 / 4)."""
    return np.abs(np.tan(ANGLES - math.pi / 2)) < 0.125


def test_a_segment_bridging_the_door_is_crossed_by_the_rays_through_it():
    world = furnished_world()
    true_r, ids = raycast(world, POSE, ANGLES)
    door = _door_beams()
    assert door.sum() >= 20 and np.all(ids[door] == 2), "through the door to the east wall, 12 m"
    bridging = _line([((8.0, 3.0), (8.0, 6.0))])
    passing = pass_through_rays([bridging], true_r, true_r, ANGLES, sigma=0.03, max_range=32.0)
    assert np.array_equal(passing, door)
    # The same wall cut at the door: no ray passes through it.
    cut = _line([((8.0, 3.0), (8.0, 4.0)), ((8.0, 5.0), (8.0, 6.0))])
    assert not pass_through_rays([cut], true_r, true_r, ANGLES, sigma=0.03, max_range=32.0).any()
    # A ray whose reading is invalid (no return, beyond the max range) does not count.
    far = true_r.copy()
    far[door] = 40.0
    assert not pass_through_rays([bridging], far, true_r, ANGLES, sigma=0.03, max_range=32.0).any()


def test_tally_counts_the_bridging_segments_rays_by_what_the_segment_lies_on():
    world = furnished_world()
    true_r, ids = raycast(world, POSE, ANGLES)
    on_partition = np.flatnonzero(np.isin(ids, (5, 6)))
    scan = BenchScan(np.array(POSE), true_r.copy(), true_r, ids, np.zeros(len(ANGLES), dtype=bool), {})
    config = BenchConfig(scans=1, spurious=0.0)
    bridging = _line([((8.0, 3.0), (8.0, 6.0))], on_partition)
    tally = FurnishedTally()
    tally_scan(tally, [bridging], scan, ANGLES, config, world.kind)
    door = int(_door_beams().sum())
    assert tally.passing == door and tally.passing_by_kind == {"wall": door}
    # The measured ranges through the door are 8 m beyond the segment: gross ray-cast errors.
    assert tally.far == door and tally.scans == 1 and tally.segments == 1
    cut = _line([((8.0, 3.0), (8.0, 4.0)), ((8.0, 5.0), (8.0, 6.0))], on_partition)
    clean = FurnishedTally()
    tally_scan(clean, [cut], scan, ANGLES, config, world.kind)
    assert clean.passing == 0 and clean.far == 0 and clean.hits > 0
    assert clean.summary()["rmse_mm"] == pytest.approx(0.0, abs=1e-6)


@pytest.mark.timeout(120)
def test_the_condition_runs_and_reports_pass_through_rays_per_method():
    result = run_furnished(furnished_config(scans=6), {"wsac": None, "iepf": None}, progress=False)
    text = format_furnished(result)
    assert "## Furnished rooms" in text and "pass-through rays/scan" in text
    for name in ("wsac", "iepf"):
        s = result.tallies[name].summary()
        assert s["scans"] == 6 and 0.0 < s["f"] <= 1.0 and s["pass_per_scan"] >= 0
        assert f"| {name.upper()} | {s['pass_per_scan']:.2f} |" in text
    assert any(s.spurious.any() for s in result.scans), "spurious and mixed readings are in the scans"


def test_mixed_pixels_reach_the_benchmark_as_not_clean():
    world = furnished_world()
    scans = simulate(BenchConfig(scans=5, spurious=0.0, mixed=1.0), world)
    flagged = np.concatenate([s.spurious for s in scans])
    assert flagged.any(), "with spurious 0, every flagged reading is a mixed pixel"
    plain = simulate(BenchConfig(scans=5, spurious=0.0), world)
    assert not np.concatenate([s.spurious for s in plain]).any()
    # Arcs have no true line: only straight walls are in the truth, collinear walls as one.
    seen = set().union(*(s.truth for s in scans))
    assert seen <= {1, 2, 3, 4, 5, 8, 10} and 5 in seen
    assert not np.isin(np.concatenate([s.wall_ids for s in scans]), (6, 7, 9)).any()


def test_the_paper_settings_scans_are_unchanged():
    # Digest from the benchmark's simulate (then mapping.bench) before the furnished world was added.
    h = hashlib.sha256()
    for sc in simulate(BenchConfig(scans=30, seed=3)):
        h.update(sc.ranges.tobytes())
        h.update(sc.spurious.tobytes())
        h.update(repr(sorted(sc.truth.items())).encode())
    assert h.hexdigest() == "3dbea152a232a0879bf13ffa31b60a2ce62a3b39fa33fd91ba75e43b6a3fa0f0"


@pytest.mark.timeout(120)
def test_cli_reports_the_furnished_rooms_and_writes_their_figure(tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["bench", "--scans", "4", "--no-conditions", "--out", str(out), "--no-progress",
                 "--methods", "smsm,iepf"]) == 0
    text = capsys.readouterr().out
    md = (out / "bench.md").read_text()
    assert "## Furnished rooms" in md and "## Furnished rooms" in text and "| SMSM |" in md.split("Furnished")[1]
    png = (out / "furnished.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    out2 = tmp_path / "c"
    assert main(["bench", "--scans", "2", "--no-conditions", "--no-furnished", "--out", str(out2),
                 "--no-progress", "--methods", "smsm"]) == 0
    assert "Furnished" not in (out2 / "bench.md").read_text() and not (out2 / "furnished.png").exists()
