"""The section-VI world: walls, pool-ball obstacles, scenarios."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from btd_qp.exceptions import ConfigurationError
from btd_qp.sim.world import (
    ObstacleField,
    Scenario,
    ScenarioConfig,
    default_scenario,
    random_scenario,
)


def folded(x0: float, v: float, t: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Independent oracle: a point bouncing between lo and hi is a triangle wave of the
    unfolded straight-line motion (reflect the line about the walls)."""
    span = hi - lo
    s = np.mod(x0 - lo + v * t, 2 * span)
    return lo + np.where(s <= span, s, 2 * span - s)


def test_obstacles_stay_inside_and_keep_speed_over_a_long_run():
    scenario = random_scenario(7)
    field = scenario.obstacle_field()
    speeds0 = scenario.obstacle_speeds
    dt = 0.05
    lo = field.radii[:, None]
    hi = np.array([scenario.width, scenario.height]) - field.radii[:, None]
    for _ in range(int(600 / dt)):  # ten minutes, many rebounds
        field.step(dt)
        assert (field.positions >= lo - 1e-9).all()
        assert (field.positions <= hi + 1e-9).all()
    np.testing.assert_allclose(np.hypot(*field.velocities.T), speeds0, rtol=1e-12)
    assert field.bounces > 5 * field.n  # the run did exercise the walls


def test_pieces_of_a_step_are_continuous_and_inside():
    """Dense check inside the steps too: every straight piece of motion lies in the room."""
    field = ObstacleField([[1.0, 1.0]], [[7.0, 3.0]], [0.5], width=4.0, height=3.0)
    for _ in range(200):
        before = field.positions[0].copy()
        pieces = field.step(0.7)[0]  # long step: several bounces within it
        np.testing.assert_allclose(sum(d for d, _, _ in pieces), 0.7, rtol=1e-12)
        np.testing.assert_allclose(pieces[0][1], before)
        for (d, p, v), nxt in zip(pieces, [*pieces[1:], None], strict=True):
            for s in np.linspace(0.0, d, 11):
                q = p + s * v
                assert 0.5 - 1e-9 <= q[0] <= 3.5 + 1e-9 and 0.5 - 1e-9 <= q[1] <= 2.5 + 1e-9
            end = p + d * v
            if nxt is not None:
                np.testing.assert_allclose(end, nxt[1], atol=1e-9)
            else:
                np.testing.assert_allclose(end, field.positions[0], atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    x0=st.floats(0.6, 9.4),
    y0=st.floats(0.6, 5.4),
    vx=st.floats(-3, 3),
    vy=st.floats(-3, 3),
    dt=st.sampled_from([0.01, 0.1, 0.37, 2.0]),
)
def test_event_reflection_matches_the_folded_straight_line(x0, y0, vx, vy, dt):
    r = 0.5
    field = ObstacleField([[x0, y0]], [[vx, vy]], [r], width=10.0, height=6.0)
    n = 40
    for _ in range(n):
        field.step(dt)
    t = np.array([n * dt])
    expected = [folded(x0, vx, t, r, 10 - r)[0], folded(y0, vy, t, r, 6 - r)[0]]
    np.testing.assert_allclose(field.positions[0], expected, atol=1e-8)


def test_corner_hit_reverses_both_components():
    field = ObstacleField([[1.0, 1.0]], [[1.0, 1.0]], [0.5], width=3.0, height=3.0)
    field.step(1.5)  # reaches the corner (2.5, 2.5) at t = 1.5
    field.step(0.5)
    np.testing.assert_allclose(field.velocities[0], [-1.0, -1.0])
    np.testing.assert_allclose(field.positions[0], [2.0, 2.0])


def test_same_seed_same_scenario_and_different_seeds_differ():
    a, b, c = random_scenario(3), random_scenario(3), random_scenario(4)
    assert a.to_dict() == b.to_dict()
    assert a.to_dict() != c.to_dict()


@pytest.mark.parametrize("seed", range(30))
def test_random_scenarios_satisfy_their_config(seed):
    cfg = ScenarioConfig()
    s = random_scenario(seed, cfg)
    assert s.n_obstacles == cfg.n_obstacles and s.goals.shape == (cfg.n_goals, 2)
    assert ((s.obstacle_radii >= 0.5) & (s.obstacle_radii <= 1.0)).all()
    assert ((s.obstacle_speeds >= 0.5 - 1e-12) & (s.obstacle_speeds <= 1.0 + 1e-12)).all()
    way = np.vstack([s.robot_start, s.goals])
    assert (np.hypot(*np.diff(way, axis=0).T) >= cfg.min_goal_distance).all()
    gaps = np.hypot(*(s.obstacle_positions - s.robot_start).T) - s.obstacle_radii - s.robot_radius
    assert (gaps >= cfg.start_clearance).all()


def test_default_scenario_resembles_fig4():
    s = default_scenario()
    assert (s.width, s.height) == (20.0, 20.0)
    assert s.n_obstacles == 5 and s.goals.shape == (2, 2)
    assert s.robot_radius == pytest.approx(0.4)
    assert ((s.obstacle_speeds > 0.4) & (s.obstacle_speeds <= 1.0)).all()


def test_scenario_arrays_are_read_only():
    s = default_scenario()
    with pytest.raises(ValueError):
        s.goals[0, 0] = 1.0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"goals": [[19.9, 10.0], [5.0, 5.0]]}, "goal 1"),
        ({"goals": [[10.0, 10.0], [5.0, -1.0]]}, "goal 2"),
        ({"robot_start": [0.1, 5.0]}, "robot start"),
        ({"robot_radius": 0.0}, "robot_radius"),
        ({"robot_radius": -1.0}, "robot_radius"),
        ({"obstacle_radii": [0.8, 0.7, 0.0, 0.6, 0.9]}, "obstacle 2 has radius"),
        ({"obstacle_positions": [[2.5, 2.5], [12, 2.5], [15, 12], [9, 15], [4, 11]]}, "overlaps"),
        (
            {"obstacle_positions": [[19.5, 7], [12, 2.5], [15, 12], [9, 15], [4, 11]]},
            "crosses a wall",
        ),
        ({"width": 0.0}, "width"),
        ({"goals": [[np.nan, 3.0]]}, "NaN"),
    ],
)
def test_bad_scenarios_raise_configuration_error(change, message):
    with pytest.raises(ConfigurationError, match=message):
        default_scenario().replace(**change)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"robot_radius": 0.0},
        {"obstacle_radius": (0.0, 1.0)},
        {"obstacle_radius": (1.0, 0.5)},
        {"obstacle_speed": (-1.0, 1.0)},
        {"n_obstacles": -1},
        {"n_goals": 0},
        {"width": 3.0},
    ],
)
def test_bad_scenario_configs_raise(kwargs):
    with pytest.raises(ConfigurationError):
        ScenarioConfig(**kwargs)


def test_impossible_goal_distance_raises():
    with pytest.raises(ConfigurationError, match="could not place goals"):
        random_scenario(0, ScenarioConfig(min_goal_distance=40.0))


def test_scenario_without_obstacles_is_valid():
    s = Scenario(
        robot_start=[1, 1],
        goals=[[5, 5]],
        obstacle_positions=np.zeros((0, 2)),
        obstacle_velocities=np.zeros((0, 2)),
        obstacle_radii=[],
        width=10,
        height=10,
    )
    assert s.n_obstacles == 0
    assert s.obstacle_field().step(1.0) == []


def test_vectorised_step_equals_the_event_loop_for_every_obstacle():
    rng = np.random.default_rng(8)
    for _ in range(20):
        n = 6
        r = rng.uniform(0.2, 0.8, n)
        pos = rng.uniform(r[:, None], 8.0 - r[:, None], size=(n, 2))
        vel = rng.normal(size=(n, 2)) * 3
        vel[0] = 0.0  # at rest
        vel[1, 1] = 0.0  # along one axis only
        fast = ObstacleField(pos, vel, r, width=8.0, height=8.0)
        ref = ObstacleField(pos, vel, r, width=8.0, height=8.0)
        for dt in [*rng.uniform(0, 1.0, 30).tolist(), 0.0]:
            a, b = fast.step(dt), ref._step_each(dt)
            np.testing.assert_array_equal(fast.positions, ref.positions)
            np.testing.assert_array_equal(fast.velocities, ref.velocities)
            assert fast.bounces == ref.bounces
            for pa, pb in zip(a, b, strict=True):
                assert len(pa) == len(pb)
                for (da, qa, wa), (db, qb, wb) in zip(pa, pb, strict=True):
                    assert da == db
                    np.testing.assert_array_equal(qa, qb)
                    np.testing.assert_array_equal(wa, wb)
