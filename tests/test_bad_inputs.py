"""Bad input raises a specific, informative exception — never a silent wrong answer."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from btd_qp import DeformationOperator, PiecewiseBezier, deform
from btd_qp.exceptions import InvalidInputError, SingularLayoutError

from .conftest import random_curve


def _line(k: int = 6, degree: int = 2) -> PiecewiseBezier:
    return PiecewiseBezier.line([0.0, 0.0], [float(k), 0.0], 0.0, float(k), k=k, degree=degree)


@settings(max_examples=40, deadline=None)
@given(t=st.floats(0.0, 6.0), seg_pos=st.sampled_from(["same", "joint"]))
def test_two_targets_at_the_same_instant_are_named(t: float, seg_pos: str) -> None:
    traj = _line()
    if seg_pos == "joint":
        t = float(np.clip(round(t), 1, 5))  # end of one segment = start of the next
    times = np.array([t, t])
    with pytest.raises(SingularLayoutError, match="same instant") as info:
        deform(traj, times, traj(times))
    assert len(info.value.offending) == 2
    assert all(f"{t:g}" in name for name in info.value.offending)


@settings(max_examples=30, deadline=None)
@given(degree=st.integers(1, 4), extra=st.integers(1, 3), seed=st.integers(0, 1000))
def test_more_targets_in_a_segment_than_its_freedom(degree: int, extra: int, seed: int) -> None:
    traj = _line(4, degree)
    rng = np.random.default_rng(seed)
    count = degree + 1 + extra
    times = np.sort(2.0 + rng.uniform(0.01, 0.99, count))
    times = np.linspace(2.01, 2.99, count) if np.diff(times).min() < 1e-6 else times
    with pytest.raises(SingularLayoutError) as info:
        deform(traj, times, traj(times))
    assert info.value.offending  # names the targets involved
    assert "segment 2" in str(info.value)


@settings(max_examples=40, deadline=None)
@given(t=st.one_of(st.floats(-100, -1e-6), st.floats(6.000001, 100)))
def test_target_outside_the_horizon(t: float) -> None:
    traj = _line()
    with pytest.raises(InvalidInputError, match="outside the horizon"):
        deform(traj, [0.0, t], np.zeros((2, 2)))


@settings(max_examples=40, deadline=None)
@given(
    where=st.sampled_from(["targets", "times", "control"]),
    bad=st.sampled_from([np.nan, np.inf, -np.inf]),
    index=st.integers(0, 2),
)
def test_nan_and_inf_are_rejected(where: str, bad: float, index: int) -> None:
    traj = _line()
    times = np.array([0.0, 2.5, 6.0])
    targets = traj(times)
    if where == "targets":
        targets[index, 1] = bad
        with pytest.raises(InvalidInputError, match="NaN"):
            deform(traj, times, targets)
    elif where == "times":
        times[index] = bad
        with pytest.raises(InvalidInputError, match="NaN"):
            deform(traj, times, targets)
    else:
        cp = traj.control_points.copy()
        cp[index, 1, 0] = bad
        with pytest.raises(InvalidInputError, match="NaN"):
            PiecewiseBezier(cp, traj.breakpoints)


@settings(max_examples=30, deadline=None)
@given(m=st.integers(1, 5), d=st.integers(1, 4))
def test_wrong_target_shapes(m: int, d: int) -> None:
    traj = _line()
    times = np.linspace(0, 6, 3)
    if (m, d) == (3, 2):
        return
    with pytest.raises(InvalidInputError, match="shape"):
        deform(traj, times, np.zeros((m, d)))


@settings(max_examples=30, deadline=None)
@given(data=st.lists(st.floats(-10, 10), min_size=3, max_size=8))
def test_non_increasing_breakpoints(data: list[float]) -> None:
    bp = np.array(data)
    if np.all(np.diff(bp) > 0):
        bp[1] = bp[0]
    with pytest.raises(InvalidInputError, match="strictly increasing"):
        PiecewiseBezier(np.zeros((bp.size - 1, 3, 2)), bp)
    with pytest.raises(InvalidInputError, match="strictly increasing"):
        DeformationOperator(bp, [bp.min()])


def test_pin_start_with_a_target_at_the_start() -> None:
    traj = _line()
    with pytest.raises(SingularLayoutError, match="pin_start"):
        deform(traj, [0.0, 3.0], traj([0.0, 3.0]), pin_start=True)


def test_subtle_dependency_found_by_rank_check() -> None:
    """Degree 1, two segments, both end velocities fixed: each segment is rigid, so the C1
    row at the joint repeats the end-velocity rows — no count or instant collides."""
    traj = PiecewiseBezier.line([0.0, 0.0], [1.0, 0.0], 0.0, 1.0, k=2, degree=1)
    with pytest.raises(SingularLayoutError, match="dependent") as info:
        deform(traj, np.zeros(0), np.zeros((0, 2)))
    assert any("joint 0" in name or "velocity" in name for name in info.value.offending)


def test_bad_options() -> None:
    traj = random_curve(np.random.default_rng(0), 3, 2)
    with pytest.raises(InvalidInputError, match="continuity"):
        deform(traj, [traj.t0], traj([traj.t0]), continuity="spatial")
    with pytest.raises(InvalidInputError, match="fix_end_velocity"):
        deform(traj, [traj.t0], traj([traj.t0]), fix_end_velocity="middle")
    with pytest.raises(InvalidInputError, match="target_weights"):
        deform(traj, [traj.t0], traj([traj.t0]), target_weights=-1.0)
    with pytest.raises(InvalidInputError, match="PiecewiseBezier"):
        deform(np.zeros((3, 3, 2)), [0.0], np.zeros((1, 2)))


def test_dependency_in_a_large_layout_is_caught_by_the_banded_lu() -> None:
    """Above the dense rank-check size the banded factorisation must still refuse D."""
    traj = PiecewiseBezier.line([0.0, 0.0], [1.0, 0.0], 0.0, 1.0, k=200, degree=1)
    with pytest.raises(SingularLayoutError, match="singular"):
        deform(traj, np.zeros(0), np.zeros((0, 2)))
