"""Third-party plugins (entry points and direct use) and the diagnosis of infeasible sets."""

from __future__ import annotations

import re
import sys
import warnings
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np
import pytest

import btd_qp.constraints as builtin_plugins
from btd_qp import deform
from btd_qp.constraints import (
    CircleClearance,
    Corridor,
    CurvatureBound,
    SoftTargets,
    TargetTolerance,
    VelocityBound,
)
from btd_qp.exceptions import InfeasibleError
from btd_qp.plugin import Constraint, ConstraintTerms, LinearRows, discover_constraints

from .test_constraints_problems import CONIC, gentle_reference, inner_targets

PLUGIN_PKG = Path(__file__).parent / "plugin_pkg"
PYPROJECT = Path(__file__).parents[1] / "pyproject.toml"
GROUP = "btd_qp.constraints"
BUILTIN = {
    "curvature": "CurvatureBound",
    "length": "LengthBound",
    "velocity": "VelocityBound",
    "acceleration": "AccelerationBound",
    "corridor": "Corridor",
    "circle_clearance": "CircleClearance",
    "soft_targets": "SoftTargets",
    "target_tolerance": "TargetTolerance",
    "pin_start_pose": "PinStartPose",
    "smoothness": "SmoothnessCost",
}


def declared_entry_points(pyproject: Path) -> dict[str, str]:
    """The ``btd_qp.constraints`` entry points a ``pyproject.toml`` declares: name → target."""
    text = pyproject.read_text()
    section = text.split(f'[project.entry-points."{GROUP}"]', 1)[1].split("\n[", 1)[0]
    return dict(re.findall(r'^(\w+)\s*=\s*"([\w.]+:\w+)"', section, flags=re.M))


def installed_builtins() -> set[str]:
    """Built-in entry points in the installed metadata (older than pyproject.toml when the
    editable install predates a new entry point; only ``pip install`` refreshes it)."""
    return {ep.name for ep in entry_points(group=GROUP) if ep.value.startswith(GROUP + ":")}


@pytest.fixture
def installed_plugin_pkg(tmp_path, monkeypatch):
    """Make ``tests/plugin_pkg`` look installed: its module and a dist-info on sys.path.

    The dist-info carries the entry points declared in the package's own pyproject.toml,
    plus one broken entry point, so discovery runs through the real importlib.metadata.
    """
    entries = list(declared_entry_points(PLUGIN_PKG / "pyproject.toml").items())
    assert entries, "the test package declares no entry points"
    dist = tmp_path / "btd_floor_plugin-0.1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: btd-floor-plugin\nVersion: 0.1.0\n"
    )
    lines = [f"{name} = {target}" for name, target in entries]
    lines.append("broken = btd_floor_plugin_missing:Nothing")
    (dist / "entry_points.txt").write_text("[btd_qp.constraints]\n" + "\n".join(lines) + "\n")
    monkeypatch.syspath_prepend(str(PLUGIN_PKG))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield dict(entries)
    sys.modules.pop("btd_floor_plugin", None)


def test_pyproject_registers_every_builtin_plugin() -> None:
    """The declared entry points are exactly the list above, and cover every public plugin."""
    declared = declared_entry_points(PYPROJECT)
    assert declared == {name: f"{GROUP}:{cls}" for name, cls in BUILTIN.items()}
    public = {
        name
        for name in builtin_plugins.__all__
        if isinstance(obj := getattr(builtin_plugins, name), type)
        and issubclass(obj, Constraint)
        and obj is not Constraint
    }
    assert public == set(BUILTIN.values())


def test_builtins_are_discovered_under_their_public_names() -> None:
    installed = installed_builtins()
    if not installed:
        pytest.skip("btd-qp is not installed: no entry-point metadata to discover")
    stale = set(BUILTIN) - installed
    if stale:  # an install older than pyproject.toml: discovery can only find what it lists
        warnings.warn(f"installed metadata predates entry points {sorted(stale)}", stacklevel=1)
    assert installed <= set(BUILTIN), "installed metadata lists a built-in no longer declared"
    found = discover_constraints()
    for name in installed:
        assert name in found, f"entry point {name!r} missing"
        assert found[name].__name__ == BUILTIN[name]
        assert found[name].__module__.startswith(GROUP)


def test_third_party_plugin_is_discovered_and_works_end_to_end(installed_plugin_pkg) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        found = discover_constraints()
    assert "floor" in found and "acceleration_penalty" in found
    assert installed_builtins() <= set(found)  # the built-ins are still there
    assert "broken" not in found
    assert any("broken" in str(w.message) for w in caught)  # a broken plugin is named

    floor_cls = found["floor"]
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    free = deform(traj, times, targets, CONIC, constraints=[SoftTargets(2.0)])
    y_free = free.trajectory.sample(20_000)[1][:, 1]
    y_min = 0.5 * y_free.min()  # y_free.min() < 0: half of the dip
    floor = floor_cls(y_min)
    assert floor.violation(free.trajectory) > 0
    res = deform(traj, times, targets, CONIC, constraints=[floor, SoftTargets(2.0)])
    assert res.trajectory.sample(20_000)[1][:, 1].min() >= y_min - 1e-9
    assert res.cost > free.cost
    # a linear third-party plugin runs on a QP backend too
    qp = deform(traj, times, targets, "qpsolvers:piqp", constraints=[floor, SoftTargets(2.0)])
    np.testing.assert_allclose(qp.displacements, res.displacements, atol=1e-6)


def test_third_party_cost_plugin_lowers_what_it_penalises(installed_plugin_pkg) -> None:
    with pytest.warns(UserWarning, match="broken"):
        penalty_cls = discover_constraints()["acceleration_penalty"]
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    soft = SoftTargets(2.0)
    plain = deform(traj, times, targets, "kkt", constraints=[soft])
    smooth = deform(traj, times, targets, "kkt", constraints=[penalty_cls(0.5), soft])
    assert penalty_cls.energy(smooth.trajectory) < penalty_cls.energy(plain.trajectory)
    assert smooth.cost > plain.cost  # the BTD part of the cost pays for the smoothing
    qp = deform(traj, times, targets, CONIC, constraints=[penalty_cls(0.5), soft])
    np.testing.assert_allclose(qp.displacements, smooth.displacements, atol=1e-7)


class KeepEndAbove(Constraint):
    """A plugin written in the test: the end point's y at least ``y_min`` (one row)."""

    kind = "linear"

    def __init__(self, y_min: float) -> None:
        self.y_min = y_min

    def terms(self, ctx):
        end = ctx.points([ctx.reference.tf]).select(0, 1)
        return ConstraintTerms(inequalities=[LinearRows(-end.matrix, end.offset - self.y_min)])

    def violation(self, trajectory, problem=None):
        return float(self.y_min - trajectory(trajectory.tf)[1])


def test_plugin_defined_in_user_code_is_used_directly() -> None:
    traj = gentle_reference()
    times = np.array([traj.breakpoints[-2] + 0.5 * traj.durations[-1]])
    targets = traj(times) + np.array([[0.0, 1.0]])
    opts = {"fix_end_velocity": "start"}  # the end may move
    free = deform(traj, times, targets, CONIC, constraints=[SoftTargets(1.0)], **opts)
    # the free end dips below the reference's (the cubic overshoots): hold it half-way
    y_min = 0.5 * (free.trajectory(traj.tf)[1] + traj(traj.tf)[1])
    plugin = KeepEndAbove(y_min)
    assert plugin.violation(free.trajectory) > 0
    res = deform(traj, times, targets, CONIC, constraints=[plugin, SoftTargets(1.0)], **opts)
    assert res.trajectory(traj.tf)[1] >= y_min - 1e-9
    assert res.cost > free.cost


# ---------------------------------------------------------------------- infeasibility
def test_infeasible_combination_names_the_conflicting_plugins() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    # the tolerance balls around the swerve targets (|Δy| = 1.2) lie outside |y| ≤ 0.8
    plugins = [
        VelocityBound(50.0),  # innocent
        Corridor([[0.0, 1.0], [0.0, -1.0]], [0.8, 0.8]),
        TargetTolerance(0.2),
        CurvatureBound(50.0),  # innocent
    ]
    with pytest.raises(InfeasibleError) as info:
        deform(traj, times, targets, CONIC, constraints=plugins)
    err = info.value
    assert set(err.conflicting) == {"Corridor", "TargetTolerance"}
    assert "Corridor" in str(err) and "infeasible" in err.status
    # removing either named plugin makes it feasible (the names are not guesses); the
    # diagnosis keeps the targets released, so the check does too
    for name in err.conflicting:
        rest = [p for p in plugins if p.name != name]
        deform(traj, times, targets, CONIC, constraints=rest, target_weights=0.0)


def test_conflict_with_the_hard_targets_names_one_plugin() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    obstacle = CircleClearance([targets[0]], 0.3)  # a hard target inside the obstacle
    with pytest.raises(InfeasibleError) as info:
        deform(traj, times, targets, CONIC, constraints=[obstacle, VelocityBound(50.0)])
    assert info.value.conflicting == ["CircleClearance"]
