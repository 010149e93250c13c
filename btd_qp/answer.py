"""The one place where a backend's answer is checked, unscaled and turned into a result.

Every path — :func:`btd_qp.deform`, :class:`~btd_qp.compiled.CompiledDeformation`,
:func:`btd_qp.cross_check`, the comparison — hands its :class:`~btd_qp.backends.Solution` to
:func:`accept`, which

1. classifies a failure (time limit, infeasible — naming the conflicting plugins — or failed);
2. checks feasibility **row by row, relative to each row's own scale**
   ``max(|rhs_i|, ‖row_i‖₁ ‖x‖∞)`` (never an absolute floor), with a floor only at the
   floating-point resolution of the coordinates;
3. checks optimality: against the closed form when there are no inequalities, otherwise
   stationarity, dual feasibility and complementarity where the backend gives duals;
4. unscales: displacements, the paper's multipliers ``λ``, the BTD cost, residuals per
   constraint family (hard targets, soft-target misses, C0, C1, end conditions).

The tolerances are in :data:`FEASIBILITY_TOL`, :data:`OPTIMALITY_TOL` (docs/guarantees.md).
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .backends.base import Solution, Status
from .exceptions import InfeasibleError, SolverFailedError, SolverTimeoutError
from .problem import DeformationLayout, DeformationProblem
from .qp import ConvexProgram
from .trajectory import PiecewiseBezier

__all__ = [
    "FEASIBILITY_TOL",
    "OPTIMALITY_TOL",
    "TOLERANCES",
    "DeformationResult",
    "accept",
    "relative_violations",
]

# Agreement with the closed form, in metres relative to max(1, max|ε|), with settings="high"
# (what the cross-check and the comparison report).
TOLERANCES: dict[str, float] = {
    "closed-form": 1e-9,
    "interior-point/direct": 1e-6,
    "interior-point (SOCP reformulation)": 1e-5,
    "first-order": 1e-4,
}
# Largest accepted violation of a constraint row, relative to that row's own scale.
FEASIBILITY_TOL: dict[str, float] = {
    "closed-form": 1e-8,
    "interior-point/direct": 1e-6,
    "interior-point (SOCP reformulation)": 1e-5,
    "first-order": 1e-4,
}
# Largest accepted relative error of optimality: distance to the closed form (relative to
# max|ε*|), or the relative stationarity / complementarity residual.
OPTIMALITY_TOL: dict[str, float] = {
    "closed-form": 1e-8,
    "interior-point/direct": 1e-6,
    "interior-point (SOCP reformulation)": 1e-5,
    "first-order": 1e-4,
}
# Below this multiple of the machine epsilon times the coordinates' magnitude, a violation
# is beneath the resolution of the deformed control points themselves.
_RESOLUTION = 1e3 * np.finfo(float).eps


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
        Largest violation of each BTD constraint family (``"target"`` — the hard targets —,
        ``"C0"``, ``"C1"``, end velocities) in its own units (m, m/s); and
        ``"soft_target"``, the largest miss ``|S_ε(t_j) − T_j|`` of a soft target [m], which
        is a trade-off of the cost, not a violation (not counted by :attr:`max_residual`).
    plugin_violations : dict
        Largest violation of each plugin's convex constraints (scaled units, ≥ 0).
    status : Status
        ``"optimal"`` or ``"optimal_inaccurate"`` (a :class:`~btd_qp.backends.Status`).
    method : str
    setup_time, solve_time : float
        Seconds to build (or update) the solver's problem and to solve it.
    iterations : int or None
    problem : DeformationProblem
    info : dict
        ``"solver_status"`` (the solver's own words), ``"feasibility"`` and
        ``"optimality"`` (the relative errors found by the check), and backend details.
    """

    trajectory: PiecewiseBezier
    displacements: NDArray[np.float64]
    cost: float
    objective: float
    multipliers: NDArray[np.float64] | None
    residuals: dict[str, float]
    plugin_violations: dict[str, float]
    status: Status
    method: str
    setup_time: float
    solve_time: float
    iterations: int | None
    problem: DeformationProblem
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def max_residual(self) -> float:
        """Largest BTD constraint residual (soft-target misses excluded)."""
        return max((v for k, v in self.residuals.items() if k != "soft_target"), default=0.0)


def _fmt(value: float) -> str:
    return f"{float(value):.3g}"


def relative_violations(
    program: ConvexProgram, x: NDArray[np.float64]
) -> tuple[float, str, dict[str, float]]:
    """Largest violation of every row relative to the row's own scale.

    The scale of row ``i`` is ``max(|rhs_i|, ‖row_i‖₁ ‖x‖∞)`` — the magnitude of its data
    and of the answer — and a violation below ``_RESOLUTION ‖row_i‖₁ max(|Q|, |T|)`` (the
    floating-point resolution of the coordinates) counts as zero.

    Returns
    -------
    worst : float
    source : str
        Where the worst violation is (``"btd: target"``, a plugin name).
    per_source : dict
        Worst relative violation per source.
    """
    problem = program.problem
    xmax = float(np.abs(x).max(initial=0.0))
    coords = max(
        float(np.abs(problem.trajectory.control_points).max(initial=0.0)),
        float(np.abs(problem.targets).max(initial=0.0)),
    )
    out: dict[str, float] = {}
    for b, res in zip(program.blocks, program.block_residuals(x), strict=True):
        if b.kind == "cost" or not res.size:
            continue
        norms = b.row_norms
        if b.kind == "soc":
            rhs = np.maximum(
                np.linalg.norm(b.vecs[0].reshape(b.rows, b.dim), axis=1), np.abs(b.vecs[1])
            )
        else:
            rhs = np.abs(b.vecs[0])
        scale = np.maximum(rhs, norms * xmax)
        viol = np.abs(res)
        viol = np.where(viol <= _RESOLUTION * norms * coords, 0.0, viol)
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.where(viol > 0, viol / np.where(scale > 0, scale, 1.0), 0.0)
        if b.source == "btd":
            _btd_families(program, rel, out)
        else:
            out[b.source] = max(out.get(b.source, 0.0), float(rel.max(initial=0.0)))
    if not out:
        return 0.0, "", out
    source = max(out, key=lambda k: out[k])
    return out[source], source, out


def _btd_families(program: ConvexProgram, rel: NDArray[np.float64], out: dict[str, float]) -> None:
    lay = program.problem.layout
    per_row = rel.reshape(lay.n_rows, program.problem.dim).max(axis=1)
    for blk in lay.blocks:
        part = per_row[blk.start : blk.stop]
        if blk.kind == "joints":
            out["btd: C0"] = float(part[0::2].max(initial=0.0))
            out["btd: C1"] = float(part[1::2].max(initial=0.0))
        else:
            out[f"btd: {blk.kind}"] = float(part.max(initial=0.0))


def stationarity(program: ConvexProgram, x: NDArray[np.float64], sol: Solution) -> float | None:
    """Relative KKT error of ``(x, duals)``: the worst of stationarity, dual feasibility and
    complementarity (``None`` when the backend gave no duals)."""
    if sol.eq_duals is None or sol.ineq_duals is None or sol.cone_duals is None:
        return None
    nu, mu = sol.eq_duals, sol.ineq_duals
    if nu.shape != (program.A.shape[0],) or mu.shape != (program.G.shape[0],):
        return None
    px = program.P @ x
    terms = [px, program.q, program.A.T @ nu]
    if mu.size:
        terms.append(program.G.T @ mu)
    cones = program.cones
    if len(sol.cone_duals) != len(cones):
        return None
    for cone, (w, u) in zip(cones, sol.cone_duals, strict=True):
        terms.append(-(cone.F.T @ u) - (cone.c.T @ w))
    grad = np.sum(terms, axis=0)
    # the gradient's scale, at least that of a displacement of 1e-8 of the coordinates (an
    # answer "do nothing" has every term near zero)
    problem = program.problem
    coords = max(
        float(np.abs(problem.trajectory.control_points).max(initial=0.0)),
        float(np.abs(problem.targets).max(initial=0.0)),
    )
    p_norm = float(np.asarray(abs(program.P).sum(axis=1)).max(initial=0.0))
    scale = max(max(float(np.abs(t).max(initial=0.0)) for t in terms), 1e-8 * p_norm * coords)
    if scale == 0.0:
        return 0.0
    worst = float(np.abs(grad).max(initial=0.0)) / scale
    # dual feasibility and complementarity: a multiplier counts by its share of the
    # stationarity terms (μ_i ‖G_i‖₁ / scale), a slack by its row's own scale
    xmax = float(np.abs(x).max(initial=0.0))
    # multipliers are judged against the gradient the coordinates themselves would give:
    # near-zero multipliers of inactive rows are solver noise, not a wrong active set
    dual_scale = max(scale, p_norm * max(coords, xmax))
    if mu.size:
        g_norms = np.asarray(abs(program.G).sum(axis=1)).ravel()
        share = mu * g_norms / dual_scale
        worst = max(worst, float(max(0.0, -share.min())))
        slack = np.maximum(program.h - program.G @ x, 0.0)
        row_scale = np.maximum(np.abs(program.h), g_norms * xmax)
        with np.errstate(divide="ignore", invalid="ignore"):
            comp = np.where(row_scale > 0, np.abs(share) * slack / row_scale, 0.0)
        worst = max(worst, float(comp.max(initial=0.0)))
    for cone, (w, u) in zip(cones, sol.cone_duals, strict=True):
        umat = u.reshape(cone.count, cone.dim)
        norms = (
            np.asarray(abs(cone.F).sum(axis=1)).ravel().reshape(cone.count, cone.dim).sum(axis=1)
            + np.asarray(abs(cone.c).sum(axis=1)).ravel()
        )
        unorm = np.linalg.norm(umat, axis=1)
        share = norms / dual_scale
        worst = max(worst, float((np.maximum(unorm - w, 0.0) * share).max(initial=0.0)))
        t = cone.c @ x + cone.e
        X = (cone.F @ x + cone.g).reshape(cone.count, cone.dim)
        gap = np.abs(w * t + np.sum(umat * X, axis=1))
        cscale = np.maximum(np.maximum(np.abs(t), np.linalg.norm(X, axis=1)), norms * xmax)
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.where(cscale > 0, gap * share / cscale, 0.0)
        worst = max(worst, float(rel.max(initial=0.0)))
    return worst


_SOFT: weakref.WeakKeyDictionary[DeformationLayout, sp.csr_matrix] = weakref.WeakKeyDictionary()


def _soft_rows(layout: DeformationLayout) -> sp.csr_matrix:
    rows = _SOFT.get(layout)
    if rows is None:
        rows = sp.csr_matrix(layout.J[layout.soft_index])
        _SOFT[layout] = rows
    return rows


def _fail(
    program: ConvexProgram,
    sol: Solution,
    method: str,
    diagnose: Callable[[], list[str]] | None,
) -> SolverFailedError:
    if sol.status == Status.TIME_LIMIT:
        return SolverTimeoutError(
            f"{method} stopped at its time limit (status: {sol.solver_status}); raise "
            "time_limit or use a faster method",
            method=method,
            status=str(Status.TIME_LIMIT),
        )
    if sol.status == Status.INFEASIBLE:
        conflicting = diagnose() if diagnose is not None else []
        msg = f"{method} reports the problem infeasible (status: {sol.solver_status})"
        if conflicting:
            msg += f"; conflicting plugin(s): {', '.join(conflicting)}"
        return InfeasibleError(
            msg, method=method, status=str(Status.INFEASIBLE), conflicting=conflicting
        )
    return SolverFailedError(
        f"{method} failed (status: {sol.solver_status or sol.status}). Try another method "
        "(btd_qp.available_methods()) or settings='high'.",
        method=method,
        status=sol.solver_status or str(sol.status),
        details=sol.info,
    )


def accept(
    program: ConvexProgram,
    sol: Solution,
    method: str,
    solver_class: str,
    *,
    feasibility_tol: float | None = None,
    optimality_tol: float | None = None,
    closed_form: Callable[[], NDArray[np.float64]] | None = None,
    diagnose: Callable[[], list[str]] | None = None,
) -> DeformationResult:
    """Check ``sol`` against ``program`` and return the unscaled result.

    Parameters
    ----------
    program : ConvexProgram
    sol : Solution
    method : str
        Name used in messages and in the result.
    solver_class : str
        Key of the tolerance tables.
    feasibility_tol, optimality_tol : float, optional
        Override the class's tolerances.
    closed_form : callable, optional
        Returns the exact ``x`` of an equality-only program (the optimality reference);
        ``None`` skips that comparison (the closed form itself).
    diagnose : callable, optional
        Returns the conflicting plugins' names when the solver reports infeasibility.

    Raises
    ------
    SolverTimeoutError, InfeasibleError, SolverFailedError
    """
    if not sol.success:
        raise _fail(program, sol, method, diagnose)
    x = sol.x
    assert x is not None
    problem = program.problem
    lay = problem.layout
    checked_by_kkt = sol.info.get("checked_by") == "KKTSystem"
    feas_tol = FEASIBILITY_TOL[solver_class] if feasibility_tol is None else feasibility_tol
    opt_tol = OPTIMALITY_TOL[solver_class] if optimality_tol is None else optimality_tol
    info: dict[str, Any] = {**sol.info, "solver_status": sol.solver_status}
    if not checked_by_kkt:
        worst, where, per_source = relative_violations(program, x)
        info["feasibility"] = worst
        if worst > feas_tol:
            raise SolverFailedError(
                f"{method} reported '{sol.solver_status}' but its point violates the "
                f"constraints (largest relative violation {_fmt(worst)} in {where!r}, "
                f"tolerance {_fmt(feas_tol)}); the answer is rejected. Tighten the solver's "
                "tolerances (settings='high') or use another method.",
                method=method,
                status="constraint violation",
                details=per_source,
            )
        if not program.has_inequalities and closed_form is not None:
            exact = closed_form()
            size = max(float(np.abs(exact).max(initial=0.0)), _RESOLUTION)
            error = float(np.abs(x - exact).max(initial=0.0)) / size
            info["optimality"] = error
            if error > opt_tol:
                raise SolverFailedError(
                    f"{method} reported '{sol.solver_status}' but its point is not optimal: "
                    f"it differs from the closed form by {_fmt(error)} (relative; tolerance "
                    f"{_fmt(opt_tol)}). This problem has no inequalities: method='kkt' "
                    "solves it exactly.",
                    method=method,
                    status="not optimal",
                    details={"relative_error": error},
                )
        elif program.has_inequalities:
            error_kkt = stationarity(program, x, sol)
            if error_kkt is not None:
                info["optimality"] = error_kkt
                if error_kkt > opt_tol:
                    raise SolverFailedError(
                        f"{method} reported '{sol.solver_status}' but its point is not "
                        f"optimal: relative KKT residual {_fmt(error_kkt)} (stationarity, "
                        f"complementarity; tolerance {_fmt(opt_tol)}). Tighten the solver's "
                        "tolerances (settings='high') or use another method.",
                        method=method,
                        status="not optimal",
                        details={"kkt_residual": error_kkt},
                    )
    d = problem.dim
    eps = x.reshape(lay.k, lay.degree + 1, d)
    c = lay.cost_scale
    lam = None
    n_btd = program.n_btd_rows
    if sol.eq_duals is not None and sol.eq_duals.size >= n_btd:
        lam = lay.row_scale[:, None] * sol.eq_duals[:n_btd].reshape(lay.n_rows, d) / c
    head = program.blocks[0]
    btd_res = (head.mats[0] @ x - head.vecs[0]).reshape(lay.n_rows, d) / lay.row_scale[:, None]
    residuals = lay.residuals_by_family(btd_res)
    if lay.soft_index.size:
        miss = _soft_rows(lay) @ eps.reshape(-1, d) - problem.vectors[lay.soft_index]
        residuals["soft_target"] = float(np.linalg.norm(miss, axis=1).max())
    cost = (0.5 * float(x @ (program.P0 @ x)) + float(program.q0 @ x) + program.r0) / c
    violations = program.violations(x)
    violations.pop("btd", None)
    return DeformationResult(
        trajectory=PiecewiseBezier(
            problem.trajectory.control_points + eps, lay.breakpoints, copy=False
        ),
        displacements=eps,
        cost=cost,
        objective=program.objective(x) / c,
        multipliers=lam,
        residuals=residuals,
        plugin_violations=violations,
        status=Status.INACCURATE if sol.status == Status.INACCURATE else Status.OPTIMAL,
        method=method,
        setup_time=sol.setup_time,
        solve_time=sol.solve_time,
        iterations=sol.iterations,
        problem=problem,
        info=info,
    )
