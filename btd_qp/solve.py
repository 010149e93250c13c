"""``deform()``: one BTD problem, any method; ``cross_check()``: all methods vs the closed form."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_float_array
from .backends import BackendSolution, available_methods, parse_method, settings_for, solver_class
from .backends.cvxpy_ import cvxpy_solve
from .backends.kkt_ import kkt_solve
from .backends.qpsolvers_ import qpsolvers_solve
from .exceptions import (
    BTDError,
    InfeasibleError,
    InvalidInputError,
    SolverFailedError,
)
from .options import LayoutOptions
from .plugin import Constraint
from .problem import DeformationLayout, DeformationProblem, options_with_plugins
from .qp import ConvexProgram, build_program
from .trajectory import PiecewiseBezier

__all__ = [
    "TOLERANCES",
    "CrossCheckReport",
    "DeformationResult",
    "cross_check",
    "deform",
    "solve_program",
]

# Agreement with the closed form, in metres relative to max(1, max|ε|), with settings="high".
TOLERANCES: dict[str, float] = {
    "closed-form": 1e-9,
    "interior-point/direct": 1e-6,
    "interior-point (SOCP reformulation)": 1e-5,
    "first-order": 1e-4,
}
# Largest constraint violation accepted from a solver, relative to max(1, |b|, |h|).
FEASIBILITY_TOL: dict[str, float] = {
    "closed-form": 1e-8,
    "interior-point/direct": 1e-6,
    "interior-point (SOCP reformulation)": 1e-5,
    "first-order": 1e-4,
}

_INFEASIBLE_WORDS = ("infeasible", "primal_infeasible", "dual_infeasible", "unbounded")


@dataclass
class DeformationResult:
    """Outcome of one deformation.

    Attributes
    ----------
    trajectory : PiecewiseBezier
        The deformed trajectory ``S_ε(α)`` (eq. 3).
    displacements : ndarray, shape (k, n+1, d)
        Control-point displacements ``ε`` [m].
    cost : float
        BTD cost (eq. 4/11) ``∫ ||S_ε − α||² dt`` plus soft-target penalties [m²·s].
    objective : float
        Full objective including plugin cost terms [m²·s].
    multipliers : ndarray, shape (rows, d) or None
        The paper's ``λ`` of the BTD equality rows (``D X = b`` convention), where the
        solver reports duals.
    residuals : dict
        Largest violation of each BTD constraint family (targets, C0, C1, end velocities)
        in its own units (m, m/s).
    plugin_violations : dict
        Largest violation of each plugin's convex constraints (scaled units, ≥ 0).
    status : str
        Solver status.
    method : str
    setup_time, solve_time : float
        Seconds to build the solver's problem and to solve it.
    iterations : int or None
    problem : DeformationProblem
    """

    trajectory: PiecewiseBezier
    displacements: NDArray[np.float64]
    cost: float
    objective: float
    multipliers: NDArray[np.float64] | None
    residuals: dict[str, float]
    plugin_violations: dict[str, float]
    status: str
    method: str
    setup_time: float
    solve_time: float
    iterations: int | None
    problem: DeformationProblem
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def max_residual(self) -> float:
        """Largest BTD constraint residual."""
        return max(self.residuals.values(), default=0.0)


def _as_constraints(constraints: Sequence[Constraint] | Constraint | None) -> list[Constraint]:
    if constraints is None:
        return []
    if isinstance(constraints, Constraint):
        return [constraints]
    out = list(constraints)
    for c in out:
        if not isinstance(c, Constraint):
            raise InvalidInputError(
                "constraints must be instances of btd_qp.plugin.Constraint (e.g. "
                f"constraints.CurvatureBound(0.5)), got {type(c).__name__}"
            )
    return out


def _dispatch(
    program: ConvexProgram,
    method: str,
    settings: str,
    solver_options: dict[str, Any] | None,
    warm_start: bool = False,
) -> BackendSolution:
    family, solver = parse_method(method)
    opts = {**settings_for(method, settings), **(solver_options or {})}
    if family == "kkt":
        return kkt_solve(program)
    if family == "cvxpy":
        return cvxpy_solve(program, solver, warm_start=warm_start, **opts)
    return qpsolvers_solve(program, solver, **opts)


def solve_program(
    program: ConvexProgram,
    method: str = "kkt",
    *,
    settings: str = "high",
    solver_options: dict[str, Any] | None = None,
    feasibility_tol: float | None = None,
    constraints: Sequence[Constraint] = (),
    diagnose: bool = True,
) -> DeformationResult:
    """Solve an assembled program and check the answer before returning it.

    Raises
    ------
    InfeasibleError
        The solver reports infeasibility; ``conflicting`` names the plugins whose removal
        makes the problem feasible (when ``diagnose``).
    SolverFailedError
        The solver failed, or reported success with a point violating the constraints.
    """
    sol = _dispatch(program, method, settings, solver_options)
    problem = program.problem
    lay = problem.layout
    klass = solver_class(method)
    if not sol.success or sol.x is None:
        status = sol.status.lower()
        if any(w in status for w in _INFEASIBLE_WORDS) or (
            program.has_inequalities and sol.x is None and "error" not in status
        ):
            conflicting = (
                find_conflicting(program.problem, list(constraints), method)
                if diagnose and constraints
                else []
            )
            msg = f"{method} reports the problem infeasible (status: {sol.status})"
            if conflicting:
                msg += f"; conflicting plugin(s): {', '.join(conflicting)}"
            raise InfeasibleError(msg, method=method, status=sol.status, conflicting=conflicting)
        raise SolverFailedError(
            f"{method} failed (status: {sol.status}). Try another method from "
            f"{available_methods()} or settings='high'.",
            method=method,
            status=sol.status,
            details=sol.info,
        )
    x = sol.x
    tol = feasibility_tol if feasibility_tol is not None else FEASIBILITY_TOL[klass]
    scale = max(
        1.0,
        float(np.abs(program.b).max(initial=0.0)),
        float(np.abs(program.h).max(initial=0.0)),
    )
    violations = program.violations(x)
    worst = max(violations.values(), default=0.0)
    if not np.isfinite(x).all() or worst > tol * scale:
        bad = max(violations, key=lambda name: violations[name]) if violations else "?"
        advice = (
            "The system is ill-conditioned: very heavy soft targets (weights ≫ 1e6) behave "
            "like hard ones — make them hard."
            if klass == "closed-form"
            else "Tighten the solver's tolerances (settings='high') or use another method."
        )
        raise SolverFailedError(
            f"{method} reported '{sol.status}' but its point violates the constraints "
            f"(largest violation {worst:.3g} in {bad!r}, tolerance {tol * scale:.3g}); the "
            f"answer is rejected. {advice}",
            method=method,
            status="constraint violation",
            details=violations,
        )
    eps = x.reshape(lay.k, lay.degree + 1, problem.dim)
    lam = None
    if sol.eq_duals is not None and sol.eq_duals.size >= program.n_btd_rows:
        nu = sol.eq_duals[: program.n_btd_rows].reshape(lay.n_rows, problem.dim)
        lam = lay.row_scale[:, None] * nu / lay.cost_scale
    plugin_viol = {k: v for k, v in violations.items() if k != "btd"}
    return DeformationResult(
        trajectory=problem.deformed(eps),
        displacements=eps,
        cost=problem.cost(eps),
        objective=program.objective(x) / lay.cost_scale,
        multipliers=lam,
        residuals=problem.residuals(eps),
        plugin_violations=plugin_viol,
        status=sol.status,
        method=method,
        setup_time=sol.setup_time,
        solve_time=sol.solve_time,
        iterations=sol.iterations,
        problem=problem,
        info=sol.info,
    )


def layout_with_plugins(
    trajectory: PiecewiseBezier,
    target_times: ArrayLike,
    constraints: Sequence[Constraint],
    options: dict[str, Any],
) -> DeformationLayout:
    """The layout of ``trajectory``'s breakpoints and degree, with the plugins' target weights.

    ``options`` are the layout options of :func:`deform` (``soft_weight`` included).
    """
    if not isinstance(trajectory, PiecewiseBezier):
        raise InvalidInputError(
            f"trajectory must be a PiecewiseBezier, got {type(trajectory).__name__}"
        )
    base = LayoutOptions.from_keywords(options, where="deform")
    tt = np.atleast_1d(as_float_array(target_times, "target_times", ndim=(0, 1)))
    opts = options_with_plugins(base, tt.shape[0], constraints)
    return DeformationLayout(trajectory.breakpoints, tt, trajectory.degree, options=opts)


def _problem_with_plugins(
    trajectory: PiecewiseBezier,
    target_times: ArrayLike,
    targets: ArrayLike,
    constraints: list[Constraint],
    options: dict[str, Any],
) -> DeformationProblem:
    opts = dict(options)
    start_state = opts.pop("start_state", None)
    layout = layout_with_plugins(trajectory, target_times, constraints, opts)
    return DeformationProblem(
        trajectory, layout.target_times, targets, layout=layout, start_state=start_state
    )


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
    **options: Any,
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
        ``"kkt"`` (closed form, default), ``"cvxpy:<SOLVER>"`` or ``"qpsolvers:<solver>"``;
        :func:`btd_qp.available_methods` lists them.
    constraints : sequence of Constraint
        Constraint plugins (see the ``constraints`` package).
    settings : {"high", "default"}
        Solver tolerances: tight preset (default) or the solver's own defaults.
    solver_options : dict, optional
        Passed to the solver, overriding the preset.
    feasibility_tol : float, optional
        Largest accepted constraint violation, relative to ``max(1, |b|, |h|)``; defaults
        per solver class (:data:`FEASIBILITY_TOL`).
    **options
        Layout options (:class:`~btd_qp.options.LayoutOptions`): ``continuity``,
        ``fix_end_velocity``, ``pin_start``, ``pin_end``, ``hold_start``, ``target_weights``,
        ``soft_weight``, ``smoothness``, ``extra_cost``; and ``start_state`` (shape (r+1, d),
        the values held with ``hold_start = r``, default the reference's own).

    Returns
    -------
    DeformationResult

    Raises
    ------
    InvalidInputError, SingularLayoutError, UnknownMethodError, SolverNotInstalledError,
    UnsupportedConstraintError, InfeasibleError, SolverFailedError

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
    parse_method(method)
    t0 = time.perf_counter()
    problem = _problem_with_plugins(trajectory, target_times, targets, cons, options)
    if method == "kkt" and not cons:
        return _plain_kkt(problem, t0)
    program = build_program(problem, cons)
    t1 = time.perf_counter()
    result = solve_program(
        program,
        method,
        settings=settings,
        solver_options=solver_options,
        feasibility_tol=feasibility_tol,
        constraints=cons,
    )
    result.setup_time += t1 - t0
    return result


def _plain_kkt(problem: DeformationProblem, t0: float) -> DeformationResult:
    """Closed form without plugins: no conic program is assembled (the fast path)."""
    from .kkt import KKTSystem

    system = KKTSystem(problem.layout)
    t1 = time.perf_counter()
    eps, lam = system.solve(problem)
    t2 = time.perf_counter()
    residuals = problem.residuals(eps)  # KKTSystem.solve checked them, relative to the scale
    factorisation = "dense LU" if system._dense_inv is not None else "banded LU"
    cost = problem.cost(eps)
    return DeformationResult(
        trajectory=problem.deformed(eps),
        displacements=eps,
        cost=cost,
        objective=cost,
        multipliers=lam,
        residuals=residuals,
        plugin_violations={},
        status="optimal",
        method="kkt",
        setup_time=t1 - t0,
        solve_time=t2 - t1,
        iterations=None,
        problem=problem,
        info={"factorisation": factorisation},
    )


def find_conflicting(
    problem: DeformationProblem, constraints: list[Constraint], method: str
) -> list[str]:
    """Names of plugins whose removal (one at a time) makes the problem feasible.

    If no single removal helps, a deletion filter returns an irreducible conflicting set.
    """

    def feasible(subset: list[Constraint]) -> bool:
        try:
            program = build_program(problem, subset)
            m = method
            if program.has_inequalities and m == "kkt":
                m = "cvxpy:CLARABEL"
            if program.cones and not m.startswith("cvxpy:"):
                m = "cvxpy:CLARABEL"
            solve_program(program, m, constraints=subset, diagnose=False)
            return True
        except InfeasibleError:
            return False
        except BTDError:
            return False

    single = [
        c.name
        for i, c in enumerate(constraints)
        if feasible(constraints[:i] + constraints[i + 1 :])
    ]
    if single:
        return single
    # deletion filter: drop members while the rest stays infeasible
    core = list(constraints)
    i = 0
    while i < len(core):
        trial = core[:i] + core[i + 1 :]
        if not feasible(trial):
            core = trial
        else:
            i += 1
    return [c.name for c in core] if not feasible(core) else []


@dataclass
class CrossCheckReport:
    """Every method on one problem, against a reference solution.

    Attributes
    ----------
    reference : str
        Method whose ε is the ground truth (``"kkt"`` for equality problems, otherwise the
        most accurate interior-point solver).
    rows : list of dict
        One per method: ``method, class, status, deviation, tolerance, agrees, setup_time,
        solve_time, iterations, error``.
    """

    reference: str
    rows: list[dict[str, Any]]

    def table(self) -> str:
        """Markdown table of the rows."""
        head = (
            "| method | class | status | deviation [m] | tolerance | agrees "
            "| setup [ms] | solve [ms] |"
        )
        sep = "|---|---|---|---:|---:|:---:|---:|---:|"
        lines = [head, sep]
        for r in self.rows:
            dev = "—" if r["deviation"] is None else f"{r['deviation']:.2e}"
            lines.append(
                f"| {r['method']} | {r['class']} | {r['status']} | {dev} | {r['tolerance']:.0e} "
                f"| {'yes' if r['agrees'] else 'NO'} | {1e3 * r['setup_time']:.3f} | "
                f"{1e3 * r['solve_time']:.3f} |"
            )
        return "\n".join(lines)

    @property
    def all_agree(self) -> bool:
        """True when every method that ran agrees within its tolerance."""
        return all(r["agrees"] for r in self.rows if r["error"] is None)


def cross_check(
    trajectory: PiecewiseBezier,
    target_times: ArrayLike,
    targets: ArrayLike,
    methods: Sequence[str] | None = None,
    constraints: Sequence[Constraint] | None = (),
    *,
    settings: str = "high",
    **options: Any,
) -> CrossCheckReport:
    """Solve one problem with every installed method and compare with the closed form.

    Parameters
    ----------
    methods : sequence of str, optional
        Default: :func:`available_methods` (those that cannot take the plugins are listed
        with their error).

    Returns
    -------
    CrossCheckReport
    """
    cons = _as_constraints(constraints)
    problem = _problem_with_plugins(trajectory, target_times, targets, cons, options)
    program = build_program(problem, cons)
    methods = list(methods) if methods is not None else available_methods()
    reference = "kkt" if not program.has_inequalities else "cvxpy:CLARABEL"
    ref = solve_program(program, reference, settings="high", constraints=cons)
    scale = max(1.0, float(np.abs(ref.displacements).max()))
    rows: list[dict[str, Any]] = []
    for method in methods:
        klass = solver_class(method)
        row: dict[str, Any] = {
            "method": method,
            "class": klass,
            "tolerance": TOLERANCES[klass],
            "deviation": None,
            "agrees": False,
            "setup_time": 0.0,
            "solve_time": 0.0,
            "iterations": None,
            "error": None,
            "status": "",
        }
        try:
            res = solve_program(
                program, method, settings=settings, constraints=cons, diagnose=False
            )
        except BTDError as exc:
            row["status"] = getattr(exc, "status", "") or type(exc).__name__
            row["error"] = str(exc)
            rows.append(row)
            continue
        dev = float(np.abs(res.displacements - ref.displacements).max()) / scale
        row.update(
            status=res.status,
            deviation=dev,
            agrees=dev <= TOLERANCES[klass],
            setup_time=res.setup_time,
            solve_time=res.solve_time,
            iterations=res.iterations,
        )
        rows.append(row)
    return CrossCheckReport(reference=reference, rows=rows)
