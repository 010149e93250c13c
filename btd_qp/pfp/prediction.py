"""Prediction of the robot and the obstacles over the horizon (paper section IV).

Every object follows the particle model (eq. 13) and is predicted with the prediction
equations of the multi-rate Kalman filter (eq. 15) with ``Δ = 0`` at every future instant::

    x̂_{j+1} = A x̂_j + B u_j,        P_{j+1} = A P_j Aᵀ + Q,       j = 0 … T_h/T − 1.

* **Obstacles**: no input (constant velocity). Closed form ``x̂_j = A^j x̂_0`` and
  ``P_j = A^j P_0 A^jᵀ + Σ_{i<j} A^i Q A^iᵀ``; the powers and the noise sums are
  precomputed, so all obstacles are predicted with two batched products (no loop over
  obstacles or instants).
* **Robot**: the attractive force ``F_att = −k_p (p − g) − k_v v`` is the input, turned into
  acceleration by the mass (``u = F/m``). Unsaturated, this is the linear closed loop
  ``x̂_j − x_g = (A − BK)^j (x̂_0 − x_g)``, also precomputed.

The covariance of the robot propagates with ``A``, not with the closed loop ``A − BK``: the
input is computed from the *estimate*, so it is known to the filter, and the estimation error
``e = x − x̂`` obeys ``e_{j+1} = A e_j + w_j`` whatever the feedback. Without measurements the
covariances grow along the horizon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import as_float_array, read_only
from ..exceptions import InvalidInputError
from .config import PFPConfig
from .fields import _attractive, _reach, _repulsion, _uncertainty_radius

__all__ = ["HorizonPredictor", "ObjectEstimate", "fold_into_room", "prediction_times"]

FloatArray = NDArray[np.float64]

#: An axis-aligned rectangular room ``(x_min, y_min, x_max, y_max)`` [m].
Room = tuple[float, float, float, float]


@dataclass(frozen=True, eq=False)
class ObjectEstimate:
    """Kalman estimate of one object (robot or obstacle) at the planning instant.

    Parameters
    ----------
    x : array_like, shape (4,)
        State estimate ``[x, y, vx, vy]`` [m, m, m/s, m/s].
    P : array_like, shape (4, 4)
        Error covariance of ``x``, symmetric positive semi-definite.
    radius : float
        Radius of the object's disc [m], ≥ 0.

    Raises
    ------
    InvalidInputError
        Wrong shapes, NaN/inf, an asymmetric or indefinite ``P``, a negative radius.

    Notes
    -----
    The arrays are stored as read-only float64 copies.
    """

    x: NDArray[np.float64]
    P: NDArray[np.float64]
    radius: float

    def __post_init__(self) -> None:
        x = as_float_array(self.x, "ObjectEstimate.x", shape=(4,)).copy()
        P = as_float_array(self.P, "ObjectEstimate.P", shape=(4, 4)).copy()
        scale = max(float(np.abs(P).max()), 1e-300)
        if float(np.abs(P - P.T).max()) > 1e-9 * scale:
            raise InvalidInputError("ObjectEstimate.P must be symmetric")
        if float(np.linalg.eigvalsh(P)[0]) < -1e-12 * scale:
            raise InvalidInputError("ObjectEstimate.P must be positive semi-definite")
        try:
            r = float(self.radius)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(
                f"ObjectEstimate.radius must be a number, got {self.radius!r}"
            ) from exc
        if not np.isfinite(r) or r < 0.0:
            raise InvalidInputError(
                f"ObjectEstimate.radius must be finite and >= 0 [m], got {self.radius!r}"
            )
        object.__setattr__(self, "x", read_only(x))
        object.__setattr__(self, "P", read_only(P))
        object.__setattr__(self, "radius", r)

    @property
    def position(self) -> NDArray[np.float64]:
        """Position ``[x, y]`` [m], shape (2,)."""
        return self.x[:2]

    @property
    def velocity(self) -> NDArray[np.float64]:
        """Velocity ``[vx, vy]`` [m/s], shape (2,)."""
        return self.x[2:]


def prediction_times(t_now: float, config: PFPConfig) -> NDArray[np.float64]:
    """Absolute predicted instants ``t_now + j T``, ``j = 0 … T_h/T``, shape (m,) [s]."""
    t = float(t_now)
    if not np.isfinite(t):
        raise InvalidInputError(f"t_now must be finite, got {t_now!r}")
    return t + config.relative_times()


def check_room(room: object) -> Room | None:
    """Validate a room ``(x_min, y_min, x_max, y_max)`` [m] (or ``None``: no walls)."""
    if room is None:
        return None
    r = as_float_array(room, "room", shape=(4,))
    if not (r[2] > r[0] and r[3] > r[1]):
        raise InvalidInputError(
            f"room must be (x_min, y_min, x_max, y_max) with x_max > x_min and y_max > y_min, "
            f"got {tuple(float(v) for v in r)}"
        )
    return (float(r[0]), float(r[1]), float(r[2]), float(r[3]))


def _fold(
    p: NDArray[np.float64], lo: NDArray[np.float64], hi: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Fold free straight-line coordinates into ``[lo, hi]`` (specular reflections).

    The reflected motion of a point bouncing between two walls is the triangle wave of its
    free motion. Returns the folded coordinates and the parity of the number of reflections
    (1 where the velocity component is reversed). ``hi <= lo`` leaves ``p`` unchanged.
    """
    width = hi - lo
    ok = width > 0
    w = np.where(ok, width, 1.0)
    y = np.mod(p - lo, 2.0 * w)
    back = y > w
    folded = lo + np.where(back, 2.0 * w - y, y)
    return np.where(ok, folded, p), (back & ok).astype(np.float64)


def fold_into_room(
    positions: ArrayLike, radii: ArrayLike, room: Room
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Constant-velocity predictions reflected off the walls of ``room`` (pool-table rebounds).

    A disc of radius ``r`` moving in a straight line inside the room reflects specularly off
    its walls when its centre reaches ``x_min + r``, ``x_max − r`` (same in ``y``); the
    reflected path is the free path folded into ``[x_min + r, x_max − r]`` (a triangle wave).
    Objects whose centre starts outside that box (e.g. the walls themselves, given to the
    planners as large static discs) are left unchanged.

    Parameters
    ----------
    positions : array_like, shape (n, m, 2)
        Free (straight-line) predicted centres [m]; ``positions[:, 0]`` is the current one.
    radii : array_like, shape (n,)
        Radii [m].
    room : (x_min, y_min, x_max, y_max)
        The walls [m].

    Returns
    -------
    folded : ndarray, shape (n, m, 2)
        Predicted centres with the rebounds [m].
    flips : ndarray, shape (n, m, 2)
        1.0 where the velocity component has been reversed an odd number of times, else 0.
    """
    P = as_float_array(positions, "positions", shape=(None, None, 2))
    r = as_float_array(radii, "radii", shape=(P.shape[0],))
    box = check_room(room)
    assert box is not None
    return _fold_room(P, r, box)


def _fold_room(
    P: NDArray[np.float64], r: NDArray[np.float64], room: Room
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    lo = np.stack([room[0] + r, room[1] + r], axis=-1)[:, None, :]  # (n, 1, 2)
    hi = np.stack([room[2] - r, room[3] - r], axis=-1)[:, None, :]
    # fold every object whose centre is in the room, also one just past its contact line
    # (a noisy estimate at a rebound): only the wall discs, centred outside, stay as they are
    c = P[:, :1]
    inside = ((c >= np.array(room[:2])) & (c <= np.array(room[2:]))).all(axis=-1, keepdims=True)
    folded, flips = _fold(P, lo, hi)
    return np.where(inside, folded, P), np.where(inside, flips, 0.0)


def _reflect_covariances(cov: NDArray[np.float64], flips: NDArray[np.float64]) -> None:
    """Mirror 2×2 position covariances (in place) where exactly one axis was reflected."""
    sign = 1.0 - 2.0 * np.mod(flips[..., 0] + flips[..., 1], 2.0)
    cov[..., 0, 1] *= sign
    cov[..., 1, 0] *= sign


class HorizonPredictor:
    """Precomputed PFP prediction of one configuration (paper section IV, eq. 15, ``Δ = 0``).

    Parameters
    ----------
    config : PFPConfig
        Period, horizon, gains, mass and noises.

    Notes
    -----
    Construction costs a few small matrix products; every prediction afterwards is a fixed
    number of batched products, independent of the number of obstacles except through the
    array sizes.
    """

    def __init__(self, config: PFPConfig, room: Room | None = None) -> None:
        if not isinstance(config, PFPConfig):
            raise InvalidInputError(f"config must be a PFPConfig, got {type(config).__name__}")
        self.config = config
        self.room: Room | None = check_room(room)
        m = config.num_points
        A, B, C = config.model()
        self._A, self._B = np.array(A), np.array(B)
        powers = np.empty((m, 4, 4))
        powers[0] = np.eye(4)
        for j in range(1, m):
            powers[j] = A @ powers[j - 1]
        # position rows of A^j, flattened so that positions are one matrix product
        G = C @ powers  # (m, 2, 4)
        self._G = G
        self._Gt = np.ascontiguousarray(np.swapaxes(G, 1, 2))  # (m, 4, 2)
        self._G_flat = G.reshape(m * 2, 4)
        self._Qpos_robot = self._noise_sum(powers, C, config.robot_process_covariance())
        self._Qpos_obstacle = self._noise_sum(powers, C, config.obstacle_process_covariance())
        # unsaturated attractive closed loop, e_j = (A − BK)^j e_0 with e = x − [g, 0]
        Acl = config.attractive_closed_loop()
        cl = np.empty((m, 4, 4))
        cl[0] = np.eye(4)
        for j in range(1, m):
            cl[j] = Acl @ cl[j - 1]
        self._closed_loop_flat = cl.reshape(m * 4, 4)
        self._m = m
        self._grid_cache: dict[bytes, tuple[NDArray[np.float64], ...]] = {}

    @staticmethod
    def _noise_sum(
        powers: NDArray[np.float64], C: NDArray[np.float64], Q: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """``C (Σ_{i<j} A^i Q A^iᵀ) Cᵀ`` for every ``j``, shape (m, 2, 2)."""
        m = powers.shape[0]
        acc = np.zeros((m, 4, 4))
        for j in range(1, m):
            Ai = powers[j - 1]
            acc[j] = acc[j - 1] + Ai @ Q @ Ai.T
        return C @ acc @ C.T

    @property
    def num_points(self) -> int:
        """Number of predicted instants ``m``."""
        return self._m

    # ------------------------------------------------------------------ fast kernels
    def _positions(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(n, 4) → (n, m, 2)`` positions ``C A^j x`` (straight lines, no walls)."""
        return (X @ self._G_flat.T).reshape(X.shape[0], self._m, 2)

    def _obstacles(
        self, X: NDArray[np.float64], P: NDArray[np.float64], radii: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Obstacle positions and covariances at the instants, with rebounds off the room."""
        pos = self._positions(X)
        cov = self._covariances(P, obstacle=True)
        if self.room is not None and X.shape[0]:
            pos, flips = _fold_room(pos, radii, self.room)
            _reflect_covariances(cov, flips)
        return pos, cov

    def _grid(self, times: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """Per-time constants of the continuous-time prediction at relative ``times``."""
        key = times.tobytes()
        hit = self._grid_cache.get(key)
        if hit is None:
            cfg = self.config
            rel = cfg.relative_times()
            hit = (
                times,
                self._noise_at(times, cfg.robot_process_noise, self._Qpos_robot, rel),
                self._noise_at(times, cfg.obstacle_process_noise, self._Qpos_obstacle, rel),
            )
            self._grid_cache = {key: hit}
        return hit

    @staticmethod
    def _noise_at(
        times: NDArray[np.float64],
        noise: object,
        at_instants: NDArray[np.float64],
        rel: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """Accumulated position process noise at any ``times`` ``(N,) → (N, 2, 2)``.

        A scalar spectral density ``q`` gives the exact continuous-time value ``q t³/3 I``
        (the position block of :func:`~btd_qp.pfp.model.white_noise_acceleration`; equal to
        the discrete sums at the instants). A matrix ``Q`` is only defined per period: the
        sums at the instants are interpolated linearly in time.
        """
        if np.ndim(noise) == 0:
            q = float(noise)  # type: ignore[arg-type]
            return (q * times**3 / 3.0)[:, None, None] * np.eye(2)
        out = np.empty((times.size, 2, 2))
        for a in range(2):
            for b in range(2):
                out[:, a, b] = np.interp(times, rel, at_instants[:, a, b])
        return out

    def track(
        self,
        X: NDArray[np.float64],
        P: NDArray[np.float64],
        radii: NDArray[np.float64],
        times: NDArray[np.float64],
        *,
        obstacle: bool = True,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Constant-velocity prediction at any relative ``times`` (continuous time).

        Positions ``p + t v`` (folded into the room when it is known) and position
        covariances ``C Φ(t) P Φ(t)ᵀ Cᵀ + Q_pos(t)`` with ``Φ(t)`` the particle model over
        ``t`` (eq. 13 with period ``t``); see :meth:`_noise_at` for ``Q_pos(t)``. At the
        predicted instants this equals :meth:`obstacles`.

        Parameters
        ----------
        X : ndarray, shape (n, 4)
            States [m, m, m/s, m/s].
        P : ndarray, shape (n, 4, 4)
            Covariances.
        radii : ndarray, shape (n,)
            Radii [m] (for the rebounds).
        times : ndarray, shape (N,)
            Times relative to ``t_now`` [s], ``≥ 0``.
        obstacle : bool
            Obstacle (default) or robot process noise.

        Returns
        -------
        positions : ndarray, shape (n, N, 2)
        covariances : ndarray, shape (n, N, 2, 2)
        """
        ts, q_robot, q_obstacle = self._grid(times)
        pos = X[:, None, :2] + ts[None, :, None] * X[:, None, 2:]
        Ppp, Ppv, Pvv = P[:, None, :2, :2], P[:, None, :2, 2:], P[:, None, 2:, 2:]
        tt = ts[None, :, None, None]
        cov = Ppp + tt * (Ppv + np.swapaxes(Ppv, -1, -2)) + tt * tt * Pvv
        cov = cov + (q_obstacle if obstacle else q_robot)[None]
        if obstacle and self.room is not None and X.shape[0]:
            pos, flips = _fold_room(pos, radii, self.room)
            _reflect_covariances(cov, flips)
        return pos, cov

    def _covariances(self, P: NDArray[np.float64], obstacle: bool) -> NDArray[np.float64]:
        """``(n, 4, 4) → (n, m, 2, 2)`` position covariances ``C P_j Cᵀ``."""
        tmp = self._G[None] @ P[:, None]  # (n, m, 2, 4)
        cov = tmp @ self._Gt[None]
        cov += self._Qpos_obstacle if obstacle else self._Qpos_robot
        return cov

    def _attraction(self, p: FloatArray, v: FloatArray, goal: FloatArray) -> FloatArray:
        """The configured attractive force (saturated, velocity-limited) at one state."""
        cfg = self.config
        return _attractive(
            p,
            v,
            goal,
            cfg.attractive_gain,
            cfg.damping_gain,
            cfg.max_attractive_force,
            cfg.max_speed,
        )

    def _robot_attractive(
        self, x0: NDArray[np.float64], goal: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """States ``(m, 4)`` and attractive forces ``(m, 2)`` of the robot."""
        cfg = self.config
        if cfg.max_attractive_force is None and cfg.max_speed is None:
            e0 = x0.copy()
            e0[:2] -= goal
            states = (self._closed_loop_flat @ e0).reshape(self._m, 4)
            states[:, :2] += goal
            forces = _attractive(
                states[:, :2], states[:, 2:], goal, cfg.attractive_gain, cfg.damping_gain, None
            )
            return states, forces
        states = np.empty((self._m, 4))
        forces = np.empty((self._m, 2))
        states[0] = x0
        for j in range(self._m):
            forces[j] = self._attraction(states[j, :2], states[j, 2:], goal)
            if j + 1 < self._m:
                states[j + 1] = self._A @ states[j] + self._B @ (forces[j] / cfg.robot_mass)
        return states, forces

    def _robot_with_repulsion(
        self,
        x0: FloatArray,
        goal: FloatArray,
        *,
        robot_sigma: FloatArray,
        obs_pos: FloatArray,
        obs_reach: FloatArray,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Original PFP: attractive + repulsive forces as inputs of the prediction.

        ``robot_sigma (m,)`` is the robot's uncertainty radius, ``obs_reach (n, m)`` the
        obstacles' radii plus uncertainty radii plus the robot radius. Returns states
        ``(m, 4)``, attractive ``(m, 2)`` and repulsive ``(m, 2)`` forces.
        """
        cfg = self.config
        m = self._m
        states = np.empty((m, 4))
        f_att = np.empty((m, 2))
        f_rep = np.empty((m, 2))
        states[0] = x0
        for j in range(m):  # sequential in time; vectorised over obstacles
            p = states[j, :2]
            f_att[j] = self._attraction(p, states[j, 2:], goal)
            f_rep[j] = _repulsion(p, obs_pos[:, j], obs_reach[:, j] + robot_sigma[j], cfg.firas)
            if j + 1 < m:
                a = (f_att[j] + f_rep[j]) / cfg.robot_mass
                states[j + 1] = self._A @ states[j] + self._B @ a
        return states, f_att, f_rep

    # ------------------------------------------------------------------ public API
    def obstacles(
        self, states: ArrayLike, covariances: ArrayLike, radii: ArrayLike | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Predict obstacles with no input (constant velocity, eq. 15 with ``u = 0``).

        With a :attr:`room` the straight lines are reflected off its walls (see
        :func:`fold_into_room`; the position covariance is mirrored with the motion, its
        uncertainty radius is unchanged).

        Parameters
        ----------
        states : array_like, shape (n, 4)
            Current estimates ``[x, y, vx, vy]`` [m, m, m/s, m/s].
        covariances : array_like, shape (n, 4, 4)
            Current error covariances.
        radii : array_like, shape (n,), optional
            Radii [m]; required with a room (a disc rebounds when its rim meets a wall).

        Returns
        -------
        positions : ndarray, shape (n, m, 2)
            Predicted positions [m] at ``t_now + j T``.
        covariances : ndarray, shape (n, m, 2, 2)
            Predicted position covariances [m²] (obstacle process noise).
        """
        X = as_float_array(states, "states", shape=(None, 4))
        P = as_float_array(covariances, "covariances", shape=(X.shape[0], 4, 4))
        if self.room is None:
            return self._positions(X), self._covariances(P, obstacle=True)
        if radii is None:
            raise InvalidInputError("radii are needed to predict rebounds off the room's walls")
        r = as_float_array(radii, "radii", shape=(X.shape[0],))
        return self._obstacles(X, P, r)

    def robot(
        self, state: ArrayLike, covariance: ArrayLike, goal: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Predict the robot driven by its attractive force (the start points ``S_j``).

        Parameters
        ----------
        state : array_like, shape (4,)
            Current estimate [m, m, m/s, m/s].
        covariance : array_like, shape (4, 4)
            Current error covariance.
        goal : array_like, shape (2,)
            Goal position [m].

        Returns
        -------
        states : ndarray, shape (m, 4)
            Predicted states; ``states[:, :2]`` are the start points ``S_j``.
        covariances : ndarray, shape (m, 2, 2)
            Predicted position covariances [m²] (robot process noise).
        forces : ndarray, shape (m, 2)
            Attractive force [N] at each predicted instant (the input of period ``j``).
        """
        x0 = as_float_array(state, "state", shape=(4,))
        P0 = as_float_array(covariance, "covariance", shape=(4, 4))
        g = as_float_array(goal, "goal", shape=(2,))
        states, forces = self._robot_attractive(x0, g)
        return states, self._covariances(P0[None], obstacle=False)[0], forces

    def robot_with_repulsion(
        self,
        state: ArrayLike,
        covariance: ArrayLike,
        goal: ArrayLike,
        obstacle_positions: ArrayLike,
        obstacle_covariances: ArrayLike,
        obstacle_radii: ArrayLike,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Original PFP prediction: attractive plus repulsive forces as the input.

        Parameters
        ----------
        state, covariance, goal
            As in :meth:`robot`.
        obstacle_positions : array_like, shape (n, m, 2)
            From :meth:`obstacles`.
        obstacle_covariances : array_like, shape (n, m, 2, 2)
            From :meth:`obstacles`.
        obstacle_radii : array_like, shape (n,)
            Radii [m].

        Returns
        -------
        states : ndarray, shape (m, 4)
        covariances : ndarray, shape (m, 2, 2)
        repulsive_forces : ndarray, shape (m, 2)
            Repulsive force [N] at each predicted position.
        """
        x0 = as_float_array(state, "state", shape=(4,))
        P0 = as_float_array(covariance, "covariance", shape=(4, 4))
        g = as_float_array(goal, "goal", shape=(2,))
        m = self._m
        op = as_float_array(obstacle_positions, "obstacle_positions", shape=(None, m, 2))
        n = op.shape[0]
        oc = as_float_array(obstacle_covariances, "obstacle_covariances", shape=(n, m, 2, 2))
        radii = as_float_array(obstacle_radii, "obstacle_radii", shape=(n,))
        cfg = self.config
        rcov = self._covariances(P0[None], obstacle=False)[0]
        sigma = _uncertainty_radius(rcov, cfg.k_sigma)
        reach = _reach(cfg.robot_radius, None, radii, oc, cfg.k_sigma, (n, m))
        states, _, f_rep = self._robot_with_repulsion(
            x0, g, robot_sigma=sigma, obs_pos=op, obs_reach=reach
        )
        return states, rcov, f_rep
