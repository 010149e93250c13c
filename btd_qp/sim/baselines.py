"""Classical reactive potential field (Khatib 1986): the baseline without prediction.

The robot is driven by the force of the field *at the current instant*: the PD-like attractive
force towards the goal plus the FIRAS repulsion of every obstacle at its current estimated
position (Khatib, "Real-time obstacle avoidance for manipulators and mobile robots",
IJRR 5(1), 1986). Nothing is predicted: obstacles are taken as static where they are now, and
their uncertainty is ignored unless ``use_uncertainty`` is set (classical Khatib has none).

It uses the same gains as the PFP planners (one :class:`~btd_qp.pfp.PFPConfig`), so the three
planners differ only in what they do with them, and exposes the same ``plan()`` interface.
Its trajectory is the particle model (eq. 13) rolled out against the frozen obstacles, the
force held over each piece: first one control ``step``, then up to each predicted instant
``t_now + j T``; a degree-1 :class:`~btd_qp.PiecewiseBezier` (polyline). The control loop
executes only the first piece, which is exactly the reactive command
``p + v dt + ½ (F/m) dt²``; the rest is for the pictures.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _accel
from .._validation import as_float_array
from ..exceptions import ConfigurationError, InvalidInputError
from ..pfp import (
    PFPConfig,
    Plan,
    _fast,
    uncertainty_radius,
)
from ..pfp.fields import _attractive, _firas
from ..pfp.planner import _Cycle, _CyclePlanner
from ..trajectory import PiecewiseBezier

__all__ = ["KhatibPlanner"]

FloatArray = NDArray[np.float64]


class KhatibPlanner(_CyclePlanner):
    """Reactive artificial potential field, no prediction.

    Parameters
    ----------
    config : PFPConfig, optional
        Gains ``k_p, k_v, η, ρ₀``, force saturations, mass, robot radius and horizon (shared
        with the PFP planners).
    step : float
        Duration of the first piece of the roll-out [s]: the control period, so that the
        executed piece is the reactive command.
    use_uncertainty : bool
        Grow every disc by ``k_sigma`` standard deviations of its *current* position
        uncertainty (not classical Khatib; off by default).

    Attributes
    ----------
    name : str
        ``"khatib"``.

    Notes
    -----
    :meth:`plan` (and ``plan_arrays``, the inputs checked as for the PFP planners) returns a
    :class:`btd_qp.pfp.Plan` whose trajectory is the degree-1 roll-out over
    ``[t_now, t_now + horizon]``; ``predicted_robot`` is the roll-out at ``t_now + j T``
    (what the reactive field would do, not a prediction of the world); ``targets`` equal it
    (nothing is deformed); ``predicted_obstacles`` and both covariances are the current
    estimates repeated (obstacles assumed static, no growth of uncertainty);
    ``repulsive_forces`` are the FIRAS forces at the roll-out points.
    """

    name = "khatib"

    def __init__(
        self, config: PFPConfig | None = None, *, step: float = 0.1, use_uncertainty: bool = False
    ) -> None:
        cfg = config if config is not None else PFPConfig()
        if not isinstance(cfg, PFPConfig):
            raise ConfigurationError(f"config must be a PFPConfig, got {type(cfg).__name__}")
        if not (isinstance(step, (int, float)) and math.isfinite(step) and step > 0):
            raise ConfigurationError(f"step must be a positive number of seconds, got {step!r}")
        if step > cfg.horizon:
            raise ConfigurationError(
                f"step ({step} s) is longer than the horizon ({cfg.horizon} s)"
            )
        self.config = cfg
        self.step = float(step)
        self.use_uncertainty = bool(use_uncertainty)
        # Roll-out instants relative to t_now: the control step first (the executed part),
        # then the predicted instants j T (for the plan's arrays and the pictures).
        rel = cfg.relative_times()
        grid = np.union1d(rel, [self.step])
        keep = np.concatenate([[True], np.diff(grid) > 1e-9 * max(1.0, cfg.horizon)])
        self._grid = grid[keep]
        self._predicted_index = np.searchsorted(self._grid, rel - 1e-9 * max(1.0, cfg.horizon))
        self._accel_mode = _accel.requested()  # BTD_QP_ACCELERATOR (docs/pfp.md §8)
        if self._accel_mode == "numba":
            _fast.cycle_kernels("numba")

    def force(
        self,
        position: ArrayLike,
        velocity: ArrayLike,
        goal: ArrayLike,
        obstacle_positions: ArrayLike,
        obstacle_reach: ArrayLike,
    ) -> tuple[FloatArray, FloatArray]:
        """Attractive and repulsive forces at one robot state.

        Parameters
        ----------
        position, velocity : array_like, shape (2,)
            Robot position [m] and velocity [m/s].
        goal : array_like, shape (2,)
            Goal [m].
        obstacle_positions : array_like, shape (n, 2)
            Obstacle centres [m].
        obstacle_reach : array_like, shape (n,)
            Robot radius + obstacle radius (+ uncertainty radii) [m]: the clearance is the
            centre distance minus this.

        Returns
        -------
        (ndarray (2,), ndarray (2,))
            Attractive and repulsive force [N].
        """
        p = as_float_array(position, "position", shape=(2,))
        v = as_float_array(velocity, "velocity", shape=(2,))
        g = as_float_array(goal, "goal", shape=(2,))
        obs = as_float_array(obstacle_positions, "obstacle_positions").reshape(-1, 2)
        reach = as_float_array(obstacle_reach, "obstacle_reach", ndim=(0, 1))
        if reach.ndim == 1 and reach.shape[0] != obs.shape[0]:
            raise InvalidInputError(
                f"obstacle_reach must have one entry per obstacle ({obs.shape[0]}), "
                f"got {reach.shape[0]}"
            )
        return self._force(p, v, g, obs, np.broadcast_to(reach, obs.shape[:1]))

    def _force(
        self, p: FloatArray, v: FloatArray, goal: FloatArray, obs: FloatArray, reach: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`force` on checked float arrays (the roll-out's inner loop calls it directly)."""
        cfg = self.config
        f_att = _attractive(
            p,
            v,
            goal,
            cfg.attractive_gain,
            cfg.damping_gain,
            cfg.max_attractive_force,
            cfg.max_speed,
        )
        if obs.shape[0] == 0:
            return f_att, np.zeros(2)
        d = p - obs
        dist = np.hypot(d[:, 0], d[:, 1])
        mag = _firas(
            dist - reach, cfg.repulsive_gain, cfg.influence_distance, cfg.max_repulsive_force
        )
        unit = np.where(dist[:, None] > 0, d / np.where(dist > 0, dist, 1.0)[:, None], [1.0, 0.0])
        return f_att, (mag[:, None] * unit).sum(axis=0)

    def _rollout(
        self, x0: FloatArray, g: FloatArray, obs_pos: FloatArray, reach: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """States (N, 4) and attractive and repulsive forces (N, 2) along the roll-out."""
        cfg = self.config
        grid = self._grid
        states = np.empty((grid.size, 4))
        states[0] = x0
        f_att_path = np.empty((grid.size, 2))
        f_rep_path = np.empty((grid.size, 2))
        for j in range(grid.size):
            f_att_path[j], f_rep_path[j] = self._force(
                states[j, :2], states[j, 2:], g, obs_pos, reach
            )
            if j + 1 == grid.size:
                break
            h = grid[j + 1] - grid[j]
            a = (f_att_path[j] + f_rep_path[j]) / cfg.robot_mass
            states[j + 1, :2] = states[j, :2] + states[j, 2:] * h + 0.5 * a * h * h
            states[j + 1, 2:] = states[j, 2:] + a * h
        return states, f_att_path, f_rep_path

    def _plan(self, c: _Cycle) -> Plan:
        """The reactive plan (class Notes) from the estimates :meth:`plan` checked."""
        start, t0, robot, g = c.start, c.t, c.robot, c.goal
        cfg = self.config
        n = c.X.shape[0]
        obs_pos = np.ascontiguousarray(c.X[:, :2])
        obs_cov = np.ascontiguousarray(c.P[:, :2, :2])
        reach = c.radii + cfg.robot_radius
        robot_cov = np.array(robot.P[:2, :2])
        if self.use_uncertainty and n:
            reach = reach + uncertainty_radius(obs_cov, cfg.k_sigma)
            reach = reach + float(uncertainty_radius(robot_cov, cfg.k_sigma))

        # Particle model with the force held over each step (eq. 13, exact integration).
        grid = self._grid
        kernels = _fast.cycle_kernels(self._accel_mode)  # the compiled roll-out (same loop)
        if kernels is not None:
            states, f_att_path, f_rep_path = kernels.reactive_rollout(
                np.array(robot.x), grid, np.array(g), obs_pos, np.array(reach, dtype=np.float64),
                cfg.robot_mass, cfg.attractive_gain, cfg.damping_gain,
                -1.0 if cfg.max_attractive_force is None else cfg.max_attractive_force,
                -1.0 if cfg.max_speed is None else cfg.max_speed,
                cfg.repulsive_gain, cfg.influence_distance, cfg.max_repulsive_force,
            )  # fmt: skip
        else:
            states, f_att_path, f_rep_path = self._rollout(robot.x, g, obs_pos, reach)
        control = np.stack([states[:-1, :2], states[1:, :2]], axis=1)  # (k, 2, 2)
        trajectory = PiecewiseBezier(control, t0 + grid)

        m = cfg.num_points
        pred_t = t0 + cfg.relative_times()
        idx = self._predicted_index
        pred_robot = states[idx, :2]
        f_att = f_att_path[idx]
        return Plan(
            trajectory=trajectory,
            predicted_times=pred_t,
            predicted_robot=pred_robot,
            predicted_robot_cov=np.broadcast_to(robot_cov, (m, 2, 2)).copy(),
            targets=pred_robot.copy(),
            predicted_obstacles=np.broadcast_to(obs_pos[:, None], (n, m, 2)).copy(),
            predicted_obstacle_cov=np.broadcast_to(obs_cov[:, None], (n, m, 2, 2)).copy(),
            repulsive_forces=f_rep_path[idx],
            cycle_time=time.perf_counter() - start,
            planner=self.name,
            t_now=t0,
            goal=g.copy(),
            displacements=np.zeros((m, 2)),
            attractive_forces=f_att,
            robot_radius=cfg.robot_radius,
            obstacle_radii=c.radii,
            k_sigma=cfg.k_sigma if self.use_uncertainty else 0.0,
        )
