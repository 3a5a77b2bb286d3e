"""mapping.raycast: which rays meet which segments, and at what range."""

import math

import numpy as np
import pytest

from mapping.raycast import predicted_ranges, segment_end_points, segment_ranges


def test_a_wall_ahead_is_met_by_the_rays_between_its_ends_at_r_over_cos():
    # The wall y = 2 from x = -1 to x = 1: bearings 63.4 .. 116.6 deg.
    angles = np.deg2rad(np.arange(0.0, 180.5, 0.5))
    t = segment_ranges(angles, np.array([[1.0, 2.0]]), np.array([[-1.0, 2.0]]))[0]
    lo, hi = math.atan2(2, 1), math.atan2(2, -1)
    inside = (angles > lo) & (angles < hi)
    assert np.array_equal(np.isfinite(t), inside)
    np.testing.assert_allclose(t[inside], 2.0 / np.sin(angles[inside]), rtol=1e-12)


def test_end_order_does_not_matter_and_ends_themselves_are_not_met():
    angles = np.array([math.atan2(2, 1), math.pi / 2, math.atan2(2, -1)])
    a = segment_ranges(angles, np.array([[1.0, 2.0]]), np.array([[-1.0, 2.0]]))
    b = segment_ranges(angles, np.array([[-1.0, 2.0]]), np.array([[1.0, 2.0]]))
    np.testing.assert_array_equal(np.isfinite(a), [[False, True, False]])
    np.testing.assert_allclose(a, b, equal_nan=True)


def test_a_segment_behind_the_scanner_or_through_it_meets_no_ray():
    angles = np.deg2rad(np.arange(0.0, 181.0, 1.0))
    behind = segment_ranges(angles, np.array([[1.0, -2.0]]), np.array([[-1.0, -2.0]]))
    through = segment_ranges(angles, np.array([[0.0, 0.0]]), np.array([[0.0, 3.0]]))
    assert not np.isfinite(behind).any() and not np.isfinite(through).any()


def test_the_nearest_of_several_segments_is_the_prediction():
    # A near wall y = 2 (x in -1..1) in front of a far one y = 4 (x in -4..4).
    angles = np.array([math.pi / 2, math.atan2(4, 3), 0.1])
    starts = np.array([[-4.0, 4.0], [-1.0, 2.0]])
    ends = np.array([[4.0, 4.0], [1.0, 2.0]])
    pred = predicted_ranges(angles, starts, ends)
    assert pred[0] == pytest.approx(2.0)  # both met: the near one
    assert pred[1] == pytest.approx(5.0)  # only the far one
    assert math.isnan(pred[2])
    assert np.isnan(predicted_ranges(angles, np.empty((0, 2)), np.empty((0, 2)))).all()


def test_segment_end_points_of_extracted_lines():
    from mapping import extract_lines

    angles = np.deg2rad(np.arange(0.0, 180.5, 0.5))
    with np.errstate(divide="ignore"):
        ranges = 2.0 / np.sin(angles)  # the wall y = 2, seen up to 6 m
    ranges[~(ranges <= 6.0)] = np.nan
    lines = extract_lines(ranges, angles, seed=0)
    starts, ends = segment_end_points(lines)
    assert starts.shape == ends.shape == (sum(len(x.segments) for x in lines), 2)
    pred = predicted_ranges(angles, starts, ends)
    hit = np.isfinite(pred) & np.isfinite(ranges)
    assert hit.sum() > 100
    np.testing.assert_allclose(pred[hit], ranges[hit], atol=1e-6)
