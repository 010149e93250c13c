"""BTD-PFP in IR-SIM: the project's planners drive robot 0 of an IR-SIM world.

See ``docs/irsim.md``.
"""

from __future__ import annotations

from .adapter import (
    BASELINE_NAMES,
    IRSIM_PLANNERS,
    PROJECT_PLANNERS,
    IRSimMetrics,
    IRSimRun,
    planner_config,
    run_world,
)
from .shapes import StaticShapes
from .world import IRSimWorld, bundled_worlds, import_irsim, load_world, resolve_world

__all__ = [
    "BASELINE_NAMES",
    "IRSIM_PLANNERS",
    "PROJECT_PLANNERS",
    "IRSimMetrics",
    "IRSimRun",
    "IRSimWorld",
    "StaticShapes",
    "bundled_worlds",
    "import_irsim",
    "load_world",
    "planner_config",
    "resolve_world",
    "run_world",
]
