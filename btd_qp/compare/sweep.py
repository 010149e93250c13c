"""The measurement loop of the solver comparison: :func:`run_comparison`.

Three passes over a grid of problems (``family × k × seed``), methods and settings:

1. **Problems** (parallel, on the executor): generate every problem and its ground truth —
   the closed form (``"kkt"``) for equality-only families, otherwise CLARABEL through
   cvxpy at ``settings="high"``, the most accurate interior-point solution.

Then, size by size in increasing order:

2. **Accuracy** (parallel, on the executor): each ``(problem, method, settings)`` is solved
   once, cold then warm, in a forked child process killed at the time limit. Deviation from
   the ground truth, largest constraint violation, status and iterations are recorded; a
   crash, an exception or a time-out is a recorded outcome, never the end of the sweep.
3. **Timing** (serial, while the workers are idle): every combination that finished in
   pass 2 is solved ``repeats`` times after one untimed warm-up, in a forked timing child
   killed at the time limit (kept between combinations, replaced after a hang or a crash).
   The times are measured inside the child after its warm-up, so the fork and its
   copy-on-write page faults do not enter them; setup and solve times of each repeat are
   recorded, medians and min–max reported. Nothing else of the sweep runs meanwhile, so
   the measurements do not disturb each other, and a solver that hangs or crashes there
   is a recorded outcome.

Every problem of pass 1 is also generated in a child with a limit; the results so far can
be written after every size (``checkpoint``), and Ctrl-C ends the sweep with
:class:`ComparisonInterrupted`, which carries them.

A method whose cold time, extrapolated to the next size, exceeds ``skip_above_s`` — or
that timed out — is skipped at the larger sizes of that family, with the reason recorded.
What "cold" and "warm" mean depends on the method (see :data:`WARM_MEANING`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fnmatch
import gc
import importlib
import math
import os
import pickle
import platform
import select
import signal
import sys
import time
import warnings
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..answer import relative_violations
from ..backends import Solution, available_methods, parse_method
from ..exceptions import (
    BTDError,
    InvalidInputError,
    SolverFailedError,
    UnknownMethodError,
    UnsupportedConstraintError,
)
from ..kkt import KKTSystem
from ..operator import DeformationOperator
from ..qp import ConvexProgram, build_program
from ..solve import FEASIBILITY_TOL, TOLERANCES, handle_options, setup_handle, solve_program
from .families import FAMILIES, ProblemSpec, family_available, make_problem, resolve_families
from .report import ACCURACY_COLUMNS, ComparisonResult

__all__ = [
    "DEFAULT_SIZES",
    "MAX_SIZE",
    "QUICK_SIZES",
    "SETTINGS",
    "WARM_MEANING",
    "Attempt",
    "ComparisonInterrupted",
    "ComparisonResult",
    "MethodSpec",
    "blas_threads",
    "comparison_methods",
    "parse_method_spec",
    "resolve_methods",
    "run_comparison",
    "run_isolated",
]

#: Sizes ``k`` of the default grid.
DEFAULT_SIZES: tuple[int, ...] = (4, 16, 64, 256, 1024)
#: Sizes of ``--quick``.
QUICK_SIZES: tuple[int, ...] = (4, 8)
#: Largest ``k`` the comparison accepts: a problem and its ground truth take about
#: 32 kB per segment (1 GB at k = 32768, measured), so larger sizes would not fit the
#: memory of several workers of an ordinary machine.
MAX_SIZE = 100_000
#: The named solver settings (:func:`btd_qp.backends.settings_for`).
SETTINGS: tuple[str, ...] = ("default", "high")
#: Ground truth of the families with inequalities.
REFERENCE_CONIC = "cvxpy:CLARABEL"

#: What the warm start is, per kind of method.
WARM_MEANING: dict[str, str] = {
    "kkt": "re-solve with the KKT factorisation of the cold run (no new assembly or "
    "factorisation); setup 0",
    "operator": "second op.deform() with the already built operator; setup 0",
    "cvxpy": "second solve of the same handle (prob.solve(warm_start=True) of the same cvxpy "
    "Problem): no re-canonicalisation; solvers that accept a starting point (OSQP, SCS, "
    "PROXQP, …) start from the cold solution, the others start from scratch",
    "qpsolvers": "second solve of the same handle with initvals = the cold solution "
    "(used by the backends that accept one, ignored by the others); setup 0",
    "direct": "second solve of the same handle (Clarabel / OSQP object kept; OSQP starts "
    "from the cold solution); setup 0",
    "reduced": "second solve of the same handle (the elimination and its factor kept; DAQP "
    "starts from the cold solve's active set, SQP from its half-planes); setup 0",
    "compiled": "second CompiledDeformation.solve(): the handle's data are only updated",
}


# --------------------------------------------------------------------------- methods
@dataclass(frozen=True)
class MethodSpec:
    """A method of the comparison, optionally with solver options.

    Attributes
    ----------
    name : str
        As written in the output, e.g. ``"cvxpy:OSQP"`` or ``"cvxpy:OSQP(max_iter=1)"``.
    base : str
        A method string of :func:`btd_qp.available_methods` (``"kkt"``,
        ``"cvxpy:<SOLVER>"``, ``"qpsolvers:<solver>"``, ``"direct:<solver>"``), or one of the
        comparison's two ways of calling: ``"operator"`` (the precomputed operator) and
        ``"compiled:<method>"`` (:class:`~btd_qp.compiled.CompiledDeformation`).
    options : dict
        Solver options added on top of the settings preset.
    """

    name: str
    base: str
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def kind(self) -> str:
        """``"kkt"``, ``"operator"``, ``"cvxpy"``, ``"qpsolvers"``, ``"direct"``,
        ``"reduced"`` or ``"compiled"``."""
        return self.base.split(":", 1)[0]

    @property
    def solver(self) -> str:
        """The solver after the colon (empty for the closed forms)."""
        return self.base.split(":", 1)[1] if ":" in self.base else ""

    @property
    def solver_class(self) -> str:
        """Tolerance class (:func:`btd_qp.backends.solver_class`)."""
        if self.kind == "operator":
            return "closed-form"
        return parse_method(self.solver if self.kind == "compiled" else self.base).solver_class


def _compiled_available() -> tuple[bool, str]:
    try:
        module = importlib.import_module("btd_qp.compiled")
    except ImportError as exc:
        return False, f"btd_qp.compiled is not available ({exc})"
    if not hasattr(module, "CompiledDeformation"):
        return False, "btd_qp.compiled has no CompiledDeformation"
    return True, ""


#: Compiled (re-solve) variants in the default method set; ``'compiled:*'`` selects all.
DEFAULT_COMPILED: tuple[str, ...] = (
    "compiled:cvxpy:CLARABEL",
    "compiled:cvxpy:OSQP",
    "compiled:direct:clarabel",
    "compiled:direct:osqp",
)


def comparison_methods(*, default_only: bool = False) -> list[str]:
    """Every method the comparison can run here: closed form, operator, solvers, compiled.

    Parameters
    ----------
    default_only : bool, keyword-only
        Only the compiled variants of :data:`DEFAULT_COMPILED` (the default method set);
        otherwise the compiled path with every cvxpy solver and both direct engines.
    """
    out = ["kkt", "operator", *available_methods()[1:]]
    if _compiled_available()[0]:
        compiled = [f"compiled:{m}" for m in available_methods()]
        if default_only:
            compiled = [c for c in compiled if c in DEFAULT_COMPILED]
        out += compiled
    return out


def _parse_options(text: str, method: str) -> dict[str, Any]:
    import ast

    try:
        call = ast.parse(f"f({text})", mode="eval").body
        if not isinstance(call, ast.Call) or call.args:
            raise ValueError("positional arguments")
        return {kw.arg: ast.literal_eval(kw.value) for kw in call.keywords if kw.arg}
    except (SyntaxError, ValueError) as exc:
        raise UnknownMethodError(
            f"cannot read the options of {method!r}: write them as name(key=value, ...), "
            f"e.g. 'cvxpy:OSQP(max_iter=1)' ({exc})"
        ) from exc


def parse_method_spec(text: str) -> MethodSpec:
    """``"cvxpy:OSQP"`` or ``"cvxpy:OSQP(max_iter=1, eps_abs=1e-3)"`` → :class:`MethodSpec`.

    Raises
    ------
    UnknownMethodError
        The base method is not available here (the message lists the valid ones), or the
        options cannot be read.
    """
    text = text.strip()
    options: dict[str, Any] = {}
    base = text
    if text.endswith(")") and "(" in text:
        base, _, rest = text.partition("(")
        options = _parse_options(rest[:-1], text)
    valid = comparison_methods()
    try:
        name = _canonical(base)
    except UnknownMethodError:
        name = ""
    if name not in valid:
        raise UnknownMethodError(
            f"unknown or unavailable method {base!r}; valid methods here: {', '.join(valid)}"
        )
    return MethodSpec(text if options else name, name, options)


def _canonical(base: str) -> str:
    """The comparison's name of ``base``: a method string in the library's one grammar
    (:func:`btd_qp.backends.parse_method`), ``"operator"``, or ``"compiled:<method>"``.

    Raises :class:`UnknownMethodError` / :class:`SolverNotInstalledError` as
    :func:`~btd_qp.backends.parse_method` does, with its install hints.
    """
    base = base.strip()
    if base.lower() == "operator":
        return "operator"
    prefix, sep, rest = base.partition(":")
    if sep and prefix.lower() == "compiled":
        return f"compiled:{parse_method(rest).name}"
    return parse_method(base).name


def _split_top_level(text: str) -> list[str]:
    """Split on commas that are not inside parentheses."""
    parts: list[str] = []
    cur: list[str] = []
    depth = 0
    for ch in text:
        if ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts if p.strip()]


def resolve_methods(patterns: Sequence[str] | str | None) -> list[MethodSpec]:
    """Methods matching names or glob patterns (``'cvxpy:*'``, ``'*osqp*'``), in order.

    Parameters
    ----------
    patterns : sequence of str or comma-separated str, optional
        ``None`` or ``"all"``: every method of :func:`comparison_methods`. A name may carry
        options: ``"cvxpy:OSQP(max_iter=1)"`` (a variant, compared under that name).

    Raises
    ------
    UnknownMethodError
        A name or pattern that matches no available method; the message lists the valid
        ones.
    """
    valid = comparison_methods()
    if patterns is None or patterns in ("all", ["all"]):
        return [MethodSpec(m, m) for m in comparison_methods(default_only=True)]
    items = _split_top_level(patterns) if isinstance(patterns, str) else list(patterns)
    out: list[MethodSpec] = []
    seen: set[str] = set()
    for item in items:
        if item == "all":
            matched = [MethodSpec(m, m) for m in comparison_methods(default_only=True)]
        elif any(c in item for c in "*?[") and not item.endswith(")"):
            names = [m for m in valid if fnmatch.fnmatch(m.lower(), item.lower())]
            if not names:
                raise UnknownMethodError(
                    f"method pattern {item!r} matches nothing; valid methods here: "
                    f"{', '.join(valid)}"
                )
            matched = [MethodSpec(m, m) for m in names]
        else:
            matched = [parse_method_spec(item)]
        for spec in matched:
            if spec.name not in seen:
                seen.add(spec.name)
                out.append(spec)
    if not out:
        raise UnknownMethodError(f"no method given; valid methods here: {', '.join(valid)}")
    return out


# --------------------------------------------------------------------------- runners
@dataclass
class Attempt:
    """One solve of one method on one problem.

    Attributes
    ----------
    start : {"cold", "warm"}
    setup_time_s : float
        Seconds from the problem data to a solver ready to run (assembly included).
    solve_time_s : float
        Seconds of the solve call.
    assembly_time_s : float
        Part of the setup spent assembling the BTD program (common to all QP methods).
    solver_time_s : float or None
        The solver's own report of its solve time, where it gives one.
    iterations : int or None
    status : str
        The solver's own status.
    converged : bool
        The solver claims a solution and returned a point.
    x : ndarray, shape (n_vars,) or None
        ``ε.ravel()`` [m].
    """

    start: str
    setup_time_s: float
    solve_time_s: float
    assembly_time_s: float = 0.0
    solver_time_s: float | None = None
    iterations: int | None = None
    status: str = ""
    converged: bool = False
    x: NDArray[np.float64] | None = None


class NotApplicableError(BTDError):
    """The method cannot take this problem (e.g. the closed form with inequalities)."""


def _assemble(spec: ProblemSpec) -> tuple[ConvexProgram, float]:
    t0 = time.perf_counter()
    cons = spec.constraints()
    program = build_program(spec.problem(cons), cons)
    return program, time.perf_counter() - t0


def _run_kkt(spec: ProblemSpec, method: MethodSpec, settings: str) -> list[Attempt]:
    # not the generic handle: the closed form needs no QP assembly, which the kkt handle's
    # program would add to its setup time
    if spec.plugins:
        raise NotApplicableError("the closed form takes equality-constrained BTD only")
    # the closed form needs no QP assembly: layout + problem, factorise D, solve (eqs. 9-12)
    t0 = time.perf_counter()
    problem = spec.problem([])
    system = KKTSystem(problem.layout)
    t1 = time.perf_counter()
    cold, _ = system.solve(problem)
    t2 = time.perf_counter()
    warm, _ = system.solve(problem)
    t3 = time.perf_counter()
    return [
        Attempt("cold", t1 - t0, t2 - t1, 0.0, None, None, "optimal", True, cold.ravel()),
        Attempt("warm", 0.0, t3 - t2, 0.0, None, None, "optimal", True, warm.ravel()),
    ]


def _run_operator(spec: ProblemSpec, method: MethodSpec, settings: str) -> list[Attempt]:
    if spec.plugins:
        raise NotApplicableError("the precomputed operator takes equality-constrained BTD only")
    traj = spec.trajectory()
    ref = np.asarray(traj.control_points)
    t0 = time.perf_counter()
    op = DeformationOperator(
        spec.breakpoints, spec.target_times, spec.degree, **spec.layout_options()
    )
    t1 = time.perf_counter()
    cold = op.deform(traj, spec.targets)
    t2 = time.perf_counter()
    warm = op.deform(traj, spec.targets)
    t3 = time.perf_counter()
    return [
        Attempt(
            "cold",
            t1 - t0,
            t2 - t1,
            0.0,
            None,
            None,
            "optimal",
            True,
            (np.asarray(cold.control_points) - ref).ravel(),
        ),
        Attempt(
            "warm",
            0.0,
            t3 - t2,
            0.0,
            None,
            None,
            "optimal",
            True,
            (np.asarray(warm.control_points) - ref).ravel(),
        ),
    ]


def _attempt(start: str, sol: Solution, setup: float, assembly: float) -> Attempt:
    return Attempt(
        start,
        setup,
        sol.solve_time,
        assembly,
        sol.solver_time,
        sol.iterations,
        sol.solver_status,
        sol.success,
        sol.x,
    )


def _run_handle(spec: ProblemSpec, method: MethodSpec, settings: str) -> list[Attempt]:
    """Any library method through its backend handle: set up once, solve cold then warm."""
    m = parse_method(method.base)
    if FAMILIES[spec.family].conic and not m.takes_cones:
        raise NotApplicableError(f"{m} is a QP solver; this family has cones")
    opts = handle_options(m, settings, method.options, None)
    t0 = time.perf_counter()
    program, assembly = _assemble(spec)
    handle = setup_handle(program, m, opts)
    prepare = getattr(handle, "prepare", None)
    if prepare is not None:  # cvxpy: canonicalise now, so that setup includes it
        prepare()
    setup = time.perf_counter() - t0
    cold = handle.solve(warm=False)
    warm = handle.solve(warm=True)
    return [_attempt("cold", cold, setup, assembly), _attempt("warm", warm, 0.0, 0.0)]


def _run_compiled(spec: ProblemSpec, method: MethodSpec, settings: str) -> list[Attempt]:
    from ..compiled import CompiledDeformation

    traj = spec.trajectory()
    t0 = time.perf_counter()
    comp = CompiledDeformation(
        traj,
        spec.target_times,
        spec.constraints(),
        method.solver,  # the method string after "compiled:"
        settings=settings,
        solver_options=dict(method.options) or None,
        **spec.layout_options(),
    )
    t1 = time.perf_counter()
    out: list[Attempt] = []
    for start, setup, warm in (("cold", t1 - t0, False), ("warm", 0.0, True)):
        ts = time.perf_counter()
        try:
            res = comp.solve(traj, spec.targets, warm_start=warm, diagnose=False)
        except SolverFailedError as exc:  # the compiled path checks its answers itself
            te = time.perf_counter()
            out.append(
                Attempt(
                    start,
                    setup,
                    te - ts,
                    0.0,
                    None,
                    None,
                    exc.status or type(exc).__name__,
                    False,
                    None,
                )
            )
            continue
        te = time.perf_counter()
        x = np.asarray(res.displacements, dtype=np.float64).ravel()
        out.append(
            Attempt(start, setup, te - ts, 0.0, None, res.iterations, str(res.status), True, x)
        )
    return out


#: Runner of each kind of method: ``(spec, method, settings) -> [cold, warm]``.
RUNNERS: dict[str, Callable[[ProblemSpec, MethodSpec, str], list[Attempt]]] = {
    "kkt": _run_kkt,
    "operator": _run_operator,
    "cvxpy": _run_handle,
    "qpsolvers": _run_handle,
    "direct": _run_handle,
    "reduced": _run_handle,
    "compiled": _run_compiled,
}


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence file descriptor 1 (solvers that print banners from C, e.g. HiGHS)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # no real stdout (e.g. captured)
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


def _run(spec: ProblemSpec, method: MethodSpec, settings: str) -> list[Attempt]:
    with warnings.catch_warnings(), _quiet_stdout():
        warnings.simplefilter("ignore")
        return RUNNERS[method.kind](spec, method, settings)


# --------------------------------------------------------------------------- isolation
def run_isolated(
    fn: Callable[..., Any], args: tuple[Any, ...], timeout_s: float | None
) -> tuple[str, Any]:
    """Run ``fn(*args)`` in a forked child process with a time limit.

    The child ignores Ctrl-C and dies with this process (Linux, ``PR_SET_PDEATHSIG``); if
    this process is interrupted while waiting, the child is killed and reaped before the
    ``KeyboardInterrupt`` propagates, so no child outlives the sweep.

    Parameters
    ----------
    fn : callable
        Its return value must pickle.
    args : tuple
    timeout_s : float or None
        Seconds before the child is killed. ``None``, or a platform without ``os.fork``,
        runs ``fn`` in this process without a limit.

    Returns
    -------
    kind : {"ok", "error", "timeout", "crashed"}
    value : Any
        The return value (``"ok"``), the error message (``"error"``), or a description.
    """
    if timeout_s is None or not hasattr(os, "fork"):
        try:
            return "ok", fn(*args)
        except Exception as exc:
            return "error", f"{type(exc).__name__}: {exc}"
    from ..sim.executors import die_with_parent

    read_fd, write_fd = os.pipe()
    sys.stdout.flush()
    sys.stderr.flush()
    parent = os.getpid()
    pid = os.fork()
    if pid == 0:  # child: never return into the caller's stack
        os.close(read_fd)
        try:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            die_with_parent(parent)
            try:
                payload = pickle.dumps(("ok", fn(*args)))
            except BaseException as exc:
                payload = pickle.dumps(("error", f"{type(exc).__name__}: {exc}"))
            with os.fdopen(write_fd, "wb") as fh:
                fh.write(payload)
        finally:
            os._exit(0)
    os.close(write_fd)
    chunks: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    reaped = False
    try:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return "timeout", f"timed out after {timeout_s:g} s"
            ready, _, _ = select.select([read_fd], [], [], left)
            if ready:
                data = os.read(read_fd, 1 << 20)
                if not data:
                    break
                chunks.append(data)
        _, code = os.waitpid(pid, 0)
        reaped = True
    finally:
        os.close(read_fd)
        if not reaped:  # timed out, or interrupted while waiting: no orphan
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)
    if not chunks:
        sig = os.WTERMSIG(code) if os.WIFSIGNALED(code) else None
        return "crashed", f"the solver process died ({'signal ' + str(sig) if sig else code})"
    try:
        return pickle.loads(b"".join(chunks))
    except Exception as exc:  # a child killed in the middle of writing its answer
        return "crashed", f"the solver process sent an unreadable answer ({exc})"


# --------------------------------------------------------------------------- evaluation
def _scale(program: ConvexProgram) -> float:
    return max(
        1.0,
        float(np.abs(program.b).max(initial=0.0)),
        float(np.abs(program.h).max(initial=0.0)),
    )


def _evaluate(
    attempt: Attempt,
    method: MethodSpec,
    program: ConvexProgram,
    reference: NDArray[np.float64],
) -> dict[str, Any]:
    """Accuracy fields of one attempt (everything but the times)."""
    klass = method.solver_class
    tol = TOLERANCES[klass]
    feas_tol = FEASIBILITY_TOL[klass]
    rec: dict[str, Any] = {
        "status": attempt.status,
        "converged": attempt.converged,
        "iterations": attempt.iterations,
        "deviation_m": np.nan,
        "deviation_rel": np.nan,
        "max_violation_rel": np.nan,
        "tolerance_rel": tol,
        "feasibility_tol_rel": feas_tol,
        "within_tolerance": False,
        "feasible": False,
    }
    x = attempt.x
    if x is None or x.shape != reference.shape:
        # the compiled path rejects a point that violates the constraints itself
        rec["outcome"] = "rejected" if attempt.status == "constraint violation" else "failed"
        return rec
    finite = bool(np.isfinite(x).all())
    dev = float(np.abs(x - reference).max()) if finite else np.inf
    viol = relative_violations(program, x)[0] if finite else np.inf
    rec.update(
        deviation_m=dev,
        deviation_rel=dev / max(1.0, float(np.abs(reference).max())),
        max_violation_rel=viol,
    )
    rec["within_tolerance"] = bool(rec["deviation_rel"] <= tol)
    rec["feasible"] = bool(viol <= feas_tol)
    if not attempt.converged:
        rec["outcome"] = "failed"
    elif not rec["feasible"]:
        rec["outcome"] = "rejected"
    elif not rec["within_tolerance"]:
        rec["outcome"] = "inaccurate"
    else:
        rec["outcome"] = "ok"
    return rec


def _check(
    spec: ProblemSpec, method: MethodSpec, settings: str, reference: NDArray[np.float64]
) -> list[dict[str, Any]]:
    """Solve cold and warm once and evaluate (runs in the child process)."""
    try:
        attempts = _run(spec, method, settings)
    except (NotApplicableError, UnsupportedConstraintError) as exc:
        return [{"outcome": "not applicable", "status": f"not applicable: {exc}"}]
    except Exception as exc:  # a crashing solver is a recorded failure, not a crashed sweep
        return [{"outcome": "error", "status": f"error: {type(exc).__name__}: {exc}"}]
    program, _ = _assemble(spec)
    out = []
    for a in attempts:
        rec = _evaluate(a, method, program, reference)
        rec.update(
            start=a.start, screen_setup_time_s=a.setup_time_s, screen_solve_time_s=a.solve_time_s
        )
        out.append(rec)
    return out


@dataclass(frozen=True)
class _CheckItem:
    spec: ProblemSpec
    method: MethodSpec
    settings: str
    reference: NDArray[np.float64]
    timeout_s: float | None


def _check_task(item: _CheckItem) -> list[dict[str, Any]]:
    """Executor task of the accuracy pass (module level, so that it pickles)."""
    _preload()
    kind, value = run_isolated(
        _check, (item.spec, item.method, item.settings, item.reference), item.timeout_s
    )
    if kind == "ok":
        return value
    outcome = "timeout" if kind == "timeout" else "error"
    return [{"outcome": outcome, "status": f"{kind}: {value}"}]


@dataclass(frozen=True)
class _ProblemItem:
    family: str
    k: int
    seed: int
    timeout_s: float | None = None


def _problem_task_isolated(item: _ProblemItem) -> dict[str, Any]:
    """Executor task of pass 1, in a forked child with a time limit (a problem too large
    for the memory kills the child, not the worker)."""
    _preload()
    kind, value = run_isolated(_problem_task, (item,), item.timeout_s)
    if kind == "ok":
        return value
    return {"item": item, "error": f"problem generation {kind}: {value}"}


def _problem_task(item: _ProblemItem) -> dict[str, Any]:
    """Executor task of pass 1: the problem, its ground truth and its description."""
    try:
        spec = make_problem(item.family, item.k, item.seed)
    except BTDError as exc:
        return {"item": item, "error": f"{type(exc).__name__}: {exc}"}
    program, _ = _assemble(spec)
    ref_method = "kkt" if FAMILIES[item.family].equality_only else REFERENCE_CONIC
    try:
        res = solve_program(
            program, ref_method, settings="high", constraints=spec.constraints(), diagnose=False
        )
    except BTDError as exc:
        return {"item": item, "spec": spec, "error": f"ground truth failed: {exc}"}
    x = np.asarray(res.displacements, dtype=np.float64).ravel()
    active = 0
    if program.G.shape[0]:
        slack = program.h - program.G @ x
        active = int(np.sum(slack <= 1e-6 * _scale(program)))
    for cone in program.cones:
        lhs = np.linalg.norm((cone.F @ x + cone.g).reshape(cone.count, cone.dim), axis=1)
        active += int(np.sum((cone.c @ x + cone.e) - lhs <= 1e-6 * _scale(program)))
    return {
        "item": item,
        "spec": spec,
        "reference": x,
        "reference_method": ref_method + ("" if ref_method == "kkt" else " (settings=high)"),
        "n_vars": program.n_vars,
        "n_eq": int(program.A.shape[0]),
        "n_ineq": int(program.G.shape[0]),
        "n_cones": int(sum(c.count for c in program.cones)),
        "active_constraints": active,
        "error": None,
    }


def _time_combo(
    spec: ProblemSpec, method: MethodSpec, settings: str, repeats: int, slow_s: float
) -> tuple[list[list[Attempt]], str]:
    """Timing pass of one combination, in this process; returns the attempts per repeat.

    Solves slower than ``slow_s`` stop after two runs that agree within a factor 2 (the
    first run of a large size can pay one-off costs, e.g. page faults of a first big
    allocation, which the median of the remaining runs must be able to outvote).
    """
    out: list[list[Attempt]] = []
    note = ""
    colds: list[float] = []
    for r in range(repeats):
        gc.collect()
        gc.disable()
        try:
            attempts = _run(spec, method, settings)
        except Exception as exc:
            return out, f"timing run {r} raised {type(exc).__name__}: {exc}"
        finally:
            gc.enable()
        for a in attempts:
            a.x = None
        out.append(attempts)
        colds.append(sum(a.setup_time_s + a.solve_time_s for a in attempts if a.start == "cold"))
        if r + 1 >= repeats or len(colds) < 2 or min(colds[-2:]) <= slow_s:
            continue
        if max(colds[-2:]) <= 2.0 * min(colds[-2:]):
            note = f"repeats reduced to {r + 1}: a cold solve takes over {slow_s:g} s"
            break
    return out, note


@dataclass(frozen=True)
class _TimingItem:
    spec: ProblemSpec
    warm_spec: ProblemSpec | None  # a small problem of the family, solved once untimed
    method: MethodSpec
    settings: str
    repeats: int
    slow_s: float


def _timing_task(item: _TimingItem) -> tuple[list[list[Attempt]], str]:
    """Timing pass of one combination (in the timing child: times are measured in there)."""
    if item.warm_spec is not None:  # imports, caches, first-call costs
        with contextlib.suppress(Exception):
            _run(item.warm_spec, item.method, item.settings)
    return _time_combo(item.spec, item.method, item.settings, item.repeats, item.slow_s)


#: Modules the solvers live in: imported (nothing run) in a process before it forks its
#: children, so that no child pays for an import (cvxpy alone: about 2 s on a loaded core).
_SOLVER_MODULES = (
    "cvxpy",
    "qpsolvers",
    "clarabel",
    "osqp",
    "scs",
    "ecos",
    "piqp",
    "proxsuite",
    "daqp",
    "quadprog",
    "highspy",
)
_preloaded = False


def _preload() -> None:
    """Import the solver modules in this process, once (missing ones are skipped)."""
    global _preloaded
    if _preloaded:
        return
    _preloaded = True
    for name in _SOLVER_MODULES:
        with contextlib.suppress(Exception):
            importlib.import_module(name)


def _read_exactly(fd: int, n: int, deadline: float | None) -> bytes | None:
    """``n`` bytes from ``fd`` before ``deadline`` (monotonic); ``None`` at end of file.

    Raises ``TimeoutError`` at the deadline.
    """
    chunks: list[bytes] = []
    got = 0
    while got < n:
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError
            ready, _, _ = select.select([fd], [], [], left)
            if not ready:
                continue
        data = os.read(fd, min(n - got, 1 << 20))
        if not data:
            return None
        chunks.append(data)
        got += len(data)
    return b"".join(chunks)


def _send(fh: Any, obj: Any) -> None:
    data = pickle.dumps(obj)
    fh.write(len(data).to_bytes(8, "little") + data)
    fh.flush()


class _TimingProcess:
    """A forked child that runs the timing tasks one after another, with a limit each.

    One process for the whole timing pass keeps what a process learns once (imports,
    solvers' first-call caches) from one combination to the next, as a single process
    would, while a solver that hangs or crashes takes down only this child: it is killed
    (at the limit) or found dead, the outcome is recorded, and the next combination starts
    a fresh child. The child ignores Ctrl-C and dies with its parent.
    """

    def __init__(self) -> None:
        self._pid: int | None = None
        self._to_child: Any = None
        self._from_child = -1

    def _start(self) -> None:
        from ..sim.executors import die_with_parent

        _preload()
        down_r, down_w = os.pipe()  # parent -> child
        up_r, up_w = os.pipe()  # child -> parent
        sys.stdout.flush()
        sys.stderr.flush()
        parent = os.getpid()
        pid = os.fork()
        if pid == 0:  # child: serve tasks until the parent closes the pipe
            os.close(down_w)
            os.close(up_r)
            try:
                signal.signal(signal.SIGINT, signal.SIG_IGN)
                die_with_parent(parent)
                warmed: set[tuple[str, str, str]] = set()
                with os.fdopen(up_w, "wb") as out:
                    while True:
                        head = _read_exactly(down_r, 8, None)
                        if head is None:
                            break
                        body = _read_exactly(down_r, int.from_bytes(head, "little"), None)
                        if body is None:
                            break
                        try:
                            item: _TimingItem = pickle.loads(body)
                            combo = (item.spec.family, item.method.name, item.settings)
                            if combo in warmed:  # this process has run it already
                                item = dataclasses.replace(item, warm_spec=None)
                            warmed.add(combo)
                            reply: tuple[str, Any] = ("ok", _timing_task(item))
                        except BaseException as exc:
                            reply = ("error", f"{type(exc).__name__}: {exc}")
                        _send(out, reply)
            finally:
                os._exit(0)
        os.close(down_r)
        os.close(up_w)
        self._pid, self._to_child, self._from_child = pid, os.fdopen(down_w, "wb"), up_r

    def run(self, item: _TimingItem, timeout_s: float) -> tuple[str, Any]:
        """Run one timing task; ``(kind, value)`` as :func:`run_isolated` returns."""
        if self._pid is None:
            self._start()
        deadline = time.monotonic() + timeout_s
        done = False
        try:
            try:
                _send(self._to_child, item)
                head = _read_exactly(self._from_child, 8, deadline)
                body = (
                    None
                    if head is None
                    else _read_exactly(self._from_child, int.from_bytes(head, "little"), deadline)
                )
            except TimeoutError:
                return "timeout", f"timed out after {timeout_s:g} s"
            except BrokenPipeError:
                body = None
            if body is None:  # the child died
                _, code = os.waitpid(self._pid, 0)
                self._pid = None
                sig = os.WTERMSIG(code) if os.WIFSIGNALED(code) else None
                return "crashed", (
                    f"the solver process died ({'signal ' + str(sig) if sig else code})"
                )
            done = True
            return pickle.loads(body)
        finally:
            if not done:
                self.close()

    def close(self) -> None:
        """Stop the child (killed if busy) and reap it; the next :meth:`run` starts anew."""
        if self._to_child is not None:
            with contextlib.suppress(OSError):
                self._to_child.close()
            self._to_child = None
        if self._from_child >= 0:
            with contextlib.suppress(OSError):
                os.close(self._from_child)
            self._from_child = -1
        if self._pid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self._pid, signal.SIGKILL)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(self._pid, 0)
            self._pid = None


class ComparisonInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped :func:`run_comparison`; ``result`` holds what was measured.

    A :class:`KeyboardInterrupt`, so a script that does not catch it still stops.
    """

    def __init__(self, result: ComparisonResult) -> None:
        super().__init__("comparison interrupted")
        self.result = result


# --------------------------------------------------------------------------- the sweep
def machine_info() -> dict[str, Any]:
    """CPU, cores, Python and solver versions of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    versions: dict[str, str] = {}
    for pkg in ("numpy", "scipy", *_SOLVER_MODULES):
        try:
            from importlib.metadata import version

            versions[pkg] = version(pkg)
        except Exception:
            continue
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": versions,
    }


def _as_executor(executor: Any, workers: int | None, scheduler: Any) -> tuple[Any, bool]:
    from ..sim.executors import Executor, make_executor

    if isinstance(executor, Executor):
        return executor, False
    return make_executor(executor, workers=workers, scheduler=scheduler), True


#: Least time limit of a problem's generation and ground truth [s]: it is not what is
#: measured, so a short ``timeout_s`` (meant for the methods) must not cut it.
_PASS1_FLOOR_S = 60.0
#: Least time limit of one combination's timing repeats [s]: a fresh timing child first
#: pays for its fork (copy-on-write faults, a first garbage collection over the inherited
#: heap), which a short ``timeout_s`` must not mistake for a hang.
_TIMING_FLOOR_S = 10.0

#: Kinds of method that take no solver settings: measured under the first settings only.
_SETTINGS_FREE = ("kkt", "operator")


def _copy_settings_free(
    checks: dict[tuple, list[dict[str, Any]]],
    timings: dict[tuple, tuple[list[list[Attempt]], str]],
    specs: Sequence[MethodSpec],
    sets: Sequence[str],
    k: int,
    *bars: Any,
) -> None:
    """Give the settings-free methods' measurements under ``sets[0]`` to the other settings."""
    names = {m.name for m in specs if m.kind in _SETTINGS_FREE}
    for key in [key for key in checks if key[1] == k and key[3] in names and key[4] == sets[0]]:
        for s in sets[1:]:
            other = (*key[:4], s)
            checks[other] = checks[key]
            attempts, note = timings.get(key, ([], ""))
            why = f"takes no solver settings: measured once, under settings={sets[0]!r}"
            timings[other] = (attempts, f"{note}; {why}" if note else why)
            for bar in bars:
                bar.update(1)


_BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
# (set, get) entry points of the OpenBLAS builds numpy and scipy ship, and of a system one.
_OPENBLAS_SYMBOLS = (
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
    ("openblas_set_num_threads", "openblas_get_num_threads"),
)


@contextlib.contextmanager
def blas_threads(n: int | None) -> Iterator[int]:
    """Limit the OpenBLAS libraries loaded in this process to ``n`` threads, then restore.

    Multi-threaded BLAS on a loaded machine makes small dense solves (the closed form, the
    operator's precomputation) slow and erratic, while the QP solvers are single-threaded;
    the timing pass therefore runs with one BLAS thread by default. Finds the libraries in
    ``/proc/self/maps`` (Linux); elsewhere, or with ``n=None``, does nothing.

    Yields
    ------
    int
        Number of BLAS libraries limited.
    """
    import ctypes

    changed: list[tuple[Any, int]] = []
    if n is not None:
        try:
            with open("/proc/self/maps", encoding="utf-8") as fh:
                paths = {ln.split()[-1] for ln in fh if "openblas" in ln.lower() and "/" in ln}
        except OSError:
            paths = set()
        for path in sorted(paths):
            try:
                lib = ctypes.CDLL(path)
            except OSError:
                continue
            for set_name, get_name in _OPENBLAS_SYMBOLS:
                if hasattr(lib, set_name) and hasattr(lib, get_name):
                    setter = getattr(lib, set_name)
                    changed.append((setter, int(getattr(lib, get_name)())))
                    setter(int(n))
                    break
    try:
        yield len(changed)
    finally:
        for setter, old in changed:
            setter(old)


def _single_threaded_workers(executor: Any) -> dict[str, str | None]:
    """One BLAS thread in local worker processes (set before they spawn; restored after).

    Two workers with multi-threaded BLAS each would oversubscribe the cores and slow the
    accuracy pass down; the timing pass, in this process, is not affected.
    """
    if getattr(executor, "kind", "") != "process":
        return {}
    saved = {v: os.environ.get(v) for v in _BLAS_ENV}
    for v in _BLAS_ENV:
        os.environ.setdefault(v, "1")
    return saved


def _restore_env(saved: dict[str, str | None]) -> None:
    for v, value in saved.items():
        if value is None:
            os.environ.pop(v, None)
        else:
            os.environ[v] = value


def _skip_reason(
    outcome: str,
    history: dict[int, float],
    k: int,
    larger: Sequence[int],
    timeout_s: float | None,
    limit_s: float,
) -> str:
    """Why a method is skipped at the larger sizes of a family ("" if it is not).

    ``history`` maps the sizes measured so far to the cold time (setup + solve) [s]. The
    time at the next size is extrapolated with the growth exponent of the last two sizes,
    at least 1 (the cost grows at least linearly in k; banded at best, docs/design.md, fact 6).
    """
    if not larger:
        return ""
    if outcome == "timeout":
        return f"timed out at k={k} (limit {timeout_s:g} s)"
    if k not in history:
        return ""
    took = history[k]
    exponent = 1.0
    smaller = [j for j in history if j < k and history[j] > 0]
    if smaller and took > 0:
        j = max(smaller)
        exponent = max(1.0, float(np.log(took / history[j]) / np.log(k / j)))
    expected = took * (larger[0] / k) ** exponent
    if expected > limit_s:
        return (
            f"cold solve took {took:.2g} s at k={k}; about {expected:.2g} s expected at "
            f"k={larger[0]} (growth k^{exponent:.1f}; limit {limit_s:g} s)"
        )
    return ""


def _sizes(sizes: Iterable[int] | None) -> list[int]:
    if sizes is None:
        return list(DEFAULT_SIZES)
    given = list(sizes)
    if any(isinstance(k, bool) or not isinstance(k, (int, np.integer)) for k in given):
        raise InvalidInputError(f"sizes must be integers, got {given!r}")
    out = sorted({int(k) for k in given})
    if not out or out[0] < 4 or out[-1] > MAX_SIZE:
        raise InvalidInputError(
            f"sizes must be integers between 4 and {MAX_SIZE} (about 32 kB of memory per "
            f"segment and problem), got {given!r}"
        )
    return out


def run_comparison(
    families: Sequence[str] | str | None = None,
    sizes: Iterable[int] | None = None,
    methods: Sequence[str] | str | None = None,
    settings: Sequence[str] | str = SETTINGS,
    *,
    repeats: int = 3,
    seeds: Sequence[int] = (0,),
    executor: Any = None,
    workers: int | None = None,
    scheduler: Any = None,
    timeout_s: float | None = 30.0,
    skip_above_s: float = 1.0,
    blas_threads_timing: int | None = 1,
    progress: bool = True,
    checkpoint: Callable[[ComparisonResult], None] | None = None,
    checkpoint_every_s: float = 10.0,
) -> ComparisonResult:
    """Compare methods on a grid of BTD problems (the library call behind ``btd-qp compare``).

    Parameters
    ----------
    families : sequence of str, optional
        Problem families (:data:`~btd_qp.compare.families.FAMILIES`); default all. A family
        whose plugins are missing is skipped with a note.
    sizes : iterable of int, optional
        Numbers of segments ``k``; default :data:`DEFAULT_SIZES`.
    methods : sequence of str, optional
        Names or glob patterns (``"cvxpy:*"``); default every available method. Options in
        parentheses make a variant: ``"cvxpy:OSQP(max_iter=1)"``.
    settings : sequence of {"default", "high"}
        Named solver settings (:func:`btd_qp.backends.settings_for`).
    repeats : int
        Timing repeats per combination (medians are reported); ``0`` skips the timing pass.
    seeds : sequence of int
        One problem per seed for every family and size.
    executor : {"process", "dask", "serial"} or Executor, optional
        Where the problem and accuracy passes run (default: local process pool, or Dask when
        ``scheduler`` is given; see :mod:`btd_qp.sim.executors`). The timing pass always
        runs serially in this process.
    workers : int, optional
        Processes of the local pool.
    scheduler : str, optional
        Dask scheduler address.
    timeout_s : float or None
        Time limit of one method on one problem (cold + warm solve) [s], in every pass,
        each run in a forked child killed at its limit: each problem's generation and
        ground truth (limit ``max(4 timeout_s, 60 s)``), each accuracy check (``timeout_s``)
        and each combination's timing repeats (``max((repeats + 1) timeout_s, 10 s)``, in
        one timing child kept between combinations; the times are measured inside it). A
        time-out or a crash (a segfault in a solver) is a recorded outcome.
        ``None``: no limit, and everything runs in the worker or this process.
    skip_above_s : float
        Budget of one cold solve (setup + solve) [s]: a method whose time, extrapolated
        from the sizes measured so far, would exceed it at the next size is skipped at the
        larger sizes of that family, with the reason recorded. Timing repeats of solves
        slower than this are reduced to one.
    blas_threads_timing : int or None
        BLAS threads in this process during the run (see :func:`blas_threads`); ``None``
        leaves BLAS alone. Local worker processes always get one BLAS thread.
    progress : bool
        Show tqdm progress bars on stderr.
    checkpoint : callable, optional
        Called with the result so far after every size and at most every
        ``checkpoint_every_s`` seconds during the timing pass (e.g. to write it out, so that
        a killed sweep leaves its measurements).
    checkpoint_every_s : float
        See ``checkpoint``.

    Returns
    -------
    ComparisonResult

    Raises
    ------
    ComparisonInterrupted
        On Ctrl-C, after killing the children and the workers; ``.result`` holds what was
        measured so far.
    InvalidInputError
        Unknown family, bad sizes or repeats.
    UnknownMethodError
        Unknown method or settings name (the message lists the valid ones).
    ConfigurationError
        Bad executor options.
    """
    from tqdm import tqdm

    from ..sim.executors import TaskFailure

    started = time.perf_counter()
    fams = resolve_families(families)
    ks = _sizes(sizes)
    specs = resolve_methods(methods)
    sets = [s.strip() for s in settings.split(",")] if isinstance(settings, str) else list(settings)
    for s in sets:
        if s not in SETTINGS:
            raise UnknownMethodError(
                f"unknown settings {s!r}; valid settings: {', '.join(SETTINGS)}"
            )
    if not isinstance(repeats, int) or repeats < 0:
        raise InvalidInputError(f"repeats must be an integer >= 0, got {repeats!r}")
    if timeout_s is not None and not (math.isfinite(timeout_s) and timeout_s > 0):
        raise InvalidInputError(f"timeout_s must be finite and > 0, or None, got {timeout_s!r}")
    if not (isinstance(skip_above_s, (int, float)) and math.isfinite(skip_above_s)) or (
        skip_above_s <= 0
    ):
        raise InvalidInputError(f"skip_above_s must be finite and > 0, got {skip_above_s!r}")
    if blas_threads_timing is not None and (
        isinstance(blas_threads_timing, bool)
        or not isinstance(blas_threads_timing, int)
        or blas_threads_timing < 1
    ):
        raise InvalidInputError(
            f"blas_threads_timing must be a positive integer or None, got {blas_threads_timing!r}"
        )
    seeds = list(seeds)
    if not seeds or any(
        isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0 for s in seeds
    ):
        raise InvalidInputError(f"seeds must be non-negative integers (at least one), got {seeds}")
    notes: list[str] = []
    usable = []
    for f in fams:
        ok, reason = family_available(f)
        if ok:
            usable.append(f)
        else:
            notes.append(reason)
    compiled_ok, reason = _compiled_available()
    if not compiled_ok:
        notes.append(f"compiled (DPP) re-solve path not compared: {reason}")

    ex, owned = _as_executor(executor, workers, scheduler)
    config = {
        "families": fams,
        "sizes": ks,
        "methods": [m.name for m in specs],
        "settings": sets,
        "repeats": repeats,
        "seeds": list(seeds),
        "timeout_s": timeout_s,
        "skip_above_s": skip_above_s,
        "blas_threads_timing": blas_threads_timing,
        "executor": ex.describe(),
        "warm_meaning": WARM_MEANING,
        "reference": {
            f: ("kkt" if FAMILIES[f].equality_only else f"{REFERENCE_CONIC} (settings=high)")
            for f in fams
        },
    }
    checks: dict[tuple, list[dict[str, Any]]] = {}
    timings: dict[tuple, tuple[list[list[Attempt]], str]] = {}
    problems: list[dict[str, Any]] = []

    machine = machine_info()

    def result_so_far() -> ComparisonResult:
        return ComparisonResult(
            rows=_assemble_rows(problems, specs, sets, checks, timings),
            problems=[_problem_row(p) for p in problems],
            notes=list(notes),
            config=dict(config),
            machine=machine,
            elapsed_s=time.perf_counter() - started,
        )

    last_checkpoint = time.monotonic()

    def save(force: bool = False) -> None:
        nonlocal last_checkpoint
        if checkpoint is not None and (
            force or time.monotonic() - last_checkpoint >= checkpoint_every_s
        ):
            checkpoint(result_so_far())
            last_checkpoint = time.monotonic()

    saved_env = _single_threaded_workers(ex)
    limit = contextlib.ExitStack()
    limit.enter_context(blas_threads(blas_threads_timing))
    timer = _TimingProcess()
    limit.callback(timer.close)
    bars: list[Any] = []
    try:
        # ---- pass 1 (parallel): problems and ground truths, each in a child with a limit
        pass1_limit = None if timeout_s is None else max(4.0 * timeout_s, _PASS1_FLOOR_S)
        items = [_ProblemItem(f, k, s, pass1_limit) for f in usable for k in ks for s in seeds]
        bar = tqdm(total=len(items), desc="problems", file=sys.stderr, disable=not progress)
        bars.append(bar)
        made: dict[int, dict[str, Any]] = {}
        with contextlib.closing(ex.imap_unordered(_problem_task_isolated, items)) as results:
            for pos, p in results:
                if isinstance(p, TaskFailure):
                    p = {"item": items[pos], "error": f"problem generation failed: {p.reason}"}
                made[pos] = p
                bar.update(1)
        for pos in sorted(made):
            p = made[pos]
            it = p["item"]
            if p["error"]:
                notes.append(f"{it.family}/k={it.k}/seed={it.seed}: {p['error']}")
            else:
                problems.append(p)
        bar.close()

        # ---- per size, in increasing order: pass 2 (parallel), then pass 3 (serial)
        skip: dict[tuple, str] = {}
        history: dict[tuple, dict[int, float]] = defaultdict(dict)
        warmed: set[tuple] = set()
        smallest: dict[str, ProblemSpec] = {}
        for p in sorted(problems, key=lambda q: q["item"].k):
            smallest.setdefault(p["item"].family, p["spec"])
        n_combos = len(problems) * len(specs) * len(sets)
        bar2 = tqdm(
            total=n_combos,
            desc="accuracy (parallel)",
            file=sys.stderr,
            disable=not progress,
            position=0,
        )
        bar3 = tqdm(
            total=n_combos,
            desc="timing (serial)",
            file=sys.stderr,
            disable=not progress or not repeats,
            position=1,
        )
        bars += [bar2, bar3]
        timing_limit = (
            None if timeout_s is None else max((repeats + 1) * timeout_s, _TIMING_FLOOR_S)
        )
        for i, k in enumerate(ks):
            wave: list[tuple[tuple, _CheckItem]] = []
            for p in (q for q in problems if q["item"].k == k):
                spec = p["spec"]
                for m in specs:
                    for s in sets:
                        key = (spec.family, k, spec.seed, m.name, s)
                        if m.kind in _SETTINGS_FREE and s != sets[0]:
                            continue  # measured once, copied below
                        why = skip.get((spec.family, m.name, s))
                        if why:
                            checks[key] = [{"outcome": "skipped", "status": f"skipped: {why}"}]
                            bar2.update(1)
                            bar3.update(1)
                            continue
                        wave.append((key, _CheckItem(spec, m, s, p["reference"], timeout_s)))
            results_of: dict[int, list[dict[str, Any]]] = {}
            with contextlib.closing(
                ex.imap_unordered(_check_task, [w[1] for w in wave])
            ) as results:
                for pos, res in results:
                    if isinstance(res, TaskFailure):
                        res = [{"outcome": "error", "status": f"error: {res.reason}"}]
                    results_of[pos] = res
                    checks[wave[pos][0]] = res
                    bar2.update(1)
            save(force=True)
            for pos, (key, item) in enumerate(wave):
                res = results_of[pos]
                outcome = res[0]["outcome"]
                finished = outcome in ("ok", "inaccurate", "rejected", "failed")
                took = None
                quoted = timeout_s  # the limit named in a skip reason
                if finished and repeats:
                    fam, s = key[0], key[4]
                    combo = (fam, item.method.name, s)
                    # in this process: one warm-up per combination; in the timing child:
                    # the child skips it when it has run the combination already
                    first = timing_limit is not None or combo not in warmed
                    warmed.add(combo)
                    titem = _TimingItem(
                        item.spec,
                        smallest.get(fam) if first else None,
                        item.method,
                        s,
                        repeats,
                        skip_above_s,
                    )
                    if timing_limit is None:
                        kind, value = "ok", _timing_task(titem)
                    else:
                        kind, value = timer.run(titem, timing_limit)
                    if kind == "ok":
                        timings[key] = value
                    else:
                        timings[key] = ([], f"timing pass {kind}: {value}")
                        if kind == "timeout":
                            outcome, quoted = "timeout", timing_limit
                    colds = [
                        a.setup_time_s + a.solve_time_s
                        for rep in timings[key][0]
                        for a in rep
                        if a.start == "cold"
                    ]
                    took = float(np.median(colds)) if colds else None
                elif finished:
                    cold = next(r for r in res if r.get("start") == "cold")
                    took = cold["screen_setup_time_s"] + cold["screen_solve_time_s"]
                bar3.update(1)
                combo = (key[0], key[3], key[4])
                if took is not None:  # worst seed
                    history[combo][k] = max(history[combo].get(k, 0.0), took)
                reason = _skip_reason(outcome, history[combo], k, ks[i + 1 :], quoted, skip_above_s)
                if reason:
                    skip[combo] = reason
                save()
            _copy_settings_free(checks, timings, specs, sets, k, bar2, bar3)
            save(force=True)
    except KeyboardInterrupt:
        for b in bars:
            b.close()
        notes.append("INTERRUPTED (Ctrl-C): the grid is incomplete; rows missing were not run")
        raise ComparisonInterrupted(result_so_far()) from None
    finally:
        for b in bars:
            b.close()
        limit.close()
        _restore_env(saved_env)
        if owned:
            ex.close()
    return result_so_far()


def _problem_columns(p: dict[str, Any]) -> dict[str, Any]:
    """Which problem and how large its program is: the first columns of every row."""
    spec: ProblemSpec = p["spec"]
    return {
        "family": spec.family,
        "k": spec.k,
        "seed": spec.seed,
        "degree": spec.degree,
        "n_targets": spec.m,
        **{c: p[c] for c in ("n_vars", "n_eq", "n_ineq", "n_cones")},
    }


def _problem_row(p: dict[str, Any]) -> dict[str, Any]:
    """One problem of ``results.json``: its columns, what binds, the reference, the bounds."""
    return {
        **_problem_columns(p),
        "active_constraints": p["active_constraints"],
        "reference_method": p["reference_method"],
        "bounds": p["spec"].info,
    }


def _assemble_rows(
    problems: list[dict[str, Any]],
    specs: list[MethodSpec],
    sets: list[str],
    checks: dict[tuple, list[dict[str, Any]]],
    timings: dict[tuple, tuple[list[list[Attempt]], str]],
) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for p in problems:
        spec: ProblemSpec = p["spec"]
        base = {**_problem_columns(p), "reference_method": p["reference_method"]}
        for m in specs:
            for s in sets:
                key = (spec.family, spec.k, spec.seed, m.name, s)
                if key not in checks:
                    continue
                head = {
                    **base,
                    "method": m.name,
                    "method_kind": m.kind,
                    "solver_class": m.solver_class,
                    "settings": s,
                }
                attempts, note = timings.get(key, ([], ""))
                records = checks[key]
                if "start" not in records[0]:  # one record for both starts (n/a, error, ...)
                    records = [{**records[0], "start": st} for st in ("cold", "warm")]
                for check in records:
                    start = check["start"]
                    acc = {c: check.get(c) for c in ACCURACY_COLUMNS}
                    acc["success"] = check["outcome"] in ("ok", "inaccurate")
                    if not attempts:
                        rows.append({**head, "start": start, "repeat": None, **acc, "note": note})
                        continue
                    for r, rep in enumerate(attempts):
                        a = next(x for x in rep if x.start == start)
                        rows.append(
                            {
                                **head,
                                "start": start,
                                "repeat": r,
                                "setup_time_s": a.setup_time_s,
                                "solve_time_s": a.solve_time_s,
                                "total_time_s": a.setup_time_s + a.solve_time_s,
                                "assembly_time_s": a.assembly_time_s,
                                "solver_time_s": a.solver_time_s,
                                **acc,
                                "note": note,
                            }
                        )
    return rows
