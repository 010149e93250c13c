"""Example third-party plugins for btd-qp (used by the test suite).

``StayAboveFloor`` is the ten-line plugin of the docs: ``y(t) ≥ y_min`` on the whole horizon
through the y coordinates of the control points (convex hull). ``AccelerationPenalty`` adds a
least-squares cost ``w Σ ||a_i||²`` on the acceleration control points, to exercise cost terms.
"""

from __future__ import annotations

import numpy as np

from btd_qp.plugin import Constraint, ConstraintTerms, LeastSquares, LinearRows


class StayAboveFloor(Constraint):
    """``y(t) ≥ y_min`` for every t: ``−(Q + ε)_y ≤ −y_min`` on every control point."""

    kind = "linear"
    uses_targets = False

    def __init__(self, y_min: float) -> None:
        self.y_min = float(y_min)

    def terms(self, ctx):
        y = ctx.control_points().select(..., 1)
        return ConstraintTerms(
            inequalities=[LinearRows(-y.matrix, y.offset - self.y_min, name="floor")]
        )

    def violation(self, trajectory, problem=None):
        return float(self.y_min - trajectory.sample(4000)[1][:, 1].min())


class AccelerationPenalty(Constraint):
    """Cost ``weight · Σ_i ||a_i||²`` over the acceleration control points [1/s³ · m²/s⁴]."""

    kind = "linear"
    uses_targets = False

    def __init__(self, weight: float) -> None:
        self.weight = float(weight)

    def terms(self, ctx):
        acc = ctx.hodograph(2)
        return ConstraintTerms(costs=[LeastSquares(acc.matrix, -acc.offset, self.weight)])

    def violation(self, trajectory, problem=None):
        return 0.0

    @staticmethod
    def energy(trajectory) -> float:
        """``Σ_i ||a_i||²`` of a trajectory (what the cost penalises)."""
        return float(np.sum(trajectory.derivative(2).control_points ** 2))
