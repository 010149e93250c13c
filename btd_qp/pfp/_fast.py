"""The planners' compiled fast path (numba), behind the switch of :mod:`btd_qp._accel`.

``BTD_QP_ACCELERATOR`` chooses, as for the closed form: ``numpy`` (default) never compiles;
``numba`` loads the kernels of :mod:`btd_qp.pfp._kernels` when a planner is built (numba's
import and its on-disk cache, or a one-off compilation, happen before the control loop);
``auto`` loads them, when numba is installed, once this process has run
:data:`HOT_CYCLES` planning cycles. The numpy path is the reference; the
kernels are tested equal to it to 1e-12 relative (``tests/test_pfp_fast.py``).
"""

from __future__ import annotations

import warnings
from types import ModuleType

from .. import _accel
from ..exceptions import ConfigurationError

__all__ = ["HOT_CYCLES", "cycle_kernels", "loaded_kernels"]

#: Planning cycles of this process after which ``auto`` mode loads the kernels: the one-off
#: load (numba's import and cache, ~0.5 s) is then small against the loop.
HOT_CYCLES = 256
_module: ModuleType | None = None
_failed = False
_cycles = 0


def _load(mode: str) -> ModuleType | None:
    global _module, _failed
    if _module is None and not (_failed and mode != "numba"):
        try:
            from . import _kernels

            _warm_up(_kernels)
            _module = _kernels
        except Exception as exc:  # numba missing or broken: the numpy path stays
            _failed = True
            _unusable(mode, exc)
    return _module


def _unusable(mode: str, exc: Exception) -> None:
    """Refuse in ``"numba"`` mode; else warn once (the numpy path is used)."""
    what = f"the compiled planning cycle cannot be used: {exc}"
    if mode != "numba":
        warnings.warn(f"{what}; the numpy path is used", stacklevel=4)
        return
    hint = f"pip install 'btd-qp[fast]' or unset {_accel.ENV}"
    raise ConfigurationError(f"{_accel.ENV}=numba but {what} ({hint})") from exc


def _warm_up(k: ModuleType) -> None:
    """Compile (or load from numba's cache) every kernel on the planners' argument types."""
    import numpy as np

    z2, z4 = np.zeros(2), np.zeros(4)
    grid = np.array([0.0, 0.5, 1.0])
    q = np.zeros((3, 2, 2))
    k.track_reach(
        np.zeros((1, 4)), np.zeros((1, 4, 4)), np.ones(1), np.array([-9.0, -9.0, 9.0, 9.0]),
        True, grid, q, np.zeros((4, 4)), q, 0.3, 2.0, 2, np.inf,
    )  # fmt: skip
    k.robot_prediction(
        z4, z2, np.eye(4), np.zeros((4, 2)), 3, 1.0, 0.1, 0.2, 1.0, 1.0,
        np.zeros((1, 3, 2)), np.zeros((1, 3)), np.zeros(3), 1.0, 2.0, 3.0, True,
    )  # fmt: skip
    k.kalman_step(
        np.zeros((2, 4)), np.stack([np.eye(4)] * 2), np.eye(4), np.zeros((4, 2)), z2, True,
        np.zeros((2, 4, 4)), np.ones((2, 2, 2)), np.array([0, 1]), np.zeros((2, 2)), 9.0, 1.0,
    )  # fmt: skip
    k.reactive_rollout(
        z4, grid, z2, np.zeros((1, 2)), np.ones(1), 1.0, 0.1, 0.2, 1.0, 1.0, 1.0, 2.0, 3.0
    )
    x = np.zeros(4)
    robot_P, prev = np.zeros((4, 4)), np.zeros((2, 3, 2))
    for a in (x, robot_P, prev):
        a.setflags(write=False)  # an estimate's arrays, a plan's control points
    k.btd_cycle(
        *_small_cycle(k), np.zeros((1, 4)), np.zeros((1, 4, 4)), np.ones(1), x, robot_P, z2,
        np.zeros((2, 6)), prev, 0.25, 1.0, True,
    )  # fmt: skip
    cps, bp = np.zeros((1, 3, 2)), np.array([0.0, 1.0])
    for a in (cps, bp):
        a.setflags(write=False)  # as a PiecewiseBezier holds them
    k.bezier_derivatives(cps, bp, bp[1:], np.array([0.0, 0.5]))


def _small_cycle(k: ModuleType) -> tuple[object, object]:
    """Packed constants of a two-point, two-segment quadratic cycle (the kernel's types)."""
    import numpy as np

    N, K = 3, 6  # grid nodes (every second one an instant), control points
    arrays = {
        "room": [-9.0, -9.0, 9.0, 9.0], "A": np.eye(4), "B": np.zeros((4, 2)),
        "times": np.linspace(0.0, 1.0, N), "q_obs": np.zeros((N, 2, 2)),
        "q_rob": np.zeros((N, 2, 2)), "ref_map": np.zeros((K, 2)), "breakpoints": [0, 0.5, 1],
        "d1": np.zeros((2, 2, 3)), "d2": np.zeros((2, 1, 3)), "e_points": np.zeros((N, 2)),
        "g_s": np.zeros((K, 3)), "e_vals": np.zeros((N, 3)), "g_vt": np.zeros((N - 1, K)),
        "eg_t": np.zeros((N - 1, N)), "node_gain": np.zeros(N), "rel_times": [0.0, 1.0],
        "e_start": np.zeros(N, dtype=np.int64), "turn_weights": [4.0, 1.0],
        "turn_gv": np.zeros((2, N - 1, K)), "turn_gs": np.zeros((2, 3, K)),
        "turn_gb": np.zeros((2, 3, K)),
    }  # fmt: skip
    scalars = dict.fromkeys(k.CYCLE_SCALARS, 1.0)
    ints = {"m": 2, "N": N, "k": 2, "n": 2, "r1": 3, "sub": 2, "iterations": 2, "W": 3,
            "has_room": 1, "predict": 1, "levels": 2}  # fmt: skip
    return k.pack_cycle(arrays, scalars, ints)  # type: ignore[no-any-return]


def cycle_kernels(mode: str) -> ModuleType | None:
    """The kernels for this cycle, or ``None`` (numpy path); ``mode`` from ``_accel.requested``.

    Raises
    ------
    ConfigurationError
        ``"numba"`` mode but numba is missing or fails.
    """
    global _cycles
    if mode == "numpy":
        return None
    if _module is not None:
        return _module
    if mode == "numba":
        return _load(mode)
    _cycles += 1  # auto: only once this process plans in a loop
    if _cycles <= HOT_CYCLES or _failed or not _accel.installed():
        return None
    return _load(mode)


def loaded_kernels(mode: str) -> ModuleType | None:
    """The kernels for a simulation's own hot loops (the stacked Kalman step): loaded here in
    ``"numba"`` mode; in ``"auto"`` mode only once the planners loaded them."""
    if mode == "numba":
        return _load(mode)
    return _module if mode == "auto" else None
