"""Benchmark of one PFP / BTD-PFP planning cycle (prediction of all objects, fields, BTD).

The paper reports 11 ms mean per BTD-PFP cycle (Matlab, section VI); the goal here is a mean
of at most 0.5 ms with 5 obstacles. Prints markdown tables: the cycle time against the number
of obstacles, for ``plan()`` (a list of :class:`ObjectEstimate`) and ``plan_arrays()``
(stacked arrays), and a breakdown of one BTD-PFP cycle into its stages.

Usage::

    python benchmarks/bench_pfp.py                       # 5, 50, 500 obstacles
    python benchmarks/bench_pfp.py --obstacles 5 --repeats 5000
    python benchmarks/bench_pfp.py --clock cpu             # CPU time: ignores other jobs
    python benchmarks/bench_pfp.py --settings paper --limits --obstacles 5 --no-breakdown

``--settings paper|simulation`` uses the simulation's presets (continuous field, C² start;
consecutive cycles advance ``t_now`` by 0.1 s so the C² start is exercised); ``--limits``
adds BTD-PFP with ``CurvatureBound``, ``AccelerationBound`` and ``VelocityBound`` in the loop
(one compiled re-solve per cycle) and prints its compilations and fallbacks.
"""

from __future__ import annotations

import argparse
import gc
import platform
import time
from collections.abc import Callable

import numpy as np

from btd_qp.pfp import BTDPFPPlanner, ObjectEstimate, PFPConfig, PFPPlanner
from btd_qp.pfp.fields import _reach, _repulsion


def scenario(n: int, seed: int) -> tuple[ObjectEstimate, list[ObjectEstimate], np.ndarray]:
    """Robot at the origin heading to a goal 12 m away; ``n`` moving obstacles around it."""
    rng = np.random.default_rng(seed)
    robot = ObjectEstimate(x=[0.0, 0.0, 0.5, 0.0], P=np.diag([1e-3, 1e-3, 1e-3, 1e-3]), radius=0.3)
    obstacles = []
    for _ in range(n):
        L = rng.normal(size=(4, 4)) * 0.05
        obstacles.append(
            ObjectEstimate(
                x=np.concatenate([rng.uniform(-2.0, 14.0, 2) - [0.0, 6.0], rng.normal(0, 0.5, 2)]),
                P=L @ L.T + 1e-4 * np.eye(4),
                radius=float(rng.uniform(0.2, 0.6)),
            )
        )
    return robot, obstacles, np.array([12.0, 0.0])


CLOCKS: dict[str, Callable[[], float]] = {
    "wall": time.perf_counter,
    # CPU time of this thread: excludes the time other processes hold the core
    "cpu": lambda: time.clock_gettime(time.CLOCK_THREAD_CPUTIME_ID),
}
_clock = CLOCKS["wall"]


def measure(fn: Callable[[], object], repeats: int, warmup: int) -> np.ndarray:
    """Times [s] of ``repeats`` calls after ``warmup`` untimed ones (clock of ``--clock``)."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeats)
    clock = _clock
    for i in range(repeats):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out


def row(label: str, times: np.ndarray) -> str:
    ms = times * 1e3
    return (
        f"| {label} | {ms.mean():.3f} | {np.median(ms):.3f} | "
        f"{np.percentile(ms, 99):.3f} | {ms.min():.3f} |"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--obstacles", type=int, nargs="+", default=[5, 50, 500])
    parser.add_argument("--repeats", type=int, default=2000, help="timed cycles per case")
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-gc", action="store_true", help="disable the garbage collector")
    parser.add_argument("--no-breakdown", action="store_true")
    parser.add_argument(
        "--settings",
        choices=("library", "paper", "simulation"),
        default="library",
        help="PFPConfig(): the library defaults (field at the points); or a simulation preset",
    )
    parser.add_argument(
        "--limits", action="store_true", help="also BTD-PFP with curvature/acceleration/velocity"
    )
    parser.add_argument("--solver", default="direct:clarabel", help="compiled solver of --limits")
    parser.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="wall",
        help="wall time (default) or this thread's CPU time (ignores preemption by other jobs)",
    )
    args = parser.parse_args(argv)
    global _clock
    _clock = CLOCKS[args.clock]
    if args.no_gc:
        gc.disable()

    if args.settings == "library":
        cfg = PFPConfig()
    else:
        from btd_qp.sim.loop import simulation_pfp_config

        cfg = simulation_pfp_config(0.3, args.settings)
    planners: dict[str, object] = {"btd-pfp": BTDPFPPlanner(cfg), "pfp": PFPPlanner(cfg)}
    if args.limits:
        from btd_qp.constraints import AccelerationBound, CurvatureBound, VelocityBound

        limits = [CurvatureBound(1.0), AccelerationBound(3.0), VelocityBound(2.5)]
        planners["btd-pfp+limits"] = BTDPFPPlanner(cfg, constraints=limits, method=args.solver)
    print(
        f"PFP planning cycle, T = {cfg.period:g} s, T_h = {cfg.horizon:g} s "
        f"({cfg.num_points} points); {args.repeats} cycles after {args.warmup} warm-up; "
        f"{args.clock} clock; "
        f"numpy {np.__version__}, {platform.python_implementation()} "
        f"{platform.python_version()}, {platform.machine()}\n"
    )
    print("| planner / obstacles / entry | mean [ms] | median [ms] | p99 [ms] | min [ms] |")
    print("|---|---|---|---|---|")
    for n in args.obstacles:
        robot, obstacles, goal = scenario(n, args.seed)
        X = np.array([o.x for o in obstacles]).reshape(n, 4)
        P = np.array([o.P for o in obstacles]).reshape(n, 4, 4)
        radii = np.array([o.radius for o in obstacles])
        repeats = args.repeats if n <= 50 else max(args.repeats // 4, 50)
        clock = iter(np.arange(10**7) * 0.1)  # advancing t_now: the C² start is exercised
        for name, planner in planners.items():
            # the curvature surrogate bounds the whole acceleration by κ·(speed floor)², so it
            # needs a robot at cruise speed and a goal beyond the horizon
            g_case, r_case = goal, robot
            if name == "btd-pfp+limits":
                g_case = np.array([100.0, 0.0])
                r_case = ObjectEstimate(x=[0.0, 0.0, 1.5, 0.0], P=robot.P, radius=robot.radius)
            t_plan = measure(
                lambda p=planner, r=r_case, o=obstacles, g=g_case, c=clock: p.plan(
                    next(c), r, o, g
                ),
                repeats if name != "btd-pfp+limits" else max(repeats // 10, 20),
                args.warmup if name != "btd-pfp+limits" else 5,
            )
            print(row(f"{name} / {n} / plan()", t_plan))
            if name == "btd-pfp+limits":
                print(
                    f"<!-- {name}: compilations {planner.compiled.compilations}, fallbacks "
                    f"{planner.fallbacks} -->"
                )
                continue
            t_arr = measure(
                lambda p=planner, r=robot, x=X, c=P, rad=radii, g=goal: p.plan_arrays(
                    0.0, r, x, c, rad, g
                ),
                repeats,
                args.warmup,
            )
            print(row(f"{name} / {n} / plan_arrays()", t_arr))

    if not args.no_breakdown and args.settings == "library":
        n = args.obstacles[0]
        robot, obstacles, goal = scenario(n, args.seed)
        planner = planners["btd-pfp"]
        pred = planner.predictor
        X = np.array([o.x for o in obstacles]).reshape(n, 4)
        P = np.array([o.P for o in obstacles]).reshape(n, 4, 4)
        radii = np.array([o.radius for o in obstacles])
        obs_pos, obs_cov = pred._positions(X), pred._covariances(P, obstacle=True)
        states, _ = pred._robot_attractive(robot.x, goal)
        rob_cov = pred._covariances(robot.P[None], obstacle=False)[0]
        S = states[:, :2]

        def fields():
            reach = _reach(cfg.robot_radius, rob_cov, radii, obs_cov, cfg.k_sigma, (n, 8))
            return _repulsion(S, obs_pos, reach, cfg.firas)

        targets = S + planner._W @ fields()
        reference = planner._reference(S, robot.velocity)
        stages = {
            "gather estimates (list → arrays)": lambda: planner._gather(
                0.0, robot, obstacles, goal
            ),
            "predict obstacles (positions + covariances)": lambda: (
                pred._positions(X),
                pred._covariances(P, obstacle=True),
            ),
            "predict robot (attractive input + covariance)": lambda: (
                pred._robot_attractive(robot.x, goal),
                pred._covariances(robot.P[None], obstacle=False),
            ),
            "repulsive field with uncertainty radii": fields,
            "reference Bézier (precomputed through_points map)": lambda: planner._reference(
                S, robot.velocity
            ),
            "BTD deformation (operator), reference given": lambda: planner.operator.deform(
                reference, targets
            ),
        }
        print(f"\nBreakdown of one btd-pfp cycle with {n} obstacles (stages timed alone)\n")
        print("| stage | mean [ms] | median [ms] | p99 [ms] | min [ms] |")
        print("|---|---|---|---|---|")
        for label, fn in stages.items():
            print(row(label, measure(fn, args.repeats, args.warmup)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
