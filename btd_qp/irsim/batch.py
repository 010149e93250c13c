"""Batches of IR-SIM runs: every planner on the same world and seeds, on any executor.

Run ``i`` of a batch with base seed ``s`` has the seed :func:`btd_qp.sim.montecarlo.run_seed`
``(s, i)``; from it come the sensor noise, IR-SIM's own generator and the jitter of the
obstacles' starts, so every planner meets the same noise and the same starts (a paired
comparison). A task is a pure function of ``(world file, planner, index, seed, jitter, time
limit)``, so the records do not depend on the executor (:mod:`btd_qp.sim.executors`: serial,
local process pool, Dask); only the wall-clock fields differ.

The summary gives, per planner, the success and collision rates with 95 % Wilson score
intervals (IR-SIM's own flags), the time to goal of the successful runs (median, and the
mean with a Student-t interval), and the timing: the planner's cycle (median over runs of
each run's median and p99) next to the world's step time and IR-SIM's own ``env.step``.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import ConfigurationError
from ..sim.executors import Executor, SerialExecutor
from ..sim.metrics import t_interval, wilson_interval
from ..sim.montecarlo import check_batch, run_seed
from .adapter import IRSIM_PLANNERS, IRSimMetrics, run_world
from .world import load_world

__all__ = [
    "IRSimBatchConfig",
    "IRSimBatchResult",
    "IRSimTask",
    "make_tasks",
    "run_batch",
    "run_task",
    "summarise",
]


@dataclass(frozen=True)
class IRSimBatchConfig:
    """One IR-SIM batch: a world, the planners to run in it, and how many seeds of each.

    Parameters
    ----------
    world : str
        World file, or a bundled world's name.
    planners : tuple of str
        Names from :data:`~btd_qp.irsim.IRSIM_PLANNERS`.
    runs : int
        Seeds per planner, ``>= 1``.
    base_seed : int
        Seed of the batch, ``>= 0``.
    jitter : float
        Jitter radius of the movable objects' starts [m], ``>= 0``.
    time_limit : float or None
        Simulated seconds per run; ``None``: the file's ``custom.time_limit``.
    animate : bool
        Render run 0 of every planner to a GIF.
    """

    world: str
    planners: tuple[str, ...] = IRSIM_PLANNERS
    runs: int = 20
    base_seed: int = 0
    jitter: float = 0.0
    time_limit: float | None = None
    animate: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "planners", check_batch(self.runs, self.base_seed, self.planners, IRSIM_PLANNERS)
        )
        j = self.jitter
        if not (isinstance(j, (int, float)) and math.isfinite(j) and j >= 0):
            raise ConfigurationError(f"jitter must be a finite number >= 0 [m], got {j!r}")
        tl = self.time_limit
        if tl is not None and not (isinstance(tl, (int, float)) and math.isfinite(tl) and tl > 0):
            raise ConfigurationError(f"time limit must be a positive number of seconds, got {tl!r}")


@dataclass(frozen=True)
class IRSimTask:
    """One run of a batch (picklable: the world travels as its path)."""

    world: str
    planner: str
    index: int
    seed: int
    jitter: float
    time_limit: float | None
    animate: bool


def run_task(task: IRSimTask) -> tuple[IRSimMetrics, bytes | None]:
    """Run one task: its metrics and, when it was rendered, the GIF's bytes."""
    run = run_world(
        task.world,
        task.planner,
        seed=task.seed,
        run_index=task.index,
        jitter=task.jitter,
        time_limit=task.time_limit,
        animate=task.animate,
    )
    return run.metrics, run.animation


def make_tasks(config: IRSimBatchConfig) -> list[IRSimTask]:
    """The tasks of a batch, ordered by run index then planner (the world is resolved once)."""
    path = str(load_world(config.world).path)
    return [
        IRSimTask(
            path,
            planner,
            i,
            run_seed(config.base_seed, i),
            float(config.jitter),
            config.time_limit,
            config.animate and i == 0,
        )
        for i in range(config.runs)
        for planner in config.planners
    ]


def _median(values: Sequence[float]) -> float:
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else math.nan


def summarise(planner: str, records: Sequence[IRSimMetrics]) -> dict[str, Any]:
    """Statistics of one planner's records (intervals are 95 % two-sided).

    Returns
    -------
    dict
        ``planner``, ``runs``, ``success``/``collisions``/``timeouts`` (counts),
        ``success_rate`` and ``success_ci`` (Wilson), ``collision_rate`` and ``collision_ci``,
        ``time_to_goal_median``, ``time_to_goal_mean`` and ``time_to_goal_ci`` (Student t,
        successful runs) [s], ``min_clearance_mean``, ``path_length_mean``,
        ``max_curvature_median``, ``rms_jerk_mean``, ``cycle_time_median`` and
        ``cycle_time_p99`` (medians over the runs) [s], ``irsim_step_median`` [s] and
        ``step_time`` [s].
    """
    n = len(records)
    if n == 0:
        raise ConfigurationError(f"no records for planner {planner!r}")
    succ = sum(r.success for r in records)
    coll = sum(r.collided for r in records)
    timeouts = sum(r.end_reason == "time limit" for r in records)
    times = [r.time for r in records if r.success]
    return {
        "planner": planner,
        "runs": n,
        "success": succ,
        "collisions": coll,
        "timeouts": timeouts,
        "success_rate": succ / n,
        "success_ci": list(wilson_interval(succ, n)),
        "collision_rate": coll / n,
        "collision_ci": list(wilson_interval(coll, n)),
        "time_to_goal_median": _median(times),
        "time_to_goal_mean": float(np.mean(times)) if times else math.nan,
        "time_to_goal_ci": list(t_interval(times)),
        "min_clearance_mean": float(np.mean([r.min_clearance for r in records])),
        "path_length_mean": float(np.mean([r.path_length for r in records])),
        "max_curvature_median": _median([r.max_curvature for r in records]),
        "rms_jerk_mean": float(np.mean([r.rms_jerk for r in records])),
        "cycle_time_median": _median([r.cycle_time_median for r in records]),
        "cycle_time_p99": _median([r.cycle_time_p99 for r in records]),
        "irsim_step_median": _median([r.irsim_step_median for r in records]),
        "step_time": float(records[0].step_time),
    }


@dataclass
class IRSimBatchResult:
    """Records, GIFs and summaries of a batch.

    Attributes
    ----------
    config : IRSimBatchConfig
        What was run.
    world_path : str
        The world file.
    records : list of IRSimMetrics
        One per (run, planner), ordered by run index then planner.
    animations : dict
        Planner → GIF bytes of its run 0 (when rendered).
    elapsed : float
        Wall time [s].
    executor : str
        Where it ran.
    """

    config: IRSimBatchConfig
    world_path: str
    records: list[IRSimMetrics]
    animations: dict[str, bytes]
    elapsed: float
    executor: str

    def by_planner(self, planner: str) -> list[IRSimMetrics]:
        """The records of one planner, by run index."""
        return [r for r in self.records if r.planner == planner]

    def summaries(self) -> list[dict[str, Any]]:
        """:func:`summarise` of every planner, in ``config.planners`` order."""
        return [summarise(p, self.by_planner(p)) for p in self.config.planners]

    def to_json_dict(self) -> dict[str, Any]:
        """The batch as plain data: ``runs`` (one record per run) and ``summary``."""
        cfg = self.config
        return {
            "world": self.world_path,
            "planners": list(cfg.planners),
            "n_runs": cfg.runs,
            "base_seed": cfg.base_seed,
            "jitter": cfg.jitter,
            "time_limit": cfg.time_limit,
            "executor": self.executor,
            "elapsed_s": self.elapsed,
            "runs": [r.to_record() for r in self.records],
            "summary": self.summaries(),
        }

    def write_csv(self, path: str | Path) -> Path:
        """One row per run (every :class:`IRSimMetrics` field); returns the path."""
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        with out.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=IRSimMetrics.field_names())
            writer.writeheader()
            for r in self.records:
                writer.writerow(r.to_dict())
        return out

    def summary_markdown(self, command: str | None = None) -> str:
        """The summary table as GitHub markdown."""
        cfg = self.config
        name = Path(self.world_path).stem
        lines = [
            f"IR-SIM world `{name}`: {cfg.runs} seeds × {len(cfg.planners)} planners "
            f"(base seed {cfg.base_seed}, jitter {cfg.jitter:g} m), {self.executor}, "
            f"{self.elapsed:.1f} s wall.",
            "",
        ]
        if command:
            lines += [f"Command: `{command}`", ""]
        lines += [
            "| planner | success [95% CI] | collisions [95% CI] | time-outs "
            "| time to goal s, median (mean [CI]) | min clearance m, mean "
            "| cycle ms, median / p99 | IR-SIM step ms (step time) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for s in self.summaries():
            lines.append(_row(s))
        return "\n".join(lines) + "\n"


def _pct(rate: float, ci: Sequence[float]) -> str:
    return f"{100 * rate:.0f}% [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"


def _num(v: float, fmt: str = "{:.1f}", scale: float = 1.0) -> str:
    return fmt.format(v * scale) if math.isfinite(v) else "–"


def _row(s: dict[str, Any]) -> str:
    lo, hi = s["time_to_goal_ci"]
    mean_ci = (
        f"{_num(s['time_to_goal_mean'])} [{_num(lo)}, {_num(hi)}]"
        if math.isfinite(lo)
        else _num(s["time_to_goal_mean"])
    )
    return (
        f"| {s['planner']} "
        f"| {s['success']}/{s['runs']} = {_pct(s['success_rate'], s['success_ci'])} "
        f"| {s['collisions']}/{s['runs']} = {_pct(s['collision_rate'], s['collision_ci'])} "
        f"| {s['timeouts']} "
        f"| {_num(s['time_to_goal_median'])} ({mean_ci}) "
        f"| {_num(s['min_clearance_mean'], '{:.2f}')} "
        f"| {_num(s['cycle_time_median'], '{:.2f}', 1e3)} / "
        f"{_num(s['cycle_time_p99'], '{:.2f}', 1e3)} "
        f"| {_num(s['irsim_step_median'], '{:.2f}', 1e3)} "
        f"({_num(s['step_time'], '{:.0f}', 1e3)} ms) |"
    )


def run_batch(
    config: IRSimBatchConfig,
    executor: Executor | None = None,
    progress: Callable[[], None] | None = None,
) -> IRSimBatchResult:
    """Run a batch.

    Parameters
    ----------
    config : IRSimBatchConfig
        World, planners, seeds, jitter.
    executor : Executor, optional
        Where to run (default :class:`~btd_qp.sim.executors.SerialExecutor`); not closed.
    progress : callable, optional
        Called once per finished run.

    Raises
    ------
    ConfigurationError
        A bad configuration or a world the adapter cannot run (checked here, before any
        task is sent to a worker).
    """
    if not isinstance(config, IRSimBatchConfig):
        raise ConfigurationError(f"config must be an IRSimBatchConfig, got {type(config).__name__}")
    world = load_world(config.world)
    world.make_env().end(ending_time=0.0)  # IR-SIM's own checks, once, in this process
    tasks = make_tasks(config)
    ex = executor if executor is not None else SerialExecutor()
    start = time.perf_counter()
    results = ex.map(run_task, tasks, progress)
    elapsed = time.perf_counter() - start
    records = [m for m, _ in results]
    animations = {m.planner: gif for m, gif in results if gif is not None}
    return IRSimBatchResult(
        config=config,
        world_path=str(world.path),
        records=records,
        animations=animations,
        elapsed=elapsed,
        executor=ex.describe(),
    )
