"""Optional compiled acceleration (the ``fast`` extra: numba), chosen at run time.

The numpy/LAPACK path is the reference and always available. Compiled kernels are used only
where they were measured faster (``benchmarks/bench_core.py``): the closed form's banded LU,
its two solves and its residual check at large ``k``, where LAPACK's per-column BLAS calls
cost more than the arithmetic of a band five to twenty wide. (A compiled single
:meth:`DeformationOperator.apply <btd_qp.operator.DeformationOperator.apply>` was not faster
than the numpy path: numba's dispatch costs more than the product; batches stay on BLAS.)
numba is imported, and the kernels compiled or loaded from numba's on-disk cache, only when a
large closed form is solved, so ``import btd_qp`` and small problems never pay for it.

The environment variable ``BTD_QP_ACCELERATOR`` chooses:

``numpy`` (default)
    never compiled code: no one-off stall (numba's import and cache load, ~0.5–1 s; ~5–10 s
    compiling into an empty cache) can land inside somebody's program.
``numba``
    the compiled kernels for every banded closed form (an error if numba is not installed).
``auto``
    numba when installed, for closed forms of at least :data:`AUTO_SIZE` unknowns and
    multipliers per coordinate.
"""

from __future__ import annotations

import importlib.util
import os
import warnings
from collections.abc import Callable
from typing import Any

from .exceptions import ConfigurationError

__all__ = ["AUTO_SIZE", "ENV", "band_kernels", "compiled_module", "installed", "requested"]

ENV = "BTD_QP_ACCELERATOR"
# Size of a banded KKT system (unknowns and multipliers per coordinate) from which auto mode
# solves it with the compiled kernels: k ≈ 5,000 quadratic segments, where one closed form
# takes ~20 ms with LAPACK and the one-off load of numba is no longer most of the time.
AUTO_SIZE = 30_000
_MODES = ("auto", "numba", "numpy")
_band: Any = None
_failed = False
_installed: bool | None = None
# compiled_module: the modules loaded so far (False for one that failed), by loader
_modules: dict[Callable[[], Any], Any] = {}


def requested() -> str:
    """The mode asked for by :data:`ENV`: ``"auto"``, ``"numba"`` or ``"numpy"``.

    Raises
    ------
    ConfigurationError
        Another value.
    """
    value = os.environ.get(ENV, "numpy").strip().lower() or "numpy"
    if value not in _MODES:
        raise ConfigurationError(f"{ENV} must be one of {', '.join(_MODES)}, got {value!r}")
    return value


def compiled_module(load: Callable[[], Any], what: str) -> Any:
    """The module ``load()`` imports, in ``BTD_QP_ACCELERATOR=numba`` mode; else ``None``.

    For optional compiled helpers (numba kernels) that have a numpy path beside them: the
    module is imported once per ``load`` and kept; if that import fails (numba missing or
    broken), one :class:`RuntimeWarning` names ``what`` and ``None`` is returned from then
    on, so the numpy path stays. A bad value of :data:`ENV` also gives ``None`` here: it is
    reported where the mode is chosen (:func:`requested`), not from inside a helper.

    Parameters
    ----------
    load : callable
        ``() -> module``, e.g. ``lambda: importlib.import_module("mypkg._kernels")``.
    what : str
        What the module computes, for the warning ("the compiled answer check").
    """
    try:
        if requested() != "numba":
            return None
    except ConfigurationError:
        return None
    module = _modules.get(load)
    if module is None:
        try:
            module = load()
        except Exception as exc:  # numba missing or broken: the numpy path stays
            warnings.warn(f"{what} is unusable, numpy is used: {exc}", RuntimeWarning, stacklevel=3)
            module = False
        _modules[load] = module
    return module or None


def installed() -> bool:
    """Whether numba can be imported (found on the path; not imported here)."""
    global _installed
    if _installed is None:
        _installed = importlib.util.find_spec("numba") is not None
    return _installed


def _load(mode: str, warm_up: Callable[[Any], None]) -> Any:
    """:mod:`btd_qp._numba_kernels` after ``warm_up(module)`` has compiled (or loaded from
    numba's on-disk cache) the signatures used, or ``None`` when that fails: reported once
    as a warning (an error in ``"numba"`` mode)."""
    global _failed
    try:
        from . import _numba_kernels

        warm_up(_numba_kernels)
    except Exception as exc:  # numba missing or broken: the numpy path stays
        _failed = True
        if mode == "numba":
            raise ConfigurationError(
                f"{ENV}=numba but numba cannot be used ({exc}); pip install 'btd-qp[fast]' "
                f"or unset {ENV}"
            ) from exc
        warnings.warn(f"numba is installed but unusable, numpy is used: {exc}", stacklevel=4)
        return None
    return _numba_kernels


def _usable(mode: str) -> bool:
    """Whether ``mode`` asks for compiled code that may be loaded."""
    return mode == "numba" or (mode == "auto" and not _failed and installed())


def band_kernels(size: int, mode: str | None = None) -> Any:
    """The compiled banded LU, solve and residual kernels (:mod:`btd_qp._numba_kernels`) for
    a closed form of ``size`` unknowns and multipliers, or ``None`` for LAPACK and numpy.

    ``"numba"`` mode: always; ``"auto"``: when numba is installed and ``size >= AUTO_SIZE``.

    Raises
    ------
    ConfigurationError
        ``"numba"`` mode but numba is missing or fails.
    """
    global _band
    mode = requested() if mode is None else mode
    if mode == "numpy" or (mode == "auto" and size < AUTO_SIZE):
        return None
    if _band is None and _usable(mode):

        def warm_up(nb: Any) -> None:
            nb.warm_up()  # every kernel with the argument types the closed form passes

        _band = _load(mode, warm_up)
    return _band
