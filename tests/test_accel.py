"""The optional compiled path (numba, the ``fast`` extra) equals the numpy path.

The numpy path is the reference: every compiled answer is compared with it and with the
plain product ``G_v @ v`` to 1e-12 relative, errors included; ``import btd_qp`` must not
import numba, and one-off use must not load it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from btd_qp import DeformationOperator, _accel
from btd_qp.exceptions import ConfigurationError, InvalidInputError

from .conftest import random_curve

ROOT = Path(__file__).resolve().parents[1]


def _operator(rng, degree: int, **options) -> DeformationOperator:
    traj = random_curve(rng, 6, degree)
    times = np.sort(rng.uniform(traj.t0 + 0.05, traj.tf - 0.05, 5))
    return DeformationOperator(traj.breakpoints, times, degree, **options)


def test_import_and_one_off_use_do_not_load_numba() -> None:
    code = (
        "import sys, numpy as np\n"
        "import btd_qp\n"
        "assert 'numba' not in sys.modules, 'import btd_qp imported numba'\n"
        "from btd_qp import DeformationOperator\n"
        "op = DeformationOperator([0.0, 1.0, 2.0, 3.0], [0.5, 1.5, 2.5])\n"
        "for _ in range(10):\n"
        "    op.apply(np.ones((3, 2)))\n"
        "assert 'numba' not in sys.modules, 'a one-off apply loaded numba'\n"
    )
    env = {"PYTHONPATH": str(ROOT), "PATH": "", "BTD_QP_ACCELERATOR": "auto"}
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert proc.returncode == 0, proc.stderr


def test_numpy_mode_never_compiles(rng, monkeypatch) -> None:
    monkeypatch.setenv(_accel.ENV, "numpy")
    op = _operator(rng, 3)
    v = rng.normal(size=(op.m, 2))
    for _ in range(_accel.HOT_CALLS + 1):
        op.apply(v)
    assert op._kernel is False
    assert _accel.apply_kernel() is None


def test_a_bad_mode_is_refused(rng, monkeypatch) -> None:
    monkeypatch.setenv(_accel.ENV, "fortran")
    with pytest.raises(ConfigurationError, match="BTD_QP_ACCELERATOR must be one of"):
        _operator(rng, 2)


# ---------------------------------------------------------------- numba installed
numba_only = pytest.mark.skipif(not _accel.installed(), reason="numba (btd-qp[fast]) missing")


@numba_only
@pytest.mark.parametrize("degree", [2, 3, 5])
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_compiled_apply_equals_the_numpy_path(rng, monkeypatch, degree, dim) -> None:
    opts = {"hold_start": 1} if degree == 5 else {"soft_weight": 3.0} if degree == 3 else {}
    monkeypatch.setenv(_accel.ENV, "numba")
    fast = _operator(np.random.default_rng(degree), degree, **opts)
    monkeypatch.setenv(_accel.ENV, "numpy")
    slow = _operator(np.random.default_rng(degree), degree, **opts)
    np.testing.assert_array_equal(fast.g_v, slow.g_v)
    for _ in range(5):
        v = rng.normal(size=(fast.m, dim)) * 10.0 ** rng.uniform(-6, 6)
        got, want = fast.apply(v), slow.apply(v)
        assert callable(fast._kernel) and slow._kernel is False
        assert got.shape == want.shape == (fast.k, degree + 1, dim)
        scale = np.abs(want).max()
        assert np.abs(got - want).max() <= 1e-12 * scale
        plain = (fast.g_v @ v).reshape(want.shape)
        assert np.abs(got - plain).max() <= 1e-12 * scale
        assert np.abs(fast.apply(v, check=False) - want).max() <= 1e-12 * scale
    # layouts the kernel does not take (non-contiguous, batched) go to numpy, same answers
    wide = rng.normal(size=(fast.m, 2 * dim))[:, ::2]
    np.testing.assert_allclose(fast.apply(wide), slow.apply(wide), rtol=1e-12, atol=0)
    batch = rng.normal(size=(4, fast.m, dim))
    np.testing.assert_array_equal(fast.apply(batch), slow.apply(batch))


@numba_only
@pytest.mark.filterwarnings("ignore:overflow encountered")
def test_compiled_apply_refuses_what_the_numpy_path_refuses(rng, monkeypatch) -> None:
    monkeypatch.setenv(_accel.ENV, "numba")
    op = _operator(rng, 3)
    v = rng.normal(size=(op.m, 2))
    op.apply(v)
    assert callable(op._kernel)
    for bad in (np.nan, np.inf, -np.inf):
        w = v.copy()
        w[2, 1] = bad
        with pytest.raises(InvalidInputError, match="NaN or infinity"):
            op.apply(w)
        assert not np.isfinite(op.apply(w, check=False)).all()  # unchecked, as numpy
    huge = np.full((op.m, 2), 1e308) * np.sign(op.g_v.sum(axis=0))[:, None]
    with pytest.raises(InvalidInputError, match="overflow"):
        op.apply(huge)


@numba_only
def test_auto_mode_compiles_only_a_hot_operator(rng, monkeypatch) -> None:
    monkeypatch.setenv(_accel.ENV, "auto")
    op = _operator(rng, 3)
    v = rng.normal(size=(op.m, 2))
    first = op.apply(v)
    assert op._kernel is None  # undecided: one-off calls stay on numpy
    for _ in range(_accel.HOT_CALLS):
        op.apply(v)
    assert callable(op._kernel)
    assert np.abs(op.apply(v) - first).max() <= 1e-12 * np.abs(first).max()
    # a pickled copy decides afresh and gives the same answer
    import pickle

    copy = pickle.loads(pickle.dumps(op))
    assert copy._kernel is None
    assert np.abs(copy.apply(v) - first).max() <= 1e-12 * np.abs(first).max()


def test_default_mode_never_loads_compiled_code(rng, monkeypatch) -> None:
    """Unset, the mode is numpy: no JIT stall can land inside a caller's control loop."""
    monkeypatch.delenv(_accel.ENV, raising=False)
    assert _accel.requested() == "numpy"
    assert _accel.apply_kernel() is None
