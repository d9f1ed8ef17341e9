"""Scripted simulations, one module per concept, re-exported here:

- :mod:`mami_drake.scenario`: :class:`Scenario`, everything that defines a run (and its YAML);
- :mod:`mami_drake.diagram`: :func:`build_diagram` and its :class:`BuiltDiagram`;
- :mod:`mami_drake.controller`: :func:`make_controller`, the deployable sampled controller;
- :mod:`mami_drake.run`: the up-front checks and :func:`simulate`, the pipeline of every study;
- :mod:`mami_drake.log`: :func:`collect_log` and :data:`LOG_FIELDS`;
- :mod:`mami_drake.metrics`: :func:`compute_metrics` and :func:`chattering_check`.
"""

from __future__ import annotations

from mami_drake.controller import make_controller
from mami_drake.diagram import BuiltDiagram, build_diagram, initial_closure, initial_phi
from mami_drake.log import LOG_FIELDS, collect_log
from mami_drake.metrics import CHATTER_TV_RATIO, chattering_check, compute_metrics
from mami_drake.run import (
    SimulationDiverged,
    SimulationResult,
    check_before_run,
    check_motion,
    make_simulator,
    set_initial_state,
    set_payload_mass,
    simulate,
)
from mami_drake.scenario import (
    CONTROLLER_BACKENDS,
    MAX_DURATION,
    MAX_ENCODER_COUNTS,
    MAX_SEED,
    PLANTS,
    ControlConfig,
    LimitsConfig,
    MotionConfig,
    PayloadConfig,
    PlantConfig,
    Scenario,
)

__all__ = [
    "BuiltDiagram",
    "CHATTER_TV_RATIO",
    "CONTROLLER_BACKENDS",
    "LOG_FIELDS",
    "MAX_DURATION",
    "MAX_ENCODER_COUNTS",
    "MAX_SEED",
    "PLANTS",
    "ControlConfig",
    "LimitsConfig",
    "MotionConfig",
    "PayloadConfig",
    "PlantConfig",
    "Scenario",
    "SimulationDiverged",
    "SimulationResult",
    "build_diagram",
    "chattering_check",
    "check_before_run",
    "check_motion",
    "collect_log",
    "compute_metrics",
    "initial_closure",
    "initial_phi",
    "make_controller",
    "make_simulator",
    "set_initial_state",
    "set_payload_mass",
    "simulate",
]
