"""``"reduced:daqp"``: the equalities eliminated once, DAQP (and SQP for cones) on the rest.

Cross-checks against independent methods: the closed form where no inequality binds, the
exact active-set solver quadprog on the linear variants, Clarabel at tight tolerances on the
conic plugins (whose answer it must match and whose objective it must not exceed).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from btd_qp import PiecewiseBezier, answer, available_methods, deform
from btd_qp.compiled import CompiledDeformation
from btd_qp.constraints import (
    AccelerationBound,
    CurvatureBound,
    SoftTargets,
    VelocityBound,
)
from btd_qp.exceptions import UnsupportedConstraintError
from btd_qp.pfp import BTDPFPPlanner, ObjectEstimate
from btd_qp.problem import DeformationProblem
from btd_qp.qp import build_program
from btd_qp.solve import layout_with_plugins

from .conftest import continuous_pfp_config
from .test_constraints_problems import gentle_reference, inner_targets

pytestmark = pytest.mark.skipif(
    "reduced:daqp" not in available_methods(), reason="daqp is not installed"
)

METHOD = "reduced:daqp"
# Clarabel driven to its floor: the reference of the conic cross-checks
TIGHT = {"tol_gap_abs": 1e-14, "tol_gap_rel": 1e-14, "tol_feas": 1e-14, "tol_ktratio": 1e-12}


def _targets(traj, times, count=3, seed=5, scale=0.8):
    rng = np.random.default_rng(seed)
    base = traj(times)
    return [base + rng.normal(scale=scale, size=base.shape) for _ in range(count)]


def _rel(a, b) -> float:
    return float(np.abs(a - b).max() / max(1.0, np.abs(b).max()))


def test_without_plugins_it_is_the_closed_form_with_its_multipliers() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    exact = deform(traj, times, targets, "kkt")
    res = deform(traj, times, targets, METHOD)
    assert _rel(res.displacements, exact.displacements) <= 1e-10
    assert _rel(res.multipliers, exact.multipliers) <= 1e-8
    assert res.info["optimality"] <= 1e-10  # checked against the closed form by accept()


def test_inactive_bounds_give_the_closed_form() -> None:
    # bounds far above the free solution's speed and acceleration: z = 0 is optimal
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    exact = deform(traj, times, targets, "kkt", constraints=[SoftTargets(5.0)])
    loose = [VelocityBound(1e3), AccelerationBound(1e4), SoftTargets(5.0)]
    res = deform(traj, times, targets, METHOD, constraints=loose)
    assert _rel(res.displacements, exact.displacements) <= 1e-10


def test_linear_plugins_match_the_exact_active_set_solver_quadprog() -> None:
    if "qpsolvers:quadprog" not in available_methods():
        pytest.skip("quadprog is not installed")
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    plugins = [CurvatureBound(1.0, linear=True), VelocityBound(3.0, norm="inf"), SoftTargets(5.0)]
    for targets in _targets(traj, times):
        ref = deform(traj, times, targets, "qpsolvers:quadprog", constraints=plugins)
        res = deform(traj, times, targets, METHOD, constraints=plugins)
        assert _rel(res.displacements, ref.displacements) <= 1e-8
        assert res.objective <= ref.objective * (1 + 1e-10)


def test_conic_plugins_match_tight_clarabel_and_reach_no_higher_objective() -> None:
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    plugins = [CurvatureBound(1.0), VelocityBound(3.0), SoftTargets(5.0)]
    for targets in _targets(traj, times):
        ref = deform(
            traj, times, targets, "direct:clarabel", constraints=plugins, solver_options=TIGHT
        )
        res = deform(traj, times, targets, METHOD, constraints=plugins)
        assert _rel(res.displacements, ref.displacements) <= 1e-6
        # both feasible (accept() checked every row); the SQP answer is at least as good
        assert res.objective <= ref.objective * (1 + 1e-12)
        assert res.info["optimality"] <= 1e-9  # the KKT residual with the cone duals


def test_warm_re_solves_equal_cold_solves_and_reuse_the_active_set() -> None:
    # a receding-horizon loop: each result becomes the next reference
    traj = gentle_reference()
    times, _ = inner_targets(traj)
    plugins = [CurvatureBound(1.0), VelocityBound(2.5), AccelerationBound(4.0), SoftTargets(5.0)]
    comp = CompiledDeformation(traj, times, plugins, METHOD)
    reference = traj
    for targets in _targets(traj, times, count=5, seed=9, scale=0.4):
        res = comp.solve(reference, targets)
        cold = deform(reference, times, targets, METHOD, constraints=plugins)
        assert _rel(res.displacements, cold.displacements) <= 1e-9
        reference = res.trajectory
    assert comp.compilations == 1
    assert comp._handle.shortcuts > 0  # subproblems solved on the carried active set alone


def test_too_large_programs_are_refused_with_a_pointer() -> None:
    traj = PiecewiseBezier.line([0.0, 0.0], [600.0, 0.0], 0.0, 600.0, k=300, degree=3)
    times = np.array([100.5, 300.5])
    with pytest.raises(UnsupportedConstraintError, match="direct:clarabel"):
        deform(traj, times, traj(times) + 0.1, METHOD, constraints=[VelocityBound(5.0)])


def test_the_check_refreshes_its_plan_to_the_same_numbers_as_a_fresh_one() -> None:
    # a plugin re-evaluated for a new reference: new matrices on the same patterns
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    plugins = [CurvatureBound(1.0), VelocityBound(3.0)]
    lay = layout_with_plugins(traj, times, plugins, {}, None)
    other = traj.with_control_points(traj.control_points * [1.0, 1.3])
    progs = [
        build_program(DeformationProblem(t, times, targets, layout=lay), plugins)
        for t in (traj, other)
    ]
    answer._PLANS.clear()
    answer._BY_STRUCTURE.clear()
    answer._plan(progs[0])
    refreshed = answer._plan(progs[1])
    assert refreshed is not answer._plan(progs[0])
    fresh = answer._Plan(progs[1])
    x = np.random.default_rng(0).normal(size=progs[1].n_vars)
    y = np.random.default_rng(1).normal(size=fresh.n_rows)
    np.testing.assert_array_equal(refreshed.r_times(x), fresh.r_times(x))
    np.testing.assert_array_equal(refreshed.rt_times(y), fresh.rt_times(y))
    np.testing.assert_array_equal(refreshed.lin_norms, fresh.lin_norms)
    for a, b in zip(refreshed.cone_norms, fresh.cone_norms, strict=True):
        np.testing.assert_array_equal(a, b)
    # and both equal the stacked matrices themselves
    mats = [m for b in progs[1].blocks if b.kind != "cost" for m in b.mats]
    R = sp.vstack(mats, format="csr")
    np.testing.assert_allclose(refreshed.r_times(x), R @ x, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(refreshed.rt_times(y), R.T @ y, rtol=1e-13, atol=1e-13)


def test_the_planner_takes_it_by_default_for_limits_and_plans_as_with_clarabel() -> None:
    cfg = continuous_pfp_config()
    limits = [CurvatureBound(0.5), AccelerationBound(2.0), VelocityBound(2.0)]
    fast = BTDPFPPlanner(cfg, constraints=limits)  # method "kkt": the fastest re-solve
    clarabel = BTDPFPPlanner(cfg, constraints=limits, method="direct:clarabel")
    assert fast.compiled.spec.name == METHOD
    obstacle = ObjectEstimate(x=[8.0, 1.2, 0.0, -0.2], P=np.eye(4) * 1e-4, radius=0.5)
    P = np.diag([1e-3, 1e-3, 1e-4, 1e-4])
    x = np.array([0.0, 0.0, 1.5, 0.0])
    for k in range(5):
        t = 0.1 * k
        robot = ObjectEstimate(x, P, 0.3)
        a = fast.plan(t, robot, [obstacle], [100.0, 0.0]).trajectory
        b = clarabel.plan(t, robot, [obstacle], [100.0, 0.0]).trajectory
        assert _rel(a.control_points, b.control_points) <= 1e-5  # Clarabel's own accuracy
        x = np.r_[a(t + 0.1), a.derivative(1)(t + 0.1)]
    assert fast.compiled.compilations == 1
    assert fast.fallbacks == clarabel.fallbacks == 0


def test_the_result_trajectory_is_the_one_the_constructor_builds() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    res = deform(traj, times, targets, METHOD, constraints=[VelocityBound(3.0)])
    built = PiecewiseBezier(traj.control_points + res.displacements, traj.breakpoints)
    np.testing.assert_array_equal(res.trajectory.control_points, built.control_points)
    np.testing.assert_array_equal(res.trajectory.breakpoints, built.breakpoints)
    np.testing.assert_array_equal(res.trajectory.durations, built.durations)
    assert not res.trajectory.control_points.flags.writeable
    ts = np.linspace(traj.t0, traj.tf, 101)
    np.testing.assert_array_equal(res.trajectory(ts), built(ts))


def test_the_compiled_problem_equals_the_public_constructor() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    comp = CompiledDeformation(traj, times, [VelocityBound(3.0), SoftTargets(5.0)], METHOD)
    fast = comp._problem(traj, targets)
    full = DeformationProblem(traj, times, targets, layout=comp.layout)
    assert set(vars(fast)) == set(vars(full))
    np.testing.assert_allclose(fast.vectors, full.vectors, rtol=1e-14, atol=1e-14)
    np.testing.assert_array_equal(fast.targets, full.targets)
    np.testing.assert_array_equal(fast.start_change, full.start_change)
    assert fast.layout is full.layout and fast.trajectory is full.trajectory


def test_an_infeasible_conic_program_is_reported_infeasible() -> None:
    # hard targets 4 m apart under a speed limit: no curve exists. At 0.5 m/s already the
    # first polyhedral relaxation is infeasible (DAQP says so); at 2 m/s every relaxation
    # SQP builds is feasible, SQP stalls and the safeguard (Clarabel) certifies it
    from btd_qp.exceptions import InfeasibleError

    traj = gentle_reference()
    times, targets = inner_targets(traj, lateral=2.0)
    for v_max, verdict in ((0.5, "daqp exit flag -1"), (2.0, "PrimalInfeasible")):
        comp = CompiledDeformation(traj, times, [VelocityBound(v_max)], METHOD)
        with pytest.raises(InfeasibleError, match=verdict):
            comp.solve(traj, targets, diagnose=False)
        with pytest.raises(InfeasibleError):  # the same verdict as Clarabel's own
            deform(traj, times, targets, "direct:clarabel", constraints=[VelocityBound(v_max)])


def test_solve_relaxed_leaves_out_the_infeasible_plugin_and_says_so() -> None:
    # a 1.2 m swerve through hard targets cannot keep the curvature under 0.05 1/m
    from btd_qp.exceptions import InfeasibleError

    from .test_constraints_problems import max_speed

    traj = gentle_reference()
    times, targets = inner_targets(traj)
    plugins = [CurvatureBound(0.05), VelocityBound(3.0)]
    comp = CompiledDeformation(traj, times, plugins, METHOD)
    with pytest.raises(InfeasibleError):
        comp.solve(traj, targets, diagnose=False)
    result, left_out = comp.solve_relaxed(traj, targets)
    assert left_out == ["CurvatureBound"] and result.info["relaxed"] == left_out
    alone = deform(traj, times, targets, METHOD, constraints=[VelocityBound(3.0)])
    assert _rel(result.displacements, alone.displacements) <= 1e-9
    assert max_speed(result.trajectory) <= 3.0 * (1 + 1e-6)  # the kept bound, densely
    again, _ = comp.solve_relaxed(traj, targets, reuse=True)  # the subset compiled once
    assert _rel(again.displacements, result.displacements) <= 1e-9
    assert len(comp._subsets) == 1 and comp.compilations == 1


def test_the_planner_keeps_the_limits_that_hold_when_the_curvature_cannot() -> None:
    # a robot at 0.3 m/s toward a goal 12 m away: the curvature surrogate's ceiling
    # κ(ρ·speed)² cannot hold the held start acceleration; velocity and acceleration can
    from .test_constraints_problems import max_acceleration, max_speed

    cfg = continuous_pfp_config(repulsion=False)
    limits = [CurvatureBound(1.0), AccelerationBound(3.0), VelocityBound(2.5)]
    planner = BTDPFPPlanner(cfg, constraints=limits)
    P = np.diag([1e-3, 1e-3, 1e-4, 1e-4])
    x = np.array([0.0, 0.0, 0.3, 0.0])
    for k in range(4):
        t = 0.1 * k
        tr = planner.plan(t, ObjectEstimate(x, P, 0.3), [], [12.0, 0.0]).trajectory
        assert max_speed(tr) <= 2.5 * (1 + 1e-6)
        assert max_acceleration(tr) <= 3.0 * (1 + 1e-6)
        x = np.r_[tr(t + 0.1), tr.derivative(1)(t + 0.1)]
    assert planner.fallbacks == 0
    assert planner.relaxed == 4 and planner.relaxed_plugins == {"CurvatureBound": 4}
    # nothing rebuilt per cycle: the full set compiled at most once (its curvature terms
    # could not even be formed here), the kept subset once
    assert planner.compiled.compilations <= 1
    subsets = planner.compiled._subsets
    assert len(subsets) == 1 and all(c.compilations == 1 for c in subsets.values())


def test_every_backend_family_can_be_run_by_the_comparison() -> None:
    # issue 12: every method string accepted everywhere, the comparison included
    from btd_qp.backends import BACKENDS
    from btd_qp.compare.sweep import RUNNERS, WARM_MEANING

    assert set(BACKENDS) <= set(RUNNERS)
    assert set(BACKENDS) <= set(WARM_MEANING)


def test_new_rows_of_g_and_gn_equal_the_whole_stack() -> None:
    """Re-solves for moving references (the speed-floor rows get new directions, the other
    matrices stay the same objects): the handle's ``G`` and ``G N``, refilled row block by
    row block, equal those built from all the matrices."""
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    comp = CompiledDeformation(traj, times, [CurvatureBound(1.0), VelocityBound(3.0)], METHOD)
    whole = []
    for i, scale in enumerate((1.0, 1.1, 1.25, 0.95)):
        ref = traj.with_control_points(traj.control_points * [1.0, scale])
        comp.solve(ref, targets)
        h = comp._handle
        h._rows()  # made when a solve needs them (here: made now, as the SQP would)
        if not i:  # from now on: count the whole stacks

            def counted(imats, N, h=h, plain=h._all_rows):
                whole.append(1)
                plain(imats, N)

            h._all_rows = counted
        G = sp.vstack(list(h._imats), format="csr").toarray()
        np.testing.assert_array_equal(h._Gd, G)
        np.testing.assert_allclose(h._GN, G @ h._N, rtol=0, atol=1e-13 * np.abs(G).max())
        np.testing.assert_array_equal(h._absGN, np.abs(h._GN))
    assert not whole  # the refill was used every time
    assert any(kept[3] is not None for kept in h._patterns.values())  # written by position

    # G x and G for new matrices: the same pattern, another pattern, duplicate entries
    rng = np.random.default_rng(4)
    x = rng.normal(size=h.n)
    last = h._imats
    for change in ("numbers", "pattern", "numbers", "duplicates", "duplicates", "numbers"):
        mats = []
        for m in last:
            m = m.tocsr()
            if change == "numbers":
                m = sp.csr_matrix((rng.normal(size=m.nnz), m.indices, m.indptr), shape=m.shape)
            elif change == "pattern":
                m = sp.random(*m.shape, density=0.1, format="csr", random_state=rng)
            else:  # row 0's first entry stored twice (toarray sums the two)
                coo = m.tocoo()
                rows, cols = np.r_[coo.row[:1], coo.row], np.r_[coo.col[:1], coo.col]
                indptr = np.searchsorted(rows, np.arange(m.shape[0] + 1))
                data = rng.normal(size=rows.size)
                m = sp.csr_matrix((data, cols, indptr), shape=m.shape)
                assert not m.has_canonical_format
            mats.append(m)
        G = sp.vstack(mats, format="csr").toarray()
        h._pending = tuple(mats)
        np.testing.assert_allclose(h._g_times(x), G @ x, rtol=0, atol=1e-13 * np.abs(G).max())
        h._rows()
        np.testing.assert_array_equal(h._Gd, G)
        np.testing.assert_allclose(h._GN, G @ h._N, rtol=0, atol=1e-13 * np.abs(G).max())
        last = h._imats


def test_the_closed_form_stop_equals_the_sqp_and_a_wrong_one_is_still_refused() -> None:
    """A re-solve whose closed form holds every row returns it without a subproblem: the same
    point, multipliers and carried state as the SQP run on every solve (``closed_form_first
    = False``), in a loop where the bounds bind in some calls and not in others."""
    from btd_qp.backends.base import Solution
    from btd_qp.exceptions import SolverFailedError

    traj = gentle_reference()
    times, _ = inner_targets(traj)
    hits = sqp = 0
    # loose, then binding in some calls; warm starts on the active set alone (the default)
    # and at the previous half-planes too
    for speed, half_planes in ((6.0, False), (2.0, False), (6.0, True), (2.0, True)):
        plugins = [CurvatureBound(1.0), VelocityBound(speed), SoftTargets(10.0)]
        fast = CompiledDeformation(traj, times, plugins, METHOD)
        plain = CompiledDeformation(traj, times, plugins, METHOD)
        plain._handle.closed_form_first = False
        fast._handle.warm_half_planes = plain._handle.warm_half_planes = half_planes
        for targets in _targets(traj, times, count=6, seed=2, scale=0.05):
            before = fast._handle.closed_form_hits
            a, b = fast.solve(traj, targets), plain.solve(traj, targets)
            hit = fast._handle.closed_form_hits > before
            hits += hit
            sqp += not hit
            assert _rel(a.displacements, b.displacements) <= 1e-12
            assert _rel(a.multipliers, b.multipliers) <= 1e-12
            assert a.info["optimality"] <= 1e-9  # accept() checked its KKT residual
            ha, hb = fast._handle, plain._handle
            np.testing.assert_array_equal(ha._sense, hb._sense)
            if half_planes:
                np.testing.assert_array_equal(ha._dirs, hb._dirs)
            else:
                assert ha._dirs is None and hb._dirs is None  # nothing kept for a warm start
        assert plain._handle.closed_form_hits == 0
    assert hits > 0 and sqp > 0  # both branches were taken

    # a wrong point or wrong multipliers handed back by the closed-form stop are refused
    def moved(sol: Solution) -> None:  # one coordinate off by 1 mm: C1 no longer holds
        sol.x = sol.x.copy()
        sol.x[5] += 1e-3

    def wrong_duals(sol: Solution) -> None:  # the point kept, its multipliers wrong
        sol.eq_duals = sol.eq_duals + 1.0

    for change, finding in ((moved, "violates the constraints"), (wrong_duals, "not optimal")):
        comp = CompiledDeformation(traj, times, [CurvatureBound(1.0), SoftTargets(10.0)], METHOD)
        first, second, third = _targets(traj, times, count=3, seed=2, scale=0.05)
        comp.solve(traj, first)  # these two bind: the SQP answers
        comp.solve(traj, second)
        handle = comp._handle
        real = handle._closed_form_answer

        def tampered(*args: object, real=real, change=change) -> Solution | None:
            sol = real(*args)
            if sol is not None:
                change(sol)
            return sol

        handle._closed_form_answer = tampered
        with pytest.raises(SolverFailedError, match=finding):
            comp.solve(traj, third)
        assert handle.closed_form_hits == 1  # it was the closed form's answer


def test_a_program_without_cost_blocks_has_the_objective_its_properties_make() -> None:
    """``ConvexProgram`` sets ``P``, ``q``, ``r`` at construction when no block is a cost:
    the values its properties compute (their functions called directly)."""
    from btd_qp.qp import ConvexProgram

    traj = gentle_reference()
    times, targets = inner_targets(traj)
    comp = CompiledDeformation(traj, times, [CurvatureBound(1.0), VelocityBound(3.0)], METHOD)
    comp.solve(traj, targets)
    program = comp._handle.program
    assert all(b.kind != "cost" for b in program.blocks)
    for name in ("P", "q", "r"):
        assert name in vars(program)  # set, not computed on first use
        made = getattr(ConvexProgram, name).func(program)
        got = getattr(program, name)
        if sp.issparse(made):
            assert (made != got).nnz == 0
        else:
            np.testing.assert_array_equal(got, made)


def test_inconsistent_equalities_are_reported_and_consistent_duplicates_solved() -> None:
    """Rank-deficient equalities (a plugin repeating the start rows): the per-solve check of
    ``A x = b`` reports a conflicting right-hand side infeasible and solves a repeated one;
    with full row rank (the BTD rows alone) every ``b`` is consistent and nothing is checked."""
    from btd_qp.exceptions import InfeasibleError
    from btd_qp.plugin import Constraint, ConstraintTerms, LinearRows

    class PinFirst(Constraint):  # the first control point at the reference's plus `shift`
        uses_targets = False

        def __init__(self, shift: float) -> None:
            self.shift = shift

        def terms(self, ctx):
            first = ctx.displacements().select(0, 0)
            rhs = np.full(first.matrix.shape[0], self.shift)
            return ConstraintTerms(equalities=[LinearRows(first.matrix, rhs)])

        def violation(self, trajectory, problem=None) -> float:
            return 0.0

    traj = gentle_reference()
    times, targets = inner_targets(traj)
    pinned = {"pin_start": True}  # the BTD rows pin the start already: the plugin repeats
    plugins = [PinFirst(0.0), VelocityBound(9.0)]
    kept = deform(traj, times, targets, METHOD, constraints=plugins, **pinned)
    exact = deform(traj, times, targets, "kkt", **pinned)
    assert _rel(kept.displacements, exact.displacements) <= 1e-9
    with pytest.raises(InfeasibleError):
        deform(traj, times, targets, METHOD, constraints=[PinFirst(0.1), *plugins[1:]], **pinned)
    comp = CompiledDeformation(traj, times, [VelocityBound(9.0)], METHOD, **pinned)
    comp.solve(traj, targets)
    assert comp._handle._full_rank


def test_the_stacked_cone_duals_are_the_batches_concatenated() -> None:
    """Both stops (the closed form's and the SQP's) hand the check their cone duals stacked
    (``Solution.cone_stack``): the same arrays as the batches concatenated, and the check's
    KKT figure the same without the stack."""
    from btd_qp import answer

    traj = gentle_reference()
    times, _ = inner_targets(traj)
    comp = CompiledDeformation(traj, times, [CurvatureBound(1.0), SoftTargets(10.0)], METHOD)
    handle = comp._handle
    seen = set()
    for targets in _targets(traj, times, count=4, seed=2, scale=0.05):  # binding, then not
        program = comp._program(traj, targets)
        handle.update(program)
        sol = handle.solve()
        seen.add(bool(sol.info.get("closed_form")))
        stack = sol.cone_stack
        assert stack is not None and stack[0] is sol.cone_duals
        np.testing.assert_array_equal(stack[2], np.concatenate([w for w, _ in sol.cone_duals]))
        np.testing.assert_array_equal(stack[3], np.concatenate([u for _, u in sol.cone_duals]))
        tols = comp._tols
        with_stack = answer.accept(program, sol, "m", tols).info["optimality"]
        sol.cone_stack = None
        assert answer.accept(program, sol, "m", tols).info["optimality"] == with_stack
    assert seen == {True, False}  # both stops


def test_binding_limits_in_the_planner_loop_warm_start_on_the_active_set_alone() -> None:
    """Bounds that bind in most cycles, the bound that binds moving between cycles: the
    default warm re-solve (carried active set, half-planes at its own closed form) plans the
    same trajectories (1e-12 relative) as the one starting at the previous optimum's
    half-planes, in fewer SQP iterations, and every bound holds by dense sampling."""
    from .test_constraints_problems import max_acceleration, max_speed

    cfg = continuous_pfp_config()
    kappa, acc, vel = 0.1, 0.5, 1.8
    obstacle = ObjectEstimate(x=[8.0, 1.2, 0.0, -0.2], P=np.eye(4) * 1e-4, radius=0.5)
    P = np.diag([1e-3, 1e-3, 1e-4, 1e-4])

    def robot(j: int) -> ObjectEstimate:  # a new estimate each cycle (bench_figures --limits)
        c, s = np.cos, np.sin
        x = [0.02 * s(j), 0.02 * c(1.3 * j), 1.5 + 0.05 * s(0.7 * j), 0.05 * c(0.9 * j)]
        return ObjectEstimate(x, P, 0.3)

    planners = [
        BTDPFPPlanner(
            cfg,
            constraints=[CurvatureBound(kappa), AccelerationBound(acc), VelocityBound(vel)],
            method=METHOD,
        )
        for _ in range(2)
    ]
    sqp = [0, 0]
    hits_before = None
    for j in range(12):
        plans = []
        for i, planner in enumerate(planners):
            plans.append(planner.plan(0.1 * j, robot(j), [obstacle], [100.0, 0.0]).trajectory)
            handle = planner.compiled._handle
            if j == 0:
                handle.warm_half_planes = i == 1  # the first solve is cold either way
                if i == 0:
                    hits_before = handle.closed_form_hits

                def counted(*a, _solve=handle._solve, _i=i, **k):
                    sol = _solve(*a, **k)
                    sqp[_i] += sol.info.get("sqp_iterations", 0)
                    return sol

                handle._solve = counted
        a, b = plans
        assert _rel(a.control_points, b.control_points) <= 1e-12
        assert max_speed(a) <= vel * (1 + 1e-6)
        assert max_acceleration(a) <= acc * (1 + 1e-6)
    for planner in planners:
        assert planner.compiled.compilations == 1 and planner.fallbacks == 0
    binding = 11 - (planners[0].compiled._handle.closed_form_hits - hits_before)
    assert binding >= 6  # the bounds bind in most cycles
    assert sqp[0] < sqp[1]


def test_an_amended_warm_active_set_gives_daqps_optimum_or_nothing() -> None:
    """The warm guess amended a row at a time (a bound starting or stopping to bind): when
    it answers, it is the QP's optimum that DAQP finds (1e-12 relative), multipliers too;
    a wrong set that it cannot amend within its budget gives ``None`` (DAQP then runs)."""
    import daqp

    from btd_qp.backends.reduced import _verified_active_set

    rng = np.random.default_rng(11)
    settings = {"primal_tol": 1e-12, "dual_tol": 1e-12, "iter_limit": 10_000}
    answered = refused = 0
    for _ in range(40):
        p, m = 12, 30
        R = rng.normal(size=(p, p))
        H = R @ R.T + p * np.eye(p)
        f = rng.normal(size=p)
        M = rng.normal(size=(m, p))
        d = np.abs(rng.normal(size=m)) + 0.05  # z = 0 is feasible
        f = f * 8.0 / np.linalg.norm(f)  # the unconstrained optimum well outside: rows bind
        lower, cold = np.full(m, -1e30), np.zeros(m, np.int32)
        x, _, flag, info = daqp.solve(H, f, M, d, lower, cold, **settings)
        assert flag == 1
        lam = np.asarray(info["lam"])
        best = (lam != 0).astype(np.int32)
        wrong = best.copy()
        flip = rng.choice(m, size=2, replace=False)  # two rows in or out
        wrong[flip] = 1 - wrong[flip]
        exact = _verified_active_set(H, f, M, d, best)
        assert exact is not None  # the optimum's own set is verified as such
        for sense, changes in ((wrong, 0), (wrong, 4)):
            guess = _verified_active_set(H, f, M, d, sense, changes=changes)
            if guess is None:
                refused += 1
                continue
            answered += 1
            z, mult = guess
            assert _rel(z, np.asarray(x)) <= 1e-12
            assert _rel(mult, np.maximum(lam, 0.0)) <= 1e-12 * max(1.0, np.abs(lam).max())
        assert _verified_active_set(H, f, M, d, wrong) is None  # not amended: refused
    assert answered > 0 and refused > 0


def _refill_handle():
    """The ``reduced:daqp`` handle of a compiled curvature + velocity problem, solved once:
    the subject of the refill tests below."""
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    plugins = [CurvatureBound(1.0, linear=True), VelocityBound(3.0, norm="inf")]
    comp = CompiledDeformation(traj, times, plugins, METHOD)
    comp.solve(traj, targets)
    return comp._handle


def test_g_refilled_by_position_after_a_whole_stack_keeps_no_stale_entries() -> None:
    """A block's sparsity pattern changes in a solve that rebuilds the whole stack (another
    block changed its shape), then comes back: the refill by the kept positions of the
    first pattern must not leave the second pattern's entries in ``G``."""
    h = _refill_handle()
    h._rows()
    rest = [m.tocsr() for m in h._imats[1:]]
    rows, n = h._imats[0].shape
    rng = np.random.default_rng(3)

    def pattern():  # three entries per row, columns sorted: canonical CSR
        cols = [np.sort(rng.choice(n, 3, replace=False)) for _ in range(rows)]
        return np.concatenate(cols), np.arange(rows + 1) * 3

    def new(p):  # new numbers on pattern p
        return sp.csr_matrix((rng.normal(size=p[0].size), *p), shape=(rows, n))

    first, second = pattern(), pattern()
    short = rest[-1][:-1]  # the last block loses a row: G is made again from every block
    for mats in (
        [new(first), *rest],
        [new(first), *rest],
        [new(first), *rest],  # the positions of `first` are kept from here
        [new(second), *rest[:-1], short],
        [new(first), *rest[:-1], short],
        [new(first), *rest[:-1], short],
    ):
        h._pending = tuple(mats)
        h._rows()
        G = sp.vstack(mats, format="csr").toarray()
        np.testing.assert_array_equal(h._Gd, G)
        np.testing.assert_allclose(h._GN, G @ h._N, rtol=0, atol=1e-13 * np.abs(G).max())


def test_g_refilled_over_random_sequences_of_blocks_equals_the_whole_stack() -> None:
    """Blocks dropped, added, reshaped, given new numbers or another of a few patterns, in
    random order, with ``G x`` asked with or without a subproblem's ``G``: every ``G x``,
    ``G`` and ``G N`` equals that of the stacked matrices (the refill's kept state never
    goes stale)."""
    h = _refill_handle()
    n = h.n
    rng = np.random.default_rng(7)
    patterns: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def block(rows: int, which: int) -> sp.csr_matrix:  # new numbers on a kept pattern
        if (rows, which) not in patterns:
            cols = [np.sort(rng.choice(n, 3, replace=False)) for _ in range(rows)]
            patterns[rows, which] = (np.concatenate(cols), np.arange(rows + 1) * 3)
        p = patterns[rows, which]
        return sp.csr_matrix((rng.normal(size=p[0].size), *p), shape=(rows, n))

    current = [block(rows, 0) for rows in (10, 12, 8)]
    for _ in range(400):
        mats = list(current)
        u = rng.random()
        if u < 0.1 and len(mats) > 1:
            mats.pop(int(rng.integers(len(mats))))
        elif u < 0.2 and len(mats) < 4:
            mats.insert(int(rng.integers(len(mats) + 1)), block(9, 0))
        for i, m in enumerate(mats):
            if rng.random() < 0.4:
                rows = m.shape[0] + (int(rng.integers(-1, 2)) if rng.random() < 0.1 else 0)
                mats[i] = block(max(rows, 1), int(rng.integers(3)))
        G = sp.vstack(mats, format="csr").toarray()
        x = rng.normal(size=n)
        h._pending = tuple(mats)
        np.testing.assert_allclose(h._g_times(x), G @ x, rtol=0, atol=1e-13 * np.abs(G @ x).max())
        if rng.random() < 0.7:  # a subproblem needs G
            h._rows()
            np.testing.assert_array_equal(h._Gd, G)
            np.testing.assert_allclose(h._GN, G @ h._N, rtol=0, atol=1e-13 * np.abs(G).max())
            current = mats
