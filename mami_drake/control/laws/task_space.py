"""What the three task-space laws (Propositions 1, 2 and 4) share: their gains and a wrapper.

Each of them tracks the task error with a double closed-loop eigenvalue -lambda_e
(Eq. 115); the e_bar channel's lambda_virtual (Eq. 116) is used by Proposition 4 and, for
the other two, only for the logged V (their runs are not checked against Theorem 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mami_drake.control.gains import DEFAULT_Q_SCALE, FeedbackGains
from mami_drake.control.laws.base import LawOutput, LawSettingsBase
from mami_drake.kernels.jit import njit

__all__ = ["TaskSpaceSettings", "FunctionLaw", "task_error_law"]


@njit(cache=True)
def task_error_law(U, Ud, desired, lambda_e, m):
    """(e, e_dot, eta) with eta = u_dd_d - 2 lambda e_dot - lambda^2 e (the resolved-acceleration
    task law) on the actual task rows of U = (u, u_hat), Ud."""
    e = U[:m] - desired[:m]
    e_dot = Ud[:m] - desired[m : 2 * m]
    eta = desired[2 * m : 3 * m] - 2.0 * lambda_e * e_dot - lambda_e**2 * e
    return e, e_dot, eta


@dataclass  # mutable: a scenario config, loaded by yaml_load_typed (mami_drake/scenario.py)
class TaskSpaceSettings(LawSettingsBase):
    """The gains of a task-space law (a base of its frozen settings class)."""

    lambda_e: float = 10.0
    """Double closed-loop eigenvalue -lambda_e on the task error e [1/s] (Eq. 115: the
    section-3 law's actual-error channel, so the laws are compared at the same bandwidth)."""
    lambda_virtual: float = 5.0
    """The e_bar channel's lambda (Eq. 116) [1/s]: Proposition 4's large-joint channel; for
    the other laws only the logged V uses it."""

    def __post_init__(self):
        for name in ("lambda_e", "lambda_virtual"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{type(self).__name__}.{name} must be a positive finite number, got {v!r}")

    def feedback_gains(self, task_dim: int) -> FeedbackGains:
        return FeedbackGains((self.lambda_e,) * task_dim + (self.lambda_virtual,) * task_dim, DEFAULT_Q_SCALE)


# A task-space law's own floats in LF (its ``LawKernel.parameters``), named in order.
TS_LAMBDA_E, TS_LAMBDA_VIRTUAL = range(2)


def task_space_parameters(settings, model, true_model):
    """The own floats of a task-space law: (lambda_e, lambda_virtual) (Eqs. 115-116)."""
    return (float(settings.lambda_e), float(settings.lambda_virtual)), ()


class FunctionLaw:
    """A law without diagnostics of its own: ``torque = fn(step, desired, settings, t)`` (a
    plug-in's Python form; it runs on the Python path only)."""

    diagnostics = ()
    inputs = ()

    def __init__(self, fn, settings):
        self.fn = fn
        self.settings = settings

    def __call__(self, step, desired, t):
        return LawOutput(self.fn(step, desired, self.settings, t))
