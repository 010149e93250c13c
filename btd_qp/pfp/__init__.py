"""Potential Field Projection (PFP) and BTD-PFP planners (paper sections IV–V).

* :func:`particle_model` — the particle model of eq. (13)/(14);
* :class:`MultiRateKalmanFilter` — the multi-rate Kalman filter of eq. (15);
* :class:`HorizonPredictor` — prediction of the robot (attractive input) and the obstacles
  (no input) over the horizon, with growing covariances;
* :mod:`~btd_qp.pfp.fields` — attractive (PD-like) and repulsive (FIRAS) fields with object
  volume and location uncertainty, forces → target points;
* :class:`BTDPFPPlanner` and :class:`PFPPlanner` — one planning cycle each, returning a
  :class:`Plan`; :func:`plot_plan` draws a Fig. 3-like picture of a plan.

All parameters live in :class:`PFPConfig`. See ``docs/pfp.md``.
"""

from __future__ import annotations

from .config import PFPConfig
from .fields import (
    FirasParameters,
    attractive_force,
    clearance,
    continuous_repulsion,
    displacement_matrix,
    firas_magnitude,
    repulsive_force,
    targets_from_forces,
    uncertainty_radius,
    window_clearance,
)
from .kalman import MultiRateKalmanFilter
from .model import ParticleModel, particle_model, white_noise_acceleration
from .planner import BTDPFPPlanner, CyclePrediction, PFPPlanner, Plan, Planner
from .plotting import plot_plan
from .prediction import HorizonPredictor, ObjectEstimate, fold_into_room, prediction_times

__all__ = [
    "BTDPFPPlanner",
    "CyclePrediction",
    "FirasParameters",
    "HorizonPredictor",
    "MultiRateKalmanFilter",
    "ObjectEstimate",
    "PFPConfig",
    "PFPPlanner",
    "ParticleModel",
    "Plan",
    "Planner",
    "attractive_force",
    "clearance",
    "continuous_repulsion",
    "displacement_matrix",
    "firas_magnitude",
    "fold_into_room",
    "particle_model",
    "plot_plan",
    "prediction_times",
    "repulsive_force",
    "targets_from_forces",
    "uncertainty_radius",
    "white_noise_acceleration",
    "window_clearance",
]
