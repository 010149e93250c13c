"""A convex polygonal corridor that must contain the whole deformed trajectory."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from btd_qp.exceptions import InvalidInputError
from btd_qp.plugin import (
    Constraint,
    ConstraintTerms,
    FormulationContext,
    LinearRows,
    as_float_array,
)

from ._common import check_int, segment_values

if TYPE_CHECKING:
    from btd_qp.problem import DeformationProblem
    from btd_qp.trajectory import PiecewiseBezier

__all__ = ["Corridor"]


class Corridor(Constraint):
    """Keep the whole deformed curve inside the convex polytope ``{p : N p ≤ o}``.

    Parameters
    ----------
    normals : array_like, shape (p, d)
        Outward normals ``N`` of the half-spaces (any non-zero length; rows are normalised
        internally, which does not change the set).
    offsets : array_like, shape (p,)
        Offsets ``o`` [m].
    samples : int, keyword-only
        Samples per segment used by :meth:`violation`.

    Notes
    -----
    Math: ``N P_i^(l) ≤ o`` for every deformed control point ``P = Q + ε`` (``p`` linear rows
    per control point, ``kind = "linear"``). Soundness: each segment lies in the convex hull
    of its control points, and the polytope is convex, so it contains every segment. It is
    conservative only through the control points sticking out of the curve (tight at the
    segment ends). Infeasible when a hard target lies outside the polytope, when the
    preserved end velocities point out of it at a boundary, or when the polytope is empty.

    Examples
    --------
    >>> import numpy as np
    >>> from btd_qp.constraints import Corridor
    >>> band = Corridor([[0.0, 1.0], [0.0, -1.0]], [1.0, 1.0])   # |y| ≤ 1
    >>> square = Corridor.from_vertices([[0, 0], [2, 0], [2, 2], [0, 2]])
    >>> square.normals.shape
    (4, 2)
    """

    kind = "linear"
    uses_targets = False

    def __init__(self, normals: ArrayLike, offsets: ArrayLike, *, samples: int = 129) -> None:
        nrm = as_float_array(normals, "normals", ndim=2)
        off = as_float_array(offsets, "offsets", ndim=1)
        if nrm.shape[0] == 0 or nrm.shape[1] == 0:
            raise InvalidInputError(
                f"normals must have shape (p, d) with p, d >= 1, got {nrm.shape}"
            )
        if off.shape != (nrm.shape[0],):
            raise InvalidInputError(
                f"offsets must have shape (p,) = ({nrm.shape[0]},) to match normals "
                f"{nrm.shape}, got {off.shape}"
            )
        length = np.linalg.norm(nrm, axis=1)
        if (length == 0).any():
            raise InvalidInputError(f"normals[{int(np.argmin(length))}] is the zero vector")
        self.normals: NDArray[np.float64] = nrm.copy()
        self.offsets: NDArray[np.float64] = off.copy()
        self.normals.setflags(write=False)
        self.offsets.setflags(write=False)
        self._unit = nrm / length[:, None]
        self._unit_off = off / length
        self.samples = check_int(samples, "samples", 2)

    @classmethod
    def from_vertices(cls, vertices: ArrayLike, **kwargs: int) -> Corridor:
        """Corridor of a convex polygon given by its vertices in order (2D, either orientation).

        Raises
        ------
        InvalidInputError
            Fewer than 3 vertices, not 2D, zero area, or not convex.
        """
        v = as_float_array(vertices, "vertices", ndim=2)
        if v.shape[1] != 2 or v.shape[0] < 3:
            raise InvalidInputError(f"vertices must have shape (p >= 3, 2), got {v.shape}")
        nxt = np.roll(v, -1, axis=0)
        area = 0.5 * float(np.sum(v[:, 0] * nxt[:, 1] - nxt[:, 0] * v[:, 1]))
        if area == 0:
            raise InvalidInputError("the polygon has zero area")
        edge = nxt - v
        normals = np.c_[edge[:, 1], -edge[:, 0]] * np.sign(area)  # outward for either turn
        offsets = np.einsum("pd,pd->p", normals, v)
        slack = (v @ normals.T) - offsets[None, :]
        scale = np.abs(v).max() * np.linalg.norm(normals, axis=1).max()
        if (slack > 1e-9 * max(scale, 1.0)).any():
            raise InvalidInputError("the vertices do not form a convex polygon in order")
        return cls(normals, offsets, **kwargs)

    def terms(self, ctx: FormulationContext) -> ConstraintTerms:
        """``N̂ P ≤ ô`` for every deformed control point (``k(n+1)p`` rows)."""
        d = self._unit.shape[1]
        if ctx.dim != d:
            raise InvalidInputError(f"Corridor normals are {d}-D but the trajectory is {ctx.dim}-D")
        cp = ctx.control_points()
        npts = ctx.k * (ctx.degree + 1)
        lift = sp.kron(sp.identity(npts), sp.csr_matrix(self._unit), format="csr")
        mat = sp.csr_matrix(lift @ cp.matrix)
        rhs = np.tile(self._unit_off, npts) - lift @ cp.offset
        return ConstraintTerms(inequalities=[LinearRows(mat, rhs, name="corridor")])

    def violation(
        self, trajectory: PiecewiseBezier, problem: DeformationProblem | None = None
    ) -> float:
        """Largest half-space violation ``max_j (n̂_jᵀ α(t) − ô_j)`` over dense samples [m].

        With unit normals this is the distance past the worst boundary line (≤ 0 inside).
        """
        pts = segment_values(trajectory, 0, self.samples).reshape(-1, trajectory.dim)
        return float((pts @ self._unit.T - self._unit_off).max())
