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


# ---------------------------------------------------------------- the closed form, compiled
# Layouts of every kind, all above the dense-inverse size (the banded paths): the paper's
# square layout (banded LU of A), and layouts with freedom (banded LU of D).
CLOSED_FORM_LAYOUTS = [
    (2, {}, "square"),
    (2, {"continuity": "parametric"}, "square"),
    (2, {"fix_end_velocity": "start", "pin_end": True}, "square"),
    (3, {}, "free"),
    (3, {"soft_weight": 5.0}, "free"),
    (3, {"hold_start": 2, "smoothness": {2: 1.0}}, "free"),
    (4, {"pin_start": True, "pin_end": True, "smoothness": {1: 0.3}}, "free"),
]


def _closed_form_case(degree: int, options: dict, kind: str, seed: int, k: int = 60):
    from btd_qp import DeformationProblem
    from btd_qp.problem import DeformationLayout

    rng = np.random.default_rng(seed)
    traj = random_curve(rng, k, degree)
    bp = traj.breakpoints
    if kind == "square":  # one target per segment, in the segment's middle
        times = 0.5 * (bp[:-1] + bp[1:])
    else:  # targets in two of three segments
        times = (0.5 * (bp[:-1] + bp[1:]))[np.arange(k) % 3 != 1]
    if options.get("pin_start") or options.get("hold_start") is not None:
        times = times[1:]
    layout = DeformationLayout(bp, times, degree, **options)
    start = None
    if layout.hold_start is not None:
        start = np.array([[0.1, -0.2], [0.3, 0.0], [0.0, 0.5]]) + traj.control_points[0, :3]
    problem = DeformationProblem(
        traj, times, traj(times) + rng.normal(size=(times.size, 2)), layout=layout,
        start_state=start,
    )  # fmt: skip
    return layout, problem


@numba_only
@pytest.mark.parametrize(("degree", "options", "kind"), CLOSED_FORM_LAYOUTS)
def test_compiled_closed_form_equals_lapack_and_a_dense_solve(
    monkeypatch, degree, options, kind
) -> None:
    """The compiled banded LU, solve and residuals give the LAPACK/numpy path's answer and
    accuracy to 1e-12 relative, and both equal a dense solve of the unscaled ``D X = b``."""
    from btd_qp import KKTSystem
    from btd_qp.kkt import kkt_blocks

    layout, problem = _closed_form_case(degree, options, kind, seed=degree)
    monkeypatch.setenv(_accel.ENV, "numpy")
    slow = KKTSystem(layout)
    monkeypatch.setenv(_accel.ENV, "numba")
    fast = KKTSystem(layout)
    assert slow._nb is None and fast._nb is not None
    assert (
        fast.method == slow.method == ("banded LU of A" if kind == "square" else "banded LU of D")
    )
    # the factors themselves (same algorithm as LAPACK's dgbtf2, same pivots)
    fb, sb = fast._square or fast._banded, slow._square or slow._banded
    np.testing.assert_array_equal(fb.piv, sb.piv)
    assert np.abs(fb.lu - sb.lu).max() <= 1e-12 * np.abs(sb.lu).max()
    eps_f, lam_f = fast.solve(problem)
    eps_s, lam_s = slow.solve(problem)
    for got, want in ((eps_f, eps_s), (lam_f, lam_s)):
        assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max()
    blocks = kkt_blocks(problem)  # independent: a dense solve of the paper's system
    x = np.linalg.solve(blocks["D"], blocks["b"])
    N = layout.n_control
    assert np.abs(eps_f.reshape(N, 2) - x[:N]).max() <= 1e-9 * np.abs(x[:N]).max()
    assert np.abs(lam_f - x[N:]).max() <= 1e-8 * np.abs(x[N:]).max()
    # the residual check on the same (perturbed, so that residuals are large) point
    rhs = slow.scaled_rhs(problem.cost_linear(), problem.equality_rhs())
    point = slow.solve_scaled(problem.cost_linear(), problem.equality_rhs())
    scale = slow.data_scale(problem)
    rng = np.random.default_rng(1)
    for noise in (0.0, 1e-6, 1e-2):
        bent = point * (1.0 + noise * rng.normal(size=point.shape))
        a_f = fast.accuracy(bent, rhs, data_scale=scale)
        a_s = slow.accuracy(bent, rhs, data_scale=scale)
        for got, want in ((a_f.primal, a_s.primal), (a_f.dual, a_s.dual)):
            assert abs(got - want) <= 1e-12 * max(want, 1e-300) + 1e-300
        np.testing.assert_array_equal(a_f.rows, a_s.rows)
        np.testing.assert_array_equal(a_f.columns, a_s.columns)
        assert (noise == 0.0) == (a_f.worst <= 1e-9)
    bent = point.copy()
    bent[3, 1] = np.nan
    assert fast.accuracy(bent, rhs, data_scale=scale).primal == np.inf


@numba_only
def test_compiled_closed_form_in_deform_and_auto_mode(monkeypatch) -> None:
    """``deform`` answers the same with the compiled kernels; auto mode uses them only from
    :data:`btd_qp._accel.AUTO_SIZE`."""
    from btd_qp import KKTSystem, deform

    layout, problem = _closed_form_case(3, {"soft_weight": 2.0}, "free", seed=4)
    want = deform(problem.trajectory, problem.target_times, problem.targets, soft_weight=2.0)
    monkeypatch.setenv(_accel.ENV, "numba")
    got = deform(problem.trajectory, problem.target_times, problem.targets, soft_weight=2.0)
    scale = np.abs(want.displacements).max()
    assert np.abs(got.displacements - want.displacements).max() <= 1e-12 * scale
    assert got.cost == pytest.approx(want.cost, rel=1e-12)
    monkeypatch.setenv(_accel.ENV, "auto")
    assert KKTSystem(layout)._nb is None  # below AUTO_SIZE
    monkeypatch.setattr(_accel, "AUTO_SIZE", layout.n_control)
    assert KKTSystem(layout)._nb is not None


@numba_only
def test_compiled_factor_refuses_what_lapack_refuses(monkeypatch) -> None:
    """Exactly and numerically zero pivots: the same refusal from both factorisations."""
    from btd_qp import KKTSystem

    layout, _ = _closed_form_case(2, {}, "square", seed=5)
    # [[1, 0, 0], [1, 0, 0], [0, 0, 1]] in band storage (kl = 1): column 1 is zero
    lower_tri = np.array([[0.0, 1.0, 1.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    for mode in ("numpy", "numba"):
        monkeypatch.setenv(_accel.ENV, mode)
        system = KKTSystem(layout)
        args = (1, 0, np.arange(3), np.arange(3))
        with pytest.raises(np.linalg.LinAlgError, match="zero pivot at position 2"):
            system._factor(lower_tri.copy(), *args)
        tiny = lower_tri.copy()
        tiny[1, 1] += 1e-15
        with pytest.raises(np.linalg.LinAlgError, match="numerically zero pivot"):
            system._factor(tiny, *args)
