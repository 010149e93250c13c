"""Piecewise Bézier trajectories: ``k`` concatenated segments of degree ``n`` in ``d`` dimensions.

Segment ``l`` lives on ``[τ_l, τ_{l+1}]`` with duration ``h_l = τ_{l+1} − τ_l`` and intrinsic
parameter ``u = (t − τ_l)/h_l`` (paper, eq. 2).
"""

from __future__ import annotations

import warnings
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_float_array, check_rtol, strictly_increasing
from .bernstein import bernstein_basis, derivative_matrix, elevation_matrix, hodograph_gram
from .exceptions import InvalidInputError

__all__ = ["PiecewiseBezier"]

# Relative slack when deciding whether a time lies inside the horizon (rounding of t0 + sum h).
_TIME_SLACK = 1e-12


_X16, _W16 = np.polynomial.legendre.leggauss(16)
_X8, _W8 = np.polynomial.legendre.leggauss(8)
_MAX_LEVELS = 60  # bisections of one segment; 2^-60 of a segment is below any time resolution


def _adaptive_length(
    hod: NDArray[np.float64], durations: NDArray[np.float64], rtol: float
) -> float:
    """``Σ_l h_l ∫_0^1 ||hodograph_l(u)|| du`` by vectorised adaptive bisection (see
    :meth:`PiecewiseBezier.arc_length`)."""
    deg = hod.shape[1] - 1
    seg = np.arange(hod.shape[0])
    lo = np.zeros(seg.size)
    hi = np.ones(seg.size)
    total_time = float(durations.sum())
    accepted = 0.0
    x = np.concatenate([_X16, _X8])
    for _ in range(_MAX_LEVELS):
        half = 0.5 * (hi - lo)
        u = (lo + hi)[:, None] * 0.5 + half[:, None] * x[None, :]  # (I, 24)
        basis = bernstein_basis(deg, u.ravel()).reshape(*u.shape, deg + 1)
        vel = np.einsum("iqj,ijd->iqd", basis, hod[seg])
        speed = np.sqrt(np.einsum("iqd,iqd->iq", vel, vel))
        scale = half * durations[seg]  # dt = h du, du = half dx
        q16 = scale * (speed[:, :16] @ _W16)
        q8 = scale * (speed[:, 16:] @ _W8)
        err = np.abs(q16 - q8)
        estimate = accepted + float(q16.sum())
        share = rtol * estimate * (2.0 * scale / total_time)  # tolerance ∝ the piece's time
        ok = err <= share
        accepted += float(q16[ok].sum())
        if ok.all():
            return accepted
        seg, lo, hi = seg[~ok], lo[~ok], hi[~ok]
        mid = 0.5 * (lo + hi)
        seg = np.concatenate([seg, seg])
        lo, hi = np.concatenate([lo, mid]), np.concatenate([mid, hi])
    warnings.warn(
        f"arc_length did not reach rtol={rtol:g} after {_MAX_LEVELS} bisections "
        f"({seg.size} pieces left); the value may be off by up to {err[~ok].sum():.3g} m",
        RuntimeWarning,
        stacklevel=3,
    )
    return accepted + float(q16[~ok].sum())


class PiecewiseBezier:
    """A trajectory made of ``k`` Bézier segments of degree ``n`` in ``d`` dimensions.

    Parameters
    ----------
    control_points : array_like, shape (k, n+1, d)
        Control points ``Q_i^(l)`` of every segment [m].
    breakpoints : array_like, shape (k+1,)
        Strictly increasing segment boundary times ``τ_0 < … < τ_k`` [s].
    copy : bool, keyword-only
        Copy the inputs (default). With ``copy=False`` the arrays are used as given (they
        must already be float64) and made read-only.

    Notes
    -----
    The arrays exposed by :attr:`control_points` and :attr:`breakpoints` are read-only; build a
    new trajectory to change them. The curve need not be continuous at the joints: BTD
    repairs a discontinuous original (the paper's ``H`` terms).

    Examples
    --------
    >>> import numpy as np
    >>> traj = PiecewiseBezier.line([0.0, 0.0], [14.0, 0.0], 0.0, 14.0, k=7)
    >>> traj(7.0)
    array([7., 0.])
    >>> traj.derivative()(3.0)
    array([1., 0.])
    """

    __slots__ = ("_breakpoints", "_control_points", "_durations")

    def __init__(
        self, control_points: ArrayLike, breakpoints: ArrayLike, *, copy: bool = True
    ) -> None:
        cp = as_float_array(control_points, "control_points", ndim=3)
        bp = as_float_array(breakpoints, "breakpoints", ndim=1)
        k, n1, d = cp.shape
        if k < 1 or n1 < 1 or d < 1:
            raise InvalidInputError(
                f"control_points must have shape (k, n+1, d) with k, n+1, d >= 1, got {cp.shape}"
            )
        if bp.shape != (k + 1,):
            raise InvalidInputError(
                f"breakpoints must have shape (k+1,) = ({k + 1},) for k = {k} segments, "
                f"got {bp.shape}"
            )
        strictly_increasing(bp, "breakpoints")
        if copy:
            cp = cp.copy()
            bp = bp.copy()
        cp.setflags(write=False)
        bp.setflags(write=False)
        self._control_points = cp
        self._breakpoints = bp
        durations = np.diff(bp)
        durations.setflags(write=False)
        self._durations = durations

    @classmethod
    def _trusted(
        cls,
        control_points: NDArray[np.float64],
        breakpoints: NDArray[np.float64],
        durations: NDArray[np.float64] | None = None,
    ) -> PiecewiseBezier:
        """``PiecewiseBezier(control_points, breakpoints, copy=False)`` without its checks,
        for the library's own hot paths (a deformation's result, a planner cycle), whose
        arrays are float64 of the right shapes, finite, with increasing breakpoints. The
        arrays are shared and marked read-only; ``durations``, when given, must be the
        breakpoints' differences (else they are computed as ``np.diff`` does). Equal,
        attribute by attribute, to the checked constructor (tests/test_trajectory.py)."""
        out = object.__new__(cls)
        if durations is None:
            durations = breakpoints[1:] - breakpoints[:-1]  # np.diff's own subtraction
        for a in (control_points, breakpoints, durations):
            a.setflags(write=False)
        out._control_points = control_points
        out._breakpoints = breakpoints
        out._durations = durations
        return out

    def __reduce__(self) -> tuple[type[PiecewiseBezier], tuple[NDArray, NDArray]]:
        # rebuilt through the constructor: validated and read-only again after unpickling
        return (PiecewiseBezier, (self._control_points, self._breakpoints))

    # ------------------------------------------------------------------ properties
    @property
    def control_points(self) -> NDArray[np.float64]:
        """Control points, shape (k, n+1, d), read-only [m]."""
        return self._control_points

    @property
    def breakpoints(self) -> NDArray[np.float64]:
        """Segment boundary times, shape (k+1,), read-only [s]."""
        return self._breakpoints

    @property
    def durations(self) -> NDArray[np.float64]:
        """Segment durations ``h_l``, shape (k,) [s]."""
        return self._durations

    @property
    def k(self) -> int:
        """Number of segments."""
        return self._control_points.shape[0]

    @property
    def degree(self) -> int:
        """Degree ``n`` of every segment."""
        return self._control_points.shape[1] - 1

    @property
    def dim(self) -> int:
        """Spatial dimension ``d``."""
        return self._control_points.shape[2]

    @property
    def t0(self) -> float:
        """Start time [s]."""
        return float(self._breakpoints[0])

    @property
    def tf(self) -> float:
        """End time [s]."""
        return float(self._breakpoints[-1])

    def __repr__(self) -> str:
        return (
            f"PiecewiseBezier(k={self.k}, degree={self.degree}, dim={self.dim}, "
            f"t=[{self.t0:g}, {self.tf:g}] s)"
        )

    # ------------------------------------------------------------------ evaluation
    def locate(self, t: ArrayLike) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
        """Segment index and intrinsic parameter of each time.

        Parameters
        ----------
        t : array_like, shape (m,)
            Times in ``[t0, tf]`` [s]. A joint time belongs to the later segment, except
            ``tf`` which belongs to the last one.

        Returns
        -------
        segment : ndarray of int, shape (m,)
        u : ndarray, shape (m,)
            In ``[0, 1]``.
        """
        times = as_float_array(t, "t", ndim=(0, 1))
        times = np.atleast_1d(times)
        bp = self._breakpoints
        slack = _TIME_SLACK * max(1.0, abs(bp[0]), abs(bp[-1]))
        if times.size and (times.min() < bp[0] - slack or times.max() > bp[-1] + slack):
            bad = times[(times < bp[0] - slack) | (times > bp[-1] + slack)]
            raise InvalidInputError(
                f"time {bad[0]!r} s is outside the trajectory's horizon [{bp[0]!r}, {bp[-1]!r}] s"
            )
        seg = np.clip(np.searchsorted(bp, times, side="right") - 1, 0, self.k - 1)
        u = np.clip((times - bp[seg]) / self._durations[seg], 0.0, 1.0)
        return seg, u

    @overload
    def __call__(self, t: float) -> NDArray[np.float64]: ...
    @overload
    def __call__(self, t: ArrayLike) -> NDArray[np.float64]: ...

    def __call__(self, t: ArrayLike) -> NDArray[np.float64]:
        """Evaluate the trajectory (eq. 2).

        Parameters
        ----------
        t : float or array_like, shape (m,)
            Times [s] within the horizon.

        Returns
        -------
        ndarray, shape (d,) for scalar ``t``, else (m, d)
        """
        scalar = np.ndim(t) == 0
        seg, u = self.locate(t)
        basis = bernstein_basis(self.degree, u)  # (m, n+1)
        out = np.einsum("mi,mid->md", basis, self._control_points[seg])
        return out[0] if scalar else out

    def derivative(self, order: int = 1) -> PiecewiseBezier:
        """Time derivative as a piecewise Bézier trajectory (the hodograph).

        Parameters
        ----------
        order : int
            Derivative order ``r ≥ 0``.

        Returns
        -------
        PiecewiseBezier
            Degree ``max(n − r, 0)``, in units per s^r. Beyond the degree it is identically 0.
        """
        if not isinstance(order, (int, np.integer)) or order < 0:
            raise InvalidInputError(f"order must be a non-negative integer, got {order!r}")
        if order == 0:
            return self
        n = self.degree
        mats = np.stack([derivative_matrix(n, h, order) for h in self._durations])  # (k, ., n+1)
        cp = np.einsum("lij,ljd->lid", mats, self._control_points)
        return PiecewiseBezier(cp, self._breakpoints, copy=False)

    def hodograph_control_points(self, order: int = 1) -> NDArray[np.float64]:
        """Control points of the ``order``-th time derivative, shape (k, n−order+1, d)."""
        return self.derivative(order).control_points

    def sample(self, num: int = 200) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Uniformly spaced samples over the horizon.

        Parameters
        ----------
        num : int
            Number of samples, ``≥ 2``.

        Returns
        -------
        times : ndarray, shape (num,) [s]
        points : ndarray, shape (num, d)
        """
        if num < 2:
            raise InvalidInputError(f"num must be at least 2, got {num}")
        times = np.linspace(self.t0, self.tf, int(num))
        return times, self(times)

    def arc_length(self, rtol: float = 1e-10, *, nodes: int | None = None) -> float:
        """Arc length ``∫ ||α'(t)|| dt`` [m] by adaptive Gauss–Legendre quadrature.

        The speed is the square root of a polynomial, smooth except where it nearly vanishes
        (a near-cusp), so every segment is bisected until a 16-node rule and an 8-node rule
        agree on each piece within its share of the tolerance.

        Parameters
        ----------
        rtol : float
            Relative tolerance of the result (default ``1e-10``): the sum of the per-piece
            error estimates ``|Q16 − Q8|`` (pessimistic, since the 16-node value is kept) is
            at most ``rtol`` times the length. At least ``1e-15``.
        nodes : int, optional, keyword-only
            A fixed Gauss–Legendre rule with this many nodes per segment instead (no error
            control; the behaviour of earlier versions).

        Raises
        ------
        InvalidInputError
            ``rtol`` not a finite number in ``[1e-15, 1)`` or ``nodes < 1``.
        """
        if self.degree == 0:
            return 0.0
        hod = self.derivative(1).control_points  # (k, n, d)
        if nodes is not None:
            if int(nodes) < 1:
                raise InvalidInputError(f"nodes must be >= 1, got {nodes!r}")
            x, w = np.polynomial.legendre.leggauss(int(nodes))
            basis = bernstein_basis(hod.shape[1] - 1, 0.5 * (x + 1.0))
            speed = np.linalg.norm(np.einsum("qi,lid->lqd", basis, hod), axis=2)
            return float(np.sum(0.5 * self._durations[:, None] * w[None, :] * speed))
        return _adaptive_length(hod, self._durations, check_rtol(rtol))

    def derivative_energy(self, order: int = 0) -> float:
        """``∫ ||α^(r)(t)||² dt`` over the horizon, exact (segment by segment) [m²·s^(1−2r)].

        From the Gram matrix of the ``r``-th hodograph (:func:`~btd_qp.bernstein.hodograph_gram`);
        derivatives that jump at the joints are integrated per segment.
        """
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 0:
            raise InvalidInputError(f"order must be a non-negative integer, got {order!r}")
        unit = hodograph_gram(self.degree, int(order), 1.0)
        scale = self._durations ** (1 - 2 * int(order))
        cp = self._control_points
        return float(np.einsum("l,lid,ij,ljd->", scale, cp, unit, cp))

    def curvature(self, t: ArrayLike) -> NDArray[np.float64]:
        """Signed curvature ``κ = (x'y'' − y'x'') / ||α'||³`` of a 2D trajectory [1/m].

        Parameters
        ----------
        t : float or array_like, shape (m,)

        Returns
        -------
        ndarray, shape (m,) (or scalar). ``inf`` where the speed vanishes with nonzero
        cross product, ``nan`` where both vanish.
        """
        if self.dim != 2:
            raise InvalidInputError(
                f"curvature is defined here for 2D trajectories, dim={self.dim}"
            )
        v = np.atleast_2d(self.derivative(1)(t))
        a = np.atleast_2d(self.derivative(2)(t))
        cross = v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]
        speed = np.linalg.norm(v, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            kappa = cross / speed**3
        return kappa[0] if np.ndim(t) == 0 else kappa

    def joint_jumps(self, order: int = 0) -> NDArray[np.float64]:
        """Jump of the ``order``-th time derivative at each joint: right limit − left limit.

        Returns
        -------
        ndarray, shape (k−1, d)
            Zero rows mean the trajectory is C^order at that joint.
        """
        cp = self.derivative(order).control_points
        return cp[1:, 0, :] - cp[:-1, -1, :]

    # ------------------------------------------------------------------ transforms
    def with_control_points(self, control_points: ArrayLike) -> PiecewiseBezier:
        """Same breakpoints, new control points of shape (k, n+1, d)."""
        cp = as_float_array(control_points, "control_points", shape=self._control_points.shape)
        return PiecewiseBezier(cp, self._breakpoints, copy=False)

    def shifted(self, dt: float) -> PiecewiseBezier:
        """The same trajectory, delayed by ``dt`` seconds."""
        return PiecewiseBezier(self._control_points, self._breakpoints + float(dt))

    def elevate(self, degree: int) -> PiecewiseBezier:
        """Exact degree elevation to ``degree ≥ n`` (same curve, more control points)."""
        if degree < self.degree:
            raise InvalidInputError(f"cannot elevate degree {self.degree} to {degree}")
        mat = elevation_matrix(self.degree, degree - self.degree)
        cp = np.einsum("ij,ljd->lid", mat, self._control_points)
        return PiecewiseBezier(cp, self._breakpoints, copy=False)

    def fig3_target_times(self) -> NDArray[np.float64]:
        """Target instants of the paper's section V layout, shape (k,) [s].

        One target per segment: the start of the first segment, the middle of every inner
        segment, and the end of the last one. For :meth:`through_points` on uniformly spaced
        times these are exactly the times of the predicted points.
        """
        bp = self._breakpoints
        if self.k == 1:
            raise InvalidInputError("the Fig. 3 layout needs at least 2 segments")
        mids = 0.5 * (bp[1:-2] + bp[2:-1])
        return np.concatenate(([bp[0]], mids, [bp[-1]]))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_nodes(cls, control_points: ArrayLike, breakpoints: ArrayLike) -> PiecewiseBezier:
        """Alias of the constructor, for symmetry with the ``bezier`` package."""
        return cls(control_points, breakpoints)

    @classmethod
    def line(
        cls,
        start: ArrayLike,
        end: ArrayLike,
        t0: float,
        tf: float,
        k: int,
        degree: int = 2,
    ) -> PiecewiseBezier:
        """Constant-velocity straight line from ``start`` at ``t0`` to ``end`` at ``tf``.

        Parameters
        ----------
        start, end : array_like, shape (d,)
        t0, tf : float
            Times [s], ``t0 < tf``.
        k : int
            Number of equal-duration segments.
        degree : int
            Degree of every segment (control points equally spaced along the line).
        """
        p0 = as_float_array(start, "start", ndim=1)
        p1 = as_float_array(end, "end", shape=p0.shape)
        if int(k) < 1 or int(degree) < 1:
            raise InvalidInputError(f"k and degree must be >= 1, got k={k}, degree={degree}")
        bp = np.linspace(float(t0), float(tf), int(k) + 1)
        strictly_increasing(bp, "breakpoints")
        s = (np.arange(k)[:, None] + np.linspace(0.0, 1.0, degree + 1)[None, :]) / k  # (k, n+1)
        cp = p0 + s[..., None] * (p1 - p0)
        return cls(cp, bp, copy=False)

    @classmethod
    def through_points(
        cls, points: ArrayLike, times: ArrayLike, degree: int = 2
    ) -> PiecewiseBezier:
        """Trajectory built on a sequence of predicted points (the paper's section V layout).

        With ``m`` points at times ``t_0 < … < t_{m−1}``: ``k = m`` quadratic segments with
        joints midway in time between consecutive points (``τ = t_0, (t_0+t_1)/2, …,
        t_{m−1}``), and every control point on the polyline: inner segment ``l`` has
        ``J_{l−1}, P_l, J_l`` where the joint point ``J_l`` lies on the edge ``P_l P_{l+1}``
        (its midpoint for uniform times); the first and last segments run from ``P_0`` and to
        ``P_{m−1}`` with equally spaced control points. The result is C1 in time, starts at
        ``P_0``, ends at ``P_{m−1}``, and passes through every ``P_l`` when the points are
        collinear and uniformly spaced in time (Fig. 3); in general it is a smooth quadratic
        approximation of the polyline (corners are cut).

        Parameters
        ----------
        points : array_like, shape (m, d), ``m ≥ 2``
        times : array_like, shape (m,), strictly increasing [s]
        degree : int
            ``2`` (the paper), higher (exact degree elevation of the quadratic), or ``1``
            (the polyline itself, ``k = m − 1`` segments with breakpoints at ``times``).
        """
        pts = as_float_array(points, "points", ndim=2)
        ts = as_float_array(times, "times", ndim=1)
        m = pts.shape[0]
        if m < 2:
            raise InvalidInputError(f"need at least 2 points, got {m}")
        if ts.shape != (m,):
            raise InvalidInputError(f"times must have shape ({m},), got {ts.shape}")
        strictly_increasing(ts, "times")
        if degree == 1:
            cp = np.stack([pts[:-1], pts[1:]], axis=1)
            return cls(cp, ts, copy=False)
        if degree < 1:
            raise InvalidInputError(f"degree must be >= 1, got {degree}")
        bp = np.concatenate(([ts[0]], 0.5 * (ts[:-1] + ts[1:]), [ts[-1]]))
        h = np.diff(bp)  # (m,)
        # Joint J_l between segments l and l+1 lies on edge P_l P_{l+1}. Inner joints split
        # the edge in the ratio h_l : h_{l+1}, which makes the curve C1 in time; the first and
        # last joints are placed so that the end segments have equally spaced control points.
        edge = pts[1:] - pts[:-1]  # (m-1, d)
        frac = h[:-1] / (h[:-1] + h[1:])  # (m-1,) position of J_l along the edge
        if m == 2:
            frac[:] = 0.5
        else:
            frac[0] = 2 * h[0] / (h[1] + 2 * h[0])
            frac[-1] = 1.0 - 2 * h[-1] / (h[-2] + 2 * h[-1])
        joints = pts[:-1] + frac[:, None] * edge
        q0 = np.concatenate((pts[:1], joints))
        q2 = np.concatenate((joints, pts[-1:]))
        q1 = pts.copy()
        q1[0] = 0.5 * (pts[0] + joints[0])
        q1[-1] = 0.5 * (joints[-1] + pts[-1])
        cp = np.stack([q0, q1, q2], axis=1)
        traj = cls(cp, bp, copy=False)
        return traj.elevate(degree) if degree > 2 else traj
