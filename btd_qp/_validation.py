"""Input checks shared by the public entry points (shapes, finiteness, ordering)."""

from __future__ import annotations

from collections.abc import Collection, Sequence
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .exceptions import ConfigurationError, InvalidInputError

_T = TypeVar("_T")


def as_float_array(
    value: ArrayLike,
    name: str,
    *,
    ndim: int | Sequence[int] | None = None,
    shape: Sequence[int | None] | None = None,
    finite: bool = True,
) -> NDArray[np.float64]:
    """Convert ``value`` to a float64 array and check it.

    Parameters
    ----------
    value : array_like
        The input.
    name : str
        Name used in error messages.
    ndim : int or sequence of int, optional
        Allowed numbers of dimensions.
    shape : sequence of (int or None), optional
        Expected shape; ``None`` entries match any length.
    finite : bool
        Reject NaN and infinity.
    """
    if np.iscomplexobj(value):
        raise InvalidInputError(
            f"{name} must be real numbers, got complex values (the imaginary part would be lost)"
        )
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"{name} must be a numeric array, got {type(value).__name__}"
        ) from exc
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
        if arr.ndim not in allowed:
            raise InvalidInputError(
                f"{name} must have {' or '.join(map(str, allowed))} dimension(s), "
                f"got shape {arr.shape}"
            )
    if shape is not None:
        if arr.ndim != len(shape) or any(
            s is not None and s != a for s, a in zip(shape, arr.shape, strict=False)
        ):
            want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
            raise InvalidInputError(f"{name} must have shape {want}, got {arr.shape}")
    if finite and not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))
        raise InvalidInputError(
            f"{name} contains NaN or infinity (first at index {tuple(int(i) for i in bad[0])})"
        )
    return arr


def strictly_increasing(times: NDArray[np.float64], name: str) -> None:
    """Raise unless ``times`` (1-D) is strictly increasing."""
    diffs = np.diff(times)
    if (diffs <= 0).any():
        i = int(np.argmax(diffs <= 0))
        raise InvalidInputError(
            f"{name} must be strictly increasing; {name}[{i}] = {float(times[i]):g} and "
            f"{name}[{i + 1}] = {float(times[i + 1]):g}"
        )


def frozen(array: NDArray[Any]) -> bool:
    """Whether ``array``'s numbers cannot change in place: it and every array it is a view
    of are read-only (a read-only view of a writable array changes with it, so such an
    array can be found again by identity only if this holds)."""
    a: Any = array
    while isinstance(a, np.ndarray):
        if a.flags.writeable:
            return False
        a = a.base
    return a is None


def read_only(array: NDArray[np.float64]) -> NDArray[np.float64]:
    """``array`` itself, marked read-only (for the arrays a frozen result hands out)."""
    array.setflags(write=False)
    return array


def show(value: object) -> str:
    """A value for an error message: numbers as ``100`` or ``0.5`` (not ``np.float64(100.0)``),
    anything else as its ``repr``."""
    if isinstance(value, (bool, np.bool_)):
        return repr(bool(value))
    if isinstance(value, (int, float, np.integer, np.floating)):
        return f"{value:g}" if isinstance(value, (float, np.floating)) else str(int(value))
    return repr(value)


def positive(value: float, name: str, *, allow_zero: bool = False) -> float:
    """Return ``value`` as float after checking it is finite and positive."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a number, got {show(value)}") from exc
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        kind = "non-negative" if allow_zero else "positive"
        raise InvalidInputError(f"{name} must be finite and {kind}, got {v:g}")
    return v


def check_rtol(value: object, name: str = "rtol") -> float:
    """A relative tolerance: a finite number in ``[1e-15, 1)``."""
    try:
        tol = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a number, got {show(value)}") from exc
    if not (1e-15 <= tol < 1.0):
        raise InvalidInputError(f"{name} must lie in [1e-15, 1), got {show(value)}")
    return tol


def parameter_object(
    value: object, cls: type[_T], keywords: Collection[str], *, name: str, what: str
) -> _T | None:
    """A parameter object given as ``name=``, or ``None`` when it was not given.

    ``value`` must be a ``cls`` (:class:`InvalidInputError`) and comes without any of the
    ``keywords`` of its keyword form (the ``what`` keywords, :class:`ConfigurationError`).
    """
    if value is None:
        return None
    if not isinstance(value, cls):
        raise InvalidInputError(f"{name} must be a {cls.__name__}, got {type(value).__name__}")
    if keywords:
        raise ConfigurationError(
            f"give either {name}= or {what} keywords ({', '.join(keywords)}), not both"
        )
    return value
