"""Every installed cvxpy and qpsolvers method agrees with the closed form.

Tolerances per solver class (``btd_qp.solve.TOLERANCES``, relative to max(1, max|ε|)):
interior-point/direct 1e-6, first-order 1e-4, with the ``settings="high"`` preset.
Methods that are not installed are skipped.
"""

from __future__ import annotations

import numpy as np
import pytest

from btd_qp import PiecewiseBezier, available_methods, cross_check, deform
from btd_qp.backends import Solution, Status, solver_class
from btd_qp.exceptions import (
    InfeasibleError,
    SolverFailedError,
    SolverNotInstalledError,
    UnknownMethodError,
)
from btd_qp.solve import TOLERANCES

from .conftest import random_curve

KNOWN = [
    "cvxpy:CLARABEL",
    "cvxpy:OSQP",
    "cvxpy:SCS",
    "cvxpy:ECOS",
    "cvxpy:PIQP",
    "cvxpy:PROXQP",
    "cvxpy:DAQP",
    "cvxpy:HIGHS",
    "qpsolvers:clarabel",
    "qpsolvers:osqp",
    "qpsolvers:scs",
    "qpsolvers:ecos",
    "qpsolvers:piqp",
    "qpsolvers:proxqp",
    "qpsolvers:daqp",
    "qpsolvers:quadprog",
    "qpsolvers:highs",
]
INSTALLED = set(available_methods())


def _skip_missing(method: str) -> None:
    if method not in INSTALLED:
        pytest.skip(f"{method} is not installed")


def _square_problem():
    times = np.arange(8) * 2.0
    traj = PiecewiseBezier.through_points(np.c_[times, np.zeros(8)], times)
    tt = traj.fig3_target_times()
    v = np.c_[np.zeros(8), np.sin(tt / 14 * np.pi)]
    return traj, tt, traj(tt) + v, {}


def _freedom_problem():
    rng = np.random.default_rng(11)
    traj = random_curve(rng, 6, 3)
    tt = np.linspace(traj.t0, traj.tf, 4)
    return traj, tt, traj(tt) + rng.normal(size=(4, 2)), {}


def _soft_problem():
    traj, tt, targets, _ = _freedom_problem()
    return traj, tt, targets, {"soft_weight": 5.0}


PROBLEMS = {"square": _square_problem, "freedom": _freedom_problem, "soft": _soft_problem}


@pytest.mark.parametrize("family", PROBLEMS)
@pytest.mark.parametrize("method", KNOWN)
def test_method_agrees_with_closed_form(method: str, family: str) -> None:
    _skip_missing(method)
    traj, tt, targets, opts = PROBLEMS[family]()
    ref = deform(traj, tt, targets, **opts)
    res = deform(traj, tt, targets, method=method, **opts)
    scale = max(1.0, np.abs(ref.displacements).max())
    tol = TOLERANCES[solver_class(method)]
    assert np.abs(res.displacements - ref.displacements).max() / scale <= tol
    assert res.cost == pytest.approx(ref.cost, rel=10 * tol, abs=10 * tol)


@pytest.mark.parametrize("method", ["cvxpy:CLARABEL", "qpsolvers:clarabel", "qpsolvers:piqp"])
def test_interior_point_multipliers_match_the_papers_lambda(method: str) -> None:
    _skip_missing(method)
    traj, tt, targets, _ = _freedom_problem()
    ref = deform(traj, tt, targets)
    res = deform(traj, tt, targets, method=method)
    assert res.multipliers is not None
    scale = max(1.0, np.abs(ref.multipliers).max())
    np.testing.assert_allclose(res.multipliers, ref.multipliers, atol=1e-5 * scale)


def test_cross_check_reports_every_installed_method() -> None:
    traj, tt, targets, _ = _freedom_problem()
    report = cross_check(traj, tt, targets)
    assert report.reference == "kkt"
    assert {r.method for r in report.rows} == INSTALLED
    assert report.all_agree
    assert "| kkt |" in report.table()


def test_success_with_a_violating_point_is_rejected(monkeypatch) -> None:
    traj, tt, targets, _ = _freedom_problem()

    def liar(self, warm=False, time_limit=None):
        n = self._problem.P.shape[0]
        return Solution(x=np.zeros(n), status=Status.OPTIMAL, solver_status="optimal")

    monkeypatch.setattr("btd_qp.backends.qpsolvers_.QpsolversHandle.solve", liar)
    with pytest.raises(SolverFailedError, match="violates the constraints") as info:
        deform(traj, tt, targets, method="qpsolvers:osqp")
    assert info.value.status == "constraint violation"


def test_solver_failure_reports_its_status() -> None:
    _skip_missing("cvxpy:SCS")
    traj, tt, targets, _ = _freedom_problem()
    with pytest.raises(SolverFailedError) as info:
        deform(
            traj,
            tt,
            targets,
            method="cvxpy:SCS",
            settings="default",
            solver_options={"max_iters": 1, "eps_abs": 1e-12, "eps_rel": 1e-12},
        )
    assert info.value.method == "cvxpy:SCS"
    assert info.value.status


def test_unknown_method_lists_installed_ones() -> None:
    traj, tt, targets, _ = _square_problem()
    with pytest.raises(UnknownMethodError, match="installed: kkt"):
        deform(traj, tt, targets, method="gradient-descent")


@pytest.mark.parametrize("method", ["qpsolvers:gurobi", "cvxpy:MOSEK"])
def test_missing_solver_says_how_to_install(method: str) -> None:
    if method in INSTALLED:
        pytest.skip(f"{method} happens to be installed")
    traj, tt, targets, _ = _square_problem()
    with pytest.raises(SolverNotInstalledError, match="pip install"):
        deform(traj, tt, targets, method=method)


@pytest.mark.parametrize(
    "method",
    [
        "qpsolvers:clarabel",
        "qpsolvers:osqp",
        "qpsolvers:piqp",
        "qpsolvers:proxqp",
        "qpsolvers:scs",
        "qpsolvers:quadprog",
        "cvxpy:CLARABEL",
        "cvxpy:OSQP",
    ],
)
def test_infeasibility_is_classified_on_every_backend(method: str) -> None:
    """Hard targets outside a corridor: the solver's own status must surface as infeasible."""
    _skip_missing(method)
    import btd_qp.constraints as constraints

    traj, tt, targets, _ = _freedom_problem()
    # the corridor y <= min(target y) - 1 excludes every hard target
    corridor = constraints.Corridor(np.array([[0.0, 1.0]]), np.array([targets[:, 1].min() - 1]))
    with pytest.raises(InfeasibleError) as info:
        deform(traj, tt, targets, method=method, constraints=[corridor])
    assert info.value.method == method


@pytest.mark.parametrize("method", ["cvxpy:HIGHS", "qpsolvers:highs"])
def test_highs_prints_nothing_on_stdout(method: str) -> None:
    """``--json`` output must stay parseable: HiGHS' banner is silenced (fresh process)."""
    _skip_missing(method)
    import subprocess
    import sys

    code = (
        "from btd_qp.examples import fig2_example; from btd_qp import deform; "
        "ex = fig2_example(); "
        f"deform(ex.trajectory, ex.target_times, ex.targets, method={method!r})"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout == ""
