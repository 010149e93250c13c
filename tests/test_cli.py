"""The ``btd-qp`` command line."""

from __future__ import annotations

from pathlib import Path

import pytest

from btd_qp.cli import build_parser, main


def test_help_lists_every_command(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for name in ("demo", "simulate", "montecarlo", "compare"):
        assert name in out


def test_no_command_prints_help_and_fails(capsys) -> None:
    assert main([]) == 2


def test_demo_without_simulation_writes_its_plot(tmp_path: Path, capsys) -> None:
    code = main(["demo", "--no-simulation", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0
    assert (tmp_path / "btd_examples.png").stat().st_size > 10_000
    assert "all agree within their tolerance: True" in out
    assert "op.apply" in out


def test_parser_builds() -> None:
    assert build_parser().prog == "btd-qp"
