"""The compiled re-solve's identity shortcuts against in-place edits (review of issue 13).

Each test changes the numbers of an object the compiled path has seen before *in place*
(the targets array, a trajectory's control points or breakpoints through a writable base,
a plugin's right-hand side) and compares the re-solve with a fresh :func:`btd_qp.deform`:
the same answer, or a refusal, never the answer of the old numbers.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from btd_qp import available_methods, deform
from btd_qp.compiled import CompiledDeformation
from btd_qp.constraints import CurvatureBound, SoftTargets, VelocityBound
from btd_qp.exceptions import InvalidInputError
from btd_qp.plugin import Constraint, ConstraintTerms, LinearRows
from btd_qp.trajectory import PiecewiseBezier

from .test_compiled_resolve import MODES
from .test_constraints_problems import gentle_reference, inner_targets

pytestmark = pytest.mark.skipif(
    "direct:clarabel" not in available_methods(), reason="clarabel is not installed"
)
METHOD = "direct:clarabel"


def _plugins() -> list[Constraint]:
    return [CurvatureBound(1.0), VelocityBound(2.0), SoftTargets(10.0)]


def _close(a: PiecewiseBezier, b: PiecewiseBezier) -> bool:
    return bool(np.allclose(a.control_points, b.control_points, atol=1e-5, rtol=1e-5))


@pytest.mark.parametrize("mode", MODES)
def test_targets_changed_in_place_give_the_fresh_answer(monkeypatch, mode: str) -> None:
    monkeypatch.setenv("BTD_QP_ACCELERATOR", mode)
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    T = targets.copy()
    comp = CompiledDeformation(traj, times, _plugins(), METHOD)
    comp.solve(traj, T)
    T[:, 1] *= -0.5  # the same array object, new numbers
    got = comp.solve(traj, T)
    want = deform(traj, times, T.copy(), constraints=_plugins(), method=METHOD)
    assert _close(got.trajectory, want.trajectory)
    T[0, 0] = np.nan  # and a NaN written in place is refused, in both modes
    with pytest.raises(InvalidInputError, match="NaN"):
        comp.solve(traj, T)


@pytest.mark.parametrize("mode", MODES)
def test_control_points_changed_through_a_writable_base(monkeypatch, mode: str) -> None:
    """``PiecewiseBezier(..., copy=False)`` marks the view read-only, not its base: the
    same trajectory object can come back with other control points."""
    monkeypatch.setenv("BTD_QP_ACCELERATOR", mode)
    ref = gentle_reference()
    times, targets = inner_targets(ref)
    base = ref.control_points.copy()
    traj = ref.with_control_points(base[...])  # copy=False: a read-only view of base
    comp = CompiledDeformation(traj, times, _plugins(), METHOD)
    comp.solve(traj, targets)
    base[..., 1] += 0.2  # the trajectory's control points, changed in place
    got = comp.solve(traj, targets)
    fresh = PiecewiseBezier(base.copy(), ref.breakpoints)
    want = deform(fresh, times, targets, constraints=_plugins(), method=METHOD)
    assert _close(got.trajectory, want.trajectory)


@pytest.mark.parametrize("mode", MODES)
def test_breakpoints_changed_through_a_writable_base_are_refused(monkeypatch, mode) -> None:
    monkeypatch.setenv("BTD_QP_ACCELERATOR", mode)
    ref = gentle_reference()
    times, targets = inner_targets(ref)
    bp = ref.breakpoints.copy()
    traj = PiecewiseBezier(ref.control_points.copy(), bp[...], copy=False)
    comp = CompiledDeformation(traj, times, _plugins(), METHOD)
    comp.solve(traj, targets)
    bp[-1] += 1.0  # the last segment now lasts 1 s longer: not the compiled layout
    with pytest.raises(InvalidInputError, match="breakpoints"):
        comp.solve(traj, targets)


class OwnFloor(Constraint):
    """``y ≥ floor`` on every control point, its right-hand side an array it keeps and
    hands out itself (a third-party plugin that updates its arrays in place)."""

    kind = "linear"

    def __init__(self, floor: float, uses_targets: bool) -> None:
        self.floor = floor
        self.uses_targets = uses_targets
        self.rhs: np.ndarray | None = None

    def terms(self, ctx):
        y = ctx.control_points().select(..., 1)
        if self.rhs is None:
            self.rhs = np.empty(y.offset.shape)
        self.rhs[:] = y.offset - self.floor  # in place: the same object every call
        return ConstraintTerms(inequalities=[LinearRows(-y.matrix, self.rhs)])

    def violation(self, trajectory, problem=None):
        return float(self.floor - trajectory.sample(2000)[1][:, 1].min())


@pytest.mark.parametrize("mode", MODES)
def test_a_plugin_that_rewrites_its_right_hand_side_in_place(monkeypatch, mode: str) -> None:
    """Re-evaluated every call (it reads the targets), the plugin hands back the same vector
    object with new numbers: the solver and the check take the new ones."""
    monkeypatch.setenv("BTD_QP_ACCELERATOR", mode)
    ref = gentle_reference()
    times, targets = inner_targets(ref)
    plugin = OwnFloor(-0.5, uses_targets=True)
    comp = CompiledDeformation(ref, times, [plugin, SoftTargets(10.0)], METHOD)
    comp.solve(ref, targets)
    plugin.floor = 0.1  # binding now (the targets pull one point to y < 0)
    got = comp.solve(ref, targets)
    want = deform(
        ref, times, targets, constraints=[OwnFloor(0.1, True), SoftTargets(10.0)], method=METHOD
    )
    assert _close(got.trajectory, want.trajectory)
    assert got.trajectory.sample(500)[1][:, 1].min() >= 0.1 - 1e-6


class Picky(Constraint):
    """``y ≥ floor`` on every control point; refuses (NaN in its rows) a reference whose
    first control point has ``x > 0.5`` (a plugin that raises for some references)."""

    kind = "linear"
    uses_targets = False

    def __init__(self, floor: float) -> None:
        self.floor = floor

    def terms(self, ctx):
        y = ctx.control_points().select(..., 1)
        bad = ctx.reference.control_points[0, 0, 0] > 0.5
        rhs = y.offset - self.floor + (np.nan if bad else 0.0)
        return ConstraintTerms(inequalities=[LinearRows(-y.matrix, rhs)])

    def violation(self, trajectory, problem=None):
        return float(self.floor - trajectory.sample(2000)[1][:, 1].min())


@pytest.mark.parametrize("mode", MODES)
def test_a_refused_reference_leaves_nothing_behind(monkeypatch, mode: str) -> None:
    """A re-solve refused while its plugins are evaluated, then the previous reference again
    (a planner's fallback): the answer of that reference, not a mix with the refused one."""
    monkeypatch.setenv("BTD_QP_ACCELERATOR", mode)
    ref = gentle_reference()
    times, targets = inner_targets(ref)
    plugins = [OwnFloor(-0.2, uses_targets=False), Picky(-0.2), SoftTargets(10.0)]
    comp = CompiledDeformation(ref, times, plugins, METHOD)
    comp.solve(ref, targets)
    moved = ref.with_control_points(ref.control_points + np.array([1.0, 0.3]))
    with pytest.raises(InvalidInputError, match="NaN"):
        comp.solve(moved, targets)
    got = comp.solve(ref, targets)
    fresh = [OwnFloor(-0.2, uses_targets=False), Picky(-0.2), SoftTargets(10.0)]
    want = deform(ref, times, targets, constraints=fresh, method=METHOD)
    assert _close(got.trajectory, want.trajectory)


@pytest.mark.parametrize("mode", MODES)
def test_targets_in_any_layout_give_the_same_answer(monkeypatch, mode: str) -> None:
    """The fused BTD data (numba mode) takes C-ordered float64 targets only; Fortran-ordered,
    strided or integer-valued targets take the numpy path: the same answer either way."""
    monkeypatch.setenv("BTD_QP_ACCELERATOR", mode)
    ref = gentle_reference()
    times, targets = inner_targets(ref)
    comp = CompiledDeformation(ref, times, _plugins(), METHOD)
    want = comp.solve(ref, targets).trajectory
    wide = np.zeros((targets.shape[0], 2 * targets.shape[1]))
    wide[:, ::2] = targets
    for variant in (np.asfortranarray(targets), wide[:, ::2], targets.tolist()):
        assert _close(comp.solve(ref, variant).trajectory, want)
    rounded = np.round(targets)
    got = comp.solve(ref, rounded.astype(np.int64)).trajectory
    assert _close(got, comp.solve(ref, rounded).trajectory)


def test_two_compiled_deformations_in_two_threads() -> None:
    """The answer check's plans are cached module-wide (the last one by identity): two
    CompiledDeformations re-solving at once in two threads get their own answers."""
    import threading

    ref = gentle_reference()
    times, targets = inner_targets(ref)
    rng = np.random.default_rng(5)
    sets = [targets + rng.normal(scale=0.1, size=targets.shape) for _ in range(20)]
    configs = [_plugins(), [CurvatureBound(0.6), VelocityBound(1.5), SoftTargets(3.0)]]
    want = [
        [deform(ref, times, t, constraints=c, method=METHOD).trajectory for t in sets]
        for c in configs
    ]
    comps = [CompiledDeformation(ref, times, c, METHOD) for c in configs]
    got: list[list] = [[], []]
    errors: list[BaseException] = []

    def run(j: int) -> None:
        try:
            for _ in range(3):
                got[j] += [comps[j].solve(ref, t).trajectory for t in sets]
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(j,)) for j in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for j in range(2):
        assert all(_close(g, w) for g, w in zip(got[j], want[j] * 3, strict=True))


class MovingPick(Constraint):
    """``x_j ≤ cap`` for one unknown ``j``, the matrix built each call on index arrays that
    are read-only views of arrays this plugin rewrites in place (its pattern moves with
    ``pick``): a new matrix object whose index arrays are the same objects as last time."""

    kind = "linear"
    uses_targets = True

    def __init__(self, pick: int, cap: float) -> None:
        self.cap = cap
        self._ind = np.array([pick], dtype=np.int32)
        self._ptr = np.array([0, 1], dtype=np.int32)
        self.ind_view, self.ptr_view = self._ind[:], self._ptr[:]
        self.ind_view.setflags(write=False)
        self.ptr_view.setflags(write=False)

    def pick(self, j: int) -> None:
        self._ind[0] = j  # the base: the views change with it

    def terms(self, ctx):
        mat = sp.csr_matrix((np.ones(1), self.ind_view, self.ptr_view), shape=(1, ctx.n_vars))
        return ConstraintTerms(inequalities=[LinearRows(mat, np.array([self.cap]))])

    def violation(self, trajectory, problem=None):
        return 0.0


def test_a_pattern_changed_through_shared_index_views_is_seen(monkeypatch) -> None:
    ref = gentle_reference()
    times, targets = inner_targets(ref)
    n = ref.control_points.size
    # the y coordinates of the control points in the middle (the swerve moves them most)
    j0, j1 = 2 * (n // 4) + 1, 2 * (n // 4) + 3
    plugin = MovingPick(j0, 0.0)
    comp = CompiledDeformation(ref, times, [plugin, SoftTargets(10.0)], METHOD)
    comp.solve(ref, targets)
    plugin.pick(j1)
    got = comp.solve(ref, targets)
    want = deform(
        ref, times, targets, constraints=[MovingPick(j1, 0.0), SoftTargets(10.0)], method=METHOD
    )
    assert _close(got.trajectory, want.trajectory)


class BufferedRow(Constraint):
    """``a x_j ≤ 0``: a new matrix object each call, on a data buffer the plugin rewrites in
    place (so the matrix of last time changes with it)."""

    kind = "linear"
    uses_targets = True

    def __init__(self, j: int, a: float) -> None:
        self.j = j
        self.data = np.array([a])

    def terms(self, ctx):
        mat = sp.csr_matrix(
            (self.data, np.array([self.j], dtype=np.int32), np.array([0, 1], dtype=np.int32)),
            shape=(1, ctx.n_vars),
        )
        return ConstraintTerms(inequalities=[LinearRows(mat, np.zeros(1))])

    def violation(self, trajectory, problem=None):
        return 0.0


@pytest.mark.parametrize("mode", MODES)
def test_a_matrix_on_a_buffer_rewritten_in_place_is_seen(monkeypatch, mode: str) -> None:
    monkeypatch.setenv("BTD_QP_ACCELERATOR", mode)
    ref = gentle_reference()
    times, targets = inner_targets(ref)
    n = ref.control_points.size
    j = 2 * (n // 4) + 1
    plugin = BufferedRow(j, 1.0)  # y_j ≤ 0
    comp = CompiledDeformation(ref, times, [plugin, SoftTargets(10.0)], METHOD)
    comp.solve(ref, targets)
    plugin.data[0] = -1.0  # y_j ≥ 0 now, written into the buffer of the last matrix too
    got = comp.solve(ref, targets)
    fresh = [BufferedRow(j, -1.0), SoftTargets(10.0)]
    want = deform(ref, times, targets, constraints=fresh, method=METHOD)
    assert _close(got.trajectory, want.trajectory)
