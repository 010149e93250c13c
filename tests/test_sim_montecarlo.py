"""Monte Carlo batches: seeds, summaries, and identical results on every executor."""

from __future__ import annotations

import csv
import math

import pytest

from btd_qp.exceptions import ConfigurationError
from btd_qp.sim.executors import (
    DaskExecutor,
    ProcessExecutor,
    SerialExecutor,
    make_executor,
)
from btd_qp.sim.loop import SimulationConfig
from btd_qp.sim.montecarlo import MonteCarloConfig, make_tasks, run_montecarlo, run_seed

SHORT = MonteCarloConfig(runs=2, base_seed=11, simulation=SimulationConfig(time_limit=4.0))


def _assert_same(a, b):
    """Equal deterministic fields, record by record (the message names what differs)."""
    assert len(a.records) == len(b.records)
    for x, y in zip(a.records, b.records, strict=True):
        dx, dy = x.deterministic_dict(), y.deterministic_dict()
        diff = {k: (dx[k], dy[k]) for k in dx if dx[k] != dy[k]}
        assert not diff, f"{x.planner} run {x.run_index} differs: {diff}"


@pytest.fixture(scope="module")
def serial_result():
    return run_montecarlo(SHORT, SerialExecutor())


def test_run_seeds_are_deterministic_and_distinct():
    seeds = [run_seed(5, i) for i in range(200)]
    assert seeds == [run_seed(5, i) for i in range(200)]
    assert len(set(seeds)) == 200
    assert run_seed(6, 0) != run_seed(5, 0)


def test_every_planner_gets_the_same_scenario_and_noise():
    tasks = make_tasks(SHORT)
    assert [(t.index, t.planner) for t in tasks][:3] == [(0, "btd-pfp"), (0, "pfp"), (0, "khatib")]
    assert len({t.seed for t in tasks if t.index == 0}) == 1


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"runs": 0}, "runs must be >= 1"),
        ({"runs": -3}, "runs must be >= 1"),
        ({"planners": ("btd-pfp", "rrt")}, "unknown planner"),
        ({"planners": ()}, "at least one planner"),
        ({"base_seed": -1}, "base_seed"),
    ],
)
def test_bad_batches(kwargs, message):
    with pytest.raises(ConfigurationError, match=message):
        MonteCarloConfig(**kwargs)


def test_summary_csv_and_markdown(serial_result, tmp_path):
    res = serial_result
    assert len(res.records) == 2 * 3 and res.throughput > 0
    path = res.write_csv(tmp_path / "runs.csv")
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 and {r["planner"] for r in rows} == {"btd-pfp", "pfp", "khatib"}
    for s in res.summaries():
        lo, hi = s.success_ci
        assert 0.0 <= lo <= s.success_rate <= hi <= 1.0
        lo, hi = s.collision_ci
        assert 0.0 <= lo <= s.collision_rate <= hi <= 1.0
    md = res.summary_markdown("btd-qp montecarlo --runs 2")
    assert "| btd-pfp |" in md and "| khatib |" in md and "--runs 2" in md
    assert "nan" not in md


def test_identical_results_on_one_and_two_local_workers(serial_result):
    with ProcessExecutor(1) as one:
        r1 = run_montecarlo(SHORT, one)
    with ProcessExecutor(2) as two:
        r2 = run_montecarlo(SHORT, two)
    _assert_same(r1, serial_result)
    _assert_same(r2, serial_result)
    assert r2.executor.startswith("local process pool (2")


def test_identical_results_on_a_local_dask_cluster(serial_result):
    distributed = pytest.importorskip("dask.distributed")
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        DaskExecutor(cluster.scheduler_address) as ex,
    ):
        assert ex.workers == 2
        done = []
        result = run_montecarlo(SHORT, ex, progress=lambda: done.append(1))
    _assert_same(result, serial_result)
    assert len(done) == len(result.records)
    assert "Dask" in result.executor


def test_executor_factory():
    assert isinstance(make_executor("serial"), SerialExecutor)
    assert isinstance(make_executor(None, workers=1), ProcessExecutor)
    with pytest.raises(ConfigurationError, match="scheduler"):
        make_executor("dask")
    with pytest.raises(ConfigurationError, match="--executor dask"):
        make_executor("process", scheduler="tcp://127.0.0.1:1")
    with pytest.raises(ConfigurationError, match="unknown executor"):
        make_executor("mpi")
    with pytest.raises(ConfigurationError, match="workers"):
        make_executor("process", workers=0)


def test_serial_executor_keeps_order_and_reports_progress():
    ticks = []
    out = SerialExecutor().map(math.factorial, [5, 3, 0], progress=lambda: ticks.append(1))
    assert out == [120, 6, 1] and len(ticks) == 3


def test_process_executor_keeps_item_order():
    with ProcessExecutor(2) as ex:
        items = [2000, 10, 1500, 3, 800]  # uneven work: completion order differs
        assert ex.map(math.factorial, items) == [math.factorial(i) for i in items]
