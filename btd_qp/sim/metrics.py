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
  - jerk = third finite difference of position / ``dt³`` [m/s³]; RMS over the run;
  - lateral acceleration at an interior sample = ``|v × a| / |v|`` with the central
    differences ``v = (p_{k+1} − p_{k−1}) / 2dt`` and ``a = (p_{k+1} − 2 p_k + p_{k−1}) / dt²``
    [m/s²]; peak over the run.
* The *executed plan* is the concatenation of every plan over the control period it was
  executed (cycle ``k``'s trajectory on ``[t_k, t_{k+1}]``). At a switch ``t_{k+1}`` its
  velocity and acceleration jump from cycle ``k``'s values (left limit) to cycle ``k+1``'s
  (right limit); the largest jumps measure how continuous replanning is. For degree-1 plans
  (PFP's polyline, Khatib's roll-out) the acceleration is zero inside the pieces and the
  velocity jump is the informative one.
* The tracking error is the distance, at the end of every control period, between the true
  robot and the plan's displacement from the period's start (the motion the robot was told to
  make): zero for the omnidirectional robot unless its speed limit clipped the command.

:func:`compute_metrics` reads a finished run through the :class:`ExecutedRun` protocol (the
attributes of :class:`btd_qp.sim.loop.SimulationRun`), so this module does not import the
loop and any simulator that records the same quantities can use it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import as_float_array
from ..exceptions import InvalidInputError

__all__ = [
    "ExecutedRun",
    "RunMetrics",
    "bootstrap_interval",
    "compute_metrics",
    "disc_gaps",
    "json_safe",
    "max_curvature",
    "max_switch_jump",
    "min_gap_linear",
    "path_length",
    "peak_lateral_acceleration",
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


def _segments_min_distance(a: FloatArray, b: FloatArray) -> FloatArray:
    """``min_{0<=s<=1} ‖a + s (b − a)‖`` for stacked segments ``a, b`` (..., 2) (no checks)."""
    d = b - a
    dd = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
    ad = a[..., 0] * d[..., 0] + a[..., 1] * d[..., 1]
    s = np.divide(-ad, dd, out=np.zeros_like(dd), where=dd > 0)
    np.minimum(np.maximum(s, 0.0, out=s), 1.0, out=s)
    qx = a[..., 0] + s * d[..., 0]
    qy = a[..., 1] + s * d[..., 1]
    return np.hypot(qx, qy)


def _segments_first_contact(a: FloatArray, b: FloatArray, reach: ArrayLike) -> FloatArray:
    """Smallest ``s`` in ``[0, 1]`` with ``‖a + s (b − a)‖ <= reach`` per segment, NaN where
    there is none (``a, b`` (..., 2), ``reach`` broadcastable to ``a.shape[:-1]``; no checks).

    The root of the quadratic ``‖a + s d‖² = reach²`` on the approaching side, in closed form.
    """
    d = b - a
    dd = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
    ad = a[..., 0] * d[..., 0] + a[..., 1] * d[..., 1]
    r = np.asarray(reach, dtype=np.float64)
    c = a[..., 0] * a[..., 0] + a[..., 1] * a[..., 1] - r * r
    disc = ad * ad - dd * c
    ok = (dd > 0) & (ad < 0) & (disc >= 0)
    root = np.divide(
        -ad - np.sqrt(np.where(ok, disc, 0.0)), dd, out=np.full_like(dd, np.nan), where=ok
    )
    s = np.where(ok & (root <= 1.0), root, np.nan)
    return np.where(c <= 0, 0.0, s)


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


def peak_lateral_acceleration(points: ArrayLike, dt: float) -> float:
    """Largest lateral (centripetal) acceleration of a path sampled every ``dt`` seconds.

    At every interior sample, ``|v × a| / |v|`` with the central differences
    ``v = (p_{k+1} − p_{k−1}) / 2dt`` and ``a = (p_{k+1} − 2 p_k + p_{k−1}) / dt²``: the
    component of the acceleration normal to the direction of motion, ``v²/R`` on a circle of
    radius ``R`` in the limit (exactly ``2R (1 − cos φ) / dt²`` for samples ``φ`` apart on it).
    Samples at rest (``v = 0``) have no direction of motion and are skipped.

    Parameters
    ----------
    points, dt
        As in :func:`rms_jerk`: positions (m, 2) [m] sampled every ``dt`` [s].

    Returns
    -------
    float
        [m/s²]; 0 with fewer than three samples.
    """
    pts = _as_path(points)
    if pts.shape[0] < 3:
        return 0.0
    v = (pts[2:] - pts[:-2]) / (2.0 * dt)
    a = (pts[2:] - 2.0 * pts[1:-1] + pts[:-2]) / (dt * dt)
    speed = np.hypot(v[:, 0], v[:, 1])
    moving = speed > 0
    if not moving.any():
        return 0.0
    cross = np.abs(v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0])
    return float((cross[moving] / speed[moving]).max())


def max_switch_jump(before: ArrayLike, after: ArrayLike) -> float:
    """Largest jump of a vector quantity at the switches between consecutive plans.

    Parameters
    ----------
    before : array_like, shape (K, d)
        ``before[k]``: the quantity of plan ``k`` at the end of its period (left limit at the
        switch ``t_{k+1}``).
    after : array_like, shape (K, d)
        ``after[k]``: the quantity of plan ``k`` at the start of its period (``after[k+1]``
        is the right limit at ``t_{k+1}``).

    Returns
    -------
    float
        ``max_k ‖after[k+1] − before[k]‖``; 0 with fewer than two plans.
    """
    b = as_float_array(before, "before", ndim=2)
    a = as_float_array(after, "after", ndim=2)
    if a.shape != b.shape:
        raise InvalidInputError(f"before and after must have one shape, got {b.shape}, {a.shape}")
    if a.shape[0] < 2:
        return 0.0
    return float(np.linalg.norm(a[1:] - b[:-1], axis=1).max())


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
    robot : str
        The robot that was driven (``"omni"`` or ``"unicycle"``).
    peak_lateral_acceleration : float
        Largest lateral acceleration of the executed path [m/s²]
        (:func:`peak_lateral_acceleration`).
    peak_acceleration : float
        Largest acceleration of the executed plan [m/s²] (at the start, middle and end of
        every executed period).
    max_velocity_jump : float
        Largest velocity jump of the executed plan at a switch between cycles [m/s].
    max_acceleration_jump : float
        Largest acceleration jump of the executed plan at a switch between cycles [m/s²].
    tracking_error_rms, tracking_error_max : float
        RMS and maximum of the position tracking error [m] (NaN without a period).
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
    robot: str = "omni"
    peak_lateral_acceleration: float = math.nan
    peak_acceleration: float = math.nan
    max_velocity_jump: float = math.nan
    max_acceleration_jump: float = math.nan
    tracking_error_rms: float = math.nan
    tracking_error_max: float = math.nan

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


class ExecutedRun(Protocol):
    """What :func:`compute_metrics` reads from a finished run (a
    :class:`btd_qp.sim.loop.SimulationRun` has all of it).

    Attributes
    ----------
    planner_name : str
    seed : int or None
    robot : str
        ``"omni"`` or ``"unicycle"``.
    control_period : float
        Sampling period of ``robot_path`` [s].
    duration : float
        Simulated time [s].
    n_goals : int
        Goals in the scenario.
    robot_path : ndarray (K+1, 2)
        True robot positions [m].
    cycle_times : ndarray (K,)
        Wall time of each planner cycle [s].
    goal_times : list of float
    goals_reached : int
    collided : bool
    collision_time : float
    collision_with : str
    end_reason : str
    min_clearance, min_wall_clearance : float
    tracking_errors : ndarray (K,)
        Position tracking error at the end of each period [m].
    plan_switch_states : ndarray (K, 4, 2)
        Per cycle: the executed plan's velocity and acceleration at the start of its period
        and (left limits) at its end.
    plan_peak_accelerations : ndarray (K,)
        Largest acceleration of each executed plan piece [m/s²].
    """

    planner_name: str
    seed: int | None
    robot: str
    end_reason: str
    goal_times: list[float]
    goals_reached: int
    collided: bool
    collision_with: str
    collision_time: float
    min_wall_clearance: float
    min_clearance: float
    cycle_times: FloatArray
    robot_path: FloatArray
    plan_peak_accelerations: FloatArray
    plan_switch_states: FloatArray
    tracking_errors: FloatArray

    @property
    def control_period(self) -> float: ...

    @property
    def duration(self) -> float: ...

    @property
    def n_goals(self) -> int: ...


def compute_metrics(run: ExecutedRun, *, run_index: int = 0, min_speed: float = 0.5) -> RunMetrics:
    """Compute the :class:`RunMetrics` of a finished simulation.

    Parameters
    ----------
    run : ExecutedRun
        Output of :func:`btd_qp.sim.loop.simulate` (or anything with the same attributes).
    run_index : int
        Index within a Monte Carlo batch.
    min_speed : float
        Speed threshold of :func:`max_curvature` [m/s].
    """
    dt = run.control_period
    path = run.robot_path
    cycles = np.asarray(run.cycle_times, dtype=np.float64)
    errors = np.asarray(run.tracking_errors, dtype=np.float64)
    switch = np.asarray(run.plan_switch_states, dtype=np.float64).reshape(-1, 4, 2)
    peaks = np.asarray(run.plan_peak_accelerations, dtype=np.float64)
    return RunMetrics(
        planner=run.planner_name,
        seed=run.seed,
        run_index=int(run_index),
        success=bool(run.goals_reached == run.n_goals and not run.collided),
        goals_reached=int(run.goals_reached),
        n_goals=int(run.n_goals),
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
        robot=str(run.robot),
        peak_lateral_acceleration=peak_lateral_acceleration(path, dt),
        peak_acceleration=float(peaks.max()) if peaks.size else math.nan,
        max_velocity_jump=max_switch_jump(switch[:, 2], switch[:, 0]) if switch.size else 0.0,
        max_acceleration_jump=max_switch_jump(switch[:, 3], switch[:, 1]) if switch.size else 0.0,
        tracking_error_rms=float(np.sqrt(np.mean(errors**2))) if errors.size else math.nan,
        tracking_error_max=float(errors.max()) if errors.size else math.nan,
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
