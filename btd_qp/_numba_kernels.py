"""Compiled kernels (numba) for :mod:`btd_qp._accel`; imported only when numba is used.

Each kernel computes what the LAPACK/numpy path of :class:`btd_qp.kkt.KKTSystem` computes,
with the same algorithm and the same order of operations (tested equal to 1e-12 relative,
``tests/test_accel.py``); the caller keeps every check and error of that path.
"""

from __future__ import annotations

import numba
import numpy as np

# ---------------------------------------------------------------- banded LU (closed form)
# Band storage as LAPACK's gbtrf/gbtrs, transposed to C order: ``ab_t[c, kv + i - c]`` holds
# entry (i, c) of the matrix, ``kv = kl + ku``; rows ``0 … kl−1`` of each column take the
# fill-in of partial pivoting. The algorithms are LAPACK's unblocked dgbtf2 and dgbtrs, one
# column at a time, without the per-column BLAS calls that dominate them for tiny bands.


@numba.njit(cache=True, boundscheck=False, nogil=True)
def band_factor(ab_t: np.ndarray, kl: int, ku: int) -> tuple:  # pragma: no cover - compiled
    """LU factorisation with partial pivoting of a band matrix, in place (LAPACK dgbtf2).

    Returns ``(piv, info)``: the pivot rows (int32, 0-based as scipy's ``dgbtrf`` wrapper
    returns them) and the 1-based position of the first exactly zero pivot (0 when none).
    """
    n = ab_t.shape[0]
    kv = kl + ku
    piv = np.empty(n, np.int32)
    info = 0
    ju = 0
    for j in range(n):
        km = min(kl, n - 1 - j)
        jp = 0
        best = abs(ab_t[j, kv])
        for i in range(1, km + 1):
            a = abs(ab_t[j, kv + i])
            if a > best:
                best = a
                jp = i
        piv[j] = j + jp
        if ab_t[j, kv + jp] != 0.0:
            ju = max(ju, min(j + ku + jp, n - 1))
            if jp != 0:
                for c in range(j, ju + 1):
                    r1 = kv + j - c
                    tmp = ab_t[c, r1]
                    ab_t[c, r1] = ab_t[c, r1 + jp]
                    ab_t[c, r1 + jp] = tmp
            if km > 0:
                inv = 1.0 / ab_t[j, kv]
                for i in range(1, km + 1):
                    ab_t[j, kv + i] *= inv
                for c in range(j + 1, ju + 1):
                    f = ab_t[c, kv + j - c]
                    if f != 0.0:
                        base = kv + j - c
                        for i in range(1, km + 1):
                            ab_t[c, base + i] -= ab_t[j, kv + i] * f
        elif info == 0:
            info = j + 1
    return piv, info


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def _swap_rows(b: np.ndarray, i: int, j: int) -> None:  # pragma: no cover - compiled
    if i != j:
        for c in range(b.shape[1]):
            tmp = b[i, c]
            b[i, c] = b[j, c]
            b[j, c] = tmp


@numba.njit(cache=True, boundscheck=False, nogil=True)
def band_solve(
    lu_t: np.ndarray, kl: int, ku: int, piv: np.ndarray, b: np.ndarray, trans: bool
) -> None:  # pragma: no cover - compiled
    """Solve ``A x = b`` (or ``Aᵀ x = b``) in place with :func:`band_factor`'s factors (or
    LAPACK dgbtrf's, transposed); ``b`` (n, p) C-contiguous (LAPACK dgbtrs; a zero entry of
    the factors is skipped: half the band is zero, and for finite ``b`` the result is the
    same)."""
    n = lu_t.shape[0]
    p = b.shape[1]
    kv = kl + ku
    if not trans:
        for j in range(n - 1):
            km = min(kl, n - 1 - j)
            _swap_rows(b, piv[j], j)
            for i in range(1, km + 1):
                f = lu_t[j, kv + i]
                if f != 0.0:
                    for c in range(p):
                        b[j + i, c] -= f * b[j, c]
        for col in range(n - 1, -1, -1):
            d = lu_t[col, kv]
            for c in range(p):
                b[col, c] /= d
            for off in range(1, min(kv, col) + 1):
                f = lu_t[col, kv - off]
                if f != 0.0:
                    for c in range(p):
                        b[col - off, c] -= f * b[col, c]
    else:
        for col in range(n):
            lo = min(kv, col)
            for c in range(p):
                acc = b[col, c]
                for off in range(lo, 0, -1):
                    f = lu_t[col, kv - off]
                    if f != 0.0:
                        acc -= f * b[col - off, c]
                b[col, c] = acc / lu_t[col, kv]
        for j in range(n - 2, -1, -1):
            km = min(kl, n - 1 - j)
            for c in range(p):
                acc = b[j, c]
                for i in range(1, km + 1):
                    f = lu_t[j, kv + i]
                    if f != 0.0:
                        acc -= f * b[j + i, c]
                b[j, c] = acc
            _swap_rows(b, piv[j], j)


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def _segment_dot(
    blocks: np.ndarray, x: np.ndarray, s: int, a: int, c: int
) -> float:  # pragma: no cover - compiled
    """``(M x)[s·(n+1) + a, c]`` for the block-diagonal ``M`` of ``blocks`` (k, n+1, n+1):
    row ``a`` of segment ``s``'s block times its control points, summed in column order."""
    n1 = blocks.shape[1]
    base = s * n1
    acc = 0.0
    for b in range(n1):
        acc += blocks[s, a, b] * x[base + b, c]
    return acc


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def _block_dot(blocks: np.ndarray, x: np.ndarray, j: int, c: int) -> float:  # pragma: no cover
    """``(M x)[j, c]`` for the block-diagonal ``M`` of ``blocks`` (k, n+1, n+1)."""
    s = j // blocks.shape[1]
    return _segment_dot(blocks, x, s, j - s * blocks.shape[1], c)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def kkt_residuals(
    blocks: np.ndarray,
    c2: float,
    a_data: np.ndarray,
    a_ind: np.ndarray,
    a_ptr: np.ndarray,
    r: np.ndarray,
    x: np.ndarray,
    rhs: np.ndarray,
) -> tuple:  # pragma: no cover - compiled
    """The residuals of the scaled KKT system from its blocks ``M`` (segment blocks
    (k, n+1, n+1)) and ``A`` (CSR) and the scales ``c2 = 2c``, ``r``, reduced as
    :meth:`btd_qp.kkt.KKTSystem.accuracy` reduces them.

    With ``ε = x[:N]``, ``μ = x[N:]``: the constraint rows ``|rᵢ (Aε)ᵢ − rhs[N+i]|`` and the
    stationarity rows ``|c2 (Mε)_j + (Aᵀ(rμ))_j − rhs[j]|``, products summed in the same
    order as scipy's, column by column. Returns ``(prow, pcol, tcol, max|ε|, max|μ|,
    max|rhs[:N]|, finite)``: the constraint rows' largest residual per row (rows,) and per
    column (p,), the stationarity rows' largest per column (p,), and whether ``x`` is finite.
    """
    rows = a_ptr.shape[0] - 1
    n = blocks.shape[0] * blocks.shape[1]
    p = x.shape[1]
    top = np.empty(n)
    prow = np.zeros(rows)
    pcol = np.zeros(p)
    tcol = np.zeros(p)
    max_mu = 0.0
    max_eps = 0.0
    max_rhs = 0.0
    finite = True
    for c in range(p):
        top[:] = 0.0
        worst = 0.0
        for i in range(rows):
            ri = r[i]
            mu = x[n + i, c]
            rmu = ri * mu
            acc = 0.0
            for q in range(a_ptr[i], a_ptr[i + 1]):
                j = a_ind[q]
                a = a_data[q]
                acc += a * x[j, c]
                top[j] += a * rmu
            res = abs(ri * acc - rhs[n + i, c])
            if res > prow[i]:
                prow[i] = res
            if res > worst:
                worst = res
            mu = abs(mu)
            if mu > max_mu:
                max_mu = mu
            elif not mu <= max_mu:  # NaN
                finite = False
        pcol[c] = worst
        worst = 0.0
        for j in range(n):
            res = abs(c2 * _block_dot(blocks, x, j, c) + top[j] - rhs[j, c])
            if res > worst:
                worst = res
            e = abs(x[j, c])
            if e > max_eps:
                max_eps = e
            elif not e <= max_eps:  # NaN
                finite = False
            t = abs(rhs[j, c])
            if t > max_rhs:
                max_rhs = t
        tcol[c] = worst
    finite = finite and max_eps < np.inf and max_mu < np.inf
    return prow, pcol, tcol, max_eps, max_mu, max_rhs, finite


@numba.njit(cache=True, boundscheck=False, nogil=True)
def square_solve(system: tuple, rhs: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """``[ε; μ]`` (2N, p) of the scaled KKT system when ``RA`` is square (docs/design.md,
    fact 1), for the scaled right-hand side ``rhs`` (2N, p): ``ε`` from ``RA ε = rhs[N:]``,
    ``μ`` from ``(RA)ᵀ μ = rhs[:N] − 2c·M ε`` — what ``KKTSystem`` does with LAPACK.

    ``system`` is the factorised shortcut ``(lu_t, kl, ku, piv, perm, blocks, c)``: the LU of
    ``P·RA`` (``P`` the row order ``perm``) in :func:`band_factor`'s storage, ``M`` by its
    segment blocks (k, n+1, n+1), and the cost scale ``c`` (``KKTSystem._square_system``).
    """
    perm = system[4]
    n = perm.shape[0]
    p = rhs.shape[1]
    out = np.empty((2 * n, p))
    eps = out[:n]  # C-contiguous: band_solve is compiled for that layout only
    t = np.empty((n, p))
    for i in range(n):
        for c in range(p):
            eps[i, c] = rhs[n + perm[i], c]
            t[i, c] = rhs[i, c]
    _square_solve_into(system, out, t)
    return out


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _square_solve_into(
    system: tuple, out: np.ndarray, t: np.ndarray
) -> None:  # pragma: no cover - compiled
    """The square shortcut's two solves (``system`` as :func:`square_solve` takes it) into
    ``out = [ε; μ]`` (2N, p): ``out[:N]`` holds the constraint rows' right-hand side in
    ``perm`` order and becomes ``ε``; ``t`` (N, p) holds the cost rows' and becomes ``P μ``,
    solved from ``(RA)ᵀ μ = t − 2c·M ε``."""
    lu_t, kl, ku, piv, perm, blocks, c = system
    c2 = 2.0 * c
    n = t.shape[0]
    p = t.shape[1]
    eps = out[:n]
    k, n1 = blocks.shape[0], blocks.shape[1]
    band_solve(lu_t, kl, ku, piv, eps, False)
    for s in range(k):
        for a in range(n1):
            j = s * n1 + a
            for c in range(p):
                t[j, c] = t[j, c] - c2 * _segment_dot(blocks, eps, s, a, c)
    band_solve(lu_t, kl, ku, piv, t, True)
    for i in range(n):
        for c in range(p):
            out[n + perm[i], c] = t[i, c]


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _block_norm(blocks: np.ndarray) -> float:  # pragma: no cover - compiled
    """Largest absolute row sum of the block-diagonal ``M`` of ``blocks`` (k, n+1, n+1)."""
    m_max = 0.0
    for s in range(blocks.shape[0]):
        for i in range(blocks.shape[1]):
            acc = 0.0
            for j in range(blocks.shape[2]):
                acc += abs(blocks[s, i, j])
            m_max = max(m_max, acc)
    return m_max


@numba.njit(cache=True, boundscheck=False, nogil=True)
def block_norms(
    blocks: np.ndarray,
    a_data: np.ndarray,
    a_ind: np.ndarray,
    a_ptr: np.ndarray,
    r: np.ndarray,
    n: int,
) -> tuple:  # pragma: no cover - compiled
    """Largest absolute row sum of ``M`` (its segment blocks) and largest absolute column
    sum of ``RA`` (CSR)."""
    m_max = _block_norm(blocks)
    cols = np.zeros(n)
    for i in range(a_ptr.shape[0] - 1):
        ri = r[i]
        for q in range(a_ptr[i], a_ptr[i + 1]):
            cols[a_ind[q]] += abs(a_data[q]) * ri
    return m_max, cols.max() if n else 0.0


@numba.njit(cache=True, boundscheck=False, nogil=True)
def square_factor(
    a_data: np.ndarray,
    a_ind: np.ndarray,
    a_ptr: np.ndarray,
    r: np.ndarray,
    key: np.ndarray,
    n_keys: int,
    blocks: np.ndarray,
    work: np.ndarray,
) -> tuple:  # pragma: no cover - compiled
    """The band of ``RA`` (square, CSR) with its rows in segment order, in the storage of
    :func:`band_factor`, factorised by it: what ``KKTSystem._make_square_banded`` does with
    numpy and LAPACK. The rows' keys are given (``2 l + 1`` for a joint row between
    segments ``l`` and ``l+1``, else ``2 l``: what :class:`btd_qp.problem.DeformationLayout`
    records while it writes the rows); rows are ordered by key, ties in their order (a
    stable counting sort).

    Also the check's normwise scales: the largest absolute row sum of ``M`` (its segment
    blocks) and column sum of ``RA``, and the smallest and largest absolute pivot. Returns
    ``(ab_t, perm, inv, lower, upper, piv, info, m_max, a_max, (d_min, d_max))``, ``ab_t``
    factorised, a view of the first ``n·width`` entries of the buffer ``work`` (1-D; memory
    already touched is faster to fill than fresh pages). When ``work`` is shorter, nothing is
    filled: ``info`` is ``−n·width``, the length needed.
    """
    n = a_ptr.shape[0] - 1
    start = np.zeros(n_keys + 1, np.int64)
    for i in range(n):
        start[key[i] + 1] += 1
    for s in range(n_keys):
        start[s + 1] += start[s]
    perm = np.empty(n, np.int64)
    inv = np.empty(n, np.int64)
    lower = 0
    upper = 0
    for i in range(n):
        pos = start[key[i]]
        start[key[i]] = pos + 1
        perm[pos] = i
        inv[i] = pos
        for q in range(a_ptr[i], a_ptr[i + 1]):  # the band: row (in its new place) − column
            off = pos - a_ind[q]
            lower = max(lower, off)
            upper = max(upper, -off)
    width = 2 * lower + upper + 1
    if work.shape[0] < n * width:
        return (
            work[:0].reshape((0, width)),
            perm,
            inv,
            lower,
            upper,
            np.empty(0, np.int32),
            -n * width,
            0.0,
            0.0,
            (0.0, 0.0),
        )
    ab_t = work[: n * width].reshape((n, width))
    ab_t[:] = 0.0
    for i in range(n):
        ri = r[i]
        for q in range(a_ptr[i], a_ptr[i + 1]):
            j = a_ind[q]
            ab_t[j, lower + upper + inv[i] - j] = a_data[q] * ri
    # column j of RA is row j of the band (before the factorisation): its absolute sum, in
    # the band's row order, without an array of column sums
    a_max = 0.0
    for j in range(n):
        acc = 0.0
        for w in range(width):
            acc += abs(ab_t[j, w])
        a_max = max(a_max, acc)
    m_max = _block_norm(blocks)
    piv, info = band_factor(ab_t, lower, upper)
    kv = lower + upper
    d_min = np.inf
    d_max = 0.0
    for j in range(n):  # the pivots' range (a NaN propagates, as numpy's min and max)
        d = abs(ab_t[j, kv])
        if d < d_min or d != d:
            d_min = d
        if d > d_max or d != d:
            d_max = d
    return ab_t, perm, inv, lower, upper, piv, info, m_max, a_max, (d_min, d_max)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def square_solve_checked(
    system: tuple,
    r: np.ndarray,
    top: np.ndarray,
    bottom: np.ndarray,
    a_data: np.ndarray,
    a_ind: np.ndarray,
    a_ptr: np.ndarray,
    work: np.ndarray,
) -> tuple:  # pragma: no cover - compiled
    """The square shortcut's solve (:func:`square_solve`, ``system`` as it takes it) for
    *unscaled* right-hand sides ``top`` (N, p; or (0, p): zeros, none read) and ``bottom``
    (N, p), the workspace ``work`` (1-D, of length ≥ N·p, else one is made; no array returned
    views it), with its residual check (:func:`kkt_residuals`) in the same call, ``A`` (CSR)
    and the row scales ``r`` (N,) given; the products summed in the order of
    :func:`kkt_residuals`.

    The scaled system's right-hand side is ``[c·top; r·bottom]``. Returns ``(x, prow,
    pcol, tcol, raw, max_eps, max_mu, max_ctop, max_rbottom, finite, cost)``: ``x = [ε; μ]``
    (2N, p); the constraint rows' largest scaled residual ``|rᵢ(Aε)ᵢ − rᵢ bottomᵢ|`` per row
    and per column; the stationarity rows' ``|c2 (Mε)_j + (Aᵀ(rμ))_j − c·top_j|`` per
    column; ``raw``, the constraint rows' largest *unscaled* residual ``|(Aε)ᵢ − bottomᵢ|``
    per row; the largest ``|ε|``, ``|μ|``, ``|c·top|``, ``|r·bottom|``; whether ``x`` is
    finite; and ``Σ_c ε_cᵀ M ε_c`` for the blocks of ``M`` given (:func:`block_cost`'s sum,
    in its order).
    """
    perm, blocks, c = system[4], system[5], system[6]
    c2 = 2.0 * c
    n = perm.shape[0]
    p = bottom.shape[1]
    k, n1 = blocks.shape[0], blocks.shape[1]
    out = np.empty((2 * n, p))
    eps = out[:n]  # ε is solved in place
    max_rb = 0.0
    for i in range(n):
        src = perm[i]
        ri = r[src]
        for col in range(p):
            v = ri * bottom[src, col]
            eps[i, col] = v
            max_rb = max(max_rb, abs(v))
    if work.shape[0] < n * p:
        work = np.empty(n * p)
    t = work[: n * p].reshape((n, p))
    has_top = top.shape[0] > 0
    max_ct = 0.0
    for j in range(n):
        for col in range(p):
            ct = c * top[j, col] if has_top else 0.0
            max_ct = max(max_ct, abs(ct))
            t[j, col] = ct
    _square_solve_into(system, out, t)
    # the residuals of x, from A (CSR) and the blocks of M
    prow = np.empty(n)
    raw = np.empty(n)
    pcol = np.zeros(p)
    tcol = np.zeros(p)
    grad = t  # reused for the scatter Aᵀ(rμ) (t is in out now)
    grad[:] = 0.0
    max_mu = 0.0
    max_eps = 0.0
    finite = True
    for i in range(n):
        ri = r[i]
        lo, hi = a_ptr[i], a_ptr[i + 1]
        worst = 0.0
        worst_raw = 0.0
        for col in range(p):  # the row's few entries once per column: no accumulator array
            mu = out[n + i, col]
            rmu = ri * mu
            acc = 0.0
            for q in range(lo, hi):
                j = a_ind[q]
                a = a_data[q]
                acc += a * out[j, col]
                grad[j, col] += a * rmu
            res = abs(ri * acc - ri * bottom[i, col])
            worst = max(worst, res)
            pcol[col] = max(pcol[col], res)
            worst_raw = max(worst_raw, abs(acc - bottom[i, col]))
            mu = abs(mu)
            if mu > max_mu:
                max_mu = mu
            elif not mu <= max_mu:  # NaN
                finite = False
        prow[i] = worst
        raw[i] = worst_raw
    cost = 0.0
    for s in range(k):
        base = s * n1
        for a in range(n1):
            j = base + a
            for col in range(p):
                me = _segment_dot(blocks, out, s, a, col)
                e = out[j, col]
                cost += e * me  # block_cost's order: segment, row, column
                res = c2 * me + grad[j, col]
                if has_top:
                    res -= c * top[j, col]
                res = abs(res)
                tcol[col] = max(tcol[col], res)
                e = abs(e)
                if e > max_eps:
                    max_eps = e
                elif not e <= max_eps:  # NaN
                    finite = False
    finite = finite and max_eps < np.inf and max_mu < np.inf
    return out, prow, pcol, tcol, raw, max_eps, max_mu, max_ct, max_rb, finite, cost


# ---------------------------------------------------------------- the layout and the problem
# What btd_qp.problem builds with whole-array numpy operations, one pass per array here: the
# same entries, written in the same order (the values are copies, negations and products of
# the same operands, so equal to the last bit up to the order of a sum, tests/test_accel.py).


@numba.njit(cache=True, boundscheck=False, nogil=True)
def locate_targets(
    bp: np.ndarray, tt: np.ndarray, h: np.ndarray, n: int
) -> tuple:  # pragma: no cover - compiled
    """Each target's segment (the last breakpoint ``<= t``, clipped to ``0 … k−1``: numpy's
    ``searchsorted(bp, t, "right") − 1``; searched from the previous target's, so targets in
    order cost O(m + k) in all), its ``u = clip((t − τ_l)/h_l, 0, 1)`` and the
    Bernstein basis at ``u``, shape (m, n+1), with the products of
    :func:`btd_qp.problem._bernstein_columns` in its order
    (:meth:`btd_qp.problem.DeformationLayout._locate_targets`). Returns ``(seg, u, basis)``."""
    m = tt.shape[0]
    k = bp.shape[0] - 1
    seg = np.empty(m, np.intp)
    u = np.empty(m)
    basis = np.empty((m, n + 1))
    binom = np.empty(n + 1)
    binom[0] = 1.0
    for i in range(1, n + 1):
        binom[i] = binom[i - 1] * (n - i + 1) / i  # C(n, i), exact for the degrees used
    first = 0  # the previous target's first breakpoint > t: where this one's search starts
    for j in range(m):
        t = tt[j]
        # the first breakpoint > t (k + 1: none), bracketed from the previous one by steps
        # of 1, 2, 4, … (targets in order, a few per segment: one or two steps), then by
        # bisection in the bracket; the same index as a bisection of the whole
        if first > 0 and bp[first - 1] > t:  # behind: in 0 … first − 1
            lo, hi = 0, first - 1
        else:
            lo, hi, step = first, first, 1
            while hi <= k and bp[hi] <= t:
                lo = hi + 1
                hi += step
                step *= 2
            hi = min(hi, k + 1)
        while lo < hi:
            mid = (lo + hi) >> 1
            if bp[mid] <= t:
                lo = mid + 1
            else:
                hi = mid
        first = lo
        s = min(max(lo - 1, 0), k - 1)
        seg[j] = s
        x = (t - bp[s]) / h[s]
        x = min(max(x, 0.0), 1.0)
        u[j] = x
        v = 1.0 - x
        basis[j, 0] = 1.0
        for i in range(1, n + 1):
            basis[j, i] = basis[j, i - 1] * x
        power_v = 1.0
        for i in range(n - 1, -1, -1):
            power_v *= v
            basis[j, i] *= power_v
            if 0 < i < n:
                basis[j, i] *= binom[i]
    return seg, u, basis


@numba.njit(cache=True, boundscheck=False, nogil=True)
def row_scales(row_max: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """``1/max_j |A_ij|`` per row, 1 for an empty row (``DeformationLayout.row_scale``)."""
    out = np.empty(row_max.shape[0])
    for i in range(row_max.shape[0]):
        a = row_max[i]
        out[i] = 1.0 / (a if a > 0 else 1.0)
    return out


@numba.njit(cache=True, boundscheck=False, nogil=True)
def layout_rows(
    seg: np.ndarray,
    basis: np.ndarray,
    sl: np.ndarray,
    sr: np.ndarray,
    n: int,
    r0: int,
    q0: int,
    indices: np.ndarray,
    data: np.ndarray,
    indptr: np.ndarray,
    row_max: np.ndarray,
    key: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """The target rows ``0 … nh−1`` and the joint rows from ``r0`` (entries from ``q0``) of
    ``A`` in CSR, their largest absolute entries and banded-order keys
    (:meth:`btd_qp.problem.DeformationLayout._build_rows`): target ``j`` on segment
    ``seg[j]`` holds ``basis[j]`` in columns ``seg[j](n+1) + 0 … n``; joint ``l`` a C0 row
    (``1, −1`` in columns ``l(n+1) + n, n+1``) and a C1 row (``−sl, sl, sr, −sr`` in columns
    ``l(n+1) + n−1, n, n+1, n+2``)."""
    n1 = n + 1
    nh = seg.shape[0]
    for j in range(nh):
        first = seg[j] * n1
        q = j * n1
        best = 0.0
        for c in range(n1):
            v = basis[j, c]
            indices[q + c] = first + c
            data[q + c] = v
            a = abs(v)
            if c == 0 or a > best:
                best = a
        indptr[j] = q
        row_max[j] = best
        key[j] = 2 * seg[j]
    indptr[nh] = nh * n1
    joints = sl.shape[0]
    for l in range(joints):
        q = q0 + 6 * l
        base = l * n1
        indices[q] = base + n
        indices[q + 1] = base + n1
        indices[q + 2] = base + n - 1
        indices[q + 3] = base + n
        indices[q + 4] = base + n1
        indices[q + 5] = base + n1 + 1
        data[q] = 1.0
        data[q + 1] = -1.0
        data[q + 2] = -sl[l]
        data[q + 3] = sl[l]
        data[q + 4] = sr[l]
        data[q + 5] = -sr[l]
        r = r0 + 2 * l
        indptr[r + 1] = q + 2
        indptr[r + 2] = q + 6
        row_max[r] = 1.0
        row_max[r + 1] = max(abs(sl[l]), abs(sr[l]))
        key[r] = 2 * l + 1
        key[r + 1] = 2 * l + 1


@numba.njit(cache=True, boundscheck=False, nogil=True)
def joint_rhs(q: np.ndarray, a: np.ndarray, h: np.ndarray) -> None:  # pragma: no cover
    """``H = −C Q`` on the joint rows into ``h`` (joints, 2, d) from the reference's control
    points ``q`` (k, n+1, d) and the joint rows' entries ``a`` (joints, 6), summed in column
    order (:meth:`btd_qp.problem.DeformationProblem.equality_rhs`)."""
    n = q.shape[1] - 1
    for l in range(a.shape[0]):
        for c in range(q.shape[2]):
            h[l, 0, c] = q[l + 1, 0, c] - q[l, n, c]
            acc = a[l, 2] * q[l, n - 1, c]
            acc += a[l, 3] * q[l, n, c]
            acc += a[l, 4] * q[l + 1, 0, c]
            acc += a[l, 5] * q[l + 1, 1, c]
            h[l, 1, c] = -acc


@numba.njit(cache=True, boundscheck=False, nogil=True)
def field_vectors(
    targets: np.ndarray, basis: np.ndarray, seg: np.ndarray, q: np.ndarray
) -> np.ndarray:  # pragma: no cover - compiled
    """``v_j = T_j − Σ_i B_i(u_j) Q_i^(seg_j)``, shape (m, d) (the paper's field of vectors)."""
    m, d = targets.shape
    out = np.empty((m, d))
    for j in range(m):
        s = seg[j]
        for c in range(d):
            acc = 0.0
            for i in range(basis.shape[1]):
                acc += basis[j, i] * q[s, i, c]
            out[j, c] = targets[j, c] - acc
    return out


@numba.njit(cache=True, boundscheck=False, nogil=True)
def block_cost(blocks: np.ndarray, eps: np.ndarray) -> float:  # pragma: no cover - compiled
    """``Σ_l Σ_c ε_lcᵀ M_l ε_lc`` of the segment blocks ``M_l`` (k, n+1, n+1) and
    displacements ``ε`` (k, n+1, d)."""
    total = 0.0
    n1 = blocks.shape[1]
    for s in range(blocks.shape[0]):
        for i in range(n1):
            for c in range(eps.shape[2]):
                acc = 0.0
                for j in range(n1):
                    acc += blocks[s, i, j] * eps[s, j, c]
                total += eps[s, i, c] * acc
    return total


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel with the argument types that
    :class:`btd_qp.kkt.KKTSystem` passes — int32 indices, the layout's read-only row scales
    and cost blocks, the problem's read-only right-hand side — so that a failure shows at
    load time and no other signature compiles later."""

    def ro(a: np.ndarray) -> np.ndarray:
        a.setflags(write=False)
        return a

    ab = np.array([[0.0, 2.0, 1.0], [0.0, 1.0, 0.0]])  # [[2, 0], [1, 1]], kl = 1
    piv, _ = band_factor(ab, 1, 0)
    for trans in (False, True):
        band_solve(ab, 1, 0, piv, np.ones((2, 1)), trans)
    ind, ptr = np.zeros(1, np.int32), np.array([0, 1], np.int32)
    one, col = np.ones(1), np.ones((2, 1))
    r, blocks = ro(np.ones(1)), ro(np.ones((1, 1, 1)))
    kkt_residuals(blocks, 1.0, one, ind, ptr, r, col, col)
    lu = np.ones((1, 1))
    perm = np.zeros(1, np.int64)
    square_solve((lu, 0, 0, piv[:1], perm, blocks, 1.0), col)
    block_norms(blocks, one, ind, ptr, r, 1)
    key = np.zeros(1, np.int64)
    lu_t, perm, _, kl, ku, piv, _, _, _, _ = square_factor(
        one, ind, ptr, r, key, 1, blocks, np.empty(1)
    )
    top, bottom = np.ones((1, 1)), ro(np.ones((1, 1)))
    system = (lu_t, kl, ku, piv, perm, blocks, 1.0)
    for given_top in (top, np.zeros((0, 1))):  # soft targets, or none
        square_solve_checked(system, r, given_top, bottom, one, ind, ptr, np.empty(1))
    seg = np.zeros(1, np.int64)
    for basis in (ro(np.ones((1, 2))), np.ones((1, 2))):  # all targets hard, or some
        ind2, ptr2, key2 = np.zeros(8, np.int32), np.zeros(4, np.int32), np.zeros(3, np.int64)
        ones = np.ones(1)
        layout_rows(seg, basis, ones, ones, 1, 1, 2, ind2, np.ones(8), ptr2, np.ones(3), key2)
    cp = ro(np.ones((2, 2, 1)))
    joint_rhs(cp, np.ones((1, 6)), np.ones((1, 2, 1)))
    for given in (ro(np.ones((1, 1))), np.ones((1, 1))):  # targets: the caller's array
        field_vectors(given, ro(np.ones((1, 2))), seg, cp)
    for eps in (ro(np.ones((1, 1, 1))), np.ones((1, 1, 1))):
        block_cost(blocks, eps)
    bp = ro(np.array([0.0, 1.0, 2.0]))
    for given_t in (ro(np.array([0.5])), np.array([0.5])):  # the caller's target times
        locate_targets(bp, given_t, ro(np.ones(2)), 2)
    row_scales(np.ones(1))
