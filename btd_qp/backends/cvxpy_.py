"""Backend for every installed cvxpy solver: ``method="cvxpy:<SOLVER>"``."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ..exceptions import SolverNotInstalledError, UnknownMethodError, UnsupportedConstraintError
from ..qp import ConvexProgram
from .base import BackendSolution, silence_highs_banner
from .qpsolvers_ import _osqp_polish_key

__all__ = ["cvxpy_conic_solvers", "cvxpy_solve", "cvxpy_solvers", "high_accuracy_cvxpy"]

# cvxpy solvers that are mixed-integer or LP-only wrappers, not useful for BTD.
_EXCLUDED = {"ECOS_BB", "GLPK", "GLPK_MI", "CBC", "SCIPY", "GLOP", "PDLP", "SCIP", "SDPA"}


def _defines() -> tuple[set[str], set[str]]:
    import cvxpy as cp
    from cvxpy.reductions.solvers.defines import QP_SOLVERS, SOLVER_MAP_CONIC

    installed = set(cp.installed_solvers())
    qp = {s for s in QP_SOLVERS if s in installed} - _EXCLUDED
    soc = {
        name
        for name, solver in SOLVER_MAP_CONIC.items()
        if name in installed
        and name not in _EXCLUDED
        and any(c.__name__ == "SOC" for c in solver.SUPPORTED_CONSTRAINTS)
    }
    return qp, soc


def cvxpy_solvers() -> list[str]:
    """Installed cvxpy solvers that can take a BTD problem (QP or SOC), sorted."""
    try:
        qp, soc = _defines()
    except ImportError:
        return []
    return sorted(qp | soc)


def cvxpy_conic_solvers() -> list[str]:
    """Installed cvxpy solvers that support second-order cones."""
    try:
        return sorted(_defines()[1])
    except ImportError:
        return []


def high_accuracy_cvxpy(solver: str) -> dict[str, Any]:
    """Tight tolerances for ``solver`` (the ``settings="high"`` preset)."""
    return {
        "OSQP": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 200_000, _osqp_polish_key(): True},
        "SCS": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200_000},
        "CLARABEL": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
        "ECOS": {"abstol": 1e-10, "reltol": 1e-10, "feastol": 1e-10, "max_iters": 500},
        "PIQP": {
            "eps_abs": 1e-10,
            "eps_rel": 1e-10,
            "eps_duality_gap_abs": 1e-10,
            "eps_duality_gap_rel": 1e-10,
        },
        "PROXQP": {"eps_abs": 1e-10, "eps_rel": 0.0},
    }.get(solver, {})


def cvxpy_solve(
    program: ConvexProgram, solver: str, warm_start: bool = False, **options: Any
) -> BackendSolution:
    """Solve ``program`` with cvxpy and ``solver`` (options go to the solver)."""
    try:
        import cvxpy as cp
    except ImportError as exc:  # pragma: no cover - cvxpy is a core dependency
        raise SolverNotInstalledError("cvxpy is not installed: pip install cvxpy") from exc
    solver = solver.upper()
    qp, soc = _defines()
    if solver not in qp | soc:
        if solver in cp.installed_solvers():
            raise UnknownMethodError(f"cvxpy solver {solver} cannot solve a QP/SOCP")
        raise SolverNotInstalledError(
            f"cvxpy solver {solver} is not installed. Installed: {sorted(qp | soc)}. "
            f"Install it, e.g. pip install {solver.lower()} (or pip install 'btd-qp[solvers]')"
        )
    if program.cones and solver not in soc:
        names = sorted({name for kind, name, *_ in program.groups if kind == "soc"})
        raise UnsupportedConstraintError(
            f"cvxpy:{solver} is a QP solver and cannot take the second-order cones of "
            f"{', '.join(names)}; use one of {sorted(soc)}"
        )
    if solver == "HIGHS":
        silence_highs_banner()
    t0 = time.perf_counter()
    x = cp.Variable(program.n_vars)
    objective = 0.5 * cp.quad_form(x, cp.psd_wrap(program.P)) + program.q @ x
    eq = program.A @ x == program.b
    cons: list[Any] = [eq]
    if program.G.shape[0]:
        cons.append(program.G @ x <= program.h)
    for cone in program.cones:
        lhs = cp.reshape(cone.F @ x + cone.g, (cone.count, cone.dim), order="C")
        cons.append(cp.SOC(cone.c @ x + cone.e, lhs, axis=1))
    prob = cp.Problem(cp.Minimize(objective), cons)
    t1 = time.perf_counter()
    try:
        prob.solve(solver=solver, warm_start=warm_start, **options)
    except cp.error.SolverError as exc:
        t2 = time.perf_counter()
        return BackendSolution(
            None, f"solver error: {exc}", False, setup_time=t1 - t0, solve_time=t2 - t1
        )
    t2 = time.perf_counter()
    stats = prob.solver_stats
    status = str(prob.status)
    ok = status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and x.value is not None
    return BackendSolution(
        x=None if x.value is None else np.asarray(x.value, dtype=np.float64).ravel(),
        status=status,
        success=ok,
        eq_duals=None if eq.dual_value is None else np.asarray(eq.dual_value).ravel(),
        iterations=getattr(stats, "num_iters", None),
        setup_time=t1 - t0,
        solve_time=t2 - t1,
        info={
            "solver_time": getattr(stats, "solve_time", None),
            "inaccurate": status == cp.OPTIMAL_INACCURATE,
        },
    )
