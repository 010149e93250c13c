"""``btd-qp montecarlo``: many seeded random scenarios for every planner.

Writes ``montecarlo_runs.csv`` (one row per simulation) and ``montecarlo_summary.md`` (the
summary table with 95 % confidence intervals) into ``--out`` and prints the summary, or with
``--json`` one JSON object (summary, paired comparison, throughput, file paths) and nothing
else on stdout. The progress bar goes to stderr.

Example
-------
``btd-qp montecarlo --runs 200 --seed 0 --workers 2`` (local process pool);
``btd-qp montecarlo --runs 200 --scheduler tcp://10.0.0.5:8786`` (a Dask cluster: same
results, seed per run from the base seed and the run index).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from ..exceptions import BTDError
from .cli import (
    _planner_list,
    add_execution_arguments,
    add_robot_argument,
    add_settings_argument,
)
from .executors import make_executor
from .loop import PLANNER_NAMES, SimulationConfig, simulation_pfp_config
from .metrics import json_safe
from .montecarlo import MonteCarloConfig, run_montecarlo
from .world import ScenarioConfig

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``btd-qp montecarlo``."""
    parser.add_argument(
        "--runs", type=int, default=200, help="number of random scenarios (default 200)"
    )
    parser.add_argument("--seed", type=int, default=0, help="base seed of the batch (default 0)")
    parser.add_argument(
        "--planner",
        action="append",
        metavar="NAME",
        help=f"planner(s): {', '.join(PLANNER_NAMES)} or all; repeat or comma-separate "
        "(default: all)",
    )
    parser.add_argument(
        "--time-limit", type=float, default=60.0, metavar="S", help="simulated seconds per run"
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("btd-qp-output"),
        help="directory for the CSV and the summary (default: ./btd-qp-output)",
    )
    parser.add_argument(
        "--json", action="store_true", help="print the summary as one JSON object (only that)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_settings_argument(parser)
    add_robot_argument(parser)
    add_execution_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Execute ``btd-qp montecarlo``; returns the exit code."""
    from tqdm import tqdm

    try:
        planners = _planner_list(args.planner, PLANNER_NAMES)
    except argparse.ArgumentTypeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        settings = getattr(args, "settings", "simulation")
        scenario = ScenarioConfig()
        config = MonteCarloConfig(
            runs=args.runs,
            base_seed=args.seed,
            planners=planners,
            scenario=scenario,
            simulation=SimulationConfig(time_limit=args.time_limit),
            pfp=simulation_pfp_config(scenario.robot_radius, settings),
            robot=args.robot,
        )
        executor = make_executor(args.executor, args.workers, args.scheduler)
    except BTDError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    total = config.runs * len(config.planners)
    bar = tqdm(
        total=total,
        desc=f"montecarlo ({executor.describe()})",
        unit="run",
        file=sys.stderr,
        disable=args.no_progress,
    )
    try:
        with executor:
            result = run_montecarlo(config, executor, progress=bar.update)
    except BTDError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        bar.close()

    command = "btd-qp montecarlo " + " ".join(
        shlex.quote(a) for a in (getattr(args, "_argv", None) or _reconstruct(args))
    )
    out: Path = args.out
    csv_path = result.write_csv(out / "montecarlo_runs.csv")
    md_path = out / "montecarlo_summary.md"
    markdown = result.summary_markdown(command)
    md_path.write_text(markdown)

    if args.json:
        payload = {
            "command": "montecarlo",
            "settings": settings,
            **result.to_json_dict(),
            "files": [str(csv_path), str(md_path)],
        }
        print(json.dumps(json_safe(payload), allow_nan=False))
    else:
        print(markdown)
        print(f"wrote {csv_path}\nwrote {md_path}")
    return 0


def _reconstruct(args: argparse.Namespace) -> list[str]:
    parts = ["--runs", str(args.runs), "--seed", str(args.seed)]
    if getattr(args, "settings", "simulation") != "simulation":
        parts += ["--settings", args.settings]
    if args.planner:
        parts += ["--planner", ",".join(_planner_list(args.planner, PLANNER_NAMES))]
    if args.time_limit != 60.0:
        parts += ["--time-limit", f"{args.time_limit:g}"]
    if args.robot != "omni":
        parts += ["--robot", args.robot]
    if args.scheduler:
        parts += ["--scheduler", args.scheduler]
    elif args.executor:
        parts += ["--executor", args.executor]
    if args.workers:
        parts += ["--workers", str(args.workers)]
    return parts
