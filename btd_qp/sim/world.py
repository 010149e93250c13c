"""The section-VI world: a walled room, pool-ball obstacles, a disc robot and its goals.

The paper's Fig. 4 shows a four-sided 2-D room with five moving obstacles that "follow linear
trajectories ... going from side to side of the environment, simulating a rebound in a pool
table", and a robot that reaches goal 1 and then goal 2. This module models exactly that:

* the room is the axis-aligned box ``[0, width] × [0, height]`` [m];
* every obstacle is a disc moving in a straight line at constant speed and reflecting
  specularly off the walls (the velocity component normal to the wall changes sign, the speed
  is kept). Obstacles do **not** bounce off each other: the paper mentions rebounds off the
  sides only, so obstacles pass through one another (they may overlap each other, never the
  walls). That also keeps each obstacle's motion independent of the others and exactly
  computable;
* the robot is a disc whose motion the control loop (:mod:`btd_qp.sim.loop`) integrates.

Reflection is event based: within a step an obstacle flies to the first wall contact, reflects,
and continues for the rest of the step, any number of times, so it never leaves the room
however long the step is.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import ConfigurationError

__all__ = [
    "ObstacleField",
    "Scenario",
    "ScenarioConfig",
    "default_scenario",
    "random_scenario",
]

FloatArray = NDArray[np.float64]

#: Default side of the square room [m] (the paper's Fig. 4 resembles a 20 m × 20 m room).
ROOM_SIZE = 20.0


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ConfigurationError(message)


def _finite_positive(value: float, name: str) -> None:
    _require(
        isinstance(value, (int, float, np.floating, np.integer))
        and np.isfinite(value)
        and value > 0,
        f"{name} must be a finite positive number, got {value!r}",
    )


def _range(value: tuple[float, float], name: str) -> None:
    _require(
        len(value) == 2 and all(np.isfinite(v) for v in value),
        f"{name} must be a (low, high) pair of finite numbers, got {value!r}",
    )
    lo, hi = value
    _require(lo > 0, f"{name} low end must be positive, got {lo!r}")
    _require(hi >= lo, f"{name} must satisfy low <= high, got {value!r}")


@dataclass(frozen=True)
class ScenarioConfig:
    """Parameters of a section-VI scenario and of its random generator.

    Defaults resemble the paper's Fig. 4: a 20 m × 20 m room, five obstacles, a robot that
    crosses the room to goal 1 and then to goal 2.

    Parameters
    ----------
    width, height : float
        Room size [m]; the room is ``[0, width] × [0, height]``.
    n_obstacles : int
        Number of moving obstacles (the paper: 5).
    obstacle_radius : (float, float)
        Range the obstacles' radii are drawn from, uniformly [m].
    obstacle_speed : (float, float)
        Range the obstacles' speeds are drawn from, uniformly [m/s]; the direction is uniform.
    robot_radius : float
        Radius of the robot disc [m].
    n_goals : int
        Number of goals the robot visits in order (the paper: 2).
    goal_margin : float
        Minimum distance between a goal and a wall, and between the robot's start and a wall
        [m] (random scenarios).
    start_clearance : float
        Minimum free gap between the robot and any obstacle at ``t = 0`` [m] (random
        scenarios; any scenario must have a positive gap).
    min_goal_distance : float
        Minimum distance between consecutive waypoints (start, goal 1, goal 2, ...) [m] in
        random scenarios, so the goals lie in opposite regions of the room.
    """

    width: float = 20.0
    height: float = 20.0
    n_obstacles: int = 5
    obstacle_radius: tuple[float, float] = (0.5, 1.0)
    obstacle_speed: tuple[float, float] = (0.5, 1.0)
    robot_radius: float = 0.4
    n_goals: int = 2
    goal_margin: float = 2.0
    start_clearance: float = 2.0
    min_goal_distance: float = 10.0

    def __post_init__(self) -> None:
        _finite_positive(self.width, "width")
        _finite_positive(self.height, "height")
        _finite_positive(self.robot_radius, "robot_radius")
        _require(
            isinstance(self.n_obstacles, (int, np.integer)) and self.n_obstacles >= 0,
            f"n_obstacles must be a non-negative integer, got {self.n_obstacles!r}",
        )
        _require(
            isinstance(self.n_goals, (int, np.integer)) and self.n_goals >= 1,
            f"n_goals must be a positive integer, got {self.n_goals!r}",
        )
        _range(self.obstacle_radius, "obstacle_radius")
        _range(self.obstacle_speed, "obstacle_speed")
        _finite_positive(self.goal_margin, "goal_margin")
        _require(
            np.isfinite(self.start_clearance) and self.start_clearance >= 0,
            f"start_clearance must be finite and non-negative, got {self.start_clearance!r}",
        )
        _require(
            np.isfinite(self.min_goal_distance) and self.min_goal_distance >= 0,
            f"min_goal_distance must be finite and non-negative, got {self.min_goal_distance!r}",
        )
        biggest = 2 * max(self.obstacle_radius[1], self.robot_radius, self.goal_margin)
        _require(
            biggest < min(self.width, self.height),
            f"the room ({self.width} m × {self.height} m) is too small for obstacles of radius "
            f"{self.obstacle_radius[1]} m, a robot of radius {self.robot_radius} m and a goal "
            f"margin of {self.goal_margin} m",
        )


def _readonly(values: ArrayLike, shape: tuple[int, ...], name: str) -> FloatArray:
    try:
        arr = np.array(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConfigurationError(f"{name} must be numeric, got {values!r}") from exc
    if arr.shape != shape:
        raise ConfigurationError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ConfigurationError(f"{name} contains NaN or infinity")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Scenario:
    """One concrete, validated initial condition of the world.

    Array fields accept any array_like and are stored as read-only float64 arrays.

    Parameters
    ----------
    robot_start : array_like, shape (2,)
        Initial robot position [m]; the robot starts at rest.
    goals : array_like, shape (g, 2)
        Goals, visited in order [m].
    obstacle_positions : array_like, shape (n, 2)
        Initial obstacle centres [m].
    obstacle_velocities : array_like, shape (n, 2)
        Initial obstacle velocities [m/s].
    obstacle_radii : array_like, shape (n,)
        Obstacle radii [m].
    robot_radius : float
        Robot radius [m].
    width, height : float
        Room size [m].
    seed : int or None
        Seed the scenario was generated from (``None`` for hand-made ones); informative only.

    Raises
    ------
    ConfigurationError
        Non-positive radii or room size, a goal or start whose robot disc would cross a wall,
        an obstacle crossing a wall, or the robot overlapping an obstacle at ``t = 0``.
    """

    robot_start: FloatArray
    goals: FloatArray
    obstacle_positions: FloatArray
    obstacle_velocities: FloatArray
    obstacle_radii: FloatArray
    robot_radius: float = 0.4
    width: float = ROOM_SIZE
    height: float = ROOM_SIZE
    seed: int | None = None

    def __post_init__(self) -> None:
        _finite_positive(self.width, "width")
        _finite_positive(self.height, "height")
        _finite_positive(self.robot_radius, "robot_radius")
        radii = np.array(self.obstacle_radii, dtype=np.float64).reshape(-1)
        n = radii.shape[0]
        goals = np.array(self.goals, dtype=np.float64)
        if goals.ndim == 1 and goals.shape == (2,):
            goals = goals[None, :]
        if goals.ndim != 2 or goals.shape[1] != 2 or goals.shape[0] < 1:
            raise ConfigurationError(f"goals must have shape (g, 2) with g >= 1, got {goals.shape}")
        object.__setattr__(self, "robot_start", _readonly(self.robot_start, (2,), "robot_start"))
        object.__setattr__(self, "goals", _readonly(goals, goals.shape, "goals"))
        object.__setattr__(self, "obstacle_radii", _readonly(radii, (n,), "obstacle_radii"))
        object.__setattr__(
            self,
            "obstacle_positions",
            _readonly(np.reshape(self.obstacle_positions, (-1, 2)), (n, 2), "obstacle_positions"),
        )
        object.__setattr__(
            self,
            "obstacle_velocities",
            _readonly(np.reshape(self.obstacle_velocities, (-1, 2)), (n, 2), "obstacle_velocities"),
        )
        object.__setattr__(self, "robot_radius", float(self.robot_radius))
        object.__setattr__(self, "width", float(self.width))
        object.__setattr__(self, "height", float(self.height))
        self._check_geometry()

    def _check_geometry(self) -> None:
        for i, r in enumerate(self.obstacle_radii):
            _require(r > 0, f"obstacle {i} has radius {r!r}; radii must be positive")
        r = self.robot_radius
        for name, p in [("robot start", self.robot_start)] + [
            (f"goal {j + 1}", g) for j, g in enumerate(self.goals)
        ]:
            _require(
                r <= p[0] <= self.width - r and r <= p[1] <= self.height - r,
                f"{name} at ({p[0]:g}, {p[1]:g}) m puts the robot disc (radius {r:g} m) inside or "
                f"beyond a wall of the {self.width:g} m × {self.height:g} m room",
            )
        for i, (p, ro) in enumerate(zip(self.obstacle_positions, self.obstacle_radii, strict=True)):
            _require(
                ro <= p[0] <= self.width - ro and ro <= p[1] <= self.height - ro,
                f"obstacle {i} at ({p[0]:g}, {p[1]:g}) m with radius {ro:g} m crosses a wall of "
                f"the {self.width:g} m × {self.height:g} m room",
            )
            gap = float(np.hypot(*(p - self.robot_start))) - ro - r
            _require(
                gap > 0,
                f"obstacle {i} at ({p[0]:g}, {p[1]:g}) m overlaps the robot's start "
                f"({self.robot_start[0]:g}, {self.robot_start[1]:g}) m (gap {gap:.3g} m)",
            )

    @property
    def n_obstacles(self) -> int:
        """Number of obstacles."""
        return int(self.obstacle_radii.shape[0])

    @property
    def obstacle_speeds(self) -> FloatArray:
        """Obstacle speeds, shape (n,) [m/s]."""
        return np.hypot(self.obstacle_velocities[:, 0], self.obstacle_velocities[:, 1])

    def replace(self, **changes: object) -> Scenario:
        """Return a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]

    def obstacle_field(self) -> ObstacleField:
        """Return the obstacles as a fresh, movable :class:`ObstacleField` at ``t = 0``."""
        return ObstacleField(
            self.obstacle_positions,
            self.obstacle_velocities,
            self.obstacle_radii,
            width=self.width,
            height=self.height,
        )

    def to_dict(self) -> dict[str, object]:
        """Plain-Python description (lists, floats), e.g. for JSON."""
        return {
            "robot_start": self.robot_start.tolist(),
            "goals": self.goals.tolist(),
            "obstacle_positions": self.obstacle_positions.tolist(),
            "obstacle_velocities": self.obstacle_velocities.tolist(),
            "obstacle_radii": self.obstacle_radii.tolist(),
            "robot_radius": self.robot_radius,
            "width": self.width,
            "height": self.height,
            "seed": self.seed,
        }


def _time_to_wall(p: float, v: float, lo: float, hi: float, other: float) -> float:
    """Time for a coordinate at ``p`` moving at ``v`` to reach ``lo`` or ``hi`` (``inf`` below
    1e-15 m/s, as in :meth:`ObstacleField._advance_one`), or ``other`` if that is sooner."""
    if v > 1e-15:
        t = max((hi - p) / v, 0.0)
    elif v < -1e-15:
        t = max((lo - p) / v, 0.0)
    else:
        return other
    return min(t, other)


@dataclass
class ObstacleField:
    """Discs moving in straight lines and reflecting specularly off the room's walls.

    Parameters
    ----------
    positions : array_like, shape (n, 2)
        Centres [m].
    velocities : array_like, shape (n, 2)
        Velocities [m/s].
    radii : array_like, shape (n,)
        Radii [m].
    width, height : float
        Room size [m].

    Attributes
    ----------
    time : float
        Time since the field was created [s].
    bounces : int
        Number of wall reflections so far (a corner hit counts once per wall).
    """

    positions: FloatArray
    velocities: FloatArray
    radii: FloatArray
    width: float = ROOM_SIZE
    height: float = ROOM_SIZE
    time: float = 0.0
    bounces: int = field(default=0)

    def __post_init__(self) -> None:
        self.positions = np.array(self.positions, dtype=np.float64).reshape(-1, 2)
        self.velocities = np.array(self.velocities, dtype=np.float64).reshape(-1, 2)
        self.radii = np.array(self.radii, dtype=np.float64).reshape(-1)
        n = self.radii.shape[0]
        if self.positions.shape != (n, 2) or self.velocities.shape != (n, 2):
            raise ConfigurationError(
                f"positions and velocities must have shape ({n}, 2), got "
                f"{self.positions.shape} and {self.velocities.shape}"
            )
        if (self.radii <= 0).any():
            raise ConfigurationError("obstacle radii must be positive")
        self._lo = self.radii[:, None] * np.ones(2)
        self._hi = np.array([self.width, self.height]) - self.radii[:, None]
        if (self._hi <= self._lo).any():
            raise ConfigurationError("an obstacle is too large for the room")
        outside = (self.positions < self._lo - 1e-12) | (self.positions > self._hi + 1e-12)
        if outside.any():
            i = int(np.argwhere(outside.any(axis=1))[0, 0])
            raise ConfigurationError(f"obstacle {i} starts across a wall")

    @property
    def n(self) -> int:
        """Number of obstacles."""
        return int(self.radii.shape[0])

    def step(self, dt: float) -> list[list[tuple[float, FloatArray, FloatArray]]]:
        """Advance every obstacle by ``dt`` seconds, reflecting off the walls exactly.

        Parameters
        ----------
        dt : float
            Duration [s], ``>= 0``.

        Returns
        -------
        list of list of (float, ndarray (2,), ndarray (2,))
            Per obstacle, the straight pieces of its motion during the step as
            ``(duration [s], start position [m], velocity [m/s])``; their durations sum to
            ``dt``. One piece when no wall was hit. Used for continuous collision checks.
        """
        if not (np.isfinite(dt) and dt >= 0):
            raise ConfigurationError(f"dt must be finite and non-negative, got {dt!r}")
        dt = float(dt)
        p, v = self.positions, self.velocities
        # Obstacles that reach no wall within the step fly straight: the first pass of
        # _advance_one on Python floats (the same IEEE arithmetic, without the per-call cost
        # of small numpy operations); the others go through the event loop.
        lo, hi = self._lo.tolist(), self._hi.tolist()
        pieces: list[list[tuple[float, FloatArray, FloatArray]]] = []
        bouncing = []
        for i, ((px, py), (vx, vy)) in enumerate(zip(p.tolist(), v.tolist(), strict=True)):
            if (
                _time_to_wall(
                    px, vx, lo[i][0], hi[i][0], _time_to_wall(py, vy, lo[i][1], hi[i][1], math.inf)
                )
                < dt
            ):
                pieces.append([])
                bouncing.append(i)
                continue
            if dt > 0:
                pieces.append([(dt, p[i].copy(), v[i].copy())])
            p[i] = (
                min(max(px + vx * dt, lo[i][0]), hi[i][0]),
                min(max(py + vy * dt, lo[i][1]), hi[i][1]),
            )
            if dt == 0:
                pieces.append([(0.0, p[i].copy(), v[i].copy())])
        for i in bouncing:
            pieces[i] = self._advance_one(i, dt)
        self.time += dt
        return pieces

    def _step_each(self, dt: float) -> list[list[tuple[float, FloatArray, FloatArray]]]:
        """:meth:`step` one obstacle at a time through the event loop (the reference)."""
        pieces = [self._advance_one(i, float(dt)) for i in range(self.n)]
        self.time += float(dt)
        return pieces

    def _advance_one(self, i: int, dt: float) -> list[tuple[float, FloatArray, FloatArray]]:
        p = self.positions[i].copy()
        v = self.velocities[i].copy()
        lo, hi = self._lo[i], self._hi[i]
        remaining = dt
        pieces: list[tuple[float, FloatArray, FloatArray]] = []
        # Each pass flies to the next wall contact (or to the end of the step) and reflects
        # the normal velocity component(s); a corner reflects both components at once.
        while True:
            t_hit = np.full(2, np.inf)
            for a in range(2):
                # Below 1e-15 m/s an axis cannot reach a wall within any sensible run
                # (the final clip absorbs its drift); the guard avoids dividing by ~0.
                if v[a] > 1e-15:
                    t_hit[a] = max((hi[a] - p[a]) / v[a], 0.0)
                elif v[a] < -1e-15:
                    t_hit[a] = max((lo[a] - p[a]) / v[a], 0.0)
            t_next = float(t_hit.min())
            if t_next >= remaining:
                pieces.append((remaining, p.copy(), v.copy()))
                p = p + v * remaining
                break
            pieces.append((t_next, p.copy(), v.copy()))
            p = p + v * t_next
            for a in range(2):
                # Same contact instant up to round-off: reflect this axis too (corner).
                if t_hit[a] - t_next <= 1e-12 * max(1.0, remaining):
                    p[a] = hi[a] if v[a] > 0 else lo[a]
                    v[a] = -v[a]
                    self.bounces += 1
            remaining -= t_next
        # Round-off can leave a point a hair outside; the contact positions are exact.
        self.positions[i] = np.clip(p, lo, hi)
        self.velocities[i] = v
        return [piece for piece in pieces if piece[0] > 0] or [(0.0, p.copy(), v.copy())]


def default_scenario() -> Scenario:
    """The fixed scenario resembling the paper's Fig. 4.

    A 20 m × 20 m room; the robot starts near the lower-left corner, goal 1 is on the right
    and goal 2 in the upper left, about 29 m of route in all (the paper's run lasts 25 s).
    Five obstacles of radius 0.6–1 m move at 0.6–1 m/s on courses that cross the robot's
    route to both goals, so both goals need avoidance manoeuvres.

    The layout was picked by hand among random ones with this start and these goals (see
    ``docs/simulation.md``); the Monte Carlo statistics are on random scenarios, never on
    this one.

    Returns
    -------
    Scenario
    """
    return Scenario(
        robot_start=np.array([3.0, 3.0]),
        goals=np.array([[17.0, 7.0], [6.0, 16.0]]),
        obstacle_positions=np.array(
            [[11.4, 4.2], [6.3, 14.3], [5.8, 6.2], [13.2, 7.0], [9.9, 6.5]]
        ),
        obstacle_velocities=np.array(
            [[-0.47, 0.86], [0.82, 0.39], [-0.44, 0.47], [0.95, -0.13], [-0.58, 0.48]]
        ),
        obstacle_radii=np.array([0.7, 1.0, 0.6, 0.7, 0.7]),
        robot_radius=0.4,
        width=20.0,
        height=20.0,
        seed=None,
    )


def random_scenario(
    seed: int | np.random.SeedSequence, config: ScenarioConfig | None = None
) -> Scenario:
    """Draw a random scenario, deterministically from ``seed``.

    The robot's start and the goals are drawn ``goal_margin`` from the walls and
    ``min_goal_distance`` apart (consecutive ones), so goals lie in different regions of the
    room; obstacles are placed uniformly inside the walls at least ``start_clearance`` from the
    robot's start disc, with uniformly drawn radii, speeds and headings.

    Parameters
    ----------
    seed : int or numpy.random.SeedSequence
        Source of all randomness (a :class:`numpy.random.Generator` is built from it).
    config : ScenarioConfig, optional
        Sizes and ranges; the defaults resemble the paper's Fig. 4.

    Returns
    -------
    Scenario

    Raises
    ------
    ConfigurationError
        If no valid layout is found in 1000 attempts (e.g. ``min_goal_distance`` larger than
        the room allows).
    """
    cfg = config if config is not None else ScenarioConfig()
    rng = np.random.default_rng(seed)
    m = cfg.goal_margin
    lo = np.array([m, m])
    hi = np.array([cfg.width - m, cfg.height - m])

    waypoints: list[FloatArray] = [rng.uniform(lo, hi)]
    for _ in range(cfg.n_goals):
        for _attempt in range(1000):
            candidate = rng.uniform(lo, hi)
            if np.hypot(*(candidate - waypoints[-1])) >= cfg.min_goal_distance:
                waypoints.append(candidate)
                break
        else:
            raise ConfigurationError(
                f"could not place goals {cfg.min_goal_distance} m apart inside a "
                f"{cfg.width} m × {cfg.height} m room with margin {m} m"
            )
    start = waypoints[0]

    radii = rng.uniform(*cfg.obstacle_radius, size=cfg.n_obstacles)
    speeds = rng.uniform(*cfg.obstacle_speed, size=cfg.n_obstacles)
    headings = rng.uniform(0.0, 2 * np.pi, size=cfg.n_obstacles)
    positions = np.empty((cfg.n_obstacles, 2))
    for i, r in enumerate(radii):
        for _attempt in range(1000):
            p = rng.uniform([r, r], [cfg.width - r, cfg.height - r])
            if np.hypot(*(p - start)) - r - cfg.robot_radius >= cfg.start_clearance:
                positions[i] = p
                break
        else:
            raise ConfigurationError(
                f"could not place obstacle {i} {cfg.start_clearance} m clear of the robot's start"
            )
    velocities = speeds[:, None] * np.column_stack([np.cos(headings), np.sin(headings)])
    seed_value = int(seed) if isinstance(seed, (int, np.integer)) else None
    return Scenario(
        robot_start=start,
        goals=np.array(waypoints[1:]),
        obstacle_positions=positions,
        obstacle_velocities=velocities,
        obstacle_radii=radii,
        robot_radius=cfg.robot_radius,
        width=cfg.width,
        height=cfg.height,
        seed=seed_value,
    )
