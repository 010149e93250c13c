"""DeformationOperator: the precomputed map equals the closed form, batched and general."""

from __future__ import annotations

import numpy as np
import pytest

from btd_qp import DeformationOperator, PiecewiseBezier, deform
from btd_qp.exceptions import ConfigurationError, InvalidInputError

from .conftest import random_curve


def test_apply_equals_closed_form(fig3_trajectory: PiecewiseBezier, rng) -> None:
    traj = fig3_trajectory
    times = traj.fig3_target_times()
    op = DeformationOperator(traj.breakpoints, times)
    v = rng.normal(size=(8, 2))
    ref = deform(traj, times, traj(times) + v).displacements
    np.testing.assert_allclose(op.apply(v), ref, atol=1e-12)


def test_batched_apply_equals_loop(fig3_trajectory: PiecewiseBezier, rng) -> None:
    traj = fig3_trajectory
    op = DeformationOperator(traj.breakpoints, traj.fig3_target_times())
    batch = rng.normal(size=(4, 3, 8, 2))
    out = op.apply(batch)
    assert out.shape == (4, 3, 8, 3, 2)
    for i in range(4):
        for j in range(3):
            np.testing.assert_allclose(out[i, j], op.apply(batch[i, j]), atol=1e-13)


def test_deform_handles_discontinuous_originals(rng) -> None:
    traj = random_curve(rng, 6, 3)
    broken = traj.with_control_points(
        traj.control_points + rng.normal(scale=0.3, size=traj.control_points.shape)
    )
    times = np.linspace(traj.t0, traj.tf, 5)
    targets = broken(times) + rng.normal(size=(5, 2))
    op = DeformationOperator(traj.breakpoints, times, degree=3)
    ref = deform(broken, times, targets).trajectory
    np.testing.assert_allclose(
        op.deform(broken, targets).control_points, ref.control_points, atol=1e-10
    )


@pytest.mark.parametrize(
    "options",
    [
        {"soft_weight": 10.0},
        {"continuity": "parametric"},
        {"fix_end_velocity": "start", "pin_start": True},
    ],
)
def test_operator_options_match_deform(rng, options) -> None:
    traj = random_curve(rng, 5, 3)
    times = np.linspace(traj.t0 + 0.2, traj.tf, 4)
    targets = traj(times) + rng.normal(size=(4, 2))
    op = DeformationOperator(traj.breakpoints, times, degree=3, **options)
    np.testing.assert_allclose(
        op.deform(traj, targets).control_points,
        deform(traj, times, targets, **options).trajectory.control_points,
        atol=1e-10,
    )


def test_an_operator_from_a_layout_is_the_one_from_its_parameters(rng) -> None:
    """``DeformationOperator(layout)`` builds the same maps as the layout's own parameters
    (an independent construction of the same layout), and refuses parameters next to it."""
    from btd_qp import LayoutOptions
    from btd_qp.problem import DeformationLayout

    traj = random_curve(rng, 6, 3)
    times = np.linspace(traj.t0 + 0.2, traj.tf, 5)
    opts = LayoutOptions(soft_weight=10.0, smoothness={2: 0.1})
    layout = DeformationLayout(traj.breakpoints, times, 3, options=opts)
    from_layout = DeformationOperator(layout)
    from_parameters = DeformationOperator(traj.breakpoints, times, 3, options=opts)
    assert from_layout.layout is layout
    np.testing.assert_array_equal(from_layout.g_v, from_parameters.g_v)
    np.testing.assert_array_equal(from_layout.g_s, from_parameters.g_s)
    v = rng.normal(size=(5, 2))
    ref = deform(traj, times, traj(times) + v, options=opts).displacements
    np.testing.assert_allclose(from_layout.apply(v), ref, atol=1e-10)
    for extra in ({"target_times": times}, {"degree": 3}, {"options": opts}, {"pin_end": True}):
        with pytest.raises(ConfigurationError, match="takes the layout alone"):
            DeformationOperator(layout, **extra)
    with pytest.raises(InvalidInputError, match="target_times is required"):
        DeformationOperator(traj.breakpoints)


def test_operator_is_time_shift_invariant(fig3_trajectory: PiecewiseBezier, rng) -> None:
    traj = fig3_trajectory
    times = traj.fig3_target_times()
    v = rng.normal(size=(8, 2))
    a = DeformationOperator(traj.breakpoints, times).apply(v)
    b = DeformationOperator(traj.breakpoints + 1234.5, times + 1234.5).apply(v)
    np.testing.assert_allclose(a, b, atol=1e-10)


def test_apply_validates_input(fig3_trajectory: PiecewiseBezier) -> None:
    op = DeformationOperator(fig3_trajectory.breakpoints, fig3_trajectory.fig3_target_times())
    with pytest.raises(InvalidInputError, match="m = 8"):
        op.apply(np.zeros((7, 2)))
    bad = np.zeros((8, 2))
    bad[2, 1] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        op.apply(bad)
    with pytest.raises(InvalidInputError, match="breakpoints differ"):
        op.deform(fig3_trajectory.shifted(1.0), np.zeros((8, 2)))


def test_huge_dense_map_is_refused() -> None:
    k = 10_000
    bp = np.arange(k + 1, dtype=float)
    with pytest.raises(ConfigurationError, match="method='kkt'"):
        DeformationOperator(bp, np.r_[0.0, np.arange(1, k - 1) + 0.5, float(k)])


@pytest.mark.parametrize("kron", [True, False])
def test_every_apply_path_equals_the_plain_product(rng, monkeypatch, kron) -> None:
    """Single fast path, chunked Kronecker batches, the per-coordinate batch path and out=
    all equal ``G_v @ v`` (to 1e-12 relative)."""
    import btd_qp.operator as operator_module

    if not kron:
        monkeypatch.setattr(operator_module, "_KRON_BYTES", 0)
    traj = random_curve(rng, 6, 3)
    times = np.linspace(traj.t0, traj.tf, 5)[1:-1]
    op = DeformationOperator(traj.breakpoints, times, 3, hold_start=1)
    batch = rng.normal(size=(2, 1300, 3, 3))  # crosses a chunk boundary
    change = rng.normal(size=(2, 1, 2, 3))
    plain = np.einsum("nm,abmd->abnd", op.g_v, batch) + np.einsum("nr,abrd->abnd", op.g_s, change)
    plain = plain.reshape(2, 1300, 6, 4, 3)
    scale = np.abs(plain).max()
    got = op.apply(batch, start_change=change)
    np.testing.assert_allclose(got, plain, rtol=0, atol=1e-12 * scale)
    out = np.full_like(plain, np.nan)
    assert op.apply(batch, start_change=change, out=out) is out
    np.testing.assert_allclose(out, plain, rtol=0, atol=1e-12 * scale)
    single = op.apply(batch[1, 7])
    np.testing.assert_allclose(
        single, (op.g_v @ batch[1, 7]).reshape(6, 4, 3), rtol=0, atol=1e-12 * np.abs(single).max()
    )
    with pytest.raises(InvalidInputError, match="out must be"):
        op.apply(batch, out=np.empty((2, 1300, 6, 4, 2)))


def test_non_finite_vectors_are_found_on_every_path(rng) -> None:
    traj = random_curve(rng, 4, 3)
    op = DeformationOperator(traj.breakpoints, [1.0, 2.0], 3)
    for bad in (np.nan, np.inf, -np.inf):
        v = rng.normal(size=(3000, 2, 2))
        v[2500, 1, 0] = bad
        with pytest.raises(InvalidInputError, match="NaN or infinity"):
            op.apply(v)
        with pytest.raises(InvalidInputError, match="NaN or infinity"):
            op.apply(v[2500])
    # finite but huge: the column sums overflow, the displacements need not
    gain = float(np.abs(op.g_v).sum(axis=1).max())
    assert gain > 1.1
    fine = np.full((2, 2), 1e308 / gain / 2)
    np.testing.assert_allclose(op.apply(fine), op.apply(fine / 1e300) * 1e300, rtol=1e-12)
    np.testing.assert_allclose(op.apply(np.stack([fine] * 3))[2], op.apply(fine), rtol=1e-12)
    huge = np.full((2, 2), 1.7e308)  # ... and here they do: an error, not inf
    with pytest.raises(InvalidInputError, match="overflow"):
        op.apply(huge)
    with pytest.raises(InvalidInputError, match="overflow"):
        op.apply(np.stack([huge] * 3))


@pytest.mark.parametrize("dim", [1, 2, 3, 4])
def test_short_single_path_equals_the_general_one_in_every_dimension(rng, dim) -> None:
    """The short path of a single field (one ``ndarray.dot``, the check from its extra row)
    equals the batched path and the plain product, and refuses non-finite values and
    non-float input exactly as the general path does, for every dimension."""
    traj = random_curve(rng, 5, 3, dim=dim)
    times = np.linspace(traj.t0, traj.tf, 7)[:-1]
    op = DeformationOperator(traj.breakpoints, times, 3, pin_end=True)
    v = rng.normal(size=(op.m, dim))
    for _ in range(3):  # the first call takes the general path and remembers the shape
        got = op.apply(v)
        assert got.shape == (op.k, 4, dim)
        want = op.apply(v[None])[0]
        scale = np.abs(want).max()
        assert np.abs(got - want).max() <= 1e-12 * scale
        assert np.abs(got - (op.g_v @ v).reshape(got.shape)).max() <= 1e-12 * scale
    for bad in (np.nan, np.inf, -np.inf):
        for j in range(op.m):
            w = v.copy()
            w[j, dim - 1] = bad
            with pytest.raises(InvalidInputError, match="NaN or infinity"):
                op.apply(w)
    for wrong in (v.astype(bool), v.astype(complex), v.astype(object)):
        with pytest.raises(InvalidInputError, match="real numbers"):
            op.apply(wrong)
    ints = np.arange(op.m * dim).reshape(op.m, dim)
    np.testing.assert_allclose(op.apply(ints), op.apply(ints.astype(float)), rtol=1e-15)
    with pytest.raises(InvalidInputError, match="overflow"):
        op.apply(np.full((op.m, dim), 1.7e308))
