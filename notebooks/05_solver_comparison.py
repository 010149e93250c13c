# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 05 — Solver comparison: which method for which BTD problem
#
# **What this notebook shows.** A small grid of the solver comparison
# (`btd_qp.compare`, the library behind `btd-qp compare`): four problem families —
# the paper's square problem, a problem with freedom where the cost decides, one with
# linear inequalities, one with second-order cones — at three sizes, solved by the
# closed form, the precomputed operator, cvxpy, qpsolvers and the compiled re-solve
# path; time against size and accuracy against time; the effect of the solver
# settings; and a reading of the results.
#
# **Run time:** about 25–30 s on a laptop, under two minutes on CI's 2-core machine
# (the grid is deliberately tiny; `btd-qp compare` runs the full one, up to
# `k = 1024`). Timings are measured on the machine that runs the notebook and vary
# from run to run; the accuracies are deterministic.

# %%
import io
import tempfile
import time
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import HTML, Image, Markdown, display

np.set_printoptions(precision=4, suppress=True, linewidth=110)
# Every file this notebook writes goes into OUT, a temporary folder removed when the kernel
# stops (or when this cell runs again): nothing is left behind.
_OUT = tempfile.TemporaryDirectory(prefix="btd-qp-notebook-")
OUT = Path(_OUT.name)


def show(fig):
    """Display a figure as a PNG (backend-agnostic) and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    display(Image(buf.getvalue()))

from btd_qp.compare import (FAMILIES, comparison_methods, make_problem, markdown_summary,
                            run_comparison, write_report)
from btd_qp.compare.sweep import WARM_MEANING
from btd_qp.solve import TOLERANCES

# %% [markdown]
# ## 1. The problem families
#
# Each problem is a pure function of `(family, k, seed)`. The ground truth is the
# closed form for the equality-only families and CLARABEL at tight settings for the
# others. Bounds are placed between what the reference trajectory needs (so `ε = 0`
# is feasible) and what the unconstrained solution needs (so they bind).

# %%
rows = ["| family | description | unknowns | equalities | inequalities | cones |",
        "|---|---|---:|---:|---:|---:|"]
for name, family in FAMILIES.items():
    program = make_problem(name, 12, seed=0).program()
    n_cones = sum(c.count for c in program.cones)
    rows.append(f"| {name} | {family.description} | {program.n_vars} | {program.A.shape[0]} "
                f"| {program.G.shape[0]} | {n_cones} |")
display(Markdown("Sizes at k = 12:\n\n" + "\n".join(rows)))
print("accuracy tolerance per solver class (relative to max(1, max|ε|)):", TOLERANCES)

# %% [markdown]
# ## 2. The grid
#
# Eight methods, chosen to span the interfaces (skipped if not installed): the closed
# form (`kkt`), the precomputed solution map (`operator`), cvxpy with an interior-point
# and a first-order solver, qpsolvers with an interior-point, a first-order and a
# proximal solver, and the compiled path that sets a solver up once and re-solves
# with new data (`compiled:direct:clarabel`). Every combination is solved cold and
# warm; the timing pass repeats each three times (medians) with one BLAS thread
# (small dense factorisations only get slower with more threads on a busy machine).
# `docs/solver-comparison.md` describes the measurement in full.

# %%
wanted = ["kkt", "operator", "cvxpy:CLARABEL", "cvxpy:OSQP", "qpsolvers:clarabel",
          "qpsolvers:osqp", "qpsolvers:proxqp", "compiled:direct:clarabel"]
installed = set(comparison_methods())
methods = [m for m in wanted if m in installed]
print("methods:", ", ".join(methods))
print("not installed here:", ", ".join(sorted(set(wanted) - installed)) or "none")

t0 = time.perf_counter()
result = run_comparison(families=list(FAMILIES), sizes=[4, 12, 32], methods=methods,
                        settings=["default"], repeats=3, executor="serial", timeout_s=30.0,
                        progress=False)
print(f"{len(result.rows)} measurements in {time.perf_counter() - t0:.1f} s")
for note in result.notes:
    print("note:", note)
paths = write_report(result, OUT / "compare")
print("written:", ", ".join(p.name for p in paths.values()))

# %% [markdown]
# ## 3. Time against size, accuracy against time
#
# Left: median cold time (setup + solve) against the number of segments, one panel
# per family; a missing point means the method cannot take the problem or its answer
# was rejected. Right: every accepted answer's deviation from the ground truth
# against its time (bigger markers: larger `k`; dashed: the tolerances of the solver
# classes).

# %%
display(Image(filename=str(paths["time_vs_k_default"])))

# %%
display(Image(filename=str(paths["accuracy_vs_time_default"])))

# %% [markdown]
# What a real-time loop pays per replanning cycle is the warm re-solve: the same
# layout, new data.

# %%
display(Image(filename=str(paths["time_vs_k_warm_default"])))

# %% [markdown]
# The summary the comparison writes (`summary.md`): the headline table at the largest
# size, then one table per family (cold times per `k`, the warm re-solve, iterations,
# the worst deviation). `‡` marks an accepted answer outside its class's tolerance.

# %%
text = markdown_summary(result)
sections = text.split("\n## ")
keep = [s for s in sections[1:] if not s.startswith("What warm start means")]
display(Markdown("## " + "\n\n## ".join(keep)))

# %% [markdown]
# ## 4. What the settings change
#
# `settings="default"` leaves each solver at its own defaults; `"high"` is btd-qp's
# tight preset (the one `btd_qp.deform` uses). On the linear family the first-order
# and proximal solvers are the ones that need it:

# %%
qp = [m for m in ("qpsolvers:osqp", "qpsolvers:proxqp", "qpsolvers:clarabel") if m in installed]
settings_run = run_comparison(families=["linear"], sizes=[12], methods=qp,
                              settings=["default", "high"], repeats=1, executor="serial",
                              progress=False)
rows = ["| method | settings | outcome | deviation [m/m] | tolerance | cold time [ms] | "
        "iterations |", "|---|---|---|---:|---:|---:|---:|"]
for r in sorted(settings_run.summary(), key=lambda r: (r["method"], r["settings"])):
    if r["start"] != "cold":
        continue
    dev = "—" if r["deviation_rel"] is None else f"{r['deviation_rel']:.1e}"
    total = "—" if not r["total_time_s"] else f"{1e3 * r['total_time_s']:.1f}"
    rows.append(f"| {r['method']} | {r['settings']} | {r['outcome']} | {dev} | "
                f"{r['tolerance_rel']:.0e} | {total} | {r['iterations'] or '—'} |")
display(Markdown("\n".join(rows)))

# %% [markdown]
# ## 5. A reading
#
# The numbers below are computed from this run; the reading after them is what holds
# across runs (accuracies are deterministic, timings are not).

# %%
summary = result.summary()
k_max = max(result.config["sizes"])
accepted = ("ok", "inaccurate")
lines = []
for fam in FAMILIES:
    cold = [r for r in summary if r["family"] == fam and r["k"] == k_max and r["start"] == "cold"
            and r["outcome"] in accepted and r["total_time_s"]]
    warm = [r for r in summary if r["family"] == fam and r["k"] == k_max and r["start"] == "warm"
            and r["outcome"] in accepted and r["solve_time_s"]]
    if not cold:
        continue
    fastest = min(cold, key=lambda r: r["total_time_s"])
    best = min(cold, key=lambda r: r["deviation_rel"])
    re_solve = min(warm, key=lambda r: r["solve_time_s"]) if warm else None
    off = sorted({r["method"] for r in summary if r["family"] == fam and r["start"] == "cold"
                  and r["outcome"] != "not applicable"
                  and (r["outcome"] not in accepted or not r["within_tolerance"])})
    line = (f"- **{fam}** (k = {k_max}): {len(cold)} methods answered; fastest cold "
            f"`{fastest['method']}` ({1e3 * fastest['total_time_s']:.2f} ms); most accurate "
            f"`{best['method']}` ({best['deviation_rel']:.0e})")
    if re_solve:
        line += (f"; fastest re-solve `{re_solve['method']}` "
                 f"({1e3 * re_solve['solve_time_s']:.3f} ms)")
    line += f"; outside tolerance or rejected at some k: {', '.join(off) or 'none'}."
    lines.append(line)
display(Markdown("\n".join(lines)))

# %% [markdown]
# * **The paper's problem (`square`) and problems without inequalities (`freedom`)
#   belong to the closed form.** `kkt` and `operator` are exact to rounding; a QP
#   solver only adds overhead and (first-order ones) error. For a fixed layout the
#   precomputed operator is the fastest re-solve of all: one matrix product, the
#   paper's offline `D⁻¹`.
# * **Inequalities need a QP solver, cones a conic one.** The closed form and the
#   operator are `n/a` on `linear` and `conic`; every QP solver takes `linear`; only
#   CLARABEL (through cvxpy or the compiled path) takes `conic`.
# * **Solver defaults are not BTD's tolerances.** At their own defaults OSQP and
#   ProxQP (through qpsolvers) stop early: their answers miss by orders of magnitude
#   more than the tolerance, or are rejected by btd-qp's feasibility check, on the
#   inequality family and even on the square one (cvxpy passes OSQP tighter
#   defaults, `eps = 1e-5` with polishing, hence its better accuracy). Interior-point
#   CLARABEL lands near the edge of its class's tolerance once inequalities or cones
#   are present. The `high` preset — what `btd_qp.deform` uses unless told otherwise
#   — brings them within tolerance (§4), at the cost of iterations.
# * **Setup dominates at these sizes.** A cold cvxpy solve is mostly building and
#   canonicalising the problem: a warm re-solve of the same cvxpy problem is several
#   times faster. qpsolvers has little setup but rebuilds the solver's matrices on
#   every call. In a real-time loop (BTD-PFP replans every control period with the
#   same layout) build once and re-solve: the `operator` without plugins,
#   `CompiledDeformation` (`compiled:*`) with them.
# * Single runs on a shared machine are noisy; `btd-qp compare` (more sizes, seeds and
#   repeats, a serial timing pass) is the tool for numbers to quote.
