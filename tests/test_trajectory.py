"""PiecewiseBezier: evaluation, derivatives, arc length, curvature, constructors."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from btd_qp import PiecewiseBezier, de_casteljau
from btd_qp.exceptions import InvalidInputError

from .conftest import random_curve


def test_evaluation_matches_de_casteljau_per_segment(rng: np.random.Generator) -> None:
    cp = rng.normal(size=(4, 4, 2))
    bp = np.array([0.0, 0.5, 2.0, 2.2, 3.0])
    traj = PiecewiseBezier(cp, bp)
    for t in rng.uniform(0, 3, 50):
        seg = min(np.searchsorted(bp, t, side="right") - 1, 3)
        u = (t - bp[seg]) / (bp[seg + 1] - bp[seg])
        np.testing.assert_allclose(traj(t), de_casteljau(cp[seg], u), atol=1e-13)


def test_vector_and_scalar_evaluation_agree(rng: np.random.Generator) -> None:
    traj = random_curve(rng, 5, 3)
    ts = np.linspace(traj.t0, traj.tf, 17)
    np.testing.assert_allclose(traj(ts), np.stack([traj(t) for t in ts]), atol=1e-14)


def test_line_has_constant_velocity_and_exact_length() -> None:
    traj = PiecewiseBezier.line([1.0, 2.0], [4.0, 6.0], 0.0, 10.0, k=5, degree=3)
    np.testing.assert_allclose(traj(5.0), [2.5, 4.0])
    vel = traj.derivative()(np.linspace(0, 10, 33))
    np.testing.assert_allclose(vel, np.tile([0.3, 0.4], (33, 1)), atol=1e-13)
    assert traj.arc_length() == pytest.approx(5.0, rel=1e-12)


def test_arc_length_against_dense_polyline(rng: np.random.Generator) -> None:
    traj = random_curve(rng, 6, 2)
    _, pts = traj.sample(200_001)
    polyline = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    assert traj.arc_length() == pytest.approx(polyline, rel=1e-8)


def test_curvature_of_a_parabola() -> None:
    # x = u, y = u^2 on [0, 1]: kappa = 2 / (1 + 4u^2)^(3/2)
    traj = PiecewiseBezier([[[0.0, 0.0], [0.5, 0.0], [1.0, 1.0]]], [0.0, 1.0])
    u = np.linspace(0, 1, 21)
    np.testing.assert_allclose(traj.curvature(u), 2 / (1 + 4 * u**2) ** 1.5, rtol=1e-12)
    # curvature does not depend on the time parametrisation
    slow = PiecewiseBezier(traj.control_points, [0.0, 7.0])
    np.testing.assert_allclose(slow.curvature(u * 7), traj.curvature(u), rtol=1e-12)


def test_through_points_layout_of_the_paper() -> None:
    times = np.arange(8) * 2.0
    pts = np.c_[times, 0.3 * times]
    traj = PiecewiseBezier.through_points(pts, times)
    np.testing.assert_allclose(traj.breakpoints, [0, 1, 3, 5, 7, 9, 11, 13, 14])
    np.testing.assert_allclose(traj.fig3_target_times(), times)
    np.testing.assert_allclose(traj(times), pts, atol=1e-13)  # collinear: passes through all
    assert np.abs(traj.joint_jumps(0)).max() < 1e-13
    assert np.abs(traj.joint_jumps(1)).max() < 1e-13  # C1 in time
    cp = traj.control_points.reshape(-1, 2)
    # control points lie on the polyline (here the line y = 0.3 x)
    np.testing.assert_allclose(cp[:, 1], 0.3 * cp[:, 0], atol=1e-13)


def test_through_points_is_c1_on_curved_polylines(rng: np.random.Generator) -> None:
    traj = random_curve(rng, 9, 2)
    assert np.abs(traj.joint_jumps(0)).max() < 1e-12
    assert np.abs(traj.joint_jumps(1)).max() < 1e-12
    elevated = traj.elevate(5)
    ts = np.linspace(traj.t0, traj.tf, 50)
    np.testing.assert_allclose(elevated(ts), traj(ts), atol=1e-12)


def test_derivative_across_joints_measured_by_jumps() -> None:
    cp = np.array([[[0.0], [1.0], [2.0]], [[2.5], [3.0], [4.0]]])
    traj = PiecewiseBezier(cp, [0.0, 1.0, 2.0])
    np.testing.assert_allclose(traj.joint_jumps(0), [[0.5]])
    # left velocity 2*(2-1)/1 = 2, right 2*(3-2.5)/1 = 1
    np.testing.assert_allclose(traj.joint_jumps(1), [[-1.0]])


@pytest.mark.parametrize(
    "cp,bp,match",
    [
        (np.zeros((2, 3)), [0, 1], "dimension"),
        (np.zeros((2, 3, 2)), [0, 1], r"\(k\+1,\)"),
        (np.zeros((2, 3, 2)), [0, 1, 1], "strictly increasing"),
        (np.full((1, 3, 2), np.nan), [0, 1], "NaN"),
        (np.zeros((1, 3, 2)), [0, np.inf], "NaN or infinity"),
    ],
)
def test_constructor_rejects_bad_input(cp, bp, match) -> None:
    with pytest.raises(InvalidInputError, match=match):
        PiecewiseBezier(cp, bp)


def test_evaluation_outside_horizon_raises() -> None:
    traj = PiecewiseBezier.line([0.0], [1.0], 0.0, 1.0, k=2)
    with pytest.raises(InvalidInputError, match="outside"):
        traj(1.5)


def test_arrays_are_read_only() -> None:
    traj = PiecewiseBezier.line([0.0], [1.0], 0.0, 1.0, k=2)
    with pytest.raises(ValueError):
        traj.control_points[0, 0, 0] = 5.0


def near_cusp_curve(delta: float, k: int = 3, degree: int = 4) -> PiecewiseBezier:
    """α(t) = (t² + δ t, t³ − δ² t) on [−1, 1], cut into k Bézier segments: speed ≈ δ at 0."""
    from btd_qp.bernstein import bernstein_basis

    times = np.linspace(-1.0, 1.0, k + 1) + 0.123 / k  # the cusp inside a segment
    times[0], times[-1] = -1.0, 1.0
    u = np.linspace(0.0, 1.0, degree + 1)
    basis = bernstein_basis(degree, u)
    segs = []
    for lo, hi in itertools.pairwise(times):
        t = lo + u * (hi - lo)
        segs.append(np.linalg.solve(basis, np.c_[t**2 + delta * t, t**3 - delta**2 * t]))
    return PiecewiseBezier(np.array(segs), times)


def near_cusp_length(traj: PiecewiseBezier, delta: float) -> float:
    """Arc length of :func:`near_cusp_curve` by scipy's QUADPACK, told where the near-cusp is."""
    from scipy.integrate import quad

    vel = traj.derivative(1)

    def speed(t: float) -> float:
        return float(np.linalg.norm(vel(t)))

    ref = 0.0
    for lo, hi in itertools.pairwise(traj.breakpoints):
        pts = [-delta / 2] if lo < -delta / 2 < hi else None
        ref += quad(speed, lo, hi, points=pts, epsabs=0.0, epsrel=1e-13, limit=500)[0]
    return ref


@pytest.mark.filterwarnings("ignore:The occurrence of roundoff error")  # QUADPACK at 1e-13
@pytest.mark.parametrize("delta", [1e-2, 1e-4, 1e-6, 0.0])
def test_arc_length_is_adaptive_near_cusps(delta) -> None:
    """Against scipy's adaptive QUADPACK (told where the near-cusp is) to 1e-10 relative.

    The speed sqrt((2t + δ)² + (3t² − δ²)²) is smallest, ≈ δ²/4, at t = −δ/2.
    """
    traj = near_cusp_curve(delta)
    ref = near_cusp_length(traj, delta)
    assert traj.arc_length() == pytest.approx(ref, rel=1e-10, abs=0.0)
    assert traj.arc_length(rtol=1e-6) == pytest.approx(ref, rel=1e-6, abs=0.0)
    if delta == 1e-4:  # the fixed rule of earlier versions is off by far more
        assert abs(traj.arc_length(nodes=24) - ref) > 1e-7 * ref


def test_arc_length_validates_its_tolerance() -> None:
    traj = PiecewiseBezier.line([0.0, 0.0], [1.0, 0.0], 0.0, 1.0, k=1)
    for bad in (0.0, -1.0, 1.5, np.nan, "tight"):
        with pytest.raises(InvalidInputError, match="rtol"):
            traj.arc_length(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("give_durations", [False, True])
def test_trusted_construction_equals_the_checked_constructor(give_durations) -> None:
    """``PiecewiseBezier._trusted`` (the hot paths' unchecked build) gives the object the
    checked constructor gives, attribute by attribute and point by point, with every array
    read-only and shared rather than copied."""
    rng = np.random.default_rng(4)
    cp = rng.normal(size=(5, 4, 2))
    bp = np.cumsum(rng.uniform(0.2, 1.5, size=6))
    want = PiecewiseBezier(cp, bp)
    durations = None
    if give_durations:
        durations = np.diff(bp)
        durations.setflags(write=False)
    got = PiecewiseBezier._trusted(cp.copy(), bp.copy(), durations)
    for name in ("control_points", "breakpoints", "durations"):
        a, b = getattr(got, name), getattr(want, name)
        np.testing.assert_array_equal(a, b)
        assert not a.flags.writeable
    t = np.linspace(bp[0], bp[-1], 101)
    np.testing.assert_array_equal(got(t), want(t))
    mine = rng.normal(size=(5, 4, 2))
    shared = PiecewiseBezier._trusted(mine, bp.copy())
    assert shared.control_points is mine and not mine.flags.writeable  # shared, frozen
