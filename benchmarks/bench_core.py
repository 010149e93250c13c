"""Benchmarks of the core (issue: speed of BTD). Prints a markdown report.

Run: ``python benchmarks/bench_core.py`` (``--quick`` for a smoke run).

Measured, all medians, in one process so ratios share a baseline:
1. k = 8 (the paper's layout): one ``op.apply`` with the precomputed map, one
   ``op.deform``, a closed-form ``deform`` from scratch, and the same problem re-solved by the
   compiled (DPP) cvxpy problem — the ratio is against ``op.apply``; and ``op.apply`` against
   a bare ``G_v @ v`` of the same operator (issue 13: ≤ 1.5×).
2. Batched ``op.apply`` into ``out=`` and into a fresh array: deformations per second, and
   against a bare chunked GEMM with ``(G_v ⊗ I_d)ᵀ`` in the same run (issue 13: ≥ 20 M/s).
3. With numba installed (the ``fast`` extra): the compiled single apply against the numpy
   path and a bare ``G_v @ v`` (interleaved), ``import btd_qp`` time and the first compiled
   call (JIT compile with an empty cache, and a load from numba's cache) in fresh
   interpreters.
4. The closed form at k = 10³, 10⁴, 10⁵: setup (layout + banded factorisation) and solve
   (one right-hand side) per segment, end-to-end ``deform`` per segment, its growth from
   10³, and peak memory (tracemalloc) (issue 13: ≤ 1 µs/segment, ≤ 120 MB at 10⁵).
The load average is printed: on a shared machine, compare ratios, not absolute times.
"""

from __future__ import annotations

import os
import sys

# The matrices here are tiny (k = 8: 16×48): a multi-threaded BLAS only adds synchronisation,
# and on a contended 2-core machine it costs milliseconds per call. One thread is the right
# setting for real-time BTD; pass --blas-threads N to measure another. Must precede numpy.
_threads = "1"
if "--blas-threads" in sys.argv:
    _threads = sys.argv[sys.argv.index("--blas-threads") + 1]
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = _threads

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402

from btd_qp import (  # noqa: E402
    DeformationOperator,
    DeformationProblem,
    KKTSystem,
    PiecewiseBezier,
    deform,
)
from btd_qp.examples import fig3_example  # noqa: E402
from btd_qp.problem import DeformationLayout  # noqa: E402


def median_time(fn: Callable[[], object], repeats: int, inner: int = 1) -> float:
    """Median over ``repeats`` of the mean time of ``inner`` calls [s]."""
    fn()
    samples = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        samples[i] = (time.perf_counter() - t0) / inner
    return float(np.median(samples))


def machine() -> str:
    """One-line description of the machine."""
    import os

    return (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, numpy {np.__version__}"
    )


def bench_small(quick: bool) -> list[tuple[str, float]]:
    ex = fig3_example()
    traj, tt, targets = ex.trajectory, ex.target_times, ex.targets
    op = DeformationOperator(traj.breakpoints, tt)
    v = ex.vectors
    reps = 50 if quick else 400
    rows = [
        ("op.apply (precomputed map)", median_time(lambda: op.apply(v), reps, 50)),
        ("op.apply, check=False", median_time(lambda: op.apply(v, check=False), reps, 50)),
        ("op.deform (general case)", median_time(lambda: op.deform(traj, targets), reps, 20)),
        (
            "deform(method='kkt') from scratch",
            median_time(lambda: deform(traj, tt, targets), max(reps // 10, 5)),
        ),
    ]
    try:
        from btd_qp.compiled import CompiledDeformation
    except ImportError:
        rows.append(("compiled cvxpy re-solve (unavailable)", float("nan")))
    else:
        comp = CompiledDeformation(traj, tt)
        rng = np.random.default_rng(0)
        new_targets = [targets + 0.1 * rng.normal(size=targets.shape) for _ in range(16)]
        it = iter(range(10**9))
        rows.append(
            (
                "compiled cvxpy DPP re-solve (CLARABEL)",
                median_time(
                    lambda: comp.solve(traj, new_targets[next(it) % 16]), 20 if quick else 100
                ),
            )
        )
    rows.append(
        (
            "deform(method='cvxpy:CLARABEL') afresh",
            median_time(
                lambda: deform(traj, tt, targets, method="cvxpy:CLARABEL"), 5 if quick else 30
            ),
        )
    )
    return rows


def bench_single_ratio(quick: bool) -> tuple[float, float, float]:
    """``op.apply(v)``, ``op.apply(v, check=False)`` and a bare ``G_v @ v`` [s], interleaved."""
    ex = fig3_example()
    op = DeformationOperator(ex.trajectory.breakpoints, ex.target_times)
    v = ex.vectors
    g = op.g_v
    reps = 50 if quick else 400
    a, b, c = [], [], []
    for _ in range(5):  # interleaved rounds: the load hits all three alike
        a.append(median_time(lambda: op.apply(v), reps // 5, 50))
        b.append(median_time(lambda: op.apply(v, check=False), reps // 5, 50))
        c.append(median_time(lambda: g @ v, reps // 5, 50))
    return float(np.median(a)), float(np.median(b)), float(np.median(c))


def bench_accelerator(quick: bool) -> dict[str, float] | None:
    """The numba kernel (``fast`` extra) against the numpy path and a bare ``G_v @ v``,
    interleaved in this process; import time and JIT warm-up in fresh interpreters."""
    import subprocess
    import tempfile

    from btd_qp import _accel

    if not _accel.installed():
        return None
    ex = fig3_example()
    v = ex.vectors.copy()
    ops = {}
    for mode in ("numpy", "numba"):
        os.environ[_accel.ENV] = mode
        ops[mode] = DeformationOperator(ex.trajectory.breakpoints, ex.target_times)
        ops[mode].apply(v)  # decides (and compiles) here
    del os.environ[_accel.ENV]
    g = ops["numpy"].g_v
    reps = 50 if quick else 400
    times: dict[str, list[float]] = {"numpy": [], "numba": [], "bare": []}
    for _ in range(5):
        times["numpy"].append(median_time(lambda: ops["numpy"].apply(v), reps // 5, 50))
        times["numba"].append(median_time(lambda: ops["numba"].apply(v), reps // 5, 50))
        times["bare"].append(median_time(lambda: g @ v, reps // 5, 50))
    res = {k: float(np.median(t)) for k, t in times.items()}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": root}

    def wall(code: str, extra: dict[str, str] | None = None) -> float:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, env={**env, **(extra or {})})
        return time.perf_counter() - t0

    n = 3 if quick else 5
    start = float(np.median([wall("pass") for _ in range(n)]))
    res["import"] = float(np.median([wall("import btd_qp") for _ in range(n)])) - start
    first = (
        "import numpy as np; from btd_qp import DeformationOperator as D;"
        "D([0.0, 1.0, 2.0, 3.0], [0.5, 1.5, 2.5]).apply(np.ones((3, 2)))"
    )
    # the first numba-mode call: numba import plus compilation (empty cache) or cache load
    with tempfile.TemporaryDirectory() as cache:
        run = {"BTD_QP_ACCELERATOR": "numba", "NUMBA_CACHE_DIR": cache}
        res["compile"] = wall(first, run) - res["import"] - start
        res["cached"] = float(np.median([wall(first, run) for _ in range(n)]))
        res["cached"] -= res["import"] + start
    return res


def bench_batch(quick: bool) -> dict[str, float]:
    """Deformations per second: apply(out=), apply() and a bare chunked GEMM."""
    ex = fig3_example()
    op = DeformationOperator(ex.trajectory.breakpoints, ex.target_times)
    batch = 20_000 if quick else 200_000
    vs = np.random.default_rng(1).normal(size=(batch, 8, 2))
    out = np.empty((batch, 8, 3, 2))
    kron = np.kron(op.g_v, np.eye(2)).T.copy()
    flat_v, flat_out = vs.reshape(batch, 16), out.reshape(batch, 48)

    def bare() -> None:
        for lo in range(0, batch, 1024):
            np.matmul(flat_v[lo : lo + 1024], kron, out=flat_out[lo : lo + 1024])

    reps = 3 if quick else 7
    rates: dict[str, list[float]] = {"out": [], "fresh": [], "bare": []}
    for _ in range(3):
        rates["out"].append(batch / median_time(lambda: op.apply(vs, out=out), reps))
        rates["fresh"].append(batch / median_time(lambda: op.apply(vs), reps))
        rates["bare"].append(batch / median_time(bare, reps))
    return {"batch": batch, **{k: float(np.median(v)) for k, v in rates.items()}}


def bench_one_size(k: int, rng: np.random.Generator) -> dict[str, float]:
    """Setup, solve and total time of the closed form at ``k`` segments, and peak memory."""
    traj = PiecewiseBezier.line([0.0, 0.0], [float(k), 0.0], 0.0, float(k), k=k)
    tt = np.r_[0.0, np.arange(1, k - 1) + 0.5, float(k)]
    targets = traj(tt) + rng.normal(size=(k, 2))
    reps = 3 if k >= 10**5 else 7

    def setup() -> KKTSystem:
        return KKTSystem(DeformationLayout(traj.breakpoints, tt))

    t_setup = median_time(setup, reps)
    system = setup()
    problem = DeformationProblem(traj, tt, targets, layout=system.layout)
    t_solve = median_time(lambda: system.solve(problem), reps)
    t_total = median_time(lambda: deform(traj, tt, targets), reps)
    tracemalloc.start()
    deform(traj, tt, targets)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {"k": k, "setup": t_setup, "solve": t_solve, "total": t_total, "peak_mb": peak / 2**20}


def bench_large(sizes: list[int]) -> list[dict[str, float]]:
    """:func:`bench_one_size` for every size."""
    rng = np.random.default_rng(2)
    return [bench_one_size(k, rng) for k in sizes]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, smaller sizes")
    parser.add_argument("--blas-threads", default="1", help="BLAS threads (default 1)")
    args = parser.parse_args()
    print(f"Machine: {machine()}; BLAS threads: {os.environ['OPENBLAS_NUM_THREADS']}")
    print(f"Load average at start (1, 5, 15 min): {os.getloadavg()}\n")
    small = bench_small(args.quick)
    base = small[0][1]
    print("### k = 8, one deformation (median)\n")
    print("| method | median [µs] | × op.apply |\n|---|---:|---:|")
    for name, t in small:
        print(f"| {name} | {1e6 * t:,.2f} | {t / base:,.1f} |")
    apply_t, nocheck_t, bare_t = bench_single_ratio(args.quick)
    print(
        f"\n### Single op.apply against a bare matmul (same run; default accelerator mode, "
        f"{os.environ.get('BTD_QP_ACCELERATOR', 'auto')})\n\n"
        f"op.apply {1e6 * apply_t:.2f} µs, check=False {1e6 * nocheck_t:.2f} µs, bare "
        f"G_v @ v {1e6 * bare_t:.2f} µs: **{apply_t / bare_t:.2f}×** "
        f"({nocheck_t / bare_t:.2f}× without checks)\n"
    )
    acc = bench_accelerator(args.quick)
    if acc is None:
        print("### Compiled single apply (numba)\n\nnumba not installed (btd-qp[fast]).\n")
    else:
        print(
            "### Compiled single apply (numba, the fast extra; same run, interleaved)\n\n"
            f"op.apply numpy path {1e6 * acc['numpy']:.2f} µs, numba kernel "
            f"{1e6 * acc['numba']:.2f} µs, bare G_v @ v {1e6 * acc['bare']:.2f} µs: "
            f"**{acc['numba'] / acc['bare']:.2f}×** with numba, "
            f"{acc['numpy'] / acc['bare']:.2f}× without. `import btd_qp` "
            f"{1e3 * acc['import']:.0f} ms (numba not imported); first compiled call "
            f"{acc['compile']:.2f} s with an empty cache, {acc['cached']:.2f} s from numba's "
            "cache (numba's import included; auto mode pays it only after "
            "btd_qp._accel.HOT_CALLS calls of one operator)\n"
        )
    br = bench_batch(args.quick)
    print(
        f"### Batched op.apply\n\n{br['batch']:,} deformations in one call: "
        f"**{br['out'] / 1e6:,.1f} M/s** with out=, {br['fresh'] / 1e6:,.1f} M/s into a fresh "
        f"array; bare chunked GEMM {br['bare'] / 1e6:,.1f} M/s "
        f"(apply(out=) / bare = {br['out'] / br['bare']:.2f})\n"
    )
    sizes = [1000, 10_000] if args.quick else [1000, 10_000, 100_000]
    print("### Closed form at large k (banded LU)\n")
    print(
        "| k | setup [ms] | solve [ms] | deform() total [ms] | total per segment [µs] "
        "| solve per segment [µs] | peak memory [MB] |\n|---:|---:|---:|---:|---:|---:|---:|"
    )
    large = bench_large(sizes)
    for r in large:
        print(
            f"| {r['k']:,} | {1e3 * r['setup']:,.1f} | {1e3 * r['solve']:,.2f} | "
            f"{1e3 * r['total']:,.1f} | {1e6 * r['total'] / r['k']:.2f} | "
            f"{1e6 * r['solve'] / r['k']:.3f} | {r['peak_mb']:,.1f} |"
        )
    first, last = large[0], large[-1]
    growth = (last["total"] / last["k"]) / (first["total"] / first["k"])
    print(
        f"\nPer-segment time at k = {last['k']:,} over k = {first['k']:,}: {growth:.2f} "
        "(1 = linear growth)."
    )
    print(f"Load average at end (1, 5, 15 min): {os.getloadavg()}")


if __name__ == "__main__":
    main()
