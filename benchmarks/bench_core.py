"""Benchmarks of the core (issue 13: speed of BTD). Prints a markdown report.

Run: ``python benchmarks/bench_core.py`` (the full report), ``--goals`` for issue 13's three
figures alone in well under 90 s, ``--quick`` for a smoke run, ``--compare-to REV`` for
``deform(kkt)`` at k = 10⁵ against an earlier git revision (fresh interpreters alternated,
wall and CPU time: the A/B that survives a loaded machine).

Measured, all medians, in one process so that ratios share a baseline:

1. k = 8 (the paper's layout): one ``op.apply`` with the precomputed map, one
   ``op.deform``, a closed-form ``deform`` from scratch, and the same problem re-solved by the
   compiled (DPP) cvxpy problem — the ratio is against ``op.apply``.
2. Single ``op.apply`` against a bare ``G_v @ v`` of the same operator (issue 13: ≤ 1.5×):
   blocks of calls of each, interleaved round by round, the median of the per-round ratios
   (the load hits all alike); ``G_v.dot(v)`` is shown too.
3. Batched ``op.apply`` into ``out=`` and into a fresh array: deformations per second, and a
   bare chunked GEMM with ``(G_v ⊗ I_d)ᵀ`` in the same run (issue 13: ≥ 20 M/s), with one
   BLAS thread and two (each in a fresh interpreter), for 20,000 deformations (inputs and
   outputs, 10 MB, stay in the caches) and 200,000 (100 MB: memory traffic).
4. The closed form at k = 10³, 10⁴, 10⁵: setup (layout + banded factorisation) and solve
   (one right-hand side) per segment, end-to-end ``deform`` per segment, its growth from
   10³, and peak memory (tracemalloc) (issue 13: ≤ 1 µs/segment, ≤ 120 MB at 10⁵), with
   LAPACK/numpy and, when numba is installed, with the compiled kernels
   (``BTD_QP_ACCELERATOR=numba``).
5. ``import btd_qp`` time, and the compiled kernels' one-off load (numba's import plus
   compiling into an empty cache, or loading numba's on-disk cache) in fresh interpreters.

The load average is printed: on a shared machine, compare ratios, not absolute times.
"""

from __future__ import annotations

import os
import sys

# The matrices here are tiny (k = 8: 24×8): a multi-threaded BLAS only adds synchronisation,
# and on a contended 2-core machine it costs milliseconds per call. One thread is the right
# setting for real-time BTD; pass --blas-threads N to measure another. Must precede numpy.
_threads = "1"
if "--blas-threads" in sys.argv:
    _threads = sys.argv[sys.argv.index("--blas-threads") + 1]
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = _threads

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402

from btd_qp import (  # noqa: E402
    DeformationOperator,
    DeformationProblem,
    KKTSystem,
    PiecewiseBezier,
    _accel,
    deform,
)
from btd_qp.examples import fig3_example  # noqa: E402
from btd_qp.problem import DeformationLayout  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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


def interleaved(
    fns: dict[str, Callable[[], object]], rounds: int, inner: int
) -> dict[str, tuple[float, float]]:
    """Per function: the median time of one call [s] and the median over rounds of its ratio
    to the first function's time in the same round (blocks of ``inner`` calls each)."""
    for fn in fns.values():
        fn()
    times = {name: np.empty(rounds) for name in fns}
    for r in range(rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(inner):
                fn()
            times[name][r] = (time.perf_counter() - t0) / inner
    base = times[next(iter(fns))]
    return {name: (float(np.median(t)), float(np.median(t / base))) for name, t in times.items()}


def machine() -> str:
    """One-line description of the machine."""
    return (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, numpy {np.__version__}"
    )


def load() -> str:
    """The load averages (1, 5, 15 min)."""
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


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


def bench_single(quick: bool) -> dict[str, tuple[float, float]]:
    """``op.apply(v)`` (checked and not) against a bare ``G_v @ v``, interleaved."""
    ex = fig3_example()
    op = DeformationOperator(ex.trajectory.breakpoints, ex.target_times)
    v = ex.vectors.copy()
    g = op.g_v
    return interleaved(
        {
            "bare G_v @ v": lambda: g @ v,
            "op.apply(v)": lambda: op.apply(v),
            "op.apply(v, check=False)": lambda: op.apply(v, check=False),
            "bare G_v.dot(v)": lambda: g.dot(v),
        },
        rounds=60 if quick else 400,
        inner=200,
    )


# bytes a deformation of the paper's layout moves at least: 8 × 2 inputs, 24 × 2 outputs
_BYTES = 8 * (8 * 2 + 24 * 2)


def bench_batch(batch: int, quick: bool) -> dict[str, float]:
    """Deformations per second: apply(out=), apply(), a bare chunked GEMM, and the memory
    traffic alone (the inputs read and the outputs written, chunk by chunk: the bound of any
    implementation once the batch leaves the caches)."""
    ex = fig3_example()
    op = DeformationOperator(ex.trajectory.breakpoints, ex.target_times)
    vs = np.random.default_rng(1).normal(size=(batch, 8, 2))
    out = np.empty((batch, 8, 3, 2))
    kron = np.kron(op.g_v, np.eye(2)).T.copy()
    flat_v, flat_out = vs.reshape(batch, 16), out.reshape(batch, 48)

    def bare() -> None:
        for lo in range(0, batch, 1024):
            np.matmul(flat_v[lo : lo + 1024], kron, out=flat_out[lo : lo + 1024])

    def stream() -> None:  # the memory traffic alone: read every input, write every output
        for lo in range(0, batch, 1024):
            flat_v[lo : lo + 1024].sum()
            flat_out[lo : lo + 1024].fill(0.0)

    reps = 3 if quick else 5
    rates: dict[str, list[float]] = {"out": [], "fresh": [], "bare": [], "stream": []}
    for _ in range(3):  # interleaved rounds
        rates["out"].append(batch / median_time(lambda: op.apply(vs, out=out), reps))
        rates["fresh"].append(batch / median_time(lambda: op.apply(vs), reps))
        rates["bare"].append(batch / median_time(bare, reps))
        rates["stream"].append(batch / median_time(stream, reps))
    return {"batch": batch, **{k: float(np.median(v)) for k, v in rates.items()}}


def bench_batch_threads(threads: int, batch: int, quick: bool) -> dict[str, float]:
    """:func:`bench_batch` in a fresh interpreter with ``threads`` BLAS threads."""
    args = [sys.executable, __file__, "--batch-json", str(batch), "--blas-threads", str(threads)]
    proc = subprocess.run(
        args + (["--quick"] if quick else []),
        check=True,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": ROOT},
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_one_size(k: int, rng: np.random.Generator, reps: int) -> dict[str, float]:
    """Setup, solve and total time of the closed form at ``k`` segments, and peak memory."""
    traj = PiecewiseBezier.line([0.0, 0.0], [float(k), 0.0], 0.0, float(k), k=k)
    tt = np.r_[0.0, np.arange(1, k - 1) + 0.5, float(k)]
    targets = traj(tt) + rng.normal(size=(k, 2))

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


def bench_large(sizes: list[int], mode: str, reps: int) -> list[dict[str, float]]:
    """:func:`bench_one_size` for every size with ``BTD_QP_ACCELERATOR=mode``."""
    rng = np.random.default_rng(2)
    old = os.environ.get(_accel.ENV)
    os.environ[_accel.ENV] = mode
    try:
        return [bench_one_size(k, rng, reps if k < 10**5 else max(reps // 2, 3)) for k in sizes]
    finally:
        if old is None:
            del os.environ[_accel.ENV]
        else:
            os.environ[_accel.ENV] = old


def bench_deform_modes(
    sizes: list[int], modes: list[str], rounds: int
) -> dict[str, list[dict[str, float]]]:
    """End-to-end ``deform`` per size, the accelerator modes interleaved round by round (the
    load hits them alike): per mode and size the median time, the median CPU time of the
    calling thread (what the load does not add to), the median over rounds of the ratio to
    the first mode, and the peak memory (tracemalloc)."""
    rng = np.random.default_rng(2)
    old = os.environ.get(_accel.ENV)
    out: dict[str, list[dict[str, float]]] = {mode: [] for mode in modes}
    try:
        for k in sizes:
            traj = PiecewiseBezier.line([0.0, 0.0], [float(k), 0.0], 0.0, float(k), k=k)
            tt = np.r_[0.0, np.arange(1, k - 1) + 0.5, float(k)]
            targets = traj(tt) + rng.normal(size=(k, 2))
            times = {mode: np.empty(rounds) for mode in modes}
            cpu = {mode: np.empty(rounds) for mode in modes}  # this thread's CPU time
            peaks = {}
            for mode in modes:
                os.environ[_accel.ENV] = mode
                tracemalloc.start()
                deform(traj, tt, targets)  # also the warm-up (and the kernels' load)
                peaks[mode] = tracemalloc.get_traced_memory()[1] / 2**20
                tracemalloc.stop()
            for r in range(rounds if k < 10**5 else max(rounds // 2, 3)):
                for mode in modes:
                    os.environ[_accel.ENV] = mode
                    t0, c0 = time.perf_counter(), time.thread_time()
                    deform(traj, tt, targets)
                    times[mode][r] = time.perf_counter() - t0
                    cpu[mode][r] = time.thread_time() - c0
            n = r + 1
            base = times[modes[0]][:n]
            for mode in modes:
                t = times[mode][:n]
                out[mode].append(
                    {
                        "k": k,
                        "total": float(np.median(t)),
                        "cpu": float(np.median(cpu[mode][:n])),
                        "ratio": float(np.median(t / base)),
                        "peak_mb": peaks[mode],
                    }
                )
    finally:
        if old is None:
            os.environ.pop(_accel.ENV, None)
        else:
            os.environ[_accel.ENV] = old
    return out


def bench_loading(quick: bool) -> dict[str, float]:
    """``import btd_qp`` and the one-off load of the compiled kernels [s], fresh interpreters
    (the interpreter's own start subtracted)."""
    env = {**os.environ, "PYTHONPATH": ROOT}

    def wall(code: str, extra: dict[str, str] | None = None) -> float:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, env={**env, **(extra or {})})
        return time.perf_counter() - t0

    n = 3 if quick else 5
    start = float(np.median([wall("pass") for _ in range(n)]))
    res = {"import": float(np.median([wall("import btd_qp") for _ in range(n)])) - start}
    if not _accel.installed():
        return res
    first = "import btd_qp._accel as a; assert a.band_kernels(10**9, 'numba') is not None"
    base = res["import"] + start
    with tempfile.TemporaryDirectory() as cache:
        run = {"NUMBA_CACHE_DIR": cache}
        res["compile"] = wall(first, run) - base
        res["cached"] = float(np.median([wall(first, run) for _ in range(n)])) - base
    return res


def closed_form_table(rows: list[dict[str, float]]) -> str:
    lines = [
        "| k | setup [ms] | solve [ms] | deform() total [ms] | total per segment [µs] "
        "| solve per segment [µs] | peak memory [MB] |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['k']:,} | {1e3 * r['setup']:,.1f} | {1e3 * r['solve']:,.2f} | "
            f"{1e3 * r['total']:,.1f} | {1e6 * r['total'] / r['k']:.2f} | "
            f"{1e6 * r['solve'] / r['k']:.3f} | {r['peak_mb']:,.1f} |"
        )
    return "\n".join(lines)


def growth(rows: list[dict[str, float]]) -> float:
    """Per-segment time at the largest size over the smallest's (1 = linear growth)."""
    first, last = rows[0], rows[-1]
    return (last["total"] / last["k"]) / (first["total"] / first["k"])


def report_goals(quick: bool) -> None:
    """Issue 13's three figures of the core, and the compiled kernels' one-off costs."""
    print(f"Machine: {machine()}; load average at start: {load()}\n")
    sizes = [1000, 10_000] if quick else [1000, 10_000, 100_000]
    modes = ["numpy", "numba"] if _accel.installed() else ["numpy"]
    print("Goal 1 — deform(method='kkt') end to end (≤ 1 µs/segment at k = 1e5, peak ≤ 120 MB):")
    for mode, rows in bench_deform_modes(sizes, modes, 5 if quick else 9).items():
        per = ", ".join(f"k={r['k']:,}: {1e6 * r['total'] / r['k']:.2f}" for r in rows)
        cpu = ", ".join(f"{1e6 * r['cpu'] / r['k']:.2f}" for r in rows)
        print(
            f"  BTD_QP_ACCELERATOR={mode}: µs/segment {per} (CPU: {cpu}); "
            f"growth {growth(rows):.2f} "
            f"(1 = linear); peak {rows[-1]['peak_mb']:.0f} MB at k = {rows[-1]['k']:,}; "
            f"× numpy at k = {rows[-1]['k']:,}: {rows[-1]['ratio']:.2f} (interleaved)"
        )
    single = bench_single(quick)
    bare, ratio = single["bare G_v @ v"][0], single["op.apply(v)"][1]
    print(
        "Goal 2 — single op.apply ≤ 1.5× a bare G_v @ v (k = 8, same run, interleaved): "
        f"**{ratio:.2f}×** (op.apply {1e6 * single['op.apply(v)'][0]:.2f} µs, bare "
        f"{1e6 * bare:.2f} µs; check=False {single['op.apply(v, check=False)'][1]:.2f}×; "
        f"G_v.dot(v) {single['bare G_v.dot(v)'][1]:.2f}×)"
    )
    for batch in [20_000] if quick else [20_000, 200_000]:
        for threads in (1, 2):
            print(f"Goal 3 — batched op.apply ≥ 20 M/s, {batch_text(threads, batch, quick)}")
    print(f"Loading — {loading_text(bench_loading(True))}")
    print(f"Load average at end: {load()}")


def batch_text(threads: int, batch: int, quick: bool) -> str:
    """One line on :func:`bench_batch` with ``threads`` BLAS threads."""
    br = bench_batch_threads(threads, batch, quick)
    return (
        f"BLAS threads {threads}: **{br['out'] / 1e6:,.1f} M/s** with out=, "
        f"{br['fresh'] / 1e6:,.1f} M/s into a fresh array; bare chunked GEMM "
        f"{br['bare'] / 1e6:,.1f} M/s (apply(out=) / bare = {br['out'] / br['bare']:.2f}); "
        f"memory traffic alone (read the inputs, write the outputs, {_BYTES} B per "
        f"deformation) {br['stream'] / 1e6:,.1f} M/s (apply(out=) / that = "
        f"{br['out'] / br['stream']:.2f}); {br['batch']:,} deformations in one call"
    )


def loading_text(lo: dict[str, float]) -> str:
    """One line on :func:`bench_loading`."""
    text = f"`import btd_qp` {1e3 * lo['import']:.0f} ms (numba not imported)"
    if "compile" in lo:
        text += (
            f"; the compiled kernels' first load {lo['compile']:.1f} s compiling into an "
            f"empty numba cache, {lo['cached']:.2f} s from the cache (numba's import included)"
        )
    return text


def report_full(quick: bool) -> None:
    print(f"Machine: {machine()}; BLAS threads: {os.environ['OPENBLAS_NUM_THREADS']}")
    print(f"Load average at start (1, 5, 15 min): {load()}\n")
    small = bench_small(quick)
    base = small[0][1]
    print("### k = 8, one deformation (median)\n")
    print("| method | median [µs] | × op.apply |\n|---|---:|---:|")
    for name, t in small:
        print(f"| {name} | {1e6 * t:,.2f} | {t / base:,.1f} |")
    print("\n### Single op.apply against a bare matmul (same run, interleaved)\n")
    print("| call | median [µs] | × bare G_v @ v (median of rounds) |\n|---|---:|---:|")
    for name, (t, ratio) in bench_single(quick).items():
        print(f"| {name} | {1e6 * t:.2f} | {ratio:.2f} |")
    print("\n### Batched op.apply\n")
    for batch in [20_000] if quick else [20_000, 200_000]:
        for threads in (1, 2):
            print(batch_text(threads, batch, quick) + "\n")
    sizes = [1000, 10_000] if quick else [1000, 10_000, 100_000]
    for mode in ["numpy", "numba"] if _accel.installed() else ["numpy"]:
        print(f"### Closed form at large k, BTD_QP_ACCELERATOR={mode}\n")
        rows = bench_large(sizes, mode, 3 if quick else 7)
        print(closed_form_table(rows))
        print(
            f"\nPer-segment time at k = {rows[-1]['k']:,} over k = {rows[0]['k']:,}: "
            f"{growth(rows):.2f} (1 = linear growth).\n"
        )
    print(f"### Loading\n\n{loading_text(bench_loading(quick))}")
    print(f"\nLoad average at end (1, 5, 15 min): {load()}")


def deform_json(k: int, calls: int) -> dict[str, float]:
    """``deform(kkt)`` at ``k`` segments in this interpreter: the median wall time and the
    least CPU time of this thread over ``calls`` calls, per segment [s]."""
    traj = PiecewiseBezier.line([0.0, 0.0], [float(k), 0.0], 0.0, float(k), k=k)
    tt = np.r_[0.0, np.arange(1, k - 1) + 0.5, float(k)]
    targets = traj(tt) + np.random.default_rng(2).normal(size=(k, 2))
    deform(traj, tt, targets)
    wall, cpu = [], []
    for _ in range(calls):
        t0, c0 = time.perf_counter(), time.thread_time()
        deform(traj, tt, targets)
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - t0)
    return {"wall": float(np.median(wall)) / k, "cpu": float(np.min(cpu)) / k}


def compare_to(rev: str, k: int, rounds: int) -> None:
    """``deform(kkt)`` of this tree against revision ``rev`` (``git archive`` into a
    temporary folder): fresh interpreters alternated round by round, each mode of
    ``BTD_QP_ACCELERATOR``; per segment the median over rounds of the wall time, of the CPU
    time, and of the ratio this / ``rev``."""
    print(f"Machine: {machine()}; load average at start: {load()}")
    with tempfile.TemporaryDirectory() as old:
        archive = subprocess.run(
            ["git", "-C", ROOT, "archive", rev], check=True, capture_output=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", old], input=archive, check=True)
        trees = {rev: old, "this tree": ROOT}
        modes = ["numpy", "numba"] if _accel.installed() else ["numpy"]
        got: dict[tuple[str, str], list[dict[str, float]]] = {}
        code = (
            "import sys; sys.path.insert(0, sys.argv[1]); import bench_core, json; "
            f"print(json.dumps(bench_core.deform_json({k}, 5)))"
        )
        for _ in range(rounds):
            for mode in modes:
                for name, tree in trees.items():
                    env = {**os.environ, "PYTHONPATH": tree, _accel.ENV: mode}
                    proc = subprocess.run(  # in the tree: its btd_qp first on the path
                        [sys.executable, "-c", code, os.path.join(ROOT, "benchmarks")],
                        check=True, capture_output=True, text=True, env=env, cwd=tree,
                    )  # fmt: skip
                    got.setdefault((name, mode), []).append(json.loads(proc.stdout))
    for mode in modes:
        base, new = got[(rev, mode)], got[("this tree", mode)]
        parts = []
        for key in ("wall", "cpu"):
            b = np.array([r[key] for r in base])
            n = np.array([r[key] for r in new])
            parts.append(
                f"{key} {1e6 * np.median(b):.2f} → {1e6 * np.median(n):.2f} µs/segment "
                f"({np.median(n / b):.2f}×)"
            )
        print(f"k = {k:,}, BTD_QP_ACCELERATOR={mode}, {rev} → this tree: " + "; ".join(parts))
    print(f"Load average at end: {load()}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, smaller sizes")
    parser.add_argument("--goals", action="store_true", help="issue 13's figures only")
    parser.add_argument("--blas-threads", default="1", help="BLAS threads (default 1)")
    parser.add_argument("--batch-json", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument(
        "--compare-to",
        metavar="REV",
        help="deform(kkt) at k = 1e5 against git revision REV, fresh interpreters alternated",
    )
    args = parser.parse_args()
    if args.compare_to:
        compare_to(args.compare_to, 10_000 if args.quick else 100_000, 3 if args.quick else 5)
    elif args.batch_json:
        print(json.dumps(bench_batch(args.batch_json, args.quick)))
    elif args.goals:
        report_goals(args.quick)
    else:
        report_full(args.quick)


if __name__ == "__main__":
    main()
