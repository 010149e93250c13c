"""btd-qp: Bézier Trajectory Deformation as convex optimisation.

Implements Hilario, Montés, Mora, Falcó, "Real-time Bézier Trajectory Deformation for
Potential Fields Planning Methods", IROS 2011, with the corrections recorded in the
project's design notes (continuity in time, scaling, singular layouts).

Main entry points
-----------------
PiecewiseBezier
    k concatenated Bézier segments of degree n in d dimensions.
deform
    One deformation with any method (closed form, cvxpy, qpsolvers), plugins allowed.
DeformationOperator
    The precomputed solution map of a fixed layout (the paper's offline ``D⁻¹``).
cross_check
    Every installed method against the closed form.
"""

from __future__ import annotations

from . import exceptions
from .backends import available_methods, conic_methods
from .bernstein import bernstein_basis, bernstein_gram, de_casteljau, derivative_matrix
from .kkt import KKTSystem, kkt_blocks
from .operator import DeformationOperator
from .options import LayoutOptions
from .plugin import Constraint, ConstraintTerms, FormulationContext
from .problem import DeformationLayout, DeformationProblem
from .solve import CrossCheckReport, CrossCheckRow, DeformationResult, cross_check, deform
from .trajectory import PiecewiseBezier

__version__ = "0.1.0"

__all__ = [
    "Constraint",
    "ConstraintTerms",
    "CrossCheckReport",
    "CrossCheckRow",
    "DeformationLayout",
    "DeformationOperator",
    "DeformationProblem",
    "DeformationResult",
    "FormulationContext",
    "KKTSystem",
    "LayoutOptions",
    "PiecewiseBezier",
    "__version__",
    "available_methods",
    "bernstein_basis",
    "bernstein_gram",
    "conic_methods",
    "cross_check",
    "de_casteljau",
    "deform",
    "derivative_matrix",
    "exceptions",
    "kkt_blocks",
]
