"""The single-kernel BTD-PFP cycle's shortcuts give what the full computation gives.

The far-interval shortcut of the continuous field (an interval certified beyond the
influence distance is not evaluated), the limits' path through the kernel's extra outputs,
and the plan's arrays as read-only views of a few kernel outputs, independent between
cycles (:mod:`btd_qp.pfp._kernels`).
"""

from __future__ import annotations

import numpy as np
import pytest

from btd_qp import _accel
from btd_qp.exceptions import ConfigurationError
from btd_qp.pfp import BTDPFPPlanner, ObjectEstimate
from btd_qp.sim.loop import simulation_pfp_config

numba_only = pytest.mark.skipif(not _accel.installed(), reason="numba (btd-qp[fast]) missing")
ROOM = (-4.0, -5.0, 9.0, 6.0)


def _kernels():
    from btd_qp.pfp import _fast

    return _fast.cycle_kernels("numba")


@numba_only
def test_an_interval_certified_far_has_both_clearances_beyond_the_influence() -> None:
    """Dense sampling at the certificate's edge: whenever ``_far`` skips an interval, the
    skipped computation's two clearances are ``≥ ρ₀`` (their FIRAS terms are zero), and the
    certificate does skip intervals within 1e-8 of its threshold (it is not vacuous)."""
    k = _kernels()
    rng = np.random.default_rng(11)
    skipped = tight = 0
    for _ in range(4000):
        R, rho0 = rng.uniform(0.05, 3.0), rng.uniform(0.1, 4.0)
        lim = (R + rho0) * k._FAR
        # one end at the threshold (relative 1e-8 either side) along a random axis and sign,
        # the other end anywhere on the far side or crossing back
        edge = lim * (1.0 + rng.uniform(-1e-8, 1e-8))
        near_end = rng.choice([edge, edge * (1.0 + rng.uniform(0.0, 2.0))])
        other = rng.uniform(-3.0, 3.0) * (R + rho0)
        sign = rng.choice([-1.0, 1.0])
        a = np.array([sign * edge, other])
        e = np.array([sign * near_end, other + rng.normal(0.0, R + rho0)])
        if rng.random() < 0.5:
            a, e = a[::-1].copy(), e[::-1].copy()
        b = e - a
        far = k._far(a[0], a[1], b[0], b[1], lim)
        r1, _, _, _, r2, _, _, _ = k._half_clearances(a[0], a[1], b[0], b[1], R)
        if far:
            skipped += 1
            assert r1 >= rho0 and r2 >= rho0, (a, b, R, rho0, r1, r2)
            tight += abs(abs(a).max() / lim - 1.0) < 1e-8 or abs(abs(e).max() / lim - 1.0) < 1e-8
    assert skipped > 1000 and tight > 500, (skipped, tight)


@numba_only
def test_field_with_and_without_the_far_shortcut_agree_exactly() -> None:
    """Obstacles whose intervals straddle the certificate's threshold: the kernel's forces
    equal, bit for bit, a loop that evaluates every interval (the shortcut's ``+∞`` picks
    and pushes as the computed clearances do)."""
    k = _kernels()
    rng = np.random.default_rng(12)
    N, n = 33, 8
    gain, rho0, fmax = 0.5, 2.0, 3.0
    robot = np.cumsum(rng.normal(0.0, 0.4, (N, 2)), axis=0)
    reach = np.repeat(rng.uniform(0.3, 1.5, (n, 1)), N, axis=1)
    # each obstacle ρ₀ + R (−1 % … +3 %) to the side of the path along x or y: at the threshold
    axis = np.zeros((n, 1, 2))
    axis[np.arange(n), 0, rng.integers(0, 2, n)] = rng.choice([-1.0, 1.0], n)
    obs = robot[None] + axis * (rho0 + reach[..., None]) * rng.uniform(0.99, 1.03, (n, N, 1))
    got = np.empty((N, 2))
    k.continuous_repulsion(robot, obs, reach, gain, rho0, fmax, got)
    ref = np.zeros((N, 2))  # the same window rule, every interval computed
    skipped = 0
    for i in range(n):
        left = None
        for j in range(N - 1):
            a = robot[j] - obs[i, j]
            b = robot[j + 1] - obs[i, j + 1] - a
            R = max(reach[i, j], reach[i, j + 1])
            skipped += k._far(a[0], a[1], b[0], b[1], (R + rho0) * k._FAR)
            r1, d1, q1x, q1y, r2, d2, q2x, q2y = k._half_clearances(a[0], a[1], b[0], b[1], R)
            pick = (r1, d1, q1x, q1y) if j == 0 or not left[0] <= r1 else left
            if pick[0] < rho0:
                mag = k._firas(pick[0], gain, rho0, fmax)
                ref[j] += k._push(mag, pick[2], pick[3], pick[1])
            left = (r2, d2, q2x, q2y)
        if left[0] < rho0:
            ref[N - 1] += k._push(k._firas(left[0], gain, rho0, fmax), left[2], left[3], left[1])
    assert np.abs(ref).max() > 0 and skipped > 0.2 * n * (N - 1)  # both cases, many of each
    np.testing.assert_array_equal(got, ref)


def _estimates(i: int) -> tuple[ObjectEstimate, list[ObjectEstimate]]:
    robot = ObjectEstimate([0.1 * i, 0.02 * i, 1.0, 0.2], 1e-3 * np.eye(4), 0.3)
    obstacles = [
        ObjectEstimate([4.0 - 0.1 * i, 0.6, -1.0, 0.0], 1e-3 * np.eye(4), 0.5),
        ObjectEstimate([7.0, -1.0 + 0.05 * i, 0.0, 0.5], 2e-3 * np.eye(4), 0.4),
    ]
    return robot, obstacles


@numba_only
def test_limits_path_gets_the_numpy_paths_reference_targets_and_start(monkeypatch) -> None:
    """With constraint plugins the kernel also returns the reference, the curve's targets
    and the start change for the re-solve: equal to the numpy path's, and the plan built
    from the re-solve's control points the same way (the re-solve stubbed, so both paths
    get the same answer from it)."""
    from btd_qp.constraints import VelocityBound

    cfg = simulation_pfp_config(0.3, "simulation")
    planners, seen = {}, {}
    for mode in ("numpy", "numba"):
        monkeypatch.setenv(_accel.ENV, mode)
        planner = BTDPFPPlanner(cfg, constraints=[VelocityBound(2.0)], method="direct:clarabel")
        calls = seen[mode] = []

        def resolve(base_cp, targets, change, calls=calls):
            calls.append((np.array(base_cp), np.array(targets), np.array(change)))
            # a fixed answer near the reference (every third cycle: none, as when infeasible)
            return None if len(calls) % 3 == 0 else np.round(base_cp, 1) + 0.01

        monkeypatch.setattr(planner, "_deform_general", resolve)
        planners[mode] = planner
    assert planners["numba"]._kernels is not None and planners["numpy"]._kernels is None
    for i in range(7):
        robot, obstacles = _estimates(i)
        a, b = (planners[m].plan(0.1 * i, robot, obstacles, [12.0, 1.0]) for m in seen)
        scale = np.abs(a.trajectory.control_points).max()
        np.testing.assert_allclose(
            b.trajectory.control_points, a.trajectory.control_points, rtol=0, atol=1e-12 * scale
        )
        for got, want in zip(seen["numba"][-1], seen["numpy"][-1], strict=True):
            assert got.shape == want.shape
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
    assert np.abs(seen["numpy"][-1][2]).max() > 0  # the start change is not trivially zero


@numba_only
def test_compiled_plans_are_read_only_and_independent(monkeypatch) -> None:
    """Every array of a compiled plan is read-only (views of the kernel's outputs included),
    and a later cycle leaves an earlier plan's arrays as they were (no shared buffers)."""
    monkeypatch.setenv(_accel.ENV, "numba")
    planner = BTDPFPPlanner(simulation_pfp_config(0.3, "paper"), room=ROOM)
    assert planner._kernels is not None
    plans = [planner.plan(0.1 * i, *_estimates(i), [12.0, 1.0]) for i in range(3)]

    def arrays(plan):
        out = {k: v for k, v in vars(plan).items() if isinstance(v, np.ndarray)}
        tr = plan.trajectory
        out.update(cp=tr.control_points, bp=tr.breakpoints, durations=tr.durations)
        return out

    first = {k: v.copy() for k, v in arrays(plans[0]).items()}
    assert len(first) == 14
    for plan in plans:
        for name, a in arrays(plan).items():
            assert not a.flags.writeable, name
            with pytest.raises(ValueError):
                a[...] = 0.0
    for name, a in arrays(plans[0]).items():
        np.testing.assert_array_equal(a, first[name], err_msg=name)
        for later in plans[1:]:
            for b in arrays(later).values():
                assert not np.shares_memory(a, b), name
    tr = plans[0].trajectory
    np.testing.assert_array_equal(tr.durations, np.diff(tr.breakpoints))
    np.testing.assert_array_equal(plans[0].goal, [12.0, 1.0])


@numba_only
def test_packed_constants_refuse_an_inconsistent_layout() -> None:
    from btd_qp.pfp import _fast

    k = _kernels()
    F, I = _fast._small_cycle(k)
    assert not F.flags.writeable and not I.flags.writeable
    good = {"m": 2, "N": 3, "k": 2, "n": 2, "r1": 3, "sub": 2, "iterations": 1, "W": 3,
            "has_room": 0, "predict": 1, "levels": 0}  # fmt: skip
    arrays = {name: np.zeros(1) for name in k.CYCLE_ARRAYS}
    scalars = dict.fromkeys(k.CYCLE_SCALARS, 1.0)
    with pytest.raises(ConfigurationError, match="'room'"):
        k.pack_cycle({**arrays, "e_start": np.zeros(3)}, scalars, good)
    with pytest.raises(ConfigurationError, match="instants"):
        k.pack_cycle(arrays, scalars, {**good, "sub": 1})


@numba_only
def test_an_unpickled_planner_reuses_the_compiled_cycle(monkeypatch) -> None:
    """A planner pickled after a compiled cycle (its packed constants built) plans alike
    after unpickling without a second specialisation of the kernel (unpickled arrays are
    writable: a constant carried over would be a new signature, i.e. a compilation)."""
    import pickle

    monkeypatch.setenv(_accel.ENV, "numba")
    planner = BTDPFPPlanner(simulation_pfp_config(0.3, "simulation"))
    k = planner._kernels
    planner.plan(0.0, *_estimates(0), [12.0, 1.0])
    before = len(k.btd_cycle.signatures)
    copy = pickle.loads(pickle.dumps(planner))
    a = planner.plan(0.1, *_estimates(1), [12.0, 1.0])
    b = copy.plan(0.1, *_estimates(1), [12.0, 1.0])
    np.testing.assert_array_equal(a.trajectory.control_points, b.trajectory.control_points)
    assert len(k.btd_cycle.signatures) == before
    _, F, I, _, prev_none = copy._cycle_consts  # rebuilt, read-only as the kernel was built for
    assert not (F.flags.writeable or I.flags.writeable or prev_none.flags.writeable)
