"""mami-drake: macro-micro (MAMI) manipulators on Drake.

Modelling, control and verification of macro-micro manipulators after W. Cho, "Control
of a High Precision Macro-Micro Robotic Manipulator System": the mechanism interface and
its implementations (:mod:`mami_drake.mechanisms`), the control laws
(:mod:`mami_drake.control`), the plants (:mod:`mami_drake.plants`), the studies
(:mod:`mami_drake.studies`) and the pictures (:mod:`mami_drake.viz`). The names below are
the paper's parallel mechanism, the one a researcher reaches for first.
"""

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
