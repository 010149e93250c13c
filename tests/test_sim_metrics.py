"""Collision, clearance and smoothness computations on constructed cases; intervals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from btd_qp.exceptions import InvalidInputError
from btd_qp.sim.metrics import (
    _segments_first_contact,
    _segments_min_distance,
    bootstrap_interval,
    disc_gaps,
    max_curvature,
    max_switch_jump,
    min_gap_linear,
    path_length,
    peak_lateral_acceleration,
    rms_jerk,
    t_interval,
    wall_gap,
    wilson_interval,
)


def test_disc_gaps_on_touching_overlapping_and_free_discs():
    gaps = disc_gaps([0, 0], 1.0, [[3, 0], [0, 2], [1, 1]], [1.0, 1.0, 0.5])
    np.testing.assert_allclose(gaps, [1.0, 0.0, math.sqrt(2) - 1.5])
    assert gaps[2] < 0  # overlapping


def test_disc_gaps_rejects_bad_shapes():
    with pytest.raises(InvalidInputError):
        disc_gaps([0, 0], 1.0, [[1, 2, 3]], [1.0])


def test_wall_gap():
    assert wall_gap([1.0, 5.0], 0.4, 10, 10) == pytest.approx(0.6)
    assert wall_gap([5.0, 9.9], 0.4, 10, 10) == pytest.approx(-0.3)


def test_min_gap_linear_finds_the_closest_approach_between_samples():
    # Passes (0, 1) at s = 1 while both endpoints are sqrt(2) away: sampling would miss it.
    assert min_gap_linear([-1, 1], [1, 0], 2.0) == pytest.approx(1.0)
    # Closest approach after the interval: the end point counts.
    assert min_gap_linear([-3, 1], [1, 0], 1.0) == pytest.approx(math.hypot(2, 1))
    # Moving away: the start counts.
    assert min_gap_linear([1, 1], [1, 0], 5.0) == pytest.approx(math.sqrt(2))
    assert min_gap_linear([0.5, 0], [0, 0], 1.0) == pytest.approx(0.5)


def test_min_gap_linear_against_dense_sampling():
    rng = np.random.default_rng(0)
    for _ in range(200):
        p, v, d = rng.normal(size=2) * 3, rng.normal(size=2), rng.uniform(0, 3)
        s = np.linspace(0, d, 20001)
        dense = np.hypot(*(p[:, None] + v[:, None] * s)).min()
        assert min_gap_linear(p, v, d) <= dense + 1e-12
        assert min_gap_linear(p, v, d) == pytest.approx(dense, abs=1e-6)


def test_path_length_of_a_square():
    sq = [[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]
    assert path_length(sq) == pytest.approx(4.0)
    assert path_length([[1, 1]]) == 0.0


@pytest.mark.parametrize("radius", [0.5, 2.0, 10.0])
def test_curvature_of_a_circle_is_one_over_radius(radius):
    dt, speed = 0.1, 1.0
    t = np.arange(0, 2 * np.pi * radius / speed, dt)
    pts = radius * np.column_stack([np.cos(speed * t / radius), np.sin(speed * t / radius)])
    # A regular polygon inscribed in the circle: turning angle th = speed dt / R over a chord
    # of 2 R sin(th / 2), i.e. 1/R up to the factor (th/2) / sin(th/2).
    th = speed * dt / radius
    assert max_curvature(pts, dt) == pytest.approx((th / 2) / np.sin(th / 2) / radius, rel=1e-9)


def test_curvature_of_a_line_is_zero_and_slow_vertices_are_skipped():
    line = np.column_stack([np.linspace(0, 10, 101), np.zeros(101)])
    assert max_curvature(line, 0.1) == pytest.approx(0.0, abs=1e-12)
    # A right-angle turn while crawling at 0.01 m/s is ignored at min_speed = 0.1 m/s...
    crawl = np.array([[0, 0], [0.001, 0], [0.001, 0.001]])
    assert max_curvature(crawl, 0.1) == 0.0
    # ... and counted at speed: angle pi/2 over a mean segment of 0.1 m.
    fast = np.array([[0, 0], [0.1, 0], [0.1, 0.1]])
    assert max_curvature(fast, 0.1) == pytest.approx((np.pi / 2) / 0.1)


def test_rms_jerk_of_polynomials():
    dt = 0.1
    t = np.arange(0, 5, dt)
    # Quadratic motion has zero jerk, a cubic x = t^3 has jerk 6 m/s^3 exactly.
    quad = np.column_stack([t**2, 3 * t])
    assert rms_jerk(quad, dt) == pytest.approx(0.0, abs=1e-9)
    cubic = np.column_stack([t**3, np.zeros_like(t)])
    assert rms_jerk(cubic, dt) == pytest.approx(6.0, rel=1e-9)


def test_wilson_interval_known_values():
    # Reference values (Wilson 1927 / Newcombe 1998, Table I): 0/10 and 1/29 etc.
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(81, 263)
    assert (lo, hi) == (pytest.approx(0.2553, abs=1e-4), pytest.approx(0.3662, abs=1e-4))
    with pytest.raises(InvalidInputError):
        wilson_interval(3, 0)


def test_t_interval_covers_the_mean_and_shrinks():
    rng = np.random.default_rng(1)
    x = rng.normal(5.0, 1.0, size=400)
    lo, hi = t_interval(x)
    assert lo < x.mean() < hi and hi - lo == pytest.approx(2 * 1.966 * x.std(ddof=1) / 20, rel=1e-2)
    assert all(math.isnan(v) for v in t_interval([1.0]))


def test_bootstrap_interval_is_reproducible_and_contains_the_median():
    x = np.random.default_rng(2).exponential(size=300)
    a = bootstrap_interval(x, "median", seed=3)
    assert a == bootstrap_interval(x, "median", seed=3)
    assert a[0] < np.median(x) < a[1]


@pytest.mark.parametrize(("radius", "speed"), [(0.5, 0.4), (2.0, 1.5), (10.0, 2.0)])
def test_peak_lateral_acceleration_of_a_circle(radius, speed):
    dt = 0.1
    phi = speed * dt / radius
    a = np.arange(60) * phi
    pts = radius * np.column_stack([np.cos(a), np.sin(a)])
    # samples φ apart on the circle: |v × a| / |v| = 2R (1 − cos φ) / dt², → v²/R
    exact = 2 * radius * (1 - math.cos(phi)) / dt**2
    assert peak_lateral_acceleration(pts, dt) == pytest.approx(exact, rel=1e-12)
    assert exact == pytest.approx(speed**2 / radius, rel=phi**2)


def test_peak_lateral_acceleration_of_straight_accelerating_and_resting_paths():
    t = np.arange(30) * 0.1
    line = np.column_stack([0.5 * t**2, 2 * 0.5 * t**2])  # along (1, 2), accelerating
    assert peak_lateral_acceleration(line, 0.1) < 1e-12
    assert peak_lateral_acceleration(np.zeros((10, 2)), 0.1) == 0.0
    # a parabola y = x²/2 at unit x-speed: lateral acceleration 1/(1 + x²)^(3/2)... at x = 0: 1
    x = np.linspace(-1, 1, 201)
    dt = x[1] - x[0]
    para = np.column_stack([x, x**2 / 2])
    assert peak_lateral_acceleration(para, dt) == pytest.approx(1.0, rel=1e-12)


def test_max_switch_jump():
    before = np.array([[1.0, 0.0], [0.0, 2.0], [5.0, 5.0]])
    after = np.array([[9.0, 9.0], [1.0, 0.0], [3.0, 2.0]])
    # jumps: ‖after[1] − before[0]‖ = 0, ‖after[2] − before[1]‖ = 3
    assert max_switch_jump(before, after) == pytest.approx(3.0)
    assert max_switch_jump(before[:1], after[:1]) == 0.0
    with pytest.raises(InvalidInputError):
        max_switch_jump(before, after[:2])


def test_segment_distance_and_first_contact_against_dense_sampling():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(300, 2)) * 2
    b = a + rng.normal(size=(300, 2)) * 3
    reach = rng.uniform(0.2, 2.0, 300)
    dist = _segments_min_distance(a, b)
    first = _segments_first_contact(a, b, reach)
    s = np.linspace(0, 1, 20001)
    for i in range(300):
        pts = a[i] + s[:, None] * (b[i] - a[i])
        d = np.hypot(pts[:, 0], pts[:, 1])
        assert dist[i] == pytest.approx(min_gap_linear(a[i], b[i] - a[i], 1.0), abs=1e-12)
        assert dist[i] <= d.min() + 1e-12
        inside = np.flatnonzero(d <= reach[i])
        if inside.size:
            assert first[i] == pytest.approx(s[inside[0]], abs=1e-4)
        else:
            assert np.isnan(first[i]) or dist[i] > reach[i] - 1e-6
