"""Tracking controller of a differential-drive (unicycle) robot, for the IR-SIM adapter.

A stand-in until the project's wheeled-robot controller lands in :mod:`btd_qp.sim`; the
interface mirrors it (``UnicycleTracker(max_speed, max_turn_rate, gains).command(pose,
reference, t) -> (v, ω)``) so the adapter can switch by changing one import.

The law is the standard one of Kanayama, Kimura, Miyazaki & Noguchi, "A stable tracking
control method for an autonomous mobile robot", Proc. IEEE ICRA 1990, pp. 384–389: the
reference pose and velocities come from the planned trajectory ``r(t)`` by differential
flatness (``θ_r = atan2(ẏ_r, ẋ_r)``, ``v_r = ‖ṙ‖``, ``ω_r = (ẋ_r ÿ_r − ẏ_r ẍ_r)/v_r²``), the
error is taken in the robot's frame, ``(e_x, e_y) = R(θ)ᵀ (r − p)``, ``e_θ = θ_r − θ``, and::

    v = v_r cos e_θ + k_x e_x,     ω = ω_r + v_r (k_y e_y + k_θ sin e_θ).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import as_float_array
from ..exceptions import ConfigurationError
from ..trajectory import PiecewiseBezier

__all__ = ["TrackerGains", "UnicycleTracker", "reference_state"]

FloatArray = NDArray[np.float64]


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def reference_state(reference: PiecewiseBezier, t: float, *, min_speed: float = 1e-6) -> FloatArray:
    """Flat-output reference of a unicycle at time ``t``.

    Parameters
    ----------
    reference : PiecewiseBezier
        Planar trajectory [m] over time [s].
    t : float
        Instant inside its time span [s].
    min_speed : float
        Below this reference speed [m/s] the heading is undefined: ``θ_r`` is NaN (the
        controller keeps the robot's heading) and ``ω_r = 0``.

    Returns
    -------
    ndarray, shape (5,)
        ``(x_r, y_r, θ_r, v_r, ω_r)`` [m, m, rad, m/s, rad/s].
    """
    p = np.asarray(reference(t), dtype=np.float64)
    d1 = reference.derivative(1)
    v = np.asarray(d1(t), dtype=np.float64)
    a = np.asarray(d1.derivative(1)(t), dtype=np.float64) if reference.degree >= 2 else np.zeros(2)
    speed = float(np.hypot(*v))
    if speed < min_speed:
        return np.array([p[0], p[1], math.nan, speed, 0.0])
    theta = math.atan2(v[1], v[0])
    omega = float(v[0] * a[1] - v[1] * a[0]) / (speed * speed)
    return np.array([p[0], p[1], theta, speed, omega])


@dataclass(frozen=True)
class TrackerGains:
    """Feedback gains of the Kanayama law (``k_y = k_θ²/4``: critically damped lateral error).

    Parameters
    ----------
    k_x : float
        Along-track gain [1/s].
    k_y : float
        Cross-track gain [1/m²].
    k_theta : float
        Heading gain [1/m].
    """

    k_x: float = 5.0
    k_y: float = 16.0
    k_theta: float = 8.0

    def __post_init__(self) -> None:
        for name in ("k_x", "k_y", "k_theta"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigurationError(f"{name} must be a finite positive number, got {v!r}")


class UnicycleTracker:
    """Flatness feed-forward plus Kanayama feedback, clipped to the robot's limits.

    Parameters
    ----------
    max_speed : float
        ``|v| <= max_speed`` [m/s].
    max_turn_rate : float
        ``|ω| <= max_turn_rate`` [rad/s].
    gains : TrackerGains, optional
        Feedback gains.
    """

    def __init__(
        self, max_speed: float, max_turn_rate: float, gains: TrackerGains | None = None
    ) -> None:
        for name, v in (("max_speed", max_speed), ("max_turn_rate", max_turn_rate)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigurationError(f"{name} must be a finite positive number, got {v!r}")
        self.max_speed = float(max_speed)
        self.max_turn_rate = float(max_turn_rate)
        self.gains = gains if gains is not None else TrackerGains()

    def command(
        self, pose: ArrayLike, reference: PiecewiseBezier, t: float, dt: float | None = None
    ) -> tuple[float, float]:
        """Command ``(v, ω)`` [m/s, rad/s] for a robot at ``pose = (x, y, θ)`` to track
        ``reference`` at ``t``.

        Parameters
        ----------
        pose : array_like, shape (3,)
            ``(x, y, θ)`` [m, m, rad].
        reference : PiecewiseBezier
            Planned trajectory [m].
        t : float
            Current time [s].
        dt : float, optional
            Hold time of the command [s]. When given, the feed-forward is the reference's
            motion over the hold, ``[t, t + dt]`` (a zero-order-hold sample of the law): its
            speed is the chord's ``‖r(t + dt) − r(t)‖/dt``, its heading the chord's, its turn
            rate the change of the reference heading over the hold divided by ``dt``. A
            receding-horizon plan starts with the robot's current velocity, so the
            instantaneous feed-forward at ``t`` would keep a robot at rest at rest forever;
            the sampled one carries the plan's acceleration over the step.
        """
        q = as_float_array(pose, "pose", shape=(3,))
        x, y, th = q
        if dt is None:
            xr, yr, thr, vr, wr = reference_state(reference, t)
        else:
            t1 = min(t + float(dt), float(reference.tf))
            p0 = np.asarray(reference(t), dtype=np.float64)
            p1 = np.asarray(reference(t1), dtype=np.float64)
            chord = p1 - p0
            xr, yr = p0
            vr = float(np.hypot(*chord)) / float(dt)
            thr = math.atan2(chord[1], chord[0]) if vr > 1e-6 else math.nan
            h0 = reference_state(reference, t)[2]
            h1 = reference_state(reference, t1)[2]
            wr = 0.0 if math.isnan(h0) or math.isnan(h1) else _wrap(h1 - h0) / float(dt)
        if math.isnan(thr):
            thr = th
        c, s = math.cos(th), math.sin(th)
        ex = c * (xr - x) + s * (yr - y)
        ey = -s * (xr - x) + c * (yr - y)
        eth = _wrap(thr - th)
        g = self.gains
        v = vr * math.cos(eth) + g.k_x * ex
        w = wr + vr * (g.k_y * ey + g.k_theta * math.sin(eth))
        v = min(max(v, -self.max_speed), self.max_speed)
        w = min(max(w, -self.max_turn_rate), self.max_turn_rate)
        return v, w
