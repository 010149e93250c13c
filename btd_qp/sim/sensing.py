"""Noisy multi-rate sensing and the Kalman filters that turn it into estimates.

Why PFP needs multi-rate Kalman filters (paper section IV): the robot's own position comes
from a fast sensor (localisation / odometry, every control period), the obstacles from a slow
one (e.g. a camera or a laser scan processed every ``m``-th period), and some measurements are
lost. One :class:`btd_qp.pfp.MultiRateKalmanFilter` per object runs at the control period
``dt``: it predicts every period (with the particle model of eq. (13) built for ``dt``) and
corrects only in the periods where a measurement of that object arrived (the paper's
``Δ = I``; ``Δ = 0`` otherwise). The planner receives the filtered state and covariance and
makes its own prediction over the horizon with its spacing ``T`` (a different particle model;
see :mod:`btd_qp.sim.loop`).

Measurement model
-----------------
* Robot: position + Gaussian noise of standard deviation ``robot_noise`` [m], every
  ``robot_every`` periods.
* Obstacle ``i``: position + Gaussian noise ``obstacle_noise`` [m], every ``obstacle_every``
  periods, at phase ``i mod obstacle_every`` when ``stagger`` is set (a rotating sensor sees
  the objects at different instants).
* Each scheduled measurement is lost with probability ``dropout``.
* Every object is measured at ``t = 0`` (no dropout) to initialise its filter. The robot
  starts at rest and knows it; the obstacles' velocities start from a prior of standard
  deviation ``initial_velocity_std`` around the truth, as if they had been tracked for a
  while before the robot sets off (a cold start with an unknown velocity would make the
  first plans react to obstacles whose predicted uncertainty covers the whole room).

Rebounds
--------
An obstacle's velocity jumps at a wall, which a constant-velocity filter tuned for straight
motion follows only slowly (its process noise is small so that the predicted uncertainty
over a 14 s horizon stays useful). Each obstacle filter therefore runs a standard manoeuvre
detector (Bar-Shalom, Li & Kirubarajan 2001, §11.2): when the normalised innovation squared
``yᵀ S⁻¹ y`` of a measurement exceeds ``maneuver_threshold`` (default: the 0.99 quantile of
χ²₂), the velocity variance is raised by ``maneuver_velocity_std²`` before the update, so the
next measurements re-estimate the velocity quickly. The filter itself is the unchanged
:class:`btd_qp.pfp.MultiRateKalmanFilter`; only its covariance is inflated.

The random numbers are drawn in a fixed-size block every period whatever the schedule, so the
noise sequence depends only on the seed, never on the planner: two planners run on the same
seed see the same noise for as long as both runs last.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _accel
from ..exceptions import ConfigurationError, InvalidInputError
from ..pfp import MultiRateKalmanFilter, _fast, particle_model, white_noise_acceleration

__all__ = ["Measurements", "SensorConfig", "SensorSuite", "StateEstimator"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SensorConfig:
    """Sensor rates and noise, and the filters' noise models.

    Parameters
    ----------
    robot_noise : float
        Standard deviation of a robot position measurement [m].
    obstacle_noise : float
        Standard deviation of an obstacle position measurement [m].
    robot_every : int
        The robot is measured every ``robot_every`` control periods.
    obstacle_every : int
        Obstacles are measured every ``obstacle_every`` control periods (the multi-rate part).
    dropout : float
        Probability, in ``[0, 1)``, that a scheduled measurement is lost.
    stagger : bool
        Measure obstacle ``i`` at phase ``i mod obstacle_every`` rather than all together.
    robot_accel_density : float
        Spectral density of the white-noise acceleration of the robot's filter [m²/s³].
        Small: the robot's filter knows its commanded acceleration (the input ``u``), so the
        model is nearly exact; a large value lets measurement noise into the velocity
        estimate, which the planners feed back into the robot's motion as jitter.
    obstacle_accel_density : float
        Same for the obstacles' filters [m²/s³]; large enough to follow a wall rebound.
    initial_velocity_std : float
        Standard deviation of the obstacles' velocity prior at ``t = 0`` around the true
        velocity [m/s] (the robot starts at rest, known).
    maneuver_threshold : float or None
        Normalised-innovation threshold of the rebound detector; ``None`` disables it.
    maneuver_velocity_std : float
        Velocity standard deviation added when a rebound is detected [m/s].
    """

    robot_noise: float = 0.05
    obstacle_noise: float = 0.10
    robot_every: int = 1
    obstacle_every: int = 3
    dropout: float = 0.1
    stagger: bool = True
    robot_accel_density: float = 0.01
    obstacle_accel_density: float = 0.02
    initial_velocity_std: float = 0.2
    maneuver_threshold: float | None = 9.21
    maneuver_velocity_std: float = 1.0

    def __post_init__(self) -> None:
        for name in (
            "robot_noise",
            "obstacle_noise",
            "initial_velocity_std",
            "maneuver_velocity_std",
        ):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigurationError(f"{name} must be finite and positive, got {v!r}")
        for name in ("robot_accel_density", "obstacle_accel_density"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigurationError(f"{name} must be finite and non-negative, got {v!r}")
        for name in ("robot_every", "obstacle_every"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 1):
                raise ConfigurationError(f"{name} must be an integer >= 1, got {v!r}")
        if self.maneuver_threshold is not None and not (
            np.isfinite(self.maneuver_threshold) and self.maneuver_threshold > 0
        ):
            raise ConfigurationError(
                f"maneuver_threshold must be None or positive, got {self.maneuver_threshold!r}"
            )
        if not (np.isfinite(self.dropout) and 0 <= self.dropout < 1):
            raise ConfigurationError(f"dropout must be in [0, 1), got {self.dropout!r}")


@dataclass(frozen=True)
class Measurements:
    """The measurements that arrived in one control period.

    Attributes
    ----------
    robot : ndarray (2,) or None
        Measured robot position [m], ``None`` if none arrived.
    obstacles : tuple of (ndarray (2,) or None)
        Measured obstacle positions [m], one entry per obstacle.
    """

    robot: FloatArray | None
    obstacles: tuple[FloatArray | None, ...]

    @property
    def count(self) -> int:
        """Number of measurements that arrived."""
        return int(self.robot is not None) + sum(z is not None for z in self.obstacles)


class SensorSuite:
    """Generates noisy, multi-rate, lossy position measurements.

    Parameters
    ----------
    config : SensorConfig
        Rates and noise.
    n_obstacles : int
        Number of obstacles.
    rng : numpy.random.Generator
        Source of the noise and dropouts (the only randomness of the sensing).
    """

    def __init__(self, config: SensorConfig, n_obstacles: int, rng: np.random.Generator) -> None:
        self.config = config
        self.n_obstacles = int(n_obstacles)
        self._rng = rng
        self._phases = (
            np.arange(self.n_obstacles) % config.obstacle_every
            if config.stagger
            else np.zeros(self.n_obstacles, dtype=int)
        )

    def scheduled(self, step: int) -> tuple[bool, FloatArray]:
        """Which objects the sensors try to measure at period ``step`` (before dropouts).

        Returns
        -------
        (bool, ndarray of bool, shape (n,))
            Robot flag and obstacle flags.
        """
        cfg = self.config
        robot = step % cfg.robot_every == 0
        return robot, (step - self._phases) % cfg.obstacle_every == 0

    def measure(
        self, step: int, robot_position: ArrayLike, obstacle_positions: ArrayLike
    ) -> Measurements:
        """Measurements of period ``step`` given the true positions.

        Parameters
        ----------
        step : int
            Index of the control period (``0`` at ``t = 0``, where everything is measured).
        robot_position : array_like, shape (2,)
            True robot position [m].
        obstacle_positions : array_like, shape (n, 2)
            True obstacle positions [m].
        """
        cfg = self.config
        n = self.n_obstacles
        # Fixed-size draws every period keep the noise independent of the planner.
        noise = self._rng.standard_normal((1 + n, 2))
        lost = self._rng.random(1 + n) < cfg.dropout
        robot_due, obstacle_due = self.scheduled(step)
        if step == 0:
            robot_due, obstacle_due = True, np.ones(n, dtype=bool)
            lost[:] = False
        robot = None
        if robot_due and not lost[0]:
            robot = np.asarray(robot_position, dtype=np.float64) + cfg.robot_noise * noise[0]
        obstacles = np.asarray(obstacle_positions, dtype=np.float64).reshape(n, 2)
        noisy = obstacles + cfg.obstacle_noise * noise[1:]
        arrived = (obstacle_due & ~lost[1:]).tolist()
        seen = tuple(row if a else None for row, a in zip(noisy, arrived, strict=True))
        return Measurements(robot=robot, obstacles=seen)

    def velocity_prior(self, obstacle_velocities: ArrayLike) -> FloatArray:
        """Prior obstacle velocities at ``t = 0``: truth + noise of ``initial_velocity_std``.

        Parameters
        ----------
        obstacle_velocities : array_like, shape (n, 2)
            True velocities [m/s].

        Returns
        -------
        ndarray, shape (n, 2)
            The prior means [m/s].
        """
        v = np.asarray(obstacle_velocities, dtype=np.float64).reshape(self.n_obstacles, 2)
        return v + self.config.initial_velocity_std * self._rng.standard_normal(v.shape)


_EYE4 = np.eye(4)
_NO_INPUT = np.zeros(2)


def _checked_input(robot_input: ArrayLike | None) -> FloatArray | None:
    """The robot's input ``(2,)`` [m/s²] of a filter step, checked (``None``: no input)."""
    if robot_input is None:
        return None
    u = np.asarray(robot_input, dtype=np.float64)
    if u.shape != (2,) or not np.isfinite(u).all():
        raise InvalidInputError(f"robot_input must be 2 finite numbers, got {u!r}")
    return u


def _stacked_measurements(measurements: Measurements) -> tuple[NDArray[np.int64], FloatArray]:
    """The objects measured this period (0: the robot, ``i + 1``: obstacle ``i``) and their
    positions ``(len(idx), 2)`` [m], checked."""
    seen = [i + 1 for i, z in enumerate(measurements.obstacles) if z is not None]
    if measurements.robot is not None:
        seen.insert(0, 0)
    idx = np.array(seen, dtype=np.int64)
    if not seen:
        return idx, np.empty((0, 2))
    z = np.array(
        [measurements.robot if i == 0 else measurements.obstacles[i - 1] for i in seen],
        dtype=np.float64,
    )
    if z.shape != (idx.size, 2) or not np.isfinite(z).all():
        raise InvalidInputError("measurements must be finite positions of shape (2,)")
    return idx, z


def _inverse_2x2(S: FloatArray) -> FloatArray:
    """Inverses of stacked 2 × 2 matrices (k, 2, 2) by the adjugate: exact up to rounding for
    the innovation covariances here (``S ⪰ R``, condition number bounded by the filter's)."""
    a, b, c, d = S[:, 0, 0], S[:, 0, 1], S[:, 1, 0], S[:, 1, 1]
    det = a * d - b * c
    out = np.empty_like(S)
    out[:, 0, 0] = d / det
    out[:, 0, 1] = -b / det
    out[:, 1, 0] = -c / det
    out[:, 1, 1] = a / det
    return out


class StateEstimator:
    """One multi-rate Kalman filter per object, all running at the control period.

    Parameters
    ----------
    dt : float
        Control period [s]; the filters use ``particle_model(dt)``.
    config : SensorConfig
        Noise levels (``R``) and process-noise densities (``Q``).
    robot_start : array_like, shape (2,)
        Robot position at ``t = 0`` [m]; the robot starts at rest and knows it.
    first : Measurements
        Measurements of period 0 (every obstacle measured), the obstacles' position priors.
    velocity_prior : array_like, shape (n, 2), optional
        The obstacles' velocity priors [m/s] (:meth:`SensorSuite.velocity_prior`); zero
        when not given.
    vectorized : bool
        Step all objects' filters at once on stacked arrays (the simulation's hot path)
        instead of one :class:`~btd_qp.pfp.MultiRateKalmanFilter` per object. The two give
        the same estimates to rounding (tested to 1e-12 relative); only the per-object
        variant exposes the filter objects as :attr:`robot` and :attr:`obstacles`.

    Attributes
    ----------
    robot : MultiRateKalmanFilter or None
        The robot's filter (``None`` when ``vectorized``).
    obstacles : list of MultiRateKalmanFilter
        The obstacles' filters (empty when ``vectorized``).
    maneuvers : int
        Number of rebounds the manoeuvre detector flagged so far.
    """

    def __init__(
        self,
        dt: float,
        config: SensorConfig,
        robot_start: ArrayLike,
        first: Measurements,
        velocity_prior: ArrayLike | None = None,
        *,
        vectorized: bool = False,
    ) -> None:
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigurationError(f"control period dt must be positive, got {dt!r}")
        A, B, C = particle_model(dt)
        self.dt = float(dt)
        self.config = config
        self.vectorized = bool(vectorized)
        r_robot = config.robot_noise**2 * np.eye(2)
        r_obs = config.obstacle_noise**2 * np.eye(2)
        q_robot = white_noise_acceleration(dt, config.robot_accel_density)
        q_obs = white_noise_acceleration(dt, config.obstacle_accel_density)
        x0 = np.concatenate([np.asarray(robot_start, dtype=np.float64), np.zeros(2)])
        P0 = np.diag([config.robot_noise**2] * 2 + [1e-4] * 2)
        self.maneuvers = 0
        v0 = config.initial_velocity_std**2
        n = len(first.obstacles)
        vel = (
            np.zeros((n, 2))
            if velocity_prior is None
            else np.asarray(velocity_prior, dtype=np.float64).reshape(n, 2)
        )
        for i, z in enumerate(first.obstacles):
            if z is None:
                raise ConfigurationError(f"obstacle {i} has no measurement at t = 0")
        xs = [np.concatenate([z, vel[i]]) for i, z in enumerate(first.obstacles)]  # type: ignore[list-item]
        P_obs = np.diag([config.obstacle_noise**2] * 2 + [v0, v0])
        self.robot: MultiRateKalmanFilter | None = None
        self.obstacles: list[MultiRateKalmanFilter] = []
        if self.vectorized:
            # object 0 is the robot, 1 … n the obstacles; C = [I 0] (position measured)
            self._A, self._B = np.array(A), np.array(B)
            self._Q = np.stack([q_robot] + [q_obs] * n)
            self._R = np.stack([r_robot] + [r_obs] * n)
            self._x = np.vstack([x0[None]] + [x[None] for x in xs])
            self._P = np.stack([P0] + [P_obs] * n)
            self._boost = np.diag([0.0, 0.0, 1.0, 1.0]) * config.maneuver_velocity_std**2
            self._kernels = _fast.loaded_kernels(_accel.requested())  # compiled step
            if first.robot is not None:
                self._update(np.array([0]), np.asarray(first.robot, dtype=np.float64)[None])
            return
        self.robot = MultiRateKalmanFilter(A, B, C, q_robot, r_robot, x0, P0)
        if first.robot is not None:
            self.robot.update(first.robot)
        for x in xs:
            self.obstacles.append(MultiRateKalmanFilter(A, B, C, q_obs, r_obs, x, P_obs))

    def __getstate__(self) -> dict[str, object]:
        # the compiled kernels are a module: the copy takes them from the switch again
        return {**self.__dict__, "_kernels": None} if self.vectorized else self.__dict__

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        if self.vectorized:
            self._kernels = _fast.loaded_kernels(_accel.requested())

    def step(self, robot_input: ArrayLike | None, measurements: Measurements) -> None:
        """Advance every filter one period and fuse what arrived.

        Parameters
        ----------
        robot_input : array_like, shape (2,), or None
            The robot's commanded acceleration over the period [m/s²] (it knows its own
            commands); the obstacles' inputs are unknown (zero, the constant-velocity model).
        measurements : Measurements
            Measurements taken at the end of the period.
        """
        if self.vectorized:
            self._step_stacked(robot_input, measurements)
            return
        assert self.robot is not None
        self.robot.step(robot_input, measurements.robot)
        threshold = self.config.maneuver_threshold
        boost = np.diag([0.0, 0.0, 1.0, 1.0]) * self.config.maneuver_velocity_std**2
        for kf, z in zip(self.obstacles, measurements.obstacles, strict=True):
            kf.predict(None)
            if z is not None and threshold is not None:
                y = z - kf.C @ kf.x
                S = kf.C @ kf.P @ kf.C.T + kf.R
                if float(y @ np.linalg.solve(S, y)) > threshold:
                    kf.P = kf.P + boost  # a rebound (or a very unlikely measurement)
                    self.maneuvers += 1
            kf.update(z)

    def _step_stacked(self, robot_input: ArrayLike | None, measurements: Measurements) -> None:
        """:meth:`step` of all filters at once (eq. 15 on stacked states)."""
        if self._kernels is not None:
            self._step_compiled(robot_input, measurements)
            return
        A = self._A
        x = self._x @ A.T
        u = _checked_input(robot_input)
        if u is not None:
            x[0] += self._B @ u
        P = A @ self._P @ A.T + self._Q
        self._x = x
        self._P = 0.5 * (P + P.transpose(0, 2, 1))
        idx, z = _stacked_measurements(measurements)
        if not idx.size:
            return
        threshold = self.config.maneuver_threshold
        if threshold is not None:
            obs = idx > 0
            if obs.any():
                y = z[obs] - self._x[idx[obs], :2]
                Si = _inverse_2x2(self._P[idx[obs], :2, :2] + self._R[idx[obs]])
                nis = (y[:, None, :] @ Si @ y[:, :, None])[:, 0, 0]
                jumped = idx[obs][nis > threshold]
                if jumped.size:
                    self._P[jumped] = self._P[jumped] + self._boost
                    self.maneuvers += int(jumped.size)
        self._update(idx, z)

    def _step_compiled(self, robot_input: ArrayLike | None, measurements: Measurements) -> None:
        """:meth:`_step_stacked` through the compiled kernel (``BTD_QP_ACCELERATOR``; tested
        equal to 1e-12 relative): the same checks, one call for every object."""
        u = _checked_input(robot_input)
        idx, z = _stacked_measurements(measurements)
        threshold = self.config.maneuver_threshold
        self.maneuvers += self._kernels.kalman_step(
            self._x, self._P, self._A, self._B, _NO_INPUT if u is None else u, u is not None,
            self._Q, self._R, idx, z, -1.0 if threshold is None else float(threshold),
            self._boost[2, 2],
        )  # fmt: skip

    def _update(self, idx: NDArray[np.intp], z: FloatArray) -> None:
        """Kalman correction (Joseph form) of the objects ``idx`` with positions ``z``."""
        P = self._P[idx]
        R = self._R[idx]
        K = P[:, :, :2] @ _inverse_2x2(P[:, :2, :2] + R)  # P Cᵀ S⁻¹ (S symmetric)
        y = z - self._x[idx, :2]
        self._x[idx] = self._x[idx] + (K @ y[:, :, None])[:, :, 0]
        IKC = np.zeros(P.shape)
        IKC[:, :, :2] = -K
        IKC += _EYE4
        Kt = K.transpose(0, 2, 1)
        P = IKC @ P @ IKC.transpose(0, 2, 1) + K @ R @ Kt
        self._P[idx] = 0.5 * (P + P.transpose(0, 2, 1))

    def robot_state(self) -> tuple[FloatArray, FloatArray]:
        """Robot estimate: state (4,) [m, m, m/s, m/s] and covariance (4, 4)."""
        if self.vectorized:
            return self._x[0].copy(), self._P[0].copy()
        assert self.robot is not None
        return self.robot.x.copy(), self.robot.P.copy()

    def obstacle_states(self) -> tuple[FloatArray, FloatArray]:
        """Obstacle estimates: states (n, 4) and covariances (n, 4, 4)."""
        if self.vectorized:
            return self._x[1:].copy(), self._P[1:].copy()
        n = len(self.obstacles)
        xs = np.array([kf.x for kf in self.obstacles]).reshape(n, 4)
        Ps = np.array([kf.P for kf in self.obstacles]).reshape(n, 4, 4)
        return xs, Ps
