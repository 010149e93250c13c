"""Every bad command line ends in one error line and a non-zero exit, never a traceback.

In-process through ``btd_qp.cli.main`` (fast; argparse exits with ``SystemExit(2)``), and a
few through ``python -m btd_qp.cli`` to see the real stderr and exit status.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from btd_qp.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def paths(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    return {
        "FILE": str(a_file),
        "UNDER_FILE": str(a_file / "sub"),
        "UNWRITABLE": "/proc/btd-qp-test" if Path("/proc").is_dir() else str(a_file / "x"),
        "OK": str(tmp_path / "out"),
    }


# (command line, words the error line must contain); FILE etc. are replaced by paths
BAD = [
    # demo
    ("demo --out FILE", "is a file"),
    ("demo --out UNDER_FILE", "is a file"),
    ("demo --out UNWRITABLE", "not writable"),
    ("demo --frobnicate", "unrecognized arguments"),
    # simulate
    ("simulate --seed -1", "--seed: expected an integer >= 0"),
    ("simulate --scenario random --seed -1", "--seed: expected an integer >= 0"),
    ("simulate --seed 1.5", "--seed: expected an integer"),
    ("simulate --time-limit 1e308", "--time-limit"),
    ("simulate --time-limit 0", "--time-limit"),
    ("simulate --time-limit nan", "--time-limit"),
    ("simulate --time-limit -3", "--time-limit"),
    ("simulate --time-limit 0.01", "shorter than one control period"),
    ("simulate --out FILE", "is a file"),
    ("simulate --out UNDER_FILE", "is a file"),
    ("simulate --out UNWRITABLE", "not writable"),
    ("simulate --workers 0", "--workers: expected an integer >= 1"),
    ("simulate --scheduler notanaddress", "Dask scheduler address"),
    ("simulate --scheduler tcp://host:99999", "Dask scheduler address"),
    ("simulate --planner astar", "unknown planner"),
    ("simulate --executor mpi", "invalid choice"),
    ("simulate --format avi", "invalid choice"),
    ("simulate --robot tank", "invalid choice"),
    ("simulate --settings fast", "invalid choice"),
    # montecarlo
    ("montecarlo --runs 1e12", "--runs: expected an integer"),
    ("montecarlo --runs 0", "--runs: expected an integer >= 1"),
    ("montecarlo --runs -5", "--runs: expected an integer >= 1"),
    ("montecarlo --seed -1", "--seed: expected an integer >= 0"),
    ("montecarlo --time-limit 1e308", "--time-limit"),
    ("montecarlo --time-limit inf", "--time-limit"),
    ("montecarlo --out FILE", "is a file"),
    ("montecarlo --out UNDER_FILE", "is a file"),
    ("montecarlo --out UNWRITABLE", "not writable"),
    ("montecarlo --scheduler notanaddress", "Dask scheduler address"),
    ("montecarlo --workers -2", "--workers"),
    ("montecarlo --planner pfp,rrt --runs 1", "unknown planner"),
    ("montecarlo --resume --out OK", "nothing to resume"),
    ("montecarlo --executor dask", "needs a scheduler"),
    ("montecarlo --robot tank", "invalid choice"),
    ("montecarlo --settings fast", "invalid choice"),
    ("montecarlo --executor serial --scheduler tcp://127.0.0.1:8786", "--executor dask"),
    # compare
    ("compare --seeds -1", "--seeds: expected an integer >= 0"),
    ("compare --seeds ''", "--seeds: expected comma-separated integers"),
    ("compare --sizes ''", "--sizes: expected comma-separated integers"),
    ("compare --sizes 2", "--sizes: expected an integer between 4"),
    ("compare --sizes 4,abc", "--sizes: expected an integer"),
    ("compare --sizes 100000000", "--sizes: expected an integer between 4 and"),
    ("compare --timeout -1", "--timeout"),
    ("compare --timeout 1e308", "--timeout"),
    ("compare --skip-above -1", "--skip-above"),
    ("compare --skip-above 0", "--skip-above"),
    ("compare --blas-threads -3", "--blas-threads"),
    ("compare --repeats -1", "--repeats"),
    ("compare --workers 0", "--workers"),
    ("compare --scheduler notanaddress", "Dask scheduler address"),
    ("compare --out FILE", "is a file"),
    ("compare --out UNDER_FILE", "is a file"),
    ("compare --out UNWRITABLE", "not writable"),
    ("compare --families nope --out OK", "nope"),
    ("compare --methods cvxpy:FOO --out OK --families square", "FOO"),
    ("compare --settings extreme --out OK --families square", "extreme"),
    ("compare --replot --out OK", "cannot read a comparison"),
    # top level
    ("frobnicate", "invalid choice"),
]


def _argv(line: str, paths: dict[str, str]) -> list[str]:
    import shlex

    return [paths.get(w, w) for w in shlex.split(line)]


@pytest.mark.parametrize(("line", "words"), BAD, ids=[b[0] for b in BAD])
def test_bad_command_line_is_one_error_line(line, words, paths, capsys):
    argv = _argv(line, paths)
    if argv[0] in ("simulate", "montecarlo", "demo") and "--out" not in argv:
        argv += ["--out", paths["OK"]]
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse
        code = exc.code
    captured = capsys.readouterr()
    assert code not in (0, None)
    lines = [ln for ln in captured.err.splitlines() if ln.strip()]
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("btd-qp"), lines[0]
    assert "error:" in lines[0] and words in lines[0], lines[0]
    assert "Traceback" not in captured.err + captured.out
    assert not Path(paths["OK"], "montecarlo_runs.csv").exists()  # nothing started


SUBPROCESS = [
    "simulate --scenario random --seed -1",
    "montecarlo --time-limit 1e308",
    "montecarlo --runs 1000000000000 --out UNDER_FILE",
    "compare --sizes ''",
]


@pytest.mark.parametrize("line", SUBPROCESS)
def test_bad_command_line_in_a_real_process(line, paths):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-m", "btd_qp.cli", *_argv(line, paths)],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "error:" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_a_huge_batch_starts_without_building_every_task(tmp_path, capsys, monkeypatch):
    """``--runs 10**12``: the tasks are generated as they are submitted (interrupted at once)."""
    from btd_qp.sim import montecarlo

    def stop(task):
        raise KeyboardInterrupt

    monkeypatch.setattr(montecarlo, "run_task", stop)
    argv = ["montecarlo", "--runs", str(10**12), "--executor", "serial", "--no-progress"]
    code = main([*argv, "--planner", "pfp", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 130 and "0 of 1000000000000 simulations finished" in err


def test_compare_list_needs_no_writable_folder_and_a_closed_pipe_is_quiet(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    readonly = "/proc" if Path("/proc").is_dir() else str(tmp_path)
    proc = subprocess.run(
        f"{sys.executable} -m btd_qp.cli compare --list | head -1",
        shell=True,
        capture_output=True,
        text=True,
        env=env,
        cwd=readonly,
        timeout=60,
    )
    assert proc.stdout == "families:\n" and proc.stderr == ""
