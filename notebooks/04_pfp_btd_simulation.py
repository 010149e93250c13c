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
# # 04 — PFP-BTD: prediction, fields, one planner cycle, the simulation
#
# **What this notebook shows.** The planner of sections IV–V and the simulation of
# section VI: the particle model and the multi-rate Kalman filter (eqs. 13–15) with
# growing uncertainty; prediction over the horizon with uncertainty ellipses; the
# attractive and repulsive fields; one BTD-PFP planning cycle next to the plain PFP
# prediction; then the full simulation in a room with five moving obstacles and two
# goals, with Fig. 4-style snapshots, an animation (a GIF written by this notebook
# into a temporary folder), and the metrics of BTD-PFP against the baselines.
#
# **Run time:** about 30–40 s on a laptop (a third of it drawing the animation), under
# two minutes on CI's 2-core machine. Every simulation is capped by a time limit.
#
# The paper's potentials are in its reference [25], which is unavailable; btd-qp uses
# the PD-like attractive force and Khatib's FIRAS repulsion with radii and k-sigma
# uncertainty (`docs/pfp.md`).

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


def ellipse(ax, centre, cov, k_sigma=2.0, **style):
    """Draw the k-sigma ellipse of a 2×2 position covariance [m²] around ``centre`` [m]."""
    from matplotlib.patches import Ellipse

    values, vectors = np.linalg.eigh(cov)
    angle = np.degrees(np.arctan2(vectors[1, -1], vectors[0, -1]))
    width, height = 2 * k_sigma * np.sqrt(np.maximum(values[::-1], 0.0))
    ax.add_patch(Ellipse(centre, width, height, angle=angle, fill=False, **style))

from btd_qp.pfp import (BTDPFPPlanner, HorizonPredictor, MultiRateKalmanFilter, ObjectEstimate,
                        PFPConfig, PFPPlanner, attractive_force, firas_magnitude,
                        particle_model, plot_plan, repulsive_force, white_noise_acceleration)

cfg = PFPConfig()          # the paper's T = 2 s, T_h = 14 s; documented gains (docs/pfp.md)
print(f"T = {cfg.period} s, T_h = {cfg.horizon} s, m = {cfg.num_points} predicted points")

# %% [markdown]
# ## 1. Particle model and multi-rate Kalman filter (eqs. 13–15)
#
# Robot and obstacles are particles: state `[x, y, vx, vy]`, input the acceleration,
# period `T` (eq. 13, in state-space form eq. 14). The multi-rate Kalman filter
# (eq. 15) predicts every period and corrects only when a measurement arrived — the
# paper's switch `Δ_j` is `z=None` here. Below, an obstacle tracked at `dt = 0.1 s`
# by a 2 Hz sensor that drops a third of its readings and is blind from 6 to 9 s.

# %%
A, B, C = particle_model(2.0)
print("eq. (13) with T = 2 s:\nA =\n", A, "\nB =\n", B, "\nC =\n", C)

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

# %% [markdown]
# ## 2. Prediction over the horizon
#
# PFP predicts every object over `T_h = 14 s` at `T = 2 s` with `Δ = 0` (no future
# measurements): the obstacles with no input (constant velocity), the robot driven by
# its attractive force `F_att = −k_p (p − g) − k_v v` as the input of eq. (15). The
# covariances grow along the horizon — far-future obstacles occupy more room.
# `HorizonPredictor` precomputes the matrix powers, so predicting all obstacles is
# two batched products.

# %%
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
print("robot start points S_j [m]:\n", rob_states[:, :2])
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

# %% [markdown]
# ## 3. The repulsive field with volume and uncertainty
#
# FIRAS (Khatib 1986): `|F| = η (1/ρ − 1/ρ₀) ρ⁻²` for a clearance `ρ ≤ ρ₀`, zero beyond,
# saturated at `F_max` (it grows like `ρ⁻³`). The clearance subtracts both radii and
# `k_σ` standard deviations of both objects' predicted positions:
# `ρ = |p_r − p_o| − r_r − r_o − k_σ(σ_r + σ_o)`. So the same obstacle repels from
# farther away at the end of the horizon than now.

# %%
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

# %% [markdown]
# ## 4. One planning cycle: PFP and BTD-PFP (section V)
#
# * **PFP** predicts the robot with attractive *and* repulsive forces as the input;
#   its path is the polyline through the predicted points.
# * **BTD-PFP** predicts with the attractive force only (the start points `S_j`),
#   turns the repulsive forces at the predicted points into displacements through the
#   particle model (`Δ_j = ½ (F_j/m) T²`, `Δ_0 = 0`: the robot is where it is), and
#   deforms the Bézier trajectory on `S_j` through the targets `T_j = S_j + Δ_j` —
#   the Fig. 3 layout, with the `DeformationOperator` built once in the constructor.

# %%
btd_planner = BTDPFPPlanner(cfg)
plan = btd_planner.plan(0.0, robot, obstacles, goal)
pfp_plan = PFPPlanner(cfg).plan(0.0, robot, obstacles, goal)
print(btd_planner.operator)
print("field of vectors Δ_j = T_j − S_j [m]:\n", plan.displacements)

cycle = [btd_planner.plan(0.0, robot, obstacles, goal).cycle_time for _ in range(300)]
print(f"BTD-PFP cycle (prediction, fields, deformation): median {1e3 * np.median(cycle):.3f} ms "
      "(the paper: 11 ms mean in Matlab)")

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(14, 4.6))
plot_plan(plan, ax=ax0)
plot_plan(pfp_plan, ax=ax1)
show(fig)

# %% [markdown]
# BTD-PFP bends its smooth trajectory around the crossing obstacle's predicted
# positions and comes back; the pure PFP prediction is pushed by the same forces but
# its path is a polyline with corners at the predicted points.
#
# ### The field in continuous time
#
# At `T = 2 s` the field at the predicted points is blind between them: an obstacle
# crossing the robot's line at `t = 3 s` is more than `ρ₀` away at every predicted
# instant. The continuous mode (`field_evaluation="continuous"`, docs/pfp.md §4b)
# evaluates the field on a 0.25 s grid along the whole trajectory, each node taking
# the smallest clearance of its window in continuous time, and turns the forces into
# soft targets through the same precomputed operator (degree 5, a jerk cost, the start
# state held).

# %%
import dataclasses

crossing = ObjectEstimate(x=[3.0, -9.0, 0.0, 3.0], P=np.eye(4) * 1e-6, radius=0.4)
straight = ObjectEstimate(x=[0.0, 0.0, 1.0, 0.0], P=1e-3 * np.eye(4), radius=cfg.robot_radius)
line_cfg = dataclasses.replace(cfg, attractive_gain=0.0, damping_gain=0.0, repulsive_gain=0.5,
                               max_repulsive_force=3.0)
cont_cfg = dataclasses.replace(line_cfg, field_evaluation="continuous", degree=5,
                               smoothness_weight=0.3, displacement_time=1.0,
                               field_iterations=3)
ts = np.linspace(0.0, 14.0, 2801)
obs_track = crossing.position + ts[:, None] * crossing.velocity
fig, axes = plt.subplots(1, 2, figsize=(14, 4.2), sharey=True)
for ax, (label, c) in zip(axes, (("field at the points (paper)", line_cfg),
                                 ("field in continuous time", cont_cfg))):
    p = BTDPFPPlanner(c).plan(0.0, straight, [crossing], [14.0, 0.0])
    gap = np.hypot(*(p.trajectory(ts) - obs_track).T) - crossing.radius - c.robot_radius
    path = p.trajectory(ts)
    ax.plot(path[:, 0], path[:, 1], color="C3", lw=2, label="planned trajectory")
    ax.plot(*p.predicted_robot.T, "o", color="C2", mfc="none", label="predicted points S_j")
    k = int(np.argmin(gap))
    ax.add_patch(plt.Circle(obs_track[k], crossing.radius, color="gold", ec="C1",
                            label=f"obstacle at t = {ts[k]:.1f} s"))
    ax.plot(obs_track[::100, 0], obs_track[::100, 1], ".", color="C1", ms=4)
    ax.set(title=f"{label}: closest gap {gap.min():+.2f} m", xlabel="x [m]", aspect="equal",
           xlim=(-1, 15), ylim=(-4, 4))
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
axes[0].set_ylabel("y [m]")
show(fig)
#
# ## 5. The simulation of section VI
#
# `btd_qp.sim` is the paper's test: a 20 m × 20 m room, five obstacles bouncing off
# the walls like pool balls, a robot that must reach goal 1 and then goal 2. Sensors
# are multi-rate and lossy; every object is tracked by a Kalman filter; the planner
# runs every control period (`dt = 0.1 s`) on the estimates, and the robot follows
# the planned trajectory for one period. A run stops when the last goal is reached,
# at the first collision, or at the time limit.

# %%
from btd_qp.sim.loop import (SIMULATION_PFP_SETTINGS, SimulationConfig, make_planner, simulate,
                            simulation_pfp_config)
from btd_qp.sim.render import animate, snapshot_sheet
from btd_qp.sim.world import default_scenario

scenario = default_scenario()
sim_pfp = simulation_pfp_config(scenario.robot_radius)     # shared by all three planners
print("planner settings of the simulation (the paper's / library defaults in brackets):")
for name in SIMULATION_PFP_SETTINGS:
    print(f"  {name:>24} = {getattr(sim_pfp, name)!s:>10}   [{getattr(cfg, name)}]")
sim_config = SimulationConfig(time_limit=40.0)
t0 = time.perf_counter()
run = simulate(scenario, make_planner("btd-pfp", sim_pfp), config=sim_config, seed=0)
m = run.metrics()
print(f"simulated {run.duration:.1f} s in {time.perf_counter() - t0:.2f} s wall time; "
      f"end: {m.end_reason}; goals reached {m.goals_reached}/{m.n_goals} at [{m.goal_times}] s")
print(f"minimum clearance to any obstacle {m.min_clearance:.2f} m, to the walls "
      f"{m.min_wall_clearance:.2f} m; path {m.path_length:.1f} m; "
      f"mean planner cycle {1e3 * m.cycle_time_mean:.2f} ms")

# %% [markdown]
# The simulation gives all three planners the same settings (printed above,
# `btd_qp.sim.loop.SIMULATION_PFP_SETTINGS`; the measurements behind them are in
# `docs/simulation.md`, §4). The prediction keeps the paper's 2 s spacing; the field is
# evaluated in continuous time; the planner starts every cycle from the previous
# plan's velocity and acceleration (the C² start), so the executed motion is C²
# across cycles. `--settings paper` is the same with the paper's 14 s horizon.
#
# ### Before and after, at the paper's `T = 2 s`, `T_h = 14 s`
#
# *Before*: BTD-PFP as in the paper — the field at the predicted points, one hard
# target per point, quadratic segments, each cycle starting from the estimated
# velocity (and, as the simulation needed before, the same run with `T = 0.5 s`).
# *After*: the `paper` preset. Left: the executed paths; right: how much the
# direction of motion turns between two control periods. The old `T = 0.5 s` run has a
# hook at t ≈ 10 s — an 88° turn between two control periods at 0.06 m/s, where the
# commanded velocity jumped between cycles; the old `T = 2 s` run, blind between its
# predicted points, loops. After: no hook at 10 s, and the executed acceleration is
# continuous across cycles (the largest jump printed below is round-off). The one large
# turn left, at t ≈ 13 s, is the stop-and-turn at goal 1: the robot is at 0.1 m/s
# there, and any lateral acceleration turns a slow robot's heading quickly (the
# curvature metric ignores speeds below 0.5 m/s for this reason, docs/simulation.md §5).

# %%
OLD = dict(attractive_gain=0.5, damping_gain=1.2, max_attractive_force=1.8, repulsive_gain=0.5,
           max_repulsive_force=3.0, robot_radius=scenario.robot_radius)
variants = {
    "before, T = 0.5 s (old simulation)": PFPConfig(period=0.5, horizon=8.0, **OLD),
    "before, T = 2 s (paper, field at the points)": PFPConfig(period=2.0, horizon=14.0, **OLD),
    "after, paper preset": simulation_pfp_config(scenario.robot_radius, "paper"),
}
compare = {}
for label, c in variants.items():
    compare[label] = simulate(scenario, make_planner("btd-pfp", c), config=sim_config, seed=0,
                              record=False)
fig, axes = plt.subplots(1, 2, figsize=(15, 6))
for i, (label, r) in enumerate(compare.items()):
    mt = r.metrics()
    axes[0].plot(*r.robot_path.T, color=f"C{i}", lw=1.6,
                 label=f"{label}: {mt.end_reason}, RMS jerk {mt.rms_jerk:.2f} m/s³")
    v = np.diff(r.robot_path, axis=0) / r.control_period
    heading = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
    turn = np.degrees(np.abs(np.diff(heading)))
    axes[1].plot(r.times[1:-1], turn, color=f"C{i}", lw=1.2, label=label)
for g in scenario.goals:
    axes[0].plot(*g, "*", ms=16, color="purple")
axes[0].add_patch(plt.Rectangle((0, 0), scenario.width, scenario.height, fill=False, lw=2))
axes[0].set(xlabel="x [m]", ylabel="y [m]", aspect="equal", title="Executed paths (seed 0)")
axes[0].legend(fontsize=8, loc="upper left")
axes[1].set(xlabel="time t [s]", ylabel="turn between control periods [°]", yscale="log",
            ylim=(0.01, 200), title="Turning of the executed motion (the hook: the spike)")
axes[1].legend(fontsize=8)
axes[1].grid(alpha=0.3)
show(fig)
for label, r in compare.items():
    mt = r.metrics()
    print(f"{label:>46}: goals at [{mt.goal_times}] s, max curvature {mt.max_curvature:.2f} 1/m, "
          f"largest acceleration jump between cycles {mt.max_acceleration_jump:.2e} m/s²")
#
# The snapshots below are the Fig. 4 layout: the room on the left, a detail around
# the robot on the right, at three instants evenly spaced over the whole run, the last
# at its end (pass `times=[...]` to give several planners' sheets the same rows).

# %% [markdown]
# ### An obstacle rebounding at the goal
#
# Two details of the prediction decide the hard cases of the Monte Carlo below
# (`docs/pfp.md` §2, §4b). (1) At a rebound the obstacle's noisy estimate can lie a
# few centimetres past its contact line `x_max − r`; such an estimate used to be
# predicted straight on, through the wall and out of the room, so a robot waiting at a
# goal near the wall did not see the obstacle coming back. It is now folded like the
# rest: the mirrored disc, already on its way back. (2) The filter's rebound detector
# inflates the velocity variance (1 m/s), and the k-σ circle of a prediction 8 s ahead
# then covers most of the room; the presets cap each k-σ radius of the field at
# 0.5 m (`field_uncertainty_cap`), so such a prediction no longer pushes the whole plan.
# Below: one cycle with the robot at rest at its goal, the obstacle's estimate 8 cm past
# the contact line of the right wall, moving out at 0.9 m/s; the plan leaves the goal
# before the true (rebounded) obstacle arrives.

# %%
from btd_qp.sim.loop import simulation_pfp_config
from btd_qp.sim.world import ObstacleField

stage_planner = BTDPFPPlanner(simulation_pfp_config(0.4), room=(0.0, 0.0, 20.0, 20.0))
stage_goal = np.array([16.0, 3.0])
stage_robot = ObjectEstimate(x=[16.0, 3.0, 0.0, 0.0], P=np.eye(4) * 1e-4, radius=0.4)
x_est = np.array([20.0 - 0.67 + 0.08, 3.0, 0.9, 0.0])
stage = stage_planner.plan(0.0, stage_robot,
                           [ObjectEstimate(x=x_est, P=np.eye(4) * 1e-3, radius=0.67)], stage_goal)
ts = np.linspace(0.0, 5.0, 501)
truth = ObstacleField(np.array([[2 * (20.0 - 0.67) - x_est[0], 3.0]]), np.array([[-0.9, 0.0]]),
                      np.array([0.67]), 20.0, 20.0)
true_path = [truth.positions[0].copy()]
for _ in ts[1:]:
    truth.step(float(ts[1] - ts[0]))
    true_path.append(truth.positions[0].copy())
true_path = np.array(true_path)
plan_pts = stage.trajectory(ts)
gap = np.hypot(*(plan_pts - true_path).T) - 1.07
fig, ax = plt.subplots(figsize=(8, 3.5))
ax.plot(*plan_pts.T, color="C3", lw=2, label="BTD-PFP plan (5 s)")
ax.plot(*true_path.T, color="goldenrod", lw=2, label="true obstacle centre (rebounded)")
ax.plot(*stage.predicted_obstacles[0, :4].T, "o", color="goldenrod", mfc="none",
        label="predicted obstacle at the instants")
ax.plot(*stage_goal, "*", ms=14, color="purple", label="goal")
ax.axvline(20.0, color="k", lw=2)
ax.set(xlabel="x [m]", ylabel="y [m]", aspect="equal", title="A rebound at the goal")
ax.legend(fontsize=8, loc="upper left")
show(fig)
print(f"smallest gap between the plan and the true obstacle over 5 s: {gap.min():.2f} m; "
      f"staying at the goal: {(np.hypot(*(stage_goal - true_path).T) - 1.07).min():.2f} m")

# %%
sheet = snapshot_sheet(run, OUT / "snapshots.png", count=3, dpi=70)
print("Fig. 4-style snapshots (left: the room; right: detail around the robot):", sheet.name)
display(Image(filename=str(sheet)))

# %%
t0 = time.perf_counter()
gif = animate(run, OUT / "btd-pfp.gif", fps=8, stride=10, dpi=55)
print(f"animation written in {time.perf_counter() - t0:.1f} s: {gif} "
      f"({gif.stat().st_size / 1e6:.1f} MB, every 10th control period, 8 frames/s)")
display(Image(filename=str(gif)))

# %% [markdown]
# ## 6. BTD-PFP against the baselines
#
# The same scenario, the same sensor noise (seed), three planners sharing the same
# gains: BTD-PFP (the paper), PFP without BTD, and Khatib's reactive potential field
# (no prediction). Metrics of the executed path: success (every goal, no collision),
# minimum clearance, path length, maximum curvature, RMS jerk, and the planner's
# cycle time (wall clock on this machine).

# %%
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
display(Markdown("\n".join(rows)))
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

# %% [markdown]
# One scenario is one sample. A small Monte Carlo batch — random scenarios drawn
# from seeds, every planner on the same scenario with the same sensor noise (paired
# runs) — gives rates with 95 % Wilson intervals and means with Student-t intervals.
# Eight scenarios keep this notebook fast, so the intervals are wide;
# `btd-qp montecarlo` runs hundreds, in parallel.

# %%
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

# %% [markdown]
# **Reading.** The three planners share gains and sensors, so the differences come
# from how each turns the field into motion. PFP integrates the repulsion into its
# prediction and follows the polyline through the predicted points, whose corners
# show up as jerk; BTD-PFP follows a degree-5 Bézier trajectory shaped by a jerk cost
# and started from the previous plan's velocity and acceleration, so its executed
# motion is C² across cycles and its jerk is lower than PFP's (the paired comparison
# above counts the runs). Khatib's field reacts only to the present and is smooth too,
# but without prediction it passes much closer to the obstacles and collides far more
# often. The BTD-PFP cycle stays around a millisecond (the paper: 11 ms per cycle in
# Matlab, "appropriate for real-time performance"). The rankings printed above are
# for this run; a batch of eight scenarios supports no firm ranking: read the
# intervals, not the means, and use `btd-qp montecarlo` for a real sample
# (`docs/simulation.md` §8 has 200-run tables at both presets: BTD-PFP 0.5 %
# [0.1, 2.8] collisions, PFP 2.0 %, Khatib 32 %; BTD-PFP's RMS jerk lower than both in
# 99–100 % of pairs, its maximum curvature lower than PFP's in 93 % and than Khatib's
# in 88 % — the goal of 80 % met since the presets weight the lateral acceleration of
# the plan's first second by 1/v⁴, which flattens its slow turns before obstructed goals).
#
# **Next:** notebook 05 compares the solvers behind the deformation step.
