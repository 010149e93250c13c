"""Smoothness-aware deformation: the hodograph-Gram cost, pin_end and the held start state.

The cost ``w ∫ ||Δ^(r)||² dt`` is checked against Gauss–Legendre quadrature; the closed form
carrying it against independent QP solvers; the operator against ``deform(kkt)``; the held
start state and the pinned end against the deformed curve's own control points.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from btd_qp import (
    DeformationLayout,
    DeformationOperator,
    DeformationProblem,
    PiecewiseBezier,
    available_methods,
    deform,
)
from btd_qp.backends import solver_class
from btd_qp.bernstein import hodograph_gram
from btd_qp.compiled import CompiledDeformation
from btd_qp.constraints import SmoothnessCost, SoftTargets, VelocityBound
from btd_qp.examples import polynomial_path, smoothness_example
from btd_qp.exceptions import ConfigurationError, InvalidInputError, SingularLayoutError
from btd_qp.qp import build_program
from btd_qp.solve import TOLERANCES

from .conftest import random_curve


def quadrature_energy(traj: PiecewiseBezier, order: int, nodes: int = 40) -> float:
    """∫ ||α^(r)||² dt by Gauss–Legendre per segment (exact for these polynomial degrees)."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    total = 0.0
    der = traj.derivative(order)
    for lo, hi in zip(traj.breakpoints[:-1], traj.breakpoints[1:], strict=True):
        t = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)
        t = np.clip(t, lo, np.nextafter(hi, lo))  # stay inside this segment
        total += 0.5 * (hi - lo) * float(w @ np.sum(der(t) ** 2, axis=1))
    return total


def random_displaced(rng, k=5, degree=5):
    traj = random_curve(rng, k, degree)
    eps = rng.normal(size=traj.control_points.shape)
    return traj, eps


@pytest.mark.parametrize("order", [0, 1, 2, 3, 5])
def test_hodograph_gram_equals_quadrature(rng, order) -> None:
    traj, eps = random_displaced(rng)
    delta = traj.with_control_points(eps)
    exact = delta.derivative_energy(order)
    assert exact == pytest.approx(quadrature_energy(delta, order), rel=1e-11)
    # the matrix itself on one segment of duration h: h^(1-2r) scaling
    h = 0.37
    one = PiecewiseBezier(eps[:1], [0.0, h])
    s = hodograph_gram(5, order, h)
    val = float(np.einsum("id,ij,jd->", eps[0], s, eps[0]))
    assert val == pytest.approx(quadrature_energy(one, order), rel=1e-11)
    assert np.linalg.eigvalsh(s).min() >= -1e-12 * np.abs(s).max()


def test_layout_cost_is_the_minimal_change_plus_the_smoothness_terms(rng) -> None:
    traj, eps = random_displaced(rng)
    times = np.linspace(traj.t0 + 0.1, traj.tf - 0.1, 4)
    weights = {2: 0.3, 3: 0.05}
    prob = DeformationProblem(traj, times, traj(times), smoothness=weights, fix_end_velocity=False)
    delta = traj.with_control_points(eps)
    want = quadrature_energy(delta, 0) + sum(
        w * quadrature_energy(delta, r) for r, w in weights.items()
    )
    assert prob.cost(eps) == pytest.approx(want, rel=1e-11)
    plugin = SmoothnessCost(order=2, weight=0.3)
    assert plugin.value(traj.with_control_points(traj.control_points + eps), traj) == (
        pytest.approx(0.3 * quadrature_energy(delta, 2), rel=1e-11)
    )


def freedom_problem(rng):
    traj = random_curve(rng, 6, 5)
    times = np.array([1.0, 2.3, 4.1, 5.0])
    times = times[times < traj.tf]
    targets = traj(times) + rng.normal(size=(times.size, 2))
    return traj, times, targets


QP_METHODS = ["cvxpy:CLARABEL", "cvxpy:OSQP"] + [
    m for m in available_methods() if m.startswith("qpsolvers:")
]


@pytest.mark.parametrize("method", QP_METHODS)
@pytest.mark.parametrize("how", ["plugin", "option", "hard"])
def test_closed_form_with_smoothness_equals_qp_solvers(rng, method, how) -> None:
    if method not in available_methods():
        pytest.skip(f"{method} is not installed")
    traj, times, targets = freedom_problem(rng)
    if how == "plugin":
        kw = {"constraints": [SmoothnessCost(order=2, weight=0.5), SoftTargets(2.0)]}
    elif how == "option":
        kw = {"smoothness": {2: 0.5}, "soft_weight": 2.0}
    else:  # hard targets, jerk and acceleration
        kw = {"smoothness": {2: 0.5, 3: 0.1}}
    ref = deform(traj, times, targets, **kw)
    plain = deform(traj, times, targets, soft_weight=2.0 if how != "hard" else None)
    res = deform(traj, times, targets, method=method, **kw)
    scale = max(1.0, np.abs(ref.displacements).max())
    tol = TOLERANCES[solver_class(method)]
    assert np.abs(res.displacements - ref.displacements).max() / scale <= tol
    assert res.cost == pytest.approx(ref.cost, rel=10 * tol, abs=10 * tol)
    # the term matters: without it the answer differs by far more than the tolerance
    assert np.abs(plain.displacements - ref.displacements).max() / scale > 100 * tol


def test_the_closed_form_is_the_minimiser(rng) -> None:
    """Any feasible perturbation (null space of A) raises the cost, to second order only."""
    traj, times, targets = freedom_problem(rng)
    res = deform(traj, times, targets, smoothness={2: 0.5, 3: 0.1}, pin_end=True, hold_start=2)
    lay = res.problem.layout
    null = np.linalg.svd(lay.A.toarray())[2][lay.n_rows :].T  # (N, N − rows)
    base = res.cost
    for _ in range(5):
        step = null @ rng.normal(size=(null.shape[1], 2)) * 1e-3
        moved = res.problem.cost(res.displacements + step.reshape(res.displacements.shape))
        assert moved > base
        assert moved - base < 1e-4 * max(1.0, base)


def test_operator_equals_deform_with_every_new_option(rng) -> None:
    traj, times, targets = freedom_problem(rng)
    opts = {"smoothness": {2: 0.5}, "pin_end": True, "hold_start": 2, "soft_weight": 50.0}
    state = np.array([[0.1, -0.2], [0.5, 0.3], [-1.0, 2.0]]) + traj.derivative(0)(traj.t0)
    ref = deform(traj, times, targets, start_state=state, **opts).trajectory
    op = DeformationOperator(traj.breakpoints, times, 5, **opts)
    got = op.deform(traj, targets, start_state=state)
    np.testing.assert_allclose(got.control_points, ref.control_points, atol=1e-10)
    # apply() takes the change of the start state, batched like the vectors
    own = np.array([traj.derivative(j)(traj.t0) for j in range(3)])
    change = state - own
    vectors = targets - traj(times)
    eps = op.apply(vectors, start_change=change)
    np.testing.assert_allclose(traj.control_points + eps, ref.control_points, atol=1e-10)
    batch = op.apply(np.stack([vectors, 2 * vectors]), start_change=np.stack([change, change]))
    np.testing.assert_allclose(batch[0], eps, atol=1e-13)
    np.testing.assert_allclose(batch[1], op.apply(2 * vectors, start_change=change), atol=1e-13)


@pytest.mark.parametrize("degree", [3, 5])
def test_pin_end_keeps_the_end_position(rng, degree) -> None:
    traj = random_curve(rng, 5, degree)
    times = np.linspace(traj.t0, traj.tf, 7)[1:-1]
    targets = traj(times) + rng.normal(size=(5, 2))
    res = deform(traj, times, targets, pin_end=True)
    np.testing.assert_allclose(res.trajectory(traj.tf), traj(traj.tf), atol=1e-9)
    np.testing.assert_allclose(res.trajectory(times), targets, atol=1e-9)
    free = deform(traj, times, targets)
    assert np.linalg.norm(free.trajectory(traj.tf) - traj(traj.tf)) > 1e-3  # it did move
    with pytest.raises(SingularLayoutError, match="pin_end"):
        deform(traj, [1.0, traj.tf], traj([1.0, traj.tf]), pin_end=True)


@pytest.mark.parametrize("degree", [3, 4, 7])
def test_held_start_state_is_the_given_one(rng, degree) -> None:
    """Position, velocity and acceleration at t0 from the deformed control points."""
    traj = random_curve(rng, 5, degree)
    times = np.linspace(traj.t0, traj.tf, 6)[1:]
    targets = traj(times) + rng.normal(size=(5, 2))
    state = rng.normal(size=(3, 2)) * [[1.0], [2.0], [5.0]]
    res = deform(traj, times, targets, hold_start=2, start_state=state)
    cp = res.trajectory.control_points[0]
    h = res.trajectory.durations[0]
    n = degree
    measured = np.array(
        [cp[0], n / h * (cp[1] - cp[0]), n * (n - 1) / h**2 * (cp[2] - 2 * cp[1] + cp[0])]
    )
    np.testing.assert_allclose(measured, state, rtol=0, atol=1e-9 * np.abs(state).max())
    np.testing.assert_allclose(res.trajectory(times), targets, atol=1e-9)
    # default: the reference's own start state
    own = deform(traj, times, targets, hold_start=2).trajectory
    for j in range(3):
        np.testing.assert_allclose(
            own.derivative(j).control_points[0, 0],
            traj.derivative(j).control_points[0, 0],
            atol=1e-9 * max(1.0, np.abs(traj.derivative(j).control_points).max()),
        )


def test_held_start_state_through_a_qp_backend(rng) -> None:
    traj = random_curve(rng, 5, 4)
    times = np.linspace(traj.t0, traj.tf, 6)[1:-1]
    targets = traj(times) + rng.normal(size=(4, 2))
    state = rng.normal(size=(3, 2))
    opts = {"hold_start": 2, "start_state": state, "pin_end": True}
    ref = deform(traj, times, targets, **opts)
    res = deform(traj, times, targets, method="cvxpy:CLARABEL", **opts)
    scale = max(1.0, np.abs(ref.displacements).max())
    assert np.abs(res.displacements - ref.displacements).max() / scale <= 1e-6


def test_singular_start_state_layouts_name_the_cause(fig3_trajectory) -> None:
    traj = fig3_trajectory
    times = traj.fig3_target_times()
    with pytest.raises(SingularLayoutError, match="hold_start=2 and target 0"):
        deform(traj, times, traj(times), hold_start=2)
    # the square degree-2 layout without its start target: 4 conditions on 3 control points
    mids = 0.5 * (traj.breakpoints[:-1] + traj.breakpoints[1:])
    with pytest.raises(SingularLayoutError, match=r"segment 0 .*hold_start=2 \(3 rows\)") as info:
        deform(traj, mids, traj(mids), hold_start=2)
    assert "hold_start=2 (3 rows)" in info.value.offending
    with pytest.raises(ConfigurationError, match="exceeds the degree"):
        DeformationLayout(traj.breakpoints, mids, 2, hold_start=3)
    with pytest.raises(ConfigurationError, match="order 3 on segments of degree 2"):
        DeformationLayout(traj.breakpoints, mids, 2, smoothness={3: 1.0})


def test_held_acceleration_on_the_paper_layout_needs_room(fig3_trajectory) -> None:
    """docs/design.md, fact 9: degree 2 has no room for a held acceleration; degree 3 has."""
    traj = fig3_trajectory
    times = traj.fig3_target_times()[1:]  # no target at the start (hold_start pins it)
    targets = traj(times) + np.array([0.0, 0.5])
    # 3 held rows + 2(k−1) joint rows + (k−1) targets + 1 end velocity = 3k + 1 rows on 3k
    with pytest.raises(SingularLayoutError, match="over-determined"):
        deform(traj, times, targets, hold_start=2)
    released = deform(traj, times, targets, hold_start=2, fix_end_velocity="start")
    # segment 0 is fixed entirely by its three held rows: it does not move
    np.testing.assert_allclose(released.displacements[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(released.trajectory(times), targets, atol=1e-9)
    cubic = traj.elevate(3)
    state = np.array([traj(traj.t0), [0.4, 0.1], [0.0, 0.3]])
    res = deform(cubic, times, targets, hold_start=2, start_state=state)
    np.testing.assert_allclose(res.trajectory(times), targets, atol=1e-9)
    for j in range(3):
        got = res.trajectory.derivative(j).control_points[0, 0]
        np.testing.assert_allclose(got, state[j], atol=1e-9)
    assert np.abs(res.displacements[0]).max() > 1e-3  # the cubic's segment 0 did move


def test_start_state_is_validated(rng) -> None:
    traj = random_curve(rng, 4, 3)
    times = [1.0]
    with pytest.raises(ConfigurationError, match="needs the layout option hold_start"):
        deform(traj, times, traj(times), start_state=np.zeros((3, 2)))
    with pytest.raises(InvalidInputError, match=r"start_state must have shape \(3, 2\)"):
        deform(traj, times, traj(times), hold_start=2, start_state=np.zeros((2, 2)))
    op = DeformationOperator(traj.breakpoints, times, 3, hold_start=1)
    with pytest.raises(InvalidInputError, match="start_change"):
        op.apply(np.zeros((1, 2)), start_change=np.zeros((3, 2)))
    with pytest.raises(ConfigurationError, match="hold_start"):
        DeformationOperator(traj.breakpoints, times, 3).apply(
            np.zeros((1, 2)), start_change=np.zeros((1, 2))
        )


def test_results_do_not_depend_on_the_time_unit(rng) -> None:
    """Time ×a, weight ×a^(2r): the same deformation (docs/design.md, fact 5)."""
    traj, times, targets = freedom_problem(rng)
    base = deform(traj, times, targets, smoothness={2: 0.5, 3: 0.2}).displacements
    for a in (1e-3, 1e3):
        slow = PiecewiseBezier(traj.control_points, traj.breakpoints * a)
        res = deform(slow, times * a, targets, smoothness={2: 0.5 * a**4, 3: 0.2 * a**6})
        np.testing.assert_allclose(res.displacements, base, atol=1e-8 * np.abs(base).max())


def test_compiled_resolve_carries_the_smoothness_cost(rng) -> None:
    traj, times, targets = freedom_problem(rng)
    cons = [SmoothnessCost(order=2, weight=0.5), SoftTargets(20.0)]
    ref = deform(traj, times, targets, constraints=cons)
    comp = CompiledDeformation(traj, times, cons)
    res = comp.solve(traj, targets)
    assert np.abs(res.displacements - ref.displacements).max() <= 1e-6 * max(
        1.0, np.abs(ref.displacements).max()
    )
    assert res.cost == pytest.approx(ref.cost, rel=1e-5)
    # with an inequality as well: the compiled path and deform() on the same backend agree
    bounded = [*cons, VelocityBound(5.0, norm="inf")]
    a = CompiledDeformation(traj, times, bounded).solve(traj, targets)
    b = deform(traj, times, targets, "cvxpy:CLARABEL", bounded)
    assert np.abs(a.displacements - b.displacements).max() <= 1e-5 * max(
        1.0, np.abs(b.displacements).max()
    )


def test_a_layout_without_the_cost_is_refused_by_the_plugin(rng) -> None:
    traj, times, targets = freedom_problem(rng)
    prob = DeformationProblem(traj, times, targets)
    with pytest.raises(ConfigurationError, match="carries smoothness weight 0"):
        build_program(prob, [SmoothnessCost(2, 0.5)])
    lay = prob.layout.with_plugins([SmoothnessCost(2, 0.5)])
    assert lay.options.smoothness == ((2, 0.5),)
    build_program(DeformationProblem(traj, times, targets, layout=lay), [SmoothnessCost(2, 0.5)])


def test_plugin_is_validated_and_registered() -> None:
    with pytest.raises(InvalidInputError):
        SmoothnessCost(order=0)
    with pytest.raises(InvalidInputError):
        SmoothnessCost(order=2, weight=-1.0)
    text = (Path(__file__).parents[1] / "pyproject.toml").read_text()
    assert re.search(r'^smoothness = "btd_qp\.constraints:SmoothnessCost"$', text, flags=re.M)


# ---------------------------------------------------------------- the degree-7 example
def test_polynomial_path_is_the_interpolating_polynomial(rng) -> None:
    """Against numpy's own interpolant, derivatives included, and validated."""
    times = np.sort(rng.uniform(0.0, 10.0, 5))
    waypoints = rng.normal(size=(5, 3))
    path = polynomial_path(waypoints, times, degree=6)
    fit = [np.polynomial.Polynomial.fit(times, waypoints[:, c], 4) for c in range(3)]
    t = np.linspace(times[0], times[-1], 301)
    for order in (0, 1, 2):
        want = np.stack([f.deriv(order)(t) if order else f(t) for f in fit], axis=1)
        got = path.derivative(order)(t) if order else path(t)
        np.testing.assert_allclose(got, want, atol=1e-8 * max(1.0, np.abs(want).max()))
    with pytest.raises(InvalidInputError, match="degree 3 cannot hold"):
        polynomial_path(waypoints, times, degree=3)
    with pytest.raises(InvalidInputError, match="strictly increasing"):
        polynomial_path(waypoints, times[::-1])
    with pytest.raises(InvalidInputError, match="as many times"):
        polynomial_path(waypoints, times[:4])


def peak_acceleration(traj: PiecewiseBezier) -> float:
    t = np.linspace(traj.t0, traj.tf, 8001)
    return float(np.linalg.norm(traj.derivative(2)(t), axis=1).max())


def test_degree_seven_example_stays_smooth_with_smoothness_cost() -> None:
    ex = smoothness_example()
    path, times, targets = ex.trajectory, ex.target_times, ex.targets
    assert (path.k, path.degree) == (4, 7)
    waypoints = np.array([[0.0, 0.0], [1.0, 0.6], [2.0, 0.8], [3.0, 0.5], [4.0, 0.0]])
    np.testing.assert_allclose(path(np.arange(5.0)), waypoints, atol=1e-12)
    assert np.abs(path.joint_jumps(3)).max() < 1e-9  # smooth across the joints
    np.testing.assert_allclose(np.linalg.norm(ex.vectors, axis=1), 0.5, rtol=1e-12)
    original = peak_acceleration(path)
    spiky = deform(path, times, targets).trajectory
    smooth = deform(path, times, targets, constraints=[SmoothnessCost(order=2, weight=1.0)])
    np.testing.assert_allclose(smooth.trajectory(times), targets, atol=1e-9)
    np.testing.assert_allclose(spiky(times), targets, atol=1e-9)
    # measured: original 0.546 m/s², minimal change 179.5 m/s² (the spike of issue 10),
    # with SmoothnessCost(order=2, weight=1) 0.752 m/s²
    assert peak_acceleration(spiky) > 10 * original
    assert peak_acceleration(smooth.trajectory) <= 2 * original
    # with both ends kept (measured: 177.8 m/s² without, 1.39 m/s² with the cost)
    ends = [path.t0, path.tf]
    pins = {"pin_start": True, "pin_end": True}
    pinned = deform(path, times, targets, constraints=[SmoothnessCost(2, 1.0)], **pins)
    np.testing.assert_allclose(pinned.trajectory(ends), path(ends), atol=1e-9)
    assert peak_acceleration(deform(path, times, targets, **pins).trajectory) > 10 * original
    assert peak_acceleration(pinned.trajectory) <= 3 * original
