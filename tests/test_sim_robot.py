"""The unicycle robot and its tracking controller (btd_qp.sim.robot)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from btd_qp import PiecewiseBezier
from btd_qp.exceptions import ConfigurationError, InvalidInputError
from btd_qp.sim.robot import (
    TrackerGains,
    Unicycle,
    UnicycleLimits,
    UnicycleTracker,
    _derivatives,
    _positions,
    reference_states,
    track,
    unicycle_step,
    wrap_angle,
)

UNLIMITED = UnicycleLimits(
    max_speed=100.0, max_turn_rate=100.0, max_acceleration=None, max_angular_acceleration=None
)


def _kinematics(v: float, w: float):
    return lambda _t, q: [v * math.cos(q[2]), v * math.sin(q[2]), w]


def _s_curve() -> PiecewiseBezier:
    """Two cubic segments, C¹ at the joint, speed about 1–2 m/s and never zero."""
    cp = np.array(
        [
            [[0.0, 0.0], [2.0, 0.0], [4.0, 2.0], [6.0, 2.0]],
            [[6.0, 2.0], [8.0, 2.0], [10.0, -1.0], [12.0, 0.0]],
        ]
    )
    return PiecewiseBezier(cp, [0.0, 4.0, 8.0])


def _start_pose(ref: PiecewiseBezier, t: float) -> np.ndarray:
    x, y, th, _, _ = reference_states(ref, [t])[0]
    return np.array([x, y, th])


@pytest.mark.parametrize(
    ("v", "w", "dt"),
    [(1.3, 0.7, 0.9), (-0.8, 2.5, 0.3), (2.0, 0.0, 1.5), (1.0, 1e-10, 2.0), (0.0, 1.2, 0.5)],
)
def test_unicycle_step_is_the_exact_solution_of_the_kinematics(v, w, dt):
    q0 = np.array([1.0, -2.0, 0.4])
    sol = solve_ivp(_kinematics(v, w), (0.0, dt), q0, rtol=1e-12, atol=1e-12, method="DOP853")
    np.testing.assert_allclose(unicycle_step(q0, v, w, dt), sol.y[:, -1], rtol=0, atol=1e-10)


def test_unicycle_step_is_continuous_as_the_turn_rate_vanishes():
    q0 = [0.0, 0.0, 1.0]
    straight = unicycle_step(q0, 1.5, 0.0, 2.0)
    for w in (1e-6, 1e-9, 1e-12):
        np.testing.assert_allclose(unicycle_step(q0, 1.5, w, 2.0), straight, atol=4e-6 * w / 1e-6)


def test_held_commands_agree_with_solve_ivp_of_the_piecewise_constant_input():
    rng = np.random.default_rng(3)
    robot = Unicycle([0.5, 0.5, -0.3], UNLIMITED)
    q = robot.pose.copy()
    for _ in range(40):
        v, w, h = rng.uniform(-2, 2), rng.uniform(-3, 3), rng.uniform(0.01, 0.2)
        robot.apply(v, w, h)
        sol = solve_ivp(_kinematics(v, w), (0.0, h), q, rtol=1e-12, atol=1e-12, method="DOP853")
        q = sol.y[:, -1]
    np.testing.assert_allclose(robot.pose, q, atol=1e-9)


def test_flat_outputs_of_a_parabola_match_the_analytic_values():
    # r(t) = (t, t²/2) on [0, 2] is the quadratic Bézier (0,0), (1,0), (2,2)
    ref = PiecewiseBezier(np.array([[[0.0, 0.0], [1.0, 0.0], [2.0, 2.0]]]), [0.0, 2.0])
    t = np.linspace(0.0, 2.0, 21)
    s = reference_states(ref, t)
    np.testing.assert_allclose(s[:, :2], np.column_stack([t, t**2 / 2]), atol=1e-14)
    np.testing.assert_allclose(s[:, 2], np.arctan(t), atol=1e-14)
    np.testing.assert_allclose(s[:, 3], np.sqrt(1 + t**2), atol=1e-14)
    np.testing.assert_allclose(s[:, 4], 1 / (1 + t**2), atol=1e-14)


def test_heading_of_a_reference_starting_from_rest_is_along_its_acceleration():
    # r(t) = (3, 4)/5 · t²: at rest at t = 0, accelerating along (3, 4)
    d = np.array([0.6, 0.8])
    ref = PiecewiseBezier(np.array([[[0.0, 0.0], [0.0, 0.0], d]]), [0.0, 1.0])
    s = reference_states(ref, [0.0, 0.5])
    assert s[0, 3] == 0.0 and s[0, 4] == 0.0
    np.testing.assert_allclose(s[:, 2], math.atan2(0.8, 0.6), atol=1e-14)


def test_a_straight_reference_is_tracked_exactly_from_the_right_start():
    ref = PiecewiseBezier.line([1.0, 1.0], [9.0, 7.0], 0.0, 10.0, k=3)
    robot = Unicycle(_start_pose(ref, 0.0), UNLIMITED)
    run = track(ref, UnicycleTracker(5.0, 5.0), robot, 0.0, 10.0, dt=0.1)
    assert run.max_error < 1e-12


def test_tracking_a_curved_reference_from_the_right_start_converges_as_the_rate_grows():
    ref = _s_curve()
    errors = []
    for dt in (0.02, 0.01, 0.005, 0.0025):
        robot = Unicycle(_start_pose(ref, 0.0), UNLIMITED)
        errors.append(track(ref, UnicycleTracker(5.0, 5.0), robot, 0.0, 8.0, dt=dt).max_error)
    ratios = np.array(errors[1:]) / np.array(errors[:-1])
    assert (ratios < 0.6).all(), (errors, ratios)  # first order in dt (zero-order hold)
    assert errors[-1] < 2e-3


def _lyapunov(run, ref, gains):
    """V = k_y (e_x² + e_y²)/2 + e_θ²/2 along a run (De Luca, Oriolo & Vendittelli 2001)."""
    states = reference_states(ref, run.times)
    th = run.poses[:, 2]
    dx, dy = states[:, 0] - run.poses[:, 0], states[:, 1] - run.poses[:, 1]
    ex = np.cos(th) * dx + np.sin(th) * dy
    ey = -np.sin(th) * dx + np.cos(th) * dy
    eth = np.array([wrap_angle(a) for a in states[:, 2] - th])
    return gains.k_y * (ex**2 + ey**2) / 2 + eth**2 / 2


def test_convergence_from_an_offset_start_within_the_limits():
    ref = _s_curve()
    q0 = _start_pose(ref, 0.0) + np.array([-0.2, 0.4, 0.5])
    run = track(ref, UnicycleTracker(2.0, 3.0), Unicycle(q0), 0.0, 8.0, dt=0.01)
    assert run.position_errors[0] > 0.4
    assert run.position_errors[-1] < 0.02
    assert np.abs(run.commands[:, 0]).max() <= 2.0
    assert np.abs(run.commands[:, 1]).max() <= 3.0


def test_lyapunov_function_decreases_without_saturation():
    # V' = −k_x k_y e_x² − k_θ e_θ² <= 0 when nothing saturates; sampled with the
    # zero-order hold it may rise by a discretisation error only
    ref = _s_curve()
    gains = TrackerGains()
    q0 = _start_pose(ref, 0.0) + np.array([-0.2, 0.4, 0.5])
    run = track(ref, UnicycleTracker(100.0, 100.0, gains), Unicycle(q0, UNLIMITED), 0.0, 8.0, 0.001)
    lyap = _lyapunov(run, ref, gains)
    assert lyap[-1] < 1e-4 * lyap[0]
    assert np.diff(lyap).max() < 1e-4 * lyap[0]


def test_discrete_closed_loop_agrees_with_solve_ivp_of_the_continuous_closed_loop():
    ref = _s_curve()
    tracker = UnicycleTracker(2.0, 3.0)
    q0 = _start_pose(ref, 0.0) + np.array([0.1, -0.3, 0.2])

    def closed_loop(t, q):
        v, w = tracker.command(q, ref, min(t, 8.0))
        return [v * math.cos(q[2]), v * math.sin(q[2]), w]

    sol = solve_ivp(closed_loop, (0.0, 6.0), q0, rtol=1e-10, atol=1e-10, t_eval=[6.0])
    limits = UnicycleLimits(max_acceleration=None, max_angular_acceleration=None)
    run = track(ref, tracker, Unicycle(q0, limits), 0.0, 6.0, dt=0.0005)
    np.testing.assert_allclose(run.poses[-1], sol.y[:, -1], atol=2e-3)


def test_limits_are_respected():
    rng = np.random.default_rng(0)
    limits = UnicycleLimits(
        max_speed=1.5, max_turn_rate=2.0, max_acceleration=3.0, max_angular_acceleration=10.0
    )
    robot = Unicycle([0.0, 0.0, 0.0], limits)
    h = 0.05
    previous = (0.0, 0.0)
    for _ in range(200):
        v, w = robot.apply(rng.uniform(-5, 5), rng.uniform(-8, 8), h)
        assert abs(v) <= 1.5 and abs(w) <= 2.0
        assert abs(v - previous[0]) <= 3.0 * h + 1e-12
        assert abs(w - previous[1]) <= 10.0 * h + 1e-12
        previous = (v, w)
    tracker = UnicycleTracker(1.0, 0.5)
    ref = _s_curve()
    for _ in range(100):
        pose = rng.uniform([-5, -5, -4], [15, 5, 4])
        v, w = tracker.command(pose, ref, rng.uniform(0, 8))
        assert abs(v) <= 1.0 and abs(w) <= 0.5


def test_acceleration_limit_bounds_the_speed_ramp():
    robot = Unicycle([0.0, 0.0, 0.0], UnicycleLimits(max_acceleration=2.0))
    speeds = [robot.apply(10.0, 0.0, 0.1)[0] for _ in range(12)]
    np.testing.assert_allclose(speeds, np.minimum(0.2 * np.arange(1, 13), 2.0), atol=1e-12)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_speed": 0.0},
        {"max_turn_rate": -1.0},
        {"max_acceleration": math.nan},
        {"max_angular_acceleration": 0.0},
    ],
)
def test_bad_limits_raise(kwargs):
    with pytest.raises(ConfigurationError):
        UnicycleLimits(**kwargs)


def test_bad_inputs_raise():
    with pytest.raises(ConfigurationError):
        TrackerGains(k_x=-1.0)
    with pytest.raises(InvalidInputError):
        unicycle_step([0.0, 0.0, math.nan], 1.0, 0.0, 0.1)
    with pytest.raises(InvalidInputError):
        unicycle_step([0.0, 0.0, 0.0], 1.0, 0.0, -0.1)
    with pytest.raises(InvalidInputError):
        Unicycle([0.0, 0.0, 0.0]).apply(1.0, math.inf, 0.1)
    ref = _s_curve()
    with pytest.raises(InvalidInputError, match="outside"):
        UnicycleTracker().command([0.0, 0.0, 0.0], ref, 9.0)
    ref3 = PiecewiseBezier(np.array([[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]]), [0.0, 1.0])
    with pytest.raises(InvalidInputError, match="planar"):
        reference_states(ref3, [0.5])
    with pytest.raises(InvalidInputError):
        track(ref, UnicycleTracker(), Unicycle([0, 0, 0]), 2.0, 1.0)


@pytest.mark.parametrize("heading", [math.pi - 0.1, math.pi, -math.pi + 0.05, math.pi + 0.1])
def test_a_robot_facing_away_from_a_departing_reference_turns_round(heading):
    # r(t) = (3 t²/16, 0) leaves from rest along +x (1.5 m/s at the end); the robot faces
    # −x, on either side of the ±π discontinuity of the heading error
    ref = PiecewiseBezier(np.array([[[0.0, 0.0], [0.0, 0.0], [3.0, 0.0]]]), [0.0, 4.0])
    run = track(ref, UnicycleTracker(), Unicycle([0.0, 0.0, heading]), 0.0, 4.0, dt=0.01)
    assert abs(wrap_angle(run.poses[-1, 2])) < 0.05
    assert run.position_errors[-1] < 0.05
    assert run.commands[-1, 0] > 0  # driving forwards again


@pytest.mark.parametrize("degree", range(8))
def test_fast_derivatives_equal_the_hodographs(degree):
    rng = np.random.default_rng(degree)
    traj = PiecewiseBezier(rng.normal(size=(4, degree + 1, 2)), [0.0, 0.3, 1.0, 1.2, 2.0])
    t = np.concatenate([rng.uniform(0, 2, 50), traj.breakpoints])
    np.testing.assert_array_equal(_positions(traj, t), traj(t))  # the same formula
    pos, d1, d2 = _derivatives(traj, t)
    for got, want in ((pos, traj(t)), (d1, traj.derivative(1)(t)), (d2, traj.derivative(2)(t))):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
