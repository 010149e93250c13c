"""The planners' compiled cycle (numba, ``BTD_QP_ACCELERATOR=numba``) equals the numpy path.

The numpy functions of :mod:`btd_qp.pfp.fields` and :mod:`btd_qp.pfp.prediction` are the
specification: every kernel of :mod:`btd_qp.pfp._kernels` is compared with them, and whole
planning cycles (rebounds off a small room, the C² start, both presets) with the numpy
planner's, to 1e-12 relative.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from btd_qp import _accel
from btd_qp.pfp import BTDPFPPlanner, ObjectEstimate, PFPPlanner
from btd_qp.pfp.fields import FirasParameters, _attractive, _repulsion, _uncertainty_radius
from btd_qp.sim.loop import simulation_pfp_config

ROOT = Path(__file__).resolve().parents[1]
ROOM = (-4.0, -5.0, 9.0, 6.0)  # small: the obstacles rebound within the horizon

numba_only = pytest.mark.skipif(not _accel.installed(), reason="numba (btd-qp[fast]) missing")


def _close(fast: np.ndarray, ref: np.ndarray, what: str) -> None:
    """``fast`` equals ``ref`` to 1e-12 relative to the largest entry of ``ref``."""
    fast, ref = np.asarray(fast), np.asarray(ref)
    assert fast.shape == ref.shape, (what, fast.shape, ref.shape)
    scale = max(float(np.abs(ref).max(initial=0.0)), 1e-300)
    err = float(np.abs(fast - ref).max(initial=0.0))
    assert err <= 1e-12 * scale, f"{what}: {err:.3g} > 1e-12 × {scale:.3g}"


def _objects(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    X = np.column_stack([rng.uniform(-2.0, 7.0, n), rng.uniform(-3.0, 4.0, n)])
    X = np.column_stack([X, rng.normal(0.0, 1.0, (n, 2))])
    L = rng.normal(size=(n, 4, 4)) * 0.1
    P = L @ L.transpose(0, 2, 1) + 1e-4 * np.eye(4)
    return X, P, rng.uniform(0.2, 0.8, n)


def _kernels():
    from btd_qp.pfp import _fast

    return _fast.cycle_kernels("numba")


def test_numpy_mode_never_loads_numba() -> None:
    script = "\n".join(
        [
            "import sys, numpy as np",
            "from btd_qp.sim.loop import simulation_pfp_config",
            "from btd_qp.pfp import BTDPFPPlanner, ObjectEstimate",
            "p = BTDPFPPlanner(simulation_pfp_config(0.3))",
            "r = ObjectEstimate([0, 0, 1, 0], np.eye(4) * 1e-3, 0.3)",
            "o = [ObjectEstimate([5, 0.5, -1, 0], np.eye(4) * 1e-3, 0.5)]",
            "for i in range(300):",
            "    p.plan(0.1 * i, r, o, [9, 0])",
            "sys.exit(3 if 'numba' in sys.modules else 0)",
        ]
    )
    done = subprocess.run(
        [sys.executable, "-c", script],
        env={"PYTHONPATH": str(ROOT), "PATH": "", _accel.ENV: "numpy"},
        capture_output=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr.decode() or "the numpy mode loaded numba"


@numba_only
@pytest.mark.parametrize("settings", ["simulation", "paper"])
def test_track_and_reach_kernel_equal_the_predictor(settings: str) -> None:
    k = _kernels()
    cfg = simulation_pfp_config(0.3, settings)
    planner = BTDPFPPlanner(cfg, room=ROOM)
    pred, grid, sub = planner.predictor, planner._grid, planner._sub
    X, P, radii = _objects(np.random.default_rng(1), 7)
    X[0, :2] = [30.0, 0.0]  # starts outside the room: not folded (a wall disc)
    X[2, :2] = [ROOM[2] - radii[2] + 0.05, 0.0]  # just past the contact line: folded
    robot_P = P[1].copy()
    _, q_rob, q_obs = pred._grid(grid)
    cap = cfg.field_uncertainty_cap
    pos, reach, obs_cov, rob_cov = k.track_reach(
        X, P, radii, np.array(ROOM), True, grid, q_obs, robot_P, q_rob, 0.3, cfg.k_sigma, sub, cap
    )
    ref_pos, ref_cov = pred.track(X, P, radii, grid)
    ref_rob = pred.track(X[:1], robot_P[None], np.zeros(1), grid, obstacle=False)[1][0]
    assert (ref_pos.min(axis=1) < X[:, None, :2].min(axis=1) - 0.5).any()  # rebounds happen
    ref_reach = (
        0.3
        + radii[:, None]
        + np.minimum(_uncertainty_radius(ref_rob, cfg.k_sigma), cap)[None]
        + np.minimum(_uncertainty_radius(ref_cov, cfg.k_sigma), cap)
    )
    _close(pos, ref_pos, "positions")
    _close(reach, ref_reach, "reach")
    _close(obs_cov, ref_cov[:, ::sub], "obstacle covariances")
    _close(rob_cov, ref_rob[::sub], "robot covariances")


@numba_only
def test_field_kernel_equals_continuous_repulsion() -> None:
    k = _kernels()
    rng = np.random.default_rng(2)
    N, n = 41, 6
    robot = np.cumsum(rng.normal(0.0, 0.3, (N, 2)), axis=0)
    obs = robot[None] + rng.normal(0.0, 1.5, (n, N, 2))
    obs[0, 5] = robot[5]  # coincident centres: pushed along +x
    obs[1] = robot + 50.0  # far away: no force
    reach = rng.uniform(0.3, 1.5, (n, N))
    for gain, rho0, fmax in [(0.5, 2.0, 3.0), (0.25, 1.0, 0.5), (2.0, 5.0, 100.0)]:
        out = np.empty((N, 2))
        k.continuous_repulsion(robot, obs, reach, gain, rho0, fmax, out)
        ref = _repulsion(robot, obs, reach, FirasParameters(gain, rho0, fmax), window=True)
        assert np.abs(ref).max() > 0
        _close(out, ref, f"force {gain, rho0, fmax}")


@numba_only
def test_robot_prediction_kernel_equals_the_predictor() -> None:
    k = _kernels()
    cfg = simulation_pfp_config(0.3, "paper")  # saturated: force cap and speed limit
    planner = PFPPlanner(cfg)
    pred = planner.predictor
    x0, goal = np.array([0.0, 1.0, 0.3, -0.2]), np.array([25.0, -3.0])
    states, f_att, _ = k.robot_prediction(
        x0, goal, pred._A, pred._B, cfg.num_points, cfg.robot_mass, cfg.attractive_gain,
        cfg.damping_gain, cfg.max_attractive_force, cfg.max_speed,
        np.zeros((0, 1, 2)), np.zeros((0, 1)), np.zeros(cfg.num_points), 0.0, 1.0, 1.0, False,
    )  # fmt: skip
    ref_states, ref_f = pred._robot_attractive(x0, goal)
    _close(states, ref_states, "states")
    _close(f_att, ref_f, "attractive forces")
    # the original PFP: repulsion as an input
    X, P, radii = _objects(np.random.default_rng(3), 5)
    obs_pos, obs_cov = pred._obstacles(X, P, radii)
    reach = 0.3 + radii[:, None] + _uncertainty_radius(obs_cov, cfg.k_sigma)
    sigma = np.linspace(0.0, 0.4, cfg.num_points)
    states, f_att, f_rep = k.robot_prediction(
        x0, np.array([8.0, 0.0]), pred._A, pred._B, cfg.num_points, cfg.robot_mass,
        cfg.attractive_gain, cfg.damping_gain, cfg.max_attractive_force, cfg.max_speed,
        obs_pos, reach, sigma, cfg.repulsive_gain, cfg.influence_distance,
        cfg.max_repulsive_force, True,
    )  # fmt: skip
    ref = pred._robot_with_repulsion(
        x0, np.array([8.0, 0.0]), robot_sigma=sigma, obs_pos=obs_pos, obs_reach=reach
    )
    assert np.abs(ref[2]).max() > 0
    for got, want, what in zip(
        (states, f_att, f_rep), ref, ("states", "f_att", "f_rep"), strict=True
    ):
        _close(got, want, what)
    # unsaturated attraction (the PD form) through the kernel
    fx, fy = k._attractive(1.0, 2.0, 0.5, -0.5, 4.0, 4.0, 0.3, 0.7, -1.0, -1.0)
    _close(np.array([fx, fy]), _attractive(np.array([1.0, 2.0]), np.array([0.5, -0.5]),
                                           np.array([4.0, 4.0]), 0.3, 0.7, None), "PD")  # fmt: skip


def _cycles(planner, rng: np.random.Generator, cycles: int, n: int):
    """Consecutive plans (``t_now`` advancing by 0.1 s: the C² start) with moving obstacles."""
    X, P, radii = _objects(rng, n)
    robot_P = 1e-3 * np.eye(4)
    plans = []
    for i in range(cycles):
        t = 0.1 * i
        robot = ObjectEstimate([0.1 * i, 0.02 * i, 1.0, 0.2], robot_P, 0.3)
        obstacles = [ObjectEstimate(X[j] + [t * X[j, 2], t * X[j, 3], 0, 0], P[j], radii[j])
                     for j in range(n)]  # fmt: skip
        plans.append(planner.plan(t, robot, obstacles, [12.0, 1.0]))
    return plans


@numba_only
@pytest.mark.parametrize("settings", ["simulation", "paper"])
@pytest.mark.parametrize("n", [0, 5])
def test_compiled_cycle_equals_the_numpy_cycle(monkeypatch, settings: str, n: int) -> None:
    cfg = simulation_pfp_config(0.3, settings)
    monkeypatch.setenv(_accel.ENV, "numpy")
    slow = BTDPFPPlanner(cfg, room=ROOM)
    monkeypatch.setenv(_accel.ENV, "numba")
    fast = BTDPFPPlanner(cfg, room=ROOM)
    assert fast._kernels is not None and slow._kernels is None
    for a, b in zip(_cycles(slow, np.random.default_rng(4), 25, n),
                    _cycles(fast, np.random.default_rng(4), 25, n), strict=True):  # fmt: skip
        for name in ("predicted_robot", "predicted_robot_cov", "targets", "predicted_obstacles",
                     "predicted_obstacle_cov", "repulsive_forces", "displacements",
                     "attractive_forces", "predicted_times", "obstacle_radii"):  # fmt: skip
            _close(getattr(b, name), getattr(a, name), name)
        _close(b.trajectory.control_points, a.trajectory.control_points, "control points")
        _close(b.trajectory.breakpoints, a.trajectory.breakpoints, "breakpoints")
        _close(b.trajectory.durations, a.trajectory.durations, "durations")
    assert np.abs(a.repulsive_forces).max() > 0 or n == 0


@numba_only
def test_compiled_pfp_cycle_equals_the_numpy_cycle(monkeypatch) -> None:
    cfg = simulation_pfp_config(0.3, "simulation")
    monkeypatch.setenv(_accel.ENV, "numpy")
    slow = PFPPlanner(cfg, room=ROOM)
    monkeypatch.setenv(_accel.ENV, "numba")
    fast = PFPPlanner(cfg, room=ROOM)
    slow_plans = _cycles(slow, np.random.default_rng(5), 10, 5)
    names = ("predicted_robot", "predicted_robot_cov", "predicted_obstacles",
             "predicted_obstacle_cov", "repulsive_forces", "attractive_forces")  # fmt: skip
    for a, b in zip(slow_plans, _cycles(fast, np.random.default_rng(5), 10, 5), strict=True):
        for name in names:
            _close(getattr(b, name), getattr(a, name), name)
        _close(b.trajectory.control_points, a.trajectory.control_points, "control points")
    # the compared forces are not trivially zero: the obstacles repel within the horizon
    for name in ("repulsive_forces", "attractive_forces"):
        assert max(np.abs(getattr(a, name)).max() for a in slow_plans) > 0, name


@numba_only
def test_auto_mode_loads_the_kernels_after_hot_cycles(monkeypatch) -> None:
    from btd_qp.pfp import _fast

    _fast.cycle_kernels("numba")  # loaded once per process; then "auto" finds it
    monkeypatch.setattr(_fast, "_module", None)
    monkeypatch.setattr(_fast, "_cycles", 0)
    got = [_fast.cycle_kernels("auto") for _ in range(_fast.HOT_CYCLES + 1)]
    assert all(k is None for k in got[:-1]) and got[-1] is not None
    assert _fast.cycle_kernels("numpy") is None


@numba_only
def test_compiled_planners_pickle_and_plan_alike(monkeypatch) -> None:
    import pickle

    monkeypatch.setenv(_accel.ENV, "numba")
    cfg = simulation_pfp_config(0.3, "simulation")
    for planner in (BTDPFPPlanner(cfg, room=ROOM), PFPPlanner(cfg, room=ROOM)):
        copy = pickle.loads(pickle.dumps(planner))
        a = _cycles(planner, np.random.default_rng(6), 3, 4)[-1]
        b = _cycles(copy, np.random.default_rng(6), 3, 4)[-1]
        np.testing.assert_array_equal(a.trajectory.control_points, b.trajectory.control_points)


def test_trusted_plan_is_the_dataclass_plan() -> None:
    """The cycle's unchecked ``Plan`` constructor gives the dataclass's object: the same
    fields (all of them, nothing else), equal values, still frozen, equal repr."""
    import dataclasses

    from btd_qp.pfp.planner import Plan, _trusted_plan

    planner = BTDPFPPlanner(simulation_pfp_config(0.3, "simulation"), room=ROOM)
    plan = _cycles(planner, np.random.default_rng(7), 2, 3)[-1]
    names = [f.name for f in dataclasses.fields(Plan)]
    assert sorted(vars(plan)) == sorted(names)
    values = {name: getattr(plan, name) for name in names}
    ref = Plan(**values)
    again = _trusted_plan(**values)
    assert vars(again) == vars(ref) and repr(again) == repr(ref)
    with pytest.raises(dataclasses.FrozenInstanceError):
        again.t_now = 0.0  # type: ignore[misc]
    assert not plan.targets.flags.writeable and not plan.goal.flags.writeable


@numba_only
@pytest.mark.parametrize("start_state", ["previous", "estimate"])
@pytest.mark.parametrize("saturated", [True, False])
def test_one_kernel_cycle_equals_the_numpy_cycle_start_states(
    monkeypatch, start_state: str, saturated: bool
) -> None:
    """The single-kernel cycle (prediction, start state, fields) against the numpy planner
    with the C² start on and off, saturated and PD attraction, the previous plan's state
    used (robot velocity near the plan's) and refused (a jump beyond the tolerance)."""
    import dataclasses

    cfg = simulation_pfp_config(0.3, "simulation")
    changes: dict = {"start_state": start_state}
    if not saturated:
        changes.update(max_speed=None, max_attractive_force=None, robot_mass=8.0)
    cfg = dataclasses.replace(cfg, **changes)
    monkeypatch.setenv(_accel.ENV, "numpy")
    slow = BTDPFPPlanner(cfg, room=ROOM)
    monkeypatch.setenv(_accel.ENV, "numba")
    fast = BTDPFPPlanner(cfg, room=ROOM)
    X, P, radii = _objects(np.random.default_rng(8), 4)
    obstacles = [ObjectEstimate(X[j], P[j], radii[j]) for j in range(4)]
    largest = dict.fromkeys(
        ("targets", "displacements", "attractive_forces", "repulsive_forces"), 0.0
    )
    for i in range(12):
        v = [1.0, 0.2] if i % 5 else [-1.0, 2.0]  # every 5th cycle: far from the plan's
        t = 0.1 * i if i != 7 else 50.0  # and once beyond the previous plan's horizon
        robot = ObjectEstimate([0.1 * i, 0.02 * i, *v], 1e-3 * np.eye(4), 0.3)
        a = slow.plan(t, robot, obstacles, [12.0, 1.0])
        b = fast.plan(t, robot, obstacles, [12.0, 1.0])
        for name in ("targets", "displacements", "attractive_forces", "repulsive_forces"):
            _close(getattr(b, name), getattr(a, name), name)
            largest[name] = max(largest[name], float(np.abs(getattr(a, name)).max()))
        _close(b.trajectory.control_points, a.trajectory.control_points, "control points")
    # the compared quantities are not trivially zero (the obstacles repel, the plan deforms)
    assert min(largest.values()) > 0, largest


@numba_only
def test_compiled_cycle_takes_writable_estimates(monkeypatch) -> None:
    """An estimate whose arrays are writable (unpickled) plans exactly as a read-only one."""
    import pickle

    monkeypatch.setenv(_accel.ENV, "numba")
    cfg = simulation_pfp_config(0.3, "simulation")
    robot = ObjectEstimate([0.0, 0.0, 1.0, 0.2], 1e-3 * np.eye(4), 0.3)
    copy = pickle.loads(pickle.dumps(robot))
    object.__setattr__(copy, "x", np.array(copy.x))  # writable, as numpy may unpickle it
    obstacles = [ObjectEstimate([4.0, 0.3, -1.0, 0.0], 1e-3 * np.eye(4), 0.5)]
    a = BTDPFPPlanner(cfg).plan(0.0, robot, obstacles, [12.0, 1.0])
    b = BTDPFPPlanner(cfg).plan(0.0, copy, obstacles, [12.0, 1.0])
    np.testing.assert_array_equal(a.trajectory.control_points, b.trajectory.control_points)


def test_the_start_written_in_floats_is_the_array_formula_bit_for_bit() -> None:
    """The limits' reference start (``_start_written``, Python floats on the few numbers)
    equals the array formulas it replaced, bit for bit, with and without the acceleration."""
    from btd_qp.pfp.planner import _start_written

    rng = np.random.default_rng(7)
    for trial in range(200):
        n = int(rng.integers(3, 8))
        h = float(rng.uniform(0.2, 3.0))
        base = rng.normal(scale=10.0, size=(4, n + 1, 2))
        change = rng.normal(size=(2 + trial % 2, 2))
        cp = base.copy()  # the array formulas
        q0 = cp[0, 0] + change[0]
        q1 = cp[0, 1] + change[0] + change[1] * (h / n)
        cp[0, 0], cp[0, 1] = q0, q1
        if change.shape[0] > 2:
            own_a = (n * (n - 1) / (h * h)) * (base[0, 2] - 2 * base[0, 1] + base[0, 0])
            cp[0, 2] = 2.0 * q1 - q0 + (own_a + change[2]) * (h * h / (n * (n - 1)))
        np.testing.assert_array_equal(_start_written(base, change, n, h), cp)
