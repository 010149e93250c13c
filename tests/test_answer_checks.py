"""Nothing wrong is returned silently: the answer check scales with the problem's own data.

Reproducers of a fault audit (issue 15, items 2, 3, 8): each answer below was returned as
"optimal" by the earlier check (``tol·max(1, |b|, |h|)``, no optimality test, no plugin
validation), and is checked here against an independent closed-form solve.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import scipy.sparse as sp

from btd_qp import PiecewiseBezier, available_methods, deform
from btd_qp.backends import solver_class
from btd_qp.constraints import Corridor, SoftTargets, TargetTolerance
from btd_qp.exceptions import InfeasibleError, InvalidInputError, SolverFailedError
from btd_qp.plugin import Constraint, ConstraintTerms, LeastSquares, LinearRows
from btd_qp.solve import TOLERANCES

from .conftest import count_calls, random_curve

INSTALLED = set(available_methods())
# what a refusal must name: the violated target rows, or the missed optimum
TARGET_MISS = r"violates the constraints .*'btd: target'"
NOT_OPTIMAL = r"not optimal: it differs from the closed form"


def _skip_missing(method: str) -> None:
    if method not in INSTALLED:
        pytest.skip(f"{method} is not installed")


def _scaled_problem(scale: float):
    """The solver tests' 'freedom' problem (6 cubic segments, 4 targets) scaled by ``scale``."""
    rng = np.random.default_rng(11)
    traj = random_curve(rng, 6, 3)
    traj = traj.with_control_points(traj.control_points * scale)
    tt = np.linspace(traj.t0, traj.tf, 4)
    return traj, tt, traj(tt) + scale * rng.normal(size=(4, 2))


def _assert_right_or_refused(method: str, traj, tt, targets, refusal: str, **kwargs) -> None:
    """Either a SolverFailedError whose message matches ``refusal`` (the check that caught the
    answer), or ε within the method's tolerance of the closed form, relative to the closed
    form's own size (no floor of 1 m)."""
    exact = deform(traj, tt, targets, **{k: v for k, v in kwargs.items() if k == "soft_weight"})
    try:
        res = deform(traj, tt, targets, method, **kwargs)
    except SolverFailedError as exc:
        assert exc.method == method, (exc.method, method)
        assert re.search(refusal, str(exc)), f"{method} refused for another reason: {exc}"
        return
    size = np.abs(exact.displacements).max()
    assert size > 0, "the closed form does not move: the comparison would be vacuous"
    error = np.abs(res.displacements - exact.displacements).max() / size
    assert error <= TOLERANCES[solver_class(method)], f"{method} returned ε off by {error:.2e}"


def test_tiny_coordinates_do_not_hide_a_missed_target() -> None:
    """1e-5 m coordinates, SCS at its default settings: ε off by 99 % was 'optimal'."""
    _skip_missing("qpsolvers:scs")
    traj, tt, targets = _scaled_problem(1e-5)
    _assert_right_or_refused("qpsolvers:scs", traj, tt, targets, TARGET_MISS, settings="default")


@pytest.mark.parametrize("method", ["qpsolvers:piqp", "qpsolvers:proxqp", "cvxpy:PIQP"])
def test_nanometre_coordinates_are_checked_relative_to_themselves(method: str) -> None:
    """1e-8 m coordinates, tight settings: 0.005–0.05 % target misses were accepted."""
    _skip_missing(method)
    traj, tt, targets = _scaled_problem(1e-8)
    _assert_right_or_refused(method, traj, tt, targets, TARGET_MISS)


def test_a_far_away_corridor_row_does_not_loosen_the_target_check() -> None:
    """One Corridor row 1e4 m away (never active) made a loose OSQP point acceptable."""
    _skip_missing("qpsolvers:osqp")
    traj, tt, targets = _scaled_problem(1.0)
    far = Corridor([[0.0, 1.0]], [1e4])
    loose = {"eps_abs": 1e-3, "eps_rel": 1e-3}
    exact = deform(traj, tt, targets)
    try:
        res = deform(
            traj, tt, targets, "qpsolvers:osqp", [far], settings="default", solver_options=loose
        )
    except SolverFailedError as exc:
        assert "btd: target" in str(exc)
        return
    error = (
        np.abs(res.displacements - exact.displacements).max() / np.abs(exact.displacements).max()
    )
    assert error <= TOLERANCES["first-order"]


def _fast_soft_problem():
    """Heavy soft targets on 1 ms segments (the audit's CLARABEL case)."""
    k = 8
    traj = PiecewiseBezier.line([0.0, 0.0], [1e-2, 0.0], 0.0, k * 1e-3, k=k, degree=3)
    tt = np.linspace(0.0005, k * 1e-3 - 0.0005, k)
    targets = traj(tt) + np.random.default_rng(3).normal(scale=1e-3, size=(k, 2))
    return traj, tt, targets


@pytest.mark.parametrize("weight", [1e4, 1e8])
def test_an_interior_point_answer_far_from_the_closed_form_is_not_optimal(weight: float) -> None:
    """No inequalities: the closed form is the reference of optimality (CLARABEL's 4e-4
    relative error was "optimal")."""
    traj, tt, targets = _fast_soft_problem()
    _assert_right_or_refused("cvxpy:CLARABEL", traj, tt, targets, NOT_OPTIMAL, soft_weight=weight)


def test_the_optimality_refusal_names_the_exact_method() -> None:
    traj, tt, targets = _fast_soft_problem()
    with pytest.raises(SolverFailedError, match=r"not optimal.*method='kkt'") as info:
        deform(traj, tt, targets, "cvxpy:CLARABEL", soft_weight=1e4)
    assert info.value.status == "not optimal"


def test_soft_target_misses_are_reported() -> None:
    traj, tt, targets = _scaled_problem(1.0)
    res = deform(traj, tt, targets, constraints=[SoftTargets(0.5)])
    misses = np.linalg.norm(res.trajectory(tt) - targets, axis=1)
    assert res.residuals["soft_target"] == pytest.approx(misses.max(), rel=1e-9)
    assert misses.max() > 0.1  # a real trade-off, not a residual
    assert res.residuals["target"] == 0.0  # no hard target is left
    assert res.max_residual < 1e-9


# ---------------------------------------------------------------------- plugin contract
class Rows(Constraint):
    """A plugin returning whatever it is given."""

    def __init__(self, matrix, rhs, *, kind="ineq", weight=1.0):
        self.matrix, self.rhs, self.kind_of, self.weight = matrix, rhs, kind, weight

    def terms(self, ctx):
        n = ctx.n_vars
        M = self.matrix(n) if callable(self.matrix) else self.matrix
        if self.kind_of == "cost":
            return ConstraintTerms(costs=[LeastSquares(M, self.rhs, self.weight)])
        return ConstraintTerms(inequalities=[LinearRows(M, self.rhs, name="rows")])

    def violation(self, trajectory, problem=None):
        return -1.0


@pytest.mark.parametrize(
    ("plugin", "match"),
    [
        (Rows(lambda n: sp.csr_matrix(np.full((1, n), np.nan)), np.zeros(1)), "NaN"),
        (Rows(lambda n: sp.identity(n, format="csr"), np.full(3, 1.0)), "shape"),
        (Rows(lambda n: sp.csr_matrix((2, n + 1)), np.zeros(2)), "shape"),
        (Rows(lambda n: sp.identity(n, format="csr"), np.inf, kind="ineq"), "shape|NaN"),
        (Rows(lambda n: sp.identity(n, format="csr"), 0.0, kind="cost", weight=-1.0), "weight"),
    ],
)
@pytest.mark.parametrize("method", ["kkt", "cvxpy:CLARABEL", "qpsolvers:daqp"])
def test_plugin_terms_are_validated_at_assembly(plugin, match, method) -> None:
    """NaN rows gave DAQP "optimal"; weight −1 gave kkt a saddle point labelled optimal."""
    if method != "kkt":
        _skip_missing(method)
    traj, tt, targets = _scaled_problem(1.0)
    if plugin.kind_of == "cost":
        n = traj.k * (traj.degree + 1) * traj.dim
        plugin.rhs = np.zeros(n)
    with pytest.raises(InvalidInputError, match=match) as info:
        deform(traj, tt, targets, method, [plugin])
    assert "Rows" in str(info.value)


class Floor(Constraint):
    """``y ≥ y_min`` on the control points of one segment (instances differ by name)."""

    uses_targets = False

    def __init__(self, y_min: float, segment: int, label: str) -> None:
        self.y_min, self.segment, self.label = y_min, segment, label

    @property
    def name(self) -> str:
        return self.label

    def terms(self, ctx):
        y = ctx.control_points().select(self.segment, slice(None), 1)
        return ConstraintTerms(inequalities=[LinearRows(-y.matrix, y.offset - self.y_min)])

    def violation(self, trajectory, problem=None):
        return -1.0


def test_infeasibility_diagnosis_scales_with_the_number_of_plugins(monkeypatch) -> None:
    """201 plugins took 30 s (two linear passes); bisection needs a few dozen solves."""
    import btd_qp.solve as solve

    traj = PiecewiseBezier.line([0.0, 0.0], [6.0, 0.0], 0.0, 6.0, k=3, degree=3)
    tt = np.array([3.0])
    targets = np.array([[3.0, 0.0]])
    innocent = [Floor(-100.0 - i, i % 3, f"floor{i}") for i in range(199)]
    culprits = [Corridor([[0.0, 1.0]], [-1.0]), TargetTolerance(0.1)]  # y ≤ −1, |T − S| ≤ 0.1
    plugins = [*innocent[:120], culprits[0], *innocent[120:], culprits[1]]
    calls = count_calls(monkeypatch, solve, "setup_handle")
    with pytest.raises(InfeasibleError) as info:
        deform(traj, tt, targets, "cvxpy:CLARABEL", plugins)
    assert set(info.value.conflicting) == {"Corridor", "TargetTolerance"}
    assert calls["n"] <= 40  # the old two passes needed 2 × 201 solves
    calls["n"] = 0
    with pytest.raises(InfeasibleError) as info:
        deform(traj, tt, targets, "cvxpy:CLARABEL", plugins, diagnose=False)
    assert info.value.conflicting == [] and calls["n"] == 1
