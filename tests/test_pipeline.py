"""One pipeline: one method grammar, one registry, time limits, interrupts, clear errors."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from btd_qp import (
    CrossCheckRow,
    PiecewiseBezier,
    available_methods,
    conic_methods,
    cross_check,
    deform,
)
from btd_qp.backends import Status, parse_method
from btd_qp.backends.base import call_with_limit
from btd_qp.compare.sweep import parse_method_spec
from btd_qp.compiled import CompiledDeformation
from btd_qp.constraints import CurvatureBound, VelocityBound
from btd_qp.exceptions import (
    BTDError,
    SolverNotInstalledError,
    SolverTimeoutError,
    SolverUnavailableError,
    UnknownMethodError,
    UnsupportedConstraintError,
)

from .test_constraints_problems import gentle_reference, inner_targets

METHODS = available_methods()


def _problem():
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    return traj, times, targets


@pytest.mark.parametrize("method", METHODS)
def test_every_method_is_accepted_by_every_entry_point(method: str) -> None:
    """deform, cross_check, CompiledDeformation and the comparison take the same strings
    and give the same answer (to the method's tolerance)."""
    traj, times, targets = _problem()
    ref = deform(traj, times, targets)
    res = deform(traj, times, targets, method)
    comp = CompiledDeformation(traj, times, [], method).solve(traj, targets)
    (row,) = cross_check(traj, times, targets, methods=[method]).rows
    assert isinstance(row, CrossCheckRow) and row.error is None and row.agrees
    tol = 1e-4 * max(1.0, float(np.abs(ref.displacements).max()))
    assert np.abs(res.displacements - ref.displacements).max() <= tol
    assert np.abs(comp.displacements - ref.displacements).max() <= tol
    assert parse_method_spec(method).base == method
    assert parse_method_spec(f"compiled:{method}").base == f"compiled:{method}"
    assert res.status in (Status.OPTIMAL, Status.INACCURATE) and isinstance(res.status, Status)


@pytest.mark.parametrize("typo", ["cvxpy:FOO", "qpsolvers:osqpp", "direct:gurobi", "clarabel:x"])
def test_a_typo_is_an_unknown_method_everywhere(typo: str) -> None:
    traj, times, targets = _problem()
    for call in (
        lambda: deform(traj, times, targets, typo),
        lambda: CompiledDeformation(traj, times, [], typo),
        lambda: cross_check(traj, times, targets, methods=[typo]),
        lambda: parse_method_spec(typo),
    ):
        with pytest.raises(UnknownMethodError) as info:
            call()
        message = str(info.value)
        assert "kkt" in message and "pip install" not in message


def test_a_close_typo_gets_a_suggestion() -> None:
    if "cvxpy:CLARABEL" not in METHODS:
        pytest.skip("CLARABEL is not installed")
    with pytest.raises(UnknownMethodError, match="Did you mean 'cvxpy:CLARABEL'"):
        parse_method("cvxpy:CLARABLE")


def test_a_bare_cvxpy_name_means_the_cvxpy_method() -> None:
    assert parse_method("CLARABEL").name == "cvxpy:CLARABEL"
    assert parse_method("clarabel").name == "cvxpy:CLARABEL"


def test_a_solver_without_a_licence_is_not_listed_and_refused(monkeypatch) -> None:
    """MOSEK installed without a licence: not in available_methods(), a btd-qp error."""
    import btd_qp.backends.cvxpy_ as cv

    qp, soc, _ = cv._defines()
    fake = (qp - {"CLARABEL"}, soc - {"CLARABEL"}, frozenset({"CLARABEL"}))
    monkeypatch.setattr(cv, "_defines", lambda: fake)
    assert "cvxpy:CLARABEL" not in available_methods()
    with pytest.raises(SolverUnavailableError, match="licence"):
        parse_method("cvxpy:CLARABEL")
    assert issubclass(SolverUnavailableError, BTDError)


def test_the_licence_probe_runs_a_solve_once() -> None:
    import btd_qp.backends.cvxpy_ as cv

    assert cv._licence_works("CLARABEL") is True
    assert cv._licence_works("NOT_A_SOLVER") is False  # cvxpy refuses it: not usable


@pytest.mark.parametrize("method", ["kkt", "qpsolvers:clarabel", "direct:osqp"])
def test_refusals_suggest_installed_methods_that_take_the_plugins(method: str) -> None:
    if method not in METHODS:
        pytest.skip(f"{method} is not installed")
    traj, times, targets = _problem()
    with pytest.raises(UnsupportedConstraintError) as info:
        deform(traj, times, targets, method, [VelocityBound(3.0)])
    message = str(info.value)
    suggested = [m for m in METHODS if f"'{m}'" in message]
    assert suggested and set(suggested) <= set(conic_methods())


def test_the_closed_form_suggests_qp_solvers_for_linear_inequalities() -> None:
    traj, times, targets = _problem()
    with pytest.raises(UnsupportedConstraintError) as info:
        deform(traj, times, targets, "kkt", [VelocityBound(3.0, norm="inf")])
    advice = str(info.value).split("Use a QP solver:")[1]
    suggested = [m for m in METHODS if f"'{m}'" in advice]
    assert suggested and "kkt" not in suggested


def test_missing_solver_keeps_its_install_hint_in_the_comparison() -> None:
    for method in ("qpsolvers:gurobi", "cvxpy:MOSEK"):
        if method in METHODS:
            continue
        with pytest.raises(SolverNotInstalledError, match="pip install"):
            parse_method_spec(method)


def test_messages_print_plain_numbers() -> None:
    traj, times, targets = _problem()
    bad = [
        lambda: deform(traj, times, targets, time_limit=-1.0),
        lambda: PiecewiseBezier(traj.control_points, traj.breakpoints[::-1]),
        lambda: CurvatureBound(np.float64(-100.0)),
    ]
    for call in bad:
        with pytest.raises(BTDError) as info:
            call()
        assert "np.float64" not in str(info.value)


def test_complex_inputs_are_refused() -> None:
    traj, times, targets = _problem()
    from btd_qp.exceptions import InvalidInputError

    with pytest.raises(InvalidInputError, match="complex"):
        deform(traj, times, targets + 1e-3j)
    with pytest.raises(InvalidInputError, match="complex"):
        deform(traj, times + 0j, targets)
    comp = CompiledDeformation(traj, times, [], "direct:clarabel")
    with pytest.raises(InvalidInputError, match="complex"):
        comp.solve(traj, targets + 1e-3j)


# ---------------------------------------------------------------------- time limits
def test_a_solver_without_a_time_limit_is_abandoned_at_the_limit() -> None:
    t0 = time.perf_counter()
    with pytest.raises(SolverTimeoutError) as info:
        call_with_limit(lambda: time.sleep(5.0), 0.2, "slow")
    assert time.perf_counter() - t0 < 4.0
    assert info.value.status == Status.TIME_LIMIT


def test_deform_stops_a_solver_that_runs_past_its_time_limit(monkeypatch) -> None:
    """A backend without a limit of its own (quadprog) that hangs: SolverTimeoutError."""
    if "qpsolvers:quadprog" not in METHODS:
        pytest.skip("quadprog is not installed")
    import qpsolvers

    monkeypatch.setattr(qpsolvers, "solve_problem", lambda *a, **k: time.sleep(5.0))
    traj, times, targets = _problem()
    t0 = time.perf_counter()
    with pytest.raises(SolverTimeoutError):
        deform(traj, times, targets, "qpsolvers:quadprog", time_limit=0.3)
    assert time.perf_counter() - t0 < 4.0


@pytest.mark.parametrize(
    "method", ["cvxpy:CLARABEL", "qpsolvers:clarabel", "direct:clarabel", "direct:osqp"]
)
def test_a_native_time_limit_is_passed_to_the_solver(method: str) -> None:
    if method not in METHODS:
        pytest.skip(f"{method} is not installed")
    traj, times, targets = _problem()
    plugins = [CurvatureBound(1.0, linear=True)]
    with pytest.raises(SolverTimeoutError):
        deform(traj, times, targets, method, plugins, time_limit=1e-9)
    comp = CompiledDeformation(traj, times, plugins, method, time_limit=1e-9)
    with pytest.raises(SolverTimeoutError):
        comp.solve(traj, targets)


def test_ctrl_c_reaches_the_caller_while_a_solver_ignores_it() -> None:
    """SIGINT during a solve that does not return: KeyboardInterrupt at once."""
    code = textwrap.dedent(
        """
        import sys, threading, time
        import qpsolvers
        from btd_qp import deform
        from btd_qp.examples import fig2_example
        qpsolvers.solve_problem = lambda *a, **k: threading.Event().wait(60)
        ex = fig2_example()
        print("solving", flush=True)
        t0 = time.perf_counter()
        try:
            deform(ex.trajectory, ex.target_times, ex.targets, "qpsolvers:quadprog",
                   time_limit=None)
        except KeyboardInterrupt:
            print(f"interrupted after {time.perf_counter() - t0:.2f} s", flush=True)
            sys.exit(3)
        """
    )
    if "qpsolvers:quadprog" not in METHODS:
        pytest.skip("quadprog is not installed")
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "solving"
    time.sleep(0.5)
    proc.send_signal(2)
    try:
        out, err = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    assert proc.returncode == 3, err
    assert "interrupted" in out


@pytest.mark.parametrize("method", ["cvxpy:HIGHS", "qpsolvers:highs"])
def test_compiled_highs_prints_nothing_on_stdout(method: str) -> None:
    if method not in METHODS:
        pytest.skip(f"{method} is not installed")
    code = (
        "from btd_qp.examples import fig2_example; from btd_qp.compiled import "
        "CompiledDeformation; ex = fig2_example(); "
        f"c = CompiledDeformation(ex.trajectory, ex.target_times, [], {method!r}); "
        "c.solve(ex.trajectory, ex.targets)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout == ""


def test_layout_options_are_accepted_and_misspellings_refused_at_the_boundary() -> None:
    from btd_qp.exceptions import ConfigurationError
    from btd_qp.options import LayoutOptions

    traj, times, targets = _problem()
    by_keywords = deform(traj, times, targets, soft_weight=5.0, fix_end_velocity="start")
    opts = LayoutOptions(soft_weight=5.0, fix_end_velocity="start")
    by_object = deform(traj, times, targets, options=opts)
    np.testing.assert_array_equal(by_object.displacements, by_keywords.displacements)
    comp = CompiledDeformation(traj, times, [], "direct:clarabel", options=opts)
    res = comp.solve(traj, targets)
    assert np.abs(res.displacements - by_keywords.displacements).max() < 1e-6
    for call in (
        lambda: deform(traj, times, targets, soft_wieght=5.0),
        lambda: CompiledDeformation(traj, times, [], "direct:clarabel", soft_wieght=5.0),
        lambda: cross_check(traj, times, targets, soft_wieght=5.0),
    ):
        with pytest.raises(ConfigurationError, match="soft_weight"):
            call()
    with pytest.raises(ConfigurationError, match="not both"):
        deform(traj, times, targets, options=opts, pin_start=True)
