"""``btd-qp compare``: the solver comparison from the command line.

Examples
--------
::

    btd-qp compare --quick                          # tiny grid, smoke run (~1 min)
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

from ..exceptions import BTDError
from .families import FAMILIES
from .sweep import DEFAULT_SIZES, QUICK_SIZES, SETTINGS, comparison_methods

__all__ = ["add_arguments", "run"]

_DEFAULT_REPEATS = 3


def _ints(text: str) -> list[int]:
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from exc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``btd-qp compare`` on ``parser``."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        f"families: {', '.join(FAMILIES)}\n"
        "methods: 'kkt', 'operator', 'cvxpy:<SOLVER>', 'qpsolvers:<solver>', "
        "'compiled:<SOLVER>' (see --list); glob patterns such as 'cvxpy:*' and variants with "
        "options such as 'cvxpy:OSQP(max_iter=1)' are accepted.\n"
        "The accuracy pass runs in parallel (process pool or Dask); the timing pass runs "
        "serially in this process."
    )
    g = parser.add_argument_group("grid")
    g.add_argument(
        "--families", default="all", help="comma-separated problem families (default: all)"
    )
    g.add_argument(
        "--sizes",
        type=_ints,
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
        type=int,
        default=None,
        help=f"timing repeats, medians reported (default {_DEFAULT_REPEATS}; "
        "--quick: 1; 0: accuracy pass only)",
    )
    g.add_argument(
        "--seeds",
        type=_ints,
        default=[0],
        help="comma-separated seeds, one problem per seed (default: 0)",
    )
    g.add_argument(
        "--quick", action="store_true", help="a tiny grid for a smoke run (k = 4, 8; one repeat)"
    )
    r = parser.add_argument_group("execution")
    r.add_argument(
        "--executor",
        choices=("process", "dask", "serial"),
        default=None,
        help="where the accuracy pass runs (default: process, or dask with --scheduler)",
    )
    r.add_argument(
        "--workers", type=int, default=None, help="processes of the local pool (default: all cores)"
    )
    r.add_argument("--scheduler", default=None, help="Dask scheduler address")
    r.add_argument(
        "--timeout",
        type=float,
        default=30.0,
        help="time limit of one method on one problem [s] (default 30; 0: none)",
    )
    r.add_argument(
        "--skip-above",
        type=float,
        default=1.0,
        help="skip a method at larger sizes once a cold solve took longer [s] (default 1)",
    )
    r.add_argument(
        "--blas-threads",
        type=int,
        default=1,
        help="BLAS threads of this process during the run (default 1, as the "
        "solvers are single-threaded; 0: leave BLAS alone)",
    )
    o = parser.add_argument_group("output")
    o.add_argument(
        "--out", default="compare-results", help="output folder (default: ./compare-results)"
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
        args.out,
    ]
    if args.executor:
        parts += ["--executor", args.executor]
    if args.workers:
        parts += ["--workers", str(args.workers)]
    if args.scheduler:
        parts += ["--scheduler", args.scheduler]
    return shlex.join(parts)


def run(args: argparse.Namespace) -> int:
    """Run ``btd-qp compare``; returns the exit status (0 ok, 2 bad input)."""
    from .report import markdown_summary, read_result, result_json, write_report
    from .sweep import run_comparison

    if args.list:
        print("families:")
        for f in FAMILIES.values():
            print(f"  {f.name:9s} {f.description}")
        print("methods:")
        for m in comparison_methods():
            print(f"  {m}")
        return 0
    if args.replot:
        try:
            old = read_result(args.out)
        except (OSError, ValueError, KeyError) as exc:
            print(
                f"btd-qp compare: error: cannot read a comparison in {args.out}: {exc}",
                file=sys.stderr,
            )
            return 2
        paths = write_report(old, args.out, plots=not args.no_plots)
        print(f"rewrote {', '.join(str(p) for p in paths.values())}")
        return 0
    sizes = args.sizes or (list(QUICK_SIZES) if args.quick else list(DEFAULT_SIZES))
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else _DEFAULT_REPEATS)
    try:
        result = run_comparison(
            families=None if args.families == "all" else args.families,
            sizes=sizes,
            methods=None if args.methods == "all" else args.methods,
            settings=args.settings,
            repeats=repeats,
            seeds=args.seeds,
            executor=args.executor,
            workers=args.workers,
            scheduler=args.scheduler,
            timeout_s=args.timeout if args.timeout > 0 else None,
            skip_above_s=args.skip_above,
            blas_threads_timing=args.blas_threads if args.blas_threads > 0 else None,
            progress=not args.no_progress,
        )
    except BTDError as exc:
        print(f"btd-qp compare: error: {exc}", file=sys.stderr)
        return 2
    command = _command(args, sizes, repeats)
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
