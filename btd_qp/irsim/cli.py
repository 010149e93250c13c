"""``btd-qp irsim``: the project's planners, and IR-SIM's own RVO and SFM, in an IR-SIM world.

Examples
--------
``btd-qp irsim crossing`` runs every planner 20 times (seeds from base seed 0) in the bundled
``crossing`` world, prints the summary table, and writes ``irsim_crossing_runs.csv``,
``irsim_crossing_summary.md`` and a GIF of run 0 of each planner into ``--out``.
``btd-qp irsim my_world.yaml --planner btd-pfp,rvo --runs 50 --jitter 0.5 --json`` prints one
JSON object (``runs``: one record per run; ``summary``: per planner, with Wilson intervals)
and nothing else on stdout. ``btd-qp irsim --list`` lists the bundled worlds.

A world the adapter cannot run gets one line, ``btd-qp irsim: error: <file>: <entry>:
<what>``, and exit code 2.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from .._argtypes import command_error, float_range, non_negative_int, positive_int
from .._cli_groups import (
    add_execution_arguments,
    add_output_arguments,
    execution_argv,
    executor_from,
    print_json,
)
from ..exceptions import BTDError
from ..sim.cli import _planner_list, add_run_arguments
from .adapter import IRSIM_PLANNERS

__all__ = ["add_arguments", "parse_planners", "run"]


def parse_planners(values: list[str] | None) -> tuple[str, ...]:
    """``--planner`` values (repeated and/or comma-separated, ``all``) as a tuple of names.

    Raises
    ------
    argparse.ArgumentTypeError
        On an unknown name.
    """
    return _planner_list(values, IRSIM_PLANNERS, IRSIM_PLANNERS)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``btd-qp irsim``."""
    parser.add_argument(
        "world",
        nargs="?",
        help="IR-SIM world file (YAML) or the name of a bundled world (see --list)",
    )
    add_run_arguments(
        parser,
        IRSIM_PLANNERS,
        default="all",
        time_limit=None,
        time_limit_help="simulated seconds per run "
        "(default: the file's custom.time_limit, else 60)",
    )
    parser.add_argument(
        "--runs", type=positive_int, default=20, help="seeds per planner (default 20)"
    )
    parser.add_argument(
        "--seed", type=non_negative_int, default=0, help="base seed of the batch (default 0)"
    )
    parser.add_argument(
        "--jitter",
        type=float_range(0.0, 100.0, unit=" m"),
        default=0.0,
        metavar="R",
        help="move every movable obstacle's start by up to R metres, per seed (default 0)",
    )
    add_output_arguments(
        parser,
        "the CSV, the summary and the GIFs",
        json_of="the runs and the summary",
        animation="the GIFs of run 0",
        progress=True,
    )
    parser.add_argument("--list", action="store_true", help="list the bundled worlds and exit")
    add_execution_arguments(parser)


def _list_worlds() -> int:
    from .world import bundled_worlds, load_world

    for name, path in bundled_worlds().items():
        w = load_world(path)
        print(f"{name:10s} {w.robot_kinematics:5s} {w.description}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Execute ``btd-qp irsim``; returns the exit code."""
    from tqdm import tqdm

    from .batch import IRSimBatchConfig, run_batch

    try:
        if args.list:
            return _list_worlds()
        if not args.world:
            print(
                "error: a world file or a bundled world's name is required (see --list)",
                file=sys.stderr,
            )
            return 2
        try:
            planners = parse_planners(args.planner)
        except argparse.ArgumentTypeError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        config = IRSimBatchConfig(
            world=args.world,
            planners=planners,
            runs=args.runs,
            base_seed=args.seed,
            jitter=args.jitter,
            time_limit=args.time_limit,
            animate=not args.no_animation,
        )
        executor = executor_from(args)
        bar = tqdm(
            total=config.runs * len(config.planners),
            desc=f"irsim ({executor.describe()})",
            unit="run",
            file=sys.stderr,
            disable=args.no_progress,
        )
        try:
            with executor:
                result = run_batch(config, executor, progress=bar.update)
        finally:
            bar.close()
    except BTDError as exc:
        return command_error("irsim", exc)

    name = Path(result.world_path).stem
    out = Path(args.out)
    files = [str(result.write_csv(out / f"irsim_{name}_runs.csv"))]
    command = "btd-qp irsim " + " ".join(shlex.quote(a) for a in _reconstruct(args, planners))
    markdown = result.summary_markdown(command)
    md_path = out / f"irsim_{name}_summary.md"
    md_path.write_text(markdown)
    files.append(str(md_path))
    for planner, gif in result.animations.items():
        path = out / f"irsim_{name}_{planner}.gif"
        path.write_bytes(gif)
        files.append(str(path))

    if args.json:
        payload = {"command": "irsim", **result.to_json_dict(), "files": files}
        print_json(payload)
    else:
        print(markdown)
        for f in files:
            print(f"wrote {f}")
    return 0


def _reconstruct(args: argparse.Namespace, planners: tuple[str, ...]) -> list[str]:
    parts = [str(args.world), "--planner", ",".join(planners), "--runs", str(args.runs)]
    parts += ["--seed", str(args.seed)]
    if args.jitter:
        parts += ["--jitter", f"{args.jitter:g}"]
    if args.time_limit is not None:
        parts += ["--time-limit", f"{args.time_limit:g}"]
    return parts + execution_argv(args)
