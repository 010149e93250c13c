"""The optional compiled path (numba, the ``fast`` extra) equals the numpy/LAPACK path.

The numpy path is the reference: every compiled answer is compared with it, and with an
independent dense solve, to 1e-12 relative, errors included; ``import btd_qp`` must not import
numba, and small problems must not load it.
"""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from btd_qp import _accel
from btd_qp.exceptions import ConfigurationError

from .conftest import random_curve

ROOT = Path(__file__).resolve().parents[1]


def test_import_and_small_problems_do_not_load_numba() -> None:
    code = (
        "import sys, numpy as np\n"
        "import btd_qp\n"
        "assert 'numba' not in sys.modules, 'import btd_qp imported numba'\n"
        "from btd_qp import DeformationOperator, PiecewiseBezier, deform\n"
        "op = DeformationOperator([0.0, 1.0, 2.0, 3.0], [0.5, 1.5, 2.5])\n"
        "for _ in range(10):\n"
        "    op.apply(np.ones((3, 2)))\n"
        "line = PiecewiseBezier.line([0.0, 0.0], [1.0, 0.0], 0.0, 100.0, k=100)\n"
        "deform(line, [50.5], [[0.5, 1.0]])\n"
        "assert 'numba' not in sys.modules, 'a small problem loaded numba'\n"
    )
    env = {"PYTHONPATH": str(ROOT), "PATH": "", "BTD_QP_ACCELERATOR": "auto"}
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert proc.returncode == 0, proc.stderr


def test_a_bad_mode_is_refused(monkeypatch) -> None:
    from btd_qp import DeformationOperator

    monkeypatch.setenv(_accel.ENV, "fortran")
    with pytest.raises(ConfigurationError, match="BTD_QP_ACCELERATOR must be one of"):
        DeformationOperator([0.0, 1.0, 2.0], [0.5, 1.5])


def test_default_mode_never_loads_compiled_code(monkeypatch) -> None:
    """Unset, the mode is numpy: no JIT stall can land inside a caller's program."""
    monkeypatch.delenv(_accel.ENV, raising=False)
    assert _accel.requested() == "numpy"
    assert _accel.band_kernels(10**9) is None


numba_only = pytest.mark.skipif(not _accel.installed(), reason="numba (btd-qp[fast]) missing")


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
@pytest.mark.parametrize("k", [30, 90])
@pytest.mark.parametrize(("degree", "options", "kind"), CLOSED_FORM_LAYOUTS)
def test_compiled_closed_form_equals_lapack_and_a_dense_solve(
    monkeypatch, degree, options, kind, k
) -> None:
    """The compiled banded LU, solve and residuals give the LAPACK/numpy path's answer and
    accuracy to 1e-12 relative, and both equal a dense solve of the unscaled ``D X = b``."""
    from btd_qp import KKTSystem
    from btd_qp.kkt import kkt_blocks

    layout, problem = _closed_form_case(degree, options, kind, seed=degree + k, k=k)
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
    np.testing.assert_array_equal(fb.perm, sb.perm)
    assert (fb.lower, fb.upper) == (sb.lower, sb.upper)
    np.testing.assert_allclose(fast._block_norms, slow._block_norms, rtol=1e-12)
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
def test_compiled_closed_form_with_smoothness_plugin_and_refinement(monkeypatch) -> None:
    """Through ``deform``: a ``SmoothnessCost`` plugin on a layout with freedom gives the
    LAPACK path's answer to 1e-12 relative; a near-singular layout (two targets 1e-7 of a
    segment apart, condition ~1e10) the same refusal, or answers that both hit every target
    and agree as far as the conditioning allows."""
    from btd_qp import deform
    from btd_qp.constraints import SmoothnessCost
    from btd_qp.exceptions import BTDError

    _, problem = _closed_form_case(3, {}, "free", seed=7, k=80)
    traj, times, targets = problem.trajectory, problem.target_times, problem.targets
    close = np.sort(np.r_[times, times[10] + 1e-7 * (traj.breakpoints[1] - traj.t0)])
    close_targets = traj(close) + 0.3
    results = {}
    for mode in ("numpy", "numba"):
        monkeypatch.setenv(_accel.ENV, mode)
        smooth = deform(traj, times, targets, constraints=[SmoothnessCost(2, 0.5)])
        try:
            near = deform(traj, close, close_targets).displacements
        except BTDError as exc:
            near = type(exc).__name__
        results[mode] = (smooth, near)
    (s_np, n_np), (s_nb, n_nb) = results["numpy"], results["numba"]
    scale = np.abs(s_np.displacements).max()
    assert np.abs(s_nb.displacements - s_np.displacements).max() <= 1e-12 * scale
    assert s_nb.cost == pytest.approx(s_np.cost, rel=1e-12)
    if isinstance(n_np, str) or isinstance(n_nb, str):
        assert n_np == n_nb
    else:
        assert np.abs(n_nb - n_np).max() <= 1e-5 * np.abs(n_np).max()
        for eps in (n_np, n_nb):
            moved = traj.with_control_points(traj.control_points + eps)
            assert np.abs(moved(close) - close_targets).max() <= 1e-9 * np.abs(close_targets).max()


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


def test_compiled_module_loads_once_only_in_numba_mode_and_warns_once_on_failure(monkeypatch):
    from btd_qp.plugin import compiled_module

    calls: list[int] = []

    def broken() -> object:
        calls.append(1)
        raise ImportError("no numba here")

    def fine() -> object:
        calls.append(2)
        return np  # any module

    monkeypatch.setenv("BTD_QP_ACCELERATOR", "numpy")
    assert compiled_module(fine, "x") is None and not calls  # not even imported
    monkeypatch.setenv("BTD_QP_ACCELERATOR", "bogus")
    assert compiled_module(fine, "x") is None and not calls  # reported where chosen
    monkeypatch.setenv("BTD_QP_ACCELERATOR", "numba")
    assert compiled_module(fine, "x") is np and compiled_module(fine, "x") is np
    assert calls == [2]  # imported once, then kept
    with pytest.warns(RuntimeWarning, match="the thing is unusable.*no numba here"):
        assert compiled_module(broken, "the thing") is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning
        assert compiled_module(broken, "the thing") is None
    assert calls == [2, 1]
