"""Compiled kernels (numba) for the answer check of :mod:`btd_qp.answer` and the compiled
re-solve's data (:mod:`btd_qp.compiled`); numba mode only.

:func:`check` computes what the numpy path of :class:`btd_qp.answer._Evaluation` computes —
the constraint rows at ``x``, their residuals, scales and relative violations, their maxima
per block, BTD family and cone batch and per source, the relative KKT error and the soft
targets' largest miss — with the same formulas and the same order of summation, in one call
instead of some eighty small numpy calls (tested equal to 1e-12 relative,
``tests/test_compiled_fast.py``, ``tests/test_compiled_resolve.py``). The caller keeps every
decision and message of the check; only the arithmetic moves here. :func:`btd_data` computes
a re-solve's BTD right-hand sides, linear cost and constant from the targets (and checks that
they are finite). Loaded by :func:`btd_qp.answer._kernels` when ``BTD_QP_ACCELERATOR=numba``
(the real-time loop's mode).

:func:`kkt_error` (the KKT error of other duals than the check's) takes the plan's constant
parts in tuples, built once per plan values (:meth:`btd_qp.answer._Plan._set_values`):
``r_coo = (row_of, cols, data, abs_data, n_rows)``, the stacked constraint matrix ``R`` entry
by entry (row and column indices (nnz,), values and their absolute values (nnz,), its number
of rows); ``cones = (F_idx, t_idx, row_ptr, norms)``, every cone's rows of ``F`` in ``R``
(Σ p·q,), its row of ``c`` (n_c,), where its rows lie in ``F_idx`` (cone ``i``: ``row_ptr[i]``
to ``row_ptr[i + 1]``, (n_c + 1,)) and its norm ``‖F_i‖₁ + ‖c_i‖₁`` (n_c,). :func:`check`
takes the same arrays packed into two (fewer arguments: a call's dispatch costs per
argument) and writes every array into one buffer ``work`` that the caller allocates (one
allocation per check, views taken only where read), cut into the parts named by
:data:`btd_qp.answer._WORK_PARTS`, in that order.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, boundscheck=False, nogil=True, error_model="numpy")
def _rows_into(  # pragma: no cover - compiled
    x: np.ndarray,
    r_coo: tuple,
    lin_idx: np.ndarray,
    ineq_mask: np.ndarray,
    rhs_head: np.ndarray,
    rhs_tail: np.ndarray,
    lin_norms: np.ndarray,
    lin_floor: np.ndarray,
    cones: tuple,
    g: np.ndarray,
    e: np.ndarray,
    cone_floor: np.ndarray,
    coords: float,
    out: tuple,
) -> float:
    """The rows of :class:`~btd_qp.answer._Evaluation` at ``x`` written into ``out =
    (values, lin_signed, lin_res, lin_scale, lin_rel, cone_X, cone_t, cone_xnorm, cone_res,
    cone_scale, cone_rel)``; returns ``xmax = ‖x‖∞``. The linear rows' right-hand sides
    are ``rhs_head`` then ``rhs_tail``."""
    row_of, cols, data, _, _ = r_coo
    cone_F_idx, cone_t_idx, cone_ptr, cone_norms = cones
    values, lin_signed, lin_res, lin_scale, lin_rel = out[0], out[1], out[2], out[3], out[4]
    cone_X, cone_t, cone_xnorm, cone_res, cone_scale, cone_rel = out[5:]
    values[:] = 0.0
    for k in range(data.size):  # R x in the order of np.bincount
        values[row_of[k]] += data[k] * x[cols[k]]
    xmax = 0.0
    for v in x:
        xmax = max(xmax, abs(v))
    n_head = rhs_head.size
    for i in range(lin_idx.size):
        rhs = rhs_head[i] if i < n_head else rhs_tail[i - n_head]
        s = values[lin_idx[i]] - rhs
        lin_signed[i] = s
        r = max(s, 0.0) if ineq_mask[i] else s
        lin_res[i] = r
        lin_scale[i] = max(abs(rhs), lin_norms[i] * xmax)
        viol = abs(r)
        lin_rel[i] = viol / lin_scale[i] if viol > lin_floor[i] * coords else 0.0
    for c in range(cone_t_idx.size):
        ss = 0.0
        gg = 0.0
        for j in range(cone_ptr[c], cone_ptr[c + 1]):
            X = values[cone_F_idx[j]] + g[j]
            cone_X[j] = X
            ss += X * X
            gg += g[j] * g[j]
        xn = np.sqrt(ss)
        t = values[cone_t_idx[c]] + e[c]
        cone_t[c] = t
        cone_xnorm[c] = xn
        r = max(xn - t, 0.0)
        cone_res[c] = r
        sc = max(max(np.sqrt(gg), abs(e[c])), cone_norms[c] * xmax)
        cone_scale[c] = sc
        cone_rel[c] = r / sc if r > cone_floor[c] * coords else 0.0
    return xmax


@numba.njit(cache=True, boundscheck=False, nogil=True, error_model="numpy")
def kkt_error(  # pragma: no cover - compiled
    px: np.ndarray,
    q: np.ndarray,
    r_coo: tuple,
    eq_idx: np.ndarray,
    ineq_idx: np.ndarray,
    nu: np.ndarray,
    mu: np.ndarray,
    ineq_norms: np.ndarray,
    ineq_signed: np.ndarray,
    ineq_scale: np.ndarray,
    cones: tuple,
    w_all: np.ndarray,
    u_all: np.ndarray,
    cone_X: np.ndarray,
    cone_t: np.ndarray,
    cone_xnorm: np.ndarray,
    cone_scale: np.ndarray,
    p_norm: float,
    coords: float,
    xmax: float,
    y: np.ndarray,
    rty: np.ndarray,
    abs_rty: np.ndarray,
) -> float:
    """:meth:`btd_qp.answer._Evaluation.kkt_error` from the evaluation's arrays; ``y``
    (n_rows,), ``rty`` and ``abs_rty`` (n,) are scratch arrays (overwritten)."""
    row_of, cols, data, abs_data, _ = r_coo
    cone_F_idx, cone_t_idx, cone_ptr, cone_norms = cones
    n = px.size
    y[:] = 0.0
    for i in range(eq_idx.size):
        y[eq_idx[i]] = nu[i]
    for i in range(ineq_idx.size):
        y[ineq_idx[i]] = mu[i]
    for j in range(cone_F_idx.size):
        y[cone_F_idx[j]] = -u_all[j]
    for c in range(cone_t_idx.size):
        y[cone_t_idx[c]] = -w_all[c]
    rty[:] = 0.0
    abs_rty[:] = 0.0
    for k in range(data.size):  # Rᵀ y and |R|ᵀ|y| in the order of np.bincount
        yk = y[row_of[k]]
        rty[cols[k]] += data[k] * yk
        abs_rty[cols[k]] += abs_data[k] * abs(yk)
    m_px = 0.0
    m_q = 0.0
    m_ry = 0.0
    for i in range(n):
        m_px = max(m_px, abs(px[i]))
        m_q = max(m_q, abs(q[i]))
        m_ry = max(m_ry, abs_rty[i])
    scale = max(max(max(m_px, m_q), m_ry), 1e-8 * p_norm * coords)
    if scale == 0.0:
        return 0.0
    g_max = 0.0
    for i in range(n):
        g_max = max(g_max, abs((px[i] + q[i]) + rty[i]))
    worst = g_max / scale
    dual_scale = max(scale, p_norm * max(coords, xmax))
    if mu.size:
        share_min = np.inf
        comp_max = 0.0
        for i in range(mu.size):
            share = mu[i] * ineq_norms[i] / dual_scale
            share_min = min(share_min, share)
            slack = max(-ineq_signed[i], 0.0)
            if ineq_scale[i] > 0:
                comp_max = max(comp_max, abs(share) * slack / ineq_scale[i])
        worst = max(worst, max(0.0, -share_min))
        worst = max(worst, comp_max)
    n_c = cone_t_idx.size
    if n_c:
        dv_max = 0.0
        rel_max = 0.0
        for c in range(n_c):
            uu = 0.0
            ux = 0.0
            for j in range(cone_ptr[c], cone_ptr[c + 1]):
                uu += u_all[j] * u_all[j]
                ux += u_all[j] * cone_X[j]
            share = cone_norms[c] / dual_scale
            dv_max = max(dv_max, max(np.sqrt(uu) - w_all[c], 0.0) * share)
            gap = abs(w_all[c] * cone_t[c] + ux) * share
            cscale = max(max(abs(cone_t[c]), cone_xnorm[c]), cone_scale[c])
            if cscale > 0:
                rel_max = max(rel_max, gap / cscale)
        worst = max(worst, dv_max)
        worst = max(worst, rel_max)
    return worst


@numba.njit(cache=True, boundscheck=False, nogil=True, error_model="numpy")
def _segment_max(  # pragma: no cover - compiled
    values: np.ndarray,
    order: np.ndarray,
    starts: np.ndarray,
    scale: np.ndarray,
    absolute: bool,
    out: np.ndarray,
) -> None:
    """``out = np.maximum.reduceat(v, starts)`` of ``v = values[order]`` (``order`` empty:
    the values themselves), in absolute value if ``absolute``, times ``scale`` if not
    empty; segment ``j`` from ``starts[j]`` to ``starts[j + 1]`` (the last one to the end),
    each non-empty; a NaN kept, as numpy keeps it."""
    n = order.size if order.size else values.size
    for j in range(out.size):
        stop = starts[j + 1] if j + 1 < starts.size else n
        m = -np.inf
        for i in range(starts[j], stop):
            v = values[order[i]] if order.size else values[i]
            if absolute:
                v = abs(v)
            if scale.size:
                v = v * scale[i]
            if v != v:
                m = v
                break
            m = max(m, v)
        out[j] = m


@numba.njit(cache=True, boundscheck=False, nogil=True, error_model="numpy")
def _per_source(work: np.ndarray, cuts: np.ndarray, keys: tuple) -> None:  # pragma: no cover
    """The figures per source of :meth:`btd_qp.answer._Evaluation.relative` and
    ``violations`` from the maxima per block, family and batch (parts 11 to 16), in the order
    of the plan's keys: ``keys = (rel_lin, rel_btd, rel_cone, viol_lin, viol_cone)``, the
    position of each linear block's, BTD family's and cone batch's maximum (−1: the BTD block,
    not a source). A plugin's figure is the largest of its blocks' (from 0, with Python's
    ``max``); a BTD family's its own maximum."""
    rel_lin, rel_btd, rel_cone, viol_lin, viol_cone = keys
    rel = _part(work, cuts, 23)
    viol = _part(work, cuts, 24)
    rel[:] = 0.0
    viol[:] = 0.0
    lin_rel, lin_res = _part(work, cuts, 11), _part(work, cuts, 12)
    btd_rel = _part(work, cuts, 13)
    cone_rel, cone_res = _part(work, cuts, 15), _part(work, cuts, 16)
    for j in range(rel_lin.size):
        k = rel_lin[j]
        if k >= 0:
            rel[k] = lin_rel[j] if lin_rel[j] > rel[k] else rel[k]
    for f in range(rel_btd.size):
        rel[rel_btd[f]] = btd_rel[f]
    for b in range(rel_cone.size):
        k = rel_cone[b]
        rel[k] = cone_rel[b] if cone_rel[b] > rel[k] else rel[k]
    for j in range(viol_lin.size):
        k = viol_lin[j]
        if k >= 0:
            viol[k] = lin_res[j] if lin_res[j] > viol[k] else viol[k]
    for b in range(viol_cone.size):
        k = viol_cone[b]
        viol[k] = cone_res[b] if cone_res[b] > viol[k] else viol[k]


@numba.njit(cache=True, boundscheck=False, nogil=True, error_model="numpy", inline="always")
def _part(work: np.ndarray, cuts: np.ndarray, i: int) -> np.ndarray:  # pragma: no cover
    """Part ``i`` of the buffer ``work`` (``cuts[i]`` to ``cuts[i + 1]``)."""
    return work[cuts[i] : cuts[i + 1]]


#: The number of index arrays and of value arrays packed for :func:`check` (their order:
#: :data:`btd_qp.answer._INT_PARTS`, :data:`btd_qp.answer._FLOAT_PARTS`).
N_INTS, N_FLOATS = 20, 7


@numba.njit(cache=True, boundscheck=False, nogil=True, error_model="numpy", inline="always")
def _ints(ints: np.ndarray, i: int) -> np.ndarray:  # pragma: no cover - compiled
    """Index array ``i`` of the packed ``ints`` (its first entries are the offsets)."""
    return ints[ints[i] : ints[i + 1]]


@numba.njit(cache=True, boundscheck=False, nogil=True, error_model="numpy", inline="always")
def _floats(ints: np.ndarray, floats: np.ndarray, i: int) -> np.ndarray:  # pragma: no cover
    """Value array ``i`` of the packed ``floats`` (offsets after the index arrays')."""
    return floats[ints[N_INTS + 1 + i] : ints[N_INTS + 2 + i]]


@numba.njit(cache=True, boundscheck=False, nogil=True, error_model="numpy")
def check(  # pragma: no cover - compiled
    x: np.ndarray,
    px: np.ndarray,
    q: np.ndarray,
    ref_max: float,
    targets: np.ndarray,
    soft_rows: np.ndarray,
    vectors: np.ndarray,
    rhs_head: np.ndarray,
    rhs_tail: np.ndarray,
    g: np.ndarray,
    e: np.ndarray,
    nu: np.ndarray,
    mu: np.ndarray,
    w_all: np.ndarray,
    u_all: np.ndarray,
    with_kkt: bool,
    p_norm: float,
    n_rows: int,
    work: np.ndarray,
    ints: np.ndarray,
    floats: np.ndarray,
) -> tuple:
    """The whole check of :class:`~btd_qp.answer._Evaluation` in one call: the coordinates'
    magnitude, the rows, the maxima per block, BTD family and cone batch, the figures per
    source that its ``relative``, ``violations`` and ``btd_residuals`` read, the soft
    targets' miss and (``with_kkt``) the KKT error, every array written into ``work`` (cut
    into the parts :data:`btd_qp.answer._WORK_PARTS`).

    The plan's constant arrays come packed (few arguments: the call's dispatch costs per
    argument): ``ints`` holds the offsets of its index arrays and of ``floats``' value
    arrays, then the index arrays (:data:`btd_qp.answer._INT_PARTS`: the rows and columns of
    ``R``'s entries, the linear rows, the cones' rows, the segments of the maxima, the soft
    targets, where each figure goes, the cuts of ``work``); ``floats`` the value arrays
    (:data:`btd_qp.answer._FLOAT_PARTS`: ``R``'s values and their absolute values, the
    linear rows' norms and floors, the cones' norms and floors, the BTD rows' unscaling).

    ``ref_max`` is ``max |Q|`` of the reference and ``targets`` the raveled targets (the
    coordinates are ``max(|Q|, |T|)``); ``soft_rows`` the soft targets' rows ``J_s``
    (m_s, N) dense, or (0, 0) to leave their miss to the caller; ``vectors`` the problem's
    ``T − J Q`` (m, d); the linear rows' right-hand sides are ``rhs_head`` then
    ``rhs_tail``; ``g``, ``e`` the cones' vectors; ``(nu, mu, w_all, u_all)`` the duals
    (empty without ``with_kkt``).

    Returns ``(coords, xmax, kkt, soft_miss)``: ``kkt`` −1 without ``with_kkt``;
    ``soft_miss = max_j ‖J_j (x as (N, d)) − vectors_j‖`` over the soft targets (the largest
    miss of a soft target, as :func:`btd_qp.answer._result` reports it), −1 when not
    computed.
    """
    r_coo = (_ints(ints, 0), _ints(ints, 1), _floats(ints, floats, 0), _floats(ints, floats, 1))
    r_coo = (r_coo[0], r_coo[1], r_coo[2], r_coo[3], n_rows)
    lin_idx, ineq_mask = _ints(ints, 2), _ints(ints, 3)
    lin_norms, lin_floor = _floats(ints, floats, 2), _floats(ints, floats, 3)
    eq_idx, ineq_idx = _ints(ints, 4), _ints(ints, 5)
    cones = (_ints(ints, 6), _ints(ints, 7), _ints(ints, 8), _floats(ints, floats, 4))
    cone_floor = _floats(ints, floats, 5)
    lin_starts, btd_order, btd_starts = _ints(ints, 9), _ints(ints, 10), _ints(ints, 11)
    btd_unscale, batch_starts = _floats(ints, floats, 6), _ints(ints, 12)
    soft_index = _ints(ints, 13)
    keys = (_ints(ints, 14), _ints(ints, 15), _ints(ints, 16), _ints(ints, 17), _ints(ints, 18))
    cuts = _ints(ints, 19)
    coords = ref_max
    for v in targets:
        coords = max(coords, abs(v))
    rows = (
        _part(work, cuts, 0),
        _part(work, cuts, 1),
        _part(work, cuts, 2),
        _part(work, cuts, 3),
        _part(work, cuts, 4),
        _part(work, cuts, 5),
    )
    rows_c = (
        _part(work, cuts, 6),
        _part(work, cuts, 7),
        _part(work, cuts, 8),
        _part(work, cuts, 9),
        _part(work, cuts, 10),
    )
    xmax = _rows_into(
        x,
        r_coo,
        lin_idx,
        ineq_mask,
        rhs_head,
        rhs_tail,
        lin_norms,
        lin_floor,
        cones,
        g,
        e,
        cone_floor,
        coords,
        rows + rows_c,
    )
    lin_signed, lin_res, lin_scale, lin_rel = (
        _part(work, cuts, 1),
        _part(work, cuts, 2),
        _part(work, cuts, 3),
        _part(work, cuts, 4),
    )
    none_i = np.zeros(0, np.intp)
    none_f = np.zeros(0)
    _segment_max(lin_rel, none_i, lin_starts, none_f, False, _part(work, cuts, 11))
    _segment_max(lin_res, none_i, lin_starts, none_f, True, _part(work, cuts, 12))
    _segment_max(lin_rel, btd_order, btd_starts, none_f, False, _part(work, cuts, 13))
    _segment_max(lin_res, btd_order, btd_starts, btd_unscale, True, _part(work, cuts, 14))
    _segment_max(_part(work, cuts, 10), none_i, batch_starts, none_f, False, _part(work, cuts, 15))
    _segment_max(_part(work, cuts, 8), none_i, batch_starts, none_f, False, _part(work, cuts, 16))
    _per_source(work, cuts, keys)
    kkt = -1.0
    if with_kkt:
        ineq_norms, ineq_signed, ineq_scale = (
            _part(work, cuts, 20),
            _part(work, cuts, 21),
            _part(work, cuts, 22),
        )
        j = 0
        for i in range(lin_idx.size):  # the inequality rows, in order (a boolean mask)
            if ineq_mask[i]:
                ineq_norms[j] = lin_norms[i]
                ineq_signed[j] = lin_signed[i]
                ineq_scale[j] = lin_scale[i]
                j += 1
        kkt = kkt_error(
            px,
            q,
            r_coo,
            eq_idx,
            ineq_idx,
            nu,
            mu,
            ineq_norms,
            ineq_signed,
            ineq_scale,
            cones,
            w_all,
            u_all,
            _part(work, cuts, 5),
            _part(work, cuts, 6),
            _part(work, cuts, 7),
            _part(work, cuts, 9),
            p_norm,
            coords,
            xmax,
            _part(work, cuts, 17),
            _part(work, cuts, 18),
            _part(work, cuts, 19),
        )
    soft_miss = -1.0
    if soft_rows.shape[0]:
        d = vectors.shape[1]
        best = 0.0
        for k in range(soft_rows.shape[0]):
            j = soft_index[k]
            acc = 0.0
            for c in range(d):
                s = 0.0
                for i in range(soft_rows.shape[1]):
                    s += soft_rows[k, i] * x[i * d + c]
                miss = s - vectors[j, c]
                acc += miss * miss
            best = max(best, acc)
        soft_miss = np.sqrt(best)
    return coords, xmax, kkt, soft_miss


@numba.njit(cache=True, boundscheck=False, nogil=True, error_model="numpy")
def btd_data(  # pragma: no cover - compiled
    T: np.ndarray,
    maps: np.ndarray,
    offsets: np.ndarray,
    n_b: int,
    JQ: np.ndarray,
    soft: tuple,
    cost_scale: float,
    out: np.ndarray,
) -> tuple:
    """The BTD data of :meth:`btd_qp.compiled.CompiledDeformation._btd_data` in one call.

    ``T`` (m, d) are the targets; ``maps`` ``[B_T; C_T]`` (rows + N, m) and ``offsets``
    ``[B_Q Q; C_Q Q]`` (rows + N, d) the stacked maps of the right-hand sides and the linear
    cost; ``n_b`` the number of rows of ``B_T``; ``JQ`` (m, d) the reference at the target
    times; ``soft = (index, J_s Q, weights)`` the soft targets (index (m_s,), (m_s, d),
    (m_s,)). Written into ``out`` ((rows + N + m)·d,): ``b = B_T T + B_Q Q`` (rows·d,), then
    ``q = C_T T + C_Q Q`` (N·d,), then the vectors ``T − J Q`` (m·d,), all raveled.

    Returns ``(finite, r)``: whether every target is finite (if not, nothing is computed:
    the caller's validation reports it) and ``r = c Σ_j w_j ‖T_j − J_j Q‖²`` over the soft
    targets.
    """
    m, d = T.shape
    soft_index, jq, w = soft
    for j in range(m):
        for c in range(d):
            if not np.isfinite(T[j, c]):
                return False, 0.0
    rows = maps.shape[0]
    for i in range(rows):
        for c in range(d):
            s = 0.0
            for j in range(m):
                s += maps[i, j] * T[j, c]
            out[i * d + c] = s + offsets[i, c]
    at = rows * d
    for j in range(m):
        for c in range(d):
            out[at + j * d + c] = T[j, c] - JQ[j, c]
    r = 0.0
    for k in range(soft_index.size):
        j = soft_index[k]
        acc = 0.0
        for c in range(d):
            v = T[j, c] - jq[k, c]
            acc += v * v
        r += w[k] * acc
    return True, cost_scale * r
