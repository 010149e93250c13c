"""The real-time path: compile a BTD problem with its plugins once, re-solve it many times.

For a fixed layout (degree, breakpoints, target times, options; docs/design.md, fact 4) and a fixed
set of plugins, the convex program of :func:`btd_qp.qp.build_program` always has the same
*structure*; only numbers change with the reference trajectory and the targets:

* the BTD right-hand sides ``b = B_T T + B_Q Q`` and the linear cost ``q = C_T T + C_Q Q``
  (fixed sparse maps of the targets ``T`` and reference control points ``Q``, precomputed);
* the plugins' matrices and vectors, which :class:`CompiledDeformation` re-evaluates through
  the plugin's own ``terms(ctx)`` whenever the reference changes (and every call for
  plugins that read the targets), with a context that caches the layout's maps.

The solver problem is then built once and only its data are updated:

``solver="CLARABEL"`` (or any cvxpy solver name, or ``"cvxpy:<SOLVER>"``)
    A cvxpy problem in DPP form (``problem.is_dpp()``): every matrix and vector that depends
    on the reference or the targets is a ``cp.Parameter`` (sparse parameters with the
    plugin's sparsity pattern); re-solving skips cvxpy's compilation.
``solver="direct:clarabel"``
    Clarabel set up once on the assembled conic program, then ``update(q=, b=, A=)`` per
    call (conic plugins allowed). The fastest conic path.
``solver="direct:osqp"``
    OSQP set up once, then ``update(q=, l=, u=, Ax=)`` with warm start — linear plugin sets
    only (a conic plugin raises :class:`~btd_qp.exceptions.UnsupportedConstraintError`).

Every call returns the same :class:`~btd_qp.solve.DeformationResult` as :func:`btd_qp.deform`,
checked against the constraints the same way. A plugin whose term *shapes* change between
calls raises :class:`~btd_qp.exceptions.ConfigurationError`; a sparsity pattern that grows
(a coefficient that was an exact zero becomes non-zero) triggers a transparent recompilation,
counted in :attr:`CompiledDeformation.compilations`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ._validation import as_float_array
from .backends import settings_for, solver_class
from .backends.cvxpy_ import cvxpy_conic_solvers, cvxpy_solvers
from .exceptions import (
    ConfigurationError,
    InfeasibleError,
    InvalidInputError,
    SolverFailedError,
    SolverNotInstalledError,
    UnknownMethodError,
    UnsupportedConstraintError,
)
from .plugin import AffineMap, Constraint, FormulationContext
from .problem import DeformationLayout, DeformationProblem, block_diagonal
from .solve import FEASIBILITY_TOL, DeformationResult, find_conflicting, layout_with_plugins
from .trajectory import PiecewiseBezier

__all__ = ["CompiledDeformation"]

_DIRECT = ("clarabel", "osqp")


# ---------------------------------------------------------------------- sparsity patterns
class _Pattern:
    """A fixed sparsity pattern; extracts a matrix's values in pattern order."""

    __slots__ = ("_indices", "_indptr", "cols", "lin", "ncols", "rows", "shape")

    def __init__(self, matrix: sp.spmatrix) -> None:
        coo = sp.coo_matrix(matrix)
        coo.sum_duplicates()  # also sorts by (row, col)
        self.shape: tuple[int, int] = coo.shape
        self.ncols = coo.shape[1]
        self.rows = coo.row.astype(np.int64)
        self.cols = coo.col.astype(np.int64)
        self.lin = self.rows * self.ncols + self.cols
        csr = sp.csr_matrix((np.ones(self.lin.size), (self.rows, self.cols)), shape=self.shape)
        self._indptr = csr.indptr
        self._indices = csr.indices

    @property
    def nnz(self) -> int:
        return int(self.lin.size)

    def values(self, matrix: sp.spmatrix) -> NDArray[np.float64] | None:
        """Values of ``matrix`` at the pattern (``None`` if it has non-zeros outside it)."""
        if (
            sp.issparse(matrix)
            and matrix.format == "csr"
            and matrix.nnz == self.lin.size
            and np.array_equal(matrix.indptr, self._indptr)
            and np.array_equal(matrix.indices, self._indices)
        ):
            return np.array(matrix.data, dtype=np.float64)  # same pattern, same (row-major) order
        coo = matrix.tocoo() if sp.issparse(matrix) else sp.coo_matrix(matrix)
        lin = coo.row.astype(np.int64) * self.ncols + coo.col
        pos = np.searchsorted(self.lin, lin)
        pos_c = np.minimum(pos, max(self.lin.size - 1, 0))
        inside = (pos < self.lin.size) & (self.lin[pos_c] == lin) if self.lin.size else lin < 0
        if not inside.all():
            if np.any(coo.data[~inside] != 0):
                return None
            pos_c, data = pos_c[inside], coo.data[inside]
        else:
            data = coo.data
        return np.bincount(pos_c, weights=data, minlength=self.lin.size)

    def union(self, matrix: sp.spmatrix) -> _Pattern:
        """The pattern of both (for recompilation)."""
        ones = sp.coo_matrix((np.ones(self.nnz), (self.rows, self.cols)), shape=self.shape)
        other = abs(sp.coo_matrix(matrix)).tocsr()
        both = (ones.tocsr() + other).tocoo()
        both.data[:] = 1.0
        return _Pattern(both)

    def matrix(self, values: NDArray[np.float64]) -> sp.csr_matrix:
        """The sparse matrix with ``values`` on the pattern."""
        return sp.csr_matrix((values, (self.rows, self.cols)), shape=self.shape)


# ---------------------------------------------------------------------- plugin terms
@dataclass
class _Term:
    """One block of one plugin, normalised.

    ``kind``: ``"eq"`` (``M x = v``), ``"ineq"`` (``M x ≤ v``), ``"soc"``
    (``||F x + g|| ≤ c x + e``: mats ``(F, c)``, vecs ``(g, e)``) or ``"cost"``
    (``||F' x − g'||²`` in the scaled objective, ``F' = √(c_s w) F``).
    """

    plugin: int
    kind: str
    name: str
    mats: tuple[sp.spmatrix, ...]
    vecs: tuple[NDArray[np.float64], ...]
    dim: int = 0
    cache: dict[int, tuple[NDArray[np.float64] | None, ...]] = field(default_factory=dict)

    def values(self, patterns: tuple[_Pattern, ...]) -> tuple[NDArray[np.float64] | None, ...]:
        """Matrix values on ``patterns`` (memoised: a term is immutable once returned)."""
        key = id(patterns)
        hit = self.cache.get(key)
        if hit is None:
            hit = tuple(p.values(m) for p, m in zip(patterns, self.mats, strict=True))
            self.cache = {key: hit}
        return hit

    def signature(self) -> tuple:
        return (
            self.kind,
            self.dim,
            tuple(m.shape for m in self.mats),
            tuple(v.shape for v in self.vecs),
        )


def _terms_of(
    plugin: Constraint, index: int, ctx: FormulationContext, cost_scale: float
) -> list[_Term]:
    terms = plugin.terms(ctx)
    if terms is None:
        return []
    if plugin.kind == "linear" and terms.cones:
        raise InvalidInputError(
            f"plugin {plugin.name} declares kind='linear' but returned second-order cones"
        )
    n = ctx.n_vars
    out: list[_Term] = []

    def rows(kind: str, items: Sequence[Any]) -> None:
        for r in items:
            mat = sp.csr_matrix(r.matrix)
            rhs = np.asarray(r.rhs, dtype=np.float64).ravel()
            if mat.shape[1] != n or mat.shape[0] != rhs.shape[0]:
                raise InvalidInputError(
                    f"plugin {plugin.name} returned rows {r.name!r} of shape {mat.shape} with "
                    f"rhs {rhs.shape}; expected (r, {n}) and (r,)"
                )
            out.append(_Term(index, kind, plugin.name, (mat,), (rhs,)))

    rows("eq", terms.equalities)
    rows("ineq", terms.inequalities)
    for cone in terms.cones:
        out.append(
            _Term(
                index,
                "soc",
                plugin.name,
                (sp.csr_matrix(cone.F), sp.csr_matrix(cone.c)),
                (np.asarray(cone.g, float).ravel(), np.asarray(cone.e, float).ravel()),
                dim=int(cone.dim),
            )
        )
    for cost in terms.costs:
        s = float(np.sqrt(cost_scale * cost.weight))
        out.append(
            _Term(
                index,
                "cost",
                plugin.name,
                (s * sp.csr_matrix(cost.F),),
                (s * np.asarray(cost.g, float).ravel(),),
            )
        )
    return out


class _CachedContext(FormulationContext):
    """A :class:`FormulationContext` that reuses the layout's matrices between calls.

    The matrices of the maps depend only on the layout; their offsets (the reference's
    values) are recomputed. The cached matrices are shared: plugins must not modify them in
    place (none of the built-ins does).
    """

    def __init__(self, problem: DeformationProblem, cache: dict[Any, sp.csr_matrix]) -> None:
        super().__init__(problem)
        self._cache = cache

    def _matrix(self, key: Any, make: Any) -> sp.csr_matrix:
        mat = self._cache.get(key)
        if mat is None:
            mat = make()
            self._cache[key] = mat
        return mat

    def displacements(self) -> AffineMap:
        base = self._matrix("displacements", lambda: super(_CachedContext, self).displacements())
        return base

    def control_points(self) -> AffineMap:
        mat = self._matrix("identity", lambda: sp.identity(self.n_vars, format="csr"))
        shape = (self.k, self.degree + 1, self.dim)
        return AffineMap(mat, self.reference.control_points.ravel().copy(), shape)

    def hodograph(self, order: int = 1) -> AffineMap:
        mat = self._matrix(
            ("hodograph", order), lambda: super(_CachedContext, self).hodograph(order).matrix
        )
        hod = self.reference.derivative(order).control_points
        return AffineMap(mat, hod.ravel().copy(), hod.shape)

    def points(self, times: ArrayLike) -> AffineMap:
        ts = np.atleast_1d(np.asarray(times, dtype=np.float64))
        mat = self._matrix(
            ("points", ts.tobytes()), lambda: super(_CachedContext, self).points(ts).matrix
        )
        return AffineMap(mat, self.reference(ts).ravel().copy(), (ts.shape[0], self.dim))


# ---------------------------------------------------------------------- engines
@dataclass
class _Raw:
    """An engine's answer before checking (``eq_duals``: ``ν`` of the BTD rows, ``P x + q +
    Aᵀν = 0``, as the backends report them)."""

    x: NDArray[np.float64] | None
    status: str
    success: bool
    infeasible: bool
    eq_duals: NDArray[np.float64] | None = None
    iterations: int | None = None
    solver_time: float | None = None


@dataclass
class _Structure:
    """What every engine is built from: the fixed BTD part and the plugins' patterns."""

    n: int
    P0: sp.csc_matrix
    A0: sp.csr_matrix
    terms: list[_Term]
    patterns: list[tuple[_Pattern, ...]]

    def total_P(self, values: list[tuple[NDArray, ...]]) -> sp.csc_matrix:
        """``P0 + Σ 2 F'ᵀF'`` over the cost terms (values on the compiled patterns)."""
        P = self.P0
        for t, pats, vals in zip(self.terms, self.patterns, values, strict=True):
            if t.kind == "cost":
                F = pats[0].matrix(vals[0])
                P = P + 2.0 * (F.T @ F)
        return sp.csc_matrix(P)


class _CvxpyEngine:
    """A cvxpy problem in DPP form; parameters hold every value that may change."""

    def __init__(self, st: _Structure, solver: str, options: dict[str, Any]) -> None:
        import cvxpy as cp

        self.solver = solver
        self.options = options
        n = st.n
        x = cp.Variable(n)
        self.x = x
        self.b = cp.Parameter(st.A0.shape[0])
        self.q = cp.Parameter(n)
        objective = 0.5 * cp.quad_form(x, cp.psd_wrap(st.P0)) + self.q @ x
        self.eq = st.A0 @ x == self.b
        cons: list[Any] = [self.eq]
        self.params: list[tuple[list[Any], list[Any]]] = []
        for t, pats in zip(st.terms, st.patterns, strict=True):
            mats = [self._matrix_param(p) for p in pats]
            vecs = [cp.Parameter(v.shape[0]) for v in t.vecs]
            self.params.append((mats, vecs))
            if t.kind == "eq":
                cons.append(self._times(mats[0], pats[0], x) == vecs[0])
            elif t.kind == "ineq":
                cons.append(self._times(mats[0], pats[0], x) <= vecs[0])
            elif t.kind == "soc":
                count = t.vecs[1].shape[0]
                lhs = cp.reshape(
                    self._times(mats[0], pats[0], x) + vecs[0], (count, t.dim), order="C"
                )
                rhs = self._times(mats[1], pats[1], x) + vecs[1]
                cons.append(cp.SOC(rhs, lhs, axis=1))
            else:
                objective = objective + cp.sum_squares(self._times(mats[0], pats[0], x) - vecs[0])
        self.problem = cp.Problem(cp.Minimize(objective), cons)
        if not self.problem.is_dpp():  # pragma: no cover - the construction above is DPP
            raise ConfigurationError("internal error: the compiled cvxpy problem is not DPP")

    @staticmethod
    def _matrix_param(pattern: _Pattern) -> Any:
        import cvxpy as cp

        if pattern.nnz == 0:
            return None
        return cp.Parameter(pattern.nnz)

    @staticmethod
    def _times(param: Any, pattern: _Pattern, x: Any) -> Any:
        """``M x`` for ``M`` with values ``param`` on ``pattern``: ``R (p ∘ (C x))``, DPP."""
        import cvxpy as cp

        if param is None:
            return cp.Constant(np.zeros(pattern.shape[0]))
        nnz = pattern.nnz
        gather = sp.csr_matrix(
            (np.ones(nnz), (np.arange(nnz), pattern.cols)), shape=(nnz, pattern.shape[1])
        )
        scatter = sp.csr_matrix(
            (np.ones(nnz), (pattern.rows, np.arange(nnz))), shape=(pattern.shape[0], nnz)
        )
        return scatter @ cp.multiply(param, gather @ x)

    def solve(
        self,
        st: _Structure,
        b: NDArray,
        q: NDArray,
        values: list[tuple[NDArray, ...]],
        vecs: list[tuple[NDArray, ...]],
        warm_start: bool,
    ) -> _Raw:
        import cvxpy as cp

        self.b.value = b
        self.q.value = q
        for (mats, vpars), vals, vv in zip(self.params, values, vecs, strict=True):
            for par, val in zip(mats, vals, strict=True):
                if par is not None:
                    par.value = val
            for par, val in zip(vpars, vv, strict=True):
                par.value = val
        try:
            self.problem.solve(solver=self.solver, warm_start=warm_start, **self.options)
        except cp.error.SolverError as exc:
            return _Raw(None, f"solver error: {exc}", False, False)
        status = str(self.problem.status)
        xv = self.x.value
        stats = self.problem.solver_stats
        return _Raw(
            x=None if xv is None else np.asarray(xv, dtype=np.float64).ravel(),
            status=status,
            success=status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and xv is not None,
            infeasible="infeasible" in status,
            eq_duals=None if self.eq.dual_value is None else np.asarray(self.eq.dual_value).ravel(),
            iterations=getattr(stats, "num_iters", None),
            solver_time=getattr(stats, "solve_time", None),
        )


def _stack(
    blocks: list[tuple[_Pattern, NDArray[np.intp], float]], n_rows: int, n: int
) -> tuple[sp.csc_matrix, list[NDArray[np.intp]]]:
    """Stack patterns (each with its target rows and a sign) into one CSC matrix.

    Returns the matrix (with the signs applied to placeholder ones) and, per block, the
    positions of its pattern entries in the CSC ``data`` array.
    """
    rows, cols, marks = [], [], []
    start = 0
    for pat, target_rows, _ in blocks:
        rows.append(target_rows[pat.rows])
        cols.append(pat.cols)
        marks.append(np.arange(start, start + pat.nnz))
        start += pat.nnz
    if start == 0:
        return sp.csc_matrix((n_rows, n)), [np.zeros(0, dtype=np.intp) for _ in blocks]
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    m = np.concatenate(marks).astype(np.float64) + 1.0  # 1-based: no zero marks
    mat = sp.csc_matrix((m, (r, c)), shape=(n_rows, n))
    if mat.nnz != start:  # pragma: no cover - blocks never overlap
        raise ConfigurationError("internal error: overlapping blocks in the stacked matrix")
    order = np.empty(start, dtype=np.intp)
    order[mat.data.astype(np.intp) - 1] = np.arange(start)
    positions, s0 = [], 0
    for pat, _, _ in blocks:
        positions.append(order[s0 : s0 + pat.nnz])
        s0 += pat.nnz
    return mat, positions


class _DirectEngine:
    """Clarabel or OSQP set up once on the assembled program; data updated per call."""

    def __init__(self, st: _Structure, solver: str, options: dict[str, Any]) -> None:
        self.solver = solver
        self.options = options
        n = st.n
        n0 = st.A0.shape[0]
        eq = [i for i, t in enumerate(st.terms) if t.kind == "eq"]
        ineq = [i for i, t in enumerate(st.terms) if t.kind == "ineq"]
        soc = [i for i, t in enumerate(st.terms) if t.kind == "soc"]
        if soc and solver == "osqp":
            names = sorted({st.terms[i].name for i in soc})
            raise UnsupportedConstraintError(
                f"direct:osqp is a QP solver and cannot take the second-order cones of "
                f"{', '.join(names)}; use solver='direct:clarabel' or 'CLARABEL'"
            )
        # row layout: BTD equalities, plugin equalities, inequalities, cones
        blocks: list[tuple[_Pattern, NDArray[np.intp], float]] = [
            (_Pattern(st.A0), np.arange(n0), 1.0)
        ]
        self.slots: dict[tuple[int, int], int] = {}  # (term, matrix) -> block index
        self.vec_rows: dict[tuple[int, int], NDArray[np.intp]] = {}
        r = n0
        for i in eq + ineq:
            pat = st.patterns[i][0]
            rr = np.arange(r, r + pat.shape[0])
            self.slots[(i, 0)] = len(blocks)
            blocks.append((pat, rr, 1.0))
            self.vec_rows[(i, 0)] = rr
            r += pat.shape[0]
        self.n_eq = n0 + sum(st.patterns[i][0].shape[0] for i in eq)
        self.n_ineq = sum(st.patterns[i][0].shape[0] for i in ineq)
        cone_dims: list[int] = []
        for i in soc:
            t = st.terms[i]
            q, count = t.dim, t.vecs[1].shape[0]
            base = r + np.arange(count) * (q + 1)
            f_rows = (base[:, None] + 1 + np.arange(q)[None, :]).ravel()
            self.slots[(i, 0)] = len(blocks)
            blocks.append((st.patterns[i][0], f_rows, -1.0))
            self.slots[(i, 1)] = len(blocks)
            blocks.append((st.patterns[i][1], base, -1.0))
            self.vec_rows[(i, 0)] = f_rows
            self.vec_rows[(i, 1)] = base
            cone_dims += [q + 1] * count
            r += count * (q + 1)
        self.n_rows = r
        self.K, self.positions = _stack(blocks, r, n)
        self.signs = [s for _, _, s in blocks]
        self.Kdata = np.zeros(self.K.nnz)
        self.Kdata[self.positions[0]] = _Pattern(st.A0).values(st.A0)
        self.n0 = n0
        self.has_costs = any(t.kind == "cost" for t in st.terms)
        self.P_pattern = _Pattern(sp.triu(st.P0 if not self.has_costs else _cost_pattern_P(st)))
        self.cone_dims = cone_dims
        self._solver: Any = None
        self._last_terms: list[int] = []
        # OSQP/Clarabel take P's values in CSC order; the pattern keeps them row-major
        pat = self.P_pattern
        marks = sp.csc_matrix(
            (np.arange(1.0, pat.nnz + 1.0), (pat.rows, pat.cols)), shape=pat.shape
        )
        self._P_indices, self._P_indptr = marks.indices, marks.indptr
        self._P_order = marks.data.astype(np.intp) - 1
        self._pv0 = None if self.has_costs else self._csc_values(pat.values(sp.triu(st.P0)))

    def _csc_values(self, row_major: NDArray[np.float64] | None) -> NDArray[np.float64]:
        if row_major is None:  # pragma: no cover - the P pattern covers every FᵀF
            raise ConfigurationError("internal error: P pattern too small")
        return row_major[self._P_order]

    def _data(
        self,
        st: _Structure,
        b: NDArray,
        q: NDArray,
        values: list[tuple[NDArray, ...]],
        vecs: list[tuple[NDArray, ...]],
    ) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
        """(P values, q, K values, lower, upper) of ``P, q, K, l ≤ K x ≤ u`` (Clarabel: b = u)."""
        lo = np.full(self.n_rows, -np.inf)
        hi = np.zeros(self.n_rows)
        lo[: self.n0] = b
        hi[: self.n0] = b
        q_tot = q.copy()
        ids = [id(t) for t in st.terms]
        self.k_changed = ids != self._last_terms
        if self.k_changed:
            for (i, j), blk in self.slots.items():
                self.Kdata[self.positions[blk]] = self.signs[blk] * values[i][j]
            self._last_terms = ids
        for i, t in enumerate(st.terms):
            if t.kind in ("eq", "ineq"):
                rr = self.vec_rows[(i, 0)]
                hi[rr] = vecs[i][0]
                if t.kind == "eq":
                    lo[rr] = vecs[i][0]
            elif t.kind == "soc":
                hi[self.vec_rows[(i, 0)]] = vecs[i][0]
                hi[self.vec_rows[(i, 1)]] = vecs[i][1]
            elif t.kind == "cost":
                F = st.patterns[i][0].matrix(values[i][0])
                q_tot -= 2.0 * (F.T @ vecs[i][0])
        if self.has_costs:
            pv = self._csc_values(self.P_pattern.values(sp.triu(st.total_P(values))))
        else:
            pv = self._pv0
        return pv, q_tot, self.Kdata, lo, hi

    def _setup(self, pv: NDArray, q: NDArray, kd: NDArray, lo: NDArray, hi: NDArray) -> None:
        P = sp.csc_matrix((pv, self._P_indices, self._P_indptr), shape=self.P_pattern.shape)
        K = sp.csc_matrix((kd, self.K.indices, self.K.indptr), shape=self.K.shape)
        if self.solver == "osqp":
            import osqp

            opts = {"verbose": False, **self.options}
            if "polish" in opts:  # osqp >= 1.0 renamed it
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
            cones = []
            if self.n_eq:
                cones.append(clarabel.ZeroConeT(self.n_eq))
            if self.n_ineq:
                cones.append(clarabel.NonnegativeConeT(self.n_ineq))
            cones += [clarabel.SecondOrderConeT(q_) for q_ in self.cone_dims]
            s = clarabel.DefaultSolver(P, q, K, hi, cones, settings)
        self._solver = s

    def solve(
        self,
        st: _Structure,
        b: NDArray,
        q: NDArray,
        values: list[tuple[NDArray, ...]],
        vecs: list[tuple[NDArray, ...]],
        warm_start: bool,
    ) -> _Raw:
        pv, qt, kd, lo, hi = self._data(st, b, q, values, vecs)
        if self._solver is None:
            self._setup(pv, qt, kd, lo, hi)
        elif self.solver == "osqp":
            extra: dict[str, Any] = {"Ax": kd} if self.k_changed else {}
            if self.has_costs:
                extra["Px"] = pv
            self._solver.update(q=qt, l=lo, u=hi, **extra)
            if not warm_start:
                self._solver.warm_start(x=np.zeros(st.n), y=np.zeros(self.n_rows))
        else:
            extra = {"A": kd} if self.k_changed else {}
            if self.has_costs:
                extra["P"] = pv
            self._solver.update(q=qt, b=hi, **extra)
        if self.solver == "osqp":
            res = self._solver.solve(raise_error=False)
            status = str(res.info.status)
            x = None if res.x is None or not np.isfinite(res.x).all() else np.asarray(res.x)
            ok = status in ("solved", "solved inaccurate") and x is not None
            y = None if res.y is None else np.asarray(res.y)
            return _Raw(
                x,
                status,
                ok,
                "infeasible" in status,
                eq_duals=None if y is None else y[: self.n0],
                iterations=int(res.info.iter),
                solver_time=float(res.info.solve_time),
            )
        sol = self._solver.solve()
        status = str(sol.status)
        x = np.asarray(sol.x, dtype=np.float64)
        ok = status in ("Solved", "AlmostSolved") and np.isfinite(x).all()
        z = np.asarray(sol.z, dtype=np.float64)
        return _Raw(
            x if ok or np.isfinite(x).all() else None,
            status,
            ok,
            "Infeasible" in status,
            eq_duals=z[: self.n0] if ok else None,
            iterations=int(sol.iterations),
            solver_time=float(sol.solve_time),
        )


def _cost_pattern_P(st: _Structure) -> sp.csc_matrix:
    """Structural pattern of ``P0 + Σ 2 FᵀF`` over the cost terms' patterns."""
    P = abs(st.P0).tocsc()
    for t, pats in zip(st.terms, st.patterns, strict=True):
        if t.kind == "cost":
            F = pats[0].matrix(np.ones(pats[0].nnz))
            P = P + F.T @ F
    P = sp.csc_matrix(P)
    P.data[:] = 1.0
    return P


# ---------------------------------------------------------------------- public class
def _parse_solver(solver: str) -> tuple[str, str]:
    """``(engine, solver)`` with engine ``"cvxpy"``, ``"clarabel"`` or ``"osqp"``."""
    if not isinstance(solver, str) or not solver:
        raise UnknownMethodError(f"solver must be a non-empty string, got {solver!r}")
    family, sep, name = solver.partition(":")
    if sep and family == "direct":
        if name.lower() not in _DIRECT:
            raise UnknownMethodError(
                f"unknown direct solver {name!r}; use 'direct:clarabel' or 'direct:osqp'"
            )
        mod = name.lower()
        try:
            __import__(mod)
        except ImportError as exc:
            raise SolverNotInstalledError(f"{mod} is not installed: pip install {mod}") from exc
        return mod, mod
    if sep and family != "cvxpy":
        raise UnknownMethodError(
            f"unknown solver {solver!r}: use a cvxpy solver name ('CLARABEL', 'cvxpy:ECOS', …), "
            "'direct:clarabel' or 'direct:osqp'"
        )
    name = (name if sep else solver).upper()
    installed = cvxpy_solvers()
    if name not in installed:
        raise SolverNotInstalledError(
            f"cvxpy solver {name} is not installed or cannot solve a QP/SOCP; installed: "
            f"{installed}"
        )
    return "cvxpy", name


class CompiledDeformation:
    """A BTD problem with plugins, compiled once for its layout, re-solved per call.

    Parameters
    ----------
    layout_or_reference : DeformationLayout or PiecewiseBezier
        The layout, or a reference trajectory whose breakpoints and degree define it (it is
        also used to compile immediately; with a layout, compilation happens at the first
        :meth:`solve`).
    target_times : array_like, shape (m,)
        Target instants [s] (optional with a layout: must then match it).
    constraints : sequence of Constraint
        The plugins; their ``target_weights`` are applied to the layout once, here.
    solver : str
        ``"CLARABEL"`` (default) or any installed cvxpy solver (``"ECOS"``, ``"SCS"``,
        ``"OSQP"``, ``"cvxpy:PIQP"``, …) for the cvxpy DPP path; ``"direct:clarabel"`` or
        ``"direct:osqp"`` for the solver driven directly with data updates (see module notes).
    settings : {"high", "default"}, keyword-only
        Solver tolerance preset, as in :func:`btd_qp.deform`.
    solver_options : dict, optional, keyword-only
        Passed to the solver, overriding the preset.
    feasibility_tol : float, optional, keyword-only
        Accepted constraint violation, relative to ``max(1, |b|, |h|)``; default per solver
        class as in :func:`btd_qp.deform`.
    **layout_options
        ``continuity``, ``fix_end_velocity``, ``pin_start``, ``target_weights``,
        ``soft_weight`` (only with a reference trajectory).

    Examples
    --------
    >>> import numpy as np
    >>> from btd_qp import PiecewiseBezier
    >>> from btd_qp.compiled import CompiledDeformation
    >>> from btd_qp.constraints import CurvatureBound, SoftTargets, VelocityBound
    >>> traj = PiecewiseBezier.line([0.0, 0.0], [8.0, 0.0], 0.0, 8.0, k=4, degree=3)
    >>> times = np.array([2.0, 6.0])
    >>> comp = CompiledDeformation(traj, times, [CurvatureBound(0.5), VelocityBound(2.0),
    ...                                          SoftTargets(10.0)])
    >>> res = comp.solve(traj, traj(times) + [[0.0, 0.3], [0.0, -0.3]])
    >>> res.status, comp.compilations
    ('optimal', 1)
    >>> res = comp.solve(traj, traj(times) + [[0.0, -0.2], [0.0, 0.2]])  # no recompilation
    >>> comp.compilations
    1
    """

    def __init__(
        self,
        layout_or_reference: DeformationLayout | PiecewiseBezier,
        target_times: ArrayLike | None = None,
        constraints: Sequence[Constraint] = (),
        solver: str = "CLARABEL",
        *,
        settings: str = "high",
        solver_options: dict[str, Any] | None = None,
        feasibility_tol: float | None = None,
        **layout_options: Any,
    ) -> None:
        cons = list(constraints)
        for c in cons:
            if not isinstance(c, Constraint):
                raise InvalidInputError(
                    "constraints must be btd_qp.plugin.Constraint instances, got "
                    f"{type(c).__name__}"
                )
        self.constraints: tuple[Constraint, ...] = tuple(cons)
        self.engine, self.solver = _parse_solver(solver)
        conic = sorted({c.name for c in cons if c.kind == "conic"})
        if conic and (
            self.engine == "osqp"
            or (self.engine == "cvxpy" and self.solver not in cvxpy_conic_solvers())
        ):
            raise UnsupportedConstraintError(
                f"{solver} is a QP solver and cannot take the conic plugin(s) "
                f"{', '.join(conic)}; use 'CLARABEL' or 'direct:clarabel', or the plugins' "
                "linear variants (norm='inf', linear=True)"
            )
        self.method = (
            f"compiled:cvxpy:{self.solver}"
            if self.engine == "cvxpy"
            else f"compiled:direct:{self.engine}"
        )
        base_method = (
            f"cvxpy:{self.solver}" if self.engine == "cvxpy" else f"qpsolvers:{self.engine}"
        )
        self._class = solver_class(base_method)
        self._options = {**settings_for(base_method, settings), **(solver_options or {})}
        self._feasibility_tol = (
            float(feasibility_tol) if feasibility_tol is not None else FEASIBILITY_TOL[self._class]
        )
        self.layout = self._make_layout(layout_or_reference, target_times, layout_options)
        self._prepare_btd_maps()
        self.compilations = 0
        self._dim: int | None = None
        self._engine: Any = None
        self._structure: _Structure | None = None
        self._ctx_cache: dict[Any, sp.csr_matrix] = {}
        self._ref_cp: NDArray[np.float64] | None = None
        self._plugin_terms: list[list[_Term]] = []
        if isinstance(layout_or_reference, PiecewiseBezier):
            ref = layout_or_reference
            self._dim = ref.dim
            self._compile(
                ref, ref(self.layout.target_times) if self.layout.m else np.zeros((0, ref.dim))
            )

    # ------------------------------------------------------------------ construction
    def _make_layout(
        self, source: Any, target_times: ArrayLike | None, options: dict[str, Any]
    ) -> DeformationLayout:
        cons = list(self.constraints)
        if isinstance(source, DeformationLayout):
            if options:
                raise InvalidInputError("give either a layout or layout options, not both")
            if target_times is not None:
                tt = np.atleast_1d(as_float_array(target_times, "target_times", ndim=(0, 1)))
                if tt.shape != source.target_times.shape or not np.array_equal(
                    tt, source.target_times
                ):
                    raise InvalidInputError("target_times do not match the layout's target times")
            return source.with_plugins(cons)
        if not isinstance(source, PiecewiseBezier):
            raise InvalidInputError(
                "layout_or_reference must be a DeformationLayout or a PiecewiseBezier, got "
                f"{type(source).__name__}"
            )
        if target_times is None:
            raise InvalidInputError("target_times is required with a reference trajectory")
        return layout_with_plugins(source, target_times, cons, dict(options))

    def _prepare_btd_maps(self) -> None:
        """Sparse maps ``b = B_T T + B_Q Q``, ``q = C_T T + C_Q Q`` and the fixed P0, A0."""
        lay = self.layout
        N, m = lay.n_control, lay.m
        rows = lay.n_rows
        rs = lay.row_scale
        c = lay.cost_scale
        J = lay.J.tocsr()
        sel = sp.lil_matrix((rows, m))
        tb = next((b for b in lay.blocks if b.kind == "target"), None)
        if tb is not None:
            for i, j in enumerate(lay.hard_index):
                sel[tb.start + i, j] = 1.0
        sel = sel.tocsr()
        struct = sp.diags(lay.structural.astype(float)) @ lay.A
        self._BT = sp.csr_matrix(sp.diags(rs) @ sel)
        self._BQ = sp.csr_matrix(sp.diags(rs) @ (-(sel @ J) - struct))
        if lay.soft_index.size:
            js = J[lay.soft_index]
            w = sp.diags(lay.target_weights[lay.soft_index])
            ssel = sp.csr_matrix(
                (np.ones(lay.soft_index.size), (np.arange(lay.soft_index.size), lay.soft_index)),
                shape=(lay.soft_index.size, m),
            )
            self._CT = sp.csr_matrix(-2.0 * c * (js.T @ w @ ssel))
            self._CQ = sp.csr_matrix(2.0 * c * (js.T @ w @ js))
        else:
            self._CT = sp.csr_matrix((N, m))
            self._CQ = sp.csr_matrix((N, N))
        self._J = J
        self._J_soft = sp.csr_matrix(J[lay.soft_index])
        self._w_soft = lay.target_weights[lay.soft_index]
        self._gram = block_diagonal(lay.cost_blocks)  # with the layout's smoothness terms

    def _btd_data(
        self, Q: NDArray[np.float64], T: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """``b`` (rows·d,), ``q`` (N·d,) and the constant ``r`` of the scaled program."""
        b = (self._BT @ T + self._BQ @ Q).ravel()
        q = (self._CT @ T + self._CQ @ Q).ravel()
        lay = self.layout
        r = 0.0
        if lay.soft_index.size:
            v = T[lay.soft_index] - self._J_soft @ Q
            r = lay.cost_scale * float(np.sum(self._w_soft * np.sum(v**2, axis=1)))
        return b, q, r

    def _evaluate_plugins(self, problem: DeformationProblem, reference_changed: bool) -> None:
        """(Re-)evaluate the plugins' terms where needed; values go to the compiled patterns."""
        ctx = None
        c = self.layout.cost_scale
        for i, plugin in enumerate(self.constraints):
            if (
                not reference_changed
                and not getattr(plugin, "uses_targets", True)
                and self._plugin_terms
            ):
                continue
            if ctx is None:
                ctx = _CachedContext(problem, self._ctx_cache)
            terms = _terms_of(plugin, i, ctx, c)
            if len(self._plugin_terms) > i:
                old = [t.signature() for t in self._plugin_terms[i]]
                new = [t.signature() for t in terms]
                if old != new:
                    raise ConfigurationError(
                        f"plugin {plugin.name} returned terms of different shapes than when "
                        f"this CompiledDeformation was compiled ({old} then {new}); the compiled "
                        "path needs term shapes that depend only on the layout. Build a new "
                        "CompiledDeformation, or use btd_qp.deform."
                    )
                self._plugin_terms[i] = terms
            else:
                self._plugin_terms.append(terms)

    def _flat_terms(self) -> list[_Term]:
        return [t for terms in self._plugin_terms for t in terms]

    def _compile(self, reference: PiecewiseBezier, targets: NDArray[np.float64]) -> None:
        problem = DeformationProblem(
            reference, self.layout.target_times, targets, layout=self.layout
        )
        self._plugin_terms = []
        self._evaluate_plugins(problem, True)
        self._build_engine([tuple(_Pattern(m) for m in t.mats) for t in self._flat_terms()])
        self._ref_cp = reference.control_points

    def _build_engine(self, patterns: list[tuple[_Pattern, ...]]) -> None:
        lay = self.layout
        d = self._dim
        assert d is not None
        c = lay.cost_scale
        eye = sp.identity(d, format="csr")
        P0 = sp.csc_matrix((2.0 * c) * sp.kron(lay.cost_matrix, eye, format="csc"))
        A0 = sp.kron(sp.diags(lay.row_scale) @ lay.A, eye, format="csr")
        terms = self._flat_terms()
        st = _Structure(n=lay.n_control * d, P0=P0, A0=A0, terms=terms, patterns=patterns)
        if (
            any(t.kind == "soc" for t in terms)
            and self.engine == "cvxpy"
            and (self.solver not in cvxpy_conic_solvers())
        ):
            names = sorted({t.name for t in terms if t.kind == "soc"})
            raise UnsupportedConstraintError(
                f"cvxpy:{self.solver} cannot take the second-order cones of {', '.join(names)}"
            )
        if self.engine == "cvxpy":
            self._engine = _CvxpyEngine(st, self.solver, self._options)
        else:
            self._engine = _DirectEngine(st, self.engine, self._options)
        self._structure = st
        self.compilations += 1

    # ------------------------------------------------------------------ solving
    @property
    def is_compiled(self) -> bool:
        """Whether the solver problem has been built (at construction or first solve)."""
        return self._engine is not None

    @property
    def is_dpp(self) -> bool | None:
        """``problem.is_dpp()`` of the cvxpy engine (``None`` for the direct engines)."""
        if self.engine != "cvxpy" or self._engine is None:
            return None
        return bool(self._engine.problem.is_dpp())

    def solve(
        self,
        trajectory: PiecewiseBezier,
        targets: ArrayLike,
        warm_start: bool = True,
        *,
        diagnose: bool = True,
    ) -> DeformationResult:
        """Deform ``trajectory`` through ``targets`` with the compiled problem.

        Parameters
        ----------
        trajectory : PiecewiseBezier
            Reference ``α`` with the layout's breakpoints and degree (any dimension ``d``
            fixed at compilation).
        targets : array_like, shape (m, d)
            Target points [m].
        warm_start : bool
            Start from the previous solution (cvxpy and OSQP; Clarabel, an interior-point
            method, always starts afresh).
        diagnose : bool, keyword-only
            On infeasibility, name the conflicting plugins (several extra solves).

        Returns
        -------
        DeformationResult
            As from :func:`btd_qp.deform`; ``setup_time`` is the time spent updating the
            data, ``solve_time`` the solver's.

        Raises
        ------
        InvalidInputError, ConfigurationError, InfeasibleError, SolverFailedError
        """
        t0 = time.perf_counter()
        lay = self.layout
        if not isinstance(trajectory, PiecewiseBezier):
            raise InvalidInputError(
                f"trajectory must be a PiecewiseBezier, got {type(trajectory).__name__}"
            )
        problem = DeformationProblem(trajectory, lay.target_times, targets, layout=lay)
        if self._engine is None:
            self._dim = trajectory.dim
            self._compile(trajectory, problem.targets)
        elif trajectory.dim != self._dim:
            raise InvalidInputError(
                f"this CompiledDeformation was compiled for d = {self._dim}, got a "
                f"{trajectory.dim}-D trajectory"
            )
        Q = trajectory.control_points.reshape(-1, self._dim)
        changed = trajectory.control_points is not self._ref_cp and not np.array_equal(
            trajectory.control_points, self._ref_cp
        )
        self._evaluate_plugins(problem, changed)
        self._ref_cp = trajectory.control_points
        st = self._structure
        assert st is not None
        st.terms = self._flat_terms()
        values, vecs = self._values(st)
        if values is None:  # a pattern grew: recompile with the union
            grown = [
                tuple(
                    p if p.values(m) is not None else p.union(m)
                    for p, m in zip(pats, t.mats, strict=True)
                )
                for pats, t in zip(st.patterns, st.terms, strict=True)
            ]
            self._build_engine(grown)
            st = self._structure
            assert st is not None
            values, vecs = self._values(st)
            assert values is not None
        b, q, r = self._btd_data(Q, problem.targets)
        t1 = time.perf_counter()
        raw = self._engine.solve(st, b, q, values, vecs, warm_start)
        t2 = time.perf_counter()
        return self._result(problem, st, raw, b, q, r, values, vecs, t1 - t0, t2 - t1, diagnose)

    def _values(
        self, st: _Structure
    ) -> tuple[list[tuple[NDArray, ...]] | None, list[tuple[NDArray, ...]]]:
        values: list[tuple[NDArray, ...]] = []
        vecs: list[tuple[NDArray, ...]] = []
        for t, pats in zip(st.terms, st.patterns, strict=True):
            vals = t.values(pats)
            if any(v is None for v in vals):
                return None, []
            values.append(vals)  # type: ignore[arg-type]
            vecs.append(t.vecs)
        return values, vecs

    def _result(
        self,
        problem: DeformationProblem,
        st: _Structure,
        raw: _Raw,
        b: NDArray,
        q: NDArray,
        r: float,
        values: list[tuple[NDArray, ...]],
        vecs: list[tuple[NDArray, ...]],
        setup_time: float,
        solve_time: float,
        diagnose: bool,
    ) -> DeformationResult:
        lay = self.layout
        if not raw.success or raw.x is None:
            if raw.infeasible or (raw.x is None and "error" not in raw.status.lower()):
                conflicting = (
                    find_conflicting(problem, list(self.constraints), "cvxpy:CLARABEL")
                    if diagnose and self.constraints
                    else []
                )
                msg = f"{self.method} reports the problem infeasible (status: {raw.status})"
                if conflicting:
                    msg += f"; conflicting plugin(s): {', '.join(conflicting)}"
                raise InfeasibleError(
                    msg, method=self.method, status=raw.status, conflicting=conflicting
                )
            raise SolverFailedError(
                f"{self.method} failed (status: {raw.status})",
                method=self.method,
                status=raw.status,
            )
        x = raw.x
        violations, h_max = self._violations(st, x, b, values, vecs)
        scale = max(1.0, float(np.abs(b).max(initial=0.0)), h_max)
        worst = max(violations.values(), default=0.0)
        if not np.isfinite(x).all() or worst > self._feasibility_tol * scale:
            bad = max(violations, key=violations.get) if violations else "?"
            raise SolverFailedError(
                f"{self.method} reported '{raw.status}' but its point violates the constraints "
                f"(largest violation {worst:.3g} in {bad!r}, tolerance "
                f"{self._feasibility_tol * scale:.3g}); the answer is rejected. Tighten the "
                "solver's tolerances (settings='high') or use another solver.",
                method=self.method,
                status="constraint violation",
                details=violations,
            )
        d = self._dim
        eps = x.reshape(lay.k, lay.degree + 1, d)
        objective = 0.5 * float(x @ (st.P0 @ x)) + float(q @ x) + r
        for t, vv in zip(st.terms, vecs, strict=True):
            if t.kind == "cost":
                res = t.mats[0] @ x - vv[0]
                objective += float(res @ res)
        lam = None
        if raw.eq_duals is not None and raw.eq_duals.size >= st.A0.shape[0]:
            nu = raw.eq_duals[: st.A0.shape[0]].reshape(lay.n_rows, d)
            lam = lay.row_scale[:, None] * nu / lay.cost_scale
        traj = PiecewiseBezier(problem.trajectory.control_points + eps, lay.breakpoints, copy=False)
        return DeformationResult(
            trajectory=traj,
            displacements=eps,
            cost=self._cost(eps, problem),
            objective=objective / lay.cost_scale,
            multipliers=lam,
            residuals=self._residuals(st, x, b),
            plugin_violations={k: v for k, v in violations.items() if k != "btd"},
            status="optimal" if raw.status in ("Solved", "solved") else raw.status,
            method=self.method,
            setup_time=setup_time,
            solve_time=solve_time,
            iterations=raw.iterations,
            problem=problem,
            info={"solver_time": raw.solver_time, "compilations": self.compilations},
        )

    def _cost(self, eps: NDArray[np.float64], problem: DeformationProblem) -> float:
        """BTD cost (eqs. 4/11) plus soft penalties, as :meth:`DeformationProblem.cost`."""
        e = eps.reshape(-1, self._dim)
        value = float(np.sum(e * (self._gram @ e)))
        lay = self.layout
        if lay.soft_index.size:
            res = self._J_soft @ e - problem.vectors[lay.soft_index]
            value += float(np.sum(self._w_soft * np.sum(res**2, axis=1)))
        return value

    def _residuals(self, st: _Structure, x: NDArray, b: NDArray) -> dict[str, float]:
        """BTD residuals per family in their own units, as :meth:`DeformationProblem.residuals`."""
        lay = self.layout
        res = ((st.A0 @ x - b).reshape(lay.n_rows, self._dim)) / lay.row_scale[:, None]
        return lay.residuals_by_family(res)

    def _violations(
        self,
        st: _Structure,
        x: NDArray,
        b: NDArray,
        values: list[tuple[NDArray, ...]],
        vecs: list[tuple[NDArray, ...]],
    ) -> tuple[dict[str, float], float]:
        """Largest violation per source (scaled program units, ≥ 0) and ``max |h|``."""
        out = {"btd": float(np.abs(st.A0 @ x - b).max(initial=0.0))}
        h_max = 0.0
        for t, vv in zip(st.terms, vecs, strict=True):
            if t.kind == "cost":
                continue
            mx = t.mats[0] @ x
            if t.kind == "eq":
                val = float(np.abs(mx - vv[0]).max(initial=0.0))
            elif t.kind == "ineq":
                val = float(np.maximum(mx - vv[0], 0.0).max(initial=0.0))
                h_max = max(h_max, float(np.abs(vv[0]).max(initial=0.0)))
            else:
                count = vv[1].shape[0]
                lhs = np.linalg.norm((mx + vv[0]).reshape(count, t.dim), axis=1)
                rhs = t.mats[1] @ x + vv[1]
                val = float(np.maximum(lhs - rhs, 0.0).max(initial=0.0))
            out[t.name] = max(out.get(t.name, 0.0), val)
        return out, h_max

    def __repr__(self) -> str:
        lay = self.layout
        names = ", ".join(c.name for c in self.constraints)
        return (
            f"CompiledDeformation(k={lay.k}, degree={lay.degree}, m={lay.m}, "
            f"solver={self.method!r}, constraints=[{names}], compilations={self.compilations})"
        )
