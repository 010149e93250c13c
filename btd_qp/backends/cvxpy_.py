"""Backend for every installed cvxpy solver: ``method="cvxpy:<SOLVER>"``.

One model builder for both uses: with ``reusable=False`` (``deform``) the data enter as
constants; with ``reusable=True`` (``CompiledDeformation``) every number that may change is a
``cp.Parameter`` (matrices through their fixed sparsity patterns), so the problem is DPP and
re-solving skips cvxpy's compilation.
"""

from __future__ import annotations

import functools
import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..exceptions import ConfigurationError
from ..qp import ConvexProgram
from ._patterns import Pattern, PatternGrew, block_patterns, block_values, changed_matrices
from .base import Backend, HandleBase, SetupRequest, Solution, Status, run_solver, solver_error

__all__ = ["CvxpyBackend", "CvxpyHandle"]

# cvxpy solvers that are mixed-integer or LP-only wrappers, not useful for BTD.
_EXCLUDED = {"ECOS_BB", "GLPK", "GLPK_MI", "CBC", "SCIPY", "GLOP", "PDLP", "SCIP", "SDPA"}
# Solvers that need a licence: probed once with a tiny problem before being listed.
LICENSED = {"MOSEK", "GUROBI", "CPLEX", "XPRESS", "COPT", "KNITRO", "NAG"}
# Option that sets each solver's time limit [s] (solvers absent here have none).
_TIME_LIMIT_OPTION = {
    "CLARABEL": "time_limit",
    "OSQP": "time_limit",
    "SCS": "time_limit_secs",
    "HIGHS": "time_limit",
    "MOSEK": "mosek_params",
}


@functools.cache
def _licence_works(solver: str) -> bool:
    """Solve a one-variable QP with ``solver`` (cached): False when it cannot run here."""
    import cvxpy as cp

    x = cp.Variable(1)
    try:
        cp.Problem(cp.Minimize(cp.sum_squares(x - 1.0)), [x >= 0]).solve(solver=solver)
    except Exception:  # any failure: licence missing or expired, broken install
        return False
    return x.value is not None


@functools.cache
def _defines() -> tuple[frozenset[str], frozenset[str], frozenset[str]]:
    """(QP solvers, SOC solvers, installed but unusable) among the installed ones."""
    import cvxpy as cp
    from cvxpy.reductions.solvers.defines import QP_SOLVERS, SOLVER_MAP_CONIC

    installed = set(cp.installed_solvers()) - _EXCLUDED
    qp = {s for s in QP_SOLVERS if s in installed}
    soc = {
        name
        for name, solver in SOLVER_MAP_CONIC.items()
        if name in installed and any(c.__name__ == "SOC" for c in solver.SUPPORTED_CONSTRAINTS)
    }
    unusable = {s for s in (qp | soc) & LICENSED if not _licence_works(s)}
    return frozenset(qp - unusable), frozenset(soc - unusable), frozenset(unusable)


class CvxpyBackend(Backend):
    """Every installed cvxpy solver that takes a QP or an SOCP."""

    family = "cvxpy"

    def solvers(self) -> list[str]:
        try:
            qp, soc, _ = _defines()
        except ImportError:
            return []
        return sorted(qp | soc)

    def known(self) -> list[str]:
        try:
            import cvxpy.settings
        except ImportError:  # pragma: no cover - cvxpy is a core dependency
            return []
        return sorted(set(cvxpy.settings.SOLVERS) - _EXCLUDED)

    def canonical(self, solver: str) -> str:
        return solver.upper()

    def unusable(self, solver: str) -> str | None:
        """Why an installed ``solver`` cannot be used here, or ``None``."""
        try:
            if solver in _defines()[2]:
                return f"cvxpy:{solver} is installed but does not run here (no valid licence?)"
        except ImportError:  # pragma: no cover
            return None
        return None

    def takes_cones(self, solver: str) -> bool:
        try:
            return solver in _defines()[1]
        except ImportError:  # pragma: no cover
            return False

    def install_hint(self, solver: str) -> str:
        return f"pip install {solver.lower()} (or pip install 'btd-qp[solvers]')"

    def time_limit_options(self, solver: str, seconds: float) -> dict[str, Any] | None:
        key = _TIME_LIMIT_OPTION.get(solver)
        if key is None:
            return None
        if solver == "MOSEK":
            return {"mosek_params": {"MSK_DPAR_OPTIMIZER_MAX_TIME": seconds}}
        return {key: seconds}


class CvxpyHandle(HandleBase):
    """A cvxpy problem built once (constants, or DPP parameters when reusable)."""

    family = "cvxpy"
    time_limited = frozenset(_TIME_LIMIT_OPTION)

    def __init__(self, program: ConvexProgram, request: SetupRequest) -> None:
        import cvxpy as cp

        super().__init__(request)
        reusable = self.reusable = request.reusable
        patterns = request.patterns
        t0 = time.perf_counter()
        blocks = program.blocks
        self.patterns: list[tuple[Pattern, ...]] | None = (
            (patterns or block_patterns(blocks)) if reusable else None
        )
        x = cp.Variable(program.n_vars)
        self.x = x
        self.q = cp.Parameter(program.n_vars) if reusable else None
        self._mat_params: list[list[Any]] = []
        self._vec_params: list[list[Any]] = []
        q_term = self.q if reusable else program.q0
        objective = 0.5 * cp.quad_form(x, cp.psd_wrap(program.P0)) + q_term @ x
        self.eq: list[Any] = []
        self.ineq: list[Any] = []
        self.soc: list[Any] = []
        for i, b in enumerate(blocks):
            times = [self._times(i, j, m, x) for j, m in enumerate(b.mats)]
            vecs = [self._vector(i, v) for v in b.vecs]
            if b.kind == "eq":
                self.eq.append(times[0] == vecs[0])
            elif b.kind == "ineq":
                self.ineq.append(times[0] <= vecs[0])
            elif b.kind == "soc":
                lhs = cp.reshape(times[0] + vecs[0], (b.rows, b.dim), order="C")
                self.soc.append(cp.SOC(times[1] + vecs[1], lhs, axis=1))
            else:
                objective = objective + cp.sum_squares(times[0] - vecs[0])
        self.problem = cp.Problem(cp.Minimize(objective), [*self.eq, *self.ineq, *self.soc])
        if reusable and not self.problem.is_dpp():  # pragma: no cover - built DPP above
            raise ConfigurationError("internal error: the reusable cvxpy problem is not DPP")
        self._setup_time = time.perf_counter() - t0
        self._pending_setup = self._setup_time
        self._blocks: list[Any] = [None] * len(blocks)
        if reusable:
            self.update(program)

    # -- model building: constants, or parameters on fixed patterns
    def _ensure(self, store: list[list[Any]], i: int) -> list[Any]:
        while len(store) <= i:
            store.append([])
        return store[i]

    def _times(self, i: int, j: int, matrix: sp.csr_matrix, x: Any) -> Any:
        """``M x``: a constant product, or ``R (p ∘ (C x))`` with ``p`` the pattern values."""
        import cvxpy as cp

        params = self._ensure(self._mat_params, i)
        if not self.reusable or i == 0:
            # the BTD rows (block 0) depend only on the layout: a constant even when reusable
            if self.reusable:
                params.append(None)
                self._fixed = matrix
            return matrix @ x
        pattern = self.patterns[i][j]  # type: ignore[index]
        if pattern.nnz == 0:
            params.append(None)
            return cp.Constant(np.zeros(pattern.shape[0]))
        nnz = pattern.nnz
        gather = sp.csr_matrix(
            (np.ones(nnz), (np.arange(nnz), pattern.cols)), shape=(nnz, pattern.shape[1])
        )
        scatter = sp.csr_matrix(
            (np.ones(nnz), (pattern.rows, np.arange(nnz))), shape=(pattern.shape[0], nnz)
        )
        par = cp.Parameter(nnz)
        params.append(par)
        return scatter @ cp.multiply(par, gather @ x)

    def _vector(self, i: int, value: np.ndarray) -> Any:
        import cvxpy as cp

        if not self.reusable:
            return value
        par = cp.Parameter(value.shape[0])
        self._ensure(self._vec_params, i).append(par)
        return par

    def update(self, program: ConvexProgram) -> None:
        """Set every parameter from ``program`` (raises ``PatternGrew``)."""
        if not self.reusable:
            raise ConfigurationError("this cvxpy handle was not set up as reusable")
        t0 = time.perf_counter()
        assert self.q is not None and self.patterns is not None
        self.q.value = program.q0
        self._r = program.r0
        changed = changed_matrices(self._blocks, program.blocks)
        if program.blocks[0].mats[0] is not self._fixed:  # other BTD rows: another layout
            raise PatternGrew("btd")
        values = block_values(
            [program.blocks[i] for i in changed], [self.patterns[i] for i in changed]
        )
        for i, vals in zip(changed, values, strict=True):
            for par, val in zip(self._mat_params[i], vals, strict=True):
                if par is not None:
                    par.value = val
        for i, block in enumerate(program.blocks):
            if block is not self._blocks[i]:
                for par, val in zip(self._vec_params[i], block.vecs, strict=True):
                    par.value = val
        self._blocks = program.blocks
        self._setup_time = time.perf_counter() - t0 + self._pending_setup
        self._pending_setup = 0.0

    def prepare(self) -> None:
        """Canonicalise now (cached by the problem for the solves), so that a timed setup
        includes it."""
        self.problem.get_problem_data(self.solver)

    def solve(self, warm: bool = False, time_limit: float | None = None) -> Solution:
        import cvxpy as cp

        opts = dict(self.options)
        if time_limit is not None and self.native_limit:
            opts.update(CvxpyBackend().time_limit_options(self.solver, time_limit) or {})

        def run() -> None:
            self.problem.solve(solver=self.solver, warm_start=warm, **opts)

        t1 = time.perf_counter()
        try:
            run_solver(run, self, time_limit)
        except cp.error.SolverError as exc:
            return solver_error(exc, self._setup_time, t1)
        t2 = time.perf_counter()
        raw = str(self.problem.status)
        status = {
            cp.OPTIMAL: Status.OPTIMAL,
            cp.OPTIMAL_INACCURATE: Status.INACCURATE,
            cp.INFEASIBLE: Status.INFEASIBLE,
            cp.INFEASIBLE_INACCURATE: Status.INFEASIBLE,
            cp.UNBOUNDED: Status.INFEASIBLE,
            cp.UNBOUNDED_INACCURATE: Status.INFEASIBLE,
            cp.USER_LIMIT: Status.TIME_LIMIT,
        }.get(raw, Status.FAILED)
        xv = self.x.value
        stats = self.problem.solver_stats

        def duals(cons: list[Any]) -> np.ndarray | None:
            vals = [c.dual_value for c in cons]
            if any(v is None for v in vals):
                return None
            return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in vals])

        cone_duals = None
        if self.soc and all(c.dual_value is not None for c in self.soc):
            cone_duals = [
                (np.asarray(w, float).ravel(), np.asarray(u, float).ravel())
                for w, u in (c.dual_value for c in self.soc)
            ]
        return self._solution(
            None if xv is None else np.asarray(xv, dtype=np.float64).ravel(),
            status,
            raw,
            (
                duals(self.eq),
                duals(self.ineq) if self.ineq else np.zeros(0),
                cone_duals if self.soc else [],
            ),
            solve_time=t2 - t1,
            iterations=getattr(stats, "num_iters", None),
            solver_time=getattr(stats, "solve_time", None),
        )


CvxpyBackend.handle = CvxpyHandle
