"""Monte Carlo comparison of the planners on many seeded random scenarios.

Run ``i`` of a batch with base seed ``s`` has the seed
``SeedSequence(s, spawn_key=(i,)).generate_state(1)[0]``; from it come the scenario
(:func:`~btd_qp.sim.world.random_scenario`) and the sensor noise
(:func:`~btd_qp.sim.loop.simulate`). Every planner runs on the same scenario with the same
noise (common random numbers, which makes the comparison paired). A task is a pure function
of ``(run index, seed, planner, configurations)``, so the results do not depend on the
executor, the number of workers or the order tasks finish in; only the wall-clock cycle
times differ (:attr:`RunMetrics.TIMING_FIELDS`).

The summary gives, per planner, rates with 95 % Wilson score intervals and means with 95 %
Student-t intervals; the maximum curvature, a heavy-tailed quantity, is summarised by its
median with a percentile-bootstrap interval. Paired differences between BTD-PFP and each
other planner use the runs both completed.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import ConfigurationError
from ..pfp import PFPConfig
from .executors import Executor, SerialExecutor
from .loop import PLANNER_NAMES, SimulationConfig, make_planner, simulate, simulation_pfp_config
from .metrics import RunMetrics, bootstrap_interval, t_interval, wilson_interval
from .robot import ROBOT_KINDS
from .world import ScenarioConfig, random_scenario

__all__ = [
    "MonteCarloConfig",
    "MonteCarloResult",
    "PlannerSummary",
    "RunTask",
    "make_tasks",
    "run_montecarlo",
    "run_seed",
    "run_task",
]


def run_seed(base_seed: int, index: int) -> int:
    """Seed of run ``index`` of a batch with ``base_seed`` (independent streams per run)."""
    if index < 0:
        raise ConfigurationError(f"run index must be >= 0, got {index}")
    ss = np.random.SeedSequence(int(base_seed), spawn_key=(int(index),))
    return int(ss.generate_state(1, dtype=np.uint32)[0])


@dataclass(frozen=True)
class MonteCarloConfig:
    """What to run.

    Parameters
    ----------
    runs : int
        Number of random scenarios (each is run by every planner), ``>= 1``.
    base_seed : int
        Seed of the batch.
    planners : tuple of str
        Planner names (:data:`~btd_qp.sim.loop.PLANNER_NAMES`).
    scenario : ScenarioConfig
        Generator of the random scenarios.
    simulation : SimulationConfig
        Loop parameters (time limit, speed limit, sensors).
    pfp : PFPConfig or None
        Planner gains shared by all planners; ``None``:
        :func:`~btd_qp.sim.loop.simulation_pfp_config` for the scenario's robot radius.
    robot : {"omni", "unicycle"}
        The robot that executes the plans (:mod:`btd_qp.sim.robot`).
    """

    runs: int = 200
    base_seed: int = 0
    planners: tuple[str, ...] = PLANNER_NAMES
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    pfp: PFPConfig | None = None
    robot: str = "omni"

    def __post_init__(self) -> None:
        if self.robot not in ROBOT_KINDS:
            raise ConfigurationError(
                f"unknown robot {self.robot!r}; choose one of {', '.join(ROBOT_KINDS)}"
            )
        if isinstance(self.runs, bool) or not isinstance(self.runs, (int, np.integer)):
            raise ConfigurationError(f"runs must be an integer, got {self.runs!r}")
        if self.runs < 1:
            raise ConfigurationError(f"runs must be >= 1, got {self.runs}")
        if not isinstance(self.base_seed, (int, np.integer)) or self.base_seed < 0:
            raise ConfigurationError(
                f"base_seed must be a non-negative integer, got {self.base_seed!r}"
            )
        planners = tuple(self.planners)
        if not planners:
            raise ConfigurationError("at least one planner is needed")
        for name in planners:
            if name not in PLANNER_NAMES:
                raise ConfigurationError(
                    f"unknown planner {name!r}; choose among {', '.join(PLANNER_NAMES)}"
                )
        if len(set(planners)) != len(planners):
            raise ConfigurationError(f"planners are repeated: {planners}")
        object.__setattr__(self, "planners", planners)

    def pfp_config(self) -> PFPConfig:
        """The planners' configuration (see ``pfp``)."""
        if self.pfp is not None:
            return self.pfp
        return simulation_pfp_config(self.scenario.robot_radius)


@dataclass(frozen=True)
class RunTask:
    """One simulation of a batch: everything a worker needs (picklable)."""

    index: int
    seed: int
    planner: str
    scenario: ScenarioConfig
    simulation: SimulationConfig
    pfp: PFPConfig
    robot: str = "omni"


def run_task(task: RunTask) -> RunMetrics:
    """Run one task and return its metrics (the function the executors map)."""
    scenario = random_scenario(task.seed, task.scenario)
    planner = make_planner(task.planner, task.pfp)
    run = simulate(
        scenario, planner, config=task.simulation, seed=task.seed, record=False, robot=task.robot
    )
    return run.metrics(run_index=task.index)


@dataclass(frozen=True)
class PlannerSummary:
    """Statistics of one planner over a batch (intervals are 95 % two-sided)."""

    planner: str
    runs: int
    success_rate: float
    success_ci: tuple[float, float]
    collision_rate: float
    collision_ci: tuple[float, float]
    timeout_rate: float
    wall_collision_rate: float
    min_clearance_mean: float
    min_clearance_ci: tuple[float, float]
    time_to_goals_median: float
    path_length_mean: float
    path_length_ci: tuple[float, float]
    max_curvature_median: float
    max_curvature_ci: tuple[float, float]
    rms_jerk_mean: float
    rms_jerk_ci: tuple[float, float]
    cycle_time_mean: float
    cycle_time_ci: tuple[float, float]
    cycle_time_p99: float
    peak_lateral_acceleration_mean: float = math.nan
    peak_lateral_acceleration_ci: tuple[float, float] = (math.nan, math.nan)
    max_acceleration_jump_median: float = math.nan
    max_velocity_jump_median: float = math.nan
    tracking_error_rms_mean: float = math.nan
    tracking_error_rms_ci: tuple[float, float] = (math.nan, math.nan)
    tracking_error_max: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


def _summarise(planner: str, records: Sequence[RunMetrics]) -> PlannerSummary:
    n = len(records)
    succ = sum(r.success for r in records)
    coll = sum(r.collided for r in records)
    timeouts = sum(r.end_reason == "time limit" for r in records)
    walls = sum(r.collision_with == "wall" for r in records)
    clearance = [r.min_clearance for r in records]
    length = [r.path_length for r in records]
    curvature = [r.max_curvature for r in records]
    jerk = [r.rms_jerk for r in records]
    cycle = [r.cycle_time_mean for r in records]
    p99 = [r.cycle_time_p99 for r in records]
    done = [r.duration for r in records if r.success]
    lateral = [r.peak_lateral_acceleration for r in records]
    tracking = [r.tracking_error_rms for r in records]
    tracking_max = np.asarray([r.tracking_error_max for r in records], dtype=np.float64)
    finite = np.asarray(clearance, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    return PlannerSummary(
        planner=planner,
        runs=n,
        success_rate=succ / n,
        success_ci=wilson_interval(succ, n),
        collision_rate=coll / n,
        collision_ci=wilson_interval(coll, n),
        timeout_rate=timeouts / n,
        wall_collision_rate=walls / n,
        min_clearance_mean=float(finite.mean()) if finite.size else math.nan,
        min_clearance_ci=t_interval(finite),
        time_to_goals_median=float(np.median(done)) if done else math.nan,
        path_length_mean=float(np.mean(length)),
        path_length_ci=t_interval(length),
        max_curvature_median=float(np.median(curvature)),
        max_curvature_ci=bootstrap_interval(curvature, "median"),
        rms_jerk_mean=float(np.mean(jerk)),
        rms_jerk_ci=t_interval(jerk),
        cycle_time_mean=float(np.mean(cycle)),
        cycle_time_ci=t_interval(cycle),
        cycle_time_p99=float(np.mean(p99)),
        peak_lateral_acceleration_mean=float(np.nanmean(lateral)),
        peak_lateral_acceleration_ci=t_interval(lateral),
        max_acceleration_jump_median=float(np.median([r.max_acceleration_jump for r in records])),
        max_velocity_jump_median=float(np.median([r.max_velocity_jump for r in records])),
        tracking_error_rms_mean=float(np.nanmean(tracking)),
        tracking_error_rms_ci=t_interval(tracking),
        tracking_error_max=float(np.nanmax(tracking_max))
        if np.isfinite(tracking_max).any()
        else math.nan,
    )


@dataclass
class MonteCarloResult:
    """Records of a batch and their summaries.

    Attributes
    ----------
    config : MonteCarloConfig
        What was run.
    records : list of RunMetrics
        One per (run, planner), ordered by run index then by ``config.planners``.
    elapsed : float
        Wall time of the whole batch [s].
    executor : str
        Description of the executor that ran it.
    """

    config: MonteCarloConfig
    records: list[RunMetrics]
    elapsed: float
    executor: str

    @property
    def throughput(self) -> float:
        """Simulations per second of wall time [1/s]."""
        return len(self.records) / self.elapsed if self.elapsed > 0 else math.inf

    def by_planner(self, planner: str) -> list[RunMetrics]:
        """The records of one planner, by run index."""
        return [r for r in self.records if r.planner == planner]

    def summaries(self) -> list[PlannerSummary]:
        """One :class:`PlannerSummary` per planner, in ``config.planners`` order."""
        return [_summarise(p, self.by_planner(p)) for p in self.config.planners]

    def paired(self, reference: str = "btd-pfp") -> list[dict[str, Any]]:
        """Paired smoothness comparison of ``reference`` with every other planner.

        Over the runs where both planners reached every goal (same scenario, same noise):
        the fraction where ``reference`` has the lower value and the median difference
        ``reference − other`` with a bootstrap 95 % interval, for the maximum curvature and
        the RMS jerk.
        """
        if reference not in self.config.planners:
            return []
        ref = {r.run_index: r for r in self.by_planner(reference)}
        out: list[dict[str, Any]] = []
        for other in self.config.planners:
            if other == reference:
                continue
            pairs = [
                (ref[r.run_index], r)
                for r in self.by_planner(other)
                if r.success and ref[r.run_index].success
            ]
            row: dict[str, Any] = {"reference": reference, "other": other, "pairs": len(pairs)}
            for metric in ("max_curvature", "rms_jerk"):
                diff = np.array([getattr(a, metric) - getattr(b, metric) for a, b in pairs])
                row[f"{metric}_lower_fraction"] = (
                    float((diff < 0).mean()) if diff.size else math.nan
                )
                row[f"{metric}_median_difference"] = (
                    float(np.median(diff)) if diff.size else math.nan
                )
                row[f"{metric}_difference_ci"] = list(bootstrap_interval(diff, "median"))
            out.append(row)
        return out

    def write_csv(self, path: str | Path) -> Path:
        """Write one row per record (all :class:`RunMetrics` fields); returns the path."""
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        with out.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=RunMetrics.field_names())
            writer.writeheader()
            for r in self.records:
                writer.writerow(r.to_dict())
        return out

    def summary_markdown(self, command: str | None = None) -> str:
        """The summary table (and the paired comparison) as GitHub markdown."""

        def ci(lo_hi: tuple[float, float], scale: float = 1.0, fmt: str = "{:.2f}") -> str:
            lo, hi = lo_hi
            if not (math.isfinite(lo) and math.isfinite(hi)):
                return "–"
            return f"[{fmt.format(lo * scale)}, {fmt.format(hi * scale)}]"

        def num(value: float, fmt: str = "{:.2f}", scale: float = 1.0, unit: str = "") -> str:
            return fmt.format(value * scale) + unit if math.isfinite(value) else "–"

        cfg = self.config
        lines = [
            f"Monte Carlo: {cfg.runs} random scenarios × {len(cfg.planners)} planners "
            f"(base seed {cfg.base_seed}, time limit {cfg.simulation.time_limit:g} s, "
            f"{cfg.robot} robot), "
            f"{self.executor}, {self.elapsed:.1f} s wall, {self.throughput:.2f} runs/s.",
            "",
        ]
        if command:
            lines += [f"Command: `{command}`", ""]
        lines += [
            "| planner | success [95% CI] | collision [95% CI] | wall hits | time limit "
            "| min clearance m, mean [CI] | time to goals s, median | path m, mean "
            "| max curvature 1/m, median [CI] | RMS jerk m/s³, mean [CI] "
            "| cycle ms, mean [CI] | cycle p99 ms |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        pct = "{:.1f}"
        for s in self.summaries():
            lines.append(
                f"| {s.planner} | {num(s.success_rate, pct, 100, '%')} "
                f"{ci(s.success_ci, 100, pct)} "
                f"| {num(s.collision_rate, pct, 100, '%')} {ci(s.collision_ci, 100, pct)} "
                f"| {num(s.wall_collision_rate, pct, 100, '%')} "
                f"| {num(s.timeout_rate, pct, 100, '%')} "
                f"| {num(s.min_clearance_mean)} {ci(s.min_clearance_ci)} "
                f"| {num(s.time_to_goals_median, '{:.1f}')} "
                f"| {num(s.path_length_mean, '{:.1f}')} "
                f"| {num(s.max_curvature_median)} {ci(s.max_curvature_ci)} "
                f"| {num(s.rms_jerk_mean)} {ci(s.rms_jerk_ci)} "
                f"| {num(s.cycle_time_mean, '{:.3f}', 1e3)} {ci(s.cycle_time_ci, 1e3, '{:.3f}')} "
                f"| {num(s.cycle_time_p99, '{:.3f}', 1e3)} |"
            )
        lines += [
            "",
            f"Executed motion ({cfg.robot} robot): peak lateral acceleration, the largest jumps "
            "of the executed plan at a replanning switch, position tracking error:",
            "",
            "| planner | peak lateral accel. m/s², mean [CI] | velocity jump m/s, median "
            "| acceleration jump m/s², median | tracking RMS m, mean [CI] | tracking max m |",
            "|---|---|---|---|---|---|",
        ]
        for s in self.summaries():
            lines.append(
                f"| {s.planner} | {num(s.peak_lateral_acceleration_mean)} "
                f"{ci(s.peak_lateral_acceleration_ci)} "
                f"| {num(s.max_velocity_jump_median, '{:.3f}')} "
                f"| {num(s.max_acceleration_jump_median, '{:.3f}')} "
                f"| {num(s.tracking_error_rms_mean, '{:.4f}')} "
                f"{ci(s.tracking_error_rms_ci, fmt='{:.4f}')} "
                f"| {num(s.tracking_error_max, '{:.4f}')} |"
            )
        paired = self.paired()
        if paired:
            lines += [
                "",
                "Paired smoothness (runs both planners completed; difference = "
                "btd-pfp − other, median [bootstrap 95% CI]):",
                "",
                "| other | pairs | btd-pfp lower max curvature | Δ max curvature 1/m "
                "| btd-pfp lower RMS jerk | Δ RMS jerk m/s³ |",
                "|---|---|---|---|---|---|",
            ]
            for row in paired:
                lines.append(
                    f"| {row['other']} | {row['pairs']} "
                    f"| {num(row['max_curvature_lower_fraction'], '{:.0f}', 100, '%')} "
                    f"| {num(row['max_curvature_median_difference'])} "
                    f"{ci(tuple(row['max_curvature_difference_ci']))} "
                    f"| {num(row['rms_jerk_lower_fraction'], '{:.0f}', 100, '%')} "
                    f"| {num(row['rms_jerk_median_difference'])} "
                    f"{ci(tuple(row['rms_jerk_difference_ci']))} |"
                )
        return "\n".join(lines) + "\n"

    def to_json_dict(self) -> dict[str, Any]:
        """Summary, paired comparison and throughput as plain data (no per-run records)."""
        return {
            "runs": self.config.runs,
            "base_seed": self.config.base_seed,
            "planners": list(self.config.planners),
            "time_limit": self.config.simulation.time_limit,
            "robot": self.config.robot,
            "executor": self.executor,
            "elapsed_s": self.elapsed,
            "throughput_runs_per_s": self.throughput,
            "summary": [s.to_dict() for s in self.summaries()],
            "paired": self.paired(),
        }


def make_tasks(config: MonteCarloConfig) -> list[RunTask]:
    """The tasks of a batch, ordered by run index then planner."""
    pfp = config.pfp_config()
    return [
        RunTask(
            i,
            run_seed(config.base_seed, i),
            p,
            config.scenario,
            config.simulation,
            pfp,
            config.robot,
        )
        for i in range(config.runs)
        for p in config.planners
    ]


def run_montecarlo(
    config: MonteCarloConfig,
    executor: Executor | None = None,
    progress: Callable[[], None] | None = None,
) -> MonteCarloResult:
    """Run a batch.

    Parameters
    ----------
    config : MonteCarloConfig
        Runs, seed, planners and configurations.
    executor : Executor, optional
        Where to run (default :class:`~btd_qp.sim.executors.SerialExecutor`); not closed.
    progress : callable, optional
        Called once per finished simulation (e.g. ``tqdm.update``).

    Returns
    -------
    MonteCarloResult
    """
    if not isinstance(config, MonteCarloConfig):
        raise ConfigurationError(f"config must be a MonteCarloConfig, got {type(config).__name__}")
    ex = executor if executor is not None else SerialExecutor()
    tasks = make_tasks(config)
    start = time.perf_counter()
    records = ex.map(run_task, tasks, progress)
    elapsed = time.perf_counter() - start
    return MonteCarloResult(
        config=config, records=list(records), elapsed=elapsed, executor=ex.describe()
    )
