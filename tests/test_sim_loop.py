"""The control loop: collisions, clearance, goals, determinism, the default scenario."""

from __future__ import annotations

import math

import numpy as np
import pytest

from btd_qp import PiecewiseBezier
from btd_qp.exceptions import ConfigurationError
from btd_qp.pfp import ObjectEstimate, PFPConfig
from btd_qp.sim.baselines import KhatibPlanner
from btd_qp.sim.loop import (
    SimulationConfig,
    _period_contacts,
    _plan_cycle,
    _trusted_estimate,
    _wall_states,
    make_planner,
    simulate,
    simulation_pfp_config,
    wall_estimates,
)
from btd_qp.sim.robot import PeriodMotion, UnicycleLimits, UnicycleModel
from btd_qp.sim.world import ObstacleField, Scenario, default_scenario


class _Plan:
    def __init__(self, trajectory, m=2, n=0):
        self.trajectory = trajectory
        self.predicted_times = np.zeros(m)
        self.predicted_robot = np.zeros((m, 2))
        self.predicted_robot_cov = np.zeros((m, 2, 2))
        self.targets = np.zeros((m, 2))
        self.predicted_obstacles = np.zeros((n, m, 2))
        self.predicted_obstacle_cov = np.zeros((n, m, 2, 2))
        self.repulsive_forces = np.zeros((m, 2))


class ConstantVelocityPlanner:
    """Test double: a straight line at a fixed velocity, whatever the world does."""

    name = "constant"

    def __init__(self, velocity):
        self.velocity = np.asarray(velocity, dtype=float)

    def plan(self, t_now, robot, obstacles, goal):
        p0 = np.asarray(robot.x[:2])
        line = PiecewiseBezier([[p0, p0 + 10.0 * self.velocity]], [t_now, t_now + 10.0])
        return _Plan(line, n=len(obstacles))


class TowardsGoalPlanner(ConstantVelocityPlanner):
    """Test double: 1 m/s straight at the goal it is given."""

    def plan(self, t_now, robot, obstacles, goal):
        d = np.asarray(goal) - robot.x[:2]
        self.velocity = d / max(np.hypot(*d), 1e-9)
        return super().plan(t_now, robot, obstacles, goal)


def _room(obstacles=(), velocities=None, radii=None, start=(2.0, 5.0), goals=((18.0, 5.0),)):
    n = len(obstacles)
    return Scenario(
        robot_start=start,
        goals=goals,
        obstacle_positions=np.reshape(obstacles, (n, 2)),
        obstacle_velocities=np.zeros((n, 2)) if velocities is None else velocities,
        obstacle_radii=np.full(n, 1.0) if radii is None else radii,
        robot_radius=0.5,
        width=20.0,
        height=20.0,
    )


NO_WALLS = SimulationConfig(wall_radius=None, time_limit=20.0)


def test_head_on_collision_with_a_static_obstacle_at_the_analytic_time():
    # Robot (r = 0.5) at x = 2 moving +x at 1 m/s, disc (r = 1) at x = 10: contact at x = 8.5.
    run = simulate(_room([[10.0, 5.0]]), ConstantVelocityPlanner([1.0, 0.0]), config=NO_WALLS)
    assert run.collided and run.collision_with == "obstacle 0" and run.end_reason == "collision"
    assert run.collision_time == pytest.approx(6.5, abs=1e-9)
    assert run.min_clearance < 0
    assert run.metrics().success is False


def test_wall_collision():
    run = simulate(_room(start=(5.0, 5.0)), ConstantVelocityPlanner([-1.0, 0.0]), config=NO_WALLS)
    assert run.collided and run.collision_with == "wall"
    assert 4.5 - 1e-9 <= run.collision_time <= 4.6 + 1e-9  # contact at x = 0.5, t = 4.5 s


def test_clearance_is_continuous_in_time_between_control_instants():
    # Robot (r = 0.5) at rest at (10, 10); a disc of radius 0.5 passes at 1 m/s along
    # y = 11.5, closest at t = 5 s (centre distance 1.5 m, gap 0.5 m), which is not a
    # multiple of dt = 0.3 s.
    scenario = _room([[5.0, 11.5]], velocities=[[1.0, 0.0]], radii=[0.5], start=(10.0, 10.0))
    cfg = SimulationConfig(control_period=0.3, time_limit=9.0, wall_radius=None)
    run = simulate(scenario, ConstantVelocityPlanner([0.0, 0.0]), config=cfg)
    assert not run.collided
    np.testing.assert_allclose(run.robot_path, np.tile([10.0, 10.0], (len(run.times), 1)))
    assert run.min_clearance == pytest.approx(0.5, abs=1e-9)
    assert run.gaps.min() > 0.5 + 1e-3  # the samples alone would overestimate it


def test_goals_are_visited_in_order():
    scenario = _room(start=(2.0, 2.0), goals=((10.0, 2.0), (10.0, 10.0)))
    run = simulate(scenario, TowardsGoalPlanner([0, 0]), config=NO_WALLS)
    assert run.end_reason == "goals" and run.goals_reached == 2
    # 8 m at 1 m/s, reached within 0.5 m: about 7.5 s, then 8 m more.
    assert run.goal_times[0] == pytest.approx(7.5, abs=0.25)
    assert run.goal_times[1] == pytest.approx(15.0, abs=0.5)
    assert np.hypot(*(run.robot_path[-1] - [10.0, 10.0])) <= 0.5


def test_speed_limit_is_enforced():
    cfg = SimulationConfig(max_speed=0.7, time_limit=3.0, wall_radius=None)
    run = simulate(_room(), ConstantVelocityPlanner([3.0, 0.0]), config=cfg)
    speeds = np.hypot(*np.diff(run.robot_path, axis=0).T) / cfg.control_period
    assert speeds.max() == pytest.approx(0.7)


def test_same_seed_same_run_and_other_seed_other_run():
    s = default_scenario()
    cfg = SimulationConfig(time_limit=8.0)
    a = simulate(s, make_planner("btd-pfp"), config=cfg, seed=3)
    b = simulate(s, make_planner("btd-pfp"), config=cfg, seed=3)
    c = simulate(s, make_planner("btd-pfp"), config=cfg, seed=4)
    np.testing.assert_array_equal(a.robot_path, b.robot_path)
    np.testing.assert_array_equal(a.obstacle_paths, b.obstacle_paths)
    assert a.metrics().deterministic_dict() == b.metrics().deterministic_dict()
    assert not np.array_equal(a.robot_path, c.robot_path)
    np.testing.assert_array_equal(a.obstacle_paths, c.obstacle_paths)  # the world is the same


def test_default_scenario_btd_pfp_reaches_both_goals_in_about_25_s():
    run = simulate(default_scenario(), make_planner("btd-pfp"), seed=0)
    m = run.metrics()
    assert m.success and not m.collided and m.goals_reached == 2
    assert 18.0 <= run.goal_times[-1] <= 32.0  # the paper's run lasts 25 s
    assert m.min_clearance > 0.3 and m.min_wall_clearance > 0
    assert len(run.plans) == m.n_cycles == len(run.times) - 1


def test_recorded_run_shapes():
    run = simulate(default_scenario(), make_planner("pfp"), config=SimulationConfig(time_limit=2.0))
    k, n = len(run.times), run.scenario.n_obstacles
    assert run.robot_path.shape == (k, 2) and run.obstacle_paths.shape == (k, n, 2)
    assert run.robot_estimates.shape == (k, 4) and run.obstacle_covariances.shape == (k, n, 4, 4)
    m = simulation_pfp_config().num_points
    assert run.plans[0].predicted_obstacles.shape == (n, m, 2)  # the wall discs are not kept


def test_a_record_is_a_copy_of_its_plans_prediction():
    inner = make_planner("pfp")
    plans = []

    class Keeping:
        name = inner.name

        def plan(self, *args):
            plans.append(inner.plan(*args))
            return plans[-1]

    run = simulate(default_scenario(), Keeping(), config=SimulationConfig(time_limit=2.0))
    n = run.scenario.n_obstacles
    assert len(run.plans) == len(plans) and plans[0].predicted_obstacles.shape[0] > n  # walls
    for plan, rec in zip(plans, run.plans, strict=True):
        for name in ("predicted_times", "predicted_robot", "predicted_robot_cov", "targets"):
            np.testing.assert_array_equal(getattr(rec, name), getattr(plan, name))
            assert not np.shares_memory(getattr(rec, name), getattr(plan, name))
        np.testing.assert_array_equal(rec.repulsive_forces, plan.repulsive_forces)
        np.testing.assert_array_equal(rec.predicted_obstacles, plan.predicted_obstacles[:n])
        np.testing.assert_array_equal(rec.predicted_obstacle_cov, plan.predicted_obstacle_cov[:n])
        assert rec.deformation == plan.deformation and rec.time == plan.t_now


def test_unrecorded_run_keeps_only_what_metrics_need():
    run = simulate(
        default_scenario(),
        make_planner("khatib"),
        config=SimulationConfig(time_limit=2.0),
        record=False,
    )
    assert run.plans == [] and run.robot_estimates.shape == (0, 4)
    assert math.isfinite(run.metrics().min_clearance)


def test_wall_discs_touch_the_walls_at_the_nearest_points():
    walls = wall_estimates(np.array([3.0, 4.0]), 20.0, 10.0, 100.0)
    gaps = [np.hypot(*(w.x[:2] - [3.0, 4.0])) - w.radius for w in walls]
    np.testing.assert_allclose(gaps, [3.0, 17.0, 4.0, 6.0])
    assert all(np.all(w.x[2:] == 0) and np.all(w.P == 0) for w in walls)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"control_period": 0.0},
        {"time_limit": 0.05},
        {"max_speed": -1.0},
        {"goal_tolerance": 0.0},
        {"wall_radius": 0.0},
    ],
)
def test_bad_simulation_configs(kwargs):
    with pytest.raises(ConfigurationError):
        SimulationConfig(**kwargs)


def test_unknown_planner():
    with pytest.raises(ConfigurationError, match="unknown planner"):
        make_planner("dwa")


# ----------------------------------------------------------------- Khatib baseline


def _estimate(x, radius=0.4):
    from btd_qp.pfp import ObjectEstimate

    return ObjectEstimate(np.asarray(x, float), np.eye(4) * 1e-4, radius)


def test_khatib_first_step_is_the_reactive_command_of_the_attractive_field():
    cfg = PFPConfig(attractive_gain=0.5, damping_gain=1.2, max_attractive_force=1.8)
    planner = KhatibPlanner(cfg, step=0.1)
    x = np.array([2.0, 3.0, 0.4, -0.2])
    goal = np.array([12.0, 8.0])
    plan = planner.plan(5.0, _estimate(x), [], goal)
    force = -0.5 * (x[:2] - goal) - 1.2 * x[2:]
    force *= min(1.0, 1.8 / np.hypot(*force))  # saturated, direction kept
    expected = x[:2] + 0.1 * x[2:] + 0.5 * force * 0.1**2
    np.testing.assert_allclose(plan.trajectory(5.1), expected, atol=1e-12)
    np.testing.assert_allclose(plan.trajectory(5.0), x[:2], atol=1e-12)
    assert plan.trajectory.degree == 1 and plan.trajectory.tf == pytest.approx(5.0 + cfg.horizon)
    m = cfg.num_points
    assert plan.predicted_robot.shape == (m, 2) and plan.predicted_obstacles.shape == (0, m, 2)
    assert planner.name == "khatib"


def test_khatib_pushes_away_from_an_obstacle_ahead():
    cfg = PFPConfig(max_attractive_force=1.0)
    planner = KhatibPlanner(cfg)
    x = np.array([5.0, 5.0, 0.0, 0.0])
    goal = np.array([15.0, 5.0])
    free = planner.plan(0.0, _estimate(x), [], goal).trajectory(0.1)
    near = planner.plan(0.0, _estimate(x), [_estimate([6.8, 5.0, 0, 0], 1.0)], goal)
    assert near.trajectory(0.1)[0] < free[0]  # repelled backwards (FIRAS along the centres)
    assert near.repulsive_forces[0, 0] < 0
    np.testing.assert_allclose(
        near.predicted_obstacles[0], np.tile([6.8, 5.0], (cfg.num_points, 1))
    )


def test_khatib_rejects_bad_settings():
    with pytest.raises(ConfigurationError):
        KhatibPlanner(PFPConfig(), step=0.0)
    with pytest.raises(ConfigurationError):
        KhatibPlanner(PFPConfig(), step=100.0)


# --------------------------------------------------------------------------- the robots

FREE_UNICYCLE = UnicycleModel(
    limits=UnicycleLimits(max_acceleration=None, max_angular_acceleration=None)
)


class AlternatingAccelerationPlanner:
    """Test double: quadratic plans with start velocity ``u`` and acceleration ±``a``."""

    name = "alternating"

    def __init__(self, u=(1.0, 0.0), a=(1.0, 0.0), horizon=4.0):
        self.u, self.a, self.h = np.asarray(u), np.asarray(a), horizon
        self.k = 0

    def plan(self, t_now, robot, obstacles, goal):
        a = self.a if self.k % 2 == 0 else -self.a
        self.k += 1
        p0, h = np.asarray(robot.x[:2]), self.h
        cp = [[p0, p0 + self.u * h / 2, p0 + self.u * h + 0.5 * a * h * h]]
        return _Plan(PiecewiseBezier(cp, [t_now, t_now + h]), n=len(obstacles))


def test_unicycle_head_on_collision_at_the_analytic_time():
    # facing the goal (+x), no acceleration limit: the same straight motion as the particle
    scenario = _room([[10.0, 5.0]])
    run = simulate(
        scenario, ConstantVelocityPlanner([1.0, 0.0]), config=NO_WALLS, robot=FREE_UNICYCLE
    )
    assert run.robot == "unicycle" and run.collision_with == "obstacle 0"
    assert run.collision_time == pytest.approx(6.5, abs=1e-9)
    np.testing.assert_allclose(run.robot_headings, 0.0, atol=1e-12)
    assert run.tracking_errors.max() < 1e-12


def test_collisions_are_judged_on_the_robot_that_was_driven():
    # 5 cm below the top wall, a plan along the wall: the particle slides along it; a unicycle
    # facing the wall must turn first and its arc touches the wall
    scenario = _room(start=(2.0, 19.45), goals=((18.0, 19.0),))
    omni = simulate(scenario, ConstantVelocityPlanner([1.0, 0.0]), config=NO_WALLS)
    facing_up = UnicycleModel(initial_heading=math.pi / 2)
    uni = simulate(scenario, ConstantVelocityPlanner([1.0, 0.0]), config=NO_WALLS, robot=facing_up)
    assert not omni.collided and omni.min_wall_clearance == pytest.approx(0.05)
    assert uni.collided and uni.collision_with == "wall"
    assert uni.robot_path[-1, 1] > 19.5 and uni.min_wall_clearance < 0
    assert uni.tracking_errors.max() > 0.01


def test_omni_tracking_error_is_the_part_of_the_displacement_the_speed_limit_cut():
    cfg = SimulationConfig(max_speed=0.7, time_limit=3.0, wall_radius=None)
    clipped = simulate(_room(), ConstantVelocityPlanner([3.0, 0.0]), config=cfg)
    np.testing.assert_allclose(clipped.tracking_errors, (3.0 - 0.7) * 0.1, rtol=1e-12)
    free = simulate(_room(), ConstantVelocityPlanner([0.5, 0.0]), config=cfg)
    assert free.tracking_errors.max() < 1e-13
    m = clipped.metrics()
    assert m.tracking_error_rms == pytest.approx(0.23) and m.tracking_error_max == pytest.approx(
        0.23
    )


def test_velocity_and_acceleration_jumps_between_cycles_are_the_analytic_ones():
    # plan k: velocity u at its start, acceleration ±a; at each switch the velocity drops
    # by |a| dt and the acceleration flips: jumps |a| dt = 0.15 m/s and 2 |a| = 3 m/s²
    cfg = SimulationConfig(time_limit=2.0, wall_radius=None)
    planner = AlternatingAccelerationPlanner(u=(0.6, 0.8), a=(0.0, 1.5))
    run = simulate(_room(goals=((18.0, 18.0),)), planner, config=cfg)
    m = run.metrics()
    assert m.max_velocity_jump == pytest.approx(0.15, rel=1e-12)
    assert m.max_acceleration_jump == pytest.approx(3.0, rel=1e-12)
    assert m.peak_acceleration == pytest.approx(1.5, rel=1e-12)
    np.testing.assert_allclose(run.plan_switch_states[:, 0], np.tile([0.6, 0.8], (20, 1)))


def test_continuous_plans_have_no_jumps():
    # one straight line at constant speed, replanned every period: nothing jumps
    run = simulate(
        _room(), ConstantVelocityPlanner([1.0, 0.0]), config=NO_WALLS.replace(time_limit=2.0)
    )
    m = run.metrics()
    assert m.max_velocity_jump < 1e-12 and m.max_acceleration_jump < 1e-12
    assert m.peak_lateral_acceleration < 1e-9


def test_period_contacts_against_dense_sampling():
    # random piecewise-linear robot motions against obstacles that reflect off the walls
    rng = np.random.default_rng(5)
    dt = 0.5
    for _ in range(40):
        field = ObstacleField(
            rng.uniform(1.5, 4.5, size=(3, 2)),
            rng.normal(size=(3, 2)) * 4,
            [1.0, 0.8, 1.2],
            width=6.0,
            height=6.0,
        )
        start_positions = field.positions.copy()
        pieces = field.step(dt)
        tau = np.sort(np.concatenate([[0.0, dt], rng.uniform(0, dt, 3)]))
        pos = rng.uniform(0.5, 5.5, size=(5, 2))
        reach = field.radii + 0.4
        motion = PeriodMotion(tau, pos, np.zeros(2), 0.0)
        gap, hit = _period_contacts(motion, pieces, reach)
        v0 = pieces_velocities(pieces)
        assert _period_contacts(motion, pieces, reach, start_positions, v0) == (gap, hit)
        # dense: obstacles by re-stepping a copy in small steps, the robot interpolated
        s = np.linspace(0.0, dt, 4001)
        copy = ObstacleField(start_positions, pieces_velocities(pieces), field.radii, 6.0, 6.0)
        obs = [copy.positions.copy()]
        for _ in s[1:]:
            copy.step(s[1] - s[0])
            obs.append(copy.positions.copy())
        obs = np.array(obs)
        robot = np.column_stack([np.interp(s, tau, pos[:, 0]), np.interp(s, tau, pos[:, 1])])
        d = np.hypot(*(robot[:, None, :] - obs).transpose(2, 0, 1)) - reach
        assert gap <= d.min() + 1e-9
        assert gap == pytest.approx(d.min(), abs=5e-3)
        touching = np.argwhere(d <= 0)
        if touching.size:
            assert hit is not None
            assert hit[0] <= s[touching[0, 0]] + 1e-9
            assert hit[0] == pytest.approx(s[touching[0, 0]], abs=2 * (s[1] - s[0]))
            assert hit[1] == touching[0, 1] or d[touching[0, 0], hit[1]] <= 1e-3
        else:
            assert hit is None or d.min() < 1e-3


def pieces_velocities(pieces):
    """Each obstacle's velocity at the start of the period (its first piece)."""
    return np.array([p[0][2] for p in pieces])


def test_unknown_robot():
    with pytest.raises(ConfigurationError, match="unknown robot"):
        simulate(_room(), ConstantVelocityPlanner([1.0, 0.0]), robot="tank")


def test_default_scenario_unicycle_btd_pfp_reaches_both_goals_tracking_closely():
    run = simulate(default_scenario(), make_planner("btd-pfp"), seed=0, robot="unicycle")
    m = run.metrics()
    assert m.success and m.robot == "unicycle"
    assert m.tracking_error_rms < 0.05
    assert np.isfinite(run.robot_headings).all()


def test_trusted_estimates_and_the_stacked_planner_call_equal_the_validated_path():
    rng = np.random.default_rng(4)
    rx = np.array([3.0, 3.0, 0.5, 0.2])
    rP = np.diag([0.01, 0.01, 0.001, 0.001])
    xs = np.column_stack([rng.uniform(4, 16, (5, 2)), rng.normal(size=(5, 2))])
    Ps = np.stack([np.diag(rng.uniform(0.001, 0.05, 4)) for _ in range(5)])
    radii = rng.uniform(0.5, 1.0, 5)
    walls = wall_estimates(rx[:2], 20.0, 20.0, 1000.0)
    obstacles = [ObjectEstimate(xs[i], Ps[i], radii[i]) for i in range(5)] + walls
    states = np.vstack([xs, _wall_states(rx[:2], 20.0, 20.0, 1000.0)])
    covs = np.concatenate([Ps, np.zeros((4, 4, 4))])
    all_radii = np.append(radii, [1000.0] * 4)
    for est, (x, P, r) in zip(obstacles, zip(states, covs, all_radii, strict=True), strict=True):
        fast = _trusted_estimate(x, P, r)
        np.testing.assert_array_equal(fast.x, est.x)
        np.testing.assert_array_equal(fast.P, est.P)
        assert fast.radius == est.radius and not fast.x.flags.writeable
    goal = np.array([17.0, 7.0])
    for name in ("btd-pfp", "pfp", "khatib"):
        a = make_planner(name).plan(2.0, ObjectEstimate(rx, rP, 0.4), obstacles, goal)
        b = _plan_cycle(make_planner(name), 2.0, (rx, rP, 0.4), states, covs, all_radii, goal)
        np.testing.assert_allclose(
            b.trajectory.control_points, a.trajectory.control_points, rtol=1e-12, atol=1e-12
        )
        np.testing.assert_allclose(b.targets, a.targets, rtol=1e-12, atol=1e-12)


def test_khatib_lean_force_equals_the_validated_force():
    planner = KhatibPlanner(simulation_pfp_config())
    rng = np.random.default_rng(9)
    goal = np.array([17.0, 7.0])
    for _ in range(50):
        p, v = rng.uniform(0, 20, 2), rng.normal(size=2)
        obs = rng.uniform(0, 20, (rng.integers(0, 6), 2))
        reach = rng.uniform(0.5, 2.0, obs.shape[0])
        for a, b in zip(
            planner._force(p, v, goal, obs, reach),
            planner.force(p, v, goal, obs, reach),
            strict=True,
        ):
            np.testing.assert_array_equal(a, b)
