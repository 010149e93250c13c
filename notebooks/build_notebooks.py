"""Write the executable notebooks of btd-qp from this Python source.

The notebooks are generated, not edited by hand, so that they stay reviewable (this file
is plain Python in the diff) and regenerable. They are written without outputs; CI
executes them (``python -m pytest --nbmake tests notebooks``).

Usage::

    python notebooks/build_notebooks.py            # write every notebook
    python notebooks/build_notebooks.py 01 03      # only those whose name starts so
    python notebooks/build_notebooks.py --check    # fail if a notebook differs from here
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

KERNELSPEC = {"name": "python3", "display_name": "Python 3", "language": "python"}


def md(text: str) -> nbformat.NotebookNode:
    """A markdown cell from an indented triple-quoted string."""
    return new_markdown_cell(textwrap.dedent(text).strip())


def code(text: str) -> nbformat.NotebookNode:
    """A code cell from an indented triple-quoted string."""
    return new_code_cell(textwrap.dedent(text).strip())


# Every notebook starts with this cell: figures are shown as PNG images whatever the
# matplotlib backend (inline, Agg on CI, a GUI backend), and closed so they appear once.
SETUP = """
import io
import tempfile
import time
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import HTML, Image, Markdown, display

np.set_printoptions(precision=4, suppress=True, linewidth=110)
OUT = Path(tempfile.mkdtemp(prefix="btd-qp-notebook-"))  # every file this notebook writes


def show(fig):
    \"\"\"Display a figure as a PNG (backend-agnostic) and close it.\"\"\"
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    display(Image(buf.getvalue()))
"""


# ---------------------------------------------------------------------------------------
# 01 — BTD basics
# ---------------------------------------------------------------------------------------
def nb01() -> list[nbformat.NotebookNode]:
    return [
        md(
            """
            # 01 — Bézier Trajectory Deformation, the basics

            **What this notebook shows.** Piecewise Bézier trajectories (evaluation, hodograph,
            joints); the paper's Fig. 3 and Fig. 2 reproduced with the closed form; the KKT
            matrix `D` of section III with its blocks in the paper's notation; why one target
            per quadratic segment makes the constraint matrix square, so that the constraints
            alone fix the deformation, and what changes with more freedom; and the difference
            between the paper's literal C1 condition (`continuity="parametric"`) and C1 in
            time (the default).

            **Run time:** about 5 s on a laptop, well under a minute on CI's 2-core machine.
            Nothing is downloaded; nothing is written outside a temporary folder.

            Paper: Hilario, Montés, Mora, Falcó, *Real-time Bézier Trajectory Deformation for
            Potential Fields Planning Methods*, IROS 2011. Equation numbers below are the
            paper's.
            """
        ),
        code(
            SETUP
            + """
import scipy.linalg as sla

import btd_qp
from btd_qp import DeformationProblem, PiecewiseBezier, deform, kkt_blocks
from btd_qp.bernstein import bernstein_basis
from btd_qp.examples import fig2_example, fig3_example
from btd_qp.plotting import plot_deformation

print("btd-qp", btd_qp.__version__)
"""
        ),
        md(
            """
            ## 1. Piecewise Bézier trajectories (eqs. 1–3)

            A Bézier curve of degree `n` is `α(u) = Σᵢ Qᵢ B_{i,n}(u)`, `u ∈ [0, 1]` (eq. 1), with
            the Bernstein polynomials `B_{i,n}(u) = C(n,i) (1−u)^{n−i} uⁱ`. As a trajectory the
            parameter becomes time: segment `l` lives on `[τ_l, τ_{l+1}]`, duration
            `h_l = τ_{l+1} − τ_l`, and `u = (t − τ_l)/h_l` (eq. 2). The paper concatenates
            quadratic segments (`n = 2`, three control points each).

            `PiecewiseBezier(control_points (k, n+1, d), breakpoints (k+1,))` holds `k` segments.
            Below, three quadratic segments of 2 s, 3 s and 1 s. The first joint is C1 *in
            time*; at the second joint the control legs on both sides are equal, so the curve
            is smooth in `u` — but the durations differ (3 s vs 1 s), so the velocity jumps.
            """
        ),
        code(
            """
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
print("hodograph control points [m/s]:\\n", vel.control_points)

# Joints: jump of position (C0) and of velocity (C1) at each joint, right minus left.
print("position jumps at the joints [m]:  ", traj.joint_jumps(0).tolist())
print("velocity jumps at the joints [m/s]:", traj.joint_jumps(1).round(4).tolist())
print(f"arc length {traj.arc_length():.4f} m")
"""
        ),
        code(
            """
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
"""
        ),
        md(
            """
            ## 2. The deformation problem (eqs. 4–9) and Fig. 3

            BTD moves the control points by `ε` so that the deformed curve
            `S_ε(α(t)) = Σᵢ (Qᵢ + εᵢ) B_{i,n}(t)` (eq. 3)

            * changes the shape as little as possible: minimise `∫ ||S_ε(α(t)) − α(t)||² dt`
              (eqs. 4, 5, 11),
            * stays continuous (eq. 6) and differentiable (eq. 7) at the joints,
            * keeps the start and end velocity (eq. 8),
            * passes through the target points `T_j` at the instants `t_j` (eq. 9); the
              field of vectors is `T_j − α(t_j)`.

            The paper's section V example (Fig. 3): 8 predicted points 2 s apart on a straight
            line (`T_h = 14 s`), `k = 8` quadratic segments with joints midway between the
            points (`τ = 0, 1, 3, …, 13, 14 s`), one target per segment — at the start, at the
            middles of the inner segments and at the end. `fig3_example()` builds it with the
            repulsion of an obstacle just below the line near `t = 8 s`.
            """
        ),
        code(
            """
ex3 = fig3_example()
print(ex3.description)
print("breakpoints τ [s]:  ", ex3.trajectory.breakpoints)
print("target times t_j [s]:", ex3.target_times)
print("field of vectors T_j − α(t_j) [m]:\\n", ex3.vectors)

res3 = deform(ex3.trajectory, ex3.target_times, ex3.targets)   # closed form, D X = b
print(f"cost (eq. 11) = {res3.cost:.4f} m²·s; largest residual per constraint family:")
print({name: f"{value:.1e}" for name, value in res3.residuals.items()})

fig, ax = plt.subplots(figsize=(11, 3.4))
plot_deformation(ex3.trajectory, res3.trajectory, ex3.target_times, ex3.targets, ax=ax,
                 title="Fig. 3: eight concatenated quadratic Bézier curves deformed")
show(fig)
"""
        ),
        md(
            """
            The deformed (dashed) curve passes through every target, joins its segments with
            continuous position and velocity, and leaves the robot's start and end velocities
            untouched. The first vector is zero: the trajectory starts where the robot is.

            ## 3. Fig. 2: a curved trajectory

            The paper's Fig. 2 deforms a curved initial trajectory of eight segments; the
            start and end poses do not change. `fig2_example()` is such a trajectory (an arc
            through 8 points, 2 s apart) with a field of vectors along its normals.
            """
        ),
        code(
            """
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
"""
        ),
        md(
            """
            ## 4. The KKT matrix `D` and its blocks (eqs. 10–12)

            Setting the partial derivatives of the Lagrangian `L = g₁ + r₁ + r₂ + r₃ + r₄`
            (eq. 10) to zero gives the linear system `D X = b` with `X = [ε; λ]` and

            ```
                ⎡ D11  D12  D13  D14 ⎤         ⎡ 0 ⎤
            D = ⎢ D21   0    0    0  ⎥ ,   b = ⎢ v ⎥
                ⎢ D31   0    0    0  ⎥         ⎢ 0 ⎥
                ⎣ D41   0    0    0  ⎦         ⎣ H ⎦
            ```

            * `D11 = 2M`: the Gram matrix of the Bernstein basis, block-diagonal over segments
              (the cost, eq. 11; for `n = 2`, `M_l = h_l/30 [[6,3,1],[3,4,3],[1,3,6]]`);
            * `D21`: the targets (eq. 9) — row `j` holds `B_{i,2}(u_j)` of the target's segment;
            * `D31`: start and end velocity (eq. 8);
            * `D41`: the joints, C0 (eq. 6) and C1 (eq. 7) rows interleaved as in the paper's `H`;
            * `D1j = Dj1ᵀ`; `v` holds the field of vectors, `H` the joint terms (zero for a
              reference that is already C1).

            All coordinates share `D` (here x and y: `b` has two columns). With `n = 2` and one
            target per segment, `q = 6k` per coordinate. `kkt_blocks` returns `D` unscaled, as
            in the paper (the solver itself scales it; see notebook 02).
            """
        ),
        code(
            """
prob3 = DeformationProblem(ex3.trajectory, ex3.target_times, ex3.targets)
blocks = kkt_blocks(prob3)
D, b = blocks["D"], blocks["b"]
k, n = ex3.trajectory.k, ex3.trajectory.degree
N = k * (n + 1)                    # unknowns ε per coordinate
for name in ("D", "D11", "D21", "D31", "D41", "b", "v", "H"):
    print(f"{name:>4}: shape {blocks[name].shape}")
print(f"q = {D.shape[0]} = 6k with k = {k}")
print("one block of D11 = 2 M_l (segment 1, h = 2 s):\\n", blocks["D11"][3:6, 3:6])
"""
        ),
        code(
            """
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
"""
        ),
        md(
            """
            The raw `D` solved directly gives the same `ε` as the library, and the same
            multipliers `λ` (the paper's convention):
            """
        ),
        code(
            """
X = np.linalg.solve(D, b)                     # the paper's X = D⁻¹ b, both coordinates
eps_paper, lam_paper = X[:N], X[N:]
print("max |ε(D⁻¹b) − ε(btd_qp)| =",
      f"{np.abs(eps_paper - res3.displacements.reshape(N, 2)).max():.1e} m")
print("max |λ(D⁻¹b) − λ(btd_qp)| =", f"{np.abs(lam_paper - res3.multipliers).max():.1e}")
"""
        ),
        md(
            """
            ## 5. One target per quadratic segment: `A` is square

            Stack the constraint rows `A = [D21; D31; D41]`. Per coordinate there are
            `3k` unknowns (three control points per segment) and

            `k` targets + `2` end velocities + `2(k − 1)` joint conditions `= 3k` equations.

            So `A` is `3k × 3k`, and here nonsingular: **the constraints alone fix `ε`**,
            `ε = A⁻¹ [v; 0; H]`. The cost (eq. 11) plays no part in `ε` — it only determines
            the multipliers through `2Mε + Aᵀλ = 0`. Replacing `M` by any other positive
            definite matrix changes `λ` but not the trajectory.
            """
        ),
        code(
            """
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
"""
        ),
        md(
            """
            ## 6. More freedom: degree 3, or fewer targets

            The cost matters — and a QP solver has real work — as soon as there are fewer
            conditions than control points. Two ways:

            * **Degree 3** (`traj.elevate(3)`: the same curve, four control points per
              segment): `A` becomes `3k × 4k`, with a null space of dimension `k` per
              coordinate.
            * **Fewer targets**: drop three of the eight targets; segments without a target
              leave one degree of freedom each.

            Every `ε* + N z` (columns of `N` spanning the null space of `A`) satisfies the
            constraints; the cost picks the one of minimum change, characterised by
            `Nᵀ M ε* = 0` (the gradient of the cost is orthogonal to every feasible direction).
            """
        ),
        code(
            """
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
"""
        ),
        code(
            """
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
display(Markdown("\\n".join(rows)))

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
"""
        ),
        md(
            """
            More freedom always lowers the cost, but eq. (11) measures only how far the curve
            moves *at each instant*, not how it bends. With spare control points the
            minimiser pulls the curve back towards the original between targets, so the
            deformation concentrates around each target: the cubic curve still meets all
            eight targets on time, but loops to do so (this field has components along the
            line, and keeping the original timing elsewhere means running back and forth);
            with five targets the curve undershoots where the dropped targets were. This is
            the paper's reason for quadratic segments with one vector each (section III:
            higher degrees "can produce loops or cusps"). Using the freedom well takes more
            than the cost: the curvature and length plugins of notebook 03.

            ## 7. Continuity in the parameter (the paper's `H₁`) versus in time

            The paper writes the C1 condition (eq. 7, its `H₁` term) with the degrees `n` but
            without the durations: it makes the *control legs* equal across a joint,
            `(Q_n − Q_{n−1})^{(l)} = (Q_1 − Q_0)^{(l+1)}` — continuity in `u`. The velocity in
            time is `(n/h_l)(Q_n − Q_{n−1})`, so with unequal durations that leaves a jump.
            The Fig. 3 layout has `h = 1, 2, …, 2, 1 s`: the first and last joints are affected.

            btd-qp imposes C1 in time by default (`continuity="time"`, identical to the paper
            when all durations are equal); `continuity="parametric"` is the paper's literal
            form, for reproduction. The literal form even deforms a zero field: the original,
            which is C1 in time, violates it.
            """
        ),
        code(
            """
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
"""
        ),
        code(
            """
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
"""
        ),
        md(
            """
            The paper's form leaves velocity jumps at `t = 1 s` and `t = 13 s` (the joints
            between segments of 1 s and 2 s): the speed halves or doubles instantly — a robot
            cannot follow that. In time, the speed is continuous everywhere.

            **Next:** notebook 02 solves the same deformation on every installed QP solver and
            looks at timing and conditioning.
            """
        ),
    ]


# ---------------------------------------------------------------------------------------
# 02 — KKT versus QP solvers
# ---------------------------------------------------------------------------------------
def nb02() -> list[nbformat.NotebookNode]:
    return [
        md(
            """
            # 02 — The closed form versus QP solvers

            **What this notebook shows.** One BTD problem solved by the closed form (the
            paper's `D X = b`) and by every installed cvxpy and qpsolvers backend, with each
            solver's deviation from the closed form and its time; the precomputed solution
            map (`DeformationOperator`, the paper's offline `D⁻¹`) against the paper's
            0.23 ms; and what the time unit does to the conditioning of `D` — and why
            btd-qp's results do not depend on it.

            **Run time:** about 10 s on a laptop (most of it cvxpy's problem construction),
            well under a minute on CI's 2-core machine. Timings printed here are from the
            machine that runs the notebook, and vary from run to run.
            """
        ),
        code(
            SETUP
            + """
import btd_qp
from btd_qp import DeformationOperator, DeformationProblem, PiecewiseBezier, cross_check
from btd_qp import deform, kkt_blocks
from btd_qp.examples import fig3_example

methods = btd_qp.available_methods()
print(f"{len(methods)} methods installed:", ", ".join(methods))
"""
        ),
        md(
            """
            ## 1. A problem with freedom

            On the paper's own layout (quadratic segments, one target each) the constraint
            matrix is square (notebook 01, §5): every solver just solves a linear system. To
            give the QP solvers real work, use the Fig. 3 example elevated to degree 3: the
            same curve and targets, but `k` more control points per coordinate than
            conditions, so the cost (eq. 11) decides.

            `cross_check` solves the problem with every method (tight `settings="high"`
            tolerances) and compares each displacement `ε` with the closed form; the
            deviation is the largest difference relative to `max(1, max|ε|)`.
            """
        ),
        code(
            """
ex = fig3_example()
traj = ex.trajectory.elevate(3)
tt, targets = ex.target_times, ex.targets
t0 = time.perf_counter()
report = cross_check(traj, tt, targets)
print(f"cross-check of {len(report.rows)} methods took {time.perf_counter() - t0:.2f} s; "
      f"reference: {report.reference}; all agree: {report.all_agree}")
display(Markdown(report.table()))
"""
        ),
        code(
            """
rows = [r for r in report.rows if r["error"] is None]
names = [r["method"] for r in rows]
floor = 1e-17      # a deviation of exactly 0 (the reference itself) is drawn at this floor
dev = np.array([max(r["deviation"], floor) for r in rows])
tol = np.array([r["tolerance"] for r in rows])
setup_ms = np.array([1e3 * r["setup_time"] for r in rows])
solve_ms = np.array([1e3 * r["solve_time"] for r in rows])
y = np.arange(len(rows))

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 6), sharey=True)
ax0.barh(y, dev, color=["C2" if r["agrees"] else "C3" for r in rows])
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
"""
        ),
        md(
            """
            All methods land within their class's tolerance (interior-point and active-set
            solvers to ~1e-10 or better, first-order ones — OSQP, SCS — looser). The closed
            form is a single factorisation; cvxpy pays for building the problem every call
            (its setup column), qpsolvers much less. The timings are of one run and include
            Python overhead; for repeated solves of one layout the next section is what matters.

            ## 2. The precomputed operator (the paper's offline `D⁻¹`)

            `D` depends only on the degree, the durations, the target instants and the
            options — not on the control points or the targets. So `ε` is a fixed linear map
            of the field of vectors: `DeformationOperator` computes that map once, and a
            deformation is then one small matrix product; many fields batch into one product.
            The paper reports 0.23 ms per deformation (Pentium IV 2.4 GHz, Matlab, `D⁻¹` offline).
            """
        ),
        code(
            """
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
display(Markdown("\\n".join(lines)))
"""
        ),
        md(
            """
            ## 3. The time unit and the conditioning of `D`

            The blocks of `D` carry units: the cost block `2M` scales with the durations `h`
            (seconds), the C1 rows with `n/h` (1/s), the target and C0 rows not at all. Express
            the same problem with every time multiplied by `10^p` (`p = −2 … 3`: from
            centiseconds to kiloseconds) and the raw `D` of `kkt_blocks` — the paper's matrix —
            becomes badly conditioned at both ends.

            btd-qp solves a scaled system instead: the cost is multiplied by `c = 1/mean(h)`
            and each constraint row by `1/max|A_i|` (`layout.cost_scale`, `layout.row_scale`).
            The scaled matrix is the same for every time unit, so the displacements `ε`
            (metres) are too. The QP backends receive the same scaled problem
            (`btd_qp.qp.build_program`).
            """
        ),
        code(
            """
import qpsolvers
import scipy.sparse as sp


def rescaled(trajectory, factor):
    \"\"\"The same trajectory with every time multiplied by ``factor``.\"\"\"
    return PiecewiseBezier(trajectory.control_points, trajectory.breakpoints * factor)


def raw_qp(blocks, solver):
    \"\"\"The unscaled problem min εᵀMε s.t. Aε = rhs, per coordinate, solver defaults.\"\"\"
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
                 "settings.\\n\\n" + "\\n".join(rows)))
"""
        ),
        code(
            """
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
"""
        ),
        md(
            """
            The raw condition number grows by orders of magnitude per decade of time unit away
            from seconds; the scaled one does not move. A dense LU with partial pivoting still
            solves the raw system accurately here — the ill-conditioning is mostly bad row and
            column scaling, which pivoting tolerates — but iterative QP solvers do not: their
            tolerances and step sizes are absolute, so on the raw problem the same solver with
            the same settings returns answers whose error changes by orders of magnitude with
            the unit. Given btd-qp's scaled problem (dashed), each solver returns the same
            displacements in every unit, and `btd_qp.deform` (closed form) agrees to rounding.

            **Next:** notebook 03 adds inequality constraints (curvature, length, …) as plugins.
            """
        ),
    ]


# ---------------------------------------------------------------------------------------
# 03 — Constraint plugins
# ---------------------------------------------------------------------------------------
def nb03() -> list[nbformat.NotebookNode]:
    return [
        md(
            """
            # 03 — Constraint plugins: curvature, length, speed, and your own

            **What this notebook shows.** The paper's future work (section VII) — "other
            constraints like the path length or the curvature for non-holonomic cases" — as
            constraint plugins (package `constraints`). Why they need freedom (on the paper's
            square layout they can only be satisfied or infeasible); how soft targets or
            tolerance balls provide it; curvature, length, speed and acceleration bounds
            binding, with before/after plots and the violations measured on the curves
            (`plugin.violation(trajectory, problem)`, by dense sampling, independent of the
            convex formulation); and a new plugin written in a dozen lines.

            **Run time:** about 5–10 s on a laptop (cvxpy's first compilation is most of it),
            well under a minute on CI's 2-core machine.
            """
        ),
        code(
            SETUP
            + """
import scipy.sparse as sp

from btd_qp import cross_check, deform
from btd_qp.examples import fig3_example
from btd_qp.exceptions import BTDError, InfeasibleError, UnsupportedConstraintError
from btd_qp.plotting import plot_deformation
from btd_qp.plugin import Constraint, ConstraintTerms, LinearRows, discover_constraints
from constraints import (AccelerationBound, CurvatureBound, LengthBound, SoftTargets,
                         TargetTolerance, VelocityBound, curvature_samples)

print("plugins registered under the entry-point group 'btd_qp.constraints':")
for name, cls in discover_constraints().items():
    print(f"  {name:>17} -> {cls.__module__}.{cls.__name__}")
"""
        ),
        md(
            """
            ## 1. On the paper's layout a plugin is satisfied or infeasible

            With quadratic segments and one hard target each, the BTD constraints alone fix
            the deformation (notebook 01, §5). An inequality constraint added to that problem
            cannot change the answer: either the closed-form curve already satisfies it, or
            nothing does. A solver then reports infeasibility, and btd-qp names the plugin
            responsible (it re-solves without each plugin in turn).
            """
        ),
        code(
            """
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
"""
        ),
        md(
            """
            ## 2. Freedom: degree 3 and relaxed targets

            Two plugins relax the targets of eq. (9) instead of constraining the curve:

            * `SoftTargets(weight)` adds `w ||S_ε(α(t_j)) − T_j||²` to the cost (eq. 4) instead
              of imposing the target; still an equality-constrained QP, solved in closed form;
            * `TargetTolerance(radius)` only asks `||S_ε(α(t_j)) − T_j|| ≤ r` (one second-order
              cone per target).

            The running example below: the Fig. 3 targets on the trajectory elevated to degree 3,
            with soft targets (`w = 10 1/s`). Without further constraints this is the looping
            curve of notebook 01 §6, only slightly relaxed — an honest "before".
            """
        ),
        code(
            """
cubic = ex.trajectory.elevate(3)
soft = SoftTargets(10.0)
before = deform(cubic, tt, targets, constraints=[soft])      # closed form (method="kkt")
t_dense = np.linspace(cubic.t0, cubic.tf, 4001)
print(f"before: method {before.method}, cost {before.cost:.3f} m²·s, "
      f"largest target miss {np.linalg.norm(before.trajectory(tt) - targets, axis=1).max():.3f} m")


def miss(res):
    \"\"\"Largest distance between the deformed curve and a target [m].\"\"\"
    return float(np.linalg.norm(res.trajectory(tt) - targets, axis=1).max())


def bounded(*plugins, method="cvxpy:CLARABEL"):
    \"\"\"The running example with extra plugins, and the wall time of the solve.\"\"\"
    t0 = time.perf_counter()
    res = deform(cubic, tt, targets, method, constraints=[soft, *plugins])
    return res, time.perf_counter() - t0
"""
        ),
        md(
            """
            ## 3. Curvature bound

            Curvature is not a convex function of the control points. `CurvatureBound(κ_max)`
            imposes two convex conditions that imply `κ(t) ≤ κ_max` on the whole horizon (the
            proof is in its docstring): per segment, a floor `s` on the speed along a fixed
            direction taken from the reference (linear rows on the velocity control points)
            and a ceiling `κ_max s²` on the acceleration (second-order cones on the
            acceleration control points); then `κ ≤ ||α''||/||α'||² ≤ κ_max`. By the
            convex-hull property, bounds on the hodograph control points hold for the whole
            curve. The surrogate is conservative: the measured curvature ends below the bound.
            """
        ),
        code(
            """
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
"""
        ),
        md(
            """
            ## 4. Length, speed and acceleration bounds

            * `LengthBound(L)`: a Bézier segment is no longer than its control polygon, so
              bounding each polygon edge (a second-order cone per edge, with the budget `L`
              split in proportion to the reference's edges) bounds the arc length.
            * `VelocityBound(v_max)`, `AccelerationBound(a_max)`: `||α'(t)|| ≤ v_max` and
              `||α''(t)|| ≤ a_max` through the hodograph control points (convex hull again).
              These are tight at the segment ends, so the measured violation ends at ≈ 0.

            The reference is a 7 m straight line at 0.5 m/s; the hard-target deformation of
            Fig. 3 is 7.57 m long.
            """
        ),
        code(
            """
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
display(Markdown("\\n".join(rows)))
after = {label: res for label, _, res, _, _ in cases}
"""
        ),
        code(
            """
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
"""
        ),
        md(
            """
            Each bound changes the curve only as much as it must: the length bound pulls the
            far targets in (they are soft), the speed bound flattens the peaks of the speed
            profile to `v_max` exactly. The price is in the last columns of the table: larger
            target misses and a higher cost.

            ## 5. Which solvers can take a plugin

            A plugin declares `kind = "linear"` (rows only: any QP solver) or `"conic"`
            (second-order cones: cvxpy's conic solvers). Several built-ins have a linear
            variant — an inscribed polygon instead of the Euclidean ball, slightly more
            conservative — so QP solvers can take them too. A QP solver asked for a conic plugin
            refuses with an error that says what to use instead.
            """
        ),
        code(
            """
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
"""
        ),
        md(
            """
            ## 6. Writing a plugin

            The whole contract is in `btd_qp/plugin.py` (rules and the built-ins' surrogates:
            `docs/plugins.md`): a `Constraint` subclass with

            * `kind` — `"linear"` or `"conic"`;
            * `terms(ctx)` — the plugin's rows on the stacked unknown `x = ε.ravel()`, built from
              the affine maps the `FormulationContext` offers (`ctx.displacements()`,
              `ctx.control_points()`, `ctx.hodograph(order)`, `ctx.points(times)`,
              `ctx.target_residual()`, each `matrix @ x + offset`);
            * `violation(trajectory, problem)` — the real quantity, measured on the curve
              (`≤ 0` when it holds).

            Example: **bound how far the deformed curve strays from the original.**
            `S_ε(t) − α(t) = Σᵢ B_{i,n}(u) εᵢ` is a convex combination of the displacements of
            the segment's control points (eq. 3; Bernstein polynomials are non-negative and
            sum to one), so `|εᵢ,c| ≤ d` for every control point `i` and coordinate `c` implies
            `||S_ε(t) − α(t)||_∞ ≤ d` at every instant. That is `2·N·d` linear rows:
            """
        ),
        code(
            """
class MaxDeviation(Constraint):
    \"\"\"||S_ε(t) − α(t)||_∞ ≤ d_max for every t (convex hull of the displacements).\"\"\"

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
"""
        ),
        code(
            """
quad = ex.trajectory                                   # back to the paper's degree 2
soft_quad = deform(quad, tt, targets, constraints=[soft])
dev = MaxDeviation(0.6)
kept = deform(quad, tt, targets, "qpsolvers:osqp", constraints=[soft, dev])
print("max deviation − d_max [m]: "
      f"before {dev.violation(soft_quad.trajectory, soft_quad.problem):.3f}, "
      f"after {dev.violation(kept.trajectory, kept.problem):.3f}")

report = cross_check(quad, tt, targets, constraints=[soft, dev])
ok = [r for r in report.rows if r["error"] is None]
print(f"cross-check against {report.reference}: {len(ok)} solvers ran, all agree: "
      f"{report.all_agree}; largest deviation {max(r['deviation'] for r in ok):.1e} "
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
"""
        ),
        md(
            """
            To make the plugin discoverable by name, register it in your package's
            `pyproject.toml` under the entry-point group `btd_qp.constraints`
            (`[project.entry-points."btd_qp.constraints"] max_deviation = "my_pkg:MaxDeviation"`);
            `discover_constraints()` then lists it next to the built-ins. A plugin whose matrix
            *shapes* depend only on the layout (as here) also works on the real-time path,
            `btd_qp.compiled.CompiledDeformation`, which compiles the problem once and
            re-solves it with new targets.

            **Next:** notebook 04 puts BTD in the planning loop of section V–VI.
            """
        ),
    ]


# ---------------------------------------------------------------------------------------
# 04 — PFP-BTD simulation
# ---------------------------------------------------------------------------------------
ELLIPSE_HELPER = """

def ellipse(ax, centre, cov, k_sigma=2.0, **style):
    \"\"\"Draw the k-sigma ellipse of a 2×2 position covariance [m²] around ``centre`` [m].\"\"\"
    from matplotlib.patches import Ellipse

    values, vectors = np.linalg.eigh(cov)
    angle = np.degrees(np.arctan2(vectors[1, -1], vectors[0, -1]))
    width, height = 2 * k_sigma * np.sqrt(np.maximum(values[::-1], 0.0))
    ax.add_patch(Ellipse(centre, width, height, angle=angle, fill=False, **style))
"""


def nb04() -> list[nbformat.NotebookNode]:
    return [
        md(
            """
            # 04 — PFP-BTD: prediction, fields, one planner cycle, the simulation

            **What this notebook shows.** The planner of sections IV–V and the simulation of
            section VI: the particle model and the multi-rate Kalman filter (eqs. 13–15) with
            growing uncertainty; prediction over the horizon with uncertainty ellipses; the
            attractive and repulsive fields; one BTD-PFP planning cycle next to the plain PFP
            prediction; then the full simulation in a room with five moving obstacles and two
            goals, with Fig. 4-style snapshots, an animation (a GIF written by this notebook
            into a temporary folder), and the metrics of BTD-PFP against the baselines.

            **Run time:** about 20–30 s on a laptop (half of it drawing the animation), under
            two minutes on CI's 2-core machine. Every simulation is capped by a time limit.

            The paper's potentials are in its reference [25], which is unavailable; btd-qp uses
            the PD-like attractive force and Khatib's FIRAS repulsion with radii and k-sigma
            uncertainty (`docs/pfp.md`).
            """
        ),
        code(
            SETUP
            + ELLIPSE_HELPER
            + """
from btd_qp.pfp import (BTDPFPPlanner, HorizonPredictor, MultiRateKalmanFilter, ObjectEstimate,
                        PFPConfig, PFPPlanner, attractive_force, firas_magnitude,
                        particle_model, plot_plan, repulsive_force, white_noise_acceleration)

cfg = PFPConfig()          # the paper's T = 2 s, T_h = 14 s; documented gains (docs/pfp.md)
print(f"T = {cfg.period} s, T_h = {cfg.horizon} s, m = {cfg.num_points} predicted points")
"""
        ),
        md(
            """
            ## 1. Particle model and multi-rate Kalman filter (eqs. 13–15)

            Robot and obstacles are particles: state `[x, y, vx, vy]`, input the acceleration,
            period `T` (eq. 13, in state-space form eq. 14). The multi-rate Kalman filter
            (eq. 15) predicts every period and corrects only when a measurement arrived — the
            paper's switch `Δ_j` is `z=None` here. Below, an obstacle tracked at `dt = 0.1 s`
            by a 2 Hz sensor that drops a third of its readings and is blind from 6 to 9 s.
            """
        ),
        code(
            """
A, B, C = particle_model(2.0)
print("eq. (13) with T = 2 s:\\nA =\\n", A, "\\nB =\\n", B, "\\nC =\\n", C)

dt, duration = 0.1, 12.0
rng = np.random.default_rng(4)
steps = round(duration / dt)
Ad, Bd, Cd = particle_model(dt)
truth = np.zeros((steps + 1, 4))
truth[0] = [1.0, 1.0, 0.6, 0.3]
for j in range(steps):                                   # a gently manoeuvring obstacle
    truth[j + 1] = Ad @ truth[j] + Bd @ rng.normal(scale=0.05, size=2)
times = np.arange(steps + 1) * dt
sigma_z = 0.10                                           # measurement noise [m]
arrives = (np.arange(steps + 1) % 5 == 0) & (rng.random(steps + 1) > 1 / 3)   # 2 Hz, dropouts
arrives[(times > 6.0) & (times < 9.0)] = False           # occlusion
arrives[0] = True
z = truth[:, :2] + rng.normal(scale=sigma_z, size=(steps + 1, 2))

kf = MultiRateKalmanFilter(Ad, Bd, Cd, Q=white_noise_acceleration(dt, 5e-3),
                           R=sigma_z**2 * np.eye(2), x0=[*z[0], 0.0, 0.0],
                           P0=np.diag([sigma_z**2, sigma_z**2, 1.0, 1.0]))
est, cov = [kf.x.copy()], [kf.P[:2, :2].copy()]
for j in range(1, steps + 1):
    kf.step(u=None, z=z[j] if arrives[j] else None)     # z=None: Δ_j = 0, no correction
    est.append(kf.x.copy())
    cov.append(kf.P[:2, :2].copy())
est, cov = np.array(est), np.array(cov)
sigma = np.sqrt(np.linalg.eigvalsh(cov)[:, -1])          # largest position std [m]
print(f"{arrives.sum()} measurements in {duration:g} s; final errors: position "
      f"{np.linalg.norm(est[-1, :2] - truth[-1, :2]):.3f} m, velocity "
      f"{np.linalg.norm(est[-1, 2:] - truth[-1, 2:]):.3f} m/s")

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4))
ax0.plot(truth[:, 0], truth[:, 1], color="0.3", lw=2, label="true track")
ax0.plot(z[arrives, 0], z[arrives, 1], "x", color="C3", ms=5, label="measurements")
ax0.plot(est[:, 0], est[:, 1], color="C0", lw=1.5, label="Kalman estimate")
for j in range(0, steps + 1, 10):
    ellipse(ax0, est[j, :2], cov[j], color="C0", lw=0.8)
ax0.plot([], [], color="C0", lw=0.8, label="2σ ellipse, every second")
ax0.set(xlabel="x [m]", ylabel="y [m]", title="Tracking an obstacle at 2 Hz with dropouts")
ax0.set_aspect("equal", adjustable="datalim")
ax0.legend(fontsize=8)
ax0.grid(alpha=0.3)
ax1.plot(times, sigma, color="C0", lw=2, label="position σ of the estimate (largest axis)")
ax1.plot(times[arrives], np.full(arrives.sum(), 0.005), "|", color="C3", ms=12,
         label="a measurement arrived")
ax1.axvspan(6.0, 9.0, color="0.9", label="occlusion")
ax1.axhline(sigma_z, color="C3", ls=":", label=f"sensor σ = {sigma_z} m")
ax1.set(xlabel="time t [s]", ylabel="σ [m]", title="Uncertainty grows between measurements")
ax1.legend(fontsize=8)
ax1.grid(alpha=0.3)
show(fig)
"""
        ),
        md(
            """
            ## 2. Prediction over the horizon

            PFP predicts every object over `T_h = 14 s` at `T = 2 s` with `Δ = 0` (no future
            measurements): the obstacles with no input (constant velocity), the robot driven by
            its attractive force `F_att = −k_p (p − g) − k_v v` as the input of eq. (15). The
            covariances grow along the horizon — far-future obstacles occupy more room.
            `HorizonPredictor` precomputes the matrix powers, so predicting all obstacles is
            two batched products.
            """
        ),
        code(
            """
goal = np.array([14.0, 0.0])
robot = ObjectEstimate(x=[0.0, 0.0, 0.5, 0.0], P=1e-3 * np.eye(4), radius=cfg.robot_radius)
obstacles = [
    ObjectEstimate(x=[7.5, -4.0, 0.0, 0.55], P=np.diag([0.01, 0.01, 0.004, 0.004]), radius=0.6),
    ObjectEstimate(x=[12.0, 2.5, -0.3, -0.1], P=np.diag([0.01, 0.01, 0.004, 0.004]), radius=0.5),
]
predictor = HorizonPredictor(cfg)
obs_pos, obs_cov = predictor.obstacles(np.array([o.x for o in obstacles]),
                                       np.array([o.P for o in obstacles]))
rob_states, rob_cov, f_att = predictor.robot(robot.x, robot.P, goal)
t_pred = cfg.relative_times()
print("predicted instants [s]:", t_pred)
print("robot start points S_j [m]:\\n", rob_states[:, :2])
print("obstacle 0: 2σ radius along the horizon [m]:",
      (2 * np.sqrt(np.linalg.eigvalsh(obs_cov[0])[:, -1])).round(2))

fig, ax = plt.subplots(figsize=(11, 5))
for i, o in enumerate(obstacles):
    ax.plot(obs_pos[i, :, 0], obs_pos[i, :, 1], ".-", color="C1", lw=0.8)
    for j in range(cfg.num_points):
        ellipse(ax, obs_pos[i, j], obs_cov[i, j], color="C1", lw=0.8, alpha=0.9 - 0.1 * j)
        ax.annotate(f"{t_pred[j]:g} s", obs_pos[i, j], fontsize=6, color="C1",
                    xytext=(3, 3), textcoords="offset points")
    ax.add_patch(plt.Circle(o.position, o.radius, color="gold", ec="C1", zorder=3))
ax.plot(rob_states[:, 0], rob_states[:, 1], "o-", color="C0", ms=4,
        label="robot prediction S_j (attractive input)")
for j in range(cfg.num_points):
    ellipse(ax, rob_states[j, :2], rob_cov[j], color="C0", lw=0.8)
ax.quiver(rob_states[:, 0], rob_states[:, 1], f_att[:, 0], f_att[:, 1], color="C2",
          angles="xy", scale_units="xy", scale=0.25, width=0.003, label="F_att [N] (×4 m/N)")
ax.plot(*goal, "k*", ms=14, label="goal")
ax.plot([], [], color="C1", lw=0.8, label="obstacles: 2σ ellipses of the prediction")
ax.set(xlabel="x [m]", ylabel="y [m]", title="Prediction over T_h = 14 s with growing uncertainty")
ax.set_aspect("equal", adjustable="datalim")
ax.legend(fontsize=8, loc="lower left")
ax.grid(alpha=0.3)
show(fig)
"""
        ),
        md(
            """
            ## 3. The repulsive field with volume and uncertainty

            FIRAS (Khatib 1986): `|F| = η (1/ρ − 1/ρ₀) ρ⁻²` for a clearance `ρ ≤ ρ₀`, zero beyond,
            saturated at `F_max` (it grows like `ρ⁻³`). The clearance subtracts both radii and
            `k_σ` standard deviations of both objects' predicted positions:
            `ρ = |p_r − p_o| − r_r − r_o − k_σ(σ_r + σ_o)`. So the same obstacle repels from
            farther away at the end of the horizon than now.
            """
        ),
        code(
            """
rho = np.linspace(-0.2, 2.5, 400)
mag = firas_magnitude(rho, cfg.repulsive_gain, cfg.influence_distance, cfg.max_repulsive_force)

instants = (0, 3, cfg.num_points - 1)                   # now, 6 s ahead, the horizon's end
maps = {}
for j in instants:
    cx, cy = obs_pos[0, j]
    xs, ys = np.meshgrid(np.linspace(cx - 6, cx + 6, 121), np.linspace(cy - 6, cy + 6, 121))
    grid = np.c_[xs.ravel(), ys.ravel()]
    n_grid = len(grid)
    force = repulsive_force(
        grid, np.broadcast_to(obs_pos[0, j], grid.shape)[None], [obstacles[0].radius],
        gain=cfg.repulsive_gain, influence_distance=cfg.influence_distance,
        max_force=cfg.max_repulsive_force, robot_radius=cfg.robot_radius,
        robot_cov=np.broadcast_to(rob_cov[j], (n_grid, 2, 2)),
        obstacle_cov=np.broadcast_to(obs_cov[0, j], (n_grid, 2, 2))[None], k_sigma=cfg.k_sigma)
    maps[j] = (xs, ys, np.linalg.norm(force, axis=1).reshape(xs.shape))

fig, axes = plt.subplots(1, 4, figsize=(17, 4.2), layout="constrained")
axes[0].plot(rho, mag, lw=2)
axes[0].axvline(cfg.influence_distance, color="0.5", ls="--",
                label=f"ρ₀ = {cfg.influence_distance} m")
axes[0].axhline(cfg.max_repulsive_force, color="C3", ls=":",
                label=f"F_max = {cfg.max_repulsive_force} N")
axes[0].set(xlabel="clearance ρ [m]", ylabel="|F_rep| [N]", title="FIRAS with saturation")
axes[0].legend(fontsize=8)
axes[0].grid(alpha=0.3)
for ax, j in zip(axes[1:], instants):
    xs, ys, field = maps[j]
    im = ax.pcolormesh(xs, ys, field, vmin=0, vmax=cfg.max_repulsive_force, cmap="magma_r",
                       shading="auto")
    ax.add_patch(plt.Circle(obs_pos[0, j], obstacles[0].radius, color="gold", ec="C1"))
    ax.set(xlabel="x [m]", ylabel="y [m]", aspect="equal",
           title=f"|F_rep| of obstacle 0, t = {t_pred[j]:g} s")
fig.colorbar(im, ax=axes[1:], label="|F_rep| on the robot's centre [N]", shrink=0.9)
show(fig)
"""
        ),
        md(
            """
            ## 4. One planning cycle: PFP and BTD-PFP (section V)

            * **PFP** predicts the robot with attractive *and* repulsive forces as the input;
              its path is the polyline through the predicted points.
            * **BTD-PFP** predicts with the attractive force only (the start points `S_j`),
              turns the repulsive forces at the predicted points into displacements through the
              particle model (`Δ_j = ½ (F_j/m) T²`, `Δ_0 = 0`: the robot is where it is), and
              deforms the Bézier trajectory on `S_j` through the targets `T_j = S_j + Δ_j` —
              the Fig. 3 layout, with the `DeformationOperator` built once in the constructor.
            """
        ),
        code(
            """
btd_planner = BTDPFPPlanner(cfg)
plan = btd_planner.plan(0.0, robot, obstacles, goal)
pfp_plan = PFPPlanner(cfg).plan(0.0, robot, obstacles, goal)
print(btd_planner.operator)
print("field of vectors Δ_j = T_j − S_j [m]:\\n", plan.displacements)

cycle = [btd_planner.plan(0.0, robot, obstacles, goal).cycle_time for _ in range(300)]
print(f"BTD-PFP cycle (prediction, fields, deformation): median {1e3 * np.median(cycle):.3f} ms "
      "(the paper: 11 ms mean in Matlab)")

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(14, 4.6))
plot_plan(plan, ax=ax0)
plot_plan(pfp_plan, ax=ax1)
show(fig)
"""
        ),
        md(
            """
            BTD-PFP bends its smooth trajectory around the crossing obstacle's predicted
            positions and comes back; the pure PFP prediction is pushed by the same forces but
            its path is a polyline with corners at the predicted points.

            ## 5. The simulation of section VI

            `btd_qp.sim` is the paper's test: a 20 m × 20 m room, five obstacles bouncing off
            the walls like pool balls, a robot that must reach goal 1 and then goal 2. Sensors
            are multi-rate and lossy; every object is tracked by a Kalman filter; the planner
            runs every control period (`dt = 0.1 s`) on the estimates, and the robot follows
            the planned trajectory for one period. A run stops when the last goal is reached,
            at the first collision, or at the time limit.
            """
        ),
        code(
            """
from btd_qp.sim.loop import (SIMULATION_PFP_SETTINGS, SimulationConfig, make_planner, simulate,
                            simulation_pfp_config)
from btd_qp.sim.render import animate, snapshot_sheet
from btd_qp.sim.world import default_scenario

scenario = default_scenario()
sim_pfp = simulation_pfp_config(scenario.robot_radius)     # shared by all three planners
print("planner settings of the simulation (the paper's / library defaults in brackets):")
for name in SIMULATION_PFP_SETTINGS:
    print(f"  {name:>20} = {getattr(sim_pfp, name)!s:>5}   [{getattr(cfg, name)}]")
sim_config = SimulationConfig(time_limit=40.0)
t0 = time.perf_counter()
run = simulate(scenario, make_planner("btd-pfp", sim_pfp), config=sim_config, seed=0)
m = run.metrics()
print(f"simulated {run.duration:.1f} s in {time.perf_counter() - t0:.2f} s wall time; "
      f"end: {m.end_reason}; goals reached {m.goals_reached}/{m.n_goals} at [{m.goal_times}] s")
print(f"minimum clearance to any obstacle {m.min_clearance:.2f} m, to the walls "
      f"{m.min_wall_clearance:.2f} m; path {m.path_length:.1f} m; "
      f"mean planner cycle {1e3 * m.cycle_time_mean:.2f} ms")
"""
        ),
        md(
            """
            The simulation gives all three planners the same settings, which differ from the
            paper's example (printed above, `btd_qp.sim.loop.SIMULATION_PFP_SETTINGS`; the
            measurements behind them are in `docs/simulation.md`, §4). The
            predicted points are much closer together than the paper's 2 s, because the field
            is evaluated only at the predicted instants: 2 s apart they lie 3–5 m of relative
            motion apart, and an obstacle crossing between two of them is never seen. The
            repulsion's saturation is the avoidance acceleration (`m = 1 kg`), since a target
            moves by `½ (F/m) T²`; the attractive field is faster and saturated so that the
            run takes about the paper's 25 s. BTD itself is the paper's: quadratic segments,
            one target per predicted point, the operator built once.

            The snapshots below are the Fig. 4 layout: the room on the left, a detail around
            the robot on the right, at the strongest avoidance manoeuvre and other instants.
            """
        ),
        code(
            """
sheet = snapshot_sheet(run, OUT / "snapshots.png", count=3, dpi=70)
print("Fig. 4-style snapshots (left: the room; right: detail around the robot):", sheet.name)
display(Image(filename=str(sheet)))
"""
        ),
        code(
            """
t0 = time.perf_counter()
gif = animate(run, OUT / "btd-pfp.gif", fps=8, stride=10, dpi=55)
print(f"animation written in {time.perf_counter() - t0:.1f} s: {gif} "
      f"({gif.stat().st_size / 1e6:.1f} MB, every 10th control period, 8 frames/s)")
display(Image(filename=str(gif)))
"""
        ),
        md(
            """
            ## 6. BTD-PFP against the baselines

            The same scenario, the same sensor noise (seed), three planners sharing the same
            gains: BTD-PFP (the paper), PFP without BTD, and Khatib's reactive potential field
            (no prediction). Metrics of the executed path: success (every goal, no collision),
            minimum clearance, path length, maximum curvature, RMS jerk, and the planner's
            cycle time (wall clock on this machine).
            """
        ),
        code(
            """
runs = {"btd-pfp": run}
for name in ("pfp", "khatib"):
    runs[name] = simulate(scenario, make_planner(name, sim_pfp), config=sim_config, seed=0)
metrics = {name: r.metrics() for name, r in runs.items()}
rows = ["| planner | success | goals | end | min clearance [m] | path [m] | "
        "max curvature [1/m] | RMS jerk [m/s³] | cycle mean [ms] |",
        "|---|:---:|---:|---|---:|---:|---:|---:|---:|"]
for name, mt in metrics.items():
    rows.append(f"| {name} | {'yes' if mt.success else 'no'} | {mt.goals_reached}/{mt.n_goals} "
                f"| {mt.end_reason} | {mt.min_clearance:.2f} | {mt.path_length:.1f} "
                f"| {mt.max_curvature:.2f} | {mt.rms_jerk:.3f} | {1e3 * mt.cycle_time_mean:.2f} |")
display(Markdown("\\n".join(rows)))
ranking = {
    "largest minimum clearance": max(metrics, key=lambda n: metrics[n].min_clearance),
    "lowest maximum curvature": min(metrics, key=lambda n: metrics[n].max_curvature),
    "lowest RMS jerk": min(metrics, key=lambda n: metrics[n].rms_jerk),
    "shortest path": min(metrics, key=lambda n: metrics[n].path_length),
}
print("in this run: " + "; ".join(f"{what}: {who}" for what, who in ranking.items()))

fig, axes = plt.subplots(1, 2, figsize=(13, 5.5))
ax = axes[0]
ax.add_patch(plt.Rectangle((0, 0), scenario.width, scenario.height, fill=False, lw=2))
for i, (name, r) in enumerate(runs.items()):
    ax.plot(r.robot_path[:, 0], r.robot_path[:, 1], color=f"C{i}", lw=1.8, label=name)
for g_i, g in enumerate(scenario.goals):
    ax.plot(*g, "*", ms=16, color="purple")
    ax.annotate(f"goal {g_i + 1}", g, xytext=(6, 6), textcoords="offset points")
ax.plot(*scenario.robot_start, "ko", label="start")
ax.set(xlabel="x [m]", ylabel="y [m]", aspect="equal", title="Executed paths, same scenario")
ax.legend(fontsize=8)
ax.grid(alpha=0.3)
ax = axes[1]
for i, (name, r) in enumerate(runs.items()):
    ax.plot(r.times, r.gaps, color=f"C{i}", lw=1.5, label=name)
ax.axhline(0.0, color="k", lw=1)
ax.set(xlabel="time t [s]", ylabel="gap to the nearest obstacle [m]",
       title="Clearance over time (0 = contact)", ylim=(-0.2, 6))
ax.legend(fontsize=8)
ax.grid(alpha=0.3)
show(fig)
"""
        ),
        md(
            """
            One scenario is one sample. A small Monte Carlo batch — random scenarios drawn
            from seeds, every planner on the same scenario with the same sensor noise (paired
            runs) — gives rates with 95 % Wilson intervals and means with Student-t intervals.
            Eight scenarios keep this notebook fast, so the intervals are wide;
            `btd-qp montecarlo` runs hundreds, in parallel.
            """
        ),
        code(
            """
from btd_qp.sim.montecarlo import MonteCarloConfig, run_montecarlo

batch = run_montecarlo(MonteCarloConfig(runs=8, base_seed=0, simulation=sim_config))
display(Markdown(batch.summary_markdown()))

summaries = batch.summaries()
names = [s.planner for s in summaries]
fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
panels = (
    ("success_rate", "success_ci", 100.0, "success rate [%]", "Success: all goals, no contact"),
    ("min_clearance_mean", "min_clearance_ci", 1.0, "min clearance, mean [m]", "Clearance"),
    ("rms_jerk_mean", "rms_jerk_ci", 1.0, "RMS jerk, mean [m/s³]", "Smoothness"),
)
for ax, (value, interval, scale, label, title) in zip(axes, panels):
    y = np.array([getattr(s, value) for s in summaries]) * scale
    lo, hi = (np.array([getattr(s, interval)[i] for s in summaries]) * scale for i in (0, 1))
    ax.bar(names, y, color=["C0", "C1", "C2"][: len(names)], alpha=0.8)
    ax.errorbar(names, y, yerr=[y - lo, hi - y], fmt="none", ecolor="k", capsize=5)
    ax.set(ylabel=label, xlabel="planner", title=f"{title} (bars: 95 % CI)")
    ax.grid(axis="y", alpha=0.3)
fig.suptitle(f"Monte Carlo: {batch.config.runs} random scenarios per planner, "
             f"{batch.elapsed:.1f} s", fontsize=11, y=1.04)
show(fig)
"""
        ),
        md(
            """
            **Reading.** The three planners share gains and sensors, so the differences come
            from how each turns the field into motion. PFP integrates the repulsion into its
            prediction and follows the polyline through the predicted points, whose corners
            show up as jerk; BTD-PFP follows a C1 Bézier trajectory through the same kind of
            points, so its jerk is consistently lower than PFP's (the paired comparison above
            counts the runs). Khatib's field reacts only to the present and is smooth too, but
            without prediction it tends to pass closer to the obstacles. The planner cycle of
            BTD-PFP stays well under a millisecond (the paper: 11 ms per cycle in Matlab,
            "appropriate for real-time performance"). The rankings printed above are for this
            run; a batch of eight scenarios supports no firm ranking: read the intervals, not
            the means, and use `btd-qp montecarlo` for a real sample.

            **Next:** notebook 05 compares the solvers behind the deformation step.
            """
        ),
    ]


# ---------------------------------------------------------------------------------------
# 05 — Solver comparison
# ---------------------------------------------------------------------------------------
def nb05() -> list[nbformat.NotebookNode]:
    return [
        md(
            """
            # 05 — Solver comparison: which method for which BTD problem

            **What this notebook shows.** A small grid of the solver comparison
            (`btd_qp.compare`, the library behind `btd-qp compare`): four problem families —
            the paper's square problem, a problem with freedom where the cost decides, one with
            linear inequalities, one with second-order cones — at three sizes, solved by the
            closed form, the precomputed operator, cvxpy, qpsolvers and the compiled re-solve
            path; time against size and accuracy against time; the effect of the solver
            settings; and a reading of the results.

            **Run time:** about 25–30 s on a laptop, under two minutes on CI's 2-core machine
            (the grid is deliberately tiny; `btd-qp compare` runs the full one, up to
            `k = 1024`). Timings are measured on the machine that runs the notebook and vary
            from run to run; the accuracies are deterministic.
            """
        ),
        code(
            SETUP
            + """
from btd_qp.compare import (FAMILIES, comparison_methods, make_problem, markdown_summary,
                            run_comparison, write_report)
from btd_qp.compare.sweep import WARM_MEANING
from btd_qp.solve import TOLERANCES
"""
        ),
        md(
            """
            ## 1. The problem families

            Each problem is a pure function of `(family, k, seed)`. The ground truth is the
            closed form for the equality-only families and CLARABEL at tight settings for the
            others. Bounds are placed between what the reference trajectory needs (so `ε = 0`
            is feasible) and what the unconstrained solution needs (so they bind).
            """
        ),
        code(
            """
rows = ["| family | description | unknowns | equalities | inequalities | cones |",
        "|---|---|---:|---:|---:|---:|"]
for name, family in FAMILIES.items():
    program = make_problem(name, 12, seed=0).program()
    n_cones = sum(c.count for c in program.cones)
    rows.append(f"| {name} | {family.description} | {program.n_vars} | {program.A.shape[0]} "
                f"| {program.G.shape[0]} | {n_cones} |")
display(Markdown("Sizes at k = 12:\\n\\n" + "\\n".join(rows)))
print("accuracy tolerance per solver class (relative to max(1, max|ε|)):", TOLERANCES)
"""
        ),
        md(
            """
            ## 2. The grid

            Eight methods, chosen to span the interfaces (skipped if not installed): the closed
            form (`kkt`), the precomputed solution map (`operator`), cvxpy with an interior-point
            and a first-order solver, qpsolvers with an interior-point, a first-order and a
            proximal solver, and the compiled path that sets a solver up once and re-solves
            with new data (`compiled:direct:clarabel`). Every combination is solved cold and
            warm; the timing pass repeats each three times (medians) with one BLAS thread
            (small dense factorisations only get slower with more threads on a busy machine).
            `docs/solver-comparison.md` describes the measurement in full.
            """
        ),
        code(
            """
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
"""
        ),
        md(
            """
            ## 3. Time against size, accuracy against time

            Left: median cold time (setup + solve) against the number of segments, one panel
            per family; a missing point means the method cannot take the problem or its answer
            was rejected. Right: every accepted answer's deviation from the ground truth
            against its time (bigger markers: larger `k`; dashed: the tolerances of the solver
            classes).
            """
        ),
        code(
            """
display(Image(filename=str(paths["time_vs_k_default"])))
"""
        ),
        code(
            """
display(Image(filename=str(paths["accuracy_vs_time_default"])))
"""
        ),
        md(
            """
            What a real-time loop pays per replanning cycle is the warm re-solve: the same
            layout, new data.
            """
        ),
        code(
            """
display(Image(filename=str(paths["time_vs_k_warm_default"])))
"""
        ),
        md(
            """
            The summary the comparison writes (`summary.md`): the headline table at the largest
            size, then one table per family (cold times per `k`, the warm re-solve, iterations,
            the worst deviation). `‡` marks an accepted answer outside its class's tolerance.
            """
        ),
        code(
            """
text = markdown_summary(result)
sections = text.split("\\n## ")
keep = [s for s in sections[1:] if not s.startswith("What warm start means")]
display(Markdown("## " + "\\n\\n## ".join(keep)))
"""
        ),
        md(
            """
            ## 4. What the settings change

            `settings="default"` leaves each solver at its own defaults; `"high"` is btd-qp's
            tight preset (the one `btd_qp.deform` uses). On the linear family the first-order
            and proximal solvers are the ones that need it:
            """
        ),
        code(
            """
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
display(Markdown("\\n".join(rows)))
"""
        ),
        md(
            """
            ## 5. A reading

            The numbers below are computed from this run; the reading after them is what holds
            across runs (accuracies are deterministic, timings are not).
            """
        ),
        code(
            """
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
display(Markdown("\\n".join(lines)))
"""
        ),
        md(
            """
            * **The paper's problem (`square`) and problems without inequalities (`freedom`)
              belong to the closed form.** `kkt` and `operator` are exact to rounding; a QP
              solver only adds overhead and (first-order ones) error. For a fixed layout the
              precomputed operator is the fastest re-solve of all: one matrix product, the
              paper's offline `D⁻¹`.
            * **Inequalities need a QP solver, cones a conic one.** The closed form and the
              operator are `n/a` on `linear` and `conic`; every QP solver takes `linear`; only
              CLARABEL (through cvxpy or the compiled path) takes `conic`.
            * **Solver defaults are not BTD's tolerances.** At their own defaults OSQP and
              ProxQP (through qpsolvers) stop early: their answers miss by orders of magnitude
              more than the tolerance, or are rejected by btd-qp's feasibility check, on the
              inequality family and even on the square one (cvxpy passes OSQP tighter
              defaults, `eps = 1e-5` with polishing, hence its better accuracy). Interior-point
              CLARABEL lands near the edge of its class's tolerance once inequalities or cones
              are present. The `high` preset — what `btd_qp.deform` uses unless told otherwise
              — brings them within tolerance (§4), at the cost of iterations.
            * **Setup dominates at these sizes.** A cold cvxpy solve is mostly building and
              canonicalising the problem: a warm re-solve of the same cvxpy problem is several
              times faster. qpsolvers has little setup but rebuilds the solver's matrices on
              every call. In a real-time loop (BTD-PFP replans every control period with the
              same layout) build once and re-solve: the `operator` without plugins,
              `CompiledDeformation` (`compiled:*`) with them.
            * Single runs on a shared machine are noisy; `btd-qp compare` (more sizes, seeds and
              repeats, a serial timing pass) is the tool for numbers to quote.
            """
        ),
    ]


NOTEBOOKS: dict[str, Callable[[], list[nbformat.NotebookNode]]] = {
    "01_btd_basics": nb01,
    "02_kkt_vs_qp_solvers": nb02,
    "03_constraint_plugins": nb03,
    "04_pfp_btd_simulation": nb04,
    "05_solver_comparison": nb05,
}


def build(name: str) -> nbformat.NotebookNode:
    """The notebook ``name`` without outputs, with stable cell ids (clean diffs)."""
    cells = NOTEBOOKS[name]()
    for i, cell in enumerate(cells):
        cell["id"] = f"{name[:2]}-{i:02d}"
    nb = new_notebook(
        cells=cells,
        metadata={"kernelspec": KERNELSPEC, "language_info": {"name": "python"}},
    )
    nbformat.validate(nb)
    return nb


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("only", nargs="*", help="prefixes of the notebooks to write")
    parser.add_argument(
        "--check", action="store_true", help="compare with the files instead of writing them"
    )
    args = parser.parse_args(argv)
    names = [n for n in NOTEBOOKS if not args.only or any(n.startswith(p) for p in args.only)]
    stale = []
    for name in names:
        path = HERE / f"{name}.ipynb"
        text = nbformat.writes(build(name)) + "\n"
        if args.check:
            if not path.exists() or path.read_text(encoding="utf-8") != text:
                stale.append(path.name)
        else:
            path.write_text(text, encoding="utf-8")
            print(f"wrote {path.relative_to(HERE.parent)}")
    if stale:
        print("out of date (run notebooks/build_notebooks.py):", ", ".join(stale))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
