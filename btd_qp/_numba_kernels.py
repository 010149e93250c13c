"""Compiled kernels (numba) for :mod:`btd_qp._accel`; imported only when numba is used.

Each kernel computes exactly what the numpy path computes (the same products, summed in
another order: equal to about 1e-16 relative), and refuses what the numpy path refuses by
raising ``ValueError``, after which the caller re-runs the numpy path for its error message.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, boundscheck=False, nogil=True)
def apply_single(
    g: np.ndarray, v: np.ndarray, k: int, n1: int, check: bool
) -> np.ndarray:  # pragma: no cover - compiled
    """``(G_v @ v).reshape(k, n1, d)`` for one field of vectors ``v`` (m, d).

    With ``check``: ``ValueError`` when ``v`` holds NaN/infinity or a product overflows.
    """
    n_rows, m = g.shape
    d = v.shape[1]
    if check:
        for j in range(m):
            for c in range(d):
                if not np.isfinite(v[j, c]):
                    raise ValueError("non-finite vectors")
    out = np.empty((k, n1, d))
    flat = out.reshape(n_rows, d)
    for i in range(n_rows):
        for c in range(d):
            acc = 0.0
            for j in range(m):
                acc += g[i, j] * v[j, c]
            flat[i, c] = acc
    if check:
        for i in range(n_rows):
            for c in range(d):
                if not np.isfinite(flat[i, c]):
                    raise ValueError("overflowing displacements")
    return out
