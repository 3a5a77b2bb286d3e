"""The public API: mapping.extract_lines, its input validation and its result type."""

from __future__ import annotations

import math

import numpy as np
import pytest

import mapping
from mapping import Line, Segment, WSACParams, extract_lines

ANGLES = np.deg2rad(np.arange(361) * 0.5)


def wall_scan(r=2.0):
    """Noiseless ranges of a wall y = r in front of the scanner, over the 180 deg scan."""
    with np.errstate(divide="ignore"):
        ranges = r / np.sin(ANGLES)
    ranges[(ranges > 20) | ~np.isfinite(ranges)] = np.nan
    return ranges


def test_returns_lines_in_hesse_form():
    lines = extract_lines(wall_scan(), ANGLES, seed=0)
    assert len(lines) == 1
    line = lines[0]
    assert isinstance(line, Line) and all(isinstance(s, Segment) for s in line.segments)
    assert line.r == pytest.approx(2.0, abs=1e-6) and line.alpha == pytest.approx(math.pi / 2, abs=1e-6)
    assert line.indices.dtype.kind == "i" and line.n_points == line.indices.size
    assert line.start.shape == (2,) and line.end.shape == (2,)
    assert line.covariance.shape == (2, 2)


def test_accepts_lists_and_the_scan_order_of_a_subset():
    ranges = wall_scan()
    sub = slice(100, 260)
    lines = extract_lines(list(ranges[sub]), list(ANGLES[sub]), seed=0)
    assert len(lines) == 1 and lines[0].indices[0] >= 0 and lines[0].indices[-1] < 160


def test_all_nan_scan_gives_no_lines():
    assert extract_lines(np.full(361, np.nan), ANGLES) == []


@pytest.mark.parametrize(
    ("ranges", "angles", "message"),
    [
        (np.ones(3), np.zeros(4), "same length"),
        (np.array([]), np.array([]), "empty scan"),
        (np.ones(3), np.array([0.0, np.nan, 0.2]), "angles must all be finite"),
        (np.array([1.0, -1.0, 1.0]), np.array([0.0, 0.1, 0.2]), "negative"),
        (np.array([1.0, np.inf, 1.0]), np.array([0.0, 0.1, 0.2]), "inf"),
        (np.ones((2, 2)), np.ones((2, 2)), "1-D"),
        (["a", "b"], [0.0, 1.0], "numeric"),
    ],
)
def test_bad_input_raises_value_error(ranges, angles, message):
    with pytest.raises(ValueError, match=message):
        extract_lines(ranges, angles)


def test_bad_method_and_params():
    with pytest.raises(ValueError, match="method must be one of wsac, smsm, iepf"):
        extract_lines(wall_scan(), ANGLES, method="hough")
    with pytest.raises(ValueError, match="must be a WSACParams"):
        extract_lines(wall_scan(), ANGLES, params={"c_l": 12})


def test_generator_seed_is_accepted():
    a = extract_lines(wall_scan(), ANGLES, seed=np.random.default_rng(1))
    assert len(a) == 1


@pytest.mark.parametrize("method", ["smsm", "iepf"])
def test_baselines_dispatch(method):
    pytest.importorskip(f"mapping.{method}")
    lines = extract_lines(wall_scan(), ANGLES, method=method, seed=0)
    assert any(abs(ln.r - 2.0) < 0.01 and abs(ln.alpha - math.pi / 2) < 0.01 for ln in lines)
    with pytest.raises(ValueError, match="params for method"):
        extract_lines(wall_scan(), ANGLES, method=method, params=WSACParams())


def test_public_names():
    for name in ("extract_lines", "Line", "Segment", "WSACParams", "BreakpointParams"):
        assert hasattr(mapping, name)
