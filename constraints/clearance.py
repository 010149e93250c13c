"""Clearance from circular (spherical) obstacles through separating half-planes."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from btd_qp.exceptions import InvalidInputError
from btd_qp.plugin import Constraint, ConstraintTerms, FormulationContext, LinearRows, positive

from ._common import as_points, as_radii, check_int, segment_values, weighted_rows

if TYPE_CHECKING:
    from btd_qp.problem import DeformationProblem
    from btd_qp.trajectory import PiecewiseBezier

__all__ = ["CircleClearance"]


def _orthogonal(vectors: NDArray[np.float64]) -> NDArray[np.float64]:
    """A unit vector orthogonal to each row of ``vectors`` (shape (r, d), d ≥ 2)."""
    d = vectors.shape[1]
    out = np.zeros_like(vectors)
    for i, v in enumerate(vectors):
        nv = np.linalg.norm(v)
        if nv == 0:
            out[i, 0] = 1.0
            continue
        if d == 2:
            out[i] = np.array([-v[1], v[0]]) / nv
            continue
        e = np.zeros(d)
        e[int(np.argmin(np.abs(v)))] = 1.0
        w = e - (e @ v) / nv**2 * v
        out[i] = w / np.linalg.norm(w)
    return out


class CircleClearance(Constraint):
    """Keep the deformed curve at least ``radius + margin`` from each obstacle centre.

    Parameters
    ----------
    centers : array_like, shape (p, d) or (d,)
        Obstacle centres [m].
    radii : float or array_like, shape (p,)
        Obstacle radii [m], ``> 0``.
    margin : float
        Extra clearance [m], ``≥ 0`` (e.g. the robot's radius).
    samples : int, keyword-only
        Samples per segment to locate the reference's closest points and to measure
        :meth:`violation`.

    Notes
    -----
    The set ``{p : ||p − c|| ≥ r}`` is not convex; it is replaced, per obstacle ``j`` and
    segment ``l``, by a half-space that excludes the disc:

    * ``p*`` = the point of the *reference* segment closest to ``c_j`` (dense samples);
    * ``n = (p* − c_j)/||p* − c_j||`` the unit normal pointing away from the obstacle (if the
      reference passes through the centre, the normal is taken perpendicular to the
      reference's tangent there);
    * every deformed control point of the segment on the safe side:
      ``nᵀ(P_i^(l) − c_j) ≥ r_j + margin``  (``n + 1`` linear rows per pair).

    Soundness: the segment lies in the convex hull of its control points, which lies in the
    half-space ``{p : nᵀ(p − c_j) ≥ r_j + margin}``; every point of that half-space is at
    distance ``≥ r_j + margin`` from ``c_j``. This holds for any unit ``n``; the reference
    only chooses a good one. Convex (linear, ``kind = "linear"``) and conservative: the
    half-space cuts away everything behind the tangent line, not just the disc.

    When it is infeasible: when the half-space contradicts other constraints — a hard target
    (or the preserved start/end pose) on the wrong side of one of the lines, a segment that
    must wrap around an obstacle (its control points cannot all sit in one half-plane:
    use more, shorter segments), or two obstacles whose half-planes for the same segment do
    not intersect (a gap between them narrower than the segment can pass straight through).
    Far obstacles add rows that never bind.
    """

    kind = "linear"
    uses_targets = False

    def __init__(
        self,
        centers: ArrayLike,
        radii: float | ArrayLike,
        margin: float = 0.0,
        *,
        samples: int = 129,
    ) -> None:
        self.centers = as_points(centers, "centers")
        self.radii = as_radii(radii, "radii", self.centers.shape[0])
        self.margin = positive(margin, "margin", allow_zero=True)
        self.samples = check_int(samples, "samples", 2)
        for arr in (self.centers, self.radii):
            arr.setflags(write=False)

    def normals(self, reference: PiecewiseBezier) -> NDArray[np.float64]:
        """Unit normals of the separating half-planes, shape (p, k, d) (see the notes)."""
        d = reference.dim
        if self.centers.shape[1] != d:
            raise InvalidInputError(
                f"CircleClearance centers are {self.centers.shape[1]}-D but the trajectory is {d}-D"
            )
        if d < 2:
            raise InvalidInputError("CircleClearance needs dimension >= 2")
        pts = segment_values(reference, 0, self.samples)  # (k, S, d)
        diff = pts[None] - self.centers[:, None, None, :]  # (p, k, S, d)
        dist = np.linalg.norm(diff, axis=-1)
        idx = np.argmin(dist, axis=2)  # (p, k)
        vec = np.take_along_axis(diff, idx[..., None, None], axis=2)[:, :, 0]  # (p, k, d)
        length = np.linalg.norm(vec, axis=-1)
        scale = max(1.0, float(self.radii.max()))
        normals = vec / np.where(length > 0, length, 1.0)[..., None]
        degenerate = length <= 1e-12 * scale
        if degenerate.any():
            vel = segment_values(reference, 1, self.samples)  # (k, S, d)
            j, seg = np.nonzero(degenerate)
            tangent = vel[seg, idx[j, seg]]
            normals[j, seg] = _orthogonal(tangent)
        return normals

    def terms(self, ctx: FormulationContext) -> ConstraintTerms:
        """``−nᵀ P_i ≤ −(nᵀc + r + margin)`` per obstacle, segment and control point."""
        n1, k, d = ctx.degree + 1, ctx.k, ctx.dim
        nrm = self.normals(ctx.reference)  # (p, k, d)
        cp = ctx.control_points().reshape(k * n1, d)
        weights = -np.repeat(nrm, n1, axis=1)  # (p, k(n+1), d)
        mat, off = weighted_rows(cp, weights)
        level = np.einsum("pkd,pd->pk", nrm, self.centers) + (self.radii + self.margin)[:, None]
        rhs = -np.repeat(level, n1, axis=1).ravel() - off
        return ConstraintTerms(inequalities=[LinearRows(mat, rhs, name="clearance")])

    def violation(
        self, trajectory: PiecewiseBezier, problem: DeformationProblem | None = None
    ) -> float:
        """``max_j (r_j + margin − min_t ||α(t) − c_j||)`` over dense samples [m]."""
        pts = segment_values(trajectory, 0, self.samples).reshape(-1, trajectory.dim)
        dist = np.linalg.norm(pts[None, :, :] - self.centers[:, None, :], axis=-1).min(axis=1)
        return float(np.max(self.radii + self.margin - dist))
