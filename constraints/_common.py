"""Shared machinery of the built-in plugins: block maps, norm balls, dense sampling.

Everything here is built on the public maps of :class:`~btd_qp.plugin.FormulationContext`
(``control_points()``, ``hodograph()``, ``points()``, ``target_residual()``), so a third-party
plugin can do the same. Two conventions matter for the compiled (re-solvable) path:

* the *shapes* of every matrix depend only on the layout and the plugin's parameters;
* rows whose coefficients depend on the reference (directions, normals) are built with
  :func:`weighted_rows`, which keeps explicit zeros, so their sparsity pattern does not
  change when a coefficient happens to be exactly zero.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache
from typing import Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from btd_qp.bernstein import bernstein_basis
from btd_qp.exceptions import InvalidInputError
from btd_qp.plugin import (
    AffineMap,
    LinearRows,
    SecondOrderCones,
    as_float_array,
    block_diagonal,
    positive,
    show,
)
from btd_qp.trajectory import PiecewiseBezier

__all__ = [
    "SAFETY",
    "BallForm",
    "BlockMapCache",
    "block_map",
    "blossom_restriction",
    "check_int",
    "check_norm",
    "norm_ball",
    "segment_values",
    "weighted_rows",
]

# Relative tightening of the bounds handed to solvers: interior-point solvers satisfy
# constraints to ~1e-8 relative, so a bound tightened by 1e-6 is still met by the true
# quantity on the returned point.
SAFETY = 1e-6

BallForm = Literal["2", "inf", "polygon"]


def check_norm(norm: object) -> Literal[2, "inf"]:
    """Validate a ``norm`` argument: ``2`` (Euclidean, conic) or ``"inf"`` (box, linear)."""
    if isinstance(norm, str) and norm.lower() in ("inf", "infinity", "max"):
        return "inf"
    if norm == 2 and not isinstance(norm, bool):
        return 2
    if isinstance(norm, float) and np.isinf(norm):
        return "inf"
    raise InvalidInputError(f"norm must be 2 or 'inf', got {norm!r}")


def check_int(value: object, name: str, minimum: int) -> int:
    """Validate an integer parameter ``≥ minimum`` (booleans are refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise InvalidInputError(f"{name} must be an integer >= {minimum}, got {show(value)}")
    return int(value)


def check_fraction(value: object, name: str) -> float:
    """Validate a fraction in ``(0, 1]``."""
    f = positive(value, name)
    if f > 1.0:
        raise InvalidInputError(f"{name} must be in (0, 1], got {show(value)}")
    return f


def check_indices(indices: ArrayLike | None, name: str = "indices") -> NDArray[np.intp] | None:
    """Validate an optional list of target indices (non-negative, unique integers)."""
    if indices is None:
        return None
    arr = np.atleast_1d(np.asarray(indices))
    if arr.ndim != 1 or arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
        raise InvalidInputError(
            f"{name} must be a non-empty 1-D sequence of integers, got {indices!r}"
        )
    if (arr < 0).any() or np.unique(arr).size != arr.size:
        raise InvalidInputError(f"{name} must be unique non-negative integers, got {arr.tolist()}")
    return arr.astype(np.intp)


def resolve_indices(indices: NDArray[np.intp] | None, m: int, owner: str) -> NDArray[np.intp]:
    """Target indices an instance applies to, checked against the number of targets ``m``."""
    if indices is None:
        return np.arange(m)
    if indices.size and int(indices.max()) >= m:
        raise InvalidInputError(
            f"{owner} refers to target {int(indices.max())} but the problem has {m} targets"
        )
    return indices


def block_map(ctx_control_points: AffineMap, blocks: NDArray[np.float64]) -> AffineMap:
    """Apply one constant matrix per segment to the deformed control points.

    Parameters
    ----------
    ctx_control_points : AffineMap, shape (k, n+1, d)
        ``ctx.control_points()``.
    blocks : ndarray, shape (k, r, n+1)
        ``blocks[l]`` maps the control points of segment ``l`` to ``r`` derived points
        (e.g. hodograph or sub-segment control points), the same for every coordinate.

    Returns
    -------
    AffineMap, shape (k, r, d)
    """
    k, r, _ = blocks.shape
    d = ctx_control_points.shape[-1]
    lifted = sp.kron(block_diagonal(blocks), sp.identity(d), format="csr")
    return AffineMap(
        sp.csr_matrix(lifted @ ctx_control_points.matrix),
        lifted @ ctx_control_points.offset,
        (k, r, d),
    )


class BlockMapCache:
    """Per-plugin cache of :func:`block_map` results for repeated calls on one layout.

    The lifted matrix ``(B ⊗ I_d)`` depends only on the layout (``key``); its product with
    ``ctx.control_points().matrix`` is reused while the context hands out the same matrix
    object (the compiled path's cached context does). Only the offset is recomputed.
    """

    _LIMIT = 16

    def __init__(self) -> None:
        self._store: dict[tuple, list] = {}

    def _entry(self, cp: AffineMap, key: tuple, make_blocks: Callable[[], NDArray]) -> list:
        """``[blocks, lifted, source, composed]`` for ``key``, ``composed = lifted @
        cp.matrix`` made again only when ``cp.matrix`` is another object than ``source``."""
        d = cp.shape[-1]
        entry = self._store.get((key, d))
        if entry is None:
            if len(self._store) >= self._LIMIT:
                self._store.clear()
            blocks = np.ascontiguousarray(make_blocks(), dtype=np.float64)
            lifted = sp.kron(block_diagonal(blocks), sp.identity(d), format="csr")
            entry = [blocks, lifted, None, None]
            self._store[(key, d)] = entry
        if entry[2] is not cp.matrix:
            entry[2], entry[3] = cp.matrix, sp.csr_matrix(entry[1] @ cp.matrix)
        return entry

    def matrix(
        self, cp: AffineMap, key: tuple, make_blocks: Callable[[], NDArray]
    ) -> tuple[NDArray[np.float64], sp.csr_matrix]:
        """The blocks and the matrix of :meth:`apply` (without its offset)."""
        entry = self._entry(cp, key, make_blocks)
        return entry[0], entry[3]

    def apply(self, cp: AffineMap, key: tuple, make_blocks: Callable[[], NDArray]) -> AffineMap:
        """``block_map(cp, make_blocks())``, cached under ``key`` (which must fix the blocks)."""
        d = cp.shape[-1]
        blocks, _, _, composed = self._entry(cp, key, make_blocks)
        # the offset (B ⊗ I_d) o as one batched product B_l O_l per segment (no sparse
        # dispatch; equal to ``lifted @ cp.offset``, tests/test_update_terms.py)
        L, rows, cols = blocks.shape
        offset = np.matmul(blocks, cp.offset.reshape(L, cols, d)).ravel()
        return AffineMap(composed, offset, (L, rows, d))


def weighted_rows(
    amap: AffineMap, weights: NDArray[np.float64]
) -> tuple[sp.csr_matrix, NDArray[np.float64]]:
    """Rows ``Σ_c W[s, p, c] · value[p, c]`` of an affine map of points.

    Parameters
    ----------
    amap : AffineMap, shape (p, d) (any leading shape is flattened to ``p`` points)
    weights : ndarray, shape (s, p, d)
        One weight vector per output row set ``s`` and point ``p`` (directions, normals).

    Returns
    -------
    matrix : csr_matrix, shape (s·p, n_vars)
        Row ``s·p_count + p``. Explicit zeros are kept: the sparsity pattern depends only on
        the pattern of ``amap``, not on the values of ``weights``.
    offset : ndarray, shape (s·p,)
    """
    d = amap.shape[-1]
    npts = int(np.prod(amap.shape[:-1]))
    w = np.asarray(weights, dtype=np.float64).reshape(-1, npts, d)
    s = w.shape[0]
    coo = amap.matrix.tocoo()
    point, coord = np.divmod(coo.row, d)
    data = (w[:, point, coord] * coo.data[None, :]).ravel()
    rows = (np.arange(s)[:, None] * npts + point[None, :]).ravel()
    cols = np.broadcast_to(coo.col, (s, coo.col.size)).ravel()
    matrix = sp.csr_matrix((data, (rows, cols)), shape=(s * npts, amap.matrix.shape[1]))
    offset = np.einsum("spc,pc->sp", w, amap.offset.reshape(npts, d)).ravel()
    return matrix, offset


def polygon_normals(sides: int) -> NDArray[np.float64]:
    """Unit outward normals of a regular ``sides``-gon, shape (sides, 2)."""
    ang = 2.0 * np.pi * np.arange(sides) / sides
    return np.c_[np.cos(ang), np.sin(ang)]


def norm_ball(
    amap: AffineMap,
    radius: ArrayLike,
    form: BallForm,
    name: str,
    sides: int = 8,
) -> tuple[list[LinearRows], list[SecondOrderCones]]:
    """Constrain every point of ``amap`` to a ball: ``||value[p]|| ≤ radius[p]``.

    Parameters
    ----------
    amap : AffineMap, shape (p, q) (leading axes are flattened)
    radius : float or array_like, shape (p,)
        Radii [units of the map], ``> 0``.
    form : {"2", "inf", "polygon"}
        ``"2"``: the Euclidean ball, one second-order cone per point (exact, conic).
        ``"inf"``: the box ``|value[p, c]| ≤ radius[p]`` (the ∞-norm ball, linear).
        ``"polygon"``: a linear *inner* approximation of the Euclidean ball — for ``q = 2`` the
        regular ``sides``-gon inscribed in the circle (``n_jᵀ w ≤ r cos(π/sides)``: its vertices
        lie on the circle, so every point of it has ``||w||₂ ≤ r``); for other ``q`` the cube
        ``|w_c| ≤ r/√q``. Sound (never admits ``||w||₂ > r``) and conservative.
    name : str
        Name given to the rows/cones.

    Returns
    -------
    (inequalities, cones)
    """
    q = amap.shape[-1]
    p = int(np.prod(amap.shape[:-1]))
    M = sp.csr_matrix(amap.matrix)
    off = amap.offset
    n = M.shape[1]
    # the matrices, which depend only on the map's matrix; the vectors by norm_ball_update
    if form == "2":
        cone = SecondOrderCones(M, off, sp.csr_matrix((p, n)), np.zeros(p), dim=q, name=name)
        return norm_ball_update([], [cone], off, q, radius, form)
    if form == "inf" or (form == "polygon" and q != 2):
        mat = sp.vstack([M, -M], format="csr")
    elif form == "polygon":
        weights = np.broadcast_to(polygon_normals(sides)[:, None, :], (sides, p, 2))
        mat, _ = weighted_rows(AffineMap(M, off, (p, 2)), weights)
    else:
        raise InvalidInputError(f"unknown ball form {form!r}")
    rows = LinearRows(mat, np.zeros(mat.shape[0]), name=name)
    return norm_ball_update([rows], [], off, q, radius, form, sides)


def norm_ball_update(
    inequalities: list[LinearRows],
    cones: list[SecondOrderCones],
    offset: NDArray[np.float64],
    q: int,
    radius: ArrayLike,
    form: BallForm,
    sides: int = 8,
    *,
    owned: bool = False,
) -> tuple[list[LinearRows], list[SecondOrderCones]]:
    """:func:`norm_ball` for a new offset and radius, on the matrices it returned before.

    The matrices of :func:`norm_ball` depend only on the map's matrix. For the same matrix,
    a new ``offset`` (the map's, shape (p·q,)) and ``radius`` (float or shape (p,)), this
    returns what :func:`norm_ball` would, with the *same* matrix objects as
    ``inequalities``/``cones`` (its earlier answer for ``form``): only vectors are computed.
    ``owned``: ``offset`` is the caller's new array, taken as the cones' ``g`` (no copy).
    """
    p = offset.size // q
    r = radius  # the built-ins' radii per point as they are (no broadcast view)
    own = False  # whether r is a new array of this call's own
    if isinstance(r, (float, int)) and not isinstance(r, bool):
        r, own = np.full(p, float(r)), True  # a scalar radius (what the bounds give)
    elif not (isinstance(r, np.ndarray) and r.dtype == np.float64 and r.shape == (p,)):
        r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (p,))
    if form == "2":
        (cone,) = cones
        e = r if own else r.copy()
        g = offset if owned else offset.copy()
        new = SecondOrderCones(cone.F, g, cone.c, e, cone.dim, cone.name)
        return [], [new]
    (rows,) = inequalities
    if form == "inf" or (form == "polygon" and q != 2):
        rr = np.repeat(r, q) / (np.sqrt(q) if form == "polygon" else 1.0)
        return [LinearRows(rows.matrix, np.r_[rr - offset, rr + offset], rows.name)], []
    if form == "polygon":
        proj = np.einsum("sc,pc->sp", polygon_normals(sides), offset.reshape(p, 2)).ravel()
        rhs = np.tile(r * np.cos(np.pi / sides), sides) - proj
        return [LinearRows(rows.matrix, rhs, rows.name)], []
    raise InvalidInputError(f"unknown ball form {form!r}")


def segment_values(traj: PiecewiseBezier, order: int, num: int) -> NDArray[np.float64]:
    """The ``order``-th time derivative on every segment at ``num`` uniform ``u`` in [0, 1].

    Each segment is evaluated from its own control points, so both one-sided values at every
    joint are included (a bound must hold on both sides of a joint).

    Returns
    -------
    ndarray, shape (k, num, d) [units/s^order]
    """
    hod = traj.derivative(order) if order else traj
    u = np.linspace(0.0, 1.0, int(num))
    basis = bernstein_basis(hod.degree, u)  # (num, deg+1)
    return np.einsum("ui,lid->lud", basis, hod.control_points)


@lru_cache(maxsize=128)
def _restriction(n: int, a: float, b: float) -> NDArray[np.float64]:
    # Blossom of the degree-n Bézier segment: the i-th control point of its restriction to
    # [a, b] is blossom(a, …, a (n−i times), b, …, b (i times)), a de Casteljau sweep with the
    # parameters changing from level to level.
    out = np.empty((n + 1, n + 1))
    for i in range(n + 1):
        pts = np.eye(n + 1)
        for t in [a] * (n - i) + [b] * i:
            pts = (1.0 - t) * pts[:-1] + t * pts[1:]
        out[i] = pts[0]
    out.setflags(write=False)
    return out


def blossom_restriction(n: int, a: float, b: float) -> NDArray[np.float64]:
    """Control points of a degree-``n`` segment restricted to ``u ∈ [a, b]``.

    ``R @ Q`` (``R`` of shape (n+1, n+1)) are the control points, on ``[0, 1]``, of the same
    curve piece ``α(a + (b − a) s)``; exact (polynomial identity, via the blossom).
    """
    return _restriction(int(n), float(a), float(b))


def as_points(value: ArrayLike, name: str, dim: int | None = None) -> NDArray[np.float64]:
    """``(p, d)`` array of finite points (a single point of shape (d,) is accepted)."""
    arr = as_float_array(value, name, ndim=(1, 2))
    arr = np.atleast_2d(arr)
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise InvalidInputError(f"{name} must hold at least one point, got shape {arr.shape}")
    if dim is not None and arr.shape[1] != dim:
        raise InvalidInputError(f"{name} must have {dim} columns, got shape {arr.shape}")
    return arr


def as_radii(value: ArrayLike, name: str, count: int, *, allow_zero: bool = False) -> NDArray:
    """``(count,)`` array of finite positive radii (a scalar is broadcast)."""
    arr = as_float_array(value, name, ndim=(0, 1))
    if arr.ndim == 0:
        positive(float(arr), name, allow_zero=allow_zero)
        return np.full(count, float(arr))
    if arr.shape != (count,):
        raise InvalidInputError(
            f"{name} must be a scalar or have shape ({count},), got {arr.shape}"
        )
    if (arr < 0).any() or (not allow_zero and (arr == 0).any()):
        raise InvalidInputError(f"{name} must be {'non-negative' if allow_zero else 'positive'}")
    return arr.copy()
