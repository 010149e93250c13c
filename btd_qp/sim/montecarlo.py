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

Nothing finished is lost: with ``out``, :func:`run_montecarlo` appends every finished
simulation to ``montecarlo_runs.csv`` as it arrives (flushed), records a simulation whose
worker process died twice, or that raised, in ``montecarlo_failed.csv`` and goes on, and
on Ctrl-C raises :class:`MonteCarloInterrupted` carrying the partial result. ``resume=True``
continues a batch from its CSV; since every task is a pure function of its run index, the
resumed batch's results are those of an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import _accel
from ..exceptions import ConfigurationError
from ..pfp import PFPConfig
from .executors import Executor, SerialExecutor, TaskFailure
from .loop import PLANNER_NAMES, SimulationConfig, make_planner, simulate, simulation_pfp_config
from .metrics import RunMetrics, bootstrap_interval, t_interval, wilson_interval
from .robot import ROBOT_KINDS
from .world import ScenarioConfig, random_scenario

__all__ = [
    "BATCH_JSON",
    "FAILED_CSV",
    "RUNS_CSV",
    "FailedRun",
    "MonteCarloConfig",
    "MonteCarloInterrupted",
    "MonteCarloResult",
    "PlannerSummary",
    "RunTask",
    "check_batch",
    "iter_tasks",
    "load_batch",
    "make_tasks",
    "read_records",
    "run_montecarlo",
    "run_seed",
    "run_task",
]

#: File names of a batch written into ``out`` by :func:`run_montecarlo`.
RUNS_CSV = "montecarlo_runs.csv"
FAILED_CSV = "montecarlo_failed.csv"
BATCH_JSON = "montecarlo_batch.json"


def run_seed(base_seed: int, index: int) -> int:
    """Seed of run ``index`` of a batch with ``base_seed`` (independent streams per run)."""
    if index < 0:
        raise ConfigurationError(f"run index must be >= 0, got {index}")
    ss = np.random.SeedSequence(int(base_seed), spawn_key=(int(index),))
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def check_batch(
    runs: object, base_seed: object, planners: Sequence[str], known: Sequence[str]
) -> tuple[str, ...]:
    """Check a batch's size, seed and planner names; return the planners as a tuple.

    Shared by every batch of the project (:class:`MonteCarloConfig`, the IR-SIM batches).

    Raises
    ------
    ConfigurationError
        ``runs`` not an integer ≥ 1, ``base_seed`` not an integer ≥ 0, no planner, an
        unknown or a repeated planner.
    """
    if isinstance(runs, bool) or not isinstance(runs, (int, np.integer)):
        raise ConfigurationError(f"runs must be an integer, got {runs!r}")
    if runs < 1:
        raise ConfigurationError(f"runs must be >= 1, got {runs}")
    if isinstance(base_seed, bool) or not isinstance(base_seed, (int, np.integer)) or base_seed < 0:
        raise ConfigurationError(
            f"base_seed (the seed) must be a non-negative integer, got {base_seed!r}"
        )
    names = tuple(planners)
    if not names:
        raise ConfigurationError("at least one planner is needed")
    unknown = [p for p in names if p not in known]
    if unknown:
        raise ConfigurationError(
            f"unknown planner(s) {', '.join(map(repr, unknown))}; choose among {', '.join(known)}"
        )
    if len(set(names)) != len(names):
        raise ConfigurationError(f"planners are repeated: {names}")
    return names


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
        object.__setattr__(
            self, "planners", check_batch(self.runs, self.base_seed, self.planners, PLANNER_NAMES)
        )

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


#: Planners built in this process, by (name, configuration): a worker builds each once (the
#: BTD-PFP constructor precomputes its operator, ~15 ms) and :func:`simulate` starts every
#: run afresh (``reset()``, ``set_room()``), so a reused planner gives the same run.
_PLANNERS: dict[tuple[str, PFPConfig, str], Any] = {}


def _planner(name: str, config: PFPConfig) -> Any:
    """``make_planner(name, config)``, built once per process and configuration."""
    try:
        key = (name, config, _accel.requested())
        hash(key)
    except TypeError:  # pragma: no cover - a configuration holding arrays
        return make_planner(name, config)
    planner = _PLANNERS.get(key)
    if planner is None:
        if len(_PLANNERS) >= 16:
            _PLANNERS.clear()
        planner = _PLANNERS[key] = make_planner(name, config)
    return planner


def run_task(task: RunTask) -> RunMetrics:
    """Run one task and return its metrics (the function the executors map)."""
    scenario = random_scenario(task.seed, task.scenario)
    planner = _planner(task.planner, task.pfp)
    run = simulate(
        scenario, planner, config=task.simulation, seed=task.seed, record=False, robot=task.robot
    )
    return run.metrics(run_index=task.index)


#: A two-sided confidence interval ``(low, high)``.
Interval = tuple[float, float]


@dataclass(frozen=True)
class PlannerSummary:
    """Statistics of one planner over a batch (intervals are 95 % two-sided)."""

    planner: str
    runs: int
    success_rate: float
    success_ci: Interval
    collision_rate: float
    collision_ci: Interval
    timeout_rate: float
    wall_collision_rate: float
    min_clearance_mean: float
    min_clearance_ci: Interval
    time_to_goals_median: float
    path_length_mean: float
    path_length_ci: Interval
    max_curvature_median: float
    max_curvature_ci: Interval
    rms_jerk_mean: float
    rms_jerk_ci: Interval
    cycle_time_mean: float
    cycle_time_ci: Interval
    cycle_time_p99: float
    peak_lateral_acceleration_mean: float = math.nan
    peak_lateral_acceleration_ci: Interval = (math.nan, math.nan)
    max_acceleration_jump_median: float = math.nan
    max_velocity_jump_median: float = math.nan
    tracking_error_rms_mean: float = math.nan
    tracking_error_rms_ci: Interval = (math.nan, math.nan)
    tracking_error_max: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


def _summarise(planner: str, records: Sequence[RunMetrics]) -> PlannerSummary:
    n = len(records)
    if n == 0:  # an interrupted batch, or every run of this planner failed
        nan, nans = math.nan, (math.nan, math.nan)
        values = {
            f.name: (nans if f.name.endswith("_ci") else nan)
            for f in dataclasses.fields(PlannerSummary)
        }
        return PlannerSummary(**{**values, "planner": planner, "runs": 0})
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


@dataclass(frozen=True)
class FailedRun:
    """A simulation of a batch that gave no metrics.

    Attributes
    ----------
    run_index : int
    planner : str
    seed : int
    reason : str
        One line: the exception the run raised, or how its worker process died (it is
        run a second time on a fresh worker before it is recorded as failed).
    """

    run_index: int
    planner: str
    seed: int
    reason: str

    @classmethod
    def field_names(cls) -> list[str]:
        """CSV columns of ``montecarlo_failed.csv``."""
        return [f.name for f in dataclasses.fields(cls)]


@dataclass
class MonteCarloResult:
    """Records of a batch and their summaries.

    Attributes
    ----------
    config : MonteCarloConfig
        What was run.
    records : list of RunMetrics
        One per finished (run, planner), ordered by run index then by ``config.planners``.
    elapsed : float
        Wall time of this session of the batch [s] (a resumed batch: since the resume).
    executor : str
        Description of the executor that ran it.
    failed : list of FailedRun
        Simulations that gave no metrics (not in ``records``, not in the statistics).
    interrupted : bool
        The batch was stopped (Ctrl-C) before every simulation ran.
    resumed : int
        Records read back from a previous session's CSV (``resume=True``).
    """

    config: MonteCarloConfig
    records: list[RunMetrics]
    elapsed: float
    executor: str
    failed: list[FailedRun] = field(default_factory=list)
    interrupted: bool = False
    resumed: int = 0

    @property
    def expected(self) -> int:
        """Simulations of the whole batch (runs × planners)."""
        return self.config.runs * len(self.config.planners)

    @property
    def complete(self) -> bool:
        """Every simulation of the batch has its metrics."""
        return len(self.records) == self.expected

    @property
    def throughput(self) -> float:
        """Simulations finished per second of wall time in this session [1/s]."""
        n = len(self.records) - self.resumed
        return n / self.elapsed if self.elapsed > 0 else math.inf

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
        ref = {r.run_index: r for r in self.by_planner(reference) if r.success}
        out: list[dict[str, Any]] = []
        for other in self.config.planners:
            if other == reference:
                continue
            pairs = [
                (ref[r.run_index], r)
                for r in self.by_planner(other)
                if r.success and r.run_index in ref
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
        _write_rows(out, RunMetrics.field_names(), (r.to_dict() for r in self.records))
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
        if not self.complete:
            state = "INTERRUPTED" if self.interrupted else "INCOMPLETE"
            lines += [
                f"**{state}**: {len(self.records)} of {self.expected} simulations have "
                f"metrics, {len(self.failed)} failed; the statistics below cover the "
                "finished ones only (continue with `--resume`).",
                "",
            ]
        if self.resumed:
            lines += [f"Resumed: {self.resumed} simulations read from a previous session.", ""]
        if self.failed:
            lines += ["Failed simulations (no metrics):", ""]
            lines += [
                f"- run {f.run_index} ({f.planner}, seed {f.seed}): {f.reason}"
                for f in self.failed[:20]
            ]
            if len(self.failed) > 20:
                lines.append(f"- … and {len(self.failed) - 20} more ({FAILED_CSV})")
            lines.append("")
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
            "simulations": self.expected,
            "finished": len(self.records),
            "failed": [dataclasses.asdict(f) for f in self.failed],
            "interrupted": self.interrupted,
            "resumed": self.resumed,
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


class MonteCarloInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped a batch; ``result`` holds what finished (``interrupted=True``).

    A :class:`KeyboardInterrupt`, so a script that does not catch it still stops.
    """

    def __init__(self, result: MonteCarloResult) -> None:
        super().__init__(
            f"interrupted: {len(result.records)} of {result.expected} simulations finished"
        )
        self.result = result


def iter_tasks(config: MonteCarloConfig, skip: Iterable[tuple[int, str]] = ()) -> Iterator[RunTask]:
    """The tasks of a batch, lazily, ordered by run index then planner.

    Parameters
    ----------
    config : MonteCarloConfig
    skip : iterable of (run index, planner)
        Tasks already done (a resumed batch).
    """
    pfp = config.pfp_config()
    done = set(skip)
    for i in range(config.runs):
        seed = run_seed(config.base_seed, i)
        for p in config.planners:
            if (i, p) not in done:
                yield RunTask(i, seed, p, config.scenario, config.simulation, pfp, config.robot)


def make_tasks(config: MonteCarloConfig) -> list[RunTask]:
    """The tasks of a batch, ordered by run index then planner."""
    return list(iter_tasks(config))


# --------------------------------------------------------------------------- files
def _write_rows(path: Path, columns: list[str], rows: Iterable[dict[str, Any]]) -> None:
    """Write a CSV atomically (a temporary file renamed over ``path``)."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow(row)
    os.replace(tmp, path)


def _parse_field(kind: str, text: str) -> Any:
    kinds = {k.strip() for k in kind.split("|")}
    if text == "" and "None" in kinds:
        return None
    if "bool" in kinds:
        if text not in ("True", "False"):
            raise ValueError(f"not a boolean: {text!r}")
        return text == "True"
    if "int" in kinds:
        return int(text)
    if "float" in kinds:
        return float(text)
    return text


def read_records(path: str | Path) -> tuple[list[RunMetrics], int]:
    """Read the :class:`RunMetrics` rows of a batch CSV back.

    Returns
    -------
    records : list of RunMetrics
        Every complete row, values exactly as written (floats round-trip through ``repr``).
    unreadable : int
        Rows that could not be read (e.g. the last line of a batch killed mid-write).
    """
    kinds = {f.name: str(f.type) for f in dataclasses.fields(RunMetrics)}
    records: list[RunMetrics] = []
    bad = 0
    with Path(path).open(newline="") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames != RunMetrics.field_names():
            raise ConfigurationError(
                f"{path} is not a Monte Carlo CSV of this version (columns "
                f"{reader.fieldnames} instead of {RunMetrics.field_names()})"
            )
        for row in reader:
            try:
                if None in row or any(v is None for v in row.values()):
                    raise ValueError("short or long row")
                records.append(RunMetrics(**{k: _parse_field(kinds[k], v) for k, v in row.items()}))
            except (TypeError, ValueError):
                bad += 1
    return records, bad


def _fingerprint(config: MonteCarloConfig) -> str:
    """Hash of everything that determines a run's result but the number of runs."""
    text = repr(dataclasses.replace(config, runs=1, pfp=config.pfp_config()))
    return hashlib.sha256(text.encode()).hexdigest()


def _batch_header(config: MonteCarloConfig) -> dict[str, Any]:
    return {
        "runs": config.runs,
        "base_seed": int(config.base_seed),
        "planners": list(config.planners),
        "time_limit": config.simulation.time_limit,
        "robot": config.robot,
        "fingerprint": _fingerprint(config),
    }


def load_batch(config: MonteCarloConfig, out: str | Path) -> list[RunMetrics]:
    """The finished records of the batch in ``out``, checked against ``config``.

    Raises
    ------
    ConfigurationError
        No batch in ``out``, or one run with other settings (or more runs).
    """
    out = Path(out)
    header_path, runs_path = out / BATCH_JSON, out / RUNS_CSV
    if not header_path.is_file() or not runs_path.is_file():
        raise ConfigurationError(
            f"nothing to resume in {out}: no {BATCH_JSON} and {RUNS_CSV} from an earlier batch"
        )
    try:
        old = json.loads(header_path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigurationError(f"cannot read {header_path}: {exc}") from exc
    new = _batch_header(config)
    differ = [k for k in ("base_seed", "planners", "time_limit", "robot") if old.get(k) != new[k]]
    if differ or old.get("fingerprint") != new["fingerprint"]:
        what = ", ".join(f"{k} {old.get(k)!r} (now {new[k]!r})" for k in differ)
        raise ConfigurationError(
            f"the batch in {out} was run with other settings "
            f"({what or 'scenario, simulation or planner settings'}); "
            "resume it with the same options, or choose another --out"
        )
    records, _ = read_records(runs_path)
    beyond = [r for r in records if r.run_index >= config.runs]
    if beyond:
        raise ConfigurationError(
            f"the batch in {out} already has run {max(r.run_index for r in beyond)}; "
            f"--runs {config.runs} is smaller than the batch"
        )
    unique: dict[tuple[int, str], RunMetrics] = {}
    for r in records:
        if r.planner in config.planners and r.seed == run_seed(config.base_seed, r.run_index):
            unique[(r.run_index, r.planner)] = r
    return list(unique.values())


def _ordered(config: MonteCarloConfig, records: Iterable[RunMetrics]) -> list[RunMetrics]:
    order = {p: j for j, p in enumerate(config.planners)}
    return sorted(records, key=lambda r: (r.run_index, order[r.planner]))


# --------------------------------------------------------------------------- the batch
def run_montecarlo(
    config: MonteCarloConfig,
    executor: Executor | None = None,
    progress: Callable[[], None] | None = None,
    *,
    out: str | Path | None = None,
    resume: bool = False,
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
    out : str or Path, optional
        Folder of the batch files: :data:`RUNS_CSV` (one row per finished simulation,
        appended and flushed as each arrives, rewritten in run order at the end),
        :data:`FAILED_CSV` (simulations without metrics) and :data:`BATCH_JSON` (what the
        batch is, for ``resume``). ``None``: nothing is written.
    resume : bool
        Continue the batch in ``out``: its finished simulations are read back, the others
        (failed ones included) are run. The configuration must be the batch's (``runs``
        may be larger, which extends it).

    Returns
    -------
    MonteCarloResult
        Its ``failed`` lists the simulations that raised or whose worker died twice.

    Raises
    ------
    ConfigurationError
        Bad arguments, nothing to resume, or a batch with other settings in ``out``.
    MonteCarloInterrupted
        On Ctrl-C (a ``KeyboardInterrupt``), after stopping the workers; the files in
        ``out`` hold every simulation that finished, and ``.result`` the partial result.
    """
    if not isinstance(config, MonteCarloConfig):
        raise ConfigurationError(f"config must be a MonteCarloConfig, got {type(config).__name__}")
    if resume and out is None:
        raise ConfigurationError("resume=True needs the batch's folder (out)")
    ex = executor if executor is not None else SerialExecutor()
    folder = Path(out) if out is not None else None
    previous: list[RunMetrics] = []
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        if resume:
            previous = load_batch(config, folder)
        _write_rows(folder / RUNS_CSV, RunMetrics.field_names(), (r.to_dict() for r in previous))
        _write_rows(folder / FAILED_CSV, FailedRun.field_names(), ())
        (folder / BATCH_JSON).write_text(json.dumps(_batch_header(config), indent=1) + "\n")
    records = list(previous)
    failed: list[FailedRun] = []
    in_flight: dict[int, RunTask] = {}

    done = {(r.run_index, r.planner) for r in previous}

    def feed() -> Iterator[RunTask]:
        for pos, task in enumerate(iter_tasks(config, done)):
            in_flight[pos] = task
            yield task

    start = time.perf_counter()
    interrupted = False
    with contextlib.ExitStack() as files:
        runs_w = failed_w = None
        if folder is not None:
            runs_fh = files.enter_context((folder / RUNS_CSV).open("a", newline=""))
            failed_fh = files.enter_context((folder / FAILED_CSV).open("a", newline=""))
            runs_w = csv.DictWriter(runs_fh, fieldnames=RunMetrics.field_names())
            failed_w = csv.DictWriter(failed_fh, fieldnames=FailedRun.field_names())
        try:
            with contextlib.closing(ex.imap_unordered(run_task, feed())) as results:
                for pos, value in results:
                    task = in_flight.pop(pos)
                    if isinstance(value, TaskFailure):
                        fail = FailedRun(task.index, task.planner, task.seed, value.reason)
                        failed.append(fail)
                        if failed_w is not None:
                            failed_w.writerow(dataclasses.asdict(fail))
                            failed_fh.flush()
                    else:
                        records.append(value)
                        if runs_w is not None:
                            runs_w.writerow(value.to_dict())
                            runs_fh.flush()
                    if progress is not None:
                        progress()
        except KeyboardInterrupt:
            interrupted = True
    elapsed = time.perf_counter() - start
    result = MonteCarloResult(
        config=config,
        records=_ordered(config, records),
        elapsed=elapsed,
        executor=ex.describe(),
        failed=sorted(failed, key=lambda f: (f.run_index, config.planners.index(f.planner))),
        interrupted=interrupted,
        resumed=len(previous),
    )
    if folder is not None:
        # Rewritten in run order, interrupted or not: a Ctrl-C that lands between a
        # record's arrival and its row's flush would otherwise leave the file one row
        # short of ``result.records`` (the count the interrupt message reports).
        result.write_csv(folder / RUNS_CSV)
        if result.failed:
            _write_rows(
                folder / FAILED_CSV,
                FailedRun.field_names(),
                (dataclasses.asdict(f) for f in result.failed),
            )
        else:
            (folder / FAILED_CSV).unlink(missing_ok=True)
    if interrupted:
        raise MonteCarloInterrupted(result) from None
    return result
