"""CurvatureBound: a sound convex surrogate — the true curvature never exceeds the bound."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from btd_qp import PiecewiseBezier, deform
from btd_qp.constraints import CurvatureBound, SoftTargets, TargetTolerance
from btd_qp.constraints._common import blossom_restriction
from btd_qp.exceptions import ConfigurationError, InfeasibleError, InvalidInputError

from .conftest import random_curve
from .test_constraints_problems import CONIC, gentle_reference, inner_targets, max_curvature


@pytest.mark.parametrize(
    "plugin_kwargs",
    [{}, {"linear": True}, {"subdivisions": 3}, {"speed_fraction": 0.5}],
    ids=["conic", "linear", "subdivided", "slower"],
)
def test_curvature_bound_binds_and_holds(plugin_kwargs) -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    relax = TargetTolerance(0.5)
    free = deform(traj, times, targets, CONIC, constraints=[relax])
    kappa_free = max_curvature(free.trajectory)
    kappa_max = 0.4 * kappa_free
    plugin = CurvatureBound(kappa_max, **plugin_kwargs)
    assert plugin.violation(free.trajectory) > 0
    bound = deform(traj, times, targets, CONIC, constraints=[plugin, relax])
    assert max_curvature(bound.trajectory) <= kappa_max
    assert plugin.violation(bound.trajectory) <= 0
    assert bound.cost > free.cost


def test_linear_variant_takes_a_qp_solver() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    plugin = CurvatureBound(1.0, linear=True)
    assert plugin.kind == "linear"
    res = deform(traj, times, targets, "qpsolvers:piqp", constraints=[plugin, SoftTargets(2.0)])
    assert max_curvature(res.trajectory) <= 1.0


def test_blossom_restriction_reproduces_the_sub_curve() -> None:
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 5):
        q = rng.normal(size=(n + 1, 2))
        seg = PiecewiseBezier(q[None], [0.0, 1.0])
        a, b = 0.2, 0.7
        sub = PiecewiseBezier((blossom_restriction(n, a, b) @ q)[None], [0.0, 1.0])
        s = np.linspace(0, 1, 11)
        np.testing.assert_allclose(sub(s), seg(a + (b - a) * s), atol=1e-12)


def test_design_speed_floor_and_ceiling_give_exactly_kappa_max() -> None:
    traj = gentle_reference()
    plugin = CurvatureBound(0.8, subdivisions=2)
    dirs, floor, ceiling = plugin.design(traj)
    assert dirs.shape == (traj.k, 2, 2)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0)
    assert (floor > 0).all()
    np.testing.assert_allclose(ceiling / floor**2, 0.8)
    # the floor is a fraction of the reference's speed along the direction, so below its speed
    assert floor.max() < np.linalg.norm(traj.derivative(1).control_points, axis=-1).max()


def test_reference_turning_back_needs_subdivisions() -> None:
    # a U-turn inside one segment: its velocity control points span more than a half-plane
    cp = np.array([[[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]]])
    uturn = PiecewiseBezier(cp, [0.0, 3.0])
    with pytest.raises(ConfigurationError, match="subdivisions"):
        CurvatureBound(1.0).design(uturn)
    _dirs, floor, _ = CurvatureBound(1.0, subdivisions=4).design(uturn)
    assert (floor > 0).all()


def test_a_bounded_result_is_a_usable_next_reference() -> None:
    # receding horizon: the result of one deformation is the next reference
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    plugin = CurvatureBound(1.0)
    ref = traj
    for shift in (0.0, 0.3, -0.3):
        res = deform(
            ref,
            times,
            targets + np.array([0.0, shift]),
            CONIC,
            constraints=[plugin, SoftTargets(3.0)],
        )
        _, floor, _ = plugin.design(res.trajectory)
        assert (floor > 0).all()
        ref = res.trajectory


def test_stationary_reference_is_refused() -> None:
    still = PiecewiseBezier(np.zeros((2, 4, 2)), [0.0, 1.0, 2.0])
    with pytest.raises(ConfigurationError):
        CurvatureBound(1.0).design(still)


def test_curvature_needs_two_dimensions() -> None:
    line = PiecewiseBezier(np.arange(4.0).reshape(1, 4, 1), [0.0, 1.0])
    with pytest.raises(InvalidInputError):
        CurvatureBound(1.0).violation(line)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"kappa_max": 0.0},
        {"kappa_max": -1.0},
        {"kappa_max": float("nan")},
        {"kappa_max": 1.0, "speed_fraction": 0.0},
        {"kappa_max": 1.0, "speed_fraction": 1.5},
        {"kappa_max": 1.0, "subdivisions": 0},
        {"kappa_max": 1.0, "sides": 3},
    ],
)
def test_invalid_parameters_are_refused(kwargs) -> None:
    with pytest.raises(InvalidInputError):
        CurvatureBound(**kwargs)


@settings(max_examples=30, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(3, 6),
    degree=st.integers(2, 4),
    scale=st.floats(0.2, 2.0),
    fraction=st.floats(0.1, 0.9),
    linear=st.booleans(),
    subdivisions=st.integers(1, 3),
)
def test_true_curvature_never_exceeds_the_bound(
    seed, k, degree, scale, fraction, linear, subdivisions
) -> None:
    rng = np.random.default_rng(seed)
    traj = random_curve(rng, k, degree)
    m = int(rng.integers(1, k))
    times = np.sort(rng.uniform(traj.t0, traj.tf, m))
    targets = traj(times) + rng.normal(scale=scale, size=(m, 2))
    relax = SoftTargets(float(rng.uniform(0.5, 20.0)))
    free = deform(traj, times, targets, CONIC, constraints=[relax])
    kappa_max = fraction * max(max_curvature(free.trajectory), 1e-3)
    plugin = CurvatureBound(kappa_max, linear=linear, subdivisions=subdivisions)
    try:
        res = deform(traj, times, targets, CONIC, constraints=[plugin, relax])
    except (ConfigurationError, InfeasibleError):
        assume(False)  # the reference turns back on a piece, or the surrogate is infeasible
    assert max_curvature(res.trajectory) <= kappa_max
    assert plugin.violation(res.trajectory) <= 0
