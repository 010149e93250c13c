"""``btd-qp demo``: the whole system on built-in defaults.

1. Deforms the paper's Fig. 3 and Fig. 2-style examples in closed form and checks the result.
2. Cross-checks every installed solver against the closed form and times the precomputed
   operator against the closed form and a cvxpy solve.
3. Writes a plot of original and deformed trajectories with the field of vectors.
4. Runs the section-VI simulation (BTD-PFP, five moving obstacles, goals 1 and 2).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from ._argtypes import CommandParser
from ._cli_groups import add_output_arguments
from .examples import Example, fig2_example, fig3_example
from .operator import DeformationOperator
from .solve import cross_check, deform


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the demo's options."""
    add_output_arguments(
        parser,
        "the plot, the animation and the snapshot sheet",
        animation="the simulation's GIF/MP4 animation",
    )
    parser.add_argument(
        "--no-simulation", action="store_true", help="skip the section-VI simulation"
    )


def _median_time(fn, repeats: int = 2000) -> float:
    fn()
    samples = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples[i] = time.perf_counter() - t0
    return float(np.median(samples))


def _check(example: Example) -> str:
    res = deform(example.trajectory, example.target_times, example.targets)
    out, ref = res.trajectory, example.trajectory
    v0 = np.linalg.norm(out.derivative()(ref.t0) - ref.derivative()(ref.t0))
    v1 = np.linalg.norm(out.derivative()(ref.tf) - ref.derivative()(ref.tf))
    return (
        f"  {example.description}\n"
        f"    k = {ref.k} segments, m = {len(example.target_times)} targets, "
        f"cost = {res.cost:.4f} m²·s\n"
        f"    max |S(t_j) − T_j| = {res.residuals['target']:.1e} m, "
        f"max C0 jump = {np.abs(out.joint_jumps(0)).max():.1e} m, "
        f"max C1 jump = {np.abs(out.joint_jumps(1)).max():.1e} m/s, "
        f"end-velocity change = {max(v0, v1):.1e} m/s"
    )


def _plot(examples: list[Example], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plotting import plot_deformation

    results = [deform(ex.trajectory, ex.target_times, ex.targets) for ex in examples]
    # Equal-aspect panels as wide as their data: widths in proportion to each extent's
    # width/height ratio, so that neither panel is padded with empty space.
    ratios = []
    for ex, res in zip(examples, results, strict=True):
        pts = np.concatenate([ex.trajectory.sample(200)[1], res.trajectory.sample(200)[1]])
        span = np.ptp(pts, axis=0) + 1.0
        ratios.append(float(np.clip(span[0] / span[1], 1.2, 2.4)))
    fig, axes = plt.subplots(
        1,
        len(examples),
        figsize=(4.0 * sum(ratios) + 1.0, 4.6),
        gridspec_kw={"width_ratios": ratios},
        layout="constrained",
    )
    for ax, ex, res in zip(np.atleast_1d(axes), examples, results, strict=True):
        plot_deformation(
            ex.trajectory,
            res.trajectory,
            ex.target_times,
            ex.targets,
            ax=ax,
            title=ex.description,
            obstacles=ex.obstacles,
        )
    fig.suptitle("Bézier Trajectory Deformation (closed form, continuity in time)")
    fig.savefig(path, dpi=130)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    """Run the demo; returns the exit code."""
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    fig3, fig2 = fig3_example(), fig2_example()
    print("== 1. BTD in closed form (the paper's D X = b)")
    print(_check(fig3))
    print(_check(fig2))

    print("\n== 2. Every installed solver against the closed form (Fig. 2 example)")
    report = cross_check(fig2.trajectory, fig2.target_times, fig2.targets)
    print(report.table())
    print(f"  all agree within their tolerance: {report.all_agree}")

    print("\n== Timings (median, this machine)")
    traj = fig2.trajectory
    op = DeformationOperator(traj.breakpoints, fig2.target_times)
    v = fig2.vectors
    t_apply = _median_time(lambda: op.apply(v))
    t_deform = _median_time(lambda: op.deform(traj, fig2.targets))
    t_kkt = _median_time(lambda: deform(traj, fig2.target_times, fig2.targets), 200)
    t_cvx = _median_time(
        lambda: deform(traj, fig2.target_times, fig2.targets, method="cvxpy:CLARABEL"), 20
    )
    print(f"  op.apply (precomputed D⁻¹, k = 8):  {1e6 * t_apply:8.2f} µs   (paper: 230 µs)")
    print(f"  op.deform (general case):          {1e6 * t_deform:8.2f} µs")
    print(f"  deform(method='kkt') from scratch: {1e6 * t_kkt:8.2f} µs")
    print(
        f"  deform(method='cvxpy:CLARABEL'):   {1e6 * t_cvx:8.2f} µs "
        f"({t_cvx / t_apply:,.0f}× op.apply)"
    )

    path = out / "btd_examples.png"
    _plot([fig3, fig2], path)
    print(f"\n== 3. Plot of original and deformed trajectories: {path}")

    if args.no_simulation:
        return 0 if report.all_agree else 1
    print("\n== 4. Section VI simulation (BTD-PFP, five moving obstacles, goals 1 and 2)")
    try:
        from .sim import cli as sim_cli
    except ImportError as exc:  # pragma: no cover - the simulation ships with the package
        print(f"  simulation unavailable: {exc}", file=sys.stderr)
        return 1
    sim_parser = CommandParser(prog="btd-qp simulate")
    sim_cli.add_arguments(sim_parser)
    sim_argv = ["--out", str(out)]  # the same folder and file names as `btd-qp simulate`
    if args.no_animation:
        sim_argv.append("--no-animation")
    code = int(sim_cli.run(sim_parser.parse_args(sim_argv)) or 0)
    return code if report.all_agree else 1
