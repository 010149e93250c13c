"""Backend for every installed qpsolvers backend: ``method="qpsolvers:<solver>"``."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ..exceptions import SolverNotInstalledError
from ..qp import ConvexProgram, require_linear
from .base import BackendSolution, silence_highs_banner

__all__ = ["high_accuracy_qpsolvers", "qpsolvers_solve", "qpsolvers_solvers"]


def qpsolvers_solvers() -> list[str]:
    """Installed qpsolvers backends, sorted."""
    try:
        import qpsolvers
    except ImportError:
        return []
    return sorted(qpsolvers.available_solvers)


def high_accuracy_qpsolvers(solver: str) -> dict[str, Any]:
    """Tight tolerances for ``solver`` (the ``settings="high"`` preset)."""
    return {
        "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 200_000, _osqp_polish_key(): True},
        "scs": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200_000},
        "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
        "piqp": {
            "eps_abs": 1e-10,
            "eps_rel": 1e-10,
            "eps_duality_gap_abs": 1e-10,
            "eps_duality_gap_rel": 1e-10,
        },
        "proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0},
        "ecos": {"abstol": 1e-10, "reltol": 1e-10, "feastol": 1e-10, "max_iters": 500},
    }.get(solver, {})


def _status(extras: dict[str, Any]) -> str:
    """The backend's own status from qpsolvers' ``extras`` (their layouts differ)."""
    for key in ("status", "infostring"):
        if key in extras:
            return str(extras[key])
    info = extras.get("info")
    status = getattr(info, "status", None)
    if status is not None:
        return str(getattr(status, "name", status))
    return ""


def _osqp_polish_key() -> str:
    """osqp >= 1.0 renamed ``polish`` to ``polishing``."""
    try:
        from importlib.metadata import version

        major = int(version("osqp").split(".")[0])
    except Exception:  # pragma: no cover - metadata unavailable
        return "polish"
    return "polishing" if major >= 1 else "polish"


def qpsolvers_solve(
    program: ConvexProgram, solver: str, initvals: np.ndarray | None = None, **options: Any
) -> BackendSolution:
    """Solve ``program`` (no cones) with qpsolvers' ``solver``; options go to the solver."""
    import qpsolvers

    solver = solver.lower()
    if solver not in qpsolvers.available_solvers:
        raise SolverNotInstalledError(
            f"qpsolvers backend {solver!r} is not installed. Installed: "
            f"{sorted(qpsolvers.available_solvers)}. Install it, e.g. "
            f"pip install 'qpsolvers[{solver}]' (or pip install 'btd-qp[solvers]')"
        )
    require_linear(program, f"qpsolvers:{solver}")
    if solver == "highs":
        silence_highs_banner()
    t0 = time.perf_counter()
    sparse = solver in qpsolvers.sparse_solvers
    conv = (lambda m: m.tocsc()) if sparse else (lambda m: m.toarray())
    has_g = program.G.shape[0] > 0
    problem = qpsolvers.Problem(
        conv(program.P),
        program.q,
        conv(program.G) if has_g else None,
        program.h if has_g else None,
        conv(program.A),
        program.b,
    )
    t1 = time.perf_counter()
    try:
        sol = qpsolvers.solve_problem(problem, solver=solver, initvals=initvals, **options)
    except Exception as exc:  # a backend crash is a failed solve, not a crash of the caller
        t2 = time.perf_counter()
        return BackendSolution(
            None,
            f"solver error: {type(exc).__name__}: {exc}",
            False,
            setup_time=t1 - t0,
            solve_time=t2 - t1,
        )
    t2 = time.perf_counter()
    x = None if sol.x is None else np.asarray(sol.x, dtype=np.float64).ravel()
    found = bool(sol.found) and x is not None and bool(np.isfinite(x).all())
    extras = getattr(sol, "extras", {}) or {}
    iters = None
    for key in ("iter", "iters", "num_iters", "iterations"):
        info = extras.get("info")
        if info is not None and hasattr(info, key):
            iters = getattr(info, key)
            break
    return BackendSolution(
        x=x,
        status="optimal" if found else (_status(extras) or "not found"),
        success=found,
        eq_duals=None if sol.y is None else np.asarray(sol.y, dtype=np.float64).ravel(),
        iterations=None if iters is None else int(iters),
        setup_time=t1 - t0,
        solve_time=t2 - t1,
        info={"sparse": sparse},
    )
