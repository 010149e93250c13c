"""Matplotlib helpers for BTD results (a leaf module: nothing in the core imports it)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from .exceptions import InvalidInputError
from .trajectory import PiecewiseBezier

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = ["plot_deformation"]


def plot_deformation(
    original: PiecewiseBezier,
    deformed: PiecewiseBezier,
    target_times: ArrayLike,
    targets: ArrayLike,
    *,
    ax: Axes | None = None,
    title: str | None = None,
    show_control_points: bool = True,
    obstacles: Sequence[tuple[ArrayLike, float]] = (),
) -> Axes:
    """Original and deformed 2D trajectories with the field of vectors (paper, Figs. 2–3).

    Parameters
    ----------
    original, deformed : PiecewiseBezier
        2D trajectories on the same horizon.
    target_times : array_like, shape (m,) [s]
    targets : array_like, shape (m, 2) [m]
        Target points; vectors are drawn from ``original(t_j)`` to ``T_j``.
    ax : matplotlib Axes, optional
    title : str, optional
    show_control_points : bool
        Draw the deformed control polygon.
    obstacles : sequence of (array_like (2,), float)
        Obstacles to draw as discs, ``(centre [m], radius [m])`` (e.g. ``example.obstacles``
        of :func:`btd_qp.examples.fig3_example`).

    Returns
    -------
    matplotlib Axes

    Raises
    ------
    InvalidInputError
        A trajectory that is not 2D.
    """
    for name, traj in (("original", original), ("deformed", deformed)):
        if traj.dim != 2:
            raise InvalidInputError(
                f"plot_deformation draws 2D trajectories; {name} has d = {traj.dim}"
            )
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    if ax is None:
        _, ax = plt.subplots(figsize=(7, 4))
    tt = np.asarray(target_times, dtype=float)
    tg = np.asarray(targets, dtype=float)
    _, p0 = original.sample(400)
    _, p1 = deformed.sample(400)
    for i, (centre, radius) in enumerate(obstacles):
        ax.add_patch(
            Circle(
                tuple(np.asarray(centre, dtype=float)),
                float(radius),
                fc="#f2c200",
                ec="#9a7b00",
                lw=1.0,
                zorder=1,
                label="obstacle" if i == 0 else None,
            )
        )
    ax.plot(*p0.T, "-", color="0.45", lw=1.5, label="original trajectory")
    ax.plot(*p1.T, "--", color="C0", lw=2, label="deformed trajectory")
    start = original(tt)
    ax.quiver(
        start[:, 0],
        start[:, 1],
        tg[:, 0] - start[:, 0],
        tg[:, 1] - start[:, 1],
        angles="xy",
        scale_units="xy",
        scale=1,
        color="C3",
        units="inches",  # the same arrow width on panels of any size
        width=0.022,
        label="field of vectors",
    )
    ax.plot(*tg.T, "o", color="C3", ms=4, label="targets $T_j$")
    joints = deformed(deformed.breakpoints)
    ax.plot(*joints.T, "|", color="C0", ms=10, mew=1.5, label="joints")
    if show_control_points:
        cp = deformed.control_points.reshape(-1, 2)
        ax.plot(
            *cp.T,
            ":",
            color="C0",
            alpha=0.35,
            marker=".",
            ms=4,
            label="deformed control points",
        )
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="best")
    return ax
