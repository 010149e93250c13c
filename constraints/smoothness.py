"""A smoothness cost on the deformation: ``w ∫ ||Δ^(r)(t)||² dt`` (exact, closed form).

The minimal-change cost of BTD, ``∫ ||Δ(t)||² dt`` with ``Δ = S_ε(α) − α`` (eq. 4), says
nothing about how the change bends: with freedom (degree ≥ 3) a moved target becomes a spike.
Penalising the ``r``-th derivative of the displacement curve spreads the change smoothly
(``r = 2``: acceleration, ``r = 3``: jerk). The term is a positive-semidefinite quadratic form,
block-diagonal per segment and identical per coordinate, so it joins the Gram matrix ``M`` of
the KKT system: the closed form (``method="kkt"``), the operator, every QP backend and the
compiled re-solve stay exact.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from btd_qp.exceptions import ConfigurationError, InvalidInputError
from btd_qp.plugin import Constraint, ConstraintTerms, FormulationContext, positive, show

if TYPE_CHECKING:
    from btd_qp.problem import DeformationProblem
    from btd_qp.trajectory import PiecewiseBezier

__all__ = ["SmoothnessCost"]


class SmoothnessCost(Constraint):
    """Add ``w ∫ ||Δ^(r)(t)||² dt`` to the cost, ``Δ`` the displacement curve (control points ε).

    Parameters
    ----------
    order : int
        Derivative order ``r ≥ 1`` (``2``: acceleration of the change, ``3``: its jerk), at
        most the degree of the segments.
    weight : float
        ``w > 0`` [s^(2r)]: the term then has the units of the minimal-change cost
        ``∫ ||Δ||² dt`` [m²·s]. Changing the time unit by a factor ``a`` needs
        ``w → a^(2r) w`` for the same deformation (docs/design.md, fact 5).

    Notes
    -----
    Exact: on each segment ``∫ ||Δ^(r)||² dt = Σ_c ε_cᵀ h^(1−2r) D_rᵀ M_{n−r} D_r ε_c`` with
    ``D_r`` the hodograph map and ``M_{n−r}`` the Bernstein Gram matrix
    (:func:`btd_qp.bernstein.hodograph_gram`); the integral is over the horizon, segment by
    segment (derivatives of order ``≥ 2`` may jump at the joints). The term is carried by the
    layout (:meth:`layout_options` → the layout option ``smoothness``), as
    :class:`~btd_qp.constraints.SoftTargets` carries target weights, so :meth:`terms` adds
    nothing. The same cost without the plugin: ``deform(..., smoothness={r: w})`` or
    ``DeformationOperator(..., smoothness={r: w})``. Several instances add up.
    """

    kind = "linear"
    uses_targets: ClassVar[bool] = False

    def __init__(self, order: int = 2, weight: float = 1.0) -> None:
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
            raise InvalidInputError(f"order must be an integer >= 1, got {show(order)}")
        self.order = int(order)
        self.weight = positive(weight, "weight")

    def layout_options(self) -> dict[str, Any]:
        """``{"smoothness": ((r, w),)}``: the cost joins the layout's ``M``."""
        return {"smoothness": ((self.order, self.weight),)}

    def terms(self, ctx: FormulationContext) -> ConstraintTerms | None:
        """Nothing: the layout carries the cost. Checks that it does.

        Raises
        ------
        ConfigurationError
            The problem's layout was built without this plugin's cost (e.g. a layout made by
            hand and passed to ``build_program``); use :func:`btd_qp.deform`,
            :class:`~btd_qp.compiled.CompiledDeformation` or
            ``DeformationLayout.with_plugins``.
        """
        carried = dict(ctx.layout.options.smoothness).get(self.order, 0.0)
        if carried < self.weight * (1.0 - 1e-12):
            raise ConfigurationError(
                f"SmoothnessCost(order={self.order}, weight={self.weight:g}): the problem's layout "
                f"carries smoothness weight {carried:g} for this order, so the cost would be "
                "missing. Build the layout with the plugins (deform, CompiledDeformation or "
                "DeformationLayout.with_plugins)."
            )
        return None

    def value(self, trajectory: PiecewiseBezier, reference: PiecewiseBezier) -> float:
        """``w ∫ ||(trajectory − reference)^(r)||² dt`` [m²·s], exact."""
        if trajectory.control_points.shape != reference.control_points.shape:
            raise InvalidInputError("trajectory and reference must have the same shape")
        delta = trajectory.with_control_points(trajectory.control_points - reference.control_points)
        return self.weight * delta.derivative_energy(self.order)

    def violation(
        self, trajectory: PiecewiseBezier, problem: DeformationProblem | None = None
    ) -> float:
        """Always 0: a cost, not a constraint (see :meth:`value`)."""
        return 0.0
