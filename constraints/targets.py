"""Relaxations of the target constraints (eq. 9): soft targets and tolerance balls.

Both give the deformation the freedom that inequality constraints need: with ``n = 2`` and one
hard target per segment the BTD constraints alone fix ``ε`` (docs/design.md, fact 1), so any
further inequality is either already satisfied or infeasible.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from btd_qp.exceptions import InvalidInputError
from btd_qp.plugin import (
    Constraint,
    ConstraintTerms,
    FormulationContext,
    as_float_array,
    positive,
    show,
)

from ._common import SAFETY, check_indices, check_norm, norm_ball, resolve_indices

if TYPE_CHECKING:
    from btd_qp.problem import DeformationProblem
    from btd_qp.trajectory import PiecewiseBezier

__all__ = ["SoftTargets", "TargetTolerance"]


def _weights_for(indices: NDArray[np.intp] | None, m: int, value: NDArray, owner: str) -> NDArray:
    """``value`` on the selected targets, ``inf`` (unchanged: hard) elsewhere."""
    idx = resolve_indices(indices, m, owner)
    out = np.full(m, np.inf)
    out[idx] = value if value.ndim == 0 else value[: idx.size]
    return out


class SoftTargets(Constraint):
    """Make the targets soft: penalise ``w_j ||S_ε(α(t_j)) − T_j||²`` instead of imposing them.

    Parameters
    ----------
    weight : float or array_like, shape (m,) or (len(indices),)
        Penalty weights ``w_j`` [1/s], finite and ``> 0``. The cost becomes
        ``∫ ||S_ε − α||² dt + Σ_j w_j ||S_ε(α(t_j)) − T_j||²`` (eq. 4 plus penalties), so
        ``w_j`` trades metres² of missed target against metres²·seconds of deformation.
    indices : sequence of int, optional, keyword-only
        Which targets become soft (default: all); the others keep their weight.

    Notes
    -----
    Only :meth:`target_weights` is overridden; no rows are added, so the problem stays an
    equality-constrained QP and ``method="kkt"`` solves it in closed form. Soft targets never
    make a problem infeasible. :meth:`violation` is always 0 (there is nothing to violate).
    When several plugins set weights, the element-wise minimum wins (a released target stays
    released).
    """

    kind = "linear"
    uses_targets = False

    def __init__(self, weight: float | ArrayLike, *, indices: ArrayLike | None = None) -> None:
        w = as_float_array(weight, "weight", ndim=(0, 1))
        if w.size == 0 or (w <= 0).any():
            raise InvalidInputError(f"weight must be finite and > 0, got {show(weight)}")
        self.weight: NDArray[np.float64] = w.copy()
        self.indices = check_indices(indices)
        if self.indices is not None and w.ndim == 1 and w.shape[0] != self.indices.size:
            raise InvalidInputError(
                f"weight has {w.shape[0]} entries but indices selects {self.indices.size} targets"
            )

    def target_weights(self, m: int) -> NDArray[np.float64]:
        """Weights ``w`` on the selected targets, ``inf`` elsewhere; shape (m,)."""
        if self.indices is None and self.weight.ndim == 1 and self.weight.shape[0] != m:
            raise InvalidInputError(
                f"SoftTargets has {self.weight.shape[0]} weights but the problem has {m} targets"
            )
        return _weights_for(self.indices, m, self.weight, "SoftTargets")

    def terms(self, ctx: FormulationContext) -> None:
        """Nothing: the weights do all the work."""
        return None

    def violation(
        self, trajectory: PiecewiseBezier, problem: DeformationProblem | None = None
    ) -> float:
        """Always 0: a soft target is a cost, not a constraint."""
        return 0.0


class TargetTolerance(Constraint):
    """Reach each target within a radius: ``||S_ε(α(t_j)) − T_j|| ≤ r``.

    Parameters
    ----------
    radius : float
        Tolerance ``r`` [m], ``> 0``.
    norm : {2, "inf"}
        ``2``: Euclidean ball, one second-order cone per target (``kind = "conic"``).
        ``"inf"``: box ``|S_c − T_c| ≤ r`` per coordinate (``kind = "linear"``).
    indices : sequence of int, optional, keyword-only
        Which targets get the tolerance (default: all); the others keep their weight.

    Notes
    -----
    The selected targets are released (:meth:`target_weights` returns 0 for them, so their
    equality rows leave ``A``) and replaced by the convex constraint on the affine map
    ``ctx.target_residual()``. The deformation then costs only what is needed to come within
    ``r`` — it stops on the boundary of each ball it must move towards. The radius is
    tightened by a relative ``1e-6`` for solver tolerances. Infeasible only together with
    other constraints that keep the curve away from a ball (e.g. a corridor that does not
    meet it).
    """

    uses_targets = True

    def __init__(
        self, radius: float, norm: int | str = 2, *, indices: ArrayLike | None = None
    ) -> None:
        self.radius = positive(radius, "radius")
        self.norm: Literal[2, "inf"] = check_norm(norm)
        self.indices = check_indices(indices)

    @property
    def kind(self) -> Literal["linear", "conic"]:
        """``"conic"`` for the Euclidean ball, ``"linear"`` for the box."""
        return "conic" if self.norm == 2 else "linear"

    def target_weights(self, m: int) -> NDArray[np.float64]:
        """0 (released) on the selected targets, ``inf`` elsewhere; shape (m,)."""
        return _weights_for(self.indices, m, np.asarray(0.0), "TargetTolerance")

    def terms(self, ctx: FormulationContext) -> ConstraintTerms | None:
        """One ball per selected target on ``S_ε(α(t_j)) − T_j``."""
        m = ctx.target_times.shape[0]
        if m == 0:
            return None
        idx = resolve_indices(self.indices, m, "TargetTolerance")
        res = ctx.target_residual().select(idx)  # (len(idx), d)
        form = "2" if self.norm == 2 else "inf"
        rows, cones = norm_ball(res, self.radius * (1.0 - SAFETY), form, "target tolerance")
        return ConstraintTerms(inequalities=rows, cones=cones)

    def violation(
        self, trajectory: PiecewiseBezier, problem: DeformationProblem | None = None
    ) -> float:
        """``max_j ||S(t_j) − T_j|| − r`` over the selected targets [m] (needs ``problem``)."""
        if problem is None:
            raise InvalidInputError(
                "TargetTolerance.violation needs the problem (its target times and targets)"
            )
        idx = resolve_indices(self.indices, problem.layout.m, "TargetTolerance")
        if idx.size == 0:
            return -self.radius
        err = trajectory(problem.target_times[idx]) - problem.targets[idx]
        ord_ = 2 if self.norm == 2 else np.inf
        return float(np.linalg.norm(err, ord=ord_, axis=1).max() - self.radius)
