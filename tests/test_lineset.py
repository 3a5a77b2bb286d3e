"""A scan's lines as arrays (mapping.lineset): WSAC hands over its lines with their
`LineSet` (`ExtractedLines`), the same arrays bit for bit as `LineSet.from_lines` reads
from the `Line` objects, and a list changed after the extraction is read from its lines."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from fixtures.world import NoiseModel, furnished_world, poses_along_path, simulate_scan
from mapping import extract_lines
from mapping.lineset import ExtractedLines, LineSet

ANGLES = np.deg2rad(np.arange(361) * 0.5)
FIELDS = ("r", "alpha", "covariance", "segments", "segment_line", "points", "point_line", "n_points")


@pytest.fixture(scope="module")
def scans():
    """(lines, ranges) of 12 furnished-path scans (several lines, many segments each)."""
    world = furnished_world()
    rng = np.random.default_rng(3)
    out = []
    for k, pose in enumerate(poses_along_path(world, 300)[::25]):
        ranges = simulate_scan(world, pose, ANGLES, NoiseModel(), rng).ranges
        out.append((extract_lines(ranges, ANGLES, seed=k), ranges))
    return out


def assert_same(a: LineSet, b: LineSet) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name
        assert x.flags.c_contiguous, name


def test_wsac_lines_carry_the_arrays_from_lines_would_read(scans):
    segments = 0
    for lines, ranges in scans:
        assert isinstance(lines, ExtractedLines) and lines.carried() is not None
        segments += sum(len(ln.segments) for ln in lines)
        assert_same(LineSet.from_lines(lines, ranges, ANGLES), LineSet.from_lines(list(lines), ranges, ANGLES))
        assert_same(LineSet.from_lines(lines), LineSet.from_lines(list(lines)))
    assert segments > 3 * sum(len(lines) for lines, _ in scans)  # lines of several pieces are exercised


def test_the_interpreted_kernel_hands_over_the_same_arrays(scans):
    lines, ranges = scans[4]
    plain = extract_lines(ranges, ANGLES, seed=4, compiled=False)
    assert_same(LineSet.from_lines(plain, ranges, ANGLES), LineSet.from_lines(lines, ranges, ANGLES))


@pytest.mark.parametrize("change", ["pop", "reverse", "append", "replace", "clear"])
def test_a_list_changed_after_the_extraction_is_read_from_its_lines(scans, change):
    ranges = scans[2][1]
    lines = extract_lines(ranges, ANGLES, seed=2)
    other = scans[5][0][0]
    if change == "pop":
        lines.pop(0)
    elif change == "reverse":
        lines.reverse()
    elif change == "append":
        lines.append(lines[0])
    elif change == "replace":
        lines[1] = other
    else:
        lines.clear()
    assert lines.carried() is None
    assert_same(LineSet.from_lines(lines, ranges, ANGLES), LineSet.from_lines(list(lines), ranges, ANGLES))


def test_a_line_changed_in_place_is_seen_by_the_carried_arrays(scans):
    ranges = scans[1][1]
    lines = extract_lines(ranges, ANGLES, seed=1)
    lines[0].covariance[0, 0] *= 4.0
    lines[-1].segments[-1].end[1] += 0.5
    assert lines.carried() is not None
    assert_same(LineSet.from_lines(lines, ranges, ANGLES), LineSet.from_lines(list(lines), ranges, ANGLES))


def test_slices_copies_and_pickles_are_plain_lists_of_the_lines(scans):
    # a copy's Line arrays would no longer be views of the carried ones
    lines, ranges = scans[3]
    for other in (lines[1:], copy.copy(lines), copy.deepcopy(lines), pickle.loads(pickle.dumps(lines))):
        assert type(other) is list
    assert copy.copy(lines) == lines
    assert_same(LineSet.from_lines(pickle.loads(pickle.dumps(lines)), ranges, ANGLES),
                LineSet.from_lines(lines, ranges, ANGLES))


def test_a_scan_with_too_few_readings_gives_empty_extracted_lines():
    lines = extract_lines(np.array([1.0, 1.0, 1.0]), np.array([0.0, 0.01, 0.02]), seed=0)
    assert lines == [] and isinstance(lines, ExtractedLines)
    assert len(LineSet.from_lines(lines, np.ones(3), np.zeros(3))) == 0


def test_a_readings_index_outside_the_scan_still_raises(scans):
    lines, ranges = scans[0]
    with pytest.raises(IndexError):
        LineSet.from_lines(lines, ranges[:10], ANGLES[:10])


def test_the_extractions_lines_have_every_field_as_their_constructor_gives_them(scans):
    # frozen_instance fills the fields without the dataclass's __init__: none may be missing
    from dataclasses import fields

    from mapping.line import Line, Segment

    lines, _ = scans[6]
    for line in lines:
        assert list(vars(line)) == [f.name for f in fields(Line)] == list(vars(Line(**vars(line))))
        for piece in line.segments:
            assert list(vars(piece)) == [f.name for f in fields(Segment)]
    arrays, _ = lines.carried()
    assert list(vars(arrays)) == [f.name for f in fields(LineSet)]


@pytest.mark.parametrize("compiled", [True, False])
def test_the_lines_moved_without_their_readings_are_the_transformed_lines_to_the_bit(scans, monkeypatch, compiled):
    # transformed_lines (the mapper's world-frame set) moves what transformed moves but the
    # readings, which it leaves empty
    from mapping import _lineset_kernel, lineset
    from mapping.linemap import compile_kernels

    if compiled:
        assert compile_kernels()
    monkeypatch.setattr(lineset, "_KERNELS", lineset.SWITCH.compiled if compiled else _lineset_kernel)
    for k, (lines, ranges) in enumerate(scans):
        scan = LineSet.from_lines(lines, ranges, ANGLES)
        assert len(scan.points) > 0
        pose = np.array([0.3 * k - 1.0, 2.0 - 0.1 * k, 0.7 * k - 3.0])  # some turn r negative
        full, lines_only = scan.transformed(pose), scan.transformed_lines(pose)
        for name in ("r", "alpha", "covariance", "segments", "segment_line", "n_points"):
            x, y = getattr(full, name), getattr(lines_only, name)
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
        assert lines_only.points.shape == (0, 2) and lines_only.points.dtype == np.float64
        assert lines_only.point_line.shape == (0,) and lines_only.point_line.dtype == np.intp
        assert lines_only.points.flags.c_contiguous and lines_only.points.flags.writeable
