"""The BTD problem (paper, section III, eqs. 4–12) as matrices.

Unknowns are the control-point displacements ``ε`` of shape ``(k, n+1, d)``. Per coordinate
they form a vector of length ``N = k(n+1)`` ordered segment by segment; all ``d``
coordinates share the same matrices, so right-hand sides carry ``d`` columns.

Two objects:

* :class:`DeformationLayout` — everything the KKT matrix ``D`` depends on: degree,
  breakpoints, target times, options (docs/design.md, fact 4). It does not know control points
  or target positions, so it can be reused (the paper's offline ``D⁻¹``).
* :class:`DeformationProblem` — a layout plus a reference trajectory and targets.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from math import comb
from typing import Any, Unpack

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ._accel import band_kernels
from ._validation import as_float_array, strictly_increasing
from .bernstein import bernstein_basis, bernstein_gram, derivative_matrix, hodograph_gram
from .exceptions import ConfigurationError, InvalidInputError, SingularLayoutError
from .options import Continuity, EndVelocity, LayoutKeywords, LayoutOptions
from .trajectory import PiecewiseBezier

__all__ = [
    "Continuity",
    "DeformationLayout",
    "DeformationProblem",
    "EndVelocity",
    "LayoutOptions",
    "gram_matrix",
    "options_with_plugins",
]

# Two hard targets closer than this fraction of their segment's duration are "the same
# instant" (their rows would make D numerically singular).
_SAME_INSTANT = 1e-9
# Dense rank checks of A are cheap up to this many unknowns per coordinate.
_DENSE_RANK_LIMIT = 160  # larger layouts: the banded LU reports zero or tiny pivots


_DERIVATIVE_NAMES = {0: "position", 1: "velocity", 2: "acceleration", 3: "jerk"}


def block_diagonal(blocks: NDArray[np.float64]) -> sp.csr_matrix:
    """Sparse block-diagonal matrix from a stack of equal blocks, shape (k, a, b) -> (ka, kb)."""
    k, a, b = blocks.shape
    # CSR directly: row i of block l holds columns l·b … l·b+b−1 (no COO conversion), with
    # the index type scipy would convert to (int32 while it fits: no conversion pass)
    index = np.int32 if k * a * b < 2**31 and k * b < 2**31 else np.int64
    base_c = np.arange(k, dtype=index)[:, None, None] * index(b) + np.arange(b, dtype=index)
    indices = np.broadcast_to(base_c, blocks.shape).ravel()
    indptr = np.arange(k * a + 1, dtype=index) * index(b)
    return sp.csr_matrix(
        (np.ascontiguousarray(blocks).ravel(), indices, indptr), shape=(k * a, k * b)
    )


def _column_abs_max(a: NDArray[np.float64], out: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.abs(a).max(axis=1)`` of an (m, c) array with few columns into ``out``, as
    element-wise maxima of whole columns (a reduction along the short axis is ~10x slower)."""
    if a.shape[1] == 0:
        out[:] = 0.0
        return out
    np.abs(a[:, 0], out=out)
    for c in range(1, a.shape[1]):
        np.maximum(out, np.abs(a[:, c]), out=out)
    return out


def _bernstein_columns(n: int, u: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`~btd_qp.bernstein.bernstein_basis` of a 1-D ``u``, shape (m, n+1), with the
    powers of ``u`` and ``1 − u`` formed by repeated products (no ``pow``: 5x faster for
    many points; equal to 1e-15 relative, ``tests/test_fast_assembly.py``)."""
    v = 1.0 - u
    out = np.empty((u.shape[0], n + 1))
    out[:, 0] = 1.0
    for i in range(1, n + 1):  # column i: u^i
        np.multiply(out[:, i - 1], u, out=out[:, i])
    power_v = np.ones_like(u)
    for i in range(n - 1, -1, -1):  # times C(n, i) (1 − u)^(n − i), right to left
        power_v *= v
        out[:, i] *= power_v
        if 0 < i < n:
            out[:, i] *= float(comb(n, i))
    return out


def gram_matrix(degree: int, durations: NDArray[np.float64]) -> sp.csr_matrix:
    """Block-diagonal Gram matrix of all segments (eq. 11), shape (N, N)."""
    unit = bernstein_gram(degree, 1.0)
    return block_diagonal(durations[:, None, None] * unit[None])


@dataclass(frozen=True)
class _RowBlock:
    """Rows of ``A`` of one kind (for labels, the paper's block structure and diagnostics)."""

    kind: str  # "target", "start velocity", "end velocity", "pin start", "C0", "C1"
    start: int
    stop: int


def effective_weights(
    problem_m: int, constraints: Sequence[Any], base: NDArray[np.float64] | None
) -> NDArray[np.float64] | None:
    """Target weights after the plugins that relax targets (element-wise minimum)."""
    weights = None if base is None else np.array(base, dtype=np.float64)
    for c in constraints:
        w = c.target_weights(problem_m)
        if w is None:
            continue
        w = np.broadcast_to(np.asarray(w, dtype=np.float64), (problem_m,))
        if not (np.isnan(w).sum() == 0 and (w >= 0).all()):
            raise InvalidInputError(
                f"plugin {c.name} returned target weights that are not all ≥ 0 (inf: hard)"
            )
        weights = w.copy() if weights is None else np.minimum(weights, w)
    return weights


def options_with_plugins(
    options: LayoutOptions, m: int, constraints: Sequence[Any]
) -> LayoutOptions:
    """``options`` with what constraint plugins ask of the layout.

    Target weights: the element-wise minimum of ``options.target_weights`` and every plugin's
    ``target_weights(m)`` (a released target stays released). Layout options: each plugin's
    ``layout_options()`` (e.g. the cost of :class:`~btd_qp.constraints.SmoothnessCost`),
    folded in by :meth:`LayoutOptions.with_plugin_options`.
    """
    base = None
    if options.target_weights is not None:
        given = np.asarray(options.target_weights, dtype=np.float64)
        if given.ndim == 1 and given.shape[0] != m:
            raise InvalidInputError(
                f"target_weights has {given.shape[0]} entries but there are {m} targets"
            )
        base = np.broadcast_to(given, (m,))
    weights = effective_weights(m, constraints, base)
    if weights is not None and (base is None or not np.array_equal(weights, base)):
        options = options.replace(target_weights=weights)
    for plugin in constraints:
        hook = getattr(plugin, "layout_options", None)
        updates = hook() if callable(hook) else None
        if updates:
            options = options.with_plugin_options(updates, getattr(plugin, "name", repr(plugin)))
    return options


class DeformationLayout:
    """The fixed part of a BTD problem: what the KKT matrix ``D`` depends on.

    Parameters
    ----------
    breakpoints : array_like, shape (k+1,)
        Strictly increasing segment boundary times [s].
    target_times : array_like, shape (m,)
        Instants ``t_j`` of the target points, inside ``[τ_0, τ_k]`` [s]. A target at a
        joint belongs to the later segment. Any number per segment, including none.
    degree : int
        Degree ``n ≥ 1`` of every segment (the paper: 2).
    options : LayoutOptions, optional, keyword-only
        The layout options (:class:`~btd_qp.options.LayoutOptions`): ``continuity``,
        ``fix_end_velocity``, ``pin_start``, ``pin_end``, ``hold_start``, ``target_weights``
        / ``soft_weight``, ``smoothness``, ``extra_cost``.
    **keywords
        The same options as keywords (not together with ``options``). In short:
        ``continuity="time"`` (default) imposes C1 in time at joints,
        ``(n/h_l)(ε_n − ε_{n−1})^(l) − (n/h_{l+1})(ε_1 − ε_0)^(l+1) = H₁``; ``"parametric"`` is
        the paper's literal eq. (7) (docs/design.md, fact 2). ``fix_end_velocity`` preserves
        the start and/or end velocity (eq. 8). ``pin_start`` keeps the start position
        (docs/design.md, fact 7); do not combine it with a hard target at ``τ_0``, which
        already pins it. ``target_weights``: ``inf`` hard (eq. 9), finite ``w > 0`` soft
        (``w ||S_ε(α(t_j)) − T_j||²`` [1/s] added to the cost, eq. 4), ``0`` released.

    Raises
    ------
    InvalidInputError
        Malformed arrays, targets outside the horizon, negative weights.
    ConfigurationError
        Unknown or contradictory options.
    SingularLayoutError
        Hard constraints that are linearly dependent (``D`` singular), naming them.
    """

    def __init__(
        self,
        breakpoints: ArrayLike,
        target_times: ArrayLike,
        degree: int = 2,
        *,
        options: LayoutOptions | None = None,
        **keywords: Unpack[LayoutKeywords],
    ) -> None:
        opts = LayoutOptions.resolve(options, keywords)
        bp = as_float_array(breakpoints, "breakpoints", ndim=1)
        if bp.shape[0] < 2:
            raise InvalidInputError(f"breakpoints needs at least 2 entries, got {bp.shape[0]}")
        strictly_increasing(bp, "breakpoints")
        if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 1:
            raise InvalidInputError(f"degree must be an integer >= 1, got {degree!r}")
        tt = np.atleast_1d(as_float_array(target_times, "target_times", ndim=(0, 1)))
        self.options: LayoutOptions = opts
        self.breakpoints: NDArray[np.float64] = bp
        self.degree: int = int(degree)
        self.continuity: Continuity = opts.continuity
        self.fix_end_velocity: EndVelocity = opts.fix_end_velocity  # type: ignore[assignment]
        self.pin_start: bool = bool(opts.pin_start)
        self.pin_end: bool = bool(opts.pin_end)
        self.hold_start: int | None = opts.hold_start
        if self.hold_start is not None and self.hold_start > self.degree:
            raise ConfigurationError(
                f"hold_start={self.hold_start} exceeds the degree {self.degree}: derivatives of "
                "higher order than the degree are identically zero and cannot be held"
            )
        for order, _ in opts.smoothness:
            if order > self.degree:
                raise ConfigurationError(
                    f"smoothness of order {order} on segments of degree {self.degree}: that "
                    "derivative is identically zero, so the term would do nothing; use an order "
                    f"<= {self.degree} or a higher degree"
                )
        self.target_times: NDArray[np.float64] = tt
        self.durations: NDArray[np.float64] = np.diff(bp)
        for arr in (self.breakpoints, self.target_times, self.durations):
            arr.setflags(write=False)

        if opts.target_weights is None:
            w = np.full(tt.shape, np.inf)
        else:
            given = np.asarray(opts.target_weights, dtype=np.float64)
            if given.ndim == 1 and given.shape != tt.shape:
                raise InvalidInputError(
                    f"target_weights has {given.shape[0]} entries but there are {tt.shape[0]} "
                    "targets"
                )
            w = np.broadcast_to(given, tt.shape).copy()
        self.target_weights: NDArray[np.float64] = w
        self.target_weights.setflags(write=False)

        k = bp.shape[0] - 1
        if opts.extra_cost is not None and opts.extra_cost.shape != (k, degree + 1, degree + 1):
            raise InvalidInputError(
                f"extra_cost must have shape (k, n+1, n+1) = ({k}, {degree + 1}, {degree + 1}), "
                f"got {opts.extra_cost.shape}"
            )
        self._locate_targets()
        self._build_rows()
        self._check_singular()

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        # rebuilt (and re-checked) from its definition: read-only arrays after unpickling
        return (_rebuild_layout, (self.breakpoints, self.target_times, self.degree, self.options))

    def with_plugins(self, constraints: Sequence[Any]) -> DeformationLayout:
        """This layout with the plugins' target weights and layout options folded in.

        Returns ``self`` when the plugins change nothing (see
        :func:`options_with_plugins`).
        """
        opts = options_with_plugins(self.options, self.m, constraints)
        if opts == self.options:
            return self
        return DeformationLayout(self.breakpoints, self.target_times, self.degree, options=opts)

    def with_options(self, **changes: Any) -> DeformationLayout:
        """The same breakpoints, target times and degree with some options changed."""
        return DeformationLayout(
            self.breakpoints,
            self.target_times,
            self.degree,
            options=self.options.replace(**changes),
        )

    # ------------------------------------------------------------------ sizes
    @property
    def k(self) -> int:
        """Number of segments."""
        return self.breakpoints.shape[0] - 1

    @property
    def n_control(self) -> int:
        """Unknowns per coordinate, ``N = k (n+1)``."""
        return self.k * (self.degree + 1)

    @property
    def m(self) -> int:
        """Number of targets."""
        return self.target_times.shape[0]

    @property
    def n_rows(self) -> int:
        """Number of equality constraints (rows of ``A``) per coordinate."""
        return self.A.shape[0]

    @property
    def hard(self) -> NDArray[np.bool_]:
        """Mask of hard targets, shape (m,)."""
        return np.isinf(self.target_weights)

    @property
    def soft(self) -> NDArray[np.bool_]:
        """Mask of soft (penalised) targets, shape (m,)."""
        return np.isfinite(self.target_weights) & (self.target_weights > 0)

    @property
    def holds_start_position(self) -> bool:
        """Whether an end condition keeps the start position (``pin_start`` or ``hold_start``)."""
        return self.pin_start or self.hold_start is not None

    @property
    def holds_start_velocity(self) -> bool:
        """Whether an end condition fixes the start velocity (eq. 8 or ``hold_start ≥ 1``)."""
        return self.fix_end_velocity in ("both", "start") or (self.hold_start or 0) >= 1

    # ------------------------------------------------------------------ construction
    def _locate_targets(self) -> None:
        bp, tt = self.breakpoints, self.target_times
        slack = 1e-12 * max(1.0, abs(bp[0]), abs(bp[-1]))
        outside = np.flatnonzero((tt < bp[0] - slack) | (tt > bp[-1] + slack))
        if outside.size:
            j = int(outside[0])
            raise InvalidInputError(
                f"target {j} at t = {tt[j]!r} s is outside the horizon [{bp[0]!r}, {bp[-1]!r}] s"
                + (f" ({outside.size} targets outside in all)" if outside.size > 1 else "")
            )
        # the compiled kernels when the closed form uses them: the segments, u and the
        # Bernstein basis (target_basis) in one pass, the same numbers (tests/test_accel.py)
        nb = band_kernels(self.k * (self.degree + 1) + tt.shape[0] + 2 * self.k)  # ~ its size
        if nb is not None:
            seg, u, basis = nb.locate_targets(
                np.ascontiguousarray(bp), np.ascontiguousarray(tt), self.durations, self.degree
            )
            basis.setflags(write=False)
            self.__dict__["target_basis"] = basis
        else:
            seg = np.clip(np.searchsorted(bp, tt, side="right") - 1, 0, self.k - 1)
            u = np.clip((tt - bp[seg]) / self.durations[seg], 0, 1)
        self.target_segments: NDArray[np.intp] = seg
        self.target_u: NDArray[np.float64] = u

    def _build_rows(self) -> None:
        """Assemble ``A`` (eqs. 6–9) in the paper's block order, directly as CSR.

        Every row's entries are written from the segment formulas in ascending column order
        into the CSR arrays (no coordinate list, no sort): the targets' Bernstein rows, the
        end conditions, and per joint the C0 row (2 entries) and the C1 row (4). Each row's
        largest absolute entry (for :attr:`row_scale`) and its key in the banded order of the
        closed form (``2 l`` for a row on segment ``l`` alone, ``2 l + 1`` for the joint rows
        between ``l`` and ``l+1``) come from the same formulas. The Gram matrix is built on
        first use (:attr:`cost_matrix`); the closed form reads its blocks
        (:attr:`segment_cost_blocks`).
        """
        n, k, N = self.degree, self.k, self.n_control
        n1 = n + 1
        h = self.durations
        hard_idx = np.flatnonzero(self.hard)
        self.hard_index: NDArray[np.intp] = hard_idx
        nh = hard_idx.size
        joints = k - 1

        # the end conditions: a few short rows, (kind, columns, values, entries per row, key)
        ends: list[tuple[str, list[int], list[float], list[int], int]] = []
        last = (k - 1) * n1
        # eq. (8): preserved end velocities (the start one is part of a held start state)
        if self.fix_end_velocity in ("both", "start") and (self.hold_start or 0) < 1:
            ends.append(("start velocity", [0, 1], [-1.0, 1.0], [2], 0))
        if self.fix_end_velocity in ("both", "end"):
            ends.append(("end velocity", [last + n - 1, last + n], [-1.0, 1.0], [2], 2 * k - 2))
        if self.pin_start:
            ends.append(("pin start", [0], [1.0], [1], 0))
        if self.pin_end:
            ends.append(("pin end", [N - 1], [1.0], [1], 2 * k - 2))
        if self.hold_start is not None:
            # derivative j of segment 0 at u = 0, in time: row 0 of D_j (first j+1 points)
            r1 = self.hold_start + 1
            dense = np.array([derivative_matrix(n, float(h[0]), j)[0] for j in range(r1)])
            rr, cc = np.nonzero(dense)
            per_row = np.bincount(rr, minlength=r1).tolist()
            ends.append(("start state", cc.tolist(), dense[rr, cc].tolist(), per_row, 0))
        n_end = sum(len(e[3]) for e in ends)
        nnz_end = sum(len(e[1]) for e in ends)
        rows = nh + n_end + 2 * joints
        nnz = nh * n1 + nnz_end + 6 * joints
        index = np.int32 if max(nnz, N) < 2**31 else np.int64  # half of int64's memory
        indices = np.empty(nnz, dtype=index)
        data = np.empty(nnz)
        indptr = np.empty(rows + 1, dtype=index)
        row_max = np.empty(rows)
        key = np.empty(rows, dtype=np.int64)
        blocks: list[_RowBlock] = []

        # eq. (9): target rows, Σ_i B_i(u_j) ε_i^(l_j) = T_j − α(t_j)
        basis = self.target_basis if nh == self.m else self.target_basis[hard_idx]
        seg_h = self.target_segments if nh == self.m else self.target_segments[hard_idx]
        # eqs. (6)–(7): the joints' C1 factors (time or parametric continuity)
        if self.continuity == "time":
            sl, sr = n / h[:-1], n / h[1:]
        else:
            sl = sr = np.full(joints, float(n))
        # the compiled kernels when the closed form uses them (btd_qp._accel): the target
        # and joint rows in one pass each, the same entries (tests/test_accel.py)
        nb = band_kernels(N + rows)
        if nb is not None:
            nb.layout_rows(
                seg_h, basis, sl, sr, n, nh + n_end, nh * n1 + nnz_end,
                indices, data, indptr, row_max, key,
            )  # fmt: skip
        else:
            # (whole strided columns, here and below: numpy's inner loops are slow on short
            # axes)
            first_col = (seg_h * n1).astype(index, copy=False)
            for c in range(n1):
                np.add(first_col, index(c), out=indices[c : nh * n1 : n1])
            data[: nh * n1] = basis.ravel()
            np.multiply(np.arange(nh + 1), n1, out=indptr[: nh + 1])
            _column_abs_max(basis, out=row_max[:nh])
            np.multiply(seg_h, 2, out=key[:nh])
        blocks.append(_RowBlock("target", 0, nh))
        r, q = nh, nh * n1

        for kind, cols, vals, per_row, row_key in ends:
            count = len(per_row)
            indices[q : q + len(cols)] = cols
            data[q : q + len(cols)] = vals
            indptr[r + 1 : r + 1 + count] = q + np.cumsum(per_row)
            pos = q
            for i, size in enumerate(per_row):
                row_max[r + i] = max(abs(v) for v in vals[pos - q : pos - q + size])
                pos += size
            key[r : r + count] = row_key
            blocks.append(_RowBlock(kind, r, r + count))
            r += count
            q += len(cols)

        # eqs. (6)–(7): joints, interleaved (C0, C1) per joint as in the paper's H vector:
        # C0: ε_n^(l) − ε_0^(l+1); C1: sl (ε_n − ε_{n−1})^(l) − sr (ε_1 − ε_0)^(l+1)
        if joints and nb is None:
            # per joint l: columns l·n1 + (n, n1 | n−1, n, n1, n1+1), ascending in each row
            base_l = np.arange(joints, dtype=index) * index(n1)
            for c, offset in enumerate((n, n1, n - 1, n, n1, n1 + 1)):
                np.add(base_l, index(offset), out=indices[q + c :: 6])
            vals = data[q:].reshape(joints, 6)
            vals[:, 0] = 1.0
            vals[:, 1] = -1.0
            np.negative(sl, out=vals[:, 2])
            vals[:, 3] = sl
            vals[:, 4] = sr
            np.negative(sr, out=vals[:, 5])
            # row i of the block (C0 of joint i/2 or C1 of joint (i−1)/2) ends at entry
            # q + 3i + 2 + (i odd); its key is 2·(joint) + 1 = i | 1
            i = np.arange(2 * joints, dtype=index)
            ends_at = indptr[r + 1 :]
            np.multiply(i, index(3), out=ends_at)
            ends_at += index(q + 2)
            ends_at += i & 1
            maxima = row_max[r:].reshape(joints, 2)
            maxima[:, 0] = 1.0
            np.maximum(np.abs(sl), np.abs(sr), out=maxima[:, 1])
            np.bitwise_or(i, 1, out=key[r:])
        if joints:
            blocks.append(_RowBlock("joints", r, r + 2 * joints))
            r += 2 * joints
        indptr[0] = 0
        A = sp.csr_matrix((data, indices, indptr), shape=(rows, N))
        A.has_sorted_indices = True  # ascending columns, no duplicates, by construction
        A.has_canonical_format = True
        self.A: sp.csr_matrix = A
        self._row_max: NDArray[np.float64] = row_max
        self._row_key: NDArray[np.int64] = key
        self.blocks: tuple[_RowBlock, ...] = tuple(blocks)
        # Rows whose right-hand side depends on the control points (joints): H = −C Q.
        self.structural = np.zeros(rows, dtype=bool)
        if joints:
            self.structural[rows - 2 * joints :] = True

        # eq. (11): Gram blocks with the smoothness and extra costs (the soft-target penalty
        # J_sᵀ W J_s is added in segment_cost_blocks and cost_matrix)
        blocks_m = h[:, None, None] * bernstein_gram(n, 1.0)[None]
        for order, weight in self.options.smoothness:
            unit = hodograph_gram(n, order, 1.0)
            blocks_m = blocks_m + (weight * h ** (1 - 2 * order))[:, None, None] * unit[None]
        if self.options.extra_cost is not None:
            blocks_m = blocks_m + self.options.extra_cost
        blocks_m.setflags(write=False)
        self.cost_blocks: NDArray[np.float64] = blocks_m
        self.soft_index: NDArray[np.intp] = np.flatnonzero(self.soft)

    @cached_property
    def target_basis(self) -> NDArray[np.float64]:
        """Bernstein basis at every target, ``B_i(u_j)``, shape (m, n+1) (read-only)."""
        basis = _bernstein_columns(self.degree, self.target_u)
        basis.setflags(write=False)
        return basis

    @cached_property
    def J(self) -> sp.csr_matrix:
        """Evaluation rows of all targets, shape (m, N): ``J @ ε[:, c]`` is the curve's
        displacement at the target times."""
        return self._evaluation_matrix(self.target_segments, self.target_u, self.target_basis)

    @cached_property
    def segment_cost_blocks(self) -> NDArray[np.float64]:
        """The diagonal blocks of :attr:`cost_matrix`, shape (k, n+1, n+1): the Gram blocks
        (:attr:`cost_blocks`) plus, per soft target ``j`` in segment ``l``,
        ``w_j B(u_j) B(u_j)ᵀ`` (``J_sᵀ W J_s`` touches one segment per target)."""
        blocks = self.cost_blocks
        soft = self.soft_index
        if soft.size:
            b = self.target_basis[soft]
            w = self.target_weights[soft]
            blocks = blocks.copy()
            outer = w[:, None, None] * b[:, :, None] * b[:, None, :]  # w_j B(u_j) B(u_j)ᵀ
            np.add.at(blocks, self.target_segments[soft], outer)
            blocks.setflags(write=False)
        return blocks

    @cached_property
    def cost_matrix(self) -> sp.csr_matrix:
        """Per-coordinate cost matrix ``M`` (eq. 11) with the smoothness, extra and
        soft-target terms, shape (N, N), block diagonal (built on first use)."""
        gram = block_diagonal(self.cost_blocks)
        soft = self.soft_index
        if soft.size:
            js = self.J[soft]
            gram = gram + js.T @ sp.diags(self.target_weights[soft]) @ js
        return sp.csr_matrix(gram)

    def _evaluation_matrix(
        self,
        seg: NDArray[np.intp],
        u: NDArray[np.float64],
        basis: NDArray[np.float64] | None = None,
    ) -> sp.csr_matrix:
        """Rows mapping ε (per coordinate) to curve displacements at (segment, u) pairs
        (``basis``: the Bernstein basis at ``u``, if known)."""
        n = self.degree
        if basis is None:
            basis = bernstein_basis(n, u)  # (m, n+1)
        m = seg.shape[0]
        # CSR directly: row j holds the n+1 control points of its segment, in order
        cols = (seg[:, None] * (n + 1) + np.arange(n + 1)[None, :]).ravel()
        indptr = np.arange(m + 1) * (n + 1)
        return sp.csr_matrix((basis.ravel(), cols, indptr), shape=(m, self.n_control))

    def evaluation_matrix(self, times: ArrayLike) -> sp.csr_matrix:
        """Sparse ``E`` with ``E @ ε[:, c]`` = displacement of the curve at ``times``.

        Parameters
        ----------
        times : array_like, shape (p,) [s]

        Returns
        -------
        scipy.sparse.csr_matrix, shape (p, N)
        """
        ts = np.atleast_1d(as_float_array(times, "times", ndim=(0, 1)))
        bp = self.breakpoints
        slack = 1e-12 * max(1.0, abs(bp[0]), abs(bp[-1]))
        if ts.size and (ts.min() < bp[0] - slack or ts.max() > bp[-1] + slack):
            raise InvalidInputError(f"times must lie in [{bp[0]!r}, {bp[-1]!r}] s")
        seg = np.clip(np.searchsorted(bp, ts, side="right") - 1, 0, self.k - 1)
        u = np.clip((ts - bp[seg]) / self.durations[seg], 0, 1)
        return self._evaluation_matrix(seg, u)

    def block(self, kind: str) -> _RowBlock | None:
        """The rows of ``A`` of one kind (``"target"``, ``"start state"``, …), if present."""
        return next((b for b in self.blocks if b.kind == kind), None)

    def start_change(
        self, reference: PiecewiseBezier, start_state: ArrayLike | None
    ) -> NDArray[np.float64]:
        """``start_state`` minus ``reference``'s derivatives ``0 … r`` at ``τ_0``, shape (r+1, d).

        Zeros when ``start_state`` is ``None`` (hold the reference's own start state); shape
        (0, d) without ``hold_start``.

        Raises
        ------
        ConfigurationError
            ``start_state`` given but the layout has no ``hold_start``.
        InvalidInputError
            ``start_state`` of the wrong shape or not finite.
        """
        d = reference.dim
        if self.hold_start is None:
            if start_state is not None:
                raise ConfigurationError(
                    "start_state needs the layout option hold_start (the highest derivative "
                    "order to hold at the start, e.g. hold_start=2)"
                )
            return np.zeros((0, d))
        r1 = self.hold_start + 1
        if start_state is None:
            return np.zeros((r1, d))
        given = as_float_array(start_state, "start_state", shape=(r1, d))
        sb = self.block("start state")
        assert sb is not None
        own = self.A[sb.start : sb.stop] @ reference.control_points.reshape(-1, d)
        return given - own

    # ------------------------------------------------------------------ diagnostics
    def row_label(self, i: int) -> str:
        """Human-readable name of row ``i`` of ``A``."""
        for b in self.blocks:
            if b.start <= i < b.stop:
                if b.kind == "target":
                    j = int(self.hard_index[i - b.start])
                    return (
                        f"target {j} at t = {self.target_times[j]:.12g} s "
                        f"(segment {int(self.target_segments[j])})"
                    )
                if b.kind == "joints":
                    joint = (i - b.start) // 2
                    order = (i - b.start) % 2
                    return (
                        f"C{order} at joint {joint} (t = {self.breakpoints[joint + 1]:g} s, "
                        f"segments {joint}/{joint + 1})"
                    )
                if b.kind == "start state":
                    order = i - b.start
                    what = _DERIVATIVE_NAMES.get(order, f"derivative {order}")
                    return f"start {what} (hold_start, t = {self.breakpoints[0]:g} s)"
                return b.kind
        raise IndexError(i)

    def closest_targets(self) -> list[str]:
        """Names of the two hard targets closest in time relative to their segment's
        duration, when closer than 1e-3 of it (the usual cause of a numerically singular
        layout); empty otherwise."""
        hard = self.hard_index
        if hard.size < 2:
            return []
        tt = self.target_times[hard]
        order = np.argsort(tt, kind="stable")
        gaps = np.diff(tt[order]) / self.durations[self.target_segments[hard][order][1:]]
        i = int(np.argmin(gaps))
        if gaps[i] > 1e-3:
            return []
        pair = (int(hard[order[i]]), int(hard[order[i + 1]]))
        return [f"target {j} at t = {self.target_times[j]:.12g} s" for j in pair]

    def _check_singular(self) -> None:
        """Raise :class:`SingularLayoutError` when the hard constraints are dependent."""
        n = self.degree
        hard = self.hard_index
        every = hard.size == self.m  # all targets hard: no copies
        tt = self.target_times if every else self.target_times[hard]
        seg = self.target_segments if every else self.target_segments[hard]
        # 1. two hard targets at the same instant (also across a joint, where C0 links them)
        if hard.size > 1:
            gaps = np.diff(tt)
            if (gaps >= 0).all():  # in time order already (the usual case): the order is 0…
                order = np.arange(tt.size)
                scale = self.durations[seg[1:]]
            else:
                order = np.argsort(tt, kind="stable")
                gaps = np.diff(tt[order])
                scale = self.durations[seg[order][1:]]
            close = np.flatnonzero(gaps <= _SAME_INSTANT * scale)
            if close.size:
                a, b = hard[order[close[0]]], hard[order[close[0] + 1]]
                names = [
                    f"target {a} at t = {self.target_times[a]:g} s",
                    f"target {b} at t = {self.target_times[b]:g} s",
                ]
                raise SingularLayoutError(
                    f"{names[0]} and {names[1]} are at the same instant: the deformed curve "
                    "cannot pass through two points at once (their rows of D are dependent). "
                    "Merge them, move one, or make them soft (target_weights).",
                    offending=names,
                )
        bp0, bpk = self.breakpoints[0], self.breakpoints[-1]
        for held, where, h_end, what in (
            (self.pin_start, bp0, self.durations[0], "pin_start=True"),
            (self.hold_start is not None, bp0, self.durations[0], f"hold_start={self.hold_start}"),
            (self.pin_end, bpk, self.durations[-1], "pin_end=True"),
        ):
            if not held or not hard.size:
                continue
            near = np.abs(tt - where)
            if near.min() <= _SAME_INSTANT * h_end:
                j = int(hard[np.argmin(near)])
                end = "start" if where == bp0 else "end"
                names = [what.split("=")[0], f"target {j} at t = {self.target_times[j]:g} s"]
                raise SingularLayoutError(
                    f"{what} and target {j} at t = {self.target_times[j]:g} s both fix the {end} "
                    f"position; drop one (a target at the {end} with zero displacement is a pin).",
                    offending=names,
                )
        # 2. more local conditions in a segment than it has control points
        local = np.bincount(seg, minlength=self.k)
        end_rows = {b.kind: b.stop - b.start for b in self.blocks}
        local[0] += sum(end_rows.get(kind, 0) for kind in ("start velocity", "pin start"))
        local[0] += end_rows.get("start state", 0)
        local[-1] += sum(end_rows.get(kind, 0) for kind in ("end velocity", "pin end"))
        over = np.flatnonzero(local > n + 1)
        if over.size:
            s = int(over[0])
            js = [int(j) for j in hard[seg == s]]
            names = [f"target {j} at t = {self.target_times[j]:g} s" for j in js]
            ends = []
            if s == 0:
                ends += [b for b in ("start velocity", "pin start") if b in end_rows]
                if "start state" in end_rows:
                    ends.append(f"hold_start={self.hold_start} ({end_rows['start state']} rows)")
            if s == self.k - 1:
                ends += [b for b in ("end velocity", "pin end") if b in end_rows]
            raise SingularLayoutError(
                f"segment {s} [{self.breakpoints[s]:g}, {self.breakpoints[s + 1]:g}] s carries "
                f"{int(local[s])} conditions (targets {js}"
                + (f" plus {', '.join(ends)}" if ends else "")
                + f") but has only n+1 = {n + 1} control points; use a higher degree, more "
                "segments, or soft targets.",
                offending=names + ends,
            )
        # 3. exact rank check (small layouts) — catches subtler dependencies
        if self.A.shape[0] > self.n_control:
            raise SingularLayoutError(
                f"{self.A.shape[0]} hard constraints on {self.n_control} control points per "
                "coordinate: the system is over-determined. Remove targets or raise the degree.",
                offending=[],
            )
        if self.n_control <= _DENSE_RANK_LIMIT and self.A.shape[0]:
            self._dense_rank_check()

    def _dense_rank_check(self) -> None:
        import scipy.linalg as sla

        a = self.A.toarray()
        a = a / np.abs(a).max(axis=1, keepdims=True)
        _, rdiag, piv = sla.qr(a.T, mode="economic", pivoting=True)
        diag = np.abs(np.diag(rdiag))
        tol = 1e-10 * max(diag.max(), 1.0)
        rank = int((diag > tol).sum())
        if rank < a.shape[0]:
            dependent = sorted(int(i) for i in piv[rank:])
            names = [self.row_label(i) for i in dependent]
            raise SingularLayoutError(
                "the hard constraints are linearly dependent, so D is singular: "
                + "; ".join(names)
                + " depend(s) on the others. Remove or soften these targets, or use more "
                "segments / a higher degree.",
                offending=names,
            )

    def residuals_by_family(self, residual: NDArray[np.float64]) -> dict[str, float]:
        """Largest absolute residual of each constraint family.

        Parameters
        ----------
        residual : ndarray, shape (rows, d) or (rows,)
            ``A ε − rhs`` in unscaled units (or its largest magnitude per row).

        Returns
        -------
        dict
            ``{"target": …, "start velocity": …, "end velocity": …, "C0": …, "C1": …}``.
        """
        out: dict[str, float] = {}
        for b in self.blocks:
            block = residual[b.start : b.stop]
            if b.kind == "joints":
                out["C0"] = float(np.abs(block[0::2]).max(initial=0.0))
                out["C1"] = float(np.abs(block[1::2]).max(initial=0.0))
            else:
                out[b.kind] = float(np.abs(block).max(initial=0.0))
        return out

    # ------------------------------------------------------------------ scaling
    @cached_property
    def cost_scale(self) -> float:
        """``c = 1/mean(h)``: makes the scaled cost independent of the time unit (fact 5)."""
        return float(1.0 / self.durations.mean())

    @cached_property
    def row_scale(self) -> NDArray[np.float64]:
        """Per-row scale ``r_i = 1/max_j |A_ij|`` (equilibrates the C1 rows' ``n/h``); the
        maxima come from the row formulas (:meth:`_build_rows`), read-only."""
        a = self._row_max
        nb = band_kernels(self.n_control + self.n_rows)
        scale = nb.row_scales(a) if nb is not None else 1.0 / np.where(a > 0, a, 1.0)
        scale.setflags(write=False)
        return scale

    @cached_property
    def structural_rows(self) -> sp.csr_matrix:
        """The joint rows ``C`` of ``A`` (``H = −C Q``), shape (2(k−1), N)."""
        return sp.csr_matrix(self.A[self.structural])


def _rebuild_layout(
    breakpoints: NDArray, target_times: NDArray, degree: int, options: LayoutOptions
) -> DeformationLayout:
    return DeformationLayout(breakpoints, target_times, degree, options=options)


def _kernels(layout: DeformationLayout) -> Any:
    """The compiled kernels (:mod:`btd_qp._numba_kernels`) when the closed form of
    ``layout`` uses them (:func:`btd_qp._accel.band_kernels`), else ``None``: numpy."""
    return band_kernels(layout.n_control + layout.n_rows)


class DeformationProblem:
    """One BTD instance: a reference trajectory, target times and target points.

    Parameters
    ----------
    trajectory : PiecewiseBezier
        Reference (original) trajectory ``α``; may be discontinuous (repaired via ``H``).
    target_times : array_like, shape (m,) [s]
    targets : array_like, shape (m, d)
        Target points ``T_j`` [m].
    layout : DeformationLayout, optional, keyword-only
        The layout; otherwise built from the trajectory and ``options``.
    start_state : array_like, shape (r+1, d), optional, keyword-only
        With the layout option ``hold_start = r``: the values the deformed curve's derivatives
        of orders ``0 … r`` take at ``τ_0`` (position [m], velocity [m/s], acceleration
        [m/s²], …). Default: the reference's own (no change).
    **options
        Passed to :class:`DeformationLayout` (``continuity``, ``fix_end_velocity``,
        ``pin_start``, ``pin_end``, ``hold_start``, ``target_weights``, ``smoothness``, …);
        or give ``layout=`` directly.

    Attributes
    ----------
    layout : DeformationLayout
    vectors : ndarray, shape (m, d)
        The field of vectors ``v_j = T_j − α(t_j)`` (the paper's ``v``).
    start_change : ndarray, shape (r+1, d)
        ``start_state`` minus the reference's derivatives at ``τ_0`` (zeros by default; shape
        (0, d) without ``hold_start``).
    """

    def __init__(
        self,
        trajectory: PiecewiseBezier,
        target_times: ArrayLike,
        targets: ArrayLike,
        *,
        layout: DeformationLayout | None = None,
        start_state: ArrayLike | None = None,
        **options: Any,
    ) -> None:
        if not isinstance(trajectory, PiecewiseBezier):
            raise InvalidInputError(
                f"trajectory must be a PiecewiseBezier, got {type(trajectory).__name__}"
            )
        if layout is None:
            layout = DeformationLayout(
                trajectory.breakpoints,
                target_times,
                trajectory.degree,
                options=LayoutOptions.from_keywords(options),
            )
        elif options:
            raise InvalidInputError("give either layout= or layout options, not both")
        if layout.degree != trajectory.degree or not np.array_equal(
            layout.breakpoints, trajectory.breakpoints
        ):
            raise InvalidInputError(
                "the layout's degree/breakpoints do not match the trajectory's "
                f"(layout: degree {layout.degree}, k {layout.k}; trajectory: degree "
                f"{trajectory.degree}, k {trajectory.k})"
            )
        tt = np.atleast_1d(as_float_array(target_times, "target_times", ndim=(0, 1)))
        if tt.shape != layout.target_times.shape or not np.array_equal(tt, layout.target_times):
            raise InvalidInputError("target_times do not match the layout's target times")
        tg = as_float_array(targets, "targets", ndim=2)
        if tg.shape != (layout.m, trajectory.dim):
            raise InvalidInputError(
                f"targets must have shape (m, d) = ({layout.m}, {trajectory.dim}), got {tg.shape}"
            )
        self.layout = layout
        self.trajectory = trajectory
        self.target_times = layout.target_times
        self.targets = tg
        # v = T − α(t_j), α evaluated with the layout's segments and basis at the targets
        # (the same numbers as trajectory(target_times), computed once)
        nb = _kernels(layout)
        if layout.m and nb is not None:
            self.vectors: NDArray[np.float64] = nb.field_vectors(
                np.ascontiguousarray(tg),
                layout.target_basis,
                layout.target_segments,
                trajectory.control_points,
            )
        elif layout.m:
            cp = trajectory.control_points[layout.target_segments]  # (m, n+1, d)
            at_targets = np.einsum("mi,mid->md", layout.target_basis, cp)
            self.vectors = tg - at_targets
        else:
            self.vectors = tg
        self.start_change: NDArray[np.float64] = layout.start_change(trajectory, start_state)

    @property
    def dim(self) -> int:
        """Spatial dimension ``d``."""
        return self.trajectory.dim

    @property
    def n_vars(self) -> int:
        """Number of scalar unknowns ``N d`` (x = ε.ravel(), C order)."""
        return self.layout.n_control * self.dim

    @property
    def control_points(self) -> NDArray[np.float64]:
        """Reference control points as an ``(N, d)`` array."""
        return self.trajectory.control_points.reshape(-1, self.dim)

    def equality_rhs(self) -> NDArray[np.float64]:
        """Right-hand side of ``A ε = rhs``, shape (rows, d) (the paper's ``[v; 0; H]``);
        computed once (the program, the closed form and the residuals use it), read-only."""
        cached = self.__dict__.get("_equality_rhs")
        if cached is None:
            cached = self._equality_rhs = self._make_equality_rhs()
            cached.setflags(write=False)
        return cached

    def _make_equality_rhs(self) -> NDArray[np.float64]:
        lay = self.layout
        rhs = np.zeros((lay.n_rows, self.dim))
        tb = next((b for b in lay.blocks if b.kind == "target"), None)
        if tb is not None and tb.stop > tb.start:
            hard = lay.hard_index
            rhs[tb.start : tb.stop] = self.vectors if hard.size == lay.m else self.vectors[hard]
        jb = lay.block("joints")
        if jb is not None:
            # H = −C Q on the joint rows: the deformed curve S = Q + ε satisfies C S = 0. From
            # the rows' formulas (:meth:`DeformationLayout._build_rows`), their entries summed
            # in column order as the sparse product C Q would sum them.
            # One coordinate at a time: 1-D strided arrays (numpy's inner loops are slow on
            # a trailing axis of length d).
            q = self.trajectory.control_points
            n = lay.degree
            ptr = lay.A.indptr
            a = lay.A.data[ptr[jb.start] : ptr[jb.stop]].reshape(-1, 6)  # per joint: C0 2, C1 4
            h = rhs[jb.start : jb.stop].reshape(-1, 2, self.dim)
            nb = _kernels(lay)
            if nb is not None:
                nb.joint_rhs(q, a, h)
            c1 = np.empty(lay.k - 1)
            term = np.empty_like(c1)
            for c in range(self.dim if nb is None else 0):  # numpy: the same sums, by column
                left, right = q[:-1, :, c], q[1:, :, c]
                np.subtract(right[:, 0], left[:, n], out=h[:, 0, c])  # −(ε_n^(l) − ε_0^(l+1))
                np.multiply(a[:, 2], left[:, n - 1], out=c1)
                for col, pts in ((3, left[:, n]), (4, right[:, 0]), (5, right[:, 1])):
                    c1 += np.multiply(a[:, col], pts, out=term)
                np.negative(c1, out=h[:, 1, c])
        sb = lay.block("start state")
        if sb is not None:
            rhs[sb.start : sb.stop] = self.start_change
        return rhs

    def cost_linear(self) -> NDArray[np.float64]:
        """Top block of ``b``: ``2 J_sᵀ W v_s``, shape (N, d) (zero without soft targets)."""
        lay = self.layout
        if not lay.soft_index.size:
            return np.zeros((lay.n_control, self.dim))
        js = lay.J[lay.soft_index]
        w = lay.target_weights[lay.soft_index][:, None]
        return 2.0 * (js.T @ (w * self.vectors[lay.soft_index]))

    def cost(self, displacements: ArrayLike) -> float:
        """BTD cost (eqs. 4/11) of displacements (k, n+1, d), all the layout's terms included.

        ``Σ_c ε_cᵀ M ε_c + Σ_soft w_j ||S_ε(α(t_j)) − T_j||²`` [m²·s], where ``M`` also holds
        the layout's ``smoothness`` and ``extra_cost`` terms.
        """
        lay = self.layout
        eps3 = np.asarray(displacements, dtype=np.float64).reshape(lay.k, lay.degree + 1, -1)
        eps = eps3.reshape(-1, self.dim)
        # Σ_l ε_lᵀ (M_l ε_l): one batched product of the segment blocks, then a dot
        nb = _kernels(lay)
        if nb is not None and eps3.flags.c_contiguous:
            value = float(nb.block_cost(lay.cost_blocks, eps3))
        else:
            value = float(np.vdot(eps3, np.matmul(lay.cost_blocks, eps3)))
        if lay.soft_index.size:
            res = lay.J[lay.soft_index] @ eps - self.vectors[lay.soft_index]
            value += float(np.sum(lay.target_weights[lay.soft_index] * np.sum(res**2, axis=1)))
        return value

    def residuals(self, displacements: ArrayLike) -> dict[str, float]:
        """Largest violation of each constraint family by displacements (k, n+1, d).

        Returns
        -------
        dict
            ``{"target": …, "C0": …, "C1": …, "start velocity": …, ...}`` — max norms in the
            constraint's own units (m, m/s).
        """
        eps = np.asarray(displacements, dtype=np.float64).reshape(-1, self.dim)
        return self.layout.residuals_by_family(self.layout.A @ eps - self.equality_rhs())

    def deformed(self, displacements: ArrayLike) -> PiecewiseBezier:
        """The deformed trajectory ``S_ε(α)`` (eq. 3) for displacements (k, n+1, d)."""
        eps = as_float_array(
            displacements, "displacements", shape=self.trajectory.control_points.shape
        )
        return PiecewiseBezier(self.trajectory.control_points + eps, self.trajectory.breakpoints)
