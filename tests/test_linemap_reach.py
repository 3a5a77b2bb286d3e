"""The line map's reach cut (`mapping._linemap_kernel.within_reach`): the rows it leaves
out of the association's and the merges' loops are rows those loops would not have paired,
so `gate_pairs` and `merge_pairs` give what they give over every row."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping import _linemap_kernel as kernel

GATE, GAP = 13.82, 1.0


def _every_row(points, tr_r, tc, ts, tr_cov, ext, ext_n, var_r, var_a, gate, gap):
    return np.flatnonzero(ext_n > 0).astype(np.int64)


def _scene(rng: np.random.Generator, n_rows: int, n_lines: int, spread: float):
    """Random tracks over a square ``spread`` metres wide and a scan's lines near (0, 0),
    a share of them copies of tracks (so that pairs gate), with world covariances."""
    tr_a = rng.uniform(-math.pi, math.pi, n_rows)
    tr_r = np.abs(rng.normal(0.0, spread, n_rows))
    tr_cov = np.zeros((n_rows, 2, 2))
    tr_cov[:, 0, 0] = rng.uniform(1e-5, 4e-2, n_rows)
    tr_cov[:, 1, 1] = rng.uniform(1e-6, 4e-3, n_rows)
    tr_cov[:, 0, 1] = tr_cov[:, 1, 0] = 0.3 * np.sqrt(tr_cov[:, 0, 0] * tr_cov[:, 1, 1])
    lo = rng.uniform(-spread, spread, n_rows)
    ext = np.full((n_rows, 2, 2), np.nan)
    ext[:, 0, 0], ext[:, 0, 1] = lo, lo + rng.uniform(0.2, 10.0, n_rows)
    ext_n = np.ones(n_rows, np.intp)
    ext_n[rng.random(n_rows) < 0.1] = 0
    src = rng.choice(np.flatnonzero((tr_r < 5.0) & (ext_n > 0)), n_lines)  # the scan sees walls near (0, 0)
    line_r = np.abs(tr_r[src] + rng.normal(0.0, 0.05, n_lines))
    line_a = tr_a[src] + rng.normal(0.0, 0.02, n_lines)
    line_cov = tr_cov[src] * rng.uniform(0.5, 2.0, (n_lines, 1, 1))
    t0 = rng.uniform(-4.0, 2.0, n_lines)
    t1 = t0 + rng.uniform(0.1, 3.0, n_lines)
    seen = rng.random(n_lines) < 0.7  # most of those walls' extents reach the piece seen, some fall short
    ext[src[seen], 0, 0] = np.minimum(ext[src[seen], 0, 0], t0[seen] + 0.5)
    ext[src[seen], 0, 1] = np.maximum(ext[src[seen], 0, 1], t0[seen] + 0.6)
    n, d = np.stack([np.cos(line_a), np.sin(line_a)], 1), np.stack([-np.sin(line_a), np.cos(line_a)], 1)
    segs = np.stack([line_r[:, None] * n + t0[:, None] * d, line_r[:, None] * n + t1[:, None] * d], 1)
    return (line_r, line_a, line_cov, np.ascontiguousarray(segs), np.arange(n_lines + 1), tr_r, tr_a,
            np.cos(tr_a), np.sin(tr_a), tr_cov, ext, ext_n)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("spread", [3.0, 30.0])
def test_reach_cut_keeps_every_pair(monkeypatch, seed, spread):
    rng = np.random.default_rng(seed)
    (line_r, line_a, line_cov, segs, seg_start, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n) = _scene(rng, 400, 12, spread)
    cut_gate = kernel.gate_pairs(line_r, line_a, line_cov, segs, seg_start, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n,
                                 GATE, GAP)
    rows = np.unique(np.concatenate([cut_gate[1], rng.integers(0, len(tr_r), 8)])).astype(np.int64)
    cut_merge = kernel.merge_pairs(rows, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n, GATE, GAP)
    near = kernel.within_reach(segs.reshape(-1, 2), tr_r, tc, ts, tr_cov, ext, ext_n, line_cov[:, 0, 0].max(),
                               line_cov[:, 1, 1].max(), GATE, GAP)
    monkeypatch.setattr(kernel, "within_reach", _every_row)
    full_gate = kernel.gate_pairs(line_r, line_a, line_cov, segs, seg_start, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n,
                                  GATE, GAP)
    full_merge = kernel.merge_pairs(rows, tr_r, tr_a, tc, ts, tr_cov, ext, ext_n, GATE, GAP)
    assert len(full_gate[0]) > 0
    for cut, full in ((cut_gate, full_gate), (cut_merge, full_merge)):
        for a, b in zip(cut, full, strict=True):
            np.testing.assert_array_equal(a, b)
    if spread > 10.0:  # the cut is worth having: most far rows are left out
        assert len(near) < 0.5 * np.count_nonzero(ext_n)


def test_reach_cut_of_no_points_is_empty():
    tr = np.ones(3)
    ext = np.zeros((3, 1, 2))
    assert kernel.within_reach(np.zeros((0, 2)), tr, tr, 0 * tr, np.ones((3, 2, 2)), ext, np.ones(3, np.intp), 0.0,
                               0.0, GATE, GAP).size == 0
