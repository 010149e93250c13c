"""Path-length bound through the control polygon (paper, section VII: "path length")."""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from btd_qp.plugin import (
    Constraint,
    ConstraintTerms,
    FormulationContext,
    check_rtol,
    positive,
)

from ._common import SAFETY, BlockMapCache, check_int, norm_ball

if TYPE_CHECKING:
    from btd_qp.problem import DeformationProblem
    from btd_qp.trajectory import PiecewiseBezier

__all__ = ["LengthBound", "control_polygon_length"]


def control_polygon_length(trajectory: PiecewiseBezier) -> float:
    """``Σ_l Σ_i ||Q_{i+1}^(l) − Q_i^(l)||`` [m], an upper bound of the arc length."""
    edges = np.diff(trajectory.control_points, axis=1)
    return float(np.linalg.norm(edges, axis=-1).sum())


class LengthBound(Constraint):
    """Arc length of the deformed path at most ``max_length``.

    Parameters
    ----------
    max_length : float
        Bound [m], ``> 0``.
    linear : bool, keyword-only
        ``False`` (default): one second-order cone per control-polygon edge
        (``kind = "conic"``). ``True``: each cone replaced by its inscribed regular
        ``sides``-gon (``kind = "linear"``, more conservative by ``cos(π/sides)``).
    sides : int, keyword-only
        Sides of the inscribed polygon of the linear variant (default 8).
    rtol : float, keyword-only
        Relative tolerance of the arc length that :meth:`violation` measures (adaptive
        Gauss–Legendre, :meth:`~btd_qp.trajectory.PiecewiseBezier.arc_length`; default
        ``1e-10``, at least ``1e-15``).
    nodes : int, optional, keyword-only
        A fixed Gauss–Legendre rule with this many nodes per segment for :meth:`violation`
        instead (no error control: near a cusp of the path it can be off by far more than
        ``rtol``; the behaviour of earlier versions, which used 64).

    Notes
    -----
    **Why the control polygon.** On a segment, ``α'(u) = n Σ_i B_{i,n−1}(u) ΔQ_i`` with
    ``ΔQ_i = Q_{i+1} − Q_i``, so by the triangle inequality and ``∫₀¹ B_{i,n−1} du = 1/n``,
    ``∫₀¹ ||α'(u)|| du ≤ Σ_i ||ΔQ_i||``: the arc length of a Bézier segment is at most the
    length of its control polygon. The deformed curve is continuous (C0 rows of BTD), so its
    arc length is at most the sum over segments.

    **No auxiliary variables.** ``Σ_e ||ΔP_e|| ≤ L`` needs one epigraph variable per edge in
    conic form, which the plugin contract does not have. Instead the budget ``L`` is split
    over the ``E = k·n`` edges in proportion to the reference's edge lengths ``ℓ_e``
    (uniformly if the reference polygon has zero length; an edge of zero reference length
    gets no budget and must stay degenerate)::

        ||ΔP_e||₂ ≤ b_e,   b_e = L · ℓ_e / Σ ℓ      (so Σ_e b_e = L)

    Each row is a second-order cone on ``ε``; together they imply ``Σ ||ΔP_e|| ≤ L`` and hence
    arc length ≤ ``L``. **Sound, and more conservative than the polygon bound itself**: edges
    cannot trade budget, so an edge that the targets stretch beyond its share is infeasible
    even when others have room. It is infeasible when the targets cannot be reached with
    every edge within its share (e.g. a hard target far from the reference with ``L`` close to
    the reference's length), and always when ``L`` is below the distance between hard
    targets. With soft targets and ``L`` above the reference's control-polygon length (by more
    than the tightening) the problem is always feasible: ``ε = 0`` meets every budget. A
    budget split along the unconstrained deformation instead of the reference was tried and
    rejected: it loses that guarantee and was not more often feasible. The exact polygon
    bound needs per-edge epigraph variables (an extension of the plugin contract). Budgets
    are tightened by a relative ``1e-6`` for solver tolerances.
    """

    uses_targets = False

    def __init__(
        self,
        max_length: float,
        *,
        linear: bool = False,
        sides: int = 8,
        rtol: float = 1e-10,
        nodes: int | None = None,
    ) -> None:
        self.max_length = positive(max_length, "max_length")
        self.linear = bool(linear)
        self.sides = check_int(sides, "sides", 4)
        self.rtol = check_rtol(rtol)
        self.nodes = None if nodes is None else check_int(nodes, "nodes", 2)
        self._maps = BlockMapCache()

    @property
    def kind(self) -> Literal["linear", "conic"]:
        """``"linear"`` with ``linear=True`` (polygon), else ``"conic"``."""
        return "linear" if self.linear else "conic"

    def budgets(self, reference: PiecewiseBezier) -> NDArray[np.float64]:
        """Per-edge length budgets ``b_e`` [m], shape (k, n), summing to ``max_length``."""
        lengths = np.linalg.norm(np.diff(reference.control_points, axis=1), axis=-1)
        total = float(lengths.sum())
        if total <= 0:
            return np.full(lengths.shape, self.max_length / lengths.size)
        return self.max_length * lengths / total

    def terms(self, ctx: FormulationContext) -> ConstraintTerms:
        """``||P_{i+1} − P_i|| ≤ b_e`` for every edge of every segment's control polygon."""
        n, k, d = ctx.degree, ctx.k, ctx.dim

        def blocks() -> NDArray[np.float64]:
            diff = np.zeros((n, n + 1))
            diff[np.arange(n), np.arange(n)] = -1.0
            diff[np.arange(n), np.arange(n) + 1] = 1.0
            return np.broadcast_to(diff, (k, n, n + 1)).copy()

        edges = self._maps.apply(ctx.control_points(), (n, k), blocks)
        radius = self.budgets(ctx.reference).ravel() * (1.0 - SAFETY)
        form = "polygon" if self.linear else "2"
        rows, cones = norm_ball(edges.reshape(k * n, d), radius, form, "edge length", self.sides)
        return ConstraintTerms(inequalities=rows, cones=cones)

    def violation(
        self, trajectory: PiecewiseBezier, problem: DeformationProblem | None = None
    ) -> float:
        """Arc length minus ``max_length`` [m].

        The arc length is adaptive Gauss–Legendre to the relative tolerance ``rtol`` (or the
        fixed ``nodes``-point rule when ``nodes`` was given).
        """
        return float(trajectory.arc_length(self.rtol, nodes=self.nodes) - self.max_length)
