"""The real-time path: compile a BTD problem with its plugins once, re-solve it many times.

For a fixed layout (degree, breakpoints, target times, options; docs/design.md, fact 4) and a
fixed set of plugins, the convex program of :func:`btd_qp.qp.build_program` always has the
same *structure*; only numbers change with the reference trajectory and the targets:

* the BTD right-hand sides ``b = B_T T + B_Q Q`` and the linear cost ``q = C_T T + C_Q Q``
  (fixed sparse maps of the targets ``T`` and reference control points ``Q``, precomputed);
* the plugins' matrices and vectors, which :class:`CompiledDeformation` re-evaluates through
  the plugin's own ``terms(ctx)`` the first time and its
  :meth:`~btd_qp.plugin.Constraint.update_terms` after that (the optional fast path that
  keeps the matrices fixed by the layout; the default calls ``terms``) whenever the
  reference changes (and every call for plugins that read the targets), with a context that
  caches the layout's maps. A matrix object a plugin hands back again is not validated again.

A :class:`CompiledDeformation` is "set up once, keep the handle": the backend's handle
(:mod:`btd_qp.backends`) is built at the first solve with ``reusable=True`` and then only
updated — a cvxpy problem in DPP form for ``"cvxpy:<SOLVER>"``, Clarabel's or OSQP's own
data update for ``"direct:clarabel"`` / ``"direct:osqp"`` (the fastest), a refactorisation
for ``"kkt"``, a new ``qpsolvers.Problem`` for ``"qpsolvers:<solver>"``. Every method string
of :func:`btd_qp.available_methods` is accepted, and every answer is checked by
:func:`btd_qp.answer.accept`, as in :func:`btd_qp.deform` (in ``BTD_QP_ACCELERATOR=numba``
mode, read when the :class:`CompiledDeformation` is built, the check and the BTD data of
each call run as compiled kernels: :mod:`btd_qp._check_kernels`).

A plugin whose term *shapes* change between calls raises
:class:`~btd_qp.exceptions.ConfigurationError`; a sparsity pattern that grows (a
coefficient that was an exact zero becomes non-zero) triggers a transparent recompilation,
counted in :attr:`CompiledDeformation.compilations`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ._validation import as_float_array, frozen, read_only
from .answer import DeformationResult, _kernels, accept, check_tolerances
from .backends import check_supports, parse_method
from .backends._patterns import PatternGrew, block_patterns, same_entries
from .backends.kkt_ import KKTHandle
from .exceptions import ConfigurationError, InvalidInputError
from .options import LayoutOptions
from .plugin import AffineMap, Constraint, FormulationContext
from .problem import DeformationLayout, DeformationProblem
from .qp import (
    Block,
    ConvexProgram,
    _block,
    check_constraints,
    plugin_blocks,
    scaled_btd_rows,
)
from .solve import (
    DEFAULT_TIME_LIMIT,
    _check_time_limit,
    find_conflicting,
    handle_options,
    layout_with_plugins,
    setup_handle,
)
from .trajectory import PiecewiseBezier

__all__ = ["CompiledDeformation"]

#: Layouts of at most this many control points keep the maps of the BTD data dense.
_DENSE_MAPS = 400


# ---------------------------------------------------------------------- plugin terms
def _reuse(new: Block, old: Block) -> Block:
    """``new`` with each matrix replaced by ``old``'s where their entries are equal (and
    provably so: not where the two share a writable array, which a plugin rewriting its
    buffers in place changes under both; the backends then see the new matrix)."""
    mats = tuple(
        o if same_entries(m, o) and _unshared(m, o) else m
        for m, o in zip(new.mats, old.mats, strict=True)
    )
    if all(m is n for m, n in zip(mats, new.mats, strict=True)):
        return new
    return dataclasses.replace(new, mats=mats)


def _unshared(new: Any, old: Any) -> bool:
    """Whether no array of ``new`` (a CSR matrix) could be a writable array of ``old``."""
    for name in ("data", "indices", "indptr"):
        a, b = getattr(new, name, None), getattr(old, name, None)
        if a is None or b is None:
            return False
        if not frozen(a) and np.may_share_memory(a, b):
            return False
    return True


def _same_matrices(new: list[Block], old: list[Block]) -> bool:
    """Whether ``new`` has the kinds, cone dimensions and matrix objects of ``old``."""
    if len(new) != len(old):
        return False
    for b, o in zip(new, old, strict=True):  # loops, not generators: a few per cycle
        if b.kind != o.kind or b.dim != o.dim or len(b.mats) != len(o.mats):
            return False
        for m, n in zip(b.mats, o.mats, strict=True):
            if m is not n:
                return False
    return True


def _small_dense(mat: sp.spmatrix) -> Any:
    """``mat`` as a dense array when small (a BLAS product, no sparse dispatch), else itself."""
    return mat.toarray() if mat.shape[0] * mat.shape[1] <= 250_000 else mat


def _btd_block(A0: sp.csr_matrix, b: NDArray[np.float64]) -> Block:
    """``Block("eq", "btd", (A0,), (b,), name="btd")`` without the frozen dataclass's
    ``__init__`` (:func:`btd_qp.qp._block`; tests/test_compiled_resolve.py)."""
    return _block("eq", "btd", (A0,), (b,), 0, "btd")


class _CachedContext(FormulationContext):
    """A :class:`FormulationContext` that reuses the layout's matrices between calls.

    The matrices of the maps depend only on the layout; their offsets (the reference's
    values) are recomputed. The cached matrices are shared: plugins must not modify them in
    place (none of the built-ins does).
    """

    def __init__(self, problem: DeformationProblem, cache: dict[Any, Any]) -> None:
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
        # the map is linear in the control points: the reference's own hodograph control
        # points are the same matrix applied to them (no trajectory built per call)
        key = ("hodograph", order)
        hit = self._cache.get(key)
        if hit is None:
            full = super().hodograph(order)
            hit = (full.matrix, full.shape, _small_dense(full.matrix))
            self._cache[key] = hit
        mat, shape, dense = hit
        return AffineMap(mat, dense @ self.reference.control_points.ravel(), shape)

    def points(self, times: ArrayLike) -> AffineMap:
        ts = np.atleast_1d(np.asarray(times, dtype=np.float64))
        mat = self._matrix(
            ("points", ts.tobytes()), lambda: super(_CachedContext, self).points(ts).matrix
        )
        return AffineMap(mat, mat @ self.reference.control_points.ravel(), (ts.shape[0], self.dim))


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
        Any method string of :func:`btd_qp.available_methods` (default
        ``"cvxpy:CLARABEL"``; a bare cvxpy name such as ``"CLARABEL"`` means the same).
        ``"direct:clarabel"`` and ``"direct:osqp"`` are the fastest re-solves.
    settings : {"high", "default"}, keyword-only
        Solver tolerance preset, as in :func:`btd_qp.deform`.
    solver_options : dict, optional, keyword-only
        Passed to the solver, overriding the preset.
    feasibility_tol, optimality_tol : float, optional, keyword-only
        As in :func:`btd_qp.deform`.
    time_limit : float or None, keyword-only
        Seconds each solve may take, as in :func:`btd_qp.deform`.
    options : LayoutOptions, optional, keyword-only
        The layout options as one validated object (only with a reference trajectory).
    **layout_options
        The same as keywords: ``continuity``, ``fix_end_velocity``, ``pin_start``,
        ``target_weights``, ``soft_weight``, … (:class:`~btd_qp.options.LayoutOptions`; a
        misspelt one is a :class:`~btd_qp.exceptions.ConfigurationError`).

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
    >>> str(res.status), comp.compilations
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
        solver: str = "cvxpy:CLARABEL",
        *,
        settings: str = "high",
        solver_options: dict[str, Any] | None = None,
        feasibility_tol: float | None = None,
        optimality_tol: float | None = None,
        time_limit: float | None = DEFAULT_TIME_LIMIT,
        options: LayoutOptions | None = None,
        **layout_options: Any,
    ) -> None:
        self.constraints: tuple[Constraint, ...] = tuple(check_constraints(constraints))
        # how to build the same compiled problem on a subset of the plugins (solve_relaxed)
        self._recipe = (
            layout_or_reference,
            target_times,
            solver,
            {
                "settings": settings,
                "solver_options": solver_options,
                "feasibility_tol": feasibility_tol,
                "optimality_tol": optimality_tol,
                "time_limit": time_limit,
                "options": options,
                **layout_options,
            },
        )
        self._subsets: dict[tuple[int, ...], CompiledDeformation] = {}
        self._relaxed_keep: tuple[int, ...] | None = None
        self.spec = parse_method(solver)
        # refuse by the plugins' declared kind now, not at the first solve
        check_supports(
            self.spec, sorted({c.name for c in self.constraints if c.kind == "conic"}), []
        )
        self.method = f"compiled:{self.spec.name}"
        self._time_limit = _check_time_limit(time_limit)
        self._options = handle_options(self.spec, settings, solver_options, self._time_limit)
        # the check's tolerances, resolved once (a given one overrides its solver class's)
        self._tols = check_tolerances(self.spec.solver_class, feasibility_tol, optimality_tol)
        self.layout = self._make_layout(layout_or_reference, target_times, layout_options, options)
        self._prepare_btd_maps()
        self.compilations = 0
        self._dim: int | None = None
        self._handle: Any = None
        self._exact: KKTHandle | None = None
        self._ctx_cache: dict[Any, Any] = {}
        self._ref_cp: NDArray[np.float64] | None = None
        self._ref_parts: tuple[NDArray[np.float64], ...] | None = None
        self._plugin_blocks: list[list[Block]] = []
        self._signatures: list[list[tuple]] = []
        self._raw_terms: list[Any] = []  # what each plugin returned last (update_terms)
        self._known: list[dict[object, Any]] = []
        # the plugins to re-evaluate when only the targets change
        self._by_targets = any(c.uses_targets for c in self.constraints)
        self._checked_breakpoints: Any = None  # the last breakpoints found equal the layout's
        # the layout's breakpoints as compiled (a copy where they could change in place: a
        # read-only view of a writable array, PiecewiseBezier(..., copy=False))
        bp0 = self.layout.breakpoints
        self._breakpoints = bp0 if frozen(bp0) else read_only(bp0.copy())
        self._checked_trajectory: Any = None  # the last reference checked (_check_reference)
        self._no_start_change: NDArray[np.float64] | None = None  # (0 or r+1, d) zeros, shared
        self._cost_terms = False  # whether a plugin adds cost terms (P ≠ P0)
        # the answer check's compiled kernels (BTD_QP_ACCELERATOR, read once here)
        self._kernels = _kernels()
        if isinstance(layout_or_reference, PiecewiseBezier):
            ref = layout_or_reference
            targets = ref(self.layout.target_times) if self.layout.m else np.zeros((0, ref.dim))
            self._program(ref, targets, compile_now=True)
            self._fresh = False  # the first solve brings its own numbers

    # ------------------------------------------------------------------ construction
    def _make_layout(
        self,
        source: Any,
        target_times: ArrayLike | None,
        options: dict[str, Any],
        layout_options: LayoutOptions | None,
    ) -> DeformationLayout:
        cons = list(self.constraints)
        if isinstance(source, DeformationLayout):
            if options or layout_options is not None:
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
        return layout_with_plugins(source, target_times, cons, dict(options), layout_options)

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
        # small layouts: dense maps, b and q from one BLAS product [B_T; C_T] T
        self._stacked = N <= _DENSE_MAPS
        if self._stacked:
            for name in ("_BT", "_BQ", "_CT", "_CQ", "_J", "_J_soft"):
                setattr(self, name, getattr(self, name).toarray())
            self._BCT = np.vstack([self._BT, self._CT])
        self._w_soft = lay.target_weights[lay.soft_index]
        self._soft_all = bool(np.array_equal(lay.soft_index, np.arange(m)))
        self._names = [c.name for c in self.constraints]
        self._A0: sp.csr_matrix | None = None
        self._P0: sp.csc_matrix | None = None

    def _btd_data(
        self, T: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """``b`` (rows·d,), ``q`` (N·d,) and the constant ``r`` of the scaled program, from
        the targets and the reference's parts ``B_Q Q``, ``C_Q Q``, ``J_s Q``."""
        bq, cq, jq, _, bcq = self._ref_parts
        if self._stacked:  # b and q as views of one product
            bc = self._BCT @ T
            bc += bcq
            rows = bq.shape[0]
            b, q = bc[:rows].ravel(), bc[rows:].ravel()
        else:
            b = (self._BT @ T + bq).ravel()
            q = (self._CT @ T + cq).ravel()
        lay = self.layout
        r = 0.0
        if lay.soft_index.size:
            v = (T if self._soft_all else T[lay.soft_index]) - jq
            r = lay.cost_scale * float(self._w_soft @ np.einsum("jc,jc->j", v, v))
        return b, q, r

    def _evaluate_plugins(self, problem: DeformationProblem, reference_changed: bool) -> None:
        """(Re-)evaluate the plugins' terms where they can have changed."""
        ctx = None
        c = self.layout.cost_scale
        first = not self._plugin_blocks
        for i, plugin in enumerate(self.constraints):
            if not first and not reference_changed and not plugin.uses_targets:
                continue
            if ctx is None:
                ctx = _CachedContext(problem, self._ctx_cache)
            if first:
                terms = plugin.terms(ctx)
                self._raw_terms.append(terms)
                self._known.append({})
            else:  # the plugin's optional fast path (its default calls terms)
                terms = plugin.update_terms(ctx, self._raw_terms[i])
                self._raw_terms[i] = terms
            blocks = plugin_blocks(plugin, terms, problem.n_vars, c, self._known[i])
            if not first and _same_matrices(blocks, self._plugin_blocks[i]):
                # every matrix the one of last time (so are the shapes: plugin_blocks
                # matched each vector to its matrix): nothing to compare
                self._plugin_blocks[i] = blocks
                continue
            signature = [b.signature() for b in blocks]
            if first:
                self._plugin_blocks.append(blocks)
                self._signatures.append(signature)
                continue
            if signature != self._signatures[i]:
                raise ConfigurationError(
                    f"plugin {plugin.name} returned terms of different shapes than when "
                    f"this CompiledDeformation was compiled ({self._signatures[i]} then "
                    f"{signature}); the compiled path needs term shapes that depend only on "
                    "the layout. Build a new CompiledDeformation, or use btd_qp.deform."
                )
            # a matrix with the same entries as before stays the same object: the backends
            # and the answer check's plan then see at once that it did not change
            old = self._plugin_blocks[i]
            self._plugin_blocks[i] = [_reuse(b, o) for b, o in zip(blocks, old, strict=True)]
        self._cost_terms = any(b.kind == "cost" for pb in self._plugin_blocks for b in pb)

    def _program(
        self, trajectory: PiecewiseBezier, targets: ArrayLike, compile_now: bool = False
    ) -> ConvexProgram:
        """The program of this call (new numbers on the compiled structure)."""
        lay = self.layout
        if trajectory is self._checked_trajectory and trajectory.control_points is self._ref_cp:
            # the reference of the last call again (frozen arrays): checked then, unchanged
            cp = self._ref_cp
            changed = False
        else:
            self._check_reference(trajectory, targets)
            cp = trajectory.control_points
            changed = self._ref_cp is None or (
                cp is not self._ref_cp and not np.array_equal(cp, self._ref_cp)
            )
        if changed or self._ref_parts is None:
            # until this call's plugins are evaluated, no reference is current: a call
            # refused on the way (a plugin's error) leaves the next one to start afresh
            self._ref_cp = None
            # the reference's share of the data, kept while the reference stays the same
            Q = cp.reshape(-1, trajectory.dim)
            bq, cq = self._BQ @ Q, self._CQ @ Q
            stacked = np.vstack([bq, cq]) if self._stacked else None
            jq, JQ = self._J_soft @ Q, self._J @ Q
            self._ref_parts = (bq, cq, jq, JQ, stacked)
            if self._stacked:  # the compiled BTD data's arguments, and where b, q, T − J Q lie
                n_b = bq.size
                self._fused_args = (
                    self._BCT,
                    stacked,
                    bq.shape[0],
                    JQ,
                    (lay.soft_index, jq, self._w_soft),
                    lay.cost_scale,
                )
                self._fused_cuts = (n_b, stacked.size, stacked.size + JQ.size, JQ.shape)
        fused = None
        if (  # numba mode: the BTD data and the targets' check in one compiled call
            self._kernels is not None
            and self._stacked
            and type(targets) is np.ndarray
            and targets.dtype == np.float64
            and targets.shape == self._fused_cuts[3]
            and targets.flags.c_contiguous
        ):
            n_b, n_bq, size, shape = self._fused_cuts
            out = np.empty(size)
            finite, r = self._kernels.btd_data(targets, *self._fused_args, out)
            if finite:  # else the validation's message
                fused = (out[:n_b], out[n_b:n_bq], r, out[n_bq:].reshape(shape))
        problem = self._problem(trajectory, targets, None if fused is None else fused[3])
        if changed or self._by_targets or not self._plugin_blocks:
            self._evaluate_plugins(problem, changed)
        if cp is not self._ref_cp:  # kept frozen: a copy where cp could change in place
            self._ref_cp = cp if frozen(cp) else read_only(cp.copy())
        b, q, r = self._btd_data(problem.targets) if fused is None else fused[:3]
        if self._A0 is None:  # d is fixed by the first call (checked above)
            self._A0 = scaled_btd_rows(lay, self._dim)
            self._P0 = sp.csc_matrix(
                (2.0 * lay.cost_scale)
                * sp.kron(lay.cost_matrix, sp.identity(self._dim), format="csc")
            )
        blocks = [_btd_block(self._A0, b)]
        for plugin in self._plugin_blocks:
            blocks += plugin
        # ConvexProgram(problem, P0, q, r, blocks, names) without its __init__ (the same
        # fields; tests/test_compiled_resolve.py); without plugin cost terms P = P0, q = q0
        # and r = r0 are set at once (nothing writes into q: it can be q0 itself)
        program = object.__new__(ConvexProgram)
        program.__dict__.update(
            problem=problem,
            plugin_names=list(self._names),
            plain=len(blocks) == 1,
            P0=self._P0,
            q0=q,
            r0=float(r),
            blocks=blocks,
        )
        if not self._cost_terms:
            program.__dict__.update(P=self._P0, q=q, r=float(r))
        if compile_now or self._handle is None:
            self._compile(program)
        return program

    def _check_reference(self, trajectory: PiecewiseBezier, targets: ArrayLike) -> None:
        """``trajectory``'s type, dimension, degree and breakpoints against the compiled
        layout (the dimension fixed by the first call)."""
        lay = self.layout
        if not isinstance(trajectory, PiecewiseBezier):
            raise InvalidInputError(
                f"trajectory must be a PiecewiseBezier, got {type(trajectory).__name__}"
            )
        if self._dim is None:
            self._dim = trajectory.dim
        elif trajectory.dim != self._dim:
            raise InvalidInputError(
                f"this CompiledDeformation was compiled for d = {self._dim}, got a "
                f"{trajectory.dim}-D trajectory"
            )
        bp = trajectory.breakpoints  # found again by identity only where frozen
        bp0 = self._breakpoints
        if trajectory.degree != lay.degree or (
            bp is not bp0 and bp is not self._checked_breakpoints and not np.array_equal(bp, bp0)
        ):  # the constructor's message
            DeformationProblem(trajectory, lay.target_times, targets, layout=lay)
            raise InvalidInputError(  # the layout's own breakpoints changed in place since
                "the trajectory's breakpoints do not match those this CompiledDeformation "
                f"was compiled for ({bp0.tolist()}, got {bp.tolist()}); a breakpoints array "
                "changed in place also changes the layout built on it: build a new "
                "CompiledDeformation"
            )
        self._checked_breakpoints = bp if frozen(bp) else None
        # found again by identity (_program) only while its breakpoints cannot change
        self._checked_trajectory = trajectory if self._checked_breakpoints is not None else None

    def _problem(
        self,
        trajectory: PiecewiseBezier,
        targets: ArrayLike,
        vectors: NDArray[np.float64] | None = None,
    ) -> DeformationProblem:
        """``DeformationProblem(trajectory, times, targets, layout=self.layout)``, built from
        the layout's precomputed maps: the vectors ``T − J Q`` by the same matrix ``J`` the
        program's data use (no curve evaluation); the same checks of the targets. Given
        ``vectors``, the targets were checked with them (finite, float64, shape (m, d))."""
        lay = self.layout  # dimension, degree and breakpoints checked by _program
        d = self._dim
        tg = targets
        if vectors is None and not (  # the usual case checked at once; else in full
            type(tg) is np.ndarray
            and tg.dtype == np.float64
            and tg.shape == (lay.m, d)
            and np.isfinite(tg).all()
        ):
            tg = as_float_array(targets, "targets", ndim=2)
            if tg.shape != (lay.m, d):
                raise InvalidInputError(
                    f"targets must have shape (m, d) = ({lay.m}, {d}), got {tg.shape}"
                )
        start = self._no_start_change
        if start is None:  # d is fixed by the first call
            start = lay.start_change(trajectory, None)  # zeros: hold the reference's start
            start.setflags(write=False)
            self._no_start_change = start
        problem = object.__new__(DeformationProblem)
        problem.__dict__.update(
            layout=lay,
            trajectory=trajectory,
            target_times=lay.target_times,
            targets=tg,
            vectors=vectors if vectors is not None else tg - self._ref_parts[3] if lay.m else tg,
            start_change=start,
        )
        return problem

    def _compile(self, program: ConvexProgram, patterns: Any = None) -> None:
        self._handle = setup_handle(
            program, self.spec, self._options, reusable=True, patterns=patterns
        )
        # the real-time path: no worker thread around solvers that stop at their own limit
        if getattr(self._handle, "native_limit", False):
            self._handle.interruptible = False
        self._fresh = True
        self.compilations += 1

    # ------------------------------------------------------------------ solving
    @property
    def is_compiled(self) -> bool:
        """Whether the solver problem has been built (at construction or first solve)."""
        return self._handle is not None

    @property
    def is_dpp(self) -> bool | None:
        """``problem.is_dpp()`` of a cvxpy handle (``None`` for the other backends)."""
        if self.spec.family != "cvxpy" or self._handle is None:
            return None
        return bool(self._handle.problem.is_dpp())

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
            Start from the previous solution where the solver can (OSQP, SCS, …; interior
            point methods such as Clarabel always start afresh).
        diagnose : bool, keyword-only
            On infeasibility, name the conflicting plugins (a few extra solves).

        Returns
        -------
        DeformationResult
            As from :func:`btd_qp.deform`; ``setup_time`` is the time spent updating the
            data, ``solve_time`` the solver's.

        Raises
        ------
        InvalidInputError, ConfigurationError, InfeasibleError, SolverTimeoutError,
        SolverFailedError
        """
        t0 = time.perf_counter()
        program = self._program(trajectory, targets)
        if not self._fresh:
            try:
                self._handle.update(program)
            except PatternGrew:  # a coefficient left its pattern: rebuild on the union
                self._compile(program, block_patterns(program.blocks, self._handle.patterns))
        self._fresh = False
        t1 = time.perf_counter()
        sol = self._handle.solve(warm=warm_start, time_limit=self._time_limit)
        sol.setup_time = t1 - t0

        def diagnosis() -> list[str]:
            return find_conflicting(
                program.problem, list(self.constraints), self.spec.name, time_limit=self._time_limit
            )

        result = accept(
            program,
            sol,
            self.method,
            self._tols,
            closed_form=None if self.spec.family == "kkt" else self._closed_form(program),
            diagnose=diagnosis if diagnose and self.constraints else None,
            kernels=self._kernels,
        )
        result.info["compilations"] = self.compilations
        return result

    def solve_relaxed(
        self, trajectory: PiecewiseBezier, targets: ArrayLike, *, reuse: bool = False
    ) -> tuple[DeformationResult, list[str]] | None:
        """Solve with as many of the plugins as can hold; for when :meth:`solve` cannot.

        Plugins whose terms cannot be formed for this reference (a
        :class:`~btd_qp.exceptions.ConfigurationError`, e.g. ``CurvatureBound`` on a
        reference that stops) are left out; if the rest is infeasible, an irreducible
        conflicting set is found (:func:`btd_qp.solve.find_conflicting`) and its member
        listed last in ``constraints`` is left out, until the rest holds. The subset of the
        previous relaxed call is tried first (no diagnosis while it keeps working). Each
        subset is compiled once (kept). The answer is checked like every other; what was left
        out is returned, never hidden.

        Parameters
        ----------
        trajectory, targets
            As in :meth:`solve`.
        reuse : bool, keyword-only
            Solve on the subset of the previous relaxed call directly, without looking for
            more plugins that could hold (a real-time loop's cheap path); the full search
            only if that fails.

        Returns
        -------
        (DeformationResult, list of str) or None
            The result on the kept plugins and the names of those left out; ``None`` when
            no plugin can be kept or the solver fails (not infeasible).
        """
        from .exceptions import InfeasibleError, SolverFailedError

        if reuse and self._relaxed_keep is not None:
            try:
                return self._relaxed_result(self._relaxed_keep, trajectory, targets)
            except (InfeasibleError, SolverFailedError, ConfigurationError):
                pass

        lay = self.layout
        problem = DeformationProblem(trajectory, lay.target_times, targets, layout=lay)
        ctx = FormulationContext(problem)
        keep = []
        for i, plugin in enumerate(self.constraints):
            try:
                plugin.terms(ctx)
            except ConfigurationError:
                continue
            keep.append(i)
        for subset in self._relaxation_order(problem, tuple(keep)):
            try:
                return self._relaxed_result(subset, trajectory, targets)
            except InfeasibleError:
                continue
            except (SolverFailedError, ConfigurationError):
                return None
        return None

    def _relaxation_order(
        self, problem: DeformationProblem, kept: tuple[int, ...]
    ) -> Iterator[tuple[int, ...]]:
        """The plugin subsets :meth:`solve_relaxed` tries, each one after the last was infeasible.

        ``kept`` are the plugins whose terms can be formed. :meth:`solve` already failed on
        every plugin; first what has not been tried: ``kept``, then the subset that held last
        time; then diagnose: leave out the member listed last of an irreducible conflict,
        repeat. Lazy, so the conflict search runs only when the subset before was infeasible.
        """
        if kept != tuple(range(len(self.constraints))):
            yield kept
        previous = self._relaxed_keep
        if previous is not None and previous != kept and set(previous) <= set(kept):
            yield previous
        subset = kept
        while subset:
            plugins = [self.constraints[i] for i in subset]
            names = set(
                find_conflicting(
                    problem,  # on this layout: only which plugins conflict matters here
                    plugins,
                    self.spec.name,
                    time_limit=self._time_limit,
                )
            )
            culprit = [i for i in subset if self.constraints[i].name in names][-1:]
            if not culprit:
                return
            subset = tuple(i for i in subset if i not in culprit)
            if subset:
                yield subset

    def _subset(self, subset: tuple[int, ...]) -> CompiledDeformation:
        """The same compiled problem on the plugins ``subset`` (built once, kept)."""
        comp = self._subsets.get(subset)
        if comp is None:
            layout_or_ref, times, solver, kwargs = self._recipe
            plugins = [self.constraints[i] for i in subset]
            comp = CompiledDeformation(layout_or_ref, times, plugins, solver, **kwargs)
            self._subsets[subset] = comp
        return comp

    def _relaxed_result(
        self, subset: tuple[int, ...], trajectory: PiecewiseBezier, targets: ArrayLike
    ) -> tuple[DeformationResult, list[str]]:
        result = self._subset(subset).solve(trajectory, targets, diagnose=False)
        self._relaxed_keep = subset
        left_out = [c.name for i, c in enumerate(self.constraints) if i not in subset]
        result.info["relaxed"] = left_out
        return result, left_out

    def _closed_form(self, program: ConvexProgram) -> Any:
        def exact() -> NDArray[np.float64]:
            if self._exact is None:
                self._exact = KKTHandle(program)
                self._exact.sparse = True
            else:
                self._exact.update(program)
            x = self._exact.solve().x
            assert x is not None
            return x

        return exact

    def __repr__(self) -> str:
        lay = self.layout
        names = ", ".join(c.name for c in self.constraints)
        return (
            f"CompiledDeformation(k={lay.k}, degree={lay.degree}, m={lay.m}, "
            f"solver={self.spec.name!r}, constraints=[{names}], compilations={self.compilations})"
        )
