"""The compiled re-solve's faster paths equal the straightforward ones, and still refuse.

Each shortcut of the real-time path (issue 13: limits in the loop ≤ 1 ms) is checked against
a plain or independent computation of the same thing, and the answer check behind it is
shown to still reject a wrong answer injected into the compiled loop.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from btd_qp import answer, available_methods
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
    # each matrix owns its arrays: editing one leaves the template alone
    assert fast.indices is not template.indices and fast.indptr is not template.indptr
    fast.indices[0] = 0
    assert template.indices is not fast.indices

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
