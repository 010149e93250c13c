"""Potential fields, forces → targets, horizon prediction and PFPConfig of the PFP subpackage."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from btd_qp.exceptions import ConfigurationError, InvalidInputError
from btd_qp.pfp import (
    FirasParameters,
    HorizonPredictor,
    MultiRateKalmanFilter,
    PFPConfig,
    attractive_force,
    clearance,
    continuous_repulsion,
    displacement_matrix,
    firas_magnitude,
    repulsive_force,
    targets_from_forces,
    uncertainty_radius,
)


def eq13(T):
    """The matrices of eq. (13), written out by hand."""
    A = np.array([[1, 0, T, 0], [0, 1, 0, T], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    B = np.array([[T * T / 2, 0], [0, T * T / 2], [T, 0], [0, T]], dtype=float)
    return A, B


# ---------------------------------------------------------------------- config
def test_default_config_is_the_papers_layout():
    cfg = PFPConfig()
    assert cfg.period == 2.0 and cfg.horizon == 14.0
    assert cfg.num_points == 8 and cfg.steps == 7
    np.testing.assert_array_equal(cfg.relative_times(), [0, 2, 4, 6, 8, 10, 12, 14])
    assert cfg.degree == 2 and cfg.continuity == "time"
    hash(cfg)  # frozen and hashable
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.period = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"period": -2.0}, "period"),
        ({"period": 0.0}, "period"),
        ({"horizon": float("nan")}, "horizon"),
        ({"horizon": 13.0}, "whole multiple"),
        ({"horizon": 1.0}, "whole multiple"),
        ({"robot_mass": 0.0}, "robot_mass"),
        ({"robot_radius": -0.1}, "robot_radius"),
        ({"repulsive_gain": -1.0}, "repulsive_gain"),
        ({"influence_distance": 0.0}, "influence_distance"),
        ({"max_repulsive_force": float("inf")}, "max_repulsive_force"),
        ({"k_sigma": -1.0}, "k_sigma"),
        ({"robot_process_noise": -1e-3}, "robot_process_noise"),
        ({"obstacle_process_noise": np.diag([1.0, 1.0, 1.0, -1.0])}, "positive definite"),
        ({"obstacle_process_noise": np.zeros((4, 4))}, "positive definite"),
        ({"robot_process_noise": np.triu(np.ones((4, 4)))}, "symmetric"),
        ({"measurement_noise": np.eye(4)}, "shape"),
        ({"displacement": "magic"}, "displacement"),
        ({"start_velocity": "zero"}, "start_velocity"),
        ({"degree": 1}, "degree"),
        ({"degree": 2.5}, "degree"),
        ({"continuity": "C2"}, "continuity"),
        ({"attractive_gain": 5.0}, "diverges"),
        ({"period": True}, "period"),
    ],
)
def test_config_rejects_invalid_values(kwargs, match):
    with pytest.raises(ConfigurationError, match=match):
        PFPConfig(**kwargs)


def test_config_accepts_covariance_matrices():
    Q = np.diag([1e-3, 1e-3, 1e-2, 1e-2])
    cfg = PFPConfig(obstacle_process_noise=Q, measurement_noise=[[0.01, 0.0], [0.0, 0.04]])
    np.testing.assert_array_equal(cfg.obstacle_process_covariance(), Q)
    np.testing.assert_array_equal(cfg.measurement_covariance(), np.diag([0.01, 0.04]))
    assert cfg == PFPConfig(
        obstacle_process_noise=Q.tolist(), measurement_noise=np.diag([0.01, 0.04])
    )
    hash(cfg)
    assert PFPConfig(measurement_noise=0.1).measurement_covariance()[0, 0] == pytest.approx(0.01)


def test_make_filter_uses_the_configured_model():
    cfg = PFPConfig(period=0.5, horizon=1.0)
    kf = cfg.make_filter([0.0, 0.0, 1.0, 0.0], np.eye(4), obstacle=True)
    assert isinstance(kf, MultiRateKalmanFilter)
    kf.predict([0.0, 2.0])
    np.testing.assert_allclose(kf.x, [0.5, 0.25, 1.0, 1.0])


# ---------------------------------------------------------------------- attractive
def test_attractive_prediction_converges_to_the_goal_for_default_gains():
    cfg = PFPConfig()
    A, B = eq13(cfg.period)
    m, kp, kv = cfg.robot_mass, cfg.attractive_gain, cfg.damping_gain
    K = np.hstack([kp * np.eye(2), kv * np.eye(2)]) / m
    assert np.abs(np.linalg.eigvals(A - B @ K)).max() < 1.0

    long = dataclasses.replace(cfg, horizon=200.0)
    goal = np.array([12.0, -7.0])
    states, _, _ = HorizonPredictor(long).robot([0.0, 0.0, 1.5, 2.0], np.eye(4) * 1e-3, goal)
    np.testing.assert_allclose(states[-1, :2], goal, atol=1e-6)
    np.testing.assert_allclose(states[-1, 2:], 0.0, atol=1e-6)
    errors = np.linalg.norm(states[:, :2] - goal, axis=1)
    assert errors[-20:].max() < 1e-3 * errors[0]


@pytest.mark.parametrize("max_force", [None, 0.3])
def test_robot_prediction_is_the_particle_model_driven_by_the_pd_force(max_force):
    cfg = PFPConfig(max_attractive_force=max_force)
    A, B = eq13(cfg.period)
    goal = np.array([9.0, 4.0])
    x = np.array([1.0, -2.0, 0.5, 0.0])
    states, _, forces = HorizonPredictor(cfg).robot(x, np.eye(4) * 1e-3, goal)
    for j in range(cfg.num_points):  # independent loop over eq. (13)
        F = -cfg.attractive_gain * (x[:2] - goal) - cfg.damping_gain * x[2:]
        if max_force is not None and np.linalg.norm(F) > max_force:
            F = F * max_force / np.linalg.norm(F)
        np.testing.assert_allclose(states[j], x, atol=1e-12)
        np.testing.assert_allclose(forces[j], F, atol=1e-12)
        x = A @ x + B @ (F / cfg.robot_mass)
    if max_force is not None:
        assert np.linalg.norm(forces, axis=1).max() <= max_force + 1e-12


@settings(deadline=None)
@given(
    p=st.tuples(st.floats(-5, 5), st.floats(-5, 5)),
    g=st.tuples(st.floats(-5, 5), st.floats(-5, 5)),
    kp=st.floats(0.0, 3.0),
)
def test_attractive_force_is_minus_the_gradient_of_the_quadratic_well(p, g, kp):
    p, g = np.array(p), np.array(g)
    U = lambda q: 0.5 * kp * np.sum((q - g) ** 2)  # noqa: E731
    h = 1e-6
    grad = np.array([(U(p + h * e) - U(p - h * e)) / (2 * h) for e in np.eye(2)])
    F = attractive_force(p, np.zeros(2), g, kp, 0.7)
    np.testing.assert_allclose(F, -grad, atol=1e-6 * (1 + kp * 10))


# ---------------------------------------------------------------------- repulsive
def test_firas_magnitude_hand_values():
    # η = 1, ρ₀ = 2:  ρ = 1 → (1 − ½)/1 = 0.5;  ρ = 0.5 → (2 − ½)·4 = 6;  ρ = 2 → 0
    mags = firas_magnitude([1.0, 0.5, 2.0, 3.0], 1.0, 2.0, 100.0)
    np.testing.assert_allclose(mags, [0.5, 6.0, 0.0, 0.0])
    # saturation, and overlap (ρ ≤ 0) gets the saturated value
    np.testing.assert_allclose(firas_magnitude([0.5, 0.0, -1.0], 1.0, 2.0, 4.0), [4.0, 4.0, 4.0])


@settings(deadline=None)
@given(
    rho=st.lists(st.floats(-1.0, 5.0), min_size=2, max_size=20),
    gain=st.floats(0.01, 10.0),
    rho0=st.floats(0.1, 4.0),
    fmax=st.floats(0.1, 50.0),
)
def test_firas_is_bounded_non_increasing_and_zero_beyond_influence(rho, gain, rho0, fmax):
    r = np.sort(np.array(rho))
    mags = firas_magnitude(r, gain, rho0, fmax)
    assert (mags >= 0).all() and (mags <= fmax).all()
    assert (np.diff(mags) <= 1e-12).all()
    assert (mags[r >= rho0] == 0.0).all()
    assert (mags[r <= 0] == fmax).all()


def test_repulsive_force_is_minus_the_gradient_of_the_firas_potential():
    eta, rho0, r_rob, r_obs = 0.8, 2.5, 0.3, 0.4
    obs = np.array([1.0, 2.0])

    def U(p):
        rho = np.linalg.norm(p - obs) - r_rob - r_obs
        return 0.5 * eta * (1 / rho - 1 / rho0) ** 2 if rho < rho0 else 0.0

    h = 1e-6
    for p in ([2.5, 2.6], [0.0, 0.5], [1.2, 3.6]):
        p = np.array(p)
        grad = np.array([(U(p + h * e) - U(p - h * e)) / (2 * h) for e in np.eye(2)])
        F = repulsive_force(
            p[None], obs[None, None], [r_obs], gain=eta, influence_distance=rho0,
            max_force=1e9, robot_radius=r_rob,
        )[0]  # fmt: skip
        np.testing.assert_allclose(F, -grad, rtol=1e-5, atol=1e-8)
        assert np.linalg.norm(F) > 0


@settings(deadline=None)
@given(
    angle=st.floats(0.0, 2 * np.pi),
    dist=st.floats(0.05, 6.0),
)
def test_repulsion_points_away_grows_closer_and_vanishes_far(angle, dist):
    cfg = dict(gain=0.5, influence_distance=2.0, max_force=3.0, robot_radius=0.3)
    obs = np.array([[[-1.0, 2.0]]])
    u = np.array([np.cos(angle), np.sin(angle)])
    F = repulsive_force(obs[0] + dist * u, obs, [0.4], **cfg)[0]
    rho = dist - 0.7
    if rho >= 2.0:
        assert not F.any()
        return
    assert np.linalg.norm(F) > 0
    np.testing.assert_allclose(F / np.linalg.norm(F), u, atol=1e-9)  # away from the obstacle
    closer = repulsive_force(obs[0] + 0.9 * dist * u, obs, [0.4], **cfg)[0]
    assert np.linalg.norm(closer) >= np.linalg.norm(F) - 1e-12
    if 0.9 * dist - 0.7 > (0.5 / 3.0) ** (1 / 3) + 0.1:  # both unsaturated: strictly larger
        assert np.linalg.norm(closer) > np.linalg.norm(F)


def test_repulsion_sums_over_obstacles_and_handles_none():
    robot = np.array([[0.0, 0.0], [1.0, 0.0]])
    obs = np.array([[[1.0, 0.0], [1.0, 1.5]], [[-1.0, 0.0], [1.0, -1.5]]])
    kw = dict(gain=0.3, influence_distance=2.0, max_force=5.0)
    F = repulsive_force(robot, obs, [0.2, 0.2], **kw)
    np.testing.assert_allclose(F, 0.0, atol=1e-15)  # symmetric pairs cancel
    single = repulsive_force(robot, obs[:1], [0.2], **kw)
    assert np.abs(single).max() > 0
    np.testing.assert_array_equal(repulsive_force(robot, np.empty((0, 2, 2)), [], **kw), 0.0)


def test_coincident_centres_give_a_finite_saturated_push():
    F = repulsive_force([[1.0, 1.0]], [[[1.0, 1.0]]], [0.5], gain=1.0,
                        influence_distance=2.0, max_force=2.0)  # fmt: skip
    np.testing.assert_allclose(F, [[2.0, 0.0]])


@settings(deadline=None)
@given(
    a=st.floats(0.0, 4.0), c=st.floats(0.0, 4.0), corr=st.floats(-0.99, 0.99),
    k=st.floats(0.0, 4.0),
)  # fmt: skip
def test_uncertainty_radius_is_k_sigma_of_the_largest_axis(a, c, corr, k):
    b = corr * np.sqrt(a * c)
    P = np.array([[a, b], [b, c]])
    expected = k * np.sqrt(max(np.linalg.eigvalsh(P)[-1], 0.0))
    np.testing.assert_allclose(uncertainty_radius(P, k), expected, rtol=1e-9, atol=1e-12)


def test_uncertainty_enlarges_the_effective_radius():
    robot = np.array([[0.0, 0.0]])
    obs = np.array([[[2.0, 0.0]]])
    cov_obs = np.array([[np.diag([0.04, 0.01])]])  # σ_max = 0.2
    cov_rob = np.array([np.diag([0.01, 0.09])])  # σ_max = 0.3
    base = clearance(robot, obs, [0.5], robot_radius=0.3)
    grown = clearance(robot, obs, [0.5], robot_radius=0.3, robot_cov=cov_rob,
                      obstacle_cov=cov_obs, k_sigma=2.0)  # fmt: skip
    np.testing.assert_allclose(base, [[1.2]])
    np.testing.assert_allclose(grown, [[1.2 - 2.0 * (0.2 + 0.3)]])
    kw = dict(gain=0.5, influence_distance=2.0, max_force=10.0, robot_radius=0.3)
    f0 = repulsive_force(robot, obs, [0.5], **kw)
    f1 = repulsive_force(robot, obs, [0.5], robot_cov=cov_rob, obstacle_cov=cov_obs,
                         k_sigma=2.0, **kw)  # fmt: skip
    assert np.linalg.norm(f1) > np.linalg.norm(f0) > 0


def test_field_functions_validate_inputs():
    with pytest.raises(InvalidInputError, match="obstacle_positions"):
        repulsive_force(np.zeros((3, 2)), np.zeros((1, 2, 2)), [0.1], gain=1,
                        influence_distance=1, max_force=1)  # fmt: skip
    with pytest.raises(InvalidInputError, match="obstacle_radii"):
        clearance(np.zeros((3, 2)), np.zeros((1, 3, 2)), [-0.1])
    with pytest.raises(InvalidInputError, match="NaN"):
        clearance(np.full((3, 2), np.nan), np.zeros((1, 3, 2)), [0.1])
    with pytest.raises(InvalidInputError, match="influence_distance"):
        firas_magnitude([1.0], 1.0, 0.0, 1.0)
    with pytest.raises(InvalidInputError, match="cov"):
        uncertainty_radius(np.zeros((3, 3)), 1.0)
    with pytest.raises(InvalidInputError, match="same shape"):
        attractive_force(np.zeros((2, 2)), np.zeros(2), [0, 0], 1.0, 1.0)


def test_firas_parameters_stand_for_the_three_keywords():
    f = FirasParameters(1.0, 2.0, 100.0)
    # η (1/ρ − 1/ρ₀) ρ⁻² by hand: ρ = 1 → 0.5, ρ = 0.5 → 6, ρ = 3 > ρ₀ → 0
    np.testing.assert_allclose(f.magnitude([1.0, 0.5, 3.0]), [0.5, 6.0, 0.0])
    robot = np.array([[0.0, 0.0], [0.5, 0.0]])
    obs = np.array([[[1.2, 0.0], [1.6, 0.3]]])
    kw = dict(gain=1.0, influence_distance=2.0, max_force=100.0)
    np.testing.assert_array_equal(
        repulsive_force(robot, obs, [0.2], firas=f, robot_radius=0.1),
        repulsive_force(robot, obs, [0.2], robot_radius=0.1, **kw),
    )
    reach = np.full((1, 2), 0.3)
    np.testing.assert_array_equal(
        continuous_repulsion(robot, obs, reach, firas=f),
        continuous_repulsion(robot, obs, reach, **kw),
    )
    assert PFPConfig(repulsive_gain=0.3, influence_distance=1.5).firas == FirasParameters(
        0.3, 1.5, PFPConfig().max_repulsive_force
    )


def test_firas_parameters_are_checked_and_not_mixed():
    for bad in ((-1.0, 2.0, 1.0), (1.0, 0.0, 1.0), (1.0, 2.0, float("nan"))):
        with pytest.raises(InvalidInputError):
            FirasParameters(*bad)
    f = FirasParameters(1.0, 2.0, 3.0)
    with pytest.raises(ConfigurationError, match="not both"):
        repulsive_force(np.zeros((1, 2)), np.zeros((1, 1, 2)), [0.1], firas=f, gain=1.0)
    with pytest.raises(ConfigurationError, match="all three"):
        repulsive_force(np.zeros((1, 2)), np.zeros((1, 1, 2)), [0.1], gain=1.0, max_force=1.0)
    with pytest.raises(InvalidInputError, match="FirasParameters"):
        continuous_repulsion(
            np.zeros((2, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2)), firas=(1, 2, 3)
        )


# ---------------------------------------------------------------------- forces → targets
@settings(deadline=None)
@given(
    T=st.floats(0.1, 5.0),
    mass=st.floats(0.1, 10.0),
    F=st.tuples(st.floats(-3, 3), st.floats(-3, 3)),
)
def test_period_displacement_is_what_a_constant_force_does_in_one_period(T, mass, F):
    A, B = eq13(T)
    F = np.array(F)
    W = displacement_matrix(8, T, mass, "period")
    forces = np.tile(F, (8, 1))
    delta = W @ forces
    x = np.array([3.0, -1.0, 0.7, 0.2])
    moved = (A @ x + B @ (F / mass))[:2] - (A @ x)[:2]  # effect of the force alone
    np.testing.assert_allclose(delta[1:], np.tile(moved, (7, 1)), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(delta[0], 0.0)  # current position pinned


@given(seed=st.integers(0, 2**32 - 1), T=st.floats(0.1, 5.0), mass=st.floats(0.1, 10.0))
@settings(max_examples=30, deadline=None)
def test_accumulated_displacement_is_the_particle_model_driven_by_the_forces(seed, T, mass):
    rng = np.random.default_rng(seed)
    A, B = eq13(T)
    forces = rng.normal(size=(8, 2))
    W = displacement_matrix(8, T, mass, "accumulated")
    with_f = np.zeros(4)
    offsets = [with_f[:2].copy()]
    for j in range(7):  # deviation from the unforced prediction: linear, starts at 0
        with_f = A @ with_f + B @ (forces[j] / mass)
        offsets.append(with_f[:2].copy())
    np.testing.assert_allclose(W @ forces, np.array(offsets), rtol=1e-10, atol=1e-10)


def test_targets_from_forces():
    S = np.arange(16.0).reshape(8, 2)
    F = np.ones((8, 2))
    T = targets_from_forces(S, F, displacement_matrix(8, 2.0, 2.0))
    np.testing.assert_allclose(T[0], S[0])
    np.testing.assert_allclose(T[1:], S[1:] + 1.0)
    with pytest.raises(InvalidInputError):
        displacement_matrix(1, 2.0, 1.0)
    with pytest.raises(InvalidInputError, match="model"):
        displacement_matrix(8, 2.0, 1.0, "other")  # type: ignore[arg-type]


# ---------------------------------------------------------------------- obstacles
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 6))
@settings(max_examples=25, deadline=None)
def test_obstacle_prediction_matches_per_object_filter_forecasts(seed, n):
    rng = np.random.default_rng(seed)
    cfg = PFPConfig()
    X = rng.normal(size=(n, 4)) * 3
    L = rng.normal(size=(n, 4, 4)) * 0.2
    P = L @ np.swapaxes(L, 1, 2)
    pos, cov = HorizonPredictor(cfg).obstacles(X, P)
    assert pos.shape == (n, 8, 2) and cov.shape == (n, 8, 2, 2)
    A, B, C = cfg.model()
    times = cfg.relative_times()
    for i in range(n):  # constant velocity, and the filter's own Δ = 0 forecast
        np.testing.assert_allclose(pos[i], X[i, :2] + times[:, None] * X[i, 2:], atol=1e-12)
        kf = MultiRateKalmanFilter(A, B, C, cfg.obstacle_process_covariance(),
                                   cfg.measurement_covariance(), X[i], P[i])  # fmt: skip
        _, Ps = kf.forecast(cfg.steps)
        np.testing.assert_allclose(cov[i], Ps[:, :2, :2], rtol=1e-10, atol=1e-12)


def test_predicted_covariances_grow_along_the_horizon():
    cfg = PFPConfig()
    pred = HorizonPredictor(cfg)
    _, cov = pred.obstacles(np.zeros((1, 4)), np.diag([0.01, 0.01, 0.0, 0.0])[None])
    _, rcov, _ = pred.robot(np.zeros(4), np.diag([0.01, 0.01, 0.0, 0.0]), [5.0, 0.0])
    for c in (cov[0], rcov):
        tr = np.trace(c, axis1=1, axis2=2)
        assert (np.diff(tr) > 0).all()
        for j in range(len(c) - 1):
            assert np.linalg.eigvalsh(c[j + 1] - c[j])[0] >= -1e-15
    assert np.trace(cov[0, -1]) > np.trace(rcov[-1])  # obstacles are less predictable
