"""Bernstein polynomials in closed form: basis, Gram and derivative matrices, de Casteljau.

Notation follows the paper (section II): a Bézier segment of degree ``n`` on the time
interval ``[τ, τ + h]`` is ``α(t) = Σ_i Q_i B_{i,n}(u)`` with ``u = (t − τ)/h`` (eqs. 1–2).
"""

from __future__ import annotations

from functools import lru_cache
from math import comb

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "bernstein_basis",
    "bernstein_gram",
    "de_casteljau",
    "derivative_matrix",
    "elevation_matrix",
    "hodograph_gram",
]


@lru_cache(maxsize=64)
def _binomials(n: int) -> NDArray[np.float64]:
    out = np.array([comb(n, i) for i in range(n + 1)], dtype=np.float64)
    out.setflags(write=False)
    return out


def bernstein_basis(n: int, u: ArrayLike) -> NDArray[np.float64]:
    """Bernstein basis ``B_{i,n}(u) = C(n,i) (1−u)^(n−i) u^i`` (section II).

    Parameters
    ----------
    n : int
        Degree, ``n ≥ 0``.
    u : array_like, shape (m,) or scalar
        Intrinsic parameter values (not restricted to [0, 1]).

    Returns
    -------
    ndarray, shape (m, n+1) (or (n+1,) for scalar ``u``)
    """
    u_arr = np.asarray(u, dtype=np.float64)
    scalar = u_arr.ndim == 0
    u_arr = np.atleast_1d(u_arr)[:, None]
    i = np.arange(n + 1)
    out = _binomials(n) * (1.0 - u_arr) ** (n - i) * u_arr**i
    return out[0] if scalar else out


@lru_cache(maxsize=64)
def _unit_gram(n: int) -> NDArray[np.float64]:
    i = np.arange(n + 1)
    c = _binomials(n)
    c2 = _binomials(2 * n)
    g = np.outer(c, c) / ((2 * n + 1) * c2[i[:, None] + i[None, :]])
    g.setflags(write=False)
    return g


def bernstein_gram(n: int, h: float = 1.0) -> NDArray[np.float64]:
    """Gram matrix ``M[i,j] = ∫_τ^{τ+h} B_i B_j dt = h C(n,i) C(n,j) / ((2n+1) C(2n,i+j))``.

    This is the matrix of the BTD cost (eqs. 4, 5, 11) for one segment and one coordinate:
    ``∫ ||Σ ε_i B_i||² dt = Σ_coords εᵀ M ε``. For ``n = 2``: ``h/30 [[6,3,1],[3,4,3],[1,3,6]]``.

    Parameters
    ----------
    n : int
        Degree.
    h : float
        Segment duration [s].

    Returns
    -------
    ndarray, shape (n+1, n+1)
        Symmetric positive definite.
    """
    return h * _unit_gram(n)


@lru_cache(maxsize=128)
def _unit_hodograph_gram(n: int, order: int) -> NDArray[np.float64]:
    if order > n:
        g = np.zeros((n + 1, n + 1))
    else:
        d = derivative_matrix(n, 1.0, order)
        g = d.T @ _unit_gram(n - order) @ d
        g = 0.5 * (g + g.T)
    g.setflags(write=False)
    return g


def hodograph_gram(n: int, order: int, h: float = 1.0) -> NDArray[np.float64]:
    """Gram matrix of the ``order``-th time derivative: ``∫_τ^{τ+h} ||α^(r)(t)||² dt = Qᵀ S Q``.

    ``S = D_rᵀ M_{n−r} D_r`` with ``D_r`` the map to the hodograph's control points
    (:func:`derivative_matrix`, in time) and ``M_{n−r}`` the Gram matrix of degree ``n − r``
    (:func:`bernstein_gram`); hence ``S(h) = h^(1−2r) S(1)``. ``order = 0`` gives the Gram
    matrix itself.

    Parameters
    ----------
    n : int
        Degree of the curve.
    order : int
        Derivative order ``r ≥ 0``; for ``r > n`` the derivative vanishes and ``S = 0``.
    h : float
        Segment duration [s].

    Returns
    -------
    ndarray, shape (n+1, n+1)
        Symmetric positive semidefinite (null space: the polynomials of degree ``< r``), in
        s^(1−2r).
    """
    if order < 0:
        raise ValueError(f"derivative order must be non-negative, got {order}")
    return h ** (1 - 2 * order) * _unit_hodograph_gram(n, order)


def derivative_matrix(n: int, h: float = 1.0, order: int = 1) -> NDArray[np.float64]:
    """Map from control points to hodograph control points, derivative in time.

    The derivative of a degree-``n`` segment of duration ``h`` is a degree-``n−1`` Bézier
    curve with control points ``(n/h)(Q_{i+1} − Q_i)``; ``order`` applies this repeatedly.

    Parameters
    ----------
    n : int
        Degree of the curve.
    h : float
        Duration [s]; use ``h = 1`` for the derivative in the intrinsic parameter ``u``.
    order : int
        Derivative order ``r ≥ 0``.

    Returns
    -------
    ndarray, shape (max(n−r, 0)+1, n+1)
        Rows give the hodograph control points (units per s^r). For ``r > n`` the
        derivative is zero and a single zero row is returned.
    """
    if order < 0:
        raise ValueError(f"derivative order must be non-negative, got {order}")
    mat = np.eye(n + 1)
    deg = n
    for _ in range(order):
        if deg == 0:
            return np.zeros((1, n + 1))
        step = np.zeros((deg, deg + 1))
        idx = np.arange(deg)
        step[idx, idx] = -deg / h
        step[idx, idx + 1] = deg / h
        mat = step @ mat
        deg -= 1
    return mat


def elevation_matrix(n: int, times: int = 1) -> NDArray[np.float64]:
    """Exact degree elevation from ``n`` to ``n + times``: ``Q' = E Q``.

    ``Q'_i = (i/(n+1)) Q_{i−1} + (1 − i/(n+1)) Q_i`` applied ``times`` times.

    Returns
    -------
    ndarray, shape (n+times+1, n+1)
    """
    mat = np.eye(n + 1)
    deg = n
    for _ in range(times):
        step = np.zeros((deg + 2, deg + 1))
        i = np.arange(deg + 2)
        a = i / (deg + 1)
        step[i[1:], i[1:] - 1] = a[1:]
        step[i[:-1], i[:-1]] = 1 - a[:-1]
        mat = step @ mat
        deg += 1
    return mat


def de_casteljau(control_points: ArrayLike, u: float) -> NDArray[np.float64]:
    """Evaluate one Bézier curve by de Casteljau's algorithm (the numerically stable reference).

    Parameters
    ----------
    control_points : array_like, shape (n+1, d)
    u : float
        Intrinsic parameter.

    Returns
    -------
    ndarray, shape (d,)
    """
    pts = np.array(control_points, dtype=np.float64)
    while pts.shape[0] > 1:
        pts = (1.0 - u) * pts[:-1] + u * pts[1:]
    return pts[0]
