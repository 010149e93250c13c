"""Benchmark of the real-time path with constraint plugins. Prints a markdown report.

Run: ``python benchmarks/bench_constraints.py`` (``--quick`` for a smoke run, ``--clock cpu``
to time the process's CPU only, which ignores other jobs on a shared machine).
``--summary`` prints only the headline figures in under a minute: the BTD-PFP cycle with
limits in the loop (``reduced:daqp`` against ``direct:clarabel`` and the planner without
limits; ``BTD_QP_ACCELERATOR=numba`` for the compiled base cycle, as in
``benchmarks/bench_figures.py --limits``, which also moves the reference every cycle) and
the compiled re-solve's Python overhead.

The problem: the paper's k = 8 layout (Fig. 3 example) elevated to degree 3, soft targets
(``SoftTargets(10)``), a curvature bound and a velocity bound chosen so that both bind. Each
timed call gets *new targets* (the Fig. 3 field plus noise). Rows, all medians in one
process so the ratios share a baseline:

* afresh: ``btd_qp.deform`` — build the program (plugins' terms, assembly) and solve it;
* compiled: ``CompiledDeformation.solve`` on the same problem, compiled once before timing
  (cvxpy DPP, and the direct Clarabel / OSQP engines);
* the same with a new *reference* each call too (a receding-horizon loop: the plugins'
  terms are re-evaluated every time);
* the linear variants (``CurvatureBound(linear=True)``, ``VelocityBound(norm="inf")``),
  which a QP solver (OSQP) can take.

Goal of the issue: re-solve ≤ 1 ms and ≥ 10× faster than afresh.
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
from collections.abc import Callable, Sequence  # noqa: E402

import numpy as np  # noqa: E402

from btd_qp import PiecewiseBezier, available_methods, deform  # noqa: E402
from btd_qp.compiled import CompiledDeformation  # noqa: E402
from btd_qp.constraints import CurvatureBound, SoftTargets, VelocityBound, curvature_samples  # noqa: E402
from btd_qp.examples import fig3_example  # noqa: E402
from btd_qp.exceptions import BTDError  # noqa: E402
from btd_qp.plugin import Constraint  # noqa: E402

#: The dense reduced engine, where DAQP is installed.
FAST = [m for m in ("reduced:daqp",) if m in available_methods()]

CLOCKS: dict[str, Callable[[], float]] = {
    "wall": time.perf_counter,
    "cpu": time.process_time,
    "thread": lambda: time.clock_gettime(time.CLOCK_THREAD_CPUTIME_ID),
}


def machine() -> str:
    """One-line description of the machine."""
    return (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, numpy {np.__version__}"
    )


def problem(seed: int, count: int):
    """Reference, target times, a list of target sets, and the binding plugin sets."""
    ex = fig3_example()
    traj = ex.trajectory.elevate(3)
    tt = ex.target_times
    rng = np.random.default_rng(seed)
    targets = []
    for _ in range(count):
        noise = rng.normal(scale=0.2, size=ex.vectors.shape)
        noise[0] = 0.0  # the start stays where the robot is
        targets.append(ex.targets + noise)
    soft = SoftTargets(10.0)
    free = deform(traj, tt, ex.targets, constraints=[soft])
    kappa_free = float(curvature_samples(free.trajectory).max())
    speed_free = float(np.linalg.norm(free.trajectory.derivative(1).sample(2001)[1], axis=1).max())
    # a 0.5 m turning radius and 0.8 m/s (start speed 0.5 m/s): both bind on this problem
    kappa_max, v_max = 2.0, 0.8
    conic = [CurvatureBound(kappa_max), VelocityBound(v_max), soft]
    linear = [CurvatureBound(kappa_max, linear=True), VelocityBound(v_max, norm="inf"), soft]
    for plugins in (conic, linear):  # each bound changes the answer: it is active
        both = deform(traj, tt, ex.targets, "cvxpy:CLARABEL", constraints=plugins)
        for drop in plugins[:2]:
            rest = [p for p in plugins if p is not drop]
            other = deform(traj, tt, ex.targets, "cvxpy:CLARABEL", constraints=rest)
            if np.abs(other.displacements - both.displacements).max() < 1e-6:
                raise RuntimeError(f"{drop!r} does not bind on the benchmark problem")
    return traj, tt, targets, conic, linear, (kappa_free, kappa_max, speed_free, v_max)


def timed(fn: Callable[[int], object], repeats: int, clock: Callable[[], float]) -> np.ndarray:
    """Times [s] of ``fn(i)`` for ``i = 0 … repeats−1`` after two untimed warm-up calls."""
    fn(0)
    fn(1)
    out = np.empty(repeats)
    for i in range(repeats):
        t0 = clock()
        fn(i)
        out[i] = clock() - t0
    return out


def run(args: argparse.Namespace) -> str:
    clock = CLOCKS[args.clock]
    reps = 20 if args.quick else args.repeats
    fresh_reps = max(reps // 5, 10)
    traj, tt, targets, conic, linear, info = problem(args.seed, 64)
    n_t = len(targets)

    refused: dict[str, int] = {}

    def afresh(method: str, plugins: Sequence[Constraint]) -> Callable[[int], object]:
        def run(i: int) -> object:
            try:
                return deform(traj, tt, targets[i % n_t], method, constraints=plugins)
            except BTDError:  # an answer the check refused: timed all the same, and counted
                refused[method] = refused.get(method, 0) + 1
                return None

        return run

    solver_times: list[float] = []
    native_times: list[float] = []

    def compiled(
        comp: CompiledDeformation, references: Sequence[PiecewiseBezier] | None
    ) -> Callable[[int], object]:
        def run(i: int) -> object:
            # a new reference every call, as in a receding-horizon loop (earlier results)
            ref = traj if references is None else references[i % len(references)]
            res = comp.solve(ref, targets[i % n_t])
            solver_times.append(float(res.info.get("solver_time") or np.nan))
            native_times.append(res.solve_time)  # wall time of the solver call itself
            return res

        return run

    rows: list[tuple[str, str, float, float, float, float | None]] = []
    # the Python time around the solver: median call minus the solver's time, per path;
    # (path, overhead vs reported, reported, overhead vs native call, native call)
    overheads: list[tuple[str, float, float, float, float]] = []

    def deviation(comp: CompiledDeformation, method: str, plugins: Sequence[Constraint]) -> float:
        worst = 0.0
        for t in targets[:8]:
            a = comp.solve(traj, t).displacements
            b = deform(traj, tt, t, method, constraints=plugins).displacements
            worst = max(worst, float(np.abs(a - b).max()))
        return worst

    for label, plugins, fresh_methods, engines in (
        (
            "conic (SOC)",
            conic,
            ["cvxpy:CLARABEL", "cvxpy:ECOS"],
            ["CLARABEL", "direct:clarabel", *FAST],
        ),
        (
            "linear (polygon/box)",
            linear,
            ["cvxpy:CLARABEL", "qpsolvers:clarabel", "qpsolvers:osqp"],
            ["OSQP", "direct:osqp", "direct:clarabel", *FAST],
        ),
    ):
        # the speed-up is against the fastest way of building and solving afresh
        fresh = {
            m: float(np.median(timed(afresh(m, plugins), fresh_reps, clock))) for m in fresh_methods
        }
        base_med = min(fresh.values())
        fresh_method = min(fresh, key=fresh.get)
        for m, med in fresh.items():
            note = f" ({refused[m]} answers refused by the check)" if refused.get(m) else ""
            rows.append((label, f"afresh: deform({m!r}){note}", med, base_med / med, 0.0, None))
        pool = [
            deform(traj, tt, t, "cvxpy:CLARABEL", constraints=plugins).trajectory
            for t in targets[-8:]
        ]
        for engine in engines:
            t0 = clock()
            comp = CompiledDeformation(traj, tt, plugins, engine)
            compile_time = clock() - t0
            dev = deviation(comp, fresh_method, plugins)
            for moving in (False, True):
                solver_times.clear()
                native_times.clear()
                times = timed(compiled(comp, pool if moving else None), reps, clock)
                med = float(np.median(times))
                own = np.asarray(solver_times[2:])  # the timed calls (after two warm-ups)
                native = np.asarray(native_times[2:])
                if not moving and args.clock == "wall" and np.isfinite(own).all():
                    overheads.append(
                        (
                            f"{label}, {comp.method}",
                            float(np.median(times - own)),
                            float(np.median(own)),
                            float(np.median(times - native)),
                            float(np.median(native)),
                        )
                    )
                what = "new reference + targets" if moving else "new targets"
                rows.append(
                    (
                        label,
                        f"{comp.method} — {what}",
                        med,
                        base_med / med,
                        dev,
                        compile_time if not moving else None,
                    )
                )
            if comp.compilations != 1:
                raise RuntimeError(f"{engine}: recompiled {comp.compilations - 1} times")

    kappa_free, kappa_max, speed_free, v_max = info
    lines = [
        "# bench_constraints: compiled re-solve vs building afresh",
        "",
        f"- machine: {machine()}; clock: {args.clock}; BLAS threads: {_threads}",
        f"- problem: k = {traj.k}, degree {traj.degree}, m = {len(tt)} soft targets (w = 10), "
        f"{traj.k * (traj.degree + 1) * traj.dim} unknowns; CurvatureBound({kappa_max:.3f} 1/m) "
        f"(free: {kappa_free:.3f}), VelocityBound({v_max:.3f} m/s) (free: {speed_free:.3f})",
        f"- medians over {reps} re-solves ({fresh_reps} afresh), new targets every call",
        "",
        "| constraints | path | median [ms] | speed-up vs fastest afresh | max |Δε| vs it [m] "
        "| compile [ms] |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for label, path, med, speedup, dev, comp_t in rows:
        lines.append(
            f"| {label} | {path} | {1e3 * med:.3f} | {speedup:.1f}× | "
            f"{'—' if path.startswith('afresh') else f'{dev:.1e}'} | "
            f"{'—' if comp_t is None else f'{1e3 * comp_t:.1f}'} |"
        )
    lines += [
        "",
        "Python overhead of a re-solve with new targets (median of call − the solver's time; "
        "wall clock, so only with --clock wall). Two baselines: the time the solver reports "
        "(Clarabel's `solve_time`, which exceeds the wall time of its own call by ~0.2 ms: it "
        "counts work outside that call) and the wall time of the solver call itself, measured "
        "by the handle around it:",
        "",
        "| path | overhead vs reported [ms] | reported [ms] | ratio | overhead vs call [ms] "
        "| call [ms] | ratio |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for path, gap, own_med, gap_n, native_med in overheads:
        lines.append(
            f"| {path} | {1e3 * gap:.3f} | {1e3 * own_med:.3f} | {gap / own_med:.0%} | "
            f"{1e3 * gap_n:.3f} | {1e3 * native_med:.3f} | {gap_n / native_med:.0%} |"
        )
    best = min(r[2] for r in rows if not r[1].startswith("afresh"))
    lines += ["", f"Fastest re-solve: {1e3 * best:.3f} ms (goal ≤ 1 ms, ≥ 10× afresh)."]
    return "\n".join(lines)


def _time_solver_calls(
    comp: CompiledDeformation, out: list[float], clock: Callable[[], float]
) -> None:
    """Record the time of every call into the solver itself (Clarabel's ``solve``, or the
    reduced engine's dense solve) in ``out``."""
    handle = comp._handle
    if hasattr(handle, "_solver") and handle._solver is not None:

        class Timed:  # Clarabel's solver object with its solve() timed
            def __init__(self, inner: object) -> None:
                self.inner = inner

            def solve(self) -> object:
                t0 = clock()
                res = self.inner.solve()
                out.append(clock() - t0)
                return res

            def update(self, **data: object) -> object:
                return self.inner.update(**data)

        handle._solver = Timed(handle._solver)
    else:
        solve = handle._solve

        def timed(*a: object, **k: object) -> object:
            t0 = clock()
            res = solve(*a, **k)
            out.append(clock() - t0)
            return res

        handle._solve = timed


FREE = (1.0, 3.0, 2.5)  # CurvatureBound, AccelerationBound, VelocityBound: never bind here
BINDING = (0.1, 0.5, 1.8)  # tightened: they bind in most cycles of the summary's cruise


def summary(args: argparse.Namespace) -> str:
    """The headline figures in under a minute (``--summary``): the planner cycle with limits
    in the loop, and the compiled re-solve's Python overhead, each against a baseline
    measured in the same process."""
    from bench_pfp import scenario

    from btd_qp.constraints import AccelerationBound
    from btd_qp.pfp import BTDPFPPlanner, ObjectEstimate
    from btd_qp.sim.loop import simulation_pfp_config

    cpu = time.process_time
    wall = time.perf_counter
    cycles = 40 if args.quick else 300
    cfg = simulation_pfp_config(0.3, "paper")
    robot, obstacles, _ = scenario(5, args.seed)
    # cruise speed and a goal beyond the horizon: the curvature surrogate needs a moving robot
    robot = ObjectEstimate(x=[0.0, 0.0, 1.5, 0.0], P=robot.P, radius=robot.radius)
    goal = np.array([100.0, 0.0])

    def state(j: int) -> list[float]:  # the estimate of bench_figures --limits
        c, s = np.cos, np.sin
        return [0.02 * s(j), 0.02 * c(1.3 * j), 1.5 + 0.05 * s(0.7 * j), 0.05 * c(0.9 * j)]

    moving = [
        ObjectEstimate(x=state(j), P=robot.P, radius=robot.radius) for j in range(cycles + 10)
    ]
    lines = [
        "# bench_constraints --summary",
        "",
        f"- machine: {machine()}; BLAS threads: {_threads}; load (1, 5, 15 min): "
        f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}; base cycle: "
        f"BTD_QP_ACCELERATOR={os.environ.get('BTD_QP_ACCELERATOR', 'numpy')}",
        f"- planner: BTD-PFP, paper preset (T = {cfg.period:g} s, T_h = {cfg.horizon:g} s, degree "
        f"{cfg.degree}, continuous field, C² start), 5 obstacles, {cycles} cycles after 10 "
        "warm-up, t_now advancing by 0.1 s; limits = CurvatureBound(1), AccelerationBound(3), "
        'VelocityBound(2.5), which never bind on this cruise; "binding": the same bounds '
        f"tightened to {BINDING} and the robot's estimate moving by a few cm and cm/s every "
        "cycle (as in bench_figures --limits), so that they bind in most cycles (closed-form "
        "share: the re-solves where none binds, answered without a subproblem)",
        "",
        "| planner cycle | median CPU [ms] | median wall [ms] | p90 wall [ms] | in the compiled "
        "re-solve [ms] | of which the solver [ms] | compilations | fallbacks | closed-form "
        "share |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    variants = [("no limits (operator)", None, FREE)]
    variants += [(f"limits, {m}", m, FREE) for m in (*FAST, "direct:clarabel")]
    variants.insert(2, ("binding limits, reduced:daqp", "reduced:daqp", BINDING))
    for label, method, (kappa, acc, vel) in variants:
        limits = [CurvatureBound(kappa), AccelerationBound(acc), VelocityBound(vel)]
        planner = (
            BTDPFPPlanner(cfg)
            if method is None
            else BTDPFPPlanner(cfg, constraints=limits, method=method)
        )
        inner: list[tuple[float, float]] = []
        if method is not None:
            comp = planner.compiled
            solve = comp.solve

            def timed_solve(
                *a: object, _solve: Callable = solve, _inner: list = inner, **k: object
            ) -> object:
                t0 = wall()
                res = _solve(*a, **k)
                _inner.append((wall() - t0, res.solve_time))
                return res

            comp.solve = timed_solve
        t_now = iter(np.arange(10**6) * 0.1)
        # the binding variant: a new estimate every cycle (a fixed one gives the same plan)
        ests = moving if label.startswith("binding") else [robot] * (cycles + 10)
        for i in range(10):
            planner.plan(next(t_now), ests[i], obstacles, goal)
        inner.clear()
        handle = getattr(planner.compiled, "_handle", None)
        hits0 = getattr(handle, "closed_form_hits", None)
        c_times, w_times = np.empty(cycles), np.empty(cycles)
        for i in range(cycles):
            t = next(t_now)
            c0, w0 = cpu(), wall()
            planner.plan(t, ests[10 + i], obstacles, goal)
            c_times[i], w_times[i] = cpu() - c0, wall() - w0
        if method is None:
            extra = "— | — | — | — | —"
        else:
            arr = np.array(inner) if inner else np.full((1, 2), np.nan)
            share = (
                "—"
                if hits0 is None or not len(inner)
                else f"{(handle.closed_form_hits - hits0) / len(inner):.0%}"
            )
            extra = (
                f"{1e3 * np.median(arr[:, 0]):.3f} | {1e3 * np.median(arr[:, 1]):.3f} | "
                f"{planner.compiled.compilations} | {planner.fallbacks} | {share}"
            )
        lines.append(
            f"| {label} | {1e3 * np.median(c_times):.3f} | {1e3 * np.median(w_times):.3f} | "
            f"{1e3 * np.percentile(w_times, 90):.3f} | {extra} |"
        )

    traj, tt, targets, conic, _, _ = problem(args.seed, 64)
    lines += [
        "",
        f"Compiled re-solve, new targets every call (the conic problem of the full run: k = "
        f"{traj.k}, degree {traj.degree}; {cycles} calls). Overhead = the call − the solver "
        "call itself, both timed here (CPU time of this thread, so other jobs do not count); "
        "Clarabel's own `solve_time` is not used: in clarabel 0.11 it exceeds the wall time of "
        "its own call (by 0.2 ms to several ms, growing over repeated solves).",
        "",
        "| engine | median call [ms] | solver call [ms] | overhead [ms] | overhead / solver |",
        "|---|---:|---:|---:|---:|",
    ]
    thread = CLOCKS["thread"]
    for engine in ("direct:clarabel", *FAST):
        comp = CompiledDeformation(traj, tt, conic, engine)
        for t in targets[:5]:
            comp.solve(traj, t)
        inner: list[float] = []
        _time_solver_calls(comp, inner, thread)
        call = np.empty(cycles)
        for i in range(cycles):
            t0 = thread()
            comp.solve(traj, targets[i % len(targets)])
            call[i] = thread() - t0
        own = np.asarray(inner[-cycles:])
        gap = float(np.median(call - own))
        lines.append(
            f"| {engine} | {1e3 * np.median(call):.3f} | {1e3 * np.median(own):.3f} | "
            f"{1e3 * gap:.3f} | {gap / float(np.median(own)):.0%} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=300, help="timed re-solves per row")
    parser.add_argument("--quick", action="store_true", help="smoke run (few repeats)")
    parser.add_argument("--seed", type=int, default=2011, help="seed of the target noise")
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall")
    parser.add_argument("--blas-threads", default="1", help="BLAS threads (read before numpy)")
    parser.add_argument(
        "--summary", action="store_true", help="the headline figures only (under a minute)"
    )
    args = parser.parse_args(argv)
    print(summary(args) if args.summary else run(args))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
