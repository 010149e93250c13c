"""CompiledDeformation: compiled once, re-solved with new targets and references, same answers."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from btd_qp import DeformationLayout, PiecewiseBezier, available_methods, deform
from btd_qp.compiled import CompiledDeformation
from btd_qp.constraints import (
    CircleClearance,
    Corridor,
    CurvatureBound,
    SoftTargets,
    TargetTolerance,
    VelocityBound,
)
from btd_qp.exceptions import (
    ConfigurationError,
    InfeasibleError,
    InvalidInputError,
    SolverNotInstalledError,
    UnknownMethodError,
    UnsupportedConstraintError,
)
from btd_qp.plugin import Constraint, ConstraintTerms, LeastSquares, LinearRows

from .test_constraints_problems import CONIC, gentle_reference, inner_targets

CONIC_ENGINES = ["CLARABEL", "direct:clarabel"]
LINEAR_ENGINES = ["CLARABEL", "direct:clarabel", "direct:osqp", "cvxpy:OSQP", "reduced:daqp"]


def _conic_plugins():
    return [CurvatureBound(1.0), VelocityBound(3.0), SoftTargets(5.0)]


def _linear_plugins():
    return [
        CurvatureBound(1.0, linear=True),
        VelocityBound(3.0, norm="inf"),
        Corridor([[0.0, 1.0], [0.0, -1.0]], [1.0, 1.0]),
        SoftTargets(5.0),
    ]


def _target_sets(traj, times, count=3, seed=5, scale=0.8):
    rng = np.random.default_rng(seed)
    base = traj(times)
    return [base + rng.normal(scale=scale, size=base.shape) for _ in range(count)]


def _tol(engine: str) -> float:
    return 1e-5 if "osqp" in engine.lower() else 1e-6


def _agree(res, ref, tol) -> None:
    scale = max(1.0, np.abs(ref.displacements).max())
    assert np.abs(res.displacements - ref.displacements).max() <= tol * scale
    assert abs(res.cost - ref.cost) <= tol * max(1.0, ref.cost)


def _solve_new_targets(engine: str, plugins) -> list:
    """Compile once, solve three target sets, each agreeing with ``deform``; the results."""
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    comp = CompiledDeformation(traj, times, plugins, solver=engine)
    results = []
    for targets in _target_sets(traj, times):
        res = comp.solve(traj, targets)
        ref = deform(traj, times, targets, CONIC, constraints=plugins)
        _agree(res, ref, _tol(engine))
        results.append(res)
    assert comp.compilations == 1
    return results


@pytest.mark.parametrize("engine", CONIC_ENGINES)
def test_conic_set_matches_deform_for_new_targets(engine) -> None:
    results = _solve_new_targets(engine, _conic_plugins())
    for res in results:
        assert res.status == "optimal"
        assert res.max_residual < 1e-7
    assert results[-1].method.startswith("compiled:")


@pytest.mark.parametrize("engine", LINEAR_ENGINES)
def test_linear_set_matches_deform_for_new_targets(engine) -> None:
    results = _solve_new_targets(engine, _linear_plugins())  # asserts agreement per solve
    assert len(results) == 3
    assert all(res.method.startswith("compiled:") for res in results)


@pytest.mark.parametrize("engine", ["CLARABEL", "direct:clarabel", "direct:osqp", "reduced:daqp"])
def test_new_reference_on_the_same_layout_needs_no_recompilation(engine) -> None:
    # a receding-horizon loop: each result becomes the next reference
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    plugins = [
        CurvatureBound(1.0, linear=True),
        CircleClearance([[4.4, 1.5]], 0.3),
        TargetTolerance(0.2, norm="inf"),
    ]
    comp = CompiledDeformation(traj, times, plugins, solver=engine)
    reference = traj
    for targets in _target_sets(traj, times, count=3, seed=9, scale=0.4):
        res = comp.solve(reference, targets)
        ref = deform(reference, times, targets, CONIC, constraints=plugins)
        _agree(res, ref, _tol(engine))
        reference = res.trajectory
    assert comp.compilations == 1


def test_cvxpy_path_is_dpp_and_direct_paths_are_not_cvxpy() -> None:
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    assert CompiledDeformation(traj, times, _conic_plugins()).is_dpp is True
    assert CompiledDeformation(traj, times, _conic_plugins(), "direct:clarabel").is_dpp is None


def test_from_a_layout_compiles_at_the_first_solve() -> None:
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    layout = DeformationLayout(traj.breakpoints, times, traj.degree)
    comp = CompiledDeformation(layout, constraints=_conic_plugins())
    assert not comp.is_compiled
    assert np.isfinite(comp.layout.target_weights).all()  # SoftTargets applied to the layout
    targets = _target_sets(traj, times, count=1)[0]
    res = comp.solve(traj, targets)
    assert comp.is_compiled
    _agree(res, deform(traj, times, targets, CONIC, constraints=_conic_plugins()), 1e-6)


@pytest.mark.parametrize("engine", ["CLARABEL", "direct:clarabel", "direct:osqp"])
def test_without_plugins_matches_the_closed_form_and_its_multipliers(engine) -> None:
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    comp = CompiledDeformation(traj, times, solver=engine)
    for targets in _target_sets(traj, times, count=2):
        res = comp.solve(traj, targets)
        ref = deform(traj, times, targets, "kkt")
        _agree(res, ref, 1e-7)
        np.testing.assert_allclose(res.multipliers, ref.multipliers, atol=1e-5)


def test_warm_start_off_gives_the_same_answer() -> None:
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    comp = CompiledDeformation(traj, times, _linear_plugins(), "direct:osqp")
    targets = _target_sets(traj, times, count=1)[0]
    a = comp.solve(traj, targets, warm_start=True)
    b = comp.solve(traj, targets, warm_start=False)
    np.testing.assert_allclose(a.displacements, b.displacements, atol=1e-6)


class SmoothAcceleration(Constraint):
    """A least-squares cost plugin written in the test: ``w Σ ||a_i||²``."""

    kind = "linear"
    uses_targets = False

    def __init__(self, weight: float) -> None:
        self.weight = weight

    def terms(self, ctx):
        acc = ctx.hodograph(2)
        return ConstraintTerms(costs=[LeastSquares(acc.matrix, -acc.offset, self.weight)])

    def violation(self, trajectory, problem=None):
        return 0.0


@pytest.mark.parametrize("engine", ["CLARABEL", "direct:clarabel", "direct:osqp"])
def test_cost_plugins_are_compiled_too(engine) -> None:
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    plugins = [SmoothAcceleration(0.3), SoftTargets(5.0), VelocityBound(3.0, norm="inf")]
    comp = CompiledDeformation(traj, times, plugins, engine)
    for targets in _target_sets(traj, times, count=2):
        res = comp.solve(traj, targets)
        ref = deform(traj, times, targets, CONIC, constraints=plugins)
        _agree(res, ref, _tol(engine))
        assert abs(res.objective - ref.objective) <= 1e-5 * max(1.0, ref.objective)


class CountingFloor(Constraint):
    """``y ≥ y_min`` on every control point; counts its ``terms`` calls."""

    kind = "linear"

    def __init__(self, y_min: float, uses_targets: bool | None = None) -> None:
        self.y_min = y_min
        self.calls = 0
        if uses_targets is not None:
            self.uses_targets = uses_targets

    def terms(self, ctx):
        self.calls += 1
        y = ctx.control_points().select(..., 1)
        return ConstraintTerms(inequalities=[LinearRows(-y.matrix, y.offset - self.y_min)])

    def violation(self, trajectory, problem=None):
        return float(self.y_min - trajectory.sample(2000)[1][:, 1].min())


def test_terms_are_re_evaluated_only_when_they_can_change() -> None:
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    cached = CountingFloor(-1.0, uses_targets=False)
    default = CountingFloor(-1.0)  # no declaration: assumed to read the targets
    comp = CompiledDeformation(traj, times, [cached, default, SoftTargets(5.0)], "direct:osqp")
    assert cached.calls == default.calls == 1
    for targets in _target_sets(traj, times, count=3):
        comp.solve(traj, targets)
    assert cached.calls == 1  # same reference: nothing to recompute
    assert default.calls == 4
    comp.solve(traj.with_control_points(traj.control_points + 0.01), targets)
    assert cached.calls == 2


class ReferenceDependentRows(Constraint):
    """Rows only for control points with reference ``y > 0``: its shapes vary (not allowed)."""

    kind = "linear"

    def terms(self, ctx):
        y = ctx.control_points().select(..., 1)
        keep = np.flatnonzero(y.offset > 0)
        return ConstraintTerms(inequalities=[LinearRows(-y.matrix[keep], y.offset[keep] + 5.0)])

    def violation(self, trajectory, problem=None):
        return -1.0


def test_term_shapes_that_change_raise_a_clear_error() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    comp = CompiledDeformation(traj, times, [ReferenceDependentRows(), SoftTargets(1.0)])
    shifted = traj.with_control_points(traj.control_points - [0.0, 0.2])
    with pytest.raises(ConfigurationError, match="ReferenceDependentRows"):
        comp.solve(shifted, targets)


class AlongEndTangent(Constraint):
    """``t̂ᵀ(P_end − Q_end) ≤ 0.3`` with ``t̂`` the reference's end direction.

    Built from a dense row, so exact zeros of ``t̂`` are dropped from the sparsity pattern.
    """

    kind = "linear"
    uses_targets = False

    def terms(self, ctx):
        w = ctx.reference.derivative(1).control_points[-1, -1]
        w = w / np.linalg.norm(w)
        end = ctx.control_points().select(-1, -1)
        row = sp.csr_matrix(w[None, :] @ end.matrix.toarray())
        return ConstraintTerms(inequalities=[LinearRows(row, np.array([0.3]))])

    def violation(self, trajectory, problem=None):
        return -1.0


@pytest.mark.parametrize("engine", ["CLARABEL", "direct:clarabel", "direct:osqp"])
def test_a_growing_sparsity_pattern_recompiles_transparently(engine) -> None:
    along_x = PiecewiseBezier.line([0.0, 0.0], [6.0, 0.0], 0.0, 6.0, k=4, degree=3)
    rot = np.array([[np.cos(0.7), -np.sin(0.7)], [np.sin(0.7), np.cos(0.7)]])
    rotated = along_x.with_control_points(along_x.control_points @ rot.T)
    times = np.array([2.25, 3.75])
    plugins = [AlongEndTangent(), SoftTargets(5.0)]
    opts = {"fix_end_velocity": "start"}
    comp = CompiledDeformation(along_x, times, plugins, engine, **opts)
    for ref_traj in (along_x, rotated):
        targets = ref_traj(times) + 1.5 * (ref_traj(times) - ref_traj(times)[::-1])
        res = comp.solve(ref_traj, targets)
        expected = deform(ref_traj, times, targets, CONIC, constraints=plugins, **opts)
        _agree(res, expected, _tol(engine))
    assert comp.compilations == 2


@pytest.mark.parametrize("engine", ["direct:osqp", "OSQP", "cvxpy:PIQP"])
def test_conic_plugins_are_refused_by_qp_engines(engine) -> None:
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    with pytest.raises(UnsupportedConstraintError, match="VelocityBound"):
        CompiledDeformation(traj, times, [VelocityBound(3.0)], engine)


@pytest.mark.parametrize("engine", ["CLARABEL", "direct:clarabel", "direct:osqp", "reduced:daqp"])
def test_infeasible_compiled_problem_names_the_conflict(engine) -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    plugins = [
        Corridor([[0.0, 1.0], [0.0, -1.0]], [0.8, 0.8]),
        TargetTolerance(0.2, norm="inf"),
        VelocityBound(50.0, norm="inf"),
    ]
    comp = CompiledDeformation(traj, times, plugins, engine)
    with pytest.raises(InfeasibleError) as info:
        comp.solve(traj, targets)
    assert set(info.value.conflicting) == {"Corridor", "TargetTolerance"}
    assert info.value.method == comp.method


def test_inputs_are_validated() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    comp = CompiledDeformation(traj, times, [SoftTargets(1.0)])
    other = PiecewiseBezier.line([0.0, 0.0], [1.0, 0.0], 0.0, 7.5, k=3, degree=3)
    with pytest.raises(InvalidInputError):
        comp.solve(other, targets)  # another layout
    with pytest.raises(InvalidInputError):
        comp.solve(traj, targets[:1])
    with pytest.raises(InvalidInputError):
        comp.solve(traj, np.full_like(targets, np.nan))
    with pytest.raises(InvalidInputError):
        comp.solve("not a trajectory", targets)
    with pytest.raises(InvalidInputError):
        CompiledDeformation(traj)  # target times missing
    with pytest.raises(InvalidInputError):
        CompiledDeformation(traj, times, ["CurvatureBound"])
    layout = DeformationLayout(traj.breakpoints, times, traj.degree)
    with pytest.raises(InvalidInputError):
        CompiledDeformation(layout, times, pin_start=True)
    with pytest.raises(InvalidInputError):
        CompiledDeformation(layout, times[:1])


@pytest.mark.parametrize(
    ("solver", "error"),
    [
        ("direct:gurobi", UnknownMethodError),
        ("qpsolvers:not_a_solver", UnknownMethodError),
        ("NOT_A_SOLVER", UnknownMethodError),  # a typo, not a missing package
        ("cvxpy:MOSEK", SolverNotInstalledError),
        ("", UnknownMethodError),
    ],
)
def test_unknown_solvers_are_refused(solver, error) -> None:
    if solver in available_methods():
        pytest.skip(f"{solver} happens to be installed")
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    with pytest.raises(error):
        CompiledDeformation(traj, times, solver=solver)
