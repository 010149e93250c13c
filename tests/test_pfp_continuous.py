"""Continuous-time field, rebound-aware prediction and the velocity-limited attraction."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from btd_qp import PiecewiseBezier
from btd_qp.exceptions import ConfigurationError, InvalidInputError
from btd_qp.pfp import (
    HorizonPredictor,
    PFPConfig,
    attractive_force,
    continuous_repulsion,
    firas_magnitude,
    fold_into_room,
    window_clearance,
)
from btd_qp.sim.loop import simulation_pfp_config
from btd_qp.sim.world import ObstacleField

from .conftest import continuous_pfp_config, count_calls

# ---------------------------------------------------------------------- window clearance


def _brute_windows(robot_fn, obs_fn, reach_fn, grid, samples=4001):
    """Smallest clearance over each node's window [τ_i − h/2, τ_i + h/2] ∩ horizon, densely."""
    h = grid[1] - grid[0]
    out = []
    for tau in grid:
        ts = np.linspace(max(grid[0], tau - h / 2), min(grid[-1], tau + h / 2), samples)
        d = robot_fn(ts)[None] - obs_fn(ts)
        out.append((np.hypot(d[..., 0], d[..., 1]) - reach_fn(ts)).min(axis=1))
    return np.array(out).T  # (n, N+1)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_window_clearance_equals_dense_evaluation_of_the_piecewise_linear_motion(seed):
    rng = np.random.default_rng(seed)
    grid = np.linspace(0.0, 4.0, 17)
    rp = np.cumsum(rng.normal(scale=0.4, size=(grid.size, 2)), axis=0)
    op = rng.normal(scale=1.5, size=(3, grid.size, 2)) + rp[None, :1]
    reach = np.full((3, grid.size), 0.7)  # constant reach: the piecewise-linear model is exact

    def lin(values):
        return lambda ts: np.stack([np.interp(ts, grid, values[..., i]) for i in range(2)], axis=-1)

    rho, rel = window_clearance(rp, op, reach)
    robot_fn = lin(rp)
    brute = _brute_windows(
        robot_fn,
        lambda ts: np.stack([lin(o)(ts) for o in op]),
        lambda ts: np.full((3, ts.size), 0.7),
        grid,
    )
    # dense sampling overestimates a minimum by at most the sampling error
    assert np.all(rho <= brute + 1e-12)
    np.testing.assert_allclose(rho, brute, atol=2e-3)
    np.testing.assert_allclose(np.hypot(rel[..., 0], rel[..., 1]) - 0.7, rho, atol=1e-12)


def test_window_clearance_of_a_curved_path_is_within_the_chord_bound():
    # robot on a Bézier curve, obstacle moving straight with a growing reach
    traj = PiecewiseBezier(
        np.array([[[0.0, 0.0], [2.0, 1.5], [4.0, -1.0], [6.0, 0.5]]]), np.array([0.0, 4.0])
    )
    grid = np.linspace(0.0, 4.0, 17)
    h = grid[1] - grid[0]
    p0, v = np.array([3.0, 3.0]), np.array([0.1, -0.8])

    def obs_fn(ts):
        return (p0 + ts[:, None] * v)[None]

    def reach_fn(ts):
        return (0.8 + 0.05 * ts)[None]

    rho, _ = window_clearance(traj(grid), obs_fn(grid), reach_fn(grid))
    brute = _brute_windows(traj, obs_fn, reach_fn, grid)
    acc = np.abs(traj.derivative(2).control_points).max() * np.sqrt(2)
    chord = acc * h * h / 8.0  # chord vs curve
    reach_step = 0.05 * h  # the interval's larger reach
    # optimistic by at most the chord error, conservative by at most chord + reach step
    assert np.all(rho <= brute + chord + 1e-9)
    assert np.all(rho >= brute - chord - reach_step - 1e-9)
    assert chord < 0.1


def test_continuous_field_sees_an_obstacle_crossing_between_two_nodes():
    # the robot moves along x; an obstacle crosses its path exactly between two nodes, where
    # the nodes themselves are far from it
    grid = np.array([0.0, 2.0, 4.0])
    rp = np.column_stack([grid, np.zeros(3)])
    op = np.array([[[1.0, -6.0], [1.0, 0.0], [1.0, 6.0]]]) + np.array([[[0.0, 0.0]]])
    op[0, :, 0] = [-1.0, 1.0, 3.0]  # moving with the robot's x, crossing y at t = 2 …
    op[0, :, 1] = [-8.0, 0.0, 8.0]
    op[0, 1] = [3.0, 0.0]  # … but at t = 2 it is 1 m ahead, so node 1 sees it only via windows
    reach = np.full((1, 3), 0.5)
    rho, _ = window_clearance(rp, op, reach)
    point_rho = np.hypot(*(rp - op[0]).T) - 0.5
    assert np.all(rho <= point_rho + 1e-12)
    F = continuous_repulsion(rp, op, reach, gain=0.5, influence_distance=2.0, max_force=3.0)
    expected = firas_magnitude(rho[0], 0.5, 2.0, 3.0)
    np.testing.assert_allclose(np.hypot(F[:, 0], F[:, 1]), expected, rtol=1e-12)


def test_continuous_repulsion_without_obstacles_and_bad_inputs():
    rp = np.zeros((4, 2))
    F = continuous_repulsion(
        rp, np.zeros((0, 4, 2)), np.zeros((0, 4)), gain=1, influence_distance=1, max_force=1
    )
    assert F.shape == (4, 2) and not F.any()
    with pytest.raises(InvalidInputError):
        window_clearance(np.zeros((1, 2)), np.zeros((1, 1, 2)), np.zeros((1, 1)))
    with pytest.raises(InvalidInputError):
        window_clearance(np.zeros((3, 2)), np.zeros((1, 4, 2)), np.zeros((1, 4)))


# ---------------------------------------------------------------------- rebounds


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_folded_prediction_equals_the_simulated_pool_table(seed):
    rng = np.random.default_rng(seed)
    n = 4
    radii = rng.uniform(0.3, 1.0, n)
    pos = rng.uniform(1.0, 19.0, (n, 2))
    pos = np.clip(pos, radii[:, None] + 0.01, 20.0 - radii[:, None] - 0.01)
    vel = rng.normal(scale=1.5, size=(n, 2))
    times = np.linspace(0.0, 14.0, 29)
    free = pos[:, None] + times[None, :, None] * vel[:, None]
    folded, flips = fold_into_room(free, radii, (0.0, 0.0, 20.0, 20.0))
    world = ObstacleField(pos, vel, radii, 20.0, 20.0)
    expected = [world.positions.copy()]
    for dt in np.diff(times):
        world.step(float(dt))
        expected.append(world.positions.copy())
    np.testing.assert_allclose(folded, np.stack(expected, axis=1), atol=1e-9)
    # the parity of the reflections is the sign of the simulated velocity
    np.testing.assert_array_equal(flips[:, -1] == 1.0, np.sign(world.velocities) != np.sign(vel))


def test_objects_outside_the_room_are_not_folded():
    free = np.array([[[-1000.0, 5.0], [-1000.0, 5.0]]])  # a wall given as a large disc
    folded, flips = fold_into_room(free, np.array([1000.0]), (0.0, 0.0, 20.0, 20.0))
    np.testing.assert_array_equal(folded, free)
    assert not flips.any()
    with pytest.raises(InvalidInputError):
        fold_into_room(free, np.array([1.0]), (0.0, 0.0, -1.0, 20.0))


def test_predictor_with_room_rebounds_and_keeps_the_uncertainty_radius():
    cfg = PFPConfig()
    X = np.array([[18.0, 10.0, 1.0, 0.3]])
    P = np.diag([0.01, 0.02, 0.003, 0.001])[None]
    free_pos, free_cov = HorizonPredictor(cfg).obstacles(X, P)
    pred = HorizonPredictor(cfg, room=(0.0, 0.0, 20.0, 20.0))
    pos, cov = pred.obstacles(X, P, radii=[0.5])
    assert pos[0, :, 0].max() <= 19.5 + 1e-12 and free_pos[0, :, 0].max() > 19.5
    np.testing.assert_allclose(pos[0, :, 1], free_pos[0, :, 1])  # y is not reflected
    np.testing.assert_allclose(np.linalg.eigvalsh(cov), np.linalg.eigvalsh(free_cov), atol=1e-12)
    with pytest.raises(InvalidInputError):
        pred.obstacles(X, P)  # radii needed with walls


@pytest.mark.parametrize("room", [None, (0.0, 0.0, 20.0, 20.0)])
@pytest.mark.parametrize("noise", [1e-3, np.diag([1e-3, 2e-3, 3e-3, 4e-3])])
def test_continuous_track_equals_the_discrete_prediction_at_the_instants(room, noise):
    cfg = PFPConfig(obstacle_process_noise=noise)
    pred = HorizonPredictor(cfg, room=room)
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.uniform(2, 18, (5, 2)), rng.normal(size=(5, 2))])
    A = rng.normal(size=(5, 4, 4)) * 0.05
    P = A @ np.swapaxes(A, 1, 2)
    radii = rng.uniform(0.3, 1.0, 5)
    pos_i, cov_i = pred._obstacles(X, P, radii)
    pos_t, cov_t = pred.track(X, P, radii, cfg.relative_times())
    np.testing.assert_allclose(pos_t, pos_i, atol=1e-12)
    np.testing.assert_allclose(cov_t, cov_i, rtol=1e-10, atol=1e-14)


# ---------------------------------------------------------------------- attraction


def test_velocity_limited_attraction_is_the_pd_force_below_the_limit():
    p, v, g = np.array([1.0, 2.0]), np.array([0.3, -0.1]), np.array([2.0, 2.5])
    pd = attractive_force(p, v, g, 0.5, 1.2)
    limited = attractive_force(p, v, g, 0.5, 1.2, max_speed=10.0)
    np.testing.assert_allclose(limited, pd, rtol=1e-14)
    with pytest.raises(InvalidInputError):
        attractive_force(p, v, g, 0.5, 0.0, max_speed=1.0)


def test_velocity_limited_prediction_cruises_at_the_limit():
    cfg = PFPConfig(
        period=0.5,
        horizon=30.0,
        attractive_gain=0.5,
        damping_gain=1.2,
        max_speed=1.5,
        max_attractive_force=1.8,
    )
    states, _, _ = HorizonPredictor(cfg).robot([0.0, 0.0, 0.0, 0.0], np.zeros((4, 4)), [100.0, 0])
    speed = np.hypot(states[:, 2], states[:, 3])
    np.testing.assert_allclose(speed[-10:], 1.5, rtol=1e-6)
    assert speed.max() <= 1.5 + 1e-9
    with pytest.raises(ConfigurationError, match="max_speed"):
        PFPConfig(max_speed=1.0, damping_gain=0.0)


def test_config_validates_the_continuous_options():
    cfg = PFPConfig(field_evaluation="continuous", period=2.0, field_step=0.5)
    assert cfg.field_substeps == 4
    np.testing.assert_allclose(cfg.field_times(), np.arange(29) * 0.5)
    assert PFPConfig(period=0.5).field_substeps == 2  # default step <= 0.25 s
    for bad in (
        {"field_evaluation": "dense"},
        {"start_state": "last"},
        {"field_step": 0.3},
        {"field_iterations": 0},
        {"smoothness_weight": -1.0},
        {"target_weight": 0.0},
    ):
        with pytest.raises(ConfigurationError):
            PFPConfig(**bad)


# ---------------------------------------------------------------------- the planner

from btd_qp.pfp import BTDPFPPlanner, ObjectEstimate  # noqa: E402
from btd_qp.pfp import planner as planner_module  # noqa: E402

CONT = continuous_pfp_config(attraction=False, field_step=0.25, field_iterations=3)
ROBOT = ObjectEstimate(x=[0.0, 0.0, 1.0, 0.0], P=np.diag([1e-3, 1e-3, 1e-4, 1e-4]), radius=0.3)
GOAL = np.array([14.0, 0.0])


def test_continuous_plan_keeps_the_start_state_and_follows_the_field():
    obstacle = ObjectEstimate(x=[7.0, 0.9, 0.0, 0.0], P=np.eye(4) * 1e-4, radius=0.4)
    plan = BTDPFPPlanner(CONT).plan(0.0, ROBOT, [obstacle], GOAL)
    traj = plan.trajectory
    np.testing.assert_allclose(traj(0.0), ROBOT.position, atol=1e-10)
    np.testing.assert_allclose(traj.derivative(1)(0.0), ROBOT.velocity, atol=1e-9)
    np.testing.assert_allclose(traj.derivative(2)(0.0), 0.0, atol=1e-8)  # no attraction
    np.testing.assert_allclose(traj.joint_jumps(1), 0.0, atol=1e-8)
    _, pts = traj.sample(4000)
    assert np.hypot(*(pts - obstacle.position).T).min() > 0.7 + 0.2  # pushed clear of it
    assert plan.targets.shape == plan.displacements.shape == (8, 2)


def test_c2_start_joins_consecutive_plans_in_velocity_and_acceleration():
    planner = BTDPFPPlanner(CONT)
    obstacle = ObjectEstimate(x=[5.0, 0.6, 0.0, 0.0], P=np.eye(4) * 1e-4, radius=0.4)
    x = ROBOT.x.copy()
    prev = None
    for k in range(12):
        t = 0.1 * k
        plan = planner.plan(t, ObjectEstimate(x, ROBOT.P, 0.3), [obstacle], GOAL)
        tr = plan.trajectory
        if prev is not None:
            for r in (1, 2):
                a, b = prev.derivative(r)(t), tr.derivative(r)(t)
                np.testing.assert_allclose(b, a, atol=1e-9 * max(1.0, np.abs(a).max()))
        prev = tr
        # the next estimate: the plan's state plus a small estimation error
        x = np.r_[tr(t + 0.1) + 0.01, tr.derivative(1)(t + 0.1) + 0.005]
    planner.reset()
    first = planner.plan(5.0, ROBOT, [obstacle], GOAL)
    np.testing.assert_allclose(first.trajectory.derivative(1)(5.0), ROBOT.velocity, atol=1e-9)


def test_continuous_mode_builds_the_operator_once(monkeypatch):
    count = count_calls(monkeypatch, planner_module, "DeformationOperator")
    planner = BTDPFPPlanner(CONT)
    for t in (0.0, 0.1, 0.2):
        planner.plan(t, ROBOT, [], GOAL)
    assert count["n"] == 1


def test_continuous_field_avoids_an_obstacle_the_points_miss():
    # paper spacing T = 2 s: an obstacle crosses the robot's line at t = 3 s, between two
    # predicted instants, and is more than ρ₀ away from the robot at every predicted instant
    base = {"attractive_gain": 0.0, "damping_gain": 0.0, "repulsive_gain": 0.5}
    crossing = ObjectEstimate(x=[3.0, -9.0, 0.0, 3.0], P=np.eye(4) * 1e-6, radius=0.4)
    points = BTDPFPPlanner(PFPConfig(**base, max_repulsive_force=3.0)).plan(
        0.0, ROBOT, [crossing], GOAL
    )
    assert not np.abs(points.repulsive_forces).any()  # blind between the instants
    cont = BTDPFPPlanner(CONT).plan(0.0, ROBOT, [crossing], GOAL)
    ts = np.linspace(0.0, 14.0, 5601)
    obs = crossing.position + ts[:, None] * crossing.velocity
    gap_points = np.hypot(*(points.trajectory(ts) - obs).T).min() - 0.7
    gap_cont = np.hypot(*(cont.trajectory(ts) - obs).T).min() - 0.7
    assert gap_points < 0.0 < gap_cont


def test_limits_in_the_loop_compile_once_and_hold_along_the_plan():
    from btd_qp.constraints import AccelerationBound, CurvatureBound, VelocityBound
    from btd_qp.constraints.curvature import curvature_samples

    cfg = continuous_pfp_config()
    limits = [CurvatureBound(0.5), AccelerationBound(2.0), VelocityBound(2.0)]
    planner = BTDPFPPlanner(cfg, constraints=limits, method="direct:clarabel")
    obstacle = ObjectEstimate(x=[8.0, 1.2, 0.0, -0.2], P=np.eye(4) * 1e-4, radius=0.5)
    x = np.array([0.0, 0.0, 1.5, 0.0])
    prev = None
    for k in range(6):
        t = 0.1 * k
        plan = planner.plan(t, ObjectEstimate(x, ROBOT.P, 0.3), [obstacle], [100.0, 0.0])
        tr = plan.trajectory
        if prev is not None:  # the C² start holds on the constrained path too
            for r in (1, 2):
                np.testing.assert_allclose(tr.derivative(r)(t), prev.derivative(r)(t), atol=1e-7)
        prev = tr
        x = np.r_[tr(t + 0.1), tr.derivative(1)(t + 0.1)]
        # the bounds hold on the whole plan (dense sampling), up to the solver tolerance
        _, v = tr.derivative(1).sample(2001)
        _, a = tr.derivative(2).sample(2001)
        assert np.hypot(*v.T).max() <= 2.0 * (1 + 1e-6)
        assert np.hypot(*a.T).max() <= 2.0 * (1 + 1e-6)
        assert curvature_samples(tr).max() <= 0.5 * (1 + 1e-5)
    assert planner.compiled.compilations == 1  # compiled once, re-solved every cycle
    assert planner.fallbacks == 0


def test_continuous_cycle_uses_the_operator_maps_exactly():
    # the planner applies G_v and G_s itself; the operator's own apply() must agree
    planner = BTDPFPPlanner(CONT)
    rng = np.random.default_rng(5)
    op = planner.operator
    v = rng.normal(size=(op.m, 2))
    s = rng.normal(size=(3, 2))
    direct = (planner._g_v @ v + planner._g_s @ s).reshape(op.k, op.degree + 1, 2)
    np.testing.assert_allclose(direct, op.apply(v, start_change=s), rtol=1e-12, atol=1e-12)


# ------------------------------------- rebounds of noisy estimates and the uncertainty cap


def _simulated(positions, velocities, radii, times):
    world = ObstacleField(positions, velocities, radii, 20.0, 20.0)
    out = [world.positions.copy()]
    for dt in np.diff(times):
        world.step(float(dt))
        out.append(world.positions.copy())
    return np.stack(out, axis=1)


def test_an_estimate_just_past_the_contact_line_is_predicted_as_a_rebound():
    # a noisy estimate 8 cm past the right wall's contact line x_max − r, still moving out:
    # the disc has in fact rebounded, i.e. it is the mirrored disc moving back
    r = np.array([0.67])
    p, v = np.array([20.0 - 0.67 + 0.08, 3.0]), np.array([0.8, 0.25])
    times = np.linspace(0.0, 8.0, 33)
    free = p + times[:, None] * v
    folded, flips = fold_into_room(free[None], r, (0.0, 0.0, 20.0, 20.0))
    mirrored = _simulated(
        np.array([[2.0 * (20.0 - 0.67) - p[0], p[1]]]), np.array([[-v[0], v[1]]]), r, times
    )
    np.testing.assert_allclose(folded, mirrored, atol=1e-9)
    assert folded[0, :, 0].max() <= 20.0 - 0.67 + 1e-12
    assert flips[0, 0, 0] == 1.0 and flips[0, 0, 1] == 0.0


def test_btd_pfp_avoids_an_obstacle_rebounding_at_the_goal():
    # the goal lies in the path of an obstacle that is rebounding off the wall behind it;
    # its estimate is just past the contact line (measurement noise). Predicted straight on
    # through the wall (as before), it would be ignored and the plan would wait at the goal
    # until the obstacle hits it (≈ 2.4 s); predicted as a rebound, the plan gets out of the
    # way of the true motion.
    cfg = simulation_pfp_config(0.4)
    planner = BTDPFPPlanner(cfg, room=(0.0, 0.0, 20.0, 20.0))
    goal = np.array([16.0, 3.0])
    robot = ObjectEstimate(x=[16.0, 3.0, 0.0, 0.0], P=np.eye(4) * 1e-4, radius=0.4)
    x_obs = np.array([20.0 - 0.67 + 0.08, 3.0, 0.9, 0.0])
    obstacle = ObjectEstimate(x=x_obs, P=np.eye(4) * 1e-3, radius=0.67)
    plan = planner.plan(0.0, robot, [obstacle], goal)
    ts = np.linspace(0.0, 5.0, 2001)
    true_obs = _simulated(
        np.array([[2.0 * (20.0 - 0.67) - x_obs[0], 3.0]]), np.array([[-0.9, 0.0]]), [0.67], ts
    )[0]
    gap = np.hypot(*(plan.trajectory(ts) - true_obs).T) - 0.4 - 0.67
    assert gap.min() > 0.3
    # staying at the goal would collide
    assert (np.hypot(*(goal - true_obs).T) - 1.07).min() < 0.0


def test_uncertainty_cap_bounds_the_grown_radii():
    # two estimates whose k-σ radii exceed the cap everywhere (a manoeuvre has just inflated
    # the velocity variance) give the same plan with the cap, different plans without it
    obstacle_pos = [6.0, 1.5, -0.3, 0.0]
    small = ObjectEstimate(x=obstacle_pos, P=np.diag([0.09, 0.09, 1.0, 1.0]), radius=0.5)
    large = ObjectEstimate(x=obstacle_pos, P=np.diag([1.0, 1.0, 1.0, 1.0]), radius=0.5)
    capped = dataclasses.replace(CONT, field_uncertainty_cap=0.5)
    a = BTDPFPPlanner(capped).plan(0.0, ROBOT, [small], GOAL)
    b = BTDPFPPlanner(capped).plan(0.0, ROBOT, [large], GOAL)
    np.testing.assert_allclose(a.trajectory.control_points, b.trajectory.control_points, atol=1e-12)
    c = BTDPFPPlanner(CONT).plan(0.0, ROBOT, [small], GOAL)
    d = BTDPFPPlanner(CONT).plan(0.0, ROBOT, [large], GOAL)
    assert np.abs(c.trajectory.control_points - d.trajectory.control_points).max() > 0.1
    # the capped plan still keeps the obstacle's own disc clear (its estimate's path)
    ts = np.linspace(0.0, 8.0, 3201)
    obs_path = np.array(obstacle_pos[:2]) + ts[:, None] * np.array(obstacle_pos[2:])
    assert (np.hypot(*(a.trajectory(ts) - obs_path).T) - 0.8).min() > 0.0
    with pytest.raises(ConfigurationError, match="field_uncertainty_cap"):
        PFPConfig(field_uncertainty_cap=-1.0)
