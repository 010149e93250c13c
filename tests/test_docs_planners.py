"""docs/planners.md: the planner of one's own runs as written and keeps its promises."""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")

GUIDE = (Path(__file__).resolve().parents[1] / "docs" / "planners.md").read_text()


def test_planner_guide_runs_and_its_claims_hold() -> None:
    blocks = re.findall(r"```python\n(.*?)```", GUIDE, re.S)
    assert len(blocks) == 3
    ns: dict[str, object] = {}
    for block in blocks:
        exec(compile(block, "docs/planners.md", "exec"), ns)
    run, reference = ns["run"], ns["reference"]
    m = run.metrics()
    # the guide says: both goals, no collision, less clearance than BTD-PFP
    assert m.end_reason == "goals" and m.goals_reached == 2 and not m.collided
    assert 0.0 < m.min_clearance < reference.metrics().min_clearance
    assert run.planner_name == "sidestep"
    assert ns["sheet_bytes"] > 10_000
    # every plan starts on the robot's estimate (the pinned start target) and is C1 in time
    planner = ns["SidestepPlanner"]()
    from btd_qp.pfp import ObjectEstimate

    robot = ObjectEstimate(np.array([3.0, 3.0, 0.5, 0.0]), np.eye(4) * 1e-2, 0.4)
    obstacle = ObjectEstimate(np.array([6.0, 3.5, -0.5, 0.0]), np.eye(4) * 1e-2, 0.8)
    plan = planner.plan(2.0, robot, [obstacle], np.array([15.0, 3.0]))
    assert np.abs(plan.targets - plan.predicted_robot).max() > 0.1  # the obstacle pushes
    np.testing.assert_allclose(plan.trajectory(2.0), robot.position, atol=1e-9)
    np.testing.assert_allclose(plan.trajectory(plan.predicted_times), plan.targets, atol=1e-9)
    assert np.abs(plan.trajectory.joint_jumps(1)).max() < 1e-9
