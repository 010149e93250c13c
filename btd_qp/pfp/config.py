"""All parameters of the PFP and BTD-PFP planners in one frozen dataclass.

The paper (section IV) defers the potentials to its reference [25], which is not available;
the forms and gains here are the standard ones documented in ``docs/pfp.md``:

* attractive, PD-like: ``F_att = −k_p (p − g) − k_v v`` [N];
* repulsive, FIRAS (Khatib 1986): ``F_rep = η (1/ρ − 1/ρ₀) ρ⁻² û`` [N] for ``ρ ≤ ρ₀``;
* forces become accelerations through the particle mass ``m`` (``a = F/m``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from functools import cached_property
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import positive
from ..exceptions import ConfigurationError, InvalidInputError
from .fields import FirasParameters
from .kalman import MultiRateKalmanFilter, check_covariance
from .model import ParticleModel, particle_model, white_noise_acceleration

__all__ = ["Matrix", "PFPConfig"]

#: A covariance given explicitly: nested sequence of floats (stored as nested tuples).
Matrix = Sequence[Sequence[float]] | NDArray[np.float64]

# Relative tolerance when checking that the horizon is a whole number of periods.
_MULTIPLE_RTOL = 1e-9


def _as_matrix_tuple(value: ArrayLike) -> tuple[tuple[float, ...], ...]:
    arr = np.asarray(value, dtype=np.float64)
    return tuple(tuple(float(v) for v in row) for row in arr)


@dataclass(frozen=True)
class PFPConfig:
    """Parameters of the Potential Field Projection planners (paper sections IV–V), SI units.

    Parameters
    ----------
    period : float
        Control / estimation / prediction period ``T`` [s] (paper: 2 s).
    horizon : float
        Prediction horizon ``T_h`` [s], a whole multiple of ``period`` (paper: 14 s). The
        planners predict ``horizon/period + 1`` points at ``t_now + j T``, ``j = 0 … T_h/T``.
    robot_mass : float
        Mass ``m`` [kg] of the particle model that turns forces into accelerations.
    robot_radius : float
        Radius of the robot's disc [m], ≥ 0.
    attractive_gain : float
        Proportional gain ``k_p`` [N/m] of the attractive force ``−k_p (p − g) − k_v v``.
    damping_gain : float
        Velocity gain ``k_v`` [N·s/m] of the attractive force.
    max_attractive_force : float or None
        Saturation of ``|F_att|`` [N] (the direction is kept); ``None`` disables it. With no
        saturation the attractive prediction is linear and its stability is checked here: a
        spectral radius of the closed loop above 1 is rejected (exactly 1, e.g. ``k_p = 0``,
        is allowed: no attraction, constant-velocity prediction when also ``k_v = 0``).
    max_speed : float or None
        Speed limit ``v_max`` [m/s] of Khatib's velocity-limited attraction
        ``F_att = −k_v (v − ν v_d)``, ``v_d = (k_p/k_v)(g − p)``, ``ν = min(1, v_max/|v_d|)``
        (Khatib 1986); ``None``: the plain PD form. Needs ``damping_gain > 0``.
    repulsive_gain : float
        FIRAS gain ``η`` [N·m³].
    influence_distance : float
        FIRAS influence distance ``ρ₀`` [m]: no repulsion at clearances beyond it.
    max_repulsive_force : float
        Saturation of the repulsive force of one obstacle [N]. FIRAS grows like ``ρ⁻³`` as the
        clearance ``ρ → 0`` and is undefined for overlapping discs (``ρ ≤ 0``); the magnitude
        is capped here, which is the same as using the clearance ``max(ρ, ρ_sat)`` with
        ``η (1/ρ_sat − 1/ρ₀) ρ_sat⁻² = max_repulsive_force``.
    k_sigma : float
        Number of standard deviations of the position uncertainty added to each radius:
        ``r_eff = r + k_sigma·sqrt(λ_max(P_pos))`` (paper: "uncertainties … are considered
        restricted areas").
    robot_process_noise : float or (4, 4) matrix
        Scalar: spectral density ``q`` [m²/s³] of a white-noise acceleration (see
        :func:`~btd_qp.pfp.model.white_noise_acceleration`); matrix: ``Q`` itself, symmetric
        positive definite, in state units.
    obstacle_process_noise : float or (4, 4) matrix
        The same for every obstacle (they manoeuvre unpredictably: larger by default).
    measurement_noise : float or (2, 2) matrix
        Scalar: standard deviation ``σ`` [m] of a position measurement, ``R = σ² I``; matrix:
        ``R`` [m²] itself, symmetric positive definite.
    displacement : {"period", "accumulated"}
        How a repulsive force becomes the displacement of a target point (see
        :func:`~btd_qp.pfp.fields.displacement_matrix`): ``"period"`` (default) the
        displacement ``½ (F_j/m) T²`` of a constant acceleration over one period, applied at
        the instant of the force; ``"accumulated"`` the particle model driven by all earlier
        forces. Either way the current position is pinned (``Δ_0 = 0``).
    start_velocity : {"estimate", "polyline"}
        Start velocity of the Bézier trajectory built on the predicted points. ``"estimate"``
        (default) uses the robot's estimated velocity, so consecutive plans join without a
        velocity jump; ``"polyline"`` is the paper's Fig. 3 layout, ``(S_1 − S_0)/T``. BTD keeps
        the start velocity either way (eq. 8).
    degree : int
        Degree ``n`` ≥ 2 of the Bézier segments of BTD (paper: 2).
    continuity : {"time", "parametric"}
        Joint continuity passed to :class:`btd_qp.DeformationOperator`: ``"time"`` (C1 in
        time, default) or ``"parametric"`` (the paper's literal H₁, docs/design.md, fact 2).
    field_evaluation : {"points", "continuous"}
        Where BTD-PFP evaluates the repulsive field. ``"points"`` (default, the paper): at the
        predicted points ``S_j`` against the obstacles predicted for the same instants, one
        hard target per instant. ``"continuous"``: along the whole trajectory on a grid of
        step :attr:`field_step`, each node taking the smallest clearance of its window in
        continuous time (:func:`~btd_qp.pfp.fields.window_clearance`), one soft target per
        node (weight :attr:`target_weight`). *Beyond the paper* (docs/pfp.md §4).
    field_step : float or None
        Grid step [s] of the continuous field; ``None``: the largest step ≤ 0.25 s that
        divides the period. Must divide the period.
    field_iterations : int
        ``≥ 1``. With more than one, the field is evaluated again along the deformed
        trajectory and its displacements are added (a fixed-point / gradient step on the
        repulsive potential), so that a path pushed into another obstacle's field (or a
        wall's) is pushed again. Continuous mode only.
    target_weight : float or None
        Weight ``w`` [1/s] of the soft targets of the continuous mode (``w‖S(τ_i) − T_i‖²``
        in the cost); ``None``: 10. Ignored in ``"points"`` mode (hard targets).
    displacement_time : float or None
        Time ``T_d`` [s] in the displacement ``½ (F/m) T_d²`` of a force; ``None``: the period
        (the paper). Lets the continuous mode keep its displacements whatever the period.
    start_state : {"estimate", "previous"}
        ``"estimate"`` (default): the trajectory starts with the estimated position and the
        start velocity of :attr:`start_velocity`. ``"previous"``: a C² start — the velocity
        and acceleration at ``t_now`` are those of the previous plan at ``t_now`` (the
        position is the estimate's), so the executed motion, which follows the plan's
        displacements, has continuous velocity and acceleration across cycles and cannot
        hook. Without a previous plan, when time went backwards, or when the previous plan's
        velocity differs from the estimate by more than :attr:`start_velocity_tolerance`
        (e.g. after the robot was held back by a speed limit), the estimated velocity and the
        attractive acceleration are used. Continuous mode only.
    smoothness_order, smoothness_weight : int, float
        ``w_s ∫‖Δ^(r)(t)‖² dt`` added to the cost (``btd_qp.SmoothnessCost``), ``r ≥ 1``;
        weight ``0`` (default) disables it.
    pin_end : bool
        Keep the reference's end position (continuous mode).
    start_velocity_tolerance : float
        [m/s], see :attr:`start_state`. Above the speed-limit shortfall of a robot that the
        loop held back (default 2 m/s: a 0.5 m/s tolerance reset the C² start in 2 of 14
        simulations whose 2 m/s limit clipped an avoidance).
    field_uncertainty_cap : float or None
        Largest k-σ uncertainty radius [m] the continuous field grows a disc by (robot and
        obstacle, each); ``None`` (default): no cap. A rebound detected by the obstacle
        filter inflates its velocity variance (1 m/s), and the k-σ circle of the far
        predictions then covers much of the room (16 m at 8 s): a full-strength push from a
        prediction that says nothing about where the obstacle goes. Continuous mode only.
    turn_weight : float
        Weight ``w_κ`` [m⁴] of a speed-aware bending cost on the plan's first segment,
        ``w(|v₀|) · ∫ (n̂·p''(τ))² dτ``, with ``v₀`` the start velocity, ``n̂`` its unit
        normal and ``p`` the whole planned trajectory (reference plus deformation),
        ``w = w_κ / max(|v₀|, v_κ)⁴``: while the speed stays near ``|v₀| ≥ v_κ`` this is
        ``w_κ ∫ κ² dτ``, the squared curvature ``κ = |a_n| / v²``. Below
        ``turn_fade_speed`` the bent answer's share fades to zero at rest, where the start
        velocity's normal is no direction the robot is committed to. ``0`` (default)
        disables it. Continuous mode without constraint plugins (docs/pfp.md §5).
    turn_speed : float
        ``v_κ`` [m/s], the speed below which the bending weight stops growing (default 0.5).
    turn_fade_speed : float
        ``v_f`` [m/s], ``0 < v_f ≤ v_κ``: below it the bending cost's answer is blended
        with the unbent one with the share ``(|v₀| / v_f)⁴`` (default 0.05, a tenth of
        ``v_κ``; docs/pfp.md §5).

    Raises
    ------
    ConfigurationError
        On any invalid value; the message names the parameter and what is expected.

    Examples
    --------
    >>> cfg = PFPConfig()
    >>> cfg.num_points, cfg.steps
    (8, 7)
    """

    period: float = 2.0
    horizon: float = 14.0
    robot_mass: float = 1.0
    robot_radius: float = 0.3
    attractive_gain: float = 0.05
    damping_gain: float = 0.4
    max_attractive_force: float | None = None
    max_speed: float | None = None
    repulsive_gain: float = 0.25
    influence_distance: float = 2.0
    max_repulsive_force: float = 0.5
    k_sigma: float = 2.0
    robot_process_noise: float | Matrix = 1e-4
    obstacle_process_noise: float | Matrix = 1e-3
    measurement_noise: float | Matrix = 0.05
    displacement: Literal["period", "accumulated"] = "period"
    start_velocity: Literal["estimate", "polyline"] = "estimate"
    degree: int = 2
    continuity: Literal["time", "parametric"] = "time"
    field_evaluation: Literal["points", "continuous"] = "points"
    field_step: float | None = None
    field_iterations: int = 1
    target_weight: float | None = None
    displacement_time: float | None = None
    start_state: Literal["estimate", "previous"] = "estimate"
    smoothness_order: int = 3
    smoothness_weight: float = 0.0
    pin_end: bool = False
    start_velocity_tolerance: float = 2.0
    field_uncertainty_cap: float | None = None
    turn_weight: float = 0.0
    turn_speed: float = 0.5
    turn_fade_speed: float = 0.05

    # ------------------------------------------------------------------ validation
    def __post_init__(self) -> None:
        self._positive("period")
        self._positive("horizon")
        self._positive("robot_mass")
        self._positive("robot_radius", allow_zero=True)
        self._positive("attractive_gain", allow_zero=True)
        self._positive("damping_gain", allow_zero=True)
        if self.max_attractive_force is not None:
            self._positive("max_attractive_force")
        if self.max_speed is not None:
            self._positive("max_speed")
            if self.damping_gain == 0.0:
                raise ConfigurationError(
                    "max_speed needs damping_gain > 0 (the velocity-limited attraction tracks "
                    "the desired velocity with the damping gain)"
                )
        self._positive("repulsive_gain", allow_zero=True)
        self._positive("influence_distance")
        self._positive("max_repulsive_force")
        self._positive("k_sigma", allow_zero=True)

        ratio = self.horizon / self.period
        steps = round(ratio)
        if steps < 1 or abs(ratio - steps) > _MULTIPLE_RTOL * max(1.0, ratio):
            raise ConfigurationError(
                f"horizon ({self.horizon!r} s) must be a whole multiple (>= 1) of period "
                f"({self.period!r} s); got horizon/period = {ratio:.6g}. E.g. period=2.0, "
                f"horizon=14.0 gives the paper's 8 predicted points"
            )

        self._noise("robot_process_noise", 4)
        self._noise("obstacle_process_noise", 4)
        self._noise("measurement_noise", 2)

        if self.displacement not in ("period", "accumulated"):
            raise ConfigurationError(
                f"displacement must be 'period' or 'accumulated', got {self.displacement!r}"
            )
        if self.start_velocity not in ("estimate", "polyline"):
            raise ConfigurationError(
                f"start_velocity must be 'estimate' or 'polyline', got {self.start_velocity!r}"
            )
        if isinstance(self.degree, bool) or not isinstance(self.degree, (int, np.integer)):
            raise ConfigurationError(f"degree must be an integer >= 2, got {self.degree!r}")
        if self.degree < 2:
            raise ConfigurationError(
                f"degree must be >= 2 (BTD on the Fig. 3 layout needs quadratic or higher "
                f"segments), got {self.degree!r}"
            )
        object.__setattr__(self, "degree", int(self.degree))
        if self.continuity not in ("time", "parametric"):
            raise ConfigurationError(
                f"continuity must be 'time' (C1 in time, the default) or 'parametric' (the "
                f"paper's literal H₁, docs/design.md, fact 2), got {self.continuity!r}"
            )

        self._continuous_options()

        if self.max_attractive_force is None and self.max_speed is None:
            rho = self.attractive_spectral_radius()
            if rho > 1.0 + 1e-12:
                raise ConfigurationError(
                    f"the attractive prediction diverges: spectral radius {rho:.4g} >= 1 for "
                    f"attractive_gain={self.attractive_gain}, damping_gain={self.damping_gain}, "
                    f"robot_mass={self.robot_mass}, period={self.period}. Reduce the gains "
                    f"(k_p T²/m and k_v T/m must be small enough) or increase robot_mass"
                )

    def _continuous_options(self) -> None:
        if self.field_evaluation not in ("points", "continuous"):
            raise ConfigurationError(
                f"field_evaluation must be 'points' (the paper) or 'continuous', got "
                f"{self.field_evaluation!r}"
            )
        if self.start_state not in ("estimate", "previous"):
            raise ConfigurationError(
                f"start_state must be 'estimate' or 'previous' (C² start), got {self.start_state!r}"
            )
        for name, low in (("field_iterations", 1), ("smoothness_order", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise ConfigurationError(f"{name} must be an integer >= {low}, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in ("field_step", "target_weight", "displacement_time", "field_uncertainty_cap"):
            if getattr(self, name) is not None:
                self._positive(name)
        self._positive("smoothness_weight", allow_zero=True)
        self._positive("turn_weight", allow_zero=True)
        self._positive("turn_speed")
        self._positive("turn_fade_speed")
        if self.turn_fade_speed > self.turn_speed:
            raise ConfigurationError(
                f"turn_fade_speed must not exceed turn_speed ({self.turn_speed} m/s), "
                f"got {self.turn_fade_speed} m/s"
            )
        self._positive("start_velocity_tolerance")
        object.__setattr__(self, "pin_end", bool(self.pin_end))
        if self.field_step is not None:
            ratio = self.period / self.field_step
            sub = round(ratio)
            if sub < 1 or abs(ratio - sub) > _MULTIPLE_RTOL * max(1.0, ratio):
                raise ConfigurationError(
                    f"field_step ({self.field_step!r} s) must divide period ({self.period!r} s)"
                )

    def _positive(self, name: str, *, allow_zero: bool = False) -> None:
        value = getattr(self, name)
        if isinstance(value, bool):
            raise ConfigurationError(f"{name} must be a number, got {value!r}")
        try:
            v = positive(value, name, allow_zero=allow_zero)
        except InvalidInputError as exc:
            raise ConfigurationError(str(exc)) from exc
        object.__setattr__(self, name, v)

    def _noise(self, name: str, size: int) -> None:
        value = getattr(self, name)
        if np.ndim(value) == 0:
            self._positive(name)
            return
        try:
            M = check_covariance(value, name, size, definite=True)
        except InvalidInputError as exc:
            raise ConfigurationError(
                f"{exc} (give a scalar noise level or a symmetric positive definite "
                f"{size}×{size} matrix)"
            ) from exc
        object.__setattr__(self, name, _as_matrix_tuple(M))

    # ------------------------------------------------------------------ derived values
    @property
    def steps(self) -> int:
        """Number of prediction periods ``T_h / T`` (paper: 7)."""
        return round(self.horizon / self.period)

    @property
    def num_points(self) -> int:
        """Number of predicted points ``m = T_h / T + 1`` (paper: 8)."""
        return self.steps + 1

    def relative_times(self) -> NDArray[np.float64]:
        """Predicted instants relative to ``t_now``, ``j T`` for ``j = 0 … m−1``, shape (m,) [s]."""
        return np.arange(self.num_points) * self.period

    @property
    def field_substeps(self) -> int:
        """Grid nodes of the continuous field per period."""
        if self.field_step is None:
            return max(1, math.ceil(self.period / 0.25 - 1e-9))
        return round(self.period / self.field_step)

    def field_times(self) -> NDArray[np.float64]:
        """Grid of the continuous field relative to ``t_now``, shape (steps·sub + 1,) [s]."""
        sub = self.field_substeps
        return np.arange(self.steps * sub + 1) * (self.period / sub)

    @cached_property
    def firas(self) -> FirasParameters:
        """:attr:`repulsive_gain`, :attr:`influence_distance` and :attr:`max_repulsive_force`
        as one :class:`~btd_qp.pfp.FirasParameters` (built once per configuration)."""
        return FirasParameters(
            self.repulsive_gain, self.influence_distance, self.max_repulsive_force
        )

    @property
    def effective_target_weight(self) -> float:
        """:attr:`target_weight`, or its default 10 [1/s]."""
        return 10.0 if self.target_weight is None else float(self.target_weight)

    @property
    def effective_displacement_time(self) -> float:
        """:attr:`displacement_time`, or the period [s]."""
        return self.period if self.displacement_time is None else float(self.displacement_time)

    def model(self) -> ParticleModel:
        """The particle model ``(A, B, C)`` of eq. (13) for :attr:`period`."""
        return particle_model(self.period)

    def robot_process_covariance(self) -> NDArray[np.float64]:
        """Process-noise covariance ``Q`` of the robot, shape (4, 4)."""
        return self._process(self.robot_process_noise)

    def obstacle_process_covariance(self) -> NDArray[np.float64]:
        """Process-noise covariance ``Q`` of every obstacle, shape (4, 4)."""
        return self._process(self.obstacle_process_noise)

    def measurement_covariance(self) -> NDArray[np.float64]:
        """Measurement-noise covariance ``R`` [m²], shape (2, 2)."""
        value = self.measurement_noise
        if np.ndim(value) == 0:
            return float(value) ** 2 * np.eye(2)  # type: ignore[arg-type]
        return np.array(value, dtype=np.float64)

    def _process(self, value: float | Matrix) -> NDArray[np.float64]:
        if np.ndim(value) == 0:
            return np.array(white_noise_acceleration(self.period, float(value)))  # type: ignore[arg-type]
        return np.array(value, dtype=np.float64)

    def attractive_closed_loop(self) -> NDArray[np.float64]:
        """Closed-loop transition of the unsaturated attractive prediction, shape (4, 4).

        With ``u = (−k_p (p − g) − k_v v)/m`` the error ``[p − g, v]`` evolves as
        ``e_{j+1} = (A − B K) e_j`` with ``K = [k_p I, k_v I]/m`` (eqs. 13, 15).
        """
        A, B, _ = self.model()
        K = np.hstack([self.attractive_gain * np.eye(2), self.damping_gain * np.eye(2)])
        return A - B @ K / self.robot_mass

    def attractive_spectral_radius(self) -> float:
        """Spectral radius of :meth:`attractive_closed_loop`; < 1 means convergence to the goal."""
        return float(np.max(np.abs(np.linalg.eigvals(self.attractive_closed_loop()))))

    def make_filter(
        self, x0: ArrayLike, P0: ArrayLike, *, obstacle: bool = False
    ) -> MultiRateKalmanFilter:
        """A :class:`MultiRateKalmanFilter` with this configuration's model and noises.

        Parameters
        ----------
        x0 : array_like, shape (4,)
            Initial state ``[x, y, vx, vy]`` [m, m, m/s, m/s].
        P0 : array_like, shape (4, 4)
            Initial covariance.
        obstacle : bool
            Use :attr:`obstacle_process_noise` instead of :attr:`robot_process_noise`.
        """
        A, B, C = self.model()
        Q = self.obstacle_process_covariance() if obstacle else self.robot_process_covariance()
        return MultiRateKalmanFilter(A, B, C, Q, self.measurement_covariance(), x0, P0)

    def as_dict(self) -> dict[str, object]:
        """Field name → value (matrices as nested tuples), e.g. for logging a run."""
        return {f.name: getattr(self, f.name) for f in fields(self)}
