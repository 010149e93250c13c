"""LengthBound, Corridor and CircleClearance: bind, hold by dense sampling, cost something."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from btd_qp import PiecewiseBezier, deform
from btd_qp.constraints import CircleClearance, Corridor, LengthBound, SoftTargets, TargetTolerance
from btd_qp.constraints.length import control_polygon_length
from btd_qp.exceptions import InfeasibleError, InvalidInputError

from .conftest import random_curve
from .test_constraints_problems import CONIC, gentle_reference, inner_targets, polyline_length
from .test_trajectory import near_cusp_curve, near_cusp_length


def _swerve(*plugins, relax=None, method: str = CONIC):
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    relax = relax if relax is not None else TargetTolerance(0.4)
    return deform(traj, times, targets, method, constraints=[*plugins, relax])


def _min_distance(traj: PiecewiseBezier, center: np.ndarray) -> float:
    pts = traj(np.linspace(traj.t0, traj.tf, 40_000))
    return float(np.linalg.norm(pts - center, axis=1).min())


# ---------------------------------------------------------------------- length
@pytest.mark.parametrize("linear", [False, True])
def test_length_bound_binds_and_holds(linear) -> None:
    soft = SoftTargets(2.0)
    free = _swerve(relax=soft)
    reference = gentle_reference()
    ref_polygon = control_polygon_length(reference)
    free_length = polyline_length(free.trajectory)
    # between the reference's control polygon and the unconstrained result
    max_length = 0.5 * (free_length + ref_polygon)
    assert free_length > max_length > ref_polygon
    plugin = LengthBound(max_length, linear=linear)
    assert plugin.violation(free.trajectory) > 0
    bound = _swerve(plugin, relax=soft)
    assert polyline_length(bound.trajectory) <= max_length
    assert plugin.violation(bound.trajectory) <= 0
    assert bound.cost > free.cost


def test_control_polygon_bounds_the_arc_length() -> None:
    rng = np.random.default_rng(11)
    for _ in range(10):
        traj = random_curve(rng, 5, int(rng.integers(1, 5)))
        assert polyline_length(traj) <= control_polygon_length(traj) + 1e-9


@pytest.mark.filterwarnings("ignore:The occurrence of roundoff error")  # QUADPACK at 1e-13
def test_length_violation_measures_to_its_tolerance_near_a_cusp() -> None:
    """Against QUADPACK on a near-cusp path, where a fixed 64-node rule is off by more."""
    traj = near_cusp_curve(1e-4)
    ref = near_cusp_length(traj, 1e-4)
    bound = 0.5 * ref
    assert LengthBound(bound).violation(traj) == pytest.approx(ref - bound, rel=1e-10, abs=0)
    loose = LengthBound(bound, rtol=1e-6).violation(traj)
    assert loose == pytest.approx(ref - bound, rel=1e-6, abs=0)
    fixed = LengthBound(bound, nodes=64).violation(traj)
    assert abs(fixed - (ref - bound)) > 1e-6 * ref  # the old default, off by 2e-5
    for bad in ({"rtol": 0.0}, {"rtol": np.nan}, {"nodes": 1}):
        with pytest.raises(InvalidInputError):
            LengthBound(bound, **bad)


def test_length_budgets_sum_to_the_bound() -> None:
    traj = gentle_reference()
    budgets = LengthBound(7.5).budgets(traj)
    assert budgets.shape == (traj.k, traj.degree)
    assert abs(budgets.sum() - 7.5) < 1e-12


@settings(max_examples=20, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(3, 6),
    stretch=st.floats(1.02, 1.6),
    linear=st.booleans(),
)
def test_arc_length_never_exceeds_the_bound(seed, k, stretch, linear) -> None:
    rng = np.random.default_rng(seed)
    traj = random_curve(rng, k, 3)
    times = np.sort(rng.uniform(traj.t0, traj.tf, 2))
    targets = traj(times) + rng.normal(scale=1.0, size=(2, 2))
    # at least the reference's polygon length: with soft targets ε = 0 is always feasible
    max_length = stretch * control_polygon_length(traj) / (np.cos(np.pi / 8) if linear else 1.0)
    plugin = LengthBound(max_length, linear=linear)
    res = deform(traj, times, targets, CONIC, constraints=[plugin, SoftTargets(3.0)])
    assert polyline_length(res.trajectory) <= max_length


# ---------------------------------------------------------------------- corridor
def test_corridor_binds_and_holds() -> None:
    free = _swerve(relax=SoftTargets(2.0))
    ys = free.trajectory(np.linspace(free.trajectory.t0, free.trajectory.tf, 20_000))[:, 1]
    half = 0.6 * max(ys.max(), -ys.min())
    plugin = Corridor([[0.0, 1.0], [0.0, -1.0]], [half, half])  # |y| ≤ half
    assert plugin.violation(free.trajectory) > 0
    bound = _swerve(plugin, relax=SoftTargets(2.0))
    ys = bound.trajectory(np.linspace(bound.trajectory.t0, bound.trajectory.tf, 20_000))[:, 1]
    assert np.abs(ys).max() <= half
    assert plugin.violation(bound.trajectory) <= 1e-9
    assert bound.cost > free.cost


def test_corridor_from_vertices_is_the_polygon() -> None:
    square = Corridor.from_vertices([[0, 0], [0, 2], [2, 2], [2, 0]])  # clockwise
    inside, outside = np.array([1.0, 1.0]), np.array([2.5, 1.0])
    assert (square.normals @ inside <= square.offsets).all()
    assert (square.normals @ outside > square.offsets).any()
    with pytest.raises(InvalidInputError, match="convex"):
        Corridor.from_vertices([[0, 0], [2, 0], [1, 0.2], [2, 2], [0, 2]])


@pytest.mark.parametrize(
    ("normals", "offsets"),
    [
        ([[0.0, 1.0]], [1.0, 2.0]),  # shape mismatch
        ([[0.0, 0.0]], [1.0]),  # zero normal
        ([[np.nan, 1.0]], [1.0]),  # NaN
        ([0.0, 1.0], [1.0]),  # 1-D normals
        ([[0.0, 1.0]], [np.inf]),
    ],
)
def test_corridor_inputs_are_validated(normals, offsets) -> None:
    with pytest.raises(InvalidInputError):
        Corridor(normals, offsets)


def test_corridor_dimension_must_match() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    with pytest.raises(InvalidInputError, match="3-D"):
        deform(traj, times, targets, CONIC, constraints=[Corridor([[0, 0, 1.0]], [1.0])])


def test_hard_target_outside_the_corridor_is_named() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    with pytest.raises(InfeasibleError) as info:
        deform(traj, times, targets, CONIC, constraints=[Corridor([[0.0, 1.0]], [0.5])])
    assert info.value.conflicting == ["Corridor"]


# ---------------------------------------------------------------------- clearance
def test_circle_clearance_binds_and_holds() -> None:
    soft = SoftTargets(2.0)
    free = _swerve(relax=soft)
    # an obstacle right on the free path's upper bulge, well clear of the reference
    times, _ = inner_targets(gentle_reference())
    center = free.trajectory(times[0]) + np.array([0.1, 0.05])
    radius, margin = 0.3, 0.1
    assert _min_distance(gentle_reference(), center) > radius + margin
    plugin = CircleClearance([center], radius, margin)
    assert _min_distance(free.trajectory, center) < radius + margin
    assert plugin.violation(free.trajectory) > 0
    bound = _swerve(plugin, relax=soft)
    assert _min_distance(bound.trajectory, center) >= radius + margin
    assert plugin.violation(bound.trajectory) <= 0
    assert bound.cost > free.cost


def test_clearance_normals_point_away_from_the_obstacle() -> None:
    traj = gentle_reference()
    plugin = CircleClearance([[3.0, 2.0], [6.0, -2.0]], [0.5, 0.8])
    normals = plugin.normals(traj)
    assert normals.shape == (2, traj.k, 2)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0)
    assert (normals[0, :, 1] < 0).all()  # the path passes below the first obstacle
    assert (normals[1, :, 1] > 0).all()  # and above the second


def test_reference_through_the_centre_still_gets_a_normal() -> None:
    line = PiecewiseBezier.line([0.0, 0.0], [4.0, 0.0], 0.0, 4.0, k=2, degree=3)
    normals = CircleClearance([[1.0, 0.0]], 0.3).normals(line)
    np.testing.assert_allclose(np.abs(normals[0, 0]), [0.0, 1.0], atol=1e-12)


@settings(max_examples=20, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), k=st.integers(3, 6), radius=st.floats(0.1, 1.0))
def test_clearance_always_holds_on_random_problems(seed, k, radius) -> None:
    rng = np.random.default_rng(seed)
    traj = random_curve(rng, k, 3)
    times = np.sort(rng.uniform(traj.t0, traj.tf, 2))
    targets = traj(times) + rng.normal(scale=0.5, size=(2, 2))
    center = traj(rng.uniform(traj.t0, traj.tf)) + rng.normal(scale=0.3, size=2)
    try:
        res = deform(
            traj,
            times,
            targets,
            CONIC,
            constraints=[CircleClearance([center], radius), SoftTargets(2.0)],
        )
    except InfeasibleError:
        assume(False)
    assert _min_distance(res.trajectory, center) >= radius


@pytest.mark.parametrize(
    ("centers", "radii", "margin"),
    [
        ([[0.0, 0.0]], 0.0, 0.0),
        ([[0.0, 0.0]], -1.0, 0.0),
        ([[0.0, 0.0]], [1.0, 2.0], 0.0),
        ([[0.0, 0.0]], 1.0, -0.1),
        ([[np.nan, 0.0]], 1.0, 0.0),
        (np.zeros((0, 2)), 1.0, 0.0),
    ],
)
def test_clearance_inputs_are_validated(centers, radii, margin) -> None:
    with pytest.raises(InvalidInputError):
        CircleClearance(centers, radii, margin)
