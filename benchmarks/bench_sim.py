"""Benchmark of one whole section-VI simulation, without rendering. Prints a markdown report.

Run: ``python benchmarks/bench_sim.py`` (``--planner all`` for the three planners,
``--repeats N``, ``--robot unicycle``, ``--montecarlo N`` for the Monte Carlo throughput,
``--quick`` for a smoke run).

Each repeat simulates the default (Fig. 4-like) scenario with the same seed from start to
the last goal (or the time limit): sensing, Kalman filtering, one planner cycle per 0.1 s
control period, obstacle motion and collision checks, with ``record=False`` (what the Monte
Carlo runs). Reported per planner, as medians over the repeats: the wall time of the whole
simulation, the simulated time, the number of planner cycles, and the mean and 99th
percentile of the planner's cycle time (the wall time of ``planner.plan``; the paper reports
an 11 ms mean BTD-PFP cycle over its 25 s run, in Matlab on a Pentium IV 2.4 GHz).

``--montecarlo N`` also runs the first ``N`` tasks of a Monte Carlo batch (random scenarios,
every planner, base seed 0) serially in this process and reports simulations per second per
planner and overall: the single-core throughput, which two workers roughly double. The load
average is printed with the figures (the machine is shared).
"""

from __future__ import annotations

import os
import sys

# Tiny matrices: a multi-threaded BLAS only adds synchronisation (see bench_core.py).
_threads = sys.argv[sys.argv.index("--blas-threads") + 1] if "--blas-threads" in sys.argv else "1"
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = _threads

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from btd_qp.sim import (  # noqa: E402
    PLANNER_NAMES,
    ROBOT_KINDS,
    MonteCarloConfig,
    SimulationConfig,
    default_scenario,
    make_planner,
    simulate,
)
from btd_qp.sim.montecarlo import make_tasks, run_task  # noqa: E402


def machine() -> str:
    """One-line description of the machine."""
    return (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, numpy {np.__version__}"
    )


def load() -> str:
    """The 1, 5 and 15 minute load averages."""
    return ", ".join(f"{x:.1f}" for x in os.getloadavg())


def bench(
    planner_name: str, repeats: int, time_limit: float, seed: int, robot: str = "omni"
) -> dict[str, float]:
    """Median figures of ``repeats`` whole simulations of ``planner_name``."""
    scenario = default_scenario()
    config = SimulationConfig(time_limit=time_limit)
    walls, means, p99s, cycles, durations, outcomes = [], [], [], [], [], set()
    for _ in range(repeats):
        planner = make_planner(planner_name)
        start = time.perf_counter()
        run = simulate(scenario, planner, config=config, seed=seed, record=False, robot=robot)
        walls.append(time.perf_counter() - start)
        c = run.cycle_times
        means.append(float(c.mean()))
        p99s.append(float(np.percentile(c, 99)))
        cycles.append(c.size)
        durations.append(run.duration)
        outcomes.add(run.end_reason)
    return {
        "wall_s": float(np.median(walls)),
        "wall_min_s": float(np.min(walls)),
        "simulated_s": float(np.median(durations)),
        "cycles": float(np.median(cycles)),
        "cycle_mean_ms": 1e3 * float(np.median(means)),
        "cycle_p99_ms": 1e3 * float(np.median(p99s)),
        "outcome": ", ".join(sorted(outcomes)),  # type: ignore[dict-item]
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--planner", default="btd-pfp", help="btd-pfp, pfp, khatib or all")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--time-limit", type=float, default=60.0)
    parser.add_argument("--quick", action="store_true", help="one repeat of 5 simulated s")
    parser.add_argument("--blas-threads", default="1", help="BLAS threads (set before import)")
    parser.add_argument("--robot", choices=ROBOT_KINDS, default="omni")
    parser.add_argument(
        "--montecarlo", type=int, default=0, metavar="N", help="also N Monte Carlo scenarios"
    )
    args = parser.parse_args(argv)
    names = PLANNER_NAMES if args.planner == "all" else (args.planner,)
    repeats, limit = (1, 5.0) if args.quick else (args.repeats, args.time_limit)

    print(
        f"# bench_sim: whole default simulation, no rendering\n\nMachine: {machine()}; "
        f"BLAS threads {_threads}; {repeats} repeat(s), seed {args.seed}, "
        f"time limit {limit:g} s; {args.robot} robot; load average {load()}.\n"
    )
    print(
        "| planner | outcome | simulated s | cycles | wall s, median (min) "
        "| real-time factor | cycle mean ms | cycle p99 ms |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name in names:
        r = bench(name, repeats, limit, args.seed, args.robot)
        print(
            f"| {name} | {r['outcome']} | {r['simulated_s']:.1f} | {r['cycles']:.0f} "
            f"| {r['wall_s']:.3f} ({r['wall_min_s']:.3f}) | {r['simulated_s'] / r['wall_s']:.0f}× "
            f"| {r['cycle_mean_ms']:.3f} | {r['cycle_p99_ms']:.3f} |"
        )
    if args.montecarlo:
        montecarlo(args.montecarlo, names, args.robot)
    return 0


def montecarlo(runs: int, planners: tuple[str, ...], robot: str) -> None:
    """Serial throughput on the first ``runs`` scenarios of a Monte Carlo batch."""
    config = MonteCarloConfig(runs=runs, planners=planners, robot=robot)
    per: dict[str, list[float]] = {p: [] for p in planners}
    start = time.perf_counter()
    for task in make_tasks(config):
        t0 = time.perf_counter()
        run_task(task)
        per[task.planner].append(time.perf_counter() - t0)
    wall = time.perf_counter() - start
    print(
        f"\n## Monte Carlo throughput, one process ({runs} random scenarios, base seed 0, "
        f"{robot} robot; load average {load()})\n"
    )
    print("| planner | simulations | wall s | simulations/s | ms per simulation, median |")
    print("|---|---|---|---|---|")
    for name, times in per.items():
        print(
            f"| {name} | {len(times)} | {sum(times):.2f} | {len(times) / sum(times):.2f} "
            f"| {1e3 * float(np.median(times)):.0f} |"
        )
    total = sum(len(t) for t in per.values())
    print(f"| all | {total} | {wall:.2f} | {total / wall:.2f} | |")


if __name__ == "__main__":
    sys.exit(main())
