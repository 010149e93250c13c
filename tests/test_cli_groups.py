"""The option groups the commands share: the reconstructed command line means the same run."""

from __future__ import annotations

import argparse

import pytest

from btd_qp._argtypes import CommandParser
from btd_qp._cli_groups import add_execution_arguments, add_output_arguments, execution_argv


def _parser() -> argparse.ArgumentParser:
    parser = CommandParser(prog="btd-qp test")
    add_output_arguments(parser, "the files", json_of="the result", progress=True)
    add_execution_arguments(parser)
    return parser


def _resolved(args: argparse.Namespace) -> tuple[str, int | None, str | None]:
    """What ``make_executor`` builds from the options (kind, pool size, scheduler)."""
    kind = args.executor or ("dask" if args.scheduler else "process")
    return kind, args.workers, args.scheduler


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["--workers", "3"],
        ["--executor", "serial"],
        ["--executor", "process", "--workers", "2"],
        ["--scheduler", "tcp://10.0.0.5:8786"],
        ["--executor", "dask", "--scheduler", "tcp://10.0.0.5:8786"],
    ],
)
def test_execution_argv_reproduces_the_same_executor(argv: list[str], tmp_path) -> None:
    parser = _parser()
    first = parser.parse_args([*argv, "--out", str(tmp_path)])
    again = parser.parse_args([*execution_argv(first), "--out", str(tmp_path)])
    assert _resolved(again) == _resolved(first)


def test_output_group_has_only_the_options_asked_for(tmp_path) -> None:
    args = _parser().parse_args(["--out", str(tmp_path), "--json", "--no-progress"])
    assert args.out == tmp_path and args.json and args.no_progress
    assert not hasattr(args, "no_animation")
    with pytest.raises(SystemExit):
        _parser().parse_args(["--no-animation"])
