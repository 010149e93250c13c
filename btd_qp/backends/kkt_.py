"""The closed-form backend ``"kkt"``: the paper's KKT system ``D X = b`` (eqs. 10–12)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..exceptions import InvalidInputError
from ..kkt import KKTSystem
from ..qp import ConvexProgram
from .base import Backend, SetupRequest, Solution, Status

__all__ = ["KKTBackend", "KKTHandle"]


class KKTHandle:
    """Factorise once, solve per right-hand side.

    Without plugin terms this is the layout's banded/dense :class:`~btd_qp.kkt.KKTSystem`,
    whose own accuracy check guards the answer; plugins that add only equalities or
    least-squares costs are handled by a sparse LU of the program's KKT matrix
    ``[[P, Aᵀ], [A, 0]]``. Inequalities and cones are refused before this is built
    (:func:`btd_qp.backends.check_supports`).
    """

    method = "kkt"

    native_limit = False  # bounded and fast: nothing to stop
    interruptible = False
    #: Always the sparse LU of the program's KKT matrix (the optimality reference of the
    #: answer check: a factorisation of the small program, not of the layout's whole D).
    sparse = False

    def __init__(self, program: ConvexProgram, request: SetupRequest | None = None) -> None:
        if request is not None and request.options:
            raise InvalidInputError(
                f"the closed form takes no solver options, got {sorted(request.options)}"
            )
        self.program = program
        self._system: KKTSystem | None = None
        self._lu: Any = None
        self._lu_key: tuple[int, ...] = ()

    def update(self, program: ConvexProgram) -> None:
        """New numbers (the layout must stay the same)."""
        if program.problem.layout is not self.program.problem.layout:
            raise InvalidInputError("the kkt handle was set up for another layout")
        self.program = program

    def solve(self, warm: bool = False, time_limit: float | None = None) -> Solution:
        """Solve exactly (``warm`` and ``time_limit`` do not apply: a factorisation is
        bounded and fast)."""
        program = self.program
        t0 = time.perf_counter()
        if program.plain and not self.sparse:
            if self._system is None:
                self._system = KKTSystem(program.problem.layout)
            t1 = time.perf_counter()
            eps, mu, measured = self._system.solve_measured(program.problem)
            t2 = time.perf_counter()
            # the scaled program's multipliers are the scaled system's μ (the program scales
            # as KKTSystem does: btd_qp.qp), per coordinate, C order
            info: dict[str, Any] = {
                "factorisation": "dense LU" if self._system._dense_inv is not None else "banded LU",
                "checked_by": "KKTSystem",
            }
            # measured by the check (the residuals per row, the cost): the result reuses them
            info.update(measured)
            return Solution(
                x=eps.ravel(),
                status=Status.OPTIMAL,
                solver_status="solved",
                eq_duals=mu.ravel(),
                setup_time=t1 - t0,
                solve_time=t2 - t1,
                info=info,
            )
        key = tuple(id(m) for b in program.blocks[1:] for m in b.mats)
        if self._lu is None or key != self._lu_key:
            kkt = sp.bmat([[program.P, program.A.T], [program.A, None]], format="csc")
            try:
                self._lu = spla.splu(kkt)
            except RuntimeError as exc:  # exactly singular
                return Solution(
                    None,
                    Status.FAILED,
                    f"singular KKT matrix ({exc})",
                    setup_time=time.perf_counter() - t0,
                )
            self._lu_key = key
        t1 = time.perf_counter()
        n = program.n_vars
        sol = self._lu.solve(np.concatenate([-program.q, program.b]))
        t2 = time.perf_counter()
        finite = bool(np.isfinite(sol).all())
        return Solution(
            x=sol[:n],
            status=Status.OPTIMAL if finite else Status.FAILED,
            solver_status="solved" if finite else "non-finite solution",
            eq_duals=sol[n:],
            setup_time=t1 - t0,
            solve_time=t2 - t1,
            info={"factorisation": "sparse LU"},
        )


class KKTBackend(Backend):
    """The closed form: always available, equality-constrained programs only."""

    family = "kkt"

    def solvers(self) -> list[str]:
        return [""]


KKTBackend.handle = KKTHandle
