"""Backend for every installed qpsolvers backend: ``method="qpsolvers:<solver>"`` (QPs only)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ..qp import ConvexProgram
from .base import Backend, HandleBase, SetupRequest, Solution, Status, run_solver, solver_error

__all__ = ["QpsolversBackend"]

# Option that sets each backend's time limit [s] (backends absent here have none).
_TIME_LIMIT_OPTION = {
    "clarabel": "time_limit",
    "osqp": "time_limit",
    "scs": "time_limit_secs",
    "highs": "time_limit",
    "gurobi": "TimeLimit",
}


def _raw_status(extras: dict[str, Any]) -> str:
    """The backend's own status from qpsolvers' ``extras`` (their layouts differ)."""
    for key in ("status", "infostring"):
        if key in extras:
            return str(extras[key])
    info = extras.get("info")
    status = getattr(info, "status", None)
    if status is not None:
        return str(getattr(status, "name", status))
    return ""


def classify(raw: str, found: bool, no_point: bool, has_inequalities: bool) -> Status:
    """:class:`Status` from a solver's own status words (the solvers' vocabularies differ)."""
    low = raw.lower()
    if found:
        return Status.INACCURATE if "inaccurate" in low or "almost" in low else Status.OPTIMAL
    if "infeasible" in low or "unbounded" in low:
        return Status.INFEASIBLE
    if ("time" in low and "limit" in low) or "maxtime" in low:
        return Status.TIME_LIMIT
    if "error" in low:
        return Status.ERROR
    # no point on a problem with inequalities (e.g. quadprog's "inconsistent constraints")
    return Status.INFEASIBLE if has_inequalities and no_point else Status.FAILED


class QpsolversBackend(Backend):
    """Every installed qpsolvers backend."""

    family = "qpsolvers"

    def solvers(self) -> list[str]:
        try:
            import qpsolvers
        except ImportError:
            return []
        return sorted(qpsolvers.available_solvers)

    def known(self) -> list[str]:
        try:
            import qpsolvers.solvers as mod
        except ImportError:
            return []
        suffix = "_solve_problem"
        return sorted(n[: -len(suffix)] for n in dir(mod) if n.endswith(suffix))

    def canonical(self, solver: str) -> str:
        return solver.lower()

    def install_hint(self, solver: str) -> str:
        return f"pip install 'qpsolvers[{solver}]' (or pip install 'btd-qp[solvers]')"

    def time_limit_options(self, solver: str, seconds: float) -> dict[str, Any] | None:
        key = _TIME_LIMIT_OPTION.get(solver)
        return None if key is None else {key: seconds}


class QpsolversHandle(HandleBase):
    """A ``qpsolvers.Problem``; an update replaces it (qpsolvers rebuilds per solve anyway)."""

    family = "qpsolvers"
    time_limited = frozenset(_TIME_LIMIT_OPTION)

    def __init__(self, program: ConvexProgram, request: SetupRequest) -> None:
        import qpsolvers

        super().__init__(request)
        self._sparse = self.solver in qpsolvers.sparse_solvers
        self._last_x: np.ndarray | None = None
        self.update(program)

    def update(self, program: ConvexProgram) -> None:
        import qpsolvers

        t0 = time.perf_counter()
        conv = (lambda m: m.tocsc()) if self._sparse else (lambda m: m.toarray())
        has_g = program.G.shape[0] > 0
        self._problem = qpsolvers.Problem(
            conv(program.P),
            program.q,
            conv(program.G) if has_g else None,
            program.h if has_g else None,
            conv(program.A),
            program.b,
        )
        self._has_ineq = program.has_inequalities
        self._n_ineq = program.G.shape[0]
        self._setup_time = time.perf_counter() - t0

    def solve(self, warm: bool = False, time_limit: float | None = None) -> Solution:
        import qpsolvers

        opts = dict(self.options)
        if time_limit is not None and self.native_limit:
            opts[_TIME_LIMIT_OPTION[self.solver]] = time_limit
        initvals = self._last_x if warm else None
        t1 = time.perf_counter()
        try:
            sol = run_solver(
                lambda: qpsolvers.solve_problem(
                    self._problem, solver=self.solver, initvals=initvals, **opts
                ),
                self,
                time_limit,
            )
        except Exception as exc:  # a backend crash is a failed solve, not a crash of the caller
            if getattr(exc, "status", None) == Status.TIME_LIMIT:
                raise
            return solver_error(exc, self._setup_time, t1)
        t2 = time.perf_counter()
        x = None if sol.x is None else np.asarray(sol.x, dtype=np.float64).ravel()
        found = bool(sol.found) and x is not None and bool(np.isfinite(x).all())
        extras = getattr(sol, "extras", {}) or {}
        raw = _raw_status(extras) or ("found" if found else "not found")
        iters = None
        info = extras.get("info")
        for key in ("iter", "iters", "num_iters", "iterations"):
            if info is not None and hasattr(info, key):
                iters = getattr(info, key)
                break
        if found:
            self._last_x = x

        def vec(v: Any, size: int) -> np.ndarray | None:
            if v is None:
                return None if size else np.zeros(0)
            arr = np.asarray(v, dtype=np.float64).ravel()
            return arr if arr.shape == (size,) and np.isfinite(arr).all() else None

        return self._solution(
            x,
            classify(raw, found, x is None, self._has_ineq),
            raw,
            (vec(sol.y, self._problem.A.shape[0]), vec(sol.z, self._n_ineq), []),
            solve_time=t2 - t1,
            iterations=None if iters is None else int(iters),
            info={"sparse": self._sparse},
        )


QpsolversBackend.handle = QpsolversHandle
