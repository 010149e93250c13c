"""Monte Carlo under faults: a killed worker, Ctrl-C, and resuming a batch from its CSV.

The batches are tiny (a few simulations of 1-2 simulated seconds); the subprocess tests run
the real command line, find the pool's worker processes in /proc and signal them.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from btd_qp.cli import main
from btd_qp.sim.executors import ProcessExecutor, SerialExecutor, TaskFailure
from btd_qp.sim.loop import SimulationConfig
from btd_qp.sim.montecarlo import (
    BATCH_JSON,
    RUNS_CSV,
    MonteCarloConfig,
    MonteCarloInterrupted,
    read_records,
    run_montecarlo,
)

ROOT = Path(__file__).resolve().parents[1]
linux = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")


# --------------------------------------------------------------------------- executors
def _die_on_three(x: int) -> int:
    if x == 3:
        os.kill(os.getpid(), signal.SIGKILL)
    return x * x


def _die_once(arg: tuple[int, str]) -> int:
    x, marker = arg
    if x == 2 and not os.path.exists(marker):
        Path(marker).touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return x * x


def _raise_on_one(x: int) -> int:
    if x == 1:
        raise ValueError("one is bad")
    return x


def test_a_task_that_kills_its_worker_fails_alone_and_the_others_finish():
    with ProcessExecutor(2, start_method="fork") as ex:
        got = dict(ex.imap_unordered(_die_on_three, range(8)))
        assert ex.retried >= 1
        # the pool was replaced: the executor still works
        assert ex.map(_die_on_three, [4, 5]) == [16, 25]
    assert sorted(got) == list(range(8))
    failure = got.pop(3)
    assert isinstance(failure, TaskFailure) and failure.lost_worker
    assert "signal 9" in failure.reason and "on the retry" in failure.reason
    assert got == {i: i * i for i in got}


def test_a_worker_that_died_once_is_retried_with_the_same_result(tmp_path):
    marker = str(tmp_path / "died")
    with ProcessExecutor(2, start_method="fork") as ex:
        out = ex.map(_die_once, [(i, marker) for i in range(6)])
        assert ex.retried >= 1
    assert Path(marker).exists()  # it did die once
    assert out == [i * i for i in range(6)]


def test_exceptions_are_yielded_not_raised_and_map_raises_them():
    got = dict(SerialExecutor().imap_unordered(_raise_on_one, range(3)))
    assert got[0] == 0 and got[2] == 2
    assert isinstance(got[1], TaskFailure) and "ValueError: one is bad" in got[1].reason
    with pytest.raises(ValueError, match="one is bad"):
        SerialExecutor().map(_raise_on_one, range(3))


def test_items_are_consumed_lazily():
    drawn = []

    def endless():
        i = 0
        while True:
            drawn.append(i)
            yield i
            i += 1

    with ProcessExecutor(1, start_method="fork") as ex:
        results = ex.imap_unordered(abs, endless())
        firsts = [next(results) for _ in range(3)]
        results.close()
    assert all(pos == v for pos, v in firsts)  # (completion order, each with its position)
    assert len({v for _, v in firsts}) == 3
    assert len(drawn) <= 3 + ex.AHEAD  # only a few submitted ahead, never the whole stream


# --------------------------------------------------------------------------- resume
CFG = MonteCarloConfig(
    runs=3, base_seed=5, planners=("pfp", "khatib"), simulation=SimulationConfig(time_limit=1.5)
)


def _same(a, b):
    assert [r.deterministic_dict() for r in a] == [r.deterministic_dict() for r in b]


def test_resume_from_a_truncated_csv_gives_the_uninterrupted_results(tmp_path):
    full = run_montecarlo(CFG, SerialExecutor(), out=tmp_path / "full")
    back, bad = read_records(tmp_path / "full" / RUNS_CSV)
    assert bad == 0
    _same(back, full.records)  # the CSV round-trips exactly
    # a batch killed after 2 simulations, in the middle of writing the third row
    part = tmp_path / "part"
    part.mkdir()
    shutil.copy(tmp_path / "full" / BATCH_JSON, part / BATCH_JSON)
    lines = (tmp_path / "full" / RUNS_CSV).read_text().splitlines(keepends=True)
    (part / RUNS_CSV).write_text("".join(lines[:3]) + lines[3][: len(lines[3]) // 2])
    ticks = []
    resumed = run_montecarlo(
        CFG, SerialExecutor(), progress=lambda: ticks.append(1), out=part, resume=True
    )
    assert resumed.resumed == 2 and len(ticks) == 4  # only the missing ones ran
    _same(resumed.records, full.records)
    _same(read_records(part / RUNS_CSV)[0], full.records)
    for a, b in zip(resumed.summaries(), full.summaries(), strict=True):
        da, db = a.to_dict(), b.to_dict()
        assert {k: v for k, v in da.items() if not k.startswith("cycle")} == {
            k: v for k, v in db.items() if not k.startswith("cycle")
        }


def test_resume_refuses_other_settings_and_an_empty_folder(tmp_path, capsys):
    run_montecarlo(CFG, SerialExecutor(), out=tmp_path)
    argv = ["montecarlo", "--runs", "3", "--planner", "pfp,khatib", "--no-progress"]
    code = main([*argv, "--seed", "6", "--time-limit", "1.5", "--resume", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "base_seed 5 (now 6)" in err and len(err.splitlines()) == 1
    code = main([*argv, "--resume", "--out", str(tmp_path / "empty")])
    err = capsys.readouterr().err
    assert code == 2 and "nothing to resume" in err and len(err.splitlines()) == 1
    same = [*argv, "--seed", "5", "--time-limit", "1.5", "--executor", "serial"]
    code = main([*same, "--settings", "paper", "--resume", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "planner settings" in err and len(err.splitlines()) == 1
    # the same options from the command line: accepted, nothing left to run
    assert main([*same, "--resume", "--json", "--out", str(tmp_path)]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["resumed"] == payload["finished"] == 6


# --------------------------------------------------------------------------- subprocesses
def _start(out: Path, *extra: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "btd_qp.cli", "montecarlo", "--no-progress", "--out", str(out)]
    return subprocess.Popen(
        [*cmd, *extra], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _rows(out: Path) -> list[dict[str, str]]:
    path = out / RUNS_CSV
    if not path.exists():
        return []
    with path.open() as fh:
        return [r for r in csv.DictReader(fh) if None not in r.values()]


def _wait_for_rows(proc: subprocess.Popen[str], out: Path, n: int, limit: float = 60.0) -> None:
    deadline = time.monotonic() + limit
    while len(_rows(out)) < n:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the batch produced no rows"
        time.sleep(0.05)


def _pool_workers(pid: int) -> list[int]:
    """Pids of the process pool's workers (spawned children, not the resource tracker)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == pid and "spawn_main" in cmdline:
            found.append(int(entry.name))
    return found


@linux
def test_killing_a_worker_loses_no_run(tmp_path):
    out = tmp_path / "mc"
    proc = _start(
        out, "--runs", "8", "--time-limit", "2", "--planner", "pfp,khatib", "--workers", "2"
    )
    _wait_for_rows(proc, out, 1)
    workers = _pool_workers(proc.pid)
    assert workers, "no pool worker found"
    os.kill(workers[0], signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=120)
    assert "Traceback" not in stderr, stderr
    assert proc.returncode == 0, stderr
    rows = _rows(out)
    assert sorted((int(r["run_index"]), r["planner"]) for r in rows) == sorted(
        (i, p) for i in range(8) for p in ("pfp", "khatib")
    )
    warnings = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(warnings) == 1 and "worker process died" in warnings[0], stderr
    assert "| pfp |" in stdout


@linux
@pytest.mark.parametrize("executor", ["serial", "process"])
def test_ctrl_c_writes_the_finished_runs_and_one_line(tmp_path, executor):
    out = tmp_path / "mc"
    proc = _start(
        out, "--runs", "50", "--time-limit", "2", "--planner", "pfp", "--executor", executor
    )
    _wait_for_rows(proc, out, 2)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 130, stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "interrupted" in lines[0] and "--resume" in lines[0], stderr
    rows = _rows(out)
    assert 2 <= len(rows) < 50
    assert f"{len(rows)} of 50 simulations finished" in lines[0]
    summary = (out / "montecarlo_summary.md").read_text()
    assert "INTERRUPTED" in summary and f"{len(rows)} of 50" in summary
    assert not _pool_workers(proc.pid)  # no worker left behind


def _interrupting(real, nth: int):
    """``real`` that raises KeyboardInterrupt (a Ctrl-C) on its ``nth`` call instead."""
    calls = []

    def wrapper(*args, **kwargs):
        calls.append(1)
        if len(calls) == nth:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    return wrapper


def test_library_interrupt_carries_the_partial_result(tmp_path, monkeypatch):
    from btd_qp.sim import montecarlo

    monkeypatch.setattr(montecarlo, "run_task", _interrupting(montecarlo.run_task, 3))
    with pytest.raises(MonteCarloInterrupted) as info:
        run_montecarlo(CFG, SerialExecutor(), out=tmp_path)
    res = info.value.result
    assert res.interrupted and not res.complete and len(res.records) == 2
    assert len(read_records(tmp_path / RUNS_CSV)[0]) == 2
    assert "INTERRUPTED" in res.summary_markdown()
    assert isinstance(info.value, KeyboardInterrupt)


def test_an_interrupt_before_a_rows_flush_still_leaves_the_file_equal_to_the_result(
    tmp_path, monkeypatch
):
    # The Ctrl-C lands after the third record arrived but before its row was written (the
    # race that left the CLI's file one row short of the count it printed).
    from btd_qp.sim.montecarlo import RunMetrics

    real = RunMetrics.to_dict
    monkeypatch.setattr(RunMetrics, "to_dict", _interrupting(real, 3))
    with pytest.raises(MonteCarloInterrupted) as info:
        run_montecarlo(CFG, SerialExecutor(), out=tmp_path)
    monkeypatch.setattr(RunMetrics, "to_dict", real)
    res = info.value.result
    assert len(res.records) == 3
    rows = read_records(tmp_path / RUNS_CSV)[0]
    assert [(r.run_index, r.planner) for r in rows] == [
        (r.run_index, r.planner) for r in res.records
    ]


def test_ctrl_c_on_a_dask_cluster_cancels_the_rest(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    from btd_qp.sim.executors import DaskExecutor

    ticks = []

    def interrupt_after_two():
        ticks.append(1)
        if len(ticks) == 2:
            raise KeyboardInterrupt

    cfg = MonteCarloConfig(
        runs=20, base_seed=1, planners=("pfp",), simulation=SimulationConfig(time_limit=1.0)
    )
    with (
        distributed.LocalCluster(
            n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
        ) as cluster,
        DaskExecutor(cluster.scheduler_address) as ex,
    ):
        with pytest.raises(MonteCarloInterrupted) as info:
            run_montecarlo(cfg, ex, progress=interrupt_after_two, out=tmp_path)
        deadline = time.monotonic() + 10.0
        while ex.client.processing() and any(ex.client.processing().values()):
            assert time.monotonic() < deadline, "tasks still running on the cluster"
            time.sleep(0.05)
    res = info.value.result
    assert len(res.records) == 2 and len(read_records(tmp_path / RUNS_CSV)[0]) == 2


@linux
@pytest.mark.slow
def test_resume_after_a_real_ctrl_c_gives_the_uninterrupted_results(tmp_path, capsys):
    cfg = MonteCarloConfig(
        runs=5, base_seed=3, planners=("pfp",), simulation=SimulationConfig(time_limit=1.5)
    )
    argv = ["--runs", "5", "--seed", "3", "--planner", "pfp", "--time-limit", "1.5"]
    out = tmp_path / "mc"
    proc = _start(out, *argv, "--executor", "serial")
    _wait_for_rows(proc, out, 1)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=30)
    assert proc.returncode == 130
    done = len(_rows(out))
    resume = ["--executor", "serial", "--no-progress", "--resume", "--out", str(out)]
    code = main(["montecarlo", *argv, *resume])
    assert code == 0, capsys.readouterr().err
    uninterrupted = run_montecarlo(cfg, SerialExecutor())
    _same(read_records(out / RUNS_CSV)[0], uninterrupted.records)
    assert f"Resumed: {done} simulations" in (out / "montecarlo_summary.md").read_text()
