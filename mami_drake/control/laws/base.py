"""The control-law plug-in interface and its registry.

A law is built from its settings (a frozen dataclass, one member of the Scenario's
``controller`` tagged union) and the controller's model, and then has one call
signature::

    law(step, desired, t) -> LawOutput(torque, diagnostics)

``step`` is a :class:`~mami_drake.mechanisms.base.ModelStep` of the controller's model at
the measured state, ``desired`` = (u_d, u_d_dot, u_d_ddot), ``t`` the time. The law
declares the diagnostics it returns (name -> size, :attr:`ControlLaw.diagnostics`), so the
LeafSystem that runs it logs them without knowing which law it runs.

Adding a law is one module in this folder that defines its settings class, decorated
with :func:`register_law`, and one import line in ``laws/__init__.py``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Protocol

import numpy as np

from mami_drake.control.gains import FeedbackGains
from mami_drake.mechanisms.base import MacroMicroMechanism, ModelStep

__all__ = ["ControlLaw", "LawOutput", "LawSettings", "LAWS", "register_law", "law_settings_class"]


@dataclass
class LawOutput:
    """One evaluation of a law: the torque in phi's order and the law's own diagnostics.

    Attributes:
        torque: T_phi (n_phi) [N m].
        diagnostics: name -> value (a float or a vector) for each name the law declares.
        acceleration: see the field.
    """

    torque: np.ndarray
    diagnostics: dict = field(default_factory=dict)
    acceleration: np.ndarray | None = None
    """The acceleration the torque commands on the law's own model, when that model is not
    the controller's nominal one (the adaptive law's model at m_hat); the hold compensation
    predicts the state with it. None: I~^-1 (T - N~) on the nominal model."""


class ControlLaw(Protocol):
    """A control law, ready to run on one mechanism."""

    diagnostics: tuple[tuple[str, int], ...]
    """(name, size) of every diagnostic the law returns, in a fixed order."""
    inputs: tuple[tuple[str, int], ...]
    """(name, size) of the law's own inputs, passed as keyword arguments (optional: most
    laws have none; the adaptive law reads its payload estimate)."""

    def __call__(self, step: ModelStep, desired: np.ndarray, t: float, **inputs) -> LawOutput: ...


class LawSettings(Protocol):
    """The settings of one law: a frozen dataclass, one member of the tagged union."""

    name: ClassVar[str]
    """The law's name on the command line and in the registry."""
    label: ClassVar[str]
    """How tables and figures name it."""
    augmented_error_law: ClassVar[bool]
    """Whether it is an augmented-error law (Theorem 1's check then applies to its runs)."""

    def feedback_gains(self, task_dim: int) -> FeedbackGains:
        """The augmented-error gains whose P (Eq. 85) gives the logged V."""

    def build(self, model: MacroMicroMechanism, *, true_model: MacroMicroMechanism | None = None) -> ControlLaw:
        """The law on the controller's model (``true_model``: the plant's, for oracles)."""


LAWS: dict[str, type] = {}
"""name -> settings class of every registered law, in registration order."""


def register_law(cls):
    """Class decorator: registers a law's settings class under ``cls.name``."""
    name = cls.name
    if name in LAWS and LAWS[name] is not cls:
        raise ValueError(f"a control law named {name!r} is already registered ({LAWS[name].__name__})")
    LAWS[name] = cls
    return cls


def law_settings_class(name: str) -> type:
    """The settings class of the law called ``name``, or a ValueError listing the known laws."""
    try:
        return LAWS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; choose from {', '.join(LAWS)}") from None
