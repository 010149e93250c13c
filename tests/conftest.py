"""Shared fixtures: the paper's layouts and random problems with freedom."""

from __future__ import annotations

import os

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
os.environ.setdefault("MPLBACKEND", "Agg")

from btd_qp import PiecewiseBezier


@pytest.fixture
def fig3_trajectory() -> PiecewiseBezier:
    """Section V example: 8 predicted points on a straight line, T = 2 s, T_h = 14 s."""
    times = np.arange(8) * 2.0
    points = np.c_[times * 0.5, np.zeros(8)]
    return PiecewiseBezier.through_points(points, times)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20111003)


def random_curve(rng: np.random.Generator, k: int, degree: int, dim: int = 2) -> PiecewiseBezier:
    """A random C1-in-time trajectory: random points smoothed by through_points, elevated."""
    times = np.cumsum(np.r_[0.0, rng.uniform(0.5, 2.5, k - 1)])
    points = np.cumsum(rng.normal(size=(k, dim)), axis=0)
    traj = PiecewiseBezier.through_points(points, times)
    return traj.elevate(degree) if degree > 2 else traj
