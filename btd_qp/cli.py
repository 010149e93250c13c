"""The ``btd-qp`` command: ``demo``, ``simulate``, ``montecarlo``, ``compare``.

Each sub-command lives in its own module that provides ``add_arguments(parser)`` and
``run(args) -> int``; this file only wires them, importing each lazily so that
``btd-qp --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from importlib import metadata

from ._argtypes import EXIT_INTERRUPTED, CommandParser, command_error
from .exceptions import BTDError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("btd_qp.demo", "deform the paper's Fig. 2/3 examples, cross-check solvers, simulate"),
    "simulate": ("btd_qp.sim.cli", "run one section-VI simulation: metrics, animation, snapshots"),
    "montecarlo": ("btd_qp.sim.montecarlo_cli", "many seeded scenarios for every planner"),
    "compare": ("btd_qp.compare.cli", "compare every installed solver on BTD problem families"),
    "irsim": ("btd_qp.irsim.cli", "run the planners in an IR-SIM world, judged by IR-SIM"),
}


def package_version() -> str:
    """The installed distribution's version (package metadata), else ``btd_qp.__version__``."""
    try:
        return metadata.version("btd-qp")
    except metadata.PackageNotFoundError:  # a source checkout on sys.path, not installed
        from . import __version__

        return __version__


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser with every sub-command registered."""
    parser = CommandParser(
        prog="btd-qp",
        description="Bézier Trajectory Deformation as convex optimisation (Hilario et al., 2011).",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:  # a sub-command whose module is missing is reported, not fatal
            p.set_defaults(_missing=f"{name} is unavailable: {exc}")
            continue
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``btd-qp`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if getattr(args, "_missing", None):
        print(args._missing, file=sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print(f"btd-qp {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # the reader of stdout went away (`btd-qp ... | head`)
        _silence_stdout()
        return 1
    except (BTDError, OSError) as exc:  # a bad input or a full disk: one line, no traceback
        return command_error(args.command, f"{type(exc).__name__}: {exc}")


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's final flush stays quiet."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # no real stdout
        pass


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
