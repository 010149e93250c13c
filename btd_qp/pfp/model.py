"""Second-order particle model of the robot and the obstacles (paper eqs. 13 and 14).

The state of every object is ``x = [x, y, vx, vy]`` in [m, m, m/s, m/s], the input is its
acceleration ``u = [ax, ay]`` in [m/s²], held constant over one period ``T`` [s]::

    x_{j+1} = A x_j + B u_j + w_j        (eq. 14)
    z_j     = C x_j + v_j

with ``A``, ``B``, ``C`` of eq. (13). Because the acceleration is constant over the period,
the model integrates it exactly: ``p_{j+1} = p_j + v_j T + ½ u_j T²``, ``v_{j+1} = v_j + u_j T``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .._validation import read_only
from ..exceptions import InvalidInputError

__all__ = ["STATE_DIM", "ParticleModel", "particle_model", "white_noise_acceleration"]

#: Dimension of the particle state ``[x, y, vx, vy]``.
STATE_DIM = 4


class ParticleModel(NamedTuple):
    """State-space matrices of eq. (13); unpacks as ``A, B, C = particle_model(T)``.

    Attributes
    ----------
    A : ndarray, shape (4, 4)
        State transition over one period ``T``.
    B : ndarray, shape (4, 2)
        Input matrix of a constant acceleration over the period.
    C : ndarray, shape (2, 4)
        Output matrix: the measured position.
    """

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    C: NDArray[np.float64]


def _check_period(T: float) -> float:
    try:
        period = float(T)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"period T must be a number in [s], got {T!r}") from exc
    if not np.isfinite(period) or period <= 0.0:
        raise InvalidInputError(f"period T must be finite and positive in [s], got {T!r}")
    return period


def particle_model(T: float) -> ParticleModel:
    """Return the matrices ``(A, B, C)`` of the particle model, eq. (13).

    Parameters
    ----------
    T : float
        Control / estimation period in [s], > 0.

    Returns
    -------
    ParticleModel
        Named tuple ``(A (4, 4), B (4, 2), C (2, 4))`` of read-only arrays.

    Raises
    ------
    InvalidInputError
        If ``T`` is not a finite positive number.

    Examples
    --------
    >>> A, B, C = particle_model(2.0)
    >>> (A @ [0.0, 0.0, 1.0, 0.0] + B @ [1.0, 0.0]).tolist()
    [4.0, 0.0, 3.0, 0.0]
    """
    period = _check_period(T)
    eye = np.eye(2)
    A = np.block([[eye, period * eye], [np.zeros((2, 2)), eye]])
    B = np.vstack([0.5 * period**2 * eye, period * eye])
    C = np.hstack([eye, np.zeros((2, 2))])
    return ParticleModel(read_only(A), read_only(B), read_only(C))


def white_noise_acceleration(T: float, density: float) -> NDArray[np.float64]:
    """Process-noise covariance ``Q`` of a continuous white-noise acceleration.

    The acceleration is white noise of power spectral density ``q`` in each axis; integrated
    exactly over one period it gives, per axis, ``q [[T³/3, T²/2], [T²/2, T]]`` on (position,
    velocity) (Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to Tracking and
    Navigation*, 2001, §6.2.2). Unlike the piecewise-constant model ``σ² B Bᵀ`` it is positive
    definite, so every direction of the state gains uncertainty.

    Parameters
    ----------
    T : float
        Period in [s], > 0.
    density : float
        Spectral density ``q`` in [m²/s³], ≥ 0.

    Returns
    -------
    ndarray, shape (4, 4)
        ``Q`` in the state order ``[x, y, vx, vy]`` (units m², m²/s, m²/s²).
    """
    period = _check_period(T)
    q = float(density)
    if not np.isfinite(q) or q < 0.0:
        raise InvalidInputError(
            f"noise density must be finite and >= 0 in [m²/s³], got {density!r}"
        )
    eye = np.eye(2)
    Q = q * np.block(
        [
            [period**3 / 3.0 * eye, period**2 / 2.0 * eye],
            [period**2 / 2.0 * eye, period * eye],
        ]
    )
    return read_only(Q)
