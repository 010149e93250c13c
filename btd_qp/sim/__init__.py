"""The section-VI simulation: world, sensing, control loop, metrics, pictures, Monte Carlo.

* :mod:`~btd_qp.sim.world` — the walled room, pool-ball obstacles, the robot's goals;
  :func:`default_scenario` (Fig. 4-like) and :func:`random_scenario` (seeded);
* :mod:`~btd_qp.sim.sensing` — noisy multi-rate, lossy measurements and one multi-rate
  Kalman filter per object;
* :mod:`~btd_qp.sim.baselines` — :class:`KhatibPlanner`, the reactive field without
  prediction;
* :mod:`~btd_qp.sim.robot` — the robots that execute the plans: the holonomic particle and a
  unicycle (differential drive) with :class:`UnicycleTracker`, usable on their own;
* :mod:`~btd_qp.sim.loop` — :func:`simulate`, the control loop;
* :mod:`~btd_qp.sim.metrics` — collision, clearance, smoothness, confidence intervals;
* :mod:`~btd_qp.sim.render` — snapshot sheet (PNG) and animation (GIF/MP4); import it
  explicitly (it pulls in matplotlib's animation machinery);
* :mod:`~btd_qp.sim.executors` and :mod:`~btd_qp.sim.montecarlo` — batches on a local
  process pool or a Dask cluster, identical results on either.

See ``docs/simulation.md``.
"""

from __future__ import annotations

from .baselines import KhatibPlanner
from .executors import (
    EXECUTOR_KINDS,
    DaskExecutor,
    Executor,
    ProcessExecutor,
    SerialExecutor,
    make_executor,
)
from .loop import (
    PLANNER_NAMES,
    SIMULATION_PFP_SETTINGS,
    PlanRecord,
    SimulationConfig,
    SimulationRun,
    make_planner,
    simulate,
    simulation_pfp_config,
    wall_estimates,
)
from .metrics import RunMetrics, compute_metrics
from .montecarlo import (
    MonteCarloConfig,
    MonteCarloResult,
    PlannerSummary,
    run_montecarlo,
    run_seed,
)
from .robot import (
    ROBOT_KINDS,
    TrackerGains,
    Unicycle,
    UnicycleLimits,
    UnicycleModel,
    UnicycleTracker,
    track,
)
from .sensing import Measurements, SensorConfig, SensorSuite, StateEstimator
from .world import ObstacleField, Scenario, ScenarioConfig, default_scenario, random_scenario

__all__ = [
    "EXECUTOR_KINDS",
    "PLANNER_NAMES",
    "ROBOT_KINDS",
    "SIMULATION_PFP_SETTINGS",
    "DaskExecutor",
    "Executor",
    "KhatibPlanner",
    "Measurements",
    "MonteCarloConfig",
    "MonteCarloResult",
    "ObstacleField",
    "PlanRecord",
    "PlannerSummary",
    "ProcessExecutor",
    "RunMetrics",
    "Scenario",
    "ScenarioConfig",
    "SensorConfig",
    "SensorSuite",
    "SerialExecutor",
    "SimulationConfig",
    "SimulationRun",
    "StateEstimator",
    "TrackerGains",
    "Unicycle",
    "UnicycleLimits",
    "UnicycleModel",
    "UnicycleTracker",
    "compute_metrics",
    "default_scenario",
    "make_executor",
    "make_planner",
    "random_scenario",
    "run_montecarlo",
    "run_seed",
    "simulate",
    "simulation_pfp_config",
    "track",
    "wall_estimates",
]
