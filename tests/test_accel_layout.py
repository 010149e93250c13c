"""The compiled assembly of the layout and the problem (numba) equals the numpy one.

``DeformationLayout`` writes ``A`` straight into CSR arrays, and ``DeformationProblem`` forms
the field of vectors, the joint rows' ``H = −C Q`` and the cost; with the compiled kernels on
(``BTD_QP_ACCELERATOR=numba``) each is one compiled pass. Both paths must give the same
matrix (entries, structure, row scales, banded-order keys) and the same numbers, to 1e-12
relative; the cost is also checked against ``Σ_c ε_cᵀ M ε_c`` with the sparse ``M``.
"""

from __future__ import annotations

import numpy as np
import pytest

from btd_qp import DeformationProblem, _accel
from btd_qp.exceptions import SingularLayoutError
from btd_qp.problem import DeformationLayout, block_diagonal

from .conftest import random_curve
from .test_accel import CLOSED_FORM_LAYOUTS, _closed_form_case, numba_only


def _build(monkeypatch, mode: str, degree: int, options: dict, kind: str, k: int):
    monkeypatch.setenv(_accel.ENV, mode)
    layout, problem = _closed_form_case(degree, options, kind, seed=3 * degree + k, k=k)
    assert (_accel.band_kernels(layout.n_control + layout.n_rows) is None) == (mode == "numpy")
    return layout, problem


def _close(got: np.ndarray, want: np.ndarray) -> None:
    assert got.shape == want.shape
    assert np.abs(got - want).max(initial=0.0) <= 1e-12 * np.abs(want).max(initial=1e-300)


@numba_only
@pytest.mark.parametrize("k", [2, 40])
@pytest.mark.parametrize(
    ("degree", "options", "kind"),
    [
        *CLOSED_FORM_LAYOUTS,
        (2, {"soft_weight": 3.0}, "square"),
        (3, {"continuity": "parametric"}, "free"),
    ],
)
def test_compiled_layout_and_problem_equal_numpy(monkeypatch, degree, options, kind, k) -> None:
    slow, p_slow = _build(monkeypatch, "numpy", degree, options, kind, k)
    fast, p_fast = _build(monkeypatch, "numba", degree, options, kind, k)
    # the same CSR arrays (structure exactly, entries to 1e-12), row scales and keys
    for name in ("indices", "indptr"):
        np.testing.assert_array_equal(getattr(fast.A, name), getattr(slow.A, name))
    assert fast.A.indices.dtype == slow.A.indices.dtype
    _close(fast.A.data, slow.A.data)
    _close(fast.row_scale, slow.row_scale)
    np.testing.assert_array_equal(fast._row_key, slow._row_key)
    assert [(b.kind, b.start, b.stop) for b in fast.blocks] == [
        (b.kind, b.start, b.stop) for b in slow.blocks
    ]
    # the row maxima are those of the matrix itself (an independent reduction)
    dense = slow.A.toarray()
    _close(fast._row_max, np.abs(dense).max(axis=1))
    # the problem: field of vectors (against evaluating the curve), H, the cost
    _close(p_fast.vectors, p_slow.vectors)
    _close(p_fast.vectors, p_slow.targets - p_slow.trajectory(p_slow.target_times))
    _close(p_fast.equality_rhs(), p_slow.equality_rhs())
    eps = np.random.default_rng(k).normal(size=p_slow.trajectory.control_points.shape)
    want = p_slow.cost(eps)
    assert abs(p_fast.cost(eps) - want) <= 1e-12 * abs(want)
    flat = eps.reshape(-1, 2)
    gram = block_diagonal(slow.cost_blocks)  # M without the soft-target penalty
    direct = sum(float(flat[:, c] @ (gram @ flat[:, c])) for c in range(2))
    soft = slow.soft_index
    if soft.size:  # w_j ||S_ε(α(t_j)) − T_j||², from the evaluation rows
        res = slow.J[soft] @ flat - p_slow.vectors[soft]
        direct += float(np.sum(slow.target_weights[soft] * np.sum(res**2, axis=1)))
    assert abs(p_fast.cost(eps) - direct) <= 1e-12 * abs(direct)
    # a non-contiguous eps takes the numpy path with the same value
    wide = np.repeat(eps, 2, axis=2)[:, :, ::2]
    assert abs(p_fast.cost(wide) - want) <= 1e-12 * abs(want)


@pytest.mark.parametrize("mode", ["numpy", pytest.param("numba", marks=numba_only)])
def test_same_instant_targets_found_in_any_order(monkeypatch, mode) -> None:
    """The check of hard targets at the same instant, with the times in order (no sort) and
    shuffled (sorted first): the same error."""
    monkeypatch.setenv(_accel.ENV, mode)
    traj = random_curve(np.random.default_rng(0), 30, 3)
    bp = traj.breakpoints
    times = 0.5 * (bp[:-1] + bp[1:])
    times = np.r_[times[:10], times[9], times[10:]]  # target 10 repeats target 9
    for order in (np.arange(times.size), np.random.default_rng(1).permutation(times.size)):
        with pytest.raises(SingularLayoutError, match="same instant"):
            DeformationLayout(bp, times[order], 3)
    fine = DeformationLayout(bp, np.delete(times, 10)[::-1], 3)  # reversed: sorted first
    problem = DeformationProblem(traj, fine.target_times, traj(fine.target_times), layout=fine)
    assert np.abs(problem.vectors).max() <= 1e-12 * np.abs(traj.control_points).max()


def _address(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]


def _factors(system) -> np.ndarray:
    """The banded LU factors of a system (of ``A`` when square, else of ``D``)."""
    return (system._square or system._banded).lu


def _band_address(system) -> int:
    """Where the factors of a banded system start (the band buffer)."""
    return _address(_factors(system))


def _square_cases(*seeds: int, k: int = 50):
    """Square layouts of the same size but different numbers (different factors)."""
    return [_closed_form_case(2, {}, "square", seed=s, k=k) for s in seeds]


@pytest.mark.parametrize("mode", ["numpy", pytest.param("numba", marks=numba_only)])
def test_spare_band_is_reused_only_when_free(monkeypatch, mode) -> None:
    """The square factorisation (LAPACK's or the compiled one) refills the band buffer of the
    last system once it is discarded, never one whose factors are alive: every system keeps
    its own answer, equal to that of a fresh buffer."""
    import gc

    from btd_qp import KKTSystem, kkt

    monkeypatch.setenv(_accel.ENV, mode)
    monkeypatch.setattr(kkt, "_SPARE", [])
    (layout, problem), (other, _) = _square_cases(5, 7)
    small, p_small = _closed_form_case(2, {}, "square", seed=6, k=30)
    first = KKTSystem(layout)
    want = first.solve(problem)
    kept = first._square.lu.copy()
    second = KKTSystem(other)  # first alive: a buffer of its own
    assert not np.shares_memory(first._square.lu, second._square.lu)
    freed = _band_address(second)
    del second
    gc.collect()
    third = KKTSystem(small)  # smaller: the free buffer of the second refilled
    assert _band_address(third) == freed
    np.testing.assert_array_equal(first._square.lu, kept)  # untouched
    for got, ref in zip(first.solve(problem), want, strict=True):
        np.testing.assert_array_equal(got, ref)
    monkeypatch.setattr(kkt, "_SPARE", [])  # a fresh buffer: the same factors and answer
    fresh = KKTSystem(small)
    assert _band_address(fresh) != _band_address(third)
    np.testing.assert_array_equal(third._square.lu, fresh._square.lu)
    for got, ref in zip(third.solve(p_small), fresh.solve(p_small), strict=True):
        np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("mode", ["numpy", pytest.param("numba", marks=numba_only)])
def test_a_band_above_the_cap_is_freed_not_kept(monkeypatch, mode) -> None:
    """The pool keeps a discarded system's band only up to ``_SPARE_MAX`` elements: a larger
    one is freed with its system (a huge solve does not hold its memory), a smaller one is
    kept and reused."""
    import gc

    from btd_qp import KKTSystem, kkt

    monkeypatch.setenv(_accel.ENV, mode)
    monkeypatch.setattr(kkt, "_SPARE", [])
    small, _ = _closed_form_case(2, {}, "square", seed=3, k=30)
    large, _ = _closed_form_case(2, {}, "square", seed=4, k=60)
    KKTSystem(large)  # made and dropped, uncapped: its band is kept; its size
    gc.collect()
    (band,) = kkt._SPARE
    size = band.size
    monkeypatch.setattr(kkt, "_SPARE", [])
    monkeypatch.setattr(kkt, "_SPARE_MAX", size - 1)
    big = KKTSystem(large)
    del big
    gc.collect()
    assert kkt._SPARE == []  # above the cap: freed
    kept = KKTSystem(small)
    address = _band_address(kept)
    del kept
    gc.collect()
    assert len(kkt._SPARE) == 1 and kkt._SPARE[0].size <= size - 1  # under the cap: kept
    again = KKTSystem(small)
    assert _band_address(again) == address  # and reused


@pytest.mark.parametrize("mode", ["numpy", pytest.param("numba", marks=numba_only)])
def test_two_live_systems_never_share_or_overwrite_a_band(monkeypatch, mode) -> None:
    """Systems alive at once each own their band, however many are made and dropped between
    them: the factors of both stay bit for bit those they were made with, and so do their
    answers (each equal to a system built on a fresh buffer)."""
    import gc

    from btd_qp import KKTSystem, kkt

    monkeypatch.setenv(_accel.ENV, mode)
    monkeypatch.setattr(kkt, "_SPARE", [])
    free = [_closed_form_case(3, {}, "free", seed=s, k=50) for s in (15, 16)]
    cases = _square_cases(11, 12, 13, 14) + free  # banded LU of A, and of D
    a, b = KKTSystem(cases[0][0]), KKTSystem(cases[4][0])
    kept = [_factors(s).copy() for s in (a, b)]
    answers = [s.solve(c[1]) for s, c in zip((a, b), cases[::4], strict=True)]
    assert not np.shares_memory(_factors(a), _factors(b))
    for layout, _ in (cases[1:4] + cases[5:]) * 2:  # made and dropped while a and b live
        temp = KKTSystem(layout)
        for live in (a, b):
            assert not np.shares_memory(_factors(temp), _factors(live))
        del temp
        gc.collect()
    for system, lu, (layout, problem), want in zip((a, b), kept, cases[::4], answers, strict=True):
        np.testing.assert_array_equal(_factors(system), lu)
        monkeypatch.setattr(kkt, "_SPARE", [])
        fresh = KKTSystem(layout)
        np.testing.assert_array_equal(_factors(fresh), lu)
        for got, ref in zip(system.solve(problem), want, strict=True):
            np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("mode", ["numpy", pytest.param("numba", marks=numba_only)])
def test_factors_kept_past_their_system_keep_the_band(monkeypatch, mode) -> None:
    """The band comes back only when no array made from it is left, not when its system
    goes: factors (or views of them) kept after the system is dropped, or a system kept
    alive by a reference cycle until a collection, are never refilled."""
    import gc

    from btd_qp import KKTSystem, kkt

    monkeypatch.setenv(_accel.ENV, mode)
    monkeypatch.setattr(kkt, "_SPARE", [])
    (layout, _), (other, _) = _square_cases(21, 22)
    system = KKTSystem(layout)
    lu = system._square.lu
    view = system._square.lu.T[1:]  # a view of a view (the compiled solve takes lu.T)
    kept = lu.copy()
    held = _band_address(system)
    del system
    gc.collect()
    assert kkt._SPARE == []  # still lent: the factors live
    again = KKTSystem(other)
    assert not np.shares_memory(again._square.lu, lu)
    np.testing.assert_array_equal(lu, kept)
    np.testing.assert_array_equal(view, kept.T[1:])
    del lu
    gc.collect()
    assert kkt._SPARE == []  # the view still holds it
    mine = {held, _band_address(again)}
    del view, again
    gc.collect()
    assert len(kkt._SPARE) == 1 and _address(kkt._SPARE[0]) in mine  # both back, one kept
    cyclic = KKTSystem(layout)
    held = _band_address(cyclic)
    assert held in mine and kkt._SPARE == []
    cyclic.loop = cyclic  # alive until the collector finds the cycle
    gc.disable()
    try:
        del cyclic
        unrelated = KKTSystem(other)  # the cycle still holds the band: a buffer of its own
    finally:
        gc.enable()
    assert _band_address(unrelated) != held
    gc.collect()  # the cycle's band back (the pool keeps one of the same size)
    assert len(kkt._SPARE) == 1
    np.testing.assert_array_equal(unrelated._square.lu, KKTSystem(other)._square.lu)


@pytest.mark.parametrize("mode", ["numpy", pytest.param("numba", marks=numba_only)])
def test_systems_built_in_threads_keep_their_own_bands(monkeypatch, mode) -> None:
    """Threads building and solving systems at once (the compiled kernels release the GIL)
    each take a band of their own: every answer is, bit for bit, the one solved alone."""
    from concurrent.futures import ThreadPoolExecutor

    from btd_qp import KKTSystem, kkt

    monkeypatch.setenv(_accel.ENV, mode)
    monkeypatch.setattr(kkt, "_SPARE", [])
    cases = _square_cases(41, 42, 43, 44)
    want = [KKTSystem(layout).solve(problem) for layout, problem in cases]

    def work(i: int) -> bool:
        layout, problem = cases[i % len(cases)]
        same = True
        for _ in range(6):
            system = KKTSystem(layout)
            got = system.solve(problem)
            same &= all(map(np.array_equal, got, want[i % len(cases)]))
        return same

    with ThreadPoolExecutor(4) as pool:
        assert all(pool.map(work, range(8)))


@numba_only
def test_answers_never_share_memory_with_the_reused_workspace(monkeypatch) -> None:
    """The compiled square solve's workspace is reused call after call; answers solved one
    after another, by one system and by several, are each their own: the earlier ones stay
    as they were when later ones are solved, and none shares memory with another, with the
    workspace or with the factors."""
    from btd_qp import KKTSystem, kkt

    monkeypatch.setenv(_accel.ENV, "numba")
    monkeypatch.setattr(kkt, "_SPARE_T", [])
    cases = _square_cases(31, 32, 33)
    systems = [KKTSystem(layout) for layout, _ in cases]
    answers = [s.solve_problem(c[1]) for s, c in zip(systems, cases, strict=True)]
    kept = [[a.copy() for a in ans[:2]] for ans in answers]
    (work,) = kkt._SPARE_T
    for system, (_, problem) in zip(systems[::-1], cases[::-1], strict=True):
        answers.append(system.solve_problem(problem))
    assert [_address(w) for w in kkt._SPARE_T] == [_address(work)]  # the same one reused
    assert not any(np.shares_memory(a, work) for ans in answers for a in ans if a is not None)
    for i, one in enumerate(answers):
        mine = [a for a in one if a is not None]  # ε, μ (one array) and the row residuals
        assert not any(np.shares_memory(a, s._square.lu) for a in mine for s in systems)
        for other in answers[i + 1 :]:
            theirs = [b for b in other if b is not None]
            assert not any(np.shares_memory(a, b) for a in mine for b in theirs)
    for ans, copies in zip(answers, kept, strict=False):
        for got, want in zip(ans[:2], copies, strict=True):
            np.testing.assert_array_equal(got, want)


@numba_only
@pytest.mark.parametrize("degree", [2, 3, 5])
@pytest.mark.parametrize("order", ["reversed", "sorted", "shuffled", "runs"])
def test_compiled_target_location_equals_numpy(monkeypatch, degree, order) -> None:
    """Segments, ``u`` and the Bernstein basis of targets anywhere, at the joints (the later
    segment), at both ends and just inside them, in any order (the search starts from the
    previous target's segment): the compiled pass gives numpy's numbers; the segments are
    ``searchsorted``'s, the basis sums to one and matches
    :func:`btd_qp.bernstein.bernstein_basis`."""
    from btd_qp.bernstein import bernstein_basis

    rng = np.random.default_rng(degree)
    bp = np.cumsum(np.r_[0.3, rng.uniform(0.1, 2.0, size=12)])
    times = np.r_[bp, bp[0] + 1e-15, bp[-1] - 1e-13, rng.uniform(bp[0], bp[-1], size=40)]
    times = {
        "reversed": times[::-1][::2],  # strided
        "sorted": np.sort(times),
        "shuffled": rng.permutation(times),
        "runs": np.r_[np.sort(times)[20:], np.sort(times)[:20], bp[::-3]],  # jumps both ways
    }[order]
    got = {}
    for mode in ("numpy", "numba"):
        monkeypatch.setenv(_accel.ENV, mode)
        lay = DeformationLayout(bp, times, degree, target_weights=0.0)
        got[mode] = (lay.target_segments, lay.target_u, lay.target_basis, lay.row_scale)
    for fast, slow in zip(got["numba"], got["numpy"], strict=True):
        assert fast.dtype == slow.dtype
        _close(fast, slow)
    seg, u, basis, _ = got["numba"]
    np.testing.assert_array_equal(seg, np.clip(np.searchsorted(bp, times, "right") - 1, 0, 11))
    _close(basis, bernstein_basis(degree, u))
    _close(basis.sum(axis=1), np.ones(times.size))


def test_abs_max_without_a_temporary_equals_numpy() -> None:
    """``max |a|`` from the extremes: numpy's ``np.abs(a).max(initial=0)``, NaN included."""
    from btd_qp.kkt import _abs_max

    rng = np.random.default_rng(0)
    cases = [rng.normal(size=(50, 3, 2)), -np.abs(rng.normal(size=7)), np.zeros((0, 2))]
    cases += [np.array([1.0, np.nan, -2.0]), np.array([-np.inf, 1.0]), np.zeros(4)]
    for a in cases:
        want = float(np.abs(a).max(initial=0.0))
        got = _abs_max(a)
        assert (np.isnan(got) and np.isnan(want)) or (got == want and np.signbit(got) == 0)
