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
# # 02 — The closed form versus QP solvers
#
# **What this notebook shows.** One BTD problem solved by the closed form (the
# paper's `D X = b`) and by every installed cvxpy and qpsolvers backend, with each
# solver's deviation from the closed form and its time; the precomputed solution
# map (`DeformationOperator`, the paper's offline `D⁻¹`) against the paper's
# 0.23 ms; and what the time unit does to the conditioning of `D` — and why
# btd-qp's results do not depend on it.
#
# **Run time:** about 10 s on a laptop (most of it cvxpy's problem construction),
# well under a minute on CI's 2-core machine. Timings printed here are from the
# machine that runs the notebook, and vary from run to run.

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

import btd_qp
from btd_qp import DeformationOperator, DeformationProblem, PiecewiseBezier, cross_check
from btd_qp import deform, kkt_blocks
from btd_qp.examples import fig3_example

methods = btd_qp.available_methods()
print(f"{len(methods)} methods installed:", ", ".join(methods))

# %% [markdown]
# ## 1. A problem with freedom
#
# On the paper's own layout (quadratic segments, one target each) the constraint
# matrix is square (notebook 01, §5): every solver just solves a linear system. To
# give the QP solvers real work, use the Fig. 3 example elevated to degree 3: the
# same curve and targets, but `k` more control points per coordinate than
# conditions, so the cost (eq. 11) decides.
#
# `cross_check` solves the problem with every method (tight `settings="high"`
# tolerances) and compares each displacement `ε` with the closed form; the
# deviation is the largest difference relative to `max(1, max|ε|)`.

# %%
ex = fig3_example()
traj = ex.trajectory.elevate(3)
tt, targets = ex.target_times, ex.targets
t0 = time.perf_counter()
report = cross_check(traj, tt, targets)
print(f"cross-check of {len(report.rows)} methods took {time.perf_counter() - t0:.2f} s; "
      f"reference: {report.reference}; all agree: {report.all_agree}")
display(Markdown(report.table()))

# %%
rows = [r for r in report.rows if r.error is None]
names = [r.method for r in rows]
floor = 1e-17      # a deviation of exactly 0 (the reference itself) is drawn at this floor
dev = np.array([max(r.deviation, floor) for r in rows])
tol = np.array([r.tolerance for r in rows])
setup_ms = np.array([1e3 * r.setup_time for r in rows])
solve_ms = np.array([1e3 * r.solve_time for r in rows])
y = np.arange(len(rows))

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 6), sharey=True)
ax0.barh(y, dev, color=["C2" if r.agrees else "C3" for r in rows])
ax0.plot(tol, y, "k|", ms=14, mew=2, label="tolerance of the solver's class")
ax0.set_xscale("log")
ax0.set_xlim(floor / 2, 1e-2)
ax0.set_yticks(y, names, fontsize=8)
ax0.invert_yaxis()
ax0.set(xlabel="deviation from the closed form / max(1, max|ε|) [–] (log)",
        title="Agreement with the closed form")
ax0.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.09))
ax0.grid(axis="x", alpha=0.3)

ax1.barh(y, setup_ms, color="C0", label="setup (build the solver's problem)")
ax1.barh(y, solve_ms, left=setup_ms, color="C1", label="solve")
ax1.set_xscale("log")
ax1.set(xlabel="time per deformation [ms] (log)", title="Time, one run each")
ax1.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2)
ax1.grid(axis="x", alpha=0.3)
show(fig)


# %% [markdown]
# All methods land within their class's tolerance (interior-point and active-set
# solvers to ~1e-10 or better, first-order ones — OSQP, SCS — looser). The closed
# form is a single factorisation; cvxpy pays for building the problem every call
# (its setup column), qpsolvers much less. The timings are of one run and include
# Python overhead; for repeated solves of one layout the next section is what matters.
#
# ## 2. The precomputed operator (the paper's offline `D⁻¹`)
#
# `D` depends only on the degree, the durations, the target instants and the
# options — not on the control points or the targets. So `ε` is a fixed linear map
# of the field of vectors: `DeformationOperator` computes that map once, and a
# deformation is then one small matrix product; many fields batch into one product.
# The paper reports 0.23 ms per deformation (Pentium IV 2.4 GHz, Matlab, `D⁻¹` offline).

# %%
def median_time(fn, repeats):
    fn()
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t)
    return float(np.median(samples))


ref = ex.trajectory                                   # the paper's quadratic layout
vectors = ex.vectors
t_build = time.perf_counter()
op = DeformationOperator(ref.breakpoints, tt)
t_build = time.perf_counter() - t_build
eps_op = op.apply(vectors)
eps_kkt = deform(ref, tt, targets).displacements
print(op)
print(f"operator vs closed form: max |Δε| = {np.abs(eps_op - eps_kkt).max():.1e} m")

batch = np.random.default_rng(1).normal(size=(10_000, tt.size, 2))
timings = {
    "build the operator (once)": t_build,
    "deform(method='kkt')": median_time(lambda: deform(ref, tt, targets), 200),
    "deform(method='qpsolvers:osqp')":
        median_time(lambda: deform(ref, tt, targets, method="qpsolvers:osqp"), 20),
    "op.apply(vectors)": median_time(lambda: op.apply(vectors), 2000),
    "op.apply(vectors, check=False)": median_time(lambda: op.apply(vectors, check=False), 2000),
    "op.apply(batch of 10 000) / 10 000": median_time(lambda: op.apply(batch), 5) / 10_000,
}
lines = ["| what | time per deformation |", "|---|---:|"]
lines += [f"| {name} | {1e6 * t:,.2f} µs |" for name, t in timings.items()]
lines.append("| the paper (Matlab, Pentium IV, D⁻¹ offline) | 230 µs |")
display(Markdown("\n".join(lines)))

# %% [markdown]
# ## 3. The time unit and the conditioning of `D`
#
# The blocks of `D` carry units: the cost block `2M` scales with the durations `h`
# (seconds), the C1 rows with `n/h` (1/s), the target and C0 rows not at all. Express
# the same problem with every time multiplied by `10^p` (`p = −2 … 3`: from
# centiseconds to kiloseconds) and the raw `D` of `kkt_blocks` — the paper's matrix —
# becomes badly conditioned at both ends.
#
# btd-qp solves a scaled system instead: the cost is multiplied by `c = 1/mean(h)`
# and each constraint row by `1/max|A_i|` (`layout.cost_scale`, `layout.row_scale`).
# The scaled matrix is the same for every time unit, so the displacements `ε`
# (metres) are too. The QP backends receive the same scaled problem
# (`btd_qp.qp.build_program`).

# %%
import qpsolvers
import scipy.sparse as sp


def rescaled(trajectory, factor):
    """The same trajectory with every time multiplied by ``factor``."""
    return PiecewiseBezier(trajectory.control_points, trajectory.breakpoints * factor)


def raw_qp(blocks, solver):
    """The unscaled problem min εᵀMε s.t. Aε = rhs, per coordinate, solver defaults."""
    n_eps = blocks["D11"].shape[0]
    P = sp.csc_matrix(blocks["D11"])
    A = sp.csc_matrix(blocks["D"][n_eps:, :n_eps])
    rhs = blocks["b"][n_eps:]
    cols = [qpsolvers.solve_qp(P, np.zeros(n_eps), A=A, b=rhs[:, c], solver=solver)
            for c in range(rhs.shape[1])]
    return np.column_stack(cols) if all(c is not None for c in cols) else np.full_like(rhs, np.nan)


powers = np.arange(-2, 4)
qp_solvers = [s for s in ("osqp", "scs", "proxqp") if s in qpsolvers.available_solvers]
base = deform(traj, tt, targets).displacements           # the degree 3 problem, in seconds
base_flat = base.reshape(-1, 2)
cond_raw, cond_scaled, dev_lib, dev_lu = [], [], [], []
dev_qp = {s: {"raw": [], "scaled": []} for s in qp_solvers}
for p in powers:
    f = 10.0 ** p
    tr = rescaled(traj, f)
    prob = DeformationProblem(tr, tt * f, targets)
    blocks = kkt_blocks(prob)
    D, b = blocks["D"], blocks["b"]
    lay = prob.layout
    N = lay.n_control
    RA = lay.row_scale[:, None] * lay.A.toarray()
    D_scaled = np.block([[2 * lay.cost_scale * lay.cost_matrix.toarray(), RA.T],
                         [RA, np.zeros((RA.shape[0],) * 2)]])
    cond_raw.append(np.linalg.cond(D))
    cond_scaled.append(np.linalg.cond(D_scaled))
    dev_lib.append(np.abs(deform(tr, tt * f, targets).displacements - base).max())
    dev_lu.append(np.abs(np.linalg.solve(D, b)[:N] - base_flat).max())
    for s in qp_solvers:
        dev_qp[s]["raw"].append(np.abs(raw_qp(blocks, s) - base_flat).max())
        scaled = deform(tr, tt * f, targets, method=f"qpsolvers:{s}", settings="default")
        dev_qp[s]["scaled"].append(np.abs(scaled.displacements - base).max())

head = "| time unit | cond(D) raw | cond(D) scaled | kkt (scaled) | LU of raw D |"
head += "".join(f" {s} raw | {s} scaled |" for s in qp_solvers)
rows = [head, "|---|" + "---:|" * (4 + 2 * len(qp_solvers))]
for i, p in enumerate(powers):
    row = (f"| 10^{p} s | {cond_raw[i]:.1e} | {cond_scaled[i]:.1f} | {dev_lib[i]:.0e} | "
           f"{dev_lu[i]:.0e} |")
    row += "".join(f" {dev_qp[s]['raw'][i]:.0e} | {dev_qp[s]['scaled'][i]:.0e} |"
                   for s in qp_solvers)
    rows.append(row)
display(Markdown("Deviation `max |ε − ε(time unit 1 s)|` [m]; QP solvers with their default "
                 "settings.\n\n" + "\n".join(rows)))

# %%
fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4))
unit = 10.0 ** powers
ax0.loglog(unit, cond_raw, "o-", color="C3", label="raw D (the paper's, kkt_blocks)")
ax0.loglog(unit, cond_scaled, "s-", color="C0", label="scaled D (what btd_qp factorises)")
ax0.set(xlabel="time unit [s] (every time multiplied by it)", ylabel="cond₂(D) [–]",
        title="Conditioning of D against the time unit")
ax0.legend(fontsize=8)
ax0.grid(alpha=0.3, which="both")

floor = 1e-16
for i, s in enumerate(qp_solvers):
    ax1.loglog(unit, np.maximum(dev_qp[s]["raw"], floor), "o-", color=f"C{i + 1}",
               label=f"{s}, raw problem")
    ax1.loglog(unit, np.maximum(dev_qp[s]["scaled"], floor), "s--", color=f"C{i + 1}",
               label=f"{s}, btd_qp (scaled)")
ax1.loglog(unit, np.maximum(dev_lu, floor), "^-", color="0.4", label="LU of raw D")
ax1.set(xlabel="time unit [s]", ylabel="max |ε − ε(unit 1 s)| [m]",
        title="Answer against the time unit (solver defaults)")
ax1.legend(fontsize=7, ncol=2)
ax1.grid(alpha=0.3, which="both")
show(fig)

# %% [markdown]
# The raw condition number grows by orders of magnitude per decade of time unit away
# from seconds; the scaled one does not move. A dense LU with partial pivoting still
# solves the raw system accurately here — the ill-conditioning is mostly bad row and
# column scaling, which pivoting tolerates — but iterative QP solvers do not: their
# tolerances and step sizes are absolute, so on the raw problem the same solver with
# the same settings returns answers whose error changes by orders of magnitude with
# the unit. Given btd-qp's scaled problem (dashed), each solver returns the same
# displacements in every unit, and `btd_qp.deform` (closed form) agrees to rounding.
#
# **Next:** notebook 03 adds inequality constraints (curvature, length, …) as plugins.
