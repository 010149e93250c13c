"""Particle model (eq. 13/14) and multi-rate Kalman filter (eq. 15) of the PFP subpackage."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from btd_qp.exceptions import InvalidInputError
from btd_qp.pfp import MultiRateKalmanFilter, particle_model, white_noise_acceleration

finite = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False)
periods = st.floats(min_value=1e-3, max_value=10.0)
vec2 = st.tuples(finite, finite).map(np.array)


# ---------------------------------------------------------------------- particle model
@settings(deadline=None)
@given(T=periods, p=vec2, v=vec2, a=vec2, steps=st.integers(1, 6))
def test_constant_acceleration_is_integrated_exactly(T, p, v, a, steps):
    A, B, C = particle_model(T)
    x = np.concatenate([p, v])
    for _ in range(steps):
        x = A @ x + B @ a
    t = steps * T
    scale = 1.0 + np.abs(p).max() + np.abs(v).max() * t + np.abs(a).max() * t * t
    np.testing.assert_allclose(x[:2], p + v * t + 0.5 * a * t * t, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(x[2:], v + a * t, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(C @ x, x[:2], rtol=0, atol=0)


@settings(deadline=None)
@given(T=periods)
def test_model_is_the_exact_discretisation_of_a_double_integrator(T):
    # Independent derivation: zero-order hold of  d/dt [p, v] = [v, a]  via the matrix
    # exponential of the augmented system [[F, G], [0, 0]].
    F = np.zeros((4, 4))
    F[:2, 2:] = np.eye(2)
    G = np.vstack([np.zeros((2, 2)), np.eye(2)])
    aug = np.zeros((6, 6))
    aug[:4, :4], aug[:4, 4:] = F, G
    E = scipy.linalg.expm(aug * T)
    A, B, C = particle_model(T)
    np.testing.assert_allclose(A, E[:4, :4], atol=1e-12 * max(1.0, T))
    np.testing.assert_allclose(B, E[:4, 4:], atol=1e-12 * max(1.0, T * T))
    np.testing.assert_array_equal(C, np.hstack([np.eye(2), np.zeros((2, 2))]))


def test_model_matrices_are_read_only():
    A, B, C = particle_model(2.0)
    for M in (A, B, C):
        with pytest.raises(ValueError):
            M[0, 0] = 5.0


@pytest.mark.parametrize("T", [0.0, -1.0, float("nan"), float("inf"), "two"])
def test_model_rejects_invalid_periods(T):
    with pytest.raises(InvalidInputError, match="period"):
        particle_model(T)


@given(T=st.floats(0.05, 5.0), q=st.floats(1e-4, 10.0))
@settings(max_examples=30, deadline=None)
def test_white_noise_acceleration_matches_van_loan(T, q):
    # Van Loan (1978): exp([[-F, G q Gᵀ], [0, Fᵀ]] T) gives Φ⁻¹Q in its upper-right block.
    F = np.zeros((4, 4))
    F[:2, 2:] = np.eye(2)
    G = np.vstack([np.zeros((2, 2)), np.eye(2)])
    M = np.zeros((8, 8))
    M[:4, :4], M[:4, 4:], M[4:, 4:] = -F, q * G @ G.T, F.T
    E = scipy.linalg.expm(M * T)
    Phi = E[4:, 4:].T
    Q_ref = Phi @ E[:4, 4:]
    Q = white_noise_acceleration(T, q)
    np.testing.assert_allclose(Q, Q_ref, rtol=1e-9, atol=1e-14)
    assert np.linalg.eigvalsh(Q)[0] > 0.0


# ---------------------------------------------------------------------- Kalman filter
def textbook_kalman(F, Bm, H, Q, R, x, P, inputs, measurements):
    """Plain textbook KF (Simon, Optimal State Estimation, §5.1): predict, then maybe update."""
    xs, Ps = [], []
    for u, z in zip(inputs, measurements, strict=True):
        x = F @ x + Bm @ u
        P = F @ P @ F.T + Q
        if z is not None:
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            x = x + K @ (z - H @ x)
            P = (np.eye(len(x)) - K @ H) @ P
        xs.append(x)
        Ps.append(P)
    return xs, Ps


def random_spd(rng, n, scale=1.0):
    M = rng.normal(size=(n, n))
    return scale * (M @ M.T + 0.1 * np.eye(n))


@given(seed=st.integers(0, 2**32 - 1), steps=st.integers(1, 40), p_meas=st.floats(0.0, 1.0))
@settings(max_examples=40, deadline=None)
def test_filter_matches_textbook_on_particle_model(seed, steps, p_meas):
    rng = np.random.default_rng(seed)
    T = rng.uniform(0.1, 3.0)
    A, B, C = particle_model(T)
    Q = white_noise_acceleration(T, rng.uniform(1e-3, 1.0))
    R = random_spd(rng, 2, 0.1)
    x0 = rng.normal(size=4)
    P0 = random_spd(rng, 4)
    us = rng.normal(size=(steps, 2))
    zs = [rng.normal(size=2) * 5 if rng.uniform() < p_meas else None for _ in range(steps)]
    kf = MultiRateKalmanFilter(A, B, C, Q, R, x0, P0)
    ref_x, ref_P = textbook_kalman(A, B, C, Q, R, x0, P0, us, zs)
    for j in range(steps):
        kf.step(us[j], zs[j])
        np.testing.assert_allclose(kf.x, ref_x[j], rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(kf.P, ref_P[j], rtol=1e-8, atol=1e-8)
        if zs[j] is None:  # Δ = 0: no gain
            assert not kf.K.any()


@given(seed=st.integers(0, 2**32 - 1))
@settings(max_examples=20, deadline=None)
def test_filter_matches_textbook_on_a_generic_system(seed):
    rng = np.random.default_rng(seed)
    n, p, q = 3, 1, 2
    F = rng.normal(size=(n, n)) * 0.5
    Bm = rng.normal(size=(n, p))
    H = rng.normal(size=(q, n))
    Q, R, P0 = random_spd(rng, n, 0.1), random_spd(rng, q), random_spd(rng, n)
    x0 = rng.normal(size=n)
    us = rng.normal(size=(15, p))
    zs = [rng.normal(size=q) if j % 3 == 0 else None for j in range(15)]
    kf = MultiRateKalmanFilter(F, Bm, H, Q, R, x0, P0)
    ref_x, ref_P = textbook_kalman(F, Bm, H, Q, R, x0, P0, us, zs)
    for j in range(15):
        kf.predict(us[j])
        kf.update(zs[j])
        np.testing.assert_allclose(kf.x, ref_x[j], rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(kf.P, ref_P[j], rtol=1e-8, atol=1e-8)


def test_no_input_means_zero_input():
    A, B, C = particle_model(1.0)
    args = (A, B, C, white_noise_acceleration(1.0, 0.1), np.eye(2), [1.0, 2.0, 3.0, 4.0], np.eye(4))
    a, b = MultiRateKalmanFilter(*args), MultiRateKalmanFilter(*args)
    a.step()
    b.step(np.zeros(2), None)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.P, b.P)
    np.testing.assert_allclose(a.x, [4.0, 6.0, 3.0, 4.0])


def steady_state_posterior(T, q, sigma):
    """Posterior covariance of the always-measured filter, from scipy's DARE solver."""
    A, _, C = particle_model(T)
    Q = white_noise_acceleration(T, q)
    R = sigma**2 * np.eye(2)
    P_prior = scipy.linalg.solve_discrete_are(A.T, C.T, Q, R)
    K = P_prior @ C.T @ np.linalg.inv(C @ P_prior @ C.T + R)
    return P_prior, (np.eye(4) - K @ C) @ P_prior


@given(T=st.floats(0.1, 3.0), q=st.floats(1e-4, 1.0), sigma=st.floats(0.01, 1.0))
@settings(max_examples=30, deadline=None)
def test_covariance_grows_monotonically_without_measurements(T, q, sigma):
    A, B, C = particle_model(T)
    Q = white_noise_acceleration(T, q)
    _, P_post = steady_state_posterior(T, q, sigma)
    for P0 in (P_post, np.zeros((4, 4)), np.diag([0.3, 0.2, 0.0, 0.0])):
        kf = MultiRateKalmanFilter(A, B, C, Q, sigma**2 * np.eye(2), np.zeros(4), P0)
        prev = kf.P.copy()
        for _ in range(8):  # the horizon: Δ = 0 at every instant
            kf.step(None, None)
            step = kf.P - prev
            scale = max(1.0, np.abs(kf.P).max())
            assert np.linalg.eigvalsh(step)[0] >= -1e-10 * scale  # Loewner order
            assert np.trace(kf.P) > np.trace(prev)
            prev = kf.P.copy()


def test_covariance_stays_bounded_with_measurements():
    T, q, sigma = 0.1, 0.5, 0.05
    A, B, C = particle_model(T)
    Q = white_noise_acceleration(T, q)
    R = sigma**2 * np.eye(2)
    P_prior_dare, _ = steady_state_posterior(T, q, sigma)
    rng = np.random.default_rng(3)

    kf = MultiRateKalmanFilter(A, B, C, Q, R, np.zeros(4), 100.0 * np.eye(4))
    for _ in range(400):  # every period measured: the prior converges to the DARE solution
        kf.predict()
        prior = kf.P.copy()
        kf.update(rng.normal(size=2))
    np.testing.assert_allclose(prior, P_prior_dare, rtol=1e-6, atol=1e-12)

    # multi-rate with losses: a measurement every 3rd period, 30 % of them lost
    kf = MultiRateKalmanFilter(A, B, C, Q, R, np.zeros(4), 100.0 * np.eye(4))
    open_loop = MultiRateKalmanFilter(A, B, C, Q, R, np.zeros(4), 100.0 * np.eye(4))
    traces = []
    for j in range(600):
        z = rng.normal(size=2) if j % 3 == 0 and rng.uniform() > 0.3 else None
        kf.step(None, z)
        open_loop.step(None, None)
        traces.append(np.trace(kf.P))
    traces = np.array(traces)
    assert traces[300:].max() <= traces[100:300].max() * 1.5
    assert traces[300:].max() < 10.0  # far below the initial trace of 400
    assert np.trace(open_loop.P) > 1e3 * traces[300:].max()


def test_forecast_does_not_modify_the_filter_and_matches_steps():
    A, B, C = particle_model(2.0)
    Q = white_noise_acceleration(2.0, 0.01)
    kf = MultiRateKalmanFilter(A, B, C, Q, np.eye(2), [0.0, 0.0, 1.0, -1.0], np.eye(4))
    u = np.array([[0.1, 0.0]] * 7)
    xs, Ps = kf.forecast(7, u)
    np.testing.assert_array_equal(kf.x, [0.0, 0.0, 1.0, -1.0])
    assert xs.shape == (8, 4) and Ps.shape == (8, 4, 4)
    for j in range(7):
        kf.step(u[j])
        np.testing.assert_allclose(kf.x, xs[j + 1], atol=1e-12)
        np.testing.assert_allclose(kf.P, Ps[j + 1], atol=1e-12)


# ---------------------------------------------------------------------- validation
def _good():
    A, B, C = particle_model(1.0)
    return dict(
        A=A, B=B, C=C, Q=white_noise_acceleration(1.0, 0.1), R=np.eye(2),
        x0=np.zeros(4), P0=np.eye(4),
    )  # fmt: skip


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("A", np.eye(3), "B must have 3 rows"),
        ("A", np.ones((4, 3)), "A must be square"),
        ("B", np.ones((3, 2)), "B must have 4 rows"),
        ("C", np.ones((2, 3)), "C must have 4 columns"),
        ("Q", np.ones((3, 3)), "Q must have shape"),
        ("Q", np.triu(np.ones((4, 4))), "Q must be symmetric"),
        ("Q", -np.eye(4), "Q must be positive semi-definite"),
        ("R", np.ones((4, 4)), "R must have shape"),  # the paper's 2×4 typo is rejected
        ("R", np.zeros((2, 2)), "R must be positive definite"),
        ("R", np.diag([1.0, -1.0]), "R must be positive definite"),
        ("P0", np.diag([1.0, 1.0, 1.0, -1e-3]), "P0 must be positive semi-definite"),
        ("x0", np.zeros(3), "x0 must have shape"),
        ("x0", np.array([0.0, np.nan, 0.0, 0.0]), "NaN"),
        ("Q", np.full((4, 4), np.inf), "NaN or infinity"),
    ],
)
def test_filter_validates_its_inputs(key, value, match):
    args = _good()
    args[key] = value
    with pytest.raises(InvalidInputError, match=match):
        MultiRateKalmanFilter(**args)


def test_filter_accepts_semidefinite_process_noise_and_known_start():
    args = _good()
    B = particle_model(1.0).B
    args["Q"] = 0.1 * B @ B.T  # rank 2, the piecewise-constant acceleration model
    args["P0"] = np.zeros((4, 4))
    kf = MultiRateKalmanFilter(**args)
    kf.step(None, [1.0, 1.0])
    assert np.isfinite(kf.P).all()


def test_filter_validates_measurements_and_inputs():
    kf = MultiRateKalmanFilter(**_good())
    with pytest.raises(InvalidInputError, match="z must have shape"):
        kf.update([1.0, 2.0, 3.0])
    with pytest.raises(InvalidInputError, match="NaN"):
        kf.update([np.nan, 0.0])
    with pytest.raises(InvalidInputError, match="u must have shape"):
        kf.predict([1.0])
    with pytest.raises(InvalidInputError, match="steps"):
        kf.forecast(-1)
