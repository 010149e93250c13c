"""Potential fields with object volume and location uncertainty, and forces → target points.

The paper (section IV) takes its potentials from its reference [25], which is not
available. These are the standard, well-cited forms (see ``docs/pfp.md``):

* **Attractive**, PD-like (Khatib 1986, eq. 5 with velocity damping)::

      F_att = −k_p (p − g) − k_v v                          [N]

  optionally saturated in norm.
* **Repulsive**, FIRAS (Khatib, "Real-time obstacle avoidance for manipulators and mobile
  robots", IJRR 5(1), 1986, eq. 17)::

      F_rep = η (1/ρ − 1/ρ₀) ρ⁻² û      for ρ ≤ ρ₀,  0 beyond    [N]

  with ``û`` the unit vector from the obstacle's centre to the robot's centre and ``ρ`` the
  *clearance*: centre distance minus both radii minus both uncertainty radii
  ``k_σ·sqrt(λ_max(P_pos))`` of the predicted 2×2 position covariances. Locations are
  uncertain, so each object occupies its disc grown by ``k_σ`` standard deviations along its
  most uncertain direction (a circle that contains the ``k_σ``-sigma ellipse).
  As ``ρ → 0`` FIRAS grows like ``ρ⁻³`` and it is undefined for ``ρ ≤ 0`` (the grown discs
  overlap): the magnitude is saturated at ``F_max``, and ``F_max`` is used for every
  ``ρ ≤ 0``. Coincident centres have no defined ``û``; the +x axis is used (a measure-zero
  event, but the result stays finite).

The repulsive forces along the horizon become displacements of the predicted points through
the particle model (eq. 13), :func:`displacement_matrix`, and the targets of BTD are
``T_j = S_j + Δ_j`` (section IV, last paragraph).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, TypedDict, Unpack, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import as_float_array, parameter_object, positive
from ..exceptions import ConfigurationError, InvalidInputError

__all__ = [
    "FirasParameters",
    "attractive_force",
    "clearance",
    "continuous_repulsion",
    "displacement_matrix",
    "firas_magnitude",
    "repulsive_force",
    "targets_from_forces",
    "uncertainty_radius",
    "window_clearance",
]

# Clearances below this are treated as this (only to keep 1/ρ³ finite before saturation).
_RHO_FLOOR = 1e-12


# ---------------------------------------------------------------------- attractive
def _attractive(
    positions: NDArray[np.float64],
    velocities: NDArray[np.float64],
    goal: NDArray[np.float64],
    k_p: float,
    k_v: float,
    max_force: float | None,
    max_speed: float | None = None,
) -> NDArray[np.float64]:
    if max_speed is None or k_v == 0.0:
        force = -k_p * (positions - goal) - k_v * velocities
    else:
        # Khatib (1986), velocity-limited attraction: track the desired velocity
        # v_d = (k_p/k_v)(g − p), scaled down to max_speed, with gain k_v
        v_d = (k_p / k_v) * (goal - positions)
        speed = np.sqrt(np.sum(v_d * v_d, axis=-1, keepdims=True))
        nu = np.minimum(1.0, max_speed / np.maximum(speed, 1e-300))
        force = -k_v * (velocities - nu * v_d)
    if max_force is not None:
        norm = np.sqrt(np.sum(force * force, axis=-1, keepdims=True))
        force = force * np.minimum(1.0, max_force / np.maximum(norm, 1e-300))
    return force


def attractive_force(
    positions: ArrayLike,
    velocities: ArrayLike,
    goal: ArrayLike,
    k_p: float,
    k_v: float,
    max_force: float | None = None,
    max_speed: float | None = None,
) -> NDArray[np.float64]:
    """PD-like attractive force ``F_att = −k_p (p − g) − k_v v``, optionally saturated.

    It is the gradient force ``−∇U_att`` of the quadratic well ``U_att = ½ k_p |p − g|²`` plus
    velocity damping; it has "the structure of a PD controller" (paper, section IV).

    With ``max_speed`` it is Khatib's velocity-limited form (Khatib 1986, §IV):
    ``F = −k_v (v − ν v_d)`` with the desired velocity ``v_d = (k_p/k_v)(g − p)`` and
    ``ν = min(1, v_max/|v_d|)``; identical to the PD form while ``|v_d| ≤ v_max``, and the
    particle cruises at ``v_max`` far from the goal instead of accelerating without bound.

    Parameters
    ----------
    positions : array_like, shape (..., 2)
        Robot positions ``p`` [m].
    velocities : array_like, shape (..., 2)
        Robot velocities ``v`` [m/s].
    goal : array_like, shape (2,)
        Goal ``g`` [m].
    k_p : float
        Position gain [N/m], ≥ 0.
    k_v : float
        Velocity gain [N·s/m], ≥ 0.
    max_force : float, optional
        Norm saturation [N]; the direction is kept.
    max_speed : float, optional
        Speed limit ``v_max`` [m/s] of the velocity-limited form (needs ``k_v > 0``).

    Returns
    -------
    ndarray, shape (..., 2)
        Force [N].
    """
    p = as_float_array(positions, "positions")
    v = as_float_array(velocities, "velocities")
    if p.shape != v.shape or p.ndim < 1 or p.shape[-1] != 2:
        raise InvalidInputError(
            f"positions and velocities must have the same shape (..., 2), got {p.shape} "
            f"and {v.shape}"
        )
    g = as_float_array(goal, "goal", shape=(2,))
    fmax = None if max_force is None else positive(max_force, "max_force")
    vmax = None if max_speed is None else positive(max_speed, "max_speed")
    kv = positive(k_v, "k_v", allow_zero=True)
    if vmax is not None and kv == 0.0:
        raise InvalidInputError("max_speed needs a damping gain k_v > 0")
    return _attractive(p, v, g, positive(k_p, "k_p", allow_zero=True), kv, fmax, vmax)


# ---------------------------------------------------------------------- uncertainty
def _uncertainty_radius(cov: NDArray[np.float64], k_sigma: float) -> NDArray[np.float64]:
    a = cov[..., 0, 0]
    b = 0.5 * (cov[..., 0, 1] + cov[..., 1, 0])
    c = cov[..., 1, 1]
    lam_max = 0.5 * (a + c) + np.hypot(0.5 * (a - c), b)
    return k_sigma * np.sqrt(np.maximum(lam_max, 0.0))


def uncertainty_radius(cov: ArrayLike, k_sigma: float) -> NDArray[np.float64]:
    """Radius ``k_σ·sqrt(λ_max(P))`` of the circle around a ``k_σ``-sigma position ellipse.

    Parameters
    ----------
    cov : array_like, shape (..., 2, 2)
        Position covariances [m²], symmetric positive semi-definite.
    k_sigma : float
        Number of standard deviations, ≥ 0.

    Returns
    -------
    ndarray, shape (...)
        Radii [m].
    """
    P = as_float_array(cov, "cov")
    if P.ndim < 2 or P.shape[-2:] != (2, 2):
        raise InvalidInputError(f"cov must have shape (..., 2, 2), got {P.shape}")
    if (P[..., 0, 0] < 0).any() or (P[..., 1, 1] < 0).any():
        raise InvalidInputError("cov has a negative variance on its diagonal")
    return _uncertainty_radius(P, positive(k_sigma, "k_sigma", allow_zero=True))


# ---------------------------------------------------------------------- repulsive
@dataclass(frozen=True)
class FirasParameters:
    """The three parameters of the FIRAS repulsion (Khatib 1986, eq. 17), checked once.

    Passed as ``firas=`` to :func:`repulsive_force` and :func:`continuous_repulsion` (which
    also take the three as keywords), and built from a configuration as
    :attr:`btd_qp.pfp.PFPConfig.firas`; :meth:`magnitude` is :func:`firas_magnitude`.

    Parameters
    ----------
    gain : float
        ``η`` [N·m³], ≥ 0.
    influence_distance : float
        ``ρ₀`` [m], > 0: no repulsion at clearances beyond it.
    max_force : float
        ``F_max`` [N], > 0: the saturation per obstacle.

    Raises
    ------
    InvalidInputError
        A parameter that is not a finite number in its range.
    """

    gain: float
    influence_distance: float
    max_force: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "gain", positive(self.gain, "gain", allow_zero=True))
        object.__setattr__(
            self, "influence_distance", positive(self.influence_distance, "influence_distance")
        )
        object.__setattr__(self, "max_force", positive(self.max_force, "max_force"))

    def magnitude(self, rho: ArrayLike) -> NDArray[np.float64]:
        """:func:`firas_magnitude` of the clearances ``rho`` [m] (any shape; may be negative,
        not NaN) with these parameters: magnitudes [N], the shape of ``rho``."""
        r = as_float_array(rho, "rho", finite=False)
        if np.isnan(r).any():
            raise InvalidInputError("rho contains NaN")
        return _firas(r, self.gain, self.influence_distance, self.max_force)


class _FirasKeywords(TypedDict, total=False):
    """The FIRAS parameters one by one (all three, or ``firas=FirasParameters(...)``)."""

    gain: float
    influence_distance: float
    max_force: float


def _take_firas(
    firas: FirasParameters | None, keywords: dict[str, Any], where: str
) -> FirasParameters:
    """``firas``, or the three FIRAS keywords popped from ``keywords`` and made into one (all
    three, or ``firas``: not both); what is left in ``keywords`` is the caller's."""
    given = {k: keywords.pop(k) for k in _FirasKeywords.__annotations__ if k in keywords}
    checked = parameter_object(firas, FirasParameters, given, name="firas", what="FIRAS")
    if checked is not None:
        return checked
    if len(given) != 3:
        raise ConfigurationError(
            f"{where}: give firas=FirasParameters(...) or all three of gain, "
            f"influence_distance and max_force (got {', '.join(given) or 'none'})"
        )
    return FirasParameters(**given)


def _firas_keywords(
    gain: float | None, influence_distance: float | None, max_force: float | None
) -> dict[str, Any]:
    """The FIRAS keywords given explicitly (not ``None``)."""
    given = {"gain": gain, "influence_distance": influence_distance, "max_force": max_force}
    return {k: v for k, v in given.items() if v is not None}


def firas_magnitude(
    rho: ArrayLike, gain: float, influence_distance: float, max_force: float
) -> NDArray[np.float64]:
    """Magnitude of the FIRAS repulsion (Khatib 1986) with saturation, elementwise.

    ``|F| = min(F_max, η (1/ρ − 1/ρ₀) ρ⁻²)`` for ``0 < ρ ≤ ρ₀``, ``0`` for ``ρ > ρ₀`` and
    ``F_max`` for ``ρ ≤ 0``. Non-increasing and continuous in ``ρ``. The same as
    ``FirasParameters(gain, influence_distance, max_force).magnitude(rho)``.

    Parameters
    ----------
    rho : array_like
        Clearances ``ρ`` [m] (may be negative: overlap).
    gain : float
        ``η`` [N·m³], ≥ 0.
    influence_distance : float
        ``ρ₀`` [m], > 0.
    max_force : float
        ``F_max`` [N], > 0.

    Returns
    -------
    ndarray
        Magnitudes [N], same shape as ``rho``.
    """
    return FirasParameters(gain, influence_distance, max_force).magnitude(rho)


def _firas(rho: NDArray[np.float64], gain: float, rho0: float, fmax: float) -> NDArray[np.float64]:
    r = np.maximum(rho, _RHO_FLOOR)
    inv = 1.0 / r
    mag = gain * (inv - 1.0 / rho0) * inv * inv
    return np.clip(mag, 0.0, fmax)


def _repulsion(
    robot_pos: NDArray[np.float64],
    obs_pos: NDArray[np.float64],
    reach: NDArray[np.float64],
    firas: FirasParameters,
    *,
    window: bool = False,
) -> NDArray[np.float64]:
    """Total FIRAS force; ``robot_pos (..., 2)``, ``obs_pos (n, ..., 2)``, ``reach (n, ...)``.

    ``window=True``: at the nodes of a time grid (``robot_pos (N+1, 2)``), from the smallest
    clearance in each node's window and the direction there (:func:`window_clearance`).
    """
    if window:
        if obs_pos.shape[0] == 0:
            return np.zeros((robot_pos.shape[0], 2))
        rho, rel = _window_clearance(robot_pos, obs_pos, reach)
        dx, dy = rel[..., 0], rel[..., 1]
        dist = np.hypot(dx, dy)
    else:
        dx = robot_pos[..., 0] - obs_pos[..., 0]
        dy = robot_pos[..., 1] - obs_pos[..., 1]
        dist = np.hypot(dx, dy)
        rho = dist - reach
    mag = _firas(rho, firas.gain, firas.influence_distance, firas.max_force)
    return _summed_push(mag, dx, dy, dist)


def _summed_push(
    mag: NDArray[np.float64],
    dx: NDArray[np.float64],
    dy: NDArray[np.float64],
    dist: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Forces of magnitude ``mag`` along ``(dx, dy)/dist`` summed over obstacles (axis 0)."""
    pos = dist > 0.0
    scale = mag / np.where(pos, dist, 1.0)
    fx = np.where(pos, scale * dx, mag)  # coincident centres: push along +x
    fy = scale * dy
    return np.stack([fx.sum(axis=0), fy.sum(axis=0)], axis=-1)


def _reach(
    robot_radius: float,
    robot_cov: NDArray[np.float64] | None,
    obs_radii: NDArray[np.float64],
    obs_cov: NDArray[np.float64] | None,
    k_sigma: float,
    shape: tuple[int, ...],
) -> NDArray[np.float64]:
    """Sum of radii and uncertainty radii, shape ``shape = (n, m)``."""
    reach = np.broadcast_to(robot_radius + obs_radii.reshape(-1, *([1] * (len(shape) - 1))), shape)
    if robot_cov is not None:
        reach = reach + _uncertainty_radius(robot_cov, k_sigma)
    if obs_cov is not None:
        reach = reach + _uncertainty_radius(obs_cov, k_sigma)
    return np.asarray(reach, dtype=np.float64)


def _check_geometry(
    robot_positions: ArrayLike,
    obstacle_positions: ArrayLike,
    obstacle_radii: ArrayLike,
    robot_radius: float,
    robot_cov: ArrayLike | None,
    obstacle_cov: ArrayLike | None,
) -> tuple[
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.float64],
    float,
    NDArray[np.float64] | None,
    NDArray[np.float64] | None,
]:
    rp = as_float_array(robot_positions, "robot_positions", shape=(None, 2))
    m = rp.shape[0]
    op = as_float_array(obstacle_positions, "obstacle_positions", shape=(None, m, 2))
    n = op.shape[0]
    radii = as_float_array(obstacle_radii, "obstacle_radii", shape=(n,))
    if (radii < 0).any():
        raise InvalidInputError("obstacle_radii must be >= 0")
    rr = positive(robot_radius, "robot_radius", allow_zero=True)
    rc = None if robot_cov is None else as_float_array(robot_cov, "robot_cov", shape=(m, 2, 2))
    oc = (
        None
        if obstacle_cov is None
        else as_float_array(obstacle_cov, "obstacle_cov", shape=(n, m, 2, 2))
    )
    return rp, op, radii, rr, rc, oc


class _Geometry(TypedDict, total=False):
    """The optional volumes and uncertainties of :func:`clearance` and :func:`repulsive_force`."""

    robot_radius: float
    robot_cov: ArrayLike | None
    obstacle_cov: ArrayLike | None
    k_sigma: float


class _RepulsionKeywords(_Geometry, _FirasKeywords, total=False):
    """The keywords of :func:`repulsive_force` besides ``firas``."""


def _checked_reach(
    robot_positions: ArrayLike,
    obstacle_positions: ArrayLike,
    obstacle_radii: ArrayLike,
    geometry: _Geometry,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Checked positions ``(m, 2)``, ``(n, m, 2)`` and the reach ``(n, m)`` (sum of radii and
    uncertainty radii) of :func:`clearance` and :func:`repulsive_force`."""
    rp, op, radii, rr, rc, oc = _check_geometry(
        robot_positions,
        obstacle_positions,
        obstacle_radii,
        geometry.get("robot_radius", 0.0),
        geometry.get("robot_cov"),
        geometry.get("obstacle_cov"),
    )
    k_sigma = positive(geometry.get("k_sigma", 0.0), "k_sigma", allow_zero=True)
    return rp, op, _reach(rr, rc, radii, oc, k_sigma, op.shape[:2])


def clearance(
    robot_positions: ArrayLike,
    obstacle_positions: ArrayLike,
    obstacle_radii: ArrayLike,
    *,
    robot_radius: float = 0.0,
    robot_cov: ArrayLike | None = None,
    obstacle_cov: ArrayLike | None = None,
    k_sigma: float = 0.0,
) -> NDArray[np.float64]:
    """Clearance ``ρ`` between the robot and every obstacle at every predicted instant.

    ``ρ = |p_r − p_o| − r_r − r_o − k_σ (sqrt(λ_max(P_r)) + sqrt(λ_max(P_o)))``.

    Parameters
    ----------
    robot_positions : array_like, shape (m, 2)
        Predicted robot positions [m].
    obstacle_positions : array_like, shape (n, m, 2)
        Predicted obstacle positions [m].
    obstacle_radii : array_like, shape (n,)
        Obstacle radii [m].
    robot_radius : float
        Robot radius [m].
    robot_cov : array_like, shape (m, 2, 2), optional
        Predicted robot position covariances [m²]; ``None``: no robot uncertainty.
    obstacle_cov : array_like, shape (n, m, 2, 2), optional
        Predicted obstacle position covariances [m²]; ``None``: no obstacle uncertainty.
    k_sigma : float
        Number of standard deviations.

    Returns
    -------
    ndarray, shape (n, m)
        Clearances [m]; negative when the grown discs overlap.
    """
    geometry: _Geometry = {
        "robot_radius": robot_radius,
        "robot_cov": robot_cov,
        "obstacle_cov": obstacle_cov,
        "k_sigma": k_sigma,
    }
    rp, op, reach = _checked_reach(robot_positions, obstacle_positions, obstacle_radii, geometry)
    return np.hypot(rp[..., 0] - op[..., 0], rp[..., 1] - op[..., 1]) - reach


def repulsive_force(
    robot_positions: ArrayLike,
    obstacle_positions: ArrayLike,
    obstacle_radii: ArrayLike,
    *,
    firas: FirasParameters | None = None,
    **keywords: Unpack[_RepulsionKeywords],
) -> NDArray[np.float64]:
    """Total FIRAS repulsion on the robot at every predicted instant, ``−∇U_rep,j``.

    Sum over obstacles of ``firas_magnitude(ρ) û`` with ``ρ`` from :func:`clearance` and
    ``û`` the unit vector from the obstacle's centre to the robot's centre.

    Parameters
    ----------
    robot_positions : array_like, shape (m, 2)
        Predicted robot positions [m].
    obstacle_positions : array_like, shape (n, m, 2)
        Predicted obstacle positions [m] (``n`` may be 0).
    obstacle_radii : array_like, shape (n,)
        Obstacle radii [m].
    gain : float
        FIRAS gain ``η`` [N·m³].
    influence_distance : float
        ``ρ₀`` [m].
    max_force : float
        Saturation per obstacle [N].
    firas : FirasParameters, optional
        The three at once, instead of ``gain``, ``influence_distance`` and ``max_force``.
    robot_radius, robot_cov, obstacle_cov, k_sigma
        Keyword-only, as in :func:`clearance` (the same defaults: no volume, no uncertainty).

    Returns
    -------
    ndarray, shape (m, 2)
        Force [N].
    """
    geometry: dict[str, Any] = dict(keywords)
    f = _take_firas(firas, geometry, "repulsive_force")
    unknown = sorted(set(geometry) - set(_Geometry.__annotations__))
    if unknown:
        raise TypeError(f"repulsive_force() got an unexpected keyword argument {unknown[0]!r}")
    rp, op, reach = _checked_reach(
        robot_positions, obstacle_positions, obstacle_radii, cast(_Geometry, geometry)
    )
    return _repulsion(rp, op, reach, f)


# ---------------------------------------------------------------------- continuous time
def _window_clearance(
    robot: NDArray[np.float64], obs: NDArray[np.float64], reach: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Smallest clearance around every grid node, in continuous time; see :func:`window_clearance`.

    ``robot (N+1, 2)``, ``obs (n, N+1, 2)``, ``reach (n, N+1)`` → clearances ``(n, N+1)`` and
    the relative positions ``(n, N+1, 2)`` (robot − obstacle) where they are attained.
    """
    d = robot[None] - obs  # (n, N+1, 2)
    a = d[:, :-1]
    b = d[:, 1:] - a
    bb = np.einsum("nid,nid->ni", b, b)
    ab = np.einsum("nid,nid->ni", a, b)
    s = np.where(bb > 0.0, -ab / np.where(bb > 0.0, bb, 1.0), 0.0)
    R = np.maximum(reach[:, :-1], reach[:, 1:])  # conservative on each interval
    q1 = a + np.clip(s, 0.0, 0.5)[..., None] * b  # closest point on the first half
    q2 = a + np.clip(s, 0.5, 1.0)[..., None] * b  # ... on the second half
    r1 = np.hypot(q1[..., 0], q1[..., 1]) - R
    r2 = np.hypot(q2[..., 0], q2[..., 1]) - R
    n, N1 = reach.shape
    rho = np.empty((n, N1))
    rel = np.empty((n, N1, 2))
    rho[:, 0], rel[:, 0] = r1[:, 0], q1[:, 0]
    rho[:, -1], rel[:, -1] = r2[:, -1], q2[:, -1]
    left_wins = r2[:, :-1] <= r1[:, 1:]  # node i: second half of interval i−1 vs first of i
    rho[:, 1:-1] = np.where(left_wins, r2[:, :-1], r1[:, 1:])
    rel[:, 1:-1] = np.where(left_wins[..., None], q2[:, :-1], q1[:, 1:])
    return rho, rel


def _checked_grid(
    robot_positions: ArrayLike, obstacle_positions: ArrayLike, reach: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The grid arguments of :func:`window_clearance` checked: ``(N+1, 2)``, ``N ≥ 1``;
    ``(n, N+1, 2)``; ``(n, N+1)``."""
    rp = as_float_array(robot_positions, "robot_positions", shape=(None, 2))
    if rp.shape[0] < 2:
        raise InvalidInputError("the grid needs at least 2 nodes")
    op = as_float_array(obstacle_positions, "obstacle_positions", shape=(None, rp.shape[0], 2))
    rc = as_float_array(reach, "reach", shape=op.shape[:2])
    return rp, op, rc


def window_clearance(
    robot_positions: ArrayLike, obstacle_positions: ArrayLike, reach: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Continuous-time clearance around every node of a time grid.

    Between two grid nodes ``τ_i, τ_{i+1}`` both the robot and the obstacle are taken to
    move in a straight line at constant velocity (exact for the constant-velocity obstacle
    prediction between rebounds; for the robot the chord of its trajectory, which deviates
    from it by at most ``max‖p''‖ h²/8``), so the relative position is ``a + s b``,
    ``s ∈ [0, 1]``, and its smallest norm on any sub-interval is a clipped quadratic
    minimisation in closed form. Node ``i`` owns the window ``[τ_i − h/2, τ_i + h/2]`` (the
    second half of interval ``i − 1`` and the first half of interval ``i``), so every instant
    of the horizon belongs to exactly one node and nothing between two nodes is missed. The
    reach (sum of radii and uncertainty radii) of an interval is the larger of its two ends.

    Parameters
    ----------
    robot_positions : array_like, shape (N+1, 2)
        Robot positions at the grid nodes [m].
    obstacle_positions : array_like, shape (n, N+1, 2)
        Obstacle positions at the same nodes [m].
    reach : array_like, shape (n, N+1)
        Robot radius + obstacle radius + both uncertainty radii at the nodes [m].

    Returns
    -------
    clearance : ndarray, shape (n, N+1)
        Smallest clearance ``|p_r − p_o| − reach`` in each node's window [m].
    relative : ndarray, shape (n, N+1, 2)
        ``p_r − p_o`` where it is attained [m] (its direction is the repulsion's).
    """
    rp, op, rc = _checked_grid(robot_positions, obstacle_positions, reach)
    return _window_clearance(rp, op, rc)


def continuous_repulsion(
    robot_positions: ArrayLike,
    obstacle_positions: ArrayLike,
    reach: ArrayLike,
    *,
    firas: FirasParameters | None = None,
    gain: float | None = None,
    influence_distance: float | None = None,
    max_force: float | None = None,
) -> NDArray[np.float64]:
    """FIRAS repulsion of every grid node, from the continuous-time window clearance.

    For each node, the force of each obstacle is :func:`firas_magnitude` of the smallest
    clearance in the node's window (:func:`window_clearance`), directed from the obstacle to
    the robot at the instant of that smallest clearance; forces of all obstacles add up.

    Parameters
    ----------
    robot_positions, obstacle_positions, reach
        As in :func:`window_clearance`.
    gain, influence_distance, max_force
        FIRAS ``η`` [N·m³], ``ρ₀`` [m] and the saturation per obstacle [N].
    firas : FirasParameters, optional
        The three at once, instead of the three keywords.

    Returns
    -------
    ndarray, shape (N+1, 2)
        Force [N] at every node.
    """
    keywords = _firas_keywords(gain, influence_distance, max_force)
    f = _take_firas(firas, keywords, "continuous_repulsion")
    rp, op, rc = _checked_grid(robot_positions, obstacle_positions, reach)
    return _repulsion(rp, op, rc, f, window=True)


# ---------------------------------------------------------------------- forces → targets
def displacement_matrix(
    num_points: int,
    period: float,
    mass: float,
    model: Literal["period", "accumulated"] = "period",
) -> NDArray[np.float64]:
    """Linear map ``W`` from repulsive forces to target displacements, ``Δ = W F``.

    Each force acts on the particle model (eq. 13) as the constant acceleration ``F_j/m``.

    * ``"period"`` (default): ``Δ_j = ½ (F_j/m) T²``, the displacement that acceleration
      produces over one period, placed at the instant ``j`` of the force. This is the
      paper's "field of vectors plotted on the positions of the predicted trajectory"
      (section V): the vector at ``S_j`` comes from the field at ``S_j``, and BTD itself
      spreads its effect smoothly to the neighbouring instants.
    * ``"accumulated"``: ``Δ_j = Σ_{i<j} T² (j − i − ½) F_i/m``, the position offset of the
      particle model driven open-loop by all earlier forces. It is causal (a force moves only
      later points), so the deviation lags the obstacle by a period and keeps growing after
      it; it is offered for comparison.

    Row 0 is zero in both: the current position is pinned (docs/design.md, fact 7).

    Parameters
    ----------
    num_points : int
        ``m`` ≥ 2 predicted instants.
    period : float
        ``T`` [s] > 0.
    mass : float
        ``m`` [kg] > 0.
    model : {"period", "accumulated"}

    Returns
    -------
    ndarray, shape (m, m)
        ``W`` in [s²/kg] (= m/N).
    """
    if int(num_points) != num_points or num_points < 2:
        raise InvalidInputError(f"num_points must be an integer >= 2, got {num_points!r}")
    m = int(num_points)
    T = positive(period, "period")
    mass_ = positive(mass, "mass")
    if model == "period":
        W = np.diag(np.full(m, 0.5 * T * T / mass_))
        W[0, 0] = 0.0
    elif model == "accumulated":
        lag = np.arange(m)[:, None] - np.arange(m)[None, :]  # j − i
        W = np.where(lag > 0, T * T * (lag - 0.5) / mass_, 0.0)
    else:
        raise InvalidInputError(f"model must be 'period' or 'accumulated', got {model!r}")
    return W


def targets_from_forces(
    start_points: ArrayLike, forces: ArrayLike, W: ArrayLike
) -> NDArray[np.float64]:
    """Target points ``T_j = S_j + Δ_j`` with ``Δ = W F`` (section IV).

    Parameters
    ----------
    start_points : array_like, shape (m, 2)
        Predicted robot positions ``S_j`` [m].
    forces : array_like, shape (m, 2)
        Repulsive forces [N].
    W : array_like, shape (m, m)
        From :func:`displacement_matrix`.

    Returns
    -------
    ndarray, shape (m, 2)
        Targets [m].
    """
    S = as_float_array(start_points, "start_points", shape=(None, 2))
    m = S.shape[0]
    F = as_float_array(forces, "forces", shape=(m, 2))
    W_ = as_float_array(W, "W", shape=(m, m))
    return S + W_ @ F
