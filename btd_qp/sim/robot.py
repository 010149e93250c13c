"""A wheeled (unicycle / differential-drive) robot and the controller that makes it track a plan.

The planners of :mod:`btd_qp.pfp` plan for a particle: a time-parametrised path
``r(t) = (x_r(t), y_r(t))`` (a :class:`~btd_qp.PiecewiseBezier`). A differential-drive robot
cannot move sideways; its pose ``q = (x, y, θ)`` [m, m, rad] obeys the unicycle kinematics::

    ẋ = v cos θ,   ẏ = v sin θ,   θ̇ = ω

with the forward speed ``v`` [m/s] and the turn rate ``ω`` [rad/s] as inputs, both limited.
This module gives

* :func:`unicycle_step` — the exact solution of these equations over a step with ``v`` and
  ``ω`` held constant (an arc of a circle, or a straight segment when ``ω = 0``);
* :class:`Unicycle` — the robot: a pose, the speed, turn-rate and (optional) acceleration
  limits, and :meth:`Unicycle.apply`, which saturates a command and integrates it exactly;
* :func:`reference_states` — the flat outputs of the unicycle: from the reference's first
  and second derivatives the reference heading ``θ_r = atan2(ẏ_r, ẋ_r)``, speed
  ``v_r = ‖ṙ‖`` and turn rate ``ω_r = (ẋ_r ÿ_r − ẏ_r ẍ_r) / v_r²`` (the unicycle is
  differentially flat with the position as flat output; e.g. De Luca, Oriolo & Vendittelli,
  "Control of wheeled mobile robots: an experimental overview", in *RAMSETE*, LNCIS 270,
  Springer 2001, §3);
* :class:`UnicycleTracker` — a tracking law of the Kanayama type (Kanayama, Kimura,
  Miyazaki & Noguchi, "A stable tracking control method for an autonomous mobile robot",
  Proc. IEEE ICRA 1990, pp. 384–389): with the error expressed in the robot's frame,
  ``(e_x, e_y) = R(θ)ᵀ (r − p)``, ``e_θ = θ_r − θ`` wrapped to ``(−π, π]``::

      v = v_r cos e_θ + k_x e_x
      ω = ω_r + k_y v_r (sin e_θ / e_θ) e_y + k_θ e_θ

  i.e. the flatness feed-forward ``(v_r, ω_r)`` plus feedback. This is the nonlinear
  controller of De Luca, Oriolo & Vendittelli (2001, §4.2.2): along the closed loop the
  Lyapunov function ``V = k_y (e_x² + e_y²)/2 + e_θ²/2`` has ``V̇ = −k_x k_y e_x² − k_θ e_θ²``
  for any positive gains while nothing saturates; if ``V(0) < π²/2``, ``|e_θ|`` stays below π
  and ``e_x, e_θ → 0`` (and ``e_y → 0`` for a reference that keeps moving, by Barbalat's
  lemma). It differs from Kanayama et al.'s law
  ``ω = ω_r + v_r (k_y e_y + k_θ sin e_θ)`` in the heading term, which here does not vanish
  with ``v_r`` and grows with ``e_θ`` rather than ``sin e_θ``: a robot facing away from a
  reference that leaves from rest (every departure towards the next goal) turns round (the
  discontinuity of the wrapped error at ``±π`` repels: ``ω = k_θ e_θ`` turns away from it
  on both sides), where Kanayama's law has an equilibrium at ``e_θ = π`` and drives backwards with a
  destabilising lateral feedback (seen in the simulation before the change: the robot
  reversed and weaved after goal 1);
* :func:`track` — the closed loop (controller at a fixed rate, command held in between,
  exact integration) on a given reference, for use outside btd-qp's simulation;
* :class:`OmniDrive`, :class:`UnicycleDrive` and :func:`make_drive` — how the simulation
  (:func:`btd_qp.sim.simulate`) executes one control period of a plan with either robot.

Executing a plan (the simulation)
---------------------------------
Every plan starts where the robot's *estimate* is, and a real robot's tracker runs on that
estimate dead-reckoned with its odometry. Both robots therefore follow the plan's
*displacement* from the planning instant: the reference of period ``[t_k, t_k + dt]`` is
``r̃(t) = r(t) − r(t_k) + p(t_k)`` with ``p`` the true position, so an estimation error never
teleports the true robot. The omnidirectional robot moves straight by ``r(t_k + dt) − r(t_k)``
(scaled down to its speed limit); the unicycle runs :class:`UnicycleTracker` ``substeps``
times per period on ``r̃`` with its true heading, each command held and integrated exactly.
The tracking error of a period is ``‖p(t_k + dt) − r̃(t_k + dt)‖``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import as_float_array
from ..bernstein import bernstein_basis
from ..exceptions import ConfigurationError, InvalidInputError
from ..trajectory import PiecewiseBezier

__all__ = [
    "ROBOT_KINDS",
    "OmniDrive",
    "PeriodMotion",
    "TrackerGains",
    "TrackingRun",
    "Unicycle",
    "UnicycleDrive",
    "UnicycleLimits",
    "UnicycleModel",
    "UnicycleTracker",
    "make_drive",
    "reference_states",
    "track",
    "unicycle_step",
    "wrap_angle",
]

FloatArray = NDArray[np.float64]

#: Robots the simulation can drive: the holonomic particle and the unicycle.
ROBOT_KINDS = ("omni", "unicycle")


def wrap_angle(angle: float) -> float:
    """``angle`` [rad] wrapped to ``(−π, π]``."""
    a = math.fmod(angle + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def _finite(value: float, name: str, *, positive: bool = False, nonneg: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ConfigurationError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(v) or (positive and v <= 0) or (nonneg and v < 0):
        want = "positive" if positive else "non-negative" if nonneg else "finite"
        raise ConfigurationError(f"{name} must be a finite {want} number, got {value!r}")
    return v


def _pose(pose: ArrayLike, name: str = "pose") -> FloatArray:
    return as_float_array(pose, name, shape=(3,))


def _step(x: float, y: float, th: float, v: float, w: float, h: float) -> tuple[float, ...]:
    """Exact unicycle motion over ``h`` with constant ``v, ω`` (floats, no checks)."""
    half = 0.5 * w * h
    # chord length v h sinc(ωh/2), along the mean heading θ + ωh/2: exact, and stable as ω → 0
    chord = v * h * (math.sin(half) / half if abs(half) > 1e-8 else 1.0 - half * half / 6.0)
    mid = th + half
    return x + chord * math.cos(mid), y + chord * math.sin(mid), th + w * h


def unicycle_step(pose: ArrayLike, v: float, omega: float, dt: float) -> FloatArray:
    """Exact pose after ``dt`` seconds at constant speed and turn rate.

    With ``v`` and ``ω`` constant the robot drives along an arc of radius ``v/ω``; its chord
    has length ``v dt sinc(ω dt / 2)`` and the direction of the mean heading ``θ + ω dt/2``,
    which is exact for every ``ω`` and numerically stable as ``ω → 0`` (a straight segment).

    Parameters
    ----------
    pose : array_like, shape (3,)
        ``(x, y, θ)`` [m, m, rad].
    v : float
        Forward speed [m/s] (negative: reversing).
    omega : float
        Turn rate [rad/s].
    dt : float
        Duration [s], ``>= 0``.

    Returns
    -------
    ndarray, shape (3,)
        The new pose; θ is not wrapped (it is continuous in time).

    Raises
    ------
    InvalidInputError
        NaN/inf inputs, a wrong pose shape or a negative ``dt``.
    """
    q = _pose(pose)
    vals = as_float_array([v, omega, dt], "(v, omega, dt)", shape=(3,))
    if vals[2] < 0:
        raise InvalidInputError(f"dt must be >= 0, got {dt!r}")
    return np.array(_step(q[0], q[1], q[2], vals[0], vals[1], vals[2]))


@dataclass(frozen=True)
class UnicycleLimits:
    """Actuation limits of a differential-drive robot.

    Parameters
    ----------
    max_speed : float
        ``|v| <= max_speed`` [m/s]; default 2 m/s, the omnidirectional robot's limit.
    max_turn_rate : float
        ``|ω| <= max_turn_rate`` [rad/s]; default 3 rad/s (a turn on the spot in about 1 s).
    max_acceleration : float or None
        ``|v_k − v_{k−1}| <= max_acceleration · h`` between consecutive held commands
        [m/s²]; ``None``: unlimited. Default 5 m/s², above the planners' largest commanded
        acceleration (``max_attractive_force + max_repulsive_force`` = 4.8 N on 1 kg in the
        simulation's settings), so the limit bounds the feedback, not a feasible plan.
    max_angular_acceleration : float or None
        ``|ω_k − ω_{k−1}| <= max_angular_acceleration · h`` [rad/s²]; default 20 rad/s²
        (from rest to the full turn rate in 0.15 s); ``None``: unlimited.
    """

    max_speed: float = 2.0
    max_turn_rate: float = 3.0
    max_acceleration: float | None = 5.0
    max_angular_acceleration: float | None = 20.0

    def __post_init__(self) -> None:
        _finite(self.max_speed, "max_speed", positive=True)
        _finite(self.max_turn_rate, "max_turn_rate", positive=True)
        for name in ("max_acceleration", "max_angular_acceleration"):
            value = getattr(self, name)
            if value is not None:
                _finite(value, name, positive=True)


class Unicycle:
    """A differential-drive robot: pose, limits, exact integration of held commands.

    Parameters
    ----------
    pose : array_like, shape (3,)
        Initial ``(x, y, θ)`` [m, m, rad].
    limits : UnicycleLimits, optional
        Speed, turn-rate and acceleration limits.
    speed, turn_rate : float
        Initial ``v`` [m/s] and ``ω`` [rad/s] (the reference of the acceleration limits);
        default at rest.

    Attributes
    ----------
    pose : ndarray, shape (3,)
        Current pose (θ continuous, not wrapped).
    speed, turn_rate : float
        The command applied during the last step (after saturation).
    time : float
        Integrated time [s].
    """

    def __init__(
        self,
        pose: ArrayLike,
        limits: UnicycleLimits | None = None,
        *,
        speed: float = 0.0,
        turn_rate: float = 0.0,
    ) -> None:
        self.limits = limits if limits is not None else UnicycleLimits()
        if not isinstance(self.limits, UnicycleLimits):
            raise ConfigurationError(
                f"limits must be a UnicycleLimits, got {type(self.limits).__name__}"
            )
        self.pose = _pose(pose).copy()
        self.speed = _finite(speed, "speed")
        self.turn_rate = _finite(turn_rate, "turn_rate")
        self.time = 0.0

    @property
    def position(self) -> FloatArray:
        """``(x, y)`` [m], shape (2,)."""
        return self.pose[:2].copy()

    @property
    def velocity(self) -> FloatArray:
        """World-frame velocity ``v (cos θ, sin θ)`` [m/s], shape (2,)."""
        th = self.pose[2]
        return np.array([self.speed * math.cos(th), self.speed * math.sin(th)])

    def saturate(self, v: float, omega: float, dt: float) -> tuple[float, float]:
        """The command the drive can apply over the next ``dt``: ``(v, ω)`` clipped to the
        speed and turn-rate limits and to the acceleration limits from the last command."""
        lim = self.limits
        v = min(max(v, -lim.max_speed), lim.max_speed)
        omega = min(max(omega, -lim.max_turn_rate), lim.max_turn_rate)
        if lim.max_acceleration is not None:
            dv = lim.max_acceleration * dt
            v = min(max(v, self.speed - dv), self.speed + dv)
        if lim.max_angular_acceleration is not None:
            dw = lim.max_angular_acceleration * dt
            omega = min(max(omega, self.turn_rate - dw), self.turn_rate + dw)
        return v, omega

    def apply(self, v: float, omega: float, dt: float) -> tuple[float, float]:
        """Hold the command ``(v, ω)`` for ``dt`` seconds (saturated first); move exactly.

        Parameters
        ----------
        v : float
            Commanded forward speed [m/s].
        omega : float
            Commanded turn rate [rad/s].
        dt : float
            Duration [s], ``> 0``.

        Returns
        -------
        (float, float)
            The applied (saturated) ``(v, ω)``.

        Raises
        ------
        InvalidInputError
            NaN/inf command or a non-positive ``dt``.
        """
        if not (math.isfinite(v) and math.isfinite(omega)):
            raise InvalidInputError(f"command (v, omega) must be finite, got ({v!r}, {omega!r})")
        if not (math.isfinite(dt) and dt > 0):
            raise InvalidInputError(f"dt must be finite and positive, got {dt!r}")
        return self._apply(float(v), float(omega), float(dt))

    def _apply(self, v: float, omega: float, dt: float) -> tuple[float, float]:
        """:meth:`apply` without the checks (the simulation's inner loop)."""
        v, omega = self.saturate(v, omega, dt)
        q = self.pose
        q[0], q[1], q[2] = _step(q[0], q[1], q[2], v, omega, dt)
        self.speed, self.turn_rate = v, omega
        self.time += dt
        return v, omega

    def __repr__(self) -> str:
        x, y, th = self.pose
        return (
            f"Unicycle(pose=({x:.3f}, {y:.3f}, {th:.3f}), v={self.speed:.3f}, "
            f"ω={self.turn_rate:.3f})"
        )


def _derivatives(reference: PiecewiseBezier, times: FloatArray) -> tuple[FloatArray, ...]:
    """Position, first and second time derivative of ``reference`` at ``times`` (m,), each
    (m, d); ``times`` must lie in the horizon (not checked: the inner loops).

    De Casteljau's algorithm stopped three points short: with ``c_0, c_1, c_2`` the points
    after ``n − 2`` steps of segment ``l`` at ``u``, the position is their quadratic
    combination, ``r' = n (e_1 − e_0) / h_l`` with ``e_j = (1 − u) c_j + u c_{j+1}``, and
    ``r'' = n (n − 1) (c_2 − 2 c_1 + c_0) / h_l²`` (Farin, *Curves and Surfaces for CAGD*,
    §5.3 and §5.4).
    """
    bp = reference.breakpoints
    seg = bp.searchsorted(times, side="right")
    seg -= 1
    np.minimum(np.maximum(seg, 0, out=seg), len(bp) - 2, out=seg)
    h = reference.durations[seg][:, None]
    u = (times - bp[seg])[:, None] / h
    np.minimum(np.maximum(u, 0.0, out=u), 1.0, out=u)
    b = reference.control_points[seg]  # (m, n+1, d)
    n = b.shape[1] - 1
    if n == 0:
        return b[:, 0].copy(), np.zeros_like(b[:, 0]), np.zeros_like(b[:, 0])
    w = 1.0 - u
    uu, ww = u[:, :, None], w[:, :, None]
    for _ in range(n - 2):
        b = ww * b[:, :-1] + uu * b[:, 1:]
    if n == 1:
        c0, c1 = b[:, 0], b[:, 1]
        return w * c0 + u * c1, (c1 - c0) / h, np.zeros_like(c0)
    c0, c1, c2 = b[:, 0], b[:, 1], b[:, 2]
    e0 = w * c0 + u * c1
    e1 = w * c1 + u * c2
    return w * e0 + u * e1, n * (e1 - e0) / h, (n * (n - 1)) * (c2 - 2.0 * c1 + c0) / (h * h)


def _positions(reference: PiecewiseBezier, times: FloatArray) -> FloatArray:
    """``reference(times)`` (m, d) without the horizon check (the inner loops)."""
    bp = reference.breakpoints
    seg = bp.searchsorted(times, side="right")
    seg -= 1
    np.minimum(np.maximum(seg, 0, out=seg), len(bp) - 2, out=seg)
    u = (times - bp[seg]) / reference.durations[seg]
    np.minimum(np.maximum(u, 0.0, out=u), 1.0, out=u)
    basis = bernstein_basis(reference.degree, u)
    return np.einsum("mi,mid->md", basis, reference.control_points[seg])


def reference_states(
    reference: PiecewiseBezier, times: ArrayLike, *, min_speed: float = 1e-6
) -> FloatArray:
    """The unicycle's flat-output reference: pose and feed-forward inputs along a path.

    Parameters
    ----------
    reference : PiecewiseBezier
        Planar trajectory ``r(t)`` [m] (``dim == 2``).
    times : array_like, shape (m,)
        Instants within its horizon [s].
    min_speed : float
        Below this reference speed [m/s] the heading is undefined: it is taken along the
        reference's acceleration (the limit of ``ṙ/‖ṙ‖`` when a path starts from rest) or,
        without acceleration either, marked NaN (the tracker then keeps its own heading),
        and ``ω_r = 0``.

    Returns
    -------
    ndarray, shape (m, 5)
        Columns ``x_r, y_r`` [m], ``θ_r`` [rad], ``v_r = ‖ṙ‖`` [m/s],
        ``ω_r = (ẋ ÿ − ẏ ẍ)/v_r²`` [rad/s].

    Raises
    ------
    InvalidInputError
        A reference that is not planar, or times outside its horizon.
    """
    if not isinstance(reference, PiecewiseBezier) or reference.dim != 2:
        raise InvalidInputError("reference must be a planar PiecewiseBezier (dim == 2)")
    t = np.atleast_1d(as_float_array(times, "times", ndim=(0, 1)))
    reference.locate(t)  # raises on times outside the horizon
    return _reference_states(reference, t, float(min_speed))


def _reference_states(reference: PiecewiseBezier, t: FloatArray, min_speed: float) -> FloatArray:
    pos, d1, d2 = _derivatives(reference, t)
    speed = np.hypot(d1[:, 0], d1[:, 1])
    moving = speed >= min_speed
    safe = np.where(moving, speed, 1.0)
    out = np.empty((t.shape[0], 5))
    out[:, :2] = pos
    out[:, 3] = speed
    out[:, 4] = np.where(moving, (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / (safe * safe), 0.0)
    heading = np.arctan2(d1[:, 1], d1[:, 0])
    accel_heading = np.where(
        np.hypot(d2[:, 0], d2[:, 1]) >= min_speed, np.arctan2(d2[:, 1], d2[:, 0]), np.nan
    )
    out[:, 2] = np.where(moving, heading, accel_heading)
    return out


@dataclass(frozen=True)
class TrackerGains:
    """Feedback gains of :class:`UnicycleTracker`.

    Parameters
    ----------
    k_x : float
        Along-track gain [1/s].
    k_y : float
        Cross-track gain [1/m²] (multiplied by ``v_r``).
    k_theta : float
        Heading gain [1/s].

    Notes
    -----
    Linearised about zero error at constant ``v_r``, the cross-track error obeys
    ``ë_y + k_θ ė_y + k_y v_r² e_y = 0``: natural frequency ``v_r √k_y``, damping
    ``k_θ / (2 v_r √k_y)``. The defaults (4, 4, 4) give 2 rad/s critically damped at
    ``v_r`` = 1 m/s and 3 rad/s with damping 0.67 at the planners' 1.5 m/s cruise speed: well
    inside the rate of a 100 Hz controller, and a heading error of π saturates a 3 rad/s
    turn-rate limit (the robot turns round at full rate).
    """

    k_x: float = 4.0
    k_y: float = 4.0
    k_theta: float = 4.0

    def __post_init__(self) -> None:
        for name in ("k_x", "k_y", "k_theta"):
            _finite(getattr(self, name), name, positive=True)


class UnicycleTracker:
    """Trajectory-tracking controller of a unicycle: flatness feed-forward plus the nonlinear
    Kanayama-type feedback of De Luca, Oriolo & Vendittelli (2001) (module docstring).

    Parameters
    ----------
    max_speed : float
        The command is clipped to ``|v| <= max_speed`` [m/s].
    max_turn_rate : float
        The command is clipped to ``|ω| <= max_turn_rate`` [rad/s].
    gains : TrackerGains, optional
        Feedback gains.
    min_speed : float
        Reference speed below which the reference heading is undefined (see
        :func:`reference_states`) [m/s].

    Examples
    --------
    >>> from btd_qp import PiecewiseBezier
    >>> ref = PiecewiseBezier.line([0.0, 0.0], [10.0, 0.0], 0.0, 10.0, k=2)
    >>> UnicycleTracker(2.0, 3.0).command([0.0, 0.0, 0.0], ref, 0.0)
    (1.0, 0.0)
    """

    def __init__(
        self,
        max_speed: float = 2.0,
        max_turn_rate: float = 3.0,
        gains: TrackerGains | None = None,
        *,
        min_speed: float = 1e-6,
    ) -> None:
        self.max_speed = _finite(max_speed, "max_speed", positive=True)
        self.max_turn_rate = _finite(max_turn_rate, "max_turn_rate", positive=True)
        self.gains = gains if gains is not None else TrackerGains()
        if not isinstance(self.gains, TrackerGains):
            raise ConfigurationError(f"gains must be TrackerGains, got {type(self.gains).__name__}")
        self.min_speed = _finite(min_speed, "min_speed", positive=True)

    @classmethod
    def for_robot(
        cls, limits: UnicycleLimits, gains: TrackerGains | None = None
    ) -> UnicycleTracker:
        """A tracker whose command limits are the robot's speed and turn-rate limits."""
        return cls(limits.max_speed, limits.max_turn_rate, gains)

    def command(self, pose: ArrayLike, reference: PiecewiseBezier, t: float) -> tuple[float, float]:
        """The command ``(v, ω)`` [m/s, rad/s] that makes the robot at ``pose`` track
        ``reference`` at time ``t`` [s].

        Raises
        ------
        InvalidInputError
            A bad pose, a non-planar reference or ``t`` outside its horizon.
        """
        q = _pose(pose)
        state = reference_states(reference, [t], min_speed=self.min_speed)[0]
        return self.command_from_state(q, state)

    def command_from_state(self, pose: FloatArray, state: FloatArray) -> tuple[float, float]:
        """The command from a row of :func:`reference_states` (no checks: the inner loop).

        Parameters
        ----------
        pose : ndarray, shape (3,)
            ``(x, y, θ)`` [m, m, rad].
        state : ndarray, shape (5,)
            ``(x_r, y_r, θ_r, v_r, ω_r)``.
        """
        g = self.gains
        x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
        xr, yr, thr, vr, wr = (float(s) for s in state)
        if math.isnan(thr):  # reference at rest without acceleration: keep the heading
            thr = th
        c, s = math.cos(th), math.sin(th)
        dx, dy = xr - x, yr - y
        ex = c * dx + s * dy
        ey = -s * dx + c * dy
        eth = wrap_angle(thr - th)
        sinc = math.sin(eth) / eth if abs(eth) > 1e-8 else 1.0
        v = vr * math.cos(eth) + g.k_x * ex
        w = wr + g.k_y * vr * sinc * ey + g.k_theta * eth
        v = min(max(v, -self.max_speed), self.max_speed)
        w = min(max(w, -self.max_turn_rate), self.max_turn_rate)
        return v, w

    def __repr__(self) -> str:
        return (
            f"UnicycleTracker(max_speed={self.max_speed}, max_turn_rate={self.max_turn_rate}, "
            f"gains={self.gains})"
        )


@dataclass(frozen=True)
class TrackingRun:
    """Result of :func:`track`.

    Attributes
    ----------
    times : ndarray, shape (m+1,)
        Control instants ``t0, t0 + dt, …`` [s].
    poses : ndarray, shape (m+1, 3)
        Robot pose at each instant.
    commands : ndarray, shape (m, 2)
        Applied (saturated) ``(v, ω)`` held over each interval.
    reference : ndarray, shape (m+1, 2)
        Reference position at each instant [m].
    position_errors : ndarray, shape (m+1,)
        ``‖p − r‖`` at each instant [m].
    """

    times: FloatArray
    poses: FloatArray
    commands: FloatArray
    reference: FloatArray
    position_errors: FloatArray

    @property
    def rms_error(self) -> float:
        """RMS of the position error over the instants [m]."""
        return float(np.sqrt(np.mean(self.position_errors**2)))

    @property
    def max_error(self) -> float:
        """Largest position error [m]."""
        return float(self.position_errors.max())


def track(
    reference: PiecewiseBezier,
    tracker: UnicycleTracker,
    robot: Unicycle,
    t0: float,
    t1: float,
    dt: float = 0.01,
) -> TrackingRun:
    """Drive ``robot`` along ``reference`` from ``t0`` to ``t1`` with ``tracker``.

    The controller runs every ``dt`` seconds; its command is saturated by the robot and held
    until the next instant (zero-order hold), and the motion is integrated exactly
    (:func:`unicycle_step`). ``robot`` is advanced in place.

    Parameters
    ----------
    reference : PiecewiseBezier
        Planar reference trajectory covering ``[t0, t1]``.
    tracker : UnicycleTracker
    robot : Unicycle
    t0, t1 : float
        Start and end [s], ``t0 < t1``.
    dt : float
        Control period [s].

    Returns
    -------
    TrackingRun
    """
    if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
        raise InvalidInputError(f"need finite t0 < t1, got {t0!r}, {t1!r}")
    if not (math.isfinite(dt) and dt > 0):
        raise InvalidInputError(f"dt must be finite and positive, got {dt!r}")
    steps = max(1, math.ceil((t1 - t0) / dt - 1e-9))
    times = np.minimum(t0 + dt * np.arange(steps + 1), t1)
    times[-1] = t1
    states = reference_states(reference, times, min_speed=tracker.min_speed)
    poses = np.empty((steps + 1, 3))
    commands = np.empty((steps, 2))
    poses[0] = robot.pose
    for j in range(steps):
        v, w = tracker.command_from_state(robot.pose, states[j])
        commands[j] = robot._apply(v, w, float(times[j + 1] - times[j]))
        poses[j + 1] = robot.pose
    errors = np.hypot(poses[:, 0] - states[:, 0], poses[:, 1] - states[:, 1])
    return TrackingRun(times, poses, commands, states[:, :2].copy(), errors)


# --------------------------------------------------------------------------- the simulation


@dataclass(frozen=True)
class UnicycleModel:
    """How the simulation drives a unicycle.

    Parameters
    ----------
    limits : UnicycleLimits
        The robot's speed, turn-rate and acceleration limits (the tracker's command limits too).
    gains : TrackerGains
        Feedback gains of the tracker.
    substeps : int
        Tracker updates per control period (10: 100 Hz at the default 0.1 s period, a usual
        rate for a wheel-level controller; the planner and the filters keep the 10 Hz).
    initial_heading : float or None
        Heading at ``t = 0`` [rad]; ``None``: facing the first goal.
    """

    limits: UnicycleLimits = field(default_factory=UnicycleLimits)
    gains: TrackerGains = field(default_factory=TrackerGains)
    substeps: int = 10
    initial_heading: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.limits, UnicycleLimits):
            raise ConfigurationError("limits must be a UnicycleLimits")
        if not isinstance(self.gains, TrackerGains):
            raise ConfigurationError("gains must be TrackerGains")
        if isinstance(self.substeps, bool) or not (
            isinstance(self.substeps, (int, np.integer)) and self.substeps >= 1
        ):
            raise ConfigurationError(f"substeps must be an integer >= 1, got {self.substeps!r}")
        if self.initial_heading is not None:
            _finite(self.initial_heading, "initial_heading")


class PeriodMotion(NamedTuple):
    """What a robot did during one control period.

    Attributes
    ----------
    times : ndarray, shape (s+1,)
        Offsets from the period's start [s], ``0 … dt``.
    positions : ndarray, shape (s+1, 2)
        True positions at those offsets [m]; the motion is a straight line in between
        (a unicycle's arc is within its sagitta ``|v ω| h² / 8`` of the chord: 75 µm at
        2 m/s, 3 rad/s and a 10 ms step).
    velocity : ndarray, shape (2,)
        World-frame velocity at the end of the period [m/s].
    tracking_error : float
        ``‖p(t + dt) − r̃(t + dt)‖`` [m].
    """

    times: FloatArray
    positions: FloatArray
    velocity: FloatArray
    tracking_error: float


class OmniDrive:
    """The holonomic (particle) robot: moves straight by the plan's displacement of a period.

    Parameters
    ----------
    position : array_like, shape (2,)
        Start [m].
    max_speed : float
        The period's constant velocity is scaled down to this speed [m/s].
    """

    kind = "omni"

    def __init__(self, position: ArrayLike, max_speed: float) -> None:
        self.position = as_float_array(position, "position", shape=(2,)).copy()
        self.max_speed = _finite(max_speed, "max_speed", positive=True)
        self.velocity = np.zeros(2)

    @property
    def heading(self) -> float:
        """NaN: a particle has no heading."""
        return math.nan

    def advance(self, trajectory: PiecewiseBezier, t: float, dt: float) -> PeriodMotion:
        """Follow ``trajectory`` from ``t`` for ``dt`` seconds (trusted inputs)."""
        t_next = min(t + dt, trajectory.tf)
        ends = _positions(trajectory, np.array([t, t_next]))
        step = ends[1] - ends[0]
        command = step / dt
        speed = math.hypot(command[0], command[1])
        if speed > self.max_speed:
            command *= self.max_speed / speed
        start = self.position
        self.position = start + command * dt
        self.velocity = command
        error = self.position - (start + step)
        return PeriodMotion(
            np.array([0.0, dt]),
            np.array([start, self.position]),
            command,
            math.hypot(error[0], error[1]),
        )


class UnicycleDrive:
    """The differential-drive robot: :class:`UnicycleTracker` on the plan's displacement.

    Parameters
    ----------
    position : array_like, shape (2,)
        Start [m].
    heading : float
        Start heading [rad].
    model : UnicycleModel, optional
        Limits, gains, tracker rate.
    """

    kind = "unicycle"

    def __init__(
        self, position: ArrayLike, heading: float, model: UnicycleModel | None = None
    ) -> None:
        self.model = model if model is not None else UnicycleModel()
        p = as_float_array(position, "position", shape=(2,))
        self.robot = Unicycle([p[0], p[1], _finite(heading, "heading")], self.model.limits)
        self.tracker = UnicycleTracker.for_robot(self.model.limits, self.model.gains)

    @property
    def position(self) -> FloatArray:
        """True position [m], shape (2,)."""
        return self.robot.pose[:2].copy()

    @property
    def heading(self) -> float:
        """True heading [rad]."""
        return float(self.robot.pose[2])

    @property
    def velocity(self) -> FloatArray:
        """World-frame velocity [m/s], shape (2,)."""
        return self.robot.velocity

    def advance(self, trajectory: PiecewiseBezier, t: float, dt: float) -> PeriodMotion:
        """Track ``trajectory``'s displacement from ``t`` for ``dt`` seconds (trusted inputs)."""
        n = self.model.substeps
        h = dt / n
        offsets = h * np.arange(n + 1)
        offsets[-1] = dt
        times = np.minimum(t + offsets, trajectory.tf)
        states = _reference_states(trajectory, times, self.tracker.min_speed)
        pose = self.robot.pose
        states[:, :2] += pose[:2] - states[0, :2]
        positions = np.empty((n + 1, 2))
        positions[0] = pose[:2]
        command = self.tracker.command_from_state
        for j in range(n):
            v, w = command(pose, states[j])
            self.robot._apply(v, w, h)
            positions[j + 1] = pose[:2]
        err = positions[n] - states[n, :2]
        return PeriodMotion(offsets, positions, self.robot.velocity, math.hypot(err[0], err[1]))


def make_drive(
    robot: str | UnicycleModel,
    start: ArrayLike,
    *,
    max_speed: float,
    toward: ArrayLike | None = None,
) -> OmniDrive | UnicycleDrive:
    """The drive the simulation moves: ``"omni"``, ``"unicycle"`` or a :class:`UnicycleModel`.

    Parameters
    ----------
    robot : {"omni", "unicycle"} or UnicycleModel
        The robot (``"unicycle"``: the default :class:`UnicycleModel`).
    start : array_like, shape (2,)
        Start position [m].
    max_speed : float
        The omnidirectional robot's speed limit [m/s] (the unicycle has its own limits).
    toward : array_like, shape (2,), optional
        The unicycle faces this point at the start (unless its model sets a heading).

    Raises
    ------
    ConfigurationError
        An unknown robot.
    """
    if isinstance(robot, UnicycleModel):
        model = robot
    elif robot == "unicycle":
        model = UnicycleModel()
    elif robot == "omni":
        return OmniDrive(start, max_speed)
    else:
        raise ConfigurationError(
            f"unknown robot {robot!r}; choose one of {', '.join(ROBOT_KINDS)} or a UnicycleModel"
        )
    p = as_float_array(start, "start", shape=(2,))
    heading = model.initial_heading
    if heading is None:
        d = (as_float_array(toward, "toward", shape=(2,)) - p) if toward is not None else None
        heading = math.atan2(d[1], d[0]) if d is not None and d.any() else 0.0
    return UnicycleDrive(p, heading, model)
