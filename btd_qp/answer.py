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

import itertools
import math
import operator
import weakref
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ._validation import frozen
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
# The parts of the compiled check's buffer (btd_qp._check_kernels.check), in its order
_WORK_PARTS = (
    "values",  # R x (n_rows,)
    "lin_signed",  # the linear rows (n_lin,) …
    "lin_res",
    "lin_scale",
    "lin_rel",
    "cone_X",  # every cone's X = F x + g (Σ p·q,)
    "cone_t",  # per cone (n_c,) …
    "cone_xnorm",
    "cone_res",
    "cone_scale",
    "cone_rel",
    "lin_block_rel",  # the maxima per linear block, BTD family and cone batch …
    "lin_block_res",
    "btd_rel",
    "btd_res",
    "cone_batch_rel",
    "cone_batch_res",
    "y",  # the KKT error's scratch: the duals per row (n_rows,), Rᵀy and |R|ᵀ|y| (n,) …
    "rty",
    "abs_rty",
    "ineq_norms",  # the inequality rows' norms, signed residuals and scales (n_ineq,)
    "ineq_signed",
    "ineq_scale",
    "rel_values",  # the figures per source: of relative() (its keys' order), violations()
    "viol_values",
)
_WORK_INDEX = {name: i for i, name in enumerate(_WORK_PARTS)}
# The plan's arrays packed for the compiled check (btd_qp._check_kernels.check), in its order
_INT_PARTS = (
    "_row_of",  # R's entries: rows, columns
    "_cols",
    "lin_idx",  # the linear rows, which are inequalities, the equality and inequality rows
    "ineq_mask",
    "eq_idx",
    "ineq_idx",
    "cone_F_idx",  # the cones' rows of F and c in R, where each cone's rows start
    "cone_t_idx",
    "_cone_ptr",
    "lin_starts",  # the segments of the maxima
    "btd_order",
    "btd_starts",
    "cone_batch_starts",
    "soft_index",
    "rel_lin",  # where each maximum goes in the figures per source
    "rel_btd",
    "rel_cone",
    "viol_lin",
    "viol_cone",
    "work_cuts",
)
_FLOAT_PARTS = (
    "_data",
    "_abs",
    "lin_norms",
    "lin_floor",
    "cone_norms",
    "cone_floor",
    "btd_unscale",
)


#: :func:`accept`'s default: the check's kernels as ``BTD_QP_ACCELERATOR`` says.
_FROM_ENV: Any = object()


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
        self.lin_head = int(bool(self.lin_blocks) and self.lin_blocks[0] == 0)  # the BTD block's
        self.vec_cache: tuple[Any, ...] | None = None  # the plugins' right-hand sides, stacked
        self.lin_idx = (
            np.concatenate([np.arange(a, b) for _, _, a, b in lin]) if lin else np.zeros(0, int)
        )
        kinds = [program.blocks[i].kind for i in self.lin_blocks]
        sizes = [b - a for _, _, a, b in lin]
        self.ineq_mask = np.repeat([k == "ineq" for k in kinds], sizes).astype(bool)
        self.eq_idx = self.lin_idx[~self.ineq_mask]
        self.ineq_idx = self.lin_idx[self.ineq_mask]
        self.eq_shape, self.ineq_shape = self.eq_idx.shape, self.ineq_idx.shape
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
        self.cone_shapes = [((p,), (p * q,)) for *_, p, q in self.cones]  # (w, u) per batch
        # scaled BTD row r·d + c is unscaled by 1/row_scale[r]
        self.btd_unscale = 1.0 / np.repeat(lay.row_scale, d)[self.btd_order]
        # the result's constants: λ = row_scale ν / c, the soft targets' rows, cost blocks
        self.n_btd = lay.n_rows * d
        self.lam_scale = lay.row_scale[:, None] / lay.cost_scale
        self.soft_all = bool(np.array_equal(lay.soft_index, np.arange(lay.m)))
        self.cost_blocks = [b for b in program.blocks if b.kind == "cost"]
        self.has_inequalities = program.has_inequalities
        n_lin, n_c, n = self.lin_idx.size, self.cone_t_idx.size, self.n_vars
        n_blocks = self.lin_starts.size if n_lin else 0
        n_fam = self.btd_starts.size if self.btd_order.size else 0
        n_batches = self.cone_batch_starts.size if n_c else 0
        sizes = [r, *[n_lin] * 4, self.cone_F_idx.size, *[n_c] * 5]
        sizes += [n_blocks, n_blocks, n_fam, n_fam, n_batches, n_batches, r, n, n]
        sizes += [self.ineq_idx.size] * 3
        # the figures per source, in the order relative() and violations() build them
        rel_keys: dict[str, int] = {}
        for src in self.lin_sources:
            if src != "btd":
                rel_keys.setdefault(src, len(rel_keys))
        for name in self.btd_names:
            rel_keys.setdefault(name, len(rel_keys))
        for src in self.cone_sources:
            rel_keys.setdefault(src, len(rel_keys))
        viol_keys: dict[str, int] = {}
        for src in [s for s in self.lin_sources if s != "btd"] + self.cone_sources:
            viol_keys.setdefault(src, len(viol_keys))
        self.rel_keys, self.viol_keys = list(rel_keys), list(viol_keys)
        self.rel_lin, self.rel_btd, self.rel_cone, self.viol_lin, self.viol_cone = (
            np.array(pos, dtype=np.intp)
            for pos in (
                [rel_keys.get(s, -1) if s != "btd" else -1 for s in self.lin_sources],
                [rel_keys[name] for name in self.btd_names],
                [rel_keys[s] for s in self.cone_sources],
                [viol_keys.get(s, -1) if s != "btd" else -1 for s in self.lin_sources],
                [viol_keys[s] for s in self.cone_sources],
            )
        )
        sizes += [len(rel_keys), len(viol_keys)]
        self.work_cuts = np.cumsum([0, *sizes]).astype(np.intp)
        self.work_size = int(self.work_cuts[-1])
        self.reference: tuple[Any, float] = (None, 0.0)  # the last reference, its max |Q|
        soft_rows = _soft_rows(lay) if lay.soft_index.size else None
        self.soft_dense = (
            np.ascontiguousarray(soft_rows, dtype=np.float64)
            if isinstance(soft_rows, np.ndarray)
            else np.zeros((0, 0))
        )
        self.soft_index = lay.soft_index.astype(np.intp)
        self.n_rows_intp = int(self.n_rows)
        # the index arrays packed (their offsets first: the index arrays', then the value
        # arrays' in kernel_floats), as the compiled check takes them
        ints = [np.asarray(getattr(self, name)).astype(np.intp) for name in _INT_PARTS]
        head = len(_INT_PARTS) + 1 + len(_FLOAT_PARTS) + 1
        int_cuts = head + np.cumsum([0, *[a.size for a in ints]])
        float_sizes = [self._spans[-1]] * 2 + [self.lin_idx.size] * 2 + [n_c] * 2
        float_sizes += [self.btd_order.size]
        float_cuts = np.cumsum([0, *float_sizes])
        self.kernel_ints = np.concatenate([int_cuts, float_cuts, *ints]).astype(np.intp)
        cuts = self.work_cuts.tolist()
        self.work_slices = [slice(a, b) for a, b in itertools.pairwise(cuts)]
        # the six maxima lie side by side (parts 11 to 16)
        first = _WORK_INDEX["lin_block_rel"]
        self.max_cuts = cuts[first : first + 7]
        self.max_spans = list(itertools.pairwise(self.max_cuts))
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
        if hasattr(self, "btd_unscale"):  # (set in __init__ before the first call)
            self.kernel_floats = np.concatenate([getattr(self, name) for name in _FLOAT_PARTS])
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
# the plan of the last program checked, found again by identity (blocks are immutable)
_LAST_PLAN: list[tuple[Any, ...] | None] = [None]
# the last plan per structure (layout, block kinds and shapes): new numbers, same patterns
_BY_STRUCTURE: OrderedDict[tuple[Any, ...], _Plan] = OrderedDict()


def _plan(program: ConvexProgram) -> _Plan:
    blocks = program.blocks
    last = _LAST_PLAN[0]  # (P0, the first block's matrices, the other blocks, plan)
    if (  # the last program's matrices again (a compiled re-solve): its plan
        last is not None
        and program.P0 is last[0]
        and len(blocks) == len(last[2]) + 1
        and len(blocks[0].mats) == len(last[1])
        and all(map(operator.is_, blocks[0].mats, last[1]))
        and all(map(operator.is_, blocks[1:], last[2]))
    ):
        return last[3]
    plan = _find_plan(program)
    _LAST_PLAN[0] = (program.P0, blocks[0].mats, tuple(blocks[1:]), plan) if blocks else None
    return plan


def _find_plan(program: ConvexProgram) -> _Plan:
    mats = [program.P0]
    for b in program.blocks:
        mats += b.mats
    key = tuple(map(id, mats))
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
    _PLANS[key] = (tuple(mats), plan)  # the matrices are kept alive: their ids stay valid
    if len(_PLANS) > 16:
        _PLANS.popitem(last=False)
    return plan


def _stacked_duals(plan: _Plan, sol: Solution) -> tuple[NDArray[np.float64], ...] | None:
    """``(ν, μ, w, u)`` of ``sol``, every cone batch's ``w`` and ``u`` stacked (as the
    backend stacked them, :attr:`~btd_qp.backends.Solution.cone_stack`, while its cone
    duals are still those), or ``None`` without duals in the shapes the plan expects."""
    nu, mu, cones = sol.eq_duals, sol.ineq_duals, sol.cone_duals
    if nu is None or mu is None or cones is None:
        return None
    if nu.shape != plan.eq_shape or mu.shape != plan.ineq_shape:
        return None
    if len(cones) != len(plan.cone_shapes):
        return None
    for (w, u), (w_shape, u_shape) in zip(cones, plan.cone_shapes, strict=True):
        if w.shape != w_shape or u.shape != u_shape:
            return None
    nu, mu = np.ascontiguousarray(nu, dtype=np.float64), np.ascontiguousarray(mu, dtype=np.float64)
    if not cones:
        return nu, mu, _EMPTY, _EMPTY
    stack = sol.cone_stack
    if stack is not None and stack[0] is cones and all(map(operator.is_, cones, stack[1])):
        return nu, mu, stack[2], stack[3]
    return (  # float64 arrays, contiguous (as the compiled check takes them)
        nu,
        mu,
        np.concatenate([w for w, _ in cones]).astype(np.float64, copy=False),
        np.concatenate([u for _, u in cones]).astype(np.float64, copy=False),
    )


def _contiguous(a: NDArray[Any]) -> NDArray[np.float64]:
    return np.ascontiguousarray(a, dtype=np.float64)


_NO_DUALS = (_EMPTY, _EMPTY, _EMPTY, _EMPTY)


class _Evaluation:
    """The point ``x`` evaluated once: every constraint row, residuals, scales, ``P x``.

    The arithmetic runs in numpy, or in the compiled kernels of :mod:`btd_qp._check_kernels`
    (``BTD_QP_ACCELERATOR=numba``: one call, :func:`~btd_qp._check_kernels.check`, instead
    of some eighty small ones, with the KKT error of ``sol``'s duals when given; the same
    formulas and order of summation, tested equal to 1e-12 relative).
    """

    def __init__(
        self,
        program: ConvexProgram,
        x: NDArray[np.float64],
        kernels: Any = None,
        sol: Solution | None = None,
    ) -> None:
        plan = _plan(program)
        self.plan = plan
        self.program = program
        self.kernels = kernels
        self.px = plan.p_times(x)
        self._maxima: tuple[NDArray[np.float64], ...] | None = None
        self._work: NDArray[np.float64] | None = None  # the compiled check's buffer
        self.soft_miss = -1.0  # the largest soft-target miss (≥ 0 where the kernel found it)
        self._kkt_of: tuple[Solution, float] | None = None  # the KKT error found with the rows
        problem = program.problem
        blocks = program.blocks
        has_cones = bool(plan.cone_t_idx.size)
        # the right-hand sides: the BTD block's (new every call), then the plugins' stacked
        # (kept while the plugins' blocks are the same objects: blocks are immutable)
        head = blocks[0].vecs[0] if plan.lin_head else _EMPTY
        rest = blocks[1:]
        cache = plan.vec_cache
        if (
            cache is not None
            and len(rest) == len(cache[0])
            and all(map(operator.is_, rest, cache[0]))
        ):
            tail, g, e = cache[1:]
        else:
            lin_rest = [blocks[i].vecs[0] for i in plan.lin_blocks[plan.lin_head :]]
            tail = np.concatenate(lin_rest) if lin_rest else _EMPTY
            if has_cones:
                g = np.concatenate([blocks[i].vecs[0] for i in plan.cone_blocks])
                e = np.concatenate([blocks[i].vecs[1] for i in plan.cone_blocks])
            else:
                g = e = _EMPTY
            plan.vec_cache = (tuple(rest), tail, g, e)
        if kernels is not None:
            # the KKT error at once, where the check will need it (inequalities)
            duals = None if sol is None or not plan.has_inequalities else _stacked_duals(plan, sol)
            self._work = np.empty(plan.work_size)
            cp = problem.trajectory.control_points
            ref = plan.reference  # (control points, max |Q|) of the last reference
            if ref[0] is not cp or not frozen(cp):  # (a view of a writable array can change)
                ref = plan.reference = (cp, float(np.abs(cp).max(initial=0.0)))
            nu, mu, w_all, u_all = _NO_DUALS if duals is None else duals
            self.coords, self.xmax, kkt, self.soft_miss = kernels.check(
                np.ascontiguousarray(x, dtype=np.float64),
                self.px,
                np.ascontiguousarray(program.q, dtype=np.float64),
                ref[1],
                np.ascontiguousarray(problem.targets, dtype=np.float64).ravel(),
                plan.soft_dense,
                problem.vectors,
                head,
                tail,
                g,
                e,
                nu,
                mu,
                w_all,
                u_all,
                duals is not None,
                plan.p_norm,
                plan.n_rows_intp,
                self._work,
                plan.kernel_ints,
                plan.kernel_floats,
            )
            if sol is not None and duals is not None:
                self._kkt_of = (sol, kkt)
            return
        self.coords = max(
            float(np.abs(problem.trajectory.control_points).max(initial=0.0)),
            float(np.abs(problem.targets).max(initial=0.0)),
        )
        rhs = np.concatenate([head, tail])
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

    def __getattr__(self, name: str) -> NDArray[np.float64]:
        """An array of the compiled check (``lin_res``, ``cone_X``, …): a view of its
        buffer, made when first read."""
        work = self.__dict__.get("_work")
        part = _WORK_INDEX.get(name)
        if work is None or part is None:
            raise AttributeError(name)
        view = work[self.plan.work_slices[part]]
        setattr(self, name, view)
        return view

    def _rel(self, res: NDArray, scale: NDArray, floor: NDArray) -> NDArray[np.float64]:
        """``|res| / scale``, zero where ``|res|`` is below ``floor`` times the coordinates
        (the resolution; ``floor = _RESOLUTION ‖row‖₁``)."""
        viol = np.abs(res)
        keep = viol > floor * self.coords
        return np.where(keep, viol, 0.0) / np.where(keep, scale, 1.0)

    def maxima(self) -> tuple[list[float], ...]:
        """The largest values per group: ``(relative violation per linear block, |residual|
        per linear block, relative violation per BTD family, unscaled |residual| per BTD
        family, relative violation per cone batch, residual per cone batch)`` (empty where
        there is no such row)."""
        if self._maxima is not None:
            return self._maxima
        plan = self.plan
        if self._work is not None:  # the compiled check wrote them side by side
            cuts = plan.max_cuts
            values = self._work[cuts[0] : cuts[-1]].tolist()
            self._maxima = tuple(values[a - cuts[0] : b - cuts[0]] for a, b in plan.max_spans)
            return self._maxima
        lin = bool(plan.lin_idx.size)
        btd = bool(plan.btd_order.size)
        cone = bool(plan.cone_t_idx.size)
        rel, res = self.lin_rel, self.lin_res
        maxima = (
            np.maximum.reduceat(rel, plan.lin_starts) if lin else _EMPTY,
            np.maximum.reduceat(np.abs(res), plan.lin_starts) if lin else _EMPTY,
            np.maximum.reduceat(rel[plan.btd_order], plan.btd_starts) if btd else _EMPTY,
            np.maximum.reduceat(np.abs(res[plan.btd_order]) * plan.btd_unscale, plan.btd_starts)
            if btd
            else _EMPTY,
            np.maximum.reduceat(self.cone_rel, plan.cone_batch_starts) if cone else _EMPTY,
            np.maximum.reduceat(self.cone_res, plan.cone_batch_starts) if cone else _EMPTY,
        )
        self._maxima = tuple(m.tolist() for m in maxima)
        return self._maxima

    def relative(self) -> tuple[float, str, dict[str, float]]:
        plan = self.plan
        if self._work is not None:  # the compiled check merged them per source
            sl = plan.work_slices[_WORK_INDEX["rel_values"]]
            out = dict(zip(plan.rel_keys, self._work[sl].tolist(), strict=True))
            if not out:
                return 0.0, "", out
            worst = max(out, key=out.__getitem__)
            return out[worst], worst, out
        out = {}
        lin_rel, _, btd_rel, _, cone_rel, _ = self.maxima()
        for source, value in zip(plan.lin_sources, lin_rel, strict=True):
            if source != "btd":
                out[source] = max(out.get(source, 0.0), value)
        out.update(zip(plan.btd_names, btd_rel, strict=True))
        for source, value in zip(plan.cone_sources, cone_rel, strict=True):
            out[source] = max(out.get(source, 0.0), value)
        if not out:
            return 0.0, "", out
        worst = max(out, key=out.__getitem__)
        return out[worst], worst, out

    def btd_residuals(self) -> dict[str, float]:
        """Largest residual of each BTD constraint family in its own units (m, m/s), as
        :meth:`~btd_qp.problem.DeformationLayout.residuals_by_family` gives them."""
        plan = self.plan
        if not plan.btd_order.size:
            lay = self.program.problem.layout
            return lay.residuals_by_family(np.zeros((lay.n_rows, self.program.problem.dim)))
        out = dict.fromkeys(plan.all_families, 0.0)  # empty families too, as the layout's
        if self._work is not None and self._maxima is None:  # straight from the buffer
            worst = self._work[plan.work_slices[_WORK_INDEX["btd_res"]]].tolist()
        else:
            worst = self.maxima()[3]
        out.update(zip(plan.btd_families, worst, strict=True))
        return out

    def violations(self) -> dict[str, float]:
        """Largest absolute violation per plugin (scaled units)."""
        plan = self.plan
        if self._work is not None:  # the compiled check merged them per source
            sl = plan.work_slices[_WORK_INDEX["viol_values"]]
            return dict(zip(plan.viol_keys, self._work[sl].tolist(), strict=True))
        out: dict[str, float] = {}
        _, lin_res, _, _, _, cone_res = self.maxima()
        for source, value in zip(plan.lin_sources, lin_res, strict=True):
            if source != "btd":
                out[source] = max(out.get(source, 0.0), value)
        for source, value in zip(plan.cone_sources, cone_res, strict=True):
            out[source] = max(out.get(source, 0.0), value)
        return out

    def kkt_error(self, sol: Solution) -> float | None:
        """Relative KKT error: stationarity, dual feasibility, complementarity (``None``
        without duals in the expected shapes)."""
        if self._kkt_of is not None and self._kkt_of[0] is sol:
            return float(self._kkt_of[1])
        plan = self.plan
        program = self.program
        duals = _stacked_duals(plan, sol)
        if duals is None:
            return None
        nu, mu, w_all, u_all = duals
        has_cones = bool(plan.cones)
        if self.kernels is not None:
            m = plan.ineq_mask
            return float(
                self.kernels.kkt_error(
                    self.px,
                    _contiguous(program.q),
                    plan.r_coo,
                    plan.eq_idx,
                    plan.ineq_idx,
                    _contiguous(nu),
                    _contiguous(mu),
                    plan.lin_norms[m],
                    self.lin_signed[m],
                    self.lin_scale[m],
                    plan.cones_coo,
                    _contiguous(w_all),
                    _contiguous(u_all),
                    self.cone_X,
                    self.cone_t,
                    self.cone_xnorm,
                    self.cone_scale,
                    plan.p_norm,
                    self.coords,
                    self.xmax,
                    np.empty(plan.n_rows),  # scratch: y, Rᵀy, |R|ᵀ|y|
                    np.empty(self.px.size),
                    np.empty(self.px.size),
                )
            )
        y = np.zeros(plan.n_rows)
        y[plan.eq_idx] = nu
        y[plan.ineq_idx] = mu
        if has_cones:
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
        if has_cones and plan.cone_t_idx.size:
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
_CLOSED_FORM_WORDING = (
    "it differs from the closed form by {} (relative; tolerance {}). This problem has "
    "no inequalities: method='kkt' solves it exactly."
)
_KKT_WORDING = "relative KKT residual {} (stationarity, complementarity; tolerance {}). " + _TIGHTEN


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
    kernels: Any = _FROM_ENV,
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
    kernels : module or None, optional
        The compiled check (:func:`_kernels`, resolved once by a caller that checks many
        answers) or ``None`` for the numpy path; by default as ``BTD_QP_ACCELERATOR`` says.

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
    if kernels is _FROM_ENV:
        kernels = _kernels()
    evaluation = _Evaluation(program, x, kernels, sol)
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
    has_inequalities = evaluation.plan.has_inequalities
    if not has_inequalities and closed_form is not None:
        exact = closed_form()
        size = max(float(np.abs(exact).max(initial=0.0)), _RESOLUTION)
        error = float(np.abs(x - exact).max(initial=0.0)) / size
        optimality = (error, "relative_error", _CLOSED_FORM_WORDING)
    elif has_inequalities:
        error_kkt = evaluation.kkt_error(sol)
        if error_kkt is not None:
            optimality = (error_kkt, "kkt_residual", _KKT_WORDING)
    if optimality is not None:
        error, key, wording = optimality
        info["optimality"] = error
        if not error <= opt_tol:  # NaN too
            finding = "is not optimal: " + wording.format(_fmt(error), _fmt(opt_tol))
            raise _rejected(method, sol, finding, "not optimal", {key: error})
    return _result(program, sol, x, method, info, evaluation)


def _deformed(reference: PiecewiseBezier, eps: NDArray[np.float64]) -> PiecewiseBezier:
    """``S_ε = α + ε`` on ``α``'s breakpoints, without re-validating them: the reference was
    validated when it was built and ``ε`` is finite (:attr:`Solution.success`)."""
    return PiecewiseBezier._trusted(
        reference.control_points + eps, reference.breakpoints, reference.durations
    )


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
    cp = problem.trajectory.control_points
    d = cp.shape[-1]
    eps = x.reshape(cp.shape)
    c = lay.cost_scale
    lam = None
    nu = sol.eq_duals
    if evaluation is None:  # the closed form's check may have measured its rows already
        n_btd = program.n_btd_rows
        if nu is not None and nu.size >= n_btd:
            lam = lay.row_scale[:, None] * nu[:n_btd].reshape(lay.n_rows, d)
            lam /= c  # in place: no second (rows, d) temporary
        rows = info.pop("residual_rows", None)
        residuals = problem.residuals(eps) if rows is None else lay.residuals_by_family(rows)
    else:
        plan = evaluation.plan
        if nu is not None and nu.size >= plan.n_btd:
            lam = plan.lam_scale * nu[: plan.n_btd].reshape(plan.lam_scale.shape[0], d)
        residuals = evaluation.btd_residuals()
    if evaluation is not None and evaluation.soft_miss >= 0.0:  # the compiled check's
        residuals["soft_target"] = evaluation.soft_miss
    elif lay.soft_index.size:
        miss = _soft_rows(lay) @ eps.reshape(-1, d)
        miss -= (
            problem.vectors
            if evaluation is not None and plan.soft_all
            else (problem.vectors[lay.soft_index])
        )
        residuals["soft_target"] = math.sqrt(float(np.einsum("jc,jc->j", miss, miss).max()))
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
        if plan.cost_blocks:
            for b in program.blocks:
                if b.kind == "cost":
                    res = b.mats[0] @ x - b.vecs[0]
                    extra += float(res @ res)
        objective = cost + extra / c
        violations = evaluation.violations()
    # DeformationResult(...) without its generated __init__ (the same fields, all given)
    result = object.__new__(DeformationResult)
    result.__dict__.update(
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
    return result
