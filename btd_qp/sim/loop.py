"""The section-VI control loop: sense, estimate, plan, move, check.

One control period ``dt`` (default 0.1 s) of :func:`simulate`:

1. the planner gets the Kalman estimates of the robot and the obstacles and the current goal,
   and returns a :class:`~btd_qp.pfp.Plan` whose trajectory covers ``[t, t + T_h]``;
2. the holonomic robot follows that trajectory for one period: it moves by
   ``traj(t + dt) − traj(t)`` in a straight line at constant velocity, limited to
   ``max_speed`` (following the plan's *displacement*, not its absolute position, keeps an
   estimation error from teleporting the true robot);
3. the obstacles move, reflecting off the walls (:class:`~btd_qp.sim.world.ObstacleField`);
4. the gaps between the true robot and the true obstacles are checked in continuous time over
   the period (closed-form closest approach of the straight pieces), and the wall gap at its
   end (the robot's motion is straight, so the wall gap is extreme at an end);
5. a goal counts as reached when the true robot centre is within ``goal_tolerance``; the next
   goal becomes active;
6. the sensors produce this period's measurements and every filter steps (at ``dt``).

The run stops when the last goal is reached, at the first collision (a negative gap) or at
``time_limit``.

Two periods, two models
-----------------------
The control / estimation period ``dt`` is much shorter than the prediction spacing ``T`` of
the planner (paper: ``T = 2 s``, ``T_h = 14 s``). Replanning every 2 s would leave the robot
blind to a 1 m/s obstacle for 2 m of its motion, while the paper reports an 11 ms cycle, i.e.
a planner meant to run at a high rate; and the estimation of the multi-rate sensors needs the
fast rate anyway. So the Kalman filters use ``particle_model(dt)`` and the planner predicts
with ``particle_model(T)`` from the filtered state (its own
:class:`~btd_qp.pfp.PFPConfig` holds ``T``, ``T_h`` and the prediction noises).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import ConfigurationError
from ..pfp import CyclePrediction, ObjectEstimate, PFPConfig, Planner
from .metrics import (
    RunMetrics,
    _segments_first_contact,
    _segments_min_distance,
    compute_metrics,
)
from .robot import ROBOT_KINDS, PeriodMotion, UnicycleModel, _derivatives, make_drive
from .sensing import SensorConfig, SensorSuite, StateEstimator
from .world import Scenario

__all__ = [
    "PFP_PRESETS",
    "PLANNER_NAMES",
    "PRESET_NAMES",
    "SIMULATION_PFP_SETTINGS",
    "PlanRecord",
    "SimulationConfig",
    "SimulationRun",
    "make_planner",
    "simulate",
    "simulation_pfp_config",
    "wall_estimates",
]

FloatArray = NDArray[np.float64]

#: Planners :func:`make_planner` can build, in the order the Monte Carlo reports them.
PLANNER_NAMES = ("btd-pfp", "pfp", "khatib")

#: PFPConfig values of the ``"simulation"`` preset, over the library defaults (see
#: docs/simulation.md §4 for the measurements behind them): a faster attractive field with
#: Khatib's speed limit (cruise at 1.5 m/s, so the Fig. 4 run takes about the paper's 25 s), a
#: 3 N cap on the repulsion of one obstacle (the avoidance acceleration, m = 1 kg), the field
#: evaluated along the whole trajectory in continuous time (0.25 s grid, three iterations,
#: soft targets), degree-5 segments with a jerk cost and a C² start from the previous plan;
#: the paper's prediction spacing of 2 s over an 8 s horizon.
SIMULATION_PFP_SETTINGS: dict[str, Any] = {
    "period": 2.0,
    "horizon": 8.0,
    "attractive_gain": 0.5,
    "damping_gain": 1.2,
    "max_attractive_force": 1.8,
    "max_speed": 1.5,
    "repulsive_gain": 0.5,
    "max_repulsive_force": 3.0,
    "field_evaluation": "continuous",
    "field_step": 0.25,
    "field_iterations": 3,
    "field_uncertainty_cap": 0.5,
    "displacement_time": 1.0,
    "target_weight": 10.0,
    "degree": 5,
    "smoothness_order": 3,
    "smoothness_weight": 0.3,
    "start_state": "previous",
    "turn_weight": 10.0,
}

#: The presets of ``btd-qp simulate|montecarlo --settings``: ``"paper"`` keeps the paper's
#: prediction layout (``T = 2 s``, ``T_h = 14 s``, the Fig. 3 breakpoints, eight predicted
#: points) with the simulation's gains; ``"simulation"`` is :data:`SIMULATION_PFP_SETTINGS`.
PFP_PRESETS: dict[str, dict[str, Any]] = {
    "simulation": SIMULATION_PFP_SETTINGS,
    "paper": {**SIMULATION_PFP_SETTINGS, "period": 2.0, "horizon": 14.0},
}

#: Names of :data:`PFP_PRESETS`, default first.
PRESET_NAMES = ("simulation", "paper")


def simulation_pfp_config(
    robot_radius: float = 0.4, settings: str = "simulation", **overrides: Any
) -> PFPConfig:
    """The :class:`~btd_qp.pfp.PFPConfig` the simulation gives all three planners.

    Parameters
    ----------
    robot_radius : float
        The scenario's robot radius [m] (the planners grow the obstacles by it).
    settings : {"simulation", "paper"}
        The preset (:data:`PFP_PRESETS`).
    **overrides
        Any other PFPConfig field, applied last.

    Returns
    -------
    PFPConfig
        The preset over the library defaults, with ``robot_radius``.

    Raises
    ------
    ConfigurationError
        On an unknown preset.
    """
    if settings not in PFP_PRESETS:
        raise ConfigurationError(
            f"unknown settings {settings!r}; choose one of {', '.join(PRESET_NAMES)}"
        )
    values: dict[str, Any] = {**PFP_PRESETS[settings], "robot_radius": robot_radius}
    values.update(overrides)
    return PFPConfig(**values)


@dataclass(frozen=True)
class SimulationConfig:
    """Parameters of the control loop.

    Parameters
    ----------
    control_period : float
        Period ``dt`` of control, estimation and simulation [s].
    time_limit : float
        The run stops at this time [s].
    goal_tolerance : float
        A goal is reached when the robot's centre is this close [m].
    max_speed : float
        Speed limit of the robot [m/s]; the commanded displacement of a period is scaled
        down to respect it. Above the planners' cruise speed (1.5 m/s) so that a dodge can
        be executed, and above the obstacles' speeds (≤ 1 m/s) so that the robot can escape.
    sensors : SensorConfig
        Sensor rates, noises and the filters' noise models.
    trajectory_samples : int
        Points kept of each planned trajectory for the pictures (recorded runs only).
    wall_radius : float or None
        The planners know only discs, so every wall is shown to them as a static disc of
        this radius [m], tangent to the wall at the point nearest the robot's estimate and
        lying outside the room (a locally flat stand-in for the half-plane: over 20 m along
        the wall a 1000 m disc deviates from the line by 0.2 m). ``None``: the planners do
        not see the walls (a wall contact is still a collision).
    """

    control_period: float = 0.1
    time_limit: float = 60.0
    goal_tolerance: float = 0.5
    max_speed: float = 2.0
    sensors: SensorConfig = field(default_factory=SensorConfig)
    trajectory_samples: int = 60
    wall_radius: float | None = 1000.0

    def __post_init__(self) -> None:
        for name in ("control_period", "time_limit", "goal_tolerance", "max_speed"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigurationError(f"{name} must be a finite positive number, got {v!r}")
        if self.time_limit < self.control_period:
            raise ConfigurationError(
                f"time_limit ({self.time_limit} s) is shorter than one control period "
                f"({self.control_period} s)"
            )
        if not isinstance(self.sensors, SensorConfig):
            raise ConfigurationError("sensors must be a SensorConfig")
        if not (isinstance(self.trajectory_samples, int) and self.trajectory_samples >= 2):
            raise ConfigurationError("trajectory_samples must be an integer >= 2")
        if self.wall_radius is not None and not (
            isinstance(self.wall_radius, (int, float))
            and math.isfinite(self.wall_radius)
            and self.wall_radius > 0
        ):
            raise ConfigurationError(
                f"wall_radius must be None or a finite positive number, got {self.wall_radius!r}"
            )

    def replace(self, **changes: Any) -> SimulationConfig:
        """Return a copy with some fields changed."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True, kw_only=True)
class PlanRecord(CyclePrediction):
    """What one planner cycle produced, kept for the pictures.

    The prediction is a copy of the :class:`~btd_qp.pfp.Plan`'s: the attributes of
    :class:`~btd_qp.pfp.CyclePrediction` (shapes, units), with ``n_obs`` the scenario's
    obstacles (the wall discs are left out). The others are below.

    Attributes
    ----------
    time : float
        Planning instant ``t_now`` [s].
    goal_index : int
        Index of the active goal.
    trajectory_times : ndarray (s,)
        Sample instants of the planned (deformed) trajectory [s].
    trajectory_points : ndarray (s, 2)
        The planned trajectory at those instants [m].
    """

    time: float
    goal_index: int
    trajectory_times: FloatArray
    trajectory_points: FloatArray


@dataclass
class SimulationRun:
    """Everything a run produced.

    Attributes
    ----------
    scenario : Scenario
        The world it ran in.
    planner_name : str
        ``planner.name``.
    seed : int
        Seed of the sensor noise.
    config : SimulationConfig
        Loop parameters.
    times : ndarray (K+1,)
        Instants ``0, dt, …`` [s].
    robot_path : ndarray (K+1, 2)
        True robot positions [m].
    obstacle_paths : ndarray (K+1, n, 2)
        True obstacle positions [m].
    gaps : ndarray (K+1,)
        Minimum gap to any obstacle at each instant [m] (``inf`` without obstacles).
    cycle_times : ndarray (K,)
        Wall-clock duration of each ``planner.plan`` call [s].
    goal_times : list of float
        When each reached goal was reached [s].
    goals_reached : int
    collided : bool
    collision_time : float
        First instant of overlap [s] (NaN without collision).
    collision_with : str
        ``"obstacle <i>"``, ``"wall"`` or ``""``.
    end_reason : str
        ``"goals"``, ``"collision"`` or ``"time limit"``.
    min_clearance : float
        Minimum gap to any obstacle over the run, continuous in time [m].
    min_wall_clearance : float
        Minimum gap to the walls [m].
    robot_estimates, robot_covariances : ndarray (K+1, 4), (K+1, 4, 4)
        Filtered robot state after each period (recorded runs only, else empty).
    obstacle_estimates, obstacle_covariances : ndarray (K+1, n, 4), (K+1, n, 4, 4)
        Filtered obstacle states (recorded runs only, else empty).
    plans : list of PlanRecord
        One per cycle (recorded runs only, else empty).
    robot : str
        The robot driven: ``"omni"`` or ``"unicycle"``.
    robot_headings : ndarray (K+1,)
        True heading at each instant [rad] (NaN for the omnidirectional robot).
    tracking_errors : ndarray (K,)
        Position tracking error at the end of each period [m] (see :mod:`btd_qp.sim.robot`).
    plan_switch_states : ndarray (K, 4, 2)
        Per cycle, the executed plan's velocity and acceleration at the start of its period
        and (left limits) at its end [m/s, m/s²].
    plan_peak_accelerations : ndarray (K,)
        Largest acceleration of each executed plan piece (start, middle, end) [m/s²].
    """

    scenario: Scenario
    planner_name: str
    seed: int
    config: SimulationConfig
    times: FloatArray
    robot_path: FloatArray
    obstacle_paths: FloatArray
    gaps: FloatArray
    cycle_times: FloatArray
    goal_times: list[float]
    goals_reached: int
    collided: bool
    collision_time: float
    collision_with: str
    end_reason: str
    min_clearance: float
    min_wall_clearance: float
    robot_estimates: FloatArray
    robot_covariances: FloatArray
    obstacle_estimates: FloatArray
    obstacle_covariances: FloatArray
    plans: list[PlanRecord]
    robot: str = "omni"
    robot_headings: FloatArray = field(default_factory=lambda: np.zeros(0))
    tracking_errors: FloatArray = field(default_factory=lambda: np.zeros(0))
    plan_switch_states: FloatArray = field(default_factory=lambda: np.zeros((0, 4, 2)))
    plan_peak_accelerations: FloatArray = field(default_factory=lambda: np.zeros(0))

    @property
    def n_goals(self) -> int:
        """Number of goals of the scenario."""
        return int(self.scenario.goals.shape[0])

    @property
    def control_period(self) -> float:
        """Control period ``dt`` [s]."""
        return self.config.control_period

    @property
    def duration(self) -> float:
        """Simulated time [s]."""
        return float(self.times[-1])

    def metrics(self, run_index: int = 0) -> RunMetrics:
        """The run's :class:`~btd_qp.sim.metrics.RunMetrics`."""
        return compute_metrics(self, run_index=run_index)

    def goal_index_at(self, k: int) -> int:
        """Index of the goal active at instant ``k`` (``len(goals)`` once all are reached)."""
        t = self.times[k]
        return int(sum(1 for g in self.goal_times if g <= t + 1e-12))


def _period_contacts(
    motion: PeriodMotion,
    pieces: list[list[tuple[float, FloatArray, FloatArray]]],
    reach: FloatArray,
    starts: FloatArray | None = None,
    velocities: FloatArray | None = None,
) -> tuple[float, tuple[float, int] | None]:
    """Closest approach and first contact of the robot with every obstacle over one period.

    Both motions are piecewise linear in time (the robot's between ``motion.times``, each
    obstacle's between its wall reflections), so their difference is too: the distance is
    minimised and the first contact (distance = ``reach``, centre distance at touching) solved
    in closed form on every linear piece of the difference.

    ``starts`` and ``velocities`` (n, 2), when given, are the obstacles' positions and
    velocities at the start of the period (the one piece of those that reach no wall).
    The contact time is solved only where the closest approach is within ``reach``.

    Returns
    -------
    (float, (float, int) or None)
        Minimum over the period and the obstacles of centre distance − ``reach`` [m], and
        the earliest contact as (offset in the period [s], obstacle index).
    """
    tau = motion.times
    pos = motion.positions
    n = len(pieces)
    single = [i for i in range(n) if len(pieces[i]) == 1]
    gap = math.inf
    hit: tuple[float, int] | None = None
    if single:
        if starts is None or velocities is None:
            q = np.array([pieces[i][0][1] for i in single])  # (n1, 2)
            w = np.array([pieces[i][0][2] for i in single])
        else:
            q, w = starts[single], velocities[single]
        rel = pos[None, :, :] - q[:, None, :] - w[:, None, :] * tau[None, :, None]
        r = reach[single]
        gap = float((_segments_min_distance(rel[:, :-1], rel[:, 1:]) - r[:, None]).min())
        s = _segments_first_contact(rel[:, :-1], rel[:, 1:], r[:, None]) if gap <= 0 else None
        if s is not None and not np.isnan(s).all():
            when = tau[None, :-1] + s * np.diff(tau)[None, :]
            flat = int(np.nanargmin(when))
            hit = (float(when.flat[flat]), single[flat // when.shape[1]])
    for i in range(n):
        if len(pieces[i]) == 1:
            continue
        # a wall reflection within the period: merge the two sets of breakpoints
        piece_starts = np.cumsum([0.0] + [d for d, _, _ in pieces[i][:-1]])
        times = np.union1d(tau, np.append(piece_starts, tau[-1]))
        k = np.clip(
            np.searchsorted(piece_starts, times, side="right") - 1, 0, len(piece_starts) - 1
        )
        q = np.array([p for _, p, _ in pieces[i]])[k]
        w = np.array([v for _, _, v in pieces[i]])[k]
        obstacle = q + w * (times - piece_starts[k])[:, None]
        rel = np.column_stack([np.interp(times, tau, pos[:, a]) for a in (0, 1)]) - obstacle
        gap_i = float((_segments_min_distance(rel[:-1], rel[1:]) - reach[i]).min())
        gap = min(gap, gap_i)
        if gap_i > 0:
            continue
        s = _segments_first_contact(rel[:-1], rel[1:], reach[i])
        if not np.isnan(s).all():
            when = times[:-1] + s * np.diff(times)
            j = int(np.nanargmin(when))
            if hit is None or when[j] < hit[0]:
                hit = (float(when[j]), i)
    return gap, hit


def make_planner(name: str, config: Any = None, **options: Any) -> Planner:
    """Build a planner by name.

    Parameters
    ----------
    name : {"btd-pfp", "pfp", "khatib"}
        BTD-PFP (the paper's method), PFP without BTD, or the reactive Khatib field.
    config : PFPConfig, optional
        Gains and horizon, shared by all three so the comparison is fair; default
        :func:`simulation_pfp_config` (robot radius 0.4 m).
    **options
        Passed to the planner's constructor (e.g. ``method="cvxpy:CLARABEL"`` for BTD-PFP).

    Raises
    ------
    ConfigurationError
        On an unknown name.
    """
    from ..pfp import BTDPFPPlanner, PFPPlanner
    from .baselines import KhatibPlanner

    cfg = config if config is not None else simulation_pfp_config()
    if name == "btd-pfp":
        return BTDPFPPlanner(config=cfg, **options)
    if name == "pfp":
        return PFPPlanner(cfg, **options)
    if name == "khatib":
        return KhatibPlanner(cfg, **options)
    raise ConfigurationError(f"unknown planner {name!r}; choose one of {PLANNER_NAMES}")


def _wall_states(position: FloatArray, width: float, height: float, radius: float) -> FloatArray:
    """States (4, 4) of the wall discs of :func:`wall_estimates` (left, right, bottom, top)."""
    walls = np.zeros((4, 4))
    walls[:2, 0] = -radius, width + radius
    walls[2:, 1] = -radius, height + radius
    walls[:2, 1] = position[1]
    walls[2:, 0] = position[0]
    return walls


def wall_estimates(
    position: FloatArray, width: float, height: float, radius: float
) -> list[ObjectEstimate]:
    """The four walls as static discs for the planners (see ``SimulationConfig.wall_radius``).

    Parameters
    ----------
    position : ndarray (2,)
        Estimated robot position [m]; each disc touches its wall at the nearest point.
    width, height : float
        Room size [m].
    radius : float
        Disc radius [m].

    Returns
    -------
    list of ObjectEstimate
        Left, right, bottom, top; zero velocity and zero covariance (walls are known).
    """
    zero = np.zeros((4, 4))
    states = _wall_states(position, width, height, radius)
    return [ObjectEstimate(state, zero, radius) for state in states]


def _trusted_estimate(x: FloatArray, P: FloatArray, radius: float) -> ObjectEstimate:
    """An :class:`~btd_qp.pfp.ObjectEstimate` of the loop's own filter output, built without
    the boundary checks (finiteness, symmetry, an eigen-decomposition of ``P``: 10–20 % of a
    simulation): the filters keep ``P`` symmetric positive semi-definite by construction
    (Joseph form, symmetrised). Equal, field by field, to ``ObjectEstimate(x, P, radius)``."""
    est = object.__new__(ObjectEstimate)
    x = np.array(x, dtype=np.float64)
    P = np.array(P, dtype=np.float64)
    x.setflags(write=False)
    P.setflags(write=False)
    object.__setattr__(est, "x", x)
    object.__setattr__(est, "P", P)
    object.__setattr__(est, "radius", float(radius))
    return est


def _plan_cycle(
    planner: Planner,
    t: float,
    robot: tuple[FloatArray, FloatArray, float],
    states: FloatArray,
    covariances: FloatArray,
    radii: FloatArray,
    goal: FloatArray,
) -> Any:
    """One planner call on the loop's estimates: the library planners' unchecked stacked-array
    entry (``_plan_trusted``: the loop's arrays are its own filters' float64 outputs), else
    ``plan_arrays``, else ``plan`` with trusted estimates."""
    robot_est = _trusted_estimate(*robot)
    plan_arrays = getattr(planner, "_plan_trusted", None) or getattr(planner, "plan_arrays", None)
    if plan_arrays is not None:
        return plan_arrays(t, robot_est, states, covariances, radii, goal)
    obstacles = [
        _trusted_estimate(states[i], covariances[i], radii[i]) for i in range(states.shape[0])
    ]
    return planner.plan(t, robot_est, obstacles, goal)


_PER_OBSTACLE = ("predicted_obstacles", "predicted_obstacle_cov")


def _record_plan(plan: Any, t: float, goal_index: int, samples: int, n: int) -> PlanRecord:
    """The record of ``plan``: copies of its prediction (of the first ``n`` obstacles, the
    scenario's) and its trajectory sampled at ``samples`` instants from ``t``."""
    prediction = {
        f.name: np.array(
            getattr(plan, f.name)[:n] if f.name in _PER_OBSTACLE else getattr(plan, f.name),
            dtype=np.float64,
        )
        for f in dataclasses.fields(CyclePrediction)
    }
    traj = plan.trajectory
    ts = np.linspace(max(t, float(traj.t0)), float(traj.tf), samples)
    return PlanRecord(
        time=t,
        goal_index=goal_index,
        trajectory_times=ts,
        trajectory_points=np.asarray(traj(ts), dtype=np.float64),
        **prediction,
    )


def simulate(
    scenario: Scenario,
    planner: Planner,
    *,
    config: SimulationConfig | None = None,
    seed: int = 0,
    record: bool = True,
    progress: Callable[[float], None] | None = None,
    robot: str | UnicycleModel = "omni",
) -> SimulationRun:
    """Run the section-VI simulation of ``planner`` in ``scenario``.

    Parameters
    ----------
    scenario : Scenario
        Room, obstacles, robot start and goals.
    planner : Planner
        Object with ``name`` and ``plan(t_now, robot, obstacles, goal)``.
    config : SimulationConfig, optional
        Loop parameters (control period, time limit, speed limit, sensors).
    seed : int
        Seed of the sensor noise and dropouts. Everything else is deterministic, so equal
        seeds give equal runs (except the wall-clock cycle times).
    record : bool
        Keep the estimates and every plan for the pictures; ``False`` keeps only what the
        metrics need (Monte Carlo).
    progress : callable, optional
        Called with the simulated time after each period.
    robot : {"omni", "unicycle"} or UnicycleModel
        The robot that executes the plans (:mod:`btd_qp.sim.robot`): the holonomic particle
        (limited to ``config.max_speed``) or a differential-drive robot tracking the plans
        with :class:`~btd_qp.sim.robot.UnicycleTracker` (``"unicycle"``: the default
        :class:`~btd_qp.sim.robot.UnicycleModel`, facing the first goal at the start).
        Collisions, clearance and the path are those of this robot's true motion.

    Returns
    -------
    SimulationRun

    Raises
    ------
    ConfigurationError
        If ``scenario`` or ``config`` is not of the expected type, or ``robot`` is unknown.
    """
    cfg = config if config is not None else SimulationConfig()
    if not isinstance(scenario, Scenario):
        raise ConfigurationError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    if not isinstance(cfg, SimulationConfig):
        raise ConfigurationError(f"config must be a SimulationConfig, got {type(cfg).__name__}")
    if not callable(getattr(planner, "plan", None)):
        raise ConfigurationError(f"planner {planner!r} has no plan() method")
    if not isinstance(robot, UnicycleModel) and robot not in ROBOT_KINDS:
        raise ConfigurationError(
            f"unknown robot {robot!r}; choose one of {', '.join(ROBOT_KINDS)} or a UnicycleModel"
        )

    dt = cfg.control_period
    n_steps = math.ceil(cfg.time_limit / dt - 1e-9)
    n = scenario.n_obstacles
    rr = scenario.robot_radius
    radii = scenario.obstacle_radii
    W, H = scenario.width, scenario.height
    goals = scenario.goals

    set_room = getattr(planner, "set_room", None)
    if callable(set_room):  # obstacle predictions rebound off the walls (pool table)
        set_room((0.0, 0.0, float(W), float(H)))
    reset = getattr(planner, "reset", None)
    if callable(reset):  # planners that keep the previous plan (C² start) start afresh
        reset()

    # spawn key 1: a stream distinct from random_scenario(seed), which uses the bare seed
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(1,)))
    obstacles = scenario.obstacle_field()
    sensors = SensorSuite(cfg.sensors, n, rng)
    drive = make_drive(robot, scenario.robot_start, max_speed=cfg.max_speed, toward=goals[0])
    position = drive.position
    first = sensors.measure(0, position, obstacles.positions)
    prior = sensors.velocity_prior(obstacles.velocities)
    estimator = StateEstimator(dt, cfg.sensors, position, first, prior, vectorized=True)
    kernels = estimator._kernels  # the compiled kernels when BTD_QP_ACCELERATOR loads them
    velocity = np.zeros(2)  # robot velocity at the end of the previous period [m/s]
    reach = radii + rr
    wall_cov = np.zeros((4, 4, 4))
    all_radii = radii.copy() if cfg.wall_radius is None else np.append(radii, [cfg.wall_radius] * 4)

    # each obstacle's gap now, kept for the next period's lower bound (see below)
    gap_now = np.full(n, math.inf)
    speeds = scenario.obstacle_speeds  # kept by the reflections

    def gaps_now() -> float:
        nonlocal gap_now
        if n == 0:
            return math.inf
        d = obstacles.positions - position
        gap_now = np.hypot(d[:, 0], d[:, 1]) - reach
        return float(gap_now.min())

    times = [0.0]
    path = [position.copy()]
    headings = [drive.heading]
    obs_path = [obstacles.positions.copy()]
    gaps = [gaps_now()]
    cycles: list[float] = []
    errors: list[float] = []
    velocities_at: list[FloatArray] = []  # per cycle: the plan's (3, 2) velocities and
    accelerations_at: list[FloatArray] = []  # accelerations at the period's start/middle/end
    rx, rP, ox, oP = [], [], [], []
    plans: list[PlanRecord] = []

    def record_estimates() -> None:
        if record:
            x, P = estimator.robot_state()
            xs, Ps = estimator.obstacle_states()
            rx.append(x)
            rP.append(P)
            ox.append(xs)
            oP.append(Ps)

    def wall_gaps(points: FloatArray) -> FloatArray:
        return (
            np.minimum(
                np.minimum(points[:, 0], W - points[:, 0]),
                np.minimum(points[:, 1], H - points[:, 1]),
            )
            - rr
        )

    record_estimates()
    goal_times: list[float] = []
    goal_index = 0
    collided = False
    collision_time = math.nan
    collision_with = ""
    min_clear = gaps[0]
    min_wall = float(wall_gaps(position[None])[0])
    end_reason = "time limit"

    for k in range(n_steps):
        t = k * dt
        goal = goals[goal_index]
        x, P = estimator.robot_state()
        xs, Ps = estimator.obstacle_states()
        if cfg.wall_radius is not None:
            xs = np.vstack([xs, _wall_states(x[:2], W, H, cfg.wall_radius)])
            Ps = np.concatenate([Ps, wall_cov])

        start = time.perf_counter()
        plan = _plan_cycle(planner, t, (x, P, rr), xs, Ps, all_radii, goal)
        cycles.append(time.perf_counter() - start)
        traj = plan.trajectory
        if record:
            plans.append(_record_plan(plan, t, goal_index, cfg.trajectory_samples, n))
        # the executed plan piece: velocity and acceleration at both ends, peak acceleration
        t_next = min(t + dt, float(traj.tf))
        at = np.array([t, 0.5 * (t + t_next), t_next])
        if kernels is not None:  # compiled (BTD_QP_ACCELERATOR): equal to rounding
            _, d1, d2 = kernels.bezier_derivatives(
                traj.control_points, traj.breakpoints, traj.durations, at
            )
        else:
            _, d1, d2 = _derivatives(traj, at)
        velocities_at.append(d1)
        accelerations_at.append(d2)

        # Obstacles move; the robot drives; check the whole period in continuous time.
        starts, velocities = obstacles.positions.copy(), obstacles.velocities.copy()
        pieces = obstacles.step(dt)
        motion = drive.advance(traj, t, dt)
        position = motion.positions[-1].copy()
        errors.append(motion.tracking_error)
        if n:
            # The distance to obstacle i cannot shrink by more than the robot's path length
            # plus |v_i| dt over the period: when that lower bound stays above the smallest
            # gap so far (and above contact), the exact check cannot change the run.
            step = np.diff(motion.positions, axis=0)
            travel = float(np.hypot(step[:, 0], step[:, 1]).sum())
            bound = float((gap_now - speeds * dt).min()) - travel
            if bound > min_clear + 1e-9 and bound > 1e-9:
                first_hit = None
            else:
                period_gap, first_hit = _period_contacts(motion, pieces, reach, starts, velocities)
                min_clear = min(min_clear, period_gap)
        else:
            first_hit = None
        walls = wall_gaps(motion.positions)
        min_wall = min(min_wall, float(walls.min()))
        t_new = (k + 1) * dt

        times.append(t_new)
        path.append(position.copy())
        headings.append(drive.heading)
        obs_path.append(obstacles.positions.copy())
        gaps.append(gaps_now())

        wall_hit = np.flatnonzero(walls < 0)
        wall_time = t + float(motion.times[wall_hit[0]]) if wall_hit.size else math.inf
        if first_hit is not None and t + first_hit[0] <= wall_time:
            collided, collision_time = True, t + first_hit[0]
            collision_with = f"obstacle {first_hit[1]}"
        elif wall_hit.size:
            collided, collision_time, collision_with = True, wall_time, "wall"
        if collided:
            end_reason = "collision"
            record_estimates()
            break

        if np.hypot(*(position - goal)) <= cfg.goal_tolerance:
            goal_times.append(t_new)
            goal_index += 1
            if goal_index == goals.shape[0]:
                end_reason = "goals"
                record_estimates()
                break

        measurements = sensors.measure(k + 1, position, obstacles.positions)
        estimator.step((motion.velocity - velocity) / dt, measurements)
        velocity = motion.velocity
        record_estimates()
        if progress is not None:
            progress(t_new)

    def stack(items: list[FloatArray], shape: tuple[int, ...]) -> FloatArray:
        return np.array(items, dtype=np.float64) if items else np.zeros((0, *shape))

    d1s, d2s = stack(velocities_at, (3, 2)), stack(accelerations_at, (3, 2))

    return SimulationRun(
        scenario=scenario,
        planner_name=str(getattr(planner, "name", type(planner).__name__)),
        seed=int(seed),
        config=cfg,
        times=np.array(times),
        robot_path=np.array(path),
        obstacle_paths=np.array(obs_path).reshape(len(obs_path), n, 2),
        gaps=np.array(gaps),
        cycle_times=np.array(cycles),
        goal_times=goal_times,
        goals_reached=len(goal_times),
        collided=collided,
        collision_time=collision_time,
        collision_with=collision_with,
        end_reason=end_reason,
        min_clearance=float(min_clear),
        min_wall_clearance=float(min_wall),
        robot_estimates=stack(rx, (4,)),
        robot_covariances=stack(rP, (4, 4)),
        obstacle_estimates=stack(ox, (n, 4)),
        obstacle_covariances=stack(oP, (n, 4, 4)),
        plans=plans,
        robot=drive.kind,
        robot_headings=np.array(headings),
        tracking_errors=np.array(errors),
        plan_switch_states=np.stack([d1s[:, 0], d2s[:, 0], d1s[:, 2], d2s[:, 2]], axis=1),
        plan_peak_accelerations=np.hypot(d2s[..., 0], d2s[..., 1]).max(axis=1, initial=0.0),
    )
