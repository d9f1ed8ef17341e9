"""The paper's baseline: resolved acceleration control (Luh et al., 1980; Proposition 1).

eta = u_dd_d - 2 lambda e_dot - lambda^2 e in task space, xi the minimum-norm solution of
G xi = eta - Gdot phidot (Eq. 5, Proposition 1), T = I~ xi + N~ (Eq. 4). Nothing in it
keeps the small joints near nominal: the redundancy's null-space motion is undamped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from mami_drake.control.common import solve_checked, task_eta
from mami_drake.control.laws.base import register_law
from mami_drake.control.laws.task_space import FunctionLaw, TaskSpaceSettings

__all__ = ["ResolvedAcceleration", "resolved_acceleration_law"]


def resolved_acceleration_law(step, desired: np.ndarray, settings, t: float | None = None) -> np.ndarray:
    """Proposition 1 with the minimum-norm xi: xi = G^+ (eta - Gdot phidot), T = I~ xi + N~."""
    G = step.actual.G
    rhs = task_eta(step, desired, settings.lambda_e) - step.actual.Gdot_phidot
    xi = G.T @ solve_checked(G @ G.T, rhs, "G G^T (Eq. 5)", t)
    return step.inertia @ xi + step.bias


@register_law
@dataclass(frozen=True)
class ResolvedAcceleration(TaskSpaceSettings):
    """Settings of the resolved-acceleration baseline (Proposition 1)."""

    name: ClassVar[str] = "resolved_acceleration"
    label: ClassVar[str] = "resolved acceleration (Luh 1980)"
    augmented_error_law: ClassVar[bool] = False

    def build(self, model, *, true_model=None):
        return FunctionLaw(resolved_acceleration_law, self)
