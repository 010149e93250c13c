"""``btd-qp simulate`` and ``btd-qp montecarlo`` end to end (short runs)."""

from __future__ import annotations

import json

import pytest

from btd_qp.cli import main


def test_simulate_json_prints_one_object_and_writes_the_sheet(tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["simulate", "--no-animation", "--json", "--time-limit", "3", "--out", str(out)])
    assert code == 0
    captured = capsys.readouterr()
    payload = json.loads(captured.out)  # the whole stdout is one JSON object
    assert payload["command"] == "simulate"
    (r,) = payload["runs"]
    assert r["planner"] == "btd-pfp" and r["end_reason"] == "time limit"
    assert r["collision_time"] is None  # NaN becomes null: valid JSON
    assert [p.endswith("btd-pfp_seed0_snapshots.png") for p in r["files"]] == [True]
    assert (out / "btd-pfp_seed0_snapshots.png").stat().st_size > 10_000


def test_simulate_text_output_and_gif(tmp_path, capsys):
    code = main(
        [
            "simulate",
            "--planner",
            "khatib",
            "--scenario",
            "random",
            "--seed",
            "4",
            "--time-limit",
            "1",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "planner            khatib" in text and "min clearance" in text
    assert (tmp_path / "khatib_seed4.gif").exists()


def test_simulate_rejects_unknown_planner(tmp_path, capsys):
    assert main(["simulate", "--planner", "astar", "--out", str(tmp_path)]) == 2
    assert "unknown planner" in capsys.readouterr().err


def test_montecarlo_json_and_files(tmp_path, capsys):
    code = main(
        [
            "montecarlo",
            "--runs",
            "2",
            "--time-limit",
            "2",
            "--executor",
            "serial",
            "--planner",
            "btd-pfp,khatib",
            "--json",
            "--no-progress",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["planners"] == ["btd-pfp", "khatib"] and payload["runs"] == 2
    assert {s["planner"] for s in payload["summary"]} == {"btd-pfp", "khatib"}
    assert payload["throughput_runs_per_s"] > 0
    assert (tmp_path / "montecarlo_runs.csv").read_text().count("\n") == 1 + 2 * 2
    summary = (tmp_path / "montecarlo_summary.md").read_text()
    assert "btd-qp montecarlo --runs 2" in summary


def test_montecarlo_zero_runs_is_refused_on_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["montecarlo", "--runs", "0", "--out", str(tmp_path)])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--runs: expected an integer >= 1, got 0" in err


def test_montecarlo_progress_bar_goes_to_stderr(tmp_path, capsys):
    code = main(
        [
            "montecarlo",
            "--runs",
            "1",
            "--time-limit",
            "1",
            "--executor",
            "serial",
            "--planner",
            "pfp",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    captured = capsys.readouterr()
    assert "| pfp |" in captured.out
    assert "montecarlo" in captured.err and "run" in captured.err
