"""Geometry checks (collision, clearance) and per-run metrics of a simulation, plus the
confidence intervals the Monte Carlo summary uses.

Conventions
-----------
* A *gap* between two discs is the distance between their centres minus both radii [m]:
  positive means free space between them, zero touching, negative overlapping. A collision is
  a negative gap between the true robot and a true obstacle or a wall.
* The executed path is the robot's true position sampled once per control period ``dt``; the
  robot moves in a straight line at constant velocity within a period, so the path is a
  polyline. Its smoothness is measured with finite differences on those samples:

  - curvature at an interior vertex = turning angle / mean length of the two adjacent
    segments [1/m] (exact ``1/R`` in the limit for a circle of radius ``R``); vertices where
    either adjacent speed is below ``min_speed`` (default 0.5 m/s, a third of the cruise
    speed) are skipped: the heading of a robot at rest is meaningless and its curvature
    unbounded, and without the threshold the maximum is always the stop-and-turn at a goal
    (measured: 20–67 1/m at 0.1–0.3 m/s), the same for every planner, not the avoidance
    manoeuvres the comparison is about;
  - jerk = third finite difference of position / ``dt³`` [m/s³]; RMS over the run.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import as_float_array
from ..exceptions import InvalidInputError

if TYPE_CHECKING:  # pragma: no cover
    from .loop import SimulationRun

__all__ = [
    "RunMetrics",
    "bootstrap_interval",
    "compute_metrics",
    "disc_gaps",
    "json_safe",
    "max_curvature",
    "min_gap_linear",
    "path_length",
    "rms_jerk",
    "t_interval",
    "wall_gap",
    "wilson_interval",
]

FloatArray = NDArray[np.float64]


# --------------------------------------------------------------------------- geometry


def disc_gaps(center: ArrayLike, radius: float, centers: ArrayLike, radii: ArrayLike) -> FloatArray:
    """Gaps between one disc and many.

    Parameters
    ----------
    center : array_like, shape (2,)
        Centre of the first disc [m].
    radius : float
        Its radius [m].
    centers : array_like, shape (n, 2)
        Centres of the other discs [m].
    radii : array_like, shape (n,)
        Their radii [m].

    Returns
    -------
    ndarray, shape (n,)
        Centre distance minus both radii [m]; negative where the discs overlap.
    """
    c = as_float_array(center, "center", shape=(2,))
    cs = as_float_array(centers, "centers", ndim=2)
    rs = as_float_array(radii, "radii", ndim=1)
    if cs.shape[1:] != (2,) or rs.shape[0] != cs.shape[0]:
        raise InvalidInputError(
            f"centers must be (n, 2) and radii (n,), got {cs.shape} and {rs.shape}"
        )
    return np.hypot(cs[:, 0] - c[0], cs[:, 1] - c[1]) - rs - float(radius)


def wall_gap(center: ArrayLike, radius: float, width: float, height: float) -> float:
    """Gap between a disc and the nearest wall of the room ``[0, width] × [0, height]`` [m].

    Negative when the disc crosses a wall.
    """
    c = as_float_array(center, "center", shape=(2,))
    return float(min(c[0], width - c[0], c[1], height - c[1]) - radius)


def min_gap_linear(rel_position: ArrayLike, rel_velocity: ArrayLike, duration: float) -> float:
    """Minimum distance over ``[0, duration]`` of a point moving in a straight line.

    The point is ``rel_position + s · rel_velocity`` (e.g. the robot's centre relative to an
    obstacle's, both moving at constant velocity); the minimum of the distance is taken in
    closed form, so no approach between two samples is missed.

    Parameters
    ----------
    rel_position : array_like, shape (2,)
        Position at ``s = 0`` [m].
    rel_velocity : array_like, shape (2,)
        Velocity [m/s].
    duration : float
        Length of the interval [s], ``>= 0``.

    Returns
    -------
    float
        ``min_{0 <= s <= duration} ||rel_position + s · rel_velocity||`` [m].
    """
    p = np.asarray(rel_position, dtype=np.float64)
    v = np.asarray(rel_velocity, dtype=np.float64)
    vv = float(v @ v)
    s = 0.0 if vv == 0.0 else min(max(-float(p @ v) / vv, 0.0), float(duration))
    q = p + s * v
    return float(np.hypot(q[0], q[1]))


# --------------------------------------------------------------------------- path shape


def _as_path(points: ArrayLike) -> FloatArray:
    pts = as_float_array(points, "points", ndim=2)
    if pts.shape[1] != 2:
        raise InvalidInputError(f"points must have shape (m, 2), got {pts.shape}")
    return pts


def path_length(points: ArrayLike) -> float:
    """Length of the polyline through ``points`` (shape (m, 2), [m]) [m]."""
    pts = _as_path(points)
    if pts.shape[0] < 2:
        return 0.0
    d = np.diff(pts, axis=0)
    return float(np.hypot(d[:, 0], d[:, 1]).sum())


def max_curvature(points: ArrayLike, dt: float, min_speed: float = 0.5) -> float:
    """Maximum discrete curvature of a path sampled every ``dt`` seconds.

    Parameters
    ----------
    points : array_like, shape (m, 2)
        Positions at ``t_0, t_0 + dt, ...`` [m].
    dt : float
        Sampling period [s].
    min_speed : float
        Vertices where either adjacent segment is slower than this [m/s] are skipped.

    Returns
    -------
    float
        Maximum of turning angle / mean adjacent segment length [1/m]; 0 when no vertex
        qualifies.
    """
    pts = _as_path(points)
    if pts.shape[0] < 3:
        return 0.0
    seg = np.diff(pts, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    a, b = seg[:-1], seg[1:]
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    dot = (a * b).sum(axis=1)
    angle = np.abs(np.arctan2(cross, dot))
    mean_len = 0.5 * (length[:-1] + length[1:])
    ok = (length[:-1] >= min_speed * dt) & (length[1:] >= min_speed * dt)
    if not ok.any():
        return 0.0
    return float((angle[ok] / mean_len[ok]).max())


def rms_jerk(points: ArrayLike, dt: float) -> float:
    """Root-mean-square jerk of a path sampled every ``dt`` seconds [m/s³].

    Parameters
    ----------
    points : array_like, shape (m, 2)
        Positions [m].
    dt : float
        Sampling period [s].
    """
    pts = _as_path(points)
    if pts.shape[0] < 4:
        return 0.0
    jerk = np.diff(pts, n=3, axis=0) / dt**3
    return float(np.sqrt((jerk**2).sum(axis=1).mean()))


# --------------------------------------------------------------------------- per-run metrics


def _json_value(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def json_safe(value: Any) -> Any:
    """``value`` with every NaN or infinite float (in nested dicts, lists and tuples, and
    NumPy scalars) replaced by ``None``, so ``json.dumps(..., allow_nan=False)`` accepts it."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    return _json_value(value)


@dataclass(frozen=True)
class RunMetrics:
    """Metrics of one simulation run.

    Attributes
    ----------
    planner : str
        Planner name (``"btd-pfp"``, ``"pfp"``, ``"khatib"``).
    seed : int or None
        Seed of the run's sensor noise (and of its scenario, in a Monte Carlo batch).
    run_index : int
        Index of the run within a Monte Carlo batch (0 for single runs).
    success : bool
        Every goal reached without collision.
    goals_reached : int
        Number of goals reached.
    n_goals : int
        Number of goals in the scenario.
    goal_times : str
        Times the goals were reached [s], ``;``-separated (CSV friendly).
    collided : bool
        The robot overlapped an obstacle or a wall.
    collision_time : float
        Time of the first overlap [s] (NaN without collision).
    collision_with : str
        ``"obstacle <i>"``, ``"wall"`` or ``""``.
    end_reason : str
        ``"goals"``, ``"collision"`` or ``"time limit"``.
    duration : float
        Simulated time [s].
    min_clearance : float
        Minimum gap between the robot and any obstacle over the run [m] (continuous in time).
    min_wall_clearance : float
        Minimum gap between the robot and the walls [m].
    path_length : float
        Length of the executed path [m].
    max_curvature : float
        Maximum curvature of the executed path [1/m].
    rms_jerk : float
        RMS jerk of the executed path [m/s³].
    cycle_time_mean, cycle_time_p99 : float
        Planner cycle time, mean and 99th percentile [s] (wall clock; not reproducible).
    n_cycles : int
        Number of planner cycles.
    """

    planner: str
    seed: int | None
    run_index: int
    success: bool
    goals_reached: int
    n_goals: int
    goal_times: str
    collided: bool
    collision_time: float
    collision_with: str
    end_reason: str
    duration: float
    min_clearance: float
    min_wall_clearance: float
    path_length: float
    max_curvature: float
    rms_jerk: float
    cycle_time_mean: float
    cycle_time_p99: float
    n_cycles: int

    #: Fields that measure wall-clock time and so differ between otherwise identical runs.
    TIMING_FIELDS = ("cycle_time_mean", "cycle_time_p99")

    def to_dict(self) -> dict[str, Any]:
        """All fields as a plain dict (JSON and CSV friendly)."""
        return asdict(self)

    def deterministic_dict(self) -> dict[str, Any]:
        """All fields except the wall-clock ones, NaN/inf as ``None`` (so ``==`` works):
        equal for equal seeds on any executor."""
        return {k: _json_value(v) for k, v in asdict(self).items() if k not in self.TIMING_FIELDS}

    def to_json_dict(self) -> dict[str, Any]:
        """All fields, NaN and infinities as ``None`` (valid JSON)."""
        return {k: _json_value(v) for k, v in asdict(self).items()}

    @classmethod
    def field_names(cls) -> list[str]:
        """Names of the fields, in CSV column order."""
        return [f.name for f in fields(cls)]

    @property
    def goal_time_list(self) -> list[float]:
        """The goal times as floats [s]."""
        return [float(x) for x in self.goal_times.split(";") if x]


def compute_metrics(
    run: SimulationRun, *, run_index: int = 0, min_speed: float = 0.5
) -> RunMetrics:
    """Compute the :class:`RunMetrics` of a finished simulation.

    Parameters
    ----------
    run : SimulationRun
        Output of :func:`btd_qp.sim.loop.simulate`.
    run_index : int
        Index within a Monte Carlo batch.
    min_speed : float
        Speed threshold of :func:`max_curvature` [m/s].
    """
    dt = run.control_period
    path = run.robot_path
    cycles = np.asarray(run.cycle_times, dtype=np.float64)
    return RunMetrics(
        planner=run.planner_name,
        seed=run.seed,
        run_index=int(run_index),
        success=bool(run.goals_reached == run.scenario.goals.shape[0] and not run.collided),
        goals_reached=int(run.goals_reached),
        n_goals=int(run.scenario.goals.shape[0]),
        goal_times=";".join(f"{t:.6g}" for t in run.goal_times),
        collided=bool(run.collided),
        collision_time=float(run.collision_time) if run.collided else math.nan,
        collision_with=run.collision_with,
        end_reason=run.end_reason,
        duration=float(run.duration),
        min_clearance=float(run.min_clearance),
        min_wall_clearance=float(run.min_wall_clearance),
        path_length=path_length(path),
        max_curvature=max_curvature(path, dt, min_speed=min_speed),
        rms_jerk=rms_jerk(path, dt),
        cycle_time_mean=float(cycles.mean()) if cycles.size else math.nan,
        cycle_time_p99=float(np.percentile(cycles, 99)) if cycles.size else math.nan,
        n_cycles=int(cycles.size),
    )


# --------------------------------------------------------------------------- intervals


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion.

    Parameters
    ----------
    successes : int
        Number of events, ``0 <= successes <= n``.
    n : int
        Number of trials, ``>= 1``.
    confidence : float
        Two-sided confidence level.

    Returns
    -------
    (float, float)
        Lower and upper bounds, within ``[0, 1]``.
    """
    if n < 1 or not 0 <= successes <= n:
        raise InvalidInputError(f"need 0 <= successes <= n and n >= 1, got {successes}/{n}")
    from scipy.stats import norm

    z = float(norm.ppf(0.5 + confidence / 2))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def t_interval(
    values: Sequence[float] | ArrayLike, confidence: float = 0.95
) -> tuple[float, float]:
    """Student-t confidence interval for the mean of ``values`` (NaNs dropped).

    Returns ``(nan, nan)`` with fewer than two finite values.
    """
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size < 2:
        return math.nan, math.nan
    from scipy.stats import t

    half = float(t.ppf(0.5 + confidence / 2, x.size - 1)) * float(x.std(ddof=1)) / math.sqrt(x.size)
    m = float(x.mean())
    return m - half, m + half


def bootstrap_interval(
    values: Sequence[float] | ArrayLike,
    statistic: str = "median",
    confidence: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval of a statistic (NaNs dropped).

    Parameters
    ----------
    values : array_like, shape (m,)
        Sample.
    statistic : {"median", "mean"}
        Statistic to bound.
    confidence : float
        Two-sided confidence level.
    resamples : int
        Number of bootstrap resamples.
    seed : int
        Seed of the resampling (the interval is reproducible).
    """
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size < 2:
        return math.nan, math.nan
    if statistic not in ("median", "mean"):
        raise InvalidInputError(f"statistic must be 'median' or 'mean', got {statistic!r}")
    rng = np.random.default_rng(seed)
    samples = x[rng.integers(0, x.size, size=(resamples, x.size))]
    stats = np.median(samples, axis=1) if statistic == "median" else samples.mean(axis=1)
    alpha = (1 - confidence) / 2
    lo, hi = np.quantile(stats, [alpha, 1 - alpha])
    return float(lo), float(hi)
