"""``deform()``: one BTD problem, any method; ``cross_check()``: all methods vs the closed form.

Both run the one pipeline of :mod:`btd_qp.backends`: assemble the program
(:func:`btd_qp.qp.build_program`), refuse what the method cannot take, set up a handle,
solve once, and check the answer (:func:`btd_qp.answer.accept`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_float_array, show
from .answer import (
    FEASIBILITY_TOL,
    OPTIMALITY_TOL,
    TOLERANCES,
    DeformationResult,
    accept,
    check_tolerances,
)
from .backends import (
    Handle,
    Method,
    Status,
    available_methods,
    check_supports,
    conic_methods,
    parse_method,
    settings_for,
)
from .backends.base import SetupRequest
from .backends.kkt_ import KKTHandle
from .exceptions import BTDError, InvalidInputError
from .options import LayoutOptions
from .plugin import Constraint
from .problem import DeformationLayout, DeformationProblem, options_with_plugins
from .qp import (
    ConvexProgram,
    btd_part,
    build_program,
    check_constraints,
    plugin_blocks,
)
from .trajectory import PiecewiseBezier

__all__ = [
    "DEFAULT_TIME_LIMIT",
    "FEASIBILITY_TOL",
    "OPTIMALITY_TOL",
    "TOLERANCES",
    "CrossCheckReport",
    "CrossCheckRow",
    "DeformationResult",
    "cross_check",
    "deform",
    "find_conflicting",
    "solve_program",
]

#: Default time limit of one solve [s]: far above any BTD solve that is going well
#: (milliseconds), short enough that a stuck solver does not hang a program.
DEFAULT_TIME_LIMIT = 60.0


def _check_time_limit(time_limit: float | None) -> float | None:
    if time_limit is None:
        return None
    try:
        value = float(time_limit)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"time_limit must be a number of seconds, got {show(time_limit)}"
        ) from exc
    if not np.isfinite(value) or value <= 0:
        raise InvalidInputError(f"time_limit must be finite and > 0 s, got {value:g}")
    return value


def handle_options(
    method: Method,
    settings: str,
    options: dict[str, Any] | None,
    time_limit: float | None,
) -> dict[str, Any]:
    """The options a handle is set up with: preset, then the solver's time limit, then the
    caller's own options (which win)."""
    opts = dict(settings_for(method, settings))
    if time_limit is not None and method.family != "kkt":
        opts.update(method.backend.time_limit_options(method.solver, time_limit) or {})
    opts.update(options or {})
    return opts


def setup_handle(
    program: ConvexProgram,
    method: Method,
    options: dict[str, Any],
    *,
    reusable: bool = False,
    patterns: Any = None,
) -> Handle:
    """Refuse what ``method`` cannot take (naming the plugins), then set up its handle
    (:meth:`~btd_qp.backends.base.Backend.setup`, the fields of its
    :class:`~btd_qp.backends.base.SetupRequest` as arguments)."""
    check_supports(method, program.sources("soc"), program.sources("ineq", "soc"))
    request = SetupRequest(method.solver, options, reusable, patterns)
    return method.backend.setup(program, request)


def closed_form(program: ConvexProgram) -> Callable[[], NDArray[np.float64]]:
    """The exact answer of an equality-only program (computed when called)."""

    def exact() -> NDArray[np.float64]:
        handle = KKTHandle(program)
        handle.sparse = True
        sol = handle.solve()
        if sol.x is None:  # pragma: no cover - the layout was checked non-singular
            raise InvalidInputError("the closed form of this program is singular")
        return sol.x

    return exact


def solve_program(
    program: ConvexProgram,
    method: str | Method = "kkt",
    *,
    settings: str = "high",
    solver_options: dict[str, Any] | None = None,
    feasibility_tol: float | None = None,
    optimality_tol: float | None = None,
    constraints: Sequence[Constraint] = (),
    diagnose: bool = True,
    time_limit: float | None = DEFAULT_TIME_LIMIT,
) -> DeformationResult:
    """Solve an assembled program once and check the answer before returning it.

    Raises
    ------
    UnsupportedConstraintError
        ``method`` cannot take the program's cones or inequalities.
    InfeasibleError
        The solver reports infeasibility; ``conflicting`` names a smallest set of plugins
        that cannot hold together (when ``diagnose``).
    SolverTimeoutError
        No answer within ``time_limit`` seconds.
    SolverFailedError
        The solver failed, or its point violates the constraints or is not optimal.
    """
    spec = method if isinstance(method, Method) else parse_method(method)
    limit = _check_time_limit(time_limit)
    t0 = time.perf_counter()
    handle = setup_handle(program, spec, handle_options(spec, settings, solver_options, limit))
    setup = time.perf_counter() - t0
    sol = handle.solve(warm=False, time_limit=limit)
    sol.setup_time += setup
    cons = list(constraints)

    def diagnosis() -> list[str]:
        return find_conflicting(program.problem, cons, spec.name, time_limit=limit)

    return accept(
        program,
        sol,
        spec.name,
        check_tolerances(spec.solver_class, feasibility_tol, optimality_tol),
        closed_form=None if spec.family == "kkt" else closed_form(program),
        diagnose=diagnosis if diagnose and cons else None,
    )


def layout_with_plugins(
    trajectory: PiecewiseBezier,
    target_times: ArrayLike,
    constraints: Sequence[Constraint],
    options: dict[str, Any],
    layout_options: LayoutOptions | None = None,
) -> DeformationLayout:
    """The layout of ``trajectory``'s breakpoints and degree, with the plugins' options.

    ``options`` are the layout keywords of :func:`deform` (``soft_weight`` included), or
    ``layout_options`` a :class:`~btd_qp.options.LayoutOptions` (not both); a misspelt
    keyword is a :class:`~btd_qp.exceptions.ConfigurationError` naming the valid ones.
    """
    if not isinstance(trajectory, PiecewiseBezier):
        raise InvalidInputError(
            f"trajectory must be a PiecewiseBezier, got {type(trajectory).__name__}"
        )
    base = LayoutOptions.resolve(layout_options, options, where="deform")
    tt = np.atleast_1d(as_float_array(target_times, "target_times", ndim=(0, 1)))
    opts = options_with_plugins(base, tt.shape[0], constraints)
    return DeformationLayout(trajectory.breakpoints, tt, trajectory.degree, options=opts)


def _program(
    trajectory: PiecewiseBezier,
    layout: DeformationLayout,
    targets: ArrayLike,
    constraints: Sequence[Constraint],
    start_state: ArrayLike | None,
) -> ConvexProgram:
    """What :func:`deform` and :func:`cross_check` solve: ``trajectory`` on ``layout`` (from
    :func:`layout_with_plugins`) through ``targets`` (m, d) [m], with the plugins' terms."""
    problem = DeformationProblem(
        trajectory, layout.target_times, targets, layout=layout, start_state=start_state
    )
    return build_program(problem, constraints)


def _as_constraints(constraints: Sequence[Constraint] | Constraint | None) -> list[Constraint]:
    if constraints is None:
        return []
    if isinstance(constraints, Constraint):
        return [constraints]
    return check_constraints(constraints)


def deform(
    trajectory: PiecewiseBezier,
    target_times: ArrayLike,
    targets: ArrayLike,
    method: str = "kkt",
    constraints: Sequence[Constraint] | Constraint | None = (),
    *,
    settings: str = "high",
    solver_options: dict[str, Any] | None = None,
    feasibility_tol: float | None = None,
    optimality_tol: float | None = None,
    time_limit: float | None = DEFAULT_TIME_LIMIT,
    diagnose: bool = True,
    start_state: ArrayLike | None = None,
    options: LayoutOptions | None = None,
    **layout_keywords: Any,
) -> DeformationResult:
    """Deform ``trajectory`` through ``targets`` with minimal change of shape (BTD).

    Parameters
    ----------
    trajectory : PiecewiseBezier
        Reference trajectory ``α`` (k segments, degree n, dimension d).
    target_times : array_like, shape (m,)
        Instants of the targets [s].
    targets : array_like, shape (m, d)
        Target points ``T_j`` [m]; the field of vectors is ``T_j − α(t_j)``.
    method : str
        ``"kkt"`` (closed form, default), ``"cvxpy:<SOLVER>"``, ``"qpsolvers:<solver>"``,
        ``"direct:clarabel"`` or ``"direct:osqp"``; :func:`btd_qp.available_methods` lists
        them.
    constraints : sequence of Constraint
        Constraint plugins (see :mod:`btd_qp.constraints`).
    settings : {"high", "default"}
        Solver tolerances: tight preset (default) or the solver's own defaults.
    solver_options : dict, optional
        Passed to the solver, overriding the preset.
    feasibility_tol, optimality_tol : float, optional
        Largest accepted relative violation of a constraint row, and relative distance from
        optimality; default per solver class (docs/guarantees.md).
    time_limit : float or None
        Seconds the solver may take (default :data:`DEFAULT_TIME_LIMIT`); passed to solvers
        that have a limit, enforced from outside for the others. ``None``: no limit.
    diagnose : bool
        On infeasibility, name the conflicting plugins (a few extra solves).
    start_state : array_like, shape (r+1, d), optional
        The start derivatives held with ``hold_start = r`` [m, m/s, m/s², …] (default: the
        reference's own), as :class:`~btd_qp.problem.DeformationProblem` takes them.
    options : LayoutOptions, optional
        The layout options as one validated object (or give them as keywords, not both).
    **layout_keywords
        Layout options (:class:`~btd_qp.options.LayoutOptions`): ``continuity``,
        ``fix_end_velocity``, ``pin_start``, ``pin_end``, ``hold_start``, ``target_weights``,
        ``soft_weight``, ``smoothness``, ``extra_cost``.

    Returns
    -------
    DeformationResult

    Raises
    ------
    InvalidInputError, SingularLayoutError, UnknownMethodError, SolverNotInstalledError,
    UnsupportedConstraintError, InfeasibleError, SolverTimeoutError, SolverFailedError

    Examples
    --------
    >>> import numpy as np
    >>> from btd_qp import PiecewiseBezier, deform
    >>> traj = PiecewiseBezier.through_points(np.c_[np.arange(8) * 2.0, np.zeros(8)],
    ...                                       np.arange(8) * 2.0)
    >>> times = traj.fig3_target_times()
    >>> targets = traj(times) + np.c_[np.zeros(8), np.sin(times / 14 * np.pi)]
    >>> res = deform(traj, times, targets)
    >>> bool(np.allclose(res.trajectory(times), targets))
    True
    """
    cons = _as_constraints(constraints)
    spec = parse_method(method)
    limit = _check_time_limit(time_limit)
    t0 = time.perf_counter()
    layout = layout_with_plugins(trajectory, target_times, cons, layout_keywords, options)
    program = _program(trajectory, layout, targets, cons, start_state)
    t1 = time.perf_counter()
    result = solve_program(
        program,
        spec,
        settings=settings,
        solver_options=solver_options,
        feasibility_tol=feasibility_tol,
        optimality_tol=optimality_tol,
        constraints=cons,
        diagnose=diagnose,
        time_limit=limit,
    )
    result.setup_time += t1 - t0
    return result


def _diagnosis_method(method: str) -> Method:
    """A method that can take every plugin: ``method`` itself if it takes cones."""
    spec = parse_method(method)
    if spec.takes_cones:
        return spec
    conic = conic_methods()
    preferred = [m for m in ("direct:clarabel", "cvxpy:CLARABEL") if m in conic]
    return parse_method((preferred or conic)[0])


def find_conflicting(
    problem: DeformationProblem,
    constraints: list[Constraint],
    method: str,
    *,
    time_limit: float | None = DEFAULT_TIME_LIMIT,
) -> list[str]:
    """A smallest set of plugins that cannot hold together (an irreducible conflict).

    Removing any one of the named plugins removes this conflict. Found by QuickXplain
    (recursive bisection: ``O(c log(n/c))`` feasibility solves for ``c`` culprits among ``n``
    plugins); each plugin's terms are computed once. Returns ``[]`` when the problem turns
    out feasible or no solver that takes the plugins is installed.
    """
    if not constraints:
        return []
    try:
        spec = _diagnosis_method(method)
    except (BTDError, IndexError):
        return []
    P0, q0, r0, head = btd_part(problem)
    from .plugin import FormulationContext

    ctx = FormulationContext(problem)
    c = problem.layout.cost_scale
    blocks = [plugin_blocks(p, p.terms(ctx), problem.n_vars, c) for p in constraints]
    opts = handle_options(spec, "high", None, time_limit)

    def feasible(subset: list[int]) -> bool:
        program = ConvexProgram(
            problem, P0, q0, r0, [head, *(b for i in subset for b in blocks[i])]
        )
        try:
            sol = setup_handle(program, spec, opts).solve(time_limit=time_limit)
        except BTDError:
            return False
        return sol.status != Status.INFEASIBLE and sol.success

    every = list(range(len(constraints)))
    if feasible(every):
        return []

    def explain(background: list[int], delta: bool, candidates: list[int]) -> list[int]:
        if delta and not feasible(background):
            return []
        if len(candidates) == 1:
            return candidates
        half = len(candidates) // 2
        first, second = candidates[:half], candidates[half:]
        from_second = explain(background + first, bool(first), second)
        from_first = explain(background + from_second, bool(from_second), first)
        return from_first + from_second

    core = explain([], False, every)
    return [constraints[i].name for i in sorted(core)]


@dataclass
class CrossCheckRow:
    """One method's outcome in a :class:`CrossCheckReport`.

    Attributes
    ----------
    method, solver_class : str
    status : str
        The result's status, or the error's status / class when it failed.
    deviation : float or None
        ``max|ε − ε_ref|`` relative to ``max(1, max|ε_ref|)``.
    tolerance : float
        :data:`TOLERANCES` of the class.
    agrees : bool
    setup_time, solve_time : float
    iterations : int or None
    error : str or None
        The message of the error raised, if any.
    """

    method: str
    solver_class: str
    status: str
    deviation: float | None
    tolerance: float
    agrees: bool
    setup_time: float = 0.0
    solve_time: float = 0.0
    iterations: int | None = None
    error: str | None = None


@dataclass
class CrossCheckReport:
    """Every method on one problem, against a reference solution.

    Attributes
    ----------
    reference : str
        Method whose ε is the ground truth (``"kkt"`` for equality problems, otherwise the
        most accurate interior-point solver).
    rows : list of CrossCheckRow
    """

    reference: str
    rows: list[CrossCheckRow]

    def table(self) -> str:
        """Markdown table of the rows."""
        head = (
            "| method | class | status | deviation [m] | tolerance | agrees "
            "| setup [ms] | solve [ms] |"
        )
        sep = "|---|---|---|---:|---:|:---:|---:|---:|"
        lines = [head, sep]
        for r in self.rows:
            dev = "—" if r.deviation is None else f"{r.deviation:.2e}"
            lines.append(
                f"| {r.method} | {r.solver_class} | {r.status} | {dev} | {r.tolerance:.0e} "
                f"| {'yes' if r.agrees else 'NO'} | {1e3 * r.setup_time:.3f} | "
                f"{1e3 * r.solve_time:.3f} |"
            )
        return "\n".join(lines)

    @property
    def all_agree(self) -> bool:
        """True when every method that ran agrees within its tolerance."""
        return all(r.agrees for r in self.rows if r.error is None)


def cross_check(
    trajectory: PiecewiseBezier,
    target_times: ArrayLike,
    targets: ArrayLike,
    methods: Sequence[str] | None = None,
    constraints: Sequence[Constraint] | None = (),
    *,
    settings: str = "high",
    time_limit: float | None = DEFAULT_TIME_LIMIT,
    start_state: ArrayLike | None = None,
    options: LayoutOptions | None = None,
    **layout_keywords: Any,
) -> CrossCheckReport:
    """Solve one problem with every installed method and compare with the closed form.

    Parameters
    ----------
    methods : sequence of str, optional
        Default: :func:`available_methods` (those that cannot take the plugins are listed
        with their error).
    trajectory, target_times, targets, constraints, settings, time_limit
        As :func:`deform`.
    start_state, options, **layout_keywords
        As :func:`deform`.

    Returns
    -------
    CrossCheckReport
    """
    cons = _as_constraints(constraints)
    specs = [parse_method(m) for m in (methods if methods is not None else available_methods())]
    layout = layout_with_plugins(trajectory, target_times, cons, layout_keywords, options)
    program = _program(trajectory, layout, targets, cons, start_state)
    reference = "kkt" if not program.has_inequalities else "cvxpy:CLARABEL"
    ref = solve_program(program, reference, constraints=cons, time_limit=time_limit)
    scale = max(1.0, float(np.abs(ref.displacements).max()))
    rows: list[CrossCheckRow] = []
    for spec in specs:
        klass = spec.solver_class
        try:
            res = solve_program(
                program, spec, settings=settings, diagnose=False, time_limit=time_limit
            )
        except BTDError as exc:
            rows.append(
                CrossCheckRow(
                    spec.name,
                    klass,
                    getattr(exc, "status", "") or type(exc).__name__,
                    None,
                    TOLERANCES[klass],
                    False,
                    error=str(exc),
                )
            )
            continue
        dev = float(np.abs(res.displacements - ref.displacements).max()) / scale
        rows.append(
            CrossCheckRow(
                spec.name,
                klass,
                str(res.status),
                dev,
                TOLERANCES[klass],
                dev <= TOLERANCES[klass],
                res.setup_time,
                res.solve_time,
                res.iterations,
            )
        )
    return CrossCheckReport(reference=reference, rows=rows)
