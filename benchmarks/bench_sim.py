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
planner and overall, by the wall clock and by this process's CPU time (which ignores the
time other jobs hold the core): the single-core throughput, which two workers roughly
double. ``--compare`` runs every task twice, interleaved, with ``BTD_QP_ACCELERATOR=numpy``
and ``=numba`` (the compiled planning cycle and Kalman step), and prints both and their
ratio, measured in the same run. The load average is printed with the figures (the machine
is shared).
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

ACCEL = "BTD_QP_ACCELERATOR"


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
    parser.add_argument(
        "--compare", action="store_true", help="Monte Carlo with numpy and numba, interleaved"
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
        modes = ("numpy", "numba") if args.compare else (os.environ.get(ACCEL, "numpy"),)
        montecarlo(args.montecarlo, names, args.robot, modes)
    return 0


def montecarlo(runs: int, planners: tuple[str, ...], robot: str, modes: tuple[str, ...]) -> None:
    """Serial throughput on the first ``runs`` scenarios of a Monte Carlo batch, per mode."""
    config = MonteCarloConfig(runs=runs, planners=planners, robot=robot)
    tasks = make_tasks(config)
    wall = {m: {p: [] for p in planners} for m in modes}
    cpu = {m: {p: [] for p in planners} for m in modes}
    warm = {}
    for mode in modes:  # one-off costs outside the figures: planner build, numba load
        os.environ[ACCEL] = mode
        t0 = time.perf_counter()
        run_task(tasks[0])
        warm[mode] = time.perf_counter() - t0
    for task in tasks:
        for mode in modes:
            os.environ[ACCEL] = mode
            t0, c0 = time.perf_counter(), time.process_time()
            run_task(task)
            wall[mode][task.planner].append(time.perf_counter() - t0)
            cpu[mode][task.planner].append(time.process_time() - c0)
    print(
        f"\n## Monte Carlo throughput, one process ({runs} random scenarios, base seed 0, "
        f"{robot} robot; modes interleaved task by task; load average {load()})\n"
    )
    print(
        "| mode | planner | simulations | wall s | simulations/s (wall) | CPU s "
        "| simulations/s (CPU) | ms CPU per simulation, median |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for mode in modes:
        for name in planners:
            w, c = sum(wall[mode][name]), sum(cpu[mode][name])
            n = len(wall[mode][name])
            print(
                f"| {mode} | {name} | {n} | {w:.2f} | {n / w:.2f} | {c:.2f} | {n / c:.2f} "
                f"| {1e3 * float(np.median(cpu[mode][name])):.0f} |"
            )
        n = len(tasks)
        w = sum(sum(v) for v in wall[mode].values())
        c = sum(sum(v) for v in cpu[mode].values())
        print(f"| {mode} | all | {n} | {w:.2f} | {n / w:.2f} | {c:.2f} | {n / c:.2f} | |")
    if len(modes) == 2:
        a, b = modes
        ca = sum(sum(v) for v in cpu[a].values())
        cb = sum(sum(v) for v in cpu[b].values())
        print(f"\nCPU time {b} / {a}: {cb / ca:.3f} ({ca / cb:.2f}× faster)")
    print(
        "First task (planner construction, numba load from its cache or compilation): "
        + ", ".join(f"{m} {1e3 * t:.0f} ms" for m, t in warm.items())
    )


if __name__ == "__main__":
    sys.exit(main())
