"""The performance figures of issue 13 in one command (about a minute on a quiet 2-core machine).

Run: ``python benchmarks/bench_figures.py`` (``--runs N`` for the Monte Carlo batch, default
40 scenarios × 3 planners; ``--cycles N`` per planner case). ``--limits`` prints only case 4
(about 20 s); ``--cycle-only`` only case 1; ``--against REV`` adds to case 1 an A/B of the
compiled cycle against git revision ``REV``.

Prints, with the machine and the load average before and after:

1. the BTD-PFP planning cycle with 5 obstacles (``plan()`` with a list of
   :class:`~btd_qp.pfp.ObjectEstimate`, the ``paper`` and ``simulation`` presets: continuous
   field, three iterations, C² start; ``t_now`` advancing by 0.1 s), median wall and CPU time,
   the numpy path (``BTD_QP_ACCELERATOR=numpy``, the default) and the compiled one
   (``=numba``) interleaved in blocks in the same process, and their ratio;
2. the Monte Carlo throughput: ``run_montecarlo`` on 2 worker processes (what
   ``btd-qp montecarlo --runs N --workers 2`` runs; worker start-up included) with the compiled
   path, and with the numpy path on half the runs for the ratio;
3. the one-off costs: ``import btd_qp`` and the load of the compiled kernels from numba's
   cache in a fresh process (the first run after an install or an edit of the kernels
   compiles them into the cache first: 20–70 s once, reported);
4. the cycle with limits in the loop (issue 10 item 3; goal: median <= 1 ms):
   ``BTDPFPPlanner(cfg, constraints=[CurvatureBound(1), AccelerationBound(3),
   VelocityBound(2.5)])``, the paper preset, 5 obstacles, through its compiled re-solve
   (``reduced:daqp``, and ``direct:clarabel`` for comparison). The robot's estimate moves by a
   few cm and cm/s every cycle (the scene stays), so the reference and every plugin's terms
   are new each cycle, as in a receding-horizon loop. The planner without limits is the
   baseline measured in the same process, blocks interleaved; the part spent in
   ``CompiledDeformation.solve`` and its solver are timed inside the same cycles; the count
   of compilations (1: never rebuilt) and of fallbacks is printed, and the share of the
   re-solves that ``reduced:daqp`` answered by the closed form alone (no bound binds: the
   equality-constrained optimum holds every row, so no subproblem is formed; its "solver"
   time is then that check). A second ``reduced:daqp`` planner has the bounds tightened to
   ``CurvatureBound(0.1)``, ``AccelerationBound(0.5)``, ``VelocityBound(1.8)`` (``BINDING``),
   which bind in about 80 % of these re-solves (its closed-form share: about 20 %); the p90
   of the wall time is printed too. With numba also the same
   re-solve with the answer check and ``CurvatureBound``'s design in numpy (they follow
   ``BTD_QP_ACCELERATOR`` at each call), interleaved: what their compiled calls save.

With ``--against REV`` (a commit; a branch is resolved when the run starts), case 1 also
times the compiled cycle of this tree and of ``REV`` (exported with ``git archive`` into the
temporary directory, numba's cache kept there between runs) in two worker processes driven
in alternating blocks of 200 cycles, so both see the same machine; it prints both medians,
their ratio, and the largest difference between the two trees' plans over the first 100
cycles (0 when the change is speed only).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

ACCEL = "BTD_QP_ACCELERATOR"
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def load() -> str:
    return ", ".join(f"{x:.1f}" for x in os.getloadavg())


def cycles(settings: str, n_cycles: int) -> dict[str, tuple[float, float]]:
    """Median (wall, CPU) [s] of a BTD-PFP cycle per mode, blocks of 200 cycles interleaved."""
    from bench_pfp import scenario

    from btd_qp.pfp import BTDPFPPlanner
    from btd_qp.sim.loop import simulation_pfp_config

    cfg = simulation_pfp_config(0.3, settings)
    robot, obstacles, goal = scenario(5, 0)
    planners = {}
    for mode in ("numpy", "numba"):
        os.environ[ACCEL] = mode
        planners[mode] = BTDPFPPlanner(cfg)
    wall: dict[str, list[float]] = {m: [] for m in planners}
    cpu: dict[str, list[float]] = {m: [] for m in planners}
    clock = {m: iter(np.arange(10**7) * 0.1) for m in planners}
    for block in range(max(n_cycles // 200, 1) + 1):
        for mode, planner in planners.items():
            for _ in range(200):
                t = next(clock[mode])
                # the CPU clock outside the wall one: it is a system call (~0.6 µs here)
                c0 = time.thread_time()
                w0 = time.perf_counter()
                planner.plan(t, robot, obstacles, goal)
                w1 = time.perf_counter()
                c1 = time.thread_time()
                if block:  # the first block warms up
                    cpu[mode].append(c1 - c0)
                    wall[mode].append(w1 - w0)
    return {m: (float(np.median(wall[m])), float(np.median(cpu[m]))) for m in planners}


#: A worker of ``--against``: the compiled ``paper``/``simulation`` cycle of the ``btd_qp`` on
#: its path; ``plans PATH`` saves the first 100 cycles' plan arrays, ``N`` times N cycles.
_WORKER = """
import json, sys, time
import numpy as np
from bench_pfp import scenario
from btd_qp.pfp import BTDPFPPlanner
from btd_qp.sim.loop import simulation_pfp_config

planner = BTDPFPPlanner(simulation_pfp_config(0.3, sys.argv[1]))
robot, obstacles, goal = scenario(5, 0)
names = ("predicted_robot", "predicted_robot_cov", "targets", "predicted_obstacles",
         "predicted_obstacle_cov", "repulsive_forces", "displacements", "attractive_forces")
clock = iter(np.arange(10**7) * 0.1)
print("ready", flush=True)
for line in sys.stdin:
    cmd = line.split()
    if cmd[0] == "plans":
        plans = [planner.plan(next(clock), robot, obstacles, goal) for _ in range(100)]
        arrays = {n: np.stack([getattr(p, n) for p in plans]) for n in names}
        arrays["control_points"] = np.stack([p.trajectory.control_points for p in plans])
        np.savez(cmd[1], **arrays)
        print("saved", flush=True)
        continue
    out = []
    for _ in range(int(cmd[0])):
        t = next(clock)
        w0 = time.perf_counter()
        planner.plan(t, robot, obstacles, goal)
        out.append(time.perf_counter() - w0)
    print(json.dumps(out), flush=True)
"""


def against(rev: str, settings: str, n_cycles: int) -> tuple[float, float, float]:
    """Median compiled cycle [s] of this tree and of git revision ``rev``, and the largest
    plan difference, from two workers driven in alternating blocks of 200 cycles."""
    sha = subprocess.run(["git", "-C", ROOT, "rev-parse", rev], capture_output=True,
                         text=True, check=True).stdout.strip()  # fmt: skip
    tree = os.path.join(tempfile.gettempdir(), f"btd_qp_bench_{sha[:12]}")
    if not os.path.isdir(tree):  # exported once (whole, or not at all), then reused
        part = tempfile.mkdtemp(dir=tempfile.gettempdir())
        archive = subprocess.run(["git", "-C", ROOT, "archive", sha, "btd_qp", "constraints"],
                                 capture_output=True, check=True).stdout  # fmt: skip
        subprocess.run(["tar", "-x", "-C", part], input=archive, check=True)
        os.rename(part, tree)
    workers = {}
    for name, path in (("this tree", ROOT), (rev, tree)):
        env = {**os.environ, ACCEL: "numba",
               "PYTHONPATH": os.pathsep.join([path, os.path.join(ROOT, "benchmarks")])}  # fmt: skip
        workers[name] = subprocess.Popen(
            [sys.executable, "-c", _WORKER, settings], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, text=True, env=env, cwd=tempfile.gettempdir(),
        )  # fmt: skip

    def ask(w: subprocess.Popen, line: str) -> str:
        assert w.stdin is not None and w.stdout is not None
        w.stdin.write(line + "\n")
        w.stdin.flush()
        return w.stdout.readline()

    for w in workers.values():  # numba's load (or a first compilation of the revision's)
        assert w.stdout is not None and w.stdout.readline().strip() == "ready"
    saved = {}
    for i, w in enumerate(workers.values()):
        saved[i] = os.path.join(tempfile.gettempdir(), f"btd_qp_bench_plans_{os.getpid()}_{i}.npz")
        ask(w, f"plans {saved[i]}")
    with np.load(saved[0]) as a, np.load(saved[1]) as b:
        diff = max(float(np.abs(a[k] - b[k]).max()) for k in a.files)
    for path in saved.values():
        os.remove(path)
    times: dict[str, list[float]] = {name: [] for name in workers}
    for block in range(max(n_cycles // 200, 1) + 1):
        for name, w in workers.items():
            got = json.loads(ask(w, "200"))
            if block:  # the first block warms up
                times[name].extend(got)
    for w in workers.values():
        assert w.stdin is not None
        w.stdin.close()
        w.wait()
    this, other = (float(np.median(times[name])) for name in workers)
    return this, other, diff


FREE = (1.0, 3.0, 2.5)  # CurvatureBound, AccelerationBound, VelocityBound: never bind here
BINDING = (0.1, 0.5, 1.8)  # the same bounds tightened: they bind in most cycles


def limits(
    n_cycles: int, mode: str, p90: dict[str, float] | None = None
) -> list[tuple[str, float, float, float, float, int, int, float]]:
    """Per planner: (label, median wall, median CPU, median in the compiled solve, median in
    its solver [s], compilations, fallbacks, share of the timed solves the closed form
    answered (``reduced:daqp``'s stop when no bound binds; NaN for other engines)); blocks
    of 100 cycles interleaved. ``p90``, when given, receives each planner's 90th percentile
    of the wall time [s]."""
    p90 = {} if p90 is None else p90
    from bench_pfp import scenario

    from btd_qp import available_methods
    from btd_qp.constraints import AccelerationBound, CurvatureBound, VelocityBound
    from btd_qp.pfp import BTDPFPPlanner, ObjectEstimate
    from btd_qp.sim.loop import simulation_pfp_config

    os.environ[ACCEL] = mode
    cfg = simulation_pfp_config(0.3, "paper")
    robot, obstacles, _ = scenario(5, 2011)
    goal = np.array([100.0, 0.0])  # beyond the horizon: the robot cruises at 1.5 m/s

    # the robot's estimate moves a little every cycle: a new reference each time
    def state(j: int) -> list[float]:
        c, s = np.cos, np.sin
        return [0.02 * s(j), 0.02 * c(1.3 * j), 1.5 + 0.05 * s(0.7 * j), 0.05 * c(0.9 * j)]

    estimates = [ObjectEstimate(x=state(j), P=robot.P, radius=robot.radius) for j in range(1000)]
    planners: dict[str, BTDPFPPlanner] = {"no limits (operator)": BTDPFPPlanner(cfg)}
    inner: dict[str, list[tuple[float, float]]] = {}
    # in numba mode also the same re-solve with the check and the curvature design in numpy
    # (they follow BTD_QP_ACCELERATOR at each call): the compiled parts' share, same process
    # the bounds binding in most cycles (BINDING) as well as the default ones (FREE)
    cases = [("reduced:daqp", mode, FREE), ("direct:clarabel", mode, FREE)]
    cases.insert(1, ("reduced:daqp", mode, BINDING))
    if mode == "numba":
        cases.insert(1, ("reduced:daqp", "numpy", FREE))
    check_mode: dict[str, str] = {}
    for method, check, (kappa, acc, vel) in cases:
        if method not in available_methods():
            continue
        label = f"limits, {method}" + (", numpy check and design" if check != mode else "")
        if (kappa, acc, vel) != FREE:
            label = f"binding limits ({kappa:g}, {acc:g}, {vel:g}), {method}"
        check_mode[label] = check
        bounds = [CurvatureBound(kappa), AccelerationBound(acc), VelocityBound(vel)]
        planner = BTDPFPPlanner(cfg, constraints=bounds, method=method)
        planners[label] = planner
        inner[label] = []
        comp = planner.compiled
        solve = comp.solve

        def timed(*a: object, _solve=solve, _out=inner[label], **k: object) -> object:
            t0 = time.perf_counter()
            res = _solve(*a, **k)
            _out.append((time.perf_counter() - t0, res.solve_time))
            return res

        comp.solve = timed
    wall: dict[str, list[float]] = {m: [] for m in planners}
    cpu: dict[str, list[float]] = {m: [] for m in planners}
    hits: dict[str, int] = {}  # the closed-form stops before the timed blocks

    def stops(planner: BTDPFPPlanner) -> int:  # -1: an engine without that stop
        return int(getattr(planner.compiled._handle, "closed_form_hits", -1))

    blocks = max(n_cycles // 100, 1)
    for block in range(blocks + 1):
        for label, planner in planners.items():
            if label in inner and block == 1:
                inner[label].clear()  # the first block warms up
                hits[label] = stops(planner)
            os.environ[ACCEL] = check_mode.get(label, mode)
            for i in range(100):
                j = block * 100 + i
                w0, c0 = time.perf_counter(), time.thread_time()
                planner.plan(0.1 * j, estimates[j % len(estimates)], obstacles, goal)
                if block:
                    cpu[label].append(time.thread_time() - c0)
                    wall[label].append(time.perf_counter() - w0)
            os.environ[ACCEL] = mode
    out = []
    for label, planner in planners.items():
        arr = np.array(inner.get(label) or [(np.nan, np.nan)])
        p90[label] = float(np.percentile(wall[label], 90))
        comp = planner.compiled
        share = np.nan
        if label in hits and hits[label] >= 0 and len(inner[label]):
            share = (stops(planner) - hits[label]) / len(inner[label])
        out.append(
            (
                label,
                float(np.median(wall[label])),
                float(np.median(cpu[label])),
                float(np.median(arr[:, 0])),
                float(np.median(arr[:, 1])),
                comp.compilations if comp is not None else 0,
                planner.fallbacks if comp is not None else 0,
                float(share),
            )
        )
    return out


def print_limits(n_cycles: int) -> None:
    from btd_qp import _accel

    modes = ["numba", "numpy"] if _accel.installed() else ["numpy"]
    print(
        "## BTD-PFP cycle with limits in the loop (goal: median <= 1 ms, no recompilation)\n\n"
        "paper preset, 5 obstacles, CurvatureBound(1) + AccelerationBound(3) + "
        "VelocityBound(2.5) (no bound binds on this 1.5 m/s cruise), and the same bounds "
        f"tightened to {BINDING} so that they bind in most cycles (the closed-form stops "
        "column: the share of cycles where none binds); a new reference every cycle. "
        "Base cycle: BTD_QP_ACCELERATOR.\n"
    )
    print(
        "| base cycle | planner | median wall µs | median CPU µs | × no limits (CPU) "
        "| in compiled solve µs | of which solver µs | compilations | fallbacks "
        "| closed-form stops | p90 wall µs |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for mode in modes:
        p90: dict[str, float] = {}
        rows = limits(n_cycles, mode, p90)
        base_cpu = rows[0][2]
        for label, w, c, s_in, s_solver, comps, falls, share in rows:
            best = "**" if label == "limits, reduced:daqp" else ""
            stop = "—" if np.isnan(share) else f"{100 * share:.0f} %"
            extra = (
                "— | — | — | — | —"
                if label.startswith("no limits")
                else f"{1e6 * s_in:.0f} | {1e6 * s_solver:.0f} | {comps} | {falls} | {stop}"
            )
            print(
                f"| {mode} | {label} | {best}{1e6 * w:.0f}{best} | {1e6 * c:.0f} | "
                f"{c / base_cpu:.1f}× | {extra} | {1e6 * p90[label]:.0f} |"
            )
    print()


def montecarlo(runs: int, mode: str) -> tuple[int, float, float]:
    """(simulations, elapsed [s], simulations/s) of a batch on 2 workers in ``mode``."""
    from btd_qp.sim.executors import ProcessExecutor
    from btd_qp.sim.montecarlo import MonteCarloConfig, run_montecarlo

    os.environ[ACCEL] = mode  # inherited by the worker processes
    with ProcessExecutor(2) as ex:
        result = run_montecarlo(MonteCarloConfig(runs=runs), ex)
    return len(result.records), result.elapsed, result.throughput


def fresh(code: str) -> float:
    """Seconds ``code`` takes in a fresh interpreter (numba mode)."""
    env = {**os.environ, ACCEL: "numba", "PYTHONPATH": ROOT}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    return float(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=40, help="Monte Carlo scenarios")
    parser.add_argument("--cycles", type=int, default=2000, help="timed cycles per case")
    parser.add_argument(
        "--limits", action="store_true", help="only the cycle with limits in the loop"
    )
    parser.add_argument("--cycle-only", action="store_true", help="only the planning cycle")
    parser.add_argument("--against", metavar="REV", help="A/B of the compiled cycle vs REV")
    args = parser.parse_args(argv)
    print(
        f"# Issue 13 figures\n\n{platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}; "
        f"load average before: {load()}\n"
    )
    if args.limits:
        print_limits(min(args.cycles, 1000))
        print(f"Load average after: {load()}")
        return 0
    if not args.cycle_only:  # first: the first load after an edit of the kernels compiles
        t_import = fresh("import time; t = time.perf_counter(); import btd_qp; "
                         "print(time.perf_counter() - t)")  # fmt: skip
        load_kernels = (
            "import time; from btd_qp.pfp import _fast; t = time.perf_counter(); "
            "_fast.cycle_kernels('numba'); print(time.perf_counter() - t)"
        )
        t_first = fresh(load_kernels)  # compiles once into an empty numba cache
        t_kernels = fresh(load_kernels)
    print("## BTD-PFP cycle, 5 obstacles, plan() (goal: median <= 50 µs)\n")
    print("| preset | numpy wall µs | numpy CPU µs | numba wall µs | numba CPU µs | ratio |")
    print("|---|---|---|---|---|---|")
    for settings in ("paper", "simulation"):
        r = cycles(settings, args.cycles)
        (nw, nc), (fw, fc) = r["numpy"], r["numba"]
        print(
            f"| {settings} | {1e6 * nw:.1f} | {1e6 * nc:.1f} | **{1e6 * fw:.1f}** "
            f"| {1e6 * fc:.1f} | {nc / fc:.1f}× |"
        )
    if args.against:
        rev = args.against
        print(f"\n### The compiled cycle against {rev} (two workers, alternating blocks)\n")
        print(f"| preset | this tree µs | {rev} µs | this / {rev} | largest plan difference |")
        print("|---|---|---|---|---|")
        for settings in ("paper", "simulation"):
            this, other, diff = against(rev, settings, args.cycles)
            print(
                f"| {settings} | **{1e6 * this:.1f}** | {1e6 * other:.1f} | {this / other:.3f} "
                f"| {diff:.3g} |"
            )
    if args.cycle_only:
        print(f"\nLoad average after: {load()}")
        return 0
    print()
    print_limits(min(args.cycles, 1000))
    print("## Monte Carlo on 2 workers (goal: >= 20 simulations/s)\n")
    print("| mode | simulations | elapsed s (worker start-up included) | simulations/s |")
    print("|---|---|---|---|")
    fast = montecarlo(args.runs, "numba")
    slow = montecarlo(max(args.runs // 2, 1), "numpy")
    for mode, (n, elapsed, rate) in (("numba", fast), ("numpy", slow)):
        best = "**" if mode == "numba" else ""
        print(f"| {mode} | {n} | {elapsed:.1f} | {best}{rate:.1f}{best} |")
    print(f"\nnumba / numpy throughput: {fast[2] / slow[2]:.1f}×")
    print(
        f"\nOne-off, fresh process: import btd_qp {1e3 * t_import:.0f} ms; compiled kernels "
        f"from numba's cache {1e3 * t_kernels:.0f} ms (numba's import included); this run's "
        f"first load {t_first:.1f} s (a compilation when the cache was empty)."
    )
    print(f"Load average after: {load()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
