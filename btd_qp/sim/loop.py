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
from ..pfp import ObjectEstimate, PFPConfig, Planner
from .metrics import RunMetrics, compute_metrics, min_gap_linear, wall_gap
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
#: docs/simulation.md §4 for the measurements behind them): a faster, saturated attractive
#: field (cruise speed ``max_attractive_force / damping_gain`` = 1.5 m/s, so the Fig. 4 run
#: takes about the paper's 25 s), a 3 N cap on the repulsion of one obstacle (the avoidance
#: acceleration, m = 1 kg), the field evaluated along the whole trajectory in continuous time
#: with soft targets, and a C² start; prediction spacing 0.5 s over 8 s.
SIMULATION_PFP_SETTINGS: dict[str, Any] = {
    "period": 0.5,
    "horizon": 8.0,
    "attractive_gain": 0.5,
    "damping_gain": 1.2,
    "max_attractive_force": 1.8,
    "max_speed": 1.5,
    "repulsive_gain": 0.5,
    "max_repulsive_force": 3.0,
    "field_evaluation": "continuous",
    "field_step": 0.25,
    "field_iterations": 2,
    "displacement_time": 1.0,
    "target_weight": 10.0,
    "degree": 5,
    "start_state": "previous",
}

#: The presets of ``btd-qp simulate|montecarlo --settings``: ``"paper"`` keeps the paper's
#: prediction layout (``T = 2 s``, ``T_h = 14 s``, the Fig. 3 breakpoints, eight predicted
#: points) with the simulation's gains; ``"simulation"`` is :data:`SIMULATION_PFP_SETTINGS`.
PFP_PRESETS: dict[str, dict[str, Any]] = {
    "simulation": SIMULATION_PFP_SETTINGS,
    "paper": {**SIMULATION_PFP_SETTINGS, "period": 2.0, "horizon": 14.0, "field_step": 0.25},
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


@dataclass(frozen=True)
class PlanRecord:
    """What one planner cycle produced, kept for the pictures.

    Attributes
    ----------
    time : float
        Planning instant ``t_now`` [s].
    goal_index : int
        Index of the active goal.
    predicted_times : ndarray (m,)
        Instants of the prediction [s].
    predicted_robot : ndarray (m, 2)
        Predicted robot positions (the PFP start points ``S_j``) [m].
    predicted_robot_cov : ndarray (m, 2, 2)
        Their covariances [m²].
    targets : ndarray (m, 2)
        Target points ``T_j`` [m].
    predicted_obstacles : ndarray (n, m, 2)
        Predicted obstacle positions [m].
    predicted_obstacle_cov : ndarray (n, m, 2, 2)
        Their covariances [m²].
    repulsive_forces : ndarray (m, 2)
        Repulsive forces at the predicted instants [N].
    trajectory_times : ndarray (s,)
        Sample instants of the planned (deformed) trajectory [s].
    trajectory_points : ndarray (s, 2)
        The planned trajectory at those instants [m].
    """

    time: float
    goal_index: int
    predicted_times: FloatArray
    predicted_robot: FloatArray
    predicted_robot_cov: FloatArray
    targets: FloatArray
    predicted_obstacles: FloatArray
    predicted_obstacle_cov: FloatArray
    repulsive_forces: FloatArray
    trajectory_times: FloatArray
    trajectory_points: FloatArray

    @property
    def deformation(self) -> float:
        """Largest distance between a target and its start point [m] (0 without obstacles)."""
        d = self.targets - self.predicted_robot
        return float(np.hypot(d[:, 0], d[:, 1]).max()) if d.size else 0.0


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


def _first_contact(p: FloatArray, v: FloatArray, reach: float, duration: float) -> float | None:
    """Earliest ``s`` in ``[0, duration]`` with ``|p + s v| <= reach``, or ``None``."""
    c = float(p @ p) - reach * reach
    if c <= 0:
        return 0.0
    a = float(v @ v)
    b = float(p @ v)
    disc = b * b - a * c
    if a == 0.0 or b >= 0 or disc < 0:
        return None
    s = (-b - math.sqrt(disc)) / a
    return s if s <= duration else None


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
    x, y = float(position[0]), float(position[1])
    centres = [(-radius, y), (width + radius, y), (x, -radius), (x, height + radius)]
    zero = np.zeros((4, 4))
    return [ObjectEstimate(np.array([cx, cy, 0.0, 0.0]), zero, radius) for cx, cy in centres]


def _record_plan(plan: Any, t: float, goal_index: int, samples: int, n: int) -> PlanRecord:
    traj = plan.trajectory
    ts = np.linspace(max(t, float(traj.t0)), float(traj.tf), samples)
    return PlanRecord(
        time=t,
        goal_index=goal_index,
        predicted_times=np.array(plan.predicted_times, dtype=np.float64),
        predicted_robot=np.array(plan.predicted_robot, dtype=np.float64),
        predicted_robot_cov=np.array(plan.predicted_robot_cov, dtype=np.float64),
        targets=np.array(plan.targets, dtype=np.float64),
        predicted_obstacles=np.array(plan.predicted_obstacles[:n], dtype=np.float64),
        predicted_obstacle_cov=np.array(plan.predicted_obstacle_cov[:n], dtype=np.float64),
        repulsive_forces=np.array(plan.repulsive_forces, dtype=np.float64),
        trajectory_times=ts,
        trajectory_points=np.asarray(traj(ts), dtype=np.float64),
    )


def simulate(
    scenario: Scenario,
    planner: Planner,
    *,
    config: SimulationConfig | None = None,
    seed: int = 0,
    record: bool = True,
    progress: Callable[[float], None] | None = None,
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

    Returns
    -------
    SimulationRun

    Raises
    ------
    ConfigurationError
        If ``scenario`` or ``config`` is not of the expected type.
    """
    cfg = config if config is not None else SimulationConfig()
    if not isinstance(scenario, Scenario):
        raise ConfigurationError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    if not isinstance(cfg, SimulationConfig):
        raise ConfigurationError(f"config must be a SimulationConfig, got {type(cfg).__name__}")
    if not callable(getattr(planner, "plan", None)):
        raise ConfigurationError(f"planner {planner!r} has no plan() method")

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
    robot = scenario.robot_start.copy()
    first = sensors.measure(0, robot, obstacles.positions)
    prior = sensors.velocity_prior(obstacles.velocities)
    estimator = StateEstimator(dt, cfg.sensors, robot, first, prior)
    velocity = np.zeros(2)  # commanded velocity of the previous period [m/s]

    def gaps_now() -> float:
        if n == 0:
            return math.inf
        d = obstacles.positions - robot
        return float((np.hypot(d[:, 0], d[:, 1]) - radii - rr).min())

    times = [0.0]
    path = [robot.copy()]
    obs_path = [obstacles.positions.copy()]
    gaps = [gaps_now()]
    cycles: list[float] = []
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

    record_estimates()
    goal_times: list[float] = []
    goal_index = 0
    collided = False
    collision_time = math.nan
    collision_with = ""
    min_clear = gaps[0]
    min_wall = wall_gap(robot, rr, W, H)
    end_reason = "time limit"

    for k in range(n_steps):
        t = k * dt
        goal = goals[goal_index]
        x, P = estimator.robot_state()
        xs, Ps = estimator.obstacle_states()
        robot_est = ObjectEstimate(x, P, rr)
        obs_est = [ObjectEstimate(xs[i], Ps[i], float(radii[i])) for i in range(n)]
        if cfg.wall_radius is not None:
            obs_est += wall_estimates(x[:2], W, H, cfg.wall_radius)

        start = time.perf_counter()
        plan = planner.plan(t, robot_est, obs_est, goal)
        cycles.append(time.perf_counter() - start)
        traj = plan.trajectory
        t_next = min(t + dt, float(traj.tf))
        step = np.asarray(traj(t_next), dtype=np.float64) - np.asarray(traj(t), dtype=np.float64)
        command = step / dt
        speed = float(np.hypot(*command))
        if speed > cfg.max_speed:
            command *= cfg.max_speed / speed
        if record:
            plans.append(_record_plan(plan, t, goal_index, cfg.trajectory_samples, n))

        # Obstacles move; the robot moves straight at `command`; check the whole period.
        pieces = obstacles.step(dt)
        first_hit: tuple[float, int] | None = None
        for i, obstacle_pieces in enumerate(pieces):
            offset = 0.0
            reach = float(radii[i]) + rr
            for duration, q, w in obstacle_pieces:
                rel = robot + command * offset - q
                rel_v = command - w
                min_clear = min(min_clear, min_gap_linear(rel, rel_v, duration) - reach)
                s = _first_contact(rel, rel_v, reach, duration)
                if s is not None and (first_hit is None or offset + s < first_hit[0]):
                    first_hit = (offset + s, i)
                offset += duration
        robot = robot + command * dt
        wall = wall_gap(robot, rr, W, H)
        min_wall = min(min_wall, wall)
        t_new = (k + 1) * dt

        times.append(t_new)
        path.append(robot.copy())
        obs_path.append(obstacles.positions.copy())
        gaps.append(gaps_now())

        if first_hit is not None:
            collided, collision_time = True, t + first_hit[0]
            collision_with = f"obstacle {first_hit[1]}"
        elif wall < 0:
            collided, collision_time, collision_with = True, t_new, "wall"
        if collided:
            end_reason = "collision"
            record_estimates()
            break

        if np.hypot(*(robot - goal)) <= cfg.goal_tolerance:
            goal_times.append(t_new)
            goal_index += 1
            if goal_index == goals.shape[0]:
                end_reason = "goals"
                record_estimates()
                break

        measurements = sensors.measure(k + 1, robot, obstacles.positions)
        estimator.step((command - velocity) / dt, measurements)
        velocity = command
        record_estimates()
        if progress is not None:
            progress(t_new)

    def stack(items: list[FloatArray], shape: tuple[int, ...]) -> FloatArray:
        return np.array(items, dtype=np.float64) if items else np.zeros((0, *shape))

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
    )
