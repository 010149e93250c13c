"""The one place where a backend's answer is checked, unscaled and turned into a result.

Every path — :func:`btd_qp.deform`, :class:`~btd_qp.compiled.CompiledDeformation`,
:func:`btd_qp.cross_check`, the comparison — hands its :class:`~btd_qp.backends.Solution` to
:func:`accept`, which

1. classifies a failure (time limit, infeasible — naming the conflicting plugins — or failed);
2. checks feasibility **row by row, relative to each row's own scale**
   ``max(|rhs_i|, ‖row_i‖₁ ‖x‖∞)`` (never an absolute floor), with a floor only at the
   floating-point resolution of the coordinates;
3. checks optimality: against the closed form when there are no inequalities, otherwise
   stationarity, dual feasibility and complementarity where the backend gives duals;
4. unscales: displacements, the paper's multipliers ``λ``, the BTD cost, residuals per
   constraint family (hard targets, soft-target misses, C0, C1, end conditions).

The tolerances are in :data:`FEASIBILITY_TOL`, :data:`OPTIMALITY_TOL` (docs/guarantees.md).
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .backends.base import Solution, Status
from .exceptions import InfeasibleError, SolverFailedError, SolverTimeoutError
from .problem import DeformationLayout, DeformationProblem
from .qp import ConvexProgram
from .trajectory import PiecewiseBezier

__all__ = [
    "FEASIBILITY_TOL",
    "OPTIMALITY_TOL",
    "TOLERANCES",
    "DeformationResult",
    "accept",
    "relative_violations",
]

# Agreement with the closed form, in metres relative to max(1, max|ε|), with settings="high"
# (what the cross-check and the comparison report).
TOLERANCES: dict[str, float] = {
    "closed-form": 1e-9,
    "interior-point/direct": 1e-6,
    "interior-point (SOCP reformulation)": 1e-5,
    "first-order": 1e-4,
}
# Largest accepted violation of a constraint row, relative to that row's own scale.
FEASIBILITY_TOL: dict[str, float] = {
    "closed-form": 1e-8,
    "interior-point/direct": 1e-6,
    "interior-point (SOCP reformulation)": 1e-5,
    "first-order": 1e-4,
}
# Largest accepted relative error of optimality: distance to the closed form (relative to
# max|ε*|), or the relative stationarity / complementarity residual.
OPTIMALITY_TOL: dict[str, float] = {
    "closed-form": 1e-8,
    "interior-point/direct": 1e-6,
    "interior-point (SOCP reformulation)": 1e-5,
    "first-order": 1e-4,
}
# Below this multiple of the machine epsilon times the coordinates' magnitude, a violation
# is beneath the resolution of the deformed control points themselves.
_RESOLUTION = 1e3 * np.finfo(float).eps
# Programs with at most this many unknowns keep P dense in the check's plan.
_DENSE_P = 400
_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)


def _load_check() -> Any:
    from . import _check_kernels

    return _check_kernels


def _kernels() -> Any:
    """:mod:`btd_qp._check_kernels` in ``BTD_QP_ACCELERATOR=numba`` mode, else ``None``
    (numba unusable: the numpy path, with one warning)."""
    from ._accel import compiled_module

    return compiled_module(_load_check, "the compiled answer check")


@dataclass
class DeformationResult:
    """Outcome of one deformation.

    Attributes
    ----------
    trajectory : PiecewiseBezier
        The deformed trajectory ``S_ε(α)`` (eq. 3).
    displacements : ndarray, shape (k, n+1, d)
        Control-point displacements ``ε`` [m].
    cost : float
        BTD cost (eq. 4/11) ``∫ ||S_ε − α||² dt`` plus soft-target penalties [m²·s].
    objective : float
        Full objective including plugin cost terms [m²·s].
    multipliers : ndarray, shape (rows, d) or None
        The paper's ``λ`` of the BTD equality rows (``D X = b`` convention), where the
        solver reports duals.
    residuals : dict
        Largest violation of each BTD constraint family (``"target"`` — the hard targets —,
        ``"C0"``, ``"C1"``, end velocities) in its own units (m, m/s); and
        ``"soft_target"``, the largest miss ``|S_ε(t_j) − T_j|`` of a soft target [m], which
        is a trade-off of the cost, not a violation (not counted by :attr:`max_residual`).
    plugin_violations : dict
        Largest violation of each plugin's convex constraints (scaled units, ≥ 0).
    status : Status
        ``"optimal"`` or ``"optimal_inaccurate"`` (a :class:`~btd_qp.backends.Status`).
    method : str
    setup_time, solve_time : float
        Seconds to build (or update) the solver's problem and to solve it.
    iterations : int or None
    problem : DeformationProblem
    info : dict
        ``"solver_status"`` (the solver's own words), ``"feasibility"`` and
        ``"optimality"`` (the relative errors found by the check), and backend details.
    """

    trajectory: PiecewiseBezier
    displacements: NDArray[np.float64]
    cost: float
    objective: float
    multipliers: NDArray[np.float64] | None
    residuals: dict[str, float]
    plugin_violations: dict[str, float]
    status: Status
    method: str
    setup_time: float
    solve_time: float
    iterations: int | None
    problem: DeformationProblem
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def max_residual(self) -> float:
        """Largest BTD constraint residual (soft-target misses excluded)."""
        return max((v for k, v in self.residuals.items() if k != "soft_target"), default=0.0)


def _fmt(value: float) -> str:
    return f"{float(value):.3g}"


class _Plan:
    """Everything the check needs that depends only on the program's matrices: every
    constraint row stacked once (``R``: equality and inequality rows, then per cone batch
    the rows of ``F`` and of ``c``) as CSR arrays, row norms and index arrays. Cached per
    structure, so that a compiled re-solve pays a few vectorised operations per check; a
    program with the same sparsity patterns but new numbers (a plugin re-evaluated for a new
    reference) reuses the index work and only refreshes the values (:meth:`refreshed`)."""

    def __init__(self, program: ConvexProgram) -> None:
        mats: list[sp.csr_matrix] = []
        lin: list[tuple[int, str, int, int]] = []  # (block, source, start, stop) in R
        self.cones: list[tuple[int, str, int, int, int]] = []  # (block, source, start, p, q)
        r = 0
        for i, b in enumerate(program.blocks):
            if b.kind == "cost" or b.rows == 0:
                continue
            mats += list(b.mats)
            if b.kind == "soc":
                self.cones.append((i, b.source, r, b.rows, b.dim))
                r += b.rows * (b.dim + 1)
            else:
                lin.append((i, b.source, r, r + b.rows))
                r += b.rows
        mats = [m if sp.issparse(m) and m.format == "csr" else sp.csr_matrix(m) for m in mats]
        self.n_rows = r
        self.layout = weakref.ref(program.problem.layout)
        # the structure: each matrix's pattern, and R's row and column of every stored entry
        # (R is the matrices stacked, its values their values concatenated)
        self.patterns = [(m.shape, m.indptr.copy(), m.indices.copy()) for m in mats]
        self.mats = list(mats)  # the matrices themselves: an unchanged one is the same object
        self.n_vars = program.n_vars
        offsets = np.cumsum([0, *[m.shape[0] for m in mats]])
        rows = [
            o + np.repeat(np.arange(m.shape[0]), np.diff(m.indptr))
            for o, m in zip(offsets, mats, strict=False)
        ]
        self._row_of = np.concatenate(rows or [np.zeros(0, np.intp)]).astype(np.intp)
        self._cols = np.concatenate([m.indices for m in mats] or [np.zeros(0, np.intp)]).astype(
            np.intp
        )
        data = np.concatenate([m.data for m in mats] or [np.zeros(0)]).astype(np.float64)
        # where each matrix's values lie in R's values (a refresh rewrites only the new ones)
        self._spans = np.cumsum([0, *[m.nnz for m in mats]]).tolist()
        # linear rows (equalities and inequalities), vectorised
        self.lin_blocks = [i for i, *_ in lin]
        self.lin_idx = (
            np.concatenate([np.arange(a, b) for _, _, a, b in lin]) if lin else np.zeros(0, int)
        )
        kinds = [program.blocks[i].kind for i in self.lin_blocks]
        sizes = [b - a for _, _, a, b in lin]
        self.ineq_mask = np.repeat([k == "ineq" for k in kinds], sizes).astype(bool)
        self.eq_idx = self.lin_idx[~self.ineq_mask]
        self.ineq_idx = self.lin_idx[self.ineq_mask]
        self.lin_starts = np.cumsum([0, *sizes[:-1]]).astype(np.intp)
        self.lin_sources = [src for _, src, _, _ in lin]
        # the BTD rows grouped by constraint family (for the messages)
        lay = program.problem.layout
        d = program.problem.dim
        fam_rows: dict[str, list[int]] = {}
        for blk in lay.blocks:
            rows = np.arange(blk.start, blk.stop)
            parts = (
                {"C0": rows[0::2], "C1": rows[1::2]} if blk.kind == "joints" else {blk.kind: rows}
            )
            for name, rr in parts.items():
                idx = (rr[:, None] * d + np.arange(d)[None, :]).ravel()
                if idx.size:
                    fam_rows.setdefault(f"btd: {name}", []).extend(idx.tolist())
        self.btd_names = list(fam_rows)
        self.btd_order = np.array([i for rr in fam_rows.values() for i in rr], dtype=np.intp)
        self.btd_starts = np.cumsum([0, *[len(rr) for rr in fam_rows.values()][:-1]]).astype(
            np.intp
        )
        # the residual families' names as DeformationLayout.residuals_by_family spells them
        self.btd_families = [name.removeprefix("btd: ") for name in self.btd_names]
        self.all_families = [
            name
            for blk in lay.blocks
            for name in (("C0", "C1") if blk.kind == "joints" else (blk.kind,))
        ]
        # every cone of every batch at once: rows of F (cone by cone) and of c in R
        empty = np.zeros(0, np.intp)
        self.cone_blocks = [i for i, *_ in self.cones]
        self.cone_sources = [src for _, src, *_ in self.cones]
        self.cone_F_idx = np.concatenate(
            [np.arange(a, a + p * q) for _, _, a, p, q in self.cones] or [empty]
        )
        self.cone_t_idx = np.concatenate(
            [np.arange(a + p * q, a + p * (q + 1)) for _, _, a, p, q in self.cones] or [empty]
        )
        dims = np.concatenate([np.full(p, q, np.intp) for *_, p, q in self.cones] or [empty])
        self.cone_dims = dims
        self.cone_row_starts = np.concatenate([[0], np.cumsum(dims)[:-1]]).astype(np.intp)
        # cone i's rows in cone_F_idx: _cone_ptr[i] to _cone_ptr[i + 1] (CSR-like, n_c + 1)
        self._cone_ptr = np.append(self.cone_row_starts[: dims.size], self.cone_F_idx.size)
        counts = [p for *_, p, _ in self.cones]
        self.cone_batch_starts = np.cumsum([0, *counts[:-1]]).astype(np.intp)
        self._set_values(data, program.P)

    def _set_values(self, data: NDArray[np.float64], P: sp.spmatrix) -> None:
        """The value-dependent parts: ``R``'s values, row norms, ``P``."""
        self._data = data
        self._abs = np.abs(data)
        norms = np.bincount(self._row_of, weights=self._abs, minlength=self.n_rows)
        self.lin_norms = norms[self.lin_idx]
        self.lin_floor = _RESOLUTION * self.lin_norms  # times the coordinates: resolution
        # per cone ‖F_i‖₁ + ‖c_i‖₁ (its rows' norms summed)
        self.cone_norms = (
            _segment_sum(norms[self.cone_F_idx], self.cone_row_starts) + norms[self.cone_t_idx]
            if self.cone_t_idx.size
            else np.zeros(0)
        )
        self.cone_floor = _RESOLUTION * self.cone_norms
        # R and the cones as the compiled check takes them (btd_qp._check_kernels)
        self.r_coo = (self._row_of, self._cols, data, self._abs, self.n_rows)
        self.cones_coo = (self.cone_F_idx, self.cone_t_idx, self._cone_ptr, self.cone_norms)
        if P is not getattr(self, "P", None):
            self.P = P
            self.p_norm = float(np.asarray(abs(P).sum(axis=1)).max(initial=0.0))
            # a small P is multiplied faster dense (no sparse dispatch per check)
            self._P_dense = P.toarray() if self.n_vars <= _DENSE_P else None

    def p_times(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """``P x``."""
        return self._P_dense @ x if self._P_dense is not None else self.P @ x

    # R's products straight from its CSR arrays (no sparse objects per check)
    def r_times(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """``R x``."""
        return np.bincount(self._row_of, self._data * x[self._cols], minlength=self.n_rows)

    def rt_times(self, y: NDArray[np.float64]) -> NDArray[np.float64]:
        """``Rᵀ y``."""
        return np.bincount(self._cols, self._data * y[self._row_of], minlength=self.n_vars)

    def abs_rt_times(self, y: NDArray[np.float64]) -> NDArray[np.float64]:
        """``|R|ᵀ y``."""
        return np.bincount(self._cols, self._abs * y[self._row_of], minlength=self.n_vars)

    def matches(self, program: ConvexProgram) -> bool:
        """Whether ``program``'s constraint matrices have exactly this plan's patterns."""
        return self._matching(program) is not None

    def _matching(self, program: ConvexProgram) -> list[Any] | None:
        """``program``'s constraint matrices if they have exactly this plan's patterns."""
        mats = [m for b in program.blocks if b.kind != "cost" and b.rows for m in b.mats]
        if len(mats) != len(self.patterns) or program.n_vars != self.n_vars:
            return None
        for m, last, (shape, ptr, ind) in zip(mats, self.mats, self.patterns, strict=True):
            if m is last:
                continue
            if (
                not sp.issparse(m)
                or m.format != "csr"
                or m.shape != shape
                or not np.array_equal(m.indptr, ptr)
                or not np.array_equal(m.indices, ind)
            ):
                return None
        return mats

    def refreshed(self, program: ConvexProgram, mats: list[Any] | None = None) -> _Plan:
        """A plan for ``program`` (same patterns, :meth:`matches`) with its own values
        (``mats``: its constraint matrices, as :meth:`_matching` returned them)."""
        new = object.__new__(_Plan)
        new.__dict__.update(self.__dict__)
        if mats is None:
            mats = [m for b in program.blocks if b.kind != "cost" and b.rows for m in b.mats]
        data = self._data.copy()  # the values of the matrices that are the same objects
        spans = self._spans
        for i, (m, last) in enumerate(zip(mats, self.mats, strict=True)):
            if m is not last:
                data[spans[i] : spans[i + 1]] = m.data
        new._set_values(data, program.P)
        new.mats = mats
        return new


def _segment_sum(values: NDArray[np.float64], starts: NDArray[np.intp]) -> NDArray[np.float64]:
    """Sums of consecutive non-empty segments starting at ``starts`` (every cone has ≥ 1 row)."""
    return np.add.reduceat(values, starts) if starts.size else np.zeros(0)


_PLANS: OrderedDict[tuple[int, ...], tuple[tuple[Any, ...], _Plan]] = OrderedDict()
# the last plan per structure (layout, block kinds and shapes): new numbers, same patterns
_BY_STRUCTURE: OrderedDict[tuple[Any, ...], _Plan] = OrderedDict()


def _plan(program: ConvexProgram) -> _Plan:
    mats = (program.P0, *(m for b in program.blocks for m in b.mats))
    key = tuple(id(m) for m in mats)
    hit = _PLANS.get(key)
    if hit is not None:
        _PLANS.move_to_end(key)
        return hit[1]
    # shapes and patterns are compared by matches(); the key only narrows the candidates
    skey = (id(program.problem.layout), program.n_vars, tuple(b.kind for b in program.blocks))
    last = _BY_STRUCTURE.get(skey)
    same = (
        last._matching(program)
        if last is not None and last.layout() is program.problem.layout
        else None
    )
    plan = last.refreshed(program, same) if same is not None else _Plan(program)
    _BY_STRUCTURE[skey] = plan
    _BY_STRUCTURE.move_to_end(skey)
    if len(_BY_STRUCTURE) > 16:
        _BY_STRUCTURE.popitem(last=False)
    _PLANS[key] = (mats, plan)  # the matrices are kept alive: their ids stay valid
    if len(_PLANS) > 16:
        _PLANS.popitem(last=False)
    return plan


class _Evaluation:
    """The point ``x`` evaluated once: every constraint row, residuals, scales, ``P x``.

    The arithmetic runs in numpy, or in the compiled kernels of :mod:`btd_qp._check_kernels`
    (``BTD_QP_ACCELERATOR=numba``: one call instead of some sixty small ones; the same
    formulas and order of summation, tested equal to 1e-12 relative).
    """

    def __init__(self, program: ConvexProgram, x: NDArray[np.float64], kernels: Any = None) -> None:
        plan = _plan(program)
        self.plan = plan
        self.program = program
        self.kernels = kernels
        self.px = plan.p_times(x)
        problem = program.problem
        self.coords = max(
            float(np.abs(problem.trajectory.control_points).max(initial=0.0)),
            float(np.abs(problem.targets).max(initial=0.0)),
        )
        blocks = program.blocks
        rhs = (
            np.concatenate([blocks[i].vecs[0] for i in plan.lin_blocks])
            if plan.lin_blocks
            else np.zeros(0)
        )
        has_cones = bool(plan.cone_t_idx.size)
        if has_cones:
            g = np.concatenate([blocks[i].vecs[0] for i in plan.cone_blocks])
            e = np.concatenate([blocks[i].vecs[1] for i in plan.cone_blocks])
        else:
            g = e = _EMPTY
        if kernels is not None:
            (
                self.xmax,
                self.lin_signed,
                self.lin_res,
                self.lin_scale,
                self.lin_rel,
                self.cone_X,
                self.cone_t,
                self.cone_xnorm,
                self.cone_res,
                self.cone_scale,
                self.cone_rel,
            ) = kernels.evaluate(
                np.ascontiguousarray(x, dtype=np.float64),
                plan.r_coo,
                plan.lin_idx,
                plan.ineq_mask,
                rhs,
                plan.lin_norms,
                plan.lin_floor,
                plan.cones_coo,
                g,
                e,
                plan.cone_floor,
                self.coords,
            )
            return
        values = plan.r_times(x)
        self.xmax = float(np.abs(x).max(initial=0.0))
        signed = values[plan.lin_idx] - rhs
        self.lin_signed = signed
        self.lin_res = np.where(plan.ineq_mask, np.maximum(signed, 0.0), signed)
        self.lin_scale = np.maximum(np.abs(rhs), plan.lin_norms * self.xmax)
        self.lin_rel = self._rel(self.lin_res, self.lin_scale, plan.lin_floor)
        if has_cones:
            starts = plan.cone_row_starts
            self.cone_X = values[plan.cone_F_idx] + g  # every cone's rows, stacked
            self.cone_t = values[plan.cone_t_idx] + e
            self.cone_xnorm = np.sqrt(_segment_sum(self.cone_X * self.cone_X, starts))
            self.cone_res = np.maximum(self.cone_xnorm - self.cone_t, 0.0)
            rhs_c = np.maximum(np.sqrt(_segment_sum(g * g, starts)), np.abs(e))
            self.cone_scale = np.maximum(rhs_c, plan.cone_norms * self.xmax)
            self.cone_rel = self._rel(self.cone_res, self.cone_scale, plan.cone_floor)
        else:
            self.cone_X = self.cone_t = self.cone_xnorm = _EMPTY
            self.cone_res = self.cone_scale = self.cone_rel = _EMPTY

    def _rel(self, res: NDArray, scale: NDArray, floor: NDArray) -> NDArray[np.float64]:
        """``|res| / scale``, zero where ``|res|`` is below ``floor`` times the coordinates
        (the resolution; ``floor = _RESOLUTION ‖row‖₁``)."""
        viol = np.abs(res)
        keep = viol > floor * self.coords
        return np.where(keep, viol, 0.0) / np.where(keep, scale, 1.0)

    def relative(self) -> tuple[float, str, dict[str, float]]:
        plan = self.plan
        out: dict[str, float] = {}
        rel = self.lin_rel
        if rel.size:
            per_block = np.maximum.reduceat(rel, plan.lin_starts)
            for source, value in zip(plan.lin_sources, per_block, strict=True):
                if source != "btd":
                    out[source] = max(out.get(source, 0.0), float(value))
            if plan.btd_order.size:
                btd = np.maximum.reduceat(rel[plan.btd_order], plan.btd_starts)
                out.update(zip(plan.btd_names, btd.tolist(), strict=True))
        if plan.cone_t_idx.size:
            rel_c = self.cone_rel
            per_batch = np.maximum.reduceat(rel_c, plan.cone_batch_starts)
            for source, value in zip(plan.cone_sources, per_batch.tolist(), strict=True):
                out[source] = max(out.get(source, 0.0), value)
        if not out:
            return 0.0, "", out
        worst = max(out, key=lambda k: out[k])
        return out[worst], worst, out

    def btd_residuals(self) -> dict[str, float]:
        """Largest residual of each BTD constraint family in its own units (m, m/s), as
        :meth:`~btd_qp.problem.DeformationLayout.residuals_by_family` gives them."""
        plan = self.plan
        lay = self.program.problem.layout
        if not plan.btd_order.size:
            return lay.residuals_by_family(np.zeros((lay.n_rows, self.program.problem.dim)))
        if not hasattr(plan, "btd_unscale"):
            # scaled row r·d + c is unscaled by 1/row_scale[r]
            plan.btd_unscale = (
                1.0 / np.repeat(lay.row_scale, self.program.problem.dim)[plan.btd_order]
            )
        res = np.abs(self.lin_res[plan.btd_order]) * plan.btd_unscale
        worst = np.maximum.reduceat(res, plan.btd_starts).tolist()
        out = dict.fromkeys(plan.all_families, 0.0)  # empty families too, as the layout's
        out.update(zip(plan.btd_families, worst, strict=True))
        return out

    def violations(self) -> dict[str, float]:
        """Largest absolute violation per plugin (scaled units)."""
        plan = self.plan
        out: dict[str, float] = {}
        if self.lin_res.size:
            per_block = np.maximum.reduceat(np.abs(self.lin_res), plan.lin_starts)
            for source, value in zip(plan.lin_sources, per_block, strict=True):
                if source != "btd":
                    out[source] = max(out.get(source, 0.0), float(value))
        if plan.cone_t_idx.size:
            per_batch = np.maximum.reduceat(self.cone_res, plan.cone_batch_starts)
            for source, value in zip(plan.cone_sources, per_batch.tolist(), strict=True):
                out[source] = max(out.get(source, 0.0), value)
        return out

    def kkt_error(self, sol: Solution) -> float | None:
        """Relative KKT error: stationarity, dual feasibility, complementarity (``None``
        without duals in the expected shapes)."""
        plan = self.plan
        program = self.program
        nu, mu, cones = sol.eq_duals, sol.ineq_duals, sol.cone_duals
        if nu is None or mu is None or cones is None:
            return None
        if nu.shape != plan.eq_idx.shape or mu.shape != plan.ineq_idx.shape:
            return None
        if len(cones) != len(plan.cones):
            return None
        for (*_, p, q), (w, u) in zip(plan.cones, cones, strict=True):
            if w.shape != (p,) or u.shape != (p * q,):
                return None
        if cones:
            w_all = np.concatenate([w for w, _ in cones])
            u_all = np.concatenate([u for _, u in cones])
        else:
            w_all = u_all = _EMPTY
        if self.kernels is not None:
            m = plan.ineq_mask
            return float(
                self.kernels.kkt_error(
                    self.px,
                    np.ascontiguousarray(program.q, dtype=np.float64),
                    plan.r_coo,
                    plan.eq_idx,
                    plan.ineq_idx,
                    np.ascontiguousarray(nu, dtype=np.float64),
                    np.ascontiguousarray(mu, dtype=np.float64),
                    plan.lin_norms[m],
                    self.lin_signed[m],
                    self.lin_scale[m],
                    plan.cones_coo,
                    np.ascontiguousarray(w_all, dtype=np.float64),
                    np.ascontiguousarray(u_all, dtype=np.float64),
                    self.cone_X,
                    self.cone_t,
                    self.cone_xnorm,
                    self.cone_scale,
                    plan.p_norm,
                    self.coords,
                    self.xmax,
                )
            )
        y = np.zeros(plan.n_rows)
        y[plan.eq_idx] = nu
        y[plan.ineq_idx] = mu
        if cones:
            y[plan.cone_F_idx] = -u_all
            y[plan.cone_t_idx] = -w_all
        grad = self.px + program.q + plan.rt_times(y)
        scale = max(
            float(np.abs(self.px).max(initial=0.0)),
            float(np.abs(program.q).max(initial=0.0)),
            float(plan.abs_rt_times(np.abs(y)).max(initial=0.0)),
            1e-8 * plan.p_norm * self.coords,  # "do nothing" answers: every term near zero
        )
        if scale == 0.0:
            return 0.0
        worst = float(np.abs(grad).max(initial=0.0)) / scale
        # a multiplier counts by its share of the gradient the coordinates would give (noise
        # on inactive rows is harmless), a slack by its row's own scale
        dual_scale = max(scale, plan.p_norm * max(self.coords, self.xmax))
        if mu.size:
            m = plan.ineq_mask
            share = mu * plan.lin_norms[m] / dual_scale
            worst = max(worst, float(max(0.0, -share.min())))
            slack = np.maximum(-self.lin_signed[m], 0.0)
            row_scale = self.lin_scale[m]
            comp = np.divide(
                np.abs(share) * slack, row_scale, out=np.zeros_like(slack), where=row_scale > 0
            )
            worst = max(worst, float(comp.max(initial=0.0)))
        if cones and plan.cone_t_idx.size:
            starts = plan.cone_row_starts
            share = plan.cone_norms / dual_scale
            unorm = np.sqrt(_segment_sum(u_all * u_all, starts))
            dual_viol = np.maximum(unorm - w_all, 0.0) * share
            worst = max(worst, float(dual_viol.max(initial=0.0)))
            t = self.cone_t
            gap = np.abs(w_all * t + _segment_sum(u_all * self.cone_X, starts)) * share
            cscale = np.maximum(np.maximum(np.abs(t), self.cone_xnorm), self.cone_scale)
            rel = np.divide(gap, cscale, out=np.zeros_like(gap), where=cscale > 0)
            worst = max(worst, float(rel.max(initial=0.0)))
        return worst


def relative_violations(
    program: ConvexProgram, x: NDArray[np.float64]
) -> tuple[float, str, dict[str, float]]:
    """Largest violation of every row relative to the row's own scale.

    The scale of row ``i`` is ``max(|rhs_i|, ‖row_i‖₁ ‖x‖∞)`` — the magnitude of its data
    and of the answer — and a violation below ``_RESOLUTION ‖row_i‖₁ max(|Q|, |T|)`` (the
    floating-point resolution of the coordinates) counts as zero.

    Returns
    -------
    worst : float
    source : str
        Where the worst violation is (``"btd: target"``, a plugin name).
    per_source : dict
        Worst relative violation per source.
    """
    return _Evaluation(program, x).relative()


def stationarity(program: ConvexProgram, x: NDArray[np.float64], sol: Solution) -> float | None:
    """Relative KKT error of ``(x, duals)``: the worst of stationarity, dual feasibility and
    complementarity (``None`` when the backend gave no duals)."""
    return _Evaluation(program, x).kkt_error(sol)


_SOFT: weakref.WeakKeyDictionary[DeformationLayout, Any] = weakref.WeakKeyDictionary()


def _soft_rows(layout: DeformationLayout) -> sp.csr_matrix | NDArray[np.float64]:
    """The rows ``J_s`` of the soft targets (dense for a small layout: one BLAS product)."""
    rows = _SOFT.get(layout)
    if rows is None:
        rows = sp.csr_matrix(layout.J[layout.soft_index])
        if rows.shape[1] <= _DENSE_P:
            rows = rows.toarray()
        _SOFT[layout] = rows
    return rows


def _fail(
    program: ConvexProgram,
    sol: Solution,
    method: str,
    diagnose: Callable[[], list[str]] | None,
) -> SolverFailedError:
    if sol.status == Status.TIME_LIMIT:
        return SolverTimeoutError(
            f"{method} stopped at its time limit (status: {sol.solver_status}); raise "
            "time_limit or use a faster method",
            method=method,
            status=str(Status.TIME_LIMIT),
        )
    if sol.status == Status.INFEASIBLE:
        conflicting = diagnose() if diagnose is not None else []
        msg = f"{method} reports the problem infeasible (status: {sol.solver_status})"
        if conflicting:
            msg += f"; conflicting plugin(s): {', '.join(conflicting)}"
        return InfeasibleError(
            msg, method=method, status=str(Status.INFEASIBLE), conflicting=conflicting
        )
    return SolverFailedError(
        f"{method} failed (status: {sol.solver_status or sol.status}). Try another method "
        "(btd_qp.available_methods()) or settings='high'.",
        method=method,
        status=sol.solver_status or str(sol.status),
        details=sol.info,
    )


_TIGHTEN = "Tighten the solver's tolerances (settings='high') or use another method."


def _rejected(
    method: str, sol: Solution, finding: str, status: str, details: dict[str, float]
) -> SolverFailedError:
    """The error for a point that ``method`` reported solved (``sol.solver_status``) and the
    check rejects: "<method> reported '<status>' but its point <finding>"; ``status`` and
    ``details`` (the measured figures) as :class:`SolverFailedError` carries them."""
    return SolverFailedError(
        f"{method} reported '{sol.solver_status}' but its point {finding}",
        method=method,
        status=status,
        details=details,
    )


def check_tolerances(
    solver_class: str, feasibility_tol: float | None = None, optimality_tol: float | None = None
) -> tuple[float, float]:
    """The check's ``(feasibility, optimality)`` tolerances (relative) for a solver class:
    :data:`FEASIBILITY_TOL` and :data:`OPTIMALITY_TOL` of ``solver_class`` (the key of the
    tables), a given ``feasibility_tol`` / ``optimality_tol`` overriding its class's."""
    return (
        FEASIBILITY_TOL[solver_class] if feasibility_tol is None else feasibility_tol,
        OPTIMALITY_TOL[solver_class] if optimality_tol is None else optimality_tol,
    )


def accept(
    program: ConvexProgram,
    sol: Solution,
    method: str,
    tolerances: tuple[float, float],
    *,
    closed_form: Callable[[], NDArray[np.float64]] | None = None,
    diagnose: Callable[[], list[str]] | None = None,
) -> DeformationResult:
    """Check ``sol`` against ``program`` and return the unscaled result.

    Parameters
    ----------
    program : ConvexProgram
    sol : Solution
    method : str
        Name used in messages and in the result.
    tolerances : (float, float)
        The largest accepted relative violation of a constraint row and relative distance
        from optimality (:func:`check_tolerances`).
    closed_form : callable, optional
        Returns the exact ``x`` of an equality-only program (the optimality reference);
        ``None`` skips that comparison (the closed form itself).
    diagnose : callable, optional
        Returns the conflicting plugins' names when the solver reports infeasibility.

    Raises
    ------
    SolverTimeoutError, InfeasibleError, SolverFailedError
    """
    if not sol.success:
        raise _fail(program, sol, method, diagnose)
    x = sol.x
    assert x is not None
    checked_by_kkt = sol.info.get("checked_by") == "KKTSystem"
    feas_tol, opt_tol = tolerances
    info: dict[str, Any] = {
        **sol.info,
        "solver_status": sol.solver_status,
        "solver_time": sol.solver_time,
    }
    if checked_by_kkt:  # the plain closed form: KKTSystem checked its own accuracy
        return _result(program, sol, x, method, info, None)
    evaluation = _Evaluation(program, x, _kernels())
    worst, where, per_source = evaluation.relative()
    info["feasibility"] = worst
    if not worst <= feas_tol:  # NaN too
        raise _rejected(
            method,
            sol,
            f"violates the constraints (largest relative violation {_fmt(worst)} in "
            f"{where!r}, tolerance {_fmt(feas_tol)}); the answer is rejected. {_TIGHTEN}",
            "constraint violation",
            per_source,
        )
    # the optimality figure: the distance from the closed form (equalities only) or the
    # relative KKT residual; (figure, its key in the details, the finding's wording)
    optimality: tuple[float, str, str] | None = None
    if not program.has_inequalities and closed_form is not None:
        exact = closed_form()
        size = max(float(np.abs(exact).max(initial=0.0)), _RESOLUTION)
        error = float(np.abs(x - exact).max(initial=0.0)) / size
        optimality = (
            error,
            "relative_error",
            "it differs from the closed form by {} (relative; tolerance {}). This problem has "
            "no inequalities: method='kkt' solves it exactly.",
        )
    elif program.has_inequalities:
        error_kkt = evaluation.kkt_error(sol)
        if error_kkt is not None:
            optimality = (
                error_kkt,
                "kkt_residual",
                "relative KKT residual {} (stationarity, complementarity; tolerance {}). "
                + _TIGHTEN,
            )
    if optimality is not None:
        error, key, wording = optimality
        info["optimality"] = error
        if not error <= opt_tol:  # NaN too
            finding = "is not optimal: " + wording.format(_fmt(error), _fmt(opt_tol))
            raise _rejected(method, sol, finding, "not optimal", {key: error})
    return _result(program, sol, x, method, info, evaluation)


def _deformed(reference: PiecewiseBezier, eps: NDArray[np.float64]) -> PiecewiseBezier:
    """``S_ε = α + ε`` on ``α``'s breakpoints, without re-validating them: the reference was
    validated when it was built and ``ε`` is finite (:attr:`Solution.success`). Equal to
    ``PiecewiseBezier(α.control_points + ε, α.breakpoints)`` (tests/test_reduced.py)."""
    cp = reference.control_points + eps
    cp.setflags(write=False)
    out = object.__new__(PiecewiseBezier)
    out._control_points = cp
    out._breakpoints = reference.breakpoints  # read-only arrays, shared
    out._durations = reference.durations
    return out


def _result(
    program: ConvexProgram,
    sol: Solution,
    x: NDArray[np.float64],
    method: str,
    info: dict[str, Any],
    evaluation: _Evaluation | None,
) -> DeformationResult:
    """The unscaled result (``evaluation`` None: the plain closed form, no plugin rows)."""
    problem = program.problem
    lay = problem.layout
    d = problem.dim
    eps = x.reshape(lay.k, lay.degree + 1, d)
    c = lay.cost_scale
    lam = None
    n_btd = program.n_btd_rows
    if sol.eq_duals is not None and sol.eq_duals.size >= n_btd:
        lam = lay.row_scale[:, None] * sol.eq_duals[:n_btd].reshape(lay.n_rows, d)
        lam /= c  # in place: no second (rows, d) temporary
    if evaluation is None:  # the closed form's check may have measured its rows already
        rows = info.pop("residual_rows", None)
        residuals = problem.residuals(eps) if rows is None else lay.residuals_by_family(rows)
    else:
        residuals = evaluation.btd_residuals()
    if lay.soft_index.size:
        miss = _soft_rows(lay) @ eps.reshape(-1, d) - problem.vectors[lay.soft_index]
        residuals["soft_target"] = float(np.sqrt(np.einsum("jc,jc->j", miss, miss).max()))
    if evaluation is None:
        cost = info.pop("cost", None)  # the closed form's check may have summed it too
        if cost is None:
            cost = problem.cost(eps)
        objective = cost
        violations: dict[str, float] = {}
    else:
        p0x = evaluation.px if evaluation.plan.P is program.P0 else program.P0 @ x
        cost = (0.5 * float(x @ p0x) + float(program.q0 @ x) + program.r0) / c
        # the plugins' cost terms on top (ConvexProgram.objective without a second P0 x)
        extra = 0.0
        for b in program.blocks:
            if b.kind == "cost":
                res = b.mats[0] @ x - b.vecs[0]
                extra += float(res @ res)
        objective = cost + extra / c
        violations = evaluation.violations()
    return DeformationResult(
        trajectory=_deformed(problem.trajectory, eps),
        displacements=eps,
        cost=cost,
        objective=objective,
        multipliers=lam,
        residuals=residuals,
        plugin_violations=violations,
        status=Status.INACCURATE if sol.status == Status.INACCURATE else Status.OPTIMAL,
        method=method,
        setup_time=sol.setup_time,
        solve_time=sol.solve_time,
        iterations=sol.iterations,
        problem=problem,
        info=info,
    )
