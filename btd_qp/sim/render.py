"""Pictures of a run: a Fig. 4-style snapshot sheet (PNG) and an animation (GIF or MP4).

Like the paper's Fig. 4, each snapshot shows the room, the obstacles (yellow) with the
uncertainty circles of their predicted positions, the robot (blue) with its uncertainty,
the path executed so far, the planner's prediction of the robot (for BTD-PFP the start
points ``S_j``), the targets ``T_j`` and the planned — for BTD-PFP deformed — Bézier
trajectory, and the goals. The sheet pairs every overview with a detail view around the
robot (Fig. 4's right column); its rows are evenly spaced over the whole run by default, or
at given times, so that the sheets of several planners can be laid side by side. Legends
list only what was drawn.

Drawing is done by one scene per axes whose artists are created once and then updated. The
animation draws the static part (room, grid, labels, legend) once and blits the moving part
onto it frame by frame; the GIF frames share one palette, computed once from a sample of
frames. ``tests/test_sim_render.py`` checks the blitted frames against a full redraw.

Only matplotlib's object API is used (``Figure`` + Agg canvas, no ``pyplot``), so rendering
works in worker processes and without a display. MP4 is written by an ``ffmpeg`` executable:
the one bundled with ``imageio-ffmpeg`` when that is installed (the ``video`` extra), else one
on the ``PATH`` (:func:`ffmpeg_available`).
"""

from __future__ import annotations

import contextlib
import shutil
import subprocess
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle
from matplotlib.text import Annotation
from numpy.typing import NDArray
from PIL import Image

from ..exceptions import ConfigurationError
from .loop import SimulationRun

__all__ = [
    "animate",
    "choose_instants",
    "draw_state",
    "ffmpeg_available",
    "instants_at",
    "snapshot_sheet",
    "snapshot_times",
]

ROBOT = "#1f5fbf"
OBSTACLE = "#f2c200"
OBSTACLE_EDGE = "#9a7b00"
PLAN = "#d62728"
PREDICTION = "#2ca02c"
PATH = "#1f5fbf"
GOAL = "#7b2cbf"

#: Uncertainty circles drawn per predicted path (about this many, whatever the horizon).
_CIRCLES_PER_PATH = 8


def _ffmpeg_executable() -> str | None:
    """The ``ffmpeg`` of ``imageio-ffmpeg`` if installed, else one on the ``PATH``, else None."""
    try:
        import imageio_ffmpeg

        return str(imageio_ffmpeg.get_ffmpeg_exe())
    except (ImportError, RuntimeError):
        return shutil.which("ffmpeg")


def ffmpeg_available() -> bool:
    """Whether MP4 can be written here (``imageio-ffmpeg`` or an ``ffmpeg`` on the path)."""
    return _ffmpeg_executable() is not None


def _sigmas(cov: np.ndarray) -> NDArray[np.float64]:
    """Square roots of the largest eigenvalues of 2×2 covariances (..., 2, 2) [m]."""
    a, d = cov[..., 0, 0], cov[..., 1, 1]
    b = 0.5 * (cov[..., 0, 1] + cov[..., 1, 0])
    top = 0.5 * (a + d) + np.hypot(0.5 * (a - d), b)  # closed-form largest eigenvalue
    return np.sqrt(np.maximum(top, 0.0))


def _sigma(cov: np.ndarray) -> float:
    """Square root of the largest eigenvalue of a 2×2 covariance [m]."""
    return float(_sigmas(np.asarray(cov)))


# ---------------------------------------------------------------------- which instants
def choose_instants(run: SimulationRun, count: int = 4) -> list[int]:
    """Pick ``count`` planner cycles worth showing.

    The cycle whose targets moved farthest from the prediction (the strongest avoidance
    manoeuvre), the first cycle after each goal, and evenly spaced others fill the sheet.
    (The snapshot sheet's default is :func:`snapshot_times` instead: evenly spaced over the
    whole run, comparable between planners.)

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


def snapshot_times(duration: float, count: int = 4) -> NDArray[np.float64]:
    """``count`` instants evenly spaced over ``(0, duration]``, the last one at the end [s].

    Give the sheets of several planners the same times (e.g. from the longest run's
    duration) to compare them row by row.

    Parameters
    ----------
    duration : float
        Length of the run(s) [s], > 0.
    count : int
        Number of instants, >= 1.

    Returns
    -------
    ndarray, shape (count,)
        ``duration · (1, 2, …, count) / count`` [s].
    """
    if not (isinstance(count, (int, np.integer)) and count >= 1):
        raise ConfigurationError(f"count must be an integer >= 1, got {count!r}")
    if not (np.isfinite(duration) and duration > 0):
        raise ConfigurationError(f"duration must be finite and > 0 [s], got {duration!r}")
    return float(duration) * np.arange(1, count + 1) / count


def instants_at(run: SimulationRun, times: Sequence[float]) -> list[int]:
    """Instant indices of ``run`` at the given times [s] (the last instant at or before each).

    Times after the end of the run map to its last instant.
    """
    t = np.asarray(times, dtype=float)
    if t.ndim != 1 or not np.isfinite(t).all() or (t < 0).any():
        raise ConfigurationError("snapshot times must be a 1-D sequence of finite times >= 0 [s]")
    dt = run.control_period
    k = np.searchsorted(run.times, t + 1e-6 * dt, side="right") - 1
    return [int(i) for i in np.clip(k, 0, len(run.times) - 1)]


# ---------------------------------------------------------------------- the scene
def _labels(planner_name: str) -> dict[str, str]:
    """Legend labels; the prediction, targets and plan are named after the planner."""
    labels = {
        "robot": "robot",
        "obstacle": "obstacle",
        "uncertainty": "k·σ uncertainty",
        "predicted obstacle": "predicted obstacle",
        "prediction": "predicted robot",
        "targets": "target points",
        "plan": "planned trajectory",
        "path": "executed path",
        "goal": "goal",
        "detail": "detail view (right)",
    }
    if planner_name == "btd-pfp":
        labels |= {
            "prediction": "PFP prediction (BTD start points)",
            "targets": "BTD target points",
            "plan": "deformed Bézier trajectory (BTD)",
        }
    elif planner_name == "pfp":
        labels |= {"prediction": "PFP prediction", "plan": "PFP trajectory (polyline)"}
    elif planner_name == "khatib":
        labels |= {"prediction": "reactive roll-out points", "plan": "reactive roll-out"}
    return labels


def _legend_handles(run: SimulationRun, drawn: set[str]) -> list[Line2D]:
    """Legend entries of the kinds in ``drawn``, in a fixed order."""
    labels = _labels(run.planner_name)
    styles: dict[str, dict[str, object]] = {
        "robot": {"marker": "o", "color": ROBOT, "ls": "none", "ms": 8},
        "obstacle": {
            "marker": "o",
            "color": OBSTACLE,
            "mec": OBSTACLE_EDGE,
            "ls": "none",
            "ms": 10,
        },
        "uncertainty": {"color": OBSTACLE_EDGE, "ls": "--", "lw": 0.8},
        "predicted obstacle": {"color": OBSTACLE_EDGE, "marker": ".", "lw": 0.7},
        "prediction": {"color": PREDICTION, "marker": "o", "mfc": "white", "ls": ":"},
        "targets": {"color": PLAN, "marker": "x", "ls": "none"},
        "plan": {"color": PLAN, "lw": 1.6},
        "path": {"color": PATH, "lw": 1.2, "alpha": 0.6},
        "goal": {"marker": "*", "color": GOAL, "mec": "black", "ls": "none", "ms": 12},
        "detail": {"color": "0.4", "ls": "-.", "lw": 0.8},
    }
    return [
        Line2D([], [], label=labels[key], **styles[key])  # type: ignore[arg-type]
        for key in styles
        if key in drawn
    ]


class _Scene:
    """The world of one run drawn on one axes: artists made once, updated per instant.

    ``update(k)`` sets every artist to instant ``k`` (hiding what is absent there) and adds
    the kinds drawn to :attr:`drawn`; :meth:`artists` lists the moving artists in drawing
    order (z-order, then creation), which is what a full redraw of the axes would use.
    """

    def __init__(
        self,
        ax: Axes,
        run: SimulationRun,
        *,
        k_sigma: float = 2.0,
        show_prediction: bool = True,
        animated: bool = False,
    ) -> None:
        self.ax, self.run, self.k_sigma = ax, run, float(k_sigma)
        self.show_prediction = bool(show_prediction)
        self.animated = bool(animated)
        self.drawn: set[str] = set()
        self._artists: list[Artist] = []
        s = run.scenario
        _room(ax, run)
        self.goal_markers: list[Line2D] = []
        self.goal_labels: list[Annotation] = []
        for j, g in enumerate(s.goals):
            (marker,) = ax.plot(
                *g, marker="*", ms=16, color=GOAL, mec="black", mew=0.6, zorder=6, ls="none"
            )
            label = ax.annotate(
                f"goal {j + 1}",
                tuple(g),
                xytext=(6, 6),
                textcoords="offset points",
                fontsize=8,
                color=GOAL,
                zorder=6,
            )
            self.goal_markers.append(self._own(marker))
            self.goal_labels.append(self._own(label))
        n = s.n_obstacles
        self.discs: list[Circle] = []
        self.obstacle_paths: list[Line2D] = []
        for i in range(n):
            r = float(s.obstacle_radii[i])
            self.discs.append(
                self._patch(Circle((0, 0), r, fc=OBSTACLE, ec=OBSTACLE_EDGE, lw=1, zorder=4))
            )
            (line,) = ax.plot([], [], ".-", color=OBSTACLE_EDGE, lw=0.7, ms=3, alpha=0.8, zorder=3)
            self.obstacle_paths.append(self._own(line))
        # every uncertainty circle of the obstacles in one collection (one draw call)
        self.obstacle_circles = self._collection(OBSTACLE_EDGE, 0.6, "--", 3)
        (self.path,) = ax.plot([], [], "-", color=PATH, lw=1.2, alpha=0.6, zorder=5)
        self._own(self.path)
        self.robot = self._patch(
            Circle((0, 0), s.robot_radius, fc=ROBOT, ec="black", lw=0.6, zorder=7)
        )
        self.robot_sigma = self._patch(
            Circle((0, 0), s.robot_radius, fill=False, ec=ROBOT, lw=0.7, ls="--", zorder=7)
        )
        (self.prediction,) = ax.plot(
            [], [], "o:", color=PREDICTION, ms=4, mfc="white", lw=1.0, zorder=8
        )
        (self.targets,) = ax.plot([], [], "x", color=PLAN, ms=5, zorder=8)
        (self.plan,) = ax.plot([], [], "-", color=PLAN, lw=1.6, zorder=8)
        for a in (self.prediction, self.targets, self.plan):
            self._own(a)
        self.prediction_circles = self._collection(PREDICTION, 0.5, ":", 2)

    # -------------------------------------------------------------- bookkeeping
    def _own(self, artist: Artist) -> Artist:
        artist.set_animated(self.animated)
        self._artists.append(artist)
        return artist

    def _patch(self, patch: Circle) -> Circle:
        self.ax.add_patch(patch)
        self._own(patch)
        return patch

    def _collection(self, colour: str, lw: float, ls: str, zorder: float) -> EllipseCollection:
        """An empty collection of circles in data units (radii set per instant)."""
        coll = EllipseCollection(
            [],
            [],
            [],
            units="xy",
            offsets=np.zeros((0, 2)),
            offset_transform=self.ax.transData,
            facecolors="none",
            edgecolors=colour,
            linewidths=lw,
            linestyles=ls,
            zorder=zorder,
        )
        self.ax.add_collection(coll, autolim=False)
        self._own(coll)
        return coll

    @staticmethod
    def _set_circles(
        coll: EllipseCollection,
        centres: NDArray[np.float64],
        radii: NDArray[np.float64],
        colour: str,
        alphas: NDArray[np.float64] | float | None,
    ) -> None:
        n = len(radii)
        coll.set_offsets(np.asarray(centres, dtype=float).reshape(n, 2))
        coll.set_widths(2.0 * np.asarray(radii, dtype=float))
        coll.set_heights(2.0 * np.asarray(radii, dtype=float))
        coll.set_angles(np.zeros(n))
        rgba = np.tile(to_rgba(colour), (n, 1))
        if alphas is not None:
            rgba[:, 3] = alphas
        coll.set_edgecolor(rgba)
        coll.set_visible(n > 0)

    def artists(self) -> list[Artist]:
        """The moving artists in drawing order (z-order, then creation order)."""
        return sorted(self._artists, key=lambda a: a.get_zorder())

    # -------------------------------------------------------------- one instant
    def update(self, k: int) -> list[Artist]:
        """Set every artist to instant ``k``; returns the visible ones."""
        run, s, ks = self.run, self.run.scenario, self.k_sigma
        if not 0 <= k < len(run.times):
            raise ConfigurationError(f"instant {k} is outside the run (0 … {len(run.times) - 1})")
        t = run.times[k]
        reached = sum(1 for tg in run.goal_times if tg <= t + 1e-9)
        for j, (marker, label) in enumerate(zip(self.goal_markers, self.goal_labels, strict=True)):
            marker.set_alpha(0.45 if j < reached else 1.0)
            marker.set_visible(True)
            label.set_visible(True)
        if s.goals.shape[0]:
            self.drawn.add("goal")
        plan = run.plans[k] if (k < len(run.plans) and self.show_prediction) else None
        has_obstacle_cov = run.obstacle_covariances.shape[0] > k
        centres: list[NDArray[np.float64]] = []
        radii: list[NDArray[np.float64]] = []
        alphas: list[NDArray[np.float64]] = []
        for i in range(s.n_obstacles):
            c = run.obstacle_paths[k, i]
            r = float(s.obstacle_radii[i])
            self.discs[i].set_center(c)
            self.discs[i].set_visible(True)
            self.drawn.add("obstacle")
            path_line = self.obstacle_paths[i]
            if plan is not None:
                pred = plan.predicted_obstacles[i]
                cov = plan.predicted_obstacle_cov[i]
                moving = pred.shape[0] > 1 and float(np.ptp(pred, axis=0).max()) > 1e-9
                if moving:  # a planner that predicts: its path and circles along it
                    path_line.set_data(pred[:, 0], pred[:, 1])
                    path_line.set_visible(True)
                    self.drawn.add("predicted obstacle")
                    every = max(1, pred.shape[0] // _CIRCLES_PER_PATH)
                    js = np.arange(0, pred.shape[0], every)
                else:  # obstacles taken as static (Khatib): one circle where they are
                    path_line.set_visible(False)
                    every = 1
                    js = np.arange(min(1, pred.shape[0]))
                centres.append(pred[js])
                radii.append(r + ks * _sigmas(cov[js]))
                alphas.append(np.maximum(0.15, 0.7 - 0.08 * js / every))
            else:
                path_line.set_visible(False)
                if has_obstacle_cov:
                    centres.append(c[None])
                    radii.append(r + ks * _sigmas(run.obstacle_covariances[k, i : i + 1, :2, :2]))
                    alphas.append(np.ones(1))
        if centres:
            self._set_circles(
                self.obstacle_circles,
                np.concatenate(centres),
                np.concatenate(radii),
                OBSTACLE_EDGE,
                np.concatenate(alphas),
            )
            self.drawn.add("uncertainty")
        else:
            self.obstacle_circles.set_visible(False)
        path = run.robot_path[: k + 1]
        self.path.set_data(path[:, 0], path[:, 1])
        self.path.set_visible(True)
        if k > 0:
            self.drawn.add("path")
        p = run.robot_path[k]
        self.robot.set_center(p)
        self.robot.set_visible(True)
        self.drawn.add("robot")
        if run.robot_covariances.shape[0] > k:
            self.robot_sigma.set_center(p)
            self.robot_sigma.set_radius(
                s.robot_radius + ks * _sigma(run.robot_covariances[k, :2, :2])
            )
            self.robot_sigma.set_visible(True)
            self.drawn.add("uncertainty")
        else:
            self.robot_sigma.set_visible(False)
        if plan is not None:
            sp = plan.predicted_robot
            self.prediction.set_data(sp[:, 0], sp[:, 1])
            self.prediction.set_visible(True)
            self.drawn.add("prediction")
            moved = np.hypot(*(plan.targets - sp).T) > 1e-6
            self.targets.set_data(plan.targets[moved, 0], plan.targets[moved, 1])
            self.targets.set_visible(bool(moved.any()))
            if moved.any():
                self.drawn.add("targets")
            tp = plan.trajectory_points
            self.plan.set_data(tp[:, 0], tp[:, 1])
            self.plan.set_visible(True)
            self.drawn.add("plan")
            js = np.arange(1, sp.shape[0], max(1, sp.shape[0] // _CIRCLES_PER_PATH))
            self._set_circles(
                self.prediction_circles,
                sp[js],
                ks * _sigmas(plan.predicted_robot_cov[js]),
                PREDICTION,
                0.5,
            )
        else:
            for a in (self.prediction, self.targets, self.plan, self.prediction_circles):
                a.set_visible(False)
        return [a for a in self.artists() if a.get_visible()]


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
        The artists drawn (visible).
    """
    if not 0 <= k < len(run.times):
        raise ConfigurationError(f"instant {k} is outside the run (0 … {len(run.times) - 1})")
    return _Scene(ax, run, k_sigma=k_sigma, show_prediction=show_prediction).update(k)


def _title(run: SimulationRun, k: int) -> str:
    t = run.times[k]
    gi = run.goal_index_at(k)
    heading = (
        "all goals reached" if gi >= run.scenario.goals.shape[0] else f"heading to goal {gi + 1}"
    )
    return f"t = {t:.1f} s   {heading}   clearance {run.gaps[k]:.2f} m"


def _require_recorded(run: SimulationRun) -> None:
    if not run.plans:
        raise ConfigurationError("the run was not recorded (simulate(..., record=True))")


def _room_limits(ax: Axes, run: SimulationRun, margin: float = 0.5) -> None:
    s = run.scenario
    ax.set_xlim(-margin, s.width + margin)
    ax.set_ylim(-margin, s.height + margin)


# ---------------------------------------------------------------------- the sheet
def snapshot_sheet(
    run: SimulationRun,
    path: str | Path,
    instants: Sequence[int] | None = None,
    *,
    times: Sequence[float] | None = None,
    count: int = 4,
    detail_half_width: float = 4.0,
    k_sigma: float = 2.0,
    dpi: int = 110,
) -> Path:
    """Write a Fig. 4-style sheet: one row per instant, overview left, detail right.

    Each row is the world at one instant as :func:`draw_state` draws it, titled with the
    time, the active goal and the robot's clearance; the dash-dotted square in the overview
    is the detail view on the right, centred on the robot. The sheet's title names the
    planner, its outcome (goals reached and when, a collision) and the smallest clearance;
    one legend below lists what was drawn.

    Parameters
    ----------
    run : SimulationRun
        A recorded run.
    path : str or Path
        Output image; matplotlib picks the format from the suffix (``.png``, ``.pdf``, …).
    instants : sequence of int, optional
        Instant indices to show (overrides ``times``).
    times : sequence of float, optional
        Times to show [s] (:func:`instants_at`; times after the end of the run show its
        end). Pass the same times to the sheets of several planners to compare them row by
        row. Default: ``snapshot_times(run.duration, count)`` (:func:`snapshot_times`) —
        evenly spaced over the whole run, the last row at its end.
    count : int
        Number of rows when neither ``instants`` nor ``times`` is given.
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
    if instants is not None:
        ks = [int(k) for k in instants]
    else:
        ks = instants_at(run, snapshot_times(run.duration, count) if times is None else times)
    if not ks:
        raise ConfigurationError("no instants to draw")
    for k in ks:
        if not 0 <= k < len(run.times):
            raise ConfigurationError(f"instant {k} is outside the run (0 … {len(run.times) - 1})")
    fig = _sheet_figure(run, ks, detail_half_width, k_sigma)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    return out


def _sheet_figure(
    run: SimulationRun, ks: Sequence[int], detail_half_width: float, k_sigma: float
) -> Figure:
    """The snapshot sheet's figure (see :func:`snapshot_sheet`)."""
    s = run.scenario
    # Layout in inches: panels exactly as large as their equal-aspect content.
    panel = 5.0  # width of each panel [in]
    room_h = panel * (s.height + 1.0) / (s.width + 1.0)
    row_h = max(room_h, panel)
    left, gap, right = 0.7, 0.85, 0.2
    title_h, xlabel_h, top, bottom = 0.35, 0.55, 0.55, 0.8
    rows = len(ks)
    fig_w = left + 2 * panel + gap + right
    fig_h = top + rows * (title_h + row_h + xlabel_h) + bottom
    fig = Figure(figsize=(fig_w, fig_h))
    FigureCanvasAgg(fig)
    drawn: set[str] = set()
    for row, k in enumerate(ks):
        y_top = fig_h - top - row * (title_h + row_h + xlabel_h) - title_h
        ov = fig.add_axes((left / fig_w, (y_top - room_h) / fig_h, panel / fig_w, room_h / fig_h))
        de = fig.add_axes(
            ((left + panel + gap) / fig_w, (y_top - panel) / fig_h, panel / fig_w, panel / fig_h)
        )
        overview = _Scene(ov, run, k_sigma=k_sigma)
        overview.update(k)
        _room_limits(ov, run)
        ended = " (end of run)" if k == len(run.times) - 1 and k > 0 else ""
        ov.set_title(_title(run, k) + ended, fontsize=10)
        detail = _Scene(de, run, k_sigma=k_sigma)
        detail.update(k)
        cx, cy = run.robot_path[k]
        de.set_xlim(cx - detail_half_width, cx + detail_half_width)
        de.set_ylim(cy - detail_half_width, cy + detail_half_width)
        de.set_title(f"detail around the robot, t = {run.times[k]:.1f} s", fontsize=10)
        ov.add_patch(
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
        drawn |= overview.drawn | detail.drawn | {"detail"}
    m = run.metrics()
    outcome = (
        f"reached {m.goals_reached}/{m.n_goals} goals"
        + (f" at {m.goal_times.replace(';', ' s, ')} s" if m.goal_times else "")
        + (f"; collision with {m.collision_with} at {m.collision_time:.1f} s" if m.collided else "")
    )
    fig.suptitle(
        f"{run.planner_name}: {outcome}; min clearance {m.min_clearance:.2f} m",
        fontsize=13,
        y=1 - 0.18 / fig_h,
        va="top",
    )
    fig.legend(
        handles=_legend_handles(run, drawn),
        loc="lower center",
        bbox_to_anchor=(0.5, 0.05 / fig_h),
        ncol=5,
        fontsize=9,
        frameon=False,
    )
    return fig


# ---------------------------------------------------------------------- the animation
def _animation_frames(run: SimulationRun, stride: int) -> list[int]:
    frames = list(range(0, len(run.times), stride))
    if frames[-1] != len(run.times) - 1:
        frames.append(len(run.times) - 1)
    return frames


def _animation_layout(
    run: SimulationRun, dpi: int
) -> tuple[tuple[float, float], tuple[float, float, float, float]]:
    """Figure size [in] and axes rectangle (figure fractions) of the animation."""
    s = run.scenario
    axes_w = 5.6  # [in]
    axes_h = axes_w * (s.height + 1.0) / (s.width + 1.0)
    left, right, top, bottom = 0.75, 0.2, 0.4, 1.25
    # whole even pixel sizes (video encoders need even dimensions)
    px_w = 2 * round((left + axes_w + right) * dpi / 2)
    px_h = 2 * round((bottom + axes_h + top) * dpi / 2)
    fig_w, fig_h = px_w / dpi, px_h / dpi
    return (fig_w, fig_h), (left / fig_w, bottom / fig_h, axes_w / fig_w, axes_h / fig_h)


def _animation_figure(
    run: SimulationRun, k_sigma: float, dpi: int, *, animated: bool
) -> tuple[Figure, Axes, _Scene]:
    """The animation's figure (sized in whole, even pixels), axes and scene."""
    figsize, rect = _animation_layout(run, dpi)
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes(rect)
    scene = _Scene(ax, run, k_sigma=k_sigma, animated=animated)
    _room_limits(ax, run)
    ax.set_title(" ", fontsize=9)
    ax.title.set_animated(animated)
    return fig, ax, scene


def _add_animation_legend(fig: Figure, run: SimulationRun, drawn: set[str]) -> None:
    fig.legend(
        handles=_legend_handles(run, drawn),
        loc="lower center",
        ncol=3,
        fontsize=7,
        frameon=False,
        bbox_to_anchor=(0.5, 0.0),
    )


def _rgba(fig: Figure) -> NDArray[np.uint8]:
    """A copy of the canvas, (H, W, 4) uint8 (opaque: alpha is 255)."""
    canvas = fig.canvas
    assert isinstance(canvas, FigureCanvasAgg)
    return np.array(canvas.buffer_rgba(), dtype=np.uint8, copy=True)


def _frame_title(run: SimulationRun, k: int) -> str:
    return f"{run.planner_name}   " + _title(run, k)


def _blitted_frames(
    run: SimulationRun, frames: Sequence[int], k_sigma: float, dpi: int
) -> Iterator[NDArray[np.uint8]]:
    """RGBA frames (H, W, 4): the static part drawn once, the moving artists blitted on it."""
    fig, ax, scene = _animation_figure(run, k_sigma, dpi, animated=True)
    for k in frames:  # cheap (no drawing): learn what will be drawn, for the legend
        scene.update(k)
    _add_animation_legend(fig, run, scene.drawn)
    canvas = fig.canvas
    assert isinstance(canvas, FigureCanvasAgg)
    canvas.draw()  # everything but the animated artists
    background = canvas.copy_from_bbox(fig.bbox)
    for k in frames:
        canvas.restore_region(background)
        scene.update(k)
        ax.title.set_text(_frame_title(run, k))
        for artist in scene.artists():
            if artist.get_visible():
                ax.draw_artist(artist)
        ax.draw_artist(ax.title)
        yield _rgba(fig)


def _packed(rgba: NDArray[np.uint8]) -> NDArray[np.uint32]:
    """RGBA (H, W, 4) pixels as 24-bit integers of their R, G, B bytes (alpha dropped)."""
    words = np.ascontiguousarray(rgba).view(np.uint32)[..., 0]
    return words & np.uint32(0x00FFFFFF) if _LITTLE else words >> np.uint32(8)


def _unpacked(values: NDArray[np.uint32]) -> NDArray[np.int64]:
    """Inverse of :func:`_packed`: (n,) integers to (n, 3) R, G, B."""
    v = values.astype(np.int64)
    if _LITTLE:  # bytes R, G, B, A in memory: R is the low byte
        return np.stack([v & 255, (v >> 8) & 255, (v >> 16) & 255], axis=1)
    return np.stack([(v >> 16) & 255, (v >> 8) & 255, v & 255], axis=1)


_LITTLE = np.little_endian


class _PaletteMapper:
    """Maps RGB frames to indices of one palette: exact colours exactly, others to the nearest.

    (Pillow's own palette conversion works at reduced precision and turns white into 252.)
    A lookup table over the 2^24 colours is filled lazily, so that after the first frames
    a frame costs one gather.
    """

    def __init__(self, palette: Image.Image) -> None:
        table = np.array(palette.getpalette() or [], dtype=np.int64).reshape(-1, 3)[:256]
        self.table = table
        self.lut = np.full(1 << 24, -1, dtype=np.int16)

    def __call__(self, frame: NDArray[np.uint8]) -> Image.Image:
        packed = _packed(frame)
        index = self.lut[packed]
        missing = index < 0
        if missing.any():
            new = np.unique(packed[missing])
            rgb = _unpacked(new)
            dist = ((rgb[:, None, :] - self.table[None]) ** 2).sum(axis=2)
            self.lut[new] = dist.argmin(axis=1).astype(np.int16)
            index = self.lut[packed]
        image = Image.fromarray(index.astype(np.uint8), mode="P")
        image.putpalette(bytes(self.table.astype(np.uint8).ravel()))
        return image


def _shared_palette(
    frames: Sequence[NDArray[np.uint8]], samples: int = 6, exact: int = 96
) -> Image.Image:
    """One 256-colour palette for all GIF frames, from a few frames spread over the run.

    The ``exact`` most frequent colours (the flat fills: background, obstacles, robot, text)
    are kept exactly; median cut of the sample chooses the rest (anti-aliased edges).
    """
    pick = np.unique(np.linspace(0, len(frames) - 1, min(samples, len(frames))).astype(int))
    montage = np.concatenate([frames[i] for i in pick], axis=0)
    values, counts = np.unique(_packed(montage).ravel(), return_counts=True)
    frequent = _unpacked(values[np.argsort(counts, kind="stable")[::-1][:exact]])
    colours = [(int(r) << 16) | (int(g) << 8) | int(b) for r, g, b in frequent]
    cut = Image.fromarray(np.ascontiguousarray(montage[..., :3])).quantize(
        colors=256 - len(colours), method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE
    )
    rgb = cut.getpalette() or []
    seen = set(colours)
    for i in range(0, min(len(rgb), 3 * (256 - len(colours))), 3):
        v = (rgb[i] << 16) | (rgb[i + 1] << 8) | rgb[i + 2]
        if v not in seen:
            seen.add(v)
            colours.append(v)
    colours = colours[:256]
    colours += [colours[-1]] * (256 - len(colours))  # pad with a colour already present
    table = bytes(b for v in colours for b in ((v >> 16) & 255, (v >> 8) & 255, v & 255))
    palette = Image.new("P", (1, 1))
    palette.putpalette(table)
    return palette


def _write_gif(frames: Sequence[NDArray[np.uint8]], path: Path, fps: int) -> None:
    palette = _shared_palette(frames)
    to_palette = _PaletteMapper(palette)
    images = [to_palette(f) for f in frames]
    images[0].save(
        path,
        save_all=True,
        append_images=images[1:],
        duration=max(20, round(1000 / fps)),
        loop=0,
        optimize=False,  # keep the shared table whole in every frame
    )


def _write_mp4(frames: Iterator[NDArray[np.uint8]], path: Path, fps: int, exe: str) -> None:
    first = next(frames)
    h, w = first.shape[:2]
    cmd = [
        exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgba",
        "-s", f"{w}x{h}", "-r", str(fps), "-i", "-",
        "-c:v", "libx264", "-pix_fmt", "yuv420p", "-crf", "23", str(path),
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdin is not None
    broken = False
    try:
        proc.stdin.write(first.tobytes())
        for frame in frames:
            proc.stdin.write(frame.tobytes())
    except BrokenPipeError:  # ffmpeg stopped early: its message says why
        broken = True
    finally:
        with contextlib.suppress(BrokenPipeError):
            proc.stdin.close()
        err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
        code = proc.wait()
    if code != 0 or broken:
        raise ConfigurationError(
            f"ffmpeg ({exe}) failed to write {path.name}: {err.strip()[:500] or f'exit {code}'}"
        )


def animate(
    run: SimulationRun,
    path: str | Path,
    *,
    fps: int = 10,
    stride: int = 2,
    k_sigma: float = 2.0,
    dpi: int = 80,
    progress: bool | None = None,
) -> Path:
    """Write an animation of the whole run.

    Parameters
    ----------
    run : SimulationRun
        A recorded run.
    path : str or Path
        Output file; ``.gif`` (Pillow, one shared palette) or ``.mp4`` (H.264 through
        ffmpeg: :func:`ffmpeg_available`).
    fps : int
        Frames per second of the file.
    stride : int
        Draw every ``stride``-th instant (``stride · dt · fps`` is the speed-up over real
        time; the defaults give 2× with ``dt = 0.1 s``); the last instant is always drawn.
    k_sigma : float
        Standard deviations of the uncertainty circles.
    dpi : int
        Resolution (the default gives 524 × 580 pixels for the default room).
    progress : bool, optional
        Show a progress bar (tqdm, on stderr); default: only when stderr is a terminal.

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    ConfigurationError
        Unknown suffix, ``.mp4`` without ffmpeg, an unrecorded run, ``stride < 1``.
    """
    from tqdm.auto import tqdm

    out = Path(path)
    suffix = out.suffix.lower()
    exe = None
    if suffix == ".mp4":
        exe = _ffmpeg_executable()
        if exe is None:
            raise ConfigurationError(
                "writing .mp4 needs ffmpeg: pip install imageio-ffmpeg (or put ffmpeg on the "
                "PATH), or use a .gif path"
            )
    elif suffix != ".gif":
        raise ConfigurationError(f"animation path must end in .gif or .mp4, got {out.name!r}")
    _require_recorded(run)
    if not (isinstance(stride, (int, np.integer)) and stride >= 1):
        raise ConfigurationError(f"stride must be an integer >= 1, got {stride!r}")
    if not (isinstance(fps, (int, np.integer)) and fps >= 1):
        raise ConfigurationError(f"fps must be an integer >= 1, got {fps!r}")
    frames = _animation_frames(run, stride)
    bar = tqdm(
        _blitted_frames(run, frames, k_sigma, dpi),
        total=len(frames),
        desc=f"rendering {out.name}",
        unit="frame",
        disable=None if progress is None else not progress,
        leave=False,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    if exe is not None:
        _write_mp4(iter(bar), out, fps, exe)
    else:
        _write_gif(list(bar), out, fps)
    return out
