"""Compiled kernels (numba) of the planning cycle; imported only through :mod:`btd_qp.pfp._fast`.

Each kernel computes what the numpy functions it replaces compute (the reference functions
of :mod:`btd_qp.pfp.fields` and :mod:`btd_qp.pfp.prediction`, which stay the specification),
the same formulas in loops, summed in another order: equal to about 1e-15 relative
(``tests/test_pfp_fast.py`` checks 1e-12). No input checks: the callers pass the planner's
own, already validated arrays.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ..exceptions import ConfigurationError

_JIT = {"cache": True, "nogil": True, "boundscheck": False, "error_model": "numpy"}
_RHO_FLOOR = 1e-12  # as fields._RHO_FLOOR


@numba.njit(**_JIT)
def _urad(
    c00: float, c01: float, c10: float, c11: float, k_sigma: float
) -> float:  # pragma: no cover
    """``fields._uncertainty_radius`` of one 2 × 2 covariance."""
    b = 0.5 * (c01 + c10)
    d = 0.5 * (c00 - c11)
    lam = 0.5 * (c00 + c11) + math.sqrt(d * d + b * b)  # hypot: no overflow at these scales
    return k_sigma * math.sqrt(max(lam, 0.0))


@numba.njit(**_JIT)
def _fold1(p: float, lo: float, hi: float) -> tuple[float, float]:  # pragma: no cover
    """``prediction._fold`` of one coordinate: folded value and reflection parity."""
    w = hi - lo
    if not w > 0:
        return p, 0.0
    y = p - lo
    if not 0.0 < y < 2.0 * w:  # inside: np.mod's result is y itself (fmod is exact)
        y = np.mod(y, 2.0 * w)
    if y > w:
        return lo + (2.0 * w - y), 1.0
    return lo + y, 0.0


@numba.njit(**_JIT)
def _firas(rho: float, gain: float, rho0: float, fmax: float) -> float:  # pragma: no cover
    """``fields._firas`` of one clearance."""
    r = max(rho, _RHO_FLOOR)
    inv = 1.0 / r
    mag = gain * (inv - 1.0 / rho0) * inv * inv
    return min(max(mag, 0.0), fmax)


@numba.njit(**_JIT)
def track_reach(
    X: np.ndarray,
    P: np.ndarray,
    radii: np.ndarray,
    room: np.ndarray,
    use_room: bool,
    times: np.ndarray,
    q_obs: np.ndarray,
    robot_P: np.ndarray,
    q_rob: np.ndarray,
    robot_radius: float,
    k_sigma: float,
    sub: int,
    cap: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover
    """Obstacle positions on the grid, the reach, and the covariances at every ``sub``-th node.

    ``HorizonPredictor.track`` (rebounds, mirrored covariances) for the obstacles and the
    robot, and the planner's reach ``r_r + r_o + min(k_σ√λ_max(P_r), c) + min(k_σ√λ_max(P_o),
    c)`` with the cap ``c`` (``inf``: none; ``PFPConfig.field_uncertainty_cap``).

    Returns ``positions (n, N, 2)``, ``reach (n, N)``, ``obstacle_cov (n, M, 2, 2)`` and
    ``robot_cov (M, 2, 2)`` with ``M = ⌈N / sub⌉``.
    """
    n = X.shape[0]
    N = times.shape[0]
    M = (N + sub - 1) // sub
    pos = np.empty((n, N, 2))
    reach = np.empty((n, N))
    obs_cov = np.empty((n, M, 2, 2))
    rob_cov = np.empty((M, 2, 2))
    rob_r = np.empty(N)
    for j in range(N):
        t = times[j]
        c00 = _cov_at(robot_P, q_rob, j, t, 0, 0)  # scalars: no array per node
        c01 = _cov_at(robot_P, q_rob, j, t, 0, 1)
        c10 = _cov_at(robot_P, q_rob, j, t, 1, 0)
        c11 = _cov_at(robot_P, q_rob, j, t, 1, 1)
        rob_r[j] = min(_urad(c00, c01, c10, c11, k_sigma), cap)
        if j % sub == 0:
            _store_cov(rob_cov[j // sub], c00, c01, c10, c11)
    for i in range(n):
        lo0, lo1 = room[0] + radii[i], room[1] + radii[i]
        hi0, hi1 = room[2] - radii[i], room[3] - radii[i]
        x0, x1 = X[i, 0] + times[0] * X[i, 2], X[i, 1] + times[0] * X[i, 3]
        # centre in the room (also just past the contact line): folded; wall discs are not
        inside = use_room and room[0] <= x0 <= room[2] and room[1] <= x1 <= room[3]
        base = robot_radius + radii[i]
        # the reach first: a mirrored covariance (sign −1 off diagonal) has the same radius
        for j in range(N):
            c00, c01, c10, c11 = _obstacle_cov_at(P, q_obs, i, j, times[j])
            reach[i, j] = base + rob_r[j] + min(_urad(c00, c01, c10, c11, k_sigma), cap)
        for j in range(N):
            t = times[j]
            p0 = X[i, 0] + t * X[i, 2]
            p1 = X[i, 1] + t * X[i, 3]
            sign = 1.0
            if inside:
                p0, f0 = _fold1(p0, lo0, hi0)
                p1, f1 = _fold1(p1, lo1, hi1)
                sign = 1.0 - 2.0 * np.mod(f0 + f1, 2.0)
            pos[i, j, 0] = p0
            pos[i, j, 1] = p1
            if j % sub == 0:
                c00, c01, c10, c11 = _obstacle_cov_at(P, q_obs, i, j, t)
                _store_cov(obs_cov[i, j // sub], c00, c01 * sign, c10 * sign, c11)
    return pos, reach, obs_cov, rob_cov


@numba.njit(inline="always", **_JIT)
def _cov_at(
    P: np.ndarray, q: np.ndarray, j: int, t: float, a: int, b: int
) -> float:  # pragma: no cover
    """Entry ``(a, b)`` of the position covariance ``t`` after ``P``: ``P_ab + t (P_a,2+b +
    P_b,2+a) + t² P_2+a,2+b + q[j]_ab`` (the robot's, unmirrored)."""
    return P[a, b] + t * (P[a, 2 + b] + P[b, 2 + a]) + t * t * P[2 + a, 2 + b] + q[j, a, b]


@numba.njit(inline="always", **_JIT)
def _obstacle_cov_at(
    P: np.ndarray, q: np.ndarray, i: int, j: int, t: float
) -> tuple[float, float, float, float]:  # pragma: no cover
    """Obstacle ``i``'s position covariance ``t`` after ``P[i]`` (before any mirroring),
    ``(c00, c01, c10, c11)``."""
    c00 = P[i, 0, 0] + t * (P[i, 0, 2] + P[i, 0, 2]) + t * t * P[i, 2, 2] + q[j, 0, 0]
    c01 = P[i, 0, 1] + t * (P[i, 0, 3] + P[i, 1, 2]) + t * t * P[i, 2, 3] + q[j, 0, 1]
    c10 = P[i, 1, 0] + t * (P[i, 1, 2] + P[i, 0, 3]) + t * t * P[i, 3, 2] + q[j, 1, 0]
    c11 = P[i, 1, 1] + t * (P[i, 1, 3] + P[i, 1, 3]) + t * t * P[i, 3, 3] + q[j, 1, 1]
    return c00, c01, c10, c11


@numba.njit(inline="always", **_JIT)
def _store_cov(
    out: np.ndarray, c00: float, c01: float, c10: float, c11: float
) -> None:  # pragma: no cover
    """``out (2, 2) = [[c00, c01], [c10, c11]]``."""
    out[0, 0] = c00
    out[0, 1] = c01
    out[1, 0] = c10
    out[1, 1] = c11


@numba.njit(**_JIT)
def continuous_repulsion(
    robot: np.ndarray,
    obs: np.ndarray,
    reach: np.ndarray,
    gain: float,
    rho0: float,
    fmax: float,
    out: np.ndarray,
) -> None:  # pragma: no cover
    """``fields._repulsion(..., window=True)`` into ``out (N, 2)`` (window clearance, FIRAS, sum):
    :func:`_repulsion_xy` on the robot's coordinates."""
    N = out.shape[0]
    fx = np.empty(N)
    fy = np.empty(N)
    _repulsion_xy(robot[:, 0], robot[:, 1], obs, reach, gain, rho0, fmax, fx, fy)
    out[:, 0] = fx
    out[:, 1] = fy


#: An interval whose relative path stays farther than ``(ρ₀ + R) · _FAR`` along x or y from
#: the obstacle has both clearances ``≥ ρ₀`` as :func:`_repulsion_xy` rounds them (the
#: margin is ~10⁷ times their rounding), so its FIRAS terms are zero without computing them.
_FAR = 1.0 + 1e-9


@numba.njit(**_JIT)
def _repulsion_xy(
    px: np.ndarray,
    py: np.ndarray,
    obs: np.ndarray,
    reach: np.ndarray,
    gain: float,
    rho0: float,
    fmax: float,
    fx: np.ndarray,
    fy: np.ndarray,
) -> None:  # pragma: no cover
    """``fields._repulsion(..., window=True)`` of the points ``(px, py) (N,)`` into ``fx, fy``.

    On every interval, the closest approach on each half; a node takes the smaller of its
    two half-windows. A clearance ``≥ ρ₀`` gives no FIRAS term; an interval certified that
    far (:data:`_FAR`) gets ``+∞`` for both, which selects and pushes exactly as the computed
    values would: the forces are those of the full computation, bit for bit.
    """
    n, N = reach.shape
    fx[:] = 0.0
    fy[:] = 0.0
    for i in range(n):
        # the candidate of the node's left half-window (second half of interval j − 1)
        left_r, left_d, left_x, left_y = math.inf, 0.0, 0.0, 0.0
        for j in range(N - 1):
            ax = px[j] - obs[i, j, 0]
            ay = py[j] - obs[i, j, 1]
            bx = px[j + 1] - obs[i, j + 1, 0] - ax
            by = py[j + 1] - obs[i, j + 1, 1] - ay
            R = max(reach[i, j], reach[i, j + 1])
            if _far(ax, ay, bx, by, (R + rho0) * _FAR):
                r1, d1, q1x, q1y = math.inf, 0.0, 0.0, 0.0
                r2, d2, q2x, q2y = math.inf, 0.0, 0.0, 0.0
            else:
                r1, d1, q1x, q1y, r2, d2, q2x, q2y = _half_clearances(ax, ay, bx, by, R)
            if j == 0 or not left_r <= r1:
                if r1 < rho0:
                    _add_push(fx, fy, j, _firas(r1, gain, rho0, fmax), q1x, q1y, d1)
            elif left_r < rho0:
                _add_push(fx, fy, j, _firas(left_r, gain, rho0, fmax), left_x, left_y, left_d)
            left_r, left_d, left_x, left_y = r2, d2, q2x, q2y
        if left_r < rho0:
            _add_push(fx, fy, N - 1, _firas(left_r, gain, rho0, fmax), left_x, left_y, left_d)


@numba.njit(inline="always", **_JIT)
def _far(ax: float, ay: float, bx: float, by: float, lim: float) -> bool:  # pragma: no cover
    """Whether the relative path ``a + s b``, ``s ∈ [0, 1]``, stays beyond ``lim`` along x or
    y: it lies between ``a`` and ``a + b`` coordinate by coordinate, rounded or not (a
    rounded ``a + fl(s b)`` is monotone in ``s``)."""
    ex, ey = ax + bx, ay + by
    return min(ax, ex) > lim or max(ax, ex) < -lim or min(ay, ey) > lim or max(ay, ey) < -lim


@numba.njit(inline="always", **_JIT)
def _half_clearances(
    ax: float, ay: float, bx: float, by: float, R: float
) -> tuple[float, float, float, float, float, float, float, float]:  # pragma: no cover
    """``fields._window_clearance`` of one interval: the closest approach of ``a + s b`` on
    each half (``s ∈ [0, ½]``, ``[½, 1]``) as clearance, distance and relative position
    ``(r, d, qx, qy)``, first half then second."""
    bb = bx * bx + by * by
    ab = ax * bx + ay * by
    s = -ab / bb if bb > 0.0 else 0.0
    s1 = min(max(s, 0.0), 0.5)
    s2 = min(max(s, 0.5), 1.0)
    q1x, q1y = ax + s1 * bx, ay + s1 * by
    q2x, q2y = ax + s2 * bx, ay + s2 * by
    d1 = math.sqrt(q1x * q1x + q1y * q1y)
    d2 = math.sqrt(q2x * q2x + q2y * q2y)
    return d1 - R, d1, q1x, q1y, d2 - R, d2, q2x, q2y


@numba.njit(inline="always", **_JIT)
def _push(mag: float, dx: float, dy: float, dist: float) -> tuple[float, float]:  # pragma: no cover
    """``fields._summed_push`` of one term: ``mag`` along ``(dx, dy)/dist`` (+x if ``dist = 0``)."""
    if dist > 0.0:
        scale = mag / dist
        return scale * dx, scale * dy
    return mag, 0.0


@numba.njit(inline="always", **_JIT)
def _add_push(
    fx: np.ndarray, fy: np.ndarray, j: int, mag: float, dx: float, dy: float, dist: float
) -> None:  # pragma: no cover
    """:func:`_push` added to node ``j`` of ``fx, fy``."""
    px, py = _push(mag, dx, dy, dist)
    fx[j] += px
    fy[j] += py


@numba.njit(**_JIT)
def _point_push(
    dx: float, dy: float, reach: float, gain: float, rho0: float, fmax: float, unit: bool
) -> tuple[float, float]:  # pragma: no cover
    """FIRAS push of one obstacle on a point ``(dx, dy)`` away, clearance ``|d| − reach``.

    ``unit``: ``mag · (d/|d|)`` (the reactive baseline's ``_force``); else ``(mag/|d|) · d``
    (``fields._summed_push``). Coincident centres push along +x.
    """
    dist = math.hypot(dx, dy)
    mag = _firas(dist - reach, gain, rho0, fmax)
    if unit and dist > 0.0:
        return mag * (dx / dist), mag * (dy / dist)
    return _push(mag, dx, dy, dist)


@numba.njit(**_JIT)
def field_iterations(
    base_grid: np.ndarray,
    E_start: np.ndarray,
    E_vals: np.ndarray,
    g_vt: np.ndarray,
    EGt: np.ndarray,
    eps_start: np.ndarray,
    node_gain: np.ndarray,
    obs: np.ndarray,
    reach: np.ndarray,
    gain: float,
    rho0: float,
    fmax: float,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover
    """The continuous cycle's field iterations (``BTDPFPPlanner._plan_continuous``).

    ``points = base_grid + E ε``, ``ε = G_v Δ[1:] + ε_start``; each iteration adds
    ``node_gain · F(points)`` to ``Δ``. Row ``j`` of the evaluation matrix ``E`` is nonzero
    only on its segment's control points: ``E[j, E_start[j] + w] = E_vals[j, w]``.
    ``EGt = (E G_v)ᵀ`` is the pre-folded map of ``Δ[1:]`` to the points and ``g_vt = G_vᵀ``
    (both transposed: a node's column is contiguous; nodes without displacement are skipped).
    The points are kept as x and y arrays (contiguous columns: vector loops; every entry
    summed in the same order). Returns ``ε (K, 2)``, ``Δ (N, 2)`` and the last force.
    """
    N = base_grid.shape[0]
    W = E_vals.shape[1]
    sx = np.empty(N)
    sy = np.empty(N)
    for j in range(N):
        acc_x, acc_y = base_grid[j, 0], base_grid[j, 1]
        for w in range(W):
            acc_x += E_vals[j, w] * eps_start[E_start[j] + w, 0]
            acc_y += E_vals[j, w] * eps_start[E_start[j] + w, 1]
        sx[j], sy[j] = acc_x, acc_y
    px, py = sx.copy(), sy.copy()
    delta = np.zeros((N, 2))
    fx, fy = np.zeros(N), np.zeros(N)
    for it in range(iterations):
        _repulsion_xy(px, py, obs, reach, gain, rho0, fmax, fx, fy)
        for j in range(N):
            delta[j, 0] += node_gain[j] * fx[j]
            delta[j, 1] += node_gain[j] * fy[j]
        if it + 1 == iterations:
            break  # the points of the last displacements are not needed
        px[:] = sx
        py[:] = sy
        _add_columns(px, py, EGt, delta)
    K = eps_start.shape[0]
    ex, ey = np.empty(K), np.empty(K)
    for r in range(K):
        ex[r], ey[r] = eps_start[r, 0], eps_start[r, 1]
    _add_columns(ex, ey, g_vt, delta)
    eps = np.empty((K, 2))
    eps[:, 0] = ex
    eps[:, 1] = ey
    force = np.empty((N, 2))
    force[:, 0] = fx
    force[:, 1] = fy
    return eps, delta, force


@numba.njit(**_JIT)
def _add_columns(
    x: np.ndarray, y: np.ndarray, Mt: np.ndarray, delta: np.ndarray
) -> None:  # pragma: no cover
    """``(x, y) += Mt.T @ delta[1:]`` (``Mt (N−1, r)``, ``delta (N, 2)``), zero rows skipped."""
    for q in range(1, delta.shape[0]):
        dx, dy = delta[q, 0], delta[q, 1]
        if dx == 0.0 and dy == 0.0:
            continue
        col = Mt[q - 1]
        for r in range(x.shape[0]):
            x[r] += col[r] * dx
        for r in range(y.shape[0]):
            y[r] += col[r] * dy


@numba.njit(**_JIT)
def _attractive(
    px: float,
    py: float,
    vx: float,
    vy: float,
    gx: float,
    gy: float,
    k_p: float,
    k_v: float,
    max_force: float,
    max_speed: float,
) -> tuple[float, float]:  # pragma: no cover
    """``fields._attractive`` of one state; ``max_force``/``max_speed`` ≤ 0 mean none."""
    if max_speed <= 0.0 or k_v == 0.0:
        fx = -k_p * (px - gx) - k_v * vx
        fy = -k_p * (py - gy) - k_v * vy
    else:
        dx = (k_p / k_v) * (gx - px)
        dy = (k_p / k_v) * (gy - py)
        speed = math.sqrt(dx * dx + dy * dy)
        nu = min(1.0, max_speed / max(speed, 1e-300))
        fx = -k_v * (vx - nu * dx)
        fy = -k_v * (vy - nu * dy)
    if max_force > 0.0:
        norm = math.sqrt(fx * fx + fy * fy)
        f = min(1.0, max_force / max(norm, 1e-300))
        fx *= f
        fy *= f
    return fx, fy


@numba.njit(**_JIT)
def robot_prediction(
    x0: np.ndarray,
    goal: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    m: int,
    mass: float,
    k_p: float,
    k_v: float,
    max_force: float,
    max_speed: float,
    obs_pos: np.ndarray,
    obs_reach: np.ndarray,
    robot_sigma: np.ndarray,
    gain: float,
    rho0: float,
    fmax: float,
    repulsion: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover
    """The robot's prediction loop (``HorizonPredictor._robot_attractive`` with saturation,
    and with ``repulsion`` the original PFP's ``_robot_with_repulsion``).

    Returns states ``(m, 4)``, attractive forces ``(m, 2)``, repulsive forces ``(m, 2)``.
    """
    states = np.empty((m, 4))
    f_att = np.empty((m, 2))
    f_rep = np.zeros((m, 2))
    states[0, :] = x0
    n = obs_pos.shape[0]
    for j in range(m):
        px, py, vx, vy = states[j, 0], states[j, 1], states[j, 2], states[j, 3]
        fx, fy = _attractive(px, py, vx, vy, goal[0], goal[1], k_p, k_v, max_force, max_speed)
        f_att[j, 0], f_att[j, 1] = fx, fy
        ax, ay = fx, fy
        if repulsion:
            rx, ry = 0.0, 0.0
            for i in range(n):
                reach = obs_reach[i, j] + robot_sigma[j]
                fx_i, fy_i = _point_push(
                    px - obs_pos[i, j, 0], py - obs_pos[i, j, 1], reach, gain, rho0, fmax, False
                )
                rx += fx_i
                ry += fy_i
            f_rep[j, 0], f_rep[j, 1] = rx, ry
            ax, ay = fx + rx, fy + ry
        if j + 1 < m:
            ux, uy = ax / mass, ay / mass
            for r in range(4):
                acc = B[r, 0] * ux + B[r, 1] * uy
                for c in range(4):
                    acc += A[r, c] * states[j, c]
                states[j + 1, r] = acc
    return states, f_att, f_rep


@numba.njit(**_JIT)
def _hodograph_at(cp: np.ndarray, D: np.ndarray, u: float) -> np.ndarray:  # pragma: no cover
    """``bernstein_basis(deg, u) @ (D @ cp)`` with ``deg = D.shape[0] − 1``."""
    out = np.zeros(2)
    deg = D.shape[0] - 1
    for i in range(deg + 1):
        binom = 1.0  # C(deg, i)
        for t in range(i):
            binom = binom * (deg - t) / (t + 1)
        w = binom * (1.0 - u) ** (deg - i) * u**i
        for c in range(2):
            acc = 0.0
            for q in range(cp.shape[0]):
                acc += D[i, q] * cp[q, c]
            out[c] += w * acc
    return out


@numba.njit(inline="always", **_JIT)
def _left_times(M: np.ndarray, P: np.ndarray, o: int, T: np.ndarray) -> None:  # pragma: no cover
    """``T = M P[o]`` for 4×4 ``M`` and ``P[o]``, in place."""
    for r in range(4):
        for c in range(4):
            acc = 0.0
            for q in range(4):
                acc += M[r, q] * P[o, q, c]
            T[r, c] = acc


@numba.njit(inline="always", **_JIT)
def _store_symmetric(P: np.ndarray, o: int, Pn: np.ndarray) -> None:  # pragma: no cover
    """``P[o] = (Pn + Pnᵀ)/2`` (the filters' symmetrised covariance), in place."""
    for r in range(4):
        for c in range(4):
            P[o, r, c] = 0.5 * (Pn[r, c] + Pn[c, r])


@numba.njit(**_JIT)
def kalman_step(
    x: np.ndarray,
    P: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    u: np.ndarray,
    has_input: bool,
    Q: np.ndarray,
    R: np.ndarray,
    idx: np.ndarray,
    z: np.ndarray,
    threshold: float,
    boost: float,
) -> int:  # pragma: no cover
    """One period of the stacked multi-rate Kalman filters, in place (eq. 15).

    ``StateEstimator._step_stacked``: every object ``x (k, 4)``, ``P (k, 4, 4)`` predicted
    (object 0 with the input ``u``), then the objects ``idx`` corrected with the positions
    ``z (len(idx), 2)`` (Joseph form, symmetrised); an obstacle (``idx > 0``) whose
    normalised innovation squared exceeds ``threshold`` (``≤ 0``: no detector) first gets
    ``boost`` added to its velocity variances. Returns the number of such boosts.
    """
    k = x.shape[0]
    xn = np.empty(4)
    T = np.empty((4, 4))
    Pn = np.empty((4, 4))
    for o in range(k):
        for r in range(4):
            acc = 0.0
            for c in range(4):
                acc += x[o, c] * A[r, c]
            xn[r] = acc
        if o == 0 and has_input:
            for r in range(4):
                xn[r] += B[r, 0] * u[0] + B[r, 1] * u[1]
        x[o, :] = xn
        _left_times(A, P, o, T)  # T = A P
        for r in range(4):  # A P Aᵀ + Q
            for c in range(4):
                acc = 0.0
                for q in range(4):
                    acc += T[r, q] * A[c, q]
                Pn[r, c] = acc + Q[o, r, c]
        _store_symmetric(P, o, Pn)
    boosts = 0
    K = np.empty((4, 2))
    IKC = np.empty((4, 4))
    for j in range(idx.shape[0]):
        o = idx[j]
        s00 = P[o, 0, 0] + R[o, 0, 0]
        s01 = P[o, 0, 1] + R[o, 0, 1]
        s10 = P[o, 1, 0] + R[o, 1, 0]
        s11 = P[o, 1, 1] + R[o, 1, 1]
        det = s00 * s11 - s01 * s10
        i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
        y0 = z[j, 0] - x[o, 0]
        y1 = z[j, 1] - x[o, 1]
        if threshold > 0.0 and o > 0:
            nis = (y0 * i00 + y1 * i10) * y0 + (y0 * i01 + y1 * i11) * y1
            if nis > threshold:
                P[o, 2, 2] += boost
                P[o, 3, 3] += boost
                boosts += 1
        for r in range(4):  # K = P Cᵀ S⁻¹
            K[r, 0] = P[o, r, 0] * i00 + P[o, r, 1] * i10
            K[r, 1] = P[o, r, 0] * i01 + P[o, r, 1] * i11
        for r in range(4):
            x[o, r] += K[r, 0] * y0 + K[r, 1] * y1
        for r in range(4):  # I − K C, C = [I 0]
            for c in range(4):
                IKC[r, c] = (1.0 if r == c else 0.0) - (K[r, c] if c < 2 else 0.0)
        _left_times(IKC, P, o, T)  # T = (I − KC) P
        for r in range(4):  # T (I − KC)ᵀ + K R Kᵀ
            for c in range(4):
                acc = 0.0
                for q in range(4):
                    acc += T[r, q] * IKC[c, q]
                kr = (K[r, 0] * R[o, 0, 0] + K[r, 1] * R[o, 1, 0]) * K[c, 0]
                kr += (K[r, 0] * R[o, 0, 1] + K[r, 1] * R[o, 1, 1]) * K[c, 1]
                Pn[r, c] = acc + kr
        _store_symmetric(P, o, Pn)
    return boosts


@numba.njit(**_JIT)
def reactive_rollout(
    x0: np.ndarray,
    grid: np.ndarray,
    goal: np.ndarray,
    obs_pos: np.ndarray,
    reach: np.ndarray,
    mass: float,
    k_p: float,
    k_v: float,
    max_force: float,
    max_speed: float,
    gain: float,
    rho0: float,
    fmax: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover
    """The Khatib baseline's roll-out (``KhatibPlanner.plan``): the particle driven by the
    field at its own position, obstacles static, each force held over a step of ``grid``.

    Returns states ``(N, 4)``, attractive and repulsive forces ``(N, 2)``.
    """
    N = grid.shape[0]
    states = np.empty((N, 4))
    f_att = np.empty((N, 2))
    f_rep = np.zeros((N, 2))
    states[0, :] = x0
    for j in range(N):
        px, py, vx, vy = states[j, 0], states[j, 1], states[j, 2], states[j, 3]
        fx, fy = _attractive(px, py, vx, vy, goal[0], goal[1], k_p, k_v, max_force, max_speed)
        f_att[j, 0], f_att[j, 1] = fx, fy
        rx, ry = 0.0, 0.0
        for i in range(obs_pos.shape[0]):
            fx_i, fy_i = _point_push(
                px - obs_pos[i, 0], py - obs_pos[i, 1], reach[i], gain, rho0, fmax, True
            )
            rx += fx_i
            ry += fy_i
        f_rep[j, 0], f_rep[j, 1] = rx, ry
        if j + 1 == N:
            break
        h = grid[j + 1] - grid[j]
        ax, ay = (fx + rx) / mass, (fy + ry) / mass
        states[j + 1, 0] = px + vx * h + 0.5 * ax * h * h
        states[j + 1, 1] = py + vy * h + 0.5 * ay * h * h
        states[j + 1, 2] = vx + ax * h
        states[j + 1, 3] = vy + ay * h
    return states, f_att, f_rep


@numba.njit(**_JIT)
def bezier_derivatives(
    cp: np.ndarray, bp: np.ndarray, durations: np.ndarray, times: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover
    """Position, velocity and acceleration of a piecewise Bézier curve at ``times`` (m,)
    (``btd_qp.sim.robot._derivatives``: de Casteljau stopped three points short), each (m, d).
    """
    k, n1, d = cp.shape
    n = n1 - 1
    m = times.shape[0]
    pos = np.zeros((m, d))
    vel = np.zeros((m, d))
    acc = np.zeros((m, d))
    b = np.empty((n1, d))
    for i in range(m):
        t = times[i]
        seg = np.searchsorted(bp, t, side="right") - 1
        seg = min(max(seg, 0), k - 1)
        h = durations[seg]
        u = min(max((t - bp[seg]) / h, 0.0), 1.0)
        w = 1.0 - u
        b[:, :] = cp[seg]
        if n == 0:
            pos[i] = b[0]
            continue
        for level in range(n - 2):  # down to three points
            for q in range(n - level):
                for c in range(d):
                    b[q, c] = w * b[q, c] + u * b[q + 1, c]
        if n == 1:
            for c in range(d):
                pos[i, c] = w * b[0, c] + u * b[1, c]
                vel[i, c] = (b[1, c] - b[0, c]) / h
            continue
        for c in range(d):
            e0 = w * b[0, c] + u * b[1, c]
            e1 = w * b[1, c] + u * b[2, c]
            pos[i, c] = w * e0 + u * e1
            vel[i, c] = n * (e1 - e0) / h
            acc[i, c] = (n * (n - 1)) * (b[2, c] - 2.0 * b[1, c] + b[0, c]) / (h * h)
    return pos, vel, acc


@numba.njit(**_JIT)
def start_change(
    q: np.ndarray, n: int, h: float, p: np.ndarray, v: np.ndarray, a: np.ndarray, r1: int
) -> np.ndarray:  # pragma: no cover
    """``BTDPFPPlanner._start_change``: the wanted start position, velocity (and, for
    ``r1 = 3``, acceleration) minus those of the first segment's control points ``q``
    (``n`` its degree, ``h`` its duration), shape (r1, 2)."""
    out = np.empty((r1, 2))
    for c in range(2):
        out[0, c] = p[c] - q[0, c]
        out[1, c] = v[c] - (n / h) * (q[1, c] - q[0, c])
        if r1 > 2:
            out[2, c] = a[c] - (n * (n - 1) / (h * h)) * (q[2, c] - 2.0 * q[1, c] + q[0, c])
    return out


@numba.njit(**_JIT)
def _times_points(M: np.ndarray, V: np.ndarray) -> np.ndarray:  # pragma: no cover
    """``M @ V`` for ``V (q, 2)``."""
    out = np.zeros((M.shape[0], 2))
    for j in range(M.shape[0]):
        for q in range(M.shape[1]):
            out[j, 0] += M[j, q] * V[q, 0]
            out[j, 1] += M[j, q] * V[q, 1]
    return out


#: The float slots of :func:`btd_cycle`'s packed constants (:func:`pack_cycle`), in order.
CYCLE_ARRAYS = (
    "scalars", "room", "A", "B", "times", "q_obs", "q_rob", "ref_map", "breakpoints", "d1",
    "d2", "e_points", "g_s", "e_vals", "g_vt", "eg_t", "node_gain", "rel_times",
    "turn_weights", "turn_gv", "turn_gs", "turn_gb",
)  # fmt: skip
#: The entries of ``scalars``.
CYCLE_SCALARS = (
    "robot_radius", "k_sigma", "cap", "gain", "rho0", "fmax", "mass", "k_p", "k_v",
    "max_force", "max_speed", "tolerance", "h1", "turn_weight", "turn_speed",
    "turn_fade_speed",
)  # fmt: skip
#: The integers, after the slots' offsets; then ``E_start (N,)``. ``levels``: of the bending
#: cost's maps (``turn_*``, ``BTDPFPPlanner._turn`` with each map transposed), 0 for none.
CYCLE_INTS = (
    "m", "N", "k", "n", "r1", "sub", "iterations", "W", "has_room", "predict", "levels",
)  # fmt: skip
_NA, _NS = len(CYCLE_ARRAYS), len(CYCLE_SCALARS)
(_R_ROBOT, _K_SIGMA, _CAP, _GAIN, _RHO0, _FMAX, _MASS, _K_P, _K_V, _F_ATT, _V_MAX, _TOL,
 _H1, _TURN_W, _TURN_V, _TURN_F) = range(_NS)  # fmt: skip
(_SC, _ROOM, _A, _B, _TIMES, _QOBS, _QROB, _REF, _BP, _D1, _D2, _EPTS, _GS, _EVALS, _GVT,
 _EGT, _NGAIN, _RELT, _TW, _TGV, _TGS, _TGB) = range(_NA)  # fmt: skip


def pack_cycle(
    arrays: dict[str, np.ndarray], scalars: dict[str, float], ints: dict[str, int]
) -> tuple[np.ndarray, np.ndarray]:
    """The per-planner constants of :func:`btd_cycle` as one float and one int array.

    numba unboxes every array argument on every call (~0.1 µs each): two arrays instead of
    the ~25 constants. ``arrays`` holds every name of :data:`CYCLE_ARRAYS` but ``scalars``,
    and ``e_start``; ``scalars`` every :data:`CYCLE_SCALARS`; ``ints`` every
    :data:`CYCLE_INTS`.
    Returns ``F`` (float64) and ``I`` (int64: the slots' offsets into ``F``, the integers,
    ``E_start``), both read-only.
    """
    m, N, k, n, r1 = (ints[s] for s in ("m", "N", "k", "n", "r1"))
    K, W, L = k * (n + 1), ints["W"], ints["levels"]
    shapes = {
        "scalars": (_NS,), "room": (4,), "A": (4, 4), "B": (4, 2), "times": (N,),
        "q_obs": (N, 2, 2), "q_rob": (N, 2, 2), "ref_map": (K, m), "breakpoints": (k + 1,),
        "d1": (k, n, n + 1), "d2": (k, n - 1, n + 1), "e_points": (N, m), "g_s": (K, r1),
        "e_vals": (N, W), "g_vt": (N - 1, K), "eg_t": (N - 1, N), "node_gain": (N,),
        "rel_times": (m,), "turn_weights": (L,), "turn_gv": (L, N - 1, K),
        "turn_gs": (L, r1, K), "turn_gb": (L, n + 1, K),
    }  # fmt: skip
    if (N - 1) % ints["sub"] or (N - 1) // ints["sub"] + 1 != m or n < 2:
        raise ConfigurationError(
            f"the compiled cycle needs the grid's every sub-th node at the m = {m} instants "
            f"(N = {N}, sub = {ints['sub']}) and a degree >= 2 (n = {n})"
        )
    arrays = {**arrays, "scalars": [scalars[s] for s in CYCLE_SCALARS]}
    parts, offsets, at = [], [], 0
    for name in CYCLE_ARRAYS:
        a = np.asarray(arrays[name], dtype=np.float64)
        if a.shape != shapes[name]:
            raise ConfigurationError(
                f"compiled cycle constant {name!r}: shape {a.shape}, expected {shapes[name]}"
            )
        parts.append(a.ravel())
        offsets.append(at)
        at += a.size
    F = np.concatenate(parts)
    e_start = np.asarray(arrays["e_start"], dtype=np.int64)
    I = np.concatenate([offsets, [int(ints[s]) for s in CYCLE_INTS], e_start]).astype(np.int64)
    for a in (F, I):
        a.setflags(write=False)
    return F, I


@numba.njit(**_JIT)
def _bend(
    eps: np.ndarray,
    base_cp: np.ndarray,
    change: np.ndarray,
    delta: np.ndarray,
    n: int,
    h: float,
    turn_weight: float,
    turn_speed: float,
    fade_speed: float,
    weights: np.ndarray,
    gvt: np.ndarray,
    gst: np.ndarray,
    gbt: np.ndarray,
) -> None:  # pragma: no cover
    """``BTDPFPPlanner._bend`` in place: ``ε (K, 2)``'s component normal to the start
    velocity re-solved with the bending cost, interpolated between the two levels nearest
    the start speed's weight, its share faded near rest (``planner.turn_fade``).
    ``gvt, gst, gbt``: the levels' maps ``G_v, G_s, G_b``, each transposed ``(L, ·, K)``
    (a column per input: vector loops, summed in the same order)."""
    v0x = (n / h) * ((base_cp[1, 0] + eps[1, 0]) - (base_cp[0, 0] + eps[0, 0]))
    v0y = (n / h) * ((base_cp[1, 1] + eps[1, 1]) - (base_cp[0, 1] + eps[0, 1]))
    speed = math.hypot(v0x, v0y)
    if speed <= 1e-9:  # at rest: no direction to bend from
        return
    nx, ny = -v0y / speed, v0x / speed
    w = turn_weight / max(speed, turn_speed) ** 4.0
    x = math.log(weights[0] / w) / math.log(4.0)  # fractional level
    j = min(int(x), weights.shape[0] - 2)
    theta = min(max(x - j, 0.0), 1.0)
    r = speed / fade_speed
    fade = 1.0 if speed >= fade_speed else (r * r) * (r * r)  # planner.turn_fade
    K = eps.shape[0]
    d_n = np.empty(delta.shape[0] - 1)
    for q in range(d_n.shape[0]):
        d_n[q] = delta[q + 1, 0] * nx + delta[q + 1, 1] * ny
    s_n = np.empty(change.shape[0])
    for q in range(s_n.shape[0]):
        s_n[q] = change[q, 0] * nx + change[q, 1] * ny
    b_n = np.empty(n + 1)
    for q in range(n + 1):
        b_n[q] = base_cp[q, 0] * nx + base_cp[q, 1] * ny
    new_n = np.zeros(K)
    for lev, share in ((j, 1.0 - theta), (j + 1, theta)):
        e_v, e_s, e_b = np.zeros(K), np.zeros(K), np.zeros(K)
        _axpy_columns(e_v, gvt[lev], d_n)
        _axpy_columns(e_s, gst[lev], s_n)
        _axpy_columns(e_b, gbt[lev], b_n)
        for r in range(K):
            new_n[r] += share * (e_v[r] + e_s[r] + e_b[r])
    for r in range(K):
        along = fade * (new_n[r] - (eps[r, 0] * nx + eps[r, 1] * ny))
        eps[r, 0] += along * nx
        eps[r, 1] += along * ny


@numba.njit(**_JIT)
def _axpy_columns(out: np.ndarray, Mt: np.ndarray, v: np.ndarray) -> None:  # pragma: no cover
    """``out += Mt.T @ v`` (``Mt (q, r)``), zero entries of ``v`` skipped."""
    for q in range(v.shape[0]):
        if v[q] == 0.0:
            continue
        col = Mt[q]
        for r in range(out.shape[0]):
            out[r] += col[r] * v[q]


@numba.njit(inline="always", **_JIT)
def _slot(F: np.ndarray, I: np.ndarray, s: int, size: int) -> np.ndarray:  # pragma: no cover
    """Slot ``s`` of the packed constants, flat (``size`` entries)."""
    return F[I[s] : I[s] + size]


@numba.njit(**_JIT)
def btd_cycle(
    F: np.ndarray,
    I: np.ndarray,
    X: np.ndarray,
    P: np.ndarray,
    radii: np.ndarray,
    x0: np.ndarray,
    robot_P: np.ndarray,
    goal: np.ndarray,
    given: np.ndarray,
    prev_cp: np.ndarray,
    tau: float,
    t: float,
    extra: bool,
) -> tuple[np.ndarray, ...]:  # pragma: no cover
    """A whole continuous BTD-PFP cycle in one call (``BTDPFPPlanner._continuous_compiled``).

    The robot's saturated prediction (:func:`robot_prediction`; with ``predict`` 0 the
    ``given`` states and attractive forces, stacked ``(m, 6)``), the reference's control
    points ``ref_map S``, the start state (the previous plan's velocity and acceleration at
    ``tau`` after its start when within the tolerance of the estimate:
    ``BTDPFPPlanner._start_state``), the start change (:func:`start_change`), the obstacles
    and the reach on the grid (:func:`track_reach`), the Fig. 3 curve at the grid
    ``E_points S``, the held start ``ε_start = G_s s``, :func:`field_iterations` and the
    new control points ``ref_map S + ε``.

    ``F, I``: the planner's constants (:func:`pack_cycle`); ``X (n, 4)``, ``P (n, 4, 4)``,
    ``radii (n,)``: the obstacles; ``x0``, ``robot_P``: the robot's estimate; ``prev_cp
    (k, n+1, 2)`` the previous plan's control points (relative times), ``tau`` the time
    since its start (outside ``(0, T_h]``: no previous plan); ``t`` the planning instant.

    Returns ``points (5, m, 2)`` (``S``, the attractive forces, and at the instants ``Δ``,
    the targets ``S + Δ`` and the last force), the new control points ``(k, n+1, 2)``, the
    obstacles at the instants ``(n, m, 2)``, their and the robot's covariances there
    ``(n, m, 2, 2)``, ``(m, 2, 2)``, ``times (m + 2k + 3)`` (the instants, the breakpoints
    and the durations, all absolute, and the goal) and, with ``extra`` (else empty), the
    intermediate arrays for a finish in Python (``BTDPFPPlanner._finish_continuous``: the
    limits' re-solve), flat: the reference's control points ``(K, 2)``, the curve at the
    grid ``(N, 2)``, ``Δ (N, 2)``, the start change ``(r1, 2)`` and ``ε (K, 2)``.
    """
    m, N, k, n, r1 = I[_NA], I[_NA + 1], I[_NA + 2], I[_NA + 3], I[_NA + 4]
    sub, iterations, W = I[_NA + 5], I[_NA + 6], I[_NA + 7]
    has_room, predict, L = I[_NA + 8] > 0, I[_NA + 9] > 0, I[_NA + 10]
    E_start = I[_NA + 11 : _NA + 11 + N]
    K = k * (n + 1)
    sc = _slot(F, I, _SC, _NS)
    mass = sc[_MASS]
    if predict:
        A = _slot(F, I, _A, 16).reshape((4, 4))
        B = _slot(F, I, _B, 8).reshape((4, 2))
        states, f_att, _ = robot_prediction(
            x0, goal, A, B, m, mass, sc[_K_P], sc[_K_V], sc[_F_ATT], sc[_V_MAX],
            np.zeros((0, 1, 2)), np.zeros((0, 1)), np.zeros(m), 0.0, 1.0, 1.0, False,
        )  # fmt: skip
    else:
        states, f_att = given[:, :4], given[:, 4:]
    pts = np.empty((5, m, 2))
    for j in range(m):
        for c in range(2):
            pts[0, j, c] = states[j, c]
            pts[1, j, c] = f_att[j, c]
    S = pts[0]
    base_cp = _times_points(_slot(F, I, _REF, K * m).reshape((K, m)), S)
    # the start state: the previous plan's where usable (BTDPFPPlanner._start_state)
    bp = _slot(F, I, _BP, k + 1)
    v = np.empty(2)
    a = np.empty(2)
    v[0], v[1] = x0[2], x0[3]
    a[0], a[1] = f_att[0, 0] / mass, f_att[0, 1] / mass
    if r1 > 2 and 0.0 < tau <= bp[k]:
        seg = k - 1
        for i in range(1, k + 1):
            if bp[i] > tau:
                seg = min(i - 1, k - 1)
                break
        h = bp[seg + 1] - bp[seg]
        u = (tau - bp[seg]) / h
        D1 = _slot(F, I, _D1, k * n * (n + 1)).reshape((k, n, n + 1))
        D2 = _slot(F, I, _D2, k * (n - 1) * (n + 1)).reshape((k, n - 1, n + 1))
        v0 = _hodograph_at(prev_cp[seg], D1[seg], u)
        a0 = _hodograph_at(prev_cp[seg], D2[seg], u)
        if math.hypot(v0[0] - x0[2], v0[1] - x0[3]) <= sc[_TOL]:
            v, a = v0, a0
    change = start_change(base_cp[: n + 1], n, sc[_H1], x0[:2], v, a, r1)
    # the obstacles and the field on the grid
    times = _slot(F, I, _TIMES, N)
    q_obs = _slot(F, I, _QOBS, 4 * N).reshape((N, 2, 2))
    q_rob = _slot(F, I, _QROB, 4 * N).reshape((N, 2, 2))
    pos, reach, obs_cov, rob_cov = track_reach(
        X, P, radii, _slot(F, I, _ROOM, 4), has_room and X.shape[0] > 0, times, q_obs, robot_P,
        q_rob, sc[_R_ROBOT], sc[_K_SIGMA], sub, sc[_CAP],
    )  # fmt: skip
    base_grid = _times_points(_slot(F, I, _EPTS, N * m).reshape((N, m)), S)
    eps_start = _times_points(_slot(F, I, _GS, K * r1).reshape((K, r1)), change)
    eps, delta, force = field_iterations(
        base_grid, E_start, _slot(F, I, _EVALS, N * W).reshape((N, W)),
        _slot(F, I, _GVT, (N - 1) * K).reshape((N - 1, K)),
        _slot(F, I, _EGT, (N - 1) * N).reshape((N - 1, N)), eps_start,
        _slot(F, I, _NGAIN, N), pos, reach, sc[_GAIN], sc[_RHO0], sc[_FMAX], iterations,
    )  # fmt: skip
    if L > 0:  # the bending cost (BTDPFPPlanner._bend)
        _bend(
            eps, base_cp, change, delta, n, sc[_H1], sc[_TURN_W], sc[_TURN_V], sc[_TURN_F],
            _slot(F, I, _TW, L), _slot(F, I, _TGV, L * (N - 1) * K).reshape((L, N - 1, K)),
            _slot(F, I, _TGS, L * r1 * K).reshape((L, r1, K)),
            _slot(F, I, _TGB, L * (n + 1) * K).reshape((L, n + 1, K)),
        )  # fmt: skip
    cp = np.empty((K, 2))
    for r in range(K):
        for c in range(2):
            cp[r, c] = base_cp[r, c] + eps[r, c]
    obs_at = np.empty((pos.shape[0], m, 2))
    for j in range(m):  # the instants: every sub-th node
        for c in range(2):
            pts[2, j, c] = delta[j * sub, c]
            pts[3, j, c] = S[j, c] + delta[j * sub, c]
            pts[4, j, c] = force[j * sub, c]
            for i in range(pos.shape[0]):
                obs_at[i, j, c] = pos[i, j * sub, c]
    rel = _slot(F, I, _RELT, m)
    tm = np.empty(m + 2 * k + 3)
    for j in range(m):
        tm[j] = rel[j] + t
    for j in range(k + 1):
        tm[m + j] = bp[j] + t
    for j in range(k):
        tm[m + k + 1 + j] = tm[m + j + 1] - tm[m + j]
    tm[m + 2 * k + 1], tm[m + 2 * k + 2] = goal[0], goal[1]
    more = np.empty(2 * (2 * K + 2 * N + r1) if extra else 0)
    if extra:  # what BTDPFPPlanner._finish_continuous takes
        at = 0
        for part in (base_cp, base_grid, delta, change, eps):
            more[at : at + part.size] = part.ravel()
            at += part.size
    return pts, cp.reshape((k, n + 1, 2)), obs_at, obs_cov, rob_cov, tm, more
