"""SoftTargets, TargetTolerance and PinStartPose."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from btd_qp import PiecewiseBezier, deform
from btd_qp.bernstein import bernstein_gram
from btd_qp.constraints import PinStartPose, SoftTargets, TargetTolerance
from btd_qp.exceptions import ConfigurationError, InvalidInputError, UnsupportedConstraintError
from btd_qp.problem import DeformationProblem
from btd_qp.qp import build_program

from .test_constraints_problems import CONIC, gentle_reference, inner_targets


def _energy(traj: PiecewiseBezier, displacements: np.ndarray) -> float:
    """``∫ ||S_ε − α||² dt`` from the Bernstein Gram matrix (eq. 4), independent of the core."""
    total = 0.0
    for seg, h in enumerate(traj.durations):
        g = bernstein_gram(traj.degree, h)
        e = displacements[seg]
        total += float(np.sum(e * (g @ e)))
    return total


def _misses(res, times, targets, ord_=2) -> np.ndarray:
    return np.linalg.norm(res.trajectory(times) - targets, ord=ord_, axis=1)


# ---------------------------------------------------------------------- soft targets
def test_soft_targets_work_in_closed_form_and_match_a_qp_solver() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    kkt = deform(traj, times, targets, "kkt", constraints=[SoftTargets(3.0)])
    qp = deform(traj, times, targets, CONIC, constraints=[SoftTargets(3.0)])
    np.testing.assert_allclose(kkt.displacements, qp.displacements, atol=1e-7)
    assert (_misses(kkt, times, targets) > 1e-3).all()  # soft: the targets are missed


def test_heavier_weights_pull_closer_to_the_targets() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    misses = [
        _misses(deform(traj, times, targets, constraints=[SoftTargets(w)]), times, targets).max()
        for w in (0.5, 5.0, 50.0, 500.0)
    ]
    assert all(a > b for a, b in itertools.pairwise(misses))
    hard = deform(traj, times, targets)
    near = deform(traj, times, targets, constraints=[SoftTargets(1e5)])
    np.testing.assert_allclose(near.displacements, hard.displacements, atol=1e-3)


def test_soft_targets_on_a_subset() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    res = deform(traj, times, targets, constraints=[SoftTargets(1.0, indices=[1])])
    miss = _misses(res, times, targets)
    assert miss[0] < 1e-9 and miss[1] > 1e-3
    res2 = deform(traj, times, targets, constraints=[SoftTargets([1.0], indices=[1])])
    np.testing.assert_allclose(res2.displacements, res.displacements, atol=1e-12)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), [1.0, -2.0], []])
def test_soft_weights_are_validated(bad) -> None:
    with pytest.raises(InvalidInputError):
        SoftTargets(bad)


def test_soft_weight_count_must_match() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    with pytest.raises(InvalidInputError):
        deform(traj, times, targets, constraints=[SoftTargets([1.0, 2.0, 3.0])])
    with pytest.raises(InvalidInputError):
        SoftTargets([1.0, 2.0], indices=[0])
    with pytest.raises(InvalidInputError):
        deform(traj, times, targets, constraints=[SoftTargets(1.0, indices=[5])])


# ---------------------------------------------------------------------- tolerance
@pytest.mark.parametrize(("norm", "ord_"), [(2, 2), ("inf", np.inf)])
def test_target_tolerance_binds_and_holds(norm, ord_) -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    loose = deform(traj, times, targets, CONIC, constraints=[SoftTargets(0.3)])
    radius = 0.5 * _misses(loose, times, targets, ord_).min()
    plugin = TargetTolerance(radius, norm=norm)
    assert plugin.violation(loose.trajectory, loose.problem) > 0
    res = deform(traj, times, targets, CONIC, constraints=[plugin])
    miss = _misses(res, times, targets, ord_)
    assert (miss <= radius).all()
    assert plugin.violation(res.trajectory, res.problem) <= 0
    # minimal deformation stops on the ball: the tolerance binds
    np.testing.assert_allclose(miss, radius, rtol=1e-4)
    assert _energy(traj, res.displacements) > _energy(traj, loose.displacements)
    # and it is cheaper than reaching the targets exactly
    hard = deform(traj, times, targets)
    assert _energy(traj, res.displacements) < _energy(traj, hard.displacements)


def test_tolerance_is_refused_by_the_closed_form() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    with pytest.raises(UnsupportedConstraintError):
        deform(traj, times, targets, "kkt", constraints=[TargetTolerance(0.1)])


def test_tolerance_on_a_subset_keeps_the_others_hard() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    res = deform(traj, times, targets, CONIC, constraints=[TargetTolerance(0.2, indices=[0])])
    miss = _misses(res, times, targets)
    assert miss[1] < 1e-7 and abs(miss[0] - 0.2) < 1e-4


def test_tolerance_violation_needs_the_problem() -> None:
    with pytest.raises(InvalidInputError, match="problem"):
        TargetTolerance(0.1).violation(gentle_reference())


@pytest.mark.parametrize(
    "kwargs",
    [
        {"radius": 0.0},
        {"radius": -1},
        {"radius": 1, "norm": 1},
        {"radius": 1, "indices": [-1]},
        {"radius": 1, "indices": [0, 0]},
    ],
)
def test_tolerance_inputs_are_validated(kwargs) -> None:
    with pytest.raises(InvalidInputError):
        TargetTolerance(**kwargs)


# ---------------------------------------------------------------------- start pose
def _near_start_problem():
    traj = gentle_reference()
    bp = traj.breakpoints
    times = np.array([0.5 * (bp[0] + bp[1]), 0.5 * (bp[3] + bp[4])])
    targets = traj(times) + np.array([[0.0, 0.8], [0.0, -0.6]])
    return traj, times, targets


def _heading_error(res_traj: PiecewiseBezier, ref: PiecewiseBezier) -> float:
    v = res_traj.derivative(1)(ref.t0)
    w = ref.derivative(1)(ref.t0)
    return float(np.arctan2(abs(v[0] * w[1] - v[1] * w[0]), v @ w))


def test_pin_start_pose_binds_and_holds() -> None:
    traj, times, targets = _near_start_problem()
    opts = {"fix_end_velocity": "end"}  # the start velocity is free: the pose can drift
    free = deform(traj, times, targets, CONIC, **opts)
    plugin = PinStartPose()
    assert np.linalg.norm(free.trajectory(traj.t0) - traj(traj.t0)) > 1e-2
    assert _heading_error(free.trajectory, traj) > 1e-2
    assert plugin.violation(free.trajectory, free.problem) > 1e-2
    res = deform(traj, times, targets, CONIC, constraints=[plugin], **opts)
    assert np.linalg.norm(res.trajectory(traj.t0) - traj(traj.t0)) < 1e-9
    assert _heading_error(res.trajectory, traj) < 1e-7
    speed0 = np.linalg.norm(traj.derivative(1)(traj.t0))
    assert res.trajectory.derivative(1)(traj.t0) @ traj.derivative(1)(traj.t0) >= 0.1 * speed0**2
    assert plugin.violation(res.trajectory, res.problem) < 1e-7
    assert res.cost > free.cost
    np.testing.assert_allclose(res.trajectory(times), targets, atol=1e-7)


def test_pin_start_pose_without_forward_is_closed_form() -> None:
    traj, times, targets = _near_start_problem()
    plugin = PinStartPose(forward=False)
    kkt = deform(traj, times, targets, "kkt", constraints=[plugin], fix_end_velocity="end")
    qp = deform(traj, times, targets, CONIC, constraints=[plugin], fix_end_velocity="end")
    np.testing.assert_allclose(kkt.displacements, qp.displacements, atol=1e-7)
    assert _heading_error(kkt.trajectory, traj) < 1e-9


def test_pin_start_pose_skips_rows_the_layout_already_has() -> None:
    traj, times, targets = _near_start_problem()
    both = build_program(DeformationProblem(traj, times, targets), [PinStartPose()])
    assert both.A.shape[0] == build_program(DeformationProblem(traj, times, targets)).A.shape[0] + 2
    assert both.G.shape[0] == 0  # heading kept by eq. 8 already
    pinned = DeformationProblem(traj, times, targets, pin_start=True)
    assert PinStartPose().terms(__import__("btd_qp").FormulationContext(pinned)) is None


def test_pin_start_pose_in_three_dimensions() -> None:
    ref2 = gentle_reference()
    cp = np.concatenate([ref2.control_points, 0.1 * ref2.control_points[..., :1]], axis=2)
    traj = PiecewiseBezier(cp, ref2.breakpoints)
    bp = traj.breakpoints
    times = np.array([0.5 * (bp[0] + bp[1])])
    targets = traj(times) + np.array([[0.0, 0.6, 0.4]])
    res = deform(traj, times, targets, CONIC, constraints=[PinStartPose()], fix_end_velocity="none")
    v = res.trajectory.derivative(1)(traj.t0)
    w = traj.derivative(1)(traj.t0)
    assert np.linalg.norm(np.cross(v, w)) < 1e-7 * np.linalg.norm(v) * np.linalg.norm(w)
    assert v @ w > 0


def test_pin_start_pose_needs_a_moving_reference() -> None:
    still = PiecewiseBezier(np.zeros((2, 4, 2)), [0.0, 1.0, 2.0])
    with pytest.raises(ConfigurationError, match="start velocity is zero"):
        deform(
            still, [1.5], [[1.0, 0.0]], CONIC, constraints=[PinStartPose()], fix_end_velocity="none"
        )


@pytest.mark.parametrize("bad", [0.0, -0.5, 1.5, float("nan")])
def test_pin_start_pose_fraction_is_validated(bad) -> None:
    with pytest.raises(InvalidInputError):
        PinStartPose(min_speed_fraction=bad)
