"""mami-drake: macro-micro (MAMI) manipulators on Drake.

Modelling, control and verification of the parallel macro-micro manipulator of
W. Cho, "Control of a High Precision Macro-Micro Robotic Manipulator System".
"""

from .dynamics import MamiModel, ModelStep, ReducedDynamics
from .kinematics import ClosureError, ClosureSolution, MamiKinematics, TaskKinematics
from .model import AddMamiPlant, MamiPlant, ModelError, default_model_path, models_dir
from .parameters import MechanismGeometry, ModelParameters

__all__ = [
    "AddMamiPlant",
    "ClosureError",
    "ClosureSolution",
    "MamiKinematics",
    "MamiModel",
    "MamiPlant",
    "MechanismGeometry",
    "ModelError",
    "ModelParameters",
    "ModelStep",
    "ReducedDynamics",
    "TaskKinematics",
    "default_model_path",
    "models_dir",
]

__version__ = "0.1.0"
