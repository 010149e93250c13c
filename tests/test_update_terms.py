"""The compiled path's fast plugin re-evaluation (``Constraint.update_terms``) equals ``terms``.

Each built-in fast path is checked against the straightforward ``terms(ctx)`` on a reference
that moves (new control points, same layout): every matrix and vector to 1e-12 relative, the
same term shapes, and matrices taken over from the previous call only where they are fixed.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from btd_qp import PiecewiseBezier, deform
from btd_qp.compiled import CompiledDeformation
from btd_qp.constraints import AccelerationBound, CurvatureBound, SoftTargets, VelocityBound
from btd_qp.plugin import Constraint, ConstraintTerms, FormulationContext, LinearRows
from btd_qp.problem import DeformationProblem

PLUGINS = [
    VelocityBound(2.5),
    VelocityBound(2.5, norm="inf"),
    AccelerationBound(3.0),
    AccelerationBound(3.0, norm="inf"),
    CurvatureBound(1.0),
    CurvatureBound(1.0, linear=True),
    CurvatureBound(0.8, subdivisions=3, linear=True, sides=6),
    CurvatureBound(0.8, subdivisions=2),
]


def _references(count: int) -> list[PiecewiseBezier]:
    """A gently curving path whose control points move a little each step (same layout)."""
    base = PiecewiseBezier.line([0.0, 0.0], [10.0, 0.0], 0.0, 8.0, k=4, degree=3)
    rng = np.random.default_rng(3)
    out = []
    for _ in range(count):
        cp = base.control_points.copy()
        cp[..., 1] += 0.3 * np.sin(cp[..., 0] / 3.0) + rng.normal(scale=0.02, size=cp.shape[:2])
        cp[1:, 0] = cp[:-1, -1]  # C0 at the joints
        out.append(PiecewiseBezier(cp, base.breakpoints))
    return out


def _context(ref: PiecewiseBezier) -> FormulationContext:
    times = np.array([2.0, 5.0])
    return FormulationContext(DeformationProblem(ref, times, ref(times)))


def _pairs(a: ConstraintTerms, b: ConstraintTerms):
    for ra, rb in zip(a.equalities + a.inequalities, b.equalities + b.inequalities, strict=True):
        yield ra.matrix, rb.matrix
        yield ra.rhs, rb.rhs
    for ca, cb in zip(a.cones, b.cones, strict=True):
        assert ca.dim == cb.dim
        yield from ((ca.F, cb.F), (ca.g, cb.g), (ca.c, cb.c), (ca.e, cb.e))


def _close(x, y) -> None:
    x = x.toarray() if sp.issparse(x) else np.asarray(x)
    y = y.toarray() if sp.issparse(y) else np.asarray(y)
    assert x.shape == y.shape
    scale = max(float(np.abs(y).max(initial=0.0)), 1e-300)
    assert float(np.abs(x - y).max(initial=0.0)) <= 1e-12 * scale


def _modes() -> list[str]:
    from btd_qp import _accel

    return ["numpy", "numba"] if _accel.installed() else ["numpy"]


@pytest.mark.parametrize("mode", _modes())
@pytest.mark.parametrize("plugin", PLUGINS, ids=repr)
def test_update_terms_equals_terms_on_a_moving_reference(
    plugin: Constraint, mode: str, monkeypatch
) -> None:
    """In both accelerator modes (numba: ``CurvatureBound``'s numbers in one compiled call)
    against ``terms`` in the numpy mode."""
    refs = _references(4)
    previous = plugin.terms(_context(refs[0]))
    for ref in refs[1:]:
        monkeypatch.setenv("BTD_QP_ACCELERATOR", mode)
        fast = plugin.update_terms(_context(ref), previous)
        monkeypatch.setenv("BTD_QP_ACCELERATOR", "numpy")
        plain = plugin.terms(_context(ref))
        assert len(fast.inequalities) == len(plain.inequalities)
        assert len(fast.cones) == len(plain.cones)
        for x, y in _pairs(fast, plain):
            _close(x, y)
        # the fixed matrices are taken over (no re-validation needed); vectors are new
        for new, old in zip(fast.cones, previous.cones, strict=True):
            assert new.F is old.F and new.c is old.c
        previous = fast


class _OnlyTerms(Constraint):
    """A third-party plugin implementing only today's methods (no fast path)."""

    uses_targets = False

    def __init__(self) -> None:
        self.calls = 0

    def terms(self, ctx: FormulationContext) -> ConstraintTerms:
        self.calls += 1
        y = ctx.control_points().select(..., 1)
        return ConstraintTerms(inequalities=[LinearRows(y.matrix, 5.0 - y.offset)])

    def violation(self, trajectory, problem=None) -> float:
        return float(trajectory.sample(500)[1][:, 1].max() - 5.0)


def test_compiled_limits_equal_a_fresh_compilation_and_compile_once() -> None:
    """Re-solves through the fast paths equal a CompiledDeformation built for each reference
    (which only calls ``terms``), to the solver tolerance; one compilation for the loop."""
    refs = _references(5)
    times = np.array([2.0, 5.0])

    def plugins():
        return [
            CurvatureBound(0.4),
            AccelerationBound(0.3),
            VelocityBound(1.35),
            SoftTargets(10.0),
            _OnlyTerms(),
        ]

    loop_plugins = plugins()
    comp = CompiledDeformation(refs[0], times, loop_plugins, "reduced:daqp")
    for i, ref in enumerate(refs):
        targets = ref(times) + np.array([[0.0, 0.6 * (-1) ** i], [0.0, -0.4]])
        res = comp.solve(ref, targets)
        fresh = CompiledDeformation(ref, times, plugins(), "reduced:daqp").solve(ref, targets)
        # the three limits bind: the deformation without them breaks each one
        free = deform(ref, times, targets, constraints=[SoftTargets(10.0)])
        assert all(c.violation(free.trajectory) > 0 for c in loop_plugins[:3])
        scale = float(np.abs(ref.control_points).max())
        err = np.abs(res.trajectory.control_points - fresh.trajectory.control_points).max()
        assert err <= 1e-9 * scale  # reduced:daqp's cones hold to a relative 1e-11
    assert comp.compilations == 1
    # the compilation and each new reference: the default update_terms calls terms
    assert loop_plugins[-1].calls == len(refs)


class _NewMatrixEachCall(Constraint):
    """A third-party plugin returning a new CSR matrix of the same pattern at every call,
    with whatever values it is told to (a NaN, a different pattern)."""

    uses_targets = False

    def __init__(self) -> None:
        self.scale = 1.0
        self.pattern: sp.csr_matrix | None = None

    def terms(self, ctx: FormulationContext) -> ConstraintTerms:
        y = ctx.control_points().select(..., 1)
        m = sp.csr_matrix(y.matrix)
        mat = self.pattern if self.pattern is not None else m
        mat = sp.csr_matrix(
            (self.scale * mat.data, mat.indices.copy(), mat.indptr.copy()), mat.shape
        )
        return ConstraintTerms(inequalities=[LinearRows(mat, 5.0 - y.offset)])

    def violation(self, trajectory, problem=None) -> float:
        return float(trajectory.sample(500)[1][:, 1].max() - 5.0)


def test_plugin_blocks_pattern_fast_path_still_checks_values_and_patterns() -> None:
    """A new matrix with last call's pattern has its values checked (a NaN is refused) and
    gives the blocks of the full check; a matrix of another pattern is checked in full."""
    from btd_qp.exceptions import InvalidInputError
    from btd_qp.qp import plugin_blocks

    ref = _references(1)[0]
    ctx = _context(ref)
    n = ctx.problem.n_vars
    plugin = _NewMatrixEachCall()
    known: dict = {}
    plugin_blocks(plugin, plugin.terms(ctx), n, 1.0, known)
    plugin.scale = 2.0
    terms = plugin.terms(ctx)
    fast = plugin_blocks(plugin, terms, n, 1.0, known)
    plain = plugin_blocks(plugin, terms, n, 1.0)
    assert fast[0].mats[0] is terms.inequalities[0].matrix  # the pattern fast path was taken
    for a, b in zip(fast, plain, strict=True):
        assert a.signature() == b.signature()
        assert (a.mats[0] != b.mats[0]).nnz == 0
        np.testing.assert_array_equal(a.vecs[0], b.vecs[0])
    plugin.scale = np.nan
    with pytest.raises(InvalidInputError, match="NaN or infinity"):
        plugin_blocks(plugin, plugin.terms(ctx), n, 1.0, known)
    # another pattern (one entry fewer) or shape: the full check, which refuses a NaN and
    # a wrong number of columns
    plugin.scale = 1.0
    good = terms.inequalities[0].matrix
    first = good.tocoo()
    fewer = sp.csr_matrix(([np.nan], ([first.row[0]], [first.col[0]])), shape=good.shape)
    assert 0 < fewer.nnz < good.nnz
    plugin.pattern = fewer
    with pytest.raises(InvalidInputError, match="NaN or infinity"):
        plugin_blocks(plugin, plugin.terms(ctx), n, 1.0, known)
    plugin.pattern = sp.csr_matrix(good[:, :-1])
    with pytest.raises(InvalidInputError, match="shape"):
        plugin_blocks(plugin, plugin.terms(ctx), n, 1.0, known)


def test_block_map_cache_equals_block_map() -> None:
    """The cached map (its offset by one batched product per segment) equals
    ``block_map``'s sparse product, on several references of one layout."""
    from btd_qp.constraints._common import BlockMapCache, block_map

    cache = BlockMapCache()
    rng = np.random.default_rng(5)
    blocks = rng.normal(size=(4, 5, 4))
    for ref in _references(3):
        cp = _context(ref).control_points()
        fast = cache.apply(cp, ("test",), lambda: blocks)
        plain = block_map(cp, blocks)
        assert fast.shape == plain.shape
        _close(fast.matrix, plain.matrix)
        _close(fast.offset, plain.offset)
        # the reference's own derived points (the map's offset is the value at ε = 0)
        _close(fast.offset, np.einsum("lij,ljd->lid", blocks, ref.control_points).ravel())


@pytest.mark.parametrize("mode", _modes())
def test_update_terms_refuses_a_reference_that_turns_back_as_terms_does(
    mode: str, monkeypatch
) -> None:
    """The compiled numbers' path names the same segment and piece as the design does."""
    from btd_qp.exceptions import ConfigurationError

    refs = _references(2)
    plugin = CurvatureBound(1.0)
    previous = plugin.terms(_context(refs[0]))
    cp = refs[1].control_points.copy()
    h = float(refs[1].durations[2])
    # segment 2 turns back: velocity control points (1, 0), (0, 1), (-1, 0) m/s, in no open
    # half-plane, so no direction has a positive floor there
    steps = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]) * (h / 3)
    cp[2, 1:] = cp[2, 0] + np.cumsum(steps, axis=0)
    cp[3] += cp[2, -1] - cp[3, 0]  # C0 at the joint
    back = PiecewiseBezier(cp, refs[1].breakpoints)
    monkeypatch.setenv("BTD_QP_ACCELERATOR", "numpy")
    with pytest.raises(ConfigurationError) as plain:
        plugin.terms(_context(back))
    monkeypatch.setenv("BTD_QP_ACCELERATOR", mode)
    with pytest.raises(ConfigurationError) as fast:
        plugin.update_terms(_context(back), previous)
    assert "segment 2 (piece 0 of 1)" in str(plain.value)
    assert str(fast.value) == str(plain.value)


def test_the_trusted_block_is_the_dataclass_block() -> None:
    """``qp._block`` (the compiled path's blocks) has every field of ``Block(...)``, stays
    frozen and computes its row norms the same way."""
    import dataclasses

    from btd_qp.qp import Block, _block

    mat = sp.random(6, 9, density=0.4, format="csr", random_state=3)
    cmat = sp.csr_matrix((3, 9))
    vecs = (np.arange(6.0), np.ones(3))
    plain = Block("soc", "P", (mat, cmat), vecs, dim=2, name="n")
    fast = _block("soc", "P", (mat, cmat), vecs, dim=2, name="n")
    for f in dataclasses.fields(Block):
        a, b = getattr(fast, f.name), getattr(plain, f.name)
        if isinstance(b, tuple):  # the same objects in the same order
            assert len(a) == len(b) and all(x is y for x, y in zip(a, b, strict=True))
        else:
            assert a == b
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.kind = "eq"  # type: ignore[misc]
    np.testing.assert_array_equal(fast.row_norms, plain.row_norms)
    assert fast.signature() == plain.signature()
