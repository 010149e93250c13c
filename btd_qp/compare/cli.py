"""``btd-qp compare``: the solver comparison from the command line.

Examples
--------
::

    btd-qp compare --quick                          # tiny grid, smoke run (minutes)
    btd-qp compare --out results/compare            # the default grid (see docs)
    btd-qp compare --families square,linear --sizes 16,256 --methods 'kkt,cvxpy:*'
    btd-qp compare --methods 'qpsolvers:osqp,qpsolvers:osqp(eps_abs=1e-6)' --settings high
    btd-qp compare --executor dask --scheduler tcp://10.0.0.5:8786 --json
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from typing import Any

from .._argtypes import (
    EXIT_INTERRUPTED,
    command_error,
    float_range,
    int_list,
    int_range,
    writable_dir,
)
from .._cli_groups import add_execution_arguments, execution_argv, executor_from
from ..exceptions import BTDError
from .families import FAMILIES
from .sweep import DEFAULT_SIZES, MAX_SIZE, QUICK_SIZES, SETTINGS, comparison_methods

__all__ = ["add_arguments", "run"]

_DEFAULT_REPEATS = 3
#: ``--quick`` repeats: enough for a spread (min–max) next to each median.
_QUICK_REPEATS = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``btd-qp compare`` on ``parser``."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        f"families: {', '.join(FAMILIES)}\n"
        "methods: 'kkt', 'operator', 'cvxpy:<SOLVER>', 'qpsolvers:<solver>', "
        "'compiled:<SOLVER>' (see --list); glob patterns such as 'cvxpy:*' and variants with "
        "options such as 'cvxpy:OSQP(max_iter=1)' are accepted.\n"
        "The accuracy pass runs in parallel (process pool or Dask); the timing pass runs "
        "serially, each combination in a child process with a time limit. Results are "
        "written to --out after every size; Ctrl-C writes what was measured and exits 130."
    )
    g = parser.add_argument_group("grid")
    g.add_argument(
        "--families", default="all", help="comma-separated problem families (default: all)"
    )
    g.add_argument(
        "--sizes",
        type=int_list(4, MAX_SIZE),
        default=None,
        help="comma-separated numbers of segments k (default: "
        f"{','.join(map(str, DEFAULT_SIZES))}; --quick: "
        f"{','.join(map(str, QUICK_SIZES))})",
    )
    g.add_argument(
        "--methods",
        default="all",
        help="comma-separated method names or glob patterns (default: all)",
    )
    g.add_argument(
        "--settings",
        default=",".join(SETTINGS),
        help="comma-separated named solver settings: default,high",
    )
    g.add_argument(
        "--repeats",
        type=int_range(0, 1000),
        default=None,
        help=f"timing repeats, medians and min–max reported (default {_DEFAULT_REPEATS}; "
        f"--quick: {_QUICK_REPEATS}; 0: accuracy pass only)",
    )
    g.add_argument(
        "--seeds",
        type=int_list(0),
        default=[0],
        help="comma-separated seeds, one problem per seed (default: 0)",
    )
    g.add_argument(
        "--quick",
        action="store_true",
        help=f"a tiny grid for a smoke run (k = 4, 8; {_QUICK_REPEATS} repeats)",
    )
    add_execution_arguments(parser, "the accuracy pass")
    r = parser.add_argument_group("timing")
    r.add_argument(
        "--timeout",
        type=float_range(0.0, 86400.0, unit=" s"),
        default=30.0,
        help="time limit of one method on one problem, in every pass [s] (default 30; "
        "0: none, and nothing runs in a separate process)",
    )
    r.add_argument(
        "--skip-above",
        type=float_range(0.0, 86400.0, lo_open=True, unit=" s"),
        default=1.0,
        help="skip a method at larger sizes once a cold solve took longer [s] (default 1)",
    )
    r.add_argument(
        "--blas-threads",
        type=int_range(0, 1024),
        default=1,
        help="BLAS threads of this process during the run (default 1, as the "
        "solvers are single-threaded; 0: leave BLAS alone)",
    )
    o = parser.add_argument_group("output")
    o.add_argument(
        "--out",
        type=writable_dir,
        default=None,
        help="output folder (default: ./compare-results)",
    )
    o.add_argument(
        "--json",
        action="store_true",
        help="print the results as JSON on stdout (progress stays on stderr)",
    )
    o.add_argument("--no-plots", action="store_true", help="do not draw the PNG plots")
    o.add_argument("--no-progress", action="store_true", help="no progress bars")
    o.add_argument(
        "--replot",
        action="store_true",
        help="rewrite the summary and plots in --out from its measurements.csv and "
        "results.json, without running anything",
    )
    o.add_argument(
        "--list",
        action="store_true",
        help="list the families and the methods available here, and exit",
    )


def _command(args: argparse.Namespace, sizes: list[int], repeats: int) -> str:
    parts = [
        "btd-qp",
        "compare",
        "--families",
        args.families,
        "--sizes",
        ",".join(map(str, sizes)),
        "--methods",
        args.methods,
        "--settings",
        args.settings,
        "--repeats",
        str(repeats),
        "--seeds",
        ",".join(map(str, args.seeds)),
        "--out",
        str(args.out),
    ]
    return shlex.join(parts + execution_argv(args))


def run(args: argparse.Namespace) -> int:
    """Run ``btd-qp compare``; returns the exit status (0 ok, 2 bad input)."""
    from .report import markdown_summary, read_result, result_json, write_report
    from .sweep import ComparisonInterrupted, run_comparison

    if args.list:
        print("families:")
        for f in FAMILIES.values():
            print(f"  {f.name:9s} {f.description}")
        print("methods:")
        for m in comparison_methods():
            print(f"  {m}")
        return 0
    if args.out is None:  # checked here, not by argparse, so that --list needs no folder
        try:
            args.out = writable_dir("compare-results")
        except argparse.ArgumentTypeError as exc:
            return command_error("compare", f"argument --out: {exc}")
    if args.replot:
        try:
            old = read_result(args.out)
        except (OSError, ValueError, KeyError) as exc:
            return command_error("compare", f"cannot read a comparison in {args.out}: {exc}")
        paths = write_report(old, args.out, plots=not args.no_plots)
        print(f"rewrote {', '.join(str(p) for p in paths.values())}")
        return 0
    sizes = args.sizes or (list(QUICK_SIZES) if args.quick else list(DEFAULT_SIZES))
    repeats = args.repeats
    if repeats is None:
        repeats = _QUICK_REPEATS if args.quick else _DEFAULT_REPEATS
    command = _command(args, sizes, repeats)

    def checkpoint(partial: Any) -> None:  # measurements so far, in case the sweep dies
        write_report(partial, args.out, plots=False, command=command)

    try:
        with executor_from(args) as executor:
            result = run_comparison(
                families=None if args.families == "all" else args.families,
                sizes=sizes,
                methods=None if args.methods == "all" else args.methods,
                settings=args.settings,
                repeats=repeats,
                seeds=args.seeds,
                executor=executor,
                timeout_s=args.timeout if args.timeout > 0 else None,
                skip_above_s=args.skip_above,
                blas_threads_timing=args.blas_threads if args.blas_threads > 0 else None,
                progress=not args.no_progress,
                checkpoint=checkpoint,
            )
    except ComparisonInterrupted as stop:
        paths = write_report(stop.result, args.out, plots=False, command=command)
        n = sum(1 for r in stop.result.summary() if r.get("start") == "cold")
        print(
            f"btd-qp compare: interrupted: {n} measured combinations written to "
            f"{paths['measurements']} and {paths['summary_md']}",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    except BTDError as exc:
        return command_error("compare", exc)
    paths = write_report(result, args.out, plots=not args.no_plots, command=command)
    if args.json:
        doc: dict[str, Any] = result_json(result)
        doc["outputs"] = {k: str(v) for k, v in paths.items()}
        doc["command"] = command
        json.dump(doc, sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        text = markdown_summary(result, command)
        head = text.split("\n## ", 2)
        print("\n## ".join(head[:2]))
        print(f"\nfull summary: {paths['summary_md']}")
        print(f"every measurement: {paths['measurements']}")
    return 0
