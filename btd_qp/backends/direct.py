"""Backend ``"direct:clarabel"`` / ``"direct:osqp"``: the solver driven without a modelling layer.

The program's blocks are stacked once into one constraint matrix ``K`` (rows: equalities,
inequalities, then the cones as ``(t, X) = b − K x``); an update writes the new numbers into
``K``'s data array at precomputed positions and calls the solver's own ``update`` — no
rebuild. Clarabel takes cones; OSQP is a QP solver (cones are refused before setup).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..exceptions import ConfigurationError
from ..qp import ConvexProgram
from ._patterns import Pattern, block_patterns, block_values, changed_matrices
from .base import (
    NO_DUALS,
    Backend,
    Duals,
    HandleBase,
    SetupRequest,
    Solution,
    Status,
    osqp_polish_key,
    run_solver,
)

__all__ = ["DirectBackend"]

_SOLVERS = ("clarabel", "osqp")
_CLARABEL_STATUS = {
    "Solved": Status.OPTIMAL,
    "AlmostSolved": Status.INACCURATE,
    "PrimalInfeasible": Status.INFEASIBLE,
    "DualInfeasible": Status.INFEASIBLE,
    "AlmostPrimalInfeasible": Status.INFEASIBLE,
    "AlmostDualInfeasible": Status.INFEASIBLE,
    "MaxTime": Status.TIME_LIMIT,
}


def _from_list(values: list[float]) -> NDArray[np.float64]:
    """Clarabel's answer (a list of floats) as an array (``np.fromiter``: the fastest)."""
    return np.fromiter(values, np.float64, len(values))


def _stack(
    blocks: list[tuple[Pattern, NDArray[np.intp]]], n_rows: int, n: int
) -> tuple[sp.csc_matrix, list[NDArray[np.intp]]]:
    """Stack patterns (each with its target rows) into one CSC matrix.

    Returns the matrix (placeholder values) and, per block, the positions of its pattern
    entries in the CSC ``data`` array.
    """
    rows, cols, marks = [], [], []
    start = 0
    for pat, target_rows in blocks:
        rows.append(target_rows[pat.rows])
        cols.append(pat.cols)
        marks.append(np.arange(start, start + pat.nnz))
        start += pat.nnz
    if start == 0:
        return sp.csc_matrix((n_rows, n)), [np.zeros(0, dtype=np.intp) for _ in blocks]
    m = np.concatenate(marks).astype(np.float64) + 1.0  # 1-based: no zero marks
    mat = sp.csc_matrix((m, (np.concatenate(rows), np.concatenate(cols))), shape=(n_rows, n))
    if mat.nnz != start:  # pragma: no cover - blocks never overlap
        raise ConfigurationError("internal error: overlapping blocks in the stacked matrix")
    order = np.empty(start, dtype=np.intp)
    order[mat.data.astype(np.intp) - 1] = np.arange(start)
    positions, s0 = [], 0
    for pat, _ in blocks:
        positions.append(order[s0 : s0 + pat.nnz])
        s0 += pat.nnz
    return mat, positions


class DirectHandle(HandleBase):
    """Clarabel or OSQP set up once on a program's structure; data updated per call."""

    family = "direct"
    time_limited = frozenset(_SOLVERS)  # both have a time limit of their own

    def __init__(self, program: ConvexProgram, request: SetupRequest) -> None:
        super().__init__(request)
        t0 = time.perf_counter()
        blocks = program.blocks
        self.patterns: list[tuple[Pattern, ...]] = request.patterns or block_patterns(blocks)
        n = program.n_vars
        order = (
            [i for i, b in enumerate(blocks) if b.kind == "eq"]
            + [i for i, b in enumerate(blocks) if b.kind == "ineq"]
            + [i for i, b in enumerate(blocks) if b.kind == "soc"]
        )
        placed: list[tuple[Pattern, NDArray[np.intp]]] = []
        self._slots: list[tuple[int, int, int, float]] = []  # (block, matrix, placed, sign)
        self._rows: dict[tuple[int, int], NDArray[np.intp]] = {}
        r = 0
        cone_dims: list[int] = []
        for i in order:
            b = blocks[i]
            if b.kind in ("eq", "ineq"):
                rr = np.arange(r, r + b.rows)
                self._slots.append((i, 0, len(placed), 1.0))
                placed.append((self.patterns[i][0], rr))
                self._rows[(i, 0)] = rr
                r += b.rows
            else:
                base = r + np.arange(b.rows) * (b.dim + 1)
                f_rows = (base[:, None] + 1 + np.arange(b.dim)[None, :]).ravel()
                self._slots.append((i, 0, len(placed), -1.0))
                placed.append((self.patterns[i][0], f_rows))
                self._slots.append((i, 1, len(placed), -1.0))
                placed.append((self.patterns[i][1], base))
                self._rows[(i, 0)] = f_rows
                self._rows[(i, 1)] = base
                cone_dims += [b.dim + 1] * b.rows
                r += b.rows * (b.dim + 1)
        self.n_rows = r
        self.n_eq = sum(blocks[i].rows for i in order if blocks[i].kind == "eq")
        self.n_ineq = sum(blocks[i].rows for i in order if blocks[i].kind == "ineq")
        self._order = order
        # where each block's right-hand side goes (a slice where its rows are consecutive)
        self._rhs_at = {
            key: slice(int(rr[0]), int(rr[-1]) + 1)
            if rr.size and np.array_equal(rr, np.arange(rr[0], rr[-1] + 1))
            else rr
            for key, rr in self._rows.items()
        }
        self._cone_dims = cone_dims
        self._kinds = [b.kind for b in blocks]
        self.K, self._positions = _stack(placed, r, n)
        self._Kdata = np.zeros(self.K.nnz)
        self._has_costs = any(b.kind == "cost" for b in blocks)
        # P's pattern: P0 plus the structural pattern of every F'ᵀF'
        P_struct = abs(program.P0).tocsc()
        for b, pats in zip(blocks, self.patterns, strict=True):
            if b.kind == "cost":
                F = pats[0].matrix(np.ones(pats[0].nnz))
                P_struct = P_struct + F.T @ F
        self._P_pattern = Pattern(sp.triu(P_struct))
        # OSQP/Clarabel take P's values in CSC order; the pattern keeps them row-major
        pat = self._P_pattern
        marks = sp.csc_matrix(
            (np.arange(1.0, pat.nnz + 1.0), (pat.rows, pat.cols)), shape=pat.shape
        )
        self._P_indices, self._P_indptr = marks.indices, marks.indptr
        self._P_order = marks.data.astype(np.intp) - 1
        self._pv0 = self._P_values(program.P0)
        self._blocks: list[Any] = [None] * len(blocks)
        self._solver: Any = None
        self._cone_ranges = [
            (i, self._rows[(i, 1)], self._rows[(i, 0)]) for i in order if blocks[i].kind == "soc"
        ]
        # every cone batch's (t rows, X rows) in one gather, then split by slices (views)
        # every batch's t rows, then every batch's X rows, in one gather: the batches' (w, u)
        # are slices of it, and all w (all u) side by side
        t_parts = [t_rows for _, t_rows, _ in self._cone_ranges]
        x_parts = [x_rows for _, _, x_rows in self._cone_ranges]
        parts = t_parts + x_parts
        self._cone_take = np.concatenate(parts) if parts else np.zeros(0, np.intp)
        self._n_cone_t = sum(rr.size for rr in t_parts)
        cuts = np.cumsum([0, *[rr.size for rr in parts]]).tolist()
        n_b = len(t_parts)
        self._cone_spans = [  # per batch (w, u): slices of the gathered rows
            (slice(cuts[j], cuts[j + 1]), slice(cuts[n_b + j], cuts[n_b + j + 1]))
            for j in range(n_b)
        ]
        self._construct_time = time.perf_counter() - t0
        self.update(program)

    def _P_values(self, P: sp.spmatrix) -> NDArray[np.float64]:
        vals = self._P_pattern.values(sp.triu(P, format="csr"))
        if vals is None:  # pragma: no cover - the pattern covers every F'ᵀF'
            raise ConfigurationError("internal error: P pattern too small")
        return vals[self._P_order]

    def update(self, program: ConvexProgram) -> None:
        """Write ``program``'s numbers into the solver (raises ``PatternGrew``)."""
        t0 = time.perf_counter()
        blocks = program.blocks
        changed = changed_matrices(self._blocks, blocks)
        if changed:
            changed_set = set(changed)
            values = dict(
                zip(
                    changed,
                    block_values([blocks[i] for i in changed], [self.patterns[i] for i in changed]),
                    strict=True,
                )
            )
            for i, j, slot, sign in self._slots:
                if i in changed_set:
                    self._Kdata[self._positions[slot]] = sign * values[i][j]
        k_changed = self._solver is None or (
            bool(changed) and any(self._kinds[i] != "cost" for i in changed)
        )
        # the right-hand sides: only a block that is another object than before has new
        # vectors (a plugin that was not re-evaluated hands back the same block)
        osqp = self.solver == "osqp"  # Clarabel's rows have no lower bounds
        if self._solver is None or osqp:  # new arrays: the first solve and OSQP keep them
            self._hi = np.zeros(self.n_rows)
            self._lo = np.full(self.n_rows, -np.inf) if osqp else None
            old: list[Any] = [None] * len(blocks)
        else:
            old = self._blocks
        hi, lo = self._hi, self._lo
        at = self._rhs_at
        # Clarabel takes hi as a list: kept too, its consecutive rows rewritten as such
        hi_list = None if self._solver is None or osqp else self._hi_list
        for i in self._order:
            b = blocks[i]
            if b is old[i]:
                continue
            if b.kind == "soc":
                hi[at[(i, 0)]] = b.vecs[0]
                hi[at[(i, 1)]] = b.vecs[1]
                hi_list = None
            else:
                rr = at[(i, 0)]
                hi[rr] = b.vecs[0]
                if hi_list is not None:
                    if type(rr) is slice:
                        hi_list[rr] = b.vecs[0].tolist()
                    else:
                        hi_list = None
                if osqp and b.kind == "eq":
                    lo[rr] = b.vecs[0]
        if not osqp:
            self._hi_list = hi.tolist() if hi_list is None else hi_list
        q = program.q
        pv = self._P_values(program.P) if self._has_costs else self._pv0
        p_changed = (
            bool(changed) and self._has_costs and any(self._kinds[i] == "cost" for i in changed)
        )
        self._blocks = blocks.copy() if type(blocks) is list else list(blocks)
        if self._solver is None:
            # set up at the first solve, with the numbers it solves (the solvers' own
            # equilibration depends on them)
            self._pending = (pv, q, lo, hi)
        elif self.solver == "osqp":
            extra: dict[str, Any] = {"Ax": self._Kdata} if k_changed else {}
            if p_changed:
                extra["Px"] = pv
            self._solver.update(q=q, l=lo, u=hi, **extra)
        elif k_changed or p_changed:
            extra = {"A": self._Kdata} if k_changed else {}
            if p_changed:
                extra["P"] = pv
            # lists cross into Clarabel faster than arrays (the same numbers)
            self._solver.update(q=q.tolist(), b=self._hi_list, **extra)
        else:
            self._solver.update(q=q.tolist(), b=self._hi_list)
        self._setup_time = time.perf_counter() - t0 + self._construct_time
        self._construct_time = 0.0

    def _setup(self, pv: NDArray, q: NDArray, lo: NDArray | None, hi: NDArray) -> None:
        P = sp.csc_matrix((pv, self._P_indices, self._P_indptr), shape=self._P_pattern.shape)
        K = sp.csc_matrix((self._Kdata, self.K.indices, self.K.indptr), shape=self.K.shape)
        if self.solver == "osqp":
            import osqp

            opts = {"verbose": False, **self.options}
            if "polish" in opts and osqp_polish_key() == "polishing":
                opts.setdefault("polishing", opts.pop("polish"))
            s = osqp.OSQP()
            s.setup(P=P, q=q, A=K, l=lo, u=hi, **opts)
        else:
            import clarabel

            settings = clarabel.DefaultSettings()
            settings.verbose = False
            settings.presolve_enable = False  # keeps data updates allowed
            for key, val in self.options.items():
                setattr(settings, key, val)
            cones: list[Any] = []
            if self.n_eq:
                cones.append(clarabel.ZeroConeT(self.n_eq))
            if self.n_ineq:
                cones.append(clarabel.NonnegativeConeT(self.n_ineq))
            cones += [clarabel.SecondOrderConeT(q_) for q_ in self._cone_dims]
            s = clarabel.DefaultSolver(P, q, K, hi, cones, settings)
        self._solver = s

    def _split_duals(self, y: NDArray[np.float64]) -> tuple[Duals, tuple[Any, ...]]:
        """``(ν, μ, cones)`` from Clarabel's ``z``, and the cones' :attr:`Solution.cone_stack`
        (the batches' ``(w, u)`` are views of one gathered array: every ``w``, then every
        ``u``)."""
        nu = y[: self.n_eq]
        mu = y[self.n_eq : self.n_eq + self.n_ineq]
        taken = y[self._cone_take]
        cones = [(taken[w], taken[u]) for w, u in self._cone_spans]
        n_t = self._n_cone_t
        return (nu, mu, cones), (cones, tuple(cones), taken[:n_t], taken[n_t:])

    def solve(self, warm: bool = False, time_limit: float | None = None) -> Solution:
        """Solve (the solver's own time limit was set at setup, from the options)."""
        t1 = time.perf_counter()
        if self._solver is None:
            self._setup(*self._pending)
            t1 = time.perf_counter()
        if self.solver == "osqp":
            if not warm:
                self._solver.warm_start(x=np.zeros(self.K.shape[1]), y=np.zeros(self.n_rows))
            res = run_solver(lambda: self._solver.solve(raise_error=False), self, time_limit)
            t2 = time.perf_counter()
            raw = str(res.info.status)
            low = raw.lower()
            x = None if res.x is None else np.asarray(res.x, dtype=np.float64)
            if low == "solved":
                status = Status.OPTIMAL
            elif low == "solved inaccurate":
                status = Status.INACCURATE
            elif "infeasible" in low:
                status = Status.INFEASIBLE
            elif "time limit" in low:
                status = Status.TIME_LIMIT
            else:
                status = Status.FAILED
            y = None if res.y is None else np.asarray(res.y, dtype=np.float64)
            iterations, solver_time = int(res.info.iter), float(res.info.solve_time)
            if x is not None and not np.isfinite(x).all():
                x = None
            if y is not None and not np.isfinite(y).all():
                y = None
        else:
            sol = run_solver(self._solver.solve, self, time_limit)
            t2 = time.perf_counter()
            raw = str(sol.status)
            status = _CLARABEL_STATUS.get(raw, Status.FAILED)
            xs, zs = sol.x, sol.z
            x, y = _from_list(xs), _from_list(zs)
            iterations, solver_time = int(sol.iterations), float(sol.solve_time)
            # a finite sum of the lists' floats: every entry finite (a NaN or an infinity
            # makes the sum one), checked at once; else (or an overflowing sum) entry by entry
            if not math.isfinite(sum(xs)) and not np.isfinite(x).all():
                x = None
            if status.claims_solution and not math.isfinite(sum(zs)) and not np.isfinite(y).all():
                y = None
        duals, stack = NO_DUALS, None
        if y is not None and status.claims_solution:
            duals, stack = self._split_duals(y)
        # Solution(x, status, raw, *duals, ...) (HandleBase._solution with the cones' stack)
        # without the dataclass's __init__: every field given
        nu, mu, cones = duals
        out = object.__new__(Solution)
        out.__dict__.update(
            x=x,
            status=status,
            solver_status=raw,
            eq_duals=nu,
            ineq_duals=mu,
            cone_duals=cones,
            iterations=iterations,
            setup_time=self._setup_time,
            solve_time=t2 - t1,
            solver_time=solver_time,
            info={},
            cone_stack=stack,
        )
        return out


class DirectBackend(Backend):
    """Clarabel and OSQP through their own Python interfaces."""

    family = "direct"

    def solvers(self) -> list[str]:
        import importlib.util

        return [s for s in _SOLVERS if importlib.util.find_spec(s) is not None]

    def known(self) -> list[str]:
        return list(_SOLVERS)

    def canonical(self, solver: str) -> str:
        return solver.lower()

    def takes_cones(self, solver: str) -> bool:
        return solver == "clarabel"

    def time_limit_options(self, solver: str, seconds: float) -> dict[str, Any] | None:
        return {"time_limit": seconds}


DirectBackend.handle = DirectHandle
