"""Closed forms of the Bernstein machinery against independent computations."""

from __future__ import annotations

from math import comb

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from btd_qp import PiecewiseBezier, bernstein_basis, bernstein_gram, de_casteljau
from btd_qp.bernstein import derivative_matrix, elevation_matrix


@pytest.mark.parametrize("n", range(1, 8))
def test_gram_matches_gauss_legendre_quadrature(n: int) -> None:
    h = 1.7
    x, w = np.polynomial.legendre.leggauss(n + 2)  # exact for degree 2n polynomials
    u = 0.5 * (x + 1)
    B = bernstein_basis(n, u)
    quad = (B * (0.5 * w)[:, None]).T @ B * h
    np.testing.assert_allclose(bernstein_gram(n, h), quad, rtol=1e-13, atol=1e-15)


def test_gram_of_quadratic_is_the_known_matrix() -> None:
    h = 2.0
    expected = h / 30 * np.array([[6, 3, 1], [3, 4, 3], [1, 3, 6]])
    np.testing.assert_allclose(bernstein_gram(2, h), expected, rtol=1e-14)


@given(n=st.integers(0, 10), u=st.floats(-0.5, 1.5))
def test_basis_is_a_partition_of_unity(n: int, u: float) -> None:
    assert bernstein_basis(n, u).sum() == pytest.approx(1.0, abs=1e-12)


@settings(max_examples=60)
@given(n=st.integers(1, 7), u=st.floats(0, 1), seed=st.integers(0, 2**31))
def test_basis_evaluation_equals_de_casteljau(n: int, u: float, seed: int) -> None:
    cp = np.random.default_rng(seed).normal(size=(n + 1, 3))
    np.testing.assert_allclose(bernstein_basis(n, u) @ cp, de_casteljau(cp, u), atol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
@pytest.mark.parametrize("order", [1, 2, 3])
def test_derivative_matrix_against_finite_differences(n: int, order: int) -> None:
    rng = np.random.default_rng(n * 10 + order)
    cp = rng.normal(size=(1, n + 1, 2))
    h = 1.3
    traj = PiecewiseBezier(cp, [0.4, 0.4 + h])
    deriv = traj.derivative(order)
    step = 1e-3
    for t in np.linspace(0.4 + 0.2, 0.4 + h - 0.2, 5):
        # central finite difference of the requested order from evaluations of the curve
        offsets = np.arange(order + 1) - order / 2
        coeffs = np.array([(-1) ** (order - i) * comb(order, i) for i in range(order + 1)])
        fd = sum(c * traj(t + o * step) for c, o in zip(coeffs, offsets, strict=True)) / step**order
        np.testing.assert_allclose(deriv(t), fd, rtol=1e-4, atol=1e-4)
    assert derivative_matrix(n, h, n + 1).shape == (1, n + 1)
    assert not derivative_matrix(n, h, n + 1).any()


@pytest.mark.parametrize("n,times", [(1, 1), (2, 3), (4, 2)])
def test_elevation_keeps_the_curve(n: int, times: int) -> None:
    cp = np.random.default_rng(n).normal(size=(n + 1, 2))
    elevated = elevation_matrix(n, times) @ cp
    for u in np.linspace(0, 1, 11):
        np.testing.assert_allclose(de_casteljau(elevated, u), de_casteljau(cp, u), atol=1e-13)
