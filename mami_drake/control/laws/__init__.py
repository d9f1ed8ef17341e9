"""The control laws, one module each, and the tagged union of their settings.

Registering a law: write its module (settings class decorated with
:func:`~mami_drake.control.laws.base.register_law`, see ``base.py``) and import it below.
"""

from __future__ import annotations

import typing

from mami_drake.control.laws.adaptive import Adaptive
from mami_drake.control.laws.base import LAWS, ControlLaw, LawOutput, law_settings_class, register_law
from mami_drake.control.laws.mami_decomposition import MamiDecomposition
from mami_drake.control.laws.minimum_torque import MinimumTorque
from mami_drake.control.laws.resolved_acceleration import ResolvedAcceleration
from mami_drake.control.laws.robust import Robust
from mami_drake.control.laws.stabilizing import Stabilizing

__all__ = [
    "Adaptive",
    "LAWS",
    "ControlLaw",
    "ControllerSettings",
    "LawOutput",
    "MamiDecomposition",
    "MinimumTorque",
    "ResolvedAcceleration",
    "Robust",
    "Stabilizing",
    "law_settings_class",
    "register_law",
]

ControllerSettings = typing.Union[(Robust, *(c for c in LAWS.values() if c is not Robust))]  # noqa: UP007
"""The tagged union of every registered law's settings (YAML: ``controller: !Robust {...}``),
built from the registry. Robust (the default) is first: an untagged mapping is Robust."""
