"""The closed-form backend: the paper's KKT system ``D X = b``."""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..exceptions import UnsupportedConstraintError
from ..kkt import KKTSystem
from ..qp import ConvexProgram
from .base import BackendSolution

__all__ = ["kkt_solve"]


def kkt_solve(program: ConvexProgram, kkt: KKTSystem | None = None) -> BackendSolution:
    """Solve an equality-constrained program exactly.

    Without plugin terms this is the layout's banded/dense KKT system (:class:`KKTSystem`);
    plugins that add only equalities or least-squares costs are handled by a sparse LU of the
    program's own KKT matrix. Inequalities and cones are refused.
    """
    if program.has_inequalities:
        names = sorted({name for kind, name, *_ in program.groups if kind in ("ineq", "soc")})
        raise UnsupportedConstraintError(
            "the closed form ('kkt') solves equality-constrained BTD only; the plugin(s) "
            f"{', '.join(names)} add inequality or cone constraints. Use a QP/conic solver, "
            "e.g. method='cvxpy:CLARABEL' or 'qpsolvers:clarabel'."
        )
    problem = program.problem
    t0 = time.perf_counter()
    plain = program.A.shape[0] == program.n_btd_rows and len(program.plugin_names) == 0
    if plain or (program.A.shape[0] == program.n_btd_rows and _same_cost(program)):
        system = kkt if kkt is not None else KKTSystem(problem.layout)
        t1 = time.perf_counter()
        eps, lam = system.solve(problem)
        t2 = time.perf_counter()
        # back to the scaled program's multipliers: ν = c λ / r, per coordinate, C order
        lay = problem.layout
        nu = (lay.cost_scale * lam / lay.row_scale[:, None]).ravel()
        return BackendSolution(
            x=eps.ravel(),
            status="optimal",
            success=True,
            eq_duals=nu,
            iterations=None,
            setup_time=t1 - t0,
            solve_time=t2 - t1,
            info={"factorisation": "dense LU" if system._dense_inv is not None else "banded LU"},
        )
    n, me = program.n_vars, program.A.shape[0]
    kkt_mat = sp.bmat([[program.P, program.A.T], [program.A, None]], format="csc")
    t1 = time.perf_counter()
    try:
        lu = spla.splu(kkt_mat)
    except RuntimeError as exc:  # exactly singular
        return BackendSolution(None, f"singular KKT matrix ({exc})", False, setup_time=t1 - t0)
    sol = lu.solve(np.concatenate([-program.q, program.b]))
    t2 = time.perf_counter()
    return BackendSolution(
        x=sol[:n],
        status="optimal",
        success=bool(np.isfinite(sol).all()),
        eq_duals=sol[n : n + me],
        setup_time=t1 - t0,
        solve_time=t2 - t1,
        info={"factorisation": "sparse LU"},
    )


def _same_cost(program: ConvexProgram) -> bool:
    """True when plugins added no cost term (the layout's own P is unchanged)."""
    lay = program.problem.layout
    d = program.problem.dim
    ref = (2.0 * lay.cost_scale) * sp.kron(lay.cost_matrix, sp.identity(d), format="csc")
    diff = program.P - ref
    return diff.nnz == 0 or float(abs(diff).max()) == 0.0
