"""The options of a BTD layout, validated once: :class:`LayoutOptions`.

Everything the KKT matrix ``D`` depends on besides the degree, the breakpoints and the target
times (docs/design.md, fact 4) is an option here: the continuity convention, the end
conditions, the target weights and extra quadratic costs. A :class:`LayoutOptions` is frozen
and checked at construction, so a layout, an operator or a compiled problem built from it never
meets an out-of-range value later. Checks that need the layout's sizes (the degree, ``k``,
``m``) are made by :class:`~btd_qp.problem.DeformationLayout`.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal, TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._validation import as_float_array, parameter_object, positive, read_only
from .exceptions import ConfigurationError, InvalidInputError

__all__ = ["Continuity", "EndVelocity", "LayoutKeywords", "LayoutOptions"]

Continuity = Literal["time", "parametric"]
EndVelocity = Literal["both", "start", "end", "none"]

# Relative tolerance of the symmetry / positive-semidefiniteness checks of extra cost blocks.
_PSD_TOL = 1e-10


class LayoutKeywords(TypedDict, total=False):
    """The keyword form of :class:`LayoutOptions` (for ``**options`` signatures)."""

    continuity: Continuity
    fix_end_velocity: bool | EndVelocity
    pin_start: bool
    pin_end: bool
    hold_start: int | None
    target_weights: float | ArrayLike | None
    soft_weight: float | None
    smoothness: Mapping[int, float] | Iterable[tuple[int, float]] | None
    extra_cost: ArrayLike | None


def _end_velocity(value: object) -> EndVelocity:
    if value is True:
        return "both"
    if value is False or value is None:
        return "none"
    if isinstance(value, str) and value in ("both", "start", "end", "none"):
        return value  # type: ignore[return-value]
    raise InvalidInputError(
        f"fix_end_velocity must be True, False, 'both', 'start', 'end' or 'none', got {value!r}"
    )


def _flag(value: object, name: str) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise InvalidInputError(f"{name} must be True or False, got {value!r}")


def _weights(value: object) -> NDArray[np.float64] | None:
    if value is None:
        return None
    if np.iscomplexobj(value):
        raise InvalidInputError(f"target_weights must be real, got {value!r}")
    w = as_float_array(value, "target_weights", ndim=(0, 1), finite=False).copy()
    if np.isnan(w).any() or (w < 0).any():
        raise InvalidInputError(
            f"target_weights must be >= 0 (inf: hard, 0: released), got {value!r}"
        )
    return read_only(w)


def _smoothness(value: object) -> tuple[tuple[int, float], ...]:
    """``{order: weight}`` or pairs → sorted pairs with summed weights, zero weights dropped."""
    if value is None:
        return ()
    items: Iterable[Any] = value.items() if isinstance(value, Mapping) else value  # type: ignore[assignment]
    try:
        pairs = [tuple(p) for p in items]
    except TypeError as exc:
        raise InvalidInputError(
            "smoothness must be a mapping {order: weight} or a sequence of (order, weight) "
            f"pairs, got {value!r}"
        ) from exc
    total: dict[int, float] = {}
    for pair in pairs:
        if len(pair) != 2:
            raise InvalidInputError(
                f"smoothness entries must be (order, weight) pairs, got {pair!r}"
            )
        order, weight = pair
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 0:
            raise InvalidInputError(
                f"smoothness order must be an integer >= 0 (2: acceleration), got {order!r}"
            )
        try:
            w = float(weight)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"smoothness weight must be a number, got {weight!r}") from exc
        if not np.isfinite(w) or w < 0:
            raise InvalidInputError(
                f"smoothness weight of order {int(order)} must be finite and >= 0, got {weight!r}"
            )
        if w > 0:
            total[int(order)] = total.get(int(order), 0.0) + w
    return tuple(sorted(total.items()))


def _extra_cost(value: object) -> NDArray[np.float64] | None:
    if value is None:
        return None
    blocks = as_float_array(value, "extra_cost", ndim=3).copy()
    if blocks.shape[1] != blocks.shape[2] or blocks.shape[1] < 2:
        raise InvalidInputError(
            f"extra_cost must have shape (k, n+1, n+1) (one block per segment), got {blocks.shape}"
        )
    scale = max(float(np.abs(blocks).max(initial=0.0)), np.finfo(float).tiny)
    if np.abs(blocks - blocks.transpose(0, 2, 1)).max(initial=0.0) > _PSD_TOL * scale:
        raise InvalidInputError("extra_cost blocks must be symmetric")
    low = np.linalg.eigvalsh(blocks).min(axis=1)
    bad = np.flatnonzero(low < -_PSD_TOL * scale)
    if bad.size:
        raise InvalidInputError(
            f"extra_cost block of segment {int(bad[0])} is not positive semidefinite "
            f"(smallest eigenvalue {low[bad[0]]:.3g}); a non-convex cost has no minimum"
        )
    return read_only(blocks)


@dataclass(frozen=True, eq=False)
class LayoutOptions:
    """Options of a BTD layout (everything ``D`` depends on besides degree, breakpoints, times).

    Parameters
    ----------
    continuity : {"time", "parametric"}
        ``"time"`` (default): C1 in time at the joints; ``"parametric"``: the paper's literal
        eq. (7) (docs/design.md, fact 2).
    fix_end_velocity : bool or {"both", "start", "end", "none"}
        Preserve the start and/or end velocity (eq. 8). ``True`` means ``"both"``.
    pin_start : bool
        Keep the start position, ``ε_0^(1) = 0`` (docs/design.md, fact 7).
    pin_end : bool
        Keep the end position, ``ε_n^(k) = 0``.
    hold_start : int, optional
        Hold the deformed curve's derivatives of orders ``0 … r`` at the start instant ``τ_0``
        to given values (``r = 2``: position, velocity and acceleration, which makes a
        receding-horizon executed path C²). The values are data of the problem
        (``start_state`` of :class:`~btd_qp.problem.DeformationProblem` and of the operator;
        default: the reference's own, i.e. no change). It replaces ``pin_start`` (which may
        not be combined with it) and, for ``r ≥ 1``, the start-velocity condition of
        ``fix_end_velocity``.
    target_weights : float or array_like, shape (m,), optional
        ``inf`` (default): hard targets (eq. 9); finite ``w > 0``: soft, adding
        ``w ||S_ε(α(t_j)) − T_j||²`` [1/s] to the cost; ``0``: released.
    soft_weight : float, optional
        Shorthand for ``target_weights=soft_weight`` (every target soft); not with
        ``target_weights``.
    smoothness : mapping {order: weight} or sequence of (order, weight), optional
        Extra cost ``Σ_r w_r ∫ ||Δ^(r)(t)||² dt`` over the horizon, with ``Δ`` the displacement
        curve (control points ``ε``) and ``Δ^(r)`` its ``r``-th time derivative on each segment
        [m²·s^(1−2r)·w_r]; ``w_r`` [s^(2r)] makes the term commensurate with the minimal-change
        cost ``∫ ||Δ||² dt``. Exact, from the Gram matrix of the ``r``-th hodograph.
        Weights of repeated orders add up.
    extra_cost : array_like, shape (k, n+1, n+1), optional
        Any further positive-semidefinite quadratic cost, block-diagonal per segment and
        identical per coordinate: ``Σ_l Σ_c ε_c^(l)ᵀ X_l ε_c^(l)`` [m²·s].

    Raises
    ------
    InvalidInputError
        A value of the wrong type or out of range.
    ConfigurationError
        Options that contradict each other.

    Examples
    --------
    >>> from btd_qp import LayoutOptions
    >>> opts = LayoutOptions(hold_start=2, pin_end=True, smoothness={2: 1e-2})
    >>> opts.fix_end_velocity, opts.smoothness
    ('both', ((2, 0.01),))
    """

    continuity: Continuity = "time"
    fix_end_velocity: EndVelocity | bool = "both"
    pin_start: bool = False
    pin_end: bool = False
    hold_start: int | None = None
    target_weights: NDArray[np.float64] | float | ArrayLike | None = None
    soft_weight: float | None = None
    smoothness: tuple[tuple[int, float], ...] | Mapping[int, float] = ()
    extra_cost: NDArray[np.float64] | ArrayLike | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        if self.continuity not in ("time", "parametric"):
            raise InvalidInputError(
                f"continuity must be 'time' or 'parametric', got {self.continuity!r}"
            )
        set_(self, "fix_end_velocity", _end_velocity(self.fix_end_velocity))
        set_(self, "pin_start", _flag(self.pin_start, "pin_start"))
        set_(self, "pin_end", _flag(self.pin_end, "pin_end"))
        hold = self.hold_start
        if hold is not None:
            if isinstance(hold, bool) or not isinstance(hold, (int, np.integer)) or hold < 0:
                raise InvalidInputError(
                    "hold_start must be None or an integer >= 0 (0: position, 1: and velocity, "
                    f"2: and acceleration), got {hold!r}"
                )
            set_(self, "hold_start", int(hold))
            if self.pin_start:
                raise ConfigurationError(
                    "pin_start=True and hold_start both fix the start position; drop pin_start "
                    "(hold_start keeps the reference's start position unless start_state says "
                    "otherwise)"
                )
        weights = _weights(self.target_weights)
        if self.soft_weight is not None:
            if weights is not None:
                raise ConfigurationError("give soft_weight or target_weights, not both")
            weights = _weights(positive(self.soft_weight, "soft_weight"))
            set_(self, "soft_weight", None)  # folded into target_weights
        set_(self, "target_weights", weights)
        set_(self, "smoothness", _smoothness(self.smoothness))
        set_(self, "extra_cost", _extra_cost(self.extra_cost))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_keywords(cls, options: Mapping[str, Any], where: str = "layout") -> LayoutOptions:
        """Options from keywords, with a clear error (and a suggestion) for an unknown name.

        Raises
        ------
        ConfigurationError
            A keyword that is not a layout option.
        """
        names = [f.name for f in dataclasses.fields(cls)]
        for key in options:
            if key not in names:
                close = difflib.get_close_matches(key, names, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise ConfigurationError(
                    f"unknown {where} option {key!r}{hint}; the layout options are "
                    f"{', '.join(names)}"
                )
        return cls(**options)

    @classmethod
    def resolve(
        cls, options: LayoutOptions | None, keywords: Mapping[str, Any], where: str = "layout"
    ) -> LayoutOptions:
        """``options`` or the keyword form (not both), as a :class:`LayoutOptions`."""
        given = parameter_object(options, LayoutOptions, keywords, name="options", what="layout")
        return cls.from_keywords(keywords, where) if given is None else given

    def replace(self, **changes: Any) -> LayoutOptions:
        """A copy with some options changed (validated again)."""
        current = self._fields()
        if "soft_weight" in changes and changes["soft_weight"] is not None:
            current["target_weights"] = None
        unknown = set(changes) - set(current)
        if unknown:
            return LayoutOptions.from_keywords(changes)  # raises with a suggestion
        current.update(changes)
        return LayoutOptions(**current)

    def with_plugin_options(self, updates: Mapping[str, Any], source: str) -> LayoutOptions:
        """Fold the layout options a plugin asks for (``Constraint.layout_options``) into these.

        ``smoothness`` terms add up and ``extra_cost`` blocks add up; any other option must
        either still have its default here or already have the plugin's value.

        Raises
        ------
        ConfigurationError
            The plugin sets an option these options already set differently, or an unknown one.
        """
        defaults = LayoutOptions()
        changes: dict[str, Any] = {}
        for key, value in updates.items():
            if key not in {f.name for f in dataclasses.fields(self)}:
                LayoutOptions.from_keywords({key: value}, where=f"{source}'s layout")
            if key == "smoothness":
                changes[key] = self.smoothness + _smoothness(value)
            elif key == "extra_cost":
                extra = _extra_cost(value)
                if extra is not None and self.extra_cost is not None:
                    if extra.shape != self.extra_cost.shape:
                        raise ConfigurationError(
                            f"{source}'s extra_cost has shape {extra.shape}, the layout's "
                            f"{self.extra_cost.shape}"
                        )
                    extra = extra + self.extra_cost
                changes[key] = extra if extra is not None else self.extra_cost
            else:
                new = LayoutOptions(**{key: value})
                mine, theirs = getattr(self, key), getattr(new, key)
                if _same(mine, theirs):
                    continue
                if not _same(mine, getattr(defaults, key)):
                    raise ConfigurationError(
                        f"{source} sets the layout option {key}={theirs!r}, but it is already "
                        f"{mine!r}"
                    )
                changes[key] = theirs
        return self.replace(**changes) if changes else self

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        # rebuilt through the constructor: validated, read-only arrays after unpickling
        return (_rebuild_options, (self._fields(),))

    def _fields(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    # ------------------------------------------------------------------ comparison
    def _key(self) -> tuple[Any, ...]:
        def freeze(a: NDArray[np.float64] | None) -> Any:
            return None if a is None else (a.shape, tuple(a.ravel().tolist()))

        return (
            self.continuity,
            self.fix_end_velocity,
            self.pin_start,
            self.pin_end,
            self.hold_start,
            freeze(self.target_weights),
            self.smoothness,
            freeze(self.extra_cost),
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LayoutOptions):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def __repr__(self) -> str:
        parts = []
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            default = f.default
            if _same(value, default) or (f.name == "fix_end_velocity" and value == "both"):
                continue
            parts.append(f"{f.name}={value!r}")
        return f"LayoutOptions({', '.join(parts)})"


def _rebuild_options(fields: dict[str, Any]) -> LayoutOptions:
    return LayoutOptions(**fields)


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if a is None or b is None:
            return False
        return bool(np.array_equal(np.asarray(a), np.asarray(b)))
    return a == b
