"""Run one of the project's planners as the controller of robot 0 of an IR-SIM world.

One step of :func:`run_world` (period ``dt`` = the world's ``step_time``):

1. the planner gets the Kalman estimates — robot and every circular obstacle, from IR-SIM's
   object states through :class:`btd_qp.sim.SensorSuite` (multi-rate, noisy, lossy; seeded
   per run) and :class:`btd_qp.sim.StateEstimator` — plus the static polygons and walls as
   tangent discs (:class:`~btd_qp.irsim.shapes.StaticShapes`), and robot 0's current IR-SIM
   goal; it returns a :class:`~btd_qp.pfp.Plan`;
2. the command: an ``omni`` robot gets the plan's velocity over the step,
   ``(r(t + dt) − r(t))/dt``, rotated into its body frame; a ``diff`` robot gets the
   ``(v, ω)`` of the project's unicycle tracking controller
   (:class:`btd_qp.sim.robot.UnicycleTracker`) from its estimated position and its heading
   (:func:`_track`); either is scaled into the robot's velocity window
   (``vel_min``/``vel_max`` and IR-SIM's acceleration window);
3. IR-SIM steps the world (its own kinematics and obstacle behaviours: ``dash``, ``wander``,
   ``rvo``, ``sfm``, …) and then **judges**: robot 0's ``collision`` flag is a collision,
   its ``arrive`` flag (IR-SIM's arrival test with the file's ``goal_threshold``, after the
   last goal) is success;
4. the sensors measure the new states and every filter steps.

The baselines ``rvo`` and ``sfm`` leave robot 0 to IR-SIM's own behaviour of that name
(which reads the true states of its neighbours: it is not given the noisy estimates), in the
same world, with the same seed.

The run ends at arrival, at the first collision or at the time limit. Metrics
(:class:`IRSimMetrics`): time to goal, minimum clearance (shapely distance between robot 0's
geometry and every other object's at every step), path length, maximum curvature and RMS
jerk of the executed path (:mod:`btd_qp.sim.metrics`), the planner's cycle time and IR-SIM's
own step time (wall clock).
"""

from __future__ import annotations

import contextlib
import math
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import ConfigurationError
from ..pfp import ObjectEstimate, PFPConfig
from ..sim.loop import PLANNER_NAMES, make_planner, simulation_pfp_config
from ..sim.metrics import max_curvature, path_length, rms_jerk
from ..sim.robot import TrackerGains, UnicycleTracker, reference_states
from ..sim.sensing import SensorConfig, SensorSuite, StateEstimator
from .shapes import StaticShapes
from .world import IRSimWorld, load_world

__all__ = [
    "BASELINE_NAMES",
    "IRSIM_PFP_SETTINGS",
    "IRSIM_PLANNERS",
    "PROJECT_PLANNERS",
    "IRSimMetrics",
    "IRSimRun",
    "planner_config",
    "run_world",
]

FloatArray = NDArray[np.float64]

#: The project's planners, driven through the adapter: those of :func:`make_planner`.
PROJECT_PLANNERS = PLANNER_NAMES
#: IR-SIM's own behaviours, driving robot 0 as baselines.
BASELINE_NAMES = ("rvo", "sfm")
#: Every planner name ``btd-qp irsim --planner`` accepts, in report order.
IRSIM_PLANNERS = PROJECT_PLANNERS + BASELINE_NAMES

#: PFPConfig values the adapter uses on top of :func:`btd_qp.sim.simulation_pfp_config`
#: (docs/irsim.md §7, "Planner settings"):
#:
#: * ``k_sigma`` 1: uncertainty circles of one standard deviation instead of two. The
#:   obstacle filters' velocity uncertainty does not fall below about 0.13 m/s (their
#:   white-noise-acceleration model, docs/simulation.md §2), so the 2σ circles of the
#:   prediction grow by about 0.26 m per second of horizon; in IR-SIM rooms a few metres
#:   across they closed passages and kept the robot off goals next to a parked obstacle.
#: * ``field_iterations`` 2 and ``displacement_time`` 0.7 s instead of 3 and 1 s: at most
#:   2 × ½ · 3 N · (0.7 s)² / 1 kg = 1.5 m of displacement at the force cap instead of 4.5 m.
#:   The iterated displacement is the repulsion's alone (the goal's pull enters only through
#:   the prediction), so every iteration moves a node further out of a passage flanked by
#:   obstacles, and at its entrance their backward components add up: with the preset the
#:   targets of the first seconds landed behind the robot, which stalled in front of a 2 m
#:   gap at a 0.8 m/s cruise (the tests' small world, every seed) and in front of the
#:   crossing hall's pillar.
IRSIM_PFP_SETTINGS: dict[str, float] = {
    "k_sigma": 1.0,
    "field_iterations": 2,
    "displacement_time": 0.7,
}

#: The planners' cruise speed ``max_attractive_force / damping_gain`` is capped at this
#: fraction of the robot's speed limit, so that a dodge still has speed to spare.
CRUISE_FRACTION = 0.8


@dataclass(frozen=True)
class IRSimMetrics:
    """Outcome and metrics of one run (IR-SIM's flags are the judge).

    Attributes
    ----------
    planner : str
        ``btd-pfp``, ``pfp``, ``khatib``, ``rvo`` or ``sfm``.
    world : str
        World name.
    seed : int
        Seed of the run (sensor noise, IR-SIM's generator, jitter).
    run_index : int
        Index within a batch.
    success : bool
        IR-SIM's arrival flag was raised with no collision before.
    collided : bool
        IR-SIM's collision flag of robot 0 was raised.
    collision_time : float
        Simulated time of the first collision [s] (NaN without).
    collision_with : str
        Names of the objects IR-SIM reported, ``;``-separated.
    end_reason : str
        ``"arrived"``, ``"collision"`` or ``"time limit"``.
    time : float
        Time to goal [s] (NaN unless arrived).
    duration : float
        Simulated time of the run [s].
    min_clearance : float
        Minimum over the steps of the distance between robot 0's geometry and any other
        object's [m] (0 at contact).
    path_length : float
        Length of the executed path [m].
    max_curvature : float
        Maximum curvature of the executed path, vertices at ≥ 0.5 m/s [1/m]
        (:func:`btd_qp.sim.metrics.max_curvature`).
    rms_jerk : float
        RMS jerk of the executed path [m/s³].
    cycle_time_median, cycle_time_p99 : float
        Wall time of the planner's cycle [s] (the behaviour's for ``rvo``/``sfm``).
    irsim_step_median : float
        Wall time of IR-SIM's ``env.step`` [s] (with the behaviour for ``rvo``/``sfm``).
    step_time : float
        The world's simulated step time [s] (the real-time budget of a cycle).
    n_cycles : int
        Number of control cycles.
    jitter : float
        Jitter radius of the obstacles' start positions [m].
    """

    planner: str
    world: str
    seed: int
    run_index: int
    success: bool
    collided: bool
    collision_time: float
    collision_with: str
    end_reason: str
    time: float
    duration: float
    min_clearance: float
    path_length: float
    max_curvature: float
    rms_jerk: float
    cycle_time_median: float
    cycle_time_p99: float
    irsim_step_median: float
    step_time: float
    n_cycles: int
    jitter: float

    #: Wall-clock fields (differ between identical runs).
    TIMING_FIELDS = ("cycle_time_median", "cycle_time_p99", "irsim_step_median")
    #: Fields that are not in ``metrics`` of the JSON record.
    RECORD_FIELDS = ("planner", "seed", "run_index", "success", "collided", "time")

    def to_dict(self) -> dict[str, Any]:
        """All fields as a plain dict."""
        return asdict(self)

    def deterministic_dict(self) -> dict[str, Any]:
        """All fields except the wall-clock ones, NaN as ``None`` (equal for equal seeds)."""
        return {
            k: (None if isinstance(v, float) and math.isnan(v) else v)
            for k, v in asdict(self).items()
            if k not in self.TIMING_FIELDS
        }

    def to_record(self) -> dict[str, Any]:
        """The JSON record: ``planner``, ``seed``, ``success``, ``collided``, ``time`` and
        every other field under ``metrics``."""
        d = asdict(self)
        record = {k: d.pop(k) for k in self.RECORD_FIELDS}
        record["metrics"] = d
        return record

    @classmethod
    def field_names(cls) -> list[str]:
        """Names of the fields, in CSV column order."""
        return [f.name for f in fields(cls)]


@dataclass
class IRSimRun:
    """Everything one run produced.

    Attributes
    ----------
    metrics : IRSimMetrics
        Outcome and metrics.
    times : ndarray, shape (K+1,)
        ``0, dt, …`` [s].
    robot_path : ndarray, shape (K+1, 2)
        Robot 0's true positions [m].
    robot_estimates : ndarray, shape (K+1, 4)
        Its filtered state ``[x, y, vx, vy]`` (empty for ``rvo``/``sfm``).
    obstacle_names : list of str
        The tracked (circular) obstacles, in estimator order.
    obstacle_paths : ndarray, shape (K+1, n, 2)
        Their true centres [m] (IR-SIM's states).
    obstacle_estimates : ndarray, shape (K+1, n, 4)
        Their filtered states (empty for ``rvo``/``sfm``).
    obstacle_covariances : ndarray, shape (K+1, n, 4, 4)
        Their covariances (empty unless recorded).
    clearances : ndarray, shape (K+1,)
        Distance to the nearest other object at each step [m].
    cycle_times, step_walltimes : ndarray, shape (K,)
        Wall times of the planner cycle and of ``env.step`` [s].
    animation : bytes or None
        The GIF of the run when it was rendered.
    """

    metrics: IRSimMetrics
    times: FloatArray
    robot_path: FloatArray
    robot_estimates: FloatArray
    obstacle_names: list[str]
    obstacle_paths: FloatArray
    obstacle_estimates: FloatArray
    obstacle_covariances: FloatArray
    clearances: FloatArray
    cycle_times: FloatArray
    step_walltimes: FloatArray
    animation: bytes | None = field(default=None, repr=False)


# --------------------------------------------------------------------------- helpers


def _xy(obj: Any) -> FloatArray:
    """Centre of an object's geometry (a circle's centre) [m]."""
    c = obj.centroid
    return np.array([float(c[0, 0]), float(c[1, 0])])


def _velocity_xy(obj: Any) -> FloatArray:
    v = obj.velocity_xy
    return np.array([float(v[0, 0]), float(v[1, 0])])


def speed_limit(robot: Any) -> float:
    """Translational speed robot 0 can reach in every direction it is commanded [m/s]."""
    vmax = np.asarray(robot.vel_max, dtype=np.float64).ravel()
    vmin = np.asarray(robot.vel_min, dtype=np.float64).ravel()
    if robot.kinematics == "omni":
        return float(min(vmax[0], -vmin[0], vmax[1], -vmin[1]))
    return float(vmax[0])


def planner_config(robot: Any, **overrides: Any) -> PFPConfig:
    """The :class:`~btd_qp.pfp.PFPConfig` the adapter gives the project's planners.

    :func:`btd_qp.sim.simulation_pfp_config` (the ``"simulation"`` preset,
    docs/simulation.md §4) with robot 0's radius, :data:`IRSIM_PFP_SETTINGS`, and the speed
    limit of the attraction (``max_speed``, Khatib's velocity-limited attraction) set to
    :data:`CRUISE_FRACTION` of the robot's speed limit (``vel_max``; for an ``omni`` robot the
    smaller component bound, reachable in every direction) when that is below the preset's.
    The gains and force caps are kept: lowering the attractive saturation instead would
    weaken the pull against the same repulsion and create local minima in narrow passages.

    Parameters
    ----------
    robot : IR-SIM object
        Robot 0 (its ``radius``, ``kinematics``, ``vel_max`` and ``vel_min`` are read).
    **overrides
        Any PFPConfig field, applied last.
    """
    base = simulation_pfp_config(float(robot.radius))
    preset = base.max_speed if base.max_speed is not None else math.inf
    top = base.max_attractive_force / base.damping_gain if base.max_attractive_force else math.inf
    cruise = min(preset, top, CRUISE_FRACTION * speed_limit(robot))
    settings: dict[str, Any] = {**IRSIM_PFP_SETTINGS, "max_speed": cruise}
    settings.update(overrides)
    return simulation_pfp_config(float(robot.radius), **settings)


def _scale_into(command: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """``s · command`` with the largest ``s ∈ [0, 1]`` inside ``[lo, hi]``; plain clipping
    when zero is outside the window (an acceleration window away from rest)."""
    if not ((lo <= 0).all() and (hi >= 0).all()):
        return np.clip(command, lo, hi)
    s = 1.0
    for c, a, b in zip(command, lo, hi, strict=True):
        if c > b:
            s = min(s, b / c)
        elif c < a:
            s = min(s, a / c)
    return command * max(s, 0.0)


def _world_to_body(theta: float, v: FloatArray) -> FloatArray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1]])


def _track(
    tracker: UnicycleTracker,
    position: FloatArray,
    theta: float,
    trajectory: Any,
    t: float,
    dt: float,
) -> tuple[float, float]:
    """The ``(v, ω)`` a differential-drive robot holds over ``[t, t + dt]`` to follow the plan.

    :class:`btd_qp.sim.robot.UnicycleTracker` (flatness feed-forward plus Kanayama-type
    feedback) on the plan's displacement, as :class:`btd_qp.sim.robot.UnicycleDrive` does,
    but sampled once per IR-SIM step, the only rate at which IR-SIM takes a command: the
    reference is read at the middle of the hold (the held command then moves the robot as
    the plan does to second order in ``dt``, where the plan's velocity at ``t`` — the
    robot's own estimated velocity — would keep a robot at rest at rest) and shifted to
    the robot's estimated position (the plan starts there), so the feedback acts on the
    heading.
    """
    t_mid = min(t + 0.5 * dt, float(trajectory.tf))
    state = reference_states(trajectory, [t_mid], min_speed=tracker.min_speed)[0]
    state[:2] = position
    return tracker.command_from_state(np.array([position[0], position[1], theta]), state)


def _jitter(env: Any, robot: Any, radius: float, rng: np.random.Generator) -> None:
    """Move every movable object but robot 0 by up to ``radius`` [m] (uniform in a disc),
    redrawing (up to 50 times) a move that would overlap another object."""
    import shapely

    movers = [o for o in env.objects if o is not robot and not o.static]
    for obj in movers:
        start = np.array(obj.state, dtype=np.float64)
        for _ in range(50):
            r = radius * math.sqrt(rng.random())
            a = 2.0 * math.pi * rng.random()
            state = start.copy()
            state[0, 0] += r * math.cos(a)
            state[1, 0] += r * math.sin(a)
            obj.set_state(state, init=True)
            others = [o.geometry for o in env.objects if o is not obj and not o.unobstructed]
            # keep a robot radius of room around robot 0's start
            near_robot = shapely.distance(obj.geometry, robot.geometry) < robot.radius
            if not near_robot and not shapely.intersects(obj.geometry, others).any():
                break
        else:
            obj.set_state(start, init=True)
    env.build_tree()


def _circles(env: Any, robot: Any) -> list[Any]:
    """The circular objects other than robot 0, in the estimator's order."""
    return [o for o in env.objects if o is not robot and o.shape == "circle"]


def _first_step_velocities(world: IRSimWorld, seed: int, jitter: float) -> FloatArray:
    """Velocity of every circular obstacle over IR-SIM's first step, shape ``(n, 2)`` [m/s].

    IR-SIM starts every object at rest: before the first step an object's velocity is zero,
    whatever its behaviour is about to command, and a ``dash`` walker jumps to its full
    speed in the first step. The filters' velocity priors are drawn around the velocity the
    traffic actually holds from ``t = 0`` on (the section-VI convention: the obstacles have
    been tracked for a while when the robot sets off, docs/simulation.md §2), read from a
    throwaway copy of the run's world — same seed, same jittered starts — stepped once with
    robot 0 at rest. (With the state's zero velocity, a 0.8 m/s walker was believed at rest
    or moving the other way for the first second, and the first plans passed in front of it.)
    """
    env = world.make_env(seed=int(seed))
    try:
        robot = env.robot_list[0]
        if jitter > 0:
            _jitter(env, robot, jitter, np.random.default_rng(_jitter_seed(seed)))
        circles = _circles(env, robot)
        env.step(np.zeros((2, 1)))
        return np.array([_velocity_xy(o) for o in circles]).reshape(len(circles), 2)
    finally:
        with contextlib.redirect_stdout(sys.stderr):
            env.end(ending_time=0.0)


def _jitter_seed(seed: int) -> np.random.SeedSequence:
    """Seed of a run's jitter of the starts (``spawn_key=(2,)``)."""
    return np.random.SeedSequence(seed, spawn_key=(2,))


def _wrap_behavior_timer(robot: Any, sink: list[float]) -> None:
    behavior = robot.obj_behavior
    original = behavior.gen_vel

    def timed(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        out = original(*args, **kwargs)
        sink.append(time.perf_counter() - start)
        return out

    behavior.gen_vel = timed


def _set_baseline(robot: Any, name: str) -> None:
    from irsim.lib import Behavior

    options: dict[str, Any] = {"name": name}
    if name == "rvo":
        vmax = speed_limit(robot)
        options.update(vxmax=vmax, vymax=vmax)
    robot.obj_behavior = Behavior(robot.info, options)


def _percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


# --------------------------------------------------------------------------- the run


def run_world(
    world: IRSimWorld | str | Path,
    planner: str = "btd-pfp",
    *,
    seed: int = 0,
    run_index: int = 0,
    jitter: float = 0.0,
    time_limit: float | None = None,
    sensors: SensorConfig | None = None,
    pfp: PFPConfig | None = None,
    record: bool = False,
    animate: bool = False,
    frame_every: int = 2,
) -> IRSimRun:
    """Run ``planner`` as robot 0's controller in an IR-SIM world.

    Parameters
    ----------
    world : IRSimWorld, str or Path
        A loaded world, a world file or a bundled world's name.
    planner : str
        One of :data:`IRSIM_PLANNERS`.
    seed : int
        Seed of the run: sensor noise and dropouts (``SeedSequence(seed, spawn_key=(1,))``,
        as :func:`btd_qp.sim.simulate`), the jitter (``spawn_key=(2,)``) and IR-SIM's own
        generator (``seed``). Equal seeds give equal runs except the wall-clock times.
    run_index : int
        Index within a batch (recorded).
    jitter : float
        Move every movable object's start by up to this distance [m] (0: as in the file).
    time_limit : float, optional
        Simulated seconds; default the file's ``custom.time_limit`` (60 s).
    sensors : SensorConfig, optional
        Noise, rates and dropouts of the sensing (default: the simulation's, docs/simulation.md
        §2).
    pfp : PFPConfig, optional
        Planner settings; default :func:`planner_config` for robot 0 with the world file's
        ``custom.planner`` settings (:attr:`IRSimWorld.planner_settings`).
    record : bool
        Keep the obstacle covariances (the other arrays are always kept).
    animate : bool
        Render the run with IR-SIM's own renderer (off-screen) and return the GIF bytes in
        :attr:`IRSimRun.animation`.
    frame_every : int
        Render every n-th step.

    Returns
    -------
    IRSimRun

    Raises
    ------
    ConfigurationError
        Unknown planner, bad jitter or time limit, or a world the adapter cannot run.
    """
    if planner not in IRSIM_PLANNERS:
        raise ConfigurationError(
            f"unknown planner {planner!r}; choose one of {', '.join(IRSIM_PLANNERS)}"
        )
    if not (isinstance(jitter, (int, float)) and math.isfinite(jitter) and jitter >= 0):
        raise ConfigurationError(f"jitter must be a finite number >= 0 [m], got {jitter!r}")
    w = world if isinstance(world, IRSimWorld) else load_world(world)
    limit = w.time_limit if time_limit is None else float(time_limit)
    if not (math.isfinite(limit) and limit > 0):
        raise ConfigurationError(f"time_limit must be a positive number of seconds, got {limit!r}")
    sensor_cfg = sensors if sensors is not None else SensorConfig()
    if not (isinstance(frame_every, int) and frame_every >= 1):
        raise ConfigurationError(f"frame_every must be an integer >= 1, got {frame_every!r}")

    # the traffic's velocity over the first step, from a throwaway copy of the world (built
    # and ended before the run's own, so IR-SIM's per-environment state is not shared)
    moving = None if planner in BASELINE_NAMES else _first_step_velocities(w, seed, jitter)
    env = w.make_env(seed=int(seed), render=animate)
    tmpdir = None
    if animate:
        tmpdir = tempfile.TemporaryDirectory(prefix="btd-qp-irsim-")
        env.path_param.ani_buffer_path = str(Path(tmpdir.name) / "buffer")
        env.path_param.ani_path = str(Path(tmpdir.name) / "animation")
        env.save_ani = True
    ended = False
    try:
        run = _run(
            env,
            w,
            planner,
            int(seed),
            int(run_index),
            float(jitter),
            limit,
            sensor_cfg,
            moving,
            pfp,
            record,
            animate,
            frame_every,
        )
        if animate:
            name = f"{w.name}_{planner}"
            with contextlib.redirect_stdout(sys.stderr):
                env.render(0.0)
                env.end(ending_time=0.0, ani_name=name, suffix=".gif")
            ended = True
            gif = Path(env.path_param.ani_path) / f"{name}.gif"
            run.animation = gif.read_bytes() if gif.is_file() else None
        return run
    finally:
        if not ended:
            with contextlib.redirect_stdout(sys.stderr):
                env.end(ending_time=0.0)
        if tmpdir is not None:
            tmpdir.cleanup()


def _run(
    env: Any,
    world: IRSimWorld,
    planner_name: str,
    seed: int,
    run_index: int,
    jitter: float,
    limit: float,
    sensor_cfg: SensorConfig,
    moving: FloatArray | None,
    pfp: PFPConfig | None,
    record: bool,
    animate: bool,
    frame_every: int,
) -> IRSimRun:
    import shapely

    robot = env.robot_list[0]
    dt = float(env.step_time)
    if jitter > 0:
        _jitter(env, robot, jitter, np.random.default_rng(_jitter_seed(seed)))
    others = [o for o in env.objects if o is not robot]
    circles = _circles(env, robot)
    statics = StaticShapes([(o.name, o.geometry) for o in others if o.shape != "circle"])
    solid = [o for o in others if not o.unobstructed]
    radii = np.array([float(o.radius) for o in circles])
    n = len(circles)
    rr = float(robot.radius)
    kind = robot.kinematics
    baseline = planner_name in BASELINE_NAMES

    behaviour_times: list[float] = []
    planner = None
    tracker = None
    if baseline:
        _set_baseline(robot, planner_name)
        _wrap_behavior_timer(robot, behaviour_times)
    else:
        cfg = pfp if pfp is not None else planner_config(robot, **world.planner_settings)
        options = {"step": dt} if planner_name == "khatib" else {}
        planner = make_planner(planner_name, cfg, **options)
        if kind == "diff":
            vmax = np.asarray(robot.vel_max, dtype=np.float64).ravel()
            tracker = UnicycleTracker(float(vmax[0]), float(vmax[1]), TrackerGains())

    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))
    suite = SensorSuite(sensor_cfg, n, rng)

    def circle_positions() -> FloatArray:
        return np.array([_xy(o) for o in circles]).reshape(n, 2)

    robot_xy = _xy(robot)
    first = suite.measure(0, robot_xy, circle_positions())
    truth = np.array([_velocity_xy(o) for o in circles]).reshape(n, 2) if moving is None else moving
    prior = suite.velocity_prior(truth)
    estimator = StateEstimator(dt, sensor_cfg, robot_xy, first, prior)

    def clearance() -> float:
        if not solid:
            return math.inf
        return float(shapely.distance(robot.geometry, [o.geometry for o in solid]).min())

    times = [0.0]
    path = [robot_xy.copy()]
    obs_path = [circle_positions()]
    clear = [clearance()]
    rx: list[FloatArray] = []
    ox: list[FloatArray] = []
    oP: list[FloatArray] = []

    def record_estimates() -> None:
        x, _ = estimator.robot_state()
        xs, Ps = estimator.obstacle_states()
        rx.append(x)
        ox.append(xs)
        if record:
            oP.append(Ps)

    record_estimates()
    cycles: list[float] = []
    steps: list[float] = []
    velocity = np.zeros(2)
    end_reason = "time limit"
    collided = False
    collision_time = math.nan
    collision_with = ""
    arrival = math.nan
    n_steps = math.ceil(limit / dt - 1e-9)

    for k in range(n_steps):
        t = k * dt
        action = None
        if not baseline:
            x, P = estimator.robot_state()
            xs, Ps = estimator.obstacle_states()
            obs = [ObjectEstimate(xs[i], Ps[i], float(radii[i])) for i in range(n)]
            obs += statics.estimates(x[:2])
            goal = np.asarray(robot.goal, dtype=np.float64).ravel()[:2]
            start = time.perf_counter()
            plan = planner.plan(t, ObjectEstimate(x, P, rr), obs, goal)
            cycles.append(time.perf_counter() - start)
            traj = plan.trajectory
            lo, hi = (np.asarray(b, dtype=np.float64).ravel() for b in robot.get_vel_range())
            theta = float(robot.state[2, 0])
            if kind == "omni":
                t_next = min(t + dt, float(traj.tf))
                world_v = (np.asarray(traj(t_next)) - np.asarray(traj(t))) / dt
                command = _world_to_body(theta, world_v)
            else:
                command = np.array(_track(tracker, x[:2], theta, traj, t, dt))
            action = _scale_into(command, lo, hi).reshape(2, 1)
            if animate and k % frame_every == 0:
                ts = np.linspace(t, float(traj.tf), 40)
                env.draw_trajectory(np.asarray(traj(ts)).T, "r-", refresh=True, linewidth=1.2)
        if animate and k % frame_every == 0:
            with contextlib.redirect_stdout(sys.stderr):
                env.render(0.0)
        start = time.perf_counter()
        env.step(action)
        steps.append(time.perf_counter() - start)
        t_new = (k + 1) * dt
        robot_xy = _xy(robot)
        times.append(t_new)
        path.append(robot_xy.copy())
        obs_path.append(circle_positions())
        clear.append(clearance())
        if robot.collision:
            collided, collision_time, end_reason = True, t_new, "collision"
            collision_with = ";".join(o.name for o in robot.collision_obj)
        elif robot.arrive:
            arrival, end_reason = t_new, "arrived"
        if collided or robot.arrive:
            record_estimates()
            break
        measurements = suite.measure(k + 1, robot_xy, obs_path[-1])
        executed = _velocity_xy(robot)  # odometry: the robot knows what it executed
        estimator.step((executed - velocity) / dt, measurements)
        velocity = executed
        record_estimates()

    xy = np.array(path)
    timing = behaviour_times if baseline else cycles
    metrics = IRSimMetrics(
        planner=planner_name,
        world=world.name,
        seed=seed,
        run_index=run_index,
        success=bool(end_reason == "arrived"),
        collided=collided,
        collision_time=collision_time,
        collision_with=collision_with,
        end_reason=end_reason,
        time=arrival,
        duration=float(times[-1]),
        min_clearance=float(min(clear)),
        path_length=path_length(xy),
        max_curvature=max_curvature(xy, dt),
        rms_jerk=rms_jerk(xy, dt),
        cycle_time_median=_percentile(timing, 50),
        cycle_time_p99=_percentile(timing, 99),
        irsim_step_median=_percentile(steps, 50),
        step_time=dt,
        n_cycles=len(steps),
        jitter=jitter,
    )

    def stack(items: list[FloatArray], shape: tuple[int, ...]) -> FloatArray:
        return np.array(items, dtype=np.float64) if items else np.zeros((0, *shape))

    return IRSimRun(
        metrics=metrics,
        times=np.array(times),
        robot_path=xy,
        robot_estimates=stack(rx, (4,)) if not baseline else np.zeros((0, 4)),
        obstacle_names=[o.name for o in circles],
        obstacle_paths=np.array(obs_path).reshape(len(obs_path), n, 2),
        obstacle_estimates=stack(ox, (n, 4)) if not baseline else np.zeros((0, n, 4)),
        obstacle_covariances=stack(oP, (n, 4, 4)),
        clearances=np.array(clear),
        cycle_times=np.array(timing),
        step_walltimes=np.array(steps),
    )
