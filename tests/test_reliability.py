"""Nothing wrong returned silently (issue 15, core part).

The closed form and the operator check their own accuracy relative to the problem's scale:
near-singular layouts are refused with the targets named, well-posed fast layouts are not, and
over random layouts (near-singular ones included) at coordinate scales 1e-8 … 1e8 every answer
that is returned holds its constraints.
"""

from __future__ import annotations

import pickle
import tracemalloc

import numpy as np
import pytest

from btd_qp import DeformationOperator, PiecewiseBezier, deform, kkt_blocks
from btd_qp.exceptions import BTDError, InvalidInputError, SingularLayoutError, SolverFailedError
from btd_qp.kkt import ACCURACY_TOL

from .conftest import random_curve

# An answer's constraints hold to this, relative to the problem's scale max(|Q|, |v|, |s|):
# the internal check is ACCURACY_TOL on rows scaled to metres, against a scale that counts the
# (n+1) terms of a joint row, hence the margin.
STATED_TOL = 1e-8


# ---------------------------------------------------------------- the audit's reproducers
def test_two_targets_three_nanoseconds_apart_are_refused() -> None:
    traj = PiecewiseBezier.line([0.0, 0.0], [3.0, 0.0], 0.0, 3.0, k=3, degree=3)
    times = np.array([1.5, 1.5 + 3e-9])
    targets = traj(times) + np.array([0.0, 1.0])
    with pytest.raises(SingularLayoutError, match=r"target 0 at t = 1\.5 s") as info:
        DeformationOperator(traj.breakpoints, times, 3)
    assert any("1.500000003" in name for name in info.value.offending)
    # the closed form solves this one system with refinement: it either refuses, naming the
    # pair, or answers with the targets hit and ε equal to a 40-digit solve of the same D
    try:
        res = deform(traj, times, targets)
    except SolverFailedError as exc:
        assert "1.500000003" in str(exc)
        return
    np.testing.assert_allclose(res.trajectory(times), targets, rtol=0, atol=1e-12)
    mpmath = pytest.importorskip("mpmath")
    mpmath.mp.dps = 40
    blocks = kkt_blocks(res.problem)
    exact = mpmath.lu_solve(mpmath.matrix(blocks["D"].tolist()), mpmath.matrix(blocks["b"][:, 1]))
    n = res.problem.layout.n_control
    want = np.array([float(exact[i]) for i in range(n)])
    got = res.displacements.reshape(-1, 2)[:, 1]
    assert np.abs(got - want).max() <= 1e-6 * np.abs(want).max()


def test_degree_eight_with_forty_targets_never_misses_silently() -> None:
    rng = np.random.default_rng(15)
    traj = PiecewiseBezier.line([0.0, 0.0], [8.0, 0.0], 0.0, 8.0, k=8, degree=8)
    served = 0
    for _ in range(40):
        times = np.sort(rng.uniform(0.0, 8.0, 40))
        targets = traj(times) + rng.normal(size=(40, 2))
        try:
            op = DeformationOperator(traj.breakpoints, times, 8)
        except SingularLayoutError as exc:
            assert exc.offending  # named
            continue
        served += 1
        miss = np.abs(op.deform(traj, targets)(times) - targets).max()
        assert miss <= STATED_TOL * max(1.0, np.abs(targets - traj(times)).max())
        assert op.accuracy <= ACCURACY_TOL
    assert served >= 10  # most layouts are fine


def test_four_targets_within_three_milliseconds_are_refused() -> None:
    rng = np.random.default_rng(3)
    traj = PiecewiseBezier.line([0.0, 0.0], [3.0, 0.0], 0.0, 3.0, k=3, degree=5)
    times = np.array([1.5, 1.501, 1.502, 1.503])
    targets = traj(times) + rng.normal(size=(4, 2))
    with pytest.raises(SingularLayoutError, match=r"target 3 at t = 1\.503 s"):
        DeformationOperator(traj.breakpoints, times, 5)
    with pytest.raises(SolverFailedError, match=r"target 3 at t = 1\.503 s"):
        deform(traj, times, targets)


def test_fast_layouts_with_soft_targets_are_not_refused() -> None:
    """1 ms segments, soft_weight=10: well conditioned once scaled (issue 15 item 7)."""
    rng = np.random.default_rng(7)
    for _ in range(60):
        k, n = int(rng.integers(2, 10)), int(rng.integers(2, 6))
        base = random_curve(rng, k, n)
        traj = PiecewiseBezier(
            base.control_points * rng.uniform(0.1, 10.0),
            (base.breakpoints - base.t0) * 1e-3 / base.durations.mean(),
        )
        m = int(rng.integers(1, k + 1))
        times = np.sort(rng.uniform(traj.t0, traj.tf, m))
        targets = traj(times) + rng.normal(size=(m, 2))
        res = deform(traj, times, targets, soft_weight=10.0)
        op = DeformationOperator(traj.breakpoints, times, n, soft_weight=10.0)
        np.testing.assert_allclose(
            op.deform(traj, targets).control_points,
            res.trajectory.control_points,
            rtol=0,
            atol=1e-9 * np.abs(res.trajectory.control_points).max(),
        )


# ---------------------------------------------------------------- property test
def _random_case(rng: np.random.Generator, scale: float):
    k, n = int(rng.integers(1, 6)), int(rng.integers(2, 7))
    unit = 10.0 ** rng.uniform(-3, 3)
    base = random_curve(rng, max(k, 2), n)
    traj = PiecewiseBezier(base.control_points * scale, base.breakpoints * unit)
    k = traj.k
    m = int(rng.integers(0, 2 * k + 1))
    times = rng.uniform(traj.t0, traj.tf, m)
    if m >= 2 and rng.random() < 0.5:  # a nearly coincident pair
        times[1] = min(times[0] + 10.0 ** rng.uniform(-13, -3) * unit, traj.tf)
    if m >= 1 and rng.random() < 0.2:
        times[0] = traj.t0
    opts: dict = {}
    if rng.random() < 0.3:
        opts["soft_weight"] = float(10.0 ** rng.uniform(-2, 4)) / unit
    if rng.random() < 0.3:
        opts["pin_end"] = True
    if rng.random() < 0.3:
        opts["hold_start"] = int(rng.integers(0, min(n, 2) + 1))
    elif rng.random() < 0.2:
        opts["pin_start"] = True
    if rng.random() < 0.3:
        r = int(rng.integers(1, min(n, 3) + 1))
        opts["smoothness"] = {r: float(10.0 ** rng.uniform(-2, 2)) * unit ** (2 * r)}
    opts["fix_end_velocity"] = ["both", "start", "end", "none"][int(rng.integers(0, 4))]
    vectors = rng.normal(size=(m, 2)) * scale
    targets = traj(times) + vectors if m else np.zeros((0, 2))
    state = None
    if "hold_start" in opts:
        r1 = opts["hold_start"] + 1
        own = np.array([traj.derivative(j)(traj.t0) for j in range(r1)])
        state = own + rng.normal(size=(r1, 2)) * scale / unit ** np.arange(r1)[:, None]
    return traj, times, targets, opts, state


def _check_answer(new, traj, times, targets, opts, state, hard, rtol=STATED_TOL) -> None:
    n, h = traj.degree, traj.durations
    scale = max(
        np.abs(traj.control_points).max(),
        np.abs(targets - traj(times)).max(initial=0.0) if times.size else 0.0,
    )
    if state is not None:  # a state change in metres over the first segment
        own = np.array([traj.derivative(j)(traj.t0) for j in range(state.shape[0])])
        lever = h[0] ** np.arange(state.shape[0])[:, None]
        scale = max(scale, float(np.abs((state - own) * lever).max()))
    tol = rtol * scale
    if hard.any():
        assert np.abs(new(times[hard]) - targets[hard]).max() <= tol
    if traj.k > 1:
        assert np.abs(new.joint_jumps(0)).max() <= tol
        lever = np.minimum(h[:-1], h[1:])[:, None] / n
        assert np.abs(new.joint_jumps(1) * lever).max() <= tol
    v_new = new.derivative(1).control_points
    v_ref = traj.derivative(1).control_points
    fev = opts.get("fix_end_velocity")
    if fev in ("both", "start") and state is None:
        assert np.abs(v_new[0, 0] - v_ref[0, 0]).max() * h[0] / n <= tol
    if fev in ("both", "end"):
        assert np.abs(v_new[-1, -1] - v_ref[-1, -1]).max() * h[-1] / n <= tol
    if opts.get("pin_start"):
        assert np.abs(new(traj.t0) - traj(traj.t0)).max() <= tol
    if opts.get("pin_end"):
        assert np.abs(new(traj.tf) - traj(traj.tf)).max() <= tol
    if state is not None:
        for j in range(state.shape[0]):
            got = new.derivative(j).control_points[0, 0]
            assert np.abs(got - state[j]).max() * h[0] ** j <= tol


@pytest.mark.parametrize("scale", [1e-8, 1e-4, 1.0, 1e4, 1e8])
def test_every_answer_holds_its_constraints_or_is_refused(scale) -> None:
    rng = np.random.default_rng(int(np.log10(scale)) + 100)
    answered = 0
    for _ in range(40):
        traj, times, targets, opts, state = _random_case(rng, scale)
        hard = np.full(times.shape, "soft_weight" not in opts)
        try:
            res = deform(traj, times, targets, start_state=state, **opts)
        except BTDError:
            res = None
        if res is not None:
            answered += 1
            _check_answer(res.trajectory, traj, times, targets, opts, state, hard)
        try:
            op = DeformationOperator(traj.breakpoints, times, traj.degree, **opts)
            new = op.deform(traj, targets, start_state=state)
        except BTDError:
            continue
        _check_answer(new, traj, times, targets, opts, state, hard)
        # apply() on a continuous reference is the same map
        if state is None:
            np.testing.assert_allclose(
                traj.control_points + op.apply(targets - traj(times) if times.size else targets),
                new.control_points,
                rtol=0,
                atol=1e-8 * max(np.abs(new.control_points).max(), 1e-300),
            )
    assert answered >= 15  # the generator is not all singular


# ---------------------------------------------------------------- memory, pickles, inputs
def test_apply_caches_nothing_and_pickles_stay_small(rng) -> None:
    times = np.arange(300) + 0.5
    op = DeformationOperator(np.arange(301.0), times, 2, fix_end_velocity=False)
    v = rng.normal(size=(300, 3))
    tracemalloc.start()
    first = op.apply(v)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak <= 4 * first.nbytes + 100_000  # the output and temporaries, no d² matrix
    op.deform(PiecewiseBezier.line([0, 0, 0], [1, 1, 1], 0.0, 300.0, k=300), v)  # builds G_Q
    blob = pickle.dumps(op)
    assert len(blob) <= 1.2 * (op.g_v.nbytes + op.g_s.nbytes) + 200_000  # G_Q is not carried
    back = pickle.loads(blob)
    np.testing.assert_array_equal(back.apply(v), first)


def test_unpickled_objects_stay_read_only(rng) -> None:
    traj = random_curve(rng, 4, 3)
    op = DeformationOperator(traj.breakpoints, [1.0, 2.0], 3, target_weights=[1.0, 2.0])
    for obj in (pickle.loads(pickle.dumps(traj)), pickle.loads(pickle.dumps(op))):
        arrays = (
            [obj.control_points, obj.breakpoints]
            if isinstance(obj, PiecewiseBezier)
            else [obj.g_v, obj.g_s, obj.layout.breakpoints, obj.layout.target_weights]
        )
        for arr in arrays:
            with pytest.raises(ValueError, match="read-only"):
                arr[...] = 0.0


@pytest.mark.parametrize(
    "bad",
    [np.zeros((2, 0)), [[1.0, 2.0], [3.0]], "vectors", [[1 + 2j, 0.0], [0.0, 0.0]], [[None, 1.0]]],
)
def test_apply_refuses_bad_vectors_with_an_input_error(rng, bad) -> None:
    traj = random_curve(rng, 4, 3)
    op = DeformationOperator(traj.breakpoints, [1.0, 2.0], 3)
    with pytest.raises(InvalidInputError):
        op.apply(bad)


def _qp_methods() -> list[str]:
    from btd_qp import available_methods

    return [m for m in available_methods() if m not in ("kkt", "operator")]


@pytest.mark.slow
@pytest.mark.parametrize("scale", [1e-8, 1.0, 1e8])
def test_every_qp_backend_holds_its_constraints_or_is_refused(scale) -> None:
    """The property above on every installed QP backend, at its class's stated tolerance."""
    from btd_qp.answer import FEASIBILITY_TOL
    from btd_qp.backends.base import solver_class

    rng = np.random.default_rng(int(np.log10(scale)) + 200)
    cases = []
    while len(cases) < 3:
        case = _random_case(rng, scale)
        if case[4] is None:  # start_state is a closed-form/operator input only
            cases.append(case)
    answered = 0
    for method in _qp_methods():
        tol = FEASIBILITY_TOL[solver_class(method)]
        for traj, times, targets, opts, _ in cases:
            hard = np.full(times.shape, "soft_weight" not in opts)
            try:
                # HiGHS can run for minutes on these problems: the time limit refuses it
                res = deform(traj, times, targets, method=method, time_limit=0.5, **opts)
            except BTDError:
                continue
            answered += 1
            _check_answer(res.trajectory, traj, times, targets, opts, None, hard, rtol=tol)
    assert answered >= 10  # not vacuous: at every scale many backends answer
