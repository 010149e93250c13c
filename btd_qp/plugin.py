"""The constraint-plugin contract: how a plugin adds terms to a BTD problem.

A plugin is a :class:`Constraint` subclass. Given a :class:`FormulationContext`, it returns
:class:`ConstraintTerms` — linear equalities/inequalities, second-order cones, least-squares
cost terms — expressed on the stacked unknown ``x = ε.ravel()`` (C order, ``ε`` of shape
``(k, n+1, d)``) through the affine maps the context exposes. The core assembles them into one
problem for whatever backend is asked; nothing in a plugin depends on a solver.

Writing a plugin (the whole interface)::

    from btd_qp.plugin import Constraint, ConstraintTerms, LinearRows

    class StayAboveFloor(Constraint):
        kind = "linear"                               # "conic" if it returns cones
        def __init__(self, y_min): self.y_min = y_min
        def terms(self, ctx):
            cp = ctx.control_points()                 # AffineMap, shape (k, n+1, d)
            y = cp.select(..., 1)                     # rows: y of every control point
            return ConstraintTerms(inequalities=[LinearRows(-y.matrix, y.offset - self.y_min,
                                                            name="floor")])  # -y <= -y_min
        def violation(self, trajectory, problem=None):
            return float(self.y_min - trajectory.sample(2000)[1][:, 1].min())

By the convex-hull property of Bézier curves, bounds on control points bound the whole curve.

Helpers a plugin may use (public, stable): :func:`as_float_array`, :func:`positive` and
:func:`check_rtol` (the input checks of the core, raising
:class:`~btd_qp.exceptions.InvalidInputError`) and
:func:`block_diagonal` (per-segment matrices into one sparse block-diagonal matrix), and
:func:`show` (a value for an error message: ``100``, not ``np.float64(100.0)``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ._accel import compiled_module
from ._validation import as_float_array, check_rtol, positive, show
from .bernstein import derivative_matrix
from .problem import block_diagonal

if TYPE_CHECKING:
    from .problem import DeformationProblem
    from .trajectory import PiecewiseBezier

__all__ = [
    "AffineMap",
    "Constraint",
    "ConstraintTerms",
    "FormulationContext",
    "LeastSquares",
    "LinearRows",
    "SecondOrderCones",
    "as_float_array",
    "block_diagonal",
    "check_rtol",
    "compiled_module",
    "discover_constraints",
    "positive",
    "show",
]


@dataclass(frozen=True)
class AffineMap:
    """An affine function of ``x``: ``value(x) = (matrix @ x + offset).reshape(shape)``.

    Attributes
    ----------
    matrix : scipy.sparse.csr_matrix, shape (prod(shape), n_vars)
    offset : ndarray, shape (prod(shape),)
    shape : tuple of int
        E.g. ``(k, n+1, d)`` for control points, ``(p, d)`` for curve points.
    """

    matrix: sp.csr_matrix
    offset: NDArray[np.float64]
    shape: tuple[int, ...]

    def __call__(self, x: ArrayLike) -> NDArray[np.float64]:
        """Evaluate at ``x`` (shape (n_vars,))."""
        return (self.matrix @ np.asarray(x, dtype=np.float64) + self.offset).reshape(self.shape)

    def select(self, *index: Any) -> AffineMap:
        """Sub-map of the entries ``value[index]`` (numpy indexing), flattened to 1-D rows."""
        ids = np.arange(int(np.prod(self.shape))).reshape(self.shape)[index]
        ids = np.atleast_1d(ids)
        flat = ids.ravel()
        return AffineMap(self.matrix[flat], self.offset[flat], ids.shape)

    def reshape(self, *shape: int) -> AffineMap:
        """Same rows, another shape."""
        return AffineMap(self.matrix, self.offset, tuple(np.empty(self.shape).reshape(shape).shape))


@dataclass(frozen=True)
class LinearRows:
    """Rows ``matrix @ x (=|<=) rhs``; shape (r, n_vars) and (r,)."""

    matrix: sp.spmatrix
    rhs: NDArray[np.float64]
    name: str = ""


@dataclass(frozen=True)
class SecondOrderCones:
    """A batch of ``p`` cones ``||F_i x + g_i||₂ ≤ c_i · x + e_i``, each of dimension ``q``.

    Attributes
    ----------
    F : sparse, shape (p·q, n_vars)  (rows of cone ``i`` are ``i·q … i·q+q−1``)
    g : ndarray, shape (p·q,)
    c : sparse, shape (p, n_vars)
    e : ndarray, shape (p,)
    dim : int
        ``q``.
    """

    F: sp.spmatrix
    g: NDArray[np.float64]
    c: sp.spmatrix
    e: NDArray[np.float64]
    dim: int
    name: str = ""

    @property
    def count(self) -> int:
        """Number of cones ``p``."""
        return int(self.e.shape[0])


@dataclass(frozen=True)
class LeastSquares:
    """Cost term ``weight · ||F x − g||²`` (convex), F shape (r, n_vars), g shape (r,)."""

    F: sp.spmatrix
    g: NDArray[np.float64]
    weight: float = 1.0
    name: str = ""


@dataclass
class ConstraintTerms:
    """What one plugin contributes. Empty lists mean nothing of that kind."""

    equalities: list[LinearRows] = field(default_factory=list)
    inequalities: list[LinearRows] = field(default_factory=list)
    cones: list[SecondOrderCones] = field(default_factory=list)
    costs: list[LeastSquares] = field(default_factory=list)

    def is_linear(self) -> bool:
        """True when no cone is present (a QP solver can take it)."""
        return not self.cones


class FormulationContext:
    """What a plugin sees: the problem and affine maps onto ``x = ε.ravel()``.

    Parameters
    ----------
    problem : DeformationProblem
    """

    def __init__(self, problem: DeformationProblem) -> None:
        self.problem = problem
        self.reference: PiecewiseBezier = problem.trajectory
        self.layout = problem.layout
        self.dim: int = problem.dim
        self.k: int = problem.layout.k
        self.degree: int = problem.layout.degree
        self.n_vars: int = problem.n_vars
        self.target_times = problem.target_times
        self.targets = problem.targets

    def _lift(self, per_coord: sp.spmatrix) -> sp.csr_matrix:
        """``L ⊗ I_d``: a per-coordinate map applied to every coordinate of ``x``."""
        return sp.kron(per_coord, sp.identity(self.dim), format="csr")

    def displacements(self) -> AffineMap:
        """``ε`` itself, shape (k, n+1, d)."""
        return AffineMap(
            sp.identity(self.n_vars, format="csr"),
            np.zeros(self.n_vars),
            (self.k, self.degree + 1, self.dim),
        )

    def control_points(self) -> AffineMap:
        """Deformed control points ``Q + ε``, shape (k, n+1, d) [m]."""
        return AffineMap(
            sp.identity(self.n_vars, format="csr"),
            self.reference.control_points.ravel().copy(),
            (self.k, self.degree + 1, self.dim),
        )

    def hodograph(self, order: int = 1) -> AffineMap:
        """Control points of the deformed curve's ``order``-th time derivative.

        Shape (k, n−order+1, d), units m/s^order. By the convex-hull property, a convex
        bound on all of them bounds the derivative over the whole horizon.
        """
        n = self.degree
        mats = np.stack([derivative_matrix(n, h, order) for h in self.layout.durations])
        per = block_diagonal(mats)
        lifted = self._lift(per)
        offset = self.reference.derivative(order).control_points.ravel()
        return AffineMap(lifted, offset.copy(), (self.k, mats.shape[1], self.dim))

    def points(self, times: ArrayLike) -> AffineMap:
        """Deformed curve at ``times`` (shape (p,)): shape (p, d) [m]."""
        ts = np.atleast_1d(np.asarray(times, dtype=np.float64))
        lifted = self._lift(self.layout.evaluation_matrix(ts))
        return AffineMap(lifted, self.reference(ts).ravel().copy(), (ts.shape[0], self.dim))

    def target_residual(self) -> AffineMap:
        """``S_ε(α(t_j)) − T_j``, shape (m, d) [m] (zero at a hard target)."""
        pts = self.points(self.target_times)
        return AffineMap(pts.matrix, pts.offset - self.targets.ravel(), pts.shape)


class Constraint(ABC):
    """Base class of constraint plugins.

    Attributes
    ----------
    kind : {"linear", "conic"}
        ``"linear"`` (default): only linear rows and least-squares costs (any QP solver,
        including qpsolvers backends). ``"conic"``: may return second-order cones (solvers
        with SOC support). A backend that cannot take the kind refuses it with
        :class:`~btd_qp.exceptions.UnsupportedConstraintError`. Override with a class
        attribute (``kind = "conic"``) or a property when it depends on the options.
    uses_targets : bool
        Whether :meth:`terms` reads the targets (``ctx.targets``, ``ctx.target_residual``).
        :class:`~btd_qp.compiled.CompiledDeformation` re-evaluates a plugin that declares
        ``False`` only when the reference trajectory changes. Default ``True`` (safe).
    """

    uses_targets: bool = True

    @property
    def kind(self) -> Literal["linear", "conic"]:
        """``"linear"`` or ``"conic"`` (see the class docstring)."""
        return "linear"

    @property
    def name(self) -> str:
        """Name used in diagnostics (class name by default)."""
        return type(self).__name__

    def target_weights(self, m: int) -> ArrayLike | None:
        """Override the targets' weights (``inf`` hard, ``> 0`` soft, ``0`` released).

        Plugins that relax the targets (soft targets, tolerance balls) return weights; the
        default ``None`` keeps them as they are.
        """
        return None

    def layout_options(self) -> Mapping[str, Any] | None:
        """Layout options this plugin asks for (:class:`~btd_qp.options.LayoutOptions`).

        Plugins whose term belongs in the closed form itself (a quadratic cost such as
        ``smoothness``, added to ``M`` so that ``kkt``, the operator and every backend see it)
        return them here; ``smoothness`` and ``extra_cost`` add up over plugins. The default
        ``None`` asks for nothing.
        """
        return None

    @abstractmethod
    def terms(self, ctx: FormulationContext) -> ConstraintTerms | None:
        """Terms this plugin adds for the problem in ``ctx`` (``None``: nothing).

        For the compiled (re-solvable) path, the shapes of the returned matrices must depend
        only on the layout, not on the reference or target values.
        """

    def update_terms(
        self, ctx: FormulationContext, previous: ConstraintTerms | None
    ) -> ConstraintTerms | None:
        """The terms for ``ctx`` given those this plugin returned on the same layout last time.

        The optional fast path of :class:`~btd_qp.compiled.CompiledDeformation`, called in
        place of :meth:`terms` on every re-evaluation after the first. It must return terms
        equal to ``self.terms(ctx)``; a matrix *object* taken over from ``previous`` tells the
        compiled path that it did not change, so it is neither validated nor compared again
        (the object must then not have been modified in place). The default calls
        :meth:`terms`, so a plugin that implements only :meth:`terms` works unchanged.

        Parameters
        ----------
        ctx : FormulationContext
            The context of this call (same layout as before, new reference or targets).
        previous : ConstraintTerms or None
            What :meth:`terms` or this method returned last time for this layout.
        """
        return self.terms(ctx)

    @abstractmethod
    def violation(
        self, trajectory: PiecewiseBezier, problem: DeformationProblem | None = None
    ) -> float:
        """Largest violation of the *real* quantity on ``trajectory`` (≤ 0 when it holds).

        Measured by dense sampling, independently of the convex formulation.
        """

    def __repr__(self) -> str:
        attrs = ", ".join(f"{k}={v!r}" for k, v in vars(self).items() if not k.startswith("_"))
        return f"{type(self).__name__}({attrs})"


def discover_constraints() -> dict[str, type[Constraint]]:
    """Plugins registered under the entry-point group ``btd_qp.constraints``.

    Returns
    -------
    dict
        Entry-point name → plugin class. Entry points that fail to load are skipped with a
        warning naming them.
    """
    import warnings
    from importlib.metadata import entry_points

    found: dict[str, type[Constraint]] = {}
    for ep in entry_points(group="btd_qp.constraints"):
        try:
            obj = ep.load()
        except Exception as exc:  # a broken third-party plugin must not break the library
            warnings.warn(
                f"constraint plugin {ep.name!r} ({ep.value}) failed to load: {exc}", stacklevel=2
            )
            continue
        if isinstance(obj, type) and issubclass(obj, Constraint):
            found[ep.name] = obj
    return found
