"""The simulation's fast paths equal the straightforward ones.

* the compiled stacked Kalman step (``BTD_QP_ACCELERATOR=numba``) equals the numpy stacked
  step and the per-object :class:`~btd_qp.pfp.MultiRateKalmanFilter` to 1e-12 relative,
  manoeuvre detections included;
* a Monte Carlo worker reuses its planners across tasks: the runs equal those of fresh
  planners exactly.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from btd_qp import _accel
from btd_qp.exceptions import InvalidInputError
from btd_qp.sim import montecarlo
from btd_qp.sim.montecarlo import MonteCarloConfig, make_tasks, run_task
from btd_qp.sim.sensing import Measurements, SensorConfig, SensorSuite, StateEstimator
from btd_qp.sim.world import ObstacleField

numba_only = pytest.mark.skipif(not _accel.installed(), reason="numba (btd-qp[fast]) missing")


def _run_filters(monkeypatch, mode: str, vectorized: bool, steps: int = 120):
    """Estimates of a filter bank fed by a bouncing obstacle field (rebounds: manoeuvres)."""
    monkeypatch.setenv(_accel.ENV, mode)
    cfg = SensorConfig(dropout=0.3, obstacle_every=2)
    rng = np.random.default_rng(7)
    field = ObstacleField(
        rng.uniform(2.0, 6.0, (6, 2)), rng.normal(0.0, 1.5, (6, 2)), rng.uniform(0.3, 0.6, 6),
        width=8.0, height=8.0,
    )  # fmt: skip
    sensors = SensorSuite(cfg, field.n, rng)
    robot = np.array([1.0, 1.0])
    first = sensors.measure(0, robot, field.positions)
    est = StateEstimator(
        0.1, cfg, robot, first, sensors.velocity_prior(field.velocities), vectorized=vectorized
    )
    states, covs = [], []
    for k in range(1, steps):
        field.step(0.1)
        robot = robot + np.array([0.05, 0.02])
        est.step(
            np.array([0.3, -0.1]) if k % 3 else None, sensors.measure(k, robot, field.positions)
        )
        states.append(np.vstack([est.robot_state()[0], est.obstacle_states()[0]]))
        covs.append(np.concatenate([est.robot_state()[1][None], est.obstacle_states()[1]]))
    return np.array(states), np.array(covs), est.maneuvers


@numba_only
def test_compiled_kalman_step_equals_the_numpy_steps(monkeypatch) -> None:
    from btd_qp.pfp import _fast

    _fast.cycle_kernels("numba")
    x_fast, p_fast, m_fast = _run_filters(monkeypatch, "numba", True)
    x_stacked, p_stacked, m_stacked = _run_filters(monkeypatch, "numpy", True)
    x_each, p_each, m_each = _run_filters(monkeypatch, "numpy", False)
    assert m_fast == m_stacked == m_each > 0  # rebounds were detected
    for fast, refs in ((x_fast, (x_stacked, x_each)), (p_fast, (p_stacked, p_each))):
        for ref in refs:
            # per object and period, relative to that object's largest entry
            axes = tuple(range(2, ref.ndim))
            scale = np.abs(ref).max(axis=axes)
            assert (np.abs(fast - ref).max(axis=axes) <= 1e-12 * scale).all()


@numba_only
def test_compiled_kalman_step_checks_its_input(monkeypatch) -> None:
    monkeypatch.setenv(_accel.ENV, "numba")
    cfg = SensorConfig()
    sensors = SensorSuite(cfg, 1, np.random.default_rng(0))
    first = sensors.measure(0, np.zeros(2), np.ones((1, 2)))
    est = StateEstimator(0.1, cfg, np.zeros(2), first, vectorized=True)
    assert est._kernels is not None
    with pytest.raises(InvalidInputError, match="robot_input"):
        est.step(np.array([np.nan, 0.0]), sensors.measure(1, np.zeros(2), np.ones((1, 2))))
    # a position of the wrong shape is refused as on the numpy path (not a reshape error)
    with pytest.raises(InvalidInputError, match="shape"):
        est.step(None, Measurements(robot=np.zeros(3), obstacles=(None,)))


def test_reused_planners_give_the_runs_of_fresh_ones(monkeypatch) -> None:
    tasks = make_tasks(MonteCarloConfig(runs=2, planners=("btd-pfp", "pfp", "khatib")))
    tasks = [dataclasses.replace(t, simulation=t.simulation.replace(time_limit=6.0)) for t in tasks]
    montecarlo._PLANNERS.clear()
    reused = [run_task(t).deterministic_dict() for t in tasks]  # run 1 reuses run 0's planners
    assert len(montecarlo._PLANNERS) == 3
    fresh = []
    for t in tasks:
        montecarlo._PLANNERS.clear()
        fresh.append(run_task(t).deterministic_dict())
    assert reused == fresh


@numba_only
def test_compiled_khatib_rollout_equals_the_numpy_rollout(monkeypatch) -> None:
    from btd_qp.pfp import ObjectEstimate
    from btd_qp.sim.baselines import KhatibPlanner
    from btd_qp.sim.loop import simulation_pfp_config

    cfg = simulation_pfp_config(0.4)
    monkeypatch.setenv(_accel.ENV, "numpy")
    slow = KhatibPlanner(cfg)
    monkeypatch.setenv(_accel.ENV, "numba")
    fast = KhatibPlanner(cfg)
    rng = np.random.default_rng(11)
    for _ in range(20):
        robot = ObjectEstimate([*rng.uniform(0, 3, 2), *rng.normal(0, 1, 2)], np.eye(4) * 1e-3, 0.4)
        obstacles = [
            ObjectEstimate([*rng.uniform(0, 6, 2), 0.0, 0.0], np.eye(4) * 1e-3, 0.6)
            for _ in range(6)
        ]
        obstacles[0] = ObjectEstimate([*robot.x[:2], 0.0, 0.0], np.eye(4) * 1e-3, 0.6)  # coincident
        a = slow._rollout(robot.x, np.array([9.0, 9.0]), *_khatib_inputs(slow, obstacles))
        b = fast.plan(0.0, robot, obstacles, [9.0, 9.0])
        ref = slow.plan(0.0, robot, obstacles, [9.0, 9.0])
        assert np.abs(a[2]).max() > 0
        for name in ("predicted_robot", "repulsive_forces", "attractive_forces"):
            want, got = getattr(ref, name), getattr(b, name)
            assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max()
        want, got = ref.trajectory.control_points, b.trajectory.control_points
        assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max()


def _khatib_inputs(planner, obstacles):
    pos = np.array([o.position for o in obstacles])
    return pos, np.array([o.radius for o in obstacles]) + planner.config.robot_radius


@numba_only
@pytest.mark.parametrize("degree", [1, 2, 3, 5])
def test_compiled_derivatives_equal_the_loop_reference(degree: int) -> None:
    from btd_qp.pfp import _fast
    from btd_qp.sim.robot import _derivatives

    from .conftest import random_curve

    k = _fast.cycle_kernels("numba")
    traj = random_curve(np.random.default_rng(degree), 6, degree)
    bp = traj.breakpoints
    times = np.concatenate([bp, np.linspace(traj.t0, traj.tf, 37)])
    got = k.bezier_derivatives(traj.control_points, bp, traj.durations, times)
    for g, want, what in zip(got, _derivatives(traj, times), ("p", "v", "a"), strict=True):
        scale = max(float(np.abs(want).max()), 1e-300)
        assert np.abs(g - want).max() <= 1e-12 * scale, what
