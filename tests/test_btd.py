"""The BTD problem solved in closed form: identities of the math and the paper's layout."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import given, settings
from hypothesis import strategies as st

from btd_qp import DeformationProblem, PiecewiseBezier, deform, kkt_blocks
from btd_qp.bernstein import bernstein_gram

from .conftest import random_curve


def _velocity_jumps_in_time(traj: PiecewiseBezier) -> np.ndarray:
    """Right minus left velocity at every joint, from the control points (independent)."""
    n = traj.degree
    cp, h = traj.control_points, traj.durations
    left = n / h[:-1, None] * (cp[:-1, -1] - cp[:-1, -2])
    right = n / h[1:, None] * (cp[1:, 1] - cp[1:, 0])
    return right - left


def _fig3_field(times: np.ndarray) -> np.ndarray:
    """Repulsive-like vectors, zero at the start (current instant)."""
    v = np.c_[0.1 * np.sin(times), 1.5 * np.exp(-((times - 7) ** 2) / 8)]
    v[0] = 0.0
    return v


def test_fig3_layout_is_square_with_q_equal_6k(fig3_trajectory: PiecewiseBezier) -> None:
    traj = fig3_trajectory
    times = traj.fig3_target_times()
    prob = DeformationProblem(traj, times, traj(times) + _fig3_field(times))
    blocks = kkt_blocks(prob)
    k = traj.k
    assert blocks["D"].shape == (6 * k, 6 * k)  # the paper's q for n = 2, one target each
    assert prob.layout.A.shape == (3 * k, 3 * k)  # square A: constraints alone fix ε
    # D11 = 2M with the Gram blocks h/30 [[6,3,1],[3,4,3],[1,3,6]]
    for seg, h in enumerate(traj.durations):
        blk = blocks["D11"][3 * seg : 3 * seg + 3, 3 * seg : 3 * seg + 3]
        np.testing.assert_allclose(blk, 2 * h / 30 * np.array([[6, 3, 1], [3, 4, 3], [1, 3, 6]]))
    assert np.linalg.matrix_rank(blocks["D"]) == 6 * k


def test_fig3_deformation_reproduced(fig3_trajectory: PiecewiseBezier) -> None:
    traj = fig3_trajectory
    times = traj.fig3_target_times()
    targets = traj(times) + _fig3_field(times)
    res = deform(traj, times, targets)
    out = res.trajectory
    np.testing.assert_allclose(out(times), targets, atol=1e-9)  # through every target
    np.testing.assert_allclose(out(0.0), traj(0.0), atol=1e-12)  # start kept (zero vector)
    np.testing.assert_allclose(out.derivative()(0.0), traj.derivative()(0.0), atol=1e-9)
    np.testing.assert_allclose(out.derivative()(14.0), traj.derivative()(14.0), atol=1e-9)
    assert np.abs(out.joint_jumps(0)).max() < 1e-9
    assert np.abs(_velocity_jumps_in_time(out)).max() < 1e-9
    # the bulge follows the field: largest lateral offset near t = 7 s
    ts, pts = out.sample(1401)
    assert abs(ts[np.argmax(pts[:, 1])] - 7.0) < 1.0


def test_kkt_solution_satisfies_D_X_equals_b(fig3_trajectory: PiecewiseBezier) -> None:
    traj = fig3_trajectory
    times = traj.fig3_target_times()
    prob = DeformationProblem(traj, times, traj(times) + _fig3_field(times))
    res = deform(traj, times, prob.targets)
    blocks = kkt_blocks(prob)
    X = np.concatenate([res.displacements.reshape(-1, 2), res.multipliers])
    np.testing.assert_allclose(blocks["D"] @ X, blocks["b"], atol=1e-9)
    # and agrees with a dense solve of the unscaled paper system
    np.testing.assert_allclose(np.linalg.solve(blocks["D"], blocks["b"]), X, atol=1e-8)


def test_zero_field_gives_zero_deformation(rng: np.random.Generator) -> None:
    for degree in (2, 3, 4):
        traj = random_curve(rng, 6, degree)
        times = np.linspace(traj.t0, traj.tf, 5)
        res = deform(traj, times, traj(times))
        assert np.abs(res.displacements).max() < 1e-10
        assert res.cost == pytest.approx(0.0, abs=1e-18)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), a=st.floats(-3, 3), b=st.floats(-3, 3))
def test_deformation_is_linear_in_the_field(seed: int, a: float, b: float) -> None:
    rng = np.random.default_rng(seed)
    traj = random_curve(rng, 5, 3)
    times = np.sort(rng.uniform(traj.t0, traj.tf, 4))
    times[0] = traj.t0
    v1, v2 = rng.normal(size=(2, 4, 2))
    base = traj(times)
    e1 = deform(traj, times, base + v1).displacements
    e2 = deform(traj, times, base + v2).displacements
    e12 = deform(traj, times, base + a * v1 + b * v2).displacements
    np.testing.assert_allclose(e12, a * e1 + b * e2, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), degree=st.integers(3, 5), n_targets=st.integers(1, 4))
def test_closed_form_is_the_minimum_with_freedom(seed: int, degree: int, n_targets: int) -> None:
    """With fewer conditions than unknowns, no feasible perturbation lowers the cost."""
    rng = np.random.default_rng(seed)
    traj = random_curve(rng, 4, degree)
    times = np.sort(rng.uniform(traj.t0 + 0.05, traj.tf - 0.05, n_targets))
    if n_targets > 1 and np.diff(times).min() < 0.05:
        times = np.linspace(traj.t0 + 0.05, traj.tf - 0.05, n_targets)
    targets = traj(times) + rng.normal(size=(n_targets, 2))
    res = deform(traj, times, targets)
    prob = res.problem
    null = sla.null_space(prob.layout.A.toarray())
    assert null.shape[1] > 0  # the regime with freedom
    for _ in range(10):
        delta = null @ rng.normal(size=(null.shape[1], 2)) * rng.uniform(1e-3, 1.0)
        perturbed = res.displacements + delta.reshape(res.displacements.shape)
        assert max(prob.residuals(perturbed).values()) < 1e-8  # still feasible
        assert prob.cost(perturbed) >= res.cost - 1e-10


def test_cost_equals_integral_of_squared_change(rng: np.random.Generator) -> None:
    traj = random_curve(rng, 4, 3)
    times = np.array([traj.t0, 0.5 * (traj.t0 + traj.tf)])
    res = deform(traj, times, traj(times) + np.array([[0, 0], [1.0, -0.5]]))
    ts = np.linspace(traj.t0, traj.tf, 40001)
    diff = np.sum((res.trajectory(ts) - traj(ts)) ** 2, axis=1)
    integral = np.trapezoid(diff, ts)
    assert res.cost == pytest.approx(integral, rel=1e-6)


def test_discontinuous_original_is_repaired(rng: np.random.Generator) -> None:
    cp = rng.normal(size=(5, 4, 2))  # random segments, neither C0 nor C1
    traj = PiecewiseBezier(cp, np.cumsum(np.r_[0.0, rng.uniform(0.5, 2, 5)]))
    assert np.abs(traj.joint_jumps(0)).max() > 0.1
    times = np.array([traj.t0, traj.tf])
    res = deform(traj, times, traj(times))
    assert np.abs(res.trajectory.joint_jumps(0)).max() < 1e-9
    assert np.abs(_velocity_jumps_in_time(res.trajectory)).max() < 1e-9


def test_parametric_option_is_the_papers_formula(fig3_trajectory: PiecewiseBezier) -> None:
    traj = fig3_trajectory
    rng = np.random.default_rng(3)
    cp = traj.control_points + rng.normal(scale=0.2, size=traj.control_points.shape)
    broken = PiecewiseBezier(cp, traj.breakpoints)
    times = traj.fig3_target_times()
    prob = DeformationProblem(broken, times, broken(times), continuity="parametric")
    H = kkt_blocks(prob)["H"]
    n = 2
    for joint in range(traj.k - 1):
        prev, cur = cp[joint], cp[joint + 1]
        h0 = cur[0] - prev[n]  # H_0 = Q_0^(l) - Q_n^(l-1)
        h1 = n * (prev[n - 1] - prev[n]) + n * (cur[1] - cur[0])  # the paper's H_1
        np.testing.assert_allclose(H[2 * joint], h0, atol=1e-14)
        np.testing.assert_allclose(H[2 * joint + 1], h1, atol=1e-14)


def test_parametric_equals_time_continuity_for_equal_durations(rng: np.random.Generator) -> None:
    traj = PiecewiseBezier.line([0.0, 0.0], [10.0, 2.0], 0.0, 10.0, k=5)
    times = np.array([0.0, 1.5, 3.5, 5.5, 10.0])
    targets = traj(times) + np.r_[[[0, 0]], rng.normal(size=(4, 2))]
    a = deform(traj, times, targets, continuity="time").displacements
    b = deform(traj, times, targets, continuity="parametric").displacements
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_parametric_leaves_velocity_jumps_with_unequal_durations(
    fig3_trajectory: PiecewiseBezier,
) -> None:
    """docs/design.md, fact 2: the literal H₁ deforms even a zero field and breaks C1 in time."""
    traj = fig3_trajectory
    times = traj.fig3_target_times()
    lit = deform(traj, times, traj(times), continuity="parametric").trajectory
    assert np.abs(_velocity_jumps_in_time(lit)).max() > 0.05
    assert np.abs(lit.control_points - traj.control_points).max() > 1e-3
    fixed = deform(traj, times, traj(times), continuity="time").trajectory
    assert np.abs(_velocity_jumps_in_time(fixed)).max() < 1e-12


def test_results_do_not_depend_on_the_time_unit(fig3_trajectory: PiecewiseBezier) -> None:
    traj = fig3_trajectory
    times = traj.fig3_target_times()
    targets = traj(times) + _fig3_field(times)
    ref = deform(traj, times, targets).displacements
    for scale in (1e-2, 1e2, 1e4):
        slow = PiecewiseBezier(traj.control_points, traj.breakpoints * scale)
        eps = deform(slow, times * scale, targets).displacements
        np.testing.assert_allclose(eps, ref, atol=1e-9)


def test_pin_start_keeps_the_start_position(rng: np.random.Generator) -> None:
    traj = random_curve(rng, 5, 3)
    times = np.linspace(traj.t0 + 0.3, traj.tf, 4)
    targets = traj(times) + rng.normal(size=(4, 2))
    free = deform(traj, times, targets, fix_end_velocity="end")
    pinned = deform(traj, times, targets, fix_end_velocity="end", pin_start=True)
    assert np.linalg.norm(free.trajectory(traj.t0) - traj(traj.t0)) > 1e-3
    np.testing.assert_allclose(pinned.trajectory(traj.t0), traj(traj.t0), atol=1e-12)
    assert pinned.cost >= free.cost - 1e-12


def test_soft_targets_approach_hard_ones_as_weight_grows(rng: np.random.Generator) -> None:
    traj = random_curve(rng, 5, 3)
    times = np.linspace(traj.t0, traj.tf, 5)
    targets = traj(times) + rng.normal(size=(5, 2))
    hard = deform(traj, times, targets).displacements
    errors = [
        np.abs(deform(traj, times, targets, soft_weight=w).displacements - hard).max()
        for w in (1.0, 1e2, 1e4, 1e6)
    ]
    assert all(b < a for a, b in itertools.pairwise(errors))
    assert errors[-1] < 1e-4


def test_banded_factorisation_equals_dense_solve() -> None:
    """k = 300 takes the banded path (D is 1800×1800); compare with a dense solve of D."""
    k = 300
    rng = np.random.default_rng(5)
    traj = PiecewiseBezier.line([0.0, 0.0], [float(k), 0.0], 0.0, float(k), k=k)
    times = np.r_[0.0, np.arange(1, k - 1) + 0.5, float(k)]
    prob = DeformationProblem(traj, times, traj(times) + rng.normal(size=(k, 2)))
    res = deform(traj, times, prob.targets)
    assert res.info["factorisation"] == "banded LU"
    blocks = kkt_blocks(prob)
    dense = np.linalg.solve(blocks["D"], blocks["b"])[: 3 * k]
    np.testing.assert_allclose(res.displacements.reshape(-1, 2), dense, atol=1e-8)


def test_gram_matrix_used_by_the_cost(rng: np.random.Generator) -> None:
    traj = random_curve(rng, 3, 4)
    prob = DeformationProblem(traj, [traj.t0], traj([traj.t0]))
    eps = rng.normal(size=traj.control_points.shape)
    manual = sum(
        np.trace(eps[s].T @ bernstein_gram(4, h) @ eps[s]) for s, h in enumerate(traj.durations)
    )
    assert prob.cost(eps) == pytest.approx(manual, rel=1e-12)


@pytest.mark.parametrize("options", [{}, {"smoothness": {1: 0.5}}, {"soft_weight": 3.0}])
def test_square_layout_shortcut_equals_the_full_kkt_solve(options) -> None:
    """A square A (fact 1) is detected and solved as A ε = rhs, (RA)ᵀμ = cq − 2cMε; the
    answer, multipliers included, equals the banded LU of the whole D to 1e-12 relative."""
    from btd_qp.kkt import KKTSystem

    k = 300
    rng = np.random.default_rng(6)
    traj = PiecewiseBezier.line([0.0, 0.0], [float(k), 0.0], 0.0, float(k), k=k)
    times = np.r_[0.0, np.arange(1, k - 1) + 0.5, float(k)]
    prob = DeformationProblem(traj, times, traj(times) + rng.normal(size=(k, 2)), **options)
    fast = KKTSystem(prob.layout)
    square = "soft_weight" not in options  # soft targets leave A with fewer rows than ε
    assert fast.method == ("banded LU of A" if square else "banded LU of D")
    eps, lam = fast.solve(prob)
    full = KKTSystem(prob.layout, shortcut=False)
    assert full.method == "banded LU of D"
    eps_full, lam_full = full.solve(prob)
    np.testing.assert_allclose(eps, eps_full, rtol=0, atol=1e-12 * np.abs(eps_full).max())
    np.testing.assert_allclose(lam, lam_full, rtol=0, atol=1e-12 * np.abs(lam_full).max())


def test_direct_sparse_assembly_equals_the_straightforward_one(rng) -> None:
    """The CSR block-diagonal Gram and the row scales built without conversions."""
    from btd_qp.problem import block_diagonal

    blocks = rng.normal(size=(7, 4, 4))
    np.testing.assert_array_equal(block_diagonal(blocks).toarray(), sla.block_diag(*blocks))
    traj = random_curve(rng, 6, 3)
    prob = DeformationProblem(traj, [0.5, 2.0, 3.0], traj([0.5, 2.0, 3.0]), hold_start=2)
    a = prob.layout.A.toarray()
    np.testing.assert_array_equal(prob.layout.row_scale, 1.0 / np.abs(a).max(axis=1))
    struct = prob.layout.structural_rows.toarray()
    np.testing.assert_array_equal(struct, a[prob.layout.structural])


def test_kkt_matrix_from_its_blocks_equals_the_assembled_one(rng) -> None:
    from btd_qp.kkt import KKTSystem

    traj = random_curve(rng, 5, 4)
    prob = DeformationProblem(traj, [0.5, 2.0], traj([0.5, 2.0]), smoothness={2: 1.0})
    system = KKTSystem(prob.layout)
    x = rng.normal(size=(system.size, 3))
    want = system.matrix @ x
    np.testing.assert_allclose(
        system.apply_matrix(x), want, rtol=0, atol=1e-13 * np.abs(want).max()
    )
