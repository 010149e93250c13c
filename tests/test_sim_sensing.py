"""Multi-rate lossy sensing and the per-object Kalman filters."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from btd_qp.exceptions import ConfigurationError, InvalidInputError
from btd_qp.sim.sensing import SensorConfig, SensorSuite, StateEstimator
from btd_qp.sim.world import ObstacleField


def _suite(seed=0, **kw):
    return SensorSuite(SensorConfig(**kw), 5, np.random.default_rng(seed))


def test_rates_stagger_and_dropouts():
    cfg = dict(obstacle_every=4, robot_every=2, dropout=0.25)
    suite = _suite(**cfg)
    steps = 4000
    robot_seen = np.zeros(steps, bool)
    obs_seen = np.zeros((steps, 5), bool)
    for k in range(steps):
        m = suite.measure(k, [1.0, 1.0], np.ones((5, 2)))
        robot_seen[k] = m.robot is not None
        obs_seen[k] = [z is not None for z in m.obstacles]
    # Measurements only at scheduled periods (step 0 aside) ...
    k = np.arange(steps)
    assert not robot_seen[1:][k[1:] % 2 == 1].any()
    for i in range(5):
        off = (k - i % 4) % 4 != 0
        off[0] = False
        assert not obs_seen[off, i].any()
    # ... about (1 - dropout) of them arrive, and obstacle i is first seen again at step i%4.
    assert robot_seen[::2].mean() == pytest.approx(0.75, abs=0.04)
    assert obs_seen[4::4, 0].mean() == pytest.approx(0.75, abs=0.04)
    assert robot_seen[0] and obs_seen[0].all()


def test_noise_has_the_configured_standard_deviation():
    suite = _suite(seed=1, dropout=0.0, obstacle_every=1, obstacle_noise=0.3, robot_noise=0.02)
    errs_r, errs_o = [], []
    for k in range(3000):
        m = suite.measure(k, [2.0, 3.0], np.full((5, 2), 4.0))
        errs_r.append(m.robot - [2.0, 3.0])
        errs_o.extend(z - 4.0 for z in m.obstacles)
    assert np.std(errs_r) == pytest.approx(0.02, rel=0.05)
    assert np.std(errs_o) == pytest.approx(0.3, rel=0.05)
    assert abs(np.mean(errs_o)) < 0.01


def test_same_seed_same_measurements():
    a, b = _suite(seed=5), _suite(seed=5)
    for k in range(50):
        ma = a.measure(k, [0, 0], np.zeros((5, 2)))
        mb = b.measure(k, [0, 0], np.zeros((5, 2)))
        assert (ma.robot is None) == (mb.robot is None)
        for za, zb in zip(ma.obstacles, mb.obstacles, strict=True):
            assert (za is None and zb is None) or np.array_equal(za, zb)


def test_filters_track_a_constant_velocity_obstacle_at_the_slow_rate():
    dt = 0.1
    cfg = SensorConfig(obstacle_every=5, dropout=0.2)
    suite = SensorSuite(cfg, 1, np.random.default_rng(3))
    v = np.array([0.8, -0.4])
    p = np.array([5.0, 5.0])
    est = StateEstimator(dt, cfg, [1.0, 1.0], suite.measure(0, [1.0, 1.0], p[None]))
    traces = []
    for k in range(1, 201):
        p = p + v * dt
        m = suite.measure(k, [1.0, 1.0], p[None])
        est.step(np.zeros(2), m)
        traces.append((m.obstacles[0] is not None, np.trace(est.obstacles[0].P[:2, :2])))
    xs, Ps = est.obstacle_states()
    assert xs.shape == (1, 4) and Ps.shape == (1, 4, 4)
    np.testing.assert_allclose(xs[0, :2], p, atol=0.15)
    np.testing.assert_allclose(xs[0, 2:], v, atol=0.15)
    # Multi-rate: the position uncertainty grows in periods without a measurement and
    # drops in periods with one.
    for (_, tr_prev), (seen, tr) in itertools.pairwise(traces[100:]):
        if seen:
            assert tr < tr_prev
        else:
            assert tr > tr_prev
    rx, _ = est.robot_state()
    np.testing.assert_allclose(rx[:2], [1.0, 1.0], atol=0.1)


def test_bad_sensor_configs():
    for kw in [{"dropout": 1.0}, {"robot_noise": 0.0}, {"obstacle_every": 0}, {"robot_every": 1.5}]:
        with pytest.raises(ConfigurationError):
            SensorConfig(**kw)


def test_vectorized_estimator_equals_one_filter_per_object():
    # obstacles bouncing in a 6 m box (so the manoeuvre detector fires), dropouts, a moving
    # robot with a known input: the stacked filters give the per-object filters' estimates
    dt = 0.1
    cfg = SensorConfig(dropout=0.3)
    start = [[1.0, 1.0], [3.0, 4.0], [5.0, 2.0]]
    velocity = [[2.0, 1.0], [-1.5, 2.5], [1.0, -3.0]]
    field = ObstacleField(start, velocity, [0.5, 0.5, 0.5], width=6.0, height=6.0)
    suite = SensorSuite(cfg, 3, np.random.default_rng(11))
    robot = np.array([1.0, 5.0])
    first = suite.measure(0, robot, field.positions)
    prior = suite.velocity_prior(field.velocities)
    ref = StateEstimator(dt, cfg, robot, first, prior)
    fast = StateEstimator(dt, cfg, robot, first, prior, vectorized=True)
    rng = np.random.default_rng(2)
    for k in range(1, 301):
        field.step(dt)
        u = rng.normal(size=2)
        robot = robot + 0.05 * rng.normal(size=2)
        m = suite.measure(k, robot, field.positions)
        ref.step(u, m)
        fast.step(u, m)
        pairs = zip(ref.robot_state() + ref.obstacle_states(),
                    fast.robot_state() + fast.obstacle_states(), strict=True)  # fmt: skip
        for a, b in pairs:
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12 * np.abs(a).max())
    assert ref.maneuvers == fast.maneuvers > 0
    with pytest.raises(InvalidInputError):
        fast.step([np.nan, 0.0], m)
