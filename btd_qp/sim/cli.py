"""``btd-qp simulate``: one section-VI run per planner, its metrics and its pictures.

Examples
--------
``btd-qp simulate`` runs BTD-PFP in the default (Fig. 4-like) scenario, prints its metrics
and writes ``btd-pfp_seed0.gif`` and ``btd-pfp_seed0_snapshots.png`` into
``./btd-qp-output``. ``btd-qp simulate --planner all --json`` runs the three planners (in
parallel on the chosen executor) and prints one JSON object.

The workers render the pictures and send back their bytes, so the files are written by this
process into ``--out`` whichever executor (local pool or a remote Dask cluster) ran them.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .._argtypes import EXIT_INTERRUPTED, command_error, float_range, non_negative_int
from .._cli_groups import (
    add_execution_arguments,
    add_output_arguments,
    executor_from,
    print_json,
)
from ..exceptions import BTDError
from .executors import SerialExecutor
from .loop import (
    PLANNER_NAMES,
    PRESET_NAMES,
    SimulationConfig,
    make_planner,
    simulate,
    simulation_pfp_config,
)
from .robot import ROBOT_KINDS
from .world import Scenario, default_scenario, random_scenario

__all__ = [
    "TIME_LIMIT",
    "SimulateTask",
    "add_arguments",
    "add_execution_arguments",
    "add_run_arguments",
    "add_setup_arguments",
    "run",
    "run_one",
]

#: ``--time-limit``: simulated seconds, positive, at most one simulated day.
TIME_LIMIT = float_range(0.0, 86400.0, lo_open=True, unit=" s")


def _planner_list(
    values: list[str] | None, default: tuple[str, ...], known: tuple[str, ...] = PLANNER_NAMES
) -> tuple[str, ...]:
    if not values:
        return default
    names: list[str] = []
    for v in values:
        for name in v.split(","):
            name = name.strip()
            if name == "all":
                names.extend(known)
            elif name:
                names.append(name)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown planner(s) {', '.join(unknown)}; choose from {', '.join(known)} or all"
        )
    return tuple(dict.fromkeys(names))


def add_run_arguments(
    parser: argparse.ArgumentParser,
    planners: tuple[str, ...],
    *,
    default: str,
    time_limit: float | None,
    time_limit_help: str,
) -> None:
    """``--planner NAME`` and ``--time-limit S``, shared by ``simulate``, ``montecarlo``, ``irsim``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The command's parser.
    planners : tuple of str
        The names ``--planner`` accepts (repeated and/or comma-separated, or ``all``; read them
        with :func:`_planner_list`).
    default : str
        The planners run without ``--planner``, for the help.
    time_limit : float or None
        Default of ``--time-limit`` [s] (None: the command decides).
    time_limit_help : str
        Help of ``--time-limit``.
    """
    parser.add_argument(
        "--planner",
        action="append",
        metavar="NAME",
        help=f"planner(s): {', '.join(planners)} or all; repeat or comma-separate "
        f"(default: {default})",
    )
    parser.add_argument(
        "--time-limit", type=TIME_LIMIT, default=time_limit, metavar="S", help=time_limit_help
    )


def add_setup_arguments(parser: argparse.ArgumentParser) -> None:
    """``--settings paper|simulation`` and ``--robot omni|unicycle`` (shared with ``montecarlo``).

    The planners' preset and the robot that executes the plans.
    """
    group = parser.add_argument_group("planners and robot")
    group.add_argument(
        "--settings",
        choices=PRESET_NAMES,
        default="simulation",
        help="planner preset: 'paper' (the paper's T = 2 s, T_h = 14 s and Fig. 3 layout) or "
        "'simulation' (the tuned values, default); see docs/simulation.md §4",
    )
    group.add_argument(
        "--robot",
        choices=ROBOT_KINDS,
        default="omni",
        help="the robot that executes the plans: the holonomic particle (omni, default) or a "
        "differential-drive robot tracking them (unicycle)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``btd-qp simulate``."""
    add_run_arguments(
        parser,
        PLANNER_NAMES,
        default="btd-pfp",
        time_limit=60.0,
        time_limit_help="simulated seconds at most (default 60)",
    )
    parser.add_argument(
        "--seed",
        type=non_negative_int,
        default=0,
        help="seed of the sensor noise (and of a random scenario), >= 0",
    )
    parser.add_argument(
        "--scenario",
        choices=("default", "random"),
        default="default",
        help="the Fig. 4-like default scenario or a random one drawn from --seed",
    )
    output = add_output_arguments(
        parser,
        "the animation and the snapshot sheet",
        json_of="the metrics",
        animation="the animation (much faster)",
    )
    output.add_argument(
        "--format",
        choices=("auto", "gif", "mp4"),
        default="auto",
        help="animation format; auto = gif (mp4 needs imageio-ffmpeg or an ffmpeg on the PATH)",
    )
    add_setup_arguments(parser)
    add_execution_arguments(parser)


@dataclass(frozen=True)
class SimulateTask:
    """One run of ``btd-qp simulate`` (picklable, for the executors)."""

    planner: str
    scenario: Scenario
    seed: int
    time_limit: float
    animation: str | None  # "gif", "mp4" or None
    snapshots: bool = True
    robot: str = "omni"
    settings: str = "simulation"
    #: Times of the snapshot rows [s]; None: evenly spaced over this run. ``run`` gives every
    #: planner the same times (from the longest run) so that the sheets compare row by row.
    snapshot_times: tuple[float, ...] | None = None
    #: Progress bars on stderr (simulation, rendering) when it is a terminal.
    progress: bool = False


def _simulate(task: SimulateTask, *, record: bool) -> Any:
    from tqdm.auto import tqdm

    config = SimulationConfig(time_limit=task.time_limit)
    pfp = simulation_pfp_config(task.scenario.robot_radius, task.settings)
    planner = make_planner(task.planner, pfp)
    with tqdm(
        total=round(task.time_limit, 1),
        desc=f"simulating {task.planner}",
        unit="s",
        bar_format="{desc}: {n:.1f}/{total:.1f} s simulated [{elapsed}]",
        disable=None if task.progress else True,
        leave=False,
    ) as bar:

        def advance(t: float) -> None:
            bar.update(t - bar.n)

        return simulate(
            task.scenario,
            planner,
            config=config,
            seed=task.seed,
            robot=task.robot,
            record=record,
            progress=advance if task.progress else None,
        )


def run_duration(task: SimulateTask) -> float:
    """Simulated duration of ``task``'s run [s] (not recorded, no pictures: for the sheets)."""
    return float(_simulate(task, record=False).duration)


def run_one(task: SimulateTask) -> dict[str, Any]:
    """Simulate and render one task; returns metrics and the pictures' bytes.

    Returns
    -------
    dict
        ``{"metrics": {...}, "files": {filename: bytes}}``.
    """
    from .render import animate, snapshot_sheet

    run = _simulate(task, record=True)
    files: dict[str, bytes] = {}
    stem = f"{task.planner}_seed{task.seed}" + ("" if task.robot == "omni" else f"_{task.robot}")
    with tempfile.TemporaryDirectory() as tmp:
        if task.snapshots:
            p = snapshot_sheet(run, Path(tmp) / f"{stem}_snapshots.png", times=task.snapshot_times)
            files[p.name] = p.read_bytes()
        if task.animation:
            p = animate(
                run,
                Path(tmp) / f"{stem}.{task.animation}",
                progress=None if task.progress else False,
            )
            files[p.name] = p.read_bytes()
    return {"metrics": run.metrics().to_json_dict(), "files": files}


def _format_metrics(m: dict[str, Any]) -> str:
    def f(key: str, scale: float = 1.0, fmt: str = "{:.3f}") -> str:
        v = m[key]
        return "–" if v is None else fmt.format(v * scale)

    goals = m["goal_times"].replace(";", " s, ") + " s" if m["goal_times"] else "none"
    collision = (
        f"yes, with {m['collision_with']} at {f('collision_time', fmt='{:.2f}')} s"
        if m["collided"]
        else "no"
    )
    return "\n".join(
        [
            f"planner            {m['planner']}  (seed {m['seed']})",
            f"outcome            {m['end_reason']}; goals reached {m['goals_reached']}/"
            f"{m['n_goals']} at {goals}",
            f"collision          {collision}",
            f"min clearance      {f('min_clearance')} m   (walls {f('min_wall_clearance')} m)",
            f"path length        {f('path_length', fmt='{:.2f}')} m in {m['duration']:.1f} s",
            f"max curvature      {f('max_curvature')} 1/m",
            f"RMS jerk           {f('rms_jerk')} m/s³",
            f"lateral accel.     peak {f('peak_lateral_acceleration')} m/s²",
            f"plan switches      largest jump: velocity {f('max_velocity_jump')} m/s, "
            f"acceleration {f('max_acceleration_jump')} m/s² (peak {f('peak_acceleration')} m/s²)",
            f"tracking error     RMS {f('tracking_error_rms', fmt='{:.4f}')} m, max "
            f"{f('tracking_error_max', fmt='{:.4f}')} m  ({m.get('robot', 'omni')} robot)",
            f"planner cycle      mean {f('cycle_time_mean', 1e3)} ms, p99 "
            f"{f('cycle_time_p99', 1e3)} ms over {m['n_cycles']} cycles",
        ]
    )


def _run_tasks(executor: Any, tasks: list[SimulateTask]) -> list[dict[str, Any]]:
    """Run the tasks; several planners' sheets share the snapshot times of the longest run.

    In one process the bars follow the simulation and the rendering; with workers, one bar
    counts the finished runs (all on stderr, shown only on a terminal).
    """
    from tqdm.auto import tqdm

    from .render import snapshot_times

    serial = isinstance(executor, SerialExecutor)
    if len(tasks) > 1 and any(t.snapshots for t in tasks):
        durations = executor.map(run_duration, tasks)  # cheap: not recorded, no pictures
        times = tuple(float(t) for t in snapshot_times(max(durations)))
        tasks = [dataclasses.replace(t, snapshot_times=times) for t in tasks]
    tasks = [dataclasses.replace(t, progress=serial) for t in tasks]
    with tqdm(
        total=len(tasks), desc="simulate + render", unit="run", disable=True if serial else None
    ) as bar:
        return executor.map(run_one, tasks, progress=bar.update)


def run(args: argparse.Namespace) -> int:
    """Execute ``btd-qp simulate``; returns the exit code."""
    from .render import ffmpeg_available

    try:
        planners = _planner_list(args.planner, ("btd-pfp",))
    except argparse.ArgumentTypeError as exc:
        return command_error("simulate", exc)
    fmt = args.format
    if fmt == "mp4" and not ffmpeg_available():
        return command_error(
            "simulate",
            "--format mp4 needs ffmpeg: pip install imageio-ffmpeg (or put ffmpeg on the PATH), "
            "or use gif",
        )
    animation = None if args.no_animation else ("gif" if fmt == "auto" else fmt)
    try:
        scenario = default_scenario() if args.scenario == "default" else random_scenario(args.seed)
        SimulationConfig(time_limit=args.time_limit)  # validate before starting workers
        robot = args.robot
        settings = getattr(args, "settings", "simulation")
        tasks = [
            SimulateTask(
                p, scenario, args.seed, args.time_limit, animation, robot=robot, settings=settings
            )
            for p in planners
        ]
        explicit = args.executor is not None or args.scheduler is not None
        executor = executor_from(args) if explicit or len(tasks) > 1 else SerialExecutor()
        with executor:
            results = _run_tasks(executor, tasks)
    except BTDError as exc:
        return command_error("simulate", exc)
    except KeyboardInterrupt:
        print("btd-qp simulate: interrupted; nothing written", file=sys.stderr)
        return EXIT_INTERRUPTED

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    for result in results:
        paths = []
        for name, data in result["files"].items():
            path = out / name
            path.write_bytes(data)
            paths.append(str(path))
        runs.append({**result["metrics"], "files": paths})

    if args.json:
        payload = {
            "command": "simulate",
            "robot": robot,
            "settings": settings,
            "scenario": scenario.to_dict(),
            "runs": runs,
        }
        print_json(payload)
    else:
        for r in runs:
            print(_format_metrics(r))
            for p in r["files"]:
                print(f"wrote              {p}")
            print()
    return 0
