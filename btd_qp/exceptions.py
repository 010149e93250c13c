"""Exception classes of btd-qp.

Every error the library raises on purpose derives from :class:`BTDError`, so callers can
catch the whole family; each subclass also derives from the matching built-in
(``ValueError``, ``RuntimeError``, ``ImportError``) so generic handlers keep working.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "BTDError",
    "ConfigurationError",
    "InfeasibleError",
    "InvalidInputError",
    "SingularLayoutError",
    "SolverFailedError",
    "SolverNotInstalledError",
    "SolverTimeoutError",
    "SolverUnavailableError",
    "UnknownMethodError",
    "UnsupportedConstraintError",
]


class BTDError(Exception):
    """Base class of every error raised by btd-qp."""


class InvalidInputError(BTDError, ValueError):
    """An array or value at the public boundary is malformed (shape, NaN/inf, ordering, range)."""


class ConfigurationError(BTDError, ValueError):
    """A configuration object holds inconsistent or out-of-range parameters."""


class SingularLayoutError(BTDError, ValueError):
    """The constraints of a BTD layout are linearly dependent, so ``D`` is singular.

    Attributes
    ----------
    offending : list of str
        Human-readable names of the constraints (targets, joints, end conditions) involved.
    """

    def __init__(self, message: str, offending: list[str] | None = None) -> None:
        super().__init__(message)
        self.offending = list(offending or [])


class UnknownMethodError(BTDError, ValueError):
    """The requested solution method is not one btd-qp knows."""


class SolverNotInstalledError(BTDError, ImportError):
    """The requested solver is known but its Python package is not installed."""


class SolverUnavailableError(SolverNotInstalledError):
    """The solver's package is installed but cannot be used here (e.g. no licence)."""


class SolverFailedError(BTDError, RuntimeError):
    """A solver did not return a point that satisfies the problem's constraints.

    Attributes
    ----------
    method : str
        The method string, e.g. ``"cvxpy:SCS"``.
    status : str
        The solver's own status, or ``"constraint violation"`` when the solver reported
        success but its point violates the constraints beyond tolerance.
    """

    def __init__(self, message: str, method: str = "", status: str = "", details: Any = None):
        super().__init__(message)
        self.method = method
        self.status = status
        self.details = details


class InfeasibleError(SolverFailedError):
    """The problem with its constraint plugins has no solution.

    Attributes
    ----------
    conflicting : list of str
        Names of the plugins whose removal makes the problem feasible (may be empty when the
        conflict could not be isolated).
    """

    def __init__(
        self,
        message: str,
        method: str = "",
        status: str = "",
        conflicting: list[str] | None = None,
    ) -> None:
        super().__init__(message, method=method, status=status)
        self.conflicting = list(conflicting or [])


class SolverTimeoutError(SolverFailedError):
    """The solver did not finish within the time limit (``status`` is ``"time_limit"``)."""


class UnsupportedConstraintError(BTDError, ValueError):
    """A backend was asked for a constraint kind it cannot represent (a cone on a QP solver)."""
