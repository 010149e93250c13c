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

__all__ = ["ENV", "HOT_CALLS", "apply_kernel", "requested"]

ENV = "BTD_QP_ACCELERATOR"
# Calls of one operator's single apply() after which auto mode loads the compiled kernel:
# the one-off cost (numba import and cache load, ~1-3 s) is then small against the loop.
HOT_CALLS = 256
_MODES = ("auto", "numba", "numpy")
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
    global _kernel, _failed
    mode = requested() if mode is None else mode
    if mode == "numpy":
        return None
    if _kernel is not None:
        return _kernel
    if mode == "auto" and (_failed or not installed()):
        return None
    try:
        import numpy as np

        from ._numba_kernels import apply_single

        # compile (or load from numba's cache) the signature of the hot path now: a
        # read-only G_v (as DeformationOperator stores it) and a writable C-contiguous field
        g = np.zeros((3, 2))
        g.setflags(write=False)
        apply_single(g, np.zeros((2, 2)), 1, 3, True)
    except Exception as exc:  # numba missing or broken: the numpy path stays
        _failed = True
        if mode == "numba":
            raise ConfigurationError(
                f"{ENV}=numba but numba cannot be used ({exc}); pip install 'btd-qp[fast]' "
                f"or unset {ENV}"
            ) from exc
        warnings.warn(f"numba is installed but unusable, numpy is used: {exc}", stacklevel=3)
        return None
    _kernel = apply_single
    return _kernel
