"""Solver backends behind one registry of method strings.

* ``"kkt"`` — the closed form (always available);
* ``"cvxpy:<SOLVER>"`` — every installed cvxpy solver that takes QPs or SOCPs;
* ``"qpsolvers:<solver>"`` — every installed qpsolvers backend (QPs only).
"""

from __future__ import annotations

from typing import Any

from ..exceptions import UnknownMethodError
from .base import FIRST_ORDER, BackendSolution, solver_class
from .cvxpy_ import cvxpy_conic_solvers, cvxpy_solvers, high_accuracy_cvxpy
from .qpsolvers_ import high_accuracy_qpsolvers, qpsolvers_solvers

__all__ = [
    "FIRST_ORDER",
    "BackendSolution",
    "available_methods",
    "conic_methods",
    "parse_method",
    "settings_for",
    "solver_class",
]


def available_methods() -> list[str]:
    """Every method string that works on this installation, closed form first."""
    return (
        ["kkt"]
        + [f"cvxpy:{s}" for s in cvxpy_solvers()]
        + [f"qpsolvers:{s}" for s in qpsolvers_solvers()]
    )


def conic_methods() -> list[str]:
    """Methods that accept second-order cones (conic plugins)."""
    return [f"cvxpy:{s}" for s in cvxpy_conic_solvers()]


def parse_method(method: str) -> tuple[str, str]:
    """Split ``"family:solver"``; raise :class:`UnknownMethodError` listing what exists."""
    if not isinstance(method, str):
        raise UnknownMethodError(f"method must be a string, got {type(method).__name__}")
    if method == "kkt":
        return "kkt", ""
    family, _, solver = method.partition(":")
    if family in ("cvxpy", "qpsolvers") and solver:
        return family, solver
    raise UnknownMethodError(
        f"unknown method {method!r}. Use 'kkt', 'cvxpy:<SOLVER>' or 'qpsolvers:<solver>'; "
        f"installed: {', '.join(available_methods())}"
    )


def settings_for(method: str, settings: str) -> dict[str, Any]:
    """Solver options of a named preset: ``"default"`` (the solver's own) or ``"high"``."""
    if settings not in ("default", "high"):
        raise UnknownMethodError(f"settings must be 'default' or 'high', got {settings!r}")
    if settings == "default":
        return {}
    family, solver = parse_method(method)
    if family == "cvxpy":
        return high_accuracy_cvxpy(solver.upper())
    if family == "qpsolvers":
        return high_accuracy_qpsolvers(solver.lower())
    return {}
