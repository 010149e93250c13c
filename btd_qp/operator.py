"""The precomputed solution map of a fixed layout — the paper's offline ``D⁻¹``.

For a fixed degree, breakpoints, target times and options, the KKT matrix ``D`` is fixed
(docs/design.md, fact 4), so the deformation is a linear map of the data:
``ε = G_v v + G_Q Q`` with ``v = T − α(t_j)`` the field of vectors and ``Q`` the reference
control points (through the ``H`` terms). Once ``G_v, G_Q`` are known a deformation is one
small matrix product, and many deformations batch into one product.
"""

from __future__ import annotations

from typing import Unpack

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_float_array
from .exceptions import ConfigurationError, InvalidInputError, SingularLayoutError
from .kkt import ACCURACY_TOL, Accuracy, KKTSystem
from .options import LayoutKeywords, LayoutOptions
from .problem import DeformationLayout
from .trajectory import PiecewiseBezier

__all__ = ["DeformationOperator"]

# A dense solution map above this many entries would need gigabytes: use deform(method="kkt").
_MAX_MAP_ENTRIES = 50_000_000


class DeformationOperator:
    """Solution map of BTD for one layout, precomputed once.

    Parameters
    ----------
    breakpoints : array_like, shape (k+1,)
        Segment boundary times [s].
    target_times : array_like, shape (m,)
        Instants of the target points [s].
    degree : int
        Degree ``n`` of the segments.
    options : LayoutOptions, optional, keyword-only
        The layout options (:class:`~btd_qp.options.LayoutOptions`).
    **keywords
        The same options as keywords (``continuity``, ``fix_end_velocity``, ``pin_start``,
        ``target_weights``, ``soft_weight``, …), not together with ``options``.

    Examples
    --------
    >>> import numpy as np
    >>> from btd_qp import PiecewiseBezier, DeformationOperator
    >>> traj = PiecewiseBezier.through_points(np.c_[np.arange(8) * 2.0, np.zeros(8)],
    ...                                       np.arange(8) * 2.0)
    >>> op = DeformationOperator(traj.breakpoints, traj.fig3_target_times())
    >>> vectors = np.zeros((8, 2)); vectors[3] = [0.0, 1.0]
    >>> eps = op.apply(vectors)                 # (8, 3, 2) control-point displacements
    >>> deformed = traj.with_control_points(traj.control_points + eps)
    >>> bool(np.allclose(deformed(6.0), [6.0, 1.0]))
    True
    """

    __slots__ = ("_g_q", "_k_q", "accuracy", "g_s", "g_v", "kkt", "layout")

    def __init__(
        self,
        breakpoints: ArrayLike,
        target_times: ArrayLike,
        degree: int = 2,
        *,
        options: LayoutOptions | None = None,
        **keywords: Unpack[LayoutKeywords],
    ) -> None:
        opts = LayoutOptions.resolve(options, keywords, where="operator")
        self._init_from_layout(DeformationLayout(breakpoints, target_times, degree, options=opts))

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, object]:
        # Only the layout and the maps apply() needs: the factorisation is rebuilt (O(k)),
        # G_Q and K_Q (N × N) again on first use, so pickles stay small.
        return {"layout": self.layout, "g_v": self.g_v, "g_s": self.g_s, "accuracy": self.accuracy}

    def __setstate__(self, state: dict[str, object]) -> None:
        layout = state["layout"]
        assert isinstance(layout, DeformationLayout)
        self.layout = layout
        self.kkt = KKTSystem(layout)
        for name in ("g_v", "g_s"):
            arr = np.array(state[name], dtype=np.float64)
            arr.setflags(write=False)
            setattr(self, name, arr)
        self.accuracy = float(state["accuracy"])  # type: ignore[arg-type]
        self._g_q = None
        self._k_q = None

    @classmethod
    def from_layout(cls, layout: DeformationLayout) -> DeformationOperator:
        """Operator of an existing :class:`~btd_qp.problem.DeformationLayout`."""
        self = cls.__new__(cls)
        self._init_from_layout(layout)
        return self

    def _init_from_layout(self, layout: DeformationLayout) -> None:
        N, m = layout.n_control, layout.m
        if N * (m + N) > _MAX_MAP_ENTRIES:
            raise ConfigurationError(
                f"the dense solution map of this layout would have {N * (m + N):,} entries; "
                "for very large k use btd_qp.deform(..., method='kkt'), which factorises the "
                "banded KKT system instead"
            )
        self.layout = layout
        self.kkt = KKTSystem(layout)
        top_v, bottom_v = self.kkt.target_rhs()
        top_s, bottom_s = self.kkt.start_rhs()
        x, acc = self.kkt.solve_checked(
            np.concatenate([top_v, top_s], axis=1),
            np.concatenate([bottom_v, bottom_s], axis=1),
            columns="sum",
        )
        if acc.worst > ACCURACY_TOL:
            self._refuse(acc, "the field of vectors")
        g_v = np.ascontiguousarray(x[:N, :m])
        g_s = np.ascontiguousarray(x[:N, m:])
        for arr in (g_v, g_s):
            arr.setflags(write=False)
        self.g_v: NDArray[np.float64] = g_v
        self.g_s: NDArray[np.float64] = g_s
        self.accuracy: float = acc.worst
        # G_Q (N × N) is only needed by deform(); built on first use (apply() never pays it)
        self._g_q: NDArray[np.float64] | None = None
        self._k_q: NDArray[np.float64] | None = None

    def _refuse(self, acc: Accuracy, what: str) -> None:
        lay = self.layout
        labels = []
        for j in acc.columns[:6]:
            j = int(j)
            if what == "the field of vectors" and j < lay.m:
                labels.append(
                    f"target {j} at t = {lay.target_times[j]:.12g} s "
                    f"(segment {int(lay.target_segments[j])})"
                )
        rows = [lay.row_label(int(i)) for i in acc.rows[:4]]
        close = lay.closest_targets()
        raise SingularLayoutError(
            f"this layout is numerically singular: the precomputed response to {what} misses "
            f"its constraints by {acc.primal:.2g} (stationarity {acc.dual:.2g}) relative to the "
            f"problem's scale, above the tolerance {ACCURACY_TOL:g}"
            + (f"; inaccurate for {', '.join(labels)}" if labels else "")
            + (f"; worst rows: {'; '.join(rows)}" if rows else "")
            + (f"; nearly coincident: {' and '.join(close)}" if close else "")
            + ". Targets nearly at the same instant or too many targets in one segment cause "
            "this: merge or move them, make them soft, or raise the degree.",
            offending=labels or rows,
        )

    @property
    def g_q(self) -> NDArray[np.float64]:
        """``G_Q``, shape (N, N): response to the reference control points (via ``H``).

        Raises
        ------
        SingularLayoutError
            The response cannot be computed to :data:`~btd_qp.kkt.ACCURACY_TOL`.
        """
        if self._g_q is None:
            lay = self.layout
            x, acc = self.kkt.solve_checked(*self.kkt.structural_rhs(), columns="sum")
            if acc.worst > ACCURACY_TOL:
                self._refuse(acc, "the reference's control points (joint rows)")
            g_q = self.kkt.reference_from_structural(x[: lay.n_control])
            # New control points P = Q + ε = G_v T + K_Q Q, with v = T − J Q (J sparse).
            k_q = np.eye(lay.n_control) + g_q - np.asarray((lay.J.T @ self.g_v.T).T)
            for arr in (g_q, k_q):
                arr.setflags(write=False)
            self._g_q, self._k_q = g_q, k_q
        return self._g_q

    # ------------------------------------------------------------------ properties
    @property
    def k(self) -> int:
        """Number of segments."""
        return self.layout.k

    @property
    def degree(self) -> int:
        """Degree ``n``."""
        return self.layout.degree

    @property
    def m(self) -> int:
        """Number of targets."""
        return self.layout.m

    def __repr__(self) -> str:
        lay = self.layout
        return (
            f"DeformationOperator(k={lay.k}, degree={lay.degree}, m={lay.m}, "
            f"options={lay.options!r})"
        )

    # ------------------------------------------------------------------ application
    def _vectors(self, vectors: ArrayLike, check: bool) -> NDArray[np.float64]:
        m = self.layout.m
        if not check:
            return np.asarray(vectors, dtype=np.float64)
        try:
            raw = np.asarray(vectors)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(
                f"vectors must be a numeric array of shape (..., m, d) with m = {m}; got a "
                f"{type(vectors).__name__} that is not one (ragged?)"
            ) from exc
        if raw.dtype.kind not in "iuf":
            why = "complex values are not displacements" if raw.dtype.kind == "c" else "not numbers"
            raise InvalidInputError(
                f"vectors must be real numbers of shape (..., m, d) with m = {m}, got dtype "
                f"{raw.dtype} ({why})"
            )
        v = raw.astype(np.float64, copy=False)
        if v.ndim < 2 or v.shape[-2] != m or v.shape[-1] < 1:
            raise InvalidInputError(
                f"vectors must have shape (..., m, d) with m = {m} and d >= 1, got {v.shape}"
            )
        if not np.isfinite(v).all():
            raise InvalidInputError("vectors contain NaN or infinity")
        return v

    def _start_change(
        self, start_change: ArrayLike | None, lead: tuple[int, ...], d: int, check: bool
    ) -> NDArray[np.float64] | None:
        r1 = self.g_s.shape[1]
        if start_change is None:
            return None
        if self.layout.hold_start is None:
            raise ConfigurationError(
                "start_change needs the layout option hold_start (e.g. hold_start=2)"
            )
        s = np.asarray(start_change, dtype=np.float64)
        if check:
            s = as_float_array(start_change, "start_change", ndim=range(2, 2 + len(lead) + 1))
            if s.shape[-2:] != (r1, d):
                raise InvalidInputError(
                    f"start_change must have shape (..., r+1, d) = (..., {r1}, {d}), got {s.shape}"
                )
            try:
                np.broadcast_shapes(s.shape[:-2], lead)
            except ValueError as exc:
                raise InvalidInputError(
                    f"start_change's leading shape {s.shape[:-2]} does not broadcast to the "
                    f"vectors' {lead}"
                ) from exc
        return s

    def apply(
        self,
        vectors: ArrayLike,
        *,
        start_change: ArrayLike | None = None,
        check: bool = True,
    ) -> NDArray[np.float64]:
        """Control-point displacements for a field of vectors (eqs. 9–12 solved).

        Exact for a reference that already satisfies the continuity constraints (as every
        :meth:`PiecewiseBezier.through_points`/:meth:`~PiecewiseBezier.line` does); use
        :meth:`deform` otherwise.

        Parameters
        ----------
        vectors : array_like, shape (..., m, d)
            Displacements ``v_j = T_j − α(t_j)`` [m], batched over leading axes.
        start_change : array_like, shape (..., r+1, d), optional, keyword-only
            With ``hold_start = r``: the change of the start state (position [m], velocity
            [m/s], acceleration [m/s²], …) — the wanted values minus the reference's own at
            ``τ_0``. Default: no change. Leading axes broadcast against the vectors'.
        check : bool, keyword-only
            Validate shape and finiteness (default). Disable only in trusted hot loops.

        Returns
        -------
        ndarray, shape (..., k, n+1, d)
        """
        v = self._vectors(vectors, check)
        lay = self.layout
        m, N = lay.m, lay.n_control
        d = v.shape[-1]
        lead = v.shape[:-2]
        s = self._start_change(start_change, lead, d, check)
        # one product of the per-coordinate map with all coordinates at once:
        # ε[b] = G_v v[b] for every batch entry b (no Kronecker matrix, nothing cached)
        if not lead:
            eps = self.g_v @ v
        else:
            eps = np.matmul(self.g_v, v.reshape(-1, m, d)).reshape((*lead, N, d))
        if s is not None:
            eps = eps + np.matmul(self.g_s, s)
        return eps.reshape((*lead, lay.k, lay.degree + 1, d))

    def deform(
        self,
        trajectory: PiecewiseBezier,
        targets: ArrayLike,
        *,
        start_state: ArrayLike | None = None,
    ) -> PiecewiseBezier:
        """Deformed trajectory through ``targets`` (general case, discontinuous originals too).

        Parameters
        ----------
        trajectory : PiecewiseBezier
            Reference with this operator's breakpoints (any time offset is *not* allowed:
            use :meth:`PiecewiseBezier.shifted` to align) and degree.
        targets : array_like, shape (m, d)
            Target points [m].
        start_state : array_like, shape (r+1, d), optional, keyword-only
            With ``hold_start = r``: the deformed curve's derivatives of orders ``0 … r`` at
            ``τ_0`` (position [m], velocity [m/s], acceleration [m/s²], …). Default: the
            reference's own.

        Returns
        -------
        PiecewiseBezier
        """
        return PiecewiseBezier(
            self.deform_control_points(trajectory, targets, start_state=start_state),
            trajectory.breakpoints,
            copy=False,
        )

    def deform_control_points(
        self,
        trajectory: PiecewiseBezier,
        targets: ArrayLike,
        *,
        start_state: ArrayLike | None = None,
    ) -> NDArray[np.float64]:
        """New control points ``Q + ε = G_v T + K_Q Q + G_s s``, shape (k, n+1, d)."""
        lay = self.layout
        if not isinstance(trajectory, PiecewiseBezier):
            raise InvalidInputError(
                f"trajectory must be a PiecewiseBezier, got {type(trajectory).__name__}"
            )
        if trajectory.degree != lay.degree or trajectory.k != lay.k:
            raise InvalidInputError(
                f"trajectory has k={trajectory.k}, degree={trajectory.degree}; this operator "
                f"was built for k={lay.k}, degree={lay.degree}"
            )
        bp = trajectory.breakpoints
        if (
            bp is not lay.breakpoints
            and not np.array_equal(bp, lay.breakpoints)
            and not np.allclose(bp, lay.breakpoints, rtol=1e-12, atol=1e-12 * np.abs(bp).max())
        ):
            raise InvalidInputError(
                "trajectory breakpoints differ from the operator's; build the operator on the "
                "same breakpoints (or on relative times and use trajectory.shifted(-t0))"
            )
        tg = as_float_array(targets, "targets", shape=(lay.m, trajectory.dim))
        q = trajectory.control_points.reshape(-1, trajectory.dim)
        if self._k_q is None:
            self.g_q  # noqa: B018 - builds G_Q and K_Q
        assert self._k_q is not None
        new = self.g_v @ tg + self._k_q @ q
        if start_state is not None:
            new += self.g_s @ lay.start_change(trajectory, start_state)
        return new.reshape(trajectory.control_points.shape)
