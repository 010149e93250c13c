"""The backend protocol: what every solver family provides, and what it returns.

A backend family (``"kkt"``, ``"cvxpy"``, ``"qpsolvers"``, ``"direct"``) turns a
:class:`~btd_qp.qp.ConvexProgram` into a :class:`Handle`::

    handle = backend.setup(program, SetupRequest(solver, options, reusable=False))
    sol = handle.solve(warm=False, time_limit=30.0)      # -> Solution
    handle.update(next_program)                           # same structure, new numbers
    sol = handle.solve(warm=True)

:func:`btd_qp.deform` sets up and solves once; :class:`~btd_qp.compiled.CompiledDeformation`
keeps the handle and updates its data; the comparison sweep times the same handles. Every
answer is then checked in one place (:mod:`btd_qp.answer`).

Dual convention (all backends convert to it): with the program of :mod:`btd_qp.qp`,

    P x + q + Aᵀν + Gᵀμ − Σ_i (F_iᵀ u_i + c_iᵀ w_i) = 0,   μ ≥ 0,   ‖u_i‖ ≤ w_i,

i.e. ``ν`` for ``A x = b``, ``μ`` for ``G x ≤ h`` and ``(w_i, u_i)`` in the second-order cone
for each cone ``‖F_i x + g_i‖ ≤ c_i x + e_i``.
"""

from __future__ import annotations

import enum
import os
import sys
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, TypedDict, TypeVar, Unpack

import numpy as np
from numpy.typing import NDArray

from ..exceptions import SolverTimeoutError

if TYPE_CHECKING:
    from ..qp import ConvexProgram

__all__ = [
    "FIRST_ORDER",
    "Backend",
    "Handle",
    "HandleBase",
    "SetupRequest",
    "Solution",
    "Status",
    "call_with_limit",
    "run_solver",
    "silence_highs_banner",
    "solver_class",
    "solver_error",
]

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


class Status(enum.StrEnum):
    """Outcome of a solve, as classified from the solver's own status.

    A :class:`enum.StrEnum`: ``Status.OPTIMAL == "optimal"``.
    """

    OPTIMAL = "optimal"
    #: The solver claims a solution at reduced accuracy (the answer check decides).
    INACCURATE = "optimal_inaccurate"
    INFEASIBLE = "infeasible"
    #: The solver stopped at its time limit.
    TIME_LIMIT = "time_limit"
    #: Iteration limit, numerical trouble, or no point returned.
    FAILED = "failed"
    #: The solver raised.
    ERROR = "error"

    @property
    def claims_solution(self) -> bool:
        """Whether the solver says it found a solution."""
        return self in (Status.OPTIMAL, Status.INACCURATE)


@dataclass
class Solution:
    """Raw answer of a backend on a :class:`~btd_qp.qp.ConvexProgram`, before checking.

    Attributes
    ----------
    x : ndarray, shape (n_vars,) or None
        The point found (``None`` when the solver returned none).
    status : Status
        Classified outcome.
    solver_status : str
        The solver's own status string.
    eq_duals, ineq_duals : ndarray or None
        ``ν`` (shape (n_eq,)) and ``μ`` (shape (n_ineq,)) in the convention of the module
        docstring; ``None`` when the backend gives none.
    cone_duals : list of (w, u) or None
        Per cone batch: ``w`` shape (p,), ``u`` shape (p·q,).
    iterations : int or None
    setup_time, solve_time : float
        Seconds spent building (or updating) the solver's problem and solving it.
    solver_time : float or None
        The solver's own report of its solve time.
    info : dict
        Anything else the solver reports.
    cone_stack : tuple or None
        ``(cone_duals, pairs, w, u)``: every batch's ``w`` and ``u`` stacked, where the
        backend has them side by side (``w`` and ``u`` the arrays the batches' duals are
        views of, ``cone_duals`` the list and ``pairs`` its tuples as handed out); the check
        uses them only while ``cone_duals`` is still that list holding those tuples.
    """

    x: NDArray[np.float64] | None
    status: Status
    solver_status: str = ""
    eq_duals: NDArray[np.float64] | None = None
    ineq_duals: NDArray[np.float64] | None = None
    cone_duals: list[tuple[NDArray[np.float64], NDArray[np.float64]]] | None = None
    iterations: int | None = None
    setup_time: float = 0.0
    solve_time: float = 0.0
    solver_time: float | None = None
    info: dict[str, Any] = field(default_factory=dict)
    cone_stack: tuple[Any, ...] | None = field(default=None, repr=False)

    @property
    def success(self) -> bool:
        """The solver claims a solution and returned a finite point."""
        return (
            self.status.claims_solution and self.x is not None and bool(np.isfinite(self.x).all())
        )


#: ``(ν, μ, cones)`` of a :class:`Solution` (each ``None`` when the solver gives none).
Duals = tuple[
    NDArray[np.float64] | None,
    NDArray[np.float64] | None,
    list[tuple[NDArray[np.float64], NDArray[np.float64]]] | None,
]
NO_DUALS: Duals = (None, None, None)


class SolveStats(TypedDict, total=False):
    """What a solver reports besides the point and the duals (fields of :class:`Solution`)."""

    iterations: int | None
    solver_time: float | None
    info: dict[str, Any]


def solver_error(exc: BaseException, setup_time: float, started: float) -> Solution:
    """The :class:`Solution` of a solver that raised (a failed solve, not a crash)."""
    return Solution(
        None,
        Status.ERROR,
        f"solver error: {type(exc).__name__}: {exc}",
        setup_time=setup_time,
        solve_time=time.perf_counter() - started,
    )


class Handle(Protocol):
    """A solver problem set up for one program structure."""

    method: str

    def update(self, program: ConvexProgram) -> None:
        """Replace the numbers by those of ``program`` (same structure)."""

    def solve(self, warm: bool = False, time_limit: float | None = None) -> Solution:
        """Solve; ``warm`` starts from the previous answer where the solver can."""


@dataclass(frozen=True)
class SetupRequest:
    """What a handle is built from besides the program (see :meth:`Backend.setup`).

    Attributes
    ----------
    solver : str
        The solver's name within the family (``"CLARABEL"``, ``"osqp"``, …).
    options : dict
        The solver's options (preset, time limit and the caller's, merged).
    reusable : bool
        Prepare for :meth:`Handle.update` (parameters, fixed sparsity patterns).
    patterns : optional
        Wider sparsity patterns to impose after a pattern grew (the family's own form).
    """

    solver: str
    options: dict[str, Any]
    reusable: bool = False
    patterns: Any = None


class HandleBase:
    """Common state of the handles: method name, options, time-limit policy.

    Attributes
    ----------
    native_limit : bool
        The solver stops at a time limit of its own (passed in the options).
    interruptible : bool
        Run the solver in a worker thread so that Ctrl-C returns at once (see
        :func:`run_solver`); the compiled path turns it off where ``native_limit``.
    """

    family: ClassVar[str] = ""
    #: Solvers of the family with a time limit of their own.
    time_limited: ClassVar[frozenset[str]] = frozenset()

    def __init__(self, request: SetupRequest) -> None:
        self.solver = request.solver
        self.method = f"{self.family}:{request.solver}" if request.solver else self.family
        self.options = dict(request.options)
        self.native_limit = request.solver in self.time_limited
        self.interruptible = True
        self._setup_time = 0.0
        if request.solver.lower() == "highs":
            silence_highs_banner()

    def _solution(
        self,
        x: NDArray[np.float64] | None,
        status: Status,
        raw: str,
        duals: Duals = NO_DUALS,
        *,
        solve_time: float,
        **stats: Unpack[SolveStats],
    ) -> Solution:
        """The :class:`Solution` of one solve of this handle: point ``x`` (shape (n_vars,))
        or ``None``, the classified and the solver's own status, ``duals = (ν, μ, cones)``
        in the convention of the module docstring, ``solve_time`` [s], the handle's setup
        time [s] (``_setup_time``, kept up to date by the handle) and the solver's ``stats``."""
        return Solution(
            x, status, raw, *duals, setup_time=self._setup_time, solve_time=solve_time, **stats
        )


class Backend(ABC):
    """A family of solvers (subclasses are registered in :mod:`btd_qp.backends`).

    Attributes
    ----------
    family : str
        The prefix of the method strings (``"cvxpy"`` in ``"cvxpy:CLARABEL"``).
    """

    family: ClassVar[str] = ""

    @abstractmethod
    def solvers(self) -> list[str]:
        """Installed and usable solvers of this family (names as in the method strings)."""

    def known(self) -> list[str]:
        """Every solver name this family knows, installed or not."""
        return self.solvers()

    def canonical(self, solver: str) -> str:
        """The spelling of ``solver`` used in method strings (case of the family)."""
        return solver

    def takes_cones(self, solver: str) -> bool:
        """Whether ``solver`` accepts second-order cones."""
        return False

    def install_hint(self, solver: str) -> str:
        """How to install ``solver``."""
        return f"pip install {solver.lower()}"

    def high_accuracy(self, solver: str) -> dict[str, Any]:
        """Solver options of the ``settings="high"`` preset (one table for every family:
        the options are the solver's own, whichever interface passes them)."""
        return dict(HIGH_ACCURACY.get(solver.lower(), {}))

    def time_limit_options(self, solver: str, seconds: float) -> dict[str, Any] | None:
        """Solver options imposing a time limit, or ``None`` if the solver has none."""
        return None

    #: The handle class: ``handle(program, SetupRequest)``.
    handle: ClassVar[Callable[..., Handle]]

    def setup(self, program: ConvexProgram, request: SetupRequest) -> Handle:
        """Build the solver problem for ``program`` as ``request`` says (the solver, its
        options; ``reusable=True`` prepares for :meth:`Handle.update` (parameters, fixed
        sparsity patterns); ``patterns`` imposes wider patterns after a pattern grew).
        :func:`btd_qp.solve.setup_handle` is the keyword form, with the support check."""
        return type(self).handle(program, request)


def osqp_polish_key() -> str:
    """osqp >= 1.0 renamed ``polish`` to ``polishing``."""
    try:
        from importlib.metadata import version

        major = int(version("osqp").split(".")[0])
    except Exception:  # pragma: no cover - metadata unavailable
        return "polish"
    return "polishing" if major >= 1 else "polish"


#: Tight tolerances of the ``settings="high"`` preset, per solver (lower-case name).
HIGH_ACCURACY: dict[str, dict[str, Any]] = {
    "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 200_000, osqp_polish_key(): True},
    "scs": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200_000},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
    "ecos": {"abstol": 1e-10, "reltol": 1e-10, "feastol": 1e-10, "max_iters": 500},
    "piqp": {
        "eps_abs": 1e-10,
        "eps_rel": 1e-10,
        "eps_duality_gap_abs": 1e-10,
        "eps_duality_gap_rel": 1e-10,
    },
    "proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0},
}

T = TypeVar("T")


def call_with_limit(fn: Callable[[], T], time_limit: float | None, what: str) -> T:
    """Run ``fn()`` in a worker thread, waiting at most ``time_limit`` seconds.

    For solvers without a time limit of their own, and so that Ctrl-C reaches the caller
    while a solver that does not check for signals runs: the caller is released at once
    (``KeyboardInterrupt`` propagates; the abandoned solve finishes in the background, in a
    daemon thread). Raises :class:`~btd_qp.exceptions.SolverTimeoutError` after
    ``time_limit`` (``None``: no limit, still interruptible).
    """
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:  # handed to the caller's thread
            box["error"] = exc

    worker = threading.Thread(target=run, name=f"btd-qp {what}", daemon=True)
    worker.start()
    worker.join(time_limit)
    if worker.is_alive():
        raise SolverTimeoutError(
            f"{what} did not finish within the time limit of {time_limit:g} s; it was "
            "abandoned (raise time_limit, or use a faster method)",
            method=what,
            status=str(Status.TIME_LIMIT),
        )
    if "error" in box:
        raise box["error"]
    return box["value"]


def run_solver(fn: Callable[[], T], handle: Any, time_limit: float | None) -> T:
    """Run a handle's solver call under ``time_limit``.

    A solver with a time limit of its own (``handle.native_limit``) got it as an option; it
    runs in a worker thread only while ``handle.interruptible`` (so that Ctrl-C returns at
    once), directly otherwise (the compiled real-time path, where a thread costs more than a
    small solve). A solver without one always runs in a worker thread that the caller stops
    waiting for at ``time_limit``.
    """
    if handle.native_limit:
        return call_with_limit(fn, None, handle.method) if handle.interruptible else fn()
    return call_with_limit(fn, time_limit, handle.method)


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
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
