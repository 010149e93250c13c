"""The comparison's runner under faults: limits on every pass, incremental results,
interrupts without orphans, and the repeats' spread in the summary.

Faults are injected by patching the runners; a forked child inherits the patch, and a
counter inherited at zero makes "the second call in a process" reproducible (the accuracy
check makes one call per child, the timing pass several).
"""

from __future__ import annotations

import faulthandler
import os
import signal
import time
from pathlib import Path

import pytest

from btd_qp.cli import main
from btd_qp.compare import report, sweep
from btd_qp.compare.sweep import ComparisonInterrupted, run_comparison, run_isolated

fork = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")


def _children() -> list[int]:
    """Live child processes of this process (not the multiprocessing resource tracker)."""
    me, found = os.getpid(), []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[1]) == me and fields[0] != "Z" and b"resource_tracker" not in cmdline:
            found.append(int(entry.name))
    return found


def _misbehave_on_second_call(monkeypatch, how: dict[str, str]) -> None:
    """qpsolvers:<solver> in ``how`` segfaults or hangs on its second call in a process."""
    real = sweep.RUNNERS["qpsolvers"]
    calls = {"n": 0}

    def patched(spec, method, settings):
        if method.solver in how:
            calls["n"] += 1
            if calls["n"] >= 2:
                if how[method.solver] == "segfault":
                    faulthandler.disable()  # (pytest's; a real crash prints nothing)
                    os.kill(os.getpid(), signal.SIGSEGV)
                time.sleep(60.0)
        return real(spec, method, settings)

    monkeypatch.setitem(sweep.RUNNERS, "qpsolvers", patched)


@fork
def test_timing_pass_has_a_limit_and_survives_a_segfault(monkeypatch):
    _misbehave_on_second_call(monkeypatch, {"osqp": "segfault", "piqp": "hang"})
    monkeypatch.setattr(sweep, "_TIMING_FLOOR_S", 3.0)  # (10 s in use; kept short here)
    seen = []
    result = run_comparison(
        families=["square"],
        sizes=[4, 8],
        methods=["kkt", "qpsolvers:osqp", "qpsolvers:piqp", "qpsolvers:clarabel"],
        settings="high",
        repeats=1,
        executor="serial",
        timeout_s=1.0,
        progress=False,
        checkpoint=lambda partial: seen.append(len(partial.rows)),
    )
    by = {(r["method"], r["k"]): r for r in result.rows if r["start"] == "cold"}
    # the accuracy pass (first call in its child) went through for both
    assert by[("qpsolvers:osqp", 4)]["outcome"] == "ok"
    assert "timing pass crashed" in by[("qpsolvers:osqp", 4)]["note"]
    assert "signal 11" in by[("qpsolvers:osqp", 4)]["note"]
    assert by[("qpsolvers:osqp", 4)].get("solve_time_s") is None
    assert by[("qpsolvers:piqp", 4)]["outcome"] == "ok"
    assert "timing pass timeout" in by[("qpsolvers:piqp", 4)]["note"]
    assert by[("qpsolvers:piqp", 8)]["outcome"] == "skipped"
    assert "timed out at k=4 (limit 3 s)" in by[("qpsolvers:piqp", 8)]["status"]
    for k in (4, 8):  # the others were measured, in their children
        assert by[("qpsolvers:clarabel", k)]["solve_time_s"] > 0
        assert by[("kkt", k)]["solve_time_s"] > 0
    assert seen and seen == sorted(seen) and seen[-1] == len(result.rows)
    assert not _children()


def _die_at_k8(original):
    def make(family, k, seed):
        if k == 8:
            os.kill(os.getpid(), signal.SIGKILL)  # as the kernel's OOM killer would
        return original(family, k, seed)

    return make


@fork
def test_a_problem_that_kills_its_process_is_a_note_not_a_broken_pool(monkeypatch):
    monkeypatch.setattr(sweep, "make_problem", _die_at_k8(sweep.make_problem))
    result = run_comparison(
        families=["square"],
        sizes=[4, 8],
        methods=["kkt"],
        settings="default",
        repeats=0,
        executor="serial",
        timeout_s=5.0,
        progress=False,
    )
    assert {r["k"] for r in result.rows} == {4}
    (note,) = [n for n in result.notes if "k=8" in n]
    assert "problem generation crashed" in note and "signal 9" in note


@fork
def test_interrupt_keeps_what_was_measured_and_leaves_no_child(monkeypatch, tmp_path, capsys):
    real, calls = sweep._skip_reason, []

    def interrupt_at_k8(outcome, history, k, *rest):
        calls.append(k)
        if k == 8:
            raise KeyboardInterrupt
        return real(outcome, history, k, *rest)

    monkeypatch.setattr(sweep, "_skip_reason", interrupt_at_k8)
    argv = ["compare", "--families", "square", "--sizes", "4,8", "--methods", "kkt,operator"]
    argv += ["--settings", "default", "--repeats", "2", "--executor", "serial"]
    code = main([*argv, "--no-progress", "--no-plots", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 130
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("btd-qp compare: interrupted"), err
    back = report.read_result(tmp_path)
    timed = {(r["k"], r["method"]) for r in back.rows if r["repeat"] is not None}
    # k = 4 fully measured; at k = 8 the accuracy pass of both and the timing of the first
    assert timed == {(4, "kkt"), (4, "operator"), (8, "kkt")}
    untimed = {(r["k"], r["method"]) for r in back.rows if r["repeat"] is None}
    assert untimed == {(8, "operator")}
    assert any("INTERRUPTED" in n for n in back.notes)
    assert "INTERRUPTED" in (tmp_path / "summary.md").read_text()
    assert not _children()


def test_library_interrupt_raises_a_keyboard_interrupt_with_the_result(monkeypatch):
    def stop(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "_skip_reason", stop)
    with pytest.raises(ComparisonInterrupted) as info:
        run_comparison(
            families=["square"],
            sizes=[4],
            methods=["kkt"],
            settings="default",
            repeats=1,
            executor="serial",
            progress=False,
        )
    assert isinstance(info.value, KeyboardInterrupt)
    assert info.value.result.notes[-1].startswith("INTERRUPTED")


def _slow(seconds: float) -> str:
    time.sleep(seconds)
    return "done"


@fork
def test_run_isolated_kills_its_child_when_interrupted():
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGALRM, interrupt)
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.3)
        with pytest.raises(KeyboardInterrupt):
            run_isolated(_slow, (30.0,), 60.0)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert not _children()
    assert run_isolated(_slow, (0.0,), 10.0) == ("ok", "done")
    assert run_isolated(_slow, (5.0,), 0.2)[0] == "timeout"
    assert not _children()


def _fake_rows(times: dict[str, list[float]]) -> list[dict]:
    rows = []
    for method, ts in times.items():
        for r, t in enumerate(ts):
            rows.append(
                {
                    "family": "square",
                    "k": 4,
                    "seed": 0,
                    "method": method,
                    "method_kind": "kkt",
                    "solver_class": "closed-form",
                    "settings": "default",
                    "start": "cold",
                    "repeat": r,
                    "setup_time_s": 0.0,
                    "solve_time_s": t,
                    "total_time_s": t,
                    "outcome": "ok",
                    "status": "optimal",
                }
            )
    return rows


def test_summary_gives_the_spread_and_marks_differences_within_noise():
    rows = _fake_rows(
        {
            "fast": [1.0e-3, 1.2e-3, 1.4e-3],
            "noisy": [1.3e-3, 1.9e-3, 3.0e-3],  # overlaps the fastest's range
            "slow": [5.0e-3, 5.1e-3, 5.2e-3],  # clearly slower
        }
    )
    summary = {s["method"]: s for s in report.summarise(rows)}
    assert summary["fast"]["total_time_min_s"] == 1.0e-3
    assert summary["fast"]["total_time_max_s"] == 1.4e-3
    assert summary["fast"]["total_time_s"] == pytest.approx(1.2e-3)
    idx = report._index(list(summary.values()))
    entries = {m: idx[("square", 4, m, "default", "cold")] for m in summary}
    best = report._fastest_range(entries.values())
    assert best == (1.0e-3, 1.4e-3)
    cells = {m: report._cell(e, best=best) for m, e in entries.items()}
    assert cells["fast"] == "1.20 ±17%"  # (1.4 − 1.0) / 2 / 1.2
    assert cells["noisy"].startswith("≈1.90 ±45%")
    assert cells["slow"] == "5.10 ±2%"
    one = report.summarise(_fake_rows({"fast": [1e-3]}))
    assert report._cell(one) == "1.00"  # one repeat: no spread claimed


def _pid_or_misbehave(item):
    if item.repeats == 99:
        os.kill(os.getpid(), signal.SIGKILL)
    if item.repeats == 98:
        time.sleep(60.0)
    return os.getpid()


@fork
def test_the_timing_child_is_kept_and_replaced_after_a_crash_or_a_hang(monkeypatch):
    from btd_qp.compare.families import make_problem

    monkeypatch.setattr(sweep, "_timing_task", _pid_or_misbehave)
    spec = make_problem("square", 4, 0)
    kkt = sweep.MethodSpec("kkt", "kkt")

    def item(repeats):
        return sweep._TimingItem(spec, None, kkt, "default", repeats, 1.0)

    timer = sweep._TimingProcess()
    try:
        first = timer.run(item(1), 10.0)
        assert first[0] == "ok" and first[1] != os.getpid()
        assert timer.run(item(1), 10.0) == first  # the same process, kept warm
        kind, why = timer.run(item(99), 10.0)
        assert kind == "crashed" and "signal 9" in why
        fresh = timer.run(item(1), 10.0)
        assert fresh[0] == "ok" and fresh[1] != first[1]
        assert timer.run(item(98), 0.5)[0] == "timeout"
        assert timer.run(item(1), 10.0)[1] not in (first[1], fresh[1])
    finally:
        timer.close()
    assert not _children()
