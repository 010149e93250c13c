"""Option groups that several ``btd-qp`` commands share: where the output goes, where runs execute.

Each command registers its own options and calls these for the common ones, so that
``--out``, ``--json``, ``--workers``, ``--executor`` and ``--scheduler`` are spelt, checked
and described alike in ``demo``, ``simulate``, ``montecarlo``, ``irsim`` and ``compare``.
"""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING, Any

from ._argtypes import dask_address, positive_int, writable_dir

if TYPE_CHECKING:
    from .sim.executors import Executor

__all__ = [
    "OUTPUT_DIR",
    "add_execution_arguments",
    "add_output_arguments",
    "execution_argv",
    "executor_from",
    "print_json",
]

#: Where the commands write their files unless ``--out`` says otherwise.
OUTPUT_DIR = "btd-qp-output"


def add_output_arguments(
    parser: argparse.ArgumentParser,
    contents: str,
    *,
    json_of: str | None = None,
    animation: str | None = None,
    progress: bool = False,
) -> argparse._ArgumentGroup:
    """Add the "output" group: ``--out`` and, where asked for, ``--json``, ``--no-animation``,
    ``--no-progress``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The command's parser.
    contents : str
        What ``--out`` receives, for the help ("the CSV and the summary").
    json_of : str, optional
        What ``--json`` prints (:func:`print_json`), e.g. "the metrics"; None: the command
        has no ``--json``.
    animation : str, optional
        What ``--no-animation`` skips ("the animation (much faster)"); None: no such option.
    progress : bool
        Add ``--no-progress`` (the progress bar on stderr).

    Returns
    -------
    argparse._ArgumentGroup
        The group, for the command's own output options.
    """
    group = parser.add_argument_group("output")
    group.add_argument(
        "--out",
        type=writable_dir,
        default=OUTPUT_DIR,
        help=f"directory for {contents} (default: ./{OUTPUT_DIR})",
    )
    if json_of is not None:
        group.add_argument(
            "--json", action="store_true", help=f"print {json_of} as one JSON object (only that)"
        )
    if animation is not None:
        group.add_argument("--no-animation", action="store_true", help=f"skip {animation}")
    if progress:
        group.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    return group


def add_execution_arguments(parser: argparse.ArgumentParser, what: str = "the simulations") -> None:
    """Add the "execution" group: ``--workers``, ``--executor``, ``--scheduler``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The command's parser.
    what : str
        What runs on the executor, for the help ("the accuracy pass").
    """
    from .sim.executors import EXECUTOR_KINDS  # here: `btd-qp demo` needs no simulation

    group = parser.add_argument_group("execution")
    group.add_argument(
        "--workers",
        type=positive_int,
        metavar="N",
        help="processes of the local pool (default: number of CPUs)",
    )
    group.add_argument(
        "--executor",
        choices=EXECUTOR_KINDS,
        help=f"executor of {what} (default: dask with --scheduler, else process)",
    )
    group.add_argument(
        "--scheduler",
        type=dask_address,
        metavar="ADDRESS",
        help="Dask scheduler address, e.g. tcp://10.0.0.5:8786 (implies --executor dask)",
    )


def executor_from(args: argparse.Namespace) -> Executor:
    """The executor that the options of :func:`add_execution_arguments` ask for.

    Raises
    ------
    ConfigurationError
        ``--executor dask`` without ``--scheduler``, or a scheduler with another executor.
    """
    from .sim.executors import make_executor

    return make_executor(args.executor, args.workers, args.scheduler)


def execution_argv(args: argparse.Namespace) -> list[str]:
    """The execution options as given, for the command line that reproduces a run.

    ``--scheduler`` alone stands for ``--executor dask --scheduler ...`` (it implies it).
    """
    parts: list[str] = []
    if args.scheduler:
        parts += ["--scheduler", args.scheduler]
    elif args.executor:
        parts += ["--executor", args.executor]
    if args.workers:
        parts += ["--workers", str(args.workers)]
    return parts


def print_json(payload: dict[str, Any]) -> None:
    """Print the ``--json`` document: one strict JSON object on stdout (NaN, inf → ``null``)."""
    from .sim.metrics import json_safe

    print(json.dumps(json_safe(payload), allow_nan=False))
