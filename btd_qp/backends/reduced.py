"""Backend ``"reduced:daqp"``: equalities eliminated once, a small dense QP solved by DAQP.

The BTD program (``btd_qp.qp``) is a QP whose equality rows ``A x = b`` are exactly those the
closed form solves. This backend eliminates them once per structure:

* ``A = U Σ Vᵀ`` (dense SVD, numerical rank): a null-space basis ``N`` (``A N = 0``) and the
  pseudo-inverse ``A⁺``; the reduced Hessian ``H = Nᵀ P N`` and its Cholesky factor are
  computed when ``A`` or ``P`` change (never in a re-solve of the compiled path, where both
  are fixed);
* per solve, the equality-constrained optimum ``x_eq = A⁺b + N z₀`` with
  ``H z₀ = −Nᵀ(P A⁺b + q)`` — the closed form — and, since ``Nᵀ(P x_eq + q) = 0``, the
  inequalities are left as ``min ½ zᵀ H z`` s.t. ``G N z ≤ h − G x_eq`` on ``x = x_eq + N z``.
  Without an active inequality the answer *is* the closed form (``z = 0``).

That small dense QP is solved by DAQP (Arnström, Bemporad, Axehill, "A dual active-set solver
for embedded quadratic programming using recursive LDLᵀ updates", IEEE TAC 67(8), 2022),
warm-started with the active set of the previous solve. Before DAQP is called, that active
set (amended a row at a time, up to ``GUESS_CHANGES`` times) is tried by one KKT solve and
taken when it meets the subproblem's KKT conditions (its unique optimum; a DAQP call costs
several such solves on the planner's subproblems).

Second-order cones ``||F_i x + g_i|| ≤ c_i x + e_i`` are handled by sequential quadratic
programming (SQP) on the same elimination: each iteration replaces every cone by its
supporting half-plane at the current point, ``n̂_iᵀ(F_i x + g_i) ≤ c_i x + e_i`` with
``n̂_i = (F_i x + g_i)/||·||`` (valid for every point of the cone, so the subproblem is a
relaxation), and adds the cone's curvature ``μ_i F_iᵀ (I − n̂_i n̂_iᵀ) F_i / ||F_i x + g_i||``
weighted by its multiplier to the Hessian (the exact Hessian of the Lagrangian: local
quadratic convergence, Nocedal & Wright, *Numerical Optimization*, 2nd ed., §18.1). The
iteration stops when every cone holds to a relative ``1e-11`` and either the step is below
``1e-9`` relative, or the subproblem had no curvature term: it was then a relaxation of the
program (same cost, each cone replaced by a half-plane it implies) whose optimum lies in
every cone, hence the program's optimum — the usual case of a warm re-solve whose cones do
not bind, done in one subproblem. The cone duals are ``w_i = μ_i``, ``u_i = −μ_i n̂_i``.
The compiled path carries the active set from one solve to the next: a re-solve of a
slightly changed problem starts its first subproblem (cut at the half-planes of its own
closed form) on the previous solution's active set, which is often that subproblem's (then
solved by one KKT system, no DAQP call). Starting at the previous optimum's half-planes
instead (``ReducedHandle.warm_half_planes``) was abandoned in most binding re-solves of the
planner loop: the bound that binds moves between cycles.

Every answer goes through :func:`btd_qp.answer.accept` like any other backend's. Dense
linear algebra: meant for the small programs of a real-time loop (up to a few hundred
unknowns); larger programs are refused with a pointer to ``"direct:clarabel"``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.linalg.lapack import dpotrf as _potrf
from scipy.linalg.lapack import dpotrs as _potrs

from ..exceptions import ConfigurationError, UnsupportedConstraintError
from ..qp import ConvexProgram
from ._patterns import same_entries
from .base import Backend, HandleBase, SetupRequest, Solution, Status, run_solver

__all__ = ["ReducedBackend", "ReducedHandle"]

#: Largest number of unknowns the dense elimination takes.
MAX_VARS = 2000
#: SQP stops when every cone holds to this relative violation and the step is below
#: ``STEP_TOL`` relative to ``max(1, |z|)``.
CONE_TOL = 1e-11
STEP_TOL = 1e-9
#: A warm start whose first iteration leaves a cone violated by more than this (relative)
#: is abandoned for a cold one.
WARM_RESTART = 1e-3
#: SQP iterations before the solve is handed to Clarabel (an interior-point method with
#: infeasibility certificates): SQP stalls where the cones cannot all hold although every
#: relaxation is feasible, and an infeasible problem must be reported as such.
MAX_SQP = 30

#: Changes of the carried active set (a row in, or out) tried before DAQP is called: each is
#: one small KKT solve, verified optimal like the first guess (DAQP's call costs several).
GUESS_CHANGES = 3

_ACTIVE = np.int32(1)
_daqp: Any = None  # the daqp module, imported on the first solve
#: Up to this many unknowns ``G N`` is one dense product (else block by block, sparse).
_DENSE_N = 400


def _stack(mats: list[sp.spmatrix], n: int) -> sp.csr_matrix:
    if not mats:
        return sp.csr_matrix((0, n))
    if len(mats) == 1 and sp.issparse(mats[0]) and mats[0].format == "csr":
        return mats[0]  # read only here, as every stacked matrix
    return sp.csr_matrix(sp.vstack(mats, format="csr"))


def _same_objects(a: tuple[Any, ...], b: tuple[Any, ...] | None) -> bool:
    """Whether ``b`` holds exactly the objects of ``a`` (identity, not equality)."""
    return b is not None and len(a) == len(b) and all(x is y for x, y in zip(a, b, strict=True))


class _Cones:
    """All cone batches of a program as dense arrays, cones flattened (dims may differ)."""

    def __init__(self, blocks: list[Any], n: int) -> None:
        self.dims = np.concatenate(
            [np.full(b.rows, b.dim, dtype=np.intp) for b in blocks] or [np.zeros(0, np.intp)]
        )
        self.count = int(self.dims.size)
        self.uniform = int(self.dims[0]) if self.count and (self.dims == self.dims[0]).all() else 0
        self.starts = np.concatenate([[0], np.cumsum(self.dims)[:-1]]).astype(np.intp)
        self.F = _stack([b.mats[0] for b in blocks], n)
        self.C = _stack([b.mats[1] for b in blocks], n)
        self.batches = [(b.rows, b.dim) for b in blocks]

    def norms(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.uniform:
            X2 = X.reshape(self.count, self.uniform)
            return np.sqrt(np.einsum("ci,ci->c", X2, X2))
        return np.sqrt(np.add.reduceat(X * X, self.starts)) if self.count else np.zeros(0)

    def per_row(self, v: NDArray[np.float64]) -> NDArray[np.float64]:
        """A per-cone value repeated on each of the cone's rows."""
        return np.repeat(v, self.dims)

    def dot(self, a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
        """Per cone ``a_iᵀ b_i`` of row-stacked arrays (``b`` may have trailing columns)."""
        if self.uniform:  # one contraction, no temporary of b's size
            q = self.uniform
            a3 = a.reshape(self.count, q)
            if b.ndim == 2:
                return np.einsum("ci,cip->cp", a3, b.reshape(self.count, q, b.shape[1]))
            return np.einsum("ci,ci->c", a3, b.reshape(self.count, q))
        prod = a[:, None] * b if b.ndim == 2 else a * b
        return np.add.reduceat(prod, self.starts, axis=0)


class ReducedHandle(HandleBase):
    """Elimination of the equalities, then DAQP (with SQP for cones); warm-started."""

    family = "reduced"
    time_limited = frozenset({"daqp"})  # checked between DAQP calls, which are bounded

    def __init__(self, program: ConvexProgram, request: SetupRequest) -> None:
        super().__init__(request)
        n = program.n_vars
        if n > MAX_VARS:  # cannot take the program (the comparison shows "n/a")
            raise UnsupportedConstraintError(
                f"reduced:daqp works on dense matrices and takes at most {MAX_VARS} "
                f"unknowns; this program has {n}. Use 'direct:clarabel'."
            )
        self.n = n
        self._time_limit = self.options.pop("time_limit", None)
        settings = {"primal_tol": 1e-12, "dual_tol": 1e-12, "iter_limit": 10_000}
        self._settings = {**settings, **self.options}
        self._kinds = [b.kind for b in program.blocks]
        self._eq_mats: tuple[Any, ...] = ()
        self._P_key: Any = None
        self._mats: dict[Any, tuple[tuple[Any, ...], Any]] = {}
        self._imats: tuple[Any, ...] | None = None  # the matrices G and G N were made of
        self._pending: tuple[Any, ...] = ()  # the inequality matrices of the last update
        self._rows_N: NDArray[np.float64] | None = None  # the N that G N was made with
        self._g_next: tuple[tuple[Any, ...], NDArray[np.float64]] | None = None  # _next_g's
        self._gx_with: NDArray[np.float64] | None = None  # the G of _g_times' last product
        self._at_xeq: tuple[Any, ...] | None = None  # the closed form check's products
        #: per row block of G: (first row, indptr, indices, flat positions or None)
        self._patterns: dict[int, tuple[int, Any, Any, NDArray[np.intp] | None]] = {}
        #: Whether a solve first tries the closed form (the answer when it holds every row);
        #: ``False`` runs the SQP on every solve (the straightforward path, for the tests).
        self.closed_form_first = True
        #: Solves answered by the closed form alone (it held every row: no subproblem).
        self.closed_form_hits = 0
        #: Whether a warm solve's first SQP iteration cuts the cones by the previous
        #: optimum's half-planes (``True``) or by those at this solve's closed form, like a
        #: cold one (``False``, the default; the active set is carried either way). In the
        #: planner loop with binding bounds (benchmarks/bench_figures.py --limits) the bound
        #: that binds moves from cycle to cycle: the previous half-planes left a cone
        #: violated by more than ``WARM_RESTART`` in 97 % of the warm re-solves, which were
        #: then started again from the closed form's, one subproblem later.
        self.warm_half_planes = False
        self._smats: tuple[Any, ...] | None = None
        self._sense: NDArray[np.int32] | None = None
        self._dirs: NDArray[np.float64] | None = None
        self._mu: NDArray[np.float64] | None = None
        self.program = program
        self._setup_time = 0.0
        #: Subproblems solved by the verified warm active set alone (no DAQP call).
        self.shortcuts = 0
        self.update(program)

    # ------------------------------------------------------------------ data
    def _cached(self, key: Any, mats: tuple[Any, ...], make: Any) -> Any:
        """``make()`` unless the matrices equal those of last time (a plugin re-evaluated
        for a new reference returns new matrix objects, often with the same numbers)."""
        hit = self._mats.get(key)
        if hit is not None and len(hit[0]) == len(mats):
            if all(same_entries(a, b) for a, b in zip(hit[0], mats, strict=True)):
                self._mats[key] = (mats, hit[1])
                return hit[1]
        value = make()
        self._mats[key] = (mats, value)
        return value

    def _factor(self, program: ConvexProgram) -> None:
        """Null space of ``A``, ``A⁺`` and the Cholesky factor of ``Nᵀ P N`` (when changed)."""
        eq = [b for b in program.blocks if b.kind == "eq"]
        mats = tuple(b.mats[0] for b in eq)
        P = program.P
        same_A = len(mats) == len(self._eq_mats) and all(
            a is b for a, b in zip(mats, self._eq_mats, strict=True)
        )
        if not same_A:
            A = _stack(list(mats), self.n).toarray()
            if hasattr(self, "_A") and self._A.shape == A.shape and np.array_equal(A, self._A):
                same_A = True
            else:
                self._A = A
                self._A_max = float(np.abs(A).max(initial=0.0))
                if A.shape[0]:
                    U, s, Vt = np.linalg.svd(A)
                    tol = max(A.shape) * np.finfo(float).eps * (s[0] if s.size else 0.0)
                    rank = int((s > tol).sum())
                else:
                    U, s, Vt, rank = np.zeros((0, 0)), np.zeros(0), np.eye(self.n), 0
                # full row rank: every b is consistent (A A⁺ = I), nothing to check per solve
                self._full_rank = rank == A.shape[0]
                self._N = np.ascontiguousarray(Vt[rank:].T)
                self._pinv = (Vt[:rank].T / s[:rank]) @ U[:, :rank].T  # A⁺, shape (n, m)
                self._pinvT = np.ascontiguousarray(self._pinv.T)  # for ν = −A⁺ᵀ(…)
                self._mats.clear()
            self._eq_mats = mats
        if not same_A or P is not self._P_key:
            Pd = np.asarray(P.toarray() if sp.issparse(P) else P)
            if same_A and hasattr(self, "_P") and np.array_equal(Pd, self._P):
                self._P_key = P
                return  # the maps are those of this A and P
            self._P, self._P_key = Pd, P
            N = self._N
            self._H = N.T @ Pd @ N
            try:
                self._chol = sla.cho_factor(self._H, lower=True) if N.shape[1] else None
            except np.linalg.LinAlgError as exc:
                raise ConfigurationError(
                    "reduced:daqp needs a positive definite cost on the null space of the "
                    f"equalities ({exc}); use 'direct:clarabel'"
                ) from None
            # the closed form as two fixed maps: x_eq = X_b b + X_q q, from
            # x_eq = A⁺b + N z₀, H z₀ = −Nᵀ(P A⁺b + q) (one product each per solve)
            if N.shape[1]:
                K = -sla.cho_solve(self._chol, N.T)  # −H⁻¹Nᵀ, shape (p, n)
                self._Xq = N @ K
                self._Xb = self._pinv + self._Xq @ (Pd @ self._pinv)
            else:
                self._Xq = np.zeros((self.n, self.n))
                self._Xb = self._pinv

    def update(self, program: ConvexProgram) -> None:
        """New numbers on the same structure."""
        t0 = time.perf_counter()
        if [b.kind for b in program.blocks] != self._kinds:
            raise ConfigurationError("reduced:daqp: the program's block structure changed")
        self.program = program
        N_before = getattr(self, "_N", None)
        self._factor(program)
        ineq = [b for b in program.blocks if b.kind == "ineq"]
        socs = [b for b in program.blocks if b.kind == "soc"]
        N = self._N
        imats = tuple(b.mats[0] for b in ineq)
        same_factor = self._N is N_before
        if not same_factor:
            self._rows_N = None  # every row of G N is to be made again
        # G and G N are made when a solve needs them (_rows): a re-solve whose closed form
        # holds every row needs only G x (_closed_form_answer)
        self._pending = imats
        smats = tuple(m for b in socs for m in b.mats)
        if not (same_factor and _same_objects(smats, self._smats)):
            self._cones = self._cached("cones", smats, lambda: _Cones(socs, self.n))
            cones = self._cones
            self._FN = self._cached("FN", smats, lambda: cones.F @ N)
            self._CN = self._cached("CN", smats, lambda: cones.C @ N)
            # dense (as F N and C N): one BLAS product each per solve, no sparse dispatch
            self._FCd = self._cached("FCd", smats, lambda: (cones.F.toarray(), cones.C.toarray()))
            self._C_zero = cones.C.nnz == 0 or not self._FCd[1].any()  # t = e (the bounds)
            self._smats = smats
        self._h = np.concatenate([b.vecs[0] for b in ineq]) if ineq else np.zeros(0)
        self._g = np.concatenate([b.vecs[0] for b in socs]) if socs else np.zeros(0)
        self._e = np.concatenate([b.vecs[1] for b in socs]) if socs else np.zeros(0)
        self._setup_time = time.perf_counter() - t0

    def _rows(self) -> None:
        """``G`` (dense), ``G N`` and ``|G N|`` for the inequality matrices of the last
        :meth:`update`, made here on first need (nothing when they are those of last time)."""
        imats, N = self._pending, self._N
        if self._rows_N is N and _same_objects(imats, self._imats):
            return  # the same matrix objects as last time (the compiled loop's usual case)
        # on the same N only the rows of the new matrices are refilled where it can be
        if not (self._rows_N is N and self._new_rows(imats)):
            self._all_rows(imats, N)
        self._absGN = np.abs(self._GN)
        self._imats = imats
        self._rows_N = N

    def _g_times(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """``G x`` from the matrices of the last :meth:`update` (whether or not ``G N`` is
        made): by the dense ``G`` when it is made for them, else by the sparse matrices."""
        imats = self._pending
        self._gx_with = None  # the dense G the product was made with (None: sparse)
        if self._rows_N is self._N and _same_objects(imats, self._imats):
            self._gx_with = self._Gd
            return self._Gd @ x
        if not imats:
            return np.zeros(0)
        hit = self._g_next  # refilled for these matrices already
        if hit is not None and _same_objects(imats, hit[0]):
            self._gx_with = hit[1]
            return hit[1] @ x
        # else the sparse products: cheaper than a refill when the closed form holds (the
        # refill, when a subproblem needs G, is _rows')
        if len(imats) == 1:
            return np.asarray(imats[0] @ x, dtype=np.float64).ravel()
        return np.concatenate([np.asarray(m @ x, dtype=np.float64).ravel() for m in imats])

    def _next_g(self, imats: tuple[Any, ...]) -> NDArray[np.float64] | None:
        """The dense ``G`` of ``imats`` as a refilled copy of that of the last made rows
        (:attr:`_imats`): only the row blocks whose matrix is a new object, each written
        through the flat positions of its sparsity pattern when that is the pattern this
        block had before (a plugin's new numbers on its fixed pattern: no ``toarray``), else
        by ``toarray``; ``None`` where the refill does not apply (then :meth:`_all_rows`).
        Kept for :meth:`_new_rows` of the same ``imats``."""
        hit = self._g_next
        if hit is not None and _same_objects(imats, hit[0]):
            return hit[1]
        last = self._imats
        if (
            last is None
            or self._rows_N is not self._N
            or self.n > _DENSE_N
            or len(last) != len(imats)
            or any(
                not sp.issparse(m) or m.shape != o.shape for m, o in zip(imats, last, strict=True)
            )
            or self._mats.get("G", (None,))[0] is not last
            or self._mats.get("GN", (None,))[0] is not last
        ):
            return None
        Gd = self._Gd.copy()
        start = 0
        for i, (m, o) in enumerate(zip(imats, last, strict=True)):
            stop = start + m.shape[0]
            if m is not o:
                pos = self._positions(i, m, start)
                if pos is None:
                    Gd[start:stop] = m.toarray()
                else:
                    Gd.ravel()[pos] = m.data  # the other entries of the block stay zero
            start = stop
        self._g_next = (imats, Gd)
        return Gd

    def _positions(self, slot: int, m: Any, start: int) -> NDArray[np.intp] | None:
        """The flat positions in the dense ``G`` of the stored entries of CSR matrix ``m``
        (row block ``slot``, from row ``start``), when ``m`` has the pattern the block had
        last time (kept per block) and no duplicate entries; ``None`` otherwise."""
        if m.format != "csr":
            return None
        kept = self._patterns.get(slot)
        if (
            kept is not None
            and kept[0] == start
            and np.array_equal(kept[1], m.indptr)
            and np.array_equal(kept[2], m.indices)
        ):
            return kept[3]
        self._patterns[slot] = (start, m.indptr.copy(), m.indices.copy(), None)
        if not m.has_canonical_format:  # duplicates: toarray sums them
            return None
        rows = np.repeat(np.arange(m.shape[0]), np.diff(m.indptr))
        pos = (start + rows) * self.n + m.indices
        self._patterns[slot] = (start, m.indptr.copy(), m.indices.copy(), pos)
        return None  # the first time of a pattern: toarray (the positions from the next)

    def _all_rows(self, imats: tuple[Any, ...], N: NDArray[np.float64]) -> None:
        """``G`` (dense) and ``G N`` for the inequality matrices ``imats``."""
        # the kept patterns are those of blocks of the G made before: a block's positions
        # from them would write into this G, whose block may be of another pattern
        self._patterns.clear()
        # G dense (G N is dense anyway): Gᵀμ as μᵀG, no sparse transpose per new matrix
        self._Gd = self._cached("G", imats, lambda: _stack(list(imats), self.n).toarray())

        def reduced_rows() -> NDArray[np.float64]:
            if self.n <= _DENSE_N:  # small: one BLAS product beats sparse block products
                return self._Gd @ N
            # block by block: a plugin whose rows moved (new directions) costs only its own
            parts = [self._cached(("GN", i), (m,), lambda m=m: m @ N) for i, m in enumerate(imats)]
            return np.vstack(parts) if parts else np.zeros((0, N.shape[1]))

        self._GN = self._cached("GN", imats, reduced_rows)

    def _new_rows(self, imats: tuple[Any, ...]) -> bool:
        """On the same null space ``N``: refill only the rows of ``G`` (:meth:`_next_g`) and
        ``G N`` of the matrices that are new objects of the shapes of last time (the
        compiled loop's usual case: one plugin's rows moved), in copies; ``False`` (nothing
        done) otherwise. Equal to :meth:`_all_rows` (tests/test_reduced.py)."""
        Gd = self._next_g(imats)
        if Gd is None:
            return False
        GN, N = self._GN.copy(), self._N
        start = 0
        for m, o in zip(imats, self._imats, strict=True):
            stop = start + m.shape[0]
            if m is not o:
                GN[start:stop] = Gd[start:stop] @ N
            start = stop
        self._Gd, self._GN = Gd, GN
        self._mats["G"] = (imats, Gd)
        self._mats["GN"] = (imats, GN)
        return True

    def _safeguard(self, t0: float, iterations: int) -> Solution:
        """The program solved by Clarabel instead (SQP did not converge): its answer or its
        infeasibility certificate, marked in ``info["safeguard"]``."""
        from ._patterns import PatternGrew
        from .direct import DirectHandle

        handle = getattr(self, "_guard", None)
        if handle is not None:
            try:
                handle.update(self.program)
            except PatternGrew:
                handle = None
        if handle is None:  # set up once, then only updated (a loop may come back here)
            request = SetupRequest("clarabel", self.high_accuracy_clarabel(), True, None)
            handle = DirectHandle(self.program, request)
            handle.native_limit = True
            handle.interruptible = False
            self._guard = handle
        sol = handle.solve()
        sol.info["safeguard"] = f"direct:clarabel after {MAX_SQP} SQP iterations"
        sol.iterations = iterations + (sol.iterations or 0)
        sol.setup_time = self._setup_time
        sol.solve_time = time.perf_counter() - t0
        sol.solver_time = sol.solve_time
        return sol

    @staticmethod
    def high_accuracy_clarabel() -> dict[str, Any]:
        from .base import HIGH_ACCURACY

        return dict(HIGH_ACCURACY["clarabel"])

    # ------------------------------------------------------------------ solving
    def _consistent(self, xeq: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
        """Whether ``A x_eq = b`` holds (``A`` rank-deficient: ``b`` may be outside its range)."""
        res = self._A @ xeq - b
        scale = max(
            float(np.abs(b).max(initial=0.0)),
            self._A_max * float(np.abs(xeq).max(initial=0.0)),
        )
        return not np.abs(res).max(initial=0.0) > 1e-9 * max(scale, 1e-300)

    def _closed_form_answer(
        self, xeq: NDArray[np.float64], warm: bool, t0: float
    ) -> Solution | None:
        """The closed form ``x_eq`` as the answer, if it holds every row; else ``None``.

        ``x_eq`` minimises the cost on ``A x = b`` alone, a relaxation of the program: when
        it meets every inequality (``G x_eq ≤ h`` exactly) and every cone (to the SQP's own
        relative ``CONE_TOL``) it is the program's optimum, with zero multipliers on every
        inequality and cone: what the SQP returns after one subproblem on the empty active
        set (``z = 0``), without forming that subproblem (tests/test_reduced.py). The state
        carried to the next solve is the SQP's: an empty active set and, with
        ``warm_half_planes``, the half-planes of the previous solve (warm) or those at
        ``x_eq`` (none are kept without it).
        """
        cones = self._cones
        n_lin, n_c = self._h.size, cones.count
        slack = self._h - self._g_times(xeq) if n_lin else self._h
        # kept for the SQP when this is not the answer: the same products at x_eq
        self._at_xeq = (xeq, self._gx_with, slack, None)
        if n_lin and not (slack >= 0.0).all():  # NaN too
            return None
        dirs = None
        if n_c:
            Fd, Cd = self._FCd
            X = Fd @ xeq + self._g
            t = self._e if self._C_zero else Cd @ xeq + self._e  # C = 0: C x + e is e
            nrm = cones.norms(X)
            self._at_xeq = (xeq, self._gx_with, slack, (X, nrm))
            over = nrm - t
            # every cone inside (the usual case): each relative violation below is zero
            if not over.max(initial=0.0) <= 0.0:
                viol = np.maximum(over, 0.0) / np.maximum(np.maximum(np.abs(t), nrm), 1e-300)
                if not viol.max(initial=0.0) <= CONE_TOL:  # NaN too
                    return None
            prev = self._dirs
            if not self.warm_half_planes:
                dirs = None  # carried only for a warm start at them (none is kept)
                self._dirs = None
            elif not (warm and prev is not None and prev.size == X.size):
                zero = nrm <= 0
                dirs = X / cones.per_row(np.where(zero, 1.0, nrm))
                if zero.any():  # a cone at its apex: any unit direction (the SQP's choice)
                    dirs[cones.per_row(zero)] = 0.0
                    dirs[cones.starts[zero]] = 1.0
            else:
                dirs = prev
        self._sense = np.zeros(n_lin + n_c, dtype=np.int32)
        if dirs is not None:
            self._dirs = dirs
        self.closed_form_hits += 1
        x = xeq
        t2 = time.perf_counter()
        # duals: every multiplier of G and of the cones is zero; ν from stationarity
        nu = -(self._pinvT @ (self._P @ x + self.program.q))
        # every multiplier zero, as views of one array: μ, then every cone's w, then its u
        zeros = np.zeros(n_lin + n_c + cones.F.shape[0])
        w_all, u_all = zeros[n_lin : n_lin + n_c], zeros[n_lin + n_c :]
        sol = self._solution(
            x,
            Status.OPTIMAL,
            "solved",
            (nu, zeros[:n_lin], self._batches(w_all, u_all)),
            solve_time=t2 - t0,
            iterations=0,
            solver_time=t2 - t0,
            info={"sqp_iterations": 0, "reduced_dim": int(self._N.shape[1]), "closed_form": True},
        )
        return self._stacked(sol, w_all, u_all)

    def solve(self, warm: bool = False, time_limit: float | None = None) -> Solution:
        """Solve; ``warm`` starts from the previous active set and cone half-planes."""
        limit = time_limit if time_limit is not None else self._time_limit
        return run_solver(lambda: self._solve(warm, limit), self, limit)

    def _solve(self, warm: bool, time_limit: float | None) -> Solution:
        global _daqp
        if _daqp is None:
            import daqp as _daqp_module

            _daqp = _daqp_module
        daqp = _daqp

        t0 = time.perf_counter()
        program = self.program
        N, P = self._N, self._P
        b, q = program.b, program.q
        # the equality-constrained optimum (the closed form); A N = 0, so A x_eq = A A⁺ b
        xeq = self._Xb @ b + self._Xq @ q
        if not self._full_rank and not self._consistent(xeq, b):
            return self._solution(
                None,
                Status.INFEASIBLE,
                "inconsistent equality constraints (A x = b has no solution)",
                solve_time=time.perf_counter() - t0,
            )
        p = N.shape[1]
        cones = self._cones
        n_lin, n_c = self._h.size, cones.count
        if p and (n_lin or n_c) and self.closed_form_first:
            sol = self._closed_form_answer(xeq, warm, t0)
            if sol is not None:
                return sol
        self._rows()
        GN = self._GN
        # G x_eq, F x_eq + g and its norms as the closed form's check made them, if it did
        # (the same products: G is the dense matrix it used)
        seen = self._at_xeq
        self._at_xeq = None
        if seen is None or seen[0] is not xeq:
            seen = (xeq, None, None, None)
        dG = seen[2] if seen[1] is self._Gd and n_lin else self._h - self._Gd @ xeq
        iterations = 0
        outer = 0
        z = np.zeros(p)
        mu_lin = np.zeros(n_lin)
        mu_c = np.zeros(n_c)
        dirs = np.zeros(cones.F.shape[0])
        raw = "solved"
        status = Status.OPTIMAL
        if p and (n_lin or n_c):
            sense = np.zeros(n_lin + n_c, dtype=np.int32)
            if warm and self._sense is not None and self._sense.size == sense.size:
                sense[:] = self._sense
            Fd, Cd = self._FCd
            Xeq = Fd @ xeq + self._g if seen[3] is None else seen[3][0]
            teq = Cd @ xeq + self._e
            FN, CN = self._FN, self._CN
            use_prev = (
                warm
                and self.warm_half_planes
                and self._dirs is not None
                and self._dirs.size == dirs.size
            )
            H0 = self._H
            f = np.zeros(p)
            if n_c:  # the subproblem's rows: G N, then one cut per cone (refilled per iteration)
                M = np.empty((n_lin + n_c, p))
                M[:n_lin] = GN
                absM = np.empty((n_lin + n_c, p))  # |M| for the shortcut's row scales
                absM[:n_lin] = self._absGN
                d = np.empty(n_lin + n_c)
                d[:n_lin] = dG
            start = 1  # the iteration whose half-planes come from the closed form's point
            while True:
                outer += 1
                if n_c:
                    if outer == 1 and use_prev:
                        dirs = self._dirs.copy()  # the previous optimum's half-planes
                        curv = None
                    else:
                        if outer == 1 and seen[3] is not None:  # z = 0: at x_eq
                            X, nrm = Xeq, seen[3][1]
                        else:
                            X = Xeq + FN @ z
                            nrm = cones.norms(X)
                        safe = np.where(nrm > 0, nrm, 1.0)
                        unit = X / cones.per_row(safe)
                        # a cone at its apex keeps its previous direction (any unit works)
                        zero = cones.per_row(nrm <= 0)
                        dirs = np.where(zero, dirs, unit) if outer > start else unit
                        if zero.any() and outer == start:
                            dirs[zero] = 0.0
                            dirs[cones.starts[nrm <= 0]] = 1.0
                        curv = mu_c / safe if outer > start else None
                    v = cones.dot(dirs, FN)  # (n_c, p): n̂_iᵀ F_i N
                    np.subtract(v, CN, out=M[n_lin:])  # the cones' cuts below G N
                    np.abs(M[n_lin:], out=absM[n_lin:])
                    np.subtract(teq, cones.dot(dirs, Xeq), out=d[n_lin:])
                    if curv is not None and (curv > 0).any():
                        act = curv > 0
                        on = cones.per_row(act)
                        FNa = FN[on]
                        # Σ μ_i/||X_i|| · (F_i N)ᵀ(I − n̂_i n̂_iᵀ)(F_i N) over the active cones
                        Hc = FNa.T @ (cones.per_row(curv)[on][:, None] * FNa)
                        Hc -= v[act].T @ (curv[act][:, None] * v[act])
                        H = H0 + Hc
                        f = -Hc @ z
                    else:
                        H, f = H0, np.zeros(p)
                else:
                    M, d, H = GN, dG, H0
                    absM = self._absGN
                # without curvature H is H0, whose factor is kept (no refactorisation)
                L0 = self._chol[0] if H is H0 else None
                guess = _verified_active_set(H, f, M, d, sense, L0, absM, GUESS_CHANGES)
                if guess is not None:
                    z_new, lam = guess
                    iterations += 1
                    self.shortcuts += 1
                else:
                    x_, _, flag, info = daqp.solve(
                        H, f, M, d, np.full(d.size, -1e30), sense, **self._settings
                    )
                    iterations += int(info["iterations"])
                    if flag != 1:
                        raw = f"daqp exit flag {flag}"
                        status = Status.INFEASIBLE if flag == -1 else Status.FAILED
                        break
                    lam = np.asarray(info["lam"], dtype=np.float64)
                    z_new = np.asarray(x_, dtype=np.float64)
                sense = (lam != 0).astype(np.int32)  # _ACTIVE where a multiplier is
                step = float(np.abs(z_new - z).max(initial=0.0))
                z = z_new
                mu_lin = np.maximum(lam[:n_lin], 0.0)
                if not n_c:
                    break
                mu_c = np.maximum(lam[n_lin:], 0.0)
                X = Xeq + FN @ z
                t = teq + CN @ z
                nrm = cones.norms(X)
                viol = np.maximum(nrm - t, 0.0) / np.maximum(np.maximum(np.abs(t), nrm), 1e-300)
                if outer == 1 and use_prev and viol.max(initial=0.0) > WARM_RESTART:
                    # the previous half-planes are far from this problem's: start afresh
                    # from the closed form (the next iteration is a cold first one)
                    z = np.zeros(p)
                    mu_c = np.zeros(n_c)
                    start = 2
                    continue
                # Done when every cone holds and either (a) the subproblem was the program
                # itself with each cone replaced by a half-plane it implies (no curvature
                # term): a relaxation whose optimum lies in every cone is the program's
                # optimum; or (b) Newton's local quadratic rate: after a step of δ the iterate
                # is within O(δ²) of the optimum, so a step below STEP_TOL after a curvature
                # step ends it
                if viol.max(initial=0.0) <= CONE_TOL and (
                    H is H0
                    or (
                        step <= STEP_TOL * max(1.0, float(np.abs(z).max(initial=0.0)))
                        and (outer > 1 or not use_prev)
                    )
                ):
                    break
                if outer >= MAX_SQP:
                    return self._safeguard(t0, iterations)
                if time_limit is not None and time.perf_counter() - t0 > time_limit:
                    raw = "time limit"
                    status = Status.TIME_LIMIT
                    break
            if status == Status.OPTIMAL:
                self._sense = sense
                if n_c:  # the half-planes, kept only for a warm start at them
                    self._dirs = dirs.copy() if self.warm_half_planes else None
        x = xeq + N @ z if p else xeq
        t2 = time.perf_counter()
        if status != Status.OPTIMAL:
            return self._solution(None, status, raw, solve_time=t2 - t0, iterations=iterations)
        # duals: μ for G, w = μ_c, u = −μ_c n̂ for the cones; ν from stationarity
        Fd, Cd = self._FCd
        grad = P @ x + q + mu_lin @ self._Gd
        if n_c:
            grad = grad + (cones.per_row(mu_c) * dirs) @ Fd - mu_c @ Cd
        nu = -(self._pinvT @ grad)
        u_all = -(cones.per_row(mu_c) * dirs)  # every cone's u, stacked (views per batch)
        sol = self._solution(
            x,
            Status.OPTIMAL,
            raw,
            (nu, mu_lin, self._batches(mu_c, u_all)),
            solve_time=t2 - t0,
            iterations=iterations,
            solver_time=t2 - t0,
            info={"sqp_iterations": outer, "reduced_dim": p},
        )
        return self._stacked(sol, mu_c, u_all)

    def _batches(
        self, w_all: NDArray[np.float64], u_all: NDArray[np.float64]
    ) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
        """Per cone batch ``(w, u)``, views of every cone's ``w`` and ``u`` stacked."""
        cones = self._cones
        out = []
        at = 0
        for count, dim in cones.batches:
            u0 = int(cones.starts[at]) if count else 0
            out.append((w_all[at : at + count], u_all[u0 : u0 + count * dim]))
            at += count
        return out

    @staticmethod
    def _stacked(sol: Solution, w_all: NDArray[np.float64], u_all: NDArray[np.float64]) -> Solution:
        """``sol`` with its cone duals' stack (:attr:`Solution.cone_stack`: the check takes
        ``w_all`` and ``u_all`` as they are while the batches are those handed out)."""
        cones = sol.cone_duals
        if cones:
            sol.cone_stack = (cones, tuple(cones), w_all, u_all)
        return sol


def _verified_active_set(
    H: NDArray[np.float64],
    f: NDArray[np.float64],
    M: NDArray[np.float64],
    d: NDArray[np.float64],
    sense: NDArray[np.int32],
    L: NDArray[np.float64] | None = None,
    absM: NDArray[np.float64] | None = None,
    changes: int = 0,
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """The QP ``min ½zᵀHz + fᵀz, M z ≤ d`` solved on the warm active set, if that is optimal.

    With the rows ``W`` of the previous solve held as equalities, the KKT system
    ``[H Mᵂᵀ; Mᵂ 0][z; λ] = [−f; dᵂ]`` is solved by its Schur complement; the answer is
    returned only when it is the QP's optimum — ``λ ≥ 0`` and every other row holds (to a
    relative 1e-12): the KKT conditions of a strictly convex QP, so its unique optimum,
    whichever way ``W`` was found — and ``None`` otherwise (the caller then runs DAQP from
    the given ``sense``). Up to ``changes`` times a failed guess is amended before giving up:
    the most violated row (relative) joins ``W``, or else the most negative multiplier's row
    leaves it (a bound that starts or stops binding between two re-solves). ``L``: the lower
    Cholesky factor of ``H`` if already known (only its lower triangle is read); ``absM``:
    ``|M|`` if already known (the row scales of the optimality test).
    """
    if L is None:
        L, info = _potrf(H, lower=1)
        if info != 0:
            return None
    W = np.flatnonzero(sense & _ACTIVE)
    hf = _potrs(L, f, lower=1)[0] if f.any() else np.zeros(f.size)
    absM = np.abs(M) if absM is None else absM
    absd = np.abs(d)
    for change in range(changes + 1):
        lam = np.zeros(d.size)
        if W.size:
            MW = M[W]
            HinvMt = _potrs(L, MW.T, lower=1)[0]
            S = MW @ HinvMt
            Ls, info = _potrf(S, lower=1)
            if info != 0:  # dependent active rows: DAQP handles degeneracy
                return None
            lw = _potrs(Ls, -d[W] - MW @ hf, lower=1)[0]
            if not np.isfinite(lw).all():
                return None
            z = -hf - HinvMt @ lw
            scale = float(np.abs(lw).max(initial=0.0))
            low = int(np.argmin(lw))
            if lw[low] < -1e-12 * max(scale, 1e-300):
                if change == changes:
                    return None
                W = np.delete(W, low)  # that row's bound no longer binds
                continue
            lam[W] = np.maximum(lw, 0.0)
        else:
            z = -hf
        slack = M @ z - d
        excess = slack / np.maximum(absd + absM @ np.abs(z), 1e-300)
        worst = int(np.argmax(excess))
        if excess[worst] <= 1e-12:  # NaN: not optimal
            return z, lam
        if change == changes:
            return None
        W = np.sort(np.r_[W, worst])  # the most violated row starts binding
    return None


class ReducedBackend(Backend):
    """DAQP on the null space of the equalities (small dense programs, warm re-solves)."""

    family = "reduced"

    def solvers(self) -> list[str]:
        import importlib.util

        return ["daqp"] if importlib.util.find_spec("daqp") is not None else []

    def known(self) -> list[str]:
        return ["daqp"]

    def canonical(self, solver: str) -> str:
        return solver.lower()

    def takes_cones(self, solver: str) -> bool:
        return True

    def install_hint(self, solver: str) -> str:
        return "pip install daqp (or pip install 'btd-qp[solvers]')"

    def high_accuracy(self, solver: str) -> dict[str, Any]:
        return {}  # the tolerances are tight by default (1e-12)

    def time_limit_options(self, solver: str, seconds: float) -> dict[str, Any] | None:
        return {"time_limit": seconds}


ReducedBackend.handle = ReducedHandle
