"""The closed form: the paper's linear system ``D X = b`` (section III).

``D = [[2M, Aᵀ], [A, 0]]``, ``X = [ε; λ]``, ``b = [q; v; 0; H]`` (``q = 0`` without soft
targets). ``D`` is nonsingular exactly when ``A`` has full row rank, ``M`` being positive
definite. Internally the system is scaled so that results do not depend on the time unit
(docs/design.md, fact 5) and, for large ``k``, reordered segment by segment into a banded matrix
whose LU factorisation costs O(k) (fact 6).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from numpy.typing import NDArray

from ._accel import band_kernels, requested
from .exceptions import SingularLayoutError, SolverFailedError
from .problem import DeformationLayout, DeformationProblem

__all__ = ["ACCURACY_TOL", "Accuracy", "KKTSystem", "kkt_blocks"]

_Array = NDArray[np.float64]

# Largest accepted relative residual of a closed-form answer (and of the operator's maps):
# the constraint rows' residual relative to the problem's scale (the larger of the scaled
# right-hand side and |RA||ε|), and the stationarity rows' residual relative to
# |2cM||ε| + |RA|ᵀ|μ| + |cq|. Well-posed layouts reach ~1e-15; numerically singular ones
# (targets nanoseconds apart, many targets crowded in one segment) 1e-8 and worse.
ACCURACY_TOL = 1e-9


@dataclass(frozen=True)
class Accuracy:
    """Relative residuals of a solution of the scaled KKT system.

    Attributes
    ----------
    primal : float
        Largest residual of the constraint rows ``RAε = R rhs`` relative to the problem's scale
        ``max(|R rhs|, |RA||ε|)`` (targets, continuity, end conditions).
    dual : float
        Largest residual of the stationarity rows ``2cMε + (RA)ᵀμ = cq`` relative to
        ``max(|2cM||ε| + |RA|ᵀ|μ| + |cq|)``.
    rows : ndarray of int
        Rows of ``A`` whose residual exceeds the tolerance (worst first).
    columns : ndarray of int
        Right-hand-side columns whose residual exceeds the tolerance (worst first).
    """

    primal: float
    dual: float
    rows: NDArray[np.intp]
    columns: NDArray[np.intp]

    @property
    def worst(self) -> float:
        """``max(primal, dual)``."""
        return max(self.primal, self.dual)


# Below this size of D (k ≈ 25 quadratic segments) the explicit inverse beats the banded LU;
# measured by the solver comparison: dense costs 24 ms at k = 100, banded 0.25 ms at k = 128.
_DENSE_LIMIT = 160


def _segment_order(layout: DeformationLayout) -> NDArray[np.intp]:
    """Permutation of ``[ε; λ]`` that makes ``D`` banded.

    Unknowns of segment ``l`` first, then rows touching only segment ``l`` (targets, end
    conditions), then the joint rows between ``l`` and ``l+1``.
    """
    n1 = layout.degree + 1
    N = layout.n_control
    A = layout.A.tocsr()
    key_var = np.arange(N) // n1 * 3.0
    rows = np.arange(A.shape[0])
    first = np.minimum.reduceat(A.indices, A.indptr[:-1]) // n1
    last = np.maximum.reduceat(A.indices, A.indptr[:-1]) // n1
    key_row = first * 3.0 + np.where(first == last, 1.0, 2.0)
    keys = np.concatenate([key_var, key_row])
    # stable sort: ties keep natural order (variables in segment order, rows in block order)
    tie = np.concatenate([np.arange(N), N + rows])
    return np.lexsort((tie, keys))


@dataclass
class _Banded:
    perm: NDArray[np.intp]
    inv: NDArray[np.intp]
    lower: int
    upper: int
    lu: NDArray[np.float64]  # LAPACK gbtrf factors, shape (2·lower + upper + 1, size)
    piv: NDArray[np.int32]


# The band of the banded factorisations (LAPACK's or the compiled square_factor) is
# reused between calls (memory already touched is faster to fill than fresh pages: their
# first touch costs as much as the fill), owned by one system at a time: lent through a
# _Lease, it comes back only when no array made from it (the factors of a KKTSystem, any
# view of them, wherever kept) is left. Taking it off the list (list.pop) is atomic: one
# thread at a time gets it.
_SPARE: list[NDArray[np.float64]] = []
# The largest buffer kept for reuse, in float64 elements (64 MiB: the band of about 4e5
# segments). A larger band is freed with its system, so one huge solve does not hold its
# memory for the rest of the process.
_SPARE_MAX = 8 * 2**20
# The workspace of the compiled square solve (square_solve_checked): no array that kernel
# returns views it, so it is taken off this list for the call and put back after.
_SPARE_T: list[NDArray[np.float64]] = []
_NO_SPARE = np.empty(0)
_NO_TOP = np.zeros((0, 1))  # the compiled square solve without soft targets: top is zero


class _Lease:
    """The owner of a lent buffer: the base of the one array :func:`_lend` makes from it.

    numpy keeps the base of every view (and numba the array it was given, under the arrays
    it returns), so this object lives exactly as long as some array made from the buffer
    does; its finalizer then gives the buffer back (:func:`_give_back`). Reuse therefore
    depends on no interpreter detail (reference counts), only on reachability.
    """

    __slots__ = ("__array_interface__", "__weakref__", "_buffer")

    def __init__(self, buffer: NDArray[np.float64]) -> None:
        self._buffer = buffer  # the memory stays valid while any view lives
        self.__array_interface__ = buffer.__array_interface__


def _lend(buffer: NDArray[np.float64], pool: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    """A writable array on ``buffer`` (1-D) that gives ``buffer`` back to ``pool`` once it and
    every array made from it are gone (garbage: immediately in CPython, at the next
    collection elsewhere)."""
    lease = _Lease(buffer)
    view = np.asarray(lease)
    done = weakref.finalize(lease, _give_back, pool, buffer)
    done.atexit = False  # nothing to give back at exit
    return view


def _give_back(pool: list[NDArray[np.float64]], buffer: NDArray[np.float64]) -> None:
    """Put ``buffer`` back in ``pool`` (which keeps one buffer: the larger, and none of more
    than ``_SPARE_MAX`` elements, which is simply freed). Called from any
    thread (finalizers run where the last view dies): another may take or give back a buffer
    meanwhile, which at worst drops one of two free buffers; only a buffer nothing views ever
    gets here."""
    if buffer.size > _SPARE_MAX:
        return
    try:
        kept = pool[-1]
    except IndexError:  # none, or just taken
        kept = None
    if kept is None or kept.size < buffer.size:
        pool[:] = [buffer]


def _band_buffer(rows: int, width: int) -> NDArray[np.float64]:
    """A zero band (rows, width), C order, on the spare band buffer when it is free and long
    enough, else on a new one; lent either way (LAPACK's dgbtrf factorises its transpose in
    place, so the factors are views of it)."""
    work = _borrow(_SPARE)
    if work.shape[0] < rows * width:
        work = _lend(np.empty(rows * width), _SPARE)
    ab_t = work[: rows * width].reshape(rows, width)
    ab_t[:] = 0.0
    return ab_t


def _borrow(pool: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    """The spare buffer of ``pool``, lent (:func:`_lend`), or an empty array when there is
    none (in use, or none made yet)."""
    try:
        buffer = pool.pop()
    except IndexError:
        return _NO_SPARE
    return _lend(buffer, pool)


class KKTSystem:
    """The scaled KKT matrix of a layout, factorised once, solved for many right-hand sides.

    Parameters
    ----------
    layout : DeformationLayout
    shortcut : bool, keyword-only
        Use the square-layout shortcut when ``A`` is square (default); ``False`` factorises
        the whole ``D`` (the straightforward path, for checks).

    Notes
    -----
    Scaling: the cost is multiplied by ``c = 1/mean(h)`` and every row of ``A`` by
    ``r_i = 1/max|A_i|``. The scaled system ``[[2cM, (RA)ᵀ], [RA, 0]] [ε; μ] = [cq; R rhs]``
    has the same ``ε``, and the paper's multipliers are ``λ = R μ / c``.
    """

    def __init__(self, layout: DeformationLayout, *, shortcut: bool = True) -> None:
        self.layout = layout
        c = layout.cost_scale
        r = layout.row_scale
        self._c = c
        self._r = r
        self.size = layout.n_control + layout.n_rows
        N = layout.n_control
        # the blocks of the scaled D = [[2cM, (RA)ᵀ], [RA, 0]] are applied through the
        # layout's own A and M's segment blocks (M is block diagonal; no copies)
        self._blocks: NDArray[np.float64] = layout.segment_cost_blocks
        self._A: sp.csr_matrix = layout.A
        self._dense_inv: NDArray[np.float64] | None = None
        self._banded: _Banded | None = None
        self._square: _Banded | None = None
        # the square shortcut as the compiled kernels take it (square_solve): its factors,
        # M's segment blocks and the cost scale, (lu_t, kl, ku, piv, perm, blocks, c)
        self._square_system: tuple | None = None
        # compiled banded LU, solve and residuals (btd_qp._accel), or None: LAPACK and numpy
        mode = requested()  # a bad BTD_QP_ACCELERATOR is refused for every layout
        self._nb = None if self.size <= _DENSE_LIMIT else band_kernels(self.size, mode)
        square = shortcut and layout.n_rows == N and self.size > _DENSE_LIMIT
        # the normwise scales of the check (compiled square layouts: with the factorisation)
        self._block_norms: tuple[float, float] = (
            (0.0, 0.0) if square and self._nb is not None else self._norms()
        )
        try:
            if self.size <= _DENSE_LIMIT:
                # Small layouts keep the explicit (scaled) inverse, as the paper precomputes
                # D⁻¹ offline: a solve is then one GEMV/GEMM, which stays fast even when the
                # BLAS thread pool is contended (LAPACK getrs is not, for tiny systems).
                rows, cols, vals = self._triplets()
                dense = np.zeros((self.size, self.size))
                dense[rows, cols] = vals
                lu = sla.lu_factor(dense, check_finite=False)
                piv = np.abs(np.diag(lu[0]))
                if piv.min() <= 1e-13 * piv.max():
                    raise np.linalg.LinAlgError("singular")
                self._dense_inv = sla.lu_solve(lu, np.eye(self.size), check_finite=False)
            elif square:
                # A is square (fact 1): the constraints alone fix ε = (RA)⁻¹ R·rhs, and the
                # multipliers follow from (RA)ᵀ μ = c q − 2cM ε. One banded LU of A, half the
                # size of D's (detected, not assumed).
                self._square = sq = self._make_square_banded()
                if self._nb is not None:
                    self._square_system = (
                        sq.lu.T,
                        sq.lower,
                        sq.upper,
                        sq.piv,
                        sq.perm,
                        self._blocks,
                        self._c,
                    )
            else:
                self._banded = self._make_banded()
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise SingularLayoutError(
                "the KKT matrix D of this layout is singular: some hard constraints are "
                f"dependent ({exc}). Check for targets at the same instant or too many "
                "targets per segment.",
            ) from exc

    @property
    def method(self) -> str:
        """``"dense inverse"``, ``"banded LU of A"`` (square layouts) or ``"banded LU of D"``."""
        if self._dense_inv is not None:
            return "dense inverse"
        return "banded LU of A" if self._square is not None else "banded LU of D"

    @cached_property
    def _M(self) -> sp.csr_matrix:
        """The layout's cost matrix ``M`` (sparse; built on first use: the compiled kernels
        multiply by its segment blocks instead)."""
        return sp.csr_matrix(self.layout.cost_matrix)

    def _triplets(self) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]:
        """Entries of the scaled ``D`` as coordinate triplets (no duplicates)."""
        N = self.layout.n_control
        m_coo = self._M.tocoo()
        m_coo.data = m_coo.data * (2.0 * self._c)  # tocoo() may share the data array
        a_coo = self._A.tocoo()
        a_coo.data = a_coo.data * self._r[a_coo.row]
        rows = np.concatenate([m_coo.row, N + a_coo.row, a_coo.col])
        cols = np.concatenate([m_coo.col, a_coo.col, N + a_coo.row])
        vals = np.concatenate([m_coo.data, a_coo.data, a_coo.data])
        return rows, cols, vals

    def _make_square_banded(self) -> _Banded:
        """Banded LU of ``RA`` with its rows in segment order (columns stay in order).

        The order: the rows of segment ``l`` that touch it alone, then the joint rows between
        ``l`` and ``l+1`` (a stable sort on the keys the layout recorded with the rows).
        """
        ra = self._A  # the row scaling does not change the order or the band
        lay = self.layout
        key = lay._row_key  # local rows of segment l, then its joint rows
        if self._nb is not None:
            work = _borrow(_SPARE)  # the factors below are views of it: it stays lent
            args = (ra.data, ra.indices, ra.indptr, self._r, key, 2 * lay.k, self._blocks)
            ab_t, perm, inv, lower, upper, piv, info, m_max, a_max, pivots = self._nb.square_factor(
                *args, work
            )
            if info < 0:  # the buffer is too short: a new one of the length needed, lent
                work = _lend(np.empty(-info), _SPARE)
                ab_t, perm, inv, lower, upper, piv, info, m_max, a_max, pivots = (
                    self._nb.square_factor(*args, work)
                )
            del work
            self._block_norms = (2.0 * self._c * m_max, float(a_max))
            return self._checked(ab_t.T, piv, info, lower, upper, perm, inv, pivots)
        perm = np.argsort(key, kind="stable")
        inv = np.empty_like(perm)
        inv[perm] = np.arange(perm.size)
        counts = np.diff(ra.indptr)  # the CSR structure directly: no COO row array
        small = np.int32 if ra.shape[0] * (2 * lay.degree + 8) < 2**31 else np.intp
        j = ra.indices.astype(small, copy=False)
        offset = np.repeat(inv.astype(small), counts)  # each entry's row in the band order
        offset -= j  # row minus column: the band, then the flat index (in place)
        lower = int(max(offset.max(), 0))
        upper = int(max(-offset.min(), 0))
        width = 2 * lower + upper + 1
        offset += lower + upper
        offset += j * small(width)
        data = ra.data * np.repeat(self._r, counts)
        ab_t = _band_buffer(ra.shape[0], width)
        ab_t.reshape(-1)[offset] = data
        del offset, data
        return self._factor(ab_t, lower, upper, perm, inv)

    def _factor(
        self,
        ab_t: NDArray[np.float64],
        lower: int,
        upper: int,
        perm: NDArray[np.intp],
        inv: NDArray[np.intp],
    ) -> _Banded:
        """Banded LU with partial pivoting of the band ``ab_t`` (gbtrf storage, transposed:
        one C-ordered row per column), in place: LAPACK dgbtrf, or the same algorithm compiled
        (:func:`btd_qp._numba_kernels.band_factor`)."""
        if self._nb is not None:
            piv, info = self._nb.band_factor(ab_t, lower, upper)
            lu = ab_t.T
        else:
            lu, piv, info = sla.lapack.dgbtrf(ab_t.T, lower, upper, overwrite_ab=True)
        return self._checked(lu, piv, info, lower, upper, perm, inv)

    @staticmethod
    def _checked(
        lu: NDArray[np.float64],
        piv: NDArray[np.int32],
        info: int,
        lower: int,
        upper: int,
        perm: NDArray[np.intp],
        inv: NDArray[np.intp],
        pivots: tuple[float, float] | None = None,
    ) -> _Banded:
        """The factors, refused (:class:`numpy.linalg.LinAlgError`) at an exactly zero pivot
        (``info``) or one below 1e-13 of the largest (``pivots``: the smallest and largest
        absolute pivot, if known)."""
        if info != 0:
            raise np.linalg.LinAlgError(f"zero pivot at position {info}")
        if pivots is None:
            diag = np.abs(lu[lower + upper])
            pivots = (diag.min(), diag.max())
        if pivots[0] <= 1e-13 * pivots[1]:
            raise np.linalg.LinAlgError("numerically zero pivot")
        return _Banded(perm, inv, lower, upper, lu, piv)

    def _band_solve(
        self, b: _Banded, rhs: NDArray[np.float64], trans: bool = False
    ) -> NDArray[np.float64]:
        """``x`` of ``(PA) x = rhs`` (``trans``: ``(PA)ᵀ x = rhs``) for the factors ``b``;
        ``rhs`` (size, p), C-contiguous, is overwritten (LAPACK dgbtrs or the compiled
        :func:`btd_qp._numba_kernels.band_solve`)."""
        if self._nb is not None:
            self._nb.band_solve(b.lu.T, b.lower, b.upper, b.piv, rhs, trans)
            return rhs
        x, info = sla.lapack.dgbtrs(
            b.lu, b.lower, b.upper, rhs, b.piv, trans=int(trans), overwrite_b=True
        )
        if info != 0:  # pragma: no cover - LAPACK argument error
            raise RuntimeError(f"dgbtrs failed with info={info}")
        return x

    def _make_banded(self) -> _Banded:
        perm = _segment_order(self.layout)
        inv = np.empty_like(perm)
        inv[perm] = np.arange(perm.size)
        rows, cols, vals = self._triplets()
        i, j = inv[rows], inv[cols]
        lower = int(max((i - j).max(), 0))
        upper = int(max((j - i).max(), 0))
        # gbtrf storage, Fortran order: `lower` extra rows on top for the fill-in of partial
        # pivoting. Filled through its C-ordered transpose, one contiguous row per column.
        width = 2 * lower + upper + 1
        ab_t = _band_buffer(self.size, width)
        ab_t.reshape(-1)[j * width + (lower + upper + i - j)] = vals  # no duplicates
        return self._factor(ab_t, lower, upper, perm, inv)

    def solve_scaled(self, top: NDArray[np.float64], bottom: NDArray[np.float64]) -> NDArray:
        """Solve the scaled system for right-hand sides given in *unscaled* units.

        Parameters
        ----------
        top : ndarray, shape (N, p)
            ``q`` (the cost's linear term).
        bottom : ndarray, shape (rows, p)
            Right-hand side of ``A ε = rhs``.

        Returns
        -------
        ndarray, shape (N + rows, p)
            ``[ε; μ]`` with scaled multipliers ``μ``.
        """
        return self._solve_rhs(self.scaled_rhs(top, bottom))

    def _solve_rhs(self, rhs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Solve the scaled system for an already scaled right-hand side (N + rows, p)."""
        if self._dense_inv is not None:
            return self._dense_inv @ rhs
        if self._square is not None:
            sq = self._square
            N = self.layout.n_control
            if self._square_system is not None:
                return self._nb.square_solve(self._square_system, np.ascontiguousarray(rhs))
            eps = self._band_solve(sq, rhs[N:][sq.perm])
            y = self._band_solve(sq, rhs[:N] - self._m2_dot(eps), trans=True)
            out = np.empty_like(rhs)
            out[:N] = eps
            out[N:][sq.perm] = y
            return out
        b = self._banded
        assert b is not None
        x = self._band_solve(b, rhs[b.perm])
        return x[b.inv]

    def _m2_dot(self, eps: NDArray[np.float64]) -> NDArray[np.float64]:
        """``2cM ε`` (a new array): the sparse product, each row's entries summed in column
        order, the order of the compiled kernels' segment blocks (both paths round alike)."""
        out = self._M @ eps
        out *= 2.0 * self._c
        return out

    def _m_norm(self) -> float:
        """Largest absolute row sum of ``2cM`` (from its segment blocks)."""
        blocks = self._blocks
        n1 = blocks.shape[2]
        rows = np.abs(blocks.reshape(-1, n1)) @ np.ones(n1)  # one product: no short-axis sum
        return 2.0 * self._c * float(rows.max(initial=0.0))

    def _ra_dot(self, eps: NDArray[np.float64]) -> NDArray[np.float64]:
        """``RA ε`` (a new array)."""
        out = self._A @ eps
        out *= self._r[:, None]
        return out

    def _ra_t_dot(self, mu: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(RA)ᵀ μ``."""
        return self._A.T @ (self._r[:, None] * mu)

    @cached_property
    def _abs_blocks(self) -> tuple[sp.csr_matrix, sp.spmatrix]:
        """``|2cM|`` and ``|RA|ᵀ`` (for the componentwise scales of solution maps)."""
        return (2.0 * self._c) * abs(self._M), (abs(self._A).multiply(self._r[:, None])).T

    def _norms(self) -> tuple[float, float]:
        """Largest absolute row sums of ``2cM`` and ``(RA)ᵀ`` (normwise scales)."""
        A = self._A
        if self._nb is not None:
            _, a_max = self._nb.block_norms(
                self._blocks, A.data, A.indices, A.indptr, self._r, A.shape[1]
            )
            return self._m_norm(), a_max
        # |A|ᵀ r (the column sums of |RA|): a sparse product on A's structure
        a_abs = sp.csr_matrix((np.abs(A.data), A.indices, A.indptr), shape=A.shape)
        a_cols = a_abs.T @ self._r
        return self._m_norm(), float(a_cols.max(initial=0.0))

    @property
    def matrix(self) -> sp.csr_matrix:
        """The scaled ``D = [[2cM, (RA)ᵀ], [RA, 0]]``, assembled (sparse, a new matrix)."""
        rows, cols, vals = self._triplets()
        return sp.csr_matrix((vals, (rows, cols)), shape=(self.size,) * 2)

    def apply_matrix(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """``D x`` for the scaled ``D``, from its blocks (nothing assembled); x (N + rows, p)."""
        N = self.layout.n_control
        eps, mu = x[:N], x[N:]
        return np.concatenate([self._m2_dot(eps) + self._ra_t_dot(mu), self._ra_dot(eps)])

    def scaled_rhs(self, top: NDArray[np.float64], bottom: NDArray[np.float64]) -> NDArray:
        """``[c·top; R·bottom]``, shape (N + rows, p)."""
        return np.concatenate([self._c * top, self._r[:, None] * bottom])

    def accuracy(
        self, x: _Array, rhs: _Array, *, columns: str = "max", data_scale: float | None = None
    ) -> Accuracy:
        """Relative residuals of ``x`` (scaled solution) for the scaled right-hand side ``rhs``.

        Parameters
        ----------
        x, rhs : ndarray, shape (N + rows, p)
        columns : {"max", "sum"}
            How columns combine: ``"max"`` for ``p`` coordinates of one problem, ``"sum"`` for
            a solution map (the worst case over inputs with ``max |input| = 1``).
        data_scale : float, optional
            With ``columns="max"``: the problem's scale in metres, against which the
            constraint rows are measured (default: ``max |R rhs|``). Never the answer's own
            size, which a numerically singular layout inflates.

        Returns
        -------
        Accuracy
        """
        N = self.layout.n_control
        if columns != "sum":
            if self._nb is not None:
                return self._accuracy_compiled(x, rhs, data_scale)
            return self._accuracy_max(x, rhs, data_scale)[0]
        eps, mu = x[:N], x[N:]
        res_top = self._stationarity_residual(eps, mu, rhs[:N])
        res_bot = self._ra_dot(eps)  # |RAε − rhs|, in place
        res_bot -= rhs[N:]
        np.abs(res_bot, out=res_bot)
        res = np.concatenate([res_top, res_bot])
        # sizes of the stationarity rows' terms, componentwise (the constraint rows are
        # measured against the inputs, below); the bottom block is unused
        abs_m2, abs_ra_t = self._abs_blocks
        size = np.zeros_like(x)
        size[:N] = abs_m2 @ np.abs(eps) + abs_ra_t @ np.abs(mu) + np.abs(rhs[:N])
        # A solution map: column j answers a unit input.
        # The worst case over inputs with max |input| = 1 is the row sum of the
        # column-normalised residuals. Constraint rows are measured against the input
        # alone (conservative: one input may have a large response, another a small one).
        # Inputs on constraint rows are sized in their scaled units (metres); inputs that
        # enter only the cost (a soft target's vector) are unit vectors of 1 m.
        size_in = np.abs(rhs[N:]).max(axis=0, initial=0.0)
        w = 1.0 / np.where(size_in > 0, size_in, 1.0)
        res, size = res * w, size * w
        prow = res[N:].sum(axis=1)
        primal = float(prow.max(initial=0.0))
        pcol = res[N:].max(axis=0, initial=0.0)
        dscale = max(1.0, float(size[:N].sum(axis=1).max(initial=0.0)))
        dual = float(res[:N].sum(axis=1).max(initial=0.0)) / dscale
        dcol = res[:N].max(axis=0, initial=0.0) / np.maximum(size[:N].max(axis=0, initial=0.0), 1.0)
        return _accuracy(primal, dual, prow, pcol, dcol)

    def _stationarity_residual(
        self, eps: NDArray[np.float64], mu: NDArray[np.float64], top: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """``|2cMε + (RA)ᵀμ − top|`` (a new array, (N, p))."""
        res = self._m2_dot(eps)  # in place from here
        res += self._ra_t_dot(mu)
        res -= top
        np.abs(res, out=res)
        return res

    def _accuracy_max(
        self,
        x: _Array,
        rhs: _Array,
        data_scale: float | None,
        bottom: _Array | None = None,
    ) -> tuple[Accuracy, NDArray[np.float64] | None]:
        """:meth:`accuracy` with ``columns="max"`` (numpy) and, given the unscaled ``bottom``
        (rows, p) whose scaled rows are ``rhs[N:]``, the constraint rows' largest unscaled
        residual ``max_c |(Aε − bottom)_{i,c}|`` per row, shape (rows,), from the same
        product ``Aε`` (:meth:`DeformationProblem.residuals`'s numbers)."""
        N = self.layout.n_control
        tiny = np.finfo(float).tiny
        eps, mu = x[:N], x[N:]
        res_top = self._stationarity_residual(eps, mu, rhs[:N])
        a_eps = self._A @ eps
        raw = None
        if bottom is not None:  # column by column: one (rows,) temporary
            raw = np.zeros(a_eps.shape[0])
            diff = np.empty(a_eps.shape[0])
            for c in range(a_eps.shape[1]):
                np.subtract(a_eps[:, c], bottom[:, c], out=diff)
                np.maximum(raw, np.abs(diff, out=diff), out=raw)
        res_bot = a_eps  # |RAε − rhs|, in place (RAε as _ra_dot forms it)
        res_bot *= self._r[:, None]
        res_bot -= rhs[N:]
        np.abs(res_bot, out=res_bot)
        given = float(np.abs(rhs[N:]).max(initial=0.0)) if data_scale is None else data_scale
        pscale = max(given, tiny)
        prow = _row_max(res_bot)
        prow /= pscale
        primal = float(prow.max(initial=0.0))
        pcol = _col_max(res_bot) / pscale
        # stationarity rows, normwise: ‖2cM‖‖ε‖ + ‖(RA)ᵀ‖‖μ‖ + ‖cq‖ (max norms)
        norm_m2, norm_ra_t = self._block_norms
        dscale = max(
            norm_m2 * float(np.abs(eps).max(initial=0.0))
            + norm_ra_t * float(np.abs(mu).max(initial=0.0))
            + float(np.abs(rhs[:N]).max(initial=0.0)),
            tiny,
        )
        dcol = _col_max(res_top) / dscale
        dual = float(dcol.max(initial=0.0))
        return _accuracy(primal, dual, prow, pcol, dcol), raw

    def _accuracy_compiled(
        self, x: NDArray[np.float64], rhs: NDArray[np.float64], data_scale: float | None
    ) -> Accuracy:
        """:meth:`accuracy` with ``columns="max"``, the residuals from the blocks in one
        compiled pass (:func:`btd_qp._numba_kernels.kkt_residuals`); the same reductions."""
        A = self._A
        prow, pcol, tcol, max_eps, max_mu, max_top, finite = self._nb.kkt_residuals(
            self._blocks,
            2.0 * self._c,
            A.data,
            A.indices,
            A.indptr,
            self._r,
            np.ascontiguousarray(x),
            np.ascontiguousarray(rhs),
        )
        N = self.layout.n_control
        given = float(np.abs(rhs[N:]).max(initial=0.0)) if data_scale is None else data_scale
        return self._reduce(prow, pcol, tcol, max_eps, max_mu, max_top, finite, given)

    def _reduce(
        self,
        prow: NDArray[np.float64],
        pcol: NDArray[np.float64],
        tcol: NDArray[np.float64],
        max_eps: float,
        max_mu: float,
        max_top: float,
        finite: bool,
        data_scale: float,
    ) -> Accuracy:
        """The :class:`Accuracy` of the compiled residuals (``columns="max"``): constraint
        rows relative to ``data_scale``, stationarity rows normwise (as :meth:`accuracy`)."""
        if not finite:
            return Accuracy(np.inf, np.inf, np.arange(self.layout.n_rows), np.arange(pcol.size))
        tiny = np.finfo(float).tiny
        pscale = max(data_scale, tiny)
        prow /= pscale
        pcol /= pscale
        norm_m2, norm_ra_t = self._block_norms
        dscale = max(norm_m2 * max_eps + norm_ra_t * max_mu + max_top, tiny)
        dcol = tcol / dscale
        return _accuracy(
            float(prow.max(initial=0.0)), float(dcol.max(initial=0.0)), prow, pcol, dcol
        )

    def solve_checked(
        self, top: _Array, bottom: _Array, *, columns: str = "max", data_scale: float | None = None
    ) -> tuple[_Array, Accuracy]:
        """:meth:`solve_scaled` with one step of iterative refinement when the residual is
        above :data:`ACCURACY_TOL`, and the resulting :class:`Accuracy` (see :meth:`accuracy`)."""
        rhs = self.scaled_rhs(top, bottom)
        x = self._solve_rhs(rhs)
        acc = self.accuracy(x, rhs, columns=columns, data_scale=data_scale)
        return self._refined(x, rhs, acc, columns, data_scale)

    def _refined(
        self, x: _Array, rhs: _Array, acc: Accuracy, columns: str, data_scale: float | None
    ) -> tuple[_Array, Accuracy]:
        """``x`` after one step of iterative refinement when ``acc`` is above the tolerance."""
        # a non-finite x makes a residual NaN or inf (never <=): checked only then
        if not (acc.primal <= ACCURACY_TOL and acc.dual <= ACCURACY_TOL):
            if np.isfinite(x).all():
                x = x + self._solve_rhs(rhs - self.apply_matrix(x))
                acc = self.accuracy(x, rhs, columns=columns, data_scale=data_scale)
            if not np.isfinite(x).all():
                acc = Accuracy(np.inf, np.inf, np.arange(self.layout.n_rows), np.arange(x.shape[1]))
        return x, acc

    def _solve_square_compiled(
        self, problem: DeformationProblem, top: _Array | None, bottom: _Array
    ) -> tuple[_Array, Accuracy, NDArray[np.float64] | None, float | None]:
        """:meth:`solve_checked` of the square shortcut in one compiled pass
        (:func:`btd_qp._numba_kernels.square_solve_checked`): the solve, the residuals and the
        scales at once; also the constraint rows' largest unscaled residual per row, shape
        (rows,), and the problem's cost :meth:`DeformationProblem.cost` of ``ε`` when the
        layout has no soft targets (both ``None`` after a refinement step; the cost ``None``
        with soft targets). ``top`` ``None``: zeros (no soft targets)."""
        system = self._square_system
        assert system is not None and self._nb is not None
        A = self._A
        # no soft targets: a zero top is not read (nor formed: fresh zero pages cost faults)
        given = np.ascontiguousarray(top) if top is not None else _NO_TOP
        try:  # this call's own: off the list until it is done
            work = _SPARE_T.pop()
        except IndexError:
            work = _NO_SPARE
        if work.shape[0] < bottom.size:
            work = np.empty(bottom.size)
        x, prow, pcol, tcol, raw, max_eps, max_mu, max_top, max_rb, finite, cost = (
            self._nb.square_solve_checked(
                system, self._r, given, np.ascontiguousarray(bottom),
                A.data, A.indices, A.indptr, work,
            )
        )  # fmt: skip
        _give_back(_SPARE_T, work)  # nothing returned views it
        scale = self.data_scale(problem, bottom, scaled_max=max_rb)
        acc = self._reduce(prow, pcol, tcol, max_eps, max_mu, max_top, finite, scale)
        if acc.primal <= ACCURACY_TOL and acc.dual <= ACCURACY_TOL:
            # Σ εᵀ M ε over the blocks of segment_cost_blocks: the cost's own blocks (and sum,
            # btd_qp._numba_kernels.block_cost) when no soft target adds to them
            return x, acc, raw, None if self.layout.soft_index.size else cost
        if top is None:
            top = problem.cost_linear()
        x, acc = self._refined(x, self.scaled_rhs(top, bottom), acc, "max", scale)
        return x, acc, None, None

    def data_scale(
        self,
        problem: DeformationProblem,
        rhs: NDArray[np.float64] | None = None,
        *,
        scaled_max: float | None = None,
    ) -> float:
        """The problem's scale [m]: the largest of the scaled right-hand side (``rhs``, the
        problem's :meth:`~DeformationProblem.equality_rhs` unless given; ``scaled_max``: its
        largest scaled entry, if known), the field of vectors (soft targets included) and,
        where the joint rows form ``H = −C Q``, the reference's control points."""
        lay = self.layout
        if scaled_max is None:
            bottom = problem.equality_rhs() if rhs is None else rhs
            scaled_max = float(np.abs(self._r[:, None] * bottom).max(initial=0.0))
        scale = max(scaled_max, _abs_max(problem.vectors))
        if lay.structural.any():
            scale = max(scale, _abs_max(problem.trajectory.control_points))
        return scale

    def solve(self, problem: DeformationProblem, *, check: bool = True) -> tuple[NDArray, NDArray]:
        """Displacements and the paper's multipliers of one problem.

        Parameters
        ----------
        problem : DeformationProblem
        check : bool, keyword-only
            Check the answer's relative residuals against :data:`ACCURACY_TOL` (default).

        Returns
        -------
        eps : ndarray, shape (k, n+1, d)
        lam : ndarray, shape (rows, d)
            Multipliers ``λ`` of ``D X = b`` in the paper's convention.

        Raises
        ------
        SolverFailedError
            The answer misses the constraints or stationarity by more than
            :data:`ACCURACY_TOL` relative to the problem's scale (a numerically singular
            layout); the message names the worst rows.
        """
        eps, mu, _ = self.solve_problem(problem, check=check)
        return eps, self._r[:, None] * mu / self._c

    def solve_problem(
        self, problem: DeformationProblem, *, check: bool = True
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None]:
        """:meth:`solve` with the scaled multipliers ``μ`` (``λ = R μ / c``) and, where the
        check measured them, the constraint rows' largest residual per row (unscaled).

        Returns
        -------
        eps : ndarray, shape (k, n+1, d)
        mu : ndarray, shape (rows, d)
        residual_rows : ndarray, shape (rows,), or None
            ``max_c |(A ε − rhs)_{i,c}|`` (m, m/s) from the check, else ``None``.

        Raises
        ------
        SolverFailedError
            As :meth:`solve`.
        """
        eps, mu, measured = self.solve_measured(problem, check=check)
        return eps, mu, measured.get("residual_rows")

    def solve_measured(
        self, problem: DeformationProblem, *, check: bool = True
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], dict[str, Any]]:
        """:meth:`solve_problem` with what the check measured of the answer on the way.

        Returns
        -------
        eps : ndarray, shape (k, n+1, d)
        mu : ndarray, shape (rows, d)
        measured : dict
            From the check (unless it refined the answer): ``"residual_rows"``, the
            constraint rows' largest residual per row (unscaled, shape (rows,)); from the
            compiled check of the square shortcut without soft targets also ``"cost"``,
            ``problem.cost(eps)`` (the same sum, in the same order). Empty with
            ``check=False``.

        Raises
        ------
        SolverFailedError
            As :meth:`solve`.
        """
        lay = self.layout
        bottom = problem.equality_rhs()
        measured: dict[str, Any] = {}
        if check and self._square_system is not None:
            top = problem.cost_linear() if lay.soft_index.size else None  # None: zeros
        else:
            top = problem.cost_linear()
        if check:
            if self._square_system is not None:
                x, acc, raw, cost = self._solve_square_compiled(problem, top, bottom)
                if raw is not None:
                    measured["residual_rows"] = raw
                if cost is not None:
                    measured["cost"] = cost
            else:  # solve_checked, the scaled right-hand side formed once
                rhs = self.scaled_rhs(top, bottom)
                scale = self.data_scale(problem, scaled_max=_abs_max(rhs[lay.n_control :]))
                x = self._solve_rhs(rhs)
                if self._nb is not None:  # the compiled residuals (no rows measured)
                    acc, raw = self._accuracy_compiled(x, rhs, scale), None
                else:
                    acc, raw = self._accuracy_max(x, rhs, scale, bottom)
                if acc.primal <= ACCURACY_TOL and acc.dual <= ACCURACY_TOL:
                    if raw is not None:
                        measured["residual_rows"] = raw
                else:
                    x, acc = self._refined(x, rhs, acc, "max", scale)
            if acc.worst > ACCURACY_TOL:
                names = [lay.row_label(int(i)) for i in acc.rows[:4]]
                close = lay.closest_targets()
                raise SolverFailedError(
                    "the closed form lost accuracy: relative residual "
                    f"{acc.primal:.2g} in the constraints, {acc.dual:.2g} in stationarity "
                    f"(tolerance {ACCURACY_TOL:g})"
                    + (f", worst at {'; '.join(names)}" if names else "")
                    + (f"; nearly coincident: {' and '.join(close)}" if close else "")
                    + ". The layout is numerically singular — check for nearly coincident "
                    "targets or too many targets in one segment (or make them soft).",
                    method="kkt",
                    status="constraint violation",
                    details={"primal": acc.primal, "dual": acc.dual, "rows": names},
                )
        else:
            x = self.solve_scaled(top, bottom)
        N = lay.n_control
        return x[:N].reshape(lay.k, lay.degree + 1, problem.dim), x[N:], measured

    def target_rhs(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Unscaled right-hand sides ``(top (N, m), bottom (rows, m))`` of unit field vectors.

        Hard targets hit their row of ``A``; soft targets enter ``q = 2 J_sᵀ W v``.
        """
        lay = self.layout
        N, m = lay.n_control, lay.m
        top = np.zeros((N, m))
        bottom = np.zeros((lay.n_rows, m))
        tb = lay.block("target")
        if tb is not None:
            bottom[tb.start + np.arange(lay.hard_index.size), lay.hard_index] = 1.0
        if lay.soft_index.size:
            js = lay.J[lay.soft_index].toarray()
            top[:, lay.soft_index] = 2.0 * js.T * lay.target_weights[lay.soft_index]
        return top, bottom

    def start_rhs(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Unscaled right-hand sides of unit changes of the held start state, (N, r+1) and
        (rows, r+1) (no columns without ``hold_start``)."""
        lay = self.layout
        sb = lay.block("start state")
        count = 0 if sb is None else sb.stop - sb.start
        bottom = np.zeros((lay.n_rows, count))
        if sb is not None:
            bottom[sb.start + np.arange(count), np.arange(count)] = 1.0
        return np.zeros((lay.n_control, count)), bottom

    def structural_rhs(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Unscaled right-hand sides of unit values on the joint rows (``H``), one column per
        joint row."""
        lay = self.layout
        struct = np.flatnonzero(lay.structural)
        bottom = np.zeros((lay.n_rows, struct.size))
        bottom[struct, np.arange(struct.size)] = 1.0
        return np.zeros((lay.n_control, struct.size)), bottom

    def target_map(self) -> NDArray[np.float64]:
        """``G_v`` of ``ε = G_v v + G_Q Q``, shape (N, m): response to the field of vectors."""
        return self.solve_scaled(*self.target_rhs())[: self.layout.n_control]

    def start_map(self) -> NDArray[np.float64]:
        """``G_s`` of ``ε = G_v v + G_s s + G_Q Q``, shape (N, r+1): response to the change
        ``s`` of the held start state (``hold_start = r``; shape (N, 0) without it)."""
        return self.solve_scaled(*self.start_rhs())[: self.layout.n_control]

    def reference_from_structural(self, response: NDArray[np.float64]) -> NDArray[np.float64]:
        """``G_Q = −(response of the joint rows) · C``, shape (N, N), from the (N, joints)
        response to :meth:`structural_rhs`."""
        lay = self.layout
        struct = np.flatnonzero(lay.structural)
        return -np.asarray((lay.A[struct].T @ response.T).T)

    def reference_map(self) -> NDArray[np.float64]:
        """``G_Q`` of ``ε = G_v v + G_Q Q``, shape (N, N): response to the reference's control
        points through ``H = −C Q`` (zero on a curve that satisfies the continuity rows)."""
        response = self.solve_scaled(*self.structural_rhs())[: self.layout.n_control]
        return self.reference_from_structural(response)

    def solution_maps(self) -> tuple[NDArray, NDArray]:
        """``(G_v, G_Q)``: :meth:`target_map` and :meth:`reference_map`."""
        return self.target_map(), self.reference_map()


def _abs_max(a: NDArray[np.float64]) -> float:
    """``max |a|`` (0 for an empty array; NaN propagates) from the largest and the smallest
    entry: no temporary array of ``|a|`` (large ones cost their page faults)."""
    return float(np.maximum(a.max(initial=0.0), 0.0 - a.min(initial=0.0)))


def _row_max(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """``a.max(axis=1, initial=0.0)`` of an (n, p) array with few columns, as p − 1
    element-wise maxima of whole columns (NaN propagates alike)."""
    if a.shape[1] == 0:
        return np.zeros(a.shape[0])
    out = np.maximum(a[:, 0], 0.0)
    for c in range(1, a.shape[1]):
        np.maximum(out, a[:, c], out=out)
    return out


def _col_max(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """``a.max(axis=0, initial=0.0)`` of an (n, p) array with few columns, one strided column
    at a time (numpy's reduction across the rows of a C-ordered array is ~10x slower; NaN
    propagates alike)."""
    out = np.empty(a.shape[1])
    for c in range(a.shape[1]):
        out[c] = a[:, c].max(initial=0.0)
    return out


def _accuracy(
    primal: float,
    dual: float,
    prow: NDArray[np.float64],
    pcol: NDArray[np.float64],
    dcol: NDArray[np.float64],
) -> Accuracy:
    """The :class:`Accuracy` of the relative residuals per constraint row (``prow``) and per
    column (``pcol``, ``dcol``): the rows and columns above the tolerance, worst first."""
    bad_rows = np.flatnonzero(prow > ACCURACY_TOL)
    bad_rows = bad_rows[np.argsort(-prow[bad_rows], kind="stable")]
    col_err = np.maximum(pcol, dcol)
    bad_cols = np.flatnonzero(col_err > ACCURACY_TOL)
    bad_cols = bad_cols[np.argsort(-col_err[bad_cols], kind="stable")]
    return Accuracy(primal, dual, bad_rows, bad_cols)


def kkt_blocks(problem: DeformationProblem) -> dict[str, NDArray[np.float64]]:
    """The paper's ``D`` and ``b`` with their blocks, unscaled, for teaching and checks.

    Returns
    -------
    dict
        ``"D"`` (q×q), ``"b"`` (q×d), and the blocks ``"D11"`` (= 2M, plus the soft-target
        penalty and the layout's smoothness/extra costs), ``"D21"`` (targets, eq. 9), ``"D31"``
        (end velocities, eq. 8, the pins and the held start state),
        ``"D41"`` (joints, eqs. 6–7, rows interleaved C0/C1), ``"v"``, ``"H"``. With ``n = 2``
        and one hard target per segment, ``q = 6k`` per coordinate.
    """
    lay = problem.layout
    A = lay.A.toarray()
    rhs = problem.equality_rhs().copy()  # the blocks returned are the caller's to change
    D11 = 2.0 * lay.cost_matrix.toarray()
    D = np.block([[D11, A.T], [A, np.zeros((A.shape[0], A.shape[0]))]])
    b = np.concatenate([problem.cost_linear(), rhs])
    out: dict[str, NDArray[np.float64]] = {"D": D, "b": b, "D11": D11}
    names = {"target": "D21", "joints": "D41"}
    end_rows = [
        blk
        for blk in lay.blocks
        if blk.kind in ("start velocity", "end velocity", "pin start", "pin end", "start state")
    ]
    for blk in lay.blocks:
        if blk.kind in names:
            out[names[blk.kind]] = A[blk.start : blk.stop]
    if end_rows:
        out["D31"] = np.concatenate([A[blk.start : blk.stop] for blk in end_rows])
    else:
        out["D31"] = np.zeros((0, lay.n_control))
    tb = next((blk for blk in lay.blocks if blk.kind == "target"), None)
    out["v"] = rhs[tb.start : tb.stop] if tb else np.zeros((0, problem.dim))
    out["H"] = rhs[lay.structural]
    return out
