"""IR-SIM world files: finding them, checking them, and building their environments.

A world file is IR-SIM's own YAML (``world``, ``robot``, ``obstacle``, optional ``gui`` and
``custom`` blocks; IR-SIM 2.12). :func:`load_world` reads and checks one before IR-SIM sees
it, so that a file the adapter cannot run fails with **one** :class:`ConfigurationError`
line that names the file and the entry, instead of a traceback from inside IR-SIM (or, for a
missing file, IR-SIM's silent fallback to an empty default world).

What the adapter can run
------------------------
* robot 0 (the first object of the first ``robot`` entry) is driven by the planner; its
  kinematics must be ``omni`` (velocity commands) or ``diff`` (a tracking controller); any
  shape — the planners see it as its circumscribed disc (IR-SIM's ``radius``);
* every other object is an obstacle for the planner: a circle (moving or static; it is
  tracked through the noisy sensors and a Kalman filter), or a **static** ``polygon``,
  ``rectangle`` or ``linestring`` (a wall, known from the map; the planner is repelled by
  its closest point, :mod:`btd_qp.irsim.shapes`);
* not supported, each with its own message: an Ackermann or ``omni_angular`` robot 0, a
  moving non-circular obstacle, ``compound`` shapes, grid maps (``world.obstacle_map``),
  3D worlds.

Bundled worlds (package data, ``btd_qp/irsim/worlds/*.yaml``) can be named without their path:
``load_world("crossing")``; :func:`bundled_worlds` lists them.
"""

from __future__ import annotations

import contextlib
import io
import math
import sys
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from ..exceptions import ConfigurationError

__all__ = [
    "ROBOT_KINEMATICS",
    "IRSimWorld",
    "bundled_worlds",
    "import_irsim",
    "load_world",
    "resolve_world",
]

#: Kinematics of robot 0 the adapter can drive.
ROBOT_KINEMATICS = ("omni", "diff")

_TOP_LEVEL = ("world", "gui", "robot", "obstacle", "custom")
_STATIC_SHAPES = ("polygon", "rectangle", "linestring")
_SHAPES = ("circle", *_STATIC_SHAPES)


def import_irsim() -> Any:
    """Import IR-SIM without letting it touch the terminal or the matplotlib backend.

    IR-SIM 2.12 tries the interactive backends (TkAgg, Qt5Agg) when ``irsim.env`` is first
    imported and prints every failure to stdout; that would corrupt ``--json`` output and,
    where a display exists, switch a batch job to a windowed backend. The import runs with
    stdout sent to stderr and the previous backend is restored.

    Raises
    ------
    ConfigurationError
        If IR-SIM is not installed (``pip install 'btd-qp[irsim]'``).
    """
    if "irsim.env" in sys.modules:
        return sys.modules["irsim"]
    import matplotlib

    backend = matplotlib.get_backend()
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # its backend probing, not for users
            import irsim
    except ImportError as exc:
        raise ConfigurationError(
            f"IR-SIM is not installed ({exc}); install it with: pip install 'btd-qp[irsim]'"
        ) from exc
    finally:
        if matplotlib.get_backend() != backend:
            matplotlib.use(backend)
    return irsim


def _world_dir() -> Path:
    return Path(str(resources.files("btd_qp.irsim").joinpath("worlds")))


def bundled_worlds() -> dict[str, Path]:
    """The example worlds shipped with btd-qp: name → path of its YAML file."""
    return {p.stem: p for p in sorted(_world_dir().glob("*.yaml"))}


def resolve_world(world: str | Path) -> Path:
    """Path of a world file given its path or the name of a bundled world.

    Parameters
    ----------
    world : str or Path
        A path to a YAML file, or a bundled world's name with or without ``.yaml``
        (``"crossing"``).

    Raises
    ------
    ConfigurationError
        If neither exists (the message lists the bundled worlds).
    """
    path = Path(world)
    if path.is_file():
        return path
    bundled = bundled_worlds()
    name = path.name[:-5] if path.name.endswith(".yaml") else path.name
    if path.parent == Path(".") and name in bundled:
        return bundled[name]
    if path.exists():
        raise ConfigurationError(f"{world}: not a file")
    raise ConfigurationError(
        f"{world}: no such world file (bundled worlds: {', '.join(bundled) or 'none'})"
    )


@dataclass(frozen=True)
class IRSimWorld:
    """A checked IR-SIM world file.

    Attributes
    ----------
    path : Path
        The YAML file (absolute).
    name : str
        Its stem (``"crossing"``).
    config : dict
        The parsed YAML (the blocks IR-SIM reads, plus ``custom``).
    robot_kinematics : str
        ``"omni"`` or ``"diff"``: robot 0's kinematics.
    step_time : float
        The world's step time [s] (IR-SIM's default 0.1 s when the file has none): the
        adapter's control, estimation and simulation period.
    time_limit : float
        ``custom.time_limit`` of the file [s] (default 60 s): a run that has neither
        arrived nor collided by then ends as a time-out.
    description : str
        ``custom.description`` of the file, or ``""``.
    planner_settings : dict
        ``custom.planner`` of the file: :class:`~btd_qp.pfp.PFPConfig` fields the world sets
        for the project's planners, applied over the adapter's settings
        (:func:`btd_qp.irsim.planner_config`); empty when the file has none.
    """

    path: Path
    name: str
    config: dict[str, Any] = field(repr=False)
    robot_kinematics: str
    step_time: float
    time_limit: float
    description: str = ""
    planner_settings: dict[str, Any] = field(default_factory=dict)

    def make_env(self, *, seed: int | None = None, render: bool = False) -> Any:
        """A fresh IR-SIM environment of this world.

        Parameters
        ----------
        seed : int, optional
            Seed of IR-SIM's own random generator (``wander`` goals, motion noise).
        render : bool
            Build a figure (off-screen, Agg) for :meth:`EnvBase.render` and animations;
            otherwise the environment is headless (no figure at all).

        Raises
        ------
        ConfigurationError
            IR-SIM rejected the file (the message names the file and IR-SIM's reason).
        """
        irsim = import_irsim()
        # IR-SIM logs to stdout; the sink is bound to whatever stdout is at creation.
        try:
            with contextlib.redirect_stdout(sys.stderr):
                if render:
                    env = irsim.make(
                        str(self.path),
                        display=False,
                        log_level="ERROR",
                        log_file=None,
                        seed=seed,
                    )
                else:
                    env = irsim.make(
                        str(self.path), headless=True, log_level="ERROR", log_file=None, seed=seed
                    )
        except Exception as exc:  # IR-SIM raises plain exceptions of many kinds
            raise ConfigurationError(f"{self.path}: IR-SIM cannot build this world: {exc}") from exc
        _check_objects(self.path, env)
        return env


# --------------------------------------------------------------------------- checks


def _fail(path: Path, entry: str, message: str) -> ConfigurationError:
    return ConfigurationError(f"{path}: {entry}: {message}")


def _entries(block: Any) -> list[Any]:
    if block is None:
        return []
    return list(block) if isinstance(block, list) else [block]


def _name_of(mapping: Any, key: str) -> str | None:
    value = mapping.get(key) if isinstance(mapping, dict) else None
    if isinstance(value, dict):
        name = value.get("name")
        return None if name is None else str(name).lower()
    return None


def _moving(entry: dict[str, Any]) -> bool:
    kin = _name_of(entry, "kinematics")
    if entry.get("static") is True or kin == "static":
        return False
    return kin is not None or bool(entry.get("behavior")) or bool(entry.get("group_behavior"))


def _check_entry(path: Path, entry: Any, where: str, *, robot0: bool) -> None:
    if not isinstance(entry, dict):
        raise _fail(path, where, f"must be a mapping of object settings, got {entry!r}")
    shape = entry.get("shape", {"name": "circle"})
    if not isinstance(shape, dict):
        raise _fail(path, where, f"shape must be a mapping with a name, got {shape!r}")
    shape_name = str(shape.get("name", "circle")).lower()
    if shape_name == "circle" and "radius" in shape:
        _positive(path, f"{where}.shape.radius", shape["radius"], 0.2)
    kin = _name_of(entry, "kinematics")
    if robot0:
        if kin not in ROBOT_KINEMATICS:
            shown = "none" if kin is None else kin
            raise _fail(
                path,
                where,
                f"robot 0 has kinematics {shown!r}; the planners drive only "
                f"{' or '.join(ROBOT_KINEMATICS)} robots",
            )
        if shape_name not in (*_SHAPES, "compound") or shape_name == "linestring":
            raise _fail(path, where, f"robot 0 cannot have shape {shape_name!r}")
        return
    if shape_name not in _SHAPES:
        raise _fail(
            path,
            where,
            f"shape {shape_name!r} is not supported (the planners handle circles and static "
            f"{', '.join(_STATIC_SHAPES)})",
        )
    if shape_name != "circle" and _moving(entry):
        raise _fail(
            path,
            where,
            f"a moving {shape_name} cannot be handled (the planners track moving circles; "
            "polygons and line strings must be static)",
        )


def _check_config(path: Path, config: Any) -> dict[str, Any]:
    if not isinstance(config, dict):
        raise ConfigurationError(
            f"{path}: not an IR-SIM world: the top level must be a mapping with "
            f"'world', 'robot' and 'obstacle' entries, got {type(config).__name__}"
        )
    if isinstance(config.get("irsim"), dict):  # IR-SIM accepts the blocks nested under irsim
        config = config["irsim"]
    for key in config:
        if key not in _TOP_LEVEL:
            raise _fail(path, str(key), f"unknown entry (IR-SIM reads {', '.join(_TOP_LEVEL)})")
    world = config.get("world") or {}
    if not isinstance(world, dict):
        raise _fail(path, "world", f"must be a mapping, got {world!r}")
    if world.get("obstacle_map") is not None:
        raise _fail(path, "world.obstacle_map", "grid maps are not supported by the adapter")
    robots = _entries(config.get("robot"))
    if not robots:
        raise _fail(path, "robot", "no robot: the file needs a 'robot' entry for robot 0")
    for i, entry in enumerate(robots):
        where = f"robot[{i}]" if isinstance(config.get("robot"), list) else "robot"
        _check_entry(path, entry, where, robot0=i == 0)
        if i == 0 and isinstance(entry, dict) and entry.get("goal") is None:
            raise _fail(path, where, "robot 0 has no goal")
    for i, entry in enumerate(_entries(config.get("obstacle"))):
        where = f"obstacle[{i}]" if isinstance(config.get("obstacle"), list) else "obstacle"
        _check_entry(path, entry, where, robot0=False)
    return config


def _positive(path: Path, where: str, value: Any, default: float) -> float:
    if value is None:
        return default
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise _fail(path, where, f"must be a positive number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise _fail(path, where, f"must be a positive number, got {value!r}")
    return v


def load_world(world: str | Path) -> IRSimWorld:
    """Read and check an IR-SIM world file (or a bundled world by name).

    Parameters
    ----------
    world : str or Path
        Path of the YAML file, or the name of a bundled world (:func:`bundled_worlds`).

    Returns
    -------
    IRSimWorld

    Raises
    ------
    ConfigurationError
        One line naming the file (and the entry): missing file, not YAML, not an IR-SIM
        world, no robot, a robot 0 the planners cannot drive, an obstacle shape they cannot
        handle.
    """
    import yaml

    path = resolve_world(world).resolve()
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigurationError(f"{path}: cannot be read: {exc}") from exc
    try:
        raw = yaml.safe_load(io.StringIO(text))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigurationError(f"{path}: not valid YAML{where}: {problem}") from exc
    config = _check_config(path, raw)
    world_block = config.get("world") or {}
    custom = config.get("custom") or {}
    if not isinstance(custom, dict):
        raise _fail(path, "custom", f"must be a mapping, got {custom!r}")
    step_time = _positive(path, "world.step_time", world_block.get("step_time"), 0.1)
    time_limit = _positive(path, "custom.time_limit", custom.get("time_limit"), 60.0)
    planner_settings = _planner_settings(path, custom.get("planner"))
    robot0 = _entries(config["robot"])[0]
    return IRSimWorld(
        path=path,
        name=path.stem,
        config=config,
        robot_kinematics=str(_name_of(robot0, "kinematics")),
        step_time=step_time,
        time_limit=time_limit,
        description=str(custom.get("description", "")),
        planner_settings=planner_settings,
    )


def _planner_settings(path: Path, block: Any) -> dict[str, Any]:
    """``custom.planner``: a mapping of PFPConfig fields, each checked by PFPConfig itself."""
    from dataclasses import fields

    from ..pfp import PFPConfig
    from ..sim.loop import simulation_pfp_config

    if block is None:
        return {}
    if not isinstance(block, dict):
        raise _fail(path, "custom.planner", f"must be a mapping of PFPConfig fields, got {block!r}")
    known = {f.name for f in fields(PFPConfig)} - {"robot_radius"}
    for name in block:
        if name not in known:
            raise _fail(
                path,
                f"custom.planner.{name}",
                "not a planner setting (PFPConfig fields except robot_radius, which is the "
                "robot's)",
            )
    try:
        simulation_pfp_config(**block)
    except ConfigurationError as exc:
        raise _fail(path, "custom.planner", str(exc)) from exc
    return dict(block)


def _check_objects(path: Path, env: Any) -> None:
    """Check the objects IR-SIM built (after ``number``/``distribution`` expansion)."""
    robots = env.robot_list
    if not robots:
        raise _fail(path, "robot", "IR-SIM built no robot from this file")
    robot = robots[0]
    if robot.kinematics not in ROBOT_KINEMATICS:
        raise _fail(path, robot.name, f"kinematics {robot.kinematics!r} is not supported")
    for obj in env.objects:
        if obj is robot:
            continue
        if obj.shape == "circle":
            continue
        if obj.shape in _STATIC_SHAPES and obj.static:
            continue
        what = f"a moving {obj.shape}" if obj.shape in _STATIC_SHAPES else f"shape {obj.shape!r}"
        raise _fail(path, obj.name, f"{what} cannot be handled by the planners")
