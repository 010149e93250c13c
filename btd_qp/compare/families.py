"""Seeded BTD problem generators for the solver comparison.

Four families, from the paper's own problem to problems only a conic solver can take:

``square``
    The paper's BTD (section V): degree ``n = 2``, ``k`` segments built by
    :meth:`~btd_qp.PiecewiseBezier.through_points` on ``k`` predicted points, one hard target
    per segment at :meth:`~btd_qp.PiecewiseBezier.fig3_target_times`. ``A`` is square
    (docs/design.md, fact 1): the constraints alone fix ``ε``.
``freedom``
    Degree ``n = 3``, a target in every second segment, all targets soft
    (``soft_weight``), start position pinned: the cost decides the answer.
``linear``
    ``freedom`` plus a box velocity bound (``constraints.VelocityBound(v, norm="inf")``) and
    a lateral corridor (``constraints.Corridor``): a QP with inequalities.
``conic``
    ``freedom`` plus a curvature bound and a length bound (``constraints.CurvatureBound``,
    ``constraints.LengthBound``): second-order cones.

Every problem is a pure function of ``(family, k, seed)`` through
``numpy.random.default_rng(seed)``. Bounds are set *between* the value the reference
trajectory needs (``ε = 0`` stays feasible, so the problem is feasible) and the value the
unconstrained solution needs (so the bound binds): see :func:`binding_bound`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import ConfigurationError, InvalidInputError
from ..plugin import Constraint
from ..problem import DeformationLayout, DeformationProblem
from ..qp import ConvexProgram, build_program, effective_weights
from ..trajectory import PiecewiseBezier

__all__ = [
    "FAMILIES",
    "Family",
    "PluginSpec",
    "ProblemSpec",
    "binding_bound",
    "family_available",
    "make_problem",
    "resolve_families",
]

#: Sampling period of the predicted points [s] (the paper's T = 2 s).
PERIOD_S = 2.0
#: Nominal forward speed of the reference trajectories [m/s].
SPEED_M_S = 1.0
#: Weight of the soft targets of the families with freedom [1/s].
SOFT_WEIGHT = 10.0
#: Where a bound sits between what the reference needs (0) and what the free solution needs (1).
BIND_FRACTION = 0.5


@dataclass(frozen=True)
class PluginSpec:
    """A constraint plugin by name, so that problems pickle without the plugin objects.

    Attributes
    ----------
    name : str
        Class name in the ``constraints`` package, e.g. ``"VelocityBound"``.
    kwargs : dict
        Constructor arguments (numbers and lists only).
    """

    name: str
    kwargs: dict[str, Any] = field(default_factory=dict)

    def build(self) -> Constraint:
        """Instantiate the plugin."""
        module = importlib.import_module("btd_qp.constraints")
        return getattr(module, self.name)(**self.kwargs)


@dataclass(frozen=True)
class ProblemSpec:
    """One comparison problem, as plain data (picklable, cheap to ship to workers).

    Attributes
    ----------
    family : str
        Name of its :class:`Family` (a key of :data:`FAMILIES`).
    k : int
        Number of segments.
    seed : int
        Seed of ``numpy.random.default_rng`` that generated it.
    control_points : ndarray, shape (k, n+1, d)
        Reference control points [m].
    breakpoints : ndarray, shape (k+1,)
        Segment boundary times [s].
    target_times : ndarray, shape (m,)
        Target instants [s].
    targets : ndarray, shape (m, d)
        Target points [m].
    soft_weight : float or None
        Weight of every target [1/s] (``None``: hard targets).
    pin_start : bool
        Whether the start position is pinned (docs/design.md, fact 7).
    plugins : tuple of PluginSpec
        The constraint plugins of the problem, by name.
    info : dict
        Bounds chosen and how (for the report).
    """

    family: str
    k: int
    seed: int
    control_points: NDArray[np.float64]
    breakpoints: NDArray[np.float64]
    target_times: NDArray[np.float64]
    targets: NDArray[np.float64]
    soft_weight: float | None = None
    pin_start: bool = False
    plugins: tuple[PluginSpec, ...] = ()
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def degree(self) -> int:
        """Degree ``n`` of the segments."""
        return int(self.control_points.shape[1] - 1)

    @property
    def m(self) -> int:
        """Number of targets."""
        return int(self.target_times.shape[0])

    @property
    def label(self) -> str:
        """Short identifier, e.g. ``"square/k=64/seed=0"``."""
        return f"{self.family}/k={self.k}/seed={self.seed}"

    def trajectory(self) -> PiecewiseBezier:
        """The reference trajectory ``α``."""
        return PiecewiseBezier(self.control_points, self.breakpoints)

    def constraints(self) -> list[Constraint]:
        """Fresh plugin instances."""
        return [p.build() for p in self.plugins]

    def layout_options(self) -> dict[str, Any]:
        """Options of :class:`~btd_qp.DeformationOperator` / ``deform`` for this problem."""
        opts: dict[str, Any] = {"pin_start": self.pin_start}
        if self.soft_weight is not None:
            opts["soft_weight"] = self.soft_weight
        return opts

    def problem(self, constraints: Sequence[Constraint] | None = None) -> DeformationProblem:
        """The :class:`~btd_qp.DeformationProblem`, target weights of the plugins applied."""
        cons = self.constraints() if constraints is None else list(constraints)
        base = None if self.soft_weight is None else np.full(self.m, float(self.soft_weight))
        weights = effective_weights(self.m, cons, base)
        layout = DeformationLayout(
            self.breakpoints,
            self.target_times,
            self.degree,
            pin_start=self.pin_start,
            target_weights=weights,
        )
        return DeformationProblem(self.trajectory(), self.target_times, self.targets, layout=layout)

    def program(self) -> ConvexProgram:
        """The assembled :class:`~btd_qp.qp.ConvexProgram` (what every QP/conic method solves)."""
        cons = self.constraints()
        return build_program(self.problem(cons), cons)


@dataclass(frozen=True)
class Family:
    """A problem family of the comparison.

    Attributes
    ----------
    name : str
        Its key in :data:`FAMILIES`, as ``--families`` takes it.
    description : str
        One line for the report.
    plugins : tuple of str
        Class names it needs from the ``constraints`` package.
    equality_only : bool
        True when the closed form applies (no inequalities or cones).
    conic : bool
        True when it adds second-order cones (QP-only solvers cannot take it).
    """

    name: str
    description: str
    plugins: tuple[str, ...]
    equality_only: bool
    conic: bool


FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family(
            "square",
            "paper's BTD: n=2, one hard target per segment (Fig. 3 layout), A square",
            (),
            True,
            False,
        ),
        Family(
            "freedom",
            "n=3, a soft target every second segment, start pinned: the cost decides",
            (),
            True,
            False,
        ),
        Family(
            "linear",
            "freedom + box velocity bound (norm inf) + lateral corridor: QP with inequalities",
            ("VelocityBound", "Corridor"),
            False,
            False,
        ),
        Family(
            "conic",
            "freedom + curvature bound + length bound: second-order cones",
            ("CurvatureBound", "LengthBound"),
            False,
            True,
        ),
    )
}


def family_available(name: str) -> tuple[bool, str]:
    """Whether the plugins a family needs can be imported.

    Returns
    -------
    available : bool
    reason : str
        Empty when available, else what is missing (for the report).
    """
    family = FAMILIES[name]
    if not family.plugins:
        return True, ""
    try:
        module = importlib.import_module("btd_qp.constraints")
    except ImportError as exc:
        return False, f"family {name!r} skipped: cannot import constraints ({exc})"
    missing = [p for p in family.plugins if not hasattr(module, p)]
    if missing:
        return False, (
            f"family {name!r} skipped: the constraints package lacks {', '.join(missing)}"
        )
    return True, ""


def resolve_families(names: Sequence[str] | str | None) -> list[str]:
    """Validate family names (``None`` or ``"all"``: every family, in the canonical order).

    Raises
    ------
    InvalidInputError
        An unknown name; the message lists the valid ones.
    """
    if names is None or names == "all" or list(names) == ["all"]:
        return list(FAMILIES)
    if isinstance(names, str):
        names = [s.strip() for s in names.split(",") if s.strip()]
    out: list[str] = []
    for n in names:
        if n not in FAMILIES:
            raise InvalidInputError(
                f"unknown problem family {n!r}; valid families: {', '.join(FAMILIES)}"
            )
        if n not in out:
            out.append(n)
    if not out:
        raise InvalidInputError(f"no problem family given; valid families: {', '.join(FAMILIES)}")
    return out


# --------------------------------------------------------------------------- generators
def _reference_points(rng: np.random.Generator, k: int) -> tuple[NDArray, NDArray]:
    """``k`` predicted points every ``PERIOD_S`` along x, with a smooth lateral wave.

    Returns
    -------
    times : ndarray, shape (k,) [s]
    points : ndarray, shape (k, 2) [m]
    """
    times = PERIOD_S * np.arange(k, dtype=np.float64)
    # forward speed varies by ±10 %; the lateral wave has a period of 8–16 predicted points
    steps = SPEED_M_S * PERIOD_S * rng.uniform(0.9, 1.1, k - 1)
    x = np.concatenate(([0.0], np.cumsum(steps)))
    period = PERIOD_S * rng.uniform(8.0, 16.0)
    phase = rng.uniform(0.0, 2.0 * np.pi)
    y = 0.4 * np.sin(2.0 * np.pi * times / period + phase) - 0.4 * np.sin(phase)
    return times, np.c_[x, y]


def _lateral_pushes(rng: np.random.Generator, m: int, scale: float) -> NDArray[np.float64]:
    """Target displacements, mostly sideways like a repulsive field, shape (m, 2) [m]."""
    return np.c_[rng.normal(0.0, 0.15 * scale, m), rng.normal(0.0, scale, m)]


def _square(k: int, seed: int) -> ProblemSpec:
    rng = np.random.default_rng(seed)
    times, points = _reference_points(rng, k)
    traj = PiecewiseBezier.through_points(points, times)
    tt = traj.fig3_target_times()
    push = _lateral_pushes(rng, k, 0.8)
    push[0] = 0.0  # the robot's current position stays (docs/design.md, fact 7)
    return ProblemSpec(
        "square",
        k,
        seed,
        np.array(traj.control_points),
        np.array(traj.breakpoints),
        tt,
        traj(tt) + push,
    )


def _freedom(k: int, seed: int, family: str = "freedom") -> ProblemSpec:
    rng = np.random.default_rng(seed)
    times, points = _reference_points(rng, k)
    traj = PiecewiseBezier.through_points(points, times, degree=3)
    fig3 = traj.fig3_target_times()
    idx = np.arange(1, k, 2)  # every second segment; the start is pinned instead
    if idx[-1] != k - 1:
        idx = np.append(idx, k - 1)
    tt = fig3[idx]
    targets = traj(tt) + _lateral_pushes(rng, idx.size, 1.2)
    return ProblemSpec(
        family,
        k,
        seed,
        np.array(traj.control_points),
        np.array(traj.breakpoints),
        tt,
        targets,
        soft_weight=SOFT_WEIGHT,
        pin_start=True,
    )


def _free_solution(spec: ProblemSpec) -> tuple[DeformationProblem, NDArray[np.float64]]:
    """The problem without plugins and its closed-form solution ``x = ε.ravel()``."""
    from ..backends.kkt_ import KKTHandle

    problem = spec.problem([])
    sol = KKTHandle(build_program(problem, [])).solve()
    if sol.x is None:  # pragma: no cover - the families' layouts are regular
        raise ConfigurationError(f"{spec.label}: the unconstrained problem has no solution")
    return problem, sol.x


def binding_bound(
    problem: DeformationProblem,
    make: Callable[[float], Constraint],
    x_free: NDArray[np.float64],
    *,
    fraction: float = BIND_FRACTION,
    rtol: float = 1e-3,
) -> tuple[float, float, float]:
    """A bound value that keeps ``ε = 0`` feasible and cuts off the free solution.

    For a plugin family ``make(value)`` whose constraints loosen as ``value`` grows (a
    maximal speed, curvature, length, corridor half-width), find by bisection on the
    plugin's own convex terms the smallest value the reference satisfies (``v_ref``, at
    ``x = 0``) and the smallest one the unconstrained solution satisfies (``v_free``), and
    return ``v_ref + fraction (v_free − v_ref)``.

    Parameters
    ----------
    problem : DeformationProblem
    make : callable
        ``value -> Constraint``.
    x_free : ndarray, shape (n_vars,)
        Solution without the plugin.
    fraction : float
        In ``(0, 1)``.
    rtol : float
        Relative precision of the bisection.

    Returns
    -------
    value, v_ref, v_free : float

    Raises
    ------
    ConfigurationError
        When no value makes the reference feasible, or the free solution already satisfies
        every value the reference does (the bound cannot bind while staying feasible).
    """
    x_ref = np.zeros(problem.n_vars)

    def violation(value: float, x: NDArray[np.float64]) -> float:
        plugin = make(value)
        program = build_program(problem, [plugin])
        return program.violations(x).get(plugin.name, 0.0)

    def smallest_feasible(x: NDArray[np.float64]) -> float:
        hi = 1.0
        for _ in range(60):
            if violation(hi, x) <= 0.0:
                break
            hi *= 2.0
        else:
            return np.inf  # a part of the constraint that does not loosen with the value
        lo = hi / 2.0
        for _ in range(80):
            if violation(lo, x) > 0.0:
                break
            hi, lo = lo, lo / 2.0
        else:
            return 0.0
        while hi - lo > rtol * hi:
            mid = 0.5 * (lo + hi)
            if violation(mid, x) <= 0.0:
                hi = mid
            else:
                lo = mid
        return hi

    v_ref = smallest_feasible(x_ref)
    if not np.isfinite(v_ref):
        raise ConfigurationError("no bound value keeps the reference trajectory feasible")
    v_free = smallest_feasible(x_free)
    if not np.isfinite(v_free):
        # the free solution violates the plugin at every value: any feasible value binds
        return 2.0 * v_ref, v_ref, v_free
    if v_free <= v_ref * (1.0 + 10 * rtol):
        raise ConfigurationError(
            f"the unconstrained solution needs {v_free:.4g} and the reference {v_ref:.4g}: "
            "a bound cannot bind while keeping the problem feasible"
        )
    return v_ref + fraction * (v_free - v_ref), v_ref, v_free


def _with_bounds(
    k: int, seed: int, family: str, makers: dict[str, Callable[[float], PluginSpec]]
) -> ProblemSpec:
    base = _freedom(k, seed, family)
    problem, x_free = _free_solution(base)
    plugins: list[PluginSpec] = []
    info: dict[str, Any] = {}
    for name, maker in makers.items():

        def make(v: float, maker: Callable[[float], PluginSpec] = maker) -> Constraint:
            return maker(v).build()

        value, v_ref, v_free = binding_bound(problem, make, x_free)
        plugins.append(maker(value))
        info[name] = {"value": value, "reference_needs": v_ref, "free_solution_needs": v_free}
    return ProblemSpec(
        family,
        k,
        seed,
        base.control_points,
        base.breakpoints,
        base.target_times,
        base.targets,
        soft_weight=base.soft_weight,
        pin_start=base.pin_start,
        plugins=tuple(plugins),
        info=info,
    )


def _linear(k: int, seed: int) -> ProblemSpec:
    return _with_bounds(
        k,
        seed,
        "linear",
        {
            "VelocityBound.v_max [m/s]": lambda v: PluginSpec(
                "VelocityBound", {"v_max": v, "norm": "inf"}
            ),
            # |y| <= w: the lane the reference drives in, narrower than the free detour
            "Corridor half-width [m]": lambda w: PluginSpec(
                "Corridor", {"normals": [[0.0, 1.0], [0.0, -1.0]], "offsets": [w, w]}
            ),
        },
    )


def _conic(k: int, seed: int) -> ProblemSpec:
    return _with_bounds(
        k,
        seed,
        "conic",
        {
            "CurvatureBound.kappa_max [1/m]": lambda c: PluginSpec(
                "CurvatureBound", {"kappa_max": c}
            ),
            "LengthBound.max_length [m]": lambda L: PluginSpec("LengthBound", {"max_length": L}),
        },
    )


_GENERATORS: dict[str, Callable[[int, int], ProblemSpec]] = {
    "square": _square,
    "freedom": _freedom,
    "linear": _linear,
    "conic": _conic,
}


def make_problem(family: str, k: int, seed: int = 0) -> ProblemSpec:
    """Generate the problem ``(family, k, seed)``.

    Parameters
    ----------
    family : str
        One of :data:`FAMILIES`.
    k : int
        Number of segments, ``≥ 4``.
    seed : int
        Seed of ``numpy.random.default_rng``.

    Raises
    ------
    InvalidInputError
        Unknown family or ``k < 4``.
    ConfigurationError
        The family's plugins are missing, or no binding-but-feasible bound exists.
    """
    resolve_families([family])
    if not isinstance(k, (int, np.integer)) or k < 4:
        raise InvalidInputError(f"k must be an integer >= 4, got {k!r}")
    ok, reason = family_available(family)
    if not ok:
        raise ConfigurationError(reason)
    return _GENERATORS[family](int(k), int(seed))
