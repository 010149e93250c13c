"""Assembly of a BTD problem and its plugins into one convex program.

Standard form on ``x = ε.ravel()`` (C order):

    minimise    ½ xᵀ P x + qᵀ x + r
    subject to  A x = b,   G x ≤ h,   ||F_i x + g_i||₂ ≤ c_i·x + e_i

with ``P = 2c (M_tot ⊗ I_d)`` and the layout's equality rows scaled as in
:class:`~btd_qp.kkt.KKTSystem` (cost × ``c = 1/mean(h)``, rows × ``1/max|A_i|``), so that
every solver sees a problem whose conditioning does not depend on the time unit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .exceptions import InvalidInputError, UnsupportedConstraintError
from .plugin import Constraint, ConstraintTerms, FormulationContext, SecondOrderCones
from .problem import DeformationProblem

__all__ = ["ConvexProgram", "build_program"]


@dataclass
class ConvexProgram:
    """A BTD problem in standard conic-QP form (see module docstring).

    Attributes
    ----------
    groups : list of (kind, name, start, stop)
        Row ranges of ``A`` (``kind="eq"``), ``G`` (``"ineq"``) and cone indices (``"soc"``)
        belonging to each source (``"btd"`` or a plugin name), for diagnostics.
    n_btd_rows : int
        Rows of ``A`` that come from the BTD layout itself (the first ones).
    """

    problem: DeformationProblem
    P: sp.csc_matrix
    q: NDArray[np.float64]
    r: float
    A: sp.csr_matrix
    b: NDArray[np.float64]
    G: sp.csr_matrix
    h: NDArray[np.float64]
    cones: list[SecondOrderCones] = field(default_factory=list)
    groups: list[tuple[str, str, int, int]] = field(default_factory=list)
    n_btd_rows: int = 0
    plugin_names: list[str] = field(default_factory=list)

    @property
    def n_vars(self) -> int:
        """Number of scalar unknowns."""
        return self.P.shape[0]

    @property
    def is_linear(self) -> bool:
        """True when there are no cones (any QP solver applies)."""
        return not self.cones

    @property
    def has_inequalities(self) -> bool:
        """True when ``G`` has rows or cones are present."""
        return self.G.shape[0] > 0 or bool(self.cones)

    def objective(self, x: NDArray[np.float64]) -> float:
        """Value of the scaled objective at ``x``."""
        return float(0.5 * x @ (self.P @ x) + self.q @ x + self.r)

    def violations(self, x: NDArray[np.float64]) -> dict[str, float]:
        """Largest violation of each constraint group at ``x`` (scaled units, ≥ 0)."""
        out: dict[str, float] = {}
        eq = self.A @ x - self.b
        ineq = self.G @ x - self.h if self.G.shape[0] else np.zeros(0)
        for kind, name, start, stop in self.groups:
            if kind == "eq":
                val = float(np.abs(eq[start:stop]).max(initial=0.0))
            elif kind == "ineq":
                val = float(np.maximum(ineq[start:stop], 0).max(initial=0.0))
            else:
                cone = self.cones[start]
                lhs = np.linalg.norm((cone.F @ x + cone.g).reshape(cone.count, cone.dim), axis=1)
                val = float(np.maximum(lhs - (cone.c @ x + cone.e), 0).max(initial=0.0))
            out[name] = max(out.get(name, 0.0), val)
        return out

    def max_violation(self, x: NDArray[np.float64]) -> float:
        """Largest violation over all constraints at ``x``."""
        v = self.violations(x)
        return max(v.values(), default=0.0)


def _check_terms(plugin: Constraint, terms: ConstraintTerms, n: int) -> None:
    if plugin.kind == "linear" and terms.cones:
        raise InvalidInputError(
            f"plugin {plugin.name} declares kind='linear' but returned second-order cones; "
            "declare kind='conic'"
        )
    for rows in (*terms.equalities, *terms.inequalities):
        if rows.matrix.shape[1] != n or rows.matrix.shape[0] != np.shape(rows.rhs)[0]:
            raise InvalidInputError(
                f"plugin {plugin.name} returned rows {rows.name!r} of shape "
                f"{rows.matrix.shape} with rhs {np.shape(rows.rhs)}; expected (r, {n}) and (r,)"
            )


def effective_weights(
    problem_m: int, constraints: Sequence[Constraint], base: NDArray[np.float64] | None
) -> NDArray[np.float64] | None:
    """Target weights after the plugins that relax targets (element-wise minimum)."""
    weights = None if base is None else np.array(base, dtype=np.float64)
    for c in constraints:
        w = c.target_weights(problem_m)
        if w is None:
            continue
        w = np.broadcast_to(np.asarray(w, dtype=np.float64), (problem_m,))
        weights = w.copy() if weights is None else np.minimum(weights, w)
    return weights


def build_program(
    problem: DeformationProblem, constraints: Sequence[Constraint] = ()
) -> ConvexProgram:
    """Assemble ``problem`` and the plugins' terms into a :class:`ConvexProgram`.

    Parameters
    ----------
    problem : DeformationProblem
        Its layout must already carry the plugins' target weights (``deform`` does this).
    constraints : sequence of Constraint
    """
    lay = problem.layout
    d = problem.dim
    n = problem.n_vars
    c = lay.cost_scale
    eye_d = sp.identity(d, format="csr")
    P = (2.0 * c) * sp.kron(lay.cost_matrix, eye_d, format="csc")
    q = -c * problem.cost_linear().ravel()
    r = 0.0
    if lay.soft_index.size:
        w = lay.target_weights[lay.soft_index]
        r = c * float(np.sum(w * np.sum(problem.vectors[lay.soft_index] ** 2, axis=1)))
    rs = lay.row_scale
    A_blocks = [sp.kron(sp.diags(rs) @ lay.A, eye_d, format="csr")]
    b_blocks = [(rs[:, None] * problem.equality_rhs()).ravel()]
    groups: list[tuple[str, str, int, int]] = [("eq", "btd", 0, A_blocks[0].shape[0])]
    n_eq = A_blocks[0].shape[0]
    G_blocks: list[sp.spmatrix] = []
    h_blocks: list[NDArray] = []
    n_ineq = 0
    cones: list[SecondOrderCones] = []
    ctx = FormulationContext(problem)
    names: list[str] = []
    for plugin in constraints:
        if not isinstance(plugin, Constraint):
            raise InvalidInputError(
                f"constraints must be btd_qp.plugin.Constraint instances, got "
                f"{type(plugin).__name__}"
            )
        names.append(plugin.name)
        terms = plugin.terms(ctx)
        if terms is None:
            continue
        _check_terms(plugin, terms, n)
        for rows in terms.equalities:
            A_blocks.append(sp.csr_matrix(rows.matrix))
            b_blocks.append(np.asarray(rows.rhs, dtype=np.float64))
            groups.append(("eq", plugin.name, n_eq, n_eq + rows.matrix.shape[0]))
            n_eq += rows.matrix.shape[0]
        for rows in terms.inequalities:
            G_blocks.append(sp.csr_matrix(rows.matrix))
            h_blocks.append(np.asarray(rows.rhs, dtype=np.float64))
            groups.append(("ineq", plugin.name, n_ineq, n_ineq + rows.matrix.shape[0]))
            n_ineq += rows.matrix.shape[0]
        for cone in terms.cones:
            groups.append(("soc", plugin.name, len(cones), len(cones) + 1))
            cones.append(cone)
        for cost in terms.costs:
            F = sp.csr_matrix(cost.F)
            P = P + (2.0 * c * cost.weight) * (F.T @ F)
            q = q - (2.0 * c * cost.weight) * (F.T @ cost.g)
            r += c * cost.weight * float(cost.g @ cost.g)
    G = sp.vstack(G_blocks, format="csr") if G_blocks else sp.csr_matrix((0, n))
    h = np.concatenate(h_blocks) if h_blocks else np.zeros(0)
    return ConvexProgram(
        problem=problem,
        P=sp.csc_matrix(P),
        q=np.asarray(q, dtype=np.float64),
        r=r,
        A=sp.vstack(A_blocks, format="csr"),
        b=np.concatenate(b_blocks),
        G=G,
        h=h,
        cones=cones,
        groups=groups,
        n_btd_rows=A_blocks[0].shape[0],
        plugin_names=names,
    )


def require_linear(program: ConvexProgram, method: str) -> None:
    """Raise :class:`UnsupportedConstraintError` if ``program`` has cones."""
    if program.cones:
        conic = sorted({name for kind, name, *_ in program.groups if kind == "soc"})
        raise UnsupportedConstraintError(
            f"{method} is a QP solver and cannot take second-order cones, which the conic "
            f"plugin(s) {', '.join(conic)} add. Use a cvxpy conic solver, e.g. "
            "method='cvxpy:CLARABEL' (or 'cvxpy:SCS', 'cvxpy:ECOS')."
        )
