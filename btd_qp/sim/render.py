"""Pictures of a run: a Fig. 4-style snapshot sheet (PNG) and an animation (GIF or MP4).

Like the paper's Fig. 4, each snapshot shows the room, the obstacles (yellow) with the
uncertainty circles of their predicted positions, the robot (blue) with its uncertainty,
the path executed so far, the PFP prediction of the robot (the start points ``S_j``), the
targets ``T_j`` and the planned — for BTD-PFP deformed — Bézier trajectory, and the goals.
The sheet pairs every overview with a detail view around the robot (Fig. 4's right column).

Only matplotlib's object API is used (``Figure`` + Agg canvas, no ``pyplot``), so rendering
works in worker processes and without a display. The animation is written with
:class:`matplotlib.animation.PillowWriter` (GIF, always available) or, for ``.mp4``, with
``FFMpegWriter`` when an ``ffmpeg`` executable exists (:func:`ffmpeg_available`).
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle

from ..exceptions import ConfigurationError
from .loop import SimulationRun

__all__ = [
    "animate",
    "choose_instants",
    "draw_state",
    "ffmpeg_available",
    "snapshot_sheet",
]

ROBOT = "#1f5fbf"
OBSTACLE = "#f2c200"
OBSTACLE_EDGE = "#9a7b00"
PLAN = "#d62728"
PREDICTION = "#2ca02c"
PATH = "#1f5fbf"
GOAL = "#7b2cbf"


def ffmpeg_available() -> bool:
    """Whether matplotlib can write MP4 here (an ``ffmpeg`` executable is on the path)."""
    return shutil.which("ffmpeg") is not None and FFMpegWriter.isAvailable()


def _sigma(cov: np.ndarray) -> float:
    """Square root of the largest eigenvalue of a 2×2 covariance [m]."""
    return float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (cov + cov.T))[-1], 0.0)))


def choose_instants(run: SimulationRun, count: int = 4) -> list[int]:
    """Pick ``count`` planner cycles worth showing.

    The cycle whose targets moved farthest from the prediction (the strongest avoidance
    manoeuvre), the first cycle after each goal, and evenly spaced others fill the sheet.

    Returns
    -------
    list of int
        Sorted cycle indices (``< len(run.plans)``).
    """
    if count < 1:
        raise ConfigurationError(f"count must be >= 1, got {count!r}")
    k_max = len(run.plans)
    if k_max == 0:
        return [0]
    chosen: list[int] = []
    deformation = np.array([p.deformation for p in run.plans])
    if deformation.max() > 0:
        chosen.append(int(deformation.argmax()))
    for t_goal in run.goal_times[:-1]:
        k = int(np.searchsorted(run.times, t_goal)) + 5
        if k < k_max:
            chosen.append(k)
    for k in np.linspace(0, k_max - 1, count + 2)[1:-1].astype(int):
        if len(set(chosen)) >= count:
            break
        chosen.append(int(k))
    unique = sorted(set(chosen))
    while len(unique) > count:  # drop the evenly spaced ones first
        unique.remove(unique[-1] if unique[-1] != chosen[0] else unique[-2])
    return unique


def _room(ax: Axes, run: SimulationRun) -> None:
    s = run.scenario
    ax.add_patch(Rectangle((0, 0), s.width, s.height, fill=False, lw=2.5, ec="black", zorder=1))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.4, alpha=0.4)


def draw_state(
    ax: Axes,
    run: SimulationRun,
    k: int,
    *,
    k_sigma: float = 2.0,
    show_prediction: bool = True,
) -> list[Artist]:
    """Draw the world at instant ``k`` of ``run`` on ``ax``.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        Target axes (the room, labels and aspect are set).
    run : SimulationRun
        A recorded run (``simulate(..., record=True)``).
    k : int
        Instant index, ``0 <= k < len(run.times)``; the plan of cycle ``k`` is drawn when it
        exists.
    k_sigma : float
        Standard deviations of the drawn uncertainty circles.
    show_prediction : bool
        Draw the predicted obstacles and robot and the planned trajectory.

    Returns
    -------
    list
        The artists added (for animations).
    """
    s = run.scenario
    if not 0 <= k < len(run.times):
        raise ConfigurationError(f"instant {k} is outside the run (0 … {len(run.times) - 1})")
    artists: list[Artist] = []
    _room(ax, run)
    # Goals
    for j, g in enumerate(s.goals):
        reached = j < len([t for t in run.goal_times if t <= run.times[k] + 1e-9])
        artists += ax.plot(
            *g,
            marker="*",
            ms=16,
            color=GOAL,
            mec="black",
            mew=0.6,
            alpha=0.45 if reached else 1.0,
            zorder=6,
            ls="none",
        )
        artists.append(
            ax.annotate(
                f"goal {j + 1}",
                g,
                xytext=(6, 6),
                textcoords="offset points",
                fontsize=8,
                color=GOAL,
                zorder=6,
            )
        )
    plan = run.plans[k] if k < len(run.plans) else None
    # Obstacles: disc, predicted centres and uncertainty circles
    for i in range(s.n_obstacles):
        c = run.obstacle_paths[k, i]
        r = float(s.obstacle_radii[i])
        artists.append(ax.add_patch(Circle(c, r, fc=OBSTACLE, ec=OBSTACLE_EDGE, lw=1, zorder=4)))
        if plan is not None and show_prediction:
            pred = plan.predicted_obstacles[i]
            artists += ax.plot(
                pred[:, 0], pred[:, 1], ".-", color=OBSTACLE_EDGE, lw=0.7, ms=3, alpha=0.8, zorder=3
            )
            # About eight circles per obstacle, whatever the number of predicted instants.
            every = max(1, pred.shape[0] // 8)
            for j in range(0, pred.shape[0], every):
                rad = r + k_sigma * _sigma(plan.predicted_obstacle_cov[i, j])
                artists.append(
                    ax.add_patch(
                        Circle(
                            pred[j],
                            rad,
                            fill=False,
                            ec=OBSTACLE_EDGE,
                            lw=0.6,
                            ls="--",
                            alpha=max(0.15, 0.7 - 0.08 * j / every),
                            zorder=3,
                        )
                    )
                )
        elif run.obstacle_covariances.shape[0] > k:
            rad = r + k_sigma * _sigma(run.obstacle_covariances[k, i, :2, :2])
            artists.append(
                ax.add_patch(
                    Circle(c, rad, fill=False, ec=OBSTACLE_EDGE, lw=0.6, ls="--", zorder=3)
                )
            )
    # Executed path and robot
    path = run.robot_path[: k + 1]
    artists += ax.plot(path[:, 0], path[:, 1], "-", color=PATH, lw=1.2, alpha=0.6, zorder=5)
    p = run.robot_path[k]
    artists.append(ax.add_patch(Circle(p, s.robot_radius, fc=ROBOT, ec="black", lw=0.6, zorder=7)))
    if run.robot_covariances.shape[0] > k:
        rad = s.robot_radius + k_sigma * _sigma(run.robot_covariances[k, :2, :2])
        artists.append(
            ax.add_patch(Circle(p, rad, fill=False, ec=ROBOT, lw=0.7, ls="--", zorder=7))
        )
    if plan is not None and show_prediction:
        sp = plan.predicted_robot
        artists += ax.plot(
            sp[:, 0], sp[:, 1], "o:", color=PREDICTION, ms=4, mfc="white", lw=1.0, zorder=8
        )
        moved = np.hypot(*(plan.targets - sp).T) > 1e-6
        if moved.any():
            artists += ax.plot(
                plan.targets[moved, 0], plan.targets[moved, 1], "x", color=PLAN, ms=5, zorder=8
            )
        tp = plan.trajectory_points
        artists += ax.plot(tp[:, 0], tp[:, 1], "-", color=PLAN, lw=1.6, zorder=8)
        for j in range(1, sp.shape[0], max(1, sp.shape[0] // 8)):
            rad = k_sigma * _sigma(plan.predicted_robot_cov[j])
            artists.append(
                ax.add_patch(
                    Circle(
                        sp[j], rad, fill=False, ec=PREDICTION, lw=0.5, ls=":", alpha=0.5, zorder=2
                    )
                )
            )
    return artists


def _legend_handles(run: SimulationRun) -> list[Line2D]:
    deformed = run.planner_name == "btd-pfp"
    return [
        Line2D([], [], marker="o", color=ROBOT, ls="none", ms=8, label="robot"),
        Line2D(
            [],
            [],
            marker="o",
            color=OBSTACLE,
            mec=OBSTACLE_EDGE,
            ls="none",
            ms=10,
            label="obstacle",
        ),
        Line2D([], [], color=OBSTACLE_EDGE, ls="--", lw=0.8, label="k·σ uncertainty"),
        Line2D([], [], color=OBSTACLE_EDGE, marker=".", lw=0.7, label="predicted obstacle"),
        Line2D([], [], color=PREDICTION, marker="o", mfc="white", ls=":", label="PFP prediction"),
        Line2D([], [], color=PLAN, marker="x", ls="none", label="BTD target points"),
        Line2D(
            [],
            [],
            color=PLAN,
            lw=1.6,
            label="deformed Bézier trajectory (BTD)" if deformed else "planned trajectory",
        ),
        Line2D([], [], color=PATH, lw=1.2, alpha=0.6, label="executed path"),
        Line2D([], [], marker="*", color=GOAL, mec="black", ls="none", ms=12, label="goal"),
    ]


def _title(run: SimulationRun, k: int) -> str:
    t = run.times[k]
    gi = min(run.goal_index_at(k), run.scenario.goals.shape[0] - 1)
    gap = run.gaps[k]
    return f"t = {t:.1f} s   heading to goal {gi + 1}   clearance {gap:.2f} m"


def _require_recorded(run: SimulationRun) -> None:
    if not run.plans:
        raise ConfigurationError("the run was not recorded (simulate(..., record=True))")


def _draw_whole_room(ax: Axes, run: SimulationRun, k: int, k_sigma: float) -> list[Artist]:
    """:func:`draw_state` at instant ``k``, the view fitted to the whole room (0.5 m margin)."""
    s = run.scenario
    artists = draw_state(ax, run, k, k_sigma=k_sigma)
    ax.set_xlim(-0.5, s.width + 0.5)
    ax.set_ylim(-0.5, s.height + 0.5)
    return artists


def snapshot_sheet(
    run: SimulationRun,
    path: str | Path,
    instants: Sequence[int] | None = None,
    *,
    count: int = 4,
    detail_half_width: float = 4.0,
    k_sigma: float = 2.0,
    dpi: int = 110,
) -> Path:
    """Write a Fig. 4-style sheet: one row per instant, overview left, detail right.

    Parameters
    ----------
    run : SimulationRun
        A recorded run.
    path : str or Path
        Output PNG.
    instants : sequence of int, optional
        Cycle indices; default :func:`choose_instants` (``count`` of them).
    count : int
        Number of rows when ``instants`` is not given.
    detail_half_width : float
        Half the side of the detail view around the robot [m].
    k_sigma : float
        Standard deviations of the uncertainty circles.
    dpi : int
        Resolution.

    Returns
    -------
    Path
        The written file.
    """
    _require_recorded(run)
    ks = list(instants) if instants is not None else choose_instants(run, count)
    rows = len(ks)
    fig = Figure(figsize=(12, 5.6 * rows + 1.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, 2, squeeze=False, gridspec_kw={"width_ratios": [1, 1]})
    for row, k in enumerate(ks):
        overview, detail = axes[row]
        _draw_whole_room(overview, run, k, k_sigma)
        overview.set_title(_title(run, k), fontsize=10)
        draw_state(detail, run, k, k_sigma=k_sigma)
        cx, cy = run.robot_path[k]
        detail.set_xlim(cx - detail_half_width, cx + detail_half_width)
        detail.set_ylim(cy - detail_half_width, cy + detail_half_width)
        detail.set_title(f"detail around the robot, t = {run.times[k]:.1f} s", fontsize=10)
        overview.add_patch(
            Rectangle(
                (cx - detail_half_width, cy - detail_half_width),
                2 * detail_half_width,
                2 * detail_half_width,
                fill=False,
                ec="0.4",
                lw=0.8,
                ls="-.",
                zorder=9,
            )
        )
    m = run.metrics()
    outcome = (
        f"reached {m.goals_reached}/{m.n_goals} goals"
        + (f" at {m.goal_times.replace(';', ' s, ')} s" if m.goal_times else "")
        + (f"; collision with {m.collision_with} at {m.collision_time:.1f} s" if m.collided else "")
    )
    fig.suptitle(
        f"{run.planner_name}: {outcome}; min clearance {m.min_clearance:.2f} m",
        fontsize=13,
    )
    fig.legend(handles=_legend_handles(run), loc="lower center", ncol=5, fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0.9 / (5.6 * rows + 1.2) + 0.01, 1, 1 - 0.5 / (5.6 * rows + 1.2)))
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    return out


def animate(
    run: SimulationRun,
    path: str | Path,
    *,
    fps: int = 10,
    stride: int = 2,
    k_sigma: float = 2.0,
    dpi: int = 80,
) -> Path:
    """Write an animation of the whole run.

    Parameters
    ----------
    run : SimulationRun
        A recorded run.
    path : str or Path
        Output file; ``.gif`` (PillowWriter) or ``.mp4`` (needs ffmpeg).
    fps : int
        Frames per second of the file.
    stride : int
        Draw every ``stride``-th instant (``stride · dt · fps`` is the speed-up over real
        time; the defaults give 2× with ``dt = 0.1 s``).
    k_sigma : float
        Standard deviations of the uncertainty circles.
    dpi : int
        Resolution.

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    ConfigurationError
        Unknown suffix, or ``.mp4`` without ffmpeg.
    """
    out = Path(path)
    suffix = out.suffix.lower()
    if suffix == ".gif":
        writer: PillowWriter | FFMpegWriter = PillowWriter(fps=fps)
    elif suffix == ".mp4":
        if not ffmpeg_available():
            raise ConfigurationError("writing .mp4 needs ffmpeg on the PATH; use a .gif path")
        writer = FFMpegWriter(fps=fps)
    else:
        raise ConfigurationError(f"animation path must end in .gif or .mp4, got {out.name!r}")
    _require_recorded(run)
    if stride < 1:
        raise ConfigurationError(f"stride must be >= 1, got {stride!r}")
    frames = list(range(0, len(run.times), stride))
    if frames[-1] != len(run.times) - 1:
        frames.append(len(run.times) - 1)
    fig = Figure(figsize=(7.2, 7.5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    fig.legend(handles=_legend_handles(run), loc="lower center", ncol=3, fontsize=7, frameon=False)
    fig.subplots_adjust(left=0.09, right=0.97, top=0.94, bottom=0.17)

    def update(k: int) -> list[Artist]:
        ax.clear()
        artists = _draw_whole_room(ax, run, k, k_sigma)
        ax.set_title(f"{run.planner_name}   " + _title(run, k), fontsize=9)
        return artists

    anim = FuncAnimation(fig, update, frames=frames, blit=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    anim.save(str(out), writer=writer, dpi=dpi)
    return out
