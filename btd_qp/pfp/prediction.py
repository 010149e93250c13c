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

from .._validation import as_float_array
from ..exceptions import InvalidInputError
from .config import PFPConfig
from .fields import _attractive, _reach, _repulsion, _uncertainty_radius

__all__ = ["HorizonPredictor", "ObjectEstimate", "prediction_times"]


def _read_only(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a.setflags(write=False)
    return a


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
        object.__setattr__(self, "x", _read_only(x))
        object.__setattr__(self, "P", _read_only(P))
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

    def __init__(self, config: PFPConfig) -> None:
        if not isinstance(config, PFPConfig):
            raise InvalidInputError(f"config must be a PFPConfig, got {type(config).__name__}")
        self.config = config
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
        """``(n, 4) → (n, m, 2)`` positions ``C A^j x``."""
        return (X @ self._G_flat.T).reshape(X.shape[0], self._m, 2)

    def _covariances(self, P: NDArray[np.float64], obstacle: bool) -> NDArray[np.float64]:
        """``(n, 4, 4) → (n, m, 2, 2)`` position covariances ``C P_j Cᵀ``."""
        tmp = self._G[None] @ P[:, None]  # (n, m, 2, 4)
        cov = tmp @ self._Gt[None]
        cov += self._Qpos_obstacle if obstacle else self._Qpos_robot
        return cov

    def _robot_attractive(
        self, x0: NDArray[np.float64], goal: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """States ``(m, 4)`` and attractive forces ``(m, 2)`` of the robot."""
        cfg = self.config
        if cfg.max_attractive_force is None:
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
            forces[j] = _attractive(
                states[j, :2],
                states[j, 2:],
                goal,
                cfg.attractive_gain,
                cfg.damping_gain,
                cfg.max_attractive_force,
            )
            if j + 1 < self._m:
                states[j + 1] = self._A @ states[j] + self._B @ (forces[j] / cfg.robot_mass)
        return states, forces

    def _robot_with_repulsion(
        self,
        x0: NDArray[np.float64],
        goal: NDArray[np.float64],
        robot_sigma: NDArray[np.float64],
        obs_pos: NDArray[np.float64],
        obs_reach: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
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
            f_att[j] = _attractive(
                p,
                states[j, 2:],
                goal,
                cfg.attractive_gain,
                cfg.damping_gain,
                cfg.max_attractive_force,
            )
            f_rep[j] = _repulsion(
                p,
                obs_pos[:, j],
                obs_reach[:, j] + robot_sigma[j],
                cfg.repulsive_gain,
                cfg.influence_distance,
                cfg.max_repulsive_force,
            )
            if j + 1 < m:
                a = (f_att[j] + f_rep[j]) / cfg.robot_mass
                states[j + 1] = self._A @ states[j] + self._B @ a
        return states, f_att, f_rep

    # ------------------------------------------------------------------ public API
    def obstacles(
        self, states: ArrayLike, covariances: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Predict obstacles with no input (constant velocity, eq. 15 with ``u = 0``).

        Parameters
        ----------
        states : array_like, shape (n, 4)
            Current estimates ``[x, y, vx, vy]`` [m, m, m/s, m/s].
        covariances : array_like, shape (n, 4, 4)
            Current error covariances.

        Returns
        -------
        positions : ndarray, shape (n, m, 2)
            Predicted positions [m] at ``t_now + j T``.
        covariances : ndarray, shape (n, m, 2, 2)
            Predicted position covariances [m²] (obstacle process noise).
        """
        X = as_float_array(states, "states", shape=(None, 4))
        P = as_float_array(covariances, "covariances", shape=(X.shape[0], 4, 4))
        return self._positions(X), self._covariances(P, obstacle=True)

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
        states, _, f_rep = self._robot_with_repulsion(x0, g, sigma, op, reach)
        return states, rcov, f_rep
