"""``--robot`` on ``btd-qp simulate`` and ``btd-qp montecarlo``; the new metrics in the outputs."""

from __future__ import annotations

import csv
import json

from btd_qp.cli import main

#: The keys of ``btd-qp montecarlo --json`` before the robot and the new metrics were added
#: (they must stay).
TOP_KEYS = {
    "command", "runs", "base_seed", "planners", "time_limit", "executor", "elapsed_s",
    "throughput_runs_per_s", "summary", "paired", "files",
}  # fmt: skip
SUMMARY_KEYS = {
    "planner", "runs", "success_rate", "success_ci", "collision_rate", "collision_ci",
    "timeout_rate", "wall_collision_rate", "min_clearance_mean", "min_clearance_ci",
    "time_to_goals_median", "path_length_mean", "path_length_ci", "max_curvature_median",
    "max_curvature_ci", "rms_jerk_mean", "rms_jerk_ci", "cycle_time_mean", "cycle_time_ci",
    "cycle_time_p99",
}  # fmt: skip
NEW_RUN_FIELDS = {
    "robot", "peak_lateral_acceleration", "peak_acceleration", "max_velocity_jump",
    "max_acceleration_jump", "tracking_error_rms", "tracking_error_max",
}  # fmt: skip


def test_simulate_unicycle_json(tmp_path, capsys):
    out = tmp_path / "out"
    args = ["simulate", "--no-animation", "--json", "--time-limit", "3", "--robot", "unicycle"]
    assert main([*args, "--out", str(out)]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["robot"] == "unicycle"
    (r,) = payload["runs"]
    assert NEW_RUN_FIELDS <= r.keys() and r["robot"] == "unicycle"
    assert 0 <= r["tracking_error_rms"] <= r["tracking_error_max"] < 0.2
    assert (out / "btd-pfp_seed0_unicycle_snapshots.png").exists()


def test_simulate_text_shows_the_new_metrics(tmp_path, capsys):
    args = ["simulate", "--no-animation", "--time-limit", "2", "--out", str(tmp_path)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "tracking error" in text and "lateral accel." in text and "(omni robot)" in text


def test_montecarlo_unicycle_keeps_the_json_keys_and_adds_the_new_ones(tmp_path, capsys):
    args = ["montecarlo", "--runs", "2", "--time-limit", "2", "--executor", "serial"]
    args += ["--planner", "btd-pfp", "--json", "--no-progress", "--robot", "unicycle"]
    assert main([*args, "--out", str(tmp_path)]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert TOP_KEYS <= payload.keys() and payload["robot"] == "unicycle"
    (summary,) = payload["summary"]
    assert SUMMARY_KEYS <= summary.keys()
    assert {"tracking_error_rms_mean", "peak_lateral_acceleration_mean"} <= summary.keys()
    assert summary["tracking_error_rms_mean"] > 0
    with (tmp_path / "montecarlo_runs.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 and NEW_RUN_FIELDS <= rows[0].keys()
    assert {row["robot"] for row in rows} == {"unicycle"}
    md = (tmp_path / "montecarlo_summary.md").read_text()
    assert "--robot unicycle" in md and "tracking RMS" in md


def test_unknown_robot_is_an_argument_error(tmp_path, capsys):
    try:
        main(["simulate", "--robot", "tank", "--out", str(tmp_path)])
    except SystemExit as exc:
        assert exc.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_summary_of_the_new_metrics_over_constructed_records():
    from btd_qp.sim.metrics import RunMetrics
    from btd_qp.sim.montecarlo import _summarise

    def record(i, lateral, jump, rms, worst):
        return RunMetrics(
            planner="btd-pfp", seed=i, run_index=i, success=True, goals_reached=2, n_goals=2,
            goal_times="1;2", collided=False, collision_time=float("nan"), collision_with="",
            end_reason="goals", duration=2.0, min_clearance=1.0, min_wall_clearance=1.0,
            path_length=3.0, max_curvature=0.1, rms_jerk=1.0, cycle_time_mean=1e-3,
            cycle_time_p99=2e-3, n_cycles=20, robot="unicycle",
            peak_lateral_acceleration=lateral, peak_acceleration=3.0, max_velocity_jump=jump,
            max_acceleration_jump=2 * jump, tracking_error_rms=rms, tracking_error_max=worst,
        )  # fmt: skip

    records = [record(0, 1.0, 0.1, 0.01, 0.05), record(1, 2.0, 0.3, 0.03, 0.2),
               record(2, 3.0, 0.2, 0.02, 0.1)]  # fmt: skip
    s = _summarise("btd-pfp", records)
    assert s.peak_lateral_acceleration_mean == 2.0
    lo, hi = s.peak_lateral_acceleration_ci
    assert lo < 2.0 < hi
    assert s.max_velocity_jump_median == 0.2 and s.max_acceleration_jump_median == 0.4
    assert abs(s.tracking_error_rms_mean - 0.02) < 1e-15 and s.tracking_error_max == 0.2
