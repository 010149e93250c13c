"""What every backend returns, and the solver classes that set tolerances."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["FIRST_ORDER", "BackendSolution", "solver_class"]

# First-order (ADMM / splitting) solvers reach moderate accuracy; the rest are interior-point
# or active-set/direct methods. Tolerances of agreement with the closed form differ per class.
FIRST_ORDER = frozenset({"osqp", "scs", "cosmo", "pdlp", "qpalm", "mpax", "pdcs"})


# qpsolvers hands a QP to ECOS as an epigraph SOCP through a Cholesky factor of P; its
# accuracy on ε then stalls near 1e-6 relative even at tight settings (measured), so it has a
# class of its own rather than loosening the interior-point tolerance for everyone.
SOCP_REFORMULATED = frozenset({"qpsolvers:ecos"})


def solver_class(method: str) -> str:
    """Solver class of a method string, which sets its tolerances.

    ``"closed-form"``, ``"first-order"``, ``"interior-point/direct"``, or
    ``"interior-point (SOCP reformulation)"``.
    """
    if method in ("kkt", "operator"):
        return "closed-form"
    if method in SOCP_REFORMULATED:
        return "interior-point (SOCP reformulation)"
    solver = method.split(":", 1)[-1].lower()
    return "first-order" if solver in FIRST_ORDER else "interior-point/direct"


@dataclass
class BackendSolution:
    """Raw answer of a backend on a :class:`~btd_qp.qp.ConvexProgram`.

    Attributes
    ----------
    x : ndarray, shape (n_vars,) or None
        The point found (``None`` when the solver returned none).
    status : str
        The solver's own status string.
    success : bool
        Whether the solver itself claims an optimal solution.
    eq_duals : ndarray, shape (n_eq,) or None
        Multipliers ``ν`` of ``A x = b`` with ``P x + q + Aᵀν + … = 0``.
    iterations : int or None
    setup_time, solve_time : float
        Seconds spent building the solver's problem and solving it.
    info : dict
        Anything else the solver reports.
    """

    x: NDArray[np.float64] | None
    status: str
    success: bool
    eq_duals: NDArray[np.float64] | None = None
    iterations: int | None = None
    setup_time: float = 0.0
    solve_time: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)


_HIGHS_QUIET = False


def silence_highs_banner() -> None:
    """HiGHS prints a licence banner on stdout when its first instance is created; create
    that instance with stdout closed, so ``--json`` output and notebooks stay clean."""
    global _HIGHS_QUIET
    if _HIGHS_QUIET:
        return
    _HIGHS_QUIET = True
    try:
        import highspy
    except ImportError:
        return
    import os
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
