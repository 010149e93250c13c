"""Shared fixtures: the paper's layouts and random problems with freedom."""

from __future__ import annotations

import os

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
os.environ.setdefault("MPLBACKEND", "Agg")

from btd_qp import PiecewiseBezier
from btd_qp.pfp import PFPConfig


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


def count_calls(monkeypatch: pytest.MonkeyPatch, owner: object, name: str) -> dict[str, int]:
    """Wrap ``owner.name`` so that each call adds one to the returned ``{"n": calls}``."""
    calls = {"n": 0}
    real = getattr(owner, name)

    def counting(*args, **kwargs):
        calls["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, counting)
    return calls


def continuous_pfp_config(
    *, attraction: bool = True, repulsion: bool = True, **changes: object
) -> PFPConfig:
    """The continuous-field planner the planner tests share: degree-5 segments, the C² start
    from the previous plan, smoothness weight 0.3, displacement time 1 s.

    ``attraction``: the saturated PD attraction (gains 0.5, 1.2; 1.5 m/s, 1.8 N), else none
    (the repulsive field alone). ``repulsion``: a capped field (gain 0.5, 3 N), else the
    defaults. ``changes`` override any field.
    """
    settings: dict[str, object] = {
        "field_evaluation": "continuous",
        "degree": 5,
        "smoothness_weight": 0.3,
        "displacement_time": 1.0,
        "start_state": "previous",
    }
    if attraction:
        settings.update(
            attractive_gain=0.5, damping_gain=1.2, max_speed=1.5, max_attractive_force=1.8
        )
    else:
        settings.update(attractive_gain=0.0, damping_gain=0.0)
    if repulsion:
        settings.update(max_repulsive_force=3.0, repulsive_gain=0.5)
    return PFPConfig(**{**settings, **changes})
