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
# # 03 — Constraint plugins: curvature, length, speed, and your own
#
# **What this notebook shows.** The paper's future work (section VII) — "other
# constraints like the path length or the curvature for non-holonomic cases" — as
# constraint plugins (package `constraints`). Why they need freedom (on the paper's
# square layout they can only be satisfied or infeasible); how soft targets or
# tolerance balls provide it; curvature, length, speed and acceleration bounds
# binding, with before/after plots and the violations measured on the curves
# (`plugin.violation(trajectory, problem)`, by dense sampling, independent of the
# convex formulation); a new plugin written in a dozen lines; and a cost plugin,
# `SmoothnessCost`, that removes the acceleration spike a moved point makes on a
# degree-7 path.
#
# **Run time:** about 5–10 s on a laptop (cvxpy's first compilation is most of it),
# well under a minute on CI's 2-core machine.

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

import scipy.sparse as sp

from btd_qp import cross_check, deform
from btd_qp.examples import fig3_example
from btd_qp.exceptions import BTDError, InfeasibleError, UnsupportedConstraintError
from btd_qp.plotting import plot_deformation
from btd_qp.plugin import Constraint, ConstraintTerms, LinearRows, discover_constraints
from btd_qp.constraints import (AccelerationBound, CurvatureBound, LengthBound, SoftTargets,
                         TargetTolerance, VelocityBound, curvature_samples)

print("plugins registered under the entry-point group 'btd_qp.constraints':")
for name, cls in discover_constraints().items():
    print(f"  {name:>17} -> {cls.__module__}.{cls.__name__}")

# %% [markdown]
# ## 1. On the paper's layout a plugin is satisfied or infeasible
#
# With quadratic segments and one hard target each, the BTD constraints alone fix
# the deformation (notebook 01, §5). An inequality constraint added to that problem
# cannot change the answer: either the closed-form curve already satisfies it, or
# nothing does. A solver then reports infeasibility, and btd-qp names the plugin
# responsible (it re-solves without each plugin in turn).

# %%
ex = fig3_example()
tt, targets = ex.target_times, ex.targets
closed = deform(ex.trajectory, tt, targets)      # the paper's problem, closed form
speed_max = np.linalg.norm(closed.trajectory.derivative()(np.linspace(0, 14, 2001)), axis=1)
print(f"closed form: max speed {speed_max.max():.3f} m/s, "
      f"length {closed.trajectory.arc_length():.3f} m")

loose = VelocityBound(2.0)
res = deform(ex.trajectory, tt, targets, "cvxpy:CLARABEL", constraints=[loose])
print(f"VelocityBound(2.0): satisfied already; the QP returns the closed form to "
      f"{np.abs(res.displacements - closed.displacements).max():.1e} m")
for tight in (VelocityBound(0.8), CurvatureBound(0.8), LengthBound(7.3)):
    try:
        deform(ex.trajectory, tt, targets, "cvxpy:CLARABEL", constraints=[tight])
    except InfeasibleError as exc:
        print(f"{tight.name}: InfeasibleError, conflicting = {exc.conflicting}")

# %% [markdown]
# ## 2. Freedom: degree 3 and relaxed targets
#
# Two plugins relax the targets of eq. (9) instead of constraining the curve:
#
# * `SoftTargets(weight)` adds `w ||S_ε(α(t_j)) − T_j||²` to the cost (eq. 4) instead
#   of imposing the target; still an equality-constrained QP, solved in closed form;
# * `TargetTolerance(radius)` only asks `||S_ε(α(t_j)) − T_j|| ≤ r` (one second-order
#   cone per target).
#
# The running example below: the Fig. 3 targets on the trajectory elevated to degree 3,
# with soft targets (`w = 10 1/s`). Without further constraints this is the looping
# curve of notebook 01 §6, only slightly relaxed — an honest "before".

# %%
cubic = ex.trajectory.elevate(3)
soft = SoftTargets(10.0)
before = deform(cubic, tt, targets, constraints=[soft])      # closed form (method="kkt")
t_dense = np.linspace(cubic.t0, cubic.tf, 4001)
print(f"before: method {before.method}, cost {before.cost:.3f} m²·s, "
      f"largest target miss {np.linalg.norm(before.trajectory(tt) - targets, axis=1).max():.3f} m")


def miss(res):
    """Largest distance between the deformed curve and a target [m]."""
    return float(np.linalg.norm(res.trajectory(tt) - targets, axis=1).max())


def bounded(*plugins, method="cvxpy:CLARABEL"):
    """The running example with extra plugins, and the wall time of the solve."""
    t0 = time.perf_counter()
    res = deform(cubic, tt, targets, method, constraints=[soft, *plugins])
    return res, time.perf_counter() - t0


# %% [markdown]
# ## 3. Curvature bound
#
# Curvature is not a convex function of the control points. `CurvatureBound(κ_max)`
# imposes two convex conditions that imply `κ(t) ≤ κ_max` on the whole horizon (the
# proof is in its docstring): per segment, a floor `s` on the speed along a fixed
# direction taken from the reference (linear rows on the velocity control points)
# and a ceiling `κ_max s²` on the acceleration (second-order cones on the
# acceleration control points); then `κ ≤ ||α''||/||α'||² ≤ κ_max`. By the
# convex-hull property, bounds on the hodograph control points hold for the whole
# curve. The surrogate is conservative: the measured curvature ends below the bound.

# %%
curv = CurvatureBound(0.8)
after_curv, t_curv = bounded(curv)
v_before = curv.violation(before.trajectory, before.problem)
v_after = curv.violation(after_curv.trajectory, after_curv.problem)
print(f"max κ − κ_max [1/m]: before {v_before:.1f}, after {v_after:.3f}  "
      f"(solve {1e3 * t_curv:.0f} ms, miss {miss(after_curv):.3f} m)")
assert v_after <= 1e-6

# The same with hard targets inside a 0.4 m tolerance ball instead of soft targets
tol = TargetTolerance(0.4)
free = deform(cubic, tt, targets, "cvxpy:CLARABEL", constraints=[tol])
ball = deform(cubic, tt, targets, "cvxpy:CLARABEL", constraints=[tol, curv])
print(f"tolerance 0.4 m: max κ − κ_max {curv.violation(free.trajectory, free.problem):.1f} "
      f"-> {curv.violation(ball.trajectory, ball.problem):.3f} 1/m, "
      f"tolerance violation {tol.violation(ball.trajectory, ball.problem):.1e} m")

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 3.8), gridspec_kw={"width_ratios": [1.6, 1]})
plot_deformation(cubic, before.trajectory, tt, targets, ax=ax0, show_control_points=False)
_, p = after_curv.trajectory.sample(1500)
ax0.plot(p[:, 0], p[:, 1], color="C2", lw=2.5, label="with CurvatureBound(0.8)")
ax0.set_aspect("auto")
ax0.set_title("Soft targets (w = 10 1/s), degree 3: before (dashed) and after")
ax0.legend(fontsize=7, loc="upper left")
for res, label, colour in ((before, "before", "C0"), (after_curv, "after", "C2")):
    kappa = curvature_samples(res.trajectory, 257)           # (k, samples), every segment
    t_seg = (res.trajectory.breakpoints[:-1, None]
             + np.linspace(0, 1, 257)[None, :] * res.trajectory.durations[:, None])
    ax1.semilogy(t_seg.ravel(), np.maximum(kappa.ravel(), 1e-4), color=colour, label=label)
ax1.axhline(curv.kappa_max, color="C3", ls="--", label="κ_max = 0.8 1/m")
ax1.set(xlabel="time t [s]", ylabel="curvature κ(t) [1/m] (log)", title="Curvature profile")
ax1.legend(fontsize=8)
ax1.grid(alpha=0.3, which="both")
show(fig)

# %% [markdown]
# ## 4. Length, speed and acceleration bounds
#
# * `LengthBound(L)`: a Bézier segment is no longer than its control polygon, so
#   bounding each polygon edge (a second-order cone per edge, with the budget `L`
#   split in proportion to the reference's edges) bounds the arc length.
# * `VelocityBound(v_max)`, `AccelerationBound(a_max)`: `||α'(t)|| ≤ v_max` and
#   `||α''(t)|| ≤ a_max` through the hodograph control points (convex hull again).
#   These are tight at the segment ends, so the measured violation ends at ≈ 0.
#
# The reference is a 7 m straight line at 0.5 m/s; the hard-target deformation of
# Fig. 3 is 7.57 m long.

# %%
cases = [("CurvatureBound(0.8)", curv, after_curv, t_curv, "1/m")]
for label, plugin, unit in (("LengthBound(7.3)", LengthBound(7.3), "m"),
                            ("VelocityBound(0.8)", VelocityBound(0.8), "m/s"),
                            ("AccelerationBound(0.3)", AccelerationBound(0.3), "m/s²")):
    res, seconds = bounded(plugin)
    cases.append((label, plugin, res, seconds, unit))

rows = ["| plugin | kind | violation before | violation after | largest target miss [m] | "
        "cost [m²·s] | solve [ms] |", "|---|---|---:|---:|---:|---:|---:|"]
rows.append(f"| SoftTargets(10) only | linear | — | — | {miss(before):.3f} "
            f"| {before.cost:.3f} | — |")
for label, plugin, res, seconds, unit in cases:
    v_before = plugin.violation(before.trajectory, before.problem)
    v_after = plugin.violation(res.trajectory, res.problem)
    rows.append(f"| {label} | {plugin.kind} | {v_before:.3g} {unit} | {v_after:.1e} {unit} "
                f"| {miss(res):.3f} | {res.cost:.3f} | {1e3 * seconds:.0f} |")
display(Markdown("\n".join(rows)))
after = {label: res for label, _, res, _, _ in cases}

# %%
fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 3.8), gridspec_kw={"width_ratios": [1.6, 1]})
_, p_ref = cubic.sample(600)
ax0.plot(p_ref[:, 0], p_ref[:, 1], color="0.5", lw=1.5, label="reference (7.00 m)")
for label, res, style in (("before", before, "--"),
                          ("LengthBound(7.3)", after["LengthBound(7.3)"], "-"),
                          ("VelocityBound(0.8)", after["VelocityBound(0.8)"], "-")):
    _, p = res.trajectory.sample(1500)
    ax0.plot(p[:, 0], p[:, 1], style, lw=2,
             label=f"{label}: {res.trajectory.arc_length():.2f} m")
ax0.plot(targets[:, 0], targets[:, 1], "o", color="C3", ms=5, label="targets")
ax0.set(xlabel="x [m]", ylabel="y [m] (axis stretched)", title="Paths and their lengths")
ax0.legend(fontsize=7, loc="upper left")
ax0.grid(alpha=0.3)

for label, res, colour in (("before", before, "C0"),
                           ("VelocityBound(0.8)", after["VelocityBound(0.8)"], "C2")):
    t_s, v = res.trajectory.derivative().sample(2000)
    ax1.plot(t_s, np.linalg.norm(v, axis=1), color=colour, lw=2, label=label)
ax1.axhline(0.8, color="C3", ls="--", label="v_max = 0.8 m/s")
ax1.set(xlabel="time t [s]", ylabel="speed |S'(t)| [m/s]", title="Speed profile")
ax1.legend(fontsize=8)
ax1.grid(alpha=0.3)
show(fig)

# %% [markdown]
# Each bound changes the curve only as much as it must: the length bound pulls the
# far targets in (they are soft), the speed bound flattens the peaks of the speed
# profile to `v_max` exactly. The price is in the last columns of the table: larger
# target misses and a higher cost.
#
# ## 5. Which solvers can take a plugin
#
# A plugin declares `kind = "linear"` (rows only: any QP solver) or `"conic"`
# (second-order cones: cvxpy's conic solvers). Several built-ins have a linear
# variant — an inscribed polygon instead of the Euclidean ball, slightly more
# conservative — so QP solvers can take them too. A QP solver asked for a conic plugin
# refuses with an error that says what to use instead.

# %%
linear_curv = CurvatureBound(0.8, linear=True)
print(f"CurvatureBound(0.8) is {curv.kind}; CurvatureBound(0.8, linear=True) is "
      f"{linear_curv.kind}")
for method in ("qpsolvers:osqp", "qpsolvers:clarabel", "cvxpy:OSQP"):
    res, seconds = bounded(linear_curv, method=method)
    print(f"  {method:>20}: max κ − κ_max = "
          f"{linear_curv.violation(res.trajectory, res.problem):.3f} 1/m ({1e3 * seconds:.1f} ms)")
try:
    bounded(curv, method="qpsolvers:osqp")
except UnsupportedConstraintError as exc:
    print("conic plugin on a QP solver:", exc)


# %% [markdown]
# ## 6. Writing a plugin
#
# The whole contract is in `btd_qp/plugin.py` (rules and the built-ins' surrogates:
# `docs/plugins.md`): a `Constraint` subclass with
#
# * `kind` — `"linear"` or `"conic"`;
# * `terms(ctx)` — the plugin's rows on the stacked unknown `x = ε.ravel()`, built from
#   the affine maps the `FormulationContext` offers (`ctx.displacements()`,
#   `ctx.control_points()`, `ctx.hodograph(order)`, `ctx.points(times)`,
#   `ctx.target_residual()`, each `matrix @ x + offset`);
# * `violation(trajectory, problem)` — the real quantity, measured on the curve
#   (`≤ 0` when it holds).
#
# Example: **bound how far the deformed curve strays from the original.**
# `S_ε(t) − α(t) = Σᵢ B_{i,n}(u) εᵢ` is a convex combination of the displacements of
# the segment's control points (eq. 3; Bernstein polynomials are non-negative and
# sum to one), so `|εᵢ,c| ≤ d` for every control point `i` and coordinate `c` implies
# `||S_ε(t) − α(t)||_∞ ≤ d` at every instant. That is `2·N·d` linear rows:

# %%
class MaxDeviation(Constraint):
    """||S_ε(t) − α(t)||_∞ ≤ d_max for every t (convex hull of the displacements)."""

    kind = "linear"

    def __init__(self, d_max):
        self.d_max = float(d_max)

    def terms(self, ctx):
        eps = ctx.displacements()                      # AffineMap: ε = I x + 0
        rows = sp.vstack([eps.matrix, -eps.matrix])    # ε ≤ d and −ε ≤ d
        rhs = np.r_[self.d_max - eps.offset, self.d_max + eps.offset]
        return ConstraintTerms(inequalities=[LinearRows(rows, rhs, name="deviation")])

    def violation(self, trajectory, problem=None):
        t = np.linspace(trajectory.t0, trajectory.tf, 4001)
        return float(np.abs(trajectory(t) - problem.trajectory(t)).max() - self.d_max)


# %%
quad = ex.trajectory                                   # back to the paper's degree 2
soft_quad = deform(quad, tt, targets, constraints=[soft])
dev = MaxDeviation(0.6)
kept = deform(quad, tt, targets, "qpsolvers:osqp", constraints=[soft, dev])
print("max deviation − d_max [m]: "
      f"before {dev.violation(soft_quad.trajectory, soft_quad.problem):.3f}, "
      f"after {dev.violation(kept.trajectory, kept.problem):.3f}")

report = cross_check(quad, tt, targets, constraints=[soft, dev])
ok = [r for r in report.rows if r.error is None]
print(f"cross-check against {report.reference}: {len(ok)} solvers ran, all agree: "
      f"{report.all_agree}; largest deviation {max(r.deviation for r in ok):.1e} "
      "(the closed form 'kkt' cannot take inequalities and says so)")

fig, ax = plt.subplots(figsize=(11, 3.6))
t = np.linspace(quad.t0, quad.tf, 800)
ref_pts = quad(t)
ax.fill_between(ref_pts[:, 0], ref_pts[:, 1] - 0.6, ref_pts[:, 1] + 0.6, color="C2", alpha=0.12,
                label="reference ± 0.6 m in y (the bound holds per coordinate, per instant)")
ax.plot(ref_pts[:, 0], ref_pts[:, 1], color="0.5", lw=1.5, label="reference")
for res, style, label in ((soft_quad, "--", "soft targets only"),
                          (kept, "-", "with MaxDeviation(0.6), solved by OSQP")):
    _, p = res.trajectory.sample(800)
    ax.plot(p[:, 0], p[:, 1], style, lw=2, label=label)
ax.plot(targets[:, 0], targets[:, 1], "o", color="C3", ms=5, label="targets")
ax.set(xlabel="x [m]", ylabel="y [m] (axis stretched)",
       title="A twelve-line plugin: the deformation stays within 0.6 m of the reference")
ax.legend(fontsize=8, loc="upper left")
ax.grid(alpha=0.3)
show(fig)

# %% [markdown]
# To make the plugin discoverable by name, register it in your package's
# `pyproject.toml` under the entry-point group `btd_qp.constraints`
# (`[project.entry-points."btd_qp.constraints"] max_deviation = "my_pkg:MaxDeviation"`);
# `discover_constraints()` then lists it next to the built-ins. A plugin whose matrix
# *shapes* depend only on the layout (as here) also works on the real-time path,
# `btd_qp.compiled.CompiledDeformation`, which compiles the problem once and
# re-solves it with new targets.

# %% [markdown]
# ## 7. A cost plugin: smoothness where there is freedom
#
# A plugin may also add a cost. The minimal-change cost of eq. (4), `∫ ||Δ||² dt` with
# `Δ = S_ε(α) − α`, measures how far the curve moves, not how it bends: on the square
# layout that does not matter, but with freedom the cheapest way to move two points is to
# move little else — a spike. The example of issue 10 (`smoothness_example()`): one
# polynomial through five waypoints, cut into 4 segments of degree 7, and two interior
# points moved 0.5 m. `SmoothnessCost(order=2, weight=w)` adds `w ∫ ||Δ''||² dt`, exact
# from the Gram matrix of the second hodograph; it joins the matrix `M` of the KKT
# system, so the closed form still solves it (docs/design.md, fact 8). The weight has
# units s⁴: changing the time unit by `a` needs `w → a⁴ w`.

# %%
from btd_qp.constraints import SmoothnessCost
from btd_qp.examples import smoothness_example

issue10 = smoothness_example()
path, t_moved, moved = issue10.trajectory, issue10.target_times, issue10.targets
minimal = deform(path, t_moved, moved)                     # closed form, minimal change
smoothed = deform(path, t_moved, moved, constraints=[SmoothnessCost(order=2, weight=1.0)])
pinned = deform(path, t_moved, moved, constraints=[SmoothnessCost(order=2, weight=1.0)],
                pin_start=True, pin_end=True)            # and the end positions kept
t_fine = np.linspace(path.t0, path.tf, 8001)


def accel(traj):
    """|S''(t)| on t_fine [m/s²]."""
    return np.linalg.norm(traj.derivative(2)(t_fine), axis=1)


peaks = {label: accel(traj).max() for label, traj in (
    ("original", path), ("minimal change", minimal.trajectory),
    ("SmoothnessCost(order=2, weight=1)", smoothed.trajectory),
    ("the same, ends pinned", pinned.trajectory))}
for label, peak in peaks.items():
    print(f"peak acceleration, {label:>34}: {peak:8.3f} m/s²")
print(f"both answers by method {minimal.method!r} / {smoothed.method!r}; largest target miss "
      f"{np.abs(smoothed.trajectory(t_moved) - moved).max():.1e} m")
print("peak [m/s²] against the weight:", ", ".join(
    f"w = {w:g}: {accel(deform(path, t_moved, moved, smoothness={2: w}).trajectory).max():.2f}"
    for w in (0.01, 0.1, 1.0, 10.0)))
assert peaks["minimal change"] > 10 * peaks["original"]
assert peaks["SmoothnessCost(order=2, weight=1)"] <= 2 * peaks["original"]
assert np.abs(pinned.trajectory([path.t0, path.tf]) - path([path.t0, path.tf])).max() < 1e-9

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 3.8))
for label, traj, style in (("original", path, ":"), ("minimal change", minimal.trajectory, "--"),
                           ("SmoothnessCost(2, 1)", smoothed.trajectory, "-"),
                           ("SmoothnessCost(2, 1), ends pinned", pinned.trajectory, "-.")):
    p = traj(t_fine)
    ax0.plot(p[:, 0], p[:, 1], style, lw=2, label=label)
    ax1.semilogy(t_fine, accel(traj), style, lw=2, label=label)
ax0.plot(moved[:, 0], moved[:, 1], "o", color="k", ms=6, label="moved points (+0.5 m)")
ax0.set(xlabel="x [m]", ylabel="y [m]", title="4 segments of degree 7, two points moved")
ax0.legend(fontsize=8)
ax0.grid(alpha=0.3)
for tj in t_moved:
    ax1.axvline(tj, color="k", lw=0.8, alpha=0.4)
ax1.set(xlabel="time t [s]", ylabel="|S''(t)| [m/s²] (log)", title="Acceleration magnitude")
ax1.legend(fontsize=8)
ax1.grid(alpha=0.3, which="both")
show(fig)

# %% [markdown]
# The minimal-change answer hits both points exactly, with accelerations of a few
# hundred times the original's; the smoothness cost spreads the same change over the
# whole path. Left free, it lifts the ends too (a translation costs no acceleration, and
# eq. 8 keeps only the end velocities); with `pin_start=True, pin_end=True` the ends stay
# and the peak is still a few times the original's, not hundreds. The same term is the layout option `smoothness={2: w}` of `deform`,
# `DeformationOperator` and `CompiledDeformation`.
#
# **Next:** notebook 04 puts BTD in the planning loop of section V–VI.
