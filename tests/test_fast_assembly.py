"""The closed form's direct assembly equals the straightforward one (issue 13).

The layout writes ``A`` straight into CSR from the segment formulas, takes its row scales
from the same formulas, forms ``H = −C Q`` and the field of vectors without sparse products,
and the closed form multiplies by ``M`` segment by segment. Each is compared here with the
straightforward construction — a coordinate list converted by scipy, sparse products, a
trajectory evaluation — exactly where the arithmetic is the same, else to 1e-12 relative.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from btd_qp import DeformationProblem
from btd_qp.bernstein import derivative_matrix
from btd_qp.problem import DeformationLayout, block_diagonal

from .conftest import random_curve

LAYOUTS = [
    (2, {}),
    (2, {"continuity": "parametric"}),
    (2, {"fix_end_velocity": "none"}),
    (2, {"fix_end_velocity": "start", "pin_end": True}),
    (3, {"fix_end_velocity": "end", "pin_start": True}),
    (3, {"soft_weight": 4.0}),
    (3, {"hold_start": 2, "smoothness": {2: 1.0}}),
    (4, {"hold_start": 0, "fix_end_velocity": "both", "smoothness": {1: 0.3}}),
    (5, {"target_weights": "mixed"}),
]


def _coo_matrix_of_rows(layout: DeformationLayout) -> sp.csr_matrix:
    """``A`` from a coordinate list of every row (eqs. 6–9), converted by scipy."""
    n, k, N = layout.degree, layout.k, layout.n_control
    h = layout.durations
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    r = 0

    def add(rr, cc, vv, count):
        nonlocal r
        rows.append(np.asarray(rr) + r)
        cols.append(np.asarray(cc))
        vals.append(np.asarray(vv, dtype=float))
        r += count

    hard = np.flatnonzero(np.isinf(layout.target_weights))
    u, seg = layout.target_u[hard], layout.target_segments[hard]
    i = np.arange(n + 1)
    from math import comb

    basis = np.array([[comb(n, j) * (1 - uu) ** (n - j) * uu**j for j in i] for uu in u])
    add(np.repeat(np.arange(hard.size), n + 1), (seg[:, None] * (n + 1) + i).ravel(),
        basis.ravel(), hard.size)  # fmt: skip
    if layout.fix_end_velocity in ("both", "start") and (layout.hold_start or 0) < 1:
        add([0, 0], [1, 0], [1.0, -1.0], 1)
    if layout.fix_end_velocity in ("both", "end"):
        last = (k - 1) * (n + 1)
        add([0, 0], [last + n, last + n - 1], [1.0, -1.0], 1)
    if layout.pin_start:
        add([0], [0], [1.0], 1)
    if layout.pin_end:
        add([0], [N - 1], [1.0], 1)
    if layout.hold_start is not None:
        dense = np.array(
            [derivative_matrix(n, float(h[0]), j)[0] for j in range(layout.hold_start + 1)]
        )
        rr, cc = np.nonzero(dense)
        add(rr, cc, dense[rr, cc], layout.hold_start + 1)
    for j in range(k - 1):
        bl, br = j * (n + 1), (j + 1) * (n + 1)
        sl, sr = (n / h[j], n / h[j + 1]) if layout.continuity == "time" else (n, n)
        add([0, 0], [bl + n, br], [1.0, -1.0], 1)
        add([0, 0, 0, 0], [bl + n, bl + n - 1, br + 1, br], [sl, -sl, -sr, sr], 1)
    coo = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(r, N)
    )
    return coo.tocsr()


def _case(degree: int, options: dict, seed: int, k: int = 9):
    rng = np.random.default_rng(seed)
    traj = random_curve(rng, k, degree)
    bp = traj.breakpoints
    # unsorted targets, one on a joint, one at each end, and one segment without any
    times = np.r_[bp[-1], 0.3 * bp[1] + 0.7 * bp[2], bp[3], 0.5 * (bp[5] + bp[6]), bp[0]]
    times = np.r_[times, 0.5 * (bp[7] + bp[8])]
    options = dict(options)
    if options.pop("target_weights", None) == "mixed":
        options["target_weights"] = np.array([np.inf, 2.0, np.inf, 0.0, np.inf, 5.0])
    if options.get("pin_start") or options.get("hold_start") is not None:
        times = times[times > bp[0]]
    if options.get("pin_end"):
        times = times[times < bp[-1]]
    layout = DeformationLayout(bp, times, degree, **options)
    start = None
    if layout.hold_start is not None:
        start = traj.control_points[0, : layout.hold_start + 1] + 0.1
    targets = traj(times) + rng.normal(size=(times.size, 2))
    problem = DeformationProblem(traj, times, targets, layout=layout, start_state=start)
    return layout, problem


@pytest.mark.parametrize(("degree", "options"), LAYOUTS)
def test_direct_csr_rows_equal_the_coordinate_list(degree, options) -> None:
    layout, _ = _case(degree, options, seed=degree)
    want = _coo_matrix_of_rows(layout)
    got = layout.A
    assert got.shape == want.shape and got.indices.dtype == want.indices.dtype
    np.testing.assert_array_equal(got.indptr, want.indptr)
    np.testing.assert_array_equal(got.indices, want.indices)  # explicit zeros kept alike
    np.testing.assert_allclose(got.data, want.data, rtol=1e-14, atol=0)
    assert got.has_canonical_format
    # the row scales from the formulas: 1 / max |A_i|, row by row
    dense = np.abs(got.toarray()).max(axis=1)
    np.testing.assert_array_equal(layout.row_scale, 1.0 / dense)
    # each row's first segment and whether it reaches the next (the banded order's keys)
    first = want.indices[want.indptr[:-1]] // (degree + 1)
    last = want.indices[want.indptr[1:] - 1] // (degree + 1)
    np.testing.assert_array_equal(layout._row_key, 2 * first + (last != first))


@pytest.mark.parametrize(("degree", "options"), LAYOUTS)
def test_right_hand_side_vectors_and_cost_equal_the_sparse_products(degree, options) -> None:
    layout, problem = _case(degree, options, seed=10 + degree)
    traj = problem.trajectory
    # v = T − α(t_j) by evaluating the trajectory
    want_v = problem.targets - traj(layout.target_times)
    np.testing.assert_allclose(problem.vectors, want_v, rtol=0, atol=1e-14 * np.abs(want_v).max())
    # H = −C Q on the joint rows, the targets' v on theirs
    rhs = problem.equality_rhs()
    q = traj.control_points.reshape(-1, 2)
    want_h = -(layout.A[layout.structural] @ q)
    got_h = rhs[layout.structural]
    np.testing.assert_allclose(got_h, want_h, rtol=0, atol=1e-12 * np.abs(q).max())
    tb = layout.block("target")
    np.testing.assert_array_equal(rhs[tb.start : tb.stop], problem.vectors[layout.hard_index])
    # the cost from the segment blocks and from the assembled block-diagonal Gram matrix
    eps = np.random.default_rng(degree).normal(size=traj.control_points.shape)
    flat = eps.reshape(-1, 2)
    gram = block_diagonal(layout.cost_blocks)
    want = float(np.sum(flat * (gram @ flat)))
    soft = layout.soft_index
    if soft.size:
        miss = layout.J[soft] @ flat - problem.vectors[soft]
        want += float(np.sum(layout.target_weights[soft] * np.sum(miss**2, axis=1)))
    assert problem.cost(eps) == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize(("degree", "options"), LAYOUTS)
def test_segment_cost_blocks_are_the_cost_matrix(degree, options) -> None:
    """``M`` (Gram, smoothness, extra cost and the soft targets' ``J_sᵀ W J_s``) is block
    diagonal; its blocks, built segment by segment, equal the assembled sparse matrix."""
    layout, _ = _case(degree, options, seed=20 + degree)
    want = layout.cost_matrix.toarray()
    got = block_diagonal(layout.segment_cost_blocks).toarray()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())


@pytest.mark.parametrize("degree", [1, 2, 3, 5, 8])
def test_target_basis_equals_the_bernstein_basis(degree) -> None:
    from btd_qp.bernstein import bernstein_basis
    from btd_qp.problem import _bernstein_columns

    u = np.r_[0.0, 1.0, np.random.default_rng(degree).uniform(size=200), 1e-12, 1 - 1e-12]
    want = bernstein_basis(degree, u)
    got = _bernstein_columns(degree, u)
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=0)
    np.testing.assert_allclose(got.sum(axis=1), 1.0, rtol=1e-14)  # a partition of unity


numba_only = pytest.mark.skipif(
    not __import__("btd_qp._accel", fromlist=["installed"]).installed(),
    reason="numba (btd-qp[fast]) missing",
)


@numba_only
@pytest.mark.parametrize("options", [{}, {"continuity": "parametric"}, {"smoothness": {1: 0.5}}])
def test_fused_compiled_solve_and_check_equal_the_separate_ones(monkeypatch, options) -> None:
    """The square shortcut solved and checked in one compiled call: the same point as the
    LAPACK path, the same residuals as the numpy check of that point, and per row the
    unscaled residuals ``|A ε − rhs|`` that the result reports."""
    from btd_qp import PiecewiseBezier, _accel
    from btd_qp.kkt import KKTSystem

    k = 200
    rng = np.random.default_rng(3)
    traj = PiecewiseBezier.line([0.0, 0.0], [float(k), 0.0], 0.0, float(k), k=k)
    times = np.r_[0.0, np.arange(1, k - 1) + 0.5, float(k)]
    prob = DeformationProblem(traj, times, traj(times) + rng.normal(size=(k, 2)), **options)
    monkeypatch.setenv(_accel.ENV, "numpy")
    slow = KKTSystem(prob.layout)
    monkeypatch.setenv(_accel.ENV, "numba")
    fast = KKTSystem(prob.layout)
    assert fast.method == "banded LU of A" and fast._nb is not None
    top, bottom = prob.cost_linear(), prob.equality_rhs()
    x, acc, raw, cost = fast._solve_square_compiled(prob, top, bottom)
    want = slow.solve_scaled(top, bottom)
    assert np.abs(x - want).max() <= 1e-12 * np.abs(want).max()
    rhs = slow.scaled_rhs(top, bottom)
    scale = slow.data_scale(prob, bottom)
    ref = slow.accuracy(x, rhs, data_scale=scale)  # numpy residuals of the same point
    for got, exp in ((acc.primal, ref.primal), (acc.dual, ref.dual)):
        assert abs(got - exp) <= 1e-12 * exp + 1e-300
    np.testing.assert_array_equal(acc.rows, ref.rows)
    eps = x[: prob.layout.n_control]
    unscaled = np.abs(prob.layout.A @ eps - bottom).max(axis=1)
    np.testing.assert_allclose(raw, unscaled, rtol=0, atol=1e-12 * np.abs(bottom).max())
    assert prob.layout.residuals_by_family(raw) == pytest.approx(prob.residuals(eps), abs=1e-12)
    # no soft targets: the cost summed on the way is the problem's, to the last bit, and
    # εᵀMε with the sparse M to 1e-12
    assert cost == prob.cost(eps.reshape(k, 3, 2))
    gram = block_diagonal(prob.layout.cost_blocks)
    direct = sum(float(eps[:, c] @ (gram @ eps[:, c])) for c in range(2))
    assert abs(cost - direct) <= 1e-12 * direct
    # a perturbed point: large residuals, found alike
    bent = x * (1.0 + 1e-6 * rng.normal(size=x.shape))
    a_f, a_s = (
        fast.accuracy(bent, rhs, data_scale=scale),
        slow.accuracy(bent, rhs, data_scale=scale),
    )
    assert a_f.primal == pytest.approx(a_s.primal, rel=1e-12) and a_f.primal > 1e-9


@numba_only
def test_deform_reports_the_residuals_the_compiled_check_measured(monkeypatch) -> None:
    from btd_qp import PiecewiseBezier, _accel, deform

    k = 120
    traj = PiecewiseBezier.line([0.0, 0.0], [float(k), 1.0], 0.0, float(k), k=k)
    times = np.r_[0.0, np.arange(1, k - 1) + 0.5, float(k)]
    targets = traj(times) + np.random.default_rng(8).normal(size=(k, 2))
    results = {}
    for mode in ("numpy", "numba"):
        monkeypatch.setenv(_accel.ENV, mode)
        results[mode] = deform(traj, times, targets)
    got, want = results["numba"], results["numpy"]
    assert "residual_rows" not in got.info and got.residuals.keys() == want.residuals.keys()
    assert got.residuals == pytest.approx(want.residuals, abs=1e-12 * np.abs(targets).max())
    assert got.multipliers == pytest.approx(want.multipliers, rel=1e-9, abs=1e-9)
    moved = got.trajectory(times)
    assert np.abs(moved - targets).max() <= 1e-9 * np.abs(targets).max()


@pytest.mark.parametrize("mode", ["numpy", pytest.param("numba", marks=numba_only)])
@pytest.mark.parametrize(
    ("k", "options", "every"),
    [
        (120, {}, 1),  # square: the banded LU of A
        (120, {"soft_weight": 3.0}, 1),
        (90, {"smoothness": {1: 0.5}}, 2),  # freedom: the banded LU of D
        (6, {}, 1),  # small: the dense inverse
    ],
)
def test_residuals_and_cost_reported_are_the_problems_own(monkeypatch, mode, k, options, every):
    """What the check measured on the way (the constraint rows' residuals, and the cost where
    the compiled check sums it) is reported as is: the result's residuals and cost are, to
    the last bit, what the problem computes from the result's displacements."""
    from btd_qp import PiecewiseBezier, _accel, deform

    monkeypatch.setenv(_accel.ENV, mode)
    traj = PiecewiseBezier.line([0.0, 0.0], [float(k), 1.0], 0.0, float(k), k=k)
    times = (np.r_[0.0, np.arange(1, k - 1) + 0.5, float(k)])[::every]
    targets = traj(times) + np.random.default_rng(k).normal(size=(times.size, 2))
    result = deform(traj, times, targets, **options)
    eps = result.displacements
    own = result.problem.residuals(eps)
    assert {name: result.residuals[name] for name in own} == own  # (soft targets: one more)
    assert result.cost == result.problem.cost(eps)
