"""A Fig. 3-like picture of one plan (leaf module: matplotlib is imported on first use)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ..exceptions import InvalidInputError
from .fields import _uncertainty_radius

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes

    from .planner import Plan

__all__ = ["plot_plan"]


def plot_plan(
    plan: Plan,
    ax: Axes | None = None,
    *,
    obstacle_instants: str = "all",
    legend: bool = True,
    title: str | None = None,
) -> Axes:
    """Draw a plan like the paper's Fig. 3, plus the obstacles and their uncertainties.

    Drawn: the predicted robot points ``S_j`` and the straight segments between them; the
    field of vectors ``Δ_j`` at ``S_j`` (arrows to the targets ``T_j``); the planned
    (deformed) trajectory; each obstacle's predicted centres, its disc at ``t_now`` and its
    ``k_σ`` uncertainty circles (radius ``r + k_σ·sqrt(λ_max)``) at the predicted instants,
    fading along the horizon; the robot's disc and the goal.

    Parameters
    ----------
    plan : Plan
        Output of :meth:`BTDPFPPlanner.plan` or :meth:`PFPPlanner.plan`.
    ax : matplotlib Axes, optional
        Where to draw; a new figure when ``None``.
    obstacle_instants : {"all", "now"}
        Draw the obstacles' uncertainty circles at every predicted instant or only now.
    legend : bool
        Add a legend.
    title : str, optional
        Axes title (default: planner name, time and cycle time).

    Returns
    -------
    matplotlib Axes
    """
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    if ax is None:
        _, ax = plt.subplots(figsize=(8, 5))
    if obstacle_instants not in ("all", "now"):
        raise InvalidInputError(
            f"obstacle_instants must be 'all' or 'now', got {obstacle_instants!r}"
        )

    S = plan.predicted_robot
    m = S.shape[0]
    n_obs = plan.num_obstacles
    ks = plan.k_sigma

    # obstacles: centres along the horizon, disc now, uncertainty circles fading with j
    obs_sigma = _uncertainty_radius(plan.predicted_obstacle_cov, ks) if n_obs else None
    instants = range(m) if obstacle_instants == "all" else range(1)
    for i in range(n_obs):
        path = plan.predicted_obstacles[i]
        r = float(plan.obstacle_radii[i])
        ax.plot(*path.T, ":", color="tab:orange", lw=1.0, zorder=1)
        ax.add_patch(
            Circle(path[0], r, facecolor="gold", edgecolor="tab:orange", alpha=0.9, zorder=2)
        )
        for j in instants:
            alpha = 0.9 - 0.7 * j / max(m - 1, 1)
            ax.add_patch(
                Circle(
                    path[j],
                    r + float(obs_sigma[i, j]),  # type: ignore[index]
                    fill=False,
                    ls="--",
                    lw=0.8,
                    edgecolor="tab:orange",
                    alpha=alpha,
                    zorder=2,
                )
            )
        ax.plot(*path.T, ".", color="tab:orange", ms=4, zorder=3)

    # robot now, with its uncertainty at the end of the horizon
    rob_sigma = _uncertainty_radius(plan.predicted_robot_cov, ks)
    ax.add_patch(
        Circle(
            S[0], plan.robot_radius, facecolor="tab:blue", alpha=0.5, edgecolor="tab:blue", zorder=4
        )
    )
    for j in (0, m - 1):
        ax.add_patch(
            Circle(
                S[j],
                plan.robot_radius + float(rob_sigma[j]),
                fill=False,
                ls="--",
                lw=0.8,
                edgecolor="tab:blue",
                alpha=0.6,
                zorder=4,
            )
        )

    # predicted line, field of vectors, targets, planned trajectory
    ax.plot(*S.T, "-o", color="0.35", ms=4, lw=1.2, label="predicted $S_j$", zorder=5)
    d = plan.targets - S
    if np.abs(d).max(initial=0.0) > 0.0:
        ax.quiver(
            S[:, 0],
            S[:, 1],
            d[:, 0],
            d[:, 1],
            angles="xy",
            scale_units="xy",
            scale=1.0,
            color="tab:red",
            width=0.004,
            label="field $\\Delta_j$",
            zorder=6,
        )
        ax.plot(
            *plan.targets.T,
            "x",
            color="tab:red",
            ms=6,
            label="targets $T_j$",
            zorder=6,
        )
    _, pts = plan.trajectory.sample(300)
    ax.plot(
        *pts.T,
        "--",
        color="tab:green",
        lw=2.0,
        label=f"{plan.planner} trajectory",
        zorder=7,
    )
    ax.plot(*plan.goal, marker="*", color="k", ms=12, ls="none", label="goal", zorder=8)

    # frame the plan (robot, targets, trajectory, goal, obstacles now); far predictions clip
    core = [S, plan.targets, pts, plan.goal[None]]
    if n_obs:
        core.append(plan.predicted_obstacles[:, 0])
    box = np.concatenate(core)
    lo, hi = box.min(axis=0), box.max(axis=0)
    margin = 0.15 * float(np.max(hi - lo)) + 1.0
    ax.set_xlim(lo[0] - margin, hi[0] + margin)
    ax.set_ylim(lo[1] - margin, hi[1] + margin)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.3, alpha=0.5)
    if title is None:
        horizon = plan.predicted_times[-1] - plan.t_now
        title = (
            f"{plan.planner}: t = {plan.t_now:g} s, horizon {horizon:g} s, "
            f"{n_obs} obstacle(s), cycle {plan.cycle_time * 1e3:.2f} ms"
        )
    ax.set_title(title, fontsize=10)
    if legend:
        from matplotlib.lines import Line2D

        handles: list[Any]
        handles, labels = ax.get_legend_handles_labels()
        if n_obs:
            handles += [
                Line2D([], [], marker="o", ls="none", mfc="gold", mec="tab:orange", ms=9),
                Line2D([], [], ls="--", color="tab:orange", lw=0.8),
            ]
            labels += ["obstacle now", f"r + {ks:g}σ along the horizon"]
        ax.legend(handles, labels, loc="best", fontsize=8)
    return ax
