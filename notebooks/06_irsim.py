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
# # 06 — BTD-PFP in IR-SIM: an independent simulator judges the planner
#
# **What this notebook shows.** The project's planners driving robot 0 of
# [IR-SIM](https://github.com/hanruihua/ir-sim) worlds (YAML files IR-SIM reads itself):
# what the adapter gives the planner (Kalman estimates from IR-SIM's object states, walls and
# pillars as tangent discs), one BTD-PFP run in each bundled world with IR-SIM's own collision
# and arrival flags as the judge, the Kalman estimates against IR-SIM's true states, every
# planner — BTD-PFP, PFP, Khatib and IR-SIM's own RVO and SFM behaviours — on the same seed,
# an animation drawn by IR-SIM's renderer, and a small paired batch with Wilson intervals.
#
# **Run time:** about 30–60 s on a laptop, well under two minutes on CI's 2-core machine.
# Everything it writes goes to a temporary folder. The full 20-seed table is in
# `docs/irsim.md` (`btd-qp irsim WORLD --runs 20 --jitter 0.5`).

# %%
import io
import tempfile
import time
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, Markdown, display

from btd_qp.irsim import StaticShapes, bundled_worlds, load_world, run_world
from btd_qp.irsim.adapter import IRSIM_PFP_SETTINGS
from btd_qp.irsim.batch import IRSimBatchConfig, run_batch

matplotlib.use("Agg")
np.set_printoptions(precision=3, suppress=True, linewidth=110)
# Every file this notebook writes goes into OUT, a temporary folder removed when the kernel
# stops (or when this cell runs again): nothing is left behind.
_OUT = tempfile.TemporaryDirectory(prefix="btd-qp-notebook-")
OUT = Path(_OUT.name)
T0 = time.perf_counter()


def show(fig):
    """Display a figure as a PNG and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    display(Image(buf.getvalue()))


# %% [markdown]
# ## The bundled worlds
#
# Three IR-SIM world files ship with btd-qp (package data); `load_world` checks a file before
# IR-SIM sees it and names a bundled world without its path.

# %%
for name, path in bundled_worlds().items():
    w = load_world(name)
    print(f"{name:9s} robot 0: {w.robot_kinematics:4s} step {w.step_time:.2f} s, "
          f"limit {w.time_limit:.0f} s — {w.description}")

# %% [markdown]
# ## What the planner sees of a wall or a pillar
#
# The planners know obstacles only as discs. A static polygon or line string is given to
# them, every cycle, as a disc that touches the shape's closest point to the robot's estimate
# (so the repulsion at the robot is the true shape's) and lies behind it: a convex polygon
# with its circumscribed radius, each wall segment with half its length. Below, the discs a
# pillar and an L-shaped wall produce for three robot positions.

# %%
import shapely  # noqa: E402

pillar = shapely.Polygon([(3, 1), (4, 1), (4, 2), (3, 2)])
wall = shapely.LineString([(0, 4), (6, 4), (6, 7)])
shapes = StaticShapes([("pillar", pillar), ("wall", wall)])
fig, ax = plt.subplots(figsize=(6, 4.5))
ax.fill(*pillar.exterior.xy, color="0.4")
ax.plot(*wall.xy, color="k", lw=3)
for p, colour in [((1.5, 2.5), "tab:blue"), ((5.0, 3.0), "tab:green"), ((4.5, 5.5), "tab:red")]:
    ax.plot(*p, "o", color=colour)
    for disc in shapes.estimates(p):
        ax.add_patch(plt.Circle(disc.x[:2], disc.radius, fill=False, color=colour, lw=1))
    print(f"robot at {p}: distance to the shapes {shapes.distance(p):.3f} m")
ax.set(xlim=(-1, 8), ylim=(-1, 8), aspect="equal", title="tangent discs for three robot positions")
show(fig)

# %% [markdown]
# ## One BTD-PFP run in each world
#
# IR-SIM steps the world (its own kinematics and obstacle behaviours) with its own step time;
# the planner sees Kalman estimates from noisy, multi-rate, lossy measurements of IR-SIM's
# states; IR-SIM's `collision` and `arrive` flags decide the outcome.

# %%
runs = {}
for name in bundled_worlds():
    start = time.perf_counter()
    run = runs[name] = run_world(name, "btd-pfp", seed=0, jitter=0.5)
    m = run.metrics
    print(f"{name:9s} {m.end_reason:10s} time to goal {m.time:5.1f} s, min clearance "
          f"{m.min_clearance:.2f} m, path {m.path_length:.1f} m, cycle median "
          f"{1e3 * m.cycle_time_median:.2f} ms (step {1e3 * m.step_time:.0f} ms) — "
          f"{time.perf_counter() - start:.1f} s wall")

fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
for ax, (name, run) in zip(axes, runs.items(), strict=True):
    obs = run.obstacle_paths
    for i in range(obs.shape[1]):
        ax.plot(obs[:, i, 0], obs[:, i, 1], color="darkorange", lw=0.8)
        ax.plot(*obs[-1, i], "o", color="darkorange", ms=6)
    ax.plot(run.robot_path[:, 0], run.robot_path[:, 1], color="royalblue", lw=2, label="robot 0")
    ax.set(title=f"{name}: {run.metrics.end_reason}", aspect="equal")
axes[0].legend(loc="upper left")
show(fig)

# %% [markdown]
# ## The estimates against IR-SIM's states
#
# The planner never reads IR-SIM's states directly: every circular obstacle is measured every
# third step with 0.1 m noise (10 % dropouts) and filtered. The error of the estimate stays
# within the filter's own 1σ band most of the time (tested: the normalised error squared
# averages near its χ²₂ mean of 2).

# %%
run = run_world("crossing", "btd-pfp", seed=0, record=True)
err = np.hypot(*(run.obstacle_estimates[:, :, :2] - run.obstacle_paths).transpose(2, 0, 1))
sigma = np.sqrt(run.obstacle_covariances[:, :, 0, 0] + run.obstacle_covariances[:, :, 1, 1])
fig, ax = plt.subplots(figsize=(8, 3))
for i in range(err.shape[1]):
    ax.plot(run.times, err[:, i], lw=0.8)
ax.plot(run.times, sigma.mean(axis=1), "k--", label="filter's σ (mean over obstacles)")
ax.set(xlabel="t [s]", ylabel="position error [m]", title="estimate − IR-SIM state")
ax.legend()
show(fig)
print(f"RMS position error {np.sqrt((err**2).mean()):.3f} m (measurement noise 0.1 m per axis)")

# %% [markdown]
# ## Every planner, same world, same seed
#
# `rvo` and `sfm` hand robot 0 to IR-SIM's own behaviours (which read the true states of
# the neighbours). The corridor's walkers ignore the robot, so RVO's reciprocity does not hold.

# %%
rows = ["| planner | outcome | time to goal s | min clearance m | cycle ms |", "|---|---|---|---|---|"]
for planner in ("btd-pfp", "pfp", "khatib", "rvo", "sfm"):
    m = run_world("corridor", planner, seed=1, jitter=0.5).metrics
    rows.append(f"| {planner} | {m.end_reason} | {m.time:.1f} | {m.min_clearance:.2f} "
                f"| {1e3 * m.cycle_time_median:.2f} |")
display(Markdown("Corridor, seed 1, jitter 0.5 m:\n\n" + "\n".join(rows)))

# %% [markdown]
# ## IR-SIM draws the run
#
# With `animate=True` the adapter renders every n-th step with IR-SIM's own renderer
# (off-screen, Agg) and returns the GIF; the red curve is the planned trajectory of the cycle.

# %%
start = time.perf_counter()
gif = run_world("crowd", "btd-pfp", seed=0, animate=True, frame_every=6, time_limit=20).animation
(OUT / "crowd_btd-pfp.gif").write_bytes(gif)
print(f"{len(gif) / 1e3:.0f} kB GIF in {time.perf_counter() - start:.1f} s")
display(Image(data=gif, format="gif", width=500))

# %% [markdown]
# ## A small paired batch
#
# The CLI's batch on the project's executors (serial here): every planner on the same seeds
# and jittered starts, success and collisions with 95 % Wilson intervals.

# %%
result = run_batch(
    IRSimBatchConfig(world="corridor", planners=("btd-pfp", "rvo"), runs=3, jitter=0.5)
)
display(Markdown(result.summary_markdown()))
print(f"settings the adapter puts on top of the simulation's: {IRSIM_PFP_SETTINGS}")
print(f"the corridor file's own (custom.planner): {load_world('corridor').planner_settings}")
print(f"notebook ran in {time.perf_counter() - T0:.0f} s")
