"""Compiled kernel (numba) for :class:`~btd_qp.constraints.CurvatureBound`; numba mode only.

:func:`best_directions` computes what :func:`btd_qp.constraints.curvature._best_directions`
computes from the velocity control points — the unit points, the candidate directions (the
normalised mean, each unit point, the 2D arc bisector), each candidate's floor
``min_i t̂ᵀ v_i`` and the best one — with the same formulas and order of summation, one piece
at a time in a single call instead of some thirty small numpy calls (tested equal to the numpy
function to 1e-12, ``tests/test_compiled_fast.py``). :func:`curvature_terms` computes, for a
re-solve's new reference, every number ``CurvatureBound.update_terms`` needs — both maps'
offsets, the directions, the speed-floor matrix's values, its right-hand side and the
acceleration radii — in one call (tested equal to ``terms`` in numpy mode to 1e-12,
``tests/test_update_terms.py``). Loaded by :func:`btd_qp.constraints.curvature._kernel`
when ``BTD_QP_ACCELERATOR=numba``.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, boundscheck=False, nogil=True, error_model="numpy")
def best_directions(v: np.ndarray) -> tuple:  # pragma: no cover - compiled
    """Per piece of ``v`` (shape (m, n, d)): ``(dirs (m, d), along (m,), largest speed (m,))``."""
    m, n, d = v.shape
    n_cand = 1 + n + (1 if d == 2 else 0)
    dirs = np.zeros((m, d))
    along = np.empty(m)
    top = np.empty(m)
    unit = np.empty((n, d))
    cand = np.empty((n_cand, d))
    ang = np.empty(n)
    two_pi = 2 * np.pi
    for p in range(m):
        fastest = 0.0
        for i in range(n):
            ss = 0.0
            for c in range(d):
                ss += v[p, i, c] * v[p, i, c]
            s = np.sqrt(ss)
            fastest = max(fastest, s)
            for c in range(d):
                unit[i, c] = v[p, i, c] / s if s > 0 else 0.0
        top[p] = fastest
        for c in range(d):
            acc = 0.0
            for i in range(n):
                acc += unit[i, c]
            cand[0, c] = acc
        for i in range(n):
            for c in range(d):
                cand[1 + i, c] = unit[i, c]
        if d == 2:
            for i in range(n):
                ang[i] = np.arctan2(unit[i, 1], unit[i, 0])
            srt = np.sort(ang)
            widest = -np.inf
            j = 0
            for i in range(n):  # the first largest gap, as np.argmax
                gap = srt[i + 1] - srt[i] if i < n - 1 else (srt[0] + two_pi) - srt[n - 1]
                if gap > widest:
                    widest = gap
                    j = i
            mid = srt[(j + 1) % n] + 0.5 * (two_pi - widest)
            cand[n_cand - 1, 0] = np.cos(mid)
            cand[n_cand - 1, 1] = np.sin(mid)
        best_score = -np.inf
        best = 0
        for k in range(n_cand):
            ss = 0.0
            for c in range(d):
                ss += cand[k, c] * cand[k, c]
            norm = np.sqrt(ss)
            if norm > 0:
                for c in range(d):
                    cand[k, c] = cand[k, c] / norm
                score = np.inf
                for i in range(n):
                    dot = 0.0
                    for c in range(d):
                        dot += cand[k, c] * v[p, i, c]
                    score = min(score, dot)
            else:
                for c in range(d):
                    cand[k, c] = 0.0
                score = -np.inf
            if score > best_score:  # the first best, as np.argmax
                best_score = score
                best = k
        for c in range(d):
            dirs[p, c] = cand[best, c]
        along[p] = best_score
    return dirs, along, top


@numba.njit(cache=True, boundscheck=False, nogil=True, error_model="numpy")
def _per_segment(blocks: np.ndarray, Q: np.ndarray) -> np.ndarray:  # pragma: no cover
    """``blocks[l] @ Q[l]`` for every segment ``l`` (shapes (k, r, n+1), (k, n+1, d)),
    flattened to (k·r·d,)."""
    k, rows, cols = blocks.shape
    d = Q.shape[2]
    out = np.empty(k * rows * d)
    for seg in range(k):
        for r in range(rows):
            for c in range(d):
                acc = 0.0
                for j in range(cols):
                    acc += blocks[seg, r, j] * Q[seg, j, c]
                out[(seg * rows + r) * d + c] = acc
    return out


@numba.njit(cache=True, boundscheck=False, nogil=True, error_model="numpy")
def curvature_terms(
    vel_b: np.ndarray,
    acc_b: np.ndarray,
    Q: np.ndarray,
    point: np.ndarray,
    coord: np.ndarray,
    values: np.ndarray,
    rho: float,
    kappa: float,
    shrink: float,
    min_rel: float,
) -> tuple:  # pragma: no cover - compiled
    """The numbers of ``CurvatureBound.update_terms`` in one call, from the per-segment maps
    to the pieces' velocity and acceleration control points (``vel_b`` (k, P·n, n+1),
    ``acc_b`` (k, P·(n−1), n+1)) and the reference's control points ``Q`` (k, n+1, d):
    ``(data, rhs, radius, acc_offset, low)`` — the speed-floor matrix's values on its pattern
    (``point``, ``coord``, ``values``: per stored entry its row, coordinate and value of the
    velocity map), the floor rows' right-hand side (k·P·n,), the acceleration radii
    (k·P·(n−1),), the acceleration map's offset (k·P·(n−1)·d,) and the first piece without a
    floor (−1: none). The numpy path's formulas in its order (tests/test_update_terms.py)."""
    k, rows_v, cols = vel_b.shape
    d = Q.shape[2]
    n = cols - 1  # velocity control points per piece
    m = k * (rows_v // n)  # pieces, k·P
    v = _per_segment(vel_b, Q).reshape(m, n, d)  # every piece's velocity control points
    acc_off = _per_segment(acc_b, Q)
    dirs, along, top = best_directions(v)
    low = -1
    for p in range(m):
        if along[p] <= min_rel * max(top[p], 1e-300):
            low = p
            break
    data = np.empty(values.size)
    for j in range(values.size):
        data[j] = -dirs[point[j] // n, coord[j]] * values[j]
    rhs = np.empty(m * n)
    radius = np.empty(m * max(n - 1, 0))
    for p in range(m):
        floor = rho * along[p]
        ceiling = kappa * (floor * floor)
        for i in range(n):
            off = 0.0
            for c in range(d):
                off += -dirs[p, c] * v[p, i, c]
            rhs[p * n + i] = -floor - off
        for i in range(n - 1):
            radius[p * (n - 1) + i] = ceiling * shrink
    return data, rhs, radius, acc_off, low
