"""BTD-PFP and PFP planners on the paper's section V example, and the plan plot."""

from __future__ import annotations

import dataclasses

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import btd_qp
from btd_qp import PiecewiseBezier
from btd_qp.exceptions import InvalidInputError
from btd_qp.pfp import (
    BTDPFPPlanner,
    ObjectEstimate,
    PFPConfig,
    PFPPlanner,
    Plan,
    Planner,
    plot_plan,
)
from btd_qp.pfp import planner as planner_module
from btd_qp.plugin import Constraint, ConstraintTerms, LinearRows

from .conftest import count_calls

# The section V example: constant velocity 1 m/s along x (no attraction, so the prediction
# is the straight, uniformly spaced line of Fig. 3), 8 points, T = 2 s, T_h = 14 s, and an
# obstacle ahead, slightly to the left of the line.
FIG3 = PFPConfig(attractive_gain=0.0, damping_gain=0.0)
T_NOW = 5.0
ROBOT = ObjectEstimate(x=[0.0, 0.0, 1.0, 0.0], P=np.diag([1e-3, 1e-3, 1e-4, 1e-4]), radius=0.3)
OBSTACLE = ObjectEstimate(x=[7.0, 0.9, 0.0, 0.0], P=np.diag([1e-3, 1e-3, 1e-4, 1e-4]), radius=0.4)
GOAL = np.array([14.0, 0.0])


def min_distance(traj: PiecewiseBezier, centre) -> float:
    _, pts = traj.sample(2000)
    return float(np.linalg.norm(pts - np.asarray(centre), axis=1).min())


@pytest.fixture(scope="module")
def fig3_plan() -> Plan:
    return BTDPFPPlanner(FIG3).plan(T_NOW, ROBOT, [OBSTACLE], GOAL)


def test_section_v_layout(fig3_plan):
    plan = fig3_plan
    np.testing.assert_allclose(plan.predicted_times, T_NOW + 2.0 * np.arange(8))
    expected_line = np.column_stack([2.0 * np.arange(8), np.zeros(8)])
    np.testing.assert_allclose(plan.predicted_robot, expected_line, atol=1e-12)
    traj = plan.trajectory
    assert traj.k == 8 and traj.degree == 2
    np.testing.assert_allclose(traj.breakpoints, T_NOW + np.array([0, 1, 3, 5, 7, 9, 11, 13, 14]))
    assert plan.predicted_robot_cov.shape == (8, 2, 2)
    assert plan.predicted_obstacles.shape == (1, 8, 2)
    assert plan.predicted_obstacle_cov.shape == (1, 8, 2, 2)
    assert plan.targets.shape == plan.repulsive_forces.shape == (8, 2)
    assert isinstance(plan.cycle_time, float) and plan.cycle_time > 0
    assert plan.planner == "btd-pfp"


def test_deformed_trajectory_keeps_start_position_and_velocity(fig3_plan):
    traj = fig3_plan.trajectory
    np.testing.assert_allclose(traj(T_NOW), ROBOT.position, atol=1e-12)
    np.testing.assert_allclose(traj.derivative()(T_NOW), ROBOT.velocity, atol=1e-10)
    np.testing.assert_array_equal(fig3_plan.displacements[0], 0.0)  # docs/design.md, fact 7
    # end velocity of the reference (eq. 8), and C1 in time at every joint
    np.testing.assert_allclose(traj.derivative()(T_NOW + 14.0), ROBOT.velocity, atol=1e-10)
    np.testing.assert_allclose(traj.joint_jumps(0), 0.0, atol=1e-10)
    np.testing.assert_allclose(traj.joint_jumps(1), 0.0, atol=1e-10)


def test_deformed_trajectory_passes_through_the_targets(fig3_plan):
    got = fig3_plan.trajectory(fig3_plan.predicted_times)
    np.testing.assert_allclose(got, fig3_plan.targets, atol=1e-10)


def test_deformed_trajectory_bends_away_from_the_obstacle(fig3_plan):
    plan = fig3_plan
    obstacle = OBSTACLE.position
    straight = PiecewiseBezier.line([0.0, 0.0], [14.0, 0.0], T_NOW, T_NOW + 14.0, k=7)
    assert np.abs(plan.displacements).max() > 0.1  # the obstacle is felt
    # the targets near the obstacle moved to the side opposite to it (y < 0)
    near = np.abs(plan.predicted_robot[:, 0] - obstacle[0]) <= 2.0
    assert (plan.targets[near, 1] < -0.1).all()
    assert min_distance(plan.trajectory, obstacle) > min_distance(straight, obstacle) + 0.3
    # while passing the obstacle (x within 1 m of it), the trajectory is on the far side
    _, pts = plan.trajectory.sample(2000)
    passing = np.abs(pts[:, 0] - obstacle[0]) < 1.0
    assert passing.any() and (pts[passing, 1] < 0).all()


def test_without_obstacles_the_plan_is_the_reference():
    planner = BTDPFPPlanner(FIG3)
    plan = planner.plan(T_NOW, ROBOT, [], GOAL)
    assert plan.predicted_obstacles.shape == (0, 8, 2)
    assert plan.predicted_obstacle_cov.shape == (0, 8, 2, 2)
    np.testing.assert_array_equal(plan.repulsive_forces, 0.0)
    np.testing.assert_array_equal(plan.targets, plan.predicted_robot)
    reference = planner.reference_trajectory(plan.predicted_robot, ROBOT.velocity)
    np.testing.assert_allclose(plan.trajectory.control_points, reference.control_points, atol=1e-10)
    far = ObjectEstimate(x=[7.0, 30.0, 0.0, 0.0], P=np.eye(4) * 1e-3, radius=0.4)
    plan_far = planner.plan(T_NOW, ROBOT, [far], GOAL)
    np.testing.assert_allclose(
        plan_far.trajectory.control_points, plan.trajectory.control_points, atol=1e-12
    )


@given(y=st.floats(0.3, 2.0), x=st.floats(3.0, 11.0))
@settings(max_examples=15, deadline=None)
def test_mirrored_obstacle_gives_the_mirrored_trajectory(y, x):
    planner = BTDPFPPlanner(FIG3)
    up = ObjectEstimate(x=[x, y, 0.0, 0.0], P=np.eye(4) * 1e-3, radius=0.4)
    down = ObjectEstimate(x=[x, -y, 0.0, 0.0], P=np.eye(4) * 1e-3, radius=0.4)
    a = planner.plan(0.0, ROBOT, [up], GOAL).trajectory.control_points
    b = planner.plan(0.0, ROBOT, [down], GOAL).trajectory.control_points
    np.testing.assert_allclose(a[..., 0], b[..., 0], atol=1e-9)
    np.testing.assert_allclose(a[..., 1], -b[..., 1], atol=1e-9)
    assert a[..., 1].min() <= 1e-12  # pushed towards −y by an obstacle at +y


def test_plan_is_invariant_to_the_time_offset():
    planner = BTDPFPPlanner()
    robot = ObjectEstimate(x=[1.0, 2.0, 0.5, 0.2], P=np.eye(4) * 1e-2, radius=0.3)
    obs = [ObjectEstimate(x=[5.0, 3.0, -0.3, 0.0], P=np.eye(4) * 1e-2, radius=0.5)]
    a = planner.plan(0.0, robot, obs, [10.0, 5.0])
    b = planner.plan(1234.5, robot, obs, [10.0, 5.0])
    np.testing.assert_allclose(b.trajectory.breakpoints, a.trajectory.breakpoints + 1234.5)
    np.testing.assert_allclose(b.trajectory.control_points, a.trajectory.control_points, atol=1e-9)
    np.testing.assert_allclose(b.targets, a.targets)


def test_operator_is_built_once(monkeypatch):
    count = count_calls(monkeypatch, planner_module, "DeformationOperator")
    planner = BTDPFPPlanner(FIG3)
    for t in (0.0, 2.0, 4.0):
        planner.plan(t, ROBOT, [OBSTACLE], GOAL)
    assert count["n"] == 1


def test_start_velocity_options():
    polyline = BTDPFPPlanner(dataclasses.replace(PFPConfig(), start_velocity="polyline"))
    estimate = BTDPFPPlanner(PFPConfig())
    robot = ObjectEstimate(x=[0.0, 0.0, 0.0, 0.5], P=np.eye(4) * 1e-3, radius=0.3)
    for planner in (polyline, estimate):
        plan = planner.plan(0.0, robot, [OBSTACLE], GOAL)
        v0 = plan.trajectory.derivative()(0.0)
        S = plan.predicted_robot
        want = (S[1] - S[0]) / 2.0 if planner is polyline else robot.velocity
        np.testing.assert_allclose(v0, want, atol=1e-10)
        np.testing.assert_allclose(plan.trajectory(0.0), robot.position, atol=1e-12)
        np.testing.assert_allclose(plan.trajectory.joint_jumps(1), 0.0, atol=1e-9)


@pytest.mark.parametrize("degree", [2, 3])
@given(seed=st.integers(0, 2**32 - 1))
@settings(max_examples=10, deadline=None)
def test_reference_is_the_fig3_layout_of_the_predicted_points(degree, seed):
    planner = BTDPFPPlanner(dataclasses.replace(FIG3, degree=degree))
    S = np.random.default_rng(seed).normal(size=(8, 2)) * 5.0
    ref = planner.reference_trajectory(S)
    direct = PiecewiseBezier.through_points(S, 2.0 * np.arange(8), degree=degree)
    np.testing.assert_allclose(ref.control_points, direct.control_points, atol=1e-12)
    np.testing.assert_allclose(ref.breakpoints, direct.breakpoints)
    v0 = np.array([0.3, -0.7])
    moved = planner.reference_trajectory(S, v0)
    np.testing.assert_allclose(moved.derivative()(0.0), v0, atol=1e-12)
    np.testing.assert_allclose(moved(0.0), S[0], atol=1e-12)


@pytest.mark.parametrize("kwargs", [{"displacement": "accumulated"}, {"degree": 3}])
def test_variants_keep_the_start_and_hit_the_targets(kwargs):
    plan = BTDPFPPlanner(dataclasses.replace(FIG3, **kwargs)).plan(0.0, ROBOT, [OBSTACLE], GOAL)
    np.testing.assert_allclose(plan.trajectory(0.0), ROBOT.position, atol=1e-12)
    np.testing.assert_allclose(plan.trajectory.derivative()(0.0), ROBOT.velocity, atol=1e-9)
    np.testing.assert_allclose(plan.trajectory(plan.predicted_times), plan.targets, atol=1e-9)
    assert plan.targets[:, 1].min() < -0.05


def test_planner_repulsion_sees_the_predicted_obstacles():
    # an obstacle crossing the robot's line later in the horizon: only the future matters
    crossing = ObjectEstimate(x=[8.0, 8.0, 0.0, -1.0], P=np.eye(4) * 1e-4, radius=0.4)
    plan = BTDPFPPlanner(FIG3).plan(0.0, ROBOT, [crossing], GOAL)
    np.testing.assert_allclose(plan.predicted_obstacles[0, :, 1], 8.0 - 2.0 * np.arange(8))
    force_norm = np.linalg.norm(plan.repulsive_forces, axis=1)
    assert force_norm[:2].max() == 0.0 and force_norm[3:6].max() > 0.0


# ---------------------------------------------------------------------- PFP
def test_pfp_planner_without_obstacles_equals_the_attractive_prediction():
    robot = ObjectEstimate(x=[0.0, 0.0, 0.2, 0.1], P=np.eye(4) * 1e-3, radius=0.3)
    goal = [6.0, 3.0]
    pfp = PFPPlanner(PFPConfig()).plan(1.0, robot, [], goal)
    btd = BTDPFPPlanner(PFPConfig()).plan(1.0, robot, [], goal)
    np.testing.assert_allclose(pfp.predicted_robot, btd.predicted_robot, atol=1e-12)
    np.testing.assert_allclose(pfp.predicted_robot_cov, btd.predicted_robot_cov)
    assert pfp.planner == PFPPlanner.name == "pfp"


def test_pfp_planner_polyline_through_its_prediction():
    plan = PFPPlanner(PFPConfig()).plan(T_NOW, ROBOT, [OBSTACLE], GOAL)
    np.testing.assert_array_equal(plan.targets, plan.predicted_robot)
    traj = plan.trajectory
    assert traj.degree == 1 and traj.k == 7
    np.testing.assert_allclose(traj(plan.predicted_times), plan.predicted_robot, atol=1e-12)
    # the repulsive forces were inputs: the prediction moved away from the obstacle (−y)
    assert np.linalg.norm(plan.repulsive_forces, axis=1).max() > 0
    assert plan.predicted_robot[-1, 1] < -0.05
    free = PFPPlanner(PFPConfig()).plan(T_NOW, ROBOT, [], GOAL)
    assert min_distance(traj, OBSTACLE.position) > min_distance(free.trajectory, OBSTACLE.position)


# ---------------------------------------------------------------------- interface
def test_planners_follow_the_planner_protocol():
    for planner, name in ((BTDPFPPlanner(), "btd-pfp"), (PFPPlanner(), "pfp")):
        assert isinstance(planner, Planner)
        assert planner.name == name


def test_plan_arrays_equals_plan():
    planner = BTDPFPPlanner()
    obs = [
        OBSTACLE,
        ObjectEstimate(x=[3.0, -1.0, 0.2, 0.3], P=np.eye(4) * 0.02, radius=0.2),
    ]
    a = planner.plan(0.0, ROBOT, obs, GOAL)
    b = planner.plan_arrays(
        0.0,
        ROBOT,
        np.array([o.x for o in obs]),
        np.array([o.P for o in obs]),
        [o.radius for o in obs],
        GOAL,
    )
    np.testing.assert_allclose(a.trajectory.control_points, b.trajectory.control_points)
    np.testing.assert_allclose(a.predicted_obstacle_cov, b.predicted_obstacle_cov)


def test_plan_arrays_are_read_only(fig3_plan):
    with pytest.raises(ValueError):
        fig3_plan.targets[0, 0] = 1.0


def test_planner_validates_inputs():
    planner = BTDPFPPlanner()
    with pytest.raises(InvalidInputError, match="robot"):
        planner.plan(0.0, np.zeros(4), [], GOAL)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match=r"obstacles\[1\]"):
        planner.plan(0.0, ROBOT, [OBSTACLE, (1, 2)], GOAL)  # type: ignore[list-item]
    with pytest.raises(InvalidInputError, match="goal"):
        planner.plan(0.0, ROBOT, [], [np.nan, 0.0])
    with pytest.raises(InvalidInputError, match="t_now"):
        planner.plan(float("inf"), ROBOT, [], GOAL)
    with pytest.raises(InvalidInputError, match="obstacle_radii"):
        planner.plan_arrays(0.0, ROBOT, np.zeros((1, 4)), np.zeros((1, 4, 4)), [-1.0], GOAL)
    with pytest.raises(InvalidInputError, match="symmetric"):
        ObjectEstimate(x=np.zeros(4), P=np.triu(np.ones((4, 4))), radius=0.1)
    with pytest.raises(InvalidInputError, match="semi-definite"):
        ObjectEstimate(x=np.zeros(4), P=-np.eye(4), radius=0.1)
    with pytest.raises(InvalidInputError, match="radius"):
        ObjectEstimate(x=np.zeros(4), P=np.eye(4), radius=-0.1)
    with pytest.raises(InvalidInputError, match="shape"):
        ObjectEstimate(x=np.zeros(3), P=np.eye(4), radius=0.1)


# ---------------------------------------------------------------------- deform() path
class CeilingY(Constraint):
    """Every control point (hence, by the convex hull, the curve) has y <= y_max."""

    def __init__(self, y_max: float) -> None:
        self.y_max = y_max

    def terms(self, ctx):
        y = ctx.control_points().select(..., 1)
        return ConstraintTerms(
            inequalities=[LinearRows(y.matrix, self.y_max - y.offset, name="ceiling")]
        )

    def violation(self, trajectory, problem=None):
        return float(trajectory.control_points[..., 1].max() - self.y_max)


def _a_qp_method() -> str:
    for method in ("qpsolvers:clarabel", "qpsolvers:osqp", "cvxpy:CLARABEL"):
        if method in btd_qp.available_methods():
            return method
    pytest.skip("no QP solver installed")


def test_deform_path_without_constraints_matches_the_operator(fig3_plan):
    plan = BTDPFPPlanner(FIG3, method=_a_qp_method()).plan(T_NOW, ROBOT, [OBSTACLE], GOAL)
    np.testing.assert_allclose(
        plan.trajectory.control_points, fig3_plan.trajectory.control_points, atol=1e-6
    )
    np.testing.assert_allclose(plan.trajectory.breakpoints, fig3_plan.trajectory.breakpoints)


def test_constraint_plugins_are_applied():
    cfg = dataclasses.replace(FIG3, degree=3)  # freedom beyond the targets (docs/design.md, fact 1)
    free = BTDPFPPlanner(cfg).plan(0.0, ROBOT, [OBSTACLE], GOAL)
    assert free.trajectory.control_points[..., 1].max() > 1e-3  # overshoots towards +y
    capped = BTDPFPPlanner(cfg, constraints=[CeilingY(0.0)], method=_a_qp_method()).plan(
        0.0, ROBOT, [OBSTACLE], GOAL
    )
    traj = capped.trajectory
    assert traj.control_points[..., 1].max() <= 1e-6
    np.testing.assert_allclose(traj(capped.predicted_times), capped.targets, atol=1e-5)
    np.testing.assert_allclose(traj(0.0), ROBOT.position, atol=1e-6)


# ---------------------------------------------------------------------- plot
def test_plot_plan_writes_a_png(tmp_path, fig3_plan):
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    ax = plot_plan(fig3_plan, axes[0])
    assert ax is axes[0]
    plot_plan(PFPPlanner().plan(T_NOW, ROBOT, [OBSTACLE], GOAL), axes[1], obstacle_instants="now")
    out = tmp_path / "plan.png"
    fig.savefig(out, dpi=60)
    plt.close(fig)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    ax2 = plot_plan(fig3_plan)  # its own figure
    assert ax2.get_title().startswith("btd-pfp")
    plt.close(ax2.figure)
