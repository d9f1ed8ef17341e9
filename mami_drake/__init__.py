"""mami-drake: macro-micro (MAMI) manipulators on Drake.

Modelling, control and verification of macro-micro manipulators after W. Cho, "Control
of a High Precision Macro-Micro Robotic Manipulator System": the mechanism interface and
its implementations (:mod:`mami_drake.mechanisms`), the control laws
(:mod:`mami_drake.control`), the plants (:mod:`mami_drake.plants`), the studies
(:mod:`mami_drake.studies`) and the pictures (:mod:`mami_drake.viz`). The names below are
the paper's parallel mechanism, the one a researcher reaches for first.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

_PUBLIC = {
    "load_mechanism": "mami_drake.mechanisms",
    "ClosureError": "mami_drake.mechanisms.base",
    "ClosureSolution": "mami_drake.mechanisms.base",
    "MacroMicroMechanism": "mami_drake.mechanisms.base",
    "MamiModel": "mami_drake.mechanisms.parallel.dynamics",
    "ModelStep": "mami_drake.mechanisms.parallel.dynamics",
    "ReducedDynamics": "mami_drake.mechanisms.parallel.dynamics",
    "MechanismGeometry": "mami_drake.mechanisms.parallel.geometry",
    "ModelParameters": "mami_drake.mechanisms.parallel.geometry",
    "MamiKinematics": "mami_drake.mechanisms.parallel.kinematics",
    "TaskKinematics": "mami_drake.mechanisms.parallel.kinematics",
    "AddMamiPlant": "mami_drake.mechanisms.parallel.sdf",
    "MamiPlant": "mami_drake.mechanisms.parallel.sdf",
    "ModelError": "mami_drake.mechanisms.parallel.sdf",
    "default_model_path": "mami_drake.mechanisms.parallel.sdf",
    "models_dir": "mami_drake.mechanisms.parallel.sdf",
}
"""The public names, each imported from its module on first use: importing the package (as
the ``mami-drake`` command does first) loads no Drake, so the command's Ctrl-C handling is in
place before the heavy imports (:func:`mami_drake.cli.main`)."""

if TYPE_CHECKING:  # the names for type checkers and IDEs
    from mami_drake.mechanisms import load_mechanism
    from mami_drake.mechanisms.base import ClosureError, ClosureSolution, MacroMicroMechanism
    from mami_drake.mechanisms.parallel.dynamics import MamiModel, ModelStep, ReducedDynamics
    from mami_drake.mechanisms.parallel.geometry import MechanismGeometry, ModelParameters
    from mami_drake.mechanisms.parallel.kinematics import MamiKinematics, TaskKinematics
    from mami_drake.mechanisms.parallel.sdf import (
        AddMamiPlant,
        MamiPlant,
        ModelError,
        default_model_path,
        models_dir,
    )


def __getattr__(name: str):
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'mami_drake' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_PUBLIC))


__all__ = [
    "AddMamiPlant",
    "ClosureError",
    "ClosureSolution",
    "MamiKinematics",
    "MacroMicroMechanism",
    "MamiModel",
    "MamiPlant",
    "MechanismGeometry",
    "ModelError",
    "ModelParameters",
    "ModelStep",
    "ReducedDynamics",
    "TaskKinematics",
    "default_model_path",
    "load_mechanism",
    "models_dir",
]

__version__ = "0.1.0"
