"""The precomputed solution map of a fixed layout — the paper's offline ``D⁻¹``.

For a fixed degree, breakpoints, target times and options, the KKT matrix ``D`` is fixed
(docs/design.md, fact 4), so the deformation is a linear map of the data:
``ε = G_v v + G_Q Q`` with ``v = T − α(t_j)`` the field of vectors and ``Q`` the reference
control points (through the ``H`` terms). Once ``G_v, G_Q`` are known a deformation is one
small matrix product, and many deformations batch into one product.
"""

from __future__ import annotations

import math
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
_F64 = np.dtype(np.float64)
_isfinite = math.isfinite
_NDARRAY = np.ndarray
_HEAD = slice(None, -1)  # the rows of ε in G_v's product with a row of ones appended
# Batches are processed in chunks of this many deformations (input and output stay in cache).
_CHUNK = 1024
# Largest (G_v ⊗ I_d)ᵀ built for a batch; above it the per-coordinate product is used.
_KRON_BYTES = 256 * 1024


def _finite_result(result: NDArray[np.float64]) -> None:
    """Raise when finite but huge vectors made the displacements overflow."""
    with np.errstate(all="ignore"):
        ok = bool(np.isfinite(result).all())
    if not ok:
        raise InvalidInputError(
            "vectors are so large (~1e308) that the displacements overflow float64"
        )


class DeformationOperator:
    """Solution map of BTD for one layout, precomputed once.

    Parameters
    ----------
    breakpoints : array_like, shape (k+1,), or DeformationLayout
        Segment boundary times [s]; or the whole layout
        (:class:`~btd_qp.problem.DeformationLayout`), given alone: it fixes the target
        times, the degree and the options.
    target_times : array_like, shape (m,)
        Instants of the target points [s] (required with breakpoints).
    degree : int, optional
        Degree ``n`` of the segments (default 2).
    options : LayoutOptions, optional, keyword-only
        The layout options (:class:`~btd_qp.options.LayoutOptions`).
    **keywords
        The same options as keywords (``continuity``, ``fix_end_velocity``, ``pin_start``,
        ``target_weights``, ``soft_weight``, …), not together with ``options``.

    Raises
    ------
    InvalidInputError
        Malformed breakpoints or target times (as :class:`~btd_qp.problem.DeformationLayout`),
        or no target times with breakpoints.
    ConfigurationError
        A layout together with target times, a degree or options; bad options; a map too
        large to precompute.
    SingularLayoutError
        The layout's ``D`` is (numerically) singular.

    Examples
    --------
    >>> import numpy as np
    >>> from btd_qp import DeformationOperator
    >>> from btd_qp.examples import fig3_example
    >>> ex = fig3_example()  # the paper's Fig. 3 layout: 8 segments, 8 targets
    >>> op = DeformationOperator(ex.trajectory.breakpoints, ex.target_times)
    >>> eps = op.apply(ex.vectors)  # (8, 3, 2) control-point displacements
    >>> moved = ex.trajectory.with_control_points(ex.trajectory.control_points + eps)
    >>> bool(np.allclose(moved(ex.target_times), ex.targets))
    True
    >>> DeformationOperator(op.layout).g_v.shape  # the same map from the layout itself
    (24, 8)
    """

    __slots__ = (
        "_dot",
        "_g_aug",
        "_g_q",
        "_k_q",
        "_shape",
        "_shapes",
        "accuracy",
        "g_s",
        "g_v",
        "kkt",
        "layout",
    )

    def __init__(
        self,
        breakpoints: ArrayLike | DeformationLayout,
        target_times: ArrayLike | None = None,
        degree: int | None = None,
        *,
        options: LayoutOptions | None = None,
        **keywords: Unpack[LayoutKeywords],
    ) -> None:
        if isinstance(breakpoints, DeformationLayout):
            if target_times is not None or degree is not None or options is not None or keywords:
                raise ConfigurationError(
                    "DeformationOperator(layout) takes the layout alone: its target times, "
                    "degree and options are the layout's (layout.with_options(...) changes them)"
                )
            self._init_from_layout(breakpoints)
            return
        if target_times is None:
            raise InvalidInputError("target_times is required with breakpoints")
        opts = LayoutOptions.resolve(options, keywords, where="operator")
        n = 2 if degree is None else degree
        self._init_from_layout(DeformationLayout(breakpoints, target_times, n, options=opts))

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
        self._derived()

    def _derived(self) -> None:
        """``G_v`` with a row of ones (the finiteness check of apply) and the output shape."""
        g_aug = np.vstack([self.g_v, np.ones((1, self.layout.m))])
        g_aug.setflags(write=False)
        self._g_aug: NDArray[np.float64] = g_aug
        # the bound method: ndarray.dot is ~2x faster than the matmul ufunc at this size
        self._dot = g_aug.dot
        self._shape: tuple[int, int] = (self.layout.k, self.layout.degree + 1)
        self._shapes: dict[tuple[int, ...], tuple[tuple[int, int, int], bool]] = {}

    @classmethod
    def from_layout(cls, layout: DeformationLayout) -> DeformationOperator:
        """Operator of an existing :class:`~btd_qp.problem.DeformationLayout` (the same as
        ``DeformationOperator(layout)``)."""
        return cls(layout)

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
        self._derived()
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
    def _vectors(self, vectors: ArrayLike, check: bool, finite: bool = True) -> NDArray[np.float64]:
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
        if finite and not np.isfinite(v).all():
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
        out: NDArray[np.float64] | None = None,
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
        out : ndarray, shape (..., k, n+1, d), optional, keyword-only
            C-contiguous float64 array to write the result into (no allocation per call;
            batches are processed in cache-sized chunks).

        Returns
        -------
        ndarray, shape (..., k, n+1, d)
            ``out`` when given.

        Notes
        -----
        One deformation is one product with ``G_v`` extended by a row of ones, whose extra
        output (the column sums of ``v``) is the finiteness check: NaN or infinity anywhere in
        ``v`` makes it non-finite (an overflowing sum is re-checked exactly). A batch uses
        ``(G_v ⊗ I_d)ᵀ`` when that matrix is small (below 256 kB; built per call, never stored
        in pickles), otherwise the per-coordinate map for all coordinates at once. A single
        float64 field of a shape seen before takes a short path: one ``ndarray.dot``, the
        check on its extra row, one reshape (about 1.3–1.5× a bare ``G_v @ v``,
        ``benchmarks/bench_core.py``; a compiled kernel was not faster: numba's dispatch costs
        more than the product).
        """
        if start_change is None and out is None:
            try:  # (k, n+1, d) and d == 2 for an (m, d) array shape seen before
                shape, planar = self._shapes[vectors.shape]  # type: ignore[union-attr]
            except (KeyError, AttributeError):
                return self._apply_first(vectors, check)
            if type(vectors) is _NDARRAY and vectors.dtype is _F64:
                res = self._dot(vectors)  # (N+1, d): ε and the column sums of v
                # NaN/inf anywhere in v makes its column's sum, hence the total, non-finite
                # (two direct item() calls: cheaper than a bound method or a reduction)
                if check and not _isfinite(
                    res.item(-1) + res.item(-2) if planar else sum(res[-1].tolist())
                ):
                    self._vectors(vectors, True)  # raises unless a huge sum overflowed
                    _finite_result(res[_HEAD])
                return res[_HEAD].reshape(shape)
        return self._apply_general(vectors, start_change, check, out)

    def _apply_first(self, vectors: ArrayLike, check: bool) -> NDArray[np.float64]:
        """A single field of a new shape: remembered for the short path of :meth:`apply`."""
        v = vectors
        if type(v) is _NDARRAY and v.dtype is _F64 and v.ndim == 2:
            if v.shape[0] == self.layout.m and v.shape[1] > 0:
                d = v.shape[1]
                self._shapes[v.shape] = ((self._shape[0], self._shape[1], d), d == 2)
                return self.apply(v, check=check)
        return self._apply_general(v, None, check, None)

    def _apply_general(
        self,
        vectors: ArrayLike,
        start_change: ArrayLike | None,
        check: bool,
        out: NDArray[np.float64] | None,
    ) -> NDArray[np.float64]:
        v = self._vectors(vectors, check, finite=False)  # finiteness: per chunk, below
        lay = self.layout
        m, N = lay.m, lay.n_control
        d = v.shape[-1]
        lead = v.shape[:-2]
        shape = (*lead, lay.k, lay.degree + 1, d)
        if out is not None:
            if (
                not isinstance(out, np.ndarray)
                or out.shape != shape
                or out.dtype != np.float64
                or not out.flags.c_contiguous
                or not out.flags.writeable
            ):
                raise InvalidInputError(
                    f"out must be a writable C-contiguous float64 array of shape {shape}"
                )
        else:
            out = np.empty(shape)
        s = self._start_change(start_change, lead, d, check)
        batch = int(np.prod(lead, dtype=np.int64))
        flat_v = np.ascontiguousarray(v).reshape(batch, m * d)
        flat_out = out.reshape(batch, N * d)
        kron = self._kron(d)
        for lo in range(0, batch, _CHUNK):
            hi = min(lo + _CHUNK, batch)
            if kron is not None:
                np.matmul(flat_v[lo:hi], kron, out=flat_out[lo:hi])
            else:
                np.matmul(
                    self.g_v,
                    flat_v[lo:hi].reshape(hi - lo, m, d),
                    out=flat_out[lo:hi].reshape(hi - lo, N, d),
                )
            # NaN/inf make the sum non-finite (numpy's reduction: a BLAS dot would be
            # threaded, and with 2 BLAS threads on a loaded machine 20x slower); after the
            # product, so that the chunk is read from the cache, not from memory again
            if check and not _isfinite(float(flat_v[lo:hi].sum())):
                self._vectors(flat_v[lo:hi].reshape(hi - lo, m, d), True)  # exact: raises
                _finite_result(flat_out[lo:hi])
        if s is not None:
            eps = out.reshape((*lead, N, d))
            eps += np.matmul(self.g_s, s)
        return out

    def _kron(self, d: int) -> NDArray[np.float64] | None:
        """``(G_v ⊗ I_d)ᵀ`` (m·d × N·d) if below 256 kB, else None; built per call."""
        lay = self.layout
        if lay.m * lay.n_control * d * d * 8 > _KRON_BYTES:
            return None
        return np.kron(self.g_v, np.eye(d)).T.copy()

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
