"""The lean compiled re-solve (issue 13: overhead around the solver ≤ 20 %) equals the plain one.

Each shortcut of a ``direct:clarabel`` re-solve with new targets — the BTD data and the
targets' check in one compiled call, the right-hand sides of unchanged blocks kept, the
answer check in one compiled call (rows, their maxima, the KKT error, the soft targets'
miss), the cone duals stacked by the handle — is compared with the straightforward
computation of the same numbers, and a wrong answer injected into the loop (moved point,
wrong multipliers, cone duals changed in place or replaced, a violated cone) is shown to be
refused with the same exception in numpy and in numba mode.
"""

from __future__ import annotations

import numpy as np
import pytest

from btd_qp import answer, available_methods
from btd_qp.backends.base import Solution
from btd_qp.compiled import CompiledDeformation
from btd_qp.constraints import CurvatureBound, SoftTargets, VelocityBound
from btd_qp.exceptions import InvalidInputError, SolverFailedError
from btd_qp.problem import DeformationProblem

from .test_constraints_problems import gentle_reference, inner_targets

pytestmark = pytest.mark.skipif(
    "direct:clarabel" not in available_methods(), reason="clarabel is not installed"
)


def _numba_available() -> bool:
    from btd_qp import _accel

    return _accel.installed()


needs_numba = pytest.mark.skipif(not _numba_available(), reason="numba is not installed")
MODES = ["numpy", pytest.param("numba", marks=needs_numba)]


def _problem():
    """A reference, target times, a few target sets and binding plugins (both cones bind)."""
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    rng = np.random.default_rng(13)
    sets = [targets + rng.normal(scale=0.1, size=targets.shape) for _ in range(5)]
    plugins = [CurvatureBound(1.0), VelocityBound(2.0), SoftTargets(10.0)]
    return traj, times, sets, plugins


def _compiled(monkeypatch, mode: str, *args, **kwargs) -> CompiledDeformation:
    monkeypatch.setenv("BTD_QP_ACCELERATOR", mode)
    return CompiledDeformation(*args, **kwargs)


def _captured(comp: CompiledDeformation, calls) -> list[tuple]:
    """``(program, solution)`` of each call of ``calls(comp)``, as ``accept`` saw them."""
    import btd_qp.compiled as compiled_module

    out = []
    accept_of = compiled_module.accept

    def spy(program, sol, *a, **k):
        out.append((program, sol))
        return accept_of(program, sol, *a, **k)

    compiled_module.accept = spy
    try:
        calls(comp)
    finally:
        compiled_module.accept = accept_of
    return out


def _close(a, b, rel: float = 1e-12, scale: float = 0.0) -> None:
    """``a`` equals ``b`` to ``rel`` relative to ``max(|b|, scale)`` (``scale``: the size of
    the terms, where ``b`` is their cancellation)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape
    scale = max(float(np.abs(b).max(initial=0.0)), scale, 1e-300)
    assert float(np.abs(a - b).max(initial=0.0)) <= rel * scale


def _close_dicts(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert a[key] == pytest.approx(b[key], rel=1e-12, abs=1e-300), key


@needs_numba
def test_the_fused_btd_data_equals_the_numpy_one(monkeypatch) -> None:
    """b, q, r and the vectors T − J Q from the one compiled call equal the numpy maps'
    (the vectors bit for bit) and ``build_program``'s, for C- and Fortran-ordered targets,
    to 1e-12 relative to the coordinates (b cancels to rounding noise on structural rows)."""
    from btd_qp.qp import build_program

    traj, times, sets, plugins = _problem()
    fast = _compiled(monkeypatch, "numba", traj, times, plugins, "direct:clarabel")
    plain = _compiled(monkeypatch, "numpy", traj, times, plugins, "direct:clarabel")
    assert fast._kernels is not None and plain._kernels is None
    for targets in [*sets, np.asfortranarray(sets[0])]:
        a, b = fast._program(traj, targets), plain._program(traj, targets)
        ref = build_program(DeformationProblem(traj, times, targets, layout=fast.layout), plugins)
        size = max(float(np.abs(targets).max()), float(np.abs(traj.control_points).max()))
        for p in (a, ref):
            _close(p.blocks[0].vecs[0], b.blocks[0].vecs[0], scale=size)
            _close(p.q, b.q, scale=size)
            assert p.r0 == pytest.approx(b.r0, rel=1e-12)
        np.testing.assert_array_equal(a.problem.vectors, b.problem.vectors)
        np.testing.assert_array_equal(a.problem.targets, targets)


@pytest.mark.parametrize("mode", MODES)
def test_targets_that_are_not_finite_are_refused_as_before(monkeypatch, mode: str) -> None:
    traj, times, sets, plugins = _problem()
    comp = _compiled(monkeypatch, mode, traj, times, plugins, "direct:clarabel")
    comp.solve(traj, sets[0])
    bad = sets[1].copy()
    bad[1, 0] = np.nan
    with pytest.raises(InvalidInputError, match="targets"):
        comp.solve(traj, bad)
    with pytest.raises(InvalidInputError, match="shape"):
        comp.solve(traj, sets[1][:1])
    # the refused calls changed nothing: the loop goes on as one that never saw them
    same = _compiled(monkeypatch, mode, traj, times, plugins, "direct:clarabel")
    same.solve(traj, sets[0])
    np.testing.assert_array_equal(
        comp.solve(traj, sets[2]).displacements, same.solve(traj, sets[2]).displacements
    )


@pytest.mark.parametrize("mode", MODES)
def test_kept_right_hand_sides_equal_a_full_assembly(monkeypatch, mode: str) -> None:
    """Targets and references changing in turn: the handle rewrites only the blocks that are
    new objects (by slices where rows are consecutive); what Clarabel receives equals the
    right-hand side assembled afresh from every block, row by row."""
    traj, times, sets, plugins = _problem()
    other = traj.with_control_points(traj.control_points + 0.02)
    comp = _compiled(monkeypatch, mode, traj, times, plugins, "direct:clarabel")
    comp.solve(traj, sets[0])
    handle = comp._handle
    sent: list[dict] = []
    solver = handle._solver

    class Recording:  # Clarabel's solver, with the data of each update kept
        def update(self, **data):  # copies: the handle may reuse its buffers
            sent.append({key: np.array(value, dtype=float) for key, value in data.items()})
            return solver.update(**data)

        def solve(self):
            return solver.solve()

    handle._solver = Recording()
    programs = _captured(
        comp,
        lambda c: [
            c.solve(ref, t)
            for ref, t in [(traj, sets[1]), (other, sets[1]), (other, sets[2]), (traj, sets[3])]
        ],
    )
    assert len(sent) == len(programs) == 4
    for data, (program, _) in zip(sent, programs, strict=True):
        full = np.zeros(handle.n_rows)
        for i, block in enumerate(program.blocks):
            if block.kind == "soc":
                full[handle._rows[(i, 0)]] = block.vecs[0]
                full[handle._rows[(i, 1)]] = block.vecs[1]
            elif block.kind != "cost":
                full[handle._rows[(i, 0)]] = block.vecs[0]
        np.testing.assert_array_equal(np.asarray(data["b"]), full)
        np.testing.assert_array_equal(np.asarray(data["q"]), program.q)
    assert comp.compilations == 1


@needs_numba
def test_the_fused_check_equals_the_numpy_check(monkeypatch) -> None:
    """Every figure of the check and the result in numba mode (one compiled call: rows,
    maxima per block, family and batch, KKT error, soft targets' miss) equals the numpy
    path's to 1e-12 relative, on the answers of the loop and on wrong ones."""
    from btd_qp import _check_kernels

    traj, times, sets, plugins = _problem()
    comp = _compiled(monkeypatch, "numba", traj, times, plugins, "direct:clarabel")
    captured = _captured(comp, lambda c: [c.solve(traj, t) for t in sets])
    assert captured
    for program, sol in captured:
        assert sol.cone_stack is not None  # the handle stacked the cone duals
        x = sol.x
        for xx in (x, x + 1e-3 * np.sin(np.arange(x.size))):
            for mu_shift in (0.0, 1.0):
                wrong = Solution(
                    xx,
                    sol.status,
                    eq_duals=sol.eq_duals,
                    ineq_duals=sol.ineq_duals + mu_shift,
                    cone_duals=sol.cone_duals,
                    cone_stack=sol.cone_stack,
                )
                a = answer._Evaluation(program, xx)
                b = answer._Evaluation(program, xx, _check_kernels, wrong)
                worst_a, where_a, per_a = a.relative()
                worst_b, where_b, per_b = b.relative()
                assert worst_b == pytest.approx(worst_a, rel=1e-12, abs=1e-300)
                assert where_a == where_b
                _close_dicts(per_b, per_a)
                _close_dicts(b.violations(), a.violations())
                _close_dicts(b.btd_residuals(), a.btd_residuals())
                assert b._kkt_of is not None  # found with the rows, in the same call
                assert b.kkt_error(wrong) == pytest.approx(a.kkt_error(wrong), rel=1e-12)
                lay = program.problem.layout
                eps = xx.reshape(-1, program.problem.dim)
                miss = answer._soft_rows(lay) @ eps - program.problem.vectors[lay.soft_index]
                plain_miss = float(np.sqrt(np.einsum("jc,jc->j", miss, miss).max()))
                assert b.soft_miss == pytest.approx(plain_miss, rel=1e-12)
    # whole results: numba and numpy checks of the same answers
    for program, sol in captured:
        a = answer.accept(program, sol, "m", comp._tols, kernels=None)
        b = answer.accept(program, sol, "m", comp._tols, kernels=_check_kernels)
        np.testing.assert_array_equal(a.displacements, b.displacements)
        np.testing.assert_array_equal(a.multipliers, b.multipliers)
        _close_dicts(b.residuals, a.residuals)
        _close_dicts(b.plugin_violations, a.plugin_violations)
        assert b.cost == a.cost and b.objective == a.objective
        for key in ("feasibility", "optimality"):
            assert b.info[key] == pytest.approx(a.info[key], rel=1e-12, abs=1e-300)


def test_stacked_cone_duals_equal_their_concatenation() -> None:
    """The handle's stacked cone duals are the batches' duals side by side; changed in place
    they still are; a replaced list or pair is concatenated afresh."""
    traj, times, sets, plugins = _problem()
    comp = CompiledDeformation(traj, times, plugins, "direct:clarabel")
    (program, sol), *_ = _captured(comp, lambda c: c.solve(traj, sets[0]))
    plan = answer._plan(program)

    def concatenated(s: Solution) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.concatenate([w for w, _ in s.cone_duals]),
            np.concatenate([u for _, u in s.cone_duals]),
        )

    stacked = answer._stacked_duals(plan, sol)
    assert stacked[2].base is not None  # views, not copies
    for got, want in zip(stacked[2:], concatenated(sol), strict=True):
        np.testing.assert_array_equal(got, want)
    sol.cone_duals[1][1][:3] += 0.5  # in place: seen through the stacked views
    for got, want in zip(answer._stacked_duals(plan, sol)[2:], concatenated(sol), strict=True):
        np.testing.assert_array_equal(got, want)
    w, u = sol.cone_duals[0]
    sol.cone_duals[0] = (w, u + 1.0)  # a new pair in the same list: concatenated afresh
    for got, want in zip(answer._stacked_duals(plan, sol)[2:], concatenated(sol), strict=True):
        np.testing.assert_array_equal(got, want)
    sol.cone_duals = [(w * 2.0, u) for w, u in sol.cone_duals]  # a new list
    for got, want in zip(answer._stacked_duals(plan, sol)[2:], concatenated(sol), strict=True):
        np.testing.assert_array_equal(got, want)


def _tamper(comp: CompiledDeformation, change) -> None:
    """Make the compiled handle hand back ``change(solution)`` instead of its answer."""
    solve = comp._handle.solve

    def wrong(*a, **k) -> Solution:
        sol = solve(*a, **k)
        change(sol)
        return sol

    comp._handle.solve = wrong


def _scaled_u(sol: Solution) -> None:  # the cone duals changed in place (views)
    for _, u in sol.cone_duals:
        u *= -1.0


def _replaced_u(sol: Solution) -> None:  # a new list of cone duals
    sol.cone_duals = [(w + 1.0, u) for w, u in sol.cone_duals]


def _moved(sol: Solution) -> None:  # one coordinate off by 1 cm
    sol.x = sol.x.copy()
    sol.x[9] += 1e-2


def _not_finite(sol: Solution) -> None:
    sol.x = sol.x.copy()
    sol.x[3] = np.nan


def _bad_mu(sol: Solution) -> None:
    sol.ineq_duals = sol.ineq_duals - 1.0


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(
    ("change", "finding"),
    [
        (_scaled_u, "not optimal"),
        (_replaced_u, "not optimal"),
        (_bad_mu, "not optimal"),
        (_moved, "violates the constraints"),
        (_not_finite, "failed"),
    ],
)
def test_a_wrong_answer_in_the_lean_loop_is_refused(monkeypatch, mode, change, finding) -> None:
    traj, times, sets, plugins = _problem()
    comp = _compiled(monkeypatch, mode, traj, times, plugins, "direct:clarabel")
    good = comp.solve(traj, sets[0])
    assert good.info["optimality"] <= answer.OPTIMALITY_TOL["interior-point/direct"]
    comp.solve(traj, sets[1])  # the lean path: only the targets changed
    _tamper(comp, change)
    with pytest.raises(SolverFailedError, match=finding):
        comp.solve(traj, sets[2])


@pytest.mark.parametrize("mode", MODES)
def test_a_violated_cone_is_refused_and_named(monkeypatch, mode: str) -> None:
    """The displacements stretched by 30 %: the BTD rows (zero right-hand sides here) still
    hold, the binding velocity and curvature cones do not — refused, the cone named."""
    traj, times, sets, plugins = _problem()
    comp = _compiled(monkeypatch, mode, traj, times, plugins, "direct:clarabel")
    comp.solve(traj, sets[0])

    def stretched(sol: Solution) -> None:
        sol.x = 1.3 * sol.x

    _tamper(comp, stretched)
    with pytest.raises(SolverFailedError, match="violates the constraints") as err:
        comp.solve(traj, sets[1])
    cones = {p.name for p in plugins[:2]}
    worst = max(err.value.details, key=err.value.details.get)
    assert worst in cones, err.value.details


@pytest.mark.parametrize("mode", MODES)
def test_the_result_built_without_its_init_equals_the_constructors(monkeypatch, mode) -> None:
    """The check builds DeformationResult from its fields directly: the same fields, values
    and defaults as ``DeformationResult(**fields)``; its deformed trajectory equals the one
    the public constructor builds (and is read-only)."""
    import dataclasses

    from btd_qp import PiecewiseBezier

    traj, times, sets, plugins = _problem()
    comp = _compiled(monkeypatch, mode, traj, times, plugins, "direct:clarabel")
    res = comp.solve(traj, sets[0])
    fields = {f.name: getattr(res, f.name) for f in dataclasses.fields(res)}
    plain = answer.DeformationResult(**fields)
    assert list(vars(res)) == list(vars(plain))
    assert all(vars(res)[k] is vars(plain)[k] for k in fields)
    assert res.max_residual == plain.max_residual
    built = PiecewiseBezier(traj.control_points + res.displacements, traj.breakpoints)
    np.testing.assert_array_equal(res.trajectory.control_points, built.control_points)
    np.testing.assert_array_equal(res.trajectory.breakpoints, built.breakpoints)
    assert not res.trajectory.control_points.flags.writeable


def test_the_btd_block_built_without_its_init_equals_the_constructors() -> None:
    import dataclasses

    from btd_qp.compiled import _btd_block
    from btd_qp.qp import Block

    traj, times, sets, plugins = _problem()
    comp = CompiledDeformation(traj, times, plugins, "direct:clarabel")
    program = comp._program(traj, sets[0])
    fast = program.blocks[0]
    plain = Block("eq", "btd", fast.mats, fast.vecs, name="btd")
    assert type(fast) is Block
    for f in dataclasses.fields(Block):
        assert getattr(fast, f.name) is getattr(plain, f.name) or (
            getattr(fast, f.name) == getattr(plain, f.name)
        )
    assert fast.signature() == plain.signature() and fast.rows == plain.rows
    np.testing.assert_array_equal(fast.row_norms, plain.row_norms)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.kind = "ineq"
    assert _btd_block(fast.mats[0], fast.vecs[0]).__dict__.keys() >= {"kind", "vecs"}


def test_the_last_plan_is_found_again_only_for_the_same_matrices() -> None:
    """The check finds the last program's plan by identity: for a re-solve with new targets
    (the same matrices) it is the plan the full lookup gives; new matrices (a new
    reference: the plugins re-evaluated) are looked up in full."""
    traj, times, sets, plugins = _problem()
    comp = CompiledDeformation(traj, times, plugins, "direct:clarabel")
    first, second = comp._program(traj, sets[0]), comp._program(traj, sets[1])
    plan = answer._plan(first)
    assert answer._plan(second) is plan is answer._find_plan(second)
    other = traj.with_control_points(traj.control_points + 0.05)
    moved = comp._program(other, sets[1])
    assert [b for b in moved.blocks[1:]] != [b for b in second.blocks[1:]]
    found = answer._plan(moved)
    assert found is answer._find_plan(moved)
    x = np.random.default_rng(2).normal(size=found.n_vars)
    fresh = answer._Plan(moved)
    np.testing.assert_array_equal(found.r_times(x), fresh.r_times(x))


def test_the_program_built_without_its_init_equals_the_constructors() -> None:
    """The compiled re-solve builds its ConvexProgram from its fields: the same fields and
    the same P, q and r the properties compute from ``ConvexProgram(...)``'s arguments."""
    from btd_qp.qp import ConvexProgram

    traj, times, sets, plugins = _problem()
    comp = CompiledDeformation(traj, times, plugins, "direct:clarabel")
    comp._program(traj, sets[0])
    fast = comp._program(traj, sets[1])
    plain = ConvexProgram(
        fast.problem, fast.P0, fast.q0.copy(), fast.r0, list(fast.blocks), fast.plugin_names
    )
    assert type(fast) is ConvexProgram
    assert fast.plain == plain.plain and fast.plugin_names == plain.plugin_names
    assert fast.blocks == plain.blocks and fast.n_vars == plain.n_vars
    assert (fast.P != plain.P).nnz == 0
    np.testing.assert_array_equal(fast.q, plain.q)
    assert fast.r == plain.r and type(fast.r) is float
    for name in ("A", "b", "G", "h"):
        got, want = getattr(fast, name), getattr(plain, name)
        if hasattr(want, "toarray"):
            np.testing.assert_array_equal(got.toarray(), want.toarray())
        else:
            np.testing.assert_array_equal(got, want)


def test_the_solution_built_without_its_init_equals_the_constructors() -> None:
    """The direct handle builds its Solution from its fields: the same fields, values and
    defaults (a fresh ``info`` dict per solution) as ``Solution(...)``."""
    import dataclasses

    traj, times, sets, plugins = _problem()
    comp = CompiledDeformation(traj, times, plugins, "direct:clarabel")
    (_, sol), (_, other) = _captured(comp, lambda c: [c.solve(traj, t) for t in sets[:2]])
    fields = {f.name: getattr(sol, f.name) for f in dataclasses.fields(sol)}
    plain = Solution(**fields)
    assert list(vars(sol)) == list(vars(plain))
    assert all(vars(sol)[k] is vars(plain)[k] for k in fields)
    assert sol.success and sol.info == {} and sol.info is not other.info


def test_a_reference_seen_again_is_not_checked_again_but_another_one_is() -> None:
    """The same reference object (read-only arrays) skips its checks; any other one is
    checked in full: another dimension or other breakpoints are refused as before."""
    from btd_qp import PiecewiseBezier

    traj, times, sets, plugins = _problem()
    comp = CompiledDeformation(traj, times, plugins, "direct:clarabel")
    comp.solve(traj, sets[0])
    assert comp._checked_trajectory is traj
    again = comp._program(traj, sets[1])  # the shortcut
    comp._checked_trajectory = None
    full = comp._program(traj, sets[1])  # checked in full
    assert comp._checked_trajectory is traj
    np.testing.assert_array_equal(again.problem.vectors, full.problem.vectors)
    for a, b in zip(again.blocks, full.blocks, strict=True):
        assert all(m is n for m, n in zip(a.mats, b.mats, strict=True))
        for u, v in zip(a.vecs, b.vecs, strict=True):
            np.testing.assert_array_equal(u, v)
    bp = traj.breakpoints.copy()
    bp[1:] *= 1.01
    with pytest.raises(InvalidInputError):
        comp.solve(PiecewiseBezier(traj.control_points, bp), sets[0])
    flat = PiecewiseBezier(traj.control_points[..., :1], traj.breakpoints)
    with pytest.raises(InvalidInputError, match="compiled for d"):
        comp.solve(flat, sets[0][:, :1])
    with pytest.raises(InvalidInputError, match="PiecewiseBezier"):
        comp.solve(traj.control_points, sets[0])


def test_changed_matrices_names_exactly_the_blocks_with_other_matrices() -> None:
    from btd_qp.backends._patterns import changed_matrices
    from btd_qp.qp import Block

    traj, times, sets, plugins = _problem()
    comp = CompiledDeformation(traj, times, plugins, "direct:clarabel")
    old = comp._program(traj, sets[0]).blocks
    new = list(comp._program(traj, sets[1]).blocks)  # new BTD block, the same matrices
    assert changed_matrices(old, new) == []
    assert changed_matrices([None, *old[1:]], new) == [0]
    b = new[1]
    new[1] = Block(b.kind, b.source, tuple(m.copy() for m in b.mats), b.vecs, b.dim, b.name)
    new[2] = Block(new[2].kind, new[2].source, new[2].mats[:1], new[2].vecs[:1], 0, "x")
    assert changed_matrices(old, new) == [1, 2]
    with pytest.raises(ValueError):
        changed_matrices(old[:-1], new)


def test_clarabels_lists_are_checked_finite_as_entry_by_entry() -> None:
    """The direct handle checks Clarabel's lists finite by their sum: a NaN or an infinity
    anywhere is found (no point, no duals), a finite answer whose sum overflows is kept."""
    import types

    traj, times, sets, plugins = _problem()
    comp = CompiledDeformation(traj, times, plugins, "direct:clarabel")
    comp.solve(traj, sets[0])
    handle = comp._handle
    real = handle._solver.solve()

    def answered(x: list, z: list) -> Solution:
        fake = types.SimpleNamespace(
            x=x, z=z, status=real.status, iterations=real.iterations, solve_time=0.0
        )
        handle._solver = types.SimpleNamespace(solve=lambda: fake)
        return handle.solve()

    x, z = list(real.x), list(real.z)
    sol = answered(x, z)
    np.testing.assert_array_equal(sol.x, np.array(x))
    assert sol.success and sol.eq_duals is not None
    for bad in (np.nan, np.inf, -np.inf):
        for at in (0, len(x) - 1):
            wrong = answered([*x[:at], bad, *x[at + 1 :]], z)
            assert wrong.x is None and not wrong.success
        wrong = answered(x, [*z[:3], bad, *z[4:]])
        assert wrong.success and wrong.eq_duals is None and wrong.cone_duals is None
    big = [1e308, 1e308, *x[2:]]  # finite entries, an infinite sum
    kept = answered(big, [1e308, 1e308, *z[2:]])
    np.testing.assert_array_equal(kept.x, np.array(big))
    assert kept.eq_duals is not None
