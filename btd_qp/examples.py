"""The paper's worked examples as ready-made problems (used by the demo, notebooks, benchmarks)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_float_array, strictly_increasing
from .bernstein import bernstein_basis
from .exceptions import InvalidInputError
from .trajectory import PiecewiseBezier

__all__ = ["Example", "fig2_example", "fig3_example", "polynomial_path", "smoothness_example"]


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


def polynomial_path(waypoints: ArrayLike, times: ArrayLike, degree: int = 7) -> PiecewiseBezier:
    """One polynomial through the waypoints, cut into Bézier segments at ``times`` (C∞).

    The interpolating polynomial of degree ``p − 1`` through ``p`` waypoints, evaluated on
    each interval ``[t_l, t_{l+1}]`` and written exactly as a Bézier segment of ``degree``
    (interpolation at ``degree + 1`` equally spaced parameters), so every derivative is
    continuous at the joints.

    Parameters
    ----------
    waypoints : array_like, shape (p, d) [m]
    times : array_like, shape (p,) [s]
        Strictly increasing; they are also the breakpoints (``k = p − 1`` segments).
    degree : int
        Bézier degree, at least ``p − 1`` (default 7).

    Returns
    -------
    PiecewiseBezier
        ``k = p − 1`` segments of ``degree``, ``α(times[j]) = waypoints[j]``.

    Raises
    ------
    InvalidInputError
        Shapes that do not match, fewer than two waypoints, times not increasing, or a
        degree below ``p − 1``.
    """
    pts = as_float_array(waypoints, "waypoints", ndim=2)
    ts = as_float_array(times, "times", ndim=1)
    if ts.shape[0] != pts.shape[0] or ts.shape[0] < 2:
        raise InvalidInputError(
            f"need p >= 2 waypoints and as many times, got {pts.shape[0]} and {ts.shape[0]}"
        )
    strictly_increasing(ts, "times")
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)):
        raise InvalidInputError(f"degree must be an integer, got {degree!r}")
    if degree < ts.shape[0] - 1:
        raise InvalidInputError(
            f"degree {degree} cannot hold the polynomial of degree {ts.shape[0] - 1} "
            f"through {ts.shape[0]} waypoints"
        )
    scale = max(float(np.abs(ts).max()), 1.0)  # a well-conditioned fit in t / scale
    coeffs = np.polynomial.polynomial.polyfit(ts / scale, pts, ts.shape[0] - 1)  # (p, d)
    u = np.linspace(0.0, 1.0, int(degree) + 1)
    basis = bernstein_basis(int(degree), u)  # (n+1, n+1), invertible
    segs = []
    for lo, hi in itertools.pairwise(ts):
        values = np.polynomial.polynomial.polyval((lo + u * (hi - lo)) / scale, coeffs).T
        segs.append(np.linalg.solve(basis, values))
    return PiecewiseBezier(np.array(segs), ts)


def smoothness_example() -> Example:
    """Why BTD needs a smoothness cost with freedom: 4 degree-7 segments, two points moved.

    One polynomial through the waypoints ``(0, 0), (1, 0.6), (2, 0.8), (3, 0.5), (4, 0)`` m
    at ``t = 0 … 4`` s (:func:`polynomial_path`, peak acceleration about 0.55 m/s²); the
    targets move the points at ``t = 1.5`` and ``2.5`` s by 0.5 m in ``y``. The
    minimal-change deformation reaches them with an acceleration spike (about 180 m/s²);
    :class:`~btd_qp.constraints.SmoothnessCost` removes it (docs/design.md, fact 8).
    """
    waypoints = np.array([[0.0, 0.0], [1.0, 0.6], [2.0, 0.8], [3.0, 0.5], [4.0, 0.0]])
    path = polynomial_path(waypoints, np.arange(5.0), degree=7)
    times = np.array([1.5, 2.5])
    return Example(
        path,
        times,
        path(times) + np.array([0.0, 0.5]),
        "Issue 10: 4 segments of degree 7, two interior points moved 0.5 m",
    )
