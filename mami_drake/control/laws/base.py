"""The control-law plug-in interface and its registry.

A law is built from its settings (a plain dataclass, one member of the Scenario's
``control.law`` tagged union; not frozen, since Drake's yaml_load_typed fills it in place)
and the controller's model, and then has one call signature::

    law(step, desired, t) -> LawOutput(torque, diagnostics)

``step`` is a :class:`~mami_drake.mechanisms.base.ModelStep` of the controller's model at
the measured state, ``desired`` = (u_d, u_d_dot, u_d_ddot), ``t`` the time. The law
declares the diagnostics it returns (name -> size, :attr:`ControlLaw.diagnostics`), so the
LeafSystem that runs it logs them without knowing which law it runs.

Adding a law is one module in this folder that defines its settings class, decorated
with :func:`register_law`, and one import line in ``laws/__init__.py``. A law whose numerics
are an array function (numba ``njit``, :mod:`~mami_drake.control.laws.params`) sets its
settings class's ``kernel`` to a :class:`~mami_drake.control.laws.params.LawKernel` and builds
a :class:`KernelLaw`: the same function then runs in the Python system and, compiled, in the
sampled controller's one call per period. A law without one runs on the Python path only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Protocol

import numpy as np

from mami_drake.control.gains import FeedbackGains
from mami_drake.mechanisms.base import MacroMicroMechanism, ModelStep

__all__ = [
    "ControlLaw",
    "KernelLaw",
    "LawOutput",
    "LawSettings",
    "LawSettingsBase",
    "LAWS",
    "register_law",
    "law_settings_class",
]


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
    """(name, size) of the law's own inputs, passed as keyword arguments (most laws have none:
    ``()``; the adaptive law reads its payload estimate)."""

    def __call__(self, step: ModelStep, desired: np.ndarray, t: float, **inputs) -> LawOutput: ...


class LawSettings(Protocol):
    """The settings of one law: a plain (mutable) dataclass, one member of the tagged union,
    deriving from :class:`LawSettingsBase` (the optional members' neutral defaults); its
    ``__post_init__`` checks run again in ``Scenario.validate``."""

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


class LawSettingsBase:
    """The neutral defaults of the optional members of :class:`LawSettings`, so that code
    reading a law's settings asks them instead of probing with ``getattr``/``hasattr``.

    Every shipped settings class derives from it (a dataclass may: these are class
    attributes, not fields); a law overrides what it has (e.g. ``bounds`` as a field).
    """

    kernel: ClassVar = None
    """The law's :class:`~mami_drake.control.laws.params.LawKernel`; None: the law runs on the
    Python path only (and says so once)."""
    bounds: ClassVar[str | None] = None
    """"oracle" or "interval" for a law with uncertainty bounds (Theorem 1); None: none."""
    form: ClassVar[str | None] = None
    """"weighted" or "paper" for a law with both forms of Theorem 1; None: one form."""
    estimates_payload: ClassVar[bool] = False
    """True for a law with a payload estimator (then it has ``make_estimator``)."""
    hold_compensation_default: ClassVar[bool] = False
    """Whether a sampled controller evaluates the law at the middle of each hold when the
    scenario's ``control.hold_compensation`` is None (docs/hold_compensation.md)."""
    relative_mass_uncertainty: ClassVar[float | None] = None
    """r of the payload's interval set [m_nom (1 - r), m_nom (1 + r)] for a law that has one
    (the robust law's bounds, the adaptive law's projection; a field there); None: none."""


LAWS: dict[str, type] = {}
"""name -> settings class of every registered law, in registration order."""


def register_law(cls):
    """Class decorator: registers a law's settings class under ``cls.name``.

    Raises:
        TypeError: the class does not derive from :class:`LawSettingsBase` (whose members
            the controllers, the scenario and the certificate read).
    """
    if not (isinstance(cls, type) and issubclass(cls, LawSettingsBase)):
        raise TypeError(f"a law's settings class must derive from LawSettingsBase, got {cls!r}")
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


class KernelLaw:
    """A law whose numerics are its settings class's kernel (a
    :class:`~mami_drake.control.laws.params.LawKernel`), on one mechanism: it packs the law's
    settings once (:func:`~mami_drake.control.laws.params.pack_law_block`), and at each call
    hands the kernel the model step's arrays and raises the error a failure status stands for.
    """

    def __init__(self, settings, model: MacroMicroMechanism, *, true_model: MacroMicroMechanism | None = None):
        from mami_drake.control.laws.params import pack_law_block

        self.settings = settings
        self.model = model
        self.spec = type(settings).kernel
        self.function = self.spec.function
        self.LF, self.LI = pack_law_block(settings, model, true_model=true_model)
        self.diagnostics = self.spec.diagnostics_layout(model.n_phi)
        self.inputs = (("payload_estimate", 2),) if self.spec.reads_estimate else ()
        self._n_macro = model.n_macro

    def arrays(self, step: ModelStep) -> tuple[np.ndarray, ...]:
        """(Gt, U, Ud, H, I~, N~, I_m, N_m, h_ll) of ``step`` (the kernel's model arguments)."""
        I_m, N_m = self.model.payload_sensitivity(step)
        if self.spec.reads_h_ll:
            phidot_l = np.array(step.phidot, dtype=float)
            phidot_l[self._n_macro :] = 0.0
            h_ll = np.asarray(self.model.task_bias(step, phidot_l), dtype=float)
        else:
            h_ll = np.zeros(step.task_dim)
        f = np.ascontiguousarray
        return (
            f(step.G_tilde, dtype=float),
            np.concatenate([step.actual.u, step.virtual.u]).astype(float),
            np.concatenate([step.actual.u_dot, step.virtual.u_dot]).astype(float),
            f(step.H_tilde_phidot, dtype=float),
            f(step.inertia, dtype=float),
            f(step.bias, dtype=float),
            f(I_m, dtype=float),
            f(N_m, dtype=float),
            f(h_ll, dtype=float),
        )

    def __call__(self, step: ModelStep, desired, t, *, payload_estimate=None) -> LawOutput:
        from mami_drake.control.laws.params import failure
        from mami_drake.kernels.jit import BAD_ESTIMATE, OK

        m_hat, radius = (0.0, 0.0) if payload_estimate is None else (float(v) for v in payload_estimate)
        status, torque, diag, acc, info = self.function(
            self.LF, self.LI, *self.arrays(step), np.ascontiguousarray(desired, dtype=float), m_hat, radius
        )
        if status == BAD_ESTIMATE:
            raise ValueError(f"payload estimate (m_hat, radius) = ({m_hat!r}, {radius!r}) at t={t:.4g} s")
        if status != OK:
            raise failure(self.spec, self.settings, status, info, diag, t)
        out, start = {}, 0
        for name, size in self.diagnostics:
            out[name] = float(diag[start]) if size == 1 else diag[start : start + size].copy()
            start += size
        return LawOutput(torque, out, acceleration=acc if acc.size else None)
