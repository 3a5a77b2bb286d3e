"""Line fits: TLS/WTLS against closed forms, covariance against Monte Carlo, the CRB, make_line."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.fit import (
    cramer_rao_bound,
    fit_tls,
    fit_wtls,
    make_line,
    normalize,
    orthogonal_distance,
)


def points_on_line(r, alpha, t):
    c, s = math.cos(alpha), math.sin(alpha)
    return r * c - t * s, r * s + t * c


def svd_line(x, y, w=None):
    """Reference TLS: the normal is the singular vector of the smallest singular value."""
    w = np.ones_like(x) if w is None else w
    mx, my = np.average(x, weights=w), np.average(y, weights=w)
    a = np.column_stack([x - mx, y - my]) * np.sqrt(w)[:, None]
    normal = np.linalg.svd(a)[2][-1]
    return normalize(mx * normal[0] + my * normal[1], math.atan2(normal[1], normal[0]))


def test_normalize():
    assert normalize(-2.0, 0.5) == pytest.approx((2.0, 0.5 - math.pi))
    r, a = normalize(1.0, 3 * math.pi)
    assert (r, a) == pytest.approx((1.0, math.pi))
    assert normalize(1.0, -math.pi)[1] == pytest.approx(math.pi)


@pytest.mark.parametrize("alpha", [-3.0, -1.2, 0.0, 0.4, 1.5707963, 2.9, math.pi])
def test_tls_recovers_exact_line(alpha):
    x, y = points_on_line(2.5, alpha, np.linspace(-3, 4, 20))
    fit = fit_tls(x, y)
    assert fit.r == pytest.approx(2.5, abs=1e-9)
    assert math.cos(fit.alpha - alpha) == pytest.approx(1.0, abs=1e-12)
    assert -math.pi < fit.alpha <= math.pi
    assert fit.rms < 1e-9


def test_tls_and_wtls_match_svd():
    rng = np.random.default_rng(0)
    for _ in range(20):
        r, a = rng.uniform(0.1, 10), rng.uniform(-math.pi, math.pi)
        x, y = points_on_line(r, a, rng.uniform(-5, 5, 30))
        x, y = x + rng.normal(0, 0.05, 30), y + rng.normal(0, 0.05, 30)
        w = rng.uniform(0.1, 3, 30)
        for fit, ref in ((fit_tls(x, y), svd_line(x, y)), (fit_wtls(x, y, w), svd_line(x, y, w))):
            assert fit.r == pytest.approx(ref[0], abs=1e-9)
            assert math.remainder(fit.alpha - ref[1], 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_orthogonal_distance_sign():
    assert orthogonal_distance(np.array([3.0]), np.array([0.0]), 2.0, 0.0)[0] == pytest.approx(1.0)
    assert orthogonal_distance(np.array([1.0]), np.array([5.0]), 2.0, 0.0)[0] == pytest.approx(-1.0)


def test_covariance_matches_monte_carlo():
    rng = np.random.default_rng(1)
    r, a, sigma = 3.0, 0.7, 0.02
    t = np.linspace(-1.0, 2.5, 40)  # off-centre: r and alpha correlated
    x0, y0 = points_on_line(r, a, t)
    estimates, covariances = [], []
    for _ in range(3000):
        fit = fit_tls(x0 + rng.normal(0, sigma, t.size), y0 + rng.normal(0, sigma, t.size))
        estimates.append((fit.r, math.remainder(fit.alpha - a, 2 * math.pi)))
        covariances.append(fit.covariance)
    empirical = np.cov(np.array(estimates).T)
    predicted = np.mean(covariances, axis=0)
    assert np.allclose(np.diag(predicted), np.diag(empirical), rtol=0.1)
    corr = lambda c: c[0, 1] / math.sqrt(c[0, 0] * c[1, 1])  # noqa: E731
    assert corr(predicted) == pytest.approx(corr(empirical), abs=0.05)
    # A known sigma gives the same, without estimating it.
    fit = fit_tls(x0 + rng.normal(0, sigma, t.size), y0 + rng.normal(0, sigma, t.size), sigma=sigma)
    assert np.allclose(np.diag(fit.covariance), np.diag(empirical), rtol=0.1)


def test_wtls_covariance_with_inverse_variance_weights():
    rng = np.random.default_rng(2)
    r, a = 2.0, -0.4
    t = np.linspace(-2, 2, 50)
    sd = np.where(np.arange(50) % 2, 0.01, 0.05)  # orthogonal noise per point
    x0, y0 = points_on_line(r, a, t)
    c, s = math.cos(a), math.sin(a)
    estimates = []
    for _ in range(2000):
        e = rng.normal(0, sd)
        fit = fit_wtls(x0 + e * c, y0 + e * s, 1 / sd**2, sigma=1.0)
        estimates.append((fit.r, math.remainder(fit.alpha - a, 2 * math.pi)))
    assert np.allclose(np.diag(fit.covariance), np.var(np.array(estimates), axis=0), rtol=0.12)


def test_cramer_rao_bound_for_range_noise():
    # A wall seen obliquely: the ML fit (WTLS with weights 1/cos^2 of the incidence) reaches the bound.
    rng = np.random.default_rng(3)
    sigma = 0.03
    angles = np.deg2rad(np.arange(20, 70, 0.5))
    r_wall, a_wall = 3.0, 0.2
    ranges = r_wall / np.cos(angles - a_wall)
    crb = cramer_rao_bound(ranges * np.cos(angles), ranges * np.sin(angles), sigma)
    estimates = []
    w = 1 / np.cos(angles - a_wall) ** 2
    for _ in range(2000):
        rho = ranges + rng.normal(0, sigma, angles.size)
        fit = fit_wtls(rho * np.cos(angles), rho * np.sin(angles), w)
        estimates.append((fit.r, fit.alpha))
    assert np.allclose(np.var(np.array(estimates), axis=0), np.diag(crb), rtol=0.12)
    # Frontal wall: the bound is the plain TLS covariance at sigma.
    t = np.linspace(-1, 1, 30)
    x, y = points_on_line(2.0, 0.0, t)
    # Beams hit a frontal wall at varying incidence, so the bound is below sigma^2/n.
    assert crb_r_frontal(x, y, sigma) <= sigma**2 / 30 * 1.0001


def crb_r_frontal(x, y, sigma):
    return cramer_rao_bound(x, y, sigma)[0, 0]


def test_fit_input_errors():
    with pytest.raises(ValueError, match="at least 2"):
        fit_tls([1.0], [2.0])
    with pytest.raises(ValueError, match="same length"):
        fit_tls([1.0, 2.0], [2.0])
    with pytest.raises(ValueError, match="weights"):
        fit_wtls([1.0, 2.0], [0.0, 1.0], [-1.0, 1.0])


def test_make_line_segments_across_a_gap():
    t = np.concatenate([np.linspace(-2, -0.5, 16), np.linspace(0.5, 2, 16)])
    x, y = points_on_line(3.0, 1.2, t)
    indices = np.concatenate([np.arange(10, 26), np.arange(40, 56)])
    line = make_line(x, y, indices, fit_tls(x, y))
    assert len(line.segments) == 2
    assert np.array_equal(line.segments[0].indices, np.arange(10, 26))
    assert line.n_points == 32 and line.length == pytest.approx(4.0)
    assert np.allclose(line.start, (x[0], y[0])) and np.allclose(line.end, (x[-1], y[-1]))
    assert line.segments[0].length == pytest.approx(1.5)
    # A few missing readings (spurious ones in between) do not split the line.
    line = make_line(x[:16], y[:16], np.arange(0, 32, 2), fit_tls(x[:16], y[:16]))
    assert len(line.segments) == 1
