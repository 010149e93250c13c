"""Shared problems with freedom for the plugin tests, and independent measurements.

The measurements here use only the core curve (``PiecewiseBezier`` evaluation and its
derivatives), never the plugins' own ``violation`` code, so the plugin tests compare the
plugins against something they did not compute. The tests in this file check that the
problems really leave the freedom inequality constraints need (docs/design.md, fact 1).
"""

from __future__ import annotations

import itertools

import numpy as np

from btd_qp import DeformationLayout, PiecewiseBezier, deform

CONIC = "cvxpy:CLARABEL"


def gentle_reference(k: int = 6, degree: int = 3) -> PiecewiseBezier:
    """A gently curving path sampled every 1.5 s, smoothed and elevated to ``degree``."""
    times = 1.5 * np.arange(k)
    points = np.c_[1.2 * times, 0.4 * np.sin(0.35 * times)]
    traj = PiecewiseBezier.through_points(points, times)
    return traj.elevate(degree) if degree > 2 else traj


def inner_targets(traj: PiecewiseBezier, lateral: float = 1.2) -> tuple[np.ndarray, np.ndarray]:
    """Two targets in inner segments, pushed sideways in opposite directions (a swerve)."""
    bp = traj.breakpoints
    times = np.array([0.5 * (bp[2] + bp[3]), 0.5 * (bp[3] + bp[4])])
    targets = traj(times) + np.array([[0.0, lateral], [0.0, -lateral]])
    return times, targets


def dense_times(traj: PiecewiseBezier, per_segment: int = 600) -> np.ndarray:
    """Uniform samples in every segment, breakpoints included."""
    bp = traj.breakpoints
    u = np.linspace(0.0, 1.0, per_segment)
    return np.unique(np.concatenate([a + (b - a) * u for a, b in itertools.pairwise(bp)]))


def max_speed(traj: PiecewiseBezier, norm: float = 2) -> float:
    """``max_t ||α'(t)||`` on dense samples (joints sampled from both sides)."""
    return float(
        max(
            np.linalg.norm(traj.derivative(1)(_side(traj, s)), ord=norm, axis=1).max()
            for s in (0, 1)
        )
    )


def max_acceleration(traj: PiecewiseBezier, norm: float = 2) -> float:
    """``max_t ||α''(t)||`` on dense samples (joints sampled from both sides)."""
    return float(
        max(
            np.linalg.norm(traj.derivative(2)(_side(traj, s)), ord=norm, axis=1).max()
            for s in (0, 1)
        )
    )


def _side(traj: PiecewiseBezier, side: int, per_segment: int = 600) -> np.ndarray:
    """Dense times with joints nudged into the left (0) or right (1) segment."""
    bp = traj.breakpoints
    eps = 1e-9 * traj.durations.min()
    u = np.linspace(0.0, 1.0, per_segment)
    pieces = []
    for a, b in itertools.pairwise(bp):
        t = a + (b - a) * u
        t[0] += eps if side else 0.0
        t[-1] -= 0.0 if side else eps
        pieces.append(t)
    return np.clip(np.concatenate(pieces), bp[0], bp[-1])


def max_curvature(traj: PiecewiseBezier) -> float:
    """``max_t |κ(t)|`` from the core's 2D curvature on dense samples (both joint sides)."""
    return float(max(np.abs(traj.curvature(_side(traj, s))).max() for s in (0, 1)))


def polyline_length(traj: PiecewiseBezier, num: int = 40_000) -> float:
    """Length of a dense inscribed polyline (a lower bound that converges to the arc length)."""
    pts = traj(np.linspace(traj.t0, traj.tf, num))
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def test_gentle_problem_leaves_freedom_for_inequalities() -> None:
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    lay = DeformationLayout(traj.breakpoints, times, traj.degree)
    # fewer equality rows than unknowns per coordinate: the cost chooses among many curves
    assert lay.A.shape[0] < lay.n_control
    assert np.linalg.matrix_rank(lay.A.toarray()) == lay.A.shape[0]


def test_measurements_are_consistent_on_a_straight_line() -> None:
    line = PiecewiseBezier.line([0.0, 0.0], [6.0, 8.0], 0.0, 5.0, k=3, degree=3)
    assert abs(polyline_length(line) - 10.0) < 1e-9
    assert abs(max_speed(line) - 2.0) < 1e-12
    assert max_acceleration(line) < 1e-9
    assert max_curvature(line) < 1e-9


def test_swerve_without_plugins_passes_through_the_targets() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    res = deform(traj, times, targets, CONIC)
    np.testing.assert_allclose(res.trajectory(times), targets, atol=1e-7)
