"""The BTD-PFP planner (paper section V) and the plain PFP planner it is compared with.

One planning cycle, from the Kalman estimates at ``t_now``:

1. predict every obstacle over the horizon with no input, and the robot with its attractive
   force as input (eq. 15 with ``Δ = 0``; :class:`~btd_qp.pfp.prediction.HorizonPredictor`):
   the start points ``S_j`` at ``t_j = t_now + j T`` and their covariances;
2. evaluate the repulsive FIRAS field at every ``S_j`` against the obstacles predicted for
   the same instant, with radii grown by the uncertainties (:mod:`btd_qp.pfp.fields`);
3. turn the forces into displacements through the particle model, ``Δ = W F`` with
   ``Δ_0 = 0`` (the current position is pinned, docs/design.md, fact 7), targets
   ``T_j = S_j + Δ_j``;
4. build the Bézier trajectory on the predicted points (the Fig. 3 layout:
   :meth:`btd_qp.PiecewiseBezier.through_points`) and deform it through the targets with
   the precomputed :class:`btd_qp.DeformationOperator` (built once, in the constructor), or
   with :func:`btd_qp.deform` when constraint plugins are configured.

With ``field_evaluation="continuous"`` steps 2–4 are replaced by the field along the whole
trajectory in continuous time, soft targets on a time grid, the start state as an operator
input (the C² start) and optional limits through a compiled re-solve (docs/pfp.md §4b, §5).

:class:`PFPPlanner` is the original PFP: the repulsive forces are inputs of the robot's
prediction, and the path is the polyline (degree-1 :class:`~btd_qp.PiecewiseBezier`) through
the predicted points.
"""

from __future__ import annotations

import bisect
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _accel
from .._validation import as_float_array
from ..bernstein import bernstein_basis, derivative_matrix, hodograph_gram
from ..exceptions import (
    ConfigurationError,
    InfeasibleError,
    InvalidInputError,
    SolverFailedError,
)
from ..operator import DeformationOperator
from ..trajectory import PiecewiseBezier
from . import _fast
from .config import PFPConfig
from .fields import (
    _reach,
    _repulsion,
    _uncertainty_radius,
    displacement_matrix,
)
from .prediction import HorizonPredictor, ObjectEstimate, Room

__all__ = ["BTDPFPPlanner", "CyclePrediction", "PFPPlanner", "Plan", "Planner"]

#: Weight levels of the bending cost (:attr:`PFPConfig.turn_weight`): start speeds from
#: ``turn_speed`` to ``turn_speed · 2^((L−1)/2)`` (0.5 to 2.8 m/s at the presets' 0.5 m/s).
TURN_LEVELS = 6

_TURN_CACHE: dict[PFPConfig, tuple[FloatArray, ...]] = {}

FloatArray = NDArray[np.float64]


def _frozen(a: FloatArray) -> FloatArray:
    a.setflags(write=False)
    return a


_F64 = np.dtype(np.float64)  # native float64: `a.dtype is _F64` (a non-native one is copied)


def _writable(a: FloatArray) -> FloatArray:
    """``a`` as a writable C-contiguous float64 array (one numba signature for every input)."""
    f = a.flags
    if f.c_contiguous and f.writeable and a.dtype is _F64:
        return a
    return np.array(a, dtype=np.float64, order="C")


def _read_only(a: FloatArray) -> FloatArray:
    """``a`` as a read-only C-contiguous float64 array (an estimate's arrays already are: the
    compiled cycle's signature; others, e.g. unpickled ones, are copied)."""
    f = a.flags
    if f.writeable or not f.c_contiguous or a.dtype is not _F64:
        a = np.array(a, dtype=np.float64, order="C")
        a.setflags(write=False)
    return a


def _start_written(base_cp: FloatArray, change: FloatArray, n: int, h: float) -> FloatArray:
    """``base_cp`` (k, n+1, 2) with the start state moved by ``change`` (r+1, 2; position,
    velocity and, for r = 2, acceleration) written into its first r + 1 control points: the
    planar start formulas in Python floats on the few numbers (the same operations in the
    same order as on the arrays, so the same bits; tests/test_pfp_fast.py)."""
    cp = base_cp.copy()
    (b0x, b0y), (b1x, b1y), (b2x, b2y) = base_cp[0, :3].tolist()
    ch = change.tolist()
    step = h / n
    q0 = [b0x + ch[0][0], b0y + ch[0][1]]
    q1 = [b1x + ch[0][0] + ch[1][0] * step, b1y + ch[0][1] + ch[1][1] * step]
    rows = [q0, q1]
    if len(ch) > 2:  # the acceleration: own (from the control points) plus its change
        to_a, from_a = n * (n - 1) / (h * h), h * h / (n * (n - 1))
        ax = to_a * (b2x - 2 * b1x + b0x) + ch[2][0]
        ay = to_a * (b2y - 2 * b1y + b0y) + ch[2][1]
        rows.append([2.0 * q1[0] - q0[0] + ax * from_a, 2.0 * q1[1] - q0[1] + ay * from_a])
    cp[0, : len(rows)] = rows
    return cp


def _segment_rows(E: FloatArray, width: int) -> tuple[NDArray[np.int64], FloatArray]:
    """Rows of an evaluation matrix as (first column, ``width`` values): a point of a Bézier
    segment depends on that segment's control points only. Dense rows if that fails."""
    K = E.shape[1]
    first = np.array([np.flatnonzero(row)[0] if row.any() else 0 for row in E], dtype=np.int64)
    first = np.minimum(first, K - width)
    vals = np.array([row[f : f + width] for row, f in zip(E, first, strict=True)])
    rebuilt = np.zeros_like(E)
    for j, f in enumerate(first):
        rebuilt[j, f : f + width] = vals[j]
    if not np.array_equal(rebuilt, E):  # pragma: no cover - guaranteed by the layout
        return np.zeros(E.shape[0], dtype=np.int64), np.ascontiguousarray(E)
    return first, np.ascontiguousarray(vals)


def _or_none(value: float | None) -> float:
    """An optional positive limit for the compiled kernels: ``None`` as ``-1``."""
    return -1.0 if value is None else float(value)


_ROOM_NONE = np.zeros(4)
_NO_OBS = np.zeros((0, 1, 2))
_NO_REACH = np.zeros((0, 1))


@dataclass(frozen=True, eq=False, kw_only=True)
class CyclePrediction:
    """What one planning cycle predicted over the horizon, and the targets it set: the part
    a :class:`Plan` and a simulation's record of it (``btd_qp.sim.PlanRecord``) share.

    Attributes
    ----------
    predicted_times : ndarray, shape (m,)
        ``t_now + j T``, ``j = 0 … T_h/T`` [s].
    predicted_robot : ndarray, shape (m, 2)
        Predicted robot positions [m]: the start points ``S_j`` of BTD (attractive input
        only) for BTD-PFP, the PFP prediction (attractive + repulsive input) for PFP.
    predicted_robot_cov : ndarray, shape (m, 2, 2)
        Their position covariances [m²].
    targets : ndarray, shape (m, 2)
        Target points ``T_j = S_j + Δ_j`` [m] (``= predicted_robot`` for PFP).
    predicted_obstacles : ndarray, shape (n_obs, m, 2)
        Predicted obstacle positions [m].
    predicted_obstacle_cov : ndarray, shape (n_obs, m, 2, 2)
        Their position covariances [m²].
    repulsive_forces : ndarray, shape (m, 2)
        Total repulsive force on the robot at each predicted position [N].
    """

    predicted_times: FloatArray
    predicted_robot: FloatArray
    predicted_robot_cov: FloatArray
    targets: FloatArray
    predicted_obstacles: FloatArray
    predicted_obstacle_cov: FloatArray
    repulsive_forces: FloatArray

    @property
    def deformation(self) -> float:
        """Largest distance between a target and its start point [m] (0 without obstacles)."""
        d = self.targets - self.predicted_robot
        return float(np.hypot(d[:, 0], d[:, 1]).max()) if d.size else 0.0


@dataclass(frozen=True, eq=False, kw_only=True)
class Plan(CyclePrediction):
    """Result of one planning cycle. Arrays are read-only; times are absolute [s].

    The prediction's attributes (``predicted_times`` … ``repulsive_forces``, shapes and
    units) are those of :class:`CyclePrediction`; the others are below. Construct by keyword.

    Attributes
    ----------
    trajectory : PiecewiseBezier
        Planned trajectory over ``[t_now, t_now + T_h]``; ``trajectory(t) -> (2,)`` [m].
    cycle_time : float
        Wall time of the ``plan()`` call [s].
    planner : str
        Name of the planner that made the plan.
    t_now : float
        Planning instant [s].
    goal : ndarray, shape (2,)
        Goal [m].
    displacements : ndarray, shape (m, 2)
        ``Δ_j = T_j − S_j`` [m] (zeros for PFP).
    attractive_forces : ndarray, shape (m, 2)
        Attractive force at each predicted position [N].
    robot_radius : float
        [m].
    obstacle_radii : ndarray, shape (n_obs,)
        [m].
    k_sigma : float
        Standard deviations used for the uncertainty circles.
    """

    trajectory: PiecewiseBezier
    cycle_time: float
    planner: str
    t_now: float
    goal: FloatArray
    displacements: FloatArray
    attractive_forces: FloatArray
    robot_radius: float
    obstacle_radii: FloatArray
    k_sigma: float

    @property
    def num_obstacles(self) -> int:
        """Number of obstacles the plan accounted for."""
        return int(self.predicted_obstacles.shape[0])


def _trusted_plan(**values: Any) -> Plan:
    """``Plan(**values)`` without the frozen dataclass's per-field ``__setattr__`` detour,
    for the planners' own cycle results: the same object, attribute by attribute (every
    field given, nothing else; tested in ``tests/test_pfp_fast.py``)."""
    plan = object.__new__(Plan)
    plan.__dict__.update(values)
    return plan


@runtime_checkable
class Planner(Protocol):
    """What the simulation needs from a planner: a ``name`` and :meth:`plan`.

    The package's planners (:class:`BTDPFPPlanner`, :class:`PFPPlanner` and the baselines of
    ``btd_qp.sim``) share one implementation of :meth:`plan`, documented (arguments, units,
    errors) at :meth:`BTDPFPPlanner.plan`; a planner of one's own needs the same signature
    and returns a :class:`Plan`.
    """

    name: str

    def plan(
        self,
        t_now: float,
        robot: ObjectEstimate,
        obstacles: Sequence[ObjectEstimate],
        goal: ArrayLike,
    ) -> Plan:
        """One planning cycle from the estimates at ``t_now`` (see :meth:`BTDPFPPlanner.plan`)."""
        ...


class _Cycle(NamedTuple):
    """Validated inputs of one cycle: wall-clock start, ``t_now`` [s], robot estimate,
    obstacle states (n, 4), covariances (n, 4, 4), radii (n,) [m] and goal (2,) [m]."""

    start: float
    t: float
    robot: ObjectEstimate
    X: FloatArray
    P: FloatArray
    radii: FloatArray
    goal: FloatArray


class _CyclePlanner(ABC):
    """The entries every planner of the package shares (the PFP planners and the baselines).

    :meth:`plan`, :meth:`plan_arrays` and the simulation loop's trusted entry check the
    estimates (or take them stacked) into one :class:`_Cycle`, which the planner's own
    :meth:`_plan` turns into a :class:`Plan`.
    """

    name = "abstract"

    # ------------------------------------------------------------------ inputs
    @staticmethod
    def _gather(
        t_now: float,
        robot: ObjectEstimate,
        obstacles: Sequence[ObjectEstimate],
        goal: ArrayLike,
    ) -> tuple[float, ObjectEstimate, FloatArray, FloatArray, FloatArray, FloatArray]:
        try:
            t = float(t_now)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"t_now must be a number [s], got {t_now!r}") from exc
        if not math.isfinite(t):
            raise InvalidInputError(f"t_now must be finite, got {t_now!r}")
        if not isinstance(robot, ObjectEstimate):
            raise InvalidInputError(f"robot must be an ObjectEstimate, got {type(robot).__name__}")
        obs = list(obstacles)
        for i, o in enumerate(obs):
            if not isinstance(o, ObjectEstimate):
                raise InvalidInputError(
                    f"obstacles[{i}] must be an ObjectEstimate, got {type(o).__name__}"
                )
        n = len(obs)
        if n:
            X = np.array([o.x for o in obs])
            P = np.array([o.P for o in obs])
            radii = np.array([o.radius for o in obs])
        else:
            X, P, radii = np.empty((0, 4)), np.empty((0, 4, 4)), np.empty(0)
        if (
            type(goal) is np.ndarray
            and goal.dtype == np.float64
            and goal.shape == (2,)
            and math.isfinite(goal[0])
            and math.isfinite(goal[1])
        ):
            g = goal  # what as_float_array returns for it, without its general checks
        else:
            g = as_float_array(goal, "goal", shape=(2,))
        return t, robot, X, P, radii, g

    def plan(
        self,
        t_now: float,
        robot: ObjectEstimate,
        obstacles: Sequence[ObjectEstimate],
        goal: ArrayLike,
    ) -> Plan:
        """One planning cycle from the estimates at ``t_now``.

        Parameters
        ----------
        t_now : float
            Current time [s].
        robot : ObjectEstimate
            Kalman estimate of the robot.
        obstacles : sequence of ObjectEstimate
            Kalman estimates of the obstacles (may be empty).
        goal : array_like, shape (2,)
            Goal position [m].

        Returns
        -------
        Plan

        Raises
        ------
        InvalidInputError
            Non-finite time or goal, wrong types.
        """
        start = time.perf_counter()
        t, rob, X, P, radii, g = self._gather(t_now, robot, obstacles, goal)
        return self._plan(_Cycle(start, t, rob, X, P, radii, g))

    def plan_arrays(
        self,
        t_now: float,
        robot: ObjectEstimate,
        obstacle_states: ArrayLike,
        obstacle_covariances: ArrayLike,
        obstacle_radii: ArrayLike,
        goal: ArrayLike,
    ) -> Plan:
        """:meth:`plan` with the obstacles given as stacked arrays (no per-object objects).

        ``t_now``, ``robot``, ``goal``, the result and the errors are those of :meth:`plan`.

        Parameters
        ----------
        obstacle_states : array_like, shape (n, 4)
            ``[x, y, vx, vy]`` of every obstacle [m, m, m/s, m/s].
        obstacle_covariances : array_like, shape (n, 4, 4)
            Their covariances (symmetric positive semi-definite; only shape, finiteness
            and non-negative position variances are checked here).
        obstacle_radii : array_like, shape (n,)
            Radii [m], ≥ 0.
        """
        start = time.perf_counter()
        t, rob, _, _, _, g = self._gather(t_now, robot, (), goal)
        X = as_float_array(obstacle_states, "obstacle_states", shape=(None, 4))
        n = X.shape[0]
        P = as_float_array(obstacle_covariances, "obstacle_covariances", shape=(n, 4, 4))
        radii = as_float_array(obstacle_radii, "obstacle_radii", shape=(n,)).copy()
        if (radii < 0).any():
            raise InvalidInputError("obstacle_radii must be >= 0")
        if (P[:, 0, 0] < 0).any() or (P[:, 1, 1] < 0).any():
            raise InvalidInputError("obstacle_covariances has a negative position variance")
        return self._plan(_Cycle(start, t, rob, X, P, radii, g))

    def _plan_trusted(
        self,
        t_now: float,
        robot: ObjectEstimate,
        obstacle_states: FloatArray,
        obstacle_covariances: FloatArray,
        obstacle_radii: FloatArray,
        goal: FloatArray,
    ) -> Plan:
        """:meth:`plan_arrays` without its checks, for a caller's own float64 arrays of the
        right shapes (the simulation loop's filter outputs): the same cycle."""
        start = time.perf_counter()
        radii = obstacle_radii.copy()
        return self._plan(
            _Cycle(start, float(t_now), robot, obstacle_states, obstacle_covariances, radii, goal)
        )

    @abstractmethod
    def _plan(self, c: _Cycle) -> Plan:
        """One planning cycle from validated, stacked inputs (each planner's own method)."""


class _HorizonPlanner(_CyclePlanner):
    """Shared configuration and obstacle prediction of the two PFP planners."""

    def __init__(self, config: PFPConfig | None = None, *, room: Room | None = None) -> None:
        if config is None:
            config = PFPConfig()
        if not isinstance(config, PFPConfig):
            raise ConfigurationError(f"config must be a PFPConfig, got {type(config).__name__}")
        self.config = config
        self.predictor = HorizonPredictor(config, room)
        self._rel_times = config.relative_times()
        self._m = config.num_points
        # compiled cycle (BTD_QP_ACCELERATOR, docs/pfp.md §8): "numba" loads it here
        self._accel_mode = _accel.requested()
        self._kernels = (
            _fast.cycle_kernels(self._accel_mode) if self._accel_mode == "numba" else None
        )

    def __getstate__(self) -> dict[str, Any]:
        # the compiled kernels are a module: dropped, loaded again at the next cycle; the
        # compiled cycle's constants are rebuilt (unpickled arrays are writable: another
        # signature, a second compilation)
        state = {**self.__dict__, "_kernels": None}
        if "_cycle_consts" in state:
            state["_cycle_consts"] = None
        return state

    @property
    def room(self) -> Room | None:
        """The walls ``(x_min, y_min, x_max, y_max)`` [m] the obstacle predictions rebound off."""
        return self.predictor.room

    def set_room(self, room: Room | None) -> None:
        """Give the planner the room's walls (``None``: straight predictions through them).

        Obstacles are then predicted with specular rebounds off the walls, like the world
        moves them (docs/pfp.md §2).
        """
        self.predictor = HorizonPredictor(self.config, room)

    def reset(self) -> None:  # a no-op by default, not abstract
        """Forget the state kept between cycles (the previous plan); a no-op here."""

    def _make_plan(
        self,
        start: float,
        t: float,
        trajectory: PiecewiseBezier,
        S: FloatArray,
        rob_cov: FloatArray,
        obs_cov: FloatArray,
        f_att: FloatArray,
        instants: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
        goal: FloatArray,
        radii: FloatArray,
    ) -> Plan:
        """The cycle's :class:`Plan`, its arrays made read-only (``goal`` is copied first).

        ``S``: the predicted robot points; ``instants``: Δ, the targets, the repulsive forces
        and the obstacles, all at the predicted instants (every planner's per-path pieces).
        """
        disp, targets, f_rep, obs_pos = instants
        arrays = (self._rel_times + t, np.ascontiguousarray(S), rob_cov, obs_cov, f_att, disp,
                  targets, f_rep, obs_pos, goal.copy(), radii)  # fmt: skip
        for a in arrays:
            a.setflags(write=False)
        return self._frozen_plan(start, t, trajectory, *arrays)

    def _frozen_plan(
        self,
        start: float,
        t: float,
        trajectory: PiecewiseBezier,
        times: FloatArray,
        S: FloatArray,
        rob_cov: FloatArray,
        obs_cov: FloatArray,
        f_att: FloatArray,
        disp: FloatArray,
        targets: FloatArray,
        f_rep: FloatArray,
        obs_pos: FloatArray,
        goal: FloatArray,
        radii: FloatArray,
    ) -> Plan:
        """The :class:`Plan` of read-only arrays, as they are (``times``: the instants,
        absolute; ``goal``: the plan's own copy)."""
        cfg = self.config
        return _trusted_plan(
            trajectory=trajectory,
            predicted_times=times,
            predicted_robot=S,
            predicted_robot_cov=rob_cov,
            targets=targets,
            predicted_obstacles=obs_pos,
            predicted_obstacle_cov=obs_cov,
            repulsive_forces=f_rep,
            cycle_time=time.perf_counter() - start,
            planner=self.name,
            t_now=t,
            goal=goal,
            displacements=disp,
            attractive_forces=f_att,
            robot_radius=cfg.robot_radius,
            obstacle_radii=radii,
            k_sigma=cfg.k_sigma,
        )

    def _predict_obstacles(
        self, X: FloatArray, P: FloatArray, radii: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        return self.predictor._obstacles(X, P, radii)

    def _track_compiled(
        self,
        kernels: Any,
        robot: ObjectEstimate,
        X: FloatArray,
        P: FloatArray,
        radii: FloatArray,
        times: FloatArray,
        sub: int,
        cap: float = np.inf,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Compiled ``predictor.track`` of the obstacles and the robot at ``times`` and the
        reach ``r_r + r_o + k_σ√λ_max(P_r) + k_σ√λ_max(P_o)`` (uncertainty radii capped at
        ``cap``); covariances every ``sub``-th time (:func:`btd_qp.pfp._kernels.track_reach`)."""
        cfg = self.config
        pred = self.predictor
        _, q_rob, q_obs = pred._grid(times)
        room = pred.room
        walls = _ROOM_NONE if room is None else np.array(room)
        return kernels.track_reach(  # type: ignore[no-any-return]
            _writable(X), _writable(P), _writable(radii), walls,
            room is not None and X.shape[0] > 0, times, q_obs, _writable(robot.P), q_rob,
            cfg.robot_radius, cfg.k_sigma, sub, cap,
        )  # fmt: skip

    def __repr__(self) -> str:
        return f"{type(self).__name__}(config={self.config!r})"


#: After a cycle whose limits could not all hold, the planner re-solves with the subset that
#: held (cheap) and tries every limit again on the cycle after this many (proving
#: infeasibility costs a diagnosis every time).
RETRY_ALL_LIMITS = 10


class BTDPFPPlanner(_HorizonPlanner):
    """BTD-PFP: PFP prediction deformed by BTD through the repulsive field (section V).

    Parameters
    ----------
    config : PFPConfig, optional
        Planner parameters (defaults: the paper's ``T = 2 s``, ``T_h = 14 s``, field at the
        predicted points). ``field_evaluation="continuous"`` evaluates the field along the
        whole trajectory in continuous time (docs/pfp.md §4).
    constraints : sequence, optional
        Constraint plugins (limits in the loop). Field at the points: each cycle solves the
        deformation with :func:`btd_qp.deform` on absolute times. Continuous mode: a
        :class:`~btd_qp.compiled.CompiledDeformation` built once here (``planner.compiled``)
        is re-solved once per cycle; a cycle whose limits cannot all hold keeps those that
        can (``CompiledDeformation.solve_relaxed``; counted in ``planner.relaxed``, per plugin
        left out in ``planner.relaxed_plugins``; the next cycles reuse that subset, and every
        limit is tried again after :data:`RETRY_ALL_LIMITS` cycles), and one where none can
        keeps the unconstrained solution (counted in ``planner.fallbacks``). Without
        constraints (and ``method="kkt"``) the precomputed operator is used.
    method : str
        Field at the points: the method of :func:`btd_qp.deform` (``"kkt"``,
        ``"cvxpy:CLARABEL"``, …). Continuous mode with constraints: the compiled solver
        (``"kkt"`` means ``"reduced:daqp"`` where DAQP is installed, else
        ``"direct:clarabel"``; any method string of :func:`btd_qp.available_methods`).
    room : (x_min, y_min, x_max, y_max), optional, keyword-only
        Walls the obstacle predictions rebound off (see :meth:`set_room`).
    **deform_options
        Extra keyword arguments for :func:`btd_qp.deform` (ignored on the operator path).

    Attributes
    ----------
    name : str
        ``"btd-pfp"``.
    operator : DeformationOperator
        The precomputed solution map of the layout, on times relative to ``t_now``.

    Notes
    -----
    The layout (breakpoints and target times relative to ``t_now``) is the same every cycle,
    so the operator is built once; the solution map does not depend on a time offset, so the
    deformed trajectory is built on relative times and shifted by ``t_now``. With
    ``start_state="previous"`` the planner keeps the previous plan between cycles (call
    :meth:`reset` before reusing it on a new run; a ``t_now`` that goes backwards also resets).
    """

    name = "btd-pfp"

    def __init__(
        self,
        config: PFPConfig | None = None,
        constraints: Sequence[Any] = (),
        method: str = "kkt",
        *,
        room: Room | None = None,
        **deform_options: Any,
    ) -> None:
        super().__init__(config, room=room)
        cfg = self.config
        if not isinstance(method, str):
            raise ConfigurationError(f"method must be a string, got {method!r}")
        self.constraints = tuple(constraints)
        self.method = method
        self.deform_options = dict(deform_options)
        self._use_operator = not self.constraints and method == "kkt"
        self._continuous = cfg.field_evaluation == "continuous"
        self._W = displacement_matrix(self._m, cfg.period, cfg.robot_mass, cfg.displacement)
        # The layout of section V on relative times: built from a dummy straight line.
        dummy = np.column_stack([self._rel_times, np.zeros(self._m)])
        layout = PiecewiseBezier.through_points(dummy, self._rel_times, degree=cfg.degree)
        if not np.allclose(layout.fig3_target_times(), self._rel_times):
            raise ConfigurationError(  # pragma: no cover - guaranteed by through_points
                "the Fig. 3 target times do not match the predicted instants"
            )
        self._breakpoints_rel = np.array(layout.breakpoints)
        self._breakpoints_list = self._breakpoints_rel.tolist()  # for bisect (exact floats)
        self._h0 = float(layout.durations[0])
        self._ref_map = self._linear_reference_map()
        self._previous: PiecewiseBezier | None = None
        self._previous_t = -np.inf
        self._derivative_rows: dict[int, tuple[FloatArray, FloatArray, float]] = {}
        self._cycle_consts: tuple[Any, ...] | None = None  # the compiled cycle's, made once
        if self._continuous:
            self._grid = cfg.field_times()
            self._sub = cfg.field_substeps
            self._target_times_rel = self._grid[1:]
            t_d = cfg.effective_displacement_time
            # a force acting from now on displaces node i by ½ (F/m) min(τ_i, T_d)²: the near
            # future cannot be moved further than a constant acceleration moves it
            reach_t = np.minimum(self._grid, t_d)
            self._node_gain = (0.5 * reach_t * reach_t / cfg.robot_mass)[:, None]  # (N+1, 1)
            self.operator = self._continuous_operator()
            self.fallbacks = 0
            self.relaxed = 0
            self.relaxed_plugins: dict[str, int] = {}
            self._keep_relaxed = 0
            self.compiled: Any = None
            if not self._use_operator:
                from ..compiled import CompiledDeformation

                solver = method[len("compiled:") :] if method.startswith("compiled:") else method
                if solver == "kkt":  # the fastest re-solve installed (docs/pfp.md §5)
                    from ..backends import BACKENDS

                    fast = bool(BACKENDS["reduced"].solvers())
                    solver = "reduced:daqp" if fast else "direct:clarabel"
                self.compiled = CompiledDeformation(
                    self.operator.layout,
                    constraints=self.constraints,
                    solver=solver,
                    **self.deform_options,
                )
            E = self.operator.layout.evaluation_matrix(self._grid)
            self._E = np.ascontiguousarray(E.toarray())  # (N+1, k·(n+1))
            if self._ref_map is None:  # pragma: no cover - through_points is linear
                raise ConfigurationError("the continuous mode needs a linear reference map")
            # the Fig. 3 curve on S_j at the grid, directly from the points: (N+1, m)
            self._E_points = np.ascontiguousarray(self._E @ self._ref_map)
            self._g_v = np.ascontiguousarray(self.operator.g_v)  # (N, m)
            self._g_s = np.array(self.operator.g_s, order="C")  # (N, r+1), writable
            self._turn = _turn_maps(self) if cfg.turn_weight > 0 and self._use_operator else None
        else:
            self._target_times_rel = self._rel_times
            self.operator = DeformationOperator(
                self._breakpoints_rel,
                self._target_times_rel,
                degree=cfg.degree,
                continuity=cfg.continuity,
                fix_end_velocity=True,
                pin_start=False,
            )

    def _continuous_operator(self, extra_cost: FloatArray | None = None) -> DeformationOperator:
        """The continuous mode's operator: soft targets at the grid nodes, the start/end
        conditions and smoothness cost below, and ``extra_cost`` (k, n+1, n+1) on top.

        The start is the reference's: position and velocity (``pin_start`` and eq. 8), plus
        the acceleration with ``start_state="previous"`` (``hold_start=2``: the reference's
        first control points carry the previous plan's state, docs/pfp.md §5).
        """
        cfg = self.config
        options: dict[str, Any] = {
            "fix_end_velocity": "end",
            "hold_start": 2 if cfg.start_state == "previous" else 1,
        }
        if cfg.pin_end:
            options["pin_end"] = True
        if cfg.smoothness_weight > 0:
            options["smoothness"] = ((cfg.smoothness_order, cfg.smoothness_weight),)
        return DeformationOperator(
            self._breakpoints_rel,
            self._target_times_rel,
            degree=cfg.degree,
            continuity=cfg.continuity,
            target_weights=cfg.effective_target_weight,
            extra_cost=extra_cost,
            **options,
        )

    def _bend(
        self, base_cp: FloatArray, change: FloatArray, delta: FloatArray, eps: FloatArray
    ) -> FloatArray:
        """``eps`` with its component normal to the start velocity re-solved with the bending
        cost of :attr:`PFPConfig.turn_weight` (weight by the start speed, interpolated in
        log-weight between the two nearest levels of :func:`_turn_maps`, and near rest
        blended with the unbent answer, :func:`turn_fade`: convex combinations of feasible
        answers, so the held start state and every hard row still hold)."""
        cfg = self.config
        n, h = cfg.degree, self._h0
        q = base_cp[0] + eps[: n + 1]
        v0 = (n / h) * (q[1] - q[0])
        speed = math.hypot(float(v0[0]), float(v0[1]))
        if speed <= 1e-9:  # at rest: no direction to bend from
            return eps
        normal = np.array([-v0[1], v0[0]]) / speed
        assert self._turn is not None
        weights, g_v, g_s, g_b = self._turn
        w = cfg.turn_weight / max(speed, cfg.turn_speed) ** 4
        x = math.log(weights[0] / w) / math.log(4.0)  # fractional level
        j = min(int(x), weights.size - 2)
        theta = min(max(x - j, 0.0), 1.0)
        fade = turn_fade(speed, cfg.turn_fade_speed)
        d_n = delta[1:] @ normal
        s_n = change @ normal
        b_n = base_cp[0] @ normal
        e_n = [g_v[i] @ d_n + g_s[i] @ s_n + g_b[i] @ b_n for i in (j, j + 1)]
        new_n = (1.0 - theta) * e_n[0] + theta * e_n[1]
        return eps + np.outer(fade * (new_n - eps @ normal), normal)

    def reset(self) -> None:
        """Forget the previous plan (the C² start begins afresh at the next cycle)."""
        self._previous = None
        self._previous_t = -np.inf

    def reference_trajectory(
        self, start_points: ArrayLike, start_velocity: ArrayLike | None = None
    ) -> PiecewiseBezier:
        """Bézier trajectory on the predicted points, on times relative to ``t_now``.

        The Fig. 3 layout (:meth:`PiecewiseBezier.through_points`). With
        ``config.start_velocity == "estimate"`` and a ``start_velocity``, the second control
        point of the first segment is moved so the curve starts with that velocity
        (``n (Q_1 − Q_0)/h_1 = v_0``); BTD repairs the joint it perturbs (the ``H`` terms).

        Parameters
        ----------
        start_points : array_like, shape (m, 2)
            ``S_j`` [m].
        start_velocity : array_like, shape (2,), optional
            Robot velocity estimate [m/s].
        """
        S = as_float_array(start_points, "start_points", shape=(self._m, 2))
        v0 = (
            None
            if start_velocity is None
            else as_float_array(start_velocity, "start_velocity", shape=(2,))
        )
        return self._reference(S, v0)

    def _linear_reference_map(self) -> FloatArray | None:
        """``through_points`` on fixed times as a matrix ``(k·(n+1), m)``, or ``None``.

        The layout's control points are fixed combinations of the points, the same for every
        coordinate, so probing ``through_points`` once with the ``m`` unit points (one per
        coordinate of an ``m``-dimensional probe) gives the map; a cycle then builds the
        reference with one small product instead of re-deriving the layout. A random probe
        checks the linearity; if it fails, the planner calls ``through_points`` every cycle.
        """
        m, deg = self._m, self.config.degree
        probe = PiecewiseBezier.through_points(np.eye(m), self._rel_times, degree=deg)
        ref_map = np.ascontiguousarray(probe.control_points.reshape(-1, m))
        S = np.random.default_rng(0).normal(size=(m, 2)) * 10.0
        direct = PiecewiseBezier.through_points(S, self._rel_times, degree=deg).control_points
        if not np.allclose(ref_map @ S, direct.reshape(-1, 2), rtol=1e-12, atol=1e-10):
            return None  # pragma: no cover - through_points is linear in the points
        return ref_map

    def _reference(self, S: FloatArray, v0: FloatArray | None) -> PiecewiseBezier:
        cfg = self.config
        if self._ref_map is None:  # pragma: no cover
            cp = np.array(
                PiecewiseBezier.through_points(S, self._rel_times, degree=cfg.degree).control_points
            )
        else:
            cp = (self._ref_map @ S).reshape(-1, cfg.degree + 1, 2)
        if v0 is not None and cfg.start_velocity == "estimate":
            cp[0, 1] = cp[0, 0] + v0 * (self._h0 / cfg.degree)
        return PiecewiseBezier(cp, self._breakpoints_rel, copy=False)

    def _start_state(
        self, t: float, robot: ObjectEstimate
    ) -> tuple[FloatArray | None, FloatArray, FloatArray | None]:
        """Start position (``None``: the estimate's), velocity and acceleration of the plan.

        With ``start_state="previous"`` and a usable previous plan: the estimate's position
        and the previous plan's velocity and acceleration at ``t``; otherwise the estimate
        (``None`` acceleration: the caller's default).
        """
        cfg = self.config
        prev = self._previous
        if cfg.start_state == "previous" and prev is not None:
            state = self._previous_state(t)
            if state is not None:
                v0, a0 = state
                x = robot.x
                if float(np.hypot(v0[0] - x[2], v0[1] - x[3])) <= cfg.start_velocity_tolerance:
                    return None, v0, a0
        return None, robot.x[2:], None

    def _previous_state(self, t: float) -> tuple[FloatArray, FloatArray] | None:
        """Velocity and acceleration of the previous plan at ``t`` (``None`` if out of range)."""
        prev = self._previous
        assert prev is not None
        bp = self._breakpoints_rel
        tau = t - self._previous_t
        if not (0.0 < tau <= bp[-1]):
            return None
        seg = min(bisect.bisect_right(self._breakpoints_list, tau) - 1, bp.size - 2)
        cache = self._derivative_rows
        rows = cache.get(seg)
        if rows is None:
            n = self.config.degree
            h = float(bp[seg + 1] - bp[seg])
            rows = (derivative_matrix(n, h, 1), derivative_matrix(n, h, 2), h)
            cache[seg] = rows
        d1, d2, h = rows
        u = (tau - bp[seg]) / h
        cp = prev.control_points[seg]  # (n+1, 2)
        n = self.config.degree
        v = bernstein_basis(n - 1, u) @ (d1 @ cp)
        a = bernstein_basis(n - 2, u) @ (d2 @ cp)
        return np.asarray(v).reshape(2), np.asarray(a).reshape(2)

    def _plan(self, c: _Cycle) -> Plan:
        if self._continuous:
            return self._plan_continuous(c)
        start, t, robot, X, P, radii, goal = c
        cfg = self.config
        pred = self.predictor
        obs_pos, obs_cov = self._predict_obstacles(X, P, radii)
        states, f_att = pred._robot_attractive(robot.x, goal)
        rob_cov = pred._covariances(robot.P[None], obstacle=False)[0]
        S = states[:, :2]
        reach = _reach(cfg.robot_radius, rob_cov, radii, obs_cov, cfg.k_sigma, obs_pos.shape[:2])
        f_rep = _repulsion(S, obs_pos, reach, cfg.firas)
        delta = self._W @ f_rep
        targets = S + delta
        reference = self._reference(S, states[0, 2:])
        trajectory = self._deform(t, reference, targets)
        instants = (delta, targets, f_rep, obs_pos)
        return self._make_plan(
            start, t, trajectory, S, rob_cov, obs_cov, f_att, instants, goal, radii
        )

    def _remember(self, t: float, trajectory: PiecewiseBezier) -> None:
        if self.config.start_state == "previous":
            self._previous = trajectory
            self._previous_t = t

    def _deform(self, t: float, reference: PiecewiseBezier, targets: FloatArray) -> PiecewiseBezier:
        """The deformed trajectory on absolute times (operator or the general path)."""
        cfg = self.config
        if self._use_operator:
            # the map does not depend on a time offset: deform on relative times, then shift
            cp = self.operator.deform_control_points(reference, targets)
            return PiecewiseBezier(cp, self._breakpoints_rel + t, copy=False)
        from ..solve import deform  # the general path (constraint plugins, QP backends)

        lay = self.operator.layout
        options: dict[str, Any] = {"pin_start": lay.pin_start}
        if self._continuous:
            options["target_weights"] = lay.target_weights
        options.update(self.deform_options)
        result = deform(
            reference.shifted(t),
            self._target_times_rel + t,
            targets,
            method=self.method,
            constraints=self.constraints,
            continuity=cfg.continuity,
            fix_end_velocity=True,
            **options,
        )
        return result.trajectory

    def _plan_continuous(self, c: _Cycle) -> Plan:
        """The cycle with the field evaluated along the whole trajectory (continuous time).

        The reference is the Fig. 3 curve on the predicted points ``S_j``; the targets are
        that curve at the grid nodes moved by the field's displacements; the start state
        (position, velocity and, for the C² start, acceleration) is an input of the operator
        (``hold_start``), so the reference itself is never edited and the smoothness cost
        acts on the deformation alone.
        """
        start, t, robot, X, P, radii, goal = c
        kernels = self._kernels or _fast.cycle_kernels(self._accel_mode)
        if kernels is not None:
            return self._continuous_compiled(kernels, c)
        self._kernels = None
        cfg = self.config
        pred = self.predictor
        grid, sub = self._grid, self._sub
        obs_grid, obs_cov_grid = pred.track(X, P, radii, grid)
        rob_cov_grid = pred.track(robot.x[None], robot.P[None], np.zeros(1), grid, obstacle=False)[
            1
        ][0]
        unc_rob = _uncertainty_radius(rob_cov_grid, cfg.k_sigma)
        unc_obs = _uncertainty_radius(obs_cov_grid, cfg.k_sigma)
        cap = cfg.field_uncertainty_cap
        if cap is not None:
            np.minimum(unc_rob, cap, out=unc_rob)
            np.minimum(unc_obs, cap, out=unc_obs)
        reach = cfg.robot_radius + radii[:, None] + unc_rob[None] + unc_obs
        states, f_att = pred._robot_attractive(robot.x, goal)
        S = states[:, :2]
        base_cp = (self._ref_map @ S).reshape(-1, cfg.degree + 1, 2)
        change = self._start_change(t, robot, base_cp, f_att[0] / cfg.robot_mass)
        base_grid = self._E_points @ S
        # ε = G_v Δ + G_s s (the operator's maps, applied directly: equal to op.apply)
        g_v, g_s = self._g_v, self._g_s
        eps_start = g_s @ change
        eps = eps_start
        points = base_grid + self._E @ eps
        delta = np.zeros_like(points)
        for _ in range(cfg.field_iterations):
            force = _repulsion(points, obs_grid, reach, cfg.firas, window=True)
            delta += self._node_gain * force  # zero at the start, which is held
            eps = g_v @ delta[1:] + eps_start
            points = base_grid + self._E @ eps
        at = slice(None, None, sub)
        disp = np.ascontiguousarray(delta[at])
        instants = (
            disp, S + disp, np.ascontiguousarray(force[at]), np.ascontiguousarray(obs_grid[:, at])
        )  # fmt: skip
        return self._finish_continuous(
            start, t, S, base_cp, base_grid, change, eps, delta, f_att,
            np.ascontiguousarray(rob_cov_grid[at]), np.ascontiguousarray(obs_cov_grid[:, at]),
            instants, goal, radii,
        )  # fmt: skip

    def _finish_continuous(
        self,
        start: float,
        t: float,
        S: FloatArray,
        base_cp: FloatArray,
        base_grid: FloatArray,
        change: FloatArray,
        eps: FloatArray,
        delta: FloatArray,
        f_att: FloatArray,
        rob_cov: FloatArray,
        obs_cov: FloatArray,
        instants: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
        goal: FloatArray,
        radii: FloatArray,
    ) -> Plan:
        """The end of a continuous cycle (both paths): the limits' re-solve, the trajectory,
        the state kept for the C² start and the :class:`Plan` (covariances at the instants;
        ``instants``: Δ, the targets, the last force and the obstacles at the instants)."""
        if not self._use_operator:  # limits: one compiled re-solve with the final targets
            new_cp = self._deform_general(base_cp, base_grid[1:] + delta[1:], change)
            if new_cp is not None:
                eps = (new_cp - base_cp).reshape(-1, 2)
        elif self._turn is not None:
            eps = self._bend(base_cp, change, delta, eps)
        cp = base_cp + eps.reshape(base_cp.shape)
        trajectory = PiecewiseBezier._trusted(cp, self._breakpoints_rel + t)
        self._remember(t, trajectory)
        return self._make_plan(
            start, t, trajectory, S, rob_cov, obs_cov, f_att, instants, goal, radii
        )

    def _python_finish(self) -> bool:
        """Whether :meth:`_finish_continuous` changes ``ε`` after the field iterations in a
        way the kernel does not (the limits' re-solve; the kernel has the bending cost): the
        compiled cycle then hands it the kernel's intermediate arrays instead of finishing
        in the kernel. A step added there must be added here or to the kernel too
        (``tests/test_pfp_fast.py`` compares both paths' plans)."""
        return not self._use_operator

    def _continuous_compiled(self, kernels: Any, c: _Cycle) -> Plan:
        """:meth:`_plan_continuous` through the compiled kernels (:mod:`btd_qp.pfp._fast`;
        tested equal to the numpy path to 1e-12 relative).

        One kernel call (:func:`btd_qp.pfp._kernels.btd_cycle`): the robot's prediction,
        the reference, the start state of :meth:`_start_state`, the field iterations and the
        new control points, with the per-planner constants packed once
        (:meth:`_compiled_constants`); the plan's arrays are the kernel's few outputs
        frozen, or views of them (nothing copied). As :meth:`_finish_continuous` after.
        """
        self._kernels = kernels
        start, t, robot, X, P, radii, goal = c
        consts = self._cycle_consts
        if consts is None or consts[0] is not self.predictor:
            consts = self._cycle_consts = self._compiled_constants(kernels)
        _, F, I, given_none, prev_none = consts
        g = _writable(goal)
        if given_none is None:  # the unsaturated prediction: numpy's closed-loop map
            states, f_att = self.predictor._robot_attractive(robot.x, g)
            given = np.concatenate([states, f_att], axis=1)
        else:
            given = given_none
        prev = self._previous
        python_finish = self._python_finish()
        pts, cp, obs_at, obs_cov, rob_cov, times, more = kernels.btd_cycle(
            F, I, _writable(X), _writable(P), _writable(radii), _read_only(robot.x),
            _read_only(robot.P), g, given, prev_none if prev is None else prev._control_points,
            t - self._previous_t, t, python_finish,
        )  # fmt: skip
        if python_finish:  # the shared finish, from the kernel's intermediate arrays
            S, f_att, disp, targets, f_rep = pts
            # views of the kernel's packed output: (K·2, (N+1)·2, (N+1)·2, (r+1)·2, rest)
            a = cp.size
            b = a + 2 * self._grid.size
            c = b + 2 * self._grid.size
            e = c + 2 * self._g_s.shape[1]
            base_cp = more[:a].reshape(cp.shape)
            base_grid, delta = more[a:b].reshape(-1, 2), more[b:c].reshape(-1, 2)
            change, eps = more[c:e].reshape(-1, 2), more[e:].reshape(-1, 2)
            return self._finish_continuous(
                start, t, S, base_cp, base_grid, change, eps, delta, f_att, rob_cov, obs_cov,
                (disp, targets, f_rep, obs_at), goal, radii,
            )  # fmt: skip
        for a in (pts, cp, obs_at, obs_cov, rob_cov, times):
            a.setflags(write=False)  # their views (the plan's arrays) are read-only too
        S, f_att, disp, targets, f_rep = pts
        m, k = self._m, cp.shape[0]
        trajectory = PiecewiseBezier._trusted(
            cp, times[m : m + k + 1], times[m + k + 1 : m + 2 * k + 1]
        )
        self._remember(t, trajectory)
        return self._frozen_plan(
            start, t, trajectory, times[:m], S, rob_cov, obs_cov, f_att, disp, targets, f_rep,
            obs_at, times[m + 2 * k + 1 :], _frozen(radii),
        )  # fmt: skip

    def _compiled_constants(self, kernels: Any) -> tuple[Any, ...]:
        """The compiled cycle's per-planner arguments (rebuilt when the room changes):
        the predictor they belong to, the packed constants
        (:func:`btd_qp.pfp._kernels.pack_cycle`), the stand-ins for the given prediction and
        for no previous plan."""
        cfg = self.config
        pred = self.predictor
        n, k = cfg.degree, self._breakpoints_rel.size - 1
        _, q_rob, q_obs = pred._grid(self._grid)
        room = pred.room
        saturated = cfg.max_attractive_force is not None or cfg.max_speed is not None
        bp = self._breakpoints_rel
        h = bp[1:] - bp[:-1]
        d1 = np.stack([derivative_matrix(n, float(h[s]), 1) for s in range(k)])
        d2 = np.stack([derivative_matrix(n, float(h[s]), 2) for s in range(k)])
        e_start, e_vals = _segment_rows(self._E, n + 1)  # pre-folded: Δ[1:] → the grid points
        arrays = {
            "room": _ROOM_NONE if room is None else room, "A": pred._A, "B": pred._B,
            "times": self._grid, "q_obs": q_obs, "q_rob": q_rob, "ref_map": self._ref_map,
            "breakpoints": bp, "d1": d1, "d2": d2, "e_points": self._E_points, "g_s": self._g_s,
            "e_vals": e_vals, "g_vt": self._g_v.T, "eg_t": (self._E @ self._g_v).T,
            "node_gain": self._node_gain[:, 0], "rel_times": self._rel_times, "e_start": e_start,
        }  # fmt: skip
        turn = self._turn  # the bending cost's levels, each map transposed (vector loops)
        L, K, r1 = (0 if turn is None else turn[0].size), self._g_s.shape[0], self._g_s.shape[1]
        arrays["turn_weights"] = np.zeros(0) if turn is None else turn[0]
        for name, maps, cols in (("turn_gv", 1, self._grid.size - 1), ("turn_gs", 2, r1),
                                 ("turn_gb", 3, n + 1)):  # fmt: skip
            arrays[name] = np.zeros((0, cols, K)) if turn is None else turn[maps].transpose(0, 2, 1)
        cap = cfg.field_uncertainty_cap
        scalars = {
            "robot_radius": cfg.robot_radius, "k_sigma": cfg.k_sigma,
            "cap": np.inf if cap is None else cap, "gain": cfg.repulsive_gain,
            "rho0": cfg.influence_distance, "fmax": cfg.max_repulsive_force,
            "mass": cfg.robot_mass, "k_p": cfg.attractive_gain, "k_v": cfg.damping_gain,
            "max_force": _or_none(cfg.max_attractive_force), "max_speed": _or_none(cfg.max_speed),
            "tolerance": cfg.start_velocity_tolerance, "h1": self._h0,
            "turn_weight": cfg.turn_weight, "turn_speed": cfg.turn_speed,
            "turn_fade_speed": cfg.turn_fade_speed,
        }  # fmt: skip
        ints = {
            "m": self._m, "N": self._grid.size, "k": k, "n": n, "r1": self._g_s.shape[1],
            "sub": self._sub, "iterations": cfg.field_iterations, "W": e_vals.shape[1],
            "has_room": room is not None, "predict": saturated, "levels": L,
        }  # fmt: skip
        F, I = kernels.pack_cycle(arrays, scalars, ints)
        prev_none = np.zeros((k, n + 1, 2))
        prev_none.setflags(write=False)  # as a plan's control points
        given_none = np.zeros((self._m, 6)) if saturated else None
        return pred, F, I, given_none, prev_none

    def _start_change(
        self, t: float, robot: ObjectEstimate, base_cp: FloatArray, a_att: FloatArray
    ) -> FloatArray:
        """Wanted start state minus the reference's, shape (r+1, 2) (``hold_start = r``)."""
        cfg = self.config
        n, h = cfg.degree, self._h0
        p0, v0, a0 = self._start_state(t, robot)
        wanted = [robot.x[:2] if p0 is None else p0, v0]
        if cfg.start_state == "previous":
            wanted.append(a_att if a0 is None else a0)
        r1 = len(wanted)
        q0, q1, q2 = base_cp[0, 0], base_cp[0, 1], base_cp[0, 2]
        own = [q0, (n / h) * (q1 - q0), (n * (n - 1) / (h * h)) * (q2 - 2.0 * q1 + q0)]
        return np.array(wanted) - np.array(own[:r1])

    def _deform_general(
        self, base_cp: FloatArray, targets: FloatArray, change: FloatArray
    ) -> FloatArray | None:
        """Continuous mode with constraint plugins: the compiled re-solve, or ``None``.

        :class:`~btd_qp.compiled.CompiledDeformation` holds the reference's own start state,
        so the wanted start state is written into the reference's first ``r + 1`` control
        points (``hold_start = r``): an exact start, with the smoothness cost measured from
        that reference. Returns the new control points (relative times), or ``None`` when
        the solver reports the constrained problem infeasible or fails (the caller then uses
        the unconstrained operator solution and counts it in :attr:`fallbacks`).
        """
        cp = _start_written(base_cp, change, self.config.degree, self._h0)
        # the cycle's own finite arrays on the fixed layout: no re-validation; the layout's
        # own (read-only) breakpoints, which the compiled re-solve then knows at once
        lay = self.compiled.layout
        reference = PiecewiseBezier._trusted(cp, lay.breakpoints, lay.durations)
        relaxed = None
        if self._keep_relaxed > 0:  # shortly after a relaxed cycle: the subset that held
            self._keep_relaxed -= 1
            relaxed = self.compiled.solve_relaxed(reference, targets, reuse=True)
        if relaxed is None:
            try:
                result = self.compiled.solve(reference, targets, diagnose=False)
                return np.array(result.trajectory.control_points)
            except (InfeasibleError, SolverFailedError, ConfigurationError):
                # infeasible limits, or a plugin that cannot be formed for this reference
                # (a curvature bound on a reference at rest): keep the limits that can hold
                relaxed = self.compiled.solve_relaxed(reference, targets)
                self._keep_relaxed = RETRY_ALL_LIMITS - 1
        if relaxed is None:  # none can: the unconstrained solution
            self.fallbacks += 1
            return None
        result, left_out = relaxed
        self.relaxed += 1
        for name in left_out:
            self.relaxed_plugins[name] = self.relaxed_plugins.get(name, 0) + 1
        return np.array(result.trajectory.control_points)


def turn_fade(speed: float, fade_speed: float) -> float:
    """Share of the bent answer at the start speed ``speed`` [m/s]: ``(|v₀| / v_f)⁴`` below
    ``v_f`` (:attr:`PFPConfig.turn_fade_speed`), ``1`` above (docs/pfp.md §5). To first
    order in a small share the blend is the answer at the weight share × w: from rest the
    weight rises as ``|v₀|⁴``, the mirror of its ``|v₀|⁻⁴`` fall above ``v_κ``.

    Curvature is a property of motion: near rest the start velocity is the first push out of
    rest or the velocity estimate's noise, and its normal no direction the robot is committed
    to. Bent against it at the full weight, a plan from rest could hardly head for a goal
    off that direction. The blend of the operator's and the bent answer is convex, so the
    held start state and every hard row still hold exactly.
    """
    if speed >= fade_speed:
        return 1.0
    r = speed / fade_speed
    return (r * r) * (r * r)


def _turn_maps(planner: BTDPFPPlanner) -> tuple[FloatArray, ...]:
    """The bending cost's solution maps at :data:`TURN_LEVELS` weights (continuous mode).

    Level ``j`` is the layout of :attr:`operator` with the extra cost
    ``w_j ∫_{seg 0} (p'')² dτ`` on one coordinate, ``w_j = w_κ / v_κ⁴ · 4^(−j)`` (the
    weight at the start speeds ``v_κ · 2^(j/2)``). The cost is on the whole trajectory
    ``p = Q + ε`` (reference ``Q`` plus deformation), so besides the responses to the
    field (``G_v``) and the start change (``G_s``) each level has the response ``G_b`` to
    the reference's first-segment control points: its linear term ``−2 w_j X Q``.
    Returns the weights ``(L,)`` and the stacked maps ``(L, N, N_nodes)``,
    ``(L, N, r+1)``, ``(L, N, n+1)``, read-only and kept per configuration (the layout
    depends on nothing else): 6 operators cost about 0.15 s.
    """
    cfg = planner.config
    cached = _TURN_CACHE.get(cfg)
    if cached is not None:
        return cached
    n = cfg.degree
    k = planner._breakpoints_rel.size - 1
    top_w = cfg.turn_weight / cfg.turn_speed**4
    weights = top_w * 4.0 ** -np.arange(TURN_LEVELS)
    gram = hodograph_gram(n, 2, planner._h0)  # ∫_0^{h_0} (p'')² dτ = Qᵀ X Q
    g_v, g_s, g_b = [], [], []
    for w in weights:
        blocks = np.zeros((k, n + 1, n + 1))
        blocks[0] = w * gram
        op = planner._continuous_operator(extra_cost=blocks)
        N = op.layout.n_control
        top = np.zeros((N, n + 1))
        top[: n + 1] = -2.0 * w * gram
        bottom = np.zeros((op.layout.n_rows, n + 1))
        g_b.append(op.kkt.solve_scaled(top, bottom)[:N])
        g_v.append(np.asarray(op.g_v))
        g_s.append(np.asarray(op.g_s))
    maps = (weights, np.stack(g_v), np.stack(g_s), np.stack(g_b))
    for arr in maps:
        arr.setflags(write=False)
    if len(_TURN_CACHE) >= 8:
        _TURN_CACHE.clear()
    _TURN_CACHE[cfg] = maps
    return maps


class PFPPlanner(_HorizonPlanner):
    """The original PFP: repulsive forces as inputs of the prediction, polyline path.

    The robot is predicted with ``u_j = (F_att,j + F_rep,j)/m`` where both forces are
    evaluated at the robot's own predicted position (the repulsion against the obstacles
    predicted for the same instant, radii grown by the uncertainties). The path is the
    degree-1 :class:`~btd_qp.PiecewiseBezier` through the predicted points.

    Parameters
    ----------
    config : PFPConfig, optional
        Planner parameters.

    Attributes
    ----------
    name : str
        ``"pfp"``.
    """

    name = "pfp"

    def _plan(self, c: _Cycle) -> Plan:
        start, t, robot, X, P, radii, goal = c
        cfg = self.config
        pred = self.predictor
        kernels = self._kernels or _fast.cycle_kernels(self._accel_mode)
        if kernels is not None:  # the same cycle compiled (docs/pfp.md §8)
            obs_pos, reach, obs_cov, rob_cov = self._track_compiled(
                kernels, robot, X, P, radii, self._rel_times, 1
            )
            states, f_att, f_rep = kernels.robot_prediction(
                _writable(robot.x), _writable(goal), pred._A, pred._B, self._m, cfg.robot_mass,
                cfg.attractive_gain, cfg.damping_gain, _or_none(cfg.max_attractive_force),
                _or_none(cfg.max_speed), obs_pos, reach, np.zeros(self._m), cfg.repulsive_gain,
                cfg.influence_distance, cfg.max_repulsive_force, True,
            )  # fmt: skip
        else:
            obs_pos, obs_cov = self._predict_obstacles(X, P, radii)
            rob_cov = pred._covariances(robot.P[None], obstacle=False)[0]
            sigma = _uncertainty_radius(rob_cov, cfg.k_sigma)
            reach = _reach(cfg.robot_radius, None, radii, obs_cov, cfg.k_sigma, obs_pos.shape[:2])
            states, f_att, f_rep = pred._robot_with_repulsion(
                robot.x, goal, robot_sigma=sigma, obs_pos=obs_pos, obs_reach=reach
            )
        S = np.ascontiguousarray(states[:, :2])
        # the polyline through the points (through_points(S, times, degree=1), unchecked)
        trajectory = PiecewiseBezier._trusted(
            np.stack([S[:-1], S[1:]], axis=1), self._rel_times + t
        )
        instants = (np.zeros_like(S), S.copy(), f_rep, obs_pos)
        return self._make_plan(
            start, t, trajectory, S, rob_cov, obs_cov, f_att, instants, goal, radii
        )
