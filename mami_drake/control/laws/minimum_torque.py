"""Proposition 2: the minimum-norm torque that realizes the task acceleration.

The minimum-norm T with G I~^-1 T = eta - Gdot phidot + G I~^-1 N~ (Eq. 7), for the
resolved-acceleration task law eta. The cheapest torque moves the light small joints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from mami_drake.control.common import solve_checked, task_eta
from mami_drake.control.laws.base import register_law
from mami_drake.control.laws.task_space import FunctionLaw, TaskSpaceSettings

__all__ = ["MinimumTorque", "minimum_torque_law"]


def minimum_torque_law(step, desired: np.ndarray, settings, t: float | None = None) -> np.ndarray:
    """Proposition 2: the minimum-norm T with G I~^-1 T = eta - Gdot phidot + G I~^-1 N~ (Eq. 7)."""
    G = step.actual.G
    A = G @ np.linalg.solve(step.inertia, np.eye(step.n_phi))
    rhs = task_eta(step, desired, settings.lambda_e) - step.actual.Gdot_phidot + A @ step.bias
    return A.T @ solve_checked(A @ A.T, rhs, "G I~^-1 G^T... (Eq. 7)", t)


@register_law
@dataclass(frozen=True)
class MinimumTorque(TaskSpaceSettings):
    """Settings of Proposition 2's minimum-norm torque law."""

    name: ClassVar[str] = "minimum_torque"
    label: ClassVar[str] = "min-norm torque (Prop. 2)"
    augmented_error_law: ClassVar[bool] = False

    def build(self, model, *, true_model=None):
        return FunctionLaw(minimum_torque_law, self)
