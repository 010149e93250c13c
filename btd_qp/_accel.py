"""Optional compiled acceleration (the ``fast`` extra: numba), chosen at run time.

The numpy path is the reference and always available. A compiled kernel is used only where
it was measured faster (``benchmarks/bench_core.py``): a single :meth:`DeformationOperator.apply
<btd_qp.operator.DeformationOperator.apply>` on a C-contiguous float64 field, where it removes
the numpy call overhead (batches stay on BLAS, which was faster than every compiled variant
tried). numba is imported, and the kernel compiled or loaded from numba's on-disk cache, only
when an operator becomes hot, so ``import btd_qp`` and one-off deformations never pay for it.

The environment variable ``BTD_QP_ACCELERATOR`` chooses:

``numpy`` (default)
    never compiled code: no one-off stall can land inside somebody's control loop.
``numba``
    numba from an operator's first call, so the load happens before a loop (an error if
    numba is not installed). The choice for a real-time loop with the ``fast`` extra.
``auto``
    numba when installed, for an operator applied more than :data:`HOT_CALLS` times (that
    call pays the one-off load, ~0.4 s from numba's cache, ~2 s compiling).
"""

from __future__ import annotations

import importlib.util
import os
import warnings
from collections.abc import Callable
from typing import Any

from .exceptions import ConfigurationError

__all__ = ["AUTO_SIZE", "ENV", "HOT_CALLS", "apply_kernel", "band_kernels", "requested"]

ENV = "BTD_QP_ACCELERATOR"
# Calls of one operator's single apply() after which auto mode loads the compiled kernel:
# the one-off cost (numba import and cache load, ~1-3 s) is then small against the loop.
HOT_CALLS = 256
# Size of a banded KKT system (unknowns and multipliers per coordinate) from which auto mode
# solves it with the compiled kernels: k ≈ 5,000 quadratic segments, where one closed form
# takes ~20 ms with LAPACK and the one-off load of numba is no longer most of the time.
AUTO_SIZE = 30_000
_MODES = ("auto", "numba", "numpy")
_band: Any = None
_kernel: Callable[..., Any] | None = None
_failed = False
_installed: bool | None = None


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


def apply_kernel(mode: str | None = None) -> Callable[..., Any] | None:
    """The compiled single-apply kernel, or ``None`` for the numpy path.

    Imports numba on first use. A failure to import or compile is reported once as a warning
    and the numpy path kept (in ``"numba"`` mode it raises).

    Parameters
    ----------
    mode : {"auto", "numba", "numpy"}, optional
        Default: :func:`requested`.

    Raises
    ------
    ConfigurationError
        ``"numba"`` mode but numba is missing or fails.
    """
    global _kernel
    mode = requested() if mode is None else mode
    if _kernel is None and _usable(mode):

        def warm_up(nb: Any) -> None:
            import numpy as np

            # a read-only G_v (as DeformationOperator stores it), a C-contiguous field
            g = np.zeros((3, 2))
            g.setflags(write=False)
            nb.apply_single(g, np.zeros((2, 2)), 1, 3, True)

        module = _load(mode, warm_up)
        _kernel = None if module is None else module.apply_single
    return _kernel if mode != "numpy" else None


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
            import numpy as np

            ab = np.array([[0.0, 2.0, 1.0], [0.0, 1.0, 0.0]])  # [[2, 0], [1, 1]], kl = 1
            piv, _ = nb.band_factor(ab, 1, 0)
            for trans in (False, True):
                nb.band_solve(ab, 1, 0, piv, np.ones((2, 1)), trans)
            for dtype in (np.int32, np.int64):  # the index types scipy's CSR may have
                ind, ptr = np.zeros(1, dtype), np.array([0, 1], dtype)
                one, col = np.ones(1), np.ones((2, 1))
                nb.kkt_residuals(one, ind, ptr, 1.0, one, ind, ptr, one, col, col)
                lu = np.ones((1, 1))
                nb.square_solve(lu, 0, 0, piv[:1], np.zeros(1, np.intp), one, ind, ptr, 1.0, col)

        _band = _load(mode, warm_up)
    return _band
