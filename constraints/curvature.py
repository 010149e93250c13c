"""A convex, conservative curvature bound for non-holonomic robots (paper, section VII).

Curvature ``κ = ||α' × α''|| / ||α'||³`` is not a convex function of the control points, so
the bound ``|κ(t)| ≤ κ_max`` is replaced by two convex conditions that imply it: a floor on
the speed along a fixed direction, and a ceiling on the acceleration.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from btd_qp.bernstein import derivative_matrix
from btd_qp.exceptions import ConfigurationError, InvalidInputError
from btd_qp.plugin import (
    Constraint,
    ConstraintTerms,
    FormulationContext,
    LinearRows,
    compiled_module,
    positive,
)

from ._common import (
    SAFETY,
    BlockMapCache,
    blossom_restriction,
    check_fraction,
    check_int,
    norm_ball,
    norm_ball_update,
    segment_values,
    weighted_rows,
)

if TYPE_CHECKING:
    from btd_qp.problem import DeformationProblem
    from btd_qp.trajectory import PiecewiseBezier

__all__ = ["CurvatureBound", "curvature_samples"]

# A reference whose velocity control points on a piece are not inside an open half-plane
# (relative margin below this) has no usable tangent direction there.
_MIN_RELATIVE_SPEED = 1e-6


def curvature_samples(trajectory: PiecewiseBezier, samples: int = 257) -> NDArray[np.float64]:
    """Unsigned curvature on every segment, ``κ = sqrt(|v|²|a|² − (v·a)²)/|v|³`` [1/m].

    Any dimension ``d ≥ 2``; each segment is sampled at ``samples`` uniform ``u`` from its
    own control points (both sides of every joint). ``inf`` where the speed vanishes.

    Returns
    -------
    ndarray, shape (k, samples)
    """
    v = segment_values(trajectory, 1, samples)
    a = segment_values(trajectory, 2, samples)
    vv = np.einsum("lud,lud->lu", v, v)
    aa = np.einsum("lud,lud->lu", a, a)
    va = np.einsum("lud,lud->lu", v, a)
    cross = np.sqrt(np.maximum(vv * aa - va**2, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.where(vv > 0, cross / np.maximum(vv, 1e-300) ** 1.5, np.inf)
    return kappa


def _load_kernels() -> object:
    from . import _kernels

    return _kernels


def _kernel() -> object:
    """The compiled direction choice (``BTD_QP_ACCELERATOR=numba``), else ``None``."""
    return compiled_module(_load_kernels, "the compiled curvature design")


def _no_floor(seg: int, piece: int, pieces: int) -> ConfigurationError:
    """The error for a piece of the reference without a speed floor."""
    return ConfigurationError(
        f"CurvatureBound: on segment {seg} (piece {piece} of {pieces}) the reference's "
        "velocity control points do not lie in an open half-plane (it turns by 180° or "
        "more, or stops), so no speed floor along one direction exists there. Raise "
        "subdivisions= (pieces per segment) or use a reference that keeps moving."
    )


def _best_directions(
    v: NDArray[np.float64], unit: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per piece, the candidate unit direction ``t̂`` with the largest ``min_i t̂ᵀ v_i``.

    Candidates: the normalised mean of the unit velocity control points, each unit control
    point itself, and in 2D the bisector of the smallest arc containing their angles (which
    exists with a positive floor whenever the control points lie in an open half-plane, e.g.
    on any curve that a previous ``CurvatureBound`` produced).

    Parameters
    ----------
    v, unit : ndarray, shape (k, P, n, d)
        Velocity control points and their unit vectors (0 where ``v_i = 0``).

    Returns
    -------
    dirs : ndarray, shape (k, P, d)
    along : ndarray, shape (k, P)
        ``min_i t̂ᵀ v_i`` for the chosen ``t̂`` [m/s].
    """
    # on the pieces flattened, (k·P, n, d): row-wise fancy indexing instead of the generic
    # take_along_axis (the same numbers, fewer and cheaper numpy calls)
    lead = v.shape[:2]
    n, d = v.shape[2], v.shape[3]
    vf = v.reshape(-1, n, d)
    uf = unit.reshape(-1, n, d)
    rows = np.arange(vf.shape[0])
    cands = [uf.sum(axis=1, keepdims=True), uf]
    if d == 2:
        ang = np.sort(np.arctan2(uf[..., 1], uf[..., 0]), axis=-1)  # (k·P, n)
        gaps = np.empty_like(ang)
        gaps[:, :-1] = ang[:, 1:] - ang[:, :-1]
        gaps[:, -1] = (ang[:, 0] + 2 * np.pi) - ang[:, -1]
        j = np.argmax(gaps, axis=-1)  # the arc starts after the largest gap
        mid = ang[rows, (j + 1) % n] + 0.5 * (2 * np.pi - gaps[rows, j])
        bis = np.empty((vf.shape[0], 1, 2))
        bis[:, 0, 0] = np.cos(mid)
        bis[:, 0, 1] = np.sin(mid)
        cands.append(bis)
    cand = np.concatenate(cands, axis=1)  # (k·P, C, d)
    norm = np.sqrt(np.einsum("pcd,pcd->pc", cand, cand))
    pos = norm > 0
    cand = np.where(pos[..., None], cand / np.where(pos, norm, 1.0)[..., None], 0.0)
    score = np.einsum("pcd,pid->pci", cand, vf).min(axis=-1)  # (k·P, C)
    score[~pos] = -np.inf
    best = np.argmax(score, axis=-1)
    dirs = cand[rows, best].reshape(*lead, d)
    along = score[rows, best].reshape(lead)
    return dirs, along


#: The attributes of a scipy CSR matrix that :func:`_same_pattern` copies (scipy 1.11–1.17;
#: the flags are set lazily); a matrix with any other falls back to the constructor.
_CSR_STATE = frozenset(
    {"_shape", "maxprint", "indices", "indptr", "data", "_has_canonical_format",
     "_has_sorted_indices"}
)  # fmt: skip
_CSR_CORE = frozenset({"_shape", "indices", "indptr", "data"})


def _same_pattern(template: sp.csr_matrix, data: NDArray[np.float64]) -> sp.csr_matrix:
    """``csr_matrix((data, template.indices, template.indptr), template.shape)`` without the
    constructor's checks, which ``template`` (built by it, canonical) has passed: its state
    with ``data`` and its index arrays, shared read-only (nothing can change the pattern of
    one matrix under another; the compiled path then sees the same pattern at once). Equal to
    the constructor's result (tests/test_update_terms.py)."""
    state = template.__dict__
    if type(template) is not sp.csr_matrix or not _CSR_CORE <= state.keys() <= _CSR_STATE:
        indices, indptr = template.indices.copy(), template.indptr.copy()
        return sp.csr_matrix((data, indices, indptr), template.shape)
    indices, indptr = template.indices, template.indptr
    if indices.flags.writeable or indptr.flags.writeable:
        indices.setflags(write=False)  # the template's own arrays (made by the constructor)
        indptr.setflags(write=False)
    out = object.__new__(sp.csr_matrix)
    out.__dict__.update(state)
    out.data = data
    return out


class CurvatureBound(Constraint):
    """Curvature of the deformed path at most ``κ_max`` everywhere (a convex surrogate).

    Parameters
    ----------
    kappa_max : float
        Curvature bound [1/m] (minimum turning radius ``1/κ_max``), ``> 0``.
    speed_fraction : float, keyword-only
        ``ρ ∈ (0, 1]``: the speed floor of each piece is ``ρ`` times the reference's own speed
        along the piece's direction (default 0.7). Larger ``ρ`` allows more acceleration
        (``a_max ∝ ρ²``) but keeps the speed closer to the reference.
    subdivisions : int, keyword-only
        Pieces per segment, each with its own direction (default 1). Raise it when the
        reference turns sharply within a segment: the bound gets less conservative and a
        reference turning by up to ``180°·subdivisions`` per segment becomes usable.
    linear : bool, keyword-only
        ``False`` (default): acceleration ball as second-order cones (``kind = "conic"``).
        ``True``: the inscribed regular ``sides``-gon instead (``kind = "linear"``, any QP
        solver; more conservative by the factor ``cos(π/sides)``).
    sides : int, keyword-only
        Sides of the inscribed polygon of the linear variant (default 8).
    samples : int, keyword-only
        Samples per segment used by :meth:`violation`.

    Notes
    -----
    **Surrogate.** Split each segment into ``P = subdivisions`` pieces ``u ∈ [p/P, (p+1)/P]``.
    A piece is itself a Bézier curve of degree ``n``; its control points are an exact linear
    map of the segment's (:func:`~constraints._common.blossom_restriction`), and so are the
    control points ``v_i`` (``i < n``) of its velocity and ``a_i`` (``i < n−1``) of its
    acceleration, in time units. From the reference ``α`` choose, per piece:

    * the direction ``t̂``: among the normalised mean of the unit reference velocity control
      points, each of them, and (2D) the bisector of the smallest arc holding them, the one
      with the largest ``min_i t̂ᵀ v_i^ref``;
    * the speed floor ``s = ρ · min_i t̂ᵀ v_i^ref`` (``> 0`` required, see below);
    * the acceleration ceiling ``A = κ_max s²``.

    and impose, on the deformed control points (all linear/SOC in ``ε``)::

        t̂ᵀ v_i ≥ s     for every velocity control point of the piece      (linear)
        ||a_i||₂ ≤ A   for every acceleration control point of the piece  (SOC)

    **Proof that it implies the bound.** On the piece, ``α'(t) = Σ_i B_{i,n−1}(u) v_i`` with
    ``B ≥ 0, Σ B = 1``; hence ``t̂ᵀα'(t) ≥ s`` and ``||α'(t)|| ≥ |t̂ᵀα'(t)| ≥ s > 0`` (any
    fixed unit ``t̂`` works: no assumption on how much the tangent turns is needed for
    soundness). Likewise ``α''(t)`` is a convex combination of the ``a_i``, so
    ``||α''(t)|| ≤ A``. Then ``κ(t) = ||α'×α''||/||α'||³ ≤ ||α''||/||α'||² ≤ A/s² = κ_max``.
    Every ``t`` lies in some piece (joints: both one-sided limits are covered), so the whole
    deformed curve satisfies ``κ ≤ κ_max``. The ceiling is tightened by a relative ``1e-6``
    to absorb solver tolerances.

    **When it fails or binds.** The direction choice matters only for feasibility: if the
    reference's velocity control points on a piece do not lie in an open half-plane (the
    reference turns by ≥ 180° on the piece or stops), no floor ``s > 0`` exists and
    :class:`~btd_qp.exceptions.ConfigurationError` asks for more ``subdivisions``. The
    surrogate is conservative: it also limits tangential acceleration, and targets that need
    a large speed change, a sharp turn or a stop make it infeasible before the true curvature
    would be. The reference itself need not satisfy it.
    """

    uses_targets = False

    def __init__(
        self,
        kappa_max: float,
        *,
        speed_fraction: float = 0.7,
        subdivisions: int = 1,
        linear: bool = False,
        sides: int = 8,
        samples: int = 257,
    ) -> None:
        self.kappa_max = positive(kappa_max, "kappa_max")
        self.speed_fraction = check_fraction(speed_fraction, "speed_fraction")
        self.subdivisions = check_int(subdivisions, "subdivisions", 1)
        self.linear = bool(linear)
        self.sides = check_int(sides, "sides", 4)
        self.samples = check_int(samples, "samples", 2)
        self._blocks: dict[tuple, tuple[NDArray, NDArray]] = {}
        self._maps = BlockMapCache()
        self._floor_pattern: tuple | None = None

    @property
    def kind(self) -> Literal["linear", "conic"]:
        """``"linear"`` with ``linear=True`` (polygon), else ``"conic"``."""
        return "linear" if self.linear else "conic"

    # ------------------------------------------------------------------ the surrogate
    def _piece_blocks(self, degree: int, durations: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
        """Per-segment maps to the pieces' velocity and acceleration control points.

        Returns arrays of shape (k, P·n, n+1) and (k, P·(n−1), n+1) (time derivatives).
        """
        key = (degree, durations.tobytes())
        hit = self._blocks.get(key)
        if hit is not None:
            return hit
        n, P = degree, self.subdivisions
        knots = np.linspace(0.0, 1.0, P + 1)
        restr = [blossom_restriction(n, knots[p], knots[p + 1]) for p in range(P)]
        vel, acc = [], []
        for h in durations:
            hp = float(h) / P
            vel.append(np.concatenate([derivative_matrix(n, hp, 1) @ r for r in restr]))
            if n >= 2:
                acc.append(np.concatenate([derivative_matrix(n, hp, 2) @ r for r in restr]))
        vel_b = np.stack(vel)
        acc_b = np.stack(acc) if acc else np.zeros((len(durations), 0, n + 1))
        self._blocks[key] = (vel_b, acc_b)
        return vel_b, acc_b

    def design(
        self, reference: PiecewiseBezier
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Directions, speed floors and acceleration ceilings chosen from ``reference``.

        Returns
        -------
        directions : ndarray, shape (k, P, d)
            Unit vectors ``t̂`` per segment and piece.
        speed_floor : ndarray, shape (k, P)
            ``s`` [m/s].
        accel_ceiling : ndarray, shape (k, P)
            ``A = κ_max s²`` [m/s²] (before the ``1e-6`` tightening).

        Raises
        ------
        InvalidInputError
            ``d < 2``.
        ConfigurationError
            A piece of the reference has no direction with positive speed along it.
        """
        if reference.dim < 2:
            raise InvalidInputError(f"curvature needs dimension >= 2, got d = {reference.dim}")
        n, k, d, P = reference.degree, reference.k, reference.dim, self.subdivisions
        vel_b, _ = self._piece_blocks(n, reference.durations)
        v = np.einsum("lij,ljd->lid", vel_b, reference.control_points)
        return self._design(v.reshape(k, P, n, d))

    def _design(
        self, v: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """:meth:`design` from the reference's pieces' velocity control points, shape
        (k, P, n, d)."""
        P = self.subdivisions
        kernel = _kernel()
        if kernel is not None:  # the same numbers in one compiled call
            k, _, n, d = v.shape
            dirs, along, top = kernel.best_directions(np.ascontiguousarray(v).reshape(-1, n, d))
            dirs, along, top = dirs.reshape(k, P, d), along.reshape(k, P), top.reshape(k, P)
        else:
            speed = np.linalg.norm(v, axis=-1)
            unit = np.where(
                speed[..., None] > 0, v / np.where(speed > 0, speed, 1.0)[..., None], 0.0
            )
            dirs, along = _best_directions(v, unit)
            top = speed.max(axis=2)
        low = along <= _MIN_RELATIVE_SPEED * np.maximum(top, 1e-300)
        if low.any():
            raise _no_floor(*(int(i) for i in np.argwhere(low)[0]), P)
        floor = self.speed_fraction * along
        return dirs, floor, self.kappa_max * floor**2

    def terms(self, ctx: FormulationContext) -> ConstraintTerms:
        """Speed-floor rows and acceleration cones (or polygon rows); see the class notes."""
        n, k, d, P = ctx.degree, ctx.k, ctx.dim, self.subdivisions
        dirs, floor, ceiling = self.design(ctx.reference)
        durations = ctx.layout.durations
        key = (n, durations.tobytes())
        cp = ctx.control_points()
        vel = self._maps.apply(cp, ("v", *key), lambda: self._piece_blocks(n, durations)[0])
        vel = vel.reshape(k * P * n, d)
        # −t̂ᵀ v_i ≤ −s for every velocity control point of every piece
        w = -np.repeat(dirs.reshape(k * P, d), n, axis=0)[None]
        mat, off = weighted_rows(vel, w)
        rows = [LinearRows(mat, -np.repeat(floor.ravel(), n) - off, name="speed floor")]
        cones = []
        if n >= 2:
            acc = self._maps.apply(cp, ("a", *key), lambda: self._piece_blocks(n, durations)[1])
            acc = acc.reshape(k * P * (n - 1), d)
            radius = np.repeat(ceiling.ravel() * (1.0 - SAFETY), n - 1)
            form = "polygon" if self.linear else "2"
            acc_rows, cones = norm_ball(acc, radius, form, "acceleration ceiling", self.sides)
            rows += acc_rows
        return ConstraintTerms(inequalities=rows, cones=cones)

    def update_terms(
        self, ctx: FormulationContext, previous: ConstraintTerms | None
    ) -> ConstraintTerms:
        """:meth:`terms` for a new reference on the layout of ``previous``.

        The maps to the pieces' velocity and acceleration control points are fixed by the
        layout: the acceleration rows or cones keep their matrices (new offsets and
        ceilings), and the speed-floor rows, whose coefficients are the new directions, are
        filled into a sparsity pattern computed once.
        """
        n, k, d, P = ctx.degree, ctx.k, ctx.dim, self.subdivisions
        if previous is None or n < 2 or not previous.inequalities:
            return self.terms(ctx)
        if ctx.dim < 2:
            raise InvalidInputError(f"curvature needs dimension >= 2, got d = {ctx.dim}")
        durations = ctx.layout.durations
        key = (n, durations.tobytes())
        cp = ctx.control_points()

        def blocks(which: int) -> Callable[[], NDArray[np.float64]]:
            return lambda: self._piece_blocks(n, durations)[which]

        vel_b, vel_m = self._maps.matrix(cp, ("v", *key), blocks(0))
        pattern = self._floor_layout(vel_m, d)
        if pattern is None:
            return self.terms(ctx)
        _, point, coord, values, template = pattern
        form = "polygon" if self.linear else "2"
        kernel = _kernel()
        if kernel is not None:  # the numbers below, and both maps' offsets, in one call
            acc_b, _ = self._maps.matrix(cp, ("a", *key), blocks(1))
            Q = np.ascontiguousarray(cp.offset).reshape(k, n + 1, d)
            data, rhs, radius, acc_off, low = kernel.curvature_terms(
                vel_b, acc_b, Q, point, coord, values, self.speed_fraction, self.kappa_max,
                1.0 - SAFETY, _MIN_RELATIVE_SPEED,
            )  # fmt: skip
            if low >= 0:
                raise _no_floor(*divmod(int(low), P), P)
            acc_rows, cones = norm_ball_update(
                previous.inequalities[1:], previous.cones, acc_off, d, radius, form, self.sides,
                owned=True,
            )  # fmt: skip
            rows = [LinearRows(_same_pattern(template, data), rhs, name="speed floor")]
            return ConstraintTerms(inequalities=rows + acc_rows, cones=cones)
        vel = self._maps.apply(cp, ("v", *key), blocks(0))
        # the reference's own velocity control points: the map's offset (ε = 0)
        dirs, floor, ceiling = self._design(vel.offset.reshape(k, P, n, d))
        w = -np.repeat(dirs.reshape(k * P, d), n, axis=0)  # (k·P·n, d)
        mat = _same_pattern(template, w[point, coord] * values)
        off = np.einsum("pc,pc->p", w, vel.offset.reshape(-1, d))
        rhs = -np.repeat(floor.ravel(), n) - off
        radius = np.repeat(ceiling.ravel() * (1.0 - SAFETY), n - 1)
        rows = [LinearRows(mat, rhs, name="speed floor")]
        acc = self._maps.apply(cp, ("a", *key), blocks(1))
        acc_rows, cones = norm_ball_update(
            previous.inequalities[1:], previous.cones, acc.offset, d, radius, form, self.sides
        )
        return ConstraintTerms(inequalities=rows + acc_rows, cones=cones)

    def _floor_layout(self, vel: sp.csr_matrix, d: int) -> tuple | None:
        """The pattern of the speed-floor matrix for the velocity map ``vel``, found once.

        The matrix is that of :func:`~constraints._common.weighted_rows` ``(vel, w)`` (one
        row per point, ``Σ_c w[p, c] · vel[p·d + c]``); its values are
        ``w[point, coord] * values`` on ``template``'s pattern. Returns ``(vel, point,
        coord, values, template)`` — per stored entry its point (row), coordinate and value of
        ``vel``, and the matrix built once by scipy's checked constructor — or ``None`` if
        entries of ``vel`` would add up (which the built-in maps never have)."""
        hit = self._floor_pattern
        if hit is None or hit[0] is not vel:
            coo = vel.tocoo()
            point, coord = np.divmod(coo.row, d)
            tag = sp.csr_matrix(
                (np.arange(1.0, coo.nnz + 1.0), (point, coo.col)),
                shape=(vel.shape[0] // d, vel.shape[1]),
            )
            if tag.nnz != coo.nnz:
                return None
            tag.sort_indices()
            order = tag.data.astype(np.intp) - 1
            values = coo.data[order]
            # the matrix built once by scipy's checked constructor: later ones copy its state
            template = sp.csr_matrix((values, tag.indices, tag.indptr), tag.shape)
            hit = (vel, point[order], coord[order], values, template)
            self._floor_pattern = hit
        return hit

    def violation(
        self, trajectory: PiecewiseBezier, problem: DeformationProblem | None = None
    ) -> float:
        """``max_t κ(t) − κ_max`` over dense samples of every segment [1/m] (``inf`` at a stop)."""
        if trajectory.dim < 2:
            raise InvalidInputError(f"curvature needs dimension >= 2, got d = {trajectory.dim}")
        return float(curvature_samples(trajectory, self.samples).max() - self.kappa_max)
