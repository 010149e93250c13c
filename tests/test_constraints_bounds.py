"""VelocityBound and AccelerationBound: they bind, hold everywhere, and cost something."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from btd_qp import deform
from btd_qp.constraints import AccelerationBound, SoftTargets, VelocityBound
from btd_qp.exceptions import InvalidInputError

from .conftest import random_curve
from .test_constraints_problems import (
    CONIC,
    gentle_reference,
    inner_targets,
    max_acceleration,
    max_speed,
)

SOFT = SoftTargets(2.0)


def _swerve(*plugins, method: str = CONIC):
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    return deform(traj, times, targets, method, constraints=[*plugins, SOFT])


@pytest.mark.parametrize(("norm", "ord_"), [(2, 2), ("inf", np.inf)])
def test_velocity_bound_binds_and_holds(norm, ord_) -> None:
    free = _swerve()
    v_free = max_speed(free.trajectory, ord_)
    v_max = 0.7 * v_free  # above the preserved end speeds (~1.2 m/s), below the free peak
    plugin = VelocityBound(v_max, norm=norm)
    assert plugin.violation(free.trajectory) > 0
    bound = _swerve(plugin)
    assert max_speed(bound.trajectory, ord_) <= v_max
    assert plugin.violation(bound.trajectory) <= 0
    assert bound.cost > free.cost
    # it binds: the speed reaches the bound somewhere (the surrogate is tight at segment ends)
    assert max_speed(bound.trajectory, ord_) > 0.98 * v_max


@pytest.mark.parametrize(("norm", "ord_"), [(2, 2), ("inf", np.inf)])
def test_acceleration_bound_binds_and_holds(norm, ord_) -> None:
    free = _swerve()
    a_max = 0.5 * max_acceleration(free.trajectory, ord_)
    plugin = AccelerationBound(a_max, norm=norm)
    assert plugin.violation(free.trajectory) > 0
    bound = _swerve(plugin)
    assert max_acceleration(bound.trajectory, ord_) <= a_max
    assert plugin.violation(bound.trajectory) <= 0
    assert bound.cost > free.cost


def test_kind_follows_the_norm() -> None:
    assert VelocityBound(1.0).kind == "conic"
    assert VelocityBound(1.0, norm="inf").kind == "linear"
    assert AccelerationBound(1.0, norm=np.inf).kind == "linear"


def test_violation_matches_an_independent_measurement() -> None:
    traj = gentle_reference()
    for plugin, measure in (
        (VelocityBound(1.0), max_speed(traj)),
        (AccelerationBound(0.01), max_acceleration(traj)),
    ):
        assert abs(plugin.violation(traj) - (measure - plugin.bound)) < 1e-3 * measure


def test_acceleration_of_a_polyline_adds_nothing() -> None:
    from btd_qp import PiecewiseBezier
    from btd_qp.problem import DeformationProblem
    from btd_qp.qp import build_program

    line = PiecewiseBezier.line([0.0, 0.0], [4.0, 0.0], 0.0, 4.0, k=2, degree=1)
    prob = DeformationProblem(line, [0.0], [[0.0, 0.0]], fix_end_velocity=False)
    assert build_program(prob, [AccelerationBound(1.0)]).G.shape[0] == 0


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), "fast", None])
def test_bounds_must_be_positive_numbers(bad) -> None:
    with pytest.raises(InvalidInputError, match="v_max"):
        VelocityBound(bad)
    with pytest.raises(InvalidInputError, match="a_max"):
        AccelerationBound(a_max=bad)


def test_the_named_bound_is_the_bound_and_read_only() -> None:
    v, a = VelocityBound(v_max=2.5), AccelerationBound(a_max=1.5)
    assert (v.v_max, v.bound, a.a_max, a.bound) == (2.5, 2.5, 1.5, 1.5)
    for plugin, name in ((v, "v_max"), (a, "a_max")):
        with pytest.raises(AttributeError, match=name):
            setattr(plugin, name, 9.0)
    assert (v.v_max, a.a_max) == (2.5, 1.5)


@pytest.mark.parametrize("bad", [1, 3, "two", True, None])
def test_norm_must_be_2_or_inf(bad) -> None:
    with pytest.raises(InvalidInputError):
        VelocityBound(1.0, norm=bad)


@settings(max_examples=20, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(3, 6),
    fraction=st.floats(0.4, 0.95),
    norm=st.sampled_from([2, "inf"]),
)
def test_speed_never_exceeds_the_bound_on_random_problems(seed, k, fraction, norm) -> None:
    rng = np.random.default_rng(seed)
    traj = random_curve(rng, k, 3)
    times = np.sort(rng.uniform(traj.t0, traj.tf, 2))
    targets = traj(times) + rng.normal(scale=1.0, size=(2, 2))
    ord_ = 2 if norm == 2 else np.inf
    free = deform(traj, times, targets, CONIC, constraints=[SoftTargets(5.0)])
    ends = np.linalg.norm(traj.derivative(1)(np.array([traj.t0, traj.tf])), ord=ord_, axis=1).max()
    v_max = max(fraction * max_speed(free.trajectory, ord_), 1.05 * ends)
    res = deform(
        traj, times, targets, CONIC, constraints=[VelocityBound(v_max, norm), SoftTargets(5.0)]
    )
    assert max_speed(res.trajectory, ord_) <= v_max
