"""Solver backends behind one registry and one grammar of method strings.

* ``"kkt"`` — the closed form (always available);
* ``"cvxpy:<SOLVER>"`` — every installed cvxpy solver that takes QPs or SOCPs;
* ``"qpsolvers:<solver>"`` — every installed qpsolvers backend (QPs only);
* ``"direct:clarabel"``, ``"direct:osqp"`` — the solver driven directly;
* ``"reduced:daqp"`` — equalities eliminated once, a small dense QP solved by DAQP (cones by
  SQP), warm-started: the fastest re-solve of small programs (the planner's limits).

The same strings are accepted by :func:`btd_qp.deform`, :func:`btd_qp.cross_check`,
:class:`~btd_qp.compiled.CompiledDeformation` and the comparison; :func:`available_methods`
lists those that work here. A bare cvxpy solver name (``"CLARABEL"``) is read as
``"cvxpy:CLARABEL"`` everywhere.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from typing import Any

from ..exceptions import (
    SolverNotInstalledError,
    SolverUnavailableError,
    UnknownMethodError,
    UnsupportedConstraintError,
)
from .base import FIRST_ORDER, Backend, Handle, Solution, Status, solver_class
from .cvxpy_ import CvxpyBackend
from .direct import DirectBackend
from .kkt_ import KKTBackend
from .qpsolvers_ import QpsolversBackend
from .reduced import ReducedBackend

__all__ = [
    "BACKENDS",
    "FIRST_ORDER",
    "Backend",
    "Handle",
    "Method",
    "Solution",
    "Status",
    "available_methods",
    "check_supports",
    "conic_methods",
    "parse_method",
    "settings_for",
    "solver_class",
]

#: The registry: family prefix → backend.
BACKENDS: dict[str, Backend] = {
    b.family: b
    for b in (KKTBackend(), CvxpyBackend(), QpsolversBackend(), DirectBackend(), ReducedBackend())
}

#: Preferred suggestions, best first (only installed ones are ever suggested).
_CONIC_FIRST = ("cvxpy:CLARABEL", "direct:clarabel", "cvxpy:ECOS", "cvxpy:SCS")
_QP_FIRST = ("cvxpy:CLARABEL", "qpsolvers:clarabel", "direct:clarabel", "qpsolvers:osqp")


@dataclass(frozen=True)
class Method:
    """A parsed method string.

    Attributes
    ----------
    family : str
        ``"kkt"``, ``"cvxpy"``, ``"qpsolvers"``, ``"direct"`` or ``"reduced"``.
    solver : str
        The solver's name in its family's spelling (empty for ``"kkt"``).
    """

    family: str
    solver: str

    @property
    def name(self) -> str:
        """The canonical method string."""
        return self.family if not self.solver else f"{self.family}:{self.solver}"

    def __str__(self) -> str:
        return self.name

    @property
    def backend(self) -> Backend:
        return BACKENDS[self.family]

    @property
    def solver_class(self) -> str:
        """Tolerance class (:func:`solver_class`); direct engines share the solver's."""
        if self.family in ("direct", "reduced"):
            return solver_class(f"qpsolvers:{self.solver}")
        return solver_class(self.name)

    @property
    def takes_cones(self) -> bool:
        return self.family != "kkt" and self.backend.takes_cones(self.solver)

    @property
    def takes_inequalities(self) -> bool:
        return self.family != "kkt"


def available_methods() -> list[str]:
    """Every method string that works on this installation, closed form first."""
    return [Method(family, solver).name for family, b in BACKENDS.items() for solver in b.solvers()]


def conic_methods() -> list[str]:
    """Installed methods that accept second-order cones (conic plugins)."""
    return [m for m in available_methods() if parse_method(m).takes_cones]


def _suggest(preferred: tuple[str, ...], pool: list[str], exclude: str) -> str:
    ranked = [m for m in preferred if m in pool] + [m for m in pool if m not in preferred]
    ranked = [m for m in ranked if m != exclude][:3]
    return ", ".join(repr(m) for m in ranked) if ranked else "(none installed)"


def parse_method(method: object) -> Method:
    """Read a method string.

    Raises
    ------
    UnknownMethodError
        Not a method btd-qp knows (a typo): the message lists the valid names.
    SolverNotInstalledError
        A known solver whose package is missing: the message says how to install it.
    SolverUnavailableError
        Installed but unusable here (e.g. a licensed solver without a licence).
    """
    if not isinstance(method, str) or not method.strip():
        raise UnknownMethodError(
            f"method must be a non-empty string such as 'kkt' or 'cvxpy:CLARABEL', got "
            f"{method!r}; installed: {', '.join(available_methods())}"
        )
    text = method.strip()
    if text.lower() == "kkt":
        return Method("kkt", "")
    family, sep, solver = text.partition(":")
    if not sep:  # a bare cvxpy solver name
        family, solver = "cvxpy", text
        if solver.upper() not in BACKENDS["cvxpy"].known():
            raise _unknown(text)
    backend = BACKENDS.get(family.lower()) if family.lower() != "kkt" else None
    if backend is None or not solver:
        raise _unknown(text)
    name = backend.canonical(solver)
    if name in backend.solvers():
        return Method(backend.family, name)
    why = getattr(backend, "unusable", lambda s: None)(name)
    if why:
        raise SolverUnavailableError(f"{why}; use another method: {', '.join(available_methods())}")
    if name in backend.known():
        raise SolverNotInstalledError(
            f"{backend.family}:{name} is not installed; install it with "
            f"{backend.install_hint(name)}. Installed: {', '.join(available_methods())}"
        )
    raise _unknown(text)


def _unknown(text: str) -> UnknownMethodError:
    valid = available_methods()
    close = difflib.get_close_matches(text, valid, n=3, cutoff=0.6)
    hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    return UnknownMethodError(
        f"unknown method {text!r}.{hint} Methods are 'kkt', 'cvxpy:<SOLVER>', "
        f"'qpsolvers:<solver>', 'direct:clarabel', 'direct:osqp' or 'reduced:daqp'; installed: "
        f"{', '.join(valid)}"
    )


def settings_for(method: str | Method, settings: str) -> dict[str, Any]:
    """Solver options of a named preset: ``"default"`` (the solver's own) or ``"high"``."""
    if settings not in ("default", "high"):
        raise UnknownMethodError(f"settings must be 'default' or 'high', got {settings!r}")
    spec = method if isinstance(method, Method) else parse_method(method)
    if settings == "default" or spec.family == "kkt":
        return {}
    return spec.backend.high_accuracy(spec.solver)


def check_supports(method: Method, conic: list[str], inequality: list[str]) -> None:
    """Refuse a program ``method`` cannot take, suggesting installed methods that can.

    Parameters
    ----------
    conic, inequality : list of str
        Names of the plugins that add cones, and inequalities (or cones).

    Raises
    ------
    UnsupportedConstraintError
    """
    if conic and not method.takes_cones:
        kind = "the closed form" if method.family == "kkt" else "a QP solver"
        raise UnsupportedConstraintError(
            f"{method} is {kind} and cannot take the second-order cones of the conic "
            f"plugin(s) {', '.join(conic)}. Use a method that takes cones: "
            f"{_suggest(_CONIC_FIRST, conic_methods(), method.name)} — or the plugins' "
            "linear variants (norm='inf', linear=True)."
        )
    if inequality and not method.takes_inequalities:
        raise UnsupportedConstraintError(
            "the closed form ('kkt') solves equality-constrained BTD only; the plugin(s) "
            f"{', '.join(inequality)} add inequality constraints. Use a QP solver: "
            f"{_suggest(_QP_FIRST, available_methods(), method.name)}."
        )
