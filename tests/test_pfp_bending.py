"""The speed-aware bending cost of BTD-PFP (``PFPConfig.turn_weight``, docs/pfp.md §5).

The component of the plan normal to the start velocity is re-solved with the extra cost
``w ∫_{segment 0} (n̂·p'')² dτ`` on the whole trajectory ``p = Q + ε``. Checked here against
the optimality conditions of that QP (the second-derivative Gram matrix by Gauss–Legendre
quadrature, the constraints' null space by SVD), and on a Monte Carlo scenario where the
planner without it turns sharply at low speed before a goal.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg as sla

from btd_qp import _accel
from btd_qp.pfp import BTDPFPPlanner
from btd_qp.pfp.prediction import ObjectEstimate
from btd_qp.sim.loop import simulate, simulation_pfp_config
from btd_qp.sim.montecarlo import run_seed
from btd_qp.sim.world import ScenarioConfig, random_scenario


def _second_derivative_gram(n: int, h: float) -> np.ndarray:
    """``∫_0^h B_i''(t) B_j''(t) dt`` of the degree-``n`` Bernstein basis on ``[0, h]``, by
    Gauss–Legendre quadrature of the monomial expansion (exact for these degrees)."""
    nodes, weights = np.polynomial.legendre.leggauss(n + 1)
    u = 0.5 * (nodes + 1.0)
    second = np.empty((n + 1, u.size))
    for i in range(n + 1):
        basis = np.polynomial.Polynomial([0.0] * i + [math.comb(n, i)]) * np.polynomial.Polynomial(
            [1.0, -1.0]
        ) ** (n - i)
        second[i] = basis.deriv(2)(u) / h**2
    return (second * (0.5 * h * weights)) @ second.T


def _cycle_inputs(planner: BTDPFPPlanner, speed: float, seed: int = 3):
    """A reference, a start change giving the start velocity ``speed`` at 40°, a field and
    the operator's (unbent) answer."""
    rng = np.random.default_rng(seed)
    cfg = planner.config
    n, h = cfg.degree, planner._h0
    m = planner._rel_times.size
    S = np.cumsum(rng.normal(0.0, 1.0, (m, 2)), axis=0)
    base_cp = (planner._ref_map @ S).reshape(-1, n + 1, 2)
    # the Fig. 3 curve's first segment is straight: bend it, so the reference's own
    # curvature (the linear term of the cost) is exercised too
    base_cp[0] += rng.normal(0.0, 0.3, (n + 1, 2))
    q = base_cp[0]
    own_v = (n / h) * (q[1] - q[0])
    own_a = (n * (n - 1) / h**2) * (q[2] - 2 * q[1] + q[0])
    v_want = speed * np.array([math.cos(0.7), math.sin(0.7)])
    change = np.array([rng.normal(0, 0.1, 2), v_want - own_v, rng.normal(0, 1.0, 2) - own_a])
    delta = rng.normal(0.0, 0.5, (planner._grid.size, 2))
    delta[0] = 0.0
    op = planner.operator
    eps = op.g_v @ delta[1:] + op.g_s @ change
    return base_cp, change, delta, eps, v_want


@pytest.fixture(scope="module")
def planner() -> BTDPFPPlanner:
    return BTDPFPPlanner(simulation_pfp_config(0.4, "simulation"))


def test_bent_normal_component_solves_the_bending_qp(planner: BTDPFPPlanner) -> None:
    cfg = planner.config
    n, h = cfg.degree, planner._h0
    # at the start speed turn_speed the weight is exactly the first level's
    base_cp, change, delta, eps, v0 = _cycle_inputs(planner, cfg.turn_speed)
    bent = planner._bend(base_cp, change, delta, eps)
    normal = np.array([-v0[1], v0[0]]) / np.hypot(*v0)
    tangent = v0 / np.hypot(*v0)
    # the tangential component is the operator's
    np.testing.assert_allclose(bent @ tangent, eps @ tangent, atol=1e-12)
    e_new, e_old = bent @ normal, eps @ normal
    assert np.abs(e_new - e_old).max() > 1e-3  # the cost does something
    lay = planner.operator.layout
    A = lay.A.toarray()
    # the same hard rows (start state, joints, end velocity) with the same data
    np.testing.assert_allclose(A @ e_new, A @ e_old, atol=1e-9 * np.abs(A @ e_old).max())
    # stationarity on the feasible set: the unbent answer minimises εᵀMε − qᵀε there, so the
    # bent one must make Zᵀ[M(ε − ε₀) + w X (b + ε)] vanish
    w = cfg.turn_weight / cfg.turn_speed**4
    N = lay.n_control
    X = np.zeros((N, N))
    X[: n + 1, : n + 1] = _second_derivative_gram(n, h)
    b = np.zeros(N)
    b[: n + 1] = base_cp[0] @ normal
    M = lay.cost_matrix.toarray()
    Z = sla.null_space(A)
    grad = M @ (e_new - e_old) + w * X @ (b + e_new)
    scale = np.abs(M @ (e_new - e_old)).max() + np.abs(w * X @ (b + e_new)).max()
    assert np.abs(Z.T @ grad).max() <= 1e-9 * scale
    # and the bending of the whole plan's first segment is lower than the operator's
    bend_new = (b + e_new) @ X @ (b + e_new)
    bend_old = (b + e_old) @ X @ (b + e_old)
    assert bend_new < 0.5 * bend_old


@pytest.mark.parametrize("speed", [0.8, 1.3, 5.0])
def test_bent_plan_keeps_the_start_state_at_any_speed(planner: BTDPFPPlanner, speed: float) -> None:
    # between two levels the answer is a convex combination: still feasible, C² start held
    cfg = planner.config
    n, h = cfg.degree, planner._h0
    base_cp, change, delta, eps, _ = _cycle_inputs(planner, speed, seed=5)
    bent = planner._bend(base_cp, change, delta, eps)
    for e in (eps, bent):
        q = base_cp[0] + e[: n + 1]
        state = [q[0], (n / h) * (q[1] - q[0]), (n * (n - 1) / h**2) * (q[2] - 2 * q[1] + q[0])]
        if e is eps:
            wanted = state
        else:
            np.testing.assert_allclose(state, wanted, atol=1e-9)
    A = planner.operator.layout.A.toarray()
    np.testing.assert_allclose(A @ bent, A @ eps, atol=1e-9 * np.abs(A @ eps).max())


@pytest.mark.parametrize("speed", [0.001, 0.025, 0.045])
def test_the_bending_fades_out_toward_rest(planner: BTDPFPPlanner, speed: float) -> None:
    # below turn_fade_speed v_f the bent answer's share is (v/v_f)⁴: against the same
    # planner without the fade (v_f far below the speeds), on the same inputs
    cfg = planner.config
    unfaded = BTDPFPPlanner(dataclasses.replace(cfg, turn_fade_speed=1e-6))
    base_cp, change, delta, eps, _ = _cycle_inputs(planner, speed, seed=7)
    full = unfaded._bend(base_cp, change, delta, eps) - eps
    share = (speed / cfg.turn_fade_speed) ** 4
    assert np.abs(full).max() > 1e-2  # the cost does something at these speeds
    np.testing.assert_allclose(
        planner._bend(base_cp, change, delta, eps) - eps, share * full, rtol=0, atol=1e-12
    )


def _rest_plan(planner: BTDPFPPlanner, noise: float):
    """One cycle from rest at the origin, the goal 6 m along x behind a 0.4 m disc at 1.8 m,
    the velocity estimate ``noise`` m/s along y."""
    robot = ObjectEstimate(np.array([0.0, 0.0, 0.0, noise]), np.diag([1e-3, 1e-3, 1e-2, 1e-2]), 0.4)
    disc = ObjectEstimate(np.array([1.8, 0.0, 0.0, 0.0]), np.diag([1e-3, 1e-3, 1e-4, 1e-4]), 0.4)
    return planner.plan(0.0, robot, [disc], np.array([6.0, 0.0]))


def _from_rest(turn_weight: float | None, noise: float) -> np.ndarray:
    """Planned positions [m] at 0.5, 1 and 2 s of :func:`_rest_plan`."""
    over = {} if turn_weight is None else {"turn_weight": turn_weight}
    plan = _rest_plan(BTDPFPPlanner(simulation_pfp_config(0.4, "simulation", **over)), noise)
    return np.asarray(plan.trajectory(np.array([0.5, 1.0, 2.0])))


@pytest.mark.skipif(not _accel.installed(), reason="numba (btd-qp[fast]) missing")
def test_compiled_bending_equals_the_numpy_bending_at_low_speed(monkeypatch) -> None:
    # start speeds in the fade (0.02, 0.04 m/s), at the top weight (0.3) and at the first
    # level (0.5): the kernel's branch of each against the numpy path's
    cfg = simulation_pfp_config(0.4, "simulation")
    for noise in (0.02, 0.04, 0.3, 0.5):
        cps = []
        for mode in ("numpy", "numba"):
            monkeypatch.setenv(_accel.ENV, mode)
            planner = BTDPFPPlanner(cfg)
            assert (planner._kernels is None) == (mode == "numpy")
            cps.append(_rest_plan(planner, noise).trajectory.control_points)
        scale = np.abs(cps[0]).max()
        np.testing.assert_allclose(cps[1], cps[0], rtol=0, atol=1e-12 * scale, err_msg=noise)


@pytest.mark.parametrize("noise", [0.01, 0.02])
def test_a_start_from_rest_moves_toward_the_goal(noise: float) -> None:
    # the start velocity is estimation noise normal to the goal's direction; the old weight
    # (w_κ / v_κ⁴ at every speed below v_κ) bent against its normal, the goal's direction,
    # and the plan covered 0.37 m of the 2.1 m toward the goal in its first second
    free = _from_rest(0.0, noise)
    bent = _from_rest(None, noise)
    assert free[1, 0] > 1.5  # the free plan heads for the goal
    np.testing.assert_array_less(0.95 * free[:, 0], bent[:, 0])
    # and goes around the disc as the free plan does (the same side, clear of it)
    assert np.all(np.sign(bent[:, 1]) == np.sign(free[:, 1]))


class _Recording(BTDPFPPlanner):
    """Keeps every cycle's trajectory (``_remember`` gets the final plan of each cycle)."""

    def reset(self) -> None:
        super().reset()
        self.plans = []

    def _remember(self, t, trajectory) -> None:
        super()._remember(t, trajectory)
        self.plans.append((t, trajectory))


def _executed_curvature(planner: _Recording, dt: float) -> float:
    """Largest curvature ``|v × a| / |v|³`` of the plans over the periods they were executed,
    sampled 10 times per control period where the speed is at least 0.5 m/s (the threshold
    of the metric)."""
    worst = 0.0
    for t0, traj in planner.plans:
        t = t0 + np.linspace(0.0, dt, 11)
        v = traj.derivative(1)(t)
        a = traj.derivative(2)(t)
        speed = np.hypot(v[:, 0], v[:, 1])
        ok = speed >= 0.5
        if ok.any():
            k = np.abs(v[ok, 0] * a[ok, 1] - v[ok, 1] * a[ok, 0]) / speed[ok] ** 3
            worst = max(worst, float(k.max()))
    return worst


@pytest.mark.slow
def test_no_sharp_low_speed_turn_before_a_goal() -> None:
    # run 68 of the 200-run batch of base seed 0: a predicted obstacle crosses goal 2 and
    # the planner without the bending cost turns at 0.52 m/s with 6.8 1/m (Khatib: 2.9)
    seed = run_seed(0, 68)
    scenario = random_scenario(seed, ScenarioConfig())
    curvature = {}
    for weight in (0.0, None):
        over = {} if weight is None else {"turn_weight": weight}
        cfg = simulation_pfp_config(scenario.robot_radius, "simulation", **over)
        planner = _Recording(cfg)
        run = simulate(scenario, planner, seed=seed, record=False)
        metrics = run.metrics()
        assert metrics.success
        dt = run.config.control_period
        curvature[weight] = (metrics.max_curvature, _executed_curvature(planner, dt))
    old, new = curvature[0.0], curvature[None]
    assert old[0] > 5.0 and old[1] > 5.0
    assert new[0] < 3.0 and new[1] < 3.0
