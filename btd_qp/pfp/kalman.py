"""Multi-rate Kalman filter of the paper, eq. (15).

The filter alternates a prediction with the known input and, when a measurement arrived in
the period, a correction. The paper writes the switch as a matrix ``Δ_j`` inside the gain::

    x̂_{j+1/j} = A x̂_{j/j} + B u_j
    P_{j+1/j} = A P_{j/j} Aᵀ + Q
    K_j       = P_{j/j-1} Cᵀ (C P_{j/j-1} Cᵀ + R)⁻¹ Δ_j
    x̂_{j/j}   = x̂_{j/j-1} + K_j (z_j − C x̂_{j/j-1})
    P_{j/j}   = P_{j/j-1} − K_j C P_{j/j-1}

``Δ_j = I`` when a measurement arrived, ``Δ_j = 0`` otherwise: the update is then the identity.
Here the switch is ``z=None`` (no measurement this period). Two typos of the paper are
corrected: ``R`` is ``2 × 2`` (the size of ``z``), and ``Q`` here is only the process-noise
covariance (the paper also uses ``Q`` for Bézier control points).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import as_float_array
from ..exceptions import InvalidInputError

__all__ = ["MultiRateKalmanFilter", "check_covariance"]

_SYM_RTOL = 1e-9


def check_covariance(
    value: ArrayLike,
    name: str,
    size: int,
    *,
    definite: bool,
) -> NDArray[np.float64]:
    """Return ``value`` as a ``(size, size)`` symmetric covariance or raise.

    Parameters
    ----------
    value : array_like, shape (size, size)
        The candidate covariance.
    name : str
        Name used in the error message.
    size : int
        Expected side.
    definite : bool
        Require positive definiteness (else positive semi-definiteness).

    Raises
    ------
    InvalidInputError
        Wrong shape, NaN/inf, asymmetry beyond ``1e-9`` relative, or a negative (or, with
        ``definite``, non-positive) eigenvalue.
    """
    M = as_float_array(value, name, shape=(size, size))
    scale = max(float(np.abs(M).max()), 1e-300)
    asym = float(np.abs(M - M.T).max())
    if asym > _SYM_RTOL * scale:
        raise InvalidInputError(
            f"{name} must be symmetric; max |{name} − {name}ᵀ| = {asym:.3g} "
            f"(symmetrise it with ({name} + {name}.T) / 2)"
        )
    M = 0.5 * (M + M.T)
    lam_min = float(np.linalg.eigvalsh(M)[0])
    tol = 1e-12 * scale
    if definite and lam_min <= tol:
        raise InvalidInputError(
            f"{name} must be positive definite; its smallest eigenvalue is {lam_min:.3g}"
        )
    if not definite and lam_min < -tol:
        raise InvalidInputError(
            f"{name} must be positive semi-definite; its smallest eigenvalue is {lam_min:.3g}"
        )
    return M


class MultiRateKalmanFilter:
    """Linear Kalman filter with an optional measurement per period (eq. 15), filterpy-like.

    Parameters
    ----------
    A : array_like, shape (n, n)
        State transition over one period (eq. 13: ``n = 4``).
    B : array_like, shape (n, p)
        Input matrix (eq. 13: ``p = 2``, acceleration input in [m/s²]).
    C : array_like, shape (q, n)
        Measurement matrix (eq. 13: ``q = 2``, measured position in [m]).
    Q : array_like, shape (n, n)
        Process-noise covariance, symmetric positive semi-definite (a white-noise
        acceleration model may be rank-deficient).
    R : array_like, shape (q, q)
        Measurement-noise covariance in [m²], symmetric positive definite.
    x0 : array_like, shape (n,)
        Initial state estimate.
    P0 : array_like, shape (n, n)
        Initial error covariance, symmetric positive semi-definite (zero: exactly known).

    Attributes
    ----------
    x : ndarray, shape (n,)
        Current state estimate (``x̂_{j/j}`` after ``update``, ``x̂_{j+1/j}`` after ``predict``).
    P : ndarray, shape (n, n)
        Current error covariance.
    K : ndarray, shape (n, q)
        Gain of the last update (zeros if the last period had no measurement, ``Δ = 0``).
    y : ndarray, shape (q,)
        Innovation ``z − C x̂`` of the last update (zeros without measurement).
    S : ndarray, shape (q, q)
        Innovation covariance ``C P Cᵀ + R`` of the last update.

    Raises
    ------
    InvalidInputError
        On inconsistent shapes, NaN/inf, asymmetric or indefinite covariances.

    Notes
    -----
    The covariance update uses the Joseph form ``(I − KC) P (I − KC)ᵀ + K R Kᵀ``, equal to the
    paper's ``P − K C P`` for the optimal gain but symmetric and positive semi-definite in
    floating point.
    """

    def __init__(
        self,
        A: ArrayLike,
        B: ArrayLike,
        C: ArrayLike,
        Q: ArrayLike,
        R: ArrayLike,
        x0: ArrayLike,
        P0: ArrayLike,
    ) -> None:
        A_ = as_float_array(A, "A", ndim=2)
        n = A_.shape[0]
        if A_.shape != (n, n):
            raise InvalidInputError(f"A must be square, got shape {A_.shape}")
        B_ = as_float_array(B, "B", ndim=2)
        if B_.shape[0] != n:
            raise InvalidInputError(f"B must have {n} rows (the state size of A), got {B_.shape}")
        C_ = as_float_array(C, "C", ndim=2)
        if C_.shape[1] != n:
            raise InvalidInputError(
                f"C must have {n} columns (the state size of A), got {C_.shape}"
            )
        q = C_.shape[0]
        self.A = A_.copy()
        self.B = B_.copy()
        self.C = C_.copy()
        self.Q = check_covariance(Q, "Q", n, definite=False)
        self.R = check_covariance(R, "R", q, definite=True)
        self.x = as_float_array(x0, "x0", shape=(n,)).copy()
        self.P = check_covariance(P0, "P0", n, definite=False).copy()
        self.K = np.zeros((n, q))
        self.y = np.zeros(q)
        self.S = self.C @ self.P @ self.C.T + self.R
        self._eye = np.eye(n)

    @property
    def dim_x(self) -> int:
        """State size ``n``."""
        return self.A.shape[0]

    @property
    def dim_u(self) -> int:
        """Input size ``p``."""
        return self.B.shape[1]

    @property
    def dim_z(self) -> int:
        """Measurement size ``q``."""
        return self.C.shape[0]

    def _input(self, u: ArrayLike | None) -> NDArray[np.float64] | None:
        if u is None:
            return None
        return as_float_array(u, "u", shape=(self.dim_u,))

    def predict(self, u: ArrayLike | None = None) -> None:
        """Advance one period: ``x ← A x + B u``, ``P ← A P Aᵀ + Q`` (eq. 15, lines 1–2).

        Parameters
        ----------
        u : array_like, shape (p,), optional
            Input held over the period (acceleration in [m/s²]); ``None`` means zero.
        """
        u_ = self._input(u)
        x = self.A @ self.x
        if u_ is not None:
            x += self.B @ u_
        P = self.A @ self.P @ self.A.T + self.Q
        self.x = x
        self.P = 0.5 * (P + P.T)

    def update(self, z: ArrayLike | None) -> None:
        """Correct with a measurement, or do nothing when ``z is None`` (eq. 15, lines 3–5).

        Parameters
        ----------
        z : array_like, shape (q,), or None
            Measurement of this period (position in [m]); ``None`` is the paper's ``Δ = 0``.
        """
        if z is None:
            self.K = np.zeros((self.dim_x, self.dim_z))
            self.y = np.zeros(self.dim_z)
            return
        z_ = as_float_array(z, "z", shape=(self.dim_z,))
        PCt = self.P @ self.C.T
        S = self.C @ PCt + self.R
        K = np.linalg.solve(S, PCt.T).T  # P Cᵀ S⁻¹, S symmetric
        y = z_ - self.C @ self.x
        self.x = self.x + K @ y
        IKC = self._eye - K @ self.C
        P = IKC @ self.P @ IKC.T + K @ self.R @ K.T
        self.P = 0.5 * (P + P.T)
        self.K, self.y, self.S = K, y, S

    def step(self, u: ArrayLike | None = None, z: ArrayLike | None = None) -> None:
        """One period of the multi-rate filter: ``predict(u)`` then ``update(z)``.

        Parameters
        ----------
        u : array_like, shape (p,), optional
            Input applied during the period ``j → j+1``.
        z : array_like, shape (q,), optional
            Measurement taken at instant ``j+1``; ``None`` when none arrived (``Δ = 0``).
        """
        self.predict(u)
        self.update(z)

    def forecast(
        self, steps: int, u: ArrayLike | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Predicted states and covariances over ``steps`` periods without measurements.

        The filter itself is not modified. This is the PFP prediction of one object with
        ``Δ = 0`` at every future instant.

        Parameters
        ----------
        steps : int
            Number of periods to predict, ≥ 0.
        u : array_like, shape (steps, p) or (p,), optional
            Inputs per period (a single row is held constant); ``None`` means zero.

        Returns
        -------
        xs : ndarray, shape (steps + 1, n)
            ``xs[0]`` is the current estimate, ``xs[j]`` the prediction ``j`` periods ahead.
        Ps : ndarray, shape (steps + 1, n, n)
            Matching covariances.
        """
        if int(steps) != steps or steps < 0:
            raise InvalidInputError(f"steps must be a non-negative integer, got {steps!r}")
        steps = int(steps)
        if u is None:
            us = np.zeros((steps, self.dim_u))
        else:
            us = as_float_array(u, "u", ndim=(1, 2))
            if us.ndim == 1:
                us = np.broadcast_to(us, (steps, us.shape[0]))
            if us.shape != (steps, self.dim_u):
                raise InvalidInputError(
                    f"u must have shape ({steps}, {self.dim_u}) or ({self.dim_u},), got {us.shape}"
                )
        xs = np.empty((steps + 1, self.dim_x))
        Ps = np.empty((steps + 1, self.dim_x, self.dim_x))
        xs[0], Ps[0] = self.x, self.P
        for j in range(steps):
            xs[j + 1] = self.A @ xs[j] + self.B @ us[j]
            Ps[j + 1] = self.A @ Ps[j] @ self.A.T + self.Q
        return xs, Ps

    def __repr__(self) -> str:
        return (
            f"MultiRateKalmanFilter(dim_x={self.dim_x}, dim_u={self.dim_u}, "
            f"dim_z={self.dim_z}, x={np.array2string(self.x, precision=4)})"
        )
