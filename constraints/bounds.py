"""Bounds on the velocity and acceleration of the deformed trajectory.

The ``r``-th time derivative of a degree-``n`` Bézier segment of duration ``h`` is a Bézier
curve of degree ``n − r`` whose control points (the hodograph control points) are linear in
the control points: ``v_i = (n/h)(Q_{i+1} − Q_i)``, ``a_i = (n(n−1)/h²)(Q_{i+2} − 2Q_{i+1} + Q_i)``.
The curve stays in the convex hull of its control points, and a norm ball is convex, so

    ||v_i|| ≤ v_max for every hodograph control point  ⇒  ||α'(t)|| ≤ v_max for every t.

The bound is exact at the segment ends (where the curve passes through its first and last
control points) and conservative in between.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar, Literal, overload

import numpy as np
from numpy.typing import NDArray

from btd_qp.bernstein import derivative_matrix
from btd_qp.plugin import Constraint, ConstraintTerms, FormulationContext, positive

from ._common import (
    SAFETY,
    check_int,
    check_norm,
    norm_ball,
    norm_ball_update,
    segment_values,
)

if TYPE_CHECKING:
    from btd_qp.problem import DeformationProblem
    from btd_qp.trajectory import PiecewiseBezier

__all__ = ["AccelerationBound", "VelocityBound"]


class _BoundName:
    """``bound`` under its physical name (``v_max``, ``a_max``): read-only, and the name the
    constructor's error messages use (set on the class as ``bound_name``)."""

    def __init__(self, doc: str) -> None:
        self.__doc__ = doc

    def __set_name__(self, owner: type[_DerivativeBound], name: str) -> None:
        self.name = name
        owner.bound_name = name

    @overload
    def __get__(self, obj: None, owner: Any = None) -> _BoundName: ...
    @overload
    def __get__(self, obj: _DerivativeBound, owner: Any = None) -> float: ...
    def __get__(self, obj: _DerivativeBound | None, owner: Any = None) -> float | _BoundName:
        return self if obj is None else obj.bound

    def __set__(self, obj: _DerivativeBound, value: float) -> None:
        raise AttributeError(f"{self.name} is read-only (construct a new bound)")


class _DerivativeBound(Constraint):
    """``||α^(r)(t)|| ≤ bound`` on the whole horizon, through the hodograph control points.

    A subclass sets ``order`` and ``quantity`` and names the bound with :class:`_BoundName`.
    """

    order: ClassVar[int] = 1
    quantity: ClassVar[str] = "derivative"
    bound_name: ClassVar[str] = "bound"
    uses_targets = False

    def __init__(self, bound: float, norm: int | str = 2, *, samples: int = 257) -> None:
        self.bound = positive(bound, self.bound_name)
        self.norm: Literal[2, "inf"] = check_norm(norm)
        self.samples = check_int(samples, "samples", 2)
        self._blocks: dict[tuple, NDArray[np.float64]] = {}  # per-segment maps, by layout

    @property
    def kind(self) -> Literal["linear", "conic"]:
        """``"conic"`` for the Euclidean norm (one SOC per control point), else ``"linear"``."""
        return "conic" if self.norm == 2 else "linear"

    def terms(self, ctx: FormulationContext) -> ConstraintTerms | None:
        """``||c_i|| ≤ bound·(1 − SAFETY)`` for every hodograph control point ``c_i``."""
        if ctx.degree < self.order:
            return None  # the derivative is identically zero inside every segment
        hod = ctx.hodograph(self.order)  # (k, n−r+1, d)
        flat = hod.reshape(hod.shape[0] * hod.shape[1], hod.shape[2])
        form = "2" if self.norm == 2 else "inf"
        rows, cones = norm_ball(flat, self._radius(), form, self.quantity)
        return ConstraintTerms(inequalities=rows, cones=cones)

    def update_terms(
        self, ctx: FormulationContext, previous: ConstraintTerms | None
    ) -> ConstraintTerms | None:
        """:meth:`terms` on the matrices of ``previous``: only the offsets move with the
        reference (the hodograph map is fixed by the layout)."""
        if previous is None or ctx.degree < self.order:
            return self.terms(ctx)
        form = "2" if self.norm == 2 else "inf"
        # the hodograph's offset (its control points at ε = 0) as one batched product of the
        # per-segment derivative matrices with the reference's control points (no product
        # with the whole lifted map; equal to ``ctx.hodograph(order).offset``)
        n, r, durations = ctx.degree, self.order, ctx.layout.durations
        key = (n, r, durations.tobytes())
        blocks = self._blocks.get(key)
        if blocks is None:
            if len(self._blocks) >= 16:
                self._blocks.clear()
            blocks = np.stack([derivative_matrix(n, float(h), r) for h in durations])
            self._blocks[key] = blocks
        offset = np.matmul(blocks, ctx.reference.control_points).ravel()
        rows, cones = norm_ball_update(
            previous.inequalities, previous.cones, offset, ctx.dim, self._radius(), form,
            owned=True,
        )  # fmt: skip
        return ConstraintTerms(inequalities=rows, cones=cones)

    def _radius(self) -> float:
        return self.bound * (1.0 - SAFETY)

    def violation(
        self, trajectory: PiecewiseBezier, problem: DeformationProblem | None = None
    ) -> float:
        """``max_t ||α^(r)(t)|| − bound`` over dense samples of every segment [m/s^r]."""
        if trajectory.degree < self.order:
            return -self.bound
        vals = segment_values(trajectory, self.order, self.samples)
        ord_ = 2 if self.norm == 2 else np.inf
        return float(np.linalg.norm(vals, ord=ord_, axis=-1).max() - self.bound)


class VelocityBound(_DerivativeBound):
    """Speed limit ``||α'(t)|| ≤ v_max`` over the whole horizon.

    Parameters
    ----------
    v_max : float
        Bound [m/s], ``> 0``.
    norm : {2, "inf"}
        ``2``: Euclidean speed, one second-order cone per hodograph control point
        (``kind = "conic"``). ``"inf"``: per-axis speed ``max_c |α'_c(t)| ≤ v_max``, two
        linear rows per coordinate and control point (``kind = "linear"``, any QP solver).
    samples : int, keyword-only
        Samples per segment used by :meth:`violation`.

    Notes
    -----
    Math: ``α'`` on segment ``l`` is the Bézier curve with control points
    ``v_i = (n/h_l)(P_{i+1} − P_i)``, ``P = Q + ε``; these are the rows of
    ``ctx.hodograph(1)``. Soundness: ``α'(t) = Σ_i B_{i,n−1}(u) v_i`` is a convex
    combination (``B ≥ 0``, ``Σ B = 1``) and the norm ball is convex, so the bound on every
    ``v_i`` bounds ``α'(t)`` for all ``t``. The bound is tightened by a relative ``1e-6``
    so that solver tolerances cannot push the true speed over ``v_max``. It is infeasible
    only when other constraints force a faster curve (e.g. hard targets farther apart than
    ``v_max`` times their time gap, or a preserved end velocity above ``v_max``).

    Examples
    --------
    >>> import btd_qp.constraints as constraints
    >>> constraints.VelocityBound(2.0).kind, constraints.VelocityBound(2.0, norm="inf").kind
    ('conic', 'linear')
    """

    order = 1
    quantity = "velocity"

    v_max = _BoundName("The bound [m/s].")

    def __init__(self, v_max: float, norm: int | str = 2, *, samples: int = 257) -> None:
        super().__init__(v_max, norm, samples=samples)


class AccelerationBound(_DerivativeBound):
    """Acceleration limit ``||α''(t)|| ≤ a_max`` over the whole horizon.

    Parameters
    ----------
    a_max : float
        Bound [m/s²], ``> 0``.
    norm : {2, "inf"}
        ``2``: Euclidean norm, second-order cones (``kind = "conic"``). ``"inf"``: per-axis
        bound, linear rows (``kind = "linear"``).
    samples : int, keyword-only
        Samples per segment used by :meth:`violation`.

    Notes
    -----
    Math: the control points of ``α''`` on segment ``l`` are
    ``a_i = (n(n−1)/h_l²)(P_{i+2} − 2P_{i+1} + P_i)`` (rows of ``ctx.hodograph(2)``); the
    same convex-hull argument as :class:`VelocityBound` makes the bound hold for every
    ``t``. At a joint ``α''`` may jump (the curve is C1): both one-sided values are
    bounded. For degree ``n < 2`` the acceleration is zero inside every segment and the
    plugin adds nothing.
    """

    order = 2
    quantity = "acceleration"

    a_max = _BoundName("The bound [m/s²].")

    def __init__(self, a_max: float, norm: int | str = 2, *, samples: int = 257) -> None:
        super().__init__(a_max, norm, samples=samples)
