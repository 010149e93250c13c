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
# # 01 — Bézier Trajectory Deformation, the basics
#
# **What this notebook shows.** Piecewise Bézier trajectories (evaluation, hodograph,
# joints); the paper's Fig. 3 and Fig. 2 reproduced with the closed form; the KKT
# matrix `D` of section III with its blocks in the paper's notation; why one target
# per quadratic segment makes the constraint matrix square, so that the constraints
# alone fix the deformation, and what changes with more freedom; and the difference
# between the paper's literal C1 condition (`continuity="parametric"`) and C1 in
# time (the default).
#
# **Run time:** about 5 s on a laptop, well under a minute on CI's 2-core machine.
# Nothing is downloaded; nothing is written outside a temporary folder.
#
# Paper: Hilario, Montés, Mora, Falcó, *Real-time Bézier Trajectory Deformation for
# Potential Fields Planning Methods*, IROS 2011. Equation numbers below are the
# paper's.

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

import scipy.linalg as sla

import btd_qp
from btd_qp import DeformationProblem, PiecewiseBezier, deform, kkt_blocks
from btd_qp.bernstein import bernstein_basis
from btd_qp.examples import fig2_example, fig3_example
from btd_qp.plotting import plot_deformation

print("btd-qp", btd_qp.__version__)

# %% [markdown]
# ## 1. Piecewise Bézier trajectories (eqs. 1–3)
#
# A Bézier curve of degree `n` is `α(u) = Σᵢ Qᵢ B_{i,n}(u)`, `u ∈ [0, 1]` (eq. 1), with
# the Bernstein polynomials `B_{i,n}(u) = C(n,i) (1−u)^{n−i} uⁱ`. As a trajectory the
# parameter becomes time: segment `l` lives on `[τ_l, τ_{l+1}]`, duration
# `h_l = τ_{l+1} − τ_l`, and `u = (t − τ_l)/h_l` (eq. 2). The paper concatenates
# quadratic segments (`n = 2`, three control points each).
#
# `PiecewiseBezier(control_points (k, n+1, d), breakpoints (k+1,))` holds `k` segments.
# Below, three quadratic segments of 2 s, 3 s and 1 s. The first joint is C1 *in
# time*; at the second joint the control legs on both sides are equal, so the curve
# is smooth in `u` — but the durations differ (3 s vs 1 s), so the velocity jumps.

# %%
cp = np.array([
    [[0.0, 0.0], [1.0, 1.0], [2.0, 1.0]],    # segment 0 on [0, 2] s
    [[2.0, 1.0], [3.5, 1.0], [4.0, 0.0]],    # segment 1 on [2, 5] s
    [[4.0, 0.0], [4.5, -1.0], [5.5, -1.0]],  # segment 2 on [5, 6] s
])
traj = PiecewiseBezier(cp, [0.0, 2.0, 5.0, 6.0])
print(traj)

# Evaluation is eq. (2): at t = 3.5 s we are in segment 1 with u = 0.5.
u = (3.5 - 2.0) / 3.0
by_hand = bernstein_basis(2, u) @ cp[1]
print("α(3.5 s) =", traj(3.5), "  by eq. (1) with u = 0.5:", by_hand)

# The hodograph: the time derivative is a piecewise Bézier curve of degree n − 1, with
# control points n (Q_{i+1} − Q_i) / h_l, in m/s.
vel = traj.derivative()
print("hodograph:", vel)
print("hodograph control points [m/s]:\n", vel.control_points)

# Joints: jump of position (C0) and of velocity (C1) at each joint, right minus left.
print("position jumps at the joints [m]:  ", traj.joint_jumps(0).tolist())
print("velocity jumps at the joints [m/s]:", traj.joint_jumps(1).round(4).tolist())
print(f"arc length {traj.arc_length():.4f} m")

# %%
fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 3.8))
ts, ps = traj.sample(400)
ax0.plot(ps[:, 0], ps[:, 1], color="C0", lw=2, label="trajectory α(t)")
for l in range(traj.k):
    ax0.plot(cp[l, :, 0], cp[l, :, 1], "o:", color=f"C{l + 1}", ms=5,
             label=f"control polygon, segment {l}")
joints = traj(traj.breakpoints[1:-1])
ax0.plot(joints[:, 0], joints[:, 1], "ks", ms=7, mfc="none", label="joints")
ax0.set(xlabel="x [m]", ylabel="y [m]", title="Three quadratic segments")
ax0.set_aspect("equal", adjustable="datalim")
ax0.legend(fontsize=7)
ax0.grid(alpha=0.3)

for l in range(traj.k):
    t_seg = np.linspace(traj.breakpoints[l], traj.breakpoints[l + 1], 100)
    speed = np.linalg.norm(vel(t_seg[1:-1]), axis=1)   # inside the segment only
    ax1.plot(t_seg[1:-1], speed, color=f"C{l + 1}", lw=2, label=f"segment {l}")
for tb in traj.breakpoints[1:-1]:
    ax1.axvline(tb, color="0.6", ls="--", lw=1)
ax1.set(xlabel="time t [s]", ylabel="speed |α'(t)| [m/s]",
        title="Speed: continuous at t = 2 s, a jump at t = 5 s")
ax1.legend(fontsize=8)
ax1.grid(alpha=0.3)
show(fig)

# %% [markdown]
# ## 2. The deformation problem (eqs. 4–9) and Fig. 3
#
# BTD moves the control points by `ε` so that the deformed curve
# `S_ε(α(t)) = Σᵢ (Qᵢ + εᵢ) B_{i,n}(t)` (eq. 3)
#
# * changes the shape as little as possible: minimise `∫ ||S_ε(α(t)) − α(t)||² dt`
#   (eqs. 4, 5, 11),
# * stays continuous (eq. 6) and differentiable (eq. 7) at the joints,
# * keeps the start and end velocity (eq. 8),
# * passes through the target points `T_j` at the instants `t_j` (eq. 9); the
#   field of vectors is `T_j − α(t_j)`.
#
# The paper's section V example (Fig. 3): 8 predicted points 2 s apart on a straight
# line (`T_h = 14 s`), `k = 8` quadratic segments with joints midway between the
# points (`τ = 0, 1, 3, …, 13, 14 s`), one target per segment — at the start, at the
# middles of the inner segments and at the end. `fig3_example()` builds it with the
# repulsion of an obstacle just below the line near `t = 8 s`.

# %%
ex3 = fig3_example()
print(ex3.description)
print("breakpoints τ [s]:  ", ex3.trajectory.breakpoints)
print("target times t_j [s]:", ex3.target_times)
print("field of vectors T_j − α(t_j) [m]:\n", ex3.vectors)

res3 = deform(ex3.trajectory, ex3.target_times, ex3.targets)   # closed form, D X = b
print(f"cost (eq. 11) = {res3.cost:.4f} m²·s; largest residual per constraint family:")
print({name: f"{value:.1e}" for name, value in res3.residuals.items()})

fig, ax = plt.subplots(figsize=(11, 3.4))
plot_deformation(ex3.trajectory, res3.trajectory, ex3.target_times, ex3.targets, ax=ax,
                 obstacles=ex3.obstacles,
                 title="Fig. 3: eight concatenated quadratic Bézier curves deformed")
show(fig)

# %% [markdown]
# The deformed (dashed) curve passes through every target, joins its segments with
# continuous position and velocity, and leaves the robot's start and end velocities
# untouched. The first vector is zero: the trajectory starts where the robot is.
#
# ## 3. Fig. 2: a curved trajectory
#
# The paper's Fig. 2 deforms a curved initial trajectory of eight segments; the
# start and end poses do not change. `fig2_example()` is such a trajectory (an arc
# through 8 points, 2 s apart) with a field of vectors along its normals.

# %%
ex2 = fig2_example()
res2 = deform(ex2.trajectory, ex2.target_times, ex2.targets)
ref, out = ex2.trajectory, res2.trajectory
for label, t in (("start", ref.t0), ("end", ref.tf)):
    print(f"{label}: position {ref(t)} -> {out(t)} m, "
          f"velocity {ref.derivative()(t)} -> {out.derivative()(t)} m/s")

fig, ax = plt.subplots(figsize=(7, 5.5))
plot_deformation(ref, res2.trajectory, ex2.target_times, ex2.targets, ax=ax,
                 title="Fig. 2: BTD result with eight Bézier curves")
show(fig)

# %% [markdown]
# ## 4. The KKT matrix `D` and its blocks (eqs. 10–12)
#
# Setting the partial derivatives of the Lagrangian `L = g₁ + r₁ + r₂ + r₃ + r₄`
# (eq. 10) to zero gives the linear system `D X = b` with `X = [ε; λ]` and
#
# ```
#     ⎡ D11  D12  D13  D14 ⎤         ⎡ 0 ⎤
# D = ⎢ D21   0    0    0  ⎥ ,   b = ⎢ v ⎥
#     ⎢ D31   0    0    0  ⎥         ⎢ 0 ⎥
#     ⎣ D41   0    0    0  ⎦         ⎣ H ⎦
# ```
#
# * `D11 = 2M`: the Gram matrix of the Bernstein basis, block-diagonal over segments
#   (the cost, eq. 11; for `n = 2`, `M_l = h_l/30 [[6,3,1],[3,4,3],[1,3,6]]`);
# * `D21`: the targets (eq. 9) — row `j` holds `B_{i,2}(u_j)` of the target's segment;
# * `D31`: start and end velocity (eq. 8);
# * `D41`: the joints, C0 (eq. 6) and C1 (eq. 7) rows interleaved as in the paper's `H`;
# * `D1j = Dj1ᵀ`; `v` holds the field of vectors, `H` the joint terms (zero for a
#   reference that is already C1).
#
# All coordinates share `D` (here x and y: `b` has two columns). With `n = 2` and one
# target per segment, `q = 6k` per coordinate. `kkt_blocks` returns `D` unscaled, as
# in the paper (the solver itself scales it; see notebook 02).

# %%
prob3 = DeformationProblem(ex3.trajectory, ex3.target_times, ex3.targets)
blocks = kkt_blocks(prob3)
D, b = blocks["D"], blocks["b"]
k, n = ex3.trajectory.k, ex3.trajectory.degree
N = k * (n + 1)                    # unknowns ε per coordinate
for name in ("D", "D11", "D21", "D31", "D41", "b", "v", "H"):
    print(f"{name:>4}: shape {blocks[name].shape}")
print(f"q = {D.shape[0]} = 6k with k = {k}")
print("one block of D11 = 2 M_l (segment 1, h = 2 s):\n", blocks["D11"][3:6, 3:6])

# %%
n21, n31, n41 = (blocks[name].shape[0] for name in ("D21", "D31", "D41"))
edges = np.cumsum([0, N, n21, n31, n41])       # block boundaries of rows and columns
mag = np.where(D != 0, np.log10(np.abs(np.where(D != 0, D, 1.0))), np.nan)

fig, ax = plt.subplots(figsize=(7.5, 7.5))
im = ax.imshow(mag, cmap="viridis", interpolation="nearest")
for e in edges[1:-1]:
    ax.axhline(e - 0.5, color="C3", lw=1)
    ax.axvline(e - 0.5, color="C3", lw=1)
centres = 0.5 * (edges[:-1] + edges[1:]) - 0.5
labels = [["D11", "D12", "D13", "D14"], ["D21", "0", "0", "0"],
          ["D31", "0", "0", "0"], ["D41", "0", "0", "0"]]
for i, row in enumerate(labels):
    for j, text in enumerate(row):
        ax.text(centres[j], centres[i], text, ha="center", va="center", fontsize=10,
                color="C3", weight="bold",
                bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8})
ax.set_xticks(centres, ["ε (3k)", "λ targets (k)", "λ ends (2)", "λ joints (2k−2)"],
              fontsize=8, rotation=20)
ax.set_yticks(centres, ["∂L/∂ε = 0 (3k)", "targets, eq. 9 (k)", "end vel., eq. 8 (2)",
                        "joints, eqs. 6–7 (2k−2)"], fontsize=8)
ax.set_xlabel("column of D (unknown X = [ε; λ], per coordinate)")
ax.set_ylabel("row of D (equation)")
ax.set_title(f"D of the Fig. 3 layout, {D.shape[0]} × {D.shape[1]}: log10 |D_ij| of nonzeros")
fig.colorbar(im, ax=ax, shrink=0.75, label="log10 |D_ij|  (entries in s, 1/s or 1)")
show(fig)

# %% [markdown]
# The raw `D` solved directly gives the same `ε` as the library, and the same
# multipliers `λ` (the paper's convention):

# %%
X = np.linalg.solve(D, b)                     # the paper's X = D⁻¹ b, both coordinates
eps_paper, lam_paper = X[:N], X[N:]
print("max |ε(D⁻¹b) − ε(btd_qp)| =",
      f"{np.abs(eps_paper - res3.displacements.reshape(N, 2)).max():.1e} m")
print("max |λ(D⁻¹b) − λ(btd_qp)| =", f"{np.abs(lam_paper - res3.multipliers).max():.1e}")

# %% [markdown]
# ## 5. One target per quadratic segment: `A` is square
#
# Stack the constraint rows `A = [D21; D31; D41]`. Per coordinate there are
# `3k` unknowns (three control points per segment) and
#
# `k` targets + `2` end velocities + `2(k − 1)` joint conditions `= 3k` equations.
#
# So `A` is `3k × 3k`, and here nonsingular: **the constraints alone fix `ε`**,
# `ε = A⁻¹ [v; 0; H]`. The cost (eq. 11) plays no part in `ε` — it only determines
# the multipliers through `2Mε + Aᵀλ = 0`. Replacing `M` by any other positive
# definite matrix changes `λ` but not the trajectory.

# %%
A = np.vstack([blocks["D21"], blocks["D31"], blocks["D41"]])
rhs = b[N:]
print(f"A: {A.shape[0]} × {A.shape[1]}, rank {np.linalg.matrix_rank(A)}")
eps_constraints_only = np.linalg.solve(A, rhs)
print("ε from the constraints alone vs the KKT solution:",
      f"{np.abs(eps_constraints_only - eps_paper).max():.1e} m")

# Another cost: the identity instead of 2M (minimise Σ ||ε_i||² instead of eq. 11)
D_other = D.copy()
D_other[:N, :N] = np.eye(N)
X_other = np.linalg.solve(D_other, b)
print("same constraints, other cost:  max |Δε| =",
      f"{np.abs(X_other[:N] - eps_paper).max():.1e} m,  max |Δλ| =",
      f"{np.abs(X_other[N:] - lam_paper).max():.2f}")

# %% [markdown]
# ## 6. More freedom: degree 3, or fewer targets
#
# The cost matters — and a QP solver has real work — as soon as there are fewer
# conditions than control points. Two ways:
#
# * **Degree 3** (`traj.elevate(3)`: the same curve, four control points per
#   segment): `A` becomes `3k × 4k`, with a null space of dimension `k` per
#   coordinate.
# * **Fewer targets**: drop three of the eight targets; segments without a target
#   leave one degree of freedom each.
#
# Every `ε* + N z` (columns of `N` spanning the null space of `A`) satisfies the
# constraints; the cost picks the one of minimum change, characterised by
# `Nᵀ M ε* = 0` (the gradient of the cost is orthogonal to every feasible direction).

# %%
tt, targets = ex3.target_times, ex3.targets
cubic = ex3.trajectory.elevate(3)
prob_cubic = DeformationProblem(cubic, tt, targets)
A_cubic = prob_cubic.layout.A.toarray()
null_cubic = sla.null_space(A_cubic)
print(f"degree 3: A is {A_cubic.shape[0]} × {A_cubic.shape[1]}, "
      f"null space of dimension {null_cubic.shape[1]} per coordinate")
res_cubic = deform(cubic, tt, targets)

keep = np.array([0, 2, 4, 5, 7])              # drop the targets at t = 2, 6 and 12 s
res_fewer = deform(ex3.trajectory, tt[keep], targets[keep])
A_fewer = res_fewer.problem.layout.A.toarray()
print(f"5 targets, degree 2: A is {A_fewer.shape[0]} × {A_fewer.shape[1]}, "
      f"null space of dimension {sla.null_space(A_fewer).shape[1]} per coordinate")

# Optimality in the null space: the cost gradient is orthogonal to it, and any feasible
# perturbation costs more.
M_cubic = prob_cubic.layout.cost_matrix.toarray()
eps_star = res_cubic.displacements.reshape(-1, 2)
print("max |Nᵀ M ε*| =", f"{np.abs(null_cubic.T @ M_cubic @ eps_star).max():.1e}")
rng = np.random.default_rng(0)
perturbed = [
    prob_cubic.cost((eps_star + null_cubic @ rng.normal(scale=0.2, size=(null_cubic.shape[1], 2)))
                    .reshape(res_cubic.displacements.shape))
    for _ in range(200)
]
print(f"cost at the optimum {res_cubic.cost:.4f} m²·s; "
      f"200 random feasible perturbations: min {min(perturbed):.4f} m²·s")
assert min(perturbed) > res_cubic.cost

# %%
t_dense = np.linspace(ex3.trajectory.t0, ex3.trajectory.tf, 4001)
variants = (
    ("degree 2, 8 targets (square A)", res3, "-"),
    ("degree 3, 8 targets", res_cubic, "--"),
    ("degree 2, 5 targets", res_fewer, ":"),
)
rows = ["| variant | cost (eq. 11) [m²·s] | path length [m] | max curvature [1/m] |",
        "|---|---:|---:|---:|"]
for label, res, _ in variants:
    kappa = np.nanmax(np.abs(res.trajectory.curvature(t_dense)))
    rows.append(f"| {label} | {res.cost:.3f} | {res.trajectory.arc_length():.2f} | "
                f"{kappa:.1f} |")
display(Markdown("\n".join(rows)))

fig, ax = plt.subplots(figsize=(11, 3.8))
_, p0 = ex3.trajectory.sample(600)
ax.plot(p0[:, 0], p0[:, 1], color="0.5", lw=1.5, label="original")
for label, res, style in variants:
    _, p = res.trajectory.sample(1500)
    ax.plot(p[:, 0], p[:, 1], style, lw=2, label=f"{label}, cost {res.cost:.2f} m²·s")
ax.plot(targets[:, 0], targets[:, 1], "o", color="C3", ms=7, mfc="none", label="8 targets")
ax.plot(targets[keep, 0], targets[keep, 1], "o", color="C3", ms=3, label="the 5 kept")
ax.set(xlabel="x [m]", ylabel="y [m] (axis stretched)",
       title="More freedom lowers the cost — and lets the curve loop")
ax.legend(fontsize=8, loc="upper left")
ax.grid(alpha=0.3)
show(fig)

# %% [markdown]
# More freedom always lowers the cost, but eq. (11) measures only how far the curve
# moves *at each instant*, not how it bends. With spare control points the
# minimiser pulls the curve back towards the original between targets, so the
# deformation concentrates around each target: the cubic curve still meets all
# eight targets on time, but loops to do so (this field has components along the
# line, and keeping the original timing elsewhere means running back and forth);
# with five targets the curve undershoots where the dropped targets were. This is
# the paper's reason for quadratic segments with one vector each (section III:
# higher degrees "can produce loops or cusps"). Using the freedom well takes more
# than the cost: the curvature and length plugins of notebook 03.
#
# ## 7. Continuity in the parameter (the paper's `H₁`) versus in time
#
# The paper writes the C1 condition (eq. 7, its `H₁` term) with the degrees `n` but
# without the durations: it makes the *control legs* equal across a joint,
# `(Q_n − Q_{n−1})^{(l)} = (Q_1 − Q_0)^{(l+1)}` — continuity in `u`. The velocity in
# time is `(n/h_l)(Q_n − Q_{n−1})`, so with unequal durations that leaves a jump.
# The Fig. 3 layout has `h = 1, 2, …, 2, 1 s`: the first and last joints are affected.
#
# btd-qp imposes C1 in time by default (`continuity="time"`, identical to the paper
# when all durations are equal); `continuity="parametric"` is the paper's literal
# form, for reproduction. The literal form even deforms a zero field: the original,
# which is C1 in time, violates it.

# %%
ref3 = ex3.trajectory
res_time = deform(ref3, tt, targets)                                   # default
res_param = deform(ref3, tt, targets, continuity="parametric")         # the paper's H₁
zero_param = deform(ref3, tt, ref3(tt), continuity="parametric")       # zero field
print("durations h [s]:", ref3.durations)
for label, res in (("time", res_time), ("parametric", res_param),
                   ("parametric, zero field", zero_param)):
    jumps = np.linalg.norm(res.trajectory.joint_jumps(1), axis=1)
    print(f"{label:>24}: velocity jumps at the joints [m/s] {jumps.round(3)}")
print(f"zero field, parametric: the curve still moves by up to "
      f"{np.abs(zero_param.displacements).max():.3f} m (cost {zero_param.cost:.4f} m²·s)")

# With equal durations both forms coincide.
line = btd_qp.PiecewiseBezier.line([0, 0], [14, 0], 0.0, 14.0, k=7)
t_line = line.breakpoints[:-1] + 1.0
push = line(t_line) + np.c_[np.zeros(7), np.sin(t_line / 14 * np.pi)]
diff = np.abs(deform(line, t_line, push).displacements
              - deform(line, t_line, push, continuity="parametric").displacements).max()
print(f"equal durations: max difference between the two forms {diff:.1e} m")

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 3.8), sharey=True)
for ax, (title, series) in zip(axes, (
    ("Fig. 3 field of vectors", (("original", ref3, "0.5", "-"),
                                  ("continuity='time' (default)", res_time.trajectory, "C0", "-"),
                                  ("continuity='parametric' (paper)", res_param.trajectory,
                                   "C3", "--"))),
    ("zero field", (("original", ref3, "0.5", "-"),
                    ("continuity='parametric' (paper)", zero_param.trajectory, "C3", "--"))),
)):
    for label, tr, colour, style in series:
        hod = tr.derivative()
        for l in range(tr.k):
            t_seg = np.linspace(tr.breakpoints[l], tr.breakpoints[l + 1], 60)[1:-1]
            ax.plot(t_seg, np.linalg.norm(hod(t_seg), axis=1), style, color=colour, lw=2,
                    label=label if l == 0 else None)
    for tb in ref3.breakpoints[1:-1]:
        ax.axvline(tb, color="0.8", lw=0.8)
    ax.set(xlabel="time t [s]", title=f"Speed profile, {title}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
axes[0].set_ylabel("speed |S'(t)| [m/s]")
show(fig)

# %% [markdown]
# The paper's form leaves velocity jumps at `t = 1 s` and `t = 13 s` (the joints
# between segments of 1 s and 2 s): the speed halves or doubles instantly — a robot
# cannot follow that. In time, the speed is continuous everywhere.
#
# **Next:** notebook 02 solves the same deformation on every installed QP solver and
# looks at timing and conditioning.
