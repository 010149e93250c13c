"""``btd-qp demo`` and ``btd-qp simulate`` write into one folder layout; sheets compare."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from btd_qp.cli import main
from btd_qp.sim import cli as sim_cli
from btd_qp.sim.executors import SerialExecutor
from btd_qp.sim.render import snapshot_times
from btd_qp.sim.world import default_scenario


@pytest.mark.slow
def test_demo_and_simulate_write_the_same_files_into_out(tmp_path: Path, capsys) -> None:
    demo, simulate = tmp_path / "demo", tmp_path / "simulate"
    assert main(["demo", "--no-animation", "--out", str(demo)]) == 0
    assert main(["simulate", "--no-animation", "--out", str(simulate)]) == 0
    capsys.readouterr()
    demo_files = {p.name for p in demo.iterdir()}
    simulate_files = {p.name for p in simulate.iterdir()}
    assert all(p.is_file() for p in demo.iterdir())  # flat: no sub-folders
    assert demo_files == simulate_files | {"btd_examples.png"}
    assert simulate_files == {"btd-pfp_seed0_snapshots.png"}


class _Recording(SerialExecutor):
    def __init__(self) -> None:
        self.calls: list[tuple[str, list]] = []

    def map(self, fn, items, progress=None):  # type: ignore[override]
        self.calls.append((fn.__name__, list(items)))
        return super().map(fn, items, progress)


def test_several_planners_get_the_snapshot_times_of_the_longest_run() -> None:
    tasks = [
        sim_cli.SimulateTask(name, default_scenario(), 0, 5.0, None) for name in ("pfp", "khatib")
    ]
    executor = _Recording()
    results = sim_cli._run_tasks(executor, tasks)
    (first, durations_of), (second, rendered) = executor.calls
    assert first == "run_duration" and second == "run_one"
    durations = [sim_cli.run_duration(t) for t in durations_of]
    times = rendered[0].snapshot_times
    assert all(t.snapshot_times == times for t in rendered)
    np.testing.assert_allclose(times, snapshot_times(max(durations)))
    assert [r["metrics"]["duration"] for r in results] == pytest.approx(durations)
    assert all(set(r["files"]) == {f"{t.planner}_seed0_snapshots.png"} for r, t in
               zip(results, tasks, strict=True))  # fmt: skip
