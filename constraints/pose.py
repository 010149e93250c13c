"""Fix the robot's start pose: position and heading (docs/design.md, fact 7)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from btd_qp.exceptions import ConfigurationError, InvalidInputError
from btd_qp.plugin import Constraint, ConstraintTerms, FormulationContext, LinearRows

from ._common import check_fraction, weighted_rows

if TYPE_CHECKING:
    from btd_qp.problem import DeformationLayout, DeformationProblem
    from btd_qp.trajectory import PiecewiseBezier

__all__ = ["PinStartPose"]

# A hard target closer than this fraction of the first segment's duration is "at the start".
_AT_START = 1e-9


def _hard_target_at_start(layout: DeformationLayout) -> bool:
    tt = layout.target_times[layout.hard]
    return bool(
        tt.size and np.any(np.abs(tt - layout.breakpoints[0]) <= _AT_START * layout.durations[0])
    )


class PinStartPose(Constraint):
    """Start position and heading of the deformed trajectory equal the reference's.

    Parameters
    ----------
    forward : bool, keyword-only
        Also require the start velocity to point forward along the reference's, with at least
        ``min_speed_fraction`` of its speed (one linear inequality). Without it the heading is
        fixed only up to sign and the start speed may reach 0 (then the rows are all
        equalities and ``method="kkt"`` applies).
    min_speed_fraction : float, keyword-only
        ``f ∈ (0, 1]`` of the forward condition (default 0.1).

    Notes
    -----
    With ``w = α'(τ_0)`` the reference's start velocity and ``v_0 = (n/h_0)(P_1 − P_0)`` the
    deformed one (row ``(0, 0)`` of ``ctx.hodograph(1)``):

    * position: ``P_0^(1) = Q_0^(1)``, i.e. ``ε_0^(1) = 0`` (``d`` equality rows);
    * heading: ``v_0 ∥ w``: in 2D the cross product ``w_x v_{0,y} − w_y v_{0,x} = 0``; in ``d``
      dimensions ``Uᵀ v_0 = 0`` for an orthonormal basis ``U`` of ``w``'s orthogonal
      complement (``d − 1`` rows, full rank);
    * forward: ``ŵᵀ v_0 ≥ f ||w||``.

    Together: ``v_0 = λ w`` with ``λ ≥ f > 0``, so the start heading is exactly the
    reference's. This is a relaxation of eq. (8) at the start (the speed may change, the
    direction may not) plus the pin of fact 7. Rows that the layout already imposes are left
    out so the equality rows stay independent: the position rows when the layout has
    ``pin_start=True`` or a hard target at ``τ_0`` (that target then fixes the position — to
    the reference's start only if its vector is zero), the heading and forward rows when the
    layout preserves the start velocity (``fix_end_velocity`` ``True``/``"both"``/``"start"``).
    Use ``fix_end_velocity="end"`` or ``"none"`` to let the start speed vary.

    Raises (from :meth:`terms`) ConfigurationError if the reference's start velocity is zero:
    the heading is then undefined.
    """

    kind = "linear"
    uses_targets = False

    def __init__(self, *, forward: bool = True, min_speed_fraction: float = 0.1) -> None:
        self.forward = bool(forward)
        self.min_speed_fraction = check_fraction(min_speed_fraction, "min_speed_fraction")

    @staticmethod
    def _start_velocity(reference: PiecewiseBezier) -> NDArray[np.float64]:
        return reference.derivative(1).control_points[0, 0]

    def terms(self, ctx: FormulationContext) -> ConstraintTerms | None:
        """Equalities for position and heading, and the forward inequality (see notes)."""
        lay = ctx.layout
        eqs: list[LinearRows] = []
        ineqs: list[LinearRows] = []
        if not lay.holds_start_position and not _hard_target_at_start(lay):
            start = ctx.control_points().select(0, 0)  # (d,)
            eqs.append(
                LinearRows(
                    start.matrix,
                    ctx.reference.control_points[0, 0] - start.offset,
                    name="start position",
                )
            )
        if not lay.holds_start_velocity:
            w = self._start_velocity(ctx.reference)
            speed = float(np.linalg.norm(w))
            if speed <= 1e-12 * max(1.0, float(np.abs(ctx.reference.control_points).max())):
                raise ConfigurationError(
                    "PinStartPose: the reference's start velocity is zero, so its heading is "
                    "undefined; start from a moving reference or fix the start velocity "
                    "(fix_end_velocity=True)."
                )
            v0 = ctx.hodograph(1).select(slice(0, 1), 0)  # (1, d)
            what = w / speed
            if ctx.dim >= 2:
                comp = sla.null_space(what[None, :]).T  # (d−1, d), orthonormal
                mat, off = weighted_rows(v0, comp[:, None, :])
                eqs.append(LinearRows(mat, -off, name="start heading"))
            if self.forward:
                mat, off = weighted_rows(v0, -what[None, None, :])
                ineqs.append(
                    LinearRows(mat, -self.min_speed_fraction * speed - off, name="start forward")
                )
        if not eqs and not ineqs:
            return None
        return ConstraintTerms(equalities=eqs, inequalities=ineqs)

    def violation(
        self, trajectory: PiecewiseBezier, problem: DeformationProblem | None = None
    ) -> float:
        """Largest of: start position error [m], heading error [rad], forward shortfall [m/s].

        Needs ``problem`` (the reference). Equalities are measured as absolute errors, so a
        held pose gives a value at the solver's tolerance, not below 0.
        """
        if problem is None:
            raise InvalidInputError("PinStartPose.violation needs the problem (its reference)")
        ref = problem.trajectory
        out = []
        if not _hard_target_at_start(problem.layout):
            out.append(
                float(np.linalg.norm(trajectory.control_points[0, 0] - ref.control_points[0, 0]))
            )
        w = self._start_velocity(ref)
        v0 = self._start_velocity(trajectory)
        speed = float(np.linalg.norm(w))
        if speed > 0:
            what = w / speed
            along = float(what @ v0)
            perp = float(np.linalg.norm(v0 - along * what))
            out.append(
                abs(float(np.arctan2(perp, along)))
                if self.forward
                else abs(float(np.arctan2(perp, abs(along))))
            )
            if self.forward:
                out.append(self.min_speed_fraction * speed - along)
        return max(out, default=0.0)
