"""Constraint plugins for btd-qp: convex terms on the control-point displacements ``ε``.

Each plugin is a :class:`Constraint` whose ``terms(ctx)`` returns linear rows, second-order
cones or least-squares costs on ``x = ε.ravel()``, built from the affine maps of the
:class:`~btd_qp.plugin.FormulationContext`; ``kind`` says whether a QP solver can take it.
Every bound on a nonconvex quantity is a convex *surrogate with a proof* (see each class): by
the convex-hull property of Bézier curves, bounds on (hodograph) control points bound the
whole curve. ``violation(trajectory, problem)`` measures the real quantity by dense sampling.

Use them directly, ``btd_qp.deform(traj, times, targets, "cvxpy:CLARABEL",
constraints=[CurvatureBound(0.5), VelocityBound(2.0)])``, or discover them (and third-party
ones) through the entry-point group ``btd_qp.constraints``:
``btd_qp.plugin.discover_constraints()["curvature"]``.

=================  ==========================================  ======================
plugin             condition (whole horizon)                   kind
=================  ==========================================  ======================
CurvatureBound     ``κ(t) ≤ κ_max`` (2D/3D)                    conic (linear=True)
LengthBound        arc length ``≤ L``                          conic (linear=True)
VelocityBound      ``||α'(t)|| ≤ v_max``                       conic (norm="inf")
AccelerationBound  ``||α''(t)|| ≤ a_max``                      conic (norm="inf")
Corridor           ``N α(t) ≤ o``                              linear
CircleClearance    ``||α(t) − c_j|| ≥ r_j + margin``           linear
SoftTargets        targets penalised, not imposed              linear (kkt works)
TargetTolerance    ``||S(t_j) − T_j|| ≤ r``                    conic (norm="inf")
PinStartPose       start position and heading kept             linear
SmoothnessCost     cost ``w ∫ ||Δ^(r)||² dt`` on the change    linear (kkt works)
=================  ==========================================  ======================

Writing a plugin, in ten lines::

    import numpy as np
    from btd_qp.plugin import Constraint, ConstraintTerms, LinearRows

    class StayAboveFloor(Constraint):            # y(t) ≥ y_min on the whole horizon
        kind = "linear"                          # no cones: any QP solver can take it
        def __init__(self, y_min): self.y_min = float(y_min)
        def terms(self, ctx):                    # rows on x = ε.ravel(), via affine maps
            y = ctx.control_points().select(..., 1)   # y of every control point: M x + o
            return ConstraintTerms(inequalities=[LinearRows(-y.matrix, y.offset - self.y_min)])
        def violation(self, traj, problem=None):      # the real quantity, ≤ 0 when it holds
            return float(self.y_min - traj.sample(4000)[1][:, 1].min())

Register it for discovery in your package's ``pyproject.toml``::

    [project.entry-points."btd_qp.constraints"]
    floor = "my_package:StayAboveFloor"

See ``docs/plugins.md`` for the rules (shapes that depend only on the layout, ``kind``,
``target_weights``) and the real-time path :class:`btd_qp.compiled.CompiledDeformation`.
"""

from __future__ import annotations

from btd_qp.plugin import Constraint, ConstraintTerms, discover_constraints

from .bounds import AccelerationBound, VelocityBound
from .clearance import CircleClearance
from .corridor import Corridor
from .curvature import CurvatureBound, curvature_samples
from .length import LengthBound, control_polygon_length
from .pose import PinStartPose
from .smoothness import SmoothnessCost
from .targets import SoftTargets, TargetTolerance

__all__ = [
    "AccelerationBound",
    "CircleClearance",
    "Constraint",
    "ConstraintTerms",
    "Corridor",
    "CurvatureBound",
    "LengthBound",
    "PinStartPose",
    "SmoothnessCost",
    "SoftTargets",
    "TargetTolerance",
    "VelocityBound",
    "control_polygon_length",
    "curvature_samples",
    "discover_constraints",
]
