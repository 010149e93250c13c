"""The paper's worked examples as ready-made problems (used by the demo, notebooks, benchmarks)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .trajectory import PiecewiseBezier

__all__ = ["Example", "fig2_example", "fig3_example"]


@dataclass(frozen=True)
class Example:
    """A trajectory, its target times and targets.

    Attributes
    ----------
    trajectory : PiecewiseBezier
    target_times : ndarray, shape (m,) [s]
    targets : ndarray, shape (m, 2) [m]
    description : str
    obstacles : tuple of (ndarray (2,), float)
        The obstacles whose repulsion made the field, as ``(centre [m], radius [m])``; drawn
        by :func:`btd_qp.plotting.plot_deformation` (``obstacles=example.obstacles``).
    """

    trajectory: PiecewiseBezier
    target_times: NDArray[np.float64]
    targets: NDArray[np.float64]
    description: str
    obstacles: tuple[tuple[NDArray[np.float64], float], ...] = field(default=())

    @property
    def vectors(self) -> NDArray[np.float64]:
        """The field of vectors ``T_j − α(t_j)``, shape (m, 2) [m]."""
        return self.targets - self.trajectory(self.target_times)


def fig3_example(speed: float = 0.5) -> Example:
    """Section V / Fig. 3: 8 predicted points on a straight line, ``T = 2 s``, ``T_h = 14 s``.

    The field is the repulsion of an obstacle (a disc of radius 0.4 m centred 0.6 m below
    the line, where the robot is at ``t = 8 s``): vectors push the trajectory away from it,
    largest near the obstacle, zero at the current instant (the start stays where the robot
    is). The obstacle is in :attr:`Example.obstacles`.
    """
    times = np.arange(8) * 2.0
    points = np.c_[speed * times, np.zeros(8)]
    traj = PiecewiseBezier.through_points(points, times)
    tt = traj.fig3_target_times()
    obstacle = np.array([speed * 8.0, -0.6])
    rel = traj(tt) - obstacle
    dist = np.linalg.norm(rel, axis=1)
    push = 1.2 * np.exp(-((dist / 2.0) ** 2))[:, None] * rel / dist[:, None]
    push[0] = 0.0
    return Example(
        traj,
        tt,
        traj(tt) + push,
        "Fig. 3: straight prediction, obstacle near t = 8 s",
        obstacles=((obstacle, 0.4),),
    )


def fig2_example() -> Example:
    """Fig. 2-style: a curved initial trajectory of 8 quadratic segments and a field of vectors.

    The start and end poses (positions and velocities) are kept: the first and last vectors
    are zero and eq. (8) preserves the end velocities.
    """
    times = np.arange(8) * 2.0
    angle = np.linspace(0.0, 0.75 * np.pi, 8)
    points = np.c_[6.0 * np.sin(angle), 6.0 * (1 - np.cos(angle))]
    traj = PiecewiseBezier.through_points(points, times)
    tt = traj.fig3_target_times()
    normal = np.c_[-np.sin(angle), np.cos(angle)]
    magnitude = np.array([0.0, 0.4, 0.9, 1.2, 1.0, 0.5, 0.3, 0.0])
    return Example(
        traj,
        tt,
        traj(tt) + magnitude[:, None] * normal,
        "Fig. 2: curved trajectory, 8 segments, start/end pose kept",
    )
