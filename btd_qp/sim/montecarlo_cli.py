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
import shlex
import sys
from pathlib import Path

from .._argtypes import EXIT_INTERRUPTED, command_error, non_negative_int, positive_int
from .._cli_groups import (
    add_execution_arguments,
    add_output_arguments,
    execution_argv,
    executor_from,
    print_json,
)
from ..exceptions import BTDError
from .cli import _planner_list, add_run_arguments, add_setup_arguments
from .loop import PLANNER_NAMES, SimulationConfig, simulation_pfp_config
from .montecarlo import (
    FAILED_CSV,
    MonteCarloConfig,
    MonteCarloInterrupted,
    load_batch,
    run_montecarlo,
)
from .world import ScenarioConfig

__all__ = ["add_arguments", "run"]

SUMMARY_MD = "montecarlo_summary.md"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``btd-qp montecarlo``."""
    parser.add_argument(
        "--runs",
        type=positive_int,
        default=200,
        help="number of random scenarios (default 200)",
    )
    parser.add_argument(
        "--seed", type=non_negative_int, default=0, help="base seed of the batch (default 0)"
    )
    add_run_arguments(
        parser,
        PLANNER_NAMES,
        default="all",
        time_limit=60.0,
        time_limit_help="simulated seconds per run (default 60)",
    )
    output = add_output_arguments(
        parser, "the CSV and the summary", json_of="the summary", progress=True
    )
    output.add_argument(
        "--resume",
        action="store_true",
        help="continue the batch in --out from its CSV (same options; a larger --runs "
        "extends it); failed simulations are run again",
    )
    add_setup_arguments(parser)
    add_execution_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Execute ``btd-qp montecarlo``; returns the exit code.

    0: every simulation has its metrics; 1: some failed (listed in ``montecarlo_failed.csv``
    and the summary); 2: bad options; 130: interrupted (the partial summary is written).
    """
    from tqdm import tqdm

    try:
        planners = _planner_list(args.planner, PLANNER_NAMES)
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
        done = len(load_batch(config, args.out)) if args.resume else 0  # refuse before starting
        executor = executor_from(args)
    except (BTDError, argparse.ArgumentTypeError) as exc:
        return command_error("montecarlo", exc)

    out: Path = args.out
    command = "btd-qp montecarlo " + " ".join(
        shlex.quote(a) for a in (getattr(args, "_argv", None) or _reconstruct(args))
    )
    total = config.runs * len(config.planners)
    bar = tqdm(
        total=total,
        initial=done,
        desc=f"montecarlo ({executor.describe()})",
        unit="run",
        file=sys.stderr,
        disable=args.no_progress,
    )
    interrupted = False
    try:
        with executor:
            result = run_montecarlo(
                config, executor, progress=bar.update, out=out, resume=args.resume
            )
    except MonteCarloInterrupted as stop:
        result, interrupted = stop.result, True
    except BTDError as exc:
        return command_error("montecarlo", exc)
    finally:
        bar.close()

    if executor.retried:
        print(
            f"btd-qp montecarlo: warning: a worker process died; {executor.retried} "
            "simulation(s) were run again on a fresh worker",
            file=sys.stderr,
        )
    csv_path = out / "montecarlo_runs.csv"
    md_path = out / SUMMARY_MD
    markdown = result.summary_markdown(command)
    md_path.write_text(markdown)
    if interrupted:
        print(
            f"btd-qp montecarlo: interrupted: {len(result.records)} of {result.expected} "
            f"simulations finished, in {csv_path} (partial summary {md_path}); "
            "continue with --resume",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED

    files = [str(csv_path), str(md_path)] + ([str(out / FAILED_CSV)] if result.failed else [])
    if args.json:
        payload = {
            "command": "montecarlo",
            "settings": settings,
            **result.to_json_dict(),
            "files": files,
        }
        print_json(payload)
    else:
        print(markdown)
        print("\n".join(f"wrote {f}" for f in files))
    if result.failed:
        print(
            f"btd-qp montecarlo: warning: {len(result.failed)} of {result.expected} "
            f"simulations failed (first: {result.failed[0].reason}); listed in "
            f"{out / FAILED_CSV}; run them again with --resume",
            file=sys.stderr,
        )
        return 1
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
    return parts + execution_argv(args)
