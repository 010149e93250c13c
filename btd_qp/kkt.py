"""The closed form: the paper's linear system ``D X = b`` (section III).

``D = [[2M, Aᵀ], [A, 0]]``, ``X = [ε; λ]``, ``b = [q; v; 0; H]`` (``q = 0`` without soft
targets). ``D`` is nonsingular exactly when ``A`` has full row rank, ``M`` being positive
definite. Internally the system is scaled so that results do not depend on the time unit
(docs/design.md, fact 5) and, for large ``k``, reordered segment by segment into a banded matrix
whose LU factorisation costs O(k) (fact 6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from .exceptions import SingularLayoutError
from .problem import DeformationLayout, DeformationProblem

__all__ = ["KKTSystem", "kkt_blocks"]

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


class KKTSystem:
    """The scaled KKT matrix of a layout, factorised once, solved for many right-hand sides.

    Parameters
    ----------
    layout : DeformationLayout

    Notes
    -----
    Scaling: the cost is multiplied by ``c = 1/mean(h)`` and every row of ``A`` by
    ``r_i = 1/max|A_i|``. The scaled system ``[[2cM, (RA)ᵀ], [RA, 0]] [ε; μ] = [cq; R rhs]``
    has the same ``ε``, and the paper's multipliers are ``λ = R μ / c``.
    """

    def __init__(self, layout: DeformationLayout) -> None:
        self.layout = layout
        c = layout.cost_scale
        r = layout.row_scale
        self._c = c
        self._r = r
        self.size = layout.n_control + layout.n_rows
        # entries of the scaled D = [[2cM, (RA)ᵀ], [RA, 0]] as coordinate triplets
        m_coo = layout.cost_matrix.tocoo()
        a_coo = layout.A.tocoo()
        a_val = r[a_coo.row] * a_coo.data
        N = layout.n_control
        self._rows = np.concatenate([m_coo.row, N + a_coo.row, a_coo.col])
        self._cols = np.concatenate([m_coo.col, a_coo.col, N + a_coo.row])
        self._vals = np.concatenate([2.0 * c * m_coo.data, a_val, a_val])
        self._dense_inv: NDArray[np.float64] | None = None
        self._banded: _Banded | None = None
        try:
            if self.size <= _DENSE_LIMIT:
                # Small layouts keep the explicit (scaled) inverse, as the paper precomputes
                # D⁻¹ offline: a solve is then one GEMV/GEMM, which stays fast even when the
                # BLAS thread pool is contended (LAPACK getrs is not, for tiny systems).
                dense = np.zeros((self.size, self.size))
                dense[self._rows, self._cols] = self._vals
                lu = sla.lu_factor(dense, check_finite=False)
                piv = np.abs(np.diag(lu[0]))
                if piv.min() <= 1e-13 * piv.max():
                    raise np.linalg.LinAlgError("singular")
                self._dense_inv = sla.lu_solve(lu, np.eye(self.size), check_finite=False)
            else:
                self._banded = self._make_banded()
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise SingularLayoutError(
                "the KKT matrix D of this layout is singular: some hard constraints are "
                f"dependent ({exc}). Check for targets at the same instant or too many "
                "targets per segment.",
            ) from exc

    def _make_banded(self) -> _Banded:
        perm = _segment_order(self.layout)
        inv = np.empty_like(perm)
        inv[perm] = np.arange(perm.size)
        i, j = inv[self._rows], inv[self._cols]
        lower = int(max((i - j).max(), 0))
        upper = int(max((j - i).max(), 0))
        # gbtrf storage, Fortran order: `lower` extra rows on top for the fill-in of partial
        # pivoting. Filled through its C-ordered transpose, one contiguous row per column.
        width = 2 * lower + upper + 1
        ab_t = np.zeros((self.size, width))
        ab_t.reshape(-1)[j * width + (lower + upper + i - j)] = self._vals  # no duplicates
        ab = ab_t.T
        lu, piv, info = sla.lapack.dgbtrf(ab, lower, upper, overwrite_ab=True)
        if info != 0:
            raise np.linalg.LinAlgError(f"zero pivot at position {info}")
        diag = np.abs(lu[lower + upper])
        if diag.min() <= 1e-13 * diag.max():
            raise np.linalg.LinAlgError("numerically zero pivot")
        return _Banded(perm, inv, lower, upper, lu, piv)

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
        rhs = np.concatenate([self._c * top, self._r[:, None] * bottom])
        if self._dense_inv is not None:
            return self._dense_inv @ rhs
        b = self._banded
        assert b is not None
        x, info = sla.lapack.dgbtrs(b.lu, b.lower, b.upper, rhs[b.perm], b.piv)
        if info != 0:  # pragma: no cover - LAPACK argument error
            raise RuntimeError(f"dgbtrs failed with info={info}")
        return x[b.inv]

    def solve(self, problem: DeformationProblem) -> tuple[NDArray, NDArray]:
        """Displacements and the paper's multipliers of one problem.

        Returns
        -------
        eps : ndarray, shape (k, n+1, d)
        lam : ndarray, shape (rows, d)
            Multipliers ``λ`` of ``D X = b`` in the paper's convention.
        """
        lay = self.layout
        x = self.solve_scaled(problem.cost_linear(), problem.equality_rhs())
        N = lay.n_control
        eps = x[:N].reshape(lay.k, lay.degree + 1, problem.dim)
        lam = self._r[:, None] * x[N:] / self._c
        return eps, lam

    def target_map(self) -> NDArray[np.float64]:
        """``G_v`` of ``ε = G_v v + G_Q Q``, shape (N, m): response to the field of vectors.

        Hard targets hit their row of ``A``; soft targets enter ``q = 2 J_sᵀ W v``.
        """
        lay = self.layout
        N, m = lay.n_control, lay.m
        top = np.zeros((N, m))
        bottom = np.zeros((lay.n_rows, m))
        tb = next((b for b in lay.blocks if b.kind == "target"), None)
        if tb is not None:
            bottom[tb.start + np.arange(lay.hard_index.size), lay.hard_index] = 1.0
        if lay.soft_index.size:
            js = lay.J[lay.soft_index].toarray()
            top[:, lay.soft_index] = 2.0 * js.T * lay.target_weights[lay.soft_index]
        return self.solve_scaled(top, bottom)[:N]

    def start_map(self) -> NDArray[np.float64]:
        """``G_s`` of ``ε = G_v v + G_s s + G_Q Q``, shape (N, r+1): response to the change
        ``s`` of the held start state (``hold_start = r``; shape (N, 0) without it)."""
        lay = self.layout
        N = lay.n_control
        sb = lay.block("start state")
        count = 0 if sb is None else sb.stop - sb.start
        bottom = np.zeros((lay.n_rows, count))
        if sb is not None:
            bottom[sb.start + np.arange(count), np.arange(count)] = 1.0
        return self.solve_scaled(np.zeros((N, count)), bottom)[:N]

    def reference_map(self) -> NDArray[np.float64]:
        """``G_Q`` of ``ε = G_v v + G_Q Q``, shape (N, N): response to the reference's control
        points through ``H = −C Q`` (zero on a curve that satisfies the continuity rows)."""
        lay = self.layout
        N = lay.n_control
        struct = np.flatnonzero(lay.structural)
        # solve for the structural rows' unit vectors only, then apply −C: fewer columns
        bottom = np.zeros((lay.n_rows, struct.size))
        bottom[struct, np.arange(struct.size)] = 1.0
        response = self.solve_scaled(np.zeros((N, struct.size)), bottom)[:N]
        return -np.asarray((lay.A[struct].T @ response.T).T)

    def solution_maps(self) -> tuple[NDArray, NDArray]:
        """``(G_v, G_Q)``: :meth:`target_map` and :meth:`reference_map`."""
        return self.target_map(), self.reference_map()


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
    rhs = problem.equality_rhs()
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
