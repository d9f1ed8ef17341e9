"""Proposition 2: the minimum-norm torque that realizes the task acceleration.

The minimum-norm T with G I~^-1 T = eta - Gdot phidot + G I~^-1 N~ (Eq. 7), for the
resolved-acceleration task law eta. The cheapest torque moves the light small joints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from mami_drake.control.common import solve_checked, task_eta
from mami_drake.control.gains import DEFAULT_Q_SCALE, FeedbackGains
from mami_drake.control.laws._validate import positive
from mami_drake.control.laws.base import LawOutput, register_law

__all__ = ["MinimumTorque", "minimum_torque_law"]


def minimum_torque_law(step, desired: np.ndarray, lambda_e: float, t: float | None = None) -> np.ndarray:
    """Proposition 2: the minimum-norm T with G I~^-1 T = eta - Gdot phidot + G I~^-1 N~ (Eq. 7)."""
    G = step.actual.G
    A = G @ np.linalg.solve(step.inertia, np.eye(step.n_phi))
    rhs = task_eta(step, desired, lambda_e) - step.actual.Gdot_phidot + A @ step.bias
    return A.T @ solve_checked(A @ A.T, rhs, "G I~^-1 G^T... (Eq. 7)", t)


@register_law
@dataclass(frozen=True)
class MinimumTorque:
    """Settings of Proposition 2's minimum-norm torque law."""

    name: ClassVar[str] = "minimum_torque"
    label: ClassVar[str] = "min-norm torque (Prop. 2)"
    augmented_error_law: ClassVar[bool] = False

    lambda_e: float = 10.0
    """Double eigenvalue -lambda_e on the task error [1/s] (Eq. 115)."""
    lambda_virtual: float = 5.0
    """Used only for the logged V (Eq. 116) [1/s]."""

    def __post_init__(self):
        positive(self, "lambda_e", "lambda_virtual")

    def feedback_gains(self, task_dim: int) -> FeedbackGains:
        return FeedbackGains((self.lambda_e,) * task_dim + (self.lambda_virtual,) * task_dim, DEFAULT_Q_SCALE)

    def build(self, model, *, true_model=None):
        return _Law(self)


class _Law:
    diagnostics = ()

    def __init__(self, settings: MinimumTorque):
        self.settings = settings

    def __call__(self, step, desired, t):
        return LawOutput(minimum_torque_law(step, desired, self.settings.lambda_e, t))
