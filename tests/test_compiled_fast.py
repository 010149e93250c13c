"""The compiled re-solve's faster paths equal the straightforward ones, and still refuse.

Each shortcut of the real-time path (issue 13: limits in the loop ≤ 1 ms) is checked against
a plain or independent computation of the same thing, and the answer check behind it is
shown to still reject a wrong answer injected into the compiled loop.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from btd_qp import answer, available_methods, deform
from btd_qp.backends.base import Solution
from btd_qp.compiled import CompiledDeformation
from btd_qp.constraints import AccelerationBound, CurvatureBound, SoftTargets, VelocityBound
from btd_qp.constraints.curvature import _best_directions, _same_pattern
from btd_qp.exceptions import SolverFailedError

from .test_constraints_problems import gentle_reference, inner_targets

ENGINES = [m for m in ("reduced:daqp", "direct:clarabel") if m in available_methods()]


def _directions_by_loop(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``_best_directions`` piece by piece in plain Python: every candidate scored by
    ``min_i t̂ᵀ v_i`` (mean of the unit points, each unit point, the 2D arc bisector)."""
    k, P, n, d = v.shape
    dirs = np.zeros((k, P, d))
    along = np.zeros((k, P))
    for seg in range(k):
        for piece in range(P):
            pts = v[seg, piece]
            units = [p / np.linalg.norm(p) if np.linalg.norm(p) > 0 else 0 * p for p in pts]
            cands = [sum(units), *units]
            if d == 2:
                ang = sorted(float(np.arctan2(u[1], u[0])) for u in units)
                gaps = [ang[i + 1] - ang[i] for i in range(n - 1)] + [ang[0] + 2 * np.pi - ang[-1]]
                j = int(np.argmax(gaps))
                mid = ang[(j + 1) % n] + 0.5 * (2 * np.pi - gaps[j])
                cands.append(np.array([np.cos(mid), np.sin(mid)]))
            best, score = None, -np.inf
            for c in cands:
                norm = np.linalg.norm(c)
                if norm <= 0:
                    continue
                s = min(float(c @ p) / norm for p in pts)
                if s > score:
                    best, score = c / norm, s
            dirs[seg, piece], along[seg, piece] = best, score
    return dirs, along


@pytest.mark.parametrize("d", [2, 3])
def test_curvature_directions_equal_a_piece_by_piece_loop(d: int) -> None:
    rng = np.random.default_rng(d)
    for _ in range(40):
        k, P, n = rng.integers(1, 5), rng.integers(1, 4), rng.integers(2, 7)
        v = rng.normal(size=(k, P, n, d)) + 1.5 * rng.normal(size=(1, 1, 1, d))
        speed = np.linalg.norm(v, axis=-1)
        unit = v / speed[..., None]
        dirs, along = _best_directions(v, unit)
        ref_dirs, ref_along = _directions_by_loop(v)
        # random points: no two candidates tie, so the same one is chosen
        np.testing.assert_allclose(along, ref_along, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(dirs, ref_dirs, rtol=1e-12, atol=1e-14)
        got = np.einsum("lpd,lpid->lpi", dirs, v).min(axis=-1)
        np.testing.assert_allclose(got, ref_along, rtol=1e-12, atol=1e-14)


def test_the_trusted_csr_copy_equals_scipys_checked_constructor() -> None:
    template = sp.random(7, 11, density=0.3, format="csr", random_state=1)
    template.sort_indices()
    data = np.random.default_rng(2).normal(size=template.nnz)
    fast = _same_pattern(template, data)
    plain = sp.csr_matrix((data, template.indices, template.indptr), template.shape)
    fast.check_format(full_check=True)
    assert type(fast) is sp.csr_matrix and fast.shape == plain.shape
    np.testing.assert_array_equal(fast.toarray(), plain.toarray())
    # the index arrays are shared read-only: no matrix can change the pattern of another
    before = template.indices.copy(), template.indptr.copy()
    for arr in (fast.indices, fast.indptr):
        with pytest.raises(ValueError, match="read-only"):
            arr[:] = 0
    np.testing.assert_array_equal(template.indices, before[0])
    np.testing.assert_array_equal(template.indptr, before[1])
    assert _same_pattern(template, data).indptr is fast.indptr

    class Other(sp.csr_matrix):  # an unknown type: the checked constructor
        pass

    other = _same_pattern(Other(template), data)
    np.testing.assert_array_equal(other.toarray(), plain.toarray())


def _loop():
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    plugins = [CurvatureBound(1.0), AccelerationBound(3.0), VelocityBound(2.5), SoftTargets(10.0)]
    rng = np.random.default_rng(4)
    refs = []
    for _ in range(4):
        cp = traj.control_points.copy()
        cp[..., 1] += rng.normal(scale=0.01, size=cp.shape[:2])
        cp[1:, 0] = cp[:-1, -1]
        refs.append(traj.with_control_points(cp))
    return refs, times, targets, plugins


@pytest.mark.parametrize("engine", ENGINES)
def test_the_partly_refreshed_plan_equals_a_fresh_one(engine: str) -> None:
    """In the loop the curvature's speed-floor rows are new each call and the other
    matrices are the same objects: the plan rewrites only the new values."""
    refs, times, targets, plugins = _loop()
    comp = CompiledDeformation(refs[0], times, plugins, engine)
    programs = []
    program_of = comp._program
    comp._program = lambda *a, **k: programs.append(program_of(*a, **k)) or programs[-1]
    for ref in refs:
        comp.solve(ref, targets)
    shared = [
        m is n
        for m, n in zip(
            [m for b in programs[-2].blocks for m in b.mats],
            [m for b in programs[-1].blocks for m in b.mats],
            strict=True,
        )
    ]
    assert any(shared) and not all(shared)  # the case of the shortcut
    answer._PLANS.clear()
    answer._BY_STRUCTURE.clear()
    answer._plan(programs[-2])
    refreshed = answer._plan(programs[-1])
    fresh = answer._Plan(programs[-1])
    x = np.random.default_rng(0).normal(size=fresh.n_vars)
    y = np.random.default_rng(1).normal(size=fresh.n_rows)
    np.testing.assert_array_equal(refreshed.r_times(x), fresh.r_times(x))
    np.testing.assert_array_equal(refreshed.rt_times(y), fresh.rt_times(y))
    for name in ("lin_norms", "cone_norms", "lin_floor", "cone_floor"):
        np.testing.assert_array_equal(getattr(refreshed, name), getattr(fresh, name))


def _tamper(comp: CompiledDeformation, change) -> None:
    """Make the compiled handle hand back ``change(solution)`` instead of its answer."""
    solve = comp._handle.solve

    def wrong(*a, **k) -> Solution:
        return change(solve(*a, **k))

    comp._handle.solve = wrong


@pytest.mark.parametrize("engine", ENGINES)
def test_a_wrong_answer_in_the_loop_is_still_refused(engine: str) -> None:
    refs, times, targets, plugins = _loop()
    comp = CompiledDeformation(refs[0], times, plugins, engine)
    good = comp.solve(refs[1], targets)
    assert good.info["feasibility"] <= answer.FEASIBILITY_TOL["interior-point/direct"]

    def moved(sol: Solution) -> Solution:  # one coordinate off by 1 mm: infeasible
        sol.x = sol.x.copy()
        sol.x[7] += 1e-3
        return sol

    _tamper(comp, moved)
    with pytest.raises(SolverFailedError, match="violates the constraints"):
        comp.solve(refs[2], targets)

    comp = CompiledDeformation(refs[0], times, plugins, engine)

    def wrong_duals(sol: Solution) -> Solution:  # the point kept, its multipliers wrong
        sol.ineq_duals = sol.ineq_duals + 1.0
        return sol

    _tamper(comp, wrong_duals)
    with pytest.raises(SolverFailedError, match="not optimal"):
        comp.solve(refs[2], targets)


def _close(a, b) -> None:
    a = a.toarray() if sp.issparse(a) else np.asarray(a, dtype=float)
    b = b.toarray() if sp.issparse(b) else np.asarray(b, dtype=float)
    assert a.shape == b.shape
    scale = max(float(np.abs(b).max(initial=0.0)), 1e-300)
    assert float(np.abs(a - b).max(initial=0.0)) <= 1e-12 * scale


@pytest.mark.parametrize("engine", ENGINES)
def test_the_compiled_program_equals_the_one_built_afresh(engine: str) -> None:
    """Dense BTD maps, the plugins' fast re-evaluation and the trusted matrix copies give
    the numbers of ``build_program`` on the same problem (a new reference each call)."""
    from btd_qp.problem import DeformationProblem
    from btd_qp.qp import build_program

    refs, times, targets, plugins = _loop()
    comp = CompiledDeformation(refs[0], times, plugins, engine)
    rng = np.random.default_rng(8)
    for ref in refs:
        tg = targets + rng.normal(scale=0.05, size=targets.shape)
        fast = comp._program(ref, tg)
        plain = build_program(DeformationProblem(ref, times, tg, layout=comp.layout), plugins)
        _close(fast.P, plain.P)
        _close(fast.q, plain.q)
        assert abs(fast.r0 - plain.r0) <= 1e-12 * max(abs(plain.r0), 1e-300)
        assert [b.kind for b in fast.blocks] == [b.kind for b in plain.blocks]
        for bf, bp in zip(fast.blocks, plain.blocks, strict=True):
            for x, y in zip(bf.mats + bf.vecs, bp.mats + bp.vecs, strict=True):
                _close(x, y)
        comp.solve(ref, tg)


@pytest.mark.skipif("reduced:daqp" not in available_methods(), reason="daqp is not installed")
def test_the_one_subproblem_stop_gives_clarabels_optimum_with_and_without_binding_cones() -> None:
    """A warm SQP subproblem without curvature term is a relaxation of the program: when its
    optimum lies in every cone it is the program's optimum (one subproblem). Checked in a
    loop where the cones bind in some calls (against a cold solve, the KKT residual and
    Clarabel, whose objective it may not exceed) and not in others (the closed form)."""
    refs, times, targets, _ = _loop()
    rng = np.random.default_rng(11)
    one, binding = 0, 0
    for speed in (6.0, 3.0):  # loose, then binding in some calls
        plugins = [VelocityBound(speed), SoftTargets(10.0)]
        comp = CompiledDeformation(refs[0], times, plugins, "reduced:daqp")
        comp._handle.closed_form_first = False  # the SQP itself (the closed form's stop:
        # tests/test_reduced.py)
        exact = CompiledDeformation(refs[0], times, plugins, "direct:clarabel")
        for i in range(8):
            ref = refs[i % len(refs)]
            tg = targets + rng.normal(scale=0.3, size=targets.shape)
            res = comp.solve(ref, tg)
            one += res.info["sqp_iterations"] == 1
            # the answer without the cones: where it keeps the bound, it is the optimum
            free = deform(ref, times, tg, constraints=[SoftTargets(10.0)])
            scale = max(1.0, float(np.abs(free.displacements).max()))
            if plugins[0].violation(free.trajectory) <= 0:
                err = np.abs(res.displacements - free.displacements).max()
                assert err <= 1e-9 * scale
                continue
            binding += 1
            # the same as a cold solve, a KKT point, and no worse than Clarabel (whose answers
            # on this problem are accurate to ~1e-5 only)
            cold = deform(ref, times, tg, "reduced:daqp", constraints=plugins)
            assert np.abs(res.displacements - cold.displacements).max() <= 1e-9 * scale
            assert res.info["optimality"] <= 1e-9
            ref_res = exact.solve(ref, tg)
            assert np.abs(res.displacements - ref_res.displacements).max() <= 1e-4 * scale
            assert res.objective <= ref_res.objective * (1 + 1e-12)
    assert one > 0  # the shortcut was taken
    assert binding > 0  # and the cones bound in some of the calls


def _numba_available() -> bool:
    from btd_qp import _accel

    return _accel.installed()


@pytest.mark.skipif(not _numba_available(), reason="numba is not installed")
@pytest.mark.parametrize("engine", ENGINES)
def test_the_compiled_check_equals_the_numpy_check(engine: str) -> None:
    """Every array and verdict of the check in numba mode equals the numpy path's (to 1e-12
    relative), on right answers and on wrong ones (moved point, wrong multipliers)."""
    from btd_qp import _check_kernels

    refs, times, targets, plugins = _loop()
    for bounds in (plugins, [VelocityBound(2.5), SoftTargets(10.0)], [SoftTargets(10.0)]):
        comp = CompiledDeformation(refs[0], times, bounds, engine)
        captured = []
        accept_of = answer.accept

        def spy(program, sol, *a, _accept=accept_of, _out=captured, **k):
            _out.append((program, sol))
            return _accept(program, sol, *a, **k)

        import btd_qp.compiled as compiled_module

        compiled_module.accept = spy
        try:
            for ref in refs:
                comp.solve(ref, targets)
        finally:
            compiled_module.accept = accept_of
        for program, sol in captured:
            variants = [sol.x, sol.x + 1e-3 * np.sin(np.arange(sol.x.size))]
            for x in variants:
                a = answer._Evaluation(program, x)
                b = answer._Evaluation(program, x, _check_kernels)
                names = ("lin_signed", "lin_res", "lin_scale", "lin_rel")
                names += ("cone_X", "cone_t", "cone_xnorm", "cone_res", "cone_scale", "cone_rel")
                for name in names:
                    _close(getattr(b, name), getattr(a, name))
                assert a.xmax == b.xmax
                assert a.relative()[0] == pytest.approx(b.relative()[0], rel=1e-12, abs=0)
                for mu_shift in (0.0, 1.0):
                    wrong = Solution(
                        x,
                        sol.status,
                        eq_duals=sol.eq_duals,
                        ineq_duals=None if sol.ineq_duals is None else sol.ineq_duals + mu_shift,
                        cone_duals=sol.cone_duals,
                    )
                    ka, kb = a.kkt_error(wrong), b.kkt_error(wrong)
                    assert (ka is None) == (kb is None)
                    if ka is not None:
                        assert kb == pytest.approx(ka, rel=1e-12, abs=1e-300)


@pytest.mark.skipif(not _numba_available(), reason="numba is not installed")
@pytest.mark.parametrize("engine", ENGINES)
def test_a_wrong_answer_is_refused_by_the_compiled_check_too(engine, monkeypatch) -> None:
    monkeypatch.setenv("BTD_QP_ACCELERATOR", "numba")
    test_a_wrong_answer_in_the_loop_is_still_refused(engine)
    assert answer._kernels() is not None


@pytest.mark.skipif(not _numba_available(), reason="numba is not installed")
@pytest.mark.parametrize("d", [2, 3])
def test_the_compiled_curvature_design_equals_the_numpy_one(d: int, monkeypatch) -> None:
    from btd_qp.constraints import _kernels

    rng = np.random.default_rng(10 + d)
    for trial in range(60):
        k, P, n = rng.integers(1, 5), rng.integers(1, 4), rng.integers(1, 8)
        v = rng.normal(size=(k, P, n, d)) + 1.5 * rng.normal(size=(1, 1, 1, d))
        if trial % 5 == 0:
            v[0, 0, 0] = 0.0  # a zero velocity point: a zero candidate
        speed = np.linalg.norm(v, axis=-1)
        unit = np.where(speed[..., None] > 0, v / np.where(speed > 0, speed, 1.0)[..., None], 0)
        dirs, along = _best_directions(v, unit)
        kd, ka, top = _kernels.best_directions(np.ascontiguousarray(v).reshape(-1, n, d))
        np.testing.assert_allclose(kd.reshape(dirs.shape), dirs, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(ka.reshape(along.shape), along, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(top.reshape(k, P), speed.max(axis=2), rtol=1e-14)
    # the plugin's terms in numba mode equal those of the numpy path
    refs, times, _, _ = _loop()
    from btd_qp.plugin import FormulationContext
    from btd_qp.problem import DeformationProblem

    plugin = CurvatureBound(1.0, subdivisions=2)
    ctx = FormulationContext(DeformationProblem(refs[1], times, refs[1](times)))
    plain = plugin.terms(ctx)
    monkeypatch.setenv("BTD_QP_ACCELERATOR", "numba")
    fast = plugin.terms(ctx)
    for a, b in zip(fast.inequalities, plain.inequalities, strict=True):
        _close(a.matrix, b.matrix)
        _close(a.rhs, b.rhs)
    for a, b in zip(fast.cones, plain.cones, strict=True):
        _close(a.g, b.g)
        _close(a.e, b.e)
